"""One capture pipeline: a model (or a set of method models) and one :class:`CaptureConfig`.

Every entry point captures through :class:`Pipeline`: ``diffcap capture``, ``eval``, ``serve``,
``replay``'s server, ``demo``, ``bench`` and the paper benchmark. The config is validated once,
when it is made, and resolved once against the model (:meth:`CaptureConfig.resolved`: the stride
of the mode, the window's limits); the pipeline then decides, in one place each, the sampler
(steps, classifier-free guidance), whether and how the keypoint refinement applies, the body
the skeleton is posed with and the precision path. Two calls, in the spirit of TransPose's
``forward_offline`` / ``forward_online`` on one class:

- :meth:`Pipeline.capture` — a whole Recording, batched across windows (``mode`` "sequence",
  the paper's offline inference, or "window"), or frame by frame through the streaming engine
  (``mode`` "stream": exactly what ``diffcap serve`` computes for a live source);
- :meth:`Pipeline.stream` — a :class:`~diffcap.inference.streaming.StreamingEngine` for a
  live source.

A new capture setting is one field here plus its use.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from diffcap.body.skeleton import Skeleton
from diffcap.data.features import has_camera
from diffcap.data.recording import Recording
from diffcap.diffusion.ddim import DdimSampler, Spacing, check_guidance
from diffcap.errors import InputError
from diffcap.indices import FPS
from diffcap.inference.body_estimate import (
    BodyEstimateConfig,
    BodyEstimator,
    FixedBody,
    body_from_capture,
    pooled_body,
    rest_directions,
    rest_lengths,
)
from diffcap.inference.hinges import hold_elbow_hinges
from diffcap.inference.methods import (
    CAMERA_FREE,
    DIFFCAP_METHODS,
    METHOD_NAMES,
    Models,
    capture_method,
    model_for,
)
from diffcap.inference.offline import (
    Capture,
    NetworkThreads,
    between_network_calls,
    bf16_networks,
    network_threads_of,
)
from diffcap.inference.refine import RefineConfig
from diffcap.inference.sliding import LIVE_STRIDE, OFFLINE_STRIDE, check_stride
from diffcap.inference.smoothing import SMOOTH_FRAMES, rebuilt_joints, smooth_rotations
from diffcap.inference.translation import TRANSLATION_MODES, load_translation
from diffcap.models.two_stage import TwoStageModel
from diffcap.sensors.detector import DETECTOR_MODELS

Method = Literal[METHOD_NAMES]  # type: ignore[valid-type]
Mode = Literal["sequence", "window", "stream"]
PathName = Literal["eager", "fast", "fast-int8", "int8", "bf16"]
Translation = Literal[TRANSLATION_MODES]  # type: ignore[valid-type]

MODES: tuple[str, ...] = Mode.__args__  # type: ignore[attr-defined]
PATHS: tuple[str, ...] = PathName.__args__  # type: ignore[attr-defined]
#: The paths that run the window as one ONNX Runtime graph (the streaming engine only).
ONNX_PATHS: tuple[str, ...] = ("fast", "fast-int8")
#: The stride of each mode when none is given.
DEFAULT_STRIDE = {"sequence": OFFLINE_STRIDE, "window": OFFLINE_STRIDE, "stream": LIVE_STRIDE}


def parse_body(spec: str) -> tuple[str, float | None]:
    """``"estimate"`` | ``"recording"`` | ``"neutral"`` | ``"height:M"`` |
    ``"file:CAPTURE.npz[,CAPTURE.npz...]"`` -> (kind, stature in metres or None); a body file's
    paths are :func:`body_files`."""
    if spec in ("estimate", "recording", "neutral"):
        return spec, None
    if spec.startswith("file:"):  # the files are read (and refused, naming them) by the Pipeline
        if not all(body_files(spec)):
            raise ValueError(f"body file: give capture .npz files, --body file:PATH[,PATH...], got {spec!r}")
        return "file", None
    if spec.startswith("height:"):
        try:
            h = float(spec.split(":", 1)[1])
        except ValueError:
            h = float("nan")
        if not 0.5 <= h <= 2.5:  # also refuses NaN
            raise ValueError(f"body height must be metres in [0.5, 2.5], got {spec!r}")
        return "height", h
    raise ValueError("body must be 'estimate', 'recording', 'neutral', 'height:METRES' or "
                     f"'file:CAPTURE.npz', got {spec!r}")


def body_files(spec: str) -> list[str]:
    """The captures a ``file:A.npz[,B.npz...]`` body spec names (their bodies are pooled); a
    path that is itself an existing file is one path, commas and all."""
    text = spec[len("file:"):]
    return [text] if Path(text).is_file() else text.split(",")


def _rest_body_of(model, models: Models, where: str):
    """The body estimate's bone directions and prior lengths, checked at load
    (:func:`rest_directions`, :func:`rest_lengths`): the method's checkpoint's, else DiffCap's
    where the models are a benchmark's set (its baselines train on the same rigs); each None:
    the neutral body's."""
    for owner in (model, models.get("diffcap") if isinstance(models, Mapping) else None):
        block = getattr(owner, "capture_defaults", {})
        if block.get("rest_directions") is not None or block.get("rest_lengths") is not None:
            return (rest_directions(block.get("rest_directions"), where),
                    rest_lengths(block.get("rest_lengths"), where))
    return None, None


