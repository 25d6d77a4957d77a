"""Checkpoint directories (a stable, versioned interface): ``config.json`` + ``model.safetensors``.

``config.json`` is ``{"format": "diffcap-checkpoint", "version": 1, "package_version": ...,
"model": ModelConfig.to_dict()}`` (normalisation statistics included, as lists);
``model.safetensors`` holds the :class:`TwoStageModel` state dict. Loading never unpickles. A
checkpoint that cannot be used raises :class:`~diffcap.errors.InputError` (a ``ValueError``)
naming the path and the problem. Saving writes a sibling temporary directory and renames it into
place, so a crash never leaves a half-written checkpoint under the final name.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from diffcap.errors import InputError
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CONFIG_FILE",
    "WEIGHTS_FILE",
    "interpolate_checkpoints",
    "load_checkpoint",
    "read_checkpoint_config",
    "save_checkpoint",
]

CHECKPOINT_FORMAT = "diffcap-checkpoint"
CHECKPOINT_VERSION = 1
CONFIG_FILE = "config.json"
MAX_CONFIG_BYTES = 16 << 20
"""A config.json is a few kB of settings plus the normalisation statistics."""
WEIGHTS_FILE = "model.safetensors"


def _package_version() -> str:
    try:
        return metadata.version("diffcap")
    except metadata.PackageNotFoundError:
        return "unknown"


def write_checkpoint(
    model: torch.nn.Module, path: str | Path, extra: dict[str, Any], overwrite: bool = False
) -> Path:
    """Write ``config.json`` (the format header plus ``extra``) and ``model.safetensors`` of
    ``model`` to the directory ``path`` atomically (a temporary sibling renamed into place).

    An existing checkpoint at ``path`` is replaced only with ``overwrite=True``; any other
    existing path is never touched. Returns ``path``.
    """
    path = Path(path)
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path}: already exists (pass overwrite=True to replace it)")
        if not (path / CONFIG_FILE).is_file():
            raise FileExistsError(f"{path}: exists and is not a checkpoint; refusing to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex}"
    tmp.mkdir()
    try:
        header = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "package_version": _package_version(),
            **extra,
        }
        (tmp / CONFIG_FILE).write_text(json.dumps(header, indent=2) + "\n")
        tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(tensors, str(tmp / WEIGHTS_FILE), metadata={"format": CHECKPOINT_FORMAT})
        if path.exists():
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex}"
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return path


def save_checkpoint(model: TwoStageModel, path: str | Path, overwrite: bool = False) -> Path:
    """Write a DiffCap ``model`` to the directory ``path`` (see :func:`write_checkpoint`), with
    its ``capture_defaults`` (the capture settings it was made with, e.g. ``"refine"``)."""
    extra: dict[str, Any] = {"model": model.config.to_dict()}
    if getattr(model, "capture_defaults", None):
        extra["capture"] = dict(model.capture_defaults)
    return write_checkpoint(model, path, extra, overwrite)


def read_capture_defaults(path: str | Path) -> dict[str, Any]:
    """The capture settings a checkpoint was made with (``{"refine": {...}}`` or ``{}``): the
    header's ``"capture"`` block, or the ``"refine"`` block older checkpoints kept in ``"model"``.
    Values are checked where they are used (:class:`diffcap.inference.pipeline.Pipeline`)."""
    return _capture_block(_read_header(Path(path)), Path(path) / CONFIG_FILE)


def _capture_block(header: dict[str, Any], where: Path) -> dict[str, Any]:
    block = header.get("capture")
    if block is None:
        legacy = (header.get("model") or {}).get("refine")
        block = {} if legacy is None else {"refine": legacy}
    if not isinstance(block, dict):
        raise InputError(where, f"capture block must be a JSON object, got {type(block).__name__}")
    return block


def checkpoint_dir(path: str | Path) -> Path:
    """A checkpoint folder as given, or the ``checkpoint/`` folder of a training run folder."""
    path = Path(path)
    return path / "checkpoint" if (path / "checkpoint" / CONFIG_FILE).exists() else path


def _read_header(path: Path) -> dict[str, Any]:
    if not path.is_dir():
        raise InputError(path, "not a checkpoint directory (missing or not a directory)")
    config_path = path / CONFIG_FILE
    if not config_path.is_file():
        raise InputError(path, f"no {CONFIG_FILE}")
    if config_path.stat().st_size > MAX_CONFIG_BYTES:
        raise InputError(config_path, f"larger than {MAX_CONFIG_BYTES >> 20} MiB: not a checkpoint config")
    try:
        header = json.loads(config_path.read_text())
    except RecursionError:
        raise InputError(config_path, "unreadable JSON (nested too deeply)") from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise InputError(config_path, f"unreadable JSON ({err})"[:300]) from None
    if not isinstance(header, dict):
        raise InputError(config_path, "not a JSON object")
    if header.get("format") != CHECKPOINT_FORMAT:
        raise InputError(
            config_path, f"format is {header.get('format')!r}, expected {CHECKPOINT_FORMAT!r}"
        )
    if header.get("version") != CHECKPOINT_VERSION:
        raise InputError(
            config_path,
            f"checkpoint version {header.get('version')!r}, this code reads {CHECKPOINT_VERSION}",
        )
    return header


def read_checkpoint_config(path: str | Path) -> ModelConfig:
    """The :class:`ModelConfig` of the checkpoint at ``path``, without loading weights."""
    return _model_config(_read_header(Path(path)), Path(path) / CONFIG_FILE)


def _model_config(header: dict[str, Any], where: Path) -> ModelConfig:
    try:
        return ModelConfig.from_dict(header.get("model"))  # type: ignore[arg-type]
    except ValueError as err:
        raise InputError(where, str(err)) from err


def check_weights(where: Path, tensors: dict[str, torch.Tensor], expected: dict[str, torch.Tensor]) -> None:
    """InputError unless every tensor has its parameter's floating dtype and finite values: an
    integer or NaN weight would otherwise load (cast or as is) and capture garbage."""
    for k, v in expected.items():
        t = tensors[k]
        if t.dtype != v.dtype:
            raise InputError(where, f"tensor {k} is {t.dtype}, expected {v.dtype}")
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise InputError(where, f"tensor {k} has {int((~torch.isfinite(t)).sum())} non-finite values")


def load_checkpoint(path: str | Path, device: torch.device | str = "cpu") -> TwoStageModel:
    """Rebuild the model saved at ``path`` on ``device``, in ``eval()`` mode."""
    path = Path(path)
    header = _read_header(path)  # config.json read once, for the model and its capture settings
    config = _model_config(header, path / CONFIG_FILE)
    weights_path = path / WEIGHTS_FILE
    if not weights_path.is_file():
        raise InputError(path, f"no {WEIGHTS_FILE}")
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError) as err:
        raise InputError(weights_path, f"unreadable safetensors file ({err})") from err
    model = TwoStageModel(config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    wrong = sorted(
        f"{k} {tuple(tensors[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in tensors and tensors[k].shape != v.shape
    )
    problems = []
    for label, names in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
        if names:
            shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
            problems.append(f"{label} tensors: {shown}")
    if problems:
        raise InputError(weights_path, "weights do not match config.json; " + "; ".join(problems))
    check_weights(weights_path, tensors, expected)
    model.load_state_dict(tensors)
    model.capture_defaults = _capture_block(header, path / CONFIG_FILE)
    return model.to(device).eval()


def interpolate_checkpoints(
    fine_tunes: str | os.PathLike | Sequence[str | os.PathLike], b: str | Path, alpha: float,
    out: str | Path, overwrite: bool = False,
) -> Path:
    """Write the checkpoint whose weights are ``alpha * A + (1 - alpha) * B`` to ``out``.

    Weight-space interpolation of a fine-tune ``A`` with the model ``B`` it started from
    (WiSE-FT, Wortsman et al. 2022): the two must share the architecture *and* the
    normalisation statistics (a fine-tune made with ``--init-stats checkpoint``), or the
    mixture would mix two input scalings. The header (sampler, capture block) is ``B``'s.
    ``fine_tunes`` is ``A``, or several fine-tunes of ``B``: then ``A`` is their uniform average
    (a model soup, Wortsman et al. 2022), which reduces the part of each that is its seed's. A
    fine-tune named twice, or ``B`` among them, is refused (it would weigh twice).
    """
    if not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must be within [0, 1], got {alpha}")
    one = isinstance(fine_tunes, (str, os.PathLike))
    parts = [Path(fine_tunes)] if one else [Path(p) for p in fine_tunes]
    if not parts:
        raise ValueError("interpolate_checkpoints needs at least one fine-tune")
    b = Path(b)
    seen = [p.resolve() for p in parts]
    for i, p in enumerate(seen):
        if p in seen[:i] or p == b.resolve():
            raise InputError(parts[i], "named twice (as a fine-tune, or as the base too): "
                                       "it would weigh twice")
    conf_b = read_checkpoint_config(b).to_dict()
    for part in parts:
        conf_a = read_checkpoint_config(part).to_dict()
        for key in sorted(set(conf_a) | set(conf_b)):
            if key != "sampler" and conf_a.get(key) != conf_b.get(key):
                raise InputError(part, f"cannot interpolate with {b}: their model configs differ in {key!r}")
    model_b = load_checkpoint(b)
    sb = model_b.state_dict()
    soup = {k: v.double() for k, v in load_checkpoint(parts[0]).state_dict().items()}
    for part in parts[1:]:
        for k, v in load_checkpoint(part).state_dict().items():
            soup[k] += v.double()
    mixed = {k: torch.lerp(sb[k].double(), soup[k] / len(parts), float(alpha)).to(sb[k].dtype)
             if sb[k].is_floating_point() else sb[k] for k in sb}
    model_b.load_state_dict(mixed)
    return save_checkpoint(model_b, out, overwrite=overwrite)
