"""Rig tracking by render-and-compare (the paper's Tracking section).

One rig pose is solved for all cameras, since they are rigid on the mast:

    L_track = sum_cameras sum_p [S(p) > 0.99] [D(p) > 0] ( |D^(p) - D(p)| + 0.5 |C^(p) - C(p)| )

rendering only the novel Gaussians (anchored within tau_t frames). The pose is a right
perturbation xi of the initial rig pose, optimised with Adam, coarse to fine over an image
pyramid, each level stopping once an update moves the pose less than a threshold.

The initial pose comes from the motor: T_world_base * Rot(axis, angle), combined with the
correction that tracking applied to the previous frames (see TrackingConfig.prior).

This is `tracking.method: render`; the default, depth against depth, is geometric_tracking.py.
PosePredictor serves both.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .config import TrackingConfig
from .encoder_model import EncoderScale
from .geometry import invert, rotation_about_axis
from .raster import Gaussians, render, se3_exp
from .rig import Rig
from .views import View, downsample


@dataclass
class TrackingResult:
    T_world_rig: np.ndarray
    iterations: int = 0
    loss_start: float = float("nan")   # first evaluation, at the coarsest level
    loss_end: float = float("nan")     # best, at the finest level (levels differ in scale)
    pixels: int = 0                    # pixels that took part at the finest level
    converged_levels: list[bool] = field(default_factory=list)
    # The geometric method's last Gauss-Newton normal matrix (6x6, the right perturbation
    # (rho, phi) of T_world_rig, prior included) and residual variance; None / nan otherwise.
    information: np.ndarray | None = None
    residual_variance: float = float("nan")


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def pose_covariance(result: TrackingResult | None, R_parent_rig: np.ndarray,
                    t_rig_child: np.ndarray | None = None) -> np.ndarray | None:
    """The 6x6 covariance of a pose that hangs off the tracked rig pose (the rig's own, or a
    child frame at t_rig_child in the rig frame), in ROS order (x, y, z, rot x, y, z) and in
    the parent's axes: inv(H) * residual variance, mapped through
    d(position, rotation)/d(rho, phi) = [[R, -R [t]x], [0, R]]. None where the tracking has
    no normal matrix (the first frame, the render method) or it is singular."""
    if result is None or result.information is None or not np.isfinite(result.residual_variance):
        return None
    try:
        covariance = np.linalg.inv(result.information) * result.residual_variance
    except np.linalg.LinAlgError:
        return None
    R = np.asarray(R_parent_rig, dtype=np.float64)
    t = np.zeros(3) if t_rig_child is None else np.asarray(t_rig_child, dtype=np.float64)
    J = np.zeros((6, 6))
    J[:3, :3], J[:3, 3:], J[3:, 3:] = R, -R @ skew(t), R
    mapped = J @ covariance @ J.T
    return 0.5 * (mapped + mapped.T) if np.all(np.isfinite(mapped)) else None


def encoder_covariance(config: TrackingConfig) -> np.ndarray:
    """The covariance of a pose taken from the encoder (tracking lost): its prior's sigmas,
    the motor axis' wobble, far above what an alignment's covariance says."""
    return np.diag([config.prior_sigma_translation ** 2] * 3 + [config.prior_sigma_rotation ** 2] * 3)


class PosePredictor:
    """Initial rig poses from the motor prior and the history of tracking corrections."""

    def __init__(self, rig: Rig, config: TrackingConfig, estimate_scale: bool = False):
        self.rig = rig
        self.config = config
        self.T_world_base: np.ndarray | None = None
        self._corrections: list[np.ndarray] = []     # C_t = T_est_t @ T_prior_t^-1 (world frame)
        self.gated = 0                               # predictions that fell back to the bare prior
        self._poses: list[np.ndarray] = []
        self._angles: list[float] = []
        self._stamps: list[float] = []                # s; NaN where not given
        self.angle0 = 0.0
        # None: the encoder's scale is taken as exact (the paper's variant).
        self.encoder_scale = EncoderScale(config.encoder_scale_weight) if estimate_scale else None

    @property
    def scale(self) -> float:
        return 1.0 if self.encoder_scale is None else float(self.encoder_scale.scale)

    @property
    def offset(self) -> float:
        return 0.0 if self.encoder_scale is None else float(self.encoder_scale.offset)

    def start(self, T_world_rig0: np.ndarray, motor_angle: float) -> None:
        """Anchor the world frame: the first rig pose is known."""
        angle = motor_angle if np.isfinite(motor_angle) else 0.0
        self.angle0 = angle
        self.T_world_base = self.rig.base_pose(T_world_rig0, angle)

    def turn(self, motor_angle: float) -> float:
        """The motor angle the encoder reading stands for, its scale applied."""
        return self.angle0 + self.scale * (motor_angle - self.angle0) + self.offset

    def prior(self, motor_angle: float) -> np.ndarray | None:
        if self.T_world_base is None or not np.isfinite(motor_angle):
            return None
        return self.T_world_base @ self.rig.motor_transform(self.turn(motor_angle))

    def has_increment(self, motor_angle: float) -> bool:
        """Whether increment() is the encoder's turn (a reading at the last frame and this one)."""
        return bool(self._angles) and bool(np.isfinite(self._angles[-1])) and bool(np.isfinite(motor_angle))

    def increment(self, motor_angle: float, stamp: float = float("nan")) -> np.ndarray:
        """The last pose moved by the encoder's turn since then: blind to where the base is
        (without both readings, the last motion carried on to `stamp`)."""
        if self.has_increment(motor_angle):
            return self._poses[-1] @ self.encoder_step(self._angles[-1], motor_angle)
        return self.constant_velocity(stamp)

    def encoder_step(self, from_angle: float, to_angle: float) -> np.ndarray:
        """The rig's motion (in its own frame) as the encoder turns from one reading to another."""
        return invert(self.rig.motor_transform(self.turn(from_angle))) @ self.rig.motor_transform(self.turn(to_angle))

    def predict(self, motor_angle: float, stamp: float = float("nan")) -> np.ndarray:
        prior = self.prior(motor_angle) if self.config.use_motor_prior else None
        if prior is None:
            return self.constant_velocity(stamp)
        mode = self.config.prior
        if mode == "none" or not self._corrections:
            return prior
        last = self._corrections[-1]
        if mode == "last" or len(self._corrections) < 2:
            predicted = last @ prior
        else:
            predicted = last @ invert(self._corrections[-2]) @ last @ prior
        return predicted if self._within_gate(predicted, prior) else prior

    def _within_gate(self, predicted: np.ndarray, prior: np.ndarray) -> bool:
        c = self.config
        relative = invert(prior) @ predicted
        translation = np.linalg.norm(relative[:3, 3]) / c.prior_sigma_translation
        rotation = np.linalg.norm(rotation_vector(relative[:3, :3])) / c.prior_sigma_rotation
        inside = max(translation, rotation) <= c.prior_gate
        if not inside:
            self.gated += 1
        return inside

    def constant_velocity(self, stamp: float = float("nan")) -> np.ndarray:
        """The last motion carried on: for the time since the last frame where the stamps are
        known (a live tracker skips frames, so the next frame may be several periods on), else
        for one frame."""
        if len(self._poses) < 2:
            return self._poses[-1].copy()
        step = invert(self._poses[-2]) @ self._poses[-1]
        t_prev, t_last = (self._stamps[-2], self._stamps[-1]) if len(self._stamps) >= 2 else (np.nan, np.nan)
        if np.isfinite(stamp) and np.isfinite(t_prev) and np.isfinite(t_last) and t_last > t_prev:
            step = scaled_motion(step, (stamp - t_last) / (t_last - t_prev))
        return self._poses[-1] @ step

    def record(self, T_world_rig: np.ndarray, motor_angle: float, stamp: float = float("nan")) -> None:
        self._poses.append(np.asarray(T_world_rig, dtype=np.float64).copy())
        self._angles.append(motor_angle)
        self._stamps.append(float(stamp))
        prior = self.prior(motor_angle)
        if prior is not None:
            self._corrections.append(self._poses[-1] @ invert(prior))
            if self.encoder_scale is not None and len(self._poses) > 1:
                self.encoder_scale.observe(motor_angle - self.angle0, self.tracked_turn(T_world_rig, motor_angle))
        self._poses, self._corrections, self._angles = self._poses[-3:], self._corrections[-3:], self._angles[-3:]
        self._stamps = self._stamps[-3:]

    def tracked_turn(self, T_world_rig: np.ndarray, motor_angle: float) -> float:
        """The turn since the first frame that a tracked pose shows: the encoder's (scaled) turn
        plus the rotation about the axis left between it and the pose."""
        axis = self.rig.axis_direction / np.linalg.norm(self.rig.axis_direction)
        # Turns about the axis commute, so the rest is Rot(axis, angle error) times the wobble.
        rest = invert(self.prior(motor_angle)) @ np.asarray(T_world_rig, dtype=np.float64)
        return self.turn(motor_angle) - self.angle0 + float(rotation_vector(rest[:3, :3]) @ axis)

    def rebase(self, T_world_rig: np.ndarray, motor_angle: float) -> None:
        """After a loop closure moved the last pose: continue from the corrected one."""
        self._poses = [np.asarray(T_world_rig, dtype=np.float64).copy()]
        self._angles = [motor_angle]
        self._stamps = self._stamps[-1:]
        prior = self.prior(motor_angle)
        self._corrections = [] if prior is None else [self._poses[0] @ invert(prior)]

    @property
    def last_pose(self) -> np.ndarray | None:
        return self._poses[-1] if self._poses else None


