"""The rig pose graph in GTSAM (the paper's Pose Graph Optimization).

A vertex per frame (the rig pose T_world_rig); odometry edges are the relative poses of
consecutive tracked frames, loop edges the relative poses that tracking against history
Gaussians measured.

A wrong loop edge must never reach the map. Two guards, both logged:
- a gate before optimising: the edge's disagreement with the odometry chain between its ends,
  in units of what that chain can have drifted (sqrt(edges) * odometry sigma, plus the loop
  sigma), above `reject_sigma` rejects it;
- loop edges carry a Huber kernel (convex, so it converges from the odometry guess, which a
  redescending kernel such as Cauchy did not: measured, it left a true loop edge 29 sigmas
  off and the drift in place); one still `reject_sigma` whitened sigmas off after
  optimising is taken out and the graph solved again.

`fixed` poses (the bundle-adjusted keyframes in the second pass) enter as priors of
`fixed_sigmas`. The first frame is the gauge: its pose was given, so it is a constant of the
graph (a NonlinearEquality factor) that no `fixed` pose replaces, and comes back bit-exact
(the bundle adjustment's own pose for it used to take its place, 5 mm off).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from ..geometry import invert

log = logging.getLogger("rigsplat.loop")
FIXED_SIGMA = 1e-6


@dataclass(eq=False)        # edges are compared by identity (they hold arrays)
class Edge:
    i: int
    j: int
    T_ij: np.ndarray                 # T_world_i^-1 @ T_world_j
    kind: str                        # "odometry", "loop" or "station" (into a station's first frame)


@dataclass
class PoseGraphResult:
    poses: dict[int, np.ndarray]
    error_before: float
    error_after: float
    rejected: list[Edge] = field(default_factory=list)
    seconds: float = 0.0


def odometry_edges(poses: dict[int, np.ndarray], station_starts=frozenset()) -> list[Edge]:
    """Consecutive frames' relative poses; into the first frame of a station (a survey's next
    turn, placed by registration) the edge is a "station" edge, as uncertain as that is."""
    indices = sorted(poses)
    return [Edge(a, b, invert(poses[a]) @ poses[b], "station" if b in station_starts else "odometry")
            for a, b in zip(indices, indices[1:])]


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def _sigmas(rotation: float, translation: float) -> gtsam.noiseModel.Diagonal:
    # Pose3's tangent space is (rotation, translation).
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([rotation] * 3 + [translation] * 3))


class PoseGraph:
    def __init__(self, odometry_sigmas: tuple[float, float], loop_sigmas: tuple[float, float],
                 huber_scale: float = 3.0, reject_sigma: float = 5.0,
                 station_sigmas: tuple[float, float] = (0.02, 0.05)):
        """Sigmas are (rotation rad, translation m) per edge."""
        self.odometry_sigmas = np.asarray(odometry_sigmas, dtype=np.float64)
        self.loop_sigmas = np.asarray(loop_sigmas, dtype=np.float64)
        self.station_sigmas = np.asarray(station_sigmas, dtype=np.float64)
        self.huber_scale = huber_scale
        self.reject_sigma = reject_sigma

    # Noise models are made on use: GTSAM objects cannot be deep-copied, and a run is
    # copied to fork the ablation's variants.
    @property
    def odometry_noise(self):
        return _sigmas(*self.odometry_sigmas)

    @property
    def loop_noise(self):
        return _sigmas(*self.loop_sigmas)

    @property
    def robust_loop_noise(self):
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.huber_scale),
                                              self.loop_noise)

    def disagreement(self, edge: Edge, poses: dict[int, np.ndarray], station_starts=frozenset()) -> float:
        """How far the loop edge is from what the odometry says, in sigmas of the drift the
        chain between its ends can have accumulated (the worse of rotation and translation)."""
        residual = gtsam.Pose3.Logmap(_pose3(invert(edge.T_ij) @ invert(poses[edge.i]) @ poses[edge.j]))
        between = [k for k in poses if min(edge.i, edge.j) < k <= max(edge.i, edge.j)]
        stations = sum(1 for k in between if k in station_starts)
        sigma = np.sqrt((len(between) - stations) * self.odometry_sigmas ** 2 + stations * self.station_sigmas ** 2
                        + self.loop_sigmas ** 2)
        return float(max(np.linalg.norm(residual[:3]) / sigma[0], np.linalg.norm(residual[3:]) / sigma[1]))

    def optimise(self, poses: dict[int, np.ndarray], edges: list[Edge],
                 fixed: dict[int, np.ndarray] | None = None,
                 fixed_sigmas: tuple[float, float] = (FIXED_SIGMA, FIXED_SIGMA)) -> PoseGraphResult:
        """`poses` are the initial values (and the first one the gauge); `fixed` poses are
        held by priors of `fixed_sigmas` (rotation rad, translation m)."""
        started = time.perf_counter()
        first = min(poses)
        fixed = {i: T for i, T in (fixed or {}).items() if i != first}
        loops = [e for e in edges if e.kind == "loop"]
        station_starts = {e.j for e in edges if e.kind == "station"}
        rejected: list[Edge] = []
        for edge in loops:
            off = self.disagreement(edge, poses, station_starts)
            if off > self.reject_sigma:
                log.warning("loop edge %d-%d rejected: %.1f sigmas from the odometry between its ends "
                            "(> %.1f)", edge.i, edge.j, off, self.reject_sigma)
                rejected.append(edge)
        while True:
            graph, initial = self._build(poses, [e for e in edges if e not in rejected], fixed, fixed_sigmas)
            optimiser = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams())
            values = optimiser.optimize()
            outliers = [e for e in loops if e not in rejected and self._whitened(e, values) > self.reject_sigma]
            if not outliers:
                break
            worst = max(outliers, key=lambda e: self._whitened(e, values))
            log.warning("loop edge %d-%d rejected: whitened error %.1f after optimisation (> %.1f); "
                        "it contradicts the odometry", worst.i, worst.j, self._whitened(worst, values),
                        self.reject_sigma)
            rejected.append(worst)
        error_before = graph.error(initial)
        error_after = graph.error(values)
        result = {i: values.atPose3(i).matrix() for i in poses}
        seconds = time.perf_counter() - started
        log.info("pose graph: %d vertices, %d edges (%d loop, %d rejected), error %.4g -> %.4g in %.3f s",
                 len(poses), len(edges), len(loops), len(rejected), error_before, error_after, seconds)
        return PoseGraphResult(result, error_before, error_after, rejected, seconds)

    def _build(self, poses, edges, fixed, fixed_sigmas) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        graph = gtsam.NonlinearFactorGraph()
        initial = gtsam.Values()
        for i, T in poses.items():
            initial.insert(i, _pose3(T))
        first = min(poses)
        graph.add(gtsam.NonlinearEqualityPose3(first, _pose3(poses[first])))
        fixed_noise = _sigmas(*fixed_sigmas)
        for i, T in fixed.items():
            graph.add(gtsam.PriorFactorPose3(i, _pose3(T), fixed_noise))
        noises = {"odometry": self.odometry_noise, "loop": self.robust_loop_noise,
                  "station": _sigmas(*self.station_sigmas)}
        for e in edges:
            noise = noises[e.kind]
            graph.add(gtsam.BetweenFactorPose3(e.i, e.j, _pose3(e.T_ij), noise))
        return graph, initial

    def _whitened(self, edge: Edge, values: gtsam.Values) -> float:
        """Norm of the loop edge's error in sigmas, before the robust kernel."""
        factor = gtsam.BetweenFactorPose3(edge.i, edge.j, _pose3(edge.T_ij), self.loop_noise)
        return float(np.linalg.norm(factor.whitenedError(values)))
