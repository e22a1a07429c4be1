"""The memory hierarchy as the wavefronts drive it: dispatch, interleaving, caches, DRAM.

Dispatch (deterministic, independent of timing). Wave ``g`` (in dispatch
order) goes to compute unit ``g mod cus``; each CU holds ``occupancy`` waves at
once. The model dispatches in *rounds*: round ``r`` holds waves
``r*cus*occupancy .. (r+1)*cus*occupancy - 1``, i.e. the next ``occupancy``
waves of every CU, and the next round starts when a round is done. (A real
dispatcher refills a slot as soon as its wave retires; rounds keep the order
independent of any timing and make a trace divisible into chunks at round
boundaries with exactly the statistics of a whole run. The effect is confined
to the interleaving at the end of each round.)

Interleaving. Within a round, a CU's resident waves issue their memory
instructions round-robin: turn ``t`` takes the ``t``-th memory instruction of
slot 0, then slot 1, ... (a wave with none left is skipped). That stream, with
each instruction's line requests in order, drives the CU's vector L1. The L1
misses (and written-through stores) of all CUs reach the L2 interleaved
round-robin: ordered by (turn, CU, slot). Wave-uniform loads (space SCALAR)
go through the scalar cache shared by ``scalar.shared_by_cus`` neighbouring
CUs, in the same global order. SCRATCH is private memory backed by device
memory and is cached like GLOBAL. LDS instructions never reach the caches.

The L2 is one cache of all its slices' capacity: with lines interleaved over
slices by address, a line's slice only decides which slice's bandwidth it
uses, so the slices are counted (``l2_slice_lines``) but not simulated apart.

Latency of a load instruction is that of its slowest request: the L1 (or
scalar cache) hit latency, the L2 latency for an L1 miss that hits in the L2,
or the DRAM latency. Stores do not wait. These per-instruction latencies,
summed per wave, feed the timing model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ._warp import cpu_array
from .cache import CacheState, CacheStats, next_level_requests, simulate
from .coalescer import Requests
from .eventsim import N_PCC, PCC_CI, PCC_CU, issue_costs
from .hardware import GpuConfig
from .lds import LdsConflicts
from .program import MAX_PCS, Kind, Program, Space
from .replay import ReplayResult


@wp.kernel(enable_backward=False, module="cachemodel_memory")
def _issue_order_kernel(n_waves: int, n_rounds: int, cus: int, occ: int, cus_per_scalar: int,
                        wave_mem_start: wp.array(dtype=wp.int64), mem_k: wp.array(dtype=wp.int32),
                        req_start: wp.array(dtype=wp.int64), req_line: wp.array(dtype=wp.uint64),
                        req_write: wp.array(dtype=wp.uint8), k_scalar: wp.array(dtype=wp.uint8),
                        v_line: wp.array(dtype=wp.uint64), v_write: wp.array(dtype=wp.uint8),
                        v_inst: wp.array(dtype=wp.int32), v_k: wp.array(dtype=wp.int32),
                        v_pos: wp.array(dtype=wp.int64),
                        s_line: wp.array(dtype=wp.uint64), s_write: wp.array(dtype=wp.uint8),
                        s_inst: wp.array(dtype=wp.int32), s_k: wp.array(dtype=wp.int32),
                        s_pos: wp.array(dtype=wp.int64), with_pos: int, alive: wp.array(dtype=wp.int32)):
    # Round-robin issue: in each round, turn t takes the t-th cached memory
    # instruction of every resident wave, CU by CU, slot by slot. ``alive``
    # lists the round's waves that still have instructions, in that order.
    # (while loops: Warp's range loops cost about twice as much per step.)
    pos = wp.int64(0)
    nv = int(0)
    ns = int(0)
    wpr = cus * occ
    r = int(0)
    while r < n_rounds:
        n_alive = int(0)
        cu = int(0)
        while cu < cus:
            slot = int(0)
            while slot < occ:
                w = r * wpr + slot * cus + cu
                if w < n_waves:
                    if wave_mem_start[w] < wave_mem_start[w + 1]:
                        alive[n_alive] = w
                        n_alive += 1
                slot += 1
            cu += 1
        t = wp.int64(0)
        while n_alive > 0:
            kept = int(0)
            i = int(0)
            while i < n_alive:
                w = alive[i]
                wcu = w % cus
                k = mem_k[wave_mem_start[w] + t]
                q = req_start[k]
                q_end = req_start[k + 1]
                if k_scalar[k] != wp.uint8(0):
                    while q < q_end:
                        s_line[ns] = req_line[q]
                        s_write[ns] = req_write[q]
                        s_inst[ns] = wcu / cus_per_scalar
                        s_k[ns] = k
                        s_pos[ns] = pos
                        ns += 1
                        pos += wp.int64(1)
                        q += wp.int64(1)
                else:
                    while q < q_end:
                        v_line[nv] = req_line[q]
                        v_write[nv] = req_write[q]
                        v_inst[nv] = wcu
                        v_k[nv] = k
                        if with_pos != 0:
                            v_pos[nv] = pos
                        nv += 1
                        pos += wp.int64(1)
                        q += wp.int64(1)
                if wave_mem_start[w] + t + wp.int64(1) < wave_mem_start[w + 1]:
                    alive[kept] = w
                    kept += 1
                i += 1
            n_alive = kept
            t += wp.int64(1)
        r += 1


@wp.kernel(enable_backward=False, module="cachemodel_memory")
def _latency_kernel(req_k: wp.array(dtype=wp.int32), hit1: wp.array(dtype=wp.uint8),
                    next_src: wp.array(dtype=wp.int64), next_write: wp.array(dtype=wp.uint8),
                    hit2: wp.array(dtype=wp.uint8), lat1: int, lat2: int, lat_mem: int,
                    lat: wp.array(dtype=wp.int32), k_lat: wp.array(dtype=wp.int64)):
    n = req_k.shape[0]
    q = int(0)
    while q < n:
        lat[q] = wp.where(hit1[q] != wp.uint8(0), lat1, 0)
        q += 1
    j = int(0)
    while j < next_src.shape[0]:
        if next_write[j] == wp.uint8(0):
            lat[int(next_src[j])] = wp.where(hit2[j] != wp.uint8(0), lat2, lat_mem)
        j += 1
    q = int(0)
    while q < n:
        k = req_k[q]
        if wp.int64(lat[q]) > k_lat[k]:
            k_lat[k] = wp.int64(lat[q])
        q += 1


def _request_latency(req_k, hit1, next_src, next_write, hit2, lat1, gpu, k_lat) -> None:
    """Raise ``k_lat`` of each request's instruction to the latency of the level that served it."""
    if len(req_k) == 0:
        return
    wp.launch(_latency_kernel, dim=1, device="cpu", inputs=[
        cpu_array(req_k, wp.int32), cpu_array(np.ascontiguousarray(hit1).view(np.uint8), wp.uint8),
        cpu_array(np.ascontiguousarray(next_src, np.int64), wp.int64),
        cpu_array(np.ascontiguousarray(next_write).view(np.uint8), wp.uint8),
        cpu_array(np.ascontiguousarray(hit2).view(np.uint8), wp.uint8), int(lat1), int(gpu.l2.latency_cycles),
        int(gpu.dram.latency_cycles), wp.empty(len(req_k), dtype=wp.int32, device="cpu"), cpu_array(k_lat, wp.int64)])


