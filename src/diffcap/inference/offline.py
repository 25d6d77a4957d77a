"""DiffCap's offline inference over a whole sequence: sliding windows, batched across windows,
and the assembly of root-frame estimates into a world pose (used by every method and the live
stream; :class:`~diffcap.inference.pipeline.Pipeline` is the entry point).

Two modes, both with the cross-fade of :mod:`diffcap.inference.sliding`:
- ``"sequence"`` (default, the paper's offline inference): the JDM runs over the whole sequence
  and its windows are blended first; the PDM then runs over windows of the blended joints.
- ``"window"``: each window runs the JDM then the PDM on that window's own joints, and joints
  and rotations are blended afterwards: exactly what the live stream computes
  (:class:`diffcap.inference.streaming.StreamingEngine` gives the same poses).

Each window's initial noise is drawn from its own generator seeded ``seed + window index``, so
results do not depend on how windows are batched.
"""

from __future__ import annotations

import contextlib
import contextvars
from dataclasses import dataclass
from time import perf_counter

import numpy as np
import torch
from jaxtyping import Bool, Float

from diffcap.body.skeleton import forward_kinematics, global_to_local
from diffcap.data.features import Features, has_camera
from diffcap.data.recording import Recording
from diffcap.diffusion.ddim import DdimSampler
from diffcap.geometry import sixd_to_matrix
from diffcap.indices import IMU_JOINTS
from diffcap.inference.body_estimate import BodyEstimate
from diffcap.inference.cpu_load import OTHER_LOAD
from diffcap.inference.fast import ThreadChooser
from diffcap.inference.limb_fit import LimbFit
from diffcap.inference.refine import RefineConfig, refine_pose
from diffcap.inference.sliding import (
    OFFLINE_STRIDE,
    causal_median,
    cross_fade,
    cross_fade_measured,
    window_ends,
)
from diffcap.inference.translation import RootTracker, load_translation, tracker_imu
from diffcap.models.config import JOINT_DIM, ROT_DIM
from diffcap.models.two_stage import TwoStageModel, jdm_denoiser
from diffcap.sensors.keypoint_geometry import keypoints_z1

MODES = ("sequence", "window")


@dataclass
class Capture:
    """A captured motion: SMPL-24 local rotations (root = world orientation), world joints."""

    local_rot: torch.Tensor  # (N, 24, 3, 3)
    joints: torch.Tensor  # (N, 24, 3) metres, world orientation, pelvis at trans
    trans: torch.Tensor  # (N, 3) metres, world
    jdm_joints: torch.Tensor  # (N, 24, 3) JDM estimate, world orientation, pelvis at origin
    fps: float
    offsets: torch.Tensor | None = None  # (24, 3) metres, parent frames: the rest skeleton it is built on
    body: BodyEstimate | None = None  # the estimated or reused body (estimate, height:M, file:), else None
    disagreement_mm: torch.Tensor | None = None
    """(N,) per frame, how far apart (mm, mean over the joints) the JDM's two overlapping windows
    put it (NaN: one window alone): the diffusion's own doubt, large on motion it has not learnt
    (:func:`~diffcap.inference.sliding.cross_fade_measured`); None where not computed."""


def window_noise(seed: int, index: int, dim: int, window: int) -> torch.Tensor:
    """The initial DDIM noise x_T (window, dim) of window ``index``: same offline and live."""
    return torch.randn(window, dim, generator=torch.Generator().manual_seed(seed * 100003 + index))


def _windows(x: torch.Tensor, ends: list[int], window: int) -> torch.Tensor:
    """(W, window, ...) slices ending at ``ends``; a short sequence is edge-padded at its end."""
    n = x.shape[0]
    if n < window:
        x = torch.cat([x, x[-1:].expand(window - n, *x.shape[1:])])
    return torch.stack([x[max(e, window) - window : max(e, window)] for e in ends])


_BF16: contextvars.ContextVar[bool] = contextvars.ContextVar("diffcap_bf16_networks", default=False)


@contextlib.contextmanager
def _bound(var: contextvars.ContextVar, value):
    """``var`` set to ``value`` inside the block, reset after it."""
    token = var.set(value)
    try:
        yield
    finally:
        var.reset(token)


def bf16_networks(enabled: bool = True):
    """Within this block the denoisers run under bfloat16 autocast (their matrix products in
    bf16); everything around them (sampler arithmetic, kinematics, translation) stays fp32."""
    return _bound(_BF16, enabled)


def _autocast():
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=_BF16.get())


@contextlib.contextmanager
def torch_threads(n: int):
    """PyTorch's intra-op threads set to ``n`` inside the block, restored after it."""
    old = torch.get_num_threads()
    if n != old:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if n != old:
            torch.set_num_threads(old)


