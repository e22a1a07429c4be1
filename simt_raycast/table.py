"""The variant table in the layout of the Fury X measurements.

Per scene, one row per traversal variant (registry order, with the
measurement names it answers to; a row per variant and value when a
parameter is given several values, e.g. ``--workgroup-size 64,128``, labelled
``stream-ray-copy workgroup_size=128``) and one column per ray type, preceded by
``total``: the rate of the whole frame's rays, i.e. all ray types' rays over
the sum of their simulated times. The same grid is available for every
metric of :data:`METRICS`; totals of the other metrics are pooled the same
way (SIMD efficiency = all active lanes over all lane slots, hit rates = all
hits over all accesses, ...), never averaged over ray types.

A cell whose hits disagree with Embree (unexplained differences, not ties on
shared edges nor grazes at silhouettes) is marked with ``*`` in text and Markdown and carries its count
in CSV and JSON::

    from simt_raycast.table import measure
    t = measure(["bumpy"], kinds=("primary", "ao"), resolution=(64, 48))
    print(t.text("mrays_per_s"))
    t.csv()    # tidy: one row per scene x variant x ray type x metric
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field

from .tablecell import METRICS, Cell
from .variants import VARIANTS

#: The column that pools every ray type of a row.
TOTAL = "total"

#: Marks a cell whose hits disagree with Embree.
MARK = "*"


def check_metrics(metrics) -> list:
    """The metric names asked for (default: all), checked; raises ValueError naming an unknown one."""
    metrics = list(METRICS) if metrics is None else list(metrics)
    for m in metrics:
        if m not in METRICS:
            raise ValueError(f"unknown metric {m!r}; choose from {', '.join(METRICS)}")
    if not metrics:
        raise ValueError("no metric asked for")
    return metrics


@dataclass
class SceneBlock:
    """One scene's grid: variants (registry order) by ray types."""

    scene: str
    triangles: int
    variants: list
    kinds: list
    cells: dict = field(default_factory=dict)  #: (variant, kind) -> Cell
    notes: dict = field(default_factory=dict)  #: kind -> why it has no rays, for a ray type without any
    resolution: tuple = ()  #: primary ray resolution (width, height) the scene was traced at

    def cell(self, variant: str, kind: str) -> Cell:
        """The cell of a variant and a ray type, or of its pooled row for ``kind == "total"``."""
        if variant not in self.variants:
            raise ValueError(f"variant {variant!r} is not in the table of {self.scene}; it has "
                             f"{', '.join(self.variants)}")
        if kind == TOTAL:
            return sum((self.cells[(variant, k)] for k in self.kinds if (variant, k) in self.cells), Cell())
        if (variant, kind) not in self.cells:
            raise ValueError(f"ray type {kind!r} is not in the table of {self.scene} for {variant}; it has "
                             f"{', '.join([TOTAL] + [k for k in self.kinds if (variant, k) in self.cells])}")
        return self.cells[(variant, kind)]


