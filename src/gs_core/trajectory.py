"""Trajectory evaluation: timestamp association, Umeyama alignment, ATE, rotation error and RPE.

Poses are (N, 4, 4) numpy arrays, world <- body (as read_trajectory gives them). The
absolute trajectory error (ATE) compares positions, in the unit of the poses (metres),
after an optional Umeyama alignment of the estimate onto the ground truth. The rotation
error is the angle of T_gt^-1 T_est per pose (degrees) after moving the estimate so its
first pose is the ground truth's (evo_ape -r angle_deg --align_origin): a rig turning in
place sweeps its cameras over a circle a few centimetres wide, and an alignment fitted to
such positions leaves orientation almost free, so ATE alone can hide a tilted estimate.
The relative pose error (RPE) compares motions over a fixed frame gap and needs no alignment.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .dataset import read_trajectory
from .geometry import invert

DEFAULT_MAX_DIFF = 0.01   # seconds; evo_ape's default, so results match it without flags


def associate(reference_stamps, estimate_stamps, max_diff: float = DEFAULT_MAX_DIFF
              ) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (reference, estimate) of poses taken at the same time.

    Each estimated pose is matched to the reference pose nearest in time, if that is at most
    max_diff seconds away. A reference pose claimed by several estimates goes to the closest
    (the earliest on a tie), so every pose is used at most once. Pairs come in estimate order.
    """
    ref = np.asarray(reference_stamps, dtype=np.float64)
    est = np.asarray(estimate_stamps, dtype=np.float64)
    if ref.size == 0 or est.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order = np.argsort(ref, kind="stable")
    sorted_ref = ref[order]
    right = np.clip(np.searchsorted(sorted_ref, est), 1, len(ref) - 1) if len(ref) > 1 \
        else np.zeros(len(est), dtype=np.int64)
    left = np.maximum(right - 1, 0)
    take_left = np.abs(est - sorted_ref[left]) <= np.abs(sorted_ref[right] - est)
    nearest = np.where(take_left, left, right)
    diff = np.abs(sorted_ref[nearest] - est)
    candidates = np.flatnonzero(diff <= max_diff)
    # Closest first, so the first estimate seen for each reference pose is the one it keeps.
    by_closeness = candidates[np.lexsort((candidates, diff[candidates]))]
    _, first = np.unique(nearest[by_closeness], return_index=True)
    kept = np.sort(by_closeness[first])
    return order[nearest[kept]].astype(np.int64), kept.astype(np.int64)


# --- alignment ------------------------------------------------------------------------------
def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False
            ) -> tuple[np.ndarray, float]:
    """The similarity (s, R, t) minimising sum_i |target_i - (s R source_i + t)|^2
    (Umeyama 1991), for (N, 3) point sets; s = 1 unless with_scale.

    Returns the 4x4 matrix [[s R, t], [0, 1]] that maps source points onto the target, and
    s. Raises ValueError when the points do not determine the rotation (fewer than three,
    or all on one line), e.g. a rig that only turns in place: then compare unaligned.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"need two (N, 3) point sets, got {source.shape} and {target.shape}")
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    centred_s, centred_t = source - mean_s, target - mean_t
    covariance = centred_t.T @ centred_s / len(source)
    U, D, Vt = np.linalg.svd(covariance)
    if len(source) < 3 or D[0] == 0.0 or D[1] <= 1e-12 * D[0]:
        raise ValueError(f"alignment is undetermined: the {len(source)} positions do not span a "
                         "plane (fewer than three, or collinear); evaluate with align=False")
    # A reflection would fit better than any rotation on noisy near-planar data; forbid it.
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / np.mean(np.sum(centred_s ** 2, axis=1))) if with_scale else 1.0
    transform = np.eye(4)
    transform[:3, :3] = scale * R
    transform[:3, 3] = mean_t - scale * R @ mean_s
    return transform, scale


def apply_alignment(poses: np.ndarray, transform: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Poses moved by an umeyama() result: positions mapped by the similarity, orientations
    turned by its rotation (the scale applies to positions only)."""
    poses = np.asarray(poses, dtype=np.float64)
    aligned = poses.copy()
    aligned[:, :3, :3] = (transform[:3, :3] / scale) @ poses[:, :3, :3]
    aligned[:, :3, 3] = poses[:, :3, 3] @ transform[:3, :3].T + transform[:3, 3]
    return aligned


