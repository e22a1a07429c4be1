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
  are live across the whole traversal loop, so in the generated C++ an event
  costs about 40 x86 instructions, a third of them reloads of spilled
  registers.
* :func:`emit_fast`, the same steps as a native snippet on the arrays' data
  pointers: about 12 instructions an event. The traversal kernels record
  through it; their traced / plain speed ratio depends mostly on it, since a
  stackless node visit costs only some 25 instructions of work. On the CPU the
  two wide fields (``addr``, ``lane``, 12 of the 15 bytes) are written with
  non-temporal stores: the trace is written once and read back much later, so
  it should not evict the BVH from the caches the traversal reads it from.
"""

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
    """:func:`emit` on contiguous buffers (see :func:`is_contiguous`), in a third of its instructions."""
    ...
