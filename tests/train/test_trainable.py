"""``diffcap train --trainable REGEX``: a fine-tune that trains only the weights it names."""

from __future__ import annotations

import pytest
import torch
from test_train import write_walk_shards

from diffcap.errors import InputError
from diffcap.train.loop import TrainConfig, Trainer


def _run(tmp_path, name: str, **over) -> tuple[dict, dict, Trainer]:
    torch.set_num_threads(1)
    base = dict(shards=str(tmp_path / "s"), preset="tiny", batch=8, lr=1e-2, log_every=5,
                save_every=1000, device="cpu", threads=1, seed=0)
    start = Trainer(TrainConfig(out=str(tmp_path / f"{name}0"), jdm_steps=0, pdm_steps=0, **base))
    start.run()
    before = {k: v.clone() for k, v in start.model.state_dict().items()}
    trainer = Trainer(TrainConfig(out=str(tmp_path / name), init=str(tmp_path / f"{name}0" / "checkpoint"),
                                  **base, **over))
    trainer.run()
    return before, trainer.model.state_dict(), trainer


def test_only_the_keypoint_projection_moves_and_the_camera_free_path_is_unchanged(tmp_path):
    write_walk_shards(tmp_path / "s", range(2), seconds=2.0)
    before, after, trainer = _run(tmp_path, "kp", jdm_steps=6, pdm_steps=0, trainable=r"^jdm\.kp_proj\.",
                                  ema=0.9)
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved == {"jdm.kp_proj.weight", "jdm.kp_proj.bias"}
    # the condition dropped is a zero token whatever kp_proj holds: the JDM without the camera
    # predicts exactly what it predicted before the fine-tune
    jdm = trainer.model.jdm.eval()
    old = type(jdm)(jdm.config)
    old.load_state_dict({k[4:]: v for k, v in before.items() if k.startswith("jdm.")})
    old.eval()
    g = torch.Generator().manual_seed(3)
    win = jdm.config.window
    x_t, imu = torch.randn(2, win, 69, generator=g), torch.randn(2, win, 72, generator=g)
    kp, t = torch.randn(2, win, 33, 3, generator=g), torch.tensor([500, 10])
    off = torch.zeros(2, dtype=torch.bool)
    with torch.no_grad():
        assert torch.equal(jdm(x_t, t, imu, kp, off), old(x_t, t, imu, kp, off))
        assert not torch.allclose(jdm(x_t, t, imu, kp), old(x_t, t, imu, kp))


def test_a_stage_left_with_nothing_to_train_is_refused(tmp_path):
    write_walk_shards(tmp_path / "s", range(1), seconds=1.5)
    with pytest.raises(InputError, match="PDM nothing to train"):
        _run(tmp_path, "bad", jdm_steps=2, pdm_steps=2, trainable=r"^jdm\.kp_proj\.")
    with pytest.raises(ValueError, match="not a regular expression"):
        TrainConfig(shards="s", out="o", trainable="(")
