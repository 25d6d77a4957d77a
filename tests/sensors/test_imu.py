"""Virtual IMUs: kinematics of the finite-difference accelerations, orientations, noise model."""

from __future__ import annotations

import math

import pytest
import torch

from diffcap.body.skeleton import Skeleton, forward_kinematics
from diffcap.geometry import axis_rotation, geodesic_angle
from diffcap.indices import IMU_JOINTS, IMU_NAMES
from diffcap.sensors.imu import (
    GRAVITY,
    ImuNoiseModel,
    ImuSites,
    acceleration_step,
    finite_difference_acceleration,
    synthesize_imu,
)

FPS = 60.0
SK = Skeleton.smpl_neutral()


def _pose(local_rot: torch.Tensor, trans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return forward_kinematics(local_rot, SK.offsets.to(local_rot), trans)


def _still_pose(n: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    rot = torch.eye(3, dtype=dtype).repeat(n, 24, 1, 1)
    rot[:, 16] = axis_rotation("Z", torch.tensor(-1.2, dtype=dtype))
    rot[:, 18] = axis_rotation("Y", torch.tensor(0.7, dtype=dtype))
    rot[:, 4] = axis_rotation("X", torch.tensor(0.5, dtype=dtype))
    return rot


def test_order_and_joints():
    assert IMU_NAMES[0] == "left_forearm" and IMU_NAMES[5] == "pelvis"
    assert IMU_JOINTS == (18, 19, 4, 5, 15, 0)


def test_constant_velocity_gives_zero_free_acceleration():
    n = 120
    t = torch.arange(n, dtype=torch.float64) / FPS
    trans = torch.stack([1.3 * t, 0.9 + 0.0 * t, -0.4 * t], -1)
    g, j = _pose(_still_pose(n), trans)
    ori, acc = synthesize_imu(g, j, FPS)
    assert ori.shape == (n, 6, 3, 3) and acc.shape == (n, 6, 3)
    assert acc.abs().max() < 1e-8


def test_uniform_circular_motion_is_centripetal():
    n, r, omega = 240, 1.5, 1.2  # metres, rad/s
    t = torch.arange(n, dtype=torch.float64) / FPS
    trans = torch.stack([r * torch.cos(omega * t), torch.full_like(t, 1.0), r * torch.sin(omega * t)], -1)
    g, j = _pose(_still_pose(n), trans)
    _, acc = synthesize_imu(g, j, FPS)
    # With a constant orientation every site moves on its own circle of radius r.
    inner = acc[4:-4]
    v = r * omega
    mag = inner.norm(dim=-1)
    assert torch.allclose(mag, torch.full_like(mag, v**2 / r), rtol=1e-3)
    to_centre = torch.nn.functional.normalize(-(trans[4:-4, [0, 2]]), dim=-1)
    direction = torch.nn.functional.normalize(inner[..., [0, 2]], dim=-1)
    assert ((direction * to_centre[:, None]).sum(-1) > 0.9999).all()
    assert inner[..., 1].abs().max() < 1e-8
    # Ends repeat the nearest computed value (n = 2 at 60 fps).
    assert torch.equal(acc[0], acc[2]) and torch.equal(acc[1], acc[2])
    assert torch.equal(acc[-1], acc[-3])


def test_rotating_pelvis_orientation_and_site_acceleration():
    n, omega = 180, 2.0
    t = torch.arange(n, dtype=torch.float64) / FPS
    rot = torch.eye(3, dtype=torch.float64).repeat(n, 24, 1, 1)
    rot[:, 0] = axis_rotation("Y", omega * t)
    g, j = _pose(rot, torch.zeros(n, 3, dtype=torch.float64))
    sites = ImuSites.from_skeleton(SK)
    ori, acc = synthesize_imu(g, j, FPS, sites=sites)
    expected = axis_rotation("Y", omega * t)
    assert torch.allclose(ori[:, 5], expected, atol=1e-12)
    assert torch.allclose(ori[:, 0], expected, atol=1e-12)  # unrotated arm turns with the body
    angle = geodesic_angle(ori[0, 5], ori[30, 5])
    assert math.isclose(float(angle), omega * 30 / FPS, rel_tol=1e-9)
    # Pelvis sensor: centripetal omega^2 * (horizontal distance to the axis), pointing inwards.
    site = sites.offsets[5].double()
    radius = float(site[[0, 2]].norm())
    inner = acc[4:-4, 5]
    h = 2 / FPS * omega  # finite-difference attenuation for n = 2: 2(1 - cos h) / h^2
    expected_mag = omega**2 * radius * 2 * (1 - math.cos(h)) / h**2
    expected_norm = torch.full((n - 8,), expected_mag, dtype=torch.float64)
    assert torch.allclose(inner.norm(dim=-1), expected_norm, rtol=1e-9)
    pos = (expected[4:-4] @ site)[:, [0, 2]]
    assert ((torch.nn.functional.normalize(inner[:, [0, 2]], dim=-1) * -pos / radius).sum(-1) > 0.9999).all()


def test_finite_difference_step_scales_with_fps():
    assert [acceleration_step(f) for f in (10, 30, 60, 120)] == [1, 1, 2, 4]
    for fps in (30.0, 60.0, 120.0):
        t = torch.arange(50, dtype=torch.float64) / fps
        p = torch.stack([0.5 * 3.0 * t**2, -0.5 * 9.0 * t**2, t], -1)  # constant (3, -9, 0)
        acc = finite_difference_acceleration(p, fps)
        assert torch.allclose(acc, torch.tensor([3.0, -9.0, 0.0], dtype=torch.float64).expand(50, 3))
    assert torch.equal(finite_difference_acceleration(torch.ones(2, 3), FPS), torch.zeros(2, 3))


def test_site_positions_override_and_default_sites():
    n = 30
    g, j = _pose(_still_pose(n, torch.float32), torch.zeros(n, 3))
    t = torch.arange(n, dtype=torch.float32) / FPS
    sites = torch.zeros(n, 6, 3)
    sites[..., 1] = 0.5 * 4.0 * t[:, None] ** 2
    _, acc = synthesize_imu(g, j, FPS, site_positions=sites)
    assert torch.allclose(acc[..., 1], torch.full((n, 6), 4.0), atol=1e-3)

    off = ImuSites.from_skeleton(SK).offsets
    wrist = SK.offsets[20]
    along = float(off[0] @ wrist / wrist.norm() ** 2)
    assert 0.5 < along < 0.7  # forearm sensor about 60 % of the way to the wrist
    assert off[0, 1] > 0.02 and off[1, 1] > 0.02  # on the surface, not inside the bone
    assert off[2, 2] > 0.03 and off[3, 2] > 0.03  # lower legs: on the shin (front)
    assert off[4, 1] > 0.1 and off[4, 2] > 0.05  # head: forehead, above and in front
    assert off[5, 2] < -0.05  # pelvis: lower back
    # A bigger subject gets proportionally placed sensors.
    big = ImuSites.from_offsets(SK.offsets * 1.1).offsets
    assert torch.allclose(big, off * 1.1, atol=1e-6)


@pytest.fixture()
def clean_imu():
    n = 600
    t = torch.arange(n, dtype=torch.float64) / FPS
    rot = _still_pose(n)
    rot[:, 0] = axis_rotation("Y", 0.5 * torch.sin(t))
    g, j = _pose(rot, torch.stack([t, 0.9 + 0 * t, 0 * t], -1))
    return synthesize_imu(g, j, FPS)


def test_noise_none_is_identity(clean_imu):
    ori, acc = clean_imu
    o, a, v = ImuNoiseModel.none().apply(ori, acc, FPS, torch.Generator().manual_seed(0))
    assert v.all() and torch.allclose(o, ori) and torch.allclose(a, acc)


def test_noise_bias_is_constant_per_sensor(clean_imu):
    ori, acc = clean_imu
    model = ImuNoiseModel(0.0, 0.0, acc_bias=0.2, ori_bias_deg=0.0, yaw_drift_deg_per_min=0.0,
                          dropout_per_s=0.0)  # fmt: skip
    _, a, _ = model.apply(ori, acc, FPS, torch.Generator().manual_seed(1))
    bias = a - acc
    assert bias.std(0).max() < 1e-9  # constant in time
    assert bias[0].norm(dim=-1).min() > 1e-3 and (bias[0, 0] - bias[0, 1]).norm() > 1e-3


def test_noise_yaw_drift_is_linear_and_bounded(clean_imu):
    ori, acc = clean_imu
    rate_max = 6.0  # degrees per minute
    model = ImuNoiseModel(0.0, 0.0, 0.0, 0.0, yaw_drift_deg_per_min=rate_max, dropout_per_s=0.0)
    o, a, _ = model.apply(ori, acc, FPS, torch.Generator().manual_seed(2))
    err = o @ ori.transpose(-1, -2)  # world-frame error rotation
    yaw = torch.atan2(err[..., 0, 2], err[..., 0, 0])  # rotation about +Y
    assert err[..., 1, 1].min() > 1 - 1e-9  # pure heading error: Y stays Y
    seconds = torch.arange(len(o), dtype=torch.float64) / FPS
    rate = yaw[-1] / seconds[-1]  # rad/s per sensor
    assert torch.allclose(yaw, seconds[:, None] * rate[None], atol=1e-9)
    assert (rate.abs() <= math.radians(rate_max) / 60 + 1e-12).all()
    # Yaw drift rotates the free acceleration without changing its size or vertical part.
    assert torch.allclose(a.norm(dim=-1), acc.norm(dim=-1), atol=1e-9)
    assert torch.allclose(a[..., 1], acc[..., 1], atol=1e-9)


def test_tilt_misalignment_leaks_gravity():
    ori = torch.eye(3, dtype=torch.float64).expand(100, 6, 3, 3)
    acc = torch.zeros(100, 6, 3, dtype=torch.float64)
    model = ImuNoiseModel(0.0, 0.0, 0.0, ori_bias_deg=2.0, yaw_drift_deg_per_min=0.0,
                          dropout_per_s=0.0)  # fmt: skip
    o, a, _ = model.apply(ori, acc, FPS, torch.Generator().manual_seed(3))
    angle = geodesic_angle(o[0], ori[0])
    # |(D - I) g| lies between 2 g sin(tilt/2) and 2 g sin(angle/2); at least it is not zero.
    assert (a[0].norm(dim=-1) <= 2 * GRAVITY * torch.sin(angle / 2) + 1e-9).all()
    assert a.norm(dim=-1).min() > 1e-3


def test_noise_dropout_marks_nan_and_invalid(clean_imu):
    ori, acc = clean_imu
    model = ImuNoiseModel(dropout_per_s=0.5, dropout_s=(0.2, 0.6))
    o, a, v = model.apply(ori, acc, FPS, torch.Generator().manual_seed(4))
    assert v.dtype == torch.bool and v.shape == (600, 6)
    assert torch.equal(torch.isnan(a).any(-1), ~v)
    assert torch.equal(torch.isnan(o).flatten(-2).any(-1), ~v)
    assert torch.isfinite(a[v]).all()
    assert 0.03 < float((~v).float().mean()) < 0.4  # about rate x mean duration = 0.2


def test_noise_is_deterministic(clean_imu):
    ori, acc = clean_imu
    model = ImuNoiseModel(dropout_per_s=0.3)
    r1 = model.apply(ori, acc, FPS, torch.Generator().manual_seed(7))
    r2 = model.apply(ori, acc, FPS, torch.Generator().manual_seed(7))
    r3 = model.apply(ori, acc, FPS, torch.Generator().manual_seed(8))
    for x, y in zip(r1, r2, strict=True):
        assert torch.equal(torch.nan_to_num(x.double()), torch.nan_to_num(y.double()))
    assert not torch.equal(torch.nan_to_num(r1[1]), torch.nan_to_num(r3[1]))
