"""The simulated device: deterministic for a seed, realistic tracking noise, and the coach gets it to the target
(as a person following the steps, and as a robot following the velocity set-point)."""

import math

import numpy as np
import pytest

from benchmarks.guidance import Flips, guide, random_start, random_target
from guidance.coach import Coach, pose_error
from guidance.rotations import rotation_about_axis
from guidance.sim import SimulatedDevice


def test_same_seed_same_run():
    rng = np.random.default_rng(5)
    target = random_target(rng)
    start = random_start(rng, target)
    runs = []
    for _ in range(2):
        dev = SimulatedDevice(start, seed=11)
        coach = Coach()
        got, secs = guide(dev, coach, target, 0.05, 60.0, [])
        runs.append((got, secs, dev.true_world_from_cam))
    assert runs[0][0] == runs[1][0] and runs[0][1] == runs[1][1]
    np.testing.assert_array_equal(runs[0][2], runs[1][2])
    other = SimulatedDevice(start, seed=12)
    assert other.reaction_s != SimulatedDevice(start, seed=11).reaction_s


def test_tracking_jitter_is_about_1_cm_and_0_3_degrees():
    dev = SimulatedDevice(
        np.eye(4), seed=0, tremor_m=0.0, tremor_deg=0.0, drift_m_per_sqrt_s=0.0, drift_deg_per_sqrt_s=0.0
    )
    reports = [dev.reported_world_from_cam() for _ in range(2000)]
    pos = np.stack([r[:3, 3] for r in reports])
    ang = [math.degrees(math.acos(min(1.0, (np.trace(r[:3, :3]) - 1) / 2))) for r in reports]
    assert math.sqrt(np.mean(np.sum(pos**2, axis=1))) == pytest.approx(0.01, rel=0.1)
    assert math.sqrt(np.mean(np.square(ang))) == pytest.approx(0.3, rel=0.1)


def test_drift_is_slow():
    dev = SimulatedDevice(np.eye(4), seed=0, jitter_m=0.0, jitter_deg=0.0, tremor_m=0.0, tremor_deg=0.0)
    for _ in range(200):  # 10 s standing still
        rep = dev.step(None, 0.05)
    assert 0.0 < np.linalg.norm(rep[:3, 3]) < 0.03
    np.testing.assert_array_equal(dev.true_world_from_cam, np.eye(4))


def test_person_follows_a_move_instruction_after_a_delay():
    dev = SimulatedDevice(
        np.eye(4),
        seed=0,
        reaction_s=0.3,
        jitter_m=0.0,
        jitter_deg=0.0,
        tremor_m=0.0,
        tremor_deg=0.0,
        direction_error_deg=0.0,
    )
    instr = {"steps": [{"action": "move_right", "amount": 50, "unit": "cm"}]}
    for _ in range(5):  # 0.25 s: not yet reacting
        dev.step(instr, 0.05)
    assert np.linalg.norm(dev.true_world_from_cam[:3, 3]) < 1e-12
    for _ in range(10):
        dev.step(instr, 0.05)
    p = dev.true_world_from_cam[:3, 3]
    assert p[0] > 0.05 and abs(p[1]) < 1e-9 and abs(p[2]) < 1e-9


def test_turning_pivots_about_the_body_behind_the_phone():
    dev = SimulatedDevice(np.eye(4), seed=0, reaction_s=0.0, tremor_m=0.0, tremor_deg=0.0, pivot_m=0.25)
    instr = {"steps": [{"action": "turn_left", "amount": 30, "unit": "deg"}]}
    for _ in range(20):
        dev.step(instr, 0.05)
    M = dev.true_world_from_cam
    forward = -M[:3, 2]  # OpenGL camera: -z forward
    yaw = math.degrees(math.atan2(-forward[0], -forward[2]))
    assert yaw > 5.0  # turned left
    body = np.array([0.0, 0.0, 0.25])
    assert np.linalg.norm(M[:3, 3] - body) == pytest.approx(0.25, abs=1e-9)


@pytest.mark.parametrize("i", range(6))
def test_person_reaches_the_target_with_the_coach(i):
    rng = np.random.default_rng([42, i])
    target = random_target(rng)
    start = random_start(rng, target)
    dev = SimulatedDevice(start, seed=i)
    flips = Flips()
    got, secs = guide(dev, Coach(), target, 0.05, 60.0, [], flips)
    e = pose_error(dev.true_world_from_cam, target)
    assert got and secs < 40
    assert e.position_error_m <= 0.05 and e.angle_error_deg <= 3.0


@pytest.mark.parametrize("i", range(3))
def test_robot_reaches_the_target_with_the_velocity_setpoint(i):
    rng = np.random.default_rng([7, i])
    target = random_target(rng)
    start = random_start(rng, target)
    dev = SimulatedDevice(start, seed=i, mode="robot")
    got, secs = guide(dev, Coach(), target, 0.05, 60.0, [])
    e = pose_error(dev.true_world_from_cam, target)
    assert got and secs < 30
    assert e.position_error_m <= 0.05 and e.angle_error_deg <= 3.0


def test_rodrigues_is_a_rotation():
    R = rotation_about_axis([1.0, 2.0, 3.0], 0.7)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_coach_learns_a_slow_persons_reaction_time():
    leads = {}
    for reaction in (0.25, 0.65):
        rng = np.random.default_rng([9, 0])
        target = random_target(rng)
        start = random_start(rng, target)
        coach = Coach()
        guide(SimulatedDevice(start, seed=3, reaction_s=reaction, gain=1.3), coach, target, 0.05, 60.0, [])
        leads[reaction] = coach.to_state()["state"]["lead"]
    assert 0.3 <= leads[0.25] < leads[0.65] <= 1.2
