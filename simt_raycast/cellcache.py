"""Cell results by the hash of their inputs: the cache that ``run``, ``table`` and ``sweep`` share, and Dask.

A cell's result is a JSON record written atomically to ``FOLDER/cells/KEY.json``,
where ``KEY`` hashes every input that decides it: the scene's SHA-256, the
variant and all its parameters (defaults included), the ray set, the whole
hardware description and calibration, the timing model and the code version
(a hash of the three packages' sources), but not how the run was sliced or
where it ran. The record holds what each command prints from it:

* ``metrics``: the sweep's columns (:data:`RESULT_COLUMNS`);
* ``row``: the line of ``simt-raycast run`` (:meth:`~simt_raycast.cellrun.Run.row`);
* ``cell``, ``label``, ``fill``: the sums of a table cell (:class:`~simt_raycast.tablecell.Cell`), its row's
  label and how the dispatch fills the GPU model (:func:`~simt_raycast.experiment.dispatch_fill`);
* ``sim``, ``embree``, ``variant_stats``: what ``run --json`` writes of the run;
* ``inputs``, ``key``, ``worker``, ``elapsed_s``.

So a cell computed by any of the three commands is reused by the others, an
interrupted ``table`` resumes with the cells it has not written yet, and a
repeated one is read back at once. ``table`` and ``run`` keep their cells in
:func:`default_cache_dir` unless given ``--cache DIR`` (a sweep's results folder
works); a record that is damaged or incomplete is computed again, never reused.

:func:`run_records` runs the cells that have no record: on this machine's
worker processes (:func:`simt_raycast.cells.run_cells`), or as tasks on a Dask
cluster (``scheduler``: an address, or ``"local"`` for a LocalCluster), each
worker keeping its scene, tree and last ray set between tasks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from pathlib import Path

from cachemodel.simulate import json_safe

from .daskclient import ClusterError, connect
from .tablecell import Cell

#: Metrics of a cell's result (the sweep's columns), in column order.
RESULT_COLUMNS = ("n_rays", "mrays_per_s", "simd_efficiency", "uniform_instruction_share", "lines_per_request",
                  "l1_hit_rate", "l2_hit_rate", "bank_conflict_rate", "waves_per_cu", "bound", "dram_read_bytes",
                  "embree_unexplained", "elapsed_s")

#: Metrics a result holds as counts (integers >= 0), and as labels (a string, or None without rays);
#: every other metric is a finite number or None (a rate or ratio of nothing).
COUNT_METRICS = ("n_rays", "waves_per_cu", "dram_read_bytes", "embree_unexplained")
LABEL_METRICS = ("bound",)

#: The parts of a record that ``run`` and ``table`` read (besides ``metrics``), and their JSON types.
FULL_PARTS = {"sim": dict, "row": dict, "cell": dict, "fill": dict, "embree": dict, "variant_stats": dict,
              "label": str}

#: Environment variable naming the cache folder of ``run`` and ``table``.
CACHE_ENV_VAR = "SIMT_RAYCAST_CACHE"


def default_cache_dir() -> Path:
    """Where ``run`` and ``table`` keep their cells: ``$SIMT_RAYCAST_CACHE``, else the user's cache directory.

    The user's cache directory is ``$XDG_CACHE_HOME/simt-raycast``, or ``~/.cache/simt-raycast``.
    """
    if os.environ.get(CACHE_ENV_VAR):
        return Path(os.environ[CACHE_ENV_VAR])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "simt-raycast"


def cell_key(ident: dict) -> str:
    """The key of a cell: a hash of its identifying inputs (see :func:`cell_ident`)."""
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()[:24]


def cell_ident(*, scene_sha256: str, variant: str, kind: str, settings: dict, gpu, calibration, kernel: dict,
               code: str, timing: str = "event") -> dict:
    """Every input that decides a cell's result, as the key hashes them.

    Args:
        scene_sha256: the scene's triangles' SHA-256.
        variant: the variant's registry name.
        kind: the ray type.
        settings: ``resolution`` (``"WxH"``), ``order``, ``seed``, ``ao_samples``.
        gpu: the GpuConfig.
        calibration: the Calibration (None: the shipped one).
        kernel: ``leaf_size`` and every parameter of the variant with its value (defaults included, as
            its family resolves them).
        code: :func:`code_version`.
        timing: the timing model (``"event"`` is left out of the hash, as sweeps always used it).
    """
    from cachemodel.timing import load_calibration

    cal = calibration if calibration is not None else load_calibration(None)
    ident = {"scene_sha256": scene_sha256, "variant": variant, "rays": kind, **settings,
             "gpu": dataclasses.asdict(gpu), "calibration": dataclasses.asdict(cal), "kernel": kernel, "code": code}
    if timing != "event":
        ident["timing"] = timing
    return ident


_CODE_VERSION: list = []


def code_version() -> str:
    """The version of the code that computes a cell (:func:`simt_raycast.codeversion.code_version` over every
    module of the three packages and the data they read, taken once a process): any change of code changes
    every key, an edited comment or docstring none."""
    if not _CODE_VERSION:
        from . import codeversion

        _CODE_VERSION.append(codeversion.code_version())
    return _CODE_VERSION[0]


def spec_kernel(spec) -> dict:
    """``leaf_size`` and every parameter of the cell's variant with its value, as the key holds them."""
    from .variants import get_variant

    v = get_variant(spec.variant)
    return {"leaf_size": int(spec.leaf_size), **v.family.resolved(v, v.make_params(dict(spec.params)))}


