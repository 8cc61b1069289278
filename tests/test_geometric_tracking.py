"""FrameTracker's default tracking (point-to-plane alignment of the rig's depth) against the
encoder, on the simulator's living room at 320x240, and the encoder's online scale."""
import dataclasses

import numpy as np
import pytest
import torch

from gs_core.config import SlamConfig
from gs_core.geometry import invert
from gs_core.pipeline import FrameTracker
from gs_core.sources import simulated


def pose_error(T_true, T_est):
    delta = invert(T_true) @ T_est
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    return np.linalg.norm(delta[:3, 3]), angle


def run(frames, config=None, encoder_scale=1.0):
    """Track every frame from the first (known) pose; (tracker, tracked poses, encoder poses)."""
    config = config or SlamConfig()
    source_rig = frames[0][0]
    tracker = FrameTracker(source_rig, config, torch.device("cpu"))
    tracked, encoder = [], []
    for rig, frame in frames:
        frame = dataclasses.replace(frame, motor_angle=frame.motor_angle * encoder_scale)
        result = tracker.track(frame, None, frame.T_world_rig_gt if not tracked else None)
        if not tracked:
            T_world_base = frame.T_world_rig_gt @ invert(rig.motor_transform(frame.motor_angle))
        tracked.append(result.T_world_rig)
        encoder.append(T_world_base @ rig.motor_transform(frame.motor_angle))
    return tracker, tracked, encoder


def sequence(noise, count):
    source = simulated("room", 3.0, noise, count, 320, 240, 0)
    return [(source.rig, frame) for frame in source.frames()]


@pytest.fixture(scope="module")
def noisy():
    return sequence("n1", 16)


def test_tracking_ends_nearer_the_truth_than_the_encoder_on_noisy_frames(noisy):
    _, tracked, encoder = run(noisy)
    errors = [(pose_error(frame.T_world_rig_gt, T)[0], pose_error(frame.T_world_rig_gt, E)[0])
              for (_, frame), T, E in zip(noisy[1:], tracked[1:], encoder[1:])]
    nearer = sum(after < before for after, before in errors)
    assert nearer >= 0.8 * len(errors), errors
    assert np.mean([a for a, _ in errors]) < 0.3 * np.mean([b for _, b in errors]), errors


def test_tracking_stays_with_an_exact_encoder_on_clean_frames():
    frames = sequence(None, 12)
    _, tracked, encoder = run(frames)
    for (_, frame), T, E in zip(frames, tracked, encoder):
        assert pose_error(frame.T_world_rig_gt, E)[0] < 1e-6       # the clean encoder is exact
        translation, angle = pose_error(frame.T_world_rig_gt, T)
        assert translation < 0.0005 and angle < 0.01, (frame.index, translation, angle)


def test_encoder_scale_estimate_converges_to_the_injected_error():
    frames = sequence("n1", 40)
    tracker, tracked, _ = run(frames, encoder_scale=1.005)
    # The encoder reads 1.005 x the true turn; the estimate maps readings back to the true turn.
    assert abs(1.0 / tracker.predictor.scale - 1.005) < 0.0005, tracker.predictor.scale
    translation, angle = pose_error(frames[-1][1].T_world_rig_gt, tracked[-1])
    assert translation < 0.002 and angle < 0.05, (translation, angle)


def test_without_the_scale_estimate_it_stays_at_one():
    """The estimate is what moves: switched off, the predictor keeps the encoder's scale."""
    config = SlamConfig()
    config.tracking.encoder_scale_estimate = False
    tracker, _, _ = run(sequence(None, 6), config, encoder_scale=1.005)
    assert tracker.predictor.scale == 1.0


def test_the_papers_render_and_compare_stays_selectable():
    from gs_core.slam import RigSlam
    source = simulated("room", 3.0, "n1", 3, 160, 120, 0)
    config = SlamConfig.from_dict({"tracking": {"method": "render", "iterations": [10, 6], "scales": [0.5, 1.0]},
                                   "mapping": {"iterations": 2, "iterations_keyframe": 2}, "loop": {"enabled": False}})
    slam = RigSlam(source.rig, config)
    assert slam.frontend.geometric is None
    frames = list(source.frames())
    results = [slam.process(f, f.T_world_rig_gt if i == 0 else None) for i, f in enumerate(frames)]
    for frame, result in zip(frames[1:], results[1:]):
        assert result.tracking is not None and result.tracking.iterations > 0
        assert np.isfinite(result.tracking.loss_end)      # Adam on the render loss ran
        translation, angle = pose_error(frame.T_world_rig_gt, result.T_world_rig)
        assert translation < 0.01 and angle < 0.5, (translation, angle)


