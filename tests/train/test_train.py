"""Training the tiny model on shards of procedural walks: the JDM loss falls and the JDM gets better."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from diffcap.data.features import recording_features
from diffcap.data.procedural import procedural_walk
from diffcap.data.recording import Recording
from diffcap.data.synthesize import synthesize_recording
from diffcap.errors import InputError
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.models.checkpoint import load_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel
from diffcap.train.dataset import ShardDataset
from diffcap.train.loop import TrainConfig, Trainer


def capture(model, rec, method="diffcap", **settings):
    """Offline capture through the one pipeline (``settings``: :class:`CaptureConfig` fields)."""
    return Pipeline(model, CaptureConfig(method=method, **settings)).capture(rec)


def write_walk_shards(folder: Path, seeds: range, seconds: float = 4.0) -> None:
    """Shards with the keys :func:`diffcap.train.preprocess.process_file` writes, one variant each."""
    folder.mkdir(parents=True, exist_ok=True)
    for s in seeds:
        rec = synthesize_recording(procedural_walk(seconds, seed=s), "clean", seed=s)
        f = recording_features(rec)
        name = f"walk_{s:02d}"
        np.savez(folder / f"{name}.npz", imu_0=f.imu.numpy(), kp_0=f.kp.numpy(),
                 joints_root=f.joints_root.numpy(), rot6d_root=f.rot6d_root.numpy(),
                 gt_local_rot=rec.gt_local_rot, rest_offsets=rec.rest_offsets,
                 meta=np.array(json.dumps({"name": name, "conditions": ["clean"],
                                           "frames": rec.num_frames})))


def jdm_error_mm(model: TwoStageModel, rec: Recording) -> float:
    """Mean distance (mm) of the JDM's joints 1..23 to the truth, both pelvis-centred in world axes."""
    est = capture(model, rec, stride=30).jdm_joints.numpy()
    gt = rec.gt_joints - rec.gt_joints[:, :1]
    return float(np.linalg.norm(est[:, 1:] - gt[:, 1:], axis=-1).mean() * 1000)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("train")
    write_walk_shards(root / "shards", range(4))
    cfg = TrainConfig(shards=str(root / "shards"), out=str(root / "run"), preset="tiny", jdm_steps=40,
                      pdm_steps=20, batch=16, lr=1e-3, log_every=5, save_every=1000, device="cpu",
                      threads=1, seed=0)
    torch.manual_seed(0)
    trainer = Trainer(cfg)
    history = trainer.run()
    return cfg, trainer, history


def test_shards_load_as_windows(tmp_path):
    write_walk_shards(tmp_path, range(2), seconds=1.5)
    data = ShardDataset(tmp_path)
    assert data.names == ["walk_00", "walk_01"] and data.frames == 180
    assert len(data.starts) == 2 * (90 - 60 + 1)  # no window crosses from one walk into the next
    b = data.sample(3, torch.Generator().manual_seed(0))
    assert b.imu.shape == (3, 60, 72) and b.kp.shape == (3, 60, 33, 3)
    assert b.joints_root.shape == (3, 60, 23, 3) and b.rot6d_root.shape == (3, 60, 24, 6)
    assert ShardDataset(tmp_path, exclude="_01").names == ["walk_00"]


def test_oversample_draws_the_matching_shards_more_often(tmp_path):
    write_walk_shards(tmp_path, range(2), seconds=1.5)  # 31 window starts each
    data = ShardDataset(tmp_path, oversample="_01$", oversample_times=3)
    assert data.frames == 180 and len(data.starts) == 31 + 3 * 31
    # walk_01's frames are 90..179; sample() draws uniformly over the starts: 3 in 4 land there
    assert float((data.starts >= 90).float().mean()) == 0.75
    assert len(ShardDataset(tmp_path, oversample="nothing", oversample_times=3).starts) == 62
    with pytest.raises(ValueError, match="at least 1"):
        ShardDataset(tmp_path, oversample="_01$", oversample_times=0)


