"""What a recommendation will cost, known before it is paid: a simple model of views x pixels x planes x candidates.

    cpu seconds = LOAD x photo megapixels                        (decode + one resize per photo)
                + SWEEP x views x planes x (neighbours x sweep pixels + LAYER x MPI pixels)   (the MPI build)
                + candidates x planes x blended MPIs x (RENDER x rendered pixels + RENDER_CALL)  (warp + composite)
                + LEVEL x views x planes x MPI pixels, when candidates render through downsampled levels
                + SCORE x candidates + FIXED
    cpu seconds x= slowness                                       (this machine now against the fitted one)
    seconds     = cpu seconds / PARALLEL x busy,  busy = max(1, load average / cores) ** BUSY_EXPONENT
    memory      = BASE + the MPIs held in memory + the candidates' thumbnails
                + the build's working set (cost-resolution images and one view's planes)
                  (MPIs held: all of them or the LRU budget; when the candidates render through downsampled
                   levels, every view's level and the few full-size MPIs of the full-size renderings)
    cache       = views x planes x MPI pixels x 4 bytes (uint8 RGBA)

It covers the job from the MPIs on (the estimate is made once the scene's poses and bounds are known; structure from
motion or the triangulation of bounds come before it), so it is compared with the seconds after the poses. The
coefficients were fitted in session 8 (2026-12-20 00:12-00:15, load 1-2) to the stage times of three jobs with the
speed factor off (``VANTAGE_SPEED_PROBE=0``): the bundled demo (24 x 384x288, rendered straight from its MPIs), fox
(67 x 1080x1920, MPIs at 360x640, also straight) and flower ``images_8`` (34 x 504x378, through half-size levels).
The MPI build cost the same per unit on all three (SWEEP 3.7e-8, 0.68 x the session-4 fit, which had been fitted
to fox's CPU seconds *including* its 26 s of poses). A rendering costs a per-pixel part and a per-plane-and-MPI part
(RENDER, RENDER_CALL: the demo's 256x192 candidates cost 9.2e-9 per candidate-plane-MPI-pixel, fox's 256x455 ones
6.9e-9); what flower's rendering took beyond that is LEVEL (4.4e-8; 1.26e-7 before, fitted at a slower hour). The
test is the scaling sweep, which none of this was fitted on: ``python -m benchmarks.recommend --sweep`` prints the
model beside the measurements. The wall-clock seconds assume PARALLEL cores busy on an otherwise idle machine
(1.5-1.64 measured on those jobs), and scale with the load average the way fox and flower did at a load of 10-12
(wall = 2.1 x CPU).

The coefficients are CPU seconds of that machine at one hour. Other machines run at other speeds and this VM does
not keep one (the same job took 30-45 % less CPU an hour later, at the same load), so every estimate scales its
seconds by ``machine_speed.slowness()``: what this machine's recent jobs took against the model, or on a machine
with no recent job a 25 ms probe of the job's kind of work.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass

from server.pipeline.candidates import CandidateConfig
from server.pipeline.config import ScoringConfig, SearchConfig

LOAD = 0.03  # cpu s per photo megapixel
SWEEP = 3.7e-8  # cpu s per view x plane x neighbour x sweep pixel
LAYER = 1.0  # an MPI pixel of pass 2 costs this many sweep pixel-neighbours
RENDER = 5.3e-9  # cpu s per candidate x plane x MPI x rendered pixel
RENDER_CALL = 1.94e-4  # cpu s per candidate x plane x MPI, whatever its size (the warp's and blend's set-up)
LEVEL = 4.4e-8  # cpu s per view x plane x MPI pixel: making the downsampled levels the candidates render from
SCORE = 0.025  # cpu s per candidate (the viewpoint objective with its test-time shifts; ~0.038 per full rendering)
FIXED = 5.0  # cpu s: model loading, the report
PARALLEL = 1.5  # cores kept busy on an idle 2-core machine
BUSY_EXPONENT = 0.68  # (with PARALLEL 1.5: wall = 2.1 x CPU at load 11 on 2 cores, as fox and flower measured)
BASE_BYTES = 900 * 2**20  # the interpreter with torch, onnxruntime and OpenCV loaded, and their working buffers
GB = 1024**3


def busy_factor(load: float | None = None, cores: int | None = None) -> float:
    """How much slower than on an idle machine a job runs now (1 when the load average is below the cores)."""
    cores = cores or os.cpu_count() or 1
    if load is None:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    return max(1.0, load / cores) ** BUSY_EXPONENT


@dataclass(frozen=True)
class Job:
    """The sizes that set a recommendation's cost."""

    views: int
    photo_width: int
    photo_height: int
    mpi_width: int
    mpi_height: int
    sweep_pixels: int
    planes: int
    neighbors: int
    candidates: int  # renderings at the scoring size, the refinement's included
    render_width: int
    render_height: int
    num_mpis: int
    mpi_memory_bytes: int  # the LRU budget for MPIs in memory
    mpis_cached: bool = False


