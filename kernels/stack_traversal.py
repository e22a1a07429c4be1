"""Single ray per lane, stack-based traversal of the 64-byte two-child BVH.

The loop is the "if-if" kernel of Aila and Laine, "Understanding the
Efficiency of Ray Traversal on GPUs", HPG 2009: each iteration fetches one
inner node (both children's boxes in one 64-byte record), tests the ray
against both boxes, intersects the triangles of children that are hit leaves,
then descends into the nearer hit inner child and pushes the farther one, or
pops the stack when no inner child is hit. Closest-hit rays shrink their
interval as they find hits; any-hit rays stop at the first.

Where the stack lives is a parameter that changes only the recorded addresses
and memory space of PUSH and POP, never the traversal: the stack itself is a
register-resident local array on the CPU.

=========  ============================================================
placement  address of stack entry ``i`` of lane ``l`` (wave ``w``, ``j = l mod 64``)
=========  ============================================================
lds        LDS offset ``(j * E + i) * B`` (per lane contiguous) or
           ``(i * 64 + j) * B`` (interleaved), within the wave's allocation
global     ``stack_base + (l * E + i) * B`` (per lane contiguous)
scratch    ``stack_base + (w * E * 64 + i * 64 + j) * B``: GCN's per-lane
           swizzle of private memory (AMD GCN3 ISA guide, sec. 9.5 "Scratch
           (private) memory": swizzled with an index stride of 64 and the
           element size of the access)
=========  ============================================================

``E`` is the stack's capacity in entries and ``B`` the bytes of an entry:
4 (an int32 record index) or 2 (a uint16 record index, which only a tree of at
most 65,536 records can use; then two lanes' interleaved LDS entries share one
4-byte bank word). A push onto a full stack ends the lane's traversal with
``STATUS_OVERFLOW``; its hit is reported as invalid, never as a wrong hit.

Node layouts (compiled in with ``wp.static``)
----------------------------------------------

``bvh2-64`` (:class:`simt_raycast.layout.Bvh2Layout`) is the loop above: a
record per inner node, leaf children's triangles read from the 48-byte
triangle buffer (FETCH_TRI) by the node that holds them. ``bvh2-inline-64``
(:class:`simt_raycast.layout.Bvh2InlineLayout`) is the loop of AMD's RadeonRays
``intersect_bvh2_lds.cl`` (GPUOpen-LibrariesAndSDKs/RadeonRays_SDK commit
ff90589, ``RadeonRays/src/kernels/CL/intersect_bvh2_lds.cl`` L108-197): a
record per tree node, and every node the ray reaches is fetched, a leaf
included; a leaf holds its triangle, so its visit is one 64-byte FETCH_NODE
followed by the triangle test (LEAF_TRI, a marker: the test's VALU work, no
memory), then a pop; an inner node's both child boxes are tested and the ray
descends into the nearer hit child (by entry distance, ties to child 0, as
RadeonRays' ``c1first`` L125-140), pushing the other when both are hit. The
box-test work stays on FETCH_NODE, which a wave issues for all its lanes
before the compiled kernel branches on the leaf mark.

A short LDS stack that spills (``global_stack_entries > 0``, compiled in with ``wp.static``)
------------------------------------------------------------------------------------------

RadeonRays' LDS stack (intersect_bvh2_lds.cl L78, L101-106, L142-156,
L184-196; the same scheme in the 2016 ``fatbvh.cl`` of tag 2.0.1, commit
b22632c, L143-147, L194-206, L225-236): slot 0 of each lane's ``E`` LDS slots
holds a sentinel, written once (STACK_INIT); a push onto a full LDS part
(``E - 1`` entries) first spills slots ``1 .. E - 1`` to the next block of
the ray's global stack (``E - 1`` SPILL_LOAD / SPILL_STORE pairs: LDS slot
``i`` to global slot ``b E + i`` of block ``b``; slot ``b E`` is never used,
as in RadeonRays) and restarts the LDS part at slot 1. A pop that reads the
sentinel (POP of slot 0) refills the LDS slots ``1 .. E - 1`` from the last
block (REFILL_LOAD / REFILL_STORE pairs) and takes slot ``E - 1``
(REFILL_POP); with no block left the traversal is over. The global stack
holds ``G`` entries a ray (RadeonRays strides 32 a ray, ``STACK_SIZE``,
L36, L101: two blocks of its 16 slots, so ``2 E`` by default), per lane
contiguous: entry ``s`` of lane ``l`` at
``spill_base + (l G + s) B``. RadeonRays does not check it (a third spill
writes into the next ray's stack); here a spill that would not fit ends the
lane with ``STATUS_OVERFLOW``, never a wrong hit. On the CPU the entries stay
in one local array in stack order: only the trace moves them.

With the treelet schedule and a spilling stack the deferred references live
in the ray's global stack from its top (slot ``G - 1`` downwards: DEFER,
RESUME_LOAD and DEFER_KEEP are global accesses) while spilled blocks fill it
from slot 0, and a spill or deferral that would make them meet overflows;
the LDS holds the stack alone. RadeonRays has no treelet kernel; a deferred
reference is written once and read once, when the wave reaches its treelet,
so the LDS is left to the stack top, which RadeonRays keeps there. A push of
a resumed reference onto a full LDS part spills like any push
(RESUME_SPILL_LOAD / RESUME_SPILL_STORE: the second copy of the spill code).

Treelet schedule (``implicit-stack-lds``, compiled in with ``wp.static``)
-----------------------------------------------------------------------

The records are cut into treelets: treelet ``k`` holds the records of the
inner nodes whose depth-first (pre-order) node index lies in
``[k * T, (k + 1) * T)`` for ``T = treelet_nodes``, the same cut of the tree as
the stackless ``implicit`` variant makes; since records are the inner nodes in
pre-order, a treelet is the contiguous record range below the treelet table's
entry ``end[k]`` (one int32 per treelet, see
:func:`simt_raycast.layout.treelet_record_ends`). The wave walks the treelets in
order: TREELET, a wave-uniform scalar load of ``end[k]``, heads each pass.
Inside treelet ``k`` a lane runs the loop above with one change: a hit inner
child whose record lies at or beyond ``end[k]`` is *deferred* (DEFER), not
visited. Deferred references go into the same per-lane LDS array as the stack,
filled from its top (slot ``E - 1`` downwards) while the stack grows from slot
0, so the variant uses exactly the LDS of ``stack-lds`` and overflows when the
two meet. A lane with work in treelet ``k`` (its start, or a deferred entry
below ``end[k]``, tracked in a register as the smallest deferred reference)
marks TREELET_ENTER, then scans its deferred list once (RESUME_LOAD each entry):
an entry in treelet ``k`` becomes the current node (the first) or is pushed on
the stack (RESUME_PUSH); an entry of a later treelet is kept, moved down to
close the gap when one opened (DEFER_KEEP). References only point forward in
pre-order, so every deferred entry lies in a later treelet than the one that
deferred it and every lane finishes within one pass over the treelets. A
lane's visiting order differs from ``stack-lds`` only by the postponement, so
its hits are the closest (or any) hit as before.
"""

