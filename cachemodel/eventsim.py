"""Per-CU event simulation of a GCN GPU running the replayed wave instructions.

This is the timing model (``--timing event``, the default). It is a
deterministic discrete-event simulation in one native Warp CPU kernel; the
caches are simulated inside it, so the order in which requests reach each
vector L1, scalar cache and the L2 is the order of simulated time, and cache
statistics and time come from the same execution.

Machine (numbers and their sources: :mod:`cachemodel.hardware`; [GCN], [OCL],
[CLRX] as cited there):

* ``cus`` compute units of ``simds_per_cu`` SIMDs; a CU holds ``occupancy``
  wave slots in blocks of one workgroup; slot ``i`` of a CU issues on SIMD
  ``i mod simds_per_cu``. GCN3's issue rules [GCN][OCL]: a SIMD gets an issue
  turn every 4 cycles; in a turn it issues up to one instruction of each type
  (vector ALU, scalar ALU or scalar memory, vector memory, LDS, branch), each
  from a different wave, so a wave issues at most one instruction a turn; a
  wave64 VALU instruction occupies the SIMD16 ``valu_cycles`` (4) cycles, a
  slower one (64-bit shifts, quarter-rate multiplies, FP64) its
  ``gpu.issue`` cycles. The model: each SIMD has a vector-ALU and a
  scalar-ALU unit that waves reserve for the cycles of their blocks of
  instructions; a wave's own time is the sum of its instructions' cycles (in
  order), so waves of one SIMD overlap one's scalar work with another's vector
  work, and a wave alone on its SIMD also pays the dependency stalls (an
  SALU waiting 16 cycles on a VALU carry, a branch on a flag just written)
  that other waves would hide [CLRX].
* Dynamic dispatch: workgroups go, in dispatch order, to the CU blocks that
  are free, in the order they became free (at the start: workgroup ``i`` to
  CU ``i mod cus``); a block is free when all waves of its workgroup have
  ended. Launch cost is not modelled.
* A wave runs its wave instructions in order. Instruction ``k``:

  1. waits for what it depends on: by default every load (and atomic) the
     wave issued before it (the address of a traversal's next fetch comes
     from the previous one's data); a program may declare instead, per
     instruction, which instructions' results it needs
     (:attr:`~cachemodel.program.Instr.waits_for`);
  2. issues its compiled instructions up to its data (the *issue* part of its
     :class:`~cachemodel.program.Cost`: address arithmetic, loop control,
     EXEC-mask moves, ``s_waitcnt``, the access itself; for a store or marker
     all of them) by class at :func:`issue_costs`' cycles, plus the optional
     per-instruction overhead (:class:`~cachemodel.timing.Calibration`, of
     which only the VALU share holds the SIMD); an instruction without a cost
     issues ``address_valu_ops`` (an access) or ``valu_ops`` (a marker) VALU
     operations;
  3. a GLOBAL or SCRATCH access goes through the CU's texture addresser (TA),
     one instruction at a time, ``wave_size / ta_addresses_per_cycle`` cycles
     for each of its vector memory instructions (16 a wave64 instruction, a
     dword or a dwordx4; a 64-byte node read as four dwordx4 64);
     its line requests then enter the L1, one per cycle; a hit returns after
     the L1 latency; a miss (and every store, the L1 being write-through)
     takes one of the CU's ``l1_miss_limit`` miss slots, reaches its L2 slice
     after half the L2 latency, is served in the slice's bandwidth, and an L2
     miss in DRAM's bandwidth; LDS accesses use the CU's LDS for their
     conflict-serialised cycles; SCALAR loads the CU group's scalar cache.
     Every latency is a load-to-use total: an unloaded one-instruction load
     served by a level takes the level's latency from issue to data, so the
     legs after the TA pass take the rest. A load the compiled code reads in
     pieces, each awaited before the next issues, waits one L1 load-to-use
     latency more a later piece (the triangle's three ``dwordx4``);
  4. a load's *use* part (its consumer, from the compiled wait for its data
     on: the box test after a node fetch; ``valu_ops`` without a cost) waits
     for its data.

* GCN3 wait rules [ISA3 sec. 4.4]: ``vmcnt`` counts vector-memory loads *and
  stores* and decrements in issue order, so waiting for a load also waits
  for every earlier vector access, stores included (a separate store counter
  came only with GFX10); ``lgkmcnt`` covers LDS and scalar memory, also
  treated in order. A store completes when the L2 acknowledges it; an atomic
  when the L2 returns its old value; an LDS load after its LDS cycles and
  the LDS latency, an LDS store after its cycles.
* ``Kind.BARRIER``: the waves of a workgroup wait until every wave of it
  still running has arrived (waves that ended count as arrived, as
  ``s_barrier`` treats terminated waves).
* Shared resources with queues: each L2 slice and DRAM serve lines at their
  bandwidth in time buckets of :data:`BUCKET_CYCLES` cycles, so a request
  arriving earlier in simulated time is never queued behind one arriving
  later; the CU-local ones (SIMDs, TA, L1 port, LDS, scalar issue) are FIFO.
* L2 slices: ``slice = xor-fold(addr / l2_interleave_bytes) mod slices`` (a
  hashed interleave, :func:`l2_slice`).
* The L2 is write-back with byte-masked lines: each line keeps the mask of the
  bytes it holds (written, or read from DRAM); a write miss allocates the line
  without reading DRAM; a read of a line whose mask is not whole reads it
  from DRAM (a "partial fill"), so DRAM reads are exactly the L2's read fills.
  A write's mask is the union of its lanes' bytes on the line.

Simplifications (documented, not hidden): a wave's block of instructions
(an issue or a use part) holds each SIMD unit it uses as one reservation from
the block's start, so waves on a SIMD interleave between blocks, not between
single instructions, and the branch, LDS and vector-memory issue slots are
not contended at the SIMD (their units are: the TA, the LDS); a later piece of
a load read in awaited pieces holds the TA with the first (its lines came
with the first); the texture-data return path (TD) is not a separate queue;
LDS and scalar accesses have separate per-CU paths; the TA processes all
``wave_size`` lanes of an instruction whatever its EXEC mask (ASSUMPTION); a
hit on a line still being filled waits for the fill; a wave's slot is
released when its last accesses have completed (``s_endpgm``); dispatch has
no launch cost; scratch addresses keep the trace's slab per
wave (hardware reuses a slab per resident slot: the footprint, not the
per-wave pattern, is overstated).

Events are pops of a priority queue of wave slots keyed by (time, slot) (a
tournament tree over the slots), so the run is deterministic. All state lives in arrays that persist between calls:
a chunk of the trace is simulated until a free block needs a workgroup that
has not been fed yet, and the next call resumes exactly there, so any chunking
gives bit-identical results (see :class:`EventSimulator`).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ._warp import cpu_array
from .hardware import IssueConfig
from .host import HugeArena, huge_zeros
from .program import MAX_PCS, Kind, Space

assert MAX_PCS <= 256  # the instruction store keeps a pc in a byte

#: Width of the time buckets in which L2 slices and DRAM count the lines they serve.
BUCKET_CYCLES = 16
#: Buckets kept per resource (a ring, indexed by a mask: a power of two; the horizon must exceed any
#: queue: 64 Ki cycles).
BUCKET_RING = 4096

NO_LINE = wp.constant(wp.uint64(0xFFFFFFFFFFFFFFFF))

# phases of a wave slot
PH_ISSUE = wp.constant(0)
PH_VALU = wp.constant(1)
PH_BARRIER = wp.constant(2)

# wave-cycle causes (acc)
CAUSES = ("issue", "simd_contention", "vmcnt_wait", "lgkmcnt_wait", "ta_queue", "lds_queue",
          "scalar_queue", "barrier")
# the components of the loads waited for on vmcnt (vmc)
VM_PARTS = ("ta", "l1_queue", "l1", "miss_queue", "l2_queue", "l2", "dram_queue", "dram", "vmcnt_order")
N_CAUSES = len(CAUSES)
N_VM = len(VM_PARTS)
# their indices in acc, vmc (and a wave's s_parts) and a CU's row of busy
(A_ISSUE, A_SIMD_CONTENTION, A_VMCNT_WAIT, A_LGKMCNT_WAIT, A_TA_QUEUE, A_LDS_QUEUE, A_SCALAR_QUEUE,
 A_BARRIER) = range(N_CAUSES)
V_TA, V_L1_QUEUE, V_L1, V_MISS_QUEUE, V_L2_QUEUE, V_L2, V_DRAM_QUEUE, V_DRAM, V_ORDER = range(N_VM)
#: Per-CU resources whose busy cycles the simulation counts (busy: one row of these per CU).
BUSY = ("simd", "ta", "l1", "lds", "scalar", "salu")
N_BUSY = len(BUSY)
B_SIMD, B_TA, B_L1, B_LDS, B_SCALAR, B_SALU = range(N_BUSY)

# per-pc issue costs (pc_cost, N_PCC a pc): the wave's cycles, its SIMD's vector-ALU and scalar-ALU cycles and the
# dependency stalls (paid only by a wave alone on its SIMD) of the issue part and of the use part (after the data),
# and the extra latency of a load's serialised round trips
(PCC_CI, PCC_VI, PCC_SI, PCC_XI, PCC_CU, PCC_VU, PCC_SU, PCC_XU, PCC_RTX) = range(9)
N_PCC = 9

# instruction kinds and memory spaces as the kernel compares them (cachemodel.program's codes)
K_LOAD, K_STORE, K_ATOMIC, K_BARRIER, K_MARKER = (int(k) for k in (Kind.LOAD, Kind.STORE, Kind.ATOMIC, Kind.BARRIER,
                                                                   Kind.MARKER))
SP_GLOBAL, SP_LDS, SP_SCRATCH, SP_SCALAR = (int(x) for x in (Space.GLOBAL, Space.LDS, Space.SCRATCH, Space.SCALAR))

# integer state (ist)
IS_HEAP_N, IS_FIFO_HEAD, IS_FIFO_TAIL, IS_NEXT_WG, IS_STARTED = range(5)
N_IST = 8

# counters (cnt)
(C_L1_READS, C_L1_WRITES, C_L1_READ_MISSES, C_L1_WRITE_MISSES, C_L1_FILLS, C_L1_EVICT,
 C_SC_READS, C_SC_WRITES, C_SC_READ_MISSES, C_SC_WRITE_MISSES, C_SC_FILLS, C_SC_EVICT,
 C_L2_READS, C_L2_WRITES, C_L2_READ_MISSES, C_L2_WRITE_MISSES, C_L2_EVICT, C_L2_WB,
 C_L2_WALLOC, C_L2_PARTIAL, C_DRAM_READ_LINES, C_DRAM_WRITE_LINES, C_LOADS, C_BARRIERS) = range(24)
N_CNT = 32

# float accumulators (fac): makespan, last event
F_END, F_LOAD_LAT = range(2)
N_FAC = 4

# integer config (cfi)
(CI_CUS, CI_OCC, CI_SIMDS, CI_WPW, CI_L1_SETS, CI_L1_WAYS, CI_SC_SETS, CI_SC_WAYS, CI_SC_SHARE,
 CI_L2_SETS, CI_L2_WAYS, CI_SLICES, CI_IL_SHIFT, CI_MISS_LIMIT, CI_DRAM_CAP, CI_SLICE_CAP, CI_LINE_BYTES,
 CI_SLICE_BITS, CI_WAITED) = range(19)
N_CFI = 20
# float config (cff)
(CF_VALU, CF_ADDR_OPS, CF_OVERHEAD, CF_LAT1, CF_LAT_SC, CF_LAT2, CF_LAT_MEM, CF_LAT_LDS, CF_BUCKET,
 CF_DRAM_SERVICE, CF_SLICE_SERVICE, CF_SHARE, CF_TA1) = range(13)
N_CFF = 13


def l2_slice(line: np.ndarray, line_bytes: int, interleave_bytes: int, slices: int) -> np.ndarray:
    """The L2 slice of each line: the xor-fold of the interleave-granule index (numpy reference).

    ``g = line * line_bytes // interleave_bytes``; the slice is the XOR of
    ``g``'s successive ``log2(slices)``-bit groups, so strides of any power of
    two spread over all slices.
    """
    bits = slices.bit_length() - 1
    g = (np.asarray(line, np.uint64) << np.uint64(line_bytes.bit_length() - 1)) >> np.uint64(
        interleave_bytes.bit_length() - 1)
    s = np.zeros_like(g)
    if bits == 0:
        return s.astype(np.int64)
    mask = np.uint64(slices - 1)
    while np.any(g):
        s ^= g & mask
        g >>= np.uint64(bits)
    return s.astype(np.int64)


# A write-through cache's counters (the vector L1's from C_L1_READS, the scalar caches' from
# C_SC_READS) in this order, offsets from the first.
WT_READS, WT_WRITES, WT_READ_MISSES, WT_WRITE_MISSES, WT_FILLS, WT_EVICT = range(6)
assert (C_L1_WRITES, C_L1_READ_MISSES, C_L1_WRITE_MISSES, C_L1_FILLS, C_L1_EVICT) == tuple(
    C_L1_READS + i for i in range(1, 6)) and C_SC_EVICT - C_SC_READS == WT_EVICT


# --- the memory path in native code -------------------------------------------------------------
# The event loop is native code on the raw arrays: Warp's indexing (stride products, negative-index
# wraps, each of some 80 arrays' strides and shapes reloaded from the stack) cost more than the
# model's own work. It is the Warp kernel it replaced statement for statement: one floating-point
# operation a statement and no contraction into fused multiply-adds (as Warp's generated code),
# maxima as Warp's float max (the first operand on ties), so every result is bit-identical.
# reserve: the earliest bucket at or after t with room; the start is t, or the bucket's next free
# position when the request spills into a later bucket. A spill past a full bucket jumps to the
# resource's spill frontier (the buckets up to it filled in order), so a long queue costs one step,
# not one per bucket. A ring entry packs (bucket << 16) | lines. l2_access: one line request at the
# L2 (done; its slice queue, DRAM queue and whether DRAM served it), l2_full holding each line's
# byte mask (the bytes written or read from DRAM).
_NATIVE_MEMORY = """
    auto fmax_ = [](double a, double b) -> double { return (a >= b) ? a : ((b == b) ? b : a); };
    const unsigned long long NO = 0xFFFFFFFFFFFFFFFFull;
    long long* cn = cnt.data;
    const long long* ci = cfi.data;
    const double* cf = cff.data;
    auto reserve = [&](long long* ring, long long* front, int r, double t, double bucket, int cap,
                       double service) -> double {
        int base = r * %(ring)d;
        double inv = 1.0 / bucket;
        double tb = t * inv;
        long long b = (long long)floor(tb);
        int first = 1;
        while (true) {
            int i = base + (int)(b & (long long)(%(ring)d - 1));
            long long e = ring[i];
            if ((e >> 16) != b)
                e = b << 16;
            int used = (int)(e & 0xFFFFll);
            if (used < cap) {
                double x = (double)b * bucket;
                double y = (double)used * service;
                double start = fmax_(t, x + y);
                ring[i] = e + 1;
                if (first == 0)
                    front[r] = b;
                return start;
            }
            if (first != 0) {
                long long nb = b + 1;
                b = nb > front[r] ? nb : front[r];
                first = 0;
            } else {
                b = b + 1;
            }
        }
    };
    auto find = [&](const unsigned long long* tags, int base, int ways, unsigned long long ln) -> int {
        for (int i = 0; i < ways; ++i)
            if (tags[base + i] == ln)
                return i;
        return -1;
    };
    auto victim = [&](const unsigned long long* tags, const long long* stamps, int base, int ways) -> int {
        int v = 0;
        long long best = stamps[base];
        for (int i = 0; i < ways; ++i) {
            if (tags[base + i] == NO)
                return i;
            if (stamps[base + i] < best) {
                best = stamps[base + i];
                v = i;
            }
        }
        return v;
    };
    // one line request at the L2 (_l2_access): done; l2q, dq, dram through the references
    auto l2_access = [&](unsigned long long ln, int write, int atomic, unsigned long long wmask, double t_arrive,
                         double& l2q, double& dq, int& dram) -> double {
        const unsigned long long ones = 0xFFFFFFFFFFFFFFFFull;
        int slices = (int)ci[%(CI_SLICES)d];
        int s = 0;
        {
            unsigned long long g = ln >> (unsigned long long)(int)ci[%(CI_IL_SHIFT)d];
            if (slices != 1) {
                int sh = (int)ci[%(CI_SLICE_BITS)d];
                while (sh < 64) {
                    g = g ^ (g >> (unsigned long long)sh);
                    sh = sh * 2;
                }
                s = (int)(g & (unsigned long long)(slices - 1));
            }
        }
        slice_lines.data[s] = slice_lines.data[s] + 1;
        double bucket = cf[%(CF_BUCKET)d];
        double start = reserve(sl_tag.data, sl_front.data, s, t_arrive, bucket, (int)ci[%(CI_SLICE_CAP)d],
                               cf[%(CF_SLICE_SERVICE)d]);
        l2q = start - t_arrive;
        double lat2 = cf[%(CF_LAT2)d];
        double half = lat2 * 0.5;
        int ways = (int)ci[%(CI_L2_WAYS)d];
        int base = (int)(ln & (unsigned long long)(ci[%(CI_L2_SETS)d] - 1)) * ways;
        long long clk = l2_clock.data[0] + 1;
        l2_clock.data[0] = clk;
        unsigned long long* tags = l2_tags.data;
        unsigned long long* full = l2_full.data;
        int w = find(tags, base, ways, ln);
        int needs_data = 0;
        if (write != 0 && atomic == 0) {
            cn[%(C_L2_WRITES)d] += 1;
            if (w < 0) {
                cn[%(C_L2_WRITE_MISSES)d] += 1;
                cn[%(C_L2_WALLOC)d] += 1;
            }
        } else {
            cn[%(C_L2_READS)d] += 1;
            needs_data = 1;
            if (w < 0) {
                cn[%(C_L2_READ_MISSES)d] += 1;
            } else if (full[base + w] != ones) {
                cn[%(C_L2_READ_MISSES)d] += 1;
                cn[%(C_L2_PARTIAL)d] += 1;
            }
        }
        dram = 0;
        dq = 0.0;
        double done = start + (lat2 - half);
        double dram_service = cf[%(CF_DRAM_SERVICE)d];
        int dcap = (int)ci[%(CI_DRAM_CAP)d];
        if (w < 0) {
            w = victim(tags, l2_stamps.data, base, ways);
            if (tags[base + w] != NO) {
                cn[%(C_L2_EVICT)d] += 1;
                if (l2_dirty.data[base + w] != 0) {
                    cn[%(C_L2_WB)d] += 1;
                    cn[%(C_DRAM_WRITE_LINES)d] += 1;
                    reserve(dr_tag.data, dr_front.data, 0, start, bucket, dcap, dram_service);
                }
            }
            tags[base + w] = ln;
            l2_dirty.data[base + w] = 0;
            full[base + w] = 0;
            l2_ready.data[base + w] = 0.0;
        }
        if (needs_data != 0 && full[base + w] != ones) {
            cn[%(C_DRAM_READ_LINES)d] += 1;
            double d0 = reserve(dr_tag.data, dr_front.data, 0, start, bucket, dcap, dram_service);
            dq = d0 - start;
            done = d0 + (cf[%(CF_LAT_MEM)d] - half);
            dram = 1;
            full[base + w] = ones;
            l2_ready.data[base + w] = done;
        } else if (needs_data != 0) {
            done = fmax_(done, l2_ready.data[base + w]);
        }
        if (write != 0) {
            l2_dirty.data[base + w] = 1;
            full[base + w] = full[base + w] | wmask;
        }
        l2_stamps.data[base + w] = clk;
        return done;
    };
