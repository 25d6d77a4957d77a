"""The streaming engine: frames in one at a time, poses out at a fixed latency.

Every ``stride`` frames (10 by default, as the paper's live demo) the engine runs the JDM then
the PDM over the last ``window`` (60) frames and cross-fades with the previous window
(:class:`~diffcap.inference.sliding.CrossFader`). A frame's pose is emitted ``2 * stride - 1``
frames after it arrived at the latest (19 frames = 0.32 s at 60 fps for stride 10). Memory is
bounded: only the last ``window`` frames are kept. The output equals offline capture in
``mode="window"`` with the same stride and seed (``tests/inference/test_streaming.py``). Build
one with :meth:`diffcap.inference.pipeline.Pipeline.stream`, which resolves its settings.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np
import torch

from diffcap.body.skeleton import Skeleton
from diffcap.data.features import VIRTUAL_CAM_R, fill_root_gaps, imu_features
from diffcap.diffusion.ddim import DdimSampler
from diffcap.geometry import sixd_to_matrix
from diffcap.indices import PELVIS_IMU
from diffcap.inference.body_estimate import BodyEstimator
from diffcap.inference.cpu_load import OTHER_LOAD
from diffcap.inference.fast import ThreadChooser
from diffcap.inference.hinges import hold_elbow_hinges
from diffcap.inference.limb_fit import limb_fit_for
from diffcap.inference.offline import (
    Capture,
    assemble,
    bf16_networks,
    sample_jdm,
    sample_pdm,
    torch_threads,
    unsure_of,
    window_noise,
)
from diffcap.inference.pipeline import ONNX_PATHS, CaptureConfig, concat_captures, thread_options
from diffcap.inference.refine import RefineConfig
from diffcap.inference.sliding import CrossFader, latency_frames
from diffcap.inference.smoothing import StreamSmoother, rebuilt_joints
from diffcap.inference.translation import RootTracker, load_translation, tracker_imu
from diffcap.models.config import JOINT_DIM, ROT_DIM
from diffcap.models.two_stage import TwoStageModel
from diffcap.sensors.normalize import normalize_keypoints


def window_graph(model: TwoStageModel, sampler: DdimSampler, cfg: CaptureConfig):
    """The ONNX window sampler of ``cfg``'s "fast" / "fast-int8" path (the int8 one quantised
    by ONNX Runtime in a temporary folder). Without the camera every token is zero and guidance
    changes nothing: the unguided graph does half the JDM work (as the eager path)."""
    from diffcap.inference.fast import OnnxWindowSampler

    return OnnxWindowSampler(model, sampler, threads=cfg.threads,
                             guidance=None if cfg.use_camera else 1.0,
                             int8=cfg.path == "fast-int8")


class StreamingEngine:
    """Push one frame at a time; returns the poses that became final (a :class:`Capture` slice)."""

    def __init__(
        self,
        model: TwoStageModel,
        K: np.ndarray | torch.Tensor,
        config: CaptureConfig | None = None,
        offsets: torch.Tensor | None = None,
        sampler: DdimSampler | None = None,
        fps: float = 60.0,
        cam_R: np.ndarray | torch.Tensor | None = None,
        cam_t: np.ndarray | torch.Tensor | None = None,
        *,
        refine: RefineConfig | None = None,
        net: torch.nn.Module | None = None,
        body: BodyEstimator | None = None,
        fast=None,
    ):
        """``config`` as :class:`~diffcap.inference.pipeline.Pipeline` resolved it (its method
        ``diffcap`` or ``diffcap-no-camera``; stride, seed, path, threads, translation);
        ``refine`` the keypoint refinement to apply (None: none); ``net`` the model the path
        runs (the int8 copy). ``cam_R`` None: no camera calibration, the level virtual camera
        stands in and the root is tracked without camera fixes, as offline capture does.
        ``fast``: the ONNX window graph of the "fast" paths when the caller already built it
        (:meth:`Pipeline.stream` builds it once and shares it between streams).
        ``body``: estimate the bones as the stream goes (each window's new frames update it;
        the poses emitted after it are built on its estimate so far) instead of ``offsets``."""
        self.model = model.eval()
        self.window = model.config.window
        self.cfg = (config or CaptureConfig(mode="stream")).resolved(self.window)
        if self.cfg.method not in ("diffcap", "diffcap-no-camera"):
            raise ValueError(f"the streaming engine runs diffcap or diffcap-no-camera, not {self.cfg.method}")
        self.use_camera = self.cfg.use_camera
        self.K = torch.as_tensor(np.asarray(K), dtype=torch.float32)
        # World -> camera rotation of the IMU-camera calibration; without one (or when the
        # camera is not used) the level virtual camera, exactly as offline capture.
        calibrated = self.use_camera and cam_R is not None
        self.cam_R = torch.as_tensor(np.asarray(cam_R), dtype=torch.float32) if calibrated else VIRTUAL_CAM_R
        self.body = body if offsets is None else None
        self.offsets = offsets if offsets is not None else Skeleton.smpl_neutral().offsets
        self.body_estimate = None
        self.sampler = sampler or DdimSampler.from_config(model.config.sampler)
        self.fast = None
        self.net = net if net is not None else self.model
        if self.cfg.path == "int8" and net is None:
            from diffcap.models.quantize import to_int8

            self.net = to_int8(self.model)
        if self.cfg.path in ONNX_PATHS:
            self.fast = fast if fast is not None else window_graph(model, self.sampler, self.cfg)
        # Network threads of the eager paths: ``threads``, or (auto) one or every core, window
        # by window whichever was faster lately (a second thread helps a large model on idle
        # cores and stalls PyTorch when a core is busy: docs/realtime.md). The fast paths'
        # graph chooses the same way for itself (OnnxWindowSampler).
        self.net_threads = thread_options(self.cfg.threads)
        self.chooser = ThreadChooser(len(self.net_threads), threads=self.net_threads, load=OTHER_LOAD.cores)
        self.fps = fps
        self.refine = refine if calibrated else None
        self.limb_fit = limb_fit_for(self.refine)
        # Root translation, causal, as offline capture computes it (camera_t: camera extrinsic
        # translation, metres; unknown live -> the camera sits at the world origin).
        trans_net = load_translation(self.cfg.translation, self.cfg.translation_checkpoint)
        self.tracker = RootTracker(self.K.numpy(), None if cam_R is None else np.asarray(cam_R),
                                   None if cam_t is None else np.asarray(cam_t), use_camera=calibrated,
                                   net=trans_net, fps=fps)
        self.imu_raw: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=self.window)
        # Raw keypoints also for the refinement's jitter gate: its history before the oldest
        # frame still to be emitted.
        self.kp_raw: deque[np.ndarray] = deque(
            maxlen=self.window + (self.refine.history + 2 if self.refine is not None else 0))
        self.imu: deque[torch.Tensor] = deque(maxlen=self.window)
        self.kp: deque[torch.Tensor] = deque(maxlen=self.window)
        self.root: deque[torch.Tensor] = deque(maxlen=self.window)
        self.pending: list[tuple[np.ndarray, ...]] = []  # frames pushed since the last window
        self.count = 0
        self.windows_run = 0
        self.last_end = 0
        self.f_joints = CrossFader(self.cfg.stride, measure=True)
        self.f_rot = CrossFader(self.cfg.stride, rotations=True)
        self.smoother = StreamSmoother(self.cfg.smooth)
        self.emitted = 0
        # The JDM windows' disagreement of the frames emitted so far (mm), as far back as the
        # refinement's running median reads it.
        self.apart: deque[float] = deque(maxlen=max(1, self.refine.unsure_frames - 1) if self.refine else 1)

    def thread_usage(self) -> str:
        """Windows run per network thread count, e.g. ``"1:12 2:97"``."""
        return self.fast.usage() if self.fast is not None else self.chooser.usage(self.net_threads)

    @property
    def latency_frames(self) -> int:
        """Algorithmic latency: the most frames a pose waits before it is emitted."""
        return latency_frames(self.cfg.stride, self.cfg.smooth)

    def push(self, imu_ori, imu_acc, imu_valid, kp2d) -> Capture | None:
        """Add one frame: imu_ori (6,3,3) world bone orientations, imu_acc (6,3) free acc m/s²,
        imu_valid (6,) bool, kp2d (33,3) pixels + confidence. Returns newly final poses or None.

        The frame is only stored here; its features are computed with the other new frames of
        its window in one batch when the window runs (the same values as frame by frame)."""
        self.pending.append((np.array(imu_ori, dtype=np.float32), np.array(imu_acc, dtype=np.float32),
                             np.array(imu_valid, dtype=bool), np.array(kp2d, dtype=np.float32)))
        self.count += 1
        if self.count >= self.window and (self.count - self.window) % self.cfg.stride == 0:
            return self._run(last=False)
        return None

    def _featurize(self) -> None:
        """Model features, pelvis orientation and tracker inputs of the frames pushed since the
        last window, in one batch, appended to the buffers."""
        if not self.pending:
            return
        ori, acc, valid, kp = (np.stack(x) for x in zip(*self.pending, strict=True))
        self.pending.clear()
        valid_t = torch.from_numpy(valid)
        imu, root = imu_features(torch.from_numpy(ori), torch.from_numpy(acc), valid_t, self.cam_R)
        # Hold the last pelvis orientation through a dropout, the one before this batch included.
        held = self.root[-1] if self.root else torch.eye(3)
        roots = fill_root_gaps(torch.cat([held[None], root]),
                               torch.cat([torch.ones(1, dtype=torch.bool), valid_t[:, PELVIS_IMU]]))[1:]
        kp_t = torch.from_numpy(kp)
        kp_n = normalize_keypoints(kp_t, self.K)
        tr_ori, tr_acc, tr_valid = tracker_imu(ori, acc, valid, roots.numpy())
        for i, r in enumerate(roots):
            self.imu.append(imu[i])
            self.kp.append(kp_n[i])
            self.kp_raw.append(kp[i])
            self.root.append(r)
            self.imu_raw.append((tr_ori[i : i + 1], tr_acc[i : i + 1], tr_valid[i : i + 1]))

    def flush(self) -> Capture | None:
        """End of stream: run a last window if frames are uncovered, emit everything left."""
        if self.count == 0:
            return None
        if self.last_end < self.count:
            out = self._run(last=True)
        else:
            first, joints = self.f_joints.flush()
            _, rot = self.f_rot.flush()
            out = self._emit(first, joints, rot)
        rest = self._smoothed(self.smoother.flush())
        parts = [c for c in (out, rest) if c is not None]
        if len(parts) < 2:
            return parts[0] if parts else None
        cap = concat_captures(parts, self.fps)
        cap.first_frame = parts[0].first_frame  # type: ignore[attr-defined]
        return cap

    @torch.no_grad()
    def _run(self, last: bool) -> Capture:
        self._featurize()
        imu, kp = torch.stack(list(self.imu)), torch.stack(list(self.kp))
        n = imu.shape[0]
        if n < self.window:  # a stream shorter than one window: pad as offline does
            imu = torch.cat([imu, imu[-1:].expand(self.window - n, -1)])
            kp = torch.cat([kp, kp[-1:].expand(self.window - n, -1, -1)])
        m, k = self.model, self.windows_run
        imu_n, kp_n = m.norm_imu(imu)[None], m.norm_kp(kp)[None]
        nz_j = window_noise(self.cfg.seed, k, JOINT_DIM, self.window)[None]
        nz_r = window_noise(self.cfg.seed + 1, k, ROT_DIM, self.window)[None]
        if self.fast is not None:
            keep = torch.full((1,), float(self.use_camera))
            joints_n, rot6d = self.fast(imu_n, kp_n, keep, nz_j, nz_r)
            rot = sixd_to_matrix(rot6d)[0][:n]
        else:
            i = self.chooser.pick()
            t0 = time.perf_counter()
            with bf16_networks(self.cfg.path == "bf16"), torch_threads(self.net_threads[i]):
                joints_n = sample_jdm(self.net, self.sampler, imu_n, kp_n, self.use_camera, nz_j)
                rot = sample_pdm(self.net, self.sampler, imu_n, joints_n, nz_r)[0][:n]
            self.chooser.report(i, time.perf_counter() - t0)
        joints = m.denorm_joints(joints_n)[0][:n]
        if self.body is not None:  # the frames this window adds, causally
            new = min(self.count - self.last_end, n)
            kps = list(self.kp_raw)[-new:]
            pelvis = None
            if self.body.cfg.gait:  # the tracker's pelvis: held through dropouts, zeroed
                raw = list(self.imu_raw)[-new:]
                pelvis = tuple(np.concatenate([r[i] for r in raw])[:, PELVIS_IMU] for i in (0, 1))
            self.body.update(joints[n - new :], torch.stack(list(self.root)[-new:]), np.stack(kps),
                             pelvis_imu=pelvis)
            self.body_estimate = self.body.estimate()
            self.offsets = self.body_estimate.offsets
        self.windows_run += 1
        self.last_end = self.count
        first, joints = self.f_joints.push(joints, self.count, last)
        _, rot = self.f_rot.push(rot, self.count, last)
        return self._emit(first, joints, rot)

    def _emit(self, first: int, joints: torch.Tensor, rot: torch.Tensor) -> Capture | None:
        if joints.shape[0] == 0:
            return None
        # Root orientations of the emitted frames are still in the buffer (latency < window).
        roots = list(self.root)
        offset = self.count - len(roots)
        sel = slice(first - offset, first - offset + joints.shape[0])
        root = torch.stack(roots[sel])
        kps = list(self.kp_raw)
        k0 = first - (self.count - len(kps))  # index of frame ``first`` in the keypoint buffer
        kp = np.stack(kps[k0 : k0 + joints.shape[0]])
        hist = None
        if self.refine is not None and k0 > 0:
            hist = np.stack(kps[max(0, k0 - self.refine.history - 1) : k0])
        imu = tuple(np.concatenate(parts) for parts in zip(*list(self.imu_raw)[sel], strict=True))
        apart = self.f_joints.disagreement_mm  # of exactly these frames (the fader's last output)
        unsure = unsure_of(self.refine, apart, np.array(self.apart, dtype=np.float64))
        self.apart.extend(apart.tolist())
        est = self.body_estimate
        cap = assemble(joints, rot, root, self.offsets, self.fps, tracker=self.tracker, kp2d=kp, imu=imu,
                       refine=self.refine, kp2d_history=hist, limb_fit=self.limb_fit, unsure_mm=unsure,
                       refine_offsets=None if est is None else est.fit_offsets,
                       track_offsets=None if est is None else est.track_offsets, imu_lock=self.cfg.imu_lock)
        return self._smoothed(self.smoother.push(cap.local_rot, cap.trans, cap.jdm_joints, apart))

    def _smoothed(self, out: tuple[torch.Tensor, ...] | None) -> Capture | None:
        """The smoother's output as the capture slice of the frames it emits (joints rebuilt on
        the bones of now)."""
        if out is None:
            return None
        local, trans, jdm, apart = out
        if self.cfg.hinges:  # after the smoothing, frame by frame, as offline
            local = hold_elbow_hinges(local)
        cap = Capture(local_rot=local, joints=rebuilt_joints(local, self.offsets, trans), trans=trans,
                      jdm_joints=jdm, fps=self.fps, offsets=self.offsets, body=self.body_estimate,
                      disagreement_mm=apart)
        cap.first_frame = self.emitted  # type: ignore[attr-defined]
        self.emitted += local.shape[0]
        return cap
