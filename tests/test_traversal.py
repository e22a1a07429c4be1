"""The stack traversal variants: every hit against Embree, and the invariants of their traces."""

import numpy as np
import pytest
from scene_cases import EARLIER, EmbreeTally, accel_of, configurations, embree_ray_sets, kw_for, scene_params

from cachemodel.replay import replay
from kernels import stack_traversal as st
from simt_raycast.catalogue import load_scene
from simt_raycast.rays import make_rays
from simt_raycast.reference import compare_hits, reference_for
from simt_raycast.accel import build_accel
from simt_raycast.variants import VARIANTS, StackOverflowError, get_variant, run


@pytest.mark.parametrize("scene", scene_params())
def test_every_hit_agrees_with_embree(scene):
    acc = accel_of(scene)
    tally = EmbreeTally()
    for kind, rays, expect in embree_ray_sets(acc, 64, 48):
        by_layout = {}
        for variant in ("stack-lds", "stack-global", "stack-scratch"):
            for name, params in configurations(variant):
                res = run(variant, acc, rays, traced=False, **params)
                tally.check(res, expect, rays, acc.scene.triangles, f"{variant} {name} {kind}")
                # within one node layout the visiting order is the same whatever the placement and whether the
                # stack spills: the hits and the nodes fetched are identical
                layout = res.params["node_layout"]
                if layout in by_layout:
                    first = by_layout[layout]
                    np.testing.assert_array_equal(res.hits.tri, first.hits.tri)
                    np.testing.assert_array_equal(res.hits.t, first.hits.t)
                    np.testing.assert_array_equal(res.nodes, first.nodes)
                else:
                    by_layout[layout] = res
        assert set(by_layout) == {"bvh2-64", "bvh2-inline-64"}
    tally.finish()


def _every_configuration():
    out = []
    for n, v in VARIANTS.items():
        if v.cooperative:
            continue
        for name, params in configurations(n):
            if v.placement == "lds" and "global_stack_entries" not in params:
                params = {**params, "stack_entries": 4, "global_stack_entries": 32}  # spills
            out.append(pytest.param(n, params, id=f"{n}-{name}"))
    return out


@pytest.mark.parametrize("variant, params", _every_configuration())
def test_traced_and_plain_kernels_agree_and_runs_are_deterministic(variant, params):
    # two threads in small chunks and one thread in one chunk record the same events; the plain
    # kernel (the same source without recording) finds the same hits and fetches the same nodes
    acc = accel_of("interior")
    kind = "ao" if get_variant(variant).family.name == "stackless" else "bounce1"
    rays = make_rays(acc.scene, kind, 48, 32, seed=3)
    kw = {**params, **kw_for(variant, treelet_nodes=300)}
    a = run(variant, acc, rays, threads=2, chunk_rays=256, **kw)
    b = run(variant, acc, rays, threads=1, chunk_rays=4096, **kw)
    plain = run(variant, acc, rays, traced=False, **kw)
    for f in ("lane", "pc", "addr", "depth"):
        np.testing.assert_array_equal(getattr(a.events, f), getattr(b.events, f))
    np.testing.assert_array_equal(a.hits.tri, plain.hits.tri)
    np.testing.assert_array_equal(a.hits.t, plain.hits.t)
    np.testing.assert_array_equal(a.nodes, plain.nodes)
    np.testing.assert_array_equal(a.max_stack, plain.max_stack)
    if "stack_entries" in params and params.get("global_stack_entries"):
        assert (a.events.pc == st.SPILL_STORE).any()  # the spilling configurations do spill here


def _expected_stack_addr(amap, placement, lds_layout, entries, lane, sp):
    j, w = lane % 64, lane // 64
    if placement == "lds":
        return (j * entries + sp) * 4 if lds_layout == "contiguous" else (sp * 64 + j) * 4
    base = amap.base("stack")
    if placement == "global":
        return base + (lane * entries + sp) * 4
    return base + (w * entries * 64 + sp * 64 + j) * 4


@pytest.mark.parametrize("variant, lds_layout", [("stack-lds", "interleaved"), ("stack-lds", "contiguous"),
                                                 ("stack-global", "interleaved"), ("stack-scratch", "interleaved")])
