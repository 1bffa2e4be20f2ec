"""`vantage render SCENE_DIR --pose POSE.json -o OUT.png`: a novel view of a scene from its MPIs."""

from __future__ import annotations

HELP = "render a novel view of a scene at a given pose"


def add_arguments(parser) -> None:
    parser.add_argument("scene", metavar="SCENE_DIR", help="folder with a scene.json (or an importable capture)")
    parser.add_argument(
        "--pose",
        required=True,
        metavar="POSE.json",
        help='{"K": 3x3, "width": w, "height": h, "cam_from_world": 3x4} (OpenCV frame)',
    )
    parser.add_argument("-o", "--out", required=True, metavar="OUT.png", help="image to write")
    parser.add_argument("--coverage", metavar="COVERAGE.png", help="also write the coverage map (white = covered)")
    parser.add_argument("--images", metavar="NAME", help="image folder of a capture (e.g. images_8 for LLFF)")
    from server.pipeline.options import add_arguments

    add_arguments(
        parser, ("planes", "neighbors"), helps={"planes": "planes per MPI (default {default})"}, grouped=False
    )
    parser.add_argument("--num-mpis", type=int, default=None, help="nearest MPIs blended (default: the renderer's, 4)")
    parser.add_argument("--device", help="torch device (default: cuda when available, else cpu)")
    parser.add_argument("--cache-dir", metavar="DIR", help="where MPIs are cached (default SCENE_DIR/.vantage-cache)")
    parser.add_argument(
        "--mpi-size",
        type=int,
        default=None,
        metavar="PX",
        help="long side of the MPIs (default 640, or 1.25x the rendering's when that is more; 0 = the photos' own)",
    )


def read_pose_file(path: str):
    """(K, width, height, cam_from_world) from a POSE.json, validated with the scene.json rules."""
    import json
    from pathlib import Path

    from server.errors import VantageError
    from server.pipeline.scene import checked_K, checked_pose

    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise VantageError(f"{path} does not exist; write a POSE.json with K, width, height, cam_from_world") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise VantageError(f"{path} is not valid JSON") from None
    if not isinstance(doc, dict):
        raise VantageError(f"{path}: the top level must be an object with K, width, height, cam_from_world")
    for key in ("K", "width", "height", "cam_from_world"):
        if key not in doc:
            raise VantageError(f"{path}: field '{key}' is missing")
    width, height = doc["width"], doc["height"]
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= 16384:
            raise VantageError(f"{path}: {name} must be a whole number of pixels (1..16384), got {value!r}")
    return (
        checked_K(doc["K"], f"{path}: K"),
        width,
        height,
        checked_pose(doc["cam_from_world"], f"{path}: cam_from_world"),
    )


def run(args) -> int:
    import cv2
    import numpy as np

    from server.commands.mpi import load_scene_arg, scene_max_side
    from server.errors import VantageError
    from server.pipeline.detail import PhotoDetail
    from server.pipeline.mpi import build_mpis
    from server.pipeline.render import DEFAULT_NUM_MPIS, render_views

    K, width, height, cam_from_world = read_pose_file(args.pose)
    scene = load_scene_arg(args.scene, args.images)
    mpis = build_mpis(
        scene,
        planes=args.planes,
        neighbors=args.neighbors,
        device=args.device,
        cache_dir=args.cache_dir,
        max_side=scene_max_side(scene, args.mpi_size, max(width, height)),
    )
    out = render_views(  # (a view larger than the MPIs, with a forced --mpi-size, gets the photos' detail)
        mpis,
        K,
        cam_from_world,
        width,
        height,
        device=args.device,
        num_mpis=args.num_mpis or DEFAULT_NUM_MPIS,
        photo_detail=PhotoDetail(scene),
    )
    if not cv2.imwrite(str(args.out), cv2.cvtColor(out.rgb[0], cv2.COLOR_RGB2BGR)):
        raise VantageError(f"cannot write {args.out}; check the folder exists and the extension (.png, .jpg)")
    if args.coverage and not cv2.imwrite(str(args.coverage), np.round(out.coverage[0] * 255).astype(np.uint8)):
        raise VantageError(f"cannot write {args.coverage}")
    print(f"{args.out}: {width}x{height}, coverage {float(out.coverage[0].mean()):.3f}")
    return 0
