import torch

from diffcap import geometry as g
from diffcap.body import Skeleton, forward_kinematics, global_to_local, local_to_global
from diffcap.indices import JOINT_INDEX, PARENTS


def random_pose(n: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return g.axis_angle_to_matrix(0.6 * torch.randn(n, 24, 3, generator=gen))


def test_fk_ik_round_trip():
    local = random_pose(10)
    glob = local_to_global(local)
    assert torch.allclose(global_to_local(glob), local, atol=1e-5)


def test_fk_matches_parent_chain():
    sk = Skeleton.smpl_neutral()
    local = random_pose(4, 1)
    root = torch.randn(4, 3)
    glob, joints = forward_kinematics(local, sk.offsets, root)
    assert torch.allclose(joints[:, 0], root)
    for j in range(1, 24):
        p = PARENTS[j]
        expect = joints[:, p] + (glob[:, p] @ sk.offsets[j, :, None])[..., 0]
        assert torch.allclose(joints[:, j], expect, atol=1e-5)
    assert torch.allclose(glob, local_to_global(local), atol=1e-6)


def test_rest_pose_is_t_pose_in_world_convention():
    joints = Skeleton.smpl_neutral().rest_joints()
    assert joints[JOINT_INDEX["head"], 1] > 0.5  # head up (+Y)
    assert joints[JOINT_INDEX["left_wrist"], 0] > 0.6  # left arm along +X
    assert joints[JOINT_INDEX["right_wrist"], 0] < -0.6
    assert joints[JOINT_INDEX["left_ankle"], 1] < -0.8
    assert joints[JOINT_INDEX["left_foot"], 2] > joints[JOINT_INDEX["left_ankle"], 2]  # toes +Z


def test_root_rotation_turns_whole_body():
    sk = Skeleton.smpl_neutral()
    local = torch.eye(3).repeat(1, 24, 1, 1)
    local[0, 0] = g.axis_rotation("Y", torch.tensor(torch.pi / 2))
    _, joints = forward_kinematics(local, sk.offsets)
    # Turning 90 deg about +Y takes the left arm (+X) to -Z.
    assert joints[0, JOINT_INDEX["left_wrist"], 2] < -0.6


def test_fk_is_differentiable_for_any_batch_shape():
    """FK's gradients are right (float64 gradcheck) with no batch, a batch of 1 and a batch of
    2, for the offsets as well as the rotations (a tensor that wants a gradient never takes the
    numpy path)."""
    sk = Skeleton.smpl_neutral()
    for batch in ((), (1,), (2,)):
        local = random_pose(max(1, int(torch.tensor(batch).prod())), 3).double().reshape(*batch, 24, 3, 3)
        local.requires_grad_(True)
        off = (sk.offsets.double() + 0.01 * torch.randn(24, 3, dtype=torch.float64)).requires_grad_(True)
        assert torch.autograd.gradcheck(lambda r, o: forward_kinematics(r, o), (local, off))
        assert torch.autograd.gradcheck(lambda r: local_to_global(r), (local,))



def test_numpy_forward_kinematics_matches_the_torch_chain():
    """Small batches (a streaming window) run the chain in NumPy; it must be torch's chain."""
    import diffcap.body.skeleton as sk

    gen = torch.Generator().manual_seed(3)
    q = torch.linalg.qr(torch.randn(2, 60, 24, 3, 3, generator=gen))[0]
    local = q * torch.linalg.det(q)[..., None, None]
    offsets = Skeleton.smpl_neutral().offsets
    root = torch.randn(2, 60, 3, generator=gen)
    assert sk._numpy_path(local, offsets.expand(2, 60, 24, 3))
    fast = sk.forward_kinematics(local, offsets, root)
    limit = sk._NUMPY_FK_MAX_POSES
    try:
        sk._NUMPY_FK_MAX_POSES = 0
        assert not sk._numpy_path(local, offsets.expand(2, 60, 24, 3))
        slow = sk.forward_kinematics(local, offsets, root)
    finally:
        sk._NUMPY_FK_MAX_POSES = limit
    for a, b in zip(fast, slow, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    # a tensor that needs gradients keeps torch's chain
    assert not sk._numpy_path(local.clone().requires_grad_(), offsets)
