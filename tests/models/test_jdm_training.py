import torch

from diffcap.diffusion import cosine_schedule
from diffcap.models import PRESETS, JointDiffusionModel


def test_tiny_jdm_learns_a_linear_map_from_imu():
    """x0 is a fixed linear function of the IMU features: 50 AdamW steps must cut the x0 loss."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    mixing = torch.randn(72, 69, generator=g) / 72**0.5
    schedule = cosine_schedule(1000)
    jdm = JointDiffusionModel(PRESETS["tiny"]).train()
    opt = torch.optim.AdamW(jdm.parameters(), lr=1e-2, weight_decay=0.0)
    losses = []
    for _ in range(50):
        imu = torch.randn(16, 60, 72, generator=g)
        kp = torch.randn(16, 60, 33, 3, generator=g)
        x0 = imu @ mixing
        t = torch.randint(0, 1000, (16,), generator=g)
        x_t = schedule.q_sample(x0, t, torch.randn(x0.shape, generator=g))
        keep = torch.rand(16, generator=g) >= 0.1
        loss = torch.nn.functional.mse_loss(jdm(x_t, t, imu, kp, keep), x0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.5 * first, (first, last)
