"""Every method of the paper's comparisons behind one interface, run the way DiffCap is run.

:func:`predict` turns a sequence's :class:`~diffcap.data.features.Features` into root-frame joints
and global rotations with any method of :data:`METHOD_NAMES`, over the same sliding windows as
:func:`diffcap.inference.offline.run_model` (:func:`~diffcap.inference.sliding.window_ends`, the
same stride rule and cross-fade) and batching windows the same way; :func:`capture_method` is
the capture of a Recording with any method, assembled by
:func:`~diffcap.inference.offline.assemble` (root orientation = the pelvis IMU's, for every method,
``vision-only`` included).

Two-stage methods run as DiffCap's ``"sequence"`` mode: the first stage over every window, the
cross-faded joints re-windowed for the second. Diffusion methods draw window ``k``'s initial
noise from :func:`~diffcap.inference.offline.window_noise` (seed for joints, ``seed + 1`` for
rotations), so results do not depend on batching. The methods that ignore the camera
(:data:`CAMERA_FREE`) get their IMU features in the level virtual camera's frame, as
``diffcap-no-camera`` always has.
"""

# jaxtyping shape strings are not forward references.
# ruff: noqa: F722

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from jaxtyping import Float
from torch import Tensor, nn

from diffcap.body.skeleton import Skeleton, forward_kinematics, global_to_local
from diffcap.data.features import Features, sensor_features
from diffcap.data.recording import Recording
from diffcap.diffusion.ddim import DdimSampler
from diffcap.geometry import sixd_to_matrix
from diffcap.indices import PELVIS_IMU
from diffcap.inference.body_estimate import BodyEstimator
from diffcap.inference.limb_fit import limb_fit_for
from diffcap.inference.offline import (
    Capture,
    _windows,
    assemble,
    between_network_calls,
    recording_tracker_imu,
    root_tracker,
    run_model,
    sample_pdm,
    unsure_of,
    window_noise,
)
from diffcap.inference.refine import RefineConfig
from diffcap.inference.sliding import OFFLINE_STRIDE, cross_fade, window_ends
from diffcap.models.baselines import (
    METHOD_NAMES,
    BaselineModel,
    ImuOnlyModel,
    NoDiffusionModel,
    OneStageModel,
    RobustCapStyleModel,
    VisionOnlyModel,
    fuse_branches,
    visual_weight,
)
from diffcap.models.config import JOINT_DIM, ROT_DIM
from diffcap.models.two_stage import TwoStageModel

__all__ = [
    "CAMERA_FREE",
    "DIFFCAP_METHODS",
    "METHOD_NAMES",
    "Models",
    "capture_method",
    "method_features",
    "model_for",
    "predict",
]

#: Methods that use no camera at all (not even its calibration).
CAMERA_FREE = ("diffcap-no-camera", "imu-only")
#: The methods that run DiffCap's two diffusion models (with and without the camera).
DIFFCAP_METHODS = ("diffcap", "diffcap-no-camera")

#: One model, or models by method name (``diffcap-no-camera`` falls back to ``diffcap``'s).
Models = nn.Module | Mapping[str, nn.Module]


def model_for(method: str, models: Models) -> TwoStageModel | BaselineModel:
    """The model that runs ``method``, checked to be of the right kind."""
    if method not in METHOD_NAMES:
        raise ValueError(f"unknown method {method!r}; choose from {METHOD_NAMES}")
    if isinstance(models, Mapping):
        key = "diffcap" if method == "diffcap-no-camera" and method not in models else method
        if key not in models:
            raise ValueError(f"no model for method {method!r}; have {sorted(models)}")
        model = models[key]
    else:
        model = models
    if method in DIFFCAP_METHODS:
        if not isinstance(model, TwoStageModel):
            raise ValueError(f"method {method!r} needs a DiffCap TwoStageModel, got {type(model).__name__}")
    elif not isinstance(model, BaselineModel) or model.method != method:
        got = model.method if isinstance(model, BaselineModel) else type(model).__name__
        raise ValueError(f"method {method!r} needs its own baseline model, got {got}")
    return model


def method_features(rec: Recording, method: str) -> Features:
    """Model inputs of ``rec`` as ``method`` sees them (virtual camera frame for :data:`CAMERA_FREE`)."""
    if method not in METHOD_NAMES:
        raise ValueError(f"unknown method {method!r}; choose from {METHOD_NAMES}")
    return sensor_features(rec, use_camera_frame=method not in CAMERA_FREE)


