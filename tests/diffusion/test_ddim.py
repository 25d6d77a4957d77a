import pytest
import torch

from diffcap.diffusion import DdimSampler, SamplerConfig, cosine_schedule, ddim_timesteps


def test_official_ddim5_timesteps():
    assert ddim_timesteps(5, 1000, "official") == (800, 600, 400, 200, 0)


def test_trailing_ddim5_timesteps():
    assert ddim_timesteps(5, 1000, "trailing") == (999, 799, 599, 399, 199)


def test_official_spacing_follows_guided_diffusion_for_non_divisors():
    # guided diffusion's "ddim3" takes the smallest stride giving 3 steps: 334, not 1000 // 3.
    assert ddim_timesteps(3, 1000, "official") == (668, 334, 0)
    assert ddim_timesteps(1, 1000, "official") == (0,)


def test_bad_sampler_settings_are_rejected():
    with pytest.raises(ValueError):
        ddim_timesteps(0, 1000)
    with pytest.raises(ValueError):
        SamplerConfig(spacing="leading")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        DdimSampler(cosine_schedule(10), [3, 5])


@pytest.mark.parametrize("spacing", ["official", "trailing"])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_perfect_x0_predictor_returns_x0(spacing, eta):
    sampler = DdimSampler.from_config(SamplerConfig(spacing=spacing, eta=eta))
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(2, 60, 69, generator=g)
    seen: list[int] = []

    def oracle(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        assert t.shape == (2,) and t.dtype == torch.long
        seen.append(int(t[0]))
        return x0

    out = sampler.sample(oracle, x0.shape, generator=g)
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-6)
    assert tuple(seen) == ddim_timesteps(5, 1000, spacing)


def test_step_coefficients_preserve_a_consistent_trajectory():
    # If x_t lies exactly on the forward process of x0 with noise eps, a DDIM (eta=0) step lands on
    # the forward process of the same x0 and eps at the next level.
    s = cosine_schedule(1000)
    sampler = DdimSampler(s, ddim_timesteps(5, 1000, "trailing"))
    g = torch.Generator().manual_seed(2)
    x0, eps = torch.randn(2, 4, 8, generator=g), torch.randn(2, 4, 8, generator=g)
    steps = sampler.timesteps.tolist()
    for k in range(len(steps) - 1):
        x_t = s.q_sample(x0, torch.full((2,), steps[k]), eps)
        x_next = s.q_sample(x0, torch.full((2,), steps[k + 1]), eps)
        torch.testing.assert_close(sampler.step(k, x_t, x0), x_next, rtol=1e-5, atol=1e-5)


def test_stochastic_sampling_is_reproducible_with_a_generator():
    sampler = DdimSampler.from_config(SamplerConfig(eta=0.5))

    def fn(x_t, t):
        return 0.5 * x_t

    a = sampler.sample(fn, (2, 3), generator=torch.Generator().manual_seed(3))
    b = sampler.sample(fn, (2, 3), generator=torch.Generator().manual_seed(3))
    c = sampler.sample(fn, (2, 3), generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)
    with pytest.raises(ValueError, match="needs noise"):
        sampler.step(0, a, a)


def _toy_denoiser(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return torch.tanh(0.7 * x_t + t.float().reshape(-1, 1, 1) / 1000.0) - 0.1


@pytest.mark.parametrize("spacing", ["official", "trailing"])
@pytest.mark.parametrize("num_steps", [5, 10])
@pytest.mark.parametrize("eta", [0.0, 0.7])
def test_agrees_with_diffusers_ddim(spacing, num_steps, eta):
    diffusers = pytest.importorskip("diffusers")
    reference = diffusers.DDIMScheduler(
        num_train_timesteps=1000,
        beta_schedule="squaredcos_cap_v2",
        prediction_type="sample",
        clip_sample=False,
        thresholding=False,
        set_alpha_to_one=True,
        steps_offset=0,
        timestep_spacing="leading" if spacing == "official" else "trailing",
    )
    reference.set_timesteps(num_steps)
    ours = DdimSampler.from_config(SamplerConfig(num_steps=num_steps, spacing=spacing, eta=eta))
    assert reference.timesteps.tolist() == ours.timesteps.tolist()

    g = torch.Generator().manual_seed(5)
    x_ours = x_ref = torch.randn(2, 6, 69, generator=g)
    for k, t in enumerate(ours.timesteps.tolist()):
        noise = torch.randn(x_ours.shape, generator=g)
        t_batch = torch.full((2,), t)
        x_ours = ours.step(k, x_ours, _toy_denoiser(x_ours, t_batch), noise)
        x_ref = reference.step(
            _toy_denoiser(x_ref, t_batch), t, x_ref, eta=eta, variance_noise=noise
        ).prev_sample
        torch.testing.assert_close(x_ours, x_ref, rtol=1e-4, atol=1e-4)
