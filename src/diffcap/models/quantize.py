"""Dynamic int8 quantisation of a trained model for CPU inference (the ``int8`` path).

``torch.ao.quantization.quantize_dynamic`` cannot quantise ``nn.TransformerEncoderLayer`` in
place: its fused fast path reads attributes of the quantised weights, and its attention keeps
its input projection as a bare parameter. :func:`plain_encoder` rebuilds each encoder with the
same arithmetic from plain ``nn.Linear`` modules (tested equal to 1e-5 in fp32), then every
Linear layer gets int8 weights and activations quantised on the fly (per-tensor, fbgemm / VNNI
kernels). Inference only: the trained checkpoint itself is never changed. :func:`ort_int8`
quantises the fast path's exported ONNX graph with ONNX Runtime's own quantiser instead
(``--path fast-int8``; compared in ``docs/realtime.md``, measured by ``tools/ort_int8.py``).
"""

from __future__ import annotations

import copy
import tempfile
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn


class PlainEncoderLayer(nn.Module):
    """The math of a trained ``nn.TransformerEncoderLayer`` (batch first, no mask, eval mode)
    with its attention projections as ``nn.Linear`` modules."""

    def __init__(self, layer: nn.TransformerEncoderLayer):
        super().__init__()
        attn = layer.self_attn
        d = attn.embed_dim
        self.heads, self.norm_first = attn.num_heads, layer.norm_first
        self.qkv = nn.Linear(d, 3 * d)
        self.qkv.weight.data.copy_(attn.in_proj_weight.data)
        self.qkv.bias.data.copy_(attn.in_proj_bias.data)
        self.out = nn.Linear(d, d)
        self.out.weight.data.copy_(attn.out_proj.weight.data)
        self.out.bias.data.copy_(attn.out_proj.bias.data)
        self.linear1, self.linear2 = copy.deepcopy(layer.linear1), copy.deepcopy(layer.linear2)
        self.norm1, self.norm2 = copy.deepcopy(layer.norm1), copy.deepcopy(layer.norm2)
        act = layer.activation
        self.activation = act if callable(act) and not isinstance(act, str) else F.gelu

    def _attention(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return self.out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d))

    def _ff(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear2(self.activation(self.linear1(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.norm_first:
            x = x + self._attention(self.norm1(x))
            return x + self._ff(self.norm2(x))
        x = self.norm1(x + self._attention(x))
        return self.norm2(x + self._ff(x))


class PlainEncoder(nn.Module):
    def __init__(self, encoder: nn.TransformerEncoder):
        super().__init__()
        self.layers = nn.ModuleList([PlainEncoderLayer(layer) for layer in encoder.layers])
        self.norm = copy.deepcopy(encoder.norm)

    def forward(self, x: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x)
        return self.norm(x) if self.norm is not None else x


def plain_encoder(model: nn.Module) -> nn.Module:
    """A copy of ``model`` (eval mode) with every ``nn.TransformerEncoder`` rebuilt from plain
    Linear modules; same outputs in fp32."""
    m = copy.deepcopy(model).eval()
    for parent in list(m.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.TransformerEncoder):
                setattr(parent, name, PlainEncoder(child))
    return m


def to_int8(model: nn.Module) -> nn.Module:
    """A copy of ``model`` with int8 dynamic quantisation of every Linear layer (CPU only).

    ``torch.ao.quantization`` is deprecated in favour of torchao but still ships (and is what
    runs here) in torch 2.13; its deprecation warning is silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.ao.quantization.quantize_dynamic(plain_encoder(model), {nn.Linear}, dtype=torch.qint8)


def ort_int8(src: str | Path, dst: str | Path, per_channel: bool = False) -> Path:
    """ONNX Runtime's own dynamic int8 quantisation of the exported graph ``src`` (written to
    ``dst``): int8 weights (per tensor, or per output channel), activations quantised on the
    fly (``MatMulInteger``). Export the :func:`plain_encoder` copy: its attention projections
    are plain MatMuls the quantiser recognises. The graph is first pre-processed
    (``quant_pre_process``: ONNX Runtime's basic optimisations and shape inference), which
    removes the Identity nodes the exporter puts between a weight shared by the unrolled DDIM
    steps and its MatMuls; without it most products stay fp32. Weights use 7 bits
    (``reduce_range``): on x86 CPUs without VNNI (AVX2 only) ONNX Runtime multiplies uint8
    activations by int8 weights with ``vpmaddubsw``, whose int16 pair sums saturate with full
    8-bit weights; on such a CPU the full-range graph's joints came out up to 0.97 m from the
    fp32 ones (``tests/inference/test_streaming.py``), 7 bits keep them within its bound. Needs ``onnx`` and
    ``onnxruntime`` (``pip install 'diffcap[fast]'``)."""
    import logging

    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    dst = Path(dst)
    with tempfile.TemporaryDirectory(prefix="diffcap-ortq-") as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        level = logging.getLogger().level
        logging.getLogger().setLevel(logging.ERROR)  # the quantiser logs per-node notes at WARNING
        try:
            quantize_dynamic(str(pre), str(dst), weight_type=QuantType.QInt8, per_channel=per_channel,
                             reduce_range=True)
        finally:
            logging.getLogger().setLevel(level)
    return dst
