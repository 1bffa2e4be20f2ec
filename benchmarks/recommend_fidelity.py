"""Recommendation fidelity: on synthetic scenes an exact renderer gives the true objective at every candidate.

    python -m benchmarks.recommend_fidelity --seeds 0,1,2,3,4

For each seed: the synthetic scene (as ``vantage demo`` makes it, basis views shifted per seed so the captured poses
sit differently around the optimum), the full recommendation (MPIs, candidates, the viewpoint objective, jitter,
decision), then every valid rendered candidate again with the exact renderer, scored the same way (image term on the
exact rendering + the same subject term). It prints one JSON object: per seed the Spearman of rendered vs true
objective, ``regret`` (the true best minus the true score of the pick: the recommended move, or the kept photo's
pose), whether the decision is right (a move whose true score is within ``--tolerance`` of the true best, or
keep_photo when no move's true gain over the best captured pose exceeds it), and the jitter-to-spread ratio (the
finalists' mean std over sub-pixel shifts of the rendering, over the spread of the true objective across candidates;
the std with the second resolution included, and that resolution's common offset, are printed beside it); then the
worst of each, and ``render_error_by_distance``: the novel candidates' rendered minus true objective, binned by their
distance to the nearest capture in capture spacings (does the renderer lose more far from the photos?).
Seed 4 is made so that the capture already holds the best view: a first pass finds the true best
candidate of a capture with that seed (with the exact renderer), a local pattern search with the exact renderer
climbs from there to a local optimum of the true objective, and the capture is taken again as a small 5x5 grid of
cameras with that pose's orientation, centred on it; this is repeated (at most 3 times) while the truth still finds a
move that gains more than the tolerance. keep_photo (or a move within the tolerance) is then the right answer.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from server.pipeline.config import default_of

TARGETS = {"spearman_min": 0.95, "regret_max": 0.005, "decisions_right": "all", "jitter_over_spread_max": 0.25}


KEEP_SEED, KEEP_GRID, KEEP_STEP_M, KEEP_PASSES = 4, 5, 0.05, 3


def capture_offset(seed: int, side_m: float) -> np.ndarray:
    """Where seed ``seed`` centres its capture grid (metres, x right / y down): seed 0 at the origin (the demo),
    the others moved by up to a third of the grid's side, so the optimum falls inside, at the edge of or outside
    the captured grid."""
    if seed in (0, KEEP_SEED):
        return np.zeros(3)
    rng = np.random.default_rng(1000 + seed)
    return np.array([*rng.uniform(-side_m / 3, side_m / 3, 2), 0.0])


def make_seed_scene(folder: Path, seed: int, n_views: int, width: int, side_m: float = 0.8, cam_from_worlds=None):
    """The synthetic scene of ``seed`` with its capture grid centred at :func:`capture_offset` (or given poses)."""
    from server.pipeline import synthetic

    offset = capture_offset(seed, side_m)
    synthetic.make_scene(
        folder,
        seed=seed,
        n_views=n_views,
        width=width,
        height=int(round(width * 3 / 4)),
        side_m=side_m,
        capture_center=offset,
        cam_from_worlds=cam_from_worlds,
    )
    return synthetic.make_world(seed), offset


def true_objective(
    world, objective, K: np.ndarray, width: int, height: int, poses: np.ndarray, terms: np.ndarray
) -> np.ndarray:
    """The objective on exact renderings (2x2 supersampled, as the basis photos were made)."""
    images = [world.render(K, p, width, height, supersample=2)[0] for p in poses]
    return objective.image_scores(images).mean + terms


def capture_around(cam_from_world: np.ndarray, n: int = KEEP_GRID, step: float = KEEP_STEP_M) -> list[np.ndarray]:
    """An n x n grid of cameras with one orientation, spaced ``step`` along that camera's x and y, centred on it."""
    m = np.asarray(cam_from_world, dtype=np.float64)[:3]
    out = []
    for j in range(n):
        for i in range(n):
            d = np.array([(i - (n - 1) / 2) * step, (j - (n - 1) / 2) * step, 0.0])  # in the camera's frame
            p = m.copy()
            p[:, 3] = m[:, 3] - d  # the centre moves by R^T d in the world
            out.append(p)
    return out