@dataclass
class CuTotals:
    """Per-CU sums that the timing model needs (arrays of length ``cus``)."""

    waves: np.ndarray
    wave_instructions: np.ndarray
    issue_cycles: np.ndarray  #: VALU and memory-instruction issue cycles on the CU's SIMDs
    latency_cycles: np.ndarray  #: per-wave (issue + load latency) chains, summed over the CU's waves
    l1_lines: np.ndarray  #: line requests the CU's vector L1 served (hits and misses)
    lds_cycles: np.ndarray  #: LDS cycles including bank conflicts
    max_wave_latency: np.ndarray  #: longest single wave chain on the CU

    @classmethod
    def zeros(cls, cus: int) -> "CuTotals":
        return cls(*(np.zeros(cus, np.int64) for _ in range(7)))


@dataclass
class MemoryTotals:
    """Everything the hierarchy counted, accumulated over chunks."""

    l1: CacheStats
    scalar: CacheStats
    l2: CacheStats
    cu: CuTotals
    l2_slice_lines: np.ndarray
    scalar_cache_lines: np.ndarray
    dram_read_bytes: int = 0
    dram_write_bytes: int = 0
    requests: int = 0
    request_instructions: int = 0
    bytes_requested: int = 0
    lds_instructions: int = 0
    lds_cycles: int = 0
    lds_conflict_cycles: int = 0
    lds_active_halves: int = 0
    latency_hist: dict = field(default_factory=dict)
    #: L2 lines allocated by a write miss (byte-masked, no DRAM read), reported apart from read fills.
    l2_write_allocations: int = 0
    #: L2 read fills of lines present but only partly written (DRAM reads of the rest of the line).
    l2_partial_fills: int = 0

    def add_requests(self, req: Requests, lds: LdsConflicts) -> None:
        """Add a chunk's coalescer and LDS counts (the same in either timing model)."""
        self.requests += req.n_requests
        self.request_instructions += int(req.n_instructions)
        self.bytes_requested += int(req.bytes_requested)
        self.lds_instructions += lds.n_instructions
        self.lds_cycles += int(lds.cycles.sum())
        self.lds_conflict_cycles += int(lds.conflict_cycles.sum())
        self.lds_active_halves += int(lds.active_halves.sum())


