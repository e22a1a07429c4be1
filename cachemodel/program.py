"""A traversal variant's declared program: its instructions and control structure.

A kernel's per-lane trace is the sequence of instructions (pcs) that lane
executed, in program order. To replay 64 such sequences as one GCN wavefront
the replay needs to know where the lanes' paths split and meet again. Each
variant therefore declares its program as a small structured tree:

* :class:`Op` -- one static instruction (a memory access or a marker);
* :class:`Seq` -- children executed one after the other;
* :class:`If` -- a two-way branch; lanes reconverge after it;
* :class:`Loop` -- a loop the wave repeats while any lane wants another
  iteration; lanes that leave wait at its end;
* :class:`WaveLoop` -- a wave-uniform loop (cooperative kernels): it repeats
  while the wave's first lane has another iteration, every lane that entered
  it stays in EXEC throughout;
* :class:`Prefix` -- inside a wave loop, the first ``n`` lanes of the wave
  (``if (lane < count)`` with a uniform count): the leader records a uniform
  marker whose address is ``n``; no per-lane event is needed;
* :class:`Sync` -- inside a wave loop, the lanes that have work in this
  iteration: a lane's work starts with a SYNC event whose address is the
  wave's iteration clock (see below), so a lane idle in an iteration is
  never merged into a later one.

Wave-uniform instructions (``Instr.uniform``: a scalar load, an LDS read of one
address by all lanes, a barrier, a loop head) are recorded once per wave, by
its first lane (lane ``64 w`` of wave ``w``), and issued by the replay with
every lane of EXEC, each lane reading that one event. The iteration clock of a
wave counts the iterations of its wave loops (all of them, nested ones
included) started so far; iteration ``k`` of the clock (0-based) is the one in
which SYNC events with address ``k`` are consumed.

A lane's trace is a sentence of this grammar. The replay decides which way a
lane goes from the next pc in its trace, so the grammar must be LL(1): the
first pcs of the two arms of an ``If`` are disjoint, an ``If``'s then-arm and a
``Loop``'s body are never empty, and neither the then-arm nor a loop body can
begin with a pc that may also follow the construct. :class:`Program` checks
this when it is made, so a program that the replay could misread is rejected
up front rather than replayed wrongly.

GCN executes exactly this way: structured control flow is lowered to EXEC-mask
manipulation, an arm with no active lanes is skipped (``s_cbranch_execz``) and a
loop exits when no lane remains (AMD, "Graphics Core Next Architecture,
Generation 3" ISA reference, 2016, sec. 4.4 "Data Dependency Resolution" and
sec. 3.4 "Program Control").
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import Iterable, Union


class Space(enum.IntEnum):
    """Memory space an instruction accesses."""

    NONE = 0  #: no memory: a marker or barrier
    GLOBAL = 1  #: device memory through the vector L1 and L2
    LDS = 2  #: local data share, offsets within the workgroup's allocation
    SCRATCH = 3  #: per-lane private memory backed by device memory (swizzled)
    SCALAR = 4  #: wave-uniform load through the scalar data cache


class Kind(enum.IntEnum):
    """What an instruction does."""

    LOAD = 0
    STORE = 1
    ATOMIC = 2
    BARRIER = 3
    MARKER = 4  #: no memory access: loop head, box test, triangle test, ...


#: Largest pc a program may declare; masks of pcs are 64-bit words in native code.
MAX_PCS = 64

#: The classes of compiled GCN instructions a program's costs count (:class:`Cost`); what each costs
#: a wave is hardware data (:class:`cachemodel.hardware.IssueConfig`, with its sources). ``stall_*``
#: count dependency stalls, which cost only a wave its SIMD holds alone.
ISSUE_CLASSES = (
    "valu",             # full-rate VALU: 32-bit arithmetic, moves, selects, 32-bit compares, v_mad_f32
    "valu_mul32",       # 32-bit integer multiply (v_mul_lo/hi_u32/i32)
    "valu_mad64",       # 64-bit multiply-add (v_mad_u64_u32, v_mad_i64_i32)
    "valu_trans",       # f32 transcendentals (v_rcp, v_rsq, v_sqrt, v_exp, v_log, v_sin, v_cos)
    "valu_div",         # f32 division steps (v_div_scale, v_div_fmas, v_div_fixup)
    "valu_fma32",       # v_fma_f32
    "valu_shift64",     # 64-bit shifts (v_lshlrev_b64, v_lshrrev_b64, v_ashrrev_i64)
    "valu_dp",          # FP64 add class, conversions to and from FP64, 64-bit compares
    "valu_dp_mul",      # FP64 multiply, fma, reciprocal, square root
    "valu_lane",        # v_readfirstlane, v_readlane, v_writelane
    "salu",             # scalar ALU
    "salu_exec",        # scalar ALU writing EXEC (the EXEC-mask moves of divergent control flow)
    "salu_saveexec",    # s_*_saveexec_b64
    "salu_setreg",      # s_setreg (the FP-mode switch around an f32 division)
    "smem",             # scalar memory, up to 4 dwords
    "smem_x8",          # scalar memory, 8 dwords
    "smem_x16",         # scalar memory, 16 dwords
    "branch",           # s_branch (always taken)
    "cbranch_taken",    # a conditional branch taken (a loop's back edge)
    "cbranch_untaken",  # a conditional branch not taken (a skip over an arm that runs)
    "waitcnt",          # s_waitcnt
    "sopp",             # other program-control instructions (s_nop, s_endpgm, s_barrier, ...)
    "lds",              # LDS instruction issue (its LDS cycles are the LDS model's)
    "vmem_load",        # vector memory instruction issue (its texture-addresser pass is the memory model's)
    "vmem_store",
    "vmem_atomic",
    "stall_valu_salu",  # a scalar instruction waiting on an integer VALU carry or readlane result
    "stall_branch",     # a conditional branch right after the write of the VCC, EXEC or SCC it tests
)


def _counts(items, what: str) -> tuple:
    """``((class, count), ...)`` sorted by class, checked: known classes, finite counts >= 0, zeros dropped."""
    pairs = dict(items.items() if isinstance(items, dict) else items)
    out = []
    for k in sorted(pairs):
        v = pairs[k]
        if k not in ISSUE_CLASSES:
            raise ValueError(f"{what}: unknown instruction class {k!r}; the classes are {', '.join(ISSUE_CLASSES)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or v == float("inf"):
            raise ValueError(f"{what}: the count of {k} must be a finite number >= 0, got {v!r}")
        if v:
            out.append((k, float(v)))
    return tuple(out)


@dataclass(frozen=True)
class Cost:
    """The compiled GCN instructions a wave issues with one issue of an instruction, by class.

    Measured from the variant's compiled rendering (:mod:`kernels.gcn`, the
    table ``kernels/resources.toml``); the cycles of a class are hardware data
    (:class:`cachemodel.hardware.IssueConfig`).

    Attributes:
        issue: ``((class, count), ...)`` issued before the instruction waits for
            its own data: its address arithmetic, the access itself, for a store
            or marker everything.
        use: issued after that wait (a load's consumer: the box test after a
            node fetch), so they wait for the data.
        round_trips: serialised round trips of a load: the compiled code issues
            ``round_trips - 1`` of its loads only after the data of the one
            before has come (a triangle read as three ``dwordx4``, each awaited:
            3); 1 for a load read in one round trip, 0 for the rest.
        vmem: vector memory instructions per issue (texture-addresser passes);
            0 for an access through LDS or the scalar cache.
    """

    issue: tuple = ()
    use: tuple = ()
    round_trips: float = 0.0
    vmem: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "issue", _counts(self.issue, "Cost.issue"))
        object.__setattr__(self, "use", _counts(self.use, "Cost.use"))
        for name in ("round_trips", "vmem"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < float("inf"):
                raise ValueError(f"Cost.{name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, name, float(v))

    @classmethod
    def from_region(cls, row: dict, loads: bool) -> "Cost":
        """The charge of a compiled region (a row of ``kernels/resources.toml``, see :mod:`kernels.gcn`).

        The rule: the region's main instructions with every issue; its
        conditional arms without a pc of their own (``cond``) too, since a wave
        runs an arm when any lane takes it (an upper bound: the trace cannot
        tell), after the data for a load, before it otherwise; its ``rare``
        arms (the source's RT_RARE: taken only in cases of measure zero) not
        at all; a pc the compiler emitted ``copies`` times, the mean of its
        copies. Without data to wait for (a store, a marker) the use part is
        issued with the rest.

        Args:
            row: ``{"copies", "issue", "use", "cond", "round_trips", "vmem"}``.
            loads: the instruction is a load or atomic (it has a use part).
        """
        n = max(int(row.get("copies", 1)), 1)
        issue = {k: v / n for k, v in row.get("issue", {}).items()}
        use = {k: v / n for k, v in row.get("use", {}).items()}
        cond = {k: v / n for k, v in row.get("cond", {}).items()}
        into = use if loads else issue
        for k, v in cond.items():
            into[k] = into.get(k, 0.0) + v
        if not loads:
            for k, v in use.items():
                issue[k] = issue.get(k, 0.0) + v
            use = {}
        trips = float(row.get("round_trips", 0.0)) / n
        return cls(issue=issue, use=use, round_trips=max(trips, 1.0) if loads else 0.0,
                   vmem=float(row.get("vmem", 0.0)) / n)

    def plus(self, other: "Cost", part: str = "issue") -> "Cost":
        """This cost with all of ``other``'s instructions added to its ``part`` ("issue" or "use")."""
        if part not in ("issue", "use"):
            raise ValueError(f"Cost.plus: part must be 'issue' or 'use', got {part!r}")
        add = dict(other.issue)
        for k, v in other.use:
            add[k] = add.get(k, 0.0) + v
        mine = dict(getattr(self, part))
        for k, v in add.items():
            mine[k] = mine.get(k, 0.0) + v
        return dataclasses.replace(self, **{part: mine})

    def scaled(self, factor: float) -> "Cost":
        """Every instruction count times ``factor`` (the sensitivity run's instruction-count variation)."""
        return Cost(issue={k: v * factor for k, v in self.issue}, use={k: v * factor for k, v in self.use},
                    round_trips=self.round_trips, vmem=self.vmem)

    def count(self, part: str | None = None) -> float:
        """Instructions per issue (stall entries excluded) of ``part`` ("issue", "use"), or of both."""
        parts = ("issue", "use") if part is None else (part,)
        return sum(v for p in parts for k, v in getattr(self, p) if not k.startswith("stall_"))

    def to_dict(self) -> dict:
        return {"issue": dict(self.issue), "use": dict(self.use), "round_trips": self.round_trips,
                "vmem": self.vmem}

    @classmethod
    def from_dict(cls, d: dict) -> "Cost":
        return cls(issue=d.get("issue", {}), use=d.get("use", {}), round_trips=float(d.get("round_trips", 0.0)),
                   vmem=float(d.get("vmem", 0.0)))


@dataclass(frozen=True)
class Instr:
    """One static instruction of a variant's program.

    Attributes:
        pc: static instruction id, 0 <= pc < MAX_PCS, unique in the program.
        name: readable name, e.g. ``"FETCH_NODE"``.
        kind: what it does.
        space: the memory space it accesses (``NONE`` for markers and barriers).
        size: bytes each lane accesses (0 for markers and barriers).
        valu_ops: vector ALU instructions the wave issues with it (the work a
            marker stands for: a box test, a triangle test); feeds issue time
            when the instruction has no compiled ``cost``. A load's (or
            atomic's) VALU work uses its data, so it waits for it.
        waits_for: pcs of the loads whose latest results this instruction
            needs before it issues (its address or data come from them). None
            (the default) means every load the wave issued before it, which is
            right for a dependent chain such as a traversal loop; ``()`` means
            none.
        uniform: wave-uniform: recorded once per wave by its first lane, issued
            with every lane of EXEC (see the module docstring).
        cost: the compiled instructions the wave issues with it (:class:`Cost`,
            from the variant's compiled kernel); None: ``valu_ops`` VALU
            operations and the hardware's ``address_valu_ops`` for an access.
    """

    pc: int
    name: str
    kind: Kind
    space: Space = Space.NONE
    size: int = 0
    valu_ops: int = 0
    uniform: bool = False
    waits_for: tuple | None = None
    cost: Cost | None = None

    def __post_init__(self):
        object.__setattr__(self, "kind", Kind(self.kind))
        if self.waits_for is not None:
            try:
                waits = tuple(sorted({int(p) for p in self.waits_for}))
            except (TypeError, ValueError):
                raise ValueError(f"Instr {self.name}: waits_for must be a sequence of pcs, "
                                 f"got {self.waits_for!r}") from None
            if any(not 0 <= p < MAX_PCS for p in waits):
                raise ValueError(f"Instr {self.name}: waits_for {waits} has a pc outside 0..{MAX_PCS - 1}")
            object.__setattr__(self, "waits_for", waits)
        object.__setattr__(self, "space", Space(self.space))
        if not 0 <= self.pc < MAX_PCS:
            raise ValueError(f"Instr.pc: {self.pc} is outside 0..{MAX_PCS - 1}")
        if not self.name:
            raise ValueError("Instr.name: must not be empty")
        memory = self.kind in (Kind.LOAD, Kind.STORE, Kind.ATOMIC)
        if memory and (self.space == Space.NONE or self.size <= 0):
            raise ValueError(f"Instr {self.name}: a memory access needs a space and a size > 0")
        if not memory and (self.space != Space.NONE or self.size != 0):
            raise ValueError(f"Instr {self.name}: a {self.kind.name} accesses no memory (space NONE, size 0)")
        if self.size > 0xFFFF:
            raise ValueError(f"Instr.size: {self.size} bytes does not fit 16 bits")
        if self.valu_ops < 0:
            raise ValueError(f"Instr.valu_ops: {self.valu_ops} is negative")
        if self.cost is not None and not isinstance(self.cost, Cost):
            raise ValueError(f"Instr {self.name}: cost must be a Cost, got {type(self.cost).__name__}")

    def to_dict(self) -> dict:
        d = {"pc": self.pc, "name": self.name, "kind": self.kind.name, "space": self.space.name,
             "size": self.size, "valu_ops": self.valu_ops}
        if self.waits_for is not None:
            d["waits_for"] = list(self.waits_for)
        if self.uniform:
            d["uniform"] = True
        if self.cost is not None:
            d["cost"] = self.cost.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Instr":
        waits = d.get("waits_for")
        cost = d.get("cost")
        return cls(pc=int(d["pc"]), name=str(d["name"]), kind=Kind[d["kind"]], space=Space[d["space"]],
                   size=int(d["size"]), valu_ops=int(d.get("valu_ops", 0)), uniform=bool(d.get("uniform", False)),
                   waits_for=None if waits is None else tuple(waits),
                   cost=None if cost is None else Cost.from_dict(cost))


@dataclass(frozen=True)
class Op:
    """Execute instruction ``pc`` with the active lanes."""

    pc: int


@dataclass(frozen=True)
class Seq:
    """Execute the children in order."""

    body: tuple

    def __init__(self, *body: "Node"):
        object.__setattr__(self, "body", tuple(body))


@dataclass(frozen=True)
class If:
    """Two-way branch: lanes whose next pc starts ``then`` take it, the rest ``orelse``."""

    then: "Node"
    orelse: "Node | None" = None


@dataclass(frozen=True)
class Loop:
    """Repeat ``body`` while any active lane's next pc starts it."""

    body: "Node"


@dataclass(frozen=True)
class WaveLoop:
    """Repeat ``body`` while the wave's first lane's next pc starts it; EXEC stays that of the entry."""

    body: "Node"


@dataclass(frozen=True)
class Sync:
    """Lanes whose next event is ``pc`` with address = the wave's iteration clock consume it and run ``then``.

    ``pc`` is a MARKER (the lane's ``if (it has work)`` test); ``then`` may be None.
    """

    pc: int
    then: "Node | None" = None


@dataclass(frozen=True)
class Prefix:
    """The first ``n`` lanes of the wave run ``then``; ``n`` is the address of the leader's ``pc`` event.

    ``pc`` is a uniform MARKER (the wave's ``if (lane < count)``); lanes past ``n``, or
    not in EXEC, skip ``then``.
    """

    pc: int
    then: "Node | None" = None


Node = Union[Op, Seq, If, Loop, WaveLoop, Sync, Prefix]


# --- grammar analysis -------------------------------------------------------

def first_set(node: Node | None) -> tuple[frozenset, bool]:
    """The FIRST set of a node (the pcs a lane's next event may have on entering it) and whether it can be empty.

    The replay sends a lane into an If's then-arm, or into another Loop
    iteration, when its next pc is in the arm's or body's FIRST set.
    """
    if node is None:
        return frozenset(), True
    if isinstance(node, Op):
        return frozenset([node.pc]), False
    if isinstance(node, Seq):
        out: set = set()
        for child in node.body:
            f, nullable = first_set(child)
            out |= f
            if not nullable:
                return frozenset(out), False
        return frozenset(out), True
    if isinstance(node, If):
        ft, nt = first_set(node.then)
        fe, ne = first_set(node.orelse)
        return ft | fe, nt or ne
    if isinstance(node, (Loop, WaveLoop)):
        return first_set(node.body)[0], True
    if isinstance(node, Sync):
        return frozenset([node.pc]), True
    if isinstance(node, Prefix):
        return frozenset([node.pc]), False
    raise TypeError(f"not a program node: {node!r}")


def _check(node: Node | None, follow: frozenset, pcs: set, where: str) -> None:
    """Recursively check the LL(1) conditions, given the FOLLOW set of ``node``."""
    if node is None:
        return
    if isinstance(node, Op):
        if node.pc not in pcs:
            raise ValueError(f"{where}: Op({node.pc}) uses a pc the program does not declare")
        return
    if isinstance(node, Seq):
        for i, child in enumerate(node.body):
            rest = Seq(*node.body[i + 1:])
            f_rest, n_rest = first_set(rest)
            _check(child, f_rest | (follow if n_rest else frozenset()), pcs, f"{where}.{i}")
        return
    if isinstance(node, If):
        ft, nt = first_set(node.then)
        fe, ne = first_set(node.orelse)
        if nt:
            raise ValueError(f"{where}: the then-arm of an If can be empty, so lanes taking it cannot be told apart")
        if ft & fe:
            raise ValueError(f"{where}: both arms of an If can start with pc {sorted(ft & fe)}")
        if ne and ft & follow:
            raise ValueError(f"{where}: the then-arm of an If starts with pc {sorted(ft & follow)}, "
                             "which can also follow the If")
        _check(node.then, follow, pcs, f"{where}.then")
        _check(node.orelse, follow, pcs, f"{where}.else")
        return
    if isinstance(node, (Loop, WaveLoop)):
        kind = type(node).__name__
        head = "a uniform head instruction" if isinstance(node, WaveLoop) else "a head instruction"
        fb, nb = first_set(node.body)
        if nb:
            raise ValueError(f"{where}: a {kind} body can be empty; give it {head}")
        if fb & follow:
            raise ValueError(f"{where}: a {kind} body starts with pc {sorted(fb & follow)}, "
                             "which can also follow the loop")
        _check(node.body, follow | fb, pcs, f"{where}.body")
        return
    if isinstance(node, Sync):
        if node.pc not in pcs:
            raise ValueError(f"{where}: Sync({node.pc}) uses a pc the program does not declare")
        if node.pc in follow:
            raise ValueError(f"{where}: Sync({node.pc}) can also be followed by pc {node.pc}")
        _check(node.then, follow, pcs, f"{where}.then")
        return
    if isinstance(node, Prefix):
        if node.pc not in pcs:
            raise ValueError(f"{where}: Prefix({node.pc}) uses a pc the program does not declare")
        _check(node.then, follow, pcs, f"{where}.then")
        return
    raise TypeError(f"{where}: not a program node: {node!r}")


def _check_uniform(node, by_pc: dict, where: str, in_wave_loop: bool) -> None:
    """Uniform instructions and Sync nodes belong to wave loops; a wave loop starts with a uniform Op."""
    if node is None:
        return
    if isinstance(node, Op):
        if by_pc[node.pc].uniform and not in_wave_loop:
            raise ValueError(f"{where}: uniform instruction {by_pc[node.pc].name} outside a WaveLoop")
    elif isinstance(node, Seq):
        for c in node.body:
            _check_uniform(c, by_pc, where, in_wave_loop)
    elif isinstance(node, If):
        _check_uniform(node.then, by_pc, where, in_wave_loop)
        _check_uniform(node.orelse, by_pc, where, in_wave_loop)
    elif isinstance(node, Loop):
        _check_uniform(node.body, by_pc, where, in_wave_loop)
    elif isinstance(node, WaveLoop):
        head = node.body
        while isinstance(head, Seq) and head.body:
            head = head.body[0]
        if not (isinstance(head, Op) and by_pc[head.pc].uniform):
            raise ValueError(f"{where}: a WaveLoop body must start with a uniform Op (its loop head)")
        _check_uniform(node.body, by_pc, where, True)
    elif isinstance(node, Prefix):
        if not in_wave_loop:
            raise ValueError(f"{where}: Prefix({node.pc}) outside a WaveLoop")
        if by_pc[node.pc].kind != Kind.MARKER or not by_pc[node.pc].uniform:
            raise ValueError(f"{where}: Prefix({node.pc}) needs a uniform MARKER instruction")
        _check_uniform(node.then, by_pc, where, True)
    elif isinstance(node, Sync):
        if not in_wave_loop:
            raise ValueError(f"{where}: Sync({node.pc}) outside a WaveLoop")
        if by_pc[node.pc].kind != Kind.MARKER or by_pc[node.pc].uniform:
            raise ValueError(f"{where}: Sync({node.pc}) needs a per-lane MARKER instruction")
        _check_uniform(node.then, by_pc, where, True)


def _node_to_json(node: Node | None):
    if node is None:
        return None
    if isinstance(node, Op):
        return ["op", node.pc]
    if isinstance(node, Seq):
        return ["seq", [_node_to_json(c) for c in node.body]]
    if isinstance(node, If):
        return ["if", _node_to_json(node.then), _node_to_json(node.orelse)]
    if isinstance(node, Loop):
        return ["loop", _node_to_json(node.body)]
    if isinstance(node, WaveLoop):
        return ["waveloop", _node_to_json(node.body)]
    if isinstance(node, Sync):
        return ["sync", node.pc, _node_to_json(node.then)]
    if isinstance(node, Prefix):
        return ["prefix", node.pc, _node_to_json(node.then)]
    raise TypeError(f"not a program node: {node!r}")


def _node_from_json(obj) -> Node | None:
    if obj is None:
        return None
    if not isinstance(obj, list) or not obj:
        raise ValueError(f"program body: malformed node {obj!r}")
    tag = obj[0]
    if tag == "op":
        return Op(int(obj[1]))
    if tag == "seq":
        return Seq(*[_node_from_json(c) for c in obj[1]])
    if tag == "if":
        return If(_node_from_json(obj[1]), _node_from_json(obj[2]))
    if tag == "loop":
        return Loop(_node_from_json(obj[1]))
    if tag == "waveloop":
        return WaveLoop(_node_from_json(obj[1]))
    if tag == "sync":
        return Sync(int(obj[1]), _node_from_json(obj[2]))
    if tag == "prefix":
        return Prefix(int(obj[1]), _node_from_json(obj[2]))
    raise ValueError(f"program body: unknown node tag {tag!r}")


@dataclass(frozen=True)
class Program:
    """A variant's declared program: its instructions and structured control flow.

    Attributes:
        name: the variant's name.
        instrs: every instruction the variant can trace, by pc.
        body: the control structure (nodes of :class:`Op`, :class:`Seq`,
            :class:`If`, :class:`Loop`).
        vgprs_per_lane: vector registers a lane of the kernel uses (occupancy).
        lds_bytes_per_wave: LDS the kernel allocates per wavefront (occupancy).
        waves_per_workgroup: wavefronts that share one LDS allocation.
        sgprs_per_wave: scalar registers a wave uses (occupancy; 0 = unknown,
            no SGPR limit), e.g. the compiler's NumSgprs.
        scratch_bytes_per_lane: private (scratch) memory a lane uses, e.g. the
            compiler's ScratchSize (0 = none or unknown); informational.
        provenance: where the resources and instruction costs come from
            (compiler and version, the rendering and its hash); "" if declared.
    """

    name: str
    instrs: tuple
    body: Node
    vgprs_per_lane: int = 64
    lds_bytes_per_wave: int = 0
    waves_per_workgroup: int = 1
    sgprs_per_wave: int = 0
    scratch_bytes_per_lane: int = 0
    provenance: str = ""
    _by_pc: dict = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        instrs = tuple(self.instrs)
        object.__setattr__(self, "instrs", instrs)
        by_pc: dict = {}
        for ins in instrs:
            if ins.pc in by_pc:
                raise ValueError(f"Program {self.name}: pc {ins.pc} is declared twice")
            by_pc[ins.pc] = ins
        names = [i.name for i in instrs]
        if len(set(names)) != len(names):
            raise ValueError(f"Program {self.name}: instruction names must be unique")
        object.__setattr__(self, "_by_pc", by_pc)
        if self.vgprs_per_lane < 1 or self.lds_bytes_per_wave < 0 or self.waves_per_workgroup < 1:
            raise ValueError(f"Program {self.name}: vgprs_per_lane >= 1, lds_bytes_per_wave >= 0 "
                             "and waves_per_workgroup >= 1 are required")
        if self.sgprs_per_wave < 0 or self.scratch_bytes_per_lane < 0:
            raise ValueError(f"Program {self.name}: sgprs_per_wave and scratch_bytes_per_lane must be >= 0")
        for ins in instrs:
            for p in ins.waits_for or ():
                if p not in by_pc or by_pc[p].kind not in (Kind.LOAD, Kind.ATOMIC):
                    raise ValueError(f"Program {self.name}: {ins.name} waits for pc {p}, "
                                     "which is not a load or atomic of the program")
        _check(self.body, frozenset(), set(by_pc), self.name)
        _check_uniform(self.body, by_pc, self.name, False)

    def instr(self, pc: int) -> Instr:
        """The instruction with this pc."""
        try:
            return self._by_pc[pc]
        except KeyError:
            raise KeyError(f"Program {self.name} declares no pc {pc}") from None

    def pc(self, name: str) -> int:
        """The pc of the instruction with this name."""
        for ins in self.instrs:
            if ins.name == name:
                return ins.pc
        raise KeyError(f"Program {self.name} declares no instruction {name!r}")

    def table(self, column: str):
        """A numpy lookup table indexed by pc (``size``, ``space``, ``kind``, ``valu_ops``)."""
        import numpy as np

        dtypes = {"size": np.uint16, "space": np.uint8, "kind": np.uint8, "valu_ops": np.uint16}
        out = np.zeros(MAX_PCS, dtype=dtypes[column])
        for ins in self.instrs:
            out[ins.pc] = int(getattr(ins, column))
        return out

    def with_costs(self, regions: dict, provenance: str = "") -> "Program":
        """This program with each instruction's compiled :class:`Cost` (see :meth:`Cost.from_region`).

        ``regions`` maps an instruction name to its compiled region (a row of
        ``kernels/resources.toml``); ``ENTRY``, the kernel's code before its
        first access, is added to the issue part of the body's first
        instruction and ``END``, after its last, to that of its last (each
        issued once a wave). An instruction without a region (a marker whose
        statement compiled to nothing) costs nothing: its code is in the
        regions around it. Without regions (a rendering without RT_PC anchors)
        the instructions keep no cost, and only the provenance is set.

        Raises:
            ValueError: a region names no instruction of the program.
        """
        if not regions:
            return dataclasses.replace(self, provenance=provenance or self.provenance)
        names = {i.name for i in self.instrs}
        unknown = sorted(set(regions) - names - {"ENTRY", "END"})
        if unknown:
            raise ValueError(f"Program {self.name}: the compiled kernel has regions of {', '.join(unknown)}, which "
                             "the program does not declare (a rendering's RT_PC names a pc of the program)")
        costs = {i.name: Cost.from_region(regions[i.name], i.kind in (Kind.LOAD, Kind.ATOMIC))
                 if i.name in regions else Cost() for i in self.instrs}
        ops = _ops_in_order(self.body)
        if ops:
            first, last = self.instr(ops[0]).name, self.instr(ops[-1]).name
            if "ENTRY" in regions:
                costs[first] = costs[first].plus(Cost.from_region(regions["ENTRY"], False))
            if "END" in regions:
                costs[last] = costs[last].plus(Cost.from_region(regions["END"], False))
        instrs = tuple(dataclasses.replace(i, cost=costs[i.name]) for i in self.instrs)
        return dataclasses.replace(self, instrs=instrs, provenance=provenance or self.provenance)

    def to_dict(self) -> dict:
        d = {"name": self.name, "instrs": [i.to_dict() for i in self.instrs],
             "body": _node_to_json(self.body), "vgprs_per_lane": self.vgprs_per_lane,
             "lds_bytes_per_wave": self.lds_bytes_per_wave,
             "waves_per_workgroup": self.waves_per_workgroup, "sgprs_per_wave": self.sgprs_per_wave,
             "scratch_bytes_per_lane": self.scratch_bytes_per_lane}
        if self.provenance:
            d["provenance"] = self.provenance
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Program":
        try:
            return cls(name=str(d["name"]), instrs=tuple(Instr.from_dict(i) for i in d["instrs"]),
                       body=_node_from_json(d["body"]), vgprs_per_lane=int(d.get("vgprs_per_lane", 64)),
                       lds_bytes_per_wave=int(d.get("lds_bytes_per_wave", 0)),
                       waves_per_workgroup=int(d.get("waves_per_workgroup", 1)),
                       sgprs_per_wave=int(d.get("sgprs_per_wave", 0)),
                       scratch_bytes_per_lane=int(d.get("scratch_bytes_per_lane", 0)),
                       provenance=str(d.get("provenance", "")))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed program description: {exc}") from None


def scale_instructions(program: Program, factor: float) -> Program:
    """``program`` with every instruction's compiled instruction counts (or declared VALU work) times ``factor``.

    The sensitivity run's variation of the instruction counts; the round trips
    and the texture-addresser passes (properties of the memory access) stay.
    """
    if not factor >= 0:
        raise ValueError(f"scale_instructions: factor must be >= 0, got {factor!r}")
    instrs = []
    for i in program.instrs:
        if i.cost is not None:
            instrs.append(dataclasses.replace(i, cost=i.cost.scaled(factor)))
        else:
            instrs.append(dataclasses.replace(i, valu_ops=int(round(i.valu_ops * factor))))
    return dataclasses.replace(program, instrs=tuple(instrs))


def _ops_in_order(node) -> list:
    """The pcs of a body's Ops in the order written (depth first)."""
    if node is None:
        return []
    if isinstance(node, Op):
        return [node.pc]
    if isinstance(node, Seq):
        return [p for c in node.body for p in _ops_in_order(c)]
    if isinstance(node, If):
        return _ops_in_order(node.then) + _ops_in_order(node.orelse)
    if isinstance(node, (Loop, WaveLoop)):
        return _ops_in_order(node.body)
    if isinstance(node, (Sync, Prefix)):
        return [node.pc] + _ops_in_order(node.then)
    raise TypeError(f"not a program node: {node!r}")


def instrs(*items: Iterable) -> tuple:
    """Build an instruction tuple from ``(pc, name, kind, space, size, valu_ops)`` rows."""
    return tuple(Instr(*row) for row in items)
