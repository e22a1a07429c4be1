"""Hardware description of a GCN-like GPU: compute units, LDS, caches and DRAM.

Every configuration is a frozen dataclass whose fields are integers in base
units (bytes, cycles, Hz) or short policy strings, named after pycachesim's
vocabulary where the two overlap (sets, ways, line size, replacement policy,
write-back / write-allocate). Each dataclass validates itself on construction
and raises :class:`ValueError` naming the offending field.

Two presets are provided, :data:`FURY_X` (AMD Radeon R9 Fury X, Fiji, GCN3) and
:data:`RX_480` (AMD Radeon RX 480, Polaris 10, GCN4). A configuration can be
written to and read from TOML; the keys are the dataclass field names, one TOML
table per nested configuration::

    name = "my-gcn"
    cus = 64
    simds_per_cu = 4
    wave_size = 64
    waves_per_simd = 10
    vgprs_per_simd = 256
    vgpr_granule = 4
    valu_cycles = 4
    max_workgroups_per_cu = 40
    clock_hz = 1050000000

    [lds]
    size_bytes = 65536
    banks = 32
    bank_bytes = 4
    alloc_granule_bytes = 512
    latency_cycles = 64

    [l1]
    name = "L1"
    size_bytes = 16384
    line_bytes = 64
    ways = 4
    replacement = "lru"            # "lru" | "fifo" | "random"
    write_policy = "write-through" # "write-through" | "write-back"
    write_allocate = false
    shared_by_cus = 1
    slices = 1
    latency_cycles = 190
    bytes_per_cycle = 64

    [scalar]
    # ... same keys as [l1]

    [l2]
    # ... same keys as [l1]

    [dram]
    bandwidth_bytes_per_s = 442069000000
    latency_cycles = 450

    [pipeline]
    ta_addresses_per_cycle = 4
    l1_miss_limit = 64
    l2_interleave_bytes = 256
    address_valu_ops = 1
    sgprs_per_simd = 800

    [issue]
    valu = 4
    # ... every instruction class of cachemodel.program.ISSUE_CLASSES

Load it with ``load_hardware("my-gcn.toml")``; ``load_hardware("fury-x")`` and
``load_hardware("rx-480")`` return the presets. Every key must be present:
a configuration file describes a whole GPU, so nothing is silently defaulted,
with two exceptions: a file without the ``[pipeline]`` table (the event
model's parameters, added after the format was first used) gets the GCN3
values of :data:`FURY_X_PIPELINE`, and one without the ``[issue]`` table (the
cycles of each class of compiled instruction) those of :data:`FURY_X_ISSUE`;
a table that is present must be complete.

Numbers without a documented source are marked ``ESTIMATE`` or
``ASSUMPTION`` in the presets; :data:`UNCERTAIN` lists them for the
sensitivity run (:mod:`cachemodel.sensitivity`).
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass, fields
from typing import Any, Mapping

from . import tomlio
from .program import ISSUE_CLASSES

__all__ = [
    "IssueConfig",
    "CacheConfig",
    "LdsConfig",
    "DramConfig",
    "PipelineConfig",
    "GpuConfig",
    "UNCERTAIN",
    "FURY_X",
    "RX_480",
    "PRESETS",
    "as_gpu",
    "load_hardware",
]

REPLACEMENT_POLICIES = ("lru", "fifo", "random")
#: Lanes of a wave on the GPUs this model describes: RDNA's wave32 and GCN's wave64.
WAVE_SIZES = (32, 64)
WRITE_POLICIES = ("write-through", "write-back")


def _is_pow2(x: int) -> bool:
    return x > 0 and (x & (x - 1)) == 0


def _require_int(obj: object, name: str, minimum: int = 1) -> None:
    value = getattr(obj, name)
    # bool is an int subclass; a True where a count belongs is a mistake.
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(
            f"{type(obj).__name__}.{name} must be an integer, got {value!r}"
        )
    if value < minimum:
        raise ValueError(
            f"{type(obj).__name__}.{name} must be >= {minimum}, got {value}"
        )


def _require_pow2(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if not _is_pow2(value):
        raise ValueError(
            f"{type(obj).__name__}.{name} must be a power of two, got {value}"
        )


@dataclass(frozen=True)
class CacheConfig:
    """One set-associative cache level (one instance; ``shared_by_cus`` says how many CUs share it)."""

    #: Label used in reports, e.g. "L1" or "L2".
    name: str
    #: Capacity of one instance in bytes; must equal sets * ways * line_bytes.
    size_bytes: int
    #: Cache line (pycachesim: cl_size) in bytes; a power of two.
    line_bytes: int
    #: Associativity (pycachesim: ways); 1 means direct-mapped.
    ways: int
    #: Replacement policy: "lru", "fifo" or "random" (seeded, deterministic).
    replacement: str = "lru"
    #: "write-through" (every write goes to the next level) or "write-back" (dirty lines written on eviction).
    write_policy: str = "write-through"
    #: Whether a write miss allocates the line (pycachesim: write_allocate).
    write_allocate: bool = False
    #: How many compute units share one instance of this cache.
    shared_by_cus: int = 1
    #: Independent slices (L2 channels) an instance is split into; line i lives in slice i % slices.
    slices: int = 1
    #: Load-to-use latency of a hit, in core clock cycles.
    latency_cycles: int = 1
    #: Bandwidth of one instance (all its slices together) in bytes per core clock cycle.
    bytes_per_cycle: int = 64

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"CacheConfig.name must be a non-empty string, got {self.name!r}")
        for name in ("size_bytes", "line_bytes", "ways", "shared_by_cus", "slices",
                     "latency_cycles", "bytes_per_cycle"):
            _require_int(self, name, minimum=0 if name == "latency_cycles" else 1)
        _require_pow2(self, "line_bytes")
        if self.size_bytes % (self.ways * self.line_bytes) != 0:
            raise ValueError(
                f"CacheConfig {self.name!r}: size_bytes ({self.size_bytes}) must equal "
                f"sets * ways * line_bytes exactly; it is not a multiple of "
                f"ways * line_bytes = {self.ways} * {self.line_bytes}"
            )
        if not _is_pow2(self.sets):
            raise ValueError(
                f"CacheConfig {self.name!r}: sets = size_bytes / (ways * line_bytes) = "
                f"{self.sets} must be a power of two"
            )
        if self.replacement not in REPLACEMENT_POLICIES:
            raise ValueError(
                f"CacheConfig {self.name!r}: replacement must be one of "
                f"{REPLACEMENT_POLICIES}, got {self.replacement!r}"
            )
        if self.write_policy not in WRITE_POLICIES:
            raise ValueError(
                f"CacheConfig {self.name!r}: write_policy must be one of "
                f"{WRITE_POLICIES}, got {self.write_policy!r}"
            )
        if not isinstance(self.write_allocate, bool):
            raise ValueError(
                f"CacheConfig {self.name!r}: write_allocate must be a bool, "
                f"got {self.write_allocate!r}"
            )
        # The two combinations real GPUs (and pycachesim) agree on; the others
        # would need semantics (fetch-on-write for write-through, partial-line
        # dirty masks for no-allocate write-back) this model does not have.
        combo = (self.write_policy, self.write_allocate)
        if combo not in (("write-through", False), ("write-back", True)):
            raise ValueError(
                f"CacheConfig {self.name!r}: write_policy={self.write_policy!r} with "
                f"write_allocate={self.write_allocate} is not supported; use "
                f"write-through without write-allocate or write-back with write-allocate"
            )
        if self.sets % self.slices != 0:
            raise ValueError(
                f"CacheConfig {self.name!r}: slices ({self.slices}) must divide "
                f"sets ({self.sets})"
            )

    @property
    def sets(self) -> int:
        """Number of sets of one instance: size_bytes / (ways * line_bytes)."""
        return self.size_bytes // (self.ways * self.line_bytes)

    @property
    def line_shift(self) -> int:
        """log2(line_bytes): byte address >> line_shift is the line address."""
        return self.line_bytes.bit_length() - 1

    @property
    def write_back(self) -> bool:
        """True for a write-back cache (pycachesim's write_back flag)."""
        return self.write_policy == "write-back"


@dataclass(frozen=True)
class LdsConfig:
    """Local data share of one compute unit."""

    #: LDS capacity per CU in bytes.
    size_bytes: int
    #: Number of banks.
    banks: int
    #: Width of one bank in bytes.
    bank_bytes: int
    #: Allocation granularity of a workgroup's LDS in bytes.
    alloc_granule_bytes: int
    #: Latency of an LDS access without conflicts, in cycles.
    latency_cycles: int

    def __post_init__(self) -> None:
        for name in ("size_bytes", "banks", "bank_bytes", "alloc_granule_bytes"):
            _require_int(self, name)
        _require_int(self, "latency_cycles", minimum=0)
        _require_pow2(self, "banks")
        _require_pow2(self, "bank_bytes")


@dataclass(frozen=True)
class DramConfig:
    """Off-chip memory."""

    #: Peak bandwidth in bytes per second.
    bandwidth_bytes_per_s: int
    #: Load-to-use latency of a DRAM access (L2 miss), in core clock cycles.
    latency_cycles: int

    def __post_init__(self) -> None:
        _require_int(self, "bandwidth_bytes_per_s")
        _require_int(self, "latency_cycles", minimum=0)


@dataclass(frozen=True)
class PipelineConfig:
    """Issue and memory-pipeline parameters of the event simulation (:mod:`cachemodel.eventsim`)."""

    #: Lane addresses the texture addresser (TA) of one CU takes per cycle, each of up to 16 bytes: a
    #: vector memory instruction of a wave takes ``wave_size / ta_addresses_per_cycle`` cycles.
    ta_addresses_per_cycle: int = 4
    #: L1 misses (and written-through stores) one CU may have outstanding at the L2 at once.
    l1_miss_limit: int = 64
    #: Bytes of one L2 channel interleave granule (consecutive granules go to hashed slices).
    l2_interleave_bytes: int = 256
    #: VALU operations a memory instruction issues for its address (on its SIMD, before the access).
    address_valu_ops: int = 1
    #: SGPRs of one SIMD, shared by its waves (occupancy: ``sgprs_per_simd // sgprs`` waves per SIMD).
    sgprs_per_simd: int = 800

    def __post_init__(self) -> None:
        for name in ("ta_addresses_per_cycle", "l1_miss_limit", "l2_interleave_bytes", "sgprs_per_simd"):
            _require_int(self, name)
        _require_int(self, "address_valu_ops", minimum=0)
        _require_pow2(self, "l2_interleave_bytes")


@dataclass(frozen=True)
class IssueConfig:
    """Cycles one wave64 instruction of each class occupies its unit (and its wave): the issue model's rates.

    The classes are those of :data:`cachemodel.program.ISSUE_CLASSES` (the
    compiled kernel's instructions, :mod:`kernels.gcn`). A wave issues its
    instructions in order, one a turn of its SIMD (a turn every
    ``valu_cycles`` = 4 cycles), so an instruction costs its wave these cycles;
    the ``valu*`` classes also occupy the SIMD's vector ALU and the ``salu*``
    and ``smem*`` classes its scalar ALU for as long (the units waves of one
    SIMD share; instructions of different types from different waves issue in
    the same turn). The ``stall_*`` entries are dependency stalls, paid by a
    wave that its SIMD holds alone (another wave's instructions hide them).
    """

    valu: int = 4
    valu_mul32: int = 16
    valu_mad64: int = 16
    valu_trans: int = 16
    valu_div: int = 16
    valu_fma32: int = 16
    valu_shift64: int = 32
    valu_dp: int = 32
    valu_dp_mul: int = 64
    valu_lane: int = 4
    salu: int = 4
    salu_exec: int = 4
    salu_saveexec: int = 8
    salu_setreg: int = 8
    smem: int = 4
    smem_x8: int = 8
    smem_x16: int = 20
    branch: int = 16
    cbranch_taken: int = 16
    cbranch_untaken: int = 4
    waitcnt: int = 4
    sopp: int = 4
    lds: int = 4
    vmem_load: int = 4
    vmem_store: int = 4
    vmem_atomic: int = 4
    stall_valu_salu: int = 16
    stall_branch: int = 4

    def __post_init__(self) -> None:
        names = tuple(f.name for f in fields(self))
        if names != ISSUE_CLASSES:
            raise ValueError(f"IssueConfig's fields must be the instruction classes {ISSUE_CLASSES}, got {names}")
        for name in names:
            _require_int(self, name, minimum=0)

    def cycles(self, cls: str) -> int:
        """Cycles of one instruction of class ``cls``."""
        return getattr(self, cls)

    @staticmethod
    def unit(cls: str) -> str:
        """The SIMD unit an instruction class occupies: ``"valu"``, ``"salu"``, or ``""`` (only the wave's turns)."""
        if cls.startswith("valu"):
            return "valu"
        if cls.startswith(("salu", "smem")):
            return "salu"
        return ""


@dataclass(frozen=True)
class GpuConfig:
    """A whole GCN-like GPU: compute resources, LDS, cache levels and DRAM."""

    #: Preset or user label, e.g. "fury-x".
    name: str
    #: Number of compute units.
    cus: int
    #: SIMD units per CU.
    simds_per_cu: int
    #: Lanes per wavefront: 32 (RDNA) or 64 (GCN).
    wave_size: int
    #: Wave slots per SIMD (the most waves a SIMD can hold).
    waves_per_simd: int
    #: VGPRs per lane available on one SIMD (shared by the waves resident on it).
    vgprs_per_simd: int
    #: VGPR allocation granularity per wave, in registers.
    vgpr_granule: int
    #: Cycles one wave-wide VALU instruction occupies a SIMD.
    valu_cycles: int
    #: Most workgroups resident on one CU at once.
    max_workgroups_per_cu: int
    #: Core clock in Hz.
    clock_hz: int
    #: Local data share of one CU.
    lds: LdsConfig
    #: Vector L1 data cache (one instance per CU).
    l1: CacheConfig
    #: Scalar data cache (one instance per ``scalar.shared_by_cus`` CUs).
    scalar: CacheConfig
    #: Unified L2 (one instance for the whole GPU, split into ``l2.slices`` channels).
    l2: CacheConfig
    #: Off-chip memory.
    dram: DramConfig
    #: Issue and memory-pipeline parameters of the event simulation (optional in TOML: a file
    #: written before they existed gets the GCN3 values of :data:`FURY_X_PIPELINE`).
    pipeline: PipelineConfig = PipelineConfig()
    #: Cycles of each class of compiled instruction (optional in TOML, like ``pipeline``: a file
    #: without it gets the GCN3 values of :data:`FURY_X_ISSUE`).
    issue: IssueConfig = IssueConfig()

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"GpuConfig.name must be a non-empty string, got {self.name!r}")
        for name in ("cus", "simds_per_cu", "wave_size", "waves_per_simd",
                     "vgprs_per_simd", "vgpr_granule", "valu_cycles",
                     "max_workgroups_per_cu", "clock_hz"):
            _require_int(self, name)
        for name, typ in (("lds", LdsConfig), ("l1", CacheConfig), ("scalar", CacheConfig),
                          ("l2", CacheConfig), ("dram", DramConfig), ("pipeline", PipelineConfig),
                          ("issue", IssueConfig)):
            if not isinstance(getattr(self, name), typ):
                raise ValueError(
                    f"GpuConfig.{name} must be a {typ.__name__}, got "
                    f"{type(getattr(self, name)).__name__}"
                )
        if self.wave_size not in WAVE_SIZES:
            raise ValueError(
                f"GpuConfig.wave_size must be 32 (RDNA) or 64 (GCN), got {self.wave_size}: "
                f"AMD GPUs execute waves of {' or '.join(map(str, WAVE_SIZES))} lanes only"
            )
        if self.vgprs_per_simd % self.vgpr_granule != 0:
            raise ValueError(
                f"GpuConfig.vgpr_granule ({self.vgpr_granule}) must divide "
                f"vgprs_per_simd ({self.vgprs_per_simd})"
            )
        if self.cus % self.scalar.shared_by_cus != 0:
            raise ValueError(
                f"GpuConfig.scalar.shared_by_cus ({self.scalar.shared_by_cus}) must "
                f"divide cus ({self.cus})"
            )

    @property
    def waves_per_cu(self) -> int:
        """Wave slots of one CU (simds_per_cu * waves_per_simd)."""
        return self.simds_per_cu * self.waves_per_simd

    @property
    def n_scalar_caches(self) -> int:
        """Number of scalar cache instances (cus / scalar.shared_by_cus)."""
        return self.cus // self.scalar.shared_by_cus

    def occupancy(self, vgprs_per_lane: int, lds_bytes_per_workgroup: int,
                  waves_per_workgroup: int = 1, sgprs_per_wave: int = 0) -> int:
        """Resident waves per CU for a kernel's resource usage, by the GCN rules.

        GCN allocates resources per wave and per workgroup, and a CU admits
        another workgroup only while all of these still fit:

        * Wave slots: each SIMD holds at most ``waves_per_simd`` waves (10 on
          GCN), so a CU holds ``simds_per_cu * waves_per_simd`` (40).
        * VGPRs: a wave's VGPR count is rounded up to ``vgpr_granule`` (4 on
          GCN) and the waves on one SIMD share ``vgprs_per_simd`` (256) per
          lane, so a SIMD holds ``vgprs_per_simd // rounded`` waves: 24 VGPRs
          -> 10, 32 -> 8, 64 -> 4, 84 -> 3, 128 -> 2, 256 -> 1.
        * LDS: a workgroup's LDS is rounded up to ``lds.alloc_granule_bytes``
          and the CU's ``lds.size_bytes`` (64 KB) is shared by its
          workgroups: 32 KB per workgroup -> 2 workgroups.
        * Workgroups: at most ``max_workgroups_per_cu`` (the presets use 40,
          i.e. no limit beyond the wave slots).

        A workgroup's waves all live on one CU, so the per-CU limits are
        applied in whole workgroups. The VGPR limit is applied to the CU's
        total (``simds_per_cu`` times the per-SIMD limit), which is exact when
        waves spread evenly over the SIMDs, as GCN's dispatcher does. SGPR
        limits are not modelled (ray traversal kernels are VGPR-bound).

        Args:
            vgprs_per_lane: VGPRs one lane of the kernel uses (1 to vgprs_per_simd).
            lds_bytes_per_workgroup: LDS bytes one workgroup allocates (0 if none).
            waves_per_workgroup: waves in one workgroup (workgroup size / wave_size).
            sgprs_per_wave: SGPRs one wave uses (0: not known, no SGPR limit).

        Returns:
            Waves resident on one CU (a multiple of ``waves_per_workgroup``; at
            least one workgroup's worth).

        Raises:
            ValueError: if a request can never fit on one CU.
        """
        for label, value in (("vgprs_per_lane", vgprs_per_lane),
                             ("lds_bytes_per_workgroup", lds_bytes_per_workgroup),
                             ("waves_per_workgroup", waves_per_workgroup)):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"occupancy: {label} must be an integer, got {value!r}")
        if not 1 <= vgprs_per_lane <= self.vgprs_per_simd:
            raise ValueError(
                f"occupancy: vgprs_per_lane must be in 1..{self.vgprs_per_simd}, "
                f"got {vgprs_per_lane}"
            )
        if not 0 <= lds_bytes_per_workgroup <= self.lds.size_bytes:
            raise ValueError(
                f"occupancy: lds_bytes_per_workgroup must be in 0..{self.lds.size_bytes}, "
                f"got {lds_bytes_per_workgroup}"
            )
        if not 1 <= waves_per_workgroup <= self.waves_per_cu:
            raise ValueError(
                f"occupancy: waves_per_workgroup must be in 1..{self.waves_per_cu}, "
                f"got {waves_per_workgroup}"
            )
        lim = self.occupancy_limits(vgprs_per_lane, lds_bytes_per_workgroup, waves_per_workgroup, sgprs_per_wave)
        return min(lim.values())

    def occupancy_limits(self, vgprs_per_lane: int, lds_bytes_per_workgroup: int, waves_per_workgroup: int = 1,
                         sgprs_per_wave: int = 0) -> dict:
        """Each limit on the resident waves of a CU, in waves (whole workgroups), by what sets it.

        Keys: ``"wave slots"``, ``"VGPRs"``, ``"SGPRs"`` (when the kernel's count
        is known), ``"LDS"`` (when it allocates any) and ``"workgroups"``; the
        occupancy is the smallest (:meth:`occupancy` checks the arguments).
        """
        g = self.vgpr_granule
        vgprs = -(-vgprs_per_lane // g) * g
        if isinstance(sgprs_per_wave, bool) or not isinstance(sgprs_per_wave, int) or sgprs_per_wave < 0 \
                or sgprs_per_wave > self.pipeline.sgprs_per_simd:
            raise ValueError(f"occupancy: sgprs_per_wave must be in 0..{self.pipeline.sgprs_per_simd}, "
                             f"got {sgprs_per_wave!r}")
        by_vgpr = self.simds_per_cu * min(self.waves_per_simd, self.vgprs_per_simd // vgprs)
        if by_vgpr < waves_per_workgroup:
            raise ValueError(
                f"occupancy: a workgroup of {waves_per_workgroup} waves at {vgprs_per_lane} "
                f"VGPRs does not fit on one CU ({by_vgpr} waves fit)"
            )
        wpw = waves_per_workgroup
        out = {"wave slots": self.waves_per_cu // wpw * wpw, "VGPRs": by_vgpr // wpw * wpw}
        if sgprs_per_wave:
            by_sgpr = self.simds_per_cu * min(self.waves_per_simd, self.pipeline.sgprs_per_simd // sgprs_per_wave)
            out["SGPRs"] = by_sgpr // wpw * wpw
        if lds_bytes_per_workgroup > 0:
            lg = self.lds.alloc_granule_bytes
            lds = -(-lds_bytes_per_workgroup // lg) * lg
            out["LDS"] = self.lds.size_bytes // lds * wpw
        out["workgroups"] = self.max_workgroups_per_cu * wpw
        return out

    def to_dict(self) -> dict[str, Any]:
        """Nested dict of plain values whose keys are the field names."""
        return dataclasses.asdict(self)

    def get(self, path: str):
        """The value of a dotted field path, e.g. ``"l2.latency_cycles"``."""
        obj = self
        for part in path.split("."):
            if not hasattr(obj, part):
                raise ValueError(f"GpuConfig has no field {path!r}")
            obj = getattr(obj, part)
        return obj

    def with_value(self, path: str, value) -> "GpuConfig":
        """A copy with the dotted field ``path`` set to ``value`` (validated like any configuration)."""
        head, _, rest = path.partition(".")
        if not hasattr(self, head) or head == "name":
            raise ValueError(f"GpuConfig has no field {path!r}")
        if not rest:
            return dataclasses.replace(self, **{head: value})
        sub = getattr(self, head)
        if not dataclasses.is_dataclass(sub) or not hasattr(sub, rest):
            raise ValueError(f"GpuConfig has no field {path!r}")
        return dataclasses.replace(self, **{head: dataclasses.replace(sub, **{rest: value})})

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "GpuConfig":
        """Build a configuration from the nested dict :meth:`to_dict` produces.

        Args:
            d: mapping with every GpuConfig field; ``lds``, ``l1``, ``scalar``,
                ``l2`` and ``dram`` are mappings of their own fields.

        Raises:
            ValueError: on unknown or missing keys (named) or invalid values.
        """
        nested = {"lds": LdsConfig, "l1": CacheConfig, "scalar": CacheConfig,
                  "l2": CacheConfig, "dram": DramConfig, "pipeline": PipelineConfig, "issue": IssueConfig}
        d = dict(d)
        d.setdefault("pipeline", dataclasses.asdict(FURY_X_PIPELINE))
        d.setdefault("issue", dataclasses.asdict(FURY_X_ISSUE))
        kwargs = _check_keys(cls, d, "")
        for key, typ in nested.items():
            sub = kwargs[key]
            if not isinstance(sub, Mapping):
                raise ValueError(f"GpuConfig: '{key}' must be a table of {typ.__name__} fields")
            kwargs[key] = typ(**_check_keys(typ, sub, key + "."))
        return cls(**kwargs)

    def to_toml(self) -> str:
        """TOML text that :func:`load_hardware` reads back into an equal configuration."""
        return tomlio.dumps(self.to_dict())


#: Keys older files may hold, and why they are refused now.
_RETIRED = {"pipeline.ta_bytes_per_cycle": "replaced by pipeline.ta_addresses_per_cycle (the texture addresser takes "
                                           "4 lane addresses a clock, so a wave64 access is 16 cycles whatever its "
                                           "width; set ta_addresses_per_cycle = 4)"}


def _check_keys(cls: type, d: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    for k in d:
        if prefix + k in _RETIRED:
            raise ValueError(f"{cls.__name__}: key {prefix + k} was {_RETIRED[prefix + k]}")
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ValueError(
            f"{cls.__name__}: unknown key(s) {', '.join(prefix + k for k in unknown)}; "
            f"expected {', '.join(names)}"
        )
    missing = [n for n in names if n not in d]
    if missing:
        raise ValueError(
            f"{cls.__name__}: missing key(s) {', '.join(prefix + k for k in missing)}"
        )
    return dict(d)


# ---------------------------------------------------------------------------
# Presets. Sources, cited by tag below:
#   [GCN]    AMD, "AMD Graphics Cores Next (GCN) Architecture", white paper, 2012.
#   [ISA3]   AMD, "AMD Graphics Core Next Architecture, Generation 3" ISA reference guide, 2016.
#   [LLVM]   LLVM AMDGPU backend user guide (AMDGPUUsage), COMPUTE_PGM_RSRC2.LDS_SIZE.
#   [OCL]    AMD Accelerated Parallel Processing OpenCL Optimization Guide (GCN chapter).
#   [FIJI]   AMD Radeon R9 Fury X product specifications (amd.com, 2015).
#   [P10]    AMD Radeon RX 480 product specifications (amd.com, 2016) and
#            AMD "Polaris architecture" white paper, 2016.
#   [GPUOPEN] AMD GPUOpen, "Understanding Memory Coalescing on GCN" (gpuopen.com/learn/
#            gcn-memory-coalescing): peak per-wave rates of the vector memory path (one
#            2x2 quad of addresses a clock; multi-channel buffer loads 16 clocks a wave).
#   [CLRX]   CLRX "GCN ISA Instruction Timings" (doc/GcnTimings.md, github.com/CLRX/CLRX-mirror at
#            fb8fbf97, 2025): the occupancy table and instruction cycles measured on GCN 1.0 to
#            1.2 (GCN 1.2 = GCN3) hardware.
#   [NAVI]   Bao et al., "NaviSim: A Highly Accurate GPU Simulator for AMD RDNA GPUs", PACT 2022
#            (doi 10.1145/3559009.3569666), sec. 1 and Fig. 1: pointer-chase latencies of an
#            R9 Nano (Fiji, 1000 MHz).
#   [BABEL]  GPU-STREAM (now BabelStream, github.com/UoB-HPC/BabelStream at 57637d57),
#            results/v2.0/furyx/ocl.txt and results/v1.0/opencl/amd-r9-fury-x.txt.
#   [LAT]    GPU pointer-chasing microbenchmarks (Mei & Chu, "Dissecting GPU memory
#            hierarchy through microbenchmarking", TPDS 2017, the method): no GCN3 number
#            for the LDS or the scalar cache: ESTIMATES.
# ---------------------------------------------------------------------------

#: Pipeline parameters of GCN3 (Fiji); see each field's source tag.
FURY_X_PIPELINE = PipelineConfig(
    # [OCL] sec. 2.4: the texture addresser takes four addresses a clock, each of up to 16 bytes (64 B/clk);
    # [GPUOPEN]: a wave's multi-channel buffer load takes 16 clocks. So a wave64 vector memory instruction
    # is 16 cycles whatever its width (a dword one too: the 4-clock case of single-dword loads, under
    # "specific cases" of coalescing the post leaves open, is not modelled: ASSUMPTION)
    ta_addresses_per_cycle=4,
    # ASSUMPTION: no published figure for GCN3's outstanding L1 misses per CU; 64 (one
    # per lane of a wave) is flagged as uncertain and varied by the sensitivity run.
    l1_miss_limit=64,
    # ASSUMPTION after [OCL] (memory channels interleaved at 256 B on GCN), with an
    # xor hash of the higher address bits (the real hash is undocumented).
    l2_interleave_bytes=256,
    # ASSUMPTION: one v_add/v_mad for the address of a memory instruction.
    address_valu_ops=1,
    sgprs_per_simd=800,          # [ISA3][LLVM] 800 SGPRs per SIMD on GFX8 (80 SGPRs -> 10 waves)
)

#: Issue rates of GCN3 on a 1/16-rate FP64 part (Fiji): cycles a wave64 instruction of each class
#: occupies its unit. [CLRX] gives every rate as measured on GCN 1.2 (= GCN3) hardware; its
#: DPFACTOR is 8 on 1/16-DP parts such as Fiji ([OCL] FP64 at 1/16 of FP32 on GCN devices other
#: than the Tahiti and Hawaii high end).
FURY_X_ISSUE = IssueConfig(
    valu=4,              # [CLRX] "All VOP2 instructions take 4 cycles"; [OCL] a wave64 on a SIMD16 in 4 cycles
    valu_mul32=16,       # [CLRX] VOP3 table: V_MUL_LO_U32, V_MUL_HI_U32/I32 16
    valu_mad64=16,       # [CLRX] VOP3 table: V_MAD_U64_U32, V_MAD_I64_I32 16
    valu_trans=16,       # [CLRX] VOP1 table: V_RCP_F32, V_RSQ_F32, V_SQRT_F32, V_EXP_F32, V_LOG_F32, V_SIN/COS_F32 16
    valu_div=16,         # [CLRX] VOP3 table: V_DIV_SCALE_F32, V_DIV_FMAS_F32, V_DIV_FIXUP_F32 16
    valu_fma32=16,       # [CLRX] VOP3 table note (1): V_FMA_F32 16 cycles except on 1/2-, 1/4- and 1/8-DP parts
    valu_shift64=32,     # [CLRX] VOP3 table: V_LSHLREV_B64, V_LSHRREV_B64, V_ASHRREV_I64 DPFACTOR*4 = 32
    valu_dp=32,          # [CLRX] V_ADD_F64, V_CVT_F64_F32, V_CVT_F32_F64, 64-bit VOPC compares: DPFACTOR*4 = 32
    valu_dp_mul=64,      # [CLRX] V_MUL_F64, V_FMA_F64, V_RCP_F64, V_SQRT_F64: DPFACTOR*8 = 64
    valu_lane=4,         # [CLRX] V_READFIRSTLANE_B32 4; ASSUMPTION: v_readlane / v_writelane the same (no source)
    salu=4,              # [CLRX] SOP1, SOP2, SOPK, SOPC instructions 4 cycles
    salu_exec=4,         # [CLRX] an SOP1/SOP2 writing EXEC: 4 cycles as any other
    salu_saveexec=8,     # [CLRX] "The S_*_SAVEEXEC_B64 instructions take 8 cycles"
    salu_setreg=8,       # [CLRX] S_SETREG_B32 and S_SETREG_IMM32_B32 8 cycles
    smem=4,              # [CLRX] SMRD table: S_LOAD_DWORD .. DWORDX4 4 cycles (issue; the latency is the cache's)
    smem_x8=8,           # [CLRX] SMRD table: S_LOAD_DWORDX8 8
    smem_x16=20,         # [CLRX] SMRD table: S_LOAD_DWORDX16 16-24: ESTIMATE, the middle
    # [OCL] sec. 2.8.3 (flow control): a taken branch costs 16 cycles, one not taken 4; [CLRX] SOPP
    # gives ~20 for a taken jump with a question mark
    branch=16,
    cbranch_taken=16,
    cbranch_untaken=4,
    waitcnt=4,           # ASSUMPTION: one issue turn (no source gives s_waitcnt's own cost; its wait is simulated)
    sopp=4,              # ASSUMPTION: one issue turn (s_nop, s_endpgm: no source)
    lds=4,               # [OCL] one instruction a wave a 4-cycle turn; the LDS's own cycles are the LDS model's
    vmem_load=4,         # [OCL] one issue turn; the texture addresser's pass is the memory model's
    vmem_store=4,
    vmem_atomic=4,
    # [CLRX] "Instruction scheduling": a 16-cycle delay between an integer V_ADD*/V_SUB*,
    # V_READFIRSTLANE or V_READLANE and a following scalar ALU instruction, and a 4-cycle penalty
    # for a conditional jump on VCCZ/EXECZ (SCC) right after the write of VCC or EXEC (SCC);
    # "masked if there are more waves than 4*CUs", i.e. when a SIMD holds more than one wave
    stall_valu_salu=16,
    stall_branch=4,
)

#: Each uncertain constant's variation in the sensitivity run: the factors applied to its value, spanning what its
#: sources allow (an estimate without one: 0.5x and 2x).
UNCERTAIN_FACTORS = {
    "lds.latency_cycles": (0.5, 2.0),           # ESTIMATE, no source
    "l1.latency_cycles": (0.8, 1.25),           # measured ([NAVI] "~190"): a reading of a plot
    "scalar.latency_cycles": (0.5, 2.0),        # ESTIMATE, no source
    "l2.latency_cycles": (0.6, 1.4),            # ESTIMATE: anywhere between the L1 hit (190) and DRAM (450)
    "dram.latency_cycles": (300 / 450, 600 / 450),  # [OCL]'s 300 to 600 cycles
    "dram.bandwidth_bytes_per_s": (385.2 / 442.1,),  # [BABEL] GPU-STREAM 1.0's Triad on an earlier driver
    "pipeline.l1_miss_limit": (0.5, 2.0),       # ASSUMPTION
    "pipeline.ta_addresses_per_cycle": (4.0,),  # [GPUOPEN] single-dword loads at 4 clocks "under specific cases"
    "pipeline.l2_interleave_bytes": (0.5, 2.0),  # ASSUMPTION
    "pipeline.address_valu_ops": (0.5, 2.0),    # ASSUMPTION (programs without compiled costs only)
    "issue.cbranch_taken": (1.25,),             # [CLRX] ~20 cycles, against [OCL]'s 16
    "issue.branch": (1.25,),                    # as cbranch_taken
    "issue.waitcnt": (0.0, 2.0),                # ASSUMPTION: no issue cost, or two turns
}

#: The constants whose values are estimates or assumptions (or measured with a spread): the sensitivity run
#: varies them (dotted field paths of GpuConfig), each by its :data:`UNCERTAIN_FACTORS`.
UNCERTAIN = tuple(UNCERTAIN_FACTORS)

FURY_X = GpuConfig(
    name="fury-x",
    cus=64,                      # [FIJI] 64 compute units (4096 stream processors / 64)
    simds_per_cu=4,              # [GCN] four SIMD16 vector units per CU
    wave_size=64,                # [GCN] 64 work-items per wavefront
    waves_per_simd=10,           # [GCN] up to 10 wavefronts per SIMD (40 per CU)
    vgprs_per_simd=256,          # [GCN][ISA3] 64 KB VGPR file per SIMD = 256 VGPRs x 64 lanes x 4 B
    vgpr_granule=4,              # [CLRX][OCL] VGPRs allocated in groups of 4 (24 VGPRs -> 10 waves)
    valu_cycles=4,               # [GCN] a wave64 instruction runs on a SIMD16 in 4 cycles
    # ESTIMATE: [GCN] documents no workgroup limit below the 40 wave slots, so none is
    # applied; set 16 to model the per-CU workgroup (barrier) limit some AMD guides cite.
    max_workgroups_per_cu=40,
    clock_hz=1_050_000_000,      # [FIJI] 1050 MHz engine clock
    lds=LdsConfig(
        size_bytes=64 * 1024,    # [GCN] 64 KB LDS per CU
        banks=32,                # [GCN] 32 banks
        bank_bytes=4,            # [GCN] each bank 4 bytes (one dword) wide
        alloc_granule_bytes=512, # [LLVM] LDS_SIZE granularity 128 dwords on GFX7 and later (GCN3 = GFX8)
        latency_cycles=64,       # [LAT] ESTIMATE: ~64 cycles conflict-free LDS access on GCN
    ),
    l1=CacheConfig(
        name="L1",
        size_bytes=16 * 1024,    # [GCN] 16 KB vector L1 per CU
        line_bytes=64,           # [GCN] 64 B cache lines
        ways=4,                  # [GCN] 4-way set associative
        replacement="lru",       # [GCN] LRU replacement
        write_policy="write-through",  # [GCN] L1 is write-through to L2
        write_allocate=False,    # [GCN] writes are passed to L2, not allocated in L1
        shared_by_cus=1,         # [GCN] one vector L1 per CU
        slices=1,                # [GCN] a single L1 array per CU
        # [NAVI] sec. 1 and Fig. 1: a pointer chase hits the vector L1 of an R9 Nano (Fiji, the Fury X's
        # chip) after ~190 cycles, load-to-use (every latency here is such a total, see eventsim)
        latency_cycles=190,
        bytes_per_cycle=64,      # [GCN] 64 B/clk L1 bandwidth per CU
    ),
    scalar=CacheConfig(
        name="scalar",
        size_bytes=16 * 1024,    # [GCN] 16 KB scalar data cache
        line_bytes=64,           # [GCN] 64 B cache lines
        ways=4,                  # [GCN] ESTIMATE: associativity not given; 4-way as the L1
        replacement="lru",       # [GCN] LRU replacement (as the other GCN caches)
        write_policy="write-through",  # [ISA3] scalar stores (GCN3) write through to L2
        write_allocate=False,    # [ISA3] no allocation on scalar write miss
        shared_by_cus=4,         # [GCN] one scalar cache shared by 4 CUs
        slices=1,                # [GCN] a single array
        latency_cycles=45,       # [LAT] ESTIMATE: scalar cache hit ~40-50 cycles
        bytes_per_cycle=16,      # [GCN] 16 B/clk scalar cache bandwidth per CU group
    ),
    l2=CacheConfig(
        name="L2",
        size_bytes=2 * 1024 * 1024,  # [FIJI] 2 MB L2
        line_bytes=64,           # [GCN] 64 B cache lines
        ways=16,                 # [GCN] 16-way set associative
        replacement="lru",       # [GCN] LRU replacement
        write_policy="write-back",  # [GCN] L2 is write-back
        write_allocate=True,     # [GCN] ESTIMATE: writes allocate in L2 (byte-masked, no fetch in hardware)
        shared_by_cus=64,        # [GCN] one L2 shared by all CUs
        slices=16,               # [FIJI] 16 L2 channels of 128 KB
        # ESTIMATE: no measured L2-hit latency of a GCN3 part was found ([NAVI] plots Fiji's without a
        # number); the middle of the L1 hit (190, measured) and the DRAM access (450, below): 320
        latency_cycles=320,
        bytes_per_cycle=16 * 64, # [GCN] 64 B/clk per L2 channel, 16 channels
    ),
    dram=DramConfig(
        # [BABEL] GPU-STREAM 2.0, OpenCL, Fury X (driver 1912.5): Triad 442.1 GB/s, Copy 429.6 GB/s, the
        # achievable rate of the 512 GB/s peak ([FIJI]: 4096-bit HBM at 1 Gb/s per pin); an earlier
        # driver measured 385 (Triad) to 400 GB/s (Mul) (GPU-STREAM 1.0)
        bandwidth_bytes_per_s=442_069_000_000,
        # ESTIMATE: [OCL] sec. 2.6.1 gives 300 to 600 cycles for a global memory read on AMD GPUs
        # (load-to-use); the middle of that range
        latency_cycles=450,
    ),
    pipeline=FURY_X_PIPELINE,
    issue=FURY_X_ISSUE,
)

RX_480 = GpuConfig(
    name="rx-480",
    cus=36,                      # [P10] 36 compute units (2304 stream processors / 64)
    simds_per_cu=4,              # [GCN] four SIMD16 per CU (unchanged in GCN4)
    wave_size=64,                # [GCN] wave64
    waves_per_simd=10,           # [GCN] 10 wave slots per SIMD
    vgprs_per_simd=256,          # [GCN] 256 VGPRs per lane per SIMD
    vgpr_granule=4,              # [CLRX] VGPRs allocated in groups of 4
    valu_cycles=4,               # [GCN] wave64 on SIMD16: 4 cycles
    max_workgroups_per_cu=40,    # ESTIMATE: as Fury X (no limit below the wave slots)
    clock_hz=1_266_000_000,      # [P10] 1266 MHz boost clock
    lds=LdsConfig(
        size_bytes=64 * 1024,    # [GCN] 64 KB LDS per CU
        banks=32,                # [GCN] 32 banks
        bank_bytes=4,            # [GCN] 4 B banks
        alloc_granule_bytes=512, # [LLVM] 128-dword granularity (GFX8)
        latency_cycles=64,       # [LAT] ESTIMATE, as Fury X
    ),
    l1=CacheConfig(
        name="L1",
        size_bytes=16 * 1024,    # [P10] 16 KB vector L1 per CU
        line_bytes=64,           # [GCN] 64 B lines
        ways=4,                  # [GCN] 4-way
        replacement="lru",       # [GCN] LRU
        write_policy="write-through",  # [GCN] write-through
        write_allocate=False,    # [GCN] no write allocation
        shared_by_cus=1,         # [GCN] one per CU
        slices=1,                # [GCN] single array
        latency_cycles=190,      # [NAVI] as Fury X: GCN4 keeps GCN3's CU and L1 (measured on Fiji)
        bytes_per_cycle=64,      # [GCN] 64 B/clk per CU
    ),
    scalar=CacheConfig(
        name="scalar",
        size_bytes=16 * 1024,    # [GCN] 16 KB scalar cache
        line_bytes=64,           # [GCN] 64 B lines
        ways=4,                  # [GCN] ESTIMATE: 4-way
        replacement="lru",       # [GCN] LRU
        write_policy="write-through",  # [ISA3] write-through
        write_allocate=False,    # [ISA3] no write allocation
        shared_by_cus=4,         # [GCN] shared by 4 CUs (36 = 9 groups of 4)
        slices=1,                # [GCN] single array
        latency_cycles=45,       # [LAT] ESTIMATE
        bytes_per_cycle=16,      # [GCN] 16 B/clk
    ),
    l2=CacheConfig(
        name="L2",
        size_bytes=2 * 1024 * 1024,  # [P10] 2 MB L2
        line_bytes=64,           # [GCN] 64 B lines
        ways=16,                 # [GCN] 16-way
        replacement="lru",       # [GCN] LRU
        write_policy="write-back",  # [GCN] write-back
        write_allocate=True,     # [GCN] ESTIMATE, as Fury X
        shared_by_cus=36,        # [GCN] shared by all CUs
        slices=8,                # [P10] 256-bit GDDR5 = 8 x 32-bit channels, one 256 KB L2 slice each
        latency_cycles=320,      # ESTIMATE, as Fury X
        bytes_per_cycle=8 * 64,  # [GCN] 64 B/clk per channel, 8 channels
    ),
    dram=DramConfig(
        # ESTIMATE: no GPU-STREAM result of an RX 480 was found; the Fury X's achievable share of its peak
        # ([BABEL], 442.1 of 512 GB/s) of the RX 480's 256 GB/s peak ([P10]: 256-bit GDDR5 at 8 Gb/s)
        bandwidth_bytes_per_s=221_035_000_000,
        latency_cycles=450,      # ESTIMATE, as Fury X ([OCL] sec. 2.6.1: 300 to 600 cycles)
    ),
    pipeline=FURY_X_PIPELINE,    # GCN4 keeps GCN3's CU and TA (sources as Fury X)
    issue=FURY_X_ISSUE,          # GCN4 keeps GCN3's instruction rates; Polaris 10 is also a 1/16-DP part ([P10])
)

#: Presets by the names :func:`load_hardware` accepts.
PRESETS: dict[str, GpuConfig] = {FURY_X.name: FURY_X, RX_480.name: RX_480}


def load_hardware(path_or_name: str | os.PathLike[str]) -> GpuConfig:
    """Load a GPU description from a preset name or a TOML file.

    Args:
        path_or_name: a preset name ("fury-x", "rx-480") or the path of a TOML
            file with the keys documented in this module's docstring.

    Returns:
        The configuration.

    Raises:
        TypeError: ``path_or_name`` is neither a string nor a path.
        ValueError: unknown preset, missing file, invalid TOML, or an invalid
            or incomplete configuration (the message names the key).
    """
    if isinstance(path_or_name, bool) or not isinstance(path_or_name, (str, os.PathLike)):
        raise TypeError(f"load_hardware: expected a preset name ({', '.join(PRESETS)}) or a TOML file path, got "
                        f"{type(path_or_name).__name__} {path_or_name!r}")
    key = os.fspath(path_or_name)
    if key in PRESETS:
        return PRESETS[key]
    if not os.path.isfile(key):
        raise ValueError(
            f"load_hardware: {key!r} is neither a preset ({', '.join(PRESETS)}) "
            f"nor an existing TOML file"
        )
    with open(key, "rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"load_hardware: {key}: invalid TOML: {e}") from e
    return GpuConfig.from_dict(data)


def as_gpu(gpu, arg: str = "gpu") -> GpuConfig:
    """A GPU given to the API as a :class:`GpuConfig`, a preset name or the path of a TOML file.

    Args:
        gpu: the configuration, ``"fury-x"``, ``"rx-480"`` or a TOML file (str or path).
        arg: the argument's name, for the message.

    Returns:
        The configuration.

    Raises:
        TypeError: ``gpu`` is none of these.
        ValueError: an unknown preset, a missing file or an invalid description (see :func:`load_hardware`).
    """
    if isinstance(gpu, GpuConfig):
        return gpu
    if isinstance(gpu, (str, os.PathLike)) and not isinstance(gpu, bool):
        return load_hardware(gpu)
    raise TypeError(f"{arg} must be a GpuConfig or a preset name ({', '.join(PRESETS)}) or a TOML file, "
                    f"got {type(gpu).__name__} {gpu!r}")
