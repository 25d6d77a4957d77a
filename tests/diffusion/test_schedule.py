import math

import torch

from diffcap.diffusion import cosine_schedule
from diffcap.diffusion.schedule import MAX_BETA


def test_cosine_schedule_invariants():
    s = cosine_schedule(1000)
    abar = s.alphas_cumprod
    assert s.num_timesteps == 1000
    assert abar.shape == s.betas.shape == s.alphas.shape == (1000,)
    assert abar.dtype == torch.float64
    assert (abar[1:] < abar[:-1]).all()
    assert ((abar > 0) & (abar < 1)).all()
    assert abar[0] > 0.9999
    assert abar[-1] < 1e-6
    assert (s.betas <= MAX_BETA).all() and s.betas[-1] == MAX_BETA
    torch.testing.assert_close(s.alphas, 1 - s.betas)
    torch.testing.assert_close(abar, torch.cumprod(s.alphas, 0))


def test_cosine_schedule_matches_closed_form_before_clipping():
    s = cosine_schedule(1000)

    def f(u: float) -> float:
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    for t in (0, 1, 250, 500, 900):
        # Without clipping, abar_t telescopes to f((t+1)/T) / f(0).
        assert math.isclose(s.alphas_cumprod[t].item(), f((t + 1) / 1000) / f(0), rel_tol=1e-9)


def test_q_sample_is_the_reparameterised_forward_process():
    s = cosine_schedule(1000)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(3, 60, 69, generator=g)
    noise = torch.randn(3, 60, 69, generator=g)
    t = torch.tensor([0, 500, 999])
    xt = s.q_sample(x0, t, noise)
    for b in range(3):
        a = s.alphas_cumprod[t[b]].float()
        torch.testing.assert_close(xt[b], a.sqrt() * x0[b] + (1 - a).sqrt() * noise[b])
    assert xt.dtype == torch.float32
    # The noisiest level is almost pure noise, the cleanest almost the data.
    assert (xt[2] - noise[2]).abs().max() < 1e-3
    assert (xt[0] - x0[0]).abs().max() < 0.05
