"""LDS bank conflicts of the replay's LDS wave instructions.

The GCN local data share has 32 banks, each 4 bytes wide; the bank of a byte
address is ``(addr / 4) mod 32`` (address bits 6:2). Conflicts are determined
per half-wavefront: lanes 0-31 and lanes 32-63 are checked separately, the LDS
serving one half-wave per cycle; lanes that read the same 4-byte word get it by
broadcast, while different words in one bank are served one per cycle (AMD
Accelerated Parallel Processing OpenCL Programming Guide, rev. 2.7, 2013,
sec. 6.2 "Local Memory (LDS) Optimization"; AMD "Graphics Core Next
Architecture, Generation 3" ISA reference guide, 2016, ch. 9 "Data Share
Operations": 32 banks of dwords).

The model, per LDS wave instruction and per half-wave (``lanes_per_cycle``
lanes) with at least one active lane:

* a lane's access of ``size`` bytes at ``addr`` touches words
  ``addr // bank_bytes`` .. ``(addr + size - 1) // bank_bytes``, in consecutive banks;
* the half-wave takes ``max over banks of (distinct words accessed in that bank)``
  cycles (the same word twice is a broadcast, not a conflict);
* its ideal is ``ceil(distinct words / banks)`` cycles, at least 1: a
  half-wave of 4-byte accesses ideally takes 1 cycle, one of 8-byte accesses
  to consecutive addresses 2 (the guide calls the sequential float2 pattern
  conflict-free), and the cycles beyond the ideal are conflict cycles.

Writes are modelled like reads (the guide's rules do not distinguish them).
Atomics (``Kind.ATOMIC``) get no broadcast: each lane's read-modify-write of
a word is its own access, so lanes updating one counter serialise (32 lanes
adding to one word take 32 cycles); different words in different banks still
proceed in parallel. (The OpenCL guide, sec. 6.2, on LDS atomics: returning
atomics to one address are executed one after the other.)
The kernel is native (Warp, CPU); the tests check it against a hand-checkable
reference written directly from the rules above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .program import Kind, Program, Space
from ._warp import cpu_array
from .replay import ReplayResult
from .trace import Events

#: LDS banks per CU (AMD OpenCL Programming Guide rev. 2.7, sec. 6.2: "32 banks").
DEFAULT_BANKS = 32
#: Bank width in bytes (same source: "each bank is four bytes wide").
DEFAULT_BANK_BYTES = 4
#: Lanes checked together for conflicts (same source: "threads 0 through 31 ... 32 through 63").
DEFAULT_LANES_PER_CYCLE = 32



@dataclass(frozen=True, eq=False)
class LdsConflicts:
    """LDS cycles and bank conflicts of the replay's L LDS wave instructions.

    Attributes:
        lds_winstr: (L,) int64, the wave instructions (indices into the replay) that access LDS.
        cycles: (L,) int64, LDS cycles of each (summed over its half-waves).
        conflict_cycles: (L,) int64, cycles beyond the ideal (see the module docstring).
        active_halves: (L,) int64, half-waves with at least one active lane.
        banks, bank_bytes, lanes_per_cycle: the LDS configuration used.
    """

    lds_winstr: np.ndarray
    cycles: np.ndarray
    conflict_cycles: np.ndarray
    active_halves: np.ndarray
    banks: int
    bank_bytes: int
    lanes_per_cycle: int

    @property
    def n_instructions(self) -> int:
        """LDS wave instructions (L)."""
        return len(self.lds_winstr)

    @property
    def total_cycles(self) -> int:
        """LDS cycles of all LDS instructions."""
        return int(self.cycles.sum())

    @property
    def total_conflict_cycles(self) -> int:
        """Conflict cycles of all LDS instructions."""
        return int(self.conflict_cycles.sum())

    @property
    def bank_conflict_rate(self) -> float:
        """Fraction of LDS cycles lost to bank conflicts (conflict cycles / cycles); NaN with no LDS access."""
        total = self.total_cycles
        return self.total_conflict_cycles / total if total else float("nan")

    def summary(self) -> dict:
        """Totals: instructions, cycles, conflict cycles, conflict rate, instructions with a conflict."""
        return {
            "instructions": self.n_instructions,
            "cycles": self.total_cycles,
            "conflict_cycles": self.total_conflict_cycles,
            "bank_conflict_rate": self.bank_conflict_rate,
            "conflicted_instructions": int(np.count_nonzero(self.conflict_cycles)),
        }


@wp.func
def _close_half(words: int, worst: int, banks: int, acc: wp.vec3l):
    """Add a finished half-wave to (cycles, conflict cycles, halves)."""
    ideal = wp.max((words + banks - 1) // banks, 1)
    return acc + wp.vec3l(wp.int64(worst), wp.int64(worst - ideal), wp.int64(1))


@wp.kernel(enable_backward=False)
def _lds_kernel(
    lds_k: wp.array(dtype=wp.int64),
    lds_size: wp.array(dtype=wp.int32),
    lds_atomic: wp.array(dtype=wp.uint8),
    winstr_mask: wp.array(dtype=wp.uint64),
    winstr_wave: wp.array(dtype=wp.int32),
    wave_winstr_start: wp.array(dtype=wp.int64),
    evstart: wp.array(dtype=wp.int64),
    lane_event: wp.array(dtype=wp.int64),
    ev_addr: wp.array(dtype=wp.uint64),
    lanes_per_cycle: int,
    banks: int,
    bank_bytes: int,
    table_bits: int,
    tab_key: wp.array(dtype=wp.uint64),
    tab_stamp: wp.array(dtype=wp.int64),
    bank_word: wp.array(dtype=wp.uint64),
    bank_count: wp.array(dtype=wp.int32),
    bank_stamp: wp.array(dtype=wp.int64),
    out_cycles: wp.array(dtype=wp.int64),
    out_conflict: wp.array(dtype=wp.int64),
    out_halves: wp.array(dtype=wp.int64),
    sink: wp.array(dtype=wp.uint64),
):
    # One thread walks the LDS instructions in order (a CPU launch runs serially anyway).
    # A bank's first word in a half-wave is kept with the bank, so a lane hitting a bank no
    # other lane of its half-wave hit yet, or its word again (a broadcast), costs no table
    # lookup; only a bank's further words go through the table. Table slots and bank
    # counters belong to the half-wave whose number they are stamped with: no clearing.
    tmask = (1 << table_bits) - 1
    hshift = wp.uint64(64 - table_bits)
    bb = wp.uint64(bank_bytes)
    # Powers of two (the usual case) divide by shifting and masking.
    bb_pow2 = (bank_bytes & (bank_bytes - 1)) == 0
    bb_shift = wp.uint64(0)
    while (1 << int(bb_shift)) < bank_bytes:
        bb_shift = bb_shift + wp.uint64(1)
    banks_pow2 = (banks & (banks - 1)) == 0
    bank_mask = wp.uint64(banks - 1)
    stamp = wp.int64(0)
    wave = int(-1)
    touched = wp.uint64(0)
    n = wp.int64(lds_k.shape[0])
    ii = wp.int64(0)
    while ii < n:
        k = lds_k[ii]
        if int(winstr_wave[k]) != wave:
            # A new wave: read its lanes' addresses once in memory order (see the coalescer:
            # 64 interleaved per-lane streams defeat the hardware prefetcher).
            wave = int(winstr_wave[k])
            e = evstart[wave_winstr_start[wave]]
            e_end = evstart[wave_winstr_start[wave + 1]]
            while e < e_end:
                touched = touched ^ ev_addr[e]
                e = e + wp.int64(8)
        size_m1 = wp.uint64(lds_size[ii] - 1)
        atomic = lds_atomic[ii] != wp.uint8(0)
        acc = wp.vec3l()
        group_end = int(0)  # first lane past the current half-wave; 0: none open yet
        words = int(0)
        worst = int(0)
        p = evstart[k]
        # a uniform instruction has one event for all its lanes: every lane reads its word
        uni = evstart[k + wp.int64(1)] - p == wp.int64(1)
        m = winstr_mask[k]
        # Lanes reading the words the first lane of their half-wave reads add nothing (a broadcast),
        # so a uniform read or write costs each half-wave what one lane alone costs: model the
        # leader only, in one half-wave, and count that half-wave once per active one.
        same_halves = int(0)
        if uni and not atomic and m != wp.uint64(0):
            g = int(0)
            while g * lanes_per_cycle < 64:
                width = wp.min(lanes_per_cycle, 64 - g * lanes_per_cycle)
                gm = wp.uint64(0xFFFFFFFFFFFFFFFF)
                if width < 64:
                    gm = ((wp.uint64(1) << wp.uint64(width)) - wp.uint64(1)) << wp.uint64(g * lanes_per_cycle)
                if (m & gm) != wp.uint64(0):
                    same_halves = same_halves + 1
                g = g + 1
            m = m & (wp.uint64(0) - m)
        while m != wp.uint64(0):
            low = m & (wp.uint64(0) - m)
            m = m ^ low
            i = wp.bit_count(low - wp.uint64(1))
            if i >= group_end:
                if group_end > 0:
                    acc = _close_half(words, worst, banks, acc)
                group_end = (i // lanes_per_cycle + 1) * lanes_per_cycle
                words = 0
                worst = 0
                stamp = stamp + wp.int64(1)
            a = ev_addr[lane_event[p]]
            if not uni:
                p = p + wp.int64(1)
            word = wp.uint64(0)
            last = wp.uint64(0)
            if bb_pow2:
                word = a >> bb_shift
                last = (a + size_m1) >> bb_shift
            else:
                word = a // bb
                last = (a + size_m1) // bb
            while word <= last:
                b = int(0)
                if banks_pow2:
                    b = int(word & bank_mask)
                else:
                    b = int(word % wp.uint64(banks))
                if bank_stamp[b] != stamp:
                    bank_stamp[b] = stamp
                    bank_word[b] = word
                    bank_count[b] = 1
                    words = words + 1
                    worst = wp.max(worst, 1)
                elif atomic:
                    # no broadcast for atomics: every lane's access is served on its own
                    words = words + 1
                    cnt = bank_count[b] + 1
                    bank_count[b] = cnt
                    worst = wp.max(worst, cnt)
                elif bank_word[b] != word:
                    h = int((word * wp.uint64(0x9E3779B97F4A7C15)) >> hshift)
                    while tab_stamp[h] == stamp and tab_key[h] != word:
                        h = (h + 1) & tmask
                    if tab_stamp[h] != stamp:
                        tab_stamp[h] = stamp
                        tab_key[h] = word
                        words = words + 1
                        cnt = bank_count[b] + 1
                        bank_count[b] = cnt
                        worst = wp.max(worst, cnt)
                if word == last:
                    break
                word = word + wp.uint64(1)
        if group_end > 0:
            acc = _close_half(words, worst, banks, acc)
        if same_halves > 1:
            acc = acc * wp.int64(same_halves)
        out_cycles[ii] = acc[0]
        out_conflict[ii] = acc[1]
        out_halves[ii] = acc[2]
        ii = ii + wp.int64(1)
    sink[0] = touched  # keeps the reads above


def _positive(name: str, value) -> int:
    if not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: {value!r} is not an integer >= 1")
    return int(value)


def lds_conflicts(program: Program, events: Events, rep: ReplayResult, banks: int = DEFAULT_BANKS,
                  bank_bytes: int = DEFAULT_BANK_BYTES,
                  lanes_per_cycle: int = DEFAULT_LANES_PER_CYCLE) -> LdsConflicts:
    """Cycles and bank conflicts of the replay's LDS wave instructions.

    Args:
        program: the program the trace was replayed with (spaces and sizes by pc).
        events: the events that were replayed (LDS offsets in ``addr``).
        rep: the replay of ``events``.
        banks: LDS banks.
        bank_bytes: width of a bank.
        lanes_per_cycle: lanes whose accesses the LDS serves together (a half-wave on GCN).

    Returns:
        Per-instruction cycles and conflict cycles, and their totals.

    Raises:
        ValueError: a non-positive parameter, or events that are not the replayed ones.
    """
    banks = _positive("banks", banks)
    bank_bytes = _positive("bank_bytes", bank_bytes)
    lanes_per_cycle = _positive("lanes_per_cycle", lanes_per_cycle)
    rep.check_events(events)
    lds_k = np.flatnonzero(program.table("space")[rep.winstr_pc] == int(Space.LDS)).astype(np.int64)
    size = program.table("size")[rep.winstr_pc[lds_k]].astype(np.int64)
    atomic = (program.table("kind")[rep.winstr_pc[lds_k]] == int(Kind.ATOMIC)).astype(np.uint8)
    n = len(lds_k)
    cycles, conflict, halves = np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n, np.int64)
    if n:
        # Words one half-wave can touch: an access of s bytes at any alignment spans at most
        # (s + 2 * bank_bytes - 2) // bank_bytes words. The table holds at most half that many.
        max_words = min(lanes_per_cycle, rep.wave_size) * (int(size.max()) + 2 * bank_bytes - 2) // bank_bytes
        table_bits = max(6, (2 * max_words - 1).bit_length())
        if table_bits > 31:
            raise ValueError(f"an LDS access of {int(size.max())} bytes spans too many banks to model")
        wp.launch(_lds_kernel, dim=1, device="cpu", inputs=[
            cpu_array(lds_k, wp.int64), cpu_array(size.astype(np.int32), wp.int32), cpu_array(atomic, wp.uint8),
            cpu_array(rep.winstr_mask, wp.uint64),
            cpu_array(rep.winstr_wave, wp.int32), cpu_array(rep.wave_winstr_start, wp.int64),
            cpu_array(rep.winstr_event_start, wp.int64), cpu_array(rep.lane_event, wp.int64),
            cpu_array(events.addr, wp.uint64),
            lanes_per_cycle, banks, bank_bytes, table_bits,
            wp.empty(1 << table_bits, dtype=wp.uint64, device="cpu"),
            wp.zeros(1 << table_bits, dtype=wp.int64, device="cpu"),
            wp.empty(banks, dtype=wp.uint64, device="cpu"), wp.empty(banks, dtype=wp.int32, device="cpu"),
            wp.zeros(banks, dtype=wp.int64, device="cpu"),
            cpu_array(cycles, wp.int64), cpu_array(conflict, wp.int64), cpu_array(halves, wp.int64),
            wp.empty(1, dtype=wp.uint64, device="cpu")])
    return LdsConflicts(lds_winstr=lds_k, cycles=cycles, conflict_cycles=conflict, active_halves=halves,
                        banks=banks, bank_bytes=bank_bytes, lanes_per_cycle=lanes_per_cycle)
