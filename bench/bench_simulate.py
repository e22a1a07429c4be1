"""Throughput of the GPU model on real traversal traces, and of its caches against pycachesim.

Run ``python bench/bench_simulate.py [--scene sponza] [--resolution 512x384] [--variants ...] [--kinds ...]``.

1. The whole model (replay, coalescing, LDS banks, write masks, L1 x 64 +
   scalar + L2, the event simulation) on the traces of every family: the
   single-ray variants (the three stack placements, stackless) and the
   cooperative ones (ray streaming, partitioning) are reported separately, on
   primary and bounce-1 rays in 8x8-tile order. Each run streams as ``run``
   and ``table`` do (slices traced, fed to a Simulator, dropped: a
   cooperative trace of 120 M events is never held whole), and the
   simulation's CPU time is the process's CPU time inside the simulator
   (its traversal, on one thread, is timed apart), so the rate is per core
   and a machine shared with other jobs inflates it less than wall time.
   Per stage: replay, coalescer, LDS banks, the event kernel, feeding it
   (the instruction store), and the rest of the glue.
2. The cache hierarchy alone against pycachesim on the same request stream:
   the L1 requests of the LDS-stack trace in the model's GPU-wide issue order, loads
   only (pycachesim and this model write-allocate differently), fed to 64
   LRU L1s backed by one shared L2, in both simulators. pycachesim gets one
   ``iterload`` call per wave instruction (its batched entry point; every
   request of a call goes to the same L1). L1 and L2 hits and misses must
   agree exactly; the script says so or exits 1.

Falls back to the built-in ``interior`` scene when the scene folder is absent.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time

import numpy as np

from cachemodel.cache import next_level_requests, simulate as cache_simulate
from cachemodel.coalescer import coalesce
from cachemodel.hardware import FURY_X
from cachemodel.memory import MemorySystem
from cachemodel.program import Kind
from cachemodel.replay import replay
from simt_raycast.catalogue import load_scene, scene_dir
from simt_raycast.rays import make_rays
from simt_raycast.accel import build_accel
from simt_raycast.variants import run


def issue_order_loads(program, events, gpu):
    """The L1 load requests of the trace's first dispatch rounds, in issue order: (line, cu, instr)."""
    occ = gpu.occupancy(program.vgprs_per_lane, program.lds_bytes_per_wave, 1, program.sgprs_per_wave)
    mem = MemorySystem(gpu, program, occ)
    rep = replay(program, events)
    req = coalesce(program, events, rep, gpu.l1.line_bytes)
    s = mem.interleave(rep, req)
    loads = program.table("kind")[rep.winstr_pc[s["k"]]] == Kind.LOAD
    return s["line"][loads], s["inst"][loads], s["k"][loads]


def ours(gpu, line, cu):
    l1 = cache_simulate(gpu.l1, line, None, cu, gpu.cus)
    nl, nw, _ = next_level_requests(gpu.l1, line, None, l1)
    l2 = cache_simulate(gpu.l2, nl, nw, return_writebacks=True)
    return (l1.stats.hits, l1.stats.misses, l2.stats.hits, l2.stats.misses)


def pycachesim(gpu, line, cu, instr):
    import cachesim

    mem = cachesim.MainMemory()
    l2c = gpu.l2
    l2 = cachesim.Cache("L2", l2c.sets, l2c.ways, l2c.line_bytes, "LRU", write_back=True, write_allocate=True)
    mem.load_to(l2)
    mem.store_from(l2)
    l1s = [cachesim.Cache(f"L1_{i}", gpu.l1.sets, gpu.l1.ways, gpu.l1.line_bytes, "LRU", write_back=False,
                          write_allocate=False, load_from=l2, store_to=l2) for i in range(gpu.cus)]
    addr = (line * np.uint64(gpu.l1.line_bytes)).tolist()
    starts = np.flatnonzero(np.r_[True, instr[1:] != instr[:-1]]).tolist() + [len(addr)]
    cus = cu.tolist()
    t0 = time.perf_counter()
    for a, b in zip(starts[:-1], starts[1:]):
        l1s[cus[a]].iterload(addr[a:b], length=1)
    dt = time.perf_counter() - t0
    h1 = sum(c.backend.HIT_count for c in l1s)
    m1 = sum(c.backend.MISS_count for c in l1s)
    return (h1, m1, l2.backend.HIT_count, l2.backend.MISS_count), dt


