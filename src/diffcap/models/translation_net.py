"""The learned part of root translation (RobustCap's foot-contact and root-velocity networks).

One causal recurrent network reads, per frame, the six IMUs and the captured pose, all in the
PELVIS (root) frame, and predicts

- ``contact_logit`` (2): left / right foot on the ground (sigmoid -> probability);
- ``vel_root`` (3): the pelvis velocity in the root frame, metres per second.

Everything it reads is expressed in the root frame (heading-invariant): it never sees where the
person faces in the world or the camera, only gravity's direction in the root frame. Inputs
(:func:`translation_inputs`, 135 values):

- the five non-pelvis sensor orientations relative to the pelvis sensor, ``R_rᵀ R_i`` (45);
- all six free accelerations in the root frame, ``R_rᵀ a_i`` (18, m/s², world gravity removed);
- the world up axis (+Y) in the root frame, ``R_rᵀ e_y`` (3);
- the captured joints 1..23 relative to the pelvis, in the root frame (69, metres).

The network is a unidirectional LSTM, so the live server and offline capture, which both carry
its state from frame to frame, give the same result. Input z-scoring statistics are buffers,
saved with the weights. :func:`diffcap.train.translation.train_translation` trains it;
:class:`diffcap.inference.translation.RootTracker` fuses its outputs.
"""

# jaxtyping shape strings are not forward references.
# ruff: noqa: F722

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from jaxtyping import Bool, Float
from torch import Tensor, nn

from diffcap.errors import InputError
from diffcap.indices import PELVIS_IMU
from diffcap.models.baselines.checkpoint import load_weights
from diffcap.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE, _read_header, write_checkpoint

__all__ = [
    "TRANSLATION_IN_DIM",
    "TranslationNet",
    "TranslationNetConfig",
    "load_translation_net",
    "save_translation_net",
    "translation_inputs",
]

TRANSLATION_IN_DIM = 45 + 18 + 3 + 69
METHOD = "translation"
#: Calls of fewer frames than this (a stream's few new frames) run PyTorch's own LSTM kernel on
#: the CPU, longer ones oneDNN's: measured at width 256, one thread, 10 frames 1.8 ms against
#: oneDNN's 5.4, 240 frames 31 ms against 19 (they cross near 20; the results agree to 1e-6).
#: The switch is torch's process-wide flag, set and restored around the call: the live server runs
#: every model call on its one worker thread, so no other network call sees it.
ONEDNN_MIN_FRAMES = 20


def translation_inputs(
    imu_ori: Float[Tensor, "*n 6 3 3"],
    imu_acc: Float[Tensor, "*n 6 3"],
    imu_valid: Bool[Tensor, "*n 6"],
    rel_world: Float[Tensor, "*n 24 3"],
) -> Float[Tensor, "*n 135"]:
    """Root-frame network inputs (see the module docstring) from world-frame sensor readings.

    ``imu_ori`` world bone orientations of the six sensors, ``imu_acc`` world free accelerations
    (m/s²), ``rel_world`` the captured joints minus the pelvis in WORLD axes (metres). A dropped
    sensor contributes zeros; a dropped pelvis sensor makes the whole frame zeros but the joints.
    """
    ori = torch.nan_to_num(imu_ori.float(), nan=0.0, posinf=0.0, neginf=0.0)
    acc = torch.nan_to_num(imu_acc.float(), nan=0.0, posinf=0.0, neginf=0.0)
    valid = imu_valid.bool()
    root = ori[..., PELVIS_IMU, :, :]
    root_t = root.transpose(-1, -2)
    rel_ori = root_t[..., None, :, :] @ ori[..., :PELVIS_IMU, :, :]  # (..., 5, 3, 3)
    rel_ori = torch.where(valid[..., :PELVIS_IMU, None, None], rel_ori, torch.zeros_like(rel_ori))
    acc_root = (root_t[..., None, :, :] @ acc[..., None])[..., 0]  # (..., 6, 3)
    acc_root = torch.where(valid[..., None], acc_root, torch.zeros_like(acc_root))
    up_root = root_t[..., :, 1]  # R_rᵀ e_y
    joints_root = (root_t[..., None, :, :] @ rel_world.float()[..., 1:, :, None])[..., 0]
    imu = torch.cat([rel_ori.flatten(-3), acc_root.flatten(-2), up_root], -1)
    imu = torch.where(valid[..., PELVIS_IMU, None], imu, torch.zeros_like(imu))
    return torch.cat([imu, joints_root.flatten(-2)], -1)


