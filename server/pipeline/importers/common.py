"""Helpers shared by the importers: finding image files, matching their sizes, clear errors."""

from __future__ import annotations

import os
from pathlib import Path
from typing import overload

from server.errors import SceneError
from server.pipeline import image_files


def list_images(folder: Path) -> list[Path]:
    """Image files directly inside ``folder``, sorted by name (the order LLFF and COLMAP use)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(f"image folder {folder} does not exist")
    return image_files.list_images(folder, recursive=False)


@overload
def resolve_folder(base: Path, name: None) -> None: ...
@overload
def resolve_folder(base: Path, name: str | os.PathLike) -> Path: ...
def resolve_folder(base: Path, name: str | os.PathLike | None) -> Path | None:
    """``name`` as given (absolute, or relative to the working directory) or relative to ``base``."""
    if name is None:
        return None
    path = Path(name)
    if path.is_absolute():
        return path
    if (base / path).exists():
        return base / path
    return path if path.exists() else base / path


def scale_factor(stored: tuple[int, int], actual: tuple[int, int], what: str) -> tuple[float, float]:
    """(sx, sy) taking a camera of size ``stored`` (w, h) to the actual image size, or an error when the
    aspect ratio differs by more than a rounding pixel (a wrong image folder, or rotated images)."""
    (W, H), (w, h) = stored, actual
    sx, sy = w / W, h / H
    # a resized image is rounded to whole pixels: allow one pixel of slack on each side
    if abs(sx * H - h) > 1.0 + 1e-9 and abs(sy * W - w) > 1.0 + 1e-9:
        raise SceneError(
            f"{what} is {w}x{h} but its camera is {W}x{H} (a different aspect ratio); "
            f"choose the matching image folder with --images"
        )
    return sx, sy
