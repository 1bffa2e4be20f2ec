"""The subject from geometry: where the basis views' axes converge, and how any camera frames it."""

import numpy as np
import pytest

from server.errors import SceneError
from server.pipeline.geometry import look_at
from server.pipeline.scene import scene_from_json
from server.pipeline.subject import FramingConfig, estimate_subject, frame_subject, placement_score, ray_convergence

W, H = 160, 120
K = np.array([[144.0, 0, 80], [0, 144.0, 60], [0, 0, 1]])
TARGET = np.array([0.3, -0.2, 4.0])


def converging(n=9, target=TARGET):
    return np.stack(
        [look_at(np.array([x, y, 0.0]), target) for x in np.linspace(-1, 1, 3) for y in np.linspace(-0.6, 0.6, 3)][:n]
    )


def test_converging_axes_meet_at_the_subject():
    centre, spread = ray_convergence(converging())
    np.testing.assert_allclose(centre, TARGET, atol=1e-9)
    assert spread > 8
    s = estimate_subject(converging(), K, W, H, focus_depth=2.0)
    assert s.source == "rays" and np.allclose(s.center_world, TARGET)
    assert len(s.points_world) > 50 and s.radius > 0


def test_parallel_axes_fall_back_to_the_focus_depth_on_the_mean_axis():
    parallel = np.stack([look_at(np.array([x, 0.0, 0.0]), np.array([x, 0.0, 1.0])) for x in (-0.2, 0.0, 0.2)])
    s = estimate_subject(parallel, K, W, H, focus_depth=3.0)
    assert s.source == "axis"
    np.testing.assert_allclose(s.center_world, [0.0, 0.0, 3.0], atol=1e-9)


def test_sparse_points_near_the_centre_give_the_extent_and_a_given_subject_wins():
    rng = np.random.default_rng(0)
    radius = estimate_subject(converging(), K, W, H, 2.0).radius
    d = rng.normal(size=(400, 3))
    near = TARGET + d / np.linalg.norm(d, axis=1, keepdims=True) * radius * rng.uniform(0, 0.95, (400, 1)) ** (1 / 3)
    far = rng.normal(0, 5, (500, 3)) + np.array([0, 0, 10])
    s = estimate_subject(converging(), K, W, H, 2.0, points_world=np.concatenate([near, far]))
    assert s.source == "points" and len(s.points_world) >= 300
    from_near = np.isin(s.points_world.view([("", float)] * 3), near.view([("", float)] * 3)).mean()
    assert from_near >= 0.99  # the background behind the subject is left out (a straggler or two may stay)
    assert np.linalg.norm(s.center_world - TARGET) < 0.1 * radius
    assert np.linalg.norm(s.points_world - s.center_world, axis=1).max() <= s.radius
    # a sliver of points (SIFT found only one edge of the subject) says too little: the sphere is kept
    sliver = TARGET + rng.normal(0, 0.02 * radius, (200, 3))
    s = estimate_subject(converging(), K, W, H, 2.0, points_world=sliver)
    assert len(s.points_world) == 200 and np.isclose(np.linalg.norm(s.points_world - TARGET, axis=1), radius).all()
    given = estimate_subject(converging(), K, W, H, 2.0, given={"center": [1, 2, 3], "radius": 0.5})
    assert given.source == "given" and np.allclose(given.center_world, [1, 2, 3]) and given.radius == 0.5


def test_a_camera_that_frames_the_subject_whole_does_not_cut_it():
    s = estimate_subject(converging(), K, W, H, 2.0, given={"center": TARGET.tolist(), "radius": 0.3})
    f = frame_subject(s, K, W, H, look_at(np.zeros(3), TARGET)[None])
    assert not f.cuts[0] and f.inside[0] == pytest.approx(1.0) and np.allclose(f.center_xy[0], 0.5, atol=1e-6)
    assert 0 < f.size[0] < 0.5 and f.placement[0] == pytest.approx(1.0)