class MemorySystem:
    """Caches of a whole GPU, fed chunk by chunk (each chunk whole dispatch rounds).

    Args:
        gpu: the hardware description.
        program: the variant's program (spaces, kinds and VALU work by pc).
        occupancy: waves resident per CU.
        seed: seed of the random replacement policy, if a cache uses it.
    """

    def __init__(self, gpu: GpuConfig, program: Program, occupancy: int, seed: int = 0):
        if occupancy < 1:
            raise ValueError(f"occupancy must be >= 1 wave per CU, got {occupancy}")
        if gpu.l1.line_bytes != gpu.l2.line_bytes or gpu.scalar.line_bytes != gpu.l2.line_bytes:
            raise ValueError("the model needs one line size for L1, scalar cache and L2 "
                             f"(got {gpu.l1.line_bytes}, {gpu.scalar.line_bytes}, {gpu.l2.line_bytes})")
        self.gpu = gpu
        self.program = program
        self.occupancy = int(occupancy)
        self.waves_per_round = gpu.cus * self.occupancy
        self.n_scalar = -(-gpu.cus // gpu.scalar.shared_by_cus)
        self.l1 = CacheState(gpu.l1, gpu.cus, seed=seed)
        self.scalar = CacheState(gpu.scalar, self.n_scalar, seed=seed + 1)
        self.l2 = CacheState(gpu.l2, 1, seed=seed + 2)
        self.totals = MemoryTotals(l1=CacheStats(), scalar=CacheStats(), l2=CacheStats(),
                                   cu=CuTotals.zeros(gpu.cus),
                                   l2_slice_lines=np.zeros(gpu.l2.slices, np.int64),
                                   scalar_cache_lines=np.zeros(self.n_scalar, np.int64))
        space = program.table("space")
        kind = program.table("kind")
        self._is_cached = np.isin(space, [Space.GLOBAL, Space.SCRATCH, Space.SCALAR])
        self._is_scalar = space == Space.SCALAR
        self._is_load = kind == Kind.LOAD
        # a wave instruction's own issue cycles, as the event model issues them (its compiled instructions by
        # class, or its declared VALU work)
        costs = issue_costs(program, gpu).reshape(MAX_PCS, N_PCC)
        self._issue = np.ceil(costs[:, PCC_CI] + costs[:, PCC_CU]).astype(np.int64)
        self._first_wave = 0
        self._buffers: dict = {}
        # per wave in dispatch order, one array per chunk (see :meth:`per_wave`)
        self._wave_l1_requests: list = []
        self._wave_l1_misses: list = []

    def _buffer(self, name: str, n: int, dtype) -> np.ndarray:
        # Chunks reuse their stream buffers: first writes to fresh memory cost
        # page faults that would take as long as the pass that fills them.
        buf = self._buffers.get(name)
        if buf is None or len(buf) < n:
            buf = np.empty(max(n, int(1.25 * n)), dtype)
            self._buffers[name] = buf
        return buf[:n]

    def interleave(self, rep: ReplayResult, req: Requests):
        """The chunk's requests in the GPU-wide issue order (see the module docstring).

        Returns:
            A dict of arrays, one entry per request in issue order: ``line``,
            ``write`` (bool), ``inst`` (the CU), ``k`` (its wave instruction).
        """
        return {k: v.copy() for k, v in self._issue_streams(rep, req, split=False)["vector"].items()}

    def _issue_streams(self, rep: ReplayResult, req: Requests, split: bool = True) -> dict:
        # Native: walks rounds, turns, CUs and slots, and writes each request of the
        # instruction issued there into the vector (L1) or scalar stream, with its
        # position in the GPU-wide order.
        gpu, occ = self.gpu, self.occupancy
        if self._first_wave % self.waves_per_round:
            raise ValueError("chunks must start at a dispatch round "
                             f"({self.waves_per_round} waves); this one starts at wave {self._first_wave}")
        g = self._first_wave + np.arange(rep.n_waves, dtype=np.int64)
        wave_cu = (g % gpu.cus).astype(np.int32)
        k_pc = rep.winstr_pc.astype(np.int64)
        mem_k = np.flatnonzero(self._is_cached[k_pc]).astype(np.int32)
        wave_mem_start = np.searchsorted(rep.winstr_wave[mem_k], np.arange(rep.n_waves + 1, dtype=np.int32))
        k_scalar = (self._is_scalar[k_pc] if split else np.zeros(len(k_pc), bool)).astype(np.uint8)
        n_req = np.diff(req.winstr_req_start)
        n_sca = int(n_req[k_scalar.view(bool)].sum()) if split else 0
        n_vec = req.n_requests - n_sca
        out = {"wave_cu": wave_cu}
        arrays = {}
        # issue positions are needed only to merge a scalar stream back in
        with_pos = n_sca > 0
        for name, n in (("vector", n_vec), ("scalar", n_sca)):
            arrays[name] = {"line": self._buffer(name + "line", n, np.uint64),
                            "write": self._buffer(name + "write", n, np.uint8),
                            "inst": self._buffer(name + "inst", n, np.int32),
                            "k": self._buffer(name + "k", n, np.int32),
                            "pos": self._buffer(name + "pos", n if with_pos else 0, np.int64)}
        v, sc = arrays["vector"], arrays["scalar"]
        n_rounds = -(-rep.n_waves // self.waves_per_round)
        if req.n_requests:
            wp.launch(_issue_order_kernel, dim=1, device="cpu", inputs=[
                rep.n_waves, n_rounds, gpu.cus, occ, gpu.scalar.shared_by_cus, cpu_array(wave_mem_start, wp.int64),
                cpu_array(mem_k, wp.int32), cpu_array(req.winstr_req_start, wp.int64),
                cpu_array(req.req_line, wp.uint64),
                cpu_array(req.req_write.view(np.uint8), wp.uint8), cpu_array(k_scalar, wp.uint8),
                cpu_array(v["line"], wp.uint64), cpu_array(v["write"], wp.uint8), cpu_array(v["inst"], wp.int32),
                cpu_array(v["k"], wp.int32), cpu_array(v["pos"], wp.int64),
                cpu_array(sc["line"], wp.uint64), cpu_array(sc["write"], wp.uint8), cpu_array(sc["inst"], wp.int32),
                cpu_array(sc["k"], wp.int32), cpu_array(sc["pos"], wp.int64), int(with_pos),
                wp.empty(self.waves_per_round, dtype=wp.int32, device="cpu")])
        for name in arrays:
            arrays[name]["write"] = arrays[name]["write"].view(bool)
        out.update(arrays)
        return out

    def process(self, rep: ReplayResult, req: Requests, lds: LdsConflicts) -> None:
        """Feed one chunk: its replay, coalesced requests and LDS cycles.

        The chunk's first wave must start a dispatch round (the caller chunks by
        whole rounds), except for the final, partial round.
        """
        gpu = self.gpu
        st = self._issue_streams(rep, req)
        self._first_wave += rep.n_waves
        wave_cu = st["wave_cu"].astype(np.int64)
        v, sc = st["vector"], st["scalar"]
        k_wave = rep.winstr_wave.astype(np.int64)
        k_pc = rep.winstr_pc.astype(np.int64)

        l1_res = simulate(gpu.l1, v["line"], v["write"], v["inst"], gpu.cus, state=self.l1)
        l1_next = next_level_requests(gpu.l1, v["line"], v["write"], l1_res)
        if len(sc["line"]):
            sc_res = simulate(gpu.scalar, sc["line"], sc["write"], sc["inst"], self.n_scalar, state=self.scalar)
            sc_next = next_level_requests(gpu.scalar, sc["line"], sc["write"], sc_res)
            # merge the two miss streams back into the GPU-wide order
            pos = np.concatenate([v["pos"][l1_next[2]], sc["pos"][sc_next[2]]])
            merge = np.argsort(pos, kind="stable")
            l2_line = np.concatenate([l1_next[0], sc_next[0]])[merge]
            l2_write = np.concatenate([l1_next[1], sc_next[1]])[merge]
        else:
            sc_res = None
            l2_line, l2_write = l1_next[0], l1_next[1]
        l2_res = simulate(gpu.l2, l2_line, l2_write, state=self.l2, return_writebacks=True)

        # instruction latency: the level that served its slowest request (loads only)
        k_lat = np.zeros(rep.n_winstr, np.int64)
        if len(sc["line"]):
            inv = np.empty_like(merge)
            inv[merge] = np.arange(len(merge))
            l2_hit_v, l2_hit_s = l2_res.hit[inv[:len(l1_next[0])]], l2_res.hit[inv[len(l1_next[0]):]]
            _request_latency(v["k"], l1_res.hit, l1_next[2], l1_next[1], l2_hit_v, gpu.l1.latency_cycles, gpu, k_lat)
            _request_latency(sc["k"], sc_res.hit, sc_next[2], sc_next[1], l2_hit_s, gpu.scalar.latency_cycles, gpu,
                             k_lat)
        else:
            _request_latency(v["k"], l1_res.hit, l1_next[2], l1_next[1], l2_res.hit, gpu.l1.latency_cycles, gpu,
                             k_lat)
        k_lat[~self._is_load[k_pc]] = 0
        lds_lat = np.zeros(rep.n_winstr, np.int64)
        lds_lat[lds.lds_winstr] = gpu.lds.latency_cycles + lds.conflict_cycles
        k_issue = self._issue[k_pc]
        if len(lds.lds_winstr):
            k_issue = k_issue.copy()
            # a conflicted LDS access keeps its SIMD waiting for the serialised cycles
            k_issue[lds.lds_winstr] += lds.conflict_cycles

        t = self.totals
        cu = t.cu
        wave_issue = np.bincount(k_wave, weights=k_issue, minlength=rep.n_waves).astype(np.int64)
        wave_chain = wave_issue + np.bincount(k_wave, weights=k_lat + lds_lat, minlength=rep.n_waves).astype(np.int64)
        n_cu = gpu.cus

        def per_cu(index, weights=None):
            return np.bincount(index, weights=weights, minlength=n_cu).astype(np.int64)

        cu.waves += per_cu(wave_cu)
        cu.wave_instructions += per_cu(wave_cu, np.diff(rep.wave_winstr_start))
        cu.issue_cycles += per_cu(wave_cu, wave_issue)
        cu.latency_cycles += per_cu(wave_cu, wave_chain)
        np.maximum.at(cu.max_wave_latency, wave_cu, wave_chain)
        cu.l1_lines += np.array([x.accesses for x in l1_res.instance_stats], np.int64)
        cu.lds_cycles += per_cu(wave_cu[k_wave[lds.lds_winstr]], lds.cycles)

        t.l1 = self.l1.stats()
        t.scalar = self.scalar.stats()
        t.l2 = self.l2.stats()
        t.l2_slice_lines += np.bincount((l2_line % np.uint64(gpu.l2.slices)).astype(np.int64),
                                        minlength=gpu.l2.slices)
        if sc_res is not None:
            t.scalar_cache_lines += np.array([x.accesses for x in sc_res.instance_stats], np.int64)
        # DRAM: reads fill L2 read misses (GCN's L2 writes with byte masks and fetches
        # nothing on a write miss); writes are dirty lines written back.
        t.dram_read_bytes += int(l2_res.stats.read_misses) * gpu.l2.line_bytes
        t.dram_write_bytes += int(l2_res.stats.writebacks) * gpu.l2.line_bytes
        t.add_requests(req, lds)
        v_wave = k_wave[v["k"]]
        self._wave_l1_requests.append(np.bincount(v_wave, minlength=rep.n_waves).astype(np.int64))
        self._wave_l1_misses.append(np.bincount(v_wave[~l1_res.hit.astype(bool)], minlength=rep.n_waves)
                                    .astype(np.int64))

    def per_wave(self) -> dict:
        """Per wave in dispatch order: ``l1_requests`` (vector line requests) and ``l1_misses``."""
        def cat(parts):
            return np.concatenate(parts) if parts else np.zeros(0, np.int64)

        return {"l1_requests": cat(self._wave_l1_requests), "l1_misses": cat(self._wave_l1_misses)}

    def finish(self) -> MemoryTotals:
        """Close the run: dirty L2 lines left at the end are written back to DRAM."""
        t = self.totals
        t.dram_write_bytes += int(self.l2.dirty_lines().sum()) * self.gpu.l2.line_bytes
        return t
