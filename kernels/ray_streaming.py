"""Ray streaming: a workgroup visits one BVH node at a time and its lanes share the node's rays.

Two families, each ``inplace`` or ``copy``:

* thread per ray [bvh2_static_threadPerRay_*]: for the current node, lane j
  takes entry j of the node's ray list, tests that ray against both children's
  boxes within its current best distance, intersects the triangles of the hit
  leaf children, and appends the ray to the list of each inner child it hits;
* thread per ray per child [bvh2_static_threadPerRayPerChild_*]: pair p of the
  node's ``2 c`` (ray, child) pairs goes to lane ``p mod L`` in stride
  ``p div L`` (``L`` lanes): entry ``p >> 1``, child ``p & 1``; the two lanes of
  one ray merge their leaf hits with an atomic minimum on the ray's hit record.

Execution model. One Warp thread runs one workgroup (a packet of ``L`` rays,
one per lane, consecutive in dispatch order) and performs its lanes' work lane
by lane in explicit loops, recording each lane's events under that lane's id in
the order the hardware issues them: every value a wave instruction reads is
read for all its lanes before any lane's later instruction writes (the stride's
hit records are read, then tested). Each event goes to its lane's bucket
(:mod:`kernels.lane_record`), and when the workgroup ends the buckets are copied
out lane by lane: the trace is grouped by lane, each lane's in program order,
with no sort. In the traced kernel one Warp thread runs all the launch's
workgroups in order (``wg_per_thread`` = the launch's workgroups), so they fill
the destination in dispatch order; the plain kernel runs a workgroup a thread.

Per node visit (the program of :func:`program` says the same as a grammar;
``u`` marks a wave-uniform instruction, recorded once per wave by its first lane)::

    POP u          the stack top (LDS, one address for all lanes: a broadcast)
    FETCH_NODE u   the node record: a vector load with one address for all lanes (its index
                   comes from LDS, which the compiler cannot prove uniform: four
                   flat_load_dwordx4 in the rendering, not an s_load)
    [STRIDE_A u]   per stride (thread per ray per child only)
      PREFIX_A u   ``if (lane < entries)``: the marker carries the wave's count of lanes with an entry
      LREAD        the ray id (LDS, or global past the budget)
      RAY_READ     its record: origin, tmin, direction and the current best distance
                   as tmax (global), then the box test(s)
      FETCH_TRI*   the triangles of hit leaf children
      HIT_UPDATE   a closer hit: its hit record (distance, triangle), a store (per ray)
      TMAX_UPDATE  or an atomic minimum (per child), and the ray's tmax likewise
      VOTE         LDS atomic: the ray prefers child 1 first
      ATOM0 [W0]   LDS atomic: position in child 0's list [copy: write it there]
      ATOM1 [W1]   the same for child 1 (per child: one ATOM [W], the lane's own child's)
    [BAR_A u]      barrier (workgroups of several waves only, see BARRIER_NOTE)
    COUNT_READ u   the counters (LDS, one address)
    [STRIDE_B u, SYNC_B, W0, W1, BAR_W u]  inplace: the lists written over the node's
    RESET PUSH_FAR PUSH_NEAR   lane 0: zero the other counter block, push the children
    [BAR_B u]

Alignment. The visit loop and the stride loops are ``WaveLoop`` nodes: the
replay repeats them while the wave's first lane has another iteration, with
every lane in EXEC, and takes a lane's work in an iteration only when its SYNC
marker carries that iteration's clock (the number of wave-loop iterations the
wave has started), so a lane without an entry in a visit or stride is inactive
in its instructions and never merged into a later one. Recording uniform work
once per wave keeps a trace at hundreds rather than thousands of events a ray.

Lists. Every list is a range of the workgroup's list arena (``cap`` entries of
4 bytes): entries below ``lds_entries`` live in LDS, the rest in global memory
(one region per workgroup), as the measurements' kernels had to. ``copy``
writes the children's lists at the arena's free end (child 0 at ``free``, child
1 at ``free + c``); ``inplace`` writes them over the node's own list, far
child's first: ``[far | near]`` from the node's list start, which is always the
arena's live end (the near child is visited next, the far one after its whole
subtree), so a list never moves once written. Rays that hit both inner
children appear in both lists. The arena and the node stack are bounded by the
tree depth (see :func:`capacity`); a packet that would overflow either ends
with ``STATUS_OVERFLOW`` for its rays, never with a clipped list.

Child order: the child that most of the node's live rays meet first, by
direction: along the axis separating the children's box centres, a ray whose
direction points from child 1 towards child 0 prefers child 1 (VOTE counts
those); ties go to child 0. Closest hit: a ray's best distance shrinks as it
meets triangles and culls its box tests and appends. Any hit: a ray that has a
hit is skipped (and so leaves every list) from its next read on.

Counters: two 16-byte blocks (n0, n1, votes, unused) used by alternate visits,
so lane 0 can zero the next visit's block between the two barriers without a
third one.
"""

from __future__ import annotations

import warp as wp

from cachemodel.program import If, Instr, Kind, Loop, Op, Prefix, Program, Seq, Space, Sync, WaveLoop

