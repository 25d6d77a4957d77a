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
  plane, ``X`` the joint relative to the pelvis in camera axes), under a robust kernel
  (Geman-McClure, or Cauchy with ``kernel_shape``) of scale ``kernel_m``, weighted by the
  detector confidence. A keypoint that disagrees with the
  captured pose by much more than the kernel (a bad detection, heavy noise) pulls with almost
  no force, so the diffusion estimate stands. With ``kernel_adapt`` the scale of each frame
  grows with the median residual of its keypoints (the diffusion pose far off everywhere:
  follow the camera further), between ``kernel_m`` and ``kernel_max_m``.
- **Where the diffusion is unsure** (``unsure_mm``): frames whose JDM windows disagree (the
  causal running median of their mean joint distance, measured free by the cross-fade) are
  fitted with the Cauchy kernel, which keeps pulling a pose that is many centimetres off,
  unless the camera disagrees with the IMUs or the legs' keypoints fit better swapped
  (:func:`legs_swapped`).
- **Priors.** ``prior`` · |phi|² (stay at the diffusion estimate) and ``imu`` · ‖R_bone − R_imu‖²_F
  for the valid forearm, lower-leg and head sensors (their world orientations are measured).
- **Jitter gate.** Independent per-frame fits copy a detector's frame-to-frame noise into the
  pose. Each landmark's noise is therefore measured causally from its own track: the robust
  spread of its second difference over the last ``history`` frames, in units of the body's
  image size (smooth human motion at 60 fps moves a landmark's second difference by well under
  1 % of the body's size, detector noise by several %). Its weight is multiplied by
  ``1 / (1 + (sigma / jitter_ref)²)``: clean keypoints keep their full weight, jittery ones fade.
- **Feet** (``feet``, off unless asked): then each foot turned onto its heel and toe keypoints
  (:mod:`diffcap.inference.feet`).
- **Gating.** A frame is refined only with at least ``min_points`` limb keypoints of confidence
  ≥ ``min_conf``; other frames (out of view, occluded, no camera) are returned unchanged.

Every frame is solved on its own from its own and its past keypoints, so a live stream that
hands over ``history`` past frames refines exactly as offline capture does.
Units: metres, radians; frames named per argument.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, replace

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.geometry.rotations import axis_angle_to_matrix_direct, matrix_to_axis_angle_direct
from diffcap.indices import LANDMARK_JOINTS, NON_PELVIS_IMU_JOINTS, PARENTS
from diffcap.inference.feet import fit_feet
from diffcap.sensors.keypoint_geometry import keypoint_jitter, projection_rows, solve_root

#: Joints whose local rotation may be corrected: the chains from the pelvis to the 12 limb
#: keypoints (spine1-3, collars, shoulders, elbows; hips, knees).
FREE_JOINTS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 9, 13, 14, 16, 17, 18, 19)
#: Skeleton joint carrying each of the first five IMUs (left/right forearm, left/right lower leg,
#: head); the sixth, the pelvis, fixes the root orientation.
_LANDMARKS = tuple(LANDMARK_JOINTS)
#: The robust kernels of the keypoint residuals (RefineConfig.kernel_shape).
KERNEL_SHAPES = ("geman-mcclure", "cauchy")
_LM_JOINTS = tuple(LANDMARK_JOINTS[i] for i in _LANDMARKS)