@dataclass
class VariantTable:
    """The measurements' layout for one or more scenes, for every metric.

    Attributes:
        hardware: the GPU model's name.
        resolution: primary ray resolution (width, height).
        blocks: one :class:`SceneBlock` per scene, in the order measured.
    """

    hardware: str
    resolution: tuple
    blocks: list = field(default_factory=list)
    #: ``(label, dispatch_fill)`` of every run measured (:func:`simt_raycast.experiment.dispatch_fill`)
    dispatches: list = field(default_factory=list)

    def underfill_warning(self) -> str | None:
        """One line naming the runs whose dispatch underfilled the GPU model, or None."""
        from .experiment import underfill_warning

        return underfill_warning(self.dispatches, self.hardware)

    @classmethod
    def from_comparison(cls, comparison, resolution=None) -> "VariantTable":
        """The table of one :class:`~simt_raycast.experiment.Comparison` (one scene).

        Args:
            comparison: its runs.
            resolution: the primary ray resolution for the title (default: the comparison's own).
        """
        from .experiment import dispatch_fill

        if not resolution:
            resolution = getattr(comparison, "resolution", ())
        t = cls(hardware=comparison.gpu.name, resolution=tuple(resolution) if resolution else ())
        t.add_runs(comparison.accel.scene, comparison.runs, resolution=t.resolution)
        t.dispatches = [(f"{comparison.scene} {r.variant} {r.kind}", dispatch_fill(r.sim)) for r in comparison.runs]
        return t

    def add_runs(self, scene, runs, resolution: tuple = ()) -> None:
        """Add runs of ``scene`` (a Scene), traced at ``resolution``, to its block (made on first use)."""
        for r in runs:
            # a row a variant, or a variant and setting when a parameter was given several values
            self.add_cell(scene, getattr(r, "label", r.variant), r.kind, Cell.of_run(r), resolution)

    def add_cell(self, scene, row: str, kind: str, cell: "Cell", resolution: tuple = ()) -> None:
        """Add the cell of row ``row`` (a variant, or a variant and setting) on ``kind`` rays of ``scene``
        (a Scene), traced at ``resolution``, to its block (made on first use)."""
        from .experiment import no_rays_note

        block = next((b for b in self.blocks if b.scene == scene.name), None)
        if block is None:
            block = SceneBlock(scene=scene.name, triangles=scene.n_triangles, variants=[], kinds=[],
                               resolution=tuple(resolution))
            self.blocks.append(block)
        block.cells[(row, kind)] = cell
        if not cell.rays:
            block.notes[kind] = no_rays_note(kind, scene)
        if kind not in block.kinds:
            block.kinds.append(kind)
        if row not in block.variants:
            block.variants.append(row)
        block.variants = _registry_order(block.variants)

    def value(self, scene: str, variant: str, kind: str, metric: str):
        """One cell's value; ``variant`` may be a measurement name, ``kind`` may be ``"total"``.

        Raises:
            ValueError: the scene, variant or ray type is not in the table, or the metric is unknown.
        """
        block = self._block(scene)
        if variant not in block.variants:
            base, setting = _base(variant), _setting(variant)
            alias = next((n for n, v in VARIANTS.items() if base in v.aliases), None)
            variant = f"{alias} {setting}".strip() if alias else variant
        return block.cell(variant, kind).value(metric)

    def _block(self, scene: str) -> SceneBlock:
        for b in self.blocks:
            if b.scene == scene:
                return b
        raise ValueError(f"scene {scene!r} is not in the table; it has {', '.join(b.scene for b in self.blocks)}")

    # --- formats ------------------------------------------------------------------------------------------

    def _grid(self, block: SceneBlock, metric: str):
        cols = [TOTAL] + list(block.kinds)
        rows = []
        # in a block with a mark, unmarked values get a blank in its place so that the digits stay aligned
        pad = " " if any(c.embree_unexplained for c in block.cells.values()) else ""
        for v in block.variants:
            cells = []
            for k in cols:
                if k != TOTAL and (v, k) not in block.cells:
                    cells.append("")
                    continue
                c = block.cell(v, k)
                cells.append(_fmt(metric, c.value(metric)) + (MARK if c.embree_unexplained else pad))
            rows.append([v, ", ".join(_aliases(v)) or "-"] + cells)  # "-": a variant with no measurement name
        return ["variant", "measurement name"] + cols, rows

    def _resolution(self, block: SceneBlock) -> tuple:
        return block.resolution or self.resolution

    def _title(self, block: SceneBlock, metric: str) -> str:
        r = self._resolution(block)
        res = f", {r[0]}x{r[1]}" if r else ""
        return f"{block.scene} ({block.triangles:,} triangles), {self.hardware} model{res}: {METRICS[metric][0]}"

    def _footnote(self, block: SceneBlock) -> str:
        bad = sum(c.embree_unexplained for c in block.cells.values())
        lines = [f"{MARK} hits differ from Embree ({bad:,} rays; ties at shared edges and grazes at silhouette "
                 "edges, which are explained, excluded)"] if bad else []
        lines += [block.notes[k] for k in block.kinds if k in block.notes]
        return "\n".join(lines)

    def text(self, metric: str = "mrays_per_s") -> str:
        """Plain-text blocks, one per scene, of one metric."""
        check_metrics([metric])
        out = []
        for b in self.blocks:
            header, rows = self._grid(b, metric)
            out += [self._title(b, metric), _aligned(header, rows)]
            if self._footnote(b):
                out.append(self._footnote(b))
            out.append("")
        return "\n".join(out).rstrip("\n")

    def markdown(self, metric: str = "mrays_per_s") -> str:
        """GitHub Markdown tables, one per scene, of one metric."""
        check_metrics([metric])
        out = []
        for b in self.blocks:
            header, rows = self._grid(b, metric)
            out += [f"**{self._title(b, metric)}**", "",
                    "| " + " | ".join(header) + " |",
                    "|" + "|".join(["---", "---"] + ["---:"] * (len(header) - 2)) + "|"]
            out += ["| " + " | ".join([f"`{r[0]}`"] + [x.rstrip().replace("*", "\\*") for x in r[1:]]) + " |"
                    for r in rows]
            if self._footnote(b):
                out += [""] + [line.replace("*", "\\*", 1) + "  " for line in self._footnote(b).splitlines()]
            out.append("")
        return "\n".join(out).rstrip("\n")

    def records(self, metrics=None) -> list:
        """Tidy rows: one per scene x variant x ray type (``total`` first) x metric.

        Numeric metrics fill ``value``; ``bound`` fills ``label`` (``value`` is NaN), so a
        value column stays numeric for pandas.
        """
        metrics = check_metrics(metrics)
        out = []
        for b in self.blocks:
            r = self._resolution(b)
            res = f"{r[0]}x{r[1]}" if r else ""
            for v in b.variants:
                for k in [TOTAL] + list(b.kinds):
                    if k != TOTAL and (v, k) not in b.cells:
                        continue
                    c = b.cell(v, k)
                    for m in metrics:
                        x = c.value(m)
                        out.append({"scene": b.scene, "variant": _base(v), "setting": _setting(v),
                                    "aliases": " ".join(_aliases(v)), "rays": k,
                                    "metric": m, "value": float("nan") if m == "bound" else float(x),
                                    "label": x if m == "bound" else "", "n_rays": c.rays,
                                    "embree_unexplained": c.embree_unexplained, "hardware": self.hardware,
                                    "resolution": res})
        return out

    def csv(self, metrics=None) -> str:
        """The tidy rows of :meth:`records` as CSV (NaN as an empty field)."""
        rows = self.records(metrics)
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["scene"], lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if isinstance(x, float) and math.isnan(x) else x) for k, x in r.items()})
        return buf.getvalue()

    def to_dict(self, metrics=None) -> dict:
        """JSON-ready: per scene, per variant, per column (``total`` first) the metrics and Embree count."""
        metrics = check_metrics(metrics)
        scenes = []
        for b in self.blocks:
            variants = []
            for v in b.variants:
                cols = {}
                for k in [TOTAL] + list(b.kinds):
                    if k != TOTAL and (v, k) not in b.cells:
                        continue
                    c = b.cell(v, k)
                    cols[k] = {m: _json_num(c.value(m)) for m in metrics}
                    cols[k].update(rays=c.rays, embree_unexplained=c.embree_unexplained)
                variants.append({"name": _base(v), "setting": _setting(v), "aliases": list(_aliases(v)),
                                 "columns": cols})
            scenes.append({"name": b.scene, "triangles": b.triangles, "ray_types": list(b.kinds),
                           "resolution": list(self._resolution(b)), "variants": variants})
        out = {"hardware": self.hardware, "resolution": list(self.resolution), "metrics": metrics,
               "scenes": scenes}
        warning = self.underfill_warning()
        if warning:
            out["warnings"] = [warning]
        return out

    def format(self, fmt: str = "text", metrics=None) -> str:
        """The table as ``text``, ``md``, ``csv`` or ``json``.

        Args:
            fmt: the format.
            metrics: metric names; text and md print one grid per metric (default
                ``mrays_per_s``), csv and json hold them all (default: every metric).
        """
        if fmt in ("text", "md"):
            ms = check_metrics(metrics if metrics else ["mrays_per_s"])
            draw = self.text if fmt == "text" else self.markdown
            return "\n\n".join(draw(m) for m in ms)
        if fmt == "csv":
            return self.csv(metrics)
        if fmt == "json":
            return json.dumps(self.to_dict(metrics), indent=2, allow_nan=False) + "\n"
        raise ValueError(f"unknown table format {fmt!r}; choose from text, md, csv, json")


