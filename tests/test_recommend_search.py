"""The search on analytic objectives (no rendering): validity, top-k, and refinement that never gets worse."""

from dataclasses import dataclass

import numpy as np
import pytest

from server.pipeline.candidates import CandidateConfig, make_candidates
from server.pipeline.geometry import camera_center, look_at, viewing_direction
from server.pipeline.search import MIN_COVERAGE, Evaluator, NoValidCandidate, search, top_indices


@dataclass
class _Assessment:
    overall: float
    rating: int = 5
    attributes: dict = None
    contributions: dict = None


def _basis():
    return np.stack(
        [
            look_at(np.array([x, y, 0.0]), np.array([x, y, 1.0]))
            for y in np.linspace(-0.3, 0.3, 3)
            for x in np.linspace(-0.4, 0.4, 4)
        ]
    )


def _objective(target_xy, target_dir, coverage_fn=None):
    """render(poses) -> fake 'images' that carry the score; score() reads it back. The score peaks at a camera centre
    (x, y) = target_xy looking along target_dir."""
    target_dir = np.asarray(target_dir, float) / np.linalg.norm(target_dir)

    def value(pose):
        c = camera_center(pose)
        d = viewing_direction(pose)
        return float(
            np.exp(-((c[0] - target_xy[0]) ** 2 + (c[1] - target_xy[1]) ** 2) / 0.1)
            * np.exp(-(1 - d @ target_dir) * 40)
        )

    def render(poses):
        rgb = np.zeros((len(poses), 4, 4, 3), np.uint8)
        cov = np.ones((len(poses), 4, 4), np.float32)
        vals = []
        for n, p in enumerate(poses):
            vals.append(value(p))
            if coverage_fn is not None:
                cov[n] = coverage_fn(p)
        render.values.extend(vals)
        return rgb, cov

    render.values = []

    def score(images):
        out = [_Assessment(v) for v in render.values[: len(images)]]
        del render.values[: len(images)]
        return out

    return render, score, value


def test_refinement_never_worse_and_improves_an_off_grid_optimum():
    cands = make_candidates(_basis(), 2.0, 6.0, CandidateConfig(grid=(5, 4), arc=(0, 0)))
    target = (0.13, -0.05)  # between grid positions
    render, score, value = _objective(target, [0.05, 0.0, 1.0])
    ev = Evaluator(render, score, batch_size=7)
    found = search(cands, ev, top_k=4, refine_seeds=2, refine_budget=48)
    scores = found.pool.overall
    assert found.refine_gain >= 0
    assert scores[found.best] >= scores[: found.n_candidates].max()
    assert found.refine_gain > 0.01  # the grid's best is not the optimum, refinement moves towards it
    assert 0 < found.refine_renders <= 48
    assert ev.renders == len(cands) + found.refine_renders
    c = camera_center(found.pool.cam_from_world[found.best])
    grid_c = camera_center(found.pool.cam_from_world[found.grid_best])
    assert np.hypot(c[0] - target[0], c[1] - target[1]) < np.hypot(grid_c[0] - target[0], grid_c[1] - target[1])
    assert np.isclose(scores[found.best], value(found.pool.cam_from_world[found.best]))


@pytest.mark.parametrize("seed", range(5))
def test_refinement_is_never_worse_than_grid_best_on_rugged_objectives(seed):
    rng = np.random.default_rng(seed)
    cands = make_candidates(_basis(), 2.0, 6.0, CandidateConfig(grid=(4, 3), arc=(3, 1)))

    def render(poses):
        cov = rng.choice([0.5, 0.99, 1.0], size=len(poses)).astype(np.float32)  # some candidates have holes
        return np.zeros((len(poses), 2, 2, 3), np.uint8), np.broadcast_to(cov[:, None, None], (len(poses), 2, 2))

    def score(images):
        return [_Assessment(float(rng.random())) for _ in images]  # noisy, no structure at all

    found = search(cands, Evaluator(render, score, batch_size=5), top_k=3, refine_budget=24)
    valid = found.pool.valid
    grid_scores = np.where(valid[: found.n_candidates], found.pool.overall[: found.n_candidates], -np.inf)
    assert found.pool.overall[found.best] >= grid_scores.max()
    assert valid[found.best]
    assert found.refine_gain == pytest.approx(found.pool.overall[found.best] - grid_scores.max())


