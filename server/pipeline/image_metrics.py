"""Image-comparison metrics for view synthesis: PSNR and SSIM (Wang et al. 2004).

SSIM is the standard form (11x11 Gaussian window, sigma 1.5, K1 = 0.01, K2 = 0.03, data range 255), computed per
RGB channel and averaged, over the 'valid' region (as NeRF's evaluation does); a few lines of OpenCV instead of a
heavy dependency.
"""

from __future__ import annotations

import cv2
import numpy as np


def psnr(a: np.ndarray, b: np.ndarray, data_range: float = 255.0) -> float:
    """Peak signal-to-noise ratio in dB of two images of the same shape."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(data_range**2 / mse)


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = 255.0, window: int = 11, sigma: float = 1.5) -> float:
    """Mean structural similarity of two images (H, W) or (H, W, C); channels are averaged."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} vs {b.shape}")
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    g = cv2.getGaussianKernel(window, sigma)
    kernel = g @ g.T
    pad = window // 2

    def filt(x):
        return cv2.filter2D(x, -1, kernel, borderType=cv2.BORDER_REFLECT)[pad:-pad, pad:-pad]

    values = []
    for c in range(a.shape[2]):
        x, y = a[..., c], b[..., c]
        mx, my = filt(x), filt(y)
        sxx = filt(x * x) - mx * mx
        syy = filt(y * y) - my * my
        sxy = filt(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        values.append(s.mean())
    return float(np.mean(values))
