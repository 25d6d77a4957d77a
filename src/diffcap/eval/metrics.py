"""Pose metrics of our protocol (the paper's MPJPE / PA-MPJPE, DiffCap Sec. 4.1 "Metrics", on joints
every source has; docs/MODEL_CARD.md).

MPJPE / PA-MPJPE in millimetres over the 22 joints every source provides (the hand ends left
out), pelvis-aligned, computed on forward kinematics of the local rotations with the subject's
own bone lengths. Jitter: mean norm of the third difference of joint positions times fps³,
in km/s³ (as PIP and TransPose report it).
"""

from __future__ import annotations

from typing import Any

import torch

from diffcap.body.skeleton import EVAL_JOINTS, forward_kinematics
from diffcap.geometry import procrustes_align
from diffcap.indices import JOINT_NAMES


def root_aligned_joints(local_rot: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """(N, 24, 3) joints of ``local_rot`` with the pelvis at the origin (world orientation), metres."""
    return forward_kinematics(local_rot, offsets)[1]


def _joint_errors_mm(pred: torch.Tensor, gt: torch.Tensor, joints) -> torch.Tensor:
    """(N, len(joints)) error in mm of each joint of pelvis-aligned (N, 24, 3) joints in metres."""
    return 1000 * ((pred - pred[:, :1]) - (gt - gt[:, :1]))[:, list(joints)].norm(dim=-1)


def mpjpe_mm(pred: torch.Tensor, gt: torch.Tensor, joints=EVAL_JOINTS) -> torch.Tensor:
    """Per-frame mean joint error (N,) in mm of pelvis-aligned (N, 24, 3) joints in metres."""
    return _joint_errors_mm(pred, gt, joints).mean(-1)


def joint_mpjpe_mm(pred: torch.Tensor, gt: torch.Tensor, joints=EVAL_JOINTS) -> dict[str, float]:
    """Mean error (mm) of each of ``joints`` over the frames of pelvis-aligned (N, 24, 3) joints
    in metres, by SMPL joint name (the pelvis, aligned, is 0); their mean is :func:`mpjpe_mm`'s."""
    err = _joint_errors_mm(pred, gt, joints).mean(0)
    return {JOINT_NAMES[j]: float(e) for j, e in zip(joints, err, strict=True)}


def pa_mpjpe_mm(pred: torch.Tensor, gt: torch.Tensor, joints=EVAL_JOINTS) -> torch.Tensor:
    """Per-frame error (N,) in mm after a similarity Procrustes alignment per frame."""
    p, g = pred[:, joints].double(), gt[:, joints].double()
    return 1000 * (procrustes_align(p, g) - g).norm(dim=-1).mean(-1).float()


def jitter_km_s3(joints: torch.Tensor, fps: float) -> float:
    """Mean third-difference magnitude of (N, J, 3) joints (metres), km/s³; 0 for < 4 frames."""
    if joints.shape[0] < 4:
        return 0.0
    d3 = joints[3:] - 3 * joints[2:-1] + 3 * joints[1:-2] - joints[:-3]
    return float(d3.norm(dim=-1).mean() * fps**3 / 1000)


def pose_metrics(
    pred_local: torch.Tensor,
    gt_local: torch.Tensor,
    offsets: torch.Tensor,
    fps: float,
    pred_joints_root: torch.Tensor | None = None,
) -> dict[str, Any]:
    """Sequence metrics from predicted and true SMPL-24 local rotations (N, 24, 3, 3);
    ``joint_mpjpe_mm`` is the MPJPE of each joint (by name: where the error sits).

    ``pred_joints_root`` (N, 24, 3), when given, are the JDM's joint estimates in the same
    world-oriented, pelvis-centred frame, scored as ``jdm_mpjpe_mm``.
    """
    pj = root_aligned_joints(pred_local, offsets)
    gj = root_aligned_joints(gt_local, offsets)
    out = {
        "mpjpe_mm": float(mpjpe_mm(pj, gj).mean()),
        "pa_mpjpe_mm": float(pa_mpjpe_mm(pj, gj).mean()),
        "jitter": jitter_km_s3(pj, fps),
        "gt_jitter": jitter_km_s3(gj, fps),
        "joint_mpjpe_mm": joint_mpjpe_mm(pj, gj),
    }
    if pred_joints_root is not None:
        out["jdm_mpjpe_mm"] = float(mpjpe_mm(pred_joints_root, gj).mean())
    return out


def own_skeleton_metrics(pred_joints_world: torch.Tensor, gt_joints_world: torch.Tensor) -> dict[str, float]:
    """Where the capture puts the joints, on the skeleton it built (not the paper's protocol).

    ``pred_joints_world``: the capture's own joints (N, 24, 3), its rotations on the rest
    skeleton it was built on (``Capture.joints``: estimated, measured or recorded bones);
    ``gt_joints_world``: the true joints (N, 24, 3); both world frame, metres. Returns
    ``own_mpjpe_mm`` (pelvis-aligned, the 22 joints of :data:`EVAL_JOINTS`) and
    ``own_pa_mpjpe_mm`` (after a similarity Procrustes per frame: the size left out) and
    ``own_joint_mpjpe_mm`` (each joint's, by name). It also counts where the built skeleton
    puts a rig's convention joints (a rig's spine1, its foot joint) against where the subject's
    rig put them; the limb joints (knees, ankles, elbows, wrists) are the anatomical ones. The
    protocol's ``mpjpe_mm`` puts the captured rotations on the subject's true bones instead, so
    it sees neither the estimated bone lengths nor where the built skeleton points its bones
    (a rig's convention the rotations are relative to): this is the error of the joints a user
    of the capture gets. Translation is not in it (``root_err_m``).
    """
    return {"own_mpjpe_mm": float(mpjpe_mm(pred_joints_world, gt_joints_world).mean()),
            "own_pa_mpjpe_mm": float(pa_mpjpe_mm(pred_joints_world, gt_joints_world).mean()),
            "own_joint_mpjpe_mm": joint_mpjpe_mm(pred_joints_world, gt_joints_world)}


FOOT_JOINTS = (7, 8, 10, 11)  # SMPL ankles and feet


def foot_skate_mm(joints_world: torch.Tensor, contact_m: float = 0.05) -> float:
    """Mean horizontal slide (mm per frame) of foot joints while on the ground: a foot joint is
    in contact when it is within ``contact_m`` of the sequence's floor (the 5th percentile of
    the lowest foot joint's height); world frame, Y up, metres in."""
    feet = joints_world[:, list(FOOT_JOINTS)]
    floor = torch.quantile(feet[..., 1].min(-1).values, 0.05)
    slide = (feet[1:, :, [0, 2]] - feet[:-1, :, [0, 2]]).norm(dim=-1)
    contact = (feet[1:, :, 1] < floor + contact_m) & (feet[:-1, :, 1] < floor + contact_m)
    return float(1000 * slide[contact].mean()) if bool(contact.any()) else 0.0


def translation_metrics(
    pred_trans: torch.Tensor, gt_trans: torch.Tensor, pred_joints: torch.Tensor, gt_joints: torch.Tensor,
    fps: float,
) -> dict:
    """Root translation errors (world, metres) with the first frame's position aligned:
    ``root_err_m`` the mean distance over the sequence, ``root_err_1s_m`` the mean error of the
    displacement over one second (drift rate, TransPose-style), plus foot skating (mm/frame) of
    the prediction and of the ground truth for reference."""
    p = pred_trans - pred_trans[:1]
    g = gt_trans - gt_trans[:1]
    k = max(1, int(round(fps)))
    out = {"root_err_m": float((p - g).norm(dim=-1).mean())}
    if len(p) > k:
        out["root_err_1s_m"] = float(((p[k:] - p[:-k]) - (g[k:] - g[:-k])).norm(dim=-1).mean())
    else:
        out["root_err_1s_m"] = None
    out["foot_skate_mm"] = foot_skate_mm(pred_joints)
    out["gt_foot_skate_mm"] = foot_skate_mm(gt_joints)
    return out


def metrics_summary(res: dict) -> str:
    """The means of an evaluation (:func:`diffcap.eval.run.evaluate`) in one line."""
    basis = (f" [{'/'.join(res['conditions'])}, keypoints {'/'.join(res['keypoints'])}, "
             f"body {'/'.join(res['body'])}]" if "keypoints" in res else "")
    return (f"{res['method']}{basis}: {res['sequences']} sequences, {res['frames']} frames, "
            f"MPJPE {res['mpjpe_mm']:.1f} mm, PA-MPJPE {res['pa_mpjpe_mm']:.1f} mm, "
            f"JDM {res['jdm_mpjpe_mm']:.1f} mm, jitter {res['jitter']:.2f} km/s^3, "
            f"root {res['root_err_m']:.3f} m (1 s drift {res['root_err_1s_m'] or float('nan'):.3f} m), "
            f"foot skate {res['foot_skate_mm']:.1f} mm/frame (truth {res['gt_foot_skate_mm']:.1f})"
            + (f", bones {res['bone_err_mm']:.0f} mm off (max {res['bone_err_max_mm']:.0f})"
               if "bone_err_mm" in res else "")
            + (f", on its own skeleton MPJPE {res['own_mpjpe_mm']:.1f} mm (PA {res['own_pa_mpjpe_mm']:.1f})"
               if "own_mpjpe_mm" in res else ""))
