"""Typed configuration of the two denoisers, the diffusion settings and the normalisation stats.

A :class:`ModelConfig` is everything needed to rebuild a trained model: it is written to a
checkpoint's ``config.json`` (see :mod:`diffcap.models.checkpoint`) and read back by
:meth:`ModelConfig.from_dict`. The per-frame layouts the networks consume are fixed here:

- joints: 23 SMPL joints (pelvis removed) x 3, metres, in the root (pelvis) frame;
- rotations: 24 SMPL joints x 6D global rotation in the root frame (root = identity);
- IMU: 72 values, the six sensors' 3x3 orientations (54) then their accelerations (18),
  already expressed relative to the pelvis sensor (as the DiffCap paper feeds its networks);
- keypoints: 33 MediaPipe landmarks x (u, v, confidence) after the Z = 1 / bbox / root steps.
"""

# jaxtyping shape strings are not forward references.
# ruff: noqa: F722

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.diffusion.ddim import SamplerConfig
from diffcap.errors import check_share
from diffcap.indices import NUM_KPTS

__all__ = [
    "CONFIG_VERSION",
    "IMU_DIM",
    "JOINT_DIM",
    "KPT_CHANNELS",
    "NUM_KPTS",
    "NUM_POS_JOINTS",
    "NUM_ROT_JOINTS",
    "ROT_DIM",
    "DenoiserConfig",
    "ModelConfig",
    "NormStats",
    "PRESETS",
]

#: Version of :meth:`ModelConfig.to_dict`'s layout; bump on any incompatible change.
CONFIG_VERSION = 1
NUM_POS_JOINTS = 23
JOINT_DIM = NUM_POS_JOINTS * 3
NUM_ROT_JOINTS = 24
ROT_DIM = NUM_ROT_JOINTS * 6
IMU_DIM = 72
KPT_CHANNELS = 3