def test_conditions_keep_only_the_named_variants(tmp_path):
    write_walk_shards(tmp_path, range(1), seconds=1.5)  # walk_00: one variant, "clean"
    rec = synthesize_recording(procedural_walk(2.0, seed=5), "noisy", seed=5)
    f = recording_features(rec)
    noisy_kp = f.kp.numpy()
    np.savez(tmp_path / "walk_05.npz", imu_0=f.imu.numpy(), kp_0=noisy_kp,
             imu_1=f.imu.numpy(), kp_1=np.zeros_like(noisy_kp), joints_root=f.joints_root.numpy(),
             rot6d_root=f.rot6d_root.numpy(),
             meta=np.array(json.dumps({"name": "walk_05", "conditions": ["noisy", "occluded"]})))
    assert ShardDataset(tmp_path).frames == 90 + 2 * 120
    clean = ShardDataset(tmp_path, conditions=("clean",))
    assert clean.names == ["walk_00"] and clean.frames == 90
    occluded = ShardDataset(tmp_path, conditions=("occluded", "out-of-view"))
    assert occluded.names == ["walk_05"] and occluded.frames == 120
    assert torch.equal(occluded.kp, torch.zeros(120, 33, 3))  # variant 1, not the noisy variant 0
    with pytest.raises(InputError, match="no shard has a full window"):
        ShardDataset(tmp_path, conditions=("out-of-view",))
    with pytest.raises(ValueError, match="foggy"):
        ShardDataset(tmp_path, conditions=("foggy",))
    np.savez(tmp_path / "walk_09.npz", imu_0=f.imu.numpy(), kp_0=noisy_kp,
             joints_root=f.joints_root.numpy(), rot6d_root=f.rot6d_root.numpy(),
             meta=np.array(json.dumps({"name": "walk_09"})))
    with pytest.raises(InputError, match="walk_09.npz.*one condition per variant"):
        ShardDataset(tmp_path, conditions=("clean",))


