"""Output smoothing: a short centred Gaussian over each joint's rotation, the same offline and
live.

Most of a capture's jitter is sampling noise: each window's DDIM draw gives every frame its own
small error, so the joints shake at the frame rate (measured on 15 youthful clips under the
detector's ``clean``: 4.2 km/s³ against the truth's 0.50). A Gaussian of sigma ``half / 2``
frames over ``half`` frames each side, on unit quaternions (each neighbour's sign aligned to the
centre frame's, the weighted mean renormalised), takes it to 0.52 km/s³ at ``half = 2`` and
lowers MPJPE by 0.4 mm (docs/refinement.md). Edges repeat the first / last frame.

Offline it runs over the whole sequence (:func:`smooth_rotations`); the stream
(:class:`StreamSmoother`) holds each pose back until ``half`` later poses are final, so it emits
exactly the offline result ``half`` frames later: a stream's latency grows by ``half`` frames.
Joint positions are rebuilt from the smoothed rotations (FK on the capture's bones, at its
root translation).
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.body.skeleton import forward_kinematics
from diffcap.geometry import matrix_to_quat, quat_to_matrix

#: Default half-width (frames): jitter near the truth's for 2 frames (33 ms) more latency.
SMOOTH_FRAMES = 2


def _weights(half: int) -> Tensor:
    k = torch.arange(-half, half + 1, dtype=torch.float32)
    w = torch.exp(-0.5 * (k / (half / 2.0)) ** 2)
    return w / w.sum()


def _smooth_padded(q: Float[Tensor, "frames 24 4"], half: int) -> Float[Tensor, "out 24 4"]:
    """Smoothed quaternions of frames ``half .. len(q) - half`` of already padded ``q``."""
    n = q.shape[0] - 2 * half
    win = torch.stack([q[k : k + n] for k in range(2 * half + 1)], 1)  # (out, taps, 24, 4)
    centre = win[:, half : half + 1]
    sign = torch.where((win * centre).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    mean = ((win * sign) * _weights(half)[None, :, None, None]).sum(1)
    return mean / mean.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def smooth_rotations(local_rot: Float[Tensor, "frames 24 3 3"], half: int = SMOOTH_FRAMES
                     ) -> Float[Tensor, "frames 24 3 3"]:
    """Each joint's local rotation (the root's: world) smoothed over ``half`` frames each side."""
    if half <= 0 or local_rot.shape[0] == 0:
        return local_rot
    q = matrix_to_quat(local_rot.float())
    q = torch.cat([q[:1].expand(half, -1, -1), q, q[-1:].expand(half, -1, -1)])
    return quat_to_matrix(_smooth_padded(q, half)).to(local_rot.dtype)


def rebuilt_joints(local_rot: Tensor, offsets: Tensor, trans: Tensor) -> Tensor:
    """World joints (N, 24, 3) metres of local rotations on ``offsets`` at pelvis ``trans``."""
    return forward_kinematics(local_rot, offsets)[1] + trans[:, None]


class StreamSmoother:
    """:func:`smooth_rotations` on a stream: push final poses (local rotations and whatever else
    rides along per frame), get back the smoothed ones ``half`` frames later; :meth:`flush` at the
    end of the stream emits the rest, the last frame repeated as offline."""

    def __init__(self, half: int = SMOOTH_FRAMES):
        self.half = half
        self.q = torch.zeros(0, 24, 4)  # quaternions of the context and the frames not yet emitted
        self.extra: list[Tensor] = []  # per-frame riders of the frames not yet emitted
        self.pending = 0  # frames received, not yet emitted
        self.started = False

    def push(self, local_rot: Tensor, *riders: Tensor) -> tuple[Tensor, ...] | None:
        """Add final frames; returns (smoothed local rotations, *riders) of the frames now
        emitted, or None."""
        if local_rot.shape[0] == 0:
            return None
        if self.half <= 0:
            return (local_rot, *riders)
        q = matrix_to_quat(local_rot.float())
        if not self.started:  # the first frame repeated before the stream, as offline
            q = torch.cat([q[:1].expand(self.half, -1, -1), q])
            self.started = True
        self.q = torch.cat([self.q, q])
        self.pending += local_rot.shape[0]
        self.extra = [torch.cat([a, b]) for a, b in zip(self.extra, riders, strict=True)] if self.extra \
            else list(riders)
        return self._emit(self.pending - self.half)

    def flush(self) -> tuple[Tensor, ...] | None:
        """Emit every frame still held back (the last one repeated after it), and end."""
        if self.half <= 0 or self.pending == 0:
            return None
        self.q = torch.cat([self.q, self.q[-1:].expand(self.half, -1, -1)])
        return self._emit(self.pending)

    def _emit(self, n: int) -> tuple[Tensor, ...] | None:
        if n <= 0:
            return None
        out = quat_to_matrix(_smooth_padded(self.q[: n + 2 * self.half], self.half))
        self.q = self.q[n:]
        self.pending -= n
        riders = [x[:n] for x in self.extra]
        self.extra = [x[n:] for x in self.extra]
        return (out, *riders)