def best_of(fn, repeats, clock=time.perf_counter):
    fn()
    best = float("inf")
    out = None
    for _ in range(repeats):
        t0 = clock()
        out = fn()
        best = min(best, clock() - t0)
    return out, best


SINGLE_RAY = ("stack-lds", "stack-global", "stack-scratch", "stackless")
COOPERATIVE = ("stream-ray-copy", "stream-child-inplace", "partition-inplace", "partition-copy")

#: Stages timed, by the function that does each (module, attribute).
STAGES = {"replay": ("cachemodel.simulate", "replay"), "coalescer": ("cachemodel.simulate", "coalesce"),
          "LDS banks": ("cachemodel.simulate", "lds_conflicts"),
          "event kernel": ("cachemodel.eventsim", "EventSimulator._run"),
          "feeding (store, write masks)": ("cachemodel.eventsim", "EventSimulator.feed")}


class _StageClock:
    """CPU seconds spent in each of :data:`STAGES`, each exclusive of the stages it calls (feeding
    excludes the event kernel it runs; the kernel's runs outside feeding, at the end, count too)."""

    def __init__(self):
        import importlib

        self.seconds = dict.fromkeys(STAGES, 0.0)
        self._active: list = []
        self._undo = []
        for stage, (mod, attr) in STAGES.items():
            owner = importlib.import_module(mod)
            parts = attr.split(".")
            for p in parts[:-1]:
                owner = getattr(owner, p)
            real = getattr(owner, parts[-1])
            setattr(owner, parts[-1], self._wrap(stage, real))
            self._undo.append((owner, parts[-1], real))

    def _wrap(self, stage, fn):
        def timed(*a, **k):
            c = time.process_time()
            self._active.append(stage)
            try:
                return fn(*a, **k)
            finally:
                self._active.pop()
                dt = time.process_time() - c
                self.seconds[stage] += dt
                if self._active:  # the enclosing stage's own time excludes this one's
                    self.seconds[self._active[-1]] -= dt
        return timed

    def by_stage(self) -> dict:
        return dict(self.seconds)


def streamed(variant, acc, rays, gpu, clock: _StageClock) -> tuple:
    """Trace ``rays`` slice by slice into a Simulator: (result, traversal CPU s, simulation CPU s, stages)."""
    from cachemodel.simulate import Simulator
    from simt_raycast.pipeline import Sink, head_of, stream_run

    head = head_of(variant, acc, len(rays))
    sim = Simulator(head.program, gpu)
    spent = [0.0]

    class Timed(Sink):
        lanes_multiple = sim.lanes_per_chunk

        def add(self, lo, hi, part):
            c = time.process_time()
            sim.feed(part.events)
            spent[0] += time.process_time() - c

    for k in clock.seconds:
        clock.seconds[k] = 0.0
    c0 = time.process_time()
    import inspect

    extra = {"threads": 1} if "threads" in inspect.signature(stream_run).parameters else {}  # older builds: 2
    stream_run(variant, acc, rays, (Timed(),), keep_per_ray=False, head=head, **extra)
    c = time.process_time()
    out = sim.result()
    spent[0] += time.process_time() - c
    return out, time.process_time() - c0 - spent[0], spent[0], clock.by_stage()


