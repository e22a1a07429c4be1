"""Single ray per lane, stackless traversal of the 32-byte skip-link BVH, with or without treelets.

The tree is the :class:`simt_raycast.layout.SkipLayout`: one record per tree
node in depth-first pre-order, each with its own box, a skip link to the record
after its subtree and a leaf word. The loop is the measurements'
``singular_stackless`` kernel::

    node = root
    while node != END:                       # END = the record count M
        n = FETCH(node); node = n.skip
        if the ray hits n.box within its current best distance:
            if n is a leaf: intersect its triangles
            else: node = first child (the next record)

There is no stack and no stack traffic; the visiting order is fixed (child 0
first, never near-child-first) and each visited node costs one 32-byte fetch
and one box test. Closest-hit rays shrink their interval as they find hits;
any-hit rays leave at their first hit.

Indexed leaves (``triangle_layout = "indexed"``, compiled in with ``wp.static``)
------------------------------------------------------------------------------

The leaf of AMD's RadeonRays skip-link kernel (GPUOpen-LibrariesAndSDKs/
RadeonRays_SDK commit ff90589, ``RadeonRays/src/kernels/CL/
intersect_bvh2_skiplinks.cl`` L142-155): each triangle of a hit leaf is a
face record (:class:`simt_raycast.layout.IndexedTriangleLayout`, 20 bytes),
of which the test reads its three vertex indices (FETCH_FACE: 12 bytes, the
one ``flat_load_dwordx3`` clang emits for them), then the three vertices it
names (FETCH_V0, FETCH_V1, FETCH_V2: 16 bytes each, an OpenCL ``float3``,
one ``flat_load_dwordx4``), which depend on the face load and not on each
other. ``tri-48`` reads the 48-byte triangle record instead (FETCH_TRI).

The traced kernel records each node's BVH depth without a table lookup per
node: a first child lies one level below its parent, so only a skip link reads
the layout's depth table (at the record the link leads to).

Treelet schedule (``implicit``, compiled in with ``wp.static``)
---------------------------------------------------------------

The same order cut into treelets of ``T = treelet_nodes`` contiguous records:
treelet ``k`` is records ``[k T, (k + 1) T)``. The wave walks the treelets in
order; TREELET, a wave-uniform marker (the compare of every lane's next record
with the treelet's end, reduced over the wave, and the scalar branch on the
result), heads each pass and is declared in the program so that the replay
charges it even when no lane has work in the treelet. Inside treelet ``k`` a
lane whose next record lies in it marks TREELET_ENTER and advances while its
next record lies below ``(k + 1) T``; a lane whose next record lies further on
is parked and resumes when the wave reaches that record's treelet. Skip links
and first-child links only point forward, so a lane's sequence of visited
records is exactly the stackless one and every lane finishes within one pass
over the treelets. The treelet bounds are computed from ``k``; no table is read.
"""

from __future__ import annotations

import warp as wp

from cachemodel.program import Instr, Kind, If, Loop, Op, Program, Seq, Space

from . import resources
from .emitter import TraceBuffers, emit_fast
from .intersect import ray_box, ray_triangle, ray_triangle_at
from .stack_traversal import (HIT_BYTES, RAY_BYTES, STATUS_OK, TRI_BYTES, LaneOut, Rays, lane_ray, store_lane)

NODE_BYTES = 32  #: see simt_raycast.layout.SkipLayout
LEAF_COUNT_BITS = 4  #: leaf word = first * 16 + count (simt_raycast.layout.SkipLayout)

FACE_BYTES = 20  #: a face record of simt_raycast.layout.IndexedTriangleLayout
FACE_READ_BYTES = 12  #: what a triangle test reads of it: the three vertex indices
VERTEX_BYTES = 16  #: a vertex record (an OpenCL float3)
TRIANGLE_LAYOUTS = ("tri-48", "indexed")  #: the stackless kernel's triangle layouts (simt_raycast.layout)

# Program counters (the same numbers as the stack family's where the meaning is the same).
LOAD_RAY, FETCH_NODE, FETCH_TRI, STORE_HIT, TREELET, TREELET_ENTER = 0, 1, 2, 5, 6, 7
# ... and those of indexed leaves (numbers the stack family does not use).
FETCH_FACE, FETCH_V0, FETCH_V1, FETCH_V2 = 21, 22, 23, 24

# --- kernel resources ---------------------------------------------------------------
# VGPRs per lane and the VALU work of the box and triangle tests come from the
# compiled OpenCL rendering (kernels/resources.toml, see kernels/resources.py).
# The treelet loop's head has no probe of its own: the compare of the next
# record with the treelet's end and the wave's vote (v_cmp, then a scalar
# branch on its mask), counted from the kernel below.
TREELET_TEST_VALU_OPS = 2  # estimate (no probe)


