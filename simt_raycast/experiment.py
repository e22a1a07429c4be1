"""Experiments: trace variants over ray types of a scene and simulate each on a GPU model.

This is what the ``simt-raycast run`` command and the notebooks call::

    from simt_raycast.experiment import compare
    table = compare("bumpy", kinds=("primary", "ao", "bounce1"), resolution=(128, 96))
    print(table.text())

Each (ray type, variant) is an independent cell (:mod:`simt_raycast.cells`), and
the cells run concurrently on worker processes, one a core by default, with the
numbers of a serial run. Everything streams: each variant traces its ray set one slice of whole
dispatch rounds at a time (:func:`simt_raycast.pipeline.stream_run`), each
slice's events go straight into a :class:`cachemodel.simulate.Simulator` and
its hits are checked against Embree, and the events are dropped. Peak memory
is thus the events of one slice plus a few tens of bytes per ray (the ray set,
Embree's hits and, unless ``keep_per_ray=False``, each run's hits and
counters), never the trace of a whole run; :func:`memory_estimate` gives the
figure and :func:`compare` refuses a request the machine cannot hold.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from cachemodel.hardware import FURY_X, GpuConfig, as_gpu
from cachemodel.host import machine_memory_bytes
from cachemodel.report import format_table
from cachemodel.simulate import (TIMING_MODELS, SimulationResult, Simulator, as_calibration, check_count,
                                 check_progress, check_state_memory, state_bytes)
from cachemodel.timing import Calibration

from .accel import Accel, build_accel
from .catalogue import as_scene, check_scene_arg
from .cellrun import Run, run_one
from .footprint import BASE_BYTES, BYTES_PER_KEPT_RAY, BYTES_PER_RAY, BYTES_PER_SLICE_LANE, cell_peak_bytes
from .pipeline import DEFAULT_CHUNK_LANES, HitCheckSink, SimulatorSink, head_of, stream_run
from .rays import DEFAULT_ORDER, DEFAULT_RESOLUTION, ORDERS, RAY_KINDS, make_rays, parse_resolution
from .rayset import check_seed
from .reference import reference_for, reference_hits
from .variants import VARIANTS, get_variant, param_grid, split_params

#: Ray types of :func:`compare` and ``simt-raycast run`` unless asked otherwise.
DEFAULT_KINDS = ("primary", "ao", "bounce1")

#: The primary ray resolution of ``simt-raycast run`` and ``table`` on a real (catalogued or file) scene:
#: 512 x 384 = 196,608 rays, 3,072 waves of 64, so 3 waves a wave slot of the Fury X model at the
#: single-ray kernels' 16 waves a CU (64 CUs x 4 SIMDs x 4 waves: 51 to 60 VGPRs leave 4 waves a SIMD of
#: its 256 VGPRs a lane, AMD OpenCL Optimization Guide sec. 2.9 and Table 2.4; kernels/resources.toml),
#: 4 a slot at the cooperative kernels' 12; bounce rays are the primary rays that hit, a little fewer.
#: The built-in procedural scenes keep :data:`simt_raycast.rays.DEFAULT_RESOLUTION` (fast, and warned of).
REAL_SCENE_RESOLUTION = (512, 384)
#: A dispatch with fewer waves than this many per resident wave slot (CUs x waves a CU) underfills the GPU
#: model: each slot then runs one or two waves, so the run's time is that of its slowest waves with slots
#: idle as they end, not the throughput of a full GPU (the occupancy the kernels were built for).
UNDERFILL_WAVES_PER_SLOT = 2


def default_resolution(scene) -> tuple:
    """The primary ray resolution of ``run`` and ``table`` for ``scene`` (a name, path or Scene).

    :data:`REAL_SCENE_RESOLUTION` for a catalogued or file scene, the fast
    :data:`~simt_raycast.rays.DEFAULT_RESOLUTION` for a built-in procedural one.
    """
    from .procedural import BUILTIN_SCENES

    if isinstance(scene, str):
        builtin = scene in BUILTIN_SCENES
    else:
        builtin = str(getattr(scene, "source", "")).startswith("builtin:")
    return tuple(DEFAULT_RESOLUTION) if builtin else REAL_SCENE_RESOLUTION


def dispatch_fill(sim: SimulationResult) -> dict:
    """How well a simulated dispatch fills its GPU model: waves against resident wave slots.

    Returns:
        ``waves`` (the dispatch's, of the model's wave size), ``resident_wave_slots``
        (CUs x the kernel's waves a CU), ``waves_per_slot`` and ``underfilled`` (fewer
        than :data:`UNDERFILL_WAVES_PER_SLOT` waves a slot).
    """
    waves = -(-int(sim.n_lanes) // int(sim.gpu.wave_size))
    slots = int(sim.gpu.cus) * int(sim.occupancy)
    return {"waves": waves, "resident_wave_slots": slots, "waves_per_slot": waves / max(slots, 1),
            "underfilled": waves < UNDERFILL_WAVES_PER_SLOT * slots}


def underfill_warning(labelled, hardware: str) -> str | None:
    """One line naming the underfilled dispatches among ``labelled`` (``(label, dispatch_fill)`` pairs), or None."""
    labelled = list(labelled)
    bad = [(lab, f) for lab, f in labelled if f["underfilled"]]
    if not bad:
        return None
    lab, f = min(bad, key=lambda x: x[1]["waves_per_slot"])
    return (f"{len(bad)} of {len(labelled)} dispatches underfill the {hardware} model, below "
            f"{UNDERFILL_WAVES_PER_SLOT} waves a resident wave slot (fewest: {lab}, {f['waves']:,} waves for "
            f"{f['resident_wave_slots']:,} slots): their rates are those of a partly idle GPU; use a higher "
            "--resolution")

@dataclass(frozen=True, eq=False)
class Comparison:
    """The runs of an experiment, in (ray type, variant) order."""

    scene: str
    accel: Accel
    gpu: GpuConfig
    runs: list = field(default_factory=list)
    resolution: tuple = ()  #: primary ray resolution (width, height) the runs were traced at

    def rows(self) -> list:
        return [r.row() for r in self.runs]

    def text(self) -> str:
        """A readable table of every run; a ray type without rays gets dashes and a note below the table."""
        return rows_text(self.rows(), self.accel.scene)

    def underfill_warning(self) -> str | None:
        """One line naming the runs whose dispatch underfills the GPU model (:func:`dispatch_fill`), or None."""
        return underfill_warning(((f"{r.variant} {r.kind}", dispatch_fill(r.sim)) for r in self.runs), self.gpu.name)

    def to_dict(self) -> dict:
        out = {"scene": {"name": self.accel.scene.name, "sha256": self.accel.scene.sha256},
               "hardware": self.gpu.name, "resolution": list(self.resolution),
               "runs": [dict(r.sim.to_dict(), rays_kind=r.kind, setting=r.setting, embree=r.check.summary(),
                             dispatch=dispatch_fill(r.sim)) for r in self.runs]}
        warning = self.underfill_warning()
        if warning:
            out["warnings"] = [warning]
        return out


def rows_text(rows, scene) -> str:
    """The table of ``simt-raycast run``: one line a run (:meth:`Run.row`, or a cell record's ``row``), then a
    note for each ray type of ``scene`` without rays."""
    out = []
    for r in rows:
        label = f"{r['variant']} {r['setting']}" if r["setting"] else r["variant"]
        if not r["count"]:
            out.append([r["rays"], label, "0", "-", "-", "-", "-", "-", "-",
                        f"{r['waves_per_cu']} ({r['occupancy_set_by']})", "no rays", "-", "-"])
            continue
        out.append([r["rays"], label, f"{r['count']:,}", _pct(r["simd_efficiency"]),
                    _pct(r["uniform_instruction_share"]), _fixed(r["lines_per_request"], 2),
                    _pct(r["l1_hit_rate"]), _pct(r["l2_hit_rate"]), _pct(r["bank_conflict_rate"]),
                    f"{r['waves_per_cu']} ({r['occupancy_set_by']})", r["bound"], _fixed(r["mrays_per_s"], 1),
                    "ok" if r["embree_unexplained"] == 0 else f"{r['embree_unexplained']} differ"])
    # SIMD efficiency of the lane instructions, and beside it the share of the wave-uniform ones
    table = format_table(["rays", "variant", "count", "SIMD eff", "uniform", "lines/req", "L1 hit", "L2 hit",
                          "LDS confl", "waves/CU (set by)", "bound", "Mrays/s", "vs Embree"], out)
    empty = list(dict.fromkeys(r["rays"] for r in rows if not r["count"]))
    return "\n".join([table] + [no_rays_note(k, scene) for k in empty])


def no_rays_note(kind: str, scene) -> str:
    """Why a ray type of ``scene`` has no rays, as a note under a table: the generation it continues missed.

    AO and first-bounce rays start where primary rays hit, bounce K where bounce K-1 hit; a primary set
    always has a ray per pixel.
    """
    if kind.startswith("bounce") and kind != "bounce1":
        source = f"bounce{int(kind[len('bounce'):]) - 1}"
    else:
        source = "primary"
    why = f"no {source} ray hit the scene"
    n_deg, n = scene.n_degenerate, scene.n_triangles
    if n_deg == n:
        why += f" (all {n:,} of its triangles are degenerate: zero area, nothing to hit)"
    return f"{kind}: no rays: {why}, so there is no rate"


def _pct(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.1%}"


def _fixed(x, digits: int) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def memory_estimate(n_pixels: int, kinds=DEFAULT_KINDS, *, ao_samples: int = 1, n_runs: int = 1,
                    keep_per_ray: bool = True, slice_lanes: int = DEFAULT_CHUNK_LANES, gpu: GpuConfig | None = None
                    ) -> int:
    """An upper estimate of the peak resident bytes of :func:`compare`.

    Args:
        n_pixels: primary rays (width x height).
        kinds: the ray types traced.
        ao_samples: AO rays per primary hit.
        n_runs: runs (variants x ray types) whose per-ray results are kept.
        keep_per_ray: whether they are kept.
        slice_lanes: lanes traced and simulated at once.
        gpu: the hardware simulated, whose simulator state is added (default: none added).

    Returns:
        Bytes: a fixed base, the largest ray set at ``BYTES_PER_RAY`` a ray
        (every ray set holds at most one ray per pixel, AO sets ``ao_samples``),
        the kept runs, one slice of events and the simulator's hardware state.
    """
    largest = int(n_pixels) * (int(ao_samples) if "ao" in kinds else 1)
    kept = BYTES_PER_KEPT_RAY * int(n_pixels) * max(int(ao_samples), 1) * n_runs if keep_per_ray else 0
    slice_lanes = min(int(slice_lanes), largest)
    state = 0 if gpu is None else sum(b for b, _ in state_bytes(gpu).values())
    return BASE_BYTES + BYTES_PER_RAY * largest + kept + BYTES_PER_SLICE_LANE * slice_lanes + state


def check_memory(width: int, height: int, kinds=DEFAULT_KINDS, *, ao_samples: int = 1, n_variants: int = 1,
                 keep_per_ray: bool = True, slice_lanes: int = DEFAULT_CHUNK_LANES, gpu: GpuConfig | None = None
                 ) -> int:
    """Refuse, before any work, a :func:`compare` whose memory estimate exceeds the machine's.

    ``gpu``, when given, is first checked alone (:func:`cachemodel.simulate.check_state_memory`: a hardware
    description too large to simulate is named as such), then its state is part of the estimate.

    Returns:
        The estimate in bytes (see :func:`memory_estimate`).

    Raises:
        ValueError: with both figures.
    """
    if gpu is not None:
        check_state_memory(gpu)
    need = memory_estimate(width * height, kinds, ao_samples=ao_samples, n_runs=n_variants * len(kinds),
                           keep_per_ray=keep_per_ray, slice_lanes=slice_lanes, gpu=gpu)
    have = machine_memory_bytes()
    if need > have:
        raise ValueError(f"{width}x{height} rays ({', '.join(kinds)}, {ao_samples} AO samples, {n_variants} "
                         f"variants) would need about {need / 2**30:.1f} GiB, more than this machine's "
                         f"{have / 2**30:.1f} GiB; use a lower resolution or fewer AO samples"
                         + (", or keep_per_ray=False" if keep_per_ray else ""))
    return need


@dataclass(frozen=True, eq=False)
class Plan:
    """The cells of a comparison, checked and ready to run (see :func:`plan_cells`).

    Attributes:
        scene: the Scene.
        accel: its tree (built to check every parameter against it).
        cells: one :class:`~simt_raycast.cells.CellSpec` per (ray type, variant and setting), in that order.
        resolution: primary ray resolution (width, height).
        gpu: the hardware simulated.
    """

    scene: object
    accel: Accel
    cells: list
    resolution: tuple
    gpu: GpuConfig


def plan_cells(scene="bumpy", *, variants=None, kinds=DEFAULT_KINDS, resolution=None,
               order: str = DEFAULT_ORDER, seed: int = 0, ao_samples: int = 1, leaf_size: int = 1,
               gpu: GpuConfig = FURY_X, calibration: Calibration | None = None, timing: str = "event",
               chunk_lanes: int = DEFAULT_CHUNK_LANES, keep_per_ray: bool = True, machine_memory: bool = True,
               **params) -> Plan:
    """Check the arguments of :func:`compare` and lay out its cells, before any work.

    Takes the arguments of :func:`compare` that say what is computed and raises as it does;
    ``machine_memory=False`` skips the check against this machine's memory (cells that run on
    other machines). A scene given by name or path stays so in the cells (with the path made
    absolute), so that a worker elsewhere can load it; a Scene is carried as it is.
    """
    from .cells import CellSpec

    # every argument is checked here, before the scene is loaded: a mistake costs no work
    check_scene_arg(scene)
    kinds = check_kinds(kinds)
    chunk_lanes = check_count(chunk_lanes, "chunk_lanes")
    if not isinstance(keep_per_ray, (bool, np.bool_)):
        raise TypeError(f"keep_per_ray must be True or False, got {keep_per_ray!r}")
    if timing not in TIMING_MODELS:
        raise ValueError(f"unknown timing model {timing!r}; choose from {', '.join(TIMING_MODELS)}")
    gpu = as_gpu(gpu)
    calibration = as_calibration(calibration)
    names = check_variant_names(variants)
    shares = split_params(names, params)
    # one row a variant and setting: list-valued parameters are axes (param_grid)
    rows = [(n, p, label) for n in names for p, label in param_grid(n, shares[n])]
    w, h = as_resolution(default_resolution(scene) if resolution is None else resolution)
    check_ray_settings(order, seed, ao_samples, leaf_size)
    if machine_memory:
        check_memory(w, h, kinds, ao_samples=ao_samples, n_variants=len(rows), keep_per_ray=keep_per_ray,
                     slice_lanes=chunk_lanes, gpu=gpu)
    sc = as_scene(scene)
    accel = build_accel(sc, leaf_size=leaf_size)
    for n, p, _ in rows:  # every parameter checked against the tree before any work
        head_of(n, accel, 0, **p)
    source = sc
    if isinstance(scene, (str, os.PathLike)):
        source = os.path.abspath(scene) if os.path.exists(scene) else str(scene)
    peaks = {}
    for name, p, label in rows:  # what a worker running each row's cells peaks at, by ray type
        prog = head_of(name, accel, 0, **p).program
        occ = gpu.occupancy(prog.vgprs_per_lane, prog.lds_bytes_per_wave * prog.waves_per_workgroup,
                            prog.waves_per_workgroup, prog.sgprs_per_wave)
        for kind in kinds:
            rays = int(w) * int(h) * (int(ao_samples) if kind == "ao" else 1)
            peaks[(name, label, kind)] = cell_peak_bytes(get_variant(name).family.name, gpu.cus * max(occ, 1), rays)
    cells = [CellSpec(scene=source, scene_sha256=sc.sha256, kind=kind, variant=name, params=dict(p),
                      resolution=(int(w), int(h)), order=order, seed=int(seed), ao_samples=int(ao_samples),
                      leaf_size=int(leaf_size), gpu=gpu, calibration=calibration, timing=timing,
                      chunk_lanes=chunk_lanes, keep_per_ray=bool(keep_per_ray), setting=label,
                      memory=peaks[(name, label, kind)])
             for kind in kinds for name, p, label in rows]
    return Plan(scene=sc, accel=accel, cells=cells, resolution=(int(w), int(h)), gpu=gpu)


def compare(scene="bumpy", *, variants=None, kinds=DEFAULT_KINDS, resolution=None,
            order: str = DEFAULT_ORDER, seed: int = 0, ao_samples: int = 1, leaf_size: int = 1,
            gpu: GpuConfig = FURY_X, calibration: Calibration | None = None, timing: str = "event",
            chunk_lanes: int = DEFAULT_CHUNK_LANES, keep_per_ray: bool = True, progress=None, on_run=None,
            on_ray_set=None, workers: int | None = None, memory: int | None = None, **params) -> Comparison:
    """Trace and simulate every variant on every ray type of a scene, streaming.

    Each (ray type, variant and setting) is a cell (:mod:`simt_raycast.cells`): the cells run
    concurrently on worker processes, one a core by default, and give exactly (bit for bit)
    the numbers of a serial run (``workers=1``).

    Args:
        scene: a scene name or path (see :func:`simt_raycast.catalogue.load_scene`) or a Scene.
        variants: variant names or measurement names, or one as a string (default: all).
        kinds: ray types, from primary, ao, bounce1, bounce2, bounce3 (or one, as a string).
        resolution: primary ray resolution (width, height), or ``"WxH"``; None: the scene's
            :func:`default_resolution` (512x384 for a real scene, 256x192 for a built-in one).
        order, seed, ao_samples: how rays are made (see :func:`simt_raycast.rays.make_rays`).
        leaf_size: BVH leaf size.
        gpu, calibration, timing: the GPU model: a GpuConfig or a preset name (``"fury-x"``) or
            hardware TOML file; a Calibration or a calibration file (default: the shipped fit);
            ``"event"`` or ``"bound"``.
        chunk_lanes: lanes traced and simulated at once (rounded to whole
            dispatch rounds): the bound on event memory.
        keep_per_ray: keep each run's hits and per-ray counters in ``Run.traversal``
            (24 bytes a ray a run); False keeps only the statistics.
        progress: called with the number of rays finished after each slice (of any cell).
        on_run: called with each :class:`Run` as soon as it is finished (e.g. to count runs), in
            the order the runs finish.
        on_ray_set: called with ``(kind, n_rays)`` when a ray type's set is first made, before any
            variant traces it (a progress display corrects its total with it: AO and bounce
            sets hold fewer rays than pixels where rays miss).
        workers: worker processes (1: serially in this process; default: one a core, as many as
            fit in memory, see :func:`simt_raycast.cells.plan_workers`; a comparison too small
            to gain from them runs serially).
        memory: the bytes this process and its workers may use together (default 2 GiB, at most
            the machine's; see :func:`simt_raycast.cells.memory_budget`): cells whose estimates
            would exceed it together do not run at the same time.
        params: the variants' parameters (``stack_entries``, ``treelet_nodes``, ...; see
            ``simt-raycast run --help``): each goes to the variants that use it. A list of
            values (``workgroup_size=[64, 128]``) runs each variant that uses it once per
            value (per combination for several lists), each run labelled with its
            ``Run.setting`` (see :func:`simt_raycast.variants.param_grid`).

    Returns:
        A :class:`Comparison` of the runs in (ray type, variant) order; every hit is checked
        against Embree (``Run.check``).

    Raises:
        TypeError: a parameter no variant has, or an argument of the wrong type (named).
        ValueError: an unknown ray type or variant, a parameter none of the variants
            uses or a bad value, or a request whose estimated memory
            (:func:`memory_estimate`) exceeds the machine's. Every argument is
            checked before the scene is loaded.
        KeyboardInterrupt: interrupted (the workers are stopped).
    """
    from .cells import Workspace, run_cells

    check_progress(progress)
    for name, f in (("on_run", on_run), ("on_ray_set", on_ray_set)):
        if f is not None and not callable(f):
            raise TypeError(f"{name} must be a callable or None, got {type(f).__name__} {f!r}")
    plan = plan_cells(scene, variants=variants, kinds=kinds, resolution=resolution, order=order, seed=seed,
                      ao_samples=ao_samples, leaf_size=leaf_size, gpu=gpu, calibration=calibration, timing=timing,
                      chunk_lanes=chunk_lanes, keep_per_ray=keep_per_ray, **params)
    runs = run_cells(plan.cells, workers=workers, progress=progress, on_ray_set=on_ray_set, memory=memory,
                     workspace=Workspace(plan.accel, leaf_size),
                     on_result=None if on_run is None else (lambda _i, r: on_run(r)))
    return Comparison(scene=plan.scene.name, accel=plan.accel, gpu=plan.gpu, runs=runs, resolution=plan.resolution)


def configurations(variants) -> list:
    """``(parameter, value)`` of every configuration alternative the sensitivity run tries for ``variants``.

    Each parameter of theirs declares its alternatives (``param(...,
    sensitivity=...)`` in the families: the stack's size and LDS layout, the
    workgroup's size, and whatever a family adds), each tried one at a time
    with the rest at their defaults.
    """
    from .variants import all_param_fields, users_of

    out = []
    for name, f in all_param_fields().items():
        if users_of(name, variants):
            out += [(name, v) for v in f.metadata.get("sensitivity", ())]
    return out


def sensitivity_study(scene="bumpy", *, variants=None, kinds=DEFAULT_KINDS, resolution=DEFAULT_RESOLUTION,
                      order: str = DEFAULT_ORDER, seed: int = 0, ao_samples: int = 1, leaf_size: int = 1,
                      gpu: GpuConfig = FURY_X, calibration: Calibration | None = None, timing: str = "event",
                      chunk_lanes: int = DEFAULT_CHUNK_LANES, constants=None, configs=None, progress=None,
                      **params) -> tuple:
    """Which orderings of the variants survive the model's uncertainty and the kernels' configuration.

    Every variant's run of every ray type is traced once at its configuration
    and simulated at the baseline and under every constant's variation
    (:func:`cachemodel.sensitivity.variations`: the uncertain latencies,
    bandwidths, issue rates and pipeline parameters, the compiled instruction
    counts, the overhead hypothesis), each variation a simulator fed by the
    same trace. Each configuration alternative (:func:`configurations`: a
    parameter at another value, one at a time) needs its own traces: the
    variants that use the parameter run again with it; the others keep their
    baseline rate under it. A variant that cannot run in a configuration (its
    stack overflows on this scene, its workgroup does not fit) has no rate
    there and counts for no order.

    Args:
        scene, variants, kinds, resolution, order, seed, ao_samples, leaf_size, gpu, calibration, timing,
            chunk_lanes, params: as :func:`compare` (``params`` fixes a parameter for every run; a
            configuration alternative of a fixed parameter is not tried).
        constants: the constants to vary (default: :func:`cachemodel.sensitivity.default_constants`).
        configs: ``(parameter, value)`` alternatives (default: :func:`configurations`); ``()`` for none.
        progress: called with the number of rays finished after each slice.

    Returns:
        ``(comparison, {ray type: Sensitivity})``: the baseline's :class:`Comparison` and, per ray
        type, a :class:`cachemodel.sensitivity.Sensitivity` of the variants (labels: their names).
    """
    from cachemodel.sensitivity import Sensitivity, constant_value, program_for, vary
    from cachemodel.sensitivity import variations as constant_variations

    from .variants import StackOverflowError

    from cachemodel.timing import load_calibration

    gpu = as_gpu(gpu)
    calibration = as_calibration(calibration) or load_calibration()
    names = check_variant_names(variants)
    if any(isinstance(v, (list, tuple)) for v in params.values()):
        raise ValueError("sensitivity_study: a parameter is given a list of values; its alternatives are the "
                         "configuration variations (configs)")
    shares = split_params(names, params)
    var = constant_variations(calibration, constants)
    configs = [c for c in (configurations(names) if configs is None else configs) if c[0] not in params]
    w, h = as_resolution(resolution)
    check_memory(w, h, check_kinds(kinds), ao_samples=ao_samples, n_variants=len(names), keep_per_ray=False,
                 slice_lanes=chunk_lanes, gpu=gpu)
    sc = as_scene(scene)
    accel = build_accel(sc, leaf_size=leaf_size)
    for n in names:
        head_of(n, accel, 0, **shares[n])
    ref = reference_for(sc)
    cmp = Comparison(scene=sc.name, accel=accel, gpu=gpu, resolution=(int(w), int(h)))
    out = {}
    for kind in check_kinds(kinds):
        rays = make_rays(sc, kind, w, h, order=order, seed=seed, ao_samples=ao_samples, reference=ref)
        ref_hits = reference_hits(ref, rays, chunk_lanes)
        baseline, varied = {}, {key: {} for key in var}
        for n in names:
            head = head_of(n, accel, len(rays), **shares[n])
            sims = [Simulator(head.program, gpu, calibration=calibration, timing=timing)]
            for c, f in var:
                g, k = vary(gpu, calibration, c, f)
                sims.append(Simulator(program_for(head.program, c, f), g, calibration=k, timing=timing))
            check = HitCheckSink(ref_hits, rays, accel.scene.triangles)
            streamed = stream_run(head.variant, accel, rays, [SimulatorSink(x) for x in sims] + [check],
                                  chunk_lanes=chunk_lanes, keep_per_ray=False, progress=progress, head=head)
            results = [x.result() for x in sims]
            cmp.runs.append(Run(kind=kind, variant=n, traversal=None, check=check.check, sim=results[0],
                                stats=streamed.stats))
            baseline[n] = results[0].timing.mrays_per_s
            for key, r in zip(var, results[1:]):
                varied[key][n] = r.timing.mrays_per_s
        values = {c: constant_value(c, gpu, calibration) for c, _ in var}
        for pname, value in configs:
            key = (pname, str(value))  # a configuration: written "=16", not as a factor
            varied[key] = {}
            users = [n for n in names if pname in {f.name for f in get_variant(n).param_fields()}]
            # the configuration's baseline value: each user's default (or its given one) as it runs,
            # a derived default resolved (the LDS stack's 16 entries, the others' 64)
            own = {n: _resolved(n, shares[n]).get(pname) for n in users}
            values[pname] = "/".join(dict.fromkeys(str(x) for x in own.values()))
            for n in names:
                if n not in users or own[n] == value:
                    varied[key][n] = baseline[n]  # no such configuration, or its own: the baseline
                    continue
                try:
                    one = run_one(n, kind, accel, rays, ref_hits, gpu=gpu, calibration=calibration, timing=timing,
                                  chunk_lanes=chunk_lanes, keep_per_ray=False, progress=progress,
                                  **{**shares[n], pname: value})
                    varied[key][n] = one.sim.timing.mrays_per_s
                except (StackOverflowError, ValueError):
                    varied[key][n] = None  # not a configuration this variant can run on this scene
        out[kind] = Sensitivity(labels=tuple(names), baseline=baseline, varied=varied, values=values)
        del rays, ref_hits
    return cmp, out


def _resolved(name: str, given: dict) -> dict:
    """A variant's parameters as it runs with ``given`` (its family's derived defaults filled in)."""
    v = get_variant(name)
    return v.family.resolved(v, v.make_params(given))


def as_names(names, what: str = "names", one: str = "a name") -> tuple:
    """Names given as one string (``"primary"``) or as a sequence of them, as a tuple.

    Raises:
        TypeError: ``names`` is neither, saying that ``what`` must be ``one`` or a sequence of them.
    """
    if isinstance(names, str):
        return (names,)
    try:
        return tuple(names)
    except TypeError:
        raise TypeError(f"{what} must be {one} or a sequence of them, got {type(names).__name__} {names!r}") from None


def as_resolution(resolution) -> tuple:
    """``(width, height)`` from a pair or a ``"WxH"`` string, checked as ``--resolution`` is (ValueError)."""
    return parse_resolution(resolution)


def check_kinds(kinds) -> tuple:
    """Ray types given as one name or a sequence of them, checked: a non-empty tuple of known names, each once."""
    kinds = as_names(kinds, "kinds", "a ray type")
    if not kinds:
        raise ValueError("kinds names no ray type; choose from " + ", ".join(RAY_KINDS))
    for k in kinds:
        if k not in RAY_KINDS:
            raise ValueError(f"unknown ray type {k!r}; choose from {', '.join(RAY_KINDS)}")
    return tuple(dict.fromkeys(kinds))


def check_variant_names(variants) -> list:
    """Variant names or measurement names (one as a string; None: every variant), as registry names, each once."""
    if variants is None:
        return list(VARIANTS)
    names = list(dict.fromkeys(get_variant(v).name for v in as_names(variants, "variants", "a variant name")))
    if not names:
        raise ValueError("variants names no variant")
    return names


def check_ray_settings(order, seed, ao_samples, leaf_size) -> None:
    """Refuse, before any work, ray and BVH settings that :func:`make_rays` or the BVH build would refuse later."""
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    check_seed(seed)
    for name, v in (("ao_samples", ao_samples), ("leaf_size", leaf_size)):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
