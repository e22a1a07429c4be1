"""Cells: the independent units of ``run``, ``table`` and ``compare``, and worker processes that run them.

A cell is one variant (with one setting of its parameters) on one ray set of
one scene: it traces the rays, checks its hits against Embree and simulates
its trace. Cells share nothing but their inputs, so they run in any order
and anywhere, and a cell gives the same numbers bit for bit wherever it
runs: each makes its ray set from the same seeds and its tree with the same
build as a serial run does (tested against the serial run's digests).

:func:`run_cells` runs a list of cells, serially in this process
(``workers=1``) or on worker processes (one a core by default): each worker
is a fresh interpreter (``spawn``: safe beside Warp's and Embree's threads)
that keeps a :class:`Workspace` for its life: the scenes and trees it loaded
and its last ray set with Embree's hits, so consecutive cells of one ray set
make it once. The parent hands a free worker the costliest cell left of the
ray set that worker holds, else the costliest left (longest first keeps the
last cell short); results come back in the order of the list whatever the
order they finish in. Each worker traces on ``cores // workers`` threads
(one, on two cores with two workers), so the machine is never
oversubscribed. How many workers fit in memory is decided up front from
:func:`simt_raycast.experiment.memory_estimate`, see :func:`plan_workers`.

Workers ignore SIGINT: on Ctrl-C the parent stops them and raises
``KeyboardInterrupt`` once. An error in a cell stops the others and is
raised in the parent as it was raised in the worker.
"""

from __future__ import annotations

import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass

from cachemodel.host import machine_memory_bytes

from .footprint import cell_peak_bytes

#: Relative cost of a ray of each family (CPU time of a cell on Sponza at 512x384), for scheduling only.
FAMILY_COST = {"stack": 1.0, "stackless": 1.6, "stream": 7.0, "partition": 14.0, "mbvh": 4.0, "drst": 7.0}


@dataclass(frozen=True, eq=False)
class CellSpec:
    """What one cell computes; everything a worker needs, picklable.

    Attributes:
        scene: the scene: a name or mesh path (loaded where the cell runs, unless the scene was
            handed to its worker already, and checked against ``scene_sha256``) or a
            :class:`~simt_raycast.scenes.Scene`.
        scene_sha256: the scene's triangles' SHA-256.
        kind: the ray type.
        variant: the variant's registry name.
        params: the variant's parameters (its share of what was given).
        resolution: primary ray resolution (width, height).
        order, seed, ao_samples: how the rays are made.
        leaf_size: BVH leaf size.
        gpu, calibration, timing: the GPU model.
        chunk_lanes: lanes traced and simulated at once.
        keep_per_ray: keep the run's per-ray results (see :func:`~simt_raycast.experiment.compare`).
        setting: the label of the parameter setting when a comparison runs several, else "".
        memory: an estimate of the peak bytes of a worker process running the cell
            (:func:`~simt_raycast.footprint.cell_peak_bytes`), for scheduling; 0 if unknown.
    """

    scene: object
    scene_sha256: str
    kind: str
    variant: str
    params: dict
    resolution: tuple
    order: str
    seed: int
    ao_samples: int
    leaf_size: int
    gpu: object
    calibration: object
    timing: str
    chunk_lanes: int
    keep_per_ray: bool
    setting: str = ""
    memory: int = 0  #: estimated peak bytes of a worker process running it (0: unknown)

    @property
    def rayset_key(self) -> tuple:
        """What the ray set depends on: cells with equal keys trace the same rays."""
        return (self.scene_sha256, self.kind, tuple(self.resolution), self.order, self.seed, self.ao_samples)

    def cost(self) -> float:
        """A relative estimate of the cell's time (rays times its family's cost a ray), for scheduling."""
        from .variants import get_variant

        w, h = self.resolution
        rays = w * h * (self.ao_samples if self.kind == "ao" else 1)
        return rays * FAMILY_COST.get(get_variant(self.variant).family.name, 4.0)


