"""The coach: direction conventions, portrait/landscape invariance, the stateful policy (hysteresis, hold, capture,
coarse-to-fine), the velocity set-point and the serialisable state. Property tests use hypothesis."""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from guidance.coach import ACTIONS, Coach, instruct, pose_error
from guidance.frames import column_major_from_matrix, rotate_about_view_axis


def rot(axis, deg):
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    x, y, z = a
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def pose(yaw=0.0, pitch=0.0, roll=0.0, center=(0.0, 1.5, 0.0)):
    """Phone world_from_cam: heading yaw (left positive) about gravity, then pitch (up positive), then roll about
    the view axis (counter-clockwise on screen positive)."""
    M = np.eye(4)
    M[:3, :3] = rot([0, 1, 0], yaw) @ rot([1, 0, 0], pitch) @ rot([0, 0, 1], roll)
    M[:3, 3] = center
    return M


def person_axes(M):
    """Independent of guidance.coach: horizontal forward, horizontal right and gravity up of a phone pose."""
    f = -M[:3, 2]
    h = np.array([f[0], 0.0, f[2]])
    h /= np.linalg.norm(h)
    return np.cross(h, [0, 1, 0]), np.array([0.0, 1.0, 0.0]), h


def apply_step(M, step, fraction=1.0):
    """Move / rotate a phone pose as a person following ``step`` would (fraction of the amount)."""
    a, amount = step["action"], step["amount"] * fraction
    right, up, fwd = person_axes(M)
    out = M.copy()
    moves = {
        "move_right": right,
        "move_left": -right,
        "move_up": up,
        "move_down": -up,
        "move_forward": fwd,
        "move_back": -fwd,
    }
    if a in moves:
        out[:3, 3] += moves[a] * amount / 100.0
        return out
    sign = 1.0 if a in ("turn_left", "tilt_up", "roll_left") else -1.0
    axis = {"turn": up, "tilt": right, "roll": M[:3, 2]}[a.split("_")[0]]
    out[:3, :3] = rot(axis, sign * amount) @ M[:3, :3]
    return out


# ---------------------------------------------------------------------------------------------------------------------
# conventions


def test_target_one_metre_to_the_right_is_move_right_100_cm():
    target = pose(center=(1.0, 1.5, 0.0))
    out = instruct(pose(), target)
    assert out["steps"] == [{"action": "move_right", "amount": 100, "unit": "cm"}]
    assert out["text"] == "Move right 100 cm"
    assert out["position_error_m"] == pytest.approx(1.0)
    assert not out["aligned"] and not out["capture"]


def test_target_turned_10_degrees_left_about_gravity_is_turn_left_10():
    out = instruct(pose(), pose(yaw=10.0))
    assert out["steps"] == [{"action": "turn_left", "amount": 10, "unit": "deg"}]
    assert out["angle_error_deg"] == pytest.approx(10.0, abs=0.01)
    assert instruct(pose(), pose(yaw=-10.0))["steps"][0]["action"] == "turn_right"


@pytest.mark.parametrize(
    "center,action",
    [
        ((-0.3, 1.5, 0.0), "move_left"),
        ((0.0, 1.8, 0.0), "move_up"),
        ((0.0, 1.2, 0.0), "move_down"),
        ((0.0, 1.5, -0.3), "move_forward"),
        ((0.0, 1.5, 0.3), "move_back"),
    ],
)
def test_translation_directions_for_a_level_phone(center, action):
    out = instruct(pose(), pose(center=center))
    assert out["steps"] == [{"action": action, "amount": 30, "unit": "cm"}]


@pytest.mark.parametrize(
    "target,action",
    [
        (dict(pitch=12.0), "tilt_up"),
        (dict(pitch=-12.0), "tilt_down"),
        (dict(roll=12.0), "roll_left"),
        (dict(roll=-12.0), "roll_right"),
    ],
)
def test_rotation_directions(target, action):
    out = instruct(pose(), pose(**target))
    assert out["steps"] == [{"action": action, "amount": 12, "unit": "deg"}]


def test_directions_follow_the_heading_not_the_world_axes():
    # the phone faces world -x (turned left 90): the world -z direction is then to its right
    current = pose(yaw=90.0)
    out = instruct(current, pose(yaw=90.0, center=(0.0, 1.5, -0.5)))
    assert out["steps"][0] == {"action": "move_right", "amount": 50, "unit": "cm"}


def test_moves_are_horizontal_even_when_the_phone_tilts_down():
    current = pose(pitch=-40.0)
    out = instruct(current, pose(pitch=-40.0, center=(0.0, 1.5, -0.5)))
    assert out["steps"] == [{"action": "move_forward", "amount": 50, "unit": "cm"}]


