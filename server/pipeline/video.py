"""Frames of a handheld video chosen for structure from motion: sharp, with parallax between them, in order.

A phone video has 30-60 frames a second; SfM wants 60-80 of them, each sharp, each moved far enough from the last
for parallax but close enough to share most features. Frames are decoded with OpenCV's FFmpeg backend, which applies
the file's rotation metadata (``CAP_PROP_ORIENTATION_AUTO``, on by default in OpenCV 5; the angle is read from
``CAP_PROP_ORIENTATION_META`` and recorded). Two passes: the first measures every analysed frame (sharpness = variance
of the Laplacian on a small grey copy; feature-track displacement by pyramidal Lucas-Kanade from the last kept frame,
its 80th percentile, since a sweep keeps the subject fixated and the tracks near its depth barely move),
the second writes the chosen frames at full resolution. What was chosen and why each other analysed frame was dropped
goes into ``scene.json`` (``"video"``).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from server.errors import VantageError

VIDEO_EXTENSIONS = {".mp4", ".mov", ".webm", ".m4v", ".mkv"}
FRAMES_DIR = "frames"
DISPLACEMENT_PERCENTILE = 80  # of the tracks' displacements since the last kept frame


@dataclass
class FrameChoiceConfig:
    """How frames are chosen. Displacements are fractions of the analysis image's diagonal."""

    max_frames: int = 72  # cap (60-80 suits a 20-30 s sweep)
    min_frames: int = 8  # below this the parallax threshold is lowered (a short or slow clip)
    max_analysed: int = 900  # decode-and-measure at most this many frames (a stride above that)
    analysis_side: int = 480  # longest side of the grey copy that is measured
    blur_window_s: float = 0.5  # neighbours within +-this many seconds set the local sharpness
    min_relative_sharpness: float = 0.6  # a frame this much blurrier than its neighbours' median is dropped
    min_displacement: float = 0.01  # track displacement (80th percentile) since the last kept frame to keep the next
    min_tracked: float = 0.5  # keep a frame before fewer than this fraction of the tracks survive (overlap)
    jpeg_quality: int = 95


@dataclass
class VideoInfo:
    path: str
    fps: float
    frame_count: int
    width: int  # as displayed (after the rotation metadata is applied)
    height: int
    rotation_deg: float  # the file's rotation metadata (OpenCV's CAP_PROP_ORIENTATION_META)
    codec: str


@dataclass
class ChosenFrames:
    """Frames written to ``folder`` (names in video order) and the record for scene.json."""

    folder: Path
    names: list[str]
    info: VideoInfo
    chosen: list[dict] = field(default_factory=list)
    dropped: list[dict] = field(default_factory=list)
    analysis_stride: int = 1
    config: FrameChoiceConfig = field(default_factory=FrameChoiceConfig)

    def record(self) -> dict:
        """The ``"video"`` entry of scene.json."""
        reasons: dict[str, int] = {}
        for d in self.dropped:
            key = d["reason"].split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
        return {
            "file": self.info.path,
            "fps": round(self.info.fps, 3),
            "frame_count": self.info.frame_count,
            "width": self.info.width,
            "height": self.info.height,
            "rotation_deg": self.info.rotation_deg,
            "codec": self.info.codec,
            "analysis_stride": self.analysis_stride,
            "frames_dir": FRAMES_DIR,
            "chosen": self.chosen,
            "dropped": self.dropped,
            "dropped_by_reason": reasons,
            "config": asdict(self.config),
        }


def is_video(path) -> bool:
    p = Path(path)
    return p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS


def _open(path: Path) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise VantageError(
            f"cannot open the video {path} (OpenCV's FFmpeg decoder could not read it); give an "
            f".mp4 / .mov / .webm file, or extract its frames into a folder of photos"
        )
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)  # frames as displayed: the rotation metadata applied
    return cap


