"""Capture output (``.npz``, stable interface 3), written atomically."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from diffcap.inference.offline import Capture
from diffcap.atomic import save_npz_atomic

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
    return save_npz_atomic(path, arrays)
