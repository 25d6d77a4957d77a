"""Where the model shipped inside the package lives."""

from __future__ import annotations

from pathlib import Path

from diffcap.errors import InputError

SHIPPED = Path(__file__).resolve().parent.parent / "assets" / "model"


def shipped_checkpoint() -> Path:
    if not (SHIPPED / "config.json").exists():
        raise InputError(SHIPPED, "the shipped model is missing from this installation")
    return SHIPPED


SHIPPED_TRANSLATION = Path(__file__).resolve().parent.parent / "assets" / "translation"


def shipped_translation_checkpoint() -> Path:
    """The translation network shipped with the package (foot contact + root velocity)."""
    if not (SHIPPED_TRANSLATION / "config.json").exists():
        raise InputError(SHIPPED_TRANSLATION,
                         "the shipped translation network is missing from this installation")
    return SHIPPED_TRANSLATION
