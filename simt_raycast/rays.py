"""Ray sets: primary rays in three dispatch orders, AO rays and diffuse bounces.

Every ray set is a function of (scene, kind, image size, order, seed, AO
samples) alone. Secondary rays start from the hits of the previous generation
as found by the Embree reference, so the rays a traversal variant is given do
not depend on any variant. Random numbers come from a numpy Generator seeded
with ``(seed, kind)``, so a ray set is reproduced bit for bit.

Lane order matters to the SIMT model: ray ``i`` of a set runs in lane ``i % 64``
of wavefront ``i // 64``. Primary rays are dispatched in the requested pixel
order, AO rays keep their hit's rays together, and bounce rays keep the order
of the parent rays they continue.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import zlib

import numpy as np

from .rayset import (GEN_CHUNK, ORDERS, RAY_KINDS, Hits, RaySet, check_seed, check_size, constant, is_kind)
from .reference import EmbreeReference, reference_for
from .scenes import Camera, Scene

__all__ = [
    "ORDERS",
    "RAY_KINDS",
    "SURFACE_EPSILON_REL",
    "Hits",
    "RaySet",
    "ao_rays",
    "bounce_rays",
    "make_rays",
    "parse_resolution",
    "pixel_order",
    "primary_rays",
]

#: Secondary-ray origins are pushed off the surface along the geometric normal
#: by this fraction of the scene's bounding-box diagonal. The hit point is
#: first projected onto its triangle's plane in float64, so the only error left
#: is float32 rounding of the origin, at most about 6e-8 of the largest
#: coordinate (<= the diagonal); 1e-5 of the diagonal is >100x that, while
#: staying far below the size of any feature in the scenes (a 20 m room gets
#: 0.25 mm). Without it a ray can re-hit the triangle it starts on.
SURFACE_EPSILON_REL = 1e-5

#: Defaults shared by the command line and :func:`simt_raycast.experiment.compare`.
DEFAULT_RESOLUTION = (256, 192)
DEFAULT_ORDER = "tile8"

#: The most primary rays an experiment (the command line, compare, table, sweeps) traces: 4096x4096.
MAX_PIXELS = 4096 * 4096


def parse_resolution(value) -> tuple[int, int]:
    """A primary ray resolution ``(width, height)`` from ``"WxH"`` or a pair, checked as the command line does.

    The one check behind ``--resolution``, :func:`simt_raycast.experiment.compare`,
    ``table.measure`` and the sweep planner, so each refuses the same values with
    the same words.

    Raises:
        ValueError: not ``"WxH"`` or a pair of integers, or outside 1x1 .. :data:`MAX_PIXELS`.
    """
    if isinstance(value, str):
        try:
            w, h = (int(x) for x in value.lower().split("x"))
        except ValueError:
            raise ValueError(f"resolution must look like 256x192, got {value!r}") from None
    else:
        try:
            w, h = value
        except (TypeError, ValueError):
            w = h = None
        if any(isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Integral) for x in (w, h)):
            raise ValueError(f"resolution must look like 256x192 or be a pair (256, 192), got {value!r}")
    w, h = int(w), int(h)
    if w < 1 or h < 1 or w * h > MAX_PIXELS:
        raise ValueError(f"resolution {w}x{h} is outside 1x1 .. 16 M pixels (4096x4096)")
    return w, h


def _rng(seed: int, kind: str) -> np.random.Generator:
    """Generator seeded from (seed, kind): a separate, reproducible stream per kind."""
    return np.random.default_rng(np.random.SeedSequence([check_seed(seed), zlib.crc32(kind.encode())]))


def _part1by1(v: np.ndarray) -> np.ndarray:
    """Spread the low 16 bits of v to the even bit positions."""
    v = v.astype(np.uint32) & np.uint32(0x0000FFFF)
    v = (v | (v << np.uint32(8))) & np.uint32(0x00FF00FF)
    v = (v | (v << np.uint32(4))) & np.uint32(0x0F0F0F0F)
    v = (v | (v << np.uint32(2))) & np.uint32(0x33333333)
    v = (v | (v << np.uint32(1))) & np.uint32(0x55555555)
    return v


def pixel_order(width: int, height: int, order: str = "scanline") -> np.ndarray:
    """Pixel indices ``y * width + x`` in dispatch order.

    Args:
        width: Image width.
        height: Image height.
        order: "scanline" (row by row), "tile8" (8 x 8 tiles in scanline order
            of tiles, scanline inside a tile; edge tiles are partial) or
            "morton" (Z order of (x, y), x in the low bit; for sizes that are
            not powers of two the existing pixels are sorted by Morton code).

    Returns:
        int32 permutation of ``arange(width * height)``.

    Raises:
        ValueError: Bad size or unknown order.
    """
    width, height = check_size(width, height)
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    n = width * height
    if order == "scanline":
        return np.arange(n, dtype=np.int32)
    if max(width, height) > 65536:
        raise ValueError(f"order {order!r} supports at most 65536 pixels a side, got {width}x{height}")
    out = np.empty(n, dtype=np.int32)
    if order == "tile8":
        # tile rows are independent: order each band of 8 pixel rows on its own
        # (temporaries of one band, not of the image)
        for y0 in range(0, height, 8):
            rows = min(8, height - y0)
            idx = np.arange(y0 * width, (y0 + rows) * width, dtype=np.int64)
            y, x = np.divmod(idx, width)
            key = ((x >> 3) << 6) | ((y & 7) << 3) | (x & 7)
            out[y0 * width:(y0 + rows) * width] = idx[np.argsort(key, kind="stable")]
        return out
    key = np.empty(n, dtype=np.uint64)
    for lo in range(0, n, GEN_CHUNK):
        y, x = np.divmod(np.arange(lo, min(lo + GEN_CHUNK, n), dtype=np.int64), width)
        key[lo:lo + len(y)] = (_part1by1(y).astype(np.uint64) << np.uint64(1)) | _part1by1(x).astype(np.uint64)
    # Keys are unique, so the sort order is unambiguous.
    out[:] = np.argsort(key, kind="stable")
    return out


def primary_rays(camera: Camera, width: int, height: int, order: str = "scanline") -> RaySet:
    """Pinhole-camera rays, one through the centre of each pixel.

    Pixel (x, y) has x growing to the right and y growing downwards (row 0 is
    the top of the image); ``camera.fov_deg`` is the vertical field of view and
    the horizontal one follows from the aspect ratio ``width / height``.

    Args:
        camera: The camera.
        width: Image width in pixels.
        height: Image height in pixels.
        order: Dispatch order, see :func:`pixel_order`.

    Returns:
        Closest-hit rays from the eye with tmin 0 and tmax inf, in dispatch order.
    """
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a Camera, got {type(camera).__name__}")
    width, height = check_size(width, height)
    pixel = pixel_order(width, height, order)
    forward, right, up = camera.basis()
    half_h = math.tan(math.radians(camera.fov_deg) / 2.0)
    half_w = half_h * width / height
    n = pixel.shape[0]
    directions = np.empty((n, 3), dtype=np.float32)
    for lo in range(0, n, GEN_CHUNK):  # per-ray arithmetic: chunks give the same bits as one pass
        hi = min(lo + GEN_CHUNK, n)
        y, x = np.divmod(pixel[lo:hi].astype(np.int64), width)
        sx = ((x + 0.5) * (2.0 / width) - 1.0) * half_w
        sy = (1.0 - (y + 0.5) * (2.0 / height)) * half_h
        d = forward[None, :] + sx[:, None] * right[None, :] + sy[:, None] * up[None, :]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        directions[lo:hi] = d
    return RaySet(
        kind="primary",
        origins=constant(camera.eye, n, (3,)),
        directions=directions,
        tmin=constant(0.0, n),
        tmax=constant(np.inf, n),
        any_hit=False,
        pixel=pixel,
        width=width,
        height=height,
        order=order,
        seed=0,
        params={"camera": dataclasses.asdict(camera), "width": width, "height": height, "order": order},
    )


def _hit_rays(scene: Scene, rays: RaySet, hits: Hits) -> np.ndarray:
    """Indices of the rays that hit, after checking the arguments."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
    if not isinstance(rays, RaySet) or not isinstance(hits, Hits):
        raise ValueError("rays must be a RaySet and hits a Hits")
    if hits.n != rays.n:
        raise ValueError(f"hits has {hits.n} entries for {rays.n} rays")
    if hits.tri.max(initial=-1) >= scene.n_triangles:
        raise ValueError(f"hits name triangle ids beyond the scene's {scene.n_triangles} triangles")
    hit = np.flatnonzero(hits.tri >= 0)
    if scene.degenerate[hits.tri[hit]].any():
        raise ValueError("hits name a degenerate (zero-area) triangle, which has no normal")
    return hit


