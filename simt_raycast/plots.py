"""Plots of experiments (matplotlib, imported only when a plot is asked for).

Each function draws on an Axes it is given, or on a new figure, and returns
the Axes, so notebooks can compose them and scripts can save them.
"""

from __future__ import annotations

import numpy as np


#: Readable axis labels of the headline metrics (keys of ``Run.row()``).
METRIC_LABELS = {"mrays_per_s": "Mrays/s", "simd_efficiency": "SIMD efficiency", "lines_per_request":
                 "cache lines per memory instruction", "l1_hit_rate": "L1 hit rate", "l2_hit_rate": "L2 hit rate",
                 "bank_conflict_rate": "LDS bank-conflict cycles per LDS cycle", "waves_per_cu": "waves per CU"}


def _check_comparison(comparison) -> None:
    from .experiment import Comparison

    if not isinstance(comparison, Comparison):
        raise TypeError(f"comparison must be a Comparison (simt_raycast.compare(...)), got {type(comparison).__name__}")


def _check_runs(runs) -> list:
    """``runs`` as a non-empty list of Runs that kept their per-ray results (TypeError / ValueError)."""
    from .cellrun import Run

    try:
        runs = list(runs)
    except TypeError:
        runs = [runs]
    for r in runs:
        if not isinstance(r, Run):
            raise TypeError(f"runs must be Runs of a Comparison (simt_raycast.compare(...).runs), got "
                            f"{type(r).__name__}")
        if r.traversal is None:
            raise ValueError(f"the {r.variant} {r.kind} run kept no per-ray results: compare(..., keep_per_ray=True)")
    if not runs:
        raise ValueError("no run to draw")
    return runs


def _axes(ax):
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt

    return plt.figure(figsize=(7, 4)).gca()


def simd_efficiency_by_depth(comparison, variant: str = "stack-lds", ax=None):
    """SIMD efficiency per BVH depth for each ray type: the thinning of active lanes with depth."""
    _check_comparison(comparison)
    if variant not in {r.variant for r in comparison.runs}:
        raise ValueError(f"the comparison has no {variant!r} runs (has {sorted({r.variant for r in comparison.runs})})")
    ax = _axes(ax)
    for r in comparison.runs:
        if r.variant != variant:
            continue
        by_depth = r.sim.simd_efficiency_by_depth()
        d = np.array(sorted(by_depth))
        ax.plot(d, [by_depth[k] for k in d], marker="o", ms=3, label=r.kind)
    ax.set_xlabel("BVH depth")
    ax.set_ylabel("SIMD efficiency")
    ax.set_ylim(0, 1)
    ax.set_title(f"{comparison.scene}: {variant}")
    ax.legend()
    return ax


def metric_by_variant(comparison, metric: str = "mrays_per_s", ax=None):
    """A grouped bar chart of one headline metric (a key of ``Run.row()``), variants by ray type."""
    _check_comparison(comparison)
    rows = comparison.rows()
    numeric = [k for k, v in rows[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)] if rows else []
    if metric not in numeric:
        raise ValueError(f"unknown metric {metric!r}; choose from {', '.join(numeric)}")
    ax = _axes(ax)
    kinds = list(dict.fromkeys(r["rays"] for r in rows))
    label = (lambda r: f"{r['variant']} {r['setting']}" if r.get("setting") else r["variant"])  # noqa: E731
    variants = list(dict.fromkeys(label(r) for r in rows))
    width = 0.8 / max(len(variants), 1)
    x = np.arange(len(kinds))
    for i, v in enumerate(variants):
        vals = [next((r[metric] for r in rows if r["rays"] == k and label(r) == v), np.nan) for k in kinds]
        ax.bar(x + i * width, vals, width, label=v)
    ax.set_xticks(x + width * (len(variants) - 1) / 2, kinds)
    ax.set_ylabel(METRIC_LABELS.get(metric, metric.replace("_", " ")))
    ax.set_title(f"{comparison.scene} on {comparison.gpu.name}: {METRIC_LABELS.get(metric, metric)}")
    ax.legend()
    return ax


# --- per-pixel pictures ---------------------------------------------------------------------------------------

#: Per-pixel metric -> its colour-bar label. Per-ray counts come from the traversal; per-wave
#: numbers from the simulation's ``per_wave`` statistics, given to every ray of the wave.
PIXEL_METRICS = {
    "nodes": "nodes fetched",
    "tris": "triangles tested",
    "simd_efficiency": "SIMD efficiency (lane instructions) of the wave that traced the pixel",
    "l1_misses": "L1 misses of the pixel's wave, per ray of the wave",
}


