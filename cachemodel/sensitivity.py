"""Which conclusions survive the model's uncertainty: re-estimate runs with each uncertain constant varied.

Every constant listed in :data:`cachemodel.hardware.UNCERTAIN` (the latencies,
bandwidths, issue rates and pipeline parameters the presets flag as
estimates, assumptions or measured with a spread) is set, one at a time, to
each of its factors (:data:`cachemodel.hardware.UNCERTAIN_FACTORS`: the range
its sources allow, 0.5x and 2x for an estimate without one), and every run
is simulated again; so are the compiled kernels' instruction counts
(:data:`INSTRUCTIONS_CONSTANT`, 0.8x and 1.25x: another compiler, the
conditional arms charged on every issue). The kernel's configuration (stack
size and placement, workgroup size) needs new traces: the command that traces,
``simt-raycast run --sensitivity``, adds it
(:func:`simt_raycast.experiment.sensitivity_study`), each parameter's
alternatives as variations of the same kind. The calibration's fitted ``time_scale`` scales
every run alike and so cannot change an order; what can is *where* the gap
between model and measurement lies. Its other hypothesis, that the gap is
per-instruction overhead (``alternative_overhead_ops``, fitted to the same
measurement), is varied like a constant: ``calibration.overhead_ops`` at
``factor`` times that overhead (with ``time_scale = 1``), and its assumed VALU
share ``calibration.overhead_simd_share`` (capped at 1). The report gives, per
run, the range of Mrays/s over all variations, and, for a set of runs, whether
their order by Mrays/s changes and under which variation; a pairwise table
says which comparisons (``a`` is faster than ``b``) hold under every
variation. Rates within ``tie_tolerance`` (2%) of each other are ties: no
order, so no change when they swap.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

from .hardware import FURY_X, UNCERTAIN, UNCERTAIN_FACTORS, GpuConfig
from .program import scale_instructions
from .simulate import DEFAULT_CHUNK_LANES, Simulator, simulate
from .timing import Calibration, load_calibration

#: The calibration's other hypothesis: the gap as per-instruction overhead, varied like a constant.
CALIBRATION_CONSTANT = "calibration.overhead_ops"
#: The calibration's assumed VALU share of the overhead (capped at 1 when doubled).
SHARE_CONSTANT = "calibration.overhead_simd_share"

#: The compiled kernels' instruction counts, varied like a constant (every Cost scaled).
INSTRUCTIONS_CONSTANT = "compiled.instruction_count"
#: Its factors: another compiler's code, or the conditional arms charged on every issue (an upper bound).
INSTRUCTION_FACTORS = (0.8, 1.25)

#: Factors of a constant without its own range (the calibration's overhead hypothesis, a user's constant).
FACTORS = (0.5, 2.0)


@dataclass(frozen=True)
class Sensitivity:
    """Mrays/s of each run under each variation.

    Attributes:
        labels: the runs, in the order given.
        baseline: label -> Mrays/s with every constant at its value.
        varied: (constant, factor) -> {label: Mrays/s}. A configuration
            variation (a kernel parameter at another value, from
            :func:`simt_raycast.experiment.sensitivity_study`) is keyed
            ``(parameter, value)``; a run that variation cannot make (a stack
            that overflows) is None there and counts for no order.
        values: constant -> its baseline value.
    """

    labels: tuple
    baseline: dict
    varied: dict
    values: dict
    #: Rates within this relative difference count as a tie, not an order (a reporting convention).
    tie_tolerance: float = 0.02

    def range(self, label: str) -> tuple:
        """(lowest, highest) Mrays/s of a run over the baseline and all variations."""
        xs = [self.baseline[label]] + [v[label] for v in self.varied.values() if v.get(label) is not None]
        return min(xs), max(xs)

    def order(self, rates: dict | None = None) -> list:
        """Labels from fastest to slowest (ties keep the given order; a run a variation could not make last)."""
        rates = self.baseline if rates is None else rates
        return sorted(self.labels, key=lambda lab: -rates[lab] if rates.get(lab) is not None else float("inf"))

    def _faster(self, rates: dict, a: str, b: str) -> bool:
        if rates.get(a) is None or rates.get(b) is None:
            return False
        return rates[a] > rates[b] * (1 + self.tie_tolerance)

    def _holds(self, rates: dict, a: str, b: str) -> bool:
        # a is faster than b under a variation, or the variation could not make one of them
        if rates.get(a) is None or rates.get(b) is None:
            return True
        return self._faster(rates, a, b)

    def order_changes(self) -> list:
        """``(constant, factor, order)`` for every variation that reverses a pair of the baseline's order.

        A pair whose rates are within :attr:`tie_tolerance` of each other is a
        tie, neither order; only a pair faster at the baseline that becomes
        faster the other way round counts as a change.
        """
        out = []
        for (c, f), v in self.varied.items():
            if any(self._faster(self.baseline, a, b) and self._faster(v, b, a)
                   for a, b in itertools.permutations(self.labels, 2)):
                out.append((c, f, self.order(v)))
        return out

    def robust_pairs(self) -> dict:
        """``(a, b)`` -> True when ``a`` is faster than ``b`` (beyond the tie tolerance) at the baseline
        and under every variation; pairs tied at the baseline are left out."""
        out = {}
        for a, b in itertools.permutations(self.labels, 2):
            if self._faster(self.baseline, a, b):
                out[(a, b)] = all(self._holds(v, a, b) for v in self.varied.values())
        return out

    def ties(self) -> list:
        """Pairs within the tie tolerance at the baseline."""
        return [(a, b) for a, b in itertools.combinations(self.labels, 2)
                if not self._faster(self.baseline, a, b) and not self._faster(self.baseline, b, a)]

    def robust_order(self) -> list:
        """Chains of the baseline's order that hold under every variation: ``[[a, b, c], [d, e]]`` where
        ``a`` is faster than ``b`` and ``b`` than ``c`` under all of them, and so on."""
        robust = {p for p, r in self.robust_pairs().items() if r}
        chains: list = []
        for lab in self.order():
            if chains and (chains[-1][-1], lab) in robust:
                chains[-1].append(lab)
            else:
                chains.append([lab])
        return [c for c in chains if len(c) > 1]

    def to_dict(self) -> dict:
        return {"baseline_mrays_per_s": dict(self.baseline),
                "constants": {c: {"value": self.values[c],
                                  **{_key(f): self.varied[(c, f)] for (cc, f) in self.varied if cc == c}}
                              for c in self.values},
                "range_mrays_per_s": {lab: list(self.range(lab)) for lab in self.labels},
                "order": self.order(), "tie_tolerance": self.tie_tolerance,
                "ties": [list(p) for p in self.ties()],
                "order_changes": [{"constant": c, "factor": f, "order": o} for c, f, o in self.order_changes()],
                "robust_pairs": [{"faster": a, "slower": b, "robust": r} for (a, b), r in self.robust_pairs().items()],
                "robust_order": self.robust_order()}

    def report(self) -> str:
        """A readable table: Mrays/s per variation and run, the ranges, and what changes the order."""
        labels = list(self.labels)
        w = max([len(c) for c in self.values] + [24])
        head = f"{'constant':<{w}} {'value':>9} {'factor':>6}  " + "  ".join(f"{lab:>14}" for lab in labels)
        lines = ["sensitivity (Mrays/s)", head, "-" * len(head),
                 f"{'baseline':<{w}} {'':>9} {'':>6}  " + "  ".join(f"{self.baseline[lab]:14.1f}" for lab in labels)]
        for (c, f), v in self.varied.items():
            value = (f"{self.values[c]:9.4g}" if isinstance(self.values[c], (int, float)) and not isinstance(f, str)
                     else f"{self.values[c]!s:>9}")
            lines.append(f"{c:<{w}} {value} {_key(f):>6}  " + "  ".join(
                f"{v[lab]:14.1f}" if v.get(lab) is not None else f"{'-':>14}" for lab in labels))
        lines.append(f"{'range':<{w}} {'':>9} {'':>6}  " + "  ".join(
            f"{'%.1f-%.1f' % self.range(lab):>14}" for lab in labels))
        if len(labels) > 1:
            changes = self.order_changes()
            lines.append(f"order            {' > '.join(self.order())} (rates within "
                         f"{self.tie_tolerance:.0%} are ties)")
            lines += [f"  tie at the baseline: {a} and {b}" for a, b in self.ties()]
            if changes:
                lines += [f"  reversed under {c} {_key(f)}: {' > '.join(o)}" for c, f, o in changes]
            else:
                lines.append("  no pair reverses under any variation")
            for (a, b), robust in self.robust_pairs().items():
                lines.append(f"  {a} faster than {b}: {'holds under every variation' if robust else 'NOT robust'}")
            chains = self.robust_order()
            lines.append("orderings that hold under every variation: "
                         + ("; ".join(" > ".join(c) for c in chains) if chains else "none"))
        return "\n".join(lines)


def _key(f) -> str:
    """How a variation is written: ``x0.5`` for a factor, ``=16`` for a configuration value."""
    if isinstance(f, (int, float)) and not isinstance(f, bool):
        return f"x{f:g}"
    return f"={f}"


def overhead_base(calibration: Calibration) -> float:
    """The per-instruction overhead the overhead hypothesis starts from (0: none fitted)."""
    return calibration.overhead_ops if calibration.overhead_ops > 0 else calibration.alternative_overhead_ops


def constant_value(constant: str, gpu: GpuConfig, calibration: Calibration):
    """A varied constant's baseline value (1 for the instruction counts: a factor of the compiled ones)."""
    if constant == INSTRUCTIONS_CONSTANT:
        return 1.0
    if constant == CALIBRATION_CONSTANT:
        return overhead_base(calibration)
    if constant == SHARE_CONSTANT:
        return calibration.overhead_simd_share
    return gpu.get(constant)


