"""The host-memory helpers: arrays on transparent huge pages (cachemodel.host)."""

from __future__ import annotations

import mmap

import numpy as np
import pytest

from cachemodel import host
from cachemodel.host import HUGE_PAGE_BYTES, HugeArena, huge_zeros


def test_arena_arrays_are_zeroed_aligned_and_disjoint():
    arena = HugeArena()
    a = arena.zeros(3, np.int64)
    b = arena.full(5, -1, np.int32)
    c = arena.zeros(1000, np.float64)
    assert a.tolist() == [0, 0, 0] and b.tolist() == [-1] * 5 and not c.any()
    addrs = [x.ctypes.data for x in (a, b, c)]
    assert all(p % HugeArena.ALIGN == 0 for p in addrs)
    # each starts past the previous one's end, so writing one never touches another
    assert addrs[1] >= addrs[0] + a.nbytes and addrs[2] >= addrs[1] + b.nbytes
    a[:] = 7
    c[:] = 2.5
    assert b.tolist() == [-1] * 5 and a.tolist() == [7] * 3


def test_arena_takes_a_new_block_when_one_is_full():
    arena = HugeArena()
    first = arena.zeros(HUGE_PAGE_BYTES // 8 - 1, np.int64)
    second = arena.zeros(16, np.int64)  # does not fit in what is left of the first block
    first[:] = 1
    assert not second.any()
    assert second.ctypes.data % HUGE_PAGE_BYTES == 0


def test_huge_zeros_is_page_aligned_when_large_and_plain_when_small():
    big = huge_zeros(HUGE_PAGE_BYTES // 4, np.float32)
    small = huge_zeros(10, np.uint64)
    assert big.shape == (HUGE_PAGE_BYTES // 4,) and big.dtype == np.float32 and not big.any()
    assert big.flags.writeable and big.flags.c_contiguous
    if hasattr(mmap, "MADV_HUGEPAGE"):
        assert big.ctypes.data % HUGE_PAGE_BYTES == 0
    assert small.base is None  # an ordinary numpy array: below a page, there is nothing to gain


def test_without_madvise_the_helpers_fall_back_to_numpy(monkeypatch):
    monkeypatch.delattr(mmap, "MADV_HUGEPAGE", raising=False)
    assert host._huge_block(HUGE_PAGE_BYTES) is None
    big = huge_zeros(HUGE_PAGE_BYTES, np.uint8)
    assert big.base is None and not big.any()
    arena = HugeArena()
    a = arena.full(4, 3, np.int16)
    assert a.tolist() == [3, 3, 3, 3]


@pytest.mark.skipif(not hasattr(mmap, "MADV_HUGEPAGE"), reason="no MADV_HUGEPAGE on this platform")
def test_the_mapping_lives_as_long_as_an_array_on_it():
    import gc

    arena = HugeArena()
    a = arena.zeros(8, np.int64)
    del arena
    gc.collect()
    a[:] = np.arange(8)  # the mapping is still there: the view holds it
    assert a.sum() == 28
