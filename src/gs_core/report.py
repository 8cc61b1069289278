"""The run report: PNG plots and metrics.json for one SLAM run.

The plotting functions take plain numpy arrays and write one PNG each. They draw on
matplotlib Figure objects, which save PNGs through Agg, never through pyplot, so no display
is needed and the process-wide matplotlib backend is left alone. evaluate_run() is the whole
evaluation of a run from its files: dataset, estimated trajectory and map.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Collection, Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure

from .dataset import Dataset, read_trajectory
from .durable import atomic_write_text
from .frames import RigFrameData
from .gaussian_map import GaussianMap
from .rig import Rig
from .trajectory import DEFAULT_MAX_DIFF, associate, ate, rotation_error, rpe
from .view_eval import CM_PER_M, evaluate_views, render_views

PANEL_INCHES = 2.6
DPI = 100
MIN_SILHOUETTE = 0.5     # below this a rendered pixel counts as "not in the map"
REPORT_FILES = {
    "trajectory": "trajectory_xy.png",
    "errors": "translation_error.png",
    "rotation_errors": "rotation_error.png",
    "color": "color_views.png",
    "depth": "depth_error.png",
    "psnr": "psnr_along_turn.png",
    "metrics": "metrics.json",
}


@dataclass(frozen=True)
class ViewImages:
    """One camera view as recorded and as rendered."""
    label: str                   # e.g. "frame 12 / mid"
    observed_rgb: np.ndarray     # (H, W, 3) uint8, or float in [0, 1]
    rendered_rgb: np.ndarray
    observed_depth: np.ndarray   # (H, W) metres, 0 = missing
    rendered_depth: np.ndarray
    rendered_silhouette: np.ndarray | None = None   # (H, W) accumulated opacity, when known


def _save(figure: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI)
    return path


def _as_float_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    return image.astype(np.float64) / 255.0 if image.dtype == np.uint8 else np.clip(image, 0.0, 1.0)


# --- trajectory plots --------------------------------------------------------------------
def plot_trajectory_xy(path: str | Path, gt_positions: np.ndarray, est_positions: np.ndarray,
                       est_label: str = "estimate") -> Path:
    """Ground truth and estimate seen from above (x-y, metres, equal axes), starts marked."""
    figure = Figure(figsize=(6, 6), layout="constrained")
    ax = figure.add_subplot()
    for positions, label, style in ((gt_positions, "ground truth", "k-"), (est_positions, est_label, "C1-")):
        positions = np.asarray(positions)
        ax.plot(positions[:, 0], positions[:, 1], style, lw=1.5, label=label)
        ax.plot(positions[0, 0], positions[0, 1], style[:-1] + "o")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("trajectory (top view)")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(figure, path)


def plot_translation_errors(path: str | Path, errors_m: np.ndarray, frame_indices=None) -> Path:
    """Per-frame translation error in cm over the frame index, with its RMSE as a line."""
    return _plot_errors(path, np.asarray(errors_m, dtype=np.float64) * CM_PER_M, frame_indices,
                        "translation error", "cm")


def plot_rotation_errors(path: str | Path, errors_deg: np.ndarray, frame_indices=None) -> Path:
    """Per-frame rotation error in degrees over the frame index, with its RMSE as a line."""
    return _plot_errors(path, np.asarray(errors_deg, dtype=np.float64), frame_indices, "rotation error", "deg")


def _plot_errors(path: str | Path, errors: np.ndarray, frame_indices, quantity: str, unit: str) -> Path:
    frames = np.arange(len(errors)) if frame_indices is None else np.asarray(frame_indices)
    figure = Figure(figsize=(8, 4), layout="constrained")
    ax = figure.add_subplot()
    ax.plot(frames, errors, "C0-", lw=1.2)
    rmse = float(np.sqrt(np.mean(errors ** 2)))
    ax.axhline(rmse, color="C3", ls="--", lw=1.0, label=f"RMSE {rmse:.2f} {unit}")
    ax.set_xlabel("frame")
    ax.set_ylabel(f"{quantity} [{unit}]")
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(figure, path)


def plot_psnr_along_turn(path: str | Path, series: dict[str, list[tuple[int, float]]]) -> Path:
    """PSNR of the evaluated views over the frame index, one line per series (keyframe views,
    other views; before and after refinement), each point the mean over a frame's cameras."""
    figure = Figure(figsize=(8, 4), layout="constrained")
    ax = figure.add_subplot()
    for k, (label, points) in enumerate(series.items()):
        if points:
            frames, values = zip(*sorted(points))
            ax.plot(frames, values, f"C{k}-o", lw=1.2, ms=3, label=f"{label} (mean {np.mean(values):.2f} dB)")
    ax.set_xlabel("frame")
    ax.set_ylabel("PSNR [dB]")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(figure, path)


