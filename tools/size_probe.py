"""Probe: can the camera's root path and the pelvis IMU fix the body's size without a floor view?
A benchmark command, not a test; the answer so far is no (docs/body.md, "Tried and rejected").

Each frame's camera-frame root at unit size, ``r1``, solves ``r + J_i ∥ ray_i`` over the 12 limb
keypoints (``J`` the body's joints relative to the root, world-oriented; here the TRUE shape
scaled back to unit size, the best case). A body ``s`` times larger stands ``s`` times farther, so
the true root is ``s r1`` and its world acceleration ``s R^T r1''`` should equal the pelvis IMU's
free acceleration ``a``: ``s = Σ|a|² / Σ a · (R^T r1'')`` (noise sits in the camera side), both
sides smoothed alike (Gaussian, ``--sigma`` frames).

    python tools/size_probe.py --data DIR [--every 5] [--sigma 6] [--scales 0.85,1,1.15] [--band 1,4 [--site]]

``--band LO,HI`` (session 27) fits the gait band instead (Hz; zero-phase Butterworth): the camera
side is the root's image position ``[u, v] = r1_xy / r1_z`` (scale-free) twice differentiated,
times the unit depth smoothed over ``--depth-sigma`` frames (the detector's slow drift then
scales the answer, it is not differentiated), against the IMU's camera-frame x, y acceleration.
``--site`` adds the pelvis sensor's offset from the joint (three constants in the sensor's
frame: ``(R(t) c)'' = R''(t) c``) as unknowns of a least-squares fit; ``--true-site`` instead
removes the true site's own motion from the IMU side (an upper bound: a real suit's site is
known only roughly); ``--clock-search N`` shifts the camera side by up to N frames and keeps the
best-correlated shift (the detector's clock offset). ``--condition oracle`` gives joint-exact
keypoints with no clock offset. ``--align-keypoints N`` instead moves the keypoints onto the IMUs'
clock before the solve (half-frame steps up to N, the best-correlated kept): shifting the camera
side afterwards is not enough, since the solve pairs delayed keypoints with the shape of now.
``--prior-site`` removes the motion of the site the neutral body would have (no truth read).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d

from diffcap.body.skeleton import Skeleton
from diffcap.data.synthesize import sequence_seed, synthesize_recording
from diffcap.indices import FPS, PELVIS_IMU
from diffcap.inference.gait_size import LIMB_JOINTS, LIMB_LANDMARKS
from diffcap.inference.gait_size import unit_root as gait_unit_root
from diffcap.io.formats import list_sources, load_sequences
from diffcap.sensors.detector import delayed
from diffcap.sensors.imu import ImuNoiseModel, ImuSites


def unit_root(joints_rel_world: np.ndarray, kp2d: np.ndarray, K: np.ndarray, cam_R: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame root (metres at the size of ``joints_rel_world``, (N, 24, 3)), NaN
    where fewer than 4 limb keypoints are confident (:func:`diffcap.inference.gait_size.unit_root`)."""
    return gait_unit_root(joints_rel_world[:, LIMB_JOINTS], kp2d[:, LIMB_LANDMARKS], np.linalg.inv(K), cam_R)


def size_from_acceleration(r1_cam: np.ndarray, acc_world: np.ndarray, cam_R: np.ndarray,
                           sigma: float) -> float:
    ok = np.isfinite(r1_cam).all(1)
    idx = np.arange(len(r1_cam))
    r = np.stack([np.interp(idx, idx[ok], r1_cam[ok, k]) for k in range(3)], -1)
    a1 = np.gradient(np.gradient(gaussian_filter1d(r, sigma, axis=0), axis=0), axis=0) * FPS**2 @ cam_R
    a = gaussian_filter1d(acc_world, sigma, axis=0)
    m = ok.copy()
    edge = 3 * int(sigma)
    m[:edge], m[len(m) - edge:] = False, False
    return float((a[m] ** 2).sum() / (a[m] * a1[m]).sum())