@pytest.mark.parametrize("why", ["turned_away", "too_close", "behind", "centre_at_edge"])
def test_cameras_that_cut_the_subject_are_flagged(why):
    s = estimate_subject(converging(), K, W, H, 2.0, given={"center": TARGET.tolist(), "radius": 0.3})
    if why == "turned_away":  # looking ~27 degrees to the side: part of the subject is outside the frame
        pose = look_at(np.zeros(3), TARGET + np.array([2.2, 0, 0]))
    elif why == "too_close":  # the subject is larger than the frame
        pose = look_at(TARGET - np.array([0, 0, 0.5]), TARGET)
    elif why == "behind":
        pose = look_at(np.zeros(3), -TARGET)
    else:  # a tiny subject whose centre sits 2 % from the left edge
        s = estimate_subject(converging(), K, W, H, 2.0, given={"center": TARGET.tolist(), "radius": 0.001})
        u = 0.02 * W
        direction = np.linalg.inv(K) @ np.array([u, H / 2, 1.0])
        pose = look_at(np.zeros(3), TARGET)
        R = pose[:, :3]
        # turn the camera about its y axis so the subject projects at u
        ang = np.arctan(direction[0])
        c, si = np.cos(-ang), np.sin(-ang)
        Ry = np.array([[c, 0, si], [0, 1, 0], [-si, 0, c]])
        pose = np.concatenate([Ry.T @ R, np.zeros((3, 1))], axis=1)
        assert frame_subject(s, K, W, H, pose[None]).center_xy[0][0] == pytest.approx(0.02, abs=1e-3)
    f = frame_subject(s, K, W, H, pose[None])
    assert f.cuts[0]
    assert (
        not frame_subject(
            s, K, W, H, pose[None], FramingConfig(min_inside=0.0, edge_margin=0.0, extent_margin=-1.0)
        ).cuts[0]
        or why == "behind"
    )


def test_a_subject_that_touches_the_frames_edge_is_cut():
    """All of it inside, but its extent reaches the left edge (a side view that ends at the snout): cut."""
    s = estimate_subject(converging(), K, W, H, 2.0, given={"center": TARGET.tolist(), "radius": 0.3})
    base = look_at(np.zeros(3), TARGET)

    def turned(angle: float) -> np.ndarray:  # the camera turned about its own y axis
        c, si = np.cos(angle), np.sin(angle)
        return np.concatenate([np.array([[c, 0, si], [0, 1, 0], [-si, 0, c]]) @ base[:, :3], base[:, 3:]], axis=1)

    def left_of_box(pose) -> float:
        cam = (pose[:, :3] @ s.points_world.T).T + pose[:, 3]
        return float(np.percentile(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], 2) / W)

    angles = np.linspace(-0.5, 0.5, 4001)
    touching = turned(angles[np.argmin([abs(left_of_box(turned(a)) - 0.005) for a in angles])])
    clear = turned(angles[np.argmin([abs(left_of_box(turned(a)) - 0.03) for a in angles])])
    assert left_of_box(touching) == pytest.approx(0.005, abs=0.002)
    f = frame_subject(s, K, W, H, np.stack([touching, clear]))
    assert f.inside[0] == pytest.approx(1.0) and f.cuts[0] and not f.cuts[1]
    assert not frame_subject(s, K, W, H, touching[None], FramingConfig(extent_margin=0.0)).cuts[0]


def test_placement_prefers_thirds_and_middle_to_edges():
    v = placement_score(np.array([[1 / 3, 1 / 3], [0.5, 0.5], [0.05, 0.5], [0.42, 0.42]]))
    assert v[0] == pytest.approx(1) and v[1] == pytest.approx(1) and v[2] < -0.9 and -0.9 < v[3] < 0.9


def _doc(subject):
    return {
        "format": "vantage.scene/1",
        "images": [
            {"name": "a.png", "width": 4, "height": 3, "K": K.tolist(), "cam_from_world": np.eye(3, 4).tolist()}
        ],
        "subject": subject,
    }


def test_scene_json_subject_is_validated(tmp_path):
    scene = scene_from_json(_doc({"center": [0, 0, 3], "radius": 0.4}), tmp_path, check_images=False)
    assert scene.extra["subject"]["radius"] == 0.4
    for bad in ({"center": [0, 0], "radius": 1}, {"center": [0, 0, 1], "radius": -1}, {"radius": 1}, "here"):
        with pytest.raises(SceneError, match="subject"):
            scene_from_json(_doc(bad), tmp_path, check_images=False)


def test_the_subject_is_what_the_views_aim_at_not_what_sits_at_their_edges():
    """Close-ups that each aim at one part of a tall subject together give all of it; points that only ever sit at
    the edges of the frames (the wall beside it) are not the subject."""
    rng = np.random.default_rng(1)
    top, bottom = TARGET + [0, -0.6, 0], TARGET + [0, 0.6, 0]  # (y down: the top is at -y)
    cams = np.concatenate([converging(9, top), converging(9, bottom)])
    subject = np.concatenate([top + rng.normal(0, 0.25, (300, 3)), bottom + rng.normal(0, 0.25, (300, 3))])
    wall = TARGET + np.column_stack(
        [rng.choice([-1, 1], 400) * rng.uniform(1.8, 2.4, 400), rng.uniform(-1, 1, 400), rng.uniform(0.3, 0.5, 400)]
    )
    s = estimate_subject(cams, K, W, H, 2.0, points_world=np.concatenate([subject, wall]))
    assert s.source == "points"
    ys = s.points_world[:, 1]
    assert ys.min() < top[1] - 0.1 and ys.max() > bottom[1] + 0.1  # both ends of the subject
    assert np.abs(s.points_world[:, 0] - TARGET[0]).max() < 1.0  # and nothing of the wall at the sides


