"""Cameras as the rasterizers take them: pinhole intrinsics and world-to-camera matrices.

Pose perturbation convention: the rendered rig pose is T_world_rig @ exp(xi), with
xi = (rho, phi) in R^6 (translation part first, then rotation) and exp the SE(3)
exponential; xi is a right (body-frame) perturbation, expressed in the rig frame, shared by
all cameras of the rig. A tracker that has optimised xi updates its pose estimate with
T_world_rig @ se3_exp(xi).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..rig import CameraModel


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics with pixel centres at integer coordinates (as in rig.CameraModel)."""
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def of(cls, camera: CameraModel) -> "Intrinsics":
        return cls(camera.fx, camera.fy, camera.cx, camera.cy, int(camera.width), int(camera.height))

    def as_args(self) -> tuple:
        return (self.fx, self.fy, self.cx, self.cy, self.width, self.height)


def se3_hat(xi: torch.Tensor) -> torch.Tensor:
    """The 4x4 twist matrix of xi = (rho, phi)."""
    rho, phi = xi[:3], xi[3:]
    zero = torch.zeros((), dtype=xi.dtype, device=xi.device)
    return torch.stack([
        torch.stack([zero, -phi[2], phi[1], rho[0]]),
        torch.stack([phi[2], zero, -phi[0], rho[1]]),
        torch.stack([-phi[1], phi[0], zero, rho[2]]),
        torch.stack([zero, zero, zero, zero]),
    ])


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """SE(3) exponential of xi = (rho, phi), differentiable everywhere including xi = 0."""
    return torch.linalg.matrix_exp(se3_hat(xi))


def _as_pose(T: np.ndarray | torch.Tensor, device: torch.device) -> torch.Tensor:
    pose = torch.as_tensor(T, device=device)
    if pose.shape != (4, 4):
        raise ValueError(f"a pose must be 4x4, got shape {tuple(pose.shape)}")
    return pose.to(torch.float64)


def rig_view_matrices(T_world_rig: np.ndarray | torch.Tensor, cameras: Sequence[CameraModel],
                      pose_delta: torch.Tensor | None, dtype: torch.dtype,
                      device: torch.device) -> torch.Tensor:
    """(C, 3, 4) world-to-camera matrices [R | t] of the rig's cameras.

    Composed in float64 (poses far from the origin lose little when cast to the render dtype
    afterwards); differentiable in pose_delta and in T_world_rig when that is a tensor.
    """
    T_wr = _as_pose(T_world_rig, device)
    if pose_delta is not None:
        if pose_delta.shape != (6,):
            raise ValueError(f"pose_delta must have shape (6,), got {tuple(pose_delta.shape)}")
        T_wr = T_wr @ se3_exp(pose_delta.to(device=device, dtype=torch.float64))
    T_bc = torch.stack([_as_pose(cam.T_base_cam, device) for cam in cameras])
    T_wc = T_wr @ T_bc
    R_t = T_wc[:, :3, :3].transpose(1, 2)
    t = -(R_t @ T_wc[:, :3, 3:])
    return torch.cat([R_t, t], dim=2).to(dtype)


def scaled_cameras(cameras: Sequence[CameraModel], factor: float) -> list[CameraModel]:
    """The cameras at `factor` times their resolution (coarse levels of coarse-to-fine tracking)."""
    if factor <= 0:
        raise ValueError(f"scale factor must be positive, got {factor}")
    return [cam.scaled(max(1, round(cam.width * factor)), max(1, round(cam.height * factor)))
            for cam in cameras]
