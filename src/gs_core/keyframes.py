"""The keyframe database and the rand-list (the paper's Keyframe Selection).

Every `every`-th frame is a keyframe and keeps all cameras; the frame in the middle of two
keyframes goes to the rand-list with its middle camera only. Mapping draws from both:
one keyframe that overlaps the current frame, and, against forgetting, one keyframe and
one rand-list frame that do not. Overlap is measured geometrically: the share of the
current frame's back-projected depth samples that land inside the other view's images.
Poses are stored so that loop closure can correct them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import KeyframeConfig
from .frames import RigFrameData
from .geometry import depth_points, pixels_of
from .image_time import image_camera
from .rig import Rig


@dataclass
class StoredFrame:
    index: int
    timestamp: float
    T_world_rig: np.ndarray
    frame: RigFrameData           # images of the kept cameras only
    kind: str                     # "keyframe" or "rand"
    last_mapped: int = -1         # the frame at which mapping last optimised against it
    visit_order: int = -1         # when, among all visits (orders frames visited at one frame)


class KeyframeDatabase:
    def __init__(self, rig: Rig, config: KeyframeConfig, seed: int = 0):
        self.rig = rig
        self.config = config
        self.keyframes: list[StoredFrame] = []
        self.rand_list: list[StoredFrame] = []
        self.middle = rig.middle_camera
        self._rng = np.random.default_rng(seed)
        self.visits = 0

    def is_keyframe(self, index: int) -> bool:
        return index % self.config.every == 0

    def is_rand_frame(self, index: int) -> bool:
        """The middle frame(s) between two keyframes."""
        every, count = self.config.every, self.config.rand_list_per_interval
        if count <= 0 or every < 2:
            return False
        offsets = {int(round(every * (k + 1) / (count + 1))) for k in range(count)}
        return index % every in offsets - {0}

    def add(self, frame: RigFrameData, T_world_rig: np.ndarray) -> str | None:
        if self.is_keyframe(frame.index):
            stored = StoredFrame(frame.index, frame.timestamp, T_world_rig.copy(), frame, "keyframe")
            self.keyframes.append(stored)
        elif self.is_rand_frame(frame.index):
            only_middle = RigFrameData(frame.index, frame.timestamp, frame.motor_angle,
                                       {self.middle: frame.images[self.middle]}, frame.T_world_rig_gt)
            stored = StoredFrame(frame.index, frame.timestamp, T_world_rig.copy(), only_middle, "rand")
            self.rand_list.append(stored)
        else:
            return None
        self.mark_mapped(stored, frame.index)      # mapped now, as the current frame
        return stored.kind

    def mark_mapped(self, stored: StoredFrame, at_frame: int) -> None:
        stored.last_mapped = at_frame
        stored.visit_order = self.visits
        self.visits += 1

    def stalest(self, count: int, exclude: int | None = None) -> list[StoredFrame]:
        """The `count` stored frames visited longest ago (never visited first, then the oldest)."""
        frames = [s for s in self.keyframes + self.rand_list if s.index != exclude]
        return sorted(frames, key=lambda s: (s.visit_order, s.index))[:max(0, count)]

    def all_frames(self) -> list[StoredFrame]:
        return sorted(self.keyframes + self.rand_list, key=lambda s: s.index)

    # --- overlap --------------------------------------------------------------------------
    def sample_points(self, frame: RigFrameData, T_world_rig: np.ndarray, stride: int = 8) -> np.ndarray:
        """World points from a sparse grid of every camera's valid depth."""
        points = []
        for name, image in frame.images.items():
            cam = image_camera(self.rig, frame, name)
            points.append(depth_points(cam, image.depth, T_world_rig @ cam.T_base_cam, stride))
        return np.concatenate(points) if points else np.zeros((0, 3))

    def overlap(self, points_world: np.ndarray, stored: StoredFrame) -> float:
        """Share of the points that one of the stored frame's cameras sees (in front, inside)."""
        if len(points_world) == 0:
            return 0.0
        seen = np.zeros(len(points_world), dtype=bool)
        for name in stored.frame.images:
            cam = image_camera(self.rig, stored.frame, name)
            seen |= pixels_of(cam, stored.T_world_rig @ cam.T_base_cam, points_world)[3]
        return float(seen.mean())

    def choose(self, points_world: np.ndarray, current_index: int, threshold: float,
               overlapping: bool, pool: str) -> StoredFrame | None:
        """A random stored frame (not the current one) whose overlap is above (or below) the threshold."""
        frames = self.keyframes if pool == "keyframe" else self.rand_list
        candidates = [s for s in frames if s.index != current_index
                      and (self.overlap(points_world, s) >= threshold) == overlapping]
        if not candidates:
            return None
        return candidates[int(self._rng.integers(len(candidates)))]

    def update_poses(self, poses: dict[int, np.ndarray]) -> None:
        for stored in self.keyframes + self.rand_list:
            if stored.index in poses:
                stored.T_world_rig = np.asarray(poses[stored.index], dtype=np.float64).copy()
