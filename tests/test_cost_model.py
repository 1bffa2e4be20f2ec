"""The cost model: the recommender's rules applied to a capture's size, time growing with views and candidates, memory
bounded by the working resolution and the LRU rather than by the photos' megapixels."""

import pytest

from server.pipeline import speed_probe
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


def test_the_estimate_follows_the_speed_the_machine_shows_now(monkeypatch):
    """A VM's CPU does not keep one speed: the estimate times a small kernel of the job's kind of work and scales the
    CPU seconds by it (memory and cache do not change)."""
    one, two = speed_probe.kernel_seconds(), speed_probe.kernel_seconds(work=2)
    assert 1.4 < two / one < 2.8, (one, two)  # it measures the work it does, not a constant
    job = job_for_photos(67, 1080, 1920)
    fitted, slower = estimate(job, busy=1.0, slowness=1.0), estimate(job, busy=1.0, slowness=1.5)
    assert slower.cpu_seconds == pytest.approx(1.5 * fitted.cpu_seconds)
    assert slower.seconds == pytest.approx(1.5 * fitted.seconds)
    assert (slower.memory_gb, slower.cache_gb) == (fitted.memory_gb, fitted.cache_gb)
    assert "67% of the model's reference speed" in describe(job, slower)
    assert "reference speed" not in describe(job, fitted)
    measured = speed_probe.slowness(refresh=True)
    assert speed_probe.CLAMP[0] <= measured <= speed_probe.CLAMP[1]
    assert speed_probe.slowness() == measured  # measured at most once a minute
    assert estimate(job, busy=1.0).slowness == measured
    monkeypatch.setenv(speed_probe.ENV_OFF, "0")
    assert speed_probe.slowness() == 1.0