@dataclass(frozen=True)
class RefineConfig:
    iters: int = 5
    """Gauss-Newton iterations (robust weights re-computed at each, IRLS)."""
    max_step: float = 0.3
    """Largest rotation change of one joint in one iteration (radians)."""
    kernel_m: float = 0.02
    """Scale of the robust kernel (``kernel_shape``) of the reprojection residual, metres at the
    keypoint's depth (with ``kernel_adapt``: the smallest scale)."""
    kernel_adapt: float = 0.0
    """0: the scale is ``kernel_m`` in every frame. Above 0: each frame's scale is this multiple
    of the median residual of its confident keypoints against the diffusion pose (the first
    iteration's), clamped to [``kernel_m``, ``kernel_max_m``]: where the whole pose is off (unseen
    motion) the fit follows the camera further, where it sits on the keypoints the kernel stays
    narrow against the detector's noise; a few wrong keypoints do not move a median. Per frame,
    so a stream refines as offline capture does."""
    kernel_max_m: float = 0.06
    """With ``kernel_adapt``: the largest scale (metres at the keypoint's depth)."""
    kernel_agree_deg: float = 0.0
    """With ``kernel_adapt``: widen a frame's kernel only where the camera shows the subject,
    i.e. where the angle between a forearm's or lower leg's direction in the image as the
    keypoints draw it and as its IMU measures it (projected) is at most this many degrees for
    more than half of the limbs counted and at least two (a wrong person's or a swapped
    detection's limbs point elsewhere); other frames, and every frame without IMU
    orientations, keep ``kernel_m`` (and, with ``unsure_mm``, ``kernel_shape``). 0: no check."""
    kernel_limb_adapt: float = 0.0
    """0: a frame's keypoints share its kernel scale. Above 0: each arm's and leg's elbow and wrist
    (knee and ankle) keypoints get at least this multiple of their own mean residual as their
    scale (clamped to [``kernel_m``, ``kernel_limb_max_m``]) where the limb's sensed segment
    (forearm, lower leg) as the keypoints draw it agrees with its IMU within
    ``kernel_agree_deg`` (or 15° where that is 0), the frame's segments agree as a body
    (:func:`camera_agrees`' rule: another person's limbs seldom do) and the legs do not fit
    better swapped: a limb the camera shows displaced, its sensor's direction confirmed, while
    the rest of the body sits on its keypoints (the case it is for, not a further check: the
    frame's median residual small, an unseen gesture with one arm, an unseen leg motion). A
    clock offset between camera and IMUs also displaces a fast limb's keypoints along its own
    direction, and such a limb takes its scale too. Per frame, so a stream refines as offline
    capture does."""
    kernel_limb_max_m: float = 0.08
    """With ``kernel_limb_adapt``: the largest per-limb scale (metres at the keypoint's depth)."""
    kernel_limb_from_m: float = 0.0
    """With ``kernel_limb_adapt``: only a limb whose keypoints' mean residual is above this
    (metres at depth) takes its own scale: a displacement beyond the detector's own error (2-3
    cm of drift) rather than the drift itself. 0: every agreeing limb."""
    kernel_shape: str = "geman-mcclure"
    """The robust kernel of the keypoint residual ``r`` at scale ``k``: ``"geman-mcclure"``
    (IRLS weight ``k⁴ / (k² + r²)²``: a keypoint far off pulls with almost no force) or
    ``"cauchy"`` (``k² / (k² + r²)``: its pull falls off as ``k² / r``, so a pose off by many
    centimetres is still drawn toward its keypoints). The per-frame fit only: the static limb
    fit (``limb_kernel_m``) and the body estimate keep Geman-McClure."""
    unsure_mm: float = 0.0
    """0: every frame's kernel is ``kernel_shape``. Above 0: where the diffusion is unsure of
    the frame, the kernel is ``unsure_shape`` instead. Unsure: the JDM's two overlapping windows
    put the frame's joints far apart, i.e. the causal running median over the last
    ``unsure_frames`` frames of their mean distance
    (:attr:`~diffcap.inference.sliding.CrossFader.disagreement_mm`, mm) is above this. On trained
    motion the windows agree to about 10 mm, on unseen motion (ACCAD, CMU) they disagree by
    40-60 mm while the pose is several centimetres off: there the wider kernel follows the camera
    further, and elsewhere the narrow one keeps the detector's noise out (docs/refinement.md,
    "Session 23"). Free: the windows are sampled anyway. Per frame and causal, so a stream
    refines as offline capture in mode "window" does. With ``kernel_agree_deg`` only frames
    whose camera agrees with the IMUs switch (a left/right swap or another person in the
    keypoints also makes the windows disagree, and the wider kernel would follow them)."""
    unsure_frames: int = 120
    """With ``unsure_mm``: frames of the running median (the frame itself and those before it)."""
    unsure_shape: str = "cauchy"
    """With ``unsure_mm``: the kernel of the frames the diffusion is unsure of (``kernel_shape``'s
    choices)."""
    prior: float = 0.005
    """Weight of |phi|² (m² per rad²): how firmly the diffusion estimate is kept."""
    unsure_kernel_m: float = 0.0
    """With ``unsure_mm``: the smallest kernel scale (metres) of the frames that take the unsure
    kernel (their adaptive scale, raised to this where it is smaller); an estimate its own windows
    disagree on may be off by more than the detector's noise. 0: the adaptive scale alone."""
    unsure_kernel_from_mm: float = 0.0
    """With ``unsure_kernel_m``: the floor applies only to the unsure frames whose running median
    disagreement is above this (mm), a second, higher level of doubt. 0: every unsure frame."""
    unsure_prior_power: float = 0.0
    """With ``unsure_mm``: the frames that take the unsure kernel (not those whose legs fit better
    swapped) keep the diffusion estimate less firmly, the more its windows disagree: their
    prior is ``prior · (unsure_mm / d)^power``, ``d`` the frame's running median disagreement
    (mm, above ``unsure_mm`` there). 2 treats the disagreement as the estimate's standard
    deviation and the prior as its precision. 0: ``prior`` everywhere."""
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
    feet: bool = False
    """After the per-frame fit, turn each foot (its ankle's local rotation) onto its heel and toe
    keypoints, relative to its ankle keypoint (:mod:`diffcap.inference.feet`; the frames the
    per-frame fit refined)."""
    feet_prior: float = 0.003
    """With ``feet``: weight of |phi|² of the foot's correction (m² per rad²; the larger of the
    two measured, docs/refinement.md "Session 32")."""
    feet_kernel_m: float = 0.03
    """With ``feet``: Geman-McClure scale of the heel and toe residuals (metres at the point's depth)."""
    feet_gate_m: float = 0.15
    """With ``feet``: a foot is fitted only where its ankle keypoint lies within this distance
    (metres at its depth) of the pose's ankle (a swapped or wrong person's legs are not)."""
    limb_fit: bool = False
    """Before the per-frame fit, correct each upper arm by a static rotation, fitted with the
    arm's two lengths and a shift of its shoulder to all frames' shoulder, elbow and wrist
    keypoints at once (:mod:`diffcap.inference.limb_fit`; causal in a stream)."""
    limb_fit_legs: bool = False
    """With ``limb_fit``, also each thigh (its shin's IMU orientation kept), with the leg's two
    lengths and a shift of its hip joint, from the hip, knee and ankle keypoints."""
    limb_fit_torso: bool = False
    """With ``limb_fit``, also a static lean of the torso (the upper body turned about spine1,
    every orientation above it kept), from the shoulder keypoints, before the limbs."""
    limb_torso_prior: float = 3.0
    """Weight of |lean|² of the torso's static lean (m² per rad²), scaled like a leg's priors."""
    limb_corr_frames: float = 8.0
    """Frames over which the legs' and the torso's residuals count as one independent sample in
    the static fit: their priors grow with the frames beyond it (the pose's own errors are
    correlated in time)."""
    limb_prior: float = 1.0
    """Weight of |psi|² of the static arm rotations (m² per rad²)."""
    limb_length_prior: float = 1.0
    """Weight of (L - L_body)² of the arms' fitted lengths (m² per m²)."""
    limb_shift_prior: float = 1.0
    """Weight of |d|² of the shoulder joint's fitted shift (m² per m²)."""
    limb_kernel_m: float = 0.05
    """Geman-McClure scale of the static fit's residuals (metres at the keypoint's depth)."""
    limb_noise_m: float = 0.03
    """Residual spread (metres) at which the static fit's priors have their nominal weight;
    they scale with the residuals' variance over its square (a detector's noise is 2-3 cm)."""

    def __post_init__(self) -> None:
        if not isinstance(self.feet, bool):
            raise ValueError(f"refine feet must be true or false, got {self.feet!r}")
        for name in ("iters", "min_points"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"refine {name} must be a non-negative integer, got {getattr(self, name)!r}")
        for name in ("history", "unsure_frames"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"refine {name} must be an integer >= 1, got {getattr(self, name)!r}")
        positive = ("max_step", "kernel_m", "kernel_max_m", "jitter_ref", "limb_kernel_m", "limb_prior",
                    "limb_length_prior", "limb_shift_prior", "limb_noise_m", "limb_corr_frames",
                    "limb_torso_prior", "feet_prior", "feet_kernel_m", "feet_gate_m", "kernel_limb_max_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"refine {name} must be > 0, got {getattr(self, name)!r}")
        if self.kernel_adapt > 0 and self.kernel_max_m < self.kernel_m:
            raise ValueError(f"refine kernel_max_m ({self.kernel_max_m}) must be >= kernel_m "
                             f"({self.kernel_m})")
        if self.kernel_limb_adapt > 0 and self.kernel_limb_max_m < self.kernel_m:
            raise ValueError(f"refine kernel_limb_max_m ({self.kernel_limb_max_m}) must be >= kernel_m "
                             f"({self.kernel_m})")
        for name in ("kernel_shape", "unsure_shape"):
            if getattr(self, name) not in KERNEL_SHAPES:
                raise ValueError(f"refine {name} must be one of {KERNEL_SHAPES}, got {getattr(self, name)!r}")
        for name in ("prior", "imu", "kernel_adapt", "kernel_limb_adapt", "kernel_limb_from_m",
                     "kernel_agree_deg", "unsure_mm", "unsure_prior_power",
                     "unsure_kernel_m", "unsure_kernel_from_mm"):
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
#: ``_ORDER`` positions read after forward kinematics: free joints, limb keypoints, sensed bones.
_GATHER = torch.tensor([*_FREE_AT.tolist(), *_LM_AT, *_IMU_AT])
_ORDER_T = torch.tensor(_ORDER)
_FREE_T = torch.tensor(FREE_JOINTS)
_LANDMARKS_T = torch.tensor(_LANDMARKS)


def _span(idx: list[int]) -> slice | Tensor:
    """``idx`` as a slice where it is one (a run of consecutive indices, or one index repeated,
    which broadcasts), else as an index tensor: a slice is a view, an index a copy."""
    if idx == list(range(idx[0], idx[0] + len(idx))):
        return slice(idx[0], idx[0] + len(idx))
    if len(set(idx)) == 1:
        return slice(idx[0], idx[0] + 1)
    return torch.tensor(idx)


#: Per tree level below the pelvis: its joints' span in ``_ORDER`` and their parents' in the
#: level above (slices for this skeleton).
_STEPS = [(slice(_ORDER.index(joints[0]), _ORDER.index(joints[0]) + len(joints)), _span(parent))
          for joints, parent in _LEVELS[1:]]


def _pairs(targets, with_self: bool) -> tuple[Tensor, Tensor]:
    """(target index, free-joint index) of every non-zero Jacobian block: a point moves with
    every free joint strictly above it, a bone also turns with its own joint."""
    pairs = [(i, f) for i, k in enumerate(targets) for f, j in enumerate(FREE_JOINTS)
             if j in _ancestors(k) or (with_self and j == k)]
    return tuple(torch.tensor(x) for x in zip(*pairs, strict=True))  # type: ignore[return-value]


_KP_I, _KP_F = _pairs(_LM_JOINTS, with_self=False)
_IMU_B, _IMU_F = _pairs(NON_PELVIS_IMU_JOINTS, with_self=True)


def _jacobian_mask() -> Tensor:
    """(2 · 12 + 3 · 5, 3 F + 3): ones where the stacked Jacobian (rows: x, y per limb keypoint,
    then x, y, z per sensed bone; columns: phi per free joint, then the root ``t``) may be
    non-zero, i.e. the blocks of :func:`_pairs` and ``t`` for every keypoint."""
    nk, F = 2 * len(_LM_JOINTS), len(FREE_JOINTS)
    m = torch.zeros(nk + 3 * len(NON_PELVIS_IMU_JOINTS), 3 * F + 3)
    for i, f in zip(_KP_I.tolist(), _KP_F.tolist(), strict=True):
        m[2 * i : 2 * i + 2, 3 * f : 3 * f + 3] = 1.0
    m[:nk, 3 * F :] = 1.0
    for b, f in zip(_IMU_B.tolist(), _IMU_F.tolist(), strict=True):
        m[nk + 3 * b : nk + 3 * b + 3, 3 * f : 3 * f + 3] = 1.0
    return m


_JAC_MASK = _jacobian_mask()


@functools.lru_cache(maxsize=8)
def _step_constants(prior: float, max_step: float) -> tuple[Tensor, Tensor, Tensor]:
    """Per-config constants of a Gauss-Newton step, made once (never modified): the damping added
    to the normal matrix's diagonal and the prior's weight per unknown (:func:`_priors`), and
    the largest step per joint (F + 1, 1, 1), none for ``t``."""
    F = len(FREE_JOINTS)
    with torch.inference_mode(False):  # ordinary tensors, wherever the first call comes from
        damp, weight = _priors(torch.tensor(prior, dtype=torch.float64))
        lim = torch.tensor([max_step] * F + [1e30])[:, None, None]  # max_step / max(|dx|, 1e30) = 1 for t
    return damp, weight, lim


def _priors(prior: Tensor) -> tuple[Tensor, Tensor]:
    """For a prior weight of shape ``s`` (one, ``()``, or per frame, ``(n,)``): the damping added to
    the normal matrix's diagonal, ``s + (3 F + 3,)`` (``prior`` + 1e-6 on phi, 1e-6 on ``t``), and
    the prior's weight per unknown, ``s + (F + 1, 1)`` (0 on ``t``); float32, summed in float64."""
    F = len(FREE_JOINTS)
    p = prior.double()[..., None]
    damp = torch.cat([(p + 1e-6).expand(*prior.shape, 3 * F), torch.full((*prior.shape, 3), 1e-6,
                                                                          dtype=torch.float64)], -1)
    weight = torch.cat([p.expand(*prior.shape, F), torch.zeros(*prior.shape, 1, dtype=torch.float64)], -1)
    return damp.float(), weight.float()[..., None]


def _fk_plan(local: Tensor, glob: Tensor) -> list[tuple[Tensor, Tensor | None, Tensor, Tensor]]:
    """Forward kinematics of the needed joints in ``_ORDER`` as one batched product per tree level
    (instead of one per joint: the optimisation loop is dominated by per-operation overhead),
    planned once on joint-major buffers: ``local`` (J, ..., 4, 4) the local transforms (the
    pelvis's its orientation, no offset; the others' their local rotation and rest offset from
    the parent, metres), ``glob`` (J, ..., 4, 4) the global ones, its pelvis set by the caller.
    Per level: (parents' globals, their index where not a slice, locals, output), views of the
    buffers; :func:`_fk_level_batched` runs it."""
    plan = []
    above = slice(0, 1)
    for joints, parent in _STEPS:
        if isinstance(parent, slice):
            plan.append((glob[above][parent], None, local[joints], glob[joints]))
        else:
            plan.append((glob[above], parent, local[joints], glob[joints]))
        above = joints
    return plan


def _fk_level_batched(plan: list[tuple[Tensor, Tensor | None, Tensor, Tensor]]) -> None:
    """Run a :func:`_fk_plan`: fill its ``glob`` from its ``local``, level by level."""
    for parents, index, local, out in plan:
        torch.matmul(parents if index is None else parents.index_select(0, index), local, out=out)


def refine_pose(
    local_rot: Float[Tensor, "frames 24 3 3"],
    offsets: Float[Tensor, "24 3"],
    cam_R: Float[Tensor, "3 3"],
    kp_z1: Float[Tensor, "frames 33 3"],
    imu_ori: Float[Tensor, "frames 6 3 3"] | None = None,
    imu_valid: Float[Tensor, "frames 6"] | None = None,
    config: RefineConfig | None = None,
    kp_history: Float[Tensor, "past 33 3"] | None = None,
    unsure_mm: Float[Tensor, " frames"] | None = None,
) -> Float[Tensor, "frames 24 3 3"]:
    """Refined local rotations (the root's, world, left as given).

    ``local_rot``: local rotations with the root the pelvis orientation in the WORLD; ``offsets``
    the subject's rest offsets (metres); ``cam_R`` world -> camera; ``kp_z1`` keypoints on the
    camera's Z = 1 plane (x, y) with confidence; ``imu_ori`` world bone orientations of the six
    sensors (order of :data:`NON_PELVIS_IMU_JOINTS` + pelvis), ``imu_valid`` which are usable;
    ``kp_history`` the keypoints of the frames just before (Z = 1 plane, for the jitter gate;
    a stream passes them, offline capture starts at the sequence's first frame); ``unsure_mm``
    per frame the running median of the JDM windows' disagreement (mm, NaN: not known), which
    picks ``unsure_shape``'s kernel where it is above the config's ``unsure_mm`` (> 0).
    """
    cfg = config or RefineConfig()
    kp = torch.nan_to_num(kp_z1.float()).index_select(1, _LANDMARKS_T)
    conf = kp[..., 2].clamp(0.0, 1.0)
    w = torch.where(conf >= cfg.min_conf, conf, torch.zeros_like(conf))
    todo = (w > 0).sum(-1) >= cfg.min_points
    if local_rot.shape[0] == 0 or not bool(todo.any()) or cfg.iters <= 0:
        return local_rot.clone()
    past = (torch.zeros(0, len(_LANDMARKS), 3) if kp_history is None
            else torch.nan_to_num(kp_history.float()).index_select(1, _LANDMARKS_T))
    jitter = keypoint_jitter(torch.cat([past, kp]), cfg.min_conf, cfg.history)[len(past):]
    w = w / (1.0 + (jitter / cfg.jitter_ref) ** 2)
    every = bool(todo.all())
    sel = slice(None) if every else todo.nonzero()[:, 0]
    base, uv, w = local_rot.detach().float()[sel], kp[sel, :, :2], w[sel]
    imu_R = imu_ok = None
    if imu_ori is not None:
        ori = imu_ori[sel][:, : len(NON_PELVIS_IMU_JOINTS)]
        imu_R = torch.nan_to_num(ori.float())
        ok = torch.isfinite(ori).flatten(-2).all(-1)
        if imu_valid is not None:
            ok = ok & torch.as_tensor(imu_valid)[sel][:, : len(NON_PELVIS_IMU_JOINTS)].bool()
        imu_ok = ok.float()
    gate = cfg.unsure_mm > 0 and unsure_mm is not None and cfg.unsure_shape != cfg.kernel_shape
    need_agree = cfg.kernel_agree_deg > 0 and (cfg.kernel_adapt > 0 or gate)
    need_limbs = cfg.kernel_limb_adapt > 0 and imu_R is not None
    deg = (segment_angles(uv, w, imu_R, imu_ok, offsets.float(), cam_R.float())
           if imu_R is not None and (need_agree or need_limbs) else None)  # once for both
    agree = None
    if need_agree:  # camera_agrees, on the angles already measured
        agree = (torch.zeros(uv.shape[0], dtype=torch.bool) if deg is None
                 else _body_agrees(deg, deg <= cfg.kernel_agree_deg))
    limbs = None  # per frame and limb: the sensed segment agrees with its keypoints (kernel_limb_adapt)
    if need_limbs:
        limbs = deg <= (cfg.kernel_agree_deg if cfg.kernel_agree_deg > 0 else LIMB_AGREE_DEG)
        limbs &= _body_agrees(deg, limbs)[:, None]  # another person's limbs seldom agree as a body
    shape = None  # per frame: Cauchy (True) or Geman-McClure (False), where the frames differ
    loose = None  # per frame: the prior's factor (unsure_prior_power)
    floor = None  # per frame: the smallest kernel scale, m (unsure_kernel_m)
    if gate:
        doubt = torch.nan_to_num(torch.as_tensor(unsure_mm, dtype=torch.float64), nan=-1.0)
        unsure = doubt[sel] > cfg.unsure_mm
        if agree is not None:  # a swapped or wrong person's limbs also make the windows disagree
            unsure = unsure & agree
        cauchy = unsure if cfg.unsure_shape == "cauchy" else ~unsure  # the two shapes differ
        if bool(cauchy.any()):  # the frames' kernels, checked for swapped legs in the fit
            shape = cauchy[:, None, None]
        else:  # Geman-McClure everywhere: the plain path
            cfg = replace(cfg, kernel_shape="geman-mcclure")
        if cfg.unsure_kernel_m > 0 and cfg.unsure_shape == "cauchy":
            deep = unsure & (doubt[sel] > cfg.unsure_kernel_from_mm)
            if bool(deep.any()):
                floor = torch.where(deep, cfg.unsure_kernel_m, 0.0).float()
        if cfg.unsure_prior_power > 0 and bool(unsure.any()):
            loose = torch.where(unsure, (cfg.unsure_mm / doubt[sel]) ** cfg.unsure_prior_power,
                                1.0).float()
    with torch.inference_mode():
        free = _gauss_newton(base, offsets.float(), cam_R.float(), uv, w, imu_R, imu_ok, cfg, agree, shape,
                             loose, floor, limbs)
    out = local_rot.clone()
    if every:
        out.index_copy_(1, _FREE_T, free.to(out.dtype))
    else:
        out[sel[:, None], _FREE_T] = free.to(out.dtype)
    if cfg.feet:
        out[sel] = fit_feet(out[sel], offsets, cam_R, kp_z1[sel], cfg.feet_prior, cfg.feet_kernel_m,
                            cfg.feet_gate_m, cfg.min_conf, max_step=cfg.max_step)
    return out


#: The sensed limb segments the camera is checked against: (sensor, parent landmark, child
#: landmark, child joint) with landmarks as positions in the 12 limb keypoints: the forearms
#: (elbow -> wrist) and the lower legs (knee -> ankle).
_SEGMENTS = ((0, 2, 4, 20), (1, 3, 5, 21), (2, 8, 10, 7), (3, 9, 11, 8))


#: The angle (degrees) within which a limb's sensed segment counts as agreeing with its
#: keypoints for ``kernel_limb_adapt`` where ``kernel_agree_deg`` is 0.
LIMB_AGREE_DEG = 15.0


def segment_angles(uv: Tensor, w: Tensor, imu_R: Tensor, imu_ok: Tensor | None, offsets: Tensor,
                   cam_R: Tensor) -> Tensor:
    """(n, 4) degrees: for each forearm and lower leg (:data:`_SEGMENTS` order: left and right
    forearm, left and right lower leg) the angle between its keypoints' image direction and its
    sensed bone's, NaN where not counted (:func:`camera_agrees` gives the inputs and the rule)."""
    angles = []
    for sensor, a, b, child in _SEGMENTS:
        d = (imu_R[:, sensor] @ offsets[child]) @ cam_R.T  # (n, 3) camera axes
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        img = d[:, :2] - uv[:, a] * d[:, 2:]
        kp = uv[:, b] - uv[:, a]
        cos = (img * kp).sum(-1) / (img.norm(dim=-1) * kp.norm(dim=-1)).clamp_min(1e-12)
        ok = (w[:, a] > 0) & (w[:, b] > 0) & (img.norm(dim=-1) >= 0.3) & (kp.norm(dim=-1) > 0)
        if imu_ok is not None:
            ok = ok & (imu_ok[:, sensor] > 0)
        deg = torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))
        angles.append(torch.where(ok, deg, torch.full_like(deg, float("nan"))))
    return torch.stack(angles, 1)


