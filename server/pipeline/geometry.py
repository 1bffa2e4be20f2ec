"""Pure, batched camera geometry in the canonical OpenCV / COLMAP frame (x right, y down, z forward).

Poses are ``cam_from_world`` 3x4 (or 4x4) matrices: ``x_cam = R @ x_world + t``; the camera centre is ``-R.T @ t``.
"""

from __future__ import annotations

import numpy as np

# The rotation, rigid-inverse and look-at helpers are shared with guidance/ (which may not import server/): one copy,
# there.
from guidance.rotations import invert_rigid as invert_rigid
from guidance.rotations import look_at as look_at
from guidance.rotations import rotation_about_axis


def to_4x4(cam_from_world: np.ndarray) -> np.ndarray:
    """Homogeneous 4x4 of a 3x4 (or 4x4) rigid transform; works on stacks (..., 3|4, 4)."""
    m = np.asarray(cam_from_world, dtype=np.float64)
    if m.shape[-2] == 4:
        return m.copy()
    out = np.zeros(m.shape[:-2] + (4, 4))
    out[..., :3, :] = m
    out[..., 3, 3] = 1.0
    return out


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """World position of the camera centre, ``C = -R^T t``; (..., 3)."""
    m = np.asarray(cam_from_world, dtype=np.float64)
    R, t = m[..., :3, :3], m[..., :3, 3]
    return -np.einsum("...ji,...j->...i", R, t)


def viewing_direction(cam_from_world: np.ndarray) -> np.ndarray:
    """World direction of the camera's +z axis (where it looks); (..., 3)."""
    m = np.asarray(cam_from_world, dtype=np.float64)
    return m[..., 2, :3]


def world_to_camera(cam_from_world: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """Points (N, 3) in world coordinates to camera coordinates (N, 3)."""
    m = np.asarray(cam_from_world, dtype=np.float64)
    return np.asarray(points_world, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]


def project(K: np.ndarray, cam_from_world: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of world points; pixel origin at the top-left pixel's corner."""
    p_cam = world_to_camera(cam_from_world, points_world)
    z = p_cam[:, 2]
    uvw = p_cam @ np.asarray(K, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD projection onto SO(3)); stacks allowed."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, -1] *= d[..., None]
    return U @ Vt


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle of ``R_a R_b^T`` in degrees; stacks allowed."""
    rel = np.asarray(R_a) @ np.swapaxes(np.asarray(R_b), -1, -2)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """``K`` (3x3, or a stack (..., 3, 3)) for the image resized by ``sx`` across and ``sy`` down (default ``sx``): its
    first two rows scale (fx, skew, cx and fy, cy: the pixel origin is the top-left pixel's corner, so no half-pixel
    shift). A new array; a float ``K`` keeps its dtype, anything else becomes float64."""
    K = np.asarray(K)
    out = np.array(K, dtype=K.dtype if np.issubdtype(K.dtype, np.floating) else np.float64)
    out[..., 0, :] *= sx
    out[..., 1, :] *= sx if sy is None else sy
    return out


def mean_camera_spacing(centers: np.ndarray) -> float:
    """Mean distance from each camera centre (N, 3) to its nearest other one: the capture's step between views."""
    c = np.asarray(centers, dtype=np.float64)
    if len(c) < 2:
        return 0.0
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return float(d.min(axis=1).mean())


def perturb_poses(cam_from_world: np.ndarray, centre_shift: float, angle_deg: float, seed: int = 0) -> np.ndarray:
    """Simulated pose noise (AR drift): every centre moved by ``centre_shift`` (world units) and every orientation
    turned by ``angle_deg`` degrees, each about its own random direction / axis (seeded, so runs repeat); (N, 3, 4)."""
    P = np.asarray(cam_from_world, dtype=np.float64)[..., :3, :]
    rng = np.random.default_rng(seed)
    out = np.empty_like(P)
    for i, m in enumerate(P):
        axis, step = rng.normal(size=3), rng.normal(size=3)
        R = rotation_about_axis(axis, np.radians(angle_deg)) @ m[:, :3]
        C = camera_center(m) + centre_shift * step / np.linalg.norm(step)
        out[i] = np.c_[R, -R @ C]
    return out
