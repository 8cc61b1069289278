"""Densification and Gaussian optimisation (the paper's Gaussian Densification and mapping).

Densify: after tracking, render the current frame's cameras; where the silhouette says
the map is thin (S < 0.5) or the rendered surface lies well in front of the observed one,
back-project new Gaussians anchored to the current frame.

Map: with poses fixed, minimise over the map

    L_map = lambda L_up + L_mid + lambda L_down    (current frame, and one overlapping keyframe)
    L_m   = 0.8 L1(colour) + 0.2 D-SSIM + 2 L1(depth)

plus, against forgetting, the middle camera of one keyframe and one rand-list frame that
do not overlap the current frame; where such a view holds both history and novel
Gaussians, only the novel ones are used (`mapping.forgetting_render`: "novel" renders only
them, as the paper; "all" renders the whole map and updates only the novel ones).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .config import DensifyConfig, MappingConfig
from .gaussian_map import GaussianMap
from .metrics import ssim
from .raster import Gaussians, render
from .rig import Rig
from .views import View

SIDE_CAMERAS = ("up", "down")


@dataclass
class MappingTarget:
    """Views of one frame that share a rig pose, with a weight per camera."""
    views: list[View]
    T_world_rig: np.ndarray
    weights: list[float]
    mask: torch.Tensor | None = None     # which Gaussians to render (None: all)
    trainable: torch.Tensor | None = None  # which rendered Gaussians this target may change (None: all)


def camera_weight(name: str, lambda_side: float) -> float:
    return lambda_side if name in SIDE_CAMERAS else 1.0


def view_loss(out, view: View, config: MappingConfig) -> torch.Tensor:
    valid = view.depth > 0
    color_l1 = (out.color - view.color).abs().mean()
    d_ssim = 1.0 - ssim(out.color.clamp(0, 1), view.color)
    # A product with the mask, not indexing by it: the same mean without the gather and
    # scatter of a boolean index (320x240, one thread: 1.25 -> 0.39 ms a view, fwd + bwd).
    depth_l1 = ((out.depth - view.depth).abs() * valid).sum() / valid.sum().clamp(min=1)
    return (1.0 - config.ssim_weight) * color_l1 + config.ssim_weight * d_ssim + config.depth_weight * depth_l1


class Mapper:
    def __init__(self, rig: Rig, mapping: MappingConfig, densify: DensifyConfig, backend: str = "auto"):
        self.rig = rig
        self.config = mapping
        self.densify_config = densify
        self.backend = backend
        self.optimizer: torch.optim.Optimizer | None = None

    def bind(self, gmap: GaussianMap) -> None:
        c = self.config
        self.optimizer = gmap.make_optimizer({"means": c.lr_means, "colors": c.lr_colors,
                                              "opacity_logits": c.lr_opacity, "log_scales": c.lr_scales})

    # --- densification ---------------------------------------------------------------------
    def densify(self, gmap: GaussianMap, views: dict[str, View], T_world_rig: np.ndarray,
                frame_index: int, timestamp: float) -> int:
        cameras = [v.camera for v in views.values()]
        thin = {}
        if len(gmap):
            with torch.no_grad():
                outputs = render(gmap, cameras, T_world_rig, backend=self.backend)
            for out, (name, view) in zip(outputs, views.items()):
                thin[name] = self.densification_mask(out.silhouette, out.depth, view.depth)
        added = 0
        for name, view in views.items():
            wanted = thin.get(name, view.depth > 0)
            for mask, radius in sample_grids(view, self.densify_config):
                mask = mask & wanted
                if not mask.any():
                    continue
                added += gmap.add_from_depth(view.depth.cpu().numpy(), view.color.cpu().numpy(), view.camera,
                                             T_world_rig @ view.camera.T_base_cam, frame_index, timestamp,
                                             mask=mask.cpu().numpy(), radius_factor=radius,
                                             opacity=self.densify_config.initial_opacity, optimizer=self.optimizer)
        return added

    def densify_residual(self, gmap: GaussianMap, views: dict[str, View], T_world_rig: np.ndarray,
                         frame_index: int, timestamp: float, limit: int) -> int:
        """One-pixel splats where the map has the surface but not its colour
        (`residual_mask`), anchored to the stored frame; none once `limit` would be passed."""
        with torch.no_grad():
            outputs = render(gmap, [v.camera for v in views.values()], T_world_rig, backend=self.backend)
        added = 0
        for out, view in zip(outputs, views.values()):
            mask = residual_mask(out, view, self.densify_config)
            count = int(mask.sum())
            if not count or added + count > limit:
                continue
            added += gmap.add_from_depth(view.depth.cpu().numpy(), view.color.cpu().numpy(), view.camera,
                                         T_world_rig @ view.camera.T_base_cam, frame_index, timestamp,
                                         mask=mask.cpu().numpy(), radius_factor=1.0,
                                         opacity=self.densify_config.initial_opacity, optimizer=self.optimizer)
        return added

    def observation_splats(self, views: dict[str, View]) -> Gaussians:
        return observation_splats(views, self.densify_config, self.optimizer_device())

    def optimizer_device(self) -> torch.device:
        return self.optimizer.param_groups[0]["params"][0].device if self.optimizer else torch.device("cpu")

    def densification_mask(self, silhouette: torch.Tensor, rendered_depth: torch.Tensor,
                           observed_depth: torch.Tensor) -> torch.Tensor:
        """SplaTAM's mask: a thin silhouette, or an observed surface well in front of the rendered
        one (new geometry before the map; where the map is in front instead, new Gaussians
        behind it would stay hidden)."""
        valid = observed_depth > 0
        normalised = rendered_depth / silhouette.clamp(min=1e-6)
        error = (normalised - observed_depth).abs()
        reference = error[valid & (silhouette > 0.99)]
        median = reference.median() if reference.numel() else torch.tensor(0.0)
        nearer = (normalised > observed_depth) & (error > self.densify_config.depth_error_factor * median)
        return valid & ((silhouette < self.densify_config.silhouette_threshold) | nearer)

    # --- optimisation --------------------------------------------------------------------------
    def optimise(self, gmap: GaussianMap, targets: list[MappingTarget], iterations: int) -> list[float]:
        """`iterations` Adam steps on targets[0] and, per MappingConfig.targets_per_iteration,
        the others (all of them, or that many a step, in turn)."""
        if self.optimizer is None:
            raise RuntimeError("Mapper.bind(map) first")
        losses = []
        for iteration in range(iterations):
            self.optimizer.zero_grad(set_to_none=True)
            total = 0.0
            for target in self._iteration_targets(targets, iteration, iterations):
                outputs = render(_frozen_outside(gmap, target.trainable), [v.camera for v in target.views],
                                 target.T_world_rig, mask=target.mask, backend=self.backend)
                for out, view, weight in zip(outputs, target.views, target.weights):
                    total = total + weight * view_loss(out, view, self.config)
            total.backward()
            self.optimizer.step()
            with torch.no_grad():
                gmap.colors.clamp_(0.0, 1.0)
            losses.append(float(total.detach()))
        return losses

    def _iteration_targets(self, targets: list[MappingTarget], iteration: int,
                           iterations: int) -> list[MappingTarget]:
        first, others = targets[:1], targets[1:]
        share = self.config.targets_per_iteration
        if not share or share >= len(others):
            return targets
        # Every target at least once a frame: the revisit schedule counts a target chosen as
        # a stored frame seen.
        share = max(share, -(-len(others) // iterations))
        start = iteration * share
        return first + [others[(start + k) % len(others)] for k in range(share)]

    def prune(self, gmap: GaussianMap) -> int:
        return gmap.prune(self.config.min_opacity, self.config.max_scale, optimizer=self.optimizer)


def _frozen_outside(gmap: GaussianMap, trainable: torch.Tensor | None):
    """The map's Gaussians with gradients only where `trainable` is true."""
    if trainable is None:
        return gmap
    return Gaussians(*(torch.where(trainable.view(-1, *([1] * (t.dim() - 1))), t, t.detach())
                       for t in gmap.activated()))


