"""Aesthetics: a learned ONNX score (the bundled model is trained here on PARA) plus named attributes from classical
estimators.

    scorer = load_scorer()                       # bundled model; load_scorer("my.onnx") for a plug-in model
    [a] = scorer.score([rgb_uint8])
    a.overall, a.rating, a.attributes, a.contributions

`overall` is in [0, 1] (the model's score over its declared range, optionally blended with the attributes by content
type), `rating` is the thesis's 1..10 scale, `attributes` maps names to [-1, 1] (negative = hurts). `contributions` says
how much each attribute moved `overall` when a content-adaptive blend is in use, else None.
"""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from server.errors import VantageError
from server.pipeline.aesthetics.attributes import ATTRIBUTES, analyse, compute_attributes, content_type
from server.pipeline.aesthetics.contract import ModelContract, ModelContractError
from server.pipeline.aesthetics.model import OnnxAestheticModel
from server.pipeline.aesthetics.resources import bundled_path
from server.pipeline.threads import analysis_workers

__all__ = [
    "ATTRIBUTES",
    "Assessment",
    "ModelContract",
    "ModelContractError",
    "Scorer",
    "load_scorer",
    "rating_from_overall",
    "BUNDLED_MODEL",
]

BUNDLED_MODEL = "aesthetic.onnx"


def rating_from_overall(overall: float) -> int:
    """[0, 1] -> the thesis's 1..10 rating."""
    return int(np.clip(round(1 + 9 * float(overall)), 1, 10))


@dataclass
class Assessment:
    overall: float  # [0, 1]
    rating: int  # 1..10
    attributes: dict[str, float]  # name -> [-1, 1]
    contributions: dict[str, float] | None = None  # name -> change of overall due to that attribute (blend only)
    content: str | None = None  # portrait | landscape | architecture | other
    model_score: float | None = None  # the learned score alone, [0, 1]
    extras: dict[str, float] = field(default_factory=dict)  # e.g. the learned quality score

    def to_json(self) -> dict:
        doc = asdict(self)
        doc["overall"] = round(float(self.overall), 4)
        if self.model_score is not None:
            doc["model_score"] = round(float(self.model_score), 4)
        return doc


def _as_rgb(img) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or min(a.shape[:2]) < 8:
        raise VantageError(
            f"an image to score must be an RGB array of shape (H, W, 3), H and W >= 8; got shape {a.shape}"
        )
    if a.dtype != np.uint8:
        if np.issubdtype(a.dtype, np.floating) and a.size and float(np.nanmax(a)) <= 1.0:
            a = a * 255.0
        a = np.clip(np.nan_to_num(a), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a[..., :3])


