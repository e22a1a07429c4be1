"""The table on a Dask LocalCluster of one worker against two, through ``--scheduler``.

Usage::

    python bench/bench_dask_table.py [--scene sponza] [--resolution 256x192] [--rays primary,bounce1]
                                     [--variants all] [--workers 1,2]

For each worker count a LocalCluster of that many single-threaded worker
processes is started here, and ``simt-raycast table ... --scheduler ADDRESS
--cache FRESH_FOLDER --no-progress`` runs against it as a separate command
(wall time of the command; the cluster's start is not counted). The tables
printed must be identical (the script exits 1 otherwise). From the cells'
records (their ``elapsed_s``, each cell's time on its worker) it prints what
bounds the time on N machines: cells are the unit of work, so a table can
take no less than its longest cell, nor less than the sum of its cells over N.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchargs import table_parser


def run_table(address: str, cache: Path, args) -> tuple:
    cmd = [sys.executable, "-m", "simt_raycast.cli", "table", "--scenes", args.scene, "--variants", args.variants,
           "--rays", args.rays, "--resolution", args.resolution, "--scheduler", address, "--cache", str(cache),
           "--no-progress"]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode:
        sys.exit(f"table failed ({out.returncode}): {out.stderr.strip()}")
    return out.stdout, wall


def cell_seconds(cache: Path) -> list:
    return sorted((json.loads(p.read_text())["elapsed_s"] for p in (cache / "cells").glob("*.json")), reverse=True)


def main(argv=None) -> int:
    from distributed import LocalCluster

    ap = table_parser(__doc__, resolution="256x192", rays="primary,bounce1")
    ap.add_argument("--workers", default="1,2", help="comma-separated LocalCluster sizes")
    args = ap.parse_args(argv)
    counts = [int(x) for x in args.workers.split(",")]
    outs, rows = {}, []
    for n in counts:
        with tempfile.TemporaryDirectory() as tmp, LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                silence_logs=logging.ERROR) as cluster:
            text, wall = run_table(cluster.scheduler_address, Path(tmp), args)
            cells = cell_seconds(Path(tmp))
        outs[n] = text
        rows.append((n, wall, sum(cells), cells[0] if cells else 0.0, len(cells)))
        print(f"{n} worker{'s' if n > 1 else ''}: {wall:.1f} s wall", file=sys.stderr, flush=True)
    print(f"{args.scene} {args.resolution}, rays {args.rays}, variants {args.variants}; a LocalCluster of "
          f"single-threaded worker processes on {os.cpu_count()} cores\n")
    print("| workers | cells | table wall s | sum of cells s | longest cell s | speedup | bound on N machines s |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    base = rows[0][1]
    for n, wall, total, longest, k in rows:
        print(f"| {n} | {k} | {wall:.1f} | {total:.1f} | {longest:.1f} | {base / wall:.2f} | "
              f"{max(longest, total / n):.1f} |")
    same = len({outs[n] for n in counts}) == 1
    print("\ntables identical across worker counts" if same else "\nTABLES DIFFER")
    if rows:
        n, _, total, longest, _ = rows[-1]
        print(f"cells are the unit: on N machines the table takes at least max(longest cell, sum / N) = "
              f"max({longest:.1f}, {total:.1f} / N) s; beyond N = {total / longest:.1f} machines the longest cell "
              "alone bounds it")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
