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

from . import resources
from .intersect import intersect_leaves, ray_box
from .lane_record import LaneRec, begin, record, record_barrier, record_guard, record_waves
from .range_stacks import (BAR_INIT, FETCH_NODE, FETCH_TRI, FIRST_ATOM, HIT_WRITE, INIT_HIT, LIST_INIT_G,  # noqa: F401
                           LIST_INIT_L, LREAD_G, LREAD_L, POP, PREFIX_A, PUSH_ROOT, RAY_READ, RESET_INIT, TMAX_WRITE,
                           count_nonempty, keep_hit, open_lane, own_pcs, read_range, write_ranges)
from . import range_stacks
from .range_stacks import RangeScratch
from .range_stacks import program as range_stack_program
from .ray_streaming import (COUNTER_BYTES, MAX_GROUP, STACK_ENTRY_BYTES, STATUS_OK, STATUS_OVERFLOW,
                            StreamOut, StreamParams, count_visit, finish_packet, packet_lanes, record_leaf_triangles,
                            record_packet_start, record_pop_fetch, start_rays)
from .stack_traversal import NODE_BYTES, Bvh2Arrays, Rays, hit_children

#: Buckets: one a traversal order (module docstring).
BUCKETS = 3
#: VALU work of the bucket choice beside the box test (compare the entry distances, three flags).
ORDER_VALU_OPS = 4  # estimate (no probe)

# Program counters: INIT_HIT .. TMAX_WRITE are kernels.range_stacks'.
(ATOM_B0, ATOM_B1, ATOM_B2, BAR_A, COUNT_READ, W0_L, W0_G, W1_L, W1_G, W2_L, W2_G, RESET, PUSH,
 BAR_B) = range(FIRST_ATOM, FIRST_ATOM + 14)
assert own_pcs(BUCKETS) == (BAR_A, COUNT_READ, W0_L, RESET, PUSH, BAR_B)


def program(name: str, lds_bytes: int, waves_per_workgroup: int, *, res: resources.KernelResources):
    """The declared program of ``drst`` (kernels.range_stacks.program: three buckets, the binary node).

    Args:
        name: the variant's name.
        lds_bytes: LDS the workgroup allocates (stack, counters, in-LDS bucket entries).
        waves_per_workgroup: waves of one workgroup; barriers only beyond one.
    """
    return range_stack_program(name, lds_bytes, waves_per_workgroup, res=res, slots=BUCKETS, node_bytes=NODE_BYTES,
                               atom_name="ATOM_B", ray_read_valu_ops=res.box_test_valu_ops + ORDER_VALU_OPS,
                               reset_valu_ops=0)


def capacity(group: int, max_depth: int) -> tuple[int, int]:
    """Task stack entries and bucket arena entries (three buckets) a packet of ``group`` rays can need.

    ``max_depth`` is the deepest record's depth ``D``: a bucket holds at most one pending
    range a level plus the visit's new one, ``group (D + 2)`` entries; the stack two pending
    tasks a level and the three a visit pushes, ``2 D + 3``.
    """
    return 2 * max_depth + 3, BUCKETS * group * (max_depth + 2)


def make_scratch(n_wg: int, list_cap: int, stack_cap: int, chunk: int, device) -> RangeScratch:
    """Working memory for ``n_wg`` workgroups of a launch of ``chunk`` rays (three buckets: kernels.range_stacks)."""
    return range_stacks.make_scratch(BUCKETS, n_wg, list_cap, stack_cap, chunk, device)


