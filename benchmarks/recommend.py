"""Recommendation benchmark: the whole pipeline on a capture, cold (MPIs and poses rebuilt in a fresh cache).

    python -m benchmarks.recommend --scene /work/shared/data/scenes/flower --images images_8     # given poses
    python -m benchmarks.recommend --scene /work/shared/data/scenes/flower --images images_8 --from-photos
    python -m benchmarks.recommend --synthetic                                                   # the demo scene
    python -m benchmarks.recommend --scene /work/shared/data/scenes/fox --mpi-size 0             # full-res MPIs
    python -m benchmarks.recommend --sweep                                                       # the scaling table

Prints one JSON object on stdout (progress on stderr): total_seconds, cpu_seconds, peak_rss_mb, cache_mb (what the job
left in its cache), stage_seconds (poses, mpi, render, score, refine, report, decide), the cost model's estimate beside
them, candidates_rendered, valid_candidates, best_score / best_basis_score (photo scores), refine_gain, the decision
(move | keep_photo) with the gain of the best move over the best captured pose and its uncertainty (viewpoint
objective), the load average, and context.

``--sweep`` runs the synthetic scene at several megapixels per photo and numbers of photos (``--sweep-mp``,
``--sweep-photos``; by default each size at 20 photos and each count at 0.5 MP). Every scene is generated in a child
process and every run is a child process of its own, so each ``peak_rss_mb`` is the pipeline's alone; it prints
``{"sweep": [rows]}`` with the measured and the estimated seconds / memory / cache per row.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

from server.pipeline.config import default_of


def peak_rss_mb() -> float:
    """Peak resident memory of this process (and of any finished children), MB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(max(own, children) / 1024.0, 1)


