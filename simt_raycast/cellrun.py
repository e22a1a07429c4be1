"""One cell of a comparison: a variant traced over one ray set, checked against Embree and simulated.

:func:`run_one` is what every cell runs (:meth:`simt_raycast.cells.Workspace.run`, serially or on a
worker process); its :class:`Run` is what :func:`simt_raycast.experiment.compare` collects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from cachemodel.hardware import FURY_X, GpuConfig
from cachemodel.simulate import SimulationResult, Simulator
from cachemodel.timing import Calibration

from .pipeline import DEFAULT_CHUNK_LANES, HitCheckSink, SimulatorSink, head_of, stream_run
from .rays import Hits
from .reference import HitComparison
from .variants import TraversalResult


@dataclass(frozen=True, eq=False)
class Run:
    """One variant on one ray set: its traversal, its check against Embree and its simulation.

    ``traversal`` holds the run's hits and per-ray counters (the whole ray set,
    joined from its slices) with ``events=None``: the events went to the
    simulator slice by slice. It is None when :func:`compare` ran with
    ``keep_per_ray=False``.
    """

    kind: str
    variant: str
    traversal: TraversalResult | None
    check: HitComparison
    sim: SimulationResult
    stats: dict = field(default_factory=dict)  #: the variant's statistics (TraversalResult.stats), whole run
    #: the values of the parameters given as lists that this run took (``"workgroup_size=128"``), else ""
    setting: str = ""

    @property
    def label(self) -> str:
        """The variant's name, and its setting where the comparison ran several."""
        return f"{self.variant} {self.setting}" if self.setting else self.variant

    def row(self) -> dict:
        """The headline numbers, flat, for tables and plots."""
        m, t = self.sim.memory, self.sim.timing
        return {"rays": self.kind, "variant": self.variant, "setting": self.setting, "count": self.sim.n_lanes,
                "simd_efficiency": self.sim.simd_efficiency,
                "uniform_instruction_share": self.sim.uniform_instruction_share,
                "lines_per_request": self.sim.lines_per_request,
                "l1_hit_rate": m.l1.hit_rate if m.l1.accesses else float("nan"),
                "l2_hit_rate": m.l2.hit_rate if m.l2.accesses else float("nan"),
                "bank_conflict_rate": self.sim.bank_conflict_rate, "waves_per_cu": self.sim.occupancy,
                "occupancy_set_by": self.sim.kernel.get("occupancy_set_by", ""),
                # a ray set without rays has no rate and no bounding term (NaN and None, never infinity)
                "bound": t.bound if self.sim.n_lanes else None,
                "mrays_per_s": t.mrays_per_s if self.sim.n_lanes else float("nan"),
                "embree_unexplained": self.check.n_unexplained}


def run_one(variant, kind: str, accel, rays, ref_hits: Hits, *, gpu: GpuConfig = FURY_X,
            calibration: Calibration | None = None, timing: str = "event", chunk_lanes: int = DEFAULT_CHUNK_LANES,
            keep_per_ray: bool = True, progress=None, threads: int = 2, **params) -> Run:
    """One variant over one ray set, streamed into a simulator and checked against ``ref_hits``.

    ``threads`` (1 or 2) launch the traversal; they never change a result.
    """
    head = head_of(variant, accel, len(rays), **params)
    sim = Simulator(head.program, gpu, calibration=calibration, timing=timing)
    check = HitCheckSink(ref_hits, rays, accel.scene.triangles)
    streamed = stream_run(head.variant, accel, rays, (SimulatorSink(sim), check), chunk_lanes=chunk_lanes,
                          keep_per_ray=keep_per_ray, progress=progress, head=head, threads=threads)
    return Run(kind=kind, variant=head.variant.name, traversal=streamed.traversal, check=check.check,
               sim=sim.result(), stats=streamed.stats)
