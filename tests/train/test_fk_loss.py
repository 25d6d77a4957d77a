"""The PDM's joint-position term (``--pdm-fk-weight``): what it measures, and that training adds
it to the paper's rotation MSE."""

from __future__ import annotations

import math

import pytest
import torch
from tests.train.test_train import write_walk_shards

from diffcap.body.skeleton import Skeleton
from diffcap.geometry import axis_angle_to_matrix, matrix_to_6d
from diffcap.indices import JOINT_INDEX as J
from diffcap.train.loop import TrainConfig, Trainer
from diffcap.train.losses import FK_LOSS_UNIT_M, fk_loss

OFFSETS = Skeleton.smpl_neutral().offsets.float()


def turned(joint: int, axis, deg: float) -> torch.Tensor:
    """6D pelvis-frame global rotations (1, 24, 6): the T-pose with one joint's rotation turned."""
    R = torch.eye(3).repeat(1, 24, 1, 1)
    a = torch.tensor(axis, dtype=torch.float32)
    R[0, joint] = axis_angle_to_matrix(a / a.norm() * math.radians(deg))
    return matrix_to_6d(R)


def test_joints_not_rotations_are_measured():
    rest = turned(0, (0, 1, 0), 0)
    assert fk_loss(rest, rest, OFFSETS) == 0
    # The left forearm turned about its own length (elbow -> wrist): no joint moves.
    along = OFFSETS[J["left_wrist"]].tolist()
    assert fk_loss(turned(J["left_elbow"], along, 70), rest, OFFSETS) < 1e-10
    # Turned 90 degrees about the vertical: the wrist moves sqrt(2) times the forearm's horizontal
    # length and the hand, whose rotation is its own, moves with it; the mean over 24 joints in
    # decimetres squared.
    forearm = float(OFFSETS[J["left_wrist"]][[0, 2]].norm())
    moved = 2 * (math.sqrt(2) * forearm / FK_LOSS_UNIT_M) ** 2 / 24
    assert fk_loss(turned(J["left_elbow"], (0, 1, 0), 90), rest, OFFSETS) == pytest.approx(moved, rel=1e-5)
    # Symmetric, and batched over any leading shape.
    a = turned(J["right_knee"], (1, 0, 0), 40).expand(3, 5, 24, 6)
    b = rest.expand(3, 5, 24, 6)
    assert fk_loss(a, b, OFFSETS) == pytest.approx(float(fk_loss(b, a, OFFSETS)))
    assert fk_loss(a, b, OFFSETS) == pytest.approx(float(fk_loss(a[:1, :1], b[:1, :1], OFFSETS)))


def test_training_adds_the_term_to_the_pdm_loss_only(tmp_path):
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    base = dict(shards=str(tmp_path / "shards"), preset="tiny", jdm_steps=1, pdm_steps=1, batch=8,
                save_every=1000, device="cpu", threads=1)
    losses = {}
    for w in (0.0, 2.0):
        trainer = Trainer(TrainConfig(out=str(tmp_path / f"w{w}"), **base, pdm_fk_weight=w))
        method, batch = trainer.method, trainer.data.sample(8, torch.Generator().manual_seed(3))
        m = method.model.eval()  # no dropout: the same pass twice
        for stage, net in (("jdm", m.jdm), ("pdm", m.pdm)):
            with torch.no_grad():
                losses[w, stage] = float(method.loss(stage, net, batch, torch.Generator().manual_seed(4)))
        if w:
            # The term itself: the same draws, the prediction's joints against the truth's.
            seen: dict[str, torch.Tensor] = {}

            def kept(*a, _seen=seen, _real=m.pdm.forward):
                return _seen.setdefault("x0", _real(*a))

            m.pdm.forward = kept
            with torch.no_grad():
                total = method.loss("pdm", m.pdm, batch, torch.Generator().manual_seed(4))
            pred = m.denorm_rot6d(seen["x0"])
            term = fk_loss(pred, batch.rot6d_root, OFFSETS)
            assert float(total) == pytest.approx(losses[0.0, "pdm"] + w * float(term), rel=1e-5)
            assert term > 0
    assert losses[0.0, "jdm"] == losses[2.0, "jdm"]
    assert losses[2.0, "pdm"] > losses[0.0, "pdm"]
    for bad in (-1.0, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="pdm_fk_weight must be a finite number >= 0"):
            TrainConfig(out="x", **base, pdm_fk_weight=bad)


def test_the_term_is_float32_under_bf16_autocast(tmp_path):
    """Nearly right poses differ by millimetres: in bfloat16 the term would be mostly rounding."""
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    cfg = TrainConfig(shards=str(tmp_path / "shards"), out=str(tmp_path / "o"), preset="tiny", jdm_steps=1,
                      pdm_steps=1, batch=8, device="cpu", threads=1, pdm_fk_weight=1.0)
    trainer = Trainer(cfg)
    method, batch = trainer.method, trainer.data.sample(8, torch.Generator().manual_seed(3))
    target_n = method.model.norm_rot6d(batch.rot6d_root)
    near = target_n + 0.01 * torch.randn(target_n.shape, generator=torch.Generator().manual_seed(5))
    plain = method._pdm_loss(near, target_n, batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under = method._pdm_loss(near, target_n, batch)
    assert float(under) == pytest.approx(float(plain), rel=1e-5)


def test_canonical_joints_are_the_same_from_every_rig():
    """The same rotations on two rigs of other joint geometry (hips 3 cm wider and lower, a
    longer spine) and other size give the same canonical joints up to the size; identity
    rotations give the canonical rest pose at the rig's size."""
    from diffcap.body.skeleton import Skeleton, forward_kinematics
    from diffcap.data.procedural import procedural_walk
    from diffcap.geometry import matrix_to_6d
    from diffcap.train.losses import canonical_joints

    neutral = Skeleton.smpl_neutral().offsets.double()
    walk = procedural_walk(seconds=1.0, seed=3)
    local = torch.as_tensor(walk.local_rot).double()
    local[:, 0] = torch.eye(3, dtype=local.dtype)  # the pelvis frame: root orientation identity
    other = neutral.clone() * 1.2
    other[1] += torch.tensor([0.03, -0.03, 0.0])
    other[2] += torch.tensor([-0.03, -0.03, 0.0])
    other[3] *= 1.3
    glob, joints = {}, {}
    for name, off in (("neutral", neutral), ("other", other)):
        g, p = forward_kinematics(local, off)
        glob[name], joints[name] = matrix_to_6d(g), p[:, 1:]
    a = canonical_joints(glob["neutral"][None], joints["neutral"][None], neutral)[0]
    b = canonical_joints(glob["other"][None], joints["other"][None], neutral)[0]
    assert torch.allclose(a, joints["neutral"], atol=1e-6)  # the neutral rig is its own canonical
    total = lambda off: off[1:].norm(dim=-1).sum()  # noqa: E731
    scale = float(total(other) / total(neutral))
    assert torch.allclose(b / scale, a, atol=1e-5)  # the same pose, only the size differs
    assert (joints["other"] / scale - joints["neutral"]).norm(dim=-1).max() > 0.02  # the rigs do differ
    still = matrix_to_6d(torch.eye(3, dtype=torch.float64).expand(1, 4, 24, 3, 3))
    rest = canonical_joints(still, joints["other"][None, :4], neutral)
    want = forward_kinematics(torch.eye(3, dtype=torch.float64).expand(4, 24, 3, 3), neutral)[1][:, 1:]
    assert torch.allclose(rest[0], want * scale, atol=1e-6)
