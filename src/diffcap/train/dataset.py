"""Training windows drawn from preprocessed shards (see :mod:`diffcap.train.preprocess`)."""

from __future__ import annotations

import contextlib
import json
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from diffcap.errors import InputError, check_share
from diffcap.models.config import NormStats
from diffcap.sensors.conditions import check_condition_names
from diffcap.train.rest_directions import RigSample, capture_entry, check_rest_offsets, dataset_sums


@dataclass
class WindowBatch:
    imu: torch.Tensor  # (B, N, 72)
    kp: torch.Tensor  # (B, N, 33, 3)
    joints_root: torch.Tensor  # (B, N, 23, 3) metres, pelvis frame
    rot6d_root: torch.Tensor  # (B, N, 24, 6)
    anchored: torch.Tensor | None = None  # (B,) bool: the window's shard matches ``anchor`` (None: no anchor)


@contextlib.contextmanager
def _shard_errors(path: Path):
    """A shard missing a key or holding foreign data is one InputError naming it."""
    try:
        yield
    except InputError:
        raise
    except (KeyError, ValueError, TypeError, IndexError, json.JSONDecodeError, zipfile.BadZipFile) as e:
        raise InputError(path, f"not a shard of diffcap preprocess ({type(e).__name__}: {e})"[:300]) from None


#: The sensors ``imu_dropout`` may take out (all but the pelvis, index 5, which every other
#: feature is relative to), and per sensor the (72,) mask that keeps the other features: the
#: 6 orientations (9 values each), then the 6 accelerations (3 each), as ``normalize_imu``.
_LIMB_SENSORS = range(5)
_KEEP = torch.ones(len(_LIMB_SENSORS), 72)
for _s in _LIMB_SENSORS:
    _KEEP[_s, 9 * _s : 9 * _s + 9] = 0.0
    _KEEP[_s, 54 + 3 * _s : 54 + 3 * _s + 3] = 0.0


