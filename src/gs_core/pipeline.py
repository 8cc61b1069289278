"""The SLAM's three roles, each usable alone: what a process of the node suite runs.

    FrameTracker   rig frames in, rig poses out, against a map it is given (a replica)
    MapBuilder     tracked frames in: densify, keyframes and rand-list, mapping, pruning;
                   owns the Gaussian map and applies loop closures to it
    LoopServer     tracked frames and a map replica in: detection, loop edge, pose graph

RigSlam runs all three in one process on one map; the gs_tracker, gs_mapper and gs_loop
nodes each run one, with the map kept in step by map_sync deltas. The classes hold the
logic; whoever composes them only passes data along.
"""
from __future__ import annotations

import dataclasses
import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np
import torch

from .clock_offsets import ClockOffsetEstimator
from .config import SlamConfig, check
from .encoder_model import EncoderAgreement
from .exposure import ExposureEstimator
from .frames import RigFrameData
from .gaussian_map import GaussianMap
from .geometric_tracking import GeometricTracker, Prior, ReferenceSet, RigDepthFrame
from .keyframes import KeyframeDatabase
from .loop import LoopApplier, LoopCandidate, LoopClosureResult, LoopDetector, LoopProposer
from .loop.closure import NO_PARTNER, NOTHING_TO_CORRECT
from .mapping import Mapper, frame_target, observation_splats
from .odometry import carried_along
from .refinement import RefineBudget, RefineReport, Revisits
from .rig import Rig
from .tracking import PosePredictor, RigTracker, TrackingResult, rotation_vector, scaled_motion
from .tracking_health import LOST, HealthVerdict, TrackingHealth
from .views import View, frame_views

log = logging.getLogger("rigsplat.slam")
MIN_VALID_DEPTH_FRACTION = 0.01


class FrameRejected(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def reference_age_limit(config: SlamConfig) -> int:
    """How many frames back tracking may align (0: any): tau_t for `icp_references: novel`."""
    return config.loop.tau_t if config.tracking.icp_references == "novel" else 0


def mapping_cameras(rig: Rig, config: SlamConfig) -> list[str]:
    names = list(config.mapping.cameras or rig.camera_names)
    unknown = set(names) - set(rig.camera_names)
    if unknown:
        raise ValueError(f"mapping.cameras names unknown camera(s) {sorted(unknown)}")
    return names


def novel_set(gmap: GaussianMap, index: int, config: SlamConfig) -> torch.Tensor | None:
    """The Gaussians tracking and the anti-forgetting views render (None: all of them)."""
    if not config.loop.timestamps:
        return None
    return gmap.novel_mask(index, config.loop.tau_t)


def moved_frames(before: dict[int, np.ndarray], after: dict[int, np.ndarray], threshold_m: float) -> set[int]:
    """Frames a correction moved by more than `threshold_m` (or 1/10 of it in radians x 1 m)."""
    moved = set()
    for index, T in after.items():
        old = before.get(index)
        if old is None:
            continue
        delta = np.linalg.inv(old) @ T
        angle = np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1.0, 1.0))
        if np.linalg.norm(delta[:3, 3]) > threshold_m or angle > threshold_m:
            moved.add(index)
    return moved


@dataclass
class Tracked:
    index: int
    T_world_rig: np.ndarray
    views: dict[str, View]
    tracking: TrackingResult | None      # None for the first frame (its pose is given)
    health: HealthVerdict | None = None  # the geometric method's; None for the first frame
    from_encoder: bool = False           # lost: the pose is the encoder's, not an alignment's


@dataclass
class Anchor:
    """A tracked frame another is tracked from: its pose, encoder reading and stamp."""
    index: int
    T_world_rig: np.ndarray
    motor_angle: float
    timestamp: float


