"""Parameter sweeps: a grid from a TOML file, run as independent tasks on dask.distributed.

A sweep file names the grid. Every list is an axis; the grid is their product::

    scenes = ["bumpy"]                    # names or mesh paths
    variants = ["stack-lds", "stack-global"]   # or "all"
    rays = ["primary", "bounce1"]
    resolution = "128x96"                 # or a list of them (default 256x192, as simt-raycast run on a built-in scene)
    order = "tile8"                       # also: seed, ao_samples (scalars or lists)
    hardware = "fury-x"                   # the base GPU: a preset or a TOML file

    [hardware_params]                     # GpuConfig fields, nested ones by dotted name
    l1.size_bytes = [8192, 16384, 32768]
    cus = 64

    [kernel]                              # keyword parameters of compare() / the variants' runners
    stack_entries = [32, 64]

Each cell (one scene, variant, ray type and setting of every parameter) is a
task that loads the scene, traces and simulates on the worker that runs it
(traces never travel between workers) and returns a few numbers. The client
writes each result atomically as it completes, to ``OUT/cells/KEY.json``,
where ``KEY`` hashes the cell's inputs: the scene's SHA-256, the variant,
ray set, the full hardware description and calibration, the kernel
parameters and the code version. Rerunning a sweep, interrupted or extended,
computes only the cells whose file is missing. ``OUT/results.csv`` (and
``results.parquet`` when pyarrow is installed) is the tidy table: one row a
cell, its inputs and its metrics as columns.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from . import cellcache as _cellcache
from .daskclient import ClusterError, connect

#: Top-level keys of a sweep file and their defaults, those of ``simt-raycast run`` and ``compare()``
#: (each may also be a list: an axis).
RAY_SETTINGS = {"resolution": "256x192", "order": "tile8", "seed": 0, "ao_samples": 1}

#: compare()'s own keyword parameters that a [kernel] table may set beside the variants' parameters.
BUILD_PARAMS = {"leaf_size": 1, "chunk_lanes": 1 << 16}

#: Metrics of a cell's result, in column order (the cell cache's, shared with ``run`` and ``table``).
RESULT_COLUMNS = _cellcache.RESULT_COLUMNS


class SweepError(ValueError):
    """A sweep file or grid that cannot run; the message names the entry."""


@dataclass(frozen=True)
class SweepCell:
    """One task of a sweep.

    Attributes:
        inputs: the cell's inputs, flat: scene, scene_sha256, variant, rays, the ray settings,
            hardware (the base), ``hw.<field>`` overrides, kernel parameters.
        key: hash of every input that decides the result (see the module docstring).
        task: what the worker needs to run it (scene source, overrides, kernel parameters).
    """

    inputs: dict
    key: str
    task: dict


@dataclass
class SweepSpec:
    """A parsed sweep file."""

    name: str
    scenes: list
    variants: list
    rays: list
    settings: dict  #: ray settings name -> list of values
    hardware: str
    calibration: str | None
    hardware_params: dict  #: dotted GpuConfig field -> list of values
    kernel: dict  #: keyword parameter -> list of values
    base_dir: Path = field(default_factory=Path.cwd)

    def cells(self, check_memory: bool = True) -> list:
        """Expand the grid (scenes x variants x rays x settings x hardware x kernel), checking every cell.

        The checks are the command line's own (``--resolution``, the hardware and memory checks of
        ``simt-raycast run``), so a cell the command line would refuse at once is refused here,
        before any task starts, not on a worker.

        Args:
            check_memory: refuse a cell whose estimated memory (``compare``'s estimate, hardware
                state included) exceeds this machine's: right for a LocalCluster, whose workers
                share it; a remote cluster's workers check their own when the cell runs.

        Raises:
            SweepError: an unknown scene, variant, ray type or hardware field, a hardware
                combination the model rejects or cannot hold, a bad resolution, order, seed or AO
                count, a kernel parameter a variant refuses, or a cell too large for this
                machine (the message names it).
        """
        from cachemodel.hardware import load_hardware
        from cachemodel.simulate import check_state_memory
        from cachemodel.timing import load_calibration

        from .experiment import check_memory as check_cell_memory

        from .catalogue import load_scene
        from .rays import RAY_KINDS
        from .variants import VARIANTS, get_variant

        scenes, loaded = [], []
        for s in self.scenes:
            src = self._path_or_name(s)
            try:
                sc = load_scene(src)
            except (ValueError, FileNotFoundError) as exc:
                raise SweepError(f"sweep {self.name}: scene {s!r}: {exc}") from None
            scenes.append((sc.name, src, sc.sha256))
            loaded.append(sc)
        variants = list(VARIANTS) if self.variants == ["all"] else []
        if not variants:
            try:
                variants = list(dict.fromkeys(get_variant(v).name for v in self.variants))
            except ValueError as exc:
                raise SweepError(f"sweep {self.name}: {exc}") from None
        for k in self.rays:
            if k not in RAY_KINDS:
                raise SweepError(f"sweep {self.name}: unknown ray type {k!r}; choose from {', '.join(RAY_KINDS)}")
        try:
            base = load_hardware(self._path_or_name(self.hardware))
            cal = load_calibration(self._path_or_name(self.calibration) if self.calibration else None)
        except (ValueError, FileNotFoundError) as exc:
            raise SweepError(f"sweep {self.name}: {exc}") from None
        _check_settings(self.name, self.settings)
        _check_kernel_params(self.name, self.kernel, loaded, variants)
        hw_names, hw_axes = list(self.hardware_params), list(self.hardware_params.values())
        gpus = {}
        for combo in itertools.product(*hw_axes):
            over = dict(zip(hw_names, combo))
            gpu = apply_hardware(base, over, where=f"sweep {self.name}")
            try:
                check_state_memory(gpu)
            except ValueError as exc:
                combo_text = ", ".join(f"{k} = {v!r}" for k, v in over.items())
                raise SweepError(f"sweep {self.name}: hardware {combo_text}: {exc}") from None
            gpus[combo] = (over, gpu)
        code = code_version()
        k_names, k_axes = list(self.kernel), list(self.kernel.values())
        s_names, s_axes = list(self.settings), list(self.settings.values())
        cells, seen, sized = [], set(), set()
        for (name, src, sha), variant, kind, s_combo, hw_combo, k_combo in itertools.product(
                scenes, variants, self.rays, itertools.product(*s_axes), gpus, itertools.product(*k_axes)):
            settings = dict(zip(s_names, s_combo))
            w, h = _resolution(settings["resolution"], self.name)
            settings["resolution"] = f"{w}x{h}"
            over, gpu = gpus[hw_combo]
            given = dict(zip(k_names, k_combo))
            build = {k: given[k] for k in BUILD_PARAMS if k in given}
            # the variant's share of the [kernel] values: a parameter it does not use is not one of its inputs
            share = {k: x for k, x in given.items() if k in {f.name for f in VARIANTS[variant].param_fields()}}
            kernel = {**build, **share}
            size = (w, h, kind, settings["ao_samples"], build.get("chunk_lanes", BUILD_PARAMS["chunk_lanes"]),
                    hw_combo)
            if check_memory and size not in sized:
                sized.add(size)
                try:  # what the cell's compare() would refuse on this machine, refused now
                    check_cell_memory(w, h, (kind,), ao_samples=settings["ao_samples"], keep_per_ray=False,
                                      slice_lanes=size[4], gpu=gpu)
                except ValueError as exc:
                    raise SweepError(f"sweep {self.name}: cell {name}, {variant}, {kind}, {w}x{h}: {exc}") from None
            # the key holds every parameter with its value, defaults included: a default given or left
            # out is the same cell
            v = VARIANTS[variant]
            full = {**BUILD_PARAMS, **build, **v.family.resolved(v, v.make_params(share))}
            full.pop("chunk_lanes")  # the slicing never changes a result
            # the key of simt_raycast.cellcache: a table's or a run's cell of the same inputs is this cell
            key = _cellcache.cell_key(_cellcache.cell_ident(scene_sha256=sha, variant=variant, kind=kind,
                                                            settings=settings, gpu=gpu, calibration=cal,
                                                            kernel=full, code=code))
            inputs = {"scene": name, "scene_sha256": sha, "variant": variant, "rays": kind, **settings,
                      "hardware": base.name, **{f"hw.{k}": v for k, v in over.items()}, **kernel,
                      "code_version": code}
            task = {"key": key, "scene_source": src, "scene_sha256": sha, "variant": variant, "rays": kind,
                    "resolution": (w, h), "order": settings["order"], "seed": settings["seed"],
                    "ao_samples": settings["ao_samples"], "hardware": self._path_or_name(self.hardware),
                    "hardware_params": over, "calibration": self._path_or_name(self.calibration)
                    if self.calibration else None, "kernel": kernel}
            if key in seen:  # a value listed twice on an axis (or a scene by name and by path) is one cell
                continue
            seen.add(key)
            cells.append(SweepCell(inputs=inputs, key=key, task=task))
        return cells

    def _path_or_name(self, s: str) -> str:
        # a relative file path is relative to the sweep file; a bare name is a preset or scene name
        p = Path(s)
        if not p.is_absolute() and (self.base_dir / p).exists() and (p.suffix or os.sep in s):
            return str(self.base_dir / p)
        return s


def _listify(value) -> list:
    return list(value) if isinstance(value, list) else [value]


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def parse_sweep(text: str, name: str = "sweep", base_dir=None) -> SweepSpec:
    """Parse the text of a sweep file (see the module docstring).

    Raises:
        SweepError: bad TOML, an unknown key, or an empty axis.
    """
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"sweep {name}: {exc}") from None
    known = {"scenes", "variants", "rays", "hardware", "calibration", "hardware_params", "kernel", *RAY_SETTINGS}
    unknown = sorted(set(d) - known)
    if unknown:
        raise SweepError(f"sweep {name}: unknown keys {unknown}; known: {', '.join(sorted(known))}")
    for section in ("hardware_params", "kernel"):
        if section in d and not isinstance(d[section], dict):
            raise SweepError(f"sweep {name}: {section} must be a table ([{section}])")
    if isinstance(d.get("hardware", ""), dict):
        raise SweepError(f"sweep {name}: 'hardware' names the base GPU; put fields to vary under [hardware_params]")
    axes = {"scenes": _listify(d.get("scenes", ["bumpy"])), "variants": _listify(d.get("variants", ["all"])),
            "rays": _listify(d.get("rays", ["primary"]))}
    settings = {k: _listify(d.get(k, v)) for k, v in RAY_SETTINGS.items()}
    hw = {k: _listify(v) for k, v in _flatten(d.get("hardware_params", {})).items()}
    kernel = {k: _listify(v) for k, v in d.get("kernel", {}).items()}
    for label, group in (("", axes), ("", settings), ("hardware_params.", hw), ("kernel.", kernel)):
        for k, v in group.items():
            if not v:
                raise SweepError(f"sweep {name}: {label}{k} is an empty list")
    return SweepSpec(name=name, scenes=[str(s) for s in axes["scenes"]], variants=[str(v) for v in axes["variants"]],
                     rays=[str(r) for r in axes["rays"]], settings=settings, hardware=str(d.get("hardware", "fury-x")),
                     calibration=d.get("calibration"), hardware_params=hw, kernel=kernel,
                     base_dir=Path(base_dir) if base_dir is not None else Path.cwd())


def load_sweep(path) -> SweepSpec:
    """Read a sweep file."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise SweepError(f"sweep file {p} does not exist") from None
    return parse_sweep(text, name=p.stem, base_dir=p.parent)


