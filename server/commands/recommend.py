"""`vantage recommend INPUT -o OUT_DIR`: the best pose to shoot from, with a heat-map, the top views and a report."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from server.errors import VantageError

HELP = "recommend the best pose to shoot from for a scene, a capture or a folder of photos"


def add_candidate_arguments(parser) -> None:
    """Options for the candidate set (shared with `vantage demo`); names, defaults and help from the tree."""
    from server.pipeline.options import add_arguments

    add_arguments(parser, ("grid", "margin", "yaw", "pitch", "arc", "arc_span", "refine_budget", "planes"))


def candidate_config(args):
    """The CandidateConfig of the candidate flags (``options.candidate_config``)."""
    from server.pipeline.options import candidate_config as make

    config = make(args.grid, args.margin, args.yaw, args.pitch, args.arc, args.arc_span)
    if args.refine_budget < 0:
        raise VantageError("--refine-budget must not be negative")
    return config


def add_resource_arguments(parser, workers: bool = False) -> None:
    """Memory, cache and working-resolution options (shared with `vantage demo`, `serve` and `worker`)."""
    from server.pipeline.options import add_arguments

    add_arguments(parser, ("mpi_size", "memory_gb", "cache_max_gb"), workers=workers)


def add_common_arguments(parser) -> None:
    from server.pipeline.options import add_arguments

    add_arguments(parser, ("top_k", "scoring_width", "aesthetic_model", "device", "no_synthesis"))
    add_resource_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the result summary as JSON on stdout")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


def add_arguments(parser) -> None:
    from server.pipeline.options import add_arguments as add_options

    parser.add_argument(
        "input",
        metavar="INPUT",
        help="a scene folder (scene.json), a capture (COLMAP, LLFF, transforms.json) or a folder of photos",
    )
    parser.add_argument(
        "-o",
        "--out",
        required=True,
        metavar="OUT_DIR",
        help="folder for result.json, heatmap.png, best.png, top.png and report.html",
    )
    add_options(parser, ("images", "accept_unreliable_poses", "subject_photos"))
    add_common_arguments(parser)
    add_candidate_arguments(parser)


def config_of(args, title=None):
    """The configuration tree of the parsed flags (``options.from_args``)."""
    import dataclasses

    from server.pipeline.options import from_args

    candidate_config(args)  # (--refine-budget's check, with the candidate flags' own)
    config = from_args(args)
    return dataclasses.replace(config, title=title) if title is not None else config


def recommend(args, input_path, out_dir, title=None) -> dict:
    """The recommendation for parsed flags: the tree from the flags, a context with the CLI's bar and notices."""
    from server.pipeline.context import ProgressBar, RunContext
    from server.pipeline.recommend import run_recommendation

    config = config_of(args, title)
    bar = ProgressBar(enabled=not args.quiet)
    context = RunContext(notify=lambda line: print(line, file=sys.stderr, flush=True), sinks=[bar])
    try:
        return run_recommendation(input_path, out_dir, config, context)
    finally:
        bar.close()


def print_result(doc: dict, out_dir, as_json: bool) -> None:
    out_dir = Path(out_dir)
    s, b, bb = doc["summary"], doc["best"], doc["best_basis"]
    if as_json:
        print(
            json.dumps(
                {
                    "report": str(out_dir / "report.html"),
                    "result": str(out_dir / "result.json"),
                    "best": {k: b[k] for k in ("cam_from_world", "overall", "rating", "coverage", "kind")},
                    "best_basis": {k: bb[k] for k in ("name", "overall", "rating")},
                    "candidates": s["candidates"],
                    "candidates_rendered": s["candidates_rendered"],
                    "valid_candidates": s["valid_candidates"],
                    "refine_gain": s["refine_gain"],
                    "timings": doc["timings"],
                    "decision": doc.get("decision"),
                    "gain": b.get("gain"),
                    "why": doc.get("why"),
                    "target": {k: v for k, v in (doc.get("target") or {}).items() if k != "K"},
                    "total_seconds": s["total_seconds"],
                },
                indent=1,
            )
        )
        return
    import numpy as np

    m = np.asarray(b["cam_from_world"])
    c = -m[:, :3].T @ m[:, 3]
    g = b.get("gain") or {}
    if doc.get("decision") == "keep_photo":
        print(
            f"keep your photo {bb.get('index', 0) + 1} ({bb['name']}): it is already the best view found "
            f"(best move {g.get('mean', 0):+.3f} ± {g.get('sigma', 0):.3f}, within the noise); "
            f"guidance leads back to its pose"
        )
    else:
        print(
            f"move: {b['kind']} view at camera centre ({c[0]:+.3f}, {c[1]:+.3f}, {c[2]:+.3f}), "
            f"{g.get('mean', 0):+.3f} ± {g.get('sigma', 0):.3f} over your photo {bb.get('index', 0) + 1} "
            f"({bb['name']})"
        )
    if doc.get("why"):
        print(doc["why"])
    print(
        f"{s['valid_candidates']} valid of {s['candidates']} candidates ({s['candidates_rendered']} fully rendered), "
        f"refinement gain {s['refine_gain']:+.4f}, "
        f"{s['total_seconds']:.1f} s",
        file=sys.stderr,
    )
    actual = (s.get("cost") or {}).get("actual")
    if actual:
        est = (s.get("cost") or {}).get("estimate") or {}
        from server.pipeline.cost import size_text

        said = f" (estimated {est['seconds']:.0f} s, {size_text(est['memory_gb'])})" if est else ""
        print(
            f"actual: {actual['seconds']:.0f} s, {size_text(actual['peak_rss_gb'])} peak memory, "
            f"{size_text(actual['cache_gb'] or 0)} of cache{said}",
            file=sys.stderr,
        )
    print(f"report: {(out_dir / 'report.html').resolve()}")


def run(args) -> int:
    doc = recommend(args, args.input, args.out)
    print_result(doc, args.out, args.json)
    return 0
