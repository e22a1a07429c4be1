"""Kernel resources measured by a real GCN3 compiler.

Each traversal variant has an OpenCL C rendering in ``kernels/opencl/`` (a
resource model of its Warp kernel, not a second ray tracer: see each file's
header for where it must follow the Warp kernel). LLVM's AMDGPU backend
compiles it for Fiji (gfx803, the Fury X), with exactly

    clang -x cl -cl-std=CL1.2 -target amdgcn-amd-amdhsa -mcpu=fiji -nogpulib -O3 [-DNAME=VALUE ...] -S SOURCE -o OUT.s

and reports in the assembly's "Kernel info" comments and in its HSA metadata
the kernel's VGPRs, SGPRs, static LDS, scratch per work-item and occupancy.
Both are parsed and must agree.

VALU work of the tests (the program's ``valu_ops`` of FETCH_NODE and
FETCH_TRI) is measured with probe kernels (``kernels/opencl/probes.cl``): each
holds one call of a test of ``rt_common.h``, the header the variant kernels
use, whose inputs come out of an inline-asm marker and whose results go into a
second one, so nothing can be scheduled across them and nothing else exists to
interleave; the ``v_*`` instructions between the markers are counted, and any
``v_*`` instruction outside them is an error. Every block between the markers
counts (a wave issues every block one of its lanes enters), except the
triangle test's double-precision re-evaluation of exactly-zero edge functions:
it is measured apart (the probe compiled with and without it) because a wave
enters it only when one of its lanes hits an edge exactly.

Each rendering's compiled instruction stream is also cut into one region per
traced pc (:mod:`kernels.gcn`: anchors from a ``-g`` build's line tables,
address spaces from the final machine IR), and the table keeps each region's
instruction counts by class, its ``s_waitcnt`` operands and its round trips:
the costs the event simulation issues with each traced instruction
(:meth:`cachemodel.program.Program.with_costs`). A rendering with no
``RT_PC`` anchor gets no regions (its programs keep their declared VALU work).

The numbers are checked in (``kernels/resources.toml``, with the clang version,
the command, the date and a SHA-256 of each rendering's sources); ``simt-raycast resources --write`` regenerates the
table from the variant registry (each :class:`simt_raycast.variants.Variant`
names its rendering as a :class:`KernelSpec`), ``simt-raycast resources``
prints it and ``--check`` compares it with a fresh compile. Programs read it
through :func:`get`. This module knows no variant: it compiles the specs it
is given.
"""

from __future__ import annotations

import datetime
import hashlib
import re
import shutil
import subprocess
import tempfile
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from cachemodel.tomlio import Inline, dumps

from . import gcn

__all__ = [
    "CLANG_ARGS",
    "KernelResources",
    "KernelSpec",
    "ResourceError",
    "TABLE_PATH",
    "clang_version",
    "compile_kernel",
    "count_probe_valu",
    "get",
    "load_table",
    "measure",
    "measure_all",
]

OPENCL_DIR = Path(__file__).resolve().parent / "opencl"
TABLE_PATH = Path(__file__).resolve().parent / "resources.toml"

#: The compiler flags of the measurement (issue 8): OpenCL C 1.2 for Fiji, no device library.
CLANG_ARGS = ("-x", "cl", "-cl-std=CL1.2", "-target", "amdgcn-amd-amdhsa", "-mcpu=fiji", "-nogpulib", "-O3")

#: Defaults of the OpenCL renderings, those of the Warp side (rt_common.h).
DEFAULT_PARAMETERS = {
    "RT_STACK_ENTRIES": 64,
    "RT_STACK_ENTRY_BYTES": 4,
    "RT_LDS_INTERLEAVED": 1,
    "RT_WG_SIZE": 64,
    "RT_PACKET_RAYS": 64,
    "RT_TASK_STACK": 64,
}

KERNEL_NAME = "traverse"
PROBE_KERNEL = "probe"
WAVE_LANES = 64  # [GCN] 64 work-items per wavefront


class ResourceError(ValueError):
    """A missing compiler, a failed compile, unparsable output or a bad table."""


@dataclass(frozen=True)
class KernelSpec:
    """How one variant's rendering is compiled."""

    source: str  #: file in kernels/opencl/
    defines: tuple[tuple[str, int], ...]  #: preprocessor definitions beyond DEFAULT_PARAMETERS
    box_probe: str  #: probe whose count is the variant's box-test VALU work ("box2", "box2_inline" or "box")