class Workspace:
    """What a process keeps between the cells it runs: scenes, their trees, its last ray set.

    Args:
        accel: a tree already built for a scene of the cells (the caller's), to reuse.
        leaf_size: its BVH leaf size.
    """

    def __init__(self, accel=None, leaf_size: int = 1):
        self._scenes: dict = {}
        self._accels: dict = {}
        self._rays: tuple | None = None  # (key, rays, Embree's hits)
        if accel is not None:
            self.add(accel, leaf_size)

    def add(self, accel, leaf_size: int = 1) -> None:
        """Keep ``accel`` (built with ``leaf_size``) and its scene for the cells of that scene."""
        self.add_scene(accel.scene)
        self._accels[(accel.scene.sha256, int(leaf_size))] = accel

    def add_scene(self, scene) -> None:
        """Keep a loaded scene for the cells of that scene (by its SHA-256)."""
        self._scenes[scene.sha256] = scene

    @property
    def scenes(self) -> dict:
        """SHA-256 -> the scenes this workspace holds."""
        return dict(self._scenes)

    def scene(self, spec: CellSpec):
        """The cell's scene, loaded once; raises ValueError if it is not the one the cell was planned with."""
        sc = self._scenes.get(spec.scene_sha256)
        if sc is None:
            from .catalogue import load_scene

            sc = load_scene(spec.scene) if isinstance(spec.scene, str) else spec.scene
            if sc.sha256 != spec.scene_sha256:
                import socket

                raise ValueError(f"scene {spec.scene!r} on {socket.gethostname()} has SHA-256 {sc.sha256[:16]}, "
                                 f"not {spec.scene_sha256[:16]} as when the cells were planned")
            self._scenes[sc.sha256] = sc
        return sc

    def accel(self, spec: CellSpec):
        """The cell's tree, built once per scene and leaf size."""
        key = (spec.scene_sha256, spec.leaf_size)
        acc = self._accels.get(key)
        if acc is None:
            from .accel import build_accel

            acc = self._accels[key] = build_accel(self.scene(spec), leaf_size=spec.leaf_size)
        return acc

    def rays(self, spec: CellSpec, on_ray_set=None) -> tuple:
        """The cell's ray set and Embree's hits of it; the last one is kept for the next cell.

        ``on_ray_set`` is called with ``(kind, n_rays)`` when the set is made (not when it is reused).
        """
        if self._rays is not None and self._rays[0] == spec.rayset_key:
            return self._rays[1], self._rays[2]
        from .rays import make_rays
        from .reference import reference_for, reference_hits

        self._rays = None  # the previous set goes before the next is made
        sc = self.scene(spec)
        ref = reference_for(sc)
        w, h = spec.resolution
        rays = make_rays(sc, spec.kind, w, h, order=spec.order, seed=spec.seed, ao_samples=spec.ao_samples,
                         reference=ref)
        hits = reference_hits(ref, rays, spec.chunk_lanes)
        self._rays = (spec.rayset_key, rays, hits)
        if on_ray_set is not None:
            on_ray_set(spec.kind, len(rays))
        return rays, hits

    def run(self, spec: CellSpec, progress=None, threads: int = 2, on_ray_set=None):
        """Run one cell: its :class:`~simt_raycast.cellrun.Run`.

        Args:
            spec: the cell.
            progress: called with the rays finished after each slice.
            threads: traversal threads (1 or 2).
            on_ray_set: called with ``(kind, n_rays)`` if the cell's ray set is made for it.
        """
        import dataclasses

        from .cellrun import run_one

        acc = self.accel(spec)
        rays, hits = self.rays(spec, on_ray_set)
        run = run_one(spec.variant, spec.kind, acc, rays, hits, gpu=spec.gpu, calibration=spec.calibration,
                      timing=spec.timing, chunk_lanes=spec.chunk_lanes, keep_per_ray=spec.keep_per_ray,
                      progress=progress, threads=threads, **spec.params)
        return dataclasses.replace(run, setting=spec.setting) if spec.setting else run