class FrameTracker:
    """Validates a frame and solves its rig pose against a map (the novel set of it)."""

    def __init__(self, rig: Rig, config: SlamConfig, device: torch.device):
        self.rig = rig
        self.config = check(config)
        self.device = device
        self.mapped = mapping_cameras(rig, config)
        c = config.tracking
        self.tracker = RigTracker(rig, c, config.backend)
        self.geometric = GeometricTracker(rig, c) if c.method == "geometric" else None
        # Each camera's clock against the middle camera's, from the depth of their overlap.
        self.clock_offsets = None if self.geometric is None else ClockOffsetEstimator(
            rig, c, GeometricTracker(rig, dataclasses.replace(c, icp_photometric_sigma=0.0)))
        # the geometric method's local reference
        self.references = ReferenceSet(c, reference_age_limit(config))
        self.encoder_agreement = EncoderAgreement(c)
        self.predictor = PosePredictor(rig, c, estimate_scale=self.geometric is not None and c.encoder_scale_estimate)
        self.health = TrackingHealth(c)
        self.exposure = ExposureEstimator(rig, config.exposure, config.backend, device, config.densify.max_depth)
        self.last_index: int | None = None
        self.started = False
        self._last_images: dict[str, np.ndarray] = {}     # the last live frame's depth, per camera
        self._last_angle = float("nan")

    def validate(self, frame: RigFrameData, check_order: bool = True) -> None:
        """check_order False: a frame older than the last tracked is fine (LiveTracker tracks it afterwards)."""
        missing = set(self.rig.camera_names) - set(frame.images)
        if missing:
            raise FrameRejected("missing_camera", f"frame {frame.index} lacks {sorted(missing)}")
        if check_order and self.last_index is not None and frame.index <= self.last_index:
            raise FrameRejected("out_of_order", f"frame {frame.index} after frame {self.last_index}")
        for name in self.rig.camera_names:
            image, cam = frame.images[name], self.rig.camera(name)
            if image.rgb.shape != (cam.height, cam.width, 3) or image.depth.shape != (cam.height, cam.width):
                raise FrameRejected("bad_size", f"camera {name} of frame {frame.index}")
            valid = np.isfinite(image.depth) & (image.depth > 0)
            if valid.mean() < MIN_VALID_DEPTH_FRACTION:
                raise FrameRejected("no_depth", f"camera {name} of frame {frame.index} has "
                                                f"{valid.mean():.1%} valid depth")

    def track(self, frame: RigFrameData, gmap: GaussianMap, T_world_rig0: np.ndarray | None = None) -> Tracked:
        """The frame's pose; validate() first. The first frame takes T_world_rig0 (or identity)."""
        if self.started:
            frame = self.exposure.estimate(frame, gmap, self.predictor.increment(frame.motor_angle, frame.timestamp))
        views = frame_views(self.rig, frame, self.device, self.config.densify.max_depth, list(self.rig.camera_names))
        tracking, health, from_encoder = None, None, False
        if not self.started:
            T = np.eye(4) if T_world_rig0 is None else np.asarray(T_world_rig0, dtype=np.float64)
            self.predictor.start(T, frame.motor_angle)
            self.started = True
            if self.geometric is not None:
                self.references.add(RigDepthFrame(frame.index, T, views, self.config.tracking))
        elif self.geometric is not None:
            tracking, health, T = self._track_geometric(frame, views)
            from_encoder = health.frame_state == LOST
        else:
            tracking = self._track_render(frame, views, gmap, self.predictor.predict(frame.motor_angle,
                                                                                     frame.timestamp))
            T = tracking.T_world_rig
        self.predictor.record(T, frame.motor_angle, frame.timestamp)
        self.last_index = frame.index
        self._remember_images(frame)
        return Tracked(frame.index, T, views, tracking, health, from_encoder)

    def _track_render(self, frame: RigFrameData, views: dict[str, View], gmap: GaussianMap,
                      T_init: np.ndarray) -> TrackingResult:
        """The paper's render-and-compare against the map's novel set."""
        c = self.config.tracking
        splats = observation_splats({n: views[n] for n in self.mapped}, self.config.densify, self.device) \
            if c.target == "splatted" else None
        T_prior = self.predictor.prior(frame.motor_angle) if c.use_motor_prior else None
        return self.tracker.track(gmap, views, T_init, novel_set(gmap, frame.index, self.config), splats, T_prior)

    def _track_geometric(self, frame: RigFrameData, views: dict[str, View]
                         ) -> tuple[TrackingResult | None, HealthVerdict, np.ndarray]:
        """(result, health, pose): a lost frame takes the encoder's pose (or, without an
        encoder reading, the last motion carried on) and is not kept as a reference."""
        c = self.config.tracking
        motor = c.use_motor_prior and np.isfinite(frame.motor_angle)
        T_init = self.predictor.increment(frame.motor_angle, frame.timestamp) if motor else \
            self.predictor.constant_velocity(frame.timestamp)
        # The encoder's word on this frame: its turn since the last frame (both readings
        # known), else its absolute pose; None without a reading.
        T_encoder = T_init if motor and self.predictor.has_increment(frame.motor_angle) else \
            self.predictor.prior(frame.motor_angle) if motor else None
        prior = None
        if motor and c.encoder_prior != "none":
            T_prior = T_init if c.encoder_prior == "increment" else self.predictor.prior(frame.motor_angle)
            prior = Prior(T_prior, *self.encoder_agreement.sigmas())
        current = RigDepthFrame(frame.index, T_init, views, c)
        try:
            result = self.geometric.track(current, self.references.select(T_init, frame.index), T_init, prior)
        except np.linalg.LinAlgError:          # a singular system: no pairs to speak of
            result = None
        offset = None
        if T_encoder is not None and result is not None:
            relative = np.linalg.inv(T_encoder) @ result.T_world_rig
            offset = np.concatenate([relative[:3, 3], rotation_vector(relative[:3, :3])])
        verdict = self.health.assess(result, offset, self._frozen_cameras(frame))
        if verdict.frame_state == LOST:
            return result, verdict, T_init if T_encoder is None else T_encoder
        if prior is not None:
            self.encoder_agreement.observe(prior.residual(result.T_world_rig))
        current.T_world_rig = result.T_world_rig
        self.references.add(current)
        self.clock_offsets.observe(current, frame.timestamp, frame.motor_angle)
        return result, verdict, result.T_world_rig

    def _frozen_cameras(self, frame: RigFrameData) -> list[str]:
        """Cameras whose depth is bit for bit the last frame's while the motor turned: a
        driver repeating its last image (a real sensor's noise never repeats)."""
        if not self._last_images or not np.isfinite(frame.motor_angle) or not np.isfinite(self._last_angle) \
                or abs(frame.motor_angle - self._last_angle) < 1e-4:
            return []
        return [name for name, image in frame.images.items()
                if name in self._last_images and np.array_equal(image.depth, self._last_images[name])]

    def _remember_images(self, frame: RigFrameData) -> None:
        self._last_images = {name: image.depth for name, image in frame.images.items()}
        self._last_angle = frame.motor_angle

    def track_afterwards(self, frame: RigFrameData, gmap: GaussianMap, anchor: Anchor,
                         later: Anchor | None = None) -> Tracked:
        """A frame skipped while live, tracked once there is time: from a tracked neighbour
        (`anchor`) moved by the encoder's turn (or, without readings, between the anchor and
        `later` by time), against the references kept since. Leaves the live state (the last
        pose, the encoder statistics, the health) as it was."""
        c = self.config.tracking
        T_anchor = np.asarray(anchor.T_world_rig, dtype=np.float64)
        motor = c.use_motor_prior and np.isfinite(frame.motor_angle) and np.isfinite(anchor.motor_angle)
        if motor:
            T_init = T_anchor @ self.predictor.encoder_step(anchor.motor_angle, frame.motor_angle)
        elif later is not None and later.timestamp != anchor.timestamp:
            fraction = (frame.timestamp - anchor.timestamp) / (later.timestamp - anchor.timestamp)
            T_init = T_anchor @ scaled_motion(np.linalg.inv(T_anchor) @ later.T_world_rig, fraction)
        else:
            T_init = T_anchor.copy()
        frame = self.exposure.estimate(frame, gmap, T_init)
        views = frame_views(self.rig, frame, self.device, self.config.densify.max_depth, list(self.rig.camera_names))
        if self.geometric is None:
            tracking = self._track_render(frame, views, gmap, T_init)
            return Tracked(frame.index, tracking.T_world_rig, views, tracking)
        prior = Prior(T_init, *self.encoder_agreement.sigmas()) if motor and c.encoder_prior != "none" else None
        current = RigDepthFrame(frame.index, T_init, views, c)
        try:
            result = self.geometric.track(current, self.references.select(T_init, frame.index), T_init, prior)
        except np.linalg.LinAlgError:
            return Tracked(frame.index, T_init, views, None, None, True)
        current.T_world_rig = result.T_world_rig
        self.references.add(current, as_last=False)
        return Tracked(frame.index, result.T_world_rig, views, result)

    def relocalise(self, T_world_rig: np.ndarray, motor_angle: float) -> None:
        """Continue from T_world_rig, however far from the last pose (a pose set by hand).
        Unlike a loop closure's small correction, the encoder's anchor (where the mount
        stands) moves too: its prior, and the encoder-scale estimate that measures tracked
        turns against it, would otherwise pull the next frames back to the old pose."""
        last = self.predictor.last_pose
        if last is not None and self.predictor.T_world_base is not None:
            correction = np.asarray(T_world_rig, dtype=np.float64) @ np.linalg.inv(last)
            self.predictor.T_world_base = correction @ self.predictor.T_world_base
        self.rebase(T_world_rig, motor_angle)

    def rebase(self, T_world_rig: np.ndarray, motor_angle: float) -> None:
        last = self.predictor.last_pose
        if last is not None:
            self.references.move(np.asarray(T_world_rig, dtype=np.float64) @ np.linalg.inv(last))
        self.predictor.rebase(T_world_rig, motor_angle)


