"""The feet turned onto the camera's heel and toe keypoints, after the per-frame refinement.

No sensor sits on a foot: its orientation (the ankle joint's local rotation) is the Pose
Diffusion Model's guess, and the refinement (:mod:`diffcap.inference.refine`) fits only the 12
limb keypoints, which end at the ankles. MediaPipe also reports each foot's heel and toe tip
(landmarks 29-32). This step corrects each ankle's local rotation by a small rotation ``phi``
(axis-angle, radians, the ankle's local frame) so that the foot's heel and toe points reproject
onto them:

- **Points.** The heel is fixed in the ankle's frame, the toe tip in the foot joint's, at the
  neutral body's offsets scaled to the body (:data:`diffcap.sensors.keypoints.FOOT_POINTS`, the
  same points the synthesis draws).
- **Relative to the ankle keypoint.** The ankle is first moved, at its depth, onto its own
  keypoint's ray: the foot's points are fitted to where they sit *relative to the ankle* in the
  image, so the ankle's own position error (the refinement's business, and an error a detector
  shares between ankle, heel and toe) does not turn the foot.
- **Residual and kernel.** The algebraic reprojection residual ``P_xy − uv P_z`` (metres at the
  point's depth) under a Geman-McClure kernel of scale ``feet_kernel_m``, weighted by confidence;
  prior ``feet_prior`` · |phi|² (m² per rad²) keeps the diffusion's foot where the camera says
  little (a foot seen end-on, one point missing).
- **Gates.** A foot is fitted only where its ankle, heel and toe keypoints are all confident
  (``min_conf``) and the ankle keypoint lies within ``feet_gate_m`` (metres at its depth) of the
  pose's ankle: a swapped or wrong person's legs are left alone.

Per frame and from that frame's keypoints alone, so a stream fits as offline capture does.
Units: metres, radians; camera axes inside, local rotations in and out.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.body.skeleton import forward_kinematics
from diffcap.geometry.rotations import axis_angle_to_matrix_direct, skew
from diffcap.indices import LANDMARK_JOINTS, MEDIAPIPE_INDEX, PARENTS
from diffcap.sensors._body import body_scale
from diffcap.sensors.keypoint_geometry import projection_rows, solve_root
from diffcap.sensors.keypoints import FOOT_POINTS

#: Per foot: (ankle joint, foot joint, ankle landmark, heel landmark, toe landmark).
FEET: tuple[tuple[int, int, int, int, int], ...] = tuple(
    (ankle, foot, MEDIAPIPE_INDEX[f"{side}_ankle"], MEDIAPIPE_INDEX[f"{side}_heel"],
     MEDIAPIPE_INDEX[f"{side}_foot_index"])
    for side, ankle, foot in (("left", 7, 10), ("right", 8, 11))
)
_LIMB_LM = tuple(sorted(LANDMARK_JOINTS))
_LIMB_J = tuple(LANDMARK_JOINTS[i] for i in _LIMB_LM)


def _robust_root(X: Tensor, uv: Tensor, conf: Tensor, min_conf: float, kernel_m: float,
                 iters: int = 3) -> Tensor:
    """(n, 3) camera-frame root (metres) of the limb joints ``X`` (n, 12, 3, camera axes, pelvis
    at 0) on their keypoints ``uv`` (n, 12, 2, Z = 1 plane) of confidence ``conf``: the
    closed-form solve, re-weighted ``iters`` times by Geman-McClure at ``kernel_m``, so that one
    keypoint far off (a swapped ankle) does not move it, nor the other foot's fit with it."""
    w0 = torch.where(conf >= min_conf, conf, torch.zeros(()))
    w, k2 = w0, kernel_m**2
    for _ in range(iters):
        t = solve_root(X, uv, w)
        P = X + t[:, None]
        r2 = ((P[..., :2] - uv * P[..., 2:]) ** 2).sum(-1)
        w = w0 * (k2 / (k2 + r2)) ** 2
    return solve_root(X, uv, w)


