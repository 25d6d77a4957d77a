"""Global root translation, the RobustCap way: learned foot contact and root velocity, the
camera's root position when the keypoints are confident, a flat floor.

Per frame, causally (the same code runs offline and live, so the stream equals offline capture):

1. **Feet and velocity.** With ``joints_rel`` the captured joints relative to the pelvis in the
   WORLD orientation (metres) and the six IMUs, the translation network
   (:mod:`diffcap.models.translation_net`, causal LSTM, its state carried from call to call)
   gives foot-contact probabilities and the pelvis velocity. The root moves by the displacement
   of the foot most likely on the ground, negated (so that it stays put), blended with the
   network's velocity by RobustCap's weight ``(clamp(c, 0.5, 0.9) - 0.5) / 0.4`` of the contact
   probability ``c`` — the feet when one surely stands, the velocity in the air.
   Without a network (``net=None``: the rule of earlier versions, kept for comparison) the lower
   foot is taken as the standing one, softly, ``w_left = sigmoid((h_right - h_left) / sharpness)``,
   and there is no velocity term.
2. **Camera.** When the mean confidence of the 12 limb keypoints (shoulders … ankles, the points
   that are SMPL joints) is at least ``conf_threshold`` (RobustCap: 0.8), the camera-frame root
   position that best reprojects the captured joints onto them is solved in closed form
   (translation-only PnP: two linear equations per point, weighted by confidence), taken to the
   world with the camera extrinsics, and the horizontal position is pulled towards it by
   ``pull`` per frame (RobustCap: lerp 0.05; here 0.02). A fix is not taken where the captured
   pose at its solved root misses the keypoints by more than ``max_fit_m`` (rms), nor where it
   lies further than ``gate_m`` (plus ``gate_growth_m_s`` per second since the last fix taken)
   from the track: someone else detected, legs swapped. None snaps the track (RobustCap snaps
   at 1 m: ``reset_m``). Measured in docs/translation.md.
   Not while the keypoints jitter (``max_jitter``), nor, after the first fix, before their
   jitter is known.
   The track's origin is fixed by the first frame: the camera's position of the subject when
   it sees the first frame, else the start; after a blind start the first fix only anchors
   (later fixes are taken relative to it), so the track does not jump by the distance to the
   camera world's origin.
3. **Floor.** While a foot is on the ground (``c >= 0.5``, or always without a network) the
   root height puts the lowest foot joint ``sole_m`` above the floor y = 0 (RobustCap's flat
   floor along gravity); in the air it follows the network's vertical velocity, never below
   that height.

Without a camera (or before its first fix) the trajectory starts at the origin.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float

from diffcap.indices import LANDMARK_JOINTS, PELVIS_IMU
from diffcap.models.translation_net import TranslationNet, translation_inputs

LEFT_FOOT = (7, 10)  # SMPL left ankle, left foot
RIGHT_FOOT = (8, 11)
_LM = np.array(list(LANDMARK_JOINTS))
_JOINT = np.array([LANDMARK_JOINTS[i] for i in _LM])


@dataclass(frozen=True)
class TranslationConfig:
    sharpness_m: float = 0.01
    """Height difference of the feet (m) over which contact moves from one to the other."""
    conf_threshold: float = 0.8
    """Mean limb-keypoint confidence from which the camera estimate is used (RobustCap: 0.8)."""
    min_points: int = 6
    """Fewest limb keypoints (confidence >= 0.5) for a camera estimate."""
    pull: float = 0.02
    """Per-frame lerp towards the camera's horizontal root position (RobustCap: 0.05; under a
    real detector's drifting keypoints 0.02 passes less of their noise into the track)."""
    reset_m: float = float("inf")
    """Snap to the camera estimate when further than this (metres; inf: never). RobustCap
    snaps at 1 m; under a real detector the snaps made the track jump (docs/translation.md)."""
    max_fit_m: float = 0.08
    """No camera fix where the captured pose, placed at its solved root, misses the keypoints by
    more than this (rms, metres at their depth): someone else detected, legs swapped."""
    gate_m: float = 0.5
    """Ignore a camera fix further than this from the track (metres): someone else detected,
    a gross error (inf: take every fix) ..."""
    gate_growth_m_s: float = 1.0
    """... plus this much per second since the last fix taken: the longer the track ran on the
    IMUs alone, the further it may have drifted, so a persistent fix is taken in the end."""
    foot_choice: str = "contact-and-height"
    """Which foot's displacement moves the root (with a network): "contact", the foot the
    network thinks more likely planted (RobustCap), or "contact-and-height", its contact
    probabilities weighted by the soft lower-foot rule (the network often reports both feet
    planted)."""
    sole_m: float = 0.03
    """Height of the lowest foot joint above the floor when standing (SMPL foot joint ~3 cm)."""
    max_jitter: float = 0.01
    """No camera fix while the limb keypoints jitter more than this (median over the confident
    landmarks of their noise, as a fraction of the body's image size; measured from the last
    ``jitter_history`` frames by :func:`~diffcap.inference.refine.keypoint_jitter`): a noisy
    detector would otherwise drag the root around."""
    jitter_history: int = 15

    def __post_init__(self) -> None:
        if not isinstance(self.jitter_history, int) or self.jitter_history < 1:
            raise ValueError(f"jitter_history must be an integer >= 1, got {self.jitter_history!r}")


