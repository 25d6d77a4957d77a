"""Capture conditions: what a 2D keypoint detector reports for 3D landmarks seen by a camera.

Every condition but ``oracle`` starts from the detector model of :mod:`diffcap.sensors.detector`
(measured on real MediaPipe detections, ``docs/detector.md``): ``clean`` is that detector on a
camera that sees the subject; ``noisy[:SIGMA]`` adds white noise, ``occluded`` moving occluders,
``out-of-view`` the subject leaving the image; the faults ``wrong-person[:FRACTION]`` and
``swap-legs[:FRACTION]`` force a stretch where someone else is detected, or where left and right
leg are swapped. ``oracle`` is the paper's synthesis protocol: the skeleton's own joints with
the official N(0, 0.003 (1 - conf)) noise, and an exact camera (what ``clean`` was before the
detector model). Rules shared by all: a point behind the camera or outside the image has
confidence 0; when fewer than ``min_visible`` landmarks are in view the detector finds no one
and all 33 are 0 (a missed detection); a confidence-0 point has pixel (0, 0). All randomness
comes from the generator, and draws common to every condition come first, so ``noisy`` is
``clean`` plus noise and ``clean`` is ``oracle``'s draws plus the detector's.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import NamedTuple

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from diffcap.indices import FPS, NUM_KPTS
from diffcap.sensors._signals import fill_nearest, smooth_in_time, smooth_normal, uniform
from diffcap.sensors.camera import Camera
from diffcap.sensors.detector import (
    MEDIAPIPE_STUDIO,
    DetectorDraw,
    DetectorModel,
    Stretches,
    delayed,
    detector_errors,
    draw_detector,
    other_person,
    swap_legs,
)
from diffcap.sensors.keypoints import (
    FACE_LANDMARKS,
    FOOT_LANDMARKS,
    HAND_LANDMARKS,
    LIMB_LANDMARKS,
)

#: Depth (metres) below which a landmark is treated as behind the camera.
MIN_DEPTH_M = 0.05


@dataclass(frozen=True)
class OcclusionConfig:
    """Occluders (discs and rectangles) that cross the subject one after another.

    Positions are relative to the subject's smoothed image bounding box so that an occluder
    reliably passes over the body: it enters at one side, leaves at the other. Hidden points
    get a low confidence and a wrong position that drifts, as a detector guesses them.
    """

    duration_s: tuple[float, float] = (1.0, 3.0)
    """Time one occluder takes to cross the body, seconds."""
    gap_s: tuple[float, float] = (1.25, 4.0)
    """Time between one occluder leaving and the next arriving, seconds."""
    size: tuple[float, float] = (0.3, 0.5)
    """Occluder diameter (or square-equivalent side) as a fraction of the bbox scale max(w, h)."""
    hidden_conf: tuple[float, float] = (0.0, 0.4)
    """Confidence range of hidden points."""
    hallucination: float = 0.12
    """Std of the wrong-position offset of hidden points, fraction of the bbox scale."""
    drift_s: float = 0.5
    """Correlation time of that offset's drift, seconds."""


@dataclass(frozen=True)
class OutOfViewConfig:
    """Stretches where an image edge sweeps over the subject, who then stays out of view.

    Equivalent to the subject leaving the frame of a static camera: the visible region shrinks
    past the body and comes back. Pixel coordinates stay those of the static camera, so the
    recorded K / R / t remain valid for every point that is still seen.
    """

    fraction: float = 0.35
    """Share of the clip spent fully out of view (each stretch draws 0.85-1.15 times it)."""
    period_s: float = 8.0
    """Average spacing of the stretches, seconds: a clip of T s gets round(T / period) of them."""
    sweep_s: float = 0.5
    """Time the edge takes to cross the body when leaving and when coming back, seconds."""


