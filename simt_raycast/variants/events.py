"""Event memory of traversal runs and the two-thread chunk scheduler every runner launches with.

First writes to fresh memory are slow (page faults; about 1 GB/s on the 2-core
VM this was tuned on, against 8-10 GB/s for a copy into memory already
touched), so event memory is kept and reused: a block goes back to the cache
once nothing references it any more (numpy views keep their owning block
alive, so the block's reference count says whether a caller still holds
events made from it). Two Python threads launch a run's chunks (a CPU launch
runs on one core and releases the GIL, so two threads use both cores):
worker 0 takes chunks from the front and records straight into the result's
store, worker 1 from the back into a store of its own, whose events are
copied after worker 0's once both meet (:func:`finish_events`).
"""

from __future__ import annotations

import dataclasses
import sys
import threading

import numpy as np
import warp as wp

import kernels
from cachemodel.trace import EVENT_FIELDS, Events
from kernels import emitter

WAVE = 64  # lanes per wavefront; chunks hold whole waves so scratch slabs stay per wave

_BLOCKS: list = []
_BLOCKS_KEPT = 4  # blocks cached at most: worker 1's store, the result a caller holds, the next, a spare
_EVENT_BYTES = sum(np.dtype(d).itemsize for d in EVENT_FIELDS.values())
_lock = threading.Lock()


def _block(nbytes: int) -> np.ndarray:
    """A uint8 block of at least ``nbytes``: a cached one nobody references, else a new one."""
    with _lock:
        free = [b for b in _BLOCKS if sys.getrefcount(b) <= 3]  # _BLOCKS, ``free`` and the call's argument
        fits = [b for b in free if b.nbytes >= nbytes]
        if fits:
            return min(fits, key=lambda b: b.nbytes)
        # a free block too small for this request is too small for the ones after it (a run's slices
        # grow to a steady size after its first): dropped, not kept resident beside the new one
        small = {id(b) for b in free}
        del free
        _BLOCKS[:] = [b for b in _BLOCKS if id(b) not in small]
        blk = np.empty(nbytes, dtype=np.uint8)
        if len(_BLOCKS) < _BLOCKS_KEPT:
            _BLOCKS.append(blk)
        return blk


def release_buffers() -> None:
    """Drop the event memory kept for reuse (events a caller holds stay valid)."""
    with _lock:
        _BLOCKS.clear()
        _SLOTS.clear()


class EventStore:
    """Growable structure-of-arrays event storage in one block, with Warp views for the kernel."""

    def __init__(self, capacity: int):
        self.used = 0
        self._alloc(max(int(capacity), 1024))

    def _alloc(self, capacity: int):
        blk = _block(capacity * _EVENT_BYTES)
        capacity = blk.nbytes // _EVENT_BYTES
        self.capacity = capacity
        self.block = blk
        # widest fields first so that every field is aligned to its size
        self.field_offsets = {"addr": 0, "lane": 8 * capacity, "pc": 12 * capacity, "depth": 14 * capacity}
        self.addr = blk[:8 * capacity].view(np.uint64)
        self.lane = blk[8 * capacity:12 * capacity].view(np.uint32)
        self.pc = blk[12 * capacity:14 * capacity].view(np.uint16)
        self.depth = blk[14 * capacity:15 * capacity]
        dev = kernels.DEVICE
        self._wp = {name: wp.array(getattr(self, name), dtype=dt, device=dev, copy=False)
                    for name, dt in (("lane", wp.uint32), ("pc", wp.uint16), ("addr", wp.uint64),
                                     ("depth", wp.uint8))}
        self._cursor = wp.zeros(1, dtype=wp.int32, device=dev)

    def reserve(self, extra: int):
        """Make room for ``extra`` more events after the ``used`` ones, keeping those."""
        need = self.used + int(extra)
        if need <= self.capacity:
            return
        old = (self.lane, self.pc, self.addr, self.depth)
        self._alloc(max(need, int(self.capacity * 1.5)))
        for dst, src in zip((self.lane, self.pc, self.addr, self.depth), old):
            dst[:self.used] = src[:self.used]

    def buffers(self) -> emitter.TraceBuffers:
        """Trace buffers that append after the ``used`` events (cursor zeroed)."""
        tb = emitter.TraceBuffers()
        lo = self.used
        tb.lane, tb.pc = self._wp["lane"][lo:], self._wp["pc"][lo:]
        tb.addr, tb.depth = self._wp["addr"][lo:], self._wp["depth"][lo:]
        self._cursor.zero_()
        tb.cursor = self._cursor
        return tb

    def written(self) -> int:
        """Events the last launch on :meth:`buffers` recorded (may exceed the room it had)."""
        return int(self._cursor.numpy()[0])

    def warp_views(self, at: int) -> tuple:
        """Warp views of the ``lane``, ``pc``, ``addr`` and ``depth`` fields from event ``at`` on."""
        return tuple(self._wp[name][at:] for name in ("lane", "pc", "addr", "depth"))


# Per launching thread, the store of its chunks that do not go straight into
# the result; kept for the life of the process (see release_buffers).
_SLOTS: dict = {}
_EMPTY: dict = {}