def probe(path) -> VideoInfo:
    """Frame rate, frame count, displayed size and rotation metadata of a video."""
    path = Path(path)
    if not path.is_file():
        raise VantageError(f"video {path} does not exist")
    cap = _open(path)
    try:
        ok, frame = cap.read()
        if not ok or frame is None:
            raise VantageError(f"the video {path} has no decodable frame; check that the file is complete")
        fourcc = int(cap.get(cv2.CAP_PROP_FOURCC))
        codec = "".join(chr((fourcc >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00 ") or "?"
        fps = float(cap.get(cv2.CAP_PROP_FPS)) or 30.0
        return VideoInfo(
            str(path),
            fps if np.isfinite(fps) and fps > 0 else 30.0,
            int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
            int(frame.shape[1]),
            int(frame.shape[0]),
            float(cap.get(cv2.CAP_PROP_ORIENTATION_META)),
            codec,
        )
    finally:
        cap.release()


def _grey(frame: np.ndarray, side: int) -> np.ndarray:
    h, w = frame.shape[:2]
    scale = min(1.0, side / max(h, w))
    small = (
        cv2.resize(frame, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA) if scale < 1 else frame
    )
    return cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)


def sharpness(grey: np.ndarray) -> float:
    """Variance of the Laplacian: falls as motion blur smears edges."""
    return float(cv2.Laplacian(grey, cv2.CV_32F).var())


def relative_sharpness(values: np.ndarray, window: int) -> np.ndarray:
    """Each frame's sharpness over the median of its neighbours' within +-``window`` frames: scene content changes
    the absolute value, a blurred frame stands out against its neighbours."""
    values = np.asarray(values, dtype=np.float64)
    out = np.ones_like(values)
    for i in range(len(values)):
        lo, hi = max(0, i - window), min(len(values), i + window + 1)
        local = np.median(values[lo:hi])
        out[i] = values[i] / local if local > 0 else 1.0
    return out


def _measure(path: Path, config: FrameChoiceConfig, info: VideoInfo):
    """Decode the analysed frames (every ``stride``-th): grey copies and sharpness."""
    stride = max(1, int(np.ceil(max(info.frame_count, 1) / config.max_analysed)))
    cap = _open(path)
    greys, indices, index = [], [], 0
    try:
        while True:
            if index % stride:
                if not cap.grab():
                    break
            else:
                ok, frame = cap.read()
                if not ok or frame is None:
                    break
                greys.append(_grey(frame, config.analysis_side))
                indices.append(index)
            index += 1
    finally:
        cap.release()
    return greys, indices, stride


def _select(greys: list[np.ndarray], rel_sharp: np.ndarray, config: FrameChoiceConfig, min_displacement: float):
    """Greedy choice in video order: track corners from the last kept frame through every analysed frame; keep the
    next sharp frame once the median displacement reaches ``min_displacement`` (parallax) or before too few tracks
    survive (overlap). Returns kept positions and {position: reason} for the others."""
    diag = float(np.hypot(*greys[0].shape))
    sharp = rel_sharp >= config.min_relative_sharpness
    first = int(np.argmax(sharp)) if sharp.any() else 0
    kept, reasons = [first], {i: "before the first sharp frame" for i in range(first)}
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))

    def corners(g):
        p = cv2.goodFeaturesToTrack(g, maxCorners=300, qualityLevel=0.01, minDistance=8)
        return p.reshape(-1, 2) if p is not None else np.zeros((0, 2), np.float32)

    origin = corners(greys[first])
    current = origin.copy()
    n0 = max(len(origin), 1)
    for i in range(first + 1, len(greys)):
        if len(current):
            nxt, status, _ = cv2.calcOpticalFlowPyrLK(greys[i - 1], greys[i], current.astype(np.float32), None, **lk)  # type: ignore[call-overload]  # (None: no guess)
            good = status.reshape(-1).astype(bool)
            origin, current = origin[good], nxt.reshape(-1, 2)[good]
        # a high percentile, not the median: a hand-held sweep keeps the subject fixated, so the tracks near its
        # depth barely move while the parallax shows in front of and behind it
        moved = (
            float(np.percentile(np.linalg.norm(current - origin, axis=1), DISPLACEMENT_PERCENTILE)) / diag
            if len(current)
            else 1.0
        )
        tracked = len(current) / n0
        if not sharp[i]:
            reasons[i] = f"blurred (sharpness {rel_sharp[i]:.2f} of its neighbours')"
            continue
        if moved >= min_displacement or tracked < config.min_tracked or i == len(greys) - 1:
            kept.append(i)
            origin = corners(greys[i])
            current, n0 = origin.copy(), max(len(origin), 1)
        else:
            reasons[i] = (
                f"too little parallax since the last kept frame (tracks moved {100 * moved:.1f}% of the diagonal)"
            )
    return kept, reasons


