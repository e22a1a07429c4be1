"""compare(): streaming gives the numbers of whole runs, per-ray results are kept, memory stays bounded."""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import simt_raycast as sr
from cachemodel.host import machine_memory_bytes
from cachemodel.simulate import simulate
from simt_raycast.experiment import (DEFAULT_KINDS, REAL_SCENE_RESOLUTION, compare, default_resolution,
                                     dispatch_fill, memory_estimate)
from simt_raycast.rays import DEFAULT_ORDER, DEFAULT_RESOLUTION
from simt_raycast.variants import run


def test_streamed_runs_equal_whole_runs():
    # slices of one dispatch round (chunk_lanes=1): the most slices the simulator allows
    cmp = compare("bumpy", variants=["stack-lds", "stack-scratch"], kinds=("primary", "bounce1"),
                  resolution=(96, 64), chunk_lanes=1)
    scene = sr.load_scene("bumpy")
    for r in cmp.runs:
        rays = sr.make_rays(scene, r.kind, 96, 64, order=DEFAULT_ORDER)
        whole = run(r.variant, cmp.accel, rays)
        sim = simulate(whole.program, whole.events)
        assert json.dumps(sim.to_dict(), sort_keys=True) == json.dumps(r.sim.to_dict(), sort_keys=True)
        t = r.traversal
        assert t.events is None and t.n_events == whole.n_events
        for f in ("status", "nodes", "tris", "max_stack"):
            np.testing.assert_array_equal(getattr(t, f), getattr(whole, f))
        np.testing.assert_array_equal(t.hits.tri, whole.hits.tri)
        assert r.check.n == len(rays) and r.check.ok


def test_keep_per_ray_false_keeps_only_statistics():
    cmp = compare("bumpy", variants=["stack-lds"], kinds=("primary",), resolution=(32, 32), keep_per_ray=False)
    assert cmp.runs[0].traversal is None and cmp.runs[0].sim.n_lanes == 1024
    assert cmp.rows()[0]["embree_unexplained"] == 0


def test_compare_defaults_are_the_command_lines():
    import inspect

    from simt_raycast.cli import build_parser

    from simt_raycast.cli import _scene_resolution

    sig = inspect.signature(compare)
    args = build_parser().parse_args(["run"])
    # the resolution is the scene's: a built-in scene's quick one, a real scene's that fills the GPU model
    assert sig.parameters["resolution"].default is None is args.resolution
    assert _scene_resolution(args, "bumpy") == default_resolution("bumpy") == DEFAULT_RESOLUTION
    assert _scene_resolution(args, "sponza") == default_resolution("sponza") == REAL_SCENE_RESOLUTION == (512, 384)
    assert default_resolution("some/mesh.ply") == REAL_SCENE_RESOLUTION
    assert sig.parameters["order"].default == DEFAULT_ORDER == args.order
    assert sig.parameters["kinds"].default == DEFAULT_KINDS == tuple(args.rays.split(","))
    assert sig.parameters["chunk_lanes"].default == args.chunk_lanes
    dump = build_parser().parse_args(["trace-dump", "--out", "x.npz"])
    assert (dump.resolution, dump.order) == (DEFAULT_RESOLUTION, args.order)


def test_an_underfilled_dispatch_is_named():
    cmp = compare("bumpy", variants=["stack-lds", "stackless"], kinds=("primary",), resolution=(64, 48))
    fills = [dispatch_fill(r.sim) for r in cmp.runs]
    # 64 x 48 rays are 48 waves, for 64 CUs x 16 waves a CU
    assert [(f["waves"], f["resident_wave_slots"], f["underfilled"]) for f in fills] == [(48, 1024, True)] * 2
    line = cmp.underfill_warning()
    assert line.startswith("2 of 2 dispatches underfill the fury-x model, below 2 waves a resident wave slot")
    assert "48 waves for 1,024 slots" in line and "\n" not in line
    data = cmp.to_dict()
    assert data["warnings"] == [line] and data["runs"][0]["dispatch"]["waves_per_slot"] == 48 / 1024
    # 2 waves a slot and more fill it: 2,048 waves for the same 1,024 slots
    full = dispatch_fill(dataclasses.replace(cmp.runs[0].sim, n_lanes=2048 * 64))
    assert not full["underfilled"] and full["waves_per_slot"] == 2


def test_a_request_beyond_the_machine_is_refused_with_the_figure():
    need = memory_estimate(256 * 192, DEFAULT_KINDS, ao_samples=10**6)
    assert need > machine_memory_bytes()
    with pytest.raises(ValueError, match=r"would need about [\d.]+ GiB, more than this machine's [\d.]+ GiB"):
        compare("bumpy", resolution=(256, 192), ao_samples=10**6)