def scene_and_accel(name: str):
    """The scene ``name`` and its Embree scene; the built-in ``interior`` when the scene folder is absent."""
    if scene_dir() is None and name not in ("bumpy", "interior"):
        print(f"scene folder absent: using the built-in 'interior' scene instead of {name!r}")
        name = "interior"
    scene = load_scene(name)
    return scene, build_accel(scene)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="sponza")
    ap.add_argument("--resolution", default="512x384")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of the cache comparison")
    ap.add_argument("--variants", default=",".join(SINGLE_RAY + COOPERATIVE))
    ap.add_argument("--kinds", default="primary,bounce1")
    ap.add_argument("--no-caches", action="store_true", help="skip the comparison with pycachesim")
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.resolution.split("x"))
    scene, acc = scene_and_accel(args.scene)
    gpu = FURY_X
    variants = args.variants.split(",")
    kinds = args.kinds.split(",")
    clock = _StageClock()
    # warm-up: every kernel compiled (or loaded) before anything is timed
    small = make_rays(scene, "primary", 64, 48, order="tile8")
    for v in variants:
        streamed(v, acc, small, gpu, clock)
    print(f"{scene.name}, {w}x{h} tile8, {gpu.name}, event model, one core (CPU time)\n")
    stage_names = list(STAGES)
    # Every stage's work follows the wave instructions more than the lane-events: a cooperative kernel
    # issues many with a few lanes active, so both rates are shown.
    print("| rays | variant | family | lane-events | wave instructions | traversal CPU s | simulation CPU s | "
          "M lane-events/s per core | M wave instructions/s per core | "
          + " | ".join(f"{s} s" for s in stage_names) + " | other s | Mrays/s (model) |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|" + "---:|" * (len(stage_names) + 2))
    from simt_raycast.variants import get_variant

    totals: dict = {}
    for group in (SINGLE_RAY, COOPERATIVE, tuple(v for v in variants if v not in SINGLE_RAY + COOPERATIVE)):
        for kind in kinds:
            rays = make_rays(scene, kind, w, h, order="tile8")
            for v in (x for x in variants if x in group):
                out, trav, sim_s, stages = streamed(v, acc, rays, gpu, clock)
                fam = get_variant(v).family
                other = sim_s - sum(stages.values())
                key = ("cooperative" if fam.cooperative else "single-ray", kind)
                t = totals.setdefault(key, [0, 0.0])
                t[0] += out.n_events
                t[1] += sim_s
                n_wi = out.wave_instructions
                print(f"| {kind} | {v} | {fam.name} | {out.n_events / 1e6:.1f} M | {n_wi / 1e6:.1f} M | {trav:.2f} | "
                      f"{sim_s:.2f} | {out.n_events / sim_s / 1e6:.1f} | {n_wi / sim_s / 1e6:.1f} | "
                      + " | ".join(f"{stages[s]:.2f}" for s in stage_names)
                      + f" | {other:.2f} | {out.timing.mrays_per_s:.2f} |", flush=True)
            del rays
    print()
    for (group, kind), (n, sec) in totals.items():
        print(f"{group} {kind}: {n / sec / 1e6:.1f} M lane-events/s per core ({n / 1e6:.0f} M lane-events, {sec:.1f} s)")
    print(f"\npeak resident memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:,.0f} MiB")
    if args.no_caches:
        return 0
    traces = {kind: run("stack-lds", acc, make_rays(scene, kind, w, h, order="tile8")) for kind in ("primary", "bounce1")}

    print("\n| stream | requests | cachemodel M req/s | pycachesim M req/s | speedup | counts |")
    print("|---|---:|---:|---:|---:|---|")
    ok = True
    for kind, res in traces.items():
        line, cu, instr = issue_order_loads(res.program, res.events, gpu)
        mine, dt_mine = best_of(lambda: ours(gpu, line, cu), args.repeats)
        theirs, dt_theirs = pycachesim(gpu, line, cu, instr)
        same = tuple(int(x) for x in mine) == tuple(int(x) for x in theirs)
        ok &= same
        n = len(line)
        print(f"| {kind} L1x64+L2 | {n:,} | {n / dt_mine / 1e6:.1f} | {n / dt_theirs / 1e6:.2f} | "
              f"{dt_theirs / dt_mine:.1f}x | {'identical' if same else f'DIFFER {mine} vs {theirs}'} |")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
