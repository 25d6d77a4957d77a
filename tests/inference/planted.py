"""A generated walk whose root keeps the standing foot planted (shared by the translation tests)."""

from __future__ import annotations

import torch

from diffcap.data.procedural import procedural_walk


def planted_walk(seconds: float = 6.0):
    """The procedural walk's pose with a root path that keeps the lower foot planted (hard
    contact): the generator itself slides its feet, so its own root path cannot be followed
    by foot contact. Returns (sequence, world joints on that path, joints relative to the root)."""
    seq = procedural_walk(seconds=seconds, seed=4)
    _, joints = seq.fk()
    rel = joints - joints[:, :1]  # world orientation, pelvis at the origin
    low = rel[:, [7, 10], 1].min(-1).values < rel[:, [8, 11], 1].min(-1).values
    foot = torch.where(low[:, None], rel[:, [7, 10]].mean(1), rel[:, [8, 11]].mean(1))
    prev = torch.where(low[1:, None], rel[:-1, [7, 10]].mean(1), rel[:-1, [8, 11]].mean(1))
    step = torch.cat([torch.zeros(1, 3), prev - foot[1:]])
    step[:, 1] = 0
    root = step.cumsum(0)
    return seq, rel + root[:, None], rel
