"""SE(3) helpers on 4x4 homogeneous arrays.

Notation: ``T_a_b`` maps points from frame b to frame a, ``p_a = T_a_b @ p_b``, so inner names
cancel: ``T_a_c = T_a_b @ T_b_c``. Every transform is a float64 array of shape (4, 4) (or a stack
(N, 4, 4) where stated); rotations are (3, 3); translations in metres. Quaternions carry their
component order in the function name (``xyzw`` or ``wxyz``). Rotation vectors are axis * angle in
radians.

Only numpy: scipy.spatial.transform would cost about 0.4 s of import (it pulls in scipy.sparse)
in every command that touches a pose, ``velvet markers`` included. The conversions below are the
textbook ones (Rodrigues; Shepperd's branch on the largest quaternion component, so that no branch
divides by a small number; the rotation vector from the quaternion with atan2, accurate at 0 and
at pi); tests check them against scipy.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "identity",
    "make_transform",
    "rotation_of",
    "translation_of",
    "compose",
    "invert",
    "transform_points",
    "rotate_vectors",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "matrix_to_quat_xyzw",
    "quat_xyzw_to_matrix",
    "from_rotvec",
    "to_rotvec",
    "from_quat_xyzw",
    "to_quat_xyzw",
    "from_quat_wxyz",
    "to_quat_wxyz",
    "interpolate",
    "is_transform",
    "rotation_angle",
    "rotation_distance",
    "translation_distance",
    "skew",
    "exp_se3",
    "log_se3",
    "look_at",
]


def identity() -> np.ndarray:
    """The (4, 4) identity transform."""
    return np.eye(4)


def make_transform(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """Build a (4, 4) transform from a (3, 3) rotation and a (3,) translation in metres."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def rotation_of(T: np.ndarray) -> np.ndarray:
    """The (…, 3, 3) rotation block of a (…, 4, 4) transform."""
    return np.asarray(T)[..., :3, :3]


def translation_of(T: np.ndarray) -> np.ndarray:
    """The (…, 3) translation of a (…, 4, 4) transform, in metres."""
    return np.asarray(T)[..., :3, 3]


def compose(*transforms: np.ndarray) -> np.ndarray:
    """Product of transforms left to right: ``compose(T_a_b, T_b_c) == T_a_c``."""
    if not transforms:
        return np.eye(4)
    out = np.asarray(transforms[0], dtype=np.float64)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def invert(T_a_b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack of them): returns ``T_b_a``.

    Uses the closed form R^T, -R^T t rather than a general matrix inverse, so the result is exactly
    rigid.
    """
    T = np.asarray(T_a_b, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b to frame a: returns (N, 3) ``points_a``."""
    T = np.asarray(T_a_b, dtype=np.float64)
    p = np.asarray(points_b)
    return p @ T[:3, :3].T + T[:3, 3]


