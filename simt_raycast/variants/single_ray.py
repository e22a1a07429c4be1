"""The single-ray families: one ray per lane, the stack kernel and the stackless kernel.

Both go through one launcher, :func:`launch_chunks`: the rays are cut into
chunks of whole wavefronts and two Python threads launch the Warp kernel on
them (:func:`simt_raycast.variants.events.run_chunks`); a CPU launch runs its
lanes one after the other, so the events come out sorted by lane. A chunk
whose events overflow the room it has is rerun with more. What differs
between the families is a table: the kernel to launch, the node layout's
arrays, the launch's address parameters, the program and the address map
(:class:`SingleRayFamily` and its two subclasses).

The variants themselves are registered at the end of this module (the README's
variants table is generated from those records).
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

import kernels
from kernels import emitter
from kernels import stack_traversal as st
from kernels import stackless_traversal as sl
from kernels.resources import KernelSpec

from ..addressmap import AddressMap
from ..layout import treelet_record_ends
from ..rays import Hits, RaySet
from .events import WAVE, EventStore, empty_buffers, finish_events, run_chunks, chunk_starts, slot_store
from . import resources
from .registry import Family, Params, RunOptions, Variant, param, register_variant
from .result import StackOverflowError, TraversalResult
from .stats import finish_stats


def _uses_treelets(v: Variant) -> bool:
    return v.treelets


def _lds_stack(v: Variant) -> bool:
    return v.placement == "lds"


_TREELET_DOC = ("tree nodes per treelet of the treelet variants (the measurements' 4,096 for trees below "
                "16,384 nodes, else 65,536)")


#: The stack size of a stack outside LDS (global, scratch): the project's earlier default for every
#: placement, which the LDS stack keeps as an option (``stack_entries=64, global_stack_entries=0``).
DEFAULT_STACK_ENTRIES = 64

#: Each single-ray variant's configuration before RadeonRays' kernels became the defaults (issue 13),
#: as the parameters that give it (bench/check_trace_identity.py keeps its traces bit-identical).
EARLIER_CONFIGURATIONS = {
    "stack-lds": {"stack_entries": 64, "global_stack_entries": 0, "node_layout": "bvh2-64"},
    "stack-global": {"stack_entries": 64, "node_layout": "bvh2-64"},
    "stack-scratch": {"stack_entries": 64, "node_layout": "bvh2-64"},
    "stackless": {"triangle_layout": "tri-48"},
    "implicit": {"triangle_layout": "tri-48"},
    "implicit-stack-lds": {"stack_entries": 64, "global_stack_entries": 0, "node_layout": "bvh2-64"},
}


@dataclass(frozen=True)
class StackParams(Params):
    """Parameters of the stack family (``stack-lds``, ``stack-global``, ``stack-scratch``, ``implicit-stack-lds``).

    The LDS variants' defaults are RadeonRays' short stack and node of
    ``intersect_bvh2_lds.cl`` (GPUOpen-LibrariesAndSDKs/RadeonRays_SDK commit
    ff90589, L35-37 and L39-52): 16 LDS slots a lane, a 32-entry global stack a
    ray (two blocks of 16: by default twice the LDS slots) that a full LDS
    stack spills 15 entries to, and the 64-byte node with the triangle in the
    leaf. Their LDS layout stays interleaved with stride 64,
    the layout of RadeonRays' 2016 ``fatbvh.cl`` (tag 2.0.1, commit b22632c,
    L146-147: ``lsptr += 64``) with the same 16-slot stack and 15-entry spills;
    the 2018 ``intersect_bvh2_lds.cl`` keeps each lane's slots contiguous
    (L103), which ``lds_layout="contiguous"`` gives. The earlier configuration
    is ``stack_entries=64, global_stack_entries=0, node_layout="bvh2-64"``.
    """

    # the sensitivity run's alternatives: RadeonRays' 16 LDS slots, the project's earlier 64, and the
    # issue's measured range of 16 to 128 entries (Sponza's deepest stack is 15)
    stack_entries: int | None = param(None, "traversal stack capacity per lane, in entries (of an LDS stack: its "
                                      "LDS slots, the sentinel's slot 0 included when it spills)", at_least=1,
                                      at_most=st.MAX_STACK_ENTRIES,
                                      none=f"{st.RR_LDS_STACK_ENTRIES} in LDS (RadeonRays' LDS_STACK_SIZE), "
                                           f"else {DEFAULT_STACK_ENTRIES}", sensitivity=(16, 32, 64, 128))
    stack_entry_bytes: int = param(st.STACK_ENTRY_BYTES, "bytes of a stack entry (2: 16-bit node references, "
                                   "refused when the tree's references do not fit)", choices=st.STACK_ENTRY_CHOICES)
    lds_layout: str = param("interleaved", "LDS stack layout: entry i of all lanes together (interleaved), or each "
                            "lane's entries together (contiguous)", choices=("interleaved", "contiguous"),
                            applies=_lds_stack, sensitivity=("contiguous",))
    global_stack_entries: int | None = param(None, "entries of a ray's global stack that a full LDS stack spills "
                                             "all but its sentinel to and refills from (0: no spill, a full LDS "
                                             "stack overflows)", at_least=0, at_most=st.MAX_GLOBAL_STACK_ENTRIES,
                                             applies=_lds_stack, sensitivity=(0,),
                                             none="2 x stack_entries: two spilled blocks, RadeonRays' STACK_SIZE "
                                                  f"{st.RR_GLOBAL_STACK_ENTRIES} for its {st.RR_LDS_STACK_ENTRIES} "
                                                  "LDS slots")
    node_layout: str | None = param(None, "node layout: two child boxes with the triangles in their own buffer "
                                    "(bvh2-64), or RadeonRays' bvh2_lds node with the triangle in the leaf node "
                                    "(bvh2-inline-64, leaves of one triangle)", choices=st.NODE_LAYOUTS, kind=str,
                                    sensitivity=st.NODE_LAYOUTS,
                                    none="bvh2-inline-64 in LDS (RadeonRays intersect_bvh2_lds.cl), else bvh2-64")
    treelet_nodes: int | None = param(None, _TREELET_DOC, at_least=1, applies=_uses_treelets,
                                      none="4,096 below 16,384 nodes, else 65,536")


@dataclass(frozen=True)
class StacklessParams(Params):
    """Parameters of the stackless family (``stackless``, ``implicit``).

    The default triangle layout is the leaf of RadeonRays' skip-link kernel
    (``intersect_bvh2_skiplinks.cl`` L142-155 at commit ff90589: a face record,
    then the three vertices it indexes); ``tri-48`` is the earlier default.
    """

    treelet_nodes: int | None = param(None, _TREELET_DOC, at_least=1, applies=_uses_treelets,
                                      none="4,096 below 16,384 nodes, else 65,536")
    triangle_layout: str = param("indexed", "triangle layout: 20-byte faces that index 16-byte vertices "
                                 "(indexed, RadeonRays intersect_bvh2_skiplinks.cl), or 48-byte triangle "
                                 "records (tri-48)", choices=sl.TRIANGLE_LAYOUTS,
                                 sensitivity=sl.TRIANGLE_LAYOUTS)


class SingleRayFamily(Family):
    """What the stack and stackless families share: one launcher, a table of kernels, the statistics."""

    def launch(self, variant: Variant, accel, rays: RaySet, params, run_params: dict, lanes: tuple,
               options: RunOptions) -> TraversalResult:
        lane0, lane1 = lanes
        amap = self.address_map(variant, accel, len(rays), run_params)
        kernel = self.kernel(variant, run_params, options.traced)
        outs, events, n_events, seconds = launch_chunks(
            kernel, self.arrays(accel, run_params), self.address_params(variant, accel, amap, run_params), rays,
            lane0, lane1,
            traced=options.traced, keep_events=options.keep_events, threads=options.threads,
            chunk_rays=options.chunk_rays, events_per_ray_hint=options.events_per_ray_hint or 160,
            progress=options.progress)
        status = outs["status"]
        n_over = int(np.count_nonzero(status == st.STATUS_OVERFLOW))
        if n_over and not options.allow_overflow:
            first = lane0 + int(np.argmax(status == st.STATUS_OVERFLOW))
            g = int(run_params.get("global_stack_entries", 0))
            what = (f"{run_params['stack_entries']}-entry LDS stack and its {g}-entry global stack" if g else
                    f"{run_params['stack_entries']}-entry traversal stack")
            more = (f"more stack entries (at most {st.MAX_STACK_ENTRIES}) or global stack entries (at most "
                    f"{st.MAX_GLOBAL_STACK_ENTRIES})" if g else f"more stack entries (at most {st.MAX_STACK_ENTRIES})")
            raise StackOverflowError(f"{n_over} of {lane1 - lane0} rays overflowed the {what} (first: ray {first}); "
                                     f"use {more}")
        stats = {}
        if variant.treelets:
            stats = {"treelet_nodes": int(run_params["treelet_nodes"]), "treelets": int(run_params["treelets"]),
                     "rays": int(len(outs["treelets"])), "treelets_entered": int(outs["treelets"].sum())}
        if options.traced and options.compare_with_stack and self.compares_with_stack(variant):
            stats.update(_compare_with_stack(accel, rays, lane0, lane1, outs, self.node_bytes, options.threads,
                                             run_params.get("node_layout") if isinstance(self, StackFamily)
                                             else None))
        return TraversalResult(variant=variant.name, program=self.program(variant, run_params),
                               hits=Hits(tri=outs["tri"], t=outs["t"]), events=events, address_map=amap,
                               status=status, nodes=outs["nodes"], tris=outs["tris"], max_stack=outs["max_sp"],
                               seconds=seconds, n_events=n_events, params=run_params, stats=finish_stats(stats))

    def compares_with_stack(self, variant: Variant) -> bool:
        """Whether a traced run of ``variant`` reports its nodes fetched against ``stack-lds``'s."""
        return True

    @abc.abstractmethod
    def kernel(self, variant: Variant, run_params: dict, traced: bool):
        """The Warp kernel of a run with these parameters (traced or plain)."""

    def treelet_nodes(self, accel, params) -> int:
        tn = params.treelet_nodes
        return accel.default_treelet_nodes() if tn is None else int(tn)


