"""Rigid and 9-DoF pose geometry: quaternions, so(3), poses, symmetry rotations.

Conventions (see ARCHITECTURE.md and the benchmark rules):
- quaternions are ``[w, x, y, z]`` Hamilton, active rotation, float64;
- a pose maps CAD to scan coordinates, ``x_scan = t + R @ (s * x_cad)``,
  i.e. the matrix ``M = T(t) @ R(q) @ diag(s)``;
- symmetries are rotations about the CAD frame's +Y (up) axis.

All functions accept a single item or a batch with leading dimensions
(``(..., 4)`` quaternions, ``(..., 3, 3)`` rotations) unless stated otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SYM_NONE = "__SYM_NONE"
SYM_ROTATE_UP_2 = "__SYM_ROTATE_UP_2"
SYM_ROTATE_UP_4 = "__SYM_ROTATE_UP_4"
SYM_ROTATE_UP_INF = "__SYM_ROTATE_UP_INF"

# How many discrete rotations the benchmark tries for each tag: C-inf is
# approximated by 36 steps of 10 degrees, as the official script does.
SYMMETRY_ORDERS = {SYM_NONE: 1, SYM_ROTATE_UP_2: 2, SYM_ROTATE_UP_4: 4, SYM_ROTATE_UP_INF: 36}

_EPS = 1e-12


# --------------------------------------------------------------------------- quaternions
def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) with a non-negative w (the same rotation). Raises on zero norm."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < _EPS):
        raise ValueError("cannot normalise a zero quaternion")
    q = q / norm
    return np.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply b first, then a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle between two unit quaternions in degrees, ``2 acos |<a, b>|``.

    The absolute value makes q and -q the same rotation. The dot is clipped to 1,
    so inputs that are not unit length give the official script's 0 rather than NaN.
    """
    dot = np.abs(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of quaternion(s) (..., 4); q need not be unit."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (w >= 0) of rotation matrix(es) (..., 3, 3).

    Uses the eigenvector of the symmetric 4x4 matrix of Bar-Itzhack, which gives
    the nearest rotation's quaternion even when R is not exactly orthonormal
    (a pose read from a file with 6 decimals) and has no branch cut.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    K = np.stack([
        np.stack([m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
        np.stack([m21 - m12, m00 - m11 - m22, m01 + m10, m02 + m20], -1),
        np.stack([m02 - m20, m01 + m10, m11 - m00 - m22, m12 + m21], -1),
        np.stack([m10 - m01, m02 + m20, m12 + m21, m22 - m00 - m11], -1),
    ], axis=-2) / 3.0
    _, vectors = np.linalg.eigh(K)
    return quat_normalize(vectors[..., :, -1])


def axis_angle_to_quat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


# --------------------------------------------------------------------------- so(3)
def _skew(w: np.ndarray) -> np.ndarray:
    x, y, z = np.moveaxis(w, -1, 0)
    zero = np.zeros_like(x)
    return np.stack([
        np.stack([zero, -z, y], -1),
        np.stack([z, zero, -x], -1),
        np.stack([-y, x, zero], -1),
    ], axis=-2)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle in radians), Rodrigues' formula."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    # Taylor terms below 1e-8 avoid 0/0; they are exact to float64 there.
    a = np.where(small, 1.0 - theta ** 2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta ** 2 / 24.0, (1.0 - np.cos(safe)) / safe ** 2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) with angle in [0, pi] of rotation matrix(es) (..., 3, 3).

    Goes through the quaternion, which stays accurate near 0 and near pi where the
    trace-based formula loses precision.
    """
    q = matrix_to_quat(R)  # w >= 0, so the angle is in [0, pi]
    vec = q[..., 1:]
    sin_half = np.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, q[..., :1])
    scale = np.where(sin_half < 1e-12, 2.0, angle / np.where(sin_half < 1e-12, 1.0, sin_half))
    return vec * scale


# --------------------------------------------------------------------------- symmetry
def symmetry_order(sym: str) -> int:
    """Number of discrete rotations about +Y the benchmark tries for a symmetry tag."""
    try:
        return SYMMETRY_ORDERS[sym]
    except KeyError:
        raise ValueError(f"unknown symmetry tag {sym!r}; expected one of {sorted(SYMMETRY_ORDERS)}") from None


def symmetry_quats(sym: str) -> np.ndarray:
    """(m, 4) quaternions of the rotations about the CAD +Y axis by 2*pi*i/m, i = 0..m-1."""
    m = symmetry_order(sym)
    angles = 2.0 * np.pi * np.arange(m) / m
    return axis_angle_to_quat(np.broadcast_to([0.0, 1.0, 0.0], (m, 3)), angles)


def symmetry_matrices(sym: str) -> np.ndarray:
    """(m, 3, 3) rotation matrices matching :func:`symmetry_quats`."""
    return quat_to_matrix(symmetry_quats(sym))


# --------------------------------------------------------------------------- poses
@dataclass(frozen=True)
class Pose:
    """A 9-DoF pose ``x_out = t + R(q) @ (s * x_in)``; q is wxyz and unit length."""

    t: np.ndarray
    q: np.ndarray
    s: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.float64).reshape(3))
        object.__setattr__(self, "q", quat_normalize(np.asarray(self.q, dtype=np.float64).reshape(4)))
        object.__setattr__(self, "s", np.asarray(self.s, dtype=np.float64).reshape(3))

    @property
    def R(self) -> np.ndarray:
        return quat_to_matrix(self.q)

    def matrix(self) -> np.ndarray:
        return trs_to_matrix(self.t, self.q, self.s)

    @classmethod
    def from_matrix(cls, M: np.ndarray) -> "Pose":
        return cls(*matrix_to_trs(M))

    def apply(self, points: np.ndarray) -> np.ndarray:
        return transform_points(self.matrix(), points)

    def as_dict(self) -> dict:
        return {"translation": self.t.tolist(), "rotation": self.q.tolist(), "scale": self.s.tolist()}


def trs_to_matrix(t, q, s) -> np.ndarray:
    """4x4 float64 ``T(t) @ R(q) @ diag(s)``."""
    M = np.eye(4)
    M[:3, :3] = quat_to_matrix(q) * np.asarray(s, dtype=np.float64).reshape(1, 3)
    M[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return M


def matrix_to_trs(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, q, s) of a 4x4 matrix as the benchmark decomposes it.

    s = column norms of the 3x3 block, R = the block with its columns divided by
    them, t = last column. A reflection (negative determinant) has no such
    decomposition with positive scales and is rejected.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ValueError(f"expected a finite 4x4 matrix, got shape {M.shape}")
    A = M[:3, :3]
    s = np.linalg.norm(A, axis=0)
    if np.any(s < _EPS):
        raise ValueError("matrix has a zero scale")
    R = A / s
    if np.linalg.det(R) < 0:
        raise ValueError("matrix contains a reflection (negative determinant)")
    return M[:3, 3].copy(), matrix_to_quat(R), s


def transform_points(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 affine matrix to (N, 3) points."""
    M = np.asarray(M, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return points @ M[:3, :3].T + M[:3, 3]


def affine_inverse(M: np.ndarray) -> np.ndarray:
    """The inverse of a 4x4 affine matrix in closed form (the adjugate of its 3x3 part).

    Why not ``np.linalg.inv``: OpenBLAS hands even a 4x4 inverse to its threads, and on two
    busy cores (torch's OpenMP threads, other work) waking them took 1.5 ms a call against
    4 us with one thread (2026-12-17): most of the pruning stage's time."""
    M = np.asarray(M, dtype=np.float64)
    (a, b, c), (d, e, f), (g, h, i) = M[:3, :3].tolist()
    # The cofactors, transposed: rows are the cross products of the columns' pairs.
    rows = np.array([[e * i - f * h, c * h - b * i, b * f - c * e],
                     [f * g - d * i, a * i - c * g, c * d - a * f],
                     [d * h - e * g, b * g - a * h, a * e - b * d]])
    det = a * rows[0, 0] + b * rows[1, 0] + c * rows[2, 0]
    if not abs(det) > 1e-300:
        raise ValueError("the matrix is singular (a zero scale)")
    inverse = np.eye(4)
    inverse[:3, :3] = rows / det
    inverse[:3, 3] = -inverse[:3, :3] @ M[:3, 3]
    return inverse


def translation_matrix(t) -> np.ndarray:
    M = np.eye(4)
    M[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return M


# Blender and the scan are +Z up; glTF is +Y up. The glTF exporter maps a
# Blender point (x, y, z) to (x, z, -y).
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


def z_up_to_y_up(M: np.ndarray) -> np.ndarray:
    """A transform expressed in a +Z-up frame, re-expressed in glTF's +Y-up frame."""
    return Z_UP_TO_Y_UP @ np.asarray(M, dtype=np.float64) @ Z_UP_TO_Y_UP.T
