"""Render-bias benchmark: does the viewpoint objective see how an image was made, and does the search rank distance?

1. Leave-out over every view, as k folds (``benchmarks.holdout``): fold k holds out the views i with ``i % folds == k``,
   builds MPIs from the rest, and renders the held-out poses with the reference camera at the scoring width, so every
   view gets one rendering that never saw its photo. Each photo (resized to the scoring size as the recommender does)
   and its rendering are scored with the viewpoint objective's image term and with the photo score (the full scorer's
   ``overall``). The viewpoint objective's subject term depends only on the pose, which a photo and its rendering
   share, so it cancels in the gap and is left out here. Printed: ``mean_gap`` (photo minus rendering, viewpoint
   objective), ``spearman_photo_vs_render`` (viewpoint objective, across the views), the same two for the photo score
   (``photo_score_mean_gap``, ``photo_score_spearman``), the photos' spread (std) under each score, and the held-out
   PSNR at the scoring size as context.
2. ``run_recommendation`` on the scene, cold (fresh temporary cache): over result.json's valid candidates that are not
   captured poses (``kind != "basis"``), ``distance_spearman`` = Spearman of their ``overall`` (the decision's
   objective) against the distance of their camera centre (``C = -R^T t``) to the nearest captured camera centre.
   A search that ranks rendering sharpness gives a strongly negative value. As context, when the candidates carry
   their ``subject_term``: the same Spearman for the image term alone (``overall - subject_term``,
   ``distance_spearman_image_term``) and over the candidates that do not cut the subject (``distance_spearman_uncut``),
   so a cut penalty that grows with distance is told apart from a render bias; and per k in 1, 1.5, 2 the Spearman
   over the candidates within k capture spacings of a capture (``distance_spearman_within_spacings``), which shows
   whether the correlation comes from extrapolated renderings far outside the capture. And, to tell the renderer's
   fall with distance from the scene's (candidates far from every capture are also far from the capture's centre,
   and the photos themselves may be better framed there): ``distance_spearman_gap`` (each candidate's score minus
   the score of the rendering at its nearest captured pose, against distance; within the capture's extent a
   renderer that loses with distance makes it fall, the scene does not), ``centre_spearman`` (against the distance
   from the captures' centroid), and from part 1, ``photo_centre_spearman`` / ``render_centre_spearman`` (the
   photos' and their renderings' viewpoint objective against their distance from the centroid).

3. How the renderer's output changes with distance on the real capture (``gap_by_distance``): the k-fold leave-out
   renders every view from cameras about one spacing away; here, for ``--block-targets`` views spread over the capture
   and each ``--block-sizes`` b, the view and its b - 1 nearest views are held out, so the views inside the hole are
   rendered from two or three spacings away (by extrapolation at the capture's edge). Each rendering's gap (its photo's
   viewpoint objective minus its own) is set against its distance to the nearest camera left in, in capture spacings:
   per distance bin, the Spearman over all renderings, and ``slope_per_spacing``, the change of the gap per spacing
   within the same view (each view's own photo is the reference, so the scene's composition cancels), with a 90 %
   bootstrap interval over the views. A renderer that loses with distance gives a positive slope; with it the
   candidates' ``distance_spearman`` is re-computed with that loss added back (``distance_spearman_render_corrected``)
   to show how much of the fall the renderer explains.

Targets (issue #13): ``|mean_gap| <= 0.01``, ``spearman_photo_vs_render >= 0.8``, ``|distance_spearman| <= 0.15``.

    python -m benchmarks.render_bias --scene ../shared/data/scenes/flower --images images_8 [--folds 8] [--planes 32]
        [--block-targets 8] [--block-sizes 4,9]

Prints one JSON object on stdout; progress goes to stderr. Nothing is written beside the scene (MPIs and the
recommendation go to temporary folders).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from server.pipeline.config import default_of

SPACINGS = (1.0, 1.5, 2.0)  # distance_spearman_within_spacings: candidates within k capture spacings
TARGETS = {"abs_mean_gap_max": 0.01, "spearman_min": 0.8, "abs_distance_spearman_max": 0.15}


def camera_centers(cam_from_world) -> np.ndarray:
    """Camera centres ``-R^T t`` of (N, 3, 4) (or 3x4) ``cam_from_world`` matrices, (N, 3)."""
    m = np.asarray(cam_from_world, np.float64).reshape(-1, 3, 4)
    R, t = m[:, :, :3], m[:, :, 3]
    return -np.einsum("nji,nj->ni", R, t)


def nearest_distance(centers: np.ndarray, captured: np.ndarray) -> np.ndarray:
    """Distance of each centre (N, 3) to the nearest captured centre (M, 3)."""
    d = np.linalg.norm(centers[:, None, :] - captured[None, :, :], axis=-1)
    return d.min(axis=1)


def distance_spearman(candidates: list[dict], captured_centers: np.ndarray) -> dict:
    """Spearman of the valid, non-basis candidates' ``overall`` against their distance to the nearest capture."""
    from benchmarks.score_stability import spearman
    from server.pipeline.aesthetics.viewpoint import ViewpointConfig

    use = [c for c in candidates if c.get("valid") and c.get("kind") != "basis" and c.get("overall") is not None]
    if len(use) < 3:
        return {"distance_spearman": None, "distance_candidates": len(use)}
    overall = np.array([float(c["overall"]) for c in use])
    dist = nearest_distance(camera_centers([c["cam_from_world"] for c in use]), captured_centers)
    rho = spearman(overall, dist)
    out: dict = {
        "distance_spearman": None if rho is None else round(rho, 4),
        "distance_candidates": len(use),
        "distance_median": round(float(np.median(dist)), 6),
    }
    # where the correlation comes from: the same Spearman over the candidates within k capture spacings (the median
    # distance between neighbouring captured cameras) of a capture; context only, the target is on all candidates
    if len(captured_centers) > 1:
        gaps = np.linalg.norm(captured_centers[:, None] - captured_centers[None], axis=-1)
        spacing = float(np.median(np.sort(gaps, axis=1)[:, 1]))
        within = {}
        for k in SPACINGS:
            near = dist <= k * spacing
            rho_k = spearman(overall[near], dist[near]) if near.sum() >= 10 else None
            within[f"{k:g}"] = {"candidates": int(near.sum()), "spearman": None if rho_k is None else round(rho_k, 4)}
        out.update({"capture_spacing": round(spacing, 6), "distance_spearman_within_spacings": within})
    out.update(_position_controls(candidates, use, overall, dist, captured_centers))
    if all(c.get("subject_term") is not None for c in use):  # context: the image term alone, and uncut candidates
        term = np.array([float(c["subject_term"]) for c in use])
        image = spearman(overall - term, dist)
        cut = term < -0.5 * ViewpointConfig().cut_penalty  # the placement part is a few hundredths at most
        whole = spearman(overall[~cut], dist[~cut]) if (~cut).sum() >= 3 else None
        out.update(
            {
                "distance_spearman_image_term": None if image is None else round(image, 4),
                "distance_spearman_uncut": None if whole is None else round(whole, 4),
                "distance_candidates_cut": int(cut.sum()),
            }
        )
    return out


