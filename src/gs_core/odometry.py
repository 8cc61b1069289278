"""The tracker's path in the map and map -> odom (REP-105): odom -> rig is continuous, and a
loop closure's correction goes into map -> odom, so that it does not jump."""
from __future__ import annotations

import bisect

import numpy as np

from .geometry import invert


def carried_along(before: dict[int, np.ndarray], after: dict[int, np.ndarray],
                  others: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """`others` (poses by frame index that a correction does not name) moved as the nearest
    frame by index that it names moved: T_after[n] T_before[n]^-1 T. A correction names
    the frames in `after` that are also in `before`; ties go to the newer. Frames posed since
    the correction's newest move with it; frames between two named ones with the nearer, as
    a pose graph bends a trajectory smoothly. {} when it names none."""
    named = sorted(index for index in after if index in before)
    if not named:
        return {}
    moved = {}
    for index, T in others.items():
        at = bisect.bisect_left(named, index)
        near = min((named[j] for j in (at - 1, at) if 0 <= j < len(named)), key=lambda n: (abs(n - index), -n))
        moved[index] = after[near] @ invert(before[near]) @ T
    return moved


class MapOdometry:
    """The tracked rig poses (T_map_rig by frame index, each with its stamp) and T_map_odom.

    Until a loop closure, odom is the map. `correct` re-bases the path on a loop closure's
    poses and moves map -> odom so that odom -> rig of the last frame stays what it was."""

    def __init__(self):
        self.path: dict[int, tuple[int, np.ndarray]] = {}     # index -> (stamp ns, T_map_rig)
        self.T_map_odom = np.eye(4)
        self.last_index: int | None = None

    def add(self, index: int, stamp: int, T_map_rig: np.ndarray) -> None:
        """A tracked frame; one older than the last (tracked afterwards) joins the path only."""
        self.path[index] = (stamp, T_map_rig)
        self.last_index = index if self.last_index is None else max(self.last_index, index)

    @property
    def poses(self) -> dict[int, np.ndarray]:
        """T_map_rig by frame index."""
        return {index: T for index, (_, T) in self.path.items()}

    @property
    def last(self) -> tuple[int, np.ndarray]:
        """(stamp, T_map_rig) of the last tracked frame."""
        return self.path[self.last_index]

    def place_odom(self, T_map_mount: np.ndarray, T_odom_mount: np.ndarray) -> None:
        """map -> odom such that the mount, at T_map_mount in the map, is at T_odom_mount in odom."""
        self.T_map_odom = T_map_mount @ invert(T_odom_mount)

    def odom_rig(self, T_map_rig: np.ndarray) -> np.ndarray:
        """T_odom_rig of a pose in the map."""
        return invert(self.T_map_odom) @ T_map_rig

    def known(self, poses: dict[int, np.ndarray]) -> list[int]:
        """The indices of `poses` (a loop closure's) that are on the path."""
        return [index for index in poses if index in self.path]

    def correct(self, poses: dict[int, np.ndarray]) -> np.ndarray | None:
        """Re-base the path on a loop closure's corrected poses (T_map_rig by index): a frame
        it names takes its pose, every other frame moves as its nearest named frame did
        (carried_along: the frames tracked since the loop server saw them, and those tracked
        afterwards between its frames). map -> odom then takes the last frame's correction,
        so odom -> rig of the last frame is unchanged. Returns the newest named frame's
        correction (T_map_new <- T_map_old), or None (nothing changed) if no named frame is
        on the path."""
        known = self.known(poses)
        if not known or self.last_index is None:
            return None
        before = self.poses
        newest = max(known)
        correction = poses[newest] @ invert(before[newest])
        odom_rig_before = self.odom_rig(self.last[1])
        moved = carried_along(before, poses, {i: T for i, T in before.items() if i not in poses})
        for index, (stamp, _) in list(self.path.items()):
            self.path[index] = (stamp, poses[index] if index in poses else moved[index])
        self.T_map_odom = self.last[1] @ invert(odom_rig_before)
        return correction
