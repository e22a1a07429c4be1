"""Dynamic ray stream traversal [DRST; Barringer and Akenine-Moller, ACM TOG 33(4), 2014].

Large ray packets traverse the BVH together while each ray keeps its own
traversal order: a node's rays are split into three *buckets*, one a traversal
order, and every bucket is a stack of ray ranges [the code released with the
paper, ``bvh2_intersector_stream.cpp``, as bundled in jbarczak/BRay's Embree 2.0
tree; see the research notes, section 2.2]:

* bucket 0: the ray meets the left child and visits it first;
* bucket 1: the ray meets the right child (either order);
* bucket 2: the ray meets the left child and visits it second (it meets both
  and enters the right box first).

A visit pushes (left, bucket 2), (right, bucket 1), (left, bucket 0), each only
when non-empty, so (left, 0) is popped first, then (right, 1), then (left, 2):
a left-first ray visits left then right, a right-first ray right then left.
Popping a range truncates its bucket to the range's start, so each bucket is a
stack of ranges, the children's ranges written over the parent's.

Binary tree, not the 4-wide one. The released code's BVH4 traversal treats a
4-wide node as the two pairs of the binary split it was collapsed from and
applies the binary rule to each (nine buckets, three binary decisions): the
algorithm's unit is the binary decision, and the 4-wide form exists to fill a
CPU's 4- and 8-wide SIMD with one ray's four box tests. A GPU lane tests its
ray's boxes one after another, so the 4-wide form would only move the same
decisions into one visit. On the binary 64-byte node DRST differs from the
other cooperative variants (:mod:`kernels.ray_streaming`) only in its order
scheme, which is what the comparison is about; the 4-wide tree has its own
variant (:mod:`kernels.mbvh_stream`).

On a GPU workgroup (as :mod:`kernels.ray_streaming`: one ray slot per lane,
one Warp thread per workgroup, events recorded per lane in issue order, wave-
uniform work once per wave)::

    POP u          the task (node, bucket, first, count): LDS, one address
    FETCH_NODE u   the node record: a vector load with one address for all lanes
    PREFIX_A u     lanes j < count:
      LREAD          entry first + j of the bucket (LDS, or global past the budget)
      RAY_READ       the ray record (origin, tmin, direction, best distance as tmax), box tests
      FETCH_TRI*     the triangles of hit leaf children
      HIT_WRITE TMAX_WRITE  a closer hit
      ATOM_B0..2     LDS atomics: the ray's place in each bucket it joins
    [BAR_A u]      barrier (several waves only)
    COUNT_READ u   the three counts (LDS, one address)
    W0 W1 W2       the ray ids to the buckets' new ranges (after the barrier: a range is
                   written over the one being read)
    RESET PUSH*    lane 0: zero the other counter block, push the non-empty tasks
    [BAR_B u]

Each bucket's top is kept by every lane alike (it follows from the counts all
lanes read). The entry distance decides the order, as in the released code
(right first iff the ray enters the right box before the left one, ties left).
The released code switches a range of fewer than 8 rays to single-ray
traversal with a private stack; on a GPU that is another kernel (a per-lane
stack, the LDS budget of ``stack-lds``), so the variant keeps streaming to the
leaves and measures the bucket scheme alone. Any hit: a ray with a hit gets an
empty interval (tmax -inf, the released code's occlusion trick), so it misses
every box from its next read on.

Memory, bounded by the tree's depth ``D`` (the deepest record): a visit adds at
most one range to each bucket and a bucket holds at most one pending range a
level, so a bucket needs ``P (D + 2)`` entries for a packet of ``P`` rays, and
the task stack ``2 D + 3`` entries (two pending a level). A packet that would
exceed either ends with ``STATUS_OVERFLOW``, never a clipped list.
"""

from __future__ import annotations

import warp as wp

from cachemodel.program import If, Instr, Kind, Loop, Op, Prefix, Program, Seq, Space, WaveLoop