def _regress(
    model: BaselineModel, imu_n: Tensor, kp_n: Tensor, conf: Tensor, thresholds: tuple[float, float]
) -> tuple[Tensor, Tensor]:
    """Root-frame joints (B, W, 23, 3) and rotations (B, W, 24, 3, 3) of a regressor's windows."""

    def out(j: Tensor, r: Tensor) -> tuple[Tensor, Tensor]:
        return model.denorm_joints(j), sixd_to_matrix(model.denorm_rot6d(r))

    if isinstance(model, ImuOnlyModel):
        return out(*model(imu_n))
    if isinstance(model, VisionOnlyModel):
        return out(*model(kp_n))
    assert isinstance(model, RobustCapStyleModel)
    inertial, visual = model(imu_n, kp_n)
    return fuse_branches(visual_weight(conf, *thresholds), out(*inertial), out(*visual))


def _fixed_t(model: BaselineModel, batch: int, device: torch.device) -> Tensor:
    return torch.full((batch,), model.config.regress_t, dtype=torch.long, device=device)


def _joint_stage(
    model: BaselineModel, sampler: DdimSampler, imu_n: Tensor, kp_n: Tensor, noise: Tensor
) -> Tensor:
    """Normalised first-stage joints (B, W, 69) of a two-stage method's windows."""
    if isinstance(model, NoDiffusionModel):
        return model.jdm(torch.zeros_like(noise), _fixed_t(model, len(noise), noise.device), imu_n, kp_n)
    jdm = model.jdm
    cond = jdm.encode(imu_n, kp_n)
    return sampler.sample(lambda x_t, t: jdm.denoise(x_t, t, cond), noise.shape, x_T=noise)


def _pose_stage(
    model: BaselineModel, sampler: DdimSampler, imu_n: Tensor, joints_n: Tensor, noise: Tensor
) -> Tensor:
    """Root-frame rotations (B, W, 24, 3, 3) of a two-stage method's second stage."""
    if isinstance(model, NoDiffusionModel):
        t = _fixed_t(model, len(noise), noise.device)
        return sixd_to_matrix(model.denorm_rot6d(model.pdm(torch.zeros_like(noise), t, joints_n, imu_n)))
    return sample_pdm(model, sampler, imu_n, joints_n, noise)


def _root_frame_joints(glob_root: Tensor, offsets: Tensor) -> Tensor:
    """Joints 1..23 (N, 23, 3) in the root frame by FK of root-frame global rotations."""
    local = global_to_local(glob_root)
    local[:, 0] = torch.eye(3, dtype=local.dtype, device=local.device)
    return forward_kinematics(local, offsets.to(local))[1][:, 1:]


@torch.no_grad()
def predict(
    method: str,
    models: Models,
    features: Features,
    stride: int = OFFLINE_STRIDE,
    seed: int = 0,
    *,
    mode: str = "sequence",
    sampler: DdimSampler | None = None,
    batch_windows: int = 64,
    offsets: Float[Tensor, "24 3"] | None = None,
    thresholds: tuple[float, float] | None = None,
    disagreement: bool = False,
) -> tuple[Tensor, ...]:
    """Root-frame joints (metres, pelvis removed) and root-frame global rotations of a sequence.

    ``features`` as :func:`method_features` gives them. ``sampler`` overrides the model config's
    DDIM settings (diffusion methods); ``mode`` is DiffCap's
    (:func:`~diffcap.inference.offline.run_model`; the other two-stage methods always run as
    "sequence"); ``offsets`` is the rest skeleton that ``one-stage`` (no joint stage) derives
    its joints from by FK (SMPL neutral when not given); ``thresholds``
    overrides ``robustcap-style``'s (``inertial_below``, ``visual_from``), e.g.
    :data:`~diffcap.models.baselines.LIVE_THRESHOLDS`. Outputs are on the CPU. ``disagreement``
    (DiffCap models only): also the JDM windows' disagreement per frame (mm), third.
    """
    model = model_for(method, models)
    model.eval()
    if isinstance(model, TwoStageModel):
        return run_model(
            model,
            features,
            use_camera=method == "diffcap",
            stride=stride,
            mode=mode,
            sampler=sampler,
            batch_windows=batch_windows,
            seed=seed,
            disagreement=disagreement,
        )
    if disagreement:
        raise ValueError(f"the windows' disagreement is computed for DiffCap models, not {method}")
    cfg = model.config
    device = next(model.parameters()).device
    window, n = cfg.window, features.imu.shape[0]
    ends = window_ends(n, window, stride)
    sampler = sampler or DdimSampler.from_config(cfg.sampler)
    imu_w = model.norm_imu(_windows(features.imu.float(), ends, window).to(device))
    kp_raw = _windows(features.kp.float(), ends, window).to(device)
    kp_w = model.norm_kp(kp_raw)
    nz_j = torch.stack([window_noise(seed, k, JOINT_DIM, window) for k in range(len(ends))]).to(device)
    nz_r = torch.stack([window_noise(seed + 1, k, ROT_DIM, window) for k in range(len(ends))]).to(device)
    chunks = [slice(i, i + batch_windows) for i in range(0, len(ends), batch_windows)]

    def batched(fn: Callable[[slice], Tensor | tuple[Tensor, Tensor]]) -> list[Tensor]:
        outs = [fn(c) for c in chunks]
        if isinstance(outs[0], tuple):
            return [torch.cat([o[i] for o in outs]).cpu() for i in range(len(outs[0]))]
        return [torch.cat(outs).cpu()]  # type: ignore[arg-type]

    if isinstance(model, ImuOnlyModel | VisionOnlyModel | RobustCapStyleModel):
        conf = kp_raw[..., 2].mean(-1)
        cuts = thresholds or (cfg.inertial_below, cfg.visual_from)
        joints_w, rot_w = batched(lambda c: _regress(model, imu_w[c], kp_w[c], conf[c], cuts))
        return cross_fade(joints_w, ends, n, stride), cross_fade(rot_w, ends, n, stride, rotations=True)
    if isinstance(model, OneStageModel):
        net = model.net

        def one_stage(c: slice) -> Tensor:
            cond = net.encode(imu_w[c], kp_w[c])
            x = sampler.sample(lambda x_t, t: net.denoise(x_t, t, cond), nz_r[c].shape, x_T=nz_r[c])
            return sixd_to_matrix(model.denorm_rot6d(x))

        glob = cross_fade(batched(one_stage)[0], ends, n, stride, rotations=True)
        skeleton = offsets if offsets is not None else Skeleton.smpl_neutral().offsets
        return _root_frame_joints(glob, skeleton), glob
    (joints_n,) = batched(lambda c: _joint_stage(model, sampler, imu_w[c], kp_w[c], nz_j[c]))
    joints = cross_fade(model.denorm_joints(joints_n.to(device)).cpu(), ends, n, stride)
    joints_w = model.norm_joints(_windows(joints, ends, window).to(device))
    (rot_w,) = batched(lambda c: _pose_stage(model, sampler, imu_w[c], joints_w[c], nz_r[c]))
    return joints, cross_fade(rot_w, ends, n, stride, rotations=True)