@dataclass(frozen=True)
class DenoiserConfig:
    """Size of one transformer-encoder denoiser (the paper's values are the defaults)."""

    latent_dim: int = 512
    """``D``: width of every token and of the timestep / condition embeddings."""
    num_layers: int = 8
    """Number of transformer-encoder layers."""
    num_heads: int = 4
    """Attention heads per layer; must divide ``latent_dim``."""
    ff_dim: int = 1024
    """Hidden width of each layer's feed-forward block."""
    dropout: float = 0.1
    """Dropout inside the encoder layers and after the positional encoding."""
    activation: Literal["gelu", "relu"] = "gelu"
    """Feed-forward non-linearity."""
    window: int = 60
    """``N``: the longest sequence, in frames, the denoiser accepts (the keypoint condition is
    always this many frames long)."""
    norm_first: bool = False
    """Pre-LayerNorm layers (plus a final LayerNorm) instead of the post-norm of the original
    transformer. The paper does not say; its MDM lineage is post-norm, so ``paper`` keeps that,
    while the smaller presets use pre-norm, which trains more stably in short CPU runs."""

    def __post_init__(self) -> None:
        for name, low, high in (("latent_dim", 2, 4096), ("num_layers", 1, 64), ("num_heads", 1, 64),
                                ("ff_dim", 1, 16384), ("window", 2, 1024)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high:
                raise ValueError(f"{name} must be an integer in [{low}, {high}], got {v!r}")
        if self.latent_dim % self.num_heads != 0:
            raise ValueError(f"num_heads {self.num_heads} must divide latent_dim {self.latent_dim}")
        if self.latent_dim % 2 != 0:
            raise ValueError(
                f"latent_dim must be even for sinusoidal embeddings, got {self.latent_dim}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.activation not in ("gelu", "relu"):
            raise ValueError(f"activation must be 'gelu' or 'relu', got {self.activation!r}")


#: Named sizes: ``paper`` is exactly the paper's network; ``small`` trains in about an hour on two
#: CPU cores and streams at stride 10 faster than real time; ``tiny`` is for tests.
PRESETS: dict[str, DenoiserConfig] = {
    "paper": DenoiserConfig(),
    "small": DenoiserConfig(latent_dim=256, num_layers=4, num_heads=4, ff_dim=512, norm_first=True),
    "tiny": DenoiserConfig(latent_dim=32, num_layers=2, num_heads=2, ff_dim=64, norm_first=True),
}

_STAT_SHAPES: dict[str, tuple[int, ...]] = {
    "imu": (IMU_DIM,),
    "kp": (NUM_KPTS, KPT_CHANNELS),
    "joints": (NUM_POS_JOINTS, 3),
    "rot6d": (NUM_ROT_JOINTS, 6),
}


@dataclass(frozen=True, eq=False)
class NormStats:
    """Per-feature mean and standard deviation of the inputs and targets (z-scoring).

    Computed on the training set and saved with the model; every tensor is float32.
    """

    imu_mean: Float[Tensor, " 72"]
    imu_std: Float[Tensor, " 72"]
    kp_mean: Float[Tensor, "kpts 3"]
    kp_std: Float[Tensor, "kpts 3"]
    joints_mean: Float[Tensor, "23 3"]
    """Root-frame joint positions, metres."""
    joints_std: Float[Tensor, "23 3"]
    rot6d_mean: Float[Tensor, "24 6"]
    """Root-frame 6D global rotations."""
    rot6d_std: Float[Tensor, "24 6"]

    def __post_init__(self) -> None:
        for f in fields(self):
            name = f.name.rsplit("_", 1)[0]
            value = getattr(self, f.name)
            if not isinstance(value, Tensor) or tuple(value.shape) != _STAT_SHAPES[name]:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(
                    f"{f.name} must be a tensor of shape {_STAT_SHAPES[name]}, got {got}"
                )
            if not torch.isfinite(value).all():
                raise ValueError(f"{f.name} has non-finite values")
            if f.name.endswith("_std") and not (value > 0).all():
                raise ValueError(f"{f.name} must be positive everywhere")

    @classmethod
    def identity(cls) -> NormStats:
        """Mean 0 and std 1 everywhere: normalisation does nothing."""
        kwargs: dict[str, Tensor] = {}
        for name, shape in _STAT_SHAPES.items():
            kwargs[f"{name}_mean"] = torch.zeros(shape)
            kwargs[f"{name}_std"] = torch.ones(shape)
        return cls(**kwargs)

    def to_dict(self) -> dict[str, list[Any]]:
        """Nested lists of floats, for JSON."""
        return {f.name: getattr(self, f.name).tolist() for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NormStats:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` on missing, extra or bad entries."""
        names = {f.name for f in fields(cls)}
        if set(data) != names:
            missing, unexpected = sorted(names - set(data)), sorted(set(data) - names)
            raise ValueError(f"stats: missing {missing}, unexpected {unexpected}")
        return cls(**{k: torch.tensor(v, dtype=torch.float32) for k, v in data.items()})

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, NormStats):
            return NotImplemented
        return all(torch.equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class ModelConfig:
    """Everything that rebuilds the two-stage model: both denoisers, diffusion, statistics."""

    jdm: DenoiserConfig = field(default_factory=DenoiserConfig)
    """Joint Diffusion Model: root-frame joint positions from IMU + keypoint condition."""
    pdm: DenoiserConfig = field(default_factory=DenoiserConfig)
    """Pose Diffusion Model: root-frame 6D global rotations from IMU + JDM joints."""
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    """Training timesteps and DDIM inference settings, shared by both denoisers."""
    window: int = 60
    """Frames per window; both denoisers must have this window."""
    cond_drop_prob: float = 0.1
    """Probability of dropping the keypoint condition per training window (the JDM then also
    serves IMU-only inference)."""
    stats: NormStats = field(default_factory=NormStats.identity)
    """Normalisation statistics of inputs and targets."""

    def __post_init__(self) -> None:
        if self.jdm.window != self.window or self.pdm.window != self.window:
            raise ValueError(
                f"window {self.window} differs from jdm.window {self.jdm.window} "
                f"or pdm.window {self.pdm.window}"
            )
        check_share("cond_drop_prob", self.cond_drop_prob)

    @classmethod
    def from_preset(
        cls,
        name: str,
        stats: NormStats | None = None,
        sampler: SamplerConfig | None = None,
    ) -> ModelConfig:
        """Both denoisers of preset ``name`` (``paper``, ``small`` or ``tiny``)."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
        den = PRESETS[name]
        return cls(
            jdm=den,
            pdm=den,
            sampler=sampler if sampler is not None else SamplerConfig(),
            window=den.window,
            stats=stats if stats is not None else NormStats.identity(),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with a ``version`` field."""
        return {
            "version": CONFIG_VERSION,
            "jdm": asdict(self.jdm),
            "pdm": asdict(self.pdm),
            "sampler": asdict(self.sampler),
            "window": self.window,
            "cond_drop_prob": self.cond_drop_prob,
            "stats": self.stats.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` naming what is wrong."""
        if not isinstance(data, dict):
            raise ValueError(f"model config must be a JSON object, got {type(data).__name__}")
        if data.get("version") != CONFIG_VERSION:
            raise ValueError(
                f"model config version {data.get('version')!r}, expected {CONFIG_VERSION}"
            )
        expected = {"version", "jdm", "pdm", "sampler", "window", "cond_drop_prob", "stats"}
        # "refine": capture settings that earlier checkpoints kept here; the checkpoint now
        # keeps them beside the model config (``capture_defaults``).
        if set(data) - {"refine"} != expected:
            raise ValueError(
                f"model config: missing {sorted(expected - set(data))}, "
                f"unexpected {sorted(set(data) - expected - {'refine'})}"
            )
        try:
            return cls(
                jdm=DenoiserConfig(**data["jdm"]),
                pdm=DenoiserConfig(**data["pdm"]),
                sampler=SamplerConfig(**data["sampler"]),
                window=int(data["window"]),
                cond_drop_prob=float(data["cond_drop_prob"]),
                stats=NormStats.from_dict(data["stats"]),
            )
        except TypeError as err:
            raise ValueError(f"model config: {err}") from err

    def to_json(self) -> str:
        """:meth:`to_dict` as indented JSON text."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> ModelConfig:
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))
