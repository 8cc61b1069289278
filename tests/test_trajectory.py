"""Trajectory evaluation: association, Umeyama alignment, ATE, rotation error and RPE, against evo."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.tools import file_interface

from gs_core.dataset import write_trajectory
from gs_core.geometry import invert, make_transform, rotation_about_axis
from gs_core.rig import default_rig
from gs_core.runner import encoder_alone_metrics, encoder_alone_poses
from gs_core.trajectory import (apply_alignment, associate, ate, ate_tum, rotation_angle_deg, rotation_error,
                                rotation_error_tum, rpe, umeyama)


def random_trajectory(count: int, seed: int) -> np.ndarray:
    """A wandering rig: a random walk in position and small random turns."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(count - 1):
        step = make_transform(rotation_about_axis(rng.normal(size=3), rng.uniform(0.0, 0.2)),
                              rng.normal(scale=0.1, size=3))
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def perturbed(poses: np.ndarray, seed: int, sigma_m: float = 0.03, sigma_rad: float = 0.02) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([pose @ make_transform(rotation_about_axis(rng.normal(size=3), rng.normal(scale=sigma_rad)),
                                           rng.normal(scale=sigma_m, size=3)) for pose in poses])


SOME_TRANSFORM = make_transform(rotation_about_axis([0.3, -1.0, 0.5], 1.1), [2.0, -1.0, 0.4])


# --- association ----------------------------------------------------------------------------
def test_associate_matches_nearest_stamps_within_the_tolerance():
    reference = [0.0, 1.0, 2.0, 3.0, 4.0]
    estimate = [-0.5, 0.004, 0.996, 1.003, 2.5, 3.009, 3.011, 9.0]
    ref_index, est_index = associate(reference, estimate, max_diff=0.01)
    # 1.0 is claimed by 0.996 and 1.003: the closer keeps it; 3.011 is out of tolerance.
    np.testing.assert_array_equal(ref_index, [0, 1, 3])
    np.testing.assert_array_equal(est_index, [1, 3, 5])


def test_associate_takes_unsorted_reference_stamps_and_empty_input():
    ref_index, est_index = associate([2.0, 0.0, 1.0], [0.001, 1.002, 2.0])
    np.testing.assert_array_equal(ref_index, [1, 2, 0])
    np.testing.assert_array_equal(est_index, [0, 1, 2])
    assert all(len(side) == 0 for side in associate([], [1.0]))
    ref_index, est_index = associate([5.0], [4.995, 5.2])
    np.testing.assert_array_equal(ref_index, [0])
    np.testing.assert_array_equal(est_index, [0])


# --- alignment ------------------------------------------------------------------------------
def test_umeyama_recovers_a_known_rigid_transform_exactly():
    gt = random_trajectory(30, seed=1)
    est = invert(SOME_TRANSFORM) @ gt                      # the same path in another world frame
    transform, scale = umeyama(est[:, :3, 3], gt[:, :3, 3])
    np.testing.assert_allclose(transform, SOME_TRANSFORM, atol=1e-10)
    assert scale == 1.0
    np.testing.assert_allclose(apply_alignment(est, transform), gt, atol=1e-10)


def test_umeyama_with_scale_recovers_a_similarity():
    gt = random_trajectory(30, seed=2)
    est = gt.copy()
    est[:, :3, 3] *= 0.4                                  # a monocular-like scale error
    est = invert(SOME_TRANSFORM) @ est
    transform, scale = umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=True)
    assert scale == pytest.approx(2.5, rel=1e-10)
    np.testing.assert_allclose(apply_alignment(est, transform, scale), gt, atol=1e-10)
    assert ate(gt, est, with_scale=True).rmse < 1e-10
    assert ate(gt, est).rmse > 0.05                       # SE(3) alone cannot fix the scale


def test_umeyama_recovers_the_transform_of_a_planar_trajectory():
    rng = np.random.default_rng(10)
    floor = np.column_stack([rng.uniform(-2, 2, 25), rng.uniform(-2, 2, 25), np.zeros(25)])  # a ground robot
    target = floor @ SOME_TRANSFORM[:3, :3].T + SOME_TRANSFORM[:3, 3]
    transform, _ = umeyama(floor, target)
    np.testing.assert_allclose(transform, SOME_TRANSFORM, atol=1e-9)


