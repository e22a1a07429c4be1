"""One streaming pipeline: a variant traces a ray set one slice at a time, and sinks take each slice.

Every command that traces (``run``, ``table``, ``trace-dump``, ``sweep``) and
the Python API's :func:`simt_raycast.experiment.compare` go through
:func:`stream_run`: the variant traces rays ``lo <= i < hi`` as those lanes
of the whole dispatch (``run(..., lanes=(lo, hi))``), each sink takes the
slice (a :class:`cachemodel.simulate.Simulator` its events, a trace file
writer its events, the Embree check its hits), and the events are dropped.
Peak memory is thus the events of one slice, never those of a run.

Slices are whole dispatch units (a multiple of every sink's
:attr:`Sink.lanes_multiple` and of the variant's packet) and hold about
``chunk_lanes`` x :data:`SLICE_EVENTS_PER_LANE` events: a single-ray variant
records 30 to 110 events a ray, so its slices are up to ``chunk_lanes`` rays;
a cooperative one records several times that, so its slices get fewer rays.
Results never depend on the slicing (tested): a streamed run gives exactly
the numbers of a whole one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .rays import Hits, RaySet
from .reference import HitComparison, compare_hits
from .variants import TraversalResult, finish_stats, get_variant, merge_stats, run

#: Lanes traced and simulated at once by default (rounded to whole dispatch units): on the
#: shared scenes a slice of 65,536 lanes peaks at a few hundred MB; larger slices are no
#: faster (measured: Sponza bounce 1 at 1024x768, 5.3 s at 65,536 against 8.1 s at 262,144
#: lanes, whose temporaries outgrow the caches).
DEFAULT_CHUNK_LANES = 1 << 16
#: A slice holds at most about ``chunk_lanes`` x this many events (the replay, coalescer and
#: event simulation of a slice take about 150 bytes an event).
SLICE_EVENTS_PER_LANE = 60
#: Rays of a run's first slice, which measures its events per ray.
FIRST_SLICE_LANES = 4096

_PER_RAY = ("tri", "t", "status", "nodes", "tris", "max_stack")


@dataclass(frozen=True)
class RunHead:
    """What a run is, before any ray is traced: its variant, parameters, program and address map."""

    variant: object  #: the :class:`~simt_raycast.variants.Variant`
    params: object  #: its family's Params
    run_params: dict  #: the run's JSON-ready parameters (trace metadata)
    program: object  #: its declared :class:`cachemodel.program.Program`
    address_map: object  #: where every buffer of the whole dispatch lives
    n_rays: int


class Sink:
    """Takes a streamed run slice by slice. Subclasses override what they need."""

    #: a slice's lanes are a multiple of this (its last slice excepted)
    lanes_multiple: int = 1

    def begin(self, head: RunHead) -> None:
        """Called once, before the first slice."""

    def add(self, lo: int, hi: int, part: TraversalResult) -> None:
        """Rays ``lo <= i < hi``, traced (``part.events`` numbered from lane 0 of the slice)."""

    def end(self, result: "StreamedRun") -> None:
        """Called once, after the last slice, with the joined run."""


class SimulatorSink(Sink):
    """Feeds each slice's events to a :class:`cachemodel.simulate.Simulator`."""

    def __init__(self, simulator):
        self.simulator = simulator
        self.lanes_multiple = simulator.lanes_per_chunk

    def add(self, lo, hi, part):
        self.simulator.feed(part.events)


class HitCheckSink(Sink):
    """Checks each slice's hits against reference hits of the same rays (Embree's)."""

    def __init__(self, reference: Hits, rays: RaySet, triangles):
        self.reference, self.rays, self.triangles = reference, rays, triangles
        self._parts: list = []
        self.check: HitComparison | None = None

    def add(self, lo, hi, part):
        ref = Hits(tri=self.reference.tri[lo:hi], t=self.reference.t[lo:hi])
        self._parts.append(compare_hits(part.hits, ref, self.rays.slice(lo, hi), self.triangles))

    def end(self, result):
        self.check = (HitComparison.concatenate(self._parts) if self._parts else
                      compare_hits(self.reference, self.reference, self.rays, self.triangles))


class TraceWriterSink(Sink):
    """Appends each slice's events to an open :class:`cachemodel.trace.TraceWriter`."""

    def __init__(self, writer, lanes_multiple: int):
        self.writer = writer
        self.lanes_multiple = lanes_multiple
        self.events_by_pc = np.zeros(65536, np.int64)

    def add(self, lo, hi, part):
        self.writer.append(part.events)
        self.events_by_pc += np.bincount(part.events.pc, minlength=65536)


@dataclass(frozen=True, eq=False)
class StreamedRun:
    """A run joined from its slices.

    Attributes:
        head: what was run.
        traversal: the run's hits and per-ray counters (``events=None``), or None when the
            per-ray results were not kept.
        stats: the variant's statistics of the whole run (counts joined, ratios derived).
        n_events: events recorded.
        seconds: wall time of the traversal launches.
    """

    head: RunHead
    traversal: TraversalResult | None
    stats: dict = field(default_factory=dict)
    n_events: int = 0
    seconds: float = 0.0


