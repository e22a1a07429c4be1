"""Events written by hand for the replay, coalescer and memory tests."""

import numpy as np

from cachemodel.trace import Events


def events_of(per_lane, n_lanes: int | None = None) -> Events:
    """Events from a list (one entry per lane) of lists of ``(pc, addr)``, at depth 0.

    Args:
        per_lane: each lane's events in its program order.
        n_lanes: lanes of the dispatch (default: one per entry of ``per_lane``).
    """
    lane, pc, addr = [], [], []
    for ln, evs in enumerate(per_lane):
        for p, a in evs:
            lane.append(ln)
            pc.append(p)
            addr.append(a)
    return Events(lane=np.array(lane, np.uint32), pc=np.array(pc, np.uint16), addr=np.array(addr, np.uint64),
                  depth=np.zeros(len(lane), np.uint8), n_lanes=len(per_lane) if n_lanes is None else n_lanes)