def test_a_view_from_behind_faces_away_from_what_the_views_aimed_at():
    """The subject's points (a face towards the basis cameras) carry normals; a camera behind it sees little of its
    surface and faces away, one in front faces it, and the objective then treats the first like a cut."""
    from server.pipeline.aesthetics.viewpoint import ViewpointConfig

    rng = np.random.default_rng(2)
    d = rng.normal(size=(800, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = -np.abs(d[:, 2])  # the half of a 0.5 m ball that faces the cameras (they are at z = 0, it at z = 4)
    face = TARGET + 0.5 * d
    s = estimate_subject(converging(), K, W, H, 2.0, points_world=face)
    assert s.source == "points" and s.normals_world is not None and 0 < s.reference_facing <= 1
    outward = np.sum(s.normals_world * (s.points_world - s.center_world), axis=1) > 0
    assert outward.mean() > 0.9  # normals point out of the face, towards where it was seen from
    front = look_at(np.array([0.1, -0.1, 0.5]), TARGET)
    behind = look_at(TARGET + np.array([0.2, 0.0, 3.5]), TARGET)
    f = frame_subject(s, K, W, H, np.stack([front, behind]))
    assert f.facing[0] > 0.9 and f.facing[1] < 0.3
    assert not f.faces_away[0] and f.faces_away[1] and f.rejected().tolist() == [False, True]
    assert f.entry(1)["faces_away"] is True and "facing" in f.entry(0)
    sphere = estimate_subject(converging(), K, W, H, 2.0)  # no points: no normals, nothing faces away
    g = frame_subject(sphere, K, W, H, np.stack([front, behind]))
    assert g.faces_away is None and g.rejected().tolist() == g.cuts.tolist()
    assert ViewpointConfig().framing.min_facing == FramingConfig().min_facing


# ---------------------------------------------------------------- the subject from the MPIs' depth

WALL_Z, HEAD, HEAD_R, SNOUT, SNOUT_R = 5.0, np.array([0.0, 0.0, 4.5]), 0.4, np.array([0.45, 0.05, 4.4]), 0.12
DW, DH = 64, 48
DK = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])


def _ray_depth(pose, spheres, wall_z=WALL_Z):
    """(DH, DW) z-depth of the nearest hit among a wall at z = wall_z and spheres, for a camera looking along +z."""
    R, t = pose[:, :3], pose[:, 3]
    c = -R.T @ t
    y, x = np.mgrid[0:DH, 0:DW]
    rays_cam = np.linalg.inv(DK) @ np.stack([x.ravel() + 0.5, y.ravel() + 0.5, np.ones(x.size)])
    d = (R.T @ rays_cam).T  # world directions with camera-z 1
    best = (wall_z - c[2]) / d[:, 2]
    for centre, radius in spheres:
        oc = c - centre
        b = d @ oc
        a = np.sum(d * d, axis=1)
        disc = b * b - a * (oc @ oc - radius**2)
        s = (-b - np.sqrt(np.maximum(disc, 0))) / a
        best = np.where((disc > 0) & (s > 0) & (s < best), s, best)
    return best.reshape(DH, DW)  # the ray parameter is the camera z (rays have camera-z 1)


def _head_on_a_wall(spheres):
    """A 5 x 5 grid of cameras looking at a head (with a snout SIFT found no points on) mounted on a wall: the
    sparse points lie on the wall around it and on the head, the depth maps show everything."""
    from server.pipeline.subject import DepthView

    grid = [(x, y) for x in np.linspace(-0.6, 0.6, 5) for y in (-0.4, -0.2, 0, 0.2, 0.4)]
    poses = np.stack([look_at(np.array([x, y, 0.0]), HEAD) for x, y in grid])
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1.5, 1.5, 1500), rng.uniform(-1.2, 1.2, 1500), np.full(1500, WALL_Z)])
    wall = wall[np.linalg.norm(wall[:, :2] - HEAD[:2], axis=1) > HEAD_R]
    u = rng.normal(size=(800, 3))
    u[:, 2] = -np.abs(u[:, 2])  # the side facing the cameras
    head = HEAD + HEAD_R * u / np.linalg.norm(u, axis=1, keepdims=True)
    views = [DepthView(DK, p, _ray_depth(p, spheres)) for p in poses]
    return poses, np.concatenate([wall, head]), views