def _surface_frames(scene: Scene, rays: RaySet, hits: Hits, hit: np.ndarray):
    """Offset origins and facing unit normals (float64) of the rays ``hit`` (indices of rays that hit)."""
    tri = scene.triangles[hits.tri[hit]].astype(np.float64)
    o = rays.origins[hit].astype(np.float64)
    d = rays.directions[hit].astype(np.float64)
    t = hits.t[hit].astype(np.float64)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    # Face the side the ray came from, so secondary rays leave that side.
    facing = np.einsum("ij,ij->i", normal, d) > 0.0
    normal[facing] *= -1.0
    p = o + t[:, None] * d
    # Snap the hit point onto the triangle's plane (float64) before offsetting.
    p -= np.einsum("ij,ij->i", p - tri[:, 0], normal)[:, None] * normal
    p += (SURFACE_EPSILON_REL * scene.diagonal) * normal
    return p, normal


def _secondary(scene: Scene, rays: RaySet, hits: Hits, k: int, rng: np.random.Generator):
    """Float32 origins and cosine directions of ``k`` rays per hit, made a chunk of hits at a time.

    Every step is per ray and the generator is drawn in ray order, so the
    chunks give exactly the rays of one pass over the whole set.
    """
    hit = _hit_rays(scene, rays, hits)
    n = hit.size * k
    origins = np.empty((n, 3), dtype=np.float32)
    directions = np.empty((n, 3), dtype=np.float32)
    step = max(1, GEN_CHUNK // k)
    for lo in range(0, hit.size, step):
        hi = min(lo + step, hit.size)
        p, normal = _surface_frames(scene, rays, hits, hit[lo:hi])
        if k > 1:
            p, normal = np.repeat(p, k, axis=0), np.repeat(normal, k, axis=0)
        origins[lo * k:hi * k] = p
        directions[lo * k:hi * k] = _cosine_directions(normal, rng)
    return hit, origins, directions


def _cosine_directions(normal: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Cosine-weighted unit directions about unit normals (float64 in, float32 out)."""
    n = normal.shape[0]
    u = rng.random((n, 2))
    r = np.sqrt(u[:, 0])
    phi = 2.0 * math.pi * u[:, 1]
    lx, ly = r * np.cos(phi), r * np.sin(phi)
    lz = np.sqrt(np.maximum(0.0, 1.0 - u[:, 0]))
    # Branch-free orthonormal basis (Duff et al. 2017, "Building an
    # Orthonormal Basis, Revisited", JCGT 6(1)).
    nx, ny, nz = normal[:, 0], normal[:, 1], normal[:, 2]
    sign = np.where(nz >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    tx = np.stack([1.0 + sign * nx * nx * a, sign * b, -sign * nx], axis=1)
    bx = np.stack([b, sign + ny * ny * a, -ny], axis=1)
    d = lx[:, None] * tx + ly[:, None] * bx + lz[:, None] * normal
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d32 = d.astype(np.float32)
    # Renormalise in float32 so the stored vector itself is unit to float32 precision.
    d32 /= np.linalg.norm(d32, axis=1, keepdims=True)
    return d32


def ao_rays(scene: Scene, rays: RaySet, hits: Hits, n_per_hit: int, length: float, seed: int) -> RaySet:
    """Ambient-occlusion rays from every hit of a ray set.

    For each ray that hit (in ray order), ``n_per_hit`` consecutive rays leave
    the hit point in cosine-weighted directions about the triangle's geometric
    normal, turned to face the incoming ray. Origins are offset from the
    surface by ``SURFACE_EPSILON_REL`` times the scene diagonal along that
    normal.

    Args:
        scene: The scene the hits refer to.
        rays: The rays that were traced.
        hits: Their hits (closest hits, e.g. from the Embree reference).
        n_per_hit: AO rays per hit, >= 1.
        length: AO ray length (tmax), > 0.
        seed: Non-negative seed; the stream is keyed by (seed, "ao").

    Returns:
        Any-hit rays with tmin 0, tmax ``length``, kind "ao".
    """
    if isinstance(n_per_hit, bool) or not isinstance(n_per_hit, numbers.Integral) or n_per_hit < 1:
        raise ValueError(f"n_per_hit must be a positive integer, got {n_per_hit!r}")
    length = float(length)
    if not math.isfinite(length) or length <= 0.0:
        raise ValueError(f"AO length must be finite and > 0, got {length!r}")
    rng = _rng(seed, "ao")
    k = int(n_per_hit)
    hit, origins, directions = _secondary(scene, rays, hits, k, rng)
    n = directions.shape[0]
    params = dict(rays.params)
    params.update(
        {"scene": scene.name, "scene_sha256": scene.sha256, "ao_samples": k,
         "ao_length": length, "surface_epsilon": SURFACE_EPSILON_REL * scene.diagonal,
         "parent": rays.kind}
    )
    return RaySet(
        kind="ao",
        origins=origins,
        directions=directions,
        tmin=constant(0.0, n),
        tmax=constant(length, n),
        any_hit=True,
        pixel=np.repeat(rays.pixel[hit], k),
        width=rays.width,
        height=rays.height,
        order=rays.order,
        seed=check_seed(seed),
        params=params,
    )


def bounce_rays(scene: Scene, rays: RaySet, hits: Hits, seed: int, depth: int) -> RaySet:
    """One diffuse (cosine-weighted) continuation per hit.

    Rays that missed end; the survivors keep the order of their parent rays,
    hence of their pixels. Origins are offset as in :func:`ao_rays`.

    Args:
        scene: The scene the hits refer to.
        rays: The rays that were traced.
        hits: Their closest hits.
        seed: Non-negative seed; the stream is keyed by (seed, f"bounce{depth}").
        depth: Bounce number, 1 to 3.

    Returns:
        Closest-hit rays with tmin 0 and tmax inf, kind f"bounce{depth}".
    """
    kind = f"bounce{depth}"
    if isinstance(depth, bool) or not isinstance(depth, numbers.Integral) or not is_kind(kind) or depth < 1:
        raise ValueError(f"depth must be 1, 2 or 3, got {depth!r}")
    rng = _rng(seed, kind)
    hit, origins, directions = _secondary(scene, rays, hits, 1, rng)
    n = directions.shape[0]
    params = dict(rays.params)
    params.update(
        {"scene": scene.name, "scene_sha256": scene.sha256, "depth": int(depth),
         "surface_epsilon": SURFACE_EPSILON_REL * scene.diagonal, "parent": rays.kind}
    )
    return RaySet(
        kind=kind,
        origins=origins,
        directions=directions,
        tmin=constant(0.0, n),
        tmax=constant(np.inf, n),
        any_hit=False,
        pixel=rays.pixel[hit],
        width=rays.width,
        height=rays.height,
        order=rays.order,
        seed=check_seed(seed),
        params=params,
    )


def make_rays(
    scene: Scene,
    kind: str,
    width: int,
    height: int,
    *,
    order: str = "scanline",
    seed: int = 0,
    ao_samples: int = 1,
    reference=None,
) -> RaySet:
    """Make a ray set of one kind for a scene: the one entry point.

    Primary rays come from ``scene.camera``; "ao" rays from the primary hits
    (``ao_samples`` per hit, length ``scene.ao_length``); "bounceK" rays from
    the hits of generation K-1 (primary for K = 1). Hits of earlier
    generations come from the Embree reference.

    Args:
        scene: The scene.
        kind: One of ``RAY_KINDS``.
        width: Image width in pixels.
        height: Image height in pixels.
        order: Primary dispatch order, one of ``ORDERS``.
        seed: Non-negative seed of the secondary rays.
        ao_samples: AO rays per primary hit (kind "ao" only).
        reference: An :class:`~simt_raycast.reference.EmbreeReference` of this
            scene to reuse; built (and cached per scene) when None.

    Returns:
        The ray set; ``params`` records how it was made.

    Raises:
        ValueError: Unknown kind or order, bad size, seed or sample count.
    """
    if not is_kind(kind):
        raise ValueError(f"kind must be one of {RAY_KINDS}, got {kind!r}")
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
    width, height = check_size(width, height)
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    seed = check_seed(seed)
    if isinstance(ao_samples, bool) or not isinstance(ao_samples, numbers.Integral) or ao_samples < 1:
        raise ValueError(f"ao_samples must be a positive integer, got {ao_samples!r}")

    rays = primary_rays(scene.camera, width, height, order)
    params = {
        "scene": scene.name, "scene_sha256": scene.sha256, "scene_source": scene.source,
        "kind": kind, "width": width, "height": height, "order": order, "seed": seed,
        "camera": dataclasses.asdict(scene.camera),
    }
    if kind == "primary":
        return dataclasses.replace(rays, seed=seed, params={**rays.params, **params})
    if reference is None:
        reference = reference_for(scene)
    elif not isinstance(reference, EmbreeReference):
        raise TypeError(f"reference must be an EmbreeReference of the scene (simt_raycast.reference_for(scene)) "
                        f"or None, got {type(reference).__name__}")
    hits = reference.intersect(rays)
    if kind == "ao":
        out = ao_rays(scene, rays, hits, int(ao_samples), scene.ao_length, seed)
        out.params.update(params, ao_samples=int(ao_samples), ao_length=scene.ao_length)
        return out
    depth = int(kind[len("bounce"):])
    for level in range(1, depth + 1):
        rays = bounce_rays(scene, rays, hits, seed, level)
        if level < depth:
            hits = reference.intersect(rays)
    rays.params.update(params)
    return rays
