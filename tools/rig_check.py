"""Check BVH retargeting per rig against the source files (needs the datasets; not a test).

For a few clips of each rig: the BVH reader's forward kinematics against an independent one
(scipy Euler angles), the retargeted SMPL-24 joints against the source joints they stand on
(metres after the unit conversion), the subject's size, the frame rate, and the bone frames of
the two twist rules (pelvis and head pitch, IMU orientation change).

    .venv/bin/python tools/rig_check.py [--clips 3] [--root /work/data]
"""

from __future__ import annotations

import argparse
import glob
import random
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from diffcap.body import local_to_global
from diffcap.body.retarget import JOINT_MAPS, UP_TO_Y, strip_namespace
from diffcap.geometry import geodesic_angle
from diffcap.indices import IMU_JOINTS, IMU_NAMES, JOINT_INDEX, JOINT_NAMES
from diffcap.io.bvh import BvhMotion, read_bvh
from diffcap.io.bvh_motion import load_bvh

RIGS = {
    "bandai-2": "bn2/data/*.bvh",
    "bandai-1": "bn1/data/*.bvh",
    "cmu-iclone": "cmu/All_BVH/subjects/*/*.bvh",
    "accad-female1": "accad/accad/Female1_bvh/*.bvh",
    "accad-male1": "accad/accad/Male1_bvh/*.bvh",
    "accad-male2": "accad/accad/Male2_bvh/*.bvh",
    "cmu-daz": "cmudaz/cmu-daz/*/*.bvh",
}


def scipy_fk(m: BvhMotion) -> np.ndarray:
    """Joint positions (F, J, 3), file units and axes, by an independent implementation."""
    F = m.num_frames
    rot = [None] * len(m.joints)
    pos = [None] * len(m.joints)
    col = 0
    for ji, j in enumerate(m.joints):
        block = m.channels[:, col : col + len(j.channels)]
        col += len(j.channels)
        t = np.repeat(j.offset[None], F, 0)
        order, angles = "", []
        for k, c in enumerate(j.channels):
            if c.endswith("position"):
                t[:, "XYZ".index(c[0])] = block[:, k]
            else:
                order += c[0]
                angles.append(block[:, k])
        r = Rotation.from_euler(order, np.stack(angles, -1), degrees=True) if order else Rotation.identity(F)
        if j.parent < 0:
            rot[ji], pos[ji] = r, t
        else:
            rot[ji] = rot[j.parent] * r
            pos[ji] = pos[j.parent] + rot[j.parent].apply(t)
    return np.stack(pos, 1)


def anchors(m: BvhMotion, P: np.ndarray, key: str) -> tuple[np.ndarray, list[int]]:
    """Source positions (F, 24, 3) of every mapped SMPL joint and the mapped joints' indices."""
    idx = {strip_namespace(n): i for i, n in enumerate(m.names)}
    out = np.zeros((P.shape[0], 24, 3))
    mapped = []
    for j, name in enumerate(JOINT_NAMES):
        a = JOINT_MAPS[key][name]
        if a is None:
            continue
        mapped.append(j)
        if isinstance(a, str):
            out[:, j] = P[:, idx[a]]
        else:
            out[:, j] = (1 - a[2]) * P[:, idx[a[0]]] + a[2] * P[:, idx[a[1]]]
    return out, mapped


def pitch_deg(R: torch.Tensor) -> torch.Tensor:
    """Elevation of a frame's forward (+Z) axis, degrees: + is tilted back, - forward."""
    return torch.rad2deg(torch.asin(R[..., 1, 2].clamp(-1, 1)))


