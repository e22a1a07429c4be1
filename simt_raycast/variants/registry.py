"""The traversal variant: one record per variant, one :class:`Family` per kind of kernel, one registry.

A variant is a model in kerncraft's sense: its record (:class:`Variant`) says
what it is (family, stack placement, in place or copy, a lane per ray or per
(ray, child) pair, its measurement names, its OpenCL rendering for Fiji), and
its family owns its parameters (a frozen :class:`Params` dataclass whose
fields carry their defaults, checks and one-line docs), its declared program,
its address map and its launch. Everything else derives from the registry:
the command line's options and ``--help``, sweep parameters, the kernel
resource table, the trace file check, the plots' colours and the README's
variant table. A new variant is a kernel, its rendering and one
:func:`register_variant` call.

Parameters are checked at the door: a name no family knows is a TypeError;
a parameter of another variant (``treelet_nodes`` given to ``stack-lds``) is a
ValueError naming the variants that use it; a value out of range is a
ValueError naming the parameter.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable, ClassVar

from kernels.resources import KernelSpec

from ..accel import Accel
from ..rays import RaySet


# --------------------------------------------------------------------------- parameters


def param(default, doc: str, *, choices: tuple | None = None, at_least=None, at_most=None,
          applies: Callable | None = None, none: str = "", kind: type | None = None, sensitivity: tuple = ()):
    """A field of a family's :class:`Params`: its default, its one-line doc and its checks.

    Args:
        default: the value when not given (None: derived at run time, as ``none`` says).
        doc: one line for ``--help`` and the docs.
        choices: the values it may take.
        at_least, at_most: its range (integers).
        applies: ``applies(variant) -> bool``: the variants of the family that use it
            (default: all of them). Giving it to another variant is an error.
        none: what None means, for the docs (``"4,096 below 16,384 nodes, else 65,536"``).
        kind: its type (``int``, ``str``, ``float``); by default the default's type, ``int``
            for a None default.
        sensitivity: the configuration's alternatives the sensitivity run tries
            (``simt-raycast run --sensitivity``): the values the kernel could
            as well have been configured with (the stack's size, the workgroup's);
            one equal to a variant's resolved default is its baseline.
    """
    if kind is None:
        kind = type(default) if default is not None else int
    return field(default=default, metadata={"doc": doc, "choices": choices, "at_least": at_least,
                                            "at_most": at_most, "applies": applies, "type": kind, "none": none,
                                            "sensitivity": tuple(sensitivity)})


@dataclass(frozen=True)
class Params:
    """Base of every family's parameters: checked when made, JSON-ready with :meth:`to_dict`.

    Subclasses are frozen dataclasses whose fields are made with :func:`param`.
    """

    def __post_init__(self):
        for f in dataclasses.fields(self):
            check_value(f, getattr(self, f.name))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def check_value(f: dataclasses.Field, value) -> None:
    """Refuse a value of parameter ``f`` that its type, choices or range exclude (ValueError naming it)."""
    m = f.metadata
    if value is None:
        if f.default is None:
            return
        raise ValueError(f"{f.name} must be given a value, got None")
    kind = m.get("type", int)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{f.name} must be an integer, got {value!r}")
    elif kind is str and not isinstance(value, str):
        raise ValueError(f"{f.name} must be a string, got {value!r}")
    elif kind is float and (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)):
        raise ValueError(f"{f.name} must be a finite number, got {value!r}")
    if m.get("choices") is not None and value not in m["choices"]:
        raise ValueError(f"{f.name} must be one of {', '.join(map(str, m['choices']))}, got {value!r}")
    if m.get("at_least") is not None and value < m["at_least"]:
        raise ValueError(f"{f.name} must be at least {m['at_least']}, got {value!r}")
    if m.get("at_most") is not None and value > m["at_most"]:
        raise ValueError(f"{f.name} must be at most {m['at_most']}, got {value!r}")


# --------------------------------------------------------------------------- families


@dataclass(frozen=True)
class RunOptions:
    """How a run is carried out, whatever the variant (see :func:`run`); none of it changes a result."""

    traced: bool = True
    keep_events: bool = True
    threads: int = 2
    chunk_rays: int = 16384
    events_per_ray_hint: int | None = None
    allow_overflow: bool = False
    progress: Callable | None = None
    compare_with_stack: bool = True

    def __post_init__(self):
        if self.threads not in (1, 2) or isinstance(self.threads, bool):
            raise ValueError(f"threads must be 1 or 2, got {self.threads!r}")
        if self.progress is not None and not callable(self.progress):
            raise TypeError(f"progress must be a callable or None, got {type(self.progress).__name__} "
                            f"{self.progress!r}")
        if isinstance(self.chunk_rays, bool) or not isinstance(self.chunk_rays, int) or self.chunk_rays < 1:
            raise ValueError(f"chunk_rays must be an integer >= 1, got {self.chunk_rays!r}")


class Family(abc.ABC):
    """A kind of traversal kernel and the runner of its variants.

    A family implements four things once for all its variants: its
    :attr:`Params`; :meth:`configure`, which checks the parameters against the
    tree and returns the run's JSON-ready parameters (what a trace file records
    and :meth:`program` rebuilds from); :meth:`program`, the declared program;
    and :meth:`launch`, which traces rays and returns a
    :class:`~simt_raycast.variants.result.TraversalResult`.
    """

    #: the family's name (``stack``, ``stackless``, ``stream``, ``partition``)
    name: ClassVar[str]
    #: its parameters: a frozen subclass of :class:`Params`
    Params: ClassVar[type]
    #: a workgroup cooperates on one node at a time (else: a ray per lane)
    cooperative: ClassVar[bool] = False
    #: the module of its Warp kernel (for listings)
    kernel_module: ClassVar[str] = ""

    @abc.abstractmethod
    def configure(self, variant: "Variant", accel, params) -> dict:
        """The run's parameters for ``accel``'s tree: JSON-ready, enough for :meth:`program`.

        Raises:
            ValueError: the parameters cannot run on this tree.
        """

    @abc.abstractmethod
    def program(self, variant: "Variant", run_params: dict):
        """The declared :class:`cachemodel.program.Program` of a run with these run parameters.

        Raises:
            KeyError, TypeError, ValueError: the parameters do not describe a run of ``variant``.
        """

    @abc.abstractmethod
    def address_map(self, variant: "Variant", accel, n_rays: int, run_params: dict):
        """Where every buffer of a dispatch of ``n_rays`` lives (:class:`simt_raycast.addressmap.AddressMap`)."""

    @abc.abstractmethod
    def launch(self, variant: "Variant", accel, rays, params, run_params: dict, lanes: tuple[int, int],
               options: RunOptions):
        """Trace rays ``lanes[0] <= i < lanes[1]`` of ``rays`` (lanes of the whole dispatch).

        Returns:
            A :class:`~simt_raycast.variants.result.TraversalResult`.
        """

    def rendering(self, variant: "Variant", run_params: dict) -> KernelSpec | None:
        """The OpenCL rendering of a run with these run parameters (its kernel resources' row).

        By default the variant's own (:attr:`Variant.rendering`); a family whose
        parameters change the compiled kernel adds their definitions.
        """
        return variant.rendering

    def configurations(self, variant: "Variant") -> tuple:
        """Parameter sets beyond the defaults whose rendering has a row of its own in the resource table.

        Each is a dict of :attr:`Params` fields, e.g. ``{"node_layout": "bvh2-64"}``; the
        defaults' row is the variant's. By default none.
        """
        return ()

    def resolved(self, variant: "Variant", params) -> dict:
        """``params`` as a dict with the defaults that need no tree filled in (a derived one may stay None).

        Two parameter sets that run alike give the same dict (a sweep cell's key).
        """
        return params.to_dict()

    def configuration_rendering(self, variant: "Variant", given: dict) -> KernelSpec | None:
        """The rendering of ``variant`` run with parameters ``given`` (the rest their defaults), without a tree."""
        return variant.rendering

    #: what a slice of a run starts at (see :meth:`lane_multiple`), for messages
    lane_unit: ClassVar[str] = "a wavefront"

    def lane_multiple(self, run_params: dict) -> int:
        """Lanes a slice of a run must start at a multiple of (a wave, or a workgroup's packet)."""
        return 64

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}>"


# --------------------------------------------------------------------------- variants


@dataclass(frozen=True)
class Variant:
    """A traversal variant: what it is, the names it answers to, and who runs it.

    Attributes:
        name: the project's name (``stack-lds``, ...).
        family: the :class:`Family` that owns its parameters and runs it.
        description: one line for listings.
        aliases: the Fury X measurement names it answers to.
        rendering: its OpenCL rendering for Fiji (the source of its kernel resources).
        placement: where its stack or lists live (``lds``, ``global``, ``scratch``), or ``""``.
        treelets: it walks the BVH treelet by treelet (the implicit schedule).
        inplace: cooperative: child lists reordered within the node's list (else new lists).
        per: ray streaming: a lane per ``"ray"`` or per ``"child"`` (ray, child) pair.
    """

    name: str
    family: Family
    description: str
    aliases: tuple = ()
    rendering: KernelSpec | None = None
    placement: str = ""
    treelets: bool = False
    inplace: bool = False
    per: str = ""

    @property
    def cooperative(self) -> bool:
        """A workgroup works on one node at a time (ray streaming, partitioning)."""
        return self.family.cooperative

    def param_fields(self) -> tuple:
        """The fields of its family's :class:`Params` that this variant uses."""
        return tuple(f for f in dataclasses.fields(self.family.Params)
                     if f.metadata.get("applies") is None or f.metadata["applies"](self))

    def make_params(self, given: dict | None = None):
        """Its family's :class:`Params` from ``given`` (the rest take their defaults).

        Raises:
            TypeError: a name that is no variant's parameter.
            ValueError: a parameter this variant does not use (naming those that do), or a bad value.
        """
        given = dict(given or {})
        mine = {f.name for f in self.param_fields()}
        for k in given:
            if k in mine:
                continue
            users = users_of(k)
            if not users:
                raise TypeError(f"{self.name}: unknown parameter {k!r}; its parameters are "
                                f"{', '.join(sorted(mine)) or 'none'}")
            raise ValueError(f"{self.name} does not use {k}; it is a parameter of {', '.join(users)}")
        return self.family.Params(**given)


#: Every registered variant by name, in registry order (the order of tables and ``--variants all``).
VARIANTS: dict = {}


def register_variant(variant: Variant) -> Variant:
    """Add ``variant`` to :data:`VARIANTS`, at the end (registry order is table order).

    Raises:
        ValueError: its name or an alias is taken, or its family's Params are not a Params dataclass.
    """
    taken = set(VARIANTS) | {a for v in VARIANTS.values() for a in v.aliases}
    clash = ({variant.name} | set(variant.aliases)) & taken
    if clash:
        raise ValueError(f"variant {variant.name}: name or alias already registered: {sorted(clash)}")
    if not (isinstance(variant.family, Family) and dataclasses.is_dataclass(variant.family.Params)
            and issubclass(variant.family.Params, Params)):
        raise ValueError(f"variant {variant.name}: its family must be a Family whose Params is a Params dataclass")
    VARIANTS[variant.name] = variant
    return variant


def unregister_variant(name: str) -> None:
    """Remove a registered variant (tests register throwaway ones)."""
    del VARIANTS[get_variant(name).name]


def get_variant(name) -> Variant:
    """The variant called ``name`` (or one of its aliases); a :class:`Variant` is returned as it is.

    Raises:
        ValueError: no variant has that name.
        TypeError: ``name`` is neither a string nor a Variant.
    """
    if isinstance(name, Variant):
        return name
    if not isinstance(name, str):
        raise TypeError(f"a variant is named by a string, got {type(name).__name__} {name!r}")
    if name in VARIANTS:
        return VARIANTS[name]
    for v in VARIANTS.values():
        if name in v.aliases:
            return v
    known = list(VARIANTS) + [a for v in VARIANTS.values() for a in v.aliases]
    raise ValueError(f"unknown traversal variant {name!r}; known: {', '.join(known)}")


def all_param_fields() -> dict:
    """Every variant parameter by name -> its field (the first family's, in registry order)."""
    out: dict = {}
    for v in VARIANTS.values():
        for f in dataclasses.fields(v.family.Params):
            out.setdefault(f.name, f)
    return out


def users_of(name: str, variants=None) -> list:
    """The variants (of ``variants``, default all) that use parameter ``name``, in registry order."""
    pool = VARIANTS.values() if variants is None else [get_variant(v) for v in variants]
    return [v.name for v in pool if any(f.name == name for f in v.param_fields())]


def split_params(variants, params: dict) -> dict:
    """Each variant's share of ``params``: a parameter goes to the variants that use it.

    Raises:
        TypeError: a name that is no variant's parameter.
        ValueError: a parameter none of ``variants`` uses (naming those that do).
    """
    names = [get_variant(v).name for v in variants]
    known = all_param_fields()
    for k in params:
        if k not in known:
            raise TypeError(f"unknown variant parameter {k!r}; the variants' parameters are "
                            f"{', '.join(sorted(known))}")
        if not users_of(k, names):
            raise ValueError(f"none of {', '.join(names)} uses {k}; it is a parameter of {', '.join(users_of(k))}")
    return {n: {k: x for k, x in params.items() if k in {f.name for f in VARIANTS[n].param_fields()}}
            for n in names}


def param_grid(variant, params: dict) -> list[tuple[dict, str]]:
    """The settings a variant runs with when some of its ``params`` are lists of values.

    A list (or tuple) value is a sweep axis: one setting per value, and per
    combination when several parameters are lists (their cartesian product, in
    the variant's field order). Scalar values are part of every setting.

    Args:
        variant: the variant (or its name).
        params: the variant's share of the parameters (:func:`split_params`).

    Returns:
        ``[(params of one setting, its label), ...]``; the label names the list
        parameters' values (``"workgroup_size=128"``), ``""`` when there are none.

    Raises:
        ValueError: an empty list of values.
    """
    import itertools

    v = get_variant(variant)
    order = [f.name for f in dataclasses.fields(v.family.Params)]
    axes = [k for k in sorted(params, key=lambda k: order.index(k) if k in order else len(order))
            if isinstance(params[k], (list, tuple))]
    for k in axes:
        if not params[k]:
            raise ValueError(f"{v.name}: {k} is given an empty list of values")
    fixed = {k: x for k, x in params.items() if k not in axes}
    out = []
    for values in itertools.product(*(list(dict.fromkeys(params[k])) for k in axes)):
        out.append(({**fixed, **dict(zip(axes, values))}, ", ".join(f"{k}={x}" for k, x in zip(axes, values))))
    return out


def run(variant, accel, rays, *, traced: bool = True, keep_events: bool = True, threads: int = 2,
        chunk_rays: int = 16384, events_per_ray_hint: int | None = None, allow_overflow: bool = False,
        progress=None, lanes: tuple | None = None, compare_with_stack: bool = True, **params):
    """Trace ``rays`` through ``accel`` with a traversal variant.

    Args:
        variant: a name from :data:`VARIANTS`, a measurement name, or a :class:`Variant`.
        accel: the scene's BVH and layouts (:func:`simt_raycast.accel.build_accel`).
        rays: the ray set; ``rays.any_hit`` selects any-hit mode.
        traced: record the per-lane trace (the instrumented kernel).
        keep_events: keep the events (False measures recording speed only).
        threads: Python threads launching chunks (1 or 2).
        chunk_rays: rays per launch, rounded up to whole waves (or packets).
        events_per_ray_hint: initial trace buffer size per ray (default: the family's).
        allow_overflow: return overflowed rays as misses with ``STATUS_OVERFLOW`` instead of raising.
        progress: called with the number of rays finished after each chunk.
        lanes: ``(lo, hi)``: trace only rays ``lo <= i < hi`` as those lanes of the
            dispatch of the whole ray set (the same addresses as a whole run); the
            result holds their hits and counters, and events renumbered from 0 as
            :meth:`cachemodel.trace.Events.lanes` would cut them from the whole run's
            trace. ``lo`` must start a wave (a packet for cooperative variants).
        compare_with_stack: a traced stackless or treelet run also runs ``stack-lds``
            untraced on the same rays for the nodes-fetched comparison in ``stats``.
        params: the variant's parameters (its family's :class:`Params`; see
            ``simt-raycast run --help``).

    Raises:
        StackOverflowError: a ray overflowed its stack or lists and ``allow_overflow`` is False.
        TypeError: an unknown parameter name, or arguments of the wrong type.
        ValueError: a parameter this variant does not use, or a value out of range.
    """
    v = get_variant(variant)
    p = v.make_params(params)
    opts = RunOptions(traced=bool(traced), keep_events=bool(keep_events), threads=threads, chunk_rays=chunk_rays,
                      events_per_ray_hint=events_per_ray_hint, allow_overflow=bool(allow_overflow),
                      progress=progress, compare_with_stack=bool(compare_with_stack))
    _check_inputs(accel, rays)
    run_params = v.family.configure(v, accel, p)
    lo_hi = lane_range(lanes, len(rays), v.family.lane_multiple(run_params), f"{v.name}: lanes must start at "
                       f"{v.family.lane_unit}")
    return v.family.launch(v, accel, rays, p, run_params, lo_hi, opts)


def _check_inputs(accel, rays) -> None:
    if not isinstance(accel, Accel):
        raise TypeError(f"accel must be an Accel (simt_raycast.build_accel(scene)), got {type(accel).__name__}")
    if not isinstance(rays, RaySet):
        raise TypeError(f"rays must be a RaySet (simt_raycast.make_rays(...)), got {type(rays).__name__}")


def lane_range(lanes, n_rays: int, multiple: int, what: str) -> tuple[int, int]:
    """``lanes`` of :func:`run` checked: ``(lo, hi)`` within the ray set, ``lo`` a multiple of ``multiple``.

    ``what`` opens the message of a ``lo`` that is not (``"stack-lds: lanes must start at a wavefront"``).
    """
    if lanes is None:
        return 0, n_rays
    try:
        lo, hi = (int(x) for x in lanes)
    except (TypeError, ValueError):
        raise TypeError(f"lanes must be a pair (lo, hi) of integers, got {lanes!r}") from None
    if not 0 <= lo <= hi <= n_rays:
        raise ValueError(f"lanes {lo}:{hi} is outside the ray set's 0:{n_rays}")
    if lo % multiple:
        raise ValueError(f"{what} ({multiple} lanes), got {lo}")
    return lo, hi
