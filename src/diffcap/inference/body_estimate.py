"""``--body estimate``: the subject's bones from the capture's own data, causally, with the neutral
body as the prior. Nothing here reads ground truth or a Recording's ``rest_offsets``.

Two cues, accumulated frame by frame (the stream feeds each window's new frames; offline capture
feeds the whole sequence at once):

1. **Proportions from the JDM.** Each bone's length is the running mean of the distance between
   its two joints in the JDM's estimate (root frame, metres). The JDM reads the IMUs and the
   keypoints, but with no metric cue for size it answers in the size of the bodies it was trained
   on: its proportions (blended half and half with the neutral body's: ``jdm_proportions``),
   and that size as the prior's mean. The bones from the pelvis to the hips, along the spine to
   the neck and head and across the collars to the shoulders are a rig's convention more than a
   body's (spine3 -> neck: the neutral's 22 cm, Bandai-Namco's 8, CMU's original rig's 27): the
   capture's bones blend those with the checkpoint's ``rest_lengths`` instead (the training rigs'
   mean bones, each dataset once; the networks learned those rigs), at the size the neutral
   blend gives, so the legs and arms and the bodies the refinement fits on and the translation
   walks on stay the neutral blend's (``BodyEstimate.fit_offsets``, ``track_offsets``; the
   reported ``size`` is the output's bone total; docs/body.md, "Session 26").
2. **Size from the camera and the floor** (calibrated cameras only). On each frame the lower
   ankle (of the JDM's pose) is taken as standing: its keypoint's ray meets the floor plane ``y = ankle_m``
   (the world is Y up, floor at 0, as the root translation assumes): that fixes the ankle's
   position in metres; the other confident limb keypoints then fix the body's size along their
   rays (one linear unknown per frame). Frames vote into a weighted histogram (weight
   ``tan² θ``, θ the ray's angle below the horizon: a grazing ray fixes nothing); the cue is its
   weighted median. Its uncertainty is the calibration's pitch error over the rays' slope plus
   the spread of the votes; a camera at or below ankle height gives no cue. Frames
   where the lower foot is off the floor (a jump, a chair) vote wrong; the median outvotes them
   while they are a minority.

The size is the precision-weighted mean of the prior and the camera cue, or, with a measured
stature (``BodyEstimateConfig.stature_m``, ``--body height:M``), the size that gives the
capture's skeleton that stature: the tape measure fixes the size, the data the proportions.
The prior's mean is the JDM's own size (``prior="jdm"``, sd ``prior_sd``: adult stature varies
by about 4 %), not the neutral body's: rigs place joints differently (Bandai-Namco's bones total 0.85 of the
neutral's with legs as long, its shoulder joints 0.20 m apart against 0.39), so the neutral's
total bone length put on Bandai proportions made the legs 18 % too long, and the camera fix of
the root translation put the subject about 1 m too far on clips without a camera cue. The
neutral body stays the prior of the body before any frame. The bone directions are the
checkpoint's ``rest_directions`` where it has them (the rest offsets' directions of the rigs
the model was trained on, each dataset averaged once: the pose networks' rotations turn those
bones, not the neutral body's; ``tools/rest_directions.py``), else the neutral body's; the
offsets are those directions times the estimated lengths (metres, each in its parent's frame).

Why not the accelerometers: fitting the IMUs' free accelerations to the JDM joints' second
derivatives (site offsets as free unknowns) gave the size within 6 % on running and turning,
10–15 % short on walking and anywhere from 25 % long to 92 % short on arm gestures, because
the JDM's joint accelerations are not the truth's (docs/body.md).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float

from diffcap.body.skeleton import Skeleton
from diffcap.errors import InputError
from diffcap.indices import PARENTS, PELVIS_IMU
from diffcap.inference.gait_size import LIMB_JOINTS, LIMB_LANDMARKS, GaitCue, gait_scale
from diffcap.sensors.detector import DETECTOR_MODELS, SIDE, heading_from, landmark_medians
from diffcap.sensors.imu import ImuSites
from diffcap.sensors.keypoint_geometry import projection_rows

_LEFT_ANKLE, _RIGHT_ANKLE, _HEAD = 7, 8, 15
_ANKLE_LANDMARK = {_LEFT_ANKLE: 27, _RIGHT_ANKLE: 28}
_BODY_BONES = slice(1, 22)  # the bones whose total is the body's size (hands excluded)
_LIMBS = [4, 5, 7, 8, 18, 19, 20, 21]  # thighs, shins, upper arms, forearms: what the limb landmarks span


@functools.cache
def _pelvis_site() -> np.ndarray:
    """Where the pelvis sensor sits on the neutral body (metres, its bone's frame): the gait cue
    takes the site's own motion off its acceleration (a suit's real site is known only roughly)."""
    return ImuSites.from_offsets(Skeleton.smpl_neutral().offsets.double()).offsets[PELVIS_IMU].numpy()


_BINS = np.linspace(0.5, 2.0, 601)  # size votes, relative to the JDM's body


def _chain_bones() -> tuple[np.ndarray, np.ndarray]:
    """The bones (child joint indices) on the paths from the pelvis to the 12 limb landmarks'
    joints, and which of them each landmark's path holds: (17,) and (12, 17) of 0/1."""
    paths = []
    for j in LIMB_JOINTS:
        path, k = [], int(j)
        while k > 0:
            path.append(k)
            k = PARENTS[k]
        paths.append(path)
    bones = np.array(sorted({b for path in paths for b in path}))
    on = np.array([[b in path for b in bones] for path in paths], np.float64)
    return bones, on


