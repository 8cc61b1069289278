"""The run report: PNG plots, metrics.json, and evaluate_run on a small written sequence."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from gs_core.dataset import DatasetWriter, write_trajectory
from gs_core.frames import CameraImage, RigFrameData
from gs_core.gaussian_map import GaussianMap
from gs_core.geometry import make_transform
from gs_core.report import (REPORT_FILES, ViewImages, depth_error_cm, evaluate_run, plot_color_views,
                            plot_depth_errors, plot_trajectory_xy, plot_translation_errors,
                            to_json_value, write_metrics_json)
from gs_core.rig import CameraModel, default_rig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _png_shape(path: Path) -> tuple[int, int]:
    image = cv2.imread(str(path))
    assert image is not None, f"{path} is not a readable image"
    return image.shape[:2]


def _view(label: str, seed: int = 0) -> ViewImages:
    rng = np.random.default_rng(seed)
    observed_depth = rng.uniform(1.0, 3.0, (24, 32))
    observed_depth[:4, :4] = 0.0
    return ViewImages(label, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), rng.uniform(0, 1, (24, 32, 3)),
                      observed_depth, observed_depth + rng.normal(scale=0.02, size=(24, 32)))


# --- plots ------------------------------------------------------------------------------------
def test_trajectory_and_error_plots_are_pngs_of_sensible_size(tmp_path):
    t = np.linspace(0.0, 2 * np.pi, 50)
    gt = np.stack([np.cos(t), np.sin(t), 0.1 * t], axis=1)
    est = gt + 0.02
    trajectory = plot_trajectory_xy(tmp_path / "plots" / "trajectory.png", gt, est)
    errors = plot_translation_errors(tmp_path / "errors.png", np.linalg.norm(gt - est, axis=1), np.arange(50) * 2)
    assert _png_shape(trajectory) == (600, 600)
    assert _png_shape(errors) == (400, 800)


def test_image_grids_are_pngs_that_grow_with_the_views(tmp_path):
    one = _png_shape(plot_color_views(tmp_path / "one.png", [_view("frame 0 / mid")]))
    four = _png_shape(plot_color_views(tmp_path / "four.png", [_view(f"frame {i} / mid", i) for i in range(4)]))
    assert one[1] >= 600 and one[0] >= 200
    assert four[0] > 2.5 * one[0] and four[1] == one[1]
    depth = _png_shape(plot_depth_errors(tmp_path / "depth.png", [_view(f"v{i}", i) for i in range(5)]))
    assert depth[1] >= 600 and depth[0] >= 300          # two rows of three panels, and a colour bar
    with pytest.raises(ValueError, match="no views"):
        plot_depth_errors(tmp_path / "none.png", [])


def test_depth_error_is_in_cm_and_masked_where_depth_is_missing():
    observed = np.array([[1.0, 0.0], [np.nan, 2.0]])
    rendered = np.array([[1.05, 3.0], [3.0, 1.9]])
    error = depth_error_cm(rendered, observed)
    np.testing.assert_array_equal(error.mask, [[False, True], [True, False]])
    np.testing.assert_allclose(error.compressed(), [5.0, -10.0])


# --- metrics.json -------------------------------------------------------------------------------
def test_metrics_json_round_trips_with_nan_and_inf_as_null(tmp_path):
    metrics = {"ate": {"rmse_m": np.float64(0.0123), "poses": np.int64(12), "aligned": np.bool_(True)},
               "psnr_db": [np.float32(24.5), float("nan"), float("inf")],
               "errors": np.array([0.5, 0.25]), "lpips": None, "note": "n/a", "file": Path("/x/y.txt")}
    path = write_metrics_json(tmp_path / "out" / "metrics.json", metrics)
    loaded = json.loads(path.read_text())
    assert loaded == {"ate": {"rmse_m": 0.0123, "poses": 12, "aligned": True},
                      "psnr_db": [24.5, None, None], "errors": [0.5, 0.25], "lpips": None, "note": "n/a",
                      "file": "/x/y.txt"}
    assert loaded == to_json_value(metrics)


def test_metrics_json_refuses_values_it_cannot_represent(tmp_path):
    with pytest.raises(TypeError, match="object"):
        write_metrics_json(tmp_path / "metrics.json", {"state": object()})


# --- evaluate_run -------------------------------------------------------------------------------
SPHERE_RADIUS = 2.5   # metres, centred on the world origin where the rig stands


def sphere_view(camera: CameraModel, T_world_cam: np.ndarray) -> CameraImage:
    """What a camera sees from inside a textured sphere: ray-cast, so all cameras and poses
    see one consistent scene (the rig's cameras overlap), nearly head-on."""
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    rays_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], axis=-1)
    rays, origin = rays_cam @ T_world_cam[:3, :3].T, T_world_cam[:3, 3]
    # |origin + t ray| = R; a ray's z is 1 in the camera, so t is the depth.
    a, b = np.sum(rays ** 2, axis=-1), 2 * rays @ origin
    depth = (-b + np.sqrt(b ** 2 - 4 * a * (origin @ origin - SPHERE_RADIUS ** 2))) / (2 * a)
    x, y, z = (origin + depth[..., None] * rays).transpose(2, 0, 1) / SPHERE_RADIUS
    azimuth = np.arctan2(y, x)
    rgb = np.stack([0.5 + 0.4 * np.sin(6 * azimuth), 0.5 + 0.4 * np.cos(5 * z),
                    0.5 + 0.3 * np.sin(4 * (azimuth + z))], axis=-1)
    return CameraImage(np.round(rgb * 255).astype(np.uint8), depth.astype(np.float32))