def choose_frames(video, out_folder, config: FrameChoiceConfig | None = None) -> ChosenFrames:
    """Choose frames of ``video`` for SfM and write them (full resolution, JPEG) into ``out_folder`` as
    ``frame_NNNNNN.jpg`` (the video's frame number, so names sort in video order)."""
    config = config or FrameChoiceConfig()
    path = Path(video)
    info = probe(path)
    greys, indices, stride = _measure(path, config, info)
    if len(greys) < 3:
        raise VantageError(f"the video {path} has only {len(greys)} decodable frame(s); at least 3 are needed")
    info.frame_count = max(info.frame_count, indices[-1] + 1)
    values = np.array([sharpness(g) for g in greys])
    window = max(1, round(config.blur_window_s * info.fps / stride))
    rel = relative_sharpness(values, window)
    threshold = config.min_displacement
    kept, reasons = _select(greys, rel, config, threshold)
    while len(kept) < config.min_frames and threshold > 0.004:  # a slow or short clip: accept smaller steps
        threshold /= 2
        kept, reasons = _select(greys, rel, config, threshold)
    if len(kept) > config.max_frames:  # over the cap: an even subset of the kept ones, ends included
        pick = set(np.round(np.linspace(0, len(kept) - 1, config.max_frames)).astype(int).tolist())
        for k, pos in enumerate(kept):
            if k not in pick:
                reasons[pos] = f"over the cap of {config.max_frames} frames"
        kept = [pos for k, pos in enumerate(kept) if k in pick]
    folder = Path(out_folder)
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("frame_*.jpg"):
        old.unlink()
    wanted = {indices[pos]: pos for pos in kept}
    names, chosen = [], []
    cap = _open(path)
    try:
        index = 0
        while wanted and index <= max(wanted):
            if index in wanted:
                ok, frame = cap.read()
                if not ok or frame is None:
                    break
                name = f"frame_{index:06d}.jpg"
                cv2.imwrite(str(folder / name), frame, [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
                pos = wanted[index]
                names.append(name)
                chosen.append(
                    {
                        "name": f"{FRAMES_DIR}/{name}",
                        "frame": index,
                        "time_s": round(index / info.fps, 3),
                        "sharpness_rel": round(float(rel[pos]), 3),
                    }
                )
            elif not cap.grab():
                break
            index += 1
    finally:
        cap.release()
    dropped = [
        {"frame": indices[pos], "time_s": round(indices[pos] / info.fps, 3), "reason": reason}
        for pos, reason in sorted(reasons.items())
    ]
    info.path = os.path.abspath(path)
    return ChosenFrames(folder, names, info, chosen, dropped, stride, config)


# ---------------------------------------------------------------- an uploaded file, checked before it is kept


def check_upload(path, min_frames: int) -> dict:
    """What the server records of an uploaded video, or why it cannot be used: ``{"ok": True, ...probe fields,
    "duration_s", "frames_checked"}`` or ``{"ok": False, "problem": "undecodable" | "too_short", "frames": n}``.

    Cheap on purpose (the upload request waits for it): the container's frame count and the first ``min_frames``
    frames decoded, not the whole clip. Run in a child process by the server (``python -m server.pipeline.video
    check FILE MIN_FRAMES``), so a decoder crash or hang on a hostile file costs that child, not the server."""
    try:
        info = probe(path)
    except VantageError:
        return {"ok": False, "problem": "undecodable", "frames": 0}
    cap = _open(Path(path))
    decoded = 0
    try:
        while decoded < min_frames and cap.grab():
            decoded += 1
    finally:
        cap.release()
    frames = info.frame_count if info.frame_count > 0 else decoded
    if decoded < min_frames or frames < min_frames:
        return {"ok": False, "problem": "too_short", "frames": min(decoded, frames)}
    return {
        "ok": True,
        "width": info.width,
        "height": info.height,
        "fps": round(info.fps, 3),
        "frame_count": frames,
        "duration_s": round(frames / info.fps, 3),
        "rotation_deg": info.rotation_deg,
        "codec": info.codec,
    }


def _main(argv: list[str]) -> int:
    import json
    import sys

    if len(argv) != 3 or argv[0] != "check":
        print("usage: python -m server.pipeline.video check FILE MIN_FRAMES", file=sys.stderr)
        return 2
    try:
        os.nice(10)  # below the request threads: decoding must not slow the phones' guidance
    except OSError:
        pass
    print(json.dumps(check_upload(argv[1], int(argv[2]))), flush=True)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(_main(sys.argv[1:]))