class NetworkThreads:
    """Which thread count runs each batched network call of an offline capture: ``options``
    (e.g. every core, then 1), chosen call by call by measured speed per unit of work, as the
    stream chooses per window (:class:`~diffcap.inference.fast.ThreadChooser`), with one
    chooser per kind of call (a guided JDM pass and a PDM pass scale differently). The work
    between the calls (body estimate, refinement, translation, kinematics, smoothing) runs on
    :meth:`between` threads (:func:`between_network_calls`). With another
    process computing on a core, PyTorch's threads wait for each other at every operation: on
    this machine beside a 2-thread training job a 20 s capture took 14.6-28.6 s on 2 threads
    against 1.8 s on 1 (docs/realtime.md)."""

    def __init__(self, options: list[int]):
        self.options = list(options)
        self.choosers: dict[str, ThreadChooser] = {}

    def _chooser(self, kind: str) -> ThreadChooser:
        if kind not in self.choosers:
            self.choosers[kind] = ThreadChooser(len(self.options), probe_every=6, max_every=48,
                                                threads=self.options, load=OTHER_LOAD.cores)
        return self.choosers[kind]

    def run(self, fn, work: float, kind: str = "net"):
        """``fn()`` on the thread count chosen for calls of ``kind``; ``work`` its size
        (window-passes), for the comparison of calls of different sizes."""
        chooser = self._chooser(kind)
        i = chooser.pick()
        t0 = perf_counter()
        with torch_threads(self.options[i]):
            out = fn()
        chooser.report(i, (perf_counter() - t0) / max(work, 1e-9))
        return out

    def between(self) -> int:
        """The thread count for the work between the calls: the one the calls of the first kind
        that has tried every option found fastest, so that it follows the machine's load too;
        one thread until then (a fresh process's first capture: on idle cores the second thread
        saves that work about 10 %, on a busy core every extra thread costs it several times)."""
        for chooser in self.choosers.values():
            if (i := chooser.fastest()) is not None:
                return self.options[i]
        return min(self.options)

    def usage(self) -> str:
        """Network calls run per kind and thread count, e.g. ``"jdm 2:10 1:1, pdm 2:9 1:2"``."""
        return ", ".join(f"{k} {c.usage(self.options)}" for k, c in self.choosers.items())


_THREADS: contextvars.ContextVar[NetworkThreads | None] = contextvars.ContextVar(
    "diffcap_network_threads", default=None)


def network_threads_of(policy: NetworkThreads | None):
    """Within this block offline captures run their network calls by ``policy`` (None: on the
    current threads)."""
    return _bound(_THREADS, policy)


def between_network_calls():
    """A block of the work between an offline capture's network calls: on the thread count
    the block's policy chooses for it (:meth:`NetworkThreads.between`), else as it is."""
    policy = _THREADS.get()
    return contextlib.nullcontext() if policy is None else torch_threads(policy.between())


def run_network(fn, work: float, kind: str = "net"):
    """``fn()`` (a batched network call of ``work`` window-passes) by the block's thread policy."""
    policy = _THREADS.get()
    return fn() if policy is None else policy.run(fn, work, kind)


def _jdm_passes(sampler: DdimSampler, use_camera: bool) -> int:
    """Network passes of one JDM window: a guided step runs the doubled batch."""
    s = sampler.jdm
    guided = use_camera and s.guidance != 1.0
    return sum(2 if guided and s.guided_at(int(t)) else 1 for t in s.timesteps)


def sample_jdm(model, sampler, imu_n, kp_n, use_camera: bool, noise: torch.Tensor) -> torch.Tensor:
    """Normalised JDM joints (B, window, 69) of normalised windows."""
    with _autocast():
        return _sample_jdm(model, sampler, imu_n, kp_n, use_camera, noise)


def _sample_jdm(model, sampler, imu_n, kp_n, use_camera: bool, noise: torch.Tensor) -> torch.Tensor:
    keep = torch.full((imu_n.shape[0],), use_camera)
    emb = model.jdm.encode_keypoints(kp_n, keep).float()
    # Without the camera there is nothing to guide by: w = 1 also halves the work.
    s = sampler.jdm
    fn = jdm_denoiser(model, imu_n, kp_n, emb, s.guidance if use_camera else 1.0, s.guided_at)
    return s.sample(fn, noise.shape, x_T=noise)


def sample_pdm(model, sampler, imu_n, joints_n, noise: torch.Tensor) -> torch.Tensor:
    """Root-frame global rotations (B, window, 24, 3, 3) from normalised IMU and JDM joints."""
    with _autocast():
        x = sampler.sample(lambda x_t, t: model.pdm(x_t, t, joints_n, imu_n).float(), noise.shape, x_T=noise)
    return sixd_to_matrix(model.denorm_rot6d(x))


