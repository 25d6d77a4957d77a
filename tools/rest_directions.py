"""The rest directions a checkpoint's body estimate builds bones along (``capture.rest_directions``).

The pose networks learn rotations of the training rigs' bones, whose rest offsets point where each
rig puts its joints (Bandai-Namco's hips sit 35 degrees off the SMPL neutral body's direction, its
shoulders 30); an estimated body built along the neutral body's directions puts the model's
rotations on bones they were not learned for. This averages every bone's rest direction (unit,
in its parent's frame) over the training shards: frame-weighted within each dataset folder (the
first folder of the shards' sources below their common root), then each dataset once, so that
the largest source does not stand for every rig. With ``--write CKPT`` it stores them in that
checkpoint's ``config.json`` (atomically); without, it prints them.

Datasets are told apart by folder: shards whose sources all lie in one dataset folder are grouped
by its subfolders instead, so give it shards of several datasets. ``diffcap train --init CKPT``
carries CKPT's ``capture`` block (these directions with it) into the new checkpoint: re-run this
on the new checkpoint when it was trained on other rigs; a checkpoint trained from scratch has
none until this is run (its body estimate then uses the neutral body's directions).

    python tools/rest_directions.py --shards SHARDS --exclude '_youthful_|^Female1|^14_' \\
        [--write src/diffcap/assets/model]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

from diffcap.atomic import write_bytes_atomic
from diffcap.body.skeleton import Skeleton
from diffcap.indices import JOINT_NAMES
from diffcap.inference.body_estimate import rest_directions


def unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)


def dataset_directions(shards: Path, exclude: str | None) -> dict[str, tuple[np.ndarray, int]]:
    """Per dataset folder: the frame-weighted sum of the shards' unit rest directions (24, 3), frames."""
    rx = re.compile(exclude) if exclude else None
    rows = []
    for f in sorted(shards.glob("*.npz")):
        if rx and rx.search(f.stem):
            continue
        with np.load(f) as z:
            off = z["rest_offsets"].astype(np.float64)
            frames = len(z["joints_root"])
            source = json.loads(str(z["meta"]))["source"]
        rows.append((source, unit(off) * frames, frames))
    if not rows:
        raise SystemExit(f"no shards in {shards}" + (f" outside {exclude!r}" if exclude else ""))
    root = os.path.commonpath([r[0] for r in rows]) if len(rows) > 1 else str(Path(rows[0][0]).parent)
    out: dict[str, tuple[np.ndarray, int]] = {}
    for source, d, frames in rows:
        parts = Path(source).relative_to(root).parts
        key = parts[0] if len(parts) > 1 else "."
        acc, n = out.get(key, (np.zeros((24, 3)), 0))
        out[key] = (acc + d, n + frames)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", required=True, type=Path)
    p.add_argument("--exclude", default=None, help="regex of shard names left out (the held-out ones)")
    p.add_argument("--write", default=None, type=Path, help="checkpoint folder whose config.json gets them")
    a = p.parse_args(argv)
    per = dataset_directions(a.shards, a.exclude)
    mean = unit(sum(unit(acc) for acc, _ in per.values()))
    mean[0] = 0.0
    neutral = unit(Skeleton.smpl_neutral().offsets.double().numpy())
    angle = np.degrees(np.arccos(np.clip((mean * neutral).sum(-1), -1.0, 1.0)))
    for key, (_, n) in sorted(per.items()):
        print(f"{key}: {n} frames")
    print("angle to the neutral body's direction (deg): "
          + " ".join(f"{JOINT_NAMES[k]} {angle[k]:.0f}" for k in range(1, 24)))
    rows = [[round(float(x), 6) for x in r] for r in mean]
    if a.write is None:
        print(json.dumps(rows))
        return 0
    path = a.write / "config.json"
    header = json.loads(path.read_text())
    rest_directions(rows, path)  # the entry the pipeline will read back
    header.setdefault("capture", {})["rest_directions"] = rows
    header["capture"]["rest_directions_from"] = {
        "datasets": {k: n for k, (_, n) in sorted(per.items())}, "exclude": a.exclude}
    write_bytes_atomic(path, (json.dumps(header, indent=2) + "\n").encode())
    print(f"wrote capture.rest_directions to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
