"""The plug-in contract: real ONNX models built here with onnx.helper, run with onnxruntime; misfits raise
VantageError."""

import subprocess
import sys

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper  # noqa: E402

from server.cli import main as cli_main  # noqa: E402
from server.errors import VantageError  # noqa: E402
from server.pipeline.aesthetics import ModelContractError, load_scorer  # noqa: E402

GOOD_META = {
    "vantage.input_size": "32,32",
    "vantage.color_order": "RGB",
    "vantage.output_kind": "score",
    "vantage.score_range": "0,1",
    "vantage.mean": "0,0,0",
    "vantage.std": "1,1,1",
    "vantage.name": "mean-brightness",
}


def _mean_model(path, meta, shape=("N", 3, 32, 32), out_shape=("N", 1)):
    """score = mean pixel value (after the contract's scaling): brighter images score higher."""
    axes = helper.make_tensor("axes", TensorProto.INT64, [3], [1, 2, 3])
    nodes = [
        helper.make_node("ReduceMean", ["image", "axes"], ["m"], keepdims=1),
        helper.make_node("Reshape", ["m", "shape"], ["score"]),
    ]
    shp = helper.make_tensor("shape", TensorProto.INT64, [2], [-1, 1])
    graph = helper.make_graph(
        nodes,
        "mean",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, list(shape))],
        [helper.make_tensor_value_info("score", TensorProto.FLOAT, list(out_shape))],
        initializer=[axes, shp],
    )
    _save(graph, path, meta)
    return path


def _distribution_model(path, meta):
    """10-bin softmax whose logits rise with brightness for the high bins: brighter -> higher mean rating."""
    w = np.linspace(-3, 3, 10, dtype=np.float32).reshape(1, 10)
    axes = helper.make_tensor("axes", TensorProto.INT64, [3], [1, 2, 3])
    shp = helper.make_tensor("shape", TensorProto.INT64, [2], [-1, 1])
    nodes = [
        helper.make_node("ReduceMean", ["image", "axes"], ["m"], keepdims=1),
        helper.make_node("Reshape", ["m", "shape"], ["m2"]),
        helper.make_node("MatMul", ["m2", "w"], ["logits"]),
        helper.make_node("Softmax", ["logits"], ["dist"], axis=1),
    ]
    graph = helper.make_graph(
        nodes,
        "dist",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, 32, 32])],
        [helper.make_tensor_value_info("dist", TensorProto.FLOAT, ["N", 10])],
        initializer=[axes, shp, helper.make_tensor("w", TensorProto.FLOAT, [1, 10], (w * 4).ravel().tolist())],
    )
    _save(graph, path, meta)
    return path


def _save(graph, path, meta):
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def _images():
    rng = np.random.default_rng(0)
    dark = rng.integers(0, 60, (48, 64, 3), dtype=np.uint8)
    bright = rng.integers(180, 255, (48, 64, 3), dtype=np.uint8)
    return dark, bright


def test_score_plugin_runs_and_orders(tmp_path):
    scorer = load_scorer(_mean_model(tmp_path / "m.onnx", GOOD_META), threads=1)
    assert scorer.name == "mean-brightness" and scorer.input_size == (32, 32)
    dark, bright = _images()
    a_dark, a_bright = scorer.score([dark, bright])
    assert a_bright.overall > a_dark.overall
    assert a_dark.model_score == pytest.approx(dark.mean() / 255, abs=0.02)
    for a in (a_dark, a_bright):
        assert 0 <= a.overall <= 1 and 1 <= a.rating <= 10 and a.contributions is None
        assert all(-1 <= v <= 1 for v in a.attributes.values())


def test_distribution_plugin_mean_rating(tmp_path):
    meta = {k: v for k, v in GOOD_META.items() if k != "vantage.score_range"} | {"vantage.output_kind": "distribution"}
    scorer = load_scorer(_distribution_model(tmp_path / "d.onnx", meta), threads=1)
    dark, bright = _images()
    s = scorer.model_scores([dark, bright])
    assert 0 <= s[0] < s[1] <= 1


def test_bgr_nhwc_contract(tmp_path):
    meta = GOOD_META | {"vantage.layout": "NHWC", "vantage.color_order": "BGR"}
    scorer = load_scorer(_mean_model(tmp_path / "n.onnx", meta, shape=("N", 32, 32, 3)), threads=1)
    dark, bright = _images()
    s = scorer.model_scores([dark, bright])
    assert s[1] > s[0]


