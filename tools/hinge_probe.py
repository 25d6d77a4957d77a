"""How far the captured elbows and knees leave their hinge, against the truth, and what holding
them there does (docs/refinement.md, "Session 29"):

    python tools/hinge_probe.py --data WORK/dev/youthful --format bvh [--clips 8] [--no-refine]

Per hinge joint (elbows, knees): the mean and 90th percentile of the sideways bend (degrees: how
far the lower bone's long axis leaves the plane perpendicular to the flexion axis, in the upper
bone's frame) of the truth and of the capture; the world orientation error of the lower bone
(the one with the IMU) and of the upper bone (degrees, twist included). Then MPJPE (mm, 22
joints, pelvis-centred, the true bones) as captured, with the elbows held
(:func:`~diffcap.inference.hinges.hold_elbow_hinges`) and with the knees held, and the elbow,
wrist and knee errors of each. The capture is the shipped pipeline's (``clean``, IMU noise, body
estimated, ``--no-hinges``, the forearms on their IMUs as by default since session 30), on the
Recording with its truth stripped.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
import torch

from diffcap.body.skeleton import forward_kinematics, local_to_global
from diffcap.eval.run import iter_synthesized
from diffcap.geometry import geodesic_angle
from diffcap.indices import JOINT_INDEX as J
from diffcap.inference.hinges import ELBOW_HINGES, KNEE_HINGES, hold_elbow_hinges, sideways_bend_deg
from diffcap.inference.pipeline import CaptureConfig, Pipeline

HINGE_JOINTS = ELBOW_HINGES | KNEE_HINGES


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(geodesic_angle(a, b))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--format", default="bvh")
    ap.add_argument("--clips", type=int, default=8, help="the first N clips by name")
    ap.add_argument("--no-refine", action="store_true")
    ap.add_argument("--checkpoint", default=None)
    a = ap.parse_args(argv)
    torch.set_grad_enabled(False)
    pipe = Pipeline.load(a.checkpoint, CaptureConfig(refine=not a.no_refine, hinges=False))
    stats = {j: [] for j in HINGE_JOINTS}
    errors = []  # per clip: (variants, 24) mm
    for stem, rec in itertools.islice(iter_synthesized(a.data, a.format, "clean", imu_noise=True), a.clips):
        cap = pipe.capture(rec.without_truth(), where=stem)
        true_local = torch.from_numpy(rec.gt_local_rot).float()
        local = cap.local_rot.float()
        true_glob, glob = local_to_global(true_local), local_to_global(local)
        bend_true = sideways_bend_deg(true_local, HINGE_JOINTS).abs()
        bend = sideways_bend_deg(local, HINGE_JOINTS).abs()
        for i, (j, (upper, _, _)) in enumerate(HINGE_JOINTS.items()):
            t, c = bend_true[:, i], bend[:, i]
            stats[j].append((t.mean(), t.quantile(0.9), c.mean(), c.quantile(0.9),
                             angle_deg(true_glob[:, j], glob[:, j]).mean(),
                             angle_deg(true_glob[:, upper], glob[:, upper]).mean()))
        offsets = torch.from_numpy(rec.rest_offsets).float()
        truth = forward_kinematics(true_local, offsets)[1]
        variants = (local, hold_elbow_hinges(local), hold_elbow_hinges(local, KNEE_HINGES))
        errors.append(torch.stack([(forward_kinematics(v, offsets)[1] - truth).norm(dim=-1).mean(0) * 1000
                                   for v in variants]))
    names = {v: k for k, v in J.items()}
    print(f"{a.data}: {len(errors)} clips, clean (mediapipe-studio), body estimated, "
          f"{'--no-refine' if a.no_refine else 'refined'}")
    print("joint           truth sideways mean / p90   capture mean / p90   lower bone err   "
          "upper bone err (deg)")
    for j, rows in stats.items():
        m = np.mean([[float(x) for x in r] for r in rows], axis=0)
        print(f"{names[j]:15s} {m[0]:9.1f} / {m[1]:4.1f}        {m[2]:9.1f} / {m[3]:4.1f}      {m[4]:8.1f}"
              f"         {m[5]:8.1f}")
    E = torch.stack(errors)  # clips, variant, joint
    for i, label in enumerate(("as captured", "elbows held", "knees held")):
        e = E[:, i]
        elbows = e[:, [J["left_elbow"], J["right_elbow"]]].mean()
        print(f"{label:12s} MPJPE {e[:, :22].mean():6.2f} mm   elbows {elbows:5.1f}"
              f"   wrists {e[:, [J['left_wrist'], J['right_wrist']]].mean():5.1f}"
              f"   knees {e[:, [J['left_knee'], J['right_knee']]].mean():5.1f}")
    d = E[:, 1, :22].mean(-1) - E[:, 0, :22].mean(-1)
    print(f"elbows held, paired per clip: {d.mean():+.2f} ± {d.std() / len(d) ** 0.5:.2f} mm")


if __name__ == "__main__":
    main()
