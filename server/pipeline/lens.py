"""Lens distortion: each photo is made pinhole once, so everything after it (MPIs, rendering, homographies, scores)
can assume a pinhole camera and be exact.

Scenes keep a camera's distortion as COLMAP names it (``{"model": "OPENCV", "params": [k1, k2, p1, p2]}``, the
parameters after focal length and principal point). A photo is resampled onto the *same* K and size (``undistort``):
a phone's mild distortion (fox: k1 = 0.058, k2 = -0.080, ~9 px at 1080x1920) moves pixels, it does not change the
field of view enough to be worth a new K. OpenCV does the resampling (``initUndistortRectifyMap`` + ``remap``; the
fisheye models through ``cv2.fisheye``); pixel coordinates are COLMAP's (origin at the top-left pixel's corner), so K is
shifted by half a pixel for OpenCV, whose pixel centres are integers.
"""

from __future__ import annotations

import cv2
import numpy as np

from server.errors import VantageError

# COLMAP camera model -> OpenCV coefficients (k1, k2, p1, p2[, k3, k4, k5, k6]) from its extra parameters
_PERSPECTIVE = {
    "SIMPLE_PINHOLE": lambda p: [],
    "PINHOLE": lambda p: [],
    "SIMPLE_RADIAL": lambda p: [p[0], 0.0, 0.0, 0.0],
    "RADIAL": lambda p: [p[0], p[1], 0.0, 0.0],
    "OPENCV": lambda p: list(p[:4]),
    "FULL_OPENCV": lambda p: list(p[:8]),
}
# ... and the fisheye models -> cv2.fisheye's (k1, k2, k3, k4)
_FISHEYE = {
    "SIMPLE_RADIAL_FISHEYE": lambda p: [p[0], 0.0, 0.0, 0.0],
    "RADIAL_FISHEYE": lambda p: [p[0], p[1], 0.0, 0.0],
    "OPENCV_FISHEYE": lambda p: list(p[:4]),
}
_NEEDS = {
    "SIMPLE_RADIAL": 1,
    "RADIAL": 2,
    "OPENCV": 4,
    "FULL_OPENCV": 8,
    "SIMPLE_RADIAL_FISHEYE": 1,
    "RADIAL_FISHEYE": 2,
    "OPENCV_FISHEYE": 4,
}
_MAPS: dict = {}  # (K, coefficients, size) -> remap tables; a capture has one or a few cameras
_MAX_MAPS = 8


def coefficients(distortion: dict | None) -> tuple[str, np.ndarray] | None:
    """``("perspective" | "fisheye", OpenCV coefficients)`` of a scene camera's distortion, or None when there is
    nothing to undo (no distortion, a pinhole model, or all coefficients zero)."""
    if not distortion:
        return None
    model = str(distortion.get("model", "")).upper()
    params = [float(p) for p in distortion.get("params", [])]
    if model in _PERSPECTIVE:
        kind, table = "perspective", _PERSPECTIVE
    elif model in _FISHEYE:
        kind, table = "fisheye", _FISHEYE
    else:
        raise VantageError(
            f"lens model {model or '(none)'} is not supported; use one of "
            f"{', '.join(sorted(_PERSPECTIVE) + sorted(_FISHEYE))} (COLMAP's names), or undistort the "
            f"photos first (e.g. `colmap image_undistorter`)"
        )
    if len(params) < _NEEDS.get(model, 0):
        raise VantageError(f"lens model {model} needs {_NEEDS[model]} distortion parameters, got {len(params)}")
    coeffs = np.asarray(table[model](params), dtype=np.float64)
    if not len(coeffs) or not np.any(coeffs):
        return None
    return kind, coeffs


def _maps(K: np.ndarray, kind: str, coeffs: np.ndarray, width: int, height: int):
    key = (np.asarray(K, np.float64).tobytes(), kind, coeffs.tobytes(), width, height)
    if key not in _MAPS:
        K_cv = np.asarray(K, np.float64).copy()
        K_cv[0, 2] -= 0.5  # COLMAP's pixel-corner origin -> OpenCV's pixel-centre origin
        K_cv[1, 2] -= 0.5
        if kind == "fisheye":
            maps = cv2.fisheye.initUndistortRectifyMap(K_cv, coeffs, np.eye(3), K_cv, (width, height), cv2.CV_32FC1)
        else:
            maps = cv2.initUndistortRectifyMap(K_cv, coeffs, None, K_cv, (width, height), cv2.CV_32FC1)
        if len(_MAPS) >= _MAX_MAPS:
            _MAPS.pop(next(iter(_MAPS)))
        _MAPS[key] = maps
    return _MAPS[key]


def undistort(image: np.ndarray, K: np.ndarray, distortion: dict | None) -> np.ndarray:
    """``image`` (H, W[, C]) as a pinhole camera with the same ``K`` would have taken it; returned as is when
    there is no distortion. Pixels whose source falls outside the photo repeat its border."""
    found = coefficients(distortion)
    if found is None:
        return image
    h, w = image.shape[:2]
    map_x, map_y = _maps(K, *found, w, h)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
