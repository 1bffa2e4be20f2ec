"""`vantage poses IMAGES_DIR -o SCENE_DIR` (pycolmap structure from motion) and
`vantage poses --scene SCENE_DIR [--refine]` (triangulate with the scene's known AR poses)."""

from __future__ import annotations

from pathlib import Path

HELP = "compute camera poses with pycolmap (or triangulate with known AR poses)"
LENS_HINT = 0.01  # a fitted radial term this large is worth telling (flower images_8: 0.024, ~4 px at the corners)


def add_arguments(parser) -> None:
    parser.add_argument(
        "images",
        nargs="?",
        metavar="IMAGES_DIR|VIDEO",
        help="folder of photos, or a video (.mp4 / .mov / .webm) whose frames are chosen (SfM mode)",
    )
    parser.add_argument(
        "-o",
        "--out",
        metavar="SCENE_DIR",
        help="folder to write scene.json, the sparse model and colmap.log into "
        "(required with IMAGES_DIR; with --scene it defaults to SCENE_DIR itself)",
    )
    parser.add_argument(
        "--scene",
        metavar="SCENE_DIR",
        help="known-pose mode: a scene whose views carry (AR) poses; match and triangulate with the "
        "poses fixed to get metric points and depth bounds",
    )
    parser.add_argument(
        "--refine",
        action="store_true",
        help="with --scene: bundle-adjust from the AR poses; the refined poses are kept (originals "
        "beside them) only when leave-out renderings say they are better, else the originals stay",
    )
    parser.add_argument(
        "--max-size",
        type=int,
        default=1600,
        metavar="PX",
        help="downscale images to this longest side for feature extraction (default 1600)",
    )
    parser.add_argument(
        "--mapper",
        choices=("global", "incremental"),
        default="global",
        help="GLOMAP global mapper (default) or COLMAP's incremental one; the other is tried when "
        "fewer than 90%% of the images register",
    )
    parser.add_argument(
        "--matcher",
        choices=("auto", "exhaustive", "sequential", "spatial"),
        default="auto",
        help="pairs to match (default: exhaustive up to 60 images, else sequential)",
    )
    parser.add_argument(
        "--focal-px",
        type=float,
        metavar="F",
        help="focal length in pixels of the images as stored (default: from EXIF, else a guess)",
    )
    parser.add_argument(
        "--ordered",
        action="store_true",
        help="the file names are in capture order (video frames, a capture plan): check for jumps",
    )
    parser.add_argument(
        "--ar-scene",
        metavar="SCENE_DIR",
        help="a scene with the phone's AR poses of the same images (by file name): check the SfM "
        "poses against them and make the result metric",
    )
    parser.add_argument("--no-repair", action="store_true", help="do not retry a model that fails the quality checks")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0): the same seed, the same result")


def refinement_line(info: dict) -> str:
    """One line on the refinement: kept or rejected and why, and how far it moved the cameras (scene units)."""
    ref = info["refinement"]
    moved = ref.get("proposed", {})
    units = moved.get("refined_shift_units", "")
    units = "m" if units == "m" else "scene units"
    move, turn = ("it moves", "turns") if ref.get("kept") else ("it would have moved", "turned")
    shift = (
        (
            f"; {move} the cameras by {moved['refined_shift_median']:.4g} {units} (median, "
            f"{100 * (moved.get('refined_shift_rel_spacing_median') or 0):.1f}% of the camera spacing) and {turn} "
            f"them by {moved['refined_turn_deg_median']:.3f} deg"
        )
        if "refined_shift_median" in moved
        else ""
    )
    lens = ref.get("lens", {})
    fitted = [p for params in lens.get("fitted_params", []) for p in params]
    if lens.get("refined") and fitted and max(abs(p) for p in fitted) >= LENS_HINT:
        shift += (
            f"; the photos look distorted ({lens['model']} {', '.join(f'{p:.4g}' for p in fitted)} fitted, "
            "scene.json gives no lens model)"
        )
    return f"pose refinement {ref['reason']}{shift}"


def run(args) -> int:
    from server.errors import VantageError
    from server.pipeline.scene import SCENE_FILE, read_scene, summary, write_scene

    if args.scene:
        if args.images:
            raise VantageError("give either IMAGES_DIR (structure from motion) or --scene (known poses), not both")
        from server.pipeline.poses import triangulate_known_poses

        scene = read_scene(args.scene)
        out = Path(args.out or args.scene)
        result = triangulate_known_poses(
            scene, out / "known_poses", refine=args.refine, max_size=args.max_size, seed=args.seed
        )
        write_scene(result, out)
        info = result.extra.get("known_pose_triangulation", {})
        print(
            f"{out / SCENE_FILE}: {summary(result)}; {info.get('points')} points, "
            f"reprojection {info.get('mean_reprojection_error_px')} px"
        )
        if "refinement" in info:
            print(refinement_line(info))
        return 0
    if args.refine:
        raise VantageError("--refine goes with --scene SCENE_DIR (known poses)")
    if not args.images or not args.out:
        raise VantageError("give IMAGES_DIR (or a VIDEO) and -o SCENE_DIR (or --scene SCENE_DIR for known poses)")
    from server.pipeline.poses import ar_centres_of, estimate_poses, estimate_poses_from_video
    from server.pipeline.video import VIDEO_EXTENSIONS, is_video

    if is_video(args.images):
        if args.ar_scene or args.matcher not in ("auto", "sequential"):
            raise VantageError("a video is matched sequentially and has no AR poses: drop --ar-scene / --matcher")
        scene = estimate_poses_from_video(
            args.images,
            args.out,
            max_size=args.max_size,
            mapper=args.mapper,
            focal_px=args.focal_px,
            seed=args.seed,
            repair=not args.no_repair,
        )
        video = scene.extra["video"]
        print(
            f"video: {len(video['chosen'])} of {video['frame_count']} frames chosen "
            f"({', '.join(f'{n} {why}' for why, n in video['dropped_by_reason'].items()) or 'none dropped'})"
        )
    elif Path(args.images).is_file():
        raise VantageError(
            f"{args.images} is neither a folder of photos nor a video ({', '.join(sorted(VIDEO_EXTENSIONS))})"
        )
    else:
        ar = ar_centres_of(read_scene(args.ar_scene, check_images=False)) if args.ar_scene else None
        scene = estimate_poses(
            args.images,
            args.out,
            max_size=args.max_size,
            mapper=args.mapper,
            focal_px=args.focal_px,
            seed=args.seed,
            matcher=args.matcher,
            ordered=True if args.ordered else None,
            repair=not args.no_repair,
            ar_centres=ar,
        )
    print(f"{Path(args.out) / SCENE_FILE}: {summary(scene)}")
    quality = scene.extra.get("poses_quality", {})
    if scene.unregistered:
        print(f"not registered: {', '.join(scene.unregistered)}")
    for item in scene.extra.get("skipped", []):
        print(f"skipped {item['name']}: {item['reason']}")
    if not quality.get("reliable", True):
        print(f"warning: the poses are unreliable: {quality.get('unreliable')}")
    return 0
