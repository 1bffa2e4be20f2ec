"""Score-stability benchmark: does a score agree with itself under changes that do not change a photo's merit?

Each photo (at its own, full resolution) is perturbed: shifted right by 0.5, 1 and 2 px (``cv2.warpAffine``, bilinear,
``BORDER_REFLECT``), re-encoded as JPEG quality 90, and downscaled to 95% (INTER_AREA). The original and every perturbed
image are then resized to the recommender's scoring width (256 px, height by aspect, INTER_AREA), exactly as the
recommender resizes photos, and scored with

* ``viewpoint``: the viewpoint objective's image term (``ViewpointObjective.image_scores(...).mean``), and
* ``photo``: the photo score (the full scorer's ``overall``, quality terms and attributes included).

For each score and perturbation it prints the Spearman across the photos of original vs perturbed, the mean absolute
change, and that change over the spread (std) of the originals. Targets (issue #13, for the viewpoint objective):
Spearman >= 0.9 for every perturbation and mean change <= 1/4 of the spread.

    python -m benchmarks.score_stability --scene ../shared/data/scenes/flower --images images_8
    python -m benchmarks.score_stability --scene path/to/photos        # a plain folder of images (or a scene.json one)

Prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from server.pipeline.config import default_of

TARGETS = {"spearman_min": 0.9, "change_over_spread_max": 0.25}
SHIFTS = (0.5, 1.0, 2.0)
JPEG_QUALITY = 90
RESIZE_FACTOR = 0.95


# ---------------------------------------------------------------- perturbations (RGB uint8 in, RGB uint8 out)


def shift(rgb: np.ndarray, dx: float, dy: float = 0.0) -> np.ndarray:
    """``rgb`` moved by (dx, dy) pixels (content moves right / down), bilinear, reflected borders."""
    h, w = rgb.shape[:2]
    m = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
    return cv2.warpAffine(rgb, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """``rgb`` encoded as JPEG at ``quality`` and decoded again."""
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    decoded = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if decoded is None:
        raise RuntimeError("JPEG decoding failed")
    return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)


def rescale(rgb: np.ndarray, factor: float = RESIZE_FACTOR) -> np.ndarray:
    """``rgb`` resized by ``factor`` (anti-aliased INTER_AREA when shrinking)."""
    h, w = rgb.shape[:2]
    size = (max(1, int(round(w * factor))), max(1, int(round(h * factor))))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)


def _key(value: float) -> str:
    return f"{value:g}"


PERTURBATIONS: dict[str, Callable] = {
    **{f"shift_{_key(s)}": functools.partial(shift, dx=s) for s in SHIFTS},
    f"jpeg_q{JPEG_QUALITY}": jpeg,
    f"resize_{_key(RESIZE_FACTOR)}": rescale,
}


# ---------------------------------------------------------------- inputs


def load_photos(path: str | Path, images: str | None = None) -> tuple[list[str], list[np.ndarray]]:
    """(names, RGB images) of a scene folder (scene.json), a capture (LLFF, COLMAP, transforms.json) or a plain folder
    of images (``path/images`` when given, else ``path``; falls back to ``path/images``)."""
    from server.errors import SceneError
    from server.pipeline.importers import detect_format, read_capture
    from server.pipeline.importers.common import list_images
    from server.pipeline.scene import load_rgb, read_scene

    path = Path(path)
    if (path / "scene.json").is_file() or (path.is_file() and path.suffix == ".json" and path.name == "scene.json"):
        scene = read_scene(path)
        return [v.name for v in scene.views], scene.load_images()
    try:
        fmt = detect_format(path)
    except SceneError:
        fmt = None
    if fmt is not None:
        scene = read_capture(path, fmt, images)
        return [v.name for v in scene.views], scene.load_images()
    folder = path / images if images else path
    files = list_images(folder)
    if not files and not images and (path / "images").is_dir():
        files = list_images(path / "images")
    if not files:
        raise SceneError(f"no images found in {folder}")
    return [f.name for f in files], [load_rgb(f) for f in files]


def to_scoring_width(rgb: np.ndarray, width: int) -> np.ndarray:
    """``rgb`` at the scoring width, height by its own aspect, resized as the recommender resizes photos."""
    from benchmarks.holdout import scoring_size, to_scoring

    return to_scoring(rgb, scoring_size(rgb.shape[1], rgb.shape[0], width))


# ---------------------------------------------------------------- statistics


def spearman(a, b) -> float | None:
    from scipy.stats import spearmanr

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    return float(spearmanr(a, b)[0])


def distance_bins(distance, values, edges, name: str = "mean") -> dict:
    """``values`` binned by ``distance`` over ``edges`` (the last may be inf): per non-empty bin ``n``, the mean (as
    ``name``) and ``std``, keyed "lo-hi" (or ">=lo"), rounded to 5 places. Shared by the benchmarks that ask whether
    a rendering's error follows its distance to the photos."""
    d, v = np.asarray(distance, np.float64), np.asarray(values, np.float64)
    bins = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (d >= lo) & (d < hi)
        if m.any():
            key = f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">={lo:g}"
            bins[key] = {"n": int(m.sum()), name: round(float(v[m].mean()), 5), "std": round(float(v[m].std()), 5)}
    return bins