def program(name: str, *, res: resources.KernelResources, treelets: bool = False,
            triangle_layout: str = "tri-48") -> Program:
    """The declared program of the stackless traversal.

    Args:
        name: the program's name (the variant's).
        res: the kernel's resources.
        treelets: the implicit schedule.
        triangle_layout: ``tri-48`` or ``indexed`` (see the module docstring).

    Raises:
        ValueError: an unknown triangle layout.
    """
    if triangle_layout not in TRIANGLE_LAYOUTS:
        raise ValueError(f"triangle_layout must be one of {', '.join(TRIANGLE_LAYOUTS)}, got {triangle_layout!r}")
    instrs = [
        Instr(LOAD_RAY, "LOAD_RAY", Kind.LOAD, Space.GLOBAL, RAY_BYTES),
        Instr(FETCH_NODE, "FETCH_NODE", Kind.LOAD, Space.GLOBAL, NODE_BYTES, valu_ops=res.box_test_valu_ops),
    ]
    if triangle_layout == "indexed":
        # the vertex addresses come from the face; the test's VALU work waits for the last vertex
        # (vmcnt counts in order, so for all three)
        instrs += [
            Instr(FETCH_FACE, "FETCH_FACE", Kind.LOAD, Space.GLOBAL, FACE_READ_BYTES),
            Instr(FETCH_V0, "FETCH_V0", Kind.LOAD, Space.GLOBAL, VERTEX_BYTES, waits_for=(FETCH_FACE,)),
            Instr(FETCH_V1, "FETCH_V1", Kind.LOAD, Space.GLOBAL, VERTEX_BYTES, waits_for=(FETCH_FACE,)),
            Instr(FETCH_V2, "FETCH_V2", Kind.LOAD, Space.GLOBAL, VERTEX_BYTES, valu_ops=res.tri_test_valu_ops,
                  waits_for=(FETCH_FACE,)),
        ]
        triangle = Seq(Op(FETCH_FACE), Op(FETCH_V0), Op(FETCH_V1), Op(FETCH_V2))
    else:
        instrs.append(Instr(FETCH_TRI, "FETCH_TRI", Kind.LOAD, Space.GLOBAL, TRI_BYTES,
                            valu_ops=res.tri_test_valu_ops))
        triangle = Op(FETCH_TRI)
    instrs.append(Instr(STORE_HIT, "STORE_HIT", Kind.STORE, Space.GLOBAL, HIT_BYTES))
    walk = Loop(Seq(Op(FETCH_NODE), Loop(triangle)))
    if treelets:
        instrs += [Instr(TREELET, "TREELET", Kind.MARKER, valu_ops=TREELET_TEST_VALU_OPS),
                   Instr(TREELET_ENTER, "TREELET_ENTER", Kind.MARKER)]
        walk = Loop(Seq(Op(TREELET), If(Seq(Op(TREELET_ENTER), walk))))
    return Program(name, tuple(instrs),
                   Seq(Op(LOAD_RAY), walk, Op(STORE_HIT)),
                   vgprs_per_lane=res.vgprs_per_lane, sgprs_per_wave=res.sgprs_per_wave,
                   lds_bytes_per_wave=0, waves_per_workgroup=1)


@wp.struct
class SkipNode:
    """One 32-byte record of simt_raycast.layout.SkipLayout, read with one load."""

    lo: wp.vec3
    hi: wp.vec3
    skip: wp.int32  # record after this node's subtree (M past the end)
    leaf: wp.int32  # -1 for an inner node, else first * 16 + count


@wp.struct
class Face:
    """One 20-byte face record of simt_raycast.layout.IndexedTriangleLayout."""

    i0: wp.int32
    i1: wp.int32
    i2: wp.int32
    shape: wp.int32
    prim: wp.int32


@wp.struct
class SkipArrays:
    """The skip-link layout as the kernel reads it, with the triangles of one triangle layout.

    ``tri_xyz`` holds the tri-48 triangles, ``faces`` and ``verts`` the indexed
    ones; a run fills those of its layout (the others may be empty).
    """

    nodes: wp.array(dtype=SkipNode)  # (M,)
    depth: wp.array(dtype=wp.int32)  # (M,): BVH depth of each node
    tri_xyz: wp.array(dtype=wp.float32)  # (9 N,): leaf-ordered triangles
    tri_ids: wp.array(dtype=wp.int32)  # (N,): input-file triangle id
    faces: wp.array(dtype=Face)  # (N,): leaf-ordered faces
    verts: wp.array(dtype=wp.vec3)  # (V,): the vertices the faces index


@wp.struct
class SkipParams:
    """Base addresses (simulated address space) and the treelet size."""

    ray_base: wp.uint64
    hit_base: wp.uint64
    node_base: wp.uint64
    tri_base: wp.uint64  # the triangle records, or the face records of indexed leaves
    treelet_nodes: int  # records per treelet (treelet schedule only)
    vert_base: wp.uint64  # the vertex records (indexed leaves only)


