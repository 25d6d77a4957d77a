"""Static calibration from the keypoints, before the per-frame refinement: per arm one rotation
offset of the upper arm, its two segment lengths and a shift of the shoulder joint, fitted to
every frame's shoulder, elbow and wrist keypoints at once; optionally the same per thigh
(``limb_fit_legs``) and a lean of the torso (``limb_fit_torso``).

Why: most of the captured pose's remaining error is static within a sequence. Removing each
joint's constant rotation error per sequence (an oracle that reads the truth,
``tools/static_probe.py``) takes the development clips from 25.6 to 16.1 mm (youthful) and from
58.9 to 43.3 mm (ACCAD Female1); the upper arms alone are worth 3.6 mm on youthful
(docs/refinement.md, "Static errors"). The per-frame refinement cannot see a static error:
every frame's keypoints carry a few centimetres of the detector's own slowly drifting error, so
it keeps a firm prior and a tight kernel. Pooled over hundreds of frames, the same keypoints
fix a constant offset.

The unknowns, per arm (left, right), ``x`` = (psi (3, radians), L_upper, L_fore (metres),
d_shoulder (3, metres)): psi is right-multiplied onto the upper arm's local rotation, with the
elbow's local rotation turned back by it so that the forearm keeps its orientation (the
forearm IMU measures it); the lengths are those the keypoints are fitted with; d_shoulder moves
the shoulder joint in its parent's frame (an estimated body places it wrongly: without it the
fit turned the arm to make up for the shoulder and made CMU-Daz clips worse). Turning the upper
arm by psi moves the elbow and the wrist by ``-G [o_elbow]x psi`` (``G`` its orientation,
``o_elbow`` the elbow's rest offset); a length moves the elbow (and the wrist) along its bone;
the shift moves all three. The residual is the refinement's algebraic reprojection error in
metres at the point's depth, ``(X + t)_xy - uv (X + t)_z``, with the camera-frame root ``t`` of
the frame's closed-form solve, under a Geman-McClure kernel of scale ``limb_kernel_m``. The
problem is linear at a linearisation point, so its normal equations add up over frames: each
fit takes ``_ITERS`` Gauss-Newton passes over its new frames at the pose corrected by the
estimate so far (one pass once an estimate exists). Priors: ``limb_prior`` |psi|²,
``limb_length_prior`` (L - L_body)², ``limb_shift_prior`` |d|², each scaled by the residuals'
variance over ``limb_noise_m``².

The legs (``limb_fit_legs``): the same unknowns per thigh (its shin keeps its IMU orientation),
the hip joint's shift in the pelvis frame, from the hip, knee and ankle keypoints. Their normal
equations sum frames as if each frame's errors were independent; the pose's own errors stay
correlated over a fraction of a second, and a leg seen from the side has its sideways swing in
depth, where only those errors speak. Fitted that way, the thighs turned sideways by 4-9 degrees
on standing clips seen from the side and made the development clips worse even with exact
keypoints and the true bones (26.0 -> 27.6 mm without the per-frame refinement). So a leg's
priors grow with its frames beyond ``limb_corr_frames``: the data count one sample per that
many frames (docs/refinement.md, "Session 12").

The torso (``limb_fit_torso``): one more static unknown, a lean (an axis-angle in the pelvis
frame) that turns the upper body about spine1 with every orientation from the neck and the
collars up kept (the head's and the forearms' IMUs measure them), from the two shoulder
keypoints; its prior ``limb_torso_prior`` |lean|² grows like a leg's. It is fitted first, on the
pose as it came, and the limbs after it on the leaned pose: the arms' shoulder shifts move the
same points, and fitted in the same passes they took half of a known lean, which the output
never gets (the shifts feed only the refinement).

Causal, like the body estimate: a stream adds each window's new frames (fitted ``_BATCH`` at a
time) and corrects them with the estimate so far; offline capture adds the whole sequence and
corrects every frame with the final estimate. The fitted lengths and shift are used by the
refinement only (they absorb the detector's landmark placement as much as the body's bones);
the capture's skeleton stays the body it was given. Units: metres, radians; camera axes where
named.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.body.skeleton import forward_kinematics
from diffcap.geometry.rotations import axis_angle_to_matrix_direct, skew
from diffcap.indices import LANDMARK_JOINTS, PARENTS
from diffcap.sensors.keypoint_geometry import projection_rows, solve_root

#: (upper-arm joint, elbow, wrist) of the left and right arm (SMPL-24 indices).
ARM_CHAINS: tuple[tuple[int, int, int], ...] = ((16, 18, 20), (17, 19, 21))
#: (thigh joint, knee, ankle) of the left and right leg: fitted too with ``limb_fit_legs``.
LEG_CHAINS: tuple[tuple[int, int, int], ...] = ((1, 4, 7), (2, 5, 8))
#: The torso lean (``limb_fit_torso``) turns the upper body about spine1 (SMPL-24 index 3) and is
#: seen by the two shoulder joints (16, 17); spine3's children (neck, collars) keep their world
#: orientation, and so does everything above them.
_SPINE1, _SPINE3, _TORSO_POINTS, _ABOVE_SPINE3 = 3, 9, (16, 17), (12, 13, 14)
_JOINT_LANDMARK = {j: lm for lm, j in LANDMARK_JOINTS.items()}
_LM = torch.tensor(list(LANDMARK_JOINTS))
_LM_JOINTS = torch.tensor(list(LANDMARK_JOINTS.values()))
_MIN_FRAMES = 30  # frames that saw an arm's elbow before it is corrected
_ITERS = 3  # Gauss-Newton passes over each update's frames
_BATCH = 30  # frames per fit in a stream
_DIM = 8  # unknowns per arm: psi (3), two lengths, the shoulder's shift (3)


def _point_equations(
    uv: Tensor, X: Tensor, t: Tensor, m: Tensor, w: Tensor, k2: float, x: Tensor
) -> tuple[Tensor, Tensor, float, float]:
    """One keypoint's robust normal equations over its frames, for unknowns ``x`` (k,) at
    their current value: the residual is the algebraic reprojection error in metres at the
    point's depth, ``e = A (X + t)`` (``A`` the projection rows of the keypoints ``uv`` (n, 2) on
    the Z = 1 plane, ``X`` (n, 3) the camera-frame point, ``t`` (n, 3) the root), linear in the
    unknowns through ``m`` = d X / d x (n, 3, k): ``e(x') = e + A m (x' - x)``. Geman-McClure
    weights of scale² ``k2`` times the keypoints' weights ``w`` (n,). Returns the normal
    equations of ``x'`` itself, ``sum w (Am)^T (Am)`` and ``sum w (Am)^T (Am x - e)`` (float64;
    two matmuls: an einsum spent more on planning its contraction than on doing it), and the
    weighted sum of squared residuals (m²) and twice the sum of the weights (one per row)."""
    A = projection_rows(uv)  # (n, 2, 3)
    AM = A @ m
    e = (A @ (X + t)[..., None])[..., 0]  # (n, 2)
    r2 = (e**2).sum(-1)
    wr = w * (k2 / (k2 + r2)) ** 2
    wAM = (wr[:, None, None] * AM).reshape(-1, m.shape[-1])
    H = (wAM.T @ AM.reshape(-1, m.shape[-1])).double()
    g = (wAM.T @ (AM @ x - e).reshape(-1)).double()
    return H, g, float((wr * r2).sum()), 2 * float(wr.sum())


def limb_fit_for(refine) -> LimbFit | None:
    """A fresh fit for one capture or stream when the refinement ``refine`` (a
    :class:`~diffcap.inference.refine.RefineConfig`, or None) has ``limb_fit`` on, else None."""
    return LimbFit(refine) if refine is not None and refine.limb_fit else None


class LimbFit:
    """Accumulates the static fit's normal equations (arms, legs with ``limb_fit_legs``, the
    torso's lean with ``limb_fit_torso``) frame by frame; :meth:`apply` corrects a pose with the
    estimate so far (a limb stays as it is until ``_MIN_FRAMES`` frames saw its middle joint, the
    torso until as many saw both shoulders)."""

    def __init__(self, config) -> None:
        """``config``: the :class:`~diffcap.inference.refine.RefineConfig` (its ``limb_*``
        weights, ``min_conf`` and ``min_points``)."""
        self.cfg = config
        self.chains = ARM_CHAINS + (LEG_CHAINS if config.limb_fit_legs else ())
        """The fitted limbs: (upper joint, middle joint, end joint) each."""
        self._legs = torch.tensor([chain in LEG_CHAINS for chain in self.chains])
        """Which of :attr:`chains` are legs (their priors grow with the frames)."""
        n = len(self.chains)
        self.H = torch.zeros(n, _DIM, _DIM, dtype=torch.float64)
        """Normal matrix per arm of x = (psi, L_upper, L_fore, d_shoulder), summed over the frames so far."""
        self.g = torch.zeros(n, _DIM, dtype=torch.float64)
        self.frames = torch.zeros(n, dtype=torch.long)
        """Frames that added an arm's elbow keypoint."""
        self.sq = torch.zeros(n, 2, dtype=torch.float64)
        """Per arm: the weighted sum of squared residuals (m²) at the estimate, and of the weights."""
        self.torso = bool(config.limb_fit_torso)
        self._k2 = config.limb_kernel_m**2
        self._prior_base = torch.tensor([config.limb_prior] * 3 + [config.limb_length_prior] * 2
                                        + [config.limb_shift_prior] * 3, dtype=torch.float64)
        """The configured prior weights of a limb's x = (psi, two lengths, shift)."""
        """The Geman-McClure scale² of the fit's residuals (m²)."""
        """Whether the torso's lean is fitted too (3 unknowns shared by every frame)."""
        self.Ht = torch.zeros(3, 3, dtype=torch.float64)
        """Normal matrix of the torso's lean (an axis-angle in the pelvis frame), summed over
        the frames so far."""
        self.gt = torch.zeros(3, dtype=torch.float64)
        self.sqt = torch.zeros(2, dtype=torch.float64)
        """As :attr:`sq`, for the torso's shoulder residuals."""
        self.torso_frames = 0
        """Frames that added both shoulder keypoints."""
        self._pending: list[tuple[Tensor, Tensor]] = []
        """Frames (local rotations, keypoints) added since the last fit: a stream's windows are
        fitted ``_BATCH`` frames at a time (the fit's cost is per call, not per frame)."""

    def _prior_scale(self, sq: Tensor, rows_per_frame: int) -> tuple[Tensor, Tensor]:
        """The factors of a static fit's priors from its residual sums ``sq`` (..., 2), see
        :attr:`sq`: the residuals' variance over ``limb_noise_m``² (clamped to 0.1-100; 1
        before any frame): where the keypoints disagree with the pose far more than a
        detector's noise, its errors are not static, and the fit holds back; and the growth
        with the frames beyond ``limb_corr_frames`` (``sq[..., 1] / rows_per_frame``: the frames
        at full weight), which the legs and the torso take (see the module's docstring)."""
        c = self.cfg
        var = sq[..., 0] / sq[..., 1].clamp(min=1e-12)
        scale = torch.where(sq[..., 1] > 0, var / c.limb_noise_m**2, torch.ones_like(var)).clamp(0.1, 100.0)
        grow = (sq[..., 1] / rows_per_frame / c.limb_corr_frames).clamp(min=1.0)
        return scale, grow

    def _prior(self, sq: Tensor) -> Tensor:
        """(limbs, 8) prior weights: the configured ones times :meth:`_prior_scale`'s variance
        factor, and for a leg its growth too (3 points x 2 rows a frame)."""
        scale, grow = self._prior_scale(sq, 6)
        scale = torch.where(self._legs, scale * grow, scale)
        return scale[:, None] * self._prior_base

    def _torso_solve(self, H: Tensor, g: Tensor, sq: Tensor) -> Tensor:
        """The torso's lean (3,) of normal equations ``H``, ``g``: its prior ``limb_torso_prior``
        scaled like a leg's (:meth:`_prior_scale`; 2 shoulders x 2 rows a frame)."""
        scale, grow = self._prior_scale(sq, 4)
        prior = self.cfg.limb_torso_prior * scale * grow * torch.eye(3, dtype=torch.float64)
        return torch.linalg.solve(H.double() + prior, g.double())

    def torso_estimate(self) -> Tensor:
        """The torso's lean so far (3,): an axis-angle (radians) in the pelvis frame, applied
        about spine1; zero without ``limb_fit_torso`` or before ``_MIN_FRAMES`` frames saw
        both shoulders."""
        if not self.torso or self.torso_frames < _MIN_FRAMES:
            return torch.zeros(3)
        return self._torso_solve(self.Ht, self.gt, self.sqt).float()

    def _solve(self, H: Tensor, g: Tensor, body_len: Tensor, sq: Tensor) -> Tensor:
        """x (arms, 8) of normal equations ``H``, ``g`` with the priors (lengths toward
        ``body_len``, rotations and the shoulder's shift toward 0)."""
        prior = self._prior(sq)
        rhs = g.double() + torch.cat([torch.zeros(len(body_len), 3, dtype=torch.float64),
                                      prior[:, 3:5] * body_len.double(),
                                      torch.zeros(len(body_len), 3, dtype=torch.float64)], -1)
        return torch.linalg.solve(H.double() + torch.diag_embed(prior), rhs[..., None])[..., 0]

    def estimate(self, offsets: Float[Tensor, "24 3"]) -> Tensor:
        """x (arms, 8) so far: psi (radians), the upper-arm and forearm lengths (metres), the
        shoulder joint's shift in its parent's frame (metres); the length priors centred on
        ``offsets``' arm bones. An arm with too few frames gets (0, those lengths, 0)."""
        body = _lengths(offsets, self.chains)
        x = self._solve(self.H, self.g, body, self.sq)
        few = self.frames < _MIN_FRAMES
        x[few] = torch.cat([torch.zeros(int(few.sum()), 3, dtype=torch.float64), body[few].double(),
                            torch.zeros(int(few.sum()), 3, dtype=torch.float64)], -1)
        return x.float()

    def update(
        self,
        local_rot: Float[Tensor, "frames 24 3 3"],
        offsets: Float[Tensor, "24 3"],
        cam_R: Float[Tensor, "3 3"],
        kp_z1: Float[Tensor, "frames 33 3"],
    ) -> None:
        """Add frames: local rotations (root = the pelvis in the WORLD), the rest ``offsets`` the
        pose is built on (metres), ``cam_R`` world -> camera, keypoints on the camera's Z = 1
        plane with confidence. They are fitted once ``_BATCH`` frames are waiting (offline
        capture passes them all at once); until then the estimate stays as it was."""
        self._pending.append((local_rot, kp_z1))
        if sum(len(p[0]) for p in self._pending) < _BATCH:
            return
        local_rot = torch.cat([p[0] for p in self._pending])
        kp_z1 = torch.cat([torch.as_tensor(p[1]) for p in self._pending])
        self._pending = []
        self._fit(local_rot, offsets, cam_R, kp_z1)

    def _fit(self, local_rot: Tensor, offsets: Tensor, cam_R: Tensor, kp_z1: Tensor) -> None:
        """Gauss-Newton over the new frames (``_ITERS`` passes, one once an estimate exists):
        each pass linearises them at the pose corrected by the estimate so far, takes the robust
        weights there, and solves with every earlier frame's equations; the last pass's are kept."""
        cfg = self.cfg
        kp = torch.nan_to_num(kp_z1.float())
        conf = kp[:, _LM, 2]
        w_lm = torch.where(conf >= cfg.min_conf, conf, torch.zeros_like(conf))
        ok = (w_lm > 0).sum(-1) >= cfg.min_points
        if not bool(ok.any()):
            return
        local_rot, kp, w_lm = local_rot[ok].float(), kp[ok], w_lm[ok]
        R = cam_R.float()
        body = _lengths(offsets, self.chains)
        w_kp = {i: torch.where(kp[:, lm, 2] >= cfg.min_conf, kp[:, lm, 2], torch.zeros(len(kp)))
                for i, lm in _JOINT_LANDMARK.items()}
        seen = torch.stack([w_kp[c] > 0 for _, c, _ in self.chains])  # (arms, n): elbow seen
        x = self._solve(self.H, self.g, body, self.sq).float()  # (0, body's lengths) for an arm not seen
        lean = self._torso_solve(self.Ht, self.gt, self.sqt).float()  # zero before any frame
        both = (w_kp[_TORSO_POINTS[0]] > 0) & (w_kp[_TORSO_POINTS[1]] > 0)
        # The torso first, on the pose as it came (its lean and the shoulders' shifts move the
        # same points: fitted together, the shifts, which the output never gets, took half of a
        # lean), then the limbs on the leaned pose. Later batches start at an estimate that
        # already fits: one pass refines it.
        passes = _ITERS if int(self.frames.max()) == 0 else 1
        H_new, g_new, sq_new = (torch.zeros_like(a) for a in (self.H, self.g, self.sq))
        Ht_new, gt_new, sqt_new = (torch.zeros_like(a) for a in (self.Ht, self.gt, self.sqt))
        for phase in (("torso",) if self.torso else ()) + ("limbs",):
            leaned = _leaned(local_rot, lean) if self.torso and phase == "limbs" else local_rot
            for _ in range(passes):
                if phase == "torso":
                    local, offs = _leaned(local_rot, lean), offsets
                else:
                    local, offs = _corrected(leaned, offsets, x, self.chains)
                glob, joints = forward_kinematics(local, offs)
                X = joints @ R.T  # camera axes, pelvis at the origin
                t = solve_root(X[:, _LM_JOINTS], kp[:, _LM, :2], w_lm)  # camera-frame root, metres
                if phase == "torso":
                    Ht_new, gt_new, sqt_new = self._torso_equations(joints, glob, X, t, R, kp, w_kp, lean)
                    lean = self._torso_solve(self.Ht + Ht_new, self.gt + gt_new, self.sqt + sqt_new).float()
                    continue
                H_new, g_new = torch.zeros_like(self.H), torch.zeros_like(self.g)
                sq_new = torch.zeros_like(self.sq)
                for arm, (j, c, d) in enumerate(self.chains):
                    G = R @ glob[:, j]
                    oc, od = offs[c], offs[d]
                    # d X / d x of the shoulder, the elbow and the wrist: (n, 3, 8) each
                    along = (G @ (oc / oc.norm()))[..., None]
                    shift = R @ glob[:, PARENTS[j]]  # d X / d d_shoulder of every arm point
                    m_j = torch.cat([torch.zeros(len(G), 3, 5), shift], -1)
                    m_c = torch.cat([-G @ skew(oc), along, torch.zeros(len(G), 3, 1), shift], -1)
                    m_d = m_c.clone()
                    m_d[..., 4] = R @ glob[:, c] @ (od / od.norm())
                    for i, m in ((j, m_j), (c, m_c), (d, m_d)):
                        Hi, gi, e2, w2 = _point_equations(kp[:, _JOINT_LANDMARK[i], :2], X[:, i], t, m,
                                                          w_kp[i], self._k2, x[arm])
                        H_new[arm] += Hi
                        g_new[arm] += gi
                        sq_new[arm, 0] += e2
                        sq_new[arm, 1] += w2
                x = self._solve(self.H + H_new, self.g + g_new, body, self.sq + sq_new).float()
        self.H += H_new
        self.g += g_new
        self.sq += sq_new
        self.frames += seen.sum(-1)
        if self.torso:
            self.Ht += Ht_new
            self.gt += gt_new
            self.sqt += sqt_new
            self.torso_frames += int(both.sum())

    def _torso_equations(self, joints, glob, X, t, R, kp, w_kp, lean):
        """The torso's normal equations (3 x 3, 3) and residual sums (2,) over these frames, at
        the pose whose joints (world axes, pelvis at the origin), global rotations and
        camera-frame points ``X`` are given, its root ``t`` and the current ``lean``."""
        H, g, sq = torch.zeros_like(self.Ht), torch.zeros_like(self.gt), torch.zeros_like(self.sqt)
        for i in _TORSO_POINTS:
            # d X / d lean of a shoulder: the upper body turned about spine1 (world axes, the
            # lean in the pelvis frame), then camera axes: (n, 3, 3)
            m = R @ -skew(joints[:, i] - joints[:, _SPINE1]) @ glob[:, 0]
            Hi, gi, e2, w2 = _point_equations(kp[:, _JOINT_LANDMARK[i], :2], X[:, i], t, m, w_kp[i],
                                              self._k2, lean)
            H += Hi
            g += gi
            sq += torch.tensor([e2, w2], dtype=torch.float64)
        return H, g, sq

    def apply(
        self, local_rot: Float[Tensor, "frames 24 3 3"], offsets: Float[Tensor, "24 3"]
    ) -> tuple[Tensor, Tensor]:
        """(corrected local rotations, ``offsets`` with the fitted arm lengths) of a pose built
        on ``offsets``: the torso leaned (with ``limb_fit_torso``), then each upper arm turned by
        its psi, its forearm's orientation kept."""
        if self.torso:
            local_rot = _leaned(local_rot, self.torso_estimate())
        return _corrected(local_rot, offsets, self.estimate(offsets), self.chains)