def apply_hardware(base, overrides: dict, where: str = "hardware"):
    """``base`` (a GpuConfig) with fields replaced, nested ones named by dotted paths (``l1.size_bytes``).

    Fields of one nested config are replaced together, so its checks see the final combination.

    Raises:
        SweepError: an unknown field, a section given a value, or a combination the config rejects.
    """
    tree: dict = {}
    for dotted, value in overrides.items():
        node = tree
        parts = dotted.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise SweepError(f"{where}: {dotted} conflicts with another override")
        node[parts[-1]] = value

    def apply(obj, sub: dict, prefix: str):
        names = {f.name for f in dataclasses.fields(obj)}
        changes = {}
        for k, v in sub.items():
            if k not in names:
                raise SweepError(f"{where}: hardware has no field {prefix}{k}; "
                                 f"{prefix or 'GpuConfig '}fields: {', '.join(sorted(names))}")
            cur = getattr(obj, k)
            if isinstance(v, dict):
                if not dataclasses.is_dataclass(cur):
                    raise SweepError(f"{where}: {prefix}{k} is a value, not a section")
                changes[k] = apply(cur, v, f"{prefix}{k}.")
            elif dataclasses.is_dataclass(cur):
                raise SweepError(f"{where}: {prefix}{k} is a section; vary one of its fields, "
                                 f"e.g. {prefix}{k}.{dataclasses.fields(cur)[0].name}")
            else:
                changes[k] = v
        try:
            return dataclasses.replace(obj, **changes)
        except (ValueError, TypeError) as exc:
            combo = ", ".join(f"{k} = {v!r}" for k, v in overrides.items())
            raise SweepError(f"{where}: hardware {combo} is invalid: {exc}") from None

    return apply(base, tree, "")


