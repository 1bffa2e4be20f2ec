"""The viewpoint head: a small read-out on the bundled model's frozen features that "feels" composition (issue #13).

The bundled ONNX model is an ensemble of two CNNs, each run on the image and its mirror (``models/ensemble.py``), and
the torch checkpoints are not bundled. So the head is learned on the features the ONNX graph already computes:

* ``FeatureExtractor`` adds intermediate tensors of the graph as extra outputs (graph surgery in memory, nothing is
  written to disk) and returns, per image, one (D,) float32 vector: for each member net, the pooled feature vector (the
  input of its ``head.0`` Gemm: global mean / max, 2x2 grid, early-stage statistics; 2144 + 2680 values) and its
  penultimate activation (the ReLU after ``head.0``; 256 each), each averaged over the two mirror views, then the
  model's own outputs (aesthetic mean, quality mean on 1..5). The mirror average keeps the model's left-right
  invariance.
* ``ViewpointHead`` is the numpy read-out of ``server/pipeline/aesthetics/models/aesthetic.viewpoint.json`` (fitted by
  ``python -m models.fit_viewpoint_head``): ``score = features[:, base_index] + g(standardised features)`` with ``g``
  linear or a one-hidden-layer MLP, so the head is the model's aesthetic score (1..5) plus a learned correction that
  ranks a photo's own framing above shifted, tilted and zoomed framings and ignores rendering artefacts.

The surgery needs no ``onnx`` package at run time (it appends ``GraphProto.output`` entries in the protobuf wire format;
``onnx`` is an optional dependency); the fitting script and the tests use ``onnx`` to find and check the tensors.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from server.pipeline.aesthetics.resources import bundled_path

FORMAT = "vantage.viewpoint_head/1"
HEAD_FILE = "aesthetic.viewpoint.json"  # beside the bundled aesthetic.onnx
SCORE_OUTPUT = "scores"


# --- graph surgery --------------------------------------------------------------------------------------------------


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = n = 0
    while True:
        b = buf[i]
        i += 1
        n |= (b & 0x7F) << shift
        if not b & 0x80:
            return n, i
        shift += 7


def with_extra_outputs(model_bytes: bytes, names: list[str]) -> bytes:
    """A serialised ModelProto with `names` appended to its graph's outputs (ValueInfoProto with a name only:
    onnxruntime infers type and shape). Edits the protobuf wire format directly: ModelProto.graph is field 7,
    GraphProto.output field 12, ValueInfoProto.name field 1; repeated fields may be appended anywhere in a message."""
    i, n = 0, len(model_bytes)
    while i < n:
        start = i
        key, i = _read_varint(model_bytes, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            _, i = _read_varint(model_bytes, i)
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            length, j = _read_varint(model_bytes, i)
            i = j + length
            if field == 7:
                graph = model_bytes[j:i]
                for name in names:
                    vi = b"\x0a" + _varint(len(name.encode())) + name.encode()
                    graph += b"\x62" + _varint(len(vi)) + vi
                return model_bytes[:start] + b"\x3a" + _varint(len(graph)) + graph + model_bytes[i:]
        else:
            raise ValueError(f"unsupported protobuf wire type {wire} in the model file")
    raise ValueError("the model file has no graph")


def find_feature_tensors(model_path: str | Path) -> tuple[list[list[str]], list[list[str]]]:
    """(pooled, penultimate) tensor names per member net, one name per view, found by inspecting the graph (needs the
    `onnx` package): a member's ``head.0`` is a Gemm (or MatMul) on its ``nets.K.head.0.weight``; its input is the
    pooled vector, the ReLU on its output the penultimate activation. Views of one member share the weight."""
    import onnx

    graph = onnx.load(str(model_path), load_external_data=False).graph
    relu_of = {n.input[0]: n.output[0] for n in graph.node if n.op_type == "Relu"}
    pooled: dict[str, list[str]] = {}
    penult: dict[str, list[str]] = {}
    for node in graph.node:
        if node.op_type not in ("Gemm", "MatMul"):
            continue
        weight = next((x for x in node.input if re.fullmatch(r"nets\.\d+\.head\.0\.weight", x)), None)
        if weight is None:
            continue
        pooled.setdefault(weight, []).append(node.input[0])
        if node.output[0] not in relu_of:
            raise ValueError(f"{node.name}: no ReLU after the head's first layer")
        penult.setdefault(weight, []).append(relu_of[node.output[0]])
    if not pooled:
        raise ValueError(f"{model_path}: no nets.K.head.0 layer (not the bundled ensemble?)")
    keys = sorted(pooled, key=lambda w: int(w.split(".")[1]))
    return [pooled[k] for k in keys], [penult[k] for k in keys]


class FeatureExtractor:
    """Frozen features of the bundled ensemble: (N, D) float32 per image, D = sum of the pooled and penultimate widths
    of the members + 2 (the model's own outputs, last). Preprocessing is the model's contract (OnnxAestheticModel)."""

    def __init__(self, model_path: str | Path, groups: list[list[str]] | None = None, threads: int | None = None):
        import onnxruntime as ort

        from server.pipeline.aesthetics.model import OnnxAestheticModel, session_options

        self.model_path = Path(model_path)
        if groups is None:
            pooled, penult = find_feature_tensors(self.model_path)
            groups = pooled + penult
        self.groups = [list(g) for g in groups]
        self.model = OnnxAestheticModel(self.model_path, threads=threads)  # contract + preprocessing
        names = [n for g in self.groups for n in g]
        opts = session_options(threads)
        data = with_extra_outputs(self.model_path.read_bytes(), names)
        self.session = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
        self.outputs = [self.model.outputs[0]] + names
        widths = [int(self.session.get_outputs()[self._index(g[0])].shape[1]) for g in self.groups]
        self.widths = widths
        self.n_outputs = (
            int(self.session.get_outputs()[0].shape[1])
            if isinstance(self.session.get_outputs()[0].shape[1], int)
            else 2
        )
        self.dim = sum(widths) + self.n_outputs

    def _index(self, name: str) -> int:
        return [o.name for o in self.session.get_outputs()].index(name)

    @property
    def version(self) -> str:
        return self.model.contract.version

    @property
    def score_index(self) -> int:
        """Column of the model's score (the aesthetic mean) in the features."""
        return self.dim - self.n_outputs + self.model.contract.score_index

    def features(self, images, batch_size: int = 64) -> np.ndarray:
        """RGB uint8 images (a list, or an (N, H, W, 3) array; resized per the contract when not at the input size)
        -> (N, D) float32."""
        n = len(images)
        out = np.empty((n, self.dim), np.float32)
        for b in range(0, n, batch_size):
            batch = [np.asarray(images[k]) for k in range(b, min(n, b + batch_size))]
            res = self.session.run(self.outputs, {self.model.contract.input_name: self.model.preprocess(batch)})
            cols, k = [], 1
            for g in self.groups:
                cols.append(np.mean(res[k : k + len(g)], axis=0))
                k += len(g)
            cols.append(np.asarray(res[0], np.float32).reshape(len(batch), -1))
            out[b : b + len(batch)] = np.concatenate(cols, axis=1)
        return out


# --- the read-out ---------------------------------------------------------------------------------------------------


def _gelu(x: np.ndarray) -> np.ndarray:
    """GELU, tanh form (torch's approximate='tanh')."""
    return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))


