"""The recommender's configuration: one tree of frozen dataclasses, the single source of every default.

``RecommendConfig`` is the root (hloc's confs and nerfstudio's config dataclasses are the models)::

    RecommendConfig
      images, no_synthesis, device, title      what to run on, and where
      poses: PosesConfig                       quality gate, known-pose bounds, pycolmap option overrides
      mpi: MPIParams                           everything that changes the MPIs (part of their cache key)
      resources: ResourceConfig                MPI working size, memory budget
      candidates: CandidateConfig              (lives in ``candidates.py``) how many candidates, and where
      search: SearchConfig                     top-k, refinement, coverage pre-check, diversity
      scoring: ScoringConfig                   scoring size, aesthetic model, the viewpoint objective and the decision
      cache: CacheConfig                       cache folder and cap

A default is written once, in its dataclass field; ``default_of("mpi.planes")`` reads it. Everything that names an
option elsewhere (the CLI's flags, the server's job options, ``run_recommendation``'s keywords) is derived from the
table in ``server.pipeline.options``, which maps each flat option name to its path in this tree.

pycolmap's options follow hloc's confs: ``PYCOLMAP_OPTIONS`` are this project's values per pycolmap call, merged over
pycolmap's own defaults; ``PosesConfig.pycolmap`` holds overrides merged over them (``PosesConfig.pycolmap_options``),
and ``set_options`` applies one call's options to its pycolmap options object (an unknown name is an error).
"""

from __future__ import annotations

import dataclasses
import types
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

from server.errors import VantageError
from server.pipeline.candidates import CandidateConfig

if TYPE_CHECKING:  # (imported when a config is made: viewpoint imports cv2)
    from server.pipeline.aesthetics.viewpoint import ViewpointConfig
    from server.pipeline.decision import DecisionConfig

# ---------------------------------------------------------------- the tree


def _frozen_mapping(value: Mapping) -> Mapping:
    """A read-only copy of a (nested) mapping: a frozen config must not change under its users."""
    return types.MappingProxyType({k: _frozen_mapping(v) if isinstance(v, Mapping) else v for k, v in value.items()})


# pycolmap options per call, merged over pycolmap's own defaults (as hloc's confs are); keys are attribute paths on
# the call's options object (GlobalPipelineOptions, IncrementalPipelineOptions). ``num_threads`` and
# ``random_seed`` are set by the pipeline; global mapping's ``mapper.keep_max_num_tracks`` scales with the views
# (``max(3000, 100 * n)``) unless an override names it.
PYCOLMAP_OPTIONS = _frozen_mapping(
    {
        "global_mapping": {
            # bounded track set for global positioning (10x faster); retriangulation restores all points
            "mapper.track_required_tracks_per_view": 300,
            "mapper.global_positioning.use_gpu": False,
            "mapper.bundle_adjustment.ceres.use_gpu": False,
        },
        "incremental_mapping": {
            "mapper.init_min_tri_angle": 4.0,  # forward-facing captures have small baselines
            "min_model_size": 3,
        },
    }
)


def merge_options(defaults: Mapping, overrides: Mapping | None) -> dict:
    """``overrides`` over ``defaults``, one level of calls deep: {call: {option: value}} (hloc's ``{**default_conf,
    **conf}``, per call)."""
    out = {call: dict(options) for call, options in defaults.items()}
    for call, options in (overrides or {}).items():
        if not isinstance(options, Mapping):
            raise VantageError(f"pycolmap options for {call!r} must be a mapping of option names to values")
        out.setdefault(call, {}).update(options)
    return out


def set_options(target, options: Mapping[str, Any], what: str) -> None:
    """Set dotted attribute paths (``mapper.init_min_tri_angle``) on a pycolmap options object; an unknown name
    raises a VantageError naming it (a typo must not be ignored)."""
    for name, value in options.items():
        obj = target
        *parents, leaf = name.split(".")
        try:
            for part in parents:
                obj = getattr(obj, part)
            getattr(obj, leaf)
        except AttributeError:
            raise VantageError(f"unknown pycolmap option {name!r} for {what}") from None
        setattr(obj, leaf, value)


