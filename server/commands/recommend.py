"""`vantage recommend INPUT -o OUT_DIR`: the best pose to shoot from, with a heat-map, the top views and a report."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from server.errors import VantageError

HELP = "recommend the best pose to shoot from for a scene, a capture or a folder of photos"


def _pair(text: str, what: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", text or "")
    if not m:
        raise VantageError(f"{what} must look like 9x5 (two whole numbers), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def add_candidate_arguments(parser) -> None:
    """Options for the candidate set (shared with `vantage demo`)."""
    g = parser.add_argument_group("candidates")
    g.add_argument("--grid", default="9x5", metavar="NXxNY",
                   help="positions on the grid in the mean camera frame, across x right by y down (default 9x5)")
    g.add_argument("--margin", type=float, default=0.15,
                   help="grid and arc extent beyond the basis views', as a fraction of theirs (default 0.15)")
    g.add_argument("--yaw", type=float, default=None, metavar="DEG",
                   help="yaw offsets +-DEG tried at every grid position (default: automatic, from the field of view and the "
                        "basis orientations' spread; 0 for none)")
    g.add_argument("--pitch", type=float, default=None, metavar="DEG",
                   help="pitch offsets +-DEG at every grid position (default: automatic; giving only --yaw means no pitch)")
    g.add_argument("--arc", default="9x3", metavar="NAxNH",
                   help="semi-cylinder around the subject at the focus depth: angles x heights (default 9x3; 0x0 for none)")
    g.add_argument("--arc-span", type=float, default=None, metavar="DEG",
                   help="total angle of the arc (default: the basis views' angular extent plus the margin; 180 = thesis)")
    g.add_argument("--refine-budget", type=int, default=48, metavar="N",
                   help="extra renders for the local refinement around the top candidates (default 48; 0 for none)")
    g.add_argument("--planes", type=int, default=32, help="MPI planes per basis view (default 32)")


def candidate_config(args):
    from server.pipeline.candidates import CandidateConfig

    if (args.yaw or 0) < 0 or (args.pitch or 0) < 0 or args.margin < 0:
        raise VantageError("--yaw, --pitch and --margin must not be negative")
    offsets = None  # automatic
    if args.yaw is not None or args.pitch is not None:
        offsets = [(0.0, 0.0)]
        if args.yaw:
            offsets += [(-args.yaw, 0.0), (args.yaw, 0.0)]
        if args.pitch:
            offsets += [(0.0, -args.pitch), (0.0, args.pitch)]
        offsets = tuple(offsets)
    grid = _pair(args.grid, "--grid")
    if min(grid) < 1:
        raise VantageError("--grid needs at least 1x1 positions")
    arc = _pair(args.arc, "--arc")
    if args.arc_span is not None and not 0 < args.arc_span <= 180:
        raise VantageError(f"--arc-span must be in (0, 180] degrees, got {args.arc_span}")
    if args.refine_budget < 0:
        raise VantageError("--refine-budget must not be negative")
    return CandidateConfig(grid=grid, margin=args.margin, offsets_deg=offsets, arc=arc,
                           arc_span_deg=args.arc_span)


def add_resource_arguments(parser, workers: bool = False) -> None:
    """Memory, cache and working-resolution options (shared with `vantage demo` and `vantage serve`)."""
    g = parser.add_argument_group("resources")
    g.add_argument("--mpi-size", type=int, default=None, metavar="PX",
                   help="long side the MPIs are built at (default 640, or 1.25x the largest rendering when that is more; "
                        "0 = the photos' full resolution)")
    g.add_argument("--memory-gb", type=float, default=None, metavar="GB",
                   help="memory budget of a job (default: 50%% of the machine's memory or cgroup limit"
                        + (", divided among --workers)" if workers else ")"))
    g.add_argument("--cache-max-gb", type=float, default=None, metavar="GB",
                   help="cap of the MPI/poses cache, least recently used evicted first (default $VANTAGE_CACHE_MAX_GB "
                        "or 2)")


def add_common_arguments(parser) -> None:
    parser.add_argument("--top-k", type=int, default=6, metavar="K", help="how many top views to report (default 6)")
    parser.add_argument("--scoring-width", type=int, default=256, metavar="PX",
                        help="width candidates are rendered and scored at (default 256)")
    parser.add_argument("--aesthetic-model", metavar="PATH.onnx",
                        help="your own ONNX aesthetic model with the plug-in contract (default: the bundled model)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default=None,
                        help="where MPIs are built and rendered (default: cuda when available)")
    parser.add_argument("--no-synthesis", action="store_true", help="score the basis views only (no novel views)")
    add_resource_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the result summary as JSON on stdout")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


def add_arguments(parser) -> None:
    parser.add_argument("input", metavar="INPUT",
                        help="a scene folder (scene.json), a capture (COLMAP, LLFF, transforms.json) or a folder of photos")
    parser.add_argument("-o", "--out", required=True, metavar="OUT_DIR",
                        help="folder for result.json, heatmap.png, best.png, top.png and report.html")
    parser.add_argument("--images", metavar="NAME", help="image folder of the capture (e.g. images_8 for LLFF)")
    parser.add_argument("--accept-unreliable-poses", action="store_true",
                        help="recommend even when the camera poses fail their quality checks (default: stop with "
                             "exit code 3)")
    add_common_arguments(parser)
    add_candidate_arguments(parser)


def recommend(args, input_path, out_dir, title=None) -> dict:
    from server.pipeline.recommend import run_recommendation

    return run_recommendation(
        input_path, out_dir, images=getattr(args, "images", None), top_k=args.top_k, no_synthesis=args.no_synthesis,
        device=args.device, aesthetic_model=args.aesthetic_model, scoring_width=args.scoring_width,
        candidates=candidate_config(args), planes=args.planes, refine_budget=args.refine_budget,
        show_progress=not args.quiet, title=title, mpi_size=args.mpi_size, memory_gb=args.memory_gb,
        cache_max_gb=args.cache_max_gb, notify=lambda line: print(line, file=sys.stderr, flush=True),
        accept_unreliable_poses=getattr(args, "accept_unreliable_poses", False))


def print_result(doc: dict, out_dir, as_json: bool) -> None:
    out_dir = Path(out_dir)
    s, b, bb = doc["summary"], doc["best"], doc["best_basis"]
    if as_json:
        print(json.dumps({"report": str(out_dir / "report.html"), "result": str(out_dir / "result.json"),
                          "best": {k: b[k] for k in ("cam_from_world", "overall", "rating", "coverage", "kind")},
                          "best_basis": {k: bb[k] for k in ("name", "overall", "rating")},
                          "candidates": s["candidates"], "candidates_rendered": s["candidates_rendered"],
                          "valid_candidates": s["valid_candidates"],
                          "refine_gain": s["refine_gain"], "timings": doc["timings"],
                          "decision": doc.get("decision"), "gain": b.get("gain"), "why": doc.get("why"),
                          "target": {k: v for k, v in (doc.get("target") or {}).items() if k != "K"},
                          "total_seconds": s["total_seconds"]}, indent=1))
        return
    import numpy as np

    m = np.asarray(b["cam_from_world"])
    c = -m[:, :3].T @ m[:, 3]
    g = b.get("gain") or {}
    if doc.get("decision") == "keep_photo":
        print(f"keep your photo {bb.get('index', 0) + 1} ({bb['name']}): it is already the best view found "
              f"(best move {g.get('mean', 0):+.3f} ± {g.get('sigma', 0):.3f}, within the noise); "
              f"guidance leads back to its pose")
    else:
        print(f"move: {b['kind']} view at camera centre ({c[0]:+.3f}, {c[1]:+.3f}, {c[2]:+.3f}), "
              f"{g.get('mean', 0):+.3f} ± {g.get('sigma', 0):.3f} over your photo {bb.get('index', 0) + 1} ({bb['name']})")
    if doc.get("why"):
        print(doc["why"])
    print(f"{s['valid_candidates']} valid of {s['candidates']} candidates ({s['candidates_rendered']} fully rendered), "
          f"refinement gain {s['refine_gain']:+.4f}, "
          f"{s['total_seconds']:.1f} s", file=sys.stderr)
    actual = (s.get("cost") or {}).get("actual")
    if actual:
        est = (s.get("cost") or {}).get("estimate") or {}
        from server.pipeline.cost import size_text

        said = f" (estimated {est['seconds']:.0f} s, {size_text(est['memory_gb'])})" if est else ""
        print(f"actual: {actual['seconds']:.0f} s, {size_text(actual['peak_rss_gb'])} peak memory, "
              f"{size_text(actual['cache_gb'] or 0)} of cache{said}", file=sys.stderr)
    print(f"report: {(out_dir / 'report.html').resolve()}")


def run(args) -> int:
    doc = recommend(args, args.input, args.out)
    print_result(doc, args.out, args.json)
    return 0