def _check_settings(name: str, settings: dict) -> None:
    """Refuse a ray setting that no cell could run with (before any task starts), naming it."""
    from .rays import ORDERS

    for v in settings.get("resolution", []):
        _resolution(v, name)
    for v in settings.get("order", []):
        if v not in ORDERS:
            raise SweepError(f"sweep {name}: order {v!r} is not one of {', '.join(ORDERS)}")
    for key, lo in (("seed", 0), ("ao_samples", 1)):
        for v in settings.get(key, []):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise SweepError(f"sweep {name}: {key} must be an integer >= {lo}, got {v!r}")


def _check_kernel_params(name: str, kernel: dict, scenes=(), variants=()) -> None:
    """Refuse, before any task starts, a [kernel] entry no cell could run with.

    A name must be a variant parameter (see ``simt-raycast run --help``) or one of
    :data:`BUILD_PARAMS`, and some variant of the sweep must use it; every combination
    of values is then checked against each variant on each scene's tree (its run
    declares its program and checks its parameters, as the first step of every cell
    does), so a misspelt name, a value out of range or 16-bit stack entries on a tree
    too large for them are named here, not as failed cells.
    """
    from .accel import build_accel
    from .pipeline import head_of
    from .variants import all_param_fields, split_params, users_of

    known = all_param_fields()
    for k in kernel:
        if k in RAY_SETTINGS:
            raise SweepError(f"sweep {name}: [kernel] {k} is not a kernel parameter; set it at the top of the "
                             "sweep file")
        if k not in known and k not in BUILD_PARAMS:
            raise SweepError(f"sweep {name}: kernel parameter {k!r} is not a parameter of any variant; these are: "
                             f"{', '.join(sorted(set(known) | set(BUILD_PARAMS)))}")
        if k in known and variants and not users_of(k, variants):
            raise SweepError(f"sweep {name}: [kernel] {k}: none of the sweep's variants ({', '.join(variants)}) "
                             f"uses it; it is a parameter of {', '.join(users_of(k))}")
    names, axes = list(kernel), list(kernel.values())
    accels: dict = {}
    for combo in itertools.product(*axes):
        params = dict(zip(names, combo))
        where = f"sweep {name}: [kernel] " + ", ".join(f"{k} = {x!r}" for k, x in params.items())
        for k in BUILD_PARAMS:
            x = params.pop(k, 1)
            if isinstance(x, bool) or not isinstance(x, int) or x < 1:
                raise SweepError(f"{where}: {k} must be an integer >= 1, got {x!r}")
        leaf = dict(zip(names, combo)).get("leaf_size", 1)
        if not variants:
            continue
        try:
            shares = split_params(variants, params)
        except (TypeError, ValueError) as exc:
            raise SweepError(f"{where}: {exc}") from None
        for sc in scenes:
            if (sc.sha256, leaf) not in accels:
                accels[(sc.sha256, leaf)] = build_accel(sc, leaf_size=leaf)
            for variant in variants:
                try:
                    head_of(variant, accels[(sc.sha256, leaf)], 0, **shares[variant])
                except (TypeError, ValueError) as exc:
                    raise SweepError(f"{where}: {variant} on {sc.name} refuses it: {exc}") from None