def capture_method(
    method: str,
    models: Models,
    rec: Recording,
    *,
    stride: int = OFFLINE_STRIDE,
    mode: str = "sequence",
    seed: int = 0,
    sampler: DdimSampler | None = None,
    batch_windows: int = 64,
    translation: str = "learned",
    translation_checkpoint: str | None = None,
    refine: RefineConfig | None = None,
    offsets: Float[Tensor, "24 3"] | None = None,
    body: BodyEstimator | None = None,
    imu_lock: bool = False,
) -> Capture:
    """Capture ``rec`` with any method of :data:`METHOD_NAMES` on the rest ``offsets`` (metres;
    SMPL neutral when not given), or with ``body`` on the bones it estimates from this capture's
    joint estimate (and the keypoints when it was given the camera); the root translation uses
    the camera for the methods that see it (:func:`~diffcap.inference.offline.root_tracker`);
    ``refine`` (``diffcap`` only) fits the pose to the keypoints after sampling; ``imu_lock``
    (DiffCap's methods only) puts the forearms and shins where their IMUs say first
    (:func:`~diffcap.inference.offline.sensed_bones_from_imus`).
    :class:`~diffcap.inference.pipeline.Pipeline` decides these settings; call it rather than this."""
    if refine is not None and method != "diffcap":
        raise ValueError(f"the keypoint refinement applies to diffcap, not {method}")
    f = method_features(rec, method)
    if offsets is None and body is None:
        offsets = Skeleton.smpl_neutral().offsets
    doubt = method in DIFFCAP_METHODS
    joints_root, glob_root, *apart = predict(
        method, models, f, stride, seed, mode=mode, sampler=sampler, batch_windows=batch_windows,
        offsets=offsets,  # one-stage without: the neutral body's joints (the estimate reads those)
        disagreement=doubt,
    )
    disagreement = apart[0] if apart else None
    estimate = None
    tracker = root_tracker(rec, method not in CAMERA_FREE, translation, translation_checkpoint)
    with between_network_calls():  # small-tensor work: its threads follow the machine's load
        imu = recording_tracker_imu(rec, f.root_ori)
        if body is not None:  # the gait cue reads the pelvis sensor as the tracker does (held, zeroed)
            body.update(joints_root, f.root_ori, rec.kp2d,
                        pelvis_imu=(imu[0][:, PELVIS_IMU], imu[1][:, PELVIS_IMU]))
            estimate = body.estimate()
            offsets = estimate.offsets
        cap = assemble(joints_root, glob_root, f.root_ori, offsets, rec.fps,
                       refine_offsets=None if estimate is None else estimate.fit_offsets,
                       track_offsets=None if estimate is None else estimate.track_offsets,
                       tracker=tracker, kp2d=rec.kp2d,
                       imu=imu, refine=refine, imu_lock=imu_lock and method in DIFFCAP_METHODS,
                       limb_fit=limb_fit_for(refine), unsure_mm=unsure_of(refine, disagreement))
    cap.body = estimate
    cap.disagreement_mm = disagreement
    return cap