def scaled_motion(T: np.ndarray, fraction: float) -> np.ndarray:
    """A rigid motion taken `fraction` times (rotation about its own axis, translation scaled:
    the first order of the screw motion, enough for a prediction)."""
    rv = rotation_vector(T[:3, :3])
    angle = float(np.linalg.norm(rv))
    out = np.eye(4)
    if angle > 1e-12:
        out[:3, :3] = rotation_about_axis(rv / angle, fraction * angle)
    out[:3, 3] = fraction * T[:3, 3]
    return out


def tracking_loss(outputs, views: list[View], config: TrackingConfig) -> tuple[torch.Tensor, int]:
    """The paper's loss, with depth and colour divided by the silhouette. The blended depth
    sum_i w_i z_i falls short of the surface by (1 - S) z: at S = 0.99 and 4 m that is 4 cm,
    far more than the jitter tracking must resolve."""
    total = 0.0
    pixels = 0
    for out, view in zip(outputs, views):
        mask = (out.silhouette.detach() > config.silhouette_threshold) & (view.depth > 0)
        if not mask.any():
            continue
        silhouette = out.silhouette[mask]
        depth_error = (out.depth[mask] / silhouette - view.depth[mask]).abs()
        color_error = (out.color[mask] / silhouette[:, None] - view.color[mask]).abs().sum(dim=-1)
        total = total + config.depth_weight * depth_error.sum() + config.color_weight * color_error.sum()
        pixels += int(mask.sum())
    if pixels == 0:
        return torch.zeros((), requires_grad=True), 0
    return total / pixels, pixels