from . import resources
from .intersect import RayPre, precompute, ray_box, ray_triangle_at
from .lane_record import LaneRec, begin, flush, record, record_barrier, record_guard, record_waves
from .ray_streaming import (COUNTER_BYTES, LIST_ENTRY_BYTES, MAX_GROUP, STACK_ENTRY_BYTES, STATUS_OK, STATUS_OVERFLOW,
                            StreamOut, StreamParams, list_addr, list_pc, store_hits)
from .stack_traversal import HIT_BYTES, NODE_BYTES, RAY_BYTES, TRI_BYTES, Bvh2Arrays, Rays, hit_children

#: Buckets: one a traversal order (module docstring).
BUCKETS = 3
#: VALU work of the bucket choice beside the box test (compare the entry distances, three flags).
ORDER_VALU_OPS = 4  # estimate (no probe)
#: VALU work of an append (position and address), charged to its atomic.
APPEND_VALU_OPS = 3  # estimate (no probe)

(INIT_HIT, LIST_INIT_L, LIST_INIT_G, RESET_INIT, PUSH_ROOT, BAR_INIT, POP, FETCH_NODE, PREFIX_A, LREAD_L, LREAD_G,
 RAY_READ, FETCH_TRI, HIT_WRITE, TMAX_WRITE, ATOM_B0, ATOM_B1, ATOM_B2, BAR_A, COUNT_READ, W0_L, W0_G, W1_L, W1_G,
 W2_L, W2_G, RESET, PUSH, BAR_B) = range(29)


def _list_op(pc_lds: int, pc_global: int):
    return If(Op(pc_lds), Op(pc_global))


