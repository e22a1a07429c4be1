"""The trace file format: round trip, atomic writes and the errors of bad files."""

import json
import os

import numpy as np
import pytest

from cachemodel.program import Kind, Loop, Op, Program, Seq, Space, instrs
from cachemodel.atomicio import atomic_write, remove_stale_temporaries
from cachemodel.trace import (Events, Trace, TraceFormatError, TraceWriter, open_trace, read_meta, read_trace,
                              validate_events, write_trace)

PROGRAM = Program("t", instrs((0, "LOAD", Kind.LOAD, Space.GLOBAL, 16), (1, "MARK", Kind.MARKER)),
                  Seq(Op(0), Loop(Op(1))))


def make_trace(n_lanes=130, seed=1):
    rng = np.random.default_rng(seed)
    trips = rng.integers(0, 5, n_lanes)
    lane = np.repeat(np.arange(n_lanes, dtype=np.uint32), trips + 1)
    first = np.r_[True, lane[1:] != lane[:-1]]
    pc = np.where(first, 0, 1).astype(np.uint16)
    addr = rng.integers(0, 1 << 40, len(lane)).astype(np.uint64)
    depth = rng.integers(0, 30, len(lane)).astype(np.uint8)
    ev = Events(lane=lane, pc=pc, addr=addr, depth=depth, n_lanes=n_lanes)
    return Trace(program=PROGRAM, events=ev, meta={"scene": {"name": "x"}}, extras={"hit_t": rng.random(n_lanes)})


@pytest.mark.parametrize("compress", [False, True])
def test_round_trip(tmp_path, compress):
    tr = make_trace()
    path = write_trace(tmp_path / "a.npz", tr, compress=compress)
    back = read_trace(path)
    assert back.program == PROGRAM
    for f in ("lane", "pc", "addr", "depth"):
        np.testing.assert_array_equal(getattr(back.events, f), getattr(tr.events, f))
    np.testing.assert_array_equal(back.extras["hit_t"], tr.extras["hit_t"])
    assert back.meta["scene"] == {"name": "x"} and back.n_lanes == 130
    assert read_meta(path)["n_events"] == len(tr.events)
    assert os.listdir(tmp_path) == ["a.npz"]


def test_same_input_same_bytes(tmp_path):
    a = write_trace(tmp_path / "a.npz", make_trace()).read_bytes()
    b = write_trace(tmp_path / "b.npz", make_trace()).read_bytes()
    assert a == b


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    tr = make_trace()
    bad = Trace(program=tr.program, events=tr.events, extras={"obj": np.array([object()])})
    with pytest.raises(ValueError, match="Python objects"):
        write_trace(tmp_path / "a.npz", bad)
    write_trace(tmp_path / "a.npz", tr)
    before = (tmp_path / "a.npz").read_bytes()

    def disk_full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OSError, match="No space"):
        write_trace(tmp_path / "a.npz", make_trace(seed=2))
    assert os.listdir(tmp_path) == ["a.npz"]
    assert (tmp_path / "a.npz").read_bytes() == before


def test_events_must_follow_the_contract():
    with pytest.raises(ValueError, match="sorted by lane"):
        Events(lane=np.array([1, 0], np.uint32), pc=np.zeros(2, np.uint16), addr=np.zeros(2, np.uint64),
               depth=np.zeros(2, np.uint8), n_lanes=2)
    with pytest.raises(ValueError, match="dtype"):
        Events(lane=np.array([0, 1], np.int64), pc=np.zeros(2, np.uint16), addr=np.zeros(2, np.uint64),
               depth=np.zeros(2, np.uint8), n_lanes=2)


def test_lane_slices_and_concatenation_round_trip():
    ev = make_trace().events
    parts = [ev.lanes(0, 64), ev.lanes(64, 128), ev.lanes(128, 130)]
    back = Events.concatenate(parts)
    np.testing.assert_array_equal(back.lane, ev.lane)
    np.testing.assert_array_equal(back.addr, ev.addr)
    assert back.n_lanes == ev.n_lanes


def test_truncated_file(tmp_path):
    path = write_trace(tmp_path / "a.npz", make_trace(2000))
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 30, 100):
        (tmp_path / "cut.npz").write_bytes(data[:cut])
        with pytest.raises(TraceFormatError, match="truncated"):
            read_trace(tmp_path / "cut.npz")


