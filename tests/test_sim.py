"""The rig simulator: projection and depth exactness, multi-view consistency, noise, determinism."""
from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np
import pytest

from gs_core.geometry import invert, make_transform, rotation_about_axis
from gs_core.rig import CameraModel, default_rig
from gs_core.sim import RigSimulator, SimConfig
from gs_core.sim import noise
from gs_core.sim import textures as tex
from gs_core.sim.renderer import SceneRenderer
from gs_core.sim.scenes import Material, SceneBuilder

W, H = 160, 120


@pytest.fixture(scope="module", params=["room", "office"])
def clean(request):
    with RigSimulator(SimConfig(scene=request.param, width=W, height=H, frames=3)) as sim:
        yield sim, [sim.frame(i) for i in range(3)]


@pytest.fixture(scope="module")
def noisy():
    with RigSimulator(SimConfig(scene="room", noise="n1", width=W, height=H, frames=3, seed=7)) as sim:
        yield sim, [sim.frame(i) for i in range(3)]


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u0 = np.clip(np.floor(u).astype(int), 0, image.shape[1] - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, image.shape[0] - 2)
    a, b = (u - u0), (v - v0)
    if image.ndim == 3:
        a, b = a[:, None], b[:, None]
    return ((1 - a) * (1 - b) * image[v0, u0] + a * (1 - b) * image[v0, u0 + 1]
            + (1 - a) * b * image[v0 + 1, u0] + a * b * image[v0 + 1, u0 + 1])


