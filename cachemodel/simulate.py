"""Simulate a trace on a GPU: replay, coalescing, LDS, caches, timing; statistics and report.

:func:`simulate` processes the trace in chunks of whole dispatch rounds
(see :mod:`cachemodel.memory`), so memory stays bounded by the chunk size and
a chunked run gives exactly the statistics of a whole one.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomicio import atomic_write
from .coalescer import coalesce
from .hardware import FURY_X, GpuConfig
from .lds import lds_conflicts
from .memory import MemorySystem, MemoryTotals
from .program import MAX_PCS, Program
from .replay import replay
from .timing import Calibration, TimingEstimate, estimate, load_calibration
from .trace import Events, Trace

#: Default lanes per chunk; rounded to whole dispatch rounds (at least one).
DEFAULT_CHUNK_LANES = 1 << 18


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Everything a simulation measured.

    Attributes:
        program: the variant's program.
        gpu: the hardware simulated.
        n_lanes: rays (lanes) dispatched.
        n_events: lane-events replayed.
        occupancy: waves resident per CU.
        wave_instructions: wave instructions issued.
        active_lanes: active lanes summed over them.
        by_pc: pc -> (wave instructions, active lanes).
        depth_lane_events, depth_instructions: (256,) terms of SIMD efficiency per depth.
        loop_iterations: loop bodies run, summed over waves.
        memory: the hierarchy's counts.
        timing: the timing estimate.
        per_wave: one array per statistic, one entry per wave in dispatch order:
            ``instructions``, ``active_lanes``, ``l1_requests``, ``l1_misses``, ``cycles``.
    """

    program: Program
    gpu: GpuConfig
    n_lanes: int
    n_events: int
    occupancy: int
    wave_instructions: int
    active_lanes: int
    by_pc: dict
    depth_lane_events: np.ndarray
    depth_instructions: np.ndarray
    loop_iterations: int
    memory: MemoryTotals
    timing: TimingEstimate
    per_wave: dict = field(default_factory=dict)

    @property
    def simd_efficiency(self) -> float:
        """Active lanes over ``wave_size`` x issued wave instructions."""
        n = self.wave_instructions
        return self.active_lanes / (self.gpu.wave_size * n) if n else float("nan")

    def simd_efficiency_by_pc(self) -> dict:
        """Instruction name -> SIMD efficiency of its wave instructions."""
        return {self.program.instr(pc).name: lanes / (self.gpu.wave_size * n)
                for pc, (n, lanes) in sorted(self.by_pc.items()) if n}

    def simd_efficiency_by_depth(self) -> dict:
        """BVH depth -> SIMD efficiency (see ReplayResult.simd_efficiency_by_depth)."""
        return {int(d): float(self.depth_lane_events[d] / (self.gpu.wave_size * self.depth_instructions[d]))
                for d in np.flatnonzero(self.depth_instructions)}

    @property
    def lines_per_request(self) -> float:
        """Cache lines each memory wave instruction touched, on average (1 = fully coalesced)."""
        m = self.memory
        return m.requests / m.request_instructions if m.request_instructions else float("nan")

    @property
    def bank_conflict_rate(self) -> float:
        """LDS conflict cycles per LDS cycle (0 = conflict-free)."""
        m = self.memory
        return m.lds_conflict_cycles / m.lds_cycles if m.lds_cycles else 0.0

    def to_dict(self) -> dict:
        """JSON-ready statistics with stable keys."""
        m = self.memory

        def level(stats):
            d = stats.to_dict()
            d["hit_rate"] = stats.hit_rate if stats.accesses else None
            return d

        return {
            "variant": self.program.name, "hardware": self.gpu.name, "rays": self.n_lanes,
            "events": self.n_events, "occupancy_waves_per_cu": self.occupancy,
            "wave_instructions": self.wave_instructions,
            "simd_efficiency": _num(self.simd_efficiency),
            "simd_efficiency_by_pc": {k: _num(v) for k, v in self.simd_efficiency_by_pc().items()},
            "simd_efficiency_by_depth": {str(k): _num(v) for k, v in self.simd_efficiency_by_depth().items()},
            "loop_iterations": self.loop_iterations,
            "memory_instructions": m.request_instructions, "requests": m.requests,
            "lines_per_request": _num(self.lines_per_request), "bytes_requested": m.bytes_requested,
            "lds": {"instructions": m.lds_instructions, "cycles": m.lds_cycles,
                    "conflict_cycles": m.lds_conflict_cycles, "bank_conflict_rate": self.bank_conflict_rate},
            "l1": level(m.l1), "scalar": level(m.scalar), "l2": level(m.l2),
            "dram": {"read_bytes": m.dram_read_bytes, "write_bytes": m.dram_write_bytes},
            "timing": self.timing.to_dict(),
            "mrays_per_s": self.timing.mrays_per_s, "bound": self.timing.bound,
        }

    def report(self) -> str:
        """A readable report: SIMD efficiency, coalescing, LDS, caches, DRAM and timing."""
        m, t = self.memory, self.timing
        out = [f"{self.program.name} on {self.gpu.name}: {self.n_lanes:,} rays, {self.n_events:,} lane-events, "
               f"{self.occupancy} waves per CU",
               "",
               f"SIMD efficiency   {self.simd_efficiency:.1%} over {self.wave_instructions:,} wave instructions"]
        out.append(_table(["instruction", "wave instr", "SIMD eff"],
                          [[self.program.instr(pc).name, f"{n:,}", f"{lanes / (self.gpu.wave_size * n):.1%}"]
                           for pc, (n, lanes) in sorted(self.by_pc.items()) if n]))
        depth = self.simd_efficiency_by_depth()
        if depth:
            out.append("by BVH depth      " + "  ".join(f"{d}:{v:.0%}" for d, v in depth.items()))
        out += ["",
                f"coalescing        {m.requests:,} line requests from {m.request_instructions:,} memory "
                f"instructions: {self.lines_per_request:.2f} lines per request"
                if m.request_instructions else "coalescing        no memory instructions",
                f"LDS               {m.lds_instructions:,} instructions, {m.lds_cycles:,} cycles, "
                f"{m.lds_conflict_cycles:,} bank-conflict cycles ({self.bank_conflict_rate:.1%})", ""]
        rows = []
        for name in ("accesses", "hits", "misses", "read_accesses", "write_accesses", "read_misses", "miss_lines",
                     "miss_bytes", "evictions", "writebacks"):
            rows.append([name] + [f"{getattr(s, name):,}" for s in (m.l1, m.scalar, m.l2)])
        rows.append(["hit rate"] + [f"{s.hit_rate:.1%}" if s.accesses else "-" for s in (m.l1, m.scalar, m.l2)])
        out.append(_table(["", "L1 (all CUs)", "scalar", "L2"], rows))
        out += [f"DRAM              {m.dram_read_bytes / 2**20:,.1f} MiB read, {m.dram_write_bytes / 2**20:,.1f} "
                f"MiB written", ""]
        trows = [[name, f"{cyc:,.0f}", "<- bound" if name == t.bound else ""] for name, cyc in t.terms.items()]
        out.append(_table(["timing term", "cycles", ""], trows))
        out.append(f"frame             {t.frame_seconds * 1e3:.3f} ms at {self.gpu.clock_hz / 1e6:.0f} MHz: "
                   f"{t.mrays_per_s:.1f} Mrays/s (latency scale {t.latency_scale:.3g})")
        return "\n".join(out)


