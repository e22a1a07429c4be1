"""Simulate a trace on a GPU: replay, coalescing, LDS, caches, timing; statistics and report.

Two timing models:

* ``timing="event"`` (default): the per-CU event simulation of
  :mod:`cachemodel.eventsim`, with dynamic dispatch; caches are simulated in
  its time order. Chunks are whole workgroups.
* ``timing="bound"``: the max-of-terms lower bound of :mod:`cachemodel.timing`
  over the static round-robin dispatch of :mod:`cachemodel.memory`. Chunks are
  whole dispatch rounds.

:func:`simulate` processes the trace in chunks, so memory stays bounded by the
chunk size and a chunked run gives exactly (bit for bit) the statistics of a
whole one.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

from ._warp import cpu_array
from .atomicio import atomic_write
from .coalescer import coalesce
from .hardware import FURY_X, GpuConfig, as_gpu
from .host import machine_memory_bytes
from .lds import lds_conflicts
from .cache import CacheStats
from .eventsim import (BUCKET_RING, C_DRAM_READ_LINES, C_DRAM_WRITE_LINES, C_L1_EVICT, C_L1_FILLS,
                       C_L1_READ_MISSES, C_L1_READS, C_L1_WRITE_MISSES, C_L1_WRITES, C_L2_EVICT, C_L2_PARTIAL,
                       C_L2_READ_MISSES, C_L2_READS, C_L2_WALLOC, C_L2_WB, C_L2_WRITE_MISSES, C_L2_WRITES, C_SC_EVICT,
                       C_SC_FILLS, C_SC_READ_MISSES, C_SC_READS, C_SC_WRITE_MISSES, C_SC_WRITES, N_VM,
                       EventSimulator)
from .memory import CuTotals, MemorySystem, MemoryTotals
from .program import MAX_PCS, Program, Space
from .replay import DEFAULT_WAVE_SIZE, N_DEPTHS, replay
from .report import format_table
from .timing import Calibration, EventTiming, TimingEstimate, estimate, event_timing, load_calibration
from .trace import Events, Trace


#: The timing models :class:`Simulator` offers.
TIMING_MODELS = ("event", "bound")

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
        wave_instructions: wave instructions issued (lane and wave-uniform ones).
        active_lanes: active lanes summed over the lane instructions (those that are not
            wave-uniform: see :attr:`simd_efficiency`).
        by_pc: pc -> (wave instructions, active lanes in their EXEC masks).
        depth_lane_events, depth_instructions: (256,) terms of SIMD efficiency per depth
            (lane instructions only).
        loop_iterations: loop bodies run, summed over waves.
        memory: the hierarchy's counts.
        timing: the event model's :class:`~cachemodel.timing.EventTiming`, or the
            bound model's :class:`~cachemodel.timing.TimingEstimate`.
        per_wave: one numpy array per statistic, one entry per wave in dispatch
            order: ``instructions`` (wave instructions issued), ``lane_instructions``
            (those of them that are lane work), ``active_lanes`` (summed over the
            lane instructions), ``l1_requests`` (vector line requests),
            ``l1_misses`` (of those, L1 misses, reads and writes) and ``cycles`` (the wave's
            simulated residency, from dispatch to its end). Under the bound
            model ``cycles`` is -1 (it has no per-wave time).
        kernel: the kernel's resources (:func:`kernel_resources`): VGPRs, SGPRs,
            LDS and scratch, the occupancy, each limit and the one that sets it,
            and where the numbers come from.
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
    timing: EventTiming | TimingEstimate
    per_wave: dict = field(default_factory=dict)
    uniform_instructions: int = 0
    kernel: dict = field(default_factory=dict)

    @property
    def lane_instructions(self) -> int:
        """Wave instructions that are lane work: all issued ones but the wave-uniform ones."""
        return self.wave_instructions - self.uniform_instructions

    @property
    def simd_efficiency(self) -> float:
        """Active lanes of the lane instructions over ``wave_size`` x their number: the lanes' own work.

        Wave-uniform instructions (``Instr.uniform``: a scalar or one-address load, a
        loop head, a guard, a barrier, issued once for the whole wave) are left out;
        their share is :attr:`uniform_instruction_share`.
        """
        n = self.lane_instructions
        return self.active_lanes / (self.gpu.wave_size * n) if n else float("nan")

    @property
    def uniform_instruction_share(self) -> float:
        """Wave-uniform instructions over all issued wave instructions (0 for a kernel without any)."""
        n = self.wave_instructions
        return self.uniform_instructions / n if n else float("nan")

    def simd_efficiency_by_pc(self) -> dict:
        """Instruction name -> SIMD efficiency of its wave instructions (lane instructions only)."""
        return {self.program.instr(pc).name: lanes / (self.gpu.wave_size * n)
                for pc, (n, lanes) in sorted(self.by_pc.items()) if n and not self.program.instr(pc).uniform}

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
        timing = self.timing.to_dict()
        if not self.n_lanes:
            timing.update(mrays_per_s=None, bound=None)

        def level(stats):
            d = stats.to_dict()
            d["hit_rate"] = stats.hit_rate if stats.accesses else None
            return d

        return {
            "variant": self.program.name, "hardware": self.gpu.name, "rays": self.n_lanes,
            "events": self.n_events, "occupancy_waves_per_cu": self.occupancy,
            "wave_instructions": self.wave_instructions, "lane_instructions": self.lane_instructions,
            "uniform_instructions": self.uniform_instructions,
            "simd_efficiency": _num(self.simd_efficiency),
            "uniform_instruction_share": _num(self.uniform_instruction_share),
            "simd_efficiency_by_pc": {k: _num(v) for k, v in self.simd_efficiency_by_pc().items()},
            "simd_efficiency_by_depth": {str(k): _num(v) for k, v in self.simd_efficiency_by_depth().items()},
            "loop_iterations": self.loop_iterations,
            "memory_instructions": m.request_instructions, "requests": m.requests,
            "lines_per_request": _num(self.lines_per_request), "bytes_requested": m.bytes_requested,
            "lds": {"instructions": m.lds_instructions, "cycles": m.lds_cycles,
                    "conflict_cycles": m.lds_conflict_cycles, "bank_conflict_rate": self.bank_conflict_rate},
            "l1": level(m.l1), "scalar": level(m.scalar), "l2": level(m.l2),
            "dram": {"read_bytes": m.dram_read_bytes, "write_bytes": m.dram_write_bytes},
            "l2_write_allocations": m.l2_write_allocations, "l2_partial_fills": m.l2_partial_fills,
            "timing": timing,
            # no rays, no rate: null rather than a number, and no bounding term
            "mrays_per_s": _num(self.timing.mrays_per_s) if self.n_lanes else None,
            "bound": self.timing.bound if self.n_lanes else None,
            "kernel": dict(self.kernel),
        }

    def report(self) -> str:
        """A readable report: SIMD efficiency, coalescing, LDS, caches, DRAM and timing."""
        m, t = self.memory, self.timing
        if not self.n_lanes:
            return (f"{self.program.name} on {self.gpu.name}: no rays (the ray set is empty), so nothing was "
                    "simulated and there is no rate")
        out = [f"{self.program.name} on {self.gpu.name}: {self.n_lanes:,} rays, {self.n_events:,} lane-events, "
               f"{self.occupancy} waves per CU"]
        if self.kernel:
            out += kernel_lines(self.kernel)
        out += ["",
                f"SIMD efficiency   {self.simd_efficiency:.1%} over {self.lane_instructions:,} lane instructions; "
                f"wave-uniform instructions {self.uniform_instruction_share:.1%} of {self.wave_instructions:,} issued"]
        out.append(format_table(["instruction", "wave instr", "SIMD eff"],
                                [[self.program.instr(pc).name, f"{n:,}",
                                  "uniform" if self.program.instr(pc).uniform
                                  else f"{lanes / (self.gpu.wave_size * n):.1%}"]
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
        out.append(format_table(["", "L1 (all CUs)", "scalar", "L2"], rows))
        out += [f"DRAM              {m.dram_read_bytes / 2**20:,.1f} MiB read (= L2 read fills, "
                f"{m.l2_partial_fills:,} of them completing partly written lines), "
                f"{m.dram_write_bytes / 2**20:,.1f} MiB written; L2 write allocations (no DRAM read) "
                f"{m.l2_write_allocations:,}", ""]
        if isinstance(t, EventTiming):
            out += t.report_lines(self.gpu.clock_hz)
            return "\n".join(out)
        trows = [[name, f"{cyc:,.0f}", "<- bound" if name == t.bound else ""] for name, cyc in t.terms.items()]
        out.append(format_table(["timing term (bound model)", "cycles", ""], trows))
        out.append(f"frame             {t.frame_seconds * 1e3:.3f} ms at {self.gpu.clock_hz / 1e6:.0f} MHz: "
                   f"{t.mrays_per_s:.1f} Mrays/s (a lower bound on time, latency scale {t.latency_scale:.3g})")
        return "\n".join(out)


@wp.kernel(enable_backward=False, module="cachemodel_simulate_stats")
def _stats_kernel(winstr_pc: wp.array(dtype=wp.uint16), winstr_active: wp.array(dtype=wp.uint8),
                  winstr_wave: wp.array(dtype=wp.int32), uniform_pc: wp.array(dtype=wp.uint8),
                  by_pc_n: wp.array(dtype=wp.int64), by_pc_l: wp.array(dtype=wp.int64),
                  wave_lane_instr: wp.array(dtype=wp.int64), wave_active: wp.array(dtype=wp.int64),
                  totals: wp.array(dtype=wp.int64)):
    # One pass over a piece's wave instructions, in order, for the counts the simulation keeps of
    # them: per pc its instructions and active lanes; per wave its lane (not wave-uniform)
    # instructions and their active lanes; totals [uniform instructions, active lanes of the lane
    # instructions]. The by-pc counts add to what they hold. (The counts by BVH depth are the
    # replay's, ReplayResult.depth_counts.)
    n_uniform = wp.int64(0)
    active = wp.int64(0)
    n_k = wp.int64(winstr_pc.shape[0])
    k = wp.int64(0)
    while k < n_k:
        pc = int(winstr_pc[k])
        a = wp.int64(winstr_active[k])
        by_pc_n[pc] = by_pc_n[pc] + wp.int64(1)
        by_pc_l[pc] = by_pc_l[pc] + a
        if uniform_pc[pc] != wp.uint8(0):
            n_uniform = n_uniform + wp.int64(1)
        else:
            w = int(winstr_wave[k])
            wave_lane_instr[w] = wave_lane_instr[w] + wp.int64(1)
            wave_active[w] = wave_active[w] + a
            active = active + a
        k = k + wp.int64(1)
    totals[0] = n_uniform
    totals[1] = active


#: Events a :class:`Simulator` replays and simulates at once: a larger chunk is fed in pieces.
FEED_EVENTS = 1 << 20


class Simulator:
    """A simulation fed chunk by chunk: memory is bounded by the chunk, not by the trace.

    Feed the trace's lanes in dispatch order as consecutive chunks, each
    renumbered from lane 0 (as :meth:`Events.lanes` cuts them); every chunk but
    the last must hold a whole number of :attr:`lanes_per_chunk` lanes (whole
    workgroups for the event model, whole dispatch rounds for the bound one).
    The statistics are exactly those of one :func:`simulate` of the whole trace.

    Args:
        program: the variant's declared program.
        gpu: hardware description.
        calibration: the event model's fitted constant; default: the shipped calibration.
        seed: seed of random replacement, if configured (bound model).
        timing: ``"event"`` (the event simulation) or ``"bound"`` (max-of-terms lower bound).

    Raises:
        ValueError: the kernel cannot run on this GPU (no wave fits a CU), or an unknown timing model.
    """

    def __init__(self, program: Program, gpu: GpuConfig = FURY_X, *, calibration: Calibration | None = None,
                 seed: int = 0, timing: str = "event"):
        check_program(program)
        gpu = as_gpu(gpu)
        calibration = as_calibration(calibration)
        seed = check_count(seed, "seed", minimum=0)
        if timing not in TIMING_MODELS:
            raise ValueError(f"unknown timing model {timing!r}; choose from {', '.join(TIMING_MODELS)}")
        if gpu.wave_size > 64:
            raise ValueError(f"wave size {gpu.wave_size} exceeds the replay's 64-lane masks")
        if gpu.wave_size != DEFAULT_WAVE_SIZE and any(i.uniform for i in program.instrs):
            raise ValueError(f"{program.name} records its wave-uniform work once per {DEFAULT_WAVE_SIZE}-lane wave, "
                             f"so its trace replays only with {DEFAULT_WAVE_SIZE}-lane waves, not the "
                             f"{gpu.wave_size} of {gpu.name}")
        if program.sgprs_per_wave > gpu.pipeline.sgprs_per_simd:
            raise ValueError(f"{program.name} uses {program.sgprs_per_wave} SGPRs, more than a SIMD of {gpu.name} "
                             f"has ({gpu.pipeline.sgprs_per_simd})")
        check_state_memory(gpu)  # before any of it is allocated
        occ = gpu.occupancy(program.vgprs_per_lane, program.lds_bytes_per_wave * program.waves_per_workgroup,
                            program.waves_per_workgroup, program.sgprs_per_wave)
        if occ < 1:
            raise ValueError(f"{program.name} does not fit a CU of {gpu.name}: {program.vgprs_per_lane} VGPRs and "
                             f"{program.lds_bytes_per_wave} B of LDS per wave leave room for no wave")
        self.program, self.gpu, self.occupancy, self.timing = program, gpu, occ, timing
        self.kernel = kernel_resources(program, gpu)
        self.calibration = calibration if calibration is not None else load_calibration()
        if timing == "bound":
            self._mem = MemorySystem(gpu, program, occ, seed=seed)
            self._ev = None
        else:
            self._mem = None
            self._ev = EventSimulator(gpu, program, occ, overhead_ops=self.calibration.overhead_ops,
                                      overhead_simd_share=self.calibration.overhead_simd_share)
        self._is_vector = np.isin(program.table("space"), [Space.GLOBAL, Space.SCRATCH])
        self._n_lanes = self._n_events = self._n_k = self._n_uniform = self._active = self._loops = 0
        self._uniform_pc = np.zeros(MAX_PCS, bool)
        for ins in program.instrs:
            self._uniform_pc[ins.pc] = ins.uniform
        self._uniform_u8 = self._uniform_pc.astype(np.uint8)
        self._by_pc_n = np.zeros(MAX_PCS, np.int64)
        self._by_pc_l = np.zeros(MAX_PCS, np.int64)
        self._d_lanes = np.zeros(N_DEPTHS, np.int64)
        self._d_instr = np.zeros(N_DEPTHS, np.int64)
        self._static = MemoryTotals(l1=CacheStats(), scalar=CacheStats(), l2=CacheStats(), cu=CuTotals.zeros(gpu.cus),
                                    l2_slice_lines=np.zeros(gpu.l2.slices, np.int64),
                                    scalar_cache_lines=np.zeros(gpu.n_scalar_caches, np.int64))
        self._wave_instr, self._wave_lane_instr, self._wave_active, self._wave_l1req = [], [], [], []
        self._closed = False
        self._result = None

    @property
    def lanes_per_chunk(self) -> int:
        """Lanes every chunk but the last holds a multiple of (a workgroup; a dispatch round when bound)."""
        if self._mem is not None:
            return self._mem.waves_per_round * self.gpu.wave_size
        return self.program.waves_per_workgroup * self.gpu.wave_size

    @property
    def n_lanes(self) -> int:
        """Lanes fed so far."""
        return self._n_lanes

    def feed(self, ev: Events) -> None:
        """Simulate the next chunk of lanes (renumbered from 0).

        A chunk of more than :data:`FEED_EVENTS` events is simulated in pieces of
        whole ``lanes_per_chunk`` multiples (the replay, coalescer and timing of a
        piece take about 250 bytes an event), with the same result.
        """
        per_chunk = self.lanes_per_chunk
        if len(ev) > FEED_EVENTS and ev.n_lanes > per_chunk:
            lanes = max(1, int(FEED_EVENTS * ev.n_lanes / len(ev)) // per_chunk) * per_chunk
            for a in range(0, ev.n_lanes, lanes):
                self._feed(ev.lanes(a, min(a + lanes, ev.n_lanes)))
            return
        self._feed(ev)

    def _feed(self, ev: Events) -> None:
        if self._closed:
            raise ValueError(f"a chunk of {self.lanes_per_chunk:,}-lane multiples must precede a partial one; "
                             "no chunk may follow a partial chunk")
        if self._result is not None:
            raise ValueError("this simulation has been closed by result(); start a new Simulator")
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
        if self._mem is not None:
            self._mem.process(rep, req, lds)
        else:
            self._ev.feed(rep, req, lds, ev)
            self._static.add_requests(req, lds)
        self._n_lanes += ev.n_lanes
        self._n_events += len(ev)
        self._n_k += rep.n_winstr
        self._loops += int(rep.loop_iterations.sum())
        self._wave_instr.append(np.diff(rep.wave_winstr_start).astype(np.int64))
        wave_lane_instr, wave_active = np.zeros(rep.n_waves, np.int64), np.zeros(rep.n_waves, np.int64)
        if rep.n_winstr:
            self._count(rep, ev, wave_lane_instr, wave_active)
        self._wave_lane_instr.append(wave_lane_instr)
        self._wave_active.append(wave_active)
        if self._ev is not None:
            pass  # the event simulation counts each wave's L1 requests itself
        elif req.n_requests:
            vec = self._is_vector[rep.winstr_pc[req.req_winstr]]
            self._wave_l1req.append(np.bincount(rep.winstr_wave[req.req_winstr[vec]],
                                                minlength=rep.n_waves).astype(np.int64))
        else:
            self._wave_l1req.append(np.zeros(rep.n_waves, np.int64))

    def _count(self, rep, ev: Events, wave_lane_instr: np.ndarray, wave_active: np.ndarray) -> None:
        """Add a piece's counts by pc and by wave (one native pass, :func:`_stats_kernel`) and by depth
        (the replay's, :meth:`ReplayResult.depth_counts`)."""
        totals = np.zeros(2, np.int64)
        wp.launch(_stats_kernel, dim=1, device="cpu", inputs=[
            cpu_array(rep.winstr_pc, wp.uint16), cpu_array(rep.winstr_active, wp.uint8),
            cpu_array(rep.winstr_wave, wp.int32), cpu_array(self._uniform_u8, wp.uint8),
            cpu_array(self._by_pc_n, wp.int64), cpu_array(self._by_pc_l, wp.int64),
            cpu_array(wave_lane_instr, wp.int64), cpu_array(wave_active, wp.int64), cpu_array(totals, wp.int64)])
        self._n_uniform += int(totals[0])
        self._active += int(totals[1])
        lanes, instr = rep.depth_counts(ev)
        self._d_lanes += lanes
        self._d_instr += instr

    def result(self) -> SimulationResult:
        """Close the run (the event model runs to its end; dirty L2 lines written back) and report it."""
        if self._result is not None:
            return self._result
        n_waves = sum(len(x) for x in self._wave_instr)
        per_wave = {"instructions": _cat(self._wave_instr), "lane_instructions": _cat(self._wave_lane_instr),
                    "active_lanes": _cat(self._wave_active),
                    "l1_requests": _cat(self._wave_l1req)}
        if self._mem is not None:
            totals = self._mem.finish()
            totals.l2_write_allocations = int(totals.l2.write_misses)
            timing = estimate(self.gpu, totals, self.occupancy, self._n_lanes)
            per_wave["l1_misses"] = self._mem.per_wave()["l1_misses"]
            per_wave["cycles"] = np.full(n_waves, -1.0)
        else:
            ev = self._ev
            ev.finish()
            rec = ev.records()
            if len(rec["gid"]) != n_waves:
                raise RuntimeError(f"event simulation ended {len(rec['gid'])} of {n_waves} waves")
            totals = self._event_totals()
            timing = event_timing(self.gpu, ev, self._n_lanes, self.occupancy, rec,
                                  time_scale=self.calibration.time_scale)
            per_wave["l1_requests"] = rec["l1req"].astype(np.int64)
            per_wave["l1_misses"] = rec["l1miss"].astype(np.int64)
            per_wave["cycles"] = (rec["end"] - rec["start"]).astype(np.float64)
        by_pc = {int(pc): (int(self._by_pc_n[pc]), int(self._by_pc_l[pc])) for pc in np.flatnonzero(self._by_pc_n)}
        self._result = SimulationResult(
            program=self.program, gpu=self.gpu, n_lanes=self._n_lanes, n_events=self._n_events,
            occupancy=self.occupancy, wave_instructions=self._n_k, active_lanes=self._active, by_pc=by_pc,
            depth_lane_events=self._d_lanes, depth_instructions=self._d_instr, loop_iterations=self._loops,
            memory=totals, timing=timing, per_wave=per_wave, uniform_instructions=self._n_uniform,
            kernel=self.kernel)
        return self._result

    def _event_totals(self) -> MemoryTotals:
        ev, gpu, t = self._ev, self.gpu, self._static
        c = ev.cnt
        line = gpu.l2.line_bytes

        def stats(reads, writes, read_misses, write_misses, fills, evict, wb=0):
            misses = read_misses + write_misses
            acc = reads + writes
            return CacheStats(accesses=acc, hits=acc - misses, misses=misses, read_accesses=reads,
                              write_accesses=writes, read_misses=read_misses, write_misses=write_misses,
                              hit_lines=acc - misses, miss_lines=fills, hit_bytes=(acc - misses) * line,
                              miss_bytes=misses * line, evictions=evict, writebacks=wb)

        l1 = stats(*(int(c[i]) for i in (C_L1_READS, C_L1_WRITES, C_L1_READ_MISSES, C_L1_WRITE_MISSES, C_L1_FILLS,
                                          C_L1_EVICT)))
        sc = stats(*(int(c[i]) for i in (C_SC_READS, C_SC_WRITES, C_SC_READ_MISSES, C_SC_WRITE_MISSES, C_SC_FILLS,
                                          C_SC_EVICT)))
        dirty = int(((ev.l2_dirty != 0) & (ev.l2_tags != np.uint64(0xFFFFFFFFFFFFFFFF))).sum())
        l2 = stats(int(c[C_L2_READS]), int(c[C_L2_WRITES]), int(c[C_L2_READ_MISSES]), int(c[C_L2_WRITE_MISSES]),
                   int(c[C_DRAM_READ_LINES]), int(c[C_L2_EVICT]), int(c[C_L2_WB]))
        l2 = CacheStats(**{**l2.to_dict(), "dirty_lines_at_end": dirty})
        busy = ev.busy_by_resource()
        cu = CuTotals.zeros(gpu.cus)
        cu.issue_cycles += busy["simd"].astype(np.int64)
        cu.lds_cycles += busy["lds"].astype(np.int64)
        return MemoryTotals(
            l1=l1, scalar=sc, l2=l2, cu=cu, l2_slice_lines=ev.slice_lines.copy(),
            scalar_cache_lines=np.zeros(gpu.n_scalar_caches, np.int64),
            # DRAM reads are exactly the L2's read fills; writes the dirty lines written back,
            # during the run and by the final flush
            dram_read_bytes=int(c[C_DRAM_READ_LINES]) * line,
            dram_write_bytes=(int(c[C_DRAM_WRITE_LINES]) + dirty) * line,
            requests=t.requests, request_instructions=t.request_instructions, bytes_requested=t.bytes_requested,
            lds_instructions=t.lds_instructions, lds_cycles=t.lds_cycles, lds_conflict_cycles=t.lds_conflict_cycles,
            lds_active_halves=t.lds_active_halves, l2_write_allocations=int(c[C_L2_WALLOC]),
            l2_partial_fills=int(c[C_L2_PARTIAL]))


def kernel_resources(program: Program, gpu: GpuConfig) -> dict:
    """What a kernel takes of a CU and what that allows: JSON-ready.

    ``vgprs_per_lane``, ``sgprs_per_wave``, ``lds_bytes_per_workgroup`` and
    ``scratch_bytes_per_lane`` as the program declares them (the compiler's,
    for a variant); ``occupancy_waves_per_cu`` and ``occupancy_limits``: each of
    the GPU's limits in waves a CU (:meth:`~cachemodel.hardware.GpuConfig.occupancy_limits`);
    ``occupancy_set_by``: the limit(s) that give the occupancy; ``compiled_costs``:
    whether the instructions carry the compiled kernel's costs; ``provenance``:
    the compiler and version and the rendering's hash (or that the program declares them).
    """
    wpw = program.waves_per_workgroup
    lds = program.lds_bytes_per_wave * wpw
    limits = gpu.occupancy_limits(program.vgprs_per_lane, lds, wpw, program.sgprs_per_wave)
    occ = min(limits.values())
    return {"vgprs_per_lane": program.vgprs_per_lane, "sgprs_per_wave": program.sgprs_per_wave,
            "lds_bytes_per_workgroup": lds, "scratch_bytes_per_lane": program.scratch_bytes_per_lane,
            "waves_per_workgroup": wpw, "occupancy_waves_per_cu": occ, "occupancy_limits": limits,
            "occupancy_set_by": " and ".join(k for k, v in limits.items() if v == occ),
            "compiled_costs": any(i.cost is not None for i in program.instrs),
            "provenance": program.provenance or "declared by the program (no compiled kernel)"}


def kernel_lines(k: dict) -> list:
    """The text report's lines on a kernel's resources (:func:`kernel_resources`)."""
    others = ", ".join(f"{name} {v}" for name, v in k["occupancy_limits"].items()
                       if v != k["occupancy_waves_per_cu"])
    return [f"kernel            {k['vgprs_per_lane']} VGPRs, {k['sgprs_per_wave']} SGPRs, "
            f"{k['lds_bytes_per_workgroup']:,} B LDS a workgroup of {k['waves_per_workgroup']} wave"
            f"{'' if k['waves_per_workgroup'] == 1 else 's'}, {k['scratch_bytes_per_lane']:,} B scratch a lane: "
            f"{k['occupancy_waves_per_cu']} waves a CU, set by {k['occupancy_set_by']}"
            + (f" (other limits: {others})" if others else ""),
            f"                  {k['provenance']}"
            + ("; instruction costs compiled" if k["compiled_costs"] else "; instruction costs declared")]


def _cat(parts):
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def simulate(program: Program, events: Events, gpu: GpuConfig = FURY_X, *, calibration: Calibration | None = None,
             chunk_lanes: int = DEFAULT_CHUNK_LANES, seed: int = 0, progress=None,
             timing: str = "event") -> SimulationResult:
    """Simulate ``events`` of ``program`` on ``gpu`` (a :class:`Simulator` fed in chunks).

    Args:
        program: the variant's declared program.
        events: its per-lane trace.
        gpu: hardware description.
        calibration: the event model's fitted constant; default: the shipped calibration.
        chunk_lanes: lanes processed at once (rounded to whole chunks, see :attr:`Simulator.lanes_per_chunk`).
        seed: seed of random replacement, if configured.
        progress: called with the lanes finished after each chunk.
        timing: ``"event"`` (default) or ``"bound"``.

    Raises:
        ReplayError: the trace does not follow the program.
        TypeError: an argument of the wrong type (the message names it).
        ValueError: the kernel cannot run on this GPU (no wave fits a CU), or a value out of range.
    """
    check_program(program)
    if not isinstance(events, Events):
        raise TypeError(f"events must be Events (a run's .events, or a trace's), got {type(events).__name__}")
    chunk_lanes = check_count(chunk_lanes, "chunk_lanes")
    check_progress(progress)
    sim = Simulator(program, gpu, calibration=calibration, seed=seed, timing=timing)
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
    """Write ``data`` as JSON to ``path`` atomically.

    JSON has no infinity or NaN: a non-finite float (a rate of no rays, a
    ratio of nothing) is written as ``null``, the value "none", so the file
    is always written and always strict JSON.
    """
    with atomic_write(path, "w") as f:
        json.dump(json_safe(data), f, indent=2, sort_keys=True, allow_nan=False)
        f.write("\n")
    return Path(path)


def json_safe(obj, *, str_keys: bool = False):
    """``obj`` with every non-finite float replaced by None and numpy scalars made Python numbers.

    Args:
        obj: a dict, list or tuple (nested) or a scalar.
        str_keys: make every dict key a string, as JSON writes it: for a record that is compared or
            hashed before it is written, so that it equals what is read back.
    """
    if isinstance(obj, dict):
        return {(str(k) if str_keys else k): json_safe(v, str_keys=str_keys) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v, str_keys=str_keys) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _num(x: float):
    return None if x is None or not math.isfinite(x) else float(x)


def as_calibration(calibration, arg: str = "calibration") -> Calibration | None:
    """A calibration given as a :class:`Calibration`, the path of a calibration file, or None (the shipped fit).

    Raises:
        TypeError: anything else.
        ValueError: a file that cannot be read or is not a calibration.
    """
    if calibration is None or isinstance(calibration, Calibration):
        return calibration
    if isinstance(calibration, (str, os.PathLike)):
        return load_calibration(calibration)
    raise TypeError(f"{arg} must be a Calibration or a calibration file, got {type(calibration).__name__} "
                    f"{calibration!r}")


def check_count(value, arg: str, minimum: int = 1) -> int:
    """``value`` as an int, refused unless it is an integer >= ``minimum`` (TypeError / ValueError naming ``arg``)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{arg} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{arg} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_program(program) -> None:
    """Refuse anything but a :class:`~cachemodel.program.Program` as ``program`` (TypeError)."""
    if not isinstance(program, Program):
        raise TypeError(f"program must be a Program (a run's .program, or a trace's), got {type(program).__name__}")


def check_progress(progress) -> None:
    """Refuse a ``progress`` argument that cannot be called with a count (TypeError)."""
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be a callable or None, got {type(progress).__name__} {progress!r}")


# --- the simulator's own state, checked against the machine before it is allocated ---------------------

#: Bytes of one wave slot of the event simulation (EventSimulator.__init__): its queue entry (a time and
#: two tournament-tree nodes, 16; twice that where the slots are not a power of two),
#: wave, instruction and phase (20), seven float64 clocks (56), a ready time per pc (64 x 8), the
#: vmcnt wait parts (N_VM x 8) and two counters (16).
SLOT_BYTES = 16 + 20 + 56 + 64 * 8 + N_VM * 8 + 16
#: Bytes of one L1 or scalar-cache line: tag, stamp and fill time (event model; the bound model's
#: tag, stamp and dirty bit are fewer).
LINE_BYTES = 24
#: Bytes of one L2 line: tag, stamp, dirty flag, written-bytes mask and fill time.
L2_LINE_BYTES = 33
#: Bytes of one CU's fixed state: five unit clocks, the L1 clock, the miss pointer, five busy
#: counters and the seven totals of both timing models (CuTotals), rounded up.
CU_BYTES = 256


def state_bytes(gpu: GpuConfig) -> dict:
    """The simulator's hardware state, by part, at the most waves a CU can hold.

    Args:
        gpu: the hardware description.

    Returns:
        Part name -> ``(bytes, fields)``: the bytes it takes and the GpuConfig fields that size it.
    """
    pl = gpu.pipeline
    return {
        "wave slots": (gpu.cus * gpu.waves_per_cu * (SLOT_BYTES + 24), ("cus", "simds_per_cu", "waves_per_simd")),
        "L1 caches": (gpu.cus * (gpu.l1.size_bytes // gpu.l1.line_bytes) * LINE_BYTES, ("cus", "l1.size_bytes")),
        "scalar caches": (gpu.n_scalar_caches * (gpu.scalar.size_bytes // gpu.scalar.line_bytes) * LINE_BYTES,
                          ("cus", "scalar.size_bytes")),
        "L2": ((gpu.l2.size_bytes // gpu.l2.line_bytes) * L2_LINE_BYTES, ("l2.size_bytes",)),
        "per-CU queues": (gpu.cus * (CU_BYTES + 8 * gpu.simds_per_cu + 8 * pl.l1_miss_limit),
                          ("cus", "pipeline.l1_miss_limit")),
        "L2 slice queues": (gpu.l2.slices * (BUCKET_RING * 8 + 24), ("l2.slices",)),
    }


def check_state_memory(gpu: GpuConfig, have: int | None = None) -> int:
    """Refuse, before anything is allocated, hardware whose simulator state the machine cannot hold.

    Args:
        gpu: the hardware description.
        have: bytes available (default: :func:`cachemodel.host.machine_memory_bytes`).

    Returns:
        The state's bytes.

    Raises:
        ValueError: naming the part that needs most and the fields that size it, with both figures.
    """
    parts = state_bytes(gpu)
    need = sum(b for b, _ in parts.values())
    have = machine_memory_bytes() if have is None else have
    if need > have:
        part, (b, names) = max(parts.items(), key=lambda kv: kv[1][0])
        fields = ", ".join(f"{n} = {gpu.get(n)}" for n in names)
        raise ValueError(f"hardware {gpu.name}: simulating it would need about {need / 2**30:,.1f} GiB for the "
                         f"simulator's state alone, more than this machine's {have / 2**30:,.1f} GiB; "
                         f"{b / 2**30:,.1f} GiB of it for the {part} ({fields}): make them smaller")
    return need
