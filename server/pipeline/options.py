"""The flat names of the configuration tree's fields, and what is derived from them: CLI flags, job options.

``OPTIONS`` maps a flat option name (a ``run_recommendation`` keyword, a server job option, an argparse ``dest``) to
its path in ``server.pipeline.config.RecommendConfig``, with its type, its flag's help text and, for a job option,
who may set it and its range. Defaults are never written here: they are read from the tree.

- ``add_arguments`` adds the CLI flags of ``vantage recommend`` / ``demo`` / ``serve`` / ``worker`` / ``mpi`` /
  ``render``, with their defaults and ``(default ...)`` help text read from the tree, and ``from_args`` builds the
  tree from the parsed flags;
- ``job_options`` is the one validation of a job's options (the HTTP request, a queue message, the job's process,
  the server's own settings): an unknown option, or one the caller may not set, raises ``UnknownOption`` naming it,
  a bad value ``InvalidOption``; the server turns both into HTTP 400 (``server.app.jobs_api``);
- ``from_options`` builds the tree from keyword options (``run_recommendation``'s compatibility path);
- ``json_schema`` gives the OpenAPI document the client's job options.

Why a small generator of our own rather than a library such as tyro: every existing flag keeps its name, its
argparse group and its help text (``--planes``, not ``--mpi.planes``), several flags are not one field each (``--grid
9x5`` is a pair, ``--yaw``/``--pitch`` make ``CandidateConfig.offsets_deg``), the same table must also drive the
server's job-option validation (with per-caller scopes and bounds that a CLI does not have), and the CLI must stay
one argparse sub-command tree. That is this one module instead of a dependency that would change all of the above.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from server.errors import VantageError
from server.pipeline.candidates import CandidateConfig
from server.pipeline.config import InvalidOption, RecommendConfig, UnknownOption, default_of

__all__ = [
    "CLIENT",
    "QUEUE",
    "SERVER",
    "OPTIONS",
    "Option",
    "UnknownOption",
    "InvalidOption",
    "option",
    "job_options",
    "job_option_names",
    "from_options",
    "from_args",
    "add_arguments",
    "candidate_config",
    "json_schema",
    "pair",
    "pair_text",
]


CLIENT = "client"  # a phone / dashboard may set it (POST .../recommendation), and it travels in queue messages
QUEUE = "queue"  # the server's operator sets it; it travels in queue messages (plain values, no paths)
SERVER = "server"  # the server's or worker's own (paths, models, memory, device): never from a request or a message
SCOPES = {CLIENT: (CLIENT,), QUEUE: (CLIENT, QUEUE), SERVER: (CLIENT, QUEUE, SERVER)}
CONTEXT = "context"  # an option of the run's context, not of the tree (``show_progress``)


def pair(text: str, flag: str) -> tuple[int, int]:
    """``9x5`` (or ``9,5``) -> (9, 5)."""
    import re

    m = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", text or "")
    if not m:
        raise VantageError(f"{flag} must look like 9x5 (two whole numbers), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def pair_text(value) -> str:
    return f"{value[0]}x{value[1]}"


@dataclass(frozen=True)
class Option:
    """One option: its flat ``name``, its ``path`` in the tree (None: not a tree field), its type and, when it is a
    CLI flag, how argparse shows it. ``help`` may say ``{default}``; ``job`` is the widest scope that may set it as
    a job option (None: not a job option); ``bounds`` (inclusive) are a job option's range."""

    name: str
    path: str | None
    kind: type | str  # int, float, bool, str, "pair", "path", "object"
    help: str = ""
    job: str | None = None
    bounds: tuple[float | None, float | None] | None = None
    flag: str | None = None  # default "--" + name with dashes; "" = not a CLI flag
    metavar: str | None = None
    choices: tuple | None = None
    group: str | None = None  # argparse group title

    @property
    def default(self):
        if self.path is None:
            return None
        return default_of(self.path) if self.path != CONTEXT else True

    @property
    def cli_flag(self) -> str | None:
        if self.flag == "":
            return None
        return self.flag or "--" + self.name.replace("_", "-")


