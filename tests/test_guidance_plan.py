"""The basis-view capture plan: LLFF's view-count formula, the grid facing the subject, serpentine order, coverage."""

import json
import math

import numpy as np
import pytest

from guidance.coach import pose_error
from guidance.frames import column_major_from_matrix
from guidance.plan import CapturePlan, basis_view_count, grid_shape, make_plan, serpentine


def start_pose(yaw_deg=30.0, pitch_deg=-10.0, center=(0.5, 1.4, -0.2)):
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    Ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    M = np.eye(4)
    M[:3, :3] = Ry @ Rx
    M[:3, 3] = center
    return M


def test_formula_worked_example_is_36():
    assert basis_view_count(480, 2.0, 2.0) == 36


@pytest.mark.parametrize(
    "W,z,S", [(480, 2.0, 2.0), (504, 1.3, 1.0), (640, 3.0, 1.5), (256, 1.0, 1.0), (1008, 2.5, 1.2)]
)
def test_count_is_the_smallest_n_meeting_the_llff_bound(W, z, S):
    n = basis_view_count(W, z, S, min_views=1, max_views=10_000)
    assert W / math.sqrt(n) <= 80 * z / S + 1e-9
    assert n == 1 or W / math.sqrt(n - 1) > 80 * z / S


def test_count_is_clamped():
    assert basis_view_count(480, 0.5, 2.0) == 100  # 576 by the formula
    assert basis_view_count(100, 5.0, 0.5) == 4  # 1 by the formula
    with pytest.raises(ValueError):
        basis_view_count(480, 0.0, 2.0)


def test_grid_shape_covers_n_with_the_aspect():
    assert grid_shape(36, 1.0) == (6, 6)
    assert grid_shape(36, 2.0) == (4, 9)
    for n in range(1, 60):
        r, c = grid_shape(n, 1.5)
        assert r * c >= n and (r - 1) * c < n


def test_serpentine_order_visits_neighbours():
    order = serpentine(4, 5)
    assert order[:6] == [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (1, 4)]
    assert sorted(order) == [(r, c) for r in range(4) for c in range(5)]
    for (r0, c0), (r1, c1) in zip(order, order[1:]):
        assert abs(r1 - r0) + abs(c1 - c0) == 1


def test_default_plan_has_36_cells_in_serpentine_order():
    plan = make_plan(start_pose())
    assert plan.n_views == 36 and len(plan.cells) == 36
    assert (plan.rows, plan.cols) == (4, 9)  # 2 m wide, 1 m high
    assert [c.index for c in plan.cells] == list(range(36))
    assert [(c.row, c.col) for c in plan.cells] == serpentine(4, 9)
    square = make_plan(start_pose(), height_m=2.0)
    assert (square.rows, square.cols) == (6, 6)


def test_cells_lie_on_the_levelled_plane_through_the_start_and_face_the_subject():
    start = start_pose()
    plan = make_plan(start, subject_distance_m=2.0, side_m=2.0)
    c0 = start[:3, 3]
    f0 = -start[:3, 2]
    np.testing.assert_allclose(plan.subject_world, c0 + 2.0 * f0)
    h = np.array([f0[0], 0, f0[2]]) / np.linalg.norm([f0[0], f0[2]])
    centres = np.stack([c.world_from_cam[:3, 3] for c in plan.cells])
    np.testing.assert_allclose((centres - c0) @ h, 0.0, atol=1e-12)  # a vertical plane through the start
    right = np.cross(h, [0, 1, 0])
    xs, ys = (centres - c0) @ right, centres[:, 1] - c0[1]
    assert xs.max() - xs.min() == pytest.approx(2.0 * 8 / 9)
    assert ys.max() - ys.min() == pytest.approx(1.0 * 3 / 4)
    assert xs.mean() == pytest.approx(0.0, abs=1e-12) and ys.mean() == pytest.approx(0.0, abs=1e-12)
    for cell in plan.cells:
        M = cell.world_from_cam
        np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-12)
        to_subject = plan.subject_world - M[:3, 3]
        np.testing.assert_allclose(-M[:3, 2], to_subject / np.linalg.norm(to_subject), atol=1e-12)
        assert M[1, 0] == pytest.approx(0.0, abs=1e-12)  # the image's x axis is horizontal: no roll
        assert M[1, 1] > 0  # and the phone is upright


def test_first_row_is_the_top_row_left_to_right():
    plan = make_plan(start_pose(yaw_deg=0.0, pitch_deg=0.0, center=(0, 1.5, 0)))
    a, b = plan.cells[0].world_from_cam[:3, 3], plan.cells[1].world_from_cam[:3, 3]
    assert a[1] > 1.5 and b[0] > a[0]  # above the start, moving right (world +x for a phone facing -z)


def test_coverage_tracks_done_cells_and_the_next_one():
    plan = make_plan(start_pose())
    assert plan.coverage([]) == {"done": [], "total": 36, "next": 0}
    caps = [plan.cells[i].world_from_cam.copy() for i in (0, 1, 5)]
    caps[1][:3, 3] += [0.03, -0.02, 0.01]  # a capture near, not at, cell 1
    cov = plan.coverage(caps)
    assert cov == {"done": [0, 1, 5], "total": 36, "next": 2}
    # 16-number phone matrices work too
    assert plan.coverage([column_major_from_matrix(c) for c in caps])["done"] == [0, 1, 5]


def test_coverage_rejects_far_or_wrongly_facing_captures():
    plan = make_plan(start_pose())
    far = plan.cells[3].world_from_cam.copy()
    far[:3, 3] += [0.0, 0.0, 0.5]
    turned = plan.cells[4].world_from_cam.copy()
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    turned[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ turned[:3, :3]
    assert plan.coverage([far, turned])["done"] == []
    everything = plan.coverage([c.world_from_cam for c in plan.cells])
    assert len(everything["done"]) == 36 and everything["next"] is None


def test_plan_round_trips_through_json():
    plan = make_plan(start_pose(), subject_distance_m=1.5, side_m=1.2, width_px=504)
    doc = json.loads(json.dumps(plan.to_json()))
    assert doc["format"] == "vantage.plan/1"
    assert len(doc["cells"][0]["ar_world_from_cam"]) == 16
    back = CapturePlan.from_json(doc)
    assert (back.n_views, back.rows, back.cols) == (plan.n_views, plan.rows, plan.cols)
    for a, b in zip(plan.cells, back.cells):
        np.testing.assert_allclose(a.world_from_cam, b.world_from_cam)
    caps = [plan.cells[2].world_from_cam]
    assert back.coverage(caps) == plan.coverage(caps)
    with pytest.raises(ValueError):
        CapturePlan.from_json({"format": "vantage.scene/1"})


def test_plan_cells_are_reachable_targets_for_the_coach():
    plan = make_plan(start_pose())
    e = pose_error(plan.start_world_from_cam, plan.cells[0].world_from_cam)
    assert e.up_m > 0 and e.right_m < 0  # top-left cell: up and to the left
