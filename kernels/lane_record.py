"""Per-lane event recording of the cooperative kernels: lane-ordered traces without a sort.

A cooperative kernel records a workgroup's events in hardware issue order, one
instruction for all lanes at a time, but the trace contract wants them grouped
by lane, each lane's in program order. Instead of staging a launch's events and
sorting them by lane afterwards, :func:`record` appends each event to its
lane's own bucket of a small, reused scratch (one bucket per lane of a
workgroup), and :func:`flush` copies the buckets, lane by lane, to the
destination arrays when the workgroup ends. One Warp thread runs the launch's
workgroups one after another (the loop is in the kernel, so the order does not
depend on how Warp schedules threads), so the destination fills in dispatch
lane order with a running cursor. The result is the stable sort by lane of the
issue-order events, with no event staged in memory that is not cache-resident:
a workgroup's buckets hold its events only.

Capacities. A bucket holds ``cap[j]`` events; a lane that needs more, or a
launch whose events exceed the destination's room, keeps counting but writes
nothing, and the launch reports what it needed (``need``, ``total``), so the
caller grows the buckets or the destination and reruns it: a trace is never
silently cut short. Lanes that record the wave-uniform instructions (the first
lane of each wave) have several times the others' events, hence per-lane
capacities.

A bucket entry is two 64-bit words (:data:`vec2ul`): the address, then ``pc | depth << 16``.
"""

from __future__ import annotations

import numpy as np
import warp as wp

#: Events of padding after each bucket, so that buckets of equal size do not start at
#: addresses a power of two apart (cache set aliasing of the lanes' write streams).
BUCKET_PAD_EVENTS = 8
#: Largest destination a launch may index (Warp indexes arrays with 32-bit ints).
MAX_DESTINATION = 2**31 - 1


#: A bucket entry: the address, then ``pc | depth << 16`` (one 16-byte access a side).
vec2ul = wp.types.vector(length=2, dtype=wp.uint64)


@wp.struct
class LaneRec:
    """Buckets of one workgroup's lanes, the destination and the launch's counters."""

    ev: wp.array(dtype=vec2ul)  # buckets
    start: wp.array(dtype=wp.int32)  # per lane slot: first event of its bucket (slot 0: destination index)
    pos: wp.array(dtype=wp.int32)  # per lane slot: next event to write (start when empty)
    end: wp.array(dtype=wp.int32)  # per lane slot: start + cap (slot 0: the destination's size)
    need: wp.array(dtype=wp.int32)  # per lane slot: most events one workgroup gave it
    total: wp.array(dtype=wp.int64)  # (1,): events of the launch, written or not
    lane0: wp.array(dtype=wp.uint32)  # (1,): the current workgroup's first lane
    dst_lane: wp.array(dtype=wp.uint32)
    dst_pc: wp.array(dtype=wp.uint16)
    dst_addr: wp.array(dtype=wp.uint64)
    dst_depth: wp.array(dtype=wp.uint8)


@wp.func
def begin(rb: LaneRec, lane0: int, cursor: wp.int64):
    """Start a workgroup whose first lane is ``lane0`` at destination index ``cursor``: its
    lane slot 0 records straight into the destination (its place is known: first)."""
    rb.start[0] = int(cursor)
    rb.pos[0] = int(cursor)
    rb.end[0] = rb.dst_addr.shape[0]
    rb.lane0[0] = wp.uint32(lane0)


@wp.func
def record(rb: LaneRec, j: int, pc: int, addr: wp.uint64, depth: int):
    """Append one event (instruction ``pc`` accessing ``addr``) to lane slot ``j``'s bucket."""
    o = rb.pos[j]
    rb.pos[j] = o + 1
    if o < rb.end[j]:
        if j == 0:
            rb.dst_addr[o] = addr
            rb.dst_pc[o] = wp.uint16(pc)
            rb.dst_depth[o] = wp.uint8(wp.min(depth, 255))
            rb.dst_lane[o] = rb.lane0[0]
        else:
            rb.ev[o] = vec2ul(addr, wp.uint64(pc) | (wp.uint64(wp.min(depth, 255)) << wp.uint64(16)))


@wp.func
def record_waves(rb: LaneRec, n_waves: int, pc: int, addr: wp.uint64, depth: int):
    """Record a wave-uniform instruction once for each of ``n_waves`` waves, by the wave's first lane."""
    for w in range(n_waves):
        record(rb, w * 64, pc, addr, depth)


@wp.func
def record_guard(rb: LaneRec, n_waves: int, pc: int, n_lanes: int, depth: int):
    """Record the wave-uniform guard ``if (lane < n_lanes)`` of each wave: its marker carries the
    wave's count of lanes with work (lanes 0 .. n_lanes - 1 of the workgroup have it)."""
    for w in range(n_waves):
        record(rb, w * 64, pc, wp.uint64(wp.clamp(n_lanes - w * 64, 0, 64)), depth)


@wp.func
def record_barrier(rb: LaneRec, barriers: int, n_waves: int, pc: int, depth: int):
    """Record a barrier in every wave, when the workgroup has barriers (``barriers`` non-zero: several
    waves; a one-wave workgroup's barrier compiles to nothing, kernels.ray_streaming.BARRIER_NOTE)."""
    if barriers != 0:
        record_waves(rb, n_waves, pc, wp.uint64(0), depth)