def camera_agrees(uv: Tensor, w: Tensor, imu_R: Tensor, imu_ok: Tensor | None, offsets: Tensor,
                  cam_R: Tensor, max_deg: float) -> Tensor:
    """(n,) bool: frames where the keypoints draw the IMU-sensed limbs as their sensors measure them.

    ``uv`` (n, 12, 2) limb keypoints on the camera's Z = 1 plane, ``w`` (n, 12) their weights,
    ``imu_R`` (n, 5, 3, 3) world orientations of the sensed bones (``imu_ok`` (n, 5) which are
    valid), ``offsets`` rest offsets (m), ``cam_R`` world -> camera. For each forearm and lower
    leg with both keypoints weighted and a valid sensor, the angle (degrees) between the
    keypoints' image direction (child - parent) and the sensed bone's: its direction
    ``G offsets[child]`` turned into camera axes, ``d``, moves a point at ``uv`` along
    ``d_xy - uv d_z`` on the image (segments nearly along the line of sight, ``|.| < 0.3``:
    within about 17° of it near the image centre, are left out). True where more than half of
    the counted segments, and at least two, are within ``max_deg``."""
    a = segment_angles(uv, w, imu_R, imu_ok, offsets, cam_R)
    return _body_agrees(a, a <= max_deg)  # NaN compares False