class StackFamily(SingleRayFamily):
    """The stack kernel (:mod:`kernels.stack_traversal`): its stack in LDS, global memory or scratch."""

    name = "stack"
    Params = StackParams
    kernel_module = "kernels/stack_traversal.py"
    node_bytes = st.NODE_BYTES

    @staticmethod
    def _resolve(variant: Variant, params: StackParams) -> tuple[int, str, int]:
        """``(stack_entries, node_layout, global_stack_entries)`` of ``params``, the defaults filled in."""
        lds = variant.placement == "lds"
        entries = params.stack_entries
        if entries is None:
            entries = st.RR_LDS_STACK_ENTRIES if lds else DEFAULT_STACK_ENTRIES
        layout = params.node_layout or ("bvh2-inline-64" if lds else "bvh2-64")
        spill = params.global_stack_entries
        if spill is None:
            spill = st.RR_GLOBAL_STACK_ENTRIES // st.RR_LDS_STACK_ENTRIES * entries
        return entries, layout, int(spill) if lds else 0

    def rendering(self, variant: Variant, run_params: dict) -> KernelSpec:
        # stack.cl's sections for the node layout and the spilling stack, and its LDS size
        extra = []
        entries = int(run_params.get("stack_entries", DEFAULT_STACK_ENTRIES))
        if entries != DEFAULT_STACK_ENTRIES:
            extra.append(("RT_STACK_ENTRIES", entries))
        if run_params.get("node_layout") == "bvh2-inline-64":
            extra.append(("RT_INLINE_LEAF", 1))
        spill = int(run_params.get("global_stack_entries", 0))
        if spill:
            extra += [("RT_SPILL", 1), ("RT_GLOBAL_STACK_ENTRIES", spill)]
        r = variant.rendering
        probe = "box2_inline" if run_params.get("node_layout") == "bvh2-inline-64" else r.box_probe
        return KernelSpec(r.source, tuple(r.defines) + tuple(extra), probe)

    def configurations(self, variant: Variant) -> tuple:
        if variant.placement == "lds":
            return ({"node_layout": "bvh2-64"}, {"global_stack_entries": 0},
                    {"stack_entries": DEFAULT_STACK_ENTRIES, "global_stack_entries": 0, "node_layout": "bvh2-64"})
        return ({"node_layout": "bvh2-inline-64"},)

    def resolved(self, variant: Variant, params: StackParams) -> dict:
        entries, layout, spill = self._resolve(variant, params)
        out = {**params.to_dict(), "stack_entries": entries, "node_layout": layout}
        if variant.placement == "lds":
            out["global_stack_entries"] = spill
        return out

    def configuration_rendering(self, variant: Variant, given: dict) -> KernelSpec:
        entries, layout, spill = self._resolve(variant, variant.make_params(given))
        return self.rendering(variant, {"stack_entries": entries, "node_layout": layout,
                                        "global_stack_entries": spill})

    def configure(self, variant: Variant, accel, params: StackParams) -> dict:
        lds = variant.placement == "lds"
        entries, layout, spill = self._resolve(variant, params)
        if spill:
            if entries < 2:
                raise ValueError(f"stack_entries must be at least 2 when a full LDS stack spills (slot 0 holds the "
                                 f"sentinel), got {entries}; or set global_stack_entries 0")
            if spill < entries:
                raise ValueError(f"global_stack_entries must be 0 or at least stack_entries ({entries}: a spill "
                                 f"writes a block of that many slots), got {spill}")
        n_records = accel.inline.n_records if layout == "bvh2-inline-64" else len(accel.nodes.refs)
        if params.stack_entry_bytes == 2 and n_records - 1 > st.MAX_REF_16:
            raise ValueError(f"2-byte stack entries cannot hold the node references of {accel.scene.name}: its BVH "
                             f"has {n_records:,} node records, references up to {n_records - 1:,} need more than 16 "
                             f"bits (at most {st.MAX_REF_16 + 1:,} records); use 4-byte entries")
        rp = {"stack_entries": entries, "placement": variant.placement, "wave_size": WAVE,
              "stack_entry_bytes": params.stack_entry_bytes, "node_layout": layout}
        if lds:
            rp["lds_layout"] = params.lds_layout
            rp["global_stack_entries"] = spill
        if variant.treelets:
            tn = self.treelet_nodes(accel, params)
            rp.update(treelet_nodes=tn, treelets=int(len(self._treelet_ends(accel, layout, tn))))
        return rp

    @staticmethod
    def _treelet_ends(accel, layout: str, treelet_nodes: int) -> np.ndarray:
        return treelet_record_ends(accel.bvh, treelet_nodes, inline=layout == "bvh2-inline-64")

    def kernel(self, variant: Variant, run_params: dict, traced: bool):
        return st.KERNELS[(traced, variant.treelets, run_params.get("node_layout") == "bvh2-inline-64",
                           int(run_params.get("global_stack_entries", 0)) > 0)]

    def program(self, variant: Variant, run_params: dict):
        prog = st.program(variant.placement, int(run_params["stack_entries"]), variant.name,
                          res=resources.of(variant, run_params), entry_bytes=int(run_params["stack_entry_bytes"]),
                          treelets=variant.treelets, node_layout=run_params.get("node_layout", "bvh2-64"),
                          spill=int(run_params.get("global_stack_entries", 0)) > 0)
        return resources.costed(prog, variant, run_params)

    def address_map(self, variant: Variant, accel, n_rays: int, run_params: dict) -> AddressMap:
        entries, entry_bytes = int(run_params["stack_entries"]), int(run_params["stack_entry_bytes"])
        regions = [("rays", n_rays * st.RAY_BYTES), ("hits", n_rays * st.HIT_BYTES)]
        if run_params.get("node_layout") == "bvh2-inline-64":
            regions.append(("nodes", accel.inline.nbytes))  # the triangles are in the leaf nodes
        else:
            regions += [("nodes", len(accel.nodes.refs) * st.NODE_BYTES),
                        ("tris", len(accel.tris.ids) * st.TRI_BYTES)]
        if variant.treelets:
            regions.append(("treelets", int(run_params["treelets"]) * st.TREELET_ENTRY_BYTES))
        n_waves = -(-n_rays // WAVE)
        if variant.placement == "global":
            regions.append(("stack", n_rays * entries * entry_bytes))
        elif variant.placement == "scratch":
            regions.append(("stack", n_waves * WAVE * entries * entry_bytes))
        spill = int(run_params.get("global_stack_entries", 0))
        if spill:
            regions.append(("global_stack", n_rays * spill * entry_bytes))
        return AddressMap.build(regions)

    def arrays(self, accel, run_params: dict):
        if run_params.get("node_layout") == "bvh2-inline-64":
            return accel.inline_warp_arrays()
        return accel.warp_arrays()

    def address_params(self, variant: Variant, accel, amap: AddressMap, run_params: dict):
        ap = _with_bases(st.AddressParams(), amap)
        ap.stack_base = wp.uint64(amap.base("stack") if "stack" in amap else 0)
        ap.stack_mode = {"lds": (st.STACK_LDS if run_params.get("lds_layout") == "contiguous"
                                 else st.STACK_LDS_INTERLEAVED),
                         "global": st.STACK_GLOBAL, "scratch": st.STACK_SCRATCH}[variant.placement]
        ap.stack_entries = int(run_params["stack_entries"])
        ap.entry_bytes = int(run_params["stack_entry_bytes"])
        ap.treelet_base = wp.uint64(amap.base("treelets") if "treelets" in amap else 0)
        ends = (self._treelet_ends(accel, run_params.get("node_layout", "bvh2-64"), int(run_params["treelet_nodes"]))
                if variant.treelets else np.zeros(1, np.int32))
        ap.treelet_end = wp.array(ends, dtype=wp.int32, device=kernels.DEVICE)
        ap.spill_base = wp.uint64(amap.base("global_stack") if "global_stack" in amap else 0)
        ap.spill_entries = int(run_params.get("global_stack_entries", 0))
        return ap

    def compares_with_stack(self, variant: Variant) -> bool:
        return variant.treelets  # the stack variants themselves are the reference


class StacklessFamily(SingleRayFamily):
    """The stackless kernel over the 32-byte skip-link layout (:mod:`kernels.stackless_traversal`)."""

    name = "stackless"
    Params = StacklessParams
    kernel_module = "kernels/stackless_traversal.py"
    node_bytes = sl.NODE_BYTES

    def configure(self, variant: Variant, accel, params: StacklessParams) -> dict:
        rp = {"wave_size": WAVE, "node_layout": "skip-32", "triangle_layout": params.triangle_layout}
        if variant.treelets:
            tn = self.treelet_nodes(accel, params)
            rp.update(treelet_nodes=tn, treelets=int(-(-accel.skip.n_records // tn)))
        return rp

    def rendering(self, variant: Variant, run_params: dict) -> KernelSpec:
        # stackless.cl's section for indexed leaves
        r = variant.rendering
        extra = (("RT_INDEXED", 1),) if run_params.get("triangle_layout") == "indexed" else ()
        return KernelSpec(r.source, tuple(r.defines) + extra, r.box_probe)

    def configurations(self, variant: Variant) -> tuple:
        return ({"triangle_layout": "tri-48"},)

    def configuration_rendering(self, variant: Variant, given: dict) -> KernelSpec:
        return self.rendering(variant, {"triangle_layout": variant.make_params(given).triangle_layout})

    def kernel(self, variant: Variant, run_params: dict, traced: bool):
        return sl.KERNELS[(traced, variant.treelets, run_params.get("triangle_layout") == "indexed")]

    def program(self, variant: Variant, run_params: dict):
        prog = sl.program(variant.name, res=resources.of(variant, run_params), treelets=variant.treelets,
                          triangle_layout=run_params.get("triangle_layout", "tri-48"))
        return resources.costed(prog, variant, run_params)

    def address_map(self, variant: Variant, accel, n_rays: int, run_params: dict) -> AddressMap:
        regions = [("rays", n_rays * st.RAY_BYTES), ("hits", n_rays * st.HIT_BYTES),
                   ("nodes", accel.skip.n_records * sl.NODE_BYTES)]
        if run_params.get("triangle_layout") == "indexed":
            regions += [("faces", accel.indexed.nbytes), ("vertices", accel.indexed.vertex_nbytes)]
        else:
            regions.append(("tris", len(accel.tris.ids) * st.TRI_BYTES))
        return AddressMap.build(regions)

    def arrays(self, accel, run_params: dict):
        return accel.skip_warp_arrays(indexed=run_params.get("triangle_layout") == "indexed")

    def address_params(self, variant: Variant, accel, amap: AddressMap, run_params: dict):
        ap = _with_bases(sl.SkipParams(), amap)
        if "faces" in amap:
            ap.tri_base = wp.uint64(amap.base("faces"))
            ap.vert_base = wp.uint64(amap.base("vertices"))
        ap.treelet_nodes = max(int(run_params.get("treelet_nodes", 0)), 1)
        return ap


def _with_bases(ap, amap: AddressMap):
    """``ap`` (a kernel's address parameters) with the base addresses of the rays, hits, nodes and triangles."""
    ap.ray_base = wp.uint64(amap.base("rays"))
    ap.hit_base = wp.uint64(amap.base("hits"))
    ap.node_base = wp.uint64(amap.base("nodes"))
    ap.tri_base = wp.uint64(amap.base("tris") if "tris" in amap else 0)
    return ap


STACK = StackFamily()
STACKLESS = StacklessFamily()


def _compare_with_stack(accel, rays: RaySet, lane0: int, lane1: int, outs: dict, node_bytes: int,
                        threads: int, node_layout: str | None = None) -> dict:
    """Nodes fetched next to those of ``stack-lds`` on the same rays (the cost of the visiting order): counts.

    The stack kernel runs uninstrumented on the same slice of rays, in
    ``stack-lds``'s node layout, or in the run's own when it is a stack
    variant's, with its largest stack and no spill (rays that would overflow it
    count the nodes fetched until then).
    """
    layout = node_layout or StackFamily().configure(STACK_LDS, accel, StackParams())["node_layout"]
    p = StackParams(stack_entries=st.MAX_STACK_ENTRIES, global_stack_entries=0, node_layout=layout)
    rp = STACK.configure(STACK_LDS, accel, p)
    ref = STACK.launch(STACK_LDS, accel, rays, p, rp, (lane0, lane1),
                       RunOptions(traced=False, threads=threads, allow_overflow=True))
    return {"rays": int(lane1 - lane0), "nodes_fetched": int(outs["nodes"].sum()), "node_bytes": int(node_bytes),
            "tris_tested": int(outs["tris"].sum()), "stack_lds_nodes_fetched": int(ref.nodes.sum()),
            "stack_lds_tris_tested": int(ref.tris.sum())}


def launch_chunks(kernel, bvh_arrays, ap, rays: RaySet, lane0: int, lane1: int, *, traced: bool,
                   keep_events: bool, threads: int, chunk_rays: int, events_per_ray_hint: int, progress):
    """Launch a single-ray kernel over rays ``lane0 .. lane1`` in chunks, on one or two threads.

    Every single-ray kernel takes ``(rays, bvh_arrays, ap, any_hit, lane_base, trace_buffers,
    lane_out)`` (:class:`kernels.stack_traversal.Rays` and ``LaneOut``).

    Returns:
        ``(outs, events, n_events, seconds)``: the per-ray outputs by name (``tri``, ``t``,
        ``status``, ``nodes``, ``tris``, ``max_sp``, ``treelets``), the events (None unless
        traced and kept), the number of events recorded and the wall time.
    """
    n = lane1 - lane0
    dev = kernels.DEVICE
    r_o = wp.array(np.ascontiguousarray(rays.origins[lane0:lane1], np.float32), dtype=wp.vec3, device=dev)
    r_d = wp.array(np.ascontiguousarray(rays.directions[lane0:lane1], np.float32), dtype=wp.vec3, device=dev)
    r_tmin = wp.array(np.ascontiguousarray(rays.tmin[lane0:lane1], np.float32), dtype=wp.float32, device=dev)
    r_tmax = wp.array(np.ascontiguousarray(rays.tmax[lane0:lane1], np.float32), dtype=wp.float32, device=dev)
    outs = {k: np.empty(n, dtype=np.float32 if k == "t" else np.int32)
            for k in ("tri", "t", "status", "nodes", "tris", "max_sp", "treelets")}
    out_wp = {k: wp.array(a, dtype=wp.float32 if k == "t" else wp.int32, device=dev, copy=False)
              for k, a in outs.items()}

    chunk = max(WAVE, -(-chunk_rays // WAVE) * WAVE)
    starts = chunk_starts(n, chunk, threads)
    ends = starts[1:] + [n]
    n_chunks = len(starts)
    threads = min(threads, n_chunks) if n_chunks else 1
    keep = traced and keep_events
    # Chunk order: worker 0 takes chunks from the front and, when events are
    # kept, records straight into the result; worker 1 takes them from the back
    # into its own store, copied after worker 0's events at the end. The
    # result's events are thus in lane order with one copy of a part of them.
    if keep and not emitter.launches_record_in_lane_order(chunk, dev):
        # the events are kept in the order the kernel records them: that must be lane order
        # (checked once per process and chunk size, so the result can skip Events' whole-trace check)
        raise RuntimeError(f"a launch of {chunk} threads on {dev} does not record its events in lane order (does "
                           "this Warp run a CPU launch's threads concurrently?); the traversal cannot keep its events")
    result = EventStore(n * events_per_ray_hint) if keep else None
    side = None
    if keep and threads == 2:
        side = slot_store(1, (n // 2 + chunk) * events_per_ray_hint)
    placed: dict = {}  # chunk -> (first event in worker 1's store, events)
    n_events = [0] * n_chunks
    def launch(slot: int, ci: int):
        lo, hi = starts[ci], ends[ci]
        rs = st.Rays()
        rs.origin, rs.direction, rs.tmin, rs.tmax = r_o[lo:hi], r_d[lo:hi], r_tmin[lo:hi], r_tmax[lo:hi]
        lo_ = st.LaneOut()
        for name, arr in out_wp.items():
            setattr(lo_, name, arr[lo:hi])
        if not traced:
            wp.launch(kernel, dim=hi - lo, inputs=[rs, bvh_arrays, ap, int(rays.any_hit), lane0 + lo,
                                                   empty_buffers(), lo_], device=dev)
            return
        if keep:
            store = result if slot == 0 else side
        else:
            store = slot_store(("count", slot), chunk * events_per_ray_hint)
        want = (hi - lo) * events_per_ray_hint
        while True:
            store.reserve(want)
            tb = store.buffers()
            wp.launch(kernel, dim=hi - lo, inputs=[rs, bvh_arrays, ap, int(rays.any_hit), lane0 + lo, tb, lo_],
                      device=dev)
            used = store.written()
            if store.used + used <= store.capacity:
                break
            want = int(used * 1.25) + 1024  # the chunk did not fit: grow and rerun it
        n_events[ci] = used
        if keep:
            if slot == 1:
                placed[ci] = (store.used, used)
            store.used += used

    t0 = time.perf_counter()
    run_chunks(launch, [hi - lo for lo, hi in zip(starts, ends)], threads, progress)
    events = None
    if keep:
        events = finish_events(result, side, placed, n, lane0)
    seconds = time.perf_counter() - t0
    return outs, events, int(sum(n_events)), seconds


def _spec(source: str, *defines, probe: str = "box2") -> KernelSpec:
    return KernelSpec(source, tuple(defines), probe)


STACK_LDS = register_variant(Variant(
    "stack-lds", STACK, "single ray per lane, stack in LDS (its size bounds occupancy)", ("singular_localStack",),
    rendering=_spec("stack.cl", ("RT_PLACEMENT", 0)), placement="lds"))
register_variant(Variant(
    "stack-global", STACK, "single ray per lane, stack in global memory", ("singular_globalStack",),
    rendering=_spec("stack.cl", ("RT_PLACEMENT", 1)), placement="global"))
register_variant(Variant(
    "stack-scratch", STACK, "single ray per lane, stack in scratch (private memory indexed dynamically)",
    ("singular_privateStack", "singular_scratchStack"), rendering=_spec("stack.cl", ("RT_PLACEMENT", 2)),
    placement="scratch"))
register_variant(Variant(
    "stackless", STACKLESS, "single ray per lane, stackless over the 32-byte skip-link layout (fixed order)",
    ("singular_stackless",), rendering=_spec("stackless.cl", ("RT_TREELETS", 0), probe="box")))
register_variant(Variant(
    "implicit", STACKLESS, "stackless order cut into treelets that the wave walks in order (implicit scheduling)",
    ("singular_implicit",), rendering=_spec("stackless.cl", ("RT_TREELETS", 1), probe="box"), treelets=True))
register_variant(Variant(
    "implicit-stack-lds", STACK,
    "treelet schedule with a near-child-first LDS stack inside each treelet (later treelets deferred)",
    ("singular_implicit_localStack",), rendering=_spec("stack.cl", ("RT_PLACEMENT", 0), ("RT_TREELETS", 1)),
    placement="lds", treelets=True))