class MapBuilder:
    """Owns the map (optimised) and the tracking map (as densified), the keyframe database and
    every frame's pose; maps each tracked frame and applies loop closures."""

    def __init__(self, rig: Rig, config: SlamConfig, device: torch.device):
        self.rig = rig
        self.config = check(config)
        self.device = device
        self.map = GaussianMap(device)
        self.tracking_map = GaussianMap(device)      # see TrackingConfig.map
        self.mapped = mapping_cameras(rig, config)
        self.mapper = Mapper(rig, config.mapping, config.densify, config.backend)
        self.mapper.bind(self.map)
        self.keyframes = KeyframeDatabase(rig, config.keyframes)
        self.exposure = ExposureEstimator(rig, config.exposure, config.backend, device, config.densify.max_depth)
        self.revisits = Revisits(rig, config, self.keyframes, device, self.mapped)
        self.encoder = PosePredictor(rig, config.tracking)      # only for the encoder poses (BA prior)
        self.station_encoders: list[tuple[int, PosePredictor]] = []     # (first frame, its encoder) of stations 2..
        self.stations: list[dict] = []         # each later station's registration (Registration.summary())
        self.loop_applier = LoopApplier(rig, config, self.keyframes.middle, self.encoder_pose)
        self.poses: dict[int, np.ndarray] = {}
        self.timestamps: dict[int, float] = {}
        self.motor_angles: dict[int, float] = {}

    @property
    def map_for_tracking(self) -> GaussianMap:
        """The map tracking renders (and a tracker's replica copies)."""
        mode = self.config.tracking.map
        if mode not in ("fresh", "optimised"):
            raise ValueError(f"tracking.map must be fresh or optimised, got {mode!r}")
        return self.tracking_map if mode == "fresh" else self.map

    def add(self, frame: RigFrameData, T: np.ndarray,
            views: dict[str, View] | None = None) -> tuple[int, str | None, list[float]]:
        """Densify, store, map and prune for one tracked frame: (added, kind, mapping losses)."""
        if not self.poses:
            self.encoder.start(T, frame.motor_angle)
        if self.exposure.enabled and len(self.map):
            # At the tracked pose, against the whole map: the tracker's fit was at its prediction.
            last = self.keyframes.keyframes[-1] if self.keyframes.keyframes else None
            frame = self.exposure.estimate(frame, self.map, T, None if last is None else (last.frame, last.T_world_rig))
            views = None
        if views is None:
            views = frame_views(self.rig, frame, self.device, self.config.densify.max_depth, self.mapped)
        mapped = {name: views[name] for name in self.mapped}
        before = len(self.map)
        added = self.mapper.densify(self.map, mapped, T, frame.index, frame.timestamp)
        if self.config.tracking.map == "fresh" and added:
            with torch.no_grad():
                fresh = slice(before, len(self.map))
                self.tracking_map.append(self.map.means[fresh], self.map.log_scales[fresh], self.map.colors[fresh],
                                         self.map.opacity_logits[fresh], self.map.anchor_frame[fresh],
                                         self.map.anchor_time[fresh], ids=self.map.ids[fresh])
        kind = self.keyframes.add(frame, T)
        losses = self._map(frame, mapped, T, kind)
        self.poses[frame.index] = T
        self.timestamps[frame.index] = frame.timestamp
        self.motor_angles[frame.index] = frame.motor_angle
        if self.config.mapping.refine_per_frame:
            self.refine(RefineBudget(iterations=self.config.mapping.refine_per_frame))
        if frame.index % self.config.mapping.prune_every == 0:
            self.mapper.prune(self.map)
        return added, kind, losses

    def apply_loop(self, proposal: LoopClosureResult) -> LoopClosureResult:
        """Gaussian updating, bundle adjustment, last pose graph; then every pose follows."""
        before = dict(self.poses)
        result = self.loop_applier.apply(proposal, before, self.tracking_map, self.map, self.keyframes)
        self.poses.update(result.poses)
        self.keyframes.update_poses(result.poses)
        c = self.config.loop
        if c.refine_iterations > 0:
            only = None if c.refine_views == "all" else moved_frames(before, result.poses, c.refine_moved_m)
            refined = self.refine(RefineBudget(iterations=c.refine_iterations), only)
            result.seconds["refine_map"] = refined.seconds
        return result

    def start_station(self, index: int, T: np.ndarray, motor_angle: float) -> None:
        """Frames from `index` on were turned at another station: their encoder poses are
        about that station's axis, not the first one's."""
        encoder = PosePredictor(self.rig, self.config.tracking)
        encoder.start(T, motor_angle)
        self.station_encoders.append((index, encoder))
        self.loop_applier.station_starts.add(index)

    def encoder_pose(self, index: int) -> np.ndarray | None:
        if not self.config.tracking.use_motor_prior:
            return None
        encoder = next((enc for first, enc in reversed(self.station_encoders) if index >= first), self.encoder)
        return encoder.prior(self.motor_angles.get(index, float("nan")))

    # --- mapping -----------------------------------------------------------------------------
    def _map(self, frame: RigFrameData, views: dict[str, View], T: np.ndarray, kind: str | None) -> list[float]:
        c = self.config.mapping
        iterations = c.iterations_keyframe if kind == "keyframe" else c.iterations
        if iterations <= 0:
            return []
        targets = [frame_target(views, T, c.lambda_side)]
        points = self.keyframes.sample_points(frame, T)
        overlapping = self.keyframes.choose(points, frame.index, c.overlap_threshold, True, "keyframe")
        if overlapping is not None:
            self.keyframes.mark_mapped(overlapping, frame.index)
            targets.append(self.revisits.stored_target(overlapping))
        targets += self.revisits.forgetting_targets(self.map, points, frame.index,
                                                    novel_set(self.map, frame.index, self.config))
        return self.mapper.optimise(self.map, targets, iterations)

    def refine(self, budget: RefineBudget, only: set[int] | None = None, progress=None,
               between_steps=None) -> RefineReport:
        """Map refinement over the stored frames (all, or `only`), stalest first, within
        `budget` (Revisits.refine: progress, between_steps)."""
        at = max(self.poses) if self.poses else 0
        return self.revisits.refine(self.mapper, self.map, budget, at, only, progress, between_steps=between_steps)


