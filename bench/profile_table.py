"""Where the table's time goes: tracing, Embree, each simulation stage, imports; CPU seconds of one process.

Usage::

    python bench/profile_table.py [--resolution 512x384] [--rays primary,ao,bounce1,bounce2,bounce3]
                                  [--variants all] [--json out.json]

Runs the cells of ``simt-raycast table --scenes sponza`` one after the other in
this process (``compare(..., workers=1)`` where the build has worker processes),
every stage timed in CPU seconds (``time.process_time``: all of this process's
threads, so a machine shared with other jobs inflates it less than wall time):

* imports: ``import simt_raycast.cli`` in a fresh interpreter, and the first
  load of every kernel (a tiny comparison of every variant before the timing);
* rays: making the ray sets (Embree traces each generation a bounce continues);
* Embree hits: the reference hits of every ray set, and the check of every run's hits;
* tracing: the traversal kernels (recording their events);
* simulation, by stage (each exclusive of the stages it calls): replay,
  coalescer, LDS banks, the event kernel, feeding it (the instruction store
  and write masks), the counts by pc, depth and wave, and the rest of the glue
  (slicing, bincounts, the final report);
* the rest: what no stage above accounts for (planning, BVH build, Python).

The same script runs on an older build (``PYTHONPATH=/path/to/old/checkout``):
stages it lacks are reported as absent, so a profile before and after a change
comes from one script.
"""

from __future__ import annotations

import collections
import importlib
import json
import subprocess
import sys
import time

from benchargs import table_parser


_ACTIVE: list = []  # the stages being timed, innermost last


def _patch(acc: collections.Counter, stage: str, module: str, attr: str) -> bool:
    """Time ``module.attr`` (``Class.method`` allowed) into ``acc[stage]``, exclusive of the stages it calls;
    False if the build has no such thing."""
    try:
        owner = importlib.import_module(module)
    except ImportError:
        return False
    parts = attr.split(".")
    for p in parts[:-1]:
        owner = getattr(owner, p, None)
        if owner is None:
            return False
    real = getattr(owner, parts[-1], None)
    if real is None:
        return False

    def timed(*a, **k):
        c = time.process_time()
        _ACTIVE.append(stage)
        try:
            return real(*a, **k)
        finally:
            _ACTIVE.pop()
            dt = time.process_time() - c
            acc[stage] += dt
            if _ACTIVE:  # the enclosing stage's own time excludes this one's
                acc[_ACTIVE[-1]] -= dt

    setattr(owner, parts[-1], timed)
    return True


#: stage -> the functions that do it (module, attribute); a nested stage's time is taken out of its parent's.
STAGES = {
    "rays": [("simt_raycast.rays", "make_rays"), ("simt_raycast.experiment", "make_rays")],
    "Embree hits": [("simt_raycast.reference", "reference_hits"), ("simt_raycast.experiment", "reference_hits"),
                    ("simt_raycast.pipeline", "HitCheckSink.add")],
    "tracing": [("simt_raycast.pipeline", "run")],
    "simulation": [("cachemodel.simulate", "Simulator._feed"), ("cachemodel.simulate", "Simulator.result")],
    "sim: replay": [("cachemodel.simulate", "replay")],
    "sim: coalescer": [("cachemodel.simulate", "coalesce")],
    "sim: LDS banks": [("cachemodel.simulate", "lds_conflicts")],
    "sim: event kernel": [("cachemodel.eventsim", "EventSimulator._run")],
    "sim: feeding": [("cachemodel.eventsim", "EventSimulator.feed")],
    "sim: counts by pc, depth, wave": [("cachemodel.simulate", "Simulator._count"),
                                       ("cachemodel.replay", "ReplayResult.depth_counts")],
}
def main(argv=None) -> int:
    ap = table_parser(__doc__)
    ap.add_argument("--json", help="also write the profile as JSON")
    args = ap.parse_args(argv)
    imp = subprocess.run([sys.executable, "-c", "import time; import simt_raycast.cli; print(time.process_time())"],
                         capture_output=True, text=True)
    import_s = float(imp.stdout.split()[-1]) if imp.returncode == 0 else float("nan")

    from simt_raycast.experiment import compare

    w, h = (int(x) for x in args.resolution.split("x"))
    variants = None if args.variants == "all" else args.variants.split(",")
    kw = {"workers": 1} if "workers" in compare.__code__.co_varnames else {}
    c0 = time.process_time()
    compare(args.scene, variants=variants, kinds=("primary",), resolution=(64, 48), keep_per_ray=False, **kw)
    kernels_s = time.process_time() - c0
    acc: collections.Counter = collections.Counter()
    present = {stage: any([_patch(acc, stage, m, a) for m, a in where]) for stage, where in STAGES.items()}
    events = 0
    c0, w0 = time.process_time(), time.perf_counter()
    for kind in args.rays.split(","):
        cmp = compare(args.scene, variants=variants, kinds=(kind,), resolution=(w, h), keep_per_ray=False, **kw)
        events += sum(r.sim.n_events for r in cmp.runs)
        print(f"{kind}: {len(cmp.runs)} runs, {time.process_time() - c0:.1f} s CPU so far", file=sys.stderr, flush=True)
        del cmp
    total = time.process_time() - c0
    wall = time.perf_counter() - w0
    rows = [("imports (interpreter, packages)", import_s), ("first load of every kernel", kernels_s)]
    for stage in STAGES:
        rows.append((stage if stage != "simulation" else "sim: the rest of the glue",
                     acc.get(stage, 0.0) if present[stage] else None))
    rows.append(("the rest (planning, BVH, Python)", total - sum(acc.values())))
    print(f"{args.scene} {w}x{h}, rays {args.rays}, variants {args.variants}: the table's cells one after the other "
          f"in one process; {total:.1f} s CPU ({wall:.1f} s wall) for {events / 1e6:.0f} M lane-events, plus "
          f"{import_s + kernels_s:.1f} s of imports and kernel loading\n")
    print("| stage | CPU s | share of the cells' CPU |")
    print("|---|---:|---:|")
    for name, sec in rows:
        if sec is None:
            print(f"| {name} | (absent in this build) | |")
        else:
            share = "" if name.startswith(("imports", "first load")) else f"{sec / total:.1%}"
            print(f"| {name} | {sec:.1f} | {share} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "cpu_s": total, "wall_s": wall, "lane_events": events,
                       "stages": {n: s for n, s in rows}}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
