"""Registering a new station's first frames against the map the earlier stations built.

A survey carries the rig from station to station; its next turn starts somewhere else, and
without odometry nothing says where. The rig's motor axis stays vertical on a level base, so
the unknown is a translation and a turn about that axis (4 degrees of freedom).

The station's first frames, over the first `stations.register_span_deg` of its turn, are
registered as one: the encoder says how each is turned from the first (about the station's
own axis), so they are the cameras of one wider rig whose pose is the first frame's
(station_views). One frame facing a plain wall leaves the pose free along it (measured: 13 cm
off on room3's second station); a third of a turn sees the walls that pin it.

1. Global search. The map's Gaussian centres fill a voxel grid (dilated by a voxel, the
   search's tolerance). For each turn angle on a grid, the frames' back-projected depth
   is voxelised the same way and cross-correlated with the map's grid by FFT: one product
   scores every translation at once, as the fraction of the frame's points that land in
   occupied space. A prior (base odometry) narrows the search and is refined as a candidate
   of its own; a pose out of its reach is never accepted, and a prior half a metre off is
   corrected, not accepted.
2. Refinement. The best few distinct poses are rendered from the map (all cameras of all the
   frames) and the frames are aligned to those renders by the geometric tracker
   (point-to-plane, the same as frame-to-frame tracking), re-rendered and aligned again.
   (Aligning the frame to the map's Gaussian centres instead, point to plane, was tried:
   the centres lie about half a radius behind the surfaces they render, and corrected for
   that it was no better: 1.0-1.5 cm from the truth at 160x120 against 0.2-3.0 cm.)
3. Verification. At each refined pose, the share of the frames' depth pixels that the map's
   render agrees with is its overlap. The best is accepted when its overlap reaches
   `stations.min_overlap` and no distinct pose explains the frames nearly as well (an
   ambiguous place is refused, never guessed).
4. Alignment to the earlier stations' own depth. A render from a new viewpoint is blunt, so
   the accepted pose is aligned last to the earlier stations' keyframes, each view to the
   earlier camera images that see most of it (real depth against real depth, as
   frame-to-frame tracking), and then the first frame alone from there.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from .config import StationConfig, TrackingConfig
from .geometric_tracking import GeometricTracker, RigDepthFrame
from .geometry import depth_points, invert, make_transform, pixels_of, rotation_about_axis
from .raster import render
from .rig import Rig
from .views import View

MIN_FRAME_POINTS = 200
# An earlier image that sees less of a view than this is no reference for it.
MIN_REFERENCE_SHARE = 0.1


@dataclass
class Registration:
    """How a station's first frames were placed in the map, or why they were not."""
    station: int
    registered: bool
    method: str                          # "first station", "global search", "around the prior"
    T_world_rig: np.ndarray | None = None
    overlap: float = 0.0                 # share of the frame's depth the map agrees with there
    runner_up: float = 0.0               # the best distinct other pose's overlap
    residual_m: float = float("nan")     # median depth difference over the agreeing pixels
    candidates: int = 0                  # poses the global search scored
    seconds: float = 0.0
    reason: str = ""
    prior_error_m: float | None = None   # how far the prior was from the registered pose
    index: int | None = None             # the frame T_world_rig places: the first usable one
    frames: int = 1                      # frames registered together

    def summary(self) -> dict:
        return {"station": self.station, "registered": self.registered, "method": self.method,
                "registered_frames": self.frames,
                "overlap": round(self.overlap, 4), "runner_up_overlap": round(self.runner_up, 4),
                "residual_mm": None if not math.isfinite(self.residual_m) else round(1000 * self.residual_m, 2),
                "candidates": self.candidates, "seconds": round(self.seconds, 2), "reason": self.reason,
                "prior_error_m": None if self.prior_error_m is None else round(self.prior_error_m, 4),
                "T_world_rig": None if self.T_world_rig is None else np.asarray(self.T_world_rig).round(6).tolist()}


@dataclass
class _Candidate:
    score: float
    T: np.ndarray
    overlap: float = 0.0
    residual_m: float = float("nan")


