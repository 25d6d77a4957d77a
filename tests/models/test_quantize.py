"""int8 path: the plain-Linear encoder equals nn.TransformerEncoder in fp32; int8 stays close."""

import pytest
import torch

from diffcap.models.config import ModelConfig
from diffcap.models.quantize import plain_encoder, to_int8
from diffcap.models.two_stage import TwoStageModel


@pytest.mark.parametrize("preset", ["tiny", "paper"])  # pre-norm and post-norm layers
def test_plain_encoder_equals_the_torch_encoder(preset):
    torch.manual_seed(0)
    model = TwoStageModel(ModelConfig.from_preset(preset)).eval()
    plain = plain_encoder(model)
    x = torch.randn(2, 60, 69)
    t = torch.tensor([10, 900])
    imu, kp = torch.randn(2, 60, 72), torch.randn(2, 60, 33, 3)
    with torch.no_grad():
        emb = model.jdm.encode_keypoints(kp, torch.tensor([True, False]))
        a = model.jdm.denoise(x, t, imu, emb)
        b = plain.jdm.denoise(x, t, imu, plain.jdm.encode_keypoints(kp, torch.tensor([True, False])))
    assert torch.allclose(a, b, atol=1e-5)
    assert not any(isinstance(m, torch.nn.TransformerEncoder) for m in plain.modules())


def test_int8_quantises_every_linear_and_stays_close():
    torch.manual_seed(0)
    model = TwoStageModel(ModelConfig.from_preset("tiny")).eval()
    q = to_int8(model)
    assert not any(type(m) is torch.nn.Linear for m in q.modules())  # all became dynamic int8
    x, t, imu = torch.randn(1, 60, 69), torch.tensor([500]), torch.randn(1, 60, 72)
    with torch.no_grad():
        emb = model.jdm.encode_keypoints(torch.randn(1, 60, 33, 3), torch.tensor([True]))
        a = model.jdm.denoise(x, t, imu, emb)
        b = q.jdm.denoise(x, t, imu, emb)
    assert 0 < float((a - b).abs().max()) < 0.1 * float(a.abs().max())
    first = next(m for m in model.modules() if isinstance(m, torch.nn.Linear))
    assert type(first) is torch.nn.Linear  # the original model is left as it was