#: Probe name -> definitions of probes.cl.
PROBES: dict[str, tuple[tuple[str, int], ...]] = {
    "box2": (("RT_PROBE", 1),),
    "box": (("RT_PROBE", 2),),
    "box2_inline": (("RT_PROBE", 5),),
    "tri": (("RT_PROBE", 3), ("RT_TRI_EXACT_FALLBACK", 0)),
    "tri_with_fallback": (("RT_PROBE", 3), ("RT_TRI_EXACT_FALLBACK", 1)),
    "box4": (("RT_PROBE", 4),),
}


@dataclass(frozen=True)
class KernelResources:
    """What the compiler reports for one variant's kernel (defaults of DEFAULT_PARAMETERS)."""

    variant: str  #: project name of the variant
    vgprs_per_lane: int  #: VGPRs one work-item uses (NumVgprs)
    sgprs_per_wave: int  #: SGPRs one wave uses, VCC and flat-scratch included (NumSgprs)
    lds_bytes_per_workgroup: int  #: static LDS one workgroup allocates (group segment)
    scratch_bytes_per_lane: int  #: private (scratch) memory one work-item uses (ScratchSize)
    workgroup_lanes: int  #: work-items per workgroup (reqd_work_group_size)
    occupancy_waves_per_simd: int  #: waves per SIMD as LLVM estimates them (its "Occupancy"; see README)
    box_test_valu_ops: int  #: VALU instructions a wave issues for the box test after a node fetch
    tri_test_valu_ops: int  #: VALU instructions a wave issues for one triangle test (common path)
    tri_fallback_valu_ops: int  #: extra VALU instructions when a lane's edge function is exactly zero
    vgpr_spills: int  #: VGPRs spilled to scratch (0: nothing spilled)
    sgpr_spills: int  #: SGPRs spilled (0: nothing spilled)
    code_bytes: int  #: size of the kernel's machine code
    #: the compiled regions by pc name (and ENTRY, END): rows of :meth:`kernels.gcn.Region.row`; {} if none
    regions: dict = field(default_factory=dict, hash=False)
    #: where the numbers come from: the compiler and version, the rendering, its sources' SHA-256
    provenance: str = ""

    @property
    def waves_per_workgroup(self) -> int:
        """Waves in one workgroup (workgroup_lanes / 64)."""
        return -(-self.workgroup_lanes // WAVE_LANES)


_INT_FIELDS = tuple(f.name for f in fields(KernelResources) if f.name not in ("variant", "regions", "provenance"))


# --------------------------------------------------------------------------- compiling


def _clang(clang: str | None) -> str:
    exe = clang or shutil.which("clang")
    if not exe or not shutil.which(exe):
        raise ResourceError("clang not found: install Debian's clang (apt-get install clang) or pass its path")
    return exe


def clang_version(clang: str | None = None) -> str:
    """First line of ``clang --version`` (e.g. 'Debian clang version 14.0.6').

    Raises:
        ResourceError: if clang is not installed.
    """
    exe = _clang(clang)
    out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60, check=False)
    if out.returncode != 0 or not out.stdout.strip():
        raise ResourceError(f"'{exe} --version' failed: {out.stderr.strip()}")
    return out.stdout.splitlines()[0].strip()


def command_line(source: str, defines) -> list[str]:
    """The clang arguments (after the executable) compiling ``source`` with ``defines`` to OUT.s."""
    return [*CLANG_ARGS, *(f"-D{k}={v}" for k, v in defines), "-S", source, "-o", "OUT.s"]


def _merged(defines) -> list[tuple[str, int]]:
    given = dict(defines)
    return [(k, v) for k, v in DEFAULT_PARAMETERS.items() if k not in given] + list(given.items())


def compile_kernel(source: str, defines=(), clang: str | None = None, extra=()) -> str:
    """Compile one file of kernels/opencl/ for Fiji and return the assembly text.

    Args:
        source: file name in kernels/opencl/.
        defines: (name, value) pairs; DEFAULT_PARAMETERS apply where not given.
        clang: the clang executable (default: ``clang`` on PATH).
        extra: more clang arguments (``-g`` for the regions' line tables).

    Raises:
        ResourceError: if clang is missing or the compile fails (its message included).
    """
    return _compile(source, defines, clang, extra)[0]


