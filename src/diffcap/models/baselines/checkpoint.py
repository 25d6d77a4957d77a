"""Checkpoints of every method, in DiffCap's checkpoint format plus a ``method`` field.

A baseline's ``config.json`` is ``{"format": "diffcap-checkpoint", "version": 1,
"package_version": ..., "method": NAME, "model": BaselineConfig.to_dict()}`` beside
``model.safetensors``; a DiffCap checkpoint has no ``method`` field and is read as ``"diffcap"``.
:func:`load_method` rebuilds either kind. Loading never unpickles; saving is atomic, as for
:func:`diffcap.models.checkpoint.save_checkpoint`.
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from diffcap.errors import InputError
from diffcap.models.baselines.config import BaselineConfig
from diffcap.models.baselines.networks import BaselineModel, build_baseline
from diffcap.models.checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    _read_header,
    check_weights,
    load_checkpoint,
    write_checkpoint,
)
from diffcap.models.two_stage import TwoStageModel

__all__ = ["load_method", "load_weights", "read_method", "read_method_config", "save_method_checkpoint"]


def save_method_checkpoint(model: BaselineModel, path: str | Path, overwrite: bool = False) -> Path:
    """Write a baseline ``model`` to the directory ``path`` (DiffCap models: ``save_checkpoint``).

    An existing checkpoint is replaced only with ``overwrite=True``; returns ``path``.
    """
    extra = {"method": model.config.method, "model": model.config.to_dict()}
    return write_checkpoint(model, path, extra, overwrite)


def read_method(path: str | Path) -> str:
    """The method a checkpoint holds (``"diffcap"`` when it has no ``method`` field)."""
    return str(_read_header(Path(path)).get("method", "diffcap"))


def read_method_config(path: str | Path) -> BaselineConfig:
    """The :class:`BaselineConfig` of the baseline checkpoint at ``path``, without its weights."""
    path = Path(path)
    header = _read_header(path)
    method = header.get("method", "diffcap")
    if method == "diffcap":
        raise InputError(path, "holds a DiffCap model, not a baseline (use load_checkpoint)")
    try:
        config = BaselineConfig.from_dict(header.get("model"))  # type: ignore[arg-type]
    except ValueError as err:
        raise InputError(path / CONFIG_FILE, str(err)) from err
    if config.method != method:
        raise InputError(path / CONFIG_FILE, f"method {method!r} but model.method {config.method!r}")
    return config


def load_weights(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of ``path/model.safetensors`` (any method)."""
    weights = Path(path) / WEIGHTS_FILE
    if not weights.is_file():
        raise InputError(path, f"no {WEIGHTS_FILE}")
    try:
        return load_file(str(weights))
    except (SafetensorError, OSError) as err:
        raise InputError(weights, f"unreadable safetensors file ({err})") from err


def load_method(path: str | Path, device: torch.device | str = "cpu") -> TwoStageModel | BaselineModel:
    """Rebuild whatever method is saved at ``path`` on ``device``, in ``eval()`` mode."""
    path = Path(path)
    if read_method(path) == "diffcap":
        return load_checkpoint(path, device)
    model = build_baseline(read_method_config(path))
    tensors = load_weights(path)
    try:
        model.load_state_dict(tensors)
    except RuntimeError as err:
        raise InputError(path / WEIGHTS_FILE, f"weights do not match config.json; {err}") from err
    check_weights(path / WEIGHTS_FILE, tensors, model.state_dict())
    return model.to(device).eval()
