"""Closing a detected loop (the paper's Pose Graph Optimization, Gaussian Updating and
Bundle Adjusting), as one sequence of steps over explicit inputs:

1. loop edge: track the candidate frame against the history Gaussians only (the same
   three-camera tracking loss), T_ij = T_i^-1 T_j^hist with F_i the dominant anchor;
2. pose graph over every frame (odometry + loop edges), see pose_graph.py;
3. Gaussian updating: every Gaussian moves with its anchor frame, mu* = T_opt T_origin^-1 mu;
   or, for the ablation, `refine_iterations` of map refinement instead;
4. bundle adjustment: keyframes and rand-list frames, mixed and split into bins of
   `bin_size` frames adjacent in time, refine their poses with the middle-camera tracking
   loss against the map; the map is fixed here, so each bin's loss separates per frame;
5. a last pose graph with those poses held fixed moves every other frame.

The core owns no ROS; RigSlam calls close() and applies the returned poses.
"""
from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ..config import SlamConfig
from ..gaussian_map import GaussianMap
from ..geometry import invert
from ..keyframes import KeyframeDatabase, StoredFrame
from ..mapping import Mapper, frame_target
from ..raster import Gaussians
from ..rig import Rig
from ..tracking import RigTracker
from ..views import View, view_of
from .detection import LoopCandidate
from .pose_graph import Edge, PoseGraph, PoseGraphResult, odometry_edges

log = logging.getLogger("rigsplat.loop")


@dataclass
class LoopClosureResult:
    frame: int                          # F_j, the candidate frame
    partner: int                        # F_i
    accepted: bool
    reason: str = ""
    loop_edge: Edge | None = None
    correction_m: float = 0.0           # how far the pose graph moved F_j
    gaussians_moved: int = 0
    poses: dict[int, np.ndarray] = field(default_factory=dict, repr=False)
    seconds: dict[str, float] = field(default_factory=dict)
    graph: list[PoseGraphResult] = field(default_factory=list, repr=False)

    def summary(self) -> dict:
        return {"frame": self.frame, "partner": self.partner, "accepted": self.accepted, "reason": self.reason,
                "correction_cm": round(100 * self.correction_m, 4), "gaussians_moved": self.gaussians_moved,
                "graph_error": [(round(g.error_before, 6), round(g.error_after, 6)) for g in self.graph],
                "seconds": {k: round(v, 3) for k, v in self.seconds.items()}}


