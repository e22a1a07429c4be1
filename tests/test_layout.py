"""Tests for the node and triangle layouts."""

from __future__ import annotations

import numpy as np
import pytest

from simt_raycast.bvh import build_bvh
from simt_raycast.layout import (
    BVH2_INLINE_LEAF,
    Bvh2InlineLayout,
    Bvh2Layout,
    Bvh4Layout,
    IndexedTriangleLayout,
    SkipLayout,
    TriangleLayout,
    build_layouts,
    distinct_vertices,
    treelet_record_ends,
)


def _soup(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.random((n, 1, 3), dtype=np.float32) * 10.0
    return (centres + rng.normal(scale=0.3, size=(n, 3, 3))).astype(np.float32)


def _boxes_containing(tris: np.ndarray, p: np.ndarray) -> set:
    lo, hi = tris.min(axis=1), tris.max(axis=1)
    return set(np.flatnonzero(np.all((lo <= p) & (p <= hi), axis=1)).tolist())


def _record_words(raw: bytes, words: int) -> tuple[np.ndarray, np.ndarray]:
    """Packed records of ``words`` 4-byte words as float32 and as int32, a row a record."""
    return np.frombuffer(raw, dtype="<f4").reshape(-1, words), np.frombuffer(raw, dtype="<i4").reshape(-1, words)


def _assert_child_boxes(f: np.ndarray, lay, starts) -> None:
    """The two child boxes of each binary record: child 0's lo, child 0's hi, child 1's lo, child 1's hi are
    the three float words from each of ``starts`` of ``f`` (a row a record)."""
    for s, (c, side) in zip(starts, ((0, 0), (0, 1), (1, 0), (1, 1)), strict=True):
        np.testing.assert_array_equal(f[:, s:s + 3], lay.boxes[:, c, side])


def _one_leaf_of_three():
    """Three nested triangles and their BVH: they share a centroid, so leaf_size 8 makes one leaf of 3."""
    base = np.array([[-1, -1, -1], [1, -1, -1], [-1, 1, 1]], dtype=np.float32)
    tris = base[None] * np.array([1, 2, 3], dtype=np.float32)[:, None, None]
    return tris, build_bvh(tris, leaf_size=8)


def _leaf_hits(tl: TriangleLayout, first: int, count: int, p: np.ndarray) -> set:
    """Input ids of the triangles ``first .. first + count - 1`` whose boxes hold ``p``."""
    v = tl.verts[first:first + count]
    return set(tl.ids[first:first + count][np.all((v.min(axis=1) <= p) & (p <= v.max(axis=1)), axis=1)].tolist())


def _stack_walk_hits(lay, tl: TriangleLayout, p: np.ndarray) -> set:
    """Input ids of the triangles whose boxes hold ``p``, found by a stack walk over the child boxes, refs
    and counts of ``lay``'s records (a Bvh2Layout or a Bvh4Layout) and the leaves' triangle records."""
    found, stack = set(), [0]
    while stack:
        r = stack.pop()
        for c in range(lay.boxes.shape[1]):
            lo, hi = lay.boxes[r, c]
            if not np.all((lo <= p) & (p <= hi)):
                continue
            ref, cnt = int(lay.refs[r, c]), int(lay.counts[r, c])
            if cnt == 0:
                stack.append(ref)
            found |= _leaf_hits(tl, ~ref, cnt, p)
    return found


@pytest.fixture(scope="module", params=[1, 4])
def scene(request):
    tris = _soup(600, seed=request.param)
    bvh = build_bvh(tris, leaf_size=request.param)
    return tris, bvh


def test_bvh2_packing_round_trip(scene):
    _, bvh = scene
    lay = Bvh2Layout.from_bvh(bvh)
    raw = lay.to_bytes()
    assert Bvh2Layout.NODE_BYTES == 64
    assert len(raw) == lay.nbytes == 64 * bvh.n_inner == 64 * lay.n_records
    f, i = _record_words(raw, 16)
    _assert_child_boxes(f, lay, (0, 3, 6, 9))
    np.testing.assert_array_equal(i[:, 12:14], lay.refs)
    np.testing.assert_array_equal(i[:, 14:16], lay.counts)


def test_bvh2_refs_match_bvh(scene):
    _, bvh = scene
    lay = Bvh2Layout.from_bvh(bvh)
    inner_nodes = np.flatnonzero(bvh.left >= 0)
    assert lay.n_records == len(inner_nodes)
    np.testing.assert_array_equal(lay.depth, bvh.depth[inner_nodes])
    reached = np.zeros(lay.n_records, dtype=int)
    reached[0] = 1  # the root
    for r, node in enumerate(inner_nodes):
        for c, child in enumerate((bvh.left[node], bvh.right[node])):
            np.testing.assert_array_equal(lay.boxes[r, c, 0], bvh.lo[child])
            np.testing.assert_array_equal(lay.boxes[r, c, 1], bvh.hi[child])
            ref, cnt = lay.refs[r, c], lay.counts[r, c]
            if bvh.left[child] < 0:
                assert ref < 0 and cnt == bvh.count[child] >= 1
                assert ~ref == bvh.first[child]
            else:
                assert cnt == 0 and inner_nodes[ref] == child
                assert lay.depth[ref] == lay.depth[r] + 1
                reached[ref] += 1
    assert np.all(reached == 1)


@pytest.mark.parametrize("layout, seed", [(Bvh2Layout, 5), (Bvh4Layout, 6)], ids=["bvh2", "bvh4"])
def test_stack_traversal_finds_every_box(scene, layout, seed):
    # Point queries through the child-box records and the triangle records agree
    # with brute force: the refs, counts and leaf ranges are consistent.
    tris, bvh = scene
    lay = layout.from_bvh(bvh)
    tl = TriangleLayout.from_bvh(bvh, tris)
    rng = np.random.default_rng(seed)
    for p in rng.random((40, 3)).astype(np.float32) * 10.0:
        assert _stack_walk_hits(lay, tl, p) == _boxes_containing(tris, p)


def test_bvh2_single_leaf():
    _, bvh = _one_leaf_of_three()
    assert bvh.n_nodes == 1 and bvh.count[0] == 3
    lay = Bvh2Layout.from_bvh(bvh)
    assert lay.n_records == 1 and lay.nbytes == 64
    assert lay.counts[0].tolist() == [bvh.count[0], 0]
    assert lay.refs[0].tolist() == [~0, -1]
    np.testing.assert_array_equal(lay.boxes[0, 0, 0], bvh.lo[0])
    np.testing.assert_array_equal(lay.boxes[0, 0, 1], bvh.hi[0])
    assert np.all(lay.boxes[0, 1] == np.inf)
    # The empty child's box is missed by a standard slab test from any origin
    # in any direction (finite t_max).
    rng = np.random.default_rng(0)
    o = rng.normal(size=(1000, 3)) * 100
    d = rng.normal(size=(1000, 3))
    d[:10, 1:] = 0.0  # axis-parallel rays: 1/0 = inf
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0 = (lay.boxes[0, 1, 0].astype(np.float64) - o) * inv
        t1 = (lay.boxes[0, 1, 1].astype(np.float64) - o) * inv
    tnear = np.minimum(t0, t1).max(axis=1)
    tfar = np.maximum(t0, t1).min(axis=1)
    t_max = 1e30
    hit = (tnear <= tfar) & (tfar >= 0) & (tnear < t_max)
    assert not hit.any()
    raw = np.frombuffer(lay.to_bytes(), dtype="<i4")
    assert raw[12:16].tolist() == [-1, -1, bvh.count[0], 0]


def test_bvh4_packing_round_trip(scene):
    # the documented layout: six slabs of four float32, four refs, four counts, 128 bytes
    _, bvh = scene
    lay = Bvh4Layout.from_bvh(bvh)
    raw = lay.to_bytes()
    assert Bvh4Layout.NODE_BYTES == 128 and len(raw) == lay.nbytes == 128 * lay.n_records
    f, i = _record_words(raw, 32)
    for ax in range(3):
        np.testing.assert_array_equal(f[:, 8 * ax:8 * ax + 4], lay.boxes[:, :, 0, ax])  # lo of axis ax
        np.testing.assert_array_equal(f[:, 8 * ax + 4:8 * ax + 8], lay.boxes[:, :, 1, ax])  # hi
    np.testing.assert_array_equal(i[:, 24:28], lay.refs)
    np.testing.assert_array_equal(i[:, 28:32], lay.counts)


def test_bvh4_collapse_takes_the_grandchildren(scene):
    # every record is a binary inner node at even depth; its slots (0, 1) and (2, 3) are the
    # children of its left and right child, or that child and an empty slot; every binary node
    # below the root is in exactly one slot or absorbed into one record
    _, bvh = scene
    lay = Bvh4Layout.from_bvh(bvh)
    inner = bvh.left >= 0
    np.testing.assert_array_equal(lay.source, np.flatnonzero(inner & (bvh.depth % 2 == 0)))
    np.testing.assert_array_equal(lay.depth, bvh.depth[lay.source])
    assert lay.source[0] == 0 and lay.max_depth4 == int(lay.depth.max()) // 2
    leaves_seen = np.zeros(bvh.n_nodes, int)
    reached = np.zeros(lay.n_records, int)
    reached[0] = 1
    for r, b in enumerate(lay.source):
        for pair, c in enumerate((bvh.left[b], bvh.right[b])):
            slots = (bvh.left[c], bvh.right[c]) if inner[c] else (c, -1)
            for k, node in enumerate(slots):
                slot = 2 * pair + k
                ref, cnt = int(lay.refs[r, slot]), int(lay.counts[r, slot])
                if node < 0:
                    assert ref == -1 and cnt == 0 and np.all(lay.boxes[r, slot] == np.inf)
                    continue
                np.testing.assert_array_equal(lay.boxes[r, slot, 0], bvh.lo[node])
                np.testing.assert_array_equal(lay.boxes[r, slot, 1], bvh.hi[node])
                if inner[node]:
                    assert cnt == 0 and lay.source[ref] == node and lay.depth[ref] == lay.depth[r] + 2
                    reached[ref] += 1
                else:
                    assert ~ref == bvh.first[node] and cnt == bvh.count[node] >= 1
                    leaves_seen[node] += 1
    assert np.all(reached == 1)
    np.testing.assert_array_equal(leaves_seen, (~inner).astype(int))


def test_bvh4_single_leaf():
    _, bvh = _one_leaf_of_three()
    lay = Bvh4Layout.from_bvh(bvh)
    assert lay.n_records == 1 and lay.refs[0].tolist() == [~0, -1, -1, -1]
    assert lay.counts[0].tolist() == [3, 0, 0, 0] and np.all(lay.boxes[0, 1:] == np.inf)
    with pytest.raises(ValueError, match="Bvh4Layout arrays"):
        Bvh4Layout(boxes=lay.boxes[:, :2], refs=lay.refs, counts=lay.counts, depth=lay.depth, source=lay.source)


def test_bvh2_single_triangle():
    tris = _soup(1, seed=9)
    lay = Bvh2Layout.from_bvh(build_bvh(tris))
    assert lay.n_records == 1 and lay.counts[0].tolist() == [1, 0] and lay.depth.tolist() == [0]


def test_skip_layout_round_trip_and_encoding(scene):
    _, bvh = scene
    lay = SkipLayout.from_bvh(bvh)
    raw = lay.to_bytes()
    assert SkipLayout.NODE_BYTES == 32
    assert len(raw) == lay.nbytes == 32 * bvh.n_nodes
    f, i = _record_words(raw, 8)
    np.testing.assert_array_equal(f[:, 0:3], bvh.lo)
    np.testing.assert_array_equal(f[:, 3:6], bvh.hi)
    np.testing.assert_array_equal(i[:, 6], bvh.skip)
    np.testing.assert_array_equal(i[:, 7], lay.leaf)
    np.testing.assert_array_equal(lay.depth, bvh.depth)
    leaf = bvh.left < 0
    assert np.all(lay.leaf[~leaf] == -1)
    np.testing.assert_array_equal(lay.leaf[leaf] >> 4, bvh.first[leaf])
    np.testing.assert_array_equal(lay.leaf[leaf] & 15, bvh.count[leaf])


def test_skip_stackless_traversal_finds_every_box(scene):
    tris, bvh = scene
    lay = SkipLayout.from_bvh(bvh)
    tl = TriangleLayout.from_bvh(bvh, tris)
    rng = np.random.default_rng(6)
    for p in rng.random((40, 3)).astype(np.float32) * 10.0:
        found, i = set(), 0
        while i < lay.n_records:
            if not np.all((lay.lo[i] <= p) & (p <= lay.hi[i])):
                i = int(lay.skip[i])
                continue
            word = int(lay.leaf[i])
            if word < 0:
                i += 1
                continue
            found |= _leaf_hits(tl, word >> 4, word & 15, p)
            i = int(lay.skip[i])
        assert found == _boxes_containing(tris, p)


def test_skip_layout_rejects_big_leaves():
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 1]], dtype=np.float32)
    tris = np.repeat(base[None], 16, axis=0)  # identical: one leaf of 16
    bvh = build_bvh(tris, leaf_size=16)
    assert bvh.n_nodes == 1 and bvh.count[0] == 16
    with pytest.raises(ValueError, match="15"):
        SkipLayout.from_bvh(bvh)
    layouts = build_layouts(bvh, tris)
    assert layouts.skip is None and layouts.bvh2.n_records == 1
    # 15 triangles still fit the leaf word.
    bvh15 = build_bvh(tris[:15], leaf_size=16)
    assert SkipLayout.from_bvh(bvh15).leaf.tolist() == [15]


