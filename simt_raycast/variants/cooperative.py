"""The cooperative families: ray streaming, partitioning, MBVH-RS and DRST, one Warp thread per workgroup.

The variants are registered at the end of this module (the README's variants
table is generated from those records).

A workgroup of ``workgroup_size`` lanes (64, 128 or 256: one to four waves)
takes a packet of as many consecutive rays in dispatch order, one ray slot per
lane, so the trace's lanes are the rays' slots as for every other variant.
The kernel records each lane's events in hardware issue order into that
lane's bucket and copies the buckets out lane by lane when the workgroup ends
(:mod:`kernels.lane_record`), straight into the result: no staging, no sort.
Rays are cut into chunks of whole packets and two Python threads launch them,
each with its own buckets and scratch (:func:`simt_raycast.variants.events.run_chunks`);
a chunk whose buckets or destination were too small is rerun with more.

Memory. A workgroup's node stack, counters and list arena are sized for the
worst case of the tree's depth (``kernels.ray_streaming.capacity``,
``kernels.partition.capacity``), or ``list_entries`` if given. LDS holds the
stack, the counters and as much of the arena as ``lds_budget`` bytes per
workgroup allow; the rest of the arena is in global memory, one region per
workgroup (the address map's ``lists``). Every LDS byte is the program's
``lds_bytes_per_wave x waves_per_workgroup``, so it bounds occupancy. A budget
that cannot hold the stack and counters is a ValueError; a packet that needs
more list or stack entries than it has raises :class:`ListOverflowError` (or,
with ``allow_overflow``, returns its rays as misses with ``STATUS_OVERFLOW``),
never a clipped list.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

import kernels
from kernels import drst as kd
from kernels import lane_record
from kernels import mbvh_stream as km
from kernels import partition as kp
from kernels import ray_streaming as ks
from kernels import stack_traversal as st
from kernels.resources import KernelSpec

from ..addressmap import AddressMap
from ..rays import Hits, RaySet
from .events import WAVE, EventStore, finish_events, run_chunks
from . import resources
from .registry import Family, Params, RunOptions, Variant, get_variant, param, register_variant
from .result import StackOverflowError, TraversalResult
from .stats import finish_stats

#: Lanes per workgroup a cooperative variant may run with: one, two or four waves. 256 is the
#: largest workgroup guaranteed to fit on a GCN CU (GCN ISA limit 1024; ROCR-Runtime issue #55)
#: and LuxRays' cap for its GPU traversal, given LDS (LuxCore qbvhaccel.cpp).
WORKGROUP_SIZES = (64, 128, 256)
#: The default workgroup: 64 lanes, one wave, as AMD wrote its GPU traversal kernels for GCN at
#: the time. Every traversal kernel of the RadeonRays SDK declares reqd_work_group_size(64, 1, 1)
#: and its hosts launch kWorkGroupSize = 64 (GPUOpen-LibrariesAndSDKs/RadeonRays_SDK, tag 2.0.0,
#: commit 971026d, RadeonRays/src/kernels/CL/{bvh,bvh2l,grid,qbvh}.cl; commit c2bbb52,
#: intersector/intersector_short_stack.cpp; commit cecd0c4, intersect_bvh2_lds.cl GROUP_SIZE 64),
#: its persistent-threads kernel among them, which shares an LDS value within its 64 lanes with
#: no barrier (bvh.cl IntersectClosestAMD). At 64 lanes a barrier compiles to nothing (LLVM
#: r299659, 2017: no s_barrier when the workgroup fits one wave), so the variants' cost of
#: synchronisation shows at 128 and 256, the sensitivity values (``table --workgroup-size
#: 64,128,256``). Chosen from that evidence, not from the ranking it produces.
DEFAULT_WORKGROUP_SIZE = 64
#: The sensitivity run's alternatives to it (``run --sensitivity``).
_OTHER_WORKGROUP_SIZES = tuple(w for w in WORKGROUP_SIZES if w != DEFAULT_WORKGROUP_SIZE)
#: Default LDS per workgroup for stacks and lists: 16 KB, what a 64-entry LDS stack takes per
#: wave in ``stack-lds`` (the measurements' kernels needed 10 to 15 KB per wave for 20 levels).
DEFAULT_LDS_BUDGET = 16384

_EMPTY_REC = lane_record.empty()
_PER = {"ray": ks.FAMILY_RAY, "child": ks.FAMILY_CHILD}


class ListOverflowError(StackOverflowError):
    """A packet needed more ray-list or node-stack entries than its workgroup was given."""


@dataclass(frozen=True)
class WorkgroupParams(Params):
    """The workgroup, its LDS and its list arena: the parameters of every cooperative family, all of them
    for ray streaming (``stream-*``), ``mbvh-stream`` and ``drst`` (a ray a lane)."""

    workgroup_size: int = param(DEFAULT_WORKGROUP_SIZE, "lanes per workgroup (one to four waves), one ray per lane",
                                choices=WORKGROUP_SIZES, sensitivity=_OTHER_WORKGROUP_SIZES)
    lds_budget: int = param(DEFAULT_LDS_BUDGET, "LDS bytes a workgroup may allocate for its node stack, counters "
                            "and ray lists (the rest of the lists go to global memory)", at_least=1)
    list_entries: int | None = param(None, "ray-list arena capacity per workgroup, in entries", at_least=1,
                                     none="the worst case of the tree's depth")


@dataclass(frozen=True)
class PartitionParams(WorkgroupParams):
    """Parameters of the partitioning family (``partition-*``): a packet may hold several rays a lane."""

    workgroup_size: int = param(DEFAULT_WORKGROUP_SIZE, "lanes per workgroup (one to four waves)",
                                choices=WORKGROUP_SIZES, sensitivity=_OTHER_WORKGROUP_SIZES)
    packet_size: int | None = param(None, "rays per packet, a multiple of the workgroup size (more than the "
                                    "workgroup: the partition's block loop runs several blocks; traced whole only, "
                                    "not by the streaming pipeline)", at_least=1, at_most=kp.MAX_PACKET,
                                    none="the workgroup size")


@dataclass(frozen=True)
class MemoryPlan:
    """Where a cooperative variant's per-workgroup state lives, in bytes and entries.

    Attributes:
        group: lanes per workgroup.
        packet: rays per packet.
        stack_entries: node (work) stack capacity.
        stack_bytes: its LDS bytes.
        counter_bytes: LDS bytes of the list counters.
        list_entries: list arena capacity (entries of 4 bytes).
        list_entries_lds: arena entries held in LDS; the rest are in global memory.
        lds_bytes: LDS per workgroup: stack + counters + in-LDS list entries.
        global_list_bytes_per_workgroup: the arena's global part.
    """

    group: int
    packet: int
    stack_entries: int
    stack_bytes: int
    counter_bytes: int
    list_entries: int
    list_entries_lds: int
    lds_bytes: int
    global_list_bytes_per_workgroup: int

    @property
    def waves_per_workgroup(self) -> int:
        return -(-self.group // WAVE)

    def to_dict(self) -> dict:
        return {"workgroup_size": self.group, "packet_size": self.packet, "stack_entries": self.stack_entries,
                "stack_bytes": self.stack_bytes, "counter_bytes": self.counter_bytes,
                "list_entries": self.list_entries, "list_entries_lds": self.list_entries_lds,
                "lds_bytes_per_workgroup": self.lds_bytes,
                "global_list_bytes_per_workgroup": self.global_list_bytes_per_workgroup}


def memory_plan(variant, accel, params=None, **given) -> MemoryPlan:
    """The per-workgroup memory of a cooperative variant on ``accel``'s tree.

    Args:
        variant: the variant (or its name).
        accel: the tree.
        params: its family's Params, or None to make them from ``given``
            (``memory_plan("stream-ray-copy", accel, lds_budget=2048)``).

    Raises:
        ValueError: a packet size that is not a multiple of the workgroup, a budget too small
            for the stack and counters, or fewer list entries than a packet's first list needs.
    """
    variant = get_variant(variant)
    if not variant.cooperative:
        raise ValueError(f"{variant.name} is not a cooperative variant: it has no memory plan")
    if params is None:
        params = variant.make_params(given)
    group = params.workgroup_size
    packet = group if getattr(params, "packet_size", None) is None else int(params.packet_size)
    if packet < group or packet % group:
        raise ValueError(f"{variant.name}: packet_size {packet} must be a multiple of workgroup_size {group}")
    stack, lists, entry, counters, need = variant.family.capacity(variant, accel, group, packet)
    if params.list_entries is not None:
        if int(params.list_entries) < need:
            raise ValueError(f"{variant.name}: list_entries {params.list_entries} cannot hold a packet's "
                             f"{need} rays")
        lists = int(params.list_entries)
    fixed = stack * entry + counters
    budget = int(params.lds_budget)
    if budget < fixed:
        raise ValueError(f"{variant.name}: an LDS budget of {budget} B per workgroup cannot hold the node stack "
                         f"({stack} entries x {entry} B) and the counters ({counters} B): give at least {fixed} B")
    in_lds = min(lists, (budget - fixed) // ks.LIST_ENTRY_BYTES)
    return MemoryPlan(group=group, packet=packet, stack_entries=stack, stack_bytes=stack * entry,
                      counter_bytes=counters, list_entries=lists, list_entries_lds=in_lds,
                      lds_bytes=fixed + in_lds * ks.LIST_ENTRY_BYTES,
                      global_list_bytes_per_workgroup=(lists - in_lds) * ks.LIST_ENTRY_BYTES)


#: Rays per launch at most (see run_cooperative).
MAX_CHUNK_RAYS = 4096
#: Events a ray is given room for in the result before it grows (address space, not memory).
EVENTS_PER_RAY_ROOM = 600


class _Worker:
    """One launching thread's scratch memory, sized for a chunk and reused across its chunks."""

    def __init__(self, family: "CooperativeFamily", plan: MemoryPlan, chunk: int, events_per_ray: int):
        n_wg = -(-chunk // plan.packet)
        self.scratch = family.scratch(plan, n_wg, chunk, kernels.DEVICE)
        self.depth_visits = np.zeros(256, np.int64)
        self.depth_entries = np.zeros(256, np.int64)
        self.scratch_events = None  # where a chunk records when the events are not kept
        self.events_per_ray = float(events_per_ray)
        # wave leaders (lane 0 of each wave) record the wave-uniform instructions: several
        # times the events of the other lanes
        caps = np.full(plan.group, 4 * events_per_ray, np.int64)
        caps[::WAVE] = 32 * events_per_ray
        self.buckets = lane_record.LaneBuckets(plan.group, caps, kernels.DEVICE)


def _i32(n: int, device):
    return wp.empty(max(n, 1), dtype=wp.int32, device=device)


class CooperativeFamily(Family):
    """What the cooperative families share: the memory plan, the address map and the launcher.

    A family gives its kernel module (:attr:`module`: ``KERNEL_TRACED``,
    ``KERNEL_PLAIN``, ``program``), its per-workgroup :meth:`capacity`, its
    working memory (:meth:`scratch`) and the node layout its kernel reads
    (:meth:`arrays`, :meth:`node_bytes`).
    """

    cooperative = True
    #: the kernel module (its kernels take ``kernels.ray_streaming.StreamParams`` and ``StreamOut``)
    module = ks

    @property
    def kernel_module(self) -> str:
        """The file of :attr:`module` (for listings)."""
        return f"kernels/{self.module.__name__.rsplit('.', 1)[-1]}.py"

    def capacity(self, variant: Variant, accel, group: int, packet: int) -> tuple[int, int, int, int, int]:
        """``(stack entries, list entries, stack entry bytes, counter bytes, fewest list entries)`` a packet needs."""
        raise NotImplementedError

    def scratch(self, plan: MemoryPlan, n_wg: int, chunk: int, device):
        """The kernel's working memory for ``n_wg`` workgroups of a launch of ``chunk`` rays."""
        raise NotImplementedError

    def arrays(self, accel):
        """The node layout's Warp arrays the kernel reads (the 64-byte binary records)."""
        return accel.warp_arrays()

    def node_bytes(self, accel) -> int:
        """Bytes of the node buffer in the simulated address space."""
        return len(accel.nodes.refs) * st.NODE_BYTES

    @staticmethod
    def waves(run_params: dict) -> int:
        """Waves of one workgroup of a run."""
        return -(-int(run_params["workgroup_size"]) // WAVE)

    def configure(self, variant: Variant, accel, params) -> dict:
        plan = memory_plan(variant, accel, params)
        return {"workgroup_size": plan.group, "packet_size": plan.packet, "rays_per_lane": plan.packet // plan.group,
                "lds_budget": int(params.lds_budget), "list_entries": plan.list_entries,
                "placement": variant.placement, "wave_size": WAVE, "lds_bytes_per_workgroup": plan.lds_bytes,
                "global_list_bytes_per_workgroup": plan.global_list_bytes_per_workgroup}

    lane_unit = "a packet"

    def lane_multiple(self, run_params: dict) -> int:
        return int(run_params["packet_size"])

    def address_map(self, variant: Variant, accel, n_rays: int, run_params: dict) -> AddressMap:
        """Rays, hits, nodes, triangles and the global part of every workgroup's list arena."""
        n_wg = -(-n_rays // int(run_params["packet_size"]))
        return AddressMap.build([("rays", n_rays * st.RAY_BYTES), ("hits", n_rays * st.HIT_BYTES),
                                 ("nodes", self.node_bytes(accel)),
                                 ("tris", len(accel.tris.ids) * st.TRI_BYTES),
                                 ("lists", n_wg * int(run_params["global_list_bytes_per_workgroup"]))])

    def launch(self, variant: Variant, accel, rays: RaySet, params, run_params: dict, lanes: tuple,
               options: RunOptions) -> TraversalResult:
        """Trace ``rays`` with a cooperative variant.

        ``lanes`` must start a packet. The packet holding ``hi - 1`` runs whole (its
        lanes work together) and the result is cut at ``hi``, exactly as
        :meth:`Events.lanes` cuts the whole run's trace. A partitioning run whose packet
        exceeds its workgroup traces the workgroups' lanes (``rays_per_lane`` rays each)
        and runs whole only.
        """
        name = variant.name
        plan = memory_plan(variant, accel, params)
        P, G = plan.packet, plan.group
        traced, keep_events, threads = options.traced, options.keep_events, options.threads
        chunk_rays, progress = options.chunk_rays, options.progress
        events_per_ray_hint = options.events_per_ray_hint or 200
        n_all = len(rays)
        lo_r, hi_cut = lanes
        if P != G and (lo_r, hi_cut) != (0, n_all):
            raise ValueError(f"{name}: a packet of {P} rays on {G} lanes traces several rays a lane, so a run "
                             f"cannot be cut into lanes=(lo, hi) slices of rays; trace it whole (no lanes=) or "
                             f"give packet_size = workgroup_size")
        hi_r = min(n_all, -(-hi_cut // P) * P)
        n = hi_r - lo_r
        prog = self.program(variant, run_params)
        amap = self.address_map(variant, accel, n_all, run_params)
        dev = kernels.DEVICE

        inplace = int(variant.inplace)
        family = _PER.get(variant.per, 0)  # ray streaming's lane per ray or per child (0 for the others)
        bases = {k: wp.uint64(amap.base(k)) for k in ("rays", "hits", "nodes", "tris", "lists")}
        lanes_of = (lambda r: r // P * G + min(G, r % P)) if P != G else (lambda r: r)  # lanes before ray r
        first_lane = lanes_of(lo_r)

        def launch_params(lo: int, hi: int):
            """The launch parameters of rays lo..hi (offsets within the run)."""
            prm = ks.StreamParams()
            prm.ray_base, prm.hit_base, prm.node_base = bases["rays"], bases["hits"], bases["nodes"]
            prm.tri_base, prm.list_base = bases["tris"], bases["lists"]
            prm.stack_off = 0
            prm.count_off = plan.stack_bytes
            prm.list_off = plan.stack_bytes + plan.counter_bytes
            prm.list_lds, prm.list_cap = plan.list_entries_lds, plan.list_entries
            prm.glob_stride = plan.list_entries - plan.list_entries_lds
            prm.stack_cap = plan.stack_entries
            prm.group, prm.inplace, prm.any_hit = G, inplace, int(rays.any_hit)
            prm.barriers = int(plan.waves_per_workgroup > 1)
            prm.wg_base = (lo_r + lo) // P
            prm.n_rays = hi - lo
            prm.lane_base = first_lane + lanes_of(lo)
            prm.packet, prm.strided = P, int(P > G)
            prm.ray_base_index = lo_r + lo
            prm.family = family
            return prm

        r_o = wp.array(np.ascontiguousarray(rays.origins[lo_r:hi_r], np.float32), dtype=wp.vec3, device=dev)
        r_d = wp.array(np.ascontiguousarray(rays.directions[lo_r:hi_r], np.float32), dtype=wp.vec3, device=dev)
        r_tmin = wp.array(np.ascontiguousarray(rays.tmin[lo_r:hi_r], np.float32), dtype=wp.float32, device=dev)
        r_tmax = wp.array(np.ascontiguousarray(rays.tmax[lo_r:hi_r], np.float32), dtype=wp.float32, device=dev)
        outs = {k: np.empty(n, dtype=np.float32 if k == "t" else np.int32)
                for k in ("tri", "t", "status", "nodes", "tris", "max_sp")}
        out_wp = {k: wp.array(a, dtype=wp.float32 if k == "t" else wp.int32, device=dev, copy=False)
                  for k, a in outs.items()}
        n_wg = -(-n // P)
        wg_arena = np.zeros(max(n_wg, 1), np.int32)
        wg_arena_wp = wp.array(wg_arena, dtype=wp.int32, device=dev, copy=False)
        bvh_arrays = self.arrays(accel)
        kernel = self.module.KERNEL_TRACED if traced else self.module.KERNEL_PLAIN

        # without kept events a launch records into a scratch store of its own: a cooperative ray
        # has hundreds of events, so chunks are kept small enough for that store to stay small
        chunk = max(P, -(-min(chunk_rays, MAX_CHUNK_RAYS) // P) * P)
        starts = list(range(0, n, chunk))
        n_chunks = len(starts)
        threads = min(threads, n_chunks) if n_chunks else 1
        keep = traced and keep_events
        n_hw = lanes_of(n) if P != G else n
        # event memory is allocated, not touched, beyond what the events use: room for the
        # hundreds of events a cooperative ray has avoids regrowing (and copying) the store
        per_ray = max(events_per_ray_hint, EVENTS_PER_RAY_ROOM)
        result = EventStore(n * per_ray) if keep else None
        side = EventStore((n // 2 + chunk) * per_ray) if keep and threads == 2 else None
        placed: dict = {}
        n_events = [0] * n_chunks
        workers = [_Worker(self, plan, chunk, events_per_ray_hint) for _ in range(threads)]

        def launch(slot: int, ci: int):
            wk = workers[slot]
            lo = starts[ci]
            hi = min(lo + chunk, n)
            rs = st.Rays()
            rs.origin, rs.direction, rs.tmin, rs.tmax = r_o[lo:hi], r_d[lo:hi], r_tmin[lo:hi], r_tmax[lo:hi]
            o = ks.StreamOut()
            o.tri, o.t, o.status = out_wp["tri"][lo:hi], out_wp["t"][lo:hi], out_wp["status"][lo:hi]
            o.nodes, o.tris, o.max_sp = out_wp["nodes"][lo:hi], out_wp["tris"][lo:hi], out_wp["max_sp"][lo:hi]
            o.wg_arena = wg_arena_wp[lo // P:]
            visits, entries = np.zeros(256, np.int64), np.zeros(256, np.int64)
            o.depth_visits = wp.array(visits, dtype=wp.int64, device=dev, copy=False)
            o.depth_entries = wp.array(entries, dtype=wp.int64, device=dev, copy=False)
            pc = launch_params(lo, hi)
            dim = -(-(hi - lo) // P)
            if not traced:
                wp.launch(kernel, dim=dim, inputs=[rs, bvh_arrays, pc, _EMPTY_REC, wk.scratch, o, 1], device=dev)
                wk.depth_visits += visits
                wk.depth_entries += entries
                return
            # the kernel writes each workgroup's events, lane by lane, straight to their place in
            # the destination (kernels.lane_record); no staging, no sort
            if keep:
                dest = result if slot == 0 else side
            else:
                dest = wk.scratch_events  # events not kept: recorded into a reused scratch store
                if dest is None:
                    dest = wk.scratch_events = EventStore((hi - lo) * per_ray)
                dest.used = 0
            dest.reserve(int((hi - lo) * wk.events_per_ray * 1.1) + 1024)
            buckets = wk.buckets
            while True:
                at = dest.used
                rb = buckets.struct(*dest.warp_views(at))
                wp.launch(kernel, dim=1, inputs=[rs, bvh_arrays, pc, rb, wk.scratch, o, dim], device=dev)
                used, held = buckets.result()
                if held and used <= dest.capacity - at:
                    break
                dest.reserve(int(used * 1.1) + 1024)  # the chunk did not fit: grow and rerun it
                visits[:] = 0  # the rerun counts again
                entries[:] = 0
            wk.depth_visits += visits
            wk.depth_entries += entries
            n_events[ci] = used
            wk.events_per_ray = max(wk.events_per_ray, used / (hi - lo))
            if keep and slot == 1:
                placed[ci] = (dest.used, used)
            dest.used += used

        t0 = time.perf_counter()
        run_chunks(launch, [min(lo + chunk, n) - lo for lo in starts], threads, progress)
        events = None
        if keep:
            events = finish_events(result, side, placed, n_hw, first_lane)
            if hi_cut < hi_r:
                events = events.lanes(0, hi_cut - lo_r)
        seconds = time.perf_counter() - t0

        cut = hi_cut - lo_r
        status = outs["status"][:cut]
        n_over = int(np.count_nonzero(status == ks.STATUS_OVERFLOW))
        if n_over and not options.allow_overflow:
            first = lo_r + int(np.argmax(status == ks.STATUS_OVERFLOW))
            raise ListOverflowError(
                f"{name}: {n_over} of {cut} rays are in packets that overflowed their {plan.list_entries}-entry ray "
                f"lists or {plan.stack_entries}-entry node stack (first: ray {first}); give more list_entries "
                f"(the default is the tree's worst case)")
        visits = sum(w.depth_visits for w in workers)
        entries = sum(w.depth_entries for w in workers)
        d = np.flatnonzero(visits)
        # counts, so that the slices of a streamed run join exactly (traverse.merge_stats);
        # finish_stats derives ray_list_length_by_depth from them
        stats = finish_stats({"ray_list_entries_by_depth": {int(k): int(entries[k]) for k in d},
                              "node_visits_by_depth": {int(k): int(visits[k]) for k in d},
                              "max_list_entries_used": int(wg_arena.max(initial=0)),
                              "max_stack_entries_used": int(outs["max_sp"].max(initial=0)),
                              "plan": dict(plan.to_dict(), global_list_bytes=int(amap["lists"].size))})
        hits = Hits(tri=outs["tri"][:cut], t=outs["t"][:cut])
        return TraversalResult(variant=name, program=prog, hits=hits, events=events, address_map=amap, status=status,
                               nodes=outs["nodes"][:cut], tris=outs["tris"][:cut], max_stack=outs["max_sp"][:cut],
                               seconds=seconds, n_events=int(sum(n_events)) if lanes is None else
                               (len(events) if events is not None else int(sum(n_events))),
                               params=run_params, stats=stats)


class RayStreamFamily(CooperativeFamily):
    """Ray streaming (:mod:`kernels.ray_streaming`): per node, each lane takes a ray (or a ray and a child)."""

    name = "stream"
    Params = WorkgroupParams
    module = ks

    def capacity(self, variant, accel, group, packet):
        stack, lists = ks.capacity(_PER[variant.per], variant.inplace, group, int(accel.nodes.depth.max(initial=0)))
        return stack, lists, ks.STACK_ENTRY_BYTES, 2 * ks.COUNTER_BYTES, group

    def scratch(self, plan, n_wg, chunk, device):
        s = ks.StreamScratch()
        s.arena = _i32(n_wg * plan.list_entries, device)
        s.st_node, s.st_off, s.st_cnt, s.st_free = (_i32(n_wg * plan.stack_entries, device) for _ in range(4))
        npair = n_wg * 2 * ks.MAX_GROUP
        s.p_rid, s.p_tri, s.p_pos0, s.p_pos1 = (_i32(npair, device) for _ in range(4))
        s.p_t = wp.empty(npair, dtype=wp.float32, device=device)
        s.pre = wp.empty(chunk, dtype=kernels.intersect.RayPre, device=device)
        s.best_t = wp.empty(chunk, dtype=wp.float32, device=device)
        s.best_tri = _i32(chunk, device)
        return s

    def program(self, variant: Variant, run_params: dict):
        prog = ks.program(variant.name, _PER[variant.per], variant.inplace, int(run_params["lds_bytes_per_workgroup"]),
                          self.waves(run_params), res=resources.of(variant))
        return resources.costed(prog, variant)


class PartitionFamily(CooperativeFamily):
    """Depth-first ray partitioning in bounded memory (:mod:`kernels.partition`)."""

    name = "partition"
    Params = PartitionParams
    module = kp

    def capacity(self, variant, accel, group, packet):
        stack, lists = kp.capacity(variant.inplace, packet, int(accel.nodes.depth.max(initial=0)))
        # copy: the root's list and its children's at least
        return stack, lists, kp.STACK_ENTRY_BYTES, kp.COUNTER_BYTES, packet if variant.inplace else 2 * packet

    def scratch(self, plan, n_wg, chunk, device):
        s = kp.PartScratch()
        s.arena = _i32(n_wg * plan.list_entries, device)
        s.st_rec, s.st_size = _i32(n_wg * plan.stack_entries, device), _i32(n_wg * plan.stack_entries, device)
        s.b_rid, s.b_keep, s.b_save = (_i32(n_wg * plan.group, device) for _ in range(3))
        s.pre = wp.empty(chunk, dtype=kernels.intersect.RayPre, device=device)
        s.best_t = wp.empty(chunk, dtype=wp.float32, device=device)
        s.best_tri = _i32(chunk, device)
        return s

    def program(self, variant: Variant, run_params: dict):
        group, packet = int(run_params["workgroup_size"]), int(run_params["packet_size"])
        prog = kp.program(variant.name, variant.inplace, int(run_params["lds_bytes_per_workgroup"]),
                          self.waves(run_params), packet > group, res=resources.of(variant))
        return resources.costed(prog, variant)


class RayStackFamily(CooperativeFamily):
    """The families whose kernels keep a packet's rays in stacks of ray ranges, :attr:`stacks` of them,
    and a task stack of (node, ray stack, range), the one kernel of :mod:`kernels.range_stacks`:
    ``drst`` (:mod:`kernels.drst`, dynamic ray stream traversal: a bucket per traversal order, on the
    binary tree) and ``mbvh`` (:mod:`kernels.mbvh_stream`, MBVH ray streaming: a 4-wide tree, a ray
    stack per child slot). Their kernel modules give ``capacity(group, depth)``, ``make_scratch`` and
    ``program`` alike; the families differ in their module and in the tree its kernel reads.

    Args:
        name: the family's name.
        module: its kernel module.
        stacks: ray stacks a workgroup keeps.
        wide: the kernel reads the 4-wide tree (``Accel.bvh4``), else the binary one.
    """

    Params = WorkgroupParams

    def __init__(self, name: str, module, stacks: int, *, wide: bool):
        self.name = name
        self.module = module
        #: ray stacks a workgroup keeps
        self.stacks = stacks
        #: the kernel reads the 4-wide tree
        self.wide = wide

    def __getstate__(self) -> dict:
        # a variant goes to the worker processes by pickle (simt_raycast.cells), which takes no
        # module: the kernel module goes by its name
        return dict(self.__dict__, module=self.module.__name__)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, module=importlib.import_module(state["module"]))

    def tree_depth(self, accel) -> int:
        """The depth the kernel's memory is bounded by (:func:`memory_plan`): the 4-wide tree's levels
        below its root, or the binary tree's deepest record."""
        return accel.bvh4.max_depth4 if self.wide else int(accel.nodes.depth.max(initial=0))

    def arrays(self, accel):
        return accel.bvh4_warp_arrays() if self.wide else super().arrays(accel)

    def node_bytes(self, accel) -> int:
        return accel.bvh4.nbytes if self.wide else super().node_bytes(accel)

    def capacity(self, variant, accel, group, packet):
        stack, lists = self.module.capacity(group, self.tree_depth(accel))
        return stack, lists, ks.STACK_ENTRY_BYTES, 2 * ks.COUNTER_BYTES, self.stacks * group

    def scratch(self, plan, n_wg, chunk, device):
        return self.module.make_scratch(n_wg, plan.list_entries, plan.stack_entries, chunk, device)

    def program(self, variant: Variant, run_params: dict):
        prog = self.module.program(variant.name, int(run_params["lds_bytes_per_workgroup"]), self.waves(run_params),
                                   res=resources.of(variant))
        return resources.costed(prog, variant)


STREAM = RayStreamFamily()
PARTITION = PartitionFamily()
DRST = RayStackFamily("drst", kd, kd.BUCKETS, wide=False)
MBVH = RayStackFamily("mbvh", km, km.SLOTS, wide=True)


def _register(name: str, family: Family, description: str, alias: str, rendering: KernelSpec, *, inplace: bool,
              per: str = "") -> None:
    register_variant(Variant(name, family, description, (alias,), rendering=rendering, placement="lds",
                             inplace=inplace, per=per))


_register("stream-ray-inplace", STREAM, "ray streaming, a lane per ray of the node's list, lists reordered in place",
          "bvh2_static_threadPerRay_inplace", KernelSpec("stream.cl", (("RT_PER_CHILD", 0), ("RT_INPLACE", 1)), "box2"),
          inplace=True, per="ray")
_register("stream-ray-copy", STREAM, "ray streaming, a lane per ray of the node's list, new lists per child",
          "bvh2_static_threadPerRay_copy", KernelSpec("stream.cl", (("RT_PER_CHILD", 0), ("RT_INPLACE", 0)), "box2"),
          inplace=False, per="ray")
_register("stream-child-inplace", STREAM, "ray streaming, a lane per (ray, child) pair, lists reordered in place",
          "bvh2_static_threadPerRayPerChild_inplace",
          KernelSpec("stream.cl", (("RT_PER_CHILD", 1), ("RT_INPLACE", 1)), "box"), inplace=True, per="child")
_register("stream-child-copy", STREAM, "ray streaming, a lane per (ray, child) pair, new lists per child",
          "bvh2_static_threadPerRayPerChild_copy",
          KernelSpec("stream.cl", (("RT_PER_CHILD", 1), ("RT_INPLACE", 0)), "box"), inplace=False, per="child")
_register("partition-inplace", PARTITION, "depth-first ray partitioning in bounded LDS, in-place partition",
          "bvh2_partitioning_inplace", KernelSpec("partition.cl", (("RT_INPLACE", 1),), "box"), inplace=True)
_register("partition-copy", PARTITION, "depth-first ray partitioning in bounded LDS, a list per recursion level",
          "bvh2_partitioning_copy", KernelSpec("partition.cl", (("RT_INPLACE", 0),), "box"), inplace=False)
# the two variants of the talk's backup slides (DESIGN.md, "Traversal variants"); no measurement names
register_variant(Variant("mbvh-stream", MBVH, "MBVH ray streaming (Tsakok 2009): a 4-wide BVH collapsed from the "
                         "binary one, a ray stack per child slot", rendering=KernelSpec("mbvh.cl", (), "box4"),
                         placement="lds", inplace=True))
register_variant(Variant("drst", DRST, "dynamic ray stream traversal (Barringer and Akenine-Moller 2014): a bucket "
                         "per traversal order, chosen per ray", rendering=KernelSpec("drst.cl", (), "box2"),
                         placement="lds", inplace=True))