def psnr_by_frame(views, keyframe: bool | None) -> list[tuple[int, float]]:
    """(frame index, mean PSNR over its cameras) of the keyframe (True), other (False) or
    unsplit (None) views of a ViewEvaluation."""
    by_frame: dict[int, list[float]] = {}
    for view in views.views:
        if view.keyframe is keyframe:
            by_frame.setdefault(view.frame_index, []).append(view.psnr_db)
    return [(index, float(np.mean(values))) for index, values in sorted(by_frame.items())]


# --- image grids --------------------------------------------------------------------------
def _grid(rows: int, columns: int, image_shape: tuple[int, ...]) -> tuple[Figure, np.ndarray]:
    """A figure of rows x columns image panels (axes hidden), sized to the images' aspect."""
    height, width = image_shape[:2]
    panel_height = PANEL_INCHES * height / width
    figure = Figure(figsize=(PANEL_INCHES * columns + 1.0, panel_height * rows + 0.6),
                    layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    return figure, axes


def plot_color_views(path: str | Path, views: Sequence[ViewImages]) -> Path:
    """One row per view: observed | rendered | mean absolute colour difference."""
    if not views:
        raise ValueError("no views to plot")
    figure, axes = _grid(len(views), 3, np.shape(views[0].observed_rgb))
    difference_image = None
    for row, view in zip(axes, views):
        observed, rendered = _as_float_rgb(view.observed_rgb), _as_float_rgb(view.rendered_rgb)
        row[0].imshow(observed)
        row[1].imshow(rendered)
        # A fixed range, so rows (and runs) are comparable.
        difference_image = row[2].imshow(np.abs(observed - rendered).mean(axis=2), cmap="magma",
                                         vmin=0.0, vmax=0.5)
        row[0].set_title(f"{view.label}: observed", fontsize=8)
        row[1].set_title("rendered", fontsize=8)
        row[2].set_title("|difference|", fontsize=8)
    figure.colorbar(difference_image, ax=axes[:, 2].tolist(), shrink=0.8, label="mean abs. difference")
    return _save(figure, path)


def depth_error_cm(rendered_depth: np.ndarray, observed_depth: np.ndarray) -> np.ma.MaskedArray:
    """Rendered minus observed depth in cm, masked where there is no valid observation."""
    observed = np.asarray(observed_depth, dtype=np.float64)
    error = (np.asarray(rendered_depth, dtype=np.float64) - observed) * CM_PER_M
    return np.ma.masked_where(~(np.isfinite(observed) & (observed > 0)), error)


def _unmapped(view: ViewImages) -> np.ndarray:
    if view.rendered_silhouette is None:
        return np.zeros(np.shape(view.observed_depth), dtype=bool)
    return np.asarray(view.rendered_silhouette) < MIN_SILHOUETTE


def plot_depth_errors(path: str | Path, views: Sequence[ViewImages], columns: int = 3) -> Path:
    """Depth error maps (rendered - observed, cm) on one symmetric colour scale for all views;
    grey where the sensor gave no depth, black where the map renders nothing (silhouette
    below MIN_SILHOUETTE, when the views carry one)."""
    if not views:
        raise ValueError("no views to plot")
    errors = [depth_error_cm(v.rendered_depth, v.observed_depth) for v in views]
    unmapped = [_unmapped(v) for v in views]
    # Unmapped pixels render depth 0: their "error" is the whole depth and would set the scale.
    mapped = np.concatenate([np.ma.masked_where(u, e).compressed() for e, u in zip(errors, unmapped)])
    # The 99th percentile, so a few silhouette-edge outliers do not wash out the rest.
    limit = float(np.percentile(np.abs(mapped), 99)) if mapped.size else 1.0
    limit = limit if limit > 0 and np.isfinite(limit) else 1.0
    columns = min(columns, len(views))
    figure, axes = _grid(math.ceil(len(views) / columns), columns, np.shape(views[0].observed_depth))
    image = None
    for ax, view, error, holes in zip(axes.flat, views, errors, unmapped):
        image = ax.imshow(error, cmap=colormaps["RdBu_r"].with_extremes(bad="0.6"), vmin=-limit, vmax=limit)
        ax.imshow(np.where(holes[..., None], [0.0, 0.0, 0.0, 1.0], 0.0))
        ax.set_title(view.label, fontsize=8)
    figure.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8,
                    label="rendered - observed depth [cm]")
    figure.suptitle("grey: no depth reading; black: not in the map", fontsize=8)
    return _save(figure, path)


