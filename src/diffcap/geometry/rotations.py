"""Rotation conversions on batched torch tensors.

Conventions used everywhere in DiffCap:
- rotation matrices act on column vectors: ``v_parent = R @ v_child``;
- quaternions are **w, x, y, z** (scalar first); roma's x, y, z, w is converted at the boundary;
- 6D is the first two columns of the matrix (Zhou et al. 2019), flattened column-major:
  ``[r00, r10, r20, r01, r11, r21]``;
- Euler angles follow the BVH meaning: the channel order ``"ZXY"`` means ``R = Rz @ Rx @ Ry``
  (intrinsic rotations), angles in degrees unless said otherwise.
"""

from __future__ import annotations

import roma
import torch
from jaxtyping import Float
from torch import Tensor

__all__ = [
    "axis_angle_to_matrix",
    "axis_angle_to_matrix_direct",
    "axis_rotation",
    "matrix_to_axis_angle",
    "matrix_to_axis_angle_direct",
    "matrix_to_quat",
    "quat_to_matrix",
    "matrix_to_6d",
    "sixd_to_matrix",
    "euler_to_matrix",
    "quat_slerp",
    "matrix_slerp",
    "quat_lerp_sign_checked",
    "rotation_between",
    "geodesic_angle",
    "procrustes_align",
    "skew",
]


def axis_angle_to_matrix(aa: Float[Tensor, "*batch 3"]) -> Float[Tensor, "*batch 3 3"]:
    """Axis-angle (radians, axis times angle) to rotation matrix."""
    return roma.rotvec_to_rotmat(aa)


def matrix_to_axis_angle(R: Float[Tensor, "*batch 3 3"]) -> Float[Tensor, "*batch 3"]:
    """Rotation matrix to axis-angle (radians, angle in [0, pi])."""
    return roma.rotmat_to_rotvec(R)


def _vee_trace() -> Tensor:
    """(9, 4): ``R.flatten(-2) @ _vee_trace()`` = (R21 − R12, R02 − R20, R10 − R01, tr R), the skew
    part of ``R`` (``2 sin θ`` times the axis, for a rotation) and its trace (``1 + 2 cos θ``)
    as one product."""
    m = torch.zeros(3, 3, 4)
    for k, (i, j) in enumerate(((2, 1), (0, 2), (1, 0))):
        m[i, j, k], m[j, i, k], m[k, k, 3] = 1.0, -1.0, 1.0
    return m.view(9, 4)


def _quat_outer_to_matrix() -> Tensor:
    """(16, 9): the rotation matrix (flattened) of the unit quaternion (w, x, y, z) as a linear
    map of the outer product of ``(w, 2x, 2y, 2z)`` with itself (flattened)."""
    K = torch.zeros(4, 4, 3, 3)
    for r, signs in enumerate(((1, -1, -1), (-1, 1, -1), (-1, -1, 1))):  # w² + x² − y² − z² ...
        K[0, 0, r, r] = 1.0
        for i, sgn in enumerate(signs):
            K[i + 1, i + 1, r, r] = sgn / 4
    # 2 (xy ∓ wz), 2 (xz ± wy), 2 (yz ∓ wx): (row, column, the product's two components, the
    # one w multiplies, its sign)
    for r, c, i, j, k, sgn in ((0, 1, 1, 2, 3, -1), (1, 0, 1, 2, 3, 1), (0, 2, 1, 3, 2, 1),
                               (2, 0, 1, 3, 2, -1), (1, 2, 2, 3, 1, -1), (2, 1, 2, 3, 1, 1)):
        K[i, j, r, c] = 0.5
        K[0, k, r, c] = float(sgn)
    return K.view(16, 9)


def _direct_constants(dtype: torch.dtype) -> tuple[Tensor, ...]:
    """The constants of the direct conversions in ``dtype``, 0-dim ones too (a Python number in
    an operation costs a conversion each time): 1/2, 1/pi, 1, the quaternion map, vee/trace."""
    scalars = (torch.tensor(c, dtype=torch.float64).to(dtype) for c in (0.5, 1 / torch.pi, 1.0))
    return (*scalars, _quat_outer_to_matrix().to(dtype), _vee_trace().to(dtype))


_DIRECT = {dt: _direct_constants(dt) for dt in (torch.float32, torch.float64)}


def _direct(dtype: torch.dtype) -> tuple[Tensor, ...]:
    return _DIRECT[dtype] if dtype in _DIRECT else _direct_constants(dtype)