def station_views(frames: list[tuple[np.ndarray, dict[str, View]]]) -> dict[str, View]:
    """Frames of one station as one rig's views, posed by the first frame: (T_rig0_rig, views)
    per frame, and its camera c becomes camera "c@k" (k its place in the list), mounted at
    T_rig0_rig @ T_base_cam."""
    joined = {}
    for k, (T_rig0_rig, views) in enumerate(frames):
        for name, view in views.items():
            camera = dataclasses.replace(view.camera, name=f"{name}@{k}",
                                         T_base_cam=T_rig0_rig @ view.camera.T_base_cam)
            joined[camera.name] = View(camera, view.color, view.depth)
    return joined


def frame_points(views: dict[str, View], count: int, max_depth: float) -> np.ndarray:
    """(P, 3) points in the rig frame from the views' depth, an even subsample of `count`."""
    points = []
    for view in views.values():
        depth = view.depth.detach().cpu().numpy()
        points.append(depth_points(view.camera, np.where(depth <= max_depth, depth, 0.0), view.camera.T_base_cam))
    points = np.concatenate(points) if points else np.zeros((0, 3))
    if len(points) > count:
        points = points[np.linspace(0, len(points) - 1, count).astype(int)]
    return points


class _MapGrid:
    """The map's occupied voxels, dilated by one voxel, and their spectrum."""

    def __init__(self, means: np.ndarray, voxel: float):
        self.voxel = voxel
        self.lo = means.min(axis=0) - voxel
        index = np.floor((means - self.lo) / voxel).astype(int)
        self.shape = tuple(int(v) for v in index.max(axis=0) + 2)
        grid = torch.zeros(self.shape)
        grid[tuple(torch.as_tensor(index).T)] = 1.0
        self.occupied = torch.nn.functional.max_pool3d(grid[None, None], 3, stride=1, padding=1)[0, 0]


