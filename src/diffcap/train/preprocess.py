"""Dataset folder -> training shards, in parallel, resumable, with progress and throughput.

One shard per source sequence (``<stem>.npz``, or ``<stem>_<n>.npz``), holding ``variants``
synthetic captures of it (each its own camera and capture condition), as model features.
With ``mirror`` each sequence also gets ``<stem>_mirror.npz``: its left/right mirror image
(:meth:`~diffcap.body.motion.MotionSequence.mirrored`), captured afresh, which doubles the
kinds of motion and removes the sources' handedness.
A shard that exists is skipped (resume); a shard is written atomically; a bad source file is
reported by name and reason in ``errors.txt`` and the rest carry on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import multiprocessing as mp
import sys
import tarfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from diffcap.atomic import save_npz_atomic
from diffcap.body.shapes import reshaped
from diffcap.data.features import recording_features
from diffcap.data.synthesize import sequence_seed, synthesize_recording
from diffcap.errors import InputError
from diffcap.io.bvh_motion import TwistReference
from diffcap.io.formats import FORMATS, list_sources, load_sequences
from diffcap.sensors.imu import ImuNoiseModel

#: Condition mix of the training data: mostly a camera that sees, plus the failure cases.
DEFAULT_MIX = (("clean", 0.4), ("noisy", 0.15), ("occluded", 0.25), ("out-of-view", 0.2))


@dataclass(frozen=True)
class PreprocessConfig:
    data: str
    """Dataset folder (searched recursively) or archive (.tar.xz/.tar.gz/.zip, unpacked into
    OUT/_source)."""
    format: Literal[FORMATS]  # type: ignore[valid-type]
    """The dataset format of the source files."""
    out: str
    """Shard folder (existing shards are kept: resume)."""
    variants: int = 2
    """Synthetic captures per sequence, each its own camera and capture condition."""
    seed: int = 0
    """Seed of the captures (each sequence its own: :func:`~diffcap.data.synthesize.sequence_seed`)."""
    workers: int = 2
    """Parallel processes."""
    imu_noise: bool = True
    """Apply the IMU sensor noise model (False: ideal IMUs)."""
    smpl: str | None = None
    """The user's SMPL model file (.npz or .pkl): mesh-vertex sensor sites for SMPL datasets."""
    joint_map: str | None = None
    """JSON joint map for a BVH skeleton that no built-in map fits."""
    twist_reference: TwistReference | None = None
    """BVH retargeting bone-twist rule: "rest" (the default: per rig, clip-independent, what the
    shipped model was trained with) or "frame0" (the legacy rule of the models of sessions 1-6);
    see :func:`diffcap.io.bvh_motion.load_bvh`."""
    mirror: bool = False
    """Also write each sequence's left/right mirror image as ``<stem>_mirror.npz`` (its own
    cameras and conditions): augmentation, a new motion on the mirrored skeleton."""
    shapes: int = 0
    """Also write each sequence (and each mirror image) on this many generated bodies as
    ``<stem>_shape<k>.npz``, k = 1..N: the rig's limbs and torso re-proportioned by seeded draws
    (:func:`diffcap.body.shapes.reshaped`, seeded by the stem and k), the same local rotations,
    its own cameras and conditions: more people than the sources hold (docs/data.md)."""
    shape_stature_sd: float = 0.0
    """With ``shapes``: the log-normal sd of each generated body's overall size too (0: the
    rig's size; the proportions change either way)."""

    def __post_init__(self) -> None:
        if isinstance(self.shapes, bool) or not isinstance(self.shapes, int) or self.shapes < 0:
            raise ValueError(f"shapes must be a whole number >= 0, got {self.shapes!r}")
        sd = self.shape_stature_sd
        if isinstance(sd, bool) or not isinstance(sd, (int, float)) or not 0.0 <= sd <= 0.1:
            raise ValueError(f"shape_stature_sd must be a number in [0, 0.1] (the draw is clipped at "
                             f"+-15 %), got {sd!r}")
        if sd and not self.shapes:
            raise ValueError("shape_stature_sd applies with shapes only")


ARCHIVES = (".tar.xz", ".tar.gz", ".tgz", ".tar.bz2", ".tar", ".zip")


def is_archive(path: Path) -> bool:
    return path.is_file() and any(path.name.lower().endswith(a) for a in ARCHIVES)


def unpack(archive: Path, dest: Path) -> Path:
    """Extract ``archive`` into ``dest`` once (a marker file makes reruns skip it)."""
    marker = dest / ".unpacked"
    if marker.exists():
        return dest
    dest.mkdir(parents=True, exist_ok=True)
    print(f"unpacking {archive} -> {dest}", flush=True)
    try:
        if archive.name.lower().endswith(".zip"):
            with zipfile.ZipFile(archive) as z:
                z.extractall(dest)
        else:
            with tarfile.open(archive) as t:
                t.extractall(dest, filter="data")
    except (tarfile.TarError, zipfile.BadZipFile, EOFError, OSError) as e:
        raise InputError(archive, f"cannot unpack archive: {e}") from None
    marker.write_text(str(archive))
    return dest


