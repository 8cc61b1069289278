"""Regenerate the bags in bags/ from the simulator (fixed seeds: the same bytes of images).

    python scripts/make_bags.py            (or: make bags)

sample_room3_160x120: 40 frames of `room` at 3 degrees a frame, clean, 160x120, mcap.
Used by the replay tests and by `make demo`. About 4 MiB.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

from gs_conversions.bagio import write_bag
from gs_core.sources import simulated

BAGS = Path(__file__).resolve().parents[1] / "bags"
RECIPES = {
    "sample_room3_160x120": dict(scene="room", deg=3.0, noise=None, frames=40, width=160, height=120, seed=0),
}


def main() -> int:
    for name, recipe in RECIPES.items():
        target = BAGS / name
        if target.exists():
            shutil.rmtree(target)
        source = simulated(**recipe)
        count = write_bag(target, source.rig, source.frames())
        size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
        print(f"{target}: {count} frames, {size / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