def test_invalid_candidates_are_kept_but_never_recommended():
    cands = make_candidates(_basis(), 2.0, 6.0, CandidateConfig(grid=(5, 4), arc=(0, 0)))
    render, score, _ = _objective(
        (0.0, 0.0), [0, 0, 1.0], coverage_fn=lambda p: 0.5 if abs(camera_center(p)[0]) < 0.2 else 1.0
    )
    found = search(cands, Evaluator(render, score), top_k=3, refine_budget=16)
    pool = found.pool
    assert (~pool.valid[: found.n_candidates]).sum() > 0
    assert pool.valid[found.best]
    assert all(pool.valid[i] for i in found.top)
    # the true optimum (x = 0) is hidden by holes: the best is the best *valid* pose
    assert pool.overall[found.best] < pool.overall[: found.n_candidates].max()
    assert pool.coverage[found.best] >= MIN_COVERAGE


def test_no_valid_candidate_is_a_clear_error():
    cands = make_candidates(_basis(), 2.0, 6.0, CandidateConfig(grid=(3, 2), arc=(0, 0)))
    render, score, _ = _objective((0, 0), [0, 0, 1.0], coverage_fn=lambda p: 0.9)
    with pytest.raises(NoValidCandidate, match="no candidate view is fully covered"):
        search(cands, Evaluator(render, score))


def test_top_k_skips_near_duplicates():
    cands = make_candidates(_basis(), 2.0, 6.0, CandidateConfig(grid=(5, 4), arc=(0, 0)))
    render, score, _ = _objective((0.1, 0.0), [0, 0, 1.0])
    found = search(cands, Evaluator(render, score), top_k=5, refine_budget=0)
    top = found.top
    assert len(top) == 5 and top[0] == found.best
    scores = found.pool.overall[top]
    assert np.all(np.diff(scores) <= 0)
    centres = camera_center(found.pool.cam_from_world[top])
    for i in range(len(top)):
        for j in range(i):
            same_place = np.linalg.norm(centres[i] - centres[j]) < 0.5 * cands.step
            assert not same_place or not np.allclose(
                found.pool.cam_from_world[top[i]][:, :3], found.pool.cam_from_world[top[j]][:, :3], atol=1e-3
            )
    assert top_indices(found.pool, 0, 0.1) == []


def test_cancel_stops_between_batches():
    from server.errors import Cancelled

    cands = make_candidates(_basis(), 2.0, 6.0)
    render, score, _ = _objective((0, 0), [0, 0, 1.0])
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 2

    with pytest.raises(Cancelled):
        search(cands, Evaluator(render, score, batch_size=8, cancel=cancel))
    assert len(calls) == 3


def test_coverage_precheck_skips_hopeless_candidates_without_rendering():
    cands = make_candidates(_basis(), 2.0, 6.0, CandidateConfig(grid=(5, 4), arc=(0, 0)))
    render, score, value = _objective((0.1, 0.0), [0, 0, 1.0])
    checked = []

    def precheck(poses):
        checked.append(len(poses))
        return np.array([0.5 if camera_center(p)[0] < -0.2 else 0.99 for p in poses])

    ev = Evaluator(render, score, batch_size=6, precheck=precheck, size=(4, 4))
    found = search(cands, ev, top_k=3, refine_budget=16)
    pool = found.pool
    left = camera_center(pool.cam_from_world)[:, 0] < -0.2
    assert left.any() and not pool.rendered[left].any() and not pool.valid[left].any()
    assert np.isnan(pool.overall[left]).all() and (pool.coverage[left] == 0.5).all()
    assert ev.skipped == left.sum() and ev.renders == len(pool) - left.sum()
    assert sum(checked) == len(pool) and pool.thumbs.shape[1:] == (4, 4, 3)
    assert pool.valid[found.best] and np.isclose(pool.overall[found.best], value(pool.cam_from_world[found.best]))