def spec_ident(spec) -> dict:
    """:func:`cell_ident` of a :class:`~simt_raycast.cells.CellSpec`."""
    w, h = spec.resolution
    return cell_ident(scene_sha256=spec.scene_sha256, variant=spec.variant, kind=spec.kind,
                      settings={"resolution": f"{w}x{h}", "order": spec.order, "seed": int(spec.seed),
                                "ao_samples": int(spec.ao_samples)},
                      gpu=spec.gpu, calibration=spec.calibration, kernel=spec_kernel(spec), code=code_version(),
                      timing=spec.timing)


def spec_inputs(spec) -> dict:
    """A cell's inputs, flat, as a sweep's results table has them."""
    w, h = spec.resolution
    name = spec.scene if isinstance(spec.scene, str) else spec.scene.name
    kernel = dict(spec.params)
    if spec.leaf_size != 1:
        kernel["leaf_size"] = int(spec.leaf_size)
    return {"scene": os.path.basename(name) if os.sep in name else name, "scene_sha256": spec.scene_sha256,
            "variant": spec.variant, "rays": spec.kind, "resolution": f"{w}x{h}", "order": spec.order,
            "seed": int(spec.seed), "ao_samples": int(spec.ao_samples), "hardware": spec.gpu.name, **kernel,
            **({"timing": spec.timing} if spec.timing != "event" else {}), "code_version": code_version()}


# --------------------------------------------------------------------------- records


def metrics_of(run, elapsed_s: float = 0.0) -> dict:
    """The sweep's columns (:data:`RESULT_COLUMNS`) of a run."""
    row = run.row()
    d = run.sim.to_dict()
    return json_safe({"n_rays": int(row["count"]), "mrays_per_s": row["mrays_per_s"],
                      "simd_efficiency": row["simd_efficiency"],
                      "uniform_instruction_share": row["uniform_instruction_share"],
                      "lines_per_request": row["lines_per_request"],
                      "l1_hit_rate": row["l1_hit_rate"], "l2_hit_rate": row["l2_hit_rate"],
                      "bank_conflict_rate": row["bank_conflict_rate"], "waves_per_cu": int(row["waves_per_cu"]),
                      "bound": row["bound"], "dram_read_bytes": int(d["dram"]["read_bytes"]),
                      "embree_unexplained": int(row["embree_unexplained"]), "elapsed_s": float(elapsed_s)})


def record_of(run, spec, *, elapsed_s: float = 0.0, key: str | None = None, inputs: dict | None = None) -> dict:
    """The JSON record of a finished cell (see the module docstring)."""
    import socket

    from .experiment import dispatch_fill
    from .variants import variant_stats

    cell = dataclasses.asdict(Cell.of_run(run))
    return json_safe({"key": key or cell_key(spec_ident(spec)), "inputs": inputs or spec_inputs(spec),
                      "kind": run.kind, "variant": run.variant, "setting": run.setting, "label": run.label,
                      "metrics": metrics_of(run, elapsed_s), "row": run.row(), "cell": cell,
                      "fill": dispatch_fill(run.sim),
                      "sim": run.sim.to_dict(), "embree": run.check.summary(),
                      "variant_stats": dict(run.stats, **variant_stats(run.sim.program, run.sim)),
                      "worker": socket.gethostname(), "elapsed_s": float(elapsed_s)}, str_keys=True)


def check_metrics(rec: dict):
    """Why a record's ``metrics`` cannot be reused, or None when every column is there, of its type."""
    metrics = rec.get("metrics")
    if not isinstance(metrics, dict):
        return "no metrics"
    for k in RESULT_COLUMNS:
        if k not in metrics:
            return f"metric {k} missing"
        v = metrics[k]
        if k in LABEL_METRICS:
            ok = v is None or isinstance(v, str)
            kind = "a string"
        elif k in COUNT_METRICS:
            ok = isinstance(v, int) and not isinstance(v, bool) and v >= 0
            kind = "a count"
        else:
            ok = v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
            kind = "a finite number"
        if not ok:
            return f"metric {k} is not {kind} ({v!r})"
    return None