def _resolution(value, where: str) -> tuple:
    from .rays import parse_resolution  # the command line's own check of --resolution

    try:
        return parse_resolution(value)
    except ValueError as exc:
        raise SweepError(f"sweep {where}: {exc}") from None


#: The code version every key holds (see :func:`simt_raycast.cellcache.code_version`).
code_version = _cellcache.code_version


def run_cell(task: dict) -> dict:
    """Run one sweep cell (on a worker): load the scene, trace, check against Embree, simulate.

    The worker keeps its scenes, trees and last ray set between cells
    (:func:`simt_raycast.cellcache.run_record_task`).

    Args:
        task: :attr:`SweepCell.task`.

    Returns:
        The cell's record without its inputs (see :mod:`simt_raycast.cellcache`): ``key``, ``metrics``
        (the keys of :data:`RESULT_COLUMNS`), ``worker``, and what ``run`` and ``table`` read of it.

    Raises:
        ValueError: the scene on this worker is not the one the sweep was planned with.
    """
    from cachemodel.hardware import load_hardware
    from cachemodel.timing import load_calibration

    from .cells import CellSpec
    from .variants import VARIANTS

    gpu = apply_hardware(load_hardware(task["hardware"]), task["hardware_params"])
    cal = load_calibration(task["calibration"])
    kernel = dict(task["kernel"])
    leaf = kernel.pop("leaf_size", BUILD_PARAMS["leaf_size"])
    chunk = kernel.pop("chunk_lanes", BUILD_PARAMS["chunk_lanes"])
    names = {f.name for f in VARIANTS[task["variant"]].param_fields()}
    spec = CellSpec(scene=task["scene_source"], scene_sha256=task["scene_sha256"], kind=task["rays"],
                    variant=task["variant"], params={k: v for k, v in kernel.items() if k in names},
                    resolution=tuple(task["resolution"]), order=task["order"], seed=task["seed"],
                    ao_samples=task["ao_samples"], leaf_size=leaf, gpu=gpu, calibration=cal, timing="event",
                    chunk_lanes=chunk, keep_per_ray=False)
    rec = _cellcache.run_record_task(spec, task["key"], {}, raising=True)
    rec.pop("inputs", None)  # the sweep writes its own
    return rec


