"""Typed configuration of the comparison methods and ablations (the paper's Tables 1, 2 and 3).

One :class:`BaselineConfig` rebuilds any of them; it is what ``config.json`` of a baseline
checkpoint holds under ``"model"`` (see :mod:`diffcap.models.baselines.checkpoint`). Every network
of a method has the same size (``net``, one of :data:`~diffcap.models.config.PRESETS`), the
same window and the same normalisation statistics as DiffCap, so that the methods differ only
where the paper says they do.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

from diffcap.diffusion.ddim import SamplerConfig
from diffcap.errors import check_share
from diffcap.models.config import PRESETS, DenoiserConfig, NormStats

__all__ = [
    "BASELINE_CONFIG_VERSION",
    "BASELINE_METHODS",
    "DIFFUSION_METHODS",
    "LIVE_THRESHOLDS",
    "METHOD_NAMES",
    "OFFLINE_THRESHOLDS",
    "TRAINABLE_METHODS",
    "TWO_STAGE_METHODS",
    "BaselineConfig",
]

#: Version of :meth:`BaselineConfig.to_dict`'s layout; bump on any incompatible change.
BASELINE_CONFIG_VERSION = 1

#: Every method that is not DiffCap itself, by the name the command line and tables use.
BASELINE_METHODS = (
    "imu-only",
    "vision-only",
    "robustcap-style",
    "no-diffusion",
    "one-stage",
    "both-as-condition",
    "both-as-sequence",
)
#: Every selectable method: DiffCap, DiffCap with its keypoint condition dropped, and the baselines.
METHOD_NAMES = ("diffcap", "diffcap-no-camera", *BASELINE_METHODS)
#: Methods with weights of their own to train (``diffcap-no-camera`` runs ``diffcap``'s model).
TRAINABLE_METHODS = tuple(m for m in METHOD_NAMES if m != "diffcap-no-camera")
#: Methods with a JDM-like first stage and DiffCap's PDM-like second stage.
TWO_STAGE_METHODS = ("no-diffusion", "both-as-condition", "both-as-sequence")
#: Methods sampled with DDIM (x0-prediction, MSE training, DiffCap's schedule).
DIFFUSION_METHODS = ("one-stage", "both-as-condition", "both-as-sequence")

#: RobustCap's pose switch on the mean keypoint confidence ``c`` (the fusion DiffCap replaces):
#: inertial only below the first value, visual only from the second, linear blend between.
OFFLINE_THRESHOLDS = (0.7, 0.8)
#: The live demo's stricter switch.
LIVE_THRESHOLDS = (0.85, 0.9)


@dataclass(frozen=True)
class BaselineConfig:
    """Everything that rebuilds one comparison method: its name, network size, statistics."""

    method: str
    """One of :data:`BASELINE_METHODS`."""
    net: DenoiserConfig = field(default_factory=DenoiserConfig)
    """Size of every transformer of the method (regressor, branch or denoiser)."""
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    """Diffusion schedule and DDIM settings (diffusion ablations); ``no-diffusion`` feeds its
    networks the fixed level ``num_train_timesteps - 1``."""
    window: int = 60
    """Frames per window; must equal ``net.window``."""
    cond_drop_prob: float = 0.1
    """Probability of dropping the keypoints of a training window, as DiffCap does (JDM-like
    networks of the ablations only; the regressors always see what they are given)."""
    inertial_below: float = OFFLINE_THRESHOLDS[0]
    """``robustcap-style``: mean keypoint confidence below which only the inertial branch is used."""
    visual_from: float = OFFLINE_THRESHOLDS[1]
    """``robustcap-style``: mean keypoint confidence from which only the visual branch is used."""
    stats: NormStats = field(default_factory=NormStats.identity)
    """Normalisation statistics of inputs and targets (the training set's, as for DiffCap)."""

    def __post_init__(self) -> None:
        if self.method not in BASELINE_METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose from {BASELINE_METHODS}")
        if self.net.window != self.window:
            raise ValueError(f"window {self.window} differs from net.window {self.net.window}")
        check_share("cond_drop_prob", self.cond_drop_prob)
        if not 0.0 <= self.inertial_below < self.visual_from <= 1.0:
            raise ValueError(
                "need 0 <= inertial_below < visual_from <= 1, got "
                f"{self.inertial_below} and {self.visual_from}"
            )

    @property
    def regress_t(self) -> int:
        """The fixed noise level ``no-diffusion`` passes its networks (with an all-zero ``x_t``)."""
        return self.sampler.num_train_timesteps - 1

    @classmethod
    def from_preset(
        cls,
        method: str,
        preset: str,
        stats: NormStats | None = None,
        sampler: SamplerConfig | None = None,
    ) -> BaselineConfig:
        """``method`` with every network of preset ``preset`` (``paper``, ``small`` or ``tiny``)."""
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
        net = PRESETS[preset]
        return cls(
            method=method,
            net=net,
            sampler=sampler if sampler is not None else SamplerConfig(),
            window=net.window,
            stats=stats if stats is not None else NormStats.identity(),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with a ``version`` field."""
        return {
            "version": BASELINE_CONFIG_VERSION,
            "method": self.method,
            "net": asdict(self.net),
            "sampler": asdict(self.sampler),
            "window": self.window,
            "cond_drop_prob": self.cond_drop_prob,
            "inertial_below": self.inertial_below,
            "visual_from": self.visual_from,
            "stats": self.stats.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BaselineConfig:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` naming what is wrong."""
        if not isinstance(data, dict):
            raise ValueError(f"baseline config must be a JSON object, got {type(data).__name__}")
        if data.get("version") != BASELINE_CONFIG_VERSION:
            raise ValueError(
                f"baseline config version {data.get('version')!r}, expected {BASELINE_CONFIG_VERSION}"
            )
        expected = set(cls(method=BASELINE_METHODS[0]).to_dict())
        if set(data) != expected:
            raise ValueError(
                f"baseline config: missing {sorted(expected - set(data))}, "
                f"unexpected {sorted(set(data) - expected)}"
            )
        try:
            return cls(
                method=str(data["method"]),
                net=DenoiserConfig(**data["net"]),
                sampler=SamplerConfig(**data["sampler"]),
                window=int(data["window"]),
                cond_drop_prob=float(data["cond_drop_prob"]),
                inertial_below=float(data["inertial_below"]),
                visual_from=float(data["visual_from"]),
                stats=NormStats.from_dict(data["stats"]),
            )
        except TypeError as err:
            raise ValueError(f"baseline config: {err}") from err

    def to_json(self) -> str:
        """:meth:`to_dict` as indented JSON text."""
        return json.dumps(self.to_dict(), indent=2)
