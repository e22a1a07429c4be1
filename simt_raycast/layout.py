"""Node and triangle layouts: the buffers traversal kernels read.

Each layout turns a :class:`~simt_raycast.bvh.BVH` into fixed-size little-endian
records.  The numpy arrays of a layout are what the Warp kernels read; the
record index times the record size is the byte offset a kernel's trace reports
within the buffer, so ``to_bytes()`` gives exactly the bytes the simulated
address space holds and ``nbytes`` its size.

Bvh2Layout, 64 bytes per inner node (two child boxes, Aila & Laine 2009 style)::

    offset  size  field
         0    12  child 0 box lo   float32 x, y, z
        12    12  child 0 box hi   float32 x, y, z
        24    12  child 1 box lo   float32 x, y, z
        36    12  child 1 box hi   float32 x, y, z
        48     4  child 0 ref      int32
        52     4  child 1 ref      int32
        56     4  child 0 count    int32
        60     4  child 1 count    int32
                                   = 64 bytes

    ref >= 0, count == 0 : inner child, ref is its record index
    ref <  0, count >= 1 : leaf child, triangles ~ref .. ~ref + count - 1 of the
                           TriangleLayout (~ref = -1 - ref)
    ref == -1, count == 0: empty child (only in the single-leaf tree), box
                           lo = hi = (+inf, +inf, +inf)

Bvh4Layout, 128 bytes per 4-wide node (``mbvh-stream``), collapsed from the binary tree::

    offset  size  field
         0    16  lo x             float32 [4], one per child slot
        16    16  hi x             float32 [4]
        32    16  lo y             float32 [4]
        48    16  hi y             float32 [4]
        64    16  lo z             float32 [4]
        80    16  hi z             float32 [4]
        96    16  ref              int32 [4]
       112    16  count            int32 [4]
                                   = 128 bytes (two 64-byte lines: x and y slabs, then z slabs,
                                     refs and counts)

    ref and count per slot as in Bvh2Layout: ref >= 0, count == 0 an inner child
    (its record); ref < 0, count >= 1 a leaf (triangles ~ref .. ~ref + count - 1);
    ref == -1, count == 0 an empty slot, box lo = hi = +inf (missed by every slab
    test, as Bvh2Layout's empty child). The slab-of-four (SoA) order is Embree's
    BVH4 node and LuxRays' GPU QBVH node (96 B of boxes; then 8-byte refs, 128 B,
    or int4 children, 112 B); here 32-bit refs and counts fill the record to two
    lines. Collapse (psychopath's ``construct_from_base``): the record of a binary
    inner node B holds in slots 0, 1 the two children of B's left child L if L is
    inner, else L and an empty slot, and in slots 2, 3 the same of B's right child;
    so records are the binary inner nodes at even depth, slots (0, 1) and (2, 3)
    stay the pairs of B's split, and a record's children lie two binary levels
    below it (one for a leaf child of B). Records are numbered in pre-order.

SkipLayout, 32 bytes per tree node in depth-first pre-order (stackless)::

    offset  size  field
         0    12  box lo           float32 x, y, z
        12    12  box hi           float32 x, y, z
        24     4  skip             int32 record after this subtree (== M at the end)
        28     4  leaf word        int32 -1 for an inner node, else first * 16 + count
                                   = 32 bytes

    The first child of an inner node is the next record; count is 1..15.

Treelet table of the Bvh2Layout (``implicit-stack-lds``), 4 bytes per treelet::

    offset  size  field
     4 * k     4  end record       int32 first Bvh2 record after treelet k
                                   = 4 bytes a treelet, T = ceil(M / treelet_nodes) treelets

    Treelet k holds the tree nodes k * treelet_nodes .. (k + 1) * treelet_nodes - 1
    of the depth-first order (the cut of the skip layout's ``implicit``
    treelets); Bvh2 records are the inner nodes in that order, so treelet k's
    records are end[k - 1] .. end[k] - 1 (end[-1] = 0) and end[T - 1] = R.

Bvh2InlineLayout, 64 bytes per tree node in depth-first pre-order (the node of
AMD's RadeonRays ``intersect_bvh2_lds.cl``: GPUOpen-LibrariesAndSDKs/RadeonRays_SDK
commit ff90589, ``RadeonRays/src/kernels/CL/intersect_bvh2_lds.cl`` L39-52 and
``RadeonRays/src/accelerator/bvh2.h`` L185-204, L322-369; leaves of one triangle,
``kMaxLeafPrimitives = 1``, bvh2.h L78)::

    offset  size  inner node                      leaf node
         0    12  child 0 box lo  float32 xyz     v0  float32 x, y, z
        12     4  child 0 record  int32 >= 0      -1  int32 (the leaf mark)
        16    12  child 0 box hi  float32 xyz     v1  float32 x, y, z
        28     4  -1              int32 unused    0   int32 mesh id (one mesh)
        32    12  child 1 box lo  float32 xyz     v2  float32 x, y, z
        44     4  child 1 record  int32 >= 0      -1  int32
        48    12  child 1 box hi  float32 xyz     0   float32 x 3, unused
        60     4  -1              int32 unused    id  int32 input triangle id
                                                  = 64 bytes either way

    Record i is tree node i, so child 0 of an inner node is record i + 1 and a
    leaf visit is one 64-byte fetch that holds the triangle: no triangle buffer.
    The unused words hold RadeonRays' defaults (kInvalidId = -1 in an inner node's
    mesh and primitive id, 0.0 in a leaf's fourth box).

IndexedTriangleLayout, the leaf data of RadeonRays' skip-link kernel
(``intersect_bvh2_skiplinks.cl`` L85-93, L144-152 at commit ff90589: a face
record, then three vertices it indexes), two buffers::

    faces, 20 bytes per triangle in leaf order
    offset  size  field
         0     4  vertex index 0   int32
         4     4  vertex index 1   int32
         8     4  vertex index 2   int32
        12     4  shape id         int32 0 (one mesh)
        16     4  primitive id     int32 input triangle id
                                   = 20 bytes

    vertices, 16 bytes per distinct vertex position (an OpenCL float3)
    offset  size  field
         0    12  position         float32 x, y, z
        12     4  pad              float32 0
                                   = 16 bytes

    Faces are in leaf order (RadeonRays permutes its faces by the BVH's
    primitive order, intersector_skip_links.cpp L356-360); vertices keep the
    mesh's order there (L288-302). A scene here is a triangle soup, so the
    vertex buffer is rebuilt: the distinct positions (bit-equal float32 xyz) in
    the order the input triangles first use them, the closest order to a mesh
    file's own that a soup keeps.

TriangleLayout, 48 bytes per triangle in leaf order::

    offset  size  field
         0    12  v0               float32 x, y, z
        12     4  id               int32 input triangle id
        16    12  v1               float32 x, y, z
        28     4  pad              int32 0
        32    12  v2               float32 x, y, z
        44     4  pad              int32 0
                                   = 48 bytes
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from simt_raycast.bvh import BVH

__all__ = [
    "BVH2_EMPTY_REF",
    "BVH2_INLINE_LEAF",
    "Bvh2InlineLayout",
    "Bvh2Layout",
    "Bvh4Layout",
    "IndexedTriangleLayout",
    "Layouts",
    "SKIP_INNER_WORD",
    "SKIP_MAX_FIRST",
    "SKIP_MAX_LEAF_COUNT",
    "SkipLayout",
    "TriangleLayout",
    "build_layouts",
    "default_treelet_nodes",
    "distinct_vertices",
    "treelet_record_ends",
]

#: Treelet sizes of the Fury X measurements (../shared/DESIGN.md, "Implicit
#: scheduling"): 4,096 nodes for small scenes, 65,536 for large ones; a scene is
#: small below :data:`TREELET_SMALL_SCENE_NODES` tree nodes.
TREELET_NODES_SMALL = 4096
TREELET_NODES_LARGE = 65536
#: Tree nodes below which a scene counts as small for :func:`default_treelet_nodes`.
TREELET_SMALL_SCENE_NODES = 16384


def default_treelet_nodes(n_nodes: int) -> int:
    """The measurements' treelet size for a tree of ``n_nodes`` nodes (4,096 or 65,536)."""
    return TREELET_NODES_SMALL if int(n_nodes) < TREELET_SMALL_SCENE_NODES else TREELET_NODES_LARGE


