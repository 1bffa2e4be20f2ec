"""Benchmark of relocalization (server/pipeline/locate.py): how well a photo is placed in a scene built so far.

    python -m benchmarks.relocalize --scene ../shared/data/scenes/flower --images images_8
    python -m benchmarks.relocalize --synthetic

Real capture (LLFF protocol): the map is built from the training views (every 8th image held out) with their
reference poses; each held-out photo is localized against it, and each training photo leave-one-out (its own
features and every point it helped triangulate left out). ``--synthetic`` adds the phone-scale case: a synthetic
capture of basis views at the phone's resolution, and query photos 0.5-1 m outside the grid, 10-20 degrees off the
subject, 30 % brighter or darker. Prints one JSON object: success_rate, rot_err_deg_median, center_err_median (scene
units; ``center_err_rel_depth_median`` as a fraction of the median scene depth; metres for the synthetic case),
seconds_per_photo (wall, localization only), build_seconds, and the load average (the machine may be shared).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _errors(est: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    from server.pipeline.geometry import camera_center, rotation_error_deg

    rot = float(rotation_error_deg(est[:3, :3], ref[:3, :3]))
    return rot, float(np.linalg.norm(camera_center(est[:3]) - camera_center(ref[:3])))


def _median_depth(world_map) -> float:
    depths = []
    for i, v in enumerate(world_map.views):
        _, xyz = world_map.view_points(i)
        if len(xyz):
            depths.append(xyz @ v.cam_from_world[:3, :3].T[:, 2] + v.cam_from_world[2, 3])
    return float(np.median(np.concatenate(depths))) if depths else float("nan")


def _summary(rows: list[dict], seconds: list[float]) -> dict:
    ok = [r for r in rows if r["success"]]
    out = {"photos": len(rows), "success_rate": round(len(ok) / max(1, len(rows)), 4),
           "seconds_per_photo": round(float(np.mean(seconds)), 3) if seconds else None}
    if ok:
        rot = np.array([r["rot_err_deg"] for r in ok])
        ctr = np.array([r["center_err"] for r in ok])
        out.update(rot_err_deg_median=round(float(np.median(rot)), 4), rot_err_deg_max=round(float(rot.max()), 4),
                   center_err_median=round(float(np.median(ctr)), 5), center_err_max=round(float(ctr.max()), 5),
                   inliers_median=int(np.median([r["inliers"] for r in ok])))
    return out


def run_capture(scene_path: str, images: str | None) -> dict:
    """Held-out and leave-one-out localization on a real capture with reference poses."""
    from server.pipeline.importers import read_capture
    from server.pipeline.locate import build_map, extract, localize

    scene = read_capture(scene_path, images=images)
    n = len(scene.views)
    held = [i for i in range(n) if i % 8 == 0]
    train = [i for i in range(n) if i % 8 != 0]
    imgs = {i: scene.load_image(i) for i in range(n)}
    t0 = time.perf_counter()
    feats = {i: extract(imgs[i]) for i in range(n)}
    world_map = build_map([scene.views[i].name for i in train], [imgs[i] for i in train],
                          [scene.views[i].camera.K for i in train], [scene.views[i].cam_from_world for i in train],
                          features=[feats[i] for i in train])
    build_s = time.perf_counter() - t0
    depth = _median_depth(world_map)
    rows, seconds = [], []
    for kind, queries in (("held_out", held), ("leave_one_out", train)):
        for i in queries:
            exclude = train.index(i) if kind == "leave_one_out" else None
            world_map.index(exclude)  # the map without this view: built before the clock starts, as a server's is
            t = time.perf_counter()
            loc = localize(world_map, imgs[i], scene.views[i].camera.K, exclude=exclude)
            seconds.append(time.perf_counter() - t)
            world_map._indexes.pop(exclude, None) if exclude is not None else None
            row = {"kind": kind, "name": scene.views[i].name, "success": loc.success, "inliers": loc.inliers}
            if loc.success:
                row["rot_err_deg"], row["center_err"] = _errors(loc.cam_from_world, np.asarray(scene.views[i].cam_from_world))
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    out = _summary(rows, seconds)
    out.update(scene=str(scene_path), images=images, basis_views=len(train), map_observations=world_map.points,
               build_seconds=round(build_s, 2), median_scene_depth=round(depth, 4),
               held_out=_summary([r for r in rows if r["kind"] == "held_out"], []),
               leave_one_out=_summary([r for r in rows if r["kind"] == "leave_one_out"], []))
    if "center_err_median" in out:
        out["center_err_rel_depth_median"] = round(out["center_err_median"] / depth, 5)
    # (seconds_per_photo includes the query's own feature extraction; build_seconds is the once-per-scene cost)
    return out


def _rotate_y(R: np.ndarray, degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ R


def synthetic_queries(world, rng: np.random.Generator, n: int, grid_half: tuple[float, float]) -> list[np.ndarray]:
    """Query poses 0.5-1 m outside the capture grid (sideways, up or back), turned 10-20 degrees off the subject."""
    from server.pipeline.geometry import look_at

    poses = []
    for k in range(n):
        direction = rng.uniform(0, 2 * math.pi)
        out = rng.uniform(0.5, 1.0)
        # a point on the grid's edge in that direction, then 0.5-1 m further out (x, y) and up to 0.5 m back (z)
        edge = np.array([grid_half[0] * math.cos(direction), grid_half[1] * math.sin(direction), 0.0])
        step = np.array([math.cos(direction), 0.4 * math.sin(direction), -rng.uniform(0.0, 0.5)])
        centre = edge + out * step / np.linalg.norm(step)
        m = look_at(centre, world.subject_point)
        off = rng.uniform(10, 20) * (1 if k % 2 else -1)
        R = _rotate_y(np.eye(3), off) @ m[:3, :3]  # turned about the camera's own vertical axis
        poses.append(np.hstack([R, (-R @ centre)[:, None]]))
    return poses


def run_synthetic(n_views: int = 24, n_queries: int = 20, width: int = 1280, height: int = 960, seed: int = 0) -> dict:
    """Phone-scale: a synthetic capture of ``n_views`` basis views at the phone's resolution, queries off the grid."""
    from server.pipeline.locate import build_map, extract, localize
    from server.pipeline.synthetic import basis_poses, default_K, make_world

    world = make_world(seed)
    K = default_K(width, height)
    side = 0.8
    poses = basis_poses(world, n_views, side)
    images = [world.render(K, m, width, height, supersample=2)[0] for m in poses]
    t0 = time.perf_counter()
    feats = [extract(img) for img in images]
    world_map = build_map([f"view{i:03d}" for i in range(n_views)], images, [K] * n_views, poses, features=feats)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(seed + 1)
    rows, seconds = [], []
    for k, ref in enumerate(synthetic_queries(world, rng, n_queries, (side / 2, side * 0.75 / 2))):
        img = world.render(K, ref, width, height, supersample=2)[0].astype(np.float32)
        gain = 1.3 if k % 2 == 0 else 0.7  # brightness 30 % up or down
        img = np.clip(img * gain, 0, 255).astype(np.uint8)
        t = time.perf_counter()
        loc = localize(world_map, img, K)
        seconds.append(time.perf_counter() - t)
        row = {"kind": "synthetic", "query": k, "brightness": gain, "success": loc.success, "inliers": loc.inliers,
               "matches": loc.matches}
        if loc.success:
            row["rot_err_deg"], row["center_err"] = _errors(loc.cam_from_world, ref)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    out = _summary(rows, seconds)
    out.update(basis_views=n_views, width=width, height=height, map_observations=world_map.points,
               build_seconds=round(build_s, 2), units="metres")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", help="a capture with reference poses (LLFF folder, COLMAP model, scene.json)")
    parser.add_argument("--images", default=None, help="image folder inside the capture (e.g. images_8)")
    parser.add_argument("--synthetic", action="store_true", help="add the phone-scale synthetic case")
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--queries", type=int, default=20)
    args = parser.parse_args(argv)
    if not args.scene and not args.synthetic:
        parser.error("give --scene PATH and/or --synthetic")
    out: dict = {"benchmark": "relocalize"}
    if args.scene:
        if not Path(args.scene).exists():
            print(f"relocalize: {args.scene} does not exist", file=sys.stderr)
            return 2
        out["capture"] = run_capture(args.scene, args.images)
        for key in ("success_rate", "rot_err_deg_median", "center_err_median", "center_err_rel_depth_median",
                    "seconds_per_photo"):
            out[key] = out["capture"].get(key)
    if args.synthetic:
        out["synthetic"] = run_synthetic(args.views, args.queries)
    out["load_average"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
