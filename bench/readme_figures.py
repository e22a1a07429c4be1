"""Re-measure, in one run, every time and peak-memory figure the README quotes, each with its command.

Usage::

    python bench/readme_figures.py                      # every figure (about 30 min on an idle 2-core VM)
    python bench/readme_figures.py --quick              # the same commands on tiny settings (about 3 min)
    python bench/readme_figures.py --only example,table --repeat 3

Each figure is one command of the README (the main job, the Sponza example, the table, the picture, the
memory table's rows, the sweep, the notebooks, the test runs). It runs as a child process from a scratch
folder; its wall time is measured around it and its peak resident memory is the ``ru_maxrss`` that
``os.wait4`` reports for it: the largest of the process and of the processes it started and waited for
(a sweep's worker processes, a notebook's kernel), not their sum. The load average before and after
each command is recorded: on a machine shared with other work, wall times move by 1.5 to 3 times (the
table took 2.6 and 7.3 minutes in runs a day apart) while peak memory moves by a few percent.

The results go to ``bench/results/readme-figures-<date>.json`` and ``.md`` (``-quick`` before the
suffix for ``--quick``): machine, commit, and per figure the command, every run's wall time, peak RSS,
exit status and load averages, beside the figure the README quotes. The README cites the dated file
of the run its figures come from. The exit status is 1 if any command failed (its stderr's last lines
are in the JSON).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
CLI = [sys.executable, "-m", "simt_raycast.cli"]

#: The README's sweep example (``l1.toml`` in "Studies"), written to the scratch folder.
SWEEP_L1 = """scenes = ["{scene}"]
variants = ["stack-lds", "stack-scratch"]
rays = ["bounce1"]
resolution = "{res}"
hardware = "fury-x"

[hardware_params]
l1.size_bytes = [8192, 16384, 32768]

