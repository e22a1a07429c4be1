"""MBVH ray streaming [MBVH-RS; Tsakok, "Faster Incoherent Rays: Multi-BVH Ray Stream Tracing", HPG 2009].

A 4-wide BVH traversed breadth-first across rays and depth-first across
nodes: the rays of a node are processed together, each tested against the
node's four child boxes, and each ray that meets an inner child is appended
to that child's *ray stack* (one per child slot, the paper's per-child
"lanes"); a visit then pushes one task per child that received rays. The
procedure follows the public implementations the research notes reconstruct
it from (section 1.2; psychopath ``bvh4.rs`` / ``ray.rs`` and a third-party
``stream_mbvh_kernel``, the paper's full text being unavailable): a task is
(node, child slot s, start, count), its rays the ids of ray stack s from
start on; popping it truncates stack s to start (the ids stay readable), and a
ray adds at most one id to each stack, so the children's ranges are written
over the parent's without ever overtaking the read position. Rays are
duplicated into every child they meet, not partitioned. Leaf children are
intersected in the visit that finds them (the third-party kernel pops its leaf
tasks right after; here the lanes that meet a leaf test its triangles at
once, as the other cooperative variants do).

The tree is the binary one collapsed to 4-wide nodes
(:class:`simt_raycast.layout.Bvh4Layout`, 128 bytes: six slabs of four,
refs, counts). Child order, one per visit, shared by its rays: the children
that received rays nearest first along the direction of the task's first ray
(psychopath takes its traversal order from the first ray of the batch too,
through a table of split axes; here the children's box centres are compared
along that ray, so the node needs no traversal code). Only lane 0 pushes, and
it holds that ray. Tsakok's fast single-ray path for rays without coherence is
another kernel on a GPU (a per-lane stack); as with ``drst`` the variant keeps
streaming, so it measures the ray stacks alone.

On a GPU workgroup (as :mod:`kernels.ray_streaming`: one ray slot per lane, one
Warp thread per workgroup, events per lane in issue order, wave-uniform work
once per wave)::

    POP u          the task (node, stack, start, count): LDS, one address
    FETCH_NODE u   the 128-byte node: a vector load with one address for all lanes
    PREFIX_A u     lanes j < count:
      LREAD          entry start + j of the task's ray stack (LDS, or global past the budget)
      RAY_READ       the ray record (origin, tmin, direction, best distance as tmax), 4 box tests
      FETCH_TRI*     the triangles of hit leaf children (one run over all of them)
      HIT_WRITE TMAX_WRITE  a closer hit
      ATOM0..ATOM3   LDS atomics: the ray's place in each inner child's new range
    [BAR_A u]      barrier (several waves only)
    COUNT_READ u   the four counts (LDS, one address)
    W0..W3         the ray ids to the children's ranges (after the barrier: the range
                   being read may be written over)
    RESET PUSH*    lane 0: zero the other counter block, push the tasks, farthest first
    [BAR_B u]

Memory, bounded by the 4-wide tree's depth ``D4``: a visit adds at most one
range to each ray stack, and a stack holds at most one pending range a level,
so each needs ``P (D4 + 2)`` entries; the task stack ``3 D4 + 4`` (three pending
a level, four pushed by a visit). A packet that would exceed either ends with
``STATUS_OVERFLOW``, never a clipped list.
"""

from __future__ import annotations

import warp as wp

from . import resources
from .intersect import RayPre, ray_box, ray_triangle_at
from .lane_record import LaneRec, record
from .range_stacks import (BAR_INIT, FETCH_NODE, FETCH_TRI, FIRST_ATOM, HIT_WRITE, INIT_HIT, LIST_INIT_G,  # noqa: F401
                           LIST_INIT_L, LREAD_G, LREAD_L, POP, PREFIX_A, PUSH_ROOT, RAY_READ, RESET_INIT, TMAX_WRITE,
                           keep_hit, own_pcs, push_range)
from . import range_stacks
from .range_stacks import RangeScratch
from .range_stacks import program as range_stack_program
from .ray_streaming import StreamOut, StreamParams
from .stack_traversal import TRI_BYTES, Rays