def vary(gpu: GpuConfig, calibration: Calibration, constant: str, factor: float):
    """``(gpu, calibration)`` with one constant scaled by ``factor`` (integers rounded, kept valid).

    :data:`INSTRUCTIONS_CONSTANT` changes neither: it scales the program (:func:`program_for`)."""
    if constant == INSTRUCTIONS_CONSTANT:
        return gpu, calibration
    if constant in (CALIBRATION_CONSTANT, SHARE_CONSTANT):
        # the overhead hypothesis: the calibration's own overhead model if it has one, else its alternative
        own = calibration.overhead_ops > 0
        base = dataclasses.replace(calibration, overhead_ops=overhead_base(calibration),
                                   time_scale=calibration.time_scale if own else 1.0)
        if constant == CALIBRATION_CONSTANT:
            return gpu, dataclasses.replace(base, overhead_ops=base.overhead_ops * factor)
        return gpu, dataclasses.replace(base, overhead_simd_share=min(1.0, base.overhead_simd_share * factor))
    value = gpu.get(constant)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{constant} is not a numeric constant")
    new = int(round(value * factor))
    if constant.endswith("interleave_bytes"):
        new = max(gpu.l2.line_bytes, 1 << max(0, round(new).bit_length() - 1))
    elif not (constant.endswith("address_valu_ops") or constant.startswith("issue.")):
        new = max(new, 1)
    return gpu.with_value(constant, new), calibration