def axis_angle_to_matrix_direct(aa: Float[Tensor, "*batch 3"]) -> Float[Tensor, "*batch 3 3"]:
    """Axis-angle (radians, axis times angle) to rotation matrix in nine small operations (for
    tiny batches, where the per-operation overhead of :func:`axis_angle_to_matrix` dominates):
    the unit quaternion ``(cos(θ/2), sinc(θ/2) aa / 2)`` (``sinc(x) = sin x / x``: exact at
    θ = 0, free of cancellation at small angles), whose outer product maps linearly onto the
    matrix. The same rotation as :func:`axis_angle_to_matrix` to float rounding."""
    half, inv_pi, _, quat_outer, _ = _direct(aa.dtype)
    half_angle = torch.linalg.vector_norm(aa, dim=-1, keepdim=True) * half
    q = torch.cat([torch.cos(half_angle), aa * torch.sinc(half_angle * inv_pi)], -1)  # (w, 2x, 2y, 2z)
    outer = (q[..., :, None] * q[..., None, :]).view(*aa.shape[:-1], 16)
    return (outer @ quat_outer).view(*aa.shape[:-1], 3, 3)


def matrix_to_axis_angle_direct(R: Float[Tensor, "*batch 3 3"]) -> Float[Tensor, "*batch 3"]:
    """Rotation matrix to axis-angle (radians, angle in [0, pi]) directly from its trace and
    skew part, in about ten small operations (see :func:`axis_angle_to_matrix_direct`); the
    same as :func:`matrix_to_axis_angle` to float rounding (either sign at exactly 180 degrees).
    The angle is ``atan2(|v|, tr R − 1)`` with ``v = 2 sin θ · axis`` read from ``R − Rᵀ``
    (accurate at every angle). Up to 90 degrees the axis is ``v / |v|`` (``θ / |v|`` stays finite
    as θ -> 0). Beyond, where ``v`` vanishes towards 180 degrees, it is the largest column of the
    symmetric part ``R + Rᵀ − (tr R − 1) I = 2 (1 − cos θ) axis axisᵀ``, signed by ``v``: only
    computed when some input needs it (a data-dependent branch)."""
    _, _, one, _, vee_trace = _direct(R.dtype)
    vt = R.flatten(-2) @ vee_trace
    v = vt[..., :3]  # 2 sin θ · axis
    tr1 = vt[..., 3:] - one  # 2 cos θ
    s = torch.linalg.vector_norm(v, dim=-1, keepdim=True)  # 2 sin θ
    theta = torch.atan2(s, tr1)
    aa = v * (theta / s.clamp_min(1e-30))
    wide = tr1 < 0
    if not bool(wide.any()):
        return aa
    sym = R + R.transpose(-1, -2)
    sym.diagonal(dim1=-2, dim2=-1).sub_(tr1)
    k = sym.diagonal(dim1=-2, dim2=-1).argmax(-1, keepdim=True)
    col = sym.gather(-1, k[..., None].expand(*k.shape[:-1], 3, 1))[..., 0]  # 2 (1 − cos θ) a_k axis
    scale = torch.copysign(theta / torch.linalg.vector_norm(col, dim=-1, keepdim=True),
                           torch.linalg.vecdot(col, v)[..., None])
    return torch.where(wide, col * scale, aa)


def matrix_to_quat(R: Float[Tensor, "*batch 3 3"]) -> Float[Tensor, "*batch 4"]:
    """Rotation matrix to unit quaternion (w, x, y, z) with w >= 0."""
    q = roma.quat_xyzw_to_wxyz(roma.rotmat_to_unitquat(R))
    return torch.where(q[..., :1] < 0, -q, q)


def quat_to_matrix(q: Float[Tensor, "*batch 4"]) -> Float[Tensor, "*batch 3 3"]:
    """Quaternion (w, x, y, z), normalised first, to rotation matrix."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return roma.unitquat_to_rotmat(roma.quat_wxyz_to_xyzw(q))


def matrix_to_6d(R: Float[Tensor, "*batch 3 3"]) -> Float[Tensor, "*batch 6"]:
    """First two columns of ``R``, column-major: ``[R[:,0], R[:,1]]``."""
    return R[..., :, :2].transpose(-1, -2).reshape(*R.shape[:-2], 6)


def sixd_to_matrix(d6: Float[Tensor, "*batch 6"]) -> Float[Tensor, "*batch 3 3"]:
    """6D (two columns) back to a rotation by Gram-Schmidt; exact inverse of :func:`matrix_to_6d`."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def axis_rotation(axis: str, angle: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch 3 3"]:
    """Rotation by ``angle`` radians about the world axis ``\"X\"``, ``\"Y\"`` or ``\"Z\"``."""
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == "X":
        rows = [o, z, z, z, c, -s, z, s, c]
    elif axis == "Y":
        rows = [c, z, s, z, o, z, -s, z, c]
    elif axis == "Z":
        rows = [c, -s, z, s, c, z, z, z, o]
    else:
        raise ValueError(f"unknown rotation axis {axis!r}")
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


