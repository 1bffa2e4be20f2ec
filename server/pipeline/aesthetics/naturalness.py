"""The `naturalness` attribute: technical quality read from natural-scene statistics, BRISQUE-style.

Why: PARA's raters punish blur, noise, poor exposure and flat colour above all (its aesthetic and quality means
correlate 0.98), and a from-scratch CNN at 128 px sees those only coarsely. Natural-scene statistics (Mittal, Moorthy &
Bovik, "No-Reference Image Quality Assessment in the Spatial Domain", IEEE TIP 2012: generalised-Gaussian fits of
mean-subtracted contrast-normalised coefficients and of their neighbour products, at two scales) measure exactly those
distortions. OpenCV computes the 36 BRISQUE features (`cv2.quality.QualityBRISQUE_computeFeatures`); we add global
exposure, contrast, colour and sharpness statistics. The read-out is a small MLP fitted on PARA's *training* split
(`models/fit_naturalness.py`), as BRISQUE's own read-out is a regressor fitted on human scores; its weights live in
`server/pipeline/aesthetics/models/aesthetic.naturalness.json`. The validation split never sees it until the blend is
judged.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from server.pipeline.aesthetics.analysis import Analysis, colourfulness
from server.pipeline.aesthetics.resources import bundled_path

NATURALNESS_FILE = "aesthetic.naturalness.json"
FORMAT = "vantage.naturalness/1"
FEATURE_NAMES = tuple(f"brisque_{i}" for i in range(36)) + (
    "lum_mean",
    "lum_std",
    "lum_p05",
    "lum_p50",
    "lum_p95",
    "dark_clip",
    "bright_clip",
    "sat_mean",
    "sat_std",
    "colourfulness",
    "a_mean",
    "a_std",
    "b_mean",
    "b_std",
    "log_lap_var",
    "log_lap_var_half",
    "log_grad_mean",
    "sharp_q10",
    "sharp_q50",
    "sharp_q90",
    "sharp_max",
    "sharp_centre_ratio",
    "noise_sigma",
    "dynamic_range",
    "coarse_contrast",
)


def nss_features(rgb_u8: np.ndarray, analysis: Analysis | None = None) -> np.ndarray:
    """The feature vector (len(FEATURE_NAMES),) of an RGB uint8 image at the attributes' working size (long side 160 px:
    the read-out was fitted at that scale, and NSS statistics depend on scale). With the attributes' `Analysis` of the
    same image, its grey image and gradients are reused instead of recomputed (they are the same arrays)."""
    rgb = np.ascontiguousarray(rgb_u8)
    brisque = np.asarray(cv2.quality.QualityBRISQUE_computeFeatures(rgb), np.float64).ravel()  # type: ignore[attr-defined]
    if analysis is not None and analysis.gx is not None and analysis.gy is not None:
        g, gx, gy = analysis.grey, analysis.gx, analysis.gy
    else:
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    p01, p05, p50, p95, p99 = np.percentile(g, (1, 5, 50, 95, 99))
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    sat = hsv[..., 1].astype(np.float32) / 255.0
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
    lap = cv2.Laplacian(g, cv2.CV_32F, ksize=3)
    half = cv2.resize(g, (max(8, g.shape[1] // 2), max(8, g.shape[0] // 2)), interpolation=cv2.INTER_AREA)
    lap_half = cv2.Laplacian(half, cv2.CV_32F, ksize=3)
    stats = [
        g.mean(),
        g.std(),
        p05,
        p50,
        p95,
        (g < 0.03).mean(),
        (g > 0.97).mean(),
        sat.mean(),
        sat.std(),
        colourfulness(rgb) / 100.0,
        lab[..., 1].mean() / 128 - 1,
        lab[..., 1].std() / 128,
        lab[..., 2].mean() / 128 - 1,
        lab[..., 2].std() / 128,
        np.log(lap.var() + 1e-6),
        np.log(lap_half.var() + 1e-6),
        np.log(np.hypot(gx, gy).mean() + 1e-6),
    ]
    stats += sharpness_and_noise(g, lap, p99 - p01)
    return np.nan_to_num(np.concatenate([brisque, np.asarray(stats, np.float64)]), nan=0.0, posinf=0.0, neginf=0.0)


def sharpness_and_noise(g: np.ndarray, lap: np.ndarray, dynamic_range: float, grid: int = 8) -> list[float]:
    """Where the photo is sharp, how noisy it is, how much tonal range it uses.

    Sharpness: log Laplacian energy of each cell of a grid x grid partition, its quantiles and maximum (a sharp subject
    on a soft background is fine; all-soft is not) and centre-vs-rest ratio. Noise: Immerkaer's fast estimate (a
    Laplacian-difference kernel that cancels image structure up to second order, Immerkaer 1996) over the flattest half
    of the pixels. Dynamic range: the 1st-99th luminance percentile span. Coarse contrast: RMS contrast of a 16x16
    thumbnail."""
    h, w = g.shape
    ch, cw = max(1, h // grid), max(1, w // grid)
    cells = (lap[: ch * grid, : cw * grid] ** 2).reshape(grid, ch, grid, cw).mean(axis=(1, 3))
    energy = np.log(cells + 1e-6)
    q10, q50, q90 = np.quantile(energy, (0.1, 0.5, 0.9))
    inner = energy[grid // 4 : grid - grid // 4, grid // 4 : grid - grid // 4]
    ring = np.ones_like(energy, bool)
    ring[grid // 4 : grid - grid // 4, grid // 4 : grid - grid // 4] = False
    centre_ratio = float(inner.mean() - energy[ring].mean())
    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    resp = np.abs(cv2.filter2D(g, cv2.CV_32F, k))[1:-1, 1:-1]
    grad = np.abs(lap[1:-1, 1:-1])
    flat = resp[grad <= np.median(grad)]
    noise = float(np.sqrt(np.pi / 2) * flat.mean() / 6.0) if flat.size else 0.0
    thumb = cv2.resize(g, (16, 16), interpolation=cv2.INTER_AREA)
    return [q10, q50, q90, float(energy.max()), centre_ratio, np.log(noise + 1e-4), dynamic_range, float(thumb.std())]


class NaturalnessReadout:
    """The fitted read-out: standardise, a two-hidden-layer GELU MLP, a predicted PARA mean (1..5), then
    naturalness = clip((prediction - centre) / (2 * spread), -1, 1) with the training split's centre and spread."""

    def __init__(self, doc: dict):
        if doc.get("format") != FORMAT or list(doc.get("features", [])) != list(FEATURE_NAMES):
            raise ValueError(
                "naturalness read-out does not match this version's features; refit it with "
                "`python -m models.fit_naturalness`"
            )
        self.doc = doc
        self.mean = np.asarray(doc["feature_mean"], np.float64)
        self.std = np.asarray(doc["feature_std"], np.float64)
        self.layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in doc["layers"]]
        self.centre, self.spread = float(doc["centre"]), float(doc["spread"])

    def predict_mean(self, features: np.ndarray) -> np.ndarray:
        """(N, F) features -> (N,) predicted PARA mean score."""
        x = (np.atleast_2d(features) - self.mean) / self.std
        for i, (w, b) in enumerate(self.layers):
            x = x @ w.T + b
            if i < len(self.layers) - 1:
                x = _gelu(x)
        return x[:, 0]

    def attribute(self, features: np.ndarray) -> np.ndarray:
        return np.clip((self.predict_mean(features) - self.centre) / (2 * self.spread), -1.0, 1.0)


def _gelu(x: np.ndarray) -> np.ndarray:
    """GELU, tanh form (torch's approximate='tanh'; the read-out is trained with it)."""
    return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))


@lru_cache(maxsize=4)
def load_readout(path: str | None = None) -> NaturalnessReadout | None:
    """The bundled read-out (or the one at `path`); None when there is none, so the attribute is simply absent."""
    if path is None:
        try:
            path = str(bundled_path(NATURALNESS_FILE))
        except FileNotFoundError:
            return None
    p = Path(path)
    if not p.exists():
        return None
    return NaturalnessReadout(json.loads(p.read_text()))


def naturalness(a: Analysis) -> float | None:
    """The attribute of an analysed (working-size) image, or None without a fitted read-out."""
    readout = load_readout()
    if readout is None:
        return None
    return float(readout.attribute(nss_features(a.rgb, a)[None])[0])
