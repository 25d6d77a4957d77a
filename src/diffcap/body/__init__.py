"""The SMPL-24 body: kinematic tree, subject skeleton, FK/IK, motion sequences, SMPL model,
retargeting.

Joint names, order and parents live in :mod:`diffcap.indices`.
"""

from diffcap.body.skeleton import (
    EVAL_JOINTS,
    Skeleton,
    forward_kinematics,
    global_to_local,
    local_to_global,
)

__all__ = [
    "EVAL_JOINTS",
    "Skeleton",
    "forward_kinematics",
    "global_to_local",
    "local_to_global",
]
