"""Run a traversal variant over a ray set: hits, per-lane trace and per-lane counters.

Every single-ray family (the stack kernel with its placements and its treelet
schedule, the stackless kernel with and without treelets) goes through one
launcher, :func:`_launch_chunks`: the rays are cut into chunks of whole wavefronts. Two Python threads launch
the Warp kernel on chunks (a CPU launch runs on one core and releases the GIL,
so two threads use both cores): worker 0 takes chunks from the front and
records its events straight into the result's arrays, worker 1 takes them from
the back into a store of its own, whose chunks are copied after worker 0's
once both meet; a CPU launch runs its lanes one after the other, so the events
come out sorted by lane. Event memory is kept and reused across runs (first
writes to fresh memory are slow), see :func:`release_buffers`. A chunk whose
events overflow the room it has is rerun with more.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import warp as wp

import kernels
from cachemodel.program import Program
from cachemodel.trace import EVENT_FIELDS, Events
from kernels import emitter
from kernels import stack_traversal as st
from kernels import stackless_traversal as sl

from .addressmap import AddressMap
from .bvh import BVH, build_bvh
from .layout import Bvh2Layout, SkipLayout, TriangleLayout, default_treelet_nodes, treelet_record_ends
from .rays import Hits, RaySet
from .scenes import Scene

WAVE = 64  # lanes per wavefront; chunks hold whole waves so scratch slabs stay per wave


class StackOverflowError(RuntimeError):
    """Some rays needed more stack entries than the kernel was given."""


@dataclass(frozen=True)
class Variant:
    """A traversal variant: its name, the names of the measurements it models, and its parameters.

    Attributes:
        name: the project's name (``stack-lds``, ...).
        placement: where the variant's stack lives (``lds``, ``global``, ``scratch``) or ``""``.
        description: one line for listings.
        aliases: the Fury X measurement names it answers to.
        family: which runner traces it (see :func:`register_variant`); ``"stack"`` and
            ``"stackless"`` are this module's.
        treelets: the variant walks the BVH treelet by treelet (the implicit schedule).
    """

    name: str
    placement: str
    description: str
    aliases: tuple = ()
    family: str = "stack"
    treelets: bool = False


#: Every registered variant by name, in registry order (the order of tables and ``--variants all``).
VARIANTS: dict = {}

#: family -> the function that runs its variants: ``runner(variant, accel, rays, **run_kwargs)``
#: taking the keyword arguments of :func:`run` and returning a :class:`TraversalResult`.
_RUNNERS: dict = {}


def register_variant(variant: Variant, runner=None) -> Variant:
    """Add ``variant`` to :data:`VARIANTS` (at the end: registry order is table order).

    Args:
        variant: the variant; its name and aliases must be new.
        runner: the run function of its family, given with the family's first variant.

    Raises:
        ValueError: a name or alias is taken, or the family has no runner.
    """
    taken = set(VARIANTS) | {a for v in VARIANTS.values() for a in v.aliases}
    clash = ({variant.name} | set(variant.aliases)) & taken
    if clash:
        raise ValueError(f"variant {variant.name}: name or alias already registered: {sorted(clash)}")
    if runner is not None:
        _RUNNERS.setdefault(variant.family, runner)
    if variant.family not in _RUNNERS:
        raise ValueError(f"variant {variant.name}: family {variant.family!r} has no runner")
    VARIANTS[variant.name] = variant
    return variant


def get_variant(name: str) -> Variant:
    """The variant called ``name`` (or one of its aliases)."""
    if name in VARIANTS:
        return VARIANTS[name]
    for v in VARIANTS.values():
        if name in v.aliases:
            return v
    known = list(VARIANTS) + [a for v in VARIANTS.values() for a in v.aliases]
    raise ValueError(f"unknown traversal variant {name!r}; known: {', '.join(known)}")


@dataclass(frozen=True, eq=False)
class Accel:
    """A scene made ready for traversal: its BVH and node layouts."""

    scene: Scene
    bvh: BVH
    nodes: Bvh2Layout
    tris: TriangleLayout
    _warp: list = field(default_factory=list, repr=False)
    _skip: list = field(default_factory=list, repr=False)

    def warp_arrays(self) -> "st.Bvh2Arrays":
        if not self._warp:
            a = st.Bvh2Arrays()
            rec = np.empty(len(self.nodes.refs), dtype=st.Node.numpy_dtype())
            boxes = self.nodes.boxes
            rec["lo0"], rec["hi0"] = boxes[:, 0, 0], boxes[:, 0, 1]
            rec["lo1"], rec["hi1"] = boxes[:, 1, 0], boxes[:, 1, 1]
            rec["link"] = np.concatenate([self.nodes.refs, self.nodes.counts], axis=1)
            a.nodes = wp.array(rec, dtype=st.Node, device=kernels.DEVICE)
            a.depth = wp.array(np.ascontiguousarray(self.nodes.depth, dtype=np.int32), dtype=wp.int32,
                               device=kernels.DEVICE)
            a.tri_xyz = self._tri_xyz()
            a.tri_ids = self._tri_ids()
            self._warp.append(a)
        return self._warp[0]

    def _tri_xyz(self):
        if self._warp:
            return self._warp[0].tri_xyz
        if len(self._skip) > 1:
            return self._skip[1].tri_xyz
        return wp.array(np.ascontiguousarray(self.tris.verts.reshape(-1), dtype=np.float32), dtype=wp.float32,
                        device=kernels.DEVICE)

    def _tri_ids(self):
        if self._warp:
            return self._warp[0].tri_ids
        if len(self._skip) > 1:
            return self._skip[1].tri_ids
        return wp.array(np.ascontiguousarray(self.tris.ids, dtype=np.int32), dtype=wp.int32, device=kernels.DEVICE)

    @property
    def skip(self) -> SkipLayout:
        """The 32-byte skip-link layout of the stackless variants (built on first use).

        Raises:
            ValueError: a leaf holds more than 15 triangles (the layout's leaf word).
        """
        if not self._skip:
            self._skip.append(SkipLayout.from_bvh(self.bvh))
        return self._skip[0]

    def skip_warp_arrays(self) -> "sl.SkipArrays":
        skip = self.skip
        if len(self._skip) < 2:
            a = sl.SkipArrays()
            rec = np.empty(skip.n_records, dtype=sl.SkipNode.numpy_dtype())
            rec["lo"], rec["hi"] = skip.lo, skip.hi
            rec["skip"], rec["leaf"] = skip.skip, skip.leaf
            a.nodes = wp.array(rec, dtype=sl.SkipNode, device=kernels.DEVICE)
            a.depth = wp.array(np.ascontiguousarray(skip.depth, dtype=np.int32), dtype=wp.int32,
                               device=kernels.DEVICE)
            a.tri_xyz = self._tri_xyz()
            a.tri_ids = self._tri_ids()
            self._skip.append(a)
        return self._skip[1]

    def default_treelet_nodes(self) -> int:
        """The measurements' treelet size for this tree (see :func:`simt_raycast.layout.default_treelet_nodes`)."""
        return default_treelet_nodes(self.bvh.n_nodes)

    def params(self) -> dict:
        """BVH and layout parameters, for trace metadata."""
        return {"bvh": {"builder": "binned-sah", "leaf_size": int(self.bvh.leaf_size), "bins": int(self.bvh.bins),
                        "nodes": int(self.bvh.n_nodes),
                        "leaves": int(self.bvh.n_leaves), "max_depth": int(self.bvh.max_depth)},
                "layout": {"nodes": "bvh2-64", "node_bytes": st.NODE_BYTES, "records": int(len(self.nodes.refs)),
                           "triangles": "tri-48", "tri_bytes": st.TRI_BYTES,
                           # the stackless variants read these instead (the run's params say which)
                           "skip_nodes": "skip-32", "skip_node_bytes": sl.NODE_BYTES,
                           "skip_records": int(self.bvh.n_nodes)}}


def build_accel(scene: Scene, *, leaf_size: int = 1, bins: int = 16) -> Accel:
    """Build the BVH of ``scene`` and its layouts."""
    bvh = build_bvh(scene.triangles, leaf_size=leaf_size, bins=bins)
    return Accel(scene=scene, bvh=bvh, nodes=Bvh2Layout.from_bvh(bvh),
                 tris=TriangleLayout.from_bvh(bvh, scene.triangles))


@dataclass(frozen=True, eq=False)
class TraversalResult:
    """What a traversal run produced.

    Attributes:
        variant: the variant's name.
        program: its declared program (with the stack placement's spaces).
        hits: closest (or any) hit of every ray.
        events: the per-lane trace, or None for an untraced run.
        address_map: where every buffer lives in the simulated address space.
        status: per ray, ``STATUS_OK`` or ``STATUS_OVERFLOW``.
        nodes, tris, max_stack: per ray, node records fetched (inner nodes of the
            64-byte layout; every visited node of the skip-link layout), triangles
            tested, deepest stack use (entries, the deferred ones included).
        seconds: wall time of the kernel launches and of assembling the events.
        params: the run's parameters (stack entries, entry bytes, layout, treelets), for metadata.
        stats: variant-specific statistics of the run, JSON-ready (e.g. treelets
            per wave, ray-list length by depth); saved with the trace.
    """

    variant: str
    program: Program
    hits: Hits
    events: Events | None
    address_map: AddressMap
    status: np.ndarray
    nodes: np.ndarray
    tris: np.ndarray
    max_stack: np.ndarray
    seconds: float
    n_events: int
    params: dict
    stats: dict = field(default_factory=dict)

    @property
    def n_overflow(self) -> int:
        return int(np.count_nonzero(self.status == st.STATUS_OVERFLOW))

    def events_per_ray_by_pc(self) -> dict:
        """Mean events per ray for each instruction name (needs a traced run)."""
        if self.events is None:
            raise ValueError("an untraced run has no events")
        counts = np.bincount(self.events.pc, minlength=64)
        n = max(len(self.hits.tri), 1)
        return {i.name: counts[i.pc] / n for i in self.program.instrs}


def address_map_for(accel: Accel, n_rays: int, placement: str, stack_entries: int, *,
                    stack_entry_bytes: int = st.STACK_ENTRY_BYTES, n_treelets: int = 0,
                    node_layout: str = "bvh2") -> AddressMap:
    """The address map of a single-ray traversal of ``n_rays`` rays.

    Args:
        accel: the scene's BVH and layouts.
        n_rays: rays of the whole dispatch.
        placement: where the stack lives (``lds``, ``global``, ``scratch``), ``""`` for none.
        stack_entries, stack_entry_bytes: the stack's capacity and entry size.
        n_treelets: entries of the treelet table (0: no table).
        node_layout: ``"bvh2"`` (64-byte records) or ``"skip"`` (32-byte skip-link records).
    """
    if node_layout == "skip":
        node_bytes = accel.skip.n_records * sl.NODE_BYTES
    else:
        node_bytes = len(accel.nodes.refs) * st.NODE_BYTES
    regions = [("rays", n_rays * st.RAY_BYTES), ("hits", n_rays * st.HIT_BYTES),
               ("nodes", node_bytes), ("tris", len(accel.tris.ids) * st.TRI_BYTES)]
    if n_treelets:
        regions.append(("treelets", n_treelets * st.TREELET_ENTRY_BYTES))
    n_waves = -(-n_rays // WAVE)
    if placement == "global":
        regions.append(("stack", n_rays * stack_entries * stack_entry_bytes))
    elif placement == "scratch":
        regions.append(("stack", n_waves * WAVE * stack_entries * stack_entry_bytes))
    return AddressMap.build(regions)


# Event storage. First writes to fresh memory are slow (page faults; about
# 1 GB/s on the 2-core VM this was tuned on, against 8-10 GB/s for a copy into
# memory already touched), so event memory is kept and reused: a block goes back
# to the cache once nothing references it any more (numpy views keep their
# owning block alive, so the block's reference count says whether a caller still
# holds events made from it).
_BLOCKS: list = []
_BLOCKS_KEPT = 4  # blocks cached at most: worker 1's store, the result a caller holds, the next, a spare
_EVENT_BYTES = sum(np.dtype(d).itemsize for d in EVENT_FIELDS.values())
_lock = threading.Lock()


def _block(nbytes: int) -> np.ndarray:
    """A uint8 block of at least ``nbytes``: a cached one nobody references, else a new one."""
    with _lock:
        free = [b for b in _BLOCKS if sys.getrefcount(b) <= 3]  # _BLOCKS, ``free`` and the call's argument
        fits = [b for b in free if b.nbytes >= nbytes]
        if fits:
            return min(fits, key=lambda b: b.nbytes)
        if len(_BLOCKS) >= _BLOCKS_KEPT and free:
            drop = min(free, key=lambda b: b.nbytes)
            del _BLOCKS[next(i for i, b in enumerate(_BLOCKS) if b is drop)]  # by identity: == compares arrays
        blk = np.empty(nbytes, dtype=np.uint8)
        if len(_BLOCKS) < _BLOCKS_KEPT:
            _BLOCKS.append(blk)
        return blk


def release_buffers() -> None:
    """Drop the event memory kept for reuse (events a caller holds stay valid)."""
    with _lock:
        _BLOCKS.clear()
        _SLOTS.clear()


class _EventStore:
    """Growable structure-of-arrays event storage in one block, with Warp views for the kernel."""

    def __init__(self, capacity: int):
        self.used = 0
        self._alloc(max(int(capacity), 1024))

    def _alloc(self, capacity: int):
        blk = _block(capacity * _EVENT_BYTES)
        capacity = blk.nbytes // _EVENT_BYTES
        self.capacity = capacity
        self.block = blk
        # widest fields first so that every field is aligned to its size
        self.field_offsets = {"addr": 0, "lane": 8 * capacity, "pc": 12 * capacity, "depth": 14 * capacity}
        self.addr = blk[:8 * capacity].view(np.uint64)
        self.lane = blk[8 * capacity:12 * capacity].view(np.uint32)
        self.pc = blk[12 * capacity:14 * capacity].view(np.uint16)
        self.depth = blk[14 * capacity:15 * capacity]
        dev = kernels.DEVICE
        self._wp = {name: wp.array(getattr(self, name), dtype=dt, device=dev, copy=False)
                    for name, dt in (("lane", wp.uint32), ("pc", wp.uint16), ("addr", wp.uint64),
                                     ("depth", wp.uint8))}
        self._cursor = wp.zeros(1, dtype=wp.int32, device=dev)

    def reserve(self, extra: int):
        """Make room for ``extra`` more events after the ``used`` ones, keeping those."""
        need = self.used + int(extra)
        if need <= self.capacity:
            return
        old = (self.lane, self.pc, self.addr, self.depth)
        self._alloc(max(need, int(self.capacity * 1.5)))
        for dst, src in zip((self.lane, self.pc, self.addr, self.depth), old):
            dst[:self.used] = src[:self.used]

    def buffers(self) -> emitter.TraceBuffers:
        """Trace buffers that append after the ``used`` events (cursor zeroed)."""
        tb = emitter.TraceBuffers()
        lo = self.used
        tb.lane, tb.pc = self._wp["lane"][lo:], self._wp["pc"][lo:]
        tb.addr, tb.depth = self._wp["addr"][lo:], self._wp["depth"][lo:]
        self._cursor.zero_()
        tb.cursor = self._cursor
        return tb

    def written(self) -> int:
        """Events the last launch on :meth:`buffers` recorded (may exceed the room it had)."""
        return int(self._cursor.numpy()[0])


# Per launching thread, the store of its chunks that do not go straight into
# the result; kept for the life of the process (see release_buffers).
_SLOTS: dict = {}
_EMPTY: dict = {}


def _empty_buffers():
    if not _EMPTY:
        _EMPTY["tb"] = emitter.make_buffers(0, kernels.DEVICE)
    return _EMPTY["tb"]


def run(variant: str, accel: Accel, rays: RaySet, *, traced: bool = True, keep_events: bool = True,
        stack_entries: int = 64, lds_layout: str = "interleaved", threads: int = 2, chunk_rays: int = 16384,
        events_per_ray_hint: int = 160, allow_overflow: bool = False, progress=None,
        lanes: tuple | None = None, treelet_nodes: int | None = None, stack_entry_bytes: int | None = None,
        **params) -> TraversalResult:
    """Trace ``rays`` through ``accel`` with a traversal variant.

    Args:
        variant: a name from :data:`VARIANTS` or an alias.
        accel: the scene's BVH and layouts (:func:`build_accel`).
        rays: the ray set; ``rays.any_hit`` selects any-hit mode.
        traced: record the per-lane trace (the instrumented kernel).
        keep_events: keep the events (False measures recording speed only).
        stack_entries: stack capacity in entries (1 to 128); stack variants only.
        lds_layout: ``"interleaved"`` (entry i of all lanes contiguous) or
            ``"contiguous"`` (each lane's entries contiguous); LDS stacks only.
        threads: Python threads launching chunks (1 or 2).
        chunk_rays: rays per launch, rounded up to whole waves.
        events_per_ray_hint: initial trace buffer size per ray.
        allow_overflow: return overflowed rays as invalid instead of raising.
        progress: called with the number of rays finished after each chunk.
        lanes: ``(lo, hi)``: trace only rays ``lo <= i < hi`` as those lanes of the
            dispatch of the whole ray set (the same addresses and stack slabs as a
            whole run); the result holds their hits and counters, and events
            renumbered from 0 as :meth:`Events.lanes` would cut them from the whole
            run's trace. ``lo`` must start a wavefront. Streaming drivers trace a
            large ray set this way, one slice at a time, in bounded memory.
        treelet_nodes: tree nodes per treelet of the treelet variants (``implicit``,
            ``implicit-stack-lds``); None: the measurements' 4,096 for trees below
            16,384 nodes, else 65,536. Other single-ray variants ignore it.
        stack_entry_bytes: bytes of a stack entry, 4 (default) or 2 (a uint16 record
            reference: halves an LDS stack; refused when the tree has more than 65,536
            records). Variants without a stack ignore it.
        params: parameters of other families' variants (passed to their runner).

    Raises:
        StackOverflowError: a ray overflowed the stack and ``allow_overflow`` is False.
        ValueError: a parameter is out of range, or 2-byte entries cannot hold the tree's references.
    """
    v = get_variant(variant)
    if v.family in ("stack", "stackless"):
        params = dict(params, treelet_nodes=treelet_nodes, stack_entry_bytes=stack_entry_bytes)
    else:  # other families get these only when given, so their runners need not know them
        params = dict(params, **{k: x for k, x in (("treelet_nodes", treelet_nodes),
                                                   ("stack_entry_bytes", stack_entry_bytes)) if x is not None})
    return _RUNNERS[v.family](v, accel, rays, traced=traced, keep_events=keep_events,
                              stack_entries=stack_entries, lds_layout=lds_layout, threads=threads,
                              chunk_rays=chunk_rays, events_per_ray_hint=events_per_ray_hint,
                              allow_overflow=allow_overflow, progress=progress, lanes=lanes, **params)


def _check_common(v: Variant, threads: int, params: dict) -> None:
    if params:
        raise TypeError(f"run() of {v.name}: unexpected parameters {sorted(params)}")
    if threads not in (1, 2):
        raise ValueError(f"threads must be 1 or 2, got {threads}")


def _treelet_nodes(accel: Accel, treelet_nodes) -> int:
    if treelet_nodes is None:
        return accel.default_treelet_nodes()
    tn = int(treelet_nodes)
    if tn < 1:
        raise ValueError(f"treelet_nodes must be >= 1, got {treelet_nodes}")
    return tn


def _run_stack(v: Variant, accel: Accel, rays: RaySet, *, traced, keep_events, stack_entries, lds_layout, threads,
               chunk_rays, events_per_ray_hint, allow_overflow, progress, lanes, treelet_nodes=None,
               stack_entry_bytes=None, stack_comparison: bool = True, **params) -> TraversalResult:
    """Runner of the stack family: stack-lds, stack-global, stack-scratch, implicit-stack-lds.

    ``stack_comparison``: a traced treelet run also runs ``stack-lds`` uninstrumented on the
    same rays for the nodes-fetched comparison in ``stats`` (benchmarks turn it off).
    """
    _check_common(v, threads, params)
    if not 1 <= stack_entries <= st.MAX_STACK_ENTRIES:
        raise ValueError(f"stack_entries must be in 1..{st.MAX_STACK_ENTRIES}, got {stack_entries}")
    if lds_layout not in ("interleaved", "contiguous"):
        raise ValueError(f"lds_layout must be 'interleaved' or 'contiguous', got {lds_layout!r}")
    entry_bytes = st.STACK_ENTRY_BYTES if stack_entry_bytes is None else int(stack_entry_bytes)
    if entry_bytes not in st.STACK_ENTRY_CHOICES:
        raise ValueError(f"stack_entry_bytes must be 2 or 4, got {stack_entry_bytes}")
    n_records = len(accel.nodes.refs)
    if entry_bytes == 2 and n_records - 1 > st.MAX_REF_16:
        raise ValueError(f"2-byte stack entries cannot hold the node references of {accel.scene.name}: its BVH has "
                         f"{n_records:,} node records, references up to {n_records - 1:,} need more than 16 bits "
                         f"(at most {st.MAX_REF_16 + 1:,} records); use 4-byte entries")
    lane0, lane1 = _lane_range(lanes, len(rays))
    tn = _treelet_nodes(accel, treelet_nodes) if v.treelets else 0
    ends = treelet_record_ends(accel.bvh, tn) if v.treelets else np.zeros(1, np.int32)
    prog = st.program(v.placement, stack_entries, v.name, entry_bytes=entry_bytes, treelets=v.treelets)
    amap = address_map_for(accel, len(rays), v.placement, stack_entries, stack_entry_bytes=entry_bytes,
                           n_treelets=len(ends) if v.treelets else 0)
    ap = st.AddressParams()
    ap.ray_base = wp.uint64(amap.base("rays"))
    ap.hit_base = wp.uint64(amap.base("hits"))
    ap.node_base = wp.uint64(amap.base("nodes"))
    ap.tri_base = wp.uint64(amap.base("tris"))
    ap.stack_base = wp.uint64(amap.base("stack") if "stack" in amap else 0)
    ap.stack_mode = {"lds": st.STACK_LDS if lds_layout == "contiguous" else st.STACK_LDS_INTERLEAVED,
                     "global": st.STACK_GLOBAL, "scratch": st.STACK_SCRATCH}[v.placement]
    ap.stack_entries = stack_entries
    ap.entry_bytes = entry_bytes
    ap.treelet_base = wp.uint64(amap.base("treelets") if "treelets" in amap else 0)
    ap.treelet_end = wp.array(ends, dtype=wp.int32, device=kernels.DEVICE)
    if v.treelets:
        kernel = st.KERNEL_TREELETS_TRACED if traced else st.KERNEL_TREELETS_PLAIN
    else:
        kernel = st.KERNEL_TRACED if traced else st.KERNEL_PLAIN
    outs, events, n_events, seconds = _launch_chunks(
        kernel, accel.warp_arrays(), ap, rays, lane0, lane1, traced=traced, keep_events=keep_events,
        threads=threads, chunk_rays=chunk_rays, events_per_ray_hint=events_per_ray_hint, progress=progress)
    status = outs["status"]
    n_over = int(np.count_nonzero(status == st.STATUS_OVERFLOW))
    if n_over and not allow_overflow:
        first = lane0 + int(np.argmax(status == st.STATUS_OVERFLOW))
        raise StackOverflowError(f"{n_over} of {lane1 - lane0} rays overflowed the {stack_entries}-entry traversal "
                                 f"stack (first: ray {first}); use more stack entries (at most "
                                 f"{st.MAX_STACK_ENTRIES})")
    run_params = {"stack_entries": stack_entries, "lds_layout": lds_layout, "placement": v.placement,
                  "wave_size": WAVE, "stack_entry_bytes": entry_bytes, "node_layout": "bvh2-64"}
    stats = {}
    if v.treelets:
        run_params.update(treelet_nodes=tn, treelets=int(len(ends)))
        stats = _treelet_stats(outs, tn, len(ends))
        if traced and stack_comparison:
            stats.update(_compare_with_stack(accel, rays, lane0, lane1, outs, st.NODE_BYTES, threads))
    stats = finish_stats(stats)
    return TraversalResult(variant=v.name, program=prog, hits=Hits(tri=outs["tri"], t=outs["t"]), events=events,
                           address_map=amap, status=status, nodes=outs["nodes"], tris=outs["tris"],
                           max_stack=outs["max_sp"], seconds=seconds, n_events=n_events, params=run_params,
                           stats=stats)


def _run_stackless(v: Variant, accel: Accel, rays: RaySet, *, traced, keep_events, stack_entries, lds_layout,
                   threads, chunk_rays, events_per_ray_hint, allow_overflow, progress, lanes, treelet_nodes=None,
                   stack_entry_bytes=None, stack_comparison: bool = True, **params) -> TraversalResult:
    """Runner of the stackless family: stackless and implicit (no stack: the stack parameters do not apply).

    ``stack_comparison``: a traced run also runs ``stack-lds`` uninstrumented on the same rays
    for the nodes-fetched comparison in ``stats`` (the cost of the fixed order; benchmarks
    turn it off).
    """
    _check_common(v, threads, params)
    if stack_entry_bytes is not None and int(stack_entry_bytes) not in st.STACK_ENTRY_CHOICES:
        raise ValueError(f"stack_entry_bytes must be 2 or 4, got {stack_entry_bytes}")
    lane0, lane1 = _lane_range(lanes, len(rays))
    tn = _treelet_nodes(accel, treelet_nodes) if v.treelets else 0
    skip_arrays = accel.skip_warp_arrays()
    m = accel.skip.n_records
    prog = sl.program(v.name, treelets=v.treelets)
    amap = address_map_for(accel, len(rays), "", 0, node_layout="skip")
    ap = sl.SkipParams()
    ap.ray_base = wp.uint64(amap.base("rays"))
    ap.hit_base = wp.uint64(amap.base("hits"))
    ap.node_base = wp.uint64(amap.base("nodes"))
    ap.tri_base = wp.uint64(amap.base("tris"))
    ap.treelet_nodes = max(tn, 1)
    if v.treelets:
        kernel = sl.KERNEL_TREELETS_TRACED if traced else sl.KERNEL_TREELETS_PLAIN
    else:
        kernel = sl.KERNEL_TRACED if traced else sl.KERNEL_PLAIN
    outs, events, n_events, seconds = _launch_chunks(
        kernel, skip_arrays, ap, rays, lane0, lane1, traced=traced, keep_events=keep_events, threads=threads,
        chunk_rays=chunk_rays, events_per_ray_hint=events_per_ray_hint, progress=progress)
    run_params = {"wave_size": WAVE, "node_layout": "skip-32"}
    stats = {}
    if v.treelets:
        n_treelets = -(-m // tn)
        run_params.update(treelet_nodes=tn, treelets=int(n_treelets))
        stats = _treelet_stats(outs, tn, n_treelets)
    if traced and stack_comparison:  # the statistics of a run that is to be simulated
        stats.update(_compare_with_stack(accel, rays, lane0, lane1, outs, sl.NODE_BYTES, threads))
    stats = finish_stats(stats)
    return TraversalResult(variant=v.name, program=prog, hits=Hits(tri=outs["tri"], t=outs["t"]), events=events,
                           address_map=amap, status=outs["status"], nodes=outs["nodes"], tris=outs["tris"],
                           max_stack=outs["max_sp"], seconds=seconds, n_events=n_events, params=run_params,
                           stats=stats)


#: Keys of ``TraversalResult.stats`` that describe the run's configuration: equal in every
#: slice of a run, so :func:`merge_stats` keeps them instead of adding them.
STAT_CONSTANTS = frozenset({"treelet_nodes", "treelets", "node_bytes", "plan"})


def _treelet_stats(outs: dict, treelet_nodes: int, n_treelets: int) -> dict:
    """Per-ray treelet counts of a run (the per-wave ones come from the replay: see :func:`variant_stats`)."""
    return {"treelet_nodes": int(treelet_nodes), "treelets": int(n_treelets), "rays": int(len(outs["treelets"])),
            "treelets_entered": int(outs["treelets"].sum())}


def _compare_with_stack(accel: Accel, rays: RaySet, lane0: int, lane1: int, outs: dict, node_bytes: int,
                        threads: int) -> dict:
    """Nodes fetched next to those of ``stack-lds`` on the same rays (the cost of the visiting order): counts.

    The stack kernel runs uninstrumented on the same slice of rays, with its
    largest stack (rays that would overflow it count the nodes fetched until then).
    """
    ref = run("stack-lds", accel, rays, traced=False, stack_entries=st.MAX_STACK_ENTRIES, threads=threads,
              allow_overflow=True, lanes=(lane0, lane1))
    return {"rays": int(lane1 - lane0), "nodes_fetched": int(outs["nodes"].sum()), "node_bytes": int(node_bytes),
            "tris_tested": int(outs["tris"].sum()), "stack_lds_nodes_fetched": int(ref.nodes.sum()),
            "stack_lds_tris_tested": int(ref.tris.sum())}


def merge_stats(a: dict, b: dict) -> dict:
    """The counts of two consecutive slices of a run joined; :func:`finish_stats` derives the ratios.

    Integers and lists of integers (histograms, e.g. ray-list length by depth)
    add, element-wise for lists; keys starting ``max_`` take the larger; keys of
    :data:`STAT_CONSTANTS` are kept; floats are derived quantities, dropped here
    and recomputed by :func:`finish_stats`.
    """
    out = {k: v for k, v in a.items() if not isinstance(v, float)}
    for k, v in b.items():
        if isinstance(v, float):
            continue
        if k not in out or k in STAT_CONSTANTS:
            out.setdefault(k, v)
        elif isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = merge_stats(out[k], v)
        elif isinstance(v, int) and isinstance(out[k], int) and not isinstance(v, bool):
            out[k] = max(out[k], v) if isinstance(k, str) and k.startswith("max_") else out[k] + v
        elif isinstance(v, list) and isinstance(out[k], list):
            m = max(len(v), len(out[k]))
            out[k] = [(out[k][i] if i < len(out[k]) else 0) + (v[i] if i < len(v) else 0) for i in range(m)]
    return out


def finish_stats(stats: dict) -> dict:
    """``stats`` with the per-ray ratios derived from its counts (idempotent)."""
    out = dict(stats)
    n = max(int(stats.get("rays", 0)), 1)
    if "treelets_entered" in stats:
        out["treelets_entered_per_ray"] = stats["treelets_entered"] / n
    if "ray_list_entries_by_depth" in stats:
        visits = stats["node_visits_by_depth"]
        out["ray_list_length_by_depth"] = {k: e / visits[k] for k, e in stats["ray_list_entries_by_depth"].items()
                                           if visits.get(k)}
    if "stack_lds_nodes_fetched" in stats:
        nodes, ref, nb = stats["nodes_fetched"], stats["stack_lds_nodes_fetched"], stats["node_bytes"]
        out.update(nodes_per_ray=nodes / n, node_bytes_per_ray=nodes * nb / n, tris_per_ray=stats["tris_tested"] / n,
                   stack_lds_nodes_per_ray=ref / n, stack_lds_node_bytes_per_ray=ref * st.NODE_BYTES / n,
                   stack_lds_tris_per_ray=stats["stack_lds_tris_tested"] / n,
                   nodes_vs_stack_lds=nodes / ref if ref else float("nan"),
                   node_bytes_vs_stack_lds=nodes * nb / (ref * st.NODE_BYTES) if ref else float("nan"))
    return out


def variant_stats(program: Program, sim) -> dict:
    """Statistics of a simulated run that the coherency analysis needs, from its replay.

    For a treelet variant (its program declares the wave-uniform TREELET
    instruction): ``treelets_per_wave``, the treelet passes a wave made (every
    pass costs its TREELET instruction, work or not); ``lanes_per_treelet``, the
    wave's lanes still traversing in a pass; ``treelets_worked_per_wave`` and
    ``lanes_working_per_treelet``, the same for the passes in which some lane had
    work (TREELET_ENTER). For every variant: node fetches and their active lanes
    per wave.

    Args:
        program: the variant's program.
        sim: its :class:`cachemodel.simulate.SimulationResult` (``by_pc``: pc ->
            (wave instructions, active lanes)).

    Returns:
        A JSON-ready dict (empty when the program declares none of these instructions).
    """
    names = {i.name: i.pc for i in program.instrs}
    n_waves = max(-(-int(sim.n_lanes) // int(sim.gpu.wave_size)), 1)
    out: dict = {}

    def per_wave(key, name, lanes_key):
        if name not in names:
            return
        n, lanes = sim.by_pc.get(names[name], (0, 0))
        out[key] = n / n_waves
        out[lanes_key] = lanes / n if n else float("nan")

    per_wave("treelets_per_wave", "TREELET", "lanes_per_treelet")
    per_wave("treelets_worked_per_wave", "TREELET_ENTER", "lanes_working_per_treelet")
    per_wave("node_fetches_per_wave", "FETCH_NODE", "lanes_per_node_fetch")
    return out


def _launch_chunks(kernel, bvh_arrays, ap, rays: RaySet, lane0: int, lane1: int, *, traced: bool,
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
    starts = _chunk_starts(n, chunk, threads)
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
    result = _EventStore(n * events_per_ray_hint) if keep else None
    side = None
    if keep and threads == 2:
        side = _SLOTS.get(1)
        if side is None:
            side = _SLOTS[1] = _EventStore((n // 2 + chunk) * events_per_ray_hint)
        side.used = 0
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
                                                   _empty_buffers(), lo_], device=dev)
            return
        if keep:
            store = result if slot == 0 else side
        else:
            store = _SLOTS.get(("count", slot))
            if store is None:
                store = _SLOTS[("count", slot)] = _EventStore(chunk * events_per_ray_hint)
            store.used = 0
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
        events = _finish(result, side, placed, n, lane0)
    seconds = time.perf_counter() - t0
    return outs, events, int(sum(n_events)), seconds


_RUNNERS["stack"] = _run_stack
_RUNNERS["stackless"] = _run_stackless

for _v in (
    Variant("stack-lds", "lds", "single ray per lane, stack in LDS (its size bounds occupancy)",
            ("singular_localStack",)),
    Variant("stack-global", "global", "single ray per lane, stack in global memory",
            ("singular_globalStack",)),
    Variant("stack-scratch", "scratch",
            "single ray per lane, stack in scratch (private memory indexed dynamically)",
            ("singular_privateStack", "singular_scratchStack")),
    Variant("stackless", "", "single ray per lane, stackless over the 32-byte skip-link layout (fixed order)",
            ("singular_stackless",), family="stackless"),
    Variant("implicit", "", "stackless order cut into treelets that the wave walks in order (implicit scheduling)",
            ("singular_implicit",), family="stackless", treelets=True),
    Variant("implicit-stack-lds", "lds",
            "treelet schedule with a near-child-first LDS stack inside each treelet (later treelets deferred)",
            ("singular_implicit_localStack",), family="stack", treelets=True),
):
    register_variant(_v)


def run_chunks(launch, chunk_rays: list, threads: int, progress=None) -> None:
    """Call ``launch(slot, ci)`` for every chunk ``ci``, on ``threads`` (1 or 2) Python threads.

    Worker 0 takes chunks from the front and worker 1 from the back, each on
    its own thread (a CPU launch releases the GIL, so two threads launching
    disjoint chunks use both cores), until they meet. ``progress`` is called
    with each finished chunk's ``chunk_rays``. The first error a worker raises
    stops both and is raised here, in the calling thread.
    """
    span = [0, len(chunk_rays) - 1]  # next chunk from the front, next from the back
    lock = threading.Lock()
    errors: list = []

    def take(slot: int):
        with lock:
            if span[0] > span[1]:
                return None
            ci = span[0] if slot == 0 else span[1]
            span[slot] += 1 if slot == 0 else -1
            return ci

    def worker(slot: int):
        try:
            while (ci := take(slot)) is not None:
                launch(slot, ci)
                if progress is not None:
                    with lock:
                        progress(chunk_rays[ci])
        except BaseException as exc:  # surfaced in the calling thread below
            errors.append(exc)
            with lock:
                span[0], span[1] = 1, 0  # stop the other worker

    if threads == 1:
        worker(0)
    else:
        pool = [threading.Thread(target=worker, args=(slot,)) for slot in range(threads)]
        for t in pool:
            t.start()
        for t in pool:
            t.join()
    if errors:
        raise errors[0]


def _lane_range(lanes, n_rays: int) -> tuple[int, int]:
    """``lanes`` of :func:`run` checked: ``(lo, hi)`` with ``lo`` at a wavefront start."""
    if lanes is None:
        return 0, n_rays
    lo, hi = (int(x) for x in lanes)
    if not 0 <= lo <= hi <= n_rays:
        raise ValueError(f"lanes {lo}:{hi} is outside the ray set's 0:{n_rays}")
    if lo % WAVE:
        raise ValueError(f"lanes must start at a wavefront ({WAVE} lanes), got {lo}")
    return lo, hi


def _chunk_starts(n: int, chunk: int, threads: int) -> list:
    """First ray of each launch: ``chunk`` rays each, smaller where two workers meet.

    Two workers take chunks from the two ends, so the chunks in the middle are
    the last ones run: the middle eighth of them (at least two) cut into
    quarters (whole waves) shortens the time one worker waits for the other's
    last chunk, wherever near the middle they meet.
    """
    starts = list(range(0, n, chunk))
    if threads < 2 or len(starts) < 4:
        return starts
    piece = max(WAVE, -(-(chunk // 4) // WAVE) * WAVE)
    half = max(1, len(starts) // 16)
    a, b = len(starts) // 2 - half, len(starts) // 2 + half
    lo, hi = starts[a], (starts[b] if b < len(starts) else n)
    return starts[:a] + list(range(lo, hi, piece)) + starts[b:]


def _finish(result: _EventStore, side, placed: dict, n: int, lane0: int = 0) -> Events:
    """Append worker 1's chunks, in lane order, after worker 0's events; wrap the result as Events."""
    total = result.used + sum(cnt for _, cnt in placed.values())
    result.reserve(total - result.used)
    pos = result.used
    jobs = []
    for ci in sorted(placed):
        off, cnt = placed[ci]
        jobs.append((pos, off, cnt))
        pos += cnt
    # Byte spans of each field, copied with non-temporal stores (kernels.emitter.copy_spans):
    # one thread the addresses (8 of the 15 bytes), the other the rest (a launch releases the GIL).
    def spans(names):
        out = []
        for name in names:
            size = EVENT_FIELDS[name]().itemsize
            d0, s0 = result.field_offsets[name], side.field_offsets[name]
            out += [(d0 + p * size, s0 + off * size, cnt * size) for p, off, cnt in jobs]
        return out

    if jobs:
        errors = []

        def copy_addr():
            try:
                emitter.copy_spans(result.block, side.block, spans(("addr",)))
            except BaseException as exc:  # re-raised in the calling thread below
                errors.append(exc)

        helper = threading.Thread(target=copy_addr)
        helper.start()
        emitter.copy_spans(result.block, side.block, spans(("lane", "pc", "depth")))
        helper.join()
        if errors:
            raise errors[0]
    result.used = total
    if lane0:
        np.subtract(result.lane[:total], np.uint32(lane0), out=result.lane[:total])
    return _checked_events(lane=result.lane[:total], pc=result.pc[:total], addr=result.addr[:total],
                           depth=result.depth[:total], n_lanes=n)


def _checked_events(**values) -> Events:
    """:class:`Events` of arrays the launcher has already checked, without repeating the checks.

    Events' own checks read the whole trace on one core (the order check alone
    costs 2 to 3 ns an event, more than recording it). The launcher's events are
    in lane order by construction: chunks are placed in lane order and within a
    launch the lanes record one after the other, which
    :func:`kernels.emitter.launches_record_in_lane_order` has checked for the
    chunk size (see :func:`_launch_chunks`); dtypes and lengths are the event
    store's.
    """
    ev = object.__new__(Events)
    for f in dataclasses.fields(Events):
        if f.name in values:
            value = values[f.name]
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        elif f.default is not dataclasses.MISSING:
            value = f.default
        else:
            raise TypeError(f"Events field {f.name} has no value")
        object.__setattr__(ev, f.name, value)
    return ev


from . import cooperative  # noqa: E402,F401  (registers the cooperative variants after the single-ray ones)