def _pick_condition(rng: np.random.Generator) -> str:
    names, p = zip(*DEFAULT_MIX, strict=True)
    return str(rng.choice(names, p=np.array(p) / sum(p)))


def process_file(cfg: PreprocessConfig, path: Path) -> tuple[str, int, str | None]:
    """Returns (source, frames written, error or None)."""
    torch.set_num_threads(1)
    out = Path(cfg.out)
    frames = 0
    try:
        smpl = smpl_model(cfg.smpl)
        for stem, seq in _with_augments(
            load_sequences(path, cfg.format, smpl, cfg.joint_map, cfg.twist_reference), cfg.mirror,
            cfg.shapes, cfg.shape_stature_sd,
        ):
            dest = out / f"{stem}.npz"
            if dest.exists():
                continue
            file_seed = sequence_seed(stem, cfg.seed)
            rng = np.random.default_rng(file_seed)
            arrays: dict[str, np.ndarray] = {}
            conds = []
            for v in range(cfg.variants):
                cond = _pick_condition(rng)
                noise = ImuNoiseModel() if cfg.imu_noise else None
                rec = synthesize_recording(seq, cond, seed=file_seed * 31 + v, imu_noise=noise, smpl=smpl)
                f = recording_features(rec)
                arrays[f"imu_{v}"] = f.imu.numpy()
                arrays[f"kp_{v}"] = f.kp.numpy()
                conds.append(cond)
                if v == 0:
                    arrays["joints_root"] = f.joints_root.numpy()
                    arrays["rot6d_root"] = f.rot6d_root.numpy()
                    arrays["gt_local_rot"] = rec.gt_local_rot
                    arrays["rest_offsets"] = rec.rest_offsets
            meta = {"source": str(path), "name": stem, "conditions": conds, "frames": len(seq)}
            if "reshaped" in seq.meta:  # the generated body's draw (diffcap.body.shapes.reshaped)
                meta["reshaped"] = {"seed": seq.meta["reshaped"], "stature_sd": cfg.shape_stature_sd}
            arrays["meta"] = np.array(json.dumps(meta))
            save_npz_atomic(dest, arrays, compressed=False)
            frames += len(seq) * cfg.variants
    except (InputError, ValueError, KeyError, OSError) as e:
        return str(path), frames, str(e) if isinstance(e, InputError) else f"{path}: {e}"
    return str(path), frames, None


def _with_augments(sequences, mirror: bool, shapes: int = 0, stature_sd: float = 0.0):
    """The (stem, sequence) pairs, each followed by its generated bodies (:func:`_with_shapes`),
    then its mirror image and the image's when ``mirror`` (the image made only once the
    original's shards are written)."""
    for stem, seq in sequences:
        yield from _with_shapes(stem, seq, shapes, stature_sd)
        if mirror:
            yield from _with_shapes(f"{stem}_mirror", seq.mirrored(), shapes, stature_sd)


def _with_shapes(name: str, seq, shapes: int, stature_sd: float):
    """``(name, seq)`` and its ``shapes`` generated bodies ``<name>_shape<k>``, k = 1..N (none for
    a real IMU recording: its sensors belong to its own body)."""
    yield name, seq
    if seq.meta.get("real_imu") is None:
        for k in range(1, shapes + 1):
            yield f"{name}_shape{k}", reshaped(seq, sequence_seed(name, k), stature_sd)


@functools.lru_cache(maxsize=2)
def smpl_model(path: str | None):
    if path is None:
        return None
    from diffcap.body.smpl import SmplModel

    return SmplModel.load(path)


def _work(args):
    return process_file(*args)


def preprocess(cfg: PreprocessConfig) -> dict:
    """Run over every source file; returns a summary with the frames-per-second figure."""
    data = Path(cfg.data)
    if is_archive(data):
        data = unpack(data, Path(cfg.out) / "_source")
        cfg = dataclasses.replace(cfg, data=str(data))
    sources = list_sources(cfg.data, cfg.format)
    if not sources:
        raise InputError(cfg.data, f"no {cfg.format} files found")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    frames, errors = 0, []
    jobs = [(cfg, p) for p in sources]
    bar = tqdm(total=len(jobs), unit="file", desc="preprocess", dynamic_ncols=True)
    with contextlib.ExitStack() as stack:
        if cfg.workers > 1:
            pool = stack.enter_context(mp.get_context("spawn").Pool(cfg.workers))
            results = pool.imap_unordered(_work, jobs, chunksize=4)
        else:
            results = map(_work, jobs)
        for _src, n, err in results:
            frames += n
            if err:
                errors.append(err)
                tqdm.write(f"skipped {err}", file=sys.stderr)
            bar.update(1)
            bar.set_postfix(fps=f"{frames / (time.perf_counter() - t0):.0f}")
    bar.close()
    dt = time.perf_counter() - t0
    if errors:
        (out / "errors.txt").write_text("\n".join(errors) + "\n")
    summary = {"files": len(sources), "errors": len(errors), "frames_written": frames,
               "seconds": round(dt, 1), "frames_per_second": round(frames / max(dt, 1e-9), 1)}
    (out / "preprocess.json").write_text(json.dumps(summary, indent=2))
    return summary
