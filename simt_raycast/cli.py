"""The ``simt-raycast`` command line.

Every subcommand is a function of parsed arguments that returns an exit
status, and :func:`main` takes ``argv`` so tests call it in-process. Errors a
user can cause (an unknown scene, a bad resolution, a damaged trace file)
print one line on stderr and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time

from cachemodel.trace import TraceFormatError

RAY_KINDS = ("primary", "ao", "bounce1", "bounce2", "bounce3")
ORDERS = ("scanline", "tile8", "morton")


class CliError(Exception):
    """A user error: reported as one line, exit status 2."""


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 256x192, got {text!r}") from None
    if w < 1 or h < 1 or w * h > 16_777_216:
        raise argparse.ArgumentTypeError(f"resolution {w}x{h} is outside 1x1 .. 16 M pixels")
    return w, h


def _add_scene_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scene and BVH")
    g.add_argument("--scene", default="bumpy",
                   help="built-in scene, catalogued scene name (see 'simt-raycast scenes') or mesh file path")
    g.add_argument("--leaf-size", type=int, default=1, help="maximum triangles per BVH leaf")


def _add_ray_args(p: argparse.ArgumentParser, *, several: bool = False, order: str = "scanline",
                  resolution_help: str = "primary ray resolution WxH") -> None:
    g = p.add_argument_group("rays")
    if several:
        g.add_argument("--rays", default="primary,ao,bounce1",
                       help=f"comma-separated ray types from {', '.join(RAY_KINDS)}")
    else:
        g.add_argument("--rays", choices=RAY_KINDS, default="primary", help="ray type")
    g.add_argument("--resolution", type=_resolution, default=(256, 192), help=resolution_help)
    g.add_argument("--order", choices=ORDERS, default=order, help="dispatch order of primary rays")
    g.add_argument("--seed", type=int, default=0, help="seed of AO and bounce sampling")
    g.add_argument("--ao-samples", type=int, default=1, help="AO rays per primary hit")


def _add_variant_args(p: argparse.ArgumentParser) -> None:
    from .traverse import VARIANTS

    g = p.add_argument_group("traversal")
    g.add_argument("--variant", default="stack-lds",
                   help=f"traversal variant: {', '.join(VARIANTS)} (or a Fury X measurement name)")
    g.add_argument("--stack-entries", type=int, default=64, help="traversal stack capacity per lane")
    g.add_argument("--lds-layout", choices=("interleaved", "contiguous"), default="interleaved",
                   help="LDS stack layout: entry i of all lanes together, or each lane's entries together")


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    parser = argparse.ArgumentParser(prog="simt-raycast", formatter_class=fmt,
                                     description="Simulate GPU SIMT memory behaviour of BVH ray casting.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("scenes", formatter_class=fmt, help="list the scenes that can be loaded by name")
    p.set_defaults(func=cmd_scenes)

    p = sub.add_parser("trace-dump", formatter_class=fmt,
                       help="trace a traversal variant over a ray set and write the trace file")
    _add_scene_args(p)
    _add_ray_args(p)
    _add_variant_args(p)
    g = p.add_argument_group("output")
    g.add_argument("--out", required=True, help="trace file to write (.npz)")
    g.add_argument("--compress", action="store_true", help="deflate the trace file")
    g.add_argument("--no-check", action="store_true", help="skip checking every hit against Embree")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_trace_dump)

    p = sub.add_parser("simulate", formatter_class=fmt,
                       help="replay a trace file on a GPU model: SIMD efficiency, caches, timing")
    p.add_argument("trace", help="trace file written by trace-dump")
    _add_hw_args(p)
    g = p.add_argument_group("output")
    g.add_argument("--json", metavar="OUT", help="also write the statistics as JSON")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("run", formatter_class=fmt,
                       help="the main job: trace every variant over several ray types and compare them")
    _add_scene_args(p)
    _add_ray_args(p, several=True, order="tile8",
                  resolution_help="primary ray resolution WxH (a 64-CU GPU needs about 512x384 to be full)")
    g = p.add_argument_group("traversal")
    g.add_argument("--variants", default="all", help="comma-separated variants, or 'all'")
    g.add_argument("--stack-entries", type=int, default=64, help="traversal stack capacity per lane")
    _add_hw_args(p)
    g = p.add_argument_group("output")
    g.add_argument("--json", metavar="OUT", help="also write every run's statistics as JSON")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("calibrate", formatter_class=fmt,
                       help="fit the timing model's latency scale to the Fury X measurement")
    p.add_argument("--scene", default="sponza", help="scene of the measurement")
    p.add_argument("--resolution", type=_resolution, default=(1024, 768), help="primary ray resolution WxH")
    p.add_argument("--variant", default="stack-lds", help="variant of the measurement")
    p.add_argument("--measured", type=float, default=53.8, help="measured Mrays/s")
    p.add_argument("--source", default="AMD Radeon R9 Fury X, singular_localStack kernel, primary rays of "
                   "Sponza (66,454 triangles): 53.8 Mrays/s (the measurement of the project design)",
                   help="provenance of the measurement")
    p.add_argument("--hw", default="fury-x", help="hardware preset or TOML file")
    p.add_argument("--out", default="calibration.toml", help="calibration file to write")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_calibrate)
    return parser


def _add_hw_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("GPU model")
    g.add_argument("--hw", default="fury-x", help="hardware preset (fury-x, rx-480) or a TOML file")
    g.add_argument("--calibration", metavar="FILE", help="timing calibration TOML (default: the shipped fit)")
    g.add_argument("--chunk-lanes", type=int, default=1 << 18, help="lanes simulated at once (bounds memory)")


def main(argv=None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from .traverse import StackOverflowError

    try:
        return args.func(args)
    except (CliError, TraceFormatError, ValueError, FileNotFoundError, StackOverflowError) as exc:
        print(f"simt-raycast: error: {exc}", file=sys.stderr)
        return 2


def cmd_scenes(args) -> int:
    from .catalogue import list_scenes, scene_dir

    folder = scene_dir()
    for name in list_scenes():
        print(name)
    if folder is None:
        print("(no scene folder found: set SIMT_RAYCAST_SCENES to a folder of meshes for the file scenes)",
              file=sys.stderr)
    return 0


def _progress(total: int, desc: str, disable: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="ray", unit_scale=True, disable=disable, leave=False,
                file=sys.stderr)


def cmd_trace_dump(args) -> int:
    import numpy as np

    from .catalogue import load_scene
    from .rays import make_rays
    from .reference import EmbreeReference, compare_hits
    from .tracefile import save_trace
    from .traverse import build_accel, get_variant, run

    get_variant(args.variant)
    scene = load_scene(args.scene)
    t0 = time.perf_counter()
    accel = build_accel(scene, leaf_size=args.leaf_size)
    t_build = time.perf_counter() - t0
    ref = EmbreeReference(scene)
    w, h = args.resolution
    rays = make_rays(scene, args.rays, w, h, order=args.order, seed=args.seed, ao_samples=args.ao_samples,
                     reference=ref)
    with _progress(len(rays), f"{args.variant} {args.rays}", args.no_progress) as bar:
        res = run(args.variant, accel, rays, stack_entries=args.stack_entries, lds_layout=args.lds_layout,
                  progress=bar.update)
    path = save_trace(args.out, res, accel, rays, compress=args.compress)

    hits = int(np.count_nonzero(res.hits.tri >= 0))
    n = len(rays)
    print(f"scene        {scene.name}: {scene.n_triangles:,} triangles ({scene.n_degenerate:,} degenerate)")
    print(f"BVH          {accel.bvh.n_nodes:,} nodes, {accel.bvh.n_leaves:,} leaves, depth {accel.bvh.max_depth}, "
          f"built in {t_build:.2f} s")
    print(f"rays         {n:,} {rays.kind} ({'any hit' if rays.any_hit else 'closest hit'}, {args.order} order)")
    print(f"hits         {hits:,} ({hits / max(n, 1):.1%})")
    print(f"variant      {res.variant}: {res.seconds:.2f} s traced, {n / max(res.seconds, 1e-9) / 1e6:.2f} Mrays/s")
    print(f"events       {len(res.events):,} ({len(res.events) / max(n, 1):.1f} per ray, "
          f"{res.events.nbytes / 2**20:.1f} MiB)")
    print("per ray      " + "  ".join(f"{k} {v:.2f}" for k, v in res.events_per_ray_by_pc().items()))
    print(f"stack        max depth {int(res.max_stack.max(initial=0))} of {args.stack_entries} entries")
    if not args.no_check:
        cmp = compare_hits(res.hits, ref.intersect(rays), rays, scene.triangles)
        print(f"embree       {cmp.agree:,} of {cmp.n:,} agree" +
              (f", {cmp.ties} ties on shared edges" if cmp.ties else "") +
              (f", {cmp.n - cmp.agree - cmp.ties} DISAGREE" if cmp.n - cmp.agree - cmp.ties else ""))
    print(f"written      {path}")
    return 0


def _gpu_and_calibration(args):
    from cachemodel.hardware import load_hardware
    from cachemodel.timing import load_calibration

    return load_hardware(args.hw), load_calibration(args.calibration)


def cmd_simulate(args) -> int:
    from cachemodel.simulate import simulate, write_json
    from cachemodel.trace import read_trace

    gpu, cal = _gpu_and_calibration(args)
    trace = read_trace(args.trace)
    with _progress(trace.n_lanes, "simulate", args.no_progress) as bar:
        res = simulate(trace.program, trace.events, gpu, calibration=cal, chunk_lanes=args.chunk_lanes,
                       progress=bar.update)
    meta = trace.meta
    scene = meta.get("scene", {}).get("name", "?")
    rays = meta.get("rays", {}).get("kind", "?")
    print(f"trace        {args.trace}: scene {scene}, {rays} rays")
    print(res.report())
    if args.json:
        data = res.to_dict()
        data["trace"] = {"path": str(args.trace), "scene": meta.get("scene"), "rays": meta.get("rays")}
        if meta.get("stats"):
            data["traversal_stats"] = meta["stats"]  # the variant's own, e.g. ray-list length by depth
        write_json(args.json, data)
        print(f"written      {args.json}")
    return 0


def cmd_run(args) -> int:
    from cachemodel.simulate import write_json

    from .experiment import compare
    from .traverse import VARIANTS

    gpu, cal = _gpu_and_calibration(args)
    kinds = tuple(k.strip() for k in args.rays.split(",") if k.strip())
    for k in kinds:
        if k not in RAY_KINDS:
            raise CliError(f"unknown ray type {k!r}; choose from {', '.join(RAY_KINDS)}")
    variants = None if args.variants == "all" else [v.strip() for v in args.variants.split(",") if v.strip()]
    w, h = args.resolution
    n_var = len(VARIANTS) if variants is None else len(variants)
    with _progress(None, "trace + simulate", args.no_progress) as bar:
        cmp = compare(args.scene, variants=variants, kinds=kinds, resolution=(w, h), order=args.order,
                      seed=args.seed, ao_samples=args.ao_samples, stack_entries=args.stack_entries,
                      leaf_size=args.leaf_size, gpu=gpu, calibration=cal, chunk_lanes=args.chunk_lanes,
                      progress=bar.update)
    sc = cmp.accel.scene
    print(f"{sc.name}: {sc.n_triangles:,} triangles, BVH {cmp.accel.bvh.n_nodes:,} nodes; {gpu.name} model, "
          f"{w}x{h} {args.order} primary rays, {n_var} variants")
    print(cmp.text())
    if args.json:
        write_json(args.json, cmp.to_dict())
        print(f"written      {args.json}")
    return 0


def cmd_calibrate(args) -> int:
    from pathlib import Path

    from cachemodel.atomicio import atomic_write
    from cachemodel.hardware import load_hardware
    from cachemodel.simulate import simulate
    from cachemodel.timing import Calibration, fit_latency_scale

    from .catalogue import load_scene
    from .rays import make_rays
    from .traverse import build_accel, get_variant, run

    gpu = load_hardware(args.hw)
    variant = get_variant(args.variant).name
    scene = load_scene(args.scene)
    accel = build_accel(scene)
    w, h = args.resolution
    rays = make_rays(scene, "primary", w, h)
    with _progress(len(rays), "trace", args.no_progress) as bar:
        res = run(variant, accel, rays, progress=bar.update)
    sim = simulate(res.program, res.events, gpu, calibration=Calibration())
    k = fit_latency_scale(gpu, sim.memory, sim.occupancy, len(rays), args.measured)
    fitted = (f"{scene.name} sha256 {scene.sha256[:16]}, {w}x{h} scanline primary rays, {variant} "
              f"({res.params['stack_entries']} entries, {res.params['lds_layout']}), {gpu.name}, "
              f"simt-raycast {__import__('simt_raycast').__version__}")
    text = (f"# Written by `simt-raycast calibrate`: the timing model's one fitted constant.\n"
            f"latency_scale = {k!r}\nmeasured_mrays_per_s = {args.measured!r}\n"
            f"source = {_toml_str(args.source)}\nfitted_on = {_toml_str(fitted)}\n")
    out = Path(args.out)
    with atomic_write(out, "w") as f:
        f.write(text)
    print(f"uncalibrated {sim.timing.mrays_per_s:.1f} Mrays/s ({sim.timing.bound}-bound); "
          f"latency_scale {k:.4g} reproduces {args.measured} Mrays/s")
    print(f"written      {out}")
    return 0


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