@torch.no_grad()
def run_model(
    model: TwoStageModel,
    f: Features,
    *,
    use_camera: bool = True,
    stride: int = OFFLINE_STRIDE,
    mode: str = "sequence",
    sampler: DdimSampler | None = None,
    batch_windows: int = 64,
    seed: int = 0,
    disagreement: bool = False,
) -> tuple[torch.Tensor, ...]:
    """Root-frame joints (N, 23, 3) and root-frame global rotations (N, 24, 3, 3) of a sequence;
    with ``disagreement`` also the JDM windows' disagreement per frame (N,) mm
    (:func:`~diffcap.inference.sliding.cross_fade_measured`)."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose from {MODES}")
    model.eval()
    window = model.config.window
    n = f.imu.shape[0]
    ends = window_ends(n, window, stride)
    sampler = sampler or DdimSampler.from_config(model.config.sampler)
    imu_w = model.norm_imu(_windows(f.imu, ends, window))
    kp_w = model.norm_kp(_windows(f.kp, ends, window))
    nz_j = torch.stack([window_noise(seed, k, JOINT_DIM, window) for k in range(len(ends))])
    nz_r = torch.stack([window_noise(seed + 1, k, ROT_DIM, window) for k in range(len(ends))])
    chunks = [slice(i, i + batch_windows) for i in range(0, len(ends), batch_windows)]
    jdm_work, pdm_work = _jdm_passes(sampler, use_camera), sampler.num_steps  # passes per window
    joints_n = torch.cat([run_network(lambda c=c: sample_jdm(model, sampler, imu_w[c], kp_w[c], use_camera,
                                                             nz_j[c]), jdm_work * len(imu_w[c]), "jdm")
                          for c in chunks])
    # (N, 23, 3) metres, and the windows' disagreement per frame (N,) mm from the same blend
    joints, apart = cross_fade_measured(model.denorm_joints(joints_n), ends, n, stride)
    if mode == "sequence":
        joints_n = model.norm_joints(_windows(joints, ends, window))
    rot_w = torch.cat([run_network(lambda c=c: sample_pdm(model, sampler, imu_w[c], joints_n[c], nz_r[c]),
                                   pdm_work * len(imu_w[c]), "pdm") for c in chunks])
    out = joints, cross_fade(rot_w, ends, n, stride, rotations=True)
    return (*out, apart) if disagreement else out


def unsure_of(refine: RefineConfig | None, disagreement: torch.Tensor | None,
              history: np.ndarray | None = None) -> torch.Tensor | None:
    """The refinement's per-frame doubt: the causal running median of the windows'
    ``disagreement`` (mm) over ``refine.unsure_frames`` (``history``: the values of the frames
    before, oldest first), or None where the refinement does not read it."""
    if refine is None or refine.unsure_mm <= 0 or disagreement is None:
        return None
    return torch.from_numpy(causal_median(disagreement.numpy(), refine.unsure_frames, history))


def sensed_bones_from_imus(
    glob_root: Float[torch.Tensor, "frames 24 3 3"],
    root_ori: Float[torch.Tensor, "frames 3 3"],
    imu_ori: Float[torch.Tensor, "frames 6 3 3"],
    imu_valid: Bool[torch.Tensor, "frames 6"],
) -> Float[torch.Tensor, "frames 24 3 3"]:
    """The pose network's global rotations (root frame: ``glob_root``) with the forearms and
    shins turned to where their IMUs say they are (``CaptureConfig.imu_lock``).

    ``root_ori``: the pelvis's world orientation (the pelvis IMU's); ``imu_ori``: the six
    sensors' world bone orientations (IMU order: left and right forearm, left and right lower
    leg, head, pelvis; rotations, as every intake checks them), ``imu_valid`` which are usable
    (a non-finite reading is skipped too). The world pose is ``root_ori`` times the
    rotations relative to the network's own pelvis (``glob_root[:, 0]``, the identity when the
    network is exact), so each sensed bone's becomes ``glob_root[:, 0] root_ori^T imu_ori`` on
    the frames its sensor is valid: in the world, exactly the sensor's. Every other bone keeps
    its global rotation, so a sensed bone's children keep theirs too (the hands and feet do not
    turn with the correction: turning them was within 0.1 mm on development). The head is left
    to the network: locked too, the refinement, which reads it, did 0.7 mm worse on development
    youthful.
    The PDM reads the same orientations but returns them 4-7 degrees off (development, no camera:
    forearms 4-5, shins 5-7 against the truth; the sensors' own error is about 1-2)."""
    out = glob_root.clone()
    to_root = glob_root[:, 0] @ root_ori.to(glob_root).transpose(-1, -2)  # world -> network's root
    rel = to_root[:, None] @ imu_ori[:, :4].to(glob_root)  # (frames, 4, 3, 3)
    valid = imu_valid.to(glob_root.device).bool()
    for s, j in enumerate(IMU_JOINTS[:4]):
        ok = valid[:, s] & torch.isfinite(rel[:, s]).flatten(-2).all(-1)
        out[ok, j] = rel[ok, s].to(out.dtype)
    return out


def assemble(
    joints_root: torch.Tensor,
    glob_root: torch.Tensor,
    root_ori: torch.Tensor,
    offsets: torch.Tensor,
    fps: float,
    tracker: RootTracker | None = None,
    kp2d: np.ndarray | None = None,
    imu: tuple | None = None,
    refine: RefineConfig | None = None,
    kp2d_history: np.ndarray | None = None,
    limb_fit: LimbFit | None = None,
    unsure_mm: torch.Tensor | None = None,
    refine_offsets: torch.Tensor | None = None,
    track_offsets: torch.Tensor | None = None,
    imu_lock: bool = False,
) -> Capture:
    """World pose from root-frame estimates; the root orientation is the pelvis IMU's and the
    root translation comes from ``tracker`` (:mod:`diffcap.inference.translation`, fed the
    frames' raw ``kp2d`` in pixels and ``imu`` = (world ori, world acc, valid) with the pelvis
    held, :func:`~diffcap.inference.translation.tracker_imu`), or stays at the origin without one.
    With ``refine`` and a tracker that uses the camera, the pose is first refined on the
    keypoints (:mod:`diffcap.inference.refine`; ``kp2d_history``: the pixel keypoints of the
    frames just before ``kp2d``, for its jitter gate, when the sequence does not start here;
    ``limb_fit`` the static fit (arms, legs, torso) that sees these frames and corrects them first, when the
    refinement's ``limb_fit`` is on: :mod:`diffcap.inference.limb_fit`; ``unsure_mm`` the
    frames' doubt for the refinement's kernel, :func:`unsure_of`; ``refine_offsets`` the rest
    offsets (metres, parent frames) the refinement and the limb fit work on when they are not
    ``offsets``: :attr:`~diffcap.inference.body_estimate.BodyEstimate.fit_offsets`;
    ``track_offsets`` those the root translation walks on when they are not ``offsets``:
    :attr:`~diffcap.inference.body_estimate.BodyEstimate.track_offsets`; ``imu_lock``: the
    forearms and shins first take their IMUs' orientations, :func:`sensed_bones_from_imus`)."""
    ori, valid = (None, None) if imu is None else (torch.as_tensor(imu[0]), torch.as_tensor(imu[2]))
    if imu_lock and ori is not None:
        glob_root = sensed_bones_from_imus(glob_root, root_ori, ori, valid)
    local = global_to_local(glob_root)
    local[:, 0] = root_ori
    if refine is not None and tracker is not None and tracker.use_camera and kp2d is not None:
        kp = keypoints_z1(kp2d, tracker.K_inv)
        past = (None if kp2d_history is None or len(kp2d_history) == 0
                else keypoints_z1(kp2d_history, tracker.K_inv))
        cam_R = torch.as_tensor(tracker.cam_R).float()
        fit_offsets = offsets if refine_offsets is None else refine_offsets
        if limb_fit is not None:
            limb_fit.update(local, fit_offsets, cam_R, kp)
            local, fit_offsets = limb_fit.apply(local, fit_offsets)
        local = refine_pose(local, fit_offsets, cam_R, kp, ori, valid, refine, kp_history=past,
                            unsure_mm=unsure_mm)
    _, rel = forward_kinematics(local, offsets)  # world orientation, pelvis at the origin
    walk = rel if track_offsets is None else forward_kinematics(local, track_offsets)[1]
    trans = tracker.run(walk, kp2d, imu=imu) if tracker is not None else torch.zeros(len(local), 3)
    joints = rel + trans[:, None]
    jdm = torch.cat([torch.zeros(len(local), 1, 3), joints_root], 1)
    jdm = (root_ori[:, None] @ jdm[..., None])[..., 0]
    return Capture(local_rot=local, joints=joints, trans=trans, jdm_joints=jdm, fps=fps, offsets=offsets)


def root_tracker(rec: Recording, use_camera: bool, translation: str = "learned",
                 checkpoint: str | None = None) -> RootTracker:
    """The translation tracker of a Recording (its camera used only if the method uses it;
    ``translation`` one of :data:`~diffcap.inference.translation.TRANSLATION_MODES`; ``checkpoint``
    another network than the shipped one)."""
    use = use_camera and has_camera(rec)
    return RootTracker(rec.K, rec.cam_R, rec.cam_t, use_camera=use,
                       net=load_translation(translation, checkpoint), fps=rec.fps)


def recording_tracker_imu(rec: Recording, root_ori: torch.Tensor) -> tuple:
    """:func:`~diffcap.inference.translation.tracker_imu` of a Recording."""
    return tracker_imu(rec.imu_ori, rec.imu_acc, rec.imu_valid, root_ori.numpy())
