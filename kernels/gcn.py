"""The compiled GCN3 stream behind each traced pc: clang's gfx803 assembly cut into per-pc regions.

A variant's OpenCL rendering marks each traced access with ``RT_PC(NAME, ...)``
on the line before it (``kernels/opencl/rt_common.h``). The rendering is
compiled twice by the same command: as measured, and with ``-g``, which leaves
the instructions unchanged or nearly so (the two streams are aligned and their
memory instructions must be equal). The ``-g`` object gives every instruction
its inline chain (``llvm-objdump`` and ``llvm-symbolizer --inlining``), so a
memory instruction whose chain passes an RT_PC line belongs to that pc: no
marker is compiled into the measured kernel, so nothing is perturbed. A pc
with no memory instruction (a marker such as TREELET_ENTER) is anchored at the
first instruction of its RT_PC line (of its block, when that line compiles to
nothing: :func:`anchors`). The final machine IR of the measured
compile (``-mllvm -print-after=si-insert-waitcnts``) gives each memory
instruction's address space, size and IR object.

Regions (:func:`regions`). The kernel's basic blocks are split at anchors (the
first memory instruction of a pc's group, or a marker pc's first instruction)
into sub-blocks; each sub-block belongs to the region of its nearest
dominating anchor, with these rules:

* ``pre``: the part of a basic block before its anchor belongs to the anchor's
  region (inside a basic block EXEC does not change, so the wave issues it with
  the anchor's lanes): the address arithmetic the scheduler moved above the
  access, a loop head's wait.
* A compiled loop's *head pc* is its first anchor at the loop's own depth.
  Code of the loop not dominated by an anchor inside it (its header before
  the first anchor, e.g. the ``while`` test) is the head pc's, and so is the
  back-edge block (loop control: EXEC joins, the exit test): the wave issues
  both once an iteration, and the head pc once an iteration (but a last one
  in which no lane goes on).
* Code after a loop (walking up the dominator tree leaves a loop that does not
  contain the sub-block) belongs to the head pc of the next loop out, or to
  ``END`` outside every loop; code before the first anchor is ``ENTRY``.
* ``main`` / ``cond``: a sub-block that every path from its anchor through one
  loop iteration passes (back edges removed) is ``main``; one that a path can
  skip is ``cond``: an arm behind a skip branch (``s_cbranch_execz``, or a
  uniform ``s_cbranch_scc*``) without a pc of its own.

Charging (:meth:`Region.charge`): a wave issues a region's ``main``
instructions with every issue of its pc. The trace cannot tell whether a wave
entered a ``cond`` arm; a wave enters one when any of its lanes takes it, so
each is charged on every issue (an upper bound), except an arm the source
marks ``RT_RARE`` (the exact re-evaluation of an edge function that is exactly
zero): a lane enters it only in a case of measure zero for real scenes, so it
is charged nothing. A pc whose code the compiler emits twice (two ``DEFER``
stores) is charged the mean of its copies.

Per region, in issue order, the instructions before the first wait for the
pc's own data are its *issue* part, the rest its *use* part (a load's consumer:
the box test after FETCH_NODE); the *round trips* count the pc's loads that the
compiled code issues only after waiting for an earlier one of them (the
triangle's three ``flat_load_dwordx4``, each followed by ``s_waitcnt
vmcnt(0)``, are three). Instruction classes are those of
:data:`cachemodel.program.ISSUE_CLASSES`, whose cycles are hardware data
(:class:`cachemodel.hardware.IssueConfig`, with their sources).
"""

from __future__ import annotations

import difflib
import os
import re
import shutil
import subprocess
import tempfile
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from cachemodel.program import ISSUE_CLASSES

__all__ = [
    "AsmError",
    "CompiledKernel",
    "Ins",
    "Kernel",
    "MemOp",
    "Region",
    "active_pc_lines",
    "align",
    "anchors",
    "classify",
    "compile_regions",
    "dump",
    "inline_chains",
    "llvm_tools",
    "mem_info",
    "mir_memory",
    "parse_kernel",
    "pc_lines",
    "pc_spans",
    "rare_lines",
    "regions",
    "waitcnt_fields",
]


class AsmError(ValueError):
    """Unparsable compiler output, missing LLVM tools, or anchors that cannot be placed."""


# --------------------------------------------------------------------------- instruction classes

_VMEM = re.compile(r"^(flat|buffer|global|scratch)_(load|store|atomic)_?(\w*)$")
_WIDTH = {"dword": 4, "dwordx2": 8, "dwordx3": 12, "dwordx4": 16, "ubyte": 1, "sbyte": 1, "ushort": 2,
          "sshort": 2, "byte": 1, "short": 2, "b32": 4, "b64": 8, "b96": 12, "b128": 16, "u8": 1, "i8": 1,
          "u16": 2, "i16": 2, "b8": 1, "b16": 2, "dwordx8": 32, "dwordx16": 64}
_DP_MUL = re.compile(r"^v_(mul_f64|fma_f64|div_fmas_f64|rcp_f64|rsq_f64|sqrt_f64|rcp_clamp_f64|rsq_clamp_f64|"
                     r"trig_preop_f64)")
_SHIFT64 = re.compile(r"^v_(lshlrev_b64|lshrrev_b64|ashrrev_i64|lshl_b64|lshr_b64|ashr_i64)")
_MAD64 = re.compile(r"^v_(mad_u64_u32|mad_i64_i32)")
_MUL32 = re.compile(r"^v_mul_(lo|hi)_[iu]32(_e\d+)?$")
_TRANS = re.compile(r"^v_(rcp|rcp_iflag|rcp_clamp|rcp_legacy|rsq|rsq_clamp|rsq_legacy|sqrt|exp|exp_legacy|log|"
                    r"log_clamp|log_legacy|sin|cos)_f(32|16)")
_DIV32 = re.compile(r"^v_div_(scale|fmas|fixup)_f32")
_LANE = re.compile(r"^v_(readfirstlane|readlane|writelane)_b32")
_SOPP_OTHER = ("s_endpgm", "s_nop", "s_barrier", "s_setprio", "s_sleep", "s_trap", "s_sethalt", "s_icache_inv",
               "s_sendmsg", "s_ttracedata", "s_decperflevel", "s_incperflevel", "s_setkill")


def _is_dp(op: str) -> bool:
    # FP64 arithmetic and conversions to or from FP64, and 64-bit compares: DPFACTOR x 4 cycles ([CLRX])
    if op.startswith("v_cmp") or op.startswith("v_cmpx"):
        return bool(re.search(r"_(f64|i64|u64)(_e\d+)?$", op))
    return "_f64" in op


