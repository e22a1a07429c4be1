"""What the two range-stack cooperative kernels share: ``drst`` (:mod:`kernels.drst`) and
``mbvh-stream`` (:mod:`kernels.mbvh_stream`).

Both keep ``slots`` stacks of ray ranges in one arena per workgroup (three buckets of a
binary node, or four ray stacks of a 4-wide node), pop a task (node, slot, first, count),
read its range, test each lane's ray against the node's children, append the ray to the
ranges of the children it enters and push one task per non-empty range. They differ in the
node and in the order of the pushes; this module holds their common program counters, the
program they declare and the Warp functions of their shared steps.
"""

from __future__ import annotations

import warp as wp

from cachemodel.program import If, Instr, Kind, Loop, Op, Prefix, Program, Seq, Space, WaveLoop

from . import resources
from .intersect import RayPre
from .lane_record import LaneRec, record
from .ray_streaming import (APPEND_VALU_OPS, BAR_INIT, COUNTER_BYTES, FETCH_NODE, INIT_HIT, LIST_ENTRY_BYTES, LIST_INIT_G,
                            LIST_INIT_L, MAX_GROUP, POP, PUSH_ROOT, RESET_INIT, STACK_ENTRY_BYTES, StreamParams, list_addr,
                            list_pc, packet_start_rows, record_hit, write_entry)
from .stack_traversal import HIT_BYTES, RAY_BYTES, TRI_BYTES, Rays

# Program counters shared by both kernels; INIT_HIT .. FETCH_NODE are those of kernels.ray_streaming.
(PREFIX_A, LREAD_L, LREAD_G, RAY_READ, FETCH_TRI, HIT_WRITE, TMAX_WRITE) = range(FETCH_NODE + 1, FETCH_NODE + 8)
#: The first pc of a kernel's own: its ``slots`` atomics, then BAR_A, COUNT_READ, the writes, RESET, PUSH, BAR_B.
FIRST_ATOM = TMAX_WRITE + 1


def own_pcs(slots: int) -> tuple[int, int, int, int, int, int]:
    """``(BAR_A, COUNT_READ, W0_L, RESET, PUSH, BAR_B)`` of a kernel with ``slots`` ranges (after its atomics)."""
    bar_a = FIRST_ATOM + slots
    w0 = bar_a + 2
    reset = w0 + 2 * slots
    return bar_a, bar_a + 1, w0, reset, reset + 1, reset + 2


def _list_op(pc_lds: int, pc_global: int):
    return If(Op(pc_lds), Op(pc_global))


