"""The model's input normalisation of 2D keypoints and IMU readings (DiffCap, Pan, Yi et al.,
Sec. 3.2.1, "Joint Diffusion Model"; the IMU part as in RobustCap).

Keypoints: pixels -> camera Z=1 plane (K^-1) -> divided by the frame's bbox scale -> every
point but LEFT_HIP made relative to LEFT_HIP. As in the official code the division comes
first, so LEFT_HIP keeps its *scaled* absolute value (Z=1 position / bbox scale). IMUs: every
sensor in the pelvis sensor's frame, the pelvis sensor itself in the world, accelerations
divided by ``ACC_SCALE``; 72 numbers per frame, orientations first.
"""

from __future__ import annotations

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from diffcap.sensors.keypoints import LEFT_HIP

#: Acceleration divisor (m/s^2), TransPose's ``acc_scale``: brings free accelerations to ~unit.
ACC_SCALE = 30.0
#: Smallest bbox scale on the Z=1 plane: a person ~170 m away, or a detection of 1-2 points.
MIN_BBOX_SCALE = 1e-2
_RIGHT_HIP = 24


def bbox_scale(
    xy: Float[Tensor, "*batch points 2"], seen: Bool[Tensor, "*batch points"], min_scale: float
) -> Float[Tensor, "*batch"]:
    """max(width, height) of the bbox of the ``seen`` points (their units), at least ``min_scale``
    (also where none is seen)."""
    big = torch.finfo(xy.dtype).max
    lo = torch.where(seen[..., None], xy, big).amin(-2)
    hi = torch.where(seen[..., None], xy, -big).amax(-2)
    return (hi - lo).amax(-1).clamp_min(min_scale)


def normalize_keypoints(
    kp2d: Float[Tensor, "*batch time 33 3"],
    K: Float[Tensor, "3 3"],
    min_scale: float = MIN_BBOX_SCALE,
) -> Float[Tensor, "*batch time 33 3"]:
    """Pixel detections (x, y, conf) to the model's root-relative, bbox-scaled Z=1 keypoints.

    Only points with conf > 0 define the bbox; their output is (x, y, conf), others are zero,
    and a frame without any detection is all zeros. If LEFT_HIP itself is missing, the right
    hip (else the mean of the detected points) serves as the reference point instead, and the
    LEFT_HIP slot carries that reference's scaled position with confidence 0.
    """
    conf = kp2d[..., 2]
    seen = conf > 0
    Kinv = torch.linalg.inv(K.to(torch.float64)).to(kp2d)
    xy = kp2d[..., :2] @ Kinv[:2, :2].T + Kinv[:2, 2]

    scale = bbox_scale(xy, seen, min_scale)
    any_seen = seen.any(-1)
    scale = torch.where(any_seen, scale, torch.ones_like(scale))
    xy = xy / scale[..., None, None]

    count = seen.sum(-1, keepdim=True).clamp_min(1)
    mean = (xy * seen[..., None]).sum(-2) / count
    ref = torch.where(
        seen[..., LEFT_HIP, None],
        xy[..., LEFT_HIP, :],
        torch.where(seen[..., _RIGHT_HIP, None], xy[..., _RIGHT_HIP, :], mean),
    )
    rel = xy - ref[..., None, :]
    rel = torch.where(seen[..., None], rel, torch.zeros_like(rel))
    rel[..., LEFT_HIP, :] = torch.where(any_seen[..., None], ref, torch.zeros_like(ref))
    out = torch.cat([rel, torch.where(seen, conf, torch.zeros_like(conf))[..., None]], -1)
    return torch.where(any_seen[..., None, None], out, torch.zeros_like(out))


def normalize_imu(
    imu_ori: Float[Tensor, "*batch 6 3 3"],
    imu_acc: Float[Tensor, "*batch 6 3"],
    valid: Bool[Tensor, "*batch 6"] | None = None,
    acc_scale: float = ACC_SCALE,
) -> Float[Tensor, "*batch 72"]:
    """World IMU orientations and free accelerations (m/s^2) to the model's 72 root-relative inputs.

    With R_r the pelvis sensor (index 5): R_r^T R_i and R_r^T (a_i - a_r) / acc_scale for the
    other five, R_r and R_r^T a_r / acc_scale for the pelvis; 6 row-major 3x3 matrices, then
    6 x 3 accelerations. A sensor that is invalid (``valid`` False or any NaN) gives zeros;
    an invalid pelvis sensor zeroes the whole frame, since everything is relative to it.
    """
    ok = torch.isfinite(imu_ori).flatten(-2).all(-1) & torch.isfinite(imu_acc).all(-1)
    if valid is not None:
        ok = ok & valid
    ok = ok & ok[..., 5:6]
    ori = torch.where(ok[..., None, None], imu_ori, torch.eye(3, dtype=imu_ori.dtype))
    acc = torch.where(ok[..., None], imu_acc, torch.zeros_like(imu_acc))

    root = ori[..., 5, :, :]
    root_t = root.transpose(-1, -2)[..., None, :, :]
    rel_ori = root_t @ ori
    rel_ori[..., 5, :, :] = root
    rel_acc = acc - acc[..., 5:6, :]
    rel_acc[..., 5, :] = acc[..., 5, :]
    rel_acc = (root_t @ rel_acc[..., None])[..., 0] / acc_scale

    rel_ori = torch.where(ok[..., None, None], rel_ori, torch.zeros_like(rel_ori))
    rel_acc = torch.where(ok[..., None], rel_acc, torch.zeros_like(rel_acc))
    return torch.cat([rel_ori.flatten(-3), rel_acc.flatten(-2)], -1)
