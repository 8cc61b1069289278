"""The SLAM through real cameras: their own clocks, exposure, optics, noise and
compression, against the same turn through ideal cameras.

    python -m bench.bench_cameras [--cases r1 triggered45 ...] [--size 320x240] [--frames N]

Each case is a simulated whole turn (CASES: scene, degrees a frame, frames a second, noise
variant, camera effects from gs_core.sim.effects, and whether the images keep their own
times). Each row: ATE (mid camera, first pose known) and rotation error; keyframe and other
PSNR against the observed images, raw and after each view's exposure is fitted
(psnr_aligned); keyframe PSNR against the noise-free images (each camera image rendered
clean at its true pose, for the frames scored); Gaussians; seconds a frame. Results go to
bench/results/cameras.json, each run's outputs to bench/results/camera_runs/<case>/.
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from bench.bench_slam import summarise
from bench.common import RESULTS_DIR, add_check_option, finish, write_results
from gs_conversions.image_transport import (compressed_color, compressed_color_to_numpy, compressed_depth,
                                           compressed_depth_to_numpy)
from gs_core.config import SlamConfig
from gs_core.dataset import read_trajectory
from gs_core.gaussian_map import GaussianMap
from gs_core.image_time import image_camera
from gs_core.metrics import psnr
from gs_core.raster import render
from gs_core.view_eval import aligned_psnr
from gs_core.runner import run_sequence
from gs_core.sim import RigSimulator, SimConfig
from gs_core.sim.effects import CameraEffects
from gs_core.sources import FrameSource

OFFSETS = {"color_offsets_ms": (9.0, 0.0, -14.0), "depth_offsets_ms": (-6.0, -6.0, -6.0)}
TURN_45 = {"deg_per_frame": 3.0, "fps": 15.0}     # 45 degrees/s, the paper's real rig


@dataclasses.dataclass(frozen=True)
class Case:
    sim: dict                                      # SimConfig fields
    strip_times: bool = False                      # the ablation: every image at the frame's stamp
    slam: dict = dataclasses.field(default_factory=dict)     # SlamConfig overrides
    registration_px: tuple[float, float] | None = None       # the calibration's depth_registration_px
    # "compressed": each image through CompressedImage (JPEG at image_transport's default
    # quality) and compressedDepth (PNG), as realsense2_camera publishes them by default
    transport: str = "raw"


OFFICE_EFFECTS = CameraEffects(color_offsets_ms=(-11.0, 0.0, 7.0), depth_offsets_ms=(4.0, 4.0, 4.0), exposure=0.15,
                               vignetting=0.35, blur_px=0.7, full_well=2500.0, read_noise_dn=2.0, jpeg_quality=85,
                               depth_max_m=3.3)
WORKSHOP_EFFECTS = CameraEffects(exposure=0.08, vignetting=0.2, blur_px=0.5, full_well=6000.0, jpeg_quality=75,
                                 depth_max_m=4.0)
CASES = {
    "triggered45": Case({"scene": "room", "noise": "n1", **TURN_45}),
    "triggered45_compressed": Case({"scene": "room", "noise": "n1", **TURN_45}, transport="compressed"),
    "free45": Case({"scene": "room", "noise": "n1", "effects": CameraEffects(**OFFSETS), **TURN_45}),
    "free45_frame_time": Case({"scene": "room", "noise": "n1", "effects": CameraEffects(**OFFSETS), **TURN_45},
                              strip_times=True),
    "r1": Case({"scene": "room", "noise": "r1", **TURN_45}),
    "r1_calibrated": Case({"scene": "room", "noise": "r1", **TURN_45}, registration_px=(1.0, 0.0)),
    "r1_calibrated_exposure_none": Case({"scene": "room", "noise": "r1", **TURN_45}, registration_px=(1.0, 0.0),
                                        slam={"exposure": {"mode": "none"}}),
    # Not tuned on: other scenes, depth noise and magnitudes, each against its own turn without them.
    "office_cameras": Case({"scene": "office", "noise": "n1", "effects": OFFICE_EFFECTS, **TURN_45}),
    "office_n1": Case({"scene": "office", "noise": "n1", **TURN_45}),
    "workshop_cameras": Case({"scene": "workshop", "noise": "n1", "depth_noise": "kinect-disparity",
                              "effects": WORKSHOP_EFFECTS, **TURN_45}),
    "workshop_n1": Case({"scene": "workshop", "noise": "n1", "depth_noise": "kinect-disparity", **TURN_45}),
}


JPEG_QUALITY = 80        # image_transport's compressed default


def through_compressed_transport(image):
    """The image as a subscriber to the compressed topics gets it back."""
    rgb = compressed_color_to_numpy(compressed_color(image.rgb, 0, "", "jpeg", JPEG_QUALITY))
    depth = compressed_depth_to_numpy(compressed_depth(image.depth, 0, ""))
    return dataclasses.replace(image, rgb=rgb, depth=depth)


def frames_of(simulator: RigSimulator, case: Case):
    def frames():
        for frame in simulator.frames():
            if case.strip_times:      # the ablation: every image at the frame's stamp
                frame.images = {n: dataclasses.replace(i, color_time=None, depth_time=None)
                                for n, i in frame.images.items()}
            if case.transport == "compressed":
                frame.images = {n: through_compressed_transport(i) for n, i in frame.images.items()}
            yield frame
    return frames


def clean_psnr(simulator: RigSimulator, out: Path, stride: int) -> dict:
    """PSNR of the map, rendered at the estimated poses, against each camera image rendered
    clean at its true pose (every stride-th frame): what the map is worth without the
    cameras' noise, exposure and compression. Raw, and with each view's affine exposure
    fitted: the map's brightness is the first image's exposure, which no camera reports."""
    gmap = GaussianMap.load_ply(out / "map.ply")
    stamps, poses = read_trajectory(out / "trajectory.txt")
    by_stamp = {round(float(s), 6): p for s, p in zip(stamps, poses)}
    scores = {"psnr_db_clean_mid": [], "psnr_db_clean_all": [], "psnr_aligned_db_clean_mid": [],
              "psnr_aligned_db_clean_all": []}
    for index in range(0, simulator.num_frames, stride):
        frame = simulator.frame(index)
        pose = by_stamp.get(round(frame.timestamp, 6))
        if pose is None:
            continue
        for name in simulator.rig.camera_names:
            camera = image_camera(simulator.rig, frame, name)
            clean = simulator.render(camera, frame.T_world_rig_gt @ camera.T_base_cam).rgb
            with torch.no_grad():
                output = render(gmap, [camera], pose)[0]
            truth = torch.as_tensor(clean / 255.0, dtype=output.color.dtype)
            values = {"psnr_db_clean": float(psnr(output.color.clamp(0, 1), truth)),
                      "psnr_aligned_db_clean": aligned_psnr(output, truth)}
            for key, value in values.items():
                for which in ("all", "mid") if name == simulator.rig.middle_camera else ("all",):
                    if value is not None:
                        scores[f"{key}_{which}"].append(value)
    return {k: round(float(np.mean(v)), 2) for k, v in scores.items() if v}


def run_case(name: str, width: int, height: int, frames: int | None) -> dict:
    case = CASES[name]
    config = SlamConfig.from_dict(case.slam)
    simulator = RigSimulator(SimConfig(width=width, height=height, frames=frames, **case.sim))
    rig = simulator.rig
    if case.registration_px is not None:
        rig = dataclasses.replace(rig, cameras=tuple(dataclasses.replace(c, depth_registration_px=case.registration_px)
                                                     for c in rig.cameras))
    source = FrameSource(rig, frames_of(simulator, case), simulator.num_frames, name)
    out = RESULTS_DIR / "camera_runs" / name
    shutil.rmtree(out, ignore_errors=True)
    started = time.perf_counter()
    metrics = run_sequence(source, out, config, progress=False)
    row = summarise(name, "rigsplat", metrics, time.perf_counter() - started)
    views = metrics["views"]["summary"]
    row["psnr_aligned_db_keyframes"] = views["keyframe"].get("psnr_aligned_db")
    row["psnr_aligned_db_other"] = views["non_keyframe"].get("psnr_aligned_db")
    row.update(clean_psnr(simulator, out, 10))
    row["image_times"] = "frame" if case.strip_times else "own"
    row["transport"] = case.transport
    row["exposure"] = config.exposure.mode
    row["depth_registration_px"] = case.registration_px
    row["effects"] = dataclasses.asdict(simulator.variant.effects)
    row["noise"] = case.sim.get("noise")
    simulator.close()
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--frames", type=int, default=None, help="default: the whole turn")
    parser.add_argument("--merge", action="store_true", help="keep the committed rows of cases not run")
    add_check_option(parser)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    rows = []
    path = RESULTS_DIR / "cameras.json"
    if args.merge and path.exists() and not args.check:
        import json
        rows = [r for r in json.loads(path.read_text())["rows"] if r["sequence"] not in args.cases]
    for name in args.cases:
        row = run_case(name, width, height, args.frames)
        print({k: row[k] for k in ("sequence", "ate_cm_mid_first_pose_known", "rot_err_deg", "psnr_db_keyframes",
                                   "psnr_aligned_db_keyframes", "gaussians", "median_s_per_frame")
               if k in row} | {k: v for k, v in row.items() if k.startswith("psnr_db_clean")}, flush=True)
        rows.append(row)
        write_results("cameras", {"size": [width, height], "frames": args.frames, "rows": rows}, args.check)
    return finish({"size": [width, height], "frames": args.frames, "rows": rows}, args.check, "cameras")


if __name__ == "__main__":
    raise SystemExit(main())
