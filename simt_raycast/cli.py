"""The ``simt-raycast`` command line.

Every subcommand is a function of parsed arguments that returns an exit
status, and :func:`main` takes ``argv`` so tests call it in-process. Errors a
user can cause (an unknown scene, a bad resolution, a damaged trace file)
print one line on stderr and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import sys
import time
from pathlib import Path

from cachemodel.trace import TraceFormatError

RAY_KINDS = ("primary", "ao", "bounce1", "bounce2", "bounce3")
ORDERS = ("scanline", "tile8", "morton")
from .rays import DEFAULT_ORDER
from .rays import DEFAULT_RESOLUTION as _RESOLUTION

# The API's defaults, written as on the command line.
DEFAULT_RESOLUTION = f"{_RESOLUTION[0]}x{_RESOLUTION[1]}"
# run and table on a real scene: simt_raycast.experiment.REAL_SCENE_RESOLUTION (not imported: it loads Warp)
REAL_SCENE_RESOLUTION = "512x384"
_SCENE_RESOLUTION_HELP = (f"primary ray resolution WxH (default: {REAL_SCENE_RESOLUTION} for a catalogued or file "
                          "scene, 3 waves a wave slot of the 64-CU model; "
                          f"{DEFAULT_RESOLUTION} for a built-in one)")
DEFAULT_CHUNK_LANES = 1 << 16  # simt_raycast.experiment.DEFAULT_CHUNK_LANES (not imported: it loads Warp)


#: Help of every long command's --no-progress.
_NO_PROGRESS_HELP = ("no progress display (a bar with its ETA on a terminal; a plain line about once a minute when "
                     "stderr is redirected)")


class CliError(Exception):
    """A user error: reported as one line, exit status 2."""


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults in the help as a user types them; none shown where there is none (None, a flag)."""

    def _get_help_string(self, action):
        h = action.help or ""
        d = action.default
        if "default" in h or d is None or d is False or d is argparse.SUPPRESS or not action.option_strings:
            return h
        return h + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (the usage is in --help)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _resolution(text: str) -> tuple[int, int]:
    from .rays import parse_resolution  # the API's and the sweep planner's check: the same words everywhere

    try:
        return parse_resolution(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be at least {lo}, got {v}")
        return v
    return parse


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def check_output_path(path, option: str) -> Path:
    """Refuse, before any work, an output path that cannot be written; returns it as a Path.

    Raises:
        CliError: the path is a directory, lies under a regular file, or its
            folder cannot be written (checked by creating and removing a file).
    """
    import tempfile

    p = Path(path)
    if p.is_dir():
        raise CliError(f"{option} {p}: is a directory; give a file name")
    if p.exists() and not p.is_file():
        raise CliError(f"{option} {p}: exists and is not a regular file")
    folder = p.parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise CliError(f"{option} {p}: {folder} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".simt-raycast-probe.", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise CliError(f"{option} {p}: cannot write in {folder} ({exc.strerror or exc})") from None
    return p


def _add_scene_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scene and BVH")
    g.add_argument("--scene", default="bumpy",
                   help="built-in scene, catalogued scene name (see 'simt-raycast scenes') or mesh file path")
    g.add_argument("--leaf-size", type=_int_at_least(1), default=1, help="maximum triangles per BVH leaf")
    _add_scene_check_arg(g)


def _add_scene_check_arg(g) -> None:
    g.add_argument("--no-scene-check", action="store_true",
                   help="load a catalogued scene even if its file is not the published one (its SHA-256 differs "
                        "from SHA256SUMS): for a deliberately edited copy; same as SIMT_RAYCAST_NO_SCENE_CHECK=1")


def _add_ray_args(p: argparse.ArgumentParser, *, several: bool = False,
                  resolution_help: str = "primary ray resolution WxH", per_scene: bool = False) -> None:
    g = p.add_argument_group("rays")
    if several:
        g.add_argument("--rays", default="primary,ao,bounce1",
                       help=f"comma-separated ray types from {', '.join(RAY_KINDS)}")
    else:
        g.add_argument("--rays", choices=RAY_KINDS, default="primary", help="ray type")
    # per_scene: no default here, the scene's (see _scene_resolution)
    g.add_argument("--resolution", type=_resolution, default=None if per_scene else DEFAULT_RESOLUTION,
                   help=resolution_help)
    g.add_argument("--order", choices=ORDERS, default=DEFAULT_ORDER, help="dispatch order of primary rays")
    g.add_argument("--seed", type=_int_at_least(0), default=0, help="seed of AO and bounce sampling")
    g.add_argument("--ao-samples", type=_int_at_least(1), default=1, help="AO rays per primary hit")


def _add_variant_args(p: argparse.ArgumentParser) -> None:
    from .variants import VARIANTS

    g = p.add_argument_group("traversal")
    g.add_argument("--variant", default="stack-lds",
                   help=f"traversal variant: {', '.join(VARIANTS)} (or a Fury X measurement name)")
    _add_variant_params(g)


def _add_variant_params(g, *, lists: bool = False) -> None:
    """One option per parameter of the registered variants (``--stack-entries``, ...), from their Params.

    Each defaults to "not given": a variant that uses it takes its own default,
    and giving it to a run none of whose variants uses it is an error naming
    those that do. With ``lists`` (``run``, ``table``) a comma list of values
    (``--workgroup-size 64,128``) runs each variant that uses the parameter once
    per value: a row per variant and value.
    """
    from .variants import all_param_fields, users_of

    for name, f in all_param_fields().items():
        m = f.metadata
        users = users_of(name)
        default = m["none"] if f.default is None else f.default
        more = "; a comma list runs each value" if lists else ""
        one_of = f"; one of {', '.join(map(str, m['choices']))}" if m.get("choices") else ""
        help_ = f"{m['doc']} (variants: {', '.join(users)}; default: {default}{one_of}{more})"
        g.add_argument("--" + name.replace("_", "-"), dest=name, default=None, help=help_,
                       type=_param_value(name, f, lists))


def _param_value(name: str, f, lists: bool):
    """The argparse type of variant parameter ``name``: its value, or with ``lists`` a list of values."""
    m = f.metadata

    def one(text: str):
        if m["type"] is int:
            try:
                v = int(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        elif m["type"] is float:
            try:
                v = float(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        else:
            v = text
        if m.get("choices") and v not in m["choices"]:
            raise argparse.ArgumentTypeError(f"must be one of {', '.join(map(str, m['choices']))}, got {text!r}")
        if m.get("at_least") is not None and v < m["at_least"]:
            raise argparse.ArgumentTypeError(f"must be at least {m['at_least']}, got {v}")
        if m.get("at_most") is not None and v > m["at_most"]:
            raise argparse.ArgumentTypeError(f"must be at most {m['at_most']}, got {v}")
        return v

    def parse(text: str):
        parts = [x.strip() for x in text.split(",")]
        if len(parts) == 1:
            return one(parts[0])
        if not lists:
            raise argparse.ArgumentTypeError(f"takes one value here, got the list {text!r} (lists: run and table)")
        if any(not x for x in parts):
            raise argparse.ArgumentTypeError(f"an empty value in the list {text!r}")
        return list(dict.fromkeys(one(x) for x in parts))

    parse.__name__ = name  # argparse names the option's type in its messages
    return parse


def build_parser() -> argparse.ArgumentParser:
    fmt = _HelpFormatter
    parser = _Parser(prog="simt-raycast", formatter_class=fmt,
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
    g.add_argument("--chunk-lanes", type=_int_at_least(1), default=DEFAULT_CHUNK_LANES,
                   help="lanes traced at once and per chunk of the file (bounds memory)")
    g.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    p.set_defaults(func=cmd_trace_dump)

    p = sub.add_parser("simulate", formatter_class=fmt,
                       help="replay a trace file on a GPU model: SIMD efficiency, caches, timing")
    p.add_argument("trace", nargs="+", help="trace file(s) written by trace-dump")
    _add_hw_args(p)
    g = p.add_argument_group("timing")
    g.add_argument("--timing", choices=("event", "bound"), default="event",
                   help="event: per-CU event simulation; bound: the quick max-of-terms lower bound on time")
    g.add_argument("--sensitivity", action="store_true",
                   help="re-estimate with each uncertain constant at 0.5x and 2x: range of Mrays/s and, for "
                        "several traces, whether their order changes")
    _add_statistics_output(p, "the statistics")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("run", formatter_class=fmt,
                       help="the main job: trace every variant over several ray types and compare them")
    _add_scene_args(p)
    _add_ray_args(p, several=True, resolution_help=_SCENE_RESOLUTION_HELP, per_scene=True)
    g = p.add_argument_group("traversal")
    g.add_argument("--variants", default="all", help="comma-separated variants or measurement names, or 'all'")
    _add_variant_params(g, lists=True)
    _add_hw_args(p)
    g = p.add_argument_group("robustness")
    g.add_argument("--sensitivity", action="store_true",
                   help="also simulate every run under each uncertain constant's variation (latencies, bandwidth, "
                        "issue rates, the compiled instruction counts at 0.8x and 1.25x, the overhead hypothesis) "
                        "and trace it again in each configuration alternative (stack size and layout, workgroup "
                        "size), and print per ray type which orderings of the variants hold under all of them")
    _add_workers_arg(p.add_argument_group("where the runs run"))
    _add_statistics_output(p, "every run's statistics")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("calibrate", formatter_class=fmt,
                       help="fit the timing model's time scale to the Fury X measurement")
    p.add_argument("--scene", default="sponza", help="scene of the measurement")
    _add_scene_check_arg(p)
    p.add_argument("--resolution", type=_resolution, default="512x384",
                   help="primary ray resolution WxH of the fit (recorded in the calibration file)")
    p.add_argument("--order", choices=ORDERS, default="tile8", help="dispatch order of the fit's primary rays")
    p.add_argument("--variant", default="stack-lds", help="variant of the measurement")
    p.add_argument("--measured", type=_positive_float, default=53.8, help="measured Mrays/s (finite, > 0)")
    p.add_argument("--source", default="AMD Radeon R9 Fury X, singular_localStack kernel, primary rays of "
                   "Sponza (66,454 triangles): 53.8 Mrays/s (the measurement of the project design)",
                   help="provenance of the measurement")
    p.add_argument("--hw", default="fury-x", help="hardware preset or TOML file")
    p.add_argument("--out", default="calibration.toml", help="calibration file to write")
    p.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    p.set_defaults(func=cmd_calibrate)
    _add_study_parsers(sub, fmt)

    p = sub.add_parser("resources", formatter_class=fmt,
                       help="every variant's kernel resources, compiled for Fiji (gfx803) by clang's AMDGPU backend")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--write", action="store_true", help="compile every rendering now and rewrite the checked-in table")
    g.add_argument("--check", action="store_true", help="compile now and compare with the checked-in table (exit 1 "
                   "on a difference)")
    p.add_argument("--clang", default=None, help="clang executable (default: clang on PATH)")
    p.add_argument("--regions", nargs="?", const="all", metavar="VARIANTS",
                   help="also print the compiled instructions behind each traced pc, by class (comma-separated "
                        "variants, each with all its configurations' rows, or rows such as "
                        "'stack-lds[node_layout=bvh2-64]'; or all)")
    p.set_defaults(func=cmd_resources)
    for action in sub._choices_actions:  # each command's --help opens with what it does, as the list says
        cmd = sub.choices[action.dest]
        if cmd.description is None and action.help:
            cmd.description = action.help[0].upper() + action.help[1:] + "."
    return parser


def _add_statistics_output(p: argparse.ArgumentParser, what: str) -> None:
    """The output options of a command that prints statistics: ``--json`` (``what`` as JSON) and ``--no-progress``."""
    g = p.add_argument_group("output")
    g.add_argument("--json", metavar="OUT", help=f"also write {what} as JSON")
    g.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)


def _add_hw_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("GPU model")
    g.add_argument("--hw", default="fury-x", help="hardware preset (fury-x, rx-480) or a TOML file")
    g.add_argument("--calibration", metavar="FILE", help="timing calibration TOML (default: the shipped fit)")
    g.add_argument("--chunk-lanes", type=_int_at_least(1), default=DEFAULT_CHUNK_LANES,
                   help="lanes traced and simulated at once, rounded to whole dispatch rounds (bounds memory)")


def main(argv=None) -> int:
    """Run the command line; returns the exit status.

    Every error a user can cause ends in one line on stderr and status 2:
    bad arguments, scenes, trace files, hardware and calibration files,
    unwritable outputs (checked before the work), a lack of memory (refused up
    front with the figure where it can be known, else caught here).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    from .variants import StackOverflowError

    def fail(text: str) -> int:
        text = " ".join(str(text).splitlines())  # one line, whatever the message
        print(f"simt-raycast: error: {text}", file=sys.stderr)
        return 2

    from .catalogue import SCENE_CHECK_ENV_VAR

    saved = os.environ.get(SCENE_CHECK_ENV_VAR)
    if getattr(args, "no_scene_check", False):
        # through the environment, so that a sweep's worker processes (started from it) skip the check too
        os.environ[SCENE_CHECK_ENV_VAR] = "1"
    try:
        return args.func(args)
    except (CliError, TraceFormatError, ValueError, StackOverflowError) as exc:
        return fail(str(exc))
    except BrokenPipeError:
        # the reader of our output left (``| head``): not an error of ours; stop quietly, as other tools do
        with contextlib.suppress(OSError, ValueError, AttributeError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:
        where = exc.filename if exc.filename is not None else ""
        if exc.filename2 is not None:
            where = f"{where} -> {exc.filename2}"
        return fail(f"{where}: {exc.strerror}" if where and exc.strerror else str(exc) or type(exc).__name__)
    except MemoryError as exc:
        return fail(f"out of memory{(': ' + str(exc)) if str(exc) else ''}; use a lower resolution, fewer AO "
                    "samples or a smaller --chunk-lanes")
    except KeyboardInterrupt:
        print("simt-raycast: interrupted", file=sys.stderr)
        return 130
    finally:
        if saved is None:
            os.environ.pop(SCENE_CHECK_ENV_VAR, None)
        else:
            os.environ[SCENE_CHECK_ENV_VAR] = saved


def cmd_scenes(args) -> int:
    from .catalogue import SCENES_ENV_VAR, list_scenes, scene_dir, where_looked

    folder = scene_dir()
    for name in list_scenes():
        print(name)
    if folder is None:
        if os.environ.get(SCENES_ENV_VAR):
            why = f"{where_looked()} is not a folder"
        else:
            why = f"looked for {where_looked()}"
        print(f"(no scene folder, so only the built-in scenes: {why})", file=sys.stderr)
    return 0


def _progress(total, desc: str, disable: bool, unit: str = "ray"):
    """The command's progress display (see :mod:`simt_raycast.progress`): a bar, or a line a minute in a log."""
    from . import progress

    return progress.Progress(total, desc, unit=unit, disable=disable)


class _RunCount:
    """Counts finished runs (cells) into a progress display's words: ``table, 12 of 60 runs``.

    For a display counted in runs it is also the display's count.
    """

    def __init__(self, bar, what: str, total: int):
        self.bar, self.what, self.total, self.n = bar, what, int(total), 0

    def __call__(self, n: int = 1) -> None:
        self.n += int(n)
        self.bar.describe(f"{self.what}, {self.n} of {self.total} runs")
        if self.bar.unit == "run":
            self.bar.update(n)


def _workers_arg(text: str):
    """``--workers``: a count >= 1, or ``auto``."""
    if text == "auto":
        return None
    return _int_at_least(1)(text)


def _add_workers_arg(g) -> None:
    g.add_argument("--workers", type=_workers_arg, default=None, metavar="N",
                   help="worker processes running the runs concurrently (1: one after the other in this process; "
                        "default: one a core, as many as fit in memory); with --scheduler local, the LocalCluster's")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the runs as tasks on a Dask cluster: a scheduler's address (tcp://host:8786), or 'local' "
                        "for a LocalCluster of --workers processes (default: worker processes of this command)")
    g.add_argument("--cache", metavar="DIR",
                   help="results folder: a run with a result there is read back, not run again, and each run is "
                        "written there as it finishes (a sweep's folder works too; default: $SIMT_RAYCAST_CACHE, "
                        "else ~/.cache/simt-raycast)")
    g.add_argument("--no-cache", action="store_true", help="neither read nor write results")
    g.add_argument("--memory", type=_positive_float, default=None, metavar="GIB",
                   help="GiB this command and its worker processes may use together: runs whose estimates would "
                        "exceed it together do not run at the same time (default: 2, at most the machine's)")


def _ray_bound(kind: str, w: int, h: int, ao_samples: int) -> int:
    """The most rays a ray type can have: one a pixel, ``ao_samples`` for AO (fewer where rays miss)."""
    return w * h * (ao_samples if kind == "ao" else 1)


def cmd_trace_dump(args) -> int:
    import numpy as np

    from .catalogue import load_scene
    from .accel import build_accel
    from .experiment import check_memory
    from .rays import make_rays
    from .reference import reference_for, reference_hits
    from .tracefile import dump_trace
    from .variants import get_variant

    out = check_output_path(args.out, "--out")
    get_variant(args.variant).make_params(_variant_params(args))  # a parameter it does not use: refused now
    w, h = args.resolution
    check_memory(w, h, (args.rays,), ao_samples=args.ao_samples, slice_lanes=args.chunk_lanes)
    scene = load_scene(args.scene)
    t0 = time.perf_counter()
    accel = build_accel(scene, leaf_size=args.leaf_size)
    t_build = time.perf_counter() - t0
    ref = reference_for(scene)
    rays = make_rays(scene, args.rays, w, h, order=args.order, seed=args.seed, ao_samples=args.ao_samples,
                     reference=ref)
    ref_hits = None if args.no_check else reference_hits(ref, rays, args.chunk_lanes)
    with _progress(len(rays), f"{args.variant} {args.rays}", args.no_progress) as bar:
        dump = dump_trace(out, args.variant, accel, rays, compress=args.compress, chunk_lanes=args.chunk_lanes,
                          reference=ref_hits, progress=bar.update, **_variant_params(args))
    res = dump.traversal
    hits = int(np.count_nonzero(res.hits.tri >= 0))
    n = len(rays)
    print(f"scene        {scene.name}: {scene.n_triangles:,} triangles ({scene.n_degenerate:,} degenerate)")
    print(f"BVH          {accel.bvh.n_nodes:,} nodes, {accel.bvh.n_leaves:,} leaves, depth {accel.bvh.max_depth}, "
          f"built in {t_build:.2f} s")
    print(f"rays         {n:,} {rays.kind} ({'any hit' if rays.any_hit else 'closest hit'}, {args.order} order)")
    if not n:
        from .experiment import no_rays_note

        print(f"note         {no_rays_note(rays.kind, scene)}; the file holds an empty trace")
    print(f"hits         {hits:,} ({hits / max(n, 1):.1%})")
    rate = f"{n / max(res.seconds, 1e-9) / 1e6:.2f} Mrays/s" if n else "no rate"
    print(f"variant      {res.variant}: {res.seconds:.2f} s traced, {rate}")
    print(f"events       {res.n_events:,} ({res.n_events / max(n, 1):.1f} per ray, "
          f"{res.n_events * 15 / 2**20:.1f} MiB)")
    print("per ray      " + "  ".join(f"{k} {v:.2f}" for k, v in dump.events_per_ray_by_pc().items()))
    if "stack_entries" in res.params:
        spill = int(res.params.get("global_stack_entries", 0))
        room = (f"{res.params['stack_entries']} LDS slots and {spill} global entries" if spill else
                f"{res.params['stack_entries']} entries")
        print(f"stack        max depth {int(res.max_stack.max(initial=0))} with {room}")
    if dump.check is not None:
        cmp = dump.check
        print(f"embree       {cmp.agree:,} of {cmp.n:,} agree" +
              (f", {cmp.ties} ties on shared edges" if cmp.ties else "") +
              (f", {cmp.grazes} grazes at silhouette edges" if cmp.grazes else "") +
              (f", {cmp.n_unexplained} DISAGREE" if cmp.n_unexplained else ""))
    print(f"written      {out}")
    return 0


def _gpu_and_calibration(args):
    from cachemodel.timing import load_calibration

    if args.calibration is not None:
        _check_calibration_file(args.calibration)
    return _hardware(args.hw), load_calibration(args.calibration)


def _hardware(name_or_path):
    """The GPU of ``--hw``; an error in a TOML file names the file."""
    from cachemodel.hardware import load_hardware
    from cachemodel.simulate import check_state_memory

    if Path(name_or_path).is_dir():
        raise CliError(f"--hw {name_or_path}: is a directory, not a TOML file")
    try:
        gpu = load_hardware(name_or_path)
        check_state_memory(gpu)  # hardware too large to simulate: refused now, before the scene is even loaded
        return gpu
    except UnicodeDecodeError:
        raise CliError(f"--hw {name_or_path}: not UTF-8 text") from None
    except ValueError as exc:
        text = str(exc)
        raise CliError(text if str(name_or_path) in text else f"--hw {name_or_path}: {text}") from None


def _check_calibration_file(path) -> None:
    """Refuse a --calibration that is a directory, in the option's words (load_calibration checks the rest)."""
    p = Path(path)
    if p.is_dir():
        raise CliError(f"--calibration {p}: is a directory, not a TOML file")


def cmd_simulate(args) -> int:
    from cachemodel.sensitivity import sensitivity
    from cachemodel.simulate import Simulator, write_json
    from cachemodel.trace import open_trace

    from .tracefile import check_variant
    from .variants import variant_stats

    from .experiment import dispatch_fill, underfill_warning

    js = check_output_path(args.json, "--json") if args.json else None
    gpu, cal = _gpu_and_calibration(args)
    results, runs, fills = [], [], []
    for path in args.trace:
        with open_trace(path) as reader:
            check_variant(reader.meta, reader.program, str(path))
            sim = Simulator(reader.program, gpu, calibration=cal, timing=args.timing)
            step = max(1, args.chunk_lanes // sim.lanes_per_chunk) * sim.lanes_per_chunk
            _check_simulate_memory(reader, step)
            with _progress(reader.n_lanes, "simulate", args.no_progress) as bar:
                for ev in reader.iter_lanes(step):
                    sim.feed(ev)
                    bar.update(ev.n_lanes)
            res = sim.result()
            meta = reader.meta
            program = reader.program
        scene = meta.get("scene", {}).get("name", "?")
        rays = meta.get("rays", {}).get("kind", "?")
        print(f"trace        {path}: scene {scene}, {rays} rays")
        print(res.report())
        vstats = variant_stats(res.program, res)
        if "treelets_per_wave" in vstats:
            print(f"treelets          {vstats['treelets_per_wave']:.2f} passes per wave with "
                  f"{vstats['lanes_per_treelet']:.1f} lanes each; {vstats['treelets_worked_per_wave']:.2f} with "
                  f"work, {vstats['lanes_working_per_treelet']:.1f} lanes working in each")
        data = res.to_dict()
        data["trace"] = {"path": str(path), "scene": meta.get("scene"), "rays": meta.get("rays")}
        data["variant_stats"] = dict(meta.get("stats", {}), **vstats)
        data["dispatch"] = dispatch_fill(res)
        results.append(data)
        runs.append((path, program))
        fills.append((f"{res.program.name} {rays} ({path})", data["dispatch"]))
    warning = underfill_warning(fills, gpu.name)
    _warn(warning)
    sens = None
    empty = [path for (path, _), d in zip(runs, results) if not d["rays"]]
    if args.sensitivity and empty:
        # a rate of no rays cannot vary: such traces are left out of the comparison, and said so
        print(f"\nsensitivity: left out {', '.join(map(str, empty))}: no rays", file=sys.stderr)
        runs = [run for run, d in zip(runs, results) if d["rays"]]
    if args.sensitivity and runs:
        labels = _trace_labels([p for p, _ in runs], [prog for _, prog in runs])

        def chunks(path):
            # every variation re-reads the file chunk by chunk: memory stays bounded
            def read(step):
                with open_trace(path) as reader:
                    yield from reader.iter_lanes(step)
            return read

        from cachemodel.sensitivity import variations

        n_sims = len(runs) * (1 + len(variations(cal)))
        with _progress(n_sims, "sensitivity", args.no_progress, unit="simulation") as bar:
            sens = sensitivity([(lab, prog, chunks(path)) for lab, (path, prog) in zip(labels, runs)], gpu, cal,
                               timing=args.timing, chunk_lanes=args.chunk_lanes, progress=lambda _: bar.update(1))
        print()
        print(sens.report())
    if js is not None:
        out = results[0] if len(results) == 1 else {"runs": results}
        if warning:
            out = {**out, "warnings": [warning]}
        if sens is not None:
            out = {**out, "sensitivity": sens.to_dict()}
        write_json(js, out)
        print(f"written      {js}")
    return 0


def _trace_labels(paths, programs) -> list:
    """Short unique labels for traces: the variant, made unique with the file name where needed."""
    names = [p.name for p in programs]
    if len(set(names)) == len(names):
        return names
    return [f"{n} ({Path(p).name})" for n, p in zip(names, paths)]


def _check_simulate_memory(reader, step: int) -> None:
    """Refuse, before the work, a --chunk-lanes whose slices (and the file's chunks) the machine cannot hold."""
    from cachemodel.host import machine_memory_bytes

    from .footprint import BYTES_PER_SLICE_LANE

    biggest = max((hi - lo for lo, hi, _ in reader.chunks), default=0)
    lanes = min(step, reader.n_lanes) + biggest
    need = BYTES_PER_SLICE_LANE * lanes
    if need > machine_memory_bytes():
        raise CliError(f"simulating {reader.path} in slices of {step:,} lanes would need about "
                       f"{need / 2**30:.1f} GiB, more than this machine's {machine_memory_bytes() / 2**30:.1f} GiB; "
                       "use a smaller --chunk-lanes")


def _scene_resolution(args, scene) -> tuple[int, int]:
    """``--resolution``, or the scene's default one (run and table)."""
    if args.resolution is not None:
        return args.resolution
    from .experiment import default_resolution

    return default_resolution(scene)


def _warn(line: str | None) -> None:
    if line:
        print(f"simt-raycast: warning: {line}", file=sys.stderr)


def cmd_run(args) -> int:
    from .variants import VARIANTS, get_variant, split_params

    js = check_output_path(args.json, "--json") if args.json else None
    gpu, cal = _gpu_and_calibration(args)
    kinds = tuple(k.strip() for k in args.rays.split(",") if k.strip())
    if not kinds:
        raise CliError("--rays names no ray type")
    for k in kinds:
        if k not in RAY_KINDS:
            raise CliError(f"unknown ray type {k!r}; choose from {', '.join(RAY_KINDS)}")
    variants = None if args.variants == "all" else [v.strip() for v in args.variants.split(",") if v.strip()]
    if variants is not None:
        if not variants:
            raise CliError("--variants names no variant")
        # a variant named twice, or by its name and a measurement alias, is one run
        variants = list(dict.fromkeys(get_variant(v).name for v in variants))
    kinds = tuple(dict.fromkeys(kinds))
    w, h = _scene_resolution(args, args.scene)
    n_var = len(VARIANTS) if variants is None else len(variants)
    split_params(list(VARIANTS) if variants is None else variants, _variant_params(args))  # refused before work
    if args.sensitivity:
        return _run_sensitivity(args, js, gpu, cal, variants, kinds, w, h, n_var)
    return _run_cells_command(args, js, gpu, cal, variants, kinds, w, h, n_var)


def _run_sensitivity(args, js, gpu, cal, variants, kinds, w, h, n_var) -> int:
    """``run --sensitivity``: every run simulated under each variation (see
    :func:`~simt_raycast.experiment.sensitivity_study`)."""
    from cachemodel.simulate import write_json

    from .experiment import check_memory, configurations, sensitivity_study
    from .variants import VARIANTS

    check_memory(w, h, kinds, ao_samples=args.ao_samples, n_variants=n_var, keep_per_ray=False,
                 slice_lanes=args.chunk_lanes, gpu=gpu)
    names = list(VARIANTS) if variants is None else variants
    if any(isinstance(v, list) for v in _variant_params(args).values()):
        raise CliError("--sensitivity tries each parameter's alternatives itself; give a parameter one value")
    fixed = _variant_params(args)
    n_cfg = sum(1 for p, _ in configurations(names) if p not in fixed)
    with _progress(None, "sensitivity: trace + simulate", args.no_progress) as bar:
        cmp, sens = sensitivity_study(args.scene, variants=names, kinds=kinds, resolution=(w, h), order=args.order,
                                      seed=args.seed, ao_samples=args.ao_samples, leaf_size=args.leaf_size,
                                      gpu=gpu, calibration=cal, chunk_lanes=args.chunk_lanes,
                                      progress=bar.update, **fixed)
    print(f"sensitivity: every run simulated under each constant's variation and traced again in {n_cfg} "
          "configuration alternatives", file=sys.stderr)
    sc = cmp.accel.scene
    print(f"{sc.name}: {sc.n_triangles:,} triangles, BVH {cmp.accel.bvh.n_nodes:,} nodes; {gpu.name} model, "
          f"{w}x{h} pixels in {args.order} order, {n_var} variant{'' if n_var == 1 else 's'}")
    print(cmp.text())
    _warn(cmp.underfill_warning())
    for kind, sk in (sens or {}).items():
        print(f"\n{kind} rays: " + sk.report())
    if js is not None:
        from .variants import variant_stats

        data = cmp.to_dict()
        for d, r in zip(data["runs"], cmp.runs):  # per-variant statistics of the traversal and the replay
            d["variant_stats"] = dict(r.stats, **variant_stats(r.sim.program, r.sim))
        data["sensitivity"] = {kind: sk.to_dict() for kind, sk in sens.items()}
        write_json(js, data)
        print(f"written      {js}")
    return 0


def _run_cells_command(args, js, gpu, cal, variants, kinds, w, h, n_var) -> int:
    """``run`` without ``--sensitivity``: its cells read from the cache or computed (locally or on Dask)."""
    from cachemodel.simulate import write_json

    from .cellcache import lookup, run_records
    from .experiment import plan_cells, rows_text, underfill_warning

    cache = _cell_cache(args)
    plan = plan_cells(args.scene, variants=variants, kinds=kinds, resolution=(w, h), order=args.order, seed=args.seed,
                      ao_samples=args.ao_samples, leaf_size=args.leaf_size, gpu=gpu, calibration=cal,
                      chunk_lanes=args.chunk_lanes, keep_per_ray=False,
                      machine_memory=args.scheduler in (None, "local"), **_variant_params(args))
    found = lookup(plan.cells, cache, log=_say)
    try:
        with _cells_progress(args, plan.cells, found[1], "trace + simulate") as (bar, on_record, on_ray_set):
            records = run_records(plan.cells, cache=cache, workers=args.workers, scheduler=args.scheduler,
                                  progress=bar.update, on_ray_set=on_ray_set, on_record=on_record, log=_say,
                                  workspace=_workspace([plan]), found=found, memory=_memory_arg(args))
    except KeyboardInterrupt:
        return _interrupted("run", cache)
    sc = plan.scene
    print(f"{sc.name}: {sc.n_triangles:,} triangles, BVH {plan.accel.bvh.n_nodes:,} nodes; {gpu.name} model, "
          f"{w}x{h} pixels in {args.order} order, {n_var} variant{'' if n_var == 1 else 's'}")
    print(rows_text([r["row"] for r in records], sc))
    warning = underfill_warning(((f"{r['variant']} {r['kind']}", r["fill"]) for r in records), gpu.name)
    _warn(warning)
    if js is not None:
        data = {"scene": {"name": sc.name, "sha256": sc.sha256}, "hardware": gpu.name, "resolution": [w, h],
                # per run its statistics, Embree check, dispatch, and the variant's statistics of the
                # traversal and the replay
                "runs": [dict(r["sim"], rays_kind=r["kind"], setting=r["setting"], embree=r["embree"],
                              dispatch=r["fill"], variant_stats=r["variant_stats"]) for r in records]}
        if warning:
            data["warnings"] = [warning]
        write_json(js, data)
        print(f"written      {js}")
    return 0


def _interrupted(command: str, cache) -> int:
    """One line for a Ctrl-C of ``run`` or ``table``: what is kept, and how to go on."""
    kept = (f"; the runs finished so far are kept in {cache.folder} (run the same command again to compute the rest)"
            if cache is not None else "")
    print(f"simt-raycast: {command} interrupted{kept}", file=sys.stderr)
    return 130


def _memory_arg(args):
    """``--memory`` in bytes, or None (the default budget)."""
    return None if args.memory is None else int(args.memory * 2**30)


def _say(line: str) -> None:
    print(f"simt-raycast: {line}", file=sys.stderr)


def _cell_cache(args):
    """The results folder of ``--cache`` (default: the user's cache directory), or None for ``--no-cache``."""
    from .cellcache import CellCache, default_cache_dir

    if args.no_cache:
        return None
    return CellCache(args.cache or default_cache_dir())


def _workspace(plans):
    from .table import plans_workspace

    return plans_workspace(plans)


@contextlib.contextmanager
def _cells_progress(args, specs, todo, what: str):
    """A progress display of the cells to run (``todo``): rays, with the runs finished in its words.

    Yields ``(bar, on_record, on_ray_set)`` for :func:`~simt_raycast.cellcache.run_records`: the total
    is every cell's ray bound, corrected to each ray set's size as it is made (rays that miss make
    no AO or bounce ray).
    """
    bound = [_ray_bound(s.kind, *s.resolution, s.ao_samples) for s in specs]
    per_set: dict = {}
    for i in todo:
        per_set[specs[i].rayset_key] = per_set.get(specs[i].rayset_key, 0) + 1
    n = len(todo)
    with _progress(sum(bound[i] for i in todo), f"{what}, 0 of {n} runs", args.no_progress) as bar:
        runs = _RunCount(bar, what, n)
        corrected: set = set()

        def on_record(i, _rec, cached):
            if not cached:
                runs()

        def on_ray_set(kind, n_rays):
            # a ray set of that kind not corrected yet (every scene's sets of a kind have one bound)
            s = next((s for s in (specs[i] for i in todo) if s.kind == kind and s.rayset_key not in corrected), None)
            if s is not None:
                corrected.add(s.rayset_key)
                bar.add_total(per_set[s.rayset_key] * (n_rays - _ray_bound(kind, *s.resolution, s.ao_samples)))

        yield bar, on_record, on_ray_set


def cmd_calibrate(args) -> int:
    from cachemodel.calibrate import check_measurement, fit_overhead, fit_time_scale
    from cachemodel.timing import Calibration

    from .catalogue import load_scene
    from .rays import make_rays
    from .accel import build_accel
    from .variants import get_variant, run

    measured = check_measurement(args.measured)
    out = check_output_path(args.out, "--out")
    gpu = _hardware(args.hw)
    variant = get_variant(args.variant).name
    scene = load_scene(args.scene)
    accel = build_accel(scene)
    w, h = args.resolution
    rays = make_rays(scene, "primary", w, h, order=args.order)
    with _progress(len(rays), "trace", args.no_progress) as bar:
        res = run(variant, accel, rays, progress=bar.update)
    # the fits simulate the run repeatedly: its events stay in memory (a one-off command)
    scale, uncalibrated = fit_time_scale(res.program, res.events, gpu, measured)
    overhead, predicted, _ = fit_overhead(res.program, res.events, gpu, measured)
    config = ", ".join(f"{k} {res.params[k]}" for k in ("stack_entries", "global_stack_entries", "lds_layout",
                                                          "node_layout", "triangle_layout") if k in res.params)
    fitted = (f"{scene.name} sha256 {scene.sha256[:16]}, {w}x{h} {args.order} primary rays, {variant} "
              f"({config}), {gpu.name}, event model, simt-raycast {__import__('simt_raycast').__version__}")
    cal = Calibration(time_scale=scale, measured_mrays_per_s=measured, source=args.source, fitted_on=fitted,
                      resolution=f"{w}x{h}", order=args.order, alternative_overhead_ops=overhead)
    cal.save(out, comments={
        "": "Written by `simt-raycast calibrate`: the event timing model's one fitted constant,\n"
            "measured frame time over simulated frame time (it scales every run alike).",
        "alternative_overhead_ops": "The other hypothesis, for the sensitivity run only: the gap as operations "
                                    "every wave\ninstruction issues beyond those its program declares (with "
                                    "time_scale 1).",
        "overhead_simd_share": "ASSUMPTION, not fitted: the VALU share of that overhead (the rest only takes the "
                               "wave's turns)",
        "overhead_ops": "Not fitted: overhead operations applied in the simulation itself (0: none, the time-scale "
                        "model);\na user who chooses the overhead model sets it, e.g. to alternative_overhead_ops "
                        "with time_scale 1.",
    })
    print(f"uncalibrated {uncalibrated:.1f} Mrays/s; time_scale {scale:.4g} reproduces the measured {measured} "
          f"on {w}x{h} {args.order} primary rays (the overhead hypothesis: {overhead:.4g} operations a wave "
          f"instruction, {predicted:.2f} Mrays/s)")
    print(f"written      {out}")
    return 0


def _add_study_parsers(sub, fmt) -> None:
    """The study commands: table, picture, sweep."""
    from .tablecell import METRICS

    p = sub.add_parser("table", formatter_class=fmt,
                       help="the measurements' layout: per scene, variants by total and each ray type")
    g = p.add_argument_group("grid")
    g.add_argument("--scenes", default="bumpy", help="comma-separated scenes (names or mesh paths)")
    g.add_argument("--variants", default="all", help="comma-separated variants or measurement names, or 'all'")
    g.add_argument("--rays", default=",".join(RAY_KINDS), help="comma-separated ray types, in column order")
    g.add_argument("--resolution", type=_resolution, default=None, help=_SCENE_RESOLUTION_HELP)
    g.add_argument("--order", choices=ORDERS, default=DEFAULT_ORDER, help="dispatch order of primary rays")
    g.add_argument("--seed", type=_int_at_least(0), default=0, help="seed of AO and bounce sampling")
    g.add_argument("--ao-samples", type=_int_at_least(1), default=1, help="AO rays per primary hit")
    g.add_argument("--leaf-size", type=_int_at_least(1), default=1, help="maximum triangles per BVH leaf")
    _add_scene_check_arg(g)
    g = p.add_argument_group("traversal")
    _add_variant_params(g, lists=True)
    _add_hw_args(p)
    _add_workers_arg(p.add_argument_group("where the runs run"))
    g = p.add_argument_group("output")
    g.add_argument("--metric", default=None,
                   help=f"comma-separated metrics from {', '.join(METRICS)}, or 'all' (default: mrays_per_s for "
                        "text and md, all for csv and json)")
    g.add_argument("--format", choices=("text", "md", "csv", "json"), default="text", help="output format")
    g.add_argument("--out", help="write the table to this file instead of printing it")
    g.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("picture", formatter_class=fmt,
                       help="per-pixel picture of a run: nodes, triangles, SIMD efficiency of its wave, L1 misses")
    _add_scene_args(p)
    _add_ray_args(p)
    g = p.add_argument_group("traversal")
    g.add_argument("--variant", default="stack-lds",
                   help="variant, or two comma-separated variants drawn side by side on one colour scale")
    _add_variant_params(g)
    _add_hw_args(p)
    g = p.add_argument_group("output")
    from .plots import PIXEL_METRICS

    g.add_argument("--metric", choices=tuple(PIXEL_METRICS), default="nodes", help="what each pixel shows")
    g.add_argument("--out", required=True, help="PNG file to write")
    g.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    p.set_defaults(func=cmd_picture)

    p = sub.add_parser("sweep", formatter_class=fmt,
                       help="run a parameter grid from a TOML file as independent tasks on dask.distributed")
    p.add_argument("spec", help="sweep file (TOML; see the README's Studies section)")
    p.add_argument("--out", help="results folder (default: the sweep file's name without .toml, + '.results')")
    p.add_argument("--scheduler", help="address of an existing Dask scheduler, e.g. tcp://host:8786 "
                   "(default: a LocalCluster on this machine)")
    p.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: one a core)")
    p.add_argument("--in-process", action="store_true",
                   help="one worker thread inside this process (no worker processes to start; small sweeps)")
    p.add_argument("--dry-run", action="store_true", help="list the grid's cells and which are done; run nothing")
    _add_scene_check_arg(p)
    p.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    p.set_defaults(func=cmd_sweep)


def _split(text: str) -> list:
    return [x.strip() for x in text.split(",") if x.strip()]


def _variant_params(args) -> dict:
    """The variant parameters given on the command line (``--stack-entries``, ...), by keyword."""
    from .variants import all_param_fields

    return {k: getattr(args, k) for k in all_param_fields() if getattr(args, k, None) is not None}


def cmd_table(args) -> int:
    from cachemodel.atomicio import atomic_write

    from .table import check_metrics
    from .tablecell import METRICS
    from .variants import VARIANTS, get_variant, split_params

    out = check_output_path(args.out, "--out") if args.out else None
    gpu, cal = _gpu_and_calibration(args)
    scenes = list(dict.fromkeys(_split(args.scenes)))  # a name given twice is one block, traced once
    kinds = list(dict.fromkeys(_split(args.rays)))
    for k in kinds:
        if k not in RAY_KINDS:
            raise CliError(f"unknown ray type {k!r}; choose from {', '.join(RAY_KINDS)}")
    if not scenes or not kinds:
        raise CliError("--scenes and --rays need at least one entry each")
    variants = list(VARIANTS) if args.variants == "all" else list(
        dict.fromkeys(get_variant(v).name for v in _split(args.variants)))  # an alias and its name: one row
    if not variants:
        raise CliError("--variants names no variant")
    metrics = None if args.metric is None else (list(METRICS) if args.metric == "all" else _split(args.metric))
    if metrics is not None:
        check_metrics(metrics)
    split_params(variants, _variant_params(args))  # a parameter none of the variants uses: refused before work
    from .cellcache import lookup, run_records
    from .table import plan_table, table_of, table_resolutions

    cache = _cell_cache(args)
    plans = plan_table(scenes, variants=variants, kinds=kinds, resolution=args.resolution, gpu=gpu, calibration=cal,
                       machine_memory=args.scheduler in (None, "local"), order=args.order, seed=args.seed,
                       ao_samples=args.ao_samples, leaf_size=args.leaf_size, chunk_lanes=args.chunk_lanes,
                       **_variant_params(args))
    specs = [c for p in plans for c in p.cells]
    found = lookup(specs, cache, log=_say)
    try:
        with _cells_progress(args, specs, found[1], "table") as (bar, on_record, on_ray_set):
            records = run_records(specs, cache=cache, workers=args.workers, scheduler=args.scheduler,
                                  progress=bar.update, on_ray_set=on_ray_set, on_record=on_record, log=_say,
                                  workspace=_workspace(plans), found=found, memory=_memory_arg(args))
    except KeyboardInterrupt:
        return _interrupted("table", cache)
    # resolution None: each scene's own (512x384 for a real scene, 256x192 for a built-in one)
    table = table_of(plans, records, gpu, table_resolutions(scenes, args.resolution))
    text = table.format(args.format, metrics)
    _warn(table.underfill_warning())
    if out is not None:
        with atomic_write(out, "w") as f:
            f.write(text if text.endswith("\n") else text + "\n")
        print(f"written      {out}")
    else:
        print(text.rstrip("\n"))
    return 0


def cmd_picture(args) -> int:
    from .plots import save_pixel_picture
    from .variants import get_variant, split_params

    try:  # an optional dependency (extra "plot"): say so before any work, not with a traceback after it
        import matplotlib  # noqa: F401
    except ImportError:
        raise CliError("picture needs matplotlib, which is not installed: pip install 'simt-raycast[plot]' "
                       "(or pip install matplotlib)") from None
    out = check_output_path(args.out, "--out")
    if out.suffix.lower() != ".png":
        raise CliError(f"--out {out}: the picture is a PNG; give a file name ending in .png")
    gpu, cal = _gpu_and_calibration(args)
    variants = _split(args.variant)
    if not 1 <= len(variants) <= 2:
        raise CliError(f"--variant takes one variant or two separated by a comma, got {args.variant!r}")
    for v in variants:
        get_variant(v)
    split_params(variants, _variant_params(args))  # a parameter neither variant uses: refused before work
    w, h = args.resolution
    bound = _ray_bound(args.rays, w, h, args.ao_samples)
    with _progress(len(variants) * bound, "trace + simulate", args.no_progress) as bar:
        path = save_pixel_picture(out, args.scene, variants, kind=args.rays, metric=args.metric,
                                  resolution=(w, h), order=args.order, seed=args.seed, ao_samples=args.ao_samples,
                                  leaf_size=args.leaf_size, gpu=gpu, calibration=cal, chunk_lanes=args.chunk_lanes,
                                  progress=bar.update,
                                  on_ray_set=lambda _kind, n: bar.add_total(len(variants) * (n - bound)),
                                  **_variant_params(args))
    print(f"written      {path}")
    return 0


def cmd_sweep(args) -> int:
    from .sweep import describe_inputs, load_sweep, run_sweep

    spec = load_sweep(args.spec)
    out = args.out
    if out is None:
        from pathlib import Path

        p = Path(args.spec)
        out = p.with_name(p.stem + ".results")

    def failed(inputs, error):  # as each cell fails, one line: which cell, and why
        print(f"simt-raycast: cell failed: {describe_inputs(inputs)}: {error}", file=sys.stderr, flush=True)

    try:
        summary = run_sweep(spec, out, scheduler=args.scheduler, workers=args.workers, in_process=args.in_process,
                            dry_run=args.dry_run, progress=not args.no_progress, log=print, on_failure=failed)
    except KeyboardInterrupt:
        print(f"simt-raycast: sweep interrupted; the results written so far are kept in {out} "
              "(run the same command again to compute the rest)", file=sys.stderr)
        return 130
    return 0 if not summary.failed else 1


def cmd_resources(args) -> int:
    from kernels.resources import TABLE_PATH, diff_tables, format_table

    from .variants import resources

    if args.write:
        table = resources.write_table(clang=args.clang)
        print(f"written      {TABLE_PATH}")
    elif args.check:
        table = resources.load_table()
        fresh = resources.measure_all(args.clang)
        diffs = diff_tables(table, fresh)
        if diffs:
            print(f"the table differs from a fresh compile ({fresh['provenance']['clang_version']} now, "
                  f"{table['provenance']['clang_version']} in the table):")
            print("\n".join("  " + d for d in diffs))
            return 1
        print("the table matches a fresh compile")
    else:
        table = resources.load_table()
    print(format_table(table))
    if args.regions:
        from kernels.resources import format_regions

        from .variants import get_variant

        names = None
        if args.regions != "all":
            # a row of the table (variant[param=value,...]), or a variant: all its configurations' rows
            names = []
            for given in re.findall(r"[^,\[]+(?:\[[^\]]*\])?", args.regions):
                given = given.strip()
                if given in table["variants"] and "[" in given:
                    names.append(given)
                    continue
                v = get_variant(given).name
                names += [n for n in table["variants"] if n == v or n.startswith(v + "[")]
        print()
        print(format_regions(table, names))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
