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
    from simt_raycast.traverse import VARIANTS

    assert len(runs) == 2 * len(VARIANTS) and all(r["embree"]["miss_vs_hit"] == 0 for r in runs)


@pytest.mark.parametrize("argv, message", [
    (["trace-dump", "--scene", "no-such-scene", "--out", "x.npz"], "no-such-scene"),
    (["trace-dump", "--variant", "nope", "--out", "x.npz"], "unknown traversal variant"),
    (["run", "--rays", "primary,sideways"], "unknown ray type 'sideways'"),
    (["simulate", "missing.npz"], "no such trace file"),
    (["simulate", "--hw", "gtx-9000", "missing.npz"], "gtx-9000"),
    (["run", "--scene", "interior", "--resolution", "16x16", "--stack-entries", "1"], "overflowed the 1-entry"),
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
    assert main(["calibrate", "--scene", "bumpy", "--resolution", "32x32", "--measured", "20",
                 "--out", str(out), "--no-progress"]) == 0
    cal = load_calibration(out)
    assert cal.measured_mrays_per_s == 20 and "bumpy" in cal.fitted_on and cal.latency_scale > 0
    # the fitted constant reproduces the measurement on the same run
    scene = sr.load_scene("bumpy")
    rays = sr.make_rays(scene, "primary", 32, 32)
    res = sr.run("stack-lds", sr.build_accel(scene), rays)
    assert simulate(res.program, res.events, calibration=cal).timing.mrays_per_s == pytest.approx(20, rel=1e-6)


def test_shipped_calibration_has_provenance():
    from cachemodel.timing import load_calibration

    cal = load_calibration()
    assert cal.measured_mrays_per_s == 53.8
    assert "Fury X" in cal.source and "sponza" in cal.fitted_on
