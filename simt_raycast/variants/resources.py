"""Every registered variant's kernel resources: the table of their renderings, compiled for Fiji.

The registry says which OpenCL rendering each variant has
(:attr:`Variant.rendering`) and its family which definitions a run's
parameters add to it (:meth:`Family.rendering`); :mod:`kernels.resources`
compiles a rendering and reads the compiler's report. The table holds a row
per variant for its default configuration, named by the variant, and one per
configuration its family lists (:meth:`Family.configurations`), named
``variant[param=value,...]``; a program takes the row of the configuration it
runs (:func:`of`). ``simt-raycast resources`` prints the checked-in table,
``--check`` compares it with a fresh compile and ``--write`` regenerates it.
"""

from __future__ import annotations

import dataclasses
import re

from kernels import resources as kr

from .registry import VARIANTS, get_variant

#: Definitions that only size arrays: a run whose rendering differs from a row only in them takes
#: that row (their cost is in the program's own LDS and address arithmetic, not in the code).
SIZE_DEFINES = ("RT_STACK_ENTRIES", "RT_GLOBAL_STACK_ENTRIES", "RT_STACK_ENTRY_BYTES")


def row_name(variant: str, given: dict) -> str:
    """The table's name of ``variant`` run with parameters ``given`` (its own name for the defaults)."""
    if not given:
        return variant
    return f"{variant}[{','.join(f'{k}={v}' for k, v in given.items())}]"


def rows() -> dict:
    """Row name -> ``(variant name, parameters given)``: every configuration with a row, in registry order."""
    out = {}
    for n, v in VARIANTS.items():
        if v.rendering is None:
            continue
        out[n] = (n, {})
        for given in v.family.configurations(v):
            out[row_name(n, given)] = (n, dict(given))
    return out


def specs() -> dict:
    """Row name -> rendering: every variant's default configuration and its family's other ones, in registry order."""
    return {row: VARIANTS[n].family.configuration_rendering(VARIANTS[n], given) for row, (n, given) in rows().items()}


def aliases() -> dict:
    """Variant name -> its measurement names."""
    return {n: tuple(v.aliases) for n, v in VARIANTS.items()}


def load_table(path=kr.TABLE_PATH) -> dict:
    """The checked-in table, with a row for every registered variant's configurations that have a rendering.

    Raises:
        kernels.resources.ResourceError: the table is missing, damaged, or lacks a row.
    """
    return kr.load_table(path, required=tuple(specs()))


def measure_all(clang: str | None = None) -> dict:
    """Compile every row's rendering and every probe now."""
    return kr.measure_all(specs(), clang, aliases())


def write_table(path=kr.TABLE_PATH, clang: str | None = None) -> dict:
    """Compile everything now and rewrite the table at ``path`` (atomically)."""
    return kr.write_table(specs(), path, clang, aliases())


def measure(name: str, clang: str | None = None, **parameters: int) -> kr.KernelResources:
    """Compile one variant's rendering now (``name`` or a measurement name), optionally with other parameters."""
    v = get_variant(name)
    if v.rendering is None:
        raise kr.ResourceError(f"{v.name} has no OpenCL rendering")
    return kr.measure(v.name, v.rendering, clang, **parameters)


def _structure(defines) -> list:
    return [d for d in defines if d.split("=")[0] not in SIZE_DEFINES]


def of(variant, run_params: dict | None = None) -> kr.KernelResources:
    """The checked-in resources of ``variant``'s kernel in the configuration of ``run_params``.

    The row is the one whose rendering (source and definitions) is the run's
    (:meth:`Family.rendering`), the variant's own preferred; definitions that only
    size arrays (:data:`SIZE_DEFINES`) may differ. Without ``run_params``: the
    variant's default row. A variant registered after the table was written (an
    experiment's copy of a kernel under another name) shares the row of a variant
    with the same rendering.

    Raises:
        kernels.resources.ResourceError: no row has this variant's name or rendering.
    """
    v = get_variant(variant)
    rows = kr.load_table()["variants"]
    if v.rendering is None:
        return kr.get(v.name)
    spec = v.family.configuration_rendering(v, {}) if run_params is None else v.family.rendering(v, run_params)
    defines = [f"{k}={x}" for k, x in spec.defines]
    same = [n for n, row in rows.items() if row.get("source") == spec.source and row.get("defines") == defines]
    alike = [n for n, row in rows.items()
             if row.get("source") == spec.source and _structure(row.get("defines", ())) == _structure(defines)]
    for pool in (same, alike):
        mine = [n for n in pool if n == v.name or n.startswith(v.name + "[")]
        if mine or pool:
            return dataclasses.replace(kr.get((mine or pool)[0]), variant=v.name)
    if run_params is None and v.name in rows:
        return kr.get(v.name)
    raise kr.ResourceError(f"no kernel resources for {v.name} with {spec.source} {' '.join(defines)} in "
                           f"{kr.TABLE_PATH}; regenerate it with simt-raycast resources --write")