def measure(scenes, *, variants=None, kinds=("primary", "ao", "bounce1", "bounce2", "bounce3"),
            resolution=None, gpu=None, calibration=None, progress=None, workers=None, ray_progress=None,
            on_ray_set=None, cache=None, scheduler=None, on_todo=None, log=None, memory=None,
            **params) -> VariantTable:
    """Trace and simulate every variant on every ray type of each scene, and lay the results out.

    Every (scene, ray type, variant) is a cell (:mod:`simt_raycast.cells`); all the
    table's cells run concurrently on worker processes (one a core by default) and
    each run is reduced to its table cell as it finishes.

    Args:
        scenes: scene names, paths or Scenes (or one of them).
        variants: variant names or aliases (default: every registered variant).
        kinds: ray types (or one, as a string).
        resolution: primary ray resolution (width, height), or ``"WxH"``; None: each scene's
            :func:`~simt_raycast.experiment.default_resolution` (512x384 for a real scene, 256x192
            for a built-in one).
        gpu, calibration: the GPU model (default: Fury X, shipped calibration).
        progress: called with 1 after each run finished (the grid has scenes x kinds x variants runs).
        workers: worker processes (1: serially in this process; default: see
            :func:`simt_raycast.cells.run_cells`).
        ray_progress: called with the rays finished after each slice of any run.
        on_ray_set: called with ``(kind, n_rays)`` when each scene's ray set of a kind is first made.
        cache: a results folder (or :class:`~simt_raycast.cellcache.CellCache`): cells with a record
            there are read, not run, and every cell run is written there as it finishes, so an
            interrupted table resumes and a repeated one is read back (default: no cache).
        scheduler: run the cells on a Dask cluster: its address, or ``"local"`` for a LocalCluster
            of ``workers`` processes (default: this machine's worker processes).
        on_todo: called with the number of cells to run (those without a record), before any runs.
        log: called with a line of text for what is worth telling (a damaged record, the dashboard).
        memory: the bytes this machine's processes may use together (default 2 GiB, see
            :func:`simt_raycast.cells.memory_budget`).
        **params: passed to :func:`~simt_raycast.experiment.compare` (order, seed, ao_samples,
            stack_entries, leaf_size, kernel parameters).

    Returns:
        A :class:`VariantTable`.
    """
    from cachemodel.hardware import FURY_X, as_gpu
    from cachemodel.simulate import as_calibration, check_progress

    from .catalogue import check_scene_arg
    from .cellcache import CellCache, run_records
    from .experiment import as_resolution, check_kinds, check_variant_names
    from .variants import split_params

    # every argument checked before the first scene is loaded
    gpu = FURY_X if gpu is None else as_gpu(gpu)
    calibration = as_calibration(calibration)
    if resolution is not None:
        resolution = as_resolution(resolution)
    scenes = [scenes] if not isinstance(scenes, (list, tuple)) else list(scenes)
    if not scenes:
        raise ValueError("scenes names no scene")
    for s in scenes:
        check_scene_arg(s)
    kinds = list(check_kinds(kinds))
    split_params(check_variant_names(variants), {k: v for k, v in params.items() if k not in _COMPARE_ARGS})
    check_progress(progress)
    check_progress(ray_progress)
    if cache is not None and not isinstance(cache, CellCache):
        cache = CellCache(cache)
    plans = plan_table(scenes, variants=variants, kinds=kinds, resolution=resolution, gpu=gpu,
                       calibration=calibration, machine_memory=scheduler in (None, "local"), **params)

    def ticked(_i, _rec, cached):
        if progress is not None and not cached:
            progress(1)

    records = run_records([c for p in plans for c in p.cells], cache=cache, workers=workers, scheduler=scheduler,
                          progress=ray_progress, on_ray_set=on_ray_set, on_record=ticked, log=log,
                          workspace=plans_workspace(plans), memory=memory,
                          on_todo=None if on_todo is None else (lambda todo: on_todo(len(todo))))
    return table_of(plans, records, gpu, table_resolutions(scenes, resolution))