def _make_kernel(traced: bool):
    @wp.kernel(module="unique", enable_backward=False, module_options={"optimization_level": 3})
    def drst_traverse(rays: Rays, bvh: Bvh2Arrays, p: StreamParams, rb: LaneRec, s: RangeScratch, out: StreamOut,
                      wg_per_thread: int):
        # traced: one thread runs every workgroup of the launch in order (kernels.lane_record)
        t_first = wp.tid() * wg_per_thread
        n_wg = (p.n_rays + p.group - 1) // p.group
        cursor = wp.int64(0)
        cb_cap = p.list_cap // 3  # entries of one bucket
        for tid in range(t_first, wp.min(t_first + wg_per_thread, n_wg)):
            wg, r0, nl, lane0 = packet_lanes(p, tid)
            if wp.static(traced):
                begin(rb, lane0, cursor)
            A = tid * p.list_cap
            SB = tid * p.stack_cap
            LB = tid * MAX_GROUP
            # the root's range: bucket 0, entries 0 .. nl - 1
            start_rays(rays, s.pre, s.best_t, s.best_tri, out.nodes, out.tris, s.arena, A, r0, nl)
            if wp.static(traced):
                record_packet_start(rb, p, wg, lane0, nl)
            s.st_node[SB] = 0
            s.st_slot[SB] = 0
            s.st_first[SB] = 0
            s.st_cnt[SB] = nl
            sp = int(1)
            max_sp = int(1)
            top = wp.vec4i(nl, 0, 0, 0)  # each bucket's top (the last unused): every lane keeps them alike
            max_used = nl
            visit = int(0)
            nw = (nl + 63) // 64
            status = int(STATUS_OK)
            while sp > 0 and status == STATUS_OK:
                sp -= 1
                node = s.st_node[SB + sp]
                b = s.st_slot[SB + sp]
                first = s.st_first[SB + sp]
                cnt = s.st_cnt[SB + sp]
                top[b] = first  # popping a range truncates its bucket to the range's start
                depth = bvh.depth[node]
                par = visit % 2
                visit += 1
                cbase = p.count_off + par * COUNTER_BYTES
                if wp.static(traced):
                    record_pop_fetch(rb, nw, POP, wp.uint64(p.stack_off + sp * STACK_ENTRY_BYTES), FETCH_NODE,
                                     p.node_base + wp.uint64(node) * wp.uint64(NODE_BYTES), depth)
                count_visit(out, depth, cnt)
                nd = bvh.nodes[node]
                ref0 = nd.link[0]
                ref1 = nd.link[1]
                # every bucket's new range may take all cnt rays
                fits = wp.max(wp.max(top[0], top[1]), top[2]) + cnt <= cb_cap
                m = wp.where(fits, cnt, 0)
                if wp.static(traced):
                    record_guard(rb, nw, PREFIX_A, m, depth)  # lanes 0 .. m-1 have an entry
                read_range(rb, wp.static(traced), p, s.arena, s.l_rid, A, LB, b * cb_cap + first, m, wg, lane0, depth)
                n = wp.vec4i(0, 0, 0, 0)  # the rays joining each bucket (the last unused)
                for j in range(m):
                    rid = s.l_rid[LB + j]
                    r = r0 + rid
                    live, pre, tmin, best = open_lane(rays, s.pre, s.best_t, s.best_tri, out.nodes, s.l_pos, BUCKETS,
                                                      LB + j, r, p.any_hit)
                    if not live:
                        continue  # the ray is done: it leaves every bucket
                    e0 = ray_box(pre, nd.lo0, nd.hi0, tmin, best)
                    e1 = ray_box(pre, nd.lo1, nd.hi1, tmin, best)
                    hit0, hit1, n_leaf0, n_leaf1 = hit_children(nd, e0, e1)
                    found = int(-1)
                    if n_leaf0 + n_leaf1 > 0:
                        best, found, tested = intersect_leaves(pre, bvh.tri_xyz, -1 - ref0, n_leaf0, -1 - ref1,
                                                               n_leaf1, tmin, best, p.any_hit)
                        out.tris[r] = out.tris[r] + tested
                        if wp.static(traced):
                            record_leaf_triangles(rb, j, FETCH_TRI, p.tri_base, -1 - ref0, n_leaf0, -1 - ref1,
                                                  tested, depth + 1)
                    if found >= 0:
                        keep_hit(rb, wp.static(traced), p, j, lane0 + rid, depth + 1, s.best_t, s.best_tri, r, best,
                                 found)
                        if p.any_hit != 0:
                            continue
                    in0 = hit0 and ref0 >= 0 and e0 <= best
                    in1 = hit1 and ref1 >= 0 and e1 <= best
                    right_first = e1 < e0  # this ray's order: the nearer entry first, ties to the left
                    joins = wp.vec3i(wp.where(in0 and not (in1 and right_first), 1, 0), wp.where(in1, 1, 0),
                                     wp.where(in0 and in1 and right_first, 1, 0))
                    for k in range(BUCKETS):
                        if joins[k] != 0:
                            s.l_pos[BUCKETS * (LB + j) + k] = n[k]
                            n[k] = n[k] + 1
                            if wp.static(traced):
                                record(rb, j, ATOM_B0 + k, wp.uint64(cbase + 4 * k), depth)
                if wp.static(traced):
                    record_barrier(rb, p.barriers, nw, BAR_A, depth)
                    record_waves(rb, nw, COUNT_READ, wp.uint64(cbase), depth)
                # the new ranges, at each bucket's top (written over the range just read, if it is its bucket)
                write_ranges(rb, wp.static(traced), p, s.arena, s.l_rid, s.l_pos, A, LB, m, BUCKETS, cb_cap, top, W0_L,
                             wg, depth)
                pushes = count_nonempty(n, BUCKETS)
                if not fits or sp + pushes > p.stack_cap:
                    status = STATUS_OVERFLOW
                    pushes = 0
                if wp.static(traced):
                    record(rb, 0, RESET, wp.uint64(p.count_off + (1 - par) * COUNTER_BYTES), depth)
                if pushes > 0:
                    # (left, 2), (right, 1), (left, 0): popped in the reverse order
                    for k in range(3):
                        b = 2 - k
                        n_b = n[b]
                        if n_b > 0:
                            if wp.static(traced):
                                record(rb, 0, PUSH, wp.uint64(p.stack_off + sp * STACK_ENTRY_BYTES), depth)
                            s.st_node[SB + sp] = wp.where(b == 1, ref1, ref0)
                            s.st_slot[SB + sp] = b
                            s.st_first[SB + sp] = top[b]
                            s.st_cnt[SB + sp] = n_b
                            sp += 1
                    max_sp = wp.max(max_sp, sp)
                    top = top + n
                    max_used = wp.max(max_used, top[0] + top[1] + top[2])
                if wp.static(traced):
                    record_barrier(rb, p.barriers, nw, BAR_B, depth)
            cursor = finish_packet(rb, wp.static(traced), out, tid, max_used, s.best_tri, s.best_t, bvh.tri_ids, r0, nl,
                                   status, max_sp, nl, lane0, cursor)

    return drst_traverse


#: The kernel with and without recording, compiled from the one source above.
KERNEL_TRACED = _make_kernel(True)
KERNEL_PLAIN = _make_kernel(False)
