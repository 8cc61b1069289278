"""Closing a detected loop (the paper's Pose Graph Optimization, Gaussian Updating and
Bundle Adjusting), as one sequence of steps over explicit inputs:

1. loop edge: align the candidate frame's three cameras to the stored frame F_i nearest its
   pose among those tau_t frames older (point-to-plane, as geometric tracking), or, the
   paper's way (`edge_method: render`), track it against the history Gaussians only with F_i
   the dominant anchor; T_ij = T_i^-1 T_j. An edge that agrees with the odometry within
   `min_correction_*` has nothing to correct and is not closed;
2. pose graph over every frame (odometry + loop edges), see pose_graph.py;
3. Gaussian updating: every Gaussian moves with its anchor frame, mu* = T_opt T_origin^-1 mu
   (the map's owner then refines the map over the frames that moved, `refine_iterations`);
4. bundle adjustment: keyframes and rand-list frames (not the first frame, whose pose is
   given), mixed and split into bins of `bin_size` frames adjacent in time; each bin is one
   optimisation, coarse to fine, of all its poses over the summed middle-camera tracking
   loss (the paper's L_local) plus the pose graph's relative poses between the bin's
   neighbours (`bundle_odometry_weight`; 0 is the paper's bare sum, which separates per
   frame under a fixed map and makes `bin_size` meaningless);
5. a last pose graph, started from the adjusted poses and holding them with priors of
   `bundle_sigma_*`, moves every other frame.

The core owns no ROS: the loop server's LoopProposer proposes (steps 1-2), the map owner's
LoopApplier applies (steps 3-5); RigSlam holds both.
"""
from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ..config import SlamConfig, check
from ..gaussian_map import GaussianMap
from ..geometry import invert
from ..geometric_tracking import GeometricTracker, ReferenceSet, RigDepthFrame
from ..keyframes import KeyframeDatabase, StoredFrame
from ..mapping import observation_splats
from ..raster import Gaussians, render, se3_exp
from ..rig import Rig
from ..stations import align_to_frames
from ..tracking import RigTracker, tracking_loss
from ..views import View, downsample, frame_views
from .detection import LoopCandidate
from .pose_graph import Edge, PoseGraph, PoseGraphResult, odometry_edges

log = logging.getLogger("rigsplat.loop")
NOTHING_TO_CORRECT = "loop edge agrees with the odometry: nothing to correct"
NO_PARTNER = "no earlier frame to measure the loop edge against (none stored within reach, or no pose)"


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


class _LoopStage:
    """What both halves of a closure hold: the rig, the settings, the pose graph and the loop
    edges accepted so far (each process keeps its own list: the applier adds an edge as it
    applies it, the proposer as it hears it was applied)."""

    def __init__(self, rig: Rig, config: SlamConfig):
        self.rig = rig
        self.config = check(config)
        c = config.loop
        stations = config.stations
        self.graph = PoseGraph((c.odometry_sigma_rotation, c.odometry_sigma_translation),
                               (c.loop_sigma_rotation, c.loop_sigma_translation), c.huber_scale, c.reject_sigma,
                               (np.radians(stations.sigma_rotation_deg), stations.sigma_translation_m))
        self.edges: list[Edge] = []
        self.station_starts: set[int] = set()      # first frames of a survey's later stations

    def earlier_stations(self, poses: dict[int, np.ndarray], frame: int) -> dict[int, np.ndarray]:
        """The poses of the stations before the one `frame` belongs to: a closure moves the
        station it is in, never those before it. Each was closed on its own turn already,
        and a loop edge across stations, measured over a metre or more, is the least sure
        edge of the graph: let it bend the first station and the whole survey pays."""
        start = self.station_start(frame)
        return {} if start is None else {i: T for i, T in poses.items() if i < start}

    def station_start(self, frame: int) -> int | None:
        """The first frame of the later station `frame` belongs to (None: the first station)."""
        return max((s for s in self.station_starts if s <= frame), default=None)

    def _splats(self, views: dict[str, View], device: torch.device) -> Gaussians | None:
        if self.config.tracking.target != "splatted":
            return None
        return observation_splats(views, self.config.densify, device)


