"""Rotations, rigid inverses and camera frames, the pure helpers both sides use: guidance's frames, simulated device
and relocalization here, the pipeline through ``server.pipeline.geometry`` (which re-exports them).

They live in ``guidance/`` because this is the package of pure pose mathematics that the pipeline already imports
(``guidance.align``, ``guidance.frames``) and that may import nothing from ``server/``; a new top-level package for
a handful of functions would be one more thing to install and to explain.
"""

from __future__ import annotations

import math

import numpy as np


def invert_rigid(a_from_b: np.ndarray) -> np.ndarray:
    """``b_from_a`` of a rigid ``a_from_b`` (3x4 or 4x4, stacks allowed); keeps the input's row count."""
    m = np.asarray(a_from_b, dtype=np.float64)
    R, t = m[..., :3, :3], m[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(m)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    if m.shape[-2] == 4:
        out[..., 3, 3] = 1.0
    return out


def rotation_about_axis(axis, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation matrix (3x3) about ``axis`` (any length) by ``angle_rad``; the identity for a zero axis."""
    a = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(a)
    if n < 1e-15:
        return np.eye(3)
    a = a / n
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * (K @ K)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (QR of a Gaussian matrix, sign-fixed); for tests and simulations."""
    Q, Rm = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q @ np.diag(np.sign(np.diag(Rm)))
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    return Q


def random_small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle uniform in [0, max_deg]."""
    axis = rng.normal(size=3)
    return rotation_about_axis(axis, math.radians(rng.uniform(0.0, max_deg)))


def look_rotation(forward, up) -> np.ndarray:
    """Rows (right, down, forward) of an OpenCV camera looking along ``forward`` with the world direction ``up``
    appearing up in its image: the rotation of its ``cam_from_world``. Looking along ``up`` itself, any right will do
    (world x)."""
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))  # right = forward x up, since down x forward = right
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def look_at(center, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """``cam_from_world`` 3x4 of an OpenCV camera at ``center`` looking at ``target``; ``up`` is the world direction
    that should appear up in the image (default -y, since OpenCV's y points down)."""
    center = np.asarray(center, dtype=np.float64)
    R = look_rotation(np.asarray(target, dtype=np.float64) - center, up)
    return np.concatenate([R, (-R @ center)[:, None]], axis=1)