"""


def _native_memory() -> str:
    g = globals()
    names = {k: g[k] for k in g if k.startswith(("CI_", "CF_", "C_"))}
    return _NATIVE_MEMORY % dict(names, ring=BUCKET_RING)


def _event_loop_source() -> str:
    g = globals()
    names = {k: g[k] for k in g if k.startswith(("CI_", "CF_", "C_", "A_", "V_", "B_", "PCC_", "K_", "SP_", "IS_",
                                                   "F_", "N_"))}
    # the structs' fields under their own names, so the C++ reads as if each array were an argument
    aliases = "".join(f"    auto& {name} = {arg}.{name};\n"
                      for arg, struct in (("state", _EventState), ("call", _EventCall)) for name in struct.vars)
    loop = _EVENT_LOOP % dict(names, MAX_PCS=MAX_PCS)
    return "\n#pragma clang fp contract(off)\n" + aliases + _native_memory() + loop  # the pragma opens the body


_EVENT_LOOP = """
    // ---- the event loop (the Warp kernel's body before it moved here, statement for statement) ----
    const long long ALLW = (long long)0xFFFFFFFFFFFFFFFFull;
    long long* IST = ist.data;
    double* FAC = fac.data;
    double* acc_ = acc.data;
    double* vmc_ = vmc.data;
    double* busy_ = busy.data;
    double* heap_key = heap_t.data;
    int* tree = heap_s.data;
    const int p2 = (int)(heap_s.shape[0] / 2);
    long long* s_wave_ = s_wave.data;
    long long* s_k_ = s_k.data;
    int* s_phase_ = s_phase.data;
    int* s_upc_ = s_upc.data;
    double* s_wait_t_ = s_wait_t.data;
    double* s_start_ = s_start.data;
    double* s_vm_ = s_vm.data;
    double* s_vml_ = s_vml.data;
    double* s_lg_ = s_lg.data;
    double* s_lgl_ = s_lgl.data;
    double* s_pc_ready_ = s_pc_ready.data;
    double* s_parts_ = s_parts.data;
    long long* s_l1req_ = s_l1req.data;
    long long* s_l1miss_ = s_l1miss.data;
    double* simd_free_ = simd_free.data;
    double* salu_free_ = salu_free.data;
    int* simd_waves_ = simd_waves.data;
    const int* pc_kind_ = pc_kind.data;
    const int* pc_space_ = pc_space.data;
    const double* pc_cost_ = pc_cost.data;
    const double* pc_ta_ = pc_ta.data;
    const unsigned long long* pc_wait_ = pc_wait.data;
    const unsigned char* k_pc_ = k_pc.data;
    const int* k_req_ = k_req.data;
    const int* k_lds_ = k_lds.data;
    const long long* w_kstart_ = w_kstart.data;
    const long long* w_kend_ = w_kend.data;
    const long long* w_gid_ = w_gid.data;
    int cus = (int)ci[%(CI_CUS)d];
    int occ = (int)ci[%(CI_OCC)d];
    int simds = (int)ci[%(CI_SIMDS)d];
    int wpw = (int)ci[%(CI_WPW)d];
    int bpc = occ / wpw;
    int n_blocks = cus * bpc;
    unsigned long long l1_sets = (unsigned long long)ci[%(CI_L1_SETS)d];
    int l1_ways = (int)ci[%(CI_L1_WAYS)d];
    unsigned long long l1_mask = l1_sets - 1ull;
    unsigned long long sc_sets = (unsigned long long)ci[%(CI_SC_SETS)d];
    int sc_ways = (int)ci[%(CI_SC_WAYS)d];
    unsigned long long sc_mask = sc_sets - 1ull;
    int sc_share = (int)ci[%(CI_SC_SHARE)d];
    int miss_limit = (int)ci[%(CI_MISS_LIMIT)d];
    double valu_c = cf[%(CF_VALU)d];
    double lat1 = cf[%(CF_LAT1)d];
    double lat_sc = cf[%(CF_LAT_SC)d];
    double lat2h = cf[%(CF_LAT2)d] * 0.5;
    double lat_lds = cf[%(CF_LAT_LDS)d];
    double ovh_c = cf[%(CF_OVERHEAD)d] * valu_c;
    double ovh_s0 = cf[%(CF_OVERHEAD)d] * cf[%(CF_SHARE)d];
    double ovh_s = ovh_s0 * valu_c;
    const double zero = 0.0;
    // the pcs some instruction waits for (Instr.waits_for): only their ready times are ever read
    const unsigned long long waited = (unsigned long long)ci[%(CI_WAITED)d];

    // The wave-slot queue: a tournament tree over the slots. heap_t: each slot's time (+inf while it
    // is not queued); node n of heap_k / heap_s (2 * p2 of them, node 1 the root, node p2 + s slot s):
    // the earliest (time, slot) of its subtree, its time as an order-preserving integer (t + 0.0 makes
    // -0.0 +0.0, equal as doubles are; then the sign flip of the usual float-to-integer order), so a
    // step to the root compares one 96-bit integer: (time, slot) as a binary heap orders them.
    unsigned long long* node_k = heap_k.data;
    auto order_key = [](double t) -> unsigned long long {
        double c = t + 0.0;
        unsigned long long b;
        __builtin_memcpy(&b, &c, 8);
        return (b >> 63) ? ~b : (b | 0x8000000000000000ull);
    };
    auto queue_set = [&](int slot, double t) {
        heap_key[slot] = t;
        unsigned __int128 cw = ((unsigned __int128)order_key(t) << 32) | (unsigned)slot;
        int n = p2 + slot;
        node_k[n] = (unsigned long long)(cw >> 32);
        while (n > 1) {
            int o = n ^ 1;
            unsigned __int128 co = ((unsigned __int128)node_k[o] << 32) | (unsigned)tree[o];
            cw = co < cw ? co : cw;
            n >>= 1;
            node_k[n] = (unsigned long long)(cw >> 32);
            tree[n] = (int)(unsigned)cw;
        }
    };
    auto push = [&](double t, int slot) {
        queue_set(slot, t);
        IST[%(IS_HEAP_N)d] = IST[%(IS_HEAP_N)d] + 1;
    };
    auto release_barrier = [&](double t, int base_slot, int slot) {
        for (int i = 0; i < wpw; ++i) {
            int o = base_slot + i;
            if (o != slot && s_wave_[o] >= 0 && s_phase_[o] == 2) {
                acc_[%(A_BARRIER)d] = acc_[%(A_BARRIER)d] + (t - s_wait_t_[o]);
                s_phase_[o] = 0;
                push(t, o);
            }
        }
    };
    auto vmcnt_wait = [&](int o, double wait) {
        acc_[%(A_VMCNT_WAIT)d] = acc_[%(A_VMCNT_WAIT)d] + wait;
        double tot = 0.0;
        for (int q = 0; q < %(N_VM)d; ++q)
            tot = tot + s_parts_[o + q];
        if (tot > 0.0) {
            for (int q = 0; q < %(N_VM)d; ++q) {
                double x = wait * s_parts_[o + q];
                vmc_[q] = vmc_[q] + x / tot;
            }
        } else {
            vmc_[%(V_ORDER)d] = vmc_[%(V_ORDER)d] + wait;
        }
    };
    auto simd_start = [&](double now, int simd, double v, double sc) -> double {
        double s0 = now;
        if (v > 0.0)
            s0 = fmax_(s0, simd_free_[simd]);
        if (sc > 0.0)
            s0 = fmax_(s0, salu_free_[simd]);
        return s0;
    };
    auto simd_reserve = [&](double s0, int simd, int cu, double v, double sc) {
        if (v > 0.0) {
            simd_free_[simd] = s0 + v;
            busy_[cu * %(N_BUSY)d + %(B_SIMD)d] = busy_[cu * %(N_BUSY)d + %(B_SIMD)d] + v;
        }
        if (sc > 0.0) {
            salu_free_[simd] = s0 + sc;
            busy_[cu * %(N_BUSY)d + %(B_SALU)d] = busy_[cu * %(N_BUSY)d + %(B_SALU)d] + sc;
        }
    };
    // _write_through_lookup: the way, when a read hit's data is there (dq), whether it missed
    auto wt_lookup = [&](unsigned long long* tags, long long* stamps, double* ready, int base, int ways,
                         unsigned long long ln, long long clk, int is_write, double t_hit, int c0,
                         double& dq, int& miss) -> int {
        int hw = find(tags, base, ways, ln);
        dq = t_hit;
        miss = 0;
        if (is_write != 0) {
            cn[c0 + 1] += 1;
            if (hw >= 0) {
                stamps[base + hw] = clk;
            } else {
                cn[c0 + 3] += 1;
                miss = 1;
            }
        } else {
            cn[c0 + 0] += 1;
            if (hw >= 0) {
                stamps[base + hw] = clk;
                dq = fmax_(t_hit, ready[base + hw]);
            } else {
                cn[c0 + 2] += 1;
                cn[c0 + 4] += 1;
                int v = victim(tags, stamps, base, ways);
                if (tags[base + v] != NO)
                    cn[c0 + 5] += 1;
                tags[base + v] = ln;
                stamps[base + v] = clk;
                hw = v;
                miss = 1;
            }
        }
        return hw;
    };

    if (IST[%(IS_STARTED)d] == 0) {
        for (int bb = 0; bb < bpc; ++bb) {
            for (int cc = 0; cc < cus; ++cc) {
                int j = (int)IST[%(IS_FIFO_TAIL)d] %% n_blocks;
                fifo_blk.data[j] = cc * bpc + bb;
                fifo_t.data[j] = zero;
                IST[%(IS_FIFO_TAIL)d] = IST[%(IS_FIFO_TAIL)d] + 1;
            }
        }
        IST[%(IS_STARTED)d] = 1;
    }
    int n_ret = 0;
    while (true) {
        int paused = 0;
        while (IST[%(IS_FIFO_HEAD)d] < IST[%(IS_FIFO_TAIL)d]) {
            long long wg = IST[%(IS_NEXT_WG)d];
            long long g0 = wg * (long long)wpw;
            if (g0 >= n_waves_avail) {
                if (final_ == 0)
                    paused = 1;
                break;
            }
            long long rem = n_waves_avail - g0;
            int n_w = (int)((long long)wpw < rem ? (long long)wpw : rem);
            if (n_w < wpw && final_ == 0) {
                paused = 1;
                break;
            }
            int j = (int)IST[%(IS_FIFO_HEAD)d] %% n_blocks;
            int blk = fifo_blk.data[j];
            double t0 = fifo_t.data[j];
            IST[%(IS_FIFO_HEAD)d] = IST[%(IS_FIFO_HEAD)d] + 1;
            IST[%(IS_NEXT_WG)d] = wg + 1;
            blk_alive.data[blk] = n_w;
            blk_arrived.data[blk] = 0;
            int cu = blk / bpc;
            for (int i = 0; i < n_w; ++i) {
                int slot = cu * occ + (blk %% bpc) * wpw + i;
                int wi = first_new + (int)(g0 - first_new_gid) + i;
                s_wave_[slot] = (long long)wi;
                s_k_[slot] = w_kstart_[wi];
                s_phase_[slot] = 0;
                s_start_[slot] = t0;
                s_vm_[slot] = t0;
                s_vml_[slot] = t0;
                s_lg_[slot] = t0;
                s_lgl_[slot] = t0;
                s_l1req_[slot] = 0;
                s_l1miss_[slot] = 0;
                int sd = cu * simds + (slot %% occ) %% simds;
                simd_waves_[sd] = simd_waves_[sd] + 1;
                for (int p = 0; p < %(MAX_PCS)d; ++p)
                    if ((waited >> p) & 1ull)
                        s_pc_ready_[slot * %(MAX_PCS)d + p] = t0;
                push(t0, slot);
            }
        }
        if (paused != 0)
            break;
        if (IST[%(IS_HEAP_N)d] == 0)
            break;
        // the earliest (time, slot): it stays queued at its time until its next time is set below
        int slot = tree[1];
        double now = heap_key[slot];
        int cu = slot / occ;
        int local = slot %% occ;
        int simd = cu * simds + local %% simds;
        int blk = cu * bpc + local / wpw;
        int wi = (int)s_wave_[slot];
        double nxt = now;
        int pushf = 1;
        if (s_phase_[slot] == 1) {
            int up = s_upc_[slot] * %(N_PCC)d;
            double cw = pc_cost_[up + %(PCC_CU)d];
            if (simd_waves_[simd] == 1)
                cw = cw + pc_cost_[up + %(PCC_XU)d];
            double s0 = simd_start(now, simd, pc_cost_[up + %(PCC_VU)d], pc_cost_[up + %(PCC_SU)d]);
            acc_[%(A_SIMD_CONTENTION)d] = acc_[%(A_SIMD_CONTENTION)d] + (s0 - now);
            simd_reserve(s0, simd, cu, pc_cost_[up + %(PCC_VU)d], pc_cost_[up + %(PCC_SU)d]);
            acc_[%(A_ISSUE)d] = acc_[%(A_ISSUE)d] + cw;
            nxt = s0 + cw;
            s_phase_[slot] = 0;
        } else {
            long long k = s_k_[slot];
            double pend = fmax_(s_vm_[slot], s_lg_[slot]);
            if (k >= w_kend_[wi] && pend > now) {
                if (s_vm_[slot] >= s_lg_[slot]) {
                    acc_[%(A_VMCNT_WAIT)d] = acc_[%(A_VMCNT_WAIT)d] + (pend - now);
                    vmc_[%(V_ORDER)d] = vmc_[%(V_ORDER)d] + (pend - now);
                } else {
                    acc_[%(A_LGKMCNT_WAIT)d] = acc_[%(A_LGKMCNT_WAIT)d] + (pend - now);
                }
                nxt = pend;
            } else if (k >= w_kend_[wi]) {
                pushf = 0;
                r_gid.data[n_ret] = w_gid_[wi];
                r_start.data[n_ret] = s_start_[slot];
                r_end.data[n_ret] = now;
                r_l1req.data[n_ret] = s_l1req_[slot];
                r_l1miss.data[n_ret] = s_l1miss_[slot];
                n_ret += 1;
                s_wave_[slot] = -1;
                simd_waves_[simd] = simd_waves_[simd] - 1;
                cu_last.data[cu] = fmax_(cu_last.data[cu], now);
                FAC[%(F_END)d] = fmax_(FAC[%(F_END)d], now);
                blk_alive.data[blk] = blk_alive.data[blk] - 1;
                if (blk_alive.data[blk] == 0) {
                    int j = (int)IST[%(IS_FIFO_TAIL)d] %% n_blocks;
                    fifo_blk.data[j] = blk;
                    fifo_t.data[j] = now;
                    IST[%(IS_FIFO_TAIL)d] = IST[%(IS_FIFO_TAIL)d] + 1;
                } else if (blk_arrived.data[blk] > 0 && blk_arrived.data[blk] >= blk_alive.data[blk]) {
                    release_barrier(now, cu * occ + (local / wpw) * wpw, slot);
                    blk_arrived.data[blk] = 0;
                }
            } else {
                int pc = k_pc_[k];
                // Each resident wave reads its own stream of the store, some 1,000 streams interleaved: more
                // than the host's prefetcher follows, and the store is far larger than its caches, so each
                // new line was a DRAM miss on the loop's critical path. Ask for this wave's next lines now;
                // a prefetch never faults, past the end included, and changes no result.
                __builtin_prefetch(k_pc_ + k + 128);
                __builtin_prefetch(k_req_ + k + 32);
                __builtin_prefetch(k_lds_ + k + 32);
                int kind = pc_kind_[pc];
                int space = pc_space_[pc];
                double dep = now;
                int dep_lgkm = 0;
                unsigned long long wm = pc_wait_[pc];
                if (wm == 0xFFFFFFFFFFFFFFFFull) {
                    if (s_lgl_[slot] > s_vml_[slot]) {
                        dep = fmax_(now, s_lgl_[slot]);
                        dep_lgkm = 1;
                    } else {
                        dep = fmax_(now, s_vml_[slot]);
                    }
                } else {
                    while (wm != 0ull) {
                        unsigned long long low = wm & (0ull - wm);
                        int p = __builtin_popcountll(low - 1ull);
                        if (s_pc_ready_[slot * %(MAX_PCS)d + p] > dep) {
                            dep = s_pc_ready_[slot * %(MAX_PCS)d + p];
                            dep_lgkm = 0;
                            if (pc_space_[p] == %(SP_LDS)d)
                                dep_lgkm = 1;
                            if (pc_space_[p] == %(SP_SCALAR)d)
                                dep_lgkm = 1;
                        }
                        wm = wm ^ low;
                    }
                }
                if (dep > now) {
                    if (dep_lgkm != 0)
                        acc_[%(A_LGKMCNT_WAIT)d] = acc_[%(A_LGKMCNT_WAIT)d] + (dep - now);
                    else
                        vmcnt_wait(slot * %(N_VM)d, dep - now);
                    nxt = dep;
                } else {
                    s_k_[slot] = k + 1;
                    if (kind == %(K_BARRIER)d) {
                        double s0 = fmax_(now, simd_free_[simd]);
                        acc_[%(A_SIMD_CONTENTION)d] = acc_[%(A_SIMD_CONTENTION)d] + (s0 - now);
                        cn[%(C_BARRIERS)d] += 1;
                        blk_arrived.data[blk] = blk_arrived.data[blk] + 1;
                        if (blk_arrived.data[blk] >= blk_alive.data[blk]) {
                            release_barrier(s0, cu * occ + (local / wpw) * wpw, slot);
                            blk_arrived.data[blk] = 0;
                            nxt = s0;
                        } else {
                            s_phase_[slot] = 2;
                            s_wait_t_[slot] = s0;
                            pushf = 0;
                        }
                    } else {
                        int is_load = (kind == %(K_LOAD)d || kind == %(K_ATOMIC)d) ? 1 : 0;
                        int is_write = (kind == %(K_STORE)d || kind == %(K_ATOMIC)d) ? 1 : 0;
                        int pco = pc * %(N_PCC)d;
                        double c = pc_cost_[pco + %(PCC_CI)d] + ovh_c;
                        if (simd_waves_[simd] == 1)
                            c = c + pc_cost_[pco + %(PCC_XI)d];
                        double cs = pc_cost_[pco + %(PCC_VI)d] + ovh_s;
                        double ss = pc_cost_[pco + %(PCC_SI)d];
                        double s0 = simd_start(now, simd, cs, ss);
                        acc_[%(A_SIMD_CONTENTION)d] = acc_[%(A_SIMD_CONTENTION)d] + (s0 - now);
                        simd_reserve(s0, simd, cu, cs, ss);
                        acc_[%(A_ISSUE)d] = acc_[%(A_ISSUE)d] + c;
                        double t = s0 + c;
                        nxt = t;
                        double done = t;
                        double accept = t;
                        if (kind != %(K_MARKER)d && (space == %(SP_GLOBAL)d || space == %(SP_SCRATCH)d)) {
                            double* ta_free_ = ta_free.data;
                            double m0 = fmax_(t, ta_free_[cu]);
                            acc_[%(A_TA_QUEUE)d] = acc_[%(A_TA_QUEUE)d] + (m0 - t);
                            double tac = pc_ta_[pc];
                            ta_free_[cu] = m0 + tac;
                            busy_[cu * %(N_BUSY)d + %(B_TA)d] = busy_[cu * %(N_BUSY)d + %(B_TA)d] + tac;
                            accept = m0;
                            double base_t = m0 + tac;
                            done = base_t;
                            double bp_ta = tac;
                            double bp_l1_q = zero, bp_l1 = zero, bp_miss_q = zero, bp_l2_q = zero, bp_l2 = zero,
                                   bp_dram_q = zero, bp_dram = zero;
                            long long q = k_req_[k];
                            long long q_end = k_req_[k + 1];
                            s_l1req_[slot] = s_l1req_[slot] + (q_end - q);
                            int atomic = kind == %(K_ATOMIC)d ? 1 : 0;
                            double* l1f = l1_free.data;
                            long long* l1c = l1_clock.data;
                            double* mring = miss_ring.data;
                            int* mptr = miss_ptr.data;
                            while (q < q_end) {
                                // the same for the instruction's line requests (64 for a scattered access)
                                __builtin_prefetch(q_line.data + q + 16);
                                __builtin_prefetch(q_full.data + q + 16);
                                unsigned long long ln = q_line.data[q];
                                double tq = fmax_(base_t, l1f[cu]);
                                l1f[cu] = tq + 1.0;
                                busy_[cu * %(N_BUSY)d + %(B_L1)d] = busy_[cu * %(N_BUSY)d + %(B_L1)d] + 1.0;
                                int lbase = (cu * (int)l1_sets + (int)(ln & l1_mask)) * l1_ways;
                                long long clk = l1c[cu] + 1;
                                l1c[cu] = clk;
                                double dq;
                                int miss;
                                int hw = wt_lookup(l1_tags.data, l1_stamps.data, l1_ready.data, lbase, l1_ways, ln,
                                                   clk, is_write, tq + lat1, %(C_L1_READS)d, dq, miss);
                                s_l1miss_[slot] = s_l1miss_[slot] + (long long)miss;
                                double p_l1 = zero;
                                if (is_write == 0 && miss == 0)
                                    p_l1 = dq - tq;
                                double p_miss_q = zero, p_l2_q = zero, p_l2 = zero, p_dram_q = zero, p_dram = zero;
                                if (is_write != 0 || miss != 0) {
                                    int mi = cu * miss_limit + mptr[cu];
                                    double tm = fmax_(tq, mring[mi]);
                                    p_miss_q = tm - tq;
                                    double l2q, drq;
                                    int from_dram;
                                    double t_arr = tm + lat2h;
                                    double d2 = l2_access(ln, is_write, atomic, q_full.data[q], t_arr, l2q, drq,
                                                          from_dram);
                                    mring[mi] = d2;
                                    int mp = mptr[cu] + 1;
                                    if (mp == miss_limit)
                                        mp = 0;
                                    mptr[cu] = mp;
                                    dq = d2;
                                    if (is_write == 0)
                                        l1_ready.data[lbase + hw] = d2;
                                    p_l2_q = l2q;
                                    p_dram_q = drq;
                                    double a = d2 - tm;
                                    double b = a - l2q;
                                    if (from_dram != 0)
                                        p_dram = b - drq;
                                    else
                                        p_l2 = b;
                                }
                                if (dq > done) {
                                    done = dq;
                                    bp_l1_q = tq - base_t;
                                    bp_l1 = p_l1;
                                    bp_miss_q = p_miss_q;
                                    bp_l2_q = p_l2_q;
                                    bp_l2 = p_l2;
                                    bp_dram_q = p_dram_q;
                                    bp_dram = p_dram;
                                }
                                q += 1;
                            }
                            if (is_load != 0) {
                                double rtx = pc_cost_[pc * %(N_PCC)d + %(PCC_RTX)d];
                                done = done + rtx;
                                bp_l1 = bp_l1 + rtx;
                            }
                            double own = done;
                            double chain = fmax_(s_vm_[slot], done);
                            s_vm_[slot] = chain;
                            if (is_load != 0) {
                                cn[%(C_LOADS)d] += 1;
                                FAC[%(F_LOAD_LAT)d] = FAC[%(F_LOAD_LAT)d] + (own - accept);
                                s_vml_[slot] = chain;
                                if ((waited >> pc) & 1ull)
                                    s_pc_ready_[slot * %(MAX_PCS)d + pc] = chain;
                                int ov = slot * %(N_VM)d;
                                s_parts_[ov + %(V_TA)d] = bp_ta;
                                s_parts_[ov + %(V_L1_QUEUE)d] = bp_l1_q;
                                s_parts_[ov + %(V_L1)d] = bp_l1;
                                s_parts_[ov + %(V_MISS_QUEUE)d] = bp_miss_q;
                                s_parts_[ov + %(V_L2_QUEUE)d] = bp_l2_q;
                                s_parts_[ov + %(V_L2)d] = bp_l2;
                                s_parts_[ov + %(V_DRAM_QUEUE)d] = bp_dram_q;
                                s_parts_[ov + %(V_DRAM)d] = bp_dram;
                                s_parts_[ov + %(V_ORDER)d] = chain - own;
                            }
                            done = chain;
                        } else if (kind != %(K_MARKER)d && space == %(SP_LDS)d) {
                            double* lds_free_ = lds_free.data;
                            double l0 = fmax_(t, lds_free_[cu]);
                            acc_[%(A_LDS_QUEUE)d] = acc_[%(A_LDS_QUEUE)d] + (l0 - t);
                            double lc = (double)k_lds_[k];
                            lds_free_[cu] = l0 + lc;
                            busy_[cu * %(N_BUSY)d + %(B_LDS)d] = busy_[cu * %(N_BUSY)d + %(B_LDS)d] + lc;
                            accept = l0;
                            double own = l0 + lc;
                            if (is_load != 0)
                                own = own + lat_lds;
                            double chain = fmax_(s_lg_[slot], own);
                            s_lg_[slot] = chain;
                            if (is_load != 0) {
                                s_lgl_[slot] = chain;
                                if ((waited >> pc) & 1ull)
                                    s_pc_ready_[slot * %(MAX_PCS)d + pc] = chain;
                            }
                            done = chain;
                        } else if (kind != %(K_MARKER)d && space == %(SP_SCALAR)d) {
                            double* sc_free_ = sc_free.data;
                            double sc0 = fmax_(t, sc_free_[cu]);
                            acc_[%(A_SCALAR_QUEUE)d] = acc_[%(A_SCALAR_QUEUE)d] + (sc0 - t);
                            accept = sc0;
                            long long q = k_req_[k];
                            long long q_end = k_req_[k + 1];
                            sc_free_[cu] = sc0 + (double)(q_end - q);
                            busy_[cu * %(N_BUSY)d + %(B_SCALAR)d] = busy_[cu * %(N_BUSY)d + %(B_SCALAR)d] +
                                (double)(q_end - q);
                            int inst = cu / sc_share;
                            double own = sc0;
                            double tq = sc0;
                            while (q < q_end) {
                                unsigned long long ln = q_line.data[q];
                                tq = tq + 1.0;
                                int sbase = (inst * (int)sc_sets + (int)(ln & sc_mask)) * sc_ways;
                                long long clk = sc_clock.data[inst] + 1;
                                sc_clock.data[inst] = clk;
                                double dq;
                                int miss;
                                int hw = wt_lookup(sc_tags.data, sc_stamps.data, sc_ready.data, sbase, sc_ways, ln,
                                                   clk, is_write, tq + lat_sc, %(C_SC_READS)d, dq, miss);
                                if (is_write != 0 || miss != 0) {
                                    double l2q, drq;
                                    int from_dram;
                                    double ta = tq + cf[%(CF_TA1)d];
                                    double t_arr = ta + lat2h;
                                    double d2 = l2_access(ln, is_write, 0, q_full.data[q], t_arr, l2q, drq,
                                                          from_dram);
                                    dq = d2;
                                    if (is_write == 0)
                                        sc_ready.data[sbase + hw] = d2;
                                }
                                own = fmax_(own, dq);
                                q += 1;
                            }
                            double chain = fmax_(s_lg_[slot], own);
                            s_lg_[slot] = chain;
                            if (is_load != 0) {
                                s_lgl_[slot] = chain;
                                if ((waited >> pc) & 1ull)
                                    s_pc_ready_[slot * %(MAX_PCS)d + pc] = chain;
                            }
                            done = chain;
                        }
                        if (kind != %(K_MARKER)d) {
                            nxt = accept;
                            double vops = pc_cost_[pc * %(N_PCC)d + %(PCC_CU)d];
                            if (vops > zero) {
                                if (is_load != 0) {
                                    if (done > accept) {
                                        if (space == %(SP_LDS)d || space == %(SP_SCALAR)d)
                                            acc_[%(A_LGKMCNT_WAIT)d] = acc_[%(A_LGKMCNT_WAIT)d] + (done - accept);
                                        else
                                            vmcnt_wait(slot * %(N_VM)d, done - accept);
                                    }
                                    s_phase_[slot] = 1;
                                    s_upc_[slot] = pc;
                                    nxt = fmax_(done, accept);
                                }
                            }
                        }
                    }
                }
            }
        }
        if (pushf != 0) {
            queue_set(slot, nxt);
        } else {
            queue_set(slot, __builtin_inf());
            IST[%(IS_HEAP_N)d] = IST[%(IS_HEAP_N)d] - 1;
        }
    }
    r_n.data[0] = (long long)n_ret;
