"""Model quality checks (server/pipeline/sfm_quality.py): each check fires on the defect it is for, and stays quiet
on a clean model."""

import cv2
import numpy as np

from guidance.rotations import random_rotation
from server.pipeline import sfm_quality
from server.pipeline.geometry import look_at


def _path(n=20):
    """An ordered capture: cameras along a smooth arc, all looking at the origin region."""
    names = [f"frame_{i:03d}.jpg" for i in range(n)]
    poses = [look_at(np.array([np.cos(a) * 2, 0.0, np.sin(a) * 2 - 3]), np.zeros(3)) for a in np.linspace(1.2, 1.9, n)]
    return names, np.stack(poses)


def _assess(names, poses, **kw):
    args = dict(
        total=len(names),
        mean_reprojection_error_px=0.6,
        mean_track_length=6.0,
        points_per_view=[500] * len(names),
        points=3000,
        ordered=True,
    )
    args.update(kw)
    return sfm_quality.assess(names, poses, **args)


def test_clean_model_is_reliable():
    names, poses = _path()
    q = _assess(names, poses)
    assert q.reliable and q.reasons == [] and q.neighbour_jumps == []
    assert q.to_json()["reliable"] is True


def test_fold_in_an_ordered_capture_is_a_jump():
    names, poses = _path()
    folded = poses.copy()
    R = random_rotation(np.random.default_rng(0))
    folded[12:, :, :3] = folded[12:, :, :3] @ R.T  # a branch rotated away: a mirrored / folded part of the model
    q = _assess(names, folded)
    assert not q.reliable and q.neighbour_jumps[0]["from"] == "frame_011.jpg"
    assert "jump" in q.reasons[0]
    assert _assess(names, folded, ordered=False).reliable  # unordered input: neighbours mean nothing


def test_position_jump_is_found():
    names, poses = _path()
    jumped = poses.copy()
    jumped[10:, :, 3] += np.array([0.0, 0.0, 1.5])  # the second half shifted by a large step
    q = _assess(names, jumped)
    assert [j["to"] for j in q.neighbour_jumps] == ["frame_010.jpg"]


def test_reprojection_track_length_and_points_per_view():
    names, poses = _path()
    assert "reprojection" in _assess(names, poses, mean_reprojection_error_px=3.2).reasons[0]
    assert "track length" in _assess(names, poses, mean_track_length=2.1).reasons[0]
    assert "3D points" in _assess(names, poses, points_per_view=[20] * len(names)).reasons[0]
    assert not _assess(names, poses, mean_reprojection_error_px=float("nan")).reliable


def test_ar_residual():
    names, poses = _path()
    centres = -np.einsum("nji,nj->ni", poses[:, :3, :3], poses[:, :3, 3])
    ar = 0.37 * centres @ random_rotation(np.random.default_rng(2)).T + 5.0  # same path, another frame and scale
    q = _assess(names, poses, ar_centres=ar)
    assert q.reliable and q.ar_residual_rel < 1e-9
    shuffled = ar[np.random.default_rng(3).permutation(len(ar))]
    q = _assess(names, poses, ar_centres=shuffled)
    assert not q.reliable and "AR poses" in q.reasons[0]
    partial = ar.copy()
    partial[:-2] = np.nan  # too few known centres: no verdict
    assert _assess(names, poses, ar_centres=partial).ar_residual_rel is None


def test_score_prefers_more_registered_then_reliable():
    names, poses = _path()
    good = _assess(names, poses)
    worse = _assess(names, poses, mean_reprojection_error_px=3.0)
    fewer = _assess(names[:-1], poses[:-1], total=len(names))
    assert good.score() > worse.score() and worse.score() > fewer.score()


def test_loop_pairs_span_the_sequence_and_skip_neighbours():
    from server.pipeline.poses import loop_pairs

    assert loop_pairs(10, overlap=10) == []
    pairs = loop_pairs(200, overlap=10, keyframes=20)
    assert all(0 <= i < j < 200 and j - i > 10 for i, j in pairs)
    assert (0, 190) in pairs  # the end of the sequence meets its start
    assert len(pairs) == len(set(pairs)) and 150 < len(pairs) <= 190


def test_looks_ordered():
    from server.pipeline.poses import looks_ordered

    assert looks_ordered([f"frame_{i:04d}.jpg" for i in range(30)])
    assert looks_ordered([f"images/IMG_{i}.JPG" for i in range(100, 110)] + ["images/cover.jpg"])
    assert not looks_ordered(["beach.jpg", "cat.png", "dog.jpg", "tree.jpg", "sky.jpg"])
    assert not looks_ordered(["a1.jpg", "b2.jpg", "c3.jpg", "d4.jpg"])
    assert not looks_ordered(["f1.jpg", "f2.jpg"])


def test_a_gap_in_the_numbering_allows_a_larger_step():
    """Frames deleted from a capture (fox: 0054 -> 0068) make a real large step, not a fold."""
    n = 30
    poses = [
        look_at(np.array([np.cos(a) * 2, 0.0, np.sin(a) * 2 - 3]), np.zeros(3))
        for a in np.linspace(0.0, np.radians(150), n)
    ]
    keep = [i for i in range(n) if not 12 <= i < 22]  # ten frames deleted in the middle
    names = [f"{i + 1:04d}.jpg" for i in keep]
    q = _assess(names, np.stack([poses[i] for i in keep]))
    assert q.reliable, q.reasons
    renamed = [f"{k + 1:04d}.jpg" for k in range(len(keep))]  # the same step without a gap in the numbers: a jump
    assert not _assess(renamed, np.stack([poses[i] for i in keep])).reliable


