"""A static pinhole camera (OpenCV convention) and the random placement used for synthesis.

Camera frame: x right, y down in the image, z along the viewing direction. Extrinsics map the
world (Y up, metres) into it: ``X_cam = R X_world + t``; pixels are ``K (X_cam / Z_cam)``.
These are exactly the Recording's ``K``, ``cam_R``, ``cam_t`` and ``image_size``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.geometry import axis_rotation

#: Depth below which a point counts as not in front of the camera, metres.
NEAR_M = 1e-3


@dataclass(frozen=True, eq=False)
class Camera:
    """Pinhole camera: intrinsics ``K`` (pixels), world->camera ``R``, ``t`` (metres), image size."""

    K: Float[Tensor, "3 3"]
    R: Float[Tensor, "3 3"]
    t: Float[Tensor, " 3"]
    width: int
    height: int

    @property
    def center(self) -> Float[Tensor, " 3"]:
        """Camera position in the world, metres."""
        return -(self.R.T @ self.t)

    def to_camera(self, points_world: Float[Tensor, "*batch 3"]) -> Float[Tensor, "*batch 3"]:
        """World points (metres) to the camera frame (metres, OpenCV axes)."""
        R, t = self.R.to(points_world), self.t.to(points_world)
        return points_world @ R.T + t

    def project(
        self, points_world: Float[Tensor, "*batch 3"]
    ) -> tuple[Float[Tensor, "*batch 2"], Float[Tensor, "*batch"]]:
        """Pixel coordinates and camera depth (metres) of world points.

        Pixels are meaningless where depth <= 0 (behind the camera); callers mask those.
        """
        cam = self.to_camera(points_world)
        depth = cam[..., 2]
        safe = torch.where(depth.abs() < NEAR_M, torch.full_like(depth, NEAR_M), depth)
        return self.z1_to_pixels(cam[..., :2] / safe[..., None]), depth

    def z1_to_pixels(self, xy: Float[Tensor, "*batch 2"]) -> Float[Tensor, "*batch 2"]:
        """Points on the camera's Z=1 plane (metres per metre of depth) to pixels."""
        K = self.K.to(xy)
        return xy @ K[:2, :2].T + K[:2, 2]

    def pixels_to_z1(self, uv: Float[Tensor, "*batch 2"]) -> Float[Tensor, "*batch 2"]:
        """Pixels to the camera's Z=1 plane (K^-1), the frame of the model's keypoints."""
        Kinv = torch.linalg.inv(self.K.to(torch.float64)).to(uv)
        return uv @ Kinv[:2, :2].T + Kinv[:2, 2]

    def in_image(self, uv: Float[Tensor, "*batch 2"]) -> Tensor:
        """True where pixel coordinates fall inside the image [0, width) x [0, height)."""
        u, v = uv[..., 0], uv[..., 1]
        return (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)

    def to_dict(self) -> dict[str, Any]:
        """Plain lists under the Recording's key names (JSON-safe)."""
        return {
            "K": self.K.tolist(),
            "cam_R": self.R.tolist(),
            "cam_t": self.t.tolist(),
            "image_size": [int(self.width), int(self.height)],
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Camera:
        """Inverse of :meth:`to_dict`; values may be lists, numpy arrays or tensors."""

        def f32(x: Any) -> Tensor:
            return torch.as_tensor(x, dtype=torch.float32).clone()

        w, h = (int(v) for v in torch.as_tensor(d["image_size"]).tolist())
        return Camera(f32(d["K"]), f32(d["cam_R"]), f32(d["cam_t"]).reshape(3), w, h)


def intrinsics(focal: float, width: int, height: int) -> Float[Tensor, "3 3"]:
    """K (pixels) with fx = fy = ``focal`` and the principal point at the image centre."""
    return torch.tensor(
        [[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]], dtype=torch.float32
    )


def look_at_rotation(
    eye: Float[Tensor, " 3"], target: Float[Tensor, " 3"], roll_rad: float = 0.0
) -> Float[Tensor, "3 3"]:
    """World->camera rotation of a camera at ``eye`` looking at ``target`` (world Y up), rolled."""
    forward = torch.nn.functional.normalize(target - eye, dim=0)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=eye.dtype)
    right = torch.nn.functional.normalize(torch.linalg.cross(forward, up), dim=0)
    down = torch.linalg.cross(forward, right)
    R = torch.stack([right, down, forward])
    return axis_rotation("Z", torch.tensor(roll_rad, dtype=eye.dtype)) @ R


