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
    rc = train_main([
        "--data", str(data), "--workdir", str(work), "--out", str(out), "--size", "64", "--batch", "8",
        "--epochs", "1", "--max-steps", "2", "--threads", "1", "--degrade-per-batch", "2", "--seed", "0",
    ])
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
    args = ["--data", str(data), "--workdir", str(work), "--out", str(tmp_path / "m.onnx"), "--size", "64",
            "--batch", "8", "--epochs", "2", "--max-steps", "1", "--threads", "1", "--degrade-per-batch", "0"]
    assert train_main(args) == 0
    first = torch.load(work / "last.pt", weights_only=False)
    assert first["epoch"] == 0
    assert train_main(args[:-6] + ["--threads", "1", "--degrade-per-batch", "0", "--max-steps", "2", "--resume"]) == 0
    second = torch.load(work / "last.pt", weights_only=False)
    assert second["epoch"] == 1 and second["step"] == 2 and len(second["history"]) == 2