@wp.func
def flush(rb: LaneRec, n_lanes: int, lane0: int, cursor: wp.int64):
    """Copy lane slots ``1 .. n_lanes - 1`` to the destination after slot 0's events (already
    in place) as lanes ``lane0 + j``; empty the buckets. Returns the cursor after the
    workgroup's events (counted even when nothing fits), which is also the launch's event
    count so far (``total``)."""
    fits = bool(True)
    n = wp.int64(0)
    for j in range(n_lanes):
        c = rb.pos[j] - rb.start[j]
        rb.need[j] = wp.max(rb.need[j], c)
        if rb.pos[j] > rb.end[j]:
            fits = False
        n += wp.int64(c)
    if cursor + n > wp.int64(rb.dst_addr.shape[0]):
        fits = False
    o = int(rb.pos[0])
    for j in range(1, n_lanes):
        b = rb.start[j]
        e = rb.pos[j]
        if fits:
            lane = wp.uint32(lane0 + j)
            w = b
            while w < e:
                v = rb.ev[w]
                rb.dst_addr[o] = v[0]
                rb.dst_pc[o] = wp.uint16(v[1] & wp.uint64(0xFFFF))
                rb.dst_depth[o] = wp.uint8(v[1] >> wp.uint64(16))
                rb.dst_lane[o] = lane
                o += 1
                w += 1
        rb.pos[j] = b
    rb.total[0] = cursor + n
    return cursor + n


class LaneBuckets:
    """Host side of :class:`LaneRec`: per-lane bucket capacities, grown on demand, memory reused.

    Args:
        lanes: lane slots of a workgroup.
        caps: initial events per lane slot (``lanes`` values; slot 0's is unused: that lane
            records into the destination).
        device: Warp device.
    """

    def __init__(self, lanes: int, caps, device: str = "cpu"):
        self.lanes = int(lanes)
        self.device = device
        self.caps = np.maximum(np.asarray(caps, np.int64), 16)
        self.caps[0] = 0
        self._layout()
        self.need = wp.zeros(self.lanes, dtype=wp.int32, device=device)
        self.total = wp.zeros(1, dtype=wp.int64, device=device)
        self.lane0 = wp.zeros(1, dtype=wp.uint32, device=device)

    def _layout(self):
        size = self.caps + BUCKET_PAD_EVENTS
        start = np.concatenate([[0], np.cumsum(size)[:-1]])
        if start[-1] + size[-1] > MAX_DESTINATION:
            raise ValueError(f"lane buckets of {int(self.caps.max())} events a lane exceed 2^31 entries")
        self.ev = wp.empty(int(start[-1] + size[-1]), dtype=vec2ul, device=self.device)
        self.start = wp.array(start.astype(np.int32), dtype=wp.int32, device=self.device)
        self.pos = wp.array(start.astype(np.int32), dtype=wp.int32, device=self.device)
        self.end = wp.array((start + self.caps).astype(np.int32), dtype=wp.int32, device=self.device)

    def struct(self, dst_lane, dst_pc, dst_addr, dst_depth) -> LaneRec:
        """A :class:`LaneRec` writing to these destination arrays (views of equal length);
        counters zeroed."""
        self.need.zero_()
        self.total.zero_()
        rb = LaneRec()
        rb.ev, rb.start, rb.pos, rb.end = self.ev, self.start, self.pos, self.end
        rb.need, rb.total, rb.lane0 = self.need, self.total, self.lane0
        m = min(dst_addr.shape[0], MAX_DESTINATION)
        rb.dst_lane, rb.dst_pc, rb.dst_addr, rb.dst_depth = dst_lane[:m], dst_pc[:m], dst_addr[:m], dst_depth[:m]
        return rb

    def result(self) -> tuple[int, bool]:
        """Events of the last launch and whether every bucket held its lane's events; grows the
        buckets that did not (the caller reruns the launch)."""
        need = self.need.numpy().astype(np.int64)
        total = int(self.total.numpy()[0])
        short = need > self.caps
        short[0] = False  # slot 0 records into the destination: the caller checks its room
        if short.any():
            self.caps = np.where(short, need + need // 4 + 16, self.caps)
            self._layout()
        return total, not short.any()


def empty() -> LaneRec:
    """A :class:`LaneRec` with no room, for the kernels compiled without recording."""
    dev = "cpu"
    rb = LaneRec()
    i32 = lambda: wp.zeros(1, dtype=wp.int32, device=dev)  # noqa: E731
    rb.ev = wp.zeros(1, dtype=vec2ul, device=dev)
    rb.start, rb.pos, rb.end, rb.need = i32(), i32(), i32(), i32()
    rb.total = wp.zeros(1, dtype=wp.int64, device=dev)
    rb.lane0 = wp.zeros(1, dtype=wp.uint32, device=dev)
    rb.dst_lane = wp.zeros(1, dtype=wp.uint32, device=dev)
    rb.dst_pc = wp.zeros(1, dtype=wp.uint16, device=dev)
    rb.dst_addr = wp.zeros(1, dtype=wp.uint64, device=dev)
    rb.dst_depth = wp.zeros(1, dtype=wp.uint8, device=dev)
    return rb
