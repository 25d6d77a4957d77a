"""IMU / camera calibration recovers known mountings, IMU heading, camera rotation and clock offset."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from diffcap.data.procedural import procedural_walk
from diffcap.geometry import axis_angle_to_matrix, axis_rotation, geodesic_angle, matrix_to_quat
from diffcap.intake.calibration import (
    AccelerationFormat,
    ImuCalibration,
    a_pose_bone_rotations,
    apply_calibration,
    average_rotations,
    imu_to_camera_rotation,
    imu_world_to_body_world,
    sensor_to_bone_offsets,
    time_offset_from_jump,
)
from diffcap.sensors.camera import look_at_rotation
from diffcap.sensors.imu import GRAVITY, synthesize_imu

FPS = 60.0
G_UP = torch.tensor([0.0, GRAVITY, 0.0])
ORI_NOISE_DEG = 0.5
ACC_NOISE = 0.05


def _deg(R0: torch.Tensor, R1: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(geodesic_angle(R0, R1))


def _random_rotations(gen: torch.Generator, n: int, max_deg: float) -> torch.Tensor:
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1)
    angle = torch.rand(n, 1, generator=gen) * math.radians(max_deg)
    return axis_angle_to_matrix(axis * angle)


def _jitter(gen: torch.Generator, *shape: int, deg: float = ORI_NOISE_DEG) -> torch.Tensor:
    return axis_angle_to_matrix(torch.randn(*shape, 3, generator=gen) * math.radians(deg))


def _tremor(gen: torch.Generator, frames: int) -> torch.Tensor:
    """A hand's slow ~1 degree wobble plus sensor jitter, as world-frame rotations."""
    axis = torch.nn.functional.normalize(torch.randn(3, generator=gen), dim=0)
    t = torch.arange(frames) / FPS
    wobble = axis_angle_to_matrix(axis * math.radians(1.0) * torch.sin(2 * math.pi * 0.7 * t)[:, None])
    return wobble @ _jitter(gen, frames)


@dataclass
class Scene:
    """Ground truth and the raw streams a real capture session would give."""

    R_WI: torch.Tensor
    R_SB: torch.Tensor
    R_CW: torch.Tensor
    heading: float
    held_world: torch.Tensor  # raw R_IS of the sensor held along the world axes
    held_camera: torch.Tensor  # raw R_IS of the sensor held along the camera axes
    tpose_ori: torch.Tensor
    tpose_acc: torch.Tensor  # accelerometer: specific force, sensor frame, m/s^2
    walk_bone: torch.Tensor  # truth, world
    walk_acc: torch.Tensor  # truth, world free acceleration
    walk_ori: torch.Tensor  # raw, noisy
    walk_ori_clean: torch.Tensor
    walk_acc_raw: torch.Tensor