class LoopProposer(_LoopStage):
    """The loop server's half: the loop edge and the first pose graph; it changes nothing."""

    def __init__(self, rig: Rig, config: SlamConfig):
        super().__init__(rig, config)
        edge_config = copy.deepcopy(config.tracking)
        edge_config.prior_weight = 0.0          # the loop edge measures the map, not the encoder
        self.edge_tracker = RigTracker(rig, edge_config, config.backend)
        self.edge_aligner = GeometricTracker(rig, config.tracking)

    def propose(self, candidate: LoopCandidate, poses: dict[int, np.ndarray], tracking_map: GaussianMap,
                references: ReferenceSet | None = None) -> LoopClosureResult:
        """The loop server's half: the loop edge and the pose graph. `accepted` with the
        optimised poses, or refused with a reason; nothing is changed. `references`: the
        stored frames a geometric loop edge aligns to."""
        seconds: dict[str, float] = {}
        result = LoopClosureResult(candidate.frame_index, candidate.partner, False, seconds=seconds)
        clock = time.perf_counter()
        edge = self.loop_edge(candidate, poses, tracking_map, references)
        seconds["relative_pose"] = time.perf_counter() - clock
        if edge is None:
            result.reason = NO_PARTNER
            return result
        result.partner = edge.i
        result.loop_edge = edge
        translation, rotation = _disagreement(edge, poses)
        c = self.config.loop
        if translation < c.min_correction_sigmas * c.loop_sigma_translation and \
                rotation < c.min_correction_sigmas * c.loop_sigma_rotation:
            result.reason = NOTHING_TO_CORRECT
            log.info("loop %d-%d agrees with the odometry (%.2f mm, %.4f deg): not closed", edge.i, edge.j,
                     1000 * translation, np.degrees(rotation))
            return result
        log.info("loop %d-%d: the edge is %.2f mm, %.4f deg from the odometry", edge.i, edge.j,
                 1000 * translation, np.degrees(rotation))
        clock = time.perf_counter()
        first = self.graph.optimise(poses, odometry_edges(poses, self.station_starts) + self.edges + [edge],
                                    fixed=self.earlier_stations(poses, edge.j))
        seconds["pose_graph"] = time.perf_counter() - clock
        result.graph.append(first)
        if edge in first.rejected:
            result.reason = "loop edge contradicts the odometry (rejected by the pose graph)"
            return result
        result.accepted = True
        result.poses = first.poses
        result.correction_m = _moved(poses, first.poses, candidate.frame_index)
        return result

    def loop_edge(self, candidate: LoopCandidate, poses: dict[int, np.ndarray], tracking_map: GaussianMap,
                  references: ReferenceSet | None = None) -> Edge | None:
        """The measured relative pose F_i -> F_j, or None without an F_i to measure against."""
        c, j = self.config.loop, candidate.frame_index
        if c.edge_method == "geometric":
            partner = references.nearest_older(poses, j, c.tau_t) if references is not None else None
            if partner is None or not set(partner.views) >= set(self.edge_aligner.camera_names):
                return None
            start = self.station_start(j)
            if start is not None and partner.index < start:
                # Across stations, as a station is registered: to the earlier stations' images
                # that see the same surfaces (the partner, nearest in rotation, looks elsewhere
                # from a metre away; measured on room3, such edges moved a station registered
                # to 0.01 cm by 0.1-0.5 cm a loop).
                earlier = [(poses[k.index], k.views) for k in references.keyframes
                           if k.index < start and k.index in poses]
                T_j = align_to_frames(poses[j], candidate.views, earlier, self.config.stations, self.config.tracking)
            else:
                current = RigDepthFrame(j, poses[j], candidate.views, self.config.tracking)
                T_j = self.edge_aligner.track(current, [partner], poses[j]).T_world_rig
            return Edge(partner.index, j, invert(poses[partner.index]) @ T_j, "loop")
        if candidate.partner not in poses:
            return None
        history = tracking_map.history_mask(j, c.tau_t)
        splats = self._splats(candidate.views, tracking_map.device)
        tracked = self.edge_tracker.track(tracking_map, candidate.views, poses[j], history, splats)
        return Edge(candidate.partner, j, invert(poses[candidate.partner]) @ tracked.T_world_rig, "loop")