def program(name: str, lds_bytes: int, waves_per_workgroup: int, *, res: resources.KernelResources, slots: int,
            node_bytes: int, atom_name: str, ray_read_valu_ops: int, reset_valu_ops: int) -> Program:
    """The declared program of a range-stack kernel.

    Args:
        name: the variant's name.
        lds_bytes: LDS the workgroup allocates (task stack, counters, in-LDS range entries).
        waves_per_workgroup: waves of one workgroup; barriers only beyond one.
        res: the kernel's resources (register counts, box and triangle test work).
        slots: ranges a visit may append to (buckets or ray stacks), one atomic and one write each.
        node_bytes: the node record, fetched with one vector load for all lanes.
        atom_name: the atomics' names, ``f"{atom_name}{c}"`` for slot ``c``.
        ray_read_valu_ops: VALU work charged to the ray read (the box tests and what decides the order).
        reset_valu_ops: VALU work charged to lane 0's counter reset (its child order, if any).
    """
    bar_a, count_read, w0_l, reset, push, bar_b = own_pcs(slots)
    bar_ = (lambda pc: [Op(pc)]) if waves_per_workgroup > 1 else (lambda pc: [])
    G, L, A = Space.GLOBAL, Space.LDS, Space.NONE
    ld, stv, at, bar, mk = Kind.LOAD, Kind.STORE, Kind.ATOMIC, Kind.BARRIER, Kind.MARKER
    rows = [
        *packet_start_rows(node_bytes),
        (PREFIX_A, "PREFIX_A", mk, A, 0, 1),
        (LREAD_L, "LREAD_L", ld, L, LIST_ENTRY_BYTES, 1),
        (LREAD_G, "LREAD_G", ld, G, LIST_ENTRY_BYTES, 1),
        (RAY_READ, "RAY_READ", ld, G, RAY_BYTES, ray_read_valu_ops),
        (FETCH_TRI, "FETCH_TRI", ld, G, TRI_BYTES, res.tri_test_valu_ops),
        (HIT_WRITE, "HIT_WRITE", stv, G, HIT_BYTES, 0),
        (TMAX_WRITE, "TMAX_WRITE", stv, G, 4, 0),
        *[(FIRST_ATOM + c, f"{atom_name}{c}", at, L, 4, APPEND_VALU_OPS) for c in range(slots)],
        (bar_a, "BAR_A", bar, A, 0, 0),
        (count_read, "COUNT_READ", ld, L, COUNTER_BYTES, 4),
        *[(w0_l + 2 * c + g, f"W{c}_{'G' if g else 'L'}", stv, G if g else L, LIST_ENTRY_BYTES, 0)
          for c in range(slots) for g in (0, 1)],
        (reset, "RESET", stv, L, COUNTER_BYTES, reset_valu_ops),
        (push, "PUSH", stv, L, STACK_ENTRY_BYTES, 0),
        (bar_b, "BAR_B", bar, A, 0, 0),
    ]
    uniform = {POP, FETCH_NODE, PREFIX_A, count_read, bar_a, bar_b}
    instrs = tuple(Instr(*r, uniform=r[0] in uniform) for r in rows)
    lane_work = Seq(_list_op(LREAD_L, LREAD_G), Op(RAY_READ), Loop(Op(FETCH_TRI)),
                    If(Seq(Op(HIT_WRITE), Op(TMAX_WRITE))), *[If(Op(FIRST_ATOM + c)) for c in range(slots)])
    # a lane that writes read in this visit, so an If aligns its writes
    writes = [If(_list_op(w0_l + 2 * c, w0_l + 2 * c + 1)) for c in range(slots)]
    visit = [Op(POP), Op(FETCH_NODE), Prefix(PREFIX_A, lane_work), *bar_(bar_a), Op(count_read), *writes,
             If(Seq(Op(reset), Loop(Op(push)))), *bar_(bar_b)]
    body = Seq(Op(INIT_HIT), _list_op(LIST_INIT_L, LIST_INIT_G), If(Seq(Op(RESET_INIT), Op(PUSH_ROOT))),
               *bar_(BAR_INIT), WaveLoop(Seq(*visit)))
    return Program(name, instrs, body, vgprs_per_lane=res.vgprs_per_lane, sgprs_per_wave=res.sgprs_per_wave,
                   lds_bytes_per_wave=-(-lds_bytes // waves_per_workgroup), waves_per_workgroup=waves_per_workgroup)


@wp.struct
class RangeScratch:
    """Per-workgroup working memory of a range-stack kernel."""

    arena: wp.array(dtype=wp.int32)  # list_cap per workgroup: the slots' ranges, list_cap / slots each
    st_node: wp.array(dtype=wp.int32)  # stack_cap per workgroup: the tasks
    st_slot: wp.array(dtype=wp.int32)
    st_first: wp.array(dtype=wp.int32)
    st_cnt: wp.array(dtype=wp.int32)
    l_rid: wp.array(dtype=wp.int32)  # MAX_GROUP per workgroup: the lane's ray id this visit
    l_pos: wp.array(dtype=wp.int32)  # slots MAX_GROUP per workgroup: its place in each new range, -1 none
    pre: wp.array(dtype=RayPre)  # per ray of the launch
    best_t: wp.array(dtype=wp.float32)
    best_tri: wp.array(dtype=wp.int32)


def make_scratch(slots: int, n_wg: int, list_cap: int, stack_cap: int, chunk: int, device) -> RangeScratch:
    """Working memory for ``n_wg`` workgroups of a launch of ``chunk`` rays, ``slots`` ranges a visit.

    Args:
        slots: ranges a visit may append to (buckets or ray stacks).
        n_wg: workgroups of the launch.
        list_cap: arena entries of one workgroup.
        stack_cap: task stack entries of one workgroup.
        chunk: rays of the launch.
        device: the Warp device.
    """
    i32 = lambda n: wp.empty(max(n, 1), dtype=wp.int32, device=device)  # noqa: E731
    s = RangeScratch()
    s.arena = i32(n_wg * list_cap)
    s.st_node, s.st_slot, s.st_first, s.st_cnt = (i32(n_wg * stack_cap) for _ in range(4))
    s.l_rid = i32(n_wg * MAX_GROUP)
    s.l_pos = i32(n_wg * slots * MAX_GROUP)
    s.pre = wp.empty(chunk, dtype=RayPre, device=device)
    s.best_t = wp.empty(chunk, dtype=wp.float32, device=device)
    s.best_tri = i32(chunk)
    return s


@wp.func
def read_range(rb: LaneRec, traced: bool, p: StreamParams, arena: wp.array(dtype=wp.int32),
               l_rid: wp.array(dtype=wp.int32), a0: int, lb: int, e0: int, m: int, wg: int, lane0: int, depth: int):
    """Read a task's ``m`` entries, arena entries ``e0 ..`` of the workgroup at ``a0``, to the lanes' ray ids.

    Every lane's entry and ray record are read before any lane tests (one wave instruction
    each); with ``traced`` lane ``j`` records both reads.
    """
    for j in range(m):
        e = e0 + j
        rid = arena[a0 + e]
        l_rid[lb + j] = rid
        if traced:
            record(rb, j, list_pc(p, e, LREAD_L), list_addr(p, wg, e), depth)
            record(rb, j, RAY_READ, p.ray_base + wp.uint64(lane0 + rid) * wp.uint64(RAY_BYTES), depth)


@wp.func
def open_lane(rays: Rays, pre: wp.array(dtype=RayPre), best_t: wp.array(dtype=wp.float32),
              best_tri: wp.array(dtype=wp.int32), nodes: wp.array(dtype=wp.int32), l_pos: wp.array(dtype=wp.int32),
              slots: int, lane_slot: int, r: int, any_hit: int):
    """Start a lane's tests of ray ``r``: it has joined none of the ``slots`` ranges yet.

    Returns:
        ``(live, pre, tmin, best)``: whether the ray is still searching (with ``any_hit`` a
        ray with a hit is done and joins no range), counted as a node visit when it is, and
        its precomputed reciprocals, ``tmin`` and best distance so far.
    """
    for k in range(slots):
        l_pos[slots * lane_slot + k] = -1
    live = not (any_hit != 0 and best_tri[r] >= 0)
    if live:
        nodes[r] = nodes[r] + 1
    return live, pre[r], rays.tmin[r], best_t[r]


@wp.func
def keep_hit(rb: LaneRec, traced: bool, p: StreamParams, j: int, slot: int, depth: int,
             best_t: wp.array(dtype=wp.float32), best_tri: wp.array(dtype=wp.int32), r: int, best: float, found: int):
    """Store ray ``r``'s new nearest hit (distance ``best``, leaf-order triangle ``found``); with
    ``traced`` lane ``j`` records its hit record's and its ray's ``tmax`` writes (ray slot ``slot``)."""
    best_t[r] = best
    best_tri[r] = found
    if traced:
        record_hit(rb, j, HIT_WRITE, TMAX_WRITE, p.hit_base, p.ray_base, slot, depth)


@wp.func
def write_ranges(rb: LaneRec, traced: bool, p: StreamParams, arena: wp.array(dtype=wp.int32),
                 l_rid: wp.array(dtype=wp.int32), l_pos: wp.array(dtype=wp.int32), a0: int, lb: int, m: int,
                 slots: int, cap: int, top: wp.vec4i, pc_w0: int, wg: int, depth: int):
    """Write the visit's new ranges: each lane's ray id at its place in every range it joined.

    Range ``k`` (``cap`` entries) starts at ``k * cap`` and grows from its top ``top[k]``,
    over the range just read if that is its own; with ``traced`` lane ``j`` records each
    write at pc ``pc_w0 + 2 k`` (its LDS form, the global one next).
    """
    for j in range(m):
        rid = l_rid[lb + j]
        for k in range(slots):
            pos = l_pos[slots * (lb + j) + k]
            if pos >= 0:
                write_entry(rb, traced, p, arena, a0, wg, j, k * cap + top[k] + pos, rid, pc_w0 + 2 * k, depth)


@wp.func
def count_nonempty(n: wp.vec4i, slots: int):
    """How many of the first ``slots`` counts are positive: the tasks a visit pushes."""
    pushes = int(0)
    for c in range(slots):
        if n[c] > 0:
            pushes += 1
    return pushes
