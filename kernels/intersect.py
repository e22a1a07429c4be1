"""Intersection tests shared by every traversal variant.

* :func:`ray_box`: slab test (Kay and Kajiya 1986) with the far distance
  enlarged by ``1 + 2 gamma(3)`` so that float rounding can never reject a box
  the ray really enters (Ize, "Robust BVH Ray Traversal", JCGT 2(2), 2013).
* :func:`ray_triangle`: the watertight test of Woop, Benthin and Wald,
  "Watertight Ray/Triangle Intersection", JCGT 2(1), 2013: the ray is sheared
  so it runs along +z, the 2-d edge functions are evaluated in float32 and
  re-evaluated in float64 when one is exactly zero, so a ray through a shared
  edge or vertex hits at least one of the triangles, and a degenerate
  (zero-area) triangle is never hit (its determinant is zero).

  The distance of a hit is then taken from the triangle's plane,
  ``t = n . (v0 - org) / n . d`` with ``n = (v1 - v0) x (v2 - v0)``, as Embree
  does, rather than from the paper's barycentric blend of the vertices' sheared
  depths: when a large triangle straddles the origin's plane that blend cancels
  catastrophically (0.3% distance errors were seen on Sponza bounce rays) while
  the plane distance stays within a few ulps. A hit counts when
  ``tmin <= t <= tmax``, Embree's closed interval, so a ray starting on a
  surface hits it at distance 0 in both.
"""

import warp as wp

# gamma(3) of Pharr, Jakob and Humphreys, PBRT 3rd ed. sec. 3.9.1, for float32
# (machine epsilon 2^-24): 3 eps / (1 - 3 eps).
_GAMMA3 = 3.0 * 5.960464477539063e-08 / (1.0 - 3.0 * 5.960464477539063e-08)
BOX_FAR_SCALE = wp.constant(1.0 + 2.0 * _GAMMA3)

# Direction components are replaced by at least this magnitude before
# inversion, so an axis-parallel ray gives huge but finite slab distances
# rather than 0 * inf = NaN.
_MIN_DIR = wp.constant(1.0e-30)


@wp.struct
class RayPre:
    """Per-ray values precomputed once before traversal."""

    org: wp.vec3
    inv_dir: wp.vec3
    kx: int
    ky: int
    kz: int
    okx: float  # org[kx], org[ky], org[kz]: the origin in the shear's axis order
    oky: float
    okz: float
    sx: float
    sy: float
    sz: float
    dkx: float  # d[kx], d[ky], d[kz]: the direction in the shear's axis order
    dky: float
    dkz: float


@wp.func
def _safe_inv(x: float):
    if wp.abs(x) < _MIN_DIR:
        if x < 0.0:
            return -1.0 / _MIN_DIR
        return 1.0 / _MIN_DIR
    return 1.0 / x


@wp.func
def precompute(org: wp.vec3, d: wp.vec3):
    """Shear constants of the watertight test and the inverse direction."""
    p = RayPre()
    p.org = org
    p.inv_dir = wp.vec3(_safe_inv(d[0]), _safe_inv(d[1]), _safe_inv(d[2]))
    ax = wp.abs(d[0])
    ay = wp.abs(d[1])
    az = wp.abs(d[2])
    kz = int(2)
    if ax >= ay and ax >= az:
        kz = 0
    elif ay >= az:
        kz = 1
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    if d[kz] < 0.0:
        # swapping keeps the triangles' winding, hence the sign of the edge functions
        t = kx
        kx = ky
        ky = t
    p.kx = kx
    p.ky = ky
    p.kz = kz
    p.okx = org[kx]
    p.oky = org[ky]
    p.okz = org[kz]
    p.sx = d[kx] / d[kz]
    p.sy = d[ky] / d[kz]
    p.sz = 1.0 / d[kz]
    p.dkx = d[kx]
    p.dky = d[ky]
    p.dkz = d[kz]
    return p


@wp.func
def _min(a: float, b: float):
    # A plain compare-select: one MINSS on x86. wp.min is IEEE fmin, which
    # also orders NaNs and costs several instructions; slab distances are
    # never NaN (finite boxes or +inf empty boxes, finite nonzero inv_dir).
    return wp.where(a < b, a, b)


@wp.func
def _max(a: float, b: float):
    return wp.where(a > b, a, b)


@wp.func
def ray_box(p: RayPre, lo: wp.vec3, hi: wp.vec3, tmin: float, tmax: float):
    """Entry distance of the ray into box [lo, hi] within [tmin, tmax], or -1.0 if missed."""
    t0x = (lo[0] - p.org[0]) * p.inv_dir[0]
    t0y = (lo[1] - p.org[1]) * p.inv_dir[1]
    t0z = (lo[2] - p.org[2]) * p.inv_dir[2]
    t1x = (hi[0] - p.org[0]) * p.inv_dir[0]
    t1y = (hi[1] - p.org[1]) * p.inv_dir[1]
    t1z = (hi[2] - p.org[2]) * p.inv_dir[2]
    tnear = _max(_max(_min(t0x, t1x), _min(t0y, t1y)), _max(_min(t0z, t1z), tmin))
    tfar = _min(_min(_max(t0x, t1x), _max(t0y, t1y)), _max(t0z, t1z)) * BOX_FAR_SCALE
    tfar = _min(tfar, tmax)
    if tnear <= tfar:
        return tnear
    return -1.0