def _body_agrees(angles: Tensor, within: Tensor) -> Tensor:
    """(n,) bool: at least two of the frame's counted segments (``angles`` (n, 4) finite) are
    ``within`` (n, 4) their angle, and more than half of those counted."""
    counted = torch.isfinite(angles).sum(1)
    agreeing = within.sum(1)
    return (agreeing >= 2) & (2 * agreeing > counted)


#: Knees and ankles among the 12 limb keypoints, and each one's other side: MediaPipe's best
#: known failure exchanges the legs (knee, ankle, heel, toe), not the hips.
_LEGS, _LEGS_SWAPPED = [8, 9, 10, 11], [9, 8, 11, 10]
#: A frame's legs count as swapped where the swapped assignment's summed reprojection distance
#: is below this share of the direct one (a prior choice, not tuned: half).
SWAP_RATIO = 0.5


def legs_swapped(P: Tensor, uv: Tensor, w: Tensor, omega: Tensor) -> Tensor:
    """(n,) bool: frames whose knee and ankle keypoints sit nearer the pose's other leg.

    ``P`` (n, 12, 3) the pose's limb points in camera axes (metres, root placed), ``uv`` (n, 12, 2)
    the keypoints on the camera's Z = 1 plane, ``w`` (n, 12) their weights, ``omega`` (n, 12) the
    squared residual norms of the direct assignment (metres² at depth). True where all four
    are weighted and the swapped assignment's summed residual distance is below
    :data:`SWAP_RATIO` of the direct one's: the pose comes from the IMUs, which know left from
    right, so the keypoints are the likelier to be exchanged."""
    legs = P[:, _LEGS]
    e = legs[..., :2] - uv[:, _LEGS_SWAPPED] * legs[..., 2:]
    swapped = e.norm(dim=-1).sum(-1)
    direct = omega[:, _LEGS].clamp_min(0).sqrt().sum(-1)
    return (w[:, _LEGS] > 0).all(-1) & (swapped < SWAP_RATIO * direct)