@dataclass(frozen=True)
class CaptureConfig:
    """How to capture: every setting of a capture, offline or live, in one frozen config."""

    method: Method = "diffcap"
    """DiffCap, DiffCap with the keypoint condition dropped (IMU only), or a baseline."""
    body: str = "estimate"
    """Bones the pose is built on: "estimate" (estimated from the capture's own data, causally
    in the stream, the neutral body as the prior: docs/body.md), "recording" (the Recording's or
    live source's rest offsets where it has them, else the neutral body: only for a skeleton
    that was really measured), "neutral" (the SMPL neutral body) or "height:M" (estimated as
    "estimate" does, at the measured stature of M metres: the size from the tape measure, the
    proportions from the data; docs/body.md) or "file:CAPTURE.npz" (the body an earlier capture of
    the same person was built on, e.g. a calibration take's estimate: its ``rest_offsets``, fixed
    for every frame; several comma-separated captures pool their bodies; docs/body.md "Reusing a
    body"). Metrics always score with the subject's true bones."""
    body_gait: bool = False
    """With body "estimate" and a calibrated camera: also measure the size from the gait (the
    root's image motion against the pelvis IMU, :mod:`diffcap.inference.gait_size`; walking and
    running only). Off by default: better bones over three stature scales on development and
    held-out youthful, but a worse root on held-out Bandai-1 (docs/body.md, "Session 27")."""
    body_landmark_bias: str | None = None
    """With ``body_proportions``: the detector model (:data:`diffcap.sensors.detector.DETECTOR_MODELS`)
    whose median landmark-to-joint offsets the proportions allow for
    (``BodyEstimateConfig.landmark_bias``); None: keypoints taken as the joints."""
    body_proportions: bool = True
    """With body "estimate" or "height:M" and a calibrated camera: also measure the proportions of the hips,
    legs, spine, collars and arms on the keypoints (:meth:`BodyEstimator._measure`): they are
    the capture's bones and the translation's, nearer the truth than the estimate without
    them; the refinement still fits on that one (``BodyEstimate.fit_offsets``), so the pose is
    the same either way (docs/body.md, "Session 25"; off in sessions 16-24, when the fit used
    them too and the translation network of then walked worse on them)."""
    mode: Mode = "sequence"
    """"sequence": the paper's offline inference (JDM windows blended, then the PDM over the
    blended joints); "window": each window JDM then PDM, blended afterwards; "stream": frame by
    frame through the streaming engine, exactly as ``diffcap serve`` computes a live source."""
    stride: int | None = None
    """Frames between windows, also the blend length (default: 30 offline, 10 for "stream")."""
    steps: int | None = None
    """DDIM steps of both models (default: the checkpoint's, 5 in the paper)."""
    jdm_ddim_steps: int | None = None
    """DDIM steps of the JDM alone (default: the checkpoint's; ``steps`` when it has none)."""
    guided_steps: int | None = None
    """How many of the JDM's first steps apply the guidance, the rest one plain pass each
    (default: the checkpoint's; every step when it says nothing)."""
    spacing: Spacing | None = None
    """Timestep spacing of both models' DDIM steps: "official" (the paper's, ``{800, ..., 0}``
    for 5 steps) or "trailing" (from ``T - 1``; default: the checkpoint's)."""
    jdm_spacing: Spacing | None = None
    """Timestep spacing of the JDM alone (default: the checkpoint's; ``spacing`` when it has none)."""
    guidance: float | None = None
    """Classifier-free guidance scale w of the keypoint condition (default: the checkpoint's;
    1 = plain conditional sampling, half the JDM's work)."""
    smooth: int = SMOOTH_FRAMES
    """Half-width (frames) of the Gaussian smoothing of the output rotations (sigma: half of
    it; 0: off). Takes the per-window sampling noise out of the motion; a stream waits this many
    frames more (docs/refinement.md)."""
    hinges: bool = True
    """Hold each elbow to its hinge after sampling: the forearm keeps its world orientation (its
    IMU's with ``imu_lock``), the upper arm is turned so the elbow bends only about its flexion
    axis (DiffCap methods only, each frame on its own: :mod:`diffcap.inference.hinges`,
    docs/refinement.md "Session 29" and "Session 30"). On by default since session 30, on the
    IMU-locked forearms: held out, youthful 1.1 mm better, every other set within 0.3 mm."""
    imu_lock: bool = True
    """Put the forearms and shins where their IMUs say they are before the refinement, the
    translation and the smoothing (the pose network returns them 4-7 degrees off the
    orientations it is given; DiffCap methods only, each frame on its own:
    :func:`~diffcap.inference.offline.sensed_bones_from_imus`, docs/refinement.md "Session 30").
    ``--no-imu-lock``: the network's own."""
    refine: bool = True
    """Fit every frame's limb chains to its keypoints after sampling, with the settings the
    checkpoint was made with (``diffcap`` with a camera only; docs/refinement.md)."""
    translation: Translation = "learned"
    """Root motion between camera fixes: the learned foot-contact / velocity network or the
    heuristic one (docs/translation.md)."""
    translation_checkpoint: str | None = None
    """With ``translation`` learned: a network folder written by ``diffcap train-translation``
    instead of the shipped one (None: the shipped network)."""
    path: PathName = "eager"
    """Numerics: "eager" (PyTorch fp32), "fast" (the window as one ONNX Runtime graph; stream
    mode only), "fast-int8" (that graph quantised to int8 by ONNX Runtime, built at start;
    stream mode only), "int8" (int8 Linear layers) or "bf16" (bfloat16 matrix products)."""
    seed: int = 0
    """Seed of the per-window DDIM noise (the same offline and live)."""
    threads: int = 0
    """CPU threads of the networks (0: auto). Offline, auto is one per core. A stream runs
    everything else of a window (refinement, translation, body: small tensors) on one thread
    and, on auto, each window's network on 1 thread or every core, whichever was faster lately
    (:func:`thread_options`), so a busy core (the detector, a browser) slows the stream down
    instead of stalling it (docs/realtime.md)."""

    def __post_init__(self) -> None:
        def one_of(name: str, allowed: tuple) -> None:
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {list(allowed)}, got {getattr(self, name)!r}")

        one_of("method", METHOD_NAMES)
        one_of("mode", MODES)
        one_of("path", PATHS)
        one_of("translation", TRANSLATION_MODES)
        if self.translation_checkpoint is not None and self.translation != "learned":
            raise ValueError("translation_checkpoint is a learned network: it needs translation 'learned'")
        for name in ("spacing", "jdm_spacing"):
            if getattr(self, name) is not None:
                one_of(name, ("official", "trailing"))
        parse_body(self.body)
        if self.body_landmark_bias is not None:
            one_of("body_landmark_bias", tuple(DETECTOR_MODELS))
        for name, low in (("stride", 1), ("steps", 1), ("jdm_ddim_steps", 1), ("guided_steps", 0),
                          ("seed", None), ("threads", 0), ("smooth", 0)):
            v = getattr(self, name)
            if v is None and name in ("stride", "steps", "jdm_ddim_steps", "guided_steps"):
                continue
            if not isinstance(v, int) or isinstance(v, bool) or (low is not None and v < low):
                raise ValueError(f"{name} must be an integer" + (f" >= {low}" if low is not None else "")
                                 + f", got {v!r}")
        if self.smooth > 30:
            raise ValueError(f"smooth must be at most 30 frames, got {self.smooth}")
        if self.guidance is not None:
            check_guidance(self.guidance)
        for name in ("refine", "hinges", "imu_lock"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.path in ONNX_PATHS and self.mode != "stream":
            raise ValueError(f"path {self.path!r} (ONNX Runtime) runs the streaming engine: "
                             "use mode 'stream'")
        if self.path in ONNX_PATHS:  # fast-int8 also quantises the graph: onnx's model tools
            for need in ("onnxruntime",) + (("onnx",) if self.path == "fast-int8" else ()):
                if importlib.util.find_spec(need) is None:
                    raise ValueError(f"path {self.path!r} needs {need} (pip install 'diffcap[fast]')")

    @property
    def use_camera(self) -> bool:
        """Whether the method reads the camera (keypoints and calibration)."""
        return self.method not in CAMERA_FREE

    def resolved(self, window: int) -> CaptureConfig:
        """This config with its stride filled in and checked against the model's ``window``."""
        stride = self.stride if self.stride is not None else DEFAULT_STRIDE[self.mode]
        return replace(self, stride=check_stride(stride, window))

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


def network_threads(threads: int = 0) -> int:
    """``threads``, or for 0 the number of cores this process may run on."""
    if threads:
        return threads
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def thread_options(threads: int = 0, cores: int | None = None) -> list[int]:
    """The network thread counts a stream chooses between window by window: ``[threads]`` when
    set, else 1 and every core (``cores``, default this process's; only 1 on one core)."""
    if threads:
        return [threads]
    cores = cores or network_threads()
    return [1, cores] if cores > 1 else [1]


def resolve_checkpoint(checkpoint: str | Path | None) -> Path:
    """The checkpoint folder: the shipped model by default; a training run folder's ``checkpoint``."""
    from diffcap.models.checkpoint import checkpoint_dir
    from diffcap.models.shipped import shipped_checkpoint

    return checkpoint_dir(checkpoint if checkpoint else shipped_checkpoint())


class Pipeline:
    """A model (or method models) and a resolved :class:`CaptureConfig`.

    ``refine_defaults`` are the refinement settings to apply when ``config.refine`` is on; None
    takes the ones the checkpoint was made with (``model.capture_defaults["refine"]``), and a
    checkpoint without them is not refined.
    """

    def __init__(self, models: Models, config: CaptureConfig | None = None, *, name: str = "",
                 refine_defaults: RefineConfig | None = None):
        cfg = config or CaptureConfig()
        try:
            self.model = model_for(cfg.method, models)
        except ValueError as e:
            raise InputError(name or "model", str(e)) from None
        if cfg.mode == "stream" and not isinstance(self.model, TwoStageModel):
            raise InputError(name or "model", f"mode 'stream' runs DiffCap models, not {cfg.method}")
        self.models = models
        try:
            self.config = cfg.resolved(self.model.config.window)
        except ValueError as e:
            raise InputError(name or "capture", str(e)) from None
        # The translation network is read now (once per process), so that a bad
        # --translation-checkpoint is refused before any capture, not after its diffusion.
        load_translation(self.config.translation, self.config.translation_checkpoint)
        self.name = name
        # The stream's own work between the network calls is small-tensor code that loses from
        # a second thread; its eager network calls take the threads back (StreamingEngine).
        # Offline capture chooses the network threads call by call (every core first) and runs
        # the work between the calls on the count they found fastest once they have compared
        # (one thread before): a second thread helps its sequence-long batches on idle cores,
        # and every thread stalls when another process computes on a core (NetworkThreads).
        torch.set_num_threads(1)
        self.net_threads = NetworkThreads(thread_options(cfg.threads)[::-1])
        self.sampler = self._sampler()
        self.refine = self._refine(refine_defaults)
        self.rest_directions, self.rest_lengths = _rest_body_of(self.model, models,
                                                                f"{self.name or 'model'}: config.json")
        kind, _ = parse_body(self.config.body)  # a body file is read once, and refused before any capture
        self.fixed_body = (pooled_body([body_from_capture(p) for p in body_files(self.config.body)],
                                       where=self.config.body) if kind == "file" else None)
        self.net = self.model
        self._graphs: dict[bool, object] = {}  # the fast paths' ONNX window graph, by camera use
        if cfg.path == "int8":
            from diffcap.models.quantize import to_int8

            self.net = to_int8(self.model)

    @classmethod
    def load(cls, checkpoint: str | Path | None, config: CaptureConfig | None = None) -> Pipeline:
        """The pipeline of the checkpoint folder (the shipped model by default)."""
        from diffcap.models.baselines import load_method

        path = resolve_checkpoint(checkpoint)
        try:
            model = load_method(path)
        except (ValueError, OSError) as e:
            raise InputError(path, f"cannot load checkpoint: {e}") from None
        return cls(model, config, name=str(path))

    # -- decided once ---------------------------------------------------------------------------
    def _sampler(self) -> DdimSampler:
        cfg, sampler_cfg = self.config, self.model.config.sampler
        is_diffcap = isinstance(self.model, TwoStageModel)
        for name in ("guidance", "jdm_ddim_steps", "guided_steps", "jdm_spacing"):
            if getattr(cfg, name) is not None and not is_diffcap:
                raise InputError(self.name or "model", f"{name} applies to DiffCap models, not to a baseline")
        over: dict = {}
        if not is_diffcap:  # a baseline samples both stages with one sampler, unguided
            over.update(jdm_ddim_steps=None, jdm_spacing=None, guided_steps=None)
        if cfg.guidance is not None:
            over["guidance"] = cfg.guidance
        if cfg.steps is not None:  # both models, as the paper's K
            over.update(num_steps=cfg.steps, jdm_ddim_steps=None)
        if cfg.jdm_ddim_steps is not None:
            over["jdm_ddim_steps"] = cfg.jdm_ddim_steps
        if cfg.spacing is not None:  # both models, like ``steps``
            over.update(spacing=cfg.spacing, jdm_spacing=None)
        if cfg.jdm_spacing is not None:
            over["jdm_spacing"] = cfg.jdm_spacing
        if cfg.guided_steps is not None:
            over["guided_steps"] = cfg.guided_steps
        # One replace: steps and spacing are checked together (37 trailing steps exist, 37
        # official ones do not).
        try:
            sampler_cfg = replace(sampler_cfg, **over)
        except ValueError as e:
            raise InputError(self.name or "model", f"sampling: {e}") from None
        return DdimSampler.from_config(sampler_cfg)

    def _refine(self, defaults: RefineConfig | None) -> RefineConfig | None:
        if not self.config.refine or self.config.method != "diffcap":
            return None
        if defaults is not None:
            return defaults
        block = getattr(self.model, "capture_defaults", {}).get("refine")
        return None if block is None else RefineConfig(**block)

    @property
    def guidance(self) -> float:
        """The guidance scale a capture with the camera applies (1 where guidance does not apply)."""
        return self.sampler.guidance if self.config.method == "diffcap" else 1.0

    @property
    def guided_steps(self) -> int:
        """How many of the JDM's steps apply the guidance (two network passes each)."""
        s = self.sampler.jdm
        return sum(s.guided_at(int(t)) for t in s.timesteps) if self.guidance != 1.0 else 0

    def offsets(self, rest_offsets: np.ndarray | torch.Tensor | None) -> tuple[torch.Tensor | None, str]:
        """The rest offsets (24, 3) metres the pose is built on, and what they are ("recording",
        "neutral", "height:M"), from the source's own ``rest_offsets`` (None: it has none);
        (None, "estimate", "height:M" or "file:...") when they are estimated from the capture's
        data or read from earlier captures (never from ``rest_offsets``; "height:M" at that
        measured stature)."""
        kind, _ = parse_body(self.config.body)
        if kind in ("estimate", "height", "file"):
            return None, self.config.body
        neutral = Skeleton.smpl_neutral().offsets
        if kind == "recording" and rest_offsets is not None:
            return torch.as_tensor(np.asarray(rest_offsets), dtype=torch.float32), "recording"
        return neutral, "neutral"

    def applied(self, camera: bool = True, body: str | None = None) -> dict:
        """The settings a capture really used: recorded in eval JSON and capture meta."""
        cfg = self.config
        on_camera = camera and cfg.use_camera
        return {
            "model": self.name, "method": cfg.method, "mode": cfg.mode, "stride": cfg.stride,
            "steps": self.sampler.num_steps, "jdm_ddim_steps": self.sampler.jdm.num_steps,
            "timesteps": self.sampler.timesteps.tolist(),
            "jdm_timesteps": self.sampler.jdm.timesteps.tolist(),
            "guided_steps": self.guided_steps if on_camera else 0,
            "guidance": self.guidance if on_camera else 1.0,
            "refine": None if self.refine is None or not on_camera else self.refine.to_dict(),
            "body": body or cfg.body, "translation": cfg.translation,
            "translation_checkpoint": cfg.translation_checkpoint, "path": cfg.path, "seed": cfg.seed,
            "smooth": cfg.smooth, "hinges": self.holds_hinges, "body_proportions": cfg.body_proportions,
            "imu_lock": self.locks_imus,
            "body_gait": cfg.body_gait,
        }  # fmt: skip

    # -- the two calls --------------------------------------------------------------------------
    def capture(self, rec: Recording, where: str = "recording") -> Capture:
        """Capture a whole Recording (offline modes batched, "stream" frame by frame); ``where``
        names it in errors (its file)."""
        if abs(rec.fps - FPS) > 1e-3:  # the networks, the blend and the translation are 60 fps
            raise InputError(where, f"recorded at {rec.fps:g} fps; the model runs at {FPS:g} fps "
                             "(resample the streams to 60 fps first)")
        offsets, _ = self.offsets(rec.rest_offsets)
        if self.config.mode == "stream":
            return self._capture_stream(rec, offsets)
        body = None
        if offsets is None:
            camera = self.config.method not in CAMERA_FREE and has_camera(rec)
            body = self._body_estimator(*((rec.K, rec.cam_R, rec.cam_t) if camera else ()), fps=rec.fps)
        with bf16_networks(self.config.path == "bf16"), network_threads_of(self.net_threads):
            cap = capture_method(
                self.config.method, self._net_models(), rec, stride=self.config.stride,
                mode=self.config.mode, seed=self.config.seed, sampler=self.sampler,
                translation=self.config.translation,
                translation_checkpoint=self.config.translation_checkpoint, refine=self.refine,
                offsets=offsets, body=body, imu_lock=self.config.imu_lock,
            )  # fmt: skip
            if self.config.smooth or self.holds_hinges:
                with between_network_calls():
                    if self.config.smooth:
                        cap.local_rot = smooth_rotations(cap.local_rot, self.config.smooth)
                    if self.holds_hinges:
                        cap.local_rot = hold_elbow_hinges(cap.local_rot)
                    cap.joints = rebuilt_joints(cap.local_rot, cap.offsets, cap.trans)
        return cap

    @property
    def locks_imus(self) -> bool:
        """Whether captures put the sensed bones on their IMUs (``imu_lock``, DiffCap methods only:
        :func:`~diffcap.inference.methods.capture_method` applies it to those alone)."""
        return self.config.imu_lock and self.config.method in DIFFCAP_METHODS

    @property
    def holds_hinges(self) -> bool:
        """Whether captures hold the elbows to their hinges (``hinges``, DiffCap models only)."""
        return self.config.hinges and isinstance(self.model, TwoStageModel)

    def stream(self, K, cam_R=None, cam_t=None, fps: float = 60.0, rest_offsets=None,
               use_camera: bool = True):
        """A streaming engine for one live source: ``K`` its intrinsics (pixels), ``cam_R``,
        ``cam_t`` its world -> camera extrinsics (None: uncalibrated), ``rest_offsets`` its
        skeleton if it sent one (metres; used only with body "recording"), ``use_camera``
        False: an IMU-only source, captured as ``diffcap-no-camera``."""
        return self._engine(K, cam_R, cam_t, fps, self.offsets(rest_offsets)[0], use_camera)

    def _engine(self, K, cam_R, cam_t, fps: float, offsets: torch.Tensor | None, use_camera: bool):
        """The streaming engine on already resolved ``offsets`` (None: estimated as it streams)."""
        from diffcap.inference.streaming import StreamingEngine

        if not isinstance(self.model, TwoStageModel):
            raise InputError(self.name or "model", "live capture needs a DiffCap model, not a baseline")
        cfg, refine = self.config, self.refine
        if not use_camera and cfg.use_camera:
            cfg, refine = replace(cfg, method="diffcap-no-camera"), None
        body = None
        if offsets is None:
            camera = use_camera and cfg.use_camera and cam_R is not None and cam_t is not None
            body = self._body_estimator(*((K, cam_R, cam_t) if camera else ()), fps=fps)
        fast = None
        if cfg.path in ONNX_PATHS:  # exported (and quantised) once, shared by every stream
            if cfg.use_camera not in self._graphs:
                from diffcap.inference.streaming import window_graph

                self._graphs[cfg.use_camera] = window_graph(self.model, self.sampler, cfg)
            fast = self._graphs[cfg.use_camera]
        return StreamingEngine(self.model, K, cfg, refine=refine, sampler=self.sampler, offsets=offsets,
                               fps=fps, cam_R=cam_R, cam_t=cam_t, net=self.net, body=body, fast=fast)

    def _body_estimator(self, *camera, fps: float = 60.0) -> BodyEstimator | FixedBody:
        """A fresh body estimate for one capture or stream: this capture's settings, the
        checkpoint's rest directions and prior lengths (``capture.rest_directions``,
        ``capture.rest_lengths``; the neutral body's where it has none); ``camera`` (K, cam_R,
        cam_t) or nothing. With a body file, that body fixed, the root walking on the estimate."""
        kind, stature = parse_body(self.config.body)
        cfg = BodyEstimateConfig(proportions=self.config.body_proportions, gait=self.config.body_gait,
                                 stature_m=stature if kind == "height" else None,
                                 landmark_bias=self.config.body_landmark_bias)
        own = BodyEstimator(*camera, config=cfg, directions=self.rest_directions, lengths=self.rest_lengths,
                            fps=fps)
        return own if self.fixed_body is None else FixedBody(self.fixed_body, own)

    def _net_models(self) -> Models:
        """The models the path runs: the int8 copy in place of the method's own model."""
        if self.net is self.model:
            return self.models
        others = dict(self.models) if isinstance(self.models, Mapping) else {}
        return others | {self.config.method: self.net}  # the right operand wins: the int8 net

    def _capture_stream(self, rec: Recording, offsets: torch.Tensor | None) -> Capture:
        camera = self.config.use_camera and has_camera(rec)
        eng = self._engine(rec.K, rec.cam_R if camera else None, rec.cam_t if camera else None, rec.fps,
                           offsets, use_camera=True)
        outs = [eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
                for t in range(rec.num_frames)]
        outs.append(eng.flush())
        return concat_captures([o for o in outs if o is not None], rec.fps)


def concat_captures(parts: list[Capture], fps: float) -> Capture:
    """Consecutive capture slices (a stream's outputs) as one capture."""
    if not parts:
        raise ValueError("no poses to join")
    apart = [p.disagreement_mm for p in parts]
    return Capture(*(torch.cat([getattr(p, k) for p in parts]) for k in
                     ("local_rot", "joints", "trans", "jdm_joints")), fps=fps,
                   offsets=parts[-1].offsets, body=parts[-1].body,
                   disagreement_mm=None if any(a is None for a in apart) else torch.cat(apart))
