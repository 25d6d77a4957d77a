"""Global root translation, the RobustCap way but without a learned network: foot contact from
the captured pose, the camera's root position when the keypoints are confident, a flat floor.

Per frame, causally (the same code runs offline and live, so the stream equals offline capture):

1. **Feet.** With ``joints_rel`` the captured joints relative to the pelvis in the WORLD
   orientation (metres), the foot that is lower is taken as the one on the ground, softly:
   ``w_left = sigmoid((h_right - h_left) / sharpness)``. The root moves horizontally by the
   weighted displacement of the feet relative to the pelvis, negated, so that the standing foot
   stays put (RobustCap's contact-weighted foot displacement).
2. **Camera.** When the mean confidence of the 12 limb keypoints (shoulders … ankles, the points
   that are SMPL joints) is at least ``conf_threshold`` (RobustCap: 0.8), the camera-frame root
   position that best reprojects the captured joints onto them is solved in closed form
   (translation-only PnP: two linear equations per point, weighted by confidence), taken to the
   world with the camera extrinsics, and the horizontal position is pulled towards it by
   ``pull`` per frame (RobustCap: lerp 0.05) — snapped to it when further than ``reset_m``.
3. **Floor.** The root height puts the lowest foot joint ``sole_m`` above the floor y = 0
   (the flat floor along gravity of RobustCap; jumps are not followed).

Without a camera the trajectory starts at the origin, with one at the camera's estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float

from diffcap.sensors.keypoints import LANDMARK_JOINTS

LEFT_FOOT = (7, 10)  # SMPL left ankle, left foot
RIGHT_FOOT = (8, 11)
_LM = np.array(list(LANDMARK_JOINTS))
_JOINT = np.array([LANDMARK_JOINTS[i] for i in _LM])


@dataclass(frozen=True)
class TranslationConfig:
    sharpness_m: float = 0.01
    """Height difference of the feet (m) over which contact moves from one to the other."""
    conf_threshold: float = 0.8
    """Mean limb-keypoint confidence from which the camera estimate is used (RobustCap: 0.8)."""
    min_points: int = 6
    """Fewest limb keypoints (confidence >= 0.5) for a camera estimate."""
    pull: float = 0.05
    """Per-frame lerp towards the camera's horizontal root position."""
    reset_m: float = 1.0
    """Snap to the camera estimate when further than this (metres)."""
    sole_m: float = 0.03
    """Height of the lowest foot joint above the floor when standing (SMPL foot joint ~3 cm)."""


def camera_root(
    rel_cam: Float[np.ndarray, "*frames 24 3"],
    uv: Float[np.ndarray, "*frames 12 2"],
    w: Float[np.ndarray, "*frames 12"],
) -> np.ndarray:
    """Camera-frame root positions t (..., 3) with ``rel_cam`` the joints relative to the root
    in camera axes (metres) and ``uv`` the 12 limb keypoints on the Z = 1 plane: minimises
    sum w (u (X_z + t_z) - (X_x + t_x))^2 + (same for v), linear in t (normal equations, one
    3x3 system per frame). NaN where ill-posed or behind the camera."""
    X = rel_cam[..., _JOINT, :]
    u, v = uv[..., 0], uv[..., 1]
    one, zero = np.ones_like(u), np.zeros_like(u)
    A = np.concatenate([np.stack([one, zero, -u], -1), np.stack([zero, one, -v], -1)], -2)  # (..., 24, 3)
    b = np.concatenate([u * X[..., 2] - X[..., 0], v * X[..., 2] - X[..., 1]], -1)  # (..., 24)
    ww = np.concatenate([w, w], -1)[..., None]
    M = np.swapaxes(A * ww, -1, -2) @ A
    rhs = (np.swapaxes(A * ww, -1, -2) @ b[..., None])[..., 0]
    ok = np.abs(np.linalg.det(M)) > 1e-12
    t = np.full(rhs.shape, np.nan)
    t[ok] = np.linalg.solve(M[ok], rhs[ok][..., None])[..., 0]
    t[~(np.isfinite(t).all(-1) & (t[..., 2] > 0.3))] = np.nan
    return t


