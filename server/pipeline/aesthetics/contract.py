"""The plug-in contract: what an ONNX aesthetics model must declare in its metadata so Vantage can run it.

Metadata keys (ONNX `metadata_props`, all strings; documented in docs/aesthetics.md):
  vantage.input_size   "H,W" (or one number for a square), must match the input's static spatial size if it has one
  vantage.layout       "NCHW" (default) or "NHWC"
  vantage.color_order  "RGB" or "BGR"
  vantage.scale        multiplier applied to 0..255 pixels first (default 1/255)
  vantage.mean, .std   three numbers each, applied after scaling: (x * scale - mean) / std (defaults 0 and 1)
  vantage.output_kind  "score" (a scalar per image, column vantage.score_index of a (N,) or (N,K) output, with
                       vantage.score_range "lo,hi") or "distribution" (N,10) NIMA-style probabilities of ratings 1..10
  vantage.name, vantage.version  reported in results (optional)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from server.errors import VantageError

OUTPUT_KINDS = ("score", "distribution")


class ModelContractError(VantageError):
    """An aesthetics model that does not fit the plug-in contract."""


def _floats(text: str, n: int, key: str, path: Path) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise ModelContractError(f"{path.name}: metadata {key}={text!r} is not {n} comma-separated numbers") from None
    if len(vals) == 1 and n > 1:
        vals = vals * n
    if len(vals) != n:
        raise ModelContractError(f"{path.name}: metadata {key}={text!r} needs {n} numbers")
    return vals


@dataclass(frozen=True)
class ModelContract:
    input_name: str
    output_name: str
    height: int
    width: int
    layout: str
    color_order: str
    scale: float
    mean: tuple[float, ...]  # three numbers (checked when read)
    std: tuple[float, ...]
    output_kind: str
    score_range: tuple[float, float]
    score_index: int
    name: str
    version: str


def read_contract(session, path: str | Path) -> ModelContract:
    """Validate an onnxruntime session against the contract; raise ModelContractError saying what does not fit."""
    path = Path(path)
    meta = dict(session.get_modelmeta().custom_metadata_map)
    hint = "add it to the model's metadata_props (see docs/aesthetics.md, 'Plug-in models')"
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1:
        raise ModelContractError(
            f"{path.name}: an aesthetics model needs exactly one input (an image batch), it has {len(inputs)}"
        )
    inp = inputs[0]
    if len(inp.shape) != 4:
        raise ModelContractError(
            f"{path.name}: input {inp.name!r} has rank {len(inp.shape)}, the contract needs a rank-4 image batch"
        )
    if "float" not in inp.type:
        raise ModelContractError(f"{path.name}: input {inp.name!r} is {inp.type}, the contract needs tensor(float)")
    if "vantage.input_size" not in meta:
        raise ModelContractError(f"{path.name}: metadata vantage.input_size is missing; {hint}")
    size = _floats(meta["vantage.input_size"], 2, "vantage.input_size", path)
    height, width = int(size[0]), int(size[1])
    if height < 16 or width < 16 or height > 4096 or width > 4096:
        raise ModelContractError(f"{path.name}: vantage.input_size {height}x{width} is out of range 16..4096")
    layout = meta.get("vantage.layout", "NCHW").upper()
    if layout not in ("NCHW", "NHWC"):
        raise ModelContractError(f"{path.name}: vantage.layout must be NCHW or NHWC, not {layout!r}")
    dims = inp.shape[1:]
    expected = (3, height, width) if layout == "NCHW" else (height, width, 3)
    for got, want, what in zip(dims, expected, ("dim 1", "dim 2", "dim 3")):
        if isinstance(got, int) and got != want:
            raise ModelContractError(
                f"{path.name}: input shape {list(inp.shape)} does not match {layout} with vantage.input_size "
                f"{height},{width} ({what} is {got}, expected {want})"
            )
    color = meta.get("vantage.color_order", "").upper()
    if color not in ("RGB", "BGR"):
        raise ModelContractError(
            f"{path.name}: metadata vantage.color_order must be RGB or BGR (got {color or 'nothing'}); {hint}"
        )
    kind = meta.get("vantage.output_kind", "")
    if kind not in OUTPUT_KINDS:
        raise ModelContractError(
            f"{path.name}: metadata vantage.output_kind must be one of {', '.join(OUTPUT_KINDS)} (got "
            f"{kind or 'nothing'}); {hint}"
        )
    out = outputs[0]
    if kind == "distribution":
        last = out.shape[-1] if out.shape else None
        if len(out.shape) != 2 or (isinstance(last, int) and last != 10):
            raise ModelContractError(
                f"{path.name}: output kind 'distribution' needs an (N, 10) output, got {list(out.shape)}"
            )
        score_range, index = (1.0, 10.0), 0
    else:
        if len(out.shape) not in (1, 2):
            raise ModelContractError(
                f"{path.name}: output kind 'score' needs an (N,) or (N, K) output, got {list(out.shape)}"
            )
        if "vantage.score_range" not in meta:
            raise ModelContractError(f'{path.name}: metadata vantage.score_range ("lo,hi") is missing; {hint}')
        lo, hi = _floats(meta["vantage.score_range"], 2, "vantage.score_range", path)
        if not hi > lo:
            raise ModelContractError(f"{path.name}: vantage.score_range {lo},{hi} must have lo < hi")
        score_range = (lo, hi)
        index = int(meta.get("vantage.score_index", "0"))
        k = out.shape[1] if len(out.shape) == 2 else 1
        if isinstance(k, int) and not 0 <= index < k:
            raise ModelContractError(f"{path.name}: vantage.score_index {index} is outside the output's {k} columns")
    return ModelContract(
        input_name=inp.name,
        output_name=out.name,
        height=height,
        width=width,
        layout=layout,
        color_order=color,
        scale=float(meta.get("vantage.scale", 1 / 255)),
        mean=_floats(meta.get("vantage.mean", "0"), 3, "vantage.mean", path),
        std=_floats(meta.get("vantage.std", "1"), 3, "vantage.std", path),
        output_kind=kind,
        score_range=score_range,
        score_index=index,
        name=meta.get("vantage.name", path.stem),
        version=meta.get("vantage.version", "unversioned"),
    )
