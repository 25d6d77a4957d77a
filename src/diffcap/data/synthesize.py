"""MotionSequence -> Recording: virtual IMUs and a camera's 2D keypoints under a capture condition.

:func:`synthesize_recording` synthesises one motion; :func:`synthesize_sources` every motion of a
dataset file or folder (``diffcap synth``, ``diffcap eval --data``), each sequence with its own
camera and noise (:func:`sequence_seed`, the rule preprocessing and training follow too).
"""

from __future__ import annotations

import json
import sys
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from diffcap.body.motion import MotionSequence
from diffcap.body.smpl import IMU_VERTEX_IDS, MEDIAPIPE33_VERTEX_IDS, SmplModel
from diffcap.data.recording import Recording
from diffcap.errors import InputError
from diffcap.indices import NUM_JOINTS
from diffcap.io.bvh_motion import TwistReference
from diffcap.io.formats import FORMATS, list_sources, load_sequences
from diffcap.sensors.camera import Camera, place_camera_looking_at
from diffcap.sensors.conditions import detect, get_condition
from diffcap.sensors.detector import calibrated_camera
from diffcap.sensors.imu import ImuNoiseModel, synthesize_imu
from diffcap.sensors.keypoints import landmarks_from_body


def mesh_sites(smpl: SmplModel, seq: MotionSequence) -> tuple[torch.Tensor, torch.Tensor]:
    """World positions (metres) of the six IMU vertices (N, 6, 3) and 33 keypoint vertices (N, 33, 3)."""
    ids = list(IMU_VERTEX_IDS) + list(MEDIAPIPE33_VERTEX_IDS)
    _, verts = smpl.forward(seq.local_rot, seq.betas, vertex_ids=ids, pelvis=seq.trans)
    return verts[:, : len(IMU_VERTEX_IDS)], verts[:, len(IMU_VERTEX_IDS) :]


def synthesize_recording(
    seq: MotionSequence,
    condition: str = "clean",
    seed: int = 0,
    camera: Camera | None = None,
    imu_noise: ImuNoiseModel | None = None,
    smpl: SmplModel | None = None,
) -> Recording:
    """Synthesise a Recording (with ground truth) of ``seq`` as seen by six IMUs and one camera.

    With an SMPL model (and a motion from an SMPL dataset), IMUs sit on the lab's mesh vertices
    and keypoints come from mesh vertices; otherwise both use bone-fixed offsets. A motion that
    carries real IMU streams (TotalCapture, ``meta["real_imu"]``) keeps them instead of virtual ones.
    ``camera`` (else a random one) is the true camera; under every condition but ``oracle`` the
    Recording stores it as a calibration leaves it (``K`` / ``cam_R`` / ``cam_t`` slightly off)
    and the video runs a clock offset behind or ahead of the IMUs (``meta["detector"]``).
    """
    if abs(seq.fps - 60.0) > 1e-6:
        seq = seq.resample(60.0)
    gen = torch.Generator().manual_seed(seed)
    glob, joints = seq.fk()
    meta = dict(seq.meta)
    real = meta.pop("real_imu", None)
    imu_sites = kp_sites = None
    placement = "bone-offsets"
    if smpl is not None and seq.betas is not None:
        imu_sites, kp_sites = mesh_sites(smpl, seq)
        placement = "smpl-vertices"
    if real is not None:
        ori, acc = real.ori.float(), real.acc.float()
        placement = "real-imu"
    else:
        ori, acc = synthesize_imu(glob, joints, seq.fps, site_positions=imu_sites)
    valid = torch.ones(ori.shape[:2], dtype=torch.bool)
    if imu_noise is not None and real is None:
        ori, acc, valid = imu_noise.apply(ori, acc, seq.fps, gen)
    cond = get_condition(condition)
    cam = camera or place_camera_looking_at(joints, gen, keep_in_view=cond.out_of_view is None)
    landmarks = landmarks_from_body(glob, joints, vertex_positions=kp_sites)
    kp2d, draw = detect(landmarks, cam, cond, gen)
    stored = cam if draw is None else calibrated_camera(cam, draw)
    meta.update(condition=condition, seed=seed, name=seq.name, sensor_placement=placement,
                imu_noise=None if imu_noise is None else repr(imu_noise),
                detector={"model": "oracle"} if draw is None else draw.summary())
    json.dumps(meta)  # meta must be JSON; fail here rather than on save
    return Recording(
        imu_ori=ori.numpy().astype(np.float32),
        imu_acc=acc.numpy().astype(np.float32),
        imu_valid=valid.numpy(),
        kp2d=kp2d.numpy().astype(np.float32),
        K=stored.K.numpy().astype(np.float32),
        image_size=np.array([stored.width, stored.height], dtype=np.int64),
        cam_R=stored.R.numpy().astype(np.float32),
        cam_t=stored.t.numpy().astype(np.float32),
        fps=float(seq.fps),
        gt_local_rot=seq.local_rot.numpy().astype(np.float32),
        gt_trans=seq.trans.numpy().astype(np.float32),
        gt_joints=joints.numpy().astype(np.float32),
        rest_offsets=seq.skeleton.offsets.numpy().astype(np.float32),
        joint_valid=seq.joint_valid.numpy().astype(bool).reshape(NUM_JOINTS),
        meta=meta,
    )