def program(name: str, lds_bytes: int, waves_per_workgroup: int, *, res: resources.KernelResources) -> Program:
    """The declared program of ``drst``.

    Args:
        name: the variant's name.
        lds_bytes: LDS the workgroup allocates (stack, counters, in-LDS bucket entries).
        waves_per_workgroup: waves of one workgroup; barriers only beyond one.
    """
    bar_ = (lambda pc: [Op(pc)]) if waves_per_workgroup > 1 else (lambda pc: [])
    G, L, A = Space.GLOBAL, Space.LDS, Space.NONE
    ld, stv, at, bar, mk = Kind.LOAD, Kind.STORE, Kind.ATOMIC, Kind.BARRIER, Kind.MARKER
    rows = [
        (INIT_HIT, "INIT_HIT", stv, G, HIT_BYTES, 0),
        (LIST_INIT_L, "LIST_INIT_L", stv, L, LIST_ENTRY_BYTES, 0),
        (LIST_INIT_G, "LIST_INIT_G", stv, G, LIST_ENTRY_BYTES, 0),
        (RESET_INIT, "RESET_INIT", stv, L, 2 * COUNTER_BYTES, 0),
        (PUSH_ROOT, "PUSH_ROOT", stv, L, STACK_ENTRY_BYTES, 0),
        (BAR_INIT, "BAR_INIT", bar, A, 0, 0),
        (POP, "POP", ld, L, STACK_ENTRY_BYTES, 2),
        # a vector load with one address for every lane (its index comes from LDS)
        (FETCH_NODE, "FETCH_NODE", ld, G, NODE_BYTES, 0),
        (PREFIX_A, "PREFIX_A", mk, A, 0, 1),
        (LREAD_L, "LREAD_L", ld, L, LIST_ENTRY_BYTES, 1),
        (LREAD_G, "LREAD_G", ld, G, LIST_ENTRY_BYTES, 1),
        (RAY_READ, "RAY_READ", ld, G, RAY_BYTES, res.box_test_valu_ops + ORDER_VALU_OPS),
        (FETCH_TRI, "FETCH_TRI", ld, G, TRI_BYTES, res.tri_test_valu_ops),
        (HIT_WRITE, "HIT_WRITE", stv, G, HIT_BYTES, 0),
        (TMAX_WRITE, "TMAX_WRITE", stv, G, 4, 0),
        (ATOM_B0, "ATOM_B0", at, L, 4, APPEND_VALU_OPS),
        (ATOM_B1, "ATOM_B1", at, L, 4, APPEND_VALU_OPS),
        (ATOM_B2, "ATOM_B2", at, L, 4, APPEND_VALU_OPS),
        (BAR_A, "BAR_A", bar, A, 0, 0),
        (COUNT_READ, "COUNT_READ", ld, L, COUNTER_BYTES, 4),
        (W0_L, "W0_L", stv, L, LIST_ENTRY_BYTES, 0), (W0_G, "W0_G", stv, G, LIST_ENTRY_BYTES, 0),
        (W1_L, "W1_L", stv, L, LIST_ENTRY_BYTES, 0), (W1_G, "W1_G", stv, G, LIST_ENTRY_BYTES, 0),
        (W2_L, "W2_L", stv, L, LIST_ENTRY_BYTES, 0), (W2_G, "W2_G", stv, G, LIST_ENTRY_BYTES, 0),
        (RESET, "RESET", stv, L, COUNTER_BYTES, 0),
        (PUSH, "PUSH", stv, L, STACK_ENTRY_BYTES, 0),
        (BAR_B, "BAR_B", bar, A, 0, 0),
    ]
    uniform = {POP, FETCH_NODE, PREFIX_A, COUNT_READ, BAR_A, BAR_B}
    instrs = tuple(Instr(*r, uniform=r[0] in uniform) for r in rows)
    lane_work = Seq(_list_op(LREAD_L, LREAD_G), Op(RAY_READ), Loop(Op(FETCH_TRI)),
                    If(Seq(Op(HIT_WRITE), Op(TMAX_WRITE))), If(Op(ATOM_B0)), If(Op(ATOM_B1)), If(Op(ATOM_B2)))
    # a lane that writes read in this visit, so an If aligns its writes
    writes = [If(_list_op(W0_L, W0_G)), If(_list_op(W1_L, W1_G)), If(_list_op(W2_L, W2_G))]
    visit = [Op(POP), Op(FETCH_NODE), Prefix(PREFIX_A, lane_work), *bar_(BAR_A), Op(COUNT_READ), *writes,
             If(Seq(Op(RESET), Loop(Op(PUSH)))), *bar_(BAR_B)]
    body = Seq(Op(INIT_HIT), _list_op(LIST_INIT_L, LIST_INIT_G), If(Seq(Op(RESET_INIT), Op(PUSH_ROOT))),
               *bar_(BAR_INIT), WaveLoop(Seq(*visit)))
    return Program(name, instrs, body, vgprs_per_lane=res.vgprs_per_lane, sgprs_per_wave=res.sgprs_per_wave,
                   lds_bytes_per_wave=-(-lds_bytes // waves_per_workgroup), waves_per_workgroup=waves_per_workgroup)


def capacity(group: int, max_depth: int) -> tuple[int, int]:
    """Task stack entries and bucket arena entries (three buckets) a packet of ``group`` rays can need.

    ``max_depth`` is the deepest record's depth ``D``: a bucket holds at most one pending
    range a level plus the visit's new one, ``group (D + 2)`` entries; the stack two pending
    tasks a level and the three a visit pushes, ``2 D + 3``.
    """
    return 2 * max_depth + 3, BUCKETS * group * (max_depth + 2)


@wp.struct
class DrstScratch:
    """Per-workgroup working memory."""

    arena: wp.array(dtype=wp.int32)  # list_cap per workgroup: the three buckets, list_cap / 3 each
    st_node: wp.array(dtype=wp.int32)  # stack_cap per workgroup
    st_bucket: wp.array(dtype=wp.int32)
    st_first: wp.array(dtype=wp.int32)
    st_cnt: wp.array(dtype=wp.int32)
    l_rid: wp.array(dtype=wp.int32)  # MAX_GROUP per workgroup: the lane's ray id this visit
    l_pos: wp.array(dtype=wp.int32)  # 3 MAX_GROUP per workgroup: its place in each bucket, -1 none
    pre: wp.array(dtype=RayPre)  # per ray of the launch
    best_t: wp.array(dtype=wp.float32)
    best_tri: wp.array(dtype=wp.int32)


def make_scratch(n_wg: int, list_cap: int, stack_cap: int, chunk: int, device) -> DrstScratch:
    """Working memory for ``n_wg`` workgroups of a launch of ``chunk`` rays."""
    i32 = lambda n: wp.empty(max(n, 1), dtype=wp.int32, device=device)  # noqa: E731
    s = DrstScratch()
    s.arena = i32(n_wg * list_cap)
    s.st_node, s.st_bucket, s.st_first, s.st_cnt = (i32(n_wg * stack_cap) for _ in range(4))
    s.l_rid = i32(n_wg * MAX_GROUP)
    s.l_pos = i32(n_wg * BUCKETS * MAX_GROUP)
    s.pre = wp.empty(chunk, dtype=RayPre, device=device)
    s.best_t = wp.empty(chunk, dtype=wp.float32, device=device)
    s.best_tri = i32(chunk)
    return s


def _make_kernel(traced: bool):
    @wp.kernel(module="unique", enable_backward=False, module_options={"optimization_level": 3})
    def drst_traverse(rays: Rays, bvh: Bvh2Arrays, p: StreamParams, rb: LaneRec, s: DrstScratch, out: StreamOut,
                      wg_per_thread: int):
        # traced: one thread runs every workgroup of the launch in order (kernels.lane_record)
        t_first = wp.tid() * wg_per_thread
        n_wg = (p.n_rays + p.group - 1) // p.group
        cursor = wp.int64(0)
        cb_cap = p.list_cap // 3  # entries of one bucket
        for tid in range(t_first, wp.min(t_first + wg_per_thread, n_wg)):
            wg = p.wg_base + tid
            r0 = tid * p.group
            nl = wp.min(p.group, p.n_rays - r0)
            lane0 = p.lane_base + r0
            if wp.static(traced):
                begin(rb, lane0, cursor)
            A = tid * p.list_cap
            SB = tid * p.stack_cap
            LB = tid * MAX_GROUP
            for j in range(nl):
                r = r0 + j
                s.best_t[r] = rays.tmax[r]
                s.best_tri[r] = -1
                s.pre[r] = precompute(rays.origin[r], rays.direction[r])
                out.nodes[r] = 0
                out.tris[r] = 0
                s.arena[A + j] = j  # the root's range: bucket 0, entries 0 .. nl - 1
                if wp.static(traced):
                    record(rb, j, INIT_HIT, p.hit_base + wp.uint64(lane0 + j) * wp.uint64(HIT_BYTES), 0)
                    record(rb, j, list_pc(p, j, LIST_INIT_L), list_addr(p, wg, j), 0)
            if wp.static(traced):
                record(rb, 0, RESET_INIT, wp.uint64(p.count_off), 0)
                record(rb, 0, PUSH_ROOT, wp.uint64(p.stack_off), 0)
                if p.barriers != 0:
                    for j in range(nl):
                        record(rb, j, BAR_INIT, wp.uint64(0), 0)
            s.st_node[SB] = 0
            s.st_bucket[SB] = 0
            s.st_first[SB] = 0
            s.st_cnt[SB] = nl
            sp = int(1)
            max_sp = int(1)
            top0 = nl  # each bucket's top: every lane keeps them alike
            top1 = int(0)
            top2 = int(0)
            max_used = nl
            visit = int(0)
            nw = (nl + 63) // 64
            status = int(STATUS_OK)
            while sp > 0:
                sp -= 1
                node = s.st_node[SB + sp]
                b = s.st_bucket[SB + sp]
                first = s.st_first[SB + sp]
                cnt = s.st_cnt[SB + sp]
                # popping a range truncates its bucket to the range's start
                if b == 0:
                    top0 = first
                elif b == 1:
                    top1 = first
                else:
                    top2 = first
                depth = bvh.depth[node]
                par = visit % 2
                visit += 1
                cbase = p.count_off + par * COUNTER_BYTES
                if wp.static(traced):
                    record_waves(rb, nw, POP, wp.uint64(p.stack_off + sp * STACK_ENTRY_BYTES), depth)
                    record_waves(rb, nw, FETCH_NODE, p.node_base + wp.uint64(node) * wp.uint64(NODE_BYTES), depth)
                wp.atomic_add(out.depth_visits, wp.min(depth, 255), wp.int64(1))
                wp.atomic_add(out.depth_entries, wp.min(depth, 255), wp.int64(cnt))
                nd = bvh.nodes[node]
                ref0 = nd.link[0]
                ref1 = nd.link[1]
                # every bucket's new range may take all cnt rays
                fits = wp.max(wp.max(top0, top1), top2) + cnt <= cb_cap
                m = wp.where(fits, cnt, 0)
                if wp.static(traced):
                    record_guard(rb, nw, PREFIX_A, m, depth)  # lanes 0 .. m-1 have an entry
                # every lane's entry and ray are read before any lane tests (one wave instruction each)
                for j in range(m):
                    e = b * cb_cap + first + j
                    rid = s.arena[A + e]
                    s.l_rid[LB + j] = rid
                    if wp.static(traced):
                        record(rb, j, list_pc(p, e, LREAD_L), list_addr(p, wg, e), depth)
                        record(rb, j, RAY_READ, p.ray_base + wp.uint64(lane0 + rid) * wp.uint64(RAY_BYTES), depth)
                n0 = int(0)
                n1 = int(0)
                n2 = int(0)
                for j in range(m):
                    rid = s.l_rid[LB + j]
                    r = r0 + rid
                    s.l_pos[3 * (LB + j)] = -1
                    s.l_pos[3 * (LB + j) + 1] = -1
                    s.l_pos[3 * (LB + j) + 2] = -1
                    if p.any_hit != 0 and s.best_tri[r] >= 0:
                        continue  # the ray is done: it leaves every bucket
                    out.nodes[r] = out.nodes[r] + 1
                    pre = s.pre[r]
                    tmin = rays.tmin[r]
                    best = s.best_t[r]
                    e0 = ray_box(pre, nd.lo0, nd.hi0, tmin, best)
                    e1 = ray_box(pre, nd.lo1, nd.hi1, tmin, best)
                    hit0, hit1, n_leaf0, n_leaf1 = hit_children(nd, e0, e1)
                    found = int(-1)
                    if n_leaf0 + n_leaf1 > 0:
                        f0 = -1 - ref0
                        f1 = -1 - ref1 - n_leaf0
                        for kk in range(n_leaf0 + n_leaf1):
                            ti = wp.where(kk < n_leaf0, f0 + kk, f1 + kk)
                            out.tris[r] = out.tris[r] + 1
                            if wp.static(traced):
                                record(rb, j, FETCH_TRI, p.tri_base + wp.uint64(ti) * wp.uint64(TRI_BYTES), depth + 1)
                            t = ray_triangle_at(pre, bvh.tri_xyz, ti, tmin, best)
                            if t >= 0.0:
                                best = t
                                found = ti
                                if p.any_hit != 0:
                                    break
                    if found >= 0:
                        s.best_t[r] = best
                        s.best_tri[r] = found
                        if wp.static(traced):
                            record(rb, j, HIT_WRITE, p.hit_base + wp.uint64(lane0 + rid) * wp.uint64(HIT_BYTES),
                                   depth + 1)
                            record(rb, j, TMAX_WRITE,
                                   p.ray_base + wp.uint64(lane0 + rid) * wp.uint64(RAY_BYTES) + wp.uint64(28),
                                   depth + 1)
                        if p.any_hit != 0:
                            continue
                    in0 = hit0 and ref0 >= 0 and e0 <= best
                    in1 = hit1 and ref1 >= 0 and e1 <= best
                    right_first = e1 < e0  # this ray's order: the nearer entry first, ties to the left
                    if in0 and not (in1 and right_first):
                        s.l_pos[3 * (LB + j)] = n0
                        n0 += 1
                        if wp.static(traced):
                            record(rb, j, ATOM_B0, wp.uint64(cbase), depth)
                    if in1:
                        s.l_pos[3 * (LB + j) + 1] = n1
                        n1 += 1
                        if wp.static(traced):
                            record(rb, j, ATOM_B1, wp.uint64(cbase + 4), depth)
                    if in0 and in1 and right_first:
                        s.l_pos[3 * (LB + j) + 2] = n2
                        n2 += 1
                        if wp.static(traced):
                            record(rb, j, ATOM_B2, wp.uint64(cbase + 8), depth)
                if wp.static(traced):
                    record_barrier(rb, p.barriers, nw, BAR_A, depth)
                    record_waves(rb, nw, COUNT_READ, wp.uint64(cbase), depth)
                # the new ranges, at each bucket's top (written over the range just read, if it is its bucket)
                for j in range(m):
                    rid = s.l_rid[LB + j]
                    for k in range(3):
                        pos = s.l_pos[3 * (LB + j) + k]
                        if pos >= 0:
                            top = wp.where(k == 0, top0, wp.where(k == 1, top1, top2))
                            e = k * cb_cap + top + pos
                            s.arena[A + e] = rid
                            if wp.static(traced):
                                record(rb, j, list_pc(p, e, W0_L + 2 * k), list_addr(p, wg, e), depth)
                pushes = wp.where(n2 > 0, 1, 0) + wp.where(n1 > 0, 1, 0) + wp.where(n0 > 0, 1, 0)
                if not fits or sp + pushes > p.stack_cap:
                    status = STATUS_OVERFLOW
                    pushes = 0
                if wp.static(traced):
                    record(rb, 0, RESET, wp.uint64(p.count_off + (1 - par) * COUNTER_BYTES), depth)
                if pushes > 0:
                    # (left, 2), (right, 1), (left, 0): popped in the reverse order
                    for k in range(3):
                        b = 2 - k
                        n_b = wp.where(b == 2, n2, wp.where(b == 1, n1, n0))
                        if n_b > 0:
                            if wp.static(traced):
                                record(rb, 0, PUSH, wp.uint64(p.stack_off + sp * STACK_ENTRY_BYTES), depth)
                            s.st_node[SB + sp] = wp.where(b == 1, ref1, ref0)
                            s.st_bucket[SB + sp] = b
                            s.st_first[SB + sp] = wp.where(b == 2, top2, wp.where(b == 1, top1, top0))
                            s.st_cnt[SB + sp] = n_b
                            sp += 1
                    max_sp = wp.max(max_sp, sp)
                    top0 += n0
                    top1 += n1
                    top2 += n2
                    max_used = wp.max(max_used, top0 + top1 + top2)
                if wp.static(traced):
                    record_barrier(rb, p.barriers, nw, BAR_B, depth)
                if status != STATUS_OK:
                    break
            out.wg_arena[tid] = max_used
            store_hits(out.tri, out.t, out.status, out.max_sp, s.best_tri, s.best_t, bvh.tri_ids, r0, nl, status,
                       max_sp)
            if wp.static(traced):
                cursor = flush(rb, nl, lane0, cursor)

    return drst_traverse


#: The kernel with and without recording, compiled from the one source above.
KERNEL_TRACED = _make_kernel(True)
KERNEL_PLAIN = _make_kernel(False)