[kernel]
stack_entries = 64
"""


@dataclass(frozen=True)
class Figure:
    """A figure of the README and the command that gives it.

    Attributes:
        name: short name (``--only``).
        readme: what the README says now, and where.
        argv: the command, as run from the scratch folder.
        quick: the same command on tiny settings (``--quick``).
        env: extra environment variables of the full command.
        quick_env: extra environment variables of the quick command.
    """

    name: str
    readme: str
    argv: list
    quick: list
    env: dict = field(default_factory=dict)
    quick_env: dict = field(default_factory=dict)


def _cli(*args) -> list:
    return CLI + list(args) + ["--no-progress"]


def _scaled(command: str, full: tuple, quick: tuple, *args) -> tuple:
    """A command in its full and its quick form, which differ only in their ``(scene, resolution)``.

    Args:
        command: the ``simt-raycast`` subcommand.
        full, quick: ``(scene, resolution)`` of the README's command and of its ``--quick`` stand-in.
        *args: the rest of the command line, the same in both.

    Returns:
        ``(argv, quick)`` for :class:`Figure`.
    """
    return tuple(_cli(command, "--scene", scene, "--resolution", res, *args) for scene, res in (full, quick))


def _notebook(name: str) -> list:
    return [sys.executable, str(Path(__file__).resolve()), "--run-notebook", str(ROOT / "notebooks" / f"{name}.ipynb")]


NB_QUICK_ENV = {"SIMT_RAYCAST_NOTEBOOK_SCENE": "bumpy", "SIMT_RAYCAST_NOTEBOOK_RES": "32x24", "MPLBACKEND": "Agg"}
STACKS = "stack-lds,stack-global,stack-scratch"
ALL_RAYS = "primary,ao,bounce1,bounce2,bounce3"

FIGURES = [
    Figure("main-job", "Memory table: 584 MiB, 15 s", _cli("run"), _cli("run", "--resolution", "32x24")),
    Figure("example", "An example: 18 s / 17 s, 0.75 GiB (Memory table: 749 MiB, 17 s)",
           *_scaled("run", ("sponza", "512x384"), ("bumpy", "32x24"), "--rays", "primary,ao,bounce1,bounce2",
                    "--variants", STACKS)),
    Figure("table", "Studies: 2.6 min, 2.1 GB (Memory table: 2.1 GB, 156 to 254 s)",
           _cli("table", "--scenes", "sponza", "--variants", "all", "--resolution", "256x192"),
           _cli("table", "--scenes", "bumpy", "--variants", "all", "--resolution", "16x16")),
    Figure("picture", "Studies: 4 s, 0.65 GB",
           *_scaled("picture", ("sponza", "256x192"), ("bumpy", "32x24"), "--variant", "stack-lds,stack-scratch",
                    "--rays", "bounce1", "--metric", "l1_misses", "--out", "b1.png")),
    Figure("partition-copy", "Memory table: 1.7 GB, 44 s",
           *_scaled("run", ("sponza", "512x384"), ("bumpy", "32x24"), "--variants", "partition-copy", "--rays",
                    "bounce1")),
    Figure("sponza-1024", "Memory table: 987 MiB, 104 s",
           *_scaled("run", ("sponza", "1024x768"), ("bumpy", "64x48"), "--rays", ALL_RAYS, "--variants", STACKS)),
    Figure("conference-1024", "Memory table: 923 MiB, 85 s",
           *_scaled("run", ("conference", "1024x768"), ("interior", "64x48"), "--rays", ALL_RAYS, "--variants",
                    STACKS)),
    Figure("sponza-4096", "Memory table: 1.53 GiB, 371 s",
           *_scaled("run", ("sponza", "4096x4096"), ("bumpy", "128x96"), "--variants", "stack-lds")),
    Figure("trace-dump", "Memory table: 493 MiB, 13 s (an 826 MB file)",
           *_scaled("trace-dump", ("sponza", "1024x768"), ("bumpy", "64x48"), "--rays", "bounce1", "--out",
                    "sponza_b1.npz")),
    Figure("simulate", "Memory table: 710 MiB, 20 s (of the trace-dump file)",
           _cli("simulate", "sponza_b1.npz"), _cli("simulate", "sponza_b1.npz")),
    Figure("calibrate", "Memory table: 578 MiB, 12 s (Sponza, 1024x768)",
           _cli("calibrate", "--resolution", "1024x768", "--out", "calibration.toml"),
           # bumpy's uncalibrated rate is below the Fury X measurement: fit a rate the model can reach
           _cli("calibrate", "--scene", "bumpy", "--resolution", "32x24", "--measured", "5", "--out",
                "calibration.toml")),
    Figure("sweep", "Studies: 16 s (5 of its 6 cells)", _cli("sweep", "l1.toml"), _cli("sweep", "l1.toml")),
    *[Figure(f"notebook-{n}", f"Studies, notebooks table: {t}", _notebook(n), _notebook(n), quick_env=NB_QUICK_ENV)
      for n, t in (("variants", "107 s"), ("stack_placement", "58 s"), ("coherence", "19 s"),
                   ("treelets", "100 s"), ("hardware", "106 s"))],
    Figure("notebooks-ci", "Studies: about 15 s for the five on bumpy at 32x24",
           [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / "tests" / "test_notebooks.py")],
           [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / "tests" / "test_notebooks.py"),
            "-k", "coherence"]),
    Figure("reference-full", "Every hit against Embree: 80 s",
           [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / "tests" / "test_reference.py")],
           [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / "tests" / "test_reference.py")],
           env={"SIMT_RAYCAST_FULL_CHECK": "1"}),
    Figure("tests", "Two commands: the test suite (the issue saw 635 tests pass)",
           [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / "tests")],
           [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / "tests" / "test_bad_input.py")]),
]


def run_notebook(path: str) -> int:
    """Execute a notebook top to bottom without writing it back (the shipped outputs stay as they are)."""
    import nbclient
    import nbformat

    nb = nbformat.read(path, as_version=4)
    nbclient.NotebookClient(nb, timeout=3600, kernel_name="python3",
                            resources={"metadata": {"path": str(Path(path).parent)}}).execute()
    return 0


def measure(argv: list, cwd: Path, env: dict) -> dict:
    """Run one command; its wall time, peak RSS (``os.wait4``), exit status, load averages, stderr tail."""
    load_before = os.getloadavg()
    with open(cwd / ".stdout", "wb") as out, open(cwd / ".stderr", "wb") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=out, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped by wait4: tell Popen, so it does not wait again
    tail = (cwd / ".stderr").read_text(errors="replace").splitlines()[-8:]
    return {"wall_s": round(wall, 2), "peak_rss_bytes": int(usage.ru_maxrss) * 1024, "rc": proc.returncode,
            "load_before": [round(x, 2) for x in load_before], "load_after": [round(x, 2) for x in os.getloadavg()],
            "stderr_tail": tail if proc.returncode else []}


def machine() -> dict:
    """What the figures were measured on."""
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                                    capture_output=True, text=True, check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", False
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpus": os.cpu_count(), "cpu": cpu, "memory_bytes": mem, "python": platform.python_version(),
            "platform": platform.platform(), "commit": commit, "dirty": dirty}


def _mib(b: int) -> str:
    return f"{b / 2**20:,.0f} MiB" if b < 2**30 else f"{b / 2**30:.2f} GiB"


def markdown(report: dict) -> str:
    """The results as a Markdown table, with the machine and how to read it."""
    m = report["machine"]
    lines = [f"# README figures, {report['date']} ({report['mode']} run)", "",
             f"`{report['command']}` on {m['cpus']} CPUs ({m['cpu']}), {_mib(m['memory_bytes'])}, Python "
             f"{m['python']}, commit {m['commit'][:12]}{' (with local changes)' if m['dirty'] else ''}; "
             f"{report['total_wall_s'] / 60:.1f} min in all.", "",
             "Wall time: the best of the runs (all runs in the JSON). Peak RSS: the largest process of the "
             "command (a sweep's workers and a notebook's kernel are processes of their own). Load: the "
             "1-minute load average before the command; above the CPU count the machine was shared and wall "
             "times are high.", "",
             "| figure | command | wall s | peak RSS | load | README now |", "|---|---|---:|---:|---:|---|"]
    for f in report["figures"]:
        runs = f["runs"]
        ok = [r for r in runs if r["rc"] == 0]
        wall = f"{min(r['wall_s'] for r in ok):.1f}" if ok else f"failed (exit {runs[-1]['rc']})"
        rss = _mib(max(r["peak_rss_bytes"] for r in ok)) if ok else "-"
        load = f"{runs[0]['load_before'][0]:.1f}"
        lines.append(f"| {f['name']} | `{f['command']}` | {wall} | {rss} | {load} | {f['readme']} |")
    return "\n".join(lines) + "\n"


def _shown(argv: list) -> str:
    """A command as a reader would type it."""
    out = []
    for a in argv:
        if a == sys.executable:
            a = "python"
        elif a.startswith(str(ROOT) + os.sep):
            a = os.path.relpath(a, ROOT)
        out.append(a)
    text = " ".join(out)
    return text.replace("python -m simt_raycast.cli", "simt-raycast")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny settings: proves every command runs, in minutes")
    ap.add_argument("--only", help="comma-separated figure names (default: all): " + ", ".join(f.name for f in FIGURES))
    ap.add_argument("--repeat", type=int, default=1, help="runs of each command (the best wall time is reported)")
    ap.add_argument("--out", default=str(RESULTS), help="folder of the results files")
    ap.add_argument("--run-notebook", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.run_notebook:
        return run_notebook(args.run_notebook)
    figures = FIGURES
    if args.only:
        names = [x.strip() for x in args.only.split(",") if x.strip()]
        unknown = sorted(set(names) - {f.name for f in FIGURES})
        if unknown:
            ap.error(f"unknown figures {', '.join(unknown)}; known: {', '.join(f.name for f in FIGURES)}")
        figures = [f for f in FIGURES if f.name in names]
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    if any(f.name == "simulate" for f in figures) and not any(f.name == "trace-dump" for f in figures):
        figures = [f for f in FIGURES if f.name == "trace-dump"] + figures  # simulate reads its file

    date = datetime.date.today().isoformat()
    mode = "quick" if args.quick else ("partial" if args.only else "full")
    report = {"date": date, "mode": mode, "command": "python bench/readme_figures.py"
              + (" --quick" if args.quick else "") + (f" --only {args.only}" if args.only else ""),
              "machine": machine(), "figures": []}
    scratch = Path(tempfile.mkdtemp(prefix="readme-figures."))
    failed = 0
    t_all = time.perf_counter()
    try:
        (scratch / "l1.toml").write_text(SWEEP_L1.format(scene="bumpy" if args.quick else "sponza",
                                                          res="32x24" if args.quick else "256x192"))
        for f in figures:
            cmd = f.quick if args.quick else f.argv
            extra = f.quick_env if args.quick else f.env
            env = dict(os.environ, **extra,
                       PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
            runs = []
            for i in range(args.repeat):
                if f.name == "sweep":
                    shutil.rmtree(scratch / "l1.results", ignore_errors=True)  # every run computes every cell
                r = measure(cmd, scratch, env)
                runs.append(r)
                print(f"{f.name:18s} run {i + 1}: {r['wall_s']:8.1f} s  {_mib(r['peak_rss_bytes']):>10s}  "
                      f"exit {r['rc']}  load {r['load_before'][0]:.1f}", file=sys.stderr, flush=True)
            failed += any(r["rc"] for r in runs)
            walls = [r["wall_s"] for r in runs if r["rc"] == 0]
            report["figures"].append({
                "name": f.name, "readme": f.readme, "command": _shown(cmd), "env": extra,
                "runs": runs, "wall_s_min": min(walls) if walls else None,
                "wall_s_median": statistics.median(walls) if walls else None,
                "peak_rss_bytes": max((r["peak_rss_bytes"] for r in runs if r["rc"] == 0), default=None)})
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    report["total_wall_s"] = round(time.perf_counter() - t_all, 1)

    from cachemodel.atomicio import atomic_write

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"readme-figures-{date}" + ("-quick" if args.quick else "") + ("-partial" if args.only else "")
    with atomic_write(out / f"{stem}.json", "w") as fh:
        json.dump(report, fh, indent=2)
        fh.write("\n")
    with atomic_write(out / f"{stem}.md", "w") as fh:
        fh.write(markdown(report))
    print(f"written      {out / stem}.json and .md ({report['total_wall_s'] / 60:.1f} min)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))  # cachemodel.atomicio, when run from a checkout that is not installed
    sys.exit(main())
