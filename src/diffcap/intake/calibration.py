"""Calibration of real IMUs and a camera to the project's world frame: heading, mounting, sync.

Frames (every rotation ``R_AB`` maps column vectors of frame B into frame A, ``v_A = R_AB v_B``):

- **W**, the project world: Y up, metres, gravity along -Y; the calibration pose faces +Z
  (SMPL T-pose, left = +X) when ``heading`` is 0.
- **I**, the IMU inertial frame ("IMU world"): the frame the sensors report their orientation
  in. Gravity-aligned, arbitrary heading, any axis convention (Z up is common). All six sensors
  must share it (one receiver / one fusion reference), as in the TransPose and RobustCap demos.
- **S_i**, sensor ``i``'s case frame; the raw stream reports ``R_IS_i(t)``.
- **B_i**, the frame of the bone the sensor is strapped to (SMPL joints 18, 19, 4, 5, 15, 0),
  equal to W in the rest T-pose facing +Z.
- **C**, the camera, OpenCV axes: x right, y down in the image, z forward.

The model: ``R_WB_i(t) = R_WI · R_IS_i(t) · R_SB_i`` with two constants found here: R_WI from a
few seconds with one sensor held with its axes along W's, and R_SB_i from a still calibration
pose (T-pose by default). The camera rotation R_CW comes from a sensor held along the camera's
axes; the video/IMU clock offset from a jump seen by both.

Accelerometer sign convention: a sensor measures specific force ``f = a - g_vec`` with
``g_vec = (0, -9.81, 0)`` in W, so at rest it reads +9.81 *up*. Free acceleration in W is
therefore ``a_W = R_WS f_S - g_up`` with ``g_up = (0, +9.81, 0)``. Devices that deliver free
acceleration already skip that step; Noitom's is in g with the opposite sign (multiply by -9.81).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.body.skeleton import local_to_global
from diffcap.geometry import axis_rotation, geodesic_angle, quat_to_matrix
from diffcap.indices import IMU_JOINTS, JOINT_INDEX, NUM_IMUS, NUM_JOINTS
from diffcap.sensors._signals import smooth_in_time
from diffcap.sensors.imu import GRAVITY

__all__ = [
    "AccelerationFormat",
    "ImuCalibration",
    "a_pose_bone_rotations",
    "apply_calibration",
    "average_rotations",
    "free_acceleration_world",
    "imu_to_camera_rotation",
    "imu_world_to_body_world",
    "pose_bone_rotations",
    "sensor_to_bone_offsets",
    "time_offset_from_jump",
]


@dataclass(frozen=True)
class AccelerationFormat:
    """What a device's acceleration stream means; :func:`free_acceleration_world` undoes it."""

    unit: Literal["m/s^2", "g"] = "m/s^2"
    """Unit of the numbers; ``"g"`` is multiplied by 9.81."""
    kind: Literal["free", "specific_force"] = "free"
    """``"free"``: gravity already removed (zero at rest). ``"specific_force"``: a raw
    accelerometer, reading +9.81 m/s^2 up at rest; gravity is removed after rotation into W."""
    frame: Literal["inertial", "sensor"] = "inertial"
    """Frame of the vectors: the IMU inertial frame I (typical for free acceleration) or the
    sensor case frame S (typical for raw accelerometers)."""
    sign: float = 1.0
    """Multiplier applied first; -1 for devices reporting the negated vector (Noitom)."""

    @staticmethod
    def noitom() -> AccelerationFormat:
        """Noitom Perception Neuron: free acceleration in g, negated, inertial frame."""
        return AccelerationFormat(unit="g", kind="free", frame="inertial", sign=-1.0)

    @staticmethod
    def accelerometer(unit: Literal["m/s^2", "g"] = "m/s^2") -> AccelerationFormat:
        """A plain accelerometer: specific force in the sensor frame."""
        return AccelerationFormat(unit=unit, kind="specific_force", frame="sensor")

    def scale(self) -> float:
        """Factor from the device's numbers to m/s^2 in the device's direction convention."""
        return self.sign * (GRAVITY if self.unit == "g" else 1.0)


