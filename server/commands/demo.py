"""`vantage demo [-o OUT_DIR]`: the whole pipeline on the bundled synthetic scene; says where the report is."""

from __future__ import annotations

import json
from pathlib import Path

from server.commands.recommend import add_candidate_arguments, add_common_arguments, print_result, recommend
from server.errors import VantageError

HELP = "run the whole pipeline on the bundled synthetic scene and say where the report is"
DEFAULT_OUT = "vantage-demo"


def add_arguments(parser) -> None:
    parser.add_argument(
        "-o",
        "--out",
        default=DEFAULT_OUT,
        metavar="OUT_DIR",
        help=f"folder for the synthetic scene (OUT_DIR/scene) and the outputs (default ./{DEFAULT_OUT})",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic world (default 0)")
    parser.add_argument("--views", type=int, default=24, help="basis views of the synthetic capture (default 24)")
    parser.add_argument("--width", type=int, default=384, help="basis view width in px (default 384; height is 3/4)")
    add_common_arguments(parser)
    add_candidate_arguments(parser)


def make_demo_scene(folder: Path, seed: int, views: int, width: int) -> Path:
    """The synthetic scene in ``folder`` (reused when it was made with the same parameters)."""
    from server.pipeline.synthetic import make_scene

    height = int(round(width * 3 / 4))
    stamp = {"seed": seed, "views": views, "width": width, "height": height}
    mark = folder / ".demo.json"
    if (folder / "scene.json").is_file() and mark.is_file():
        try:
            if json.loads(mark.read_text()) == stamp:
                return folder
        except ValueError:
            pass
    make_scene(folder, seed=seed, n_views=views, width=width, height=height)
    mark.write_text(json.dumps(stamp))
    return folder


def run(args) -> int:
    if args.views < 3:
        raise VantageError(f"--views must be at least 3, got {args.views}")
    if args.width < 64:
        raise VantageError(f"--width must be at least 64 px, got {args.width}")
    out = Path(args.out)
    scene_dir = make_demo_scene(out / "scene", args.seed, args.views, args.width)
    doc = recommend(args, scene_dir, out, title="Vantage demo: synthetic garden scene")
    print_result(doc, out, args.json)
    return 0