def test_triangle_layout_round_trip(scene):
    tris, bvh = scene
    tl = TriangleLayout.from_bvh(bvh, tris)
    raw = tl.to_bytes()
    assert TriangleLayout.TRI_BYTES == 48
    assert len(raw) == tl.nbytes == 48 * len(tris)
    np.testing.assert_array_equal(tl.verts, tris[bvh.prim_order])
    np.testing.assert_array_equal(tl.ids, bvh.prim_order)
    f, i = _record_words(raw, 12)
    np.testing.assert_array_equal(f[:, 0:3], tl.verts[:, 0])
    np.testing.assert_array_equal(f[:, 4:7], tl.verts[:, 1])
    np.testing.assert_array_equal(f[:, 8:11], tl.verts[:, 2])
    np.testing.assert_array_equal(i[:, 3], tl.ids)
    assert np.all(i[:, 7] == 0) and np.all(i[:, 11] == 0)


def test_build_layouts_and_errors(scene):
    tris, bvh = scene
    lays = build_layouts(bvh, tris)
    assert lays.bvh2.n_records == bvh.n_inner
    assert lays.skip.n_records == bvh.n_nodes
    assert lays.triangles.n_records == len(tris)
    with pytest.raises(ValueError, match="shape"):
        TriangleLayout.from_bvh(bvh, tris[:-1])
    with pytest.raises(ValueError, match="BVH"):
        Bvh2Layout.from_bvh("not a bvh")
    with pytest.raises(ValueError, match="SkipLayout arrays"):
        SkipLayout(lo=np.zeros((2, 3)), hi=np.zeros((2, 3)), skip=np.zeros(3), leaf=np.zeros(2),
                   depth=np.zeros(2))
    # Layout arrays are read-only views the kernels can share.
    with pytest.raises(ValueError):
        lays.bvh2.refs[0, 0] = 7


