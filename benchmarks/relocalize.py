"""Benchmark of relocalization (server/pipeline/locate.py): how well a photo is placed in a scene built so far.

    python -m benchmarks.relocalize --scene ../shared/data/scenes/flower --images images_8
    python -m benchmarks.relocalize --synthetic
    python -m benchmarks.relocalize --server      # through `vantage serve` while a job runs and 10 phones guide

Real capture (LLFF protocol): the map is built from the training views (every 8th image held out) with their
reference poses; each held-out photo is localized against it, and each training photo leave-one-out (its own
features and every point it helped triangulate left out). ``--synthetic`` adds the phone-scale case: a synthetic
capture of basis views at the phone's resolution, and query photos 0.5-1 m outside the grid, 10-20 degrees off the
subject, 30 % brighter or darker. Prints one JSON object: success_rate, rot_err_deg_median, center_err_median (scene
units; ``center_err_rel_depth_median`` as a fraction of the median scene depth; metres for the synthetic case),
seconds_per_photo (wall, localization only), build_seconds, error_over_predicted_median / _p90 (each centre error over
the photo's own predicted uncertainty, ``centre_std_m``: about 1 means the uncertainty is honest), and the load average.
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
    out = {
        "photos": len(rows),
        "success_rate": round(len(ok) / max(1, len(rows)), 4),
        "seconds_per_photo": round(float(np.mean(seconds)), 3) if seconds else None,
    }
    if ok:
        rot = np.array([r["rot_err_deg"] for r in ok])
        ctr = np.array([r["center_err"] for r in ok])
        out.update(
            rot_err_deg_median=round(float(np.median(rot)), 4),
            rot_err_deg_max=round(float(rot.max()), 4),
            center_err_median=round(float(np.median(ctr)), 5),
            center_err_max=round(float(ctr.max()), 5),
            inliers_median=int(np.median([r["inliers"] for r in ok])),
        )
        # how well each photo's own uncertainty (centre_std_m) predicts its error: error / predicted, median and 90 %
        ratio = np.array([r["center_err"] / r["centre_std"] for r in ok if r.get("centre_std")])
        if len(ratio):
            out.update(
                error_over_predicted_median=round(float(np.median(ratio)), 3),
                error_over_predicted_p90=round(float(np.percentile(ratio, 90)), 3),
            )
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
    world_map = build_map(
        [scene.views[i].name for i in train],
        [imgs[i] for i in train],
        [scene.views[i].camera.K for i in train],
        [scene.views[i].cam_from_world for i in train],
        features=[feats[i] for i in train],
    )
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
            if loc.success and loc.cam_from_world is not None:
                row["rot_err_deg"], row["center_err"] = _errors(
                    loc.cam_from_world, np.asarray(scene.views[i].cam_from_world)
                )
                row["centre_std"] = loc.centre_std_m
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    out = _summary(rows, seconds)
    out.update(
        scene=str(scene_path),
        images=images,
        basis_views=len(train),
        map_observations=world_map.points,
        build_seconds=round(build_s, 2),
        median_scene_depth=round(depth, 4),
        held_out=_summary([r for r in rows if r["kind"] == "held_out"], []),
        leave_one_out=_summary([r for r in rows if r["kind"] == "leave_one_out"], []),
    )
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
        row = {
            "kind": "synthetic",
            "query": k,
            "brightness": gain,
            "success": loc.success,
            "inliers": loc.inliers,
            "matches": loc.matches,
        }
        if loc.success and loc.cam_from_world is not None:
            row["rot_err_deg"], row["center_err"] = _errors(loc.cam_from_world, ref)
            row["centre_std"] = loc.centre_std_m
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    out = _summary(rows, seconds)
    out.update(
        basis_views=n_views,
        width=width,
        height=height,
        map_observations=world_map.points,
        build_seconds=round(build_s, 2),
        units="metres",
    )
    return out


def run_server(phones: int = 10, hz: float = 30.0, seconds: float = 15.0, sessions: int = 3) -> dict:
    """Relocalization through the real server while a recommendation job runs and ``phones`` phones stream
    guidance: seconds per relocalization photo (target <= 3 s) and the guidance p99 meanwhile (server_load's target)."""
    import asyncio
    import signal
    import threading

    import cv2

    from benchmarks.server_load import Http, phone, start_server
    from guidance.frames import column_major_from_matrix, matrix_from_column_major
    from server.app.simphone import phone_meta, synthetic_uploads
    from server.pipeline.synthetic import basis_poses, default_K, make_world

    w, h = 240, 180
    with tempfile.TemporaryDirectory(prefix="vantage-reloc-") as tmp_name:
        tmp = Path(tmp_name)
        proc, base, lines = start_server(tmp / "data", True, [])
        try:
            http = Http(base, None)
            host, port = "127.0.0.1", int(base.rsplit(":", 1)[1])
            _, js = http.call("POST", "/api/v1/sessions", {})
            for image, meta in synthetic_uploads(tmp / "synthetic", n_views=12, width=w, height=h):
                assert http.upload(js["id"], js["token"], image, meta)[0] == 201
            guiding = []
            for _ in range(phones):
                _, ps = http.call("POST", "/api/v1/sessions", {})
                guiding.append((ps["id"], ps["token"], ps["plan"]["cells"][0]["ar_world_from_cam"]))
            status, r = http.call("POST", f"/api/v1/sessions/{js['id']}/recommendation", {}, js["token"])
            assert status == 202, r
            time.sleep(8)  # into the job's heavy stages
            world, K = make_world(0), default_K(w, h)
            queries = basis_poses(world, 4, side_m=0.3, capture_center=(0.15, 0.05, -0.2))
            rows, stop = [], threading.Event()

            def relocalize():
                for k in range(sessions):
                    if stop.is_set():
                        return
                    a = math.radians(10 + 4 * k)
                    T = np.eye(4)  # scene_from_ar of this AR session: a turn about the vertical and a shift
                    T[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
                    T[:3, 3] = [0.6, 0.0, 0.3 + 0.1 * k]
                    ar = f"later-{k}"
                    http.call("POST", f"/api/v1/sessions/{js['id']}/ar-sessions", {"ar_session": ar}, js["token"])
                    time.sleep(1.0)
                    for q in queries[:3]:
                        rgb = world.render(K, q, w, h, supersample=2)[0]
                        meta = phone_meta(q, K, w, h)
                        meta["world_from_cam"] = column_major_from_matrix(
                            np.linalg.inv(T) @ matrix_from_column_major(meta["world_from_cam"])
                        )
                        meta["ar_session"] = ar
                        jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
                        boundary = "relocb0undary"
                        body = b"".join(
                            [
                                f"--{boundary}\r\nContent-Disposition: form-data; "
                                f'name="meta"\r\n\r\n{json.dumps(meta)}\r\n'.encode(),
                                f'--{boundary}\r\nContent-Disposition: form-data; name="image"; '
                                'filename="r.jpg"\r\n'
                                f"Content-Type: image/jpeg\r\n\r\n".encode()
                                + jpeg
                                + b"\r\n",
                                f"--{boundary}--\r\n".encode(),
                            ]
                        )
                        t0 = time.perf_counter()
                        status, doc = http.call(
                            "POST",
                            f"/api/v1/sessions/{js['id']}/ar-sessions/{ar}/photos",
                            body,
                            js["token"],
                            f"multipart/form-data; boundary={boundary}",
                        )
                        row = {
                            "ar_session": ar,
                            "status": status,
                            "seconds": round(time.perf_counter() - t0, 3),
                            "success": bool(doc and doc.get("photo", {}).get("success")),
                            "registered": bool(doc and doc.get("registered")),
                        }
                        if row["registered"]:
                            est = np.asarray(doc["scene_from_ar"])
                            row["centre_err_m"] = round(float(np.linalg.norm(est[:3, 3] - T[:3, 3])), 4)
                        rows.append(row)
                        print(json.dumps(row), file=sys.stderr)
                        if row["registered"]:
                            break

            def guide(latencies, errors):
                async def run_all():
                    start_at = time.perf_counter() + 0.5
                    await asyncio.gather(
                        *[
                            phone(i, host, port, None, sid, tok, cell, hz, seconds, start_at, latencies, errors, [])
                            for i, (sid, tok, cell) in enumerate(guiding)
                        ]
                    )

                asyncio.run(run_all())

            base_lat: list[float] = []
            base_err: list[float] = []
            guide(base_lat, base_err)  # the same job, no relocalization: the paired baseline on this (shared) machine
            latencies: list[float] = []
            errors: list[float] = []
            worker = threading.Thread(target=relocalize, daemon=True)
            worker.start()
            guide(latencies, errors)
            worker.join(120)
            stop.set()
            _, job = http.call("GET", f"/api/v1/sessions/{js['id']}/jobs/{r['job_id']}", None, js["token"])
            lat = np.asarray(latencies) if latencies else np.asarray([float("nan")])
            secs = [x["seconds"] for x in rows]
            return {
                "relocalization_photos": len(rows),
                "registered_sessions": sum(x["registered"] for x in rows),
                "seconds_per_photo_max": max(secs) if secs else None,
                "seconds_per_photo_median": float(np.median(secs)) if secs else None,
                "centre_err_m_max": max((x.get("centre_err_m", 0) for x in rows), default=None),
                "guidance_p50_ms": round(float(np.percentile(lat, 50)), 2),
                "guidance_p99_ms": round(float(np.percentile(lat, 99)), 2),
                "guidance_errors": len(errors),
                "guidance_requests": len(latencies),
                "phones": phones,
                "hz": hz,
                "baseline_guidance_p99_ms": round(float(np.percentile(base_lat, 99)), 2) if base_lat else None,
                "baseline_guidance_p50_ms": round(float(np.percentile(base_lat, 50)), 2) if base_lat else None,
                "job_state_at_end": job.get("state"),
                "job_stage_at_end": job.get("stage"),
                "photo_size": [w, h],
            }
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(20)
            except Exception:
                proc.kill()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", help="a capture with reference poses (LLFF folder, COLMAP model, scene.json)")
    parser.add_argument("--images", default=None, help="image folder inside the capture (e.g. images_8)")
    parser.add_argument("--synthetic", action="store_true", help="add the phone-scale synthetic case")
    parser.add_argument(
        "--server",
        action="store_true",
        help="relocalize through a real server while a recommendation job runs and phones stream guidance",
    )
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--queries", type=int, default=20)
    args = parser.parse_args(argv)
    if not args.scene and not args.synthetic and not args.server:
        parser.error("give --scene PATH, --synthetic and/or --server")
    out: dict = {"benchmark": "relocalize"}
    if args.scene:
        if not Path(args.scene).exists():
            print(f"relocalize: {args.scene} does not exist", file=sys.stderr)
            return 2
        out["capture"] = run_capture(args.scene, args.images)
        for key in (
            "success_rate",
            "rot_err_deg_median",
            "center_err_median",
            "center_err_rel_depth_median",
            "seconds_per_photo",
        ):
            out[key] = out["capture"].get(key)
    if args.synthetic:
        out["synthetic"] = run_synthetic(args.views, args.queries)
    if args.server:
        out["server"] = run_server()
    out["load_average"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
