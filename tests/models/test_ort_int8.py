"""ONNX Runtime's int8 quantiser on the fast path's graph (models/quantize.py ``ort_int8``): every
weight product becomes int8, and the graph stays close to the fp32 one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from diffcap.diffusion.ddim import DdimSampler
from diffcap.models.config import ModelConfig
from diffcap.models.quantize import ort_int8, plain_encoder
from diffcap.models.two_stage import TwoStageModel

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxruntime.quantization")


def test_ort_int8_quantises_every_weight_product_and_stays_close(tmp_path):
    from diffcap.inference.fast import INPUTS, OUTPUTS, export_onnx

    torch.manual_seed(0)
    model = TwoStageModel(ModelConfig.from_preset("tiny")).eval()
    sampler = DdimSampler.from_config(model.config.sampler)
    fp32 = export_onnx(plain_encoder(model), sampler, tmp_path / "fp32.onnx")
    q = ort_int8(fp32, tmp_path / "int8.onnx")
    graph = onnx.load(str(q)).graph
    weights = {i.name for i in graph.initializer}
    ops = [n.op_type for n in graph.node]
    assert ops.count("MatMulInteger") > 0
    # What stays fp32 multiplies two activations (attention's q·k and p·v), never a weight.
    assert not [n.name for n in graph.node if n.op_type in ("MatMul", "Gemm") and set(n.input) & weights]
    w = model.config.window
    rng = np.random.default_rng(0)
    shapes = ((1, w, 72), (1, w, 33, 3), None, (1, w, 69), (1, w, 144))  # keep: ones
    feeds = {k: (np.ones(1) if s is None else rng.standard_normal(s)).astype(np.float32)
             for k, s in zip(INPUTS, shapes, strict=True)}
    runs = [ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(list(OUTPUTS), feeds)
            for p in (fp32, q)]
    for a, b in zip(*runs, strict=True):
        assert 0 < np.abs(a - b).max() < 0.1 * np.abs(a).max()
