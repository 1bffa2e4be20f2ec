"""``scene_from_ar`` of a new AR session, from a few photos localized in the scene: pure pose mathematics.

Each AR session (ARCore / WebXR ``local`` space) has its own origin; the scene frame is the first session's world.
A photo taken in a later session has its AR pose (``world_from_cam``, OpenGL, column-major, as the phone sent it)
and, once localized against the scene, its scene pose (``cam_from_world``, OpenCV). One photo gives one estimate of
the rigid ``scene_from_ar``; several are combined and must agree. Both worlds are y-up (gravity) and metric, so the
transform is a turn about the vertical plus a shift: the rotation is projected onto turns about y (the phone's
gravity is better than a photo's tilt estimate), and the scale between the two worlds, observable once the photos
are apart, must be near 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from guidance.frames import matrix_from_column_major
from guidance.rotations import invert_rigid

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
MAX_CENTRE_DISAGREEMENT_M = 0.05
MAX_ANGLE_DISAGREEMENT_DEG = 2.0
MAX_TILT_DEG = 5.0  # a photo whose localized vertical is this far from the phone's gravity is wrong
MIN_SCALE_BASELINE_M = 0.10
MAX_SCALE_ERROR = 0.10
MIN_PHOTOS = 2
MAX_TWO_PHOTO_ERROR_M = 0.015  # two photos more than 3 cm apart in their estimates: a third one decides


@dataclass
class Registration:
    """The fitted ``scene_from_ar`` (4x4, rows) and how the photos agree with it."""

    ok: bool
    scene_from_ar: np.ndarray | None
    used: list[int] = field(default_factory=list)  # indices of the photos the fit keeps
    centre_residual_m: list[float] = field(default_factory=list)  # per photo (all of them)
    angle_residual_deg: list[float] = field(default_factory=list)
    tilt_deg: list[float] = field(default_factory=list)
    scale: float | None = None  # AR -> scene, when the photos' baseline allows it
    expected_error_m: float | None = None  # how far off the fitted shift is likely to be (the photos' spread and
    #                                        their own localization uncertainty, whichever says more)
    reason: str = ""

    def to_json(self) -> dict:
        return {
            "ok": self.ok,
            "scene_from_ar": None if self.scene_from_ar is None else self.scene_from_ar.tolist(),
            "used": self.used,
            "centre_residual_m": [round(x, 4) for x in self.centre_residual_m],
            "angle_residual_deg": [round(x, 3) for x in self.angle_residual_deg],
            "tilt_deg": [round(x, 3) for x in self.tilt_deg],
            "scale": None if self.scale is None else round(self.scale, 4),
            "expected_error_m": None if self.expected_error_m is None else round(self.expected_error_m, 4),
            "reason": self.reason,
        }


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def yaw_only(R: np.ndarray) -> np.ndarray:
    """The turn about the y axis closest to R (Frobenius): the gravity-preserving part of a rotation."""
    theta = math.atan2(R[0, 2] - R[2, 0], R[0, 0] + R[2, 2])
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def estimate(cam_from_scene: np.ndarray, ar_world_from_cam_gl: np.ndarray) -> np.ndarray:
    """One photo's ``scene_from_ar`` (4x4): its scene pose (3x4 or 4x4, OpenCV) composed with its AR pose (4x4 GL)."""
    cam_from_scene4 = np.eye(4)
    cam_from_scene4[:3] = np.asarray(cam_from_scene, dtype=np.float64)[:3]
    ar_from_cam_cv = np.asarray(ar_world_from_cam_gl, dtype=np.float64) @ GL_FROM_CV
    return invert_rigid(cam_from_scene4) @ invert_rigid(ar_from_cam_cv)


def fit(
    cam_from_scene: list, ar_world_from_cam16: list, gravity: bool = True, centre_std_m: list | None = None
) -> Registration:
    """``scene_from_ar`` from photos localized in the scene (``cam_from_scene``, OpenCV 3x4) with their AR poses
    (16 numbers, column-major, as the phone sent them). Needs MIN_PHOTOS photos that agree; a photo that disagrees
    with the others is dropped when the rest still agree. ``centre_std_m`` (per photo, None where unknown): how far
    off each localized centre is likely to be; better photos then count more, and the expected error includes it."""
    n = len(cam_from_scene)
    if n != len(ar_world_from_cam16):
        raise ValueError("one AR pose per localized photo")
    std = None
    if centre_std_m is not None:
        if len(centre_std_m) != n:
            raise ValueError("one centre uncertainty (or None) per localized photo")
        known = [x for x in centre_std_m if x is not None and x > 0]
        fill = max(known) if known else None
        std = None if fill is None else np.array([x if x is not None and x > 0 else fill for x in centre_std_m])
    if n < MIN_PHOTOS:
        return Registration(False, None, reason=f"{n} photo(s) localized, {MIN_PHOTOS} needed")
    ar = [matrix_from_column_major(m) for m in ar_world_from_cam16]
    each = [estimate(c, a) for c, a in zip(cam_from_scene, ar)]
    tilt = [_angle_deg(e[:3, :3], yaw_only(e[:3, :3])) for e in each]
    best = None
    subsets = [list(range(n))] + ([[k for k in range(n) if k != d] for d in range(n)] if n > MIN_PHOTOS else [])
    for used in subsets:
        reg = _fit_subset(each, ar, cam_from_scene, used, tilt, gravity, std)
        if reg.ok:
            return reg
        best = best or reg
    assert best is not None  # subsets is never empty
    return best