def _compile(source: str, defines, clang, extra=()) -> tuple:
    """``(assembly, stderr)`` of one compile (see :func:`compile_kernel`)."""
    exe = _clang(clang)
    path = OPENCL_DIR / source
    if not path.is_file():
        raise ResourceError(f"no OpenCL rendering {path}")
    merged = _merged(defines)
    with tempfile.TemporaryDirectory(prefix="simt-cl-") as tmp:
        args = command_line(source, merged)
        args[-1] = str(Path(tmp) / "out.s")
        out = subprocess.run([exe, *args, *extra], cwd=OPENCL_DIR, capture_output=True, text=True, timeout=300,
                             check=False)
        if out.returncode != 0:
            raise ResourceError(f"clang failed on {source} {merged}:\n{out.stderr.strip()}")
        return (Path(tmp) / "out.s").read_text(), out.stderr


#: The measured compile's final machine IR, where each memory operand names its address space.
MIR_ARGS = ("-mllvm", "-print-after=si-insert-waitcnts")


def sources_of(source: str) -> list:
    """The rendering and the headers it includes (``#include "..."`` of kernels/opencl/, followed)."""
    out, todo = [], [OPENCL_DIR / source]
    while todo:
        p = todo.pop(0)
        if p in out:
            continue
        out.append(p)
        for m in re.finditer(r'^\s*#\s*include\s+"([^"]+)"', p.read_text(), re.M):
            q = (p.parent / m.group(1)).resolve()
            if q.is_file() and q not in out:
                todo.append(q)
    return out


def source_sha256(source: str) -> str:
    """SHA-256 of a rendering's sources (the file, then each header it includes, by name and content)."""
    h = hashlib.sha256()
    for p in sources_of(source):
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def compile_regions(source: str, defines=(), clang: str | None = None):
    """The rendering's measured kernel cut into per-pc regions (:func:`kernels.gcn.compile_regions`).

    Compiles as measured (with the final MIR printed), with ``-g``, and runs
    the preprocessor for the RT_PC lines of this configuration.

    Returns:
        ``(assembly, kernels.gcn.CompiledKernel)``; the assembly is the measured one.

    Raises:
        ResourceError: clang or LLVM's tools are missing, a compile fails, or the regions cannot be cut.
    """
    exe = _clang(clang)
    asm, mir = _compile(source, defines, exe, MIR_ARGS)
    asm_g, _ = _compile(source, defines, exe, ("-g",))
    pre_args = command_line(source, _merged(defines))[:-4]  # the compile's own arguments, without -S SOURCE -o OUT
    try:
        active = gcn.active_pc_lines(OPENCL_DIR / source, pre_args, exe)
        ck = gcn.compile_regions(asm, asm_g, mir, sources_of(source), exe, KERNEL_NAME, active=active)
    except gcn.AsmError as e:
        raise ResourceError(f"{source} {list(defines)}: {e}") from None
    return asm, ck


def has_anchors(source: str) -> bool:
    """Whether a rendering marks its traced accesses (``RT_PC``) in its own file."""
    return bool(gcn.pc_lines([OPENCL_DIR / source]))


def region_rows(ck) -> dict:
    """The regions of a :class:`kernels.gcn.CompiledKernel` as table rows (counts as inline tables)."""
    out = {}
    for name, row in ck.rows().items():
        out[name] = {k: Inline(v) if isinstance(v, dict) else v for k, v in row.items()}
    return out


# --------------------------------------------------------------------------- parsing

_INFO = {
    "NumVgprs": "vgprs_per_lane",
    "NumSgprs": "sgprs_per_wave",
    "ScratchSize": "scratch_bytes_per_lane",
    "LDSByteSize": "lds_bytes_per_workgroup",
    "Occupancy": "occupancy_waves_per_simd",
    "codeLenInByte": "code_bytes",
}
_META = {
    "vgpr_count": "vgprs_per_lane",
    "sgpr_count": "sgprs_per_wave",
    "private_segment_fixed_size": "scratch_bytes_per_lane",
    "group_segment_fixed_size": "lds_bytes_per_workgroup",
    "vgpr_spill_count": "vgpr_spills",
    "sgpr_spill_count": "sgpr_spills",
}


