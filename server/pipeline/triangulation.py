"""Sparse points and depth bounds for a scene whose poses are known (the phone's metric AR poses): features and
matches, then triangulation with the poses and intrinsics fixed; ``refine=True`` adds the bundle adjustment of
`server.pipeline.pose_refinement`, kept only when leave-out renderings say it helps."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from server.errors import VantageError
from server.pipeline import pose_refinement, sfm_quality
from server.pipeline.colmap_process import ChildProcess
from server.pipeline.colmap_model import cam_from_world, points_and_observations, posed_views, scene_bounds
from server.pipeline.colmap_steps import EXHAUSTIVE_MAX_IMAGES, extract_in_chunks, match, triangulate, write_pose_priors
from server.pipeline.colmap_util import DB_NAME, LOG_NAME, database, extraction_options
from server.pipeline.geometry import camera_center
from server.pipeline.pose_stages import Progress, Stages
from server.pipeline.scene import Camera, Scene

KNOWN_POSE_WEIGHTS = {"features": 0.35, "matching": 0.35, "mapping": 0.25, "quality": 0.05}
MIN_POINTS = 5


def triangulate_known_poses(
    scene: Scene,
    work_dir,
    refine: bool = False,
    progress: Progress | None = None,
    *,
    max_size: int = 1600,
    seed: int = 0,
    matcher: str = "auto",
    cancel: Callable[[], bool] | None = None,
    show_progress: bool = True,
) -> Scene:
    """Sparse points and depth bounds for a scene whose poses are known (the phone's metric AR poses): match
    features, triangulate with the poses and intrinsics (and the lens model, when the scene has one) fixed.

    ``refine=True`` then runs bundle adjustment from the given poses (twice, re-triangulating in between, with a
    radial lens term when the scene has no lens model), maps the result back onto the given frame by a Sim(3) of
    orientations and centres, and judges it by leave-out renderings (`server.pipeline.refine_check`): the refined
    poses are kept only when they render the held-out views better by more than the measure's noise, otherwise the
    given poses stay. Which happened and why is in ``extra["known_pose_triangulation"]["refinement"]``; a kept
    refinement records each original pose in ``view.extra["ar_cam_from_world"]`` and the shift in the scene's units.
    Returns a new Scene (units unchanged, points_world filled, bounds set); COLMAP's log goes to
    ``work_dir/colmap.log``. Matching is exhaustive up to 60 views, else spatial (neighbours by the known
    positions); ``matcher`` forces one.

    pycolmap runs in a child process (`server.pipeline.colmap_process`, as structure from motion does):
    ``progress(stage, fraction)`` moves inside its single long calls, and ``cancel()`` returning True stops it
    within ~0.2 s with `server.errors.Cancelled`, leaving no process behind."""
    if len(scene.views) < 2:
        raise VantageError(f"known-pose triangulation needs at least 2 views, the scene has {len(scene.views)}")
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    log = work / LOG_NAME
    log.write_text("")
    stages = Stages(progress, KNOWN_POSE_WEIGHTS, show=show_progress)
    try:
        with ChildProcess("server.pipeline.triangulation:triangulate_in_child") as child:
            job = TriangulationJob(scene, work, bool(refine), int(max_size), int(seed), matcher, _refinement_settings())
            return child.run(job, stages=stages, cancel=cancel, log=log)
    finally:
        stages.close()


@dataclass(frozen=True)
class TriangulationJob:
    """What the child needs (pickled to it)."""

    scene: Scene
    work: Path
    refine: bool
    max_size: int
    seed: int
    matcher: str
    refinement_settings: dict  # pose_refinement's REFINE_* settings as the parent has them


def _refinement_settings() -> dict:
    """`pose_refinement`'s module settings (``REFINE_*``) as this process has them: a fresh child would read the
    defaults, and a caller (a benchmark, a test) may have changed them."""
    return {k: v for k, v in vars(pose_refinement).items() if k.startswith("REFINE_")}


def triangulate_in_child(job: TriangulationJob, stages) -> Scene:
    """The triangulation itself, in the child process; ``stages`` relays its progress to the parent."""
    for name, value in job.refinement_settings.items():
        setattr(pose_refinement, name, value)
    scene, work, refine, seed = job.scene, job.work, job.refine, job.seed
    log = work / LOG_NAME
    root, names = _image_names(scene)
    db = work / DB_NAME
    if db.exists():
        db.unlink()
    free_lens = bool(
        refine and pose_refinement.REFINE_FREE_RADIAL and not any(v.camera.distortion for v in scene.views)
    )
    rec = _known_pose_model(scene, names, free_lens)
    _mirror_into_database(rec, db)
    given = np.stack([np.asarray(v.cam_from_world, dtype=np.float64)[:3] for v in scene.views])
    n = len(scene.views)
    strategy = job.matcher if job.matcher != "auto" else ("exhaustive" if n <= EXHAUSTIVE_MAX_IMAGES else "spatial")
    if strategy == "spatial":
        write_pose_priors(db, {Path(nm).name: c for nm, c in zip(names, camera_center(given))})
    upsample = _extract_features(scene, db, root, names, job.max_size, refine, stages, log)
    match(db, n, strategy, seed, stages, log)
    steps = 1 + (pose_refinement.refinement_steps() if refine else 0)
    stages.start("mapping", steps, "triangulating (poses fixed)" + (", refining" if refine else ""))
    rec = triangulate(rec, db, root, work, seed, log)
    stages.update()
    if rec.num_points3D() < MIN_POINTS:
        raise VantageError(
            f"triangulation with the known poses found {rec.num_points3D()} 3D points: the views "
            "share too few feature matches or the poses do not fit the images; capture more "
            "overlapping, textured views"
        )
    refinement = None
    if refine:
        rec, refinement = pose_refinement.refine(scene, rec, given, names, db, root, work, seed, log, free_lens, stages)
        refinement["upsampled_features"] = upsample
    stages.start("quality", 1, "writing the scene")
    out = _known_pose_scene(scene, rec, given, names, refinement, log)
    stages.update()
    return out


def _image_names(scene: Scene) -> tuple[Path, list[str]]:
    """The folder holding all the scene's images and each view's image name relative to it."""
    paths = [scene.image_path(i).resolve() for i in range(len(scene.views))]
    for p in paths:
        if not p.is_file():
            raise VantageError(f"image {p} of the scene does not exist; check the scene's image names")
    root = Path(os.path.commonpath([p.parent for p in paths]))
    return root, [p.relative_to(root).as_posix() for p in paths]


def _known_pose_model(scene: Scene, names: list[str], free_lens: bool):
    """A pycolmap model of the scene's cameras (one per distinct camera) and posed images, no points yet."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    for i, view in enumerate(scene.views):
        cam = view.camera
        key = (cam.width, cam.height, tuple(np.round(np.asarray(cam.K).ravel(), 6)), repr(cam.distortion))
        if key not in cam_ids:
            cam_ids[key] = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(colmap_camera(cam, cam_ids[key], free_lens))
        image = pycolmap.Image(name=names[i], camera_id=cam_ids[key], image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(view.cam_from_world)[:3]))
    return rec


