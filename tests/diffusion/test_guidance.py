"""Classifier-free guidance: x0 = x0_u + w (x0_c - x0_u) on the JDM's keypoint condition."""

from dataclasses import asdict, replace

import pytest
import torch

from diffcap.data.features import recording_features
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.diffusion import DdimSampler, SamplerConfig, classifier_free_guidance, cosine_schedule
from diffcap.inference.offline import run_model
from diffcap.models import ModelConfig, TwoStageModel, sample_window
from diffcap.models.two_stage import jdm_denoiser, window_confidence


def test_guidance_formula_on_known_predictions():
    # pair_fn sees [conditioned; unconditioned]: it returns 3 for the first half, 1 for the second.
    def pair_fn(x, t):
        half = x.shape[0] // 2
        assert x.shape[0] == 4 and torch.equal(x[:half], x[half:]) and torch.equal(t[:half], t[half:])
        return torch.cat([torch.full_like(x[:half], 3.0), torch.full_like(x[half:], 1.0)])

    x, t = torch.zeros(2, 5, 7), torch.full((2,), 800)
    for w, want in [(0.0, 1.0), (1.0, 3.0), (2.5, 6.0)]:  # 1 + w * (3 - 1)
        torch.testing.assert_close(classifier_free_guidance(pair_fn, w)(x, t), torch.full_like(x, want))


def test_guidance_setting_is_validated_and_defaults_to_plain_conditional():
    assert SamplerConfig().guidance == 1.0 and DdimSampler.from_config(SamplerConfig()).guidance == 1.0
    assert DdimSampler.from_config(SamplerConfig(guidance=3.0)).guidance == 3.0
    for bad in (-0.5, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="guidance"):
            SamplerConfig(guidance=bad)
        with pytest.raises(ValueError, match="guidance"):
            DdimSampler(cosine_schedule(1000), [800, 400, 0], guidance=bad)
    # A config written before guidance existed loads as w = 1.
    d = ModelConfig.from_preset("tiny").to_dict()
    del d["sampler"]["guidance"]
    assert ModelConfig.from_dict(d).sampler.guidance == 1.0


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return TwoStageModel(ModelConfig.from_preset("tiny")).eval()


def _sampler(model, w):
    return DdimSampler.from_config(replace(model.config.sampler, guidance=w))


def test_w1_is_the_unguided_sampler_and_guidance_needs_the_camera(tiny):
    f = recording_features(synthesize_recording(procedural_walk(2.0, seed=4), "clean", seed=4))
    no_cam = run_model(tiny, f, use_camera=False)
    plain = run_model(tiny, f, use_camera=True)
    w1 = run_model(tiny, f, use_camera=True, sampler=_sampler(tiny, 1.0))
    w3 = run_model(tiny, f, use_camera=True, sampler=_sampler(tiny, 3.0))
    for a, b in zip(w1, plain, strict=True):
        torch.testing.assert_close(a, b)
    # The scale saved in a model's config is the one its default sampler uses.
    saved = TwoStageModel(tiny.config).eval()
    saved.load_state_dict(tiny.state_dict())
    saved.config = replace(tiny.config, sampler=replace(tiny.config.sampler, guidance=3.0))
    for a, b in zip(run_model(saved, f, use_camera=True), w3, strict=True):
        torch.testing.assert_close(a, b)
    # The untrained camera branch makes x0_c differ from x0_u, so w = 3 moves the joints further
    # from the camera-less answer than w = 1 does.
    d1 = (plain[0] - no_cam[0]).norm(dim=-1).mean()
    d3 = (w3[0] - no_cam[0]).norm(dim=-1).mean()
    assert d1 > 1e-4 and d3 > 1.5 * d1
    # Without the camera guidance has nothing to act on.
    for a, b in zip(run_model(tiny, f, use_camera=False, sampler=_sampler(tiny, 3.0)), no_cam, strict=True):
        torch.testing.assert_close(a, b)


