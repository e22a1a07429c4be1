"""The one trace emitter every traversal variant records through.

A variant calls :func:`emit` at each memory access and marker, inside
``if wp.static(traced):`` so that the uninstrumented kernel is compiled from
the same source with the recording removed at code generation.

Each Warp launch owns a :class:`TraceBuffers`: four event arrays (the stored
fields of the trace contract, :mod:`cachemodel.trace`) and a cursor. A lane
takes a slot with an atomic add, so within one lane slots increase in program
order; on the CPU a launch runs its threads one after the other, so events
also come out sorted by lane, and on a GPU a stable sort by lane restores the
contract's order. When the buffer is full the cursor keeps counting but
nothing is written: the caller sees ``cursor > capacity``, grows the buffer
and reruns the launch, so a trace is never silently cut short.

Two functions record an event, with the same arguments and the same effect on
contiguous buffers (those of :func:`make_buffers` and of the traversal's
event store, see :func:`is_contiguous`):

* :func:`emit`, in Warp's kernel language: each of its four stores goes through
  Warp's general array indexing (an index times the array's stride, and the
  wrap of a negative index), and the four arrays' pointers, strides and shapes
  are live across the whole traversal loop, so in the generated C++ (clang -O3)
  an event of the stackless kernel's node loop costs about 45 x86
  instructions, a third of them reloads of spilled registers.
* :func:`emit_fast`, the same steps as a native snippet on the arrays' data
  pointers: about 20 instructions an event there. The traversal kernels record
  through it; their traced / plain speed ratio depends mostly on it, since a
  stackless node visit costs only some 40 instructions of work. On the CPU the
  two wide fields (``addr``, ``lane``, 12 of the 15 bytes) are written with
  non-temporal stores: the trace is written once and read back much later, so
  it should not evict the BVH from the caches the traversal reads it from.
"""

import numpy as np
import warp as wp


@wp.struct
class TraceBuffers:
    """Event storage of one launch (structure of arrays) and its cursor."""

    lane: wp.array(dtype=wp.uint32)
    pc: wp.array(dtype=wp.uint16)
    addr: wp.array(dtype=wp.uint64)
    depth: wp.array(dtype=wp.uint8)
    cursor: wp.array(dtype=wp.int32)


@wp.func
def emit(tb: TraceBuffers, lane: int, pc: int, addr: wp.uint64, depth: int):
    """Record one event of ``lane``: instruction ``pc`` accessing ``addr``."""
    i = wp.atomic_add(tb.cursor, 0, 1)
    if i < tb.lane.shape[0]:
        tb.lane[i] = wp.uint32(lane)
        tb.pc[i] = wp.uint16(pc)
        tb.addr[i] = addr
        tb.depth[i] = wp.uint8(wp.min(depth, 255))


def make_buffers(capacity: int, device: str = "cpu") -> TraceBuffers:
    """Allocate a :class:`TraceBuffers` for ``capacity`` events."""
    tb = TraceBuffers()
    tb.lane = wp.empty(capacity, dtype=wp.uint32, device=device)
    tb.pc = wp.empty(capacity, dtype=wp.uint16, device=device)
    tb.addr = wp.empty(capacity, dtype=wp.uint64, device=device)
    tb.depth = wp.empty(capacity, dtype=wp.uint8, device=device)
    tb.cursor = wp.zeros(1, dtype=wp.int32, device=device)
    return tb


def capacity(tb: TraceBuffers) -> int:
    """Events the buffers hold."""
    return tb.lane.shape[0]


def is_contiguous(tb: TraceBuffers) -> bool:
    """Whether each array of ``tb`` is contiguous (what :func:`emit_fast` requires)."""
    return all(a.is_contiguous for a in (tb.lane, tb.pc, tb.addr, tb.depth, tb.cursor))


# The body of emit_fast in C++ (the variable names are the stub's arguments). The
# non-temporal stores are clang's builtin on the CPU; CUDA builds store plainly.
_EMIT_FAST = """
    int i = wp::atomic_add(tb.cursor.data, 1);
    if (i < tb.lane.shape[0]) {
#if defined(__CUDA_ARCH__) || defined(__CUDACC_RTC__) || !defined(__clang__)
        tb.lane.data[i] = (uint32_t)lane;
        tb.addr.data[i] = (uint64_t)addr;
#else
        __builtin_nontemporal_store((uint32_t)lane, tb.lane.data + i);
        __builtin_nontemporal_store((uint64_t)addr, tb.addr.data + i);
#endif
        tb.pc.data[i] = (uint16_t)pc;
        tb.depth.data[i] = (uint8_t)(depth < 255 ? depth : 255);
    }
"""


@wp.func_native(_EMIT_FAST)
def emit_fast(tb: TraceBuffers, lane: int, pc: int, addr: wp.uint64, depth: int):
    """:func:`emit` on contiguous buffers (see :func:`is_contiguous`), in about half its instructions."""
    ...


_CHECK_BLOCK = 1 << 16  # events each thread of the check kernel reads


@wp.func_native("""
    const uint32_t* p = lane.data;
    int wrong = 0;
    uint32_t prev = i0 > 0 ? p[i0 - 1] : lo;
    for (int i = i0; i < i1; ++i) {
        uint32_t x = p[i];
        wrong += (x < prev) | (x >= hi);
        prev = x;
    }
    return wrong;
""")
def _count_out_of_order(lane: wp.array(dtype=wp.uint32), i0: int, i1: int, lo: wp.uint32, hi: wp.uint32) -> int:
    ...


