"""Shared fixtures. Tests that need ../shared/data skip with a reason when it is absent."""

from pathlib import Path

import pytest
from hypothesis import settings

# Property tests draw the same examples on every run (a fixed seed): CI must not pass or fail by luck.
settings.register_profile("vantage", derandomize=True)
settings.load_profile("vantage")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
FLOWER = SHARED_DATA / "scenes" / "flower"
PARA = SHARED_DATA / "para-train"


@pytest.fixture
def flower_dir() -> Path:
    if not (FLOWER / "poses_bounds.npy").exists():
        pytest.skip(f"shared flower capture not found at {FLOWER}")
    return FLOWER


@pytest.fixture
def para_dir() -> Path:
    if not (PARA / "labels.csv").exists():
        pytest.skip(f"shared para-train data not found at {PARA}")
    return PARA


@pytest.fixture(autouse=True, scope="session")
def _own_user_cache(tmp_path_factory):
    """The tests' own user cache: the size cap evicts least-recently-used entries, and a test run must never evict
    (or fill) the developer's ~/.cache/vantage."""
    import os

    before = os.environ.get("VANTAGE_CACHE_DIR")
    os.environ["VANTAGE_CACHE_DIR"] = str(tmp_path_factory.mktemp("user-cache"))
    yield
    if before is None:
        os.environ.pop("VANTAGE_CACHE_DIR", None)
    else:
        os.environ["VANTAGE_CACHE_DIR"] = before
