"""SIMT wavefront replay: per-lane traces -> the wave instructions a GCN GPU issues.

A wavefront is ``wave_size`` (64 on GCN) consecutive lanes. GCN runs
structured control flow on all lanes at once and masks lanes off with the EXEC
register: an ``if`` runs its then-arm with the lanes that took it and its
else-arm with the others, skipping an arm no lane takes (``s_cbranch_execz``);
a loop repeats while any lane still wants an iteration, the lanes that left
waiting at its end (AMD, "Graphics Core Next Architecture, Generation 3"
ISA reference guide, 2016, sec. 3.4 "Program Control" and sec. 4 "Program
Flow Control"). :func:`replay` reproduces that from the variant's declared
:class:`~cachemodel.program.Program` and each lane's trace:

* the wave starts with EXEC = its lanes that exist and have at least one
  event (a lane with no event at all never issued a traced instruction, as a
  lane that returns at kernel entry; it stays inactive);
* ``Op(pc)`` issues one wave instruction with the current EXEC (none when EXEC
  is empty); every active lane must have ``pc`` as its next event and consumes
  it;
* ``If(then, orelse)`` runs ``then`` with the lanes whose next pc is in
  FIRST(then), then ``orelse`` with the rest, and restores EXEC;
* ``Loop(body)`` repeats ``body`` with the lanes of its entry EXEC whose next
  pc is in FIRST(body) until there are none;
* ``WaveLoop(body)`` (cooperative kernels) repeats ``body`` with its entry
  EXEC while the entry's first lane (the wave's leader) has a next pc in
  FIRST(body); each iteration advances the wave's iteration clock;
* a uniform instruction (``Instr.uniform``) consumes one event of the leader
  (the first lane of EXEC) and issues one wave instruction with all of EXEC
  active (its mask and ``winstr_active``), whose one event stands for every
  lane: a scalar load, an LDS read of one address, a barrier;
* ``Prefix(pc, then)`` consumes the leader's uniform ``pc`` event, issues it
  with all of EXEC, and runs ``then`` with the lanes of EXEC among the wave's
  first ``n`` (``n`` = that event's address; lanes are counted from the wave's
  first lane): ``if (lane < count)`` with a wave-uniform count;
* ``Sync(pc, then)`` takes the lanes of EXEC whose next event is ``pc`` with
  address equal to the current iteration's clock value, issues the marker
  with them and runs ``then`` with them: a lane's work in a later iteration
  waits for that iteration, so no lane is ever merged into the wrong one;
* at the end every lane must have consumed all of its events.

A trace that does not follow its program raises :class:`ReplayError`.

The replay is native: the program tree is compiled once to a flat bytecode
with an explicit stack of EXEC masks (:func:`compile_program`), and one Warp
CPU kernel runs it, one thread walking the waves in order (a CPU launch runs
serially on one core anyway). It keeps each wave's state (per-pc lane masks,
lane cursors, the mask stack) in fixed-size local vectors, visits only the
active lanes of each instruction (the set bits of EXEC), and writes the wave
instructions densely into buffers sized for the most there can be (a wave
instruction has at least one active lane, so no more than there are events):
no packing pass, and the unused tail is never touched. A chunk of whole waves
(:meth:`Events.lanes`) replays to exactly the corresponding part of the whole
replay, see :func:`iter_replay` and :meth:`ReplayResult.concatenate`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Iterator

import numpy as np
import warp as wp

from ._warp import cpu_array
from .program import MAX_PCS, If, Loop, Op, Prefix, Program, Seq, Sync, WaveLoop, first_set
from .trace import Events

#: Lanes in a GCN wavefront (AMD GCN3 ISA guide, sec. 1 "Introduction": 64 work-items a wavefront).
DEFAULT_WAVE_SIZE = 64

#: EXEC is a 64-bit register, so the native replay keeps a lane mask in one uint64.
MAX_WAVE_SIZE = 64

#: Mask-stack slots a compiled program may use (an If takes 2, a Loop 1).
MAX_STACK_SLOTS = 64

# Bytecode opcodes. Each bytecode row is (opcode, arg); IF and LOOP_TEST also carry a pc mask.
OP_EXEC = 0  # arg: pc. Issue a wave instruction with EXEC.
OP_IF = 1  # arg: jump target when no lane takes the then-arm; mask: FIRST(then).
OP_ELSE = 2  # arg: END_IF index. EXEC = lanes that did not take the then-arm.
OP_END_IF = 3  # restore EXEC from before the IF.
OP_LOOP_BEGIN = 4  # remember the loop's entry EXEC.
OP_LOOP_TEST = 5  # arg: LOOP_END index; mask: FIRST(body).
OP_LOOP_BACK = 6  # arg: LOOP_TEST index.
OP_LOOP_END = 7  # restore the loop's entry EXEC.
OP_HALT = 8
OP_UEXEC = 9  # arg: pc. A uniform instruction: the leader's event, issued with all of EXEC.
OP_SYNC = 10  # arg: END_IF index; mask: 1 << pc. EXEC = lanes at (pc, addr == clock - 1).
OP_WLOOP_TEST = 11  # arg: LOOP_END index; mask: FIRST(body). Iterate while the leader wants to.
OP_PREFIX = 12  # arg: END_IF index; mask: 1 << pc. The leader's event gives n: EXEC = first n lanes.

_OPNAMES = ["EXEC", "IF", "ELSE", "END_IF", "LOOP_BEGIN", "LOOP_TEST", "LOOP_BACK", "LOOP_END", "HALT", "UEXEC",
            "SYNC", "WLOOP_TEST", "PREFIX"]

# Error codes the kernel writes.
ERR_WRONG_PC = 1  # an active lane's next event has another pc than the Op
ERR_LANE_ENDED = 2  # an active lane has no event left for the Op
ERR_LEFTOVER = 3  # a lane has events left when the program ends

_NO_PC = -1  # a lane's "next pc" once its events are used up


class ReplayError(ValueError):
    """A trace that does not follow its program (a lane's events do not match the control tree)."""


# --- compiler ------------------------------------------------------------------


@dataclass(frozen=True)
class Bytecode:
    """A program's control tree compiled for the native replay.

    Attributes:
        code: (n, 2) int32 rows ``(opcode, arg)``.
        mask: (n,) uint64 pc masks (FIRST sets) for IF and LOOP_TEST rows, else 0.
        stack_slots: mask-stack slots the program needs (nesting depth).
    """

    code: np.ndarray
    mask: np.ndarray
    stack_slots: int

    def listing(self) -> str:
        """A readable disassembly, one row a line (for debugging and error reports)."""
        rows = []
        for i, (op, arg) in enumerate(self.code):
            extra = (f" mask={int(self.mask[i]):#x}" if op in (OP_IF, OP_LOOP_TEST, OP_SYNC, OP_WLOOP_TEST, OP_PREFIX)
                     else "")
            rows.append(f"{i:4d} {_OPNAMES[op]:<10} {arg}{extra}")
        return "\n".join(rows)


def _pc_mask(pcs) -> int:
    m = 0
    for pc in pcs:
        m |= 1 << pc
    return m


@functools.lru_cache(maxsize=64)
def compile_program(program: Program) -> Bytecode:
    """Compile a program's control tree to the replay's bytecode.

    Args:
        program: a validated program (its pcs are < 64, so FIRST sets fit a uint64).

    Returns:
        The bytecode.

    Raises:
        ValueError: the program nests deeper than :data:`MAX_STACK_SLOTS` allows.
    """
    code: list[list[int]] = []
    masks: list[int] = []

    def emit(op: int, arg: int = 0, mask: int = 0) -> int:
        code.append([op, arg])
        masks.append(mask)
        return len(code) - 1

    def walk(node, depth: int) -> int:
        """Emit ``node``; returns the deepest stack use inside it."""
        if node is None:
            return depth
        if isinstance(node, Op):
            emit(OP_UEXEC if program.instr(node.pc).uniform else OP_EXEC, node.pc)
            return depth
        if isinstance(node, (Sync, Prefix)):
            i_guard = emit(OP_SYNC if isinstance(node, Sync) else OP_PREFIX, 0, 1 << node.pc)
            deepest = walk(node.then, depth + 2)
            code[i_guard][1] = emit(OP_END_IF)
            return deepest
        if isinstance(node, (Loop, WaveLoop)):
            emit(OP_LOOP_BEGIN)
            i_test = emit(OP_WLOOP_TEST if isinstance(node, WaveLoop) else OP_LOOP_TEST, 0,
                          _pc_mask(first_set(node.body)[0]))
            deepest = walk(node.body, depth + 1)
            emit(OP_LOOP_BACK, i_test)
            code[i_test][1] = emit(OP_LOOP_END)
            return deepest
        if isinstance(node, Seq):
            return max([walk(c, depth) for c in node.body], default=depth)
        if isinstance(node, If):
            i_if = emit(OP_IF, 0, _pc_mask(first_set(node.then)[0]))
            deepest = walk(node.then, depth + 2)
            if node.orelse is not None:
                i_else = emit(OP_ELSE)
                code[i_if][1] = i_else
                deepest = max(deepest, walk(node.orelse, depth + 2))
                i_end = emit(OP_END_IF)
                code[i_else][1] = i_end
            else:
                i_end = emit(OP_END_IF)
                code[i_if][1] = i_end
            return deepest
        raise TypeError(f"not a program node: {node!r}")

    slots = walk(program.body, 0)
    emit(OP_HALT)
    if slots > MAX_STACK_SLOTS:
        raise ValueError(f"Program {program.name}: its control flow nests too deep for the replay "
                         f"({slots} mask-stack slots, at most {MAX_STACK_SLOTS}; an If takes 2, a Loop 1)")
    mask = np.array(masks, dtype=np.uint64)
    return Bytecode(code=np.array(code, dtype=np.int32).reshape(-1, 2), mask=mask, stack_slots=max(slots, 1))


# --- native kernels ----------------------------------------------------------------------


# Per wave the kernel keeps, for every pc, the mask of lanes whose next event has that pc
# (slots 0..63), plus the lanes whose events are used up and those whose next pc is
# undeclared (>= 64). Branch decisions are then an OR over the few pcs of a FIRST set.
_AT_ENDED = 64
_AT_UNDECLARED = 65
_AT_SLOTS = 66

# The wave's state lives in fixed-size local vectors, not in arrays: the compiler then knows
# that the stores of the outputs cannot change it, and keeps it in L1 without reloads. A wp.func
# takes vectors by value, so one that issued an instruction and advanced its lanes would have to
# copy the state in and out (measured on bench/bench_replay.py: 3x slower; the state in arrays
# instead: 1.24x). The kernel therefore writes that block once, after the branches of the
# opcodes that consume events have chosen its masks.
_LaneMasks = wp.types.vector(length=_AT_SLOTS, dtype=wp.uint64)
_LaneCursors = wp.types.vector(length=MAX_WAVE_SIZE, dtype=wp.int64)
_MaskStack = wp.types.vector(length=MAX_STACK_SLOTS, dtype=wp.uint64)


# The fields of the error record the kernel writes, in this order (see _report).
_ERR_FIELDS = ("code", "lane", "event", "expected", "found", "wave")


@wp.func
def _slot(ev_pc: wp.array(dtype=wp.uint16), c: wp.int64, e: wp.int64) -> int:
    # The at-slot of a lane whose next event is c and whose events end before e.
    s = int(_AT_ENDED)
    if c < e:
        s = wp.min(int(ev_pc[c]), int(_AT_UNDECLARED))
    return s


@wp.func
def _report(err: wp.array(dtype=wp.int64), code: wp.int64, lane: int, event: wp.int64, expected: int,
            found: wp.int64, w: int):
    # The error record, fields in the order of _ERR_FIELDS.
    err[0] = code
    err[1] = wp.int64(lane)
    err[2] = event
    err[3] = wp.int64(expected)
    err[4] = found
    err[5] = wp.int64(w)


@wp.func
def _mismatch(err: wp.array(dtype=wp.int64), ev_pc: wp.array(dtype=wp.uint16), lane: int, c: wp.int64,
              e: wp.int64, expected: int, w: int):
    # An active lane whose next event is not the expected pc: another pc, or none left.
    p = wp.int64(_NO_PC)
    if c < e:
        p = wp.int64(ev_pc[c])
    _report(err, wp.where(p == wp.int64(_NO_PC), wp.int64(ERR_LANE_ENDED), wp.int64(ERR_WRONG_PC)), lane, c,
            expected, p, w)


@wp.kernel(enable_backward=False)
def _replay_kernel(
    code: wp.array2d(dtype=wp.int32),
    code_mask: wp.array(dtype=wp.uint64),
    ev_pc: wp.array(dtype=wp.uint16),
    ev_addr: wp.array(dtype=wp.uint64),
    lane_off: wp.array(dtype=wp.int64),
    n_lanes: int,
    wave_size: int,
    out_wave: wp.array(dtype=wp.int32),
    out_pc: wp.array(dtype=wp.uint16),
    out_mask: wp.array(dtype=wp.uint64),
    out_active: wp.array(dtype=wp.uint8),
    out_evstart: wp.array(dtype=wp.int64),
    lane_event: wp.array(dtype=wp.int64),
    wave_start: wp.array(dtype=wp.int64),
    wave_loops: wp.array(dtype=wp.int64),
    err: wp.array(dtype=wp.int64),
):
    # One thread replays all waves in order and writes their instructions densely: Warp runs a
    # CPU launch serially on one core anyway, and this way no packing pass is needed after it,
    # the outputs' unused tail is never touched, and the first error found is the first wave's.
    n_waves = wave_start.shape[0] - 1
    k = int(0)  # next instruction
    pos = wp.int64(0)  # next lane_event position: waves' events follow each other
    for w in range(n_waves):
        lane0 = w * wave_size
        nl = wp.min(wave_size, n_lanes - lane0)
        at = _LaneMasks()
        cur = _LaneCursors()
        end = _LaneCursors()
        for i in range(nl):
            c = lane_off[lane0 + i]
            e = lane_off[lane0 + i + 1]
            cur[i] = c
            end[i] = e
            s = _slot(ev_pc, c, e)
            at[s] = at[s] | (wp.uint64(1) << wp.uint64(i))
        wave_lanes = wp.uint64(0xFFFFFFFFFFFFFFFF)
        if nl < 64:
            wave_lanes = (wp.uint64(1) << wp.uint64(nl)) - wp.uint64(1)
        exec_mask = wave_lanes & ~at[_AT_ENDED]
        wave_start[w] = wp.int64(k)
        stack = _MaskStack()
        sp = int(0)
        loops = wp.int64(0)
        clock = wp.int64(0)  # wave-loop iterations started (the iteration clock of Sync)
        ip = int(0)
        op = code[0, 0]
        while op != OP_HALT:
            arg = code[ip, 1]
            # an instruction issued with EXEC = issue (none if 0), at which the lanes of take
            # consume their next event (of pc)
            issue = wp.uint64(0)
            take = wp.uint64(0)
            pc = arg
            # a two-way branch (Sync, Prefix, If) sets branch and the lanes that enter its body
            branch = int(0)
            enter = wp.uint64(0)
            if op == OP_EXEC:
                ip = ip + 1
                if exec_mask != wp.uint64(0):
                    bad = exec_mask & ~at[arg]
                    if bad != wp.uint64(0):
                        i = wp.bit_count((bad & (wp.uint64(0) - bad)) - wp.uint64(1))
                        _mismatch(err, ev_pc, lane0 + i, cur[i], end[i], arg, w)
                        return
                    issue = exec_mask
                    take = exec_mask
            elif op == OP_UEXEC:
                # the leader's event stands for all of EXEC
                ip = ip + 1
                if exec_mask != wp.uint64(0):
                    low = exec_mask & (wp.uint64(0) - exec_mask)
                    if (at[arg] & low) == wp.uint64(0):
                        i = wp.bit_count(low - wp.uint64(1))
                        _mismatch(err, ev_pc, lane0 + i, cur[i], end[i], arg, w)
                        return
                    issue = exec_mask
                    take = low
            elif op == OP_SYNC:
                # lanes whose next event is the marker, stamped with this iteration's clock
                pc = wp.bit_count(code_mask[ip] - wp.uint64(1))
                m = exec_mask & at[pc]
                while m != wp.uint64(0):
                    low = m & (wp.uint64(0) - m)
                    i = wp.bit_count(low - wp.uint64(1))
                    if wp.int64(ev_addr[cur[i]]) == clock - wp.int64(1):
                        take = take | low
                    m = m ^ low
                issue = take
                branch = 1
                enter = take
            elif op == OP_PREFIX:
                # the leader's event gives n: the body runs with the lanes of EXEC among the wave's first n
                pc = wp.bit_count(code_mask[ip] - wp.uint64(1))
                inner = wp.uint64(0)
                if exec_mask != wp.uint64(0):
                    low = exec_mask & (wp.uint64(0) - exec_mask)
                    i = wp.bit_count(low - wp.uint64(1))
                    if (at[pc] & low) == wp.uint64(0):
                        _mismatch(err, ev_pc, lane0 + i, cur[i], end[i], pc, w)
                        return
                    n_first = ev_addr[cur[i]]
                    first = wp.uint64(0xFFFFFFFFFFFFFFFF)
                    if n_first < wp.uint64(64):
                        first = (wp.uint64(1) << n_first) - wp.uint64(1)
                    inner = exec_mask & first
                    issue = exec_mask
                    take = low
                branch = 1
                enter = inner
            elif op == OP_IF or op == OP_LOOP_TEST or op == OP_WLOOP_TEST:
                # The lanes whose next pc is in the row's FIRST set.
                taking = wp.uint64(0)
                pcs = code_mask[ip]
                while pcs != wp.uint64(0):
                    low = pcs & (wp.uint64(0) - pcs)
                    taking = taking | at[wp.bit_count(low - wp.uint64(1))]
                    pcs = pcs ^ low
                if op == OP_IF:
                    branch = 1
                    enter = exec_mask & taking
                elif op == OP_LOOP_TEST:
                    exec_mask = stack[sp - 1] & taking
                    if exec_mask != wp.uint64(0):
                        loops = loops + wp.int64(1)
                        ip = ip + 1
                    else:
                        ip = arg
                else:
                    # a wave loop iterates while the entry's leader wants to
                    entry = stack[sp - 1]
                    lead = entry & (wp.uint64(0) - entry)
                    if lead != wp.uint64(0) and (taking & lead) != wp.uint64(0):
                        exec_mask = entry
                        loops = loops + wp.int64(1)
                        clock = clock + wp.int64(1)
                        ip = ip + 1
                    else:
                        exec_mask = wp.uint64(0)
                        ip = arg
            elif op == OP_ELSE:
                exec_mask = stack[sp - 1]
                if exec_mask != wp.uint64(0):
                    ip = ip + 1
                else:
                    ip = arg
            elif op == OP_END_IF:
                exec_mask = stack[sp - 2]
                sp = sp - 2
                ip = ip + 1
            elif op == OP_LOOP_BEGIN:
                stack[sp] = exec_mask
                sp = sp + 1
                ip = ip + 1
            elif op == OP_LOOP_BACK:
                ip = arg
            else:  # OP_LOOP_END
                exec_mask = stack[sp - 1]
                sp = sp - 1
                ip = ip + 1
            if branch != 0:
                # push EXEC and the lanes that do not enter; run the body with those that do, or skip
                # it (to its end, arg) when none does
                stack[sp] = exec_mask
                stack[sp + 1] = exec_mask & ~enter
                sp = sp + 2
                if enter != wp.uint64(0):
                    exec_mask = enter
                    ip = ip + 1
                else:
                    ip = arg
            if issue != wp.uint64(0):
                # issue the instruction; each lane of take consumes its next event, in lane order,
                # and is filed under the pc of the event after it
                out_wave[k] = wp.int32(w)
                out_pc[k] = wp.uint16(pc)
                out_mask[k] = issue
                out_active[k] = wp.uint8(wp.bit_count(issue))
                out_evstart[k] = pos
                k = k + 1
                at[pc] = at[pc] & ~take
                m = take
                while m != wp.uint64(0):
                    low = m & (wp.uint64(0) - m)
                    i = wp.bit_count(low - wp.uint64(1))
                    c = cur[i]
                    lane_event[pos] = c
                    pos = pos + wp.int64(1)
                    c = c + wp.int64(1)
                    cur[i] = c
                    s = _slot(ev_pc, c, end[i])
                    at[s] = at[s] | low
                    m = m ^ low
            op = code[ip, 0]
        left = wave_lanes & ~at[_AT_ENDED]
        if left != wp.uint64(0):
            i = wp.bit_count((left & (wp.uint64(0) - left)) - wp.uint64(1))
            _report(err, wp.int64(ERR_LEFTOVER), lane0 + i, cur[i], _NO_PC, wp.int64(ev_pc[cur[i]]), w)
            return
        wave_loops[w] = loops
    wave_start[n_waves] = wp.int64(k)
    out_evstart[k] = pos


#: BVH depths the statistics distinguish: the trace's depth field is a uint8.
N_DEPTHS = 256

_DepthCounts = wp.types.vector(length=N_DEPTHS, dtype=wp.int64)


@wp.kernel(enable_backward=False)
def _depth_kernel(
    evstart: wp.array(dtype=wp.int64),
    winstr_pc: wp.array(dtype=wp.uint16),
    uniform_pc: wp.array(dtype=wp.uint8),
    lane_event: wp.array(dtype=wp.int64),
    depth: wp.array(dtype=wp.uint8),
    lane_count: wp.array(dtype=wp.int64),
    instr_count: wp.array(dtype=wp.int64),
):
    # One thread, instructions in order: every event of a lane instruction is in exactly one
    # instruction, so counting the events met on the way is the per-depth histogram of the
    # lanes' own work. A depth's stamp is the last instruction that counted it (a branch-free
    # "first time in this instruction"). Wave-uniform instructions (one event standing for
    # the whole wave) are left out: they are no lane's work (ReplayResult.simd_efficiency).
    lanes = _DepthCounts()
    instrs = _DepthCounts()
    stamp = _DepthCounts()
    for d in range(N_DEPTHS):
        stamp[d] = wp.int64(-1)
    # (while loops over int64 indices: Warp's range() loops compile to slower code.)
    n_k = evstart.shape[0] - 1
    k = wp.int64(0)
    p = evstart[0]
    while k < wp.int64(n_k):
        end = evstart[k + wp.int64(1)]
        if uniform_pc[int(winstr_pc[k])] != wp.uint8(0):
            p = end
        while p < end:
            d = int(depth[lane_event[p]])
            lanes[d] = lanes[d] + wp.int64(1)
            instrs[d] = instrs[d] + wp.where(stamp[d] != k, wp.int64(1), wp.int64(0))
            stamp[d] = k
            p = p + wp.int64(1)
        k = k + wp.int64(1)
    for d in range(N_DEPTHS):
        lane_count[d] = lanes[d]
        instr_count[d] = instrs[d]


# --- result ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ReplayResult:
    """The wave instructions of a replayed trace: the contract with the memory model.

    Wave instructions of all waves are concatenated in wave order, each wave's
    in issue order; ``K`` is their number, ``E`` the number of events.

    Attributes:
        n_waves: waves replayed, ``ceil(n_lanes / wave_size)``.
        wave_size: lanes per wave (64 on GCN).
        n_lanes: lanes of the replayed events (the last wave may be partial).
        winstr_wave: (K,) int32, the wave that issued instruction k.
        winstr_pc: (K,) uint16, its static instruction.
        winstr_mask: (K,) uint64, its EXEC mask: bit i = lane ``wave * wave_size + i`` active.
        winstr_active: (K,) uint8, active lanes (popcount of the mask, >= 1).
        winstr_event_start: (K+1,) int64, instruction k's active lanes' events are
            ``lane_event[winstr_event_start[k]:winstr_event_start[k+1]]``.
        wave_winstr_start: (n_waves+1,) int64, wave w's instructions are
            ``wave_winstr_start[w]:wave_winstr_start[w+1]``.
        lane_event: (E,) int64, event indices (into the replayed Events arrays) of
            each instruction's active lanes in ascending lane order (a uniform
            instruction has one, its leader's, standing for all its lanes); every
            event appears exactly once. Wave w's events are
            ``lane_event[winstr_event_start[wave_winstr_start[w]]:...]``, a
            permutation of its lanes' event range.
        loop_iterations: (n_waves,) int64, loop bodies each wave ran (an iteration
            of any loop with at least one lane: a scalar branch back each).
        uniform_pcs: bit ``pc`` set for each wave-uniform instruction of the program
            (``Instr.uniform``: recorded once per wave, the same work for all its lanes).

    SIMD efficiency counts the lanes' own work only: the *lane instructions*, those
    that are not wave-uniform. A uniform instruction (a scalar or one-address load, a
    loop head, a guard, a barrier) is issued once for the whole wave whatever EXEC
    holds, so counting it with all of EXEC active would report the wave's bookkeeping
    as lane work; its share of the issued instructions is its own figure
    (:meth:`uniform_instruction_share`).
    """

    n_waves: int
    wave_size: int
    n_lanes: int
    winstr_wave: np.ndarray
    winstr_pc: np.ndarray
    winstr_mask: np.ndarray
    winstr_active: np.ndarray
    winstr_event_start: np.ndarray
    wave_winstr_start: np.ndarray
    lane_event: np.ndarray
    loop_iterations: np.ndarray
    uniform_pcs: int = 0

    @property
    def n_trace_events(self) -> int:
        """Events of the replayed trace."""
        return len(self.lane_event)

    @property
    def n_winstr(self) -> int:
        """Wave instructions issued (K)."""
        return len(self.winstr_pc)

    @property
    def n_events(self) -> int:
        """Active lanes summed over the wave instructions (the trace's events unless some are uniform)."""
        return int(self.winstr_active.sum(dtype=np.int64))

    def lane_instructions(self) -> np.ndarray:
        """(K,) bool: the wave instructions that are lane work (not wave-uniform)."""
        uniform = np.array([(self.uniform_pcs >> pc) & 1 for pc in range(MAX_PCS)], bool)
        return ~uniform[self.winstr_pc]

    def simd_efficiency(self) -> float:
        """Active lanes of the lane instructions / (wave_size x their number); NaN if none issued.

        Wave-uniform instructions are left out (see the class docstring).
        """
        lane = self.lane_instructions()
        n = int(np.count_nonzero(lane))
        if n == 0:
            return float("nan")
        return float(self.winstr_active[lane].sum(dtype=np.int64)) / (self.wave_size * n)

    def uniform_instruction_share(self) -> float:
        """Wave-uniform instructions over all issued wave instructions; NaN if none issued."""
        if self.n_winstr == 0:
            return float("nan")
        return 1.0 - float(np.count_nonzero(self.lane_instructions())) / self.n_winstr

    def instructions_by_pc(self) -> dict[int, int]:
        """Wave instructions issued per pc (pcs that issued none are left out)."""
        counts = np.bincount(self.winstr_pc, minlength=MAX_PCS)
        return {int(pc): int(counts[pc]) for pc in np.flatnonzero(counts)}

    def simd_efficiency_by_pc(self) -> dict[int, float]:
        """SIMD efficiency of each pc's wave instructions (pcs that issued none are left out)."""
        counts = np.bincount(self.winstr_pc, minlength=MAX_PCS)
        lanes = np.bincount(self.winstr_pc, weights=self.winstr_active, minlength=MAX_PCS)
        return {int(pc): float(lanes[pc] / (self.wave_size * counts[pc])) for pc in np.flatnonzero(counts)}

    def depth_counts(self, events: Events) -> tuple[np.ndarray, np.ndarray]:
        """Per-depth lane-events and wave instructions, the terms of :meth:`simd_efficiency_by_depth`.

        Args:
            events: the events this result was replayed from.

        Returns:
            ``(lane_events, instructions)``, both (256,) int64: ``lane_events[d]``
            counts the lane instructions' events at depth d; ``instructions[d]``
            counts lane instructions with at least one active lane whose event is
            at depth d (wave-uniform instructions count in neither, as in
            :meth:`simd_efficiency`).
        """
        self.check_events(events)
        lane_events = np.zeros(N_DEPTHS, np.int64)
        instr = np.zeros(N_DEPTHS, np.int64)
        if self.n_winstr:
            uniform = np.array([(self.uniform_pcs >> pc) & 1 for pc in range(MAX_PCS)], np.uint8)
            wp.launch(_depth_kernel, dim=1, device="cpu", inputs=[
                cpu_array(self.winstr_event_start, wp.int64), cpu_array(self.winstr_pc, wp.uint16), cpu_array(uniform, wp.uint8),
                cpu_array(self.lane_event, wp.int64), cpu_array(events.depth, wp.uint8),
                cpu_array(lane_events, wp.int64), cpu_array(instr, wp.int64)])
        return lane_events, instr

    def simd_efficiency_by_depth(self, events: Events) -> dict[int, float]:
        """SIMD efficiency per BVH depth: how full the instructions working at each depth are.

        Definition: for depth d, the active lane-events at depth d divided by
        ``wave_size`` x the lane instructions that carry at least one depth-d
        event (wave-uniform instructions are left out, as in :meth:`simd_efficiency`). An instruction whose lanes are at several depths counts towards
        each of them with the lanes at that depth only, so a depth's value falls
        both when lanes are idle and when the active lanes work at other depths
        (the "leaf thinning" of deep levels). The values therefore do not average
        to :meth:`simd_efficiency`.

        Args:
            events: the events this result was replayed from.

        Returns:
            depth -> efficiency, for the depths that occur.
        """
        lanes, instr = self.depth_counts(events)
        return {int(d): float(lanes[d] / (self.wave_size * instr[d])) for d in np.flatnonzero(instr)}

    def check_events(self, events: Events) -> None:
        """ValueError unless ``events`` are the events this result replayed (as many events and lanes)."""
        if len(events) != self.n_trace_events or events.n_lanes != self.n_lanes:
            raise ValueError(f"these events ({len(events)} events, {events.n_lanes} lanes) are not the ones "
                             f"replayed ({self.n_trace_events} events, {self.n_lanes} lanes)")

    @staticmethod
    def concatenate(parts: list["ReplayResult"]) -> "ReplayResult":
        """Join results of consecutive chunks of whole waves into the result of their union.

        Event indices, waves and offsets are renumbered as in
        :meth:`Events.concatenate` of the chunks' events; the result is identical
        to replaying the whole trace at once.

        Raises:
            ValueError: no parts, mixed wave sizes, or a part other than the last
                with a partial wave.
        """
        if not parts:
            raise ValueError("ReplayResult.concatenate: no parts")
        ws = parts[0].wave_size
        for i, p in enumerate(parts):
            if p.wave_size != ws:
                raise ValueError(f"ReplayResult.concatenate: part {i} has wave size {p.wave_size}, not {ws}")
            if p.uniform_pcs != parts[0].uniform_pcs:
                raise ValueError(f"ReplayResult.concatenate: part {i} is a replay of another program")
            if i < len(parts) - 1 and p.n_lanes != p.n_waves * ws:
                raise ValueError(f"ReplayResult.concatenate: part {i} ends with a partial wave "
                                 f"({p.n_lanes} lanes); only the last part may")
        wave_base = np.cumsum([0] + [p.n_waves for p in parts])
        k_base = np.cumsum([0] + [p.n_winstr for p in parts])
        e_base = np.cumsum([0] + [p.n_trace_events for p in parts])

        return ReplayResult(
            n_waves=int(wave_base[-1]), wave_size=ws, n_lanes=sum(p.n_lanes for p in parts),
            winstr_wave=np.concatenate([p.winstr_wave + np.int32(b) for p, b in zip(parts, wave_base)]),
            winstr_pc=np.concatenate([p.winstr_pc for p in parts]),
            winstr_mask=np.concatenate([p.winstr_mask for p in parts]),
            winstr_active=np.concatenate([p.winstr_active for p in parts]),
            winstr_event_start=np.concatenate([p.winstr_event_start[:-1] + b for p, b in zip(parts, e_base)]
                                              + [np.array([e_base[-1]], np.int64)]),
            wave_winstr_start=np.concatenate([p.wave_winstr_start[:-1] + b for p, b in zip(parts, k_base)]
                                             + [np.array([k_base[-1]], np.int64)]),
            lane_event=np.concatenate([p.lane_event + b for p, b in zip(parts, e_base)]),
            loop_iterations=np.concatenate([p.loop_iterations for p in parts]),
            uniform_pcs=parts[0].uniform_pcs,
        )


def _uniform_pcs(program: Program) -> int:
    """Bit ``pc`` set for each wave-uniform instruction of ``program``."""
    return sum(1 << ins.pc for ins in program.instrs if ins.uniform)


def _pc_name(program: Program, pc: int) -> str:
    if pc == _NO_PC:
        return "the end of the lane's trace"
    try:
        return f"{program.instr(pc).name} (pc {pc})"
    except KeyError:
        return f"undeclared pc {pc}"


def _check_wave_size(wave_size: int) -> None:
    if not isinstance(wave_size, (int, np.integer)) or not 1 <= wave_size <= MAX_WAVE_SIZE:
        raise ValueError(f"wave_size: {wave_size!r} is not an integer in 1..{MAX_WAVE_SIZE}")


def replay(program: Program, events: Events, wave_size: int = DEFAULT_WAVE_SIZE) -> ReplayResult:
    """Replay per-lane events as wavefronts executing ``program`` (see the module docstring).

    Args:
        program: the variant's declared program.
        events: the per-lane events (lane 0 is the first lane of wave 0).
        wave_size: lanes per wave, 1..64.

    Returns:
        The wave instructions; event indices refer to ``events``.

    Raises:
        ReplayError: the events do not follow the program; the message names the
            wave, lane, event index and the expected and found instructions.
        ValueError: a bad ``wave_size``, or a program nested too deeply.
    """
    return _replay(program, events, wave_size, 0, 0)


def _replay(program: Program, events: Events, wave_size: int, first_lane: int, first_event: int) -> ReplayResult:
    """:func:`replay`; errors name lanes and events offset by those of the chunk."""
    _check_wave_size(wave_size)
    bc = compile_program(program)
    n_lanes = events.n_lanes
    n_waves = -(-n_lanes // wave_size)
    n_ev = len(events)
    off = events.lane_offsets()
    if n_waves == 0:
        z = np.zeros(0, np.int64)
        return ReplayResult(n_waves=0, wave_size=wave_size, n_lanes=n_lanes, winstr_wave=np.zeros(0, np.int32),
                            winstr_pc=np.zeros(0, np.uint16), winstr_mask=np.zeros(0, np.uint64),
                            winstr_active=np.zeros(0, np.uint8), winstr_event_start=np.zeros(1, np.int64),
                            wave_winstr_start=np.zeros(1, np.int64), lane_event=z, loop_iterations=z,
                            uniform_pcs=_uniform_pcs(program))
    # A wave instruction has at least one active lane, so there are at most n_ev of them; the
    # kernel fills the buffers from the start and their unused tail is never touched.
    cap = max(n_ev, 1)
    out_wave = np.empty(cap, np.int32)
    out_pc = np.empty(cap, np.uint16)
    out_mask = np.empty(cap, np.uint64)
    out_active = np.empty(cap, np.uint8)
    evstart = np.empty(cap + 1, np.int64)
    lane_event = np.empty(n_ev, np.int64)
    wave_winstr_start = np.empty(n_waves + 1, np.int64)
    wave_loops = np.zeros(n_waves, np.int64)
    err = np.zeros(len(_ERR_FIELDS), np.int64)
    wp.launch(_replay_kernel, dim=1, device="cpu", inputs=[
        cpu_array(bc.code, wp.int32).reshape(bc.code.shape), cpu_array(bc.mask, wp.uint64),
        cpu_array(events.pc, wp.uint16), cpu_array(events.addr, wp.uint64), cpu_array(off, wp.int64),
        n_lanes, wave_size,
        cpu_array(out_wave, wp.int32), cpu_array(out_pc, wp.uint16), cpu_array(out_mask, wp.uint64),
        cpu_array(out_active, wp.uint8), cpu_array(evstart, wp.int64), cpu_array(lane_event, wp.int64),
        cpu_array(wave_winstr_start, wp.int64), cpu_array(wave_loops, wp.int64), cpu_array(err, wp.int64)])
    if err[0]:
        e = dict(zip(_ERR_FIELDS, (int(x) for x in err)))
        lane, found = e["lane"], _pc_name(program, e["found"])
        where = (f"trace does not follow program {program.name}: wave {(first_lane + lane) // wave_size}, "
                 f"lane {first_lane + lane} (lane {lane - e['wave'] * wave_size} of the wave), "
                 f"event {first_event + e['event']}")
        if e["code"] == ERR_LEFTOVER:
            raise ReplayError(f"{where}: expected the end of the lane's trace, found {found} "
                              f"(the lane has events the program never reaches)")
        raise ReplayError(f"{where}: expected {_pc_name(program, e['expected'])}, found {found}")
    n_k = int(wave_winstr_start[-1])
    return ReplayResult(
        n_waves=n_waves, wave_size=wave_size, n_lanes=n_lanes, winstr_wave=out_wave[:n_k], winstr_pc=out_pc[:n_k],
        winstr_mask=out_mask[:n_k], winstr_active=out_active[:n_k], winstr_event_start=evstart[:n_k + 1],
        wave_winstr_start=wave_winstr_start, lane_event=lane_event, loop_iterations=wave_loops,
        uniform_pcs=_uniform_pcs(program))


def iter_replay(program: Program, events: Events, waves_per_chunk: int = 4096,
                wave_size: int = DEFAULT_WAVE_SIZE) -> Iterator[tuple[int, Events, ReplayResult]]:
    """Replay a trace chunk by chunk of whole waves, to bound memory.

    Args:
        program: the variant's declared program.
        events: the whole trace's events.
        waves_per_chunk: waves per chunk (>= 1).
        wave_size: lanes per wave, 1..64.

    Yields:
        ``(first_lane, chunk_events, result)`` per chunk: the chunk's events
        (``events.lanes(first_lane, ...)``, renumbered from 0) and their replay.
        :meth:`ReplayResult.concatenate` of the results equals :func:`replay` of
        the whole trace. A :class:`ReplayError` names waves and lanes of the chunk.
    """
    _check_wave_size(wave_size)
    if waves_per_chunk < 1:
        raise ValueError(f"waves_per_chunk: {waves_per_chunk} < 1")
    step = waves_per_chunk * wave_size
    off = events.lane_offsets()
    for lo in range(0, events.n_lanes, step):
        chunk = events.lanes(lo, min(lo + step, events.n_lanes))
        yield lo, chunk, _replay(program, chunk, wave_size, lo, int(off[lo]))