def _adaptive_k2(omega: Tensor, w: Tensor, cfg: RefineConfig, agree: Tensor | None = None) -> Tensor:
    """Per-frame squared kernel scales (n, 1, 1), m²: ``kernel_adapt`` times the median of the
    frame's residual norms ``sqrt(omega)`` (n, 12; metres at depth) over its keypoints of weight
    > 0, clamped to [``kernel_m``, ``kernel_max_m``]; ``kernel_m`` where ``agree`` (n,) is False."""
    e = torch.where(w > 0, omega.sqrt(), torch.full_like(omega, float("nan")))
    k = (cfg.kernel_adapt * e.nanmedian(dim=1).values).nan_to_num(cfg.kernel_m)
    if agree is not None:  # frames whose camera does not show the subject stay narrow
        k = torch.where(agree, k, cfg.kernel_m)
    return k.clamp(cfg.kernel_m, cfg.kernel_max_m).square()[:, None, None]


#: The parent and child landmark (positions in the 12 limb keypoints) of each :data:`_SEGMENTS` limb.
_SEG_A = torch.tensor([a for _, a, _, _ in _SEGMENTS])
_SEG_B = torch.tensor([b for _, _, b, _ in _SEGMENTS])


def _limb_k2(omega: Tensor, w: Tensor, k2: Tensor, limbs: Tensor, swapped: Tensor,
             cfg: RefineConfig) -> Tensor:
    """(n, 12, 1) squared kernel scales (m²): each frame's ``k2`` (a number or (n, 1, 1)), raised
    for the elbow and wrist (knee and ankle) keypoints of a limb whose segment agrees (``limbs``
    (n, 4), :func:`segment_angles` order) to ``kernel_limb_adapt`` times their mean residual
    norm (``omega`` (n, 12) squared, metres at depth; both keypoints weighted, ``w``), clamped to
    [``kernel_m``, ``kernel_limb_max_m``], where that mean is above ``kernel_limb_from_m``; the
    legs not where ``swapped`` (n,)."""
    n = omega.shape[0]
    frame_k = torch.as_tensor(k2, dtype=omega.dtype).reshape(-1, 1).expand(n, 1).sqrt()
    k = frame_k.expand(n, omega.shape[1]).clone()
    e = omega.clamp_min(0.0).sqrt()
    mean = 0.5 * (e[:, _SEG_A] + e[:, _SEG_B])  # (n, 4)
    seen = limbs & (w[:, _SEG_A] > 0) & (w[:, _SEG_B] > 0) & (mean > cfg.kernel_limb_from_m)
    seen[:, 2:] &= ~swapped[:, None]  # the legs, not where they fit better swapped
    own = (cfg.kernel_limb_adapt * mean).clamp(cfg.kernel_m, cfg.kernel_limb_max_m)
    for idx in (_SEG_A, _SEG_B):
        k[:, idx] = torch.where(seen, torch.maximum(k[:, idx], own), k[:, idx])
    return k.square()[..., None]


