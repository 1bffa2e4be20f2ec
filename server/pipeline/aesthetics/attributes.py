"""Named aesthetic attributes from classical estimators, each in [-1, 1] (negative = hurts the photograph).

The names follow AADB (Kong et al., ECCV 2016), whose 11 attributes the thesis reports, plus the composition rules robot
photographers use (golden ratio / spiral, no-middle, empty space <= 2/3, no subject at the edges). Every estimator is a
pure function of the image; they share one `Analysis` (grey, Lab, HSV, saliency and sharpness maps, the main subject,
faces) computed once at a small working size, so scoring many candidate views stays cheap. See docs/aesthetics.md for
the table.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

# The shared analysis lives in analysis.py (naturalness needs it too); these names stay importable from here.
from server.pipeline.aesthetics.analysis import WORK_SIZE as WORK_SIZE
from server.pipeline.aesthetics.analysis import Analysis, Subject, analyse, colourfulness
from server.pipeline.aesthetics.analysis import detect_faces as detect_faces
from server.pipeline.aesthetics.analysis import working_image as working_image
from server.pipeline.aesthetics.naturalness import naturalness

PHI = (1 + 5**0.5) / 2

AADB_ATTRIBUTES = (
    "balancing_element",
    "color_harmony",
    "content",
    "depth_of_field",
    "light",
    "motion_blur",
    "object_emphasis",
    "repetition",
    "rule_of_thirds",
    "symmetry",
    "vivid_color",
)
COMPOSITION_RULES = ("golden_ratio", "no_middle", "empty_space", "edge_subject")
QUALITY_ATTRIBUTES = ("naturalness",)  # natural-scene statistics with a read-out fitted on PARA (naturalness.py)
ATTRIBUTES = AADB_ATTRIBUTES + COMPOSITION_RULES + QUALITY_ATTRIBUTES


def _clip(v: float) -> float:
    return float(np.clip(v, -1.0, 1.0)) if np.isfinite(v) else 0.0


def _gauss(d: float, sigma: float) -> float:
    return math.exp(-0.5 * (d / sigma) ** 2)


# ---------------------------------------------------------------- AADB attributes


def balancing_element(a: Analysis) -> float:
    """Visual balance: saliency mass of the left vs the right half and of the top vs bottom (mirror-weighted). 1 =
    balanced."""
    if not a.subject.found:
        return 0.0
    s = a.saliency + 1e-6
    h, w = s.shape
    lr = abs(s[:, : w // 2].sum() - s[:, w - w // 2 :].sum()) / s.sum()
    tb = abs(s[: h // 2].sum() - s[h - h // 2 :].sum()) / s.sum()
    imbalance = 0.75 * lr + 0.25 * tb  # 0 .. 1
    return _clip(1.0 - 2.0 * min(1.0, imbalance / 0.5))


# Cohen-Or et al. (SIGGRAPH 2006) hue templates: (sector centre offset deg, width deg) lists, after Matsuda.
HUE_TEMPLATES: dict[str, list[tuple[float, float]]] = {
    "i": [(0, 18)],
    "V": [(0, 93.6)],
    "L": [(0, 18), (90, 79.2)],
    "I": [(0, 18), (180, 18)],
    "T": [(0, 180)],
    "Y": [(0, 93.6), (180, 18)],
    "X": [(0, 93.6), (180, 93.6)],
}


@lru_cache(maxsize=1)
def _template_costs() -> np.ndarray:
    """(templates * 72 rotations, 72 hue bins): arc distance (deg) from each 5-degree hue bin to the nearest sector of
    each rotated template; the harmony cost of a hue histogram is then one matrix product."""
    centres = np.arange(72) * 5.0 + 2.5
    rows = []
    for sectors in HUE_TEMPLATES.values():
        for rot in range(0, 360, 5):
            best = np.full(72, 180.0)
            for centre, width in sectors:
                c = (rot + centre) % 360
                d = np.abs((centres - c + 180) % 360 - 180)
                best = np.minimum(best, np.maximum(0.0, d - width / 2))
            rows.append(best)
    return np.asarray(rows, np.float32)


def color_harmony(a: Analysis) -> float:
    """Hue-template harmony after Cohen-Or et al. 2006: the smallest saturation-weighted mean distance of the hue
    histogram to any template (i, V, L, I, T, Y, X) at its best rotation (5-degree steps); 0 deg -> +1, >= 30 deg -> -1.
    Greyish images (little saturation) are 0 (no opinion)."""
    w = (a.hsv[..., 1] * a.hsv[..., 2]).ravel()
    if w.mean() < 0.05:
        return 0.0
    hist = np.bincount(np.minimum(71, (a.hsv[..., 0].ravel() / 5).astype(np.int64)), weights=w, minlength=72)
    best = float((_template_costs() @ hist.astype(np.float32)).min() / (hist.sum() + 1e-6))
    return _clip(1.0 - 2.0 * best / 30.0)


def content(a: Analysis) -> float:
    """Interesting content: a distinct subject (saliency contrast of the subject against the rest) or a face, and some
    structure (edge density) instead of an empty frame."""
    edges = float((a.sharpness > 1e-3).mean())
    structure = min(1.0, edges / 0.25)
    distinct = math.tanh(max(0.0, a.subject.strength - 1.0) / 1.5)
    face = 1.0 if a.faces else 0.0
    return _clip(2.0 * max(face, 0.6 * distinct + 0.4 * structure) - 1.0)


def depth_of_field(a: Analysis) -> float:
    """Shallow depth of field isolating a subject: ratio of sharpness inside the sharpest region (top 15 % of the
    sharpness map) to the rest, in log10; needs something sharp. A uniformly sharp or uniformly soft image is about 0 or
    negative."""
    s = a.sharpness[::3, ::3].ravel()  # the map is a 9x9 box average: subsampling loses nothing
    if s.max() < 1e-5:
        return -1.0
    hi = float(np.quantile(s, 0.85))
    top, rest = float(s[s >= hi].mean()), float(s[s < hi].mean()) if (s < hi).any() else float(s.mean())
    ratio = math.log10((top + 1e-6) / (rest + 1e-6))  # ~0.6 for uniform texture, 2+ for an isolated sharp subject
    sharp_enough = min(1.0, top / 0.02)
    return _clip((math.tanh((ratio - 1.0) / 0.6)) * sharp_enough - (1 - sharp_enough))


def light(a: Analysis) -> float:
    """Exposure and contrast: mean luminance near mid-grey, few clipped shadows/highlights, RMS contrast not flat."""
    L = a.lab[..., 0] / 100.0
    mean = float(L.mean())
    exposure = 1.0 - min(1.0, abs(mean - 0.5) / 0.35)
    clipped = float((L < 0.03).mean() + (L > 0.97).mean())
    contrast = float(L.std())
    c_score = min(1.0, contrast / 0.18)
    score = 0.5 * exposure + 0.3 * c_score + 0.2 * (1.0 - min(1.0, clipped / 0.3))
    return _clip(2.0 * score - 1.0)


def motion_blur(a: Analysis) -> float:
    """Unwanted blur, especially directional: image sharpness (90th percentile of local Laplacian energy) and the
    coherence of the global structure tensor (motion blur smears along one direction). +1 = crisp, -1 = strongly
    (motion-)blurred."""
    sharp = float(np.quantile(a.sharpness[::3, ::3], 0.9))
    blurriness = 1.0 - math.tanh(sharp / 0.02)  # PARA photos: 0.02..0.16 sharp, ~0.002 after a 2.5 px blur
    gx, gy = a.gx, a.gy
    assert gx is not None and gy is not None  # analyse() computes them
    jxx, jyy, jxy = float((gx * gx).mean()), float((gy * gy).mean()), float((gx * gy).mean())
    coherence = math.sqrt((jxx - jyy) ** 2 + 4 * jxy**2) / (jxx + jyy + 1e-9)
    return _clip(1.0 - 2.0 * blurriness * (0.6 + 0.4 * coherence))


def object_emphasis(a: Analysis) -> float:
    """Emphasis on one object: saliency concentration (the share of saliency mass in the top 10 % of pixels) and the
    subject's contrast to its surroundings."""
    s = np.sort(a.saliency.ravel())[::-1]
    top = float(s[: max(1, len(s) // 10)].sum() / (s.sum() + 1e-6))  # 0.1 = uniform, ~0.5+ = concentrated
    return _clip(2.0 * min(1.0, max(0.0, top - 0.12) / 0.33) - 1.0)


def repetition(a: Analysis) -> float:
    """Repeated patterns: the highest secondary peak of the normalised 2D autocorrelation of the (zero-mean) grey image,
    outside the central lobe; 1 = a strongly periodic image."""
    n = 64
    g = cv2.resize(a.grey, (n, n), interpolation=cv2.INTER_AREA)
    g = g - cv2.GaussianBlur(g, (0, 0), 8)  # remove the illumination trend
    g = g - g.mean()
    win = np.outer(np.hanning(n), np.hanning(n)).astype(np.float32)
    f = np.fft.rfft2(g * win)
    ac = np.fft.fftshift(np.fft.irfft2(np.abs(f) ** 2, s=g.shape))
    if ac.max() <= 1e-9:
        return -1.0
    ac = ac / ac.max()
    c = n // 2
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(yy - c, xx - c)
    outside = ac[(r > 4) & (r < 27)]
    peak = float(outside.max()) if outside.size else 0.0
    return _clip(2.0 * min(1.0, peak / 0.5) - 1.0)


def _point_score(subject: Subject, points, lines, sigma: float = 0.09) -> float:
    x, y = subject.cx, subject.cy
    d_pt = min(math.hypot(x - px, y - py) for px, py in points)
    d_ln = min([abs(x - v) for v in lines] + [abs(y - v) for v in lines])
    return max(_gauss(d_pt, sigma), 0.5 * _gauss(d_ln, sigma / 2))


def rule_of_thirds(a: Analysis) -> float:
    """Main subject near a third-line intersection (1) or on a third line (0); far from both (e.g. dead centre) ->
    -1."""
    if not a.subject.found:
        return 0.0
    t = (1 / 3, 2 / 3)
    return _clip(2.0 * _point_score(a.subject, [(x, y) for x in t for y in t], t) - 1.0)


def symmetry(a: Analysis) -> float:
    """Left-right mirror symmetry: normalised cross-correlation of the (lightly blurred) grey image with its mirror
    image."""
    g = cv2.GaussianBlur(a.grey, (0, 0), 1.5)
    g = g - g.mean()
    m = g[:, ::-1]
    den = float(np.sqrt((g * g).sum() * (m * m).sum()))
    return _clip(float((g * m).sum()) / den) if den > 1e-9 else 1.0


def vivid_color(a: Analysis) -> float:
    """Vivid colour from Hasler-Suesstrunk colourfulness: M = 33 (moderate) -> 0, greyscale -> -1, M >= 80 -> about
    +1."""
    return _clip(math.tanh((colourfulness(a.rgb) - 33.0) / 25.0) * 1.05)


# ---------------------------------------------------------------- composition rules


def golden_ratio(a: Analysis) -> float:
    """Subject at a golden-section intersection (1/phi^2, 1/phi) or at a pole of the golden spiral (0.276 / 0.724: the
    limit of a golden rectangle's square subdivision, fitted to the frame) -> 1; far from all of them -> -1."""
    if not a.subject.found:
        return 0.0
    g = (1 - 1 / PHI, 1 / PHI)
    pole = (0.2764, 0.7236)
    points = [(x, y) for x in g for y in g] + [(x, y) for x in pole for y in pole]
    return _clip(2.0 * _point_score(a.subject, points, g) - 1.0)


def no_middle(a: Analysis) -> float:
    """Do not put the subject, or a strong horizon, dead in the middle: -1 at the centre, +1 from 1/6 of the frame
    away."""
    if not a.subject.found:
        return 0.0
    d = max(abs(a.subject.cx - 0.5), abs(a.subject.cy - 0.5))
    subject = min(1.0, d / (1 / 6))
    rows = np.abs(np.diff(cv2.GaussianBlur(a.grey, (0, 0), 1.0), axis=0)).mean(1)
    h = len(rows)
    peak = int(np.argmax(rows))
    strong = rows[peak] > 4 * (np.median(rows) + 1e-6) and rows[peak] > 0.03
    horizon_mid = strong and abs((peak + 1) / (h + 1) - 0.5) < 0.06
    return _clip(2.0 * subject - 1.0 - (0.8 if horizon_mid else 0.0))


def empty_space(a: Analysis) -> float:
    """Empty space (low texture and low saliency) should take no more than 2/3 of the frame: <= 2/3 -> +1, all empty ->
    -1."""
    texture = a.sharpness < max(2e-4, float(np.median(a.sharpness[::3, ::3])) * 0.25)
    empty = float((texture & (a.saliency < 0.25)).mean())
    return 1.0 if empty <= 2 / 3 else _clip(1.0 - 2.0 * (empty - 2 / 3) / (1 / 3))


def edge_subject(a: Analysis) -> float:
    """No subject cut by the frame edges: the share of the subject mask inside a 4 % border band; none -> +1."""
    if not a.subject.found:
        return 0.0
    m = a.subject.mask
    h, w = m.shape
    b = max(1, int(round(0.04 * min(h, w))))
    band = np.zeros_like(m)
    band[:b], band[-b:], band[:, :b], band[:, -b:] = True, True, True, True
    area = m.sum()
    if area == 0:
        return 1.0
    share = float((m & band).sum()) / float(area)
    return _clip(1.0 - 2.0 * min(1.0, share / 0.15))


ESTIMATORS = {
    "balancing_element": balancing_element,
    "color_harmony": color_harmony,
    "content": content,
    "depth_of_field": depth_of_field,
    "light": light,
    "motion_blur": motion_blur,
    "object_emphasis": object_emphasis,
    "repetition": repetition,
    "rule_of_thirds": rule_of_thirds,
    "symmetry": symmetry,
    "vivid_color": vivid_color,
    "golden_ratio": golden_ratio,
    "no_middle": no_middle,
    "empty_space": empty_space,
    "edge_subject": edge_subject,
}


def compute_attributes(rgb: np.ndarray, analysis: Analysis | None = None) -> dict[str, float]:
    """All named attributes of an RGB uint8 image, each in [-1, 1]."""
    a = analysis or analyse(rgb)
    out = {name: round(_clip(fn(a)), 4) for name, fn in ESTIMATORS.items()}
    nat = naturalness(a)  # None only when the bundled read-out file is missing
    if nat is not None:
        out["naturalness"] = round(_clip(nat), 4)
    return out


def content_type(a: Analysis) -> str:
    """'portrait' (a frontal face of at least ~1 % of the frame), 'architecture' (strong edges that are mostly straight
    horizontals / verticals: > 55 % of the strong-gradient pixels within 10 degrees of the axes, as walls, windows and
    facades give; random orientations give ~22 %), 'landscape' (a sky-like top third or > 30 % green) or 'other'."""
    h, w = a.grey.shape
    if any(fw * fh >= 0.01 * h * w for _, _, fw, fh in a.faces):
        return "portrait"
    assert a.gx is not None and a.gy is not None  # analyse() computes them
    mag = np.hypot(a.gx, a.gy)
    strong = mag > max(0.25, 0.5 * float(np.quantile(mag[::2, ::2], 0.9)))
    if strong.mean() > 0.03:
        ang = np.degrees(np.arctan2(a.gy[strong], a.gx[strong])) % 90.0
        axis_share = float(((ang < 10) | (ang > 80)).mean())
        if axis_share > 0.55:
            return "architecture"
    hue, sat, val = a.hsv[..., 0], a.hsv[..., 1], a.hsv[..., 2]
    top = slice(0, h // 3)
    sky = ((hue[top] > 180) & (hue[top] < 250) & (sat[top] > 0.15) & (val[top] > 0.35)) | (
        (sat[top] < 0.12) & (val[top] > 0.75)
    )
    green = (hue > 60) & (hue < 170) & (sat > 0.2) & (val > 0.15)
    if float(sky.mean()) > 0.35 or float(green.mean()) > 0.3:
        return "landscape"
    return "other"
