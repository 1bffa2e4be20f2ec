"""Structure from motion in its child process: progress moves while pycolmap works (time-based estimate, GLOMAP's
log), a cancel stops it at once with Cancelled and leaves no process behind, a child that dies or fails is reported
here; and the progress estimate itself (`pose_stages.Stages`) on a fake clock."""

from __future__ import annotations

import os
import time

import pytest

from process_tree import cmdline, descendants, pycolmap_children, wait_gone
from server.errors import Cancelled, VantageError
from server.pipeline.colmap_process import ChildProcess
from server.pipeline.pose_stages import Stages
from server.pipeline.poses import estimate_poses, triangulate_known_poses
from server.pipeline.synthetic import make_scene


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("truth"), seed=0, n_views=12, width=320, height=240).root / "images"


@pytest.fixture(scope="module")
def more_images(tmp_path_factory):
    """20 views: mapping them takes ~0.8 s on this machine, several of the parent's 0.2 s polls (12 views took
    0.4 s, and at this VM's fast moments one poll or none, which made the test below flaky)."""
    return make_scene(tmp_path_factory.mktemp("truth20"), seed=0, n_views=20, width=320, height=240).root / "images"


def test_progress_moves_inside_the_single_step_stages(more_images, tmp_path):
    """Matching and global mapping are one pycolmap call each: their fraction still moves while they run."""
    calls = []
    t0 = time.monotonic()
    scene = estimate_poses(
        more_images,
        tmp_path / "out",
        seed=0,
        show_progress=False,
        progress=lambda stage, f: calls.append((time.monotonic() - t0, stage, f)),
    )
    assert len(scene.views) == 20
    fractions = [f for _, _, f in calls]
    assert fractions == sorted(fractions)
    inside = {}
    for stage in ("matching", "mapping"):
        values = [f for _, s, f in calls if s == stage]
        inside[stage] = sorted(set(values[1:-1]))  # (not the stage's start, not its end)
    # the clock (and for mapping the mapper's log) moved them before pycolmap's call came back; the two single-call
    # stages are counted together (matching 20 small views takes only 2-3 polls)
    assert len(inside["matching"]) + len(inside["mapping"]) >= 2 and inside["mapping"], calls
    before_quality = [f for _, s, f in calls if s in ("features", "matching", "mapping")]
    assert len(set(before_quality)) >= 4


@pytest.mark.parametrize("when", ["features", "mapping"])
def test_a_cancel_stops_sfm_at_once_and_leaves_no_process(images, tmp_path, when):
    fired = []

    def progress(stage, fraction):
        if stage == when and not fired:
            fired.append(time.monotonic())

    before = set(descendants())
    with pytest.raises(Cancelled):
        estimate_poses(
            images, tmp_path / "out", seed=0, show_progress=False, progress=progress, cancel=lambda: bool(fired)
        )
    assert fired and time.monotonic() - fired[0] < 2.0
    # the child was terminated and reaped, not left to run on (spawn children other tests left, such as the
    # attribute workers' pool, were there before and are not this run's)
    assert [p for p in pycolmap_children() if p not in before] == []
    # (multiprocessing's resource tracker, one per process that ever started a child, may stay: it is no SfM)
    new = [p for p in descendants() if p not in before and "resource_tracker" not in cmdline(p)]
    assert wait_gone(new, 2.0) == []
    assert not (tmp_path / "out" / "scene.json").exists()  # the result was discarded


@pytest.fixture(scope="module")
def known_pose_scene(tmp_path_factory):
    """A scene whose poses are known (the phone's AR poses) and that has no structure yet."""
    scene = make_scene(tmp_path_factory.mktemp("known"), seed=1, n_views=10, width=320, height=240)
    scene.points_world, scene.bounds = None, None
    for v in scene.views:
        v.bounds = None
    return scene


def test_known_pose_triangulation_moves_its_progress_and_stops_at_a_cancel(known_pose_scene, tmp_path):
    """The poses step of a phone job (triangulation with the poses fixed) runs in the child process too: its progress
    arrives while pycolmap works, and a cancel stops it at once, leaving no process behind."""
    calls = []
    out = triangulate_known_poses(
        known_pose_scene, tmp_path / "done", show_progress=False, progress=lambda s, f: calls.append((s, f))
    )
    assert out.points_world is not None and len(out.points_world) > 50
    stages = [s for s, _ in calls]
    assert {"features", "matching", "mapping"} <= set(stages), calls
    assert [f for _, f in calls] == sorted(f for _, f in calls)

    fired = []

    def progress(stage, fraction):
        if stage == "matching" and not fired:
            fired.append(time.monotonic())

    before = set(descendants())
    with pytest.raises(Cancelled):
        triangulate_known_poses(
            known_pose_scene, tmp_path / "cancelled", show_progress=False, progress=progress, cancel=lambda: bool(fired)
        )
    assert fired and time.monotonic() - fired[0] < 2.0
    assert [p for p in pycolmap_children() if p not in before] == []
    new = [p for p in descendants() if p not in before and "resource_tracker" not in cmdline(p)]
    assert wait_gone(new, 2.0) == []


