"""A keypoint detector model measured on real detections (``docs/detector.md``).

:data:`MEDIAPIPE_STUDIO` follows the REFERENCE table "A real detector, measured" (MediaPipe
Pose heavy on 1080p studio video against optical markers). Per sequence it draws, all seeded:

- per landmark and axis a constant bias, in the body's heading frame (lateral toward the
  landmark's own side, up, forward), metres at the landmark's depth;
- a time-correlated error on top: a stationary AR(1) (discrete Ornstein-Uhlenbeck) process per
  landmark and axis, autocorrelation ``exp(-lag / corr_frames)``;
- gross errors (short events of 30-80 cm in the image plane, high confidence), missed frames
  in runs, a wrong-person stretch (someone else takes the detection), left/right leg swaps;
- a clock offset of the video against the IMUs (fractional frames, either sign) and the
  calibration error a real calibration leaves (focal, camera rotation).

Face, hand and foot points ride on a carrier landmark (nose, wrist, ankle) and add a small
error of their own, so a hand follows its wrist's error as a real detector's does.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from diffcap.geometry import axis_angle_to_matrix, matrix_to_axis_angle
from diffcap.indices import MEDIAPIPE_INDEX, MEDIAPIPE_NAMES, NUM_KPTS
from diffcap.sensors._signals import ar1_normal, uniform
from diffcap.sensors.camera import Camera


@dataclass(frozen=True)
class LandmarkError:
    """Error of one landmark group in the heading frame (lateral / up / forward), cm."""

    bias_median: tuple[float, float, float]
    """Median of the per-sequence constant bias, cm."""
    bias_spread: tuple[float, float, float]
    """Standard deviation of that bias between sequences, cm."""
    sd: float
    """Standard deviation of the time-varying error, cm per axis."""
    corr_frames: float
    """Correlation time of the time-varying error: its autocorrelation falls to 1/e, frames at 60 fps."""


@dataclass(frozen=True)
class GrossErrors:
    """Short events where one landmark lands far off (a limb mistaken for another, a flip)."""

    rate: float = 0.005
    """Share of a landmark's frames inside an event (REFERENCE: 0-1 % of confident landmarks)."""
    frames: tuple[int, int] = (1, 6)
    """Event length range, frames."""
    size_m: tuple[float, float] = (0.3, 0.8)
    """Offset in the image plane at the landmark's depth, metres (REFERENCE: > 25 cm)."""


@dataclass(frozen=True)
class Misses:
    """Whole frames without a detection, in runs."""

    chance: float = 0.25
    """Share of views that have any (REFERENCE: none on most views)."""
    runs_per_min: float = 2.0
    """Rate of runs on such a view, per minute (Poisson)."""
    run_s: tuple[float, float] = (0.05, 0.5)
    """Run length range, seconds."""


@dataclass(frozen=True)
class Stretches:
    """Stretches of a clip where the detector reports something other than the subject."""

    chance: float = 0.0
    """Share of sequences that have them."""
    fraction: tuple[float, float] = (0.3, 0.3)
    """Share of the clip they cover together."""
    per_min: float = 0.0
    """Stretches per minute (at least one); 0: a single contiguous stretch."""


@dataclass(frozen=True)
class DetectorModel:
    """A 2D keypoint detector's errors; lengths in cm at the landmark's depth, times at 60 fps."""

    name: str
    shoulders: LandmarkError
    elbows: LandmarkError
    wrists: LandmarkError
    hips: LandmarkError
    knees: LandmarkError
    ankles: LandmarkError
    head: LandmarkError
    """The nose, which carries the whole face (not in the REFERENCE table: assumed)."""
    face: LandmarkError
    """Each other face point on top of the nose's error (assumed)."""
    hands: LandmarkError
    """Pinky, index, thumb on top of their wrist's error (assumed)."""
    feet: LandmarkError
    """Heel, foot index on top of their ankle's error (assumed)."""
    gross: GrossErrors = GrossErrors()
    misses: Misses = Misses()
    wrong_person: Stretches = Stretches()
    """Someone else (a second person, a reflection) takes the detection, with high confidence."""
    wrong_person_offset_m: tuple[float, float] = (0.8, 2.0)
    """How far beside the subject the other person stands, metres."""
    swap_legs: Stretches = Stretches()
    """The detector swaps left and right leg (knee, ankle, heel, foot index; not the hips)."""
    clock_offset_frames: tuple[float, float] = (1.0, 3.0)
    """Video against IMU clock offset, magnitude range in frames at 60 fps (either sign)."""
    focal_error: float = 0.03
    """The stored focal length is off by up to this fraction (uniform, either sign)."""
    rotation_error_deg: float = 2.0
    """The stored camera rotation is off by up to this angle about a random axis, degrees."""
    description: str = field(default="", compare=False)


