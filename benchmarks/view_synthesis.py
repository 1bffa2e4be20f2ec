"""View-synthesis benchmark (LLFF / NeRF protocol): hold out views 0, 8, 16, ...; build MPIs from the rest; render
the held-out poses and compare with the photos (PSNR, SSIM). The baseline, measured in the same run, is the nearest
basis view reprojected through one plane at the scene's mean depth.

    python -m benchmarks.view_synthesis --scene /work/shared/data/scenes/flower --images images_8 --planes 32
    python -m benchmarks.view_synthesis --synthetic
    python -m benchmarks.view_synthesis --scene /work/shared/data/scenes/flower --images images_4 --mpi-size 640
    python -m benchmarks.view_synthesis --scene /work/shared/data/scenes/fox --mpi-size 640      # transforms.json

``--mpi-size`` builds the MPIs at the recommender's working resolution (long side in px; 0, the default, keeps the
photos' own) while the held-out views are still rendered and compared at the photos' full resolution.
Views larger than their MPIs have their planes upsampled before the warp and get the photos' residual detail
(`server.pipeline.detail`; ``--no-residual``: upsampled only; ``--no-photo-detail``: neither).
``--compare-size PX`` adds the same comparison at a long side of PX (photos resized with an area filter), the size a
job uses its renderings at (the recommender's report image is rendered at the MPIs' size).

``--pose-noise C,R`` perturbs the basis poses before the build (seeded by ``--noise-seed``): every centre moves by C x
the mean camera spacing, every orientation turns by R degrees (e.g. ``0.02,0.5``: phone AR drift). ``--refine`` then
runs the known-pose refinement (`vantage poses --scene --refine`: bundle adjustment, kept only when its leave-out
check says it helps). The held-out views keep their reference poses; the basis poses are first Sim(3)-aligned to the
reference basis poses (the gauge of a refinement is free; BARF-style evaluation), and the JSON gains ``pose_noise``
and ``refine`` records with the pose errors before and after.

Prints one JSON object on stdout; progress goes to stderr.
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
import torch

from server.pipeline.geometry import (
    camera_center,
    mean_camera_spacing,
    perturb_poses,
    rotation_error_deg,
    scale_intrinsics,
    viewing_direction,
)
from server.pipeline.config import default_of
from server.pipeline.detail import PhotoDetail
from server.pipeline.homography import plane_homographies, resolve_device, warp_cv2
from server.pipeline.image_metrics import psnr, ssim
from server.pipeline.mpi import MPIParams, build_mpis, pose_distances
from server.pipeline.outputs import photo_name
from server.pipeline.render import DEFAULT_NUM_MPIS, ROBUST_SIGMA, render_views
from server.pipeline.scene import Scene, read_scene


def compare_at_size(mpis, scene: Scene, held, Ks, poses, width: int, height: int, args) -> dict:
    """The held-out views rendered with a long side of ``args.compare_size`` and compared with the photos resized to
    that size (area filter): PSNR / SSIM at the size a job uses its renderings."""
    import cv2

    s = args.compare_size / max(width, height)
    w, h = max(1, round(width * s)), max(1, round(height * s))
    out = render_views(
        mpis,
        scale_intrinsics(Ks, w / width),
        poses,
        w,
        h,
        device=args.device,
        num_mpis=args.num_mpis,
        robust_sigma=args.robust_sigma,
    )
    per = []
    for n, i in enumerate(held):
        truth = cv2.resize(scene.load_pinhole_image(i), (w, h), interpolation=cv2.INTER_AREA)
        per.append((psnr(out.rgb[n], truth), ssim(out.rgb[n], truth)))
    return {
        "compare_size": [w, h],
        "psnr_mean_at_compare_size": round(float(np.mean([p for p, _ in per])), 3),
        "ssim_mean_at_compare_size": round(float(np.mean([q for _, q in per])), 4),
        "psnr_at_compare_size": [round(p, 3) for p, _ in per],
    }


def load_scene(path: str, images: str | None) -> Scene:
    folder = Path(path)
    if (folder / "scene.json").exists() or folder.suffix == ".json":
        return read_scene(folder)
    if (folder / "transforms.json").exists():  # (no depth bounds: triangulated with the known poses, as recommend does)
        from server.pipeline.inputs import load_input

        return load_input(folder, images=images, show_progress=False)[0]
    from server.pipeline.importers.llff import read_llff

    return read_llff(folder, images=images)


def split(scene: Scene, every: int) -> tuple[Scene, list[int]]:
    held = [i for i in range(len(scene.views)) if i % every == 0]
    basis = [v for i, v in enumerate(scene.views) if i % every != 0]
    return Scene(basis, scene.units, scene.source, scene.bounds, scene.root, [], scene.points_world, {}), held


def mean_depth(scene: Scene) -> float:
    """The scene's mean depth: the median depth of its sparse points in the basis views when known, otherwise the
    disparity midpoint of the bounds."""
    if scene.points_world is not None and len(scene.points_world):
        zs = []
        for v in scene.views:
            m = np.asarray(v.cam_from_world)
            z = scene.points_world @ m[2, :3] + m[2, 3]
            zs.append(z[z > 0])
        return float(np.median(np.concatenate(zs)))
    depths = [2.0 / (1.0 / scene.view_bounds(i).near + 1.0 / scene.view_bounds(i).far) for i in range(len(scene.views))]
    return float(np.median(depths))


def baseline_render(basis: Scene, images: list[np.ndarray], K, pose, width, height, depth: float) -> np.ndarray:
    poses = np.stack([np.asarray(v.cam_from_world)[:3] for v in basis.views])
    d = pose_distances(
        camera_center(pose[None]), viewing_direction(pose[None]), camera_center(poses), viewing_direction(poses), depth
    )[0]
    s = int(np.argmin(d))
    H = plane_homographies(K, pose, basis.views[s].camera.K, poses[s], np.array([depth]), plane_in="b")[0]
    return warp_cv2(images[s], H, width, height)


def pose_errors(poses: np.ndarray, reference: np.ndarray) -> dict:
    """Median / max rotation error (deg) and median centre error (over the mean camera spacing) of ``poses`` against
    ``reference`` after the best Sim(3) between them (orientations and centres, `guidance.align.align_poses`)."""
    from guidance.align import align_poses

    aligned = align_poses(poses, reference).transform_cam_from_world(poses)
    rot = rotation_error_deg(aligned[:, :, :3], reference[:, :, :3])
    centre = np.linalg.norm(camera_center(aligned) - camera_center(reference), axis=1)
    spacing = mean_camera_spacing(camera_center(reference))
    return {
        "rot_err_deg_median": round(float(np.median(rot)), 4),
        "rot_err_deg_max": round(float(np.max(rot)), 4),
        "centre_err_rel_spacing_median": round(float(np.median(centre) / spacing), 4),
    }


def with_poses(scene: Scene, poses: np.ndarray) -> Scene:
    """A copy of ``scene`` (bounds, points, images unchanged) with these ``cam_from_world``."""
    import copy

    out = copy.copy(scene)
    out.views = [copy.copy(v) for v in scene.views]
    for v, m in zip(out.views, poses):
        v.cam_from_world = np.asarray(m, np.float64)[:3].copy()
    return out


def noisy_basis(
    basis: Scene, noise: tuple[float, float] | None, refine: bool, seed: int, max_size: int
) -> tuple[Scene, dict]:
    """The basis with perturbed (``noise`` = centre fraction of the spacing, degrees) and/or refined poses, aligned
    back onto the reference basis poses; its depth bounds stay the reference's, so only the poses change."""
    from guidance.align import align_poses
    from server.pipeline.poses import triangulate_known_poses

    reference = np.stack([np.asarray(v.cam_from_world)[:3] for v in basis.views])
    record: dict = {}
    poses = reference
    if noise is not None:
        spacing = mean_camera_spacing(camera_center(reference))
        poses = perturb_poses(reference, noise[0] * spacing, noise[1], seed)
        record["pose_noise"] = {
            "centre_frac_of_spacing": noise[0],
            "rot_deg": noise[1],
            "seed": seed,
            "spacing": round(spacing, 6),
            **pose_errors(poses, reference),
        }
    if refine:
        t0, c0 = time.perf_counter(), time.process_time()
        with tempfile.TemporaryDirectory(prefix="vantage-vs-refine-") as work:
            out = triangulate_known_poses(with_poses(basis, poses), work, refine=True, max_size=max_size)
        info = out.extra["known_pose_triangulation"]
        poses = np.stack([np.asarray(v.cam_from_world)[:3] for v in out.views])
        record["refine"] = {
            "kept": bool(info.get("refined")),
            "reason": info.get("refinement", {}).get("reason"),
            "seconds": round(time.perf_counter() - t0, 2),
            "cpu_seconds": round(time.process_time() - c0, 2),
            "load_average_1min": round(os.getloadavg()[0], 2),
            **pose_errors(poses, reference),
            "record": info.get("refinement"),
        }
    if noise is None and not refine:
        return basis, record
    poses = align_poses(poses, reference).transform_cam_from_world(poses)
    return with_poses(basis, poses), record


