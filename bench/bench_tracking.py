"""Tracking alone: FrameTracker over whole sequences against ground truth, beside the encoder.

    python -m bench.bench_tracking SEQ [SEQ ...] [--set '{"encoder_prior": "absolute"}']
                                   [--encoder-scale 1.005] [--frames N] [--save | --check]

Per sequence: ATE of the middle camera (cm, the first pose known: no alignment, as
runner.trajectory_metrics), RMSE of the rotation error (deg, angle of T_gt^-1 T_est), the same
for the bare encoder pose, the fraction of frames tracking ends nearer the truth than the
encoder pose, the estimated encoder scale, and the median seconds per frame of tracking.
A row is named by the sequence folder's name, the overrides (`variant`) and the frames.
The map is not built (the geometric method needs none); `tracking.method: render` needs the
map and is measured with `rigsplat run` instead. `--encoder-scale K` multiplies every reported
motor angle by K (an encoder that reads K x the true turn).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import add_check_option, finish, write_results  # noqa: E402
from gs_core.config import SlamConfig  # noqa: E402
from gs_core.geometry import invert  # noqa: E402
from gs_core.pipeline import FrameTracker  # noqa: E402
from gs_conversions.sources import from_path  # noqa: E402
from gs_core.trajectory import ate  # noqa: E402


def angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    R = T_a[:3, :3].T @ T_b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def track_sequence(path: str, overrides: dict, encoder_scale: float = 1.0, frames: int = 0) -> dict:
    source = from_path(path)
    config = SlamConfig.from_dict({"tracking": overrides})
    tracker = FrameTracker(source.rig, config, torch.device("cpu"))
    truth, tracked, encoder, seconds = [], [], [], []
    for count, frame in enumerate(source.frames()):
        if frames and count >= frames:
            break
        frame = dataclasses.replace(frame, motor_angle=frame.motor_angle * encoder_scale)
        clock = time.perf_counter()
        result = tracker.track(frame, None, frame.T_world_rig_gt if count == 0 else None)
        seconds.append(time.perf_counter() - clock)
        if count == 0:
            T_world_base = frame.T_world_rig_gt @ invert(source.rig.motor_transform(frame.motor_angle))
        truth.append(frame.T_world_rig_gt)
        tracked.append(result.T_world_rig)
        encoder.append(T_world_base @ source.rig.motor_transform(frame.motor_angle))
    gt, est, enc = np.stack(truth), np.stack(tracked), np.stack(encoder)
    mid = source.rig.camera("mid").T_base_cam
    nearer = [np.linalg.norm((invert(g) @ e)[:3, 3]) < np.linalg.norm((invert(g) @ b)[:3, 3])
              for g, e, b in zip(gt[1:], est[1:], enc[1:])]
    return {
        "sequence": Path(path).name, "variant": json.dumps(overrides, sort_keys=True), "frames": len(gt),
        "encoder_scale_injected": encoder_scale,
        "ate_cm_mid": round(100 * ate(gt @ mid, est @ mid, align=False).summary()["rmse_m"], 4),
        "rotation_deg": round(float(np.sqrt(np.mean([angle_deg(g, e) ** 2 for g, e in zip(gt, est)]))), 4),
        "encoder_ate_cm_mid": round(100 * ate(gt @ mid, enc @ mid, align=False).summary()["rmse_m"], 4),
        "encoder_rotation_deg": round(float(np.sqrt(np.mean([angle_deg(g, e) ** 2 for g, e in zip(gt, enc)]))), 4),
        "nearer_than_encoder": round(float(np.mean(nearer)), 3),
        "encoder_scale_estimate": round(tracker.predictor.scale, 6),
        "median_s_per_frame": round(float(np.median(seconds[1:])), 4),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sequences", nargs="+")
    parser.add_argument("--set", default="{}", help="tracking.* overrides as JSON")
    parser.add_argument("--encoder-scale", type=float, default=1.0)
    parser.add_argument("--frames", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--save", action="store_true", help="write bench/results/tracking.json")
    add_check_option(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    runs = []
    for path in args.sequences:
        runs.append(track_sequence(path, json.loads(args.set), args.encoder_scale, args.frames))
        print(json.dumps(runs[-1]), flush=True)
    if args.save or args.check:
        write_results("tracking", {"runs": runs}, check=args.check)
    for run in runs:
        print(f"{run['sequence']} {run['variant']}: ATE mid {run['ate_cm_mid']:.3f} cm, rotation "
              f"{run['rotation_deg']:.3f} deg (encoder alone {run['encoder_ate_cm_mid']:.3f} cm), "
              f"{run['median_s_per_frame']:.3f} s a frame")
    return finish({"runs": runs}, args.check, "tracking")


if __name__ == "__main__":
    sys.exit(main())