def default_constants(calibration: Calibration | None = None) -> tuple:
    """The constants :func:`sensitivity` varies unless told: :data:`~cachemodel.hardware.UNCERTAIN`, the compiled
    instruction counts, and the overhead hypothesis when the calibration has one."""
    cal = calibration if calibration is not None else load_calibration()
    return UNCERTAIN + (INSTRUCTIONS_CONSTANT,) + (
        (CALIBRATION_CONSTANT, SHARE_CONSTANT) if overhead_base(cal) > 0 else ())


def factors_of(constant: str, factors=None) -> tuple:
    """The factors a constant is varied by: ``factors`` if given, else its own range (or :data:`FACTORS`)."""
    if factors is not None:
        return tuple(factors)
    if constant == INSTRUCTIONS_CONSTANT:
        return INSTRUCTION_FACTORS
    return UNCERTAIN_FACTORS.get(constant, FACTORS)


def variations(calibration: Calibration | None = None, constants=None, factors=None) -> list:
    """``(constant, factor)`` of every variation the sensitivity run simulates (see :func:`sensitivity`)."""
    cal = calibration if calibration is not None else load_calibration()
    constants = default_constants(cal) if constants is None else tuple(constants)
    return [(c, float(f)) for c in constants for f in factors_of(c, factors)]