from __future__ import annotations

import warp as wp

from cachemodel.program import Instr, Kind, Loop, If, Op, Program, Seq, Space

from . import resources
from .emitter import TraceBuffers, emit_fast
from .intersect import intersect_leaves, leaf_triangle, precompute, ray_box, ray_triangle

# Bytes of the records the kernel reads and writes in the simulated address space.
RAY_BYTES = 32  #: origin xyz + tmin, direction xyz + tmax: two float4
HIT_BYTES = 8  #: triangle id (int32) + distance (float32)
NODE_BYTES = 64  #: see simt_raycast.layout.Bvh2Layout
TRI_BYTES = 48  #: see simt_raycast.layout.TriangleLayout
STACK_ENTRY_BYTES = 4  #: one int32 node reference (the default entry size)
STACK_ENTRY_CHOICES = (2, 4)  #: entry sizes a run may choose: uint16 or int32 record references
MAX_REF_16 = 0xFFFF  #: largest record reference a 2-byte entry holds
TREELET_ENTRY_BYTES = 4  #: one int32 of the treelet table: the end record of a treelet

#: RadeonRays' short-stack configuration (intersect_bvh2_lds.cl L35-37 at commit ff90589): LDS slots a
#: lane (``LDS_STACK_SIZE``, the sentinel's slot 0 included) and global entries a ray (``STACK_SIZE``).
RR_LDS_STACK_ENTRIES = 16
RR_GLOBAL_STACK_ENTRIES = 32
NODE_LAYOUTS = ("bvh2-64", "bvh2-inline-64")  #: the stack kernel's node layouts (simt_raycast.layout)
SENTINEL = -1  #: the value of the LDS stack's slot 0 in a spilling stack (RadeonRays' INVALID_ADDR)

MAX_STACK_ENTRIES = 128  #: capacity of the local array that holds the stack
Stack = wp.types.vector(length=MAX_STACK_ENTRIES, dtype=wp.int32)
MAX_GLOBAL_STACK_ENTRIES = 256  #: largest global stack a spilling LDS stack may have, entries a ray
#: The local array of a spilling stack: every entry in stack order (an LDS part of at most
#: MAX_STACK_ENTRIES slots and the blocks of a global stack of at most MAX_GLOBAL_STACK_ENTRIES),
#: deferred references of the treelet schedule from its top; the two never meet while the LDS and
#: global parts' own checks hold (entries + deferred <= global entries + LDS slots).
SPILL_STACK_ENTRIES = MAX_STACK_ENTRIES + MAX_GLOBAL_STACK_ENTRIES
SpillStack = wp.types.vector(length=SPILL_STACK_ENTRIES, dtype=wp.int32)