@dataclass(frozen=True)
class KeypointCondition:
    """One capture condition; noise sizes are on the camera's Z=1 plane (metres per metre)."""

    name: str
    noise_sigma: float = 0.0
    """Extra white Gaussian noise, std on the Z=1 plane."""
    detector_noise: float = 0.003
    """Detector-like noise N(0, detector_noise * (1 - conf)) on the Z=1 plane (official)."""
    conf_limbs: tuple[float, float] = (0.85, 1.0)
    """Confidence range of torso and limb landmarks (shoulders ... ankles)."""
    conf_extremities: tuple[float, float] = (0.75, 0.95)
    """Confidence range of face, hand and foot landmarks, which MediaPipe is less sure of."""
    conf_corr_s: float = 1.0
    """Correlation time of the confidences' slow wandering inside their range, seconds."""
    min_visible: int = 8
    """Fewer landmarks than this in view means no detection at all."""
    detector: DetectorModel | None = None
    """The detector's errors (bias, drift, gross errors, misses, clock, calibration); None: the
    landmarks themselves (``oracle``)."""
    occlusion: OcclusionConfig | None = None
    out_of_view: OutOfViewConfig | None = None
    description: str = field(default="", compare=False)


#: Fault stretches the ``wrong-person`` and ``swap-legs`` conditions force (FRACTION: share of the clip).
WRONG_PERSON = Stretches(chance=1.0, fraction=(0.4, 0.4))
SWAP_LEGS = Stretches(chance=1.0, fraction=(0.3, 0.3), per_min=6.0)

CONDITIONS: dict[str, KeypointCondition] = {
    "oracle": KeypointCondition(
        "oracle", description="the skeleton's own joints, ~0.3 px noise, exact camera (paper protocol)"
    ),
    "clean": KeypointCondition(
        "clean", detector=MEDIAPIPE_STUDIO, description="a real detector's errors, subject in view"
    ),
    "noisy": KeypointCondition(
        "noisy", detector=MEDIAPIPE_STUDIO, noise_sigma=0.05, description="clean + Gaussian noise, Z=1 plane"
    ),
    "occluded": KeypointCondition(
        "occluded", detector=MEDIAPIPE_STUDIO, occlusion=OcclusionConfig(),
        description="clean + moving occluders hide body parts",
    ),
    "out-of-view": KeypointCondition(
        "out-of-view", detector=MEDIAPIPE_STUDIO, out_of_view=OutOfViewConfig(),
        description="clean + the subject leaves the image",
    ),
    "wrong-person": KeypointCondition(
        "wrong-person", detector=replace(MEDIAPIPE_STUDIO, wrong_person=WRONG_PERSON),
        description="clean + someone else takes the detection for 40 % of the clip",
    ),
    "swap-legs": KeypointCondition(
        "swap-legs", detector=replace(MEDIAPIPE_STUDIO, swap_legs=SWAP_LEGS),
        description="clean + left and right leg swapped for 30 % of the clip",
    ),
}
CONDITION_NAMES: tuple[str, ...] = tuple(CONDITIONS)
#: Conditions that take a parameter after a colon, and what it sets.
PARAMETERS = {"noisy": "noise std on the Z=1 plane", "wrong-person": "share of the clip",
              "swap-legs": "share of the clip"}


def check_condition_names(names) -> tuple[str, ...]:
    """``names`` as a tuple if it is a non-empty list of plain condition names, else ValueError."""
    names = tuple(names)
    unknown = sorted(set(names) - set(CONDITION_NAMES))
    if unknown or not names:
        raise ValueError(f"conditions {list(names)}: give one or more of {list(CONDITION_NAMES)}")
    return names


