"""The basis-view capture plan: how many views, where, facing which way, in which order, and which are done.

LLFF's prescriptive sampling bound ``W / sqrt(N) <= 80 z_min / S`` (W: render width in pixels, z_min: closest scene
depth, S: side of the view space, both in metres) gives ``N = ceil((W S / (80 z_min))^2)`` views; W=480, z_min=2, S=2 ->
36. The views lie on a rows x cols grid in the vertical plane through the starting camera, facing the subject (which
is ``subject_distance_m`` ahead along the starting view), levelled by gravity (no roll), visited in a serpentine.
All poses are the phone's ``world_from_cam`` (OpenGL camera, y-up gravity world, metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from guidance.frames import as_matrix4, column_major_from_matrix, matrix_from_column_major
from guidance.rotations import look_rotation

PLAN_FORMAT = "vantage.plan/1"


def basis_view_count(width_px: float, z_min_m: float, side_m: float, min_views: int = 4, max_views: int = 100) -> int:
    """Number of basis views ``ceil((W S / (80 z_min))^2)`` clamped to ``[min_views, max_views]``."""
    if not (width_px > 0 and z_min_m > 0 and side_m > 0):
        raise ValueError("width_px, z_min_m and side_m must be positive")
    n = math.ceil((width_px * side_m / (80.0 * z_min_m)) ** 2 - 1e-9)
    return int(min(max(n, min_views), max_views))


def grid_shape(n_views: int, aspect: float = 1.0) -> tuple[int, int]:
    """(rows, cols) with rows * cols >= n_views, cols / rows close to ``aspect`` (width / height of the view space)."""
    cols = max(1, math.ceil(math.sqrt(n_views * aspect) - 1e-9))
    rows = max(1, math.ceil(n_views / cols - 1e-9))
    return rows, cols


def serpentine(rows: int, cols: int) -> list[tuple[int, int]]:
    """(row, col) visiting order: row 0 left to right, row 1 right to left, ... (no long walks back)."""
    order: list[tuple[int, int]] = []
    for r in range(rows):
        cs = range(cols) if r % 2 == 0 else range(cols - 1, -1, -1)
        order.extend((r, c) for c in cs)
    return order


def levelled_look_at(center, subject, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Phone-convention (OpenGL) ``world_from_cam`` 4x4 at ``center`` looking at ``subject`` with no roll."""
    c = np.asarray(center, dtype=np.float64)
    right, _, forward = look_rotation(np.asarray(subject, dtype=np.float64) - c, up)  # OpenCV camera axes
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = right, np.cross(right, forward), -forward, c  # OpenGL: y up, -z forward
    return M


@dataclass
class PlanCell:
    """One basis view to capture: its place in the path (``index``), its grid position and the target pose."""

    index: int
    row: int
    col: int
    world_from_cam: np.ndarray  # 4x4, phone (OpenGL) convention

    def to_json(self) -> dict:
        return {
            "index": self.index,
            "row": self.row,
            "col": self.col,
            "world_from_cam": self.world_from_cam.tolist(),
            "ar_world_from_cam": column_major_from_matrix(self.world_from_cam),
        }


@dataclass
class CapturePlan:
    """A grid of basis views facing the subject, in serpentine order, and the rule for calling a cell done."""

    n_views: int
    rows: int
    cols: int
    side_m: float
    height_m: float
    subject_world: np.ndarray
    start_world_from_cam: np.ndarray
    cells: list[PlanCell] = field(default_factory=list)
    width_px: int = 480
    z_min_m: float = 2.0
    done_radius_m: float = 0.1
    done_angle_deg: float = 10.0

    def coverage(self, captured_world_from_cams) -> dict:
        """Which cells are done: a cell is done when a captured pose lies within ``done_radius_m`` of it and looks
        within ``done_angle_deg`` of its direction. ``next`` is the first cell along the path not yet done."""
        caps = [as_matrix4(m) for m in captured_world_from_cams]
        done = []
        if caps:
            C = np.stack([m[:3, 3] for m in caps])
            F = np.stack([-m[:3, 2] for m in caps])
            cos_lim = math.cos(math.radians(self.done_angle_deg))
            for cell in self.cells:
                near = np.linalg.norm(C - cell.world_from_cam[:3, 3], axis=1) <= self.done_radius_m
                facing = F @ (-cell.world_from_cam[:3, 2]) >= cos_lim
                if np.any(near & facing):
                    done.append(cell.index)
        done_set = set(done)
        nxt = next((c.index for c in self.cells if c.index not in done_set), None)
        return {"done": sorted(done), "total": len(self.cells), "next": nxt}

    def cell(self, index: int) -> PlanCell:
        return self.cells[index]

    def to_json(self) -> dict:
        return {
            "format": PLAN_FORMAT,
            "n_views": self.n_views,
            "rows": self.rows,
            "cols": self.cols,
            "side_m": self.side_m,
            "height_m": self.height_m,
            "width_px": self.width_px,
            "z_min_m": self.z_min_m,
            "done_radius_m": self.done_radius_m,
            "done_angle_deg": self.done_angle_deg,
            "subject_world": [float(v) for v in self.subject_world],
            "start_ar_world_from_cam": column_major_from_matrix(self.start_world_from_cam),
            "cells": [c.to_json() for c in self.cells],
        }

    @classmethod
    def from_json(cls, doc: dict) -> "CapturePlan":
        if not isinstance(doc, dict) or doc.get("format") != PLAN_FORMAT:
            raise ValueError(f"not a {PLAN_FORMAT} document; pass what CapturePlan.to_json() returned")
        cells = [
            PlanCell(int(c["index"]), int(c["row"]), int(c["col"]), np.asarray(c["world_from_cam"], dtype=np.float64))
            for c in doc["cells"]
        ]
        return cls(
            n_views=int(doc["n_views"]),
            rows=int(doc["rows"]),
            cols=int(doc["cols"]),
            side_m=float(doc["side_m"]),
            height_m=float(doc["height_m"]),
            subject_world=np.asarray(doc["subject_world"], dtype=np.float64),
            start_world_from_cam=matrix_from_column_major(doc["start_ar_world_from_cam"]),
            cells=cells,
            width_px=int(doc["width_px"]),
            z_min_m=float(doc["z_min_m"]),
            done_radius_m=float(doc["done_radius_m"]),
            done_angle_deg=float(doc["done_angle_deg"]),
        )


