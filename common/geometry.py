"""Planar poses and transforms shared by the stages: (x, y, θ) arrays, batched over points."""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
G = TypeVar("G", bound=np.generic)


def wrap_angle(a: F64 | float) -> F64:
    """Wrap to [-π, π)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rot(theta: float) -> F64:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def compose(a: F64, b: F64) -> F64:
    """Pose a ⊕ b: b expressed in a's frame, returned in a's parent frame."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], float(wrap_angle(a[2] + b[2]))])


def inverse(a: F64) -> F64:
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], float(wrap_angle(-a[2]))])


def relative(a: F64, b: F64) -> F64:
    """Pose of b in a's frame: a⁻¹ ⊕ b."""
    return compose(inverse(a), b)


def column_pairs(a: NDArray[G], b: NDArray[G]) -> NDArray[G]:
    """The (n, 2) array of columns a and b (1-D, of length n each): what ``np.stack([a, b], axis=-1)`` gives,
    dtype included, filled in place (np.stack's Python steps are twice the work of these three calls)."""
    out = np.empty((a.shape[0], 2), dtype=np.result_type(a, b))
    out[:, 0] = a
    out[:, 1] = b
    return out


def row_norms(v: F64) -> F64:
    """‖v_i‖ of each row of v (n, 2): √(x² + y²), the value ``np.linalg.norm(v, axis=1)`` gives (the sum of two
    squares has one order), by columns: numpy reduces a last axis of two elements several times slower."""
    x, y = v[:, 0], v[:, 1]
    return np.sqrt(x * x + y * y)


def transform_points(pose: F64, pts: F64) -> F64:
    """Points (n, 2) given in the frame of ``pose`` into its parent frame."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    return pts @ rot(float(pose[2])).T + np.asarray(pose[:2], dtype=float)


def transform_vectors(pose: F64, vec: F64) -> F64:
    """Free vectors (velocities) (n, 2) rotated by the pose's heading."""
    return np.asarray(vec, dtype=float).reshape(-1, 2) @ rot(float(pose[2])).T


def pose_to_matrix(pose: F64) -> F64:
    """(x, y, θ) as a 4x4 homogeneous transform (z = 0, rotation about z): kiss-icp's pose form."""
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    m = np.eye(4)
    m[0, 0], m[0, 1], m[1, 0], m[1, 1] = c, -s, s, c
    m[0, 3], m[1, 3] = float(pose[0]), float(pose[1])
    return m


def matrix_to_pose(m: F64) -> F64:
    """The planar part (x, y, yaw) of a 4x4 transform."""
    return np.array([m[0, 3], m[1, 3], math.atan2(m[1, 0], m[0, 0])])


def beam_angles(n: int, angle_min: float, angle_increment: float) -> F64:
    return angle_min + angle_increment * np.arange(n, dtype=float)