"""


@wp.struct
class _EventState:
    """What the event loop reads and keeps from call to call: the run's constants, the program's per-pc
    tables and the simulated GPU's state. Each field is the :class:`EventSimulator` attribute of its name
    (see its ``__init__``), and the loop's C++ knows it by that name too (:func:`_event_loop_source`)."""

    cfi: wp.array(dtype=wp.int64)
    cff: wp.array(dtype=wp.float64)
    # pc tables
    pc_kind: wp.array(dtype=wp.int32)
    pc_space: wp.array(dtype=wp.int32)
    pc_cost: wp.array(dtype=wp.float64)
    pc_ta: wp.array(dtype=wp.float64)
    pc_wait: wp.array(dtype=wp.uint64)
    # the simulated GPU (see the module docstring)
    ist: wp.array(dtype=wp.int64)
    fac: wp.array(dtype=wp.float64)
    heap_t: wp.array(dtype=wp.float64)
    heap_s: wp.array(dtype=wp.int32)
    heap_k: wp.array(dtype=wp.uint64)
    fifo_blk: wp.array(dtype=wp.int32)
    fifo_t: wp.array(dtype=wp.float64)
    blk_alive: wp.array(dtype=wp.int32)
    blk_arrived: wp.array(dtype=wp.int32)
    s_wave: wp.array(dtype=wp.int64)
    s_k: wp.array(dtype=wp.int64)
    s_phase: wp.array(dtype=wp.int32)
    s_upc: wp.array(dtype=wp.int32)
    s_wait_t: wp.array(dtype=wp.float64)
    s_start: wp.array(dtype=wp.float64)
    s_vm: wp.array(dtype=wp.float64)
    s_vml: wp.array(dtype=wp.float64)
    s_lg: wp.array(dtype=wp.float64)
    s_lgl: wp.array(dtype=wp.float64)
    s_pc_ready: wp.array(dtype=wp.float64)
    s_parts: wp.array(dtype=wp.float64)
    s_l1req: wp.array(dtype=wp.int64)
    s_l1miss: wp.array(dtype=wp.int64)
    simd_free: wp.array(dtype=wp.float64)
    salu_free: wp.array(dtype=wp.float64)
    simd_waves: wp.array(dtype=wp.int32)
    ta_free: wp.array(dtype=wp.float64)
    l1_free: wp.array(dtype=wp.float64)
    lds_free: wp.array(dtype=wp.float64)
    sc_free: wp.array(dtype=wp.float64)
    miss_ring: wp.array(dtype=wp.float64)
    miss_ptr: wp.array(dtype=wp.int32)
    cu_last: wp.array(dtype=wp.float64)
    l1_tags: wp.array(dtype=wp.uint64)
    l1_stamps: wp.array(dtype=wp.int64)
    l1_clock: wp.array(dtype=wp.int64)
    sc_tags: wp.array(dtype=wp.uint64)
    sc_stamps: wp.array(dtype=wp.int64)
    sc_clock: wp.array(dtype=wp.int64)
    l2_tags: wp.array(dtype=wp.uint64)
    l2_stamps: wp.array(dtype=wp.int64)
    l2_dirty: wp.array(dtype=wp.uint8)
    l2_full: wp.array(dtype=wp.uint64)
    l2_clock: wp.array(dtype=wp.int64)
    l2_ready: wp.array(dtype=wp.float64)
    l1_ready: wp.array(dtype=wp.float64)
    sc_ready: wp.array(dtype=wp.float64)
    sl_tag: wp.array(dtype=wp.int64)
    sl_front: wp.array(dtype=wp.int64)
    dr_tag: wp.array(dtype=wp.int64)
    dr_front: wp.array(dtype=wp.int64)
    cnt: wp.array(dtype=wp.int64)
    slice_lines: wp.array(dtype=wp.int64)
    acc: wp.array(dtype=wp.float64)
    vmc: wp.array(dtype=wp.float64)
    busy: wp.array(dtype=wp.float64)


