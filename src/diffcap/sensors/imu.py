"""Virtual IMUs: bone orientations and free accelerations of six body-worn sensors, plus noise.

Order (the lab's, kept by every DiffCap checkpoint; :data:`~diffcap.indices.IMU_NAMES`): left
forearm, right forearm, left lower leg, right lower leg, head, pelvis. All outputs are in the
world frame (Y up, metres, gravity -Y). The orientation is the *bone* orientation of the
segment the sensor sits on (a calibrated IMU reports exactly that); the acceleration is the free
acceleration of the sensor *site* (gravity removed), so a sensor on a rotating segment sees the
site's tangential and centripetal terms, as a real one does.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from diffcap.body.skeleton import Skeleton
from diffcap.geometry import axis_angle_to_matrix, axis_rotation
from diffcap.indices import IMU_JOINTS, NUM_IMUS
from diffcap.sensors._body import body_scale, bone_points, offsets_from_pose

#: Standard gravity, m/s^2; used where an orientation error leaks gravity into free acceleration.
GRAVITY = 9.81


@dataclass(frozen=True)
class ImuSites:
    """Where each sensor sits: offsets (metres) in the frame of its bone, IMU order."""

    offsets: Float[Tensor, "imus 3"]

    @staticmethod
    def from_offsets(offsets: Float[Tensor, "joints 3"]) -> ImuSites:
        """Default sites for a subject with rest ``offsets`` (metres, parent frame, T-pose).

        Bone frames equal the world in the rest T-pose (+Y up, +Z forward, +X left), so the
        surface directions below hold for every subject. Forearm: 60 % of the way from elbow
        to wrist, on the back of the forearm (up in the palms-down T-pose). Lower leg: 45 % down
        the shin, on its front. Head: forehead. Pelvis: lower back (SMPL vertices 1961, 5424,
        1176, 4662, 411, 3021 lie at about these places).
        """
        s = body_scale(offsets)
        surface = torch.tensor(
            [
                [0.0, 0.03, 0.0], [0.0, 0.03, 0.0], [0.0, 0.0, 0.05], [0.0, 0.0, 0.05],
                [0.0, 0.15, 0.08], [0.0, 0.03, -0.10],
            ],
            dtype=offsets.dtype,
        )  # fmt: skip
        along = torch.zeros(NUM_IMUS, 3, dtype=offsets.dtype)
        along[0], along[1] = 0.6 * offsets[20], 0.6 * offsets[21]
        along[2], along[3] = 0.45 * offsets[7], 0.45 * offsets[8]
        return ImuSites(along + s * surface)

    @staticmethod
    def from_skeleton(skeleton: Skeleton) -> ImuSites:
        """Default sites for ``skeleton`` (see :meth:`from_offsets`)."""
        return ImuSites.from_offsets(skeleton.offsets)


def acceleration_step(fps: float) -> int:
    """Finite-difference half-width n in frames: 2 at 60 fps, scaled with fps, at least 1."""
    return max(1, round(2 * fps / 60))


def finite_difference_acceleration(
    positions: Float[Tensor, "time *points 3"], fps: float, n: int | None = None
) -> Float[Tensor, "time *points 3"]:
    """Acceleration (m/s^2, frame of ``positions``) by (p[t-n] + p[t+n] - 2 p[t]) fps^2 / n^2.

    The first and last n frames repeat the nearest computed value; n shrinks for clips too short
    for it, and a clip of fewer than 3 frames gets zeros.
    """
    n = acceleration_step(fps) if n is None else n
    frames = positions.shape[0]
    n = min(n, (frames - 1) // 2)
    if n < 1:
        return torch.zeros_like(positions)
    inner = (positions[: -2 * n] + positions[2 * n :] - 2 * positions[n:-n]) * (fps**2 / n**2)
    head = inner[:1].expand(n, *inner.shape[1:])
    tail = inner[-1:].expand(n, *inner.shape[1:])
    return torch.cat([head, inner, tail], dim=0)


def synthesize_imu(
    global_rot: Float[Tensor, "time joints 3 3"],
    joints: Float[Tensor, "time joints 3"],
    fps: float,
    sites: ImuSites | None = None,
    site_positions: Float[Tensor, "time imus 3"] | None = None,
) -> tuple[Float[Tensor, "time imus 3 3"], Float[Tensor, "time imus 3"]]:
    """World bone orientations and world free accelerations (m/s^2) of the six sensors.

    Sites are bone-fixed points (``sites``, default :meth:`ImuSites.from_offsets` of the
    skeleton read back from the pose) unless ``site_positions`` (world, metres, e.g. SMPL
    vertices [1961, 5424, 1176, 4662, 411, 3021]) are given.
    """
    imu_ori = global_rot[:, list(IMU_JOINTS)]
    if site_positions is None:
        if sites is None:
            sites = ImuSites.from_offsets(offsets_from_pose(global_rot, joints))
        site_positions = bone_points(global_rot, joints, IMU_JOINTS, sites.offsets)
    imu_acc = finite_difference_acceleration(site_positions, fps)
    return imu_ori, imu_acc


@dataclass(frozen=True)
class ImuNoiseModel:
    """Errors of real body-worn IMUs, applied to clean virtual ones (all draws seeded).

    Orientation errors are world-frame rotations D = yaw drift · constant misalignment · white
    jitter, applied to the orientation *and* to the free acceleration the way a sensor fusion
    filter does it: the reported free acceleration is D (a + g) - g, so a tilt error leaks
    gravity (1 degree of tilt gives about 0.17 m/s^2), while a pure yaw drift only rotates a.
    """

    acc_noise: float = 0.1
    """White noise on acceleration, std per axis, m/s^2."""
    ori_noise_deg: float = 0.5
    """White orientation jitter, std per axis of the rotation vector, degrees."""
    acc_bias: float = 0.05
    """Constant acceleration bias per sensor, std per axis, m/s^2."""
    ori_bias_deg: float = 1.0
    """Constant misalignment per sensor (calibration error), std per axis, degrees."""
    yaw_drift_deg_per_min: float = 2.0
    """Largest heading drift rate (magnetic disturbance); each sensor draws U(-max, max)."""
    dropout_per_s: float = 0.01
    """Probability per second per sensor that a dropout starts."""
    dropout_s: tuple[float, float] = (0.1, 1.0)
    """Range of dropout durations, seconds (uniform)."""

    @staticmethod
    def none() -> ImuNoiseModel:
        """A model that changes nothing (all errors zero)."""
        return ImuNoiseModel(
            acc_noise=0.0,
            ori_noise_deg=0.0,
            acc_bias=0.0,
            ori_bias_deg=0.0,
            yaw_drift_deg_per_min=0.0,
            dropout_per_s=0.0,
        )

    def apply(
        self,
        imu_ori: Float[Tensor, "time imus 3 3"],
        imu_acc: Float[Tensor, "time imus 3"],
        fps: float,
        generator: torch.Generator,
    ) -> tuple[Float[Tensor, "time imus 3 3"], Float[Tensor, "time imus 3"], Bool[Tensor, "time imus"]]:
        """Noisy world orientations, noisy world free accelerations (m/s^2), and validity.

        Dropped samples are NaN with ``valid`` False. Every random draw is made whatever the
        settings, so changing one error's size leaves the others' realisations unchanged.
        """
        frames, imus = imu_ori.shape[:2]
        dtype, device = imu_ori.dtype, imu_ori.device

        # Draws happen on the generator's device (CPU) so results do not depend on the data's.
        def randn(*shape: int) -> Tensor:
            return torch.randn(*shape, generator=generator, dtype=dtype).to(device)

        def rand(*shape: int) -> Tensor:
            return torch.rand(*shape, generator=generator, dtype=dtype).to(device)

        deg = torch.pi / 180
        bias_rot = axis_angle_to_matrix(randn(imus, 3) * (self.ori_bias_deg * deg))
        rate = (2 * rand(imus) - 1) * (self.yaw_drift_deg_per_min * deg / 60)  # rad/s
        seconds = torch.arange(frames, dtype=dtype, device=device) / fps
        drift = axis_rotation("Y", seconds[:, None] * rate[None, :])
        jitter = axis_angle_to_matrix(randn(frames, imus, 3) * (self.ori_noise_deg * deg))
        err = drift @ bias_rot[None] @ jitter

        g = torch.tensor([0.0, GRAVITY, 0.0], dtype=dtype, device=device)
        acc = (err @ (imu_acc + g)[..., None])[..., 0] - g
        acc = acc + randn(imus, 3)[None] * self.acc_bias + randn(frames, imus, 3) * self.acc_noise
        ori = err @ imu_ori

        valid = self._dropout_mask(frames, imus, fps, rand)
        ori = ori.masked_fill(~valid[..., None, None], float("nan"))
        acc = acc.masked_fill(~valid[..., None], float("nan"))
        return ori, acc, valid

    def _dropout_mask(self, frames: int, imus: int, fps: float, rand) -> Bool[Tensor, "time imus"]:
        """True where a sample arrives; dropouts start as a Bernoulli process per frame."""
        starts = rand(frames, imus) < self.dropout_per_s / fps
        lo, hi = self.dropout_s
        lengths = ((lo + (hi - lo) * rand(frames, imus)) * fps).round().long().clamp_min(1)
        valid = torch.ones(frames, imus, dtype=torch.bool, device=starts.device)
        for t, i in starts.nonzero().tolist():
            valid[t : t + int(lengths[t, i]), i] = False
        return valid
