"""Sliding windows with the paper's linear cross-fade (DiffCap, Pan, Yi et al., Sec. 3.3 "Inference").

One rule serves offline capture and the live stream, so that both give the same poses. Windows
of ``W`` frames end every ``S`` frames (``stride``). The first window emits its frames up to
``W - S`` directly and keeps its last ``S`` frames *pending*. Each later window blends the
pending frames with its own estimate of them, ``new * c + old * (1 - c)`` with ``c`` rising
linearly 1/S, 2/S, ..., 1 (the official weights), emits them, and keeps its own last ``S``
frames pending. At ``S = 30`` this is exactly the paper's offline scheme (every frame seen by
two windows, blended over the 30-frame overlap); at the live demo's ``S = 10`` only a window's
last 20 frames are used and the algorithmic latency is ``2 S - 1`` frames (19 frames, 0.32 s
at 60 fps, the paper's figure). A sequence whose length is not on the grid gets a last window
ending at its last frame, which blends the pending frames and emits the rest.

Positions blend linearly; rotations as sign-checked quaternion lerp (only the blended frames
pass through quaternions; the others leave as the window gave them).
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from diffcap.geometry import matrix_to_quat, quat_lerp_sign_checked, quat_to_matrix

#: Frames between windows offline (the paper's evaluation: every frame in two windows) and live
#: (the paper's demo: 0.32 s latency at 60 fps).
OFFLINE_STRIDE, LIVE_STRIDE = 30, 10


def check_stride(stride: int, window: int) -> int:
    """``stride`` if windows of ``window`` frames can slide by it (1 to half a window), else ValueError."""
    if not 1 <= stride <= window // 2:
        raise ValueError(f"stride must be in [1, {window // 2}] for a window of {window}, got {stride}")
    return stride


def latency_frames(stride: int, smooth: int = 0) -> int:
    """The most frames a streamed pose waits before it is emitted: ``2 * stride - 1``, plus the
    ``smooth`` frames the output smoothing waits for (:mod:`diffcap.inference.smoothing`)."""
    return 2 * stride - 1 + smooth


def window_ends(n: int, window: int = 60, stride: int = OFFLINE_STRIDE) -> list[int]:
    """Exclusive end frames of the windows over ``n`` frames (one end ``n`` when ``n <= window``)."""
    check_stride(stride, window)
    if n <= window:
        return [n]
    ends = list(range(window, n + 1, stride))
    if ends[-1] < n:
        ends.append(n)
    return ends


def blend_weights(overlap: int) -> torch.Tensor:
    """Weights of the NEW window over an overlap: 1/overlap, 2/overlap, ..., 1."""
    return torch.arange(1, overlap + 1, dtype=torch.float32) / overlap


class CrossFader:
    """Merges window outputs one at a time; returns each frame once, when it is final.

    ``push(values, end, last)``: ``values`` are the window's estimates of frames
    ``[end - len(values), end)``; ``last=True`` for the final window (emits everything left).
    Returns ``(first_frame, frames)``. With ``rotations=True`` values are (..., 3, 3) matrices.
    """

    def __init__(self, stride: int, rotations: bool = False, measure: bool = False):
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.stride = stride
        self.rotations = rotations
        self.pending: torch.Tensor | None = None
        self.pending_q: torch.Tensor | None = None
        """The pending frames as quaternions, where the window came with them."""
        self.pending_start = 0
        self.emitted = 0  # frames [0, emitted) are final
        if measure and rotations:
            raise ValueError("the windows' disagreement is measured on positions, not rotations")
        self.measure = measure
        self.disagreement_mm: torch.Tensor | None = None
        """With ``measure`` (positions (frames, J, 3) in metres), per frame of the last
        :meth:`push` (or :meth:`flush`) output: the mean distance (mm) between the two windows'
        estimates of a blended frame; NaN for a frame one window gave alone."""
        self.deferred: list[_Blend] | None = None
        """With a list here (offline :func:`cross_fade`), a rotation blend is not computed but
        recorded as (first frame, old quaternions, new quaternions, weights), its frames left
        as the old matrices: :func:`_finish_blends` does every blend of a sequence at once."""

    def _blend(self, old: torch.Tensor, new: torch.Tensor, old_q: torch.Tensor | None = None,
               new_q: torch.Tensor | None = None, first: int = 0) -> torch.Tensor:
        c = blend_weights(old.shape[0]).reshape(-1, *([1] * (old.dim() - 1)))
        if self.rotations:  # matrices in and out; quaternions only for the blend itself
            old_q = matrix_to_quat(old) if old_q is None else old_q
            new_q = matrix_to_quat(new) if new_q is None else new_q
            weights = c[..., 0, 0].expand(old.shape[:-2])
            if self.deferred is not None:
                self.deferred.append((first, old_q, new_q, weights))
                return old
            return quat_to_matrix(quat_lerp_sign_checked(old_q, new_q, weights))
        return new * c + old * (1 - c)

    def push(self, values: torch.Tensor, end: int, last: bool = False,
             quats: torch.Tensor | None = None) -> tuple[int, torch.Tensor]:
        """See the class. ``quats``: the window's rotations as quaternions (..., 4) when the
        caller has them already (offline capture converts all windows at once: the same
        numbers, without a conversion per blend)."""
        start = end - values.shape[0]
        if self.pending is not None and start > self.pending_start:
            raise ValueError(f"window [{start}, {end}) leaves a gap after pending frame {self.pending_start}")
        if self.pending is not None:  # frames before the pending ones are final already
            cut = self.pending_start - start
            values, start = values[cut:], self.pending_start
            quats = None if quats is None else quats[cut:]
        v = values
        out = []
        apart = []  # per emitted frame: the windows' disagreement (positions only)
        if self.pending is not None:
            p0, p1 = self.pending_start, self.pending_start + self.pending.shape[0]
            both = quats is not None and self.pending_q is not None
            new = v[p0 - start : p1 - start]
            if self.measure:
                apart.append(disagreement_mm(self.pending, new))
            out.append(self._blend(self.pending, new, self.pending_q if both else None,
                                   quats[p0 - start : p1 - start] if both else None, first=p0))
            done = p1
        else:
            done = start
        keep_from = end if last else max(done, end - self.stride)
        out.append(v[done - start : keep_from - start])
        if self.measure:
            apart.append(torch.full((keep_from - done,), float("nan")))
            self.disagreement_mm = torch.cat(apart)
        self.pending = None if last else v[keep_from - start :]
        self.pending_q = None if last or quats is None else quats[keep_from - start :]
        self.pending_start = keep_from
        first = self.emitted
        frames = torch.cat(out) if out else v[:0]
        self.emitted = keep_from
        return first, frames

    def flush(self) -> tuple[int, torch.Tensor]:
        """Emit the pending frames as they are (end of a stream)."""
        first = self.emitted
        if self.pending is None:
            empty = torch.empty(0)
            if self.measure:
                self.disagreement_mm = empty
            return first, empty
        frames = self.pending
        if self.measure:
            self.disagreement_mm = torch.full((frames.shape[0],), float("nan"))
        self.emitted += frames.shape[0]
        self.pending = self.pending_q = None
        return first, frames


def disagreement_mm(old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """Per frame, the mean distance (mm) between two estimates (frames, J, 3) of its J points
    (metres)."""
    return 1000.0 * (old.float() - new.float()).norm(dim=-1).mean(dim=-1)


def causal_median(values: np.ndarray, window: int, history: np.ndarray | None = None) -> np.ndarray:
    """Per value, the median of it and the ``window - 1`` values before it (``history`` the
    values before the first, oldest first), NaN ignored; NaN where all of them are NaN. The
    same numbers whether a sequence comes at once or in pieces with its history."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    x = np.asarray(values, dtype=np.float64)
    if len(x) == 0:
        return x.copy()
    past = np.asarray(history if history is not None else [], dtype=np.float64)
    past = past[len(past) - (window - 1):] if len(past) > window - 1 else past
    padded = np.concatenate([np.full(window - 1 - len(past), np.nan), past, x])
    rows = np.lib.stride_tricks.sliding_window_view(padded, window)
    out = np.empty(len(x))
    block = max(1, (1 << 20) // window)  # rows per pass: nanmedian copies its block (8 MB)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN window: NaN, as documented
        for i in range(0, len(x), block):
            out[i : i + block] = np.nanmedian(rows[i : i + block], axis=1)
    return out


def cross_fade(
    windows: torch.Tensor, ends: list[int], n: int, stride: int, rotations: bool = False
) -> torch.Tensor:
    """Merge per-window outputs (W, window, ...) ending at ``ends`` into (n, ...)."""
    return _merge(windows, ends, n, stride, rotations, measure=False)[0]


def cross_fade_measured(windows: torch.Tensor, ends: list[int], n: int, stride: int
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`cross_fade` of per-window positions (W, window, J, 3) metres, and in the same pass
    (n,) per frame how far apart (mm, mean over its points) the two windows that blend it put
    it (:attr:`CrossFader.disagreement_mm`; NaN where one window gave the frame alone)."""
    out, apart = _merge(windows, ends, n, stride, rotations=False, measure=True)
    assert apart is not None
    return out, apart


def _merge(windows: torch.Tensor, ends: list[int], n: int, stride: int, rotations: bool, measure: bool
           ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The cross-fade over a whole sequence, with the windows' disagreement when ``measure``."""
    fader = CrossFader(stride, rotations, measure=measure)
    quats = matrix_to_quat(windows) if rotations and len(ends) > 1 else None  # once, not per blend
    if quats is not None:
        fader.deferred = []  # and every blend at once, at the end
    parts, apart = [], []
    for k, e in enumerate(ends):
        w = windows[k]
        q = None if quats is None else quats[k]
        if e < w.shape[0]:  # a padded window over a short sequence
            w, q = w[:e], None if q is None else q[:e]
        parts.append(fader.push(w, e, last=k == len(ends) - 1, quats=q)[1])
        if measure:
            apart.append(fader.disagreement_mm)
    out = torch.cat(parts)
    if out.shape[0] != n:
        raise AssertionError(f"cross-fade produced {out.shape[0]} frames for {n}")
    if fader.deferred:
        _finish_blends(out, fader.deferred)
    return out, torch.cat(apart) if measure else None


_Blend = tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]
"""A deferred rotation blend: (first frame, old quaternions, new quaternions, weights)."""


def _finish_blends(out: torch.Tensor, jobs: list[_Blend]) -> None:
    """Write the deferred rotation blends (:attr:`CrossFader.deferred`) into ``out`` (frames,
    ..., 3, 3): one quaternion lerp and one conversion for all of them (the per-frame
    arithmetic of the blends done one by one)."""
    q = quat_lerp_sign_checked(torch.cat([j[1] for j in jobs]), torch.cat([j[2] for j in jobs]),
                               torch.cat([j[3] for j in jobs]))
    mats = quat_to_matrix(q)
    at = 0
    for first, old_q, _, _ in jobs:
        k = old_q.shape[0]
        out[first : first + k] = mats[at : at + k]
        at += k
