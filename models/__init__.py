"""Bundled model files (ONNX) with their model cards, and the scripts that train / export them."""
from importlib import resources
from pathlib import Path


def bundled_path(name: str) -> Path:
    """Path of a bundled model file, from a checkout or an installed wheel alike."""
    path = Path(str(resources.files(__name__).joinpath(name)))
    if not path.exists():
        raise FileNotFoundError(f"bundled model file {name!r} is missing from {path.parent}; reinstall vantage")
    return path