def run_cell_reporting(task: dict) -> dict:
    """:func:`run_cell` as a sweep's task: a cell that fails returns its error instead of raising.

    Dask logs every task that raises on the worker as a multi-line "Compute Failed" block with
    the traceback; a cell's failure is the user's information, reported by the client in one
    line with the cell's inputs.

    Returns:
        :func:`run_cell`'s result, or ``{"key", "error"}`` with the error's type and message on one line.
    """
    try:
        return run_cell(task)
    except Exception as exc:  # any failure of a cell is that cell's result, and the sweep goes on
        return {"key": task["key"], "error": " ".join(f"{type(exc).__name__}: {exc}".split())}


@dataclass
class SweepSummary:
    """What a sweep run did.

    Attributes:
        cells: cells of the grid.
        cached: cells whose result was already there.
        computed: cells computed by this run.
        failed: (cell inputs, error message) of cells that raised.
        table: the results table written (CSV), or None for a dry run.
        parquet: the Parquet copy, when pyarrow is installed.
        dashboard: the Dask dashboard address, when a cluster was used.
    """

    cells: int
    cached: int
    computed: int = 0
    failed: list = field(default_factory=list)
    table: Path | None = None
    parquet: Path | None = None
    dashboard: str | None = None


#: Metrics a result holds as counts (integers >= 0), and as labels (a string, or None without rays);
#: every other metric is a finite number or None (a rate or ratio of nothing).
COUNT_METRICS = _cellcache.COUNT_METRICS
LABEL_METRICS = _cellcache.LABEL_METRICS


