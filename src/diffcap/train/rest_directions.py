"""The rest directions a checkpoint's body estimate builds bones along (``capture.rest_directions``),
and the bone lengths its prior starts from (``capture.rest_lengths``).

The pose networks learn rotations of the training rigs' bones, whose rest offsets point where each
rig puts its joints (Bandai-Namco's hips sit 35 degrees off the SMPL neutral body's direction, its
shoulders 30); an estimated body built along the neutral body's directions puts the model's
rotations on bones they were not learned for (``docs/body.md``, "Session 16: the rest
directions"). The entry is every bone's unit rest direction in its parent's frame (the bone
offsets' frame, unitless), averaged over the training shards: frame-weighted within each dataset
folder (the first folder of the shards' sources below their common root), then each dataset once,
so that the largest source does not stand for every rig.

The lengths (metres) are averaged the same way: frame-weighted within a dataset, each dataset's mean
once. They are the body estimate's prior in place of the SMPL neutral body's (blended with the JDM's
own lengths): the lengths a rig gives the bones between the spine, the neck and the shoulders are
its convention (Bandai-Namco's spine3 -> neck 8 cm, CMU's original rig 27, the neutral body 22), and
the networks learned the training rigs' (``docs/body.md``, "Session 26").

``diffcap train`` stores the entries in every checkpoint it saves whose start lacked them (a run
from scratch; lengths added to an init's directions are recorded with ``rest_lengths_from``),
over the shards it trains on (those left after ``--exclude`` and ``--conditions`` with a full
window and rest offsets); ``tools/rest_directions.py`` prints them or writes them into an
existing checkpoint, over every shard with rest offsets outside ``--exclude``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["RigSample", "RigSums", "capture_entry", "check_rest_offsets", "dataset_sums", "mean_directions",
           "mean_lengths", "unit"]

RigSample = tuple[str | None, np.ndarray, int]
"""One shard's rig: its source file (None: unknown), rest offsets (24, 3) m in each parent's
frame, and its frame count (the weight)."""


class RigSums(NamedTuple):
    """One dataset's frame-weighted sums over its shards."""

    directions: np.ndarray
    """Sum of the shards' unit rest directions times their frames, (24, 3)."""
    lengths: np.ndarray
    """Sum of the shards' bone lengths (metres) times their frames, (24,)."""
    frames: int


def unit(a: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis; a zero row (the pelvis's offset) stays zero."""
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)


def check_rest_offsets(off: np.ndarray) -> str | None:
    """What is wrong with a shard's ``rest_offsets`` (24 finite rows of 3, metres), None if nothing;
    the caller names the shard."""
    if off.shape != (24, 3) or not np.isfinite(off).all():
        return f"must be 24 finite rows of 3 (metres), got shape {off.shape}"
    return None


def dataset_sums(samples: Iterable[RigSample]) -> dict[str, RigSums]:
    """Per dataset folder: the frame-weighted sums of the shards' unit rest directions and bone
    lengths, and their frames. Shards with no source (or all in one folder) are grouped by the folder
    below their common root, or as one dataset ``"."``."""
    rows = [(s, np.asarray(off, np.float64), int(n)) for s, off, n in samples]
    for source, off, _ in rows:
        if (problem := check_rest_offsets(off)) is not None:
            raise ValueError(f"{source or 'a shard'}: rest offsets {problem}")
    if not rows:
        raise ValueError("no shard with rest offsets to take the rest directions from")
    known = [os.path.abspath(s) for s, _, _ in rows if s]  # relative and absolute sources alike
    root = (os.path.commonpath(known) if len(known) > 1 else str(Path(known[0]).parent)) if known else ""
    out: dict[str, RigSums] = {}
    for source, off, frames in rows:
        parts = Path(os.path.abspath(source)).relative_to(root).parts if source else ()
        key = parts[0] if len(parts) > 1 else "."
        acc = out.get(key, RigSums(np.zeros((24, 3)), np.zeros(24), 0))
        out[key] = RigSums(acc.directions + unit(off) * frames,
                           acc.lengths + np.linalg.norm(off, axis=-1) * frames, acc.frames + frames)
    return out


def mean_directions(sums: dict[str, RigSums]) -> np.ndarray:
    """(24, 3) unit directions, each dataset's mean counted once; the pelvis's row (no bone) 0."""
    mean = unit(sum(unit(s.directions) for s in sums.values()))
    mean[0] = 0.0
    return mean


def mean_lengths(sums: dict[str, RigSums]) -> np.ndarray:
    """(24,) bone lengths in metres, each dataset's frame-weighted mean counted once; the pelvis's 0."""
    mean = sum(s.lengths / s.frames for s in sums.values()) / len(sums)
    mean[0] = 0.0
    return mean


def capture_entry(sums: dict[str, RigSums], exclude: str | None) -> dict:
    """The checkpoint's ``capture`` block entries: ``rest_directions`` (24 rows of 3, rounded to
    1e-6), ``rest_lengths`` (24 metres, rounded to 1e-6) and ``rest_directions_from`` (each
    dataset's frames, the shards left out: where both came from)."""
    rows = [[round(float(x), 6) for x in r] for r in mean_directions(sums)]
    return {"rest_directions": rows,
            "rest_lengths": [round(float(x), 6) for x in mean_lengths(sums)],
            "rest_directions_from": {"datasets": {k: s.frames for k, s in sorted(sums.items())},
                                     "exclude": exclude}}
