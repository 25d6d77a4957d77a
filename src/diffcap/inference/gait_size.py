"""The body's size from the gait: the camera sees the root move, the pelvis IMU feels it in m/s².

Monocular keypoints fix a body only up to its size (a body ``k`` times larger stands ``k`` times
farther); the accelerometers are metric. Session 10's attempt (``docs/body.md``) compared the
root's 3-D path, depth included, twice differentiated, and drowned in the detector's slow depth
drift. Here only the root's image position ``[u, v]`` (no size in it) is differentiated, in the
gait band (1-4 Hz), and scaled by the root's depth smoothed over half a second; the product is
the root's camera-frame x, y acceleration at the body's assumed size, which the pelvis sensor
measures in metres (after its own site's motion ``(R(t) c)''`` is taken off, ``c`` the site a
neutral body would have: :class:`~diffcap.sensors.imu.ImuSites`). The ratio is the size.

Two things make it work on a real detector (``tools/size_probe.py``, docs/body.md "A lead"):
the video's clock offset against the IMUs (1-3 frames) is found by moving the keypoints onto the
IMUs' clock before the root is solved (shifting the camera side afterwards is not enough: the
solve would pair late keypoints with the shape of now), and the root is solved with the
capture's own JDM joints. NumPy only (no SciPy at run time): the band-pass is a zero-phase
frequency-domain filter with cosine edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from diffcap.indices import LANDMARK_JOINTS
from diffcap.sensors.keypoint_geometry import keypoints_z1, root_normal_equations

LIMB_LANDMARKS = np.array(list(LANDMARK_JOINTS))
"""The 12 limb landmarks (MediaPipe indices) ..."""
LIMB_JOINTS = np.array(list(LANDMARK_JOINTS.values()))
"""... and the joints they sit on (SMPL indices)."""


@dataclass(frozen=True)
class GaitCue:
    scale: float
    """Size of the true body relative to the shape the root was solved with (1: the same)."""
    corr: float
    """Correlation of the two sides in the gait band (1: identical)."""
    clock_frames: float
    """The video's clock offset found (frames; positive: the video shows each moment late)."""
    band_rms: float
    """RMS of the pelvis acceleration in the gait band (m/s²): how much gait there was."""
    frames: int
    """Frames the fit used."""


def bandpass(x: np.ndarray, fps: float, lo: float, hi: float, edge: float = 0.25) -> np.ndarray:
    """Zero-phase band-pass of ``x`` (frames, ...) along axis 0 between ``lo`` and ``hi`` Hz
    (cosine edges ``edge`` Hz wide), the ends mirrored first so that they do not ring."""
    n = x.shape[0]
    pad = min(n - 1, int(fps))
    y = np.concatenate([x[pad:0:-1], x, x[-2 : -pad - 2 : -1]], 0) if pad > 0 else x
    f = np.fft.rfftfreq(y.shape[0], 1.0 / fps)
    gain = np.clip((f - (lo - edge)) / (2 * edge), 0, 1) * np.clip(((hi + edge) - f) / (2 * edge), 0, 1)
    gain = 0.5 - 0.5 * np.cos(np.pi * gain)
    spec = np.fft.rfft(y, axis=0) * gain.reshape(-1, *([1] * (y.ndim - 1)))
    return np.fft.irfft(spec, n=y.shape[0], axis=0)[pad : pad + n]


def smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing of ``x`` (frames,) over ``sigma`` frames, the ends held."""
    r = int(3 * sigma)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    y = np.concatenate([np.full(r, x[0]), x, np.full(r, x[-1])])
    return np.convolve(y, k, mode="valid")


def shifted(x: np.ndarray, frames: float) -> np.ndarray:
    """``x`` (frames, ...) read ``frames`` later (frame t gets t + frames), linear, ends held."""
    n = x.shape[0]
    src = np.clip(np.arange(n, dtype=np.float64) + frames, 0, n - 1)
    lo = np.minimum(np.floor(src).astype(int), n - 2)
    w = (src - lo).reshape(-1, *([1] * (x.ndim - 1)))
    return x[lo] * (1 - w) + x[lo + 1] * w


def unit_root(shape_world: np.ndarray, kp_limb: np.ndarray, K_inv: np.ndarray, cam_R: np.ndarray,
              min_conf: float = 0.6) -> np.ndarray:
    """(N, 3) camera-frame root (metres at the size of ``shape_world``) that puts the 12 limb
    joints (N, 12, 3; world orientation, root at 0) on the rays of their keypoints (N, 12, 3:
    pixels + confidence): :func:`~diffcap.sensors.keypoint_geometry.root_normal_equations`; NaN
    with fewer than 4 confident."""
    z1 = keypoints_z1(np.asarray(kp_limb, np.float64), K_inv).double()
    J = np.asarray(shape_world, np.float64) @ cam_R.T
    ok = np.isfinite(J).all(-1)
    w = torch.where(z1[..., 2] >= min_conf, z1[..., 2], torch.zeros_like(z1[..., 2])) * torch.from_numpy(ok)
    M, rhs = root_normal_equations(torch.from_numpy(np.nan_to_num(J)), z1[..., :2], w)
    out = np.linalg.solve(M.numpy() + 1e-9 * np.eye(3), rhs.numpy()[..., None])[..., 0]
    out[(w > 0).sum(-1).numpy() < 4] = np.nan
    return out


def gait_scale(shape_world: np.ndarray, kp_limb: np.ndarray, K: np.ndarray, cam_R: np.ndarray,
               pelvis_acc_world: np.ndarray, pelvis_ori_world: np.ndarray, site: np.ndarray, fps: float,
               band: tuple[float, float] = (1.0, 4.0), max_clock: float = 4.0, depth_sigma: float = 30.0,
               margin: int = 30) -> GaitCue | None:
    """The size of the true body relative to ``shape_world`` (N, 12, 3: the limb joints, world
    orientation, root at 0, metres) from its keypoints ``kp_limb`` (N, 12, 3), the camera (``K``
    pixels; ``cam_R`` world -> camera) and the pelvis sensor's free acceleration (N, 3; world,
    m/s²) and orientation (N, 3, 3; world), its site ``site`` (3,) metres in the sensor's bone
    frame. The clock offset is searched in half frames up to ``max_clock``; None with fewer than
    ``2 * margin + 90`` usable frames."""
    n = len(shape_world)
    if n < 2 * margin + 90:
        return None
    acc = np.nan_to_num(np.asarray(pelvis_acc_world, np.float64))
    rot = np.nan_to_num(np.asarray(pelvis_ori_world, np.float64))
    rot_dd = np.gradient(np.gradient(rot, axis=0), axis=0) * fps**2
    joint_acc = acc - rot_dd @ np.asarray(site, np.float64)  # the pelvis joint's, not the site's
    a = bandpass(joint_acc @ cam_R.T, fps, *band)[:, :2]
    K_inv = np.linalg.inv(np.asarray(K, np.float64))
    best = None
    for clock in np.arange(-max_clock, max_clock + 0.25, 0.5):
        r = unit_root(shape_world, shifted(kp_limb, float(clock)), K_inv, cam_R)
        ok = np.isfinite(r).all(1) & (r[:, 2] > 0.1)
        if ok.sum() < 2 * margin + 90:
            continue
        idx = np.arange(n)
        r = np.stack([np.interp(idx, idx[ok], r[ok, k]) for k in range(3)], -1)
        uv = bandpass(r[:, :2] / r[:, 2:3], fps, *band)
        b = smooth(r[:, 2], depth_sigma)[:, None] * np.gradient(np.gradient(uv, axis=0), axis=0) * fps**2
        m = ok.copy()
        m[:margin], m[n - margin :] = False, False
        ab, aa, bb = (a[m] * b[m]).sum(), (a[m] ** 2).sum(), (b[m] ** 2).sum()
        if ab <= 0 or bb <= 0:
            continue
        corr = ab / np.sqrt(aa * bb)
        if best is None or corr > best.corr:
            best = GaitCue(scale=float(aa / ab), corr=float(corr), clock_frames=float(clock),
                           band_rms=float(np.sqrt((a[m] ** 2).sum(-1).mean())), frames=int(m.sum()))
    return best
