"""How much memory a recommendation may use, and the byte-bounded LRU that keeps MPIs within it.

The default budget is ``SAFE_SHARE`` of the machine's memory (the cgroup limit when one is set and smaller, as in a
container), divided among the jobs that run at once (the server's ``--workers``): on a 16 GB laptop one job gets 8 GB,
on a 23 GB machine 11.5 GB. ``--memory-gb`` overrides it. Within the budget the MPIs' in-memory LRU gets
``MPI_SHARE`` of it, at most ``MPI_CACHE_MAX_BYTES`` (renders are ordered so that consecutive poses share their MPIs:
a bigger LRU saves almost no loads) and at least enough for the MPIs one rendering blends.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from server.errors import VantageError

GIB = 1024**3
SAFE_SHARE = 0.5  # of physical memory (or of the cgroup limit), divided among the workers
MPI_SHARE = 0.25  # of the job's budget for the MPIs held in memory
MPI_CACHE_MAX_BYTES = 1 * GIB
MIN_MEMORY_GB = 0.5


def physical_memory_bytes() -> int:
    """The machine's memory, or the cgroup (v2 or v1) limit when one is set and smaller."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for limit_file in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(limit_file).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and 0 < int(text) < total:
            total = int(text)
    return int(total)


def default_memory_gb(workers: int = 1) -> float:
    """The safe share of memory for one of ``workers`` concurrent jobs, in GiB."""
    return SAFE_SHARE * physical_memory_bytes() / GIB / max(1, int(workers))


@dataclass(frozen=True)
class MemoryBudget:
    """A job's memory budget in bytes, and the part of it the MPIs may hold in memory."""

    total_bytes: int

    @classmethod
    def from_gb(cls, memory_gb: float | None = None, workers: int = 1) -> "MemoryBudget":
        gb = default_memory_gb(workers) if memory_gb is None else float(memory_gb)
        if not gb >= MIN_MEMORY_GB:  # (also NaN)
            raise VantageError(f"--memory-gb must be at least {MIN_MEMORY_GB}, got {memory_gb}")
        return cls(int(gb * GIB))

    @property
    def gb(self) -> float:
        return self.total_bytes / GIB

    def mpi_cache_bytes(self, one_mpi_bytes: int, per_render: int) -> int:
        """Bytes for the MPI LRU: its share of the budget, capped, but never fewer than one rendering's MPIs + 1."""
        share = min(int(MPI_SHARE * self.total_bytes), MPI_CACHE_MAX_BYTES)
        return max(share, (per_render + 1) * int(one_mpi_bytes))


class ByteLRU:
    """A least-recently-used mapping bounded by the total ``nbytes`` of its values (numpy arrays, or tuples of them).

    An entry bigger than the whole budget is still returned to its caller, just not kept. Thread-safe."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict = OrderedDict()
        self._sizes: dict = {}
        self.bytes = 0
        self.peak_bytes = 0
        self.hits = 0
        self.misses = 0
        self._lock = threading.Lock()

    @staticmethod
    def size_of(value) -> int:
        if isinstance(value, tuple):
            return sum(ByteLRU.size_of(v) for v in value)
        return int(getattr(value, "nbytes", 0))

    def get(self, key, default=None):
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                self.hits += 1
                return self._items[key]
            self.misses += 1
            return default

    def __setitem__(self, key, value) -> None:
        size = self.size_of(value)
        with self._lock:
            if key in self._items:
                self.bytes -= self._sizes.pop(key)
                del self._items[key]
            if size > self.max_bytes:
                return
            while self._items and self.bytes + size > self.max_bytes:
                old, _ = self._items.popitem(last=False)
                self.bytes -= self._sizes.pop(old)
            self._items[key] = value
            self._sizes[key] = size
            self.bytes += size
            self.peak_bytes = max(self.peak_bytes, self.bytes)

    def __contains__(self, key) -> bool:
        return key in self._items

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._sizes.clear()
            self.bytes = 0

    def stats(self) -> dict:
        return {
            "max_mb": round(self.max_bytes / 2**20, 1),
            "peak_mb": round(self.peak_bytes / 2**20, 1),
            "hits": self.hits,
            "misses": self.misses,
        }