def compile_regions(row: str, clang: str | None = None):
    """A table row's rendering compiled now and cut into its per-pc regions (:class:`kernels.gcn.CompiledKernel`).

    Args:
        row: a row name of :func:`specs` (a variant, or ``variant[param=value,...]`` for another
            configuration), or a variant's name or alias (its default configuration).
        clang: the clang executable (default: ``clang`` on PATH).

    Raises:
        kernels.resources.ResourceError: no rendering, no clang or LLVM tools, or a failed compile.
    """
    spec = specs().get(row)
    if spec is None:
        v = get_variant(row)
        if v.rendering is None:
            raise kr.ResourceError(f"{v.name} has no OpenCL rendering")
        spec = v.family.configuration_rendering(v, {})
    return kr.compile_regions(spec.source, spec.defines, clang)[1]


#: The traced memory space of a compiled memory instruction: by its unit (scalar memory), else the MIR's space.
_SPACE = {"GLOBAL": "GLOBAL", "LDS": "LDS", "SCRATCH": "SCRATCH", "SCALAR": "SCALAR"}


def region_problems(program, compiled) -> list:
    """Where a compiled kernel's regions differ from the traced program's memory instructions (empty: none).

    For every traced load, store and atomic of ``program`` the compiled region
    of its pc must exist, hold its memory instructions on its main path (not
    in an arm the wave can skip), and match what the trace records: the kind,
    the address space (a scalar-memory instruction is SCALAR; a vector or LDS
    one takes the final MIR's address space), the bytes a lane accesses per
    issue (the instruction widths of one copy add up to ``Instr.size``) and one
    record (each copy reads one IR object at consecutive offsets from 0). No
    memory instruction may lie in a region without a traced access (a marker's,
    the kernel's entry or end), and no region may name a pc the program lacks.
    The global half of a ray-list access whose LDS half compiled, and whose
    own arm the compiler removed (:func:`compiled_away`), is left out: a trace
    of this configuration never records it (tests/test_compiled_regions.py
    checks that on a trace).

    Args:
        program: the variant's declared :class:`cachemodel.program.Program`.
        compiled: its rendering's :class:`kernels.gcn.CompiledKernel`.
    """
    from cachemodel.program import Kind

    out = []
    names = {i.name: i for i in program.instrs}
    compiled = _Renamed(compiled, {r: _pc_name(r, names, all(m.unit == "LDS" for _, m, _ in compiled.memory_of(r)))
                                   for r in compiled.regions})
    for region in compiled.regions:
        if region not in names and region not in ("ENTRY", "END"):
            out.append(f"{region}: the compiled kernel has a region of a pc the program does not declare")
    for region, reg in compiled.regions.items():
        ins = names.get(region)
        mems = compiled.memory_of(region)
        if ins is None or ins.kind not in (Kind.LOAD, Kind.STORE, Kind.ATOMIC):
            if mems:
                out.append(f"{region}: memory instructions in a region without a traced access: "
                           + ", ".join(i.op for i, _, _ in mems))
            continue
    away = set(compiled_away(program, compiled))
    for ins in program.instrs:
        if ins.kind not in (Kind.LOAD, Kind.STORE, Kind.ATOMIC) or ins.name in away:
            continue
        name = ins.name
        if name not in compiled.regions or not compiled.memory_of(name):
            out.append(f"{name}: the traced access has no compiled memory instruction")
            continue
        reg = compiled.regions[name]
        mems = compiled.memory_of(name)
        if any(cond for _, _, cond in mems):
            out.append(f"{name}: a memory instruction lies in a conditional arm of its region: "
                       + ", ".join(i.op for i, _, cond in mems if cond))
        kinds = {m.kind for _, m, _ in mems}
        if kinds != {ins.kind.name}:
            out.append(f"{name}: compiled {'/'.join(sorted(kinds))}, the trace records {ins.kind.name}")
        spaces = {"SCALAR" if m.unit == "SMEM" else _SPACE.get(m.space, m.space or "?") for _, m, _ in mems}
        if spaces != {ins.space.name}:
            out.append(f"{name}: compiled in address space {'/'.join(sorted(spaces))}, the trace records "
                       f"{ins.space.name}")
        nbytes = sum(m.bytes for _, m, _ in mems)
        if nbytes != ins.size * max(reg.copies, 1):
            out.append(f"{name}: {nbytes} bytes a lane in {reg.copies} compiled cop{'y' if reg.copies == 1 else 'ies'},"
                       f" the trace records {ins.size} an issue")
        if not _one_record(mems, ins.size, max(reg.copies, 1)):
            out.append(f"{name}: not one record of {ins.size} bytes: "
                       + ", ".join(f"{i.op} {m.obj or 'an unknown object'}+{m.offset}" for i, m, _ in mems))
    return out


