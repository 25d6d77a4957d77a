"""``MotionSequence``: one subject's motion on the SMPL-24 tree, the hub every reader feeds."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from diffcap.body.skeleton import Skeleton, forward_kinematics
from diffcap.geometry import matrix_to_quat, quat_slerp, quat_to_matrix
from diffcap.indices import FPS, MIRROR_JOINTS, NUM_JOINTS


@dataclass
class MotionSequence:
    """A motion in the world frame (Y up, metres, gravity -Y) on the SMPL-24 topology.

    ``local_rot[t, 0]`` is the pelvis orientation in the world; ``trans[t]`` the pelvis position
    in the world (metres). ``skeleton`` carries the subject's own bone offsets.
    """

    local_rot: Float[Tensor, "time joints 3 3"]
    trans: Float[Tensor, "time 3"]
    skeleton: Skeleton
    fps: float
    name: str = "motion"
    joint_valid: Bool[Tensor, " joints"] = field(
        default_factory=lambda: torch.ones(NUM_JOINTS, dtype=torch.bool)
    )
    #: SMPL shape coefficients when the source is an SMPL dataset (enables mesh sites).
    betas: Float[Tensor, " betas"] | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.local_rot.shape[0]
        if self.local_rot.shape != (n, NUM_JOINTS, 3, 3) or self.trans.shape != (n, 3):
            raise ValueError(
                f"{self.name}: local_rot {tuple(self.local_rot.shape)} / trans "
                f"{tuple(self.trans.shape)} do not match (N, 24, 3, 3) / (N, 3)"
            )

    def __len__(self) -> int:
        return self.local_rot.shape[0]

    def fk(self) -> tuple[Float[Tensor, "time joints 3 3"], Float[Tensor, "time joints 3"]]:
        """World global rotations and world joint positions (metres)."""
        return forward_kinematics(self.local_rot, self.skeleton.offsets, self.trans)

    def joints(self) -> Float[Tensor, "time joints 3"]:
        return self.fk()[1]

    def resample(self, fps: float = FPS) -> MotionSequence:
        """Resample in time: slerp for rotations, linear for translation."""
        if abs(fps - self.fps) < 1e-6:
            return self
        n = len(self)
        duration = (n - 1) / self.fps
        m = int(round(duration * fps)) + 1
        t = torch.arange(m, dtype=torch.float64) * (self.fps / fps)
        t = t.clamp(max=n - 1)
        i0 = t.floor().long().clamp(max=n - 1)
        i1 = (i0 + 1).clamp(max=n - 1)
        w = (t - i0).to(self.local_rot.dtype)
        q = matrix_to_quat(self.local_rot)
        wq = w[:, None].expand(m, NUM_JOINTS)
        rot = quat_to_matrix(quat_slerp(q[i0], q[i1], wq))
        trans = self.trans[i0] * (1 - w[:, None]) + self.trans[i1] * w[:, None]
        return replace(self, local_rot=rot, trans=trans, fps=fps)

    def mirrored(self) -> MotionSequence:
        """The mirror image across the body's sagittal plane: a new, physically valid motion.

        With ``M = diag(-1, 1, 1)`` (world and SMPL rest frames share their x axis, the subject's
        left) every joint takes its left/right counterpart's local rotation conjugated by ``M``
        (still a rotation), the translation and bone offsets flip x, and world joint positions
        become ``M p`` of the counterpart joint. The rest pose must be the SMPL frames' (every
        reader retargets to them). SMPL shape coefficients are not mirrored, so ``betas`` is
        dropped (the mirrored body is the skeleton's, not a mesh's).
        """
        if self.meta.get("real_imu") is not None:
            raise ValueError(f"{self.name}: a real IMU recording cannot be mirrored")
        perm = list(MIRROR_JOINTS)
        flip = torch.tensor([-1.0, 1.0, 1.0], dtype=self.local_rot.dtype)
        sign = flip[:, None] * flip[None, :]  # M R M flips the entries (0, 1), (0, 2), (1, 0), (2, 0)
        offsets = self.skeleton.offsets[perm] * flip.to(self.skeleton.offsets.dtype)
        return replace(self, local_rot=self.local_rot[:, perm] * sign,
                       trans=self.trans * flip.to(self.trans.dtype),
                       skeleton=replace(self.skeleton, offsets=offsets),
                       joint_valid=self.joint_valid[perm], betas=None,
                       name=f"{self.name}_mirror", meta={**self.meta, "mirrored": True})

    def reversed(self) -> MotionSequence:
        """The motion played backwards in time (walking forwards becomes walking backwards):
        frames in reverse order, the same body. Kinematically a motion; its virtual IMUs are the
        original's in reverse order (the free accelerations are a central second difference,
        :func:`diffcap.sensors.imu.finite_difference_acceleration`). A real IMU recording of
        the motion (``meta["real_imu"]``, TotalCapture's) is not carried over: nobody wore
        sensors through the reversed motion, so its IMUs are virtual."""
        meta = {k: v for k, v in self.meta.items() if k != "real_imu"}
        return replace(self, local_rot=self.local_rot.flip(0), trans=self.trans.flip(0),
                       name=f"{self.name}_reversed", meta={**meta, "reversed": True})

    def slice(self, start: int, stop: int) -> MotionSequence:
        return replace(self, local_rot=self.local_rot[start:stop], trans=self.trans[start:stop])