#: Bones the keypoint proportions measure (hips, legs, spine, collars, arms) and, per limb
#: landmark, the bones between it and the pelvis.
_CHAIN, _ON_CHAIN = _chain_bones()
#: Which of them are the thighs and shins: the measured proportions keep the prior's leg length.
_LEGS = np.isin(_CHAIN, (4, 5, 7, 8))
#: Bones whose length is a rig's convention more than a body's (child joint indices): pelvis ->
#: hips, the spine to the neck and head, spine3 -> collars -> shoulders. The capture's bones take
#: their prior from the checkpoint's ``rest_lengths``; the limbs' stays the neutral body's.
_CONVENTION = np.array([1, 2, 3, 6, 9, 12, 13, 14, 15, 16, 17])


def _rays(uv: np.ndarray, K_inv: np.ndarray) -> np.ndarray:
    """Camera-frame rays (..., 3) of pixel keypoints (..., >=2)."""
    return np.concatenate([uv[..., :2], np.ones_like(uv[..., :1])], -1) @ K_inv.T


@dataclass(frozen=True)
class BodyEstimateConfig:
    prior: str = "jdm"
    """Mean of the size prior: "jdm" (the blended body's: the JDM answers in the size of the
    bodies it was trained on) or "neutral" (the neutral body's)."""
    jdm_proportions: float = 0.5
    """Weight of the JDM's bone lengths against the prior's (the neutral body's; the rigs' mean for
    the convention bones of the output, ``rest_lengths``), bone by bone (1: the JDM's alone).
    The JDM's are those of the rigs it was trained on: alone they fit Bandai-Namco's bodies but
    not ACCAD's or CMU's as well as the neutral's (docs/body.md)."""
    prior_sd: float = 0.10
    """Standard deviation of the size prior, relative to the neutral body."""
    ankle_m: float = 0.08
    """Height of the ankle joint above the floor when the foot stands (metres)."""
    pitch_sd_deg: float = 1.5
    """Camera pitch error a calibration leaves (degrees): the camera cue's floor."""
    min_slope: float = 0.1
    """Smallest tan of the ankle ray's angle below the horizon a frame votes with."""
    min_conf: float = 0.6
    """Smallest keypoint confidence used (ankle and the other limb landmarks)."""
    min_points: int = 4
    """Limb keypoints besides the ankle a frame needs to vote."""
    proportions: bool = False
    """Measure the proportions of the hips, legs, spine, collars and arms on the keypoints
    (calibrated cameras only; :meth:`BodyEstimator._measure`). Off unless asked; a capture asks
    by default (``CaptureConfig.body_proportions``: docs/body.md, "Session 25")."""
    proportion_sd_m: float = 0.03
    """Standard deviation of a limb keypoint's error at its depth (metres): the detector's."""
    proportion_corr_frames: float = 30.0
    """Frames per independent sample of the keypoints' and the pose's errors (both drift)."""
    proportion_kernel_m: float = 0.05
    """Geman-McClure scale of the proportions' reprojection residuals (metres at the point)."""
    proportion_prior: float = 0.15
    """Standard deviation of each bone's prior (the blend of the JDM's and the prior's lengths),
    relative to it."""
    proportion_points: int = 8
    """Limb keypoints a frame needs to measure the proportions."""
    landmark_bias: str | None = None
    """A detector model's name (:data:`diffcap.sensors.detector.DETECTOR_MODELS`): the
    proportions take each limb keypoint for its joint moved by that detector's median landmark
    offset (heading frame: lateral to the landmark's side, up, forward; e.g. MediaPipe's knees
    and ankles sit 1.7-1.8 cm above the joints, its shoulders 1.25 cm below), as a real detector
    places them. None: the keypoints are taken for the joints themselves."""
    stature_m: float | None = None
    """A measured stature (metres, ``--body height:M``): the size is the one that gives the
    capture's skeleton (the estimated proportions, the rigs' torso) this stature
    (:func:`stature_of`), for it and the body the translation walks on; the refinement fits on
    the neutral blend at the size that gives the walk's torso this stature (a shorter body, the
    pose it fits best); the camera cue is still reported. None: the size is estimated."""
    stature_sd_m: float = 0.01
    """Standard deviation of a measured stature (metres): a tape measure's."""
    gait: bool = False
    """Also measure the size from the gait (:mod:`diffcap.inference.gait_size`: the root's image
    motion against the pelvis IMU in the gait band; calibrated cameras with the pelvis sensor
    only; its scale applied to the JDM's limbs). Off unless asked (``CaptureConfig.body_gait``,
    off by default; docs/body.md, "Session 27")."""
    gait_sd: float = 0.05
    """Standard deviation of the gait cue, relative (its error on 21 development walking and
    running captures, ``tools/size_probe.py --shape jdm``: 3.5 % mean, under 9 % at most)."""
    gait_min_corr: float = 0.5
    """Smallest correlation of the two sides that counts as a gait (development walking and
    running 0.77-0.85, a procedural walk's smaller bob 0.61; arm gestures under 0.25)."""
    gait_min_rms: float = 1.0
    """Smallest RMS pelvis acceleration in the gait band (m/s²; walking 3-4, gestures 0.2)."""
    gait_every: int = 60
    """Frames between two fits of the gait cue in a stream (each fit reads the last
    ``gait_frames``)."""
    gait_frames: int = 3600
    """Frames the gait cue remembers (a minute at 60 fps)."""