def read_cell(path: Path, key: str):
    """A cell's result file, validated before it is reused.

    Returns:
        ``(record, None)`` for a result of cell ``key`` with every metric of :data:`RESULT_COLUMNS`
        of its type and finite; ``(None, why)`` for a missing file, one that is not JSON, not an
        object, of another cell, or with a missing or bad metric (``why`` says which); such a cell
        is computed again.
    """
    return _cellcache.read_record(path, key, _cellcache.check_metrics)


def run_sweep(spec: SweepSpec, out, *, scheduler: str | None = None, workers: int | None = None,
              in_process: bool = False, dry_run: bool = False, progress: bool = False, log=None,
              on_result=None, on_failure=None) -> SweepSummary:
    """Run the cells of ``spec`` that have no result in ``out`` yet, then write the results table.

    Args:
        spec: the sweep.
        out: results folder (``cells/`` holds one JSON file per finished cell).
        scheduler: address of a running Dask scheduler (``tcp://host:8786``); default: a LocalCluster.
        workers: LocalCluster worker processes (default: one a core).
        in_process: a LocalCluster of one worker thread in this process instead.
        dry_run: only count what is done and what is missing.
        progress: show a progress bar (stderr).
        log: called with one line of text per event worth telling (default: silent).
        on_result: called with each cell's inputs and result as it is written.
        on_failure: called with a failed cell's inputs and its error (one line) as it fails
            (default: a ``failed: ...`` line through ``log``).

    Returns:
        A :class:`SweepSummary`.

    Raises:
        SweepError: before any cell runs: a grid that cannot run (see :meth:`SweepSpec.cells`), a results
            folder that is a file or cannot be written, ``workers`` below 1, an unreachable scheduler.
    """
    say = log or (lambda _line: None)
    if not (in_process or scheduler) and workers is not None and int(workers) < 1:
        raise SweepError(f"--workers must be at least 1, got {workers}")
    cells = spec.cells(check_memory=not scheduler)  # a remote cluster's workers check their own memory
    out = Path(out)
    cdir = out / "cells"
    for p in (out, cdir):
        if p.exists() and not p.is_dir():
            raise SweepError(f"results folder {out}: {p} exists and is not a folder")
    if not dry_run:
        try:  # a folder that cannot be made or written is refused before any cell runs
            cdir.mkdir(parents=True, exist_ok=True)
            if not os.access(cdir, os.W_OK | os.X_OK):
                raise PermissionError(13, "Permission denied", str(cdir))
        except OSError as exc:
            raise SweepError(f"results folder {out}: cannot write {exc.filename or cdir} "
                             f"({exc.strerror or exc})") from None
    done, bad = set(), {}
    for c in cells:
        rec, why = read_cell(cdir / f"{c.key}.json", c.key)
        if rec is not None:
            done.add(c.key)
        elif why != "missing":
            bad[c.key] = why
    todo = [c for c in cells if c.key not in done]
    summary = SweepSummary(cells=len(cells), cached=len(done))
    say(f"sweep {spec.name}: {len(cells)} cells, {len(done)} done, {len(todo)} to run; results in {out}")
    for c in cells:  # a damaged result is never reused: said once, then computed again
        if c.key in bad:
            say(f"cell {c.key}: {c.key}.json is not a valid result ({bad[c.key]}); "
                f"{'it would be' if dry_run else 'it is'} computed again: {_describe(c)}")
    if dry_run:
        for c in cells:
            say(("done  " if c.key in done else "to run") + "  " +
                ", ".join(f"{k}={v}" for k, v in c.inputs.items() if k not in ("scene_sha256", "code_version")))
        return summary
    if todo:
        from cachemodel.simulate import write_json
        from distributed import as_completed

        try:
            client, cluster = connect(scheduler, workers, in_process)
        except ClusterError as exc:
            raise SweepError(str(exc)) from None
        try:
            summary.dashboard = client.dashboard_link
            try:
                import bokeh  # noqa: F401  (the dashboard's pages need it; the sweep does not)
                note = ""
            except ImportError:
                note = " (its pages need bokeh: pip install 'bokeh>=3.1')"
            say(f"dask dashboard: {summary.dashboard}{note}")
            by_key = {c.key: c for c in todo}
            futures = [client.submit(run_cell_reporting, c.task, key=f"sweep-cell-{c.key}", pure=False)
                       for c in todo]
            from .progress import Progress

            with Progress(len(todo), f"sweep {spec.name}", unit="cell", disable=not progress) as bar:
                for fut in as_completed(futures):
                    cell = by_key[fut.key[len("sweep-cell-"):]]
                    try:
                        res = fut.result()
                    except Exception as exc:  # the task itself was lost (a worker died): the cell failed
                        res = {"key": cell.key, "error": " ".join(f"{type(exc).__name__}: {exc}".split())}
                    if "error" in res:  # reported and left missing, so a rerun retries it
                        summary.failed.append((cell.inputs, res["error"]))
                        if on_failure is not None:
                            on_failure(cell.inputs, res["error"])
                        else:
                            say(f"failed: {_describe(cell)}: {res['error']}")
                    else:
                        record = {"inputs": cell.inputs, **res}
                        write_json(cdir / f"{cell.key}.json", record)
                        summary.computed += 1
                        if on_result is not None:
                            on_result(record)
                    bar.update(1)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    summary.table, summary.parquet = write_table(cells, out)
    say(f"{summary.computed} computed, {summary.cached} reused, {len(summary.failed)} failed; "
        f"table {summary.table}" + (f" and {summary.parquet}" if summary.parquet else ""))
    return summary