@pytest.fixture(scope="module")
def single():
    tris = _soup(600, seed=1)
    return tris, build_bvh(tris, leaf_size=1)


def test_inline_packing_round_trip(single):
    tris, bvh = single
    lay = Bvh2InlineLayout.from_bvh(bvh, tris)
    raw = lay.to_bytes()
    assert Bvh2InlineLayout.NODE_BYTES == 64
    assert len(raw) == lay.nbytes == 64 * bvh.n_nodes == 64 * lay.n_records
    f, i = _record_words(raw, 16)
    # RadeonRays' bvh_node: four float4 whose .w words hold child 0, mesh id, child 1, primitive id
    _assert_child_boxes(f, lay, (0, 4, 8, 12))
    np.testing.assert_array_equal(i[:, [3, 11]], lay.refs)
    np.testing.assert_array_equal(i[:, [7, 15]], lay.words)


def test_inline_records_are_the_tree_nodes(single):
    tris, bvh = single
    lay = Bvh2InlineLayout.from_bvh(bvh, tris)
    np.testing.assert_array_equal(lay.depth, bvh.depth)
    inner = bvh.left >= 0
    # an inner node: both children's boxes and records, child 0 next in pre-order; RadeonRays' kInvalidId
    # in the unused words
    np.testing.assert_array_equal(lay.refs[inner, 0], np.flatnonzero(inner) + 1)
    np.testing.assert_array_equal(lay.refs[inner, 1], bvh.right[inner])
    for c, child in enumerate((bvh.left[inner], bvh.right[inner])):
        np.testing.assert_array_equal(lay.boxes[inner, c, 0], bvh.lo[child])
        np.testing.assert_array_equal(lay.boxes[inner, c, 1], bvh.hi[child])
    assert np.all(lay.words[inner] == -1)
    # a leaf: the leaf mark, its one triangle's vertices bit for bit, mesh 0 and the input triangle id
    leaf = ~inner
    ids = bvh.prim_order[bvh.first[leaf]]
    assert np.all(lay.refs[leaf] == BVH2_INLINE_LEAF)
    np.testing.assert_array_equal(lay.words[leaf, 1], ids)
    assert np.all(lay.words[leaf, 0] == 0)
    v = tris[ids]
    np.testing.assert_array_equal(lay.boxes[leaf, 0, 0], v[:, 0])
    np.testing.assert_array_equal(lay.boxes[leaf, 0, 1], v[:, 1])
    np.testing.assert_array_equal(lay.boxes[leaf, 1, 0], v[:, 2])
    assert np.all(lay.boxes[leaf, 1, 1] == 0)
    assert sorted(ids.tolist()) == list(range(len(tris)))  # every triangle in exactly one leaf


