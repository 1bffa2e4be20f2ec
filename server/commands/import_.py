"""`vantage import PATH -o SCENE_DIR`: a COLMAP / LLFF / transforms.json capture becomes a scene.json."""

from __future__ import annotations

from pathlib import Path

HELP = "import a COLMAP / LLFF / transforms.json capture into a scene.json"


def add_arguments(parser) -> None:
    parser.add_argument(
        "path",
        metavar="PATH",
        help="capture folder, or the model itself (a sparse/0 folder, a transforms.json, a poses_bounds.npy)",
    )
    parser.add_argument("-o", "--out", required=True, metavar="SCENE_DIR", help="folder to write scene.json into")
    parser.add_argument(
        "--images", metavar="NAME", help="image folder (e.g. images_8 for LLFF; relative to the capture, or a path)"
    )
    parser.add_argument(
        "--format",
        choices=("colmap", "llff", "transforms"),
        help="capture format (default: detected; transforms.json > poses_bounds.npy > COLMAP model)",
    )
    parser.add_argument(
        "--copy", action="store_true", help="copy the images into SCENE_DIR/images instead of referencing them"
    )


def run(args) -> int:
    from server.pipeline.importers import import_capture
    from server.pipeline.scene import SCENE_FILE, summary

    scene = import_capture(args.path, format=args.format, images=args.images, copy=args.copy, out_dir=args.out)
    print(f"{Path(args.out) / SCENE_FILE}: {summary(scene)}")
    return 0