def test_accepts_the_16_numbers_the_phone_sends():
    a = instruct(column_major_from_matrix(pose()), column_major_from_matrix(pose(center=(1.0, 1.5, 0.0))))
    assert a["steps"][0] == {"action": "move_right", "amount": 100, "unit": "cm"}


def test_within_tolerance_is_aligned_and_capture():
    out = instruct(pose(), pose(yaw=1.0, center=(0.02, 1.5, 0.01)))
    assert out["aligned"] and out["capture"]
    assert out["steps"][0]["action"] == "capture"


def test_instruction_has_the_design_md_shape():
    out = instruct(pose(), pose(yaw=20, center=(0.5, 1.2, 0.3)))
    assert set(out) == {"aligned", "capture", "position_error_m", "angle_error_deg", "steps", "text", "velocity"}
    assert all(s["action"] in ACTIONS for s in out["steps"])
    assert out["velocity"]["frame"] == "camera"
    json.dumps(out)


def test_invalid_poses_raise_value_error():
    with pytest.raises(ValueError):
        instruct([0.0] * 15, pose())
    bad = pose()
    bad[0, 3] = math.nan
    with pytest.raises(ValueError):
        instruct(bad, pose())
    with pytest.raises(ValueError):
        Coach().update(pose(), bad, 0.0)


# ---------------------------------------------------------------------------------------------------------------------
# portrait / landscape


poses = st.builds(
    lambda yaw, pitch, roll, x, y, z: pose(yaw, pitch, roll, (x, y, z)),
    st.floats(-180, 180),
    st.floats(-60, 60),
    st.floats(-30, 30),
    st.floats(-2, 2),
    st.floats(0.5, 2.5),
    st.floats(-2, 2),
)


def _same_steps(a, b):
    assert [s["action"] for s in a["steps"]] == [s["action"] for s in b["steps"]]
    for sa, sb in zip(a["steps"], b["steps"]):
        assert abs(sa["amount"] - sb["amount"]) <= 1  # rounding at .5 may differ by float noise
    assert a["position_error_m"] == pytest.approx(b["position_error_m"], abs=1e-4)
    assert a["angle_error_deg"] == pytest.approx(b["angle_error_deg"], abs=0.02)


def _off_the_boundaries(current, target):
    """Skip examples sitting exactly on a threshold, where float noise alone decides either way."""
    e = pose_error(current, target)
    assume(abs(e.position_error_m - 0.05) > 1e-6 and abs(e.angle_error_deg - 3.0) > 1e-6)
    for ax in ("right", "up", "forward"):
        v = abs(e.axis(ax))
        assume(min(abs(v - 0.05 / math.sqrt(3)), abs(v - 0.15), abs(v - 0.05 / math.sqrt(3) * 1.5)) > 1e-6)
    for ax in ("turn", "tilt", "roll"):
        v = abs(e.axis(ax))
        assume(min(abs(v - 3.0 / math.sqrt(3)), abs(v - 3.0 / math.sqrt(3) * 1.5), abs(abs(v) - 45.0)) > 1e-6)


def test_landscape_gets_the_same_directions_as_portrait():
    current = pose(yaw=5, pitch=-10)
    target = pose(yaw=25, pitch=5, center=(0.4, 1.3, -0.6))
    portrait = instruct(current, target)
    for deg in (90.0, -90.0, 180.0):
        _same_steps(instruct(rotate_about_view_axis(current, deg), target), portrait)
    assert [s["action"] for s in portrait["steps"]] == [
        "move_forward",
        "move_right",
        "move_down",
        "turn_left",
        "tilt_up",
    ]


@settings(max_examples=150, deadline=None)
@given(current=poses, target=poses, quarter=st.sampled_from([90.0, -90.0, 180.0]))
def test_rolling_the_phone_by_quarter_turns_never_changes_the_directions(current, target, quarter):
    _off_the_boundaries(current, target)
    _same_steps(instruct(rotate_about_view_axis(current, quarter), target), instruct(current, target))


@settings(max_examples=50, deadline=None)
@given(current=poses, target=poses)
def test_landscape_coach_matches_portrait_coach(current, target):
    _off_the_boundaries(current, target)
    a, b = Coach(), Coach()
    for i in range(5):
        oa = a.update(current, target, i * 0.05)
        ob = b.update(rotate_about_view_axis(current, 90.0), target, i * 0.05)
    _same_steps(oa, ob)


def test_without_free_roll_landscape_is_asked_to_roll_back():
    out = instruct(rotate_about_view_axis(pose(), 90.0), pose(), free_roll=False)
    assert out["steps"][0] == {"action": "roll_right", "amount": 90, "unit": "deg"}