def get_condition(spec: str | KeypointCondition) -> KeypointCondition:
    """A condition by name; ``"noisy:0.1"`` sets the noise std on the Z=1 plane,
    ``"wrong-person:0.6"`` / ``"swap-legs:0.6"`` the share of the clip the fault covers."""
    if isinstance(spec, KeypointCondition):
        return spec
    name, _, arg = spec.partition(":")
    if name not in CONDITIONS:
        raise ValueError(f"unknown condition {spec!r}; choose one of {', '.join(CONDITION_NAMES)}")
    cond = CONDITIONS[name]
    if not arg:
        return cond
    if name not in PARAMETERS:
        raise ValueError(f"condition {name!r} takes no parameter (got {spec!r})")
    try:
        value = float(arg)
    except ValueError as e:
        raise ValueError(f"{PARAMETERS[name]} in {spec!r} is not a number") from e
    if name == "noisy":
        if not value >= 0:
            raise ValueError(f"noise level in {spec!r} must be >= 0")
        return replace(cond, name=spec, noise_sigma=value)
    if not 0 < value <= 1:
        raise ValueError(f"share of the clip in {spec!r} must be in (0, 1]")
    assert cond.detector is not None
    field_name = name.replace("-", "_")
    stretches = replace(getattr(cond.detector, field_name), fraction=(value, value))
    return replace(cond, name=spec, detector=replace(cond.detector, **{field_name: stretches}))


def _subject_box(
    uv: Float[Tensor, "time 33 2"], ok: Bool[Tensor, "time 33"], fps: float
) -> tuple[Float[Tensor, "time 2"], Float[Tensor, "time 2"]]:
    """Smoothed per-frame bbox (min corner, max corner, pixels) of the points in front."""
    big = torch.finfo(uv.dtype).max
    lo = torch.where(ok[..., None], uv, big).amin(1)
    hi = torch.where(ok[..., None], uv, -big).amax(1)
    any_ok = ok.any(1)
    if not bool(any_ok.any()):
        zero = torch.zeros(uv.shape[0], 2, dtype=uv.dtype)
        return zero, zero + 1.0
    box = fill_nearest(torch.cat([lo, hi], 1), any_ok)
    box = smooth_in_time(box, 0.2 * fps)
    return box[:, :2], box[:, 2:]


def _occlusion_mask(
    uv: Float[Tensor, "time 33 2"],
    lo: Float[Tensor, "time 2"],
    hi: Float[Tensor, "time 2"],
    cfg: OcclusionConfig,
    fps: float,
    g: torch.Generator,
) -> Bool[Tensor, "time 33"]:
    """True where a landmark's true image position lies under an occluder."""
    frames = uv.shape[0]
    centre, half = (lo + hi) / 2, ((hi - lo) / 2).clamp_min(1.0)
    scale = 2 * half.amax(-1)
    hidden = torch.zeros(frames, NUM_KPTS, dtype=torch.bool)
    # The first occluder arrives within the first 30 % of the clip, so short clips get one too.
    t = float(uniform(g, 0.0, min(cfg.gap_s[1], 0.3 * frames / fps))) * fps
    while t < frames:
        length = float(uniform(g, *cfg.duration_s)) * fps
        radius_frac = float(uniform(g, *cfg.size)) / 2
        is_disc = bool(torch.rand((), generator=g) < 0.5)
        aspect = float(uniform(g, 0.5, 2.0)) ** 0.5  # sqrt of width / height (rectangles)
        side = 1.0 if bool(torch.rand((), generator=g) < 0.5) else -1.0
        y0, y1 = (float(v) for v in uniform(g, -0.8, 0.8, 2))
        a, b = int(t), min(frames, int(t + length) + 1)
        p = ((torch.arange(a, b, dtype=uv.dtype) - t) / length).clamp(0, 1)
        r = radius_frac * scale[a:b]
        cx = centre[a:b, 0] + side * (2 * p - 1) * (half[a:b, 0] + r)
        cy = centre[a:b, 1] + (y0 + (y1 - y0) * p) * half[a:b, 1]
        dx, dy = uv[a:b, :, 0] - cx[:, None], uv[a:b, :, 1] - cy[:, None]
        if is_disc:
            inside = dx.square() + dy.square() < r[:, None].square()
        else:
            inside = (dx.abs() < r[:, None] * aspect) & (dy.abs() < r[:, None] / aspect)
        hidden[a:b] |= inside
        t += length + float(uniform(g, *cfg.gap_s)) * fps
    return hidden