class LoopCloser:
    def __init__(self, rig: Rig, config: SlamConfig, mapper: Mapper, middle: str,
                 prior: Callable[[int], np.ndarray | None]):
        """prior(frame index) gives that frame's encoder pose (tracking's prior term)."""
        self.rig = rig
        self.config = config
        self.mapper = mapper
        self.middle = middle
        self.prior = prior
        c = config.loop
        self.graph = PoseGraph((c.odometry_sigma_rotation, c.odometry_sigma_translation),
                               (c.loop_sigma_rotation, c.loop_sigma_translation), c.huber_scale, c.reject_sigma)
        edge_config = copy.deepcopy(config.tracking)
        edge_config.prior_weight = 0.0          # the loop edge measures the map, not the encoder
        self.edge_tracker = RigTracker(rig, edge_config, config.backend)
        ba_config = copy.deepcopy(config.tracking)
        ba_config.cameras = [middle]
        levels = min(len(c.bundle_iterations), len(config.tracking.scales))   # the finest ones
        ba_config.iterations = list(c.bundle_iterations[-levels:])
        ba_config.scales = list(config.tracking.scales[-levels:])
        self.ba_tracker = RigTracker(rig, ba_config, config.backend)
        self.edges: list[Edge] = []             # loop edges accepted so far

    def close(self, candidate: LoopCandidate, poses: dict[int, np.ndarray], tracking_map: GaussianMap,
              gmap: GaussianMap, keyframes: KeyframeDatabase, device: torch.device) -> LoopClosureResult:
        """Both halves in one process (what `rigsplat run` does)."""
        result = self.propose(candidate, poses, tracking_map)
        if not result.accepted:
            return result
        return self.apply(result, poses, tracking_map, gmap, keyframes, device)

    def propose(self, candidate: LoopCandidate, poses: dict[int, np.ndarray],
                tracking_map: GaussianMap) -> LoopClosureResult:
        """The loop server's half: the loop edge and the pose graph. `accepted` with the
        optimised poses, or refused with a reason; nothing is changed."""
        seconds: dict[str, float] = {}
        result = LoopClosureResult(candidate.frame_index, candidate.partner, False, seconds=seconds)
        if candidate.partner not in poses:
            result.reason = f"partner frame {candidate.partner} has no pose"
            return result
        clock = time.perf_counter()
        edge = self.loop_edge(candidate, poses, tracking_map)
        seconds["relative_pose"] = time.perf_counter() - clock
        result.loop_edge = edge
        clock = time.perf_counter()
        first = self.graph.optimise(poses, odometry_edges(poses) + self.edges + [edge])
        seconds["pose_graph"] = time.perf_counter() - clock
        result.graph.append(first)
        if edge in first.rejected:
            result.reason = "loop edge contradicts the odometry (rejected by the pose graph)"
            return result
        result.accepted = True
        result.poses = first.poses
        result.correction_m = _moved(poses, first.poses, candidate.frame_index)
        return result

    def apply(self, proposal: LoopClosureResult, poses: dict[int, np.ndarray], tracking_map: GaussianMap,
              gmap: GaussianMap, keyframes: KeyframeDatabase, device: torch.device) -> LoopClosureResult:
        """The mapper's half, on an accepted proposal: Gaussian updating (or map refinement),
        bundle adjustment and the last pose graph. `poses` are the poses before the loop."""
        c = self.config.loop
        result = proposal
        seconds = result.seconds
        new_poses = {i: result.poses.get(i, T) for i, T in poses.items()}
        self.edges.append(result.loop_edge)
        clock = time.perf_counter()
        if c.gaussian_update:
            result.gaussians_moved = self.update_gaussians([gmap, tracking_map], poses, new_poses)
        seconds["gaussian_update"] = time.perf_counter() - clock
        if c.refine_iterations > 0:
            clock = time.perf_counter()
            self.refine_map(gmap, keyframes, new_poses, device)
            seconds["refine_map"] = time.perf_counter() - clock
        if c.bundle_adjustment:
            clock = time.perf_counter()
            adjusted = self.bundle_adjust(tracking_map, keyframes, new_poses, device)
            seconds["bundle_adjustment"] = time.perf_counter() - clock
            clock = time.perf_counter()
            second = self.graph.optimise(new_poses, odometry_edges(poses) + self.edges, fixed=adjusted)
            seconds["pose_graph_2"] = time.perf_counter() - clock
            result.graph.append(second)
            new_poses = second.poses
        result.poses = new_poses
        result.correction_m = _moved(poses, new_poses, result.frame)
        edge = result.loop_edge
        log.info("loop %d-%d closed: F_j moved %.2f mm, %d Gaussians moved, %s", edge.i, edge.j,
                 1000 * result.correction_m, result.gaussians_moved,
                 ", ".join(f"{k} {v:.2f} s" for k, v in seconds.items()))
        return result

    # --- the steps ---------------------------------------------------------------------------
    def loop_edge(self, candidate: LoopCandidate, poses: dict[int, np.ndarray], tracking_map: GaussianMap) -> Edge:
        history = tracking_map.history_mask(candidate.frame_index, self.config.loop.tau_t)
        splats = self._splats(candidate.views)
        tracked = self.edge_tracker.track(tracking_map, candidate.views, poses[candidate.frame_index], history,
                                          splats)
        T_j = tracked.T_world_rig
        return Edge(candidate.partner, candidate.frame_index, invert(poses[candidate.partner]) @ T_j, "loop")

    @staticmethod
    def update_gaussians(maps: list[GaussianMap], old: dict[int, np.ndarray], new: dict[int, np.ndarray]) -> int:
        moved = 0
        for gmap in maps:
            gmap.correct_anchor_frames(old, new)
            moved = max(moved, len(gmap))
        return moved

    def refine_map(self, gmap: GaussianMap, keyframes: KeyframeDatabase, poses: dict[int, np.ndarray],
                   device: torch.device) -> None:
        """The ablation's "iterative optimisation": map refinement over random keyframes."""
        rng = np.random.default_rng(0)
        stored = keyframes.keyframes
        lambda_side = self.config.mapping.lambda_side
        for _ in range(self.config.loop.refine_iterations):
            frame = stored[int(rng.integers(len(stored)))]
            views = self._views(frame, device)
            self.mapper.optimise(gmap, [frame_target(views, poses[frame.index], lambda_side)], 1)

    def bundle_adjust(self, tracking_map: GaussianMap, keyframes: KeyframeDatabase, poses: dict[int, np.ndarray],
                      device: torch.device) -> dict[int, np.ndarray]:
        frames = [s for s in keyframes.all_frames() if s.index in poses]
        size = max(1, self.config.loop.bin_size)
        adjusted: dict[int, np.ndarray] = {}
        map_splats = _detached(tracking_map)
        for start in range(0, len(frames), size):
            for stored in frames[start:start + size]:
                views = {self.middle: self._views(stored, device)[self.middle]}
                tracked = self.ba_tracker.track(map_splats, views, poses[stored.index], None, self._splats(views),
                                                self.prior(stored.index))
                adjusted[stored.index] = tracked.T_world_rig
        return adjusted

    # --- helpers -----------------------------------------------------------------------------
    def _splats(self, views: dict[str, View]) -> Gaussians | None:
        return self.mapper.observation_splats(views) if self.config.tracking.target == "splatted" else None

    def _views(self, stored: StoredFrame, device: torch.device) -> dict[str, View]:
        max_depth = self.config.densify.max_depth
        return {name: view_of(self.rig.camera(name), image, device, max_depth)
                for name, image in stored.frame.images.items()}


def _moved(before: dict[int, np.ndarray], after: dict[int, np.ndarray], index: int) -> float:
    return float(np.linalg.norm(after[index][:3, 3] - before[index][:3, 3]))


def _detached(gmap: GaussianMap) -> Gaussians:
    with torch.no_grad():
        return Gaussians(*(t.detach() for t in gmap.activated()))
