"""What the mapper's save before each acknowledgement costs (`autosave_every: 1`).

Run from the repository root: `.venv/bin/python -m bench.bench_state`. Writes
bench/results/state.json. The state is the size of the end of a whole turn at 320x240
(about 250k Gaussians in each of the two maps with Adam moments, 25 keyframes of three
cameras and 25 rand-list frames), built synthetically so the figure needs no SLAM run.
The first save writes every stored frame's images; later saves only the maps and poses.
--check: see bench/common.py.
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import add_check_option, finish, write_results
from gs_core.config import SlamConfig
from gs_core.frames import CameraImage, RigFrameData
from gs_core.keyframes import StoredFrame
from gs_core.map_sync import MapPublisher
from gs_core.pipeline import MapBuilder
from gs_core.rig import default_rig
from gs_core.state import STATE_FILE, load_state, save_state

GAUSSIANS = 250_000
STORED = 25
SAVES = 7


def end_of_turn_builder() -> MapBuilder:
    rig = default_rig(320, 240)
    builder = MapBuilder(rig, SlamConfig(), torch.device("cpu"))
    for gmap in (builder.map, builder.tracking_map):
        gmap.append(torch.randn(GAUSSIANS, 3), torch.full((GAUSSIANS,), -4.0), torch.rand(GAUSSIANS, 3),
                    torch.zeros(GAUSSIANS), anchor_frame=0, anchor_time=0.0)
    builder.mapper.bind(builder.map)
    sum(p.sum() for p in builder.map.parameters().values()).backward()
    builder.mapper.optimizer.step()                     # fills the Adam moments
    rng = np.random.default_rng(0)

    def image() -> CameraImage:
        return CameraImage(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), rng.random((240, 320), np.float32))
    for k in range(STORED):
        index = 5 * k
        builder.keyframes.keyframes.append(StoredFrame(index, index / 30, np.eye(4), RigFrameData(
            index, index / 30, 0.0, {name: image() for name in rig.camera_names}), "keyframe"))
        builder.keyframes.rand_list.append(StoredFrame(index + 2, (index + 2) / 30, np.eye(4), RigFrameData(
            index + 2, (index + 2) / 30, 0.0, {"mid": image()}), "rand"))
    for index in range(5 * STORED):
        builder.poses[index], builder.timestamps[index] = np.eye(4), index / 30
        builder.motor_angles[index] = 0.05 * index
    return builder


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_check_option(parser)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    builder = end_of_turn_builder()
    folder = Path(tempfile.mkdtemp(prefix="rigsplat-bench-state-", dir=Path.cwd()))
    try:
        seconds = []
        for _ in range(SAVES):
            start = time.perf_counter()
            save_state(folder, builder, MapPublisher())
            seconds.append(time.perf_counter() - start)
        state_mib = (folder / STATE_FILE).stat().st_size / 2 ** 20
        frames_mib = sum(p.stat().st_size for p in folder.glob("frames-*/*")) / 2 ** 20
        start = time.perf_counter()
        load_state(folder)
        load_s = time.perf_counter() - start
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    figures = {"gaussians_per_map": GAUSSIANS, "stored_frames": 2 * STORED, "state_file_mib": round(state_mib, 1),
               "stored_images_mib": round(frames_mib, 1), "first_save_s": round(seconds[0], 3),
               "later_saves_s": [round(s, 3) for s in seconds[1:]],
               "later_save_median_s": round(statistics.median(seconds[1:]), 3), "load_s": round(load_s, 3)}
    path = write_results("state", figures, args.check)
    print(f"{path}: {figures}")
    return finish(figures, args.check, "state")


if __name__ == "__main__":
    raise SystemExit(main())
