"""One kernel, proven: each compiled region's memory instructions are those its traced pc records.

For every variant whose OpenCL rendering carries RT_PC anchors, the rendering
is compiled now for Fiji (as measured and with ``-g``) and cut into its
per-pc regions (kernels/gcn.py); simt_raycast.variants.resources.region_problems
compares them with the variant's declared program: kind, width, address space,
bytes per issue, one record, nothing on a skippable arm, no memory without a
traced pc. The waits and instruction counts must be those the checked-in
table records (so a change of the compiled stream is seen), and the parser is
checked on hand-written assembly where clang is absent.
"""

import shutil

import numpy as np
import pytest

from cachemodel.program import Cost
from kernels import gcn
from kernels import resources as kr
from simt_raycast.variants import get_variant
from simt_raycast.variants import resources as vres

from scene_cases import accel_of


def _have_tools():
    if shutil.which("clang") is None:
        return "clang is not installed (apt-get install clang): the renderings cannot be compiled here"
    try:
        gcn.llvm_tools()
    except gcn.AsmError as e:
        return str(e)
    table = kr.load_table()
    have, want = kr.clang_version(), table["provenance"]["clang_version"]
    if have != want:
        return f"the table was made with '{want}', this machine has '{have}': the compiled code may differ"
    return None


SKIP = _have_tools()
needs_tools = pytest.mark.skipif(SKIP is not None, reason=SKIP or "")

#: Variants whose renderings are the traced kernels (RT_PC anchors at every traced access).
ANCHORED = [n for n, spec in vres.specs().items() if kr.has_anchors(spec.source)]


def _program(row):
    """The declared program of a table row's configuration (a variant's defaults, or ``variant[param=value]``)."""
    name, given = vres.rows()[row]
    v = get_variant(name)
    return v.family.program(v, v.family.configure(v, accel_of("bumpy"), v.make_params(given)))


_COMPILED = {}


def _compiled(name):
    if name not in _COMPILED:
        _COMPILED[name] = vres.compile_regions(name)
    return _COMPILED[name]


def test_every_rendering_is_anchored():
    """Every variant's rendering is the traced kernel (issue 13; the cooperative ones since issue 14)."""
    assert set(ANCHORED) == set(vres.specs())


@needs_tools
@pytest.mark.parametrize("name", ANCHORED)
def test_compiled_regions_are_the_traced_accesses(name):
    assert vres.region_problems(_program(name), _compiled(name)) == []
    away = vres.compiled_away(_program(name), _compiled(name))
    if away:
        # the global halves the compiler removed are never traced in this configuration
        from simt_raycast.rays import make_rays
        from simt_raycast.variants import run

        accel = accel_of("bumpy")
        variant, given = vres.rows()[name]
        for kind in ("primary", "bounce1"):
            res = run(variant, accel, make_rays(accel.scene, kind, 32, 32, order="tile8"), **given)
            pcs = {res.program.pc(n) for n in away}
            assert not np.isin(res.events.pc, list(pcs)).any(), (name, kind, away)


@needs_tools
@pytest.mark.parametrize("name", ANCHORED)
def test_the_table_records_the_compiled_regions(name):
    """The checked-in counts and waits are a fresh compile's (a change of the compiled stream shows here)."""
    fresh = {k: dict(v, memory=list(v["memory"])) for k, v in _compiled(name).rows().items()}
    assert kr.get(name).regions == fresh


@needs_tools
def test_a_rendering_checked_against_another_placement_fails():
    """The negative control: the LDS stack's kernel is not the scratch stack's trace."""
    problems = vres.region_problems(_program("stack-scratch[node_layout=bvh2-inline-64]"),
                                    _compiled("stack-lds[global_stack_entries=0]"))
    assert problems == ["PUSH: compiled in address space LDS, the trace records SCRATCH",
                        "POP: compiled in address space LDS, the trace records SCRATCH"]


@needs_tools
def test_the_compiled_waits_of_the_stack_kernel():
    """Each of the triangle's three dwordx4 pieces is awaited before the next is issued: three round trips;
    the node's four are issued together and awaited in turn: one."""
    regions = kr.get("stack-lds[node_layout=bvh2-64]").regions
    assert regions["FETCH_TRI"]["waits"] == ["vmcnt(0)", "vmcnt(0)", "vmcnt(0)"]
    assert regions["FETCH_TRI"]["round_trips"] == 3.0 and regions["FETCH_TRI"]["vmem"] == 3.0
    assert regions["FETCH_NODE"]["round_trips"] == 1.0 and regions["FETCH_NODE"]["vmem"] == 4.0
    assert regions["FETCH_NODE"]["waits"][-4:] == ["vmcnt(3)", "vmcnt(2)", "vmcnt(1)", "vmcnt(0)"]
    # the exact re-evaluation of a zero edge function is an RT_RARE arm: FP64, charged nothing
    assert set(regions["FETCH_TRI"]["rare"]) == {"valu_dp", "valu_dp_mul"}
    tri = Cost.from_region(regions["FETCH_TRI"], loads=True)
    assert not any(k.startswith("valu_dp") for k, _ in tri.issue + tri.use)


