"""Revisiting stored views: against forgetting while mapping, and map refinement when there is time.

While mapping, each frame also optimises against stored views (`mapping.revisit`):
  "random"   the paper: one keyframe and one rand-list frame that do not overlap the current
             frame, middle camera only;
  "stalest"  the stored frames optimised longest ago, with all their kept cameras, as many a
             frame as keep every stored frame within `mapping.max_unseen_frames` frames of
             its last visit. A random draw leaves some views unvisited for most of a turn.

Refinement spends a budget (seconds and/or steps) on the same stalest-first round over the
stored frames, one frame per optimiser step: at the end of a scan, after a loop closure over
the frames whose poses moved, and per frame (a fixed count, so a replay stays deterministic).
"""
from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from .config import MappingConfig, SlamConfig
from .gaussian_map import GaussianMap
from .keyframes import KeyframeDatabase, StoredFrame
from .mapping import Mapper, MappingTarget, camera_weight, frame_target
from .rig import Rig
from .views import frame_views


@dataclass
class RefineBudget:
    """At most `seconds` of wall time and at most `iterations` steps; 0 leaves a bound out
    (both 0: nothing to do). The optimiser's step sizes fall geometrically from their own
    values to `lr_final` times them as the budget is spent (1: constant). `densify`: first
    add splats where the stored views' renders miss their texture (densify.residual_*),
    only at the end of a scan, since mapping and tracking go on after the others."""
    seconds: float = 0.0
    iterations: int = 0
    lr_final: float = 1.0
    densify: bool = False

    @classmethod
    def end_of_scan(cls, mapping: MappingConfig) -> "RefineBudget":
        return cls(mapping.refine_end_seconds, mapping.refine_end_iterations, mapping.refine_end_lr_final,
                   densify=True)

    @property
    def empty(self) -> bool:
        return self.seconds <= 0 and self.iterations <= 0

    def spent(self, steps: int, seconds: float) -> float:
        """The fraction of the budget used, by whichever bound is nearer."""
        fractions = [steps / self.iterations if self.iterations > 0 else 0.0,
                     seconds / self.seconds if self.seconds > 0 else 0.0]
        return min(1.0, max(fractions))


@dataclass
class RefineReport:
    steps: int = 0
    seconds: float = 0.0
    frames: int = 0                     # distinct stored frames visited
    added: int = 0                      # Gaussians the residual densification added
    first_loss: float | None = None
    last_loss: float | None = None
    visited: list[int] = field(default_factory=list)

    def summary(self) -> dict:
        return {"steps": self.steps, "seconds": round(self.seconds, 3), "frames": self.frames, "added": self.added,
                "first_loss": self.first_loss, "last_loss": self.last_loss}


def revisits_per_frame(stored: int, max_unseen: int, minimum: int) -> int:
    """How many stored frames each frame revisits so that a stalest-first round over `stored`
    frames comes back to every one within `max_unseen` frames."""
    if stored <= 0:
        return 0
    return min(stored, max(minimum, math.ceil(stored / max(1, max_unseen))))


