"""The SLAM in one process, one rig frame at a time: track, map, watch for loops.

`rigsplat run` drives it offline. It composes the three roles of pipeline.py on one map,
exactly as the gs_tracker, gs_mapper and gs_loop nodes compose them over DDS. Frames that
cannot be used (a missing camera, no valid depth, non-finite values, out of order) are
skipped with a counted reason, and the run goes on.
"""
from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .config import SlamConfig
from .frames import RigFrameData
from .gaussian_map import GaussianMap
from .image_time import depth_in_color_view
from .loop import LoopClosureResult, LoopDetector
from .pipeline import FrameRejected, FrameTracker, LoopServer, MapBuilder, pick_device
from .refinement import RefineBudget, RefineReport
from .rig import Rig
from .station_start import place_station, registration_frames
from .stations import Registration, StationRegistrar
from .threads import CoreShare, apply_threads
from .tracking import TrackingResult

log = logging.getLogger("rigsplat.slam")
__all__ = ["FrameRejected", "FrameResult", "RigSlam", "pick_device"]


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


class RigSlam:
    def __init__(self, rig: Rig, config: SlamConfig | None = None):
        self.rig = rig
        self.config = config or SlamConfig()
        apply_threads(self.config)
        self.core_share = CoreShare.for_config(self.config)
        self.device = pick_device(self.config.device)
        self.builder = MapBuilder(rig, self.config, self.device)
        self.frontend = FrameTracker(rig, self.config, self.device)
        self.loop_server = LoopServer(rig, self.config)
        self.registrar = StationRegistrar(rig, self.config.stations, self.config.tracking, self.config.backend,
                                          self.config.densify.max_depth)
        self.loops: list[LoopClosureResult] = []
        self.skipped: Counter[str] = Counter()

    # What the runner and the benchmarks read.
    @property
    def map(self) -> GaussianMap:
        return self.builder.map

    @property
    def tracking_map(self) -> GaussianMap:
        return self.builder.tracking_map

    @property
    def keyframes(self):
        return self.builder.keyframes

    @property
    def poses(self) -> dict[int, np.ndarray]:
        return self.builder.poses

    @property
    def loop_detector(self) -> LoopDetector:
        return self.loop_server.detector

    def process(self, frame: RigFrameData, T_world_rig0: np.ndarray | None = None) -> FrameResult | None:
        """Track and map one frame. Returns None (and counts why) if the frame is unusable."""
        with self.core_share.working():
            return self._process(frame, T_world_rig0)

    def _process(self, frame: RigFrameData, T_world_rig0: np.ndarray | None) -> FrameResult | None:
        try:
            self.frontend.validate(frame)
        except FrameRejected as exc:
            self.skipped[exc.reason] += 1
            log.warning("skipping frame %s: %s", frame.index, exc)
            return None
        frame = depth_in_color_view(self.rig, frame)
        seconds: dict[str, float] = {}
        clock = time.perf_counter()
        tracked = self.frontend.track(frame, self.builder.map_for_tracking, T_world_rig0)
        seconds["tracking"] = time.perf_counter() - clock
        clock = time.perf_counter()
        added, kind, losses = self.builder.add(frame, tracked.T_world_rig, tracked.views)
        seconds["mapping"] = time.perf_counter() - clock
        loop = None
        if self.config.loop.enabled:
            clock = time.perf_counter()
            proposal = self.loop_server.observe(frame.index, tracked.views, tracked.T_world_rig, frame.motor_angle,
                                                self.builder.tracking_map)
            loop = self._close(proposal) if proposal is not None else None
            seconds["loop"] = time.perf_counter() - clock
        return FrameResult(frame.index, frame.timestamp, self.poses[frame.index], tracked.tracking, added, kind,
                           losses, seconds, loop)

    def register_station(self, station: int, frames: Sequence[RigFrameData],
                         T_world_base_prior: np.ndarray | None = None) -> Registration:
        """Place another station in the map by its first frames (gs_core.station_start): the
        first usable one and, turned from it by the encoder, up to `stations.register_frames`
        in all spread over the rest. Registered, tracking starts over from the first usable
        frame's pose (its references, motion and encoder anchor are the new station's) into
        the same map. Unusable frames are counted as skipped. `T_world_base_prior`: where the
        base odometry puts the rig's mount, a prior that narrows the search (never taken
        as the answer)."""
        usable = []
        for frame in frames:
            try:
                self.frontend.validate(frame)
            except FrameRejected as exc:
                self.skipped[exc.reason] += 1
                log.warning("station %d: frame %d cannot be registered: %s", station, frame.index, exc)
                continue
            usable.append(frame)
        if not usable:
            return Registration(station, False, "", reason=f"none of its first {len(frames)} frames is usable")
        chosen = registration_frames(usable, self.config.stations.register_frames,
                                     self.frontend.predictor.encoder_step)
        first = usable[0]
        prior = None
        if T_world_base_prior is not None and np.isfinite(first.motor_angle):
            prior = T_world_base_prior @ self.rig.motor_transform(first.motor_angle)
        with self.core_share.working():
            registration = place_station(self.builder, self.registrar, station, chosen, prior)
        if registration.registered:
            self.frontend = FrameTracker(self.rig, self.config, self.device)
            self.loop_server.proposer.station_starts.add(first.index)
        return registration

    def finish(self) -> LoopClosureResult | None:
        """At the end of a sequence: close the loop a run of candidates was still building."""
        proposal = self.loop_server.finish(self.builder.tracking_map)
        return self._close(proposal) if proposal is not None else None

    def refine_end(self, progress=None) -> RefineReport:
        """The end-of-scan map refinement, within mapping.refine_end_seconds / _iterations."""
        c = self.config.mapping

        def adapting(report: RefineReport) -> None:
            self.core_share.checkpoint()
            if progress is not None:
                progress(report)
        with self.core_share.working():
            return self.builder.refine(RefineBudget.end_of_scan(c), progress=adapting)

    def _close(self, proposal: LoopClosureResult) -> LoopClosureResult:
        result = self.builder.apply_loop(proposal) if proposal.accepted else proposal
        self.loops.append(result)
        if result.accepted:
            self.loop_server.applied(result)
            last = self.frontend.last_index
            self.frontend.rebase(self.poses[last], self.builder.motor_angles[last])
        return result