@dataclass(frozen=True)
class PosesConfig:
    """How a recommendation gets its poses and depth bounds."""

    accept_unreliable: bool = False  # recommend even when the poses fail their quality checks (else exit code 3)
    # px: SIFT's image size when only depth bounds and sparse points are triangulated for known poses (phone AR poses,
    # transforms.json): percentiles of point depths need no 1600 px features, and on fox's 67 1080x1920 frames
    # extraction and matching were most of the job's time (structure from motion, which recovers poses, keeps its 1600)
    bounds_max_size: int = 1024
    pycolmap: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # overrides of PYCOLMAP_OPTIONS

    def __post_init__(self):
        object.__setattr__(self, "pycolmap", _frozen_mapping(self.pycolmap))

    def pycolmap_options(self) -> dict:
        """The pycolmap options per call: this config's overrides merged over ``PYCOLMAP_OPTIONS``."""
        return merge_options(PYCOLMAP_OPTIONS, self.pycolmap)


@dataclass(frozen=True)
class MPIParams:
    """Everything that changes the MPIs (part of the cache key). Re-exported by ``server.pipeline.mpi``."""

    planes: int = 32
    neighbors: int = 4
    max_side: int = 0  # long side of the MPIs in pixels (photos resized once); 0 = the photos' own resolution
    # plane-sweep resolution: as many pixels as a cost_width x 3/4 cost_width image (an integer reduction of the
    # working size); the distribution is upsampled to the working size
    cost_width: int = 256
    window: int = 5  # box window of the cost aggregation, in cost-resolution pixels
    truncation: float = 0.08  # colour-difference cap (robust to outliers); 0.12 before the guided filter was on
    temperature: float = 0.03  # softmax temperature of the relative costs (0.05: -0.13 dB synthetic, -0.07 dB flower)
    hidden_layers: bool = True
    relative_cost: bool = True  # divide each pixel's costs by their mean over the planes before the softmax
    visible_at: float = 0.25  # transmittance from the reference above which a plane is taken as seen by it
    # > 0: edge-aware smoothing of the aggregated cost (guided filter, the reference as guide). With truncation 0.08 and
    # 4 MPIs per rendering (render.DEFAULT_NUM_MPIS): synthetic 30.94 -> 32.02 dB, flower images_8 26.78 -> 26.84 dB
    # (measured); alone (eps 0.01, truncation 0.12, 3 MPIs) it helped only the synthetic scene
    guided_eps: float = 0.005
    guided_radius: int = 4

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class ResourceConfig:
    """The job's working resolution and memory."""

    # the MPIs' long side (``mpi.working_max_side``): None = DEFAULT_MPI_SIZE or 1.25x the largest rendering; 0 = the
    # photos' own resolution
    mpi_size: int | None = None
    memory_gb: float | None = None  # the job's memory budget (``budget.MemoryBudget``); None = a safe share


@dataclass(frozen=True)
class SearchConfig:
    """The candidate search: what is rendered, refined and reported."""

    top_k: int = 6  # top views reported
    refine_budget: int = 48  # extra renders for the local refinement around the top candidates (0: none)
    refine_seeds: int = 3  # top candidates refined
    precheck_coverage: bool = True  # coverage from a small rendering first: uncovered candidates are not scored
    precheck_width: int = 64  # px: the coverage pre-check's rendering width
    batch_size: int = 16  # candidates rendered and scored together
    top_min_distance: float = 0.1  # top-k: no two closer than this share of the capture's extent ...
    top_min_angle_deg: float = 5.0  # ... and turned less than this from each other


def _viewpoint_config():
    from server.pipeline.aesthetics.viewpoint import ViewpointConfig  # (cv2: imported only when a run needs it)

    return ViewpointConfig()


def _decision_config():
    from server.pipeline.decision import DecisionConfig

    return DecisionConfig()


