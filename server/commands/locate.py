"""`vantage locate SCENE IMAGE... [--json]`: where each photo was taken, in the scene's frame.

The same code the server uses to relocalize a phone whose AR session changed (server/pipeline/locate.py): the
scene's views are matched and triangulated with their known poses, then each photo is localized against those
points (pycolmap absolute pose, RANSAC).
"""

from __future__ import annotations

HELP = "localize photos in a scene (their cam_from_world in the scene's frame)"


def add_arguments(parser) -> None:
    parser.add_argument("scene", metavar="SCENE", help="folder with a scene.json (or an importable capture with poses)")
    parser.add_argument("images_in", nargs="+", metavar="IMAGE", help="photos to localize (JPEG or PNG)")
    parser.add_argument("--images", metavar="NAME", help="image folder of a capture (e.g. images_8 for LLFF)")
    parser.add_argument(
        "--K",
        metavar="FX,FY,CX,CY",
        help="the photos' intrinsics in pixels (default: the scene's first camera, scaled to each "
        "photo's size: the same camera)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _parse_K(text: str):
    import numpy as np

    from server.errors import VantageError

    try:
        fx, fy, cx, cy = (float(x) for x in text.split(","))
    except ValueError:
        raise VantageError(f"--K must be four numbers FX,FY,CX,CY, got {text!r}") from None
    if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
        raise VantageError(f"--K needs positive focal lengths, got {text!r}")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _read_image(path: str):
    from pathlib import Path

    import cv2

    from server.errors import VantageError

    if not Path(path).is_file():
        raise VantageError(f"{path} does not exist")
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise VantageError(f"{path} is not a readable JPEG or PNG image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def run(args) -> int:
    import json

    import numpy as np

    from server.commands.mpi import load_scene_arg
    from server.errors import VantageError
    from server.pipeline.locate import localize, map_from_scene

    fixed_K = _parse_K(args.K) if args.K else None
    photos = [(p, _read_image(p)) for p in args.images_in]  # every photo is checked before the map is built
    scene = load_scene_arg(args.scene, args.images)
    if len(scene.views) < 2:
        raise VantageError(f"{args.scene} has {len(scene.views)} view(s); localization needs at least 2 with poses")
    world_map = map_from_scene(scene)
    cam0 = scene.views[0].camera
    rows = []
    for path, img in photos:
        h, w = img.shape[:2]
        if fixed_K is not None:
            K = fixed_K
        else:
            from server.pipeline.geometry import scale_intrinsics

            K = scale_intrinsics(np.asarray(cam0.K, dtype=np.float64), w / cam0.width, h / cam0.height)
        loc = localize(world_map, img, K)
        rows.append({"image": path, "width": w, "height": h, **loc.to_json()})
    if args.json:
        print(json.dumps({"format": "vantage.locate/1", "scene": str(args.scene), "photos": rows}))
    else:
        for r in rows:
            if r["success"]:
                m = np.asarray(r["cam_from_world"])
                centre = -m[:3, :3].T @ m[:3, 3]
                print(
                    f"{r['image']}: localized, {r['inliers']} inliers of {r['matches']} matches; camera centre "
                    f"({centre[0]:.3f}, {centre[1]:.3f}, {centre[2]:.3f}); cam_from_world {json.dumps(np.round(m, 6).tolist())}"
                )
            else:
                print(f"{r['image']}: {r['message']}")
    return 0 if all(r["success"] for r in rows) else 1