def check_full(rec: dict):
    """Why a record cannot serve ``run`` and ``table``, or None: its metrics and every part they read."""
    why = check_metrics(rec)
    if why:
        return why
    for part, kind in FULL_PARTS.items():
        if not isinstance(rec.get(part), kind):
            return f"no {part} (a result written for a sweep only)"
    try:
        Cell.from_dict(rec["cell"])
    except (TypeError, ValueError) as exc:
        return f"its table cell is not one ({exc})"
    return None


def read_record(path: Path, key: str, check=check_full):
    """The record file of cell ``key`` at ``path``, validated before it is reused.

    Args:
        path: the record file.
        key: the cell's key, which the record must hold (if it holds one).
        check: what else the record must pass (a function returning what is wrong, or None);
            None checks nothing more.

    Returns:
        ``(record, None)`` for a valid record; ``(None, why)`` otherwise: ``"missing"`` for no
        file, else what is wrong (not readable, not JSON, not an object, the result of another
        cell, or what ``check`` says of it).
    """
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None, "missing"
    except (OSError, UnicodeDecodeError) as exc:
        return None, f"cannot be read ({exc})"
    try:
        rec = json.loads(text)  # NaN and Infinity parse, to be named by the checks
    except ValueError as exc:
        return None, f"not JSON ({' '.join(str(exc).split())})"
    if not isinstance(rec, dict):
        return None, f"not a JSON object (a {type(rec).__name__})"
    if rec.get("key", key) != key:
        return None, f"the result of another cell ({rec.get('key')!r})"
    why = check(rec) if check is not None else None
    return (None, why) if why else (rec, None)


class CellCache:
    """A results folder: one JSON record a cell, ``FOLDER/cells/KEY.json``.

    Args:
        folder: the results folder (a sweep's works too).
        check: refuse a folder that is a file or cannot be written, now (ValueError).
    """

    def __init__(self, folder, check: bool = True):
        self.folder = Path(folder)
        self.cells = self.folder / "cells"
        if check:
            self.check_writable()

    def check_writable(self) -> None:
        """ValueError (one line, the folder and the reason) unless cell records can be written."""
        for p in (self.folder, self.cells):
            if p.exists() and not p.is_dir():
                raise ValueError(f"results folder {self.folder}: {p} exists and is not a folder")
        try:
            self.cells.mkdir(parents=True, exist_ok=True)
            if not os.access(self.cells, os.W_OK | os.X_OK):
                raise PermissionError(13, "Permission denied", str(self.cells))
        except OSError as exc:
            raise ValueError(f"results folder {self.folder}: cannot write {exc.filename or self.cells} "
                             f"({exc.strerror or exc})") from None

    def path(self, key: str) -> Path:
        """The record file of cell ``key``."""
        return self.cells / f"{key}.json"

    def read(self, key: str, check=check_full):
        """``(record, None)`` for a valid record of cell ``key``; ``(None, why)`` otherwise.

        ``why`` is ``"missing"`` for no file, else what is wrong (not JSON, not an object, the
        result of another cell, or what ``check`` says of it: by default :func:`check_full`).
        """
        return read_record(self.path(key), key, check)

    def write(self, key: str, record: dict) -> Path:
        """Write a cell's record atomically (a reader never sees half of it)."""
        from cachemodel.simulate import write_json

        return write_json(self.path(key), record)


# --------------------------------------------------------------------------- running


_WORKSPACE: list = []


def run_record_task(spec, key: str, inputs: dict, raising: bool = False) -> dict:
    """A Dask task: run one cell on this worker and return its record (a failure: ``{"key", "error"}``).

    The worker process keeps one :class:`~simt_raycast.cells.Workspace` across its tasks (scenes,
    trees, the last ray set), and traces on one thread (a cluster runs one worker a core).
    ``raising``: raise a failure instead of returning it.
    """
    from .cells import Workspace

    if not _WORKSPACE:
        _WORKSPACE.append(Workspace())
    t0 = time.perf_counter()
    try:
        run = _WORKSPACE[0].run(spec, threads=1)
    except Exception as exc:  # a failure is this cell's result, told in one line by the client
        if raising:
            raise
        return {"key": key, "error": " ".join(f"{type(exc).__name__}: {exc}".split())}
    return record_of(run, spec, elapsed_s=time.perf_counter() - t0, key=key, inputs=inputs)


class CellFailed(RuntimeError):
    """A cell failed on a Dask worker; the message is its inputs and the error, on one line."""