def test_render_reach_is_llff_bound_and_the_ratio_measures_from_the_best_placed_camera():
    from server.pipeline.candidates import reach_ratio, render_reach

    reach = render_reach(np.array([2.0, 4.0]), np.array([400.0, 400.0]), 32)
    assert np.allclose(reach, [32 * 2.0 / 400, 32 * 4.0 / 400])  # the nearest content moves at most D = 32 pixels
    basis = np.stack([look_at(np.array([x, 0.0, 0.0]), np.array([x, 0.0, 1.0])) for x in (0.0, 1.0)])
    at = lambda x: look_at(np.array([x, 0.0, 0.0]), np.array([x, 0.0, 1.0]))  # noqa: E731
    ratio = reach_ratio(np.stack([at(0.0), at(0.08), at(0.5), at(1.0 + 0.32)]), basis, reach)
    # from camera 0 (reach 0.16) 0.08 is half its reach; 0.5 is 3.1 of camera 0's reach but 1.6 of camera 1's (0.32)
    assert np.allclose(ratio, [0.0, 0.5, 0.5 / 0.32, 1.0])
    with pytest.raises(ValueError):
        render_reach(np.array([0.0]), np.array([400.0]), 32)


def test_candidates_beyond_reach_are_not_rendered_nor_ranked_even_where_they_would_score_best():
    from server.pipeline.candidates import reach_ratio

    basis = _basis()
    cands = make_candidates(basis, 2.0, 6.0, CandidateConfig(grid=(9, 5), arc=(0, 0), margin=0.6))
    render, score, value = _objective((0.75, 0.0), [0, 0, 1.0])  # the optimum lies far right of every camera
    reach = np.full(len(basis), 0.2)
    ev = Evaluator(render, score, batch_size=7, size=(4, 4), reach=lambda p: reach_ratio(p, basis, reach))
    found = search(cands, ev, top_k=3, refine_budget=32)
    pool = found.pool
    far = reach_ratio(pool.cam_from_world, basis, reach) > 1
    assert far[: found.n_candidates].any() and not pool.valid[far].any() and not pool.rendered[far].any()
    assert ev.beyond_reach == far.sum() and ev.renders == len(pool) - far.sum()
    assert pool.reach is not None and np.allclose(pool.reach > 1, far)
    assert all(pool.valid[i] and pool.reach[i] <= 1 for i in found.top)
    best_x = camera_center(pool.cam_from_world[found.best])[0]
    assert best_x <= 0.4 + 0.2 + 1e-9  # within reach of the rightmost camera (x = 0.4), towards the optimum
    assert best_x > 0.4  # ... and it does go there


def test_a_capture_too_sparse_for_any_grid_candidate_is_refined_from_the_captured_poses():
    from server.pipeline.candidates import reach_ratio

    basis = _basis()
    cands = make_candidates(basis, 2.0, 6.0, CandidateConfig(grid=(5, 4), arc=(0, 0), offsets_deg=((0.0, 0.0),)))
    grid = cands.kind == "grid"
    render, score, value = _objective((0.13, 0.0), [0.1, 0.0, 1.0])
    reach = np.full(len(basis), 1e-3)  # every grid position is farther than that from every camera
    from server.pipeline.candidates import with_captured

    cands = with_captured(cands, basis)
    assert (reach_ratio(cands.cam_from_world[: grid.sum()], basis, reach) > 1).all()
    ev = Evaluator(render, score, batch_size=8, size=(4, 4), reach=lambda p: reach_ratio(p, basis, reach))
    found = search(cands, ev, top_k=3, refine_budget=24, refine_step=5e-4)
    pool = found.pool
    assert found.top and all(pool.kind[i] == "refine" and pool.valid[i] for i in found.top)
    assert (pool.reach[found.top] <= 1).all()  # turns in place and steps within the reach of a captured camera
    assert pool.overall[found.best] >= pool.overall[found.grid_best]  # never worse than the best captured pose


def test_without_refinement_a_capture_too_sparse_for_any_candidate_gives_no_move_rather_than_an_error():
    from server.pipeline.candidates import reach_ratio, with_captured

    basis = _basis()
    cands = with_captured(
        make_candidates(basis, 2.0, 6.0, CandidateConfig(grid=(3, 2), arc=(0, 0), offsets_deg=((0.0, 0.0),))), basis
    )
    render, score, _ = _objective((0.1, 0.0), [0, 0, 1.0])
    reach = np.full(len(basis), 1e-3)
    found = search(
        cands,
        Evaluator(render, score, size=(4, 4), reach=lambda p: reach_ratio(p, basis, reach)),
        top_k=2,
        refine_budget=0,
    )
    assert found.top == [] and found.best == -1 and found.pool.valid[found.grid_best]
    assert found.pool.kind[found.grid_best] == "basis"
