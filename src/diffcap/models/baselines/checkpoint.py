"""Checkpoints of every method, in DiffCap's checkpoint format plus a ``method`` field.

A baseline's ``config.json`` is ``{"format": "diffcap-checkpoint", "version": 1,
"package_version": ..., "method": NAME, "model": BaselineConfig.to_dict()}`` beside
``model.safetensors``; a DiffCap checkpoint has no ``method`` field and is read as ``"diffcap"``.
:func:`load_method` rebuilds either kind. Loading never unpickles; saving is atomic, as for
:func:`diffcap.models.checkpoint.save_checkpoint`.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from importlib import metadata
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from diffcap.io.errors import InputError
from diffcap.models.baselines.config import BaselineConfig
from diffcap.models.baselines.networks import BaselineModel, build_baseline
from diffcap.models.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CONFIG_FILE,
    WEIGHTS_FILE,
    _read_header,
    load_checkpoint,
)
from diffcap.models.two_stage import TwoStageModel

__all__ = ["load_method", "load_weights", "read_method", "read_method_config", "save_method_checkpoint"]


def save_method_checkpoint(model: BaselineModel, path: str | Path, overwrite: bool = False) -> Path:
    """Write a baseline ``model`` to the directory ``path`` (DiffCap models: ``save_checkpoint``).

    An existing checkpoint is replaced only with ``overwrite=True``; returns ``path``.
    """
    path = Path(path)
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path}: already exists (pass overwrite=True to replace it)")
        if not (path / CONFIG_FILE).is_file():
            raise FileExistsError(f"{path}: exists and is not a checkpoint; refusing to replace it")
    try:
        version = metadata.version("diffcap")
    except metadata.PackageNotFoundError:
        version = "unknown"
    header = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "package_version": version,
        "method": model.config.method,
        "model": model.config.to_dict(),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex}"
    tmp.mkdir()
    try:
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
    try:
        model.load_state_dict(load_weights(path))
    except RuntimeError as err:
        raise InputError(path / WEIGHTS_FILE, f"weights do not match config.json; {err}") from err
    return model.to(device).eval()
