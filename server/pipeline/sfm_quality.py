"""Quality checks of a structure-from-motion model, so that a wrong model is reported, never passed on silently.

A model where every image registered can still be wrong (a mirrored or folded branch, repetitive texture, a focal
guess far off). These checks are pure functions of numbers taken from the model (no pycolmap here):
mean reprojection error, track length, points per view, orientation / position jumps between neighbours for an
ordered input, and the Sim(3) residual against AR poses of the same views.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from guidance.align import umeyama
from server.pipeline.geometry import camera_center, rotation_error_deg

# thresholds (documented in docs/poses.md)
MAX_REPROJ_PX = 1.5  # COLMAP models of sharp photos sit well under 1 px
MIN_TRACK_LENGTH = 2.5  # mean observations per 3D point
MIN_POINTS_PER_VIEW = 60  # median 3D points seen by a registered view
JUMP_FACTOR = 6.0  # a neighbour step this many times the median step is a jump ...
MIN_JUMP_DEG = 15.0  # ... when it is also at least this large (orientation)
MIN_JUMP_REL = 0.25  # ... or this fraction of the path's extent (position)
GAP_FACTOR = 2.5  # a step over this many typical numbering steps (deleted frames) may be that much larger
MAX_AR_RESIDUAL_REL = 0.05  # Sim(3) RMS residual to the AR centres / their extent
VIEW_GRAPH_MAX_PX = 4.0  # a verified match agrees with the model when its epipolar / rotation transfer error is below
VIEW_GRAPH_PAIR_AGREES = 0.5  # a pair agrees when at least this share of its verified matches do
VIEW_GRAPH_MIN_PAIRS = 2  # a view is judged on at least this many pairs ...
VIEW_GRAPH_VIEW_AGREES = 0.5  # ... and is an outlier when fewer than this share of them agree
CONFIRM_MIN_INLIERS = 100  # a neighbour jump bridged by pairs with this many verified matches ...
CONFIRM_MIN_PAIRS = 2  # ... at least this many of them ...
CONFIRM_SHARE = 0.9  # ... agreeing (this share of their matches explained by the model) ...
CONFIRM_WEIGHT = 0.8  # ... for this share of their inliers, is a real step (a cut), not a fold


@dataclass
class Quality:
    """Numbers and verdict of one model; ``reasons`` says why it is unreliable (empty when reliable)."""

    registered: int
    total: int
    mean_reprojection_error_px: float
    mean_track_length: float
    points: int
    points_per_view_median: float
    points_per_view_min: int
    neighbour_jumps: list[dict] = field(default_factory=list)
    ar_residual_rel: float | None = None
    view_graph_outliers: list[str] = field(default_factory=list)
    view_graph_pairs: int = 0
    confirmed_steps: list[dict] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)

    @property
    def reliable(self) -> bool:
        return not self.reasons

    @property
    def registered_fraction(self) -> float:
        return self.registered / self.total if self.total else 0.0

    def score(self) -> tuple:
        """Higher is better: registered views first, then a reliable verdict, then fewer problems, then precision."""
        return (self.registered, self.reliable, -len(self.reasons), -self.mean_reprojection_error_px)

    def to_json(self) -> dict:
        return {
            "reliable": self.reliable,
            "reasons": list(self.reasons),
            "registered": self.registered,
            "total": self.total,
            "mean_reprojection_error_px": _round(self.mean_reprojection_error_px),
            "mean_track_length": _round(self.mean_track_length),
            "points": int(self.points),
            "points_per_view_median": _round(self.points_per_view_median),
            "points_per_view_min": int(self.points_per_view_min),
            "neighbour_jumps": self.neighbour_jumps,
            "view_graph_outliers": list(self.view_graph_outliers),
            "view_graph_pairs": int(self.view_graph_pairs),
            "confirmed_steps": self.confirmed_steps,
            "ar_residual_rel": None if self.ar_residual_rel is None else _round(self.ar_residual_rel),
        }


def _round(x: float, digits: int = 4) -> float:
    return float(round(float(x), digits)) if np.isfinite(x) else float("nan")


def numbering_gaps(names: list[str]) -> np.ndarray:
    """Per step between consecutive names, how many typical steps of the frame numbering it spans when that is
    clearly more than one (frames deleted from a capture, e.g. fox's 0054 -> 0068), else 1: a step over missing
    frames may turn and move that much further."""
    import re

    numbers = []
    for name in names:
        m = re.search(r"(\d+)\.[A-Za-z0-9]+$", name)
        numbers.append(int(m.group(1)) if m else None)
    ones = np.ones(max(len(names) - 1, 0))
    if len(names) < 4 or any(n is None for n in numbers):
        return ones
    diffs = np.diff(np.asarray(numbers, dtype=np.float64))
    if np.any(diffs <= 0):
        return ones
    ratio = diffs / float(np.median(diffs))
    return np.where(ratio > GAP_FACTOR, ratio, 1.0)


def neighbour_jumps(names: list[str], cam_from_world: np.ndarray) -> list[dict]:
    """Steps between consecutive views (in input order) whose orientation or position change is far larger than the
    typical step: a fold or a wrongly placed branch in an ordered capture (video frames, the capture plan's order)."""
    poses = np.asarray(cam_from_world, dtype=np.float64)
    if len(poses) < 4:
        return []
    centres = camera_center(poses)
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    turns = rotation_error_deg(poses[1:, :3, :3], poses[:-1, :3, :3])
    extent = float(np.max(np.linalg.norm(centres - centres.mean(0), axis=1))) * 2
    med_step, med_turn = float(np.median(steps)), float(np.median(turns))
    gaps = numbering_gaps(names)
    jumps = []
    for i in range(len(steps)):
        big_turn = turns[i] > gaps[i] * max(JUMP_FACTOR * med_turn, MIN_JUMP_DEG)
        big_step = steps[i] > gaps[i] * max(JUMP_FACTOR * med_step, MIN_JUMP_REL * extent) and extent > 0
        if big_turn or big_step:
            jumps.append(
                {
                    "from": names[i],
                    "to": names[i + 1],
                    "turn_deg": _round(turns[i], 2),
                    "step_rel_median": _round(steps[i] / med_step, 2) if med_step > 0 else None,
                }
            )
    return jumps


def pair_agreement(
    cam1_from_world: np.ndarray, cam2_from_world: np.ndarray, rays1: np.ndarray, rays2: np.ndarray, focal_px: float
) -> float:
    """Share of a pair's verified matches (normalised image coordinates, N x 2 each) that the model's relative pose
    explains: Sampson error under the model's essential matrix, or, for a pair the model barely moves between, the
    transfer error of the rotation alone, below VIEW_GRAPH_MAX_PX pixels (``focal_px`` converts)."""
    R1, t1 = cam1_from_world[:3, :3], cam1_from_world[:3, 3]
    R2, t2 = cam2_from_world[:3, :3], cam2_from_world[:3, 3]
    R = R2 @ R1.T
    t = t2 - R @ t1
    x1 = np.column_stack([rays1, np.ones(len(rays1))])
    x2 = np.column_stack([rays2, np.ones(len(rays2))])
    rotated = x1 @ R.T
    rotated = rotated[:, :2] / np.where(np.abs(rotated[:, 2:]) > 1e-12, rotated[:, 2:], 1e-12)
    error = np.linalg.norm(rotated - rays2, axis=1) * focal_px  # pure-rotation transfer
    norm = float(np.linalg.norm(t))
    if norm > 1e-12:
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) / norm
        E = tx @ R
        Ex1, Etx2 = x1 @ E.T, x2 @ E
        num = np.einsum("ij,ij->i", x2, Ex1) ** 2
        den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
        sampson = np.sqrt(num / np.maximum(den, 1e-18)) * focal_px
        error = np.minimum(error, sampson)
    return float(np.mean(error < VIEW_GRAPH_MAX_PX)) if len(error) else 1.0


def confirmed_steps(names: list[str], pair_agreements: list[tuple], outliers: list[str], steps: list[int]) -> set[int]:
    """Which of ``steps`` (k: between names[k] and names[k + 1]) the matches confirm: the strong pairs bridging the
    step (a <= k < b, at least CONFIRM_MIN_INLIERS verified matches, neither view an outlier), at least
    CONFIRM_MIN_PAIRS of them, agree with the model (CONFIRM_SHARE of their matches explained) for CONFIRM_WEIGHT of
    their inliers. A cut in a video (frames deleted: a real large step; fox's frames either side of it are 42 degrees
    apart and share no match, but earlier and later ones do) is confirmed; a fold is not, since the true pairs
    across it contradict the folded pose and outweigh the false ones that made it."""
    index = {n: i for i, n in enumerate(names)}
    bad = set(outliers)
    strong = []
    for item in pair_agreements:
        if len(item) < 4 or item[3] < CONFIRM_MIN_INLIERS or bad & set(item[:2]):
            continue
        if item[0] in index and item[1] in index:
            a, b = sorted((index[item[0]], index[item[1]]))
            strong.append((a, b, item[2] >= CONFIRM_SHARE, float(item[3])))
    confirmed = set()
    for k in steps:
        if bad & {names[k], names[k + 1]}:
            continue  # a step into a view the view graph rejects is never confirmed
        bridging = [(ok, w) for a, b, ok, w in strong if a <= k < b]
        total = sum(w for _, w in bridging)
        if len(bridging) >= CONFIRM_MIN_PAIRS and sum(w for ok, w in bridging if ok) >= CONFIRM_WEIGHT * total:
            confirmed.add(k)
    return confirmed


def view_graph_outliers(pair_agreements: list[tuple]) -> list[str]:
    """Views whose verified matches mostly contradict the model: of their pairs (at least VIEW_GRAPH_MIN_PAIRS),
    weighted by inlier count (a 4th element; 1 when absent), fewer than VIEW_GRAPH_VIEW_AGREES agree. A flipped or
    mirrored view (symmetric scene, repeating tiles) keeps the many true matches to its real neighbours, and the
    model's pose contradicts them; false pairs of a correct view (a tile matched to another tile, fox's far side
    matched to its near side by the blind loop pairs) are weak ones, 30-60 inliers against hundreds."""
    votes: dict[str, list[tuple[bool, float]]] = {}
    for item in pair_agreements:
        a, b, share = item[:3]
        weight = float(item[3]) if len(item) > 3 else 1.0
        ok = share >= VIEW_GRAPH_PAIR_AGREES
        votes.setdefault(a, []).append((ok, weight))
        votes.setdefault(b, []).append((ok, weight))

    def agreeing(v):
        total = sum(w for _, w in v)
        return sum(w for ok, w in v if ok) / total if total > 0 else 1.0

    return sorted(
        name for name, v in votes.items() if len(v) >= VIEW_GRAPH_MIN_PAIRS and agreeing(v) < VIEW_GRAPH_VIEW_AGREES
    )


def ar_residual(sfm_centres: np.ndarray, ar_centres: np.ndarray) -> float:
    """RMS residual of the Sim(3) fit of SfM centres onto AR centres, relative to the AR centres' extent."""
    fit = umeyama(sfm_centres, ar_centres)
    extent = float(np.max(np.linalg.norm(ar_centres - ar_centres.mean(0), axis=1))) * 2
    return fit.rms / extent if extent > 0 else float("inf")


def assess(
    names: list[str],
    cam_from_world: np.ndarray,
    total: int,
    mean_reprojection_error_px: float,
    mean_track_length: float,
    points_per_view: list[int],
    points: int,
    ordered: bool = False,
    ar_centres: np.ndarray | None = None,
    pair_agreements: list | None = None,
) -> Quality:
    """Verdict on a model from its numbers; ``names`` / ``cam_from_world`` are the registered views in input order;
    ``ar_centres`` (same order, NaN rows where unknown) are the AR camera centres when the views carry AR poses."""
    ppv = np.asarray(points_per_view if len(points_per_view) else [0])
    q = Quality(
        len(names),
        total,
        float(mean_reprojection_error_px),
        float(mean_track_length),
        int(points),
        float(np.median(ppv)),
        int(ppv.min()),
    )
    if not np.isfinite(q.mean_reprojection_error_px) or q.mean_reprojection_error_px > MAX_REPROJ_PX:
        q.reasons.append(
            f"mean reprojection error {q.mean_reprojection_error_px:.2f} px is above {MAX_REPROJ_PX} px "
            "(wrong matches or a poor focal length)"
        )
    if q.mean_track_length < MIN_TRACK_LENGTH:
        q.reasons.append(
            f"mean track length {q.mean_track_length:.2f} is below {MIN_TRACK_LENGTH} (views barely overlap)"
        )
    if q.points_per_view_median < MIN_POINTS_PER_VIEW:
        q.reasons.append(
            f"a view sees {q.points_per_view_median:.0f} 3D points (median), fewer than "
            f"{MIN_POINTS_PER_VIEW} (too little texture or overlap)"
        )
    if pair_agreements:
        q.view_graph_pairs = len(pair_agreements)
        q.view_graph_outliers = view_graph_outliers(pair_agreements)
        if q.view_graph_outliers:
            q.reasons.append(
                f"{len(q.view_graph_outliers)} view(s) contradict their own verified feature matches "
                f"(view-graph check; a flipped or mirrored part of the model, typical of symmetric scenes "
                f"and repeating tiles), first {q.view_graph_outliers[0]}"
            )
    if ordered:
        jumps = neighbour_jumps(names, cam_from_world)
        step_of = {n: i for i, n in enumerate(names)}
        confirmed = confirmed_steps(
            names, pair_agreements or [], q.view_graph_outliers, [step_of[j["from"]] for j in jumps]
        )
        q.neighbour_jumps = [j for j in jumps if step_of[j["from"]] not in confirmed]
        q.confirmed_steps = [j for j in jumps if step_of[j["from"]] in confirmed]
        if q.neighbour_jumps:
            first = q.neighbour_jumps[0]
            q.reasons.append(
                f"{len(q.neighbour_jumps)} jump(s) between neighbouring views of the ordered input, "
                f"first {first['from']} -> {first['to']} (a folded or misplaced branch)"
            )
    if ar_centres is not None:
        ar = np.asarray(ar_centres, dtype=np.float64)
        known = np.all(np.isfinite(ar), axis=1)
        if known.sum() >= 3:
            try:
                q.ar_residual_rel = ar_residual(camera_center(np.asarray(cam_from_world))[known], ar[known])
            except ValueError:
                q.ar_residual_rel = None
            if q.ar_residual_rel is not None and q.ar_residual_rel > MAX_AR_RESIDUAL_REL:
                q.reasons.append(
                    f"camera centres disagree with the AR poses: Sim(3) residual "
                    f"{100 * q.ar_residual_rel:.1f}% of the capture's extent (over "
                    f"{100 * MAX_AR_RESIDUAL_REL:.0f}%)"
                )
    return q


ADVICE = (
    "re-shoot slower (a steady sweep, no fast turns), add --focal-px if you know the focal length, or use the "
    "phone app for AR poses; --accept-unreliable-poses runs anyway"
)


def _frames_of(quality: dict, limit: int = 4) -> str:
    """The frames the failed checks point at (jumps, view-graph outliers), named briefly."""
    frames = [f"{j['from']} -> {j['to']}" for j in quality.get("neighbour_jumps") or []]
    frames += [str(v) for v in quality.get("view_graph_outliers") or []]
    if not frames:
        return ""
    more = f" and {len(frames) - limit} more" if len(frames) > limit else ""
    return f" (frames {', '.join(frames[:limit])}{more})"


def refusal_message(quality: dict) -> str:
    """One line for a model that failed its checks: which check, on which frames, what to try."""
    reasons = quality.get("reasons") or [quality.get("unreliable") or "the model failed its quality checks"]
    return f"the camera poses are unreliable: {'; '.join(reasons)}{_frames_of(quality)}. Try: {ADVICE}"


def require_reliable(extra: dict, accept_unreliable: bool = False) -> None:
    """Raise UnreliablePoses (exit code 3) when a scene's ``poses_quality`` says unreliable, unless accepted."""
    from server.errors import UnreliablePoses

    quality = (extra or {}).get("poses_quality")
    if quality is None or quality.get("reliable", True) or accept_unreliable:
        return
    raise UnreliablePoses(refusal_message(quality))
