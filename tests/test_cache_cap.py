"""The size-capped cache: least recently used entries go first, a running job's leased entries never, and
`vantage cache {info,clear}` report and empty it."""

import json
import os
import subprocess
import sys
import time

import pytest

from server.cli import main
from server.errors import VantageError
from server.pipeline import cache

MB = 2**20


def entry(root, rel, mb, age_s):
    """A fake entry of ``mb`` MB last used ``age_s`` seconds ago."""
    folder = root / rel
    folder.mkdir(parents=True)
    (folder / "data.bin").write_bytes(b"\0" * int(mb * MB))
    t = time.time() - age_s
    os.utime(folder, (t, t))
    return folder


@pytest.fixture
def filled(tmp_path):
    root = tmp_path / "cache"
    old = entry(root, "input-a/mpi/mpi-old", 3, 3000)
    mid = entry(root, "input-b/mpi/mpi-mid", 3, 2000)
    poses = entry(root, "input-b/poses", 1, 1500)
    new = entry(root, "input-c/mpi/mpi-new", 3, 10)
    return root, old, mid, poses, new


def test_entries_least_recently_used_first(filled):
    root, old, mid, poses, new = filled
    assert [e.path for e in cache.entries(root)] == [old, mid, poses, new]
    assert cache.folder_bytes(root) == 10 * MB


def test_eviction_oldest_first_until_under_the_cap(filled):
    root, old, mid, poses, new = filled
    result = cache.enforce_cap(root, 7 * MB)
    assert result.removed == [old] and not old.exists() and mid.exists()
    assert result.total_bytes == 7 * MB and not result.over_cap
    result = cache.enforce_cap(root, 7 * MB, extra_bytes=3 * MB)  # room for a job about to write 3 MB
    assert result.removed == [mid] and poses.exists() and result.total_bytes == 4 * MB


def test_a_running_jobs_entries_are_never_evicted(filled):
    root, old, mid, poses, new = filled
    with cache.lease(root, [root / "input-a"]):  # the job using input-a (the oldest) is running
        result = cache.enforce_cap(root, 0)
        assert old.exists() and not mid.exists() and not new.exists()
        assert result.over_cap and result.total_bytes == 3 * MB
    assert not list((root / cache.LEASES).glob("*.json"))  # released
    assert cache.enforce_cap(root, 0).removed == [old]


def test_a_dead_processs_lease_is_ignored(filled, tmp_path):
    root, old, *_ = filled
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (root / cache.LEASES).mkdir()
    (root / cache.LEASES / "dead.json").write_text(json.dumps({"pid": int(proc.stdout), "paths": [str(old)]}))
    cache.enforce_cap(root, 0)
    assert not old.exists() and not (root / cache.LEASES / "dead.json").exists()


def test_cap_from_argument_environment_or_default(monkeypatch):
    monkeypatch.delenv("VANTAGE_CACHE_MAX_GB", raising=False)
    assert cache.max_cache_bytes() == 2 * cache.GB
    monkeypatch.setenv("VANTAGE_CACHE_MAX_GB", "0.5")
    assert cache.max_cache_bytes() == cache.GB // 2
    assert cache.max_cache_bytes(3) == 3 * cache.GB  # the flag wins
    monkeypatch.setenv("VANTAGE_CACHE_MAX_GB", "lots")
    with pytest.raises(VantageError, match="VANTAGE_CACHE_MAX_GB"):
        cache.max_cache_bytes()
    with pytest.raises(VantageError):
        cache.max_cache_bytes(-1)


def test_cache_info_and_clear_commands(filled, capsys):
    root, old, *_ = filled
    assert main(["cache", "info", "--cache-dir", str(root), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["bytes"] == 10 * MB and len(doc["entries"]) == 4 and doc["entries"][-1]["path"] == str(old)
    assert main(["cache", "info", "--cache-dir", str(root)]) == 0
    assert "4 entries" in capsys.readouterr().out
    assert main(["cache", "clear", "--cache-dir", str(root)]) == 0
    assert "removed 4 entries" in capsys.readouterr().out
    assert cache.entries(root) == [] and cache.folder_bytes(root) == 0


def test_bad_cache_cap_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VANTAGE_CACHE_MAX_GB", "-2")
    assert main(["cache", "info", "--cache-dir", str(tmp_path)]) != 0
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "VANTAGE_CACHE_MAX_GB" in err and "Traceback" not in err