#: (test of a VALU mnemonic, its issue class), the first that matches wins: the order matters (a DP
#: multiply is also DP, a lane move is no arithmetic); a VALU instruction none matches is ``valu``.
_VALU_RULES = ((_LANE.match, "valu_lane"), (_DP_MUL.match, "valu_dp_mul"), (_SHIFT64.match, "valu_shift64"),
               (_MAD64.match, "valu_mad64"), (_is_dp, "valu_dp"), (_DIV32.match, "valu_div"),
               (_TRANS.match, "valu_trans"), (_MUL32.match, "valu_mul32"),
               (lambda op: op.startswith("v_fma_f32"), "valu_fma32"))


def classify(op: str, args: str = "") -> str:
    """The issue class of one instruction (a name of :data:`cachemodel.program.ISSUE_CLASSES`).

    Branches are classed ``branch`` (``s_branch``) or ``cbranch_untaken``;
    :func:`regions` reclasses a conditional branch back to its loop header as
    ``cbranch_taken``.
    """
    if op.startswith("v_"):
        return next((cls for test, cls in _VALU_RULES if test(op)), "valu")
    if op.startswith("ds_"):
        return "lds"
    m = _VMEM.match(op)
    if m:
        return "vmem_" + m.group(2)
    if op.startswith("s_"):
        if op == "s_waitcnt":
            return "waitcnt"
        if op == "s_branch":
            return "branch"
        if op.startswith("s_cbranch"):
            return "cbranch_untaken"
        if op.startswith(("s_load_", "s_buffer_load_", "s_store_", "s_buffer_store_", "s_memtime",
                          "s_memrealtime", "s_dcache")):
            width = op.rsplit("_", 1)[-1]
            return {"dwordx8": "smem_x8", "dwordx16": "smem_x16"}.get(width, "smem")
        if op.startswith("s_setreg"):
            return "salu_setreg"
        if op in _SOPP_OTHER:
            return "sopp"
        if "saveexec" in op:
            return "salu_saveexec"
        dst = args.split(",")[0].strip() if args else ""
        if dst in ("exec", "exec_lo", "exec_hi"):
            return "salu_exec"
        return "salu"
    raise AsmError(f"unknown instruction {op!r}")


VALU_CLASSES = tuple(c for c in ISSUE_CLASSES if c.startswith("valu"))


@dataclass(frozen=True)
class MemOp:
    """What one memory instruction accesses, from its mnemonic (and the MIR, when matched)."""

    kind: str  #: LOAD, STORE or ATOMIC
    unit: str  #: VMEM, LDS or SMEM
    bytes: int  #: per lane (per wave for SMEM)
    space: str = ""  #: GLOBAL, LDS, SCRATCH, SCALAR (CONSTANT kernel arguments), from the MIR
    obj: str = ""  #: the IR object of the MIR memory operand
    offset: int = 0  #: its offset in the object


def mem_info(op: str) -> MemOp | None:
    """Kind, unit and bytes of a memory instruction; None for the others."""
    m = _VMEM.match(op)
    if m:
        kind = {"load": "LOAD", "store": "STORE", "atomic": "ATOMIC"}[m.group(2)]
        width = _WIDTH.get(m.group(3).split("_")[0], 4) if kind != "ATOMIC" else (
            8 if m.group(3).endswith("_x2") else 4)
        return MemOp(kind, "VMEM", width)
    if op.startswith("ds_"):
        body = op[3:]
        if body.startswith(("read", "write")):
            kind = "LOAD" if body.startswith("read") else "STORE"
            w = body.split("_")[-1]
            nb = _WIDTH.get(w, 4) * (2 if body.startswith(("read2", "write2")) else 1)
            return MemOp(kind, "LDS", nb)
        if body.startswith(("swizzle", "permute", "bpermute", "nop")):
            return None
        return MemOp("ATOMIC", "LDS", 8 if "_b64" in body or "_u64" in body or "_i64" in body else 4)
    if op.startswith(("s_load_", "s_buffer_load_")):
        return MemOp("LOAD", "SMEM", _WIDTH.get(op.rsplit("_", 1)[-1], 4))
    return None


def waitcnt_fields(args: str) -> dict:
    """``{'vmcnt': n, 'lgkmcnt': n, 'expcnt': n}`` of an ``s_waitcnt`` operand (absent fields omitted)."""
    return {k: int(v) for k, v in re.findall(r"(vmcnt|lgkmcnt|expcnt)\((\d+)\)", args)}


# --------------------------------------------------------------------------- register reads and writes

_REG = re.compile(r"\b(s\[(\d+):(\d+)\]|s(\d+)|vcc_lo|vcc_hi|vcc|exec_lo|exec_hi|exec|scc)\b")


def _sregs(text: str) -> set:
    """The scalar registers (and vcc, exec) named in an operand text."""
    out = set()
    for m in _REG.finditer(text):
        if m.group(2) is not None:
            out.update(f"s{i}" for i in range(int(m.group(2)), int(m.group(3)) + 1))
        elif m.group(4) is not None:
            out.add(f"s{m.group(4)}")
        else:
            name = m.group(1)
            out.add({"vcc_lo": "vcc", "vcc_hi": "vcc", "exec_lo": "exec", "exec_hi": "exec"}.get(name, name))
    return out


def _writes(op: str, args: str) -> set:
    """Scalar registers an instruction writes (SGPRs, vcc, exec; scc for SALU that set it)."""
    ops = [a.strip() for a in args.split(",")] if args else []
    out: set = set()
    if op.startswith("v_"):
        if op.startswith(("v_cmp", "v_cmpx")) and ops:
            out |= _sregs(ops[0]) if not op.endswith("_e32") else {"vcc"}
            if op.startswith("v_cmpx"):
                out.add("exec")
        elif re.match(r"^v_(add|sub|subrev|addc|subb|subbrev)_(u32|co_u32)", op) and len(ops) > 1:
            out |= _sregs(ops[1])  # the carry-out (vcc, or an SGPR pair in VOP3)
        elif _LANE.match(op) and not op.startswith("v_writelane") and ops:
            out |= _sregs(ops[0])
        elif op.startswith("v_div_scale") and len(ops) > 1:
            out |= _sregs(ops[1])
        return out
    if op.startswith("s_") and not op.startswith(("s_cbranch", "s_branch", "s_waitcnt")) and op not in _SOPP_OTHER:
        if ops:
            out |= _sregs(ops[0])
        if "saveexec" in op:
            out.add("exec")
        if not op.startswith(("s_mov", "s_cmov", "s_load", "s_buffer", "s_movk", "s_getpc", "s_setpc", "s_setreg",
                              "s_getreg", "s_memtime")):
            out.add("scc")
    return out