def test_inline_traversal_finds_every_box(single):
    # point queries over the inline records alone (no triangle buffer) agree with brute force
    tris, bvh = single
    lay = Bvh2InlineLayout.from_bvh(bvh, tris)
    rng = np.random.default_rng(5)
    for p in rng.random((40, 3)).astype(np.float32) * 10.0:
        found, stack = set(), [0]
        while stack:
            r = stack.pop()
            if lay.refs[r, 0] == BVH2_INLINE_LEAF:
                v = np.stack([lay.boxes[r, 0, 0], lay.boxes[r, 0, 1], lay.boxes[r, 1, 0]])
                if np.all((v.min(axis=0) <= p) & (p <= v.max(axis=0))):
                    found.add(int(lay.words[r, 1]))
                continue
            for c in range(2):
                lo, hi = lay.boxes[r, c]
                if np.all((lo <= p) & (p <= hi)):
                    stack.append(int(lay.refs[r, c]))
        assert found == _boxes_containing(tris, p)


def test_inline_layout_needs_leaves_of_one_triangle(scene):
    tris, bvh = scene
    if bvh.leaf_size == 1:
        assert Bvh2InlineLayout.from_bvh(bvh, tris).n_records == bvh.n_nodes
        return
    with pytest.raises(ValueError, match=r"stores one triangle in a leaf node .*\(leaf_size 4\)"):
        Bvh2InlineLayout.from_bvh(bvh, tris)
    assert build_layouts(bvh, tris).bvh2_inline is None
    with pytest.raises(ValueError, match="shape"):
        Bvh2InlineLayout.from_bvh(build_bvh(tris[:10]), tris)


