import json

import pytest
import torch

from diffcap.diffusion import SamplerConfig
from diffcap.models import PRESETS, DenoiserConfig, ModelConfig, NormStats


def _random_stats(seed: int = 0) -> NormStats:
    g = torch.Generator().manual_seed(seed)
    base = NormStats.identity()
    kwargs = {}
    for name in ("imu", "kp", "joints", "rot6d"):
        mean = getattr(base, f"{name}_mean")
        kwargs[f"{name}_mean"] = torch.randn(mean.shape, generator=g)
        kwargs[f"{name}_std"] = torch.rand(mean.shape, generator=g) + 0.1
    return NormStats(**kwargs)


def test_paper_preset_is_the_paper():
    p = PRESETS["paper"]
    assert (p.latent_dim, p.num_layers, p.num_heads, p.ff_dim) == (512, 8, 4, 1024)
    assert (p.dropout, p.activation, p.window) == (0.1, "gelu", 60)
    cfg = ModelConfig.from_preset("paper")
    assert cfg.sampler == SamplerConfig(1000, 5, "official", 0.0)
    assert cfg.cond_drop_prob == 0.1 and cfg.window == 60


def test_json_round_trip_keeps_everything():
    cfg = ModelConfig.from_preset(
        "tiny", stats=_random_stats(), sampler=SamplerConfig(spacing="trailing", eta=0.3)
    )
    text = cfg.to_json()
    assert json.loads(text)["version"] == 1
    back = ModelConfig.from_json(text)
    assert back == cfg
    assert back.stats == cfg.stats and back.stats != NormStats.identity()
    assert back.to_dict() == cfg.to_dict()


def test_config_validation():
    with pytest.raises(ValueError, match="divide"):
        DenoiserConfig(latent_dim=30, num_heads=4)
    with pytest.raises(ValueError, match="window"):
        ModelConfig(jdm=DenoiserConfig(window=30))
    with pytest.raises(ValueError, match="rot6d_std"):
        NormStats(**{**NormStats.identity().__dict__, "rot6d_std": torch.zeros(24, 6)})
    with pytest.raises(ValueError, match="preset"):
        ModelConfig.from_preset("huge")


def test_from_dict_rejects_other_versions_and_keys():
    d = ModelConfig.from_preset("tiny").to_dict()
    with pytest.raises(ValueError, match="version"):
        ModelConfig.from_dict({**d, "version": 2})
    with pytest.raises(ValueError, match="unexpected"):
        ModelConfig.from_dict({**d, "extra": 1})
    with pytest.raises(ValueError, match="latent"):
        ModelConfig.from_dict({**d, "jdm": {**d["jdm"], "latent": 3}})