@dataclass(frozen=True)
class BodyEstimate:
    offsets: Float[torch.Tensor, "24 3"]
    """Rest offsets (metres, each joint in its parent's frame)."""
    size: float
    """Total body bone length relative to the neutral body's (1: the neutral's total)."""
    size_sd: float
    """Its standard deviation (the prior's when no camera cue; the tape measure's with a measured
    stature)."""
    camera_size: float | None
    """The camera cue alone (None: no frame voted)."""
    frames: int
    """Frames the proportions are averaged over."""
    camera_frames: int
    """Frames that voted for the size."""
    proportion_frames: int = 0
    """Frames the keypoints measured the proportions on (0: not measured)."""
    fit_offsets: Float[torch.Tensor, "24 3"] | None = None
    """The rest offsets (metres, each joint in its parent's frame) the keypoint refinement fits
    on (None: ``offsets``): the JDM's lengths blended with the neutral body's, without the
    measured proportions or the checkpoint's ``rest_lengths``. The measured limbs also take in
    where the detector puts its landmarks, and a fit on them turns that into rotations
    (development ACCAD refined MPJPE +0.3-0.5 mm, docs/body.md "Session 25"); a fit on the
    rigs' torso costs ACCAD 0.2 mm ("Session 26"). The output uses ``offsets``."""
    track_offsets: Float[torch.Tensor, "24 3"] | None = None
    """The rest offsets (metres, each joint in its parent's frame) the root translation walks on
    (None: ``offsets``): the measured proportions on the neutral blend, without the checkpoint's
    ``rest_lengths`` (the translation on the rigs' torso: held-out Bandai-1 root error +1.3 cm,
    docs/body.md "Session 26")."""
    gait_size: float | None = None
    """The gait cue alone, as ``size`` is given (None: off, or no gait: docs/body.md "Session 27")."""

    @property
    def stature_m(self) -> float:
        """Stature of the estimated body (metres): :func:`stature_of` the capture's skeleton
        (``offsets``; with ``--body height:M`` exactly M)."""
        return stature_of(self.offsets)


#: Capture npz keys (:func:`diffcap.io.export.save_capture`) holding a capture's body, and the
#: :class:`BodyEstimate` field each is: the skeleton the poses are built on, and where the body
#: was estimated, the bodies the refinement fitted on and the root translation walked on
#: (absent: the skeleton itself). Rest offsets, metres, each joint in its parent's frame.
BODY_KEYS = {"rest_offsets": "offsets", "body_fit_offsets": "fit_offsets",
             "body_track_offsets": "track_offsets"}
_POOL_MAX_DEG = 20.0  # bodies whose rest directions differ more are not one model's estimates
_BODY_SIZE_RANGE = (0.2, 5.0)  # bone totals relative to the neutral body's: metres, not cm or mm


