"""Generated bodies: a rig's skeleton with its limbs and torso re-proportioned by seeded draws.

Motion capture comes from few people (ACCAD: three performers, two of them trained on), and a
JDM trained on them learns them: fine-tuned at a faster rate it fits its two ACCAD performers'
own windows better (55.0 -> 48.3 mm) while the third, held out, gets worse (109.8 -> 110.9 mm;
docs/data.md, "Anchored fine-tunes"). A motion written on another body is a new,
physically consistent training example for free: the same local rotations on other bone
lengths give other joint positions, other IMU accelerations and other keypoints. The same
draws make the generated skeletons ``tools/body_check.py --shapes`` scores the body estimate on.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from jaxtyping import Float

from diffcap.body.motion import MotionSequence

#: The bone groups :func:`generated_offsets` re-proportions, by name: each group's bones (named
#: by their child joints, both sides alike) and the log-normal sd of its factor: limb lengths
#: vary between adults by about 5-7 % at a given stature, the torso and the widths a little less.
SHAPE_GROUPS: dict[str, tuple[tuple[int, ...], float]] = {
    "thighs": ((4, 5), 0.06),  # hip -> knee
    "shins": ((7, 8), 0.06),  # knee -> ankle
    "upper arms": ((18, 19), 0.07),  # shoulder -> elbow
    "forearms": ((20, 21), 0.07),  # elbow -> wrist
    "spine, neck, head": ((3, 6, 9, 12, 15), 0.05),
    "hips' width": ((1, 2), 0.08),
    "collars, shoulders": ((13, 14, 16, 17), 0.06),
}
#: The most a group's factor may differ from 1 (the draw is clipped there).
SHAPE_LIMIT = 0.15
_LEGS = [4, 5, 7, 8]  # hip -> knee -> ankle, both sides


def _factor(g: torch.Generator, sd: float) -> float:
    """One seeded size factor ``exp(N(0, sd))``, clipped to 1 ± :data:`SHAPE_LIMIT`."""
    return float((torch.randn((), generator=g) * sd).exp().clamp(1 - SHAPE_LIMIT, 1 + SHAPE_LIMIT))


def generated_offsets(offsets: Float[torch.Tensor, "24 3"], seed: int) -> tuple[torch.Tensor, float]:
    """A generated skeleton: ``offsets`` (24, 3) metres, parent frames, each :data:`SHAPE_GROUPS`
    group's bones times its own factor ``exp(N(0, sd))`` clipped to 1 ± :data:`SHAPE_LIMIT`
    (seeded; feet and hands keep theirs), and the ratio of its legs' length (hip -> knee ->
    ankle, both sides) to the rig's, which the root path takes on."""
    g = torch.Generator().manual_seed(seed)
    out = offsets.clone()
    for joints, sd in SHAPE_GROUPS.values():
        out[list(joints)] *= _factor(g, sd)
    ratio = float(out[_LEGS].norm(dim=-1).sum() / offsets[_LEGS].norm(dim=-1).sum().clamp(min=1e-9))
    return out, ratio


def reshaped(seq: MotionSequence, seed: int, stature_sd: float = 0.0) -> MotionSequence:
    """``seq`` on a generated body: :func:`generated_offsets` of its skeleton (seeded), times a
    stature factor ``exp(N(0, stature_sd))`` clipped to 1 ± :data:`SHAPE_LIMIT` (0: the rig's
    size), the root path (world, metres) times the legs' length ratio so that strides and the
    pelvis height follow the legs. The local rotations are the motion's own. SMPL shape
    coefficients no longer describe the body and are dropped; named ``<name>_shape``."""
    if seq.meta.get("real_imu") is not None:
        raise ValueError(f"{seq.name}: a real IMU recording cannot be put on another body")
    offsets, legs = generated_offsets(seq.skeleton.offsets, seed)
    scale = _factor(torch.Generator().manual_seed(seed + 7919), stature_sd) if stature_sd > 0.0 else 1.0
    return replace(seq, skeleton=replace(seq.skeleton, offsets=offsets * scale),
                   trans=seq.trans * (legs * scale), betas=None, name=f"{seq.name}_shape",
                   meta={**seq.meta, "reshaped": seed})
