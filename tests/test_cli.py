"""The command line, called in-process: trace-dump, simulate, run, scenes, and its error messages."""

import json

import pytest

from simt_raycast.cli import main
from simt_raycast.tracefile import load_trace
from simt_raycast.reference import compare_hits, EmbreeReference
from simt_raycast.catalogue import load_scene


@pytest.fixture(scope="module")
def dumped(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "bumpy_b1.npz"
    assert main(["trace-dump", "--scene", "bumpy", "--variant", "singular_localStack", "--rays", "bounce1",
                 "--resolution", "48x32", "--out", str(out), "--no-progress"]) == 0
    return out


def test_trace_dump_writes_a_self_contained_trace(dumped, capsys):
    lt = load_trace(dumped)
    meta = lt.meta
    assert meta["variant"]["name"] == "stack-lds"
    assert meta["scene"]["name"] == "bumpy" and meta["scene"]["sha256"] == load_scene("bumpy").sha256
    assert meta["rays"]["kind"] == "bounce1" and meta["bvh"]["nodes"] == 2 * load_scene("bumpy").n_triangles - 1
    assert lt.trace.n_lanes == len(lt.rays) == len(lt.hits)
    # the file alone is enough to check every hit independently
    cmp = compare_hits(lt.hits, EmbreeReference(load_scene("bumpy")).intersect(lt.rays), lt.rays,
                       load_scene("bumpy").triangles)
    assert cmp.n_unexplained == 0


def test_trace_dump_summary(tmp_path, capsys):
    out = tmp_path / "p.npz"
    assert main(["trace-dump", "--scene", "bumpy", "--rays", "primary", "--resolution", "16x16",
                 "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    for word in ("rays", "hits", "BVH", "events", "per ray", "FETCH_NODE", "max depth", "agree"):
        assert word in text


def test_simulate_report_and_json(dumped, tmp_path, capsys):
    js = tmp_path / "stats.json"
    assert main(["simulate", str(dumped), "--json", str(js), "--no-progress"]) == 0
    text = capsys.readouterr().out
    for word in ("SIMD efficiency", "L1", "L2", "lines per request", "bank-conflict", "bound", "Mrays/s"):
        assert word in text
    data = json.loads(js.read_text())
    for key in ("simd_efficiency", "mrays_per_s", "bound"):
        assert key in data
    for level in ("l1", "l2", "scalar"):
        assert {"accesses", "hits", "misses"} <= set(data[level])
    assert data["l1"]["hits"] + data["l1"]["misses"] == data["l1"]["accesses"]
    assert 0 < data["simd_efficiency"] <= 1
    # same trace, same numbers
    js2 = tmp_path / "stats2.json"
    assert main(["simulate", str(dumped), "--json", str(js2), "--no-progress", "--chunk-lanes", "1"]) == 0
    assert json.loads(js2.read_text()) == data


def test_simulate_with_another_gpu(dumped, tmp_path, capsys):
    toml = tmp_path / "gpu.toml"
    from cachemodel.hardware import RX_480

    toml.write_text(RX_480.to_toml())
    assert main(["simulate", str(dumped), "--hw", str(toml), "--no-progress"]) == 0
    assert "rx-480" in capsys.readouterr().out


def test_run_compares_the_variants(tmp_path, capsys):
    js = tmp_path / "run.json"
    assert main(["run", "--resolution", "16x16", "--rays", "primary,ao", "--json", str(js), "--no-progress"]) == 0
    text = capsys.readouterr().out
    for v in ("stack-lds", "stack-global", "stack-scratch"):
        assert v in text
    runs = json.loads(js.read_text())["runs"]
    from simt_raycast.variants import VARIANTS

    assert len(runs) == 2 * len(VARIANTS) and all(r["embree"]["miss_vs_hit"] == 0 for r in runs)


@pytest.mark.parametrize("argv, message", [
    (["trace-dump", "--scene", "no-such-scene", "--out", "x.npz"], "no-such-scene"),
    (["trace-dump", "--variant", "nope", "--out", "x.npz"], "unknown traversal variant"),
    (["run", "--rays", "primary,sideways"], "unknown ray type 'sideways'"),
    (["simulate", "missing.npz"], "no such trace file"),
    (["simulate", "--hw", "gtx-9000", "missing.npz"], "gtx-9000"),
    (["run", "--scene", "interior", "--resolution", "16x16", "--stack-entries", "1", "--global-stack-entries", "0"],
     "overflowed the 1-entry"),
    (["run", "--scene", "interior", "--resolution", "16x16", "--stack-entries", "2", "--global-stack-entries", "2"],
     "overflowed the 2-entry LDS stack and its 2-entry global stack"),
    (["run", "--scene", "interior", "--resolution", "16x16", "--stack-entries", "1"],
     "stack_entries must be at least 2 when a full LDS stack spills"),
])
def test_user_errors_are_one_line_not_a_traceback(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_bad_resolution_is_rejected_by_the_parser(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["trace-dump", "--resolution", "wide", "--out", "x.npz"])
    assert exc.value.code == 2
    assert "resolution must look like 256x192" in capsys.readouterr().err


def test_truncated_trace_file_is_reported(dumped, tmp_path, capsys):
    cut = tmp_path / "cut.npz"
    cut.write_bytes(dumped.read_bytes()[:5000])
    assert main(["simulate", str(cut), "--no-progress"]) == 2
    assert "truncated" in capsys.readouterr().err


def test_scenes_lists_the_builtins(capsys):
    assert main(["scenes"]) == 0
    names = capsys.readouterr().out.split()
    assert "bumpy" in names and "interior" in names


def test_calibrate_fits_the_measurement(tmp_path, capsys):
    from cachemodel.timing import load_calibration
    from cachemodel.simulate import simulate
    import simt_raycast as sr

    out = tmp_path / "cal.toml"
    assert main(["calibrate", "--scene", "bumpy", "--resolution", "32x32", "--order", "scanline", "--measured", "10",
                 "--out", str(out), "--no-progress"]) == 0
    cal = load_calibration(out)
    assert cal.measured_mrays_per_s == 10 and "bumpy" in cal.fitted_on and cal.time_scale > 0 and cal.alternative_overhead_ops >= 0
    assert cal.resolution == "32x32" and cal.order == "scanline"
    # the file says where it came from, and which of its numbers are fitted and which assumed
    text = out.read_text()
    assert text.startswith("# Written by `simt-raycast calibrate`: the event timing model's one fitted constant,\n")
    assert "# ASSUMPTION, not fitted: the VALU share of that overhead" in text
    assert f"\ntime_scale = {cal.time_scale!r}\n" in text and "\noverhead_ops = 0.0\n" in text
    # the fitted constant reproduces the measurement on the same run
    scene = sr.load_scene("bumpy")
    rays = sr.make_rays(scene, "primary", 32, 32, order="scanline")
    res = sr.run("stack-lds", sr.build_accel(scene), rays)
    assert simulate(res.program, res.events, calibration=cal).timing.mrays_per_s == pytest.approx(10, rel=1e-2)
    for bad in ("nan", "inf", "0", "-1"):
        with pytest.raises(SystemExit):
            main(["calibrate", "--scene", "bumpy", "--resolution", "8x8", "--measured", bad,
                  "--out", str(out), "--no-progress"])
        assert "finite number > 0" in capsys.readouterr().err


def test_shipped_calibration_has_provenance():
    from cachemodel.timing import load_calibration

    cal = load_calibration()
    assert cal.measured_mrays_per_s == 53.8
    assert "Fury X" in cal.source and "sponza" in cal.fitted_on


# --- every user error one line, exit 2, before the work ----------------------------------


def _one_line_error(capsys, argv, *messages):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for m in messages:
        assert m in err, err
    return err


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_output_paths_are_checked_before_the_work(workdir, capsys, monkeypatch):
    (workdir / "adir").mkdir()
    (workdir / "afile").write_text("x")
    import simt_raycast.cli as cli

    def no_work(*a, **k):
        raise AssertionError("the work started before the output path was checked")

    monkeypatch.setattr("simt_raycast.catalogue.load_scene", no_work)
    monkeypatch.setattr("simt_raycast.experiment.compare", no_work)
    _one_line_error(capsys, ["trace-dump", "--out", "adir"], "--out adir: is a directory")
    _one_line_error(capsys, ["trace-dump", "--out", "afile/x.npz"], "afile is a file, not a folder")
    _one_line_error(capsys, ["run", "--json", "adir"], "--json adir: is a directory")
    _one_line_error(capsys, ["run", "--json", "afile/deeper/r.json"], "afile is a file, not a folder")
    _one_line_error(capsys, ["calibrate", "--out", "adir"], "--out adir: is a directory")
    _one_line_error(capsys, ["simulate", "missing.npz", "--json", "adir"], "--json adir: is a directory")

    # the public helper itself: the path back for a writable place, CliError naming the option otherwise
    assert cli.check_output_path(workdir / "new" / "r.json", "--json") == workdir / "new" / "r.json"
    assert not (workdir / "new").exists()  # checking creates nothing
    with pytest.raises(cli.CliError, match="--out adir: is a directory"):
        cli.check_output_path("adir", "--out")

    def read_only(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("tempfile.mkstemp", read_only)
    _one_line_error(capsys, ["trace-dump", "--out", "ro/x.npz"], "cannot write in", "Permission denied")


def test_os_and_memory_errors_at_the_boundary_are_one_line(workdir, capsys, monkeypatch):
    # errors that only the work can meet (a disk that fills, memory that runs out)
    def denied(args):
        raise PermissionError(13, "Permission denied", str(workdir / "out.npz"))

    def oom(args):
        raise MemoryError("Unable to allocate 37.5 GiB")

    monkeypatch.setattr("simt_raycast.cli.cmd_scenes", denied)
    monkeypatch.setattr("simt_raycast.cli.build_parser", _parser_running(denied))
    _one_line_error(capsys, ["scenes"], "out.npz: Permission denied")
    monkeypatch.setattr("simt_raycast.cli.build_parser", _parser_running(oom))
    _one_line_error(capsys, ["scenes"], "out of memory: Unable to allocate 37.5 GiB")


def _parser_running(func):
    import argparse

    class P:
        def parse_args(self, argv):
            return argparse.Namespace(func=func)

    return lambda: P()


def test_bad_toml_and_measured_values_are_named(workdir, capsys):
    (workdir / "cal.toml").write_text('overhead_ops = "x"\n')
    _one_line_error(capsys, ["run", "--calibration", "cal.toml"], "key 'overhead_ops' must be a number")
    (workdir / "bad.toml").write_text("overhead_ops = \n")
    _one_line_error(capsys, ["run", "--calibration", "bad.toml"], "invalid TOML")
    (workdir / "d").mkdir()
    _one_line_error(capsys, ["run", "--calibration", "d"], "is a directory")
    (workdir / "gpu.toml").write_text("name = 3\n")
    _one_line_error(capsys, ["run", "--hw", "gpu.toml"], "gpu.toml")
    for bad in ("nan", "inf", "-inf", "0", "-1", "many"):
        with pytest.raises(SystemExit) as exc:
            main(["calibrate", "--measured", bad])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "--measured" in err and len(err.strip().splitlines()) == 1


def test_bad_scenes_are_one_line(workdir, capsys):
    (workdir / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n\xff\xfe\x00garbage\x80\x81")
    _one_line_error(capsys, ["trace-dump", "--scene", "bad.ply", "--out", "x.npz"],
                    "bad.ply: not a PLY mesh, or a damaged one")
    (workdir / "meshes").mkdir()
    _one_line_error(capsys, ["trace-dump", "--scene", "meshes", "--out", "x.npz"], "is a directory, not a mesh file")


def test_a_slice_beyond_the_machine_is_refused_before_simulating(dumped, workdir, capsys, monkeypatch):
    monkeypatch.setattr("cachemodel.host.machine_memory_bytes", lambda: 1 << 20)
    _one_line_error(capsys, ["simulate", str(dumped), "--no-progress"], "would need about",
                    "use a smaller --chunk-lanes")


def test_a_request_beyond_the_machine_is_refused_before_the_work(workdir, capsys):
    _one_line_error(capsys, ["run", "--ao-samples", "1000000"], "would need about", "GiB, more than this machine")
    _one_line_error(capsys, ["trace-dump", "--rays", "ao", "--ao-samples", "1000000", "--out", "x.npz"],
                    "would need about")


def test_edited_trace_files_are_refused_naming_the_event(dumped, workdir, capsys):
    import numpy as np

    with np.load(dumped) as z:
        members = {k: z[k] for k in z.files}
    meta = json.loads(bytes(members["meta"]).decode())

    def save(name, m, meta_):
        m = dict(m)
        m["meta"] = np.frombuffer(json.dumps(meta_).encode(), np.uint8)
        np.savez(workdir / name, **m)
        return str(workdir / name)

    m = dict(members)
    m["chunk000000_addr"] = m["chunk000000_addr"].copy()
    m["chunk000000_addr"][5] = 2**64 - 64
    _one_line_error(capsys, ["simulate", save("addr.npz", m, meta), "--no-progress"],
                    "event 5 (lane", "outside every buffer of the address map")
    m = dict(members)
    m["chunk000000_addr"] = m["chunk000000_addr"].copy()
    m["chunk000000_addr"][5] += 10**9
    _one_line_error(capsys, ["simulate", save("addr2.npz", m, meta), "--no-progress"], "event 5 (lane")
    m = dict(members)
    m["chunk000000_depth"] = m["chunk000000_depth"].copy()
    m["chunk000000_depth"][2] = 255
    _one_line_error(capsys, ["simulate", save("depth.npz", m, meta), "--no-progress"],
                    "event 2", "depth 255 exceeds the BVH's maximum depth")
    edited = json.loads(json.dumps(meta))
    for ins in edited["program"]["instrs"]:
        if ins["name"] == "FETCH_NODE":
            ins["size"] = 32
    _one_line_error(capsys, ["simulate", save("prog.npz", members, edited), "--no-progress"],
                    "instruction FETCH_NODE has size 32 in the file, but stack-lds declares 64")
    huge = dict(meta, n_lanes=2**40)
    _one_line_error(capsys, ["simulate", save("huge.npz", members, huge), "--no-progress"],
                    "n_lanes 1,099,511,627,776 is outside")


def test_help_shows_defaults_as_typed(capsys):
    for cmd in ("run", "trace-dump", "simulate", "calibrate"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "(default: None)" not in text and "(default: False)" not in text
        assert "(default: (" not in text
        if cmd in ("run", "trace-dump"):
            assert "(default: tile8)" in text and "seed of AO and bounce sampling (default: 0)" in text
        if cmd == "trace-dump":
            assert "(default: 256x192)" in text
        if cmd == "run":  # a real scene's default fills the GPU model, a built-in one stays quick
            assert "(default: 512x384 for a catalogued or file scene, 3 waves a wave slot of the 64-CU model; " \
                "256x192 for a built-in one)" in text
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    assert "the shipped fit)" in capsys.readouterr().out


def test_trace_dump_streams_into_chunks(workdir, capsys):
    from cachemodel.trace import read_meta

    out = workdir / "t.npz"
    assert main(["trace-dump", "--resolution", "32x24", "--chunk-lanes", "200", "--out", str(out),
                 "--no-progress"]) == 0
    meta = read_meta(out)
    assert [c[1] - c[0] for c in meta["chunks"]] == [256, 256, 256]  # 200 rounded up to whole waves
    lt = load_trace(out)
    assert lt.trace.n_lanes == 768 and "agree" in capsys.readouterr().out