G_CAND, G_RES = "candidates", "resources"
OPTIONS: tuple[Option, ...] = (
    Option("images", "images", str, "image folder of the capture (e.g. images_8 for LLFF)", metavar="NAME"),
    Option(
        "subject_photos",
        "subject_photos",
        str,
        "the photos whose centre points at the subject, comma-separated file names (like the phone's Mark subject: "
        "two from different places are triangulated)",
        metavar="NAMES",
    ),
    Option(
        "accept_unreliable_poses",
        "poses.accept_unreliable",
        bool,
        "recommend even when the camera poses fail their quality checks (default: stop with exit code 3)",
        job=CLIENT,
    ),
    Option(
        "top_k",
        "search.top_k",
        int,
        "how many top views to report (default {default})",
        job=CLIENT,
        bounds=(1, 20),
        metavar="K",
    ),
    Option(
        "scoring_width",
        "scoring.width",
        int,
        "width candidates are rendered and scored at (default {default})",
        job=QUEUE,
        bounds=(32, 4096),
        metavar="PX",
    ),
    Option(
        "aesthetic_model",
        "scoring.aesthetic_model",
        "path",
        "your own ONNX aesthetic model with the plug-in contract (default: the bundled model)",
        job=SERVER,
        metavar="PATH.onnx",
    ),
    Option(
        "device",
        "device",
        str,
        "where MPIs are built and rendered (default: cuda when available)",
        job=SERVER,
        choices=("cpu", "cuda"),
    ),
    Option("no_synthesis", "no_synthesis", bool, "score the basis views only (no novel views)", job=CLIENT),
    Option(
        "mpi_size",
        "resources.mpi_size",
        int,
        "long side the MPIs are built at (default 640, or 1.25x the largest rendering when that is more; "
        "0 = the photos' full resolution)",
        job=QUEUE,
        bounds=(0, 20000),
        metavar="PX",
        group=G_RES,
    ),
    Option(
        "memory_gb",
        "resources.memory_gb",
        float,
        "memory budget of a job (default: 50%% of the machine's memory or cgroup limit{workers}",
        job=SERVER,
        bounds=(0.5, None),
        metavar="GB",
        group=G_RES,
    ),
    Option(
        "cache_max_gb",
        "cache.max_gb",
        float,
        "cap of the MPI/poses cache, least recently used evicted first (default $VANTAGE_CACHE_MAX_GB or 2)",
        job=SERVER,
        bounds=(0, None),
        metavar="GB",
        group=G_RES,
    ),
    Option(
        "grid",
        "candidates.grid",
        "pair",
        "positions on the grid in the mean camera frame, across x right by y down (default {default})",
        metavar="NXxNY",
        group=G_CAND,
    ),
    Option(
        "margin",
        "candidates.margin",
        float,
        "grid and arc extent beyond the basis views', as a fraction of theirs (default {default})",
        group=G_CAND,
    ),
    Option(
        "yaw",
        None,
        float,
        "yaw offsets +-DEG tried at every grid position (default: automatic, from the field of "
        "view and the basis orientations' spread; 0 for none)",
        metavar="DEG",
        group=G_CAND,
    ),
    Option(
        "pitch",
        None,
        float,
        "pitch offsets +-DEG at every grid position (default: automatic; giving only --yaw means no pitch)",
        metavar="DEG",
        group=G_CAND,
    ),
    Option(
        "arc",
        "candidates.arc",
        "pair",
        "semi-cylinder around the subject at the focus depth: angles x heights (default {default}; 0x0 for none)",
        metavar="NAxNH",
        group=G_CAND,
    ),
    Option(
        "arc_span",
        "candidates.arc_span_deg",
        float,
        "total angle of the arc (default: the basis views' angular extent plus the margin; 180 = thesis)",
        metavar="DEG",
        group=G_CAND,
    ),
    Option(
        "refine_budget",
        "search.refine_budget",
        int,
        "extra renders for the local refinement around the top candidates (default {default}; 0 for none)",
        job=QUEUE,
        bounds=(0, 10000),
        metavar="N",
        group=G_CAND,
    ),
    Option(
        "planes",
        "mpi.planes",
        int,
        "MPI planes per basis view (default {default})",
        job=QUEUE,
        bounds=(2, 256),
        group=G_CAND,
    ),
    Option("neighbors", "mpi.neighbors", int, "views swept against each reference (default {default})"),
    # keyword options only (no flag of `vantage recommend`)
    Option("refine_seeds", "search.refine_seeds", int, job=QUEUE, bounds=(0, 100), flag=""),
    Option("precheck_coverage", "search.precheck_coverage", bool, flag=""),
    Option("cache_dir", "cache.dir", "path", job=SERVER, flag=""),
    Option("title", "title", str, flag=""),
    Option("candidates", "candidates", "object", flag=""),
    Option("viewpoint", "scoring.viewpoint", "object", flag=""),
    Option("decision", "scoring.decision", "object", flag=""),
    Option("pycolmap_options", "poses.pycolmap", "object", flag=""),
    Option("show_progress", CONTEXT, bool, job=QUEUE, flag=""),  # the run's progress bars (see run_recommendation)
)
BY_NAME: dict[str, Option] = {o.name: o for o in OPTIONS}
CANDIDATE_FLAGS = ("grid", "margin", "yaw", "pitch", "arc", "arc_span")