class Simulator:
    """A simulation fed chunk by chunk: memory is bounded by the chunk, not by the trace.

    Feed the trace's lanes in dispatch order as consecutive chunks, each
    renumbered from lane 0 (as :meth:`Events.lanes` cuts them); every chunk but
    the last must hold a whole number of :attr:`lanes_per_chunk` lanes (whole
    dispatch rounds). The statistics are exactly those of one :func:`simulate`
    of the whole trace.

    Args:
        program: the variant's declared program.
        gpu: hardware description.
        calibration: the timing constant; default: the shipped calibration.
        seed: seed of random replacement, if configured.

    Raises:
        ValueError: the kernel cannot run on this GPU (no wave fits a CU).
    """

    def __init__(self, program: Program, gpu: GpuConfig = FURY_X, *, calibration: Calibration | None = None,
                 seed: int = 0):
        if gpu.wave_size > 64:
            raise ValueError(f"wave size {gpu.wave_size} exceeds the replay's 64-lane masks")
        occ = gpu.occupancy(program.vgprs_per_lane, program.lds_bytes_per_wave * program.waves_per_workgroup,
                            program.waves_per_workgroup)
        if occ < 1:
            raise ValueError(f"{program.name} does not fit a CU of {gpu.name}: {program.vgprs_per_lane} VGPRs and "
                             f"{program.lds_bytes_per_wave} B of LDS per wave leave room for no wave")
        self.program, self.gpu, self.occupancy = program, gpu, occ
        self.calibration = calibration if calibration is not None else load_calibration()
        self._mem = MemorySystem(gpu, program, occ, seed=seed)
        self._n_lanes = self._n_events = self._n_k = self._active = self._loops = 0
        self._by_pc_n = np.zeros(64, np.int64)
        self._by_pc_l = np.zeros(64, np.int64)
        self._d_lanes = np.zeros(256, np.int64)
        self._d_instr = np.zeros(256, np.int64)
        self._wave_instr: list = []
        self._wave_active: list = []
        self._closed = False

    @property
    def lanes_per_chunk(self) -> int:
        """Lanes of one dispatch round: every chunk but the last holds a multiple of them."""
        return self._mem.waves_per_round * self.gpu.wave_size

    @property
    def n_lanes(self) -> int:
        """Lanes fed so far."""
        return self._n_lanes

    def feed(self, ev: Events) -> None:
        """Simulate the next chunk of lanes (renumbered from 0)."""
        if self._closed:
            raise ValueError(f"a chunk of {self.lanes_per_chunk:,}-lane multiples must precede a partial one; "
                             "no chunk may follow a partial chunk")
        if ev.n_lanes % self.lanes_per_chunk:
            self._closed = True
        # pcs index 64-bit masks natively: reject any beyond them here; the replay
        # reports any other pc the program does not declare, naming lane and event
        if len(ev) and int(ev.pc.max()) >= MAX_PCS:
            ev.check_program(self.program)
        gpu, program = self.gpu, self.program
        rep = replay(program, ev, gpu.wave_size)
        req = coalesce(program, ev, rep, gpu.l1.line_bytes)
        lds = lds_conflicts(program, ev, rep, gpu.lds.banks, gpu.lds.bank_bytes, gpu.wave_size // 2)
        self._mem.process(rep, req, lds)
        self._n_lanes += ev.n_lanes
        self._n_events += len(ev)
        self._n_k += rep.n_winstr
        self._active += rep.n_events
        self._loops += int(rep.loop_iterations.sum())
        self._by_pc_n += np.bincount(rep.winstr_pc, minlength=64)
        self._by_pc_l += np.bincount(rep.winstr_pc, weights=rep.winstr_active, minlength=64).astype(np.int64)
        self._wave_instr.append(np.diff(rep.wave_winstr_start).astype(np.int64))
        self._wave_active.append(np.bincount(rep.winstr_wave, weights=rep.winstr_active, minlength=rep.n_waves)
                                 .astype(np.int64))
        dl, di = rep.depth_counts(ev)
        self._d_lanes += dl
        self._d_instr += di

    def result(self) -> SimulationResult:
        """Close the run (dirty L2 lines written back) and estimate its time."""
        totals = self._mem.finish()
        timing = estimate(self.gpu, totals, self.occupancy, self._n_lanes, self.calibration)
        by_pc = {int(pc): (int(self._by_pc_n[pc]), int(self._by_pc_l[pc])) for pc in np.flatnonzero(self._by_pc_n)}
        instr = np.concatenate(self._wave_instr) if self._wave_instr else np.zeros(0, np.int64)
        # cycles per wave are the detailed timing model's; this first-order model has none
        per_wave = dict(instructions=instr, active_lanes=np.concatenate(self._wave_active) if self._wave_active
                        else np.zeros(0, np.int64), **self._mem.per_wave(), cycles=np.zeros(len(instr), np.int64))
        return SimulationResult(program=self.program, gpu=self.gpu, n_lanes=self._n_lanes, n_events=self._n_events,
                                occupancy=self.occupancy, wave_instructions=self._n_k, active_lanes=self._active,
                                by_pc=by_pc, depth_lane_events=self._d_lanes, depth_instructions=self._d_instr,
                                loop_iterations=self._loops, memory=totals, timing=timing, per_wave=per_wave)


def simulate(program: Program, events: Events, gpu: GpuConfig = FURY_X, *, calibration: Calibration | None = None,
             chunk_lanes: int = DEFAULT_CHUNK_LANES, seed: int = 0, progress=None) -> SimulationResult:
    """Simulate ``events`` of ``program`` on ``gpu`` (a :class:`Simulator` fed in chunks).

    Args:
        program: the variant's declared program.
        events: its per-lane trace.
        gpu: hardware description.
        calibration: the timing constant; default: the shipped calibration.
        chunk_lanes: lanes processed at once (rounded to whole dispatch rounds).
        seed: seed of random replacement, if configured.
        progress: called with the lanes finished after each chunk.

    Raises:
        ReplayError: the trace does not follow the program.
        ValueError: the kernel cannot run on this GPU (no wave fits a CU).
    """
    sim = Simulator(program, gpu, calibration=calibration, seed=seed)
    step = max(1, chunk_lanes // sim.lanes_per_chunk) * sim.lanes_per_chunk
    for lo in range(0, events.n_lanes, step):
        hi = min(lo + step, events.n_lanes)
        sim.feed(events.lanes(lo, hi))
        if progress is not None:
            progress(hi - lo)
    return sim.result()


def simulate_trace(trace: Trace, gpu: GpuConfig = FURY_X, **kwargs) -> SimulationResult:
    """:func:`simulate` of a :class:`~cachemodel.trace.Trace` (e.g. read from a file)."""
    return simulate(trace.program, trace.events, gpu, **kwargs)


def write_json(path, data: dict) -> Path:
    """Write ``data`` as JSON to ``path`` atomically."""
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True, allow_nan=False)
        f.write("\n")
    return Path(path)


def _num(x: float):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _table(header: list, rows: list) -> str:
    cols = list(zip(header, *rows))
    widths = [max(len(str(c)) for c in col) for col in cols]
    lines = ["  ".join(str(h).ljust(w) if i == 0 else str(h).rjust(w) for i, (h, w) in enumerate(zip(header, widths)))]
    lines.append("  ".join("-" * w for w in widths))
    for r in rows:
        lines.append("  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
    return "\n".join(lines)