def _one_record(mems, size: int, copies: int) -> bool:
    """Whether each copy of an access reads or writes one record of ``size`` bytes a lane.

    The pieces of an IR object must lie at consecutive offsets from 0 (a
    record the compiler splits over two objects, two halves of a 128-byte
    node, passes when each half does and together they make the record); an
    LDS access at constant addresses (one base register, immediate offsets:
    ``counters[0] = counters[1] = ...``) must cover consecutive offsets.
    """
    if len(mems) == copies and all(m.bytes == size for _, m, _ in mems):
        return True  # each copy one instruction of the whole record
    by_obj: dict = {}
    for i, m, _ in mems:
        by_obj.setdefault(m.obj, []).append((m.offset, m.bytes, i))
    if all(obj for obj in by_obj) and all(_contiguous([(o, w) for o, w, _ in p]) for p in by_obj.values()):
        return sum(w for p in by_obj.values() for _, w, _ in p) == size * copies
    # constant LDS addresses: one base register, the instructions' immediate offsets
    bases = {}
    for i, m, _ in mems:
        mt = re.match(r"\s*(v\d+)\b.*?offset:(\d+)", i.args) if m.unit == "LDS" else None
        bases.setdefault(mt.group(1) if mt else None, []).append((int(mt.group(2)) if mt else 0, m.bytes))
    if None in bases or len(bases) != copies:
        return False
    return all(sum(w for _, w in p) == size and _contiguous(p, start=min(o for o, _ in p)) for p in bases.values())


def _contiguous(pieces, start: int = 0) -> bool:
    pos = start
    for off, width in sorted(pieces):
        if off != pos:
            return False
        pos += width
    return True


def program_regions(regions: dict, program) -> dict:
    """A rendering's regions named as ``program``'s instructions.

    A rendering splits one ray-list access between LDS and global memory
    (``rt_list_load`` / ``rt_list_store``), which the program declares as two
    pcs, ``NAME_L`` and ``NAME_G`` (kernels/opencl/rt_common.h). When the
    compiler keeps only one of the two (the global arm is dead where the list
    always fits in LDS) the region keeps the access's name; it is the pc of
    its memory's space.
    """
    names = {i.name for i in program.instrs}
    return {_pc_name(name, names, all(" LDS " in m for m in row.get("memory", []))): row
            for name, row in regions.items()}


def _pc_name(region: str, names, lds: bool) -> str:
    """The program's name of a compiled region (see :func:`program_regions`)."""
    if region not in names and f"{region}_L" in names and f"{region}_G" in names:
        return f"{region}_L" if lds else f"{region}_G"
    return region


def costed(program, variant, run_params: dict | None = None):
    """``program`` with the compiled costs of ``variant``'s rendering (:meth:`cachemodel.program.Program.with_costs`).

    The rendering is that of the run's configuration (``run_params``, see :func:`of`). A rendering without
    compiled regions leaves the program's declared VALU work; either way the program records where its
    resources come from.
    """
    r = of(variant, run_params)
    return program.with_costs(program_regions(r.regions, program), r.provenance)


class _Renamed:
    """A compiled kernel seen with some regions renamed (:func:`program_regions`)."""

    def __init__(self, compiled, rename: dict):
        self._c, self._to = compiled, rename
        self._from = {v: k for k, v in rename.items()}
        self.regions = {rename.get(k, k): v for k, v in compiled.regions.items()}

    def memory_of(self, region: str) -> list:
        return self._c.memory_of(self._from.get(region, region))


def compiled_away(program, compiled) -> list:
    """The ``NAME_G`` pcs whose ``NAME_L`` twin compiled and whose own arm the compiler removed.

    The ray list's global part is reached only past the entries that fit in
    LDS; where the compiler proves the index always lower (the packet's list
    at its start), it drops the global arm, and a trace of the same
    configuration never records the pc.
    """
    names = {i.name for i in program.instrs}
    view = _Renamed(compiled, {r: _pc_name(r, names, all(m.unit == "LDS" for _, m, _ in compiled.memory_of(r)))
                               for r in compiled.regions})
    return [n for n in sorted(names) if n.endswith("_G") and n[:-2] + "_L" in names
            and n[:-2] + "_L" in view.regions and not (n in view.regions and view.memory_of(n))]