def plan_table(scenes, *, variants=None, kinds=(), resolution=None, gpu=None, calibration=None,
               machine_memory: bool = True, **params) -> list:
    """The :class:`~simt_raycast.experiment.Plan` of each scene of a table (its arguments checked by
    :func:`measure`): cells of every ray type and variant, at the scene's resolution (``resolution``,
    or the scene's default), no per-ray arrays kept."""
    from .experiment import plan_cells

    return [plan_cells(s, variants=variants, kinds=kinds, resolution=res, gpu=gpu, calibration=calibration,
                       machine_memory=machine_memory, **{"keep_per_ray": False, **params})
            for s, res in zip(scenes, table_resolutions(scenes, resolution))]


def table_resolutions(scenes, resolution=None) -> list:
    """Each scene's resolution in a table: ``resolution``, or (None) the scene's own default
    (512x384 for a real scene, 256x192 for a built-in one)."""
    from .experiment import default_resolution

    return [tuple(resolution) if resolution is not None else tuple(default_resolution(s)) for s in scenes]


def plans_workspace(plans):
    """A :class:`~simt_raycast.cells.Workspace` holding the scenes and trees of ``plans``."""
    from .cells import Workspace

    ws = Workspace()
    for p in plans:
        ws.add(p.accel, p.cells[0].leaf_size if p.cells else 1)
    return ws


