"""Test-only camera for the phone client's end-to-end test: renders the project's synthetic scene for a WebXR pose.

Reads one JSON request per line on stdin and answers one JSON line on stdout:
  {"op": "render", "world_from_cam": [16], "projection": [16], "width": w, "height": h} -> {"jpeg": base64}
  {"op": "cam_from_world", "world_from_cam": [16]} -> {"cam_from_world": 3x4 (OpenCV, AR world)}
  {"op": "K", "projection": [16], "width": w, "height": h} -> {"K": 3x3}
  {"op": "compare", "jpeg": base64, "world_from_cam", "projection", "width", "height"} -> {"psnr": dB against a fresh
  render}
The phone's AR world is y-up (OpenGL); the synthetic world is OpenCV-like (y down, z forward), so the two differ by
SYN_FROM_AR = diag(1, -1, -1): a phone that starts at the AR origin looking down -z sees the synthetic scene from its
origin looking down +z, as the synthetic basis cameras do. Poses are converted with guidance.frames, the project's one
conversion.
"""

from __future__ import annotations

import argparse
import base64
import json
import sys

import cv2
import numpy as np

from guidance.frames import K_from_projection, cam_from_world_from_webxr
from server.pipeline.synthetic import make_world

SYN_FROM_AR = np.diag([1.0, -1.0, -1.0])


def cam_from_synthetic(world_from_cam16) -> np.ndarray:
    """cam_from_world (OpenCV) in the synthetic world for a phone pose in the AR world."""
    cam_from_ar = np.asarray(cam_from_world_from_webxr(world_from_cam16), dtype=np.float64)[:3]
    out = cam_from_ar.copy()
    out[:, :3] = cam_from_ar[:, :3] @ SYN_FROM_AR.T  # x_cam = R x_ar + t = R S^T x_syn + t
    return out


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quality", type=int, default=92)
    args = parser.parse_args()
    world = make_world(args.seed)
    print(json.dumps({"ready": True, "subject_world_syn": [float(v) for v in world.subject_point]}), flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        req = json.loads(line)
        try:
            op = req.get("op")
            if op == "render":
                w, h = int(req["width"]), int(req["height"])
                K = np.asarray(K_from_projection(req["projection"], w, h), dtype=np.float64)
                rgb, _ = world.render(K, cam_from_synthetic(req["world_from_cam"]), w, h)
                ok, buf = cv2.imencode(
                    ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, args.quality]
                )
                out = {"jpeg": base64.b64encode(buf.tobytes()).decode("ascii")}
            elif op == "compare":
                w, h = int(req["width"]), int(req["height"])
                K = np.asarray(K_from_projection(req["projection"], w, h), dtype=np.float64)
                rgb, _ = world.render(K, cam_from_synthetic(req["world_from_cam"]), w, h)
                data = np.frombuffer(base64.b64decode(req["jpeg"]), dtype=np.uint8)
                got = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                mse = (
                    float(np.mean((got.astype(np.float64) - rgb.astype(np.float64)) ** 2))
                    if got.shape == rgb.shape
                    else float("inf")
                )
                out = {"psnr": 99.0 if mse == 0 else (10 * np.log10(255.0**2 / mse) if np.isfinite(mse) else 0.0)}
            elif op == "cam_from_world":
                out = {"cam_from_world": np.asarray(cam_from_world_from_webxr(req["world_from_cam"]))[:3].tolist()}
            elif op == "K":
                out = {"K": np.asarray(K_from_projection(req["projection"], req["width"], req["height"])).tolist()}
            else:
                out = {"error": f"unknown op {op!r}"}
        except Exception as exc:  # report to the test instead of dying silently
            out = {"error": f"{type(exc).__name__}: {exc}"}
        out["id"] = req.get("id")
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