def test_trace_invariants(variant, lds_layout):
    # the earlier configuration: the bvh2-64 layout, a stack that never spills
    acc = accel_of("interior")
    nodes, tris = acc.nodes, acc.tris
    rays = make_rays(acc.scene, "primary", 40, 30, order="morton")
    entries = 48
    res = run(variant, acc, rays, **{**EARLIER[variant], **kw_for(variant, stack_entries=entries,
                                                                  lds_layout=lds_layout)})
    ev, prog, amap = res.events, res.program, res.address_map
    placement = get_variant(variant).placement

    # the trace parses under the declared program (program order per lane)
    rep = replay(prog, ev)
    assert rep.n_events == len(ev)

    # every address lies inside its buffer
    size = prog.table("size")[ev.pc]
    region = amap.region_index(ev.addr, size)
    names = [r.name for r in amap.regions]
    expect_region = {st.LOAD_RAY: "rays", st.STORE_HIT: "hits", st.FETCH_NODE: "nodes", st.FETCH_TRI: "tris"}
    for pc, name in expect_region.items():
        sel = ev.pc == pc
        assert np.all(region[sel] == names.index(name)), name
    stack_ops = (ev.pc == st.PUSH) | (ev.pc == st.POP)
    if placement == "lds":
        assert np.all(ev.addr[stack_ops] < prog.lds_bytes_per_wave)
    else:
        assert np.all(region[stack_ops] == names.index("stack"))

    # per lane: counts match the kernel's own, and the node fetches replay a valid depth-first walk
    off = ev.lane_offsets()
    for lane in range(0, len(rays), 7):
        pcs = ev.pc[off[lane]:off[lane + 1]]
        addrs = ev.addr[off[lane]:off[lane + 1]].astype(np.int64)
        assert pcs[0] == st.LOAD_RAY and pcs[-1] == st.STORE_HIT
        assert np.count_nonzero(pcs == st.FETCH_NODE) == res.nodes[lane]
        assert np.count_nonzero(pcs == st.FETCH_TRI) == res.tris[lane]
        fetched = (addrs[pcs == st.FETCH_NODE] - amap.base("nodes")) // st.NODE_BYTES
        assert fetched[0] == 0
        stack, sp, i_fetch, current, leaf_tris, fetched_tris = [], 0, 0, 0, set(), []
        for pc, a in zip(pcs, addrs):
            if pc == st.FETCH_NODE:
                current = int(fetched[i_fetch])
                i_fetch += 1
                refs, counts = nodes.refs[current], nodes.counts[current]
                leaf_tris = {int(-1 - r) + k for r, c in zip(refs, counts) if r < 0 for k in range(c)}
                nxt = int(fetched[i_fetch]) if i_fetch < len(fetched) else None
                children = {int(r) for r in refs if r >= 0}
            elif pc == st.FETCH_TRI:
                t = (int(a) - amap.base("tris")) // st.TRI_BYTES
                assert t in leaf_tris, "a triangle outside the current node's leaf children"
                fetched_tris.append(int(tris.ids[t]))
            elif pc == st.PUSH:
                assert a == _expected_stack_addr(amap, placement, lds_layout, entries, lane, sp)
                # both children hit: descend into one, push the other
                assert nxt in children
                stack.append((children - {nxt}).pop())
                sp += 1
            elif pc == st.POP:
                sp -= 1
                assert a == _expected_stack_addr(amap, placement, lds_layout, entries, lane, sp)
                assert nxt == stack.pop(), "a pop must resume at the node pushed there"
        # descending without a push or pop goes to a child of the node just fetched
        assert res.max_stack[lane] <= entries
        if res.hits.tri[lane] >= 0:
            assert int(res.hits.tri[lane]) in fetched_tris


def test_descents_without_stack_traffic_go_to_a_child():
    acc = accel_of("bumpy")
    rays = make_rays(acc.scene, "primary", 24, 16)
    res = run("stack-global", acc, rays)
    ev = res.events
    off = ev.lane_offsets()
    for lane in range(len(rays)):
        pcs = ev.pc[off[lane]:off[lane + 1]]
        addrs = ev.addr[off[lane]:off[lane + 1]].astype(np.int64)
        prev, popped = None, False
        for pc, a in zip(pcs, addrs):
            if pc == st.FETCH_NODE:
                node = (a - res.address_map.base("nodes")) // st.NODE_BYTES
                if prev is not None and not popped:
                    assert node in acc.nodes.refs[prev], "descended to a node that is not a child"
                prev, popped = node, False
            elif pc == st.POP:
                popped = True


