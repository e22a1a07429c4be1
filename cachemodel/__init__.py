"""cachemodel: replay per-lane memory traces as a GCN GPU would.

It consumes the trace contract (:mod:`cachemodel.trace`) and knows nothing of
rays or BVHs: hardware presets, wavefront replay, coalescer, LDS banks,
caches, dispatch and interleaving, timing, statistics.

Typical use::

    from cachemodel import read_trace, simulate, FURY_X
    trace = read_trace("sponza_b1.npz")
    result = simulate(trace.program, trace.events, FURY_X)
    print(result.report())
"""

from . import _warp  # noqa: F401  (initialises Warp quietly)
from .cache import CacheResult, CacheState, CacheStats, NO_LINE, next_level_requests
from .cache import simulate as simulate_cache
from .hardware import FURY_X, PRESETS, RX_480, CacheConfig, DramConfig, GpuConfig, LdsConfig, load_hardware
from .program import If, Instr, Kind, Loop, Op, Program, Seq, Space
from .replay import ReplayError, ReplayResult, replay
from .simulate import SimulationResult, Simulator, simulate, simulate_trace
from .timing import Calibration, TimingEstimate, load_calibration
from .trace import (Events, Trace, TraceFormatError, TraceReader, TraceWriter, open_trace, read_meta, read_trace,
                    validate_events, write_trace)

__all__ = [
    "CacheConfig", "CacheResult", "CacheState", "CacheStats", "Calibration", "DramConfig", "Events", "FURY_X",
    "GpuConfig", "If", "Instr", "Kind", "LdsConfig", "Loop", "NO_LINE", "Op", "PRESETS", "Program", "RX_480",
    "ReplayError", "ReplayResult", "Seq", "SimulationResult", "Simulator", "Space", "TimingEstimate", "Trace",
    "TraceFormatError", "TraceReader", "TraceWriter", "load_calibration", "load_hardware", "next_level_requests", "open_trace", "read_meta", "read_trace",
    "replay", "simulate", "simulate_cache", "simulate_trace", "validate_events", "write_trace",
]