@pytest.mark.parametrize(
    "change, shape, message",
    [
        ({"vantage.input_size": None}, ("N", 3, 32, 32), "vantage.input_size is missing"),
        ({"vantage.output_kind": "logits"}, ("N", 3, 32, 32), "output_kind must be one of"),
        ({"vantage.output_kind": None}, ("N", 3, 32, 32), "output_kind must be one of"),
        ({"vantage.color_order": None}, ("N", 3, 32, 32), "color_order"),
        ({"vantage.input_size": "64,64"}, ("N", 3, 32, 32), "does not match"),
        ({}, ("N", 3, 32), "rank 3"),
        ({"vantage.score_range": None}, ("N", 3, 32, 32), "score_range"),
        ({"vantage.score_range": "5,1"}, ("N", 3, 32, 32), "lo < hi"),
        ({"vantage.mean": "0.5,0.5"}, ("N", 3, 32, 32), "needs 3 numbers"),
    ],
)
def test_misfit_models_raise_vantage_error(tmp_path, change, shape, message):
    meta = {k: v for k, v in (GOOD_META | change).items() if v is not None}
    if len(shape) == 3:
        # a rank-3 input: build a model whose reduction still makes sense
        axes_model = tmp_path / "bad.onnx"
        axes = helper.make_tensor("axes", TensorProto.INT64, [2], [1, 2])
        graph = helper.make_graph(
            [helper.make_node("ReduceMean", ["image", "axes"], ["score"], keepdims=0)],
            "r3",
            [helper.make_tensor_value_info("image", TensorProto.FLOAT, list(shape))],
            [helper.make_tensor_value_info("score", TensorProto.FLOAT, ["N"])],
            initializer=[axes],
        )
        _save(graph, axes_model, meta)
        path = axes_model
    else:
        path = _mean_model(tmp_path / "bad.onnx", meta, shape=shape)
    with pytest.raises(ModelContractError, match=message):
        load_scorer(path)


def test_not_onnx_and_missing_files(tmp_path):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(VantageError, match="not a loadable ONNX model"):
        load_scorer(junk)
    with pytest.raises(VantageError, match="does not exist"):
        load_scorer(tmp_path / "absent.onnx")
    with pytest.raises(VantageError, match=r"\.onnx"):
        load_scorer(tmp_path / "model.pt")


def test_bad_image_arrays_raise(tmp_path):
    scorer = load_scorer(_mean_model(tmp_path / "m.onnx", GOOD_META), threads=1)
    with pytest.raises(VantageError, match="RGB array"):
        scorer.score([np.zeros((4, 4, 3), np.uint8)])
    with pytest.raises(VantageError, match="RGB array"):
        scorer.score([np.zeros((32, 32, 2), np.uint8)])
    assert scorer.score([]) == []


def test_cli_score_json_and_errors(tmp_path, capsys):
    import cv2
    import json

    model = _mean_model(tmp_path / "m.onnx", GOOD_META)
    dark, bright = _images()
    cv2.imwrite(str(tmp_path / "dark.png"), dark)
    cv2.imwrite(str(tmp_path / "bright.png"), bright)
    rc = cli_main(
        ["score", str(tmp_path / "dark.png"), str(tmp_path / "bright.png"), "--json", "--aesthetic-model", str(model)]
    )
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "vantage.scores/1" and len(doc["images"]) == 2
    assert doc["images"][1]["overall"] > doc["images"][0]["overall"]
    assert set(doc["images"][0]) >= {"image", "overall", "rating", "attributes", "contributions"}
    assert cli_main(["score", str(tmp_path / "dark.png"), "--aesthetic-model", str(model)]) == 0
    assert "rating" in capsys.readouterr().out
    # misfits: a clear one-line error, no traceback
    (tmp_path / "bad.onnx").write_bytes(b"x")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "server",
            "score",
            str(tmp_path / "dark.png"),
            "--aesthetic-model",
            str(tmp_path / "bad.onnx"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and "not a loadable ONNX model" in proc.stderr
    assert cli_main(["score", str(tmp_path / "nothere.jpg"), "--aesthetic-model", str(model)]) != 0
    (tmp_path / "notimage.jpg").write_text("hello")
    assert cli_main(["score", str(tmp_path / "notimage.jpg"), "--aesthetic-model", str(model)]) != 0