STACK_LDS = 0  #: LDS, each lane's entries contiguous
STACK_LDS_INTERLEAVED = 1  #: LDS, entry i of all lanes contiguous (stride 64)
STACK_GLOBAL = 2
STACK_SCRATCH = 3

STATUS_OK = 0
STATUS_OVERFLOW = 1

# Program counters, shared by every placement; the program says which space each uses.
LOAD_RAY, FETCH_NODE, FETCH_TRI, PUSH, POP, STORE_HIT = range(6)
# ... and those of the treelet schedule (see the module docstring).
TREELET, TREELET_ENTER, RESUME_LOAD, RESUME_PUSH, DEFER_KEEP, DEFER = range(6, 12)
# ... of the inline-leaf layout (the triangle test of a leaf node, a marker) ...
LEAF_TRI = 12
# ... and of a spilling LDS stack (see the module docstring).
STACK_INIT, SPILL_LOAD, SPILL_STORE, REFILL_LOAD, REFILL_STORE, REFILL_POP = range(13, 19)
RESUME_SPILL_LOAD, RESUME_SPILL_STORE = 19, 20

# --- kernel resources ---------------------------------------------------------------
# VGPRs per lane and the VALU work of the box and triangle tests come from the
# compiled OpenCL rendering of each variant (kernels/resources.toml, measured
# with clang's AMDGPU backend for Fiji; see kernels/resources.py). The tests run
# with exactly the lanes of the fetch before them, so the fetch carries their
# cost and the trace needs no marker events for them (which would add 40% to
# its size and say nothing new). Two small blocks have no probe of their own;
# they are counted from the kernel below and flagged as estimates:
#
# The treelet loop's head: compare the lane's next reference with the treelet's
# end and reduce the wave's votes (v_cmp + the scalar branch on its mask).
TREELET_TEST_VALU_OPS = 2  # estimate (no probe)
# Deferring or resuming a reference: one compare and select against the
# smallest deferred reference, and the slot arithmetic.
DEFER_VALU_OPS = 2  # estimate (no probe)

PLACEMENT_SPACE = {"lds": Space.LDS, "global": Space.GLOBAL, "scratch": Space.SCRATCH}