class ViewpointHead:
    """The fitted read-out (see the module docstring); ``predict`` gives a score on the model's 1..5 scale."""

    def __init__(self, doc: dict):
        if doc.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} read-out; refit it with `python -m models.fit_viewpoint_head`")
        self.doc = doc
        self.model_version = str(doc["model_version"])
        self.groups = [list(g) for g in doc["feature_groups"]]
        self.dim = int(doc["feature_dim"])
        self.base_index = int(doc["base_index"])
        self.common_side = int(doc.get("common_side", 0))  # images pass through this side first (0 = not)
        self.input_blur_sigma = float(doc.get("input_blur_sigma", 0.0))  # the blur it was trained under
        h = doc["head"]
        self.clip = float(h.get("clip", np.inf))
        runs = h.get("columns") or [[0, self.dim]]
        self.columns = np.concatenate([np.arange(a, b) for a, b in runs]).astype(int)  # what g reads
        self.mean = np.asarray(h["mean"], np.float64)
        self.std = np.asarray(h["std"], np.float64)
        self.layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in h["layers"]]
        if (
            self.columns.max() >= self.dim
            or self.mean.shape != (len(self.columns),)
            or self.layers[0][0].shape[1] != len(self.columns)
        ):
            raise ValueError("viewpoint head: feature width does not match its layers")

    @property
    def version(self) -> str:
        return str(self.doc.get("version", self.model_version))

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(N, D) features -> (N,) score on the model's scale (1..5 for the bundled model)."""
        f = np.atleast_2d(np.asarray(features, np.float64))
        x = np.clip((f[:, self.columns] - self.mean) / self.std, -self.clip, self.clip)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w.T + b
            if i < len(self.layers) - 1:
                x = _gelu(x)
        return f[:, self.base_index] + x[:, 0]


def default_head_path() -> Path | None:
    """The bundled read-out's path, None when it is not there."""
    try:
        return bundled_path(HEAD_FILE)
    except FileNotFoundError:
        return None


def read_head(path: str | Path, model_version: str) -> ViewpointHead | None:
    """The read-out at `path` when it is one and belongs to `model_version`; else None (the caller uses the model
    score)."""
    p = Path(path)
    if not p.is_file():
        return None
    try:
        head = ViewpointHead(json.loads(p.read_text()))
    except (ValueError, KeyError, TypeError, IndexError):
        return None
    return head if head.model_version == model_version else None


@dataclass
class HeadScorer:
    """A head and the feature extractor it reads: images -> head scores (1..5)."""

    head: ViewpointHead
    extractor: FeatureExtractor

    def scores(self, images, batch_size: int = 64) -> np.ndarray:
        return self.head.predict(self.extractor.features(images, batch_size))


@lru_cache(maxsize=4)
def _head_scorer(
    model_path: str, head_path: str, mtime_ns: int, model_version: str, threads: int | None
) -> HeadScorer | None:
    head = read_head(head_path, model_version)
    if head is None:
        return None
    extractor = FeatureExtractor(model_path, head.groups, threads=threads)
    if extractor.dim != head.dim or extractor.version != head.model_version:
        return None
    return HeadScorer(head, extractor)


def head_scorer_for(model, head_path: str | Path | None = None) -> HeadScorer | None:
    """The head for an OnnxAestheticModel when it is the bundled model and a read-out for its version exists, else None.
    `head_path` defaults to the bundled read-out (``default_head_path()``)."""
    try:
        bundled = bundled_path("aesthetic.onnx").resolve()
    except FileNotFoundError:
        return None
    path = getattr(model, "path", None)
    if path is None or Path(path).resolve() != bundled:
        return None
    head_path = head_path if head_path is not None else default_head_path()
    if head_path is None or not Path(head_path).is_file():
        return None
    threads = None
    try:
        threads = model.session.get_session_options().intra_op_num_threads or None
    except AttributeError:
        pass
    return _head_scorer(
        str(bundled),
        str(Path(head_path).resolve()),
        Path(head_path).stat().st_mtime_ns,
        model.contract.version,
        threads,
    )