def _kp_with_confidence(conf: float) -> torch.Tensor:
    kp = torch.randn(1, 60, 33, 3) * 0.1
    kp[..., 2] = conf
    return kp


def test_window_confidence_reads_the_raw_confidence_back(tiny):
    stats = tiny.config.stats
    kp = torch.cat([_kp_with_confidence(c) for c in (0.0, 0.25, 1.0)])
    kp[2, :30, :, 2] = 0.0  # half the window undetected
    conf = window_confidence(tiny, (kp - stats.kp_mean) / stats.kp_std)
    torch.testing.assert_close(conf, torch.tensor([0.0, 0.25, 0.5]))


@pytest.mark.parametrize("conf, want_scale", [(1.0, 5.0), (0.5, 3.0), (0.0, 1.0)])
def test_guidance_scale_follows_the_window_confidence(tiny, conf, want_scale):
    """w' = 1 + (w - 1) c: a window the detector saw fully gets w, an unseen one none."""
    stats = tiny.config.stats
    kp_n = (_kp_with_confidence(conf) - stats.kp_mean) / stats.kp_std
    imu_n = torch.randn(1, 60, 72)
    emb = tiny.jdm.encode_keypoints(kp_n)
    x, t = torch.randn(1, 60, 69), torch.full((1,), 600)
    with torch.no_grad():
        got = jdm_denoiser(tiny, imu_n, kp_n, emb, 5.0)(x, t)
        x0_c = tiny.jdm.denoise(x, t, imu_n, emb)
        x0_u = tiny.jdm.denoise(x, t, imu_n, torch.zeros_like(emb))
    assert (x0_c - x0_u).abs().max() > 1e-3
    torch.testing.assert_close(got, x0_u + want_scale * (x0_c - x0_u), atol=1e-5, rtol=1e-4)


def test_sample_window_guides_only_the_windows_that_keep_the_camera(tiny):
    imu, kp = torch.randn(2, 60, 72), torch.cat([_kp_with_confidence(1.0)] * 2)
    keep = torch.tensor([True, False])
    g = torch.Generator
    plain = sample_window(tiny, imu, kp, keep, _sampler(tiny, 1.0), g().manual_seed(0))
    guided = sample_window(tiny, imu, kp, keep, _sampler(tiny, 4.0), g().manual_seed(0))
    torch.testing.assert_close(guided[0][1], plain[0][1], atol=1e-5, rtol=0)  # camera dropped
    assert (guided[0][0] - plain[0][0]).abs().max() > 1e-4


def test_a_dropped_token_is_left_unguided_by_the_formula_itself(tiny):
    """The fast path and PDM training guide every window and rely on x0_c = x0_u for a zero token."""
    stats = tiny.config.stats
    kp_n = (_kp_with_confidence(1.0) - stats.kp_mean) / stats.kp_std
    imu_n, x, t = torch.randn(1, 60, 72), torch.randn(1, 60, 69), torch.full((1,), 400)
    zero = torch.zeros(1, tiny.config.jdm.latent_dim)
    with torch.no_grad():
        guided = jdm_denoiser(tiny, imu_n, kp_n, zero, 7.0)(x, t)
        plain = jdm_denoiser(tiny, imu_n, kp_n, zero, 1.0)(x, t)
    torch.testing.assert_close(guided, plain, atol=1e-5, rtol=0)


