"""`rigsplat run`: the whole SLAM offline on a sequence folder or a bag, with its report.

Writes into the output folder what every run writes (gs_core.outputs: trajectory.txt,
trajectory_<camera>.txt, keyframes.txt, map.ply), and:
    metrics.json              ATE, rotation error, the encoder-alone poses' errors, PSNR / SSIM /
                              depth L1 on keyframe and other views, timing
    report/*.png              trajectory from above, per-frame translation and rotation error,
                              rendered vs observed, depth errors
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from .clock_offsets import clock_offsets_report
from .config import SlamConfig
from .dataset import read_trajectory
from .frames import RigFrameData
from .outputs import write_map_outputs
from .report import ViewImages, plot_color_views, plot_depth_errors, plot_psnr_along_turn, plot_rotation_errors, \
    plot_trajectory_xy, plot_translation_errors, psnr_by_frame, write_metrics_json
from .rig import Rig
from .slam import RigSlam
from .sources import FrameSource
from .trajectory import ate, rotation_error
from .view_eval import evaluate_views, render_views
from .vignetting import calibrated_source

log = logging.getLogger("rigsplat.run")


class SequenceRun:
    """One offline run, frame by frame: the SLAM plus what its evaluation needs.

    A run can be copied (copy.deepcopy) between frames to continue it under another
    configuration from the same state; the ablation benchmark forks its rows that way.
    """

    def __init__(self, rig, config: SlamConfig, eval_stride: int = 10):
        self.config = config
        self.slam = RigSlam(rig, config)
        self.truth: dict[int, np.ndarray] = {}
        self.held_out: list[RigFrameData] = []      # non-keyframes kept for evaluation
        self.frame_seconds: list[float] = []
        self.motor_angles: dict[int, float] = {}   # the encoder's readings, for the encoder-alone poses
        self.eval_stride = eval_stride
        self._non_keyframes = 0
        self.start_pose: np.ndarray | None = None   # set: the next frame starts a station there

    def step(self, frame: RigFrameData):
        clock = time.perf_counter()
        start = self.start_pose if self.start_pose is not None else \
            frame.T_world_rig_gt if not self.slam.poses else None
        self.start_pose = None
        result = self.slam.process(frame, start)
        elapsed = time.perf_counter() - clock
        if result is None:
            return None
        self.frame_seconds.append(elapsed)
        self.motor_angles[frame.index] = frame.motor_angle
        if frame.T_world_rig_gt is not None:
            self.truth[frame.index] = frame.T_world_rig_gt
        if result.kind != "keyframe":
            self._non_keyframes += 1
            if self._non_keyframes % self.eval_stride == 1:
                self.held_out.append(frame)
        return result

    def finish(self, source: FrameSource, out_dir: str | Path, progress: bool = False,
               encoder_alone: bool = True) -> dict[str, Any]:
        if not self.slam.poses:
            skipped = ", ".join(f"{count} {reason}" for reason, count in self.slam.skipped.items())
            raise NoFramesError(f"{source.description}: no frame could be tracked"
                                + (f" (skipped: {skipped})" if skipped else " (the source gave no frames)"))
        self.slam.finish()
        refinement = self.refine_end(source, progress)
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        return write_outputs(self.slam, source, out_dir, self.truth, self.held_out, self.frame_seconds,
                             self.config, self.motor_angles if encoder_alone else None, refinement)

    def refine_end(self, source: FrameSource, progress: bool) -> dict[str, Any] | None:
        """The end-of-scan refinement, with the views' scores before it (what it bought)."""
        c = self.config.mapping
        if c.refine_end_seconds <= 0 and c.refine_end_iterations <= 0:
            return None
        before = evaluation_views(self.slam, source, self.held_out, self.config.backend)
        bar = _progress_bar(c.refine_end_iterations or None, "map refinement", progress)
        shown = [0]

        def show(report):
            bar.update(report.steps - shown[0])
            shown[0] = report.steps
            bar.set_postfix(seconds=f"{report.seconds:.0f}/{c.refine_end_seconds:.0f}", frames=report.frames,
                            loss=f"{report.last_loss:.4f}")

        report = self.slam.refine_end(show)
        bar.update(report.steps - shown[0])
        bar.close()
        log.info("end-of-scan refinement: %d steps over %d stored frames in %.1f s, %d Gaussians added by "
                 "residual densification", report.steps, report.frames, report.seconds, report.added)
        return {**report.summary(), "views_before": before.summary(),
                "psnr_along_turn_before": {"keyframe": psnr_by_frame(before, True),
                                           "other": psnr_by_frame(before, False)}}