def per_ray(run, metric: str) -> np.ndarray:
    """One value per ray (dispatch order) of a :class:`~simt_raycast.cellrun.Run`.

    Args:
        run: the run (its ``traversal`` per-ray counters and its ``sim.per_wave`` statistics).
        metric: a key of :data:`PIXEL_METRICS`.

    Raises:
        ValueError: unknown metric, or a simulation without per-wave statistics.
    """
    if metric not in PIXEL_METRICS:
        raise ValueError(f"unknown per-pixel metric {metric!r}; choose from {', '.join(PIXEL_METRICS)}")
    if metric == "nodes":
        return np.asarray(run.traversal.nodes, dtype=np.float64)
    if metric == "tris":
        return np.asarray(run.traversal.tris, dtype=np.float64)
    pw = getattr(run.sim, "per_wave", None) or {}
    n = len(run.traversal.nodes)
    ws = run.sim.gpu.wave_size
    n_waves = -(-n // ws)
    need = ("lane_instructions", "active_lanes") if metric == "simd_efficiency" else ("l1_misses",)
    if any(k not in pw or len(pw[k]) != n_waves for k in need):
        raise ValueError(f"the simulation of {run.variant} has no per-wave {'/'.join(need)} for its {n_waves} waves")
    wave = np.arange(n, dtype=np.int64) // ws
    if metric == "simd_efficiency":
        instr = np.asarray(pw["lane_instructions"], dtype=np.float64)  # wave-uniform ones left out
        with np.errstate(invalid="ignore", divide="ignore"):
            eff = np.where(instr > 0, np.asarray(pw["active_lanes"], np.float64) / (ws * instr), np.nan)
        return eff[wave]
    rays_in_wave = np.bincount(wave, minlength=n_waves).astype(np.float64)
    return (np.asarray(pw["l1_misses"], np.float64) / rays_in_wave)[wave]


def pixel_image(values: np.ndarray, rays) -> np.ndarray:
    """Per-ray values as a ``(height, width)`` image: the mean over each pixel's rays.

    Pixels without a ray (secondary ray sets have fewer rays than pixels) are NaN.

    Args:
        values: ``(n,)`` one value per ray of ``rays``, in dispatch order.
        rays: the :class:`~simt_raycast.rays.RaySet` (its ``pixel`` maps rays to pixels).
    """
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (len(rays),):
        raise ValueError(f"{values.shape[0] if values.ndim else 0} values for {len(rays)} rays")
    npx = rays.width * rays.height
    total = np.bincount(rays.pixel, weights=values, minlength=npx)
    count = np.bincount(rays.pixel, minlength=npx)
    with np.errstate(invalid="ignore", divide="ignore"):
        img = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return img.reshape(rays.height, rays.width)


def pixel_picture(runs, rays, metric: str = "nodes", axes=None, titles=None):
    """Per-pixel images of one metric for one or more runs of the same rays, on one colour scale.

    Args:
        runs: runs (:class:`~simt_raycast.cellrun.Run`) of ``rays``, drawn side by side.
        rays: their ray set.
        metric: a key of :data:`PIXEL_METRICS`.
        axes: as many Axes as runs (default: a new figure).
        titles: one title per run (default: variant and ray type).

    Returns:
        The Figure.
    """
    from .rays import RaySet

    runs = _check_runs(runs)
    if not isinstance(rays, RaySet):
        raise TypeError(f"rays must be a RaySet (the rays the runs traced), got {type(rays).__name__}")
    if metric not in PIXEL_METRICS:
        raise ValueError(f"unknown per-pixel metric {metric!r}; choose from {', '.join(PIXEL_METRICS)}")
    import matplotlib.pyplot as plt

    images = [pixel_image(per_ray(r, metric), rays) for r in runs]
    if axes is None:
        aspect = rays.height / max(rays.width, 1)
        fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs) + 1.2, 4.2 * aspect + 0.8), squeeze=False,
                                 layout="constrained")
        axes = list(axes[0])
    else:
        axes = list(np.atleast_1d(axes))
        fig = axes[0].figure
    if len(axes) != len(runs):
        raise ValueError(f"{len(axes)} axes for {len(runs)} runs")
    finite = np.concatenate([im[np.isfinite(im)] for im in images])
    if metric == "simd_efficiency":
        lo, hi = 0.0, 1.0
    else:
        lo, hi = (0.0, float(finite.max())) if len(finite) else (0.0, 1.0)
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.85")  # grey: pixels without a ray
    for ax, im, r, i in zip(axes, images, runs, range(len(runs))):
        shown = ax.imshow(np.ma.masked_invalid(im), cmap=cmap, vmin=lo, vmax=hi if hi > lo else lo + 1,
                          interpolation="nearest")
        ax.set_title(titles[i] if titles else f"{r.label}, {r.kind}", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(shown, ax=axes, shrink=0.85, label=PIXEL_METRICS[metric])
    return fig


def save_pixel_picture(path, scene, variants, *, kind: str = "primary", metric: str = "nodes",
                       resolution=(256, 192), order: str = "tile8", seed: int = 0, ao_samples: int = 1,
                       dpi: int = 120, **compare_kwargs):
    """Trace and simulate one or two variants on one ray type and write their per-pixel picture as PNG.

    Args:
        path: the PNG file (written atomically).
        scene: a scene name, path or Scene.
        variants: one or two variant names, drawn side by side on a shared colour scale.
        kind, resolution, order, seed, ao_samples: the rays (see :func:`simt_raycast.rays.make_rays`).
        metric: a key of :data:`PIXEL_METRICS`.
        dpi: resolution of the PNG.
        **compare_kwargs: passed to :func:`~simt_raycast.experiment.compare` (gpu, calibration, ...).

    Returns:
        The path written.
    """
    import io
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt

    from cachemodel.atomicio import atomic_write

    from .experiment import compare
    from .rays import make_rays
    from .reference import reference_for

    from .catalogue import as_scene, check_scene_arg
    from .experiment import as_resolution, check_variant_names

    if metric not in PIXEL_METRICS:
        raise ValueError(f"unknown per-pixel metric {metric!r}; choose from {', '.join(PIXEL_METRICS)}")
    check_scene_arg(scene)
    w, h = as_resolution(resolution)
    variants = check_variant_names(variants)
    if len(variants) > 2:
        raise ValueError(f"variants: one or two are drawn side by side, got {len(variants)}")
    sc = as_scene(scene)
    cmp = compare(sc, variants=variants, kinds=(kind,), resolution=(w, h), order=order, seed=seed,
                  ao_samples=ao_samples, **compare_kwargs)
    # the same deterministic rays compare traced, for their pixels
    rays = make_rays(sc, kind, w, h, order=order, seed=seed, ao_samples=ao_samples, reference=reference_for(sc))
    fig = pixel_picture(cmp.runs, rays, metric)
    fig.suptitle(f"{sc.name}, {w}x{h}, {cmp.gpu.name} model", fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    with atomic_write(path, "wb") as f:
        f.write(buf.getvalue())
    return Path(path)


def plot_leaf_thinning(comparison, kind: str = "bounce1", axes=None):
    """Leaf thinning of every variant on one ray type: why ray streaming loses or wins.

    Left: SIMD efficiency per BVH depth (active lanes of the lane instructions working
    at each depth; wave-uniform instructions, issued once for the whole wave, are left
    out) for every variant. Right: the mean ray-list length per node visit
    against depth for the variants that keep ray lists (``TraversalResult.stats
    ["ray_list_length_by_depth"]``, the cooperative ones); a list shorter than the
    workgroup leaves lanes idle.

    Args:
        comparison: a :class:`simt_raycast.experiment.Comparison` holding runs of ``kind``.
        kind: the ray type to draw.
        axes: two Axes to draw on, or None for a new figure.

    Returns:
        The two Axes.

    Raises:
        ValueError: the comparison has no run of ``kind``.
    """
    _check_comparison(comparison)
    runs = [r for r in comparison.runs if r.kind == kind]
    if not runs:
        raise ValueError(f"the comparison has no {kind!r} runs (has {sorted({r.kind for r in comparison.runs})})")
    if axes is None:
        import matplotlib.pyplot as plt

        axes = plt.figure(figsize=(12, 4)).subplots(1, 2)
    left, right = axes
    styles = {}
    for r in runs:
        c = variant_colour(r.variant)
        # a variant's settings (a parameter given several values) share its colour, one line style each
        ls = styles.setdefault(r.variant, {}).setdefault(r.setting, ("-", "--", ":", "-.")[
            len(styles[r.variant]) % 4])
        by_depth = r.sim.simd_efficiency_by_depth()
        d = np.array(sorted(by_depth))
        left.plot(d, [by_depth[k] for k in d], marker="o", ms=2, label=r.label, color=c, linestyle=ls)
        lengths = r.stats.get("ray_list_length_by_depth")
        if lengths:
            dl = np.array(sorted(int(k) for k in lengths))
            right.plot(dl, [lengths[k] if k in lengths else lengths[str(k)] for k in dl], marker="o", ms=2,
                       label=r.label, color=c, linestyle=ls)
    left.set_xlabel("BVH depth")
    left.set_ylabel("SIMD efficiency (lane instructions)")
    left.set_ylim(0, 1)
    left.set_title(f"{comparison.scene} {kind}: active lanes by depth")
    left.legend(fontsize=7)
    right.set_xlabel("BVH depth")
    right.set_ylabel("rays in the node's list (mean)")
    right.set_yscale("log")
    right.set_title(f"{comparison.scene} {kind}: ray-list length by depth")
    if right.lines:
        right.legend(fontsize=7)
    return left, right


def variant_colour(name: str):
    """The colour of a variant in every plot: its place in the registry on matplotlib's 20-colour ``tab20``.

    The same variant keeps its colour whichever others share a plot (the registry
    holds more variants than matplotlib's default ten colours).
    """
    import matplotlib

    from .variants import VARIANTS, get_variant

    names = list(VARIANTS)
    v = get_variant(name).name
    return matplotlib.colormaps["tab20"](names.index(v) % 20)
