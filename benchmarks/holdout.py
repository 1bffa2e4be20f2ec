"""Held-out renderings of every view of a capture, without leaking: k-fold leave-out.

Fold k holds out the views i with ``i % folds == k``, builds MPIs from the other views only and renders the held-out
poses with the recommender's reference camera scaled to the scoring width (the way ``server.pipeline.recommend``
renders its candidates). After all folds every view has one rendering made without its own photo. The photos are
resized to the same size the way the recommender resizes photos (INTER_AREA when downscaling).

Used by ``benchmarks.render_bias`` (and meant for calibration scripts that pair photos with their renderings).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable

import numpy as np

from server.pipeline.scene import Scene


def scoring_size(width: int, height: int, scoring_width: int) -> tuple[int, int]:
    """(w, h) of an image of ``width x height`` at the scoring width, height by aspect (as the recommender does)."""
    sw = int(scoring_width)
    return sw, max(1, int(round(sw * height / width)))


def to_scoring(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``rgb`` resized to ``size`` = (w, h) exactly as the recommender resizes photos."""
    from server.pipeline.recommend import scoring_resize

    return scoring_resize(rgb, int(size[0]), int(size[1]))


def fold_split(n_views: int, folds: int, k: int) -> tuple[list[int], list[int]]:
    """(held-out, basis) view indices of fold ``k``: held out are the i with ``i % folds == k``."""
    held = [i for i in range(n_views) if i % folds == k]
    basis = [i for i in range(n_views) if i % folds != k]
    return held, basis


def subscene(scene: Scene, indices: list[int]) -> Scene:
    """The scene restricted to ``indices`` (sparse points and bounds kept; the MPIs only see these views)."""
    return Scene(
        [scene.views[i] for i in indices],
        scene.units,
        scene.source,
        scene.bounds,
        scene.root,
        [],
        scene.points_world,
        {},
    )


def holdout_renderings(
    scene: Scene,
    folds: int,
    planes: int,
    width: int,
    cache_dir,
    device=None,
    progress: Callable[[str], None] | None = None,
    with_coverage: bool = False,
):
    """Leave-fold-out renderings of every view of ``scene``.

    Returns ``(photos_small, renders, poses)``, in view order: each photo resized to the scoring size
    (``width`` x height by the reference camera's aspect), its rendering from MPIs built without its fold (RGB uint8,
    the same size), and the views' ``cam_from_world`` (N, 3, 4). With ``with_coverage=True`` a fourth element, the
    renderings' mean coverage (N,), follows. MPIs go to ``cache_dir/fold<k>`` (give a temporary folder).
    """
    from server.pipeline.mpi import build_mpis
    from server.pipeline.recommend import reference_camera
    from server.pipeline.render import render_views

    n = len(scene.views)
    folds = int(folds)
    if folds < 2:
        raise ValueError(f"folds must be at least 2, got {folds}")
    if n - (n + folds - 1) // folds < 2:
        raise ValueError(f"{n} views cannot be split into {folds} folds with at least 2 basis views each")
    say = progress or (lambda msg: print(msg, file=sys.stderr))
    ref = reference_camera(scene)
    sw, sh = scoring_size(ref.width, ref.height, width)
    K = ref.scaled(sw, sh).K
    poses = np.stack([np.asarray(v.cam_from_world, np.float64)[:3] for v in scene.views])
    photos: list[np.ndarray | None] = [None] * n
    renders: list[np.ndarray | None] = [None] * n
    coverage = np.zeros(n)
    for k in range(folds):
        held, basis = fold_split(n, folds, k)
        if not held:
            continue
        say(f"fold {k + 1}/{folds}: {len(held)} held out, MPIs from {len(basis)} views ...")
        mpis = build_mpis(subscene(scene, basis), planes=planes, device=device, cache_dir=Path(cache_dir) / f"fold{k}")
        out = render_views(mpis, K, poses[held], sw, sh, device=device)
        for j, i in enumerate(held):
            renders[i] = np.ascontiguousarray(out.rgb[j])
            coverage[i] = float(np.mean(out.coverage[j]))
            photos[i] = to_scoring(scene.load_image(i), (sw, sh))
        del mpis, out
    if with_coverage:
        return photos, renders, poses, coverage
    return photos, renders, poses