def test_umeyama_returns_a_rotation_even_where_a_mirror_image_fits_better():
    points = np.random.default_rng(11).normal(size=(20, 3))
    mirrored = points * [1.0, 1.0, -1.0]
    transform, _ = umeyama(points, mirrored)
    assert np.linalg.det(transform[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-12)


def test_umeyama_refuses_positions_that_do_not_fix_the_rotation():
    line = np.outer(np.linspace(0.0, 1.0, 10), [1.0, 2.0, 0.5])
    with pytest.raises(ValueError, match="align=False"):
        umeyama(line, line + 1.0)
    turning_in_place = np.zeros((10, 3))
    with pytest.raises(ValueError, match="undetermined"):
        umeyama(turning_in_place, turning_in_place)


# --- ATE ------------------------------------------------------------------------------------
def test_aligned_ate_ignores_a_world_offset_that_unaligned_ate_reports():
    gt = random_trajectory(40, seed=3)
    offset = make_transform(np.eye(3), [0.3, 0.0, 0.0])
    est = offset @ gt
    unaligned = ate(gt, est, align=False)
    np.testing.assert_allclose(unaligned.errors, 0.3, atol=1e-12)
    assert (unaligned.rmse, unaligned.aligned) == (pytest.approx(0.3), False)
    np.testing.assert_array_equal(unaligned.alignment, np.eye(4))
    assert ate(gt, est, align=True).rmse < 1e-10


def test_ate_statistics_of_known_errors():
    gt = np.tile(np.eye(4), (4, 1, 1))
    est = gt.copy()
    est[:, 0, 3] = [0.0, 0.1, 0.2, 0.6]
    result = ate(gt, est, align=False)
    assert result.rmse == pytest.approx(np.sqrt((0.01 + 0.04 + 0.36) / 4))
    assert (result.mean, result.median, result.max) == (pytest.approx(0.225), pytest.approx(0.15),
                                                        pytest.approx(0.6))
    assert result.summary()["poses"] == 4


def test_ate_rejects_unequal_or_empty_pose_lists():
    with pytest.raises(ValueError, match="equal length"):
        ate(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(ValueError, match="no poses"):
        ate(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))


def _noisy_tum_pair(tmp_path):
    """ground truth at 30 Hz and a noisy estimate in another world frame, on jittered stamps,
    with poses that have no ground-truth partner; both written as TUM files."""
    rng = np.random.default_rng(7)
    gt = random_trajectory(80, seed=4)
    gt_stamps = 1_700_000_000.0 + np.arange(80) / 30.0
    keep = np.sort(rng.choice(80, 60, replace=False))
    est = SOME_TRANSFORM @ perturbed(gt[keep], seed=5)
    est_stamps = gt_stamps[keep] + rng.uniform(-0.004, 0.004, size=60)
    est_stamps[[10, 40]] += 0.25                           # half a frame off: no partner within 10 ms
    write_trajectory(tmp_path / "gt.txt", gt_stamps, gt)
    write_trajectory(tmp_path / "est.txt", est_stamps, est)
    return tmp_path / "gt.txt", tmp_path / "est.txt"


def _evo_ape(gt_path, est_path, correct_scale: bool) -> dict:
    reference = file_interface.read_tum_trajectory_file(str(gt_path))
    estimate = file_interface.read_tum_trajectory_file(str(est_path))
    reference, estimate = evo_sync.associate_trajectories(reference, estimate, max_diff=0.01)
    estimate.align(reference, correct_scale=correct_scale)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((reference, estimate))
    return ape.get_all_statistics() | {"count": len(ape.error)}


@pytest.mark.parametrize("with_scale", [False, True])
def test_ate_equals_evo_ape_on_tum_files(tmp_path, with_scale):
    gt_path, est_path = _noisy_tum_pair(tmp_path)
    stamps, result = ate_tum(gt_path, est_path, with_scale=with_scale)
    expected = _evo_ape(gt_path, est_path, correct_scale=with_scale)
    assert len(stamps) == expected["count"] == 58
    assert result.rmse == pytest.approx(expected["rmse"], rel=1e-9)
    assert result.mean == pytest.approx(expected["mean"], rel=1e-9)
    assert result.median == pytest.approx(expected["median"], rel=1e-9)
    assert result.max == pytest.approx(expected["max"], rel=1e-9)
    assert 0.02 < result.rmse < 0.1                       # the 3 cm noise, not the world offset


def test_ate_tum_without_matching_stamps_raises(tmp_path):
    write_trajectory(tmp_path / "gt.txt", [0.0, 1.0], np.tile(np.eye(4), (2, 1, 1)))
    write_trajectory(tmp_path / "est.txt", [5.0], np.eye(4)[None])
    with pytest.raises(ValueError, match="within 0.01 s"):
        ate_tum(tmp_path / "gt.txt", tmp_path / "est.txt")


# --- RPE ------------------------------------------------------------------------------------
@pytest.mark.parametrize("delta", [1, 3])
def test_rpe_equals_evo_rpe_over_all_pairs(delta):
    from evo.core.trajectory import PoseTrajectory3D

    gt = random_trajectory(50, seed=6)
    est = SOME_TRANSFORM @ perturbed(gt, seed=8)          # RPE needs no alignment
    result = rpe(gt, est, delta)
    stamps = np.arange(50, dtype=np.float64)
    pair = (PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps),
            PoseTrajectory3D(poses_se3=list(est), timestamps=stamps))
    for relation, ours in ((evo_metrics.PoseRelation.translation_part, result.translation),
                           (evo_metrics.PoseRelation.rotation_angle_deg, result.rotation_deg)):
        metric = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=True)
        metric.process_data(pair)
        np.testing.assert_allclose(ours, metric.error, rtol=1e-9, atol=1e-12)
    assert result.summary()["pairs"] == 50 - delta


