"""The synthetic scene generator: exact, deterministic, and consistent with the scene model's projection."""

import numpy as np

from server.pipeline.geometry import camera_center, project
from server.pipeline.scene import read_scene
from server.pipeline.synthetic import backproject, basis_poses, default_K, make_scene, make_world


def test_rendered_points_project_where_the_scene_model_says():
    world = make_world(0)
    K = default_K(160, 120)
    cam_from_world = basis_poses(world, 9)[4]
    _, depth, points = world.render(K, cam_from_world, 160, 120, return_points=True)
    rows, cols = np.nonzero(np.isfinite(depth))
    uv, z = project(K, cam_from_world, points[rows, cols])
    assert np.all(z > 0)
    np.testing.assert_allclose(uv, np.stack([cols + 0.5, rows + 0.5], -1), atol=0.01)
    np.testing.assert_allclose(z, depth[rows, cols], rtol=1e-5)


def test_a_known_point_renders_at_its_projection():
    """The subject's centre, projected by the scene model, lands on the flower's seeded centre in the image."""
    world = make_world(0)
    K = default_K(200, 150)
    cam_from_world = basis_poses(world, 9)[0]
    rgb, depth = world.render(K, cam_from_world, 200, 150)
    ((u, v),) = project(K, cam_from_world, world.subject_point[None])[0]
    pixel = rgb[int(v), int(u)]
    assert pixel[0] < 130 and pixel[2] < 40  # the dark brown centre, not the yellow petals or the background
    xyz = backproject(K, cam_from_world, np.array([u]), np.array([v]), np.array([depth[int(v), int(u)]]))
    assert np.linalg.norm(xyz[0] - world.subject_point) < 0.02


def test_make_scene_is_deterministic_and_valid(tmp_path):
    a = make_scene(tmp_path / "a", seed=3, n_views=6, width=96, height=72, points=60)
    b = make_scene(tmp_path / "b", seed=3, n_views=6, width=96, height=72, points=60)
    assert np.array_equal(a.load_image(2), b.load_image(2))
    scene = read_scene(tmp_path / "a")  # validates poses, K and image sizes
    assert scene.units == "metric" and scene.source == "synthetic" and len(scene.views) == 6
    assert 0 < scene.bounds.near < 3.5 < scene.bounds.far
    # basis cameras lie on the z = 0 grid and look at the subject
    centres = np.stack([camera_center(v.cam_from_world) for v in scene.views])
    np.testing.assert_allclose(centres[:, 2], 0, atol=1e-12)
    subject = np.asarray(scene.extra["synthetic"]["subject_point"])
    for view in scene.views:
        uv, _ = project(view.camera.K, view.cam_from_world, subject[None])
        np.testing.assert_allclose(uv[0], [48, 36], atol=1e-6)


def test_other_seeds_give_other_worlds():
    K = default_K(64, 48)
    pose = basis_poses(make_world(0), 4)[0]
    assert not np.array_equal(make_world(0).render(K, pose, 64, 48)[0], make_world(1).render(K, pose, 64, 48)[0])


def test_a_plane_whose_extension_is_hit_but_not_its_patch_is_skipped():
    """A portrait phone camera beside a small patch: its rays hit the patch's plane, no pixel falls inside it
    (this raised OpenCV's -215 !_map1.empty() in the texture lookup)."""
    from server.pipeline.geometry import look_at
    from server.pipeline.synthetic import SyntheticWorld, TexturedPlane

    patch = TexturedPlane(
        "patch", np.array([0.0, 0.0, 5.0]), np.eye(3)[0], np.eye(3)[1], 0.05, 0.05, np.full((8, 8, 3), 200, np.uint8)
    )
    world = SyntheticWorld([patch], np.array([0.0, 0.0, 5.0]))
    K = default_K(412, 915)
    cam_from_world = look_at(np.array([3.0, 0.0, 0.0]), np.array([3.0, 0.0, 5.0]))  # looks at the plane, 3 m aside
    rgb, depth = world.render(K, cam_from_world, 412, 915)
    assert rgb.shape == (915, 412, 3) and np.all(np.isinf(depth)) and np.all(rgb == world.background)


def test_the_demo_world_renders_from_any_pose_of_a_phone_plan():
    """A portrait 412 x 915 camera over a 3.5 m x 2 m plan around the subject, turned up to 40 degrees off it:
    every pose renders (planes out of view are skipped)."""
    from server.pipeline.geometry import look_at

    world = make_world(0)
    K = default_K(412, 915) * np.array([[0.25, 1, 0.25], [1, 0.25, 0.25], [1, 1, 1]])  # the same view, 4x fewer pixels
    w, h = 103, 229
    for x in np.linspace(-1.75, 1.75, 5):
        for y in np.linspace(-1.0, 1.0, 3):
            for dx in (-3.0, 0.0, 3.0):
                centre = np.array([x, y, 0.5])
                cam_from_world = look_at(centre, world.subject_point + np.array([dx, 0.0, 0.0]))
                rgb, depth = world.render(K, cam_from_world, w, h)
                assert rgb.shape == (h, w, 3) and depth.shape == (h, w)
