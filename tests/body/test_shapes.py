"""Generated bodies (``diffcap.body.shapes``): a motion re-proportioned, rotations kept; the
draws ``tools/body_check.py --shapes`` and ``diffcap preprocess --shapes`` both use."""

from __future__ import annotations

import pytest
import torch

from diffcap.body.shapes import SHAPE_GROUPS, SHAPE_LIMIT, generated_offsets, reshaped
from diffcap.body.skeleton import Skeleton
from diffcap.data.procedural import procedural_walk


def test_generated_skeletons_reproportion_whole_groups_alike_on_both_sides():
    """Each group's bones (both sides) take one factor within the limit, the feet and hands keep
    theirs, the draw repeats with its seed and differs with another, and the legs' ratio is what
    the root path is scaled by."""
    rig = Skeleton.smpl_neutral().offsets * 1.07
    out, legs = generated_offsets(rig, 5)
    again, _ = generated_offsets(rig, 5)
    other, _ = generated_offsets(rig, 6)
    assert torch.equal(out, again) and not torch.equal(out, other)
    ratio = out.norm(dim=-1)[1:] / rig.norm(dim=-1)[1:]  # per bone, joint 1..23
    for joints, _ in SHAPE_GROUPS.values():
        f = ratio[[j - 1 for j in joints]]
        assert torch.allclose(f, f[0].expand_as(f), atol=1e-6)
        assert abs(float(f[0]) - 1) <= SHAPE_LIMIT + 1e-6
    for j in (10, 11, 22, 23):  # feet, hands
        assert float(ratio[j - 1]) == pytest.approx(1.0, abs=1e-6)
    assert not torch.allclose(ratio, torch.ones(23))  # some group did move
    lengths = out.norm(dim=-1)
    assert legs == pytest.approx(float(lengths[[4, 5, 7, 8]].sum() / rig.norm(dim=-1)[[4, 5, 7, 8]].sum()))
    # directions are kept: only lengths change
    cos = (out * rig).sum(-1)[1:] / (lengths[1:] * rig.norm(dim=-1)[1:])
    assert torch.allclose(cos, torch.ones(23), atol=1e-6)


def test_a_reshaped_motion_keeps_its_rotations_and_scales_its_root_with_its_legs():
    seq = procedural_walk(1.0, seed=2)
    new = reshaped(seq, seed=11)
    assert new.name == f"{seq.name}_shape" and new.betas is None and new.meta["reshaped"] == 11
    torch.testing.assert_close(new.local_rot, seq.local_rot)
    offsets, legs = generated_offsets(seq.skeleton.offsets, 11)
    torch.testing.assert_close(new.skeleton.offsets, offsets)  # the groups' draws (test above)
    torch.testing.assert_close(new.trans, seq.trans * legs)  # world metres: strides and pelvis height
    # the same seed the same body, another seed another; a stature draw scales everything more
    torch.testing.assert_close(reshaped(seq, seed=11).skeleton.offsets, new.skeleton.offsets)
    assert not torch.allclose(reshaped(seq, seed=12).skeleton.offsets, new.skeleton.offsets)
    tall = reshaped(seq, seed=11, stature_sd=0.1)
    s = tall.skeleton.offsets.norm(dim=-1)[1:] / new.skeleton.offsets.norm(dim=-1)[1:]
    assert torch.allclose(s, s[0].expand_as(s), atol=1e-6) and abs(float(s[0]) - 1) > 1e-4
    torch.testing.assert_close(tall.trans, seq.trans * legs * float(s[0]))


def test_a_real_imu_recording_is_not_put_on_another_body():
    seq = procedural_walk(0.5, seed=0)
    seq.meta["real_imu"] = {"ori": None}
    with pytest.raises(ValueError, match="another body"):
        reshaped(seq, seed=1)
