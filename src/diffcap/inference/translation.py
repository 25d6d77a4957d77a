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

import math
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
    rel_cam: Float[np.ndarray, "24 3"], uv: Float[np.ndarray, "12 2"], w: Float[np.ndarray, " 12"]
) -> np.ndarray | None:
    """Camera-frame root position t (3,) with ``rel_cam`` the joints relative to the root in
    camera axes (metres) and ``uv`` the 12 limb keypoints on the Z = 1 plane: minimises
    sum w (u (X_z + t_z) - (X_x + t_x))^2 + (same for v), linear in t. None if ill-posed or
    behind the camera."""
    X = rel_cam[_JOINT]
    A = np.zeros((24, 3))
    b = np.zeros(24)
    A[0::2, 0], A[0::2, 2], b[0::2] = 1.0, -uv[:, 0], uv[:, 0] * X[:, 2] - X[:, 0]
    A[1::2, 1], A[1::2, 2], b[1::2] = 1.0, -uv[:, 1], uv[:, 1] * X[:, 2] - X[:, 1]
    sw = np.sqrt(np.repeat(w, 2))
    t, *_ = np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)
    if not np.all(np.isfinite(t)) or t[2] <= 0.3:
        return None
    return t


class RootTracker:
    """Causal root translation (world, metres) from one captured frame at a time."""

    def __init__(self, K=None, cam_R=None, cam_t=None, use_camera: bool = True,
                 config: TranslationConfig | None = None):
        self.cfg = config or TranslationConfig()
        self.use_camera = use_camera and K is not None and cam_R is not None
        if self.use_camera:
            self.K_inv = np.linalg.inv(np.asarray(K, np.float64))
            self.cam_R = np.asarray(cam_R, np.float64)
            self.cam_t = np.zeros(3) if cam_t is None else np.asarray(cam_t, np.float64)
        self.prev_feet: np.ndarray | None = None
        self.xz: np.ndarray | None = None
        self.camera_frames = 0

    def _camera_estimate(self, rel: np.ndarray, kp2d: np.ndarray) -> np.ndarray | None:
        kp = kp2d[_LM]
        conf = np.clip(np.nan_to_num(kp[:, 2]), 0.0, 1.0)
        ok = conf >= 0.5
        if conf.mean() < self.cfg.conf_threshold or ok.sum() < self.cfg.min_points:
            return None
        uv1 = np.concatenate([np.nan_to_num(kp[:, :2]), np.ones((len(kp), 1))], 1) @ self.K_inv.T
        t = camera_root(rel @ self.cam_R.T, uv1[:, :2] / uv1[:, 2:], np.where(ok, conf, 0.0))
        if t is None:
            return None
        return self.cam_R.T @ (t - self.cam_t)

    def step(self, joints_rel: Float[np.ndarray, "24 3"], kp2d: Float[np.ndarray, "33 3"] | None = None
             ) -> np.ndarray:
        rel = np.asarray(joints_rel, np.float64)
        cfg = self.cfg
        h_l, h_r = rel[list(LEFT_FOOT), 1].min(), rel[list(RIGHT_FOOT), 1].min()
        feet = np.stack([rel[list(LEFT_FOOT)].mean(0), rel[list(RIGHT_FOOT)].mean(0)])
        cam = self._camera_estimate(rel, np.asarray(kp2d)) if self.use_camera and kp2d is not None else None
        if self.xz is None:
            self.xz = np.zeros(2) if cam is None else cam[[0, 2]].copy()
        elif self.prev_feet is not None:
            x = float(np.clip((h_r - h_l) / cfg.sharpness_m, -60.0, 60.0))
            w_left = 1.0 / (1.0 + math.exp(-x))
            move = w_left * (self.prev_feet[0] - feet[0]) + (1.0 - w_left) * (self.prev_feet[1] - feet[1])
            self.xz = self.xz + move[[0, 2]]
        if cam is not None:
            self.camera_frames += 1
            gap = cam[[0, 2]] - self.xz
            self.xz = cam[[0, 2]].copy() if np.linalg.norm(gap) > cfg.reset_m else self.xz + cfg.pull * gap
        self.prev_feet = feet
        y = cfg.sole_m - min(h_l, h_r)
        return np.array([self.xz[0], y, self.xz[1]])

    def run(self, joints_rel: Float[torch.Tensor, "frames 24 3"], kp2d=None) -> torch.Tensor:
        """Many frames in order -> (N, 3) world root positions (continues the tracker's state)."""
        rel = joints_rel.detach().double().numpy()
        kp = None if kp2d is None else np.asarray(kp2d)
        out = [self.step(rel[t], None if kp is None else kp[t]) for t in range(len(rel))]
        return torch.from_numpy(np.stack(out)).float() if out else torch.zeros(0, 3)
