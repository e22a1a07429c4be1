"""A cell of the variant table: the sums one run (or several, pooled) contributes, and its metrics.

:class:`Cell` is what :mod:`simt_raycast.table` pools into rows and totals and what a cell record of
:mod:`simt_raycast.cellcache` stores, so that a table can be rebuilt from records without running again.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

#: Metric name -> (title, format of a value). ``bound`` is the timing term that bounds the run.
METRICS = {
    "mrays_per_s": ("Mrays/s", "{:.1f}"),
    "simd_efficiency": ("SIMD efficiency (lane instructions)", "{:.1%}"),
    "uniform_instruction_share": ("wave-uniform share of the issued instructions", "{:.1%}"),
    "lines_per_request": ("lines per request", "{:.2f}"),
    "l1_hit_rate": ("L1 hit rate", "{:.1%}"),
    "l2_hit_rate": ("L2 hit rate", "{:.1%}"),
    "bound": ("bounding term", "{}"),
}


@dataclass(frozen=True)
class Cell:
    """The sums one run (or several, pooled) contributes to a table cell.

    Attributes:
        rays: rays traced.
        seconds: simulated frame time.
        lane_slots, active_lanes: wave size x lane instructions (the wave instructions that
            are not wave-uniform), and the active lanes among them.
        wave_instructions, uniform_instructions: every wave instruction issued, and the
            wave-uniform ones among them.
        request_instructions, requests: memory wave instructions and the line requests they made.
        l1_accesses, l1_hits, l2_accesses, l2_hits: cache counts.
        bound_seconds: timing term -> simulated seconds of the runs it bounds.
        embree_unexplained: rays whose hit disagrees with Embree (ties excluded).
    """

    rays: int = 0
    seconds: float = 0.0
    lane_slots: int = 0
    active_lanes: int = 0
    wave_instructions: int = 0
    uniform_instructions: int = 0
    request_instructions: int = 0
    requests: int = 0
    l1_accesses: int = 0
    l1_hits: int = 0
    l2_accesses: int = 0
    l2_hits: int = 0
    bound_seconds: dict = field(default_factory=dict)
    embree_unexplained: int = 0

    @classmethod
    def of_run(cls, run) -> "Cell":
        """The cell of one :class:`~simt_raycast.cellrun.Run` (its simulation and its Embree check)."""
        sim = run.sim
        d = sim.to_dict()  # rate and bound as the study layer's stable keys; counts from the result's fields
        rays = int(sim.n_lanes)
        if not rays:
            # a ray set without rays takes no time and bounds nothing: pooled, it adds nothing to a row's total
            return cls(embree_unexplained=int(run.check.n_unexplained))
        rate = d["mrays_per_s"]
        seconds = rays / (rate * 1e6) if rate and rate > 0 else float("nan")
        m = sim.memory
        return cls(rays=rays, seconds=seconds, lane_slots=sim.gpu.wave_size * int(sim.lane_instructions),
                   active_lanes=int(sim.active_lanes), wave_instructions=int(sim.wave_instructions),
                   uniform_instructions=int(sim.uniform_instructions), request_instructions=int(m.request_instructions),
                   requests=int(m.requests), l1_accesses=int(m.l1.accesses), l1_hits=int(m.l1.hits),
                   l2_accesses=int(m.l2.accesses), l2_hits=int(m.l2.hits), bound_seconds={d["bound"]: seconds},
                   embree_unexplained=int(run.check.n_unexplained))

    @classmethod
    def from_dict(cls, d: dict) -> "Cell":
        """A cell from its fields as :func:`dataclasses.asdict` gives them, JSON-read (None for NaN).

        Raises:
            TypeError, ValueError: a field missing, unknown or of the wrong type.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        if set(d) != names:
            raise ValueError(f"fields {sorted(set(d) ^ names)} do not belong to a table cell")

        def num(x):
            if x is None:
                return float("nan")
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise TypeError(f"{x!r} is not a number")
            return float(x)

        counts = {}
        for k in names - {"seconds", "bound_seconds"}:
            if isinstance(d[k], bool) or not isinstance(d[k], int) or d[k] < 0:
                raise ValueError(f"{k} {d[k]!r} is not a count")
            counts[k] = d[k]
        if not isinstance(d["bound_seconds"], dict):
            raise TypeError("bound_seconds is not an object")
        return cls(seconds=num(d["seconds"]), bound_seconds={str(k): num(v) for k, v in d["bound_seconds"].items()},
                   **counts)

    def __add__(self, other: "Cell") -> "Cell":
        bound = dict(self.bound_seconds)
        for k, v in other.bound_seconds.items():
            bound[k] = bound.get(k, 0.0) + v
        return Cell(rays=self.rays + other.rays, seconds=self.seconds + other.seconds,
                    lane_slots=self.lane_slots + other.lane_slots, active_lanes=self.active_lanes + other.active_lanes,
                    wave_instructions=self.wave_instructions + other.wave_instructions,
                    uniform_instructions=self.uniform_instructions + other.uniform_instructions,
                    request_instructions=self.request_instructions + other.request_instructions,
                    requests=self.requests + other.requests, l1_accesses=self.l1_accesses + other.l1_accesses,
                    l1_hits=self.l1_hits + other.l1_hits, l2_accesses=self.l2_accesses + other.l2_accesses,
                    l2_hits=self.l2_hits + other.l2_hits, bound_seconds=bound,
                    embree_unexplained=self.embree_unexplained + other.embree_unexplained)

    def value(self, metric: str):
        """The metric's value (float, NaN when undefined; a string for ``bound``)."""
        def ratio(a, b):
            return a / b if b else float("nan")

        if metric == "mrays_per_s":
            return ratio(self.rays, self.seconds * 1e6) if self.rays and self.seconds == self.seconds else float("nan")
        if metric == "simd_efficiency":
            return ratio(self.active_lanes, self.lane_slots)
        if metric == "uniform_instruction_share":
            return ratio(self.uniform_instructions, self.wave_instructions)
        if metric == "lines_per_request":
            return ratio(self.requests, self.request_instructions)
        if metric == "l1_hit_rate":
            return ratio(self.l1_hits, self.l1_accesses)
        if metric == "l2_hit_rate":
            return ratio(self.l2_hits, self.l2_accesses)
        if metric == "bound":
            # pooled runs: the term that bounds the largest share of their time
            return max(self.bound_seconds.items(), key=lambda kv: kv[1])[0] if self.bound_seconds else ""
        raise ValueError(f"unknown metric {metric!r}; choose from {', '.join(METRICS)}")
