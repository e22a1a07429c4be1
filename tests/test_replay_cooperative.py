"""Replay of cooperative kernels: wave loops, SYNC stamps, uniform instructions, LDS atomics.

Every expected wave instruction and mask below is worked out by hand from the
trace and the replay rules of cachemodel.replay.
"""

import numpy as np
import pytest
from event_cases import events_of

from cachemodel.coalescer import coalesce, coalesce_reference
from cachemodel.lds import lds_conflicts
from cachemodel.program import Instr, Kind, Op, Prefix, Program, Seq, Space, Sync, WaveLoop
from cachemodel.replay import ReplayError, replay

HEAD, SYNC, WORK, TAIL, BAR = range(5)


def _program(**kw):
    instrs = (Instr(HEAD, "HEAD", Kind.LOAD, Space.SCALAR, 64, uniform=True),
              Instr(SYNC, "SYNC", Kind.MARKER),
              Instr(WORK, "WORK", Kind.LOAD, Space.GLOBAL, 4),
              Instr(TAIL, "TAIL", Kind.LOAD, Space.LDS, 4, uniform=True),
              Instr(BAR, "BAR", Kind.BARRIER, uniform=True))
    return Program("coop", instrs, WaveLoop(Seq(Op(HEAD), Sync(SYNC, Op(WORK)), Op(TAIL), Op(BAR))), **kw)


def _iteration(lead_work_addr=None, stamp=0):
    """The leader's events of one iteration: uniform head, its own work if any, tail, barrier."""
    out = [(HEAD, 4096 + 64 * stamp)]
    if lead_work_addr is not None:
        out += [(SYNC, stamp), (WORK, lead_work_addr)]
    return out + [(TAIL, 8), (BAR, 0)]


def test_wave_loop_aligns_each_lanes_work_with_its_iteration():
    # 4-lane wave, 3 iterations. Lane 0 leads (records HEAD, TAIL, BAR) and works in
    # iterations 0 and 2; lane 1 works in iteration 1 only, lane 2 in 0 and 2, lane 3 in 2.
    lanes = [_iteration(100, 0) + _iteration(None, 1) + _iteration(200, 2),
             [(SYNC, 1), (WORK, 104)],
             [(SYNC, 0), (WORK, 108), (SYNC, 2), (WORK, 208)],
             [(SYNC, 2), (WORK, 212)]]
    ev = events_of(lanes, 4)
    rep = replay(_program(), ev, wave_size=4)
    full = 0b1111
    expected = [(HEAD, full), (SYNC, 0b0101), (WORK, 0b0101), (TAIL, full), (BAR, full),
                (HEAD, full), (SYNC, 0b0010), (WORK, 0b0010), (TAIL, full), (BAR, full),
                (HEAD, full), (SYNC, 0b1101), (WORK, 0b1101), (TAIL, full), (BAR, full)]
    assert [(int(p), int(m)) for p, m in zip(rep.winstr_pc, rep.winstr_mask)] == expected
    # uniform instructions: every lane active, one event (the leader's) each
    assert list(rep.winstr_active) == [bin(m).count("1") for _, m in expected]
    npos = np.diff(rep.winstr_event_start)
    assert list(npos) == [1, 2, 2, 1, 1, 1, 1, 1, 1, 1, 1, 3, 3, 1, 1]
    assert sorted(rep.lane_event.tolist()) == list(range(len(ev)))  # every event exactly once
    assert rep.n_events == sum(bin(m).count("1") for _, m in expected)
    assert rep.loop_iterations.tolist() == [3]
    # lane work only: SYNC and WORK (HEAD, TAIL and BAR are wave-uniform, issued once for all
    # of EXEC): lanes 2+2, 1+1, 3+3 over 6 instructions of 4 lanes
    assert rep.simd_efficiency() == pytest.approx(12 / 24)
    assert rep.uniform_instruction_share() == pytest.approx(9 / 15)
    assert rep.lane_instructions().tolist() == [p in (SYNC, WORK) for p, _ in expected]
    # by depth likewise: every event is at depth 0, the uniform ones are left out
    lanes_d, instr_d = rep.depth_counts(ev)
    assert (lanes_d[0], instr_d[0]) == (12, 6) and rep.simd_efficiency_by_depth(ev) == {0: 0.5}
    # the WORK of lane 1 (iteration 1) is the only lane event of instruction 7
    k = 7
    assert ev.addr[rep.lane_event[rep.winstr_event_start[k]]] == 104


def test_the_stamp_not_the_order_places_a_lanes_work():
    # lane 1's work stamped 0 instead of 1 joins iteration 0 (SYNC mask 0b0111 there, none in 1)
    lanes = [_iteration(100, 0) + _iteration(None, 1) + _iteration(200, 2),
             [(SYNC, 0), (WORK, 104)],
             [(SYNC, 0), (WORK, 108), (SYNC, 2), (WORK, 208)],
             [(SYNC, 2), (WORK, 212)]]
    rep = replay(_program(), events_of(lanes, 4), wave_size=4)
    syncs = rep.winstr_mask[rep.winstr_pc == SYNC].tolist()
    assert syncs == [0b0111, 0b1101]
    assert rep.winstr_pc.tolist().count(HEAD) == 3


def test_a_stamp_no_iteration_reaches_is_reported():
    lanes = [_iteration(None, 0) + _iteration(None, 1), [(SYNC, 5), (WORK, 104)]]
    with pytest.raises(ReplayError, match="lane 1"):
        replay(_program(), events_of(lanes, 2), wave_size=2)