def _mirror_into_database(rec, db: Path) -> None:
    """The database mirrors the model's cameras, rigs, frames and images (same ids); features and matches follow."""
    with database(db) as d:
        for cam_id in sorted(rec.cameras):
            d.write_camera(rec.cameras[cam_id], use_camera_id=True)
        for rig_id in sorted(rec.rigs):
            d.write_rig(rec.rigs[rig_id], use_rig_id=True)
        for frame_id in sorted(rec.frames):
            d.write_frame(rec.frames[frame_id], use_frame_id=True)
        for image_id in sorted(rec.images):
            d.write_image(rec.images[image_id], use_image_id=True)


def _extract_features(
    scene: Scene, db: Path, root: Path, names: list[str], max_size: int, refine: bool, stages, log: Path
) -> bool:
    """SIFT for every view (upsampled first octave for a refinement of small photos); returns whether upsampled."""
    import pycolmap

    longest = max(max(v.camera.width, v.camera.height) for v in scene.views)
    upsample = bool(refine and min(int(max_size), longest) < pose_refinement.REFINE_UPSAMPLE_BELOW)
    extraction = extraction_options(max_size, upsample=upsample)
    stages.start("features", len(names), "extracting features")
    extract_in_chunks(db, root, names, stages, log, extraction_options=extraction, device=pycolmap.Device.cpu)
    return upsample