class Revisits:
    """Chooses the stored frames mapping revisits and makes their targets; refines the map."""

    def __init__(self, rig: Rig, config: SlamConfig, keyframes: KeyframeDatabase, device: torch.device,
                 mapped: list[str]):
        self.rig = rig
        self.config = config
        self.keyframes = keyframes
        self.device = device
        self.mapped = mapped

    # --- while mapping ---------------------------------------------------------------------
    def forgetting_targets(self, gmap: GaussianMap, points: np.ndarray, current_index: int,
                           novel: torch.Tensor | None) -> list[MappingTarget]:
        c = self.config.mapping
        if not c.anti_forgetting:
            return []
        if c.revisit == "random":
            chosen = [self.keyframes.choose(points, current_index, c.overlap_threshold, False, pool)
                      for pool in ("keyframe", "rand")]
            return [self._restricted(self.middle_target(s), novel) for s in chosen if s is not None]
        count = revisits_per_frame(len(self.keyframes.all_frames()) - 1, c.max_unseen_frames, c.revisits_min)
        chosen = self.keyframes.stalest(count, exclude=current_index)
        targets = []
        for stored in chosen:
            self.keyframes.mark_mapped(stored, current_index)
            target = self.stored_target(stored)
            targets.append(self._restricted(target, novel) if c.revisit_updates == "novel" else target)
        return targets

    def middle_target(self, stored: StoredFrame) -> MappingTarget:
        middle = self.keyframes.middle
        views = frame_views(self.rig, stored.frame, self.device, self.config.densify.max_depth, [middle])
        weight = camera_weight(middle, self.config.mapping.lambda_side)
        return MappingTarget([views[middle]], stored.T_world_rig, [weight])

    def stored_target(self, stored: StoredFrame) -> MappingTarget:
        """All the stored frame's kept, mapped cameras, lambda-weighted."""
        views = frame_views(self.rig, stored.frame, self.device, self.config.densify.max_depth, self.mapped)
        return frame_target(views, stored.T_world_rig, self.config.mapping.lambda_side)

    def _restricted(self, target: MappingTarget, novel: torch.Tensor | None) -> MappingTarget:
        """Where the view holds history and novel Gaussians alike, only the novel ones are used
        (the paper; MappingConfig.forgetting_render says whether the rest are rendered)."""
        mixed = novel if novel is not None and novel.any() and (~novel).any() else None
        if self.config.mapping.forgetting_render == "all":
            target.trainable = mixed
        else:
            target.mask = mixed
        return target

    # --- refinement ------------------------------------------------------------------------
    def refine(self, mapper: Mapper, gmap: GaussianMap, budget: RefineBudget, at_index: int,
               only: set[int] | None = None, progress: Callable[[RefineReport], None] | None = None,
               progress_every: float = 2.0, between_steps: Callable[[], None] | None = None) -> RefineReport:
        """Optimise the map against stored frames, stalest first, one frame a step, within
        `budget`; `only` limits it to those stored frames. Every Gaussian may change: the
        history / novel split protects loop detection, which reads the tracking map.
        between_steps() is called after every step, where the map is whole (a node answers
        its services there)."""
        report = RefineReport()
        if budget.empty or not len(gmap):
            return report
        pool = [s for s in self.keyframes.all_frames() if only is None or s.index in only]
        if not pool:
            return report
        started = last_progress = time.perf_counter()
        if budget.densify:
            report.added = self.densify_residual(mapper, gmap, pool)
        visited = set()
        with _decaying_steps(mapper, budget) as decay:
            while True:
                spent = budget.spent(report.steps, time.perf_counter() - started)
                if spent >= 1.0:
                    break
                decay(spent)
                stored = min(pool, key=lambda s: (s.visit_order, s.index))
                self.keyframes.mark_mapped(stored, at_index)
                loss = mapper.optimise(gmap, [self.stored_target(stored)], 1)[0]
                report.first_loss = loss if report.first_loss is None else report.first_loss
                report.last_loss = loss
                report.steps += 1
                visited.add(stored.index)
                report.visited.append(stored.index)
                report.seconds = time.perf_counter() - started
                if progress is not None and report.seconds - (last_progress - started) >= progress_every:
                    last_progress = time.perf_counter()
                    report.frames = len(visited)
                    progress(report)
                if between_steps is not None:
                    between_steps()
        report.frames = len(visited)
        report.seconds = time.perf_counter() - started
        return report

    def densify_residual(self, mapper: Mapper, gmap: GaussianMap, pool: list[StoredFrame]) -> int:
        """Residual densification over the stored frames, within densify.residual_max_fraction
        of the map's size (Mapper.densify_residual); 0 when densify.residual_threshold is 0."""
        densify = self.config.densify
        if densify.residual_threshold <= 0:
            return 0
        limit = int(densify.residual_max_fraction * len(gmap))
        added = 0
        for stored in pool:
            views = frame_views(self.rig, stored.frame, self.device, densify.max_depth, self.mapped)
            added += mapper.densify_residual(gmap, views, stored.T_world_rig, stored.index, stored.timestamp,
                                             limit - added)
        return added


@contextmanager
def _decaying_steps(mapper: Mapper, budget: RefineBudget):
    """Yields decay(fraction): sets every parameter group's step to its own value times
    lr_final ** fraction; the values are restored on exit, so mapping goes on unchanged."""
    groups = mapper.optimizer.param_groups if mapper.optimizer is not None else []
    base = [group["lr"] for group in groups]

    def decay(fraction: float) -> None:
        factor = budget.lr_final ** fraction
        for group, lr in zip(groups, base):
            group["lr"] = lr * factor
    try:
        yield decay
    finally:
        for group, lr in zip(groups, base):
            group["lr"] = lr
