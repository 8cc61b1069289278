"""The anchored Gaussian map: isotropic Gaussians, each tied to the frame that created it.

Parameters are stored in optimisable form: means (N, 3), log_scales (N,), colors (N, 3)
(raw RGB, nominally in [0, 1]; the renderer blends them as they are) and opacity_logits (N,).
Each Gaussian also keeps its anchor: the index (anchor_frame, int64) and timestamp
(anchor_time, float64 seconds) of the frame it was added in, the paper's t_i. Loop closure
moves Gaussians rigidly with their anchor frame; mapping optimises the history and novel
sets, selected by anchor age, through boolean masks that the renderer takes as they are.

Adding or removing Gaussians replaces the parameter tensors. Pass the optimizer made by
make_optimizer() to those calls and its per-Gaussian state (Adam moments) is extended with
zeros or sliced to match, so optimisation carries on; any other optimizer over the old
tensors is stale and must be rebuilt.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from . import ply
from .raster import Gaussians
from .rig import CameraModel

PARAMETER_NAMES = ("means", "log_scales", "colors", "opacity_logits")


def _logit(p: float) -> float:
    if not 0.0 < p < 1.0:
        raise ValueError(f"opacity must be in (0, 1), got {p}")
    return float(np.log(p / (1.0 - p)))


class GaussianMap:
    def __init__(self, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32):
        self.device = torch.device(device)
        self.dtype = dtype
        self.means = self._parameter(torch.empty(0, 3))
        self.log_scales = self._parameter(torch.empty(0))
        self.colors = self._parameter(torch.empty(0, 3))
        self.opacity_logits = self._parameter(torch.empty(0))
        self.anchor_frame = torch.empty(0, dtype=torch.int64, device=self.device)
        self.anchor_time = torch.empty(0, dtype=torch.float64, device=self.device)
        # A stable identity per Gaussian, increasing in the order they were added, so replicas
        # of the map (another process's) can be told what was added, changed and removed.
        self.ids = torch.empty(0, dtype=torch.int64, device=self.device)
        self.next_id = 0

    def _parameter(self, values: torch.Tensor) -> torch.nn.Parameter:
        return torch.nn.Parameter(values.to(device=self.device, dtype=self.dtype).contiguous())

    def __len__(self) -> int:
        return self.means.shape[0]

    def parameters(self) -> dict[str, torch.nn.Parameter]:
        return {name: getattr(self, name) for name in PARAMETER_NAMES}

    def activated(self) -> Gaussians:
        """What the renderer takes: means, scales (sigma, metres), colours, opacities."""
        return Gaussians(self.means, torch.exp(self.log_scales), self.colors,
                         torch.sigmoid(self.opacity_logits))

    def make_optimizer(self, lr: Mapping[str, float]) -> torch.optim.Adam:
        """Adam with one named group per parameter; lr maps parameter names to learning rates
        (a missing name is not optimised)."""
        unknown = set(lr) - set(PARAMETER_NAMES)
        if unknown:
            raise ValueError(f"unknown parameters {sorted(unknown)}; the map has {PARAMETER_NAMES}")
        groups = [{"name": name, "params": [getattr(self, name)], "lr": rate}
                  for name, rate in lr.items()]
        # eps as in 3DGS / SplaTAM: per-Gaussian gradients are tiny, and the default 1e-8
        # would swamp their second moments and stall the update. fused: one kernel for the
        # whole update (355k Gaussians on 2 CPU threads: 7.7 -> 1.2 ms a step, the same
        # values to float rounding); a mapping frame takes 8-20 steps, the refinement 400.
        return torch.optim.Adam(groups, eps=1e-15, fused=True)

    def shallow_copy(self) -> "GaussianMap":
        """Another map over the same tensors: adding, removing and set_rows replace tensors,
        never write into them, so what is done to the copy leaves this map as it was."""
        copy = GaussianMap.__new__(GaussianMap)
        copy.__dict__.update(self.__dict__)
        return copy

    def set_rows(self, rows: torch.Tensor, values: Mapping[str, torch.Tensor]) -> None:
        """Give the Gaussians at `rows` these values (parameters by name, anchor_frame,
        anchor_time), each into a new tensor (see shallow_copy)."""
        for name, value in values.items():
            old = getattr(self, name)
            new = old.detach().index_put((rows,), torch.as_tensor(value).to(old.device, old.dtype))
            setattr(self, name, torch.nn.Parameter(new) if name in PARAMETER_NAMES else new)

    # --- adding and removing ------------------------------------------------------------
    def append(self, means: torch.Tensor, log_scales: torch.Tensor, colors: torch.Tensor,
               opacity_logits: torch.Tensor, anchor_frame: int | torch.Tensor,
               anchor_time: float | torch.Tensor,
               optimizer: torch.optim.Optimizer | None = None, ids: torch.Tensor | None = None) -> None:
        """Append k Gaussians. ids: their identities when they copy another map's (they must
        be above every id held here); by default the next k unused ones."""
        added = {"means": means, "log_scales": log_scales, "colors": colors,
                 "opacity_logits": opacity_logits}
        k = means.shape[0]
        expected = {"means": (k, 3), "log_scales": (k,), "colors": (k, 3), "opacity_logits": (k,)}
        for name, values in added.items():
            if tuple(values.shape) != expected[name]:
                raise ValueError(f"{name} must have shape {expected[name]}, got {tuple(values.shape)}")
        n = len(self)
        self._replace(optimizer, n,
                      lambda name, old: torch.cat([old, added[name].to(old)]),
                      lambda state: torch.cat([state, state.new_zeros((k, *state.shape[1:]))]))
        self.anchor_frame = torch.cat([self.anchor_frame, torch.as_tensor(
            anchor_frame, dtype=torch.int64, device=self.device).expand(k)])
        self.anchor_time = torch.cat([self.anchor_time, torch.as_tensor(
            anchor_time, dtype=torch.float64, device=self.device).expand(k)])
        if ids is None:
            ids = torch.arange(self.next_id, self.next_id + k, dtype=torch.int64)
        ids = torch.as_tensor(ids, dtype=torch.int64).to(self.device)
        if ids.shape != (k,):
            raise ValueError(f"ids must have shape ({k},), got {tuple(ids.shape)}")
        if k and ((ids[1:] <= ids[:-1]).any() or (len(self.ids) and ids[0] <= self.ids[-1])):
            raise ValueError("appended ids must increase and exceed every id in the map")
        self.ids = torch.cat([self.ids, ids])
        if k:
            self.next_id = max(self.next_id, int(ids[-1]) + 1)

    def keep(self, keep: torch.Tensor, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Keep only the Gaussians where the (N,) bool `keep` is true."""
        if keep.dtype != torch.bool or keep.shape != (len(self),):
            raise ValueError(f"keep must be a ({len(self)},) bool tensor")
        keep = keep.to(self.device)
        n = len(self)
        self._replace(optimizer, n, lambda name, old: old[keep], lambda state: state[keep])
        self.anchor_frame = self.anchor_frame[keep]
        self.anchor_time = self.anchor_time[keep]
        self.ids = self.ids[keep]

    def _replace(self, optimizer, n, new_values, new_state) -> None:
        """Swap every parameter for new_values(name, old) and, in `optimizer`, move its
        state over with new_state applied to each per-Gaussian (leading size n) tensor."""
        groups = {}
        if optimizer is not None:
            groups = {group.get("name"): group for group in optimizer.param_groups}
        for name in PARAMETER_NAMES:
            old = getattr(self, name)
            new = torch.nn.Parameter(new_values(name, old.detach()).contiguous())
            setattr(self, name, new)
            group = groups.get(name)
            if group is None:
                continue
            if group["params"][0] is not old:
                raise ValueError(f"optimizer group {name!r} does not hold this map's tensor")
            state = optimizer.state.pop(old, {})
            optimizer.state[new] = {
                key: new_state(value) if torch.is_tensor(value) and value.dim() and value.shape[0] == n
                else value for key, value in state.items()}
            group["params"][0] = new

    def add_from_depth(self, depth, rgb, camera: CameraModel, T_world_cam: np.ndarray,
                       frame_index: int, timestamp: float, mask=None, radius_factor: float = 1.0,
                       opacity: float = 0.5,
                       optimizer: torch.optim.Optimizer | None = None) -> int:
        """Back-project the valid pixels of a depth image (metres, 0 = missing) into Gaussians.

        Each gets the pixel's colour, a radius of radius_factor pixel footprints
        (z / f, as SplaTAM: neighbouring Gaussians overlap and cover the surface) and the given
        initial opacity (0.5, SplaTAM's logit 0: together with one-pixel radii a back-projected
        surface renders with a silhouette near 1 while staying easy to optimise). rgb is
        uint8 or float in [0, 1]; mask, when given, selects pixels. Returns how many were added.
        """
        depth = torch.as_tensor(np.asarray(depth), dtype=torch.float64)
        rgb_np = np.asarray(rgb)
        colors = torch.as_tensor(rgb_np.astype(np.float64) / 255.0 if rgb_np.dtype == np.uint8
                                 else rgb_np.astype(np.float64))
        H, W = camera.height, camera.width
        if depth.shape != (H, W) or colors.shape != (H, W, 3):
            raise ValueError(f"depth {tuple(depth.shape)} / rgb {tuple(colors.shape)} do not match "
                             f"camera {camera.name!r} of {W}x{H}")
        valid = torch.isfinite(depth) & (depth > 0)
        if mask is not None:
            valid &= torch.as_tensor(np.asarray(mask), dtype=torch.bool)
        v, u = valid.nonzero(as_tuple=True)
        z = depth[v, u]
        points = torch.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], 1)
        T = torch.as_tensor(np.asarray(T_world_cam, dtype=np.float64))
        world = points @ T[:3, :3].T + T[:3, 3]
        focal = 0.5 * (camera.fx + camera.fy)
        log_scales = torch.log(radius_factor * z / focal)
        logits = torch.full_like(z, _logit(opacity))
        self.append(world, log_scales, colors[v, u], logits, frame_index, timestamp, optimizer)
        return int(z.numel())

    def prune(self, min_opacity: float = 0.005, max_scale: float | None = None,
              optimizer: torch.optim.Optimizer | None = None) -> int:
        """Remove Gaussians with opacity below min_opacity or scale (sigma, metres) above
        max_scale, and any with non-finite parameters. Returns how many were removed."""
        with torch.no_grad():
            keep = torch.sigmoid(self.opacity_logits) >= min_opacity
            if max_scale is not None:
                keep &= self.log_scales <= float(np.log(max_scale))
            for values in self.parameters().values():
                keep &= torch.isfinite(values.reshape(len(self), -1)).all(dim=1)
        removed = len(self) - int(keep.sum())
        if removed:
            self.keep(keep, optimizer)
        return removed

    # --- anchors --------------------------------------------------------------------------
    def history_mask(self, current_frame: int, tau: int = 60) -> torch.Tensor:
        """Gaussians anchored at least tau frames from current_frame (the paper's history set)."""
        return (self.anchor_frame - int(current_frame)).abs() >= tau

    def novel_mask(self, current_frame: int, tau: int = 60) -> torch.Tensor:
        """Gaussians anchored within tau frames of current_frame (the novel set)."""
        return ~self.history_mask(current_frame, tau)

    def correct_anchor_frames(self, old_poses: Mapping[int, np.ndarray],
                              new_poses: Mapping[int, np.ndarray]) -> int:
        """Move every Gaussian rigidly with its anchor frame: mu* = T_new T_old^-1 mu; returns
        how many Gaussians moved (those whose anchor frame's pose changed).

        old_poses / new_poses map anchor frame indices to the frame's pose (4x4, e.g. the rig
        pose) before and after optimisation; frames absent from them stay put. Scales are
        untouched (isotropic). Optimizer moments of the means are not transformed.
        """
        if set(old_poses) != set(new_poses):
            raise ValueError("old_poses and new_poses must cover the same anchor frames")
        if not old_poses or not len(self):
            return 0
        frames, inverse = torch.unique(self.anchor_frame, return_inverse=True)
        corrections = torch.eye(4, dtype=torch.float64).repeat(len(frames), 1, 1)
        changed = torch.zeros(len(frames), dtype=torch.bool)
        for row, frame in enumerate(frames.tolist()):
            if frame in old_poses:
                T_old = np.asarray(old_poses[frame], dtype=np.float64)
                T_new = np.asarray(new_poses[frame], dtype=np.float64)
                corrections[row] = torch.as_tensor(T_new @ np.linalg.inv(T_old))
                changed[row] = not np.array_equal(T_old, T_new)
        moved_count = int(changed.to(inverse.device)[inverse].sum())
        corrections = corrections.to(self.device)[inverse]
        with torch.no_grad():
            means = self.means.to(torch.float64)
            moved = (corrections[:, :3, :3] @ means[:, :, None]).squeeze(2) + corrections[:, :3, 3]
            self.means.copy_(moved.to(self.dtype))
        return moved_count

    # --- files ----------------------------------------------------------------------------
    def save_ply(self, path: str | Path) -> None:
        arrays = {name: values.detach().cpu().numpy() for name, values in self.parameters().items()}
        ply.write_gaussians(path, arrays["means"], arrays["log_scales"], arrays["colors"],
                            arrays["opacity_logits"], self.anchor_frame.cpu().numpy(),
                            self.anchor_time.cpu().numpy())

    @classmethod
    def load_ply(cls, path: str | Path, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32) -> "GaussianMap":
        arrays = ply.read_gaussians(path)
        gmap = cls(device, dtype)
        gmap.append(*(torch.as_tensor(arrays[name]) for name in PARAMETER_NAMES),
                    torch.as_tensor(arrays["anchor_frame"]), torch.as_tensor(arrays["anchor_time"]))
        return gmap
