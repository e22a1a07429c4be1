"""The done-when measurement of issue 16: the whole Sponza table, parallel against serial, in one command.

Usage (on an otherwise idle machine)::

    python bench/bench_table.py                      # the table at 512x384: parallel, serial, resume, Dask
    python bench/bench_table.py --resolution 1024x768 --skip serial,dask,resume   # the memory bar at 1024x768

Runs ``simt-raycast table --scenes sponza --variants all --rays
primary,ao,bounce1,bounce2,bounce3 --resolution 512x384 --no-progress`` as a
separate command, each time with a fresh, empty results folder (``--cache``),
so nothing is reused between the measurements:

1. ``parallel``: the default (worker processes, one a core);
2. ``serial``: ``--workers 1``, everything in the command's own process;
3. ``resume``: the parallel command interrupted with SIGINT (as a terminal's
   Ctrl-C, to the whole process group) once a third of the cells are written,
   then run again: it must say so in one line, exit 130, and the second run
   compute only the cells that were missing;
4. ``dask``: through ``--scheduler`` on a LocalCluster of one and of two
   single-threaded worker processes started by this script (``--dask-workers``;
   the cluster's start not timed): two against one is the scaling on an
   existing cluster (cells are the unit, so N workers take at least
   ``max(longest cell, sum of cells / N)``, printed from the cells' records).

For each: wall seconds, CPU seconds of the command and its children
(``RUSAGE_CHILDREN``), and the peak over time of the summed resident memory
(RSS) and proportional set size (PSS, shared library pages split between the
processes that map them) of the command's whole process tree, sampled every
0.2 s from ``/proc``. Every run's table must be the parallel run's, character
for character; the script exits 1 otherwise, or if a bar is missed
(``--wall-limit`` seconds, default 180, for the parallel run; ``--memory-limit``
GiB, default 2, for every run's summed RSS).
"""

from __future__ import annotations

import json
import logging
import os
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchargs import table_parser


def _tree(pid: int) -> list:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(x) for x in f.read().split()]
        except OSError:
            pass
    return out


def _memory(pid: int) -> tuple:
    """(RSS, PSS) bytes summed over the process tree of ``pid``."""
    rss = pss = 0
    for p in _tree(pid):
        try:
            with open(f"/proc/{p}/smaps_rollup") as f:
                for line in f:
                    if line.startswith("Rss:"):
                        rss += int(line.split()[1]) * 1024
                    elif line.startswith("Pss:"):
                        pss += int(line.split()[1]) * 1024
        except OSError:
            pass
    return rss, pss


class Measured:
    """One command: its output, exit status, wall and CPU seconds and peak tree memory."""

    def __init__(self, argv, stop_after_cells: int | None = None, cache: Path | None = None):
        t0 = time.perf_counter()
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)
        self.peak_rss = self.peak_pss = 0
        done = threading.Event()

        def sample():
            while not done.is_set():
                rss, pss = _memory(self.proc.pid)
                self.peak_rss, self.peak_pss = max(self.peak_rss, rss), max(self.peak_pss, pss)
                if (stop_after_cells is not None and cache is not None and self.proc.poll() is None
                        and not stop_after_cells_reached.is_set()):  # one SIGINT, as one Ctrl-C
                    if len(list((cache / "cells").glob("*.json"))) >= stop_after_cells:
                        os.killpg(self.proc.pid, signal.SIGINT)
                        stop_after_cells_reached.set()
                done.wait(0.2)

        stop_after_cells_reached = threading.Event()
        self.interrupted = stop_after_cells_reached
        t = threading.Thread(target=sample, daemon=True)
        t.start()
        self.out, self.err = self.proc.communicate()
        done.set()
        t.join()
        self.wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        self.cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        self.code = self.proc.returncode

    def row(self, name: str) -> str:
        return (f"| {name} | {self.wall:.1f} | {self.cpu:.1f} | {self.peak_rss / 2**30:.2f} | "
                f"{self.peak_pss / 2**30:.2f} |")


