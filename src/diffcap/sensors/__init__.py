"""Virtual sensors: IMUs, the camera, MediaPipe-33 landmarks, capture conditions, normalisation.

Sensor and landmark orders live in :mod:`diffcap.indices`.
"""

from diffcap.sensors.camera import Camera, intrinsics, look_at_rotation, place_camera_looking_at
from diffcap.sensors.conditions import (
    CONDITION_NAMES,
    CONDITIONS,
    KeypointCondition,
    OcclusionConfig,
    OutOfViewConfig,
    condition_stats,
    get_condition,
    synthesize_keypoints,
)
from diffcap.sensors.imu import (
    ImuNoiseModel,
    ImuSites,
    finite_difference_acceleration,
    synthesize_imu,
)
from diffcap.sensors.keypoints import (
    LEFT_HIP,
    LIMB_LANDMARKS,
    LIMBS,
    landmarks_from_body,
)
from diffcap.sensors.normalize import ACC_SCALE, normalize_imu, normalize_keypoints

__all__ = [
    "ACC_SCALE",
    "CONDITIONS",
    "CONDITION_NAMES",
    "LEFT_HIP",
    "LIMBS",
    "LIMB_LANDMARKS",
    "Camera",
    "ImuNoiseModel",
    "ImuSites",
    "KeypointCondition",
    "OcclusionConfig",
    "OutOfViewConfig",
    "condition_stats",
    "finite_difference_acceleration",
    "get_condition",
    "intrinsics",
    "landmarks_from_body",
    "look_at_rotation",
    "normalize_imu",
    "normalize_keypoints",
    "place_camera_looking_at",
    "synthesize_imu",
    "synthesize_keypoints",
]
