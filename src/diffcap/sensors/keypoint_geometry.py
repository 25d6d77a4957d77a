"""Keypoint geometry shared by the keypoint refinement and the root tracker: detections on the
camera's Z = 1 plane, the closed-form camera-frame root that best explains them, and a causal
per-landmark jitter estimate. Camera frame: OpenCV axes (x right, y down, z forward), metres.
"""

from __future__ import annotations

import torch
from torch import Tensor

from diffcap.sensors.normalize import bbox_scale


def keypoints_z1(kp2d_px, K_inv) -> Tensor:
    """Pixel detections (N, 33, 3) -> (x, y) on the camera's Z = 1 plane with confidence;
    ``K_inv`` the inverse of the intrinsics."""
    kp = torch.as_tensor(kp2d_px, dtype=torch.float64)
    Kinv = torch.as_tensor(K_inv, dtype=torch.float64)
    xy = kp[..., :2] @ Kinv[:2, :2].T + Kinv[:2, 2]
    ok = torch.isfinite(xy).all(-1) & torch.isfinite(kp[..., 2])
    conf = torch.where(ok, kp[..., 2], torch.zeros_like(kp[..., 2]))  # no position: not a detection
    return torch.cat([torch.nan_to_num(xy), conf[..., None]], -1).float()


def projection_rows(uv: Tensor) -> Tensor:
    """(..., P, 2, 3) d e / d P of the algebraic residual e = P_xy − uv P_z, per keypoint."""
    u, v = uv[..., 0], uv[..., 1]
    one, zero = torch.ones_like(u), torch.zeros_like(u)
    return torch.stack([torch.stack([one, zero, -u], -1), torch.stack([zero, one, -v], -1)], -2)


def root_normal_equations(X: Tensor, uv: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """The 3x3 normal equations ``M t = rhs`` (per frame) of the camera-frame root t minimising
    Σ w |(X + t)_xy − uv (X + t)_z|², for joints ``X`` (..., P, 3) relative to the root in camera
    axes (metres), keypoints ``uv`` (..., P, 2) on the Z = 1 plane, weights ``w`` (..., P).

    Written out: a point's rows are ``A = [[1, 0, -u], [0, 1, -v]]`` (:func:`projection_rows`)
    and its residual at t = 0 is ``A X``, so ``M = Σ w AᵀA`` has five distinct sums and
    ``rhs = -Σ w Aᵀ A X`` three (elementwise work: a stack of 2x3 products costs ten times more
    on a sequence's thousand frames)."""
    u, v = uv[..., 0], uv[..., 1]
    b0 = -(X[..., 0] - u * X[..., 2])  # (..., P): the residual's value at t = 0, negated
    b1 = -(X[..., 1] - v * X[..., 2])
    sw, swu, swv = w.sum(-1), (w * u).sum(-1), (w * v).sum(-1)
    swq = (w * (u * u + v * v)).sum(-1)
    zero = torch.zeros_like(sw)
    M = torch.stack([torch.stack([sw, zero, -swu], -1), torch.stack([zero, sw, -swv], -1),
                     torch.stack([-swu, -swv, swq], -1)], -2)
    wb0, wb1 = w * b0, w * b1
    rhs = torch.stack([wb0.sum(-1), wb1.sum(-1), -(u * wb0 + v * wb1).sum(-1)], -1)
    return M, rhs


def solve_root(X: Tensor, uv: Tensor, w: Tensor) -> Tensor:
    """Camera-frame root positions (N, 3), metres, of :func:`root_normal_equations` (slightly
    damped, so a frame without weight gives t = 0 instead of failing)."""
    M, rhs = root_normal_equations(X, uv, w)
    return torch.linalg.solve(M + 1e-6 * torch.eye(3, dtype=X.dtype), rhs)


def keypoint_jitter(kp: Tensor, min_conf: float, history: int, fill: float = 0.0) -> Tensor:
    """Per-frame, per-landmark noise (T, P) of keypoints ``kp`` (T, P, 3) on the Z = 1 plane with
    confidence, as a fraction of the body's image size (the frame's bbox of its confident
    points): ``median |second difference| / (1.177 √6)`` over the second differences ending in
    the last ``history`` frames (the Rayleigh median of i.i.d. 2D Gaussian noise), only from
    triples of confident detections; ``fill`` where there is none yet."""
    if history < 1:
        raise ValueError(f"history must be >= 1, got {history}")
    if kp.shape[0] == 0:
        return torch.zeros(kp.shape[:2])
    conf_ok = kp[..., 2] >= min_conf
    xy = kp[..., :2]
    scale = bbox_scale(xy, conf_ok, 1e-3)  # (T,)
    T = kp.shape[0]
    d = torch.full(kp.shape[:2], float("nan"))
    if T >= 3:
        # Differences first, then the frame's scale: dividing the positions by a per-frame
        # (noisy) scale would turn the scale's noise into position noise far from the axis.
        dd = (xy[2:] - 2 * xy[1:-1] + xy[:-2]).norm(dim=-1) / scale[2:, None]
        ok = conf_ok[2:] & conf_ok[1:-1] & conf_ok[:-2]
        d[2:] = torch.where(ok, dd, torch.full_like(dd, float("nan")))
    padded = torch.cat([torch.full((history - 1, d.shape[1]), float("nan")), d])
    win = padded.unfold(0, history, 1)  # (T, P, history): the diffs ending at t-history+1 .. t
    med = torch.nanmedian(win, dim=-1).values
    return torch.nan_to_num(med / (1.177 * 6**0.5), nan=fill)
