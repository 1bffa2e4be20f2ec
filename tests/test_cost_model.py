"""The cost model: the recommender's rules applied to a capture's size, time growing with views and candidates, memory
bounded by the working resolution and the LRU rather than by the photos' megapixels."""

import json

import pytest

from server.pipeline import machine_speed
from server.pipeline.cost import BUSY_EXPONENT, busy_factor, describe, estimate, job_for_photos


def test_a_phone_capture_gets_working_size_mpis():
    job = job_for_photos(67, 1080, 1920)
    assert (job.mpi_width, job.mpi_height) == (360, 640) and job.sweep_pixels == 180 * 320
    assert (job.render_width, job.render_height) == (256, 455)
    assert job.candidates == 9 * 5 * 5 + 9 * 3 + 67 + 48
    flower = job_for_photos(34, 504, 378)
    assert (flower.mpi_width, flower.mpi_height) == (504, 378)  # small photos keep their size
    full = job_for_photos(67, 1080, 1920, mpi_size=0)
    assert (full.mpi_width, full.mpi_height) == (1080, 1920)


def test_estimate_grows_with_views_and_not_with_megapixels_beyond_the_working_size():
    est = {n: estimate(job_for_photos(n, 1080, 1920), busy=1.0, slowness=1.0) for n in (20, 40, 80)}
    assert est[20].cpu_seconds < est[40].cpu_seconds < est[80].cpu_seconds
    assert est[80].cpu_seconds <= 4 * est[20].cpu_seconds  # at most linear (fixed costs and candidates shared)
    assert est[80].cache_gb == pytest.approx(4 * est[20].cache_gb)
    # 0.5 and 8 MP
    small, big = (estimate(job_for_photos(40, w, w * 3 // 4), busy=1.0, slowness=1.0) for w in (816, 3264))
    assert big.memory_gb <= 1.05 * small.memory_gb  # the same 640x480 MPIs
    assert big.cpu_seconds > small.cpu_seconds  # decoding bigger photos still costs something
    unbounded = estimate(job_for_photos(40, 3264, 2448, mpi_size=0), busy=1.0, slowness=1.0)
    assert unbounded.cache_gb > 10 * big.cache_gb


def test_memory_is_bounded_by_the_lru_beyond_it():
    many = estimate(job_for_photos(400, 1080, 1920, memory_gb=4), busy=1.0, slowness=1.0)
    few = estimate(job_for_photos(100, 1080, 1920, memory_gb=4), busy=1.0, slowness=1.0)
    three_hundred_mpis = 300 * 360 * 640 * 32 * 4 / 2**30  # 8.2 GB
    # 300 more views add their small photos, thumbnails and sweep images (~2 MB each), not their MPIs
    assert many.memory_gb - few.memory_gb < 0.1 * three_hundred_mpis
    assert many.cache_gb == pytest.approx(4 * few.cache_gb)


def test_busy_machine_and_the_line_shown():
    assert busy_factor(0.5, 2) == 1.0 and busy_factor(10.0, 2) == pytest.approx(5**BUSY_EXPONENT)
    job = job_for_photos(67, 1080, 1920)
    idle, busy = estimate(job, busy=1.0, slowness=1.0), estimate(job, busy=2.0, slowness=1.0)
    assert busy.seconds == pytest.approx(2 * idle.seconds) and busy.cpu_seconds == idle.cpu_seconds
    line = describe(job, idle)
    assert line.startswith("67 photos at 1080x1920 (MPIs at 360x640, 367 candidates): about ") and "busy" not in line
    assert "busy" in describe(job, busy)


def test_the_estimate_follows_the_speed_the_machine_shows_now(monkeypatch, tmp_path):
    """A machine with no job history: the estimate times a small kernel of the job's kind of work and scales the
    seconds by it (memory and cache do not change)."""
    # it measures the work it does, not a constant: 4x the work, about 4x the time (the fastest of interleaved
    # rounds, since a busy VM can slow any one of them by half)
    rounds = [(machine_speed.kernel_seconds(work=1), machine_speed.kernel_seconds(work=4)) for _ in range(3)]
    one, four = min(r[0] for r in rounds), min(r[1] for r in rounds)
    assert 2.0 < four / one < 8.0, rounds
    job = job_for_photos(67, 1080, 1920)
    fitted, slower = estimate(job, busy=1.0, slowness=1.0), estimate(job, busy=1.0, slowness=1.5)
    assert slower.cpu_seconds == pytest.approx(1.5 * fitted.cpu_seconds)
    assert slower.seconds == pytest.approx(1.5 * fitted.seconds)
    assert (slower.memory_gb, slower.cache_gb) == (fitted.memory_gb, fitted.cache_gb)
    assert "67% of the model's reference speed" in describe(job, slower)
    assert "reference speed" not in describe(job, fitted)
    monkeypatch.setenv("VANTAGE_STATE_DIR", str(tmp_path))  # no history: the probe
    measured = machine_speed.slowness(refresh=True)
    assert machine_speed.CLAMP[0] <= measured <= machine_speed.CLAMP[1]
    assert machine_speed.slowness() == measured  # measured at most once a minute
    assert estimate(job, busy=1.0).slowness == measured
    monkeypatch.setenv(machine_speed.ENV_OFF, "0")
    assert machine_speed.slowness() == 1.0


def test_the_machine_speed_is_learnt_from_its_recent_jobs(monkeypatch, tmp_path):
    """Each finished job records its time against the model's; the next estimates use the recency-weighted
    geometric mean of those ratios (a job lasts long enough to average what a 25 ms probe cannot)."""
    monkeypatch.setenv("VANTAGE_STATE_DIR", str(tmp_path))
    path = tmp_path / machine_speed.FILE_NAME
    assert machine_speed.from_history() is None
    assert machine_speed.record(5.0, machine_speed.MIN_MODEL_SECONDS / 2) is None  # too short to say
    assert machine_speed.record(60.0, 40.0) == pytest.approx(1.5)
    assert machine_speed.slowness() == pytest.approx(1.5)  # recording refreshes the cached figure
    now = json.loads(path.read_text())["jobs"][-1]["time"]
    assert machine_speed.from_history(now + 7200) == pytest.approx(1.5)
    assert machine_speed.from_history(now + 3600 * (machine_speed.HISTORY_HOURS + 1)) is None  # forgotten
    # an older slow job and a fresh fast one: the fresh one counts more
    older = now - 3600 * machine_speed.HALF_LIFE_HOURS  # half the weight of the fresh one
    path.write_text(json.dumps({"jobs": [{"time": older, "ratio": 2.0}, {"time": now, "ratio": 1.0}]}))
    mixed = machine_speed.from_history(now)
    assert 1.0 < mixed < 2**0.5  # geometric mean with weights 1/2 and 1
    assert mixed == pytest.approx(2 ** (0.5 / 1.5))
    assert machine_speed.record(1e6, 20.0) == machine_speed.CLAMP[1]  # a frozen VM is not a speed
    for _ in range(2 * machine_speed.HISTORY_JOBS):
        machine_speed.record(30.0, 20.0)
    assert len(json.loads(path.read_text())["jobs"]) == machine_speed.HISTORY_JOBS
    path.write_text("{not json")
    assert machine_speed.from_history() is None  # a damaged file is started again, not a traceback
    assert machine_speed.record(30.0, 20.0) == pytest.approx(1.5) and machine_speed.from_history() == pytest.approx(1.5)


def test_a_stale_history_leans_on_the_probe():
    """After a while without jobs the machine may have drifted: the history's weight halves every STALE_HOURS and
    the probe (run only then) takes the rest; a job of minutes ago is trusted alone; no history, the probe alone."""
    calls = []

    def probe():
        calls.append(1)
        return 1.2

    assert machine_speed.blend(0.9, 0.01, probe) == 0.9 and not calls  # fresh: no probe at all
    stale = machine_speed.blend(0.9, machine_speed.STALE_HOURS, probe)
    assert stale == pytest.approx((0.9 * 1.2) ** 0.5) and calls  # half and half, in logs
    assert machine_speed.blend(0.9, 10 * machine_speed.STALE_HOURS, probe) == pytest.approx(1.2, rel=1e-3)
    assert machine_speed.blend(None, 0.0, probe) == 1.2
