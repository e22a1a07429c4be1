"""The event timing model on tiny machines, cycle counts worked out by hand.

Machine of every hand-computed test (``tiny``): VALU 4 cycles an operation, one
address operation per memory instruction, no fitted overhead; the TA takes
64 lane bytes a cycle (a 4-byte wave64 load: 4 cycles); L1 hit 100 cycles,
L2 hit 200 (the request reaches its slice after 100), DRAM 400; LDS 64.
A cold load of one line (all lanes the same address) issued at ``t``:
address op t..t+4, TA t+4..t+8, L1 lookup at t+8, DRAM data at t+408.
"""

import dataclasses
import math
import re
import tomllib
from importlib import resources

import numpy as np
import pytest

from cachemodel.eventsim import CAUSES
from cachemodel.hardware import DramConfig, FURY_X, CacheConfig, LdsConfig, PipelineConfig
from cachemodel.program import If, Instr, Kind, Op, Program, Seq, Space
from cachemodel.simulate import Simulator, simulate
from cachemodel.calibrate import check_measurement
from cachemodel.timing import Calibration, load_calibration
from cachemodel.trace import Events

WAVE = 64
CAL0 = Calibration()


def tiny(cus=1, simds=1, waves_per_simd=1, miss_limit=64, ta_addresses=16, **kw):
    """A small GPU with round latencies (load-to-use totals: L1 100, L2 200, DRAM 400 cycles).

    Its texture addresser takes 16 addresses a clock unless asked, so a wave's instruction is 4
    cycles of TA and a load's legs after it take 96, 196 and 396 cycles."""
    l1 = CacheConfig(name="L1", size_bytes=64 * 16 * 4, line_bytes=64, ways=4, latency_cycles=100)
    l2 = CacheConfig(name="L2", size_bytes=64 * 64 * 16, line_bytes=64, ways=16, write_policy="write-back",
                     write_allocate=True, shared_by_cus=cus, slices=1, latency_cycles=200, bytes_per_cycle=64)
    scalar = CacheConfig(name="scalar", size_bytes=64 * 16, line_bytes=64, ways=4, shared_by_cus=cus,
                         latency_cycles=40, bytes_per_cycle=16)
    lds = LdsConfig(size_bytes=65536, banks=32, bank_bytes=4, alloc_granule_bytes=512, latency_cycles=64)
    pipe = PipelineConfig(ta_addresses_per_cycle=ta_addresses, l1_miss_limit=miss_limit, l2_interleave_bytes=256,
                          address_valu_ops=1, sgprs_per_simd=800)
    dram = DramConfig(bandwidth_bytes_per_s=512_000_000_000, latency_cycles=400)
    return dataclasses.replace(FURY_X, name="tiny", cus=cus, simds_per_cu=simds, waves_per_simd=waves_per_simd,
                               l1=l1, l2=l2, scalar=scalar, lds=lds, dram=dram, pipeline=pipe, **kw)


def events(waves):
    """Events of uniform waves: each wave a list of (pc, addr) its 64 lanes all run."""
    lane, pc, addr = [], [], []
    for w, seq in enumerate(waves):
        for i in range(WAVE):
            for p, a in seq:
                lane.append(w * WAVE + i)
                pc.append(p)
                addr.append(a(i) if callable(a) else a)
    n = len(lane)
    return Events(lane=np.array(lane, np.uint32), pc=np.array(pc, np.uint16), addr=np.array(addr, np.uint64),
                  depth=np.zeros(n, np.uint8), n_lanes=len(waves) * WAVE)


def prog(instrs, body, **kw):
    return Program("t", tuple(instrs), body, vgprs_per_lane=kw.pop("vgprs", 24), **kw)


LD = Instr(0, "LD", Kind.LOAD, Space.GLOBAL, 4)
ALU = Instr(1, "ALU", Kind.MARKER, Space.NONE, 0, 10)
LINE = 1 << 20


def run(program, ev, gpu, **kw):
    return simulate(program, ev, gpu, calibration=CAL0, **kw)


def test_one_wave_one_load_then_an_l1_hit():
    # LD0 cold: address 0..4, TA 4..8, L1 lookup at 8, DRAM data at 4 + 400 = 404 (a load-to-use total).
    # LD1 (same line) waits for LD0 by default, issues at 404: address 404..408, TA 408..412, L1 hit at
    # 408 + 100 = 508; the wave ends when its data is back.
    p = prog([LD, Instr(1, "LD1", Kind.LOAD, Space.GLOBAL, 4)], Seq(Op(0), Op(1)))
    r = run(p, events([[(0, LINE), (1, LINE)]]), tiny())
    assert r.timing.frame_cycles == 508
    assert r.per_wave["cycles"].tolist() == [508]
    assert r.per_wave["l1_requests"].tolist() == [2] and r.per_wave["l1_misses"].tolist() == [1]
    assert r.memory.l1.hits == 1 and r.memory.l2.misses == 1 and r.memory.dram_read_bytes == 64
    assert r.timing.mrays_per_s == pytest.approx(64 / (508 / FURY_X.clock_hz) / 1e6)


def test_two_waves_hide_each_others_latency():
    # One wave: load (data at 404), 10 VALU ops 404..444. Two waves on one SIMD: the second's
    # address op waits for the SIMD (4..8), TA 8..12, data at 408; VALU 404..444 and 444..484.
    p = prog([LD, ALU], Seq(Op(0), Op(1)))
    one = run(p, events([[(0, LINE), (1, 0)]]), tiny(waves_per_simd=2))
    assert one.timing.frame_cycles == 444
    two = run(p, events([[(0, LINE), (1, 0)], [(0, 2 * LINE), (1, 0)]]), tiny(waves_per_simd=2))
    assert two.occupancy == 2
    assert two.timing.frame_cycles == 484
    assert two.per_wave["cycles"].tolist() == [444, 484]
    # the same two waves one at a time: the second is dispatched when the first ends
    serial = run(p, events([[(0, LINE), (1, 0)], [(0, 2 * LINE), (1, 0)]]), tiny(waves_per_simd=1))
    assert serial.timing.frame_cycles == 888