@wp.struct
class _EventCall:
    """One call's instruction store (:class:`_InstructionStore`) and the records of the waves that end in it."""

    # the instruction store of this call
    k_pc: wp.array(dtype=wp.uint8)
    k_req: wp.array(dtype=wp.int32)
    k_lds: wp.array(dtype=wp.int32)
    q_line: wp.array(dtype=wp.uint64)
    q_full: wp.array(dtype=wp.uint64)
    w_kstart: wp.array(dtype=wp.int64)
    w_kend: wp.array(dtype=wp.int64)
    w_gid: wp.array(dtype=wp.int64)
    # per-wave records of the waves that ended in this call
    r_gid: wp.array(dtype=wp.int64)
    r_start: wp.array(dtype=wp.float64)
    r_end: wp.array(dtype=wp.float64)
    r_l1req: wp.array(dtype=wp.int64)
    r_l1miss: wp.array(dtype=wp.int64)
    r_n: wp.array(dtype=wp.int64)


@wp.func_native(_event_loop_source())
def _event_loop(state: _EventState, call: _EventCall, first_new: int, first_new_gid: wp.int64,
                n_waves_avail: wp.int64, final_: int):
    """The event loop (see the module's docstring): pops and simulates events until the queue is empty or a free
    block needs a workgroup not fed yet."""
    ...


