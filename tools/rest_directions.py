"""Print the training rigs' rest directions and mean bone lengths (``capture.rest_directions``,
``capture.rest_lengths``), or write them into a checkpoint's ``config.json`` (atomically) with
``--write CKPT``.

How they are averaged: :mod:`diffcap.train.rest_directions`. ``diffcap train`` stores them itself
in a run that started without them (from scratch); ``--init CKPT`` and ``--distill CKPT`` carry
CKPT's into the new checkpoint: run this on a checkpoint fine-tuned on other rigs. Datasets are
told apart by folder: shards whose sources all lie in one dataset folder are grouped by its
subfolders instead, so give it shards of several datasets.

    python tools/rest_directions.py --shards SHARDS --exclude '_youthful_|^Female1|^14_' \\
        [--write src/diffcap/assets/model]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from diffcap.atomic import write_bytes_atomic
from diffcap.body.skeleton import Skeleton
from diffcap.indices import JOINT_NAMES
from diffcap.inference.body_estimate import rest_directions, rest_lengths
from diffcap.train.rest_directions import capture_entry, dataset_sums, unit


def shard_rigs(shards: Path, exclude: str | None):
    """Each shard's (source, rest offsets, frames), without loading its sensor arrays."""
    rx = re.compile(exclude) if exclude else None
    for f in sorted(shards.glob("*.npz")):
        if rx and rx.search(f.stem):
            continue
        with np.load(f) as z:
            if "rest_offsets" in z.files:  # as training: a shard without them does not vote
                yield json.loads(str(z["meta"])).get("source"), z["rest_offsets"], len(z["joints_root"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", required=True, type=Path)
    p.add_argument("--exclude", default=None, help="regex of shard names left out (the held-out ones)")
    p.add_argument("--write", default=None, type=Path, help="checkpoint folder whose config.json gets them")
    a = p.parse_args(argv)
    rigs = list(shard_rigs(a.shards, a.exclude))
    if not rigs:
        where = f" outside {a.exclude!r}" if a.exclude else ""
        raise SystemExit(f"no shards with rest offsets in {a.shards}{where}")
    per = dataset_sums(rigs)
    entry = capture_entry(per, a.exclude)
    mean = np.asarray(entry["rest_directions"])
    neutral = unit(Skeleton.smpl_neutral().offsets.double().numpy())
    angle = np.degrees(np.arccos(np.clip((mean * neutral).sum(-1), -1.0, 1.0)))
    lengths = np.asarray(entry["rest_lengths"])
    neutral_len = Skeleton.smpl_neutral().offsets.double().norm(dim=-1).numpy()
    for key, s in sorted(per.items()):
        print(f"{key}: {s.frames} frames; bone lengths (cm) "
              + " ".join(f"{JOINT_NAMES[k]} {100 * v:.1f}" for k, v in enumerate(s.lengths / s.frames) if k))
    print("angle to the neutral body's direction (deg): "
          + " ".join(f"{JOINT_NAMES[k]} {angle[k]:.0f}" for k in range(1, 24)))
    print("mean bone lengths (cm; the neutral body's in brackets): "
          + " ".join(f"{JOINT_NAMES[k]} {100 * lengths[k]:.1f} ({100 * neutral_len[k]:.1f})"
                     for k in range(1, 24)))
    if a.write is None:
        print(json.dumps({k: entry[k] for k in ("rest_directions", "rest_lengths")}))
        return 0
    path = a.write / "config.json"
    header = json.loads(path.read_text())
    rest_directions(entry["rest_directions"], path)  # the entries the pipeline will read back
    rest_lengths(entry["rest_lengths"], path)
    header.setdefault("capture", {}).update(entry)
    write_bytes_atomic(path, (json.dumps(header, indent=2) + "\n").encode())
    print(f"wrote capture.rest_directions and capture.rest_lengths to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