def rotate_vectors(T_a_b: np.ndarray, vectors_b: np.ndarray) -> np.ndarray:
    """Rotate (N, 3) direction vectors (normals, axes) from frame b to frame a; no translation."""
    return np.asarray(vectors_b) @ np.asarray(T_a_b)[:3, :3].T


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(…, 3, 3) rotation matrices of (…, 3) rotation vectors (axis * angle, rad): Rodrigues."""
    w = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = skew(w)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    # Below 1e-6 rad the Taylor terms beyond these are under 1e-13: exact in float64.
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * W + b * (W @ W)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(…, 4) unit quaternions (x, y, z, w), w >= 0, of (…, 3, 3) rotation matrices.

    Shepperd's method: of the four candidate formulas, each element uses the one whose divisor
    (4 x the largest of |w|, |x|, |y|, |z|) is at least 1, so the result is accurate everywhere.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    # Candidate k: 4 q_k^2 = 1 + 2 R_kk - trace (k = x, y, z) and 4 w^2 = 1 + trace.
    squares = np.stack([1.0 + 2.0 * m00 - trace, 1.0 + 2.0 * m11 - trace, 1.0 + 2.0 * m22 - trace,
                        1.0 + trace], axis=-1)
    choice = np.argmax(squares, axis=-1)
    big = 0.5 * np.sqrt(np.maximum(np.take_along_axis(squares, choice[..., None], -1)[..., 0], 0.0))
    d = 0.25 / big
    # Off-diagonal sums and differences give the three other components for each choice.
    sx, sy, sz = R[..., 1, 0] + R[..., 0, 1], R[..., 2, 0] + R[..., 0, 2], R[..., 2, 1] + R[..., 1, 2]
    dx, dy, dz = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    candidates = np.stack([
        np.stack([big, sx * d, sy * d, dx * d], axis=-1),
        np.stack([sx * d, big, sz * d, dy * d], axis=-1),
        np.stack([sy * d, sz * d, big, dz * d], axis=-1),
        np.stack([dx * d, dy * d, dz * d, big], axis=-1),
    ], axis=-2)
    q = np.take_along_axis(candidates, choice[..., None, None], -2)[..., 0, :]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0.0, -q, q)


def quat_xyzw_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """(…, 3, 3) rotation matrices of (…, 4) quaternions (x, y, z, w), normalised here."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0.0) or not np.all(np.isfinite(norm)):
        raise ValueError("quat_xyzw: a quaternion must be finite and non-zero")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(…, 3) rotation vectors (angle in [0, pi]) of (…, 3, 3) rotation matrices."""
    q = matrix_to_quat_xyzw(R)
    v, w = q[..., :3], q[..., 3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-8
    # angle / sin(angle / 2) -> 2 + angle^2 / 12 as the angle -> 0 (and s ~ angle / 2).
    scale = np.where(small, 2.0 + angle**2 / 12.0, angle / np.where(small, 1.0, s))
    return v * scale[..., None]


def from_rotvec(rotvec: np.ndarray, translation: np.ndarray | None = None) -> np.ndarray:
    """Transform from a (3,) rotation vector (axis * angle, rad) and an optional translation (m)."""
    return make_transform(rotvec_to_matrix(np.asarray(rotvec, dtype=np.float64).reshape(3)), translation)


def to_rotvec(T: np.ndarray) -> np.ndarray:
    """(…, 3) rotation vector (axis * angle, rad, angle in [0, pi]) of a (…, 4, 4) transform's rotation."""
    return matrix_to_rotvec(rotation_of(T))


def from_quat_xyzw(quat_xyzw: np.ndarray, translation: np.ndarray | None = None) -> np.ndarray:
    """Transform from a unit quaternion in (x, y, z, w) order (normalised here) and a translation."""
    return make_transform(quat_xyzw_to_matrix(np.asarray(quat_xyzw, dtype=np.float64).reshape(4)), translation)