def test_foreign_files(tmp_path):
    np.savez(tmp_path / "other.npz", x=np.arange(3))
    with pytest.raises(TraceFormatError, match="without a 'meta' member"):
        read_trace(tmp_path / "other.npz")
    np.savez(tmp_path / "tag.npz", meta=np.frombuffer(json.dumps({"format": "other"}).encode(), np.uint8))
    with pytest.raises(TraceFormatError, match="format tag 'other'"):
        read_trace(tmp_path / "tag.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(TraceFormatError, match="not a trace file"):
        read_trace(tmp_path / "text.npz")
    with pytest.raises(TraceFormatError, match="no such trace file"):
        read_trace(tmp_path / "missing.npz")


def _members(path):
    """Every member of a trace file, by name."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _rewrite(path, out, members=None, **meta_changes):
    """Write ``members`` (default: those of ``path``) to ``out`` with ``meta_changes`` in the metadata."""
    members = members or _members(path)
    meta = json.loads(bytes(members["meta"]).decode())
    for k, v in meta_changes.items():
        meta[k] = v
    members["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(out, **members)
    return out


def test_future_version(tmp_path):
    path = write_trace(tmp_path / "a.npz", make_trace())
    with pytest.raises(TraceFormatError, match="schema version 99, newer"):
        read_trace(_rewrite(path, tmp_path / "future.npz", schema_version=99))


def test_member_shape_mismatch_is_reported(tmp_path):
    path = write_trace(tmp_path / "a.npz", make_trace())
    members = _members(path)
    members["chunk000000_addr"] = members["chunk000000_addr"][:-5]
    with pytest.raises(TraceFormatError, match="chunk000000_addr"):
        read_trace(_rewrite(path, tmp_path / "short.npz", members))


# --- chunked files (schema 2), version 1 files, validation at the door --------------------


def test_chunked_round_trip_and_rechunked_reading(tmp_path):
    tr = make_trace(1000)
    path = write_trace(tmp_path / "a.npz", tr, chunk_lanes=96)
    meta = read_meta(path)
    assert meta["schema_version"] == 2 and len(meta["chunks"]) == -(-1000 // 96)
    assert meta["chunks"][0] == [0, 96, int(tr.events.lane_offsets()[96])]
    with open_trace(path) as r:
        assert r.n_lanes == 1000 and r.n_events == len(tr.events)
        for step in (64, 200, 1000, 5000):
            parts = list(r.iter_lanes(step))
            assert [p.n_lanes for p in parts[:-1]] == [step] * (len(parts) - 1)
            for i, p in enumerate(parts):
                want = tr.events.lanes(i * step, min((i + 1) * step, 1000))
                for f in ("lane", "pc", "addr", "depth"):
                    np.testing.assert_array_equal(getattr(p, f), getattr(want, f))
    back = read_trace(path)
    np.testing.assert_array_equal(back.events.addr, tr.events.addr)


def test_chunked_file_is_readable_with_numpy_alone(tmp_path):
    tr = make_trace(300)
    path = write_trace(tmp_path / "a.npz", tr, chunk_lanes=100)
    z = np.load(path)
    meta = json.loads(bytes(z["meta"]).decode())
    lane = np.concatenate([z[f"chunk{k:06d}_lane"] for k in range(len(meta["chunks"]))])
    np.testing.assert_array_equal(lane, tr.events.lane)


def test_version_1_files_are_still_read(tmp_path):
    tr = make_trace()
    meta = dict(tr.meta, format="simt-raycast-trace", schema_version=1, n_lanes=tr.n_lanes,
                n_events=len(tr.events), program=PROGRAM.to_dict(), extras={})
    members = {"meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
    for f in ("lane", "pc", "addr", "depth"):
        members[f"ev_{f}"] = getattr(tr.events, f)
    np.savez(tmp_path / "v1.npz", **members)
    back = read_trace(tmp_path / "v1.npz")
    np.testing.assert_array_equal(back.events.addr, tr.events.addr)


def test_writer_streams_chunks_and_leaves_nothing_without_finish(tmp_path):
    tr = make_trace(256)
    with TraceWriter(tmp_path / "s.npz", PROGRAM) as w:
        w.append(tr.events.lanes(0, 128))
        w.append(tr.events.lanes(128, 256))
        w.finish({"scene": {"name": "x"}}, {})
    np.testing.assert_array_equal(read_trace(tmp_path / "s.npz").events.lane, tr.events.lane)
    with pytest.raises(ValueError, match="without finish"):
        with TraceWriter(tmp_path / "t.npz", PROGRAM) as w:
            w.append(tr.events.lanes(0, 128))
    assert sorted(os.listdir(tmp_path)) == ["s.npz"]


GLOBAL_MAP = {"nodes": {"base": 65536, "size": 4096}, "hits": {"base": 131072, "size": 1024}}
LDS_PROGRAM = Program("l", instrs((0, "LOAD", Kind.LOAD, Space.GLOBAL, 16), (1, "PUSH", Kind.STORE, Space.LDS, 4)),
                      Seq(Op(0), Loop(Op(1))), lds_bytes_per_wave=256)


def _ev(pc, addr, depth=None):
    n = len(pc)
    return Events(lane=np.arange(n, dtype=np.uint32), pc=np.array(pc, np.uint16), addr=np.array(addr, np.uint64),
                  depth=np.array(depth if depth is not None else [0] * n, np.uint8), n_lanes=n)


def test_validation_names_the_event_and_the_reason():
    ok = _ev([0, 0, 1], [65536, 131072 + 1008, 252])
    validate_events(ok, LDS_PROGRAM, address_map=GLOBAL_MAP, max_depth=3)
    with pytest.raises(TraceFormatError, match=r"event 1 \(lane 1, LOAD\): address 0xfffffffffffffff0 \+ 16 B "
                                               r"lies outside every buffer of the address map \(nodes 0x10000"):
        validate_events(_ev([0, 0], [65536, 2**64 - 16]), LDS_PROGRAM, address_map=GLOBAL_MAP)
    with pytest.raises(TraceFormatError, match="event 0 .*straddl|event 0 .*outside every buffer"):
        validate_events(_ev([0], [65536 + 4090]), LDS_PROGRAM, address_map=GLOBAL_MAP)  # runs past the end
    with pytest.raises(TraceFormatError, match=r"event 2 \(lane 2, PUSH\): LDS offset 0x10000000000 \+ 4 B lies "
                                               r"outside the program's 256-byte LDS allocation"):
        validate_events(_ev([0, 1, 1], [65536, 0, 2**40]), LDS_PROGRAM, address_map=GLOBAL_MAP)
    with pytest.raises(TraceFormatError, match="depth 255 exceeds the BVH's maximum depth 3"):
        validate_events(_ev([0, 0], [65536, 65536], [1, 255]), LDS_PROGRAM, max_depth=3)
    with pytest.raises(TraceFormatError, match="pc 7 is not declared"):
        validate_events(_ev([0, 7], [65536, 0]), LDS_PROGRAM)


def test_bad_files_are_refused_at_the_door(tmp_path):
    tr = make_trace(200)
    tr = Trace(program=tr.program, events=tr.events, meta={"address_map": {"all": {"base": 0, "size": 1 << 40}},
                                                           "bvh": {"max_depth": 29}})
    path = write_trace(tmp_path / "a.npz", tr, chunk_lanes=64)
    read_trace(path)
    m = _members(path)
    m["chunk000001_addr"] = m["chunk000001_addr"].copy()
    m["chunk000001_addr"][3] = 2**64 - 64
    first = int(read_meta(path)["chunks"][0][2])
    with pytest.raises(TraceFormatError, match=f"event {first + 3} .*outside every buffer"):
        read_trace(_rewrite(path, tmp_path / "addr.npz", m))
    m = _members(path)
    m["chunk000000_depth"] = m["chunk000000_depth"].copy()
    m["chunk000000_depth"][0] = 255
    with pytest.raises(TraceFormatError, match="event 0 .*depth 255 exceeds"):
        read_trace(_rewrite(path, tmp_path / "depth.npz", m))
    m = _members(path)
    m["chunk000000_lane"] = m["chunk000000_lane"].copy()
    m["chunk000000_lane"][-1] = 150
    with pytest.raises(TraceFormatError, match="lane 150, outside its chunk's lanes 0:64"):
        read_trace(_rewrite(path, tmp_path / "lane.npz", m))
    with pytest.raises(TraceFormatError, match="n_lanes 1,099,511,627,776 is outside"):
        open_trace(_rewrite(path, tmp_path / "huge.npz", n_lanes=2**40))
    with pytest.raises(TraceFormatError, match="chunks cover 200 lanes"):
        open_trace(_rewrite(path, tmp_path / "lanes.npz", n_lanes=300))
    chunks = read_meta(path)["chunks"]
    chunks[1][0] += 1
    with pytest.raises(TraceFormatError, match="chunk 1 covers lanes 65:128"):
        open_trace(_rewrite(path, tmp_path / "gap.npz", chunks=chunks))


# --- atomic writes -------------------------------------------------------------------------


def test_written_files_respect_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        with atomic_write(tmp_path / "f.bin") as f:
            f.write(b"x")
    finally:
        os.umask(old)
    assert (tmp_path / "f.bin").stat().st_mode & 0o777 == 0o640


def test_stale_temporaries_are_removed_at_the_next_write(tmp_path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = tmp_path / f".out.npz.{dead}.abc123.tmp"
    stale.write_bytes(b"x" * 1000)
    alive = tmp_path / f".out.npz.{os.getppid()}.def456.tmp"  # a live writer's: kept
    alive.write_bytes(b"y")
    other = tmp_path / f".other.npz.{dead}.abc123.tmp"  # another target's: kept
    other.write_bytes(b"z")
    write_trace(tmp_path / "out.npz", make_trace())
    assert not stale.exists() and alive.exists() and other.exists()
    assert remove_stale_temporaries(tmp_path / "out.npz") == []


def test_sigterm_during_a_write_removes_the_temporary(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    code = ("import sys, time; from cachemodel.atomicio import atomic_write\n"
            "with atomic_write(sys.argv[1]) as f:\n"
            "    f.write(b'x' * 100000); f.flush(); print('writing', flush=True); time.sleep(30)\n")
    env = dict(os.environ, PYTHONPATH=os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "big.bin")], stdout=subprocess.PIPE,
                         text=True, env=env)
    assert p.stdout.readline().strip() == "writing"
    assert any(n.endswith(".tmp") for n in os.listdir(tmp_path))
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=20) == -signal.SIGTERM
    time.sleep(0.1)
    assert os.listdir(tmp_path) == []