class LoopApplier(_LoopStage):
    """The map owner's half: Gaussian updating, bundle adjustment and the last pose graph."""

    def __init__(self, rig: Rig, config: SlamConfig, middle: str, prior: Callable[[int], np.ndarray | None]):
        """prior(frame index) gives that frame's encoder pose (the bundle adjustment's prior,
        with `loop.bundle_prior: encoder`)."""
        super().__init__(rig, config)
        self.middle = middle
        self.prior = prior
        ba_config = copy.deepcopy(config.tracking)
        ba_config.cameras = [middle]
        ba_config.iterations = list(config.loop.bundle_iterations)
        ba_config.scales = list(config.loop.bundle_scales)
        self.ba_tracker = RigTracker(rig, ba_config, config.backend)

    def apply(self, proposal: LoopClosureResult, poses: dict[int, np.ndarray], tracking_map: GaussianMap,
              gmap: GaussianMap, keyframes: KeyframeDatabase) -> LoopClosureResult:
        """The mapper's half, on an accepted proposal: Gaussian updating, bundle adjustment and
        the last pose graph. `poses` are the poses before the loop."""
        device = gmap.device
        c = self.config.loop
        result = proposal
        seconds = result.seconds
        new_poses = {i: result.poses.get(i, T) for i, T in poses.items()}
        self.edges.append(result.loop_edge)
        clock = time.perf_counter()
        if c.gaussian_update:
            result.gaussians_moved = self.update_gaussians([gmap, tracking_map], poses, new_poses)
        seconds["gaussian_update"] = time.perf_counter() - clock
        if c.bundle_adjustment:
            clock = time.perf_counter()
            adjusted = self.bundle_adjust(tracking_map, keyframes, new_poses, device, seconds)
            seconds["bundle_adjustment"] = time.perf_counter() - clock
            clock = time.perf_counter()
            # Started where BA left its frames: started from the pre-BA poses, priors of
            # 1e-6 against BA's millimetre moves made an initial error of 3e8-3e9, and the
            # loop edges were then dropped as contradicting the odometry.
            second = self.graph.optimise({**new_poses, **adjusted},
                                         odometry_edges(poses, self.station_starts) + self.edges,
                                         fixed={**self.earlier_stations(new_poses, proposal.frame), **adjusted},
                                         fixed_sigmas=(c.bundle_sigma_rotation, c.bundle_sigma_translation))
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

    @staticmethod
    def update_gaussians(maps: list[GaussianMap], old: dict[int, np.ndarray], new: dict[int, np.ndarray]) -> int:
        """Every map's Gaussians follow their anchor frames; how many moved in the largest map."""
        return max((gmap.correct_anchor_frames(old, new) for gmap in maps), default=0)

    def bundle_adjust(self, tracking_map: GaussianMap, keyframes: KeyframeDatabase, poses: dict[int, np.ndarray],
                      device: torch.device, seconds: dict[str, float] | None = None) -> dict[int, np.ndarray]:
        """The stored frames' poses refined against the (corrected) map, bin by bin. The first
        frame is left out: its pose was given (the gauge), and BA had moved it by 5 mm."""
        first = min(poses)
        frames = [s for s in keyframes.all_frames() if s.index in poses and s.index != first]
        size = max(1, self.config.loop.bin_size)
        adjusted: dict[int, np.ndarray] = {}
        map_splats = _detached(tracking_map)
        clock = time.perf_counter()
        views = {s.index: self._views(s, device, [self.middle])[self.middle] for s in frames}
        if seconds is not None:
            seconds["bundle_views"] = time.perf_counter() - clock
        for start in range(0, len(frames), size):
            members = [s.index for s in frames[start:start + size]]
            adjusted.update(self._adjust_bin(map_splats, members, views, poses, seconds))
        return adjusted

    def _adjust_bin(self, map_splats: Gaussians, members: list[int], views: dict[int, View],
                    poses: dict[int, np.ndarray], seconds: dict[str, float] | None) -> dict[int, np.ndarray]:
        """One bin: every member's pose in one Adam over the summed loss, coarse to fine."""
        c, tc = self.config.loop, self.ba_tracker.config
        T = [np.asarray(poses[i], dtype=np.float64).copy() for i in members]
        priors = [self.prior(i) if c.bundle_prior == "encoder" else poses[i] if c.bundle_prior == "pose_graph"
                  else None for i in members]
        # The pose graph's relative poses between neighbours in the bin, and how far the
        # odometry chain between them can have drifted.
        measured = [invert(poses[a]) @ poses[b] for a, b in zip(members, members[1:])]
        links = [sum(1 for k in poses if a < k <= b) for a, b in zip(members, members[1:])]
        splats = {i: self._splats({self.middle: views[i]}, map_splats.means.device) for i in members}
        # Each frame renders only the Gaussians around its view: the cost of a render at these
        # sizes is mostly per Gaussian, and one camera sees a fraction of a turn's map.
        seen = {i: _around_view(map_splats, views[i].camera, T[k]) for k, i in enumerate(members)}
        for level, (scale, iterations) in enumerate(zip(tc.scales, tc.iterations)):
            clock = time.perf_counter()
            factor = max(1, int(round(1.0 / scale)))
            targets = []
            for i in members:
                target = downsample(views[i], factor)
                if tc.target == "splatted" and splats[i] is not None:
                    target = self.ba_tracker._splatted_targets(splats[i], [target])[0]
                targets.append(target)
            T = self._optimise_bin([seen[i] for i in members], targets, T, priors, measured, links, iterations,
                                   tc.lr_decay_per_level ** level)
            if seconds is not None:
                key = f"bundle_level_{scale:g}"
                seconds[key] = seconds.get(key, 0.0) + time.perf_counter() - clock
        return dict(zip(members, T))

    def _optimise_bin(self, map_splats: list[Gaussians], targets: list[View], T: list[np.ndarray],
                      priors: list[np.ndarray | None], measured: list[np.ndarray], links: list[int],
                      iterations: int, step: float) -> list[np.ndarray]:
        c, tc = self.config.loop, self.ba_tracker.config
        n = len(T)
        rho = torch.zeros(n, 3, dtype=torch.float64, requires_grad=True)
        phi = torch.zeros(n, 3, dtype=torch.float64, requires_grad=True)
        optimiser = torch.optim.Adam([{"params": [rho], "lr": tc.lr_translation * step},
                                      {"params": [phi], "lr": tc.lr_rotation * step}])
        inverse_measured = [torch.as_tensor(invert(m)) for m in measured]
        current = [torch.as_tensor(invert(a) @ b) for a, b in zip(T, T[1:])]
        inverse_priors = [None if p is None or tc.prior_weight <= 0 else torch.as_tensor(invert(p) @ t)
                          for p, t in zip(priors, T)]
        odometry_sigma = _sigma_vector(c.odometry_sigma_translation, c.odometry_sigma_rotation)
        prior_sigma = _sigma_vector(tc.prior_sigma_translation, tc.prior_sigma_rotation)
        best_loss, best = float("inf"), torch.zeros(n, 6, dtype=torch.float64)
        for _ in range(iterations):
            delta = torch.cat([rho, phi], dim=1)
            loss = delta.sum() * 0.0
            seen = 0
            for k in range(n):
                outputs = render(map_splats[k], [targets[k].camera], T[k], pose_delta=delta[k],
                                 backend=self.config.backend)
                frame_loss, pixels = tracking_loss(outputs, [targets[k]], tc)
                if pixels:
                    loss = loss + frame_loss
                    seen += 1
                if inverse_priors[k] is not None:       # weighted as tracking weights its encoder prior
                    residual = _residual(inverse_priors[k] @ se3_exp(delta[k]))
                    loss = loss + tc.prior_weight * (residual / prior_sigma).square().sum()
            if seen == 0:
                break
            if c.bundle_odometry_weight > 0:
                for k, (M_inv, A, count) in enumerate(zip(inverse_measured, current, links)):
                    residual = _residual(M_inv @ se3_exp(-delta[k]) @ A @ se3_exp(delta[k + 1]))
                    loss = loss + c.bundle_odometry_weight * (residual / odometry_sigma).square().sum() / count
            value = float(loss.detach())
            if value < best_loss:
                best_loss, best = value, delta.detach().clone()
            optimiser.zero_grad()
            loss.backward()
            before = delta.detach().clone()
            optimiser.step()
            moved = torch.cat([rho, phi], dim=1).detach() - before
            if bool((moved[:, :3].norm(dim=1) < tc.converged_translation).all()
                    and (moved[:, 3:].norm(dim=1) < tc.converged_rotation).all()):
                break
        with torch.no_grad():
            return [T[k] @ se3_exp(best[k]).numpy() for k in range(n)]

    def _views(self, stored: StoredFrame, device: torch.device, names: list[str] | None = None) -> dict[str, View]:
        return frame_views(self.rig, stored.frame, device, self.config.densify.max_depth, names)