class ShardDataset:
    """All shards of a folder held in memory as concatenated per-frame arrays.

    ``exclude`` is a regular expression on shard names: matching sequences are held out (for
    example ``"_youthful_"`` holds out one Bandai-Namco style). ``conditions`` keeps only the
    synthesised variants whose capture condition (``meta["conditions"]``, written by
    :func:`diffcap.train.preprocess.process_file`) is one of these names, e.g.
    ``("clean", "occluded", "out-of-view")`` to train without the ``noisy`` variants.
    ``oversample`` (a regular expression on shard names) draws the windows of matching shards
    ``oversample_times`` times as often as the others, e.g. the smaller sources of a mix.
    ``reverse`` is the share of windows :meth:`sample` draws backwards in time (the clip played
    in reverse: walking forwards becomes walking backwards, a left turn a right one reversed).
    Every feature of a frame is a function of that frame alone, and the free accelerations are
    a central second difference, unchanged when time runs the other way
    (:func:`diffcap.sensors.imu.finite_difference_acceleration`), so a reversed window is exactly
    what the reversed motion would have been synthesised as; only the detector model's clock
    offset changes sign (the video then runs ahead of the IMUs instead of behind).
    ``imu_dropout`` is the share of windows in which one of the five non-pelvis sensors, drawn
    at random, is missing for the whole window: its 9 orientation and 3 acceleration features
    zero, exactly what :func:`~diffcap.sensors.normalize.normalize_imu` gives an invalid sensor.
    ``anchor`` (a regular expression on shard names; "" matches every shard) marks the windows
    :meth:`sample` reports as ``anchored`` (``TrainConfig.anchor``); None: no window is marked
    and ``anchored`` is None.
    """

    def __init__(self, folder: str | Path, window: int = 60, exclude: str | None = None,
                 include: str | None = None, conditions: tuple[str, ...] | None = None,
                 oversample: str | None = None, oversample_times: int = 1, reverse: float = 0.0,
                 imu_dropout: float = 0.0, anchor: str | None = None):
        folder = Path(folder)
        self.reverse = check_share("reverse", reverse)
        self.imu_dropout = check_share("imu_dropout", imu_dropout)
        if conditions is not None:
            conditions = check_condition_names(conditions)
        if oversample_times < 1:
            raise ValueError(f"oversample_times must be at least 1, not {oversample_times}")
        files = sorted(folder.glob("*.npz"))
        if exclude:
            files = [f for f in files if not re.search(exclude, f.stem)]
        if include:
            files = [f for f in files if re.search(include, f.stem)]
        if not files:
            raise InputError(folder, "no shards (*.npz) left to train on")
        imu, kp, joints, rot, starts, marked = [], [], [], [], [], []
        offset = 0
        self.names: list[str] = []
        self.rigs: list[RigSample] = []
        """Each trained-on shard's source, rest offsets and frames (shards that carry offsets)."""
        for f in files:
            try:
                z = np.load(f)
                z.files  # noqa: B018  (a bare .npy under an .npz name has none)
            except (OSError, ValueError, AttributeError, EOFError, zipfile.BadZipFile) as e:
                raise InputError(f, f"not a readable shard ({type(e).__name__}: {e})"[:300]) from None
            reps = oversample_times if oversample and re.search(oversample, f.stem) else 1
            mark = anchor is not None and re.search(anchor, f.stem) is not None
            with z, _shard_errors(f):
                n = z["joints_root"].shape[0]
                if n < window:
                    continue
                meta = json.loads(str(z["meta"]))
                variants = sorted(int(k.split("_")[1]) for k in z.files if k.startswith("imu_"))
                if conditions is not None:
                    names = meta.get("conditions")
                    if not isinstance(names, list) or variants != list(range(len(names))):
                        raise InputError(f, "shard meta lacks one condition per variant; "
                                         "cannot filter by --conditions")
                    variants = [v for v in variants if names[v] in conditions]
                for v in variants:
                    parts = {"imu": z[f"imu_{v}"], "kp": z[f"kp_{v}"], "joints_root": z["joints_root"],
                             "rot6d_root": z["rot6d_root"]}
                    for key, a in parts.items():
                        if a.shape[0] != n or not np.isfinite(a).all():
                            raise InputError(f, f"'{key}' of variant {v}: {a.shape[0]} frames for {n}, "
                                             "or not finite")
                    imu.append(parts["imu"])
                    kp.append(parts["kp"])
                    joints.append(parts["joints_root"])
                    rot.append(parts["rot6d_root"])
                    starts.append(np.tile(np.arange(offset, offset + n - window + 1), reps))
                    marked.append(np.full(n, mark))
                    offset += n
                if variants:
                    self.names.append(meta["name"])
                    if "rest_offsets" in z.files:
                        off = z["rest_offsets"]
                        if (problem := check_rest_offsets(off)) is not None:
                            raise InputError(f, f"'rest_offsets' {problem}")
                        self.rigs.append((meta.get("source"), off, n))
        if not starts:
            what = f" in conditions {list(conditions)}" if conditions is not None else ""
            raise InputError(folder, f"no shard has a full window of {window} frames{what}")
        self.window = window
        self.imu = torch.from_numpy(np.concatenate(imu)).float()
        self.kp = torch.from_numpy(np.concatenate(kp)).float()
        self.joints = torch.from_numpy(np.concatenate(joints)).float()
        self.rot6d = torch.from_numpy(np.concatenate(rot)).float()
        self.starts = torch.from_numpy(np.concatenate(starts))
        self.anchored = torch.from_numpy(np.concatenate(marked)) if anchor is not None else None
        """Per frame: its shard matches ``anchor`` (None: no anchor)."""

    @property
    def frames(self) -> int:
        return int(self.imu.shape[0])

    def sample(self, batch: int, generator: torch.Generator) -> WindowBatch:
        k = torch.randint(len(self.starts), (batch,), generator=generator)
        idx = self.starts[k][:, None] + torch.arange(self.window)[None]
        if self.reverse > 0.0:  # drawn only then, so runs without it keep their batches
            back = torch.rand(batch, generator=generator) < self.reverse
            idx = torch.where(back[:, None], idx.flip(1), idx)
        imu = self.imu[idx]
        if self.imu_dropout > 0.0:  # drawn only then, as the reversal
            lost = torch.rand(batch, generator=generator) < self.imu_dropout
            which = torch.randint(len(_LIMB_SENSORS), (batch,), generator=generator)
            imu[lost] = imu[lost] * _KEEP[which[lost]][:, None]
        anchored = None if self.anchored is None else self.anchored[idx[:, 0]]
        return WindowBatch(imu, self.kp[idx], self.joints[idx], self.rot6d[idx], anchored)

    def rest_directions(self, exclude: str | None = None) -> dict | None:
        """The ``capture`` block entries of the training rigs' rest directions and mean bone
        lengths (:func:`diffcap.train.rest_directions.capture_entry`; ``exclude`` is recorded with them),
        None where no shard carries rest offsets."""
        return capture_entry(dataset_sums(self.rigs), exclude) if self.rigs else None

    def stats(self) -> NormStats:
        """Mean / std of inputs and targets (std floored so constant features stay finite)."""

        def ms(x: torch.Tensor, floor: float) -> tuple[torch.Tensor, torch.Tensor]:
            x = x.double()
            return x.mean(0).float(), x.std(0).clamp_min(floor).float()

        im, isd = ms(self.imu, 1e-2)
        km, ksd = ms(self.kp, 1e-2)
        jm, jsd = ms(self.joints, 1e-3)
        rm, rsd = ms(self.rot6d, 1e-2)
        return NormStats(im, isd, km, ksd, jm, jsd, rm, rsd)
