"""MediaPipe-33 landmarks on the SMPL-24 body."""

from __future__ import annotations

import torch

from diffcap.body.skeleton import Skeleton, forward_kinematics
from diffcap.indices import LANDMARK_JOINTS, MEDIAPIPE_INDEX, MEDIAPIPE_NAMES
from diffcap.sensors.keypoints import landmarks_from_body


def _rest():
    sk = Skeleton.smpl_neutral()
    return forward_kinematics(torch.eye(3).expand(1, 24, 3, 3), sk.offsets)


def test_names_in_mediapipe_order():
    assert len(MEDIAPIPE_NAMES) == 33
    assert MEDIAPIPE_NAMES[0] == "nose" and MEDIAPIPE_NAMES[23] == "left_hip"
    assert MEDIAPIPE_NAMES[7:9] == ("left_ear", "right_ear")
    assert MEDIAPIPE_NAMES[31:] == ("left_foot_index", "right_foot_index")


def test_limb_landmarks_are_smpl_joints(walk):
    g, j = walk.fk()
    lm = landmarks_from_body(g, j)
    for m, s in LANDMARK_JOINTS.items():
        assert torch.equal(lm[:, m], j[:, s])
    assert MEDIAPIPE_NAMES[11] == "left_shoulder" and LANDMARK_JOINTS[11] == 16


def test_face_hand_foot_geometry_in_rest_pose():
    g, j = _rest()
    lm = landmarks_from_body(g, j)[0]
    head = j[0, 15]
    i = MEDIAPIPE_INDEX
    for eye in ("left_eye", "right_eye"):
        assert 0.08 <= float(lm[i[eye], 1] - head[1]) <= 0.10
        assert lm[i[eye], 2] > head[2] + 0.05  # the face looks along +Z
    assert lm[i["left_eye"], 0] > lm[i["right_eye"], 0]  # the subject's left is +X
    assert lm[i["left_ear"], 0] > lm[i["left_eye_outer"], 0] > lm[i["left_eye"], 0]
    assert lm[i["nose"], 2] > lm[i["left_eye"], 2]
    for side, wrist in (("left", 20), ("right", 21)):
        for part in ("pinky", "index", "thumb"):
            assert (lm[i[f"{side}_{part}"]] - j[0, wrist]).norm() < 0.12
            assert abs(float(lm[i[f"{side}_{part}"], 0])) > abs(float(j[0, wrist, 0]))
        assert lm[i[f"{side}_thumb"], 2] > lm[i[f"{side}_pinky"], 2]  # thumb forward, palm down
    for side, ankle in (("left", 7), ("right", 8)):
        heel, toe = lm[i[f"{side}_heel"]], lm[i[f"{side}_foot_index"]]
        assert heel[2] < j[0, ankle, 2] and heel[1] < j[0, ankle, 1]
        assert toe[2] > j[0, ankle + 3, 2]


def test_face_points_move_rigidly_with_the_head(walk):
    g, j = walk.fk()
    lm = landmarks_from_body(g, j)
    local = (g[:, 15:16].transpose(-1, -2) @ (lm[:, :11] - j[:, 15:16]).unsqueeze(-1))[..., 0]
    assert (local - local[:1]).abs().max() < 1e-5


def test_landmarks_scale_with_the_subject():
    sk = Skeleton(Skeleton.smpl_neutral().offsets * 1.2)
    g, j = forward_kinematics(torch.eye(3).expand(1, 24, 3, 3), sk.offsets)
    big = landmarks_from_body(g, j)
    g0, j0 = _rest()
    assert torch.allclose(big, landmarks_from_body(g0, j0) * 1.2, atol=1e-5)


def test_vertex_positions_pass_through(walk):
    g, j = walk.fk()
    verts = torch.randn(len(walk), 33, 3)
    assert torch.equal(landmarks_from_body(g, j, verts, replace_joints=False), verts)
    mixed = landmarks_from_body(g, j, verts)
    assert torch.equal(mixed[:, 0], verts[:, 0]) and torch.equal(mixed[:, 25], j[:, 4])
