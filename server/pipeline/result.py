"""``result.json`` (``vantage.result/1``, see DESIGN.md): the document, its entries and writing it atomically.

DESIGN.md fixes the field names; this module only *adds* fields (``kind``, ``rating``, ``yaw_deg``, ... and a
``summary``), never renames them.
"""

from __future__ import annotations

import json
import math
import os
import platform
import tempfile
from importlib import metadata
from pathlib import Path

import numpy as np

RESULT_FORMAT = "vantage.result/1"
RESULT_FILE = "result.json"
STAGES = ("poses", "mpi", "render", "score", "refine", "report")


def _num(x, digits: int = 6):
    x = float(x)
    return round(x, digits) if math.isfinite(x) else None


def _matrix(m, digits: int = 9) -> list:
    return [[_num(v, digits) for v in row] for row in np.asarray(m, dtype=np.float64)]


def _attributes(attrs: dict | None) -> dict:
    return {str(k): _num(v) for k, v in (attrs or {}).items()}


def pose_entry(
    cam_from_world,
    K,
    width: int,
    height: int,
    assessment,
    coverage: float,
    ar_world_from_cam: list[float] | None = None,
    **extra,
) -> dict:
    """A ``best`` / ``top`` entry: pose + camera + score + attributes (+ the AR pose when the scene has a phone
    frame)."""
    entry = {
        "cam_from_world": _matrix(np.asarray(cam_from_world)[:3]),
        "K": _matrix(K),
        "width": int(width),
        "height": int(height),
        "overall": _num(assessment.overall),
        "rating": int(assessment.rating),
        "attributes": _attributes(assessment.attributes),
        "coverage": _num(coverage, 4),
    }
    contributions = getattr(assessment, "contributions", None)
    if contributions:
        entry["contributions"] = _attributes(contributions)
    if ar_world_from_cam is not None:
        entry["ar_world_from_cam"] = [_num(v, 9) for v in ar_world_from_cam]
    entry.update(extra)
    return entry


def candidate_entry(cam_from_world, overall: float, coverage: float, valid: bool, grid=None, **extra) -> dict:
    """One element of ``candidates``; ``grid`` is ``[row, col]`` on the grid, or None off it."""
    entry = {
        "cam_from_world": _matrix(np.asarray(cam_from_world)[:3]),
        "overall": _num(overall),
        "coverage": _num(coverage, 4),
        "valid": bool(valid),
        "grid": None if grid is None else [int(grid[0]), int(grid[1])],
    }
    entry.update(extra)
    return entry


def basis_entry(name: str, assessment, index: int | None = None, **extra) -> dict:
    entry = {
        "name": name,
        "overall": _num(assessment.overall),
        "rating": int(assessment.rating),
        "attributes": _attributes(assessment.attributes),
    }
    if index is not None:
        entry["index"] = int(index)
    entry.update(extra)
    return entry


def package_versions() -> dict:
    """Versions of Vantage and the packages whose behaviour shapes the result."""
    out = {"python": platform.python_version()}
    for name, dist in (
        ("vantage", "vantage"),
        ("numpy", "numpy"),
        ("torch", "torch"),
        ("onnxruntime", "onnxruntime"),
        ("opencv", "opencv-contrib-python-headless"),
        ("pycolmap", "pycolmap"),
    ):
        try:
            out[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def result_document(
    best: dict, top: list[dict], candidates: list[dict], best_basis: dict, timings: dict, versions: dict, **extra
) -> dict:
    """The whole ``vantage.result/1`` document, in DESIGN.md's key order; ``extra`` keys come after."""
    doc = {
        "format": RESULT_FORMAT,
        "best": best,
        "top": top,
        "candidates": candidates,
        "best_basis": best_basis,
        "timings": {k: _num(timings.get(k, 0.0), 3) for k in STAGES}
        | {k: _num(v, 3) for k, v in timings.items() if k not in STAGES},
        "versions": versions,
    }
    doc.update(extra)
    return doc


def write_json_atomic(path: str | os.PathLike, doc: dict) -> Path:
    """Write JSON so a reader sees the old file, or the whole new one, never half of it."""
    path = Path(path)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, prefix=f".{path.name}.", suffix=".tmp", delete=False) as tmp:
        json.dump(doc, tmp, indent=1, allow_nan=False)
        tmp.write("\n")
    os.replace(tmp.name, path)
    return path


def read_result(path: str | os.PathLike) -> dict:
    """Read a ``result.json`` (or the folder holding one) and check its format tag."""
    path = Path(path)
    if path.is_dir():
        path = path / RESULT_FILE
    doc = json.loads(path.read_text())
    if doc.get("format") != RESULT_FORMAT:
        raise ValueError(f"{path}: format must be {RESULT_FORMAT!r}, got {doc.get('format')!r}")
    return doc