def cpu_seconds() -> float:
    """CPU seconds (user + system) of this process and its finished children."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def folder_mb(path: Path) -> float:
    from server.pipeline.cache import folder_bytes

    return round(folder_bytes(path) / 2**20, 1) if Path(path).exists() else 0.0


SWEEP_MP = (0.2, 0.5, 2.0, 8.0)
SWEEP_PHOTOS = (20, 40, 80)


def _size_for(megapixels: float) -> tuple[int, int]:
    """A 4:3 image of about ``megapixels`` (width a multiple of 4)."""
    width = int(round((megapixels * 1e6 * 4 / 3) ** 0.5 / 4)) * 4
    return width, width * 3 // 4


def sweep(args) -> dict:
    """The scaling table: a child process makes each synthetic scene, another runs the benchmark on it."""
    import subprocess

    points = [(mp, SWEEP_PHOTOS[0]) for mp in args.sweep_mp] + [(0.5, n) for n in args.sweep_photos]
    points = list(dict.fromkeys(points))
    rows = []
    with tempfile.TemporaryDirectory(prefix="vantage-sweep-") as tmp:
        for mp, photos in points:
            width, height = _size_for(mp)
            scene = Path(tmp) / f"scene-{width}x{photos}"
            code = (
                "import sys; from server.pipeline.synthetic import make_scene; "
                f"make_scene(sys.argv[1], n_views={photos}, width={width}, height={height}, supersample=1)"
            )
            print(f"sweep: making {photos} photos at {width}x{height} ...", file=sys.stderr)
            subprocess.run([sys.executable, "-c", code, str(scene)], check=True)
            cmd = [sys.executable, "-m", "benchmarks.recommend", "--scene", str(scene)]
            if args.mpi_size is not None:
                cmd += ["--mpi-size", str(args.mpi_size)]
            print(f"sweep: running {' '.join(cmd[1:])}", file=sys.stderr)
            proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
            if proc.returncode != 0:  # one failed point does not lose the others
                rows.append({"photos": photos, "size": [width, height], "error": f"exit code {proc.returncode}"})
                continue
            doc = json.loads(proc.stdout.strip().splitlines()[-1])
            est = doc.get("estimate") or {}
            rows.append(
                {
                    "megapixels": round(width * height / 1e6, 2),
                    "photos": photos,
                    "size": [width, height],
                    "total_seconds": doc["total_seconds"],
                    "cpu_seconds": doc["cpu_seconds"],
                    "peak_rss_mb": doc["peak_rss_mb"],
                    "cache_mb": doc["cache_mb"],
                    "seconds_after_poses": doc.get("seconds_after_poses"),
                    "estimated_seconds": est.get("seconds"),
                    "estimated_cpu_seconds": est.get("cpu_seconds"),
                    "estimated_memory_mb": round(est["memory_gb"] * 1024) if est else None,
                    "estimated_cache_mb": round(est["cache_gb"] * 1024) if est else None,
                    "estimate_slowness": est.get("slowness"),
                    "slowness_measured": doc.get("slowness_measured"),
                    "mpi_size": doc.get("mpi_size"),
                    "stage_seconds": doc["stage_seconds"],
                    "decision": doc["decision"],
                    "load_average_1min": doc["load_average_1min"],
                }
            )
            print("sweep row: " + json.dumps(rows[-1]), file=sys.stderr, flush=True)
            shutil.rmtree(scene, ignore_errors=True)
    return {"sweep": rows, "cpus": os.cpu_count()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.recommend", description=__doc__.split("\n")[0])
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--scene", help="a scene folder, a capture (LLFF, COLMAP, transforms.json) or a folder of photos")
    src.add_argument("--sweep", action="store_true", help="the scaling table on the synthetic scene (child processes)")
    src.add_argument(
        "--synthetic", action="store_true", help="the bundled synthetic scene (as `vantage demo` makes it)"
    )
    parser.add_argument("--images", help="image folder of the capture (e.g. images_8)")
    parser.add_argument(
        "--from-photos",
        action="store_true",
        help="ignore the capture's poses: compute them from the photos in --images (SfM)",
    )
    parser.add_argument("--out", help="output folder (default: a temporary one)")
    parser.add_argument("--warm", action="store_true", help="reuse cached MPIs/poses (default: a fresh cache, cold)")
    parser.add_argument("--aesthetic-model", help="plug-in ONNX model (default: the bundled one)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default=None)
    parser.add_argument("--scoring-width", type=int, default=default_of("scoring.width"))
    parser.add_argument("--planes", type=int, default=default_of("mpi.planes"))
    parser.add_argument("--top-k", type=int, default=default_of("search.top_k"))
    parser.add_argument("--views", type=int, default=24, help="--synthetic: basis views (default 24)")
    parser.add_argument("--width", type=int, default=384, help="--synthetic: image width (default 384)")
    parser.add_argument(
        "--mpi-size", type=int, default=None, help="MPIs' long side (default the recommender's; 0: full)"
    )
    parser.add_argument("--memory-gb", type=float, default=None, help="the job's memory budget (default: safe share)")
    parser.add_argument(
        "--sweep-mp",
        type=float,
        nargs="*",
        default=list(SWEEP_MP),
        metavar="MP",
        help=f"--sweep: megapixels per photo, at {SWEEP_PHOTOS[0]} photos (default {SWEEP_MP})",
    )
    parser.add_argument(
        "--sweep-photos",
        type=int,
        nargs="*",
        default=list(SWEEP_PHOTOS),
        metavar="N",
        help=f"--sweep: numbers of photos, at 0.5 MP (default {SWEEP_PHOTOS})",
    )
    args = parser.parse_args(argv)
    if args.sweep:
        print(json.dumps(sweep(args)))
        return 0

    from server.pipeline.recommend import default_cache_dir, run_recommendation

    tmp = tempfile.TemporaryDirectory(prefix="vantage-bench-")
    work = Path(tmp.name)
    out = Path(args.out) if args.out else work / "out"
    t_setup = time.perf_counter()
    if args.synthetic:
        from server.pipeline.synthetic import make_scene

        make_scene(work / "scene", n_views=args.views, width=args.width, height=int(round(args.width * 3 / 4)))
        source, images = work / "scene", None
    else:
        source, images = Path(args.scene), args.images
        if args.from_photos:
            source = source / images if images else source
            images = None
            if not source.is_dir():
                parser.error(f"{source} is not a folder of photos")
    setup_seconds = time.perf_counter() - t_setup
    cache = None if args.warm else work / "cache"
    if cache is not None:
        os.environ.setdefault("VANTAGE_CACHE_DIR", str(work / "user-cache"))
    t0, c0 = time.perf_counter(), cpu_seconds()
    doc = run_recommendation(
        source,
        out,
        images=images,
        top_k=args.top_k,
        device=args.device,
        aesthetic_model=args.aesthetic_model,
        scoring_width=args.scoring_width,
        planes=args.planes,
        cache_dir=cache,
        show_progress=True,
        mpi_size=args.mpi_size,
        memory_gb=args.memory_gb,
        notify=lambda line: print(line, file=sys.stderr, flush=True),
    )
    total = time.perf_counter() - t0
    s = doc["summary"]
    cost = s.get("cost") or {}
    result = {
        "total_seconds": round(total, 2),
        "cpu_seconds": round(cpu_seconds() - c0, 2),
        "peak_rss_mb": peak_rss_mb(),
        # the job's cache at its end (before the cap's between-jobs eviction), and what the eviction left
        "cache_mb": round(float((cost.get("actual") or {}).get("cache_gb") or 0.0) * 1024, 1),
        "cache_mb_after": folder_mb(cache if cache is not None else default_cache_dir(source)),
        "stage_seconds": {k: round(float(v), 2) for k, v in doc["timings"].items()},
        "seconds_after_poses": round(total - float(doc["timings"].get("poses", 0.0)), 2),
        "estimate": cost.get("estimate"),
        "cost_job": cost.get("job"),
        "slowness_measured": (cost.get("actual") or {}).get("slowness"),
        "memory_budget_gb": cost.get("memory_budget_gb"),
        "mpi_size": [(s.get("mpi") or {}).get("width"), (s.get("mpi") or {}).get("height")],
        "mpi_memory": (s.get("mpi") or {}).get("memory"),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "candidates_rendered": s["candidates_rendered"],
        "candidates": s["candidates"],
        "coverage_prechecked_invalid": s["coverage_prechecked_invalid"],
        "valid_candidates": s["valid_candidates"],
        "best_score": doc["best"]["overall"],
        "best_basis_score": doc["best_basis"]["overall"],
        "refine_gain": s["refine_gain"],
        "decision": doc.get("decision"),
        "gain": doc["best"].get("gain"),
        "best_viewpoint": doc["best"].get("viewpoint", {}).get("mean"),
        "best_captured": {
            "name": doc.get("best_captured", {}).get("name"),
            "viewpoint": doc.get("best_captured", {}).get("viewpoint", {}).get("mean"),
        },
        "captured_candidates": s.get("captured_candidates"),
        "grid_candidates": s["candidates"] - s["refine_renders"],
        "offsets_deg": s.get("offsets_deg"),
        "views": s["views"],
        "input": str(source),
        "how": s["how"],
        "mpi_from_cache": (s.get("mpi") or {}).get("from_cache"),
        "scoring": s["scoring"],
        "best_size": [doc["best"]["width"], doc["best"]["height"]],
        "scorer": doc["versions"].get("scorer"),
        "setup_seconds": round(setup_seconds, 2),
        "device": args.device or "auto",
        "cpus": os.cpu_count(),
        "out": str(out) if args.out else None,
    }
    print(json.dumps(result))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
