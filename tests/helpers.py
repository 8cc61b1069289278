"""Small synthetic rig sequences for tests that must not depend on the simulator."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gs_core.frames import CameraImage, RigFrameData
from gs_core.rig import Rig, default_rig


def load_script(name: str):
    """scripts/<name>.py as a module (the scripts are not a package)."""
    import importlib.util
    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def synthetic_frames(rig: Rig, count: int = 4, seed: int = 0, with_truth: bool = True) -> list[RigFrameData]:
    rng = np.random.default_rng(seed)
    frames = []
    for index in range(count):
        images = {}
        for cam in rig.cameras:
            rgb = rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8)
            depth = rng.uniform(0.4, 6.0, (cam.height, cam.width)).astype(np.float32)
            depth[0, :5] = 0.0                     # a few missing readings
            images[cam.name] = CameraImage(rgb, depth)
        angle = np.deg2rad(3.0) * index
        truth = rig.rig_pose(np.eye(4), angle) if with_truth else None
        frames.append(RigFrameData(index, 1_700_000_000.0 + index / 30.0, angle, images, truth))
    return frames


def small_rig() -> Rig:
    return default_rig(64, 48)


# A SLAM configuration cheap enough for runs through the node suite in tests.
FAST_SLAM = {"threads": 1, "mapping": {"iterations": 2, "iterations_keyframe": 4, "refine_end_iterations": 20},
             "tracking": {"iterations": [10, 6], "scales": [0.5, 1.0]}}


def assert_same_map(replica_ply: Path, owner_ply: Path, min_gaussians: int = 1000) -> None:
    """A replica holds the owner's Gaussians: same count, parameters and anchors."""
    from gs_core.gaussian_map import GaussianMap
    replica, owner = GaussianMap.load_ply(replica_ply), GaussianMap.load_ply(owner_ply)
    assert len(replica) == len(owner) > min_gaussians, (len(replica), len(owner))
    for name in ("means", "log_scales", "colors", "opacity_logits"):
        np.testing.assert_allclose(getattr(replica, name).detach().numpy(), getattr(owner, name).detach().numpy(),
                                   atol=1e-6)
    np.testing.assert_array_equal(replica.anchor_frame.numpy(), owner.anchor_frame.numpy())


def anchor_depth_errors_m(gmap, rig: Rig, frames: list[RigFrameData], poses: dict[int, np.ndarray]) -> np.ndarray:
    """For each Gaussian, |its depth - the depth its anchor frame's camera measured there|,
    with the anchor frame at `poses` (the camera of the frame where it is smallest; inf
    where no camera of that frame sees it). A map whose Gaussians moved with their anchor
    frames' corrections (a loop closure's Gaussian updating) stays within a few millimetres
    of what it was built from; one left behind by its poses is off by the correction."""
    from gs_core.geometry import invert
    means = gmap.means.detach().cpu().numpy().astype(np.float64)
    anchors = gmap.anchor_frame.cpu().numpy()
    by_index = {f.index: f for f in frames}
    errors = np.full(len(means), np.inf)
    for k in np.unique(anchors):
        if int(k) not in poses or int(k) not in by_index:
            continue
        rows = np.flatnonzero(anchors == k)
        for cam in rig.cameras:
            T = invert(poses[int(k)] @ cam.T_base_cam)
            p = means[rows] @ T[:3, :3].T + T[:3, 3]
            z = np.where(p[:, 2] > 1e-3, p[:, 2], np.nan)
            with np.errstate(invalid="ignore"):
                u, v = np.rint(cam.fx * p[:, 0] / z + cam.cx), np.rint(cam.fy * p[:, 1] / z + cam.cy)
                inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
            depth = by_index[int(k)].images[cam.name].depth
            seen = np.zeros(len(rows))
            seen[inside] = depth[v[inside].astype(int), u[inside].astype(int)]
            error = np.where(inside & (seen > 0), np.abs(np.nan_to_num(z) - seen), np.inf)
            errors[rows] = np.minimum(errors[rows], error)
    return errors


def room_with_mapper(frames: int, width: int, height: int, cameras: tuple[str, ...] | None = None):
    """The simulated room's first frames, each frame's views, and an empty map with a bound
    Mapper under the default configuration: (source, frames, views, config, gmap, mapper)."""
    import torch
    from gs_core.config import SlamConfig
    from gs_core.gaussian_map import GaussianMap
    from gs_core.mapping import Mapper
    from gs_core.sources import simulated
    from gs_core.views import view_of
    source = simulated("room", 3.0, None, frames, width, height, 0)
    recorded = list(source.frames())
    config = SlamConfig()
    gmap = GaussianMap()
    mapper = Mapper(source.rig, config.mapping, config.densify, "cpu")
    mapper.bind(gmap)
    names = cameras or tuple(c.name for c in source.rig.cameras)
    views = [{n: view_of(source.rig.camera(n), f.images[n], torch.device("cpu")) for n in names} for f in recorded]
    return source, recorded, views, config, gmap, mapper


def refusal_without_blocking(call, error: type[Exception], within_s: float = 10.0) -> str:
    """The message of the `error` that call() raises; fails if it blocks (a FIFO read waits
    for a writer that never comes) or returns."""
    import threading
    outcome: list[str] = []

    def attempt():
        try:
            call()
        except error as exc:
            outcome.append(str(exc))

    worker = threading.Thread(target=attempt, daemon=True)
    worker.start()
    worker.join(within_s)
    assert not worker.is_alive(), f"{call} blocked"
    assert outcome, f"{call} raised no {error.__name__}"
    return outcome[0]
