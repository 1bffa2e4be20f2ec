"""Step 1 of the recommender: the scene for an input, with depth bounds.

An input is a scene folder (``scene.json``), a capture one of the importers reads (COLMAP, LLFF, transforms.json),
a folder of photos (structure from motion) or a video (frames chosen, then structure from motion). Poses computed
from photos or a video, and depth bounds triangulated for known poses (phone AR, transforms.json), are cached in
the input's cache folder, fingerprinted on what they were made from, so a re-run with other candidates or another
model computes neither again.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Callable

from server.errors import SceneError, VantageError
from server.pipeline import sfm_quality
from server.pipeline.config import PosesConfig
from server.pipeline.context import RunContext
from server.pipeline.image_files import IMAGE_EXTENSIONS, list_images
from server.pipeline.scene import Scene, read_scene, scene_file, scene_to_json, write_scene

MIN_VIEWS = 3


def default_cache_dir(input_path: Path) -> Path:
    """The user cache folder for poses/bounds/MPIs computed from one input (keyed on its absolute path)."""
    from server.pipeline.cache import cache_root

    base = cache_root()
    key = hashlib.sha1(str(Path(input_path).resolve()).encode()).hexdigest()[:16]
    return base / f"input-{key}"


def _fingerprint(files: list[Path]) -> str:
    h = hashlib.sha1()
    for f in files:
        st = f.stat()
        h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()


def _has_bounds(scene: Scene) -> bool:
    return scene.bounds is not None or all(v.bounds is not None for v in scene.views)


def load_input(
    input_path,
    images: str | None = None,
    cache_dir: Path | None = None,
    device=None,
    show_progress: bool = True,
    accept_unreliable_poses: bool = False,
    *,
    progress: Callable[[str, float], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    context: RunContext | None = None,
    poses: PosesConfig | None = None,
) -> tuple[Scene, str]:
    """The scene for INPUT (a scene folder / scene.json, an importable capture, a folder of photos or a video), with
    depth bounds; and a word for how it was obtained ("scene" | "import" | "poses"). Poses that failed their quality
    checks raise UnreliablePoses (exit code 3) unless ``accept_unreliable_poses``. Structure from motion reports
    its progress as the "poses" stage of ``context`` (default: one made of ``progress`` and ``cancel``, as
    ``progress("poses", fraction)``) and stops with Cancelled when it says so; ``poses`` gives the pycolmap options
    and the known-pose bounds' image size; ``show_progress``: SfM's own bars on the terminal."""
    context = context or RunContext(progress, cancel)
    poses = poses or PosesConfig()
    path = Path(input_path)
    if not path.exists():
        raise VantageError(
            f"{path} does not exist; give a scene folder (scene.json), a capture (COLMAP, LLFF, "
            f"transforms.json) or a folder of photos"
        )
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(path)
    how = "scene"
    is_scene = scene_file(path).is_file() and scene_file(path).name == "scene.json"
    if is_scene or (path.is_file() and _is_scene_json(path)):
        scene = read_scene(path)
    else:
        from server.pipeline.importers import detect_format, import_capture

        try:
            fmt = detect_format(path)
        except SceneError:
            fmt = None
        if fmt is not None:
            scene = import_capture(path, format=fmt, images=images)
            how = "import"
        else:
            from server.pipeline.video import is_video

            if is_video(path):
                scene = _poses_from_video(path, cache_dir / "poses", context, poses, show_progress)
                how = "poses"
            elif path.is_file():
                raise VantageError(f"{path} is neither a scene.json, a capture nor a video; give a folder or a video")
            else:
                folder = path / images if images else path
                if not images and not list_images(folder, recursive=False) and list_images(path / "images"):
                    folder = path / "images"  # a capture folder with its photos in images/
                photos = list_images(folder)  # in sub-folders too, as `vantage poses` takes them
                if not photos:
                    raise VantageError(
                        f"no images found in {folder} (looked for "
                        f"{', '.join(sorted(IMAGE_EXTENSIONS))}); give a folder of photos, a scene "
                        f"folder or a capture"
                    )
                if len(photos) < MIN_VIEWS:
                    raise VantageError(
                        f"only {len(photos)} photo(s) in {folder}; at least {MIN_VIEWS} overlapping "
                        f"views are needed (30-40 on a grid is best)"
                    )
                scene = _poses_from_photos(folder, photos, cache_dir / "poses", context, poses, show_progress)
                how = "poses"
    sfm_quality.require_reliable(scene.extra, accept_unreliable_poses)
    if len(scene.views) < MIN_VIEWS:
        raise VantageError(
            f"only {len(scene.views)} usable (posed) view(s) in {path}; at least {MIN_VIEWS} are "
            f"needed: capture more overlapping photos"
        )
    if not _has_bounds(scene):
        scene = _triangulated(scene, cache_dir / "triangulated", poses.bounds_max_size, context, show_progress)
    return scene, how


def _is_scene_json(path: Path) -> bool:
    try:
        return json.loads(path.read_text()).get("format", "").startswith("vantage.scene/")
    except (OSError, ValueError, AttributeError):
        return False


def _poses_from_video(video: Path, out: Path, context: RunContext, poses: PosesConfig, show_progress: bool) -> Scene:
    """Structure from motion on a video's chosen frames, cached on the video's name, size and time."""
    from server.pipeline.poses import estimate_poses_from_video

    stamp = "video:" + _fingerprint([video])
    return _cached_sfm(out, stamp, estimate_poses_from_video, video, context, poses, show_progress)


def _poses_from_photos(
    folder: Path, photos: list[Path], out: Path, context: RunContext, poses: PosesConfig, show_progress: bool
) -> Scene:
    """Structure from motion on a folder of photos, cached on the photos' names, sizes and times."""
    from server.pipeline.poses import estimate_poses

    return _cached_sfm(out, _fingerprint(photos), estimate_poses, folder, context, poses, show_progress)


