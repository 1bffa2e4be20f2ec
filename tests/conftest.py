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
    """The tests' own user cache and state: the size cap evicts least-recently-used entries, and a test run must
    never evict (or fill) the developer's ~/.cache/vantage, nor teach the machine-speed history its tiny jobs."""
    import os

    names = {"VANTAGE_CACHE_DIR": "user-cache", "VANTAGE_STATE_DIR": "user-state"}
    before = {name: os.environ.get(name) for name in names}
    for name, folder in names.items():
        os.environ[name] = str(tmp_path_factory.mktemp(folder))
    yield
    for name, value in before.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value