def _fit_subset(each, ar, cam_from_scene, used, tilt, gravity, std=None) -> Registration:
    M = sum(each[k][:3, :3] for k in used)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt  # chordal mean
    if gravity:
        R = yaw_only(R)
    c_ar = np.stack([a[:3, 3] for a in ar])  # camera centres in the AR world
    c_scene = np.stack([invert_rigid(_as4(c))[:3, 3] for c in cam_from_scene])
    w = np.ones(len(used)) if std is None else 1.0 / np.maximum(std[used], 1e-4) ** 2
    t = np.average([c_scene[k] - R @ c_ar[k] for k in used], axis=0, weights=w)
    scene_from_ar = np.eye(4)
    scene_from_ar[:3, :3], scene_from_ar[:3, 3] = R, t
    centre_res = [float(np.linalg.norm(R @ c_ar[k] + t - c_scene[k])) for k in range(len(ar))]
    angle_res = [_angle_deg(e[:3, :3], R) for e in each]
    scale = None
    a = c_ar[used] - c_ar[used].mean(0)
    b = c_scene[used] - c_scene[used].mean(0)
    if np.max(np.linalg.norm(a, axis=1)) * 2 >= MIN_SCALE_BASELINE_M:
        scale = float(np.sum(np.linalg.norm(b, axis=1)) / np.sum(np.linalg.norm(a, axis=1)))
    spread = expected_error(centre_res[k] for k in used)
    if std is not None:  # the photos' own uncertainty, taken as shared (they see the same points from near one spot)
        own = float(np.sum(w * std[used]) / np.sum(w))
        spread = own if spread is None else max(spread, own)
    reg = Registration(False, scene_from_ar, used, centre_res, angle_res, tilt, scale, spread)
    bad_tilt = [k for k in used if tilt[k] > MAX_TILT_DEG]
    if bad_tilt:
        reg.reason = f"photo {bad_tilt[0] + 1} is tilted {tilt[bad_tilt[0]]:.1f}° from the phone's gravity"
    elif max(centre_res[k] for k in used) > MAX_CENTRE_DISAGREEMENT_M:
        reg.reason = f"the photos disagree by {100 * max(centre_res[k] for k in used):.0f} cm"
    elif max(angle_res[k] for k in used) > MAX_ANGLE_DISAGREEMENT_DEG:
        reg.reason = f"the photos disagree by {max(angle_res[k] for k in used):.1f}°"
    elif scale is not None and abs(scale - 1) > MAX_SCALE_ERROR:
        reg.reason = f"the scene and the phone disagree on distances (scale {scale:.2f})"
    elif len(used) == MIN_PHOTOS and reg.expected_error_m is not None and reg.expected_error_m > MAX_TWO_PHOTO_ERROR_M:
        reg.reason = (
            f"the photos place the phone only to within {100 * reg.expected_error_m:.1f} cm: one more photo, "
            "with the subject in the middle of the screen"
        )
    else:
        reg.ok = True
    return reg


def expected_error(centre_residuals_m) -> float | None:
    """The standard error of the fitted shift: the photos' spread about their mean (sample variance, n - 1) over
    the square root of their number. Two photos 4 cm apart give 2 cm. A bias every photo shares (the map's own
    error) is not in it: callers add a floor."""
    r = np.asarray(list(centre_residuals_m), dtype=np.float64)
    if r.size < 2:
        return None
    return float(math.sqrt(np.sum(r**2) / ((r.size - 1) * r.size)))


def _as4(m) -> np.ndarray:
    out = np.eye(4)
    out[:3] = np.asarray(m, dtype=np.float64)[:3]
    return out


def first_photo_spot(scene_world_from_cam16: list, ar_world_from_cam16: list) -> np.ndarray:
    """``scene_from_ar`` when the user stands where a photo was taken (the honest re-anchoring before there are
    enough views to localize against): the photo's scene pose and the phone's current AR pose are taken to be the
    same camera; only the turn about the vertical is kept from their orientations."""
    S = matrix_from_column_major(scene_world_from_cam16)
    A = matrix_from_column_major(ar_world_from_cam16)
    est = S @ invert_rigid(A)
    out = np.eye(4)
    out[:3, :3] = yaw_only(est[:3, :3])
    out[:3, 3] = S[:3, 3] - out[:3, :3] @ A[:3, 3]
    return out


def to_scene(scene_from_ar: np.ndarray, ar_world_from_cam16: list) -> list[float]:
    """An AR-session pose (16, column-major) in the scene frame (16, column-major)."""
    M = np.asarray(scene_from_ar, dtype=np.float64) @ matrix_from_column_major(ar_world_from_cam16)
    return [float(x) for x in M.T.reshape(-1)]