def check(path: str) -> dict:
    m = read_bvh(path)
    fps = 1.0 / m.frame_time
    old = load_bvh(path, fps=fps, twist_reference="frame0")
    new = load_bvh(path, fps=fps, twist_reference="rest")
    key, scale, up = new.meta["joint_map"], new.meta["unit_scale"], new.meta["up"]
    P = scipy_fk(m)
    _, P_reader = m.global_transforms()
    reader_err = float(np.abs(P - P_reader.numpy()).max()) * scale * 1000
    src, mapped = anchors(m, P, key)
    src = scale * src @ UP_TO_Y[up].numpy().T
    err = np.linalg.norm(new.joints().double().numpy()[:, mapped] - src[:, mapped], axis=-1) * 1000
    rest = new.skeleton.rest_joints()
    J = JOINT_INDEX
    height = float(rest[J["head"], 1] - rest[[J["left_ankle"], J["right_ankle"]], 1].min())
    leg = float(new.skeleton.offsets[[J["left_knee"], J["left_ankle"]]].norm(dim=-1).sum())
    arm = float(new.skeleton.offsets[[J["left_elbow"], J["left_wrist"]]].norm(dim=-1).sum())
    G_old, G_new = local_to_global(old.local_rot.double()), local_to_global(new.local_rot.double())
    imu = torch.rad2deg(geodesic_angle(G_old[:, list(IMU_JOINTS)], G_new[:, list(IMU_JOINTS)]))
    resampled = load_bvh(path, twist_reference="rest")
    return dict(
        map=key, unit=scale, up=up, fps=fps, frames=m.num_frames, out_frames=len(resampled),
        out_fps=resampled.fps, reader_mm=reader_err, mean_mm=float(err.mean()),
        max_mm=float(err.max()), worst=JOINT_NAMES[mapped[int(err.max(0).argmax())]],
        head_over_ankle_m=height, shank_thigh_m=leg, arm_m=arm, frames_from=new.meta["bone_frames_from"],
        pelvis_pitch_old=float(pitch_deg(G_old[0, 0])), pelvis_pitch_new=float(pitch_deg(G_new[0, 0])),
        pelvis_pitch_old_med=float(pitch_deg(G_old[:, 0]).median()),
        pelvis_pitch_new_med=float(pitch_deg(G_new[:, 0]).median()),
        head_pitch_old_med=float(pitch_deg(G_old[:, 15]).median()),
        head_pitch_new_med=float(pitch_deg(G_new[:, 15]).median()),
        imu_change_deg={n: float(imu[:, k].mean()) for k, n in enumerate(IMU_NAMES)},
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="/work/data")
    ap.add_argument("--clips", type=int, default=3)
    args = ap.parse_args()
    summary = []
    for rig, pattern in RIGS.items():
        files = sorted(glob.glob(str(Path(args.root) / pattern)))
        random.Random(0).shuffle(files)
        rows = []
        for f in files[: args.clips]:
            r = check(f)
            rows.append(r)
            imu = " ".join(f"{k} {v:.0f}" for k, v in r["imu_change_deg"].items())
            fields = " ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}"
                              for k, v in r.items() if k != "imu_change_deg")
            print(f"{rig:14s} {Path(f).stem[:30]:30s} {fields} imu_change_deg: {imu}")
        if rows:
            keys = [k for k, v in rows[0].items() if isinstance(v, float)]
            mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
            mean["max_mm"] = max(r["max_mm"] for r in rows)
            imu = {k: float(np.mean([r["imu_change_deg"][k] for r in rows])) for k in IMU_NAMES}
            summary.append((rig, len(rows), mean, imu, sorted({r["frames_from"].split(" + ")[0].split(" ")[0]
                                                            for r in rows})))
    print("\nper rig (mean over clips; max_mm the largest):")
    for rig, n, m, imu, frm in summary:
        print(f"{rig:14s} n={n} mapped-joint error mean {m['mean_mm']:.2f} max {m['max_mm']:.1f} mm; "
              f"head over ankles {m['head_over_ankle_m']:.2f} m; pelvis pitch frame 0 "
              f"{m['pelvis_pitch_old']:+.1f} -> {m['pelvis_pitch_new']:+.1f}, median "
              f"{m['pelvis_pitch_old_med']:+.1f} -> {m['pelvis_pitch_new_med']:+.1f}; head pitch median "
              f"{m['head_pitch_old_med']:+.1f} -> {m['head_pitch_new_med']:+.1f}; IMU change "
              + " ".join(f"{k} {v:.0f}" for k, v in imu.items()) + f"; frames from {frm}")


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    main()