@dataclass(frozen=True)
class CostEstimate:
    seconds: float  # wall clock, at the machine's load when estimated
    cpu_seconds: float
    memory_gb: float
    cache_gb: float
    stage_seconds: dict  # cpu seconds per stage (at the machine's measured speed)
    busy: float = 1.0
    slowness: float = 1.0  # seconds here now per second of the fitted machine (machine_speed.slowness)

    def to_json(self) -> dict:
        d = asdict(self)
        d["seconds"] = round(self.seconds, 1)
        d["cpu_seconds"] = round(self.cpu_seconds, 1)
        d["busy"] = round(self.busy, 2)
        d["slowness"] = round(self.slowness, 2)
        d["memory_gb"] = round(self.memory_gb, 3)
        d["cache_gb"] = round(self.cache_gb, 4)
        d["stage_seconds"] = {k: round(v, 1) for k, v in self.stage_seconds.items()}
        return d


def estimate(job: Job, busy: float | None = None, slowness: float | None = None) -> CostEstimate:
    """The job's cost; ``busy`` (default: from the load average now) scales the wall-clock seconds, ``slowness``
    (default: ``machine_speed.slowness()``, this machine's recent jobs or a probe) all the seconds."""
    from server.pipeline.mpi import level_factor
    from server.pipeline.machine_speed import slowness as measured_slowness

    factor = level_factor(job.mpi_width, job.render_width)  # > 1: candidates render through downsampled levels
    mpi_pixels = job.mpi_width * job.mpi_height
    one_mpi = mpi_pixels * job.planes * 4
    render_pixels = job.render_width * job.render_height
    stages = {
        "load": LOAD * job.views * job.photo_width * job.photo_height / 1e6,
        "mpi": 0.0
        if job.mpis_cached
        else SWEEP * job.views * job.planes * (job.neighbors * job.sweep_pixels + LAYER * mpi_pixels),
        "render": job.candidates * job.planes * job.num_mpis * (RENDER * render_pixels + RENDER_CALL)
        + (LEVEL * job.views * job.planes * mpi_pixels if factor > 1 else 0.0),
        "score": SCORE * job.candidates,
        "fixed": FIXED,
    }
    full_size = min(job.views * one_mpi, max(job.mpi_memory_bytes, (job.num_mpis + 1) * one_mpi))
    if factor > 1:
        # the candidates render through each MPI's downsampled level, all of which stay in memory; full-size MPIs
        # are read (through the LRU) only by the few full-size renderings: best.png and the finalists' jitter
        one_level = job.planes * (job.mpi_width // factor) * (job.mpi_height // factor) * 4
        resident_mpis = job.views * one_level + min(full_size, (job.num_mpis + 1) * one_mpi)
    else:
        resident_mpis = full_size
    build = (
        job.views * job.sweep_pixels * 3 * 4  # the cost-resolution images
        + 3 * job.neighbors * job.planes * job.sweep_pixels * 4 * 2  # the sweep's cost volumes
        + job.planes * mpi_pixels * 4 * 4
    )  # one view's planes being upsampled
    memory = (
        BASE_BYTES
        + resident_mpis
        + job.candidates * render_pixels * 3
        + job.views * (mpi_pixels + render_pixels) * 3
        + (0 if job.mpis_cached else build)
    )
    cache = job.views * one_mpi
    busy = busy_factor() if busy is None else float(busy)
    slow = measured_slowness() if slowness is None else float(slowness)
    stages = {k: v * slow for k, v in stages.items()}
    cpu = sum(stages.values())
    return CostEstimate(cpu / PARALLEL * busy, cpu, memory / GB, cache / GB, stages, busy, slow)


def size_text(gb: float) -> str:
    """A size for people: GB, or MB below 0.1 GB."""
    return f"{gb:.1f} GB" if gb >= 0.1 else f"{gb * 1024:.0f} MB"


def describe(job: Job, est: CostEstimate) -> str:
    """One line for the user, e.g. "67 photos at 1080x1920: about 150 s, 2.1 GB of memory, 1.9 GB of cache"."""
    built = "MPIs cached" if job.mpis_cached else f"MPIs at {job.mpi_width}x{job.mpi_height}"
    notes = [f"the machine is busy: x{est.busy:.1f}"] if est.busy > 1.05 else []
    if abs(est.slowness - 1.0) > 0.1:
        notes.append(f"its CPU runs at {1 / est.slowness:.0%} of the model's reference speed")
    why = f" ({'; '.join(notes)})" if notes else ""
    return (
        f"{job.views} photos at {job.photo_width}x{job.photo_height} ({built}, {job.candidates} candidates): "
        f"about {est.seconds:.0f} s{why}, {size_text(est.memory_gb)} of memory, "
        f"{size_text(est.cache_gb)} of cache"
    )


DEFAULT_CANDIDATES = CandidateConfig().count  # the default grid with its 5 orientations and the arc
DEFAULT_REFINE = SearchConfig.refine_budget


def job_for_photos(
    views: int,
    width: int,
    height: int,
    *,
    planes: int | None = None,
    neighbors: int | None = None,
    scoring_width: int | None = None,
    mpi_size: int | None = None,
    memory_gb: float | None = None,
    candidates: int = DEFAULT_CANDIDATES,
    refine: int = DEFAULT_REFINE,
) -> Job:
    """The Job a recommendation with default settings makes of ``views`` photos of ``width x height`` (what the
    dashboard can estimate before the scene exists: the same rules as the recommender's). ``planes``,
    ``neighbors`` and ``scoring_width`` default to the configuration tree's."""
    from server.pipeline.budget import MemoryBudget
    from server.pipeline.mpi import MPIParams, cost_factor, mpi_bytes, working_max_side, working_size
    from server.pipeline.render import DEFAULT_NUM_MPIS

    planes = MPIParams.planes if planes is None else planes
    neighbors = MPIParams.neighbors if neighbors is None else neighbors
    sw = int(ScoringConfig.width if scoring_width is None else scoring_width)
    sh = max(1, int(round(sw * height / width)))
    max_side = working_max_side(max(width, height), max(sw, sh), mpi_size)
    w, h = working_size(width, height, max_side)
    f = cost_factor(w, h, MPIParams().cost_width)
    lru = MemoryBudget.from_gb(memory_gb).mpi_cache_bytes(mpi_bytes(w, h, planes), DEFAULT_NUM_MPIS)
    return Job(
        views=int(views),
        photo_width=int(width),
        photo_height=int(height),
        mpi_width=w,
        mpi_height=h,
        sweep_pixels=(w // f) * (h // f),
        planes=planes,
        neighbors=neighbors,
        candidates=candidates + int(views) + refine,
        render_width=sw,
        render_height=sh,
        num_mpis=DEFAULT_NUM_MPIS,
        mpi_memory_bytes=lru,
    )