def slot_store(key, capacity: int) -> EventStore:
    """The process's reused store for ``key`` (a launching slot), emptied; made with ``capacity`` events."""
    store = _SLOTS.get(key)
    if store is None:
        store = _SLOTS[key] = EventStore(capacity)
    store.used = 0
    return store


def empty_buffers() -> emitter.TraceBuffers:
    """Trace buffers of no room, for the untraced kernels (which never write them)."""
    if not _EMPTY:
        _EMPTY["tb"] = emitter.make_buffers(0, kernels.DEVICE)
    return _EMPTY["tb"]


def run_chunks(launch, chunk_rays: list, threads: int, progress=None) -> None:
    """Call ``launch(slot, ci)`` for every chunk ``ci``, on ``threads`` (1 or 2) Python threads.

    Worker 0 takes chunks from the front and worker 1 from the back, each on
    its own thread (a CPU launch releases the GIL, so two threads launching
    disjoint chunks use both cores), until they meet. ``progress`` is called
    with each finished chunk's ``chunk_rays``. The first error a worker raises
    stops both and is raised here, in the calling thread.
    """
    span = [0, len(chunk_rays) - 1]  # next chunk from the front, next from the back
    lock = threading.Lock()
    errors: list = []

    def take(slot: int):
        with lock:
            if span[0] > span[1]:
                return None
            ci = span[0] if slot == 0 else span[1]
            span[slot] += 1 if slot == 0 else -1
            return ci

    def worker(slot: int):
        try:
            while (ci := take(slot)) is not None:
                launch(slot, ci)
                if progress is not None:
                    with lock:
                        progress(chunk_rays[ci])
        except BaseException as exc:  # surfaced in the calling thread below
            errors.append(exc)
            with lock:
                span[0], span[1] = 1, 0  # stop the other worker

    if threads == 1:
        worker(0)
    else:
        pool = [threading.Thread(target=worker, args=(slot,)) for slot in range(threads)]
        for t in pool:
            t.start()
        for t in pool:
            t.join()
    if errors:
        raise errors[0]


def chunk_starts(n: int, chunk: int, threads: int) -> list:
    """First ray of each launch: ``chunk`` rays each, smaller where two workers meet.

    Two workers take chunks from the two ends, so the chunks in the middle are
    the last ones run: the middle eighth of them (at least two) cut into
    quarters (whole waves) shortens the time one worker waits for the other's
    last chunk, wherever near the middle they meet.
    """
    starts = list(range(0, n, chunk))
    if threads < 2 or len(starts) < 4:
        return starts
    piece = max(WAVE, -(-(chunk // 4) // WAVE) * WAVE)
    half = max(1, len(starts) // 16)
    a, b = len(starts) // 2 - half, len(starts) // 2 + half
    lo, hi = starts[a], (starts[b] if b < len(starts) else n)
    return starts[:a] + list(range(lo, hi, piece)) + starts[b:]


def finish_events(result: EventStore, side, placed: dict, n: int, lane0: int = 0) -> Events:
    """Append worker 1's chunks, in lane order, after worker 0's events; wrap the result as Events."""
    total = result.used + sum(cnt for _, cnt in placed.values())
    result.reserve(total - result.used)
    pos = result.used
    jobs = []
    for ci in sorted(placed):
        off, cnt = placed[ci]
        jobs.append((pos, off, cnt))
        pos += cnt
    # Byte spans of each field, copied with non-temporal stores (kernels.emitter.copy_spans):
    # one thread the addresses (8 of the 15 bytes), the other the rest (a launch releases the GIL).
    def spans(names):
        out = []
        for name in names:
            size = EVENT_FIELDS[name]().itemsize
            d0, s0 = result.field_offsets[name], side.field_offsets[name]
            out += [(d0 + p * size, s0 + off * size, cnt * size) for p, off, cnt in jobs]
        return out

    if jobs:
        errors = []

        def copy_addr():
            try:
                emitter.copy_spans(result.block, side.block, spans(("addr",)))
            except BaseException as exc:  # re-raised in the calling thread below
                errors.append(exc)

        helper = threading.Thread(target=copy_addr)
        helper.start()
        emitter.copy_spans(result.block, side.block, spans(("lane", "pc", "depth")))
        helper.join()
        if errors:
            raise errors[0]
    result.used = total
    if lane0:
        np.subtract(result.lane[:total], np.uint32(lane0), out=result.lane[:total])
    return checked_events(lane=result.lane[:total], pc=result.pc[:total], addr=result.addr[:total],
                           depth=result.depth[:total], n_lanes=n)


def checked_events(**values) -> Events:
    """:class:`Events` of arrays the launcher has already checked, without repeating the checks.

    Events' own checks read the whole trace on one core (the order check alone
    costs 2 to 3 ns an event, more than recording it). The launcher's events are
    in lane order by construction: chunks are placed in lane order and within a
    launch the lanes record one after the other, which
    :func:`kernels.emitter.launches_record_in_lane_order` has checked for the
    chunk size (see :func:`_launch_chunks`); dtypes and lengths are the event
    store's.
    """
    ev = object.__new__(Events)
    for f in dataclasses.fields(Events):
        if f.name in values:
            value = values[f.name]
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        elif f.default is not dataclasses.MISSING:
            value = f.default
        else:
            raise TypeError(f"Events field {f.name} has no value")
        object.__setattr__(ev, f.name, value)
    return ev