def _reads(op: str, args: str) -> set:
    ops = [a.strip() for a in args.split(",")] if args else []
    if op.startswith("s_cbranch"):
        cond = op[len("s_cbranch_"):]
        return {"vcc"} if cond.startswith("vcc") else {"exec"} if cond.startswith("exec") else {"scc"}
    start = 1 if (op.startswith("s_") and ops) else 0
    out: set = set()
    for a in ops[start:]:
        out |= _sregs(a)
    if op.startswith(("s_cselect", "s_cmov", "s_addc", "s_subb", "s_cbranch_scc")):
        out.add("scc")
    return out


#: CLRX's VALU instructions after which a scalar ALU instruction waits 16 cycles (unless other waves hide it).
_VALU_SALU_STALL = re.compile(r"^v_(add|sub|subrev|addc|subb|subbrev)_(u32|co_u32|i32)|^v_readfirstlane|^v_readlane")


# --------------------------------------------------------------------------- parsing


@dataclass
class Ins:
    """One instruction of the kernel, in layout order."""

    idx: int
    op: str
    args: str
    cls: str
    block: str
    mem: MemOp | None = None


@dataclass
class Kernel:
    """The kernel's instructions in layout order, its basic blocks and control-flow graph."""

    name: str
    ins: list  #: [Ins]
    blocks: list  #: block names in layout order
    block_ins: dict  #: block -> [instruction index]
    succ: dict  #: block -> [block]
    pred: dict


_LABEL = re.compile(r"^(\.LBB\d+_\d+):")
_BBCOMMENT = re.compile(r"^; %bb\.(\d+):")


def _body(asm: str, kernel: str) -> list:
    lines = asm.splitlines()
    try:
        start = next(i for i, ln in enumerate(lines) if ln.startswith(f"{kernel}:"))
    except StopIteration:
        raise AsmError(f"no kernel '{kernel}' in the compiler output") from None
    end = next((i for i in range(start + 1, len(lines))
                if lines[i].startswith(".Lfunc_end") or lines[i].startswith("; -- End function")), None)
    if end is None:
        raise AsmError(f"kernel '{kernel}' has no end in the compiler output")
    return lines[start + 1:end]


def instruction_lines(asm: str, kernel: str) -> list:
    """``(op, args)`` of every instruction of ``kernel`` in the order of the assembly."""
    out = []
    for ln in _body(asm, kernel):
        s = ln.split(";")[0].strip()
        if not s or s.startswith((".", "//")) or s.endswith(":"):
            continue
        parts = s.split(None, 1)
        out.append((parts[0], parts[1].strip() if len(parts) > 1 else ""))
    return out


def parse_kernel(asm: str, kernel: str) -> Kernel:
    """Parse ``kernel`` of clang's AMDGPU assembly into instructions, basic blocks and the CFG."""
    ins: list = []
    blocks: list = ["entry"]
    block_ins: dict = {"entry": []}
    cur = "entry"
    for ln in _body(asm, kernel):
        m = _LABEL.match(ln)
        b = _BBCOMMENT.match(ln)
        if m or b:
            name = m.group(1) if m else f"%bb.{b.group(1)}"
            if block_ins[cur] or cur != "entry":
                cur = name
                blocks.append(cur)
                block_ins[cur] = []
            else:  # the entry block's own "; %bb.0:" comment
                continue
            continue
        s = ln.split(";")[0].strip()
        if not s or s.startswith((".", "//")) or s.endswith(":"):
            continue
        parts = s.split(None, 1)
        op, args = parts[0], (parts[1].strip() if len(parts) > 1 else "")
        i = Ins(len(ins), op, args, classify(op, args), cur, mem_info(op))
        ins.append(i)
        block_ins[cur].append(i.idx)
    blocks = [b for b in blocks if block_ins[b] or b == "entry"]
    succ: dict = {b: [] for b in blocks}
    labels = {b for b in blocks if b.startswith(".LBB")}
    for bi, b in enumerate(blocks):
        last = ins[block_ins[b][-1]] if block_ins[b] else None
        nxt = blocks[bi + 1] if bi + 1 < len(blocks) else None
        if last is not None and last.op == "s_branch":
            succ[b].append(_target(last.args, labels))
        elif last is not None and last.op.startswith("s_cbranch"):
            succ[b].append(_target(last.args, labels))
            if nxt and nxt not in succ[b]:
                succ[b].append(nxt)
        elif last is not None and last.op in ("s_endpgm", "s_setpc_b64"):
            pass
        elif nxt:
            succ[b].append(nxt)
    pred: dict = {b: [] for b in blocks}
    for b in blocks:
        for t in succ[b]:
            pred[t].append(b)
    return Kernel(kernel, ins, blocks, block_ins, succ, pred)


def _target(args: str, labels: set) -> str:
    t = args.split()[0]
    if t not in labels:
        raise AsmError(f"branch to unknown label {t!r}")
    return t


# --------------------------------------------------------------------------- source anchors


def pc_lines(paths) -> dict:
    """``{(file name, line): pc name}``: the line after each ``RT_PC(NAME, ...)`` of the given sources."""
    return {(f, first): pc for pc, spans in pc_spans(paths).items() for f, first, _ in spans}


def pc_spans(paths) -> dict:
    """``{pc name: [(file name, first line, last line)]}``: each RT_PC's statement line and the rest of its block.

    The first line is the one after ``RT_PC(NAME, ...)``; the last closes the
    brace block the RT_PC stands in (a marker pc's statements: what the lanes
    that reach it go on to run). Braces are counted in code, not in comments.
    """
    out: dict = defaultdict(list)
    for path in paths:
        lines = Path(path).read_text().splitlines()
        for j, ln in enumerate(lines):
            m = re.match(r"\s*RT_PC\((\w+)\s*,", ln)
            if not m:
                continue
            depth, last = 0, len(lines)
            for k in range(j + 1, len(lines)):
                code = re.sub(r"/\*.*?\*/|//.*", "", lines[k])
                for ch in code:
                    depth += ch == "{"
                    depth -= ch == "}"
                    if depth < 0:
                        break
                if depth < 0:
                    last = k + 1
                    break
            out[m.group(1)].append((Path(path).name, j + 2, last))
    return dict(out)


