"""Score every candidate, then refine around the best few with a local pattern search that needs few extra renders.

The search knows nothing about MPIs or models: it gets ``render(poses) -> (rgb, coverage)`` and
``score(images) -> [Assessment]`` callables, so it can be driven by the real renderer and scorer, or by anything else
with the same shapes. A candidate is *valid* only when its rendering's mean coverage is at least ``MIN_COVERAGE``
and it stands within the renderer's reach of a captured camera (``candidates.reach_ratio`` <= 1: beyond it a
rendering is an extrapolation, so it is not rendered in full nor ranked); invalid ones are kept (and reported) but
never recommended. Refinement keeps the best pose seen, so its result is
never worse than the grid's best.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from server.errors import VantageError
from server.pipeline.candidates import KIND_BASIS, KIND_REFINE, CandidateSet, moved, turned
from server.pipeline.config import SearchConfig  # (the defaults below are the configuration tree's)
from server.pipeline.geometry import camera_center, rotation_error_deg

MIN_COVERAGE = 0.97


class NoValidCandidate(VantageError):
    """Every candidate rendering has holes: the basis views do not cover the candidate set."""


def _cancelled():
    from server.errors import Cancelled  # the server's cancellation error; imported late so this module stands alone

    return Cancelled


@dataclass
class Evaluated:
    """Rendered and scored poses, aligned on the first axis."""

    cam_from_world: np.ndarray  # (N, 3, 4)
    coverage: np.ndarray  # (N,) mean per-pixel coverage of the rendering
    assessments: list  # N Assessments
    thumbs: np.ndarray  # (N, h, w, 3) uint8 renderings at the scoring resolution
    kind: np.ndarray  # (N,) str
    cell: np.ndarray  # (N, 2) int, (-1, -1) off any lattice
    yaw_deg: np.ndarray
    pitch_deg: np.ndarray
    min_coverage: float = MIN_COVERAGE
    term: np.ndarray | None = None  # (N,) added to each image score: what the pose itself adds (the subject's framing)
    reach: np.ndarray | None = None  # (N,) distance to a captured camera over its render reach; valid only where <= 1

    @property
    def overall(self) -> np.ndarray:
        """The objective that is ranked: image score plus the pose's term; NaN where a candidate was not rendered
        (its coverage pre-check already made it invalid)."""
        image = np.array([np.nan if a is None else a.overall for a in self.assessments], dtype=np.float64)
        return image if self.term is None else image + self.term

    @property
    def rendered(self) -> np.ndarray:
        return np.array([a is not None for a in self.assessments], dtype=bool)

    @property
    def valid(self) -> np.ndarray:
        return (self.coverage >= self.min_coverage) & self.rendered & self.within_reach

    @property
    def within_reach(self) -> np.ndarray:
        return np.ones(len(self), bool) if self.reach is None else self.reach <= 1.0

    def __len__(self) -> int:
        return len(self.cam_from_world)

    def concat(self, other: "Evaluated") -> "Evaluated":
        return Evaluated(
            np.concatenate([self.cam_from_world, other.cam_from_world]),
            np.concatenate([self.coverage, other.coverage]),
            self.assessments + other.assessments,
            np.concatenate([self.thumbs, other.thumbs]),
            np.concatenate([self.kind, other.kind]),
            np.concatenate([self.cell, other.cell]),
            np.concatenate([self.yaw_deg, other.yaw_deg]),
            np.concatenate([self.pitch_deg, other.pitch_deg]),
            self.min_coverage,
            None if self.term is None and other.term is None else np.concatenate([self._terms(), other._terms()]),
            None if self.reach is None and other.reach is None else np.concatenate([self._reaches(), other._reaches()]),
        )

    def _terms(self) -> np.ndarray:
        return np.zeros(len(self)) if self.term is None else self.term

    def _reaches(self) -> np.ndarray:
        return np.zeros(len(self)) if self.reach is None else self.reach


@dataclass
class Evaluator:
    """Renders poses in batches and scores the renderings; accumulates seconds per timing key.

    With ``precheck`` (poses -> mean coverage of a cheap low-resolution rendering), poses whose coverage is already
    below ``min_coverage - precheck_margin`` there are marked invalid without the full rendering and scoring; their
    coverage is the pre-check's and their assessment None. With ``reach`` (poses -> ``candidates.reach_ratio``), poses
    beyond the renderer's reach (ratio > 1) are not rendered in full either (the pre-check still measures their
    coverage; without one it is NaN, not measured).
    """

    render: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # (B,3,4) -> rgb (B,h,w,3) uint8, coverage (B,h,w)
    score: Callable[[list[np.ndarray]], list]
    batch_size: int = 16
    progress: Callable[[str, float], None] | None = None
    cancel: Callable[[], bool] | None = None
    min_coverage: float = MIN_COVERAGE
    precheck: Callable[[np.ndarray], np.ndarray] | None = None
    precheck_margin: float = 0.02
    size: tuple[int, int] | None = None  # (width, height) of the renderings, for the thumbnails of skipped poses
    pose_term: Callable[[np.ndarray], np.ndarray] | None = None  # (B,3,4) -> (B,) added to the image scores
    reach: Callable[[np.ndarray], np.ndarray] | None = None  # (B,3,4) -> (B,) reach ratio; > 1 is not rendered
    seconds: dict = field(default_factory=dict)
    renders: int = 0  # full renderings
    skipped: int = 0  # poses the pre-check made invalid
    beyond_reach: int = 0  # poses not rendered because they stand beyond the renderer's reach (and were covered)

    def _tick(self, key: str, t0: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + time.perf_counter() - t0

    def term(self, poses: np.ndarray) -> np.ndarray | None:
        """What each pose adds to its image score (None without a ``pose_term``): pure geometry, so no rendering."""
        if self.pose_term is None:
            return None
        return np.asarray(self.pose_term(np.asarray(poses, dtype=np.float64)), dtype=np.float64).reshape(len(poses))

    def reach_of(self, poses: np.ndarray) -> np.ndarray | None:
        """Each pose's reach ratio (None without a ``reach``): pure geometry, so no rendering."""
        if self.reach is None:
            return None
        return np.asarray(self.reach(np.asarray(poses, dtype=np.float64)), dtype=np.float64).reshape(len(poses))

    def check_cancel(self) -> None:
        if self.cancel is not None and self.cancel():
            raise _cancelled()("the recommendation was cancelled")

    def __call__(
        self,
        poses: np.ndarray,
        render_key: str = "render",
        score_key: str = "score",
        stage: str | None = None,
        bar=None,
    ) -> tuple[np.ndarray, list, np.ndarray]:
        """(coverage (N,), assessments (None where skipped), rgb (N,h,w,3)) of ``poses``; ``stage`` names the
        progress callback's stage."""
        poses = np.asarray(poses, dtype=np.float64)
        n = len(poses)
        coverage = np.zeros(n)
        assessments: list = [None] * n
        rgbs: list = [None] * n
        for start in range(0, n, self.batch_size):
            self.check_cancel()
            idx = np.arange(start, min(n, start + self.batch_size))
            keep = idx
            if self.precheck is not None:
                t0 = time.perf_counter()
                low = np.asarray(self.precheck(poses[idx]), dtype=np.float64).reshape(len(idx))
                self._tick(render_key, t0)
                coverage[idx] = low
                keep = idx[low >= self.min_coverage - self.precheck_margin]
                self.skipped += len(idx) - len(keep)
            reach = self.reach_of(poses[keep]) if len(keep) else None
            if reach is not None:
                self.beyond_reach += int((reach > 1.0).sum())
                if self.precheck is None:
                    coverage[keep[reach > 1.0]] = np.nan  # not measured: no rendering at all
                keep = keep[reach <= 1.0]
            if len(keep):
                t0 = time.perf_counter()
                rgb, cov = self.render(poses[keep])
                self._tick(render_key, t0)
                t0 = time.perf_counter()
                scored = list(self.score(list(rgb)))
                self._tick(score_key, t0)
                coverage[keep] = np.asarray(cov, dtype=np.float64).reshape(len(keep), -1).mean(axis=1)
                for j, k in enumerate(keep):
                    assessments[k] = scored[j]
                    rgbs[k] = np.asarray(rgb[j], dtype=np.uint8)
                self.renders += len(keep)
                if self.size is None:
                    self.size = (int(rgb.shape[2]), int(rgb.shape[1]))
            if bar is not None:
                bar.update(len(idx))
            if self.progress is not None and stage is not None:
                self.progress(stage, min(1.0, (idx[-1] + 1) / n))
        w, h = self.size or (1, 1)
        blank = np.zeros((h, w, 3), np.uint8)
        thumbs = np.stack([blank if r is None else r for r in rgbs]) if n else np.zeros((0, h, w, 3), np.uint8)
        return coverage, assessments, thumbs