def default_workers() -> int:
    """Worker processes by default: one a core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


#: Cost (:meth:`CellSpec.cost`: rays times the family's cost a ray) below which a comparison runs serially
#: when the number of workers is not given: starting a worker process (an interpreter, Warp and the
#: kernels) takes about two seconds of CPU, what some 200,000 single-ray rays take to trace and simulate.
MIN_PARALLEL_COST = 400_000


def worth_workers(specs) -> bool:
    """Whether cells are worth worker processes: more than one, costing more than :data:`MIN_PARALLEL_COST`."""
    specs = list(specs)
    return len(specs) > 1 and sum(s.cost() for s in specs) >= MIN_PARALLEL_COST


#: Resident memory of the parent process while workers run its cells (interpreter, Warp, the scene's
#: trees): measured 248 MiB for the Sponza table.
PARENT_BYTES = 260 << 20
#: A worker process between cells: the interpreter, Warp and its loaded kernels, its scene and trees,
#: its last ray set and the event memory it keeps for reuse: measured 386 MiB after Sponza cells.
IDLE_WORKER_BYTES = 390 << 20
#: The memory the worker processes of one command may use together, with the command's own (the
#: project's bar): cells whose estimates would exceed it do not run at the same time. A machine with
#: less memory bounds it instead; ``--memory`` sets another.
DEFAULT_MEMORY_BUDGET = 2 << 30


def cell_memory(spec: CellSpec) -> int:
    """An estimate of the peak resident bytes of a worker process running ``spec`` (its ``memory``, else
    the largest of its family, see :func:`simt_raycast.footprint.cell_peak_bytes`)."""
    if spec.memory:
        return int(spec.memory)
    from .variants import get_variant

    w, h = spec.resolution
    return cell_peak_bytes(get_variant(spec.variant).family.name, spec.gpu.cus * spec.gpu.waves_per_cu,
                           w * h * (spec.ao_samples if spec.kind == "ao" else 1))


def memory_budget(budget: int | None = None) -> int:
    """The bytes a command's processes may use together: ``budget`` (default :data:`DEFAULT_MEMORY_BUDGET`),
    at most the machine's."""

    return int(min(DEFAULT_MEMORY_BUDGET if budget is None else budget, machine_memory_bytes()))


