"""MotionSequence -> Recording: virtual IMUs and a camera's 2D keypoints under a capture condition."""

from __future__ import annotations

import json

import numpy as np
import torch

from diffcap.body.skeleton import NUM_JOINTS
from diffcap.body.smpl import IMU_VERTEX_IDS, MEDIAPIPE33_VERTEX_IDS, SmplModel
from diffcap.data.motion import MotionSequence
from diffcap.data.recording import Recording
from diffcap.sensors.camera import Camera, place_camera_looking_at
from diffcap.sensors.conditions import synthesize_keypoints
from diffcap.sensors.imu import ImuNoiseModel, synthesize_imu
from diffcap.sensors.keypoints import landmarks_from_body

CONDITIONS = ("clean", "noisy", "occluded", "out-of-view")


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
    cam = camera or place_camera_looking_at(joints, gen, keep_in_view=condition != "out-of-view")
    landmarks = landmarks_from_body(glob, joints, vertex_positions=kp_sites)
    kp2d = synthesize_keypoints(landmarks, cam, condition, gen)
    meta.update(condition=condition, seed=seed, name=seq.name, sensor_placement=placement,
                imu_noise=None if imu_noise is None else repr(imu_noise))
    json.dumps(meta)  # meta must be JSON; fail here rather than on save
    return Recording(
        imu_ori=ori.numpy().astype(np.float32),
        imu_acc=acc.numpy().astype(np.float32),
        imu_valid=valid.numpy(),
        kp2d=kp2d.numpy().astype(np.float32),
        K=cam.K.numpy().astype(np.float32),
        image_size=np.array([cam.width, cam.height], dtype=np.int64),
        cam_R=cam.R.numpy().astype(np.float32),
        cam_t=cam.t.numpy().astype(np.float32),
        fps=float(seq.fps),
        gt_local_rot=seq.local_rot.numpy().astype(np.float32),
        gt_trans=seq.trans.numpy().astype(np.float32),
        gt_joints=joints.numpy().astype(np.float32),
        rest_offsets=seq.skeleton.offsets.numpy().astype(np.float32),
        joint_valid=seq.joint_valid.numpy().astype(bool).reshape(NUM_JOINTS),
        meta=meta,
    )
