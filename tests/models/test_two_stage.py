from collections import Counter

import torch

from diffcap.diffusion import DdimSampler, SamplerConfig
from diffcap.models import ModelConfig, NormStats, TwoStageModel, sample_window


def _stats() -> NormStats:
    base = NormStats.identity().__dict__
    return NormStats(**{k: v + 0.5 if k.endswith("_mean") else v * 2.0 for k, v in base.items()})


def _model(seed: int = 0) -> TwoStageModel:
    torch.manual_seed(seed)
    return TwoStageModel(ModelConfig.from_preset("tiny", stats=_stats())).eval()


def test_normalisation_round_trips():
    model = _model()
    joints, rot = torch.randn(2, 5, 23, 3), torch.randn(2, 5, 24, 6)
    assert model.norm_joints(joints).shape == (2, 5, 69)
    torch.testing.assert_close(model.denorm_joints(model.norm_joints(joints)), joints)
    torch.testing.assert_close(model.denorm_rot6d(model.norm_rot6d(rot)), rot)
    torch.testing.assert_close(model.norm_imu(torch.full((72,), 2.5)), torch.full((72,), 1.0))


def test_sample_window_shapes_and_reproducibility():
    model = _model()
    imu, kp = torch.randn(2, 60, 72), torch.randn(2, 60, 33, 3)
    a = sample_window(model, imu, kp, generator=torch.Generator().manual_seed(0))
    b = sample_window(model, imu, kp, generator=torch.Generator().manual_seed(0))
    assert a[0].shape == (2, 60, 23, 3) and a[1].shape == (2, 60, 24, 6)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    short = sample_window(model, imu[:, :25], kp[:, :25])
    assert short[0].shape == (2, 25, 23, 3) and short[1].shape == (2, 25, 24, 6)


def test_sample_window_without_camera_ignores_keypoints():
    model = _model()
    imu = torch.randn(1, 60, 72)
    drop = torch.tensor([False])
    sampler = DdimSampler.from_config(SamplerConfig(spacing="trailing"))
    a = sample_window(
        model, imu, torch.randn(1, 60, 33, 3), drop, sampler, torch.Generator().manual_seed(1)
    )
    b = sample_window(
        model, imu, torch.randn(1, 60, 33, 3), drop, sampler, torch.Generator().manual_seed(1)
    )
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_keypoint_condition_is_embedded_once_per_window():
    model = _model()
    calls: Counter[str] = Counter()
    for name, module in [
        ("kp", model.jdm.kp_proj),
        ("jdm", model.jdm.backbone.encoder),
        ("pdm", model.pdm.backbone.encoder),
    ]:
        module.register_forward_hook(lambda *_, name=name: calls.update([name]))
    sample_window(model, torch.randn(1, 60, 72), torch.randn(1, 60, 33, 3))
    assert calls == {"kp": 1, "jdm": 5, "pdm": 5}