_PC_CALL = re.compile(r"RT_PC\((\w+)\s*,[^;\n]*\)\s*;")


def active_pc_lines(source: Path, preprocess_args, clang: str) -> set:
    """``{(file name, line)}`` of the RT_PC lines the preprocessor keeps for one compile.

    The rendering's folder is copied with every ``RT_PC(NAME, ...);`` replaced
    by an identifier on the same line, and preprocessed with the compile's own
    arguments (``-x cl ... -DNAME=VALUE``): the identifiers that survive are the
    pcs of this configuration (an ``#if`` can leave some out).

    Raises:
        AsmError: the preprocessor fails.
    """
    source = Path(source)
    with tempfile.TemporaryDirectory(prefix="simt-pp-") as tmp:
        for f in source.parent.iterdir():
            if f.suffix in (".cl", ".h"):
                (Path(tmp) / f.name).write_text(_PC_CALL.sub(lambda m: f"RT_PC_MARK_{m.group(1)};", f.read_text()))
        r = subprocess.run([clang, *preprocess_args, "-E", source.name], cwd=tmp, capture_output=True, text=True,
                           timeout=300, check=False)
    if r.returncode:
        raise AsmError(f"preprocessing {source.name} failed:\n{r.stderr.strip()}")
    out, file, line = set(), "?", 0
    for ln in r.stdout.splitlines():
        m = re.match(r'# (\d+) "([^"]*)"', ln)
        if m:
            file, line = os.path.basename(m.group(2)), int(m.group(1))
            continue
        for _ in re.finditer(r"\bRT_PC_MARK_\w+", ln):
            out.add((file, line + 1))  # the access is on the line after the RT_PC
        line += 1
    return out


def rare_lines(paths) -> set:
    """``{(file name, line)}`` inside the braces of each block whose opening line carries ``RT_RARE``."""
    out = set()
    for path in paths:
        lines = Path(path).read_text().splitlines()
        for j, ln in enumerate(lines):
            if "RT_RARE" not in ln or "{" not in ln or ln.lstrip().startswith(("*", "/*", "//")):
                continue
            depth = 0
            for k in range(j, len(lines)):
                code = lines[k].split("//")[0]
                depth += code.count("{") - code.count("}")
                if k > j:
                    out.add((Path(path).name, k + 1))
                if depth <= 0 and k > j:
                    break
    return out


def llvm_tools(clang: str | None = None) -> tuple:
    """``(llvm-objdump, llvm-symbolizer)`` executables: unversioned, or of clang's major version.

    Raises:
        AsmError: either is missing (Debian: apt-get install llvm).
    """
    major = None
    exe = clang or shutil.which("clang")
    if exe:
        out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60, check=False).stdout
        m = re.search(r"version (\d+)", out)
        major = m.group(1) if m else None
    found = []
    for tool in ("llvm-objdump", "llvm-symbolizer"):
        path = shutil.which(tool) or (shutil.which(f"{tool}-{major}") if major else None)
        if path is None:
            raise AsmError(f"{tool} not found: the compiled regions need LLVM's tools (apt-get install llvm)")
        found.append(path)
    return tuple(found)


def inline_chains(asm_g: str, kernel: str, clang: str, mcpu: str = "fiji") -> list:
    """Per instruction of ``kernel`` in a ``-g`` build: its inline chain ``[(file, line), ...]``, innermost first."""
    objdump, symbolizer = llvm_tools(clang)
    with tempfile.TemporaryDirectory(prefix="simt-gcn-") as tmp:
        s, o = Path(tmp) / "k.s", Path(tmp) / "k.o"
        s.write_text(asm_g, encoding="latin-1")
        r = subprocess.run([clang, "-target", "amdgcn-amd-amdhsa", f"-mcpu={mcpu}", "-c", str(s), "-o", str(o)],
                           capture_output=True, text=True, timeout=300, check=False)
        if r.returncode:
            raise AsmError(f"assembling the -g build failed:\n{r.stderr.strip()}")
        dis = subprocess.run([objdump, "-d", f"--disassemble-symbols={kernel}", str(o)], capture_output=True,
                             text=True, timeout=300, check=False)
        if dis.returncode:
            raise AsmError(f"llvm-objdump failed: {dis.stderr.strip()}")
        addrs = [int(m.group(1), 16) for m in re.finditer(r"//\s*([0-9A-Fa-f]+):", dis.stdout)]
        sym = subprocess.run([symbolizer, f"--obj={o}", "--inlining", "--functions=linkage"],
                             input="\n".join(hex(a) for a in addrs) + "\n", capture_output=True, text=True,
                             timeout=300, check=False)
        if sym.returncode:
            raise AsmError(f"llvm-symbolizer failed: {sym.stderr.strip()}")
    chains = []
    for block in sym.stdout.strip("\n").split("\n\n"):
        ls = block.splitlines()
        frames = []
        for loc in ls[1::2]:
            m = re.match(r"(.*):(\d+):(\d+)$", loc)
            frames.append((os.path.basename(m.group(1)), int(m.group(2))) if m else ("?", 0))
        chains.append(frames)
    n = len(instruction_lines(asm_g, kernel))
    if len(chains) != n:
        raise AsmError(f"the -g object has {len(chains)} instructions but its assembly {n}")
    return chains


def align(plain: list, debug: list) -> dict:
    """Map instruction indices of the measured build to those of the ``-g`` build.

    ``-g`` has been seen to reorder a few instructions (a pair of loads moved
    by two places) and to change a few scalar ones, never to change the
    sequence of memory instructions: the k-th memory instruction of one build
    is the k-th of the other. The other instructions are aligned on their text,
    then on their mnemonics; one ``-g`` moved is left without a counterpart.

    Raises:
        AsmError: the two builds' memory instructions differ.
    """
    mem_a = [i for i, (op, _) in enumerate(plain) if mem_info(op)]
    mem_b = [i for i, (op, _) in enumerate(debug) if mem_info(op)]
    if [plain[i][0] for i in mem_a] != [debug[i][0] for i in mem_b]:
        raise AsmError("the -g build's memory instructions differ from the measured build's; its anchors cannot be "
                       "moved to the measured kernel")
    out = dict(zip(mem_a, mem_b))
    taken = set(out.values())
    for key in (lambda x: x, lambda x: x[0]):
        sm = difflib.SequenceMatcher(None, [key(x) for x in plain], [key(x) for x in debug], autojunk=False)
        for blk in sm.get_matching_blocks():
            for k in range(blk.size):
                a, b = blk.a + k, blk.b + k
                if a not in out and b not in taken:
                    out[a] = b
                    taken.add(b)
    return out


