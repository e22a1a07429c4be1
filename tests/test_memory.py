"""The memory hierarchy and the bound timing model on tiny configurations worked out by hand.

These tests pin the static round-robin dispatch of :mod:`cachemodel.memory` and
the max-of-terms estimate (``timing="bound"``); the event model has its own
hand-computed tests in ``test_timing.py``.
"""

import dataclasses

import numpy as np
import pytest
from event_cases import events_of

from cachemodel.calibrate import fit_latency_scale
from cachemodel.hardware import FURY_X, CacheConfig
from cachemodel.program import If, Kind, Loop, Op, Program, Seq, Space, instrs
from cachemodel.simulate import simulate as _simulate
from cachemodel.timing import Calibration, estimate

WAVE = 64


def simulate(*args, **kw):
    return _simulate(*args, timing="bound", **kw)


def tiny_gpu(cus=1, waves_per_simd=1, simds=1, l1_sets=1, l1_ways=1, **kw):
    l1 = CacheConfig(name="L1", size_bytes=64 * l1_sets * l1_ways, line_bytes=64, ways=l1_ways,
                     latency_cycles=100, bytes_per_cycle=64)
    l2 = CacheConfig(name="L2", size_bytes=64 * 64, line_bytes=64, ways=4, write_policy="write-back",
                     write_allocate=True, shared_by_cus=cus, slices=2, latency_cycles=200, bytes_per_cycle=128)
    scalar = CacheConfig(name="scalar", size_bytes=64 * 4, line_bytes=64, ways=4, shared_by_cus=cus,
                         latency_cycles=40, bytes_per_cycle=16)
    return dataclasses.replace(FURY_X, name="tiny", cus=cus, simds_per_cu=simds, waves_per_simd=waves_per_simd,
                               l1=l1, l2=l2, scalar=scalar, **kw)


def program(space=Space.GLOBAL, kind=Kind.LOAD, vgprs=64):
    return Program("p", instrs((0, "LD", kind, space, 4), (1, "ALU", Kind.MARKER, Space.NONE, 0, 3)),
                   Seq(Loop(Seq(Op(0), Op(1)))), vgprs_per_lane=vgprs)


def uniform_waves(addr_lists):
    """Waves whose 64 lanes all load the same address sequence (one list per wave)."""
    lanes = []
    for seq in addr_lists:
        lanes += [[e for a in seq for e in ((0, a), (1, 0))]] * WAVE
    return events_of(lanes)


def test_round_robin_interleaving_of_resident_waves_drives_the_l1():
    # One CU holding two waves (occupancy 2), a 1-line L1. Wave A reads line x twice, wave B line y
    # twice. Round-robin: A:x (miss) B:y (miss, evicts x) A:x (miss) B:y (miss) -> 4 misses. Run one
    # wave at a time (occupancy 1) and the order is x x y y -> 2 misses, 2 hits.
    x, y = 0x10000, 0x20000
    ev = uniform_waves([[x, x], [y, y]])
    p = program()
    two = simulate(p, ev, tiny_gpu(waves_per_simd=2), calibration=Calibration())
    one = simulate(p, ev, tiny_gpu(waves_per_simd=1), calibration=Calibration())
    assert two.occupancy == 2 and one.occupancy == 1
    assert (two.memory.l1.hits, two.memory.l1.misses) == (0, 4)
    assert (one.memory.l1.hits, one.memory.l1.misses) == (2, 2)
    # every uniform 4-byte load is one line request
    assert two.memory.requests == 4 and two.lines_per_request == 1.0


def test_waves_are_dispatched_round_robin_over_cus():
    # Two CUs, one wave each at a time: waves 0 and 2 share CU 0, waves 1 and 3 share CU 1.
    # Waves 0 and 2 read line x, waves 1 and 3 line y: each CU misses once and then hits.
    x, y = 0x10000, 0x20000
    ev = uniform_waves([[x], [y], [x], [y]])
    res = simulate(program(), ev, tiny_gpu(cus=2), calibration=Calibration())
    assert (res.memory.l1.hits, res.memory.l1.misses) == (2, 2)
    assert list(res.memory.cu.waves) == [2, 2]
    # the L2 sees each line once, misses, and reads it from DRAM
    assert (res.memory.l2.accesses, res.memory.l2.misses) == (2, 2)
    assert res.memory.dram_read_bytes == 2 * 64


def test_divergent_lanes_make_one_request_per_line_and_the_slowest_lane_sets_latency():
    # One wave, one load: lane i reads 64 * (i % 4): 4 distinct lines, all cold.
    lanes = [[(0, 0x10000 + 64 * (i % 4)), (1, 0)] for i in range(WAVE)]
    res = simulate(program(), events_of(lanes), tiny_gpu(l1_sets=4), calibration=Calibration())
    assert res.memory.requests == 4 and res.lines_per_request == 4.0
    # issue, as the event model issues a program without compiled costs: the load's address op (4 cycles)
    # and the ALU marker's 3 VALU ops (12) = 16 cycles.
    # latency: the load misses L1 and L2: DRAM latency (FURY_X's) + 16 cycles of issue.
    assert res.memory.cu.issue_cycles[0] == 16
    assert res.memory.cu.latency_cycles[0] == 16 + FURY_X.dram.latency_cycles


