"""Trajectory evaluation: association, Umeyama alignment, ATE and RPE, against evo."""
from __future__ import annotations

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.tools import file_interface

from gs_core.dataset import write_trajectory
from gs_core.geometry import invert, make_transform, rotation_about_axis
from gs_core.trajectory import (apply_alignment, associate, ate, ate_tum, rotation_angle_deg, rpe,
                                umeyama)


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
