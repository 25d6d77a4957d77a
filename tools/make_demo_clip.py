r"""Write the motion ``diffcap demo`` captures: an excerpt of a CMU clip, shipped in the package.

    python tools/make_demo_clip.py /work/data/cmudaz/cmu-daz/14/14_07.bvh --start 6 --seconds 9 \
        --description "jump up to grab, reach for, tiptoe"

Source: the CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu), Daz-friendly BVH
conversion (cgspeed.com), subject 14 — our held-out development subject, on which no model of
ours trains. The excerpt keeps the source rig and channels unchanged (every joint, every
channel, values rounded to 1e-4 of a degree / file unit) and only drops frames:

- frame 0: the clip's calibration T-pose (the conversion puts one before every clip). BVH
  retargeting measures bone frames on a clip's first frame (``twist_reference="frame0"``, what
  the shipped model was trained with), so the excerpt keeps it and retargets exactly as the
  whole clip does; the demo captures from frame 1 on (:func:`diffcap.demo.load_demo_motion`).
- then ``--seconds`` from ``--start`` (seconds into the clip's motion, after its T-pose), at
  60 fps (every second frame of the 120 fps source: what ``load_bvh`` would resample it to).

Written with the project's BVH writer, gzip-compressed (BVH text of mostly constant finger
channels compresses about 7x); ``diffcap demo`` unpacks it to its output folder, where
``diffcap synth --data DEMO_OUT/<name>.bvh --format bvh`` reads the same file.
"""

from __future__ import annotations

import argparse
import gzip
import json
from pathlib import Path

import numpy as np

from diffcap.io.bvh import BvhMotion, format_bvh, read_bvh

ASSETS = Path(__file__).resolve().parent.parent / "src" / "diffcap" / "assets" / "demo"


def excerpt(src: BvhMotion, start_s: float, seconds: float, fps: float = 60.0) -> BvhMotion:
    """Frame 0 (the calibration T-pose) and ``seconds`` from ``start_s`` at ``fps``."""
    src_fps = 1.0 / src.frame_time
    step = round(src_fps / fps)
    if abs(src_fps / step - fps) > 1e-3:
        raise SystemExit(f"source at {src_fps:.3f} fps is not a multiple of {fps} fps")
    first = 1 + round(start_s * src_fps)  # frame 1 is the first of the motion proper
    stop = first + round(seconds * src_fps)
    if stop > src.num_frames:
        raise SystemExit(f"the clip has {(src.num_frames - 1) / src_fps:.2f} s after its T-pose")
    rows = [0, *range(first, stop, step)]
    return BvhMotion(src.joints, 1.0 / fps, np.round(src.channels[rows], 4), src.path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("source", help="the CMU-Daz BVH clip")
    p.add_argument("--start", type=float, required=True, help="seconds into the motion")
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--description", required=True, help="the trial's description in CMU's index")
    p.add_argument("--out", default=None, help="output .bvh.gz (default: assets/demo/cmu_<clip>.bvh.gz)")
    a = p.parse_args(argv)
    src = read_bvh(a.source)
    out = Path(a.out) if a.out else ASSETS / f"cmu_{Path(a.source).stem}.bvh.gz"
    out.parent.mkdir(parents=True, exist_ok=True)
    text = format_bvh(excerpt(src, a.start, a.seconds)).encode()
    out.write_bytes(gzip.compress(text, compresslevel=9, mtime=0))
    clip = Path(a.source).stem
    info = {
        "clip": clip, "subject": int(clip.split("_")[0]), "description": a.description,
        "start_s": a.start, "seconds": a.seconds, "fps": 60.0,
        "frame0": "the clip's calibration T-pose (the demo starts after it)",
        "source": "CMU Graphics Lab Motion Capture Database, trial " + clip
                  + "; Daz-friendly BVH conversion by B. Hahne (cgspeed.com)",
        "citation": "CMU Graphics Lab Motion Capture Database, mocap.cs.cmu.edu",
        "licence": "free for research and commercial use; not for resale as data (mocap.cs.cmu.edu)",
    }
    meta = out.with_name(out.name.removesuffix(".bvh.gz") + ".json")
    meta.write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {out}: {out.stat().st_size / 1e3:.1f} kB ({len(text) / 1e3:.0f} kB of BVH text), {meta}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