def render_corrected_spearman(candidates: list[dict], captured_centers, slope: float, spacing: float):
    """``distance_spearman`` with the renderer's measured loss added back: each candidate's ``overall`` plus
    ``slope`` per capture spacing of its distance to the nearest capture (what gap_by_distance says the renderer
    took)."""
    from benchmarks.score_stability import spearman

    use = [c for c in candidates if c.get("valid") and c.get("kind") != "basis" and c.get("overall") is not None]
    if len(use) < 3 or spacing <= 0:
        return None
    overall = np.array([float(c["overall"]) for c in use])
    dist = nearest_distance(camera_centers([c["cam_from_world"] for c in use]), captured_centers)
    return _r(spearman(overall + float(slope) * dist / spacing, dist))


def _position_controls(candidates, use, overall, dist, captured_centers) -> dict:
    """Is the fall with distance the renderer's, or the scene's? Candidates far from every capture are also far from
    the capture's centre, and a scene's photos may themselves be better framed near its centre. Printed:
    ``distance_spearman_gap``, the Spearman against distance of each candidate's score minus the score of the
    rendering at its nearest captured pose (what moving away from that capture gained or lost: a renderer that loses
    sharpness with distance makes it fall); ``centre_spearman``, the candidates' scores against their distance from
    the centroid of the captured cameras. The photos' own version of ``centre_spearman`` (no
    rendering at all) is ``photo_centre_spearman`` in main."""
    from benchmarks.score_stability import spearman

    out: dict = {}
    centres = camera_centers([c["cam_from_world"] for c in use])
    from_centre = np.linalg.norm(centres - captured_centers.mean(axis=0), axis=1)
    out["centre_spearman"] = _r(spearman(overall, from_centre))
    basis = [c for c in candidates if c.get("kind") == "basis" and c.get("overall") is not None]
    if basis:
        basis_centres = camera_centers([c["cam_from_world"] for c in basis])
        basis_overall = np.array([float(c["overall"]) for c in basis])
        nearest = np.linalg.norm(centres[:, None] - basis_centres[None], axis=-1).argmin(axis=1)
        gain = overall - basis_overall[nearest]
        out["distance_spearman_gap"] = _r(spearman(gain, dist))
        out["gap_to_nearest_capture_mean"] = round(float(gain.mean()), 6)
    return out


def block_sizes(text: str) -> tuple[int, ...]:
    """``--block-sizes``: positive whole numbers, comma-separated."""
    try:
        sizes = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected positive whole numbers separated by commas, e.g. 4,9; got {text!r}")
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.render_bias",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--scene", required=True, help="a scene folder (scene.json) or a capture (LLFF, COLMAP, ...)")
    ap.add_argument("--images", default=None, help="image folder of the capture, e.g. images_8")
    ap.add_argument("--folds", type=int, default=8, help="leave-out folds: fold k holds out views i %% FOLDS == k")
    ap.add_argument("--planes", type=int, default=default_of("mpi.planes"))
    ap.add_argument("--scoring-width", type=int, default=default_of("scoring.width"))
    ap.add_argument("--device", choices=("cpu", "cuda"), default=None)
    ap.add_argument("--aesthetic-model", default=None, help="plug-in ONNX model (default: the bundled one)")
    ap.add_argument("--no-recommend", action="store_true", help="skip the recommendation (no distance_spearman)")
    ap.add_argument("--block-targets", type=int, default=8, help="views the block leave-out is centred on (0: skip)")
    ap.add_argument(
        "--block-sizes",
        type=block_sizes,
        default=(4, 9),
        help="views each block holds out, comma-separated (default 4,9), for gap_by_distance",
    )
    args = ap.parse_args(argv)

    from benchmarks.holdout import holdout_renderings
    from benchmarks.score_stability import spearman
    from server.pipeline.aesthetics import load_scorer
    from server.pipeline.aesthetics.viewpoint import ViewpointConfig, ViewpointObjective
    from server.pipeline.image_metrics import psnr
    from server.pipeline.inputs import load_input

    t0 = time.perf_counter()
    tmp = tempfile.TemporaryDirectory(prefix="vantage-render-bias-")
    work = Path(tmp.name)
    os.environ.setdefault("VANTAGE_CACHE_DIR", str(work / "user-cache"))
    try:
        scene, how = load_input(Path(args.scene), images=args.images, cache_dir=work / "load-cache", show_progress=True)
        if args.block_targets > 0 and max(args.block_sizes) > len(scene.views) - 2:
            ap.error(f"--block-sizes {max(args.block_sizes)} leaves fewer than 2 of the {len(scene.views)} views in")
        print(
            f"{len(scene.views)} views ({how}); leave-out in {args.folds} folds, {args.planes} planes ...",
            file=sys.stderr,
        )
        photos, renders, poses, coverage = holdout_renderings(
            scene,
            args.folds,
            args.planes,
            args.scoring_width,
            work / "holdout-mpi",
            device=args.device,
            with_coverage=True,
        )
        holdout_seconds = time.perf_counter() - t0
        print("scoring photos and renderings ...", file=sys.stderr)
        scorer = load_scorer(args.aesthetic_model)
        objective = ViewpointObjective(scorer.model, ViewpointConfig())
        vp_photo = objective.image_scores(photos).mean
        vp_render = objective.image_scores(renders).mean
        ps_photo = np.array([a.overall for a in scorer.score(photos)], np.float64)
        ps_render = np.array([a.overall for a in scorer.score(renders)], np.float64)
        psnrs = [psnr(r, p) for r, p in zip(renders, photos)]
        gap, ps_gap = vp_photo - vp_render, ps_photo - ps_render
        vp_spread = float(np.std(vp_photo))
        ps_spread = float(np.std(ps_photo))
        result = {
            "n": len(photos),
            "scene": str(args.scene),
            "images": args.images,
            "folds": args.folds,
            "planes": args.planes,
            "scoring_width": args.scoring_width,
            "mean_gap": round(float(gap.mean()), 6),
            "spearman_photo_vs_render": _r(spearman(vp_photo, vp_render)),
            "spread": round(vp_spread, 6),
            "gap_over_spread": round(float(gap.mean()) / vp_spread, 4) if vp_spread > 0 else None,
            "renders_below_photo": int((gap > 0).sum()),
            "photo_score_mean_gap": round(float(ps_gap.mean()), 6),
            "photo_score_spearman": _r(spearman(ps_photo, ps_render)),
            "photo_score_spread": round(ps_spread, 6),
            "photo_score_renders_below_photo": int((ps_gap > 0).sum()),
            # the photos themselves (no rendering): does the objective prefer the capture's central views?
            "photo_centre_spearman": _r(spearman(vp_photo, _from_centroid(poses))),
            "render_centre_spearman": _r(spearman(vp_render, _from_centroid(poses))),
            "holdout_psnr_mean": round(float(np.mean(psnrs)), 3),
            "holdout_coverage_mean": round(float(np.mean(coverage)), 4),
            "holdout_seconds": round(holdout_seconds, 2),
        }
        gap_part = None
        if args.block_targets > 0:
            gap_part = _gap_by_distance(args, work, scene, objective, vp_photo, vp_render, poses)
            result["gap_by_distance"] = gap_part
        if args.no_recommend:
            result.update({"distance_spearman": None, "distance_note": "skipped (--no-recommend)"})
        else:
            result.update(_distance(args, work, scene, gap_part))
        ok_gap = abs(result["mean_gap"]) <= TARGETS["abs_mean_gap_max"]
        ok_sp = (
            result["spearman_photo_vs_render"] is not None
            and result["spearman_photo_vs_render"] >= TARGETS["spearman_min"]
        )
        ds = result.get("distance_spearman")
        ok_dist = None if ds is None else abs(ds) <= TARGETS["abs_distance_spearman_max"]
        result.update(
            {
                "targets": dict(TARGETS),
                "meets": {"abs_mean_gap": ok_gap, "spearman": ok_sp, "abs_distance_spearman": ok_dist},
                "viewpoint_meets_targets": bool(ok_gap and ok_sp and ok_dist) if ok_dist is not None else None,
                "objective": objective.name,
                "scorer": str(getattr(scorer, "name", "")),
                "seconds": round(time.perf_counter() - t0, 2),
            }
        )
    finally:
        tmp.cleanup()
    print(json.dumps(result))
    return 0