def _write_run(root: Path, base_positions: np.ndarray, offset_m: float) -> dict[str, Path]:
    """A three-camera sequence inside a sphere, turning 3 degrees a frame; an estimate offset by
    offset_m along x; and a map built from the first frame at its estimated pose."""
    rig = default_rig(32, 24)
    stamps = 1_700_000_000.0 + np.arange(len(base_positions)) / 30.0
    gt = np.stack([rig.rig_pose(make_transform(np.eye(3), p), np.deg2rad(3.0) * i)
                   for i, p in enumerate(base_positions)])
    frames = [RigFrameData(i, float(stamp), np.deg2rad(3.0) * i,
                           {cam.name: sphere_view(cam, rig.camera_pose(pose, cam)) for cam in rig.cameras}, pose)
              for i, (stamp, pose) in enumerate(zip(stamps, gt))]
    with DatasetWriter(root / "seq", rig) as writer:
        for frame in frames:
            writer.write(frame)
    est = make_transform(np.eye(3), [offset_m, 0.0, 0.0]) @ gt
    write_trajectory(root / "est.txt", stamps, est)
    gmap = GaussianMap()
    for cam in rig.cameras:
        image = frames[0].images[cam.name]
        gmap.add_from_depth(image.depth, image.rgb, cam, rig.camera_pose(est[0], cam), 0, float(stamps[0]))
    gmap.save_ply(root / "map.ply")
    return {"dataset_root": root / "seq", "trajectory_path": root / "est.txt", "map_path": root / "map.ply"}


def test_evaluate_run_writes_the_report_of_a_rig_turning_in_place(tmp_path):
    run = _write_run(tmp_path, np.zeros((3, 3)), offset_m=0.02)
    metrics = evaluate_run(**run, out_dir=tmp_path / "report", keyframes=[0], view_stride=1,
                           backend="reference")
    for name in REPORT_FILES:
        assert (tmp_path / "report" / REPORT_FILES[name]).is_file(), name
    for name in ("trajectory", "errors", "color", "depth"):
        _png_shape(tmp_path / "report" / REPORT_FILES[name])
    assert json.loads((tmp_path / "report" / "metrics.json").read_text()) == metrics
    trajectory = metrics["trajectory"]
    # A rig turning on the spot keeps its origin still: alignment is undetermined.
    assert trajectory["ate_aligned"] is None and "undetermined" in trajectory["ate_aligned_note"]
    assert trajectory["ate_unaligned"]["rmse_m"] == pytest.approx(0.02, abs=1e-6)
    assert trajectory["rpe"]["translation_rmse_m"] == pytest.approx(0.0, abs=1e-6)
    summary = metrics["views"]["summary"]
    assert (summary["all"]["views"], summary["keyframe"]["views"], summary["non_keyframe"]["views"]) == (9, 3, 6)
    # The map was built from frame 0: its views render best.
    assert summary["keyframe"]["psnr_db"] > 20.0
    assert summary["keyframe"]["psnr_db"] > summary["non_keyframe"]["psnr_db"]
    assert metrics["matched_frames"] == 3 and isinstance(metrics["views"]["lpips_note"], str)


def test_evaluate_run_aligns_a_moving_rig_and_scores_every_nth_frame(tmp_path):
    run = _write_run(tmp_path, np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.1, 0.02]]), offset_m=0.3)
    metrics = evaluate_run(**run, out_dir=tmp_path / "report", view_stride=2, image_frames=1,
                           backend="reference")
    trajectory = metrics["trajectory"]
    assert trajectory["ate_aligned"]["rmse_m"] < 1e-6          # a pure world offset aligns away
    assert trajectory["ate_unaligned"]["rmse_m"] == pytest.approx(0.3, abs=1e-6)
    assert [view["frame_index"] for view in metrics["views"]["per_view"]] == [0, 0, 0, 2, 2, 2]
    assert metrics["views"]["summary"]["keyframe"]["views"] == 0