@dataclass(frozen=True)
class TranslationNetConfig:
    hidden: int = 128
    """LSTM width."""
    layers: int = 2
    """LSTM layers."""
    fps: float = 60.0
    """Frame rate the network was trained at (velocities are per second, contact per frame)."""

    def __post_init__(self) -> None:
        if not (1 <= self.hidden <= 4096 and 1 <= self.layers <= 8 and 0 < self.fps < math.inf):
            raise ValueError(f"bad TranslationNetConfig {self}")

    @classmethod
    def from_dict(cls, d: object) -> TranslationNetConfig:
        if not isinstance(d, dict) or set(d) - set(cls.__dataclass_fields__):
            raise ValueError(f"bad translation model config {d!r}")
        return cls(**d)


class TranslationNet(nn.Module):
    """Causal LSTM: (B, T, 135) root-frame inputs -> contact logits (B, T, 2) and root-frame
    pelvis velocity (B, T, 3) in m/s. ``state`` carries the recurrence across calls."""

    in_mean: Tensor
    in_std: Tensor

    def __init__(self, config: TranslationNetConfig | None = None):
        super().__init__()
        self.config = config or TranslationNetConfig()
        h = self.config.hidden
        self.register_buffer("in_mean", torch.zeros(TRANSLATION_IN_DIM))
        self.register_buffer("in_std", torch.ones(TRANSLATION_IN_DIM))
        self.inp = nn.Sequential(nn.Linear(TRANSLATION_IN_DIM, h), nn.ReLU())
        self.lstm = nn.LSTM(h, h, num_layers=self.config.layers, batch_first=True)
        self.contact = nn.Linear(h, 2)
        self.velocity = nn.Linear(h, 3)

    def set_normalization(self, mean: Tensor, std: Tensor) -> None:
        self.in_mean.copy_(mean)
        self.in_std.copy_(std.clamp_min(1e-3))

    def forward(
        self, x: Float[Tensor, "batch time 135"], state: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor]]:
        if x.shape[-1] != TRANSLATION_IN_DIM:
            raise ValueError(f"inputs must have {TRANSLATION_IN_DIM} features, got {tuple(x.shape)}")
        z = self.inp((x - self.in_mean) / self.in_std)
        if z.device.type == "cpu" and x.shape[-2] < ONEDNN_MIN_FRAMES and torch.backends.mkldnn.enabled:
            torch.backends.mkldnn.enabled = False
            try:
                out, state = self.lstm(z, state)
            finally:
                torch.backends.mkldnn.enabled = True
        else:
            out, state = self.lstm(z, state)
        return self.contact(out), self.velocity(out), state


def save_translation_net(net: TranslationNet, path: str | Path, overwrite: bool = False) -> Path:
    """Checkpoint directory (config.json with ``method`` "translation" + model.safetensors)."""
    return write_checkpoint(net, path, {"method": METHOD, "model": asdict(net.config)}, overwrite)


def load_translation_net(path: str | Path) -> TranslationNet:
    """Rebuild a :func:`save_translation_net` checkpoint (eval mode); one clear error if it is
    not one."""
    path = Path(path)
    header = _read_header(path)
    if header.get("method") != METHOD:
        raise InputError(path / CONFIG_FILE,
                         f"holds {header.get('method', 'diffcap')!r}, not a translation model")
    try:
        net = TranslationNet(TranslationNetConfig.from_dict(header.get("model")))
    except (ValueError, TypeError) as err:
        raise InputError(path / CONFIG_FILE, str(err)) from err
    tensors = load_weights(path)
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad or ("in_std" in tensors and not bool((tensors["in_std"] > 0).all())):
        raise InputError(path / WEIGHTS_FILE, f"non-finite weights {bad} or in_std <= 0")
    try:
        net.load_state_dict(tensors)
    except RuntimeError as err:
        raise InputError(path / WEIGHTS_FILE, f"weights do not match config.json ({err})") from err
    return net.eval()
