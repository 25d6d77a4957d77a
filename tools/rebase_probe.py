"""Does the capture depend on how a rig's bone frames are attached? Re-base some bone frames of
every clip of a folder (the physical joints stay where they are), synthesize its sensors on the
re-based frames, capture and score as ``diffcap eval`` does (docs/data.md, "Re-based bone
frames, measured"):

    python tools/rebase_probe.py DATA OUT.json --rule direction --bones 4,5 --reference WORK/data/bn2 \
        [--method M]
    python tools/rebase_probe.py DATA OUT.json --rule standing --bones 0,1,2,4,5 --reference WORK/data/bn2 \
        [--calib FOLDER]

A bone frame turned by a constant ``R`` (``G' = G R``) takes its children with it (their local
rotations ``R^T L`` and offsets ``R^T o``), so forward kinematics and the truth's joints do not
change; what changes is what the rotations, and the virtual IMUs riding these frames, read.

- ``direction``: each bone's frame turned, by the smallest rotation (the twist kept), so that
  its child's offset points where the reference rig's does (``--reference``: e.g. Bandai-Namco
  2's training clips, the rig 85 % of the shards come from; every ``--reference-step``-th clip
  whose name lacks ``--exclude``). Bones: the limb parents 1, 2 (thighs), 4, 5 (shins), 16, 17
  (upper arms), 18, 19 (forearms).
- ``standing``: each bone's frame re-based so that the standing frames of ``--calib``'s clips
  (the rig's, not necessarily the scored ones) read the reference clips' standing medians: the
  local rotation, and for the pelvis (0) its tilt only (the heading is the clip's).

Reads ground truth to re-define frames, the way the data path itself builds them: a probe of the
training data's conventions, not a capture method.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
from pathlib import Path

import torch

from diffcap.atomic import write_bytes_atomic
from diffcap.body.motion import MotionSequence
from diffcap.body.rig_frames import rotation_median
from diffcap.body.skeleton import Skeleton
from diffcap.data.synthesize import sequence_seed, synthesize_recording
from diffcap.errors import InputError
from diffcap.geometry import geodesic_angle, rotation_between
from diffcap.indices import PARENTS
from diffcap.io.formats import list_sources, load_sequences
from diffcap.sensors.imu import ImuNoiseModel

sys.path.insert(0, str(Path(__file__).resolve().parent))
from frame_conventions import MIN_STANDING, standing_frames  # noqa: E402

#: Each limb parent's one child (the joint whose offset the ``direction`` rule aligns).
LIMB_CHILD = {1: 4, 2: 5, 4: 7, 5: 8, 16: 18, 17: 19, 18: 20, 19: 21}
_normalize = functools.partial(torch.nn.functional.normalize, dim=-1)
UP = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
REFERENCE = "WORK/data/bn2 (every 40th non-youthful clip, 60 clips)"


def rebase_frame(seq: MotionSequence, joint: int, rot: torch.Tensor) -> MotionSequence:
    """``seq`` with ``joint``'s bone frame turned by ``rot`` (its frame, (3, 3)): the joint's
    local rotation right-multiplied by ``rot``, each child's local rotation and offset by its
    transpose on the left. World joint positions are unchanged."""
    lr = seq.local_rot.double().clone()
    off = seq.skeleton.offsets.double().clone()
    r = rot.double()
    lr[:, joint] = lr[:, joint] @ r
    for child, parent in enumerate(PARENTS):
        if parent == joint:
            lr[:, child] = r.T @ lr[:, child]
            off[child] = r.T @ off[child]
    return dataclasses.replace(seq, local_rot=lr.to(seq.local_rot.dtype),
                               skeleton=Skeleton(off.to(seq.skeleton.offsets.dtype)))


def mean_child_directions(seqs: list[MotionSequence], bones: list[int]) -> dict[int, torch.Tensor]:
    """Each bone's child offset direction (its frame), the unit mean over ``seqs``."""
    return {b: _normalize(sum(_normalize(s.skeleton.offsets[LIMB_CHILD[b]].double()) for s in seqs))
            for b in bones}


def standing_median(seqs: list[MotionSequence], joint: int) -> torch.Tensor | None:
    """Over the clips with at least MIN_STANDING standing frames: the median local rotation of
    ``joint`` there ((3, 3)), or for the pelvis (0) world up in its frame (unit 3-vector).
    None when no clip stands."""
    vals = []
    for s in seqs:
        ok = standing_frames(s.local_rot, s.skeleton.offsets)
        if int(ok.sum()) < MIN_STANDING:
            continue
        rot = s.local_rot[ok, joint].double()
        vals.append(_normalize((rot.transpose(-1, -2) @ UP).mean(0)) if joint == 0 else rotation_median(rot))
    if not vals:
        return None
    return _normalize(torch.stack(vals).mean(0)) if joint == 0 else rotation_median(torch.stack(vals))


