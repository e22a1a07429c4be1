"""The machine the simulation runs on: how much memory it may use, and how it is paged.

A request (a ray set, a slice of events, a hardware description's simulator
state) is refused before any work when it would need more than this, so a
user sees both figures at once instead of a ``MemoryError`` (or the kernel's
OOM killer) minutes later. The event simulation's state and instruction store
are asked for transparent huge pages (:class:`HugeArena`, :func:`huge_zeros`),
as its loop reads them at random.
"""

from __future__ import annotations

import mmap
import os

import numpy as np

#: cgroup files that may cap this process's memory below the machine's (v2, then v1).
CGROUP_LIMITS = ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes")


def machine_memory_bytes() -> int:
    """Physical memory this process may use: the machine's, or a smaller cgroup limit."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for path in CGROUP_LIMITS:
        try:
            with open(path) as f:
                text = f.read().strip()
        except OSError:
            continue
        if text.isdigit():  # "max" (no limit) is not
            total = min(total, int(text))
    return int(total)


#: x86-64's transparent huge page: 2 MiB (Linux, Documentation/admin-guide/mm/transhuge.rst). The event
#: simulation reads its cache state and each resident wave's instruction stream at random, so on 4 KiB pages
#: nearly every access needs a page walk (measured: the partitioning kernel's event loop ~25% faster with
#: its memory on huge pages).
HUGE_PAGE_BYTES = 2 << 20


def _huge_block(nbytes: int) -> np.ndarray | None:
    """Zeroed bytes on memory advised for transparent huge pages (2 MiB aligned), or None where the
    platform cannot advise it (no ``MADV_HUGEPAGE``: macOS, Windows), so the caller falls back to numpy."""
    advice = getattr(mmap, "MADV_HUGEPAGE", None)
    if advice is None:
        return None
    # private: a shared anonymous map is shmem, which transparent huge pages leave alone by default
    region = mmap.mmap(-1, nbytes + HUGE_PAGE_BYTES, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    raw = np.frombuffer(region, np.uint8)
    start = (-raw.ctypes.data) % HUGE_PAGE_BYTES
    try:
        region.madvise(advice, start, nbytes)
    except OSError:  # THP compiled out of this kernel: ordinary pages, still correct
        pass
    return raw[start:start + nbytes]


def huge_zeros(n: int, dtype) -> np.ndarray:
    """A zeroed 1-D array, on transparent huge pages where it is large enough to fill one."""
    dtype = np.dtype(dtype)
    nbytes = int(n) * dtype.itemsize
    block = _huge_block(nbytes) if nbytes >= HUGE_PAGE_BYTES else None
    return np.zeros(n, dtype) if block is None else block.view(dtype)


class HugeArena:
    """Small arrays packed together on transparent huge pages: the state a native loop reads at random.

    Each array starts on a 64-byte boundary (a host cache line); blocks are taken as needed, each at
    least :data:`HUGE_PAGE_BYTES`. The arrays live as long as any of them is referenced.
    """

    ALIGN = 64

    def __init__(self):
        self._block: np.ndarray | None = None
        self._used = 0

    def zeros(self, n: int, dtype) -> np.ndarray:
        """A zeroed array of ``n`` elements."""
        dtype = np.dtype(dtype)
        nbytes = max(int(n) * dtype.itemsize, 1)
        if self._block is None or self._used + nbytes > len(self._block):
            self._block = _huge_block(max(nbytes, HUGE_PAGE_BYTES))
            self._used = 0
            if self._block is None:
                return np.zeros(n, dtype)
        a = self._block[self._used:self._used + int(n) * dtype.itemsize].view(dtype)
        self._used += -(-nbytes // self.ALIGN) * self.ALIGN
        return a

    def full(self, n: int, value, dtype) -> np.ndarray:
        """An array of ``n`` elements, each ``value``."""
        a = self.zeros(n, dtype)
        a[:] = value
        return a
