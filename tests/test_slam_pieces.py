"""Keyframe selection, configuration, densification and the offline run's outputs."""

import numpy as np
import pytest
import torch

from gs_core.config import ConfigError, SlamConfig, baseline_splatam_like
from gs_core.frames import CameraImage, RigFrameData
from gs_core.gaussian_map import GaussianMap
from gs_core.keyframes import KeyframeDatabase
from gs_core.mapping import Mapper
from gs_core.rig import default_rig
from gs_core.slam import RigSlam
from gs_core.tracking import PosePredictor
from gs_core.views import View, downsample, view_of
from tests.helpers import room_with_mapper, synthetic_frames

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_config_defaults_are_the_papers_and_yaml_overrides_are_checked(tmp_path):
    config = SlamConfig()
    assert (config.keyframes.every, config.loop.tau_t, config.loop.tau_r, config.loop.tau_ssim) == (5, 60, 0.8, 25.0)
    assert config.mapping.lambda_side == 0.5 and config.tracking.silhouette_threshold == 0.99
    path = tmp_path / "cfg.yaml"
    path.write_text("mapping:\n  lambda_side: 0.4\ntracking:\n  prior: last\n")
    loaded = SlamConfig.load(path)
    assert loaded.mapping.lambda_side == 0.4 and loaded.tracking.prior == "last"
    assert loaded.mapping.iterations == config.mapping.iterations
    path.write_text("mapping:\n  lamda_side: 0.4\n")
    with pytest.raises(ConfigError, match="mapping.lamda_side"):
        SlamConfig.load(path)
    path.write_text("loop:\n  tau_t: fast\n")
    with pytest.raises(ConfigError, match="loop.tau_t"):
        SlamConfig.load(path)
    baseline = baseline_splatam_like()
    assert baseline.tracking.cameras == ["mid"] and not baseline.tracking.use_motor_prior
    assert baseline.mapping.cameras == ["mid"] and not baseline.loop.timestamps and not baseline.loop.enabled


def test_a_mid_only_configuration_densifies_only_the_middle_camera():
    rig = default_rig(160, 120)          # splats stay below mapping.max_scale and survive pruning
    frame = synthetic_frames(rig, 1)[0]
    config = baseline_splatam_like()
    config.mapping.iterations_keyframe = 0           # count what densification added
    slam = RigSlam(rig, config)
    slam.process(frame, frame.T_world_rig_gt)
    valid = int(((frame.images["mid"].depth > 0)[1::2, 1::2]).sum())   # densify.subsample 2
    assert len(slam.map) == valid
    with pytest.raises(ValueError, match="mapping.cameras"):
        RigSlam(rig, SlamConfig.from_dict({"mapping": {"cameras": ["left"]}}))


def test_every_fifth_frame_is_a_keyframe_and_the_middle_one_joins_the_rand_list():
    rig = default_rig(32, 24)
    database = KeyframeDatabase(rig, SlamConfig().keyframes)
    kinds = [database.add(frame, np.eye(4)) for frame in synthetic_frames(rig, 11)]
    assert [i for i, k in enumerate(kinds) if k == "keyframe"] == [0, 5, 10]
    assert [i for i, k in enumerate(kinds) if k == "rand"] == [2, 7]    # round(5 / 2) = 2 after each keyframe
    assert set(database.keyframes[1].frame.images) == {"up", "mid", "down"}
    assert set(database.rand_list[0].frame.images) == {"mid"}


def test_overlap_sees_the_same_view_and_not_the_opposite_one():
    rig = default_rig(32, 24)
    database = KeyframeDatabase(rig, SlamConfig().keyframes)
    frame = synthetic_frames(rig, 1)[0]
    database.add(frame, np.eye(4))
    points = database.sample_points(frame, np.eye(4), stride=4)
    assert database.overlap(points, database.keyframes[0]) > 0.95
    turned = rig.motor_transform(np.pi)
    behind = RigFrameData(5, 1.0, np.pi, frame.images)
    database.add(behind, turned)
    assert database.overlap(points, database.keyframes[1]) < 0.05
    assert database.choose(points, 99, 0.2, True, "keyframe").index == 0
    assert database.choose(points, 99, 0.2, False, "keyframe").index == 5


