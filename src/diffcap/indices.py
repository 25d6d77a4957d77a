"""The indices every layer shares: SMPL-24 joints, the six IMUs, the 33 MediaPipe landmarks, the
frame rate. Their one home; this module imports nothing, so anything may import it.

Order conventions: SMPL-24 as in the SMPL model's kinematic tree; IMUs in the lab's order that
every DiffCap checkpoint keeps (TransPose / PIP / RobustCap); landmarks in MediaPipe Pose order
(``mp.solutions.pose.PoseLandmark``). "left" is always the subject's left.
"""

from __future__ import annotations

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)  # fmt: skip
#: Parent of each SMPL-24 joint (-1 for the pelvis, the root).
PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)  # fmt: skip
NUM_JOINTS = 24
#: Each SMPL-24 joint's left/right counterpart (itself on the spine): the mirror image of a body.
MIRROR_JOINTS: tuple[int, ...] = (
    0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20, 23, 22,
)  # fmt: skip
JOINT_INDEX: dict[str, int] = {n: i for i, n in enumerate(JOINT_NAMES)}

IMU_NAMES: tuple[str, ...] = (
    "left_forearm", "right_forearm", "left_lower_leg", "right_lower_leg", "head", "pelvis",
)  # fmt: skip
#: SMPL-24 joint whose frame each sensor is fixed to (elbows, knees, head, pelvis).
IMU_JOINTS: tuple[int, ...] = (18, 19, 4, 5, 15, 0)
NUM_IMUS = 6
#: The pelvis sensor, last: it gives the root orientation, the other five are read relative to it.
PELVIS_IMU = 5
#: The joints of the five sensors before the pelvis one (forearms, lower legs, head).
NON_PELVIS_IMU_JOINTS: tuple[int, ...] = IMU_JOINTS[:PELVIS_IMU]

MEDIAPIPE_NAMES: tuple[str, ...] = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel",
    "right_heel", "left_foot_index", "right_foot_index",
)  # fmt: skip
NUM_KPTS = 33
MEDIAPIPE_INDEX: dict[str, int] = {n: i for i, n in enumerate(MEDIAPIPE_NAMES)}
#: MediaPipe landmark -> the SMPL-24 joint that stands for it (shoulders, elbows, wrists, hips,
#: knees, ankles: the detector's are trained to sit on the joints).
LANDMARK_JOINTS: dict[int, int] = {
    11: 16, 12: 17, 13: 18, 14: 19, 15: 20, 16: 21, 23: 1, 24: 2, 25: 4, 26: 5, 27: 7, 28: 8,
}  # fmt: skip

FPS = 60.0
"""The frame rate of every recording, motion sequence and pose stream (the model's rate)."""
