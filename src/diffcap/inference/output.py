"""Capture output (``.npz``, stable interface 3), written atomically."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from diffcap.inference.offline import Capture

FORMAT = "diffcap-capture"
VERSION = 1


def save_capture(cap: Capture, path: str | Path, meta: dict, timestamp: np.ndarray | None = None) -> Path:
    """``local_rot`` (N,24,3,3), ``trans`` (N,3) world metres, ``joints`` (N,24,3) world metres,
    ``timestamp`` (N,) seconds, ``fps``, ``meta`` (JSON)."""
    path = Path(path)
    n = cap.local_rot.shape[0]
    ts = np.arange(n, dtype=np.float64) / cap.fps if timestamp is None else timestamp
    arrays = {
        "format": np.array(FORMAT), "version": np.array(VERSION), "fps": np.array(cap.fps),
        "local_rot": cap.local_rot.numpy().astype(np.float32),
        "trans": cap.trans.numpy().astype(np.float32),
        "joints": (cap.joints).numpy().astype(np.float32),
        "timestamp": ts, "meta": np.array(json.dumps(meta)),
    }  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
