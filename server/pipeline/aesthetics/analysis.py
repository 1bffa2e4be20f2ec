"""The shared analysis of one image for the attribute estimators and the naturalness read-out: the working-size image,
grey, Lab, HSV, saliency and sharpness maps, the main subject and faces (``analyse``), and the colourfulness statistic.

Its own module so that ``attributes`` (which uses naturalness) and ``naturalness`` (which uses the analysis) import it
without importing each other.
"""

from __future__ import annotations

import queue
from contextlib import contextmanager
from dataclasses import dataclass, field

import cv2
import numpy as np

WORK_SIZE = 160  # long side of the working image, pixels


class _Borrowed:
    """OpenCV detectors keep scratch state between calls and are not thread-safe (a shared CascadeClassifier fails
    with 'getScaleData' assertions under the scorer's thread pool), so each caller borrows one of its own."""

    def __init__(self, make):
        self._make, self._free = make, queue.SimpleQueue()

    @contextmanager
    def borrow(self):
        try:
            obj = self._free.get_nowait()
        except queue.Empty:
            obj = self._make()
        try:
            yield obj
        finally:
            self._free.put(obj)


def _load_face_cascade() -> cv2.CascadeClassifier:
    # OpenCV 5 (opencv-contrib-python) still ships the Haar cascades as package data under cv2.data.haarcascades.
    path = cv2.data.haarcascades + "haarcascade_frontalface_default.xml"  # type: ignore[attr-defined]
    cascade = cv2.CascadeClassifier(path)
    if cascade.empty():
        raise RuntimeError(f"cannot load the face cascade {path}")
    return cascade


_FACE_CASCADES = _Borrowed(_load_face_cascade)
_SPECTRAL_RESIDUALS = _Borrowed(cv2.saliency.StaticSaliencySpectralResidual_create)  # type: ignore[attr-defined]


@dataclass
class Subject:
    """The main subject: saliency-weighted centroid (x, y in [0, 1] of the frame), its bounding box and mask."""

    cx: float
    cy: float
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 in [0, 1]
    mask: np.ndarray  # bool, working size
    strength: float  # mean saliency inside / outside the mask, >= 1
    found: bool = True  # False for a featureless image: composition rules then say 0 (no opinion)


@dataclass
class Analysis:
    rgb: np.ndarray  # working-size RGB uint8
    grey: np.ndarray  # float32 in [0, 1]
    lab: np.ndarray  # float32, L in 0..100
    hsv: np.ndarray  # float32, H in degrees 0..360, S and V in [0, 1]
    saliency: np.ndarray  # float32 in [0, 1]
    sharpness: np.ndarray  # float32 per-pixel local Laplacian energy
    subject: Subject
    faces: list = field(default_factory=list)  # (x, y, w, h) in working pixels
    gx: np.ndarray | None = None  # Sobel gradients of grey
    gy: np.ndarray | None = None


def working_image(rgb: np.ndarray, size: int = WORK_SIZE) -> np.ndarray:
    h, w = rgb.shape[:2]
    s = size / max(h, w)
    if abs(s - 1) < 1e-3:
        return np.ascontiguousarray(rgb)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    return cv2.resize(rgb, (max(8, round(w * s)), max(8, round(h * s))), interpolation=interp)