def observation_splats(views: dict[str, View], densify: DensifyConfig, device: torch.device) -> Gaussians:
    """The frame's observation as fresh Gaussians in the rig frame, made exactly as
    densification makes them (tracking's splatted target)."""
    splats = GaussianMap(device)
    for view in views.values():
        for mask, radius in sample_grids(view, densify):
            splats.add_from_depth(view.depth.cpu().numpy(), view.color.cpu().numpy(), view.camera,
                                  view.camera.T_base_cam, 0, 0.0, mask=mask.cpu().numpy(), radius_factor=radius,
                                  opacity=densify.initial_opacity)
    with torch.no_grad():
        return Gaussians(*(t.detach() for t in splats.activated()))


def sample_grids(view: View, densify: DensifyConfig) -> list[tuple[torch.Tensor, float]]:
    """The pixels a view is back-projected at, as (mask, radius in pixels) pairs: every
    `subsample`-th pixel, k pixels wide; with `detail_gradient` > 0, every pixel (one pixel
    wide) where the colour changes faster than that per pixel (and next to it), since a splat
    k pixels wide cannot hold texture finer than itself."""
    k = densify.subsample
    valid = view.depth > 0
    grid = torch.zeros_like(valid)
    grid[k // 2::k, k // 2::k] = True
    if densify.detail_gradient <= 0 or k == 1:
        return [(grid & valid, float(k))]
    gray = view.color.mean(dim=-1)
    change = torch.zeros_like(gray)
    change[:, :-1] = (gray[:, 1:] - gray[:, :-1]).abs()
    change[:-1, :] = torch.maximum(change[:-1, :], (gray[1:, :] - gray[:-1, :]).abs())
    detail = torch.nn.functional.max_pool2d(change[None, None], 3, stride=1, padding=1)[0, 0] > densify.detail_gradient
    return [(grid & valid & ~detail, float(k)), (detail & valid, 1.0)]


def residual_mask(out, view: View, densify: DensifyConfig) -> torch.Tensor:
    """The pixels whose colour the render misses by more than densify.residual_threshold
    where its surface agrees with the observed one: the texture there is finer than the
    splats, and new geometry is the silhouette mask's job (densification_mask)."""
    silhouette = out.silhouette
    surface = out.depth / silhouette.clamp(min=1e-6)
    agrees = (surface - view.depth).abs() <= densify.residual_depth_tolerance * view.depth
    error = (out.color - view.color).abs().mean(dim=-1)
    return (view.depth > 0) & (silhouette > 0.9) & agrees & (error > densify.residual_threshold)


def frame_target(views: dict[str, View], T_world_rig: np.ndarray, lambda_side: float,
                 mask: torch.Tensor | None = None) -> MappingTarget:
    names = list(views)
    return MappingTarget([views[n] for n in names], T_world_rig, [camera_weight(n, lambda_side) for n in names],
                         mask)
