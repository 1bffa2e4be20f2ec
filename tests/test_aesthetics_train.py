"""The training script runs end to end on a few self-made images: train a couple of steps, export ONNX, load it with
onnxruntime and through the plug-in contract, and torch and onnxruntime agree to 1e-4. CI never trains for real."""

import csv

import cv2
import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
import onnxruntime as ort  # noqa: E402

from models.aesthetic_net import AestheticNet  # noqa: E402
from models.train_aesthetic import main as train_main  # noqa: E402
from server.pipeline.aesthetics import load_scorer  # noqa: E402


def _make_para_like(root, n=40, sessions=8, seed=0):
    """A PARA-shaped folder: images/<session>/<name>.jpg + labels.csv; brighter, more contrasted images score higher."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        session = f"session{i % sessions}"
        (root / "images" / session).mkdir(parents=True, exist_ok=True)
        level = rng.uniform(0.2, 1.0)
        img = (rng.uniform(0, 255, (20, 20, 3)) * level).astype(np.uint8)
        img = cv2.resize(img, (160, 160), interpolation=cv2.INTER_CUBIC)
        name = f"images/{session}/img{i}.jpg"
        cv2.imwrite(str(root / name), img)
        rows.append((name, 1 + 4 * level, 1 + 4 * level * 0.9))
    with open(root / "labels.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "aesthetic_mean", "quality_mean"])
        w.writerows(rows)


def test_train_export_and_onnxruntime_agree(tmp_path):
    data, work = tmp_path / "para", tmp_path / "run"
    _make_para_like(data)
    out = tmp_path / "tiny.onnx"
    rc = train_main(
        [
            "--data",
            str(data),
            "--workdir",
            str(work),
            "--out",
            str(out),
            "--size",
            "64",
            "--batch",
            "8",
            "--epochs",
            "1",
            "--max-steps",
            "2",
            "--threads",
            "1",
            "--degrade-per-batch",
            "2",
            "--seed",
            "0",
        ]
    )
    assert rc == 0 and out.exists() and (work / "last.pt").exists()
    assert out.stat().st_size < 25 * 2**20

    model = AestheticNet().eval()
    model.load_state_dict(torch.load(work / "ema_epoch1.pt"))
    x = torch.from_numpy(np.random.default_rng(1).normal(0, 1, (3, 3, 64, 64)).astype(np.float32))
    with torch.no_grad():
        ref = model(x).numpy()
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"image": x.numpy()})[0]
    assert got.shape == (3, 2)
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)

    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["vantage.input_size"] == "64,64" and meta["vantage.output_kind"] == "score"
    scorer = load_scorer(out, threads=1)
    assert scorer.input_size == (64, 64)
    [a] = scorer.score([cv2.imread(str(next((data / "images").rglob("*.jpg"))))[..., ::-1].copy()])
    assert 0.0 <= a.overall <= 1.0 and 1 <= a.rating <= 10


def test_resume_continues_from_checkpoint(tmp_path):
    data, work = tmp_path / "para", tmp_path / "run"
    _make_para_like(data, n=24)
    args = [
        "--data",
        str(data),
        "--workdir",
        str(work),
        "--out",
        str(tmp_path / "m.onnx"),
        "--size",
        "64",
        "--batch",
        "8",
        "--epochs",
        "2",
        "--max-steps",
        "1",
        "--threads",
        "1",
        "--degrade-per-batch",
        "0",
    ]
    assert train_main(args) == 0
    first = torch.load(work / "last.pt", weights_only=False)
    assert first["epoch"] == 0
    assert train_main(args[:-6] + ["--threads", "1", "--degrade-per-batch", "0", "--max-steps", "2", "--resume"]) == 0
    second = torch.load(work / "last.pt", weights_only=False)
    assert second["epoch"] == 1 and second["step"] == 2 and len(second["history"]) == 2


def test_ensemble_export_averages_runs(tmp_path):
    from models.ensemble import load_run
    from models.ensemble import main as ensemble_main

    data = tmp_path / "para"
    _make_para_like(data, n=24)
    works = []
    for seed, width in ((0, "1.0"), (1, "0.5")):
        work = tmp_path / f"run{seed}"
        assert (
            train_main(
                [
                    "--data",
                    str(data),
                    "--workdir",
                    str(work),
                    "--out",
                    str(tmp_path / f"m{seed}.onnx"),
                    "--size",
                    "64",
                    "--batch",
                    "8",
                    "--epochs",
                    "1",
                    "--max-steps",
                    "2",
                    "--threads",
                    "1",
                    "--degrade-per-batch",
                    "0",
                    "--width",
                    width,
                    "--seed",
                    str(seed),
                    "--crop-min",
                    "0.8",
                ]
            )
            == 0
        )
        works.append(work)
    out = tmp_path / "ens.onnx"
    assert ensemble_main(["--workdirs", *map(str, works), "--out", str(out), "--flip"]) == 0
    x = torch.from_numpy(np.random.default_rng(2).normal(0, 1, (3, 3, 64, 64)).astype(np.float32))
    with torch.no_grad():
        nets = [load_run(w)[0] for w in works]
        ref = torch.stack([n(v) for n in nets for v in (x, x.flip(3))]).mean(0).numpy()
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(sess.run(None, {"image": x.numpy()})[0], ref, atol=1e-4, rtol=0)
    scorer = load_scorer(out, threads=1)
    assert scorer.input_size == (64, 64) and "ens2f" in scorer.version

    other = tmp_path / "run_other"
    assert (
        train_main(
            [
                "--data",
                str(data),
                "--workdir",
                str(other),
                "--out",
                str(tmp_path / "o.onnx"),
                "--size",
                "48",
                "--batch",
                "8",
                "--epochs",
                "1",
                "--max-steps",
                "1",
                "--threads",
                "1",
                "--degrade-per-batch",
                "0",
            ]
        )
        == 0
    )
    assert ensemble_main(["--workdirs", str(works[0]), str(other), "--out", str(tmp_path / "bad.onnx")]) == 2


def test_random_crops_keep_range_and_size():
    from models.train_aesthetic import random_crops

    src = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (5, 160, 160, 3), dtype=np.uint8))
    out = random_crops(src, 128, 0.8, torch.Generator().manual_seed(0))
    assert out.shape == (5, 3, 128, 128) and float(out.min()) >= 0 and float(out.max()) <= 1
    full = random_crops(src, 160, 1.0, torch.Generator().manual_seed(0))  # crop_min 1: the whole photo, unchanged
    np.testing.assert_allclose(full.numpy(), src.permute(0, 3, 1, 2).float().numpy() / 255.0, atol=1e-4)