def _pair_rays(cam_from_world_1, cam_from_world_2, n=200, seed=0):
    """Normalised image coordinates of the same random 3D points in two cameras (true matches)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-1, -1, 3], [1, 1, 5], (n, 3))
    rays = []
    for m in (cam_from_world_1, cam_from_world_2):
        p = pts @ m[:3, :3].T + m[:3, 3]
        rays.append(p[:, :2] / p[:, 2:])
    return rays


def test_view_graph_agreement_of_true_and_flipped_poses():
    a = look_at(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 4.0]))
    b = look_at(np.array([0.3, 0.05, 0.0]), np.array([0.0, 0.0, 4.0]))
    r1, r2 = _pair_rays(a, b)
    assert sfm_quality.pair_agreement(a, b, r1, r2, focal_px=500.0) > 0.99
    flipped = b.copy()
    roll = np.array([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]])  # the view turned upside down (a 180 degree flip)
    flipped[:3, :3] = roll @ b[:3, :3]
    flipped[:3, 3] = roll @ b[:3, 3]
    assert sfm_quality.pair_agreement(a, flipped, r1, r2, focal_px=500.0) < 0.1
    tilted = b.copy()
    axis = np.array([0.6, 0.8, 0.0])
    tilted[:3, :3] = cv2.Rodrigues(np.radians(12.0) * axis)[0] @ b[:3, :3]
    tilted[:3, 3] = -tilted[:3, :3] @ np.array([0.3, 0.05, 0.0])
    assert sfm_quality.pair_agreement(a, tilted, r1, r2, focal_px=500.0) < 0.2  # 12 degrees off: contradicted
    still = a.copy()  # no baseline: the rotation-only transfer explains the matches of a camera that only turned
    r1, r2 = _pair_rays(a, still)
    assert sfm_quality.pair_agreement(a, still, r1, r2, focal_px=500.0) > 0.99


def test_view_graph_outliers_need_a_majority():
    pairs = [
        ("v1", "v2", 1.0),
        ("v2", "v3", 1.0),
        ("v1", "v3", 1.0),
        ("v3", "v4", 0.0),
        ("v2", "v4", 0.1),
        ("v4", "v5", 0.9),
        ("v1", "v5", 1.0),
        ("v2", "v5", 0.0),
    ]  # v2-v5: one false pair of two good views
    assert sfm_quality.view_graph_outliers(pairs) == ["v4"]
    names, poses = _path()
    q = _assess(names, poses, pair_agreements=[(names[0], names[1], 0.0), (names[0], names[2], 0.1)])
    assert not q.reliable and "view-graph" in q.reasons[0] and q.view_graph_outliers == [names[0]]


def test_view_graph_votes_are_weighted_by_inliers():
    """Fox: a correct view with many weak false loop pairs (40 inliers) and fewer strong true ones (900) is fine; a
    flipped view, whose strong pairs disagree, is not."""
    strong_ok = [("v0", f"n{i}", 1.0, 900) for i in range(3)]
    weak_bad = [("v0", f"far{i}", 0.0, 40) for i in range(4)]
    assert "v0" not in sfm_quality.view_graph_outliers(strong_ok + weak_bad)
    strong_bad = [("v0", f"n{i}", 0.0, 900) for i in range(3)]
    weak_ok = [("v0", f"far{i}", 1.0, 40) for i in range(4)]
    assert "v0" in sfm_quality.view_graph_outliers(strong_bad + weak_ok)


def test_a_jump_the_matches_confirm_is_a_cut_not_a_fold():
    """A video with frames cut out has a real large step between neighbours; the strong pairs bridging it, explained
    by the model, confirm it. A fold's bridging pairs contradict it."""
    names, poses = _path()
    folded = poses.copy()
    folded[12:, :, :3] = folded[12:, :, :3] @ random_rotation(np.random.default_rng(0)).T
    agree = [(names[i], names[i + 1], 1.0, 500) for i in range(len(names) - 1) if i != 11]
    bridges = [(names[10], names[13], 0.97, 300), (names[8], names[16], 0.95, 150)]
    confirmed = _assess(names, folded, pair_agreements=agree + bridges)
    assert confirmed.reliable and confirmed.confirmed_steps[0]["from"] == names[11]
    weak = _assess(names, folded, pair_agreements=agree + [(a, b, s, 40) for a, b, s, _ in bridges])
    assert not weak.reliable and weak.neighbour_jumps[0]["from"] == names[11]  # too few matches to confirm
    one = _assess(names, folded, pair_agreements=agree + bridges[:1])
    assert not one.reliable  # one pair is not enough
    false_pair = (names[9], names[14], 0.96, 120)  # a tile matched to a tile, which the fold explains ...
    contradicted = _assess(
        names,
        folded,
        pair_agreements=agree + [false_pair, (names[10], names[13], 0.05, 600), (names[11], names[12], 0.0, 800)],
    )
    assert not contradicted.reliable  # ... outweighed by the true neighbours the fold contradicts
