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
from .intersect import RayPre, intersect_leaves, ray_box
from .lane_record import LaneRec
from .range_stacks import (BAR_INIT, FETCH_NODE, FETCH_TRI, FIRST_ATOM, HIT_WRITE, INIT_HIT, LIST_INIT_G,  # noqa: F401
                           LIST_INIT_L, LREAD_G, LREAD_L, POP, PREFIX_A, PUSH_ROOT, RAY_READ, RESET_INIT, TMAX_WRITE,
                           keep_hit, own_pcs, push_range)
from . import range_stacks
from .range_stacks import RangeScratch
from .range_stacks import program as range_stack_program
from .ray_streaming import StreamOut, StreamParams, record_leaf_triangles
from .stack_traversal import NODE_BYTES, Bvh2Arrays, Node, Rays, hit_children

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


@wp.func
def lane_joins(rb: LaneRec, traced: bool, p: StreamParams, bvh: Bvh2Arrays, s: RangeScratch, out: StreamOut, nd: Node,
               pre: RayPre, tmin: float, best: float, j: int, r: int, slot: int, depth: int):
    """Lane ``j``'s tests of ray ``r`` (ray slot ``slot``) against binary node ``nd``: its two boxes, the
    triangles of the leaf children it enters, a closer hit, and the buckets it joins, one a traversal
    order (kernels.range_stacks.make_kernel)."""
    ref0 = nd.link[0]
    ref1 = nd.link[1]
    e0 = ray_box(pre, nd.lo0, nd.hi0, tmin, best)
    e1 = ray_box(pre, nd.lo1, nd.hi1, tmin, best)
    hit0, hit1, n_leaf0, n_leaf1 = hit_children(nd, e0, e1)
    found = int(-1)
    if n_leaf0 + n_leaf1 > 0:
        best, found, tested = intersect_leaves(pre, bvh.tri_xyz, -1 - ref0, n_leaf0, -1 - ref1, n_leaf1, tmin, best,
                                               p.any_hit)
        out.tris[r] = out.tris[r] + tested
        if traced:
            record_leaf_triangles(rb, j, FETCH_TRI, p.tri_base, -1 - ref0, n_leaf0, -1 - ref1, tested, depth + 1)
    if found >= 0:
        keep_hit(rb, traced, p, j, slot, depth + 1, s.best_t, s.best_tri, r, best, found)
        if p.any_hit != 0:
            return wp.vec4i(0, 0, 0, 0)  # the ray is done: it leaves every bucket
    in0 = hit0 and ref0 >= 0 and e0 <= best
    in1 = hit1 and ref1 >= 0 and e1 <= best
    right_first = e1 < e0  # this ray's order: the nearer entry first, ties to the left
    return wp.vec4i(wp.where(in0 and not (in1 and right_first), 1, 0), wp.where(in1, 1, 0),
                    wp.where(in0 and in1 and right_first, 1, 0), 0)


@wp.func
def push_children(rb: LaneRec, traced: bool, pc: int, p: StreamParams, rays: Rays, s: RangeScratch, nd: Node, sb: int,
                  sp: int, lb: int, r0: int, top: wp.vec4i, n: wp.vec4i, depth: int):
    """Lane 0 pushes the non-empty buckets' tasks, (left, 2), (right, 1), (left, 0): popped in the reverse order.
    Returns the new stack pointer."""
    for k in range(BUCKETS):
        b = BUCKETS - 1 - k
        if n[b] > 0:
            sp = push_range(rb, traced, pc, p, s, sb, sp, wp.where(b == 1, nd.link[1], nd.link[0]), b, top[b], n[b],
                            depth)
    return sp


#: The kernel with and without recording: kernels.range_stacks' one kernel on the binary tree.
KERNEL_TRACED = range_stacks.make_kernel(True, Bvh2Arrays, BUCKETS, NODE_BYTES, lane_joins, push_children)
KERNEL_PLAIN = range_stacks.make_kernel(False, Bvh2Arrays, BUCKETS, NODE_BYTES, lane_joins, push_children)
