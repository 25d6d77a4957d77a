"""The SMPL-24 body: kinematic tree, subject skeleton, FK/IK, SMPL model, retargeting."""

from diffcap.body.skeleton import (
    EVAL_JOINTS,
    JOINT_INDEX,
    JOINT_NAMES,
    NUM_JOINTS,
    PARENTS,
    Skeleton,
    forward_kinematics,
    global_to_local,
    local_to_global,
)

__all__ = [
    "EVAL_JOINTS",
    "JOINT_INDEX",
    "JOINT_NAMES",
    "NUM_JOINTS",
    "PARENTS",
    "Skeleton",
    "forward_kinematics",
    "global_to_local",
    "local_to_global",
]
