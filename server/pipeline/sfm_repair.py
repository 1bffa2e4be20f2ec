"""Mapping for structure from motion: one mapper run (GLOMAP's ``global_mapping`` or the incremental mapper), and the
repair ladder that tries other settings while the model fails its quality checks (`server.pipeline.sfm_quality`)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from server.errors import VantageError
from server.pipeline import sfm_quality
from server.pipeline.colmap_model import model_quality
from server.pipeline.colmap_steps import calibrate_view_graph, clear_matches, match, set_focal_prior
from server.pipeline.colmap_util import colmap_log, threads

if TYPE_CHECKING:  # (imported where used: pycolmap is a heavy import)
    import pycolmap

    from server.pipeline.colmap_process import MarkerFraction

REGISTERED_FALLBACK = 0.9  # try the other mapper below this registered fraction
MAPPERS = ("global", "incremental")
MAPPING_SHARE_OF_MATCHING = 0.8  # mapping takes about this much of matching's time (flower: 8.6 s vs 10.9 s)

# where GLOMAP's log says it is (fractions of one mapping; flower images_8: global positioning is half the time,
# bundle adjustment a quarter, retriangulation the rest): the progress hints of the "mapping" stage
GLOBAL_MAPPER_MARKERS: list[tuple[str, MarkerFraction]] = [
    (r"=== Running rotation averaging ===", 0.01),
    (r"=== Running track establishment ===", 0.02),
    (r"=== Running global positioning ===", 0.03),
    (r"=== Running iterative bundle adjustment ===", 0.5),
    (
        r"Global bundle adjustment iteration (\d+) / (\d+) finished",
        lambda m: 0.5 + 0.22 * int(m.group(1)) / max(1, int(m.group(2))),
    ),
    (r"=== Running iterative retriangulation", 0.72),
    (r"Reconstruction done in", 0.97),
]


class Attempt(NamedTuple):
    rec: pycolmap.Reconstruction | None  # the largest reconstruction, or None
    quality: sfm_quality.Quality | None  # (None exactly when rec is None)
    label: str
    mapper: str

    def model(self) -> tuple[pycolmap.Reconstruction, sfm_quality.Quality]:
        """(the reconstruction, its quality) of an attempt that made a model; asking one without a model is a bug."""
        if self.rec is None or self.quality is None:
            raise ValueError(f"mapping attempt {self.label!r} made no model")
        return self.rec, self.quality


@dataclass
class Mapping:
    """The mapping attempts of one SfM run over ``names`` (the images in ``folder``), each in ``work/<label>``."""

    folder: Path
    names: list[str]
    work: Path
    seed: int
    ordered: bool
    ar_centres: dict | None
    stages: object
    log: Path
    expected_s: float | None = None  # one mapping's expected seconds (progress estimate)
    attempts: list[dict] = field(default_factory=list)
    pycolmap_options: dict | None = None  # {call: {option: value}} over config.PYCOLMAP_OPTIONS

    def attempt(self, label: str, db_path: Path, mapper: str) -> Attempt:
        rec = map_images(
            db_path,
            self.folder,
            self.work / label,
            mapper,
            len(self.names),
            self.seed,
            self.stages,
            self.log,
            self.expected_s,
            self.pycolmap_options,
        )
        q = model_quality(rec, self.names, self.ordered, self.ar_centres, db_path) if rec is not None else None
        self.attempts.append(
            {
                "attempt": label,
                "mapper": mapper,
                "registered": q.registered if q else 0,
                "reliable": q.reliable if q else False,
                "reasons": q.reasons if q else ["no model"],
            }
        )
        return Attempt(rec, q, label, mapper)


def better(a: Attempt, b: Attempt) -> Attempt:
    return b if (b.quality is not None and (a.quality is None or b.quality.score() > a.quality.score())) else a


def bad(result: Attempt) -> bool:
    return result.quality is None or not result.quality.reliable


def map_with_repairs(
    mapping: Mapping,
    db: Path,
    mapper: str,
    matcher: str,
    focal_source: str,
    repair: bool,
    seconds_per_image: float | None = None,
) -> Attempt:
    """The first mapping, the other mapper when too few images registered, then (``repair``) the ladder: while the
    best model is unreliable, sequential matching for an ordered input, the other mapper, the focal length of the
    first pass (no EXIF), focal lengths from view-graph calibration. The best attempt by its quality score."""
    best = mapping.attempt("first", db, mapper)
    other = MAPPERS[1 - MAPPERS.index(mapper)]
    if best.quality is None or best.quality.registered_fraction < REGISTERED_FALLBACK:
        best = better(best, mapping.attempt("fallback", db, other))
    if not (repair and bad(best)):
        return best
    work, n = mapping.work, len(mapping.names)
    if best.quality is not None and mapping.ordered and matcher in ("exhaustive", "sequential"):
        seq_db = work / "sequential.db"
        shutil.copy(db, seq_db)
        clear_matches(seq_db)
        match(
            seq_db,
            n,
            "sequential",
            mapping.seed,
            mapping.stages,
            mapping.log,
            loops=False,  # neighbours only
            seconds_per_image=seconds_per_image,
        )
        best = better(best, mapping.attempt("sequential-matching", seq_db, mapper))
    if bad(best) and not any(a["mapper"] == other for a in mapping.attempts):
        best = better(best, mapping.attempt("other-mapper", db, other))
    if bad(best) and focal_source in ("guess", "view-graph calibration") and best.rec is not None:  # no EXIF
        focal_db = work / "focal.db"
        shutil.copy(db, focal_db)
        set_focal_prior(focal_db, {cam_id: float(cam.mean_focal_length()) for cam_id, cam in best.rec.cameras.items()})
        best = better(best, mapping.attempt("focal-from-first-pass", focal_db, "global"))
    if bad(best) and focal_source == "guess":  # focal lengths from the fundamental matrices
        calib_db = work / "calibrated.db"
        shutil.copy(db, calib_db)
        if calibrate_view_graph(calib_db, mapping.seed, mapping.log):
            best = better(best, mapping.attempt("view-graph-calibration", calib_db, "global"))
    return best


def map_images(
    db: Path,
    image_dir: Path,
    out: Path,
    mapper: str,
    n: int,
    seed: int,
    stages,
    log: Path,
    expected_s: float | None = None,
    pycolmap_options: dict | None = None,
) -> pycolmap.Reconstruction | None:
    """Run one mapper; returns the largest reconstruction or None. The mappers' options are the configuration
    tree's (``config.PYCOLMAP_OPTIONS``, hloc-style), with ``pycolmap_options`` {call: {option: value}} over them."""
    import pycolmap

    from server.pipeline.config import PYCOLMAP_OPTIONS, merge_options, set_options

    conf = merge_options(PYCOLMAP_OPTIONS, pycolmap_options)

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    pycolmap.set_random_seed(seed)
    stages.start("mapping", n if mapper == "incremental" else 1, f"mapping ({mapper})", expected_s=expected_s)
    with colmap_log(log):
        if mapper == "global":
            global_options = pycolmap.GlobalPipelineOptions()
            global_options.num_threads = threads()
            global_options.random_seed = seed
            global_options.mapper.keep_max_num_tracks = max(3000, 100 * n)  # scales with the views (an override wins)
            set_options(global_options, conf.get("global_mapping", {}), "global_mapping")
            recs = pycolmap.global_mapping(str(db), str(image_dir), str(out), global_options)
        elif mapper == "incremental":
            incremental_options = pycolmap.IncrementalPipelineOptions()
            incremental_options.num_threads = threads()
            incremental_options.random_seed = seed
            set_options(incremental_options, conf.get("incremental_mapping", {}), "incremental_mapping")
            recs = pycolmap.incremental_mapping(
                str(db), str(image_dir), str(out), incremental_options, next_image_callback=lambda: stages.update()
            )
        else:
            raise VantageError(f"unknown mapper {mapper!r}; use one of {', '.join(MAPPERS)}")
    if not recs:
        return None
    return max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