def parse_noise(text: str | None) -> tuple[float, float] | None:
    """``"0.02,0.5"`` -> (0.02, 0.5); None stays None; anything else is an argparse error."""
    if text is None:
        return None
    try:
        c, r = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--pose-noise wants CENTRE_FRACTION,DEGREES (e.g. 0.02,0.5), got {text!r}"
        ) from None
    if not (c >= 0 and r >= 0 and np.isfinite(c) and np.isfinite(r)):
        raise argparse.ArgumentTypeError(f"--pose-noise values must be finite and non-negative, got {text!r}")
    return c, r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", help="an LLFF capture folder or a scene folder (scene.json)")
    ap.add_argument("--images", default=None, help="LLFF image folder, e.g. images_8 or images_4")
    ap.add_argument("--synthetic", action="store_true", help="use the synthetic generator's scene instead")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--planes", type=int, default=default_of("mpi.planes"))
    ap.add_argument("--neighbors", type=int, default=default_of("mpi.neighbors"))
    ap.add_argument("--num-mpis", type=int, default=DEFAULT_NUM_MPIS, help="MPIs blended per rendered view")
    ap.add_argument(
        "--robust-sigma",
        type=float,
        default=ROBUST_SIGMA,
        metavar="GREY",
        help="blend the MPIs robustly (render.robust_blend, e.g. 20 grey levels); 0, the default, the plain mean",
    )
    ap.add_argument("--every", type=int, default=8, help="hold out views 0, EVERY, 2*EVERY, ...")
    ap.add_argument("--device", default=None)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--temperature", type=float, default=None)
    ap.add_argument("--no-hidden", action="store_true", help="disable the hidden-layer alphas (ablation)")
    ap.add_argument(
        "--mpi-size",
        type=int,
        default=0,
        metavar="PX",
        help="long side of the MPIs (default 0: the photos' resolution; the recommender uses 640)",
    )
    ap.add_argument(
        "--pose-noise",
        type=parse_noise,
        default=None,
        metavar="C,R",
        help="perturb the basis poses: centres by C x the mean camera spacing, rotations by R degrees",
    )
    ap.add_argument(
        "--compare-size",
        type=int,
        default=0,
        metavar="PX",
        help="also render the held-out views with a long side of PX and compare them with the photos resized to "
        "that size (INTER_AREA): the quality at the size a job uses, e.g. 640 for the recommender's report image",
    )
    ap.add_argument(
        "--no-photo-detail",
        action="store_true",
        help="render views larger than the MPIs by warping the planes as they are (no upsampling first, no residual)",
    )
    ap.add_argument(
        "--no-residual",
        action="store_true",
        help="views larger than the MPIs: upsample the planes first, without the photos' residual (an ablation)",
    )
    ap.add_argument("--noise-seed", type=int, default=0, help="seed of --pose-noise (default 0)")
    ap.add_argument(
        "--refine",
        action="store_true",
        help="refine the (noisy) basis poses as `vantage poses --scene --refine` does before the build",
    )
    ap.add_argument(
        "--refine-max-size",
        type=int,
        default=1600,
        metavar="PX",
        help="feature-extraction size of --refine (default 1600, as `vantage poses`)",
    )
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    tmp = None
    if args.synthetic:
        from server.pipeline.synthetic import make_scene

        tmp = tempfile.TemporaryDirectory(prefix="vantage-vs-")
        print("making the synthetic scene ...", file=sys.stderr)
        scene = make_scene(tmp.name, seed=args.seed)
        label = f"synthetic seed {args.seed}"
    elif args.scene:
        scene = load_scene(args.scene, args.images)
        label = str(args.scene)
    else:
        ap.error("give --scene DIR or --synthetic")
    basis, held = split(scene, args.every)
    basis, pose_record = noisy_basis(basis, args.pose_noise, args.refine, args.noise_seed, args.refine_max_size)
    overrides = {}
    if args.temperature is not None:
        overrides["temperature"] = args.temperature
    if args.no_hidden:
        overrides["hidden_layers"] = False
    overrides["max_side"] = max(0, int(args.mpi_size))
    params = MPIParams(**overrides)
    print(f"{label}: {len(basis.views)} basis views, {len(held)} held out; building MPIs ...", file=sys.stderr)
    t0, c0 = time.perf_counter(), time.process_time()
    cache = tempfile.TemporaryDirectory(prefix="vantage-vs-cache-")  # fresh: the build is always measured
    mpis = build_mpis(
        basis,
        planes=args.planes,
        neighbors=args.neighbors,
        device=args.device,
        cache_dir=cache.name,
        params=params,
        progress=lambda f: print(f"\r  mpi {100 * f:5.1f}%", end="", file=sys.stderr),
    )
    build_seconds = time.perf_counter() - t0
    build_cpu = time.process_time() - c0
    print(f"\n  built in {build_seconds:.1f} s; rendering ...", file=sys.stderr)
    views = [scene.views[i] for i in held]
    width, height = views[0].camera.width, views[0].camera.height
    Ks = np.stack([v.camera.K for v in views])
    poses = np.stack([np.asarray(v.cam_from_world)[:3] for v in views])
    # (only where a view is larger than its MPIs)
    detail = None if args.no_photo_detail else PhotoDetail(basis, residuals=not args.no_residual)
    render_views(
        mpis,
        Ks[:1],
        poses[:1],
        width,
        height,
        device=args.device,
        num_mpis=args.num_mpis,
        robust_sigma=args.robust_sigma,
    )  # warm-up
    t1, c1 = time.perf_counter(), time.process_time()
    out = render_views(
        mpis,
        Ks,
        poses,
        width,
        height,
        device=args.device,
        num_mpis=args.num_mpis,
        robust_sigma=args.robust_sigma,
        photo_detail=detail,
    )
    render_seconds = (time.perf_counter() - t1) / len(views)
    render_cpu = (time.process_time() - c1) / len(views)
    # candidate-scoring speed: the recommendation renders at ~256 px width (a downsampled MPI level)
    s = 256.0 / width
    K_small = scale_intrinsics(Ks, s)
    reps = 4
    render_views(
        mpis,
        K_small,
        poses,
        256,
        round(height * s),
        device=args.device,
        num_mpis=args.num_mpis,
        robust_sigma=args.robust_sigma,
    )  # levels
    t2, c2 = time.perf_counter(), time.process_time()
    render_views(
        mpis,
        np.tile(K_small, (reps, 1, 1)),
        np.tile(poses, (reps, 1, 1)),
        256,
        round(height * s),
        device=args.device,
        num_mpis=args.num_mpis,
        robust_sigma=args.robust_sigma,
    )
    render_256 = (time.perf_counter() - t2) / (reps * len(views))
    render_256_cpu = (time.process_time() - c2) / (reps * len(views))
    depth = mean_depth(basis)
    basis_images = [basis.load_pinhole_image(i) for i in range(len(basis.views))]
    per_view: list[dict] = []
    base: list[float] = []
    for n, i in enumerate(held):
        name = photo_name(scene, i, Path(label)) if args.scene else scene.views[i].name  # (as the user knows it)
        truth = scene.load_pinhole_image(i)  # renderings are pinhole: compare like with like
        p, s = psnr(out.rgb[n], truth), ssim(out.rgb[n], truth)
        b = baseline_render(basis, basis_images, Ks[n], poses[n], width, height, depth)
        base.append(psnr(b, truth))
        per_view.append(
            {
                "name": name,
                "psnr": round(p, 3),
                "ssim": round(s, 4),
                "baseline_psnr": round(base[-1], 3),
                "coverage": round(float(out.coverage[n].mean()), 4),
            }
        )
        print(f"  {name}: {p:.2f} dB, ssim {s:.3f} (baseline {base[-1]:.2f} dB)", file=sys.stderr)
    compared = compare_at_size(mpis, scene, held, Ks, poses, width, height, args) if args.compare_size else {}
    result = {
        "scene": label,
        **compared,
        "psnr_mean": round(float(np.mean([v["psnr"] for v in per_view])), 3),
        "ssim_mean": round(float(np.mean([v["ssim"] for v in per_view])), 4),
        "per_view": per_view,
        "baseline_psnr_mean": round(float(np.mean(base)), 3),
        "build_seconds": round(build_seconds, 2),
        "render_seconds_per_view": round(render_seconds, 4),
        "render_seconds_per_view_at_256px": round(render_256, 4),
        "render_cpu_seconds_per_view_at_256px": round(render_256_cpu, 4),
        "build_cpu_seconds": round(build_cpu, 2),
        "render_cpu_seconds_per_view": round(render_cpu, 4),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "width": width,
        "height": height,
        "planes": args.planes,
        "neighbors": args.neighbors,
        "num_mpis": args.num_mpis,
        "robust_sigma": args.robust_sigma,
        "photo_detail": detail is not None and detail.applies(mpis.size(0)[0], width),
        "photo_residual": detail is not None and detail.residuals and detail.applies(mpis.size(0)[0], width),
        "basis_views": len(basis.views),
        "device": str(resolve_device(args.device)),  # what ran: cpu, or cuda when there is one (or asked for)
        "mpi_size": list(mpis.size(0)),
        "cache_mb": round(sum(p.stat().st_size for p in Path(cache.name).rglob("*") if p.is_file()) / 2**20, 1),
        "torch_threads": torch.get_num_threads(),
    } | pose_record
    print(json.dumps(result))
    del mpis, out
    cache.cleanup()
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
