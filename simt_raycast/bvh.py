"""Binned-SAH bounding volume hierarchy over triangles.

The build follows Wald's binned SAH ("On fast Construction of SAH-based Bounding
Volume Hierarchies", IEEE RT 2007): at each node the primitive centroids are
sorted into ``bins`` equal-width bins along each of the three axes, the SAH cost
of every bin boundary is evaluated with two sweeps, and the range is partitioned
in place at the cheapest boundary.  When no boundary separates the primitives
(every centroid coincides, or SAH finds no valid split) the range is split in the
middle by index so that the build always terminates and ``leaf_size`` is always
respected.

The whole build runs natively in one Warp CPU kernel that walks the tree
depth-first with an explicit work stack.  Because the left child is always
processed right after its parent, node indices are handed out in depth-first
pre-order as the build goes, so no renumbering pass is needed: node 0 is the
root, the left child of inner node ``i`` is ``i + 1`` and its right child is
``right[i]``.  Everything is serial float32 arithmetic in a fixed order, so the
same input gives the same BVH bit for bit.

SAH cost model (also used by :meth:`BVH.sah_cost`)::

    cost(node) = C_TRAV + sum_children A(child) / A(node) * cost(child)   (inner)
    cost(leaf) = C_ISECT * count

with ``A`` the surface area of an axis-aligned box, ``C_TRAV`` =
:data:`SAH_TRAVERSAL_COST` and ``C_ISECT`` = :data:`SAH_INTERSECTION_COST`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from cachemodel import _warp  # noqa: F401  (initialises Warp quietly)

# The build is never differentiated; skipping the adjoint halves compile time.
wp.set_module_options({"enable_backward": False})

__all__ = [
    "BVH",
    "BVHValidationError",
    "SAH_INTERSECTION_COST",
    "SAH_TRAVERSAL_COST",
    "build_bvh",
]

#: Cost of one box-pair traversal step relative to one triangle test.  Both
#: constants are 1, the convention of tinybvh (C_TRAV = C_INT = 1); only their
#: ratio matters for the build, and they are kept explicit so that
#: :meth:`BVH.sah_cost` values of different builds are comparable.
SAH_TRAVERSAL_COST = 1.0
#: Cost of one ray/triangle intersection test.
SAH_INTERSECTION_COST = 1.0


class BVHValidationError(ValueError):
    """A BVH violates one of its structural invariants."""


# --------------------------------------------------------------------------
# Native build (one Warp CPU launch, one thread)
# --------------------------------------------------------------------------


@wp.func
def _half_area(lo: wp.vec3, hi: wp.vec3):
    d = hi - lo
    return d[0] * d[1] + d[1] * d[2] + d[2] * d[0]


@wp.func
def _bin_of(c: float, cmin: float, scale: float, bins: int):
    b = int((c - cmin) * scale)
    return wp.clamp(b, 0, bins - 1)


@wp.func
def _swap(a: wp.array(dtype=Any), i: int, j: int):
    """Exchange entries ``i`` and ``j`` of ``a``."""
    tmp = a[i]
    a[i] = a[j]
    a[j] = tmp


@wp.kernel
def _build_kernel(
    p_lo: wp.array(dtype=wp.vec3),
    p_hi: wp.array(dtype=wp.vec3),
    p_c: wp.array(dtype=wp.vec3),
    order: wp.array(dtype=wp.int32),
    leaf_size: int,
    bins: int,
    c_trav: float,
    c_isect: float,
    bin_cnt: wp.array(dtype=wp.int32),
    bin_lo: wp.array(dtype=wp.vec3),
    bin_hi: wp.array(dtype=wp.vec3),
    right_cost: wp.array(dtype=float),
    right_cnt: wp.array(dtype=wp.int32),
    st_first: wp.array(dtype=wp.int32),
    st_count: wp.array(dtype=wp.int32),
    st_parent: wp.array(dtype=wp.int32),
    st_depth: wp.array(dtype=wp.int32),
    n_lo: wp.array(dtype=wp.vec3),
    n_hi: wp.array(dtype=wp.vec3),
    n_left: wp.array(dtype=wp.int32),
    n_right: wp.array(dtype=wp.int32),
    n_first: wp.array(dtype=wp.int32),
    n_count: wp.array(dtype=wp.int32),
    n_depth: wp.array(dtype=wp.int32),
    n_skip: wp.array(dtype=wp.int32),
    n_nodes_out: wp.array(dtype=wp.int32),
):
    big = wp.inf  # empty-box sentinel; the area of an empty box is never taken
    n_prims = order.shape[0]
    # Work stack of pending right children; the left child is always pushed last
    # so it is popped next and receives index parent + 1 (pre-order).
    st_first[0] = 0
    st_count[0] = n_prims
    st_parent[0] = -1
    st_depth[0] = 0
    sp = int(1)
    n_nodes = int(0)
    while sp > 0:
        sp -= 1
        first = int(st_first[sp])
        count = int(st_count[sp])
        parent = int(st_parent[sp])
        depth = int(st_depth[sp])
        node = n_nodes
        n_nodes += 1
        if parent >= 0 and node != parent + 1:  # a right child; the left is parent + 1
            n_right[parent] = node

        # Node bounds and centroid bounds.
        lo = wp.vec3(big, big, big)
        hi = wp.vec3(-big, -big, -big)
        cmin = wp.vec3(big, big, big)
        cmax = wp.vec3(-big, -big, -big)
        for k in range(first, first + count):
            lo = wp.min(lo, p_lo[k])
            hi = wp.max(hi, p_hi[k])
            cmin = wp.min(cmin, p_c[k])
            cmax = wp.max(cmax, p_c[k])
        n_lo[node] = lo
        n_hi[node] = hi
        n_depth[node] = depth

        best_axis = int(-1)
        best_split = int(0)
        best_cost = float(big)
        if count > 1:
            # Per-axis bin scale; an axis with zero (or denormal) centroid extent
            # cannot separate anything and is skipped.
            ext = cmax - cmin
            scale = wp.vec3(0.0, 0.0, 0.0)
            axis_ok = wp.vec3i(0, 0, 0)
            for a in range(3):
                if ext[a] > 0.0:
                    s = float(bins) / ext[a]
                    if s < 1.0e30:
                        scale[a] = s
                        axis_ok[a] = 1
            for a in range(3):
                if axis_ok[a] == 1:
                    base = a * bins
                    for b in range(bins):
                        bin_cnt[base + b] = 0
                        bin_lo[base + b] = wp.vec3(big, big, big)
                        bin_hi[base + b] = wp.vec3(-big, -big, -big)
            for k in range(first, first + count):
                c = p_c[k]
                plo = p_lo[k]
                phi = p_hi[k]
                for a in range(3):
                    if axis_ok[a] == 1:
                        j = a * bins + _bin_of(c[a], cmin[a], scale[a], bins)
                        bin_cnt[j] = bin_cnt[j] + 1
                        bin_lo[j] = wp.min(bin_lo[j], plo)
                        bin_hi[j] = wp.max(bin_hi[j], phi)
            for a in range(3):
                if axis_ok[a] == 1:
                    base = a * bins
                    # Right sweep: cost of the bins b..bins-1 as one child.
                    rlo = wp.vec3(big, big, big)
                    rhi = wp.vec3(-big, -big, -big)
                    rc = int(0)
                    for t in range(bins - 1):
                        b = bins - 1 - t
                        rc += bin_cnt[base + b]
                        rlo = wp.min(rlo, bin_lo[base + b])
                        rhi = wp.max(rhi, bin_hi[base + b])
                        right_cnt[b] = rc
                        if rc > 0:
                            right_cost[b] = _half_area(rlo, rhi) * float(rc)
                        else:
                            right_cost[b] = 0.0
                    # Left sweep: split after bin b; first minimum wins (x, y, z order).
                    llo = wp.vec3(big, big, big)
                    lhi = wp.vec3(-big, -big, -big)
                    lc = int(0)
                    for b in range(bins - 1):
                        lc += bin_cnt[base + b]
                        llo = wp.min(llo, bin_lo[base + b])
                        lhi = wp.max(lhi, bin_hi[base + b])
                        if lc > 0 and right_cnt[b + 1] > 0:
                            cost = _half_area(llo, lhi) * float(lc) + right_cost[b + 1]
                            if cost < best_cost:
                                best_cost = cost
                                best_axis = a
                                best_split = b

        make_leaf = count == 1
        if count > 1 and count <= leaf_size:
            area = _half_area(lo, hi)
            if best_axis < 0 or area <= 0.0:
                make_leaf = True
            elif c_trav + c_isect * best_cost / area >= c_isect * float(count):
                make_leaf = True

        if make_leaf:
            n_left[node] = -1
            n_right[node] = -1
            n_first[node] = first
            n_count[node] = count
        else:
            n_left[node] = node + 1
            n_first[node] = -1
            n_count[node] = 0
            n_left_count = int(0)
            if best_axis >= 0:
                # In-place two-pointer partition by the chosen bin boundary;
                # the primitive data moves with the ids to keep later passes
                # sequential in memory.
                i = first
                j = first + count - 1
                a = best_axis
                while i <= j:
                    if _bin_of(p_c[i][a], cmin[a], scale[a], bins) <= best_split:
                        i += 1
                    else:
                        _swap(p_c, i, j)
                        _swap(p_lo, i, j)
                        _swap(p_hi, i, j)
                        _swap(order, i, j)
                        j -= 1
                n_left_count = i - first
            if n_left_count <= 0 or n_left_count >= count:
                n_left_count = count // 2
            st_first[sp] = first + n_left_count
            st_count[sp] = count - n_left_count
            st_parent[sp] = node
            st_depth[sp] = depth + 1
            st_first[sp + 1] = first
            st_count[sp + 1] = n_left_count
            st_parent[sp + 1] = node
            st_depth[sp + 1] = depth + 1
            sp += 2

    # Skip links bottom-up: children have larger indices than their parent.
    for t in range(n_nodes):
        i = n_nodes - 1 - t
        if n_left[i] < 0:
            n_skip[i] = i + 1
        else:
            n_skip[i] = n_skip[n_right[i]]
    n_nodes_out[0] = n_nodes


# --------------------------------------------------------------------------
# Result type
# --------------------------------------------------------------------------


def _half_areas(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    d = hi.astype(np.float64) - lo.astype(np.float64)
    return d[:, 0] * d[:, 1] + d[:, 1] * d[:, 2] + d[:, 2] * d[:, 0]


@dataclass(frozen=True, eq=False)
class BVH:
    """A binary BVH over triangles, nodes in depth-first pre-order.

    All arrays are read-only.  ``M`` is the number of nodes, ``N`` the number of
    triangles.

    Attributes:
        lo: (M, 3) float32 lower corner of each node's box, tight over the
            vertices of the node's triangles.
        hi: (M, 3) float32 upper corner.
        left: (M,) int32 left child (always ``i + 1`` for an inner node), -1 for
            a leaf.
        right: (M,) int32 right child, -1 for a leaf.
        first: (M,) int32 for a leaf the first position in ``prim_order`` of its
            triangles; -1 for an inner node.
        count: (M,) int32 triangles in a leaf (>= 1); 0 for an inner node.
        depth: (M,) int32 depth of the node, root 0.
        skip: (M,) int32 index of the node that follows node ``i``'s subtree in
            pre-order (``i`` + subtree size); ``M`` past the end.
        prim_order: (N,) int32 input triangle id at each leaf-order position;
            the triangles of a leaf are ``prim_order[first:first + count]``.
        leaf_size: maximum triangles per leaf the build was asked for.
        bins: number of SAH bins per axis the build used.
    """

    lo: np.ndarray
    hi: np.ndarray
    left: np.ndarray
    right: np.ndarray
    first: np.ndarray
    count: np.ndarray
    depth: np.ndarray
    skip: np.ndarray
    prim_order: np.ndarray
    leaf_size: int
    bins: int

    @property
    def n_nodes(self) -> int:
        """Number of tree nodes (inner and leaf)."""
        return int(self.left.shape[0])

    @property
    def n_leaves(self) -> int:
        """Number of leaf nodes."""
        return int(np.count_nonzero(self.left < 0))

    @property
    def n_inner(self) -> int:
        """Number of inner nodes."""
        return self.n_nodes - self.n_leaves

    @property
    def n_prims(self) -> int:
        """Number of triangles the BVH was built over."""
        return int(self.prim_order.shape[0])

    @property
    def max_depth(self) -> int:
        """Depth of the deepest node (0 for a single-leaf BVH)."""
        return int(self.depth.max())

    def sah_cost(self) -> float:
        """Surface-area-heuristic cost of the tree.

        ``(C_TRAV * sum_inner A(n) + C_ISECT * sum_leaves A(l) * count(l)) / A(root)``
        with the constants :data:`SAH_TRAVERSAL_COST` and
        :data:`SAH_INTERSECTION_COST` and ``A`` the box surface area, computed
        in float64.  When the root box has zero area (all vertices on a line or
        a point) every box is hit whenever the root is, so each area ratio is
        taken as 1.

        Returns:
            The expected cost of one ray that hits the root box.
        """
        leaf = self.left < 0
        area = _half_areas(self.lo, self.hi)
        root = area[0]
        if root > 0.0:
            p = area / root
        else:
            p = np.ones_like(area)
        cost = SAH_TRAVERSAL_COST * p[~leaf].sum()
        cost += SAH_INTERSECTION_COST * (p[leaf] * self.count[leaf]).sum()
        return float(cost)

    def validate(self, triangles: np.ndarray | None = None) -> None:
        """Check the structural invariants with vectorised numpy.

        Checks array shapes and dtypes; pre-order numbering (left child
        ``i + 1``, right child right after the left subtree, every non-root node
        the child of exactly one inner node, depths); skip links; that the
        leaves tile ``prim_order`` contiguously so every triangle lies in
        exactly one leaf; leaf sizes; and that child boxes lie inside their
        parent's box, with inner boxes equal to the union of their children's.
        Given ``triangles`` it also checks that leaf boxes are tight over their
        triangles' vertices.

        Args:
            triangles: Optional (N, 3, 3) array the BVH was built from.

        Raises:
            BVHValidationError: naming the first invariant that fails.
        """
        m = self.n_nodes
        n = self.n_prims

        def check(ok, what: str) -> None:
            if not bool(np.all(ok)):
                raise BVHValidationError(f"BVH invariant violated: {what}")

        check(m >= 1 and n >= 1, "at least one node and one triangle")
        for name in ("left", "right", "first", "count", "depth", "skip"):
            arr = getattr(self, name)
            check(arr.shape == (m,) and arr.dtype == np.int32, f"{name} is ({m},) int32")
        for name in ("lo", "hi"):
            arr = getattr(self, name)
            check(arr.shape == (m, 3) and arr.dtype == np.float32, f"{name} is ({m}, 3) float32")
        check(self.prim_order.shape == (n,) and self.prim_order.dtype == np.int32,
              f"prim_order is ({n},) int32")
        check(m == 2 * int(np.count_nonzero(self.left < 0)) - 1, "binary tree: M = 2 * leaves - 1")

        idx = np.arange(m, dtype=np.int64)
        leaf = self.left < 0
        inner = ~leaf
        li, ri = self.left[inner].astype(np.int64), self.right[inner].astype(np.int64)
        ii = idx[inner]
        check(self.right[leaf] == -1, "a leaf has right == -1")
        check(li == ii + 1, "left child of inner node i is i + 1")
        check((ri > ii + 1) & (ri < m), "right child lies after the left child, inside the tree")
        check(self.first[inner] == -1, "an inner node has first == -1")
        check(self.count[inner] == 0, "an inner node has count == 0")
        check(self.count[leaf] >= 1, "a leaf holds at least one triangle")
        check(self.count[leaf] <= self.leaf_size, "a leaf holds at most leaf_size triangles")
        parents = np.bincount(np.concatenate([li, ri]), minlength=m)
        check(parents[0] == 0, "the root has no parent")
        check(parents[1:] == 1, "every other node has exactly one parent")
        check(self.depth[0] == 0, "the root has depth 0")
        check(self.depth[li] == self.depth[ii] + 1, "left child depth = parent depth + 1")
        check(self.depth[ri] == self.depth[ii] + 1, "right child depth = parent depth + 1")

        check(self.skip[leaf] == idx[leaf] + 1, "skip of a leaf is i + 1")
        check(self.skip[ii] == self.skip[ri], "skip of an inner node is its right child's skip")
        check(ri == self.skip[li], "the right child follows the left subtree")
        check(self.skip[0] == m, "the root's skip is M")

        # Leaves in pre-order must tile prim_order from 0 to N without gaps.
        lf, lc = self.first[leaf].astype(np.int64), self.count[leaf].astype(np.int64)
        check(lf[0] == 0, "the first leaf starts at position 0")
        check(lf[1:] == lf[:-1] + lc[:-1], "leaf ranges are contiguous in pre-order")
        check(lf[-1] + lc[-1] == n, "leaf ranges end at N")
        check((self.prim_order >= 0) & (self.prim_order < n), "prim_order ids lie in [0, N)")
        check(np.bincount(self.prim_order, minlength=n) == 1, "every triangle lies in exactly one leaf")

        check(np.isfinite(self.lo) & np.isfinite(self.hi), "bounds are finite")
        check(self.lo <= self.hi, "lo <= hi")
        for c in (li, ri):
            check(self.lo[c] >= self.lo[ii], "child box inside parent box (lo)")
            check(self.hi[c] <= self.hi[ii], "child box inside parent box (hi)")
        check(self.lo[ii] == np.minimum(self.lo[li], self.lo[ri]), "inner lo is the union of its children")
        check(self.hi[ii] == np.maximum(self.hi[li], self.hi[ri]), "inner hi is the union of its children")

        if triangles is not None:
            tris = _check_triangles(triangles)
            check(tris.shape[0] == n, f"triangles has the BVH's {n} triangles")
            t = tris[self.prim_order]
            check(np.minimum.reduceat(t.min(axis=1), lf, axis=0) == self.lo[leaf],
                  "leaf lo is tight over its triangles")
            check(np.maximum.reduceat(t.max(axis=1), lf, axis=0) == self.hi[leaf],
                  "leaf hi is tight over its triangles")


# --------------------------------------------------------------------------
# Build entry point
# --------------------------------------------------------------------------


def _check_triangles(triangles) -> np.ndarray:
    arr = np.asarray(triangles)
    if arr.ndim != 3 or arr.shape[1:] != (3, 3):
        raise ValueError(f"triangles must have shape (n, 3, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError("triangles is empty: a BVH needs at least one triangle")
    if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"triangles must be numeric, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1))[0])
        raise ValueError(f"triangles contain non-finite coordinates (first at triangle {bad})")
    return arr


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def build_bvh(triangles: np.ndarray, *, leaf_size: int = 1, bins: int = 16) -> BVH:
    """Build a binned-SAH BVH over triangles.

    Args:
        triangles: (n, 3, 3) array of vertex positions, n >= 1, converted to
            float32; triangle ids are positions in this array.
        leaf_size: Maximum triangles per leaf.  Nodes with more are always
            split; nodes with at most this many become leaves when SAH says a
            leaf is no more expensive than the best split.  With 1 every leaf
            holds one triangle and the tree has exactly 2n - 1 nodes.
        bins: SAH bins per axis (>= 2).

    Returns:
        The BVH, nodes in depth-first pre-order.

    Raises:
        ValueError: if triangles is empty, mis-shaped or not finite, or if
            leaf_size < 1 or bins < 2.
    """
    if isinstance(leaf_size, bool) or not isinstance(leaf_size, (int, np.integer)) or leaf_size < 1:
        raise ValueError(f"leaf_size must be an integer >= 1, got {leaf_size!r}")
    if isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or bins < 2:
        raise ValueError(f"bins must be an integer >= 2, got {bins!r}")
    tris = _check_triangles(triangles)
    n = tris.shape[0]
    if n >= 2**30:
        raise ValueError(f"too many triangles for int32 node indices: {n}")
    leaf_size, bins = int(leaf_size), int(bins)

    p_lo = tris.min(axis=1)
    p_hi = tris.max(axis=1)
    # Centroid of the triangle's box (Wald 2007 bins box centroids); halving
    # before adding cannot overflow for coordinates near the float32 limit.
    p_c = p_lo * np.float32(0.5) + p_hi * np.float32(0.5)
    max_nodes = 2 * n - 1

    dev = "cpu"

    def i32(size: int):
        return wp.empty(size, dtype=wp.int32, device=dev)

    def v3(size: int):
        return wp.empty(size, dtype=wp.vec3, device=dev)

    order = wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=dev)
    n_lo, n_hi = v3(max_nodes), v3(max_nodes)
    n_left, n_right, n_first, n_count, n_depth, n_skip = (i32(max_nodes) for _ in range(6))
    n_out = wp.zeros(1, dtype=wp.int32, device=dev)
    wp.launch(
        _build_kernel,
        dim=1,
        inputs=[
            wp.array(p_lo, dtype=wp.vec3, device=dev),
            wp.array(p_hi, dtype=wp.vec3, device=dev),
            wp.array(p_c, dtype=wp.vec3, device=dev),
            order,
            leaf_size,
            bins,
            float(SAH_TRAVERSAL_COST),
            float(SAH_INTERSECTION_COST),
            i32(3 * bins),
            v3(3 * bins),
            v3(3 * bins),
            wp.empty(bins, dtype=wp.float32, device=dev),
            i32(bins),
            # Pending entries never exceed the tree depth + 1 <= n.
            i32(n + 1),
            i32(n + 1),
            i32(n + 1),
            i32(n + 1),
            n_lo,
            n_hi,
            n_left,
            n_right,
            n_first,
            n_count,
            n_depth,
            n_skip,
            n_out,
        ],
        device=dev,
    )
    m = int(n_out.numpy()[0])

    def out(a) -> np.ndarray:
        return _readonly(a.numpy()[:m].copy())

    return BVH(
        lo=out(n_lo),
        hi=out(n_hi),
        left=out(n_left),
        right=out(n_right),
        first=out(n_first),
        count=out(n_count),
        depth=out(n_depth),
        skip=out(n_skip),
        prim_order=_readonly(order.numpy().copy()),
        leaf_size=leaf_size,
        bins=bins,
    )
