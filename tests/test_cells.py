"""Cells on worker processes: the serial run's numbers bit for bit, in its order; errors, deaths and Ctrl-C."""

import dataclasses
import hashlib
import json
import os
import pickle
import signal
import subprocess
import sys
import time

import pytest

from simt_raycast.cells import CellPool, WorkerDied, cell_memory, plan_workers, run_cells
from simt_raycast.experiment import compare, plan_cells
from simt_raycast.table import measure
from simt_raycast.variants import VARIANTS, StackOverflowError, register_variant, unregister_variant

# one single-ray and one cooperative variant on two ray types: four cells, two ray sets
VARIANT_PAIR = ["stack-lds", "stream-ray-copy"]
KINDS = ("primary", "bounce1")
RES = (48, 32)


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=repr).encode()).hexdigest()


def _digests(cmp) -> list:
    return [(r.kind, r.variant, _digest(r.sim.to_dict()), _digest(r.stats), _digest(r.check.summary()))
            for r in cmp.runs]


@pytest.fixture(scope="module")
def serial():
    return compare("bumpy", variants=VARIANT_PAIR, kinds=KINDS, resolution=RES, workers=1)


def test_two_workers_give_the_serial_numbers_bit_for_bit_in_its_order(serial):
    ticks, sets = [], []
    par = compare("bumpy", variants=VARIANT_PAIR, kinds=KINDS, resolution=RES, workers=2, progress=ticks.append,
                  on_ray_set=lambda kind, n: sets.append((kind, n)))
    assert [(r.kind, r.variant) for r in par.runs] == [(k, v) for k in KINDS for v in VARIANT_PAIR]
    assert _digests(par) == _digests(serial)
    for a, b in zip(par.runs, serial.runs):  # the per-ray results come back too
        assert (a.traversal.hits.tri == b.traversal.hits.tri).all() and (a.traversal.nodes == b.traversal.nodes).all()
    # progress counts every ray of every run, across both workers; each ray set is announced once
    assert sum(ticks) == sum(r.sim.n_lanes for r in serial.runs)
    assert sorted(sets) == sorted({(r.kind, r.sim.n_lanes) for r in serial.runs})


def test_the_table_on_two_workers_is_the_serial_table():
    kw = dict(variants=VARIANT_PAIR, kinds=("primary", "ao"), resolution=(32, 24))
    runs = []
    one = measure(["bumpy"], workers=1, **kw)
    two = measure(["bumpy"], workers=2, progress=runs.append, **kw)
    assert two.format("json") == one.format("json") and two.text() == one.text()
    assert len(runs) == 4


def test_an_error_in_a_worker_is_raised_as_it_was_raised():
    with pytest.raises(StackOverflowError, match="stack"):
        compare("bumpy", variants=["stack-lds"], kinds=KINDS, resolution=(32, 24), stack_entries=2, workers=2)


def test_a_worker_that_dies_is_named_with_its_cell():
    plan = plan_cells("bumpy", variants=["stack-lds"], kinds=KINDS, resolution=(16, 16))
    with CellPool(2) as pool:
        victim = pool.workers[0].proc
        victim.kill()
        victim.wait()
        with pytest.raises(WorkerDied, match=r"a worker process ended .*killed by signal 9"):
            pool.map(plan.cells)
        assert pool.workers == []  # the pool stopped the other worker too


def test_a_variant_registered_at_run_time_runs_on_the_workers(serial):
    v = register_variant(dataclasses.replace(VARIANTS["stack-lds"], name="test-cells-lds", aliases=()))
    try:
        par = compare("bumpy", variants=[v.name, "stack-lds"], kinds=("primary",), resolution=RES, workers=2)
    finally:
        unregister_variant(v.name)
    a, b = par.runs
    da, db = a.sim.to_dict(), b.sim.to_dict()
    assert a.variant == da.pop("variant") == "test-cells-lds" and db.pop("variant") == "stack-lds"
    assert _digest(da) == _digest(db)


def test_workers_are_as_many_as_memory_holds():
    from simt_raycast.cells import IDLE_WORKER_BYTES, PARENT_BYTES

    cells = plan_cells("bumpy", variants=VARIANT_PAIR, kinds=KINDS, resolution=RES).cells
    least = min(cell_memory(c) for c in cells)
    assert all(c.memory == cell_memory(c) > 0 for c in cells)
    assert plan_workers(cells, memory=PARENT_BYTES + least) == 1
    assert plan_workers(cells, memory=PARENT_BYTES + least + IDLE_WORKER_BYTES) == 2
    assert plan_workers(cells, 1) == 1 and plan_workers(cells[:1], 2) == 1
    with pytest.raises(ValueError, match=r"3 workers would need about [\d.]+ GiB .* use --workers 1 or fewer"):
        plan_workers(cells, 3, memory=PARENT_BYTES + least)
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        plan_workers(cells, 0)


def test_cells_that_do_not_fit_together_run_one_after_the_other():
    from simt_raycast.cells import PARENT_BYTES

    plan = plan_cells("bumpy", variants=VARIANT_PAIR, kinds=KINDS, resolution=(16, 16), keep_per_ray=False)
    big = [dataclasses.replace(c, memory=1 << 30) for c in plan.cells]  # 1 GiB each, as far as the pool knows
    timings = {}
    with CellPool(2) as pool:
        pool.map(big, timings=timings, memory=PARENT_BYTES + (3 << 29))  # room for one and a half of them
    spans = sorted((t[2], t[3]) for t in timings.values())
    assert len(spans) == 4 and all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))


def test_run_cells_serially_reuses_each_ray_set():
    plan = plan_cells("bumpy", variants=VARIANT_PAIR, kinds=KINDS, resolution=(16, 16))
    made = []
    runs = run_cells(plan.cells, workers=1, on_ray_set=lambda kind, n: made.append(kind), keep=False)
    assert runs == [None] * 4 and made == list(KINDS)


def _children(pid: int) -> list:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def test_ctrl_c_stops_the_workers_and_says_so_in_one_line(tmp_path):
    cmd = [sys.executable, "-m", "simt_raycast.cli", "table", "--variants", ",".join(VARIANT_PAIR),
           "--rays", "primary,ao", "--resolution", "256x192", "--workers", "2", "--no-progress"]
    env = dict(os.environ, PYTHONPATH=os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", ""))

    def default_sigint():
        os.setsid()
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                         preexec_fn=default_sigint)
    deadline = time.monotonic() + 120
    while len(_children(p.pid)) < 2 and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    workers = _children(p.pid)
    time.sleep(1.0)
    os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
    out, err = p.communicate(timeout=60)
    assert len(workers) == 2
    assert p.returncode == 130, err
    (line,) = err.strip().splitlines()
    assert line.startswith("simt-raycast: table interrupted; the runs finished so far are kept in ")
    for w in workers:
        with pytest.raises(ProcessLookupError):
            os.kill(w, 0)


def test_every_variant_reaches_a_worker_by_pickle():
    # a worker receives its cell's variant by pickle (CellPool.map): every family must survive it whole
    for name, v in VARIANTS.items():
        w = pickle.loads(pickle.dumps(v))
        assert (w.name, w.family.name, w.family.kernel_module) == (name, v.family.name, v.family.kernel_module)
        assert getattr(w.family, "module", None) is getattr(v.family, "module", None)