def _out_of_view_mask(
    uv: Float[Tensor, "time 33 2"],
    lo: Float[Tensor, "time 2"],
    hi: Float[Tensor, "time 2"],
    cfg: OutOfViewConfig,
    fps: float,
    g: torch.Generator,
) -> Bool[Tensor, "time 33"]:
    """False where a landmark lies beyond the sweeping image edge of an out-of-view stretch."""
    frames = uv.shape[0]
    seconds = torch.arange(frames, dtype=uv.dtype) / fps
    duration = frames / fps
    count = max(1, round(duration / cfg.period_s))
    segment = duration / count
    seen = torch.ones(frames, NUM_KPTS, dtype=torch.bool)
    width = hi[:, 0] - lo[:, 0]
    margin = 0.05 * (hi - lo).amax(-1)
    for i in range(count):
        plateau = cfg.fraction * segment * float(uniform(g, 0.85, 1.15))
        total = plateau + 2 * cfg.sweep_s
        start = i * segment + float(uniform(g, 0.0, max(segment - total, 0.0)))
        leave_right = bool(torch.rand((), generator=g) < 0.5)
        # progress 0 -> 1 while the edge crosses the body, 1 while out, back to 0 on return
        s = seconds - start
        prog = torch.minimum(s, total - s).div(max(cfg.sweep_s, 1e-6)).clamp(0, 1)
        active = prog > 0
        travel = prog * (width + 2 * margin)
        x = uv[..., 0]
        if leave_right:  # the right border moves left over the body
            inside = x < (hi[:, 0] + margin - travel)[:, None]
        else:
            inside = x > (lo[:, 0] - margin + travel)[:, None]
        seen &= inside | ~active[:, None]
    return seen


def _base_confidence(
    frames: int, cond: KeypointCondition, fps: float, g: torch.Generator
) -> Float[Tensor, "time 33"]:
    """Slowly wandering confidences, uniform over each landmark group's range."""
    z = smooth_normal(frames, (NUM_KPTS,), cond.conf_corr_s * fps, g)
    u = 0.5 * (1 + torch.erf(z / 2**0.5))  # normal CDF: marginally U(0, 1), still smooth
    lo = torch.full((NUM_KPTS,), cond.conf_limbs[0])
    hi = torch.full((NUM_KPTS,), cond.conf_limbs[1])
    other = list(FACE_LANDMARKS + HAND_LANDMARKS + FOOT_LANDMARKS)
    lo[other], hi[other] = cond.conf_extremities
    return lo + (hi - lo) * u


class Detections(NamedTuple):
    """What :func:`detect` returns: the detections and the detector's draw behind them."""

    kp2d: Float[Tensor, "time 33 3"]
    """Pixel x, pixel y, confidence in [0, 1]."""
    draw: DetectorDraw | None
    """The sequence's detector errors (clock offset, calibration, ...); None under ``oracle``."""