# ---------------------------------------------------------------------------------------------------------------------
# a step in the instructed direction reduces the error


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(current=poses, target=poses, fraction=st.floats(0.2, 1.0))
def test_a_step_in_the_instructed_direction_reduces_the_error(current, target, fraction):
    out = instruct(current, target)
    if out["aligned"]:
        return
    step = out["steps"][0]
    moved = apply_step(current, step, fraction)
    before, after = pose_error(current, target), pose_error(moved, target)
    if step["unit"] == "cm":
        assert after.position_error_m < before.position_error_m
        assert after.angle_error_deg == pytest.approx(before.angle_error_deg, abs=1e-6)
    else:
        axis = step["action"].split("_")[0]
        assert abs(after.axis(axis)) < abs(before.axis(axis))
        assert after.angle_error_deg < before.angle_error_deg + 1e-9


@settings(max_examples=100, deadline=None)
@given(current=poses, target=poses)
def test_following_every_step_in_order_reaches_the_target(current, target):
    M = current
    for _ in range(12):
        out = instruct(M, target)
        if out["aligned"]:
            break
        M = apply_step(M, out["steps"][0])
    assert instruct(M, target, tolerance_m=0.06, tolerance_deg=4.0)["aligned"]


# ---------------------------------------------------------------------------------------------------------------------
# the stateful coach


def test_hold_until_steady_then_capture():
    coach = Coach(hold_seconds=0.5)
    target = pose(center=(0.01, 1.5, 0.0))
    outs = [(i * 0.05, coach.update(pose(), target, i * 0.05)) for i in range(20)]
    first = next(t for t, o in outs if o["aligned"])
    assert first == 0.0
    assert outs[0][1]["steps"][0] == {"action": "hold", "amount": 0.5, "unit": "s"}
    assert outs[0][1]["text"] == "Hold still"
    cap = next(t for t, o in outs if o["capture"])
    assert cap == pytest.approx(first + 0.5)
    assert all(o["steps"][0]["action"] == "hold" for t, o in outs if t < cap)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), level=st.floats(0.6, 1.35))
def test_hysteresis_holds_under_jitter(seed, level):
    """Once aligned, jitter that keeps the error below 1.5x the tolerance never un-aligns; beyond it does."""
    rng = np.random.default_rng(seed)
    target = pose()
    coach = Coach(tolerance_m=0.05, tolerance_deg=3.0, hold_seconds=10.0)
    t = 0.0
    for _ in range(20):  # settle at 0.5 of the tolerance
        assert coach.update(pose(center=(0.025, 1.5, 0.0)), target, t)["aligned"] or t < 0.1
        t += 0.05
    assert coach.aligned
    for _ in range(60):
        d = rng.normal(size=3)
        d *= 0.05 * min(level + rng.uniform(-0.2, 0.1), 1.4) / np.linalg.norm(d)
        out = coach.update(pose(center=(d[0], 1.5 + d[1], d[2])), target, t)
        t += 0.05
        assert out["aligned"], out
        assert out["steps"][0]["action"] == "hold"
    for _ in range(30):  # clearly beyond 1.5x: no longer aligned
        out = coach.update(pose(center=(0.1, 1.5, 0.0)), target, t)
        t += 0.05
    assert not out["aligned"]
    assert out["steps"][0]["action"] == "move_left"


def test_not_aligned_until_within_tolerance():
    coach = Coach()
    target = pose()
    for i in range(30):
        out = coach.update(pose(center=(0.06, 1.5, 0.0)), target, i * 0.05)
        assert not out["aligned"]
        assert out["steps"][0]["action"] == "move_left"


def test_never_captures_outside_the_tolerance():
    """Held still inside the hysteresis band but outside the tolerance: the coach asks for the correction."""
    coach = Coach(hold_seconds=0.3)
    target = pose()
    t = 0.0
    for _ in range(4):
        coach.update(pose(center=(0.01, 1.5, 0.0)), target, t)
        t += 0.05
    outs = []
    for _ in range(40):
        outs.append(coach.update(pose(center=(-0.065, 1.5, 0.0)), target, t))
        t += 0.05
    assert not any(o["capture"] for o in outs)
    assert outs[-1]["steps"][0]["action"] == "move_right"


def test_coarse_to_fine_order():
    target = pose(yaw=20.0, center=(1.0, 1.5, -0.04))
    out = instruct(pose(), target)
    assert [s["action"] for s in out["steps"]] == ["move_right", "turn_left", "move_forward"]
    coach = Coach()
    assert [s["action"] for s in coach.update(pose(), target, 0.0)["steps"]] == [
        "move_right",
        "turn_left",
        "move_forward",
    ]


