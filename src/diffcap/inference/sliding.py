"""Sliding windows with the paper's linear cross-fade (Sec. 3.3 and REFERENCE "Sliding window").

The first window emits its frames directly; each later window blends the frames it shares
with what is already emitted as ``new * c + old * (1 - c)``, ``c`` rising linearly over the
overlap (1/overlap ... 1, as the official code), and emits its remaining frames directly.
Positions blend linearly; rotations as sign-checked quaternion lerp.
"""

from __future__ import annotations

import torch

from diffcap.geometry import matrix_to_quat, quat_lerp_sign_checked, quat_to_matrix


def window_starts(n: int, window: int = 60, stride: int = 30) -> list[int]:
    """Start frames covering ``n`` frames; the last window ends at ``n`` (for ``n >= window``)."""
    if n <= window:
        return [0]
    starts = list(range(0, n - window + 1, stride))
    if starts[-1] + window < n:
        starts.append(n - window)
    return starts


def blend_weights(overlap: int) -> torch.Tensor:
    """Weights of the NEW window over an overlap: 1/overlap, 2/overlap, ..., 1."""
    return torch.arange(1, overlap + 1, dtype=torch.float32) / overlap


def cross_fade(windows: torch.Tensor, starts: list[int], n: int, rotations: bool = False) -> torch.Tensor:
    """Merge per-window outputs (W, window, ...) into (n, ...).

    With ``rotations=True`` the trailing dims must be (..., 3, 3) rotation matrices.
    """
    window = windows.shape[1]
    out = torch.empty((n, *windows.shape[2:]), dtype=windows.dtype)
    if rotations:
        windows = matrix_to_quat(windows)
        out = torch.empty((n, *windows.shape[2:]), dtype=windows.dtype)
    end = 0
    for k, s in enumerate(starts):
        w = windows[k, : min(window, n - s)]
        overlap = max(0, end - s)
        if overlap:
            c = blend_weights(overlap).reshape(-1, *([1] * (w.dim() - 1)))
            old, new = out[s:end], w[:overlap]
            if rotations:
                out[s:end] = quat_lerp_sign_checked(old, new, c.expand(new.shape[:-1] + (1,))[..., 0])
            else:
                out[s:end] = new * c + old * (1 - c)
        out[end : s + w.shape[0]] = w[overlap:]
        end = s + w.shape[0]
    return quat_to_matrix(out) if rotations else out