def _round(x, nd=6):
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def stability(original: np.ndarray, perturbed: dict[str, np.ndarray]) -> dict:
    """Spread of the originals and, per perturbation, Spearman / mean |change| / change over spread."""
    spread = float(np.std(original))
    out: dict = {"spread": _round(spread), "mean": _round(float(np.mean(original)))}
    for name, values in perturbed.items():
        change = float(np.mean(np.abs(np.asarray(values) - original)))
        out[name] = {
            "spearman": _round(spearman(original, values), 4),
            "mean_abs_change": _round(change),
            "change_over_spread": _round(change / spread if spread > 0 else float("inf"), 4),
        }
    return out


def meets(stats: dict, names) -> bool:
    return all(
        stats[n]["spearman"] is not None
        and stats[n]["spearman"] >= TARGETS["spearman_min"]
        and stats[n]["change_over_spread"] is not None
        and stats[n]["change_over_spread"] <= TARGETS["change_over_spread_max"]
        for n in names
    )


def worst(stats: dict, names) -> dict:
    sp = [stats[n]["spearman"] for n in names]
    cs = [stats[n]["change_over_spread"] for n in names]
    return {
        "spearman_min": None if any(s is None for s in sp) else min(sp),
        "change_over_spread_max": None if any(c is None for c in cs) else max(cs),
    }


# ---------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.score_stability",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--scene",
        required=True,
        help="a scene folder (scene.json), a capture (LLFF, COLMAP, transforms.json) or a folder of images",
    )
    ap.add_argument("--images", default=None, help="image folder of the capture, e.g. images_8")
    ap.add_argument(
        "--scoring-width",
        type=int,
        default=default_of("scoring.width"),
        help="width the images are scored at (the recommender's)",
    )
    ap.add_argument("--aesthetic-model", default=None, help="plug-in ONNX model (default: the bundled one)")
    args = ap.parse_args(argv)

    from tqdm import tqdm

    from server.pipeline.aesthetics import load_scorer
    from server.pipeline.aesthetics.viewpoint import ViewpointConfig, ViewpointObjective

    t0 = time.perf_counter()
    names, photos = load_photos(args.scene, args.images)
    print(f"{len(photos)} photos from {args.scene}; scoring at {args.scoring_width} px wide", file=sys.stderr)
    scorer = load_scorer(args.aesthetic_model)
    objective = ViewpointObjective(scorer.model, ViewpointConfig())

    variants: dict[str, Callable] = {"original": lambda im: im, **PERTURBATIONS}
    small: dict[str, list] = {name: [] for name in variants}
    for rgb in tqdm(photos, desc="perturb", file=sys.stderr):
        for name, fn in variants.items():
            small[name].append(to_scoring_width(fn(rgb), args.scoring_width))
    viewpoint, photo = {}, {}
    for name in tqdm(list(variants), desc="score", file=sys.stderr):
        viewpoint[name] = objective.image_scores(small[name]).mean
        photo[name] = np.array([a.overall for a in scorer.score(small[name])], np.float64)

    perturbations = list(PERTURBATIONS)
    vp = stability(viewpoint["original"], {n: viewpoint[n] for n in perturbations})
    ph = stability(photo["original"], {n: photo[n] for n in perturbations})
    result = {
        "n": len(photos),
        "scene": str(args.scene),
        "images": args.images,
        "scoring_width": args.scoring_width,
        "perturbations": perturbations,
        "viewpoint": vp,
        "photo": ph,
        "viewpoint_worst": worst(vp, perturbations),
        "photo_worst": worst(ph, perturbations),
        "targets": dict(TARGETS),
        "viewpoint_meets_targets": meets(vp, perturbations),
        "photo_meets_targets": meets(ph, perturbations),
        "objective": objective.name,
        "scorer": str(getattr(scorer, "name", "")),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