def lookup(specs, cache: CellCache | None, *, log=None, keys=None) -> tuple:
    """``(records, todo)``: each cell's record found in ``cache`` (None where there is none) and the
    indices of the cells without one; a damaged record is told through ``log`` and counts as none."""
    keys = keys or [cell_key(spec_ident(s)) for s in specs]
    out: list = [None] * len(keys)
    todo = []
    for i, k in enumerate(keys):
        rec, why = cache.read(k) if cache is not None else (None, "missing")
        if rec is not None:
            out[i] = rec
            continue
        if why != "missing" and log is not None:
            log(f"cell {k}: {k}.json is not a valid result ({why}); it is computed again")
        todo.append(i)
    return out, todo


def run_records(specs, *, cache: CellCache | None = None, workers: int | None = None, scheduler: str | None = None,
                progress=None, on_ray_set=None, on_record=None, on_todo=None, log=None, workspace=None,
                found=None, memory: int | None = None) -> list:
    """The records of ``specs``, in their order: read from ``cache`` where there, computed (and written) otherwise.

    Args:
        specs: :class:`~simt_raycast.cells.CellSpec` objects.
        cache: where records are read and written (None: neither).
        workers: worker processes on this machine (see :func:`simt_raycast.cells.run_cells`), or of
            the LocalCluster with ``scheduler="local"``.
        scheduler: a Dask scheduler's address (``tcp://host:8786``), ``"local"`` for a LocalCluster
            of ``workers`` processes, or None for this machine's worker processes.
        progress: called with the rays finished (this machine's workers only: a Dask task reports
            when it ends) .
        on_ray_set: called with ``(kind, n_rays)`` the first time each ray set is made.
        on_record: called with ``(index, record, cached)`` as each record is read or computed.
        on_todo: called with the indices of the cells to compute, before any is.
        log: called with a line of text for what is worth telling (a damaged record, the dashboard).
        workspace: the :class:`~simt_raycast.cells.Workspace` whose scenes and trees this machine's
            cells reuse.
        found: what :func:`lookup` returned for these cells and cache, if the caller looked already.
        memory: the bytes this machine's processes may use together (see
            :func:`simt_raycast.cells.memory_budget`).

    Raises:
        CellFailed: a cell failed on a Dask worker.
        ValueError: an unreachable scheduler.
        KeyboardInterrupt: interrupted; the records written so far stay in ``cache``.
    """
    from .cells import run_cells

    say = log or (lambda _line: None)
    specs = list(specs)
    keys = [cell_key(spec_ident(s)) for s in specs]
    out, todo = lookup(specs, cache, log=say, keys=keys) if found is None else (list(found[0]), list(found[1]))
    for i in range(len(specs)):
        if out[i] is not None and on_record is not None:
            on_record(i, out[i], True)
    if on_todo is not None:
        on_todo(list(todo))
    if not todo:
        return out

    def keep(i, rec):
        if cache is not None:
            cache.write(keys[i], rec)
        out[i] = rec
        if on_record is not None:
            on_record(i, rec, False)

    if scheduler is None:
        sub = [specs[i] for i in todo]
        timings: dict = {}

        def done(j, run):
            keep(todo[j], record_of(run, sub[j], elapsed_s=timings.get(j, (0.0, 0.0))[1], key=keys[todo[j]]))

        run_cells(sub, workers=workers, progress=progress, on_ray_set=on_ray_set, on_result=done, keep=False,
                  timings=timings, workspace=workspace, memory=memory)
        return out
    _run_on_dask(specs, todo, keys, keep, scheduler=scheduler, workers=workers, on_ray_set=on_ray_set,
                 progress=progress, say=say)
    return out


def _run_on_dask(specs, todo, keys, keep, *, scheduler, workers, on_ray_set, progress, say) -> None:
    from distributed import as_completed

    try:
        client, cluster = connect(None if scheduler == "local" else scheduler, workers, False)
    except ClusterError as exc:
        raise ValueError(str(exc)) from None
    seen: set = set()
    try:
        say(f"dask dashboard: {client.dashboard_link}")
        futures = {}
        for i in todo:  # the longest cells first (Dask runs higher priorities first)
            s = specs[i]
            futures[client.submit(run_record_task, s, keys[i], spec_inputs(s), key=f"cell-{keys[i]}-{i}",
                                  pure=False, priority=int(s.cost()))] = i
        for fut in as_completed(list(futures)):
            i = futures[fut]
            try:
                rec = fut.result()
            except Exception as exc:  # the task was lost (its worker died)
                rec = {"key": keys[i], "error": " ".join(f"{type(exc).__name__}: {exc}".split())}
            if "error" in rec:
                from .cells import _describe

                raise CellFailed(f"{_describe(specs[i])}: {rec['error']}")
            s = specs[i]
            if on_ray_set is not None and s.rayset_key not in seen:
                seen.add(s.rayset_key)
                on_ray_set(s.kind, int(rec["metrics"]["n_rays"]))
            if progress is not None:
                progress(int(rec["metrics"]["n_rays"]))
            keep(i, rec)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