def direction_rotations(rig: list[MotionSequence], ref: list[MotionSequence],
                        bones: list[int]) -> dict[int, torch.Tensor]:
    """The ``direction`` rule's rotation per bone: ``R d_ref = d_rig`` (so ``R^T`` takes the
    rig's child offset onto the reference direction)."""
    d_rig, d_ref = mean_child_directions(rig, bones), mean_child_directions(ref, bones)
    return {b: rotation_between(d_ref[b], d_rig[b]) for b in bones}


def standing_rotations(rig: list[MotionSequence], ref: list[MotionSequence],
                       bones: list[int]) -> dict[int, torch.Tensor]:
    """The ``standing`` rule's rotation per bone, parents first (each re-base changes its
    children's local rotations): the rig's standing median re-based onto the reference's."""
    out = {}
    for b in sorted(bones):  # SMPL-24 indices run parents before children
        cur, want = standing_median(rig, b), standing_median(ref, b)
        if cur is None or want is None:
            raise InputError("rebase", f"no clip stands long enough to calibrate joint {b}")
        out[b] = rotation_between(want, cur) if b == 0 else cur.T @ want
        rig = [rebase_frame(s, b, out[b]) for s in rig]
    return out


def angle_deg(rot: torch.Tensor) -> float:
    """The angle of a rotation matrix, degrees."""
    return math.degrees(float(geodesic_angle(torch.eye(3, dtype=rot.dtype), rot)))


def apply(seq: MotionSequence, rots: dict[int, torch.Tensor]) -> MotionSequence:
    for b in sorted(rots):  # SMPL-24 indices run parents before children; other bones' re-bases commute
        seq = rebase_frame(seq, b, rots[b])
    return seq


def _load(paths) -> list[MotionSequence]:
    return [s for p in paths for _, s in load_sequences(p, "bvh")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="folder of BVH clips to score")
    ap.add_argument("out", help="eval JSON to write")
    ap.add_argument("--rule", choices=("direction", "standing"), required=True)
    ap.add_argument("--bones", required=True, help="comma-separated SMPL-24 joints, e.g. 4,5,7,8")
    ap.add_argument("--reference", required=True,
                    help=f"folder of the reference rig's clips, e.g. {REFERENCE}")
    ap.add_argument("--reference-step", type=int, default=40, help="every N-th reference clip")
    ap.add_argument("--reference-clips", type=int, default=60)
    ap.add_argument("--calib", help="the scored rig's clips to calibrate on (default: DATA)")
    ap.add_argument("--exclude", default="youthful", help="reference clips whose name has this are skipped")
    ap.add_argument("--method", default="diffcap")
    ap.add_argument("--no-refine", action="store_true")
    ap.add_argument("--checkpoint", default=None)
    args = ap.parse_args(argv)
    from diffcap.eval.run import evaluate
    from diffcap.inference.pipeline import CaptureConfig, Pipeline

    bones = [int(b) for b in args.bones.split(",")]
    try:
        ref_paths = [p for p in list_sources(args.reference, "bvh") if args.exclude not in Path(p).name]
        ref = _load(ref_paths[::args.reference_step][:args.reference_clips])
        rig = _load(list_sources(args.calib or args.data, "bvh"))
        if args.rule == "direction":
            bad = [b for b in bones if b not in LIMB_CHILD]
            if bad:
                raise InputError("--bones", f"the direction rule re-bases limb parents only, got {bad}")
            rots = direction_rotations(rig, ref, bones)
        else:
            rots = standing_rotations(rig, ref, bones)
    except InputError as e:
        print(f"rebase_probe: {e}", file=sys.stderr)
        return 2
    turned = {str(b): angle_deg(r) for b, r in rots.items()}
    print("turned (deg): " + ", ".join(f"joint {b} {d:.2f}" for b, d in turned.items()), file=sys.stderr)

    def recordings():
        for path in list_sources(args.data, "bvh"):
            for stem, seq in load_sequences(path, "bvh"):
                yield stem, synthesize_recording(apply(seq, rots), "clean", seed=sequence_seed(stem, 0),
                                                 imu_noise=ImuNoiseModel())

    cfg = CaptureConfig(method=args.method, refine=not args.no_refine, threads=1)
    pipe = Pipeline.load(args.checkpoint, cfg)
    res = evaluate(pipe, recordings(), progress=False)
    res["rebase"] = {"rule": args.rule, "bones": bones, "turned_deg": turned}
    write_bytes_atomic(args.out, json.dumps(res, indent=1).encode())
    print(f"{args.out}: MPJPE {res['mpjpe_mm']:.2f} mm", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