@pytest.mark.parametrize("spill", [False, True])
def test_stack_overflow_is_reported_never_a_wrong_hit(spill):
    acc = accel_of("interior")
    rays = make_rays(acc.scene, "primary", 32, 24)
    # a 1-entry stack that never spills, or a 2-slot LDS stack (the sentinel and one entry) whose global
    # stack holds one spilled block: RadeonRays would write past it, here the ray ends with STATUS_OVERFLOW
    kw = ({"stack_entries": 2, "global_stack_entries": 2} if spill else
          {**EARLIER["stack-lds"], "stack_entries": 1})
    what = "2-entry LDS stack and its 2-entry global stack" if spill else "1-entry traversal stack"
    with pytest.raises(StackOverflowError, match=f"overflowed the {what}"):
        run("stack-lds", acc, rays, **kw)
    res = run("stack-lds", acc, rays, allow_overflow=True, traced=False, **kw)
    over = res.status == st.STATUS_OVERFLOW
    assert over.any() and not over.all()
    assert np.all(res.hits.tri[over] == -1)
    ref = reference_for(acc.scene).intersect(rays)
    ok = ~over
    np.testing.assert_array_equal(res.hits.tri[ok], ref.tri[ok])
    # replay still works: an overflowing lane ends its traversal and stores its (invalid) hit
    traced = run("stack-lds", acc, rays, allow_overflow=True, **kw)
    replay(traced.program, traced.events)
    if spill:
        # the overflowing rays are those whose stack outgrew the LDS slot and the one block
        deep = run("stack-lds", acc, rays, traced=False, stack_entries=64, global_stack_entries=0)
        np.testing.assert_array_equal(over, deep.max_stack > 2)


def test_spilling_stack_parameters_are_checked():
    acc = accel_of("bumpy")
    rays = make_rays(acc.scene, "primary", 8, 8)
    with pytest.raises(ValueError, match="stack_entries must be at least 2 when a full LDS stack spills"):
        run("stack-lds", acc, rays, stack_entries=1)
    with pytest.raises(ValueError, match="global_stack_entries must be 0 or at least stack_entries"):
        run("stack-lds", acc, rays, stack_entries=16, global_stack_entries=8)
    with pytest.raises(ValueError, match="global_stack_entries must be at most 256, got 300"):
        run("stack-lds", acc, rays, global_stack_entries=300)
    # two blocks of the LDS stack's slots unless given: RadeonRays' 32 entries for its 16 slots
    assert run("stack-lds", acc, rays, traced=False).params["global_stack_entries"] == 32
    assert run("stack-lds", acc, rays, traced=False, stack_entries=128).params["global_stack_entries"] == 256
    with pytest.raises(ValueError, match="stack-global does not use global_stack_entries"):
        run("stack-global", acc, rays, global_stack_entries=32)
    with pytest.raises(ValueError, match="node_layout must be one of bvh2-64, bvh2-inline-64"):
        run("stack-lds", acc, rays, node_layout="skip-32")
    leaves4 = build_accel(acc.scene, leaf_size=4)
    with pytest.raises(ValueError, match="stores one triangle in a leaf node"):
        run("stack-lds", leaves4, rays)
    run("stack-lds", leaves4, rays, node_layout="bvh2-64", traced=False)  # the other layout takes any leaf size


def _lds_slot_addr(lds_layout, entries, lane, slot):
    j = lane % 64
    return (j * entries + slot) * 4 if lds_layout == "contiguous" else (slot * 64 + j) * 4