class Scorer:
    """Scores RGB uint8 images: learned model (onnxruntime) + attributes + optional content-adaptive blend."""

    def __init__(self, model: OnnxAestheticModel, blend: dict | None = None, threads: int | None = None):
        self.model = model
        self.threads = threads
        self.blend = blend
        self.name = model.contract.name
        self.version = model.contract.version + ("+blend" if blend else "")

    @property
    def input_size(self) -> tuple[int, int]:
        return self.model.input_size

    def versions(self) -> dict:
        return {"aesthetic_model": self.name, "aesthetic_version": self.version}

    def model_scores(self, images: list[np.ndarray], batch_size: int = 32) -> np.ndarray:
        """The learned score alone, [0, 1], (N,)."""
        return self.model.to_unit(self.model.raw([_as_rgb(i) for i in images], batch_size))

    def score(self, images: list[np.ndarray], batch_size: int = 32, attributes: bool = True) -> list[Assessment]:
        """Assess each RGB uint8 image. With attributes=False only the learned score is computed (faster)."""
        imgs = [_as_rgb(i) for i in images]
        if not imgs:
            return []
        # The attributes start first, in their worker processes, and the model runs meanwhile (its idle threads
        # sleep rather than spin: model.session_options).
        collect = self._analyse_all(imgs) if attributes else (lambda: [None] * len(imgs))
        raw = self.model.raw(imgs, batch_size)
        unit = self.model.to_unit(raw)
        extras = self._extras(raw)
        analysed: list = collect()
        out = []
        for i in range(len(imgs)):
            attrs, kind, contrib, overall = {}, None, None, float(unit[i])
            if attributes:
                attrs, kind = analysed[i]
                if "quality" in extras:
                    attrs["technical_quality"] = round(float(np.clip(2 * extras["quality"][i] - 1, -1, 1)), 4)
                if self.blend:
                    overall, contrib = self._blend(overall, attrs, kind)
            out.append(
                Assessment(
                    overall=float(np.clip(overall, 0, 1)),
                    rating=rating_from_overall(overall),
                    attributes=attrs,
                    contributions=contrib,
                    content=kind,
                    model_score=float(unit[i]),
                    extras={k: round(float(v[i]), 4) for k, v in extras.items()},
                )
            )
        return out

    def _analyse_all(self, imgs: list[np.ndarray]) -> Callable[[], list[tuple[dict, str]]]:
        """Start the attributes and content type of each image; returns a function that waits for them. A batch is
        split over worker processes, one chunk each (the estimators are many small numpy steps that hold the GIL:
        threads gained ~15 % on 2 cores, processes ~2x); with one worker they run when collected."""
        workers = analysis_workers(self.threads)
        if workers <= 1 or len(imgs) < 8:
            return lambda: [_analyse_one(i) for i in imgs]
        chunk = -(-len(imgs) // workers)

        def in_threads() -> list[tuple[dict, str]]:
            _POOLS.pop(workers, None)
            with ThreadPoolExecutor(max_workers=workers) as pool:
                return list(pool.map(_analyse_one, imgs))

        try:
            pending = [
                _process_pool(workers).submit(_analyse_many, imgs[i : i + chunk]) for i in range(0, len(imgs), chunk)
            ]
        except (BrokenProcessPool, OSError, RuntimeError):  # no worker could start: use threads
            return in_threads

        def collect() -> list[tuple[dict, str]]:
            try:
                return [r for f in pending for r in f.result()]
            except (BrokenProcessPool, OSError, RuntimeError):  # a worker was killed: use threads
                return in_threads()

        return collect

    def _extras(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        """Named secondary outputs (e.g. the bundled model's quality mean), mapped to [0, 1] over the score range."""
        meta = self.model.session.get_modelmeta().custom_metadata_map
        names = [n.strip() for n in meta.get("vantage.outputs", "").split(",") if n.strip()]
        c = self.model.contract
        if c.output_kind != "score" or len(names) != raw.shape[1]:
            return {}
        lo, hi = c.score_range
        return {
            n.replace("_mean", ""): np.clip((raw[:, j] - lo) / (hi - lo), 0, 1)
            for j, n in enumerate(names)
            if j != c.score_index
        }

    def _blend(self, unit: float, attrs: dict[str, float], kind: str) -> tuple[float, dict[str, float]]:
        assert self.blend is not None  # (called only with a blend)
        weights = self.blend["weights"].get(kind) or self.blend["weights"]["all"]
        contrib = {k: round(float(w) * float(attrs.get(k, 0.0)), 4) for k, w in weights.items() if k != "bias"}
        overall = unit + float(weights.get("bias", 0.0)) + sum(contrib.values())
        return float(np.clip(overall, 0, 1)), contrib


def _analyse_one(img: np.ndarray) -> tuple[dict, str]:
    a = analyse(img)
    return compute_attributes(img, a), content_type(a)


def _analyse_many(imgs: list[np.ndarray]) -> list[tuple[dict, str]]:
    return [_analyse_one(i) for i in imgs]


def _worker_init() -> None:
    """One OpenCV thread per worker process: the processes already fill the cores (measured 96 -> 110 images/s)."""
    import cv2

    cv2.setNumThreads(1)


_POOLS: dict[int, ProcessPoolExecutor] = {}


def _process_pool(workers: int) -> ProcessPoolExecutor:
    """One pool per worker count for the whole process, started on first use ("spawn": the parent may already run
    onnxruntime and OpenCV threads, which a fork would copy in a locked state)."""
    pool = _POOLS.get(workers)
    if pool is None:
        pool = _POOLS[workers] = ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init
        )
    return pool


def _blend_path(model_path: Path) -> Path:
    return model_path.with_name(model_path.stem + ".blend.json")


def load_scorer(model_path: str | Path | None = None, threads: int | None = None, use_blend: bool = True) -> Scorer:
    """The bundled scorer (model_path=None) or a plug-in ONNX model that carries the contract metadata.

    A content-adaptive blend is used when `<model>.blend.json` sits beside the model and says it was kept."""
    if model_path is None:
        try:
            path = bundled_path(BUNDLED_MODEL)
        except FileNotFoundError as exc:
            raise VantageError(str(exc)) from None
    else:
        path = Path(model_path).expanduser()
        if path.suffix.lower() != ".onnx":
            raise ModelContractError(f"aesthetics model {path} must be an .onnx file")
    model = OnnxAestheticModel(path, threads=threads)
    blend = None
    bp = _blend_path(path)
    if use_blend and bp.exists():
        doc = json.loads(bp.read_text())
        if doc.get("kept") and doc.get("model_version") == model.contract.version:
            blend = doc
    return Scorer(model, blend, threads=threads)