def _metadata_kernels(asm: str) -> list[dict]:
    """The top-level keys of each entry of the ``amdhsa.kernels`` YAML metadata.

    Scalars as strings, lists of scalars (``.reqd_workgroup_size``) as lists;
    nested lists of mappings (``.args``) are skipped. LLVM writes this block
    with a fixed layout: entries at "  - ", their keys at four spaces.
    """
    lines = asm.splitlines()
    try:
        i = lines.index("amdhsa.kernels:") + 1
    except ValueError:
        raise ResourceError("no amdhsa.kernels metadata in the compiler output") from None
    kernels: list[dict] = []
    key = None
    for ln in lines[i:]:
        if not ln.startswith(" "):
            break
        if ln.startswith("  - "):
            kernels.append({})
            ln = "    " + ln[4:]
        if not kernels:
            continue
        m = re.match(r"    \.(\w+):\s*(.*?)\s*$", ln)
        if m:
            key = m.group(1)
            kernels[-1][key] = m.group(2).strip("'") if m.group(2) else []
            continue
        item = re.match(r"      - (\S+)\s*$", ln)
        if item and key is not None and isinstance(kernels[-1].get(key), list):
            kernels[-1][key].append(item.group(1))
    return kernels


def _function_body(asm: str, kernel: str) -> list[str]:
    lines = asm.splitlines()
    try:
        start = next(i for i, ln in enumerate(lines) if ln.startswith(f"{kernel}:"))
    except StopIteration:
        raise ResourceError(f"no kernel '{kernel}' in the compiler output") from None
    end = next((i for i in range(start, len(lines)) if lines[i].strip().startswith("s_endpgm")), None)
    if end is None:
        raise ResourceError(f"kernel '{kernel}' has no s_endpgm")
    return lines[start + 1:end + 1]


def parse_asm(asm: str, kernel: str = KERNEL_NAME) -> dict[str, int]:
    """Resources of ``kernel`` from clang's AMDGPU assembly.

    The "; Kernel info:" comment block after the function and the kernel's
    entry in the ``amdhsa.kernels`` metadata are both read; a value given in
    both must agree.

    Returns:
        vgprs_per_lane, sgprs_per_wave, scratch_bytes_per_lane,
        lds_bytes_per_workgroup, occupancy_waves_per_simd, code_bytes,
        vgpr_spills, sgpr_spills, workgroup_lanes.

    Raises:
        ResourceError: if the kernel or a value is missing or the two sources disagree.
    """
    lines = asm.splitlines()
    info: dict[str, int] = {}
    begin = next((i for i, ln in enumerate(lines) if ln.startswith(f"{kernel}:")), None)
    if begin is None:
        raise ResourceError(f"no kernel '{kernel}' in the compiler output")
    k = next((i for i in range(begin, len(lines)) if lines[i].strip() == "; Kernel info:"), None)
    if k is None:
        raise ResourceError(f"no '; Kernel info:' block for kernel '{kernel}'")
    for ln in lines[k + 1:]:
        m = re.match(r";\s*(\w+)\s*[:=]\s*(\d+)", ln.strip())
        if not ln.startswith(";"):
            break
        if m and m.group(1) in _INFO:
            info[_INFO[m.group(1)]] = int(m.group(2))
    entry = next((e for e in _metadata_kernels(asm) if e.get("name") == kernel), None)
    if entry is None:
        raise ResourceError(f"no amdhsa.kernels metadata for kernel '{kernel}'")
    wg = entry.get("reqd_workgroup_size")
    if not isinstance(wg, list) or len(wg) != 3:
        raise ResourceError(f"kernel '{kernel}' has no reqd_work_group_size in its metadata")
    try:
        meta = {_META[k]: int(v) for k, v in entry.items() if k in _META}
        meta["workgroup_lanes"] = int(wg[0]) * int(wg[1]) * int(wg[2])
    except (TypeError, ValueError) as e:
        raise ResourceError(f"kernel '{kernel}': unreadable metadata value ({e})") from None
    for key, value in meta.items():
        if key in info and info[key] != value:
            raise ResourceError(f"kernel '{kernel}': {key} is {info[key]} in Kernel info but {value} in metadata")
    out = {**meta, **info}
    need = ("vgprs_per_lane", "sgprs_per_wave", "scratch_bytes_per_lane", "lds_bytes_per_workgroup",
            "occupancy_waves_per_simd", "code_bytes")
    missing = [n for n in need if n not in out]
    if missing:
        raise ResourceError(f"kernel '{kernel}': compiler output lacks {', '.join(missing)}")
    out.setdefault("vgpr_spills", 0)
    out.setdefault("sgpr_spills", 0)
    return out