def evaluate_candidates(candidates: CandidateSet, evaluator: Evaluator, bar=None) -> Evaluated:
    """Render and score every candidate (stage ``render``/``score``)."""
    coverage, assessments, rgb = evaluator(candidates.cam_from_world, "render", "score", stage="render", bar=bar)
    return Evaluated(
        candidates.cam_from_world.copy(),
        coverage,
        assessments,
        rgb,
        candidates.kind.copy(),
        candidates.cell.copy(),
        candidates.yaw_deg.copy(),
        candidates.pitch_deg.copy(),
        evaluator.min_coverage,
        evaluator.term(candidates.cam_from_world),
        evaluator.reach_of(candidates.cam_from_world),
    )


def _same_place(a: np.ndarray, b: np.ndarray, dist: float, angle_deg: float) -> bool:
    return (
        bool(np.linalg.norm(camera_center(a) - camera_center(b)) < dist)
        and float(rotation_error_deg(a[:3, :3], b[:3, :3])) < angle_deg
    )


def top_indices(
    pool: Evaluated, k: int, min_distance: float, min_angle_deg: float = 2.5, among: np.ndarray | None = None
) -> list[int]:
    """Indices of the ``k`` best valid poses, best first, skipping near-duplicates of a better one (centres closer
    than ``min_distance`` and orientations within ``min_angle_deg``); ``among`` (bool, N) limits the choice."""
    scores = np.where(pool.valid if among is None else pool.valid & among, pool.overall, -np.inf)
    chosen: list[int] = []
    for i in np.argsort(-scores, kind="stable"):
        if not np.isfinite(scores[i]) or len(chosen) >= k:
            break
        if any(
            _same_place(pool.cam_from_world[i], pool.cam_from_world[j], min_distance, min_angle_deg) for j in chosen
        ):
            continue
        chosen.append(int(i))
    return chosen


