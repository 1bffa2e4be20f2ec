"""The pipeline's runtime model files: package data of this package, in ``models/`` beside this file (the bundled ONNX
model, its blend, naturalness and viewpoint read-outs), found the same way from a checkout, an editable install or an
installed wheel. The training / export scripts in the top-level ``models`` package write them here and import the
pipeline; the pipeline never imports them. The model card stays with those scripts (``models/MODEL_CARD_aesthetic.md``).
"""

from importlib import resources
from pathlib import Path

MODEL_DIR = "models"


def model_dir() -> Path:
    """The folder of the bundled model files."""
    return Path(str(resources.files(__package__).joinpath(MODEL_DIR)))


def bundled_path(name: str) -> Path:
    """Path of a bundled model file; FileNotFoundError when it is missing."""
    path = model_dir() / name
    if not path.exists():
        raise FileNotFoundError(f"bundled model file {name!r} is missing from {path.parent}; reinstall vantage")
    return path
