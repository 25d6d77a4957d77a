"""Model input normalisation of keypoints and IMU readings."""

from __future__ import annotations

import torch

from diffcap.geometry import axis_angle_to_matrix, axis_rotation
from diffcap.sensors.camera import intrinsics
from diffcap.sensors.normalize import ACC_SCALE, normalize_imu, normalize_keypoints


def test_normalize_imu_identity():
    out = normalize_imu(torch.eye(3).expand(4, 6, 3, 3), torch.zeros(4, 6, 3))
    assert out.shape == (4, 72)
    assert torch.equal(out[:, :54], torch.eye(3).flatten().repeat(6)[None].expand(4, 54))
    assert torch.equal(out[:, 54:], torch.zeros(4, 18))


def test_normalize_imu_formula_and_yaw_invariance():
    g = torch.Generator().manual_seed(0)
    ori = axis_angle_to_matrix(torch.randn(5, 6, 3, generator=g, dtype=torch.float64))
    acc = torch.randn(5, 6, 3, generator=g, dtype=torch.float64) * 5
    out = normalize_imu(ori, acc)
    Rr = ori[:, 5]
    for i in range(5):
        assert torch.allclose(out[:, 9 * i : 9 * i + 9], (Rr.mT @ ori[:, i]).flatten(-2))
        a = (Rr.mT @ (acc[:, i] - acc[:, 5])[..., None])[..., 0] / ACC_SCALE
        assert torch.allclose(out[:, 54 + 3 * i : 57 + 3 * i], a)
    assert torch.allclose(out[:, 45:54], Rr.flatten(-2))  # the root keeps its world orientation
    assert torch.allclose(out[:, 69:], (Rr.mT @ acc[:, 5, :, None])[..., 0] / ACC_SCALE)
    # Turning the whole world changes only the root orientation entries.
    G = axis_rotation("Y", torch.tensor(0.8, dtype=torch.float64))
    turned = normalize_imu(G @ ori, (G @ acc[..., None])[..., 0])
    assert torch.allclose(turned[:, :45], out[:, :45]) and torch.allclose(turned[:, 54:], out[:, 54:])


def test_normalize_imu_invalid_sensors_are_zero():
    ori = torch.eye(3).repeat(3, 6, 1, 1)
    acc = torch.ones(3, 6, 3)
    ori[0, 2] = float("nan")  # frame 0: left lower leg dropped
    acc[1, 5] = float("nan")  # frame 1: pelvis dropped -> nothing is defined
    valid = torch.ones(3, 6, dtype=torch.bool)
    valid[2, 0] = False  # frame 2: left forearm flagged invalid
    out = normalize_imu(ori, acc, valid)
    assert torch.isfinite(out).all()
    assert torch.equal(out[0, 18:27], torch.zeros(9)) and torch.equal(out[0, 60:63], torch.zeros(3))
    assert out[0, :9].abs().sum() > 0
    assert torch.equal(out[1], torch.zeros(72))
    assert torch.equal(out[2, :9], torch.zeros(9)) and out[2, 9:18].abs().sum() > 0


def _detections(K: torch.Tensor, xy: torch.Tensor, conf: torch.Tensor) -> torch.Tensor:
    uv = xy @ K[:2, :2].T + K[:2, 2]
    return torch.cat([uv, conf[..., None]], -1)


def test_normalize_keypoints_steps():
    g = torch.Generator().manual_seed(1)
    xy = torch.rand(2, 33, 2, generator=g, dtype=torch.float64) * 0.3 - 0.1  # Z=1 plane
    conf = torch.rand(2, 33, generator=g, dtype=torch.float64) * 0.5 + 0.5
    K = intrinsics(1200.0, 1920, 1080).double()
    out = normalize_keypoints(_detections(K, xy, conf), K)
    scale = (xy.amax(1) - xy.amin(1)).amax(-1)
    hip = xy[:, 23] / scale[:, None]
    assert torch.allclose(out[:, 23, :2], hip)  # LEFT_HIP keeps its scaled absolute value
    others = [i for i in range(33) if i != 23]
    assert torch.allclose(out[:, others, :2], xy[:, others] / scale[:, None, None] - hip[:, None])
    assert torch.allclose(out[..., 2], conf)
    # The same detections under another focal length give the same relative keypoints.
    K2 = intrinsics(900.0, 1280, 720).double()
    out2 = normalize_keypoints(_detections(K2, xy, conf), K2)
    assert torch.allclose(out2[:, others], out[:, others])


def test_normalize_keypoints_missing_points_and_frames():
    K = intrinsics(1000.0, 1920, 1080)
    xy = torch.linspace(-0.2, 0.2, 33)[:, None].repeat(1, 2)
    conf = torch.full((3, 33), 0.9)
    kp = _detections(K, xy[None].expand(3, 33, 2), conf)
    kp[0, 5], kp[0, 32] = 0.0, 0.0  # two missed points; 32 was a bbox corner
    kp[1] = 0.0  # no detection
    kp[2, 23] = 0.0  # the reference itself is missing: fall back to the right hip
    out = normalize_keypoints(kp.unsqueeze(0), K)[0]  # with a leading batch dimension
    assert torch.equal(out[0, 5], torch.zeros(3)) and torch.equal(out[0, 32], torch.zeros(3))
    scale0 = float(xy[31, 0] - xy[0, 0])  # bbox of the detected points only
    assert torch.allclose(out[0, 23, :2], xy[23] / scale0, atol=1e-5)
    assert torch.equal(out[1], torch.zeros(33, 3))
    scale2 = float(xy[32, 0] - xy[0, 0])
    assert torch.allclose(out[2, 24], torch.tensor([0.0, 0.0, 0.9]), atol=1e-5)
    assert torch.allclose(out[2, 23], torch.cat([xy[24] / scale2, torch.zeros(1)]), atol=1e-5)
    assert torch.isfinite(out).all()
