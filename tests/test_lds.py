"""Tests of the LDS bank-conflict model (cachemodel.lds)."""

from __future__ import annotations

import numpy as np
import pytest

from cachemodel.lds import lds_conflicts
from cachemodel.program import Kind, Loop, Op, Program, Seq, Space, instrs
from cachemodel.replay import replay
from cachemodel.trace import Events


def hand_reference(lane_addrs: dict[int, int], size: int, banks=32, bank_bytes=4, lanes_per_cycle=32):
    """(cycles, conflict cycles, active halves) of one LDS instruction, straight from the rules."""
    cycles = conflict = halves = 0
    for g in range(-(-64 // lanes_per_cycle)):
        words = set()
        for lane, a in lane_addrs.items():
            if lane // lanes_per_cycle == g:
                words |= set(range(a // bank_bytes, (a + size - 1) // bank_bytes + 1))
        if not words:
            continue
        per_bank = [sum(1 for w in words if w % banks == b) for b in range(banks)]
        c = max(per_bank)
        ideal = max(1, -(-len(words) // banks))
        cycles, conflict, halves = cycles + c, conflict + c - ideal, halves + 1
    return cycles, conflict, halves


def one_lds(addrs, size=4, kind=Kind.LOAD, **kw):
    """LDS result of one wave instruction; lane i accesses addrs[i] (None: inactive)."""
    lane = [i for i, a in enumerate(addrs) if a is not None]
    prog = Program("lds", instrs((0, "LDS", kind, Space.LDS, size)), Op(0))
    ev = Events(lane=np.array(lane, np.uint32), pc=np.zeros(len(lane), np.uint16),
                addr=np.array([addrs[i] for i in lane], np.uint64), depth=np.zeros(len(lane), np.uint8),
                n_lanes=len(addrs))
    res = lds_conflicts(prog, ev, replay(prog, ev), **kw)
    ref = hand_reference({i: a for i, a in enumerate(addrs) if a is not None}, size,
                         **{k: v for k, v in kw.items()})
    assert (int(res.cycles[0]), int(res.conflict_cycles[0]), int(res.active_halves[0])) == ref
    return int(res.cycles[0]), int(res.conflict_cycles[0]), res


def test_stride_one_word_no_conflict():
    cycles, conflict, res = one_lds([4 * i for i in range(64)])
    assert (cycles, conflict) == (2, 0)  # one cycle per half-wave
    assert res.bank_conflict_rate == 0.0


def test_stride_two_words_two_way():
    cycles, conflict, res = one_lds([8 * i for i in range(64)])
    assert (cycles, conflict) == (4, 2)  # 16 even banks, two words each, per half
    assert res.bank_conflict_rate == 0.5


def test_stride_32_words_32_way():
    cycles, conflict, _ = one_lds([128 * i for i in range(64)])
    assert (cycles, conflict) == (64, 62)  # every lane of a half in bank 0: 32 cycles per half


def test_broadcast_same_word():
    cycles, conflict, _ = one_lds([100] * 64)
    assert (cycles, conflict) == (2, 0)
    # Different bytes of one word are still one word.
    cycles, conflict, _ = one_lds([200 + (i % 4) for i in range(64)], size=1)
    assert (cycles, conflict) == (2, 0)


def test_half_waves_are_independent():
    # Lanes 0-31 conflict-free, lanes 32-63 all in bank 5 at different words.
    addrs = [4 * i for i in range(32)] + [4 * 5 + 128 * i for i in range(32)]
    cycles, conflict, _ = one_lds(addrs)
    assert (cycles, conflict) == (1 + 32, 31)
    # Lane 0 and lane 32 in the same bank at different words do not conflict (different halves).
    addrs = [None] * 64
    addrs[0], addrs[32] = 0, 128
    assert one_lds(addrs)[:2] == (2, 0)
    # An inactive half costs nothing.
    addrs = [4 * i if i < 32 else None for i in range(64)]
    cycles, _, res = one_lds(addrs)
    assert cycles == 1 and int(res.active_halves[0]) == 1


def test_eight_byte_accesses():
    # Consecutive 8-byte accesses: 64 words over 32 banks per half, 2 each: 2 cycles, ideal 2.
    assert one_lds([8 * i for i in range(64)], size=8)[:2] == (4, 0)
    # 8-byte accesses with a 16-byte stride: 16 banks used, 4 words each: 4 cycles per half, ideal 2.
    assert one_lds([16 * i for i in range(64)], size=8)[:2] == (8, 4)
    # An unaligned 8-byte access touches three words.
    addrs = [None] * 64
    addrs[0] = 2
    assert one_lds(addrs, size=8)[:2] == (1, 0)


def test_stack_layouts_contiguous_vs_interleaved():
    # Per-lane contiguous stacks of 32 entries (stride 128 B) conflict 32-way on the same slot;
    # interleaved with stride 64 lanes (slot * 256 + lane * 4) is conflict-free.
    slot = 3
    contiguous = one_lds([lane * 128 + slot * 4 for lane in range(64)], kind=Kind.STORE)
    interleaved = one_lds([slot * 256 + lane * 4 for lane in range(64)], kind=Kind.STORE)
    assert contiguous[:2] == (64, 62) and interleaved[:2] == (2, 0)


def test_parameters():
    addrs = [8 * i for i in range(64)]
    assert one_lds(addrs, banks=64)[:2] == (2, 0)
    assert one_lds(addrs, lanes_per_cycle=16)[:2] == (4, 0)  # 16 lanes: 16 even banks, once each
    assert one_lds(addrs, bank_bytes=8)[:2] == (2, 0)
    with pytest.raises(ValueError, match="banks"):
        one_lds(addrs, banks=0)


def test_random_against_hand_reference_and_totals():
    rng = np.random.default_rng(7)
    prog = Program("lds", instrs((0, "HEAD", Kind.MARKER), (1, "PUSH", Kind.STORE, Space.LDS, 4),
                                 (2, "POP8", Kind.LOAD, Space.LDS, 8), (3, "G", Kind.LOAD, Space.GLOBAL, 4)),
                   Seq(Op(0), Loop(Seq(Op(1), Op(2), Op(3)))))
    lane, pc, addr = [], [], []
    n_lanes = 64 * 3 + 5
    for l in range(n_lanes):
        seq = [0] + [1, 2, 3] * int(rng.integers(0, 6))
        for p in seq:
            lane.append(l)
            pc.append(p)
            addr.append(int(rng.integers(0, 1024)) * int(rng.choice([1, 4, 8])))
    ev = Events(lane=np.array(lane, np.uint32), pc=np.array(pc, np.uint16), addr=np.array(addr, np.uint64),
                depth=np.zeros(len(lane), np.uint8), n_lanes=n_lanes)
    rep = replay(prog, ev)
    res = lds_conflicts(prog, ev, rep)
    assert set(rep.winstr_pc[res.lds_winstr].tolist()) == {1, 2}
    assert res.n_instructions == int(np.isin(rep.winstr_pc, [1, 2]).sum())
    for i, k in enumerate(res.lds_winstr):
        evs = rep.lane_event[rep.winstr_event_start[k]:rep.winstr_event_start[k + 1]]
        lanes = {int(ev.lane[e]) % 64: int(ev.addr[e]) for e in evs}
        size = 4 if rep.winstr_pc[k] == 1 else 8
        assert (int(res.cycles[i]), int(res.conflict_cycles[i]), int(res.active_halves[i])) \
            == hand_reference(lanes, size)
    s = res.summary()
    assert s["cycles"] == res.cycles.sum() and s["conflict_cycles"] == res.conflict_cycles.sum()
    assert 0 < res.bank_conflict_rate < 1
    assert s["conflicted_instructions"] == int((res.conflict_cycles > 0).sum())


def test_repeated_words_within_a_conflicting_bank():
    # Bank 0 gets words 0, 32, 64 and each of them twice (two broadcasts): 3 cycles, not 6.
    addrs = [0, 128, 256, 0, 128, 256] + [4 * b for b in range(1, 27)] + [None] * 32
    assert one_lds(addrs)[:2] == (3, 2)
    # The same words spread over both half-waves: each half-wave counts its own.
    addrs = [0, 128, 256] + [None] * 29 + [0, 128, 256, 0] + [None] * 28
    assert one_lds(addrs)[:2] == (6, 4)


def test_misaligned_and_odd_geometries_against_hand_reference():
    # Accesses spanning two or three words, non-power-of-two banks and bank widths, and
    # half-waves that do not divide the wave: the kernel's shift / mask fast paths must
    # agree with the plain definition.
    rng = np.random.default_rng(21)
    for banks, bank_bytes, lanes_per_cycle, size in ((32, 4, 32, 4), (32, 4, 32, 8), (24, 4, 32, 4),
                                                     (32, 12, 32, 8), (7, 3, 24, 5), (64, 8, 64, 16),
                                                     (32, 4, 1, 4), (1, 4, 32, 4)):
        for spread in (64, 1024, 1 << 20):
            addrs = [None if rng.random() < 0.2 else int(a) for a in rng.integers(0, spread, 64)]
            one_lds(addrs, size=size, banks=banks, bank_bytes=bank_bytes, lanes_per_cycle=lanes_per_cycle)


def _uniform(addr: int, mask: int, size: int, kind=Kind.LOAD, **kw):
    """LDS result of one uniform wave instruction: one event (the leader's) for every lane of ``mask``."""
    from cachemodel.replay import ReplayResult

    prog = Program("lds", instrs((0, "LDS", kind, Space.LDS, size)), Op(0))
    leader = (mask & -mask).bit_length() - 1
    ev = Events(lane=np.array([leader], np.uint32), pc=np.zeros(1, np.uint16), addr=np.array([addr], np.uint64),
                depth=np.zeros(1, np.uint8), n_lanes=64)
    rep = ReplayResult(n_waves=1, wave_size=64, n_lanes=64, winstr_wave=np.zeros(1, np.int32),
                       winstr_pc=np.zeros(1, np.uint16), winstr_mask=np.array([mask], np.uint64),
                       winstr_active=np.array([bin(mask).count("1")], np.uint8),
                       winstr_event_start=np.array([0, 1], np.int64), wave_winstr_start=np.array([0, 1], np.int64),
                       lane_event=np.zeros(1, np.int64), loop_iterations=np.zeros(1, np.int64))
    res = lds_conflicts(prog, ev, rep, **kw)
    return int(res.cycles[0]), int(res.conflict_cycles[0]), int(res.active_halves[0])


@pytest.mark.parametrize("mask", [1, 0b101, (1 << 40) | 1, 1 << 63, (1 << 64) - 1, 0xFFFF0000FFFF0000])
@pytest.mark.parametrize("addr, size", [(0, 4), (6, 4), (8, 8), (4, 16), (2, 256), (0, 132)])
@pytest.mark.parametrize("lanes_per_cycle", [16, 32, 64])
def test_a_uniform_access_costs_every_lane_reading_the_leaders_words(mask, addr, size, lanes_per_cycle):
    # every lane of EXEC accesses the leader's bytes: a broadcast in each active half-wave, so the
    # instruction costs each active half-wave what the leader alone costs (256 bytes: two words a bank)
    lanes = {i: addr for i in range(64) if mask >> i & 1}
    assert _uniform(addr, mask, size, lanes_per_cycle=lanes_per_cycle) == hand_reference(
        lanes, size, lanes_per_cycle=lanes_per_cycle)


def test_a_uniform_atomic_serialises_its_lanes():
    # no broadcast for atomics: 32 lanes of a half-wave updating one word take 32 cycles
    assert _uniform(0, (1 << 64) - 1, 4, kind=Kind.ATOMIC) == (64, 62, 2)