def _raw(
    R_WI: torch.Tensor,
    R_SB: torch.Tensor,
    bone: torch.Tensor,
    free_acc: torch.Tensor,
    gen: torch.Generator,
    noisy: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw R_IS and accelerometer reading (specific force, sensor frame) of bone-mounted sensors."""
    R_WS = bone @ R_SB.transpose(-1, -2)
    R_IS_true = R_WI.T @ R_WS
    f_S = (R_WS.transpose(-1, -2) @ (free_acc + G_UP)[..., None])[..., 0]
    if not noisy:
        return R_IS_true, f_S
    R_IS = R_IS_true @ _jitter(gen, *bone.shape[:2])
    return R_IS, f_S + ACC_NOISE * torch.randn(f_S.shape, generator=gen)


@pytest.fixture(scope="module")
def scene() -> Scene:
    gen = torch.Generator().manual_seed(7)
    z_up = axis_rotation("X", torch.tensor(math.pi / 2))  # world Y (up) -> inertial Z
    yaw = axis_rotation("Z", torch.rand((), generator=gen) * 2 * math.pi)
    R_WI = (yaw @ z_up).T
    R_SB = _random_rotations(gen, 6, 90.0)
    heading = float(torch.rand((), generator=gen) * 2 * math.pi - math.pi)
    eye = torch.tensor([2.0, 1.6, 4.0])
    R_CW = look_at_rotation(eye, torch.tensor([0.0, 1.0, 0.0]), roll_rad=0.05)
    n_held, n_pose = 180, 180
    held_world = R_WI.T @ _tremor(gen, n_held)
    held_camera = R_WI.T @ R_CW.T @ _tremor(gen, n_held)
    tpose_bone = axis_rotation("Y", torch.tensor(heading)).expand(n_pose, 6, 3, 3)
    tpose_ori, tpose_acc = _raw(R_WI, R_SB, tpose_bone, torch.zeros(n_pose, 6, 3), gen)
    walk = procedural_walk(seconds=6.0, fps=FPS, seed=3)
    glob, joints = walk.fk()
    bone, acc = synthesize_imu(glob, joints, FPS)
    walk_ori, walk_acc_raw = _raw(R_WI, R_SB, bone, acc, gen)
    clean, _ = _raw(R_WI, R_SB, bone, acc, gen, noisy=False)
    return Scene(
        R_WI,
        R_SB,
        R_CW,
        heading,
        held_world,
        held_camera,
        tpose_ori,
        tpose_acc,
        bone,
        acc,
        walk_ori,
        clean,
        walk_acc_raw,
    )


@pytest.fixture(scope="module")
def calib(scene: Scene) -> ImuCalibration:
    R_WI = imu_world_to_body_world(scene.held_world)
    return sensor_to_bone_offsets(
        scene.tpose_ori, scene.tpose_acc, R_WI, AccelerationFormat.accelerometer(), heading=scene.heading
    )


def test_imu_world_recovered(scene: Scene, calib: ImuCalibration) -> None:
    assert float(_deg(calib.R_WI, scene.R_WI)) < 2.0


def test_mounting_offsets_recovered(scene: Scene, calib: ImuCalibration) -> None:
    assert float(_deg(calib.R_SB, scene.R_SB).max()) < 2.0


def test_calibrated_walk_matches_truth(scene: Scene, calib: ImuCalibration) -> None:
    clean, _ = apply_calibration(scene.walk_ori_clean, scene.walk_acc_raw, calib)
    assert float(_deg(clean, scene.walk_bone).max()) < 2.0  # calibration error alone
    bone, acc = apply_calibration(scene.walk_ori, scene.walk_acc_raw, calib)
    err = _deg(bone, scene.walk_bone)
    assert float(err.mean()) < 2.0 and float(err.quantile(0.99)) < 3.0
    rmse = (acc - scene.walk_acc).square().mean().sqrt()
    assert float(rmse) < 0.3  # noise 0.05 plus the gravity that 0.5 degree of tilt jitter leaks


def test_camera_rotation_recovered(scene: Scene, calib: ImuCalibration) -> None:
    R_CW = imu_to_camera_rotation(scene.held_camera, calib.R_WI)
    assert float(_deg(R_CW, scene.R_CW)) < 2.0


def test_a_pose_calibration(scene: Scene) -> None:
    gen = torch.Generator().manual_seed(11)
    expected = a_pose_bone_rotations(70.0)
    world = axis_rotation("Y", torch.tensor(scene.heading)) @ expected
    ori, acc = _raw(scene.R_WI, scene.R_SB, world.expand(150, 6, 3, 3), torch.zeros(150, 6, 3), gen)
    fmt = AccelerationFormat.accelerometer()
    good = sensor_to_bone_offsets(
        ori, acc, scene.R_WI, fmt, expected_bone_rot=expected, heading=scene.heading
    )
    assert float(_deg(good.R_SB, scene.R_SB).max()) < 2.0
    as_t = sensor_to_bone_offsets(ori, acc, scene.R_WI, fmt, heading=scene.heading)
    assert float(_deg(as_t.R_SB[:2], scene.R_SB[:2]).min()) > 60.0  # forearms: the pose matters
    assert float(_deg(as_t.R_SB[2:], scene.R_SB[2:]).max()) < 2.0


def test_quaternion_input_equals_matrix_input(scene: Scene, calib: ImuCalibration) -> None:
    q = matrix_to_quat(scene.walk_ori[:50])
    bone_q, acc_q = apply_calibration(q, scene.walk_acc_raw[:50], calib)
    bone_m, acc_m = apply_calibration(scene.walk_ori[:50], scene.walk_acc_raw[:50], calib)
    torch.testing.assert_close(bone_q, bone_m, atol=1e-5, rtol=0)
    torch.testing.assert_close(acc_q, acc_m, atol=1e-4, rtol=0)


def test_acceleration_formats_agree(scene: Scene) -> None:
    """One physical stream in five encodings gives the same world free acceleration."""
    R_IS, f_S = scene.walk_ori_clean[:120], scene.walk_acc_raw[:120]
    R_WI = scene.R_WI
    f_I = (R_IS @ f_S[..., None])[..., 0]
    free_I = f_I - G_UP @ R_WI  # world up gravity expressed in I, removed
    encodings = {
        AccelerationFormat.accelerometer(): f_S,
        AccelerationFormat.accelerometer("g"): f_S / GRAVITY,
        AccelerationFormat(kind="specific_force", frame="inertial"): f_I,
        AccelerationFormat(): free_I,
        AccelerationFormat.noitom(): -free_I / GRAVITY,
    }
    zero_bias = torch.zeros(6, 3)
    outs = []
    for fmt, raw in encodings.items():
        calib = ImuCalibration(R_WI=R_WI, R_SB=scene.R_SB, acc_bias=zero_bias, acc_format=fmt)
        outs.append(apply_calibration(R_IS, raw, calib)[1])
    for out in outs:
        torch.testing.assert_close(out, outs[0], atol=1e-4, rtol=0)
    torch.testing.assert_close(outs[0], scene.walk_acc[:120], atol=0.3, rtol=0)
    # A free-acceleration stream read as if it still held gravity is off by exactly g.
    wrong = ImuCalibration(
        R_WI=R_WI,
        R_SB=scene.R_SB,
        acc_bias=zero_bias,
        acc_format=AccelerationFormat(kind="specific_force", frame="inertial"),
    )
    gap = outs[0] - apply_calibration(R_IS, free_I, wrong)[1]
    torch.testing.assert_close(gap, G_UP.expand_as(gap), atol=1e-4, rtol=0)


def test_bias_from_still_pose_is_removed(scene: Scene) -> None:
    """A constant world-frame offset (e.g. a local g of 9.79 and a tilt leak) is learnt in T-pose."""
    gen = torch.Generator().manual_seed(5)
    offset = torch.randn(6, 3, generator=gen) * 0.2
    pose_f = (scene.tpose_ori @ scene.tpose_acc[..., None])[..., 0]
    pose_free = pose_f - G_UP @ scene.R_WI + offset @ scene.R_WI
    walk_f = (scene.walk_ori_clean @ scene.walk_acc_raw[..., None])[..., 0]
    walk_free = walk_f - G_UP @ scene.R_WI + offset @ scene.R_WI
    calib = sensor_to_bone_offsets(scene.tpose_ori, pose_free, scene.R_WI, heading=scene.heading)
    torch.testing.assert_close(calib.acc_bias, offset, atol=0.03, rtol=0)
    _, acc = apply_calibration(scene.walk_ori_clean, walk_free, calib)
    assert float((acc - scene.walk_acc).abs().mean()) < 0.06


def test_average_rotations_ignores_outliers_and_dropouts() -> None:
    gen = torch.Generator().manual_seed(2)
    truth = _random_rotations(gen, 1, 180.0)[0]
    R = truth @ _jitter(gen, 200)
    R[:20] = truth @ axis_rotation("X", torch.tensor(math.radians(40.0)))  # a 10 % fidget
    R[20:25] = math.nan
    assert float(_deg(average_rotations(R), truth)) < 0.3


def test_calibration_dict_round_trip(calib: ImuCalibration) -> None:
    back = ImuCalibration.from_dict(calib.to_dict())
    torch.testing.assert_close(back.R_SB, calib.R_SB)
    assert back.acc_format == calib.acc_format and back.R_CW is None


def _jump(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pelvis height (m) and vertical acceleration (m/s^2) of a counter-movement jump at t = 1 s."""
    dt = 1e-3
    grid = torch.arange(-3.0, 8.0, dt, dtype=torch.float64)
    s = grid - 1.0
    v0 = GRAVITY * 0.4 / 2  # 0.4 s of flight
    a = torch.zeros_like(grid)
    dip = (s >= 0) & (s < 0.25)
    a[dip] = -4.0 * torch.sin(2 * math.pi * s[dip] / 0.25)
    push = (s >= 0.25) & (s < 0.45)
    a[push] = v0 / 0.2
    a[(s >= 0.45) & (s < 0.85)] = -GRAVITY
    land = (s >= 0.85) & (s < 1.0)
    a[land] = v0 * math.pi / 0.3 * torch.sin(math.pi * (s[land] - 0.85) / 0.15)
    v = torch.cumsum(a, 0) * dt
    h = torch.cumsum(v, 0) * dt

    def at(x: torch.Tensor) -> torch.Tensor:
        i = ((t.double() - grid[0]) / dt).round().long().clamp(0, grid.numel() - 1)
        return x[i]

    return at(h).float(), at(a).float()


@pytest.mark.parametrize("offset", [0.137, -0.41])
def test_time_offset_from_jump(offset: float) -> None:
    gen = torch.Generator().manual_seed(4)
    fps_imu, fps_video = 60.0, 30.0
    _, acc = _jump(torch.arange(int(5 * fps_imu)) / fps_imu)
    acc = acc + 0.3 * torch.randn(acc.shape, generator=gen)
    h, _ = _jump(torch.arange(int(5 * fps_video)) / fps_video - offset)  # video frame j at t_imu
    pixels = 540.0 - 250.0 * h + 0.5 * torch.randn(h.shape, generator=gen)  # image y, down positive
    pixels[10:13] = math.nan
    est = time_offset_from_jump(acc, pixels, fps_imu, fps_video)
    assert abs(est - offset) < 0.5 / fps_video


# -- the same procedure from raw CSV files, through the command line --------------------------


def _write_csv(path, R_IS: torch.Tensor, acc: torch.Tensor, gen: torch.Generator, sensors=range(6),
               drop: tuple[int, int, int] | None = None) -> None:
    """Raw lines (x, y, z, w quaternion order), each sensor with its own small clock jitter."""
    from diffcap.intake.imu_csv import format_line

    q = matrix_to_quat(R_IS)  # w, x, y, z
    lines = ["timestamp_s,sensor,qx,qy,qz,qw,ax,ay,az  (header: skipped)", "# a comment"]
    for f in range(R_IS.shape[0]):
        for i in sensors:
            if drop is not None and i == drop[0] and drop[1] <= f < drop[2]:
                continue
            t = 100.0 + f / FPS + float(torch.rand((), generator=gen)) * 0.002
            w, x, y, z = q[f, i].tolist()
            lines.append(format_line(t, i, (x, y, z, w), acc[f, i].tolist()))
    path.write_text("\n".join(lines) + "\n")


def test_calibrate_and_import_raw_csv_through_the_cli(scene: Scene, tmp_path) -> None:
    from diffcap.cli import main
    from diffcap.data.recording import Recording

    gen = torch.Generator().manual_seed(11)
    held = scene.held_world[:, None].expand(-1, 6, 3, 3)
    _write_csv(tmp_path / "align.csv", held, torch.zeros(held.shape[0], 6, 3), gen, sensors=[2])
    _write_csv(tmp_path / "tpose.csv", scene.tpose_ori, scene.tpose_acc, gen)
    cam = scene.held_camera[:, None].expand(-1, 6, 3, 3)
    _write_csv(tmp_path / "cam.csv", cam, torch.zeros(cam.shape[0], 6, 3), gen, sensors=[2])
    _write_csv(tmp_path / "walk.csv", scene.walk_ori_clean, scene.walk_acc_raw, gen, drop=(3, 60, 90))
    calib_path = tmp_path / "calib.json"
    assert main(["calibrate", "--align", str(tmp_path / "align.csv"), "--pose", str(tmp_path / "tpose.csv"),
                 "--camera-align", str(tmp_path / "cam.csv"), "--acc-format", "accelerometer",
                 "--quat-order", "xyzw", "--heading", str(math.degrees(scene.heading)),
                 "--out", str(calib_path)]) == 0
    out = tmp_path / "walk.npz"
    assert main(["import-imu", "--raw", str(tmp_path / "walk.csv"), "--calibration", str(calib_path),
                 "--quat-order", "xyzw", "--out", str(out)]) == 0
    rec = Recording.load(out)
    n = min(rec.num_frames, scene.walk_bone.shape[0])
    ori = torch.from_numpy(rec.imu_ori[:n])
    valid = torch.from_numpy(rec.imu_valid[:n])
    # a missing frame next to a reading is filled by it (1.5 frames); beyond that the dropout shows
    assert not bool(valid[61:89, 3].any()) and bool(valid[90:, 3].all())
    err = _deg(torch.where(valid[..., None, None], ori, scene.walk_bone[:n]), scene.walk_bone[:n])
    assert float(err.max()) < 2.0  # noise-free take: what is left is the calibration error
    acc_err = (torch.from_numpy(rec.imu_acc[:n]) - scene.walk_acc[:n]).norm(dim=-1)[valid]
    assert float(acc_err.median()) < 0.5  # m/s^2
    from diffcap.intake.rig import load_calibration

    calib, _ = load_calibration(calib_path)
    assert float(_deg(calib.R_CW, scene.R_CW)) < 2.0


def test_raw_csv_errors_name_the_line_and_field(tmp_path) -> None:
    from diffcap.errors import InputError
    from diffcap.intake.imu_csv import read_imu_csv

    good = "0.0,pelvis,1,0,0,0,0,0,0"
    for bad, expect in [("0.0,7,1,0,0,0,0,0,0", "sensor"), ("0.0,0,1,0,0,0,0,0", "9 comma"),
                        ("0.0,0,2,0,0,0,0,0,0", "norm"), ("0.0,0,1,0,0,0,nan,0,0", "ax"),
                        ("x,0,1,0,0,0,0,0,0", "timestamp_s")]:
        p = tmp_path / "bad.csv"
        p.write_text(good + "\n" + bad + "\n")
        with pytest.raises(InputError, match=f"line 2.*{expect}"):
            read_imu_csv(p)


def test_calibrate_finds_the_clock_offset_from_a_jump_in_raw_files(scene: Scene, tmp_path) -> None:
    """IMU take from t = 100 s, a webcam video starting 1.3 s later at an uneven ~30 fps, its
    clock 0.137 s ahead: ``calibrate --jump`` recovers the offset within one video frame."""
    from diffcap.cli import main
    from diffcap.intake.detect import KeypointTrack
    from diffcap.intake.rig import load_calibration

    gen = torch.Generator().manual_seed(5)
    offset, n = 0.137, int(7 * FPS)
    held = scene.held_world[:, None].expand(-1, 6, 3, 3)
    _write_csv(tmp_path / "align.csv", held, torch.zeros(held.shape[0], 6, 3), gen, sensors=[2])
    _write_csv(tmp_path / "tpose.csv", scene.tpose_ori, scene.tpose_acc, gen)
    _, up = _jump(torch.arange(n) / FPS - 2.0)  # the jump 3 s into the IMU take
    free = torch.zeros(n, 6, 3)
    free[..., 1] = up[:, None]
    bone = axis_rotation("Y", torch.tensor(scene.heading)).expand(n, 6, 3, 3)
    ori, acc = _raw(scene.R_WI, scene.R_SB, bone, free, gen)
    _write_csv(tmp_path / "jump.csv", ori, acc, gen)  # stamped 100 + f / 60
    frames = int(4.5 * 30)
    t_video = 101.3 + torch.arange(frames) / 30.0 + (torch.rand(frames, generator=gen) - 0.5) * 0.01
    h, _ = _jump(t_video - offset - 100.0 - 2.0)  # what the camera sees at its own clock time
    kp = torch.zeros(frames, 33, 3)
    kp[..., 0], kp[..., 1], kp[..., 2] = 320.0, 200.0, 0.9
    kp[:, [23, 24], 1] = (540.0 - 250.0 * h)[:, None]
    KeypointTrack(kp2d=kp.numpy(), timestamps=t_video.double().numpy(), image_size=(640, 480),
                  K=np.eye(3, dtype=np.float32), fps=30.0).save(tmp_path / "jump_kp.npz")
    assert main(["calibrate", "--align", str(tmp_path / "align.csv"), "--pose", str(tmp_path / "tpose.csv"),
                 "--acc-format", "accelerometer", "--quat-order", "xyzw",
                 "--heading", str(math.degrees(scene.heading)), "--jump", str(tmp_path / "jump.csv"),
                 "--jump-keypoints", str(tmp_path / "jump_kp.npz"), "--out", str(tmp_path / "c.json")]) == 0
    calib, _ = load_calibration(tmp_path / "c.json")
    assert abs(calib.time_offset_s - offset) < 1 / 30
