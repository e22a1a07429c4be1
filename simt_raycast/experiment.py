"""Experiments: trace variants over ray types of a scene and simulate each on a GPU model.

This is what the ``simt-raycast run`` command and the notebooks call::

    from simt_raycast.experiment import compare
    table = compare("bumpy", kinds=("primary", "ao", "bounce1"), resolution=(128, 96))
    print(table.text())
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from cachemodel.hardware import FURY_X, GpuConfig
from cachemodel.simulate import SimulationResult, _table, simulate
from cachemodel.timing import Calibration

from .catalogue import load_scene
from .rays import RAY_KINDS, make_rays
from .reference import HitComparison, compare_hits, reference_for
from .traverse import VARIANTS, Accel, TraversalResult, build_accel, get_variant, run


@dataclass(frozen=True, eq=False)
class Run:
    """One variant on one ray set: its traversal, its check against Embree and its simulation."""

    kind: str
    variant: str
    traversal: TraversalResult
    check: HitComparison
    sim: SimulationResult

    def row(self) -> dict:
        """The headline numbers, flat, for tables and plots."""
        m, t = self.sim.memory, self.sim.timing
        return {"rays": self.kind, "variant": self.variant, "count": self.sim.n_lanes,
                "simd_efficiency": self.sim.simd_efficiency, "lines_per_request": self.sim.lines_per_request,
                "l1_hit_rate": m.l1.hit_rate if m.l1.accesses else float("nan"),
                "l2_hit_rate": m.l2.hit_rate if m.l2.accesses else float("nan"),
                "bank_conflict_rate": self.sim.bank_conflict_rate, "waves_per_cu": self.sim.occupancy,
                "bound": t.bound, "mrays_per_s": t.mrays_per_s, "embree_unexplained": self.check.n_unexplained}


@dataclass(frozen=True, eq=False)
class Comparison:
    """The runs of an experiment, in (ray type, variant) order."""

    scene: str
    accel: Accel
    gpu: GpuConfig
    runs: list = field(default_factory=list)

    def rows(self) -> list:
        return [r.row() for r in self.runs]

    def text(self) -> str:
        """A readable table of every run."""
        out = []
        for r in self.rows():
            out.append([r["rays"], r["variant"], f"{r['count']:,}", f"{r['simd_efficiency']:.1%}",
                        f"{r['lines_per_request']:.2f}", f"{r['l1_hit_rate']:.1%}", f"{r['l2_hit_rate']:.1%}",
                        f"{r['bank_conflict_rate']:.1%}", str(r["waves_per_cu"]), r["bound"],
                        f"{r['mrays_per_s']:.1f}",
                        "ok" if r["embree_unexplained"] == 0 else f"{r['embree_unexplained']} differ"])
        return _table(["rays", "variant", "count", "SIMD eff", "lines/req", "L1 hit", "L2 hit", "LDS confl",
                       "waves/CU", "bound", "Mrays/s", "vs Embree"], out)

    def to_dict(self) -> dict:
        return {"scene": {"name": self.accel.scene.name, "sha256": self.accel.scene.sha256},
                "hardware": self.gpu.name,
                "runs": [dict(r.sim.to_dict(), rays_kind=r.kind, embree=r.check.summary()) for r in self.runs]}


def compare(scene="bumpy", *, variants=None, kinds=("primary", "ao", "bounce1"), resolution=(128, 96),
            order: str = "tile8", seed: int = 0, ao_samples: int = 1, stack_entries: int = 64,
            leaf_size: int = 1, gpu: GpuConfig = FURY_X, calibration: Calibration | None = None,
            chunk_lanes: int = 1 << 18, progress=None) -> Comparison:
    """Trace and simulate every variant on every ray type of a scene.

    Args:
        scene: a scene name or path (see :func:`simt_raycast.catalogue.load_scene`) or a Scene.
        variants: variant names (default: all).
        kinds: ray types, from primary, ao, bounce1, bounce2, bounce3.
        resolution: primary ray resolution (width, height).
        order, seed, ao_samples: how rays are made (see :func:`simt_raycast.rays.make_rays`).
        stack_entries, leaf_size: traversal stack capacity and BVH leaf size.
        gpu, calibration, chunk_lanes: the GPU model.
        progress: called with the number of rays finished after each run.

    Returns:
        A :class:`Comparison`; every hit is checked against Embree (``Run.check``).
    """
    for k in kinds:
        if k not in RAY_KINDS:
            raise ValueError(f"unknown ray type {k!r}; choose from {', '.join(RAY_KINDS)}")
    names = list(VARIANTS) if variants is None else [get_variant(v).name for v in variants]
    sc = load_scene(scene) if isinstance(scene, str) else scene
    accel = build_accel(sc, leaf_size=leaf_size)
    ref = reference_for(sc)
    w, h = resolution
    result = Comparison(scene=sc.name, accel=accel, gpu=gpu)
    for kind in kinds:
        rays = make_rays(sc, kind, w, h, order=order, seed=seed, ao_samples=ao_samples, reference=ref)
        ref_hits = ref.intersect(rays)
        for name in names:
            tr = run(name, accel, rays, stack_entries=stack_entries)
            check = compare_hits(tr.hits, ref_hits, rays, sc.triangles)
            sim = simulate(tr.program, tr.events, gpu, calibration=calibration, chunk_lanes=chunk_lanes)
            # the run keeps its statistics, not its events: a comparison of many variants would
            # otherwise hold every trace at once (cooperative ones have hundreds of events a ray)
            tr = dataclasses.replace(tr, events=None)
            result.runs.append(Run(kind=kind, variant=name, traversal=tr, check=check, sim=sim))
            if progress is not None:
                progress(len(rays))
    return result
