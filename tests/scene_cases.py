"""Scenes the traversal tests run on, and their accelerators built once per test session."""

import pytest

from simt_raycast.catalogue import load_scene, scene_dir
from simt_raycast.accel import build_accel
from simt_raycast.rays import make_rays
from simt_raycast.reference import compare_hits, reference_for
from simt_raycast.variants import EARLIER_CONFIGURATIONS

#: Every catalogued file scene the traversal tests use; conference has 53,627 degenerate
#: triangles (16%), which must never be hit.
FILE_SCENES = ("teapot", "cornell_box", "bunny", "sponza", "conference")

_ACCEL = {}


def scene_params(file_scenes=FILE_SCENES) -> list:
    """The built-in scenes and ``file_scenes``, each file scene skipped with the reason when absent."""
    out = [pytest.param("bumpy", id="bumpy"), pytest.param("interior", id="interior")]
    folder = scene_dir()
    for name in file_scenes:
        out.append(pytest.param(name, id=name, marks=pytest.mark.skipif(
            folder is None or not (folder / f"{name}.ply").exists(),
            reason=f"{name}.ply not found: set SIMT_RAYCAST_SCENES to the shared scenes folder")))
    return out


def accel_of(name):
    """The scene's accelerator (default BVH), built once and shared by every test file."""
    if name not in _ACCEL:
        _ACCEL[name] = build_accel(load_scene(name))
    return _ACCEL[name]


def kw_for(variant, **params) -> dict:
    """The ``params`` that ``variant`` uses (a test loops over variants with one set of parameters)."""
    from simt_raycast.variants import get_variant

    mine = {f.name for f in get_variant(variant).param_fields()}
    return {k: v for k, v in params.items() if k in mine}


#: The ray types the hit tests cover.
KINDS = ("primary", "ao", "bounce1", "bounce2", "bounce3")


def embree_ray_sets(acc, width: int, height: int):
    """``(kind, rays, Embree's hits)`` for each ray type of ``acc``'s scene that has rays at ``width`` x ``height``
    (tile order, seed 7, two AO samples)."""
    ref = reference_for(acc.scene)
    for kind in KINDS:
        rays = make_rays(acc.scene, kind, width, height, order="tile8", seed=7, ao_samples=2, reference=ref)
        if len(rays):
            yield kind, rays, ref.intersect(rays)


class EmbreeTally:
    """Variant runs' hits checked against Embree's: ties on shared edges (verified in float64 by
    :func:`compare_hits`) are the only disagreement the watertight test may have, and they are rare."""

    def __init__(self):
        self.total = self.ties = 0

    def check(self, res, expect, rays, triangles, what: str):
        """Check one run's hits (``what`` names it in the failure)."""
        cmp = compare_hits(res.hits, expect, rays, triangles)
        self.total += cmp.n
        self.ties += cmp.ties
        assert cmp.n_unexplained == 0, f"{what}: {cmp.summary()}"

    def finish(self):
        """Some hits were checked, and ties are at most one in a thousand."""
        assert self.total > 0
        assert self.ties <= max(1, self.total // 1000)


#: The single-ray variants' configurations before RadeonRays' kernels became their defaults (issue 13);
#: every one stays available as these options (bench/check_trace_identity.py keeps its traces identical).
EARLIER = EARLIER_CONFIGURATIONS


def configurations(variant) -> list:
    """``(id, params)`` of the configurations a test of ``variant`` covers: today's defaults, the earlier
    one, and for the stack kernel the mixed ones (each layout with and without a spilling stack)."""
    from simt_raycast.variants import get_variant

    v = get_variant(variant)
    out = [("defaults", {}), ("earlier", dict(EARLIER[v.name]))]
    if v.placement == "lds":
        out += [("bvh2-64,spill", {"node_layout": "bvh2-64"}),
                ("inline,no-spill", {"global_stack_entries": 0, "stack_entries": 64})]
    elif v.family.name == "stack":
        out.append(("inline", {"node_layout": "bvh2-inline-64"}))
    return out