NODE4_BYTES = 128  #: see simt_raycast.layout.Bvh4Layout
SLOTS = 4  #: children of a node, ray stacks of a workgroup
#: VALU work of lane 0's child order before it pushes: four projections along its ray and a
#: sorting network of four keys.
ORDER_VALU_OPS = 20  # estimate (no probe)

# Program counters: INIT_HIT .. TMAX_WRITE are kernels.range_stacks'.
(ATOM0, ATOM1, ATOM2, ATOM3, BAR_A, COUNT_READ, W0_L, W0_G, W1_L, W1_G, W2_L, W2_G, W3_L, W3_G, RESET, PUSH,
 BAR_B) = range(FIRST_ATOM, FIRST_ATOM + 17)
assert own_pcs(SLOTS) == (BAR_A, COUNT_READ, W0_L, RESET, PUSH, BAR_B)


@wp.struct
class Node4:
    """One 128-byte record of simt_raycast.layout.Bvh4Layout, read with one load."""

    lo_x: wp.vec4
    hi_x: wp.vec4
    lo_y: wp.vec4
    hi_y: wp.vec4
    lo_z: wp.vec4
    hi_z: wp.vec4
    ref: wp.vec4i  # per slot: inner record, ~first triangle of a leaf, -1 empty
    cnt: wp.vec4i  # per slot: triangles of a leaf, 0 inner or empty


@wp.struct
class Bvh4Arrays:
    """The 4-wide node layout as the kernel reads it."""

    nodes: wp.array(dtype=Node4)  # (R,)
    depth: wp.array(dtype=wp.int32)  # (R,): binary-tree depth of the record's node
    tri_xyz: wp.array(dtype=wp.float32)  # (9 N,): leaf-ordered triangles
    tri_ids: wp.array(dtype=wp.int32)  # (N,): input-file triangle id


def program(name: str, lds_bytes: int, waves_per_workgroup: int, *, res: resources.KernelResources):
    """The declared program of ``mbvh-stream`` (kernels.range_stacks.program: four ray stacks, the 128-byte node).

    Args:
        name: the variant's name.
        lds_bytes: LDS the workgroup allocates (task stack, counters, in-LDS ray-stack entries).
        waves_per_workgroup: waves of one workgroup; barriers only beyond one.
    """
    # FETCH_NODE: 8 dwordx4 with one address for every lane; lane 0's child order is charged to RESET
    return range_stack_program(name, lds_bytes, waves_per_workgroup, res=res, slots=SLOTS, node_bytes=NODE4_BYTES,
                               atom_name="ATOM", ray_read_valu_ops=res.box_test_valu_ops,
                               reset_valu_ops=ORDER_VALU_OPS)


def capacity(group: int, max_depth4: int) -> tuple[int, int]:
    """Task stack entries and ray-stack arena entries (four stacks) a packet of ``group`` rays can need.

    ``max_depth4`` is the deepest 4-wide record's level ``D4`` (the root's is 0): a ray
    stack holds at most one pending range a level plus the visit's new one,
    ``group (D4 + 2)`` entries; the task stack three pending tasks a level and the four a
    visit pushes, ``3 D4 + 4``.
    """
    return 3 * max_depth4 + 4, SLOTS * group * (max_depth4 + 2)


def make_scratch(n_wg: int, list_cap: int, stack_cap: int, chunk: int, device) -> RangeScratch:
    """Working memory for ``n_wg`` workgroups of a launch of ``chunk`` rays (four ray stacks: kernels.range_stacks)."""
    return range_stacks.make_scratch(SLOTS, n_wg, list_cap, stack_cap, chunk, device)


@wp.func
def slot_lo(nd: Node4, c: int):
    return wp.vec3(nd.lo_x[c], nd.lo_y[c], nd.lo_z[c])


@wp.func
def slot_hi(nd: Node4, c: int):
    return wp.vec3(nd.hi_x[c], nd.hi_y[c], nd.hi_z[c])