def count_probe_valu(asm: str, kernel: str = PROBE_KERNEL) -> int:
    """VALU instructions between the RT_PROBE_BEGIN and RT_PROBE_END markers of a probe kernel.

    Raises:
        ResourceError: if the markers are missing or repeated, or a ``v_*``
            instruction lies outside them (the probe would not measure the test alone).
    """
    body = _function_body(asm, kernel)
    inside = outside = 0
    state = 0
    for ln in body:
        s = ln.strip()
        if s == "; RT_PROBE_BEGIN":
            if state != 0:
                raise ResourceError("probe: RT_PROBE_BEGIN twice")
            state = 1
        elif s == "; RT_PROBE_END":
            if state != 1:
                raise ResourceError("probe: RT_PROBE_END without RT_PROBE_BEGIN")
            state = 2
        elif re.match(r"v_\w+", s):
            if state == 1:
                inside += 1
            else:
                outside += 1
    if state != 2:
        raise ResourceError("probe: markers RT_PROBE_BEGIN / RT_PROBE_END not found in order")
    if outside:
        raise ResourceError(f"probe: {outside} VALU instructions outside the markers")
    return inside


# --------------------------------------------------------------------------- the table


def measure_probes(clang: str | None = None) -> dict[str, int]:
    """VALU counts of every probe (PROBES), compiled now."""
    return {name: count_probe_valu(compile_kernel("probes.cl", d, clang)) for name, d in PROBES.items()}


def measure_all(specs: dict, clang: str | None = None, aliases: dict | None = None) -> dict:
    """Compile every rendering and probe now; the table :func:`load_table` reads.

    Args:
        specs: variant name -> its :class:`KernelSpec` (in table order).
        clang: the clang executable (default: ``clang`` on PATH).
        aliases: variant name -> its measurement names, recorded beside its row.

    Returns:
        {"provenance": {...}, "probes": {name: valu_ops}, "variants": {name: {field: value}}}.

    Raises:
        ResourceError: if clang is missing or any compile or parse fails.
    """
    version = clang_version(clang)
    probes = measure_probes(clang)
    variants = {}
    for name, spec in specs.items():
        if has_anchors(spec.source):
            asm, ck = compile_regions(spec.source, spec.defines, clang)
            regions = region_rows(ck)
        else:
            asm, regions = compile_kernel(spec.source, spec.defines, clang), {}
        r = parse_asm(asm)
        variants[name] = {
            "command": "clang " + " ".join(command_line(spec.source, _merged(spec.defines))).replace(
                "OUT.s", f"{name}.s"),
            "source": spec.source,
            "defines": [f"{k}={v}" for k, v in spec.defines],
            "aliases": list((aliases or {}).get(name, ())),
            "box_probe": spec.box_probe,
            **{f: r[f] for f in ("vgprs_per_lane", "sgprs_per_wave", "lds_bytes_per_workgroup",
                                 "scratch_bytes_per_lane", "workgroup_lanes", "occupancy_waves_per_simd")},
            "box_test_valu_ops": probes[spec.box_probe],
            "tri_test_valu_ops": probes["tri"],
            "tri_fallback_valu_ops": probes["tri_with_fallback"] - probes["tri"],
            **{f: r[f] for f in ("vgpr_spills", "sgpr_spills", "code_bytes")},
            "source_sha256": source_sha256(spec.source),
            "regions": regions,
        }
    provenance = {
        "clang_version": version,
        "command": "clang " + " ".join(command_line("SOURCE", [("NAME", "VALUE")])).replace(
            "-DNAME=VALUE", "-DNAME=VALUE ..."),
        "directory": "kernels/opencl",
        "date": datetime.date.today().isoformat(),
        "parameters": [f"{k}={v}" for k, v in DEFAULT_PARAMETERS.items()],
        "regenerate": "simt-raycast resources --write",
        "method": "resources: the assembly's Kernel info comments and amdhsa metadata of kernel 'traverse'; "
                  "VALU counts: v_* instructions between the inline-asm markers of probes.cl "
                  "(see kernels/resources.py); regions: the measured kernel cut at its RT_PC anchors, found "
                  "through a -g build's line tables and the final MIR (see kernels/gcn.py)",
        "source_sha256": "SHA-256 of the rendering and the headers it includes (kernels.resources.source_sha256)",
    }
    return {"provenance": provenance, "probes": probes, "variants": variants}


