"""Benchmark of `vantage poses` (pycolmap SfM) against an LLFF capture's reference poses (poses_bounds.npy).

    python -m benchmarks.poses --scene /work/shared/data/scenes/flower --images images_8

Prints one JSON object on stdout (progress on stderr): registered, total, rot_err_deg_median / _max, center_err_rel_median
(camera-centre error after a Sim(3) fit of the centres, / the diameter of the reference centres), seconds (wall),
cpu_seconds (user + sys of this process: the contention-free cost), peak_rss_mb, and the load average.

Rotation errors are measured after aligning the orientations with the best global rotation (the chordal mean of
R_ref^T R_est): the rotation part of a Sim(3) fitted to camera centres alone is ill-conditioned for a forward-facing
capture (centres nearly on a plane, a few cm apart), and its noise would otherwise dominate the number.
``rot_err_deg_median_centre_fit`` reports the rotation error under the centre-only Sim(3) as well.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def compare(estimated, reference) -> dict:
    """Pose errors of an estimated scene against a reference scene, matched by image file name (without extension)."""
    from guidance.align import umeyama
    from server.pipeline.geometry import camera_center, rotation_error_deg

    ref = {Path(v.name).stem: v.cam_from_world for v in reference.views}
    est = {Path(v.name).stem: v.cam_from_world for v in estimated.views}
    common = sorted(set(ref) & set(est))
    if len(common) < 3:
        return {"compared": len(common)}
    P_ref = np.stack([ref[n] for n in common])
    P_est = np.stack([est[n] for n in common])
    C_ref, C_est = camera_center(P_ref), camera_center(P_est)
    sim = umeyama(C_est, C_ref)
    diameter = float(np.max(np.linalg.norm(C_ref[:, None] - C_ref[None], axis=2)))
    centre_err = np.linalg.norm(sim.apply(C_est) - C_ref, axis=1) / diameter
    # orientations: R_ref_i ~ R_est_i Q with Q the best global rotation
    M = np.einsum("nji,njk->ik", P_est[:, :3, :3], P_ref[:, :3, :3])
    U, _, Vt = np.linalg.svd(M)
    Q = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    rot = rotation_error_deg(P_est[:, :3, :3] @ Q, P_ref[:, :3, :3])
    rot_centre_fit = rotation_error_deg(P_est[:, :3, :3] @ sim.R.T, P_ref[:, :3, :3])
    return {"compared": len(common),
            "rot_err_deg_median": round(float(np.median(rot)), 4), "rot_err_deg_max": round(float(rot.max()), 4),
            "center_err_rel_median": round(float(np.median(centre_err)), 5),
            "center_err_rel_max": round(float(centre_err.max()), 5),
            "rot_err_deg_median_centre_fit": round(float(np.median(rot_centre_fit)), 4)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", required=True, help="LLFF capture folder (images + poses_bounds.npy)")
    parser.add_argument("--images", default=None, help="image folder inside it, e.g. images_8")
    parser.add_argument("--mapper", default="global", choices=["global", "incremental"])
    parser.add_argument("--max-size", type=int, default=1600)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="keep the output scene here (default: a temporary folder)")
    args = parser.parse_args(argv)

    from server.errors import VantageError
    from server.pipeline.importers.llff import default_images_folder, read_llff
    from server.pipeline.poses import estimate_poses

    capture = Path(args.scene)
    reference = read_llff(capture, images=args.images)
    folder = capture / args.images if args.images else default_images_folder(capture)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "scene"
        t0, c0 = time.perf_counter(), _cpu_seconds()
        try:
            scene = estimate_poses(folder, out, max_size=args.max_size, mapper=args.mapper, seed=args.seed)
            error = None
        except VantageError as exc:
            scene, error = None, str(exc)
        seconds, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    result = {"registered": len(scene.views) if scene else 0, "total": len(reference.views)}
    if scene is not None:
        result.update(compare(scene, reference))
        result["reliable"] = scene.extra.get("poses_quality", {}).get("reliable")
        result["mapper"] = scene.extra.get("colmap", {}).get("mapper")
    else:
        result["error"] = error
    result.update({"seconds": round(seconds, 2), "cpu_seconds": round(cpu, 2),
                   "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
                   "load_average_1min": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count(),
                   "scene": str(capture), "images": str(folder.name)})
    print(json.dumps(result))
    return 0 if scene is not None else 1


if __name__ == "__main__":
    sys.exit(main())