def climb_truth(
    world,
    objective,
    K: np.ndarray,
    width: int,
    height: int,
    start: np.ndarray,
    subject_term,
    step_m: float = 0.04,
    step_deg: float = 2.0,
    rounds: int = 5,
) -> np.ndarray:
    """A local pattern search of the true objective (exact renderer) from ``start``: moves along the camera's x and y
    and turns in yaw and pitch, halving the steps where nothing improves."""
    from server.pipeline.candidates import turned

    def value(poses):
        poses = np.stack(poses)
        return true_objective(world, objective, K, width, height, poses, subject_term(poses))

    pose, best = np.asarray(start, dtype=np.float64)[:3], float(value([start])[0])
    for _ in range(rounds):
        tries = []
        for axis in (0, 1):
            for sign in (1, -1):
                p = pose.copy()
                p[axis, 3] -= sign * step_m  # the centre moves along the camera's own axis
                tries.append(p)
        tries += [turned(pose, y, t) for y, t in ((step_deg, 0), (-step_deg, 0), (0, step_deg), (0, -step_deg))]
        v = value(tries)
        if v.max() > best:
            pose, best = tries[int(np.argmax(v))], float(v.max())
        else:
            step_m, step_deg = step_m / 2, step_deg / 2
    return pose


DISTANCE_BINS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, np.inf)  # capture spacings, for render_error_by_distance


def render_error_by_distance(distance_spacings: np.ndarray, error: np.ndarray) -> dict:
    """The renderer's error (rendered minus true objective) of novel candidates by their distance to the nearest
    capture in capture spacings: per bin ``n``, ``mean``, ``std``, and the Spearman of error against distance. A
    renderer that blurs more far from the photos shows a falling mean (render_bias's distance_spearman cannot tell
    that from a scene framed best near the captures; the truth here can)."""
    from benchmarks.score_stability import distance_bins

    d, e = np.asarray(distance_spacings, dtype=np.float64), np.asarray(error, dtype=np.float64)
    rho = float(spearmanr(e, d)[0]) if len(d) > 2 else float("nan")
    return {"bins": distance_bins(d, e, DISTANCE_BINS), "spearman": round(rho, 4)}


def run_seed(seed: int, work: Path, args, cam_from_worlds=None) -> dict:
    from server.pipeline.aesthetics import load_scorer
    from server.pipeline.aesthetics.viewpoint import ViewpointObjective
    from server.pipeline.geometry import camera_center, mean_camera_spacing, scale_intrinsics
    from server.pipeline.recommend import run_recommendation

    t0 = time.perf_counter()
    tag = f"{seed}" if cam_from_worlds is None else f"{seed}-keep"
    world, offset = make_seed_scene(
        work / f"scene-{tag}", seed, args.views, args.width, cam_from_worlds=cam_from_worlds
    )
    doc = run_recommendation(
        work / f"scene-{tag}",
        work / f"out-{tag}",
        scoring_width=args.scoring_width,
        cache_dir=work / f"cache-{tag}",
        show_progress=not args.quiet,
    )
    s = doc["summary"]
    sw, sh = s["scoring"]["width"], s["scoring"]["height"]
    K = scale_intrinsics(
        np.asarray(doc["best"]["K"], dtype=np.float64), sw / doc["best"]["width"], sh / doc["best"]["height"]
    )
    objective = ViewpointObjective(load_scorer().model)
    cands = [c for c in doc["candidates"] if c["valid"]]
    poses = np.array([c["cam_from_world"] for c in cands])
    rendered = np.array([c["overall"] for c in cands])
    terms = np.array([c.get("subject_term") or 0.0 for c in cands])
    truth = true_objective(world, objective, K, sw, sh, poses, terms)
    is_move = np.array([c["kind"] != "basis" for c in cands])
    pick = doc["target"]["cam_from_world"]
    j = int(np.argmin([np.abs(np.asarray(c["cam_from_world"]) - np.asarray(pick)).max() for c in cands]))
    true_best = float(truth.max())
    regret = true_best - float(truth[j])
    true_gain = float(truth[is_move].max() - truth[~is_move].max())
    right = (regret <= args.tolerance) if doc["decision"] == "move" else (true_gain <= args.tolerance)
    finalists = [t["viewpoint"]["samples"] for t in doc["top"]] + [doc["best_captured"]["viewpoint"]["samples"]]
    shifts = len(finalists[0]) - 1  # as rendered + the principal-point shifts; the last sample is the second resolution
    jitter = float(np.mean([np.std(f[:shifts], ddof=1) for f in finalists]))
    jitter_all = float(np.mean([np.std(f, ddof=1) for f in finalists]))
    resolution_offset = float(np.mean([f[-1] - np.mean(f[:shifts]) for f in finalists]))
    spread = float(truth.std())
    true_pick_rank = int((truth > truth[j]).sum()) + 1
    # does the ranking follow distance to the captures (render_bias's distance_spearman), and does the truth?
    captured = np.array([c["cam_from_world"] for c in doc["candidates"] if c["kind"] == "basis"])
    centers = camera_center(captured)
    dist = np.linalg.norm(camera_center(poses[is_move])[:, None] - centers[None], axis=-1).min(1)
    spacing = mean_camera_spacing(centers)  # (the synthetic captures are regular grids: every camera's step)
    dist_rendered = float(spearmanr(rendered[is_move], dist)[0]) if is_move.sum() > 2 else float("nan")
    dist_true = float(spearmanr(truth[is_move], dist)[0]) if is_move.sum() > 2 else float("nan")
    return {
        "seed": seed,
        "capture_offset_m": np.round(offset[:2], 3).tolist(),
        "candidates": len(cands),
        "spearman": round(float(spearmanr(rendered, truth)[0]), 4),
        "regret": round(regret, 5),
        "decision": doc["decision"],
        "gain": doc["best"]["gain"],
        "true_gain": round(true_gain, 5),
        "decision_right": bool(right),
        "true_rank_of_pick": true_pick_rank,
        "true_best_kind": cands[int(np.argmax(truth))]["kind"],
        "jitter": round(jitter, 5),
        "true_spread": round(spread, 5),
        "jitter_over_spread": round(jitter / spread, 4),
        "jitter_with_resolution": round(jitter_all, 5),
        "second_resolution_offset": round(resolution_offset, 5),
        "pick_distance_to_true_best": round(
            float(np.linalg.norm(camera_center(poses[j]) - camera_center(poses[int(np.argmax(truth))]))), 4
        ),
        "recommend_seconds": doc["summary"]["total_seconds"],
        "seconds": round(time.perf_counter() - t0, 1),
        "captured_views": doc["summary"]["views"],
        "beyond_reach": doc["summary"].get("beyond_reach"),
        "distance_spearman_rendered": round(dist_rendered, 4),
        "distance_spearman_true": round(dist_true, 4),
        "_errors": np.stack([dist / spacing, (rendered - truth)[is_move]], axis=1).tolist(),
        "_true_best_pose": poses[int(np.argmax(truth))].tolist(),
        "_climbed": climb_truth(
            world, objective, K, sw, sh, poses[int(np.argmax(truth))], subject_terms(doc, objective, K, sw, sh)
        ).tolist()
        if seed == KEEP_SEED
        else None,
    }


