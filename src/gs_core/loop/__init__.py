"""Loop closure: detection by history/novel Gaussians, the GTSAM pose graph, Gaussian
updating and bin-wise bundle adjustment (the paper's Loop Closure section)."""
from .closure import LoopApplier, LoopClosureResult, LoopProposer
from .detection import LoopCandidate, LoopDetector, visible_gaussians
from .pose_graph import Edge, PoseGraph, PoseGraphResult, odometry_edges

__all__ = ["Edge", "LoopApplier", "LoopCandidate", "LoopClosureResult", "LoopDetector", "LoopProposer", "PoseGraph",
           "PoseGraphResult", "odometry_edges", "visible_gaussians"]
