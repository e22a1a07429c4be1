"""Trace files of traversal runs: the trace contract plus everything needed to check or replay them.

:func:`save_trace` writes a :class:`cachemodel.trace.Trace` whose metadata
names the scene (with its content hash), the BVH and layout parameters, the
address map, the variant and its run parameters and the ray set, and whose
extra arrays hold every ray and its hit, so anyone can check the hits
independently (e.g. with Embree) from the file alone:

==================  =========  ==========================================
extra array         dtype      meaning
==================  =========  ==========================================
ray_origins         float32    (n, 3) ray origins
ray_directions      float32    (n, 3) unit directions
ray_tmin, ray_tmax  float32    (n,) the ray's interval
ray_any_hit         uint8      (n,) 1 for an any-hit ray, 0 for closest hit
ray_pixel           int32      (n,) pixel the ray descends from
hit_tri             int32      (n,) triangle id in the input file's order, -1 miss
hit_t               float32    (n,) hit distance, inf for a miss
==================  =========  ==========================================
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cachemodel.trace import Trace, TraceFormatError, read_trace, write_trace

from .addressmap import AddressMap
from .rays import Hits, RaySet

RAY_EXTRAS = ("ray_origins", "ray_directions", "ray_tmin", "ray_tmax", "ray_any_hit", "ray_pixel", "hit_tri", "hit_t")


@dataclass(frozen=True, eq=False)
class LoadedTrace:
    """A trace file read back: the trace, its rays and hits, and its address map."""

    trace: Trace
    rays: RaySet
    hits: Hits
    address_map: AddressMap

    @property
    def meta(self) -> dict:
        return self.trace.meta


def save_trace(path, result, accel, rays: RaySet, *, compress: bool = False) -> Path:
    """Write a traced run (a :class:`~simt_raycast.traverse.TraversalResult`) to ``path`` atomically."""
    if result.events is None:
        raise ValueError("this run kept no events: run it traced, with keep_events=True")
    scene = accel.scene
    meta = {
        "scene": {"name": scene.name, "source": scene.source, "sha256": scene.sha256,
                  "triangles": int(scene.n_triangles)},
        **accel.params(),
        "variant": {"name": result.variant, **result.params},
        "address_map": result.address_map.to_dict(),
        "rays": {"kind": rays.kind, "count": len(rays), "any_hit": bool(rays.any_hit), "width": rays.width,
                 "height": rays.height, "order": rays.order, "seed": rays.seed, "params": _jsonable(rays.params)},
    }
    if result.stats:
        meta["stats"] = _jsonable(result.stats)  # e.g. ray-list length by depth (leaf thinning)
    extras = {
        "ray_origins": rays.origins, "ray_directions": rays.directions, "ray_tmin": rays.tmin,
        "ray_tmax": rays.tmax, "ray_any_hit": np.full(len(rays), int(rays.any_hit), np.uint8),
        "ray_pixel": rays.pixel, "hit_tri": result.hits.tri, "hit_t": result.hits.t,
    }
    return write_trace(path, Trace(program=result.program, events=result.events, meta=meta, extras=extras),
                       compress=compress)


def load_trace(path) -> LoadedTrace:
    """Read a trace file written by :func:`save_trace`.

    Raises:
        TraceFormatError: not a traversal trace, truncated, damaged or from a newer version.
    """
    trace = read_trace(path)
    missing = [k for k in RAY_EXTRAS if k not in trace.extras]
    if missing or "rays" not in trace.meta or "address_map" not in trace.meta:
        raise TraceFormatError(f"{path}: a trace, but not of a traversal run (lacks {missing or 'ray metadata'})")
    x = trace.extras
    rm = trace.meta["rays"]
    if len(x["hit_tri"]) != trace.n_lanes:
        raise TraceFormatError(f"{path}: {len(x['hit_tri'])} hits for {trace.n_lanes} lanes")
    try:
        rays = RaySet(kind=rm["kind"], origins=x["ray_origins"], directions=x["ray_directions"], tmin=x["ray_tmin"],
                      tmax=x["ray_tmax"], any_hit=bool(rm["any_hit"]), pixel=x["ray_pixel"], width=rm["width"],
                      height=rm["height"], order=rm["order"], seed=rm["seed"], params=rm.get("params", {}))
        hits = Hits(tri=x["hit_tri"], t=x["hit_t"])
    except (ValueError, TypeError, KeyError) as exc:
        raise TraceFormatError(f"{path}: inconsistent ray arrays: {exc}") from None
    return LoadedTrace(trace=trace, rays=rays, hits=hits, address_map=AddressMap.from_dict(trace.meta["address_map"]))


def _jsonable(d):
    if isinstance(d, dict):
        return {str(k): _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if isinstance(d, (np.integer,)):
        return int(d)
    if isinstance(d, (np.floating,)):
        return float(d)
    if isinstance(d, np.ndarray):
        return d.tolist()
    return d
