"""Guidance benchmark: does the coach get a (simulated) person to the target pose, how fast, and how cheaply?

    python -m benchmarks.guidance --trials 1000 --seed 0

Each trial: a random target (any heading, up to 20 degrees of elevation, level), a start 0.5-2 m away (at most 0.6 m
of it vertical) and rotated up to 30 degrees about a random axis, a simulated person with AR tracking noise and
drift (guidance/sim.py), coach updates at ``--rate`` Hz. Success: captured within 60 simulated seconds with the
*true* pose within 5 cm and 3 degrees. A second run walks a 36-view capture plan cell by cell.
Prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time

import numpy as np
from tqdm import tqdm

from guidance.coach import ACTION_AXIS, OPPOSITE, Coach, pose_error
from guidance.plan import make_plan
from guidance.rotations import random_small_rotation, rotation_about_axis
from guidance.sim import SimulatedDevice

TOL_M, TOL_DEG, LIMIT_S = 0.05, 3.0, 60.0


def random_target(rng: np.random.Generator) -> np.ndarray:
    """A level phone pose at standing height with any heading and a moderate elevation."""
    M = np.eye(4)
    R = rotation_about_axis((0.0, 1.0, 0.0), rng.uniform(-math.pi, math.pi)) @ rotation_about_axis(
        (1.0, 0.0, 0.0), math.radians(rng.uniform(-20, 20))
    )
    M[:3, :3] = R
    M[:3, 3] = [rng.uniform(-2, 2), rng.uniform(1.2, 1.6), rng.uniform(-2, 2)]
    return M


def random_start(rng: np.random.Generator, target: np.ndarray) -> np.ndarray:
    """0.5-2 m from the target (at most 0.6 m vertically), rotated up to 30 degrees about a random axis."""
    dist = rng.uniform(0.5, 2.0)
    while True:
        d = rng.normal(size=3)
        d *= dist / np.linalg.norm(d)
        if abs(d[1]) <= 0.6:
            break
    M = target.copy()
    M[:3, 3] += d
    M[:3, :3] = target[:3, :3] @ random_small_rotation(rng, 30.0)
    return M


class Flips:
    """Counts reversals of the primary instruction: the primary action is the opposite of the last primary
    action on the same axis."""

    def __init__(self) -> None:
        self.last: dict[str, str] = {}
        self.count = 0

    def see(self, instruction: dict) -> None:
        a = instruction["steps"][0]["action"] if instruction["steps"] else None
        if a not in ACTION_AXIS:
            return
        ax = ACTION_AXIS[a]
        if self.last.get(ax) == OPPOSITE[a]:
            self.count += 1
        self.last[ax] = a


def guide(
    device: SimulatedDevice,
    coach: Coach,
    target: np.ndarray,
    dt: float,
    limit_s: float,
    timings: list,
    flips: Flips | None = None,
) -> tuple[bool, float]:
    """Run the loop until the coach says capture (True, seconds) or time runs out (False, limit)."""
    t0 = device.t
    reported = device.reported_world_from_cam()
    while device.t - t0 < limit_s:
        tic, cpu = time.perf_counter_ns(), time.thread_time_ns()
        out = coach.update(reported, target, device.t)
        timings.append((time.thread_time_ns() - cpu, time.perf_counter_ns() - tic))
        if flips is not None:
            flips.see(out)
        if out["capture"]:
            return True, device.t - t0
        reported = device.step(out, dt)
    return False, limit_s


def run_trials(trials: int, seed: int, rate_hz: float) -> dict:
    dt = 1.0 / rate_hz
    timings: list[tuple[int, int]] = []
    ok, secs, flips_n, err_m, err_deg = [], [], [], [], []
    for i in tqdm(range(trials), desc="guidance trials", file=sys.stderr):
        rng = np.random.default_rng([seed, i])
        target = random_target(rng)
        start = random_start(rng, target)
        device = SimulatedDevice(start, seed=int(rng.integers(2**31)))
        coach = Coach(tolerance_m=TOL_M, tolerance_deg=TOL_DEG)
        flips = Flips()
        captured, s = guide(device, coach, target, dt, LIMIT_S, timings, flips)
        e = pose_error(device.true_world_from_cam, target)
        success = captured and e.position_error_m <= TOL_M and e.angle_error_deg <= TOL_DEG
        ok.append(success)
        secs.append(s)
        flips_n.append(flips.count)
        err_m.append(e.position_error_m)
        err_deg.append(e.angle_error_deg)
    us = np.asarray(timings, dtype=np.float64)[:, 0] / 1000.0  # CPU time of the update (what the code costs)
    wall = np.asarray(timings, dtype=np.float64)[:, 1] / 1000.0  # wall time (includes time the OS ran others)
    return {
        "success_rate": round(sum(ok) / trials, 4),
        "median_seconds_to_capture": round(statistics.median(secs), 2),
        "median_flips": statistics.median(flips_n),
        "mean_flips": round(statistics.fmean(flips_n), 3),
        "median_final_error_m": round(statistics.median(err_m), 4),
        "median_final_error_deg": round(statistics.median(err_deg), 3),
        "p95_seconds_to_capture": round(float(np.percentile(secs, 95)), 2),
        "p99_update_microseconds": round(float(np.percentile(us, 99)), 1),
        "median_update_microseconds": round(float(np.median(us)), 1),
        "p99_update_wall_microseconds": round(float(np.percentile(wall, 99)), 1),
        "updates": int(us.size),
    }


def run_plan(trials: int, seed: int, rate_hz: float) -> dict:
    """A person captures all cells of a 36-view plan (W=480, z_min=2, S=2) in the plan's order."""
    dt = 1.0 / rate_hz
    totals, done_counts, ok_views, plan_ms = [], [], [], []
    timings: list[int] = []
    n = 0
    for i in tqdm(range(trials), desc="36-view plans", file=sys.stderr):
        rng = np.random.default_rng([seed, 10_000 + i])
        start = random_target(rng)
        tic = time.perf_counter()
        plan = make_plan(start, subject_distance_m=2.0, side_m=2.0, width_px=480)
        plan_ms.append((time.perf_counter() - tic) * 1000.0)
        n = len(plan.cells)
        device = SimulatedDevice(start, seed=int(rng.integers(2**31)))
        coach = Coach(tolerance_m=TOL_M, tolerance_deg=TOL_DEG)
        captured: list = []
        good = 0
        t0 = device.t
        while True:
            nxt = plan.coverage(captured)["next"]
            if nxt is None or device.t - t0 > 30 * 60:
                break
            target = plan.cells[nxt].world_from_cam
            got, _ = guide(device, coach, target, dt, LIMIT_S, timings)
            if not got:  # give up on this cell: mark it as attempted so the walk goes on
                captured.append(target)
                continue
            captured.append(device.reported_world_from_cam())
            e = pose_error(device.true_world_from_cam, target)
            good += e.position_error_m <= TOL_M and e.angle_error_deg <= TOL_DEG
        totals.append(device.t - t0)
        done_counts.append(len(plan.coverage(captured)["done"]))
        ok_views.append(good)
    return {
        "plan_views": n,
        "plan_capture_seconds": round(statistics.median(totals), 1),
        "plan_seconds_per_view": round(statistics.median(totals) / max(n, 1), 2),
        "plan_views_within_tolerance": statistics.median(ok_views),
        "plan_cells_done": statistics.median(done_counts),
        "plan_trials": trials,
        "make_plan_milliseconds": round(statistics.median(plan_ms), 3),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=20.0, help="coach updates per second (pose rate)")
    ap.add_argument("--plan-trials", type=int, default=5, help="36-view plan runs (0 to skip)")
    args = ap.parse_args(argv)
    out = {"benchmark": "guidance", "trials": args.trials, "seed": args.seed, "rate_hz": args.rate}
    out.update(run_trials(args.trials, args.seed, args.rate))
    if args.plan_trials > 0:
        out.update(run_plan(args.plan_trials, args.seed, args.rate))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
