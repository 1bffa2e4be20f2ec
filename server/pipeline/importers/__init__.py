"""Importers: every supported capture format becomes the same :class:`server.pipeline.scene.Scene`.

Formats: ``transforms`` (nerfstudio / instant-ngp ``transforms.json``), ``llff`` (``poses_bounds.npy`` + ``images*/``),
``colmap`` (a sparse model, binary or text). Detection prefers them in that order (LLFF captures also hold a COLMAP
model).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from server.errors import SceneError
from server.pipeline.importers.colmap import find_model_dir, is_model_dir, read_colmap
from server.pipeline.importers.llff import POSES_BOUNDS, read_llff
from server.pipeline.importers.transforms import TRANSFORMS, read_transforms
from server.pipeline.scene import Scene, read_scene, write_scene

FORMATS = ("colmap", "llff", "transforms")


def detect_format(path: str | os.PathLike) -> str:
    """ "transforms" | "llff" | "colmap" for a capture folder or a model file/folder, preferring transforms.json, then
    poses_bounds.npy, then a COLMAP model."""
    path = Path(path)
    if not path.exists():
        raise SceneError(
            f"{path} does not exist; give a capture folder (with transforms.json, poses_bounds.npy and "
            f"images*/, or a COLMAP model) or the model file itself"
        )
    if path.is_file():
        if path.suffix == ".json":
            return "transforms"
        if path.suffix == ".npy":
            return "llff"
        if path.stem in ("cameras", "images", "points3D", "rigs", "frames") and path.suffix in (".bin", ".txt"):
            return "colmap"
        raise SceneError(
            f"{path} is not a capture file: give a transforms.json, a poses_bounds.npy or a COLMAP model folder"
        )
    if (path / TRANSFORMS).is_file():
        return "transforms"
    if (path / POSES_BOUNDS).is_file():
        return "llff"
    for folder in (path, path / "0", path / "sparse" / "0", path / "sparse", path / "colmap" / "sparse" / "0"):
        if is_model_dir(folder):
            return "colmap"
    raise SceneError(
        f"no capture found in {path}: expected {TRANSFORMS}, {POSES_BOUNDS} (with images*/), or a COLMAP "
        f"model (cameras/images/points3D .bin|.txt, also in sparse/0); choose one with --format"
    )


def read_capture(path: str | os.PathLike, format: str | None = None, images: str | None = None) -> Scene:
    """The scene of a capture, without writing anything."""
    fmt = format or detect_format(path)
    if fmt == "llff":
        return read_llff(path, images=images)
    if fmt == "colmap":
        return read_colmap(find_model_dir(path), images_dir=images)
    if fmt == "transforms":
        return read_transforms(path, images_dir=images)
    raise SceneError(f"unknown format {fmt!r}; use one of {', '.join(FORMATS)}")


def import_capture(
    path: str | os.PathLike,
    format: str | None = None,
    images: str | None = None,
    copy: bool = False,
    out_dir: str | os.PathLike | None = None,
) -> Scene:
    """Import a capture. With ``out_dir``, write ``out_dir/scene.json`` (images referenced by relative path, or copied
    into ``out_dir/images/`` with ``copy=True``) and return the scene as read back and validated from there."""
    scene = read_capture(path, format, images)
    if out_dir is None:
        if copy:
            raise SceneError("copying images needs an output folder (-o SCENE_DIR)")
        return scene
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SceneError(f"{out} exists and is not a folder; give a folder for the scene")
    try:
        out.mkdir(parents=True, exist_ok=True)
        if copy:
            scene = copy_images(scene, out / "images")
        write_scene(scene, out)
    except OSError as exc:
        raise SceneError(f"cannot write the scene to {out} ({exc.strerror or exc}); choose another -o folder") from None
    return read_scene(out)


def copy_images(scene: Scene, folder: Path) -> Scene:
    """Copy every image into ``folder`` (keeping sub-folders of the names, or numbering clashes) and re-root the
    scene."""
    from tqdm import tqdm

    folder.mkdir(parents=True, exist_ok=True)
    used: set[str] = set()
    for i in tqdm(range(len(scene.views)), desc="copy images", unit="img", leave=False, disable=len(scene.views) < 50):
        view = scene.views[i]
        src = scene.image_path(i)
        name = Path(view.name)
        # "images_8/a.png" -> "a.png", "images/sub/a.png" -> "sub/a.png", an absolute path -> its file name
        rel = Path(*name.parts[1:]).as_posix() if not name.is_absolute() and len(name.parts) > 1 else name.name
        candidate, k = rel, 1
        while candidate in used:
            candidate = Path(rel).with_name(f"{Path(rel).stem}_{k}{Path(rel).suffix}").as_posix()
            k += 1
        used.add(candidate)
        dst = folder / candidate
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.resolve() != dst.resolve():
            shutil.copy2(src, dst)
        view.name = str(dst.resolve())
    scene.root = folder.parent
    return scene


__all__ = ["import_capture", "detect_format", "read_capture", "read_llff", "read_colmap", "read_transforms", "FORMATS"]