def test_rpe_of_a_perfect_estimate_is_zero_and_delta_is_checked():
    gt = random_trajectory(10, seed=9)
    result = rpe(gt, SOME_TRANSFORM @ gt)
    assert result.translation_rmse < 1e-12 and result.rotation_rmse_deg < 1e-6
    with pytest.raises(ValueError, match="delta"):
        rpe(gt, gt, delta=10)


def test_rotation_angle_is_accurate_near_zero_and_pi():
    angles = np.array([0.0, 1e-9, 0.5, np.pi - 1e-6, np.pi])
    rotations = np.stack([rotation_about_axis([1.0, 2.0, -0.5], a) for a in angles])
    np.testing.assert_allclose(rotation_angle_deg(rotations), np.rad2deg(angles), rtol=1e-6, atol=1e-12)


# --- rotation error ---------------------------------------------------------------------------
EVO_APE = Path(sys.executable).with_name("evo_ape")


def _evo_ape_angle_deg(gt_path: Path, est_path: Path, tmp_path: Path) -> dict:
    """What `evo_ape tum GT EST -r angle_deg --align_origin` reports, at full precision."""
    results = tmp_path / f"{est_path.stem}_angle.zip"
    subprocess.run([str(EVO_APE), "tum", str(gt_path), str(est_path), "-r", "angle_deg", "--align_origin",
                    "--save_results", str(results), "--no_warnings", "--silent"], check=True, cwd=tmp_path)
    result = file_interface.load_res_file(str(results))
    return {"rmse": result.stats["rmse"], "max": result.stats["max"], "errors": result.np_arrays["error_array"]}


