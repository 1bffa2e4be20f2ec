"""A simulated phone for tests, benchmarks and demos: what the WebXR client sends, made from a synthetic scene.

Poses go out as the phone sends them (``world_from_cam`` column-major, OpenGL camera) and intrinsics as a WebXR
projection matrix, so the server's conversions are exercised exactly as with a real phone.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np


def jpeg_bytes(rgb: np.ndarray, quality: int = 90) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(out, "JPEG", quality=quality)
    return out.getvalue()


def png_bytes(rgb: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(out, "PNG")
    return out.getvalue()


def noise_image(width: int = 64, height: int = 48, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def phone_meta(
    cam_from_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    timestamp: float = 0.0,
    key: str | None = None,
) -> dict:
    """The ``meta`` field of an upload for a camera given in OpenCV terms."""
    from guidance.frames import projection_from_K, webxr_from_cam_from_world

    meta = {
        "world_from_cam": webxr_from_cam_from_world(cam_from_world),
        "projection": projection_from_K(K, width, height),
        "width": int(width),
        "height": int(height),
        "timestamp": float(timestamp),
    }
    if key is not None:
        meta["idempotency_key"] = key
    return meta


def synthetic_uploads(
    folder: Path, n_views: int = 9, width: int = 160, height: int = 120, seed: int = 0, side_m: float = 0.8
) -> list[tuple[bytes, dict]]:
    """(JPEG bytes, meta) for each basis view of the synthetic world, rendered into ``folder``."""
    from server.pipeline.synthetic import make_scene

    scene = make_scene(folder, seed=seed, n_views=n_views, width=width, height=height, side_m=side_m, points=500)
    uploads = []
    for i, view in enumerate(scene.views):
        rgb = scene.load_image(i)
        meta = phone_meta(view.cam_from_world, view.camera.K, width, height, timestamp=float(i), key=f"view-{i}")
        uploads.append((jpeg_bytes(rgb, 95), meta))
    return uploads


def multipart(image: bytes, meta: dict, filename: str = "photo.jpg") -> dict:
    """Form fields for ``flask.testing.FlaskClient.post(data=...)``."""
    return {"image": (io.BytesIO(image), filename), "meta": json.dumps(meta)}