def size_from_gait_band(r1_cam: np.ndarray, acc_world: np.ndarray, cam_R: np.ndarray,
                        band: tuple[float, float], depth_sigma: float = 30.0,
                        ori_world: np.ndarray | None = None, clock_search: int = 0,
                        windows: int = 0, with_corr: bool = False) -> float | tuple[float, float]:
    """Size from the gait band (see the module docstring): ``Σ|a|² / Σ a·b`` with the camera side
    ``b`` (noise on it), or with ``ori_world`` (N, 3, 3) the least-squares size beside the site's
    three offsets. NaN when too few frames are usable."""
    from scipy.signal import butter, sosfiltfilt

    ok = np.isfinite(r1_cam).all(1)
    if ok.sum() < 150:
        return (float("nan"), float("nan")) if with_corr else float("nan")
    idx = np.arange(len(r1_cam))
    r = np.stack([np.interp(idx, idx[ok], r1_cam[ok, k]) for k in range(3)], -1)
    sos = butter(2, list(band), btype="band", fs=FPS, output="sos")
    uv = sosfiltfilt(sos, r[:, :2] / r[:, 2:3], axis=0)
    depth = gaussian_filter1d(r[:, 2], depth_sigma)[:, None]  # unit size, slow: not differentiated
    b = depth * np.gradient(np.gradient(uv, axis=0), axis=0) * FPS**2
    a = sosfiltfilt(sos, (acc_world @ cam_R.T)[:, :2], axis=0)
    m = ok.copy()
    m[:60], m[len(m) - 60:] = False, False
    if ori_world is None:  # the shift of the camera side that correlates best (the clock offset)
        shifts = [np.roll(b, d, axis=0) for d in range(-clock_search, clock_search + 1)]
        best = max(shifts, key=lambda bd: (a[m] * bd[m]).sum() / np.sqrt((bd[m] ** 2).sum()))
        if windows:  # the median of per-window fits: a few windows with gross detector errors lose
            idx = np.flatnonzero(m)
            fits = [(a[w] ** 2).sum() / (a[w] * best[w]).sum()
                    for w in (idx[i : i + windows] for i in range(0, len(idx) - windows // 2, windows))
                    if (a[w] * best[w]).sum() > 0]
            return float(np.median(fits)) if fits else float("nan")
        size = float((a[m] ** 2).sum() / (a[m] * best[m]).sum())
        if with_corr:  # and how well the two sides agree (their correlation)
            return size, float((a[m] * best[m]).sum() / np.sqrt((a[m] ** 2).sum() * (best[m] ** 2).sum()))
        return size
    rpp = np.gradient(np.gradient(np.nan_to_num(ori_world), axis=0), axis=0) * FPS**2
    site = sosfiltfilt(sos, np.einsum("ij,njk->nik", cam_R, rpp)[:, :2, :], axis=0)
    A = np.concatenate([b[m][..., None], site[m]], -1).reshape(-1, 4)
    y = a[m].reshape(-1)
    f = np.isfinite(A).all(1) & np.isfinite(y)
    return float(np.linalg.lstsq(A[f], y[f], rcond=None)[0][0])


def bone_total(joints: np.ndarray) -> float:
    """Mean over frames of the summed bone lengths (metres) of joints (N, 24, 3)."""
    from diffcap.indices import PARENTS

    j = np.asarray(joints, dtype=np.float64)
    bones = [np.linalg.norm(j[:, k] - j[:, PARENTS[k]], axis=-1) for k in range(1, len(PARENTS))]
    return float(np.mean(sum(bones)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--every", type=int, default=5)
    p.add_argument("--sigma", type=float, default=6.0)
    p.add_argument("--scales", default="0.85,1,1.15")
    p.add_argument("--frames", type=int, default=900)
    p.add_argument("--band", default=None, help="LO,HI Hz: fit the gait band (session 27)")
    p.add_argument("--depth-sigma", type=float, default=30.0)
    p.add_argument("--site", action="store_true", help="with --band: the pelvis sensor's offset as unknowns")
    p.add_argument("--true-site", action="store_true", help="with --band: remove the true site's own motion")
    p.add_argument("--prior-site", action="store_true",
                   help="with --band: remove the motion of the site the neutral body would have (no truth)")
    p.add_argument("--clock-search", type=int, default=0, help="with --band: frames of clock offset searched")
    p.add_argument("--condition", default="clean")
    p.add_argument("--align-keypoints", type=float, default=0.0,
                   help="with --band: search the clock offset up to this many frames (half-frame steps) "
                        "by moving the keypoints, before the solve")
    p.add_argument("--shape", choices=("true", "jdm"), default="true",
                   help="the body shape the root is solved with: the truth's (best case) or the shipped "
                        "model's JDM joints, as a capture has them")
    p.add_argument("--windows", type=int, default=0,
                   help="with --band: the median of fits over windows of N frames")
    a = p.parse_args(argv)
    band = tuple(float(x) for x in a.band.split(",")) if a.band else None
    pipe = None
    if a.shape == "jdm":
        from diffcap.inference.pipeline import CaptureConfig, Pipeline

        pipe = Pipeline.load(None, CaptureConfig(threads=1))
    ratios = []
    for path in list_sources(Path(a.data), "bvh")[:: a.every]:
        for stem, seq in load_sequences(path, "bvh", None, None, None):
            seq = seq.slice(0, min(len(seq), a.frames))
            for s in (float(x) for x in a.scales.split(",")):
                sq = replace(seq, skeleton=replace(seq.skeleton, offsets=seq.skeleton.offsets * s),
                             trans=seq.trans * s)
                rec = synthesize_recording(sq, a.condition, seed=sequence_seed(stem, 0),
                                           imu_noise=ImuNoiseModel())
                shape = (rec.gt_joints - rec.gt_joints[:, :1]) / s  # the true shape at unit size
                unit = 1.0  # the shape's size relative to the true body at unit size
                if a.shape == "jdm":  # the capture's own shape: the JDM's joints (world-oriented, root at 0)
                    cap = pipe.capture(rec.without_truth())
                    shape = cap.jdm_joints.double().numpy()
                    unit = bone_total(shape) / bone_total(rec.gt_joints - rec.gt_joints[:, :1]) * s
                r1 = unit_root(shape, rec.kp2d, rec.K, rec.cam_R)
                if band is None:
                    est = size_from_acceleration(r1, rec.imu_acc[:, PELVIS_IMU], rec.cam_R, a.sigma)
                else:
                    acc_w = rec.imu_acc[:, PELVIS_IMU].astype(np.float64)
                    if a.true_site or a.prior_site:  # the site's own motion, (R c)'', off the IMU side
                        neutral = Skeleton.smpl_neutral().offsets
                        body = neutral if a.prior_site else torch.from_numpy(rec.rest_offsets)
                        site = ImuSites.from_offsets(body.double())
                        rot = np.nan_to_num(rec.imu_ori[:, PELVIS_IMU].astype(np.float64))
                        rpp = np.gradient(np.gradient(rot, axis=0), axis=0) * FPS**2
                        acc_w = acc_w - rpp @ site.offsets[PELVIS_IMU].numpy()
                    if a.align_keypoints:  # the keypoints moved onto the IMUs' clock, then solved
                        fits = []
                        for c in np.arange(-a.align_keypoints, a.align_keypoints + 0.25, 0.5):
                            kp = delayed(torch.from_numpy(rec.kp2d).float(), -float(c)).numpy()
                            fits.append(size_from_gait_band(unit_root(shape, kp, rec.K, rec.cam_R), acc_w,
                                                            rec.cam_R, band, a.depth_sigma, with_corr=True))
                        est = max(fits, key=lambda f: f[1] if np.isfinite(f[1]) else -1.0)[0]
                    else:
                        est = size_from_gait_band(r1, acc_w, rec.cam_R, band, a.depth_sigma,
                                                  rec.imu_ori[:, PELVIS_IMU] if a.site else None,
                                                  a.clock_search, a.windows)
                acc = float(np.sqrt((rec.imu_acc[:, PELVIS_IMU] ** 2).sum(-1).mean()))
                est = est * unit  # the size the cue gives the true body
                ratios.append(est / s)
                print(f"{stem[:40]:40s} x{s:.2f}  size {est:7.3f}  ratio {est / s:7.3f}  "
                      f"pelvis acc rms {acc:.2f} m/s²", flush=True)
    if not ratios:
        print("no clips", file=sys.stderr)
        return 1
    r = np.array(ratios)
    r = r[np.isfinite(r)]
    print(f"{len(r)} captures: estimated / true size median {np.median(r):.3f}, "
          f"within 10 %: {100 * np.mean(np.abs(r - 1) <= 0.1):.0f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