def test_a_store_delays_a_later_load_under_gcn3_vmcnt():
    # LD X (cold, data 404); ALU waits, 404..408; ST of 64 lines: address 408..412, TA 412..416, L1 port
    # 416..479, acks at 416+i+196 (the L2's total after the TA), the last at 675; LD X again: address
    # 412..416, TA 416..420, L1 port free at 480 -> hit at 480 + 96 = 576. vmcnt is in order: the ALU
    # after it waits for the store, to 675..679.
    st = Instr(2, "ST", Kind.STORE, Space.GLOBAL, 4)
    ld2 = Instr(3, "LD2", Kind.LOAD, Space.GLOBAL, 4)
    alu1 = Instr(1, "ALU", Kind.MARKER, Space.NONE, 0, 1)
    alu2 = Instr(4, "ALU2", Kind.MARKER, Space.NONE, 0, 1)
    p = prog([LD, alu1, st, ld2, alu2], Seq(Op(0), Op(1), Op(2), Op(3), Op(4)))
    x = 7 * LINE
    r = run(p, events([[(0, x), (1, 0), (2, lambda i: 3 * LINE + 64 * i), (3, x), (4, 0)]]), tiny())
    assert r.timing.frame_cycles == 679
    assert r.timing.vmcnt_parts["vmcnt_order"] == pytest.approx(675 - 576)
    assert r.memory.l2_write_allocations == 64 and r.memory.dram_read_bytes == 64


def test_ta_bound_wave():
    # Ten independent 64-byte loads of one line (waits_for=()), each four 16-byte instructions of 16
    # cycles at GCN's 4 addresses a clock: the TA takes 64 cycles each, the i-th TA slot
    # 4+64i..68+64i; the last L1 hit at 644 + (100 - 16) = 728 (the L1's total after one TA pass).
    ld = Instr(0, "LD", Kind.LOAD, Space.GLOBAL, 64, waits_for=())
    names = [dataclasses.replace(ld, pc=i, name=f"LD{i}") for i in range(10)]
    p = prog(names, Seq(*[Op(i) for i in range(10)]))
    r = run(p, events([[(i, LINE) for i in range(10)]]), tiny(ta_addresses=4))
    assert r.timing.frame_cycles == 728
    assert r.timing.bound == "ta"
    assert r.timing.utilization["ta"] == pytest.approx(640 / 728)


def test_miss_limit_bounds_a_cu():
    # Six independent cold loads of distinct lines, 4 cycles of TA each: L1 lookups at 8, 12, ..., 28,
    # DRAM data 396 cycles after each (400 after its issue). With two miss slots the third waits for
    # the first's data (404) and so on: 404, 408, 800, 804, 1196, 1200. With 64 slots the last is back
    # at 28 + 396.
    names = [Instr(i, f"LD{i}", Kind.LOAD, Space.GLOBAL, 4, waits_for=()) for i in range(6)]
    p = prog(names, Seq(*[Op(i) for i in range(6)]))
    ev = events([[(i, (i + 1) * LINE) for i in range(6)]])
    assert run(p, ev, tiny(miss_limit=2)).timing.frame_cycles == 1200
    assert run(p, ev, tiny(miss_limit=64)).timing.frame_cycles == 424


def test_dynamic_dispatch_refills_the_cu_that_frees_first():
    # Two CUs, one wave each. Wave 0: three dependent cold loads, data at 404, 808, 1212. Wave 1: one
    # load, ends at 404; wave 2 then goes to CU 1 (free), not CU 0: ends at 404 + 404 = 808.
    ld = [Instr(i, f"LD{i}", Kind.LOAD, Space.GLOBAL, 4) for i in range(3)]
    p = prog(ld, Seq(Op(0), If(Seq(Op(1), Op(2)))))
    ev = events([[(0, LINE), (1, 2 * LINE), (2, 3 * LINE)], [(0, 4 * LINE)], [(0, 5 * LINE)]])
    r = run(p, ev, tiny(cus=2))
    assert r.per_wave["cycles"].tolist() == [1212, 404, 404]
    assert r.timing.frame_cycles == 1212


def test_barrier_waits_for_the_workgroup():
    # A workgroup of two waves on one SIMD. Wave A loads (data 404) and reaches the barrier after it;
    # wave B reaches it at 4 (the SIMD is busy 0..4) and waits 400 cycles. Then ALU 404..408, 408..412.
    bar = Instr(1, "BAR", Kind.BARRIER)
    alu = Instr(2, "ALU", Kind.MARKER, Space.NONE, 0, 1)
    p = prog([LD, bar, alu], Seq(If(Op(0)), Op(1), Op(2)), waves_per_workgroup=2)
    r = run(p, events([[(0, LINE), (1, 0), (2, 0)], [(1, 0), (2, 0)]]), tiny(waves_per_simd=2))
    assert r.occupancy == 2
    assert r.timing.frame_cycles == 412
    assert r.timing.causes["barrier"] == 400


def test_lds_scalar_and_atomic_are_charged_by_mechanism():
    alu = Instr(1, "ALU", Kind.MARKER, Space.NONE, 0, 1)
    # LDS load, all lanes one word: 2 half-wave cycles; data at 4 + 2 + 64 = 70, ALU 70..74
    lds = Instr(0, "LDS", Kind.LOAD, Space.LDS, 4)
    r = run(prog([lds, alu], Seq(Op(0), Op(1)), lds_bytes_per_wave=256), events([[(0, 0), (1, 0)]]), tiny())
    assert r.timing.frame_cycles == 74 and r.timing.causes["lgkmcnt_wait"] == 66
    # scalar load: scalar cache at 5, a miss takes the DRAM's total from there (no TA): data at 405;
    # ALU 405..409
    sc = Instr(0, "SLD", Kind.LOAD, Space.SCALAR, 4)
    r = run(prog([sc, alu], Seq(Op(0), Op(1))), events([[(0, LINE), (1, 0)]]), tiny())
    assert r.timing.frame_cycles == 409 and r.memory.scalar.misses == 1
    # atomic: executed at the L2, which reads the line from DRAM: old value back at 404, ALU 404..408
    at = Instr(0, "ATOM", Kind.ATOMIC, Space.GLOBAL, 4)
    r = run(prog([at, alu], Seq(Op(0), Op(1))), events([[(0, LINE), (1, 0)]]), tiny())
    assert r.timing.frame_cycles == 408 and r.memory.dram_read_bytes == 64 and r.memory.dram_write_bytes == 64