def _e(median, spread, sd, corr) -> LandmarkError:
    return LandmarkError(tuple(median), tuple(spread), float(sd), float(corr))


#: MediaPipe Pose (heavy) on 1080p studio video at 4-6 m, from the REFERENCE table: medians and
#: spreads are the middles of the table's ranges (the same for left and right), sd the middle
#: of the per-axis range, corr_frames the middle of the correlation times.
MEDIAPIPE_STUDIO = DetectorModel(
    name="mediapipe-studio",
    shoulders=_e((0.2, -1.25, -0.35), (1.25, 2.3, 1.4), 2.5, 65),
    elbows=_e((-0.8, 1.1, -0.1), (1.4, 1.2, 1.2), 2.45, 18),
    wrists=_e((-0.3, 0.0, 0.25), (1.45, 1.0, 1.7), 2.5, 9),
    hips=_e((0.0, 0.45, -0.45), (1.4, 1.25, 1.5), 2.35, 67),
    knees=_e((-0.55, 1.7, 0.0), (1.3, 1.45, 1.05), 2.35, 12.5),
    ankles=_e((0.05, 1.8, 0.8), (1.15, 1.5, 1.75), 2.25, 9),
    head=_e((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 1.5, 30),
    face=_e((0.0, 0.0, 0.0), (0.5, 0.5, 0.5), 0.5, 9),
    hands=_e((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 1.5, 9),
    feet=_e((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 1.5, 9),
    wrong_person=Stretches(chance=1 / 32, fraction=(0.5, 0.9)),
    description="MediaPipe Pose heavy, 1080p studio video at 4-6 m (REFERENCE table)",
)

#: Detector models by name (what ``BodyEstimateConfig.landmark_bias`` names).
DETECTOR_MODELS: dict[str, DetectorModel] = {MEDIAPIPE_STUDIO.name: MEDIAPIPE_STUDIO}

_I = MEDIAPIPE_INDEX
_GROUPS: dict[str, tuple[str, ...]] = {
    "shoulders": ("left_shoulder", "right_shoulder"),
    "elbows": ("left_elbow", "right_elbow"),
    "wrists": ("left_wrist", "right_wrist"),
    "hips": ("left_hip", "right_hip"),
    "knees": ("left_knee", "right_knee"),
    "ankles": ("left_ankle", "right_ankle"),
    "head": ("nose",),
    "hands": tuple(f"{s}_{p}" for s in ("left", "right") for p in ("pinky", "index", "thumb")),
    "feet": tuple(f"{s}_{p}" for s in ("left", "right") for p in ("heel", "foot_index")),
}
_GROUPS["face"] = tuple(n for n in MEDIAPIPE_NAMES[:11] if n != "nose")
#: Landmark -> the landmark whose error it carries too (face -> nose, hand -> wrist, foot -> ankle).
CARRIER: dict[int, int] = {
    **{_I[n]: _I["nose"] for n in _GROUPS["face"]},
    **{_I[n]: _I[n.split("_")[0] + "_wrist"] for n in _GROUPS["hands"]},
    **{_I[n]: _I[n.split("_")[0] + "_ankle"] for n in _GROUPS["feet"]},
}
#: Landmarks with gross errors of their own (the carriers; the others inherit them).
GROSS_LANDMARKS: tuple[int, ...] = tuple(i for i in range(NUM_KPTS) if i not in CARRIER)
#: Leg landmarks a left/right swap exchanges, as (left, right) pairs.
LEG_PAIRS: tuple[tuple[int, int], ...] = tuple(
    (_I[f"left_{p}"], _I[f"right_{p}"]) for p in ("knee", "ankle", "heel", "foot_index")
)
#: +1 for the subject's left side (and the midline), -1 for the right: the table's lateral axis
#: points toward the landmark's own side.
SIDE: Float[Tensor, " 33"] = torch.tensor([-1.0 if n.startswith("right_") else 1.0 for n in MEDIAPIPE_NAMES])


def group_of(landmark: int) -> str:
    """The :class:`DetectorModel` field that holds a landmark's error."""
    name = MEDIAPIPE_NAMES[landmark]
    return next(g for g, names in _GROUPS.items() if name in names)


@functools.cache  # the model is frozen: its table is built once, not per sequence
def _table(model: DetectorModel) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-landmark median (33, 3), spread (33, 3), sd (33,), correlation time (33,): metres, frames."""
    errs = [getattr(model, group_of(i)) for i in range(NUM_KPTS)]
    median = torch.tensor([e.bias_median for e in errs]) / 100
    spread = torch.tensor([e.bias_spread for e in errs]) / 100
    sd = torch.tensor([e.sd for e in errs]) / 100
    corr = torch.tensor([e.corr_frames for e in errs])
    return median, spread, sd, corr


def landmark_medians(model: DetectorModel) -> Float[Tensor, "33 3"]:
    """Each landmark's median offset from its joint (metres, heading frame: lateral toward the
    landmark's side, up, forward): what every sequence's constant bias is drawn around."""
    return _table(model)[0]


@dataclass(frozen=True, eq=False)
class DetectorDraw:
    """One sequence's draw of a :class:`DetectorModel`: everything its detections get wrong."""

    model: DetectorModel
    bias: Float[Tensor, "33 3"]
    """Each landmark's own constant bias, heading frame (lateral to its side / up / forward), metres."""
    drift: Float[Tensor, "time 33 3"]
    """Each landmark's own time-varying error, heading frame, metres."""
    gross: Float[Tensor, "time 33 2"]
    """Each landmark's own gross-error offset, camera x / y at the landmark's depth, metres."""
    missed: Bool[Tensor, " time"]
    """Frames without a detection."""
    wrong_person: Bool[Tensor, " time"]
    """Frames where someone else is detected."""
    wrong_person_lag: int
    """The other person moves as the subject does this many frames later (cyclic)."""
    wrong_person_offset_m: float
    """The other person stands this far along the camera's x axis (sign: preferred side), metres."""
    swap_legs: Bool[Tensor, " time"]
    """Frames where left and right leg landmarks are exchanged."""
    clock_offset_frames: float
    """The video shows the body this many frames late (negative: early)."""
    focal_scale: float
    """Stored focal length / true focal length."""
    calib_rotation: Float[Tensor, "3 3"]
    """Stored camera rotation = calib_rotation @ true rotation (a camera-frame error)."""

    def summary(self) -> dict[str, Any]:
        """JSON-safe facts of the draw (a Recording's ``meta["detector"]``)."""
        angle = math.degrees(float(matrix_to_axis_angle(self.calib_rotation.double()).norm()))
        return {
            "model": self.model.name,
            "clock_offset_frames": round(self.clock_offset_frames, 3),
            "focal_scale": round(self.focal_scale, 5),
            "rotation_error_deg": round(angle, 3),
            "missed_frames": int(self.missed.sum()),
            "wrong_person_frames": int(self.wrong_person.sum()),
            "swap_legs_frames": int(self.swap_legs.sum()),
            "gross_landmark_frames": int((self.gross.abs().sum(-1) > 0).sum()),
        }


def _stretch_mask(frames: int, fps: float, cfg: Stretches, g: torch.Generator) -> Bool[Tensor, " time"]:
    """Frames inside the stretches of ``cfg`` (none on the sequences its chance skips)."""
    mask = torch.zeros(frames, dtype=torch.bool)
    if not bool(torch.rand((), generator=g) < cfg.chance) or frames == 0:
        return mask
    total = float(uniform(g, *cfg.fraction)) * frames
    count = 1 if cfg.per_min <= 0 else max(1, round(frames / fps / 60 * cfg.per_min))
    segment, length = frames / count, total / count
    for i in range(count):
        start = i * segment + float(uniform(g, 0.0, max(segment - length, 0.0)))
        mask[int(round(start)) : int(round(start + length))] = True
    return mask


def _runs(frames: int, fps: float, cfg: Misses, g: torch.Generator) -> Bool[Tensor, " time"]:
    """Missed frames: on a view with misses, runs of ``run_s`` starting at ``runs_per_min`` (a
    Poisson process, so a short clip often has none)."""
    mask = torch.zeros(frames, dtype=torch.bool)
    has_misses = bool(torch.rand((), generator=g) < cfg.chance)
    count = int(torch.poisson(torch.tensor(frames / fps / 60 * cfg.runs_per_min), generator=g))
    if not has_misses:
        return mask
    for _ in range(count):
        start = int(torch.randint(0, max(frames, 1), (), generator=g))
        length = max(1, round(float(uniform(g, *cfg.run_s)) * fps))
        mask[start : start + length] = True
    return mask


def _gross(frames: int, cfg: GrossErrors, g: torch.Generator) -> Float[Tensor, "time 33 2"]:
    """Gross-error events on the carrier landmarks: constant image-plane offsets, metres."""
    out = torch.zeros(frames, NUM_KPTS, 2)
    lo, hi = cfg.frames
    starts = torch.rand(frames, len(GROSS_LANDMARKS), generator=g) < cfg.rate / ((lo + hi) / 2)
    events = starts.nonzero().tolist()
    lengths = torch.randint(lo, hi + 1, (len(events),), generator=g).tolist()
    sizes = uniform(g, *cfg.size_m, len(events))
    angles = uniform(g, 0.0, 2 * math.pi, len(events))
    offsets = torch.stack([angles.cos(), angles.sin()], -1) * sizes[:, None]
    for (t, k), length, offset in zip(events, lengths, offsets, strict=True):
        out[t : t + length, GROSS_LANDMARKS[k]] = offset
    return out


def draw_detector(model: DetectorModel, frames: int, fps: float, generator: torch.Generator) -> DetectorDraw:
    """One sequence's detector errors (times scale from 60 fps to ``fps``).

    Each part draws from a generator of its own, seeded from ``generator``: two models that
    differ in one part (``clean`` and ``wrong-person``) draw the same everything else.
    """
    seeds = torch.randint(0, 2**62, (7,), generator=generator).tolist()
    g_bias, g_drift, g_gross, g_miss, g_wrong, g_swap, g_clock = (
        torch.Generator().manual_seed(int(s)) for s in seeds
    )
    median, spread, sd, corr = _table(model)
    bias = median + spread * torch.randn(NUM_KPTS, 3, generator=g_bias)
    corr = (corr * fps / 60.0)[:, None].expand(NUM_KPTS, 3)
    drift = ar1_normal(frames, corr, g_drift) * sd[:, None]
    gross = _gross(frames, model.gross, g_gross)
    missed = _runs(frames, fps, model.misses, g_miss)
    lag = int(frames * float(uniform(g_wrong, 0.3, 0.7)))
    sign = 1.0 if bool(torch.rand((), generator=g_wrong) < 0.5) else -1.0
    offset = sign * float(uniform(g_wrong, *model.wrong_person_offset_m))
    wrong = _stretch_mask(frames, fps, model.wrong_person, g_wrong)
    swap = _stretch_mask(frames, fps, model.swap_legs, g_swap)
    clock_sign = 1.0 if bool(torch.rand((), generator=g_clock) < 0.5) else -1.0
    clock = clock_sign * float(uniform(g_clock, *model.clock_offset_frames)) * fps / 60.0
    focal = 1.0 + float(uniform(g_clock, -model.focal_error, model.focal_error))
    axis = torch.nn.functional.normalize(torch.randn(3, generator=g_clock), dim=0)
    angle = math.radians(float(uniform(g_clock, 0.0, model.rotation_error_deg)))
    rot = axis_angle_to_matrix((axis * angle).double()).float()
    return DetectorDraw(model, bias, drift, gross, missed, wrong, lag, offset, swap, clock, focal, rot)


def heading_frames(landmarks_world: Float[Tensor, "time 33 3"]) -> Float[Tensor, "time 3 3"]:
    """Rows: the body's left, up and forward directions (world, unit) from its hips and shoulders."""
    i = MEDIAPIPE_INDEX
    return heading_from(*(landmarks_world[:, i[n]] for n in ("left_hip", "right_hip", "left_shoulder",
                                                           "right_shoulder")))


def heading_from(left_hip: Tensor, right_hip: Tensor, left_shoulder: Tensor,
                 right_shoulder: Tensor) -> Float[Tensor, "time 3 3"]:
    """Rows: the body's left, up and forward directions (world, Y up, unit) from its hips' and
    shoulders' world positions (time, 3) each, metres: the detector model's heading frame."""
    left = (left_hip - right_hip) + (left_shoulder - right_shoulder)
    left = left * torch.tensor([1.0, 0.0, 1.0], dtype=left.dtype)
    left = torch.nn.functional.normalize(left + torch.tensor([1e-9, 0.0, 0.0], dtype=left.dtype), dim=-1)
    up = torch.zeros_like(left)
    up[:, 1] = 1.0
    return torch.stack([left, up, torch.linalg.cross(left, up)], -2)


def delayed(landmarks_world: Float[Tensor, "time 33 3"], frames: float) -> Float[Tensor, "time 33 3"]:
    """The landmarks ``frames`` later in the stream (frame t shows t - frames), linear, ends held."""
    n = landmarks_world.shape[0]
    if n < 2 or frames == 0:
        return landmarks_world
    src = (torch.arange(n, dtype=torch.float64) - frames).clamp(0, n - 1)
    lo = src.floor().long().clamp(max=n - 2)
    w = (src - lo).to(landmarks_world.dtype)[:, None, None]
    return landmarks_world[lo] * (1 - w) + landmarks_world[lo + 1] * w


def other_person(
    landmarks_world: Float[Tensor, "time 33 3"], draw: DetectorDraw, camera: Camera
) -> Float[Tensor, "time 33 3"]:
    """The person who takes the detection: the subject's motion ``wrong_person_lag`` frames on,
    standing ``wrong_person_offset_m`` beside it along the camera's x axis, on the side where
    more of it is in the image."""
    shifted = torch.roll(landmarks_world, -draw.wrong_person_lag, 0)
    right = camera.R[0].to(landmarks_world)

    def seen(person: Tensor) -> int:
        uv, depth = camera.project(person[draw.wrong_person])
        return int((camera.in_image(uv) & (depth > 0)).sum())

    first = shifted + draw.wrong_person_offset_m * right
    second = shifted - draw.wrong_person_offset_m * right
    return first if seen(first) >= seen(second) else second


def detector_errors(
    draw: DetectorDraw, landmarks_world: Float[Tensor, "time 33 3"], camera: Camera
) -> Float[Tensor, "time 33 3"]:
    """World offsets (metres) the detector adds to each landmark: bias + drift in the heading
    frame of ``landmarks_world``, gross errors in the camera's image plane, plus the carrier's."""
    heading = heading_frames(landmarks_world)
    own_h = (draw.bias + draw.drift) * torch.stack([SIDE, torch.ones(NUM_KPTS), torch.ones(NUM_KPTS)], -1)
    own = torch.einsum("tpa,tab->tpb", own_h.to(heading), heading)
    own = own + draw.gross.to(heading) @ camera.R[:2].to(heading)  # camera x / y rows to world
    carriers = list(CARRIER.values())
    return own.index_add(1, torch.tensor(list(CARRIER)), own[:, carriers])


def swap_legs(
    points: Float[Tensor, "time 33 *rest"], mask: Bool[Tensor, " time"]
) -> Float[Tensor, "time 33 *rest"]:
    """Left and right leg landmarks exchanged on the frames of ``mask``."""
    perm = list(range(NUM_KPTS))
    for a, b in LEG_PAIRS:
        perm[a], perm[b] = b, a
    return torch.where(mask.view(-1, *[1] * (points.dim() - 1)), points[:, perm], points)


def calibrated_camera(camera: Camera, draw: DetectorDraw) -> Camera:
    """The camera as a calibration reports it: focal scaled, rotation off, the centre kept."""
    K = camera.K.clone()
    K[0, 0] *= draw.focal_scale
    K[1, 1] *= draw.focal_scale
    E = draw.calib_rotation.to(camera.R)
    return Camera(K, E @ camera.R, E @ camera.t, camera.width, camera.height)