@needs_tools
def test_markers_without_memory_are_anchored_or_left_to_their_surroundings():
    regions = _compiled("implicit").regions
    assert "TREELET" in regions and not _compiled("implicit").memory_of("TREELET")
    # a marker of a pc the configuration compiles out is not looked for (the preprocessor decides)
    assert "TREELET" not in _compiled("stackless").regions


@needs_tools
def test_every_instruction_is_charged_once():
    """The regions partition the kernel: every compiled instruction is in exactly one region's parts."""
    ck = _compiled("stack-lds[node_layout=bvh2-64]")
    total = sum(sum(r.issue[c] + r.use[c] + r.cond[c] + r.rare[c] for c in r.issue | r.use | r.cond | r.rare
                    if not c.startswith("stall_")) for r in ck.regions.values())
    assert total == len(ck.kernel.ins)


def test_programs_carry_the_compiled_costs():
    prog = _program("stack-lds[node_layout=bvh2-64]")
    tri = prog.instr(prog.pc("FETCH_TRI"))
    assert tri.cost is not None and tri.cost.round_trips == 3.0 and tri.cost.vmem == 3.0
    # the kernel's entry is issued with the first traced instruction, its end with the last
    load = prog.instr(prog.pc("LOAD_RAY")).cost
    own = Cost.from_region(kr.get("stack-lds[node_layout=bvh2-64]").regions["LOAD_RAY"], True)
    assert load.count("issue") > own.count("issue")
    assert "clang version" in prog.provenance and "stack.cl" in prog.provenance


# --------------------------------------------------------------------------- the parser, without clang

ASM = """\
traverse:
; %bb.0:
\ts_load_dwordx2 s[0:1], s[4:5], 0x0
\tv_lshlrev_b64 v[2:3], 4, v[0:1]
\ts_waitcnt lgkmcnt(0)
\tv_add_u32_e32 v2, vcc, s0, v2
\tv_addc_u32_e32 v3, vcc, v4, v3, vcc
.LBB0_1:
\tflat_load_dwordx4 v[4:7], v[2:3]
\ts_waitcnt vmcnt(0)
\tflat_load_dwordx4 v[8:11], v[2:3]
\ts_waitcnt vmcnt(0)
\tv_mul_f32_e32 v4, v4, v8
\tv_cmp_gt_f32_e32 vcc, 0, v4
\ts_and_saveexec_b64 s[2:3], vcc
\ts_cbranch_execz .LBB0_3
; %bb.2:
\tv_rcp_f32_e32 v5, v4
\tv_fma_f32 v5, v5, v4, v4
.LBB0_3:
\ts_or_b64 exec, exec, s[2:3]
\tv_cmp_lt_f32_e32 vcc, 0, v5
\ts_and_b64 vcc, exec, vcc
\ts_cbranch_vccnz .LBB0_1
; %bb.4:
\tflat_store_dword v[2:3], v5
\ts_endpgm
.Lfunc_end0:
"""


def test_instruction_classes():
    assert [gcn.classify(op) for op in ("v_add_u32_e32", "v_mul_lo_u32", "v_mad_u64_u32", "v_rcp_f32_e32",
                                        "v_div_scale_f32", "v_fma_f32", "v_lshlrev_b64", "v_cvt_f64_f32_e32",
                                        "v_cmp_eq_u64_e32", "v_fma_f64", "v_readfirstlane_b32")] == [
        "valu", "valu_mul32", "valu_mad64", "valu_trans", "valu_div", "valu_fma32", "valu_shift64", "valu_dp",
        "valu_dp", "valu_dp_mul", "valu_lane"]
    scalar = (("s_and_b64", "s[0:1], vcc, s[2:3]"), ("s_or_b64", "exec, exec, s[2:3]"),
              ("s_and_saveexec_b64", "s[0:1], vcc"), ("s_load_dwordx8", ""), ("s_waitcnt", "vmcnt(0)"),
              ("s_branch", ".LBB0_1"), ("s_cbranch_execz", ".LBB0_1"), ("ds_read_b32", ""),
              ("flat_store_dwordx2", ""), ("s_endpgm", ""))
    assert [gcn.classify(op, args) for op, args in scalar] == [
        "salu", "salu_exec", "salu_saveexec", "smem_x8", "waitcnt", "branch", "cbranch_untaken", "lds",
        "vmem_store", "sopp"]
    assert gcn.mem_info("flat_load_dwordx4") == gcn.MemOp("LOAD", "VMEM", 16)
    assert gcn.mem_info("ds_write_b32") == gcn.MemOp("STORE", "LDS", 4)
    assert gcn.mem_info("buffer_load_dword") == gcn.MemOp("LOAD", "VMEM", 4)
    assert gcn.mem_info("v_add_f32_e32") is None
    with pytest.raises(gcn.AsmError, match="unknown instruction"):
        gcn.classify("x_frob")


