"""A procedural walking-like motion and a fixed camera that sees all of it."""

from __future__ import annotations

import math

import pytest
import torch

from diffcap.body.motion import MotionSequence
from diffcap.body.skeleton import Skeleton
from diffcap.geometry import axis_rotation
from diffcap.sensors.camera import Camera, intrinsics, look_at_rotation

FPS = 60.0


def walking_motion(seconds: float = 20.0, radius: float = 2.0, speed: float = 1.0) -> MotionSequence:
    """Arms-down gait on a circle of ``radius`` metres at ``speed`` m/s, facing along the path."""
    n = int(seconds * FPS)
    t = torch.arange(n, dtype=torch.float32) / FPS
    phase = 2 * math.pi * 0.9 * t  # 0.9 strides per second
    theta = speed / radius * t
    rot = torch.eye(3).repeat(n, 24, 1, 1)
    rot[:, 0] = axis_rotation("Y", -theta)  # forward (+Z of the body) follows the circle's tangent
    swing = 0.4 * torch.sin(phase)
    rot[:, 1] = axis_rotation("X", -swing)  # hips: negative X rotation moves the leg forward
    rot[:, 2] = axis_rotation("X", swing)
    rot[:, 4] = axis_rotation("X", 0.5 * torch.relu(torch.sin(phase + 1.0)))  # knees bend back
    rot[:, 5] = axis_rotation("X", 0.5 * torch.relu(torch.sin(phase + 1.0 + math.pi)))
    down = torch.tensor(math.radians(75.0))
    for shoulder, side, sign in ((16, -1.0, 1.0), (17, 1.0, -1.0)):
        lower = axis_rotation("Z", side * down)  # T-pose arm (along +-X) down to the side
        rot[:, shoulder] = axis_rotation("X", sign * 0.5 * swing) @ lower  # opposite to the leg
        bend = axis_rotation("X", -0.4 - 0.2 * torch.sin(phase))  # forearm forward about body X
        rot[:, shoulder + 2] = rot[:, shoulder].transpose(-1, -2) @ bend @ rot[:, shoulder]
    trans = torch.stack(
        [radius * torch.cos(theta), 0.93 + 0.02 * torch.cos(2 * phase), radius * torch.sin(theta)], -1
    )
    return MotionSequence(rot, trans, Skeleton.smpl_neutral(), FPS, name="walk")


def side_camera(distance: float = 8.0, height: float = 1.5) -> Camera:
    """A 1920x1080 camera ``distance`` m from the circle's centre, looking at it from above."""
    eye = torch.tensor([0.0, height, distance])
    R = look_at_rotation(eye, torch.tensor([0.0, 0.9, 0.0]))
    return Camera(intrinsics(1200.0, 1920, 1080), R, -(R @ eye), 1920, 1080)


@pytest.fixture(scope="session")
def walk() -> MotionSequence:
    return walking_motion()


@pytest.fixture(scope="session")
def camera() -> Camera:
    return side_camera()
