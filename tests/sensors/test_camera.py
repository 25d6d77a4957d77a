"""Pinhole projection against analytic cases; the random static camera placement."""

from __future__ import annotations

import json
import math

import torch

from diffcap.sensors.camera import Camera, intrinsics, look_at_rotation, place_camera_looking_at


def _identity_camera(f: float = 1000.0) -> Camera:
    return Camera(intrinsics(f, 1920, 1080), torch.eye(3), torch.zeros(3), 1920, 1080)


def test_point_on_axis_projects_to_principal_point():
    cam = _identity_camera()
    uv, depth = cam.project(torch.tensor([[0.0, 0.0, 4.0]]))
    assert torch.allclose(uv, torch.tensor([[960.0, 540.0]]))
    assert torch.allclose(depth, torch.tensor([4.0]))


def test_offset_point_follows_pinhole_formula():
    K = torch.tensor([[1100.0, 0.0, 950.0], [0.0, 1050.0, 530.0], [0.0, 0.0, 1.0]])
    R = look_at_rotation(torch.tensor([1.0, 2.0, 5.0]), torch.tensor([0.0, 1.0, 0.0]), 0.05)
    t = torch.tensor([0.1, -0.2, 0.3])
    cam = Camera(K, R, t, 1920, 1080)
    X = torch.tensor([0.3, 1.2, -0.5])
    Xc = R @ X + t
    uv, depth = cam.project(X)
    assert torch.allclose(uv, torch.stack([1100 * Xc[0] / Xc[2] + 950, 1050 * Xc[1] / Xc[2] + 530]))
    assert torch.allclose(depth, Xc[2])
    # y is down: a point above the axis lands in the upper half of the image.
    up = _identity_camera().project(torch.tensor([0.0, -0.5, 3.0]))[0]
    assert up[1] < 540
    # K^-1 and K are inverses; the camera centre maps to the camera origin.
    assert torch.allclose(cam.z1_to_pixels(cam.pixels_to_z1(uv)), uv, atol=1e-3)
    assert torch.allclose(cam.pixels_to_z1(uv), Xc[:2] / Xc[2], atol=1e-6)
    assert torch.allclose(cam.to_camera(cam.center), torch.zeros(3), atol=1e-6)


def test_look_at_is_opencv():
    R = look_at_rotation(torch.tensor([0.0, 0.0, 5.0]), torch.zeros(3))
    # Facing the subject (who faces +Z) from +Z: image right is world +X (the subject's left),
    # image down is world -Y, the viewing direction is world -Z.
    assert torch.allclose(R, torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]), atol=1e-6)


def test_dict_round_trip_is_json_safe():
    cam = place_camera_looking_at(torch.randn(10, 24, 3), torch.Generator().manual_seed(0))
    d = json.loads(json.dumps(cam.to_dict()))
    assert set(d) == {"K", "cam_R", "cam_t", "image_size"}
    back = Camera.from_dict(d)
    assert torch.equal(back.K, cam.K) and torch.equal(back.R, cam.R) and torch.equal(back.t, cam.t)
    assert (back.width, back.height) == (1920, 1080)


def _walk_joints(n: int = 300) -> torch.Tensor:
    t = torch.arange(n) / 60.0
    base = torch.randn(24, 3, generator=torch.Generator().manual_seed(1)) * 0.3
    return base[None] + torch.stack([1.2 * t, 0.9 + 0 * t, 0 * t], -1)[:, None]


def test_placement_ranges_and_aim():
    joints = _walk_joints()
    target = joints[:, 0].mean(0)
    depths = []
    for seed in range(40):
        cam = place_camera_looking_at(joints, torch.Generator().manual_seed(seed))
        R = cam.R
        assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-5)
        assert math.isclose(float(torch.linalg.det(R)), 1.0, abs_tol=1e-5)
        assert 1000 <= float(cam.K[0, 0]) <= 1500 and cam.K[0, 0] == cam.K[1, 1]
        assert (cam.width, cam.height) == (1920, 1080)
        # The mean pelvis is on the optical axis (the min-depth shift moves along it).
        uv, depth = cam.project(target)
        assert torch.allclose(uv, cam.K[:2, 2], atol=1e-2)
        depths.append(float(depth))
        # Pitch within +-30 degrees, roll within +-5 degrees.
        assert abs(float(R[2, 1])) <= math.sin(math.radians(30)) + 1e-5
        assert abs(float(R[0, 1])) <= math.sin(math.radians(5)) + 1e-5
        # Every joint of every frame is in front of the camera.
        assert float(cam.to_camera(joints)[..., 2].min()) >= 1.0 - 1e-4
    depths_t = torch.tensor(depths)
    assert depths_t.min() >= 3.0 - 1e-4
    assert depths_t.median() < 5.5  # U^3 favours near cameras (median 3 + 5/8)


def test_placement_backs_away_from_a_walk_past_the_camera():
    n = 600
    t = torch.arange(n) / 60.0
    joints = torch.zeros(n, 24, 3)
    joints[..., 2] = (1.5 * t - 7.5)[:, None]  # 15 m along Z through the mean position
    for seed in range(10):
        cam = place_camera_looking_at(joints, torch.Generator().manual_seed(seed), min_depth_m=0.8)
        assert float(cam.to_camera(joints)[..., 2].min()) >= 0.8 - 1e-4


def test_placement_is_deterministic_and_seed_dependent():
    joints = _walk_joints()
    a = place_camera_looking_at(joints, torch.Generator().manual_seed(5))
    b = place_camera_looking_at(joints, torch.Generator().manual_seed(5))
    c = place_camera_looking_at(joints, torch.Generator().manual_seed(6))
    assert torch.equal(a.R, b.R) and torch.equal(a.t, b.t) and torch.equal(a.K, b.K)
    assert not torch.equal(a.R, c.R)


def test_lateral_jitter_moves_the_subject_off_centre():
    joints = _walk_joints()
    cam = place_camera_looking_at(joints, torch.Generator().manual_seed(2), lateral_jitter_m=1.0)
    uv, _ = cam.project(joints[:, 0].mean(0))
    assert (uv - cam.K[:2, 2]).norm() > 1.0