def _leaned(local_rot: Tensor, lean: Tensor) -> Tensor:
    """``local_rot`` with the upper body turned about spine1 by ``lean`` (an axis-angle in the
    pelvis frame): spine1's local rotation left-multiplied by exp(lean), and the neck's and the
    collars' turned back so that they, and everything above them, keep their world orientation."""
    E = axis_angle_to_matrix_direct(lean).to(local_rot.dtype)
    out = local_rot.clone()
    out[:, _SPINE1] = E @ local_rot[:, _SPINE1]
    B = local_rot[:, _SPINE1] @ local_rot[:, 6] @ local_rot[:, _SPINE3]  # spine3 in the pelvis frame
    back = B.transpose(-1, -2) @ E.T @ B  # spine3's new frame to its old one
    for k in _ABOVE_SPINE3:
        out[:, k] = back @ local_rot[:, k]
    return out


def _corrected(local_rot: Tensor, offsets: Tensor, x: Tensor, chains) -> tuple[Tensor, Tensor]:
    """``local_rot`` with each chain's upper joint (upper arm, thigh) right-multiplied by
    exp(psi) and its middle joint turned back (the IMU-measured forearm or shin keeps its
    orientation), and ``offsets`` with the chain's bones at the fitted lengths and its upper
    joint shifted, for the ``chains``' ``x`` (:meth:`LimbFit.estimate`)."""
    # Every chain at once: a stream calls this once a window.
    j, c, d = (list(k) for k in zip(*chains, strict=True))
    Rp = axis_angle_to_matrix_direct(x[:, :3]).to(local_rot.dtype)  # (chains, 3, 3)
    local, offs = local_rot.clone(), offsets.clone()
    local[:, j] = local_rot[:, j] @ Rp
    local[:, c] = Rp.transpose(-1, -2) @ local_rot[:, c]
    offs[j] = offsets[j] + x[:, 5:].to(offsets.dtype)
    offs[c] = offsets[c] / offsets[c].norm(dim=-1, keepdim=True) * x[:, 3:4].to(offsets.dtype)
    offs[d] = offsets[d] / offsets[d].norm(dim=-1, keepdim=True) * x[:, 4:5].to(offsets.dtype)
    return local, offs


def _lengths(offsets: Float[Tensor, "24 3"], chains) -> Tensor:
    """(limbs, 2) upper and lower segment lengths of ``offsets`` (metres) for each chain."""
    return torch.stack([offsets[[c, d]].float().norm(dim=-1) for _, c, d in chains])
