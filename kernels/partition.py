"""Bounded-memory ray partitioning [bvh2_partitioning_inplace, bvh2_partitioning_copy].

A workgroup of ``G`` lanes traces a packet of ``P`` consecutive rays (``P`` a
multiple of ``G``; by default ``P = G``) by depth-first recursion over work
items ``(record R, child k, size s)``: "partition the first ``s`` entries of
the item's ray list so that the rays meeting child ``k``'s box (stored in
``R``) come first, ``c`` of them; if child ``k`` is inner, recurse into its
child 0 with ``c``, then its child 1 with the same ``c``". At a leaf child the
``s`` rays are box-tested and those meeting it intersect its triangles; no list
is written. Children are visited in a fixed order, child 0 first.

``inplace`` keeps one list of the packet's rays and partitions its prefix in
place: the recursion permutes only the first ``c`` entries, so the sibling
finds the same rays. Unprocessed entries are ``[nk, hi)``; per block of
``m = min(G, hi - nk)`` front entries: read and test them; each wave's lane 0
adds the wave's kept and rejected counts to the two LDS counters with one
64-bit atomic, whose result is the wave's base (the in-wave exclusive prefix
sum is a ballot and ``mbcnt``, VALU work); barrier; all lanes read the totals
``a`` and ``r``; lanes read the ``min(r, U)`` entries at the end of the range
(``U = hi - nk - m`` unprocessed beyond the block) that the block's rejected
entries will overwrite, and keep them (SAVE_READ); barrier; the block's kept
entries go to ``nk + prefix``, the rejected ones to ``hi - r + ...``, the saved
end entries into the block's vacated slots from ``nk + a`` (SAVE_WRITE); lane 0
zeroes the counters; barrier; ``nk += a``, ``hi -= r``. It needs the list (4
bytes a ray) and the two counters in LDS: 4 x (rays + 2) bytes, plus the work
stack (8 bytes an item). The save and restore steps run only when a list is
longer than a block, that is for packets larger than the workgroup.

``copy`` writes each level's kept rays to a list of its own: an item whose
record lies at depth ``d`` reads list ``d`` and writes the rays meeting its
child to list ``d + 1``, which its two children read in turn; the first
child's subtree writes only deeper lists, so the sibling finds its list
intact and nothing is copied back. Memory: one list of ``P`` entries per level,
``P (max_depth + 1)`` entries (4 bytes each), bounded by the tree's depth. Per
block of ``m = min(G, s - pos)`` entries the lanes read and test their entry,
each wave's lane 0 adds the wave's kept count to the item's counter with one
LDS atomic, whose result is the wave's base in the output list, and the kept
lanes write their ray id there: no barrier inside the block loop, since the
input list is only read and every kept entry has its own slot. After the last
block, a barrier and one read of the counter give ``c``. Two counters serve
alternate items, so lane 0 zeroes the next item's one during this item and no
third barrier is needed.

Closest hit culls box tests with the ray's best distance, kept as the tmax of
its ray record in global memory (RAY_READ reads it with the ray; a closer hit
stores the hit record and the new tmax); any hit treats a ray with a hit as
rejected everywhere.

Events are recorded per lane in hardware order into per-lane buckets
(:mod:`kernels.lane_record`), copied out lane by lane when the workgroup ends,
one Warp thread running all the launch's workgroups in order when traced.
Wave-uniform work (POP, FETCH_NODE, the BLOCK and stride heads, CNT_READ,
barriers) is recorded once per wave by its first lane; the node fetch is a
vector load with one address for all lanes (its record index comes from the
LDS work stack, which the compiler cannot prove uniform). Items, blocks and
strides are wave loops, and a lane's reads in one are guarded by a uniform
PREFIX marker carrying the wave's count of lanes with an entry (LPREFIX,
BPREFIX), as in :mod:`kernels.ray_streaming`. A lane that writes or saves in a
block read in it, so those need no stamp.
"""

