import math

import pytest
import torch

from diffcap import geometry as g


def rand_rot(n: int, seed: int = 0) -> torch.Tensor:
    return g.axis_angle_to_matrix(torch.randn(n, 3, generator=torch.Generator().manual_seed(seed)))


def test_conversions_round_trip():
    R = rand_rot(64)
    assert torch.allclose(g.sixd_to_matrix(g.matrix_to_6d(R)), R, atol=1e-5)
    assert torch.allclose(g.quat_to_matrix(g.matrix_to_quat(R)), R, atol=1e-5)
    assert torch.allclose(g.axis_angle_to_matrix(g.matrix_to_axis_angle(R)), R, atol=1e-5)


def test_6d_is_first_two_columns():
    R = rand_rot(1)[0]
    assert torch.allclose(g.matrix_to_6d(R), torch.cat([R[:, 0], R[:, 1]]))


def test_quaternion_is_scalar_first():
    R = g.axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    q = g.matrix_to_quat(R)
    s = math.sqrt(0.5)
    assert torch.allclose(q, torch.tensor([s, 0, 0, s]), atol=1e-6)


def test_euler_order_means_intrinsic_product():
    a = torch.tensor([30.0, -20.0, 70.0])
    R = g.euler_to_matrix(a, "ZXY")
    rad = torch.deg2rad(a)
    expect = g.axis_rotation("Z", rad[0]) @ g.axis_rotation("X", rad[1]) @ g.axis_rotation("Y", rad[2])
    assert torch.allclose(R, expect, atol=1e-6)
    # A +90 deg turn about Z takes +X to +Y (right-handed).
    v = g.axis_rotation("Z", torch.tensor(math.pi / 2)) @ torch.tensor([1.0, 0, 0])
    assert torch.allclose(v, torch.tensor([0.0, 1, 0]), atol=1e-6)


@pytest.mark.parametrize("fn", [g.quat_slerp, g.quat_lerp_sign_checked])
def test_interpolation_endpoints_and_sign(fn):
    q0 = g.matrix_to_quat(rand_rot(8, 1))
    q1 = g.matrix_to_quat(rand_rot(8, 2))
    assert torch.allclose(fn(q0, q1, torch.zeros(8)), q0, atol=1e-6)
    # -q1 is the same rotation: the blend must not take the long way round.
    end = fn(q0, -q1, torch.ones(8))
    assert torch.allclose(g.quat_to_matrix(end), g.quat_to_matrix(q1), atol=1e-5)


def test_slerp_halfway_angle():
    R0 = torch.eye(3)
    R1 = g.axis_angle_to_matrix(torch.tensor([0.0, 1.2, 0.0]))
    mid = g.matrix_slerp(R0, R1, torch.tensor(0.5))
    assert torch.allclose(g.matrix_to_axis_angle(mid), torch.tensor([0.0, 0.6, 0.0]), atol=1e-5)


def test_rotation_between_and_antiparallel():
    a, b = torch.randn(16, 3), torch.randn(16, 3)
    R = g.rotation_between(a, b)
    out = (R @ a[..., None])[..., 0]
    assert torch.allclose(torch.nn.functional.normalize(out, dim=-1),
                          torch.nn.functional.normalize(b, dim=-1), atol=1e-5)
    R = g.rotation_between(torch.tensor([1.0, 0, 0]), torch.tensor([-1.0, 0, 0]))
    assert torch.allclose(R @ torch.tensor([1.0, 0, 0]), torch.tensor([-1.0, 0, 0]), atol=1e-5)


def test_procrustes_recovers_similarity():
    x = torch.randn(22, 3)
    R = rand_rot(1, 3)[0]
    y = 1.7 * x @ R.T + torch.tensor([0.3, -1.0, 2.0])
    assert torch.allclose(g.procrustes_align(x, y), y, atol=1e-4)
