"""The event simulation's instruction store at its peak, per wave it holds: the measurement behind
``simt_raycast.footprint.STORE_BYTES_PER_WAVE`` (which the table's worker processes are scheduled by).

Run ``python bench/store_footprint.py [--scene sponza] [--resolution 512x384] [--kinds bounce1]``.

Each variant's rays are traced slice by slice into a Simulator, as ``run`` and ``table`` do; after
every chunk appended to the store, its used bytes and the waves it holds are read, and the peak's
bytes a wave are reported, with the most of each family. ``footprint`` takes that most times 1.25 for
the deeper second and third bounces (see its comment). Falls back to the built-in ``interior`` scene
when the scene folder is absent.
"""

from __future__ import annotations

import argparse
import sys

import cachemodel.eventsim as eventsim
from bench_simulate import _StageClock, scene_and_accel, streamed
from cachemodel.hardware import FURY_X
from simt_raycast.rays import make_rays
from simt_raycast.variants import VARIANTS, get_variant

_USED = (("k_pc", "nk"), ("k_lds", "nk"), ("k_req", "nk"), ("q_line", "nq"), ("q_full", "nq"),
         ("w_kstart", "nw"), ("w_kend", "nw"), ("w_gid", "nw"))


class _StorePeak:
    """Watches every instruction store's appends: the most bytes used, and the waves held then."""

    def __init__(self):
        self.bytes = self.waves = 0
        real = eventsim._InstructionStore.append

        def append(store, *a, **k):
            out = real(store, *a, **k)
            used = sum(getattr(store, name)[:getattr(store, n)].nbytes for name, n in _USED)
            if used > self.bytes:
                self.bytes, self.waves = used, store.nw
            return out

        eventsim._InstructionStore.append = append

    def take(self) -> tuple[int, int]:
        out = (self.bytes, self.waves)
        self.bytes = self.waves = 0
        return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="sponza")
    ap.add_argument("--resolution", default="512x384")
    ap.add_argument("--kinds", default="bounce1")
    ap.add_argument("--variants", default="all")
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.resolution.split("x"))
    scene, acc = scene_and_accel(args.scene)
    variants = list(VARIANTS) if args.variants == "all" else args.variants.split(",")
    peak = _StorePeak()
    clock = _StageClock()
    most: dict[str, int] = {}
    print(f"{scene.name}, {args.resolution} tile8, fury-x: the instruction store at its peak\n")
    print("| rays | variant | family | store peak MB | waves held | bytes a wave |")
    print("|---|---|---|---:|---:|---:|")
    for kind in args.kinds.split(","):
        rays = make_rays(scene, kind, w, h, order="tile8")
        for v in variants:
            streamed(v, acc, rays, FURY_X, clock)
            used, waves = peak.take()
            family = get_variant(v).family.name
            per_wave = used // max(waves, 1)
            most[family] = max(most.get(family, 0), per_wave)
            print(f"| {kind} | {v} | {family} | {used / 1e6:.0f} | {waves:,} | {per_wave:,} |", flush=True)
    print("\nThe most a wave by family, and times 1.25 (footprint.STORE_BYTES_PER_WAVE):")
    for family, b in most.items():
        print(f"  {family}: {b:,} B, x1.25 = {int(b * 1.25):,} B")
    return 0


if __name__ == "__main__":
    sys.exit(main())