class LoopServer:
    """Watches tracked frames for loops against a map (a replica) and proposes closures."""

    def __init__(self, rig: Rig, config: SlamConfig):
        self.config = config
        self.detector = LoopDetector(config.loop, config.backend)
        self.proposer = LoopProposer(rig, config)
        self.poses: dict[int, np.ndarray] = {}
        self.proposals: list[LoopClosureResult] = []
        self.refused: Counter[str] = Counter()
        # The frames geometric loop edges align to: one every few degrees, with their views.
        self.edge_references = ReferenceSet(config.tracking, spacing_deg=config.loop.edge_reference_spacing_deg)

    def observe(self, index: int, views: dict[str, View], T: np.ndarray, motor_angle: float,
                gmap: GaussianMap) -> LoopClosureResult | None:
        """Record the frame's pose; a proposal when a run of candidates is complete."""
        candidate = self._evaluate(index, views, T, motor_angle, gmap, as_last=True)
        chosen = self.detector.offer(candidate, index)
        return self._propose(chosen, gmap) if chosen is not None else None

    def observe_afterwards(self, index: int, views: dict[str, View], T: np.ndarray, motor_angle: float,
                           gmap: GaussianMap) -> None:
        """A frame tracked after later ones (a live tracker's skipped frame, caught up): its
        pose joins the graph and its candidate, if any, is held until a live run of candidates
        ends or finish(). Without this a loop is found only if a frame that the tracker
        happened to take live sees it."""
        self.detector.hold(self._evaluate(index, views, T, motor_angle, gmap, as_last=False))

    def _evaluate(self, index: int, views: dict[str, View], T: np.ndarray, motor_angle: float,
                  gmap: GaussianMap, as_last: bool) -> LoopCandidate | None:
        self.poses[index] = T
        if not self.config.loop.enabled:
            return None
        if self.config.loop.edge_method == "geometric":
            self.edge_references.add(RigDepthFrame(index, T, views, self.config.tracking), as_last=as_last)
        return self.detector.evaluate(gmap, views, T, index, motor_angle)

    def finish(self, gmap: GaussianMap) -> LoopClosureResult | None:
        if not self.config.loop.enabled or not self.poses:
            return None
        chosen = self.detector.flush(max(self.poses))
        return self._propose(chosen, gmap) if chosen is not None else None

    def applied(self, result: LoopClosureResult) -> None:
        """The mapper closed the loop: take its poses (and its edge, if another process's).
        Frames it has not mapped yet move as their mapped neighbours did, so that the next
        pose graph's odometry edges hold no step between corrected and uncorrected poses."""
        self.poses.update(carried_along(self.poses, result.poses,
                                        {i: T for i, T in self.poses.items() if i not in result.poses}))
        self.poses.update(result.poses)
        if result.loop_edge is not None:
            self.proposer.edges.append(result.loop_edge)

    def _propose(self, candidate: LoopCandidate, gmap: GaussianMap) -> LoopClosureResult:
        result = self.proposer.propose(candidate, self.poses, gmap, self.edge_references)
        for runner_up in self.detector.ranked[1:]:
            if result.reason != NO_PARTNER:
                break
            # The best by SSIM may be too far from every old frame to align to; a later
            # candidate of the same run may not be.
            result = self.proposer.propose(runner_up, self.poses, gmap, self.edge_references)
        if result.reason == NO_PARTNER:
            # Detected before the rig is back within reach of an old frame: keep looking.
            self.detector.last_closed = None
        self.proposals.append(result)
        if not result.accepted:
            self.refused[result.reason] += 1
            expected = result.reason in (NOTHING_TO_CORRECT, NO_PARTNER)
            log.log(logging.INFO if expected else logging.WARNING, "loop at frame %d not closed: %s",
                    candidate.frame_index, result.reason)
        return result