def option(name: str) -> Option:
    try:
        return BY_NAME[name]
    except KeyError:
        raise UnknownOption(name) from None


def job_option_names(scope: str) -> list[str]:
    """The job options a caller at ``scope`` may set, sorted."""
    allowed = SCOPES[scope]
    return sorted(o.name for o in OPTIONS if o.job in allowed)


# ---------------------------------------------------------------- job options: the one validation


def job_options(options: Mapping[str, Any], scope: str, also: tuple[str, ...] = ()) -> dict:
    """``options`` checked against the table for a caller at ``scope`` (CLIENT: an HTTP request; QUEUE: a queue
    message; SERVER: the server's own settings and the job's process). Raises ``UnknownOption`` for a name that
    is not a job option at this scope and ``InvalidOption`` for a bad value; returns a new dict. A client's null
    means "the default" (dropped). ``also`` names the caller's own fields besides (listed in the message)."""
    if not isinstance(options, Mapping):
        raise InvalidOption("options", "must be an object of job options")
    allowed = SCOPES[scope]
    known = ", ".join(sorted([*job_option_names(scope), *also]))
    out = {}
    for name, value in options.items():
        opt = BY_NAME.get(name)
        if opt is None or opt.job is None:
            raise UnknownOption(name, f"unknown job option {name!r}; the job options are: {known}")
        if opt.job not in allowed:
            raise UnknownOption(
                name,
                f"job option {name!r} is the server's own setting and cannot be set here; the job options are: {known}",
            )
        if value is None and scope == CLIENT:
            continue
        out[name] = checked_value(opt, value)
    return out


def checked_value(opt: Option, value):
    """The value, if it fits the option's type and bounds (None where the tree's default is None)."""
    if value is None:
        if opt.default is None:
            return None
        raise InvalidOption(opt.name, "must not be null")
    lo, hi = opt.bounds or (None, None)
    if opt.kind is bool:
        if not isinstance(value, bool):
            raise InvalidOption(opt.name, "must be true or false")
        return value
    if opt.kind is int:
        if (
            isinstance(value, bool)
            or not isinstance(value, int)
            or (lo is not None and value < lo)
            or (hi is not None and value > hi)
        ):
            raise InvalidOption(opt.name, _range_text("a whole number", lo, hi))
        return value
    if opt.kind is float:
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not math.isfinite(value)
            or (lo is not None and value < lo)
            or (hi is not None and value > hi)
        ):
            raise InvalidOption(opt.name, _range_text("a number", lo, hi))
        return value
    if opt.kind in (str, "path"):
        if not isinstance(value, str) or not value or "\0" in value:
            raise InvalidOption(opt.name, "must be a non-empty string")
        if opt.choices and value not in opt.choices:
            raise InvalidOption(opt.name, f"must be one of {', '.join(opt.choices)}")
        return value
    raise InvalidOption(opt.name, "cannot be given as a job option")


def _range_text(what: str, lo, hi) -> str:
    if lo is not None and hi is not None:
        return f"must be {what} from {lo} to {hi}"
    if lo is not None:
        return f"must be {what}, at least {lo}"
    return f"must be {what}"


# ---------------------------------------------------------------- the tree from keyword options or from CLI flags


def from_options(options: Mapping[str, Any], base: RecommendConfig | None = None) -> RecommendConfig:
    """The tree with keyword options (``run_recommendation``'s old keywords) applied over ``base``. Raises
    ``UnknownOption`` for a name the table does not have; context options (``show_progress``) are not taken here."""
    config = base or RecommendConfig()
    values = {}
    for name, value in options.items():
        opt = option(name)
        if opt.path in (None, CONTEXT):
            raise UnknownOption(name, f"{name!r} is not an option of the configuration tree")
        if value is None and opt.kind == "object":  # the old keywords' None: the default
            continue
        values[opt.path] = value
    return config.replace(**values) if values else config