@pytest.mark.parametrize("lds_layout", ["interleaved", "contiguous"])
def test_spill_and_refill_steps(lds_layout):
    """RadeonRays' short stack, step by step: a lane's trace is replayed against a model of its LDS slots
    and its global stack, every address and every moved entry checked (4 LDS slots, so that rays spill)."""
    acc = accel_of("interior")
    lay = acc.inline
    rays = make_rays(acc.scene, "bounce1", 40, 30, seed=5)
    E, G = 4, 32
    res = run("stack-lds", acc, rays, stack_entries=E, global_stack_entries=G, lds_layout=lds_layout)
    ev, prog, amap = res.events, res.program, res.address_map
    assert res.params["global_stack_entries"] == G and res.params["node_layout"] == "bvh2-inline-64"
    assert replay(prog, ev).n_events == len(ev)
    assert prog.lds_bytes_per_wave == E * 4 * 64
    assert amap["global_stack"].size == len(rays) * G * 4 and "tris" not in amap
    for pc, space, kind in ((st.STACK_INIT, "LDS", "STORE"), (st.SPILL_LOAD, "LDS", "LOAD"),
                            (st.SPILL_STORE, "GLOBAL", "STORE"), (st.REFILL_LOAD, "GLOBAL", "LOAD"),
                            (st.REFILL_STORE, "LDS", "STORE"), (st.REFILL_POP, "LDS", "LOAD")):
        ins = prog.instr(pc)
        assert (ins.space.name, ins.kind.name, ins.size) == (space, kind, 4)
    node_base, gbase = amap.base("nodes"), amap.base("global_stack")
    off = ev.lane_offsets()
    spills = refills = 0
    for lane in range(len(rays)):
        pcs = ev.pc[off[lane]:off[lane + 1]].tolist()
        addrs = ev.addr[off[lane]:off[lane + 1]].astype(np.int64).tolist()
        assert pcs[:2] == [st.LOAD_RAY, st.STACK_INIT] and pcs[-1] == st.STORE_HIT
        assert addrs[1] == _lds_slot_addr(lds_layout, E, lane, 0)
        lds = {0: "sentinel"}
        glob = {}
        sp, nb, i, node, expect = 1, 0, 2, None, 0  # the root first
        lds_at = lambda s: _lds_slot_addr(lds_layout, E, lane, s)  # noqa: E731
        glob_at = lambda s: gbase + (lane * G + s) * 4  # noqa: E731
        fetched = 0
        while pcs[i] != st.STORE_HIT:
            pc, a = pcs[i], addrs[i]
            if pc == st.FETCH_NODE:
                node = (a - node_base) // 64
                assert expect is None or node == expect, "fetched a node the stack or the descent did not give"
                fetched += 1
                leaf = lay.refs[node, 0] < 0
                assert (pcs[i + 1] == st.LEAF_TRI) == leaf
                children = set(lay.refs[node].tolist()) if not leaf else set()
                nxt = (addrs[i + 1] - node_base) // 64 if pcs[i + 1] == st.FETCH_NODE else None
                if nxt is not None:
                    assert nxt in children, "a descent without the stack goes to a child"
                expect = nxt
            elif pc == st.SPILL_LOAD:
                # a push onto a full LDS stack: slots 1 .. E-1 go to the next block, in order
                assert sp == E
                for s in range(1, E):
                    assert (pcs[i], addrs[i]) == (st.SPILL_LOAD, lds_at(s))
                    assert (pcs[i + 1], addrs[i + 1]) == (st.SPILL_STORE, glob_at(nb * E + s))
                    glob[nb * E + s] = lds[s]
                    i += 2
                assert pcs[i] == st.PUSH
                nb += 1
                sp = 1
                spills += 1
                continue
            elif pc == st.PUSH:
                assert sp < E and a == lds_at(sp)
                nxt = (addrs[i + 1] - node_base) // 64
                assert pcs[i + 1] == st.FETCH_NODE and nxt in children
                lds[sp] = (children - {nxt}).pop()  # the other child waits
                sp += 1
                expect = nxt
            elif pc == st.POP:
                sp -= 1
                assert a == lds_at(sp)
                if sp > 0:
                    expect = lds[sp]
                else:
                    # the sentinel: refill from the last block, or this was the lane's last pop
                    if nb == 0:
                        assert pcs[i + 1] == st.STORE_HIT
                        i += 1
                        break
                    nb -= 1
                    i += 1
                    for s in range(1, E):
                        assert (pcs[i], addrs[i]) == (st.REFILL_LOAD, glob_at(nb * E + s))
                        assert (pcs[i + 1], addrs[i + 1]) == (st.REFILL_STORE, lds_at(s))
                        lds[s] = glob[nb * E + s]
                        i += 2
                    assert (pcs[i], addrs[i]) == (st.REFILL_POP, lds_at(E - 1))
                    sp = E - 1
                    expect = lds[sp]
                    refills += 1
            else:
                assert pc == st.LEAF_TRI, f"unexpected {prog.instr(pc).name}"
            i += 1
        assert nb == 0 or rays.any_hit
        assert fetched == res.nodes[lane]
        assert res.max_stack[lane] <= (G // E) * (E - 1) + E - 1
    assert spills > 20 and refills > 20
    # the same walk as the stack that never spills
    big = run("stack-lds", acc, rays, stack_entries=64, global_stack_entries=0)
    np.testing.assert_array_equal(res.nodes, big.nodes)
    np.testing.assert_array_equal(res.hits.tri, big.hits.tri)
    for pc in (st.FETCH_NODE, st.LEAF_TRI):
        np.testing.assert_array_equal(ev.addr[ev.pc == pc], big.events.addr[big.events.pc == pc])


def test_variant_names_and_aliases():
    assert get_variant("singular_localStack").name == "stack-lds"
    # registry order is table order
    assert list(VARIANTS)[:6] == ["stack-lds", "stack-global", "stack-scratch", "stackless", "implicit",
                                  "implicit-stack-lds"]
    for alias, name in (("singular_stackless", "stackless"), ("singular_implicit", "implicit"),
                        ("singular_implicit_localStack", "implicit-stack-lds")):
        assert get_variant(alias).name == name
    with pytest.raises(ValueError, match="unknown traversal variant 'nope'"):
        get_variant("nope")
    with pytest.raises(ValueError, match="stack_entries"):
        run("stack-lds", accel_of("bumpy"), make_rays(accel_of("bumpy").scene, "primary", 8, 8), stack_entries=0)


def test_degenerate_triangles_never_produce_a_hit():
    from simt_raycast.rays import RaySet
    from simt_raycast.scenes import Camera, Scene

    # a unit triangle at z = 5 behind three degenerate ones at z = 1 (a point, a line, a sliver of zero area)
    tris = np.array([[[0, 0, 1], [0, 0, 1], [0, 0, 1]],
                     [[-1, 0, 1], [1, 0, 1], [3, 0, 1]],
                     [[-1, -1, 1], [1, 1, 1], [0.5, 0.5, 1]],
                     [[-2, -2, 5], [2, -2, 5], [0, 2, 5]]], np.float32)
    scene = Scene(name="degenerate", triangles=tris, source="test",
                  camera=Camera((0, 0, -1), (0, 0, 1), (0, 1, 0), 40.0), ao_length=1.0)
    assert scene.n_degenerate == 3
    acc = build_accel(scene)
    xy = np.array([[0, 0], [0.5, 0], [0.25, 0.25], [0.1, -0.3]], np.float32)
    n = len(xy)
    rays = RaySet(kind="primary", origins=np.c_[xy, np.zeros(n, np.float32)].astype(np.float32),
                  directions=np.tile(np.array([0, 0, 1], np.float32), (n, 1)), tmin=np.zeros(n, np.float32),
                  tmax=np.full(n, np.inf, np.float32), any_hit=False, pixel=np.arange(n, dtype=np.int32),
                  width=n, height=1, order="scanline", seed=0, params={})
    for variant in VARIANTS:
        res = run(variant, acc, rays)
        assert list(res.hits.tri) == [3] * n
        np.testing.assert_allclose(res.hits.t, 5.0, rtol=1e-6)


@pytest.mark.parametrize("leaf_size", [2, 4, 8])
def test_larger_leaves_give_the_same_hits(leaf_size):
    sc = load_scene("interior")
    acc = build_accel(sc, leaf_size=leaf_size)
    assert acc.bvh.n_nodes < 2 * sc.n_triangles - 1
    ref = reference_for(sc)
    for kind in ("primary", "ao", "bounce1"):
        rays = make_rays(sc, kind, 48, 32, reference=ref)
        res = run("stack-global", acc, rays)
        replay(res.program, res.events)
        cmp = compare_hits(res.hits, ref.intersect(rays), rays, sc.triangles)
        assert cmp.n_unexplained == 0, cmp.summary()
