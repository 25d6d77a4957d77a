"""Procedural motions the project generates itself (no dataset needed): the demo and the tests.

A gait model in the manner of classic procedural animation: hips flex and extend sinusoidally
in antiphase, knees bend in the swing phase, arms swing against the legs, the pelvis bobs twice
per stride, and the walker follows a path with gentle turns. Between walking stretches the
body may stand and wave or raise an arm, so that arms leave the torso (as in Bandai-Namco's
"wave" and "raise-up" contents).
"""

from __future__ import annotations

import math

import torch

from diffcap.body.motion import MotionSequence
from diffcap.body.skeleton import Skeleton
from diffcap.geometry import axis_angle_to_matrix, axis_rotation
from diffcap.indices import JOINT_INDEX, NUM_JOINTS

J = JOINT_INDEX


def _aa(axis: str, angle: torch.Tensor) -> torch.Tensor:
    v = torch.zeros(*angle.shape, 3)
    v[..., "XYZ".index(axis)] = angle
    return v


def procedural_walk(
    seconds: float = 12.0,
    fps: float = 60.0,
    seed: int = 0,
    skeleton: Skeleton | None = None,
    gestures: bool = True,
) -> MotionSequence:
    """A walk along a winding path with optional arm gestures; world Y up, metres, 60 fps."""
    gen = torch.Generator().manual_seed(seed)

    def u(lo: float, hi: float) -> float:
        return lo + (hi - lo) * float(torch.rand((), generator=gen))

    sk = skeleton or Skeleton.smpl_neutral()
    n = int(round(seconds * fps))
    t = torch.arange(n) / fps
    cadence = u(0.85, 1.05)  # strides per second
    phase = 2 * math.pi * cadence * t
    stride_m = u(1.2, 1.5)
    # Walking/standing envelope: walk, pause to gesture, walk again.
    if gestures:
        s0, s1 = u(0.35, 0.45) * seconds, u(0.6, 0.7) * seconds
        walk = torch.sigmoid((t - s1) * 4) + torch.sigmoid((s0 - t) * 4)
    else:
        walk = torch.ones(n)
    aa = torch.zeros(n, NUM_JOINTS, 3)
    hip = 0.45 * walk * torch.sin(phase)
    aa[:, J["left_hip"]] += _aa("X", -hip)
    aa[:, J["right_hip"]] += _aa("X", hip)
    # Knees bend (positive X) mostly while the leg swings forward.
    knee_l = walk * (0.15 + 0.55 * torch.clamp(torch.sin(phase + 1.2), min=0))
    knee_r = walk * (0.15 + 0.55 * torch.clamp(torch.sin(phase + 1.2 + math.pi), min=0))
    aa[:, J["left_knee"]] += _aa("X", knee_l)
    aa[:, J["right_knee"]] += _aa("X", knee_r)
    aa[:, J["left_ankle"]] += _aa("X", -0.3 * knee_l + 0.1 * walk)
    aa[:, J["right_ankle"]] += _aa("X", -0.3 * knee_r + 0.1 * walk)
    # Arms hang (about -75 deg from the T-pose) and swing against the legs.
    arm_swing = 0.35 * walk * torch.sin(phase)
    aa[:, J["left_shoulder"]] += _aa("Z", torch.full((n,), -1.25)) + _aa("X", arm_swing)
    aa[:, J["right_shoulder"]] += _aa("Z", torch.full((n,), 1.25)) + _aa("X", -arm_swing)
    aa[:, J["left_elbow"]] += _aa("Y", 0.25 + 0.15 * walk * (1 + torch.sin(phase)))
    aa[:, J["right_elbow"]] += _aa("Y", -0.25 - 0.15 * walk * (1 - torch.sin(phase)))
    aa[:, J["spine1"]] += _aa("Y", 0.08 * walk * torch.sin(phase)) + _aa("X", 0.05 * walk)
    aa[:, J["neck"]] += _aa("X", -0.05 * walk * torch.ones(n))
    if gestures:
        stand = 1 - walk
        wave = torch.sin(2 * math.pi * u(1.2, 1.8) * t)
        side = "left" if u(0, 1) < 0.5 else "right"
        sgn = 1.0 if side == "left" else -1.0
        # Raise the arm to the side and up, bend the elbow and wave the forearm.
        aa[:, J[f"{side}_shoulder"]] += _aa("Z", stand * sgn * 1.25 + stand * sgn * 0.9)
        aa[:, J[f"{side}_elbow"]] += _aa("Y", stand * sgn * (0.9 + 0.4 * wave))
        other = "right" if side == "left" else "left"
        aa[:, J[f"{other}_shoulder"]] += _aa("X", -0.6 * stand * torch.clamp(wave, min=0))
        aa[:, J["spine2"]] += _aa("Z", 0.1 * sgn * stand)
    local = axis_angle_to_matrix(aa)
    # Heading follows a winding path; the pelvis turns with it and sways a little.
    turn_rate = u(-0.25, 0.25) + 0.3 * torch.sin(2 * math.pi * t / u(6, 10))
    speed = stride_m * cadence * walk
    heading = torch.cumsum(turn_rate * walk / fps, 0) + u(-math.pi, math.pi)
    vel = torch.stack([torch.sin(heading), torch.zeros(n), torch.cos(heading)], -1) * speed[:, None]
    pos = torch.cumsum(vel / fps, 0)
    rest = sk.rest_joints()
    leg = float(rest[J["pelvis"], 1] - rest[J["left_ankle"], 1]) + 0.08
    pos[:, 1] = leg * 0.98 + 0.02 * walk * torch.cos(2 * phase)
    root = axis_rotation("Y", heading) @ axis_angle_to_matrix(
        _aa("Y", 0.1 * walk * torch.sin(phase)) + _aa("Z", 0.04 * walk * torch.sin(phase))
    )
    local[:, 0] = root
    return MotionSequence(local, pos, sk, fps, name=f"procedural_walk_{seed}",
                          meta={"source": "procedural", "seed": seed, "seconds": seconds})
