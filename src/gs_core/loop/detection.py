"""Loop detection (the paper's Loop Detection): history against novel Gaussians.

For the current frame c the map splits by anchor age into a history set
(|t_i - t_c| >= tau_t) and a novel set, through masks only. With the tracked pose the means
of both sets are projected into the rig's cameras; N_h and N_n count the hits. The frame is
a candidate when gamma = N_h / N_n > tau_r, and candidates are ranked by the SSIM between
the history render and the novel render at that viewpoint (where the novel set has holes,
the observation stands in; see render_similarity). The other end of the loop is the
dominant anchor frame among the visible history Gaussians.

One departure, on purpose: a hit must also agree with the observed depth at its pixel
(`visibility_tolerance`, relative). A bare projection counts Gaussians behind walls, and in
a room the rig's up and down cameras see through to the far side's floor and ceiling
Gaussians long before it has turned back; tolerance 0 gives the paper's plain count.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch

from ..config import LoopConfig
from ..geometry import invert
from ..metrics import ssim
from ..raster import render
from ..views import View, downsample

log = logging.getLogger("rigsplat.loop")
MIN_COMPARED_PIXELS = 100


@dataclass
class LoopCandidate:
    frame_index: int
    T_world_rig: np.ndarray          # the tracked pose at detection
    motor_angle: float
    gamma: float                     # N_h / N_n
    history_hits: int
    novel_hits: int
    ssim: float                      # history render against novel render
    partner: int                     # F_i: dominant anchor frame of the visible history Gaussians
    views: dict[str, View] = field(repr=False, default_factory=dict)


def visible_gaussians(means: torch.Tensor, views: dict[str, View], T_world_rig: np.ndarray,
                      tolerance: float, near: float = 0.05) -> torch.Tensor:
    """(N,) bool: which means project inside one of the views (and, with tolerance > 0, lie
    within tolerance * depth of the observed depth there)."""
    seen = torch.zeros(means.shape[0], dtype=torch.bool, device=means.device)
    for view in views.values():
        cam = view.camera
        T_cam_world = torch.as_tensor(invert(T_world_rig @ cam.T_base_cam), dtype=means.dtype,
                                      device=means.device)
        local = means @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        z = local[:, 2]
        front = z > near
        safe_z = torch.where(front, z, torch.ones_like(z))
        u = torch.round(cam.fx * local[:, 0] / safe_z + cam.cx).long()
        v = torch.round(cam.fy * local[:, 1] / safe_z + cam.cy).long()
        inside = front & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        if tolerance > 0:
            observed = torch.zeros_like(z)
            observed[inside] = view.depth[v[inside], u[inside]].to(z.dtype)
            inside &= (observed > 0) & ((z - observed).abs() <= tolerance * observed)
        seen |= inside
    return seen


class LoopDetector:
    """Scores frames as loop candidates and holds the best of a run of candidates until the
    run ends (or `window` candidates were seen), then hands it over for closing."""

    def __init__(self, config: LoopConfig, backend: str = "auto"):
        self.config = config
        self.backend = backend
        self.pending: list[LoopCandidate] = []
        self.held: list[LoopCandidate] = []          # candidates among frames evaluated out of order
        self.ranked: list[LoopCandidate] = []        # the last run handed over, best first
        self.last_closed: int | None = None
        self.evaluated = 0

    def evaluate(self, gmap, views: dict[str, View], T_world_rig: np.ndarray, frame_index: int,
                 motor_angle: float) -> LoopCandidate | None:
        """A candidate for this frame, or None. Never one before tau_t frames have passed or
        within `min_interval` frames of the last closed loop."""
        c = self.config
        if len(gmap) == 0 or frame_index < c.tau_t:
            return None
        if self.last_closed is not None and abs(frame_index - self.last_closed) < c.min_interval:
            return None
        self.evaluated += 1
        history = gmap.history_mask(frame_index, c.tau_t)
        with torch.no_grad():
            seen = visible_gaussians(gmap.means.detach(), views, T_world_rig, c.visibility_tolerance)
        history_hits = int((seen & history).sum())
        novel_hits = int((seen & ~history).sum())
        gamma = history_hits / max(novel_hits, 1)
        if gamma <= c.tau_r or history_hits < c.min_history_hits:
            return None
        score = self.render_similarity(gmap, views, T_world_rig, history)
        anchors = gmap.anchor_frame[seen & history]
        partner = int(torch.mode(anchors).values) if anchors.numel() else -1
        candidate = LoopCandidate(frame_index, np.asarray(T_world_rig).copy(), motor_angle, gamma, history_hits,
                                  novel_hits, score, partner, views)
        if 100.0 * score < c.tau_ssim:
            log.info("frame %d: gamma %.2f but SSIM %.3f below tau_ssim %.0f%%; not a candidate",
                     frame_index, gamma, score, c.tau_ssim)
            return None
        log.info("loop candidate at frame %d: gamma %.2f (N_h %d, N_n %d), SSIM %.3f, partner frame %d",
                 frame_index, gamma, history_hits, novel_hits, score, partner)
        return candidate

    def render_similarity(self, gmap, views: dict[str, View], T_world_rig: np.ndarray,
                          history: torch.Tensor) -> float:
        """SSIM between the render of the history set and that of the novel set, over the
        pixels the history set covers.

        Densification adds Gaussians only where the map is thin, so on a revisit the novel set
        leaves holes exactly where the history set is; there the observed image (which tracking
        aligned the novel set to) stands in for the novel render."""
        factor = max(1, self.config.render_downsample)
        small = {name: downsample(view, factor) for name, view in views.items()}
        cameras = [v.camera for v in small.values()]
        with torch.no_grad():
            old = render(gmap, cameras, T_world_rig, mask=history, backend=self.backend)
            new = render(gmap, cameras, T_world_rig, mask=~history, backend=self.backend)
        scores = []
        for a, b, view in zip(old, new, small.values()):
            covered = a.silhouette > 0.5
            if int(covered.sum()) < MIN_COMPARED_PIXELS:
                continue
            history_colour = a.color / a.silhouette.clamp(min=1e-6)[..., None]
            novel_colour = torch.where((b.silhouette > 0.5)[..., None],
                                       b.color / b.silhouette.clamp(min=1e-6)[..., None], view.color)
            value = ssim(history_colour.clamp(0, 1), novel_colour.clamp(0, 1), covered)
            if torch.isfinite(value):
                scores.append(float(value))
        return float(np.mean(scores)) if scores else 0.0

    # --- choosing among candidates --------------------------------------------------------
    def offer(self, candidate: LoopCandidate | None, frame_index: int) -> LoopCandidate | None:
        """Feed this frame's result; returns the candidate to close now, if any: the best by
        SSIM once a run of candidates ends or fills the window."""
        if candidate is not None:
            self.pending.append(candidate)
            if len(self.pending) < self.config.window:
                return None
        elif not self.pending:
            return None
        return self._take(frame_index)

    def hold(self, candidate: LoopCandidate | None) -> None:
        """Keep a candidate of a frame evaluated out of order (tracked after later frames, as
        a live tracker does with the frames it skipped) until flush: the runs and windows of
        offer() follow the live order, which such a frame is not part of. The best `window`
        by SSIM are kept (each holds its frame's views)."""
        if candidate is None:
            return
        self.held = sorted([*self.held, candidate], key=lambda cand: cand.ssim, reverse=True)[:self.config.window]

    def flush(self, frame_index: int) -> LoopCandidate | None:
        """At the end of a sequence: the best pending or held candidate, if any."""
        return self._take(frame_index) if self.pending or self.held else None

    def _take(self, frame_index: int) -> LoopCandidate:
        # The run best first: if the best cannot be closed, the next may (see LoopServer).
        self.ranked = sorted([*self.pending, *self.held], key=lambda cand: cand.ssim, reverse=True)
        self.pending, self.held = [], []
        self.last_closed = frame_index
        return self.ranked[0]
