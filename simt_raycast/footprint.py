"""How much memory a run of traversal and simulation holds: the figures behind every memory check.

:func:`simt_raycast.experiment.memory_estimate` (one comparison in one process) and
:func:`cell_peak_bytes` (one cell on a worker process, which :mod:`simt_raycast.cells` schedules by) are
built from these measured costs; they import nothing that loads Warp, so the command line can check a
request before it starts.
"""

from __future__ import annotations

#: Bytes a ray costs while its set is traced, beyond the events of a slice: the
#: ray set (directions, and origins for secondary rays: 28 B; constant fields
#: are stride-0 views), Embree's hits (8 B), the previous generation kept while
#: the next is made (28 + 8 B) and Embree's and the generator's temporaries.
#: Measured peak on Sponza bounce 1 (see README, "Memory") stays below this.
BYTES_PER_RAY = 110
#: Bytes a ray costs in each kept run: hits (tri, t) and four int32 counters.
BYTES_PER_KEPT_RAY = 24
#: Bytes of a slice per lane: its events (up to about 100 a ray on the shared
#: scenes, 15 B each, held by the traversal and a second worker's copy) and the
#: simulator's per-event temporaries. Measured: slices of 65,536 lanes on Sponza
#: and Conference at 1024x768 add 0.4-0.7 GB over the rest (~7,000 B a lane).
BYTES_PER_SLICE_LANE = 8_000
#: The interpreter, Warp, Embree's BVH and the scene: a fixed cost.
BASE_BYTES = 400 << 20

#: A worker process running one cell (see :func:`cell_peak_bytes`), beyond its ray set and its event
#: simulation's instruction store: the interpreter, Warp and the kernels, the scene, its trees and
#: Embree's, a slice of 65,536 lanes' events and the simulator's temporaries. Measured on Sponza at
#: 512x384 (bounce 1, every variant): 430 to 470 MiB a worker beyond the store, ray set included.
WORKER_BYTES = 430 << 20
#: Bytes the event simulation's instruction store holds a wave (its remaining wave instructions, 9 B
#: each, and their line requests, 16 B each), by family: the most over the variants of the family of
#: the store's peak bytes over the waves it then holds, on Sponza bounce-1 rays at 512x384
#: (``python bench/store_footprint.py``, 2026-12-17: stack-global 52,262, stackless 101,120,
#: stream-child-inplace 119,996, partition-copy 248,823, mbvh-stream 62,057, drst 111,966), times 1.25
#: for the deeper second and third bounces (partition-inplace on bounce 2 peaked at 1.25 GB a worker,
#: 1.0 GB on bounce 1, with the earlier 20-byte instructions). Deeper trees give more.
STORE_BYTES_PER_WAVE = {"stack": 66_000, "stackless": 127_000, "stream": 150_000, "partition": 312_000,
                        "mbvh": 78_000, "drst": 140_000}
#: The store holds the resident waves and the piece being fed: measured 1.5 to 1.7 times the resident ones.
STORE_WAVES_PER_RESIDENT = 1.7


def cell_peak_bytes(family: str, resident_waves: int, n_rays: int) -> int:
    """An estimate of the peak resident bytes of a worker process running one cell.

    Args:
        family: the variant's family name (:data:`STORE_BYTES_PER_WAVE`; another takes the largest).
        resident_waves: the waves the GPU model holds at once (CUs x the kernel's waves a CU).
        n_rays: the cell's rays (at most).

    Returns:
        :data:`WORKER_BYTES`, the ray set at :data:`BYTES_PER_RAY` and the instruction store.
    """
    per_wave = STORE_BYTES_PER_WAVE.get(family, max(STORE_BYTES_PER_WAVE.values()))
    waves = min(int(resident_waves) * STORE_WAVES_PER_RESIDENT, -(-int(n_rays) // 64) + int(resident_waves))
    return int(WORKER_BYTES + BYTES_PER_RAY * int(n_rays) + per_wave * waves)