def test_the_depth_maps_give_the_whole_subject_without_the_wall_behind_it():
    from server.pipeline.subject import foreground_subject

    poses, points, views = _head_on_a_wall([(HEAD, HEAD_R), (SNOUT, SNOUT_R)])
    sparse = estimate_subject(poses, DK, DW, DH, 4.5, points_world=points)
    assert sparse.source == "points"
    assert np.isclose(sparse.points_world[:, 2], WALL_Z).mean() > 0.25  # the aimed-at points include the wall
    dense = foreground_subject(sparse, points, views, DK, DW, DH)
    assert dense is not None and dense.source == "depth"
    assert (dense.points_world[:, 2] < WALL_Z - 0.05).all()  # no wall
    assert dense.points_world[:, 0].max() > SNOUT[0] + 0.5 * SNOUT_R  # the snout, which had no sparse point
    assert sparse.points_world[:, 0][sparse.points_world[:, 2] < WALL_Z - 0.05].max() < HEAD_R + 0.01
    # a camera whose right edge passes through the snout cuts the subject; one that takes in the snout does not
    x = 0.5 - (DW - DK[0, 2]) / DK[0, 0] * SNOUT[2]
    crop = look_at(np.array([x, 0.0, 0.0]), np.array([x, 0.0, 4.5]))
    whole = look_at(np.array([0.1, 0.0, -0.6]), np.array([0.1, 0.0, 4.5]))
    f = frame_subject(dense, DK, DW, DH, np.stack([crop, whole]))
    assert f.cuts.tolist() == [True, False], (f.inside, f.center_xy)


def test_a_flat_subject_or_a_scene_without_a_background_plane_keeps_the_sparse_points():
    from server.pipeline.subject import foreground_subject

    poses, points, views = _head_on_a_wall([])  # a painting on the wall: the aimed-at points lie on the plane
    flat = points[np.isclose(points[:, 2], WALL_Z)]
    sparse = estimate_subject(poses, DK, DW, DH, 4.5, points_world=flat)
    assert sparse.source == "points" and foreground_subject(sparse, flat, views, DK, DW, DH) is None
    rng = np.random.default_rng(1)
    cloud = HEAD + rng.normal(0, 0.5, (3000, 3))  # foliage: no plane holds a third of the points
    poses, _, views = _head_on_a_wall([(HEAD, HEAD_R)])
    sparse = estimate_subject(poses, DK, DW, DH, 4.5, points_world=cloud)
    assert foreground_subject(sparse, cloud, views, DK, DW, DH) is None


def test_an_mpi_depth_map_is_the_depth_of_what_shows_through():
    from server.pipeline.mpi import expected_depth

    rgba = np.zeros((3, 4, 5, 4), np.uint8)
    depths = np.array([8.0, 4.0, 2.0])  # plane 0 farthest
    rgba[0, ..., 3] = 255
    np.testing.assert_allclose(expected_depth(rgba, depths), 8.0, rtol=1e-6)
    rgba[2, :2, ..., 3] = 255  # an opaque near plane over the top half hides the far one there
    d = expected_depth(rgba, depths)
    np.testing.assert_allclose(d[:2], 2.0, rtol=1e-6)
    np.testing.assert_allclose(d[2:], 8.0, rtol=1e-6)


def test_vantage_score_reads_the_subject_the_last_recommendation_found_from_depth(tmp_path):
    """``vantage score --scene`` builds no MPIs: it reads the subject from depth a recommendation kept, and only
    while the scene's poses are those it was found with."""
    import copy
    import dataclasses

    from server.pipeline.recommend import cached_depth_subject, save_depth_subject
    from server.pipeline.subject import foreground_subject

    poses, points, views = _head_on_a_wall([(HEAD, HEAD_R), (SNOUT, SNOUT_R)])
    dense = foreground_subject(estimate_subject(poses, DK, DW, DH, 4.5, points_world=points), points, views, DK, DW, DH)
    assert dense is not None
    scene = scene_from_json(_doc(None), tmp_path, check_images=False)
    scene.points_world = points
    save_depth_subject(tmp_path / "cache", scene, dense)
    back = cached_depth_subject(tmp_path / "cache", scene)
    assert back is not None and back.source == "depth" and back.extent_percentile == dense.extent_percentile
    np.testing.assert_array_equal(back.points_world, dense.points_world)
    np.testing.assert_array_equal(back.normals_world, dense.normals_world)
    assert back.reference_facing == dense.reference_facing
    bare = dataclasses.replace(dense, normals_world=None, reference_facing=None)  # no normals: no facing test
    save_depth_subject(tmp_path / "bare", scene, bare)
    back = cached_depth_subject(tmp_path / "bare", scene)
    assert back is not None and back.normals_world is None and back.reference_facing is None
    moved = copy.deepcopy(scene)
    moved.views[0].cam_from_world[0, 3] += 0.1  # re-posed since: the kept subject no longer holds
    assert cached_depth_subject(tmp_path / "cache", moved) is None
    assert cached_depth_subject(tmp_path / "elsewhere", scene) is None


