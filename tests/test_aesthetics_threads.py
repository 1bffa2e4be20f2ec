"""The attribute estimators run in the scorer's thread pool: OpenCV's detectors must not be shared between threads."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from server.pipeline.aesthetics.attributes import analyse, detect_faces


def test_face_detection_and_saliency_are_safe_from_many_threads():
    rng = np.random.default_rng(0)
    greys = [
        rng.integers(0, 256, (int(rng.integers(40, 200)), int(rng.integers(40, 200))), dtype=np.uint8)
        for _ in range(64)
    ]
    rgbs = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(16)]
    with ThreadPoolExecutor(max_workers=8) as pool:
        for _ in range(5):
            faces = list(pool.map(detect_faces, greys))
            analyses = list(pool.map(analyse, rgbs))
    assert len(faces) == 64 and all(isinstance(f, list) for f in faces)
    assert all(0.0 <= a.saliency.min() and a.saliency.max() <= 1.0 for a in analyses)
