"""simt-raycast: GPU SIMT memory behaviour of BVH ray casting, simulated.

The user-facing package: scenes, BVH build and node layouts, ray generation,
traversal runs, trace files, experiments and the command line. Typical use::

    import simt_raycast as sr
    scene = sr.load_scene("bumpy")
    accel = sr.build_accel(scene)
    rays = sr.make_rays(scene, "bounce1", 256, 192)
    result = sr.run("stack-lds", accel, rays)          # hits + per-lane trace
    sim = sr.simulate(result.program, result.events)   # the Fury X model
    print(sim.report())
"""

from cachemodel import FURY_X, RX_480, load_hardware, simulate

from . import codeversion
from .accel import Accel, build_accel
from .catalogue import list_scenes, load_scene, scene_dir
from .experiment import compare
from .rays import Hits, RaySet, make_rays
from .reference import EmbreeReference, compare_hits, reference_for
from .scenes import Camera, Scene, SceneError, load_mesh
from .tracefile import load_trace, save_trace
from .variants import VARIANTS, StackOverflowError, TraversalResult, Variant, get_variant, run

__version__ = "0.1.0"

__all__ = [
    "Accel", "Camera", "codeversion", "EmbreeReference", "FURY_X", "Hits", "RX_480", "RaySet", "Scene", "SceneError",
    "StackOverflowError", "TraversalResult", "VARIANTS", "Variant", "build_accel", "compare", "compare_hits", "get_variant",
    "list_scenes", "load_hardware", "load_mesh", "load_scene", "load_trace", "make_rays", "reference_for", "run",
    "save_trace", "scene_dir", "simulate",
]