def test_regions_of_hand_written_assembly():
    """A loop whose load is read in two awaited pieces (two round trips), an arm behind a skip branch (cond),
    the back edge charged to the loop's head pc, and a store after the loop."""
    k = gcn.parse_kernel(ASM, "traverse")
    assert k.blocks == ["entry", ".LBB0_1", "%bb.2", ".LBB0_3", "%bb.4"]
    assert set(k.succ[".LBB0_1"]) == {"%bb.2", ".LBB0_3"} and set(k.succ[".LBB0_3"]) == {".LBB0_1", "%bb.4"}
    load = next(i.idx for i in k.ins if i.op == "flat_load_dwordx4")
    store = next(i.idx for i in k.ins if i.op == "flat_store_dword")
    regs = gcn.regions(k, {load: "FETCH", store: "STORE"})
    fetch = regs["FETCH"]
    assert fetch.round_trips == 2 and fetch.waits == ["vmcnt(0)", "vmcnt(0)"]
    assert fetch.cond == {"valu_trans": 1, "valu_fma32": 1}
    assert fetch.issue["vmem_load"] == 1 and fetch.use["vmem_load"] == 1  # the second piece waits for the first
    assert fetch.use["cbranch_taken"] == 1 and "back edge" in fetch.from_loops
    assert regs["ENTRY"].issue["smem"] == 1 and regs["ENTRY"].issue["valu_shift64"] == 1
    assert regs["STORE"].issue == {"vmem_store": 1, "sopp": 1}
    row = fetch.row()
    cost = Cost.from_region(row, loads=True)
    assert cost.round_trips == 2 and cost.vmem == 2
    assert dict(cost.use)["valu_trans"] == 1  # the arm is charged after the data, on every issue
    # a branch on EXECZ right after s_and_saveexec, one on VCCNZ right after the write of VCC: two stalls
    assert fetch.use["stall_branch"] == 2


def test_anchors_from_inline_chains():
    k = gcn.parse_kernel(ASM, "traverse")
    lines = {("k.cl", 10): "FETCH", ("k.cl", 20): "STORE"}
    chains = {i.idx: [("rt_common.h", 5), ("k.cl", 10)] for i in k.ins if i.op.startswith("flat_load")}
    chains.update({i.idx: [("k.cl", 20)] for i in k.ins if i.op.startswith("flat_store")})
    anchors, mem_pc = gcn.anchors(k, chains, lines)
    assert sorted(anchors.values()) == ["FETCH", "STORE"]  # the two pieces of FETCH form one group
    assert [mem_pc[i] for i in sorted(mem_pc)] == ["FETCH", "FETCH", "STORE"]


def test_a_damaged_region_table_is_refused(tmp_path):
    import tomllib

    from cachemodel.tomlio import dumps

    table = tomllib.loads(kr.TABLE_PATH.read_text())
    table["variants"]["stack-lds[node_layout=bvh2-64]"]["regions"]["FETCH_TRI"]["issue"]["valu_warp"] = 3.0
    bad = tmp_path / "resources.toml"
    bad.write_text(dumps(table))
    with pytest.raises(kr.ResourceError, match=r"stack-lds\[node_layout=bvh2-64\].regions.FETCH_TRI: "
                                               r"Cost.issue: unknown instruction class 'valu_warp'"):
        kr.load_table(bad)


def test_resources_command_prints_the_regions(capsys):
    from simt_raycast.cli import main

    assert main(["resources", "--regions", "stack-lds[node_layout=bvh2-64]"]) == 0
    out = capsys.readouterr().out
    row = next(ln.split() for ln in out.splitlines() if ln.startswith("stack-lds[") and " FETCH_TRI " in ln)
    # issue, use, total, the columns, then the round trips and the RT_RARE arm, then the three waits
    assert row[-3:] == ["vmcnt(0)"] * 3 and row[-5:-3] == ["3", "15"]
    assert int(row[4]) == int(row[2]) + int(row[3]) > 100
    assert not any(ln.startswith("stack-global") for ln in out.splitlines())
    # a variant's name selects the rows of all its configurations
    assert main(["resources", "--regions", "stack-lds"]) == 0
    listed = {ln.split()[0] for ln in capsys.readouterr().out.split("\n\n")[-1].splitlines()[2:]}
    assert listed == {n for n in vres.specs() if n == "stack-lds" or n.startswith("stack-lds[")}