def tracked_cameras(rig: Rig, config: TrackingConfig) -> list[str]:
    """The cameras tracking uses (`tracking.cameras`; empty: every camera of the rig)."""
    names = config.cameras or list(rig.camera_names)
    unknown = set(names) - set(rig.camera_names)
    if unknown:
        raise ValueError(f"tracking.cameras names unknown camera(s) {sorted(unknown)}")
    return names


class RigTracker:
    def __init__(self, rig: Rig, config: TrackingConfig, backend: str = "auto"):
        self.rig = rig
        self.config = config
        self.backend = backend
        self.camera_names = tracked_cameras(rig, config)

    def track(self, gaussians, views: dict[str, View], T_init: np.ndarray,
              mask: torch.Tensor | None = None, observation_splats: Gaussians | None = None,
              T_prior: np.ndarray | None = None) -> TrackingResult:
        """observation_splats: the current frame's observation as Gaussians in the rig frame
        (made like the map's); with config.target == "splatted" their renders are the target."""
        map_splats = _frozen(gaussians)
        T = np.asarray(T_init, dtype=np.float64).copy()
        result = TrackingResult(T)
        for level, (scale, iterations) in enumerate(zip(self.config.scales, self.config.iterations)):
            factor = max(1, int(round(1.0 / scale)))
            level_views = [downsample(views[name], factor) for name in self.camera_names]
            if self.config.target == "splatted" and observation_splats is not None:
                level_views = self._splatted_targets(observation_splats, level_views)
            step = self.config.lr_decay_per_level ** level
            T, converged = self._optimise_level(map_splats, level_views, T, iterations, mask, result, step, T_prior)
            result.converged_levels.append(converged)
        result.T_world_rig = T
        return result

    def _splatted_targets(self, splats: Gaussians, views: list[View]) -> list[View]:
        with torch.no_grad():
            outputs = render(splats, [v.camera for v in views], np.eye(4), backend=self.backend)
        targets = []
        for out, view in zip(outputs, views):
            covered = (out.silhouette > self.config.silhouette_threshold) & (view.depth > 0)
            silhouette = out.silhouette.clamp(min=1e-6)
            targets.append(View(view.camera, torch.where(covered[..., None], out.color / silhouette[..., None],
                                                         view.color),
                                torch.where(covered, out.depth / silhouette, torch.zeros_like(view.depth))))
        return targets

    def _prior_loss(self, T: np.ndarray, T_prior: np.ndarray | None, delta: torch.Tensor) -> torch.Tensor:
        c = self.config
        if T_prior is None or c.prior_weight <= 0:
            return delta.sum() * 0.0
        # log(T_prior^-1 T exp(delta)) ~ xi0 + delta for the small deviations at stake.
        relative = invert(T_prior) @ T
        xi0 = torch.as_tensor(np.concatenate([relative[:3, 3], rotation_vector(relative[:3, :3])]))
        xi = xi0 + delta
        return c.prior_weight * ((xi[:3] / c.prior_sigma_translation).square().sum()
                                 + (xi[3:] / c.prior_sigma_rotation).square().sum())

    def _optimise_level(self, gaussians, views: list[View], T: np.ndarray, iterations: int,
                        mask, result: TrackingResult, step: float,
                        T_prior: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
        rho = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        phi = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        optimiser = torch.optim.Adam([{"params": [rho], "lr": self.config.lr_translation * step},
                                      {"params": [phi], "lr": self.config.lr_rotation * step}])
        cameras = [v.camera for v in views]
        best_loss, best_delta = float("inf"), torch.zeros(6, dtype=torch.float64)
        converged = False
        for _ in range(iterations):
            delta = torch.cat([rho, phi])
            outputs = render(gaussians, cameras, T, pose_delta=delta, mask=mask, backend=self.backend)
            loss, pixels = tracking_loss(outputs, views, self.config)
            if pixels == 0:
                break
            loss = loss + self._prior_loss(T, T_prior, delta)
            value = float(loss.detach())
            if np.isnan(result.loss_start):
                result.loss_start = value
            if value < best_loss:
                best_loss, best_delta = value, delta.detach().clone()
            result.pixels = pixels
            optimiser.zero_grad()
            loss.backward()
            before = torch.cat([rho, phi]).detach().clone()
            optimiser.step()
            result.iterations += 1
            moved = torch.cat([rho, phi]).detach() - before
            if (moved[:3].norm() < self.config.converged_translation
                    and moved[3:].norm() < self.config.converged_rotation):
                converged = True
                break
        if np.isfinite(best_loss):
            result.loss_end = best_loss
        with torch.no_grad():
            return T @ se3_exp(best_delta).numpy(), converged


def _frozen(source) -> Gaussians:
    """The map's tensors without their autograd history: tracking moves only the pose."""
    g = source.activated() if hasattr(source, "activated") else Gaussians(*source)
    return Gaussians(*(t.detach() for t in g))


def rotation_vector(R: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * axis
    return angle / (2.0 * np.sin(angle)) * axis