def test_stores_write_through_the_l1_without_allocating():
    x = 0x10000
    st = Program("s", instrs((0, "ST", Kind.STORE, Space.GLOBAL, 4), (1, "LD", Kind.LOAD, Space.GLOBAL, 4)),
                 Seq(Op(0), Op(1)))
    ev = events_of([[(0, x), (1, x)]] * WAVE)
    res = simulate(st, ev, tiny_gpu(), calibration=Calibration())
    l1, l2 = res.memory.l1, res.memory.l2
    # the store misses and does not allocate, so the load misses too
    assert (l1.write_accesses, l1.write_misses, l1.read_misses) == (1, 1, 1)
    # the L2 gets the written-through store (allocates, dirty) and then the load hits
    assert (l2.write_accesses, l2.read_accesses, l2.read_misses) == (1, 1, 0)
    # nothing is read from DRAM (no fetch on a write miss); the dirty line is flushed at the end
    assert res.memory.dram_read_bytes == 0 and res.memory.dram_write_bytes == 64
    # a store does not wait: the chain is issue (2 x 4) + the load's L2 latency
    assert res.memory.cu.latency_cycles[0] == 8 + 200


def test_scalar_loads_use_the_scalar_cache_and_lds_never_reaches_a_cache():
    x = 0x10000
    ev = uniform_waves([[x, x]])
    sc = simulate(program(Space.SCALAR), ev, tiny_gpu(), calibration=Calibration())
    assert sc.memory.l1.accesses == 0
    assert (sc.memory.scalar.accesses, sc.memory.scalar.hits) == (2, 1)
    lds = simulate(program(Space.LDS), ev, tiny_gpu(), calibration=Calibration())
    assert lds.memory.l1.accesses == lds.memory.scalar.accesses == lds.memory.l2.accesses == 0
    assert lds.memory.lds_instructions == 2 and lds.memory.lds_conflict_cycles == 0


def test_divergent_branch_halves_simd_efficiency():
    p = Program("b", instrs((0, "A", Kind.MARKER), (1, "B", Kind.MARKER)), If(Op(0), Op(1)))
    ev = events_of([[(0, 0)]] * 32 + [[(1, 0)]] * 32)
    res = simulate(p, ev, tiny_gpu(), calibration=Calibration())
    assert res.wave_instructions == 2
    assert res.simd_efficiency == pytest.approx(0.5)


def random_trace(n_lanes, seed=3):
    rng = np.random.default_rng(seed)
    lanes = []
    for _ in range(n_lanes):
        trips = int(rng.integers(1, 6))
        lanes.append([e for _ in range(trips) for e in ((0, int(rng.integers(0, 1 << 16)) * 4), (1, 0))])
    return events_of(lanes)


def test_chunked_simulation_equals_a_whole_run():
    ev = random_trace(64 * 24)
    gpu = tiny_gpu(cus=2, waves_per_simd=2, l1_sets=4, l1_ways=2)
    whole = simulate(program(), ev, gpu, calibration=Calibration())
    # one dispatch round is 2 CUs x 2 waves = 256 lanes; chunks of 1 and 5 rounds
    for chunk in (256, 5 * 256):
        part = simulate(program(), ev, gpu, calibration=Calibration(), chunk_lanes=chunk)
        assert part.to_dict() == whole.to_dict()


def test_same_input_same_statistics():
    ev = random_trace(64 * 10)
    a = simulate(program(), ev, FURY_X).to_dict()
    b = simulate(program(), ev, FURY_X).to_dict()
    assert a == b


def test_timing_bound_and_equations():
    ev = uniform_waves([[0x10000]] * 4)
    gpu = tiny_gpu()
    res = simulate(program(), ev, gpu, calibration=Calibration())
    t = res.timing
    cu = res.memory.cu
    assert t.terms["issue"] == cu.issue_cycles[0] / gpu.simds_per_cu
    assert t.terms["latency"] == max(cu.latency_cycles[0] / 1, cu.max_wave_latency[0])
    assert t.bound == max(t.terms, key=t.terms.get)
    assert t.mrays_per_s == pytest.approx(ev.n_lanes / (t.frame_cycles / gpu.clock_hz) / 1e6)
    # doubling the latency scale doubles a latency-bound frame
    assert t.bound == "latency"
    t2 = estimate(gpu, res.memory, res.occupancy, ev.n_lanes, 2.0)
    assert t2.frame_cycles == pytest.approx(2 * t.frame_cycles)


def test_fit_latency_scale_reproduces_the_measurement():
    ev = random_trace(64 * 8)
    res = simulate(program(), ev, FURY_X, calibration=Calibration())
    target = res.timing.mrays_per_s / 3.0
    k = fit_latency_scale(FURY_X, res.memory, res.occupancy, ev.n_lanes, target)
    est = estimate(FURY_X, res.memory, res.occupancy, ev.n_lanes, k)
    assert est.mrays_per_s == pytest.approx(target, rel=1e-6)
    with pytest.raises(ValueError, match="cannot fit"):
        fit_latency_scale(FURY_X, res.memory, res.occupancy, ev.n_lanes, 1e12)


def test_a_kernel_that_fits_no_cu_is_rejected():
    p = Program("fat", program().instrs, program().body, lds_bytes_per_wave=128 * 1024)
    with pytest.raises(ValueError, match="lds_bytes_per_workgroup"):
        simulate(p, random_trace(64), FURY_X)


def test_an_undeclared_pc_is_reported_with_its_lane():
    from cachemodel.replay import ReplayError

    ev = events_of([[(0, 0x10000), (5, 0)]] + [[(0, 0x10000), (1, 0)]] * 63)
    with pytest.raises(ReplayError, match="undeclared pc 5"):
        simulate(program(), ev, tiny_gpu())
    ev = events_of([[(0, 0x10000), (200, 0)]] * 64)
    with pytest.raises(ValueError, match="pc 200, which program p does not declare"):
        simulate(program(), ev, tiny_gpu())