from .lane_record import LaneRec, begin, flush, record, record_barrier, record_guard, record_waves
from .intersect import RayPre, intersect_leaves, leaf_triangle, precompute, ray_box
from . import resources
from .stack_traversal import HIT_BYTES, NODE_BYTES, RAY_BYTES, TRI_BYTES
from .stack_traversal import Bvh2Arrays, Rays, hit_children

# --- kernel resources ---------------------------------------------------------------------
# VGPRs per lane and the VALU work of the box and triangle tests come from the compiled
# OpenCL rendering of each variant (kernels/resources.toml; kernels/opencl/stream.cl):
# thread per ray charges two slab tests to RAY_READ, thread per ray per child one. The
# small blocks below have no probe of their own; counted from the kernels, estimates:
#: The direction vote beside the box test (axis pick and sign test).
VOTE_VALU_OPS = 6  # estimate (no probe)
#: VALU work of a list append (position add and address computation), charged to the atomic.
APPEND_VALU_OPS = 3  # estimate (no probe)

LIST_ENTRY_BYTES = 4  #: one int32 ray id (packet-local)
STACK_ENTRY_BYTES = 16  #: node, list offset, count, free arena pointer (int32 each)
COUNTER_BYTES = 16  #: n0, n1, votes, unused (int32 each); two blocks
MAX_GROUP = 256  #: largest workgroup (lanes); the per-lane scratch is sized for it

STATUS_OK = 0
STATUS_OVERFLOW = 1

#: Why a one-wave workgroup records no barriers: a wave executes in lockstep, and LLVM's
#: AMDGPU backend lowers ``llvm.amdgcn.s.barrier`` of a kernel whose maximum flat workgroup
#: size fits one wavefront to WAVE_BARRIER, a scheduling fence that emits no instruction
#: (llvm/lib/Target/AMDGPU/SIISelLowering.cpp, the s_barrier intrinsic's lowering).
BARRIER_NOTE = "barriers are recorded only for workgroups of more than one wave"

FAMILY_RAY = 0
FAMILY_CHILD = 1

# Program counters.
(INIT_HIT, LIST_INIT_L, LIST_INIT_G, RESET_INIT, PUSH_ROOT, BAR_INIT, POP, FETCH_NODE, STRIDE_A, LREAD_L,
 LREAD_G, TMAX_UPDATE, RAY_READ, FETCH_TRI, HIT_UPDATE, VOTE, ATOM0, W0_L, W0_G, ATOM1, W1_L, W1_G, BAR_A,
 COUNT_READ, STRIDE_B, BAR_W, RESET, PUSH_FAR, PUSH_NEAR, BAR_B, PREFIX_A, SYNC_B) = range(32)


def list_op(pc_lds: int, pc_global: int):
    """A ray-list access of the declared program: its LDS pc for an entry in LDS, else its global one."""
    return If(Op(pc_lds), Op(pc_global))


def packet_start_rows(node_bytes: int) -> list[tuple]:
    """The instruction rows ``INIT_HIT .. FETCH_NODE`` of a kernel of one ray per lane.

    They are the first pcs of ``ray-stream`` and of the range-stack kernels
    (:mod:`kernels.range_stacks`): the packet's start, then a visit's pop and its node's
    fetch (a vector load with one address for every lane, its index read from LDS).

    Args:
        node_bytes: the node record the fetch reads.

    Returns:
        ``(pc, name, kind, space, bytes, valu_ops)`` rows, as :class:`cachemodel.program.Instr` takes them.
    """
    G, L, A = Space.GLOBAL, Space.LDS, Space.NONE
    return [
        (INIT_HIT, "INIT_HIT", Kind.STORE, G, HIT_BYTES, 0),
        (LIST_INIT_L, "LIST_INIT_L", Kind.STORE, L, LIST_ENTRY_BYTES, 0),
        (LIST_INIT_G, "LIST_INIT_G", Kind.STORE, G, LIST_ENTRY_BYTES, 0),
        (RESET_INIT, "RESET_INIT", Kind.STORE, L, 2 * COUNTER_BYTES, 0),
        (PUSH_ROOT, "PUSH_ROOT", Kind.STORE, L, STACK_ENTRY_BYTES, 0),
        (BAR_INIT, "BAR_INIT", Kind.BARRIER, A, 0, 0),
        (POP, "POP", Kind.LOAD, L, STACK_ENTRY_BYTES, 2),
        (FETCH_NODE, "FETCH_NODE", Kind.LOAD, G, node_bytes, 0),
    ]


