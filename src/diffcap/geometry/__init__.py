"""Rotations (matrix, 6D, axis-angle, quaternion w-x-y-z, slerp) and Procrustes alignment."""

from diffcap.geometry.rotations import (
    axis_angle_to_matrix,
    axis_rotation,
    euler_to_matrix,
    geodesic_angle,
    matrix_slerp,
    matrix_to_6d,
    matrix_to_axis_angle,
    matrix_to_quat,
    procrustes_align,
    quat_lerp_sign_checked,
    quat_slerp,
    quat_to_matrix,
    rotation_between,
    sixd_to_matrix,
)

__all__ = [
    "axis_angle_to_matrix",
    "axis_rotation",
    "euler_to_matrix",
    "geodesic_angle",
    "matrix_slerp",
    "matrix_to_6d",
    "matrix_to_axis_angle",
    "matrix_to_quat",
    "procrustes_align",
    "quat_lerp_sign_checked",
    "quat_slerp",
    "quat_to_matrix",
    "rotation_between",
    "sixd_to_matrix",
]