def euler_to_matrix(
    angles: Float[Tensor, "*batch 3"], order: str, degrees: bool = True
) -> Float[Tensor, "*batch 3 3"]:
    """BVH-style Euler angles to a matrix: ``order="ZXY"`` gives ``Rz(a0) @ Rx(a1) @ Ry(a2)``."""
    if len(order) != 3 or set(order) - set("XYZ"):
        raise ValueError(f"Euler order must be three of X, Y, Z, got {order!r}")
    if degrees:
        angles = torch.deg2rad(angles)
    R = axis_rotation(order[0], angles[..., 0])
    R = R @ axis_rotation(order[1], angles[..., 1])
    return R @ axis_rotation(order[2], angles[..., 2])


def quat_lerp_sign_checked(
    q0: Float[Tensor, "*batch 4"], q1: Float[Tensor, "*batch 4"], w: Float[Tensor, "*batch"]
) -> Float[Tensor, "*batch 4"]:
    """Normalised linear blend ``(1-w) q0 + w q1`` after flipping ``q1`` into ``q0``'s hemisphere."""
    q1 = torch.where((q0 * q1).sum(-1, keepdim=True) < 0, -q1, q1)
    q = (1 - w[..., None]) * q0 + w[..., None] * q1
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def quat_slerp(
    q0: Float[Tensor, "*batch 4"], q1: Float[Tensor, "*batch 4"], w: Float[Tensor, "*batch"]
) -> Float[Tensor, "*batch 4"]:
    """Spherical interpolation along the shortest arc, ``w`` in [0, 1] (w, x, y, z quaternions)."""
    q1 = torch.where((q0 * q1).sum(-1, keepdim=True) < 0, -q1, q1)
    dot = (q0 * q1).sum(-1).clamp(-1.0, 1.0)
    theta = torch.acos(dot)
    sin_t = torch.sin(theta)
    small = sin_t < 1e-6
    safe = torch.where(small, torch.ones_like(sin_t), sin_t)
    a = torch.where(small, 1 - w, torch.sin((1 - w) * theta) / safe)
    b = torch.where(small, w, torch.sin(w * theta) / safe)
    q = a[..., None] * q0 + b[..., None] * q1
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def matrix_slerp(
    R0: Float[Tensor, "*batch 3 3"], R1: Float[Tensor, "*batch 3 3"], w: Float[Tensor, "*batch"]
) -> Float[Tensor, "*batch 3 3"]:
    """Slerp between rotation matrices."""
    return quat_to_matrix(quat_slerp(matrix_to_quat(R0), matrix_to_quat(R1), w))


def rotation_between(
    a: Float[Tensor, "*batch 3"], b: Float[Tensor, "*batch 3"]
) -> Float[Tensor, "*batch 3 3"]:
    """Smallest rotation taking direction ``a`` onto direction ``b`` (both need not be unit)."""
    a = torch.nn.functional.normalize(a, dim=-1)
    b = torch.nn.functional.normalize(b, dim=-1)
    axis = torch.cross(a, b, dim=-1)
    sin = axis.norm(dim=-1, keepdim=True)
    cos = (a * b).sum(-1, keepdim=True)
    angle = torch.atan2(sin, cos)
    # Antiparallel: any axis orthogonal to a works; pick one robustly.
    helper = torch.where(
        a[..., :1].abs() < 0.9,
        torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype).expand_as(a),
        torch.tensor([0.0, 1.0, 0.0], dtype=a.dtype).expand_as(a),
    )
    ortho = torch.nn.functional.normalize(torch.cross(a, helper, dim=-1), dim=-1)
    unit = torch.where(sin > 1e-8, axis / sin.clamp_min(1e-12), ortho)
    return axis_angle_to_matrix(unit * angle)


def geodesic_angle(
    R0: Float[Tensor, "*batch 3 3"], R1: Float[Tensor, "*batch 3 3"]
) -> Float[Tensor, "*batch"]:
    """Angle in radians of ``R0^T R1``."""
    tr = (R0.transpose(-1, -2) @ R1).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.acos(((tr - 1) / 2).clamp(-1.0, 1.0))


def procrustes_align(
    pred: Float[Tensor, "*batch joints 3"], target: Float[Tensor, "*batch joints 3"]
) -> Float[Tensor, "*batch joints 3"]:
    """Similarity-align ``pred`` to ``target`` (rotation, translation, scale), as PA-MPJPE does."""
    R, t, s = roma.rigid_points_registration(pred, target, compute_scaling=True)
    return s[..., None, None] * (pred @ R.transpose(-1, -2)) + t[..., None, :]


def skew(v: Tensor) -> Tensor:
    """[v]x (..., 3, 3) of vectors v (..., 3): the cross-product matrix, ``[v]x w = v × w``."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack([torch.stack([z, -v[..., 2], v[..., 1]], -1),
                        torch.stack([v[..., 2], z, -v[..., 0]], -1),
                        torch.stack([-v[..., 1], v[..., 0], z], -1)], -2)  # fmt: skip
