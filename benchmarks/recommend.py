"""Recommendation benchmark: the whole pipeline on a capture, cold (MPIs and poses rebuilt in a fresh cache).

    python -m benchmarks.recommend --scene /work/shared/data/scenes/flower --images images_8     # given poses
    python -m benchmarks.recommend --scene /work/shared/data/scenes/flower --images images_8 --from-photos
    python -m benchmarks.recommend --synthetic                                                   # the demo scene

Prints one JSON object on stdout (progress on stderr): total_seconds, stage_seconds (poses, mpi, render, score, refine,
report, decide), candidates_rendered, valid_candidates, peak_rss_mb, best_score / best_basis_score (photo scores),
refine_gain, the decision (move | keep_photo) with the gain of the best move over the best captured pose and its
uncertainty (viewpoint objective), and context.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path


def peak_rss_mb() -> float:
    """Peak resident memory of this process (and of any finished children), MB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(max(own, children) / 1024.0, 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.recommend", description=__doc__.split("\n")[0])
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--scene", help="a scene folder, a capture (LLFF, COLMAP, transforms.json) or a folder of photos")
    src.add_argument("--synthetic", action="store_true", help="the bundled synthetic scene (as `vantage demo` makes it)")
    parser.add_argument("--images", help="image folder of the capture (e.g. images_8)")
    parser.add_argument("--from-photos", action="store_true",
                        help="ignore the capture's poses: compute them from the photos in --images (SfM)")
    parser.add_argument("--out", help="output folder (default: a temporary one)")
    parser.add_argument("--warm", action="store_true", help="reuse cached MPIs/poses (default: a fresh cache, cold)")
    parser.add_argument("--aesthetic-model", help="plug-in ONNX model (default: the bundled one)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default=None)
    parser.add_argument("--scoring-width", type=int, default=256)
    parser.add_argument("--planes", type=int, default=32)
    parser.add_argument("--top-k", type=int, default=6)
    parser.add_argument("--views", type=int, default=24, help="--synthetic: basis views (default 24)")
    parser.add_argument("--width", type=int, default=384, help="--synthetic: image width (default 384)")
    args = parser.parse_args(argv)

    from server.pipeline.recommend import run_recommendation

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
    t0 = time.perf_counter()
    doc = run_recommendation(source, out, images=images, top_k=args.top_k, device=args.device,
                             aesthetic_model=args.aesthetic_model, scoring_width=args.scoring_width, planes=args.planes,
                             cache_dir=cache, show_progress=True)
    total = time.perf_counter() - t0
    s = doc["summary"]
    result = {
        "total_seconds": round(total, 2),
        "stage_seconds": {k: round(float(v), 2) for k, v in doc["timings"].items()},
        "candidates_rendered": s["candidates_rendered"],
        "candidates": s["candidates"],
        "coverage_prechecked_invalid": s["coverage_prechecked_invalid"],
        "valid_candidates": s["valid_candidates"],
        "peak_rss_mb": peak_rss_mb(),
        "best_score": doc["best"]["overall"],
        "best_basis_score": doc["best_basis"]["overall"],
        "refine_gain": s["refine_gain"],
        "decision": doc.get("decision"), "gain": doc["best"].get("gain"),
        "best_viewpoint": doc["best"].get("viewpoint", {}).get("mean"),
        "best_captured": {"name": doc.get("best_captured", {}).get("name"),
                          "viewpoint": doc.get("best_captured", {}).get("viewpoint", {}).get("mean")},
        "captured_candidates": s.get("captured_candidates"),
        "grid_candidates": s["candidates"] - s["refine_renders"],
        "offsets_deg": s.get("offsets_deg"),
        "views": s["views"],
        "input": str(source), "how": s["how"], "mpi_from_cache": (s.get("mpi") or {}).get("from_cache"),
        "scoring": s["scoring"], "best_size": [doc["best"]["width"], doc["best"]["height"]],
        "scorer": doc["versions"].get("scorer"), "setup_seconds": round(setup_seconds, 2),
        "device": args.device or "auto", "cpus": os.cpu_count(), "out": str(out) if args.out else None,
    }
    print(json.dumps(result))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
