"""Offline capture of a whole Recording: sliding windows, batched, JDM over the whole sequence
first, then the PDM over the blended joints (REFERENCE "Sliding window")."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from diffcap.body.skeleton import Skeleton, forward_kinematics, global_to_local
from diffcap.data.features import Features, sensor_features
from diffcap.data.recording import Recording
from diffcap.diffusion.ddim import DdimSampler
from diffcap.geometry import sixd_to_matrix
from diffcap.inference.sliding import cross_fade, window_starts
from diffcap.models.two_stage import TwoStageModel

METHODS = ("diffcap", "diffcap-no-camera")


@dataclass
class Capture:
    """A captured motion: SMPL-24 local rotations (root = world orientation), world joints."""

    local_rot: torch.Tensor  # (N, 24, 3, 3)
    joints: torch.Tensor  # (N, 24, 3) metres, world orientation, pelvis at trans
    trans: torch.Tensor  # (N, 3) metres, world
    jdm_joints: torch.Tensor  # (N, 24, 3) JDM estimate, world orientation, pelvis at origin
    fps: float


def _windows(x: torch.Tensor, starts: list[int], window: int) -> torch.Tensor:
    """(W, window, ...) slices; a sequence shorter than a window is edge-padded at its end."""
    n = x.shape[0]
    if n < window:
        x = torch.cat([x, x[-1:].expand(window - n, *x.shape[1:])])
    return torch.stack([x[s : s + window] for s in starts])


@torch.no_grad()
def run_model(
    model: TwoStageModel,
    f: Features,
    *,
    use_camera: bool = True,
    stride: int = 30,
    sampler: DdimSampler | None = None,
    batch_windows: int = 64,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Root-frame joints (N, 23, 3) and root-frame global rotations (N, 24, 3, 3) of a sequence."""
    model.eval()
    window = model.config.window
    n = f.imu.shape[0]
    starts = window_starts(n, window, stride)
    sampler = sampler or DdimSampler.from_config(model.config.sampler)
    gen = torch.Generator().manual_seed(seed)
    imu_w = model.norm_imu(_windows(f.imu, starts, window))
    kp_w = model.norm_kp(_windows(f.kp, starts, window))
    joints_w = []
    for i in range(0, len(starts), batch_windows):
        imu_b, kp_b = imu_w[i : i + batch_windows], kp_w[i : i + batch_windows]
        keep = torch.full((imu_b.shape[0],), use_camera)
        emb = model.jdm.encode_keypoints(kp_b, keep)
        x = sampler.sample(lambda x_t, t, imu_b=imu_b, emb=emb: model.jdm.denoise(x_t, t, imu_b, emb),
                           (imu_b.shape[0], window, 69), gen)
        joints_w.append(model.denorm_joints(x))
    joints = cross_fade(torch.cat(joints_w), starts, n)  # (N, 23, 3) metres
    jn_w = model.norm_joints(_windows(joints, starts, window))
    rot_w = []
    for i in range(0, len(starts), batch_windows):
        imu_b, jn_b = imu_w[i : i + batch_windows], jn_w[i : i + batch_windows]
        x = sampler.sample(lambda x_t, t, jn_b=jn_b, imu_b=imu_b: model.pdm(x_t, t, jn_b, imu_b),
                           (imu_b.shape[0], window, 144), gen)
        rot_w.append(sixd_to_matrix(model.denorm_rot6d(x)))
    rot = cross_fade(torch.cat(rot_w), starts, n, rotations=True)
    return joints, rot


def capture(
    model: TwoStageModel,
    rec: Recording,
    method: str = "diffcap",
    *,
    stride: int = 30,
    sampler: DdimSampler | None = None,
    seed: int = 0,
    batch_windows: int = 64,
) -> Capture:
    """Capture ``rec`` with ``method`` ("diffcap", or "diffcap-no-camera": condition dropped)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    f = sensor_features(rec)
    joints_root, glob_root = run_model(model, f, use_camera=method == "diffcap", stride=stride,
                                       sampler=sampler, seed=seed, batch_windows=batch_windows)
    local = global_to_local(glob_root)
    local[:, 0] = f.root_ori  # the root orientation is the pelvis IMU's
    offsets = (torch.from_numpy(rec.rest_offsets).float() if rec.rest_offsets is not None
               else Skeleton.smpl_neutral().offsets)
    # Translation is not estimated yet (RobustCap-style translation is a later stage): the
    # pelvis stays at the origin unless ground truth is given for reference in metrics.
    trans = torch.zeros(len(local), 3)
    _, joints = forward_kinematics(local, offsets, trans)
    jdm = torch.cat([torch.zeros(len(local), 1, 3), joints_root], 1)
    jdm = (f.root_ori[:, None] @ jdm[..., None])[..., 0]
    return Capture(local_rot=local, joints=joints, trans=trans, jdm_joints=jdm, fps=rec.fps)