def body_from_capture(path) -> BodyEstimate:
    """The body an earlier capture was built on (``--body file:CAPTURE.npz``: a calibration
    take's estimate, reused for the same person's later takes): its :data:`BODY_KEYS` arrays,
    and the estimate's figures from its meta (``body_estimate``) where it has them. InputError
    naming the file and the array when it is not a capture, has no skeleton (captured before
    captures carried one), or its bones are not metres."""
    from diffcap.io.export import load_capture

    if not Path(path).is_file():
        raise InputError(path, "is not a file (give capture .npz files: --body file:PATH[,PATH...])")
    arrays = load_capture(path, keys=("meta", *BODY_KEYS))
    if "rest_offsets" not in arrays:
        raise InputError(path, "has no rest_offsets (a capture written before captures carried their "
                               "skeleton): capture the calibration take again")
    neutral = float(Skeleton.smpl_neutral().offsets.norm(dim=-1)[_BODY_BONES].sum())
    bodies, sizes = {}, {}
    for key, field in BODY_KEYS.items():
        if key not in arrays:
            continue
        if arrays[key].dtype.kind not in "fiu":
            raise InputError(path, f"{key} must be numbers (metres), got dtype {arrays[key].dtype}")
        a = np.asarray(arrays[key], np.float64)
        if a.shape != (len(PARENTS), 3):
            raise InputError(path, f"{key} must be ({len(PARENTS)}, 3) metres, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise InputError(path, f"{key} has {int((~np.isfinite(a)).sum())} non-finite values")
        sizes[field] = float(np.linalg.norm(a, axis=-1)[_BODY_BONES].sum()) / neutral
        if not _BODY_SIZE_RANGE[0] <= sizes[field] <= _BODY_SIZE_RANGE[1]:
            raise InputError(path, f"{key}: bones {sizes[field]:.2f} times the neutral body's in total, "
                                   "not a skeleton in metres")
        bodies[field] = torch.as_tensor(a, dtype=torch.float32)
    try:
        meta = json.loads(str(arrays["meta"])) if "meta" in arrays else {}
    except (ValueError, RecursionError):
        meta = {}  # the meta describes; the arrays are the body
    summary = meta.get("body_estimate") if isinstance(meta, dict) else None
    summary = summary if isinstance(summary, dict) else {}

    def figure(key: str):  # the calibration's own figure, None where the meta lacks it (or it is no number)
        v = summary.get(key)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
        return v if ok and v < 1e12 else None

    return BodyEstimate(offsets=bodies["offsets"], size=float(figure("size") or sizes["offsets"]),
                        size_sd=float(figure("size_sd") or 0.0), camera_size=figure("camera_size"),
                        frames=int(figure("frames") or 0), camera_frames=int(figure("camera_frames") or 0),
                        proportion_frames=int(figure("proportion_frames") or 0),
                        fit_offsets=bodies.get("fit_offsets"), track_offsets=bodies.get("track_offsets"),
                        gait_size=figure("gait_size"))


def pooled_body(bodies: list[BodyEstimate], where: str = "--body") -> BodyEstimate:
    """One body from several takes' (``--body file:A.npz,B.npz``): each bone's length the mean of
    theirs along their mean direction, for the skeleton and for the refinement's body; the size
    their mean, its sd theirs over the square root of their number (independent takes), the
    frames their sums. One body is itself."""
    if len(bodies) == 1:
        return bodies[0]

    def mean_offsets(offsets: list[torch.Tensor]) -> torch.Tensor:  # (24, 3) metres, parent frames
        o = torch.stack([x.double() for x in offsets])
        length = o.norm(dim=-1).mean(0)
        unit = torch.nn.functional.normalize(o, dim=-1)
        direction = torch.nn.functional.normalize(unit.mean(0), dim=-1)
        cos = torch.einsum("ikd,jkd->kij", unit, unit)[1:]  # every pair of bodies, bone by bone
        apart = torch.rad2deg(torch.acos(cos.clamp(-1, 1))).max()
        if apart > _POOL_MAX_DEG:  # bones laid along other rest directions (another model's rigs)
            raise InputError(where, f"the bodies' rest directions differ by up to {float(apart):.0f} "
                                    f"degrees (more than {_POOL_MAX_DEG:g}): captures with other models "
                                    "cannot be pooled")
        return (direction * length[:, None]).float()

    def mean_of(values: list[float | None]) -> float | None:
        known = [v for v in values if v is not None]
        return float(np.mean(known)) if known else None

    n = len(bodies)
    offsets = mean_offsets([b.offsets for b in bodies])
    fit = mean_offsets([b.offsets if b.fit_offsets is None else b.fit_offsets for b in bodies])
    return BodyEstimate(
        offsets=offsets,
        size=float(np.mean([b.size for b in bodies])),
        size_sd=float(np.mean([b.size_sd for b in bodies]) / np.sqrt(n)),
        camera_size=mean_of([b.camera_size for b in bodies]),
        frames=sum(b.frames for b in bodies), camera_frames=sum(b.camera_frames for b in bodies),
        proportion_frames=sum(b.proportion_frames for b in bodies),
        fit_offsets=None if torch.equal(fit, offsets) else fit,
        gait_size=mean_of([b.gait_size for b in bodies]))


class FixedBody:
    """A body known before the capture (``--body file:CAPTURE.npz``) behind the estimator's
    interface: every frame's skeleton, and the body the refinement fits on, are that body's,
    in a stream too; the root translation walks on the take's own estimate (``walk``, fed every
    frame), whose size agrees with this take's camera and its calibration error (on the
    development sets the calibration's walk body cost 1-4 cm of root error and this none:
    docs/body.md "Reusing a body")."""

    def __init__(self, body: BodyEstimate, walk: BodyEstimator):
        self.body, self.walk = body, walk
        self.cfg = walk.cfg

    def update(self, *frames, **cues) -> None:
        """The take's frames: for its own walk body only."""
        self.walk.update(*frames, **cues)

    def estimate(self) -> BodyEstimate:
        own = self.walk.estimate()
        track = own.offsets if own.track_offsets is None else own.track_offsets
        return replace(self.body, track_offsets=None if torch.equal(track, self.body.offsets) else track)


class BodyEstimator:
    """Accumulates the cues frame by frame; :meth:`estimate` at any time gives the body so far."""

    def __init__(self, K=None, cam_R=None, cam_t=None, config: BodyEstimateConfig | None = None,
                 directions: np.ndarray | None = None, lengths: np.ndarray | None = None,
                 fps: float = 60.0):
        """``K`` intrinsics (pixels), ``cam_R``, ``cam_t`` the world -> camera extrinsics (metres);
        any of them None: no camera cue. ``directions`` (24, 3) the bones' rest directions (unit,
        each in its parent's frame; a checkpoint's :func:`rest_directions`), None: the neutral
        body's. ``lengths`` (24,) the prior's bone lengths (metres; a checkpoint's
        :func:`rest_lengths`), None: the neutral body's. The size stays relative to the neutral
        body's total either way. ``fps``: the frame rate (the gait cue's band is in Hz)."""
        self.cfg = config or BodyEstimateConfig()
        neutral = Skeleton.smpl_neutral().offsets.double()
        self._neutral_len = neutral.norm(dim=-1).numpy()
        self._shape_prior = self._neutral_len.copy()  # the output's prior: rig conventions, neutral limbs
        if lengths is not None:
            self._shape_prior[_CONVENTION] = np.asarray(lengths, np.float64)[_CONVENTION]
        self._neutral_dir = (neutral / neutral.norm(dim=-1, keepdim=True).clamp(min=1e-9)).numpy()
        self._dir = self._neutral_dir if directions is None else np.asarray(directions, np.float64)
        self._len_sum = np.zeros(len(PARENTS))
        self.frames = 0
        self._votes = np.zeros(len(_BINS) + 1)
        self._slope_sum = 0.0
        self.camera_frames = 0
        self._S = np.zeros((len(_CHAIN), len(_CHAIN)))
        self._g = np.zeros(len(_CHAIN))
        self.proportion_frames = 0
        self._bias_h = None if self.cfg.landmark_bias is None else landmark_offsets(self.cfg.landmark_bias)
        self._cam = None
        if K is not None and cam_R is not None and cam_t is not None:
            R = np.asarray(cam_R, np.float64)
            t = np.asarray(cam_t, np.float64).reshape(3)
            self._cam = (np.linalg.inv(np.asarray(K, np.float64)), R, t, -R.T @ t)
        self._K = None if K is None else np.asarray(K, np.float64)
        self.fps = fps
        self._gait: list[np.ndarray] = []  # per update: (n, 12*3 + 12*3 + 3 + 9) frames of the cue's inputs
        self._gait_fit_at = 0  # gait frames seen when the cue was last fitted
        self._gait_seen = 0
        self.gait: GaitCue | None = None
        """The last gait fit (None: none yet, or no gait)."""

    def update(
        self,
        joints_root: Float[torch.Tensor, "frames 23 3"],
        root_ori: Float[torch.Tensor, "frames 3 3"],
        kp2d: np.ndarray | None = None,
        pelvis_imu: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Add frames: the JDM's joints in the ROOT frame (metres, pelvis removed), the pelvis's
        world orientation, and the frames' keypoints (33, 3) in pixels + confidence (None: none);
        ``pelvis_imu`` the pelvis sensor's world orientation (n, 3, 3) and free acceleration (n, 3,
        m/s²), which the gait cue reads (``config.gait``)."""
        J = torch.cat([torch.zeros(len(joints_root), 1, 3), joints_root.float()], 1).double()
        bones = (J[:, 1:] - J[:, list(PARENTS[1:])]).norm(dim=-1).numpy()  # (n, 23)
        ok = np.isfinite(bones).all(1)
        self._len_sum[1:] += bones[ok].sum(0)
        self.frames += int(ok.sum())
        if self._cam is None or kp2d is None:
            return
        world = (root_ori.double()[:, None] @ J[..., None])[..., 0].numpy()  # world orientation
        if self.cfg.gait and pelvis_imu is not None:
            self._add_gait(world, np.asarray(kp2d, np.float64), *pelvis_imu)
        keep = ok & np.isfinite(world).all((1, 2))
        kp = np.asarray(kp2d, np.float64)[keep]
        if self.cfg.proportions:
            self._measure(world[keep], kp)
        self._vote(world[keep], kp)

    def _add_gait(self, world: np.ndarray, kp: np.ndarray, ori: np.ndarray, acc: np.ndarray) -> None:
        """Keep the gait cue's inputs of these frames (every frame, in order: the cue is a time series)."""
        n = len(world)
        row = np.concatenate([world[:, LIMB_JOINTS].reshape(n, -1), kp[:, LIMB_LANDMARKS].reshape(n, -1),
                              np.asarray(acc, np.float64).reshape(n, 3),
                              np.asarray(ori, np.float64).reshape(n, 9)], 1)
        self._gait.append(row)
        self._gait_seen += n
        total = sum(len(r) for r in self._gait)
        if total > self.cfg.gait_frames:  # forget the oldest frames
            rows = np.concatenate(self._gait)[-self.cfg.gait_frames :]
            self._gait = [rows]

    def _gait_cue(self) -> GaitCue | None:
        """The gait fit of the frames kept, refitted every ``gait_every`` new frames; None where
        there is no gait (too few frames, too little acceleration, the two sides disagree)."""
        if not self._gait or self._cam is None:
            return None
        if self._gait_seen - self._gait_fit_at >= self.cfg.gait_every or self._gait_fit_at == 0:
            rows = np.concatenate(self._gait)
            self._gait = [rows]
            n = len(rows)
            shape, kp = rows[:, :36].reshape(n, 12, 3), rows[:, 36:72].reshape(n, 12, 3)
            acc, ori = rows[:, 72:75], rows[:, 75:84].reshape(n, 3, 3)
            self.gait = gait_scale(shape, kp, self._K, self._cam[1], acc, ori, _pelvis_site(), self.fps)
            self._gait_fit_at = self._gait_seen
        g = self.gait
        if g is None or g.corr < self.cfg.gait_min_corr or g.band_rms < self.cfg.gait_min_rms:
            return None
        return g

    def _measure(self, j: np.ndarray, kp: np.ndarray) -> None:
        """Add frames to the proportions' normal equations: ``j`` (n, 24, 3) world-oriented JDM
        joints (metres, pelvis at 0), ``kp`` (n, 33, 3) pixels + confidence.

        Each frame's limb landmark ``i`` sits on the camera ray of its keypoint ``u_i`` (Z = 1
        plane): ``X_i = T + sum_k L_k d_k + o_i`` over the bones k between the pelvis and joint
        i, with ``d_k`` the bone's camera-frame direction in the JDM's pose, ``T`` the frame's
        camera-frame pelvis, ``L_k`` the bone lengths shared by every frame and ``o_i`` the
        landmark's offset from its joint (``landmark_bias``: the detector's median, heading
        frame of the JDM's pose turned to camera axes, metres; else 0). The algebraic residual
        ``(X_i)_xy - u_i (X_i)_z`` (metres at the point's depth) is affine in (T, L); T is
        eliminated per frame (Schur complement), leaving normal equations ``S L + g = 0`` in L
        alone (``g`` = 0 without offsets). The offsets are metres while the size is the
        prior's until the cues set it: a size off by e leaves about e times the offsets. They fix
        the proportions, not the size (a body s times larger s times farther looks the same):
        the size stays the camera cue's and the prior's. Geman-McClure weights at the estimate
        so far (offline, where one call brings every frame, two passes)."""
        cfg = self.cfg
        K_inv, R, _, _ = self._cam
        C = j @ R.T  # camera axes, pelvis at 0
        D = C[:, _CHAIN] - C[:, np.asarray(PARENTS)[_CHAIN]]
        D /= np.maximum(np.linalg.norm(D, axis=-1, keepdims=True), 1e-9)
        v = kp[:, LIMB_LANDMARKS]
        use = np.isfinite(v).all(-1) & (np.nan_to_num(v[..., 2]) >= cfg.min_conf)
        frames = use.sum(-1) >= cfg.proportion_points
        if not frames.any():
            return
        D, use, ray = D[frames], use[frames], _rays(np.nan_to_num(v[frames]), K_inv)
        A = projection_rows(torch.from_numpy(ray[..., :2] / ray[..., 2:])).numpy()  # (n, 12, 2, 3)
        M = np.concatenate([A, (A @ np.swapaxes(D, 1, 2)[:, None]) * _ON_CHAIN[None, :, None]], -1)
        rows = M.reshape(len(M), -1, M.shape[-1])  # (n, 24, 3 + bones): the residuals' rows
        c = np.zeros(rows.shape[:2])  # (n, 24): the residuals' constant, the landmarks' offsets
        if self._bias_h is not None:  # the offset in world, then camera axes, through the rows
            heading = heading_from(*torch.from_numpy(j[frames][:, [1, 2, 16, 17]]).unbind(1)).numpy()
            off = np.einsum("pa,nab->npb", self._bias_h, heading) @ R.T  # (n, 12, 3) camera axes
            c = (A @ off[..., None])[..., 0].reshape(len(M), -1)

        def normal(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """Per frame, over the rows weighted by w: M^T W M and M^T W c (batched matmuls)."""
            wr = rows * np.repeat(w, 2, axis=1)[..., None]
            return np.swapaxes(wr, 1, 2) @ rows, np.einsum("nrk,nr->nk", wr, c)

        k2 = cfg.proportion_kernel_m**2
        scale = 1.0 / (cfg.proportion_sd_m**2 * cfg.proportion_corr_frames)
        S, g = np.zeros_like(self._S), np.zeros_like(self._g)
        for _ in range(2 if self.proportion_frames == 0 else 1):
            L = self._proportions(self._blend()[_CHAIN], self._S + S, self._g + g)
            x = np.concatenate([np.zeros((len(M), 3)), np.broadcast_to(L, (len(M), len(L)))], -1)
            w = use.astype(np.float64)
            for _ in range(2):  # the frame's pelvis at these lengths, then the residuals' weights
                N, h = normal(w)
                rhs = (N[:, :3, 3:] @ L + h[:, :3])[..., None]
                x[:, :3] = -np.linalg.solve(N[:, :3, :3] + 1e-12 * np.eye(3), rhs)[..., 0]
                res = (M @ x[:, None, :, None])[..., 0] + c.reshape(len(M), -1, 2)
                w = use * (k2 / (k2 + (res**2).sum(-1))) ** 2
            N, h = normal(w)
            TT, TL, LL = N[:, :3, :3] + 1e-12 * np.eye(3), N[:, :3, 3:], N[:, 3:, 3:]
            TTinv_TL = np.linalg.solve(TT, TL)
            Sf = LL - np.swapaxes(TL, 1, 2) @ TTinv_TL
            gf = h[:, 3:] - (np.swapaxes(TTinv_TL, 1, 2) @ h[:, :3, None])[..., 0]
            # a keypoint far beyond any image overflows
            good = np.isfinite(Sf).all((1, 2)) & np.isfinite(gf).all(1)
            S, g = scale * Sf[good].sum(0), scale * gf[good].sum(0)
        self._S += S
        self._g += g
        self.proportion_frames += int(good.sum())

    def _proportions(self, prior: np.ndarray, S: np.ndarray, g: np.ndarray | None = None) -> np.ndarray:
        """The chain bones' lengths (metres) the keypoints' normal equations ``S L + g = 0``
        (``g`` None: the estimator's own) and the prior (each bone within ``proportion_prior``
        of ``prior``) give, scaled back to the prior's leg length: the keypoints fix
        proportions, not size, and the legs' length is what the root translation's strides and
        the size prior stand on."""
        if not S.any():
            return prior
        g = self._g if g is None else g
        P = np.diag((self.cfg.proportion_prior * prior) ** -2.0)
        L = np.linalg.solve(S + P, P @ prior - g)
        return L * (prior[_LEGS].sum() / L[_LEGS].sum())

    def _blend(self, prior: np.ndarray | None = None) -> np.ndarray:
        """Bone lengths (metres, 24: index 0 unused) of the JDM's body so far and ``prior``'s
        (None: the neutral body's), blended bone by bone (``jdm_proportions``)."""
        w = self.cfg.jdm_proportions
        return w * self._mean_lengths() + (1.0 - w) * (self._neutral_len if prior is None else prior)

    def _mean_lengths(self) -> np.ndarray:
        """The JDM's bone lengths so far (metres, 24; the neutral body's before any frame)."""
        return self._neutral_len.copy() if self.frames == 0 else self._len_sum / self.frames

    def _vote(self, j: np.ndarray, kp: np.ndarray) -> None:
        """Every frame's size vote at once: ``j`` (n, 24, 3) world-oriented JDM joints, ``kp``
        (n, 33, 3) pixels + confidence."""
        cfg = self.cfg
        K_inv, R, t, centre = self._cam
        rows = np.arange(len(j))
        low = np.where(j[:, _LEFT_ANKLE, 1] <= j[:, _RIGHT_ANKLE, 1], _LEFT_ANKLE, _RIGHT_ANKLE)
        u = kp[rows, np.where(low == _LEFT_ANKLE, _ANKLE_LANDMARK[_LEFT_ANKLE],
                              _ANKLE_LANDMARK[_RIGHT_ANKLE])]
        seen = np.isfinite(u).all(-1) & (np.nan_to_num(u[:, 2]) >= cfg.min_conf)
        ray = _rays(u, K_inv) @ R  # world, row vectors (R^T r)
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        slope = -ray[:, 1] / np.maximum(np.hypot(ray[:, 0], ray[:, 2]), 1e-9)  # tan below the horizon
        drop = centre[1] - cfg.ankle_m
        if drop <= 0:
            return
        seen &= slope >= cfg.min_slope
        with np.errstate(divide="ignore", invalid="ignore"):
            ankle_cam = (centre + ray * (drop / -ray[:, 1:2])) @ R.T + t
        v = kp[:, LIMB_LANDMARKS]  # (n, 12, 3)
        use = np.isfinite(v).all(-1) & (np.nan_to_num(v[..., 2]) >= cfg.min_conf)
        use &= LIMB_JOINTS[None] != low[:, None]  # the standing ankle itself fixed the position
        ray_i = _rays(v, K_inv)
        a = np.cross((j[:, LIMB_JOINTS] - j[rows, low][:, None]) @ R.T, ray_i)
        b = -np.cross(ankle_cam[:, None], ray_i)
        num = np.where(use, (a * b).sum(-1), 0.0).sum(-1)
        den = np.where(use, (a * a).sum(-1), 0.0).sum(-1)
        vote = seen & (use.sum(-1) >= cfg.min_points) & (den > 0)
        w = slope[vote] ** 2
        np.add.at(self._votes, np.searchsorted(_BINS, num[vote] / den[vote]), w)
        self._slope_sum += float(w.sum())
        self.camera_frames += int(vote.sum())

    def _camera_cue(self) -> tuple[float, float] | None:
        """(size relative to the JDM's body, its sd) from the votes, or None."""
        inner = self._votes[1:-1]
        total = inner.sum()
        if self.camera_frames < 30 or total <= 0:
            return None
        centres = 0.5 * (_BINS[1:] + _BINS[:-1])
        cdf = np.cumsum(inner) / total
        q25, med, q75 = (centres[np.searchsorted(cdf, q)] for q in (0.25, 0.5, 0.75))
        slope = np.sqrt(self._slope_sum / self.camera_frames)  # rms slope
        systematic = np.deg2rad(self.cfg.pitch_sd_deg) / slope
        spread = (q75 - q25) / 1.35 / np.sqrt(max(self.camera_frames / 30.0, 1.0))
        return float(med), float(np.hypot(systematic, spread) * med)

    def estimate(self) -> BodyEstimate:
        """The body so far (the neutral body before any frame)."""
        cfg = self.cfg
        total = self._neutral_len[_BODY_BONES].sum()
        body = self._blend()  # the size is the blend's; measured proportions keep its leg length
        body_size = body[_BODY_BONES].sum() / total
        prior = body_size if cfg.prior == "jdm" else 1.0
        size, sd, cam = prior, cfg.prior_sd * prior, None
        cue = self._camera_cue()
        if cue is not None:
            jdm_size = self._mean_lengths()[_BODY_BONES].sum() / total
            cam, cam_sd = cue[0] * jdm_size, cue[1] * jdm_size  # the votes measured the JDM's body
            w0, w1 = 1 / sd**2, 1 / cam_sd**2
            size, sd = (w0 * prior + w1 * cam) / (w0 + w1), (w0 + w1) ** -0.5
        gait = self._gait_cue() if self.cfg.gait else None
        g = None
        if gait is not None:  # the size that gives the body the JDM's limbs times the cue's scale
            # (the limbs are what the root was solved with; the torso is a rig's convention)
            g = gait.scale * body_size * self._mean_lengths()[_LIMBS].sum() / body[_LIMBS].sum()
            g_sd = self.cfg.gait_sd * g
            w0, w1 = 1 / sd**2, 1 / g_sd**2
            size, sd = (w0 * size + w1 * g) / (w0 + w1), (w0 + w1) ** -0.5
        shape = self._blend(self._shape_prior)  # the rigs' conventions, the neutral blend's limbs
        walk = body.copy()  # the neutral blend, measured: what the translation walks on
        if self.proportion_frames:  # the measured shapes on the blend's scale, the output's total reported
            shape[_CHAIN] = self._proportions(shape[_CHAIN], self._S)
            walk[_CHAIN] = self._proportions(body[_CHAIN], self._S)
        fit_size = size
        if cfg.stature_m is not None:  # measured: the size that gives the capture's skeleton that stature
            # (its torso the rigs' convention), for it and the body the translation walks on; the
            # refinement's body at the size that gives the walk's torso (the neutral blend's) that
            # stature: the pose a shorter fit body gives, the strides of the skeleton's legs
            # (docs/body.md "Session 27")
            size = cfg.stature_m * body_size / stature_of(self._offsets(shape))
            sd = size * cfg.stature_sd_m / cfg.stature_m
            fit_size = cfg.stature_m * body_size / stature_of(self._offsets(walk))

        def at_size(lengths: np.ndarray, s: float) -> torch.Tensor:  # the blend's lengths at size s
            return self._offsets(lengths * s / body_size)

        fit = at_size(body, fit_size)  # the neutral blend: what the refinement fits on
        offsets, track = at_size(shape, size), at_size(walk, size)
        ratio = shape[_BODY_BONES].sum() / body[_BODY_BONES].sum()
        size, sd, cam = size * ratio, sd * ratio, None if cam is None else cam * ratio
        g = None if g is None else g * ratio
        fit, track = (None if torch.equal(offsets, b) else b for b in (fit, track))
        return BodyEstimate(offsets=offsets, size=float(size), size_sd=float(sd), camera_size=cam,
                            frames=self.frames, camera_frames=self.camera_frames,
                            proportion_frames=self.proportion_frames, fit_offsets=fit,
                            track_offsets=track, gait_size=None if g is None else float(g))

    def _offsets(self, lengths: np.ndarray) -> torch.Tensor:
        """Rest offsets (24, 3) metres, parent frames: bone ``lengths`` (24,) along the rest directions."""
        return torch.as_tensor(self._dir * lengths[:, None], dtype=torch.float32)


@functools.cache
def _neutral_up() -> tuple[float, ...]:
    """Each bone's vertical share at rest in the SMPL neutral body (24; the pelvis's 0)."""
    neutral = Skeleton.smpl_neutral().offsets.double()
    return tuple((neutral[:, 1] / neutral.norm(dim=-1).clamp(min=1e-12)).tolist())


def _rest_height(lengths) -> float:
    """Height (metres) of the head joint above the lower ankle joint when bones of these
    ``lengths`` (24; metres) are laid along the SMPL neutral body's rest directions (Y up)."""
    up = _neutral_up()
    y = [0.0] * len(PARENTS)
    for j in range(1, len(PARENTS)):
        y[j] = y[PARENTS[j]] + float(lengths[j]) * up[j]
    return y[_HEAD] - min(y[_LEFT_ANKLE], y[_RIGHT_ANKLE])


@functools.cache
def _neutral_rest_height() -> float:
    """:func:`_rest_height` of the neutral body itself (1.474 m)."""
    return _rest_height(Skeleton.smpl_neutral().offsets.double().norm(dim=-1).tolist())


NEUTRAL_STATURE_M = 1.70
"""Stature (metres) of the neutral body: its head joint stands 1.474 m above its ankle joints in
the rest pose, plus about 0.23 m from the ankles to the sole and from the head joint to the crown."""


def stature_of(offsets: torch.Tensor) -> float:
    """Stature (metres) of a body with these rest offsets (24, 3; metres, parent frames): the
    neutral body's 1.70 m times the ratio of their heights from the lower ankle to the head joint,
    each body's bone lengths laid along the neutral body's rest directions (the only skeleton the
    1.70 m is known for; a rig's own rest directions are its convention, not the person's). The
    ankles' height above the floor and the crown's above the head joint scale with the rest;
    bones that are not height (collars, shoulders, arms) do not count."""
    return NEUTRAL_STATURE_M * _rest_height(offsets.double().norm(dim=-1).tolist()) / _neutral_rest_height()


def rest_directions(block, where) -> np.ndarray | None:
    """The ``rest_directions`` entry of a checkpoint's capture block (24 rows of 3: each bone's
    unit rest direction in its parent's frame, the pelvis's row zero) as an array, None where
    the block has none; ``where`` (the config file) names it in the error of a malformed one."""
    if block is None:
        return None
    rows_ok = isinstance(block, list) and len(block) == len(PARENTS) and all(
        isinstance(r, list) and len(r) == 3
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in r) for r in block)
    d = np.asarray(block, dtype=np.float64) if rows_ok else None
    if d is None or not np.isfinite(d).all():
        raise InputError(where, f"capture.rest_directions must be {len(PARENTS)} rows of 3 finite numbers")
    if np.abs(d[0]).max() > 1e-6:
        raise InputError(where, "capture.rest_directions: the pelvis (row 0) has no bone: its row must be 0")
    norms = np.linalg.norm(d[1:], axis=-1)
    if np.abs(norms - 1).max() > 1e-3:
        raise InputError(where, "capture.rest_directions: every bone's direction must be a unit vector "
                         f"(lengths {norms.min():.3f}-{norms.max():.3f})")
    d[1:] /= norms[:, None]
    return d


def rest_lengths(block, where) -> np.ndarray | None:
    """The ``rest_lengths`` entry of a checkpoint's capture block (24 bone lengths in metres, the
    pelvis's 0: the prior's bones) as an array, None where the block has none; ``where`` (the
    config file) names it in the error of a malformed one."""
    if block is None:
        return None
    ok = isinstance(block, list) and len(block) == len(PARENTS) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in block)
    try:
        d = np.asarray(block, dtype=np.float64) if ok else None
    except OverflowError:  # an integer beyond any float
        d = None
    if d is None or not np.isfinite(d).all():
        raise InputError(where, f"capture.rest_lengths must be {len(PARENTS)} finite numbers (metres)")
    if d[0] != 0.0:
        raise InputError(where, "capture.rest_lengths: the pelvis (entry 0) has no bone: it must be 0")
    if d[1:].min() <= 0.0 or d[1:].max() > 1.0:
        raise InputError(where, "capture.rest_lengths: every bone must be longer than 0 and at most 1 m "
                         f"(got {d[1:].min():.3f}-{d[1:].max():.3f})")
    return d


def body_summary(est: BodyEstimate) -> dict:
    """What a capture's meta and reports record of an estimated body."""
    return {"stature_m": round(est.stature_m, 3), "size": round(est.size, 4),
            "size_sd": round(est.size_sd, 4),
            "camera_size": None if est.camera_size is None else round(est.camera_size, 4),
            "frames": est.frames, "camera_frames": est.camera_frames,
            "proportion_frames": est.proportion_frames,
            "gait_size": None if est.gait_size is None else round(est.gait_size, 4)}


def landmark_offsets(detector: str) -> np.ndarray:
    """(12, 3) metres: the named detector model's median offset of each limb landmark from its
    joint, heading frame rows (left, up, forward), lateral already turned to the landmark's side."""
    if detector not in DETECTOR_MODELS:
        raise InputError("landmark_bias",
                         f"unknown detector model {detector!r} (known: {sorted(DETECTOR_MODELS)})")
    med = landmark_medians(DETECTOR_MODELS[detector]).double().numpy()[LIMB_LANDMARKS]
    return med * np.stack([SIDE.double().numpy()[LIMB_LANDMARKS], np.ones(12), np.ones(12)], -1)
