"""The viewpoint benchmarks (score_stability, render_bias's held-out renderings) on small synthetic data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import holdout, score_stability
from benchmarks.render_bias import camera_centers, distance_spearman, nearest_distance
from server.pipeline.image_metrics import psnr


@pytest.fixture(scope="module")
def synthetic_scene(tmp_path_factory):
    from server.pipeline.synthetic import make_scene

    folder = tmp_path_factory.mktemp("viewpoint-bench")
    return make_scene(folder / "scene", n_views=12, width=160, height=120)


def _dot(h=40, w=60, y=20, x=30) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[y, x] = 255
    return img


def _centroid(img: np.ndarray) -> tuple[float, float]:
    g = img[..., 0].astype(np.float64)
    ys, xs = np.mgrid[: g.shape[0], : g.shape[1]]
    return float((g * ys).sum() / g.sum()), float((g * xs).sum() / g.sum())


@pytest.mark.parametrize("dx", [0.5, 1.0, 2.0])
def test_shift_moves_a_dot_by_dx(dx):
    img = _dot()
    out = score_stability.shift(img, dx)
    assert out.shape == img.shape and out.dtype == np.uint8
    y0, x0 = _centroid(img)
    y1, x1 = _centroid(out)
    assert x1 - x0 == pytest.approx(dx, abs=0.02)
    assert y1 == pytest.approx(y0, abs=1e-6)
    if dx == 1.0:  # a whole pixel: the dot lands exactly one pixel to the right
        assert out[20, 31, 0] == 255 and out[20, 30, 0] == 0


def test_shift_reflects_borders():
    img = np.full((10, 12, 3), 100, np.uint8)
    out = score_stability.shift(img, 2.0)
    assert (out == 100).all()  # no black band where the content moved away from the edge


def test_rescale_gives_95_percent():
    img = np.random.default_rng(0).integers(0, 256, (378, 504, 3), np.uint8)
    out = score_stability.rescale(img)
    assert out.shape == (round(378 * 0.95), round(504 * 0.95), 3)
    assert score_stability.rescale(np.zeros((100, 200, 3), np.uint8)).shape == (95, 190, 3)
    flat = np.full((100, 200, 3), 77, np.uint8)
    assert (score_stability.rescale(flat) == 77).all()  # area averaging keeps a flat image flat


def test_jpeg_reencodes_close_but_not_identical(synthetic_scene):
    img = synthetic_scene.load_image(0)
    out = score_stability.jpeg(img)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert not np.array_equal(out, img)
    assert psnr(out, img) > 28
    assert psnr(score_stability.jpeg(img, 10), img) < psnr(out, img)


def test_to_scoring_width_keeps_aspect():
    img = np.zeros((378, 504, 3), np.uint8)
    assert score_stability.to_scoring_width(img, 256).shape == (192, 256, 3)
    assert score_stability.to_scoring_width(np.zeros((359, 479, 3), np.uint8), 256).shape == (192, 256, 3)


def test_stability_statistics():
    orig = np.array([0.1, 0.2, 0.3, 0.4])
    s = score_stability.stability(orig, {"same": orig.copy(), "reversed": orig[::-1].copy()})
    assert s["same"]["spearman"] == pytest.approx(1.0) and s["same"]["mean_abs_change"] == 0
    assert s["reversed"]["spearman"] == pytest.approx(-1.0)
    assert s["reversed"]["mean_abs_change"] == pytest.approx(0.2)
    assert s["reversed"]["change_over_spread"] == pytest.approx(0.2 / np.std(orig), abs=1e-3)
    assert score_stability.meets(s, ["same"]) and not score_stability.meets(s, ["same", "reversed"])


def test_fold_split_holds_every_view_out_once():
    n, folds = 13, 4
    seen = []
    for k in range(folds):
        held, basis = holdout.fold_split(n, folds, k)
        assert all(i % folds == k for i in held) and not set(held) & set(basis)
        assert sorted(held + basis) == list(range(n))
        seen += held
    assert sorted(seen) == list(range(n))


def test_holdout_renderings_one_per_view_without_leaking(synthetic_scene, tmp_path, monkeypatch):
    import server.pipeline.mpi as mpi

    built = []
    real = mpi.build_mpis

    def spy(scene, *a, **kw):
        built.append([v.name for v in scene.views])
        return real(scene, *a, **kw)

    monkeypatch.setattr(mpi, "build_mpis", spy)
    scene = synthetic_scene
    folds = 3
    photos, renders, poses, coverage = holdout.holdout_renderings(
        scene, folds, 8, 128, tmp_path / "cache", with_coverage=True
    )
    n = len(scene.views)
    assert len(photos) == len(renders) == n and poses.shape == (n, 3, 4) and coverage.shape == (n,)
    for i, view in enumerate(scene.views):
        assert np.allclose(poses[i], np.asarray(view.cam_from_world)[:3])
    assert all(p.shape == (96, 128, 3) and p.dtype == np.uint8 for p in photos)
    assert all(r.shape == (96, 128, 3) and r.dtype == np.uint8 for r in renders)
    # each fold's MPIs were built without the views it renders
    assert len(built) == folds
    for k, names in enumerate(built):
        held = {scene.views[i].name for i in range(n) if i % folds == k}
        assert held and not held & set(names) and len(names) == n - len(held)
    values = [psnr(r, p) for r, p in zip(renders, photos)]
    assert min(values) > 18, values
    # and a rendering resembles its own photo more than a far-away view's photo
    own = np.mean(values)
    other = np.mean([psnr(renders[i], photos[(i + n // 2) % n]) for i in range(n)])
    assert own > other + 1.0, (own, other)


def test_holdout_rejects_too_few_views(synthetic_scene, tmp_path):
    with pytest.raises(ValueError):
        holdout.holdout_renderings(synthetic_scene, 1, 8, 64, tmp_path)


def test_camera_centres_and_distance():
    R = np.eye(3)
    poses = np.stack([np.hstack([R, -R @ np.array([[1.0], [2.0], [3.0]])]), np.hstack([R, np.zeros((3, 1))])])
    assert np.allclose(camera_centers(poses), [[1, 2, 3], [0, 0, 0]])
    d = nearest_distance(np.array([[0.0, 0, 1], [1, 2, 3]]), camera_centers(poses))
    assert np.allclose(d, [1.0, 0.0])
    # overall falling with distance: strongly negative; basis and invalid candidates are left out
    cands = [
        {
            "cam_from_world": np.hstack([R, -np.array([[x], [0.0], [0.0]])]).tolist(),
            "overall": 1 - x,
            "valid": True,
            "kind": "grid",
        }
        for x in (0.1, 0.2, 0.3, 0.4)
    ]
    cands += [
        {"cam_from_world": np.hstack([R, np.zeros((3, 1))]).tolist(), "overall": 5.0, "valid": True, "kind": "basis"},
        {
            "cam_from_world": np.hstack([R, -np.array([[9.0], [0], [0]])]).tolist(),
            "overall": 9.0,
            "valid": False,
            "kind": "grid",
        },
    ]
    res = distance_spearman(cands, np.zeros((1, 3)))
    assert res["distance_spearman"] == pytest.approx(-1.0) and res["distance_candidates"] == 4
    assert "distance_spearman_image_term" not in res  # no subject terms given
    # with subject terms: the far candidates cut the subject; the image term alone rises with distance
    image = [0.1, 0.2, 0.3, 0.4]
    terms = [0.0, 0.0, -1.0, -1.0]
    for c, v, t in zip(cands, image, terms):
        c["overall"], c["subject_term"] = v + t, t
    for c in cands[4:]:
        c["subject_term"] = 0.0
    res = distance_spearman(cands, np.zeros((1, 3)))
    assert res["distance_spearman"] < 0
    assert res["distance_spearman_image_term"] == pytest.approx(1.0)
    assert res["distance_candidates_cut"] == 2 and res["distance_spearman_uncut"] is None  # 2 uncut: too few


def test_distance_spearman_within_spacings_tells_extrapolation_apart():
    """Scores flat near the captures and falling only far outside them: the whole set correlates strongly with
    distance, the candidates within one capture spacing do not."""
    R = np.eye(3)
    captured = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])  # spacing 1
    rng = np.random.default_rng(0)
    near = rng.uniform(0.05, 0.95, 20)  # distances to the nearest capture, all within one spacing ...
    far = np.linspace(2.2, 4.0, 20)  # ... and beyond two spacings, where the scores fall
    xs = np.concatenate([np.ones(20), 2.0 + far])  # above the middle capture, and beyond the last one
    ys = np.concatenate([near, np.zeros(20)])
    score = np.concatenate([rng.permutation(np.linspace(0.5, 0.6, 20)), 0.4 - 0.05 * far])
    cands = [
        {
            "cam_from_world": np.hstack([R, -np.array([[x], [y], [0.0]])]).tolist(),
            "overall": float(v),
            "valid": True,
            "kind": "grid",
        }
        for x, y, v in zip(xs, ys, score)
    ]
    res = distance_spearman(cands, captured)
    assert res["capture_spacing"] == pytest.approx(1.0)
    assert res["distance_spearman"] < -0.8
    within = res["distance_spearman_within_spacings"]
    assert within["1"]["candidates"] == 20 and abs(within["1"]["spearman"]) < 0.5
    assert within["2"]["candidates"] == 20  # the far ones start beyond two spacings


def test_distance_controls_tell_the_scene_apart_from_the_renderer():
    """A scene whose views are better near its centre, rendered without any loss: the raw Spearman against distance
    is negative, but each candidate scores about what its nearest capture scores (the gap does not fall with
    distance). A renderer that loses with distance makes the gap fall."""
    R = np.eye(3)
    captured = np.array([[x, 0.0, 0.0] for x in range(-3, 4)])  # 7 cameras on a line, spacing 1

    def merit(x):  # the scene: views near its centre are better
        return 1.0 - 0.1 * np.abs(x)

    def pose(x, y):
        return np.hstack([R, -np.array([[x], [y], [0.0]])]).tolist()

    basis = [
        {"cam_from_world": pose(x, 0.0), "overall": merit(x), "valid": True, "kind": "basis"} for x in captured[:, 0]
    ]
    rng = np.random.default_rng(1)
    xs = rng.uniform(-3, 3, 60)
    ys = rng.uniform(0.0, 1.5, 60) * (np.abs(xs) / 3 + 0.1)  # the outer candidates also stand further off the line
    honest = [
        {"cam_from_world": pose(x, y), "overall": merit(x), "valid": True, "kind": "grid"} for x, y in zip(xs, ys)
    ]
    res = distance_spearman(basis + honest, captured)
    assert res["distance_spearman"] < -0.3 and res["centre_spearman"] < -0.9
    assert abs(res["distance_spearman_gap"]) < 0.3
    lossy = [
        dict(c, overall=c["overall"] - 0.3 * d)
        for c, d in zip(honest, nearest_distance(camera_centers([c["cam_from_world"] for c in honest]), captured))
    ]
    res = distance_spearman(basis + lossy, captured)
    assert res["distance_spearman_gap"] < -0.5


def test_score_stability_main_prints_one_json(synthetic_scene, tmp_path, capsys):
    import cv2

    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(6):
        cv2.imwrite(str(folder / f"p{i}.png"), cv2.cvtColor(synthetic_scene.load_image(2 * i), cv2.COLOR_RGB2BGR))
    assert score_stability.main(["--scene", str(folder)]) == 0
    out = capsys.readouterr().out.strip()
    assert len(out.splitlines()) == 1
    doc = json.loads(out)
    assert doc["n"] == 6
    names = ["shift_0.5", "shift_1", "shift_2", "jpeg_q90", "resize_0.95"]
    assert doc["perturbations"] == names
    for score in ("viewpoint", "photo"):
        assert doc[score]["spread"] > 0
        for name in names:
            entry = doc[score][name]
            assert set(entry) == {"spearman", "mean_abs_change", "change_over_spread"}
            assert entry["mean_abs_change"] >= 0
            assert -1 <= entry["spearman"] <= 1
            assert entry["change_over_spread"] == pytest.approx(
                entry["mean_abs_change"] / doc[score]["spread"], rel=1e-2, abs=1e-4
            )
    assert doc["targets"] == {"spearman_min": 0.9, "change_over_spread_max": 0.25}
    assert isinstance(doc["viewpoint_meets_targets"], bool)
    assert doc["seconds"] > 0


def test_render_error_by_distance_shows_a_renderer_that_blurs_far_from_the_photos():
    """recommend_fidelity's summary of rendered minus true objective by distance to the captures (in spacings): a
    renderer whose error grows with distance has a falling mean and a negative Spearman; a flat one does not."""
    from benchmarks.recommend_fidelity import render_error_by_distance

    rng = np.random.default_rng(0)
    d = rng.uniform(0, 1.6, 400)
    noise = rng.normal(0, 0.002, 400)
    blurring = render_error_by_distance(d, -0.004 - 0.006 * d + noise)
    flat = render_error_by_distance(d, -0.006 + noise)
    bins = blurring["bins"]
    assert list(bins) == ["0-0.25", "0.25-0.5", "0.5-0.75", "0.75-1", "1-1.5", ">=1.5"]
    assert sum(b["n"] for b in bins.values()) == 400
    assert bins["0-0.25"]["mean"] > bins["0.75-1"]["mean"] > bins[">=1.5"]["mean"]
    assert blurring["spearman"] < -0.7 and abs(flat["spearman"]) < 0.15


def test_spread_targets_cover_the_middle_and_the_edges():
    centres = np.array([[x, y, 0.0] for x in range(5) for y in range(3)], np.float64)
    targets = holdout.spread_targets(centres, 5)
    assert len(set(targets)) == 5
    assert tuple(centres[targets[0]]) == (2.0, 1.0, 0.0)  # the middle first
    corners = {(0.0, 0.0), (0.0, 2.0), (4.0, 0.0), (4.0, 2.0)}
    assert corners <= {tuple(centres[t][:2]) for t in targets[1:]}  # then as far as it gets
    assert holdout.spread_targets(centres, 99) == holdout.spread_targets(centres, 15)  # at most every view


def test_neighbour_block_is_the_view_and_its_nearest():
    centres = np.array([[x, 0.0, 0.0] for x in range(6)], np.float64)
    assert holdout.neighbour_block(centres, 0, 1) == [0]
    assert sorted(holdout.neighbour_block(centres, 3, 3)) == [2, 3, 4]
    assert sorted(holdout.neighbour_block(centres, 0, 3)) == [0, 1, 2]


def test_block_holdout_renders_from_further_without_leaking(synthetic_scene, tmp_path, monkeypatch):
    import server.pipeline.mpi as mpi

    built = []
    real = mpi.build_mpis

    def spy(scene, *a, **kw):
        built.append({v.name for v in scene.views})
        return real(scene, *a, **kw)

    monkeypatch.setattr(mpi, "build_mpis", spy)
    scene = synthetic_scene
    target = holdout.spread_targets(scene.centers, 1)
    records = holdout.block_holdout_renderings(scene, target, (1, 4), 8, 128, tmp_path / "blocks")
    assert len(built) == 2 and [r.block_size for r in records] == [1, 4, 4, 4, 4]
    block = holdout.neighbour_block(scene.centers, target[0], 4)
    assert {r.view for r in records if r.block_size == 4} == set(block)
    assert not {scene.views[i].name for i in block} & built[1]  # the block's MPIs never saw its photos
    left = np.array([i for i in range(len(scene.views)) if i not in block])
    for r in records:
        assert r.render.shape == (96, 128, 3) and r.render.dtype == np.uint8
        if r.block_size == 4:
            expect = np.linalg.norm(scene.centers[left] - scene.centers[r.view], axis=1).min()
            assert r.distance == pytest.approx(expect)
    alone = next(r for r in records if r.block_size == 1)
    inside = next(r for r in records if r.block_size == 4 and r.view == target[0])
    assert inside.distance > alone.distance  # the hole puts the cameras left in further away


def test_gap_statistics_finds_the_renderers_loss_within_each_view():
    """Views whose photos differ (the scene) and a renderer that loses 0.01 per spacing: the within-view slope finds
    0.01 whatever each view's own level; a renderer that loses nothing gives a slope near 0."""
    from benchmarks.render_bias import gap_statistics, render_corrected_spearman

    rng = np.random.default_rng(3)
    views = np.repeat(np.arange(20), 3)
    distance = np.tile([1.0, 1.6, 2.4], 20) + rng.uniform(-0.1, 0.1, 60)
    level = rng.normal(0.0, 0.05, 20)[views]  # each view's own gap, 5x the renderer's effect
    lossy = gap_statistics(views, distance, level + 0.01 * distance + rng.normal(0, 0.001, 60))
    assert lossy["slope_per_spacing"] == pytest.approx(0.01, abs=0.002)
    lo, hi = lossy["slope_interval_90"]
    assert lo <= 0.01 <= hi and lo > 0
    assert sum(b["n"] for b in lossy["bins"].values()) == 60
    honest = gap_statistics(views, distance, level + rng.normal(0, 0.001, 60))
    assert abs(honest["slope_per_spacing"]) < 0.002

    # adding back a renderer's loss undoes a fall with distance it caused
    R = np.eye(3)
    captured = np.array([[x, 0.0, 0.0] for x in range(-3, 4)], np.float64)
    ys = np.linspace(0.2, 2.0, 30)
    cands = [
        {"cam_from_world": np.hstack([R, -np.array([[0.0], [y], [0.0]])]).tolist(), "overall": 0.5 - 0.02 * y}
        | {"valid": True, "kind": "grid"}
        for y in ys
    ]
    assert render_corrected_spearman(cands, captured, 0.0, 1.0) == pytest.approx(-1.0)
    assert render_corrected_spearman(cands, captured, 0.03, 1.0) == pytest.approx(1.0)


def test_render_bias_refuses_block_sizes_it_cannot_use(synthetic_scene, capsys):
    from benchmarks import render_bias

    with pytest.raises(SystemExit) as bad:
        render_bias.main(["--scene", str(synthetic_scene.root), "--block-sizes", "4,x"])
    assert bad.value.code == 2 and "positive whole numbers" in capsys.readouterr().err
    with pytest.raises(SystemExit) as big:  # 12 views: a block of 11 leaves one camera to render from
        render_bias.main(["--scene", str(synthetic_scene.root), "--block-sizes", "11", "--no-recommend"])
    assert big.value.code == 2 and "fewer than 2 of the 12 views" in capsys.readouterr().err
