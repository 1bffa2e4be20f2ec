"""Frames chosen from a handheld video (server/pipeline/video.py), on synthetic videos the project writes itself:
blurred frames dropped, order kept, the sweep covered, the cap held, rotation metadata applied, bad files refused."""

import json

import cv2
import numpy as np
import pytest

from server.cli import main
from server.pipeline.synthetic_video import make_handheld_video
from server.pipeline.video import FrameChoiceConfig, choose_frames, probe, relative_sharpness


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return make_handheld_video(tmp_path_factory.mktemp("video") / "sweep.mp4", seed=0, frames=60)


def test_blurred_frames_are_dropped_and_order_kept(video, tmp_path):
    chosen = choose_frames(video.path, tmp_path / "frames")
    frames = [c["frame"] for c in chosen.chosen]
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    assert not set(frames) & set(video.blurred)  # every strongly blurred frame left out ...
    reasons = {d["frame"]: d["reason"] for d in chosen.dropped}
    assert all(reasons[i].startswith("blurred") for i in video.blurred)  # ... and said why
    assert frames[0] <= 2 and frames[-1] >= len(video.cam_from_world) - 3  # the sweep covered end to end
    assert 6 <= len(frames) < len(video.cam_from_world)
    assert sorted(chosen.names) == chosen.names == [f"frame_{i:06d}.jpg" for i in frames]
    first = cv2.imread(str(tmp_path / "frames" / chosen.names[0]))
    assert first.shape == (video.height, video.width, 3)
    record = chosen.record()
    assert len(record["chosen"]) + len(record["dropped"]) == len(video.cam_from_world)
    json.dumps(record)


def test_cap_keeps_an_even_subset(video, tmp_path):
    config = FrameChoiceConfig(max_frames=5, min_displacement=0.005)
    chosen = choose_frames(video.path, tmp_path / "frames", config)
    assert len(chosen.names) == 5
    assert any("over the cap" in d["reason"] for d in chosen.dropped)


def test_relative_sharpness_flags_the_outlier():
    values = np.array([10.0, 11, 9, 3, 10, 12, 11])
    rel = relative_sharpness(values, window=2)
    assert rel[3] < 0.4 and np.all(np.delete(rel, 3) > 0.8)


def test_rotation_metadata_is_applied(tmp_path):
    pytest.importorskip("av", reason="PyAV writes the H.264 file with a rotation tag, as a phone does")
    portrait = make_handheld_video(
        tmp_path / "phone.mp4",
        frames=12,
        width=120,
        height=160,
        codec="h264",
        rotation=90,
        blur_every=0,
        reference_dir=tmp_path / "truth",
    )
    info = probe(portrait.path)
    assert info.rotation_deg in (90.0, 270.0) and info.codec.lower() in ("h264", "avc1")
    assert (info.width, info.height) == (120, 160)  # displayed portrait, though stored landscape
    chosen = choose_frames(portrait.path, tmp_path / "frames", FrameChoiceConfig(min_frames=2))
    got = cv2.imread(str(tmp_path / "frames" / chosen.names[0])).astype(float)
    truth = cv2.imread(str(tmp_path / "truth" / "images" / f"frame_{chosen.chosen[0]['frame']:06d}.png")).astype(float)
    assert got.shape == truth.shape and np.abs(got - truth).mean() < 6  # upright, same picture (codec noise only)


def test_bad_video_is_one_line(tmp_path, capsys):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42 not really a video")
    code = main(["poses", str(bad), "-o", str(tmp_path / "scene")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1 and "Traceback" not in err[0] and "video" in err[0]


def test_webm_is_read(tmp_path):
    """VP8 in WebM (what a browser's MediaRecorder makes), written and read by OpenCV's FFmpeg backend."""
    path = tmp_path / "clip.webm"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP80"), 10, (96, 64))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write VP8")
    rng = np.random.default_rng(0)
    for _ in range(6):
        writer.write(rng.integers(0, 255, (64, 96, 3), dtype=np.uint8))
    writer.release()
    info = probe(path)
    assert (info.width, info.height) == (96, 64) and info.fps > 0
