"""onnxruntime runner for an aesthetics model that fits the plug-in contract (see contract.py)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from server.pipeline.aesthetics.contract import ModelContract, ModelContractError, read_contract


def session_options(threads: int | None = None):
    """onnxruntime options for scoring: ``threads`` intra-op threads (one inter-op thread) when given, else
    onnxruntime's default; full graph optimisation."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # idle intra-op threads sleep instead of spinning: the attribute workers run beside the model on the same cores
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return opts


class OnnxAestheticModel:
    """Preprocesses RGB uint8 images per the model's contract, runs them in batches, returns scores in [0, 1]."""

    def __init__(self, path: str | Path, threads: int | None = None):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise ModelContractError(f"aesthetics model {self.path} does not exist; pass the path of an .onnx file")
        opts = session_options(threads)
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable / invalid models
            first_line = str(exc).splitlines()[0][:160]
            raise ModelContractError(f"{self.path.name} is not a loadable ONNX model ({first_line})") from None
        self.contract: ModelContract = read_contract(self.session, self.path)
        self.outputs = [o.name for o in self.session.get_outputs()]

    @property
    def input_size(self) -> tuple[int, int]:
        return self.contract.height, self.contract.width

    def preprocess(self, images: list[np.ndarray]) -> np.ndarray:
        """Squash-resize to the input size (as PARA was), scale, normalise, lay out per the contract."""
        c = self.contract
        batch = np.empty((len(images), c.height, c.width, 3), np.float32)
        for i, img in enumerate(images):
            if img.shape[:2] != (c.height, c.width):
                interp = cv2.INTER_AREA if img.shape[0] > c.height else cv2.INTER_LINEAR
                img = cv2.resize(img, (c.width, c.height), interpolation=interp)
            batch[i] = img[..., ::-1] if c.color_order == "BGR" else img
        batch *= c.scale
        batch -= np.asarray(c.mean, np.float32)
        batch /= np.asarray(c.std, np.float32)
        return np.ascontiguousarray(batch.transpose(0, 3, 1, 2)) if c.layout == "NCHW" else batch

    def raw(self, images: list[np.ndarray], batch_size: int = 32) -> np.ndarray:
        """All model outputs' first tensor, (N, K) float32, unmodified."""
        out = []
        for i in range(0, len(images), batch_size):
            x = self.preprocess(images[i : i + batch_size])
            y = np.asarray(self.session.run([self.outputs[0]], {self.contract.input_name: x})[0], np.float32)
            out.append(y.reshape(len(x), -1))
        return np.concatenate(out) if out else np.zeros((0, 1), np.float32)

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        """Map raw outputs to a score in [0, 1]: a score column over its declared range, or a distribution's mean
        rating."""
        c = self.contract
        if c.output_kind == "distribution":
            if raw.shape[1] != 10:
                raise ModelContractError(f"{self.path.name}: a 'distribution' output needs 10 bins, got {raw.shape[1]}")
            p = np.clip(raw, 0, None)
            p = p / np.maximum(p.sum(1, keepdims=True), 1e-12)
            mean = p @ np.arange(1, 11, dtype=np.float32)
            return np.clip((mean - 1.0) / 9.0, 0.0, 1.0)
        lo, hi = c.score_range
        return np.clip((raw[:, c.score_index] - lo) / (hi - lo), 0.0, 1.0)