def test_uniform_instruction_needs_the_leaders_event():
    lanes = [[(SYNC, 0), (WORK, 100)], [(HEAD, 0)]]  # the head on lane 1 instead of the leader
    with pytest.raises(ReplayError):
        replay(_program(), events_of(lanes, 2), wave_size=2)


def test_two_waves_each_issue_their_barrier_every_iteration():
    # 8 lanes, waves of 4: each wave's first lane (0 and 4) leads; 2 iterations
    lead = _iteration(None, 0) + _iteration(None, 1)
    lanes = [lead, [(SYNC, 1), (WORK, 4)], [], [], lead, [], [(SYNC, 0), (WORK, 8)], []]
    rep = replay(_program(waves_per_workgroup=2), events_of(lanes, 8), wave_size=4)
    for w, own in ((0, 0b0011), (1, 0b0101)):  # lanes with events at entry: 0,1 and 4,6
        sel = rep.winstr_wave == w
        bars = rep.winstr_mask[sel][rep.winstr_pc[sel] == BAR]
        assert bars.tolist() == [own, own]


def test_uniform_scalar_and_lds_costs():
    # a full 64-lane wave whose leader records one scalar load and one LDS read
    lanes = [_iteration(None, 0)] + [[] for _ in range(63)]
    lanes[5] = [(SYNC, 0), (WORK, 1000)]
    ev = events_of(lanes, 64)
    prog = _program()
    rep = replay(prog, ev)
    # lanes without events start inactive: EXEC = lanes 0 and 5
    assert int(rep.winstr_mask[0]) == 0b100001
    req = coalesce(prog, ev, rep)
    ref = coalesce_reference(prog, ev, rep)
    np.testing.assert_array_equal(req.req_line, ref.req_line)
    # HEAD: one scalar line, requested once; WORK: one line for lane 5
    assert req.n_requests == 2 and req.bytes_requested == 64 + 4
    lds = lds_conflicts(prog, ev, rep)
    assert lds.cycles.tolist() == [1] and lds.conflict_cycles.tolist() == [0]  # one half-wave, one word


def _lds_program(kind):
    instrs = (Instr(0, "X", kind, Space.LDS, 4),)
    return Program("lds", instrs, Op(0))


@pytest.mark.parametrize("kind, cycles", [(Kind.LOAD, 2), (Kind.ATOMIC, 64)])
def test_lds_atomics_to_one_word_serialise(kind, cycles):
    # 64 lanes all access LDS word 0: a load is a broadcast (1 cycle per half-wave), an atomic
    # a read-modify-write per lane (32 cycles per half-wave, 31 of them beyond the ideal 1)
    ev = events_of([[(0, 0)] for _ in range(64)], 64)
    prog = _lds_program(kind)
    res = lds_conflicts(prog, ev, replay(prog, ev))
    assert res.total_cycles == cycles
    assert res.total_conflict_cycles == cycles - 2


def test_lds_atomics_to_distinct_banks_do_not_conflict():
    ev = events_of([[(0, 4 * i)] for i in range(64)], 64)
    prog = _lds_program(Kind.ATOMIC)
    res = lds_conflicts(prog, ev, replay(prog, ev))
    assert res.total_cycles == 2 and res.total_conflict_cycles == 0


def test_program_rules_for_wave_loops():
    u = Instr(0, "U", Kind.MARKER, uniform=True)
    m = Instr(1, "M", Kind.MARKER)
    with pytest.raises(ValueError, match="outside a WaveLoop"):
        Program("p", (u,), Op(0))
    with pytest.raises(ValueError, match="outside a WaveLoop"):
        Program("p", (u, m), Seq(Sync(1), WaveLoop(Op(0))))
    with pytest.raises(ValueError, match="uniform Op"):
        Program("p", (u, m), WaveLoop(Seq(Op(1), Op(0))))
    with pytest.raises(ValueError, match="followed by pc 1"):
        Program("p", (u, m), WaveLoop(Seq(Op(0), Sync(1), Sync(1))))
    p = _program()
    assert Program.from_dict(p.to_dict()) == p


def test_prefix_runs_the_first_n_lanes_without_their_own_marker():
    # 4-lane wave, 2 iterations; the leader's GUARD event carries n: 3 lanes, then 1 lane
    guard = 5
    instrs = (Instr(HEAD, "HEAD", Kind.LOAD, Space.SCALAR, 64, uniform=True),
              Instr(guard, "GUARD", Kind.MARKER, uniform=True),
              Instr(WORK, "WORK", Kind.LOAD, Space.GLOBAL, 4))
    prog = Program("prefix", instrs, WaveLoop(Seq(Op(HEAD), Prefix(guard, Op(WORK)))))
    lanes = [[(HEAD, 4096), (guard, 3), (WORK, 0), (HEAD, 4160), (guard, 1), (WORK, 4)],
             [(WORK, 8)], [(WORK, 12)],
             [(WORK, 16)]]  # lane 3 is past both counts: its event is left over
    with pytest.raises(ReplayError, match="lane 3"):
        replay(prog, events_of(lanes, 4), wave_size=4)
    lanes[3] = []
    rep = replay(prog, events_of(lanes, 4), wave_size=4)
    # lanes with events at entry: 0, 1, 2 (EXEC 0b0111)
    assert [(int(p), int(m)) for p, m in zip(rep.winstr_pc, rep.winstr_mask)] == [
        (HEAD, 0b0111), (guard, 0b0111), (WORK, 0b0111), (HEAD, 0b0111), (guard, 0b0111), (WORK, 0b0001)]
    assert list(np.diff(rep.winstr_event_start)) == [1, 1, 3, 1, 1, 1]
