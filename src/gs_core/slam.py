"""The SLAM pipeline for one rig frame at a time: track, densify, map, keep keyframes.

`rigsplat run` drives it offline; the ROS nodes wrap the same pieces. Frames that cannot
be used (a missing camera, no valid depth, non-finite values) are skipped with a counted
reason, and the run goes on.
"""
from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import torch

from .config import SlamConfig
from .frames import RigFrameData
from .gaussian_map import GaussianMap
from .keyframes import KeyframeDatabase
from .loop import LoopCandidate, LoopCloser, LoopClosureResult, LoopDetector
from .mapping import Mapper, MappingTarget, camera_weight, frame_target
from .rig import Rig
from .tracking import PosePredictor, RigTracker, TrackingResult
from .views import View, view_of

log = logging.getLogger("rigsplat.slam")
MIN_VALID_DEPTH_FRACTION = 0.01


class FrameRejected(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass
class FrameResult:
    index: int
    timestamp: float
    T_world_rig: np.ndarray
    tracking: TrackingResult | None
    added: int
    kind: str | None
    mapping_losses: list[float] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    loop: LoopClosureResult | None = None


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class RigSlam:
    def __init__(self, rig: Rig, config: SlamConfig | None = None):
        self.rig = rig
        self.config = config or SlamConfig()
        if self.config.threads > 0:
            torch.set_num_threads(self.config.threads)
        self.device = pick_device(self.config.device)
        self.map = GaussianMap(self.device)
        self.tracking_map = GaussianMap(self.device)     # see TrackingConfig.map
        self.mapping_cameras = list(self.config.mapping.cameras or rig.camera_names)
        unknown = set(self.mapping_cameras) - set(rig.camera_names)
        if unknown:
            raise ValueError(f"mapping.cameras names unknown camera(s) {sorted(unknown)}")
        self.tracker = RigTracker(rig, self.config.tracking, self.config.backend)
        self.mapper = Mapper(rig, self.config.mapping, self.config.densify, self.config.backend)
        self.mapper.bind(self.map)
        self.predictor = PosePredictor(rig, self.config.tracking)
        self.keyframes = KeyframeDatabase(rig, self.config.keyframes)
        self.poses: dict[int, np.ndarray] = {}
        self.timestamps: dict[int, float] = {}
        self.motor_angles: dict[int, float] = {}
        self.loop_detector = LoopDetector(self.config.loop, self.config.backend)
        self.loop_closer = LoopCloser(rig, self.config, self.mapper, self.keyframes.middle, self._prior_of)
        self.loops: list[LoopClosureResult] = []
        self.skipped: Counter[str] = Counter()
        self._last_index: int | None = None

    # --- input checks --------------------------------------------------------------------------
    def validate(self, frame: RigFrameData) -> None:
        missing = set(self.rig.camera_names) - set(frame.images)
        if missing:
            raise FrameRejected("missing_camera", f"frame {frame.index} lacks {sorted(missing)}")
        if self._last_index is not None and frame.index <= self._last_index:
            raise FrameRejected("out_of_order", f"frame {frame.index} after frame {self._last_index}")
        for name in self.rig.camera_names:
            image, cam = frame.images[name], self.rig.camera(name)
            if image.rgb.shape != (cam.height, cam.width, 3) or image.depth.shape != (cam.height, cam.width):
                raise FrameRejected("bad_size", f"camera {name} of frame {frame.index}")
            valid = np.isfinite(image.depth) & (image.depth > 0)
            if valid.mean() < MIN_VALID_DEPTH_FRACTION:
                raise FrameRejected("no_depth", f"camera {name} of frame {frame.index} has "
                                                f"{valid.mean():.1%} valid depth")

    def views(self, frame: RigFrameData) -> dict[str, View]:
        max_depth = self.config.densify.max_depth
        return {name: view_of(self.rig.camera(name), frame.images[name], self.device, max_depth)
                for name in self.rig.camera_names}

    # --- one frame -----------------------------------------------------------------------------
    def process(self, frame: RigFrameData, T_world_rig0: np.ndarray | None = None) -> FrameResult | None:
        """Track and map one frame. Returns None (and counts why) if the frame is unusable."""
        try:
            self.validate(frame)
        except FrameRejected as exc:
            self.skipped[exc.reason] += 1
            log.warning("skipping frame %s: %s", frame.index, exc)
            return None
        seconds: dict[str, float] = {}
        clock = time.perf_counter()
        views = self.views(frame)
        mapped = {name: views[name] for name in self.mapping_cameras}
        tracking = None
        if not self.poses:
            T = np.eye(4) if T_world_rig0 is None else np.asarray(T_world_rig0, dtype=np.float64)
            self.predictor.start(T, frame.motor_angle)
        else:
            T_init = self.predictor.predict(frame.motor_angle)
            rendered = self._tracked_map()
            mask = self._novel(rendered, frame.index)
            splats = self.mapper.observation_splats(mapped) if self.config.tracking.target == "splatted" else None
            T_prior = self.predictor.prior(frame.motor_angle) if self.config.tracking.use_motor_prior else None
            tracking = self.tracker.track(rendered, views, T_init, mask, splats, T_prior)
            T = tracking.T_world_rig
        self.predictor.record(T, frame.motor_angle)
        seconds["tracking"] = time.perf_counter() - clock
        clock = time.perf_counter()
        before = len(self.map)
        added = self.mapper.densify(self.map, mapped, T, frame.index, frame.timestamp)
        if self.config.tracking.map == "fresh" and added:
            with torch.no_grad():
                fresh = slice(before, len(self.map))
                self.tracking_map.append(self.map.means[fresh], self.map.log_scales[fresh], self.map.colors[fresh],
                                         self.map.opacity_logits[fresh], self.map.anchor_frame[fresh],
                                         self.map.anchor_time[fresh], ids=self.map.ids[fresh])
        seconds["densify"] = time.perf_counter() - clock
        clock = time.perf_counter()
        kind = self.keyframes.add(frame, T)
        losses = self._map(frame, mapped, T, kind)
        if frame.index % self.config.mapping.prune_every == 0:
            self.mapper.prune(self.map)
        seconds["mapping"] = time.perf_counter() - clock
        self.poses[frame.index] = T
        self.timestamps[frame.index] = frame.timestamp
        self.motor_angles[frame.index] = frame.motor_angle
        self._last_index = frame.index
        loop = None
        if self.config.loop.enabled:
            clock = time.perf_counter()
            candidate = self.loop_detector.evaluate(self.map, views, T, frame.index, frame.motor_angle)
            chosen = self.loop_detector.offer(candidate, frame.index)
            loop = self.close_loop(chosen) if chosen is not None else None
            seconds["loop"] = time.perf_counter() - clock
        return FrameResult(frame.index, frame.timestamp, self.poses[frame.index], tracking, added, kind, losses,
                           seconds, loop)

    def finish(self) -> LoopClosureResult | None:
        """At the end of a sequence: close the loop a run of candidates was still building."""
        if not self.config.loop.enabled or self._last_index is None:
            return None
        chosen = self.loop_detector.flush(self._last_index)
        return self.close_loop(chosen) if chosen is not None else None

    def close_loop(self, candidate: LoopCandidate) -> LoopClosureResult:
        """Close the loop at `candidate` and apply the corrected poses everywhere."""
        result = self.loop_closer.close(candidate, self.poses, self.tracking_map, self.map, self.keyframes,
                                        self.device)
        self.loops.append(result)
        if not result.accepted:
            log.warning("loop at frame %d not closed: %s", candidate.frame_index, result.reason)
            return result
        self.poses.update(result.poses)
        self.keyframes.update_poses(result.poses)
        last = self._last_index
        self.predictor.rebase(self.poses[last], self.motor_angles[last])
        return result

    def _prior_of(self, index: int) -> np.ndarray | None:
        if not self.config.tracking.use_motor_prior:
            return None
        return self.predictor.prior(self.motor_angles.get(index, float("nan")))

    def _novel(self, gmap: GaussianMap, index: int) -> torch.Tensor | None:
        """The novel set tracking and the anti-forgetting views render (None: all Gaussians)."""
        if not self.config.loop.timestamps:
            return None
        return gmap.novel_mask(index, self.config.loop.tau_t)

    def _tracked_map(self) -> GaussianMap:
        mode = self.config.tracking.map
        if mode not in ("fresh", "optimised"):
            raise ValueError(f"tracking.map must be fresh or optimised, got {mode!r}")
        return self.tracking_map if mode == "fresh" else self.map

    def _map(self, frame: RigFrameData, views: dict[str, View], T: np.ndarray, kind: str | None) -> list[float]:
        c = self.config.mapping
        iterations = c.iterations_keyframe if kind == "keyframe" else c.iterations
        if iterations <= 0:
            return []
        targets = [frame_target(views, T, c.lambda_side)]
        points = self.keyframes.sample_points(frame, T)
        overlapping = self.keyframes.choose(points, frame.index, c.overlap_threshold, True, "keyframe")
        if overlapping is not None:
            targets.append(frame_target(self._stored_views(overlapping), overlapping.T_world_rig, c.lambda_side))
        if c.anti_forgetting:
            for pool in ("keyframe", "rand"):
                stored = self.keyframes.choose(points, frame.index, c.overlap_threshold, False, pool)
                if stored is not None:
                    targets.append(self._forgetting_target(stored, frame.index))
        return self.mapper.optimise(self.map, targets, iterations)

    def _stored_views(self, stored) -> dict[str, View]:
        max_depth = self.config.densify.max_depth
        return {name: view_of(self.rig.camera(name), image, self.device, max_depth)
                for name, image in stored.frame.images.items() if name in self.mapping_cameras}

    def _forgetting_target(self, stored, current_index: int) -> MappingTarget:
        """The middle camera of a non-overlapping frame; if it sees history and novel Gaussians
        alike, only the novel ones are optimised against it (the paper)."""
        middle = self.keyframes.middle
        view = view_of(self.rig.camera(middle), stored.frame.images[middle], self.device,
                       self.config.densify.max_depth)
        novel = self._novel(self.map, current_index)
        mask = novel if novel is not None and novel.any() and (~novel).any() else None
        return MappingTarget([view], stored.T_world_rig, [camera_weight(middle, self.config.mapping.lambda_side)],
                             mask)

    # --- results -------------------------------------------------------------------------------
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        indices = sorted(self.poses)
        return (np.array([self.timestamps[i] for i in indices]),
                np.stack([self.poses[i] for i in indices]) if indices else np.zeros((0, 4, 4)))