# --- absolute trajectory error --------------------------------------------------------------
class _Statistics:
    """RMSE, mean, median and max of the per-pose errors a subclass gives as `values`."""

    @property
    def rmse(self) -> float:
        return float(np.sqrt(np.mean(self.values ** 2)))

    @property
    def mean(self) -> float:
        return float(np.mean(self.values))

    @property
    def median(self) -> float:
        return float(np.median(self.values))

    @property
    def max(self) -> float:
        return float(np.max(self.values))


@dataclass(frozen=True)
class TrajectoryError(_Statistics):
    """Per-pose translation errors (metres) and their statistics."""
    errors: np.ndarray            # (N,) |p_gt - p_est_aligned|
    aligned_poses: np.ndarray     # (N, 4, 4) the estimate as compared (after alignment)
    alignment: np.ndarray         # 4x4 [[s R, t], [0, 1]] applied to the estimate (identity if none)
    scale: float
    aligned: bool

    @property
    def values(self) -> np.ndarray:
        return self.errors

    def summary(self) -> dict:
        return {"rmse_m": self.rmse, "mean_m": self.mean, "median_m": self.median, "max_m": self.max,
                "poses": int(len(self.errors)), "aligned": self.aligned, "scale": self.scale}


def _check_pose_pair(gt_poses, est_poses) -> tuple[np.ndarray, np.ndarray]:
    gt = np.asarray(gt_poses, dtype=np.float64)
    est = np.asarray(est_poses, dtype=np.float64)
    if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"need two (N, 4, 4) pose arrays of equal length, got {gt.shape} and {est.shape}")
    if len(gt) == 0:
        raise ValueError("no poses to compare")
    return gt, est


def ate(gt_poses, est_poses, align: bool = True, with_scale: bool = False) -> TrajectoryError:
    """Absolute trajectory error of associated poses (same length, pose i with pose i).

    align=True fits the estimate onto the ground truth by Umeyama on the positions, SE(3)
    (or Sim(3) with with_scale), as `evo_ape -a` does. align=False compares the poses as
    given: both must already be in the same world frame, e.g. when SLAM starts from the
    ground-truth first pose.
    """
    gt, est = _check_pose_pair(gt_poses, est_poses)
    transform, scale = (umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale) if align
                        else (np.eye(4), 1.0))
    aligned = apply_alignment(est, transform, scale)
    errors = np.linalg.norm(gt[:, :3, 3] - aligned[:, :3, 3], axis=1)
    return TrajectoryError(errors, aligned, transform, scale, align)