class RootTracker:
    """Causal root translation (world, metres), frame by frame in order; the per-frame
    quantities (feet, contact weights, camera estimates) of a chunk are computed at once."""

    def __init__(
        self, K=None, cam_R=None, cam_t=None, use_camera: bool = True, config: TranslationConfig | None = None
    ):
        self.cfg = config or TranslationConfig()
        self.use_camera = use_camera and K is not None and cam_R is not None
        if self.use_camera:
            self.K_inv = np.linalg.inv(np.asarray(K, np.float64))
            self.cam_R = np.asarray(cam_R, np.float64)
            self.cam_t = np.zeros(3) if cam_t is None else np.asarray(cam_t, np.float64)
        self.prev_feet: np.ndarray | None = None
        self.xz: np.ndarray | None = None
        self.camera_frames = 0

    def _camera_estimates(self, rel: np.ndarray, kp2d: np.ndarray) -> np.ndarray:
        """(N, 3) world root positions from the camera, NaN where the keypoints are not
        confident enough (``conf_threshold``, ``min_points``) or the solve is ill-posed."""
        kp = kp2d[:, _LM]
        conf = np.clip(np.nan_to_num(kp[..., 2]), 0.0, 1.0)
        ok = conf >= 0.5
        uv1 = np.concatenate([np.nan_to_num(kp[..., :2]), np.ones(kp.shape[:2] + (1,))], -1) @ self.K_inv.T
        t = camera_root(rel @ self.cam_R.T, uv1[..., :2] / uv1[..., 2:], np.where(ok, conf, 0.0))
        t[(conf.mean(-1) < self.cfg.conf_threshold) | (ok.sum(-1) < self.cfg.min_points)] = np.nan
        return (t - self.cam_t) @ self.cam_R  # cam_R^T (t - cam_t), row vectors

    def _camera_estimate(self, rel: np.ndarray, kp2d: np.ndarray) -> np.ndarray | None:
        """One frame of :meth:`_camera_estimates` (None instead of NaN)."""
        c = self._camera_estimates(np.asarray(rel, np.float64)[None], np.asarray(kp2d)[None])[0]
        return None if np.isnan(c).any() else c

    def step(
        self, joints_rel: Float[np.ndarray, "24 3"], kp2d: Float[np.ndarray, "33 3"] | None = None
    ) -> np.ndarray:
        """One frame -> (3,) world root position."""
        kp = None if kp2d is None else np.asarray(kp2d)[None]
        return self.run(torch.as_tensor(np.asarray(joints_rel))[None], kp)[0].double().numpy()

    def run(self, joints_rel: Float[torch.Tensor, "frames 24 3"], kp2d=None) -> torch.Tensor:
        """Many frames in order -> (N, 3) world root positions (continues the tracker's state)."""
        rel = joints_rel.detach().double().numpy()
        n, cfg = len(rel), self.cfg
        if n == 0:
            return torch.zeros(0, 3)
        h_l, h_r = rel[:, list(LEFT_FOOT), 1].min(-1), rel[:, list(RIGHT_FOOT), 1].min(-1)
        feet = np.stack([rel[:, list(LEFT_FOOT)].mean(1), rel[:, list(RIGHT_FOOT)].mean(1)], 1)  # (N, 2, 3)
        w_left = 1.0 / (1.0 + np.exp(-np.clip((h_r - h_l) / cfg.sharpness_m, -60.0, 60.0)))
        cam = (
            self._camera_estimates(rel, np.asarray(kp2d))
            if self.use_camera and kp2d is not None
            else np.full((n, 3), np.nan)
        )
        has_cam = ~np.isnan(cam).any(-1)
        out = np.empty((n, 3))
        out[:, 1] = cfg.sole_m - np.minimum(h_l, h_r)
        for t in range(n):  # only the recursion is sequential
            if self.xz is None:
                self.xz = cam[t, [0, 2]].copy() if has_cam[t] else np.zeros(2)
            elif self.prev_feet is not None:
                move = w_left[t] * (self.prev_feet[0] - feet[t, 0]) + (1.0 - w_left[t]) * (
                    self.prev_feet[1] - feet[t, 1]
                )
                self.xz = self.xz + move[[0, 2]]
            if has_cam[t]:
                self.camera_frames += 1
                gap = cam[t, [0, 2]] - self.xz
                self.xz = (
                    cam[t, [0, 2]].copy() if np.linalg.norm(gap) > cfg.reset_m else self.xz + cfg.pull * gap
                )
            self.prev_feet = feet[t]
            out[t, 0], out[t, 2] = self.xz
        return torch.from_numpy(out).float()