def reproject(src, T_world_src, dst, T_world_dst, K):
    """Carry every valid pixel of `src` into `dst` through the poses; compare depth and colour.

    The destination depth is interpolated as inverse depth, which is affine in the image
    over a plane, so on a single surface the comparison is exact up to rendering error;
    pixels whose four destination neighbours are not on one surface are left out, and
    colour is compared only where the point is seen in `dst` (not hidden behind another).
    """
    v, u = np.nonzero(src.depth > 0)
    z = src.depth[v, u].astype(np.float64)
    rays = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)
    points = invert(T_world_dst) @ T_world_src @ np.vstack([rays * z, np.ones_like(z)])
    z_dst = points[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pu, pv = (K @ (points[:3] / z_dst))[:2]
    inside = (z_dst > 0.05) & (pu >= 0) & (pu <= W - 1) & (pv >= 0) & (pv <= H - 1)
    v, u, pu, pv, z_dst = (a[inside] for a in (v, u, pu, pv, z_dst))
    u0, v0 = np.minimum(pu.astype(int), W - 2), np.minimum(pv.astype(int), H - 2)
    corners = np.stack([dst.depth[v0, u0], dst.depth[v0, u0 + 1], dst.depth[v0 + 1, u0], dst.depth[v0 + 1, u0 + 1]])
    one_surface = (corners.min(0) > 0) & (corners.max(0) < 1.01 * corners.min(0))
    v, u, pu, pv, z_dst = (a[one_surface] for a in (v, u, pu, pv, z_dst))
    with np.errstate(divide="ignore"):
        inverse_depth = np.where(dst.depth > 0, 1.0 / dst.depth, 0.0)
    depth_error = np.abs(1.0 / _bilinear(inverse_depth, pu, pv) - z_dst)
    seen = depth_error < 0.01
    colour_error = np.abs(_bilinear(dst.rgb.astype(np.float64), pu[seen], pv[seen])
                          - src.rgb[v[seen], u[seen]].astype(np.float64))
    return {"inside": inside.mean(), "depth": np.median(depth_error), "colour": np.median(colour_error),
            "compared": seen.sum()}


def _camera_pose(sim, frame, name):
    return frame.T_world_rig_gt @ sim.rig.camera(name).T_base_cam


@pytest.mark.parametrize("src,dst", [("up", "mid"), ("down", "mid")])
def test_neighbouring_cameras_agree_in_depth_and_colour(clean, src, dst):
    sim, frames = clean
    frame = frames[0]
    result = reproject(frame.images[src], _camera_pose(sim, frame, src),
                       frame.images[dst], _camera_pose(sim, frame, dst), sim.rig.camera(dst).K)
    assert result["inside"] > 0.05, "cameras must overlap"
    assert result["compared"] > 200
    assert result["depth"] < 0.001
    assert result["colour"] < 4


def test_a_camera_agrees_with_itself_across_frames(clean):
    sim, frames = clean
    for name in ("up", "mid", "down"):
        result = reproject(frames[0].images[name], _camera_pose(sim, frames[0], name),
                           frames[2].images[name], _camera_pose(sim, frames[2], name), sim.rig.camera(name).K)
        assert result["inside"] > 0.5
        assert result["depth"] < 0.001
        assert result["colour"] < 4


def test_reprojection_check_detects_a_wrong_pose(clean):
    sim, frames = clean
    frame = frames[0]
    wrong = _camera_pose(sim, frame, "mid") @ make_transform(rotation_about_axis([0, 1, 0], math.radians(1.0)),
                                                             [0.01, 0, 0])
    result = reproject(frame.images["up"], _camera_pose(sim, frame, "up"),
                       frame.images["mid"], wrong, sim.rig.camera("mid").K)
    assert result["depth"] > 0.003


def test_shading_is_view_independent(clean):
    """From a viewpoint 0.6 m away and turned 25 degrees, every surface keeps its colour."""
    sim, _ = clean
    cam = sim.rig.camera("mid")
    T_a = sim.T_world_base @ cam.T_base_cam
    T_b = sim.T_world_base @ make_transform(rotation_about_axis([0, 0, 1], math.radians(25.0)),
                                            [0.0, -0.6, 0.0]) @ cam.T_base_cam
    result = reproject(sim.render(cam, T_a), T_a, sim.render(cam, T_b), T_b, cam.K)
    assert result["compared"] > 0.5 * W * H
    assert result["depth"] < 0.001
    assert result["colour"] < 1.5


def test_ground_truth_pose_reproduces_the_clean_images(clean):
    sim, frames = clean
    for frame in frames:
        for cam in sim.rig.cameras:
            image = sim.render(cam, frame.T_world_rig_gt @ cam.T_base_cam)
            assert np.array_equal(image.rgb, frame.images[cam.name].rgb)
            assert np.array_equal(image.depth, frame.images[cam.name].depth)
        nominal = sim.T_world_base @ sim.rig.motor_transform(frame.motor_angle)
        np.testing.assert_allclose(frame.T_world_rig_gt, nominal, atol=1e-12)


def test_rendering_works_from_another_thread(clean):
    """The GL context is made current per call, so a worker thread (a ROS node's) gets the same images."""
    sim, frames = clean
    result = {}
    worker = threading.Thread(target=lambda: result.update(frame=sim.frame(0)))
    worker.start()
    worker.join()
    for name, image in frames[0].images.items():
        assert np.array_equal(result["frame"].images[name].rgb, image.rgb)
        assert np.array_equal(result["frame"].images[name].depth, image.depth)


def test_frame_metadata(clean):
    sim, frames = clean
    for i, frame in enumerate(frames):
        assert frame.index == i
        assert frame.timestamp == pytest.approx(1700000000.0 + i / 30.0)
        assert frame.motor_angle == pytest.approx(math.radians(3.0 * i))
        assert set(frame.images) == {"up", "mid", "down"}
        for image in frame.images.values():
            assert image.rgb.shape == (H, W, 3) and image.rgb.dtype == np.uint8
            assert image.depth.shape == (H, W) and image.depth.dtype == np.float32
            # Textured, not a blank render.
            assert image.rgb.std() > 10


def _slanted_plane_scene():
    builder = SceneBuilder({"plain": tex.plain})
    normal = np.array([0.4, 0.6, -1.0]) / np.linalg.norm([0.4, 0.6, -1.0])
    t1 = np.cross(normal, [0.0, 1.0, 0.0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(normal, t1)
    centre = np.array([0.0, 0.0, 2.0])
    builder.quad(centre - 40 * t1 - 40 * t2, 80 * t1, 80 * t2, Material("plain"))
    return builder.build("plane", lights=(), ambient=1.0, T_world_base=np.eye(4)), normal, centre


def test_depth_is_exact_camera_z_for_any_intrinsics():
    """An off-centre principal point and fx != fy: depth must match the analytic plane per pixel."""
    scene, normal, centre = _slanted_plane_scene()
    K = np.array([[130.0, 0.0, 71.3], [0.0, 118.0, 64.8], [0.0, 0.0, 1.0]])
    camera = CameraModel("test", W, H, K, np.eye(4))
    T_world_cam = make_transform(rotation_about_axis([0.2, 1.0, 0.1], 0.3), [0.1, -0.2, 0.3])
    renderer = SceneRenderer(scene)
    try:
        _, depth = renderer.render(camera, T_world_cam)
    finally:
        renderer.release()
    # The plane in the camera frame: n_c . X = d_c; pixel (u, v) looks along K^-1 (u, v, 1).
    n_c = T_world_cam[:3, :3].T @ normal
    d_c = n_c @ (invert(T_world_cam) @ np.append(centre, 1.0))[:3]
    v, u = np.mgrid[0:H, 0:W]
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    expected = (d_c / (n_c @ rays)).reshape(H, W)
    assert expected.min() > 0.5 and np.ptp(expected) > 1.0, "the plane must be slanted in view"
    assert np.abs(depth - expected).max() < 2e-4


def test_pictures_hang_upright_and_unmirrored():
    """A texture's first row is the top of its quad, its first column the left, as seen in the image."""
    image = np.zeros((tex.TEX_SIZE, tex.TEX_SIZE, 3), np.uint8)
    image[: tex.TEX_SIZE // 2] = (255, 0, 0)
    image[tex.TEX_SIZE // 2:, : tex.TEX_SIZE // 2] = (0, 255, 0)
    image[tex.TEX_SIZE // 2:, tex.TEX_SIZE // 2:] = (0, 0, 255)
    builder = SceneBuilder({"marker": lambda: image})
    # Facing a camera at the origin that looks along +z (optical frame: x right, y down).
    builder.quad([-2.0, -2.0, 2.0], [4.0, 0.0, 0.0], [0.0, 4.0, 0.0], Material("marker"))
    scene = builder.build("marker", lights=(), ambient=1.0, T_world_base=np.eye(4))
    K = np.array([[100.0, 0.0, (W - 1) / 2], [0.0, 100.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
    renderer = SceneRenderer(scene)
    try:
        rgb, _ = renderer.render(CameraModel("test", W, H, K, np.eye(4)), np.eye(4))
    finally:
        renderer.release()
    assert np.argmax(rgb[H // 4, W // 2]) == 0       # top: red
    assert np.argmax(rgb[3 * H // 4, W // 4]) == 1   # bottom left: green
    assert np.argmax(rgb[3 * H // 4, 3 * W // 4]) == 2


@pytest.mark.parametrize("scene", ["room", "office"])
def test_every_view_of_a_turn_sees_the_closed_room_from_afar(scene):
    with RigSimulator(SimConfig(scene=scene, width=80, height=60, deg_per_frame=30.0, frames=12)) as sim:
        frames = list(sim.frames())
        assert len(frames) == 12
        for frame in frames:
            for image in frame.images.values():
                assert image.depth.min() > 0.5, "no holes (the room is closed) and nothing too close"
                assert image.depth.max() < 8.0


def test_default_sequence_turns_past_a_full_circle():
    for deg in (2.0, 3.0, 4.0):
        n = SimConfig(deg_per_frame=deg).num_frames
        assert (n - 1) * deg > 360.0
        assert (n - 2) * deg < 370.0, "not needlessly long"
    assert SimConfig(frames=5).num_frames == 5


def test_config_rejects_unknown_names():
    with pytest.raises(ValueError, match="scene"):
        SimConfig(scene="kitchen")
    with pytest.raises(ValueError, match="noise"):
        SimConfig(noise="n2")
    with pytest.raises(ValueError, match="deg_per_frame"):
        SimConfig(deg_per_frame=0.0)


def test_n1_true_poses_wobble_about_the_nominal_ones(noisy):
    sim, frames = noisy
    for i, frame in enumerate(frames):
        assert frame.motor_angle == pytest.approx(math.radians(3.0 * i)), "the encoder stays nominal"
        nominal = sim.T_world_base @ sim.rig.motor_transform(frame.motor_angle)
        delta = invert(nominal) @ frame.T_world_rig_gt
        angle_deg = math.degrees(math.acos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
        assert 0.03 < angle_deg < 0.5
        shift = np.linalg.norm((delta @ np.append(sim.rig.camera("mid").T_base_cam[:3, 3], 1.0))[:3]
                               - sim.rig.camera("mid").T_base_cam[:3, 3])
        # A displaced axis moves the cameras little at small angles, hence the loose lower bound.
        assert 1e-6 < shift < 0.01


def test_n1_axis_perturbation_has_the_stated_magnitudes():
    rig = default_rig(W, H)
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = noise.perturbed_motor_transform(rig, math.pi / 2, rng)
        rot, translation = T[:3, :3], T[:3, 3]
        angle = math.acos(np.clip((np.trace(rot) - 1) / 2, -1, 1))
        axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
        axis /= np.linalg.norm(axis)
        # A point on the turning line: T maps it to itself, so (I - R) p = t.
        point = np.linalg.lstsq(np.eye(3) - rot, translation, rcond=None)[0]
        offset = np.linalg.norm(point - (point @ axis) * axis)
        assert 0.05 - 1e-9 <= abs(math.degrees(angle) - 90.0) <= 0.1 + 1e-9
        assert 0.1 - 1e-6 <= math.degrees(math.acos(axis[2])) <= 0.3 + 1e-6
        assert 0.001 - 1e-6 <= offset <= 0.003 + 1e-6


def test_n1_images_are_noisy_renders_of_the_true_pose(noisy):
    sim, frames = noisy
    frame = frames[1]
    for cam in sim.rig.cameras:
        image = frame.images[cam.name]
        truth = sim.render(cam, frame.T_world_rig_gt @ cam.T_base_cam)
        nominal = sim.render(cam, sim.T_world_base @ sim.rig.motor_transform(frame.motor_angle) @ cam.T_base_cam)
        missing = (image.depth == 0).mean()
        assert 0.001 < missing < 0.2
        valid = image.depth > 0
        depth_error = np.abs(image.depth[valid] - truth.depth[valid])
        assert 0.0005 < np.median(depth_error) < 0.02
        colour_error = np.abs(image.rgb.astype(int) - truth.rgb.astype(int)).mean()
        assert 0.5 < colour_error < 5.0
        assert colour_error < np.abs(image.rgb.astype(int) - nominal.rgb.astype(int)).mean()


def test_n1_noise_grows_with_depth(noisy):
    sim, frames = noisy
    frame = frames[0]
    near, far = [], []
    for cam in sim.rig.cameras:
        truth = sim.render(cam, frame.T_world_rig_gt @ cam.T_base_cam).depth
        noisy_depth = frame.images[cam.name].depth
        valid = noisy_depth > 0
        error = np.abs(noisy_depth - truth)[valid]
        near.append(error[truth[valid] < 1.5])
        far.append(error[truth[valid] > 2.5])
    assert np.median(np.concatenate(far)) > 2 * np.median(np.concatenate(near))


def test_same_seed_same_data_other_seed_other_noise(noisy):
    _, frames = noisy
    config = SimConfig(scene="room", noise="n1", width=W, height=H, frames=3, seed=7)
    with RigSimulator(config) as again:
        repeat = again.frame(1)
    with RigSimulator(dataclasses.replace(config, seed=8)) as other:
        different = other.frame(1)
    np.testing.assert_array_equal(repeat.T_world_rig_gt, frames[1].T_world_rig_gt)
    for name, image in frames[1].images.items():
        assert np.array_equal(repeat.images[name].rgb, image.rgb)
        assert np.array_equal(repeat.images[name].depth, image.depth)
        assert not np.array_equal(different.images[name].depth, image.depth)
    assert not np.array_equal(different.T_world_rig_gt, frames[1].T_world_rig_gt)
