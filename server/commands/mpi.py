"""`vantage mpi SCENE_DIR`: build (or refresh) the multi-plane images of a scene, with a progress bar."""

from __future__ import annotations

HELP = "build or refresh the multi-plane images of a scene"


def add_arguments(parser) -> None:
    parser.add_argument("scene", metavar="SCENE_DIR", help="folder with a scene.json (or an importable capture)")
    parser.add_argument("--images", metavar="NAME", help="image folder of a capture (e.g. images_8 for LLFF)")
    from server.pipeline.options import add_arguments

    add_arguments(
        parser, ("planes", "neighbors"), helps={"planes": "planes per MPI (default {default})"}, grouped=False
    )
    parser.add_argument("--device", help="torch device (default: cuda when available, else cpu)")
    parser.add_argument("--cache-dir", metavar="DIR", help="where MPIs are cached (default SCENE_DIR/.vantage-cache)")
    parser.add_argument(
        "--mpi-size",
        type=int,
        default=None,
        metavar="PX",
        help="long side of the MPIs (default 640, as the recommender builds them; 0 = the photos' own)",
    )


def scene_max_side(scene, mpi_size, render_long_side: int = 0) -> int:
    """The MPIs' long side for this scene by the recommender's rule (``mpi.working_max_side``)."""
    from server.pipeline.mpi import working_max_side

    photo_long = max(max(v.camera.width, v.camera.height) for v in scene.views)
    return working_max_side(photo_long, render_long_side, mpi_size)


def load_scene_arg(path: str, images: str | None = None):
    """A scene folder / scene.json, or a capture the importers understand (not written anywhere)."""
    from pathlib import Path

    from server.pipeline.scene import read_scene, scene_file

    if scene_file(path).is_file():
        return read_scene(path)
    if not Path(path).exists():
        from server.errors import SceneError

        raise SceneError(f"{path} does not exist; give a scene folder (with scene.json) or a capture folder")
    from server.pipeline.importers import import_capture

    return import_capture(path, images=images)


def run(args) -> int:
    from tqdm import tqdm

    from server.pipeline.mpi import build_mpis

    scene = load_scene_arg(args.scene, args.images)
    scene_max_side(scene, args.mpi_size)  # a bad --mpi-size fails before the progress bar
    with tqdm(total=100, desc="mpi", unit="%", bar_format="{l_bar}{bar}| {elapsed}") as bar:

        def progress(fraction: float) -> None:
            bar.update(round(100 * fraction) - bar.n)

        mpis = build_mpis(
            scene,
            planes=args.planes,
            neighbors=args.neighbors,
            device=args.device,
            cache_dir=args.cache_dir,
            progress=progress,
            max_side=scene_max_side(scene, args.mpi_size),
        )
    how = "up to date (cached)" if mpis.from_cache else f"built in {mpis.build_seconds:.1f} s"
    w, h = mpis.size(0)
    print(f"{len(mpis)} MPIs x {mpis.planes} planes at {w}x{h}, {how}: {mpis.cache_path or 'not cached'}")
    return 0