def plan_workers(specs, workers: int | None = None, memory: int | None = None) -> int:
    """How many worker processes to run ``specs`` on (1: serially in this process).

    Args:
        specs: the cells.
        workers: asked for (None: one a core, fewer where memory or the cells do not need them).
        memory: the bytes the command's processes may use together (:func:`memory_budget`).

    Returns:
        ``workers`` when given (at most one a cell), else the most of one a core that fit the
        budget: the command, every worker idle, and one running the cell with the smallest
        estimate (:func:`cell_memory`); the pool then runs at the same time only cells that fit
        together (see :class:`CellPool`).

    Raises:
        ValueError: ``workers`` below 1, or more workers than the budget holds idle (with the figures).
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    specs = list(specs)
    if not specs:
        return 1
    have = memory_budget(memory)
    least = min(cell_memory(s) for s in specs)
    fit = max(1, 1 + (have - PARENT_BYTES - least) // IDLE_WORKER_BYTES)
    if workers is None:
        return int(max(1, min(default_workers(), len(specs), fit)))
    if workers > 1 and workers > fit:
        need = PARENT_BYTES + least + (workers - 1) * IDLE_WORKER_BYTES
        raise ValueError(f"{workers} workers would need about {need / 2**30:.1f} GiB with one cell running, more "
                         f"than the {have / 2**30:.1f} GiB they may use; use --workers {fit} or fewer, or a larger "
                         "--memory")
    return min(workers, len(specs))


def run_cells(specs, *, workers: int | None = None, progress=None, on_result=None, on_ray_set=None,
              workspace=None, keep: bool = True, timings: dict | None = None, memory: int | None = None) -> list:
    """Run cells and return their :class:`~simt_raycast.cellrun.Run` objects in the order of ``specs``.

    Args:
        specs: :class:`CellSpec` objects.
        workers: worker processes (1: serially in this process; None: :func:`plan_workers`, or
            1 where the cells are too few or too small to gain from workers, :func:`worth_workers`).
        progress: called with the rays finished, as slices finish in any worker.
        on_result: called with ``(index, run)`` as each cell finishes (in the order they finish).
        on_ray_set: called with ``(kind, n_rays)`` the first time each ray set is made.
        workspace: the :class:`Workspace` a serial run uses (default: a new one); worker
            processes get its scenes.
        keep: return the runs; False returns Nones (a caller that reduces each run in
            ``on_result`` then holds no run longer than that).
        timings: filled with ``index -> (CPU seconds, wall seconds, start, end)`` of each cell (start
            and end on :func:`time.monotonic`, one clock for all the processes of the machine).
        memory: the bytes the command's processes may use together (:func:`memory_budget`): cells
            run at the same time only where their estimates fit it.

    Raises:
        KeyboardInterrupt: interrupted; the workers are stopped.
        Exception: the first error a cell raised, as it raised it.
    """
    specs = list(specs)
    if workers is None and not worth_workers(specs):
        workers = 1
    n = plan_workers(specs, workers, memory)
    seen: set = set()

    def ray_set(spec):
        def tell(kind, n_rays):
            if on_ray_set is not None and spec.rayset_key not in seen:
                seen.add(spec.rayset_key)
                on_ray_set(kind, n_rays)
        return tell

    if n <= 1:
        ws = workspace or Workspace()
        out = []
        for i, s in enumerate(specs):
            t0, c0 = time.monotonic(), time.process_time()
            run = ws.run(s, progress=progress, on_ray_set=ray_set(s))
            t1 = time.monotonic()
            if timings is not None:
                timings[i] = (time.process_time() - c0, t1 - t0, t0, t1)
            out.append(run if keep else None)
            if on_result is not None:
                on_result(i, run)
            del run
        return out
    with CellPool(n) as pool:
        return pool.map(specs, progress=progress, on_result=on_result, keep=keep, timings=timings,
                        memory=memory_budget(memory),
                        scenes=workspace.scenes if workspace is not None else None,
                        on_ray_set=lambda i, kind, n_rays: ray_set(specs[i])(kind, n_rays))


def _worker_entry(fd: int, threads: int) -> None:  # pragma: no cover - runs in a worker process
    """A worker's loop on its end of the parent's socket: run the cells it is handed, report back.

    Sends ``("progress", index, rays)`` as slices finish (``("rays", index, kind, n)`` when it
    makes a ray set), then ``("done", index, run)`` or
    ``("error", index, exception, traceback text)``; ends on ``None`` or when the parent goes.
    """
    from multiprocessing.connection import Connection

    from .variants import VARIANTS, register_variant

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the workers
    conn = Connection(fd)
    ws = Workspace()
    while True:
        try:
            item = conn.recv()
        except (EOFError, OSError):
            return
        if item is None:
            return
        idx, spec, variant, scene = item
        if spec.variant not in VARIANTS:  # registered at run time in the parent (its code importable here)
            register_variant(variant)
        if scene is not None:  # the parent's loaded scene, sent once
            ws.add_scene(scene)

        def progress(n, idx=idx):
            conn.send(("progress", idx, int(n)))

        def ray_set(kind, n, idx=idx):
            conn.send(("rays", idx, kind, int(n)))

        t0, c0 = time.monotonic(), time.process_time()
        try:
            run = ws.run(spec, progress=progress, threads=threads, on_ray_set=ray_set)
        except BaseException as exc:  # reported to the parent, which raises it
            conn.send(("error", idx, _picklable(exc), traceback.format_exc()))
            continue
        t1 = time.monotonic()
        conn.send(("done", idx, run, (time.process_time() - c0, t1 - t0, t0, t1)))


def _picklable(exc: BaseException) -> BaseException:
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


class WorkerDied(RuntimeError):
    """A worker process ended without a result (killed, e.g. by the kernel's out-of-memory killer)."""


@dataclass
class _Worker:
    proc: object
    conn: object
    busy: int | None = None  # index of its cell
    rayset: tuple | None = None
    scenes: set = None  # SHA-256 of the scenes sent to it


class CellPool:
    """Worker processes that run cells (see the module docstring); a context manager.

    Each worker is a fresh ``python`` importing this package from where this
    process imported it (no re-import of the caller's main module, so a script
    needs no ``if __name__ == "__main__"`` guard), connected by a socket pair.

    Args:
        n: worker processes.
        threads: traversal threads in each (default: ``cores // n``, 1 or 2).
    """

    def __init__(self, n: int, threads: int | None = None):
        import socket
        import subprocess
        from multiprocessing.connection import Connection
        from pathlib import Path

        self.threads = threads or max(1, min(2, default_workers() // max(n, 1)))
        root = str(Path(__file__).resolve().parent.parent)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root] + [p for p in os.environ.get(
            "PYTHONPATH", "").split(os.pathsep) if p]))
        self.workers: list = []
        # the workers start with SIGINT ignored (a Python started so keeps it ignored), so a Ctrl-C
        # while they import is not a traceback of theirs
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            for _ in range(int(n)):
                mine, theirs = socket.socketpair()
                code = f"import simt_raycast.cells as c; c._worker_entry({theirs.fileno()}, {self.threads})"
                proc = subprocess.Popen([sys.executable, "-c", code], pass_fds=(theirs.fileno(),), env=env,
                                        stdin=subprocess.DEVNULL)
                theirs.close()
                self.workers.append(_Worker(proc=proc, conn=Connection(mine.detach())))
        except BaseException:
            self.close(wait=False)
            raise
        finally:
            signal.signal(signal.SIGINT, old)

    def __enter__(self) -> "CellPool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(wait=exc_type is None)

    def close(self, wait: bool = True) -> None:
        """Stop the workers: tell them to finish (``wait``) or terminate them at once."""
        for w in self.workers:
            if wait and w.proc.poll() is None:
                try:
                    w.conn.send(None)
                except OSError:
                    pass
        for w in self.workers:
            if wait:
                try:
                    w.proc.wait(timeout=30)
                except Exception:
                    pass
            if w.proc.poll() is None:
                w.proc.terminate()
                try:
                    w.proc.wait(timeout=10)
                except Exception:
                    w.proc.kill()
                    w.proc.wait()
            w.conn.close()
        self.workers = []

    def map(self, specs, *, progress=None, on_result=None, on_ray_set=None, keep: bool = True,
            timings: dict | None = None, scenes: dict | None = None, memory: int | None = None) -> list:
        """Run ``specs`` on the workers; their runs in the order of ``specs`` (see :func:`run_cells`).

        ``scenes`` (SHA-256 -> Scene) are sent to each worker once, with its first cell of the
        scene, instead of being loaded there from the cells' sources. ``memory``: a worker takes a
        cell only if this command, its idle workers and the cells running would stay within it at
        their estimates (:func:`cell_memory`), else it waits for one to finish; a cell that fits
        nothing runs alone.
        """
        scenes = scenes or {}
        budget = float("inf") if memory is None else int(memory)
        est = [cell_memory(s) for s in specs]
        from multiprocessing.connection import wait

        from .variants import get_variant

        specs = list(specs)
        costs = [s.cost() for s in specs]
        pending = sorted(range(len(specs)), key=lambda i: (-costs[i], i))
        out: list = [None] * len(specs)
        left = len(specs)
        try:
            while left:
                for w in self.workers:
                    if w.busy is None and pending:
                        used = PARENT_BYTES + sum(est[v.busy] if v.busy is not None else IDLE_WORKER_BYTES
                                                  for v in self.workers if v is not w)
                        alone = all(v.busy is None for v in self.workers)
                        i = _pick(pending, specs, costs, w.rayset, lambda j: alone or used + est[j] <= budget)
                        if i is None:
                            continue  # none fits beside the cells running: wait for one to finish
                        pending.remove(i)
                        w.busy, w.rayset = i, specs[i].rayset_key
                        sha = specs[i].scene_sha256
                        w.scenes = w.scenes or set()
                        scene = None if sha in w.scenes else scenes.get(sha)
                        w.scenes.add(sha)
                        try:
                            w.conn.send((i, specs[i], get_variant(specs[i].variant), scene))
                        except OSError:  # its end is closed: the worker is gone
                            self._died(w, specs)
                by_conn = {w.conn: w for w in self.workers}
                for conn in wait(list(by_conn), timeout=1.0):
                    w = by_conn[conn]
                    try:
                        msg = conn.recv()
                    except (EOFError, OSError):
                        self._died(w, specs)
                    tag, idx = msg[0], msg[1]
                    if tag == "progress":
                        if progress is not None:
                            progress(msg[2])
                        continue
                    if tag == "rays":
                        if on_ray_set is not None:
                            on_ray_set(idx, msg[2], msg[3])
                        continue
                    w.busy = None
                    if tag == "error":
                        if os.environ.get("SIMT_RAYCAST_DEBUG"):
                            print(msg[3], file=sys.stderr)
                        raise msg[2]
                    out[idx] = msg[2] if keep else None
                    if timings is not None:
                        timings[idx] = msg[3]
                    left -= 1
                    if on_result is not None:
                        on_result(idx, msg[2])
                    del msg
                for w in self.workers:
                    if w.proc.poll() is not None:
                        self._died(w, specs)
        except BaseException:
            self.close(wait=False)
            raise
        return out

    @staticmethod
    def _died(w: _Worker, specs) -> None:
        try:
            code = w.proc.wait(timeout=5)
        except Exception:
            code = None
        what = f" running {_describe(specs[w.busy])}" if w.busy is not None else ""
        why = (f"killed by signal {-code}" + (" (out of memory?)" if code == -signal.SIGKILL else "")
               if code is not None and code < 0 else f"exit status {code}")
        raise WorkerDied(f"a worker process ended{what}: {why}")