# --- metrics.json -------------------------------------------------------------------------
def to_json_value(value: Any) -> Any:
    """Plain JSON data from metrics: numpy scalars and arrays become numbers and lists,
    paths strings, and NaN or +-inf null (JSON has no such numbers; null reads as "no value")."""
    if isinstance(value, dict):
        return {str(key): to_json_value(item) for key, item in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [to_json_value(item) for item in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, str):
        return value
    raise TypeError(f"cannot write {type(value).__name__} to metrics.json: {value!r}")


def write_metrics_json(path: str | Path, metrics: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(to_json_value(metrics), indent=2, allow_nan=False) + "\n")
    return path


# --- the whole run ------------------------------------------------------------------------
def _evenly_spaced(items: list, count: int) -> list:
    if len(items) <= count:
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, count).round().astype(int)]


def _view_images(gaussian_map: GaussianMap, rig: Rig, frame: RigFrameData, pose: np.ndarray,
                 backend: str) -> list[ViewImages]:
    rendered = render_views(gaussian_map, rig, pose, rig.camera_names, backend, frame)
    return [ViewImages(f"frame {frame.index} / {name}", frame.images[name].rgb,
                       output.color.clamp(0.0, 1.0).cpu().numpy(), frame.images[name].depth,
                       output.depth.cpu().numpy(), output.silhouette.cpu().numpy())
            for name, output in rendered.items()]


def _trajectory_metrics(gt: np.ndarray, est: np.ndarray, frame_index: np.ndarray,
                        out_dir: Path) -> tuple[dict, dict[str, Path]]:
    """ATE aligned (None, with the reason, where alignment is undetermined) and as given,
    the rotation error with the first poses aligned (and the last frame's), RPE over
    consecutive matched frames, and the three trajectory plots."""
    unaligned = ate(gt, est, align=False)
    rotation = rotation_error(gt, est)
    try:
        aligned, note = ate(gt, est, align=True), None
    except ValueError as exc:
        aligned, note = None, str(exc)
    shown = aligned if aligned is not None else unaligned
    metrics = {"ate_aligned": None if aligned is None else aligned.summary(), "ate_aligned_note": note,
               "ate_unaligned": unaligned.summary(),
               "rotation": rotation.summary(), "last_frame_rotation_error_deg": rotation.last,
               "rpe": rpe(gt, est).summary() if len(gt) > 1 else None}
    files = {"trajectory": plot_trajectory_xy(out_dir / REPORT_FILES["trajectory"], gt[:, :3, 3],
                                              shown.aligned_poses[:, :3, 3],
                                              "estimate (aligned)" if shown.aligned else "estimate (as given)"),
             "errors": plot_translation_errors(out_dir / REPORT_FILES["errors"], shown.errors, frame_index),
             "rotation_errors": plot_rotation_errors(out_dir / REPORT_FILES["rotation_errors"],
                                                     rotation.errors_deg, frame_index)}
    return metrics, files