def test_the_jdm_can_take_its_own_steps_and_guide_only_the_first(tiny, monkeypatch):
    """``jdm_ddim_steps`` / ``guided_steps``: the JDM samples K' steps, the first G of them guided
    (two network passes each, one otherwise); the PDM keeps ``num_steps``. Counted on the
    network's calls: batch 2 is a guided pass of one window, batch 1 a plain one."""
    cfg = replace(tiny.config.sampler, num_steps=5, jdm_ddim_steps=2, guided_steps=1, guidance=3.0)
    s = DdimSampler.from_config(cfg)
    assert s.num_steps == 5 and s.jdm.num_steps == 2
    assert s.jdm.timesteps.tolist() == [500, 0] and s.jdm.guided_at(500) and not s.jdm.guided_at(0)
    assert DdimSampler.from_config(replace(cfg, jdm_ddim_steps=None)).jdm.num_steps == 5
    calls = {"jdm": [], "pdm": []}
    def counting(name, real):
        def counted(x, t, *a):
            calls[name].append(x.shape[0])
            return real(x, t, *a)
        return counted

    monkeypatch.setattr(tiny.jdm, "denoise", counting("jdm", tiny.jdm.denoise))
    monkeypatch.setattr(tiny.pdm, "forward", counting("pdm", tiny.pdm.forward))
    imu, kp = torch.randn(1, 60, 72), _kp_with_confidence(1.0)
    sample_window(tiny, imu, kp, None, s, torch.Generator().manual_seed(0))
    assert calls == {"jdm": [2, 1], "pdm": [1] * 5}
    # G = 0 is plain conditional sampling; G >= K' guides every step.
    g = torch.Generator
    for guided, same_as in ((0, 1.0), (7, 3.0)):
        two = replace(cfg, guided_steps=guided)
        ref = DdimSampler.from_config(replace(two, guided_steps=None, guidance=same_as))
        a = sample_window(tiny, imu, kp, None, DdimSampler.from_config(two), g().manual_seed(0))
        b = sample_window(tiny, imu, kp, None, ref, g().manual_seed(0))
        torch.testing.assert_close(a[0], b[0])
    # Saved with a checkpoint's config and read back; a config from before them has neither.
    d = replace(tiny.config, sampler=cfg).to_dict()
    assert ModelConfig.from_dict(d).sampler == cfg
    del d["sampler"]["jdm_ddim_steps"], d["sampler"]["guided_steps"]
    old = ModelConfig.from_dict(d).sampler
    assert old.jdm_ddim_steps is None and old.guided_steps is None
    for bad in ({"jdm_ddim_steps": 0}, {"guided_steps": -1}, {"guided_steps": True}):
        with pytest.raises(ValueError):
            replace(cfg, **bad)


def test_each_model_can_have_its_own_timestep_spacing():
    """``spacing`` is the PDM's (and the JDM's unless ``jdm_spacing``): trailing starts at T - 1,
    the official (the paper's) at T - T/K, so 2 official steps start from pure noise at t = 500."""
    cfg = SamplerConfig(num_steps=2, spacing="trailing", jdm_spacing="official", guided_steps=1)
    s = DdimSampler.from_config(cfg)
    assert s.timesteps.tolist() == [999, 499] and s.jdm.timesteps.tolist() == [500, 0]
    assert s.jdm.guided_at(500) and not s.jdm.guided_at(0)
    both = DdimSampler.from_config(replace(cfg, jdm_spacing=None))
    assert both.jdm is both and both.timesteps.tolist() == [999, 499]
    assert DdimSampler.from_config(replace(cfg, jdm_ddim_steps=1)).jdm.timesteps.tolist() == [0]
    assert DdimSampler.from_config(replace(cfg, spacing="official", jdm_spacing="trailing",
                                           num_steps=5)).jdm.timesteps.tolist() == [999, 799, 599, 399, 199]
    # The last trailing step lands on abar = 1 like the official one: x_prev is x0_hat itself.
    assert float(s.coef_x0[-1]) == pytest.approx(1.0) and float(s.coef_xt[-1]) == pytest.approx(0.0)
    d = ModelConfig.from_preset("tiny").to_dict()
    d["sampler"] = asdict(cfg)
    assert ModelConfig.from_dict(d).sampler == cfg
    del d["sampler"]["jdm_spacing"]  # a checkpoint from before it: both models on ``spacing``
    assert ModelConfig.from_dict(d).sampler.jdm_spacing is None
    for bad in ("leading", ""):
        with pytest.raises(ValueError, match="jdm_spacing must be 'official' or 'trailing'"):
            replace(cfg, jdm_spacing=bad)