def detect(
    landmarks_world: Float[Tensor, "time 33 3"],
    camera: Camera,
    condition: str | KeypointCondition,
    generator: torch.Generator,
    fps: float = FPS,
) -> Detections:
    """Detections of world landmarks (metres) by ``camera`` (the true one) under ``condition``."""
    cond = get_condition(condition)
    frames = landmarks_world.shape[0]
    # Synthesis runs on the CPU, where the generator lives.
    truth = landmarks_world.detach().to("cpu", torch.float32)
    conf = _base_confidence(frames, cond, fps, generator)
    shape = (frames, NUM_KPTS, 2)
    jitter = torch.randn(*shape, generator=generator) * (cond.detector_noise * (1 - conf))[..., None]
    extra = torch.randn(*shape, generator=generator) * cond.noise_sigma
    draw = None
    points = truth
    if cond.detector is not None:
        # The detector draws from a generator of its own: its parts can change without moving
        # the draws of the occluders that follow.
        seed = int(torch.randint(0, 2**62, (), generator=generator))
        draw = draw_detector(cond.detector, frames, fps, torch.Generator().manual_seed(seed))
        truth = delayed(truth, draw.clock_offset_frames)
        if bool(draw.wrong_person.any()):
            wrong = draw.wrong_person[:, None, None]
            truth = torch.where(wrong, other_person(truth, draw, camera), truth)
        points = truth + detector_errors(draw, truth, camera)
        if bool(draw.swap_legs.any()):
            truth, points = swap_legs(truth, draw.swap_legs), swap_legs(points, draw.swap_legs)
    cam = camera.to_camera(truth)
    front = cam[..., 2] > MIN_DEPTH_M
    xy = cam[..., :2] / cam[..., 2:].clamp_min(MIN_DEPTH_M)
    uv_true = camera.z1_to_pixels(xy)
    if points is not truth:
        seen = camera.to_camera(points)
        front_seen = seen[..., 2] > MIN_DEPTH_M
        xy_seen = seen[..., :2] / seen[..., 2:].clamp_min(MIN_DEPTH_M)
    else:
        front_seen, xy_seen = front, xy
    uv = camera.z1_to_pixels(xy_seen + jitter + extra)
    in_view = front & camera.in_image(uv_true)

    if cond.occlusion is not None or cond.out_of_view is not None:
        lo, hi = _subject_box(uv_true, front, fps)
    if cond.occlusion is not None:
        occ = cond.occlusion
        hidden = _occlusion_mask(uv_true, lo, hi, occ, fps, generator) & in_view
        scale = (hi - lo).amax(-1)[:, None, None]
        wander = smooth_normal(frames, (NUM_KPTS, 2), occ.drift_s * fps, generator)
        uv = torch.where(hidden[..., None], uv + wander * occ.hallucination * scale, uv)
        low = uniform(generator, *occ.hidden_conf, frames, NUM_KPTS)
        conf = torch.where(hidden, low, conf)
    if cond.out_of_view is not None:
        in_view &= _out_of_view_mask(uv_true, lo, hi, cond.out_of_view, fps, generator)

    detected = in_view.sum(-1) >= cond.min_visible
    if draw is not None:
        detected &= ~draw.missed
    keep = in_view & front_seen & detected[:, None] & camera.in_image(uv)
    conf = torch.where(keep, conf, 0.0)
    uv = torch.where((conf > 0)[..., None], uv, 0.0)
    return Detections(torch.cat([uv, conf[..., None]], -1).to(torch.float32), draw)


def synthesize_keypoints(
    landmarks_world: Float[Tensor, "time 33 3"],
    camera: Camera,
    condition: str | KeypointCondition,
    generator: torch.Generator,
    fps: float = FPS,
) -> Float[Tensor, "time 33 3"]:
    """MediaPipe-like detections of world landmarks (metres): pixel x, pixel y, conf in [0, 1]."""
    return detect(landmarks_world, camera, condition, generator, fps).kp2d


def condition_stats(
    kp2d: Float[Tensor, "time 33 3"],
    image_size: tuple[int, int],
    hidden_below: float = 0.5,
    out_below: float = 0.3,
) -> dict[str, float]:
    """Summary of detections (pixels + conf) for tests and logs; fractions are of all frames.

    ``limb_hidden``: some limb landmark (shoulder/elbow/wrist, hip/knee/ankle) has conf below
    ``hidden_below``; ``out_of_view``: mean confidence below ``out_below`` (no detection
    included); ``outside_image``: share of confident points outside the image (should be 0).
    """
    conf = kp2d[..., 2]
    frames = max(1, conf.shape[0])
    limb_hidden = (conf[:, list(LIMB_LANDMARKS)] < hidden_below).any(-1)
    out = conf.mean(-1) < out_below
    seen = conf > 0
    u, v = kp2d[..., 0], kp2d[..., 1]
    outside = seen & ((u < 0) | (u >= image_size[0]) | (v < 0) | (v >= image_size[1]))
    in_view = ~out
    return {
        "frames": float(conf.shape[0]),
        "limb_hidden": float(limb_hidden.sum()) / frames,
        "limb_hidden_in_view": float((limb_hidden & in_view).sum()) / max(1, int(in_view.sum())),
        "out_of_view": float(out.sum()) / frames,
        "no_detection": float((~seen.any(-1)).sum()) / frames,
        "mean_conf": float(conf.mean()) if conf.numel() else 0.0,
        "outside_image": float(outside.sum()) / max(1, int(seen.sum())),
    }