def anchors(kernel: Kernel, chains_plain: dict, access_lines: dict, marker_spans: dict | None = None) -> tuple:
    """``{instruction index: pc name}`` of the anchors, and the pc of every memory instruction.

    ``chains_plain`` maps an instruction index of the measured build to its
    inline chain (from the aligned ``-g`` build). A memory instruction belongs
    to the pc of the first frame of its chain (innermost first) on an RT_PC
    line; consecutive memory instructions of one pc in one basic block form a
    group anchored at the first. A pc none of whose lines holds a memory
    instruction (a marker) is anchored at the instruction of its statement
    (the line after its RT_PC, ``marker_spans``) whose basic block dominates
    those of the others; when that statement compiles to nothing (``int kept =
    0;``, a struct copy), at the dominating instruction of the lines up to
    the brace that closes the marker's block, leaving out basic blocks that
    hold another pc's access (code hoisted or speculated there is issued with
    that pc's lanes). A marker none of whose lines compiles to an instruction
    has no anchor, and its code stays in the region around it.

    Returns:
        ``(anchors, mem_pc)``: anchor index -> pc; memory instruction index -> pc (or None).
    """
    mem_pc: dict = {}
    for i in kernel.ins:
        if i.mem is None or i.mem.unit == "SMEM" and _kernarg(i):
            continue
        chain = chains_plain.get(i.idx, [])
        mem_pc[i.idx] = next((access_lines[f] for f in chain if f in access_lines), None)
    # an access through LDS and global memory both (a ray list split between them, rt_list_load) is two
    # pcs of the program: NAME_L for its LDS instructions, NAME_G for its vector memory ones
    units: dict = defaultdict(set)
    for idx, pc in mem_pc.items():
        if pc is not None:
            units[pc].add(kernel.ins[idx].mem.unit)
    for idx, pc in list(mem_pc.items()):
        if pc is not None and {"LDS", "VMEM"} <= units[pc]:
            mem_pc[idx] = pc + ("_L" if kernel.ins[idx].mem.unit == "LDS" else "_G")
    out: dict = {}
    for b in kernel.blocks:
        prev = None
        for idx in kernel.block_ins[b]:
            if idx not in mem_pc:
                continue
            pc = mem_pc[idx]
            if pc is not None and pc != prev:
                out[idx] = pc
            prev = pc
    with_memory = {pc for pc in mem_pc.values() if pc is not None} | {pc for pc in units if units[pc]}
    accessed_blocks = {kernel.ins[idx].block for idx in out}
    for pc, spans in (marker_spans or {}).items():
        if pc in with_memory:
            continue
        cands = [i.idx for i in kernel.ins
                 if any((f, line) == (sf, a) for f, line in chains_plain.get(i.idx, []) for sf, a, _ in spans)]
        if not cands:
            # the statement compiles to nothing (a declaration, a register copy): the marker's block, the
            # lines up to its closing brace, less code the compiler moved into a block with another pc's
            # access (speculated above the branch, so issued with that pc's lanes)
            cands = [i.idx for i in kernel.ins if i.block not in accessed_blocks
                     and any(f == sf and a <= line <= z for f, line in chains_plain.get(i.idx, [])
                             for sf, a, z in spans)]
        if not cands:
            continue
        blocks = {kernel.ins[c].block for c in cands}
        idom = _block_idom(kernel)
        top = next((c for c in cands if all(_dominates(kernel.ins[c].block, b, idom) for b in blocks)), cands[0])
        if top not in out:
            out[top] = pc
    return out, mem_pc


def _kernarg(i: Ins) -> bool:
    # s_load of the kernel arguments (s[4:5] on entry): the dispatch's, not a traced access
    return i.op.startswith("s_load") and bool(re.search(r",\s*s\[4:5\],", i.args))


# --------------------------------------------------------------------------- machine IR


_ADDRSPACE = {1: "GLOBAL", 3: "LDS", 4: "SCALAR", 5: "SCRATCH", 0: "FLAT"}


def mir_memory(stderr: str) -> list:
    """Memory instructions of the final MIR (``-print-after=si-insert-waitcnts``) in layout order.

    Returns:
        ``[(mnemonic, space, bytes, object, offset)]``; space from the memory
        operand's address space (1 GLOBAL, 3 LDS, 4 SCALAR: constant, 5 SCRATCH).
    """
    out = []
    for ln in stderr.splitlines():
        m = re.search(r"\b((?:FLAT|BUFFER|GLOBAL|SCRATCH|DS|S_LOAD|S_BUFFER_LOAD)_\w+)\b[^:]*::\s*\((.*)\)\s*$", ln)
        if not m:
            continue
        op, memo = m.group(1), m.group(2)
        first = memo.split("), (")[0]
        sz = re.search(r"\(s(\d+)\)", first)
        asp = re.search(r"addrspace (\d+)", first)
        obj = re.search(r"(?:from|into|on) (%ir[.\w-]+|%stack\.\d+|%fixed-stack[.\w]+|custom \"[^\"]+\"|"
                        r"unknown-address|`[^`]*`)(?: \+ (\d+))?", first)
        out.append((op.lower(), _ADDRSPACE.get(int(asp.group(1)) if asp else 0, "FLAT"),
                    int(sz.group(1)) // 8 if sz else 0, obj.group(1) if obj else "", int(obj.group(2) or 0)
                    if obj else 0))
    return out


# --------------------------------------------------------------------------- graph algorithms


def _dominators(nodes: list, pred: dict, entry: str) -> dict:
    """Immediate dominators (Cooper, Harvey and Kennedy's iterative algorithm) over ``nodes`` in layout order."""
    order = _rpo(nodes, {n: [t for t in nodes if n in pred[t]] for n in nodes}, entry)
    index = {n: k for k, n in enumerate(order)}
    idom = {entry: entry}
    changed = True
    while changed:
        changed = False
        for n in order[1:]:
            ps = [p for p in pred[n] if p in idom]
            if not ps:
                continue
            new = ps[0]
            for p in ps[1:]:
                new = _intersect(p, new, idom, index)
            if idom.get(n) != new:
                idom[n] = new
                changed = True
    return idom


