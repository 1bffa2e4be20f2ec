"""`vantage export SCENE_DIR --format colmap|llff -o OUT`: a scene as a COLMAP text model or an LLFF poses_bounds.npy."""

from __future__ import annotations

import sys
import warnings

HELP = "export a scene as a COLMAP text model or an LLFF poses_bounds.npy"


def add_arguments(parser) -> None:
    parser.add_argument("scene", metavar="SCENE_DIR", help="folder holding scene.json (or the file)")
    parser.add_argument(
        "--format",
        required=True,
        choices=("colmap", "llff"),
        help="colmap: cameras.txt, images.txt, points3D.txt in OUT; llff: OUT/poses_bounds.npy (or OUT.npy)",
    )
    parser.add_argument("-o", "--out", required=True, metavar="OUT", help="output folder (or .npy file for llff)")


def run(args) -> int:
    from server.pipeline.exporters.colmap_text import write_colmap_text
    from server.pipeline.exporters.llff import LossyExportWarning, write_llff
    from server.pipeline.scene import read_scene

    scene = read_scene(args.scene)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", LossyExportWarning)
        if args.format == "colmap":
            image_root = write_colmap_text(scene, args.out)
            message = (
                f"{args.out}: COLMAP text model of {len(scene.views)} images (image names relative to {image_root})"
            )
        else:
            file = write_llff(scene, args.out)
            message = f"{file}: LLFF poses_bounds.npy of {len(scene.views)} images"
    for w in caught:
        if issubclass(w.category, LossyExportWarning):
            print(f"vantage export: warning: {w.message}", file=sys.stderr)
    print(message)
    return 0