def head_of(variant, accel, n_rays: int, **params) -> RunHead:
    """The :class:`RunHead` of a run: parameters checked against the tree, program and address map made.

    Raises:
        TypeError, ValueError: as :func:`simt_raycast.variants.run` for its parameters.
    """
    v = get_variant(variant)
    p = v.make_params(params)
    rp = v.family.configure(v, accel, p)
    if rp.get("rays_per_lane", 1) != 1:
        # a lane of such a run traces several rays, and its events are the workgroup's lanes', not the
        # rays': a slice of rays is no slice of lanes, and the GPU model would count lanes as rays
        raise ValueError(f"{v.name}: a packet of {rp['packet_size']} rays on a {rp['workgroup_size']}-lane "
                         f"workgroup ({rp['rays_per_lane']} rays a lane) is traced whole only, with "
                         f"simt_raycast.variants.run; the streaming pipeline (compare, run, table, trace-dump, "
                         f"sweep) needs packet_size = workgroup_size, the default")
    return RunHead(variant=v, params=p, run_params=rp, program=v.family.program(v, rp),
                   address_map=v.family.address_map(v, accel, n_rays, rp), n_rays=int(n_rays))


def slice_lanes(events_per_lane: float, budget_events: float, multiple: int, most: int) -> int:
    """Lanes of the next slice: ``budget_events`` worth at ``events_per_lane``, a multiple of ``multiple``.

    Between one ``multiple`` and ``most`` lanes.
    """
    lanes = int(budget_events / max(events_per_lane, 1.0)) // multiple * multiple
    return min(max(lanes, multiple), most)


def stream_run(variant, accel, rays: RaySet, sinks=(), *, chunk_lanes: int = DEFAULT_CHUNK_LANES,
               keep_per_ray: bool = True, progress=None, head: RunHead | None = None, threads: int = 2,
               **params) -> StreamedRun:
    """Trace ``rays`` with ``variant`` a slice at a time, handing every slice to each of ``sinks``.

    Args:
        variant: a variant name, measurement name or :class:`~simt_raycast.variants.Variant`.
        accel, rays: the tree and the ray set.
        sinks: :class:`Sink` objects, called in order for every slice.
        chunk_lanes: the slice size (lanes), rounded to whole dispatch units: the bound on event memory.
        keep_per_ray: join the slices' hits and per-ray counters into ``StreamedRun.traversal``
            (24 bytes a ray); False keeps only the statistics.
        progress: called with the rays finished after each slice.
        head: the run's :class:`RunHead` when the caller made it already (``params`` are then its).
        threads: Python threads launching the traversal (1 or 2; never changes a result).
        params: the variant's parameters.

    Raises:
        StackOverflowError: a ray overflowed its stack or lists.
        TypeError, ValueError: bad parameters (before any work).
    """
    if isinstance(chunk_lanes, bool) or not isinstance(chunk_lanes, (int, np.integer)) or chunk_lanes < 1:
        raise ValueError(f"chunk_lanes must be an integer >= 1, got {chunk_lanes!r}")
    if head is None:
        head = head_of(variant, accel, len(rays), **params)
    v = head.variant
    n = len(rays)
    multiple = v.family.lane_multiple(head.run_params)
    for s in sinks:
        multiple = math.lcm(multiple, int(s.lanes_multiple))
    full = max(1, int(chunk_lanes) // multiple) * multiple
    step = min(full, max(1, FIRST_SLICE_LANES // multiple) * multiple)
    budget = int(chunk_lanes) * SLICE_EVENTS_PER_LANE
    for s in sinks:
        s.begin(head)
    per_ray: dict = {}
    if keep_per_ray:
        per_ray = {"tri": np.empty(n, np.int32), "t": np.empty(n, np.float32), "status": np.empty(n, np.int32),
                   "nodes": np.empty(n, np.int32), "tris": np.empty(n, np.int32),
                   "max_stack": np.empty(n, np.int32)}
    n_events, seconds, stats = 0, 0.0, {}
    given = head.params.to_dict()
    lo = 0
    while lo < n:
        hi = min(lo + step, n)
        tr = run(v, accel, rays, lanes=(lo, hi), threads=threads, **{k: given[k] for k in _given_names(v)})
        step = slice_lanes(tr.n_events / max(hi - lo, 1), budget, multiple, full)
        for s in sinks:
            s.add(lo, hi, tr)
        n_events += tr.n_events
        seconds += tr.seconds
        stats = merge_stats(stats, tr.stats)
        if keep_per_ray:
            for key, arr in zip(_PER_RAY, (tr.hits.tri, tr.hits.t, tr.status, tr.nodes, tr.tris, tr.max_stack)):
                per_ray[key][lo:hi] = arr
        del tr  # its events go back to the traversal's buffer cache
        if progress is not None:
            progress(hi - lo)
        lo = hi
    stats = finish_stats(stats)
    traversal = None
    if keep_per_ray:
        traversal = TraversalResult(
            variant=v.name, program=head.program, hits=Hits(tri=per_ray["tri"], t=per_ray["t"]), events=None,
            address_map=head.address_map, status=per_ray["status"], nodes=per_ray["nodes"], tris=per_ray["tris"],
            max_stack=per_ray["max_stack"], seconds=seconds, n_events=n_events, params=head.run_params, stats=stats)
    result = StreamedRun(head=head, traversal=traversal, stats=stats, n_events=n_events, seconds=seconds)
    for s in sinks:
        s.end(result)
    return result


def _given_names(v) -> list:
    return [f.name for f in v.param_fields()]