def _make_kernel(traced: bool, treelets: bool, indexed: bool = False):
    @wp.kernel(module="unique", enable_backward=False, module_options={"optimization_level": 3})
    def stackless_traverse(rays: Rays, sk: SkipArrays, ap: SkipParams, any_hit: int, lane_base: int,
                           tb: TraceBuffers, out: LaneOut):
        tid = wp.tid()
        lane = lane_base + tid
        tmin, best_t, pre = lane_ray(rays, tid)
        if wp.static(traced):
            emit_fast(tb, lane, LOAD_RAY, ap.ray_base + wp.uint64(lane) * wp.uint64(RAY_BYTES), 0)
        best = int(-1)
        n_nodes = int(0)
        n_tris = int(0)
        n_entered = int(0)
        m = sk.nodes.shape[0]
        node = int(0)
        k = int(0)
        end = m
        # BVH depth of ``node`` for the trace: a first child lies one level below its parent;
        # only a skip link needs the depth table (the traced kernel only)
        depth = int(0)
        if wp.static(traced):
            depth = sk.depth[0]
        while True:
            if wp.static(treelets):
                if node >= m:
                    break
                if wp.static(traced):
                    emit_fast(tb, lane, TREELET, wp.uint64(0), 0)
                end = wp.min((k + 1) * ap.treelet_nodes, m)
                k += 1
                if node >= end:
                    continue  # parked until the wave reaches the treelet of its next record
                n_entered += 1
                if wp.static(traced):
                    emit_fast(tb, lane, TREELET_ENTER, wp.uint64(0), 0)
            while node < end:
                n_nodes += 1
                if wp.static(traced):
                    emit_fast(tb, lane, FETCH_NODE, ap.node_base + wp.uint64(node) * wp.uint64(NODE_BYTES), depth)
                nd = sk.nodes[node]
                nxt = nd.skip
                down = False
                if ray_box(pre, nd.lo, nd.hi, tmin, best_t) >= 0.0:
                    if nd.leaf < 0:
                        nxt = node + 1
                        down = True
                    else:
                        first = nd.leaf >> LEAF_COUNT_BITS
                        cnt = nd.leaf & ((1 << LEAF_COUNT_BITS) - 1)
                        for ti in range(first, first + cnt):
                            n_tris += 1
                            if wp.static(indexed):
                                if wp.static(traced):
                                    emit_fast(tb, lane, FETCH_FACE,
                                              ap.tri_base + wp.uint64(ti) * wp.uint64(FACE_BYTES), depth)
                                f = sk.faces[ti]
                                if wp.static(traced):
                                    emit_fast(tb, lane, FETCH_V0,
                                              ap.vert_base + wp.uint64(f.i0) * wp.uint64(VERTEX_BYTES), depth)
                                    emit_fast(tb, lane, FETCH_V1,
                                              ap.vert_base + wp.uint64(f.i1) * wp.uint64(VERTEX_BYTES), depth)
                                    emit_fast(tb, lane, FETCH_V2,
                                              ap.vert_base + wp.uint64(f.i2) * wp.uint64(VERTEX_BYTES), depth)
                                t = ray_triangle(pre, sk.verts[f.i0], sk.verts[f.i1], sk.verts[f.i2], tmin, best_t)
                            else:
                                if wp.static(traced):
                                    emit_fast(tb, lane, FETCH_TRI,
                                              ap.tri_base + wp.uint64(ti) * wp.uint64(TRI_BYTES), depth)
                                t = ray_triangle_at(pre, sk.tri_xyz, ti, tmin, best_t)
                            if t >= 0.0:
                                best_t = t
                                best = ti
                                if any_hit != 0:
                                    break
                        if any_hit != 0 and best >= 0:
                            nxt = m  # an any-hit ray leaves at its first hit
                if wp.static(traced):
                    if down:
                        depth += 1
                    elif nxt < m:
                        depth = sk.depth[nxt]
                node = nxt
            if wp.static(not treelets):
                break
        if wp.static(traced):
            emit_fast(tb, lane, STORE_HIT, ap.hit_base + wp.uint64(lane) * wp.uint64(HIT_BYTES), 0)
        tri = int(-1)
        if best >= 0:
            tri = sk.tri_ids[best]
        store_lane(out, tid, best >= 0, tri, best_t, STATUS_OK, n_nodes, n_tris, 0, n_entered)

    return stackless_traverse


#: The kernels, with and without recording, compiled from the one source above:
#: ``KERNELS[(traced, treelets, indexed)]`` (treelets: the implicit schedule; indexed: the
#: indexed triangle layout).
KERNELS = {(traced, treelets, indexed): _make_kernel(traced, treelets, indexed)
           for traced in (True, False) for treelets in (False, True) for indexed in (False, True)}
KERNEL_TRACED = KERNELS[(True, False, False)]
KERNEL_PLAIN = KERNELS[(False, False, False)]
#: The same source with the treelet schedule compiled in (implicit).
KERNEL_TREELETS_TRACED = KERNELS[(True, True, False)]
KERNEL_TREELETS_PLAIN = KERNELS[(False, True, False)]