@dataclass(frozen=True, eq=False)
class ImuCalibration:
    """Everything needed to turn raw IMU streams into calibrated world bone data (IMU order)."""

    R_WI: Float[Tensor, "3 3"]
    """IMU inertial frame -> world."""
    R_SB: Float[Tensor, "imus 3 3"]
    """Bone frame -> sensor frame, per sensor (the mounting offset)."""
    acc_bias: Float[Tensor, "imus 3"]
    """Free acceleration (world, m/s^2) left over in the still calibration pose; subtracted."""
    acc_format: AccelerationFormat = field(default_factory=AccelerationFormat)
    """How the raw acceleration stream is to be read."""
    R_CW: Float[Tensor, "3 3"] | None = None
    """World -> camera (OpenCV axes), when a camera was calibrated."""
    time_offset_s: float | None = None
    """Video clock minus IMU clock for one event, seconds (``t_video = t_imu + offset``)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready plain lists."""
        return {
            "R_WI": self.R_WI.tolist(),
            "R_SB": self.R_SB.tolist(),
            "acc_bias": self.acc_bias.tolist(),
            "acc_format": vars(self.acc_format).copy(),
            "R_CW": None if self.R_CW is None else self.R_CW.tolist(),
            "time_offset_s": self.time_offset_s,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ImuCalibration:
        """Inverse of :meth:`to_dict`."""
        return ImuCalibration(
            R_WI=torch.tensor(d["R_WI"]),
            R_SB=torch.tensor(d["R_SB"]),
            acc_bias=torch.tensor(d["acc_bias"]),
            acc_format=AccelerationFormat(**d["acc_format"]),
            R_CW=None if d.get("R_CW") is None else torch.tensor(d["R_CW"]),
            time_offset_s=d.get("time_offset_s"),
        )


def _as_matrix(ori: Tensor) -> Tensor:
    """Rotation matrices from matrices (..., 3, 3) or w, x, y, z quaternions (..., 4)."""
    ori = torch.as_tensor(ori)
    return quat_to_matrix(ori) if ori.shape[-1] == 4 else ori


def _project_to_rotation(M: Float[Tensor, "*batch 3 3"]) -> Float[Tensor, "*batch 3 3"]:
    """Closest rotation in Frobenius norm (SVD, determinant forced to +1)."""
    U, _, Vh = torch.linalg.svd(M)
    d = torch.linalg.det(U @ Vh)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    return U @ D @ Vh


def average_rotations(
    R: Float[Tensor, "time *batch 3 3"], outlier_factor: float = 3.0, floor_deg: float = 1.0
) -> Float[Tensor, "*batch 3 3"]:
    """Robust chordal L2 mean over the first axis; non-finite samples (dropouts) are skipped.

    The mean matrix is projected onto SO(3); samples further than ``outlier_factor`` times the
    median distance (at least ``floor_deg``) from it are then dropped and the mean recomputed
    once, so that a moment of fidgeting in a held stretch does not pull the estimate.
    """
    R = _as_matrix(R).to(torch.float64)
    ok = torch.isfinite(R).flatten(-2).all(-1)
    if not bool(ok.any(0).all()):
        raise ValueError("a stream has no valid orientation sample to average")
    R0 = torch.where(ok[..., None, None], R, torch.zeros_like(R))

    def mean(weight: Tensor) -> Tensor:
        w = weight.to(R0.dtype)[..., None, None]
        return _project_to_rotation((w * R0).sum(0) / w.sum(0).clamp_min(1e-12))

    first = mean(ok)
    dist = geodesic_angle(first.expand_as(R0), torch.where(ok[..., None, None], R0, first))
    med = dist.masked_fill(~ok, math.nan).nanmedian(0).values
    limit = torch.clamp(outlier_factor * med, min=math.radians(floor_deg))
    return mean(ok & (dist <= limit)).to(torch.float32)


def imu_world_to_body_world(
    held_ori: Float[Tensor, "time 3 3"], sensor_in_world: Float[Tensor, "3 3"] | None = None
) -> Float[Tensor, "3 3"]:
    """R_WI (IMU inertial frame -> world) from a stretch with one sensor held along W's axes.

    ``held_ori`` is that sensor's raw R_IS (matrices, or w, x, y, z quaternions (time, 4)).
    ``sensor_in_world`` is the held sensor's orientation R_WS in W (default identity: sensor x
    to the subject's left, y up, z forward). Then ``R_WI = R_WS · mean(R_IS)^T``.
    """
    R_WS = torch.eye(3) if sensor_in_world is None else sensor_in_world.float()
    return R_WS @ average_rotations(held_ori).T


def imu_to_camera_rotation(
    held_ori: Float[Tensor, "time 3 3"],
    R_WI: Float[Tensor, "3 3"],
    sensor_in_camera: Float[Tensor, "3 3"] | None = None,
) -> Float[Tensor, "3 3"]:
    """R_CW (world -> camera, OpenCV axes) from a stretch with one sensor held along the camera's.

    ``held_ori`` is the sensor's raw R_IS; ``sensor_in_camera`` is its orientation R_CS in the
    camera frame while held (default identity: sensor x right, y down, z along the view).
    Then ``R_CW = R_CS · (R_WI · mean(R_IS))^T``.
    """
    R_CS = torch.eye(3) if sensor_in_camera is None else sensor_in_camera.float()
    return R_CS @ (R_WI.float() @ average_rotations(held_ori)).T


def pose_bone_rotations(local_rot: Float[Tensor, "joints 3 3"]) -> Float[Tensor, "imus 3 3"]:
    """Global rotations of the six sensor bones for SMPL-24 ``local_rot`` (root taken as is)."""
    return local_to_global(local_rot)[list(IMU_JOINTS)]


def a_pose_bone_rotations(arm_down_deg: float = 70.0) -> Float[Tensor, "imus 3 3"]:
    """Sensor-bone rotations of an A-pose facing +Z: T-pose with both arms lowered at the shoulder."""
    local = torch.eye(3).repeat(NUM_JOINTS, 1, 1)
    a = torch.tensor(math.radians(arm_down_deg))
    local[JOINT_INDEX["left_shoulder"]] = axis_rotation("Z", -a)  # left arm (+X) tips down
    local[JOINT_INDEX["right_shoulder"]] = axis_rotation("Z", a)
    return pose_bone_rotations(local)


def free_acceleration_world(
    raw_acc: Float[Tensor, "time imus 3"],
    R_IS: Float[Tensor, "time imus 3 3"],
    R_WI: Float[Tensor, "3 3"],
    fmt: AccelerationFormat,
) -> Float[Tensor, "time imus 3"]:
    """Free acceleration (world, m/s^2) from a raw stream in format ``fmt``, before bias removal."""
    a = raw_acc.float() * fmt.scale()
    if fmt.frame == "sensor":
        a = (R_IS.float() @ a[..., None])[..., 0]
    a = a @ R_WI.float().T
    if fmt.kind == "specific_force":
        a = a - torch.tensor([0.0, GRAVITY, 0.0], dtype=a.dtype)
    return a


def sensor_to_bone_offsets(
    pose_ori: Float[Tensor, "time imus 3 3"],
    pose_acc: Float[Tensor, "time imus 3"],
    R_WI: Float[Tensor, "3 3"],
    acc_format: AccelerationFormat | None = None,
    expected_bone_rot: Float[Tensor, "imus 3 3"] | None = None,
    heading: float = 0.0,
) -> ImuCalibration:
    """Mounting offsets R_SB and acceleration biases from ~2-3 s of a still calibration pose.

    ``pose_ori`` is the raw R_IS of the six sensors (matrices or w, x, y, z quaternions),
    ``pose_acc`` their raw acceleration in ``acc_format``. ``expected_bone_rot`` are the
    sensor bones' global rotations in the pose for a body facing +Z (default T-pose: identity;
    see :func:`a_pose_bone_rotations`); ``heading`` (radians about world +Y, 0 = facing +Z) turns
    them to the direction the subject actually faces. With R_WB the expected bone rotation,
    ``R_SB = (R_WI · mean(R_IS))^T · R_WB``; the bias is the mean world free acceleration.
    """
    acc_format = acc_format or AccelerationFormat()
    R_IS = _as_matrix(pose_ori).float()
    if R_IS.shape[1] != NUM_IMUS:
        raise ValueError(f"expected {NUM_IMUS} sensors, got {R_IS.shape[1]}")
    expected = torch.eye(3).expand(NUM_IMUS, 3, 3) if expected_bone_rot is None else expected_bone_rot
    R_WB = axis_rotation("Y", torch.tensor(float(heading))) @ expected.float()
    R_WS = R_WI.float() @ average_rotations(R_IS)
    R_SB = R_WS.transpose(-1, -2) @ R_WB
    free = free_acceleration_world(pose_acc, R_IS, R_WI, acc_format)
    bias = free.nanmean(0)
    return ImuCalibration(R_WI=R_WI.float(), R_SB=R_SB, acc_bias=bias, acc_format=acc_format)


def apply_calibration(
    raw_ori: Float[Tensor, "time imus 3 3"], raw_acc: Float[Tensor, "time imus 3"], calib: ImuCalibration
) -> tuple[Float[Tensor, "time imus 3 3"], Float[Tensor, "time imus 3"]]:
    """World bone orientations ``R_WI R_IS R_SB`` and world free accelerations (m/s^2, bias removed).

    ``raw_ori`` may be matrices or w, x, y, z quaternions (time, imus, 4). NaN samples stay NaN.
    The outputs are what :func:`diffcap.sensors.synthesize_imu` produces for virtual sensors.
    """
    R_IS = _as_matrix(raw_ori).float()
    bone = calib.R_WI @ R_IS @ calib.R_SB
    acc = free_acceleration_world(raw_acc, R_IS, calib.R_WI, calib.acc_format) - calib.acc_bias
    return bone, acc


def _interp(t_new: Tensor, t: Tensor, x: Tensor) -> Tensor:
    """Linear interpolation of samples ``x`` at times ``t`` (sorted), held constant outside."""
    i = torch.searchsorted(t, t_new).clamp(1, t.numel() - 1)
    t0, t1 = t[i - 1], t[i]
    w = ((t_new - t0) / (t1 - t0)).clamp(0.0, 1.0)
    return x[i - 1] + w * (x[i] - x[i - 1])


def _fill_gaps(x: Tensor) -> Tensor:
    """Non-finite samples replaced by linear interpolation between their finite neighbours."""
    ok = torch.isfinite(x)
    if bool(ok.all()):
        return x
    if int(ok.sum()) < 2:
        raise ValueError("signal has fewer than two finite samples")
    idx = torch.arange(x.numel(), dtype=x.dtype)
    return _interp(idx, idx[ok], x[ok])


def time_offset_from_jump(
    imu_acc_vertical: Float[Tensor, " time"],
    kp_vertical_pixels: Float[Tensor, " frames"],
    fps_imu: float,
    fps_video: float,
    smooth_s: float | None = None,
    max_offset_s: float | None = None,
) -> float:
    """Clock offset (seconds) with ``t_video = t_imu + offset``, from a jump seen by both sensors.

    ``imu_acc_vertical``: the pelvis sensor's world vertical acceleration (up positive; free or
    with gravity, any constant is removed), sample ``i`` at ``t_imu = i / fps_imu``.
    ``kp_vertical_pixels``: the hip keypoint's image y (pixels, down positive; NaN where
    missed), frame ``j`` at ``t_video = j / fps_video``. The keypoint's second derivative is
    ``-(f / depth)`` times the vertical acceleration, so its negation is correlated with the IMU
    signal. The IMU signal first gets the same low-pass as the keypoints: a Gaussian of
    ``smooth_s`` seconds (default one video frame) and the triangle of width one video frame that
    a second difference at video rate amounts to. The lag maximising the cross-correlation on a
    grid at twice the faster rate, refined by a parabola through the peak, is returned; a
    clear take-off and landing make the peak unique. ``max_offset_s`` bounds the search.
    """
    dt_video = 1.0 / fps_video
    sigma_s = dt_video if smooth_s is None else smooth_s
    y = _fill_gaps(torch.as_tensor(kp_vertical_pixels, dtype=torch.float64).flatten())
    y = smooth_in_time(y, sigma_s * fps_video)
    ydd = torch.zeros_like(y)
    ydd[1:-1] = (y[2:] - 2 * y[1:-1] + y[:-2]) * fps_video**2
    ydd[0], ydd[-1] = ydd[1], ydd[-2]
    video = -ydd

    a = _fill_gaps(torch.as_tensor(imu_acc_vertical, dtype=torch.float64).flatten())
    a = smooth_in_time(a, sigma_s * fps_imu)
    half = dt_video * fps_imu  # triangle half-width in IMU samples
    k = torch.arange(-math.ceil(half), math.ceil(half) + 1, dtype=torch.float64)
    tri = (1 - k.abs() / half).clamp_min(0)
    tri = tri / tri.sum()
    pad = tri.numel() // 2
    a = torch.nn.functional.conv1d(
        torch.nn.functional.pad(a.view(1, 1, -1), (pad, pad), mode="replicate"), tri.view(1, 1, -1)
    ).flatten()

    dt = 1.0 / (2 * max(fps_imu, fps_video))

    def on_grid(x: Tensor, fps: float) -> Tensor:
        t = torch.arange(x.numel(), dtype=torch.float64) / fps
        g = _interp(torch.arange(0.0, float(t[-1]) + 1e-9, dt, dtype=torch.float64), t, x)
        g = g - g.median()
        return g / g.std().clamp_min(1e-12)

    xg, vg = on_grid(a, fps_imu), on_grid(video, fps_video)
    n = xg.numel()
    # corr[j] = sum_m xg[m] * vg[m + j - n]: lag (j - n) * dt from the IMU clock to the video's.
    padded = torch.nn.functional.pad(vg.view(1, 1, -1), (n, n))
    corr = torch.nn.functional.conv1d(padded, xg.view(1, 1, -1)).flatten()
    lags = (torch.arange(corr.numel(), dtype=torch.float64) - n) * dt
    if max_offset_s is not None:
        corr = torch.where(lags.abs() <= max_offset_s, corr, torch.full_like(corr, -math.inf))
    j = int(corr.argmax())
    shift = 0.0
    if 0 < j < corr.numel() - 1 and bool(torch.isfinite(corr[j - 1 : j + 2]).all()):
        c0, c1, c2 = (float(c) for c in corr[j - 1 : j + 2])
        denom = c0 - 2 * c1 + c2
        shift = 0.5 * (c0 - c2) / denom if denom < 0 else 0.0
    return float(lags[j]) + shift * dt