def read_associated(gt_path: str | Path, est_path: str | Path, max_diff: float = DEFAULT_MAX_DIFF
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two TUM trajectory files, associated by timestamp: (estimate stamps, ground-truth poses,
    estimated poses) of the matched pairs. Raises ValueError when no stamps match."""
    gt_stamps, gt = read_trajectory(Path(gt_path))
    est_stamps, est = read_trajectory(Path(est_path))
    gt_index, est_index = associate(gt_stamps, est_stamps, max_diff)
    if len(est_index) == 0:
        raise ValueError(f"no pose of {est_path} is within {max_diff} s of one in {gt_path}")
    return est_stamps[est_index], gt[gt_index], est[est_index]


def ate_tum(gt_path: str | Path, est_path: str | Path, max_diff: float = DEFAULT_MAX_DIFF,
            align: bool = True, with_scale: bool = False) -> tuple[np.ndarray, TrajectoryError]:
    """ATE between two TUM trajectory files, associated by timestamp; also returns the
    matched estimate timestamps. Raises ValueError when no stamps match."""
    stamps, gt, est = read_associated(gt_path, est_path, max_diff)
    return stamps, ate(gt, est, align, with_scale)


# --- rotation error -------------------------------------------------------------------------
@dataclass(frozen=True)
class RotationError(_Statistics):
    """Per-pose rotation errors (degrees) and their statistics."""
    errors_deg: np.ndarray        # (N,) angle of T_gt_i^-1 A T_est_i
    alignment: np.ndarray         # 4x4 A applied to the estimate from the left (identity if none)
    align_origin: bool

    @property
    def values(self) -> np.ndarray:
        return self.errors_deg

    @property
    def last(self) -> float:
        """The last pose's error: what a loop closure at the end of a turn must remove."""
        return float(self.errors_deg[-1])

    def summary(self) -> dict:
        return {"rmse_deg": self.rmse, "mean_deg": self.mean, "median_deg": self.median, "max_deg": self.max,
                "last_deg": self.last, "poses": int(len(self.errors_deg)), "align_origin": self.align_origin}


def rotation_error(gt_poses, est_poses, align_origin: bool = True) -> RotationError:
    """Rotation error of associated poses: the angle of T_gt_i^-1 T_est_i, in degrees.

    align_origin moves the estimate by T_gt_0 T_est_0^-1 first, so its first pose is the
    ground truth's (evo's --align_origin): the error then measures drift from the start.
    The error is the same for any camera rigidly mounted on the body (T_body_cam cancels).
    """
    gt, est = _check_pose_pair(gt_poses, est_poses)
    alignment = gt[0] @ invert(est[0]) if align_origin else np.eye(4)
    moved = alignment[:3, :3] @ est[:, :3, :3]
    errors = rotation_angle_deg(gt[:, :3, :3].transpose(0, 2, 1) @ moved)
    return RotationError(errors, alignment, align_origin)


def rotation_error_tum(gt_path: str | Path, est_path: str | Path, max_diff: float = DEFAULT_MAX_DIFF,
                       align_origin: bool = True) -> tuple[np.ndarray, RotationError]:
    """rotation_error between two TUM trajectory files, associated by timestamp as ate_tum."""
    stamps, gt, est = read_associated(gt_path, est_path, max_diff)
    return stamps, rotation_error(gt, est, align_origin)


# --- relative pose error --------------------------------------------------------------------
@dataclass(frozen=True)
class RelativeError:
    translation: np.ndarray       # (M,) metres
    rotation_deg: np.ndarray      # (M,) degrees
    delta: int

    @property
    def translation_rmse(self) -> float:
        return float(np.sqrt(np.mean(self.translation ** 2)))

    @property
    def rotation_rmse_deg(self) -> float:
        return float(np.sqrt(np.mean(self.rotation_deg ** 2)))

    def summary(self) -> dict:
        return {"translation_rmse_m": self.translation_rmse, "rotation_rmse_deg": self.rotation_rmse_deg,
                "pairs": int(len(self.translation)), "delta_frames": self.delta}


def _relative(poses: np.ndarray, delta: int) -> np.ndarray:
    """T_i^-1 T_{i+delta} for every i."""
    first, second = poses[:-delta], poses[delta:]
    R_t = first[:, :3, :3].transpose(0, 2, 1)
    motion = np.tile(np.eye(4), (len(first), 1, 1))
    motion[:, :3, :3] = R_t @ second[:, :3, :3]
    motion[:, :3, 3] = (R_t @ (second[:, :3, 3] - first[:, :3, 3])[:, :, None])[:, :, 0]
    return motion


def rpe(gt_poses, est_poses, delta: int = 1) -> RelativeError:
    """Relative pose error over a gap of `delta` poses (Sturm et al. 2012): for each i, the
    error E_i = (Q_i^-1 Q_{i+d})^-1 (P_i^-1 P_{i+d}) of the estimated motion P against the
    true motion Q, as its translation length and rotation angle. Every i is used
    (overlapping pairs, evo's all_pairs=True)."""
    gt, est = _check_pose_pair(gt_poses, est_poses)
    if not 1 <= delta < len(gt):
        raise ValueError(f"delta must be in 1..{len(gt) - 1} for {len(gt)} poses, got {delta}")
    true_motion, est_motion = _relative(gt, delta), _relative(est, delta)
    R_t = true_motion[:, :3, :3].transpose(0, 2, 1)
    error_rotation = R_t @ est_motion[:, :3, :3]
    error_translation = (R_t @ (est_motion[:, :3, 3] - true_motion[:, :3, 3])[:, :, None])[:, :, 0]
    return RelativeError(np.linalg.norm(error_translation, axis=1), rotation_angle_deg(error_rotation), delta)


def rotation_angle_deg(rotations: np.ndarray) -> np.ndarray:
    """Angles of (M, 3, 3) rotations; atan2 of sine and cosine, because arccos of the trace
    alone loses all precision near zero, where good estimates are."""
    skew = rotations - rotations.transpose(0, 2, 1)
    sine = 0.5 * np.linalg.norm(np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], axis=1), axis=1)
    cosine = 0.5 * (np.trace(rotations, axis1=1, axis2=2) - 1.0)
    return np.rad2deg(np.arctan2(sine, cosine))
