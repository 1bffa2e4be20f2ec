"""Photo detail for renderings larger than the MPIs: what an MPI built at the working resolution cannot hold.

MPIs are built at a working resolution (``mpi.working_size``: a long side of 640 px for phone photos), which is all
the candidates' 256 px renderings need. A rendering at the photos' own size (``vantage render``, the view-synthesis
benchmark at full resolution) then lacks the photos' fine detail. Each MPI's *residual* restores it: its photo at
full size minus the MPI's own rendering at its own pose, upsampled (``residual``). Compositing is linear in colour,
so adding that residual to every plane's colour makes the MPI reproduce its photo exactly at its own pose, and at a
nearby pose carries each detail with the plane it sits on (the planes' homographies move it; transparent planes add
nothing). Measured on fox's held-out frames at 1080x1920 from 360x640 MPIs: +0.2 to +0.5 dB (docs/view-synthesis.md).
"""

from __future__ import annotations

import cv2
import numpy as np

from server.pipeline.budget import ByteLRU
from server.pipeline.scene import Scene

RESIDUAL_CACHE_BYTES = 256 * 2**20  # ~10 residuals of a 1080x1920 photo (25 MB each, float32)
MIN_UPSAMPLING = 1.1  # a rendering this much wider than an MPI upsamples its planes first (render.py), adds detail


def own_composite(rgba: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """The MPI (D, H, W, 4) uint8, plane 0 farthest, seen from its own camera as the renderer shows it: back-to-front
    "over" of its planes, each first upsampled to ``size`` (w, h) when given (bilinearly, as the renderer's warps
    sample them), divided by the accumulated alpha where there is any (the renderer's colour is straight, not over
    black); (h, w, 3) float32 in 0..255."""
    h, w = (rgba.shape[1], rgba.shape[2]) if size is None else (size[1], size[0])
    acc = np.zeros((h, w, 3), np.float32)
    acc_a = np.zeros((h, w, 1), np.float32)
    for plane in rgba:
        p = plane if size is None else cv2.resize(plane, (w, h), interpolation=cv2.INTER_LINEAR)
        a = p[..., 3:4].astype(np.float32) * (1.0 / 255.0)
        acc = acc * (1.0 - a) + p[..., :3].astype(np.float32) * a
        acc_a = acc_a * (1.0 - a) + a
    return np.where(acc_a > 1e-3, acc / np.maximum(acc_a, 1e-3), 0.0).astype(np.float32)


def residual(photo: np.ndarray, rgba: np.ndarray) -> np.ndarray:
    """``photo`` (h, w, 3) uint8 at full size minus the MPI's own composite at that size: (h, w, 3) float32, signed.
    The planes are upsampled before they are composited, as a rendering does; upsampling the composite instead
    misses the detail at the planes' alpha edges (fox frame 0001 from its nearest MPI: 27.7 dB against 30.4)."""
    h, w = photo.shape[:2]
    return photo.astype(np.float32) - own_composite(rgba, (w, h))


class PhotoDetail:
    """How to render views larger than the MPIs of ``scene``: each plane upsampled to its photo's size before the
    warp (a warp straight from the small plane fades its outermost half pixel: a seam), and with ``residuals`` its
    photo's residual added. The residuals are computed on first use and kept in a small LRU. MPI ``s`` of the set
    built from ``scene`` is the MPI of view ``s`` (``build_mpis`` keeps the views' order)."""

    def __init__(self, scene: Scene, residuals: bool = True, max_bytes: int = RESIDUAL_CACHE_BYTES):
        self.scene = scene
        self.residuals = residuals
        self._cache = ByteLRU(max_bytes)

    def applies(self, mpi_width: int, width: int) -> bool:
        """Whether a rendering ``width`` pixels wide is enough larger than an MPI ``mpi_width`` wide to need it."""
        return width >= MIN_UPSAMPLING * mpi_width

    def source(self, s: int, rgba: np.ndarray) -> tuple[tuple[int, int], np.ndarray, np.ndarray | None]:
        """For MPI ``s`` (its planes ``rgba``): its photo's size (w, h) and pinhole K, which its planes are upsampled
        to, and its residual (h, w, 3) float32 at that size (None without ``residuals``)."""
        view = self.scene.views[s]
        K = np.asarray(view.camera.K, np.float64)
        size = (int(view.camera.width), int(view.camera.height))
        if not self.residuals:
            return size, K, None
        hit = self._cache.get(s)
        if hit is None:
            hit = residual(self.scene.load_pinhole_image(s), np.asarray(rgba))
            self._cache[s] = hit
        return (hit.shape[1], hit.shape[0]), K, hit