def program(name: str, family: int, inplace: bool, lds_bytes: int, waves_per_workgroup: int, *,
            res: resources.KernelResources) -> Program:
    """The declared program of a ray-streaming variant.

    Args:
        name: the variant's name.
        family: FAMILY_RAY (thread per ray) or FAMILY_CHILD (thread per ray per child).
        inplace: children's lists written over the node's list (else into new lists).
        lds_bytes: LDS the workgroup allocates (stack, counters, in-LDS list entries).
        waves_per_workgroup: waves of one workgroup; barriers are part of the program only
            when it is more than one (see :data:`BARRIER_NOTE`).
    """
    child = family == FAMILY_CHILD
    bar_ = (lambda pc: [Op(pc)]) if waves_per_workgroup > 1 else (lambda pc: [])
    copy = not inplace
    box_ops = res.box_test_valu_ops + VOTE_VALU_OPS
    G, L, A = Space.GLOBAL, Space.LDS, Space.NONE
    ld, stv, at, bar, mk = Kind.LOAD, Kind.STORE, Kind.ATOMIC, Kind.BARRIER, Kind.MARKER
    rows = [
        *packet_start_rows(NODE_BYTES),
        (LREAD_L, "LREAD_L", ld, L, LIST_ENTRY_BYTES, 1),
        (LREAD_G, "LREAD_G", ld, G, LIST_ENTRY_BYTES, 1),
        (TMAX_UPDATE, "TMAX_ATOMIC" if child else "TMAX_WRITE", at if child else stv, G, 4, 0),
        (RAY_READ, "RAY_READ", ld, G, RAY_BYTES, box_ops),
        (FETCH_TRI, "FETCH_TRI", ld, G, TRI_BYTES, res.tri_test_valu_ops),
        (HIT_UPDATE, "HIT_ATOMIC" if child else "HIT_WRITE", at if child else stv, G, HIT_BYTES, 0),
        (VOTE, "VOTE", at, L, 4, 0),
        # per child a lane appends to its own child's list only: one atomic and one write
        (ATOM0, "ATOM" if child else "ATOM0", at, L, 4, APPEND_VALU_OPS),
        (W0_L, "W_L" if child else "W0_L", stv, L, LIST_ENTRY_BYTES, 0),
        (W0_G, "W_G" if child else "W0_G", stv, G, LIST_ENTRY_BYTES, 0),
        (BAR_A, "BAR_A", bar, A, 0, 0),
        (COUNT_READ, "COUNT_READ", ld, L, COUNTER_BYTES, 4),
        (RESET, "RESET", stv, L, COUNTER_BYTES, 0),
        (PUSH_FAR, "PUSH_FAR", stv, L, STACK_ENTRY_BYTES, 0),
        (PUSH_NEAR, "PUSH_NEAR", stv, L, STACK_ENTRY_BYTES, 0),
        (BAR_B, "BAR_B", bar, A, 0, 0),
    ]
    if not child:
        rows += [(ATOM1, "ATOM1", at, L, 4, APPEND_VALU_OPS), (W1_L, "W1_L", stv, L, LIST_ENTRY_BYTES, 0),
                 (W1_G, "W1_G", stv, G, LIST_ENTRY_BYTES, 0)]
    rows.append((PREFIX_A, "PREFIX_A", mk, A, 0, 1))
    if child:
        rows.append((STRIDE_A, "STRIDE_A", mk, A, 0, 1))
    if child and inplace:
        rows.append((STRIDE_B, "STRIDE_B", mk, A, 0, 1))
    if inplace:
        rows.append((BAR_W, "BAR_W", bar, A, 0, 0))
        if child:
            rows.append((SYNC_B, "SYNC_B", mk, A, 0, 1))
    # recorded once per wave by its first lane (cachemodel.program: uniform instructions)
    uniform = {POP, FETCH_NODE, STRIDE_A, STRIDE_B, PREFIX_A, COUNT_READ, BAR_A, BAR_W, BAR_B}
    instrs = tuple(Instr(*r, uniform=r[0] in uniform) for r in rows)
    w0 = [list_op(W0_L, W0_G)] if copy else []
    w1 = [list_op(W1_L, W1_G)] if copy else []
    appends = [If(Seq(Op(ATOM0), *w0))] if child else [If(Seq(Op(ATOM0), *w0)), If(Seq(Op(ATOM1), *w1))]
    lane_work = Seq(list_op(LREAD_L, LREAD_G), Op(RAY_READ), Loop(Op(FETCH_TRI)),
                    If(Seq(Op(HIT_UPDATE), Op(TMAX_UPDATE))), If(Op(VOTE)), *appends)
    phase1 = WaveLoop(Seq(Op(STRIDE_A), Prefix(PREFIX_A, lane_work))) if child else Prefix(PREFIX_A, lane_work)
    visit = [Op(POP), Op(FETCH_NODE), phase1, *bar_(BAR_A), Op(COUNT_READ)]
    if inplace:
        writes = If(list_op(W0_L, W0_G)) if child else Seq(If(list_op(W0_L, W0_G)), If(list_op(W1_L, W1_G)))
        # thread per ray: a lane that writes read in this visit, so an If aligns it; per child
        # a lane may write in stride 1 and not 0, so the strides' writes carry stamps
        visit += [WaveLoop(Seq(Op(STRIDE_B), Sync(SYNC_B, writes))) if child else writes, *bar_(BAR_W)]
    visit += [If(Seq(Op(RESET), If(Op(PUSH_FAR)), If(Op(PUSH_NEAR)))), *bar_(BAR_B)]
    body = Seq(Op(INIT_HIT), list_op(LIST_INIT_L, LIST_INIT_G), If(Seq(Op(RESET_INIT), Op(PUSH_ROOT))),
               *bar_(BAR_INIT), WaveLoop(Seq(*visit)))
    lds_per_wave = -(-lds_bytes // waves_per_workgroup)
    return Program(name, instrs, body, vgprs_per_lane=res.vgprs_per_lane, sgprs_per_wave=res.sgprs_per_wave, lds_bytes_per_wave=lds_per_wave,
                   waves_per_workgroup=waves_per_workgroup)


def capacity(family: int, inplace: bool, group: int, max_depth: int) -> tuple[int, int]:
    """Node stack entries and list arena entries a packet of ``group`` rays can need.

    A visit pushes at most two children, so the stack holds at most one pending
    far child per level plus the near one: ``max_depth + 2`` entries. Inplace, a
    level's lists start at most ``group`` entries above its parent's and take at
    most ``2 group``: ``group (max_depth + 2)``. Copy, each level's free pointer
    moves up by at most ``2 group`` and a visit needs ``2 c`` above it:
    ``group (2 max_depth + 3)``.
    """
    stack = max_depth + 2
    lists = group * (max_depth + 2) if inplace else group * (2 * max_depth + 3)
    return stack, lists


@wp.struct
class StreamParams:
    """Addresses, memory split and mode of a launch of a cooperative kernel (ray streaming, the range
    stacks, partitioning: ``family`` is ray streaming's alone, ``packet`` .. ``strided`` partitioning's)."""

    ray_base: wp.uint64
    hit_base: wp.uint64
    node_base: wp.uint64
    tri_base: wp.uint64
    list_base: wp.uint64  # global list region: glob_stride entries per workgroup
    stack_off: int  # LDS offsets within the workgroup's allocation
    count_off: int
    list_off: int
    list_lds: int  # arena entries in LDS
    list_cap: int  # arena entries in all
    glob_stride: int  # list_cap - list_lds
    stack_cap: int
    group: int  # lanes (= rays) per workgroup
    barriers: int  # record barriers (a workgroup of several waves)
    family: int
    inplace: int
    any_hit: int
    lane_base: int  # dispatch lane (= ray slot) of the launch's first ray
    wg_base: int  # dispatch workgroup of the launch's first workgroup
    n_rays: int  # rays of this launch
    packet: int  # rays per workgroup (partitioning: a multiple of group)
    ray_base_index: int  # dispatch ray slot of the launch's first ray (partitioning)
    strided: int  # packet > group: each lane holds several rays (partitioning)


@wp.struct
class StreamScratch:
    """Per-workgroup working memory (one row per workgroup of the launch)."""

    arena: wp.array(dtype=wp.int32)  # list_cap per workgroup
    st_node: wp.array(dtype=wp.int32)  # stack_cap per workgroup
    st_off: wp.array(dtype=wp.int32)
    st_cnt: wp.array(dtype=wp.int32)
    st_free: wp.array(dtype=wp.int32)
    p_rid: wp.array(dtype=wp.int32)  # 2 MAX_GROUP per workgroup: per pair of a stride
    p_t: wp.array(dtype=wp.float32)  # best distance as read
    p_tri: wp.array(dtype=wp.int32)  # best triangle as read
    p_pos0: wp.array(dtype=wp.int32)  # position in child 0's list, -1: not appended
    p_pos1: wp.array(dtype=wp.int32)
    pre: wp.array(dtype=RayPre)  # per ray of the launch
    best_t: wp.array(dtype=wp.float32)
    best_tri: wp.array(dtype=wp.int32)  # leaf-order triangle, -1: none


@wp.struct
class StreamOut:
    tri: wp.array(dtype=wp.int32)  # per ray: input-file triangle id, -1 miss
    t: wp.array(dtype=wp.float32)
    status: wp.array(dtype=wp.int32)
    nodes: wp.array(dtype=wp.int32)  # per ray: node visits it was read in
    tris: wp.array(dtype=wp.int32)  # per ray: triangles tested
    max_sp: wp.array(dtype=wp.int32)  # per ray: its workgroup's deepest stack
    wg_arena: wp.array(dtype=wp.int32)  # per workgroup: arena entries used at most
    depth_visits: wp.array(dtype=wp.int64)  # (256,) node visits by depth
    depth_entries: wp.array(dtype=wp.int64)  # (256,) list entries by depth


@wp.func
def store_hits(tri: wp.array(dtype=wp.int32), t: wp.array(dtype=wp.float32), status_out: wp.array(dtype=wp.int32),
               max_sp_out: wp.array(dtype=wp.int32), best_tri: wp.array(dtype=wp.int32),
               best_t: wp.array(dtype=wp.float32), tri_ids: wp.array(dtype=wp.int32), r0: int, n: int, status: int,
               max_sp: int):
    """Write rays ``r0 .. r0 + n - 1`` of a finished workgroup: their hits (input-file ids; none if it overflowed)."""
    for j in range(n):
        r = r0 + j
        status_out[r] = status
        max_sp_out[r] = max_sp
        bt = best_tri[r]
        if status != STATUS_OK or bt < 0:
            tri[r] = -1
            t[r] = wp.inf
        else:
            tri[r] = tri_ids[bt]
            t[r] = best_t[r]


@wp.func
def list_addr(p: StreamParams, wg: int, i: int):
    """Address of arena entry ``i`` of workgroup ``wg``: an LDS offset below list_lds, else global."""
    if i < p.list_lds:
        return wp.uint64(p.list_off + i * 4)
    return p.list_base + wp.uint64(wg) * wp.uint64(p.glob_stride * 4) + wp.uint64((i - p.list_lds) * 4)


@wp.func
def list_pc(p: StreamParams, i: int, pc_lds: int):
    """The LDS pc for an entry in LDS, the global one (next pc) otherwise."""
    return wp.where(i < p.list_lds, pc_lds, pc_lds + 1)


@wp.func
def record_leaf_triangles(rb: LaneRec, j: int, pc: int, tri_base: wp.uint64, first0: int, n0: int, first1: int,
                          tested: int, depth: int):
    """Record lane ``j``'s fetches of the ``tested`` triangles of a leaf run (kernels.intersect.intersect_leaves)."""
    for k in range(tested):
        record(rb, j, pc, tri_base + wp.uint64(leaf_triangle(first0, n0, first1, k)) * wp.uint64(TRI_BYTES), depth)


@wp.func
def packet_lanes(p: StreamParams, tid: int):
    """The lanes of launch-local workgroup ``tid`` of a launch of one ray per lane.

    Returns:
        ``(wg, r0, nl, lane0)``: the dispatch workgroup, the packet's first ray (launch-local),
        its lanes (= rays) and the dispatch lane of its first ray.
    """
    r0 = tid * p.group
    return p.wg_base + tid, r0, wp.min(p.group, p.n_rays - r0), p.lane_base + r0


@wp.func
def start_rays(rays: Rays, pre: wp.array(dtype=RayPre), best_t: wp.array(dtype=wp.float32),
               best_tri: wp.array(dtype=wp.int32), nodes: wp.array(dtype=wp.int32), tris: wp.array(dtype=wp.int32),
               arena: wp.array(dtype=wp.int32), a0: int, r0: int, n: int):
    """Set up rays ``r0 .. r0 + n - 1`` of a packet whose arena starts at ``a0``.

    Each ray starts with its own ``tmax`` as best distance, no triangle, its precomputed
    reciprocals and zero counts; the arena's first ``n`` entries are the root's range
    (packet-local ray ids ``0 .. n - 1``).
    """
    for i in range(n):
        r = r0 + i
        best_t[r] = rays.tmax[r]
        best_tri[r] = -1
        pre[r] = precompute(rays.origin[r], rays.direction[r])
        nodes[r] = 0
        tris[r] = 0
        arena[a0 + i] = i


@wp.func
def record_packet_start(rb: LaneRec, p: StreamParams, wg: int, lane0: int, nl: int):
    """Record the start of a packet of one ray per lane (the pcs INIT_HIT .. BAR_INIT).

    Every lane clears its hit record and writes its root-range entry; lane 0 zeroes the
    counters and pushes the root; a workgroup of several waves then meets at a barrier.
    """
    for j in range(nl):
        record(rb, j, INIT_HIT, p.hit_base + wp.uint64(lane0 + j) * wp.uint64(HIT_BYTES), 0)
        record(rb, j, list_pc(p, j, LIST_INIT_L), list_addr(p, wg, j), 0)
    record(rb, 0, RESET_INIT, wp.uint64(p.count_off), 0)
    record(rb, 0, PUSH_ROOT, wp.uint64(p.stack_off), 0)
    if p.barriers != 0:
        for j in range(nl):
            record(rb, j, BAR_INIT, wp.uint64(0), 0)


@wp.func
def record_pop_fetch(rb: LaneRec, n_waves: int, pc_pop: int, stack_addr: wp.uint64, pc_fetch: int,
                     node_addr: wp.uint64, depth: int):
    """Record a task's pop from the LDS stack and its node's fetch, both wave-uniform, in every wave."""
    record_waves(rb, n_waves, pc_pop, stack_addr, depth)
    record_waves(rb, n_waves, pc_fetch, node_addr, depth)


@wp.func
def count_visit(out: StreamOut, depth: int, entries: int):
    """Count one node visit at ``depth`` (clamped to 255) and its ``entries`` list entries."""
    wp.atomic_add(out.depth_visits, wp.min(depth, 255), wp.int64(1))
    wp.atomic_add(out.depth_entries, wp.min(depth, 255), wp.int64(entries))


@wp.func
def open_packet(rb: LaneRec, traced: bool, p: StreamParams, rays: Rays, pre: wp.array(dtype=RayPre),
                best_t: wp.array(dtype=wp.float32), best_tri: wp.array(dtype=wp.int32), out: StreamOut,
                arena: wp.array(dtype=wp.int32), tid: int, cursor: wp.int64):
    """Start launch-local workgroup ``tid`` of a kernel of one ray per lane: its rays (start_rays, the
    arena's root range) and, with ``traced``, its lanes' recording from ``cursor`` and their first events.

    Returns:
        ``(wg, r0, nl, lane0)`` of :func:`packet_lanes`.
    """
    wg, r0, nl, lane0 = packet_lanes(p, tid)
    if traced:
        begin(rb, lane0, cursor)
    start_rays(rays, pre, best_t, best_tri, out.nodes, out.tris, arena, tid * p.list_cap, r0, nl)
    if traced:
        record_packet_start(rb, p, wg, lane0, nl)
    return wg, r0, nl, lane0


@wp.func
def open_visit(rb: LaneRec, traced: bool, p: StreamParams, out: StreamOut, depths: wp.array(dtype=wp.int32),
               node: int, node_bytes: int, sp: int, visit: int, cnt: int, n_waves: int):
    """Start the workgroup's ``visit``-th node visit: ``node`` (``node_bytes`` a record), popped from stack
    entry ``sp`` with ``cnt`` entries; counted, and with ``traced`` its pop and node fetch recorded.

    Returns:
        ``(depth, par, cbase)``: the node's depth, the visit's parity and its counter block's LDS offset
        (visits alternate between two blocks, one read while the other is reset).
    """
    depth = depths[node]
    par = visit % 2
    cbase = p.count_off + par * COUNTER_BYTES
    if traced:
        record_pop_fetch(rb, n_waves, POP, wp.uint64(p.stack_off + sp * STACK_ENTRY_BYTES), FETCH_NODE,
                         p.node_base + wp.uint64(node) * wp.uint64(node_bytes), depth)
    count_visit(out, depth, cnt)
    return depth, par, cbase


@wp.func
def record_hit(rb: LaneRec, j: int, pc_hit: int, pc_tmax: int, hit_base: wp.uint64, ray_base: wp.uint64, slot: int,
               depth: int):
    """Record lane ``j``'s new hit for ray slot ``slot``: its hit record, then its ray's ``tmax`` (byte 28)."""
    record(rb, j, pc_hit, hit_base + wp.uint64(slot) * wp.uint64(HIT_BYTES), depth)
    record(rb, j, pc_tmax, ray_base + wp.uint64(slot) * wp.uint64(RAY_BYTES) + wp.uint64(28), depth)


@wp.func
def finish_packet(rb: LaneRec, traced: bool, out: StreamOut, tid: int, arena_used: int,
                  best_tri: wp.array(dtype=wp.int32), best_t: wp.array(dtype=wp.float32),
                  tri_ids: wp.array(dtype=wp.int32), r0: int, n: int, status: int, max_sp: int, n_lanes: int,
                  lane0: int, cursor: wp.int64):
    """End launch-local workgroup ``tid``: write its arena use and its ``n`` rays' hits (store_hits).

    With ``traced`` its ``n_lanes`` lanes' events are flushed to the destination (lane_record.flush).

    Returns:
        The destination cursor after the workgroup's events (``cursor`` when not traced).
    """
    out.wg_arena[tid] = arena_used
    store_hits(out.tri, out.t, out.status, out.max_sp, best_tri, best_t, tri_ids, r0, n, status, max_sp)
    if traced:
        return flush(rb, n_lanes, lane0, cursor)
    return cursor


@wp.func
def write_entry(rb: LaneRec, traced: bool, p: StreamParams, arena: wp.array(dtype=wp.int32), a0: int, wg: int, j: int,
                e: int, rid: int, pc_lds: int, depth: int):
    """Lane ``j`` writes ray id ``rid`` to arena entry ``e`` of workgroup ``wg`` (arena at ``a0``); with
    ``traced`` it records the store at ``pc_lds`` for an entry in LDS, the next pc for a global one."""
    arena[a0 + e] = rid
    if traced:
        record(rb, j, list_pc(p, e, pc_lds), list_addr(p, wg, e), depth)


@wp.func
def begin_stride(rb: LaneRec, traced: bool, child: bool, clock: int, n_waves: int, pc: int, depth: int):
    """Start a stride of the lanes' work: per child it is a wave-loop iteration of its own (its
    marker at ``pc``, and the SYNC clock advances). Returns the clock."""
    if child:
        if traced:
            record_waves(rb, n_waves, pc, wp.uint64(0), depth)
        return clock + 1
    return clock


@wp.func
def push_task(rb: LaneRec, traced: bool, pc: int, p: StreamParams, sb: int, sp: int, depth: int,
              f0: wp.array(dtype=wp.int32), f1: wp.array(dtype=wp.int32), f2: wp.array(dtype=wp.int32),
              f3: wp.array(dtype=wp.int32), v0: int, v1: int, v2: int, v3: int):
    """Lane 0 pushes a task of four words, ``v0 .. v3`` into the stack's word arrays ``f0 .. f3`` (a
    stream task: node, list offset, count, free arena pointer; a range-stack task: kernels.range_stacks),
    at stack entry ``sp`` of the stack at ``sb``; with ``traced`` it records the store (one 16-byte
    entry) at ``pc``. Returns the new ``sp``."""
    if traced:
        record(rb, 0, pc, wp.uint64(p.stack_off + sp * STACK_ENTRY_BYTES), depth)
    f0[sb + sp] = v0
    f1[sb + sp] = v1
    f2[sb + sp] = v2
    f3[sb + sp] = v3
    return sp + 1


@wp.func
def prefers_child1(nd_lo0: wp.vec3, nd_hi0: wp.vec3, nd_lo1: wp.vec3, nd_hi1: wp.vec3, d: wp.vec3):
    """Whether a ray of direction ``d`` meets child 1 first: along the axis that separates
    the children's box centres most, ``d`` points from child 1 towards child 0."""
    c = (nd_lo1 + nd_hi1) - (nd_lo0 + nd_hi0)
    ax = int(0)
    if wp.abs(c[1]) > wp.abs(c[ax]):
        ax = 1
    if wp.abs(c[2]) > wp.abs(c[ax]):
        ax = 2
    return d[ax] * c[ax] < 0.0


def _make_kernel(traced: bool):
    @wp.kernel(module="unique", enable_backward=False, module_options={"optimization_level": 3})
    def stream_traverse(rays: Rays, bvh: Bvh2Arrays, p: StreamParams, rb: LaneRec, s: StreamScratch,
                        out: StreamOut, wg_per_thread: int):
        # traced: one thread runs every workgroup of the launch in order, so that their
        # lane-ordered events fill the destination with a running cursor (kernels.lane_record)
        t_first = wp.tid() * wg_per_thread
        n_wg = (p.n_rays + p.group - 1) // p.group
        cursor = wp.int64(0)
        for tid in range(t_first, wp.min(t_first + wg_per_thread, n_wg)):
            wg, r0, nl, lane0 = open_packet(rb, wp.static(traced), p, rays, s.pre, s.best_t, s.best_tri, out, s.arena,
                                            tid, cursor)
            A = tid * p.list_cap
            SB = tid * p.stack_cap
            PB = tid * 2 * MAX_GROUP
            child = p.family == FAMILY_CHILD
            # the root (recorded with the packet's start)
            sp = push_task(rb, False, PUSH_ROOT, p, SB, 0, 0, s.st_node, s.st_off, s.st_cnt, s.st_free, 0, 0, nl, nl)
            max_sp = int(1)
            max_arena = nl
            visit = int(0)
            clock = int(0)  # wave-loop iterations started: the stamp of SYNC events
            nw = (nl + 63) // 64
            status = int(STATUS_OK)
            while sp > 0 and status == STATUS_OK:
                sp -= 1
                node = s.st_node[SB + sp]
                off = s.st_off[SB + sp]
                cnt = s.st_cnt[SB + sp]
                free = s.st_free[SB + sp]
                depth, par, cbase = open_visit(rb, wp.static(traced), p, out, bvh.depth, node, NODE_BYTES, sp, visit, cnt,
                                               nw)
                visit += 1
                clock += 1
                nd = bvh.nodes[node]
                ref0 = nd.link[0]
                ref1 = nd.link[1]
                base0 = free
                base1 = free + cnt
                fits = True
                if p.inplace == 0 and free + 2 * cnt > p.list_cap:
                    fits = False
                n0 = int(0)
                n1 = int(0)
                votes = int(0)
                npairs = wp.where(child, 2 * cnt, cnt)
                nstride = (npairs + nl - 1) // nl
                if not fits:
                    nstride = 0
                    if wp.static(traced):
                        if not child:
                            # the guard of the lanes' work, issued with no lane: the packet overflowed
                            record_waves(rb, nw, PREFIX_A, wp.uint64(0), depth)
                for st in range(nstride):
                    clock = begin_stride(rb, wp.static(traced), child, clock, nw, STRIDE_A, depth)
                    m = wp.min(nl, npairs - st * nl)
                    if wp.static(traced):
                        record_guard(rb, nw, PREFIX_A, m, depth)  # lanes 0 .. m-1 have an entry
                    # every lane's entry and ray record are read before any lane of the stride tests
                    for j in range(m):
                        q = st * nl + j
                        e = wp.where(child, q // 2, q)
                        ai = off + e
                        rid = s.arena[A + ai]
                        r = r0 + rid
                        s.p_rid[PB + q] = rid
                        s.p_t[PB + q] = s.best_t[r]
                        s.p_tri[PB + q] = s.best_tri[r]
                        s.p_pos0[PB + q] = -1
                        s.p_pos1[PB + q] = -1
                        if wp.static(traced):
                            record(rb, j, list_pc(p, ai, LREAD_L), list_addr(p, wg, ai), depth)
                            record(rb, j, RAY_READ, p.ray_base + wp.uint64(lane0 + rid) * wp.uint64(RAY_BYTES),
                                   depth)
                    for j in range(m):
                        q = st * nl + j
                        rid = s.p_rid[PB + q]
                        r = r0 + rid
                        best = s.p_t[PB + q]
                        if p.any_hit != 0 and s.p_tri[PB + q] >= 0:
                            continue  # the ray is done: it leaves every list
                        k = wp.where(child, q % 2, -1)  # the lane's child, -1: both
                        out.nodes[r] = out.nodes[r] + wp.where(k == 1, 0, 1)
                        pre = s.pre[r]
                        tmin = rays.tmin[r]
                        e0 = float(-1.0)
                        e1 = float(-1.0)
                        if k != 1:
                            e0 = ray_box(pre, nd.lo0, nd.hi0, tmin, best)
                        if k != 0:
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
                            if wp.static(traced):
                                record_hit(rb, j, HIT_UPDATE, TMAX_UPDATE, p.hit_base, p.ray_base, lane0 + rid,
                                           depth + 1)
                            # per ray: the lane owns the record; per child: an atomic minimum of
                            # (distance, triangle), the order of the packed 64-bit value
                            cur_t = s.best_t[r]
                            if best < cur_t or (best == cur_t and found < s.best_tri[r]):
                                s.best_t[r] = best
                                s.best_tri[r] = found
                        if p.any_hit != 0 and found >= 0:
                            continue
                        in0 = hit0 and ref0 >= 0 and e0 <= best
                        in1 = hit1 and ref1 >= 0 and e1 <= best
                        if k != 1 and prefers_child1(nd.lo0, nd.hi0, nd.lo1, nd.hi1, rays.direction[r]):
                            votes += 1
                            if wp.static(traced):
                                record(rb, j, VOTE, wp.uint64(cbase + 8), depth)
                        if in0:
                            s.p_pos0[PB + q] = n0
                            if wp.static(traced):
                                record(rb, j, ATOM0, wp.uint64(cbase), depth)
                            if p.inplace == 0:
                                write_entry(rb, wp.static(traced), p, s.arena, A, wg, j, base0 + n0, rid, W0_L, depth)
                            n0 += 1
                        if in1:
                            s.p_pos1[PB + q] = n1
                            # per child a lane appends to its own child's list: one ATOM and one W pc
                            # whose address says which (the rendering's one atomic and one store)
                            pa = wp.where(child, ATOM0, ATOM1)
                            pw = wp.where(child, W0_L, W1_L)
                            if wp.static(traced):
                                record(rb, j, pa, wp.uint64(cbase + 4), depth)
                            if p.inplace == 0:
                                write_entry(rb, wp.static(traced), p, s.arena, A, wg, j, base1 + n1, rid, pw, depth)
                            n1 += 1
                if wp.static(traced):
                    record_barrier(rb, p.barriers, nw, BAR_A, depth)
                    record_waves(rb, nw, COUNT_READ, wp.uint64(cbase), depth)
                near = wp.where(2 * votes > cnt, 1, 0)
                n_near = wp.where(near == 1, n1, n0)
                n_far = wp.where(near == 1, n0, n1)
                near_off = int(0)
                far_off = int(0)
                near_free = int(0)
                far_free = int(0)
                if p.inplace != 0:
                    far_off = off
                    near_off = off + n_far
                    far_free = off + n_far
                    near_free = off + n_far + n_near
                    if off + n0 + n1 > p.list_cap:
                        fits = False
                    else:
                        max_arena = wp.max(max_arena, off + n0 + n1)
                        b0 = wp.where(near == 0, near_off, far_off)
                        b1 = wp.where(near == 1, near_off, far_off)
                        nst = wp.where(fits, nstride, 0)
                        for st in range(nst):
                            clock = begin_stride(rb, wp.static(traced), child, clock, nw, STRIDE_B, depth)
                            m = wp.min(nl, npairs - st * nl)
                            for j in range(m):
                                q = st * nl + j
                                rid = s.p_rid[PB + q]
                                ps0 = s.p_pos0[PB + q]
                                ps1 = s.p_pos1[PB + q]
                                if wp.static(traced):
                                    if child and (ps0 >= 0 or ps1 >= 0):
                                        record(rb, j, SYNC_B, wp.uint64(clock - 1), depth)
                                if ps0 >= 0:
                                    write_entry(rb, wp.static(traced), p, s.arena, A, wg, j, b0 + ps0, rid, W0_L, depth)
                                if ps1 >= 0:
                                    write_entry(rb, wp.static(traced), p, s.arena, A, wg, j, b1 + ps1, rid,
                                                wp.where(child, W0_L, W1_L), depth)
                    if wp.static(traced):
                        record_barrier(rb, p.barriers, nw, BAR_W, depth)
                else:
                    near_off = wp.where(near == 1, base1, base0)
                    far_off = wp.where(near == 1, base0, base1)
                    near_free = base1 + n1
                    far_free = base1 + n1
                    if fits:
                        max_arena = wp.max(max_arena, base1 + n1)
                pushes = wp.where(n_far > 0, 1, 0) + wp.where(n_near > 0, 1, 0)
                if sp + pushes > p.stack_cap:
                    fits = False
                if not fits:
                    status = STATUS_OVERFLOW
                    pushes = 0
                if wp.static(traced):
                    record(rb, 0, RESET, wp.uint64(p.count_off + (1 - par) * COUNTER_BYTES), depth)
                if pushes > 0:
                    ref_near = wp.where(near == 1, ref1, ref0)
                    ref_far = wp.where(near == 1, ref0, ref1)
                    if n_far > 0:
                        sp = push_task(rb, wp.static(traced), PUSH_FAR, p, SB, sp, depth, s.st_node, s.st_off, s.st_cnt,
                                       s.st_free, ref_far, far_off, n_far, far_free)
                    if n_near > 0:
                        sp = push_task(rb, wp.static(traced), PUSH_NEAR, p, SB, sp, depth, s.st_node, s.st_off,
                                       s.st_cnt, s.st_free, ref_near, near_off, n_near, near_free)
                    max_sp = wp.max(max_sp, sp)
                if wp.static(traced):
                    record_barrier(rb, p.barriers, nw, BAR_B, depth)
            cursor = finish_packet(rb, wp.static(traced), out, tid, max_arena, s.best_tri, s.best_t, bvh.tri_ids, r0, nl,
                                   status, max_sp, nl, lane0, cursor)

    return stream_traverse


#: The kernel with and without recording, compiled from the one source above.
KERNEL_TRACED = _make_kernel(True)
KERNEL_PLAIN = _make_kernel(False)