def _kernel_numerator(w: Tensor, k2, cauchy: bool, cauchy_at: Tensor | None = None) -> Tensor:
    """(n, 12, 1) the IRLS weight's numerator per keypoint: ``w k²`` (Cauchy) or ``w k⁴``
    (Geman-McClure), ``k2`` the squared scale (m²; a number, or (n, 1, 1) per frame);
    ``cauchy_at`` (n, 1, 1) picks the shape per frame, else ``cauchy`` for every frame."""
    if cauchy_at is not None:
        return w[..., None] * torch.where(cauchy_at, k2, k2 * k2)
    return w[..., None] * (k2 if cauchy else k2 * k2)


def _corrected(base: Tensor, phi: Tensor) -> Tensor:
    """Local rotations ``base`` (..., 3, 3) right-multiplied by exp(phi), ``phi`` (..., 3)
    axis-angle in radians (the joints' local frames)."""
    return base @ axis_angle_to_matrix_direct(phi)


def _gauss_newton(base, offs, R, uv, w, imu_R, imu_ok, cfg: RefineConfig,
                  agree: Tensor | None = None, cauchy_at: Tensor | None = None,
                  loose_at: Tensor | None = None, floor_k: Tensor | None = None,
                  limbs: Tensor | None = None) -> Tensor:
    """The free joints' refined local rotations (n, F, 3, 3): ``base``'s right-multiplied by
    exp(phi), the corrections phi (n, F, 3) minimising, per frame,
    Σ w ρ(|e|²) + imu Σ ‖R_bone − R_imu‖²_F + prior |phi|², ρ(s) = k² s / (s + k²) (Geman-McClure)
    or ρ(s) = k² log(1 + s / k²) (Cauchy, ``kernel_shape``),
    by Gauss-Newton with iteratively re-weighted keypoints and the camera-frame root ``t`` as
    three more unknowns (started at its closed-form solve). Jacobians are analytic: turning
    joint j by a small delta (its local frame) moves a point p below it by
    ``-[p - p_j]x G_j delta`` and turns a bone below it by ``G_j delta``.

    Built for tiny batches (a live stream's 5-10 frames), where each PyTorch operation costs its
    overhead, not its arithmetic: every tensor of the loop is allocated (and its views taken)
    once and written with ``out=``. Everything is in CAMERA axes (the pelvis's orientation is
    turned by ``R``, so FK gives camera-axes joints ``X`` and orientations ``G``; the sensors'
    residuals and Jacobian rows turn with them, which leaves their normal equations unchanged),
    transforms are homogeneous 4x4 and joint-major (:func:`_fk_plan`), and both Jacobians come
    from ONE product per iteration, ``J = (B @ C) ⊙ mask``: row (i, a) of ``B`` (keypoint i,
    image axis a, ``A_a`` the row of d e / d X) is ``[X_i × A_a, A_a, A_a]``, column block j of
    ``C`` ``[G_j; [X_j]x G_j; 0]`` (free joint j; the root's ``[0; 0; I]``), so that
    ``B_i C_j = A [X_j − X_i]x G_j`` is the keypoint block above; a sensor row of ``B`` is
    ``[I, 0, 0]``, its block ``G_j``. ``mask`` (:func:`_jacobian_mask`) zeroes the pairs that do
    not move each other. The damped normal equations ``H dx = g`` (H positive definite) are
    solved by Cholesky, by a general solve where a factorisation fails; each joint's step
    ``-dx`` is then clamped to ``max_step`` (radians), the root's is not. ``cauchy_at`` (n, 1, 1)
    bool: the frames whose kernel is Cauchy, the others' Geman-McClure (``kernel_shape`` is
    then not read), except the frames whose leg keypoints fit the pose better swapped left for
    right (:func:`legs_swapped`): those get Geman-McClure, whichever shape chose Cauchy.
    ``loose_at`` (n,): each frame's factor on ``cfg.prior`` (1 where its legs fit better
    swapped); ``floor_k`` (n,): each Cauchy frame's smallest kernel scale (m); ``limbs`` (n, 4):
    the limbs whose sensed segment agrees with their keypoints, which take their own scale
    (``kernel_limb_adapt``, :func:`_limb_k2`)."""
    n, F = base.shape[0], len(FREE_JOINTS)
    nj, nl, ns = len(_ORDER), len(_LM_JOINTS), len(NON_PELVIS_IMU_JOINTS)
    nk, dim = 2 * nl, 3 * F + 3
    use_imu = imu_R is not None and cfg.imu > 0
    rows = nk + (3 * ns if use_imu else 0)
    k2 = cfg.kernel_m**2
    cauchy = cfg.kernel_shape == "cauchy"
    A = projection_rows(uv)  # (n, 12, 2, 3) d e / d X
    wk = _kernel_numerator(w, k2, cauchy)
    power = None  # with cauchy_at, per frame: the weight is w k^(2 power) / (r² + k²)^power
    # Forward kinematics, joint-major in _ORDER: the pelvis's orientation in camera axes.
    local = torch.zeros(nj, n, 4, 4)
    rot = local[..., :3, :3]
    rot.copy_(base.index_select(1, _ORDER_T).transpose(0, 1))
    rot[0] = R @ base[:, 0]
    local[1:, :, :3, 3] = offs.index_select(0, _ORDER_T[1:])[:, None]
    local[..., 3, 3] = 1.0
    glob = torch.empty(nj, n, 4, 4)
    glob[0] = local[0]
    plan = _fk_plan(local, glob)
    base_free = base.index_select(1, _FREE_T).transpose(0, 1).contiguous()  # (F, n, 3, 3)
    # What each iteration reads of the global transforms: free joints, limb keypoints, sensed bones.
    got = torch.empty(len(_GATHER), n, 4, 4)
    G, X_free = got[:F, :, :3, :3], got[:F, :, :3, 3:]  # (F, n, 3, 3), (F, n, 3, 1)
    X = got[F : F + nl, :, :3, 3].transpose(0, 1)  # (n, 12, 3) camera axes, pelvis at the origin
    X_row = X[:, :, None]
    # The stacked system (above): B, C, residuals E (keypoints: metres at the point's depth;
    # sensors: radians), their weights W; J, J ⊙ W, the normal equations H dx = g.
    B = torch.zeros(n, rows, 9)
    Bk = B[:, :nk].view(n, nl, 2, 9)
    Bk[..., 3:6] = A
    Bk[..., 6:9] = A
    BX = Bk[..., :3]
    C = torch.zeros(n, 9, dim)
    C4 = C.view(n, 9, F + 1, 3)
    C4[:, 6:9, F] = torch.eye(3)
    CG, CS = C4[:, 0:3, :F].permute(2, 0, 1, 3), C4[:, 3:6, :F].permute(2, 0, 1, 3)  # (F, n, 3, 3)
    E, W = torch.zeros(n, rows, 1), torch.zeros(n, rows, 1)
    Ek, Wk = E[:, :nk].view(n, nl, 2), W[:, :nk].view(n, nl, 2)
    P = torch.empty(n, nl, 3)
    omega = torch.empty(n, nl, 1)
    mask = _JAC_MASK[:rows]
    if use_imu:
        B[:, nk:].view(n, ns, 3, 9)[..., :3] = torch.eye(3)
        W[:, nk:].view(n, ns, 3).copy_((2.0 * cfg.imu * imu_ok)[..., None])  # ‖R1 - R2‖²_F ≈ 2 θ²
        imu_t = (R @ imu_R).transpose(-1, -2).transpose(0, 1).contiguous()  # (5, n, 3, 3)
        G_imu = got[F + nl :, :, :3, :3]
        E_imu = E[:, nk:].view(n, ns, 3).transpose(0, 1)
        M = torch.empty(ns, n, 3, 3)
    J, Jw, JwE = torch.empty(n, rows, dim), torch.empty(n, rows, dim), torch.empty(n, rows, dim)
    H, g = torch.empty(n, dim, dim), torch.empty(n, 1, dim)
    damp, prior, lim = _step_constants(cfg.prior, cfg.max_step)  # with loose_at: per frame (below)
    # The unknowns, joint-major: phi per free joint (radians), then t (metres, camera axes).
    x = torch.zeros(F + 1, n, 3)
    phi, t = x[:F], x[F]
    dx = torch.empty(n, dim, 1)
    dx_j = dx.view(n, F + 1, 3).transpose(0, 1)
    scale = torch.empty(F + 1, n, 1)
    for it in range(cfg.iters):
        if it:
            rot.index_copy_(0, _FREE_AT, _corrected(base_free, phi))
        _fk_level_batched(plan)
        torch.index_select(glob, 0, _GATHER, out=got)
        if not it:
            t.copy_(solve_root(X, uv, w))
        torch.add(X, t[:, None], out=P)
        torch.addcmul(P[..., :2], uv, P[..., 2:], value=-1.0, out=Ek)  # e = P_xy - uv P_z
        torch.linalg.vecdot(Ek, Ek, out=omega[..., 0])
        if not it and (cauchy_at is not None or loose_at is not None or limbs is not None):
            swapped = legs_swapped(P, uv, w, omega[..., 0])  # such a frame stays narrow and firm
        if not it and (cauchy_at is not None or loose_at is not None):
            if cauchy_at is not None:
                cauchy_at = cauchy_at & ~swapped[:, None, None]
                power = torch.where(cauchy_at, 1.0, 2.0)
            if loose_at is not None:
                damp, prior = _priors(torch.where(swapped, 1.0, loose_at) * cfg.prior)
        if not it and cfg.kernel_adapt > 0:
            k2 = _adaptive_k2(omega[..., 0], w, cfg, agree)
        if not it and cauchy_at is not None and floor_k is not None:  # not where the legs look swapped
            low = torch.where(cauchy_at[:, 0, 0], floor_k, 0.0).square()[:, None, None]
            k2 = torch.maximum(torch.as_tensor(k2), low)
        if not it and limbs is not None:
            k2 = _limb_k2(omega[..., 0], w, k2, limbs, swapped, cfg)
        if not it and (cauchy_at is not None or cfg.kernel_adapt > 0 or limbs is not None):
            wk = _kernel_numerator(w, k2, cauchy, cauchy_at)
        omega.add_(k2)
        if cauchy_at is not None:
            omega.pow_(power)
        elif not cauchy:
            omega.square_()
        Wk.copy_(torch.div(wk, omega, out=omega))  # IRLS weight: Geman-McClure, or Cauchy
        torch.linalg.cross(X_row, A, out=BX)
        CG.copy_(G)
        torch.linalg.cross(X_free, G, dim=-2, out=CS)
        if use_imu:
            E_imu.copy_(matrix_to_axis_angle_direct(torch.matmul(G_imu, imu_t, out=M)))  # camera axes
        torch.bmm(B, C, out=J).mul_(mask)
        torch.mul(J, W, out=Jw)
        torch.bmm(Jw.transpose(1, 2), J, out=H).diagonal(dim1=1, dim2=2).add_(damp)
        torch.sum(torch.mul(Jw, E, out=JwE), 1, keepdim=True, out=g)  # cheaper than a 1-column product
        g.view(n, F + 1, 3).addcmul_(prior, x.transpose(0, 1))
        L, info = torch.linalg.cholesky_ex(H)
        if bool(info.any()):
            dx.copy_(torch.linalg.solve(H, g.transpose(1, 2)))
        else:
            torch.cholesky_solve(g.transpose(1, 2), L, out=dx)
        torch.linalg.vector_norm(dx_j, dim=-1, keepdim=True, out=scale)
        torch.div(lim, torch.maximum(scale, lim, out=scale), out=scale)
        x.addcmul_(dx_j, scale, value=-1.0)
    return _corrected(base_free, phi).transpose(0, 1)