def evaluate_run(dataset_root: str | Path, trajectory_path: str | Path, map_path: str | Path,
                 out_dir: str | Path, keyframes: Collection[int] | None = None,
                 view_stride: int = 10, image_frames: int = 3, max_diff: float = DEFAULT_MAX_DIFF,
                 backend: str = "auto", device: str = "cpu", scored_frames: Collection[int] | None = None) -> dict:
    """Evaluate one run and write its report into out_dir; returns the metrics as written
    to metrics.json (plain JSON data).

    dataset_root: the sequence folder (Dataset). trajectory_path: the estimated rig poses
    (TUM, world <- rig) that the map was built with; frames are matched to them by
    timestamp. map_path: the map (PLY of GaussianMap.save_ply). keyframes: frame indices
    of the keyframes, to split the view scores. Every view_stride-th matched frame is
    scored; image_frames of those are drawn, all cameras each. Trajectory metrics need the
    dataset's ground truth and are None without it; the plots show the aligned estimate, or
    the estimate as given where alignment is undetermined. The map is loaded onto `device`
    and rendered with `backend` ('auto': gsplat on CUDA, the compiled kernel on the CPU).
    scored_frames: score these frame indices instead of every view_stride-th.
    """
    if view_stride < 1:
        raise ValueError(f"view_stride must be at least 1, got {view_stride}")
    out_dir = Path(out_dir)
    dataset = Dataset(dataset_root)
    est_stamps, est_poses = read_trajectory(Path(trajectory_path))
    frame_index, est_index = associate(dataset.timestamps, est_stamps, max_diff)
    if len(frame_index) == 0:
        raise ValueError(f"no pose of {trajectory_path} is within {max_diff} s of a frame of {dataset_root}")
    metrics: dict[str, Any] = {"dataset": Path(dataset_root), "trajectory_file": Path(trajectory_path),
                               "map_file": Path(map_path), "matched_frames": len(frame_index),
                               "trajectory": None}
    files: dict[str, Path] = {}
    if dataset.ground_truth is not None:
        metrics["trajectory"], files = _trajectory_metrics(dataset.ground_truth[frame_index],
                                                           est_poses[est_index], frame_index, out_dir)
    gaussian_map = GaussianMap.load_ply(map_path, device=device)
    chosen = np.arange(len(frame_index))[::view_stride] if scored_frames is None else \
        np.array([k for k, i in enumerate(frame_index) if int(i) in set(scored_frames)], dtype=int)
    scored = frame_index[chosen]
    poses = est_poses[est_index[chosen]]
    predicate = None if keyframes is None else {int(k) for k in keyframes}.__contains__
    views = evaluate_views(gaussian_map, dataset.rig, (dataset.frame(int(i)) for i in scored), poses,
                           backend=backend, is_keyframe=predicate)
    metrics["views"] = {"summary": views.summary(), "lpips_note": views.lpips_note,
                        "per_view": views.as_dicts()}
    drawn = [image for i, pose in _evenly_spaced(list(zip(scored, poses)), image_frames)
             for image in _view_images(gaussian_map, dataset.rig, dataset.frame(int(i)), pose, backend)]
    files["color"] = plot_color_views(out_dir / REPORT_FILES["color"], drawn)
    files["depth"] = plot_depth_errors(out_dir / REPORT_FILES["depth"], drawn)
    series = ({"keyframe views": psnr_by_frame(views, True), "other views": psnr_by_frame(views, False)}
              if predicate else {"views": psnr_by_frame(views, None)})
    files["psnr"] = plot_psnr_along_turn(out_dir / REPORT_FILES["psnr"], series)
    metrics["report_files"] = {name: path.name for name, path in files.items()}
    write_metrics_json(out_dir / REPORT_FILES["metrics"], metrics)
    return to_json_value(metrics)