def to_quat_xyzw(T: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (x, y, z, w) of a transform's rotation, with w >= 0."""
    return matrix_to_quat_xyzw(rotation_of(T))


def from_quat_wxyz(quat_wxyz: np.ndarray, translation: np.ndarray | None = None) -> np.ndarray:
    """Transform from a unit quaternion in (w, x, y, z) order and a translation."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return from_quat_xyzw(np.roll(q, -1), translation)


def to_quat_wxyz(T: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) of a transform's rotation, with w >= 0."""
    return np.roll(to_quat_xyzw(T), 1)


def is_transform(T: np.ndarray, *, atol: float = 1e-6) -> bool:
    """True if T is a (4, 4) rigid transform: orthonormal rotation with det +1, last row (0,0,0,1)."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
        and np.allclose(T[3], [0, 0, 0, 1], atol=atol)
    )


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of a (3, 3) rotation matrix, numerically safe near 0 and pi."""
    return float(np.linalg.norm(matrix_to_rotvec(R)))


def rotation_distance(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle (rad) of the relative rotation between two transforms."""
    return rotation_angle(rotation_of(T_a).T @ rotation_of(T_b))


def translation_distance(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Euclidean distance (m) between the translations of two transforms."""
    return float(np.linalg.norm(translation_of(T_a) - translation_of(T_b)))


def interpolate(T_start: np.ndarray, T_end: np.ndarray, fraction: float | np.ndarray) -> np.ndarray:
    """Interpolate between two transforms: slerp on rotation, linear on translation.

    ``fraction`` 0 gives T_start, 1 gives T_end; an array of fractions gives a (K, 4, 4) stack.
    Fractions outside [0, 1] are clamped (no extrapolation, for rotation and translation alike).
    """
    f = np.asarray(fraction, dtype=np.float64)
    scalar = f.ndim == 0
    f = np.clip(np.atleast_1d(f), 0.0, 1.0)
    # Slerp as R_start Exp(f log(R_start^T R_end)): the shorter arc, as scipy's Slerp takes.
    R_start = rotation_of(T_start)
    relative = matrix_to_rotvec(R_start.T @ rotation_of(T_end))
    R = R_start @ rotvec_to_matrix(f[:, None] * relative)
    t = (1.0 - f)[:, None] * translation_of(T_start) + f[:, None] * translation_of(T_end)
    out = np.tile(np.eye(4), (len(f), 1, 1))
    out[:, :3, :3] = R
    out[:, :3, 3] = t
    return out[0] if scalar else out


def skew(v: np.ndarray) -> np.ndarray:
    """(…, 3, 3) cross-product matrices [v]x of (…, 3) vectors, so that skew(a) @ b == cross(a, b)."""
    v = np.asarray(v, dtype=np.float64)
    W = np.zeros(v.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2] = -v[..., 2], v[..., 1]
    W[..., 1, 0], W[..., 1, 2] = v[..., 2], -v[..., 0]
    W[..., 2, 0], W[..., 2, 1] = -v[..., 1], v[..., 0]
    return W


def exp_se3(twist: np.ndarray) -> np.ndarray:
    """Exponential map of a (6,) twist (omega_x, omega_y, omega_z, v_x, v_y, v_z) to a transform.

    Rotation first, as in the SDF tracker's Jacobian [-[x]x | I].
    """
    twist = np.asarray(twist, dtype=np.float64)
    omega, v = twist[:3], twist[3:]
    theta = np.linalg.norm(omega)
    W = skew(omega)
    if theta < 1e-10:
        R = np.eye(3) + W
        V = np.eye(3) + 0.5 * W
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta**2
        c = (theta - np.sin(theta)) / theta**3
        R = np.eye(3) + a * W + b * (W @ W)
        V = np.eye(3) + b * W + c * (W @ W)
    return make_transform(R, V @ v)


def log_se3(T: np.ndarray) -> np.ndarray:
    """Logarithm of a (…, 4, 4) transform as a (…, 6) twist (omega, v); inverse of :func:`exp_se3`."""
    omega = to_rotvec(T)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    W = skew(omega)
    small = theta < 1e-10
    safe = np.where(small, 1.0, theta)
    # (1 - (theta/2) cot(theta/2)) / theta^2 -> 1/12 as theta -> 0
    coef = np.where(small, 1.0 / 12.0, (1.0 - (safe / 2.0) / np.tan(safe / 2.0)) / safe**2)
    V_inv = np.eye(3) - 0.5 * W + coef * (W @ W)
    return np.concatenate([omega, np.einsum("...ij,...j->...i", V_inv, translation_of(T))], axis=-1)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0), *,
            roll_rad: float = 0.0) -> np.ndarray:
    """``T_world_camera`` of an OpenCV camera (z forward, y down) at ``eye`` looking at ``target``.

    ``up`` is the world direction that should appear up in the image; it must not be parallel to
    the viewing direction. ``roll_rad`` then rolls the camera about its optical axis.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    # Image right = forward x up (so that image down = y = forward x right points away from `up`).
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise ValueError("look_at: `up` is parallel to the viewing direction; pass another `up`")
    x /= n
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    if roll_rad:
        c, s = np.cos(roll_rad), np.sin(roll_rad)
        R = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_transform(R, eye)
