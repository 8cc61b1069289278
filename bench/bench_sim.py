"""Simulator throughput: 120 frames x 3 cameras at 320x240, clean and with `n1` noise.

Run from the repository root: `.venv/bin/python -m bench.bench_sim [--short] [--check]`.
Writes bench/results/sim.json. Scene building and GL set-up happen once per simulator and
are reported apart from the per-sequence time, which is what a dataset export pays per run.
--short: the clean room only, 30 frames, three runs (a quick look; its time per image carries
more of each sequence's start-up than the full run's, so --check holds it loosely); --check:
see bench/common.py.
"""
from __future__ import annotations

import argparse
import statistics
import time

from bench.common import add_check_option, finish, write_results
from gs_core.sim import RigSimulator, SimConfig

FRAMES = 120
WIDTH, HEIGHT = 320, 240
RUNS = 3


def _time_sequence(sim: RigSimulator) -> float:
    start = time.perf_counter()
    for frame in sim.frames():
        assert len(frame.images) == len(sim.rig.cameras)
    return time.perf_counter() - start


def bench_variant(scene: str, noise: str | None, frames: int = FRAMES, repeats: int = RUNS) -> dict:
    config = SimConfig(scene=scene, noise=noise, frames=frames, width=WIDTH, height=HEIGHT)
    start = time.perf_counter()
    with RigSimulator(config) as sim:
        setup_s = time.perf_counter() - start
        cameras = len(sim.rig.cameras)
        runs = [_time_sequence(sim) for _ in range(repeats)]
    seconds = statistics.median(runs)
    return {
        "scene": scene,
        "noise": noise or "clean",
        "setup_s": round(setup_s, 3),
        "runs_s": [round(r, 3) for r in runs],
        "seconds_per_sequence": round(seconds, 3),
        "ms_per_image": round(1000.0 * seconds / (frames * cameras), 2),
        "frames": frames,
        "cameras": cameras,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", action="store_true", help="the clean room only, 30 frames, three runs")
    add_check_option(parser)
    args = parser.parse_args(argv)
    if args.short:
        frames, repeats, variants = 30, 3, [("room", None)]
    else:
        frames, repeats, variants = FRAMES, RUNS, [(s, n) for s in ("room", "office") for n in (None, "n1")]
    measured = [bench_variant(scene, noise, frames, repeats) for scene, noise in variants]
    for v in measured:
        print(f"{v['scene']:>6} {v['noise']:>5}: {v['seconds_per_sequence']:.2f} s per sequence, "
              f"{v['ms_per_image']:.2f} ms per image (setup {v['setup_s']:.2f} s)")
    figures = {"size": [WIDTH, HEIGHT], "frames": frames, "runs": repeats, "variants": measured}
    print(f"wrote {write_results('sim', figures, args.check)}")
    return finish(figures, args.check, "sim")


if __name__ == "__main__":
    raise SystemExit(main())