def fit_feet(
    local_rot: Float[Tensor, "frames 24 3 3"],
    offsets: Float[Tensor, "24 3"],
    cam_R: Float[Tensor, "3 3"],
    kp_z1: Float[Tensor, "frames 33 3"],
    prior: float,
    kernel_m: float,
    gate_m: float,
    min_conf: float,
    iters: int = 4,
    max_step: float = 0.3,
) -> Float[Tensor, "frames 24 3 3"]:
    """``local_rot`` with each foot's ankle rotation fitted to its heel and toe keypoints.

    ``local_rot`` local rotations, the root the pelvis's WORLD orientation; ``offsets`` the rest
    offsets the pose is built on (metres, parent frames); ``cam_R`` world -> camera; ``kp_z1``
    the 33 keypoints on the camera's Z = 1 plane with confidence. The root's camera-frame
    position is the closed-form solve on the 12 limb keypoints (as the refinement's start),
    robustly re-weighted (:func:`_robust_root`).
    ``prior``, ``kernel_m``, ``gate_m``, ``min_conf``: the module's terms; ``iters``
    Gauss-Newton steps, each joint's step at most ``max_step`` radians."""
    out = local_rot.clone()
    n = local_rot.shape[0]
    if n == 0 or iters <= 0:
        return out
    kp = torch.nan_to_num(kp_z1.float())
    conf = kp[..., 2]
    uv = kp[..., :2]
    L = local_rot.float()
    offs = offsets.float()
    glob, joints = forward_kinematics(L, offs)  # world orientation, pelvis at the origin
    R = cam_R.float()
    Gc = R @ glob  # (n, 24, 3, 3) camera axes
    Xc = joints @ R.T
    t = _robust_root(Xc[:, list(_LIMB_J)], uv[:, list(_LIMB_LM)], conf[:, list(_LIMB_LM)], min_conf, gate_m)
    scale = body_scale(offs)
    k2 = kernel_m**2
    eye = torch.eye(3)
    for ankle, foot, lm_a, lm_h, lm_t in FEET:
        A = Xc[:, ankle] + t  # (n, 3) the pose's ankle, camera axes
        za = A[:, 2:]
        ok = (conf[:, [lm_a, lm_h, lm_t]] >= min_conf).all(-1) & (za[:, 0] > 1e-3)
        A_on_ray = torch.cat([uv[:, lm_a] * za, za], -1)  # the ankle moved onto its keypoint's ray
        ok &= (A_on_ray - A).norm(dim=-1) <= gate_m
        if not bool(ok.any()):
            continue
        idx = ok.nonzero()[:, 0]
        A0, G_parent, L_ankle, L_foot = A_on_ray[idx], Gc[idx, PARENTS[ankle]], L[idx, ankle], L[idx, foot]
        heel, toe = (FOOT_POINTS[lm].to(offs) * scale for lm in (lm_h, lm_t))
        # the two points in the ankle's local frame: the heel, and the toe through the foot joint
        v = torch.stack([heel.expand(len(idx), 3), offs[foot] + (L_foot @ toe[:, None])[..., 0]], 1)
        target = uv[idx][:, [lm_h, lm_t]]  # (m, 2, 2)
        rows = projection_rows(target)  # (m, 2, 2, 3)
        w = conf[idx][:, [lm_h, lm_t]].clamp(0.0, 1.0)  # (m, 2)
        phi = torch.zeros(len(idx), 3)
        for _ in range(iters):
            G = G_parent @ L_ankle @ axis_angle_to_matrix_direct(phi)  # (m, 3, 3) the ankle, camera axes
            P = A0[:, None] + (G[:, None] @ v[..., None])[..., 0]  # (m, 2, 3)
            e = P[..., :2] - target * P[..., 2:]  # (m, 2, 2) metres at depth
            r2 = (e * e).sum(-1)
            irls = w * k2 * k2 / (k2 + r2) ** 2  # Geman-McClure
            Jp = -(G[:, None] @ skew(v))  # (m, 2, 3, 3) d P / d phi
            J = rows @ Jp  # (m, 2, 2, 3)
            H = (irls[..., None, None] * J.transpose(-1, -2) @ J).sum(1) + prior * eye
            g = (irls[..., None] * (J.transpose(-1, -2) @ e[..., None])[..., 0]).sum(1) + prior * phi
            step = torch.linalg.solve(H, g[..., None])[..., 0]
            norm = step.norm(dim=-1, keepdim=True)
            phi = phi - step * (max_step / norm.clamp_min(max_step))
        out[idx, ankle] = (L_ankle @ axis_angle_to_matrix_direct(phi)).to(out.dtype)
    return out