def place_camera_looking_at(
    joints_world: Float[Tensor, "time joints 3"],
    generator: torch.Generator,
    width: int = 1920,
    height: int = 1080,
    focal_range: tuple[float, float] = (1000.0, 1500.0),
    yaw_deg: float = 180.0,
    pitch_deg: float = 30.0,
    roll_deg: float = 5.0,
    depth_range: tuple[float, float] = (3.0, 8.0),
    lateral_jitter_m: float = 0.0,
    min_depth_m: float = 1.0,
    keep_in_view: bool = False,
    max_depth_m: float = 40.0,
) -> Camera:
    """A random static camera around the subject, looking at its mean pelvis (world, metres).

    Follows the official synthesis: yaw U(±yaw_deg) around the subject, pitch U(±pitch_deg)
    (positive = above, looking down), roll U(±roll_deg); the mean pelvis sits at camera depth
    lerp(lo, hi, U^3) (U^3 favours near cameras, as the official lerp([-1,-1,3], [1,1,8], U^3)).
    ``lateral_jitter_m`` moves the pelvis off the optical axis by U(±jitter) in camera x and y
    (the official code uses up to ±1 m; 0 keeps it centred). Then the camera backs away along
    its axis until every joint of every frame is at least ``min_depth_m`` in front. fx = fy ~
    U(focal_range) pixels (1000-1500 at 1920x1080 is a 65-88 degree horizontal field of view).
    The camera stays put for the whole clip: a subject may walk out of view, as in real capture.
    With ``keep_in_view`` it aims at the middle of the whole path instead and backs away (up to
    ``max_depth_m``) until every joint of every frame is inside the image with a 5 % margin:
    the in-view captures (``clean``, ``noisy``, ``occluded``) must not lose the subject.
    """

    def uniform(lo: float, hi: float) -> float:
        return lo + (hi - lo) * float(torch.rand((), generator=generator, dtype=torch.float64))

    focal = uniform(*focal_range)
    yaw = torch.deg2rad(torch.tensor(uniform(-yaw_deg, yaw_deg)))
    pitch = torch.deg2rad(torch.tensor(uniform(-pitch_deg, pitch_deg)))
    roll = float(torch.deg2rad(torch.tensor(uniform(-roll_deg, roll_deg))))
    u = uniform(0.0, 1.0)
    depth = depth_range[0] + (depth_range[1] - depth_range[0]) * u**3
    jitter = torch.tensor(
        [uniform(-lateral_jitter_m, lateral_jitter_m), uniform(-lateral_jitter_m, lateral_jitter_m)]
    )

    joints = joints_world.detach().to(torch.float32)
    target = joints[:, 0].mean(0)
    if keep_in_view:
        lo, hi = joints[:, 0].amin(0), joints[:, 0].amax(0)
        target = 0.5 * (lo + hi)
    to_camera = torch.stack(
        [torch.sin(yaw) * torch.cos(pitch), torch.sin(pitch), torch.cos(yaw) * torch.cos(pitch)]
    )
    eye = target + depth * to_camera
    R = look_at_rotation(eye, target, roll)
    t = -(R @ eye)
    t[:2] += jitter
    nearest = float((joints.reshape(-1, 3) @ R.T + t)[:, 2].min())
    if nearest < min_depth_m:
        t[2] += min_depth_m - nearest
    K = intrinsics(focal, width, height)
    if keep_in_view:
        pts = joints.reshape(-1, 3)
        margin = torch.tensor([0.05 * width, 0.05 * height])
        size = torch.tensor([float(width), float(height)])
        while float(t[2]) < max_depth_m:
            cam = pts @ R.T + t
            uv = cam[:, :2] / cam[:, 2:] * torch.stack([K[0, 0], K[1, 1]]) + K[:2, 2]
            if bool(((uv >= margin) & (uv <= size - margin)).all()):
                break
            t[2] += 0.25
    return Camera(K, R, t, width, height)