#: How the root moves between camera fixes: "learned" (the translation network) or "heuristic"
#: (the lower foot stands; no network).
TRANSLATION_MODES = ("learned", "heuristic")


def load_translation(mode: str = "learned", checkpoint: str | None = None) -> TranslationNet | None:
    """The network of a :data:`TRANSLATION_MODES` mode (None for "heuristic"); ``checkpoint``
    another than the shipped one. Loaded once per process and folder, again when its weights
    file changed (a network retrained into the same folder)."""
    if mode not in TRANSLATION_MODES:
        raise ValueError(f"translation must be one of {TRANSLATION_MODES}, got {mode!r}")
    if mode == "heuristic":
        return None
    from diffcap.models.checkpoint import WEIGHTS_FILE
    from diffcap.models.shipped import shipped_translation_checkpoint

    path = Path(checkpoint or shipped_translation_checkpoint()).resolve()
    try:
        stamp = (path / WEIGHTS_FILE).stat().st_mtime_ns
    except OSError:
        stamp = None  # the loader names what is missing
    return _load_translation_net(path, stamp)


@functools.lru_cache(maxsize=4)
def _load_translation_net(path: Path, stamp: int | None) -> TranslationNet:
    from diffcap.models.translation_net import load_translation_net

    return load_translation_net(path)