from __future__ import annotations

import warp as wp

from cachemodel.program import If, Instr, Kind, Loop, Op, Prefix, Program, Seq, Space, WaveLoop

from .lane_record import LaneRec, begin, flush, record, record_barrier, record_guard, record_waves
from .intersect import RayPre, intersect_leaves, precompute, ray_box
from . import resources
from .ray_streaming import (LIST_ENTRY_BYTES, STATUS_OK, STATUS_OVERFLOW, StreamOut, StreamParams, list_addr,
                            list_op, list_pc, record_leaf_triangles, store_hits)
from .stack_traversal import HIT_BYTES, NODE_BYTES, RAY_BYTES, TRI_BYTES
from .stack_traversal import Bvh2Arrays, Rays

# --- kernel resources ---------------------------------------------------------------------
# VGPRs per lane and the VALU work of the box (one slab test, charged to RAY_READ) and
# triangle tests come from the compiled OpenCL rendering (kernels/resources.toml;
# kernels/opencl/partition.cl). The small blocks below have no probe; counted, estimates:
#: The in-wave exclusive prefix sum (ballot, two mbcnt, adds) charged to CNT_ATOMIC's block.
PREFIX_VALU_OPS = 6  # estimate (no probe)
#: Write-position arithmetic of PWRITE.
POSITION_VALU_OPS = 4  # estimate (no probe)

STACK_ENTRY_BYTES = 8  #: record * 2 + child, size * 256 + level (int32 each; level: copy only)
COUNTER_BYTES = 8  #: inplace: kept, rejected; copy: the kept counters of alternate items (int32 each)
#: Largest packet: a stack entry keeps ``size * 256 + level`` in an int32.
MAX_PACKET = 4096

(INIT_HIT, LIST_INIT_L, LIST_INIT_G, PUSH_ROOT, BAR_INIT, POP, FETCH_NODE, LSTRIDE, LEAF_LREAD_L, LEAF_LREAD_G,
 TMAX_WRITE, LEAF_RAY_READ, FETCH_TRI, HIT_WRITE, LREAD_L, LREAD_G, RAY_READ, CNT_ATOMIC, BAR_1,
 CNT_READ, SAVE_READ_L, SAVE_READ_G, BAR_2, PWRITE_L, PWRITE_G, SAVE_WRITE_L, SAVE_WRITE_G, CNT_RESET, BAR_3,
 PUSH, BAR_ITEM, BLOCK, LPREFIX, BPREFIX, CNT_INIT) = range(35)


