"""``--refine`` for known poses: bundle adjustment from the given (AR) poses, mapped back onto their frame, kept only
when leave-out renderings say it helps (`server.pipeline.refine_check`). `server.pipeline.triangulation` calls it.

The ``REFINE_*`` settings are read when a refinement runs: set them on this module to change them."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from server.errors import VantageError
from server.pipeline.colmap_model import cam_from_world, posed_views, scene_bounds
from server.pipeline.colmap_steps import triangulate
from server.pipeline.colmap_util import colmap_log, database
from server.pipeline.geometry import camera_center
from server.pipeline.scene import Scene, View

REFINE_ROUNDS = 2  # bundle adjustments, each after a fresh triangulation with the poses of the one before
# the first of them triangulates with COLMAP's tolerances (4 px, 2 deg) widened this many times: 0.5 deg of AR noise
# is ~6 px on fox at 1000 px, and views whose observations were all refused stayed uncorrected (fox: median 0.076 ->
# 0.028 deg, max 0.50 -> 0.22 deg; flower unchanged)
REFINE_FIRST_LOOSE = 5.0
# no lens model in the scene: a one-term radial distortion is fitted along with the poses. On flower images_8
# (k = 0.025 at 4032 px unmodelled), a pinhole adjustment of the exact poses lands 0.15 deg off at the same
# reprojection error; with the radial term 0.03 deg (k found: 0.024)
REFINE_FREE_RADIAL = True
REFINE_CHECK = True  # keep a refinement only when the leave-out renderings say it helps (`refine_check`)
# photos whose extraction size is below this get SIFT's upsampled first octave for a refinement: on flower images_8
# (504 px) 3x the features, exact poses move 0.020 deg instead of 0.027 and held-out PSNR changes -0.04 dB, not -0.14
REFINE_UPSAMPLE_BELOW = 1000


def refinement_steps() -> int:
    """Progress steps of a refinement: its rounds and the check."""
    return REFINE_ROUNDS + int(REFINE_CHECK)


def refine(
    scene: Scene,
    rec,
    given: np.ndarray,
    names: list[str],
    db: Path,
    root: Path,
    work: Path,
    seed: int,
    log: Path,
    free_lens: bool,
    stages,
):
    """Bundle adjustment from the given poses, mapped back onto their frame, then the leave-out check. Returns the
    model to keep (the refined one, or the triangulation with the given poses) and the refinement record."""
    import pycolmap

    from guidance.align import align_poses

    t0 = time.perf_counter()
    original = pycolmap.Reconstruction(rec)
    for k in range(REFINE_ROUNDS):
        # the first round triangulates with loose tolerances (the given poses are off by their noise), later ones
        # with COLMAP's own: tracks that wrong poses split join again once the poses are better
        _write_cameras(db, rec)
        rec = triangulate(rec, db, root, work, seed, log, loose=REFINE_FIRST_LOOSE if k == 0 else 1.0)
        _adjust(rec, free_lens, log)
        stages.update()
    by_name = {img.name: img for img in rec.images.values()}
    refined = np.stack([cam_from_world(by_name[nm]) for nm in names])
    # bundle adjustment's gauge drifts; map the refined model back onto the given frame (metric for AR poses),
    # fitting orientations and centres together (centres of a forward-facing capture barely fix a rotation)
    sim = align_poses(refined, given)
    rec.transform(pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t))
    refined = sim.transform_cam_from_world(refined)
    record = {
        "rounds": REFINE_ROUNDS,
        "first_round_loose": REFINE_FIRST_LOOSE,
        "sim3_scale": round(float(sim.scale), 6),
        "proposed": shift_record(given, refined, scene.units),
        "lens": _lens_record(scene, rec, free_lens),
    }
    adjust_seconds = time.perf_counter() - t0
    if REFINE_CHECK:
        record = _checked(scene, original, given, refined, names) | record
        stages.update()
    else:
        record = {"kept": True, "reason": "kept without a check (REFINE_CHECK off)"} | record
    record["adjust_seconds"] = round(adjust_seconds, 2)
    return (rec if record["kept"] else original), record


def _checked(scene: Scene, original, given: np.ndarray, refined: np.ndarray, names: list[str]) -> dict:
    """The leave-out check's verdict on the refined poses against the given ones (same depth bounds)."""
    from server.pipeline.refine_check import check_refinement

    views = posed_views(scene, given, original, names)
    before = Scene(views, scene.units, scene.source, scene_bounds(views), root=scene.root)
    after = Scene(
        [View(v.name, v.camera, p, v.bounds) for v, p in zip(views, refined)],
        scene.units,
        scene.source,
        before.bounds,
        root=scene.root,
    )  # the same depth bounds: only the poses differ
    try:
        return check_refinement(before, after).to_json()
    except VantageError as exc:  # (e.g. no depth bounds): unjudged is not kept
        return {"kept": False, "reason": f"not checked ({exc}); the original poses are kept"}


def _adjust(rec, free_lens: bool, log: Path) -> None:
    """Bundle adjustment of poses and points (Cauchy loss); focal length and principal point fixed, the lens
    distortion refined only when ``free_lens`` (no lens model was given)."""
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = False
    ba.refine_extra_params = bool(free_lens)
    ba.refine_principal_point = False
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    with colmap_log(log):
        pycolmap.bundle_adjustment(rec, ba)


def _write_cameras(db: Path, rec) -> None:
    """The model's cameras (refined lens) into the database, so the next triangulation uses them."""
    with database(db) as d:
        for cam in rec.cameras.values():
            d.update_camera(cam)


def shift_record(before: np.ndarray, after: np.ndarray, units: str) -> dict:
    """How far a refinement moved the cameras, in the scene's units (metres only for a metric scene), relative to
    the mean camera spacing, and how far it turned them (degrees)."""
    from server.pipeline.geometry import mean_camera_spacing, rotation_error_deg

    shift = np.linalg.norm(camera_center(after) - camera_center(before), axis=1)
    turn = rotation_error_deg(after[:, :, :3], before[:, :, :3])
    spacing = mean_camera_spacing(camera_center(before))
    return {
        "refined_shift_median": round(float(np.median(shift)), 6),
        "refined_shift_max": round(float(np.max(shift)), 6),
        "refined_shift_units": "m" if units == "metric" else "up-to-scale (scene units)",
        "refined_shift_rel_spacing_median": round(float(np.median(shift) / spacing), 5) if spacing > 0 else None,
        "refined_turn_deg_median": round(float(np.median(turn)), 5),
        "refined_turn_deg_max": round(float(np.max(turn)), 5),
    }


def _lens_record(scene: Scene, rec, free_lens: bool) -> dict:
    """What the adjustment assumed about the lens: the scene's model (fixed), pinhole, or the radial term it fitted
    (not written into the scene: the photos are not undistorted by a guess)."""
    if not free_lens:
        models = sorted({str(v.camera.distortion["model"]) for v in scene.views if v.camera.distortion})
        return {"model": models[0] if len(models) == 1 else models or "PINHOLE", "refined": False}
    cams = list(rec.cameras.values())
    return {
        "model": cams[0].model.name,
        "refined": True,
        "fitted_params": [[round(float(c.params[i]), 6) for i in c.extra_params_idxs()] for c in cams],
    }