def table_of(plans, records, gpu, resolutions=None) -> "VariantTable":
    """The table of ``plans`` from their cells' records (in the plans' cell order); ``resolutions``: each
    plan's (default: the plan's own)."""
    resolutions = [tuple(p.resolution) for p in plans] if resolutions is None else [tuple(r) for r in resolutions]
    common = set(resolutions)
    table = VariantTable(hardware=gpu.name, resolution=common.pop() if len(common) == 1 else ())
    owner = [(p, res) for p, res in zip(plans, resolutions) for _ in p.cells]
    for (p, res), rec in zip(owner, records):  # in the order of the plans, whatever the order they finished in
        table.add_cell(p.scene, rec["label"], rec["kind"], Cell.from_dict(rec["cell"]), resolution=res)
        table.dispatches.append((f"{p.scene.name} {rec['label']} {rec['kind']}", rec["fill"]))
    return table


#: compare()'s own keyword arguments that measure() passes on beside the variants' parameters.
_COMPARE_ARGS = ("order", "seed", "ao_samples", "leaf_size", "timing", "chunk_lanes", "keep_per_ray", "on_run")


def _base(row: str) -> str:
    """The variant of a row label (``"stream-ray-copy workgroup_size=128"`` -> ``"stream-ray-copy"``)."""
    return row.split(" ", 1)[0]


def _setting(row: str) -> str:
    """The setting of a row label, ``""`` for a plain variant row."""
    return row.split(" ", 1)[1] if " " in row else ""


def _registry_order(names) -> list:
    """Rows in registry order of their variants; a variant's settings in the order they came."""
    names = list(names)
    order = {n: i for i, n in enumerate(VARIANTS)}
    return sorted(names, key=lambda n: (order.get(_base(n), len(order)), names.index(n)))


def _aliases(name: str) -> tuple:
    v = VARIANTS.get(_base(name))
    return tuple(v.aliases) if v is not None else ()


def _fmt(metric: str, x) -> str:
    if isinstance(x, float) and math.isnan(x):
        return "-"
    return METRICS[metric][1].format(x)


def _json_num(x):
    return None if isinstance(x, float) and math.isnan(x) else x


def _aligned(header: list, rows: list) -> str:
    # first two columns (names) left-aligned, numbers right-aligned
    cols = list(zip(header, *rows)) if rows else [(h,) for h in header]
    widths = [max(len(str(c)) for c in col) for col in cols]

    def line(r):
        return "  ".join(str(c).ljust(w) if i < 2 else str(c).rjust(w) for i, (c, w) in enumerate(zip(r, widths)))

    return "\n".join([line(header), "  ".join("-" * w for w in widths)] + [line(r) for r in rows])