def _plane_view(camera, depth=2.0):
    color = torch.rand(camera.height, camera.width, 3)
    return View(camera, color, torch.full((camera.height, camera.width), depth))


def test_densification_adds_gaussians_only_where_the_map_is_thin():
    rig = default_rig(32, 24)
    cam = rig.camera("mid")
    config = SlamConfig()
    config.densify.subsample = 1
    gmap = GaussianMap()
    mapper = Mapper(rig, config.mapping, config.densify, backend="reference")
    mapper.bind(gmap)
    view = _plane_view(cam)
    first = mapper.densify(gmap, {"mid": view}, np.eye(4), 0, 0.0)
    assert first == cam.width * cam.height
    again = mapper.densify(gmap, {"mid": view}, np.eye(4), 1, 0.1)
    assert again < 0.1 * first                      # the plane is already covered
    # Half the image sees a nearer surface than the map: Gaussians go there, not elsewhere.
    nearer = _plane_view(cam)
    nearer.depth[:, : cam.width // 2] = 1.0
    before = len(gmap)
    added = mapper.densify(gmap, {"mid": nearer}, np.eye(4), 2, 0.2)
    assert added >= 0.8 * cam.height * cam.width // 2
    new = gmap.anchor_frame == 2
    assert int(new.sum()) == added and len(gmap) == before + added
    # the camera looks along the base x axis: the new Gaussians lie on the nearer plane
    plane_x = 1.0 + cam.T_base_cam[0, 3]
    assert torch.allclose(gmap.means.detach()[new][:, 0], torch.tensor(plane_x, dtype=torch.float32), atol=0.01)


def test_motor_prior_predicts_the_next_pose_from_the_encoder_angle():
    rig = default_rig(32, 24)
    predictor = PosePredictor(rig, SlamConfig().tracking)
    T0 = np.eye(4)
    T0[:3, 3] = [1.0, 2.0, 1.2]
    predictor.start(T0, 0.3)
    predictor.record(T0, 0.3)
    expected = T0 @ np.linalg.inv(rig.motor_transform(0.3)) @ rig.motor_transform(0.35)
    np.testing.assert_allclose(predictor.predict(0.35), expected, atol=1e-12)
    # A tracked correction carries over to the next prediction ("last") ...
    config = SlamConfig().tracking
    config.prior = "last"
    predictor = PosePredictor(rig, config)
    predictor.start(T0, 0.0)
    shifted = T0.copy()
    shifted[0, 3] += 0.01
    predictor.record(shifted, 0.0)
    assert predictor.predict(0.1)[0, 3] == pytest.approx((T0 @ rig.motor_transform(0.1))[0, 3] + 0.01)
    # ... unless it strays beyond the gate from the encoder: then the bare prior is used.
    far = T0.copy()
    far[0, 3] += 10 * config.prior_sigma_translation * config.prior_gate
    predictor.record(far, 0.0)
    np.testing.assert_allclose(predictor.predict(0.1), T0 @ rig.motor_transform(0.1), atol=1e-12)
    assert predictor.gated == 1
    # ... and an unknown angle falls back to constant velocity of the pose.
    assert np.allclose(predictor.predict(float("nan")), far @ np.linalg.inv(shifted) @ far)


def test_pyramid_level_keeps_pixel_centres_and_drops_depth_edges():
    cam = default_rig(32, 24).camera("mid")
    depth = np.full((24, 32), 2.0, np.float32)
    depth[:, 15:] = 4.0                              # an edge inside the box of columns 14..15
    view = view_of(cam, CameraImage(np.zeros((24, 32, 3), np.uint8), depth), torch.device("cpu"))
    half = downsample(view, 2)
    assert half.camera.width == 16 and half.camera.cx == pytest.approx((cam.cx + 0.5) / 2 - 0.5)
    assert float(half.depth[0, 7]) == 0.0           # straddles the edge: missing
    assert float(half.depth[0, 6]) == pytest.approx(2.0) and float(half.depth[0, 8]) == pytest.approx(4.0)


def test_bad_frames_are_skipped_with_a_counted_reason():
    rig = default_rig(32, 24)
    config = SlamConfig()
    config.backend = "reference"
    config.mapping.iterations = config.mapping.iterations_keyframe = 1
    config.tracking.iterations, config.tracking.scales = [1], [1.0]
    slam = RigSlam(rig, config)
    good = synthetic_frames(rig, 3)
    assert slam.process(good[0]) is not None
    no_depth = RigFrameData(1, 1.0, 0.0, {n: CameraImage(i.rgb, np.zeros_like(i.depth))
                                           for n, i in good[1].images.items()})
    nan_depth = RigFrameData(1, 1.0, 0.0, {n: CameraImage(i.rgb, np.full_like(i.depth, np.nan))
                                            for n, i in good[1].images.items()})
    missing = RigFrameData(1, 1.0, 0.0, {"up": good[1].images["up"]})
    for frame in (no_depth, nan_depth, missing):
        assert slam.process(frame) is None
    assert slam.process(good[0]) is None            # out of order
    assert dict(slam.skipped) == {"no_depth": 2, "missing_camera": 1, "out_of_order": 1}
    assert slam.process(good[2]) is not None        # and the run goes on
    assert sorted(slam.poses) == [0, 2]


def test_mapping_lowers_the_mapping_loss():
    from gs_core.mapping import frame_target
    _, (frame,), (views,), config, gmap, mapper = room_with_mapper(1, 64, 48)
    mapper.densify(gmap, views, frame.T_world_rig_gt, 0, frame.timestamp)
    with torch.no_grad():       # colours off by up to +-0.1: something for mapping to fix
        gmap.colors.add_(0.2 * torch.rand(gmap.colors.shape, generator=torch.Generator().manual_seed(0)) - 0.1)
    losses = mapper.optimise(gmap, [frame_target(views, frame.T_world_rig_gt, config.mapping.lambda_side)], 15)
    assert losses[-1] < 0.8 * losses[0], losses


@pytest.mark.parametrize("share, iterations, expected", [
    (0, 4, [4, 4, 4, 4]),      # every target every iteration (the paper's schedule)
    (1, 6, [6, 2, 2, 2]),      # one other target a step, in turn
    (2, 3, [3, 2, 2, 2]),
    (1, 2, [2, 2, 1, 1]),      # too few steps for one a step: each still renders once
    (5, 2, [2, 2, 2, 2]),      # more than there are: all
])
def test_targets_per_iteration_takes_the_others_in_turn_and_each_at_least_once(monkeypatch, share, iterations,
                                                                                expected):
    import gs_core.mapping as mapping
    from gs_core.mapping import MappingTarget
    _, (frame,), (views,), config, gmap, mapper = room_with_mapper(1, 48, 36, cameras=("mid",))
    mapper.densify(gmap, views, frame.T_world_rig_gt, 0, frame.timestamp)
    mapper.config.targets_per_iteration = share
    targets = [MappingTarget([views["mid"]], frame.T_world_rig_gt.copy(), [1.0]) for _ in range(4)]
    rendered = []
    real_render = mapping.render

    def counting(gaussians, cameras, T_world_rig, **kwargs):
        rendered.append(next(i for i, t in enumerate(targets) if t.T_world_rig is T_world_rig))
        return real_render(gaussians, cameras, T_world_rig, **kwargs)

    monkeypatch.setattr(mapping, "render", counting)
    losses = mapper.optimise(gmap, targets, iterations)
    assert len(losses) == iterations
    assert [rendered.count(i) for i in range(4)] == expected


def test_a_target_with_trainable_gaussians_renders_all_and_changes_only_those():
    """The anti-forgetting rule with forgetting_render 'all': history Gaussians occlude and
    blend as usual but keep their parameters; only the trainable (novel) ones move."""
    from gs_core.mapping import MappingTarget
    _, (frame,), (views,), _, gmap, mapper = room_with_mapper(1, 64, 48, cameras=("mid",))
    view = views["mid"]
    mapper.densify(gmap, views, frame.T_world_rig_gt, 0, frame.timestamp)
    with torch.no_grad():
        gmap.colors.add_(0.2 * torch.rand(gmap.colors.shape, generator=torch.Generator().manual_seed(0)) - 0.1)
        gmap.colors.clamp_(0.0, 1.0)          # as mapping keeps them
    trainable = torch.zeros(len(gmap), dtype=torch.bool)
    trainable[::2] = True
    before = {name: p.detach().clone() for name, p in gmap.parameters().items()}
    losses = mapper.optimise(gmap, [MappingTarget([view], frame.T_world_rig_gt, [1.0], trainable=trainable)], 10)
    assert losses[-1] < losses[0]
    for name, p in gmap.parameters().items():
        assert torch.equal(p.detach()[~trainable], before[name][~trainable]), name
    assert not torch.equal(gmap.colors.detach()[trainable], before["colors"][trainable])


def test_detail_densification_back_projects_every_pixel_where_the_colour_changes_fast():
    from gs_core.config import DensifyConfig
    from gs_core.mapping import sample_grids
    rig = default_rig(32, 24)
    color = torch.zeros(24, 32, 3)
    color[:, 16:] = 1.0                               # one vertical edge between columns 15 and 16
    view = View(rig.camera("mid"), color, torch.full((24, 32), 2.0))
    (coarse, k), = sample_grids(view, DensifyConfig(subsample=2, detail_gradient=0.0))   # the paper's grid
    assert k == 2.0 and int(coarse.sum()) == 12 * 16
    (coarse, k), (fine, one) = sample_grids(view, DensifyConfig(subsample=2, detail_gradient=0.1))
    assert (k, one) == (2.0, 1.0)
    assert bool(fine[:, 14:17].all()) and int(fine.sum()) == 24 * 3      # the edge and its neighbours
    assert not bool((coarse & fine).any()) and int(coarse.sum()) == 12 * 16 - 12      # grid column 15 gone


def test_residual_densification_adds_one_pixel_splats_where_the_map_has_the_surface_but_not_its_texture():
    rig = default_rig(32, 24)
    cam = rig.camera("mid")
    config = SlamConfig()
    config.densify.detail_gradient = 0.0
    config.densify.residual_threshold = 0.1
    gmap = GaussianMap()
    mapper = Mapper(rig, config.mapping, config.densify, backend="reference")
    mapper.bind(gmap)
    plain = View(cam, torch.full((24, 32, 3), 0.5), torch.full((24, 32), 2.0))
    mapper.densify(gmap, {"mid": plain}, np.eye(4), 0, 0.0)        # 2-pixel splats, one grey
    observed = View(cam, plain.color.clone(), plain.depth.clone())
    stripes = torch.arange(32) % 2 == 0
    observed.color[:, stripes] = 0.9                                # texture finer than the splats ...
    observed.depth[12:, :] = 1.5                                    # ... and, below, a surface the map lacks
    before = len(gmap)
    added = mapper.densify_residual(gmap, {"mid": observed}, np.eye(4), 7, 0.7, limit=10_000)
    new = gmap.anchor_frame == 7
    assert added > 0 and int(new.sum()) == added and len(gmap) == before + added
    # only on the plane the map has (not on the nearer surface below), one pixel wide, and
    # with the observed colour of the stripes it missed
    plane_x = 2.0 + cam.T_base_cam[0, 3]
    assert torch.allclose(gmap.means.detach()[new][:, 0], torch.tensor(plane_x, dtype=torch.float32), atol=0.01)
    assert torch.allclose(gmap.log_scales.detach()[new].exp(), torch.tensor(2.0 / (0.5 * (cam.fx + cam.fy))), rtol=1e-4)
    assert torch.allclose(gmap.colors.detach()[new], torch.tensor(0.9))
    assert 0.6 * 12 * 16 <= added <= 12 * 16                         # the top half's stripes, less the rim
    # a limit the view's pixels would pass adds nothing
    assert mapper.densify_residual(gmap, {"mid": observed}, np.eye(4), 8, 0.8, limit=added // 2) == 0