def _cached_sfm(
    out: Path, stamp: str, estimate, source: Path, context: RunContext, poses: PosesConfig, show_progress: bool
) -> Scene:
    """The scene in ``out`` when its fingerprint is ``stamp``, else ``estimate(source, out, ...)``'s, fingerprinted:
    its progress is the context's "poses" stage, and the context's cancel stops it."""
    cached = _cached_scene(out, stamp)
    if cached is not None:
        return cached
    scene = estimate(
        source,
        out,
        progress=context.progress_for("poses"),
        cancel=context.cancelled,
        show_progress=show_progress,
        pycolmap_options=poses.pycolmap_options(),
    )
    (out / ".fingerprint").write_text(stamp)
    return scene


def _triangulated(scene: Scene, out: Path, max_size: int, context: RunContext, show_progress: bool) -> Scene:
    """Depth bounds (and points) for a scene that has poses only (e.g. phone AR poses), cached on the scene: its
    progress is the context's "poses" stage, and the context's cancel stops it."""
    from server.pipeline.poses import triangulate_known_poses

    stamp = hashlib.sha1(
        json.dumps({"scene": scene_to_json(scene), "max_size": max_size}, sort_keys=True).encode()
    ).hexdigest()
    cached = _cached_scene(out, stamp, accept=_has_bounds)
    if cached is not None:
        return cached
    result = triangulate_known_poses(
        scene,
        out,
        max_size=max_size,
        progress=context.progress_for("poses"),
        cancel=context.cancelled,
        show_progress=show_progress,
    )
    if not _has_bounds(result):
        raise VantageError("could not triangulate depth bounds from the photos; capture views with more overlap")
    write_scene(result, out)
    (out / ".fingerprint").write_text(stamp)
    return read_scene(out)


def _cached_scene(out: Path, stamp: str, accept=lambda scene: True) -> Scene | None:
    """The scene cached in ``out`` when it was made from the same input (same fingerprint) and is acceptable;
    otherwise ``out`` is emptied for a fresh run and None returned."""
    mark = out / ".fingerprint"
    if (out / "scene.json").is_file() and mark.is_file() and mark.read_text() == stamp:
        try:
            cached = read_scene(out)
            if accept(cached):
                os.utime(out)  # last used, for the cache's LRU eviction
                return cached
        except SceneError:
            pass
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    return None
