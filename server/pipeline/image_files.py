"""Which files are photos, and listing them: the one definition the importers, ``vantage poses`` and
``vantage recommend`` share (so a folder one of them accepts, the others accept too)."""

from __future__ import annotations

import os
from pathlib import Path

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")


def is_image_name(path: str | os.PathLike) -> bool:
    """Whether the file name has an image extension (any case)."""
    return Path(path).suffix.lower() in IMAGE_EXTENSIONS


def list_files(
    folder: str | os.PathLike, *, recursive: bool = True, exclude: str | os.PathLike | None = None
) -> list[Path]:
    """Files in ``folder`` (in its sub-folders too when ``recursive``), sorted; hidden files and folders (a name
    starting with ".") and anything inside ``exclude`` left out. An empty list when ``folder`` is no folder."""
    root = Path(folder)
    if not root.is_dir():
        return []
    skip = Path(exclude).resolve() if exclude is not None else None
    candidates = root.rglob("*") if recursive else root.iterdir()
    return sorted(
        p
        for p in candidates
        if p.is_file()
        and not any(part.startswith(".") for part in p.relative_to(root).parts)
        and not (skip is not None and p.resolve().is_relative_to(skip))
    )


def list_images(
    folder: str | os.PathLike, *, recursive: bool = True, exclude: str | os.PathLike | None = None
) -> list[Path]:
    """The image files among ``list_files(folder, ...)`` (by extension; nothing is decoded)."""
    return [p for p in list_files(folder, recursive=recursive, exclude=exclude) if is_image_name(p)]