def _known_pose_scene(
    scene: Scene, rec, given: np.ndarray, names: list[str], refinement: dict | None, log: Path
) -> Scene:
    """The new scene: the given poses (or the kept refinement's, the originals recorded), per-view bounds, points,
    and the triangulation's quality record in ``extra["known_pose_triangulation"]``."""
    kept = bool(refinement and refinement["kept"])
    by_name = {img.name: img for img in rec.images.values()}
    poses = np.stack([cam_from_world(by_name[nm]) for nm in names]) if kept else given
    views = posed_views(scene, poses, rec, names)
    if kept:
        for view, original in zip(views, given):
            view.extra["ar_cam_from_world"] = original.tolist()
    quality = _quality(scene, rec, names)
    if kept:
        quality |= pose_refinement.shift_record(given, poses, scene.units)
    if refinement is not None:
        quality["refinement"] = refinement
    xyz, _ = points_and_observations(rec)
    return Scene(
        views,
        units=scene.units,
        source=scene.source,
        bounds=scene_bounds(views),
        root=scene.root,
        unregistered=list(scene.unregistered),
        points_world=xyz,
        extra=dict(scene.extra) | {"known_pose_triangulation": quality | {"refined": kept, "log": str(log)}},
    )


def _quality(scene: Scene, rec, names: list[str]) -> dict:
    """Reprojection error, track length and views without points; raises when most views see no point."""
    by_name = {img.name: img for img in rec.images.values()}
    n = len(names)
    reproj = float(rec.compute_mean_reprojection_error())
    track = float(rec.compute_mean_track_length())
    empty = [v.name for v, nm in zip(scene.views, names) if by_name[nm].num_points3D == 0]
    if len(empty) > n / 2:
        raise VantageError(
            f"{len(empty)} of {n} views see none of the triangulated points: the poses do not fit "
            "the images (wrong AR poses, or the wrong images); re-capture or run `vantage poses "
            "IMAGES_DIR -o SCENE_DIR` to estimate poses from the images"
        )
    reasons = []
    if reproj > sfm_quality.MAX_REPROJ_PX:
        reasons.append(f"mean reprojection error {reproj:.2f} px is above {sfm_quality.MAX_REPROJ_PX} px")
    if track < sfm_quality.MIN_TRACK_LENGTH:
        reasons.append(
            f"mean track length {track:.2f} is below {sfm_quality.MIN_TRACK_LENGTH} "
            "(the poses barely agree with the matches)"
        )
    if empty:
        reasons.append(f"{len(empty)} view(s) see no triangulated point: {', '.join(empty[:4])}")
    quality = {
        "reliable": not reasons,
        "reasons": reasons,
        "points": int(rec.num_points3D()),
        "mean_reprojection_error_px": round(reproj, 4),
        "mean_track_length": round(track, 4),
        "views_without_points": empty,
    }
    if reasons:
        quality["unreliable"] = "; ".join(reasons)
    return quality


def colmap_camera(camera: Camera, camera_id: int, free_radial: bool):
    """The pycolmap camera of a scene camera: its own lens model and parameters when the scene has one (held
    fixed); else PINHOLE, or with ``free_radial`` a radial model starting at k = 0 that bundle adjustment fits
    (SIMPLE_RADIAL; OPENCV when fx and fy differ)."""
    import pycolmap

    K = np.asarray(camera.K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if camera.distortion:
        model = str(camera.distortion["model"]).upper()
        extra = [float(p) for p in camera.distortion.get("params", [])]
    elif free_radial:
        model, extra = ("SIMPLE_RADIAL", [0.0]) if abs(fx - fy) <= 1e-6 * fx else ("OPENCV", [0.0] * 4)
    else:
        model, extra = "PINHOLE", []
    try:
        cam = pycolmap.Camera.create_from_model_name(camera_id, model, float(fx), int(camera.width), int(camera.height))
    except Exception as exc:  # an unknown model name
        raise VantageError(f"lens model {model} is not a COLMAP camera model ({exc})") from None
    params = np.asarray(cam.params, dtype=np.float64)
    focal, pp = list(cam.focal_length_idxs()), list(cam.principal_point_idxs())
    extra_idx = list(cam.extra_params_idxs())
    params[focal] = [fx, fy][: len(focal)] if len(focal) == 2 else [0.5 * (fx + fy)]
    params[pp] = [cx, cy]
    if len(extra) != len(extra_idx):
        raise VantageError(
            f"lens model {model} has {len(extra_idx)} distortion parameters, the scene gives {len(extra)}"
        )
    params[extra_idx] = extra
    # pycolmap's stub types the setter as Sequence[float]; pybind11 takes the float64 array as it is
    cam.params = params  # type: ignore[assignment]
    return cam
