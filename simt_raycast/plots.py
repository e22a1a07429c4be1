"""Plots of experiments (matplotlib, imported only when a plot is asked for).

Each function draws on an Axes it is given, or on a new figure, and returns
the Axes, so notebooks can compose them and scripts can save them.
"""

from __future__ import annotations

import numpy as np


def _axes(ax):
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt

    return plt.figure(figsize=(7, 4)).gca()


def simd_efficiency_by_depth(comparison, variant: str = "stack-lds", ax=None):
    """SIMD efficiency per BVH depth for each ray type: the thinning of active lanes with depth."""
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
    ax = _axes(ax)
    rows = comparison.rows()
    kinds = list(dict.fromkeys(r["rays"] for r in rows))
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    width = 0.8 / max(len(variants), 1)
    x = np.arange(len(kinds))
    for i, v in enumerate(variants):
        vals = [next((r[metric] for r in rows if r["rays"] == k and r["variant"] == v), np.nan) for k in kinds]
        ax.bar(x + i * width, vals, width, label=v)
    ax.set_xticks(x + width * (len(variants) - 1) / 2, kinds)
    ax.set_ylabel(metric.replace("_", " "))
    ax.set_title(f"{comparison.scene} on {comparison.gpu.name}")
    ax.legend()
    return ax


def plot_leaf_thinning(comparison, kind: str = "bounce1", axes=None):
    """Leaf thinning of every variant on one ray type: why ray streaming loses or wins.

    Left: SIMD efficiency per BVH depth (active lanes of the wave instructions working
    at each depth) for every variant. Right: the mean ray-list length per node visit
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
    runs = [r for r in comparison.runs if r.kind == kind]
    if not runs:
        raise ValueError(f"the comparison has no {kind!r} runs (has {sorted({r.kind for r in comparison.runs})})")
    if axes is None:
        import matplotlib.pyplot as plt

        axes = plt.figure(figsize=(12, 4)).subplots(1, 2)
    left, right = axes
    for r in runs:
        by_depth = r.sim.simd_efficiency_by_depth()
        d = np.array(sorted(by_depth))
        left.plot(d, [by_depth[k] for k in d], marker="o", ms=2, label=r.variant)
        lengths = r.traversal.stats.get("ray_list_length_by_depth") if r.traversal.stats else None
        if lengths:
            dl = np.array(sorted(int(k) for k in lengths))
            right.plot(dl, [lengths[k] if k in lengths else lengths[str(k)] for k in dl], marker="o", ms=2,
                       label=r.variant)
    left.set_xlabel("BVH depth")
    left.set_ylabel("SIMD efficiency")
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
