"""``MotionSequence.mirrored``: the left/right mirror image of a motion (training augmentation).

World frame Y up, metres; the mirror is ``M = diag(-1, 1, 1)`` (x is the subject's left in the
SMPL rest frames). Known cases pin the joint permutation, the FK of the image, and what the six
sensors measure on it."""

from __future__ import annotations

import numpy as np
import torch

from diffcap.data.procedural import procedural_walk
from diffcap.indices import IMU_JOINTS, JOINT_NAMES, MIRROR_JOINTS
from diffcap.sensors.imu import synthesize_imu

M = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))


def test_mirror_joints_swap_left_and_right_names():
    for j, k in enumerate(MIRROR_JOINTS):
        a, b = JOINT_NAMES[j], JOINT_NAMES[k]
        assert MIRROR_JOINTS[k] == j
        if a.startswith("left_"):
            assert b == "right_" + a[5:]
        elif a.startswith("right_"):
            assert b == "left_" + a[6:]
        else:
            assert a == b


def test_image_is_the_reflected_motion_and_mirroring_twice_is_the_identity():
    seq = procedural_walk(seconds=2.0, seed=4)
    img = seq.mirrored()
    glob, joints = seq.fk()
    glob_m, joints_m = img.fk()
    perm = list(MIRROR_JOINTS)
    # world joint positions (m): the counterpart joint's, reflected in x
    torch.testing.assert_close(joints_m, joints[:, perm] @ M, atol=1e-5, rtol=0)
    # world orientations: M R M of the counterpart (still rotations, det +1)
    torch.testing.assert_close(glob_m, M @ glob[:, perm] @ M, atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(img.local_rot), torch.ones(()), atol=1e-5)
    # the image is still a body whose left is +x in its rest pose (left stays left)
    rest = img.skeleton.rest_joints()
    assert rest[JOINT_NAMES.index("left_hip"), 0] > 0 > rest[JOINT_NAMES.index("right_hip"), 0]
    twice = img.mirrored()
    torch.testing.assert_close(twice.local_rot, seq.local_rot)
    torch.testing.assert_close(twice.skeleton.offsets, seq.skeleton.offsets)
    assert img.name.endswith("_mirror") and img.meta["mirrored"] and img.betas is None


def test_sensors_on_the_image_measure_the_reflected_signals():
    seq = procedural_walk(seconds=2.0, seed=5)
    ori, acc = synthesize_imu(*seq.fk(), seq.fps)
    ori_m, acc_m = synthesize_imu(*seq.mirrored().fk(), seq.fps)
    # sensor i of the image sits on the counterpart bone of sensor i of the original
    sensor_of = {j: i for i, j in enumerate(IMU_JOINTS)}
    swap = [sensor_of[MIRROR_JOINTS[j]] for j in IMU_JOINTS]
    assert swap == [1, 0, 3, 2, 4, 5]
    np.testing.assert_allclose(acc_m.numpy(), (acc[:, swap] @ M).numpy(), atol=1e-3)
    np.testing.assert_allclose(ori_m.numpy(), (M @ ori[:, swap] @ M).numpy(), atol=1e-5)