def test_partial_line_writes_and_dram_reads_agree():
    # A 4-byte store allocates its L2 line without DRAM (byte-masked); a later load of the line
    # must read the rest from DRAM: DRAM reads = L2 read fills, write allocations reported apart.
    st = Instr(0, "ST", Kind.STORE, Space.GLOBAL, 4)
    ld = Instr(1, "LD", Kind.LOAD, Space.GLOBAL, 4)
    p = prog([st, ld], Seq(Op(0), Op(1)))
    r = run(p, events([[(0, LINE), (1, LINE)]]), tiny())
    m = r.memory
    assert m.l2_write_allocations == 1 and m.l2_partial_fills == 1
    assert m.dram_read_bytes == m.l2.miss_lines * 64 == 64
    # a store covering its whole line (16 lanes x 4 bytes): the load then hits without DRAM
    r = run(p, events([[(0, lambda i: LINE + 4 * (i % 16)), (1, LINE)]]), tiny())
    assert r.memory.l2_partial_fills == 0 and r.memory.dram_read_bytes == 0


def test_chunking_and_determinism_on_bumpy(tmp_path):
    from simt_raycast import load_scene, run as trace
    from simt_raycast.rays import make_rays
    from simt_raycast.accel import build_accel

    scene = load_scene("bumpy")
    accel = build_accel(scene)
    rays = make_rays(scene, "bounce1", 64, 48, order="tile8")
    for variant in ("stack-lds", "stack-global"):
        res = trace(variant, accel, rays)
        whole = simulate(res.program, res.events, calibration=CAL0)
        again = simulate(res.program, res.events, calibration=CAL0)
        assert whole.to_dict() == again.to_dict()
        for chunk in (64, 64 * 5, 64 * 33):
            part = simulate(res.program, res.events, calibration=CAL0, chunk_lanes=chunk)
            assert part.to_dict() == whole.to_dict()
            for k, v in whole.per_wave.items():
                assert np.array_equal(part.per_wave[k], v), k
        n_waves = -(-len(rays) // WAVE)
        assert all(len(v) == n_waves for v in whole.per_wave.values())
        assert whole.per_wave["instructions"].sum() == whole.wave_instructions
        assert whole.per_wave["active_lanes"].sum() == whole.active_lanes
        assert whole.per_wave["l1_requests"].sum() == whole.memory.l1.accesses
        assert whole.per_wave["l1_misses"].sum() == whole.memory.l1.misses
        assert (whole.per_wave["cycles"] > 0).all()
        assert whole.timing.frame_cycles >= whole.per_wave["cycles"].max()
        # the report's figures are the counts they are made of
        d = whole.to_dict()
        t = whole.timing
        assert d["mrays_per_s"] == t.mrays_per_s == pytest.approx(len(rays) / t.frame_seconds / 1e6, rel=1e-12)
        assert t.frame_seconds == pytest.approx(t.frame_cycles / FURY_X.clock_hz, rel=1e-12)  # CAL0: time scale 1
        assert d["bound"] == t.bound and (t.bound in t.utilization or t.bound.startswith("latency ("))
        assert d["simd_efficiency"] == whole.active_lanes / (WAVE * whole.wave_instructions)
        # every lane-event has one depth: the per-depth terms add up to the whole
        assert whole.depth_lane_events.sum() == whole.active_lanes
        assert whole.depth_instructions.sum() >= whole.wave_instructions
        assert set(d["simd_efficiency_by_depth"]) == {str(x) for x in np.flatnonzero(whole.depth_instructions)}
        m = whole.memory
        assert d["lines_per_request"] == m.requests / m.request_instructions
        assert d["occupancy_waves_per_cu"] == whole.occupancy == Simulator(res.program, FURY_X,
                                                                           calibration=CAL0).occupancy
        for level in ("l1", "l2"):
            assert d[level]["hit_rate"] == d[level]["hits"] / d[level]["accesses"]
        # causes add up to the waves' residency
        assert sum(whole.timing.causes.values()) == pytest.approx(whole.per_wave["cycles"].sum(), rel=1e-9)


def test_lanes_per_chunk_is_a_workgroup_and_bound_model_is_kept():
    p = prog([LD, ALU], Seq(Op(0), Op(1)), waves_per_workgroup=2)
    sim = Simulator(p, tiny(waves_per_simd=2), calibration=CAL0)
    assert sim.lanes_per_chunk == 128
    ev = events([[(0, LINE), (1, 0)]] * 4)
    b = simulate(p, ev, tiny(waves_per_simd=2), calibration=CAL0, timing="bound")
    # the bound model's frame is its largest term, which names the bound
    assert b.timing.terms[b.timing.bound] == b.timing.frame_cycles == max(b.timing.terms.values())
    assert b.timing.latency_scale == 1.0
    with pytest.raises(ValueError, match="timing model"):
        Simulator(p, tiny(), timing="formula")


def test_measurement_and_calibration_validation(tmp_path):
    for bad in (float("nan"), float("inf"), 0, -3.0, "fast"):
        with pytest.raises(ValueError, match="measured rate"):
            check_measurement(bad)
    assert check_measurement("53.8") == 53.8
    with pytest.raises(ValueError, match="overhead_ops"):
        Calibration(overhead_ops=math.nan)


def test_a_calibration_saved_reads_back_equal_with_its_comments(tmp_path):
    cal = Calibration(time_scale=0.1 + 0.2, overhead_ops=1.25, measured_mrays_per_s=53.8,
                      source='Fury X "quoted" \\ and a newline\n', fitted_on="bumpy", resolution="8x8",
                      order="tile8", alternative_overhead_ops=508.71875, overhead_simd_share=0.25)
    path = cal.save(tmp_path / "cal.toml", comments={"": "how it was fitted", "overhead_simd_share": "ASSUMPTION"})
    assert load_calibration(path) == cal
    text = path.read_text()
    # the fitted constant first, under the file's comment, at full precision
    assert text.startswith("# how it was fitted\ntime_scale = 0.30000000000000004\nmeasured_mrays_per_s = 53.8\n")
    assert "# ASSUMPTION\noverhead_simd_share = 0.25\n" in text
    assert text.endswith("overhead_ops = 1.25\n")
    assert set(tomllib.loads(text)) == {f.name for f in dataclasses.fields(Calibration)}


def test_the_shipped_calibration_loads_as_its_file_says():
    text = resources.files("cachemodel").joinpath("calibration.toml").read_text()
    cal = load_calibration()
    assert cal == Calibration(**tomllib.loads(text))
    # the time-scale fit to the design's one measurement, on the rays it was taken of
    assert cal.measured_mrays_per_s == 53.8 and (cal.resolution, cal.order) == ("512x384", "tile8")
    assert cal.overhead_ops == 0 and cal.time_scale > 1 and cal.alternative_overhead_ops > 0


@pytest.mark.parametrize("text, message", [
    ('overhead_ops = "x"\n', "key 'overhead_ops' must be a number, got 'x'"),
    ("time_scale = true\n", "key 'time_scale' must be a number, got True"),
    ("time_scale = inf\n", "key 'time_scale' must be finite, got inf"),
    ("measured_mrays_per_s = nan\n", "key 'measured_mrays_per_s' must be finite, got nan"),
    ("source = 3\n", "key 'source' must be a string, got 3"),
    ("time_scale = 0.0\n", "Calibration.time_scale must be a finite number > 0, got 0.0"),
    ("overhead_simd_share = 1.5\n", "Calibration.overhead_simd_share must be a number in 0..1"),
    ("speed = 1\nlatency = 2\n", "unknown keys latency, speed; a calibration has time_scale, overhead_ops, "),
    ("time_scale = \n", "invalid TOML"),
    ("latency_scale = 7.4\n", "old max-of-terms model .* run `simt-raycast calibrate` again"),
])
def test_a_bad_calibration_file_is_refused_naming_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "cal.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=f"^calibration file {re.escape(str(path))}:? .*{message}"):
        load_calibration(path)


def test_an_unreadable_calibration_file_is_refused_naming_it(tmp_path):
    (tmp_path / "bin.toml").write_bytes(b"time_scale = 1.0 # \xff\xfe\n")
    with pytest.raises(ValueError, match="bin.toml: not UTF-8 text"):
        load_calibration(tmp_path / "bin.toml")
    with pytest.raises(ValueError, match=f"{re.escape(str(tmp_path))}: is a directory"):
        load_calibration(tmp_path)
    with pytest.raises(ValueError, match="missing.toml: No such file"):
        load_calibration(tmp_path / "missing.toml")


def test_l2_slices_follow_the_hashed_interleave():
    from cachemodel.eventsim import l2_slice

    # 64 lanes store to a per-lane stack 256 B apart (the global stack's stride): with line-interleaved
    # slices (line mod 16) only 4 of the 16 slices would see them; the hash spreads them evenly.
    st = Instr(0, "ST", Kind.STORE, Space.GLOBAL, 4)
    p = prog([st], Op(0))
    ev = events([[(0, lambda i: (1 << 24) + 256 * i)]])
    r = run(p, ev, FURY_X)
    lines = ((1 << 24) + 256 * np.arange(64)) // 64
    expect = np.bincount(l2_slice(lines, 64, 256, 16), minlength=16)
    assert r.memory.l2_slice_lines.tolist() == expect.tolist()
    assert expect.min() == expect.max() == 4
    assert len(set((lines % 16).tolist())) == 4


def test_declared_waits_replace_the_default_dependency():
    # LD1 declares it needs nothing: it issues while LD0 is in flight (data 404 and 408), so the
    # wave ends at 408 instead of 404 + 404.
    ld1 = Instr(1, "LD1", Kind.LOAD, Space.GLOBAL, 4, waits_for=())
    p = prog([LD, ld1], Seq(Op(0), Op(1)))
    ev = events([[(0, LINE), (1, 2 * LINE)]])
    assert run(p, ev, tiny()).timing.frame_cycles == 408
    p = prog([LD, Instr(1, "LD1", Kind.LOAD, Space.GLOBAL, 4)], Seq(Op(0), Op(1)))
    assert run(p, ev, tiny()).timing.frame_cycles == 808
    # the declaration survives a trace file's program description
    assert Program.from_dict(prog([LD, ld1], Seq(Op(0), Op(1))).to_dict()).instr(1).waits_for == ()
    with pytest.raises(ValueError, match="not a load"):
        prog([LD, Instr(1, "X", Kind.LOAD, Space.GLOBAL, 4, waits_for=(5,))], Seq(Op(0), Op(1)))


def test_sgprs_and_scratch_bytes_travel_with_the_program():
    p = prog([LD], Op(0), sgprs_per_wave=100, scratch_bytes_per_lane=260, vgprs=24)
    q = Program.from_dict(p.to_dict())
    assert (q.sgprs_per_wave, q.scratch_bytes_per_lane) == (100, 260)
    assert Program.from_dict({k: v for k, v in p.to_dict().items()
                              if k not in ("sgprs_per_wave", "scratch_bytes_per_lane")}).sgprs_per_wave == 0
    # 100 SGPRs: 8 waves a SIMD on GCN3 (800 SGPRs), so 32 per CU
    assert Simulator(p, FURY_X, calibration=CAL0).occupancy == 32


def test_overhead_slows_every_instruction_and_the_fit_finds_it():
    from cachemodel.calibrate import fit_overhead

    p = prog([LD, ALU], Seq(Op(0), Op(1)))
    ev = events([[(0, LINE), (1, 0)]])
    # overhead 2.5 ops: address (1+2.5) ops 0..14, TA 14..18, data at 18 + 396 = 414; ALU (10+2.5) ops:
    # 414..464
    r = simulate(p, ev, tiny(), calibration=Calibration(overhead_ops=2.5))
    assert r.timing.frame_cycles == 464
    target = run(p, ev, tiny()).timing.mrays_per_s / 1.1
    x, predicted, r0 = fit_overhead(p, ev, tiny(), target)
    assert x > 0 and predicted == pytest.approx(target, rel=1e-3) and r0 > target
    with pytest.raises(ValueError, match="cannot fit"):
        fit_overhead(p, ev, tiny(), r0 * 2)
    with pytest.raises(ValueError, match="measured rate"):
        fit_overhead(p, ev, tiny(), float("nan"))


def test_the_fitted_time_scale_scales_every_run_alike_and_is_exact():
    from cachemodel.calibrate import fit_time_scale

    p = prog([LD, ALU], Seq(Op(0), Op(1)))
    alu = Instr(0, "LD", Kind.LOAD, Space.GLOBAL, 4, valu_ops=200)
    runs = [(p, events([[(0, LINE), (1, 0)]])), (prog([alu, ALU], Seq(Op(0), Op(1))), events([[(0, LINE), (1, 0)]]))]
    raw = [simulate(q, ev, tiny(), calibration=CAL0).timing for q, ev in runs]
    scaled = [simulate(q, ev, tiny(), calibration=Calibration(time_scale=4.0)).timing for q, ev in runs]
    for r, s in zip(raw, scaled):
        # the same simulated cycles, four times the seconds: no two runs can swap places
        assert s.frame_cycles == r.frame_cycles and s.mrays_per_s == pytest.approx(r.mrays_per_s / 4)
        assert s.time_scale == 4.0 and s.to_dict()["time_scale"] == 4.0
    k, r0 = fit_time_scale(*runs[0], tiny(), raw[0].mrays_per_s / 3)
    assert k == pytest.approx(3.0) and r0 == raw[0].mrays_per_s
    with pytest.raises(ValueError, match="time_scale"):
        Calibration(time_scale=0.0)
    with pytest.raises(ValueError, match="measured rate"):
        fit_time_scale(*runs[0], tiny(), -1.0)


def test_sensitivity_varies_the_overhead_hypothesis_of_a_time_scale_calibration():
    from cachemodel.sensitivity import CALIBRATION_CONSTANT, SHARE_CONSTANT, sensitivity, vary

    p = prog([LD, ALU], Seq(Op(0), Op(1)))
    ev = events([[(0, LINE), (1, 0)]])
    cal = Calibration(time_scale=2.0, alternative_overhead_ops=2.5)
    _, alt = vary(tiny(), cal, CALIBRATION_CONSTANT, 1.0)
    assert alt.time_scale == 1.0 and alt.overhead_ops == 2.5  # the gap as overhead, not as a scale
    assert simulate(p, ev, tiny(), calibration=alt).timing.frame_cycles == 464  # as in the overhead test above
    s = sensitivity([("a", p, ev)], tiny(), cal, constants=None, factors=(1.0,))
    # the baseline: 444 cycles (no overhead) at time scale 2; the overhead hypothesis at x1, whatever
    # the VALU share of one wave alone: 464 cycles at time scale 1
    clock = tiny().clock_hz
    assert s.baseline["a"] == pytest.approx(WAVE / (2 * 444 / clock) / 1e6)
    assert s.varied[(CALIBRATION_CONSTANT, 1.0)]["a"] == pytest.approx(WAVE / (464 / clock) / 1e6)
    assert s.varied[(SHARE_CONSTANT, 1.0)]["a"] == s.varied[(CALIBRATION_CONSTANT, 1.0)]["a"]
    # no hypothesis fitted: nothing to vary but the hardware constants
    s0 = sensitivity([("a", p, ev)], tiny(), Calibration(time_scale=2.0), factors=(1.0,))
    assert all(c not in (CALIBRATION_CONSTANT, SHARE_CONSTANT) for c, _ in s0.varied)


def test_sensitivity_ranges_and_order():
    from cachemodel.sensitivity import CALIBRATION_CONSTANT, sensitivity

    p = prog([LD, ALU], Seq(Op(0), Op(1)))
    memory_bound = events([[(0, LINE), (1, 0)]])
    alu = Instr(0, "LD", Kind.LOAD, Space.GLOBAL, 4, valu_ops=200)
    compute_bound = events([[(0, LINE), (1, 0)]])
    runs = [("mem", p, memory_bound), ("alu", prog([alu, ALU], Seq(Op(0), Op(1))), compute_bound)]
    s = sensitivity(runs, tiny(), CAL0, constants=("dram.latency_cycles", CALIBRATION_CONSTANT), factors=(0.5, 2.0))
    # doubling the DRAM latency (a load-to-use total): the memory-bound run goes from 444 to 844 cycles
    assert s.varied[("dram.latency_cycles", 2.0)]["mem"] == pytest.approx(s.baseline["mem"] * 444 / 844)
    lo, hi = s.range("mem")
    assert lo <= s.baseline["mem"] <= hi and lo < hi
    assert s.order() == ["mem", "alu"]
    assert s.robust_pairs() == {("mem", "alu"): True}
    d = s.to_dict()
    assert d["order"] == ["mem", "alu"]
    dram = d["constants"]["dram.latency_cycles"]
    assert dram == {"value": 400, "x0.5": s.varied[("dram.latency_cycles", 0.5)],
                    "x2": s.varied[("dram.latency_cycles", 2.0)]}
    # half the DRAM latency: data at 4 + 200, ALU 204..244
    assert dram["x0.5"]["mem"] == pytest.approx(WAVE / (244 / tiny().clock_hz) / 1e6)
    assert "holds under every variation" in s.report()
    with pytest.raises(ValueError, match="unique"):
        sensitivity([runs[0], runs[0]], tiny(), CAL0)


def test_simulate_command_timing_models_and_sensitivity(tmp_path, capsys):
    import json

    from simt_raycast.cli import main

    traces = []
    for variant in ("stack-lds", "stack-global"):
        out = tmp_path / f"{variant}.npz"
        assert main(["trace-dump", "--scene", "bumpy", "--resolution", "16x16", "--variant", variant,
                     "--out", str(out), "--no-progress", "--no-check"]) == 0
        traces.append(str(out))
    capsys.readouterr()
    js = tmp_path / "event.json"
    assert main(["simulate", traces[0], "--json", str(js), "--no-progress"]) == 0
    text = capsys.readouterr().out
    for word in ("cycles by cause", "vmcnt_wait", "utilisation", "waves per CU", "dispatch tail", "bound:"):
        assert word in text
    data = json.loads(js.read_text())
    assert data["timing"]["model"] == "event" and set(data["timing"]["causes_wave_cycles"]) == set(CAUSES)
    assert data["mrays_per_s"] == data["timing"]["mrays_per_s"] == pytest.approx(
        data["rays"] / (data["timing"]["frame_ms"] / 1e3) / 1e6, rel=1e-12)
    assert main(["simulate", traces[0], "--timing", "bound", "--no-progress"]) == 0
    assert "bound model" in capsys.readouterr().out
    js = tmp_path / "sens.json"
    assert main(["simulate", *traces, "--sensitivity", "--json", str(js), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "sensitivity (Mrays/s)" in text and "l2.latency_cycles" in text and "order" in text
    data = json.loads(js.read_text())
    assert len(data["runs"]) == 2 and set(data["sensitivity"]["range_mrays_per_s"]) == {"stack-lds", "stack-global"}
    for run in data["runs"]:  # each run's range spans its own rate
        lo, hi = data["sensitivity"]["range_mrays_per_s"][run["variant"]]
        assert lo <= run["mrays_per_s"] <= hi and lo < hi
    with pytest.raises(SystemExit):
        main(["simulate", traces[0], "--timing", "formula", "--no-progress"])


def test_sensitivity_ties_are_not_order_changes():
    from cachemodel.sensitivity import Sensitivity

    s = Sensitivity(labels=("a", "b", "c"), baseline={"a": 100.0, "b": 101.0, "c": 50.0},
                    varied={("x", 2.0): {"a": 102.0, "b": 100.0, "c": 60.0},
                            ("y", 2.0): {"a": 40.0, "b": 100.0, "c": 60.0}},
                    values={"x": 1, "y": 1})
    assert s.ties() == [("a", "b")]
    assert [(c, f) for c, f, _ in s.order_changes()] == [("y", 2.0)]
    assert s.robust_pairs() == {("a", "c"): False, ("b", "c"): True}
    assert s.range("a") == (40.0, 102.0)


def test_l2_byte_masks_accumulate_over_partial_writes():
    # Two stores write the two halves of a line (8 lanes x 4 bytes each); the load after them
    # finds the line whole in the L2: no DRAM read, no partial fill.
    s0 = Instr(0, "S0", Kind.STORE, Space.GLOBAL, 4)
    s1 = Instr(1, "S1", Kind.STORE, Space.GLOBAL, 4)
    ld = Instr(2, "LD", Kind.LOAD, Space.GLOBAL, 4)
    p = prog([s0, s1, ld], Seq(Op(0), Op(1), Op(2)))
    r = run(p, events([[(0, lambda i: LINE + 4 * (i % 8)), (1, lambda i: LINE + 32 + 4 * (i % 8)), (2, LINE)]]),
            tiny())
    assert r.memory.l2_write_allocations == 1 and r.memory.l2_partial_fills == 0
    assert r.memory.dram_read_bytes == 0 and r.memory.l2.read_misses == 0


def test_a_trace_with_wave_uniform_work_needs_its_wave_size():
    import dataclasses

    from cachemodel.hardware import FURY_X
    from cachemodel.program import Instr, Kind, Op, Program, Seq, Space, WaveLoop
    from cachemodel.simulate import Simulator

    prog = Program("uniform-fetch", (Instr(0, "FETCH", Kind.LOAD, Space.SCALAR, 64, uniform=True),),
                   Seq(WaveLoop(Op(0))))
    Simulator(prog, FURY_X)  # 64-lane waves: fine
    with pytest.raises(ValueError, match="replays only with 64-lane waves, not the 32"):
        Simulator(prog, dataclasses.replace(FURY_X, wave_size=32, valu_cycles=2))


def test_a_chunk_larger_than_feed_events_is_simulated_in_pieces_with_the_same_result(monkeypatch):
    import importlib

    import simt_raycast as sr

    simulate_module = importlib.import_module("cachemodel.simulate")  # the package exports a function of that name

    scene = sr.load_scene("bumpy")
    res = sr.run("stack-lds", sr.build_accel(scene), sr.make_rays(scene, "bounce1", 32, 32))
    whole = simulate_module.simulate(res.program, res.events, chunk_lanes=1 << 20).to_dict()
    monkeypatch.setattr(simulate_module, "FEED_EVENTS", 1000)
    pieces = simulate_module.simulate(res.program, res.events, chunk_lanes=1 << 20).to_dict()
    assert pieces == whole


# --------------------------------------------------------------------------- the compiled instruction stream

def test_compiled_costs_issue_every_class_at_its_rate():
    # A marker of 2 valu + 1 64-bit shift + 1 s_and_saveexec + 1 untaken branch: the wave's time is every
    # instruction in order (4 + 4 + 32 + 8 + 4 = 52 cycles); its SIMD's vector ALU is busy 40 of them,
    # its scalar ALU 8
    from cachemodel.program import Cost

    m = Instr(0, "M", Kind.MARKER, cost=Cost(issue={"valu": 2, "valu_shift64": 1, "salu_saveexec": 1,
                                                     "cbranch_untaken": 1}))
    r = run(prog([m], Op(0)), events([[(0, 0)]]), tiny())
    assert r.timing.frame_cycles == 52
    busy = r.timing.utilization
    assert busy["simd"] == pytest.approx(40 / 52) and busy["salu"] == pytest.approx(8 / 52)
    # two waves on one SIMD share its vector ALU: the second's block starts when the first's VALU part ends
    # (40), and it is not alone on its SIMD any more
    two = run(prog([m], Op(0)), events([[(0, 0)], [(0, 0)]]), tiny(waves_per_simd=2))
    assert two.per_wave["cycles"].tolist() == [52, 92]


def test_a_dependency_stall_costs_only_a_wave_alone_on_its_simd():
    from cachemodel.program import Cost

    m = Instr(0, "M", Kind.MARKER, cost=Cost(issue={"valu": 1, "stall_valu_salu": 1}))
    alone = run(prog([m], Op(0)), events([[(0, 0)]]), tiny(waves_per_simd=2))
    assert alone.timing.frame_cycles == 4 + 16
    # with a second wave resident on the SIMD the other wave's instructions hide the stall
    both = run(prog([m], Op(0)), events([[(0, 0)], [(0, 0)]]), tiny(waves_per_simd=2))
    assert both.per_wave["cycles"].tolist() == [4, 8]


def test_a_load_read_in_awaited_pieces_costs_a_round_trip_each_and_the_ta_a_pass_each():
    # 48 bytes a lane read as three dwordx4, each awaited before the next: the access's issue turn 0..4,
    # the TA's three passes 4..16 (16 addresses a clock), the first piece's DRAM leg to 16 + 396; each
    # later piece finds its line in the L1: an L1 load-to-use latency (100) more
    from cachemodel.program import Cost

    one = Cost(issue={"vmem_load": 1}, round_trips=1, vmem=3)
    three = Cost(issue={"vmem_load": 1}, round_trips=3, vmem=3)
    for cost, frame in ((one, 4 + 12 + 396), (three, 4 + 12 + 396 + 2 * 100)):
        ld = Instr(0, "TRI", Kind.LOAD, Space.GLOBAL, 48, cost=cost)
        r = run(prog([ld], Op(0)), events([[(0, LINE)]]), tiny())
        assert r.timing.frame_cycles == frame
        assert r.timing.utilization["ta"] == pytest.approx(12 / frame)


def test_latencies_are_load_to_use_totals_on_the_fury_x():
    # A pointer chase: one wave, one dword load after another, each hitting one level: the time from a
    # load's issue to its data is that level's latency (190, 320, 450 cycles), the TA pass included
    from cachemodel.hardware import FURY_X
    from cachemodel.program import Cost

    ld = [Instr(i, f"LD{i}", Kind.LOAD, Space.GLOBAL, 4, cost=Cost(issue={"vmem_load": 1}, round_trips=1, vmem=1))
          for i in range(3)]
    p = prog(ld, Seq(Op(0), Op(1), Op(2)))
    cold = run(p, events([[(0, LINE), (1, 2 * LINE), (2, 3 * LINE)]]), FURY_X)
    hit = run(p, events([[(0, LINE), (1, LINE), (2, LINE)]]), FURY_X)
    turn = FURY_X.issue.vmem_load
    assert cold.timing.frame_cycles == 3 * (turn + FURY_X.dram.latency_cycles)
    assert hit.timing.frame_cycles == turn + FURY_X.dram.latency_cycles + 2 * (turn + FURY_X.l1.latency_cycles)
    # an L2 hit: the line in the L2 but not in this CU's L1 (the other CU's wave read it first)
    two_cus = dataclasses.replace(FURY_X, cus=2, scalar=dataclasses.replace(FURY_X.scalar, shared_by_cus=2))
    p2 = prog(ld[:2], Seq(Op(0), If(Op(1))))
    l2 = run(p2, events([[(0, LINE)], [(0, 2 * LINE), (1, LINE)]]), two_cus)
    miss = turn + FURY_X.dram.latency_cycles
    assert l2.per_wave["cycles"].tolist() == [miss, miss + turn + FURY_X.l2.latency_cycles]


def test_the_report_and_json_name_the_kernel_its_occupancy_limit_and_provenance():
    from simt_raycast import load_scene, run as trace
    from simt_raycast.accel import build_accel
    from simt_raycast.rays import make_rays

    scene = load_scene("bumpy")
    # the earlier 64-entry LDS stack: its LDS sets the occupancy
    res = trace("stack-lds", build_accel(scene), make_rays(scene, "primary", 16, 16), stack_entries=64,
                global_stack_entries=0, node_layout="bvh2-64")
    sim = simulate(res.program, res.events, calibration=CAL0)
    k = sim.to_dict()["kernel"]
    assert (k["vgprs_per_lane"], k["sgprs_per_wave"]) == (res.program.vgprs_per_lane, res.program.sgprs_per_wave)
    assert k["lds_bytes_per_workgroup"] == 64 * 64 * 4 and k["occupancy_waves_per_cu"] == sim.occupancy == 4
    assert k["occupancy_set_by"] == "LDS" and k["occupancy_limits"]["VGPRs"] == 16
    assert k["compiled_costs"] and "clang version" in k["provenance"] and "stack.cl" in k["provenance"]
    assert "sha256" in k["provenance"]
    text = sim.report()
    assert "4 waves a CU, set by LDS" in text and k["provenance"] in text


def test_sensitivity_varies_the_compiled_instruction_counts():
    from cachemodel.program import Cost
    from cachemodel.sensitivity import INSTRUCTIONS_CONSTANT, factors_of, sensitivity

    # a marker of 10 full-rate VALU instructions: 40 cycles, 50 at 1.25x, 32 at 0.8x
    m = Instr(0, "M", Kind.MARKER, cost=Cost(issue={"valu": 10}))
    s = sensitivity([("m", prog([m], Op(0)), events([[(0, 0)]]))], tiny(), CAL0, constants=(INSTRUCTIONS_CONSTANT,))
    assert factors_of(INSTRUCTIONS_CONSTANT) == (0.8, 1.25)
    assert s.varied[(INSTRUCTIONS_CONSTANT, 1.25)]["m"] == pytest.approx(s.baseline["m"] * 40 / 50)
    assert s.varied[(INSTRUCTIONS_CONSTANT, 0.8)]["m"] == pytest.approx(s.baseline["m"] * 40 / 32)
    # the measured and estimated constants are varied over their own ranges
    assert factors_of("l1.latency_cycles") == (0.8, 1.25)
    assert factors_of("dram.latency_cycles") == (300 / 450, 600 / 450)


def test_sensitivity_with_configurations_a_variant_cannot_run():
    from cachemodel.sensitivity import Sensitivity

    # "a" cannot run with 16 stack entries (overflow): None, no order there; "b" is faster under it
    s = Sensitivity(labels=("a", "b", "c"), baseline={"a": 100.0, "b": 80.0, "c": 50.0},
                    varied={("stack_entries", "16"): {"a": None, "b": 90.0, "c": 50.0},
                            ("x", 2.0): {"a": 110.0, "b": 70.0, "c": 60.0}},
                    values={"stack_entries": 64, "x": 1})
    assert s.range("a") == (100.0, 110.0)
    assert s.robust_pairs() == {("a", "b"): True, ("a", "c"): True, ("b", "c"): True}
    assert s.robust_order() == [["a", "b", "c"]]
    text = s.report()
    assert "=16" in text and "orderings that hold under every variation: a > b > c" in text
    assert s.to_dict()["constants"]["stack_entries"]["=16"]["a"] is None


def test_run_sensitivity_traces_each_configuration_once_more(tmp_path, capsys):
    import json

    from simt_raycast.cli import main

    js = tmp_path / "s.json"
    assert main(["run", "--variants", "stack-lds,stackless", "--rays", "primary", "--resolution", "16x16",
                 "--sensitivity", "--no-progress", "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "orderings that hold under every variation" in out and "compiled.instruction_count" in out
    sens = json.loads(js.read_text())["sensitivity"]["primary"]
    assert set(sens["constants"]["stack_entries"]) == {"value", "=16", "=32", "=64", "=128"}
    assert sens["constants"]["stack_entries"]["value"] == "16"  # the LDS stack's resolved default
    # stackless has no stack: its rate is the baseline's under every stack configuration
    base = sens["baseline_mrays_per_s"]["stackless"]
    assert {sens["constants"]["stack_entries"][k]["stackless"] for k in ("=16", "=32", "=64", "=128")} == {base}
    # stack-lds's own 16 entries are its baseline; another size is traced again (and runs here)
    lds = sens["constants"]["stack_entries"]
    assert lds["=16"]["stack-lds"] == sens["baseline_mrays_per_s"]["stack-lds"]
    assert lds["=128"]["stack-lds"] > 0


def test_the_instruction_store_compacts_under_one_workgroup_chunks_with_the_same_result():
    # a cooperative trace (hundreds of instructions a wave) on a 1-CU GPU (12 resident waves of 48)
    # fed one workgroup at a time: the store moves the resident waves' remaining instructions to its
    # front many times, and the numbers stay those of the whole trace fed at once
    from simt_raycast import load_scene, run as trace
    from simt_raycast.accel import build_accel
    from simt_raycast.rays import make_rays

    scene = load_scene("bumpy")
    res = trace("partition-copy", build_accel(scene), make_rays(scene, "bounce1", 64, 48, order="tile8"))
    gpu = dataclasses.replace(FURY_X, cus=1, scalar=dataclasses.replace(FURY_X.scalar, shared_by_cus=1))
    whole = Simulator(res.program, gpu, calibration=CAL0)
    whole.feed(res.events)
    parts = Simulator(res.program, gpu, calibration=CAL0)
    step = parts.lanes_per_chunk
    for lo in range(0, res.events.n_lanes, step):
        parts.feed(res.events.lanes(lo, min(lo + step, res.events.n_lanes)))
    assert parts._ev._store.compactions >= 2 and whole._ev._store.compactions == 0
    a, b = whole.result(), parts.result()
    assert a.to_dict() == b.to_dict()
    for k, v in a.per_wave.items():
        assert np.array_equal(b.per_wave[k], v), k


def test_a_store_past_its_32_bit_request_indices_is_refused_by_name(monkeypatch):
    # the instruction store indexes line requests with int32: a chunk that would take it past them is
    # refused with a MemoryError that says what to do, not wrapped round into wrong addresses
    import cachemodel.eventsim as eventsim

    # one wave, two loads of a line each scattered over lanes: 2 x 64 / 16 = 8 line requests
    p = prog([LD, Instr(1, "LD1", Kind.LOAD, Space.GLOBAL, 4)], Seq(Op(0), Op(1)))
    ev = events([[(0, lambda i: LINE + 64 * (i // 16)), (1, lambda i: 2 * LINE + 64 * (i // 16))]])
    sim = Simulator(p, tiny(), calibration=CAL0)
    run(p, ev, tiny())  # within the limit, the same trace runs
    monkeypatch.setattr(eventsim, "_MAX_REQUESTS", 3)
    with pytest.raises(MemoryError, match="32-bit indices.*--chunk-lanes"):
        sim.feed(ev)