def _intersect(a, b, idom, index):
    while a != b:
        while index[a] > index[b]:
            a = idom[a]
        while index[b] > index[a]:
            b = idom[b]
    return a


def _rpo(nodes, succ, entry):
    seen, out = set(), []
    stack = [(entry, iter(succ[entry]))]
    seen.add(entry)
    while stack:
        n, it = stack[-1]
        for t in it:
            if t not in seen:
                seen.add(t)
                stack.append((t, iter(succ[t])))
                break
        else:
            stack.pop()
            out.append(n)
    return out[::-1]


def _block_idom(kernel: Kernel) -> dict:
    return _dominators(kernel.blocks, kernel.pred, kernel.blocks[0])


def _dominates(a, b, idom) -> bool:
    while True:
        if a == b:
            return True
        if idom.get(b, b) == b:
            return False
        b = idom[b]


# --------------------------------------------------------------------------- regions


@dataclass
class Region:
    """The compiled instructions a wave issues with one traced pc (see the module docstring)."""

    name: str
    copies: int = 0  #: how many times the compiler emitted the pc's access (or anchor)
    issue: Counter = field(default_factory=Counter)  #: main instructions before the first wait for its data
    use: Counter = field(default_factory=Counter)  #: main instructions from that wait on
    cond: Counter = field(default_factory=Counter)  #: conditional arms without a pc (charged on every issue)
    rare: Counter = field(default_factory=Counter)  #: RT_RARE arms (charged nothing)
    memory: list = field(default_factory=list)  #: [(instruction index, MemOp, conditional)] of its memory
    waits: list = field(default_factory=list)  #: its s_waitcnt operands in issue order (main path)
    round_trips: int = 0  #: its loads' serialised round trips (summed over copies)
    from_loops: list = field(default_factory=list)  #: loop code charged here ("head", "back edge", "after")
    subs: list = field(default_factory=list)  #: its sub-blocks: (name, kind, [instruction index]), layout order

    def row(self, kernel: Kernel | None = None, mir_of: dict | None = None) -> dict:
        """The region as a table row: counts summed over copies (``Cost.from_region`` makes the charge).

        ``memory`` lists its memory instructions as ``"mnemonic SPACE bytes object+offset"`` (``cond`` marks
        one in a conditional arm) when the kernel and the MIR (instruction index -> MemOp) are given.
        """
        def counts(c):
            return {k: float(c[k]) for k in ISSUE_CLASSES if c.get(k)}
        out = {"copies": self.copies, "issue": counts(self.issue), "use": counts(self.use),
               "cond": counts(self.cond), "rare": counts(self.rare), "round_trips": float(self.round_trips),
               "vmem": float(sum(1 for _, m, cond in self.memory if m.unit == "VMEM" and not cond)),
               "waits": list(self.waits), "loop_code": list(self.from_loops)}
        if kernel is not None:
            mem = []
            for idx, m, cond in self.memory:
                mm = (mir_of or {}).get(idx, m)
                mem.append(f"{kernel.ins[idx].op} {mm.space or mm.unit} {mm.bytes}"
                           + (f" {mm.obj}+{mm.offset}" if mm.obj else "") + (" cond" if cond else ""))
            out["memory"] = mem
        return out


