"""Checks for captures without ground truth (real sensors): finite values, joint limits,
smoothness and translation extent. Rotation limits are the total angle of each SMPL-24 local
rotation away from the rest T-pose, generous anatomical ranges in degrees."""

from __future__ import annotations

import math

import torch

from diffcap.eval.metrics import jitter_km_s3
from diffcap.geometry import geodesic_angle
from diffcap.indices import JOINT_NAMES

#: Largest plausible rotation (degrees) of each joint from the rest T-pose; the pelvis (world
#: orientation) and the hand ends are not limited.
JOINT_LIMITS_DEG: dict[str, float] = {
    "left_hip": 150, "right_hip": 150, "spine1": 70, "left_knee": 165, "right_knee": 165,
    "spine2": 60, "left_ankle": 75, "right_ankle": 75, "spine3": 60, "left_foot": 60,
    "right_foot": 60, "neck": 75, "left_collar": 60, "right_collar": 60, "head": 75,
    "left_shoulder": 180, "right_shoulder": 180, "left_elbow": 165, "right_elbow": 165,
    "left_wrist": 110, "right_wrist": 110,
}  # fmt: skip
_IDX = [JOINT_NAMES.index(n) for n in JOINT_LIMITS_DEG]
_LIM = torch.tensor(list(JOINT_LIMITS_DEG.values()))


def plausibility(local_rot: torch.Tensor, joints: torch.Tensor, trans: torch.Tensor, fps: float) -> dict:
    """``local_rot`` (N, 24, 3, 3), ``joints`` (N, 24, 3) world metres, ``trans`` (N, 3) world metres."""
    finite = all(bool(torch.isfinite(x).all()) for x in (local_rot, joints, trans))
    angle = torch.rad2deg(geodesic_angle(local_rot[:, _IDX], torch.eye(3).expand_as(local_rot[:, _IDX])))
    over = angle > _LIM
    worst = {JOINT_NAMES[j]: round(float(angle[:, k].max()), 1) for k, j in enumerate(_IDX)}
    violating = {JOINT_NAMES[j]: round(100 * float(over[:, k].float().mean()), 2)
                 for k, j in enumerate(_IDX) if bool(over[:, k].any())}
    extent = (trans.max(0).values - trans.min(0).values) if len(trans) else torch.zeros(3)
    return {
        "frames": int(local_rot.shape[0]),
        "finite": finite,
        "within_limits_pct": round(100 * (1 - float(over.float().mean())), 3),
        "violations_pct_by_joint": violating,
        "max_angle_deg": worst,
        "jitter_km_s3": round(jitter_km_s3(joints, fps), 3) if len(joints) > 3 else math.nan,
        "trans_extent_m": [round(float(v), 3) for v in extent],
    }


def plausibility_summary(p: dict) -> str:
    """One line of :func:`plausibility`'s checks, for a person to read."""
    over = p["violations_pct_by_joint"]
    return (f"finite: {p['finite']}, joint rotations within limits: {p['within_limits_pct']:.2f} %"
            + (f" (over: {over})" if over else "")
            + f", jitter {p['jitter_km_s3']:.2f} km/s^3, root moved within {p['trans_extent_m']} m")


#: The running median and threshold the capture's doubt is summarised with where the refinement
#: has no gate of its own (``refine.unsure_mm`` 0, or no refinement); the shipped gate's values.
DOUBT_FRAMES, DOUBT_MM = 120, 25.0


def doubt(disagreement_mm, frames: int = DOUBT_FRAMES, threshold_mm: float = DOUBT_MM) -> dict | None:
    """How sure the diffusion was of a capture, from the JDM windows' disagreement per frame
    (mm, NaN where one window gave a frame alone; ``Capture.disagreement_mm``):
    its median, and the share of frames whose causal running median over ``frames`` is above
    ``threshold_mm`` (about 10 mm on motion like the training data's, 40-60 on unseen motion:
    ``docs/refinement.md``, "Session 23"). None without any measured frame."""
    import numpy as np

    from diffcap.inference.sliding import causal_median

    if disagreement_mm is None:
        return None
    d = np.asarray(disagreement_mm, dtype=np.float64)
    if not np.isfinite(d).any():
        return None
    run = causal_median(d, frames)
    unsure = float(np.mean(np.nan_to_num(run) > threshold_mm))
    return {"median_mm": round(float(np.nanmedian(d)), 2), "threshold_mm": threshold_mm,
            "window_frames": frames, "unsure_pct": round(100.0 * unsure, 2)}


def doubt_summary(d: dict | None) -> str:
    """One line of :func:`doubt` for a person to read."""
    if d is None:
        return "the diffusion's windows: no overlap measured (a capture shorter than two windows)"
    return (f"the diffusion's windows disagree by {d['median_mm']:.1f} mm (median; on the development "
            f"clips 10 for trained motions, 40-60 for unseen ones); "
            f"unsure on {d['unsure_pct']:.1f} % of the frames "
            f"(above {d['threshold_mm']:g} mm over {d['window_frames']} frames)")
