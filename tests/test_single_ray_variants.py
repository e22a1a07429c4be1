"""The stackless, implicit (treelet) and implicit-stack-lds variants, 16-bit stack entries, lane slices of
every single-ray variant, and the per-variant statistics."""

import json

import numpy as np
import pytest
from scene_cases import EARLIER, EmbreeTally, accel_of, configurations, embree_ray_sets, kw_for, scene_params

from cachemodel.replay import replay
from cachemodel.simulate import simulate
from kernels import stack_traversal as st
from kernels import stackless_traversal as sl
from simt_raycast.catalogue import load_scene, scene_dir
from simt_raycast.cli import main
from simt_raycast.layout import default_treelet_nodes, treelet_record_ends
from simt_raycast.rays import make_rays
from simt_raycast.reference import EmbreeReference, compare_hits
from simt_raycast.tracefile import load_trace
from simt_raycast.variants import run, variant_stats

FILE_SCENES = ("teapot", "bunny", "sponza", "conference")
NEW = ("stackless", "implicit", "implicit-stack-lds")
SINGLE_RAY = ("stack-lds", "stack-global", "stack-scratch") + NEW


@pytest.mark.parametrize("scene", scene_params(FILE_SCENES))
def test_every_hit_agrees_with_embree(scene):
    acc = accel_of(scene)
    # the measurements' treelets, and small ones so that rays cross many treelet boundaries
    small = max(acc.bvh.n_nodes // 37, 1)
    tally = EmbreeTally()
    for kind, rays, expect in embree_ray_sets(acc, 40, 30):
        for variant, tn in (("stackless", None), ("implicit", None), ("implicit", small),
                            ("implicit-stack-lds", None), ("implicit-stack-lds", small)):
            for name, params in configurations(variant):
                res = run(variant, acc, rays, traced=False, **params, **kw_for(variant, treelet_nodes=tn))
                tally.check(res, expect, rays, acc.scene.triangles, f"{variant} {name} {tn} {kind}")
    tally.finish()


def test_implicit_visits_exactly_the_stackless_nodes():
    acc = accel_of("interior")
    rays = make_rays(acc.scene, "bounce1", 48, 32, seed=3)
    a = run("stackless", acc, rays)
    b = run("implicit", acc, rays, treelet_nodes=97)
    pa, pb = a.events, b.events
    # the treelet schedule only parks lanes: each lane's node and triangle fetches are the same, in order
    for pc in (sl.FETCH_NODE, sl.FETCH_TRI):
        np.testing.assert_array_equal(pa.addr[pa.pc == pc], pb.addr[pb.pc == pc])
    np.testing.assert_array_equal(a.hits.tri, b.hits.tri)
    np.testing.assert_array_equal(a.nodes, b.nodes)


def _resume_scan(follows: list, top: int) -> tuple[int, list]:
    """Check what one scan of the deferred list did, from the top: ``follows[j]`` is what became of the j-th
    entry, None (it became the node or stayed where it was) or the ``(pc, slot)`` of its RESUME_PUSH or
    DEFER_KEEP. The entries before the first taken one stay, the first taken one becomes the node, and
    after it the entries of later treelets move down, packed from slot ``top``.

    Returns:
        The deferred entries kept, and the slots of the pushes in order.
    """
    quiet = follows.count(None)
    assert quiet >= 1 and all(f is None for f in follows[:quiet]), "the first taken entry ends it"
    kept, pushed = quiet - 1, []
    for f_pc, f_slot in follows[quiet:]:
        if f_pc == st.DEFER_KEEP:
            assert f_slot == top - kept
            kept += 1
        else:
            pushed.append(f_slot)
    return kept, pushed


def _regions(res):
    ev, prog, amap = res.events, res.program, res.address_map
    size = prog.table("size")[ev.pc]
    return amap.region_index(ev.addr, size), [r.name for r in amap.regions]


@pytest.mark.parametrize("triangle_layout", ["indexed", "tri-48"])
@pytest.mark.parametrize("treelet_nodes", [None, 151])
def test_stackless_trace_invariants(treelet_nodes, triangle_layout):
    acc = accel_of("interior")
    skip = acc.skip
    rays = make_rays(acc.scene, "primary", 40, 30, order="morton")
    variant = "stackless" if treelet_nodes is None else "implicit"
    res = run(variant, acc, rays, triangle_layout=triangle_layout, **kw_for(variant, treelet_nodes=treelet_nodes))
    ev, amap, prog = res.events, res.address_map, res.program
    assert replay(prog, ev).n_events == len(ev)
    region, names = _regions(res)
    tri_pcs = {"indexed": (sl.FETCH_FACE,), "tri-48": (sl.FETCH_TRI,)}[triangle_layout]
    expect = [(sl.LOAD_RAY, "rays"), (sl.STORE_HIT, "hits"), (sl.FETCH_NODE, "nodes")]
    if triangle_layout == "indexed":
        expect += [(sl.FETCH_FACE, "faces"), (sl.FETCH_V0, "vertices"), (sl.FETCH_V1, "vertices"),
                   (sl.FETCH_V2, "vertices")]
        assert "tris" not in amap and amap["faces"].size == acc.indexed.n_records * 20
        assert amap["vertices"].size == acc.indexed.n_vertices * 16
        # the face read is its three indices (one dwordx3), each vertex an OpenCL float3 (one dwordx4)
        assert [prog.instr(p).size for p in (sl.FETCH_FACE, sl.FETCH_V0, sl.FETCH_V1, sl.FETCH_V2)] == [12, 16, 16, 16]
        assert prog.instr(sl.FETCH_V1).waits_for == (sl.FETCH_FACE,)
        # a face's three vertex fetches follow it and read the vertices it names
        faces = np.flatnonzero(ev.pc == sl.FETCH_FACE)
        k = (ev.addr[faces] - np.uint64(amap.base("faces"))).astype(np.int64) // 20
        for j, pc in enumerate((sl.FETCH_V0, sl.FETCH_V1, sl.FETCH_V2)):
            assert (ev.pc[faces + 1 + j] == pc).all() and (ev.lane[faces + 1 + j] == ev.lane[faces]).all()
            vert = (ev.addr[faces + 1 + j] - np.uint64(amap.base("vertices"))).astype(np.int64) // 16
            np.testing.assert_array_equal(vert, acc.indexed.faces[k, j])
    else:
        expect.append((sl.FETCH_TRI, "tris"))
    for pc, name in expect:
        assert np.all(region[ev.pc == pc] == names.index(name)), name
    assert amap["nodes"].size == skip.n_records * sl.NODE_BYTES
    off = ev.lane_offsets()
    tn = treelet_nodes or 1
    for lane in range(0, len(rays), 5):
        pcs = ev.pc[off[lane]:off[lane + 1]]
        addrs = ev.addr[off[lane]:off[lane + 1]].astype(np.int64)
        assert pcs[0] == sl.LOAD_RAY and pcs[-1] == sl.STORE_HIT
        fetched = (addrs[pcs == sl.FETCH_NODE] - amap.base("nodes")) // sl.NODE_BYTES
        assert len(fetched) == res.nodes[lane] and np.count_nonzero(np.isin(pcs, tri_pcs)) == res.tris[lane]
        assert fetched[0] == 0
        # the fixed order: each fetch is the first child (next record) or the skip link of the one before
        for a, b in zip(fetched[:-1], fetched[1:]):
            assert b == a + 1 or b == skip.skip[a]
        assert np.all(np.diff(fetched) > 0)
        if treelet_nodes is None:
            assert not np.isin(pcs, (sl.TREELET, sl.TREELET_ENTER)).any()
            continue
        # treelet passes: one TREELET per treelet up to the one of the last node, fetches inside the entered one
        k = -1
        entered = 0
        for pc, a in zip(pcs, addrs):
            if pc == sl.TREELET:
                k += 1
            elif pc == sl.TREELET_ENTER:
                entered += 1
                cur = k
            elif pc == sl.FETCH_NODE:
                node = (a - amap.base("nodes")) // sl.NODE_BYTES
                assert node // tn == cur == k
        assert k == fetched[-1] // tn or res.hits.tri[lane] >= 0 and rays.any_hit
        assert entered == len(np.unique(fetched // tn))


@pytest.mark.parametrize("entry_bytes", [4, 2])
def test_implicit_stack_lds_trace_invariants(entry_bytes):
    acc = accel_of("interior")
    rays = make_rays(acc.scene, "bounce1", 40, 30, seed=5)
    tn, entries = 211, 48
    # the earlier configuration: the bvh2-64 layout, the deferred references in the LDS array beside the stack
    res = run("implicit-stack-lds", acc, rays, **{**EARLIER["implicit-stack-lds"], "treelet_nodes": tn,
                                                  "stack_entries": entries, "stack_entry_bytes": entry_bytes})
    ev, prog, amap = res.events, res.program, res.address_map
    assert replay(prog, ev).n_events == len(ev)
    assert prog.lds_bytes_per_wave == entries * entry_bytes * 64
    ends = treelet_record_ends(acc.bvh, tn)
    assert amap["treelets"].size == len(ends) * 4
    region, names = _regions(res)
    for pc, name in ((st.LOAD_RAY, "rays"), (st.STORE_HIT, "hits"), (st.FETCH_NODE, "nodes"), (st.FETCH_TRI, "tris"),
                     (st.TREELET, "treelets")):
        assert np.all(region[ev.pc == pc] == names.index(name)), name
    lds = np.isin(ev.pc, (st.PUSH, st.POP, st.RESUME_LOAD, st.RESUME_PUSH, st.DEFER_KEEP, st.DEFER))
    assert lds.any() and np.all(ev.addr[lds] + entry_bytes <= prog.lds_bytes_per_wave)
    off = ev.lane_offsets()
    starts = np.concatenate([[0], ends[:-1]])
    for lane in range(0, len(rays), 3):
        pcs = ev.pc[off[lane]:off[lane + 1]]
        addrs = ev.addr[off[lane]:off[lane + 1]].astype(np.int64)
        assert np.count_nonzero(pcs == st.FETCH_NODE) == res.nodes[lane]
        assert np.count_nonzero(pcs == st.FETCH_TRI) == res.tris[lane]
        # slot of an LDS event (interleaved layout): address = (slot * 64 + lane) * bytes
        slots = (addrs // entry_bytes - lane % 64) // 64
        k, n_def, sp, visited, i = -1, 0, 0, [], 0
        top = entries - 1  # deferred entries fill the array from its top
        while i < len(pcs):
            pc = pcs[i]
            if pc == st.TREELET:
                k = (int(addrs[i]) - amap.base("treelets")) // 4
            elif pc == st.TREELET_ENTER:
                assert (pcs[i + 1] == st.RESUME_LOAD) == (n_def > 0)
            elif pc == st.RESUME_LOAD:
                # one scan of the deferred list, from its top: an entry of this treelet becomes the node
                # (the first, no event) or is pushed; one of a later treelet stays (in place while nothing
                # was taken yet, else moved down: DEFER_KEEP)
                follows = []
                for j in range(n_def):
                    assert pcs[i] == st.RESUME_LOAD and slots[i] == top - j
                    i += 1
                    if pcs[i] in (st.RESUME_PUSH, st.DEFER_KEEP):
                        follows.append((pcs[i], slots[i]))
                        i += 1
                    else:
                        follows.append(None)
                n_def, pushed = _resume_scan(follows, top)
                for slot in pushed:
                    assert slot == sp
                    sp += 1
                continue
            elif pc == st.FETCH_NODE:
                r = (int(addrs[i]) - amap.base("nodes")) // st.NODE_BYTES
                assert starts[k] <= r < ends[k], "a node fetched outside the current treelet"
                assert k == 0 or r >= ends[k - 1]
                visited.append(r)
            elif pc == st.DEFER:
                assert slots[i] == top - n_def
                n_def += 1
            elif pc == st.PUSH:
                assert slots[i] == sp
                sp += 1
            elif pc == st.POP:
                sp -= 1
                assert slots[i] == sp
            assert sp + n_def <= entries
            i += 1
        assert sp == 0 and n_def == 0, "every deferred node was taken up"
        assert len(visited) == len(set(visited)), "a node fetched twice"
        assert res.max_stack[lane] <= entries
    # same hits as the plain stack traversal, near-child-first order inside each treelet
    ref = run("stack-lds", acc, rays, traced=False)
    cmp = compare_hits(res.hits, ref.hits, rays, acc.scene.triangles)
    assert cmp.n_unexplained == 0


def test_implicit_stack_lds_with_a_spilling_stack():
    """Today's implicit-stack-lds: RadeonRays' spilling LDS stack inside each treelet, the deferred
    references in the ray's global stack from its top, spilled blocks from its bottom, never meeting."""
    acc = accel_of("interior")
    rays = make_rays(acc.scene, "bounce1", 40, 30, seed=5)
    # 2 LDS slots (the sentinel and one entry) and small treelets: spills, resumed pushes that spill, kept entries
    E, G, tn = 2, 32, 37
    res = run("implicit-stack-lds", acc, rays, treelet_nodes=tn, stack_entries=E, global_stack_entries=G)
    ev, prog, amap = res.events, res.program, res.address_map
    assert replay(prog, ev).n_events == len(ev)
    assert res.params["global_stack_entries"] == G and res.params["node_layout"] == "bvh2-inline-64"
    for pc in (st.DEFER, st.RESUME_LOAD, st.DEFER_KEEP, st.SPILL_STORE, st.REFILL_LOAD, st.RESUME_SPILL_STORE):
        assert prog.instr(pc).space.name == "GLOBAL"
    for pc in (st.PUSH, st.POP, st.RESUME_PUSH, st.RESUME_SPILL_LOAD, st.STACK_INIT):
        assert prog.instr(pc).space.name == "LDS"
    ends = treelet_record_ends(acc.bvh, tn, inline=True)
    np.testing.assert_array_equal(ends, np.minimum(np.arange(1, len(ends) + 1) * tn, acc.bvh.n_nodes))
    starts = np.concatenate([[0], ends[:-1]])
    gbase = amap.base("global_stack")
    off = ev.lane_offsets()
    seen = set()
    for lane in range(len(rays)):
        pcs = ev.pc[off[lane]:off[lane + 1]]
        gslot = (ev.addr[off[lane]:off[lane + 1]].astype(np.int64) - gbase) // 4 - lane * G
        addrs = ev.addr[off[lane]:off[lane + 1]].astype(np.int64)
        k, n_def, nb, i = -1, 0, 0, 0
        while i < len(pcs):
            pc = int(pcs[i])
            seen.add(pc)
            if pc == st.TREELET:
                k = (int(addrs[i]) - amap.base("treelets")) // 4
            elif pc == st.FETCH_NODE:
                r = (int(addrs[i]) - amap.base("nodes")) // 64
                assert starts[k] <= r < ends[k], "a node fetched outside the current treelet"
            elif pc == st.DEFER:
                assert gslot[i] == G - 1 - n_def
                n_def += 1
            elif pc == st.RESUME_LOAD:
                # one scan of the deferred list from the global stack's top: an entry of this treelet becomes
                # the node (the first, no event) or is pushed (after a spill when the LDS stack is full); one
                # of a later treelet stays (in place while nothing was taken yet, else moved: DEFER_KEEP)
                follows = []
                for j in range(n_def):
                    assert pcs[i] == st.RESUME_LOAD and gslot[i] == G - 1 - j
                    i += 1
                    if pcs[i] == st.RESUME_SPILL_LOAD:
                        for s_ in range(1, E):
                            assert pcs[i] == st.RESUME_SPILL_LOAD and pcs[i + 1] == st.RESUME_SPILL_STORE
                            assert gslot[i + 1] == nb * E + s_
                            i += 2
                        nb += 1
                        assert nb * E + n_def <= G, "a spilled block reached the deferred references"
                        seen.add(st.RESUME_SPILL_STORE)
                    if pcs[i] in (st.RESUME_PUSH, st.DEFER_KEEP):
                        follows.append((int(pcs[i]), int(gslot[i])))
                        i += 1
                    else:
                        follows.append(None)
                n_def, _ = _resume_scan(follows, G - 1)
                seen.update(f[0] for f in follows if f is not None)
                continue
            elif pc in (st.SPILL_STORE, st.RESUME_SPILL_STORE):
                assert gslot[i] // E == nb and 1 <= gslot[i] % E < E
                if gslot[i] % E == E - 1:
                    nb += 1
                    assert nb * E + n_def <= G, "a spilled block reached the deferred references"
            elif pc == st.REFILL_LOAD:
                if gslot[i] % E == 1:
                    nb -= 1
                assert gslot[i] // E == nb
            i += 1
        assert nb == 0 and n_def == 0
        assert res.max_stack[lane] <= G + E
    assert {st.SPILL_LOAD, st.REFILL_LOAD, st.DEFER, st.RESUME_LOAD, st.RESUME_PUSH, st.RESUME_SPILL_STORE,
            st.DEFER_KEEP} <= seen
    # the closest hits of the stack traversal without treelets
    ref = run("stack-lds", acc, rays, traced=False)
    cmp = compare_hits(res.hits, ref.hits, rays, acc.scene.triangles)
    assert cmp.n_unexplained == 0


@pytest.mark.parametrize("variant", SINGLE_RAY)
def test_lane_slices_equal_the_cut_of_the_whole_run(variant):
    acc = accel_of("bumpy")
    rays = make_rays(acc.scene, "bounce1", 32, 24, seed=2)
    whole = run(variant, acc, rays, chunk_rays=128, **kw_for(variant, treelet_nodes=500))
    lo, hi = 128, 128 + 3 * 64 + 17
    part = run(variant, acc, rays, lanes=(lo, hi), **kw_for(variant, treelet_nodes=500))
    cut = whole.events.lanes(lo, hi)
    for f in ("lane", "pc", "addr", "depth"):
        np.testing.assert_array_equal(getattr(part.events, f), getattr(cut, f))
    np.testing.assert_array_equal(part.hits.tri, whole.hits.tri[lo:hi])
    np.testing.assert_array_equal(part.hits.t, whole.hits.t[lo:hi])
    np.testing.assert_array_equal(part.nodes, whole.nodes[lo:hi])
    assert part.address_map == whole.address_map


def test_sixteen_bit_stack_entries():
    acc = accel_of("bumpy")
    rays = make_rays(acc.scene, "primary", 32, 24)
    four = run("stack-lds", acc, rays, stack_entries=32)
    two = run("stack-lds", acc, rays, stack_entries=32, stack_entry_bytes=2)
    np.testing.assert_array_equal(two.hits.tri, four.hits.tri)
    # half the LDS (so more waves fit a CU), 2-byte accesses, two lanes' entries in one bank word
    assert two.program.lds_bytes_per_wave * 2 == four.program.lds_bytes_per_wave == 32 * 4 * 64
    assert two.program.instr(st.PUSH).size == 2 and two.program.instr(st.POP).size == 2
    push2 = two.events.addr[two.events.pc == st.PUSH]
    push4 = four.events.addr[four.events.pc == st.PUSH]
    np.testing.assert_array_equal(push2 * 2, push4)
    for placement in ("stack-global", "stack-scratch"):
        g2 = run(placement, acc, rays, stack_entries=32, stack_entry_bytes=2)
        g4 = run(placement, acc, rays, stack_entries=32)
        assert g2.address_map["stack"].size * 2 == g4.address_map["stack"].size
        region, names = _regions(g2)
        assert np.all(region[np.isin(g2.events.pc, (st.PUSH, st.POP))] == names.index("stack"))
    with pytest.raises(ValueError, match="stack_entry_bytes must be one of 2, 4, got 3"):
        run("stack-lds", acc, rays, stack_entry_bytes=3)


def test_sixteen_bit_entries_are_refused_when_references_do_not_fit(monkeypatch):
    acc = accel_of("bumpy")
    rays = make_rays(acc.scene, "primary", 8, 8)
    # bumpy's references fit; pretend an entry held fewer bits to see the refusal without a large scene
    monkeypatch.setattr(st, "MAX_REF_16", 1000)
    for variant in ("stack-lds", "implicit-stack-lds"):
        with pytest.raises(ValueError, match="need more than 16 bits"):
            run(variant, acc, rays, stack_entry_bytes=2)


@pytest.mark.skipif(scene_dir() is None or not (scene_dir() / "sponza.ply").exists(), reason="sponza.ply not found")
def test_sixteen_bit_entries_are_refused_on_sponza():
    acc = accel_of("sponza")
    assert len(acc.nodes.refs) > 65536
    rays = make_rays(acc.scene, "primary", 8, 8)
    with pytest.raises(ValueError, match="132,907 node records"):  # one a tree node (bvh2-inline-64)
        run("stack-lds", acc, rays, stack_entry_bytes=2)
    with pytest.raises(ValueError, match="66,453 node records"):  # one an inner node
        run("stack-lds", acc, rays, stack_entry_bytes=2, node_layout="bvh2-64")
    assert main(["trace-dump", "--scene", "sponza", "--resolution", "8x8", "--stack-entry-bytes", "2",
                 "--out", "/nonexistent/x.npz", "--no-progress"]) == 2


def test_lds_bytes_count_in_the_occupancy():
    acc = accel_of("bumpy")
    rays = make_rays(acc.scene, "primary", 16, 8)
    big = {"stack_entries": 128, "global_stack_entries": 0}
    for variant in ("stack-lds", "implicit-stack-lds"):
        for b in (2, 4):
            res = run(variant, acc, rays, stack_entry_bytes=b, traced=False, **big)
            assert res.program.lds_bytes_per_wave == 128 * b * 64
        # RadeonRays' 16 slots of 4 bytes a lane: 4 KB a one-wave workgroup, 16 of them in a CU's 64 KB
        res = run(variant, acc, rays)
        assert res.params["stack_entries"] == 16 and res.program.lds_bytes_per_wave == 16 * 4 * 64
        assert simulate(res.program, res.events).occupancy == 16
    occ4 = simulate(run("implicit-stack-lds", acc, rays, **big).program,
                    run("implicit-stack-lds", acc, rays, **big).events).occupancy
    occ2 = simulate(run("implicit-stack-lds", acc, rays, stack_entry_bytes=2, **big).program,
                    run("implicit-stack-lds", acc, rays, stack_entry_bytes=2, **big).events).occupancy
    assert occ2 > occ4  # 32 KB a wave against 16 KB: LDS bounds the waves of a CU
    for variant in ("stackless", "implicit", "stack-global", "stack-scratch"):
        assert run(variant, acc, rays, traced=False).program.lds_bytes_per_wave == 0


def test_default_treelet_size_follows_the_measurements():
    assert default_treelet_nodes(9207) == 4096 and default_treelet_nodes(16383) == 4096
    assert default_treelet_nodes(16384) == 65536 and default_treelet_nodes(132905) == 65536
    acc = accel_of("bumpy")
    res = run("implicit", acc, make_rays(acc.scene, "primary", 8, 8), traced=False)
    assert res.params["treelet_nodes"] == 4096 and res.params["treelets"] == -(-acc.bvh.n_nodes // 4096)
    with pytest.raises(ValueError, match="treelet_nodes must be at least 1, got 0"):
        run("implicit", acc, make_rays(acc.scene, "primary", 8, 8), treelet_nodes=0)


def test_treelet_statistics_from_the_replay():
    acc = accel_of("bumpy")
    rays = make_rays(acc.scene, "bounce1", 32, 32, seed=1)
    for variant in ("implicit", "implicit-stack-lds"):
        res = run(variant, acc, rays, treelet_nodes=700)
        sim = simulate(res.program, res.events)
        stats = variant_stats(res.program, sim)
        # counted independently from the events: a wave makes as many passes as its longest lane
        ev = res.events
        per_lane = np.bincount(ev.lane[ev.pc == res.program.pc("TREELET")], minlength=len(rays))
        waves = np.pad(per_lane, (0, -len(per_lane) % 64)).reshape(-1, 64)
        assert stats["treelets_per_wave"] == pytest.approx(waves.max(axis=1).mean())
        assert stats["lanes_per_treelet"] == pytest.approx(per_lane.sum() / waves.max(axis=1).sum())
        entered = np.count_nonzero(ev.pc == res.program.pc("TREELET_ENTER"))
        assert entered == res.stats["treelets_entered"]
        assert stats["treelets_worked_per_wave"] <= stats["treelets_per_wave"] <= res.params["treelets"]
        assert 1 <= stats["lanes_working_per_treelet"] <= stats["lanes_per_treelet"] <= 64
    # stackless: nodes fetched against the stack kernel's on the same rays
    res = run("stackless", acc, rays)
    plain = run("stack-lds", acc, rays, traced=False, stack_entries=128, global_stack_entries=0)
    assert res.stats["stack_lds_nodes_fetched"] == int(plain.nodes.sum())
    assert res.stats["nodes_vs_stack_lds"] == pytest.approx(res.nodes.sum() / plain.nodes.sum())


def test_cli_trace_dump_with_an_alias_and_simulate_json(tmp_path, capsys):
    out = tmp_path / "i.npz"
    assert main(["trace-dump", "--scene", "bumpy", "--variant", "singular_implicit_localStack", "--rays", "ao",
                 "--resolution", "32x24", "--treelet-nodes", "900", "--stack-entry-bytes", "2", "--out", str(out),
                 "--no-progress"]) == 0
    assert "DISAGREE" not in capsys.readouterr().out
    lt = load_trace(out)
    assert lt.meta["variant"]["name"] == "implicit-stack-lds"
    assert lt.meta["variant"]["treelet_nodes"] == 900 and lt.meta["variant"]["stack_entry_bytes"] == 2
    sc = load_scene("bumpy")
    cmp = compare_hits(lt.hits, EmbreeReference(sc).intersect(lt.rays), lt.rays, sc.triangles)
    assert cmp.n_unexplained == 0
    js = tmp_path / "s.json"
    assert main(["simulate", str(out), "--json", str(js), "--no-progress"]) == 0
    assert "passes per wave" in capsys.readouterr().out
    data = json.loads(js.read_text())
    assert 1 <= data["variant_stats"]["treelets_per_wave"] <= -(-2 * sc.n_triangles // 900)


def test_cli_run_lists_every_single_ray_variant(tmp_path, capsys):
    js = tmp_path / "r.json"
    assert main(["run", "--scene", "bumpy", "--variants", ",".join(SINGLE_RAY), "--rays", "primary",
                 "--resolution", "32x16", "--treelet-nodes", "2048", "--json", str(js), "--no-progress"]) == 0
    text = capsys.readouterr().out
    for v in SINGLE_RAY:
        assert f" {v} " in text
    assert "differ" not in text
    runs = json.loads(js.read_text())["runs"]
    by = {r["variant"]: r for r in runs}
    assert by["implicit"]["variant_stats"]["treelet_nodes"] == 2048
    assert by["stackless"]["variant_stats"]["nodes_vs_stack_lds"] > 1
    assert "treelets_per_wave" in by["implicit-stack-lds"]["variant_stats"]


@pytest.mark.parametrize("tn", [1, 7, 100, 4096, 10**6])
def test_treelet_table_cuts_the_records_as_the_tree(tn):
    bvh = accel_of("bumpy").bvh
    ends = treelet_record_ends(bvh, tn)
    inner = np.flatnonzero(bvh.left >= 0)  # record r is tree node inner[r] (pre-order among inner nodes)
    assert len(ends) == -(-bvh.n_nodes // tn) and ends[-1] == len(inner)
    treelet_of_record = inner // tn
    np.testing.assert_array_equal(ends, np.searchsorted(treelet_of_record, np.arange(len(ends)), side="right"))
    # a child record never lies in an earlier treelet than its parent: deferral only goes forward
    refs = accel_of("bumpy").nodes.refs
    parent, child = np.nonzero(refs >= 0)[0], refs[refs >= 0]
    assert np.all(treelet_of_record[child] >= treelet_of_record[parent])
    with pytest.raises(ValueError, match="treelet_nodes must be >= 1, got 0"):
        treelet_record_ends(bvh, 0)