def tracker_imu(imu_ori, imu_acc, imu_valid, root_ori) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``imu`` argument of :meth:`RootTracker.run`: world orientations with the pelvis
    replaced by ``root_ori`` (held through its dropouts), world accelerations, validity."""
    ori = np.array(imu_ori, dtype=np.float32, copy=True)
    ori[:, PELVIS_IMU] = np.asarray(root_ori, dtype=np.float32)
    valid = np.array(imu_valid, dtype=bool, copy=True)
    # A dropped pelvis keeps its held orientation but reads zero acceleration (as in training,
    # where the dropped sample is NaN -> 0): whatever the input holds there is not a reading.
    acc = np.array(imu_acc, dtype=np.float32, copy=True)
    acc[~valid[:, PELVIS_IMU], PELVIS_IMU] = 0.0
    valid[:, PELVIS_IMU] = True
    return ori, acc, valid


def camera_root(
    rel_cam: Float[np.ndarray, "*frames 24 3"],
    uv: Float[np.ndarray, "*frames 12 2"],
    w: Float[np.ndarray, "*frames 12"],
) -> np.ndarray:
    """Camera-frame root positions t (..., 3) with ``rel_cam`` the joints relative to the root
    in camera axes (metres) and ``uv`` the 12 limb keypoints on the Z = 1 plane: minimises
    sum w (u (X_z + t_z) - (X_x + t_x))^2 + (same for v), linear in t (normal equations, one
    3x3 system per frame). NaN where ill-posed or behind the camera."""
    from diffcap.sensors.keypoint_geometry import root_normal_equations

    X = np.asarray(rel_cam, np.float64)[..., _JOINT, :]
    M, rhs = (a.numpy() for a in root_normal_equations(
        *(torch.as_tensor(np.asarray(a, np.float64)) for a in (X, uv, w))))
    ok = np.abs(np.linalg.det(M)) > 1e-12
    t = np.full(rhs.shape, np.nan)
    t[ok] = np.linalg.solve(M[ok], rhs[ok][..., None])[..., 0]
    t[~(np.isfinite(t).all(-1) & (t[..., 2] > 0.3))] = np.nan
    return t


class RootTracker:
    """Causal root translation (world, metres), frame by frame in order; the per-frame
    quantities (feet, network outputs, camera estimates) of a chunk are computed at once.

    ``net``: the translation network (None: the foot-height rule). It needs the IMUs of every
    frame: :meth:`run` then takes ``imu=(ori (N,6,3,3) world, acc (N,6,3) world m/s², valid (N,6))``
    with the pelvis orientation already held through dropouts.
    """

    def __init__(
        self, K=None, cam_R=None, cam_t=None, use_camera: bool = True,
        config: TranslationConfig | None = None, net: TranslationNet | None = None, fps: float = 60.0,
    ):
        self.cfg = config or TranslationConfig()
        self.fps = float(fps)
        """Frame rate of the stream: the network's velocity (m/s) becomes a step per frame."""
        self.use_camera = use_camera and K is not None and cam_R is not None
        if self.use_camera:
            self.K_inv = np.linalg.inv(np.asarray(K, np.float64))
            self.cam_R = np.asarray(cam_R, np.float64)
            self.cam_t = np.zeros(3) if cam_t is None else np.asarray(cam_t, np.float64)
        self.net = net
        self.state = None
        self.prev_feet: np.ndarray | None = None
        self.xz: np.ndarray | None = None
        self.y: float | None = None
        self.since_fix = 0
        self.cam_offset: np.ndarray | None = None
        """Camera position minus tracked position at the first fix (zero when the camera saw the
        first frame): the camera's root is used relative to it, so the track never jumps to the
        camera's absolute position after a blind start."""
        self.camera_frames = 0
        self.kp_hist: np.ndarray | None = None
        """The last ``jitter_history`` + 1 frames' limb keypoints (Z = 1 plane, confidence)."""

    def _jitter(self, kp2d: np.ndarray) -> np.ndarray:
        """(N,) median noise of the confident limb keypoints of the frames ``kp2d`` (pixels), NaN
        while no frame-to-frame difference has been seen; continues the history of earlier calls."""
        from diffcap.sensors.keypoint_geometry import keypoint_jitter, keypoints_z1

        z1 = keypoints_z1(np.nan_to_num(np.asarray(kp2d, np.float64)[:, _LM]), self.K_inv).double().numpy()
        past = self.kp_hist if self.kp_hist is not None else np.zeros((0,) + z1.shape[1:])
        allkp = np.concatenate([past, z1])
        self.kp_hist = allkp[-(self.cfg.jitter_history + 1):]
        sigma = keypoint_jitter(torch.from_numpy(allkp).float(), 0.5, self.cfg.jitter_history,
                                fill=float("nan"))[len(past):]
        return sigma.nanmedian(-1).values.double().numpy()

    def _camera_estimates(self, rel: np.ndarray, kp2d: np.ndarray) -> np.ndarray:
        """(N, 3) world root positions from the camera, NaN where the keypoints are not
        confident enough (``conf_threshold``, ``min_points``) or the solve is ill-posed."""
        from diffcap.sensors.keypoint_geometry import keypoints_z1

        z1 = keypoints_z1(kp2d[:, _LM], self.K_inv).double().numpy()
        conf = np.clip(z1[..., 2], 0.0, 1.0)
        ok = conf >= 0.5
        w = np.where(ok, conf, 0.0)
        X = (rel @ self.cam_R.T)[..., _JOINT, :]
        t = camera_root(rel @ self.cam_R.T, z1[..., :2], w)
        P = X + t[..., None, :]
        e = P[..., :2] - z1[..., :2] * P[..., 2:]  # metres at each point's depth
        fit = np.sqrt((w * (e * e).sum(-1)).sum(-1) / np.maximum(w.sum(-1), 1e-9))
        bad = (conf.mean(-1) < self.cfg.conf_threshold) | (ok.sum(-1) < self.cfg.min_points)
        t[bad | ~(fit <= self.cfg.max_fit_m)] = np.nan
        return (t - self.cam_t) @ self.cam_R  # cam_R^T (t - cam_t), row vectors

    def _camera_estimate(self, rel: np.ndarray, kp2d: np.ndarray) -> np.ndarray | None:
        """One frame of :meth:`_camera_estimates` (None instead of NaN)."""
        c = self._camera_estimates(np.asarray(rel, np.float64)[None], np.asarray(kp2d)[None])[0]
        return None if np.isnan(c).any() else c

    def _network(self, rel: torch.Tensor, imu) -> tuple[np.ndarray, np.ndarray]:
        """Contact probabilities (N, 2) and world pelvis displacement per frame (N, 3), metres."""
        if imu is None:
            raise ValueError("this tracker has a translation network: pass imu=(ori, acc, valid)")
        ori, acc, valid = (torch.as_tensor(np.asarray(a)) for a in imu)
        x = translation_inputs(ori, acc, valid, rel.float())
        with torch.no_grad():
            logit, vel, self.state = self.net(x[None], self.state)
        root = torch.nan_to_num(ori[:, PELVIS_IMU].double())
        step = (root @ vel[0].double()[..., None])[..., 0] / self.fps
        return torch.sigmoid(logit[0]).double().numpy(), step.numpy()

    def step(
        self, joints_rel: Float[np.ndarray, "24 3"], kp2d: Float[np.ndarray, "33 3"] | None = None,
        imu=None,
    ) -> np.ndarray:
        """One frame -> (3,) world root position (``imu``: this frame's (ori, acc, valid))."""
        kp = None if kp2d is None else np.asarray(kp2d)[None]
        one = None if imu is None else tuple(np.asarray(a)[None] for a in imu)
        return self.run(torch.as_tensor(np.asarray(joints_rel))[None], kp, imu=one)[0].double().numpy()

    def run(self, joints_rel: Float[torch.Tensor, "frames 24 3"], kp2d=None, imu=None) -> torch.Tensor:
        """Many frames in order -> (N, 3) world root positions (continues the tracker's state)."""
        rel = joints_rel.detach().double().numpy()
        n, cfg = len(rel), self.cfg
        if n == 0:
            return torch.zeros(0, 3)
        h_l, h_r = rel[:, list(LEFT_FOOT), 1].min(-1), rel[:, list(RIGHT_FOOT), 1].min(-1)
        feet = np.stack([rel[:, list(LEFT_FOOT)].mean(1), rel[:, list(RIGHT_FOOT)].mean(1)], 1)  # (N, 2, 3)
        low_left = 1.0 / (1.0 + np.exp(-np.clip((h_r - h_l) / cfg.sharpness_m, -60.0, 60.0)))
        if self.net is not None:
            prob, vel_step = self._network(joints_rel.detach(), imu)
            if cfg.foot_choice == "contact":
                w_left = (prob[:, 0] >= prob[:, 1]).astype(np.float64)
            else:  # both feet often look planted to the network: the lower of them stands
                a, b = prob[:, 0] * low_left, prob[:, 1] * (1.0 - low_left)
                w_left = a / np.maximum(a + b, 1e-9)
            c = prob.max(-1)
            w_feet = (np.clip(c, 0.5, 0.9) - 0.5) / 0.4
            grounded = c >= 0.5
        else:
            w_left = low_left
            vel_step = np.zeros((n, 3))
            w_feet = np.ones(n)
            grounded = np.ones(n, dtype=bool)
        cam = np.full((n, 3), np.nan)
        jitter_known = np.zeros(n, dtype=bool)
        if self.use_camera and kp2d is not None:
            cam = self._camera_estimates(rel, np.asarray(kp2d))
            jitter = self._jitter(kp2d)
            jitter_known = ~np.isnan(jitter)
            cam[jitter_known & (jitter > self.cfg.max_jitter)] = np.nan
        has_cam = ~np.isnan(cam).any(-1)
        floor_y = cfg.sole_m - np.minimum(h_l, h_r)
        out = self._recursion(feet, w_left, w_feet, vel_step, grounded, floor_y, cam, has_cam, jitter_known)
        return torch.from_numpy(out).float()

    def _recursion(self, feet, w_left, w_feet, vel_step, grounded, floor_y, cam, has_cam,
                   jitter_known) -> np.ndarray:
        """The sequential part of :meth:`run`: (N, 3) world root positions, float64, continuing
        the state. It runs on Python floats (a frame's arithmetic is a few 2-vectors, where a
        NumPy call costs more than its work), in the order the vector form would."""
        cfg, fps = self.cfg, self.fps
        gate, growth, reset, pull = cfg.gate_m, cfg.gate_growth_m_s, cfg.reset_m, cfg.pull
        n = len(feet)
        feet_l, feet_r = feet[:, 0].tolist(), feet[:, 1].tolist()
        wl, wf, vel = w_left.tolist(), w_feet.tolist(), vel_step.tolist()
        gr, fy, cam_l = grounded.tolist(), floor_y.tolist(), cam.tolist()
        hc, jk = has_cam.tolist(), jitter_known.tolist()
        xz = None if self.xz is None else [float(self.xz[0]), float(self.xz[1])]
        y = self.y
        prev = None if self.prev_feet is None else (self.prev_feet[0].tolist(), self.prev_feet[1].tolist())
        off = None if self.cam_offset is None else [float(self.cam_offset[0]), float(self.cam_offset[1])]
        since, frames = self.since_fix, self.camera_frames
        rows = []
        for t in range(n):  # only the recursion is sequential
            c = cam_l[t]
            if xz is None:
                xz = [c[0], c[2]] if hc[t] else [0.0, 0.0]
                y = fy[t]
                off = [0.0, 0.0] if hc[t] else None
            elif prev is not None:
                a, b = wl[t], 1.0 - wl[t]
                (p0, p1), fl, fr = prev, feet_l[t], feet_r[t]
                f0 = a * (p0[0] - fl[0]) + b * (p1[0] - fr[0])
                f2 = a * (p0[2] - fl[2]) + b * (p1[2] - fr[2])
                w, v = wf[t], vel[t]
                xz = [xz[0] + (w * f0 + (1.0 - w) * v[0]), xz[1] + (w * f2 + (1.0 - w) * v[2])]
                y = fy[t] if gr[t] else max(y + v[1], fy[t])
            # Until the keypoints' jitter is known, a fix may place the track's origin (the
            # camera's absolute position of the subject) but not pull or snap it.
            if hc[t] and (jk[t] or frames == 0):
                frames += 1
                if off is None:  # first fix after a blind start: anchor, no jump
                    off = [c[0] - xz[0], c[2] - xz[1]]
                tx, tz = c[0] - off[0], c[2] - off[1]
                gx, gz = tx - xz[0], tz - xz[1]
                dist = math.sqrt(gx * gx + gz * gz)
                if dist <= gate + growth * since / fps:
                    xz = [tx, tz] if dist > reset else [xz[0] + pull * gx, xz[1] + pull * gz]
                    since = 0
            since += 1  # frames since the last fix taken
            prev = (feet_l[t], feet_r[t])
            rows.append((xz[0], y, xz[1]))
        out = np.array(rows, dtype=np.float64).reshape(n, 3)
        if n:
            self.xz, self.y = np.array(xz), y
            self.prev_feet = np.array(prev)
            self.cam_offset = None if off is None else np.array(off)
        self.since_fix, self.camera_frames = since, frames
        return out