def to_toml(table: dict) -> str:
    """TOML text of a :func:`measure_all` table."""
    comments = {
        "": "Kernel resources from LLVM's AMDGPU backend (Fiji, gfx803) for the OpenCL renderings\n"
            "in kernels/opencl/. Generated by `simt-raycast resources --write`: do not edit by hand.",
        "probes": "VALU instructions of each probe kernel's test (kernels/opencl/probes.cl)"}
    for name, row in table["variants"].items():
        if row.get("regions"):
            comments[f"variants.{name}.regions"] = (
                f"{name}: per traced pc, the compiled instructions by class (kernels/gcn.py): issue (before the\n"
                "wait for its data), use (after), cond (arms without a pc, charged on every issue), rare\n"
                "(RT_RARE arms, not charged), summed over copies; the compiled waits; the round trips")
    return dumps(table, comments=comments)


def write_table(specs: dict, path: Path = TABLE_PATH, clang: str | None = None, aliases: dict | None = None) -> dict:
    """Measure ``specs`` now and write the table atomically to ``path``."""
    from cachemodel.atomicio import atomic_write

    table = measure_all(specs, clang, aliases)
    with atomic_write(path, "w") as f:
        f.write(to_toml(table))
    return table


_TABLE_CACHE: dict[Path, dict] = {}