def add_arguments(
    parser, names, *, helps: Mapping[str, str] | None = None, workers: bool = False, grouped: bool = True
) -> None:
    """Add the CLI flags of ``names`` (in that order) to ``parser``, each in its argparse group (none with
    ``grouped=False``), with its default and help text from the tree. ``helps`` overrides a flag's help text
    (``{default}`` still filled in)."""
    groups: dict[str, Any] = {}
    for name in names:
        opt = option(name)
        target = parser
        if opt.group is not None and grouped:
            if opt.group not in groups:
                groups[opt.group] = _group(parser, opt.group)
            target = groups[opt.group]
        default = opt.default
        text = (helps or {}).get(name, opt.help)
        shown = pair_text(default) if opt.kind == "pair" else default
        text = text.replace("{default}", str(shown))
        text = text.replace("{workers}", ", divided among --workers)" if workers else ")")
        kwargs: dict[str, Any] = {"dest": name, "help": text}
        if opt.kind is bool:
            if default:
                raise ValueError(f"flag {opt.cli_flag}: a store_true flag needs a False default")
            kwargs["action"] = "store_true"
        else:
            kwargs["default"] = pair_text(default) if opt.kind == "pair" else default
            if opt.kind in (int, float):
                kwargs["type"] = opt.kind
            if opt.metavar:
                kwargs["metavar"] = opt.metavar
            if opt.choices:
                kwargs["choices"] = opt.choices
        target.add_argument(opt.cli_flag, **kwargs)


def _group(parser, title: str):
    for group in getattr(parser, "_action_groups", []):  # a group another caller already made on this parser
        if group.title == title:
            return group
    return parser.add_argument_group(title)


def from_args(args: argparse.Namespace, base: RecommendConfig | None = None) -> RecommendConfig:
    """The tree from parsed CLI flags: every flag the parser has (by its dest) goes to its path; the candidate flags
    make one CandidateConfig (``candidate_config``)."""
    config = base or RecommendConfig()
    values = {}
    for opt in OPTIONS:
        if opt.cli_flag is None or opt.path is None or opt.name in CANDIDATE_FLAGS or not hasattr(args, opt.name):
            continue
        values[opt.path] = getattr(args, opt.name)
    if all(hasattr(args, name) for name in CANDIDATE_FLAGS):
        values["candidates"] = candidate_config(
            args.grid, args.margin, args.yaw, args.pitch, args.arc, args.arc_span, base=config.candidates
        )
    return config.replace(**values) if values else config


def candidate_config(
    grid: str,
    margin: float,
    yaw: float | None,
    pitch: float | None,
    arc: str,
    arc_span: float | None,
    base: CandidateConfig | None = None,
) -> CandidateConfig:
    """The CandidateConfig of the candidate flags (``--yaw``/``--pitch`` make the orientation offsets)."""
    if (yaw or 0) < 0 or (pitch or 0) < 0 or margin < 0:
        raise VantageError("--yaw, --pitch and --margin must not be negative")
    offsets: tuple[tuple[float, float], ...] | None = None  # automatic
    if yaw is not None or pitch is not None:
        pairs = [(0.0, 0.0)]
        if yaw:
            pairs += [(-yaw, 0.0), (yaw, 0.0)]
        if pitch:
            pairs += [(0.0, -pitch), (0.0, pitch)]
        offsets = tuple(pairs)
    grid_nm = pair(grid, "--grid")
    if min(grid_nm) < 1:
        raise VantageError("--grid needs at least 1x1 positions")
    arc_nm = pair(arc, "--arc")
    if arc_span is not None and not 0 < arc_span <= 180:
        raise VantageError(f"--arc-span must be in (0, 180] degrees, got {arc_span}")
    return dataclasses.replace(
        base or CandidateConfig(), grid=grid_nm, margin=margin, offsets_deg=offsets, arc=arc_nm, arc_span_deg=arc_span
    )


def json_schema(scope: str) -> dict:
    """JSON-schema properties of the job options at ``scope`` (the OpenAPI document's RecommendationRequest)."""
    out = {}
    for name in job_option_names(scope):
        opt = BY_NAME[name]
        types: dict[Any, str] = {bool: "boolean", int: "integer", float: "number"}
        schema: dict[str, Any] = {"type": types.get(opt.kind, "string")}
        lo, hi = opt.bounds or (None, None)
        if lo is not None:
            schema["minimum"] = lo
        if hi is not None:
            schema["maximum"] = hi
        out[name] = schema
    return out