def _from_centroid(cam_from_world) -> np.ndarray:
    centres = camera_centers(cam_from_world)
    return np.linalg.norm(centres - centres.mean(axis=0), axis=1)


def _r(x, nd=4):
    return None if x is None else round(float(x), nd)


GAP_BINS = (0.0, 1.25, 1.75, 2.5, np.inf)  # capture spacings, for gap_by_distance


def gap_statistics(view: np.ndarray, distance: np.ndarray, gap: np.ndarray, seed: int = 0) -> dict:
    """How renderings' gaps (photo minus rendering, one per rendering) follow their distance (capture spacings):
    mean per bin, the Spearman over all, and the within-view slope (gap per spacing after removing each view's own
    mean gap and mean distance, least squares) with a 90 % bootstrap interval over the views (``seed`` fixed)."""
    from benchmarks.score_stability import distance_bins, spearman

    view, d, g = np.asarray(view), np.asarray(distance, np.float64), np.asarray(gap, np.float64)
    bins = distance_bins(d, g, GAP_BINS, name="mean_gap")
    views = np.unique(view)

    def slope(chosen) -> float | None:
        dd, gg = [], []
        for v in chosen:
            m = view == v
            if m.sum() >= 2:
                dd.append(d[m] - d[m].mean())
                gg.append(g[m] - g[m].mean())
        if not dd:
            return None
        x, y = np.concatenate(dd), np.concatenate(gg)
        return float((x * y).sum() / (x * x).sum()) if (x * x).sum() > 0 else None

    s = slope(views)
    rng = np.random.default_rng(seed)
    boot = [b for b in (slope(rng.choice(views, len(views))) for _ in range(500)) if b is not None]
    interval = [round(float(np.percentile(boot, q)), 5) for q in (5, 95)] if boot else None
    return {
        "renderings": int(len(g)),
        "bins": bins,
        "spearman": _r(spearman(g, d)),
        "slope_per_spacing": None if s is None else round(s, 5),
        "slope_interval_90": interval,
    }