def program_for(program, constant: str, factor: float):
    """The program a variation simulates: its compiled instruction counts scaled for :data:`INSTRUCTIONS_CONSTANT`."""
    return scale_instructions(program, factor) if constant == INSTRUCTIONS_CONSTANT else program


def sensitivity(runs, gpu: GpuConfig = FURY_X, calibration: Calibration | None = None, *,
                constants=None, factors=None, timing: str = "event", progress=None, tie_tolerance: float = 0.02,
                **simulate_kw) -> Sensitivity:
    """Simulate each run with each uncertain constant at each factor (see the module docstring).

    Args:
        runs: ``(label, program, events)`` triples (e.g. several variants on one ray set); ``events``
            is an :class:`~cachemodel.trace.Events` or a callable ``f(step)`` yielding the trace's
            consecutive chunks of ``step`` lanes (so a trace file is re-read, not held).
        gpu: hardware description of the baseline.
        calibration: the baseline calibration; default: the shipped one.
        constants: dotted GpuConfig paths (and :data:`INSTRUCTIONS_CONSTANT`, :data:`CALIBRATION_CONSTANT`)
            to vary; default: :func:`default_constants`.
        factors: the multipliers applied to every constant; default: each its own (:func:`factors_of`).
        timing: the timing model (``"event"`` or ``"bound"``).
        progress: called with a short description before each simulation.
        tie_tolerance: relative difference below which two rates are a tie.
        **simulate_kw: passed to :func:`~cachemodel.simulate.simulate` (e.g. ``chunk_lanes``).

    Returns:
        The :class:`Sensitivity` of the runs.

    Raises:
        ValueError: no runs, duplicate labels, a factor that is not positive, or an unknown constant.
    """
    runs = list(runs)
    if not runs:
        raise ValueError("sensitivity needs at least one run")
    labels = tuple(str(r[0]) for r in runs)
    if len(set(labels)) != len(labels):
        raise ValueError(f"sensitivity: run labels must be unique, got {labels}")
    for f in factors or ():
        if not f > 0:
            raise ValueError(f"sensitivity: factors must be positive, got {f}")
    cal = calibration if calibration is not None else load_calibration()
    constants = default_constants(cal) if constants is None else tuple(constants)
    values = {c: constant_value(c, gpu, cal) for c in constants}

    def rates(g, k, what, constant=None, factor=1.0):
        out = {}
        for label, program, events in runs:
            program = program_for(program, constant, factor)
            if progress is not None:
                progress(f"{what}: {label}")
            if callable(events):
                # a reader of the trace's chunks: the trace need not fit in memory
                sim = Simulator(program, g, calibration=k, timing=timing)
                chunk = simulate_kw.get("chunk_lanes", DEFAULT_CHUNK_LANES)
                for ev in events(max(1, chunk // sim.lanes_per_chunk) * sim.lanes_per_chunk):
                    sim.feed(ev)
                out[label] = sim.result().timing.mrays_per_s
            else:
                out[label] = simulate(program, events, g, calibration=k, timing=timing,
                                      **simulate_kw).timing.mrays_per_s
        return out

    baseline = rates(gpu, cal, "baseline")
    varied = {}
    for c, f in variations(cal, constants, factors):
        g, k = vary(gpu, cal, c, f)
        varied[(c, f)] = rates(g, k, f"{c} x{f:g}", c, f)
    return Sensitivity(labels=labels, baseline=baseline, varied=varied, values=values, tie_tolerance=tie_tolerance)
