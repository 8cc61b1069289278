"""Simulator throughput: 120 frames x 3 cameras at 320x240, clean and with `n1` noise.

Run from the repository root: `.venv/bin/python -m bench.bench_sim`. Writes
bench/results/sim.json. Scene building and GL set-up happen once per simulator and are
reported apart from the per-sequence time, which is what a dataset export pays per run.
"""
from __future__ import annotations

import statistics
import time

from bench.common import write_results
from gs_core.sim import RigSimulator, SimConfig

FRAMES = 120
WIDTH, HEIGHT = 320, 240
RUNS = 3


def _time_sequence(sim: RigSimulator) -> float:
    start = time.perf_counter()
    for frame in sim.frames():
        assert len(frame.images) == len(sim.rig.cameras)
    return time.perf_counter() - start


def bench_variant(scene: str, noise: str | None) -> dict:
    config = SimConfig(scene=scene, noise=noise, frames=FRAMES, width=WIDTH, height=HEIGHT)
    start = time.perf_counter()
    with RigSimulator(config) as sim:
        setup_s = time.perf_counter() - start
        cameras = len(sim.rig.cameras)
        runs = [_time_sequence(sim) for _ in range(RUNS)]
    seconds = statistics.median(runs)
    return {
        "scene": scene,
        "noise": noise or "clean",
        "setup_s": round(setup_s, 3),
        "runs_s": [round(r, 3) for r in runs],
        "seconds_per_sequence": round(seconds, 3),
        "ms_per_image": round(1000.0 * seconds / (FRAMES * cameras), 2),
        "frames": FRAMES,
        "cameras": cameras,
    }


def main() -> None:
    variants = [bench_variant(scene, noise) for scene in ("room", "office") for noise in (None, "n1")]
    for v in variants:
        print(f"{v['scene']:>6} {v['noise']:>5}: {v['seconds_per_sequence']:.2f} s per sequence, "
              f"{v['ms_per_image']:.2f} ms per image (setup {v['setup_s']:.2f} s)")
    path = write_results("sim", {"size": [WIDTH, HEIGHT], "frames": FRAMES, "runs": RUNS,
                                 "variants": variants})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