def turning_rig_trajectory(count: int = 60, tilt_per_frame_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The mid camera of the simulated rig turning 6 degrees a frame (its positions: a circle
    8 cm across), and an estimate with the same positions whose orientation tilts a little
    more every frame about the camera's own x axis."""
    rig = default_rig(64, 48)
    base = make_transform(np.eye(3), [1.0, 2.0, 1.2])
    gt = np.stack([rig.rig_pose(base, math.radians(6.0 * i)) @ rig.camera("mid").T_base_cam for i in range(count)])
    est = np.stack([pose @ make_transform(rotation_about_axis([1.0, 0.0, 0.0],
                                                              math.radians(tilt_per_frame_deg * i)), [0, 0, 0])
                    for i, pose in enumerate(gt)])
    return gt, est


def test_rotation_error_of_a_tilting_estimate_that_aligned_ate_cannot_see():
    gt, est = turning_rig_trajectory(tilt_per_frame_deg=0.05)
    assert ate(gt, est, align=True).rmse < 1e-9, "the positions are exact"
    result = rotation_error(gt, est)
    np.testing.assert_allclose(result.errors_deg, 0.05 * np.arange(60), atol=1e-9)
    assert result.last == pytest.approx(0.05 * 59)
    assert result.rmse == pytest.approx(np.sqrt(np.mean((0.05 * np.arange(60)) ** 2)))
    assert result.summary()["last_deg"] == result.last and result.summary()["poses"] == 60
    # A loop closure that pulls the end back: the last frame's error, not the worst one.
    closed = est.copy()
    closed[-1] = gt[-1] @ make_transform(rotation_about_axis([0.0, 1.0, 0.0], math.radians(0.3)), [0, 0, 0])
    assert rotation_error(gt, closed).last == pytest.approx(0.3)
    assert rotation_error(gt, closed).max == pytest.approx(0.05 * 58)


def test_rotation_error_aligns_the_first_poses_only_when_asked():
    gt = random_trajectory(30, seed=12)
    turned = make_transform(rotation_about_axis([0.0, 0.0, 1.0], math.radians(10.0)), [0.5, 0.0, 0.0]) @ gt
    assert rotation_error(gt, turned).rmse < 1e-6
    np.testing.assert_allclose(rotation_error(gt, turned).alignment @ turned[0], gt[0], atol=1e-12)
    np.testing.assert_allclose(rotation_error(gt, turned, align_origin=False).errors_deg, 10.0, atol=1e-9)
    # The same figure for every camera on the body.
    T_body_cam = default_rig().camera("up").T_base_cam
    noisy = perturbed(gt, seed=13)
    assert rotation_error(gt @ T_body_cam, noisy @ T_body_cam).rmse == pytest.approx(rotation_error(gt, noisy).rmse,
                                                                                    rel=1e-9)


@pytest.mark.parametrize("case", ["random_walk_elsewhere", "tilting_rig", "unmatched_stamps"])
def test_rotation_error_equals_evo_ape_angle_deg_align_origin(tmp_path, case):
    if case == "unmatched_stamps":
        gt_path, est_path = _noisy_tum_pair(tmp_path)
    else:
        if case == "random_walk_elsewhere":
            gt = random_trajectory(50, seed=14)
            est = SOME_TRANSFORM @ perturbed(gt, seed=15)
        else:
            gt, est = turning_rig_trajectory(tilt_per_frame_deg=0.04)
            # A little position noise too, so evo's alignment has something to do.
            est = perturbed(est, seed=16, sigma_m=0.002, sigma_rad=0.002)
        stamps = 1_700_000_000.0 + np.arange(len(gt)) / 30.0
        gt_path, est_path = tmp_path / "gt.txt", tmp_path / "est.txt"
        write_trajectory(gt_path, stamps, gt)
        write_trajectory(est_path, stamps, est)
    _, ours = rotation_error_tum(gt_path, est_path)
    expected = _evo_ape_angle_deg(gt_path, est_path, tmp_path)
    assert ours.rmse == pytest.approx(expected["rmse"], rel=1e-6)
    assert ours.max == pytest.approx(expected["max"], rel=1e-6)
    np.testing.assert_allclose(ours.errors_deg, expected["errors"], rtol=1e-6, atol=1e-6)
    if case == "tilting_rig":
        _, aligned_ate = ate_tum(gt_path, est_path)
        assert aligned_ate.rmse < 0.005 and ours.rmse > 1.0, "small ATE after SE(3) alignment, large rotation error"


# --- the encoder-alone poses ------------------------------------------------------------------
def test_encoder_alone_poses_carry_the_encoders_scale_error():
    rig = default_rig(64, 48)
    base = make_transform(rotation_about_axis([0.0, 0.0, 1.0], 0.4), [2.0, 1.0, 1.2])
    # Starting 30 degrees into the turn: the first reading fixes T_world_base, whatever it is.
    true_angles = np.radians(30.0 + 3.0 * np.arange(121))
    gt = np.stack([rig.rig_pose(base, a) for a in true_angles])
    exact = encoder_alone_poses(rig, gt[0], true_angles)
    np.testing.assert_allclose(exact, gt, atol=1e-12)
    metrics = encoder_alone_metrics(rig, gt, 1.005 * true_angles, "mid")
    # 0.5 % of the 360 degrees turned since the first frame, about the vertical axis: a yaw
    # of 1.8 degrees by the last frame.
    turned_deg = np.degrees(true_angles - true_angles[0])
    assert metrics["last_frame_rotation_error_deg"] == pytest.approx(1.8, rel=1e-9)
    assert metrics["rotation"]["rmse_deg"] == pytest.approx(np.sqrt(np.mean((0.005 * turned_deg) ** 2)), rel=1e-9)
    # The cameras, 8 cm from the axis, are off by the chord of that yaw; the base origin, on the axis, is not.
    assert metrics["rig_unaligned"]["max_m"] < 1e-12
    assert metrics["mid_unaligned"]["max_m"] == pytest.approx(2 * 0.08 * math.sin(math.radians(1.8) / 2), rel=1e-6)


# --- where the rotation error is reported ---------------------------------------------------------
def test_runner_metrics_carry_rotation_last_frame_and_encoder_alone_errors(tmp_path):
    from types import SimpleNamespace

    from gs_core.runner import trajectory_metrics
    rig = default_rig(64, 48)
    base = make_transform(np.eye(3), [1.0, 2.0, 1.2])
    angles = np.radians(3.0 * np.arange(40))
    truth = {i: rig.rig_pose(base, a) for i, a in enumerate(angles)}
    tilted = {i: T @ make_transform(rotation_about_axis([1.0, 0.0, 0.0], math.radians(0.02 * i)), [0, 0, 0])
              for i, T in truth.items()}
    slam = SimpleNamespace(poses=tilted, keyframes=SimpleNamespace(middle="mid"))
    source = SimpleNamespace(rig=rig)
    result = trajectory_metrics(slam, source, list(range(40)), truth, tmp_path,
                                motor_angles={i: 1.004 * a for i, a in enumerate(angles)})
    assert result["rotation"]["rmse_deg"] == pytest.approx(np.sqrt(np.mean((0.02 * np.arange(40)) ** 2)))
    assert result["last_frame_rotation_error_deg"] == pytest.approx(0.02 * 39)
    encoder = result["encoder_alone"]
    assert encoder["last_frame_rotation_error_deg"] == pytest.approx(0.004 * 3.0 * 39)
    assert encoder["mid_unaligned"]["poses"] == 40
    assert (tmp_path / "rotation_error.png").stat().st_size > 1000
    without_encoder = trajectory_metrics(slam, source, list(range(40)), truth, tmp_path)
    assert "encoder_alone" not in without_encoder


def test_report_trajectory_metrics_carry_the_rotation_error(tmp_path):
    from gs_core.report import REPORT_FILES, _trajectory_metrics
    gt, est = turning_rig_trajectory(count=30, tilt_per_frame_deg=0.1)
    metrics, files = _trajectory_metrics(gt, est, np.arange(30), tmp_path)
    assert metrics["rotation"]["rmse_deg"] == pytest.approx(rotation_error(gt, est).rmse)
    assert metrics["last_frame_rotation_error_deg"] == pytest.approx(2.9)
    assert metrics["rotation"]["align_origin"] is True
    assert files["rotation_errors"] == tmp_path / REPORT_FILES["rotation_errors"]
    assert files["rotation_errors"].stat().st_size > 1000