def _gap_by_distance(args, work: Path, scene, objective, vp_photo, vp_render, poses) -> dict:
    """Part 3: block leave-outs, each rendering's gap against its distance to the cameras left in."""
    from benchmarks.holdout import block_holdout_renderings, fold_split, spread_targets
    from server.pipeline.geometry import mean_camera_spacing

    t = time.perf_counter()
    centres = scene.centers
    spacing = mean_camera_spacing(centres)
    sizes = tuple(args.block_sizes)
    targets = spread_targets(centres, args.block_targets)
    blocks = block_holdout_renderings(
        scene, targets, sizes, args.planes, args.scoring_width, work / "block-mpi", device=args.device
    )
    view = [b.view for b in blocks]
    distance = [b.distance for b in blocks]
    gap = list(vp_photo[view] - objective.image_scores([b.render for b in blocks]).mean)
    # the k-fold renderings of part 1 are the nearest level: each view, from the cameras outside its fold
    n = len(scene.views)
    for i in range(n):
        _, basis = fold_split(n, args.folds, i % args.folds)
        view.append(i)
        distance.append(float(np.linalg.norm(centres[basis] - centres[i], axis=1).min()))
        gap.append(float(vp_photo[i] - vp_render[i]))
    out = gap_statistics(np.array(view), np.array(distance) / spacing, np.array(gap))
    out.update(
        {
            "block_targets": targets,
            "block_sizes": list(sizes),
            "capture_spacing": round(spacing, 6),
            "seconds": round(time.perf_counter() - t, 2),
        }
    )
    return out


def _distance(args, work: Path, scene, gap_part: dict | None = None) -> dict:
    """Run the recommendation cold and measure how its candidates' scores follow distance to the captures."""
    from server.pipeline.recommend import run_recommendation

    print("recommendation (cold) ...", file=sys.stderr)
    t = time.perf_counter()
    out = work / "out"
    try:
        run_recommendation(
            Path(args.scene),
            out,
            images=args.images,
            device=args.device,
            aesthetic_model=args.aesthetic_model,
            scoring_width=args.scoring_width,
            planes=args.planes,
            cache_dir=work / "cache",
            show_progress=True,
        )
        doc = json.loads((out / "result.json").read_text())
    except Exception as exc:  # noqa: BLE001 - the rest of the benchmark stands on its own
        print(f"recommendation failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return {"distance_spearman": None, "distance_note": f"recommendation failed: {type(exc).__name__}: {exc}"}
    cands = doc.get("candidates", [])
    res = distance_spearman(cands, scene.centers)
    if gap_part and gap_part.get("slope_per_spacing") is not None:
        res["distance_spearman_render_corrected"] = render_corrected_spearman(
            cands, scene.centers, gap_part["slope_per_spacing"], gap_part["capture_spacing"]
        )
    res.update(
        {
            "candidates_basis": sum(1 for c in cands if c.get("kind") == "basis"),
            "candidates_with_kind": sum(1 for c in cands if "kind" in c),
            "decision": doc.get("decision"),
            "recommend_seconds": round(time.perf_counter() - t, 2),
        }
    )
    return res


if __name__ == "__main__":
    sys.exit(main())
