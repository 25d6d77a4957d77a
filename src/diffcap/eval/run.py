"""``diffcap eval``: metrics per sequence and their frame-weighted means."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import torch
from tqdm import tqdm

from diffcap.body.skeleton import forward_kinematics
from diffcap.data.features import has_camera
from diffcap.data.recording import Recording
from diffcap.errors import InputError
from diffcap.eval.metrics import own_skeleton_metrics, pose_metrics, translation_metrics
from diffcap.inference.body_estimate import body_summary
from diffcap.inference.pipeline import Pipeline


def iter_recordings(
    inputs: str | Path, on_error: Callable[[InputError], None] | None = None
) -> Iterator[tuple[str, Recording]]:
    """(stem, Recording) of a file or of every ``*.npz`` below a folder; a bad file raises its
    InputError, or is passed to ``on_error`` and skipped."""
    p = Path(inputs)
    files = sorted(p.rglob("*.npz")) if p.is_dir() else [p]
    if not files:
        raise InputError(p, "no Recordings (*.npz) found")
    for f in files:
        try:
            rec = Recording.load(f)
        except InputError as e:
            if on_error is None:
                raise
            on_error(e)
            continue
        yield f.stem, rec


def iter_synthesized(
    data: str, fmt: str, condition: str, seed: int = 0, imu_noise: bool = False,
    twist_reference: str | None = None,
) -> Iterator[tuple[str, Recording]]:
    from diffcap.data.synthesize import sequence_seed, synthesize_recording
    from diffcap.io.formats import list_sources, load_sequences
    from diffcap.sensors.imu import ImuNoiseModel

    for path in list_sources(data, fmt):
        for stem, seq in load_sequences(path, fmt, twist_reference=twist_reference):
            # Each sequence its own camera and noise, as preprocessing does.
            noise = ImuNoiseModel() if imu_noise else None
            yield stem, synthesize_recording(seq, condition, seed=sequence_seed(stem, seed),
                                             imu_noise=noise)


def evaluate(
    pipeline: Pipeline,
    recordings: Iterable[tuple[str, Recording]],
    *,
    progress: bool = True,
    on_error: Callable[[InputError], None] | None = None,
) -> dict:
    """Capture each Recording with ``pipeline`` and score it against its ground truth (FK with
    the subject's true bones, whatever body the capture was built on). A Recording that cannot
    be scored raises its InputError, or is passed to ``on_error`` and left out of the means."""
    per_seq = []
    method = pipeline.config.method
    applied = None
    for name, rec in tqdm(recordings, desc=f"eval {method}", disable=not progress, unit="seq"):
        try:
            if not rec.has_ground_truth or rec.rest_offsets is None:
                raise InputError(name, "evaluation needs ground truth (gt_local_rot, gt_trans, rest_offsets)")
            cap = pipeline.capture(rec, where=name)
        except InputError as e:
            if on_error is None:
                raise
            on_error(e)
            continue
        body = pipeline.offsets(rec.rest_offsets)[1]
        applied = applied or pipeline.applied(camera=has_camera(rec), body=body)
        offsets = torch.from_numpy(rec.rest_offsets).float()
        m = pose_metrics(cap.local_rot, torch.from_numpy(rec.gt_local_rot).float(), offsets,
                         rec.fps, pred_joints_root=cap.jdm_joints)
        gt_local = torch.from_numpy(rec.gt_local_rot).float()
        gt_trans = torch.from_numpy(rec.gt_trans).float()
        _, gt_joints = forward_kinematics(gt_local, offsets, gt_trans)
        m.update(translation_metrics(cap.trans, gt_trans, cap.joints, gt_joints, rec.fps))
        m.update(own_skeleton_metrics(cap.joints, gt_joints))
        if cap.body is not None:
            m.update(body_estimate=body_summary(cap.body))
        bones = cap.offsets.norm(dim=-1)[1:] - offsets.norm(dim=-1)[1:]  # built on vs true (m)
        m.update(bone_err_mm=float(bones.abs().mean() * 1000),
                 bone_err_max_mm=float(bones.abs().max() * 1000))
        m.update(name=name, frames=rec.num_frames, condition=rec.meta.get("condition"),
                 keypoints=(rec.meta.get("detector") or {}).get("model", "recorded"), body=body)
        per_seq.append(m)
    if not per_seq:
        raise InputError("eval", "nothing to evaluate")
    frames = sum(s["frames"] for s in per_seq)
    out: dict = {"method": method, "sequences": len(per_seq), "frames": frames,
                 # What every figure rests on: the capture condition and keypoint model of the
                 # Recordings (a real detection says "recorded") and the bones the pose was built on.
                 "conditions": sorted({str(s["condition"]) for s in per_seq}),
                 "keypoints": sorted({s["keypoints"] for s in per_seq})}
    out.update({k: v for k, v in applied.items() if k not in ("method", "model", "body")})
    out["body"] = sorted({s["body"] for s in per_seq})
    out["checkpoint"] = pipeline.name
    for k in ("mpjpe_mm", "pa_mpjpe_mm", "jdm_mpjpe_mm", "jitter", "gt_jitter", "root_err_m",
              "foot_skate_mm", "gt_foot_skate_mm", "bone_err_mm", "own_mpjpe_mm", "own_pa_mpjpe_mm"):
        out[k] = sum(s[k] * s["frames"] for s in per_seq) / frames
    out["bone_err_max_mm"] = max(s["bone_err_max_mm"] for s in per_seq)
    for key in ("joint_mpjpe_mm", "own_joint_mpjpe_mm"):
        out[key] = {j: sum(s[key][j] * s["frames"] for s in per_seq) / frames for j in per_seq[0][key]}
    long = [s for s in per_seq if s["root_err_1s_m"] is not None]
    n_long = sum(s["frames"] for s in long)
    out["root_err_1s_m"] = sum(s["root_err_1s_m"] * s["frames"] for s in long) / n_long if long else None
    out["per_sequence"] = per_seq
    return out