@wp.func
def _watertight(p: RayPre, akx: float, aky: float, akz: float, bkx: float, bky: float, bkz: float,
                ckx: float, cky: float, ckz: float, tmin: float, tmax: float):
    # The test proper, on the vertices relative to the origin, in the shear's
    # axis order (akx = (v0 - org)[kx], ...), so callers can read them from
    # memory at a per-ray offset instead of indexing a vector dynamically.
    ax = akx - p.sx * akz
    ay = aky - p.sy * akz
    bx = bkx - p.sx * bkz
    by = bky - p.sy * bkz
    cx = ckx - p.sx * ckz
    cy = cky - p.sy * ckz
    u = cx * by - cy * bx
    v = ax * cy - ay * cx
    w = bx * ay - by * ax
    if u == 0.0 or v == 0.0 or w == 0.0:
        # an edge function of exactly zero: decide the edge in double precision
        u = float(wp.float64(cx) * wp.float64(by) - wp.float64(cy) * wp.float64(bx))
        v = float(wp.float64(ax) * wp.float64(cy) - wp.float64(ay) * wp.float64(cx))
        w = float(wp.float64(bx) * wp.float64(ay) - wp.float64(by) * wp.float64(ax))
    if (u < 0.0 or v < 0.0 or w < 0.0) and (u > 0.0 or v > 0.0 or w > 0.0):
        return -1.0
    if u + v + w == 0.0:
        return -1.0
    # distance from the plane (see the module docstring)
    e1x = bkx - akx
    e1y = bky - aky
    e1z = bkz - akz
    e2x = ckx - akx
    e2y = cky - aky
    e2z = ckz - akz
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    den = nx * p.dkx + ny * p.dky + nz * p.dkz
    if den == 0.0:
        return -1.0
    t = (nx * akx + ny * aky + nz * akz) / den
    if t < tmin or t > tmax:
        return -1.0
    return t


@wp.func
def ray_triangle(p: RayPre, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, tmin: float, tmax: float):
    """Distance to the triangle if hit within [tmin, tmax], else -1.0 (watertight)."""
    a = v0 - p.org
    b = v1 - p.org
    c = v2 - p.org
    return _watertight(p, a[p.kx], a[p.ky], a[p.kz], b[p.kx], b[p.ky], b[p.kz], c[p.kx], c[p.ky], c[p.kz],
                       tmin, tmax)


@wp.func
def ray_triangle_at(p: RayPre, xyz: wp.array(dtype=wp.float32), tri: int, tmin: float, tmax: float):
    """:func:`ray_triangle` of triangle ``tri`` of ``xyz`` (v0 xyz, v1 xyz, v2 xyz per triangle)."""
    i = 9 * tri
    return _watertight(p, xyz[i + p.kx] - p.okx, xyz[i + p.ky] - p.oky, xyz[i + p.kz] - p.okz,
                       xyz[i + 3 + p.kx] - p.okx, xyz[i + 3 + p.ky] - p.oky, xyz[i + 3 + p.kz] - p.okz,
                       xyz[i + 6 + p.kx] - p.okx, xyz[i + 6 + p.ky] - p.oky, xyz[i + 6 + p.kz] - p.okz,
                       tmin, tmax)


@wp.func
def leaf_triangle(first0: int, n0: int, first1: int, k: int):
    """Triangle ``k`` of the run over two leaves: ``n0`` from ``first0``, then those from ``first1``."""
    return wp.where(k < n0, first0 + k, first1 + k - n0)


@wp.func
def intersect_leaves(p: RayPre, xyz: wp.array(dtype=wp.float32), first0: int, n0: int, first1: int, n1: int,
                     tmin: float, tmax: float, any_hit: int):
    """Test the triangles of up to two leaves as one run: ``n0`` from ``first0``, then ``n1`` from ``first1``.

    A binary node's hit leaf children are tested this way, child 0's triangles first (a kernel
    records the tested triangles, :func:`leaf_triangle` ``0 .. tested - 1``, after the call).

    Returns:
        ``(t, tri, tested)``: the nearest hit's distance (``tmax`` if no triangle is hit
        nearer), its leaf-order triangle (-1: none) and the triangles tested: all of them,
        or with ``any_hit`` those up to the first hit.
    """
    best = float(tmax)
    found = int(-1)
    tested = n0 + n1
    for k in range(n0 + n1):
        ti = leaf_triangle(first0, n0, first1, k)
        t = ray_triangle_at(p, xyz, ti, tmin, best)
        if t >= 0.0:
            best = t
            found = ti
            if any_hit != 0:
                tested = k + 1
                break
    return best, found, tested