def load_table(path: Path = TABLE_PATH, required=()) -> dict:
    """The checked-in table, validated: the ``required`` variants present, every field a non-negative integer.

    Raises:
        ResourceError: if the file is missing, unparsable or incomplete.
    """
    path = Path(path)
    if path in _TABLE_CACHE:
        table = _TABLE_CACHE[path]
        missing = [n for n in required if n not in table["variants"]]
        if missing:
            raise ResourceError(f"kernel resource table {path} lacks variants {missing}; regenerate it")
        return table
    try:
        table = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ResourceError(f"kernel resource table {path} is missing; run simt-raycast resources --write") from None
    except tomllib.TOMLDecodeError as e:
        raise ResourceError(f"kernel resource table {path} is not valid TOML: {e}") from None
    for key in ("provenance", "probes", "variants"):
        if not isinstance(table.get(key), dict):
            raise ResourceError(f"kernel resource table {path} lacks its [{key}] table")
    for key in ("clang_version", "command", "date"):
        if not isinstance(table["provenance"].get(key), str):
            raise ResourceError(f"kernel resource table {path}: provenance lacks '{key}'")
    missing = [n for n in required if n not in table["variants"]]
    if missing:
        raise ResourceError(f"kernel resource table {path} lacks variants {missing}; regenerate it")
    for name, row in table["variants"].items():
        for f in _INT_FIELDS:
            v = row.get(f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ResourceError(f"kernel resource table {path}: {name}.{f} must be a non-negative integer, "
                                    f"got {v!r}")
        _check_regions(path, name, row.get("regions", {}))
    _TABLE_CACHE[path] = table
    return table


def _check_regions(path, name: str, regions) -> None:
    """Refuse a damaged regions table of a variant row (naming the region and key)."""
    from cachemodel.program import Cost

    if not isinstance(regions, dict):
        raise ResourceError(f"kernel resource table {path}: {name}.regions must be a table")
    for pc, reg in regions.items():
        where = f"kernel resource table {path}: {name}.regions.{pc}"
        if not isinstance(reg, dict) or not isinstance(reg.get("copies"), int) or reg["copies"] < 0:
            raise ResourceError(f"{where}: a region needs a non-negative integer 'copies'")
        for part in ("issue", "use", "cond", "rare"):
            if not isinstance(reg.get(part, {}), dict):
                raise ResourceError(f"{where}.{part} must be a table of counts")
        if not all(isinstance(w, str) for w in reg.get("waits", [])):
            raise ResourceError(f"{where}.waits must be a list of s_waitcnt operands")
        try:
            Cost.from_region(reg, True)
            Cost(issue=reg.get("rare", {}))
        except (ValueError, TypeError) as e:
            raise ResourceError(f"{where}: {e}") from None


def get(variant_name: str, path: Path = TABLE_PATH) -> KernelResources:
    """Resources of a variant from the checked-in table.

    Args:
        variant_name: the variant's project name (``stack-lds``).
        path: the table (default: the checked-in ``kernels/resources.toml``).

    Raises:
        ResourceError: (a ValueError) for an unknown name or a bad table.
    """
    rows = load_table(path)["variants"]
    if variant_name not in rows:
        raise ResourceError(f"no kernel resources for '{variant_name}' in {path}; it has {', '.join(rows)} "
                            "(regenerate it with simt-raycast resources --write)")
    row = rows[variant_name]
    prov = load_table(path)["provenance"]
    return KernelResources(variant=variant_name, **{f: int(row[f]) for f in _INT_FIELDS},
                           regions=_plain(row.get("regions", {})), provenance=_provenance(prov, row))


def _plain(d):
    return {k: _plain(v) if isinstance(v, dict) else v for k, v in d.items()}


def _provenance(prov: dict, row: dict) -> str:
    sha = row.get("source_sha256", "")
    return (f"{prov.get('clang_version', '?')} for gfx803 (kernels/resources.toml, {prov.get('date', '?')}): "
            f"{row.get('source', '?')} {' '.join('-D' + d for d in row.get('defines', []))}".rstrip()
            + (f", sources sha256 {sha[:16]}" if sha else ""))


def measure(variant_name: str, spec: KernelSpec, clang: str | None = None, **parameters: int) -> KernelResources:
    """Compile a variant's rendering now, optionally with other parameters.

    Args:
        variant_name: the variant's name (recorded in the result).
        spec: its rendering.
        clang: the clang executable (default: ``clang`` on PATH).
        **parameters: DEFAULT_PARAMETERS by lower-case name without ``RT_``,
            e.g. ``stack_entries=16`` or ``stack_entry_bytes=2``.

    Raises:
        ResourceError: for an unknown name or parameter, a missing clang or a failed compile.
    """
    name = variant_name
    extra = []
    for key, value in parameters.items():
        macro = "RT_" + key.upper()
        if macro not in DEFAULT_PARAMETERS:
            raise ResourceError(f"unknown kernel parameter '{key}'; known: "
                                f"{', '.join(k[3:].lower() for k in DEFAULT_PARAMETERS)}")
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ResourceError(f"kernel parameter {key} must be a non-negative integer, got {value!r}")
        extra.append((macro, value))
    defines = extra + list(spec.defines)
    if has_anchors(spec.source):
        asm, ck = compile_regions(spec.source, defines, clang)
        regions = _plain(region_rows(ck))
    else:
        asm, regions = compile_kernel(spec.source, defines, clang), {}
    r = parse_asm(asm)
    probes = measure_probes(clang)
    row = {"source": spec.source, "defines": [f"{k}={v}" for k, v in defines],
           "source_sha256": source_sha256(spec.source)}
    prov = {"clang_version": clang_version(clang), "date": datetime.date.today().isoformat() + ", compiled now"}
    return KernelResources(
        variant=name, box_test_valu_ops=probes[spec.box_probe], tri_test_valu_ops=probes["tri"],
        tri_fallback_valu_ops=probes["tri_with_fallback"] - probes["tri"],
        **{f: r[f] for f in _INT_FIELDS if f in r}, regions=regions, provenance=_provenance(prov, row))


# --------------------------------------------------------------------------- reports


def format_table(table: dict) -> str:
    """A plain-text table of the variants' resources."""
    cols = ("vgprs_per_lane", "sgprs_per_wave", "lds_bytes_per_workgroup", "scratch_bytes_per_lane",
            "occupancy_waves_per_simd", "box_test_valu_ops", "tri_test_valu_ops")
    heads = ("variant", "VGPRs", "SGPRs", "LDS B/wg", "scratch B/lane", "occ/SIMD", "box VALU", "tri VALU")
    rows = [[n] + [str(r[c]) for c in cols] for n, r in table["variants"].items()]
    w = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    lines = ["  ".join(h.rjust(w[i]) for i, h in enumerate(heads)), "  ".join("-" * x for x in w)]
    lines += ["  ".join(c.rjust(w[i]) for i, c in enumerate(r)) for r in rows]
    p = table["provenance"]
    lines.append(f"{p['clang_version']}, {p['date']}: {p['command']}")
    return "\n".join(lines)


#: Columns of :func:`format_regions`: label -> the instruction classes it adds up.
REGION_COLUMNS = {
    "VALU": ("valu", "valu_lane"),
    "VALU 1/4": ("valu_mul32", "valu_mad64", "valu_trans", "valu_div", "valu_fma32"),
    "64-bit": ("valu_shift64", "valu_dp", "valu_dp_mul"),
    "SALU": ("salu", "salu_setreg", "smem", "smem_x8", "smem_x16"),
    "EXEC": ("salu_exec", "salu_saveexec"),
    "branch": ("branch", "cbranch_taken", "cbranch_untaken"),
    "wait": ("waitcnt",),
    "mem": ("lds", "vmem_load", "vmem_store", "vmem_atomic"),
}


def format_regions(table: dict, variants=None) -> str:
    """Per variant and traced pc: the compiled instructions a wave issues with one issue of the pc.

    The charge of :meth:`cachemodel.program.Cost.from_region` (main path and
    conditional arms, copies averaged; RT_RARE arms apart), by column
    (:data:`REGION_COLUMNS`), with the region's round trips and waits.
    ``ENTRY`` and ``END`` are issued once a wave (with the first and the last
    traced instruction).
    """
    from cachemodel.program import Cost

    heads = ["variant", "pc", "issue", "use", "total", *REGION_COLUMNS, "trips", "rare", "waits"]
    rows = []
    for name, row in table["variants"].items():
        if variants is not None and name not in variants:
            continue
        for pc, reg in row.get("regions", {}).items():
            loads = any(m.split()[0].startswith(("flat_load", "buffer_load", "ds_read", "s_load", "flat_atomic",
                                                   "buffer_atomic", "ds_add_rtn", "ds_min_rtn", "ds_max_rtn"))
                        and not m.endswith(" cond") for m in reg.get("memory", []))
            c = Cost.from_region(reg, loads)
            both = dict(c.issue)
            for k, v in c.use:
                both[k] = both.get(k, 0.0) + v
            cols = [sum(both.get(k, 0.0) for k in ks) for ks in REGION_COLUMNS.values()]
            rows.append([name, pc, f"{c.count('issue'):.0f}", f"{c.count('use'):.0f}", f"{c.count():.0f}",
                         *(f"{x:.0f}" for x in cols), f"{c.round_trips:g}" if loads else "",
                         f"{sum(reg.get('rare', {}).values()) / max(reg.get('copies', 1), 1):.0f}",
                         " ".join(reg.get("waits", []))])
    w = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(heads)]
    lines = ["  ".join(h.rjust(w[i]) if 1 < i < len(heads) - 1 else h.ljust(w[i]) for i, h in enumerate(heads)),
             "  ".join("-" * x for x in w)]
    lines += ["  ".join(c.rjust(w[i]) if 1 < i < len(heads) - 1 else c.ljust(w[i]) for i, c in enumerate(r))
              for r in rows]
    return "\n".join(ln.rstrip() for ln in lines)


def diff_tables(a: dict, b: dict) -> list[str]:
    """Differences in measured values between two tables (provenance dates ignored)."""
    out = []
    for k in sorted(set(a["probes"]) | set(b["probes"])):
        if a["probes"].get(k) != b["probes"].get(k):
            out.append(f"probes.{k}: {a['probes'].get(k)} != {b['probes'].get(k)}")
    for n in sorted(set(a["variants"]) | set(b["variants"])):
        ra, rb = a["variants"].get(n, {}), b["variants"].get(n, {})
        for k in sorted(set(ra) | set(rb)):
            if ra.get(k) != rb.get(k):
                out.append(f"{n}.{k}: {ra.get(k)!r} != {rb.get(k)!r}")
    return out