def sequence_seed(stem: str, seed: int) -> int:
    """The seed of sequence ``stem``'s synthetic capture (its camera, noise and condition mix)
    under the run seed ``seed``: a different camera for each sequence, the same on every run."""
    return zlib.crc32(stem.encode()) ^ seed


@dataclass(frozen=True)
class SynthConfig:
    """Motion capture data synthesised into Recordings with ground truth."""

    data: str
    """A source file or a folder (searched recursively)."""
    format: Literal[FORMATS]  # type: ignore[valid-type]
    """The dataset format of the source files."""
    condition: str = "clean"
    """Capture condition: oracle | clean | noisy[:sigma] | occluded | out-of-view |
    wrong-person[:fraction] | swap-legs[:fraction] (``docs/detector.md``)."""
    seed: int = 0
    """Seed of camera placement and noise (each sequence its own: :func:`sequence_seed`)."""
    imu_noise: bool = False
    """Apply the IMU sensor noise model."""
    twist_reference: TwistReference | None = None
    """BVH bone-twist rule (default rest: per rig, as the shipped model; frame0: the legacy rule)."""
    smpl: str | None = None
    """Your SMPL model file (.npz/.pkl) for SMPL datasets: IMUs and keypoints on its mesh."""
    joint_map: str | None = None
    """JSON map SMPL joint -> BVH joint, for a BVH skeleton no built-in map fits (see README)."""
    out: str | None = None
    """Output folder of ``diffcap synth``: one <stem>.npz per sequence."""

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise ValueError(f"format must be one of {list(FORMATS)}, got {self.format!r}")
        get_condition(self.condition)


def synthesize_sources(
    cfg: SynthConfig, on_error: Callable[[InputError], None] | None = None
) -> Iterator[tuple[str, Recording]]:
    """(stem, Recording) of every sequence of ``cfg.data``; a bad source file raises its
    InputError, or is passed to ``on_error`` and skipped."""
    smpl = SmplModel.load(cfg.smpl) if cfg.smpl else None
    noise = ImuNoiseModel() if cfg.imu_noise else None
    for path in list_sources(cfg.data, cfg.format):
        try:
            for stem, seq in load_sequences(path, cfg.format, smpl, cfg.joint_map, cfg.twist_reference):
                seed = sequence_seed(stem, cfg.seed)
                rec = synthesize_recording(seq, cfg.condition, seed=seed, imu_noise=noise, smpl=smpl)
                rec.meta.update(seed=cfg.seed, sequence_seed=seed)
                rec.validate(path)  # impossible values are the source file's fault: name it
                yield stem, rec
        except InputError as e:
            if on_error is None:
                raise
            on_error(e)


def synthesize_folder(cfg: SynthConfig) -> tuple[int, int]:
    """Write each sequence of ``cfg.data`` as ``cfg.out/<stem>.npz`` (bad files reported and
    skipped, the good ones all written); returns how many were written and how many skipped."""
    if cfg.out is None:
        raise InputError("synth", "no output folder")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    bad: list[InputError] = []

    def skip(e: InputError) -> None:
        bad.append(e)
        print(f"skipped {e}", file=sys.stderr)

    n = 0
    for stem, rec in synthesize_sources(cfg, on_error=skip):
        rec.save(out / f"{stem}.npz")
        n += 1
        print(f"{out / (stem + '.npz')}: {rec.num_frames} frames, {cfg.condition}")
    print(f"wrote {n} recording(s) to {out}" + (f", {len(bad)} file(s) skipped" if bad else ""))
    return n, len(bad)