def test_jdm_loss_falls(trained):
    cfg, _, history = trained
    logs = [json.loads(line) for line in (Path(cfg.out) / "loss.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logs] == list(range(5, 61, 5))
    assert [r["stage"] for r in logs] == ["jdm"] * 8 + ["pdm"] * 4
    jdm = [r["loss"] for r in logs if r["stage"] == "jdm"]
    assert jdm == pytest.approx(history["jdm"])
    assert all(np.isfinite(r["loss"]) for r in logs)
    first, last = jdm[0], float(np.mean(jdm[-2:]))
    assert last < 0.8 * first, jdm


def test_checkpoint_rebuilds_the_trained_model(trained):
    cfg, trainer, _ = trained
    out = Path(cfg.out)
    assert (out / "train_state.pt").is_file()
    assert json.loads((out / "train_config.json").read_text())["jdm_steps"] == 40
    assert torch.load(out / "train_state.pt", weights_only=True)["step"] == 60
    loaded = load_checkpoint(out / "checkpoint")
    assert loaded.config == trainer.model.config
    for k, v in trainer.model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v.cpu(), msg=k)


def test_trained_jdm_beats_an_untrained_one_on_a_held_out_walk(trained):
    torch.set_num_threads(1)
    _, trainer, _ = trained
    rec = synthesize_recording(procedural_walk(3.0, seed=50), "clean", seed=50)
    torch.manual_seed(1)
    untrained = TwoStageModel(ModelConfig.from_preset("tiny", stats=trainer.model.config.stats))
    err_trained = jdm_error_mm(trainer.model.cpu(), rec)
    err_untrained = jdm_error_mm(untrained, rec)
    assert err_trained < 0.8 * err_untrained, (err_trained, err_untrained)


def test_seed_decides_the_initial_weights(tmp_path):
    torch.set_num_threads(1)
    write_walk_shards(tmp_path / "s", range(1), seconds=1.5)

    def init(seed: int) -> dict[str, torch.Tensor]:
        torch.seed()  # whatever state the caller left behind must not matter
        cfg = TrainConfig(shards=str(tmp_path / "s"), out=str(tmp_path / f"r{seed}"), preset="tiny",
                          seed=seed, device="cpu", threads=1)
        return Trainer(cfg).model.state_dict()

    a, b, c = init(0), init(0), init(1)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def recorded_levels(trainer, monkeypatch) -> dict[str, list]:
    """The timesteps each network of ``trainer``'s model is called with, per call, as it runs."""
    seen = {"jdm": [], "pdm": []}
    model = trainer.method.model
    for stage, net in (("jdm", model.jdm), ("pdm", model.pdm)):
        real = net.forward
        monkeypatch.setattr(net, "forward", lambda x, t, *a, _r=real, _s=stage:
                            seen[_s].append(t.tolist()) or _r(x, t, *a))
    return seen


def test_first_step_share_trains_the_pdm_at_its_samplers_first_level(tmp_path, monkeypatch):
    """``first_step_share``: that share of the PDM's windows is noised to the sampler's first
    timestep (here ``--steps 1 --spacing trailing``: t = 999, saved with the model), the rest
    uniformly; the JDM's draw is untouched, and 0 draws exactly as before."""
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    base = dict(shards=str(tmp_path / "shards"), preset="tiny", jdm_steps=1, pdm_steps=3, batch=8,
                save_every=1000, device="cpu", threads=1)

    def levels(name, **over):
        trainer = Trainer(TrainConfig(out=str(tmp_path / name), **base, **over))
        seen = recorded_levels(trainer, monkeypatch)
        trainer.run()
        return seen, load_checkpoint(tmp_path / name / "checkpoint").config.sampler

    all_first, sampler = levels("all", steps=1, spacing="trailing", first_step_share=1.0)
    assert (sampler.num_steps, sampler.spacing) == (1, "trailing")
    assert all(t == [999] * 8 for t in all_first["pdm"][-3:])  # the PDM's 3 training steps
    plain, _ = levels("plain", steps=1, spacing="trailing")
    assert sum(t == 999 for step in plain["pdm"][-3:] for t in step) < 3
    # With a share of 0 (or no first step) the draws are those of the uniform rule alone.
    from diffcap.train.losses import noised

    abar, x0 = torch.linspace(0.99, 0.01, 1000), torch.randn(8, 4, 3)
    ref_g = torch.Generator().manual_seed(5)
    t_ref = torch.randint(0, 1000, (8,), generator=ref_g)
    noise = torch.randn(x0.shape, generator=ref_g)
    a = abar[t_ref].reshape(-1, 1, 1)
    for args in ((999, 0.0), (None, 0.5)):
        g = torch.Generator().manual_seed(5)
        x_t, t = noised(x0, abar, g, *args)
        assert torch.equal(t, t_ref) and torch.equal(x_t, a.sqrt() * x0 + (1 - a).sqrt() * noise)
        assert torch.equal(g.get_state(), ref_g.get_state())
    with pytest.raises(ValueError, match="first_step_share must be in"):
        TrainConfig(out="x", **base, first_step_share=1.5)


def test_guidance_is_saved_with_the_model_and_used_for_the_pdm_inputs(tmp_path, monkeypatch):
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    cfg = TrainConfig(shards=str(tmp_path / "shards"), out=str(tmp_path / "run"), preset="tiny",
                      jdm_steps=1, pdm_steps=2, batch=4, save_every=1000, device="cpu", threads=1,
                      guidance=2.5, jdm_ddim_steps=2, guided_steps=1, spacing="trailing",
                      jdm_spacing="official")
    import diffcap.train.loop as loop

    seen, passes = [], []
    real = loop.jdm_denoiser

    def spy(*a):
        seen.append(a[4])
        fn = real(*a)
        return lambda x_t, t: passes.append(int(t[0])) or fn(x_t, t)

    monkeypatch.setattr(loop, "jdm_denoiser", spy)
    Trainer(cfg).run()
    assert seen == [2.5, 2.5]  # one guided JDM sampling per PDM step
    assert passes == [500, 0] * 2  # with the JDM's 2 DDIM steps, as inference will sample
    sampler = load_checkpoint(tmp_path / "run" / "checkpoint").config.sampler
    assert (sampler.guidance, sampler.jdm_ddim_steps, sampler.guided_steps) == (2.5, 2, 1)
    assert (sampler.spacing, sampler.jdm_spacing) == ("trailing", "official")


def test_a_fine_tune_can_take_the_new_shards_statistics(trained, tmp_path):
    """``init_stats="data"``: the init checkpoint's weights, normalised as the new shards are."""
    cfg0, _, _ = trained
    root = Path(cfg0.out)

    shards = tmp_path / "other"
    write_walk_shards(shards, range(10, 12), seconds=3.0)
    stats = ShardDataset(str(shards)).stats()
    runs = {}
    for how in ("checkpoint", "data"):
        cfg = TrainConfig(shards=str(shards), out=str(tmp_path / how), init=str(root), jdm_steps=1,
                          pdm_steps=1, batch=2, save_every=10, init_stats=how)
        runs[how] = Trainer(cfg)
    old, new = runs["checkpoint"].model, runs["data"].model
    assert torch.equal(new.rot6d_std, stats.rot6d_std) and not torch.equal(old.rot6d_std, stats.rot6d_std)
    assert all(torch.equal(a, b) for a, b in zip(old.state_dict().values(), new.state_dict().values(),
                                                  strict=True))  # the same weights


def test_jdm_first_step_share_trains_the_jdm_on_what_its_sampler_feeds_it_first(tmp_path, monkeypatch):
    """``jdm_first_step_share``: that share of the JDM's windows is pure noise labelled with the
    JDM sampler's first timestep (the official spacing names t < T - 1 for pure noise); the
    PDM's draw is untouched."""
    from diffcap.train.losses import as_first_step

    g = torch.Generator().manual_seed(3)
    x_t, t = torch.zeros(6, 4, 3), torch.arange(6)
    x_all, t_all = as_first_step(x_t, t, 500, 1.0, g)
    assert t_all.tolist() == [500] * 6 and x_all.std() > 0.5  # noise where the input was all zeros
    x_none, t_none = as_first_step(x_t, t, 500, 0.0, g)
    assert torch.equal(x_none, x_t) and torch.equal(t_none, t)
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    cfg = TrainConfig(out=str(tmp_path / "run"), shards=str(tmp_path / "shards"), preset="tiny", jdm_steps=3,
                      pdm_steps=1, batch=8, save_every=1000, device="cpu", threads=1,
                      jdm_first_step_share=1.0)
    trainer = Trainer(cfg)
    seen = recorded_levels(trainer, monkeypatch)
    trainer.run()
    first = int(trainer.method.sampler.jdm.timesteps[0])
    assert first < 999  # the tiny preset samples with the official spacing
    assert all(t == [first] * 8 for t in seen["jdm"][:3])  # the JDM's 3 training steps
    with pytest.raises(ValueError, match="jdm_first_step_share must be in"):
        TrainConfig(out="x", shards="s", jdm_first_step_share=-0.1)


def test_jdm_target_canonical_trains_the_jdm_on_the_neutral_skeletons_joints(tmp_path, monkeypatch):
    """``jdm_target="canonical"``: the JDM's loss compares its x0 with the normalised joints of
    the window's rotations on the neutral skeleton at the window's size, not the shard's own."""
    import diffcap.train.loop as loop

    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    shard = tmp_path / "shards" / "walk_00.npz"
    with np.load(shard) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["joints_root"] = arrays["joints_root"].copy()
    # a rig whose left hip sits elsewhere
    arrays["joints_root"][:, 0] += np.array([0.03, -0.03, 0.0], np.float32)
    np.savez(shard, **arrays)
    seen = []
    real_mse = loop.mse_loss

    def spy(pred, target):
        seen.append(target.detach().clone())
        return real_mse(pred, target)

    monkeypatch.setattr(loop, "mse_loss", spy)
    runs = {}
    for target in ("rig", "canonical"):
        seen.clear()
        cfg = TrainConfig(out=str(tmp_path / target), shards=str(tmp_path / "shards"), preset="tiny",
                          jdm_steps=1, pdm_steps=0, batch=4, save_every=1000, device="cpu", threads=1,
                          jdm_target=target)
        trainer = Trainer(cfg)
        batches, loss = [], trainer.method.loss

        def recorded(stage, net, batch, generator, loss=loss, batches=batches):
            batches.append(batch)
            return loss(stage, net, batch, generator)

        monkeypatch.setattr(trainer.method, "loss", recorded)
        trainer.run()
        assert seen and torch.isfinite(seen[0]).all() and batches
        runs[target] = (trainer, batches[0], seen[0])
    from diffcap.train.losses import canonical_joints

    trainer, batch, target_n = runs["canonical"]
    m = trainer.model
    want = canonical_joints(batch.rot6d_root, batch.joints_root, trainer.method.canonical_offsets)
    assert not torch.allclose(want, batch.joints_root, atol=0.01)  # the rig's hip is not the neutral one
    assert torch.allclose(m.norm_joints(want), target_n, atol=1e-4)  # what the JDM was asked for
    rig_trainer, rig_batch, rig_target_n = runs["rig"]
    assert torch.allclose(rig_trainer.model.norm_joints(rig_batch.joints_root), rig_target_n, atol=1e-4)
    with pytest.raises(ValueError, match="jdm_target must be"):
        TrainConfig(out="x", shards="s", jdm_target="mean")