def describe_inputs(inputs: dict) -> str:
    """A cell's inputs on one line (``scene=bumpy, variant=stack-lds, ...``), without its hashes."""
    return ", ".join(f"{k}={v}" for k, v in inputs.items() if k not in ("scene_sha256", "code_version"))


def _describe(cell: SweepCell) -> str:
    return describe_inputs(cell.inputs)


def results(cells, out) -> list:
    """One dict per finished cell, in grid order: its inputs then its metrics."""
    rows = []
    for c in cells:
        rec, _ = read_cell(Path(out) / "cells" / f"{c.key}.json", c.key)
        if rec is None:  # missing, or a damaged file whose cell failed again: no row, never a bad one
            continue
        rows.append({**c.inputs, **{k: rec["metrics"].get(k) for k in RESULT_COLUMNS}, "key": c.key})
    return rows


def write_table(cells, out):
    """Write ``results.csv`` (and ``results.parquet`` with pyarrow) of the finished cells; returns both paths."""
    import csv
    import io

    from cachemodel.atomicio import atomic_write

    rows = results(cells, out)
    cols = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols or ["key"], lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    path = Path(out) / "results.csv"
    with atomic_write(path, "w") as f:
        f.write(buf.getvalue())
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return path, None
    pq_path = Path(out) / "results.parquet"
    table = pa.Table.from_pylist([{k: r.get(k) for k in cols} for r in rows])
    with atomic_write(pq_path, "wb") as f:
        pq.write_table(table, f)
    return path, pq_path