def regions(kernel: Kernel, anchor_of: dict, rare: set | None = None, debug_lines: dict | None = None) -> dict:
    """Cut the kernel into regions: ``{name: Region}`` with ``ENTRY`` and ``END`` beside the pcs.

    Args:
        kernel: the parsed measured kernel.
        anchor_of: instruction index -> pc name (:func:`anchors`).
        rare: ``(file, line)`` pairs of RT_RARE arms (:func:`rare_lines`).
        debug_lines: instruction index -> its innermost ``(file, line)`` (for ``rare``).
    """
    rare = rare or set()
    debug_lines = debug_lines or {}
    # sub-blocks: basic blocks split before each anchor
    subs: list = []  # (name, block, [idx], anchor pc or None)
    first_sub, last_sub = {}, {}
    for b in kernel.blocks:
        cur: list = []
        pc = None
        k = 0
        for idx in kernel.block_ins[b]:
            if idx in anchor_of:
                if cur or pc is not None:
                    subs.append((f"{b}.{k}", b, cur, pc))
                    k += 1
                cur, pc = [], anchor_of[idx]
            cur.append(idx)
        subs.append((f"{b}.{k}", b, cur, pc))
    names = [s[0] for s in subs]
    info = {s[0]: s for s in subs}
    for s in subs:
        first_sub.setdefault(s[1], s[0])
        last_sub[s[1]] = s[0]
    succ = {n: [] for n in names}
    for j, (n, b, _, _) in enumerate(subs):
        if last_sub[b] != n:
            succ[n].append(names[j + 1])
        else:
            succ[n] = [first_sub[t] for t in kernel.succ[b]]
    pred = {n: [] for n in names}
    for n in names:
        for t in succ[n]:
            pred[t].append(n)
    entry = names[0]
    idom = _dominators(names, pred, entry)
    reachable = set(idom)
    # natural loops
    members: dict = defaultdict(set)
    back_edges = set()
    for n in names:
        if n not in reachable:
            continue
        for t in succ[n]:
            if _dominates(t, n, idom):
                back_edges.add((n, t))
                body, stack = {t, n}, [n]
                while stack:
                    x = stack.pop()
                    for p in pred[x]:
                        if p not in body and p in reachable:
                            body.add(p)
                            stack.append(p)
                members[t] |= body
    loops_of = {n: {h for h in members if n in members[h]} for n in names}

    def innermost(ls):
        return min(ls, key=lambda h: len(members[h])) if ls else None

    parent = {h: innermost(loops_of[h] - {h}) for h in members}
    # each loop's head pc: its first anchor at the loop's own depth (the one dominating the others, else
    # the first in layout order). A wave runs the loop's header and back edge once an iteration and, in
    # every iteration but a last one in which no lane continues, the body's first anchor once.
    head_pc = {}
    for h in members:
        own = [n for n in names if n in members[h] and info[n][3] and innermost(loops_of[n]) == h]
        if own:
            top = next((a for a in own if all(_dominates(a, b, idom) for b in own)), own[0])
            head_pc[h] = info[top][3]
    # region of each sub-block by the dominator walk
    region_of: dict = {}
    kind_of: dict = {}
    anchor_sub: dict = {}
    for n in names:
        if n not in reachable:
            continue
        x, region, kind = n, "ENTRY", "main"
        while True:
            if info[x][3]:
                region, anchor_sub[n] = info[x][3], x
                kind = "anchor" if x == n else "main"
                break
            hs = [h for h in members if h == x and n in members[h]]
            if hs:
                region, kind = _loop_region(hs[0], head_pc, parent), "head"
                break
            up = idom[x]
            if up == x:
                break
            if loops_of[up] - loops_of[n]:
                # stepping out of a loop that does not contain n: n comes after that loop, and the
                # wave issues it once an iteration of the loop around n (once a wave outside all)
                inner = innermost(loops_of[n])
                region, kind = (_loop_region(inner, head_pc, parent) if inner is not None else "END"), "after"
                break
            x = up
        region_of[n], kind_of[n] = region, kind
    # the part of a basic block before its anchor is issued with the anchor's lanes
    for j, n in enumerate(names):
        if n in region_of and not info[n][3] and last_sub[info[n][1]] != n:
            nxt = names[j + 1]
            if info[nxt][3]:
                region_of[n], kind_of[n] = info[nxt][3], "pre"
                anchor_sub[n] = nxt
    # back-edge blocks without an anchor: loop control, once an iteration, the loop's head pc
    for n, h in back_edges:
        if not info[n][3] and kind_of.get(n) not in ("pre",):
            region_of[n], kind_of[n] = _loop_region(h, head_pc, parent), "back edge"
    # main or cond: does every path from the anchor through one iteration pass the sub-block?
    for n in names:
        if kind_of.get(n) != "main" or n not in anchor_sub:
            continue
        a = anchor_sub[n]
        loop = innermost(loops_of[a])
        scope = members[loop] if loop else set(names)
        if not _post_dominates_within(n, a, succ, scope, back_edges):
            kind_of[n] = "cond"
    # copies: a pc anchored more than once
    copies = Counter(info[n][3] for n in names if info[n][3] and n in reachable)
    out: dict = {}

    def reg(name):
        if name not in out:
            out[name] = Region(name)
        return out[name]

    for pc, c in copies.items():
        reg(pc).copies = c
    reg("ENTRY").copies = 1
    reg("END").copies = 1
    stall_of = _stalls(kernel, [info[n][2] for n in names])
    # instructions in layout order into their region's parts
    waiting: dict = defaultdict(int)  # region -> its loads issued and not yet waited for (current copy)
    seen_wait: dict = defaultdict(bool)
    for n in names:
        if n not in region_of:
            continue
        r = reg(region_of[n])
        kind = kind_of[n]
        r.subs.append((n, "rare" if kind == "cond" and _mostly_rare(info[n][2], debug_lines, rare, kernel) else kind,
                       list(info[n][2])))
        if kind in ("head", "back edge", "after") and kind not in r.from_loops:
            r.from_loops.append(kind)
        if kind == "anchor":
            waiting[r.name] = 0
            seen_wait[r.name] = False
        is_rare = kind == "cond" and _mostly_rare(info[n][2], debug_lines, rare, kernel)
        for idx in info[n][2]:
            i = kernel.ins[idx]
            cls = i.cls
            if cls == "cbranch_untaken" and any((n, t) in back_edges for t in succ[n]) and idx == info[n][2][-1]:
                cls = "cbranch_taken"
            target = r.rare if is_rare else r.cond if kind == "cond" else None
            stall = stall_of.get(idx)
            if target is not None:
                target[cls] += 1
                if stall:
                    target[stall] += 1
                continue
            # main path: issue part until the first wait for this pc's own loads, then use part
            if i.cls == "waitcnt" and waiting[r.name]:
                f = waitcnt_fields(i.args)
                need = f.get("vmcnt", 99) < waiting[r.name] or f.get("lgkmcnt", 99) < waiting[r.name]
                if need:
                    seen_wait[r.name] = True
                    waiting[r.name] = min(f.get("vmcnt", 99), f.get("lgkmcnt", 99), waiting[r.name])
            if i.cls == "waitcnt":
                r.waits.append(i.args)
            part = r.use if seen_wait[r.name] else r.issue
            part[cls] += 1
            if stall:
                part[stall] += 1
            if i.mem is not None and i.mem.kind in ("LOAD", "ATOMIC") and not _kernarg(i):
                waiting[r.name] += 1
    # memory instructions by region (the caller attaches the MIR's address spaces)
    for n in names:
        if n not in region_of:
            continue
        for idx in info[n][2]:
            i = kernel.ins[idx]
            if i.mem is not None and not _kernarg(i):
                reg(region_of[n]).memory.append((idx, i.mem, kind_of[n] == "cond"))
    _count_round_trips(out, kernel, region_of, kind_of, names, info)
    return out


def _loop_region(h, head_pc, parent) -> str:
    """The region charged with loop ``h``'s own code: its head pc, else the next loop out's, else END."""
    x = h
    while x is not None:
        if x in head_pc:
            return head_pc[x]
        x = parent.get(x)
    return "END"


def _post_dominates_within(n, a, succ, scope, back_edges) -> bool:
    """Whether every path from ``a`` through one iteration of the loop ``scope`` (back edges removed) passes ``n``."""
    stack, seen = [a], {a}
    while stack:
        x = stack.pop()
        if x == n:
            continue
        nxt = [t for t in succ[x] if (x, t) not in back_edges and t in scope]
        if not nxt:
            return False  # a path ends (back edge or loop exit) without passing n
        for t in nxt:
            if t not in seen:
                seen.add(t)
                stack.append(t)
    return True


def _mostly_rare(idxs, debug_lines, rare, kernel) -> bool:
    if not rare:
        return False
    valu = [i for i in idxs if kernel.ins[i].cls.startswith("valu")]
    pool = valu or list(idxs)
    hits = sum(1 for i in pool if debug_lines.get(i) in rare)
    return bool(pool) and 2 * hits >= len(pool)


def _count_round_trips(out, kernel, region_of, kind_of, names, info) -> None:
    """Per region: its loads issued after a wait for an earlier load of the same region count a round trip each."""
    for name, r in out.items():
        subs = [n for n in names if region_of.get(n) == name and kind_of[n] != "cond"]
        trips = 0
        pending = 0
        for n in subs:
            if kind_of[n] == "anchor":
                trips += 1 if any(kernel.ins[i].mem and kernel.ins[i].mem.kind in ("LOAD", "ATOMIC")
                                  for i in info[n][2]) else 0
                pending = 0
            for idx in info[n][2]:
                i = kernel.ins[idx]
                if i.mem is not None and i.mem.kind in ("LOAD", "ATOMIC") and not _kernarg(i):
                    if pending < 0:
                        trips += 1  # issued after waiting for an earlier load of this pc
                        pending = 0
                    pending += 1
                elif i.cls == "waitcnt" and pending > 0:
                    f = waitcnt_fields(i.args)
                    if min(f.get("vmcnt", 99), f.get("lgkmcnt", 99)) < pending:
                        pending = -1  # the next load of this pc waits for this one's data
        r.round_trips = trips