@wp.kernel(module="unique", enable_backward=False)
def _check_lanes(lane: wp.array(dtype=wp.uint32), n: int, lo: wp.uint32, hi: wp.uint32,
                 bad: wp.array(dtype=wp.int32)):
    i0 = wp.tid() * _CHECK_BLOCK
    wrong = _count_out_of_order(lane, i0, wp.min(i0 + _CHECK_BLOCK, n), lo, hi)
    if wrong > 0:
        wp.atomic_add(bad, 0, wrong)


def lanes_in_order(lane: wp.array, n: int, lo: int, hi: int) -> bool:
    """Whether the first ``n`` entries of ``lane`` are sorted and within ``lo <= lane < hi``.

    The check of the trace contract's order (events sorted by lane), in native
    code: a few tenths of a nanosecond an event, where the same check in numpy
    costs ten times as much.
    """
    if n <= 0:
        return True
    bad = wp.zeros(1, dtype=wp.int32, device=lane.device)
    wp.launch(_check_lanes, dim=-(-n // _CHECK_BLOCK), inputs=[lane, int(n), wp.uint32(lo), wp.uint32(hi), bad],
              device=lane.device)
    return int(bad.numpy()[0]) == 0


# Copies of event memory (the launcher assembling a trace from two threads' stores): every byte
# is read once and written once, much later read again, so the stores bypass the caches
# (non-temporal, 16 bytes at a time): about 1.6x numpy's copy on the 2-core VM (11.5 against
# 7.1 GB/s, one thread, 160 MB).
@wp.func_native("""
    const unsigned char* s = src.data + so;
    unsigned char* d = dst.data + dof;
    long long k = 0;
#if !defined(__CUDA_ARCH__) && !defined(__CUDACC_RTC__) && defined(__clang__)
    while (k < n && (((unsigned long long)(d + k)) & 15)) { d[k] = s[k]; ++k; }
    typedef long long v2 __attribute__((vector_size(16)));
    for (; k + 64 <= n; k += 64) {
        v2 a, b, c, e;
        __builtin_memcpy(&a, s + k, 16);
        __builtin_memcpy(&b, s + k + 16, 16);
        __builtin_memcpy(&c, s + k + 32, 16);
        __builtin_memcpy(&e, s + k + 48, 16);
        __builtin_nontemporal_store(a, (v2*)(d + k));
        __builtin_nontemporal_store(b, (v2*)(d + k + 16));
        __builtin_nontemporal_store(c, (v2*)(d + k + 32));
        __builtin_nontemporal_store(e, (v2*)(d + k + 48));
    }
#endif
    for (; k < n; ++k) d[k] = s[k];
""")
def _copy_span(dst: wp.array(dtype=wp.uint8), dof: wp.int64, src: wp.array(dtype=wp.uint8), so: wp.int64,
               n: wp.int64):
    ...


@wp.kernel(module="unique", enable_backward=False)
def _copy_spans(dst: wp.array(dtype=wp.uint8), src: wp.array(dtype=wp.uint8),
                spans: wp.array(dtype=wp.int64, ndim=2)):
    j = wp.tid()
    _copy_span(dst, spans[j, 0], src, spans[j, 1], spans[j, 2])


def copy_spans(dst, src, spans) -> None:
    """Copy byte spans between two uint8 arrays: ``dst[d:d + n] = src[s:s + n]`` for each ``(d, s, n)``.

    Args:
        dst, src: 1-d uint8 numpy arrays on the host (or Warp arrays of ``uint8``).
        spans: ``(d, s, n)`` triples, the spans disjoint in ``dst``.

    Raises:
        ValueError: a span lies outside either array.
    """
    spans = np.asarray(spans, dtype=np.int64).reshape(-1, 3)
    if not len(spans):
        return
    d, s, n = spans[:, 0], spans[:, 1], spans[:, 2]
    if (n < 0).any() or (d < 0).any() or (s < 0).any() or (d + n > len(dst)).any() or (s + n > len(src)).any():
        raise ValueError("copy_spans: a span lies outside its array")
    wd = dst if isinstance(dst, wp.array) else wp.array(dst, dtype=wp.uint8, copy=False, device="cpu")
    ws = src if isinstance(src, wp.array) else wp.array(src, dtype=wp.uint8, copy=False, device="cpu")
    wp.launch(_copy_spans, dim=len(spans), inputs=[wd, ws, wp.array(spans, dtype=wp.int64, device=wd.device)],
              device=wd.device)


@wp.kernel(module="unique", enable_backward=False)
def _probe_order(tb: TraceBuffers):
    tid = wp.tid()
    emit_fast(tb, tid, 0, wp.uint64(tid), 0)


_SERIAL: dict = {}


def launches_record_in_lane_order(dim: int, device: str = "cpu") -> bool:
    """Whether a launch of ``dim`` threads on ``device`` records its events sorted by lane.

    The trace contract's order rests on the CPU running a launch's threads one
    after the other (see the module docstring); this probe launches ``dim``
    threads that record one event each and checks the order they come out in
    (the result is kept per device for the largest ``dim`` probed). On a
    device that runs threads concurrently the answer is False, and the events
    would need a stable sort by lane.
    """
    dim = max(int(dim), 1)
    if _SERIAL.get(device, 0) >= dim:
        return True
    tb = make_buffers(dim, device)
    wp.launch(_probe_order, dim=dim, inputs=[tb], device=device)
    ok = int(tb.cursor.numpy()[0]) == dim and lanes_in_order(tb.lane, dim, 0, dim)
    if ok:
        _SERIAL[device] = dim
    return ok
