"""Frame conventions between the phone (WebXR / ARCore, OpenGL-style) and the canonical OpenCV / COLMAP camera.

The phone reports ``world_from_cam`` with the camera's x right, y up and -z forward (OpenGL), as 16 numbers in
column-major order; its world is y-up (gravity) and metric. The rest of Vantage uses ``cam_from_world`` 3x4 with the
camera's x right, y down, z forward (OpenCV). Both camera frames share the centre and the x axis, so
``world_from_cam_cv = world_from_cam_gl @ GL_FROM_CV`` with ``GL_FROM_CV = diag(1, -1, -1, 1)`` (its own inverse).

Display orientation: WebXR (and ARCore's display-oriented pose) rotate the reported camera frame with the screen, so
a phone held in landscape reports a frame rolled by 90 degrees about the view axis. The coach makes its directions
independent of that roll (see guidance/coach.py); ``rotate_about_view_axis`` converts between the sensor-oriented
and the display-oriented frames when a caller has one and needs the other.
"""

from __future__ import annotations

import math

import numpy as np

from guidance.rotations import invert_rigid

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Maps OpenCV camera coordinates to OpenGL camera coordinates (and back: it is its own inverse)."""

CV_FROM_GL = GL_FROM_CV


def _finite(a: np.ndarray, what: str) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains non-finite numbers; send finite floats")
    return a


def matrix_from_column_major(m16) -> np.ndarray:
    """4x4 matrix of 16 numbers in column-major order (WebXR's ``Float32Array`` layout)."""
    a = np.asarray(m16, dtype=np.float64).reshape(-1)
    if a.size != 16:
        raise ValueError(f"expected 16 numbers in column-major order, got {a.size}")
    return _finite(a.reshape(4, 4).T.copy(), "matrix")


def column_major_from_matrix(M) -> list[float]:
    """16 floats in column-major order of a 4x4 matrix (the inverse of ``matrix_from_column_major``)."""
    m = np.asarray(M, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got shape {m.shape}")
    return [float(v) for v in m.T.reshape(-1)]


def as_matrix4(M) -> np.ndarray:
    """A 4x4 float matrix from a 4x4 (or 3x4) array-like, or from 16 column-major numbers as the phone sends them."""
    m = np.asarray(M, dtype=np.float64)
    if m.shape == (16,):
        return matrix_from_column_major(m)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix or 16 column-major numbers, got shape {m.shape}")
    return _finite(m, "matrix")


def cv_from_gl_world_from_cam(world_from_cam_gl) -> np.ndarray:
    """OpenCV-style ``world_from_cam`` 4x4 of an OpenGL-style one (same centre, y and z axes flipped)."""
    return as_matrix4(world_from_cam_gl) @ GL_FROM_CV


def gl_from_cv_world_from_cam(world_from_cam_cv) -> np.ndarray:
    """OpenGL-style ``world_from_cam`` 4x4 of an OpenCV-style one."""
    return as_matrix4(world_from_cam_cv) @ GL_FROM_CV


def cam_from_world_from_webxr(world_from_cam16) -> np.ndarray:
    """Canonical OpenCV ``cam_from_world`` 3x4 of a WebXR / ARCore viewer pose (16 column-major numbers, or 4x4)."""
    world_from_cam_cv = cv_from_gl_world_from_cam(world_from_cam16)
    return invert_rigid(world_from_cam_cv)[:3].copy()


def webxr_from_cam_from_world(cam_from_world) -> list[float]:
    """16 column-major numbers of the OpenGL-style ``world_from_cam`` (what WebXR reports) of an OpenCV
    ``cam_from_world``."""
    world_from_cam_cv = invert_rigid(as_matrix4(cam_from_world))
    return column_major_from_matrix(world_from_cam_cv @ GL_FROM_CV)


def world_from_cam_gl_from_cam_from_world(cam_from_world) -> np.ndarray:
    """OpenGL-style ``world_from_cam`` 4x4 of an OpenCV ``cam_from_world`` (3x4 or 4x4)."""
    return invert_rigid(as_matrix4(cam_from_world)) @ GL_FROM_CV


def K_from_projection(projection16, width: float, height: float) -> np.ndarray:
    """Pixel intrinsics K (origin at the top-left pixel's corner) of a WebXR projection matrix and a width x height
    image.

    ``fx = P[0] w/2, fy = P[5] h/2, cx = (1 - P[8]) w/2, cy = (1 + P[9]) h/2`` with P indexed column-major as sent;
    the sign of cy follows from NDC y pointing up while pixel rows grow downwards.
    """
    p = np.asarray(projection16, dtype=np.float64).reshape(-1)
    if p.size != 16:
        raise ValueError(f"expected a 16-number column-major projection matrix, got {p.size} numbers")
    _finite(p, "projection matrix")
    if not (width > 0 and height > 0):
        raise ValueError(f"image size must be positive, got {width} x {height}")
    fx = p[0] * width / 2.0
    fy = p[5] * height / 2.0
    cx = (1.0 - p[8]) * width / 2.0
    cy = (1.0 + p[9]) * height / 2.0
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def projection_from_K(K, width: float, height: float, near: float = 0.01, far: float = 100.0) -> list[float]:
    """16 column-major numbers of an OpenGL / WebXR projection matrix with the given intrinsics (inverse of
    ``K_from_projection``); used to render or to test with a phone-like camera."""
    K = np.asarray(K, dtype=np.float64)
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * K[0, 0] / width
    P[1, 1] = 2.0 * K[1, 1] / height
    P[0, 2] = 1.0 - 2.0 * K[0, 2] / width
    P[1, 2] = 2.0 * K[1, 2] / height - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return column_major_from_matrix(P)


def rotate_about_view_axis(world_from_cam, degrees: float) -> np.ndarray:
    """``world_from_cam`` 4x4 rotated by ``degrees`` counter-clockwise (as the user sees the screen) about the camera's
    view axis: turns a sensor-oriented frame into a display-oriented one for a screen rotated by that angle."""
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    Rz = np.eye(4)
    Rz[0, 0], Rz[0, 1], Rz[1, 0], Rz[1, 1] = c, -s, s, c
    return as_matrix4(world_from_cam) @ Rz