def test_a_cancel_that_raises_cancelled_itself_works_too(images, tmp_path):
    def cancel():
        raise Cancelled("stop")

    before = set(descendants())
    with pytest.raises(Cancelled):
        estimate_poses(images, tmp_path / "out", seed=0, show_progress=False, cancel=cancel)
    assert [p for p in pycolmap_children() if p not in before] == []


# ---------------------------------------------------------------- the child process itself (targets below)


def _dies(job, stages):
    stages.start("features", 2, "dying")
    os._exit(7)


def _fails(job, stages):
    raise VantageError(f"bad input {job}")


def _fails_oddly(job, stages):
    class Local(Exception):  # (cannot be pickled: a local class)
        pass

    raise Local("odd")


def _counts(job, stages):
    stages.start("features", job, "counting")
    for _ in range(job):
        stages.update()
    return {"counted": job, "pid": os.getpid()}


class _Recorder:
    def __init__(self):
        self.events = []
        self.stage = None

    def start(self, stage, total, desc, expected_s=None):
        self.stage = stage
        self.events.append(("start", stage, total))

    def update(self, n=1):
        self.events.append(("update", n))

    def hint(self, low, high=None):
        self.events.append(("hint", low))

    def tick(self):
        pass


def test_the_child_relays_stages_and_returns_its_result():
    rec = _Recorder()
    before = set(descendants())
    with ChildProcess("test_poses_progress_cancel:_counts") as child:
        result = child.run(3, stages=rec)
    assert result["counted"] == 3 and result["pid"] != os.getpid()
    assert rec.events == [("start", "features", 3), ("update", 1), ("update", 1), ("update", 1)]
    assert [p for p in pycolmap_children() if p not in before] == []


def test_a_child_that_dies_is_an_error_naming_its_exit_code():
    with pytest.raises(VantageError, match="exited with code 7"):
        with ChildProcess("test_poses_progress_cancel:_dies") as child:
            child.run(None, stages=_Recorder())


def test_the_childs_errors_arrive_here():
    with pytest.raises(VantageError, match="bad input 5"):
        with ChildProcess("test_poses_progress_cancel:_fails") as child:
            child.run(5, stages=_Recorder())
    with pytest.raises(RuntimeError, match="Local: odd"):
        with ChildProcess("test_poses_progress_cancel:_fails_oddly") as child:
            child.run(None, stages=_Recorder())


# ---------------------------------------------------------------- the estimate, on a fake clock


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _stages(calls, clock):
    return Stages(lambda stage, f: calls.append((stage, f)), {"a": 0.5, "b": 0.5}, show=False, clock=clock)


def test_ticks_approach_the_next_step_and_never_reach_it():
    calls, clock = [], _Clock()
    stages = _stages(calls, clock)
    stages.start("a", 1, "one call", expected_s=10.0)
    seen = []
    for _ in range(100):
        clock.t += 1.0
        stages.tick()
        seen.append(calls[-1][1])
    assert seen == sorted(seen) and seen[0] > 0.0
    assert seen[-1] <= 0.5 * Stages.CAP + 1e-9 < 0.5  # stage "a" is half of the whole, its one step not done
    assert 0.25 < seen[9] < 0.5 * Stages.CAP  # ~63% of the step after its expected time
    stages.update()
    assert calls[-1] == ("a", 0.5)


def test_steps_set_the_pace_and_hints_set_a_floor():
    calls, clock = [], _Clock()
    stages = _stages(calls, clock)
    stages.start("a", 4, "four steps")
    clock.t = 2.0
    stages.update()  # 2 s a step
    assert calls[-1] == ("a", 0.125)
    clock.t = 4.0
    stages.tick()
    assert 0.125 < calls[-1][1] < 0.25
    stages.start("b", 1, "hinted", expected_s=100.0)
    assert calls[-1] == ("b", 0.5)
    stages.hint(0.5, 0.7)
    assert calls[-1] == ("b", 0.75)
    clock.t += 1000.0
    stages.tick()
    assert calls[-1][1] == pytest.approx(0.85, abs=1e-6)  # up to the hint's ceiling, not beyond
    stages.hint(0.2)  # an older marker never moves it back
    assert calls[-1][1] == pytest.approx(0.85, abs=1e-6)
    stages.close()
    assert calls[-1] == ("done", 1.0)
    assert [f for _, f in calls] == sorted(f for _, f in calls)


def test_a_tick_without_movement_reports_nothing():
    calls, clock = [], _Clock()
    stages = _stages(calls, clock)
    stages.start("a", 1, "x", expected_s=1.0)
    n = len(calls)
    stages.tick()  # no time passed
    assert len(calls) == n