def test_inline_treelets_are_record_ranges(single):
    tris, bvh = single
    ends = treelet_record_ends(bvh, 97, inline=True)
    assert ends.tolist() == [min(97 * (k + 1), bvh.n_nodes) for k in range(-(-bvh.n_nodes // 97))]


def test_distinct_vertices_in_order_of_first_use():
    a, b, c, d = ([0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1])
    tris = np.array([[a, b, c], [c, b, d], [d, a, c], [[-0.0, 0, 0], b, d]], np.float32)
    verts, faces = distinct_vertices(tris)
    np.testing.assert_array_equal(verts[faces], tris)
    # numbered as the triangles first use them; -0.0 and 0.0 differ in their bits, so they are two positions
    assert faces.tolist() == [[0, 1, 2], [2, 1, 3], [3, 0, 2], [4, 1, 3]]
    assert verts.dtype == np.float32 and faces.dtype == np.int32


def test_indexed_layout_round_trip(scene):
    tris, bvh = scene
    lay = IndexedTriangleLayout.from_bvh(bvh, tris)
    assert (IndexedTriangleLayout.FACE_BYTES, IndexedTriangleLayout.VERTEX_BYTES) == (20, 16)
    assert lay.n_records == len(tris) and lay.nbytes == 20 * len(tris)
    np.testing.assert_array_equal(lay.ids, bvh.prim_order)
    # leaf order, and the faces' vertices are the triangles' own, bit for bit
    np.testing.assert_array_equal(lay.vertices[lay.faces], tris[bvh.prim_order])
    assert lay.n_vertices == len(np.unique(tris.reshape(-1, 3).view("V12")))
    i = np.frombuffer(lay.to_bytes(), dtype="<i4").reshape(-1, 5)
    np.testing.assert_array_equal(i[:, :3], lay.faces)
    assert np.all(i[:, 3] == 0)
    np.testing.assert_array_equal(i[:, 4], lay.ids)
    raw = lay.vertex_bytes()
    assert len(raw) == lay.vertex_nbytes == 16 * lay.n_vertices
    f = np.frombuffer(raw, dtype="<f4").reshape(-1, 4)
    np.testing.assert_array_equal(f[:, :3], lay.vertices)
    assert np.all(f[:, 3] == 0)
    with pytest.raises(ValueError, match="faces must index"):
        IndexedTriangleLayout(faces=lay.faces + lay.n_vertices, ids=lay.ids, vertices=lay.vertices)