@dataclass
class _Seed:
    pose: np.ndarray
    score: float
    step: float
    step_deg: float


def refine(
    seeds: list[int],
    pool: Evaluated,
    evaluator: Evaluator,
    axes_world: np.ndarray,
    step: float,
    step_deg: float,
    rounds: int = 3,
    budget: int = SearchConfig.refine_budget,
    bar=None,
) -> Evaluated:
    """Local pattern search around ``pool[seeds]``: each round tries +-step along two world axes (the mean camera's x
    and y) and +-step_deg of yaw and pitch at every seed, moves a seed to its best valid improving neighbour, and halves
    its steps where none improves. At most ``budget`` extra renders; returns what it rendered (kind "refine")."""
    states = [_Seed(pool.cam_from_world[i].copy(), float(pool.overall[i]), step, step_deg) for i in seeds]
    out = None
    used = 0
    for _ in range(rounds):
        active = [s for s in states if s.step > 0]
        per_seed = 8
        active = active[: max(0, (budget - used) // per_seed)]
        if not active:
            break
        tried: list[np.ndarray] = []  # the neighbours' poses, their seed (index in active) and move
        owners: list[int] = []
        moves: list[tuple[float, float]] = []
        for si, s in enumerate(active):
            for axis in (axes_world[0], axes_world[1]):
                for sign in (1, -1):
                    tried.append(moved(s.pose, sign * s.step * axis))
                    owners.append(si)
                    moves.append((0.0, 0.0))
            for yaw, pitch in ((s.step_deg, 0), (-s.step_deg, 0), (0, s.step_deg), (0, -s.step_deg)):
                tried.append(turned(s.pose, yaw, pitch))
                owners.append(si)
                moves.append((yaw, pitch))
        poses = np.stack(tried)
        coverage, assessments, rgb = evaluator(poses, "refine", "refine", stage="refine", bar=bar)
        used += len(poses)
        n = len(poses)
        ev = Evaluated(
            poses,
            coverage,
            assessments,
            rgb,
            np.array([KIND_REFINE] * n),
            -np.ones((n, 2), int),
            np.array([m[0] for m in moves], float),
            np.array([m[1] for m in moves], float),
            evaluator.min_coverage,
            evaluator.term(poses),
            evaluator.reach_of(poses),
        )
        out = ev if out is None else out.concat(ev)
        scores = np.where(ev.valid, ev.overall, -np.inf)
        owner = np.array(owners)
        for si, s in enumerate(active):
            mine = np.nonzero(owner == si)[0]
            j = mine[np.argmax(scores[mine])]
            if scores[j] > s.score:
                s.pose, s.score = poses[j], float(scores[j])
            else:
                s.step /= 2
                s.step_deg /= 2
    if out is None:
        return Evaluated(
            np.zeros((0, 3, 4)),
            np.zeros(0),
            [],
            np.zeros((0,) + pool.thumbs.shape[1:], np.uint8),
            np.array([], dtype=str),
            np.zeros((0, 2), int),
            np.zeros(0),
            np.zeros(0),
            evaluator.min_coverage,
        )
    return out


@dataclass
class SearchResult:
    pool: Evaluated  # the candidates first (in CandidateSet order), then the refinement renders
    n_candidates: int
    best: int  # index into pool (-1 when no move is valid)
    grid_best: int  # the best valid candidate before refinement (a captured pose when no move was valid)
    top: list[int]  # valid moves, best first; empty when none stands within reach and covered
    refine_gain: float  # best score after refinement minus the grid's best (>= 0)

    @property
    def refine_renders(self) -> int:
        return len(self.pool) - self.n_candidates


def search(
    candidates: CandidateSet,
    evaluator: Evaluator,
    top_k: int = SearchConfig.top_k,
    refine_seeds: int = SearchConfig.refine_seeds,
    refine_rounds: int = 3,
    refine_budget: int = SearchConfig.refine_budget,
    refine_step_deg: float | None = None,
    bar=None,
    refine_bar=None,
    min_distance: float | None = None,
    min_angle_deg: float = 2.5,
    refine_step: float | None = None,
) -> SearchResult:
    """Render + score every candidate, refine around the best ``refine_seeds`` distinct ones, pick the top-k.

    Top-k are diverse: no two closer than ``min_distance`` (default half the grid step) with orientations within
    ``min_angle_deg``. Candidates of kind "basis" (the captured poses, rendered like any other) take part in the
    ranking and seed refinement, but ``top`` lists moves only: they are what the decision weighs against them. When no
    move is valid (all beyond the renderer's reach, say, for a capture much sparser than LLFF's rule), refinement
    starts from the captured poses; if it finds none either, ``top`` is empty. ``refine_step`` (default half the grid
    step) is the refinement's first move."""
    pool = evaluate_candidates(candidates, evaluator, bar=bar)
    n = len(pool)
    if not pool.valid.any():
        raise NoValidCandidate(
            f"no candidate view is fully covered by the basis views (best coverage {np.nanmax(pool.coverage):.3f} < "
            f"{evaluator.min_coverage}); capture more overlapping views, or use --margin 0 or --no-synthesis"
        )
    min_distance = 0.5 * candidates.step if min_distance is None else float(min_distance)
    distinct = top_indices(pool, max(top_k, refine_seeds), min_distance, min_angle_deg)
    moves = candidates.kind != KIND_BASIS
    refining = refine_seeds > 0 and refine_budget > 0
    # moves that are covered but stand beyond the renderer's reach: the capture is sparse, not the candidates wrong;
    # refinement then looks near the captured poses (a move may still be found there; if none is, ``top`` is empty
    # and the caller keeps the best captured pose)
    sparse = (~(pool.coverage < pool.min_coverage) & ~pool.within_reach & moves).any()  # NaN: not measured
    if not (pool.valid & moves).any() and not sparse:
        raise NoValidCandidate(
            "no candidate view is fully covered by the basis views, except the captured poses "
            "themselves; capture more overlapping views, or use --margin 0 or --no-synthesis"
        )
    grid_best = top_indices(pool, 1, min_distance, min_angle_deg, among=moves if (pool.valid & moves).any() else None)[
        0
    ]
    if refine_step_deg is None:
        offsets = np.abs(
            np.concatenate(
                [candidates.yaw_deg[candidates.kind == "grid"], candidates.pitch_deg[candidates.kind == "grid"]]
            )
        )
        offsets = offsets[offsets > 0]
        refine_step_deg = float(offsets.min()) / 2 if len(offsets) else 2.5
    axes = candidates.mean_cam_from_world[:2, :3]  # world directions of the mean camera's x and y
    if refining:
        rbar = refine_bar() if callable(refine_bar) else refine_bar  # a factory: the bar starts when refining does
        first_step = candidates.step / 2 if refine_step is None else float(refine_step)
        try:
            extra = refine(
                distinct[:refine_seeds],
                pool,
                evaluator,
                axes,
                first_step,
                refine_step_deg,
                refine_rounds,
                refine_budget,
                bar=rbar,
            )
        finally:
            if rbar is not None and rbar is not refine_bar:
                rbar.close()
        pool = pool.concat(extra)
    is_move = pool.kind != KIND_BASIS
    top = top_indices(pool, top_k, min_distance, min_angle_deg, among=is_move)
    scores = np.where(pool.valid & is_move, pool.overall, -np.inf)
    if not top:
        return SearchResult(pool, n, -1, grid_best, [], 0.0)
    best = int(np.argmax(scores))
    assert top[0] == best or scores[top[0]] == scores[best]
    gain = float(scores[best] - pool.overall[grid_best])
    assert gain >= 0 or not is_move[grid_best]  # against a captured pose (no move valid before refining) it may be < 0
    return SearchResult(pool, n, top[0], grid_best, top, gain)