class NoFramesError(ValueError):
    """A sequence none of whose frames could be used; the message says what was skipped and why."""


def run_sequence(source: FrameSource, out_dir: str | Path, config: SlamConfig | None = None,
                 progress: bool = True, eval_stride: int = 10, calibrate: bool = True) -> dict[str, Any]:
    """calibrate False: the source's rig as it is (a caller that ran calibrated_source itself)."""
    config = config or SlamConfig()
    if calibrate:
        source = calibrated_source(source, config.exposure)
    run = SequenceRun(source.rig, config, eval_stride)
    total = source.length if not config.max_frames else min(source.length or config.max_frames,
                                                            config.max_frames)
    bar = _progress_bar(total, source.description, progress)
    started = time.perf_counter()
    for count, frame in enumerate(source.frames()):
        if config.max_frames and count >= config.max_frames:
            break
        result = run.step(frame)
        bar.update(1)
        if result is not None:
            bar.set_postfix(fps=f"{len(run.frame_seconds) / (time.perf_counter() - started):.2f}",
                            gaussians=len(run.slam.map), s_per_frame=f"{run.frame_seconds[-1]:.2f}")
    bar.close()
    return run.finish(source, out_dir, progress)


def _progress_bar(total, description, enabled):
    from tqdm import tqdm
    return tqdm(total=total, desc=description, unit="frame", disable=not enabled, dynamic_ncols=True)


