"""Keeping copies of a Gaussian map in step across processes: versioned deltas and replicas.

The owner (the mapper) publishes MapDelta after MapDelta: the Gaussians added, changed
(parameters moved by more than a tolerance, or any anchor change) and removed since the
last one, each delta taking the map from `base_version` to `version`. A replica applies
them in order; one that sees a delta whose base is not its own version has missed one and
raises MapGap, and the owner answers with a snapshot (a delta with `full` set) that
replaces the replica's contents whatever it held. Gaussians are matched by their stable
ids (GaussianMap.ids), which only ever increase, so both sides stay sorted by id.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .gaussian_map import GaussianMap

FIELDS = ("ids", "means", "log_scales", "colors", "opacity_logits", "anchor_frame", "anchor_time")
ROW_FIELDS = FIELDS[1:]              # what a changed Gaussian gets, by its id
# What a map of a room can hold. A delta or snapshot beyond these (from a bug or from anyone
# on the domain) is refused rather than let a replica allocate or render it.
MAX_GAUSSIANS = 1_000_000
MAX_ID = 2 ** 62                       # ids and versions: far below the int64 wrap at 2^63
MAX_ABS_MEAN_M = 1e4
LOG_SCALE_RANGE = (-30.0, 10.0)


class MapGap(RuntimeError):
    """A replica missed a delta; it needs a snapshot."""


@dataclass
class GaussianBlock:
    """Some Gaussians' full state as numpy arrays (float32 parameters, as on the wire)."""
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    means: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    log_scales: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    opacity_logits: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    anchor_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    anchor_time: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))

    def __len__(self) -> int:
        return len(self.ids)

    def rows(self, selected: np.ndarray) -> "GaussianBlock":
        return GaussianBlock(*(getattr(self, name)[selected] for name in FIELDS))

    def check(self) -> None:
        n = len(self.ids)
        shapes = {"means": (n, 3), "log_scales": (n,), "colors": (n, 3), "opacity_logits": (n,),
                  "anchor_frame": (n,), "anchor_time": (n,)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected {shape} for {n} ids")
        finite = all(np.isfinite(getattr(self, name)).all() for name in ("means", "log_scales", "colors",
                                                                          "opacity_logits", "anchor_time"))
        if not finite:
            raise ValueError("non-finite Gaussian parameters")
        if n > MAX_GAUSSIANS:
            raise ValueError(f"{n} Gaussians (at most {MAX_GAUSSIANS})")
        if n and (self.ids.min() < 0 or self.ids.max() >= MAX_ID or self.anchor_frame.min() < 0
                  or self.anchor_frame.max() >= MAX_ID):
            raise ValueError("ids and anchor frames must lie in [0, 2^62)")
        if n and (np.abs(self.means).max() > MAX_ABS_MEAN_M or self.log_scales.min() < LOG_SCALE_RANGE[0]
                  or self.log_scales.max() > LOG_SCALE_RANGE[1]):
            raise ValueError(f"means beyond {MAX_ABS_MEAN_M:g} m or log scales outside {LOG_SCALE_RANGE}")
        if n > 1 and (np.diff(self.ids) <= 0).any():
            raise ValueError("ids must increase")

    @classmethod
    def of(cls, gmap: GaussianMap) -> "GaussianBlock":
        with torch.no_grad():
            return cls(gmap.ids.cpu().numpy().copy(), gmap.means.detach().cpu().numpy().astype(np.float32),
                       gmap.log_scales.detach().cpu().numpy().astype(np.float32),
                       gmap.colors.detach().cpu().numpy().astype(np.float32),
                       gmap.opacity_logits.detach().cpu().numpy().astype(np.float32),
                       gmap.anchor_frame.cpu().numpy().copy(), gmap.anchor_time.cpu().numpy().copy())


@dataclass
class MapDelta:
    version: int
    base_version: int                  # ignored when full
    full: bool = False
    added: GaussianBlock = field(default_factory=GaussianBlock)
    changed: GaussianBlock = field(default_factory=GaussianBlock)
    removed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def empty(self) -> bool:
        return not self.full and not len(self.added) and not len(self.changed) and not len(self.removed)


class MapPublisher:
    """The owner's side: what changed since the last published delta."""

    def __init__(self, tolerance: float = 1e-5):
        self.tolerance = tolerance
        self.version = 0
        self._sent = GaussianBlock()

    def delta(self, gmap: GaussianMap) -> MapDelta | None:
        """The next delta, or None when nothing changed."""
        now = GaussianBlock.of(gmap)
        sent = self._sent
        removed = sent.ids[~np.isin(sent.ids, now.ids, assume_unique=True)]
        known = np.isin(now.ids, sent.ids, assume_unique=True)
        added = now.rows(~known)
        old = sent.rows(np.isin(sent.ids, now.ids, assume_unique=True))     # same ids, same order
        cur = now.rows(known)
        moved = np.zeros(len(cur), dtype=bool)
        for name in ("means", "log_scales", "colors", "opacity_logits"):
            difference = np.abs(getattr(cur, name) - getattr(old, name))
            if difference.ndim > 1:
                difference = difference.max(axis=1)
            moved |= difference > self.tolerance
        moved |= (cur.anchor_frame != old.anchor_frame) | (cur.anchor_time != old.anchor_time)
        changed = cur.rows(moved)
        if not len(removed) and not len(added) and not len(changed):
            return None
        delta = MapDelta(self.version + 1, self.version, False, added, changed, removed)
        self.version += 1
        self._sent = now
        return delta

    def snapshot(self, gmap: GaussianMap) -> MapDelta:
        """The whole map at the current version (after a delta() to include recent changes)."""
        return MapDelta(self.version, self.version, True, GaussianBlock.of(gmap))


class MapReplica:
    """A copy of the owner's map, kept by applying its deltas in order."""

    def __init__(self, device: str | torch.device = "cpu"):
        self.map = GaussianMap(device)
        self.version: int | None = None     # None until the first snapshot or first delta from 0
        self.gaps = 0

    def apply(self, delta: MapDelta) -> None:
        """Raises MapGap for a delta that does not follow this replica's version, ValueError for
        one that cannot be right (versions or sizes out of range); either leaves the replica as it was."""
        if not (0 <= delta.base_version <= delta.version < MAX_ID) or \
                (not delta.full and delta.version - delta.base_version > 1):
            raise ValueError(f"map delta versions {delta.base_version} -> {delta.version}")
        grows = len(delta.added) - (0 if delta.full else len(delta.removed))
        if (0 if delta.full else len(self.map)) + grows > MAX_GAUSSIANS:
            raise ValueError(f"the delta would grow the replica beyond {MAX_GAUSSIANS} Gaussians")
        for block in (delta.added, delta.changed):
            block.check()
        if delta.full:
            gmap = GaussianMap(self.map.device)
            self._append(gmap, delta.added)
            self.map, self.version = gmap, delta.version
            return
        if (self.version or 0) != delta.base_version:
            self.gaps += 1
            raise MapGap(f"map delta {delta.base_version} -> {delta.version} does not follow version "
                         f"{self.version}")
        # On a copy, swapped in whole: a thread rendering the replica (a tracker's) holds the
        # map it took, never one half updated (means grown, colours not yet).
        gmap = self.map.shallow_copy()
        if len(delta.removed):
            gmap.keep(~torch.as_tensor(np.isin(gmap.ids.cpu().numpy(), delta.removed)).to(gmap.device))
        if len(delta.changed):
            ids = gmap.ids.cpu().numpy()
            rows = np.searchsorted(ids, delta.changed.ids)
            if (rows >= len(ids)).any() or (ids[np.minimum(rows, len(ids) - 1)] != delta.changed.ids).any():
                self.gaps += 1
                raise MapGap("a changed Gaussian is not in the replica")
            gmap.set_rows(torch.as_tensor(rows, device=gmap.device),
                          {name: getattr(delta.changed, name) for name in ROW_FIELDS})
        self._append(gmap, delta.added)
        self.map, self.version = gmap, delta.version

    @staticmethod
    def _append(gmap: GaussianMap, block: GaussianBlock) -> None:
        if not len(block):
            return
        gmap.append(torch.as_tensor(block.means), torch.as_tensor(block.log_scales),
                    torch.as_tensor(block.colors), torch.as_tensor(block.opacity_logits),
                    torch.as_tensor(block.anchor_frame), torch.as_tensor(block.anchor_time),
                    ids=torch.as_tensor(block.ids))