def program(placement: str, stack_entries: int, name: str, *, res: resources.KernelResources,
            entry_bytes: int = STACK_ENTRY_BYTES, treelets: bool = False, node_layout: str = "bvh2-64",
            spill: bool = False) -> Program:
    """The declared program of the stack traversal with its stack in ``placement``.

    Args:
        placement: ``lds``, ``global`` or ``scratch``.
        stack_entries: the stack's capacity in entries (LDS allocation of an LDS stack: its
            slots, the sentinel's included when it spills).
        name: the program's name (the variant's).
        entry_bytes: bytes of a stack entry, 2 or 4.
        treelets: the treelet schedule of ``implicit-stack-lds`` (see the module docstring).
        node_layout: ``bvh2-64`` or ``bvh2-inline-64`` (see the module docstring).
        spill: an LDS stack that spills to a global stack when full (RadeonRays' short stack).

    Raises:
        ValueError: an unknown node layout, or a spilling stack outside LDS.
    """
    if node_layout not in NODE_LAYOUTS:
        raise ValueError(f"node_layout must be one of {', '.join(NODE_LAYOUTS)}, got {node_layout!r}")
    if spill and placement != "lds":
        raise ValueError(f"only an LDS stack spills to a global stack, not a {placement} one")
    space = PLACEMENT_SPACE[placement]
    inline = node_layout == "bvh2-inline-64"
    instrs = [
        Instr(LOAD_RAY, "LOAD_RAY", Kind.LOAD, Space.GLOBAL, RAY_BYTES),
        Instr(FETCH_NODE, "FETCH_NODE", Kind.LOAD, Space.GLOBAL, NODE_BYTES, valu_ops=res.box_test_valu_ops),
    ]
    if inline:
        # a leaf's triangle arrived with FETCH_NODE: its test is VALU work only
        instrs.append(Instr(LEAF_TRI, "LEAF_TRI", Kind.MARKER, valu_ops=res.tri_test_valu_ops))
        visit = Seq(Op(FETCH_NODE), If(Op(LEAF_TRI)))
    else:
        instrs.append(Instr(FETCH_TRI, "FETCH_TRI", Kind.LOAD, Space.GLOBAL, TRI_BYTES,
                            valu_ops=res.tri_test_valu_ops))
        visit = Seq(Op(FETCH_NODE), Loop(Op(FETCH_TRI)))
    instrs += [
        Instr(PUSH, "PUSH", Kind.STORE, space, entry_bytes),
        Instr(POP, "POP", Kind.LOAD, space, entry_bytes),
        Instr(STORE_HIT, "STORE_HIT", Kind.STORE, Space.GLOBAL, HIT_BYTES),
    ]
    push, pop = Op(PUSH), Op(POP)
    if spill:
        # each spilled or refilled entry is one LDS and one global access of its own (the rendering keeps
        # the copy loop rolled, so a traced iteration is one compiled iteration)
        instrs += [
            Instr(STACK_INIT, "STACK_INIT", Kind.STORE, Space.LDS, entry_bytes),
            Instr(SPILL_LOAD, "SPILL_LOAD", Kind.LOAD, Space.LDS, entry_bytes),
            Instr(SPILL_STORE, "SPILL_STORE", Kind.STORE, Space.GLOBAL, entry_bytes),
            Instr(REFILL_LOAD, "REFILL_LOAD", Kind.LOAD, Space.GLOBAL, entry_bytes),
            Instr(REFILL_STORE, "REFILL_STORE", Kind.STORE, Space.LDS, entry_bytes),
            Instr(REFILL_POP, "REFILL_POP", Kind.LOAD, Space.LDS, entry_bytes),
        ]
        push = Seq(Loop(Seq(Op(SPILL_LOAD), Op(SPILL_STORE))), Op(PUSH))
        pop = Seq(Op(POP), If(Seq(Loop(Seq(Op(REFILL_LOAD), Op(REFILL_STORE))), Op(REFILL_POP))))
    if not treelets:
        node_body = Seq(visit, If(push), If(pop))
        traversal = Loop(node_body)
    else:
        # with a spilling stack the deferred references live in the ray's global stack
        dspace = Space.GLOBAL if spill else space
        instrs += [
            # wave-uniform: one per treelet a wave reaches, with its lanes still traversing
            Instr(TREELET, "TREELET", Kind.LOAD, Space.SCALAR, TREELET_ENTRY_BYTES, valu_ops=TREELET_TEST_VALU_OPS),
            # the lanes with work in the treelet
            Instr(TREELET_ENTER, "TREELET_ENTER", Kind.MARKER),
            Instr(RESUME_LOAD, "RESUME_LOAD", Kind.LOAD, dspace, entry_bytes, valu_ops=DEFER_VALU_OPS),
            Instr(RESUME_PUSH, "RESUME_PUSH", Kind.STORE, space, entry_bytes),
            Instr(DEFER_KEEP, "DEFER_KEEP", Kind.STORE, dspace, entry_bytes),
            Instr(DEFER, "DEFER", Kind.STORE, dspace, entry_bytes, valu_ops=DEFER_VALU_OPS),
        ]
        resume_push = Op(RESUME_PUSH)
        if spill:
            instrs += [Instr(RESUME_SPILL_LOAD, "RESUME_SPILL_LOAD", Kind.LOAD, Space.LDS, entry_bytes),
                       Instr(RESUME_SPILL_STORE, "RESUME_SPILL_STORE", Kind.STORE, Space.GLOBAL, entry_bytes)]
            resume_push = Seq(Loop(Seq(Op(RESUME_SPILL_LOAD), Op(RESUME_SPILL_STORE))), Op(RESUME_PUSH))
        node_body = Seq(visit, Loop(Op(DEFER)), If(push), If(pop))
        resume = Loop(Seq(Op(RESUME_LOAD), If(resume_push, If(Op(DEFER_KEEP)))))
        traversal = Loop(Seq(Op(TREELET), If(Seq(Op(TREELET_ENTER), resume, Loop(node_body)))))
    body = Seq(Op(LOAD_RAY), Op(STACK_INIT), traversal, Op(STORE_HIT)) if spill else Seq(Op(LOAD_RAY), traversal,
                                                                                      Op(STORE_HIT))
    lds = stack_entries * entry_bytes * 64 if placement == "lds" else 0
    return Program(name, tuple(instrs), body, vgprs_per_lane=res.vgprs_per_lane, sgprs_per_wave=res.sgprs_per_wave,
                   lds_bytes_per_wave=lds, waves_per_workgroup=1)


@wp.struct
class Node:
    """One 64-byte record of simt_raycast.layout.Bvh2Layout, read with one load."""

    lo0: wp.vec3
    hi0: wp.vec3
    lo1: wp.vec3
    hi1: wp.vec3
    link: wp.vec4i  # child 0 ref, child 1 ref, child 0 count, child 1 count


@wp.func
def hit_children(nd: Node, t0: float, t1: float):
    """The children of ``nd`` a ray enters, given its entry distances ``t0`` and ``t1`` into their boxes
    (negative: missed; an empty child, ref -1 and count 0, is never entered).

    Returns:
        Whether it enters child 0 and child 1, and the triangle counts of the entered leaf children
        (0 for an inner or missed child).
    """
    hit0 = t0 >= 0.0 and (nd.link[0] >= 0 or nd.link[2] > 0)
    hit1 = t1 >= 0.0 and (nd.link[1] >= 0 or nd.link[3] > 0)
    n0 = wp.where(hit0 and nd.link[0] < 0, nd.link[2], 0)
    n1 = wp.where(hit1 and nd.link[1] < 0, nd.link[3], 0)
    return hit0, hit1, n0, n1


