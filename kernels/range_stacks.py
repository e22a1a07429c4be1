"""What the two range-stack cooperative kernels share: ``drst`` (:mod:`kernels.drst`) and
``mbvh-stream`` (:mod:`kernels.mbvh_stream`).

Both keep ``slots`` stacks of ray ranges in one arena per workgroup (three buckets of a
binary node, or four ray stacks of a 4-wide node), pop a task (node, slot, first, count),
read its range, test each lane's ray against the node's children, append the ray to the
ranges of the children it enters and push one task per non-empty range. They differ in the
node and in the order of the pushes; this module holds their common program counters, the
program they declare and their one kernel (:func:`make_kernel`), to which each module gives
its node layout, the lane's tests of a node's children and the order of the pushes.
"""

# No ``from __future__ import annotations``: make_kernel's kernel takes its family's node
# arrays (a closure variable) as an argument type, which Warp needs as the type itself.

import warp as wp

from cachemodel.program import If, Instr, Kind, Loop, Op, Prefix, Program, Seq, Space, WaveLoop

from . import resources
from .intersect import RayPre
from .lane_record import LaneRec, record, record_barrier, record_guard, record_waves
from .ray_streaming import (APPEND_VALU_OPS, BAR_INIT, COUNTER_BYTES, FETCH_NODE, INIT_HIT, LIST_ENTRY_BYTES, LIST_INIT_G,
                            LIST_INIT_L, MAX_GROUP, POP, PUSH_ROOT, RESET_INIT, STACK_ENTRY_BYTES, STATUS_OK,
                            STATUS_OVERFLOW, StreamOut, StreamParams, finish_packet, list_addr, list_op, list_pc, open_packet,
                            open_visit, packet_start_rows, push_task, record_hit, write_entry)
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
    lane_work = Seq(list_op(LREAD_L, LREAD_G), Op(RAY_READ), Loop(Op(FETCH_TRI)),
                    If(Seq(Op(HIT_WRITE), Op(TMAX_WRITE))), *[If(Op(FIRST_ATOM + c)) for c in range(slots)])
    # a lane that writes read in this visit, so an If aligns its writes
    writes = [If(list_op(w0_l + 2 * c, w0_l + 2 * c + 1)) for c in range(slots)]
    visit = [Op(POP), Op(FETCH_NODE), Prefix(PREFIX_A, lane_work), *bar_(bar_a), Op(count_read), *writes,
             If(Seq(Op(reset), Loop(Op(push)))), *bar_(bar_b)]
    body = Seq(Op(INIT_HIT), list_op(LIST_INIT_L, LIST_INIT_G), If(Seq(Op(RESET_INIT), Op(PUSH_ROOT))),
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


@wp.func
def push_range(rb: LaneRec, traced: bool, pc: int, p: StreamParams, s: RangeScratch, sb: int, sp: int, node: int,
               slot: int, first: int, cnt: int, depth: int):
    """Lane 0 pushes the task (``node``, range ``first .. first + cnt - 1`` of slot ``slot``) at stack entry
    ``sp`` of the stack at ``sb``; with ``traced`` it records the store at ``pc``. Returns the new ``sp``."""
    return push_task(rb, traced, pc, p, sb, sp, depth, s.st_node, s.st_slot, s.st_first, s.st_cnt, node, slot, first,
                     cnt)


@wp.func
def pop_range(s: RangeScratch, sb: int, sp: int):
    """The task on top of the stack at ``sb`` of ``sp`` entries.

    Returns:
        ``(sp - 1, node, slot, first, count)``: the stack without it, and the task.
    """
    t = sp - 1
    return t, s.st_node[sb + t], s.st_slot[sb + t], s.st_first[sb + t], s.st_cnt[sb + t]


def make_kernel(traced: bool, arrays, slots: int, node_bytes: int, lane_joins, push_children):
    """The range-stack kernel of one family, with (``traced``) or without recording.

    Each workgroup of the launch runs one packet (a thread runs ``wg_per_thread`` of them in
    order when traced, kernels.lane_record): it pops a task, reads its range, lets each lane's
    ray join the ranges of the children it enters, writes the new ranges and pushes a task
    for each non-empty one, until the stack is empty or memory runs out (``STATUS_OVERFLOW``).

    Args:
        traced: record every lane's events.
        arrays: the node layout's Warp struct (``nodes``, ``depth``, ``tri_xyz``, ``tri_ids``).
        slots: ranges of a workgroup (buckets or ray stacks), at most 4.
        node_bytes: bytes of one node record (its fetch's address).
        lane_joins: ``@wp.func (rb, traced, p, bvh, s, out, nd, pre, tmin, best, j, r, slot, depth)``: lane
            ``j`` tests ray ``r`` (ray slot ``slot``) against node ``nd``'s children, runs its hit leaves
            and keeps a closer hit; returns the ranges it joins (a ``wp.vec4i`` of 0 and 1, all 0
            once the ray is done).
        push_children: ``@wp.func (rb, traced, pc, p, rays, s, nd, sb, sp, lb, r0, top, n, depth)``:
            lane 0 pushes the non-empty ranges (``n[k]`` rays from ``top[k]`` of slot ``k``) in the
            family's order, at pc ``pc`` (:func:`push_range`); returns the new stack pointer.
    """
    bar_a, count_read, w0_l, reset, push, bar_b = own_pcs(slots)

    @wp.kernel(module="unique", enable_backward=False, module_options={"optimization_level": 3})
    def range_stack_traverse(rays: Rays, bvh: arrays, p: StreamParams, rb: LaneRec, s: RangeScratch, out: StreamOut,
                             wg_per_thread: int):
        # traced: one thread runs every workgroup of the launch in order (kernels.lane_record)
        t_first = wp.tid() * wg_per_thread
        n_wg = (p.n_rays + p.group - 1) // p.group
        cursor = wp.int64(0)
        cap = p.list_cap // wp.static(slots)  # entries of one slot's ranges
        for tid in range(t_first, wp.min(t_first + wg_per_thread, n_wg)):
            wg, r0, nl, lane0 = open_packet(rb, wp.static(traced), p, rays, s.pre, s.best_t, s.best_tri, out, s.arena,
                                            tid, cursor)
            A = tid * p.list_cap
            SB = tid * p.stack_cap
            LB = tid * MAX_GROUP
            # the root's task: slot 0, entries 0 .. nl - 1 (recorded with the packet's start)
            sp = push_range(rb, False, PUSH_ROOT, p, s, SB, 0, 0, 0, 0, nl, 0)
            max_sp = int(1)
            top = wp.vec4i(nl, 0, 0, 0)  # each slot's top (the last unused): every lane keeps them alike
            max_used = nl
            visit = int(0)
            nw = (nl + 63) // 64
            status = int(STATUS_OK)
            while sp > 0 and status == STATUS_OK:
                sp, node, b, first, cnt = pop_range(s, SB, sp)
                top[b] = first  # popping a task truncates its slot's ranges to the task's start
                depth, par, cbase = open_visit(rb, wp.static(traced), p, out, bvh.depth, node, wp.static(node_bytes), sp,
                                               visit, cnt, nw)
                visit += 1
                nd = bvh.nodes[node]
                # every slot's new range may take all cnt rays
                highest = top[0]
                for k in range(1, wp.static(slots)):
                    highest = wp.max(highest, top[k])
                fits = highest + cnt <= cap
                m = wp.where(fits, cnt, 0)
                if wp.static(traced):
                    record_guard(rb, nw, PREFIX_A, m, depth)  # lanes 0 .. m-1 have an entry
                read_range(rb, wp.static(traced), p, s.arena, s.l_rid, A, LB, b * cap + first, m, wg, lane0, depth)
                n = wp.vec4i(0, 0, 0, 0)  # the rays joining each slot's new range
                for j in range(m):
                    rid = s.l_rid[LB + j]
                    r = r0 + rid
                    live, pre, tmin, best = open_lane(rays, s.pre, s.best_t, s.best_tri, out.nodes, s.l_pos,
                                                      wp.static(slots), LB + j, r, p.any_hit)
                    if not live:
                        continue  # the ray is done: it joins no range
                    joins = lane_joins(rb, wp.static(traced), p, bvh, s, out, nd, pre, tmin, best, j, r, lane0 + rid,
                                       depth)
                    for k in range(wp.static(slots)):
                        if joins[k] != 0:
                            s.l_pos[wp.static(slots) * (LB + j) + k] = n[k]
                            n[k] = n[k] + 1
                            if wp.static(traced):
                                record(rb, j, FIRST_ATOM + k, wp.uint64(cbase + 4 * k), depth)
                if wp.static(traced):
                    record_barrier(rb, p.barriers, nw, wp.static(bar_a), depth)
                    record_waves(rb, nw, wp.static(count_read), wp.uint64(cbase), depth)
                # the new ranges at their slots' tops (over the range just read, if it is its slot's)
                write_ranges(rb, wp.static(traced), p, s.arena, s.l_rid, s.l_pos, A, LB, m, wp.static(slots), cap, top,
                             wp.static(w0_l), wg, depth)
                pushes = count_nonempty(n, wp.static(slots))
                if not fits or sp + pushes > p.stack_cap:
                    status = STATUS_OVERFLOW
                    pushes = 0
                if wp.static(traced):
                    record(rb, 0, wp.static(reset), wp.uint64(p.count_off + (1 - par) * COUNTER_BYTES), depth)
                if pushes > 0:
                    sp = push_children(rb, wp.static(traced), wp.static(push), p, rays, s, nd, SB, sp, LB, r0, top, n,
                                       depth)
                    max_sp = wp.max(max_sp, sp)
                    top = top + n
                    used = int(0)
                    for k in range(wp.static(slots)):
                        used += top[k]
                    max_used = wp.max(max_used, used)
                if wp.static(traced):
                    record_barrier(rb, p.barriers, nw, wp.static(bar_b), depth)
            cursor = finish_packet(rb, wp.static(traced), out, tid, max_used, s.best_tri, s.best_t, bvh.tri_ids, r0, nl,
                                   status, max_sp, nl, lane0, cursor)

    return range_stack_traverse

