"""Structure from motion for a folder of photos (or a video's frames), with pycolmap on the CPU.

`estimate_poses` checks the images here, then runs SIFT extraction (downscaled to ``max_size``), matching (exhaustive
for small sets, sequential for long ones, spatial when pose priors exist), geometric verification and mapping with
its repair ladder (`server.pipeline.sfm_repair`) in a child process (`server.pipeline.colmap_process`): progress moves
while pycolmap works, and a cancel stops it at once. The model is checked (`server.pipeline.sfm_quality`); an
unreliable one is flagged in ``scene.json``. COLMAP's own log goes to ``OUT/colmap.log``; the terminal gets one
progress bar per stage.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from server.errors import VantageError
from server.pipeline import sfm_quality
from server.pipeline.ar_alignment import make_metric
from server.pipeline.colmap_model import (
    cam_from_world,
    camera_of,
    points_and_observations,
    registered,
    scene_bounds,
    view_bounds,
)
from server.pipeline.colmap_process import ChildProcess
from server.pipeline.colmap_steps import (
    EXHAUSTIVE_MAX_IMAGES,
    SEQUENTIAL_MAX_FEATURES,
    calibrate_view_graph,
    extract,
    focal_prior_source,
    looks_ordered,
    match,
    write_pose_priors,
)
from server.pipeline.colmap_util import DB_NAME, LOG_NAME, database
from server.pipeline.image_set import ImageSet, describe_skipped, list_images
from server.pipeline.pose_stages import Progress, Stages
from server.pipeline.scene import Scene, View, write_scene
from server.pipeline.sfm_repair import (
    GLOBAL_MAPPER_MARKERS,
    MAPPERS,
    MAPPING_SHARE_OF_MATCHING,
    Attempt,
    Mapping,
    map_with_repairs,
)

if TYPE_CHECKING:  # (imported where used: pycolmap is a heavy import)
    import pycolmap

MIN_VIEWS = 3


@dataclass
class SfmJob:
    """What the child process needs for one reconstruction (the images already checked here)."""

    images: ImageSet
    out: Path
    max_size: int
    mapper: str
    focal_px: float | None
    seed: int
    matcher: str
    ordered: bool | None
    repair: bool
    ar_centres: dict | None
    timings: dict
    pycolmap_options: dict | None = None  # {call: {option: value}} over config.PYCOLMAP_OPTIONS


def estimate_poses(
    images_dir,
    out_dir,
    max_size: int = 1600,
    mapper: str = "global",
    focal_px: float | None = None,
    seed: int = 0,
    progress: Progress | None = None,
    *,
    matcher: str = "auto",
    ordered: bool | None = None,
    repair: bool = True,
    ar_centres: dict | None = None,
    cancel: Callable[[], bool] | None = None,
    show_progress: bool = True,
    pycolmap_options: dict | None = None,
) -> Scene:
    """Structure from motion for the photos in ``images_dir``; writes ``out_dir/scene.json`` (units up-to-scale,
    source colmap, per-view and scene depth bounds), ``points3D.npy``, the sparse model ``out_dir/sparse/0`` and
    ``out_dir/colmap.log``, and returns the scene.

    ``mapper`` "global" (GLOMAP) or "incremental"; the other one is tried when fewer than 90% register.
    ``matcher`` "auto" | "exhaustive" | "sequential" | "spatial". ``ordered`` says the names are in capture order
    (video frames, the capture plan's order): neighbour jumps are then checked; None = ordered when sequential
    matching is used or the names are one numbered sequence (`looks_ordered`). ``ar_centres`` {name: AR camera
    centre} adds the Sim(3) residual check. ``progress(stage, fraction)`` moves while pycolmap works (stages images,
    features, matching, mapping, quality, done); ``cancel()`` returning True (or raising Cancelled) stops the run
    within ~0.2 s with `server.errors.Cancelled`; ``show_progress`` False: no progress bars. ``pycolmap_options``
    {call: {option: value}} overrides the mappers' options (``config.PosesConfig``). Raises VantageError,
    saying why and what to try, when fewer than 3 views or fewer than half of the images register."""
    import pycolmap  # noqa: F401  (fail early with a clear import error)

    if mapper not in MAPPERS:
        raise VantageError(f"unknown mapper {mapper!r}; use one of {', '.join(MAPPERS)}")
    if int(max_size) < 64:
        raise VantageError(f"--max-size must be at least 64 pixels, got {max_size}")
    if focal_px is not None and not (np.isfinite(focal_px) and focal_px > 0):
        raise VantageError(f"--focal-px must be a positive number of pixels, got {focal_px}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = out / LOG_NAME
    log.write_text("")
    stages = Stages(progress, show=show_progress)
    try:
        with ChildProcess("server.pipeline.sfm:reconstruct") as child:  # (its start overlaps the image check)
            t0 = time.perf_counter()
            inside_out = Path(images_dir).resolve().is_relative_to(out.resolve())  # e.g. a video's frames in OUT
            images = list_images(images_dir, stages, exclude=None if inside_out else out)
            timings = {"images": time.perf_counter() - t0}
            if len(images.names) < MIN_VIEWS:
                raise VantageError(
                    f"{images.folder} holds {len(images.names)} usable image(s)"
                    f"{describe_skipped(images.skipped)}; at least {MIN_VIEWS} overlapping photos of "
                    f"the scene are needed"
                )
            overrides = {call: dict(opts) for call, opts in (pycolmap_options or {}).items()}  # (plain: pickled)
            job = SfmJob(
                images,
                out,
                int(max_size),
                mapper,
                focal_px,
                seed,
                matcher,
                ordered,
                repair,
                ar_centres,
                timings,
                overrides or None,
            )
            return child.run(job, stages=stages, cancel=cancel, log=log, markers={"mapping": GLOBAL_MAPPER_MARKERS})
    except (RuntimeError, ValueError) as exc:  # pycolmap raises these for a failed check inside COLMAP
        raise VantageError(
            f"COLMAP failed ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
            f"see {log} for details"
        ) from exc
    finally:
        stages.close()


def reconstruct(job: SfmJob, stages) -> Scene:
    """The reconstruction itself (in the child process): features, matches, mapping with repairs, outputs."""
    out, images, log = job.out, job.images, job.out / LOG_NAME
    work = out / "work"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir()
    db = out / DB_NAME
    if db.exists():
        db.unlink()
    matcher, focal_source, ordered = _features_and_matches(job, db, work, stages, log)
    n = len(images.names)
    t0 = time.perf_counter()
    mapping = Mapping(
        images.folder,
        images.names,
        work,
        job.seed,
        ordered,
        job.ar_centres,
        stages,
        log,
        expected_s=MAPPING_SHARE_OF_MATCHING * job.timings["matching"],
        pycolmap_options=job.pycolmap_options,
    )
    best = map_with_repairs(
        mapping, db, job.mapper, matcher, focal_source, job.repair, seconds_per_image=job.timings["features"] / n
    )
    job.timings["mapping"] = time.perf_counter() - t0
    if best.rec is None:
        raise VantageError(_failure_message(db, images, 0))
    rec, quality = best.model()
    if quality.registered < MIN_VIEWS or quality.registered < n / 2:
        raise VantageError(_failure_message(db, images, quality.registered, rec))
    stages.start("quality", 1, "writing the scene")
    scene = _write_outputs(job, best, mapping.attempts, matcher, focal_source)
    stages.update()
    return scene


def _features_and_matches(job: SfmJob, db: Path, work: Path, stages, log: Path) -> tuple[str, str, bool]:
    """Features, position priors, matches and (video-like input without EXIF) view-graph calibration; returns
    (the matcher used, where the focal lengths come from, whether the input is ordered)."""
    images, timings, n = job.images, job.timings, len(job.images.names)
    t0 = time.perf_counter()
    sequential = job.matcher == "sequential" or (
        job.matcher == "auto" and n > EXHAUSTIVE_MAX_IMAGES and not job.ar_centres
    )
    # a frame matched with ~15 neighbours sharing most of its view needs fewer features (matching cost ~ n^2)
    extract(
        db,
        images,
        job.max_size,
        job.focal_px,
        stages,
        log,
        max_features=SEQUENTIAL_MAX_FEATURES if sequential else None,
    )
    timings["features"] = time.perf_counter() - t0
    focal_source = "given" if job.focal_px is not None else focal_prior_source(db)
    t0 = time.perf_counter()
    priors = write_pose_priors(db, job.ar_centres) if job.ar_centres else 0
    matcher = job.matcher
    if matcher == "spatial" and priors < n:
        raise VantageError(
            f"--matcher spatial needs a position prior (AR pose) for every image; {priors} of {n} have one"
        )
    if matcher == "auto" and n > EXHAUSTIVE_MAX_IMAGES and priors == n:
        matcher = "spatial"
    used = match(db, n, matcher, job.seed, stages, log, seconds_per_image=timings["features"] / n)
    timings["matching"] = time.perf_counter() - t0
    ordered = job.ordered if job.ordered is not None else (used == "sequential" or looks_ordered(images.names))
    if focal_source == "guess" and used == "sequential":
        # video frames carry no EXIF and COLMAP's guess (1.2 x the longest side) is far off for a phone (fox:
        # 2304 px for 1375): GLOMAP's first stage, focal lengths from the view graph's fundamental matrices
        t1 = time.perf_counter()
        calibrated = calibrate_view_graph(db, job.seed, log)
        timings["calibration"] = time.perf_counter() - t1
        if calibrated:
            focal_source = "view-graph calibration"
    return used, focal_source, ordered


def _write_outputs(job: SfmJob, best: Attempt, attempts: list, matcher: str, focal_source: str) -> Scene:
    """scene.json (metric when AR centres were given), points3D.npy and sparse/0; the work folder goes."""
    out = job.out
    rec, quality = best.model()
    scene = _scene_from_model(rec, job.images, out, quality, attempts, matcher, job.max_size, job.seed, job.timings)
    scene.extra["colmap"].update({"mapper": best.mapper, "kept_attempt": best.label, "focal_prior": focal_source})
    sparse = out / "sparse" / "0"
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir(parents=True)
    rec.write(str(sparse))
    shutil.rmtree(out / "work", ignore_errors=True)
    if job.ar_centres:
        scene = make_metric(scene, job.ar_centres, job.seed)
    write_scene(scene, out)
    return scene


def _failure_message(db: Path, images: ImageSet, registered_count: int, rec=None) -> str:
    """Why the reconstruction failed and what to try."""
    import pycolmap

    n = len(images.names)
    connected = set()
    try:
        with database(db) as d:
            id_to_name = {im.image_id: im.name for im in d.read_all_images()}
            pair_ids, geoms = d.read_two_view_geometries()
            for pid, g in zip(pair_ids, geoms):
                if len(g.inlier_matches) >= 15:
                    a, b = pycolmap.pair_id_to_image_pair(pid)
                    connected.update({id_to_name.get(a), id_to_name.get(b)})
    except Exception:  # diagnosis is best effort; the failure itself is certain
        pass
    lonely = [name for name in images.names if name not in connected]
    why = []
    if lonely:
        shown = ", ".join(lonely[:4]) + (f" and {len(lonely) - 4} more" if len(lonely) > 4 else "")
        why.append(f"{len(lonely)} of {n} images share too few feature matches with any other ({shown})")
    if registered_count == 0:
        why.append("no initial image pair with enough matches and baseline was found")
    reason = "; ".join(why) or "the images do not form one consistent model"
    return (
        f"only {registered_count} of {n} images registered (need at least {MIN_VIEWS} and at least half): "
        f"{reason}{describe_skipped(images.skipped)}. Try photos of one scene that overlap by 60-80% and are "
        f"sharp and textured, a larger --max-size, --focal-px if you know the focal length, or --mapper "
        f"incremental"
    )


def _scene_from_model(
    rec: pycolmap.Reconstruction,
    images: ImageSet,
    out: Path,
    quality: sfm_quality.Quality,
    attempts: list,
    matcher: str,
    max_size: int,
    seed: int,
    timings: dict,
) -> Scene:
    reg = registered(rec)
    xyz, seen = points_and_observations(rec)
    views = []
    for name in images.names:
        if name not in reg:
            continue
        img = reg[name]
        pose = cam_from_world(img)
        rel = Path(os.path.relpath((images.folder / name).resolve(), out.resolve())).as_posix()
        views.append(View(rel, camera_of(rec.cameras[img.camera_id]), pose, view_bounds(xyz, seen, img.image_id, pose)))
    unregistered = [
        Path(os.path.relpath((images.folder / n).resolve(), out.resolve())).as_posix()
        for n in images.names
        if n not in reg
    ]
    extra: dict = {
        "poses_quality": quality.to_json() | {"attempts": attempts},
        "colmap": {
            "matcher": matcher,
            "max_size": int(max_size),
            "seed": int(seed),
            "log": LOG_NAME,
            "sparse": "sparse/0",
            "timings_s": {k: round(v, 2) for k, v in timings.items()},
        },
    }
    if images.skipped:
        extra["skipped"] = images.skipped
    if not quality.reliable:
        extra["poses_quality"]["unreliable"] = "; ".join(quality.reasons)
    return Scene(
        views,
        units="up-to-scale",
        source="colmap",
        bounds=scene_bounds(views),
        root=out,
        unregistered=unregistered,
        points_world=xyz,
        extra=extra,
    )


def estimate_poses_from_video(
    video,
    out_dir,
    max_size: int = 1600,
    mapper: str = "global",
    focal_px: float | None = None,
    seed: int = 0,
    progress: Progress | None = None,
    *,
    repair: bool = True,
    frame_choice=None,
    cancel: Callable[[], bool] | None = None,
    show_progress: bool = True,
    pycolmap_options: dict | None = None,
) -> Scene:
    """Structure from motion for a handheld video: frames chosen (sharp, with parallax, capped, in order; see
    `server.pipeline.video`) into ``out_dir/frames``, then `estimate_poses` with sequential matching (neighbours,
    quadratic steps and loop pairs: COLMAP's advice for video) and the neighbour-jump check of an ordered input.
    ``scene.json`` gains ``"video"``: the file, its rotation metadata, the chosen frames and why the others were
    dropped. ``cancel`` and ``show_progress`` as for `estimate_poses` (cancel is checked after the frame choice)."""
    from server.pipeline.colmap_process import check_cancel
    from server.pipeline.video import FRAMES_DIR, choose_frames

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if progress is not None:
        progress("video", 0.0)
    frames = choose_frames(video, out / FRAMES_DIR, frame_choice)
    check_cancel(cancel)
    if len(frames.names) < MIN_VIEWS:
        raise VantageError(
            f"only {len(frames.names)} usable frame(s) in {video} (the others blurred or without "
            f"motion); sweep the phone slowly and steadily past the subject for 10-30 s"
        )
    scene = estimate_poses(
        out / FRAMES_DIR,
        out,
        max_size=max_size,
        mapper=mapper,
        focal_px=focal_px,
        seed=seed,
        progress=progress,
        matcher="sequential",
        ordered=True,
        repair=repair,
        cancel=cancel,
        show_progress=show_progress,
        pycolmap_options=pycolmap_options,
    )
    scene.extra["video"] = frames.record()
    write_scene(scene, out)
    return scene