def test_the_users_marks_say_which_of_two_things_is_the_subject():
    """A capture that aims between two objects (a vase and a lamp): the views' own estimate sits between them; two
    marks from different places, each pointed at the lamp, give the lamp, and so does one mark, where the first
    sparse points along its axis are the lamp's (not the wall behind)."""
    rng = np.random.default_rng(3)
    lamp, vase = np.array([0.9, 0.0, 4.0]), np.array([-0.9, 0.0, 4.0])
    cams = converging(9, np.array([0.0, 0.0, 4.0]))

    def blob(c, n=300, r=0.6):
        d = rng.normal(size=(n, 3))
        return c + d / np.linalg.norm(d, axis=1, keepdims=True) * r * rng.uniform(0, 1, (n, 1)) ** (1 / 3)

    wall = np.column_stack([rng.uniform(-3, 3, 800), rng.uniform(-2, 2, 800), np.full(800, 7.0)])
    points = np.concatenate([blob(lamp), blob(vase), wall])
    plain = estimate_subject(cams, K, W, H, 2.0, points_world=points)
    assert np.linalg.norm(plain.center_world - lamp) > 0.5  # the views alone do not know it is the lamp

    two = [look_at(np.array([-0.5, 0.0, 0.0]), lamp), look_at(np.array([1.5, -0.3, 0.5]), lamp)]
    s = estimate_subject(cams, K, W, H, 2.0, points_world=points, given={"marks": np.stack(two).tolist()})
    assert s.source == "marked" and np.linalg.norm(s.center_world - lamp) < 0.1
    assert np.linalg.norm(s.points_world - lamp, axis=1).max() < 0.7  # the lamp's points, not the vase's
    assert s.normals_world is not None  # real points: the facing test applies

    one = estimate_subject(cams, K, W, H, 2.0, points_world=points, given={"marks": [two[0].tolist()]})
    assert one.source == "marked" and np.linalg.norm(one.center_world - lamp) < 0.15
    # without sparse points a single mark takes its depth from where the views' axes converge
    alone = estimate_subject(cams, K, W, H, 2.0, given={"marks": [two[0].tolist()]})
    assert alone.source == "marked" and abs(np.linalg.norm(alone.center_world - [-0.5, 0, 0]) - 4.0) < 0.6


def test_scene_json_marks_are_validated(tmp_path):
    mark = look_at(np.zeros(3), TARGET)
    scene = scene_from_json(_doc({"marks": [mark.tolist()]}), tmp_path, check_images=False)
    np.testing.assert_allclose(scene.extra["subject"]["marks"][0], mark[:3])
    squashed = mark.copy()
    squashed[:3, :3] *= 2
    for bad in ({"marks": []}, {"marks": [[1, 2, 3]]}, {"marks": "lamp"}, {"marks": [squashed.tolist()]}):
        with pytest.raises(SceneError, match="marks"):
            scene_from_json(_doc(bad), tmp_path, check_images=False)


def test_a_mark_takes_in_the_whole_thing_it_is_on_and_not_the_next():
    """``connected_to``: from the points near the mark, through steps shorter than half a radius: a chain of
    points reaching three radii away (a fox's head above the chest a mark is on) is in, a cluster beyond a gap of
    one radius (the vase beside the lamp) is not."""
    from server.pipeline.subject import connected_to

    rng = np.random.default_rng(5)
    chain = np.column_stack([np.linspace(0, 3, 120), rng.normal(0, 0.35, 120), rng.normal(0, 0.35, 120)])
    apart = np.column_stack([rng.normal(-2.0, 0.2, 80), rng.normal(0, 0.2, 80), rng.normal(0, 0.2, 80)])
    got = connected_to(np.concatenate([chain, apart]), np.zeros(3), 1.0)
    assert got is not None and got[:, 0].max() > 2.9 and got[:, 0].min() > -0.5
    assert connected_to(apart, np.zeros(3), 1.0) is None  # nothing near the mark: no extent from points