def test_coach_finishes_one_movement_before_starting_another():
    coach = Coach()
    target = pose(center=(0.6, 1.5, -0.55))
    first = coach.update(pose(), target, 0.0)["steps"][0]["action"]
    assert first == "move_right"
    # the person has moved right so that forward is now the larger error: still "move right" until done
    out = coach.update(pose(center=(0.1, 1.5, 0.0)), target, 0.05)
    assert out["steps"][0]["action"] == "move_right"


def test_a_new_target_starts_over():
    coach = Coach(hold_seconds=0.1)
    a, b = pose(), pose(center=(0.5, 1.5, 0.0))
    for i in range(5):
        out = coach.update(pose(), a, i * 0.05)
    assert out["capture"]
    out = coach.update(pose(), b, 0.3)
    assert not out["aligned"] and out["steps"][0]["action"] == "move_right"


def test_state_round_trips_through_json():
    rng = np.random.default_rng(1)
    target = pose(yaw=15, center=(0.5, 1.4, -0.3))
    a = Coach(tolerance_m=0.04)
    for i in range(10):
        a.update(pose(center=rng.normal(0, 0.01, 3) + [0, 1.5, 0]), target, i * 0.05)
    b = Coach.from_state(json.loads(json.dumps(a.to_state())))
    assert b.tolerance_m == 0.04
    for i in range(10, 30):
        p = pose(yaw=i, center=rng.normal(0, 0.01, 3) + [0.02 * i, 1.5, 0])
        assert a.update(p, target, i * 0.05) == b.update(p, target, i * 0.05)
    with pytest.raises(ValueError):
        Coach.from_state({"format": "something else"})


def test_reset_forgets():
    coach = Coach(hold_seconds=0.1)
    for i in range(5):
        coach.update(pose(), pose(), i * 0.05)
    assert coach.aligned
    coach.reset()
    assert not coach.aligned
    assert coach.to_state()["state"]["pos"] == []


# ---------------------------------------------------------------------------------------------------------------------
# velocity set-point


def test_velocity_is_proportional_and_saturated_in_the_opencv_camera_frame():
    v = instruct(pose(), pose(center=(0.2, 1.5, 0.0)))["velocity"]
    np.testing.assert_allclose(v["linear_mps"], [0.2, 0, 0], atol=1e-4)
    v = instruct(pose(), pose(center=(3.0, 1.5, 0.0)))["velocity"]
    np.testing.assert_allclose(v["linear_mps"], [0.5, 0, 0], atol=1e-4)  # saturated at 0.5 m/s
    v = instruct(pose(), pose(center=(0.0, 1.7, -0.1)))["velocity"]
    np.testing.assert_allclose(v["linear_mps"], [0, -0.2, 0.1], atol=1e-4)  # up is -y, forward +z in OpenCV
    v = instruct(pose(), pose(yaw=10.0))["velocity"]
    np.testing.assert_allclose(v["angular_dps"], [0, -10.0, 0], atol=1e-3)  # turning left: about OpenCV -y
    v = instruct(pose(), pose(yaw=120.0))["velocity"]
    assert np.linalg.norm(v["angular_dps"]) == pytest.approx(45.0, abs=1e-3)


def test_steady_just_outside_the_capture_margin_is_asked_to_move_not_to_turn():
    """Regression: 4.3 cm off (each axis under its share of the tolerance) and 0.5 deg off used to give
    'Hold still' and then only 1-degree turns, forever. The person must be told the move that is missing,
    and following the instructions must end in a capture."""
    target = pose()
    current = pose(yaw=0.5, center=(-0.025, 1.5 + 0.025, 0.025))
    coach = Coach(hold_seconds=0.5)
    actions, t = [], 0.0
    for _ in range(200):  # 10 s at 20 Hz
        out = coach.update(current, target, t)
        step = out["steps"][0]
        actions.append(step["action"])
        if out["capture"]:
            break
        if step["action"] not in ("hold", "capture"):
            current = apply_step(current, step)
        t += 0.05
    assert any(a.startswith("move_") for a in actions), actions[:40]
    assert actions[-1] == "capture", actions[-40:]


def test_equal_errors_keep_one_order_under_a_quarter_roll():
    """Regression (found by the property test below): tilt and roll errors of exactly 2 degrees each swapped order when
    the phone was rolled 90 degrees, because float noise decided the sort."""
    current, target = pose(0.0, 0.0, 0.0, (0.0, 1.0, 0.0)), pose(0.0, 2.0, 2.0, (0.0, 1.0, 1.0))
    _same_steps(instruct(rotate_about_view_axis(current, 90.0), target), instruct(current, target))