@wp.struct
class InlineNode:
    """One 64-byte record of simt_raycast.layout.Bvh2InlineLayout, read with one load.

    An inner node: child 0's box and record, child 1's box and record. A leaf
    (``ref0 < 0``): the triangle's vertices in ``lo0``, ``hi0``, ``lo1`` and its
    input triangle id in ``w1``.
    """

    lo0: wp.vec3
    ref0: wp.int32
    hi0: wp.vec3
    w0: wp.int32
    lo1: wp.vec3
    ref1: wp.int32
    hi1: wp.vec3
    w1: wp.int32


@wp.struct
class Bvh2Arrays:
    """The 64-byte node layouts as the kernel reads them (see simt_raycast.layout).

    ``nodes`` (and ``tri_xyz``, ``tri_ids``) hold the bvh2-64 layout,
    ``inline_nodes`` the bvh2-inline-64 one; a run fills those of its layout
    (the others may be empty), and ``depth`` belongs to the filled one.
    """

    nodes: wp.array(dtype=Node)  # (R,)
    depth: wp.array(dtype=wp.int32)  # (R,): BVH depth of the record's node
    tri_xyz: wp.array(dtype=wp.float32)  # (9 N,): leaf-ordered triangles, v0 xyz, v1 xyz, v2 xyz
    tri_ids: wp.array(dtype=wp.int32)  # (N,): input-file triangle id
    inline_nodes: wp.array(dtype=InlineNode)  # (M,): every tree node, pre-order


@wp.struct
class Rays:
    origin: wp.array(dtype=wp.vec3)
    direction: wp.array(dtype=wp.vec3)
    tmin: wp.array(dtype=wp.float32)
    tmax: wp.array(dtype=wp.float32)


@wp.struct
class AddressParams:
    """Base addresses (simulated address space), stack placement and treelet table."""

    ray_base: wp.uint64
    hit_base: wp.uint64
    node_base: wp.uint64
    tri_base: wp.uint64
    stack_base: wp.uint64
    stack_mode: int
    stack_entries: int
    entry_bytes: int  # 2 or 4
    treelet_base: wp.uint64  # the treelet table (treelet schedule only)
    treelet_end: wp.array(dtype=wp.int32)  # (T,): first record after treelet k
    spill_base: wp.uint64  # the global stacks a spilling LDS stack spills to (spilling only)
    spill_entries: int  # entries of one ray's global stack (spilling only)


@wp.struct
class LaneOut:
    tri: wp.array(dtype=wp.int32)  # input-file triangle id, -1 for a miss
    t: wp.array(dtype=wp.float32)  # hit distance, inf for a miss
    status: wp.array(dtype=wp.int32)  # STATUS_OK or STATUS_OVERFLOW
    nodes: wp.array(dtype=wp.int32)  # node records fetched
    tris: wp.array(dtype=wp.int32)  # triangles tested
    max_sp: wp.array(dtype=wp.int32)  # deepest stack use, entries (with the deferred ones)
    treelets: wp.array(dtype=wp.int32)  # treelets the lane worked in (treelet schedules), else 0


@wp.func
def lane_ray(rays: Rays, i: int):
    """Ray ``i`` as a lane starts it.

    Returns:
        ``(tmin, tmax, pre)``: its interval and its precomputed reciprocals.
    """
    return rays.tmin[i], rays.tmax[i], precompute(rays.origin[i], rays.direction[i])


@wp.func
def store_lane(out: LaneOut, i: int, hit: bool, tri: int, t: float, status: int, n_nodes: int, n_tris: int,
               max_sp: int, n_entered: int):
    """Write lane ``i``'s result: its hit (input-file triangle ``tri`` at ``t``; a miss, -1 and inf,
    unless ``hit``), its status and its counts."""
    if hit:
        out.tri[i] = tri
        out.t[i] = t
    else:
        out.tri[i] = -1
        out.t[i] = wp.inf
    out.status[i] = status
    out.nodes[i] = n_nodes
    out.tris[i] = n_tris
    out.max_sp[i] = max_sp
    out.treelets[i] = n_entered


@wp.func
def stack_addr(ap: AddressParams, lane: int, sp: int):
    j = lane % 64
    e = ap.stack_entries
    b = ap.entry_bytes
    if ap.stack_mode == 0:
        return wp.uint64((j * e + sp) * b)
    if ap.stack_mode == 1:
        return wp.uint64((sp * 64 + j) * b)
    if ap.stack_mode == 2:
        return ap.stack_base + wp.uint64(lane) * wp.uint64(e * b) + wp.uint64(sp * b)
    w = lane / 64
    return ap.stack_base + wp.uint64(w) * wp.uint64(e * 64 * b) + wp.uint64((sp * 64 + j) * b)


