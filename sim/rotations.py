"""Rotation helpers (numpy, vectorised over leading axes). Quaternions are (w, x, y, z).

Pure functions; the one place quaternion/matrix/6-D/Euler conversions live.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.empty(np.broadcast_shapes(u.shape, v.shape))
    out[..., 0] = u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1]
    out[..., 1] = u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2]
    out[..., 2] = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    return out


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def quat_rotate_inv(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return quat_rotate(quat_conj(q), v)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    q = normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions with w >= 0 (robust branch choice)."""
    m = np.asarray(m, dtype=np.float64)
    shp = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty((m.shape[0], 4))
    for case in range(4):
        sel = k == case
        if not np.any(sel):
            continue
        r = m[sel]
        if case == 0:
            s = np.sqrt(1.0 + tr[sel]) * 2
            q[sel] = np.stack([0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                               (r[:, 1, 0] - r[:, 0, 1]) / s], -1)
        elif case == 1:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[sel] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                               (r[:, 0, 2] + r[:, 2, 0]) / s], -1)
        elif case == 2:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[sel] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s,
                               (r[:, 1, 2] + r[:, 2, 1]) / s], -1)
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[sel] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                               (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], -1)
    q = normalize(q)
    q = np.where(q[:, :1] < 0, -q, q)
    return q.reshape(shp + (4,))


def quat_to_6d(q: np.ndarray) -> np.ndarray:
    """First two columns of the rotation matrix, flattened (..., 6) (Zhou et al.)."""
    q = normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (6,))
    out[..., 0] = 1 - 2 * (y * y + z * z)
    out[..., 1] = 2 * (x * y + w * z)
    out[..., 2] = 2 * (x * z - w * y)
    out[..., 3] = 2 * (x * y - w * z)
    out[..., 4] = 1 - 2 * (x * x + z * z)
    out[..., 5] = 2 * (y * z + w * x)
    return out


def sixd_to_mat(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    a1, a2 = d[..., :3], d[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), _EPS)
    a2 = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), _EPS)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def axis_angle_to_quat(aa: np.ndarray) -> np.ndarray:
    aa = np.asarray(aa, dtype=np.float64)
    ang = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * ang
    small = ang < 1e-8
    k = np.where(small, 0.5 - ang ** 2 / 48.0, np.sin(half) / np.where(small, 1.0, ang))
    return np.concatenate([np.cos(half), aa * k], axis=-1)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    q = normalize(q)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s < 1e-8, 2.0, ang / np.where(s < 1e-8, 1.0, s))
    return q[..., 1:] * k


def quat_from_axis(axis: str | np.ndarray, angle: np.ndarray) -> np.ndarray:
    if isinstance(axis, str):
        axis = {"x": (1.0, 0, 0), "y": (0, 1.0, 0), "z": (0, 0, 1.0)}[axis]
    axis = np.asarray(axis, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)[..., None]
    return axis_angle_to_quat(axis * angle)


def quat_from_xyz(angles: np.ndarray) -> np.ndarray:
    """Intrinsic x-y-z hinge angles (..., 3) -> quaternion  (R = Rx(a) Ry(b) Rz(c))."""
    angles = np.asarray(angles, dtype=np.float64)
    qx = quat_from_axis("x", angles[..., 0])
    qy = quat_from_axis("y", angles[..., 1])
    qz = quat_from_axis("z", angles[..., 2])
    return quat_mul(quat_mul(qx, qy), qz)


def mat_to_xyz(m: np.ndarray) -> np.ndarray:
    """Rotation matrix -> intrinsic x-y-z angles (a, b, c), b in [-pi/2, pi/2].

    R = Rx(a) Ry(b) Rz(c) gives R[0,2] = sin b, R[1,2] = -sin a cos b, R[2,2] = cos a cos b,
    R[0,1] = -cos b sin c, R[0,0] = cos b cos c.
    """
    m = np.asarray(m, dtype=np.float64)
    sb = np.clip(m[..., 0, 2], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(-m[..., 1, 2], m[..., 2, 2])
    c = np.arctan2(-m[..., 0, 1], m[..., 0, 0])
    return np.stack([a, b, c], axis=-1)


def quat_to_xyz(q: np.ndarray) -> np.ndarray:
    return mat_to_xyz(quat_to_mat(q))


def nearest_branch(xyz: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Of the equivalent intrinsic x-y-z solutions of each rotation (mod 2 pi), the one nearest ref.

    The two solutions are (a, b, c) and (a + pi, pi - b, c + pi), each angle also modulo 2 pi.
    """
    two_pi = 2 * np.pi
    alt = np.stack([xyz[..., 0] + np.pi, np.pi - xyz[..., 1], xyz[..., 2] + np.pi], axis=-1)
    best, best_d = None, None
    for cand in (xyz, alt):
        cand = cand - two_pi * np.round((cand - ref) / two_pi)
        d = np.abs(cand - ref).sum(-1)
        if best is None:
            best, best_d = cand, d
        else:
            take = d < best_d
            best = np.where(take[..., None], cand, best)
            best_d = np.where(take, d, best_d)
    return best


def unwrap_xyz(angles: np.ndarray) -> np.ndarray:
    """Keep a (T, ..., 3) sequence of intrinsic x-y-z angles on one continuous branch:
    each frame takes the solution nearest the previous frame (:func:`nearest_branch`)."""
    angles = np.array(angles, dtype=np.float64, copy=True)
    for t in range(1, angles.shape[0]):
        angles[t] = nearest_branch(angles[t], angles[t - 1])
    return angles


def heading_angle(q: np.ndarray) -> np.ndarray:
    """Yaw of the body's forward (+x) axis projected on the floor."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # first column of the rotation matrix: (1 - 2(y² + z²), 2(xy + wz), 2(xz - wy))
    return np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def heading_quat(q: np.ndarray) -> np.ndarray:
    """Yaw-only quaternion of the heading frame."""
    return quat_from_axis("z", heading_angle(q))


def heading_quat_inv(q: np.ndarray) -> np.ndarray:
    return quat_from_axis("z", -heading_angle(q))


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    q0 = normalize(q0)
    q1 = normalize(q1)
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    lin = d > 0.9995
    w0 = np.where(lin, 1 - t, np.sin((1 - t) * theta) / np.where(lin, 1.0, s))
    w1 = np.where(lin, t, np.sin(t * theta) / np.where(lin, 1.0, s))
    return normalize(w0 * q0 + w1 * q1)


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle of unit quaternions, in [0, pi]."""
    q = normalize(q)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def angular_velocity(q: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity from a (T, ..., 4) quaternion sequence (central diff)."""
    q = normalize(q)
    T = q.shape[0]
    if T < 2:
        return np.zeros(q.shape[:-1] + (3,))
    dq = quat_mul(q[1:], quat_conj(q[:-1]))
    w = quat_to_axis_angle(dq) / dt  # (T-1, ..., 3) world-frame (left difference)
    out = np.empty(q.shape[:-1] + (3,))
    out[0] = w[0]
    out[-1] = w[-1]
    if T > 2:
        out[1:-1] = 0.5 * (w[1:] + w[:-1])
    return out
