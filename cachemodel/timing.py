"""Timing estimate: cycles per CU from issue, bandwidth and latency; frame time; Mrays/s.

The model (all counts come from the replay and the memory hierarchy; see the
README section "Timing model" for the derivation):

Per compute unit ``c`` (``S`` SIMDs, ``occ`` resident waves, ``W_c`` waves):

* issue:   ``I_c / S`` where ``I_c`` sums, over the CU's wave instructions,
  ``valu_cycles x (1 + valu_ops)`` plus the extra LDS cycles of bank conflicts:
  a wave64 instruction occupies its SIMD16 for 4 cycles and the CU's waves
  spread over its 4 SIMDs.
* L1:      ``lines_c x line_bytes / l1.bytes_per_cycle``: the vector L1 delivers
  one 64-byte line per clock.
* LDS:     ``lds_cycles_c``: one half-wave of LDS accesses per clock, conflicts
  serialised.
* latency: ``k x max(L_c / min(occ, W_c), Lmax_c)`` where ``L_c`` sums each
  wave's dependent chain (its issue cycles plus, per load, the latency of the
  level that served its slowest lane) and ``Lmax_c`` is the longest chain: the
  resident waves hide each other's latency, and a CU is never done before its
  longest wave.

``T_c`` is the largest of the four. Shared by all CUs:

* L2:      ``max over slices(lines) x line_bytes / (l2.bytes_per_cycle / slices)``,
* scalar:  ``max over scalar caches(lines) x line_bytes / scalar.bytes_per_cycle``,
* DRAM:    ``(read + written bytes) / (bandwidth / clock)``.

Frame cycles ``F = max(max_c T_c, L2, scalar, DRAM)``; the term that attains
it *bounds* the run. Frame time ``F / clock``; ``Mrays/s = rays / time / 1e6``.

This max-of-terms estimate is ``--timing bound``: a quick lower bound on
time, with no fitted constant (``k = 1``, the latency of every load fully
exposed only along the longest chain). The default timing is the event
simulation of :mod:`cachemodel.eventsim`; :class:`EventTiming` is its report.

The event model's one fitted constant is ``time_scale``: the measured
kernel's frame time over the simulated one. It multiplies every run's time
alike, so it maps the model's cycles to the measurement's seconds without
reordering any two runs: the ranking of kernels comes from the mechanisms
simulated, never from the fit. It is fitted once, to the one measurement the
project models (:func:`~cachemodel.calibrate.fit_time_scale`), and stored with that provenance in
``calibration.toml``; everything else is cited or flagged as an assumption in
:mod:`cachemodel.hardware`.

Where the gap between model and measurement lies is not known. The other
hypothesis the calibration records is that it is instruction overhead the
trace does not see (loop control, EXEC-mask and ``s_waitcnt`` instructions):
``alternative_overhead_ops`` is the per-wave-instruction overhead that would
close the same gap with ``time_scale = 1`` (:func:`~cachemodel.calibrate.fit_overhead`). It is not
used for the estimate; the sensitivity run (:mod:`cachemodel.sensitivity`)
re-estimates every run under it, so a conclusion that depends on where the
gap lies shows as not robust. ``overhead_ops`` applies an overhead directly,
for a user who wants that model (0 by default).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np

from . import tomlio
from .eventsim import BUSY, C_DRAM_READ_LINES, C_DRAM_WRITE_LINES, C_LOADS, CAUSES, F_END, F_LOAD_LAT, VM_PARTS
from .hardware import GpuConfig
from .memory import MemoryTotals

CU_TERMS = ("issue", "l1_bandwidth", "lds", "latency")


@dataclass(frozen=True)
class Calibration:
    """The event model's fitted constant and where it came from.

    Attributes:
        time_scale: THE FITTED CONSTANT: measured frame time over simulated
            frame time (> 0; 1 = uncalibrated); scales every run alike.
        overhead_ops: VALU operations every wave instruction issues beyond its
            declared ones, applied in the simulation (>= 0; 0 unless a user
            chooses the overhead model, see the module docstring).
        measured_mrays_per_s: the measurement it was fitted to (0: uncalibrated).
        source: what was measured, on what, and where it is reported.
        fitted_on: the simulated run it was fitted with (scene, hash, variant).
        resolution: primary-ray resolution of the fit, ``"WxH"``.
        order: dispatch order of the fit's primary rays (scanline, tile8, morton).
        alternative_overhead_ops: the other hypothesis, fitted to the same
            measurement: the ``overhead_ops`` that closes the gap with
            ``time_scale = 1``; used only by the sensitivity run (0: not fitted).
        overhead_simd_share: ASSUMPTION, not fitted: the share of the overhead
            operations that are VALU instructions, which keep the SIMD from
            other waves; the rest (SALU, branches, ``s_waitcnt``) take only the
            wave's own issue turns (a GCN wave issues at most one instruction
            a 4-cycle turn, of any type). 0.5 is a neutral guess between a
            kernel whose extra instructions are all scalar and one whose are
            all vector; the sensitivity run varies it.
    """

    time_scale: float = 1.0
    overhead_ops: float = 0.0
    measured_mrays_per_s: float = 0.0
    source: str = "uncalibrated"
    fitted_on: str = ""
    resolution: str = ""
    order: str = ""
    alternative_overhead_ops: float = 0.0
    overhead_simd_share: float = 0.5

    def __post_init__(self):
        for name in ("overhead_ops", "alternative_overhead_ops"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"Calibration.{name} must be a finite number >= 0, got {v!r}")
        ts = self.time_scale
        if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not np.isfinite(ts) or ts <= 0:
            raise ValueError(f"Calibration.time_scale must be a finite number > 0, got {ts!r}")
        sh = self.overhead_simd_share
        if isinstance(sh, bool) or not isinstance(sh, (int, float)) or not 0 <= sh <= 1:
            raise ValueError(f"Calibration.overhead_simd_share must be a number in 0..1, got {sh!r}")
        m = self.measured_mrays_per_s
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not np.isfinite(m) or m < 0:
            raise ValueError(f"Calibration.measured_mrays_per_s must be a finite number >= 0, got {m!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path, comments: Mapping[str, str] | None = None) -> Path:
        """Write every field to a TOML file, atomically, that :func:`load_calibration` reads back equal.

        Args:
            path: the file to write.
            comments: key -> comment written above it (``""``: the top of the
                file), e.g. how the constant was fitted.

        Returns:
            ``path``.
        """
        d = self.to_dict()
        # the fitted constant and its provenance first, in the order `simt-raycast calibrate` has
        # always written them; overhead_ops, a user's choice that is never fitted, last
        d["overhead_ops"] = d.pop("overhead_ops")
        return tomlio.write(path, d, comments)


def load_calibration(path=None) -> Calibration:
    """Read and check a calibration TOML file (keys: the :class:`Calibration` fields); default: the shipped one.

    Every key is optional (a missing one takes the field's default); the file
    is refused as a whole, before anything is simulated with it, if any key is
    wrong.

    Raises:
        ValueError: naming the file and what is wrong with it: unreadable, a
            directory, not UTF-8, not TOML, a calibration of the old bound model
            (``latency_scale``), an unknown key, a key of the wrong type (a
            number that is not finite, a string that is not one), or a value
            out of its range (named by :class:`Calibration`).
    """
    where = resources.files("cachemodel").joinpath("calibration.toml") if path is None else Path(path)
    name = f"calibration file {where}"
    try:
        text = where.read_bytes().decode("utf-8")
    except IsADirectoryError:
        raise ValueError(f"{name}: is a directory, not a TOML file") from None
    except OSError as exc:
        raise ValueError(f"{name}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{name}: not UTF-8 text") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{name}: invalid TOML: {exc}") from None
    if "latency_scale" in d:
        raise ValueError(f"{name} fits the old max-of-terms model (latency_scale); run `simt-raycast calibrate` "
                         "again for the event model")
    known = [f.name for f in fields(Calibration)]
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise ValueError(f"{name}: unknown keys {', '.join(unknown)}; a calibration has {', '.join(known)} "
                         "(see 'simt-raycast calibrate')")
    for f in fields(Calibration):
        if f.name not in d:
            continue
        v = d[f.name]
        if isinstance(f.default, str):
            if not isinstance(v, str):
                raise ValueError(f"{name}: key {f.name!r} must be a string, got {v!r}")
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{name}: key {f.name!r} must be a number, got {v!r}")
        elif not math.isfinite(v):
            raise ValueError(f"{name}: key {f.name!r} must be finite, got {v!r}")
    try:
        return Calibration(**d)
    except ValueError as exc:  # a value out of its range: the message names the field
        raise ValueError(f"{name}: {exc}") from None


@dataclass(frozen=True)
class TimingEstimate:
    """The estimate of one run.

    Attributes:
        terms: cycles of each term; CU terms at the slowest CU.
        bound: the term that sets the frame time.
        frame_cycles: cycles of the whole dispatch.
        frame_seconds: its duration at the GPU clock.
        mrays_per_s: rays per second / 1e6.
        slowest_cu: the CU whose time is largest.
        cu_cycles: (cus,) each CU's time T_c.
        latency_scale: the constant used.
    """

    terms: dict
    bound: str
    frame_cycles: float
    frame_seconds: float
    mrays_per_s: float
    slowest_cu: int
    cu_cycles: np.ndarray
    latency_scale: float

    def to_dict(self) -> dict:
        return {"terms_cycles": {k: float(v) for k, v in self.terms.items()}, "bound": self.bound,
                "frame_cycles": float(self.frame_cycles), "frame_ms": self.frame_seconds * 1e3,
                "mrays_per_s": self.mrays_per_s, "slowest_cu": self.slowest_cu,
                "latency_scale": self.latency_scale}


def estimate(gpu: GpuConfig, totals: MemoryTotals, occupancy: int, n_rays: int,
             latency_scale: float = 1.0) -> TimingEstimate:
    """The max-of-terms estimate of a simulated run (equations in the module docstring).

    ``latency_scale`` is ``k``; the default 1 makes the estimate a lower bound on time.
    """
    k = float(latency_scale)
    if not np.isfinite(k) or k <= 0:
        raise ValueError(f"latency_scale must be a positive number, got {latency_scale!r}")
    cu = totals.cu
    resident = np.maximum(np.minimum(occupancy, cu.waves), 1)
    per_cu = {
        "issue": cu.issue_cycles / gpu.simds_per_cu,
        "l1_bandwidth": cu.l1_lines * gpu.l1.line_bytes / gpu.l1.bytes_per_cycle,
        "lds": cu.lds_cycles.astype(np.float64),
        "latency": k * np.maximum(cu.latency_cycles / resident, cu.max_wave_latency),
    }
    cu_cycles = np.max(np.stack([per_cu[t] for t in CU_TERMS]), axis=0)
    slowest = int(np.argmax(cu_cycles))
    slice_bw = gpu.l2.bytes_per_cycle / gpu.l2.slices
    dram_bytes_per_cycle = gpu.dram.bandwidth_bytes_per_s / gpu.clock_hz
    terms = {t: float(per_cu[t][slowest]) for t in CU_TERMS}
    terms["l2_bandwidth"] = float(totals.l2_slice_lines.max(initial=0) * gpu.l2.line_bytes / slice_bw)
    terms["scalar_bandwidth"] = float(totals.scalar_cache_lines.max(initial=0) * gpu.scalar.line_bytes
                                      / gpu.scalar.bytes_per_cycle)
    terms["dram_bandwidth"] = float((totals.dram_read_bytes + totals.dram_write_bytes) / dram_bytes_per_cycle)
    bound = max(terms, key=terms.get)
    frame = terms[bound]
    seconds = frame / gpu.clock_hz
    mrays = n_rays / seconds / 1e6 if seconds > 0 else float("nan")  # no time only without rays: no rate
    return TimingEstimate(terms=terms, bound=bound, frame_cycles=frame, frame_seconds=seconds, mrays_per_s=mrays,
                          slowest_cu=slowest, cu_cycles=cu_cycles, latency_scale=k)


#: Utilisation at or above which a resource is named as what bounds a run; below it the
#: run is latency-bound (a reporting convention, not a model constant).
BOUND_UTILIZATION = 0.7

#: Resources whose utilisation the event model reports: per-CU ones at the busiest CU.
RESOURCES = BUSY + ("l2_slice", "dram")


@dataclass(frozen=True)
class EventTiming:
    """What the event simulation measured about time: a profiler's view of one run.

    Attributes:
        frame_cycles: cycles from the first dispatch until the last wave ended.
        frame_seconds: their duration at the GPU clock.
        mrays_per_s: rays per second / 1e6.
        bound: the resource that bounds the run (its utilisation is at least
            :data:`BOUND_UTILIZATION`), or ``"latency (<cause>)"`` naming what
            the waves spend most of their residency on (e.g. ``"latency
            (vmcnt)"``, ``"latency (wave issue)"``: a wave's own instruction
            stream, one instruction a 4-cycle turn, with too few waves to
            fill the SIMDs).
        causes: wave-cycles by cause (wave residency split into issue, SIMD
            contention, waiting on vmcnt, on lgkmcnt, TA queue, LDS queue,
            scalar queue, barrier), summed over waves.
        vmcnt_parts: the vmcnt wait split by where the awaited loads spent
            their time (TA, L1 queue, L1, miss queue, L2 queue, L2, DRAM queue,
            DRAM, waiting for earlier accesses in vmcnt order).
        utilization: resource -> busy fraction of the frame (busiest instance).
        utilization_mean: resource -> busy fraction averaged over instances.
        dispatch_tail_cycles: frame cycles minus the mean CU's last busy cycle.
        empty_slot_fraction: fraction of wave-slot cycles with no wave resident.
        waves_over_time: achieved waves per CU in :data:`TIME_BINS` equal bins of the frame.
        mean_load_latency: cycles from a vector load's issue to its data, on average.
        overhead_ops: the per-instruction overhead simulated (0 unless chosen).
        time_scale: the fitted constant: ``frame_seconds`` is ``frame_cycles``
            (simulated) times it, at the GPU clock.
    """

    frame_cycles: float
    frame_seconds: float
    mrays_per_s: float
    bound: str
    causes: dict
    vmcnt_parts: dict
    utilization: dict
    utilization_mean: dict
    dispatch_tail_cycles: float
    empty_slot_fraction: float
    waves_over_time: np.ndarray
    mean_load_latency: float
    overhead_ops: float
    time_scale: float = 1.0

    def to_dict(self) -> dict:
        return {"model": "event", "frame_cycles": float(self.frame_cycles), "frame_ms": self.frame_seconds * 1e3,
                "mrays_per_s": self.mrays_per_s, "bound": self.bound,
                "causes_wave_cycles": {k: float(v) for k, v in self.causes.items()},
                "vmcnt_wait_parts": {k: float(v) for k, v in self.vmcnt_parts.items()},
                "utilization": {k: float(v) for k, v in self.utilization.items()},
                "utilization_mean": {k: float(v) for k, v in self.utilization_mean.items()},
                "dispatch_tail_cycles": float(self.dispatch_tail_cycles),
                "empty_slot_fraction": float(self.empty_slot_fraction),
                "waves_per_cu_over_time": [float(x) for x in self.waves_over_time],
                "mean_load_latency": float(self.mean_load_latency), "overhead_ops": self.overhead_ops,
                "time_scale": self.time_scale}

    def report_lines(self, clock_hz: float) -> list:
        """The timing part of a text report."""
        total = sum(self.causes.values()) or 1.0
        out = ["cycles by cause (share of wave residency)"]
        out += [f"  {k:<16} {v / total:6.1%}" for k, v in self.causes.items()]
        vm = sum(self.vmcnt_parts.values())
        if vm > 0:
            out.append("vmcnt wait by where the awaited loads were")
            out += [f"  {k:<16} {v / total:6.1%}" for k, v in self.vmcnt_parts.items()]
        out.append("utilisation      " + "  ".join(f"{k} {self.utilization[k]:.0%} (mean "
                                                  f"{self.utilization_mean[k]:.0%})" for k in RESOURCES))
        out.append(f"dispatch tail    {self.dispatch_tail_cycles:,.0f} cycles; empty wave slots "
                   f"{self.empty_slot_fraction:.1%}; mean vector-load latency {self.mean_load_latency:,.0f} cycles")
        out.append("waves per CU     " + " ".join(f"{x:.1f}" for x in self.waves_over_time))
        out.append(f"frame            {self.frame_cycles:,.0f} simulated cycles x time scale {self.time_scale:.4g} "
                   f"(fitted) = {self.frame_seconds * 1e3:.3f} ms at {clock_hz / 1e6:.0f} MHz: "
                   f"{self.mrays_per_s:.1f} Mrays/s, bound: {self.bound}"
                   + (f" (overhead_ops {self.overhead_ops:.3g})" if self.overhead_ops else ""))
        return out


#: How a latency-bound run names the cause its waves spend most time on.
_LATENCY_NAMES = {"issue": "wave issue", "simd_contention": "SIMD contention", "vmcnt_wait": "vmcnt",
                  "lgkmcnt_wait": "lgkmcnt", "ta_queue": "TA queue", "lds_queue": "LDS queue",
                  "scalar_queue": "scalar queue", "barrier": "barrier"}

#: Bins of the achieved-occupancy time series.
TIME_BINS = 16


def event_timing(gpu: GpuConfig, sim, n_rays: int, occupancy: int, records: dict,
                 time_scale: float = 1.0) -> EventTiming:
    """Build the :class:`EventTiming` of a finished :class:`~cachemodel.eventsim.EventSimulator`."""
    frame = float(sim.fac[F_END])
    seconds = frame * time_scale / gpu.clock_hz
    mrays = n_rays / seconds / 1e6 if seconds > 0 else float("nan")  # no time only without rays: no rate
    cus = gpu.cus
    f = frame if frame > 0 else 1.0
    per_cu = sim.busy_by_resource()
    per_cu["simd"] = per_cu["simd"] / gpu.simds_per_cu  # a CU's SIMDs summed: the mean SIMD
    per_cu["salu"] = per_cu["salu"] / gpu.simds_per_cu
    util = {k: float(v.max(initial=0) / f) for k, v in per_cu.items()}
    mean = {k: float(v.mean() / f) for k, v in per_cu.items()}
    sl = sim.slice_lines * sim.slice_service
    util["l2_slice"] = float(sl.max(initial=0) / f)
    mean["l2_slice"] = float(sl.mean() / f)
    dr = (sim.cnt[C_DRAM_READ_LINES] + sim.cnt[C_DRAM_WRITE_LINES]) * sim.dram_service / f
    util["dram"] = mean["dram"] = float(dr)
    top = max(util, key=util.get)
    causes = {k: float(v) for k, v in zip(CAUSES, sim.acc)}
    if util[top] >= BOUND_UTILIZATION:
        bound = top
    else:
        # no resource is saturated: the waves' own chains bound the run; name what they spend most on
        worst = max(causes, key=causes.get) if any(causes.values()) else "issue"
        bound = f"latency ({_LATENCY_NAMES.get(worst, worst)})"
    start, end = records["start"], records["end"]
    resid = float((end - start).sum())
    slots = cus * occupancy * frame
    edges = np.linspace(0.0, frame, TIME_BINS + 1)
    if frame > 0 and len(start):
        lo = np.clip(start[:, None], edges[None, :-1], edges[None, 1:])
        hi = np.clip(end[:, None], edges[None, :-1], edges[None, 1:])
        waves_t = (hi - lo).sum(axis=0) / (np.diff(edges) * cus)
    else:
        waves_t = np.zeros(TIME_BINS)
    loads = int(sim.cnt[C_LOADS])
    return EventTiming(
        frame_cycles=frame, frame_seconds=seconds, mrays_per_s=mrays, bound=bound,
        causes=causes,
        vmcnt_parts={k: float(v) for k, v in zip(VM_PARTS, sim.vmc)},
        utilization=util, utilization_mean=mean,
        dispatch_tail_cycles=float(frame - sim.cu_last.mean()) if frame > 0 else 0.0,
        empty_slot_fraction=float(1 - resid / slots) if slots > 0 else 0.0,
        waves_over_time=waves_t, mean_load_latency=float(sim.fac[F_LOAD_LAT] / loads) if loads else 0.0,
        overhead_ops=sim.overhead_ops, time_scale=float(time_scale))
