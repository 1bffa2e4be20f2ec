"""The photos structure from motion may use: every decodable image of a folder, and what was skipped, with why."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from server.errors import VantageError
from server.pipeline.image_files import IMAGE_EXTENSIONS, is_image_name, list_files

__all__ = ["IMAGE_EXTENSIONS", "MIN_IMAGE_SIDE", "ImageSet", "list_images"]
MIN_IMAGE_SIDE = 32


@dataclass
class ImageSet:
    """The usable images of a folder (names relative to ``folder``, sorted) and what was skipped, with why."""

    folder: Path
    names: list[str]
    sizes: dict[str, tuple[int, int]]
    skipped: list[dict]


def list_images(images_dir: str | os.PathLike, stages=None, exclude=None) -> ImageSet:
    """Every decodable image in ``images_dir`` (recursively, sorted by name, hidden files and the ``exclude``
    folder left out); non-images, corrupt files, tiny images and identical duplicates are skipped and listed with
    a reason. ``stages`` (a `server.pipeline.pose_stages.Stages`) shows the check as its "images" stage."""
    from PIL import Image

    folder = Path(images_dir)
    if not folder.is_dir():
        raise VantageError(f"image folder {folder} does not exist; give a folder of photos")
    files = list_files(folder, exclude=exclude)
    if stages:
        stages.start("images", len(files), "checking images")
    names: list[str] = []
    sizes: dict[str, tuple[int, int]] = {}
    skipped: list[dict] = []
    seen: dict[str, str] = {}  # pixel digest -> the first image with these pixels
    for path in files:
        name = path.relative_to(folder).as_posix()
        if stages:
            stages.update()
        if not is_image_name(path):
            skipped.append({"name": name, "reason": "not an image file"})
            continue
        try:
            with Image.open(path) as im:
                im.load()  # decodes everything: a truncated or corrupt file fails here
                size = im.size
                pixels = np.asarray(im.convert("RGB"))
        except Exception as exc:  # PIL raises many types for corrupt data
            skipped.append({"name": name, "reason": f"cannot be decoded ({type(exc).__name__}: {exc})"[:200]})
            continue
        if min(size) < MIN_IMAGE_SIDE:
            skipped.append({"name": name, "reason": f"too small ({size[0]}x{size[1]})"})
            continue
        digest = hashlib.sha1(pixels.tobytes()).hexdigest()
        if digest in seen:
            skipped.append({"name": name, "reason": f"identical duplicate of {seen[digest]}"})
            continue
        seen[digest] = name
        names.append(name)
        sizes[name] = size
    return ImageSet(folder, names, sizes, skipped)


def describe_skipped(skipped: list[dict], limit: int = 3) -> str:
    """ "; skipped a.txt (not an image file), ..." for an error message ("" when nothing was skipped)."""
    if not skipped:
        return ""
    parts = [f"{s['name']} ({s['reason'].split(' (')[0]})" for s in skipped[:limit]]
    more = f" and {len(skipped) - limit} more" if len(skipped) > limit else ""
    return f"; skipped {', '.join(parts)}{more}"