def make_plan(
    start_world_from_cam,
    subject_distance_m: float = 2.0,
    side_m: float = 2.0,
    width_px: int = 480,
    *,
    z_min_m: float | None = None,
    height_m: float | None = None,
    n_views: int | None = None,
    min_views: int = 4,
    max_views: int = 100,
    done_radius_m: float | None = None,
    done_angle_deg: float = 10.0,
) -> CapturePlan:
    """Capture plan from the phone's starting pose (4x4 or 16 column-major numbers, phone convention).

    The subject is ``subject_distance_m`` along the starting view; ``z_min_m`` (closest scene depth, default the
    subject distance) and ``side_m`` give the view count (``n_views`` overrides it). The grid spans ``side_m``
    horizontally and ``height_m`` vertically (default ``min(side_m, 1.0)``: a person cannot reach 2 m of height),
    centred on the starting camera, with as many columns per row as the aspect asks (rows x cols >= N: a few extra
    cells when N does not fill a rectangle); cells sit at the centres of equal sub-rectangles. ``done_radius_m``
    defaults to 40% of the smaller cell spacing.
    """
    start = as_matrix4(start_world_from_cam)
    if not subject_distance_m > 0:
        raise ValueError("subject_distance_m must be positive")
    z_min = float(z_min_m if z_min_m is not None else subject_distance_m)
    height = float(height_m if height_m is not None else min(side_m, 1.0))
    if not (side_m > 0 and height > 0):
        raise ValueError("side_m and height_m must be positive")
    n = int(n_views) if n_views is not None else basis_view_count(width_px, z_min, side_m, min_views, max_views)
    rows, cols = grid_shape(n, side_m / height)
    c0 = start[:3, 3]
    f0 = -start[:3, 2] / np.linalg.norm(start[:3, 2])
    subject = c0 + subject_distance_m * f0
    # levelled frame of the grid plane: horizontal right and gravity up, facing the subject's heading
    h = np.array([f0[0], 0.0, f0[2]])
    if np.linalg.norm(h) < 1e-6:  # starting straight down/up: use the phone's top edge as the heading
        y = start[:3, 1] * (1.0 if f0[1] < 0 else -1.0)
        h = np.array([y[0], 0.0, y[2]])
    h /= np.linalg.norm(h)
    right = np.array([-h[2], 0.0, h[0]])
    up = np.array([0.0, 1.0, 0.0])
    dx, dy = side_m / cols, height / rows
    cells = []
    for i, (r, c) in enumerate(serpentine(rows, cols)):
        x = -side_m / 2 + (c + 0.5) * dx
        y = height / 2 - (r + 0.5) * dy  # row 0 at the top
        center = c0 + x * right + y * up
        cells.append(PlanCell(i, r, c, levelled_look_at(center, subject)))
    radius = float(done_radius_m) if done_radius_m is not None else 0.4 * min(dx, dy)
    return CapturePlan(
        n_views=n,
        rows=rows,
        cols=cols,
        side_m=float(side_m),
        height_m=height,
        subject_world=subject,
        start_world_from_cam=start,
        cells=cells,
        width_px=int(width_px),
        z_min_m=z_min,
        done_radius_m=radius,
        done_angle_deg=float(done_angle_deg),
    )
