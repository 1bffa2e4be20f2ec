"""Held-out renderings of the views of a capture, without leaking: k-fold leave-out, and block leave-out.

Fold k holds out the views i with ``i % folds == k``, builds MPIs from the other views only and renders the held-out
poses with the recommender's reference camera scaled to the scoring width, from MPIs at the recommender's working
resolution (the way ``server.pipeline.recommend`` renders its candidates). After all folds every view has one
rendering made without its own photo. The photos are resized to the same size the way the recommender resizes
photos (INTER_AREA when downscaling). A block leave-out (``block_holdout_renderings``) holds out a view with its
nearest neighbours instead, so the views in the hole are rendered from further away.

Used by ``benchmarks.render_bias`` (and meant for calibration scripts that pair photos with their renderings).
"""

from __future__ import annotations

import shutil
import sys
from dataclasses import dataclass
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


def recommender_max_side(ref, scoring: tuple[int, int]) -> int:
    """The MPIs' long side the recommender builds at for this camera and scoring size (``mpi.working_max_side`` with
    its default ``--mpi-size``): held-out renderings must come from MPIs like the ones the decisions use (a phone
    capture's full-resolution MPIs would be sharper, and ten times slower to build)."""
    from server.pipeline.mpi import working_max_side

    return working_max_side(max(ref.width, ref.height), max(scoring))


def render_without(
    scene: Scene, basis: list[int], held: list[int], planes: int, width: int, folder: Path, device=None
) -> tuple[list[np.ndarray], list[float]]:
    """The ``held`` views rendered (RGB uint8 at the scoring size, and their mean coverage) from MPIs built from the
    ``basis`` views alone, at the recommender's working resolution, in ``folder``; the folder is deleted afterwards
    (a phone capture's MPIs are gigabytes)."""
    from server.pipeline.mpi import build_mpis
    from server.pipeline.recommend import reference_camera
    from server.pipeline.render import render_views

    ref = reference_camera(scene)
    sw, sh = scoring_size(ref.width, ref.height, width)
    poses = np.stack([np.asarray(scene.views[i].cam_from_world, np.float64)[:3] for i in held])
    mpis = build_mpis(
        subscene(scene, basis),
        planes=planes,
        device=device,
        cache_dir=folder,
        max_side=recommender_max_side(ref, (sw, sh)),
    )
    out = render_views(mpis, ref.scaled(sw, sh).K, poses, sw, sh, device=device)
    rgb = [np.ascontiguousarray(out.rgb[j]) for j in range(len(held))]
    coverage = [float(np.mean(out.coverage[j])) for j in range(len(held))]
    del mpis, out
    shutil.rmtree(folder, ignore_errors=True)
    return rgb, coverage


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
    renderings' mean coverage (N,), follows. MPIs go to ``cache_dir/fold<k>`` and are deleted after their fold.
    """
    from server.pipeline.recommend import reference_camera

    n = len(scene.views)
    folds = int(folds)
    if folds < 2:
        raise ValueError(f"folds must be at least 2, got {folds}")
    if n - (n + folds - 1) // folds < 2:
        raise ValueError(f"{n} views cannot be split into {folds} folds with at least 2 basis views each")
    say = progress or (lambda msg: print(msg, file=sys.stderr))
    ref = reference_camera(scene)
    sw, sh = scoring_size(ref.width, ref.height, width)
    poses = np.stack([np.asarray(v.cam_from_world, np.float64)[:3] for v in scene.views])
    photos: list[np.ndarray | None] = [None] * n
    renders: list[np.ndarray | None] = [None] * n
    coverage = np.zeros(n)
    for k in range(folds):
        held, basis = fold_split(n, folds, k)
        if not held:
            continue
        say(f"fold {k + 1}/{folds}: {len(held)} held out, MPIs from {len(basis)} views ...")
        rgb, cover = render_without(scene, basis, held, planes, width, Path(cache_dir) / f"fold{k}", device)
        for j, i in enumerate(held):
            renders[i] = rgb[j]
            coverage[i] = cover[j]
            photos[i] = to_scoring(scene.load_image(i), (sw, sh))
    if with_coverage:
        return photos, renders, poses, coverage
    return photos, renders, poses


def spread_targets(centres: np.ndarray, count: int) -> list[int]:
    """``count`` view indices spread over the capture (farthest-point sampling from the view nearest the centroid),
    so the targets include the capture's middle and its edges; deterministic."""
    c = np.asarray(centres, np.float64)
    count = max(0, min(int(count), len(c)))
    if count == 0:
        return []
    chosen = [int(np.argmin(np.linalg.norm(c - c.mean(axis=0), axis=1)))]
    nearest = np.linalg.norm(c - c[chosen[0]], axis=1)
    while len(chosen) < count:
        i = int(np.argmax(nearest))
        chosen.append(i)
        nearest = np.minimum(nearest, np.linalg.norm(c - c[i], axis=1))
    return chosen


def neighbour_block(centres: np.ndarray, target: int, size: int) -> list[int]:
    """The ``target`` view and its ``size - 1`` nearest views (by camera centre): a hole cut into the capture."""
    d = np.linalg.norm(np.asarray(centres, np.float64) - np.asarray(centres, np.float64)[target], axis=1)
    return [int(i) for i in np.argsort(d, kind="stable")[: max(1, int(size))]]


@dataclass
class BlockRendering:
    """One held-out view rendered from the MPIs of the views outside its block."""

    view: int  # index into scene.views
    block_size: int  # how many views the block held out (the view included)
    distance: float  # from the view's camera centre to the nearest camera left in, scene units
    render: np.ndarray  # RGB uint8 at the scoring size


def block_holdout_renderings(
    scene: Scene,
    targets: list[int],
    block_sizes: tuple[int, ...],
    planes: int,
    width: int,
    cache_dir,
    device=None,
    progress: Callable[[str], None] | None = None,
) -> list[BlockRendering]:
    """Renderings of views from further and further away: for each target and block size ``b``, the target and its
    ``b - 1`` nearest views are held out, MPIs are built from the rest, and every held-out view is rendered. A view
    deep inside a large block is rendered from cameras two or three spacings away (and, at the capture's edge, by
    extrapolation), which a k-fold leave-out never does; pairing each rendering with its own photo measures how the
    renderer's output changes with distance on a real capture, where no candidate has a true image."""
    say = progress or (lambda msg: print(msg, file=sys.stderr))
    n = len(scene.views)
    centres = scene.centers
    out: list[BlockRendering] = []
    jobs = [(t, b) for b in block_sizes for t in targets]
    for j, (target, size) in enumerate(jobs):
        held = neighbour_block(centres, target, size)
        basis = [i for i in range(n) if i not in set(held)]
        if len(basis) < 2:
            raise ValueError(f"a block of {size} views leaves {len(basis)} of {n}: at least 2 must stay in")
        say(f"block {j + 1}/{len(jobs)}: view {target} and {size - 1} neighbours held out ...")
        rgb, _ = render_without(scene, basis, held, planes, width, Path(cache_dir) / f"b{j}", device)
        left = centres[basis]
        for k, i in enumerate(held):
            distance = float(np.linalg.norm(left - centres[i], axis=1).min())
            out.append(BlockRendering(i, int(size), distance, rgb[k]))
    return out
