"""Keypoint refinement: the captured pose nudged, frame by frame, to reproject onto the 2D
keypoints — our version of the SMPLify step the authors run on 2D keypoints + IMU orientations
before scoring AIST++ and TotalCapture (their evaluation code, not described in the paper).

The diffusion models read the camera only through one condition token per 60-frame window, which
keeps them robust when the camera fails but leaves the per-frame image evidence mostly unused.
This step uses it directly, and only where it is trustworthy:

- **Unknowns.** Per frame, small rotation corrections ``phi`` (axis-angle, radians) right-multiplied
  onto the local rotations of the joints that move the 12 limb keypoints (spine, collars,
  shoulders, elbows, hips, knees). The root orientation stays the pelvis IMU's; the camera-frame
  root position starts from its closed-form solve (translation-only PnP, as the translation
  tracker does) and is then refined with the rotations as three more unknowns.
- **Keypoint term.** For each of the 12 limb landmarks that ARE skeleton joints
  (:data:`~diffcap.indices.LANDMARK_JOINTS`): the algebraic reprojection residual
  ``(X + t)_xy - uv (X + t)_z`` in METRES at the point's depth (``uv`` on the camera's Z = 1
  plane, ``X`` the joint relative to the pelvis in camera axes), under a Geman-McClure kernel of
  scale ``kernel_m``, weighted by the detector confidence. A keypoint that disagrees with the
  captured pose by much more than the kernel (a bad detection, heavy noise) pulls with almost
  no force, so the diffusion estimate stands.
- **Priors.** ``prior`` · |phi|² (stay at the diffusion estimate) and ``imu`` · ‖R_bone − R_imu‖²_F
  for the valid forearm, lower-leg and head sensors (their world orientations are measured).
- **Jitter gate.** Independent per-frame fits copy a detector's frame-to-frame noise into the
  pose. Each landmark's noise is therefore measured causally from its own track: the robust
  spread of its second difference over the last ``history`` frames, in units of the body's
  image size (smooth human motion at 60 fps moves a landmark's second difference by well under
  1 % of the body's size, detector noise by several %). Its weight is multiplied by
  ``1 / (1 + (sigma / jitter_ref)²)``: clean keypoints keep their full weight, jittery ones fade.
- **Gating.** A frame is refined only with at least ``min_points`` limb keypoints of confidence
  ≥ ``min_conf``; other frames (out of view, occluded, no camera) are returned unchanged.

Every frame is solved on its own from its own and its past keypoints, so a live stream that
hands over ``history`` past frames refines exactly as offline capture does.
Units: metres, radians; frames named per argument.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.geometry import axis_angle_to_matrix, matrix_to_axis_angle
from diffcap.indices import LANDMARK_JOINTS, NON_PELVIS_IMU_JOINTS, PARENTS
from diffcap.sensors.keypoint_geometry import keypoint_jitter, projection_rows, solve_root

#: Joints whose local rotation may be corrected: the chains from the pelvis to the 12 limb
#: keypoints (spine1-3, collars, shoulders, elbows; hips, knees).
FREE_JOINTS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 9, 13, 14, 16, 17, 18, 19)
#: Skeleton joint carrying each of the first five IMUs (left/right forearm, left/right lower leg,
#: head); the sixth, the pelvis, fixes the root orientation.
_LANDMARKS = tuple(LANDMARK_JOINTS)
_LM_JOINTS = tuple(LANDMARK_JOINTS[i] for i in _LANDMARKS)


@dataclass(frozen=True)
class RefineConfig:
    iters: int = 5
    """Gauss-Newton iterations (robust weights re-computed at each, IRLS)."""
    max_step: float = 0.3
    """Largest rotation change of one joint in one iteration (radians)."""
    kernel_m: float = 0.02
    """Geman-McClure scale of the reprojection residual, metres at the keypoint's depth."""
    prior: float = 0.005
    """Weight of |phi|² (m² per rad²): how firmly the diffusion estimate is kept."""
    imu: float = 0.003
    """Weight of the squared Frobenius distance of a sensed bone to its IMU orientation (m²)."""
    min_conf: float = 0.5
    """Keypoints below this confidence are ignored."""
    min_points: int = 6
    """Fewest confident limb keypoints for a frame to be refined."""
    history: int = 15
    """Past frames whose second differences measure a landmark's jitter."""
    jitter_ref: float = 0.005
    """Landmark jitter (standard deviation, fraction of the body's image size) at which a
    keypoint's weight is halved."""

    def __post_init__(self) -> None:
        for name in ("iters", "min_points"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"refine {name} must be a non-negative integer, got {getattr(self, name)!r}")
        if not isinstance(self.history, int) or self.history < 1:
            raise ValueError(f"refine history must be an integer >= 1, got {self.history!r}")
        for name in ("max_step", "kernel_m", "jitter_ref"):
            if not getattr(self, name) > 0:
                raise ValueError(f"refine {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("prior", "imu"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"refine {name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.min_conf <= 1.0:
            raise ValueError(f"refine min_conf must be in [0, 1], got {self.min_conf!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _ancestors(j: int) -> list[int]:
    """The joints above ``j``, its parent first, up to the pelvis."""
    out = []
    while j:
        j = PARENTS[j]
        out.append(j)
    return out


def _levels() -> list[tuple[list[int], list[int]]]:
    """The joints the refinement needs (every one on a path from the pelvis to a limb keypoint
    or a sensed bone), by depth in the tree: (joints, index of each one's parent in the level
    above)."""
    need = sorted({a for j in (*_LM_JOINTS, *NON_PELVIS_IMU_JOINTS) for a in (j, *_ancestors(j))})
    levels: list[tuple[list[int], list[int]]] = [([0], [])]
    for d in range(1, max(len(_ancestors(j)) for j in need) + 1):
        joints = [j for j in need if len(_ancestors(j)) == d]
        levels.append((joints, [levels[-1][0].index(PARENTS[j]) for j in joints]))
    return levels


_LEVELS = _levels()
_ORDER = [j for joints, _ in _LEVELS for j in joints]
_LM_AT = [_ORDER.index(j) for j in _LM_JOINTS]
_IMU_AT = [_ORDER.index(j) for j in NON_PELVIS_IMU_JOINTS]
_FREE_AT = torch.tensor([_ORDER.index(j) for j in FREE_JOINTS])


def _pairs(targets, with_self: bool) -> tuple[Tensor, Tensor]:
    """(target index, free-joint index) of every non-zero Jacobian block: a point moves with
    every free joint strictly above it, a bone also turns with its own joint."""
    pairs = [(i, f) for i, k in enumerate(targets) for f, j in enumerate(FREE_JOINTS)
             if j in _ancestors(k) or (with_self and j == k)]
    return tuple(torch.tensor(x) for x in zip(*pairs, strict=True))  # type: ignore[return-value]


_KP_I, _KP_F = _pairs(_LM_JOINTS, with_self=False)
_IMU_B, _IMU_F = _pairs(NON_PELVIS_IMU_JOINTS, with_self=True)


def _fk_level_batched(local: Tensor, offsets: Tensor) -> tuple[Tensor, Tensor]:
    """Global rotations (..., J, 3, 3) and positions (..., J, 3), pelvis at the origin, of the
    needed joints in ``_ORDER``: one batched product per tree level instead of one per joint
    (the optimisation loop is dominated by per-operation overhead)."""
    rot = local[..., :1, :, :]
    pos = torch.zeros_like(local[..., :1, :, 0])
    rots, poss = [rot], [pos]
    for joints, parent in _LEVELS[1:]:
        p_rot, p_pos = rot[..., parent, :, :], pos[..., parent, :]
        pos = p_pos + (p_rot @ offsets[joints, :, None])[..., 0]
        rot = p_rot @ local[..., joints, :, :]
        rots.append(rot)
        poss.append(pos)
    return torch.cat(rots, -3), torch.cat(poss, -2)


def refine_pose(
    local_rot: Float[Tensor, "frames 24 3 3"],
    offsets: Float[Tensor, "24 3"],
    cam_R: Float[Tensor, "3 3"],
    kp_z1: Float[Tensor, "frames 33 3"],
    imu_ori: Float[Tensor, "frames 6 3 3"] | None = None,
    imu_valid: Float[Tensor, "frames 6"] | None = None,
    config: RefineConfig | None = None,
    kp_history: Float[Tensor, "past 33 3"] | None = None,
) -> Float[Tensor, "frames 24 3 3"]:
    """Refined local rotations (the root's, world, left as given).

    ``local_rot``: local rotations with the root the pelvis orientation in the WORLD; ``offsets``
    the subject's rest offsets (metres); ``cam_R`` world -> camera; ``kp_z1`` keypoints on the
    camera's Z = 1 plane (x, y) with confidence; ``imu_ori`` world bone orientations of the six
    sensors (order of :data:`NON_PELVIS_IMU_JOINTS` + pelvis), ``imu_valid`` which are usable;
    ``kp_history`` the keypoints of the frames just before (Z = 1 plane, for the jitter gate;
    a stream passes them, offline capture starts at the sequence's first frame).
    """
    cfg = config or RefineConfig()
    local0 = local_rot.detach().float()
    kp = torch.nan_to_num(kp_z1.float())[:, list(_LANDMARKS)]
    conf = kp[..., 2].clamp(0.0, 1.0)
    w = torch.where(conf >= cfg.min_conf, conf, torch.zeros_like(conf))
    todo = (w > 0).sum(-1) >= cfg.min_points
    if local_rot.shape[0] == 0 or not bool(todo.any()) or cfg.iters <= 0:
        return local_rot.clone()
    past = (torch.zeros(0, len(_LANDMARKS), 3) if kp_history is None
            else torch.nan_to_num(kp_history.float())[:, list(_LANDMARKS)])
    jitter = keypoint_jitter(torch.cat([past, kp]), cfg.min_conf, cfg.history)[len(past):]
    w = w / (1.0 + (jitter / cfg.jitter_ref) ** 2)
    sel = todo.nonzero()[:, 0]
    base, uv, w = local0[sel], kp[sel, :, :2], w[sel]
    R = cam_R.float()
    offs = offsets.float()
    imu_R = imu_ok = None
    if imu_ori is not None:
        imu_R = torch.nan_to_num(imu_ori.float()[sel][:, : len(NON_PELVIS_IMU_JOINTS)])
        ok = torch.isfinite(imu_ori[sel][:, : len(NON_PELVIS_IMU_JOINTS)]).flatten(-2).all(-1)
        if imu_valid is not None:
            ok = ok & torch.as_tensor(imu_valid)[sel][:, : len(NON_PELVIS_IMU_JOINTS)].bool()
        imu_ok = ok.float()
    phi = _gauss_newton(base, offs, R, uv, w, imu_R, imu_ok, cfg)
    out = local_rot.clone()
    out[sel] = _corrected(base, phi).to(out.dtype)
    return out


def _corrected(base: Tensor, phi: Tensor) -> Tensor:
    """``base`` (n, 24, 3, 3) with the free joints' local rotations right-multiplied by exp(phi)."""
    local = base.clone()
    local[:, list(FREE_JOINTS)] = base[:, list(FREE_JOINTS)] @ axis_angle_to_matrix(phi)
    return local


def _skew(v: Tensor) -> Tensor:
    z = torch.zeros_like(v[..., 0])
    return torch.stack([torch.stack([z, -v[..., 2], v[..., 1]], -1),
                        torch.stack([v[..., 2], z, -v[..., 0]], -1),
                        torch.stack([-v[..., 1], v[..., 0], z], -1)], -2)


@torch.no_grad()
def _gauss_newton(base, offs, R, uv, w, imu_R, imu_ok, cfg: RefineConfig) -> Tensor:
    """Corrections phi (n, F, 3) minimising, per frame,
    Σ w ρ(|e|²) + imu Σ ‖R_bone − R_imu‖²_F + prior |phi|², ρ(s) = k² s / (s + k²) (Geman-McClure),
    by Gauss-Newton with iteratively re-weighted keypoints and the camera-frame root ``t`` as
    three more unknowns (started at its closed-form solve). Jacobians are analytic: turning
    joint j by a small delta (its local frame) moves a point p below it by
    ``-[p - p_j]x G_j delta`` and turns a bone below it by ``G_j delta`` (world frame)."""
    n, F = base.shape[0], len(FREE_JOINTS)
    dim = 3 * F + 3
    k2 = cfg.kernel_m**2
    A = projection_rows(uv)  # (n, 12, 2, 3) d e / d P
    AC = A @ R  # d e / d p (p in world axes, pelvis at the origin)
    eye = torch.eye(dim)
    phi = torch.zeros(n, F, 3)
    t = None
    for _ in range(cfg.iters):
        glob, pos = _fk_level_batched(_corrected(base, phi), offs)
        p = pos[:, _LM_AT]
        X = p @ R.T
        if t is None:
            t = solve_root(X, uv, w)
        P = X + t[:, None]
        e = P[..., :2] - uv * P[..., 2:]  # (n, 12, 2) metres at the point's depth
        s = (e * e).sum(-1)
        omega = w * k2 * k2 / (s + k2) ** 2  # IRLS weight of the Geman-McClure kernel
        Jp = -_skew(p[:, _KP_I] - pos[:, _FREE_AT[_KP_F]]) @ glob[:, _FREE_AT[_KP_F]]  # (n, pairs, 3, 3)
        J = torch.zeros(n, len(_LM_JOINTS), F, 2, 3)
        J[:, _KP_I, _KP_F] = AC[:, _KP_I] @ Jp
        J = torch.cat([J.permute(0, 1, 3, 2, 4).reshape(n, -1, 2, 3 * F), A], -1)  # (n, 12, 2, dim)
        Jw = J * omega[..., None, None]
        H = torch.einsum("npai,npaj->nij", Jw, J)
        g = torch.einsum("npai,npa->ni", Jw, e)
        if imu_R is not None and cfg.imu > 0:
            r = matrix_to_axis_angle(glob[:, _IMU_AT] @ imu_R.transpose(-1, -2))  # (n, 5, 3) world
            Ji = torch.zeros(n, len(NON_PELVIS_IMU_JOINTS), F, 3, 3)
            Ji[:, _IMU_B, _IMU_F] = glob[:, _FREE_AT[_IMU_F]]
            Ji = torch.cat([Ji.permute(0, 1, 3, 2, 4).reshape(n, -1, 3, 3 * F),
                            torch.zeros(n, len(NON_PELVIS_IMU_JOINTS), 3, 3)], -1)
            wi = (2.0 * cfg.imu * imu_ok)[..., None, None]  # ‖R1 - R2‖²_F ≈ 2 θ²
            H = H + torch.einsum("nbai,nbaj->nij", Ji * wi, Ji)
            g = g + torch.einsum("nbai,nba->ni", Ji * wi, r)
        H[:, : 3 * F, : 3 * F] += cfg.prior * torch.eye(3 * F)
        g[:, : 3 * F] += cfg.prior * phi.reshape(n, -1)
        dx = -torch.linalg.solve(H + 1e-6 * eye, g)
        step = dx[:, : 3 * F].reshape(n, F, 3)
        norm = step.norm(dim=-1, keepdim=True)
        step = step * (cfg.max_step / norm.clamp_min(cfg.max_step))
        phi = phi + step
        t = t + dx[:, 3 * F :]
    return phi