def _stalls(kernel, sequences) -> dict:
    """Instruction index -> the dependency stall before it, if any ([CLRX] "Instruction scheduling").

    ``stall_valu_salu``: a scalar ALU instruction within four instructions
    after an integer ``v_add``/``v_sub``, ``v_readfirstlane`` or ``v_readlane``
    that writes a scalar register it reads (CLRX: a 16-cycle delay).
    ``stall_branch``: a conditional branch on VCCZ/EXECZ right after an
    instruction that writes VCC or EXEC, or on SCC right after one that writes
    SCC, EXEC or VCC (CLRX: 4 cycles). Both are hidden when a SIMD holds more
    than one wave (the simulation applies them only then). ``sequences`` are
    straight-line instruction runs (sub-blocks).
    """
    out = {}
    for idxs in sequences:
        for j, idx in enumerate(idxs):
            i = kernel.ins[idx]
            if i.op.startswith("s_cbranch") and j > 0:
                prev = kernel.ins[idxs[j - 1]]
                cond = i.op[len("s_cbranch_"):]
                w = _writes(prev.op, prev.args)
                if (cond.startswith(("vcc", "exec")) and w & {"vcc", "exec"}) or \
                        (cond.startswith("scc") and w & {"scc", "exec", "vcc"}):
                    out[idx] = "stall_branch"
            elif i.cls in ("salu", "salu_exec", "salu_saveexec", "salu_setreg"):
                reads = _reads(i.op, i.args)
                for k in range(max(0, j - 4), j):
                    p = kernel.ins[idxs[k]]
                    if _VALU_SALU_STALL.match(p.op) and _writes(p.op, p.args) & reads:
                        out[idx] = "stall_valu_salu"
                        break
    return out


# --------------------------------------------------------------------------- the whole pipeline


@dataclass
class CompiledKernel:
    """A rendering's measured kernel, its anchors and regions."""

    kernel: Kernel
    anchors: dict
    mem_pc: dict
    regions: dict
    mir: list

    def mir_of(self) -> dict:
        """Instruction index -> its MemOp with the MIR's address space, size, object and offset."""
        mem_ins = [i for i in self.kernel.ins if i.mem is not None]
        return {i.idx: MemOp(i.mem.kind, i.mem.unit, i.mem.bytes, space, obj, off)
                for i, (_, space, _, obj, off) in zip(mem_ins, self.mir)}

    def memory_of(self, region: str) -> list:
        """``[(Ins, MemOp with MIR space, conditional)]`` of a region's memory instructions."""
        mir = self.mir_of()
        return [(self.kernel.ins[idx], mir.get(idx, m), cond) for idx, m, cond in self.regions[region].memory]

    def rows(self) -> dict:
        """Every region as a table row (:meth:`Region.row`), pcs in layout order, then ENTRY and END."""
        mir = self.mir_of()
        order = [n for n in self.regions if n not in ("ENTRY", "END")] + ["ENTRY", "END"]
        return {n: self.regions[n].row(self.kernel, mir) for n in order if n in self.regions}


def compile_regions(asm: str, asm_g: str, mir_stderr: str, sources, clang: str, kernel: str = "traverse",
                    active: set | None = None):
    """Regions of ``kernel`` of the measured build ``asm`` with anchors from the ``-g`` build ``asm_g``.

    Args:
        asm: the measured build's assembly.
        asm_g: the same compile with ``-g``.
        mir_stderr: the measured compile's ``-print-after=si-insert-waitcnts`` output.
        sources: the rendering's source files (RT_PC and RT_RARE lines).
        clang: the clang executable (to assemble the ``-g`` build).
        active: the RT_PC access lines of this configuration (:func:`active_pc_lines`); default: all.

    Raises:
        AsmError: a step fails, the builds' memory instructions differ, or the MIR's do not match the assembly.
    """
    k = parse_kernel(asm, kernel)
    chains_g = inline_chains(asm_g, kernel, clang)
    plain_lines = [(i.op, i.args) for i in k.ins]
    mapping = align(plain_lines, instruction_lines(asm_g, kernel))
    chains = {a: chains_g[b] for a, b in mapping.items()}
    spans = {pc: [sp for sp in v if active is None or (sp[0], sp[1]) in active] for pc, v in pc_spans(sources).items()}
    spans = {pc: v for pc, v in spans.items() if v}
    lines = {(f, a): pc for pc, v in spans.items() for f, a, _ in v}
    anchor_of, mem_pc = anchors(k, chains, lines, spans)
    debug_lines = {a: c[0] for a, c in chains.items() if c}
    regs = regions(k, anchor_of, rare_lines(sources), debug_lines)
    mir = mir_memory(mir_stderr)
    mem_ins = [i for i in k.ins if i.mem is not None]
    if len(mir) != len(mem_ins):
        raise AsmError(f"the MIR has {len(mir)} memory instructions, the assembly {len(mem_ins)}")
    for i, mo in zip(mem_ins, mir):
        if not mo[0].startswith(i.op.split("_")[0]) or i.op.split("_")[1] not in mo[0]:
            raise AsmError(f"MIR and assembly disagree at {i.op} / {mo[0]}")
    return CompiledKernel(k, anchor_of, mem_pc, regs, mir)


def dump(ck: CompiledKernel, names=None) -> str:
    """The kernel's sub-blocks in layout order with their region and kind (to read how a region was cut)."""
    k = ck.kernel
    subs = sorted(((sub, r.name) for r in ck.regions.values() for sub in r.subs if sub[2]),
                  key=lambda x: x[0][2][0])
    out = []
    for (n, kind, idxs), region in subs:
        if names and region not in names:
            continue
        anchor = ck.anchors.get(idxs[0])
        out.append(f"-- {n} [{region} {kind}]" + (f" anchor {anchor}" if anchor else ""))
        out += [f"     {k.ins[i].op} {k.ins[i].args}" for i in idxs]
    return "\n".join(out)
