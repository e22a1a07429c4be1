"""The cell cache of run, table and sweep: keys, records, resume after an interruption, reuse, and Dask."""

import json

import pytest

from simt_raycast.cellcache import CellCache, cell_key, check_full, lookup, run_records, spec_ident
from simt_raycast.cli import main
from simt_raycast.experiment import plan_cells
from simt_raycast.table import measure

VARIANTS = ["stack-lds", "stream-ray-copy"]
KINDS = ("primary", "ao")
RES = (32, 24)


@pytest.fixture(scope="module")
def fresh():
    """The table computed with no cache at all."""
    return measure(["bumpy"], variants=VARIANTS, kinds=KINDS, resolution=RES, workers=1)


def test_an_interrupted_table_resumes_with_only_the_rest(tmp_path, fresh):
    seen = []

    def stop_after_two(_i, _rec, cached):
        seen.append(cached)
        if len(seen) == 2:
            raise KeyboardInterrupt

    specs = [c for c in plan_cells("bumpy", variants=VARIANTS, kinds=KINDS, resolution=RES, keep_per_ray=False).cells]
    cache = CellCache(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        run_records(specs, cache=cache, workers=1, on_record=stop_after_two)
    assert len(list(cache.cells.glob("*.json"))) == 2  # each record is written as its cell finishes
    todo = []
    again = measure(["bumpy"], variants=VARIANTS, kinds=KINDS, resolution=RES, workers=1, cache=tmp_path,
                    on_todo=todo.append)
    assert todo == [2] and again.format("json") == fresh.format("json")
    todo.clear()
    repeated = measure(["bumpy"], variants=VARIANTS, kinds=KINDS, resolution=RES, workers=1, cache=tmp_path,
                       on_todo=todo.append)
    assert todo == [0] and repeated.format("json") == fresh.format("json")


def test_a_damaged_record_is_computed_again_and_said_once(tmp_path, fresh):
    measure(["bumpy"], variants=VARIANTS, kinds=KINDS, resolution=RES, workers=1, cache=tmp_path)
    victim = sorted((tmp_path / "cells").glob("*.json"))[0]
    rec = json.loads(victim.read_text())
    del rec["cell"]  # as a sweep of an older build wrote it: metrics only
    victim.write_text(json.dumps(rec))
    lines, todo = [], []
    again = measure(["bumpy"], variants=VARIANTS, kinds=KINDS, resolution=RES, workers=1, cache=tmp_path,
                    log=lines.append, on_todo=todo.append)
    assert todo == [1] and again.format("json") == fresh.format("json")
    assert len(lines) == 1 and "not a valid result (no cell" in lines[0]
    assert check_full(json.loads(victim.read_text())) is None


def test_a_cell_has_the_key_of_the_sweep_cell_of_the_same_inputs(tmp_path):
    from simt_raycast.sweep import parse_sweep
    from simt_raycast.variants import VARIANTS

    v = VARIANTS["stack-lds"]
    default = v.family.resolved(v, v.make_params({}))["stack_entries"]
    other = 2 * default
    spec = parse_sweep('scenes = ["bumpy"]\nvariants = ["stack-lds"]\nrays = ["ao"]\nresolution = "32x24"\n'
                       f'[kernel]\nstack_entries = [{default}, {other}]\n')
    sweep_keys = [c.key for c in spec.cells()]
    ours = [cell_key(spec_ident(c)) for e in (default, other)
            for c in plan_cells("bumpy", variants=["stack-lds"], kinds=("ao",), resolution=RES, keep_per_ray=False,
                                stack_entries=e).cells]
    assert ours == sweep_keys and len(set(ours)) == 2
    # the default given or left out is the same cell; another seed is another
    (left_out,) = plan_cells("bumpy", variants=["stack-lds"], kinds=("ao",), resolution=RES).cells
    (seeded,) = plan_cells("bumpy", variants=["stack-lds"], kinds=("ao",), resolution=RES, seed=3).cells
    assert cell_key(spec_ident(left_out)) == ours[0] != cell_key(spec_ident(seeded))


def test_a_sweeps_results_serve_a_table_and_a_tables_a_sweep(tmp_path, fresh):
    from simt_raycast.sweep import parse_sweep, run_sweep

    spec = parse_sweep('scenes = ["bumpy"]\nvariants = ["stack-lds", "stream-ray-copy"]\nrays = ["primary", "ao"]\n'
                       'resolution = "32x24"\n')
    summary = run_sweep(spec, tmp_path, in_process=True)
    assert summary.computed == 4
    todo = []
    t = measure(["bumpy"], variants=VARIANTS, kinds=KINDS, resolution=RES, cache=tmp_path, on_todo=todo.append)
    assert todo == [0] and t.format("json") == fresh.format("json")
    again = run_sweep(spec, tmp_path, in_process=True)
    assert again.cached == 4 and again.computed == 0


def test_run_and_table_commands_read_back_what_they_wrote(tmp_path, capsys):
    argv = ["--variants", ",".join(VARIANTS), "--rays", ",".join(KINDS), "--resolution", "32x24", "--no-progress",
            "--cache", str(tmp_path), "--workers", "1"]
    assert main(["table"] + argv) == 0
    first = capsys.readouterr().out
    assert len(list((tmp_path / "cells").glob("*.json"))) == 4
    assert main(["run", "--json", str(tmp_path / "a.json")] + argv) == 0  # the table's cells: nothing to compute
    run_out = capsys.readouterr().out
    assert main(["run", "--json", str(tmp_path / "b.json"), "--no-cache"] + argv[:-4] + ["--workers", "1"]) == 0
    assert capsys.readouterr().out.replace("b.json", "a.json") == run_out
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text()
    assert main(["table"] + argv) == 0
    assert capsys.readouterr().out == first


def test_the_table_on_a_dask_cluster_is_the_local_table(tmp_path, fresh):
    import logging

    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster:
        lines = []
        t = measure(["bumpy"], variants=VARIANTS, kinds=KINDS, resolution=RES, scheduler=cluster.scheduler_address,
                    cache=tmp_path, log=lines.append)
    assert t.format("json") == fresh.format("json")
    assert any(line.startswith("dask dashboard:") for line in lines)
    specs = plan_cells("bumpy", variants=VARIANTS, kinds=KINDS, resolution=RES, keep_per_ray=False).cells
    found, todo = lookup(specs, CellCache(tmp_path))
    assert todo == [] and {r["worker"] for r in found}


def test_an_unreachable_scheduler_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT", "2s")  # a closed port: no need to wait 30 s
    import dask

    dask.config.refresh()
    code = main(["table", "--variants", "stack-lds", "--rays", "primary", "--resolution", "8x8", "--no-progress",
                 "--cache", str(tmp_path), "--scheduler", "tcp://127.0.0.1:9"])
    monkeypatch.delenv("DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT")
    dask.config.refresh()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "cannot connect to a Dask scheduler" in err[0]


def test_a_cache_folder_that_is_a_file_is_refused_before_any_work(tmp_path, capsys):
    f = tmp_path / "plain"
    f.write_text("")
    code = main(["table", "--variants", "stack-lds", "--rays", "primary", "--resolution", "8x8", "--no-progress",
                 "--cache", str(f)])
    assert code == 2 and "exists and is not a folder" in capsys.readouterr().err


def test_run_on_a_local_cluster_of_two_workers_writes_the_serial_json(tmp_path, capsys):
    # the run command through --scheduler local: Dask worker processes, each cell a task; its --json (every
    # run's SimulationResult.to_dict() and statistics) must be the serial run's byte for byte
    argv = ["--variants", ",".join(VARIANTS), "--rays", ",".join(KINDS), "--resolution", "32x24", "--no-progress"]
    assert main(["run", "--json", str(tmp_path / "serial.json"), "--no-cache", "--workers", "1"] + argv) == 0
    serial = capsys.readouterr().out
    cache = tmp_path / "cache"
    assert main(["run", "--json", str(tmp_path / "dask.json"), "--cache", str(cache), "--scheduler", "local",
                 "--workers", "2"] + argv) == 0
    assert capsys.readouterr().out.replace("dask.json", "serial.json") == serial
    assert (tmp_path / "dask.json").read_text() == (tmp_path / "serial.json").read_text()
    records = [json.loads(p.read_text()) for p in (cache / "cells").glob("*.json")]
    assert len(records) == 4  # every cell kept, so the same command again computes nothing