@wp.kernel(enable_backward=False, module="cachemodel_eventsim")
def _event_kernel(state: _EventState, call: _EventCall, first_new: int, first_new_gid: wp.int64,
                  n_waves_avail: wp.int64, final: int):
    _event_loop(state, call, first_new, first_new_gid, n_waves_avail, final)


@wp.kernel(enable_backward=False, module="cachemodel_eventsim_cov")
def _coverage_kernel(ks: wp.array(dtype=wp.int64), ev_start: wp.array(dtype=wp.int64),
                     lane_event: wp.array(dtype=wp.int64), addr: wp.array(dtype=wp.uint64),
                     pc: wp.array(dtype=wp.uint16), size_t: wp.array(dtype=wp.int64),
                     req_start: wp.array(dtype=wp.int64), req_line: wp.array(dtype=wp.uint64),
                     masks: wp.array(dtype=wp.uint64)):
    # Per write instruction: OR each lane's bytes into the mask of the request of its line
    # (the requests of an instruction are its distinct lines; the search starts where the
    # last lane's line was found, since neighbouring lanes mostly share or follow it).
    n = ks.shape[0]
    j = int(0)
    ones = wp.uint64(0xFFFFFFFFFFFFFFFF)
    while j < n:
        k = ks[j]
        q0 = req_start[k]
        q1 = req_start[k + wp.int64(1)]
        q = q0
        while q < q1:
            masks[q] = wp.uint64(0)
            q += wp.int64(1)
        last = q0
        p = ev_start[k]
        while p < ev_start[k + wp.int64(1)]:
            e = lane_event[p]
            a = addr[e]
            end = a + wp.uint64(size_t[int(pc[e])])
            line = a >> wp.uint64(6)
            while (line << wp.uint64(6)) < end:
                lo = wp.max(a, line << wp.uint64(6)) - (line << wp.uint64(6))
                hi = wp.min(end, (line + wp.uint64(1)) << wp.uint64(6)) - (line << wp.uint64(6))
                nb = hi - lo
                m = ones
                if nb < wp.uint64(64):
                    m = ((wp.uint64(1) << nb) - wp.uint64(1)) << lo
                # find the request of this line
                q = last
                found = int(0)
                steps = q1 - q0
                while steps > wp.int64(0):
                    if req_line[q] == line:
                        found = 1
                        break
                    q += wp.int64(1)
                    if q == q1:
                        q = q0
                    steps -= wp.int64(1)
                if found != 0:
                    masks[q] = masks[q] | m
                    last = q
                line = line + wp.uint64(1)
            p += wp.int64(1)
        j += 1