def subject_terms(doc: dict, objective, K: np.ndarray, width: int, height: int):
    """The subject term at any pose, from the subject the recommendation estimated (result.json's ``subject``)."""
    from server.pipeline.subject import Subject, fibonacci_sphere, frame_subject

    s = doc["subject"]
    c, r = np.asarray(s["center"], dtype=np.float64), float(s["radius"])
    subject = Subject(c, c + r * fibonacci_sphere(200), r, s["source"])
    return lambda poses: objective.subject_term(frame_subject(subject, K, width, height, poses))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.recommend_fidelity", description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated seeds (default 0,1,2,3,4)")
    parser.add_argument("--views", type=int, default=24, help="basis views per scene (default 24, as the demo)")
    parser.add_argument("--width", type=int, default=384, help="basis image width (default 384, as the demo)")
    parser.add_argument("--scoring-width", type=int, default=default_of("scoring.width"))
    parser.add_argument("--tolerance", type=float, default=0.005, help="what 'within the true best' means")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    if not seeds:
        parser.error("--seeds names no seed")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="vantage-fidelity-") as tmp:
        rows: list[dict] = []
        errors: list[list[float]] = []  # (distance in capture spacings, rendered minus true) of every novel candidate
        for seed in seeds:
            row = run_seed(seed, Path(tmp), args)
            passes: list = []
            while seed == KEEP_SEED and row["true_gain"] > args.tolerance and len(passes) < KEEP_PASSES:
                # the capture taken again around the climbed true best, until the truth says no move gains
                passes.append({k: row[k] for k in ("true_gain", "regret", "decision", "decision_right")})
                row = run_seed(seed, Path(tmp), args, cam_from_worlds=capture_around(np.array(row["_climbed"])))
            if passes:
                row["earlier_passes"] = passes
            row.pop("_true_best_pose")
            row.pop("_climbed")
            errors += row.pop("_errors")
            rows.append(row)
            print(json.dumps(rows[-1]), file=sys.stderr)
    worst = {
        "spearman_min": min(r["spearman"] for r in rows),
        "regret_max": max(r["regret"] for r in rows),
        "decisions_right": sum(r["decision_right"] for r in rows),
        "jitter_over_spread_max": max(r["jitter_over_spread"] for r in rows),
    }
    out = {
        "seeds": seeds,
        "per_seed": rows,
        **worst,
        "of": len(rows),
        "keep_photo_seeds_in_truth": [r["seed"] for r in rows if r["true_gain"] <= args.tolerance],
        "render_error_by_distance": render_error_by_distance(*np.asarray(errors).reshape(-1, 2).T),
        "targets": TARGETS,
        "meets_targets": bool(
            worst["spearman_min"] >= 0.95
            and worst["regret_max"] <= 0.005
            and worst["decisions_right"] == len(rows)
            and worst["jitter_over_spread_max"] <= 0.25
        ),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