@wp.func
def spill_addr(ap: AddressParams, lane: int, slot: int):
    # slot of lane's global stack: per lane contiguous, as RadeonRays' stack + STACK_SIZE * index
    b = ap.entry_bytes
    return ap.spill_base + wp.uint64(lane) * wp.uint64(ap.spill_entries * b) + wp.uint64(slot * b)


_NO_REF = 2147483647  # "no deferred reference": larger than every record index


def _make_kernel(traced: bool, treelets: bool, inline: bool = False, spill: bool = False):
    @wp.kernel(module="unique", enable_backward=False, module_options={"optimization_level": 3})
    def stack_traverse(rays: Rays, bvh: Bvh2Arrays, ap: AddressParams, any_hit: int, lane_base: int,
                       tb: TraceBuffers, out: LaneOut):
        tid = wp.tid()
        lane = lane_base + tid
        tmin, best_t, pre = lane_ray(rays, tid)
        if wp.static(traced):
            emit_fast(tb, lane, LOAD_RAY, ap.ray_base + wp.uint64(lane) * wp.uint64(RAY_BYTES), 0)
        best = int(-1)
        status = int(STATUS_OK)
        if wp.static(spill):
            stack = SpillStack()
            dstack = SpillStack()
        else:
            stack = Stack()
            # traced kernel only: the depth of each stack entry, so that a pop or a resume need not read
            # the layout's depth table (an entry's node is one level below the node that pushed it)
            dstack = Stack()
        sp = int(0)
        max_sp = int(0)
        n_nodes = int(0)
        n_tris = int(0)
        node = int(0)
        depth = int(0)
        cap = ap.stack_entries
        # a spilling LDS stack: slot 0 holds the sentinel, nb blocks of cap - 1 entries are in the ray's
        # global stack of gcap entries; LDS slot s >= 1 holds stack entry nb * (cap - 1) + s - 1, and the
        # local array keeps every entry in that order (deferred references from its top)
        gcap = ap.spill_entries
        nb = int(0)
        if wp.static(spill):
            if wp.static(traced):
                emit_fast(tb, lane, STACK_INIT, stack_addr(ap, lane, 0), 0)
            sp = int(1)
        # treelet schedule: deferred entries at slots cap-1, cap-2, ...; without it the
        # outer loop runs once over the whole tree (end = no record is beyond it)
        n_def = int(0)
        min_def = int(_NO_REF)
        tl_end = int(_NO_REF)
        k = int(0)
        n_entered = int(0)
        have = bool(True)  # the lane holds a node to visit (the root, at the start)
        finished = bool(False)
        while True:
            if wp.static(treelets):
                if not have and n_def == 0:
                    break
                if wp.static(traced):
                    emit_fast(tb, lane, TREELET, ap.treelet_base + wp.uint64(k * TREELET_ENTRY_BYTES), 0)
                tl_end = ap.treelet_end[k]
                k += 1
                if not have and min_def >= tl_end:
                    continue  # parked until the wave reaches the treelet of its next node
                n_entered += 1
                if wp.static(traced):
                    emit_fast(tb, lane, TREELET_ENTER, wp.uint64(0), 0)
                # take up the deferred entries of this treelet, keep the others packed
                kept = int(0)
                min_def = int(_NO_REF)
                for i in range(n_def):
                    if wp.static(spill):
                        slot = SPILL_STACK_ENTRIES - 1 - i
                    else:
                        slot = cap - 1 - i
                    e = stack[slot]
                    d_e = int(0)
                    if wp.static(traced):
                        d_e = dstack[slot]
                        if wp.static(spill):
                            emit_fast(tb, lane, RESUME_LOAD, spill_addr(ap, lane, gcap - 1 - i), d_e)
                        else:
                            emit_fast(tb, lane, RESUME_LOAD, stack_addr(ap, lane, slot), d_e)
                    if e < tl_end:
                        if have:
                            if wp.static(spill):
                                if sp == cap:
                                    # the LDS part is full: spill it below the deferred references
                                    if (nb + 1) * cap + n_def > gcap:
                                        status = STATUS_OVERFLOW
                                        finished = True
                                        break
                                    if wp.static(traced):
                                        for s in range(1, cap):
                                            d_s = dstack[nb * (cap - 1) + s - 1]
                                            emit_fast(tb, lane, RESUME_SPILL_LOAD, stack_addr(ap, lane, s), d_s)
                                            emit_fast(tb, lane, RESUME_SPILL_STORE, spill_addr(ap, lane, nb * cap + s),
                                                      d_s)
                                    nb += 1
                                    sp = 1
                                lp = nb * (cap - 1) + sp - 1
                                if wp.static(traced):
                                    emit_fast(tb, lane, RESUME_PUSH, stack_addr(ap, lane, sp), d_e)
                                    dstack[lp] = d_e
                                stack[lp] = e
                                sp += 1
                                max_sp = wp.max(max_sp, lp + 1 + n_def)
                            else:
                                if wp.static(traced):
                                    emit_fast(tb, lane, RESUME_PUSH, stack_addr(ap, lane, sp), d_e)
                                    dstack[sp] = d_e
                                stack[sp] = e
                                sp += 1
                                max_sp = wp.max(max_sp, sp + n_def)
                        else:
                            node = e
                            depth = d_e
                            have = True
                    else:
                        if kept != i:
                            if wp.static(spill):
                                dst = SPILL_STACK_ENTRIES - 1 - kept
                                if wp.static(traced):
                                    emit_fast(tb, lane, DEFER_KEEP, spill_addr(ap, lane, gcap - 1 - kept), d_e)
                                    dstack[dst] = d_e
                                stack[dst] = e
                            else:
                                if wp.static(traced):
                                    emit_fast(tb, lane, DEFER_KEEP, stack_addr(ap, lane, cap - 1 - kept), d_e)
                                    dstack[cap - 1 - kept] = d_e
                                stack[cap - 1 - kept] = e
                        kept += 1
                        min_def = wp.min(min_def, e)
                n_def = kept
                if wp.static(spill):
                    if finished:
                        break
            while True:
                n_nodes += 1
                if wp.static(traced):
                    emit_fast(tb, lane, FETCH_NODE, ap.node_base + wp.uint64(node) * wp.uint64(NODE_BYTES), depth)
                if wp.static(inline):
                    nd = bvh.inline_nodes[node]
                    r0 = nd.ref0
                    r1 = nd.ref1
                    in0 = bool(False)
                    in1 = bool(False)
                    t0 = float(0.0)
                    t1 = float(0.0)
                    if r0 < 0:
                        # a leaf: its triangle came with the node
                        n_tris += 1
                        if wp.static(traced):
                            emit_fast(tb, lane, LEAF_TRI, wp.uint64(0), depth)
                        t = ray_triangle(pre, nd.lo0, nd.hi0, nd.lo1, tmin, best_t)
                        if t >= 0.0:
                            best_t = t
                            best = nd.w1
                            if any_hit != 0:
                                finished = True
                                break
                    else:
                        t0 = ray_box(pre, nd.lo0, nd.hi0, tmin, best_t)
                        t1 = ray_box(pre, nd.lo1, nd.hi1, tmin, best_t)
                        in0 = t0 >= 0.0
                        in1 = t1 >= 0.0
                else:
                    nd = bvh.nodes[node]
                    r0 = nd.link[0]
                    r1 = nd.link[1]
                    t0 = ray_box(pre, nd.lo0, nd.hi0, tmin, best_t)
                    t1 = ray_box(pre, nd.lo1, nd.hi1, tmin, best_t)
                    # triangles of the hit leaf children, child 0's first, as one run
                    hit0, hit1, n0, n1 = hit_children(nd, t0, t1)
                    if n0 + n1 > 0:
                        best_t, found, tested = intersect_leaves(pre, bvh.tri_xyz, -1 - r0, n0, -1 - r1, n1, tmin,
                                                                 best_t, any_hit)
                        n_tris += tested
                        if wp.static(traced):
                            for kk in range(tested):
                                ti = leaf_triangle(-1 - r0, n0, -1 - r1, kk)
                                emit_fast(tb, lane, FETCH_TRI, ap.tri_base + wp.uint64(ti) * wp.uint64(TRI_BYTES),
                                          depth + 1)
                        if found >= 0:
                            best = found
                            if any_hit != 0:
                                finished = True
                                break
                    # Branches, not selects, pick the next node: a predicted branch lets the CPU
                    # fetch the next record before the box tests finish; with selects the fetch
                    # waits for them (measured 25-30% slower on Sponza, as were branch-free hits).
                    in0 = hit0 and r0 >= 0
                    in1 = hit1 and r1 >= 0
                if wp.static(treelets):
                    # children of a later treelet are deferred, not visited (child 0 first)
                    for c in range(2):
                        rc = wp.where(c == 0, r0, r1)
                        if wp.where(c == 0, in0, in1) and rc >= tl_end:
                            if wp.static(spill):
                                if nb * cap + n_def >= gcap:
                                    status = STATUS_OVERFLOW
                                    finished = True
                                    break
                                if wp.static(traced):
                                    emit_fast(tb, lane, DEFER, spill_addr(ap, lane, gcap - 1 - n_def), depth + 1)
                                    dstack[SPILL_STACK_ENTRIES - 1 - n_def] = depth + 1
                                stack[SPILL_STACK_ENTRIES - 1 - n_def] = rc
                                n_def += 1
                                max_sp = wp.max(max_sp, nb * (cap - 1) + sp - 1 + n_def)
                            else:
                                if sp + n_def >= cap:
                                    status = STATUS_OVERFLOW
                                    finished = True
                                    break
                                if wp.static(traced):
                                    emit_fast(tb, lane, DEFER, stack_addr(ap, lane, cap - 1 - n_def), depth + 1)
                                    dstack[cap - 1 - n_def] = depth + 1
                                stack[cap - 1 - n_def] = rc
                                n_def += 1
                                max_sp = wp.max(max_sp, sp + n_def)
                            min_def = wp.min(min_def, rc)
                            if c == 0:
                                in0 = False
                            else:
                                in1 = False
                    if finished:
                        break  # the deferral overflowed
                if in0 and in1:
                    if wp.static(spill):
                        if sp == cap:
                            # the LDS part is full: spill its cap - 1 entries to the next global block
                            if (nb + 1) * cap + n_def > gcap:
                                status = STATUS_OVERFLOW
                                finished = True
                                break
                            if wp.static(traced):
                                for s in range(1, cap):
                                    d_s = dstack[nb * (cap - 1) + s - 1]
                                    emit_fast(tb, lane, SPILL_LOAD, stack_addr(ap, lane, s), d_s)
                                    emit_fast(tb, lane, SPILL_STORE, spill_addr(ap, lane, nb * cap + s), d_s)
                            nb += 1
                            sp = 1
                        swap = t1 < t0
                        lp = nb * (cap - 1) + sp - 1
                        if wp.static(traced):
                            emit_fast(tb, lane, PUSH, stack_addr(ap, lane, sp), depth + 1)
                            dstack[lp] = depth + 1
                        stack[lp] = wp.where(swap, r0, r1)
                        sp += 1
                        max_sp = wp.max(max_sp, lp + 1 + n_def)
                        node = wp.where(swap, r1, r0)
                        depth += 1
                    else:
                        if sp + n_def >= cap:
                            status = STATUS_OVERFLOW
                            finished = True
                            break
                        swap = t1 < t0
                        if wp.static(traced):
                            emit_fast(tb, lane, PUSH, stack_addr(ap, lane, sp), depth + 1)
                            dstack[sp] = depth + 1
                        stack[sp] = wp.where(swap, r0, r1)
                        sp += 1
                        max_sp = wp.max(max_sp, sp + n_def)
                        node = wp.where(swap, r1, r0)
                        depth += 1
                elif in0 or in1:
                    node = wp.where(in0, r0, r1)
                    depth += 1
                else:
                    if wp.static(spill):
                        sp -= 1
                        pop_pc = int(POP)  # or REFILL_POP, the pop of a refilled block's top
                        if sp == 0:
                            # the sentinel: refill the LDS part from the last global block, or stop
                            if wp.static(traced):
                                emit_fast(tb, lane, POP, stack_addr(ap, lane, 0), depth)
                            if nb == 0:
                                sp = 1  # the sentinel stays in slot 0 (the next treelet pass)
                                break
                            nb -= 1
                            if wp.static(traced):
                                for s in range(1, cap):
                                    d_s = dstack[nb * (cap - 1) + s - 1]
                                    emit_fast(tb, lane, REFILL_LOAD, spill_addr(ap, lane, nb * cap + s), d_s)
                                    emit_fast(tb, lane, REFILL_STORE, stack_addr(ap, lane, s), d_s)
                            sp = cap - 1
                            pop_pc = REFILL_POP
                        lp = nb * (cap - 1) + sp - 1
                        node = stack[lp]
                        if wp.static(traced):
                            depth = dstack[lp]
                            emit_fast(tb, lane, pop_pc, stack_addr(ap, lane, sp), depth)
                    else:
                        if sp == 0:
                            break
                        sp -= 1
                        node = stack[sp]
                        if wp.static(traced):
                            depth = dstack[sp]
                            emit_fast(tb, lane, POP, stack_addr(ap, lane, sp), depth)
            if wp.static(not treelets):
                break
            if finished:
                break
            have = False
        if wp.static(traced):
            emit_fast(tb, lane, STORE_HIT, ap.hit_base + wp.uint64(lane) * wp.uint64(HIT_BYTES), 0)
        hit = status == STATUS_OK and best >= 0
        tri = best  # inline: the leaf's input triangle id
        if wp.static(not inline):
            if hit:
                tri = bvh.tri_ids[best]
        store_lane(out, tid, hit, tri, best_t, status, n_nodes, n_tris, max_sp, n_entered)

    return stack_traverse


#: The kernels, with and without recording, compiled from the one source above:
#: ``KERNELS[(traced, treelets, inline, spill)]`` (treelets: the implicit-stack-lds schedule;
#: inline: the bvh2-inline-64 layout; spill: an LDS stack that spills to a global stack).
KERNELS = {(traced, treelets, inline, spill): _make_kernel(traced, treelets, inline, spill)
           for traced in (True, False) for treelets in (False, True) for inline in (False, True)
           for spill in (False, True)}
KERNEL_TRACED = KERNELS[(True, False, False, False)]
KERNEL_PLAIN = KERNELS[(False, False, False, False)]
#: The same source with the treelet schedule compiled in (implicit-stack-lds).
KERNEL_TREELETS_TRACED = KERNELS[(True, True, False, False)]
KERNEL_TREELETS_PLAIN = KERNELS[(False, True, False, False)]