def _disagreement(edge: Edge, poses: dict[int, np.ndarray]) -> tuple[float, float]:
    """(m, rad) between the loop edge and the relative pose the current poses give."""
    E = invert(invert(poses[edge.i]) @ poses[edge.j]) @ edge.T_ij
    angle = np.arccos(np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
    return float(np.linalg.norm(E[:3, 3])), float(angle)


def _moved(before: dict[int, np.ndarray], after: dict[int, np.ndarray], index: int) -> float:
    return float(np.linalg.norm(after[index][:3, 3] - before[index][:3, 3]))


def _sigma_vector(translation: float, rotation: float) -> torch.Tensor:
    return torch.tensor([translation] * 3 + [rotation] * 3, dtype=torch.float64)


def _residual(E: torch.Tensor) -> torch.Tensor:
    """(translation, rotation vector) of a near-identity 4x4 transform, to first order."""
    R = E[:3, :3]
    return torch.cat([E[:3, 3], 0.5 * torch.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])])


def _around_view(splats: Gaussians, camera, T_world_rig: np.ndarray, margin: float = 0.25,
                 near: float = 0.01) -> Gaussians:
    """The Gaussians whose means project within `margin` (a fraction of the image) of the
    camera's image at this pose: BA moves poses by millimetres, so the rest stay outside."""
    with torch.no_grad():
        T_cam_world = torch.as_tensor(invert(T_world_rig @ camera.T_base_cam), dtype=splats.means.dtype,
                                      device=splats.means.device)
        local = splats.means @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        z = local[:, 2]
        safe_z = z.clamp(min=near)
        u = camera.fx * local[:, 0] / safe_z + camera.cx
        v = camera.fy * local[:, 1] / safe_z + camera.cy
        keep = (z > near) & (u > -margin * camera.width) & (u < (1 + margin) * camera.width) & \
            (v > -margin * camera.height) & (v < (1 + margin) * camera.height)
        index = keep.nonzero().squeeze(1)
        return Gaussians(*(t.index_select(0, index) for t in splats))


def _detached(gmap: GaussianMap) -> Gaussians:
    with torch.no_grad():
        return Gaussians(*(t.detach() for t in gmap.activated()))
