"""A 2D occupancy grid from the Gaussian map, for planners that take one (nav2's map server
and costmaps read nav_msgs/OccupancyGrid).

A cell is occupied where opaque Gaussians lie in a height band of the map frame (z up, REP-103:
the rig stands on the floor, so the band is where the robot would hit something). A cell is
free where the cameras saw through it: on the line, in the plane, from a camera centre to an
occupied cell (a depth ray ends on the surface, so the space before it is empty). Every other
cell is unknown. Coarse on purpose: a rotating rig sees the room from one place, so what hides
behind the first wall stays unknown.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OCCUPIED, FREE, UNKNOWN = 100, 0, -1


@dataclass(frozen=True)
class GridSpec:
    resolution_m: float = 0.05
    min_z_m: float = -0.5          # the height band, in the map frame
    max_z_m: float = 0.5
    min_opacity: float = 0.5
    min_gaussians: int = 2         # a lone Gaussian (a floater) occupies no cell
    margin_cells: int = 2

    def __post_init__(self):
        if not self.resolution_m > 0 or not self.max_z_m > self.min_z_m:
            raise ValueError(f"grid: resolution {self.resolution_m} m must be > 0 and the band "
                             f"[{self.min_z_m}, {self.max_z_m}] m not empty")


@dataclass
class OccupancyGrid:
    cells: np.ndarray              # (height, width) int8, row 0 at origin_xy's y: OCCUPIED/FREE/UNKNOWN
    origin_xy: tuple[float, float]   # the map-frame position of cell (0, 0)'s corner
    resolution_m: float

    def cell_of(self, xy) -> tuple[int, int]:
        """(row, column) of the cell holding map-frame point xy."""
        col, row = np.floor((np.asarray(xy, dtype=np.float64) - self.origin_xy) / self.resolution_m).astype(int)
        return int(row), int(col)


def occupancy_grid(means: np.ndarray, opacities: np.ndarray, sensor_origins: np.ndarray,
                   spec: GridSpec = GridSpec()) -> OccupancyGrid:
    """means (N, 3) and opacities (N,) of the Gaussians, sensor_origins (M, 3): the camera
    centres the map was seen from (the rig's frames)."""
    means = np.asarray(means, dtype=np.float64).reshape(-1, 3)
    opacities = np.asarray(opacities, dtype=np.float64).reshape(-1)
    origins = np.asarray(sensor_origins, dtype=np.float64).reshape(-1, 3)[:, :2]
    keep = (opacities >= spec.min_opacity) & (means[:, 2] >= spec.min_z_m) & (means[:, 2] <= spec.max_z_m) \
        & np.isfinite(means).all(axis=1)
    points = means[keep, :2]
    extent = np.concatenate([points, origins]) if len(origins) else points
    if len(extent) == 0:
        return OccupancyGrid(np.full((1, 1), UNKNOWN, np.int8), (0.0, 0.0), spec.resolution_m)
    r = spec.resolution_m
    lower = np.floor(extent.min(axis=0) / r) - spec.margin_cells
    upper = np.floor(extent.max(axis=0) / r) + spec.margin_cells
    width, height = (upper - lower + 1).astype(int)
    cells = np.full((height, width), UNKNOWN, np.int8)

    def index(xy: np.ndarray) -> np.ndarray:          # (K, 2) -> (K, 2) of (row, col)
        colrow = (np.floor(xy / r) - lower).astype(np.int64)
        return colrow[:, ::-1]

    counts = np.zeros((height, width), np.int64)
    if len(points):
        rc = index(points)
        np.add.at(counts, (rc[:, 0], rc[:, 1]), 1)
    occupied = counts >= spec.min_gaussians
    if occupied.any() and len(origins):
        targets = (np.argwhere(occupied)[:, ::-1] + lower + 0.5) * r          # cell centres, (x, y)
        # A turning rig's camera centres share a few cells: one ray fan per cell.
        for origin in (np.unique(np.floor(origins / r), axis=0) + 0.5) * r:
            _mark_free(cells, occupied, origin, targets, r, index)
    cells[occupied] = OCCUPIED
    return OccupancyGrid(cells, (float(lower[0] * r), float(lower[1] * r)), r)


def _mark_free(cells, occupied, origin, targets, r, index) -> None:
    """Cells on the segments origin -> each target (sampled at a third of a cell) become free,
    up to the first occupied cell on the way: a camera does not see through a wall."""
    span = np.linalg.norm(targets - origin, axis=1)
    steps = int(np.ceil(span.max() / (r / 3))) + 1
    t = np.linspace(0.0, 1.0, steps)[None, :, None]
    samples = origin + t * (targets - origin)[:, None, :]
    rc = index(samples.reshape(-1, 2)).reshape(len(targets), steps, 2)
    hit = occupied[rc[..., 0], rc[..., 1]]
    first_hit = np.where(hit.any(axis=1), hit.argmax(axis=1), steps)
    seen = np.arange(steps)[None, :] < first_hit[:, None]
    cells[rc[seen][:, 0], rc[seen][:, 1]] = FREE


def map_grid(gaussian_map, rig, poses, spec: GridSpec = GridSpec()) -> OccupancyGrid:
    """The grid of a GaussianMap seen by a rig from poses ({frame: T_world_rig}): every camera
    centre of every frame is a ray origin. The height band is relative to the rig at its first
    frame: the map frame's origin is wherever the first pose was given (the rig itself, or a
    survey frame), and the rig's height on the robot is what the user knows."""
    import torch
    with torch.no_grad():
        means = gaussian_map.means.detach().cpu().numpy().astype(np.float64)
        opacities = torch.sigmoid(gaussian_map.opacity_logits.detach()).cpu().numpy()
    if poses:
        means[:, 2] -= poses[min(poses)][2, 3]
    centres = [rig.camera_pose(T, name)[:3, 3] for T in poses.values() for name in rig.camera_names]
    return occupancy_grid(means, opacities, np.array(centres).reshape(-1, 3), spec)