#: A worker keeps to its ray set for a cell at least this share of the costliest cell left.
SAME_RAYSET_SHARE = 0.5


def _pick(pending: list, specs, costs, rayset, fits=lambda _i: True):
    """The next cell for a worker holding ``rayset``, among those that ``fits``; None if none does.

    The costliest cell left of that ray set if it costs at least
    :data:`SAME_RAYSET_SHARE` of the costliest left (making a ray set again
    costs less than such a cell), else the costliest left: long cells start
    first, so the last one to finish is short.
    """
    able = [i for i in pending if fits(i)]  # pending is sorted by cost, descending
    if not able:
        return None
    top = able[0]
    for i in able:
        if costs[i] < SAME_RAYSET_SHARE * costs[top]:
            break
        if specs[i].rayset_key == rayset:
            return i
    return top


def _describe(spec: CellSpec) -> str:
    name = spec.scene if isinstance(spec.scene, str) else getattr(spec.scene, "name", "scene")
    label = f"{spec.variant} {spec.setting}".strip()
    return f"{label} on {spec.kind} rays of {name}"


__all__ = ["CellPool", "CellSpec", "FAMILY_COST", "MIN_PARALLEL_COST", "WorkerDied", "Workspace", "cell_memory",
           "default_workers", "plan_workers", "run_cells", "worth_workers"]