def treelet_record_ends(bvh: BVH, treelet_nodes: int, *, inline: bool = False) -> np.ndarray:
    """The treelet table of the Bvh2 records: ``end[k]`` = first record after treelet ``k``.

    Args:
        bvh: The tree.
        treelet_nodes: Tree nodes per treelet (>= 1).
        inline: the table of the :class:`Bvh2InlineLayout`, whose records are the tree
            nodes themselves: ``end[k] = min((k + 1) * treelet_nodes, M)``.

    Returns:
        (T,) int32, ``T = ceil(n_nodes / treelet_nodes)``, non-decreasing, the last equal
        to the record count.

    Raises:
        ValueError: ``treelet_nodes`` is not positive.
    """
    _require_bvh(bvh)
    if int(treelet_nodes) < 1:
        raise ValueError(f"treelet_nodes must be >= 1, got {treelet_nodes}")
    tn = int(treelet_nodes)
    n_treelets = -(-bvh.n_nodes // tn)
    if inline:
        return np.minimum(np.arange(1, n_treelets + 1, dtype=np.int64) * tn, bvh.n_nodes).astype(np.int32)
    inner = np.flatnonzero(bvh.left >= 0)  # record r is tree node inner[r]
    if inner.size == 0:  # a single leaf: one record (see Bvh2Layout.from_bvh)
        return np.ones(n_treelets, np.int32)
    bounds = np.arange(1, n_treelets + 1, dtype=np.int64) * tn
    return np.searchsorted(inner, bounds, side="left").astype(np.int32)

#: ref of an empty Bvh2 child (paired with count 0); ``~BVH2_EMPTY_REF == 0``.
BVH2_EMPTY_REF = -1
#: Leaf word of an inner node in the skip layout.
SKIP_INNER_WORD = -1
#: Largest triangle count a skip-layout leaf word can encode (4 bits).
SKIP_MAX_LEAF_COUNT = 15
#: Exclusive bound on a skip-layout leaf's first triangle (28 bits, sign kept clear).
SKIP_MAX_FIRST = 2**27

_BVH2_DTYPE = np.dtype([("boxes", "<f4", (2, 2, 3)), ("refs", "<i4", (2,)), ("counts", "<i4", (2,))])
_SKIP_DTYPE = np.dtype([("lo", "<f4", (3,)), ("hi", "<f4", (3,)), ("skip", "<i4"), ("leaf", "<i4")])
_TRI_DTYPE = np.dtype(
    [
        ("v0", "<f4", (3,)),
        ("id", "<i4"),
        ("v1", "<f4", (3,)),
        ("pad1", "<i4"),
        ("v2", "<f4", (3,)),
        ("pad2", "<i4"),
    ]
)
assert _BVH2_DTYPE.itemsize == 64 and _SKIP_DTYPE.itemsize == 32 and _TRI_DTYPE.itemsize == 48


def _frozen(a, dtype) -> np.ndarray:
    """A read-only C-contiguous array of ``dtype``; copies unless ``a`` already is one."""
    a = np.asarray(a)
    if a.dtype == dtype and a.flags.c_contiguous and not a.flags.writeable:
        return a
    a = np.array(a, dtype=dtype, order="C")
    a.setflags(write=False)
    return a


def _require_bvh(bvh) -> None:
    if not isinstance(bvh, BVH):
        raise ValueError(f"expected a simt_raycast.bvh.BVH, got {type(bvh).__name__}")


def _triangles_of(bvh, triangles) -> np.ndarray:
    """``triangles`` as an array, checked to be the (N, 3, 3) triangles ``bvh`` was built over.

    Raises:
        ValueError: ``bvh`` is not a :class:`BVH` or ``triangles`` do not match it.
    """
    _require_bvh(bvh)
    tris = np.asarray(triangles)
    if tris.shape != (bvh.n_prims, 3, 3):
        raise ValueError(f"triangles must have shape ({bvh.n_prims}, 3, 3) to match the BVH, got {tris.shape}")
    return tris


def _pack(dtype: np.dtype, n: int, values: dict) -> bytes:
    """``n`` records of the structured ``dtype``, each field named in ``values`` from it, the rest zero."""
    rec = np.zeros(n, dtype=dtype)
    for name, v in values.items():
        rec[name] = v
    return rec.tobytes()


def _array(dtype, *shape):
    """A layout's array field: its dtype and shape, a letter standing for a size the arrays share."""
    return field(metadata={"dtype": dtype, "shape": shape})


class _Records:
    """What every layout shares: read-only typed arrays of agreeing shapes, counted and packed as records.

    A layout is a frozen dataclass whose fields are its arrays (:func:`_array`; each
    letter of a shape is a size of at least 1 that all arrays share, the first array's
    first axis is the record count), its record the structured ``_DTYPE`` (whose size is
    the record's), and what each record field holds :meth:`_fields`.
    """

    _DTYPE: np.dtype

    def __post_init__(self) -> None:
        arrays = [(f.name, f.metadata["dtype"], f.metadata["shape"]) for f in fields(self)]
        for name, dt, _ in arrays:
            object.__setattr__(self, name, _frozen(getattr(self, name), dt))
        sizes: dict = {}
        fits = True
        for name, _, shape in arrays:
            got = getattr(self, name).shape
            fits = fits and len(got) == len(shape)
            for want, n in zip(shape, got):
                if isinstance(want, str):
                    want = sizes.setdefault(want, n)
                fits = fits and want == n
        letters = [d for _, _, shape in arrays for d in shape if isinstance(d, str)]
        if not fits or any(sizes.get(d, 0) < 1 for d in letters):
            spec = ", ".join(f"{name} ({','.join(map(str, shape))}{',' if len(shape) == 1 else ''})"
                             for name, _, shape in arrays)
            got = ", ".join(str(getattr(self, name).shape) for name, _, _ in arrays)
            raise ValueError(f"{type(self).__name__} arrays must be {spec} with {', '.join(dict.fromkeys(letters))} "
                             f">= 1; got {got}")

    def _fields(self) -> dict:
        """Each field of ``_DTYPE`` that holds data, and its values for all records."""
        raise NotImplementedError

    @property
    def n_records(self) -> int:
        """Number of records."""
        return int(getattr(self, fields(self)[0].name).shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes the buffer of the records occupies in the simulated address space."""
        return self.n_records * self._DTYPE.itemsize

    def to_bytes(self) -> bytes:
        """The records packed little-endian exactly as documented."""
        return _pack(self._DTYPE, self.n_records, self._fields())


@dataclass(frozen=True, eq=False)
class Bvh2Layout(_Records):
    """Two-child-box node records, one per inner BVH node (64 bytes each).

    Record ``r`` (byte offset ``64 * r``): child 0 box lo xyz, hi xyz (24 B) |
    child 1 box lo xyz, hi xyz (24 B) | child 0 ref int32 | child 1 ref int32 |
    child 0 count int32 | child 1 count int32 = 64 B.  Records are the inner
    nodes numbered in pre-order among inner nodes; record 0 is the root.

    A child with ``count == 0`` and ``ref >= 0`` is an inner node (record
    ``ref``); a child with ``count >= 1`` is a leaf whose triangles are
    ``~ref .. ~ref + count - 1`` in the leaf-ordered :class:`TriangleLayout`.
    A BVH that is a single leaf gets one record whose child 0 is that leaf and
    whose child 1 is empty: ``ref == -1`` and ``count == 0`` (a kernel that
    treats it as a leaf tests no triangle) and box ``lo = hi = +inf``, which a
    slab test with a finite ``t_max`` never hits (each axis's entry distance is
    +inf or its exit distance is -inf).

    Attributes:
        boxes: (R, 2, 2, 3) float32, ``[record, child, 0 = lo / 1 = hi, xyz]``.
        refs: (R, 2) int32 child refs.
        counts: (R, 2) int32 child triangle counts (0 for an inner child).
        depth: (R,) int32 BVH depth of the record's node; its children are at
            ``depth + 1``.  Not part of the record: for per-depth statistics.
    """

    NODE_BYTES = _BVH2_DTYPE.itemsize
    _DTYPE = _BVH2_DTYPE

    boxes: np.ndarray = _array(np.float32, "R", 2, 2, 3)
    refs: np.ndarray = _array(np.int32, "R", 2)
    counts: np.ndarray = _array(np.int32, "R", 2)
    depth: np.ndarray = _array(np.int32, "R")

    @classmethod
    def from_bvh(cls, bvh: BVH) -> "Bvh2Layout":
        """Build the records from a BVH.

        Args:
            bvh: The tree.

        Returns:
            One record per inner node (one record for a single-leaf tree).

        Raises:
            ValueError: if ``bvh`` is not a :class:`BVH`.
        """
        _require_bvh(bvh)
        leaf = bvh.left < 0
        if bvh.n_nodes == 1:
            boxes = np.empty((1, 2, 2, 3), dtype=np.float32)
            boxes[0, 0, 0] = bvh.lo[0]
            boxes[0, 0, 1] = bvh.hi[0]
            boxes[0, 1] = np.inf
            refs = np.array([[~int(bvh.first[0]), BVH2_EMPTY_REF]], dtype=np.int32)
            counts = np.array([[bvh.count[0], 0]], dtype=np.int32)
            return cls(boxes=boxes, refs=refs, counts=counts, depth=np.zeros(1, np.int32))

        inner = np.flatnonzero(~leaf)
        record_of = np.cumsum(~leaf, dtype=np.int64) - 1  # pre-order rank among inner nodes
        children = np.stack([bvh.left[inner], bvh.right[inner]], axis=1)  # (R, 2)
        boxes = np.stack([bvh.lo[children], bvh.hi[children]], axis=2)  # (R, 2, 2, 3)
        child_leaf = leaf[children]
        refs = np.where(child_leaf, ~bvh.first[children], record_of[children]).astype(np.int32)
        counts = np.where(child_leaf, bvh.count[children], 0).astype(np.int32)
        return cls(boxes=boxes, refs=refs, counts=counts, depth=bvh.depth[inner])

    def _fields(self) -> dict:
        return {"boxes": self.boxes, "refs": self.refs, "counts": self.counts}


_BVH4_DTYPE = np.dtype([("lo_hi", "<f4", (3, 2, 4)), ("refs", "<i4", (4,)), ("counts", "<i4", (4,))])
assert _BVH4_DTYPE.itemsize == 128


@dataclass(frozen=True, eq=False)
class Bvh4Layout(_Records):
    """Four-child-box node records collapsed from the binary tree (128 bytes each).

    Record ``r`` (byte offset ``128 * r``): per axis x, y, z the four slots' lo
    then the four slots' hi (96 B) | four child refs int32 | four child counts
    int32 = 128 B. See the module docstring for the collapse and the slot pairs.

    Attributes:
        boxes: (R, 4, 2, 3) float32, ``[record, slot, 0 = lo / 1 = hi, xyz]``.
        refs: (R, 4) int32 child refs (record, ``~first`` triangle, or -1 empty).
        counts: (R, 4) int32 child triangle counts (0 for inner or empty).
        depth: (R,) int32 binary-tree depth of the record's node (even; its inner
            children's records lie two levels deeper): per-depth statistics in the
            binary tree's levels, comparable with the other variants'.
        source: (R,) int32 the binary node each record was collapsed from.
    """

    NODE_BYTES = _BVH4_DTYPE.itemsize
    _DTYPE = _BVH4_DTYPE

    boxes: np.ndarray = _array(np.float32, "R", 4, 2, 3)
    refs: np.ndarray = _array(np.int32, "R", 4)
    counts: np.ndarray = _array(np.int32, "R", 4)
    depth: np.ndarray = _array(np.int32, "R")
    source: np.ndarray = _array(np.int32, "R")

    @classmethod
    def from_bvh(cls, bvh: BVH) -> "Bvh4Layout":
        """Collapse a binary BVH: each record takes the grandchildren of a binary inner node (vectorised).

        Args:
            bvh: The binary tree.

        Returns:
            One record per binary inner node at even depth (one record for a single-leaf tree).

        Raises:
            ValueError: if ``bvh`` is not a :class:`BVH`.
        """
        _require_bvh(bvh)
        inner = bvh.left >= 0
        if bvh.n_nodes == 1:
            slots = np.array([[0, -1, -1, -1]], np.int64)
            source = np.zeros(1, np.int64)
        else:
            # an inner child of a record's node is absorbed, its children are slots; so records are
            # the inner nodes at even depth (the root at 0), in pre-order
            source = np.flatnonzero(inner & (bvh.depth % 2 == 0))
            pairs = []
            for side in (bvh.left, bvh.right):
                c = side[source]
                c_inner = inner[c]
                pairs.append(np.where(c_inner, bvh.left[c], c))
                pairs.append(np.where(c_inner, bvh.right[c], -1))
            slots = np.stack(pairs, axis=1).astype(np.int64)  # (R, 4) binary nodes, -1 empty
        record_of = np.full(bvh.n_nodes, -1, np.int64)
        record_of[source] = np.arange(len(source))
        empty = slots < 0
        s = np.where(empty, 0, slots)
        s_inner = inner[s] & ~empty
        boxes = np.stack([bvh.lo[s], bvh.hi[s]], axis=2).astype(np.float32)  # (R, 4, 2, 3)
        boxes[empty] = np.inf
        refs = np.where(empty, BVH2_EMPTY_REF, np.where(s_inner, record_of[s], ~bvh.first[s])).astype(np.int32)
        counts = np.where(empty | s_inner, 0, bvh.count[s]).astype(np.int32)
        if np.any(s_inner & (record_of[s] < 0)):
            raise AssertionError("Bvh4Layout: an inner slot has no record")  # the even-depth rule broke
        return cls(boxes=boxes, refs=refs, counts=counts, depth=bvh.depth[source], source=source)

    @property
    def max_depth4(self) -> int:
        """Levels of 4-wide records below the root (the root's is 0)."""
        return int(self.depth.max(initial=0)) // 2

    def _fields(self) -> dict:
        # [record, axis, lo/hi, slot]
        return {"lo_hi": self.boxes.transpose(0, 3, 2, 1), "refs": self.refs, "counts": self.counts}


@dataclass(frozen=True, eq=False)
class SkipLayout(_Records):
    """Single-box node records with skip links, one per tree node (32 bytes each).

    Record ``i`` (byte offset ``32 * i``) is tree node ``i`` in depth-first
    pre-order: lo xyz (12 B) | hi xyz (12 B) | skip int32 | leaf word int32 =
    32 B.  ``skip`` is the record after node ``i``'s subtree (``M``, the record
    count, past the end); a stackless traversal goes to ``i + 1`` when it enters
    a node (the first child of an inner node is the next record) and to
    ``skip`` when the box is missed or a leaf is done.  The leaf word is
    ``-1`` for an inner node and ``first * 16 + count`` for a leaf, with
    ``count`` in 1..15 and ``first`` (index into the leaf-ordered
    :class:`TriangleLayout`) below 2**27.

    Attributes:
        lo: (M, 3) float32 box lower corners.
        hi: (M, 3) float32 box upper corners.
        skip: (M,) int32 skip links.
        leaf: (M,) int32 leaf words.
        depth: (M,) int32 BVH depth of each node (not part of the record).
    """

    NODE_BYTES = _SKIP_DTYPE.itemsize
    _DTYPE = _SKIP_DTYPE

    lo: np.ndarray = _array(np.float32, "M", 3)
    hi: np.ndarray = _array(np.float32, "M", 3)
    skip: np.ndarray = _array(np.int32, "M")
    leaf: np.ndarray = _array(np.int32, "M")
    depth: np.ndarray = _array(np.int32, "M")

    @classmethod
    def from_bvh(cls, bvh: BVH) -> "SkipLayout":
        """Build the records from a BVH.

        Args:
            bvh: The tree.

        Returns:
            One record per tree node, in the BVH's pre-order.

        Raises:
            ValueError: if ``bvh`` is not a :class:`BVH`, a leaf holds more
                than 15 triangles, or a leaf's first triangle is >= 2**27.
        """
        _require_bvh(bvh)
        leaf = bvh.left < 0
        counts = bvh.count[leaf].astype(np.int64)
        firsts = bvh.first[leaf].astype(np.int64)
        if counts.max() > SKIP_MAX_LEAF_COUNT:
            node = int(np.flatnonzero(leaf)[np.argmax(counts)])
            raise ValueError(
                f"skip layout leaf word holds at most {SKIP_MAX_LEAF_COUNT} triangles per leaf, but node "
                f"{node} has {int(counts.max())}; build the BVH with leaf_size <= {SKIP_MAX_LEAF_COUNT}"
            )
        if firsts.max() >= SKIP_MAX_FIRST:
            raise ValueError(
                f"skip layout leaf word holds a first triangle below {SKIP_MAX_FIRST}, got {int(firsts.max())}"
            )
        word = np.full(bvh.n_nodes, SKIP_INNER_WORD, dtype=np.int64)
        word[leaf] = firsts * 16 + counts
        return cls(lo=bvh.lo, hi=bvh.hi, skip=bvh.skip, leaf=word.astype(np.int32), depth=bvh.depth)

    def _fields(self) -> dict:
        return {"lo": self.lo, "hi": self.hi, "skip": self.skip, "leaf": self.leaf}


@dataclass(frozen=True, eq=False)
class TriangleLayout(_Records):
    """Triangle records in leaf order (48 bytes each).

    Record ``k`` (byte offset ``48 * k``) is the triangle at leaf-order position
    ``k`` (``bvh.prim_order[k]``): v0 xyz, input triangle id int32 (16 B) | v1
    xyz, pad int32 0 (16 B) | v2 xyz, pad int32 0 (16 B) = 48 B.  A leaf's
    triangles are the records ``first .. first + count - 1``.

    Attributes:
        verts: (N, 3, 3) float32 vertices in leaf order, ``[k, vertex, xyz]``.
        ids: (N,) int32 input triangle id of each record.
    """

    TRI_BYTES = _TRI_DTYPE.itemsize
    _DTYPE = _TRI_DTYPE

    verts: np.ndarray = _array(np.float32, "N", 3, 3)
    ids: np.ndarray = _array(np.int32, "N")

    @classmethod
    def from_bvh(cls, bvh: BVH, triangles: np.ndarray) -> "TriangleLayout":
        """Reorder triangles into the BVH's leaf order.

        Args:
            bvh: The tree built over ``triangles``.
            triangles: (N, 3, 3) vertex positions in input order.

        Returns:
            The leaf-ordered triangle records.

        Raises:
            ValueError: if ``bvh`` is not a :class:`BVH` or ``triangles`` does
                not have the BVH's triangle count and shape (N, 3, 3).
        """
        tris = _triangles_of(bvh, triangles)
        return cls(verts=tris[bvh.prim_order].astype(np.float32), ids=bvh.prim_order)

    def _fields(self) -> dict:
        return {"v0": self.verts[:, 0], "v1": self.verts[:, 1], "v2": self.verts[:, 2], "id": self.ids}


#: Child 0 record of a leaf in the inline layout (RadeonRays' ``INVALID_ADDR``, 0xffffffff).
BVH2_INLINE_LEAF = -1

_INLINE_DTYPE = np.dtype([("lo0", "<f4", (3,)), ("ref0", "<i4"), ("hi0", "<f4", (3,)), ("w0", "<i4"),
                          ("lo1", "<f4", (3,)), ("ref1", "<i4"), ("hi1", "<f4", (3,)), ("w1", "<i4")])
_FACE_DTYPE = np.dtype([("idx", "<i4", (3,)), ("shape", "<i4"), ("prim", "<i4")])
_VERTEX_DTYPE = np.dtype([("xyz", "<f4", (3,)), ("pad", "<f4")])
assert _INLINE_DTYPE.itemsize == 64 and _FACE_DTYPE.itemsize == 20 and _VERTEX_DTYPE.itemsize == 16


@dataclass(frozen=True, eq=False)
class Bvh2InlineLayout(_Records):
    """Two-child-box records with the triangle stored in the leaf, one per tree node (64 bytes each).

    Record ``i`` (byte offset ``64 * i``) is tree node ``i`` in depth-first
    pre-order, as RadeonRays' ``Bvh2`` stores it for ``intersect_bvh2_lds.cl``
    (see the module docstring for the field table): an inner node holds both
    children's boxes and record indices (child 0 is record ``i + 1``), a leaf
    holds its one triangle's vertices where an inner node holds child 0's box
    and child 1's lo corner, ``-1`` where an inner node holds the child
    records, and the input triangle id in its last word.

    Attributes:
        boxes: (M, 2, 2, 3) float32, ``[record, child, 0 = lo / 1 = hi, xyz]``; a leaf's
            v0, v1, v2 are ``boxes[i, 0, 0]``, ``boxes[i, 0, 1]``, ``boxes[i, 1, 0]`` and
            ``boxes[i, 1, 1]`` is 0.
        refs: (M, 2) int32 child records of an inner node; ``-1, -1`` for a leaf.
        words: (M, 2) int32 the words at bytes 28 and 60: ``-1, -1`` for an inner
            node, mesh id 0 and the input triangle id for a leaf.
        depth: (M,) int32 BVH depth of each node (not part of the record).
    """

    NODE_BYTES = _INLINE_DTYPE.itemsize
    _DTYPE = _INLINE_DTYPE

    boxes: np.ndarray = _array(np.float32, "M", 2, 2, 3)
    refs: np.ndarray = _array(np.int32, "M", 2)
    words: np.ndarray = _array(np.int32, "M", 2)
    depth: np.ndarray = _array(np.int32, "M")

    @classmethod
    def from_bvh(cls, bvh: BVH, triangles: np.ndarray) -> "Bvh2InlineLayout":
        """Build the records from a BVH whose leaves hold one triangle each.

        Args:
            bvh: The tree.
            triangles: (N, 3, 3) vertex positions in input order.

        Returns:
            One record per tree node, in the BVH's pre-order.

        Raises:
            ValueError: ``bvh`` is not a :class:`BVH`, ``triangles`` do not match it, or a
                leaf holds more than one triangle (a record holds one).
        """
        tris = _triangles_of(bvh, triangles)
        leaf = bvh.left < 0
        if int(bvh.count[leaf].max()) > 1:
            raise ValueError(
                f"node layout bvh2-inline-64 stores one triangle in a leaf node (RadeonRays' Bvh2 builds leaves of "
                f"one primitive), but this BVH has leaves of up to {int(bvh.count[leaf].max())} triangles (leaf_size "
                f"{bvh.leaf_size}); build it with leaf_size 1 or use node layout bvh2-64")
        m = bvh.n_nodes
        boxes = np.zeros((m, 2, 2, 3), np.float32)
        refs = np.full((m, 2), BVH2_INLINE_LEAF, np.int32)
        words = np.full((m, 2), -1, np.int32)
        inner = np.flatnonzero(~leaf)
        children = np.stack([bvh.left[inner], bvh.right[inner]], axis=1)
        boxes[inner] = np.stack([bvh.lo[children], bvh.hi[children]], axis=2)
        refs[inner] = children
        leaves = np.flatnonzero(leaf)
        ids = bvh.prim_order[bvh.first[leaves]]
        v = tris[ids].astype(np.float32)
        boxes[leaves, 0, 0], boxes[leaves, 0, 1], boxes[leaves, 1, 0] = v[:, 0], v[:, 1], v[:, 2]
        words[leaves, 0] = 0
        words[leaves, 1] = ids
        return cls(boxes=boxes, refs=refs, words=words, depth=bvh.depth)

    def _fields(self) -> dict:
        return {"lo0": self.boxes[:, 0, 0], "hi0": self.boxes[:, 0, 1], "lo1": self.boxes[:, 1, 0],
                "hi1": self.boxes[:, 1, 1], "ref0": self.refs[:, 0], "ref1": self.refs[:, 1],
                "w0": self.words[:, 0], "w1": self.words[:, 1]}


def distinct_vertices(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct vertex positions of a triangle soup and each triangle's indices into them.

    Positions are distinct when their float32 bits differ; they are numbered in
    the order the triangles (in input order) first use them.

    Args:
        triangles: (N, 3, 3) vertex positions.

    Returns:
        ``(vertices, faces)``: (V, 3) float32 positions and (N, 3) int32 indices with
        ``vertices[faces] == triangles`` bit for bit.
    """
    flat = np.ascontiguousarray(np.asarray(triangles, np.float32).reshape(-1, 3))
    keys = flat.view(np.dtype((np.void, 12))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # unique's sorted order -> order of first use
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return flat[first[order]], rank[inverse.ravel()].reshape(-1, 3).astype(np.int32)


@dataclass(frozen=True, eq=False)
class IndexedTriangleLayout(_Records):
    """Face records in leaf order that index a vertex buffer (20 + 16 bytes, RadeonRays' skip-link leaf data).

    Face ``k`` (byte offset ``20 * k`` of the face buffer) is the triangle at
    leaf-order position ``k``: its three vertex indices, shape id 0 and its input
    triangle id. Vertex ``j`` (byte offset ``16 * j`` of the vertex buffer) is a
    distinct position of the scene and 4 bytes of padding (see the module
    docstring and :func:`distinct_vertices`).

    Attributes:
        faces: (N, 3) int32 vertex indices of each face, leaf order.
        ids: (N,) int32 input triangle id of each face.
        vertices: (V, 3) float32 distinct positions.
    """

    FACE_BYTES = _FACE_DTYPE.itemsize
    VERTEX_BYTES = _VERTEX_DTYPE.itemsize
    _DTYPE = _FACE_DTYPE

    faces: np.ndarray = _array(np.int32, "N", 3)
    ids: np.ndarray = _array(np.int32, "N")
    vertices: np.ndarray = _array(np.float32, "V", 3)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.faces.min() < 0 or self.faces.max() >= self.n_vertices:
            raise ValueError(f"IndexedTriangleLayout faces must index the {self.n_vertices} vertices")

    @classmethod
    def from_bvh(cls, bvh: BVH, triangles: np.ndarray) -> "IndexedTriangleLayout":
        """The faces of ``triangles`` in the BVH's leaf order and their distinct vertices.

        Raises:
            ValueError: ``bvh`` is not a :class:`BVH` or ``triangles`` do not match it.
        """
        vertices, faces = distinct_vertices(_triangles_of(bvh, triangles))
        return cls(faces=faces[bvh.prim_order], ids=bvh.prim_order, vertices=vertices)

    @property
    def n_vertices(self) -> int:
        """Number of vertex records."""
        return int(self.vertices.shape[0])

    @property
    def vertex_nbytes(self) -> int:
        """Bytes the vertex buffer occupies in the simulated address space."""
        return self.n_vertices * self.VERTEX_BYTES

    def _fields(self) -> dict:
        return {"idx": self.faces, "prim": self.ids}  # shape id 0

    def vertex_bytes(self) -> bytes:
        """The vertex records packed little-endian exactly as documented."""
        return _pack(_VERTEX_DTYPE, self.n_vertices, {"xyz": self.vertices})


@dataclass(frozen=True, eq=False)
class Layouts:
    """All layouts of one BVH.

    Attributes:
        bvh2: Two-child-box node records.
        skip: Skip-link node records; None when the BVH's leaves do not fit the
            skip layout's leaf word (more than 15 triangles in a leaf).
        triangles: Leaf-ordered triangle records.
        bvh2_inline: Two-child-box records with the triangle in the leaf; None when a
            leaf holds more than one triangle.
        indexed: Leaf-ordered face records and the vertices they index.
    """

    bvh2: Bvh2Layout
    skip: SkipLayout | None
    triangles: TriangleLayout
    bvh2_inline: Bvh2InlineLayout | None = None
    indexed: IndexedTriangleLayout | None = None


def build_layouts(bvh: BVH, triangles: np.ndarray) -> Layouts:
    """Build every layout of a BVH.

    Args:
        bvh: The tree built over ``triangles``.
        triangles: (N, 3, 3) vertex positions in input order.

    Returns:
        The layouts; ``skip`` is None if a leaf holds more than 15 triangles,
        ``bvh2_inline`` if a leaf holds more than one.

    Raises:
        ValueError: as the layouts' ``from_bvh`` methods do, except for the
            leaf-size limits of the skip and inline layouts.
    """
    _require_bvh(bvh)
    skip = None
    if int(bvh.count.max()) <= SKIP_MAX_LEAF_COUNT and bvh.n_prims <= SKIP_MAX_FIRST:
        skip = SkipLayout.from_bvh(bvh)
    inline = Bvh2InlineLayout.from_bvh(bvh, triangles) if int(bvh.count.max()) == 1 else None
    return Layouts(bvh2=Bvh2Layout.from_bvh(bvh), skip=skip, triangles=TriangleLayout.from_bvh(bvh, triangles),
                   bvh2_inline=inline, indexed=IndexedTriangleLayout.from_bvh(bvh, triangles))