def program(name: str, inplace: bool, lds_bytes: int, waves_per_workgroup: int, strided: bool, *,
            res: resources.KernelResources) -> Program:
    """The declared program of a partitioning variant.

    Args:
        name: the variant's name.
        inplace: the in-place partition (else a list per level, see the module docstring).
        lds_bytes: LDS the workgroup allocates.
        waves_per_workgroup: waves of one workgroup.
        strided: packets longer than the workgroup (the leaf pass loops over strides).
    """
    G, L, A = Space.GLOBAL, Space.LDS, Space.NONE
    ld, stv, at, bar, mk = Kind.LOAD, Kind.STORE, Kind.ATOMIC, Kind.BARRIER, Kind.MARKER
    # one-wave workgroups have no barriers (kernels.ray_streaming.BARRIER_NOTE)
    bar_ = (lambda pc: [Op(pc)]) if waves_per_workgroup > 1 else (lambda pc: [])
    # inplace: the kept and rejected counts in one 64-bit word; copy: the item's kept count
    counter = COUNTER_BYTES if inplace else COUNTER_BYTES // 2
    rows = [
        (INIT_HIT, "INIT_HIT", stv, G, HIT_BYTES, 0),
        (LIST_INIT_L, "LIST_INIT_L", stv, L, LIST_ENTRY_BYTES, 0),
        (LIST_INIT_G, "LIST_INIT_G", stv, G, LIST_ENTRY_BYTES, 0),
        (PUSH_ROOT, "PUSH_ROOT", stv, L, 2 * STACK_ENTRY_BYTES, 0),
        (CNT_INIT, "CNT_INIT", stv, L, COUNTER_BYTES, 0),
        (BAR_INIT, "BAR_INIT", bar, A, 0, 0),
        (POP, "POP", ld, L, STACK_ENTRY_BYTES, 2),
        # a vector load with one address for every lane (see the module docstring)
        (FETCH_NODE, "FETCH_NODE", ld, G, NODE_BYTES, 0),
        (LEAF_LREAD_L, "LEAF_LREAD_L", ld, L, LIST_ENTRY_BYTES, 1),
        (LEAF_LREAD_G, "LEAF_LREAD_G", ld, G, LIST_ENTRY_BYTES, 1),
        (TMAX_WRITE, "TMAX_WRITE", stv, G, 4, 0),
        (LEAF_RAY_READ, "LEAF_RAY_READ", ld, G, RAY_BYTES, res.box_test_valu_ops),
        (FETCH_TRI, "FETCH_TRI", ld, G, TRI_BYTES, res.tri_test_valu_ops),
        (HIT_WRITE, "HIT_WRITE", stv, G, HIT_BYTES, 0),
        (LREAD_L, "LREAD_L", ld, L, LIST_ENTRY_BYTES, 1),
        (LREAD_G, "LREAD_G", ld, G, LIST_ENTRY_BYTES, 1),
        (RAY_READ, "RAY_READ", ld, G, RAY_BYTES, res.box_test_valu_ops),
        (CNT_ATOMIC, "CNT_ATOMIC", at, L, counter, PREFIX_VALU_OPS),
        (BAR_1, "BAR_1", bar, A, 0, 0),
        (CNT_READ, "CNT_READ", ld, L, counter, 2),
        (PWRITE_L, "PWRITE_L", stv, L, LIST_ENTRY_BYTES, POSITION_VALU_OPS),
        (PWRITE_G, "PWRITE_G", stv, G, LIST_ENTRY_BYTES, POSITION_VALU_OPS),
        (CNT_RESET, "CNT_RESET", stv, L, counter, 0),
        (PUSH, "PUSH", stv, L, 2 * STACK_ENTRY_BYTES, 0),
        (BAR_ITEM, "BAR_ITEM", bar, A, 0, 0),
    ]
    if inplace:
        rows += [(SAVE_READ_L, "SAVE_READ_L", ld, L, LIST_ENTRY_BYTES, 1),
                 (SAVE_READ_G, "SAVE_READ_G", ld, G, LIST_ENTRY_BYTES, 1),
                 (BAR_2, "BAR_2", bar, A, 0, 0),
                 (SAVE_WRITE_L, "SAVE_WRITE_L", stv, L, LIST_ENTRY_BYTES, 1),
                 (SAVE_WRITE_G, "SAVE_WRITE_G", stv, G, LIST_ENTRY_BYTES, 1),
                 (BAR_3, "BAR_3", bar, A, 0, 0)]
    rows += [(BLOCK, "BLOCK", mk, A, 0, 1), (LPREFIX, "LPREFIX", mk, A, 0, 1), (BPREFIX, "BPREFIX", mk, A, 0, 1)]
    if strided:
        rows.append((LSTRIDE, "LSTRIDE", mk, A, 0, 1))
    # recorded once per wave by its first lane (cachemodel.program: uniform instructions)
    uniform = {POP, FETCH_NODE, LSTRIDE, BLOCK, LPREFIX, BPREFIX, CNT_READ, BAR_1, BAR_2, BAR_3, BAR_ITEM}
    instrs = tuple(Instr(*r, uniform=r[0] in uniform) for r in rows)
    leaf_work = Seq(list_op(LEAF_LREAD_L, LEAF_LREAD_G), Op(LEAF_RAY_READ), Loop(Op(FETCH_TRI)),
                    If(Seq(Op(HIT_WRITE), Op(TMAX_WRITE))))
    leaf = WaveLoop(Seq(Op(LSTRIDE), Prefix(LPREFIX, leaf_work))) if strided else Prefix(LPREFIX, leaf_work)
    block = [Op(BLOCK), Prefix(BPREFIX, Seq(list_op(LREAD_L, LREAD_G), Op(RAY_READ))), If(Op(CNT_ATOMIC))]
    if inplace:
        block += [*bar_(BAR_1), Op(CNT_READ), If(list_op(SAVE_READ_L, SAVE_READ_G)), *bar_(BAR_2),
                  # no SYNC stamps needed after the block's reads: a lane that writes (or saves) in this
                  # block read in it, so its next write event is this block's (an If aligns it)
                  If(Seq(list_op(PWRITE_L, PWRITE_G), If(list_op(SAVE_WRITE_L, SAVE_WRITE_G)))),
                  If(Op(CNT_RESET)), *bar_(BAR_3)]
        item = [Op(POP), Op(FETCH_NODE), leaf, WaveLoop(Seq(*block))]
    else:
        # the kept lanes write their entry to the next level's list in the block that read it
        block.append(If(list_op(PWRITE_L, PWRITE_G)))
        # an inner item's kept count after its last block: a wave loop that runs once for an
        # inner item and not at all for a leaf one (its head is the wave-uniform barrier or read)
        tail = WaveLoop(Seq(*bar_(BAR_1), Op(CNT_READ)))
        item = [Op(POP), Op(FETCH_NODE), If(Op(CNT_RESET)), leaf, WaveLoop(Seq(*block)), tail]
    item += [If(Op(PUSH)), *bar_(BAR_ITEM)]
    body = Seq(Loop(Seq(Op(INIT_HIT), list_op(LIST_INIT_L, LIST_INIT_G))), If(Seq(Op(PUSH_ROOT), Op(CNT_INIT))),
               *bar_(BAR_INIT),
               WaveLoop(Seq(*item)))
    lds_per_wave = -(-lds_bytes // waves_per_workgroup)
    return Program(name, instrs, body, vgprs_per_lane=res.vgprs_per_lane, sgprs_per_wave=res.sgprs_per_wave,
                   lds_bytes_per_wave=lds_per_wave, waves_per_workgroup=waves_per_workgroup)


def capacity(inplace: bool, packet: int, max_depth: int) -> tuple[int, int]:
    """Work stack entries and list entries a packet can need.

    An inner item is replaced by its two children, so the stack holds at most
    two items per level: ``2 max_depth + 2``. ``inplace``: the list is the
    packet's rays. ``copy``: a list of the packet's size per level, read by the
    items of records at that depth (at most ``max_depth - 1``) and written by
    their parents, levels 0 to ``max_depth``: ``P (max_depth + 1)``.
    """
    return 2 * max_depth + 2, packet if inplace else packet * (max(max_depth, 1) + 1)


@wp.struct
class PartScratch:
    arena: wp.array(dtype=wp.int32)  # list_cap per workgroup
    st_rec: wp.array(dtype=wp.int32)  # record * 2 + child
    st_size: wp.array(dtype=wp.int32)
    b_rid: wp.array(dtype=wp.int32)  # group per workgroup: the block's entries
    b_keep: wp.array(dtype=wp.int32)
    b_save: wp.array(dtype=wp.int32)
    pre: wp.array(dtype=RayPre)
    best_t: wp.array(dtype=wp.float32)
    best_tri: wp.array(dtype=wp.int32)


def _make_kernel(traced: bool):
    @wp.kernel(module="unique", enable_backward=False, module_options={"optimization_level": 3})
    def partition_traverse(rays: Rays, bvh: Bvh2Arrays, p: StreamParams, rb: LaneRec, s: PartScratch,
                           out: StreamOut, wg_per_thread: int):
        # traced: one thread runs every workgroup of the launch in order, so that their
        # lane-ordered events fill the destination with a running cursor (kernels.lane_record)
        t_first = wp.tid() * wg_per_thread
        n_wg = (p.n_rays + p.packet - 1) // p.packet
        cursor = wp.int64(0)
        for tid in range(t_first, wp.min(t_first + wg_per_thread, n_wg)):
            wg = p.wg_base + tid
            r0 = tid * p.packet
            nr = wp.min(p.packet, p.n_rays - r0)
            nl = wp.min(p.group, nr)
            lane0 = p.lane_base + tid * p.group
            if wp.static(traced):
                begin(rb, lane0, cursor)
            g0 = p.ray_base_index + r0  # dispatch slot of the packet's first ray
            A = tid * p.list_cap
            SB = tid * p.stack_cap
            BB = tid * p.group
            for i in range(nr):
                r = r0 + i
                s.best_t[r] = rays.tmax[r]
                s.best_tri[r] = -1
                s.pre[r] = precompute(rays.origin[r], rays.direction[r])
                out.nodes[r] = 0
                out.tris[r] = 0
                s.arena[A + i] = i
                if wp.static(traced):
                    jl = i % p.group
                    record(rb, jl, INIT_HIT, p.hit_base + wp.uint64(g0 + i) * wp.uint64(HIT_BYTES), 0)
                    record(rb, jl, list_pc(p, i, LIST_INIT_L), list_addr(p, wg, i), 0)
            if wp.static(traced):
                record(rb, 0, PUSH_ROOT, wp.uint64(p.stack_off), 0)
                record(rb, 0, CNT_INIT, wp.uint64(p.count_off), 0)  # LDS starts undefined: zero both counters
                if p.barriers != 0:
                    for j in range(nl):
                        record(rb, j, BAR_INIT, wp.uint64(0), 0)
            # the root record's two children, child 0 on top
            s.st_rec[SB] = 1
            s.st_size[SB] = nr
            s.st_rec[SB + 1] = 0
            s.st_size[SB + 1] = nr
            sp = int(2)
            max_sp = int(2)
            max_arena = nr
            items = int(0)  # items started: copy's counters alternate between them
            nw = (nl + 63) // 64
            status = int(STATUS_OK)
            while sp > 0:
                sp -= 1
                rc = s.st_rec[SB + sp]
                size = s.st_size[SB + sp]
                rec = rc // 2
                k = rc % 2
                depth = bvh.depth[rec]
                par = items % 2
                items += 1
                if wp.static(traced):
                    record_waves(rb, nw, POP, wp.uint64(p.stack_off + sp * STACK_ENTRY_BYTES), depth)
                    record_waves(rb, nw, FETCH_NODE, p.node_base + wp.uint64(rec) * wp.uint64(NODE_BYTES), depth)
                    if p.inplace == 0:
                        # zero the next item's counter: this item's own was zeroed by the last one
                        record(rb, 0, CNT_RESET, wp.uint64(p.count_off + (1 - par) * 4), depth)
                wp.atomic_add(out.depth_visits, wp.min(depth, 255), wp.int64(1))
                wp.atomic_add(out.depth_entries, wp.min(depth, 255), wp.int64(size))
                nd = bvh.nodes[rec]
                lo = wp.where(k == 0, nd.lo0, nd.lo1)
                hi_b = wp.where(k == 0, nd.hi0, nd.hi1)
                ref = nd.link[k]
                cnt_tri = nd.link[2 + k]
                kept = int(0)
                # copy: the item reads its level's list (the depth of its record) and writes the next
                LB = wp.where(p.inplace != 0, 0, depth * p.packet)
                if ref < 0:
                    # leaf child: box-test the size rays, intersect the triangles of those that meet it
                    nst = (size + p.group - 1) // p.group
                    for stv in range(nst):
                        if wp.static(traced):
                            if p.strided != 0:
                                record_waves(rb, nw, LSTRIDE, wp.uint64(0), depth)
                        m = wp.min(p.group, size - stv * p.group)
                        if wp.static(traced):
                            record_guard(rb, nw, LPREFIX, m, depth)  # lanes 0 .. m-1 have an entry
                        for j in range(m):
                            e = LB + stv * p.group + j
                            rid = s.arena[A + e]
                            r = r0 + rid
                            if wp.static(traced):
                                record(rb, j, list_pc(p, e, LEAF_LREAD_L), list_addr(p, wg, e), depth)
                                record(rb, j, LEAF_RAY_READ,
                                       p.ray_base + wp.uint64(g0 + rid) * wp.uint64(RAY_BYTES), depth)
                            if p.any_hit != 0 and s.best_tri[r] >= 0:
                                continue
                            out.nodes[r] = out.nodes[r] + 1
                            pre = s.pre[r]
                            tmin = rays.tmin[r]
                            best = s.best_t[r]
                            if ray_box(pre, lo, hi_b, tmin, best) >= 0.0 and cnt_tri > 0:
                                best, found, tested = intersect_leaves(pre, bvh.tri_xyz, -1 - ref, cnt_tri, 0, 0, tmin,
                                                                       best, p.any_hit)
                                out.tris[r] = out.tris[r] + tested
                                if wp.static(traced):
                                    record_leaf_triangles(rb, j, FETCH_TRI, p.tri_base, -1 - ref, cnt_tri, 0, tested,
                                                          depth + 1)
                                if found >= 0:
                                    s.best_t[r] = best
                                    s.best_tri[r] = found
                                    if wp.static(traced):
                                        record(rb, j, HIT_WRITE,
                                               p.hit_base + wp.uint64(g0 + rid) * wp.uint64(HIT_BYTES), depth + 1)
                                        record(rb, j, TMAX_WRITE,
                                               p.ray_base + wp.uint64(g0 + rid) * wp.uint64(RAY_BYTES) + wp.uint64(28),
                                               depth + 1)
                elif p.inplace == 0 and LB + p.packet + size > p.list_cap:
                    status = STATUS_OVERFLOW  # no room for the next level's list (a list_entries given too small)
                else:
                    if wp.static(traced):
                        if p.strided == 0:
                            # the leaf pass's guard, issued with no lane: the uniform branch past it
                            record_waves(rb, nw, LPREFIX, wp.uint64(0), depth)
                    nk = int(0)
                    hi = size
                    pos = int(0)
                    while (p.inplace != 0 and nk < hi) or (p.inplace == 0 and pos < size):
                        start = wp.where(p.inplace != 0, nk, LB + pos)
                        m = wp.min(p.group, wp.where(p.inplace != 0, hi - nk, size - pos))
                        a = int(0)
                        if wp.static(traced):
                            record_waves(rb, nw, BLOCK, wp.uint64(0), depth)
                            record_guard(rb, nw, BPREFIX, m, depth)
                        for j in range(m):
                            e = start + j
                            rid = s.arena[A + e]
                            r = r0 + rid
                            s.b_rid[BB + j] = rid
                            keep = int(0)
                            if wp.static(traced):
                                record(rb, j, list_pc(p, e, LREAD_L), list_addr(p, wg, e), depth)
                                record(rb, j, RAY_READ, p.ray_base + wp.uint64(g0 + rid) * wp.uint64(RAY_BYTES),
                                       depth)
                            if not (p.any_hit != 0 and s.best_tri[r] >= 0):
                                out.nodes[r] = out.nodes[r] + 1
                                if ray_box(s.pre[r], lo, hi_b, rays.tmin[r], s.best_t[r]) >= 0.0:
                                    keep = 1
                            s.b_keep[BB + j] = keep
                            a += keep
                        rj = m - a
                        if wp.static(traced):
                            # each wave's lane 0 adds the wave's counts: the atomic's result is its base
                            cnt_addr = wp.where(p.inplace != 0, p.count_off, p.count_off + par * 4)
                            jw = int(0)
                            while jw < nl:
                                record(rb, jw, CNT_ATOMIC, wp.uint64(cnt_addr), depth)
                                jw += 64
                            if p.inplace != 0:
                                record_barrier(rb, p.barriers, nw, BAR_1, depth)
                                record_waves(rb, nw, CNT_READ, wp.uint64(p.count_off), depth)
                        if p.inplace != 0:
                            u = hi - nk - m
                            sv = wp.min(rj, u)
                            for j in range(sv):
                                e = hi - sv + j
                                s.b_save[BB + j] = s.arena[A + e]
                                if wp.static(traced):
                                    record(rb, j, list_pc(p, e, SAVE_READ_L), list_addr(p, wg, e), depth)
                            if wp.static(traced):
                                record_barrier(rb, p.barriers, nw, BAR_2, depth)
                            ka = int(0)
                            for j in range(m):
                                e = int(0)
                                if s.b_keep[BB + j] != 0:
                                    e = nk + ka
                                    ka += 1
                                else:
                                    e = hi - rj + (j - ka)
                                s.arena[A + e] = s.b_rid[BB + j]
                                if wp.static(traced):
                                    record(rb, j, list_pc(p, e, PWRITE_L), list_addr(p, wg, e), depth)
                                if j < sv:
                                    # the lane's saved end entry goes to a slot the block vacated
                                    e2 = nk + a + j
                                    s.arena[A + e2] = s.b_save[BB + j]
                                    if wp.static(traced):
                                        record(rb, j, list_pc(p, e2, SAVE_WRITE_L), list_addr(p, wg, e2), depth)
                            nk += a
                            hi -= rj
                            if wp.static(traced):
                                record(rb, 0, CNT_RESET, wp.uint64(p.count_off), depth)
                                record_barrier(rb, p.barriers, nw, BAR_3, depth)
                        else:
                            # the kept entries to the next level's list, from its front: nothing else moves
                            ka = int(0)
                            for j in range(m):
                                if s.b_keep[BB + j] != 0:
                                    e = LB + p.packet + nk + ka
                                    ka += 1
                                    s.arena[A + e] = s.b_rid[BB + j]
                                    if wp.static(traced):
                                        record(rb, j, list_pc(p, e, PWRITE_L), list_addr(p, wg, e), depth)
                            nk += a
                            pos += m
                    if p.inplace == 0:
                        max_arena = wp.max(max_arena, LB + p.packet + nk)
                        if wp.static(traced):
                            record_barrier(rb, p.barriers, nw, BAR_1, depth)
                            record_waves(rb, nw, CNT_READ, wp.uint64(p.count_off + par * 4), depth)
                    kept = nk
                if kept > 0:
                    if sp + 2 > p.stack_cap:
                        status = STATUS_OVERFLOW
                    else:
                        if wp.static(traced):
                            record(rb, 0, PUSH, wp.uint64(p.stack_off + sp * STACK_ENTRY_BYTES), depth)
                        s.st_rec[SB + sp] = ref * 2 + 1
                        s.st_size[SB + sp] = kept
                        s.st_rec[SB + sp + 1] = ref * 2
                        s.st_size[SB + sp + 1] = kept
                        sp += 2
                        max_sp = wp.max(max_sp, sp)
                if wp.static(traced):
                    record_barrier(rb, p.barriers, nw, BAR_ITEM, depth)
                if status != STATUS_OK:
                    break
            out.wg_arena[tid] = max_arena
            store_hits(out.tri, out.t, out.status, out.max_sp, s.best_tri, s.best_t, bvh.tri_ids, r0, nr, status,
                       max_sp)
            if wp.static(traced):
                cursor = flush(rb, nl, lane0, cursor)

    return partition_traverse


KERNEL_TRACED = _make_kernel(True)
KERNEL_PLAIN = _make_kernel(False)