def test_unknown_method_is_refused():
    config = SlamConfig()
    config.tracking.method = "icp"
    with pytest.raises(ValueError, match="tracking.method"):
        FrameTracker(simulated("room", 3.0, None, 1, 64, 48, 0).rig, config, torch.device("cpu"))


def test_novel_references_leave_out_frames_older_than_tau_t():
    """`icp_references: novel` (the paper's timestamp split): a frame a turn later aligns only
    to frames within tau_t of it; "all" lets it reach back to the first turn."""
    from gs_core.geometric_tracking import ReferenceSet, RigDepthFrame
    from gs_core.geometry import make_transform, rotation_about_axis

    def pose(deg):
        return make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(deg)), np.zeros(3))

    config = SlamConfig().tracking
    chosen = {}
    for max_age in (0, 60):
        references = ReferenceSet(config, max_age)
        for index in range(0, 125):
            references.add(RigDepthFrame(index, pose(3.0 * index), {}, config))
        chosen[max_age] = [k.index for k in references.select(pose(3.0 * 125), 125)]
    assert min(chosen[0]) < 10                        # 375 degrees = the first turn's 15 degrees
    assert all(125 - index <= 60 for index in chosen[60])


def test_references_keep_a_later_stations_frames_that_turn_as_an_earlier_one_did():
    """A frame is near a kept one only if it is near that one both in rotation and in
    translation: a second station, 1.5 m away, turning through the same angles keeps as many
    frames as the first."""
    from gs_core.geometric_tracking import ReferenceSet, RigDepthFrame
    from gs_core.geometry import make_transform, rotation_about_axis

    def pose(deg, x):
        return make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(deg)), [x, 0.0, 0.0])

    config = SlamConfig().tracking
    references = ReferenceSet(config, spacing_deg=10.0)
    for index in range(120):
        references.add(RigDepthFrame(index, pose(3.0 * index, 0.0), {}, config))
    first = len(references.keyframes)
    for index in range(120, 240):
        references.add(RigDepthFrame(index, pose(3.0 * index, 1.5), {}, config))
    assert first == 30 and len(references.keyframes) == 2 * first      # every 12 degrees (3-degree steps)
    references.add(RigDepthFrame(240, pose(1.0, 0.01), {}, config))        # near frame 0 in both
    assert len(references.keyframes) == 2 * first


@pytest.mark.parametrize("association", ["bilinear", "nearest"])
def test_compiled_normal_equations_match_the_torch_rule(noisy, association):
    """The kernel (raster/icp_kernel.cpp) against the torch specification, from a pose a few
    millimetres and a tenth of a degree off: the same pairs, H, g and cost to float32's
    precision, and the same tracked pose."""
    from gs_core.geometric_tracking import GeometricTracker, RigDepthFrame, _icp_module
    from gs_core.views import frame_views
    assert _icp_module() is not None, "the compiled kernels are not built (make setup)"
    config = SlamConfig()
    rig, first = noisy[0]
    _, second = noisy[3]
    views = [frame_views(rig, f, torch.device("cpu"), config.densify.max_depth, list(rig.camera_names))
             for f in (first, second)]
    reference = RigDepthFrame(0, first.T_world_rig_gt, views[0], config.tracking)
    current = RigDepthFrame(3, second.T_world_rig_gt, views[1], config.tracking)
    T = second.T_world_rig_gt.copy()
    T[:3, 3] += [0.003, -0.002, 0.001]
    results = {}
    for solver in ("auto", "torch"):
        c = dataclasses.replace(config.tracking, icp_normal_equations=solver, icp_association=association)
        tracker = GeometricTracker(rig, c)
        now = current.geometry(1)
        selected = {name: now[name].selected() for name in tracker.camera_names}
        normal = tracker._normal_equations(now, selected, [reference.geometry(1)], [reference], T)
        tracked = tracker.track(current, [reference], T)
        results[solver] = normal, tracked.T_world_rig
    (kernel, T_kernel), (spec, T_spec) = results["auto"], results["torch"]
    assert spec.pixels > 10000
    assert abs(kernel.pixels - spec.pixels) <= 1e-3 * spec.pixels
    assert np.allclose(kernel.H, spec.H, rtol=2e-3, atol=1e-3 * np.abs(spec.H).max())
    assert np.allclose(kernel.g, spec.g, rtol=2e-3, atol=2e-3 * np.abs(spec.g).max())
    assert kernel.cost == pytest.approx(spec.cost, rel=2e-3)
    translation, angle = pose_error(T_spec, T_kernel)
    assert translation < 2e-5 and angle < 2e-3