def main(argv=None) -> int:
    ap = table_parser(__doc__, scene_option="--scenes")
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: serial, resume, dask")
    ap.add_argument("--dask-workers", default="1,2", help="comma-separated LocalCluster sizes for the dask part")
    ap.add_argument("--wall-limit", type=float, default=180.0, help="seconds the parallel table may take")
    ap.add_argument("--memory-limit", type=float, default=2.0, help="GiB of summed RSS a run may peak at")
    args = ap.parse_args(argv)
    skip = {x for x in args.skip.split(",") if x}
    table = [sys.executable, "-m", "simt_raycast.cli", "table", "--scenes", args.scenes, "--variants", args.variants,
             "--rays", args.rays, "--resolution", args.resolution, "--no-progress"]
    ok = True
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)

        def fresh(name):
            p = tmp / name
            p.mkdir()
            return p

        print(f"$ {' '.join(table[2:])}   ({os.cpu_count()} cores)", file=sys.stderr, flush=True)
        par = Measured(table + ["--cache", str(fresh("parallel"))])
        if par.code:
            sys.exit(f"the table failed ({par.code}): {par.err.strip()}")
        rows.append(par.row("parallel (default workers)"))
        print(rows[-1], file=sys.stderr, flush=True)
        if par.wall > args.wall_limit:
            print(f"MISSED: the parallel table took {par.wall:.0f} s, more than {args.wall_limit:.0f} s")
            ok = False
        runs = {"parallel": par}
        if "serial" not in skip:
            ser = Measured(table + ["--workers", "1", "--cache", str(fresh("serial"))])
            runs["serial"] = ser
            rows.append(ser.row("serial (--workers 1)"))
            print(rows[-1], file=sys.stderr, flush=True)
        if "resume" not in skip:
            cache = fresh("resume")
            total = len(list((tmp / "parallel" / "cells").glob("*.json")))
            first = Measured(table + ["--cache", str(cache)], stop_after_cells=max(1, total // 3), cache=cache)
            before = {f.name: f.stat().st_mtime_ns for f in (cache / "cells").glob("*.json")}
            kept = len(before)
            lines = first.err.strip().splitlines()
            said = (first.code == 130 and len(lines) == 1
                    and lines[0].startswith("simt-raycast: table interrupted; the runs finished so far are kept in"))
            again = Measured(table + ["--cache", str(cache)])
            runs["resumed"] = again
            redone = [n for n, t in before.items() if (cache / "cells" / n).stat().st_mtime_ns != t]
            rows.append(first.row(f"interrupted after {kept} of {total} cells"))
            rows.append(again.row(f"resumed: the other {total - kept} cells"))
            print("\n".join(rows[-2:]), file=sys.stderr, flush=True)
            if first.code == 0 and not first.interrupted.is_set():
                print("MISSED: the table finished before a third of its cells were written (too small to interrupt)")
                ok = False
            elif not said:
                print(f"MISSED: the interrupted table said {first.err.strip()!r} (status {first.code})")
                ok = False
            if redone:
                print(f"MISSED: the resumed table computed again {len(redone)} cells the interrupted one had kept")
                ok = False
        if "dask" not in skip:
            from distributed import LocalCluster

            for n in (int(x) for x in args.dask_workers.split(",") if x):
                with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=logging.ERROR) as cluster:
                    dk = Measured(table + ["--scheduler", cluster.scheduler_address,
                                           "--cache", str(fresh(f"dask{n}"))])
                runs[f"dask {n}"] = dk
                base = runs.get("dask 1")
                speed = f", {base.wall / dk.wall:.2f}x one worker" if base is not None and n > 1 else ""
                rows.append(dk.row(f"Dask LocalCluster of {n} worker{'s' if n > 1 else ''} (--scheduler)")
                            + f" (workers' memory not counted{speed})")
                print(rows[-1], file=sys.stderr, flush=True)
        cells = sorted((json.loads(p.read_text()) for p in (tmp / "parallel" / "cells").glob("*.json")),
                       key=lambda r: -r["elapsed_s"])
    print(f"{args.scenes} {args.resolution}, variants {args.variants}, rays {args.rays}; {os.cpu_count()} cores, "
          f"{len(cells)} cells\n")
    print("| run | wall s | CPU s | peak RSS GiB (tree) | peak PSS GiB (tree) |")
    print("|---|---:|---:|---:|---:|")
    print("\n".join(rows))
    if cells:
        total = sum(c["elapsed_s"] for c in cells)
        print(f"\ncells: {total:.0f} s in all on their workers; the longest {cells[0]['variant']} on "
              f"{cells[0]['kind']} rays, {cells[0]['elapsed_s']:.1f} s: on N workers (one a core, on any number "
              f"of machines) the table takes at least max({cells[0]['elapsed_s']:.0f}, {total:.0f} / N) s, so it "
              f"stops scaling at about {total / cells[0]['elapsed_s']:.0f} workers")
    for name, m in runs.items():
        if m.code:
            print(f"MISSED: the {name} table failed ({m.code}): {m.err.strip()}")
            ok = False
        elif m.out != par.out:
            print(f"MISSED: the {name} table differs from the parallel one")
            ok = False
        if not name.startswith("dask") and m.peak_rss > args.memory_limit * 2**30:
            print(f"MISSED: the {name} table peaked at {m.peak_rss / 2**30:.2f} GiB, over {args.memory_limit} GiB")
            ok = False
    print("\nevery table identical to the parallel one" if ok else "\nsome bar was missed (above)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