@wp.func
def lane_joins(rb: LaneRec, traced: bool, p: StreamParams, bvh: Bvh4Arrays, s: RangeScratch, out: StreamOut,
               nd: Node4, pre: RayPre, tmin: float, best: float, j: int, r: int, slot: int, depth: int):
    """Lane ``j``'s tests of ray ``r`` (ray slot ``slot``) against 4-wide node ``nd``: its four boxes, one
    run over the triangles of the leaf children it enters (slot order), a closer hit, and the inner
    children whose ranges it joins (kernels.range_stacks.make_kernel)."""
    ent = wp.vec4(-1.0, -1.0, -1.0, -1.0)
    n_leaf = wp.vec4i(0, 0, 0, 0)
    for c in range(SLOTS):
        ent[c] = ray_box(pre, slot_lo(nd, c), slot_hi(nd, c), tmin, best)
        if ent[c] >= 0.0 and nd.ref[c] < 0:
            n_leaf[c] = nd.cnt[c]
    n_tri = n_leaf[0] + n_leaf[1] + n_leaf[2] + n_leaf[3]
    found = int(-1)
    kk = int(0)
    c = int(0)
    done = bool(False)
    while kk < n_tri and not done:
        while n_leaf[c] == 0:
            c += 1
        for q in range(n_leaf[c]):
            ti = -1 - nd.ref[c] + q
            out.tris[r] = out.tris[r] + 1
            if traced:
                record(rb, j, FETCH_TRI, p.tri_base + wp.uint64(ti) * wp.uint64(TRI_BYTES), depth + 1)
            t = ray_triangle_at(pre, bvh.tri_xyz, ti, tmin, best)
            kk += 1
            if t >= 0.0:
                best = t
                found = ti
                if p.any_hit != 0:
                    done = True
                    break
        c += 1
    if found >= 0:
        keep_hit(rb, traced, p, j, slot, depth + 1, s.best_t, s.best_tri, r, best, found)
        if p.any_hit != 0:
            return wp.vec4i(0, 0, 0, 0)  # the ray is done: it joins no child
    joins = wp.vec4i(0, 0, 0, 0)
    for c in range(SLOTS):
        if ent[c] >= 0.0 and nd.ref[c] >= 0 and ent[c] <= best:
            joins[c] = 1
    return joins


@wp.func
def push_children(rb: LaneRec, traced: bool, pc: int, p: StreamParams, rays: Rays, s: RangeScratch, nd: Node4, sb: int,
                  sp: int, lb: int, r0: int, top: wp.vec4i, n: wp.vec4i, depth: int):
    """Lane 0 orders the children along its ray (the task's first) and pushes the non-empty ones, nearest
    on top. Returns the new stack pointer."""
    d = rays.direction[r0 + s.l_rid[lb]]
    key = wp.vec4(0.0, 0.0, 0.0, 0.0)
    for c in range(SLOTS):
        key[c] = wp.dot(slot_lo(nd, c) + slot_hi(nd, c), d)
    for i in range(SLOTS):
        # the i-th push: the child with the i-th largest key (ties: the higher slot first)
        best_c = int(-1)
        for c in range(SLOTS):
            if n[c] > 0:
                rank = int(0)
                for c2 in range(SLOTS):
                    if n[c2] > 0 and (key[c2] > key[c] or (key[c2] == key[c] and c2 > c)):
                        rank += 1
                if rank == i:
                    best_c = c
        if best_c >= 0:
            sp = push_range(rb, traced, pc, p, s, sb, sp, nd.ref[best_c], best_c, top[best_c], n[best_c], depth)
    return sp


#: The kernel with and without recording: kernels.range_stacks' one kernel on the 4-wide tree.
KERNEL_TRACED = range_stacks.make_kernel(True, Bvh4Arrays, SLOTS, NODE4_BYTES, lane_joins, push_children)
KERNEL_PLAIN = range_stacks.make_kernel(False, Bvh4Arrays, SLOTS, NODE4_BYTES, lane_joins, push_children)