def saliency_map(rgb: np.ndarray, lab: np.ndarray) -> np.ndarray:
    """Mean of two classical saliency maps, each scaled to [0, 1]: frequency-tuned colour contrast (Achanta et al., CVPR
    2009: distance of the blurred Lab image from its mean colour) and OpenCV's spectral residual (Hou & Zhang, CVPR
    2007)."""
    blur = cv2.GaussianBlur(lab, (0, 0), 2.0)
    ft = np.linalg.norm(blur - lab.reshape(-1, 3).mean(0), axis=2)
    with _SPECTRAL_RESIDUALS.borrow() as saliency:
        ok, sr = saliency.computeSaliency(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    sr = cv2.GaussianBlur(sr.astype(np.float32), (0, 0), 3.0) if ok else np.zeros_like(ft)
    if float(lab[..., 0].std()) < 1.0 and float(np.linalg.norm(lab[..., 1:].std((0, 1)))) < 1.0:
        return np.zeros(ft.shape, np.float32)  # featureless: no saliency at all
    maps = []
    for m in (ft, sr):
        m = m.astype(np.float32)
        rng = float(m.max() - m.min())
        maps.append((m - m.min()) / rng if rng > 1e-6 else np.zeros_like(m))
    return 0.6 * maps[0] + 0.4 * maps[1]


def find_subject(sal: np.ndarray, faces: list) -> Subject:
    """The largest salient blob (saliency above mean + 1 std), or the biggest face when there is one."""
    h, w = sal.shape
    mask = np.zeros((h, w), bool)
    if not faces and float(sal.max() - sal.min()) < 1e-3:
        return Subject(0.5, 0.5, (0.0, 0.0, 1.0, 1.0), mask, 1.0, found=False)
    if faces:
        x, y, fw, fh = max(faces, key=lambda f: f[2] * f[3])
        mask[y : y + fh, x : x + fw] = True
    else:
        thr = sal.mean() + sal.std()
        binary = (sal > thr).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
        if n > 1:
            # biggest by saliency mass, not by area
            masses = np.bincount(labels.ravel(), weights=sal.ravel(), minlength=n)[1:]
            mask = labels == (1 + int(np.argmax(masses)))
        else:
            mask = sal >= np.quantile(sal, 0.9)
    wts = sal * mask + 1e-6 * mask
    ys, xs = np.mgrid[0:h, 0:w]
    total = float(wts.sum()) or 1.0
    cx = float((wts * (xs + 0.5)).sum() / total) / w
    cy = float((wts * (ys + 0.5)).sum() / total) / h
    yy, xx = np.nonzero(mask)
    box = (xx.min() / w, yy.min() / h, (xx.max() + 1) / w, (yy.max() + 1) / h) if len(xx) else (0.0, 0.0, 1.0, 1.0)
    inside = float(sal[mask].mean()) if mask.any() else 0.0
    outside = float(sal[~mask].mean()) if (~mask).any() else 0.0
    return Subject(cx, cy, box, mask, (inside + 1e-3) / (outside + 1e-3))


def detect_faces(grey_u8: np.ndarray) -> list:
    """Frontal faces (Viola-Jones Haar cascade) of at least 24 px / 15 % of the short side at the working size."""
    min_side = max(24, int(0.15 * min(grey_u8.shape)))  # 24 px: the cascade's window
    with _FACE_CASCADES.borrow() as cascade:
        faces = cascade.detectMultiScale(grey_u8, scaleFactor=1.3, minNeighbors=4, minSize=(min_side, min_side))
    return [tuple(int(v) for v in f) for f in (faces if len(faces) else [])]


def analyse(rgb: np.ndarray) -> Analysis:
    """Shared intermediate maps for all estimators, at WORK_SIZE."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError("attributes need an RGB uint8 image of shape (H, W, 3)")
    small = working_image(rgb)
    f = small.astype(np.float32) / 255.0
    grey_u8 = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
    grey = grey_u8.astype(np.float32) / 255.0
    lab = cv2.cvtColor(f, cv2.COLOR_RGB2Lab)
    hsv = cv2.cvtColor(f, cv2.COLOR_RGB2HSV)
    lap = cv2.Laplacian(cv2.GaussianBlur(grey, (0, 0), 0.8), cv2.CV_32F, ksize=3)
    sharp = cv2.blur(lap * lap, (9, 9))
    faces = detect_faces(grey_u8)
    sal = saliency_map(small, lab)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    return Analysis(small, grey, lab, hsv, sal, sharp, find_subject(sal, faces), faces, gx, gy)


def colourfulness(rgb: np.ndarray) -> float:
    """Hasler & Suesstrunk (2003) colourfulness M: 0 grey, ~33 moderately, ~59 quite, ~82 highly, ~109 extremely
    colourful."""
    f = rgb.astype(np.float32)
    rg = f[..., 0] - f[..., 1]
    yb = 0.5 * (f[..., 0] + f[..., 1]) - f[..., 2]
    return float(np.hypot(rg.std(), yb.std()) + 0.3 * np.hypot(rg.mean(), yb.mean()))