def ta_cycles(gpu, instructions: float) -> float:
    """Texture-addresser cycles of ``instructions`` wave instructions: each takes the wave's lane addresses."""
    return float(instructions) * -(-gpu.wave_size // gpu.pipeline.ta_addresses_per_cycle)


def issue_costs(program, gpu, instruction_scale: float = 1.0) -> np.ndarray:
    """The event simulation's per-pc issue costs (``MAX_PCS * N_PCC`` cycles, see ``PCC_*``).

    An instruction with a compiled :class:`~cachemodel.program.Cost` issues its
    classes at the rates of ``gpu.issue`` (:class:`~cachemodel.hardware.IssueConfig`):
    the wave's cycles are every instruction's, in order; the SIMD's vector
    (scalar) ALU cycles those of its ``valu*`` (``salu*``, ``smem*``)
    instructions; the stall entries only a wave alone on its SIMD pays; a load
    of ``r`` round trips waits ``r - 1`` more L1-hit load-to-use latencies (each
    later piece finds its lines in the L1, which the first fetched). Without a
    cost it issues ``valu_ops`` VALU operations (after its data for a load),
    and ``pipeline.address_valu_ops`` for an access, as the model did before
    compiled costs. ``instruction_scale`` multiplies every
    instruction count (the sensitivity run's variation).
    """
    out = np.zeros(MAX_PCS * N_PCC, np.float64)
    rates = gpu.issue
    valu = float(gpu.valu_cycles)
    piece = max(float(gpu.l1.latency_cycles), ta_cycles(gpu, 1))  # a later piece: one more L1-hit load
    for ins in program.instrs:
        o = ins.pc * N_PCC
        memory = ins.kind in (Kind.LOAD, Kind.STORE, Kind.ATOMIC)
        loads = ins.kind in (Kind.LOAD, Kind.ATOMIC)
        if ins.cost is None:
            ops = float(ins.valu_ops) if ins.kind == Kind.MARKER else float(gpu.pipeline.address_valu_ops)
            if memory and not loads:
                ops += ins.valu_ops  # a store's VALU work (its data) comes before it
            use = float(ins.valu_ops) if loads else 0.0
            out[o + PCC_CI] = out[o + PCC_VI] = ops * valu * instruction_scale
            out[o + PCC_CU] = out[o + PCC_VU] = use * valu * instruction_scale
            continue
        for part, (ci, vi, si, xi) in (("issue", (PCC_CI, PCC_VI, PCC_SI, PCC_XI)),
                                       ("use", (PCC_CU, PCC_VU, PCC_SU, PCC_XU))):
            for cls, n in getattr(ins.cost, part):
                cyc = n * rates.cycles(cls) * instruction_scale
                if cls.startswith("stall_"):
                    out[o + xi] += cyc
                    continue
                out[o + ci] += cyc
                unit = IssueConfig.unit(cls)
                if unit == "valu":
                    out[o + vi] += cyc
                elif unit == "salu":
                    out[o + si] += cyc
        if loads and ins.space in (Space.GLOBAL, Space.SCRATCH):
            out[o + PCC_RTX] = max(ins.cost.round_trips - 1.0, 0.0) * piece
    return out


#: Mask meaning "the default dependency": every load the wave issued before.
WAIT_DEFAULT = np.uint64(0xFFFFFFFFFFFFFFFF)


@wp.kernel(enable_backward=False, module="cachemodel_eventsim_store")
def _compact_kernel(seg_k: wp.array(dtype=wp.int64), seg_wave: wp.array(dtype=wp.int64),
                    k_pc: wp.array(dtype=wp.uint8), k_lds: wp.array(dtype=wp.int32),
                    k_req: wp.array(dtype=wp.int32), q_line: wp.array(dtype=wp.uint64),
                    q_full: wp.array(dtype=wp.uint64), w_kstart: wp.array(dtype=wp.int64),
                    w_kend: wp.array(dtype=wp.int64), w_gid: wp.array(dtype=wp.int64),
                    new_k: wp.array(dtype=wp.int64), totals: wp.array(dtype=wp.int64)):
    # Move the remaining instructions (and their requests) of the waves still running to the
    # front of the instruction store, in place: the segments come in ascending order of their
    # first instruction, so every one moves down, over space no later segment still needs.
    n = seg_k.shape[0]
    dk = wp.int64(0)
    dq = wp.int64(0)
    i = int(0)
    while i < n:
        ks = seg_k[i]
        wi = int(seg_wave[i])
        ke = w_kend[wi]
        q0 = wp.int64(k_req[ks])
        q1 = wp.int64(k_req[ke])
        j = wp.int64(0)
        while j < q1 - q0:
            q_line[dq + j] = q_line[q0 + j]
            q_full[dq + j] = q_full[q0 + j]
            j += wp.int64(1)
        j = wp.int64(0)
        while j < ke - ks:
            k_pc[dk + j] = k_pc[ks + j]
            k_lds[dk + j] = k_lds[ks + j]
            k_req[dk + j] = wp.int32(wp.int64(k_req[ks + j]) - q0 + dq)
            j += wp.int64(1)
        new_k[i] = dk
        w_kstart[i] = dk
        w_kend[i] = dk + (ke - ks)
        w_gid[i] = w_gid[wi]
        dk = dk + (ke - ks)
        dq = dq + (q1 - q0)
        i += 1
    k_req[dk] = wp.int32(dq)
    totals[0] = dk
    totals[1] = dq


#: The most line requests the store holds: the kernel indexes them with int32.
_MAX_REQUESTS = int(np.iinfo(np.int32).max)


class _InstructionStore:
    """The wave instructions the event kernel reads: per instruction its pc, LDS cycles and first
    request, per request its line and write mask, per wave its instructions and global id.

    An instruction takes 9 bytes (pc: uint8, as a program has at most MAX_PCS pcs; LDS cycles and
    first request: int32), a request 16: the loop streams each resident wave's part from memory,
    and a cooperative kernel's waves hold hundreds of kilobytes each (see
    ``simt_raycast.footprint.STORE_BYTES_PER_WAVE``).

    Chunks are appended; when one does not fit, the remaining instructions of the waves still
    running are moved to the front (:func:`_compact_kernel`, in place), and the store grows to
    1.5 times what it then needs where that would leave less than a third free, so an instruction
    is moved at most twice on average however small the chunks, and memory stays within 1.5 times
    the resident waves' remaining instructions plus a chunk.
    """

    def __init__(self, resident_waves: int):
        self.nk = self.nq = self.nw = 0
        self.resident_waves = int(resident_waves)
        self.compactions = 0  #: times the store was compacted (for tests)
        self._alloc(1 << 12, 1 << 12, 1 << 8)
        self.k_req[0] = 0

    def _alloc(self, cap_k: int, cap_q: int, cap_w: int) -> None:
        first = getattr(self, "k_pc", None) is None
        fields = {"k_pc": (cap_k, np.uint8), "k_lds": (cap_k, np.int32), "k_req": (cap_k + 1, np.int32),
                  "q_line": (cap_q, np.uint64), "q_full": (cap_q, np.uint64), "w_kstart": (cap_w, np.int64),
                  "w_kend": (cap_w, np.int64), "w_gid": (cap_w, np.int64)}
        used = {"k_pc": self.nk, "k_lds": self.nk, "k_req": self.nk + 1, "q_line": self.nq, "q_full": self.nq,
                "w_kstart": self.nw, "w_kend": self.nw, "w_gid": self.nw}
        for name, (cap, dt) in fields.items():
            # on huge pages: the event loop reads each resident wave's stream at its own place
            if first:
                setattr(self, name, huge_zeros(cap, dt))
                continue
            a = getattr(self, name)
            if cap == len(a):
                continue
            setattr(self, name, None)
            b = huge_zeros(cap, dt)
            b[:used[name]] = a[:used[name]]
            del a  # the old block goes before the next array's is taken
            setattr(self, name, b)

    def compact(self, s_wave: np.ndarray, s_k: np.ndarray) -> None:
        """Keep only the remaining instructions of the waves still running (renumbering their slots)."""
        live = np.flatnonzero(s_wave >= 0)
        live = live[np.argsort(s_k[live], kind="stable")]
        n = len(live)
        new_k = np.zeros(max(n, 1), np.int64)
        totals = np.zeros(2, np.int64)
        wp.launch(_compact_kernel, dim=1, device="cpu", inputs=[
            cpu_array(s_k[live].astype(np.int64), wp.int64), cpu_array(s_wave[live].astype(np.int64), wp.int64),
            cpu_array(self.k_pc, wp.uint8), cpu_array(self.k_lds, wp.int32), cpu_array(self.k_req, wp.int32),
            cpu_array(self.q_line, wp.uint64), cpu_array(self.q_full, wp.uint64),
            cpu_array(self.w_kstart, wp.int64), cpu_array(self.w_kend, wp.int64), cpu_array(self.w_gid, wp.int64),
            cpu_array(new_k, wp.int64), cpu_array(totals, wp.int64)])
        s_k[live] = new_k[:n]
        s_wave[live] = np.arange(n, dtype=np.int64)
        self.nk, self.nq, self.nw = int(totals[0]), int(totals[1]), n
        self.compactions += 1

    def append(self, k_pc, k_lds, k_req, q_line, q_full, w_start, w_end, gid, s_wave, s_k) -> int:
        """Add a chunk's instructions (``k_req``, ``w_start`` and ``w_end`` numbered from 0); returns the
        store index of its first wave."""
        nk, nq, nw = len(k_pc), len(q_line), len(gid)
        if not self.nw and nw:
            # sized once, from the first chunk, for the resident waves' instructions plus a chunk like it
            # (memory growing by steps is written twice, and its first touch is slow); grown if need be
            waves = self.resident_waves + nw
            self._alloc(max(len(self.k_pc), waves * nk // nw), max(len(self.q_line), waves * nq // nw),
                        max(len(self.w_gid), waves))
        if (self.nk + nk > len(self.k_pc) or self.nq + nq > len(self.q_line) or self.nw + nw > len(self.w_gid)):
            self.compact(s_wave, s_k)
            # at least a third left free after this chunk: the next compaction is that far off, so
            # an instruction is moved at most twice on average
            need_k, need_q, need_w = self.nk + nk, self.nq + nq, self.nw + nw
            if 3 * need_k > 2 * len(self.k_pc) or 3 * need_q > 2 * len(self.q_line) or 3 * need_w > 2 * len(self.w_gid):
                self._alloc(max(len(self.k_pc), int(1.5 * need_k)), max(len(self.q_line), int(1.5 * need_q)),
                            max(len(self.w_gid), int(1.5 * need_w)))
        k0, q0, w0 = self.nk, self.nq, self.nw
        if q0 + nq > _MAX_REQUESTS:
            raise MemoryError(f"the event simulation's store would hold {q0 + nq:,} line requests, more than its "
                              "32-bit indices reach; use a smaller --chunk-lanes")
        self.k_pc[k0:k0 + nk] = k_pc
        self.k_lds[k0:k0 + nk] = k_lds
        self.k_req[k0:k0 + nk + 1] = k_req + q0
        self.q_line[q0:q0 + nq] = q_line
        self.q_full[q0:q0 + nq] = q_full
        self.w_kstart[w0:w0 + nw] = w_start + k0
        self.w_kend[w0:w0 + nw] = w_end + k0
        self.w_gid[w0:w0 + nw] = gid
        self.nk, self.nq, self.nw = k0 + nk, q0 + nq, w0 + nw
        return w0

    def views(self) -> dict:
        """The used part of every array (at least one element each, as the kernel's inputs need)."""
        def used(name, n):
            a = getattr(self, name)
            return a[:max(n, 1)]
        return {"k_pc": used("k_pc", self.nk), "k_lds": used("k_lds", self.nk), "k_req": used("k_req", self.nk + 1),
                "q_line": used("q_line", self.nq), "q_full": used("q_full", self.nq),
                "w_kstart": used("w_kstart", self.nw), "w_kend": used("w_kend", self.nw),
                "w_gid": used("w_gid", self.nw)}


class EventSimulator:
    """The event simulation's state, fed chunk by chunk of whole workgroups.

    Args:
        gpu: the hardware (:class:`~cachemodel.hardware.GpuConfig`).
        program: the variant's program (kinds, spaces, VALU work, waits by pc).
        occupancy: waves resident per CU (a multiple of the workgroup's waves).
        overhead_ops: the fitted operations every wave instruction issues on
            top of its own (see :class:`~cachemodel.timing.Calibration`).
        overhead_simd_share: the share of them that are VALU operations and so
            keep the SIMD from other waves (the rest, scalar and branch
            instructions, only take the wave's own issue turns).

    Each :meth:`feed` simulates until a free CU block needs a workgroup not
    fed yet; :meth:`finish` runs the rest. Chunks are appended to one
    instruction store (:class:`_InstructionStore`), whose waves still running
    keep their remaining instructions when it is compacted, so memory stays
    bounded by a chunk plus the resident waves, each instruction is copied a
    bounded number of times whatever the chunking, and the result is
    bit-identical for any chunking.
    """

    def __init__(self, gpu, program, occupancy: int, overhead_ops: float = 0.0, overhead_simd_share: float = 0.5):
        wpw = program.waves_per_workgroup
        if occupancy % wpw:
            raise ValueError(f"occupancy {occupancy} is not a multiple of the workgroup's {wpw} waves")
        if not np.isfinite(overhead_ops) or overhead_ops < 0:
            raise ValueError(f"overhead_ops must be a finite number >= 0, got {overhead_ops}")
        if not 0 <= overhead_simd_share <= 1:
            raise ValueError(f"overhead_simd_share must be in 0..1, got {overhead_simd_share}")
        pl = gpu.pipeline
        self.gpu, self.program, self.occupancy, self.wpw = gpu, program, int(occupancy), int(wpw)
        self.overhead_ops, self.overhead_simd_share = float(overhead_ops), float(overhead_simd_share)
        cus = gpu.cus
        line = gpu.l2.line_bytes
        dram_bpc = gpu.dram.bandwidth_bytes_per_s / gpu.clock_hz
        slice_bpc = gpu.l2.bytes_per_cycle / gpu.l2.slices
        cfi = np.zeros(N_CFI, np.int64)
        cfi[[CI_CUS, CI_OCC, CI_SIMDS, CI_WPW]] = cus, occupancy, gpu.simds_per_cu, wpw
        cfi[[CI_L1_SETS, CI_L1_WAYS, CI_SC_SETS, CI_SC_WAYS, CI_SC_SHARE]] = (
            gpu.l1.sets, gpu.l1.ways, gpu.scalar.sets, gpu.scalar.ways, gpu.scalar.shared_by_cus)
        cfi[[CI_L2_SETS, CI_L2_WAYS, CI_SLICES]] = gpu.l2.sets, gpu.l2.ways, gpu.l2.slices
        if pl.l2_interleave_bytes < line:
            raise ValueError(f"pipeline.l2_interleave_bytes ({pl.l2_interleave_bytes}) must be at least a line "
                             f"({line} B)")
        if gpu.l2.slices & (gpu.l2.slices - 1):
            raise ValueError(f"the event model needs a power-of-two number of L2 slices, got {gpu.l2.slices}")
        cfi[CI_IL_SHIFT] = (pl.l2_interleave_bytes // line).bit_length() - 1
        cfi[CI_SLICE_BITS] = gpu.l2.slices.bit_length() - 1
        cfi[CI_MISS_LIMIT] = pl.l1_miss_limit
        cfi[CI_DRAM_CAP] = min(0xFFFF, max(1, int(BUCKET_CYCLES * dram_bpc // line)))
        cfi[CI_SLICE_CAP] = min(0xFFFF, max(1, int(BUCKET_CYCLES * slice_bpc // line)))
        cfi[CI_LINE_BYTES] = line
        cff = np.zeros(N_CFF, np.float64)
        cff[[CF_VALU, CF_ADDR_OPS, CF_OVERHEAD]] = gpu.valu_cycles, pl.address_valu_ops, overhead_ops
        # Latencies are load-to-use totals: an unloaded one-instruction load served by a level takes that
        # level's latency from issue to data. The texture addresser's pass (ta1) comes first, so the L1,
        # L2 and DRAM legs after it take the rest; a scalar load (no TA) that misses the scalar cache
        # takes the L2's total from its lookup.
        ta1 = ta_cycles(gpu, 1)
        cff[CF_TA1] = ta1
        cff[[CF_LAT1, CF_LAT_SC, CF_LAT2, CF_LAT_MEM, CF_LAT_LDS]] = (
            max(gpu.l1.latency_cycles - ta1, 0.0), gpu.scalar.latency_cycles, max(gpu.l2.latency_cycles - ta1, 0.0),
            max(gpu.dram.latency_cycles - ta1, 0.0), gpu.lds.latency_cycles)
        cff[CF_BUCKET] = BUCKET_CYCLES
        cff[CF_SHARE] = overhead_simd_share
        cff[CF_DRAM_SERVICE] = BUCKET_CYCLES / cfi[CI_DRAM_CAP]
        cff[CF_SLICE_SERVICE] = BUCKET_CYCLES / cfi[CI_SLICE_CAP]
        self.cfi, self.cff = cfi, cff
        self.dram_service = line / dram_bpc
        self.slice_service = line / slice_bpc
        # pc tables
        kind = program.table("kind").astype(np.int32)
        space = program.table("space").astype(np.int32)
        self.pc_kind, self.pc_space = kind, space
        self.pc_cost = issue_costs(program, gpu)
        # TA: every vector memory instruction of the access, each taking the wave's lane addresses at
        # ta_addresses_per_cycle (compiled: its region's count; declared: one a 16-byte piece)
        self.pc_ta = np.zeros(MAX_PCS, np.float64)
        for ins in program.instrs:
            pieces = ins.cost.vmem if ins.cost is not None else -(-ins.size // 16)
            self.pc_ta[ins.pc] = ta_cycles(gpu, pieces) if ins.space in (Space.GLOBAL, Space.SCRATCH) else 0.0
        wait = np.full(MAX_PCS, WAIT_DEFAULT, np.uint64)
        for ins in program.instrs:
            if ins.waits_for is not None:
                m = 0
                for p in ins.waits_for:
                    m |= 1 << p
                wait[ins.pc] = np.uint64(m)
        self.pc_wait = wait
        # the pcs some instruction waits for (the kernel keeps the ready times of these only), as int64 bits
        waited = np.bitwise_or.reduce(wait[wait != WAIT_DEFAULT], initial=np.uint64(0))
        self.cfi[CI_WAITED] = np.array([waited], np.uint64).view(np.int64)[0]
        self.is_cached = np.isin(space, [Space.GLOBAL, Space.SCRATCH, Space.SCALAR])
        # state: packed on huge pages, as the loop reads it at random (cachemodel.host.HugeArena)
        mem = HugeArena()
        S = cus * occupancy
        n_blocks = cus * (occupancy // wpw)
        self.S = S
        self.ist = mem.zeros(N_IST, np.int64)
        self.fac = mem.zeros(N_FAC, np.float64)
        # the wave-slot queue (see _QUEUE_SET): every slot's time +inf (none queued), each node's
        # earliest slot then the lowest of its subtree
        p2 = 1 << max(S - 1, 1).bit_length()
        self.heap_t = mem.full(p2, np.inf, np.float64)
        self.heap_s = mem.zeros(2 * p2, np.int32)
        self.heap_s[p2:] = np.arange(p2, dtype=np.int32)
        for n in range(p2 - 1, 0, -1):
            self.heap_s[n] = self.heap_s[2 * n]
        # each node's time as the kernel orders it (+inf: 0x7FF0... with the sign bit set)
        self.heap_k = mem.full(2 * p2, 0xFFF0000000000000, np.uint64)
        self.fifo_blk = mem.zeros(n_blocks, np.int32)
        self.fifo_t = mem.zeros(n_blocks, np.float64)
        self.blk_alive = mem.zeros(n_blocks, np.int32)
        self.blk_arrived = mem.zeros(n_blocks, np.int32)
        self.s_wave = mem.full(S, -1, np.int64)
        self.s_k = mem.zeros(S, np.int64)
        self.s_phase = mem.zeros(S, np.int32)
        f = lambda n=S: mem.zeros(n, np.float64)  # noqa: E731
        self.s_wait_t, self.s_start, self.s_vm, self.s_vml, self.s_lg, self.s_lgl = (f() for _ in range(6))
        self.s_upc = mem.zeros(S, np.int32)
        self.s_pc_ready = f(S * MAX_PCS)
        self.s_parts = f(S * N_VM)
        self.s_l1req = mem.zeros(S, np.int64)
        self.s_l1miss = mem.zeros(S, np.int64)
        self.simd_free = f(cus * gpu.simds_per_cu)
        self.salu_free = f(cus * gpu.simds_per_cu)
        self.simd_waves = mem.zeros(cus * gpu.simds_per_cu, np.int32)
        self.ta_free, self.l1_free, self.lds_free, self.sc_free, self.cu_last = (f(cus) for _ in range(5))
        self.miss_ring = f(cus * pl.l1_miss_limit)
        self.miss_ptr = mem.zeros(cus, np.int32)
        NO = np.uint64(0xFFFFFFFFFFFFFFFF)
        self.l1_tags = mem.full(cus * gpu.l1.sets * gpu.l1.ways, NO, np.uint64)
        self.l1_stamps = mem.zeros(len(self.l1_tags), np.int64)
        self.l1_clock = mem.zeros(cus, np.int64)
        n_sc = gpu.n_scalar_caches
        self.sc_tags = mem.full(n_sc * gpu.scalar.sets * gpu.scalar.ways, NO, np.uint64)
        self.sc_stamps = mem.zeros(len(self.sc_tags), np.int64)
        self.sc_clock = mem.zeros(n_sc, np.int64)
        self.l2_tags = mem.full(gpu.l2.sets * gpu.l2.ways, NO, np.uint64)
        self.l2_stamps = mem.zeros(len(self.l2_tags), np.int64)
        self.l2_dirty = mem.zeros(len(self.l2_tags), np.uint8)
        self.l2_full = mem.zeros(len(self.l2_tags), np.uint64)  # per line: the bytes it holds
        self.l2_clock = mem.zeros(1, np.int64)
        self.l2_ready = mem.zeros(len(self.l2_tags), np.float64)
        self.l1_ready = mem.zeros(len(self.l1_tags), np.float64)
        self.sc_ready = mem.zeros(len(self.sc_tags), np.float64)
        # bucket rings of the L2 slices and DRAM: (bucket << 16) | lines served in it
        self.sl_tag = mem.full(gpu.l2.slices * BUCKET_RING, -1 << 16, np.int64)
        self.dr_tag = mem.full(BUCKET_RING, -1 << 16, np.int64)
        self.sl_front = mem.zeros(gpu.l2.slices, np.int64)
        self.dr_front = mem.zeros(1, np.int64)
        self.cnt = mem.zeros(N_CNT, np.int64)
        self.slice_lines = mem.zeros(gpu.l2.slices, np.int64)
        self.acc = f(N_CAUSES)
        self.vmc = f(N_VM)
        self.busy = f(cus * N_BUSY)
        # the instructions of the waves fed (and still running)
        self._store = _InstructionStore(S)
        self._first_new = 0
        self.n_waves_fed = 0
        # per-wave records, in the order waves end
        self._rec = {k: [] for k in ("gid", "start", "end", "l1req", "l1miss")}
        # the loop's view of all of the above (no array is replaced after this, only written in place)
        self._state = _EventState()
        for name, var in _EventState.vars.items():
            setattr(self._state, name, cpu_array(getattr(self, name), var.type.dtype))

    def feed(self, rep, req, lds, events, final: bool = False) -> None:
        """Add a chunk (its events, replay, requests and LDS cycles) and simulate as far as it allows."""
        if self.n_waves_fed and int(self.ist[IS_NEXT_WG]) * self.wpw < self.n_waves_fed:
            raise RuntimeError("a chunk follows one that ended in a partial workgroup; only the last chunk may")
        k_lds = np.zeros(rep.n_winstr, np.int32)
        if len(lds.lds_winstr):
            k_lds[lds.lds_winstr] = lds.cycles
        w = rep.wave_winstr_start
        self._first_new = self._store.append(
            rep.winstr_pc, k_lds, req.winstr_req_start, req.req_line, self._write_coverage(events, rep, req),
            w[:-1], w[1:], self.n_waves_fed + np.arange(rep.n_waves, dtype=np.int64), self.s_wave, self.s_k)
        self.n_waves_fed += rep.n_waves
        self._run(self._first_new, final)

    def _write_coverage(self, events, rep, req) -> np.ndarray:
        """Per request: the bytes of its line a write's lanes write (GCN's L2 byte mask); 0 for reads."""
        full = np.zeros(req.n_requests, np.uint64)
        if not req.n_requests:
            return full
        kind, size_t = self.pc_kind, self.program.table("size").astype(np.int64)
        writes = self.is_cached & ((kind == Kind.STORE) | (kind == Kind.ATOMIC))
        k_w = writes[rep.winstr_pc]
        if not k_w.any():
            return full
        if self.gpu.l2.line_bytes != 64:
            # byte masks are 64-bit words: other line sizes fall back to "never whole"
            return full
        ks = np.flatnonzero(k_w).astype(np.int64)
        wp.launch(_coverage_kernel, dim=1, device="cpu", inputs=[
            cpu_array(ks, wp.int64), cpu_array(np.ascontiguousarray(rep.winstr_event_start, np.int64), wp.int64),
            cpu_array(np.ascontiguousarray(rep.lane_event, np.int64), wp.int64),
            cpu_array(np.ascontiguousarray(events.addr, np.uint64), wp.uint64),
            cpu_array(np.ascontiguousarray(events.pc, np.uint16), wp.uint16), cpu_array(size_t, wp.int64),
            cpu_array(np.ascontiguousarray(req.winstr_req_start, np.int64), wp.int64),
            cpu_array(np.ascontiguousarray(req.req_line, np.uint64), wp.uint64), cpu_array(full, wp.uint64)])
        return full

    def finish(self) -> None:
        """Simulate to the end: no more workgroups will come."""
        if not self.n_waves_fed:
            return
        self._run(self._first_new, True)

    def _run(self, first_new, final):
        st = self._store.views()
        n_w = max(self._store.nw, 1)
        out = {"gid": np.zeros(n_w, np.int64), "start": np.zeros(n_w), "end": np.zeros(n_w),
               "l1req": np.zeros(n_w, np.int64), "l1miss": np.zeros(n_w, np.int64), "n": np.zeros(1, np.int64)}
        first_new_gid = int(st["w_gid"][first_new]) if first_new < self._store.nw else self.n_waves_fed
        call = _EventCall()
        arrays = dict(st, **{"r_" + key: a for key, a in out.items()})
        for name, var in _EventCall.vars.items():
            setattr(call, name, cpu_array(arrays[name], var.type.dtype))
        wp.launch(_event_kernel, dim=1, device="cpu", inputs=[
            self._state, call, int(first_new), wp.int64(first_new_gid), wp.int64(self.n_waves_fed), int(bool(final))])
        n = int(out["n"][0])
        for key in self._rec:
            self._rec[key].append(out[key][:n].copy())

    def busy_by_resource(self) -> dict:
        """Resource (:data:`BUSY`) -> (cus,) cycles it was busy on each CU (a CU's SIMDs summed)."""
        busy = self.busy.reshape(self.gpu.cus, N_BUSY)
        return {name: busy[:, i] for i, name in enumerate(BUSY)}

    def records(self) -> dict:
        """Per-wave records by global wave id: start, end, l1 requests and misses of every ended wave."""
        rec = {k: np.concatenate(v) if v else np.zeros(0) for k, v in self._rec.items()}
        order = np.argsort(rec["gid"], kind="stable")
        return {k: v[order] for k, v in rec.items()}