@dataclass(frozen=True)
class ScoringConfig:
    """How candidates are scored and the move is decided."""

    width: int = 256  # px: candidates are rendered and scored at this width
    aesthetic_model: str | None = None  # a plug-in ONNX model (docs/aesthetics.md); None = the bundled one
    viewpoint: ViewpointConfig = field(default_factory=_viewpoint_config)  # the objective
    decision: DecisionConfig = field(default_factory=_decision_config)  # move vs keep_photo
    finalist_captured: int = 2  # captured poses scored again under jitter (the best few by the first pass)
    reliability_factor: float = 2.5  # a move's MPIs may disagree this many times more than at the best captured pose
    reliability_floor: float = 1.0  # grey levels: below this any disagreement is noise
    reliability_candidates: int = 2  # check this many times top-k moves, keep the top-k reliable ones
    reliability_width: int = 64  # px: the single-MPI renderings that measure the disagreement


@dataclass(frozen=True)
class CacheConfig:
    """The cache of poses, bounds and MPIs (``server.pipeline.cache``: one root, size-capped, LRU-evicted)."""

    dir: str | None = None  # None: the user cache, $VANTAGE_CACHE_DIR or ~/.cache/vantage (``cache.cache_root``)
    max_gb: float | None = None  # None: $VANTAGE_CACHE_MAX_GB or cache.DEFAULT_MAX_GB


@dataclass(frozen=True)
class RecommendConfig:
    """Everything a recommendation run can be told (see the module docstring)."""

    images: str | None = None  # image folder of a capture (e.g. images_8 for LLFF)
    # photos whose centre points at the subject (comma-separated names): marks, as the phone's "Mark subject" makes
    subject_photos: str | None = None
    no_synthesis: bool = False  # score the basis views only (no novel views)
    device: str | None = None  # where MPIs are built and rendered: "cpu" | "cuda"; None = cuda when available
    title: str | None = None  # the report's title; None = "Vantage: <input name>"
    poses: PosesConfig = field(default_factory=PosesConfig)
    mpi: MPIParams = field(default_factory=MPIParams)
    resources: ResourceConfig = field(default_factory=ResourceConfig)
    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    cache: CacheConfig = field(default_factory=CacheConfig)

    def replace(self, **values) -> "RecommendConfig":
        """A copy with dotted paths replaced: ``config.replace(**{"mpi.planes": 16})``."""
        out = self
        for path, value in values.items():
            out = _replaced(out, path.split("."), value)
        return out

    def get(self, path: str):
        value = self
        for part in path.split("."):
            value = getattr(value, part)
        return value


def _replaced(node: Any, parts: list[str], value):
    is_node = dataclasses.is_dataclass(node) and not isinstance(node, type)
    if not is_node or parts[0] not in {f.name for f in dataclasses.fields(node)}:
        raise UnknownOption(".".join(parts))
    if len(parts) == 1:
        return dataclasses.replace(node, **{parts[0]: value})
    return dataclasses.replace(node, **{parts[0]: _replaced(getattr(node, parts[0]), parts[1:], value)})


def default_of(path: str):
    """The tree's default at a dotted path, read from the dataclass fields (no other copy of it exists)."""
    node: Any = RecommendConfig
    *parents, leaf = path.split(".")
    for part in parents:
        f = _field(node, part)
        node = f.default_factory if f.default is dataclasses.MISSING else type(f.default)  # (a node's class)
    f = _field(node, leaf)
    if f.default is not dataclasses.MISSING:
        return f.default
    factory: Any = f.default_factory
    return factory()


def _field(cls, name: str) -> dataclasses.Field:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise KeyError(f"{cls.__name__} has no field {name!r}")


class UnknownOption(VantageError, TypeError):
    """An option that is not in the table (or one the caller may not set). A TypeError too, as an unknown keyword
    argument is."""

    def __init__(self, name: str, message: str | None = None):
        super().__init__(message or f"unknown option {name!r}")
        self.name = name


class InvalidOption(VantageError, ValueError):
    """A known option with a value of the wrong type or out of range; ``reason`` reads after the name."""

    def __init__(self, name: str, reason: str):
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason
