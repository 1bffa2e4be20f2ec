"""Heat-maps and contact sheets drawn with OpenCV + numpy (no plotting library needed).

``heatmap_image`` shows the score over the candidate grid (the mean camera's x right, y down, as seen from behind the
mean camera), hatches cells without a valid candidate, marks the basis view positions and the best pose, and adds a
colour bar. ``contact_sheet`` tiles the top-k renderings with their scores.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

FONT = cv2.FONT_HERSHEY_SIMPLEX
BG = (255, 255, 255)
INK = (30, 30, 30)
HATCH_BG = (215, 215, 215)
HATCH_INK = (140, 140, 140)
BEST = (230, 40, 40)


@dataclass
class Panel:
    """One heat-map: ``values[row, col]`` (NaN = no valid candidate) on axis coordinates ``xs`` (cols), ``ys``
    (rows)."""

    values: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    title: str
    x_label: str
    y_label: str
    points: np.ndarray | None = None  # (M, 2) axis coordinates of the basis views, drawn as white dots
    best: tuple[float, float] | None = None  # axis coordinates of the best pose, drawn as a red star
    x_fmt: str = "{:+.2f}"
    y_fmt: str = "{:+.2f}"
    # (M,) the captured poses' own (rendered) scores: their dots are filled with that colour (NaN: white); on a sparse
    # capture, where few grid cells are within the renderer's reach, they are most of what the map can show
    point_values: np.ndarray | None = None


def colormap(values01: ArrayLike) -> np.ndarray:
    """RGB uint8 (..., 3) of values (an array or one number) in [0, 1] through OpenCV's viridis map."""
    v = np.clip(np.nan_to_num(np.asarray(values01, dtype=np.float64)), 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0, ::-1]
    return lut[np.round(v * 255).astype(int)]


def _text(img, text, org, scale=0.45, color=INK, thickness=1, anchor="left"):
    (w, h), _ = cv2.getTextSize(text, FONT, scale, thickness)
    x, y = org
    if anchor == "center":
        x -= w // 2
    elif anchor == "right":
        x -= w
    cv2.putText(img, text, (int(x), int(y)), FONT, scale, color, thickness, cv2.LINE_AA)
    return w, h


def _hatch(tile: np.ndarray, spacing: int = 7) -> None:
    tile[:] = HATCH_BG
    h, w = tile.shape[:2]
    for k in range(-h, w, spacing):
        cv2.line(tile, (k, h), (k + h, 0), HATCH_INK, 1, cv2.LINE_AA)


UNSEEN_COVERAGE = 0.5  # below this no photo's MPI sees a pixel (the renderer's fill threshold)


def mark_unseen(rgb: np.ndarray, coverage: np.ndarray, threshold: float = UNSEEN_COVERAGE) -> np.ndarray:
    """A rendering with the pixels no photo saw (``coverage`` below ``threshold``) hatched at half strength, as the
    heat-map hatches what was not rendered: the renderer fills them smoothly, and nobody should take the fill for
    the scene. Covered pixels are left as they are."""
    unseen = np.asarray(coverage) < threshold
    if not unseen.any():
        return rgb
    hatch = np.empty_like(rgb)
    _hatch(hatch)
    out = rgb.copy()
    out[unseen] = ((rgb[unseen].astype(np.uint16) + hatch[unseen]) // 2).astype(np.uint8)
    return out


def _star(img, center, radius, color, outline=(255, 255, 255)):
    cx, cy = center
    angles = np.pi / 2 + np.arange(10) * np.pi / 5
    r = np.where(np.arange(10) % 2 == 0, radius, radius * 0.45)
    pts = np.stack([cx + r * np.cos(angles), cy - r * np.sin(angles)], axis=1).round().astype(np.int32)
    cv2.fillPoly(img, [pts], color, cv2.LINE_AA)
    cv2.polylines(img, [pts], True, outline, 2, cv2.LINE_AA)


def _axis_to_px(coord: float, axis: np.ndarray, origin: int, cell: int) -> float:
    """Pixel of an axis coordinate; cell centres sit at the axis values (linear in between, extrapolated outside)."""
    if len(axis) < 2:
        return origin + cell / 2
    return origin + cell / 2 + (coord - axis[0]) / (axis[1] - axis[0]) * cell


def draw_panel(panel: Panel, vmin: float, vmax: float, cell: int = 56) -> np.ndarray:
    """One heat-map panel with its axes as an RGB image."""
    values = np.asarray(panel.values, dtype=np.float64)
    rows, cols = values.shape
    left, top, right, bottom = 64, 34, 14, 46
    H, W = top + rows * cell + bottom, left + cols * cell + right
    img = np.full((H, W, 3), BG, np.uint8)
    span = max(vmax - vmin, 1e-9)
    for r in range(rows):
        for c in range(cols):
            y0, x0 = top + r * cell, left + c * cell
            tile = img[y0 : y0 + cell, x0 : x0 + cell]
            v = values[r, c]
            if np.isfinite(v):
                rgb = colormap((v - vmin) / span)
                tile[:] = rgb
                lum = 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]
                if cell >= 40:
                    _text(
                        tile,
                        f"{v:.2f}",
                        (cell // 2, 14),
                        0.36,
                        (0, 0, 0) if lum > 128 else (255, 255, 255),
                        anchor="center",
                    )
            else:
                _hatch(tile)
    cv2.rectangle(img, (left - 1, top - 1), (left + cols * cell, top + rows * cell), INK, 1)
    _text(img, panel.title, (left, 22), 0.55, thickness=1)
    xs, ys = np.asarray(panel.xs), np.asarray(panel.ys)
    every_x = max(1, int(np.ceil(cols / 6)))
    for c in range(0, cols, every_x):
        _text(
            img, panel.x_fmt.format(xs[c]), (left + c * cell + cell // 2, top + rows * cell + 15), 0.36, anchor="center"
        )
    every_y = max(1, int(np.ceil(rows / 8)))
    for r in range(0, rows, every_y):
        _text(img, panel.y_fmt.format(ys[r]), (left - 6, top + r * cell + cell // 2 + 4), 0.36, anchor="right")
    _text(img, panel.x_label, (left + cols * cell // 2, H - 10), 0.42, anchor="center")
    ylab = np.full((20, rows * cell, 3), BG, np.uint8)
    _text(ylab, panel.y_label, (rows * cell // 2, 14), 0.42, anchor="center")
    img[top : top + rows * cell, 2:22] = np.rot90(ylab, 1)[: rows * cell]

    def inside(px, py):  # markers are drawn only inside the plotting area
        return left <= px < left + cols * cell and top <= py < top + rows * cell

    if panel.points is not None:
        points = np.asarray(panel.points).reshape(-1, 2)
        fill = (
            np.full(len(points), np.nan)
            if panel.point_values is None
            else np.asarray(panel.point_values, dtype=np.float64).reshape(len(points))
        )
        for (x, y), v in zip(points, fill):
            px, py = _axis_to_px(x, xs, left, cell), _axis_to_px(y, ys, top, cell)
            if inside(px, py):
                colour = (255, 255, 255) if not np.isfinite(v) else tuple(int(c) for c in colormap((v - vmin) / span))
                radius = 3 if not np.isfinite(v) else 5
                cv2.circle(img, (int(round(px)), int(round(py))), radius + 2, (0, 0, 0), -1, cv2.LINE_AA)
                cv2.circle(img, (int(round(px)), int(round(py))), radius, colour, -1, cv2.LINE_AA)
    if panel.best is not None:
        px, py = _axis_to_px(panel.best[0], xs, left, cell), _axis_to_px(panel.best[1], ys, top, cell)
        if inside(px, py):
            _star(img, (px, py), 13, BEST)
    return img


def colour_bar(vmin: float, vmax: float, height: int, label: str = "overall score") -> np.ndarray:
    """A vertical colour bar with ticks, ``height`` pixels tall."""
    W, top, bottom, bar_w = 84, 34, 46, 18
    img = np.full((height, W, 3), BG, np.uint8)
    h = max(height - top - bottom, 10)
    ramp = colormap(np.linspace(1, 0, h))[:, None, :].repeat(bar_w, axis=1)
    img[top : top + h, 8 : 8 + bar_w] = ramp
    cv2.rectangle(img, (7, top - 1), (8 + bar_w, top + h), INK, 1)
    for k in range(5):
        f = k / 4
        y = int(round(top + (1 - f) * (h - 1)))
        cv2.line(img, (8 + bar_w, y), (12 + bar_w, y), INK, 1)
        _text(img, f"{vmin + f * (vmax - vmin):.3f}", (15 + bar_w, y + 4), 0.36)
    _text(img, label, (4, 22), 0.4)
    return img


STAR_NOTE = (
    "the star need not be the brightest cell: refinement searches between cells,",
    "and the finalists are scored again under jitter, faithful renderings only",
)


def legend(width: int) -> np.ndarray:
    img = np.full((26, width, 3), BG, np.uint8)
    x = 10
    cv2.circle(img, (x + 5, 13), 5, (0, 0, 0), -1, cv2.LINE_AA)
    cv2.circle(img, (x + 5, 13), 3, (255, 255, 255), -1, cv2.LINE_AA)
    w, _ = _text(img, "your photo's pose (filled: its rendering's score)", (x + 16, 18), 0.4)
    x += 30 + w
    _star(img, (x + 8, 13), 9, BEST)
    w, _ = _text(img, "recommended pose", (x + 22, 18), 0.4)
    x += 40 + w
    _hatch(img[5:21, x : x + 18])
    _text(img, "no valid candidate (holes, or beyond the renderer's reach)", (x + 24, 18), 0.4)
    # why the star may sit off the brightest cell: the heat-map shows the first pass, the star the decision
    why = np.full((34, width, 3), BG, np.uint8)
    for k, line in enumerate(STAR_NOTE):
        _text(why, line, (10, 12 + 15 * k), 0.36)
    return np.concatenate([img, why], axis=0)


def heatmap_image(panels: list[Panel], cell: int = 56) -> np.ndarray:
    """Panels side by side sharing one colour scale, a colour bar and a legend; RGB uint8."""
    finite = np.concatenate(
        [np.asarray(p.values, dtype=np.float64).ravel() for p in panels]
        + [np.asarray(p.point_values, dtype=np.float64).ravel() for p in panels if p.point_values is not None]
    )
    finite = finite[np.isfinite(finite)]
    vmin, vmax = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)
    if vmax - vmin < 1e-6:
        vmin, vmax = vmin - 0.005, vmax + 0.005
    drawn = [draw_panel(p, vmin, vmax, cell) for p in panels]
    height = max(d.shape[0] for d in drawn)
    drawn = [np.pad(d, ((0, height - d.shape[0]), (0, 0), (0, 0)), constant_values=255) for d in drawn]
    body = np.concatenate(drawn + [colour_bar(vmin, vmax, height)], axis=1)
    return np.concatenate([body, legend(body.shape[1])], axis=0)


def contact_sheet(images: list[np.ndarray], captions: list[str], columns: int = 3, tile_width: int = 256) -> np.ndarray:
    """Tiles of RGB images, each with a caption strip under it; RGB uint8."""
    if not images:
        img = np.full((60, 320, 3), BG, np.uint8)
        _text(img, "no candidates", (10, 35), 0.6)
        return img
    tiles = []
    for im, cap in zip(images, captions):
        h = int(round(im.shape[0] * tile_width / im.shape[1]))
        t = cv2.resize(
            im, (tile_width, h), interpolation=cv2.INTER_AREA if im.shape[1] > tile_width else cv2.INTER_LINEAR
        )
        strip = np.full((24, tile_width, 3), BG, np.uint8)
        _text(strip, cap, (6, 17), 0.45)
        tiles.append(np.concatenate([t, strip], axis=0))
    th = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, th - t.shape[0]), (0, 0), (0, 0)), constant_values=255) for t in tiles]
    columns = max(1, min(columns, len(tiles)))
    rows = []
    pad = 6
    for r in range(0, len(tiles), columns):
        row = tiles[r : r + columns]
        row += [np.full_like(tiles[0], 255)] * (columns - len(row))
        row = [np.pad(t, ((pad, pad), (pad, pad), (0, 0)), constant_values=255) for t in row]
        rows.append(np.concatenate(row, axis=1))
    return np.concatenate(rows, axis=0)


def write_png(path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG (raises if OpenCV cannot)."""
    ok, data = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"cannot encode {path}")
    with open(path, "wb") as f:
        f.write(data.tobytes())


def png_bytes(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError("cannot encode PNG")
    return data.tobytes()


def jpeg_bytes(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, data = cv2.imencode(
        ".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise OSError("cannot encode JPEG")
    return data.tobytes()