_PEAK = """
import resource, sys
from simt_raycast.experiment import compare
w, h = int(sys.argv[1]), int(sys.argv[2])
compare("bumpy", variants=["stack-lds"], kinds=("primary", "bounce1"), resolution=(w, h), chunk_lanes=16384,
        keep_per_ray=False)
# VmHWM is this program's own peak; ru_maxrss can carry the parent's across a vfork + exec
try:
    hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
    print(int(hwm.split()[1]) * 1024)
except OSError:
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
"""


def _peak(w, h) -> int:
    env = dict(os.environ, PYTHONPATH=os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", _PEAK, str(w), str(h)], capture_output=True, text=True, env=env,
                         timeout=300, check=True)
    return int(out.stdout.split()[-1])


def test_peak_memory_is_bounded_by_the_slice_not_the_rays():
    # 4x the rays, both many slices: a run holding its whole trace grew by about
    # 1,000 B a ray here (measured: 268 -> 416 MiB); a streamed one grows by its
    # per-ray state and generation temporaries only (226 -> 256 MiB, ~200 B a ray)
    _peak(64, 64)  # a warm-up that fills Warp's kernel cache: compiling in a measured run would add to its peak
    small, large = _peak(256, 192), _peak(512, 384)
    extra_rays = 512 * 384 - 256 * 192
    assert large - small < 400 * extra_rays, (small >> 20, large >> 20)
    assert large <= memory_estimate(512 * 384, ("primary", "bounce1"), keep_per_ray=False, slice_lanes=16384)


def test_a_streamed_dump_writes_the_file_of_a_whole_run(tmp_path):
    from simt_raycast.tracefile import dump_trace, load_trace, save_trace

    scene = sr.load_scene("bumpy")
    accel = sr.build_accel(scene)
    rays = sr.make_rays(scene, "bounce1", 48, 32, order=DEFAULT_ORDER)
    whole = run("stack-scratch", accel, rays)
    a = save_trace(tmp_path / "a.npz", whole, accel, rays)
    from simt_raycast.reference import reference_for

    ref = reference_for(scene).intersect(rays)
    d = dump_trace(tmp_path / "b.npz", "stack-scratch", accel, rays, chunk_lanes=65536, reference=ref)
    assert a.read_bytes() == d.path.read_bytes()
    assert d.traversal.n_events == whole.n_events and d.check.ok and d.check.n == len(rays)
    small = dump_trace(tmp_path / "c.npz", "stack-scratch", accel, rays, chunk_lanes=100)
    lt = load_trace(small.path)
    np.testing.assert_array_equal(lt.trace.events.addr, whole.events.addr)
    assert len(lt.meta["chunks"]) == -(-len(rays) // 128)


def test_machine_memory_bytes_closes_what_it_reads():
    import gc
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        assert machine_memory_bytes() > 0
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)], [str(w.message) for w in caught]


def test_run_warns_of_an_underfilled_dispatch_in_one_line_and_in_json(tmp_path, capsys):
    from simt_raycast.cli import main

    js = tmp_path / "r.json"
    assert main(["run", "--scene", "bumpy", "--resolution", "32x24", "--variants", "stack-lds,stackless", "--rays",
                 "primary", "--json", str(js), "--no-progress"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err == [f"simt-raycast: warning: 2 of 2 dispatches underfill the fury-x model, below 2 waves a resident "
                   f"wave slot (fewest: stack-lds primary, 12 waves for 1,024 slots): their rates are those of a "
                   f"partly idle GPU; use a higher --resolution"]
    data = json.loads(js.read_text())
    assert data["warnings"] == [err[0].removeprefix("simt-raycast: warning: ")]
    assert data["runs"][0]["dispatch"] == {"waves": 12, "resident_wave_slots": 1024, "waves_per_slot": 12 / 1024,
                                           "underfilled": True}


def test_simulate_warns_of_an_underfilled_trace(tmp_path, capsys):
    from simt_raycast.cli import main

    tr, js = tmp_path / "t.npz", tmp_path / "s.json"
    assert main(["trace-dump", "--scene", "bumpy", "--resolution", "32x24", "--out", str(tr), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["simulate", str(tr), "--json", str(js), "--no-progress"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("simt-raycast: warning: 1 of 1 dispatches underfill")
    assert json.loads(js.read_text())["dispatch"]["waves"] == 12