def _score_translations(grid: _MapGrid, grid_spectrum: torch.Tensor, size: tuple,
                        points: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
    """(scores, origin): scores[k] is the share of `points` inside occupied voxels when shifted
    by origin + k * voxel (k wraps: an index past the map's extent is negative). `size` holds
    the map's grid and the points' extent side by side, so that no shift wraps onto another."""
    lo = points.min(axis=0)
    index = np.floor((points - lo) / grid.voxel).astype(int)
    counts = torch.zeros(tuple(int(v) for v in index.max(axis=0) + 1))
    counts.index_put_(tuple(torch.as_tensor(index).T), torch.ones(len(index)), accumulate=True)
    scores = torch.fft.irfftn(grid_spectrum * torch.conj(torch.fft.rfftn(counts, s=size)), s=size) / len(points)
    return scores, grid.lo - lo


def _shift(k: np.ndarray, grid_shape: tuple, size: tuple) -> np.ndarray:
    k = np.asarray(k)
    return np.where(k >= np.asarray(grid_shape), k - np.asarray(size), k)


class StationRegistrar:
    """Places a station's first frames in the map (see the module's description)."""

    def __init__(self, rig: Rig, config: StationConfig, tracking: TrackingConfig, backend: str = "auto",
                 max_depth: float = 1e9):
        self.rig = rig
        self.config = config
        self.tracking = tracking
        self.backend = backend
        self.max_depth = max_depth

    def register(self, station: int, gmap, views: dict[str, View], T_level: np.ndarray,
                 prior: np.ndarray | None = None,
                 earlier: list[tuple[np.ndarray, dict[str, View]]] | None = None) -> Registration:
        """views: one frame's, or several frames' as station_views joins them. T_level: any
        pose of an earlier station (its rotation is the level orientation the turn angle is
        measured from; the motor axis is taken as vertical at every station). earlier: frames
        of the earlier stations (T_world_rig, views), which the best pose is aligned to last."""
        c = self.config
        started = time.perf_counter()
        method = "global search" if prior is None else "around the prior"
        points = frame_points(views, c.search_points, self.max_depth)
        if len(points) < MIN_FRAME_POINTS or len(gmap) == 0:
            return Registration(station, False, method, seconds=time.perf_counter() - started,
                                reason=f"{len(points)} depth points in the first frames, {len(gmap)} Gaussians "
                                       "in the map: nothing to register")
        with torch.no_grad():
            visible = torch.sigmoid(gmap.opacity_logits.detach()).cpu() > 0.5
            means = gmap.means.detach().cpu()[visible].double().numpy()
        grid = _MapGrid(means, c.voxel_m)
        candidates, scored = self._search(grid, points, T_level, prior)
        refined = [self._refine(candidate, gmap, views) for candidate in candidates]
        if prior is not None:
            # The refinement can walk a candidate out of the prior's reach, into a place that
            # looks alike (measured: 1.7 m, in the suite's office); the prior rules it out.
            refined = [cand for cand in refined if self._within_prior(cand.T, prior)]
        if not refined:
            return Registration(station, False, method, seconds=time.perf_counter() - started, candidates=scored,
                                reason=f"no pose within stations.prior_radius_m ({c.prior_radius_m:g} m) of the "
                                       "odometry's explains the first frames")
        refined.sort(key=lambda cand: cand.overlap, reverse=True)
        best = refined[0]
        if earlier and c.frame_references:
            best.T = align_to_frames(best.T, views, earlier, c, self.tracking)
            # The encoder turns the other frames about the axis, blind to its wobble (n1: 0.1-0.3
            # degrees); the first frame alone, from there, is placed with its own.
            first = {name: view for name, view in views.items() if name.endswith("@0")}
            if first and len(first) < len(views):
                best.T = align_to_frames(best.T, first, earlier, c, self.tracking)
            best.overlap, best.residual_m = self._agreement(gmap, views, best.T)
        runner_up = max((cand.overlap for cand in refined[1:] if _distinct(cand.T, best.T, c)), default=0.0)
        registration = Registration(station, False, method, best.T, best.overlap, runner_up, best.residual_m,
                                    scored, time.perf_counter() - started)
        if prior is not None:
            registration.prior_error_m = float(np.linalg.norm(prior[:3, 3] - best.T[:3, 3]))
        if prior is not None and not self._within_prior(best.T, prior):
            registration.reason = (f"aligned {registration.prior_error_m:.2f} m from the odometry's pose, out of "
                                   f"stations.prior_radius_m ({c.prior_radius_m:g} m)")
        elif best.overlap < c.min_overlap:
            registration.reason = (f"the map explains {100 * best.overlap:.0f} % of the first frames' depth at best "
                                   f"(stations.min_overlap {100 * c.min_overlap:.0f} %)")
        elif runner_up >= c.max_ambiguity * best.overlap:
            registration.reason = (f"ambiguous: another pose explains {100 * runner_up:.0f} % against "
                                   f"{100 * best.overlap:.0f} % (stations.max_ambiguity {c.max_ambiguity:g})")
        else:
            registration.registered = True
        if not registration.registered:
            registration.T_world_rig = None
        return registration

    def _within_prior(self, T: np.ndarray, prior: np.ndarray) -> bool:
        return float(np.linalg.norm(T[:3, 3] - prior[:3, 3])) <= self.config.prior_radius_m

    def _search(self, grid: _MapGrid, points: np.ndarray, T_level: np.ndarray,
                prior: np.ndarray | None) -> tuple[list[_Candidate], int]:
        c = self.config
        R_level = T_level[:3, :3]
        axis = R_level @ self.rig.axis_direction
        levelled = points @ R_level.T
        yaws = np.radians(np.arange(0.0, 360.0, c.yaw_step_deg))
        if prior is not None:
            prior_yaw = _turn_about(axis, prior[:3, :3] @ R_level.T)
            yaws = yaws[np.abs(_wrap(yaws - prior_yaw)) <= np.radians(c.prior_yaw_window_deg)]
        turned = [rotation_about_axis(axis, float(yaw)) for yaw in yaws]
        # One transform size for every angle, so that the map's spectrum is computed once.
        extent = np.max([np.ptp(levelled @ R.T, axis=0) for R in turned], axis=0)
        size = tuple(int(a + b) for a, b in zip(grid.shape, np.floor(extent / grid.voxel).astype(int) + 1))
        spectrum = torch.fft.rfftn(grid.occupied, s=size)
        found: list[_Candidate] = []
        scored = 0
        for R in turned:
            rotated = levelled @ R.T
            scores, origin = _score_translations(grid, spectrum, size, rotated)
            scores = self._within_reach(scores, origin, size, grid, T_level[:3, 3], axis, prior)
            scored += scores.numel()
            flat = torch.topk(scores.flatten(), c.peaks_per_angle).indices.numpy()
            for k in np.stack(np.unravel_index(flat, size), axis=1):
                t = origin + _shift(k, grid.shape, size) * grid.voxel
                found.append(_Candidate(float(scores[tuple(k)]), make_transform(R @ R_level, t)))
        found.sort(key=lambda cand: cand.score, reverse=True)
        # The odometry's pose is refined as a candidate of its own: the voxel search scores a
        # place with thinly mapped surfaces low even where the frames fit it.
        kept: list[_Candidate] = [] if prior is None else [_Candidate(math.inf, prior.copy())]
        for cand in found:
            if all(_distinct(cand.T, other.T, c) for other in kept):
                kept.append(cand)
            if len(kept) == c.refined_candidates + (prior is not None):
                break
        return kept, scored

    def _within_reach(self, scores: torch.Tensor, origin: np.ndarray, size: tuple, grid: _MapGrid,
                      level_position: np.ndarray, axis: np.ndarray, prior: np.ndarray | None) -> torch.Tensor:
        """Scores of translations out of reach set to -1: along the axis, further than
        `stations.height_window_m` from the earlier station's height (a robot carries the
        rig over one floor); with a prior, further than `stations.prior_radius_m` from it."""
        c = self.config
        axes = [torch.as_tensor(_shift(np.arange(n), (g,), (n,)) * grid.voxel + o)
                for n, g, o in zip(size, grid.shape, origin)]
        X, Y, Z = torch.meshgrid(*axes, indexing="ij")
        height = (X - level_position[0]) * axis[0] + (Y - level_position[1]) * axis[1] \
            + (Z - level_position[2]) * axis[2]
        far = height.abs() > c.height_window_m
        if prior is not None:
            p = prior[:3, 3]
            far |= (X - p[0]) ** 2 + (Y - p[1]) ** 2 + (Z - p[2]) ** 2 > c.prior_radius_m ** 2
        return scores.masked_fill(far, -1.0)

    def _refine(self, candidate: _Candidate, gmap, views: dict[str, View]) -> _Candidate:
        """Aligned to the map's renders by the geometric tracker, re-rendered and aligned again.
        From a viewpoint the map was built from this is good to 2 mm at 80x60; from a new one
        a render is blunter (holes where no earlier station looked, blobs seen from the side)
        and the pose is good to about a centimetre: enough to rank the candidates, and for
        the alignment to the earlier frames (align_to_frames) to start from."""
        current = RigDepthFrame(-1, candidate.T, views, self.tracking)
        tracker = views_tracker(views, self.tracking)
        T = candidate.T
        for _ in range(self.config.refine_rounds):
            reference = RigDepthFrame(-2, T, self._rendered_views(gmap, views, T), self.tracking)
            try:
                T = tracker.track(current, [reference], T).T_world_rig
            except np.linalg.LinAlgError:     # no overlap to speak of at this pose
                break
        candidate.T = T
        candidate.overlap, candidate.residual_m = self._agreement(gmap, views, T)
        return candidate

    def _rendered_views(self, gmap, views: dict[str, View], T: np.ndarray) -> dict[str, View]:
        with torch.no_grad():
            outputs = render(gmap, [view.camera for view in views.values()], T, backend=self.backend)
        rendered = {}
        for (name, view), out in zip(views.items(), outputs):
            covered = out.silhouette > 0.5
            depth = torch.where(covered, out.depth / out.silhouette.clamp(min=1e-6), torch.zeros_like(out.depth))
            colour = out.color / out.silhouette.clamp(min=1e-6)[..., None]
            rendered[name] = View(view.camera, colour.clamp(0, 1), depth)
        return rendered

    def _agreement(self, gmap, views: dict[str, View], T: np.ndarray) -> tuple[float, float]:
        """(share of the frame's depth pixels the render agrees with, median |difference| there)."""
        tolerance = self.config.agreement_tolerance
        rendered = self._rendered_views(gmap, views, T)
        valid_total, differences = 0, []
        for name, view in views.items():
            observed, predicted = view.depth, rendered[name].depth
            valid = observed > 0
            agree = valid & (predicted > 0) & ((observed - predicted).abs() <= tolerance * observed)
            valid_total += int(valid.sum())
            differences.append((observed - predicted).abs()[agree])
        differences = torch.cat(differences)
        if valid_total == 0 or differences.numel() == 0:
            return 0.0, float("nan")
        return differences.numel() / valid_total, float(differences.median())


def views_tracker(views: dict[str, View], tracking: TrackingConfig) -> GeometricTracker:
    """A geometric tracker of the views' cameras as one rig, every view aligned (whichever
    cameras frame-to-frame tracking is set to use)."""
    return GeometricTracker(Rig(tuple(view.camera for view in views.values())),
                            dataclasses.replace(tracking, cameras=[]))


def align_to_frames(T: np.ndarray, views: dict[str, View], earlier: list[tuple[np.ndarray, dict[str, View]]],
                    config: StationConfig, tracking: TrackingConfig) -> np.ndarray:
    """The views' pose aligned to earlier frames' own depth at their poses (T_world_rig,
    views), as frame-to-frame tracking aligns, from T. Each view is paired with the
    `stations.frame_references` earlier camera images that see most of its depth, chosen
    again in each of `stations.frame_rounds` rounds. Across stations a render from a new
    viewpoint is blunt (measured: 0.7-0.8 cm off after the render rounds, three frames of
    room3's stations) and the earlier frame nearest in rotation looks elsewhere from a metre
    away; the images that see the same surfaces are neither."""
    tracker = views_tracker(views, tracking)
    for _ in range(config.frame_rounds):
        references = _frame_references(T, views, earlier, config, tracking)
        if not references:
            break
        try:
            T = tracker.track(RigDepthFrame(-1, T, views, tracking), references, T).T_world_rig
        except np.linalg.LinAlgError:
            break
    return T


def _frame_references(T: np.ndarray, views: dict[str, View], earlier: list[tuple[np.ndarray, dict[str, View]]],
                      config: StationConfig, tracking: TrackingConfig) -> list[RigDepthFrame]:
    """References posed at T whose camera c is the earlier camera image that sees view c
    best (the j-th best in the j-th reference; an empty image where there is none)."""
    images = [(T_world_rig @ view.camera.T_base_cam, view) for T_world_rig, frame in earlier
              for view in frame.values()]
    count = config.frame_references
    paired: dict[str, list[tuple[np.ndarray, View]]] = {}
    for name, view in views.items():
        points = depth_points(view.camera, view.depth.detach().cpu().numpy(), T @ view.camera.T_base_cam, stride=8)
        shares = [_seen_share(points, T_world_cam, image, config.agreement_tolerance) for T_world_cam, image in images]
        order = np.argsort(shares)[::-1][:count]
        paired[name] = [images[i] for i in order if shares[i] >= MIN_REFERENCE_SHARE]
    references = []
    T_rig_world = invert(T)
    for j in range(count):
        if not any(len(pairs) > j for pairs in paired.values()):
            break
        reference = {}
        for name, view in views.items():
            if len(paired[name]) > j:
                T_world_cam, image = paired[name][j]
                camera = dataclasses.replace(image.camera, name=name, T_base_cam=T_rig_world @ T_world_cam)
                reference[name] = View(camera, image.color, image.depth)
            else:
                reference[name] = View(view.camera, view.color, torch.zeros_like(view.depth))
        references.append(RigDepthFrame(-3 - j, T, reference, tracking))
    return references


def _seen_share(points: np.ndarray, T_world_cam: np.ndarray, image: View, tolerance: float) -> float:
    """Share of the world points that the image sees where its own depth puts them (within
    `tolerance` of the depth): not behind a wall, not out of its view."""
    if len(points) == 0:
        return 0.0
    u, v, z, inside = pixels_of(image.camera, T_world_cam, points)
    seen = image.depth.detach().cpu().numpy()[v[inside], u[inside]]
    return float(((seen > 0) & (np.abs(seen - z[inside]) <= tolerance * z[inside])).sum() / len(points))


def _turn_about(axis: np.ndarray, R: np.ndarray) -> float:
    """The angle (rad) R turns a vector perpendicular to the axis by, about the axis."""
    e = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e /= np.linalg.norm(e)
    f = R @ e
    return math.atan2(float(axis @ np.cross(e, f)), float(e @ f))


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _distinct(a: np.ndarray, b: np.ndarray, config: StationConfig) -> bool:
    relative = invert(a) @ b
    angle = math.degrees(math.acos(float(np.clip((np.trace(relative[:3, :3]) - 1) / 2, -1.0, 1.0))))
    return np.linalg.norm(relative[:3, 3]) > config.distinct_m or angle > config.distinct_deg
