"""Benchmark of `vantage poses` (pycolmap SfM) against a capture's reference poses: LLFF (poses_bounds.npy),
transforms.json (e.g. fox) or a scene folder; or from a video against a reference of its frames.

    python -m benchmarks.poses --scene /work/shared/data/scenes/flower --images images_8
    python -m benchmarks.poses --scene /work/shared/data/scenes/fox
    python -m benchmarks.poses --video sweep.mp4 --reference REF_DIR    # REF_DIR: a capture of the video's frames
    python -m benchmarks.poses --synthetic-video                         # the project's synthetic handheld video

A video's chosen frames are matched to the reference by order: frame k of the video is the k-th reference view
(sorted by name), so the reference holds one view per video frame.

Prints one JSON object on stdout (progress on stderr): registered, total, rot_err_deg_median / _max,
center_err_rel_median (camera-centre error after a Sim(3) fit of the centres, / the diameter of the reference centres),
seconds (wall), cpu_seconds (user + sys of this process and its children, pycolmap's included: the contention-free
cost), peak_rss_mb (of this process or its largest child), and the load average.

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
    """User + sys of this process and its finished children (pycolmap runs in a child process)."""
    return sum(
        r.ru_utime + r.ru_stime
        for r in (resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN))
    )


def _peak_rss_mb() -> float:
    """The larger peak resident memory of this process and of its largest finished child."""
    return max(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) / 1024


def compare(estimated, reference) -> dict:
    """Pose errors of an estimated scene against a reference scene, matched by image file name (without extension)."""
    from guidance.align import umeyama
    from server.pipeline.geometry import camera_center, rotation_error_deg

    video = estimated.extra.get("video")
    if video:  # frame k of the video is the k-th reference view
        ordered = sorted(reference.views, key=lambda v: v.name)
        ref = {str(k): v.cam_from_world for k, v in enumerate(ordered)}
        frame_of = {c["name"]: str(c["frame"]) for c in video["chosen"]}
        est = {
            frame_of[Path(v.name).parent.name + "/" + Path(v.name).name]: v.cam_from_world
            for v in estimated.views
            if Path(v.name).parent.name + "/" + Path(v.name).name in frame_of
        }
    else:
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
    return {
        "compared": len(common),
        "rot_err_deg_median": round(float(np.median(rot)), 4),
        "rot_err_deg_max": round(float(rot.max()), 4),
        "center_err_rel_median": round(float(np.median(centre_err)), 5),
        "center_err_rel_max": round(float(centre_err.max()), 5),
        "rot_err_deg_median_centre_fit": round(float(np.median(rot_centre_fit)), 4),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", help="capture with reference poses (LLFF, transforms.json, COLMAP or scene.json)")
    parser.add_argument("--images", default=None, help="image folder inside it, e.g. images_8")
    parser.add_argument("--video", help="run from this video instead (needs --reference)")
    parser.add_argument("--reference", help="with --video: a capture of the video's frames with reference poses")
    parser.add_argument(
        "--synthetic-video",
        action="store_true",
        help="make the synthetic handheld video (tile floor, shake, blur) and run from it",
    )
    parser.add_argument("--mapper", default="global", choices=["global", "incremental"])
    parser.add_argument("--max-size", type=int, default=1600)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="keep the output scene here (default: a temporary folder)")
    args = parser.parse_args(argv)

    from server.errors import VantageError
    from server.pipeline.poses import estimate_poses, estimate_poses_from_video

    with tempfile.TemporaryDirectory() as tmp:
        if args.synthetic_video:
            from server.pipeline.synthetic_video import make_handheld_video

            args.video = str(Path(tmp) / "sweep.mp4")
            args.reference = str(Path(tmp) / "reference")
            make_handheld_video(args.video, seed=args.seed, frames=90, reference_dir=args.reference)
        if args.video:
            if not args.reference:
                parser.error("--video needs --reference DIR")
            reference, folder, source = _reference(Path(args.reference), args.images), None, Path(args.video)
        elif args.scene:
            reference, folder = _reference(Path(args.scene), args.images), None
            source = Path(args.scene)
            folder = Path(args.scene) / args.images if args.images else _images_folder(reference)
        else:
            parser.error("give --scene DIR, --video FILE --reference DIR, or --synthetic-video")
        out = Path(args.out) if args.out else Path(tmp) / "scene"
        t0, c0 = time.perf_counter(), _cpu_seconds()
        try:
            if args.video:
                scene = estimate_poses_from_video(
                    args.video, out, max_size=args.max_size, mapper=args.mapper, seed=args.seed
                )
            else:
                scene = estimate_poses(folder, out, max_size=args.max_size, mapper=args.mapper, seed=args.seed)
            error = None
        except VantageError as exc:
            scene, error = None, str(exc)
        seconds, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    result: dict = {
        "registered": len(scene.views) if scene else 0,
        "total": (len(scene.extra["video"]["chosen"]) if scene and scene.extra.get("video") else len(reference.views)),
    }
    if scene is not None:
        result.update(compare(scene, reference))
        quality = scene.extra.get("poses_quality", {})
        result["reliable"] = quality.get("reliable")
        if not quality.get("reliable", True):
            result["unreliable"] = quality.get("unreliable")
        result["mapper"] = scene.extra.get("colmap", {}).get("mapper")
        result["kept_attempt"] = scene.extra.get("colmap", {}).get("kept_attempt")
        result["timings_s"] = scene.extra.get("colmap", {}).get("timings_s")
        if scene.extra.get("video"):
            result["video_frames"] = scene.extra["video"]["frame_count"]
            result["video_dropped_by_reason"] = scene.extra["video"]["dropped_by_reason"]
    else:
        result["error"] = error
    result.update(
        {
            "seconds": round(seconds, 2),
            "cpu_seconds": round(cpu, 2),
            "peak_rss_mb": round(_peak_rss_mb(), 1),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "cpu_count": os.cpu_count(),
            "scene": "synthetic-video" if args.synthetic_video else str(source),
            "images": folder.name if folder else None,
        }
    )
    print(json.dumps(result))
    return 0 if scene is not None else 1


def _reference(path: Path, images: str | None):
    """The reference poses: a scene.json folder, or any importable capture (LLFF, transforms.json, COLMAP)."""
    from server.pipeline.importers import read_capture
    from server.pipeline.scene import read_scene, scene_file

    if scene_file(path).is_file():
        return read_scene(path, check_images=False)
    return read_capture(path, images=images)


def _images_folder(reference) -> Path:
    """The folder holding the reference's images (their common parent)."""
    paths = [reference.image_path(i).resolve() for i in range(len(reference.views))]
    return Path(os.path.commonpath([p.parent for p in paths]))


if __name__ == "__main__":
    sys.exit(main())