def evaluation_frames(slam: RigSlam, held_out: list[RigFrameData]) -> list[RigFrameData]:
    """About a dozen keyframes spread over the run, and the held-out non-keyframes."""
    keyframes = [k.frame for k in slam.keyframes.keyframes]
    return sorted(keyframes[:: max(1, len(keyframes) // 12)] + held_out, key=lambda f: f.index)


def evaluation_indices(keyframes: list[int], frames: list[int], eval_stride: int = 10) -> list[int]:
    """The frames evaluation_frames scores, from indices alone (a run of the node suite, read
    back from its keyframes.txt): a dozen keyframes, and every eval_stride-th other frame
    from the first, as SequenceRun holds them out."""
    keyframes = sorted(keyframes)
    others = [i for i in sorted(frames) if i not in set(keyframes)]
    return sorted(keyframes[:: max(1, len(keyframes) // 12)] + others[::eval_stride])


def evaluation_views(slam: RigSlam, source: FrameSource, held_out: list[RigFrameData], backend: str):
    keyframe_indices = {k.index for k in slam.keyframes.keyframes}
    frames = evaluation_frames(slam, held_out)
    return evaluate_views(slam.map, source.rig, frames, [slam.poses[f.index] for f in frames], backend=backend,
                          is_keyframe=keyframe_indices.__contains__)


def write_outputs(slam: RigSlam, source: FrameSource, out_dir: Path, truth: dict[int, np.ndarray],
                  held_out: list[RigFrameData], frame_seconds: list[float], config: SlamConfig,
                  motor_angles: dict[int, float] | None = None,
                  refinement: dict[str, Any] | None = None) -> dict[str, Any]:
    write_map_outputs(slam.builder, out_dir)
    report = out_dir / "report"
    report.mkdir(exist_ok=True)
    metrics: dict[str, Any] = {
        "sequence": source.description,
        "frames_processed": len(slam.poses),
        "frames_skipped": dict(slam.skipped),
        "gaussians": len(slam.map),
        "config": config.to_dict(),
        "timing": timing_summary(frame_seconds),
        "loops": [loop.summary() for loop in slam.loops],
        "refinement": refinement,
        "vignetting": {cam.name: list(cam.vignetting) for cam in source.rig.cameras},
        "clock_offsets": clock_offsets_report(slam.frontend.clock_offsets, source.rig),
    }
    indices = sorted(slam.poses)
    if truth and all(i in truth for i in indices):
        metrics["trajectory"] = trajectory_metrics(slam, source, indices, truth, report, motor_angles)
    views = evaluation_views(slam, source, held_out, config.backend)
    eval_frames = evaluation_frames(slam, held_out)
    metrics["views"] = {"summary": views.summary(), "lpips_note": views.lpips_note, "per_view": views.as_dicts()}
    series = {"keyframe views": psnr_by_frame(views, True), "other views": psnr_by_frame(views, False)}
    if refinement:
        before = refinement["psnr_along_turn_before"]
        series |= {"keyframe views, before refinement": before["keyframe"],
                   "other views, before refinement": before["other"]}
    plot_psnr_along_turn(report / "psnr_along_turn.png", series)
    drawn = [eval_frames[i] for i in np.linspace(0, len(eval_frames) - 1, min(3, len(eval_frames))).astype(int)]
    images = [image for frame in drawn for image in _view_images(slam, source, frame, config.backend)]
    plot_color_views(report / "color_views.png", images)
    plot_depth_errors(report / "depth_error.png", images)
    write_metrics_json(out_dir / "metrics.json", metrics)
    return metrics


def trajectory_metrics(slam: RigSlam, source: FrameSource, indices: list[int], truth: dict[int, np.ndarray],
                       report: Path, motor_angles: dict[int, float] | None = None) -> dict[str, Any]:
    """ATE on each camera's trajectory (the rig base turns in place, so its positions alone
    cannot be aligned) and on the rig base without alignment (the first pose is known); the
    rotation error (first poses aligned; one figure for the rig and every camera on it) and
    that of the last frame; and, given the encoder's readings, the same for the poses the
    encoder alone gives, the figure the SLAM has to beat."""
    gt_rig = np.stack([truth[i] for i in indices])
    est_rig = np.stack([slam.poses[i] for i in indices])
    middle = slam.keyframes.middle
    result: dict[str, Any] = {"rig_unaligned": ate(gt_rig, est_rig, align=False).summary()}
    for cam in source.rig.cameras:
        gt_cam, est_cam = gt_rig @ cam.T_base_cam, est_rig @ cam.T_base_cam
        result[f"{cam.name}_aligned"] = ate(gt_cam, est_cam, align=True).summary()
        result[f"{cam.name}_unaligned"] = ate(gt_cam, est_cam, align=False).summary()
    rotation = rotation_error(gt_rig, est_rig)
    result["rotation"] = rotation.summary()
    result["last_frame_rotation_error_deg"] = rotation.last
    # A bag's frame without an encoder reading near it carries NaN: no encoder-alone pose then.
    readings = [motor_angles.get(i, float("nan")) for i in indices] if motor_angles else []
    if readings and np.all(np.isfinite(readings)):
        result["encoder_alone"] = encoder_alone_metrics(source.rig, gt_rig, readings, middle)
    plot_rotation_errors(report / "rotation_error.png", rotation.errors_deg, indices)
    errors = ate(gt_rig @ source.rig.camera(middle).T_base_cam, est_rig @ source.rig.camera(middle).T_base_cam,
                 align=False)
    plot_trajectory_xy(report / "trajectory_xy.png", (gt_rig @ source.rig.camera(middle).T_base_cam)[:, :3, 3],
                       (est_rig @ source.rig.camera(middle).T_base_cam)[:, :3, 3], f"estimate ({middle} camera)")
    plot_translation_errors(report / "translation_error.png", errors.errors, indices)
    return result


def encoder_alone_poses(rig: Rig, T_world_rig0: np.ndarray, motor_angles) -> np.ndarray:
    """T_world_base Rot(axis, angle) for each encoder reading, T_world_base fixed by the first
    pose (known) and the first reading: the rig as its calibration and encoder alone place it."""
    angles = [float(a) for a in motor_angles]
    T_world_base = rig.base_pose(T_world_rig0, angles[0])
    return np.stack([rig.rig_pose(T_world_base, angle) for angle in angles])


def encoder_alone_metrics(rig: Rig, gt_rig: np.ndarray, motor_angles, camera: str) -> dict[str, Any]:
    """ATE (rig base and `camera`, first pose known) and rotation error of the encoder-alone poses."""
    est_rig = encoder_alone_poses(rig, gt_rig[0], motor_angles)
    T_base_cam = rig.camera(camera).T_base_cam
    rotation = rotation_error(gt_rig, est_rig)
    return {"rig_unaligned": ate(gt_rig, est_rig, align=False).summary(),
            f"{camera}_unaligned": ate(gt_rig @ T_base_cam, est_rig @ T_base_cam, align=False).summary(),
            "rotation": rotation.summary(), "last_frame_rotation_error_deg": rotation.last}


def timing_summary(frame_seconds: list[float]) -> dict[str, Any]:
    if not frame_seconds:
        return {}
    seconds = np.asarray(frame_seconds)
    quarters = np.array_split(seconds, 4) if len(seconds) >= 4 else [seconds]
    return {"median_s_per_frame": float(np.median(seconds)), "mean_s_per_frame": float(seconds.mean()),
            "max_s_per_frame": float(seconds.max()),
            # Flat time per frame as the sequence grows: medians of each quarter of the run.
            "median_s_per_frame_by_quarter": [float(np.median(q)) for q in quarters],
            "per_frame_s": [round(float(s), 4) for s in seconds]}


def _view_images(slam: RigSlam, source: FrameSource, frame: RigFrameData, backend: str) -> list[ViewImages]:
    rendered = render_views(slam.map, source.rig, slam.poses[frame.index], list(frame.images), backend, frame)
    images = []
    for name, out in rendered.items():
        image = frame.images[name]
        images.append(ViewImages(f"frame {frame.index} {name}", image.rgb,
                                 out.color.clamp(0, 1).cpu().numpy(), image.depth, out.depth.cpu().numpy(),
                                 out.silhouette.cpu().numpy()))
    return images


def camera_ate_cm(source: FrameSource, trajectory: Path, camera: str) -> float | None:
    """ATE of one camera's positions, frames matched by stamp, without alignment (the rig
    base turns in place, so its own positions say little)."""
    matched = _matched_camera_poses(source, trajectory, camera)
    return None if matched is None else 100.0 * ate(*matched, align=False).summary()["rmse_m"]


def camera_errors_cm(source: FrameSource, trajectory: Path, camera: str) -> np.ndarray:
    """Each matched frame's camera position error (cm, no alignment); empty if none matched."""
    matched = _matched_camera_poses(source, trajectory, camera)
    if matched is None:
        return np.zeros(0)
    gt, est = matched
    return 100.0 * np.linalg.norm(gt[:, :3, 3] - est[:, :3, 3], axis=1)


def _matched_camera_poses(source: FrameSource, trajectory: Path, camera: str):
    """(truth, estimate) camera poses of the frames in both, matched by stamp; None if none."""
    stamps, poses = read_trajectory(trajectory)
    truth = {round(f.timestamp, 6): f.T_world_rig_gt for f in source.frames() if f.T_world_rig_gt is not None}
    pairs = [(truth[round(t, 6)], T) for t, T in zip(stamps, poses) if round(t, 6) in truth]
    if not pairs:
        return None
    T_base_cam = source.rig.camera(camera).T_base_cam
    return tuple(np.stack([pair[k] @ T_base_cam for pair in pairs]) for k in (0, 1))
