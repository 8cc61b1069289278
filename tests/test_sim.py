"""The rig simulator: projection and depth exactness, multi-view consistency, noise, drift,
rig geometries, determinism, and that the default sequences stay what they were."""
from __future__ import annotations

import dataclasses
import hashlib
import math
import threading
from pathlib import Path

import numpy as np
import pytest

from gs_core.geometry import invert, make_transform, rotation_about_axis
from gs_core.rig import CameraModel, default_rig
from gs_core.sim import NOISE_MODELS, SCENES, RigSimulator, SimConfig
from gs_core.sim import disparity, noise
from gs_core.sim.simulator import DEPTH_NOISE_MODELS
from gs_core.trajectory import rotation_angle_deg
from gs_core.sim import textures as tex
from gs_core.sim.renderer import SceneRenderer
from gs_core.sim.scenes import Material, SceneBuilder

W, H = 160, 120


@pytest.fixture(scope="module", params=["room", "office", "workshop"])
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


@pytest.mark.parametrize("scene", ["room", "office", "workshop"])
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


def test_config_rejects_unknown_names_and_bad_values():
    with pytest.raises(ValueError, match="scene"):
        SimConfig(scene="kitchen")
    with pytest.raises(ValueError, match="noise"):
        SimConfig(noise="n3")
    with pytest.raises(ValueError, match="depth noise"):
        SimConfig(depth_noise="tof")
    with pytest.raises(ValueError, match="deg_per_frame"):
        SimConfig(deg_per_frame=0.0)
    with pytest.raises(ValueError, match="encoder_scale"):
        SimConfig(encoder_scale=0.0)
    with pytest.raises(ValueError, match="encoder_slip"):
        SimConfig(encoder_slip=(-1, 0.5))
    with pytest.raises(ValueError, match="base_creep"):
        SimConfig(base_creep=(5.0, float("nan")))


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


# --- the default sequences are what they were -----------------------------------------------
def _frame_digest(frame) -> str:
    digest = hashlib.sha256()
    digest.update(np.float64(frame.motor_angle).tobytes())
    digest.update(np.float64(frame.timestamp).tobytes())
    digest.update(np.ascontiguousarray(frame.T_world_rig_gt, np.float64).tobytes())
    for name in sorted(frame.images):
        digest.update(frame.images[name].rgb.tobytes())
        digest.update(frame.images[name].depth.tobytes())
    return digest.hexdigest()


# Computed before drift, the disparity model, rig geometries and the workshop were added:
# with none of them asked for, a sequence must stay bit for bit what it was (encoder
# angles, ground truth, every image), since the committed bags and the benchmarks' history
# rest on it. They depend on the GL driver too (Mesa llvmpipe here), as the bags do.
DEFAULT_DIGESTS = [
    (dict(scene="room", width=80, height=60, deg_per_frame=15.0), {
        0: "fb77c32e246732194aca9f87ff7bf9467b6efdb94f1f18cf8a1e7d5cd91b6357",
        7: "91b43b3a163cfb358e12a5934e4d29ee3c78fce6931442aabbc594204eb83a69",
        25: "caf2b0b819afb526dc00939e21c19604b9f63f7e354a88be3a35873d50a2d394"}),
    (dict(scene="office", width=80, height=60, deg_per_frame=15.0), {
        0: "eb07bfcee45b96ef3c97dc492d228e577957467d91db4e12fc8c52e8a5769533",
        25: "8cd16040f2e82d05b9fac6e277d2861b96fe9631f3b8c2381f2e617317c61c76"}),
    (dict(scene="room", noise="n1", width=80, height=60, deg_per_frame=15.0, seed=0), {
        0: "f2f2de8ae216ee6cc6747975f5cd98126e7c6b605f71d4ed4ed6ba58be745bfe",
        7: "3236f725ff1e56445d52021ad97c9e5e17b1eb97b56b7af121820dba7e129744",
        25: "24244a038d49487c6fc0224299f3a2580445181d8189c53e13c54b28e3833800"}),
    (dict(scene="office", noise="n1", width=80, height=60, deg_per_frame=15.0, seed=3), {
        7: "0df8735761a01635eafbf641a9533e3f8290dcd2e648b47fa419cfbc89ec8ea7",
        25: "fdd21d6cacc57c8b9fb1f4612883b64e1e8c46a7890663776593dd69f62d91f9"}),
]


@pytest.mark.parametrize("config,digests", DEFAULT_DIGESTS, ids=lambda v: str(v) if isinstance(v, dict) else "")
def test_default_sequences_are_unchanged_bit_for_bit(config, digests):
    with RigSimulator(SimConfig(**config)) as sim:
        assert sim.num_frames == 26
        for index, expected in digests.items():
            assert _frame_digest(sim.frame(index)) == expected, f"frame {index} of {config} changed"


def test_the_committed_bag_is_still_what_the_simulator_makes():
    from gs_conversions.bagio import RigBag
    bag_path = Path(__file__).resolve().parents[1] / "bags" / "sample_room3_160x120"
    with RigBag(bag_path) as bag, RigSimulator(SimConfig(width=160, height=120, frames=40)) as sim:
        count = 0
        for frame in bag.frames():
            if frame.index % 13:
                continue
            fresh = sim.frame(frame.index)
            assert frame.motor_angle == pytest.approx(fresh.motor_angle, abs=1e-12)
            np.testing.assert_allclose(frame.T_world_rig_gt, fresh.T_world_rig_gt, atol=1e-9)
            for name, image in frame.images.items():
                assert np.array_equal(image.rgb, fresh.images[name].rgb)
                # The bag stores millimetres.
                assert np.abs(image.depth - fresh.images[name].depth).max() <= 0.0005 + 1e-6
            count += 1
        assert count == 4


# --- drift: the encoder, its slip, the base ---------------------------------------------------
DRIFT_W, DRIFT_H = 64, 48


def _frames(**config) -> list:
    config = {"width": DRIFT_W, "height": DRIFT_H, "deg_per_frame": 30.0, "frames": 13, **config}
    with RigSimulator(SimConfig(**config)) as sim:
        return [sim.frame(i) for i in (0, 3, 6, 12)]


@pytest.fixture(scope="module")
def reference_frames():
    return {noise_name: _frames(noise=noise_name, seed=4) for noise_name in (None, "n1")}


def _same_images(a, b) -> bool:
    return all(np.array_equal(a.images[n].rgb, b.images[n].rgb) and np.array_equal(a.images[n].depth,
                                                                                   b.images[n].depth)
               for n in a.images)


@pytest.mark.parametrize("noise_name", [None, "n1"])
def test_encoder_scale_scales_the_reading_and_nothing_else(reference_frames, noise_name):
    scaled = _frames(noise=noise_name, seed=4, encoder_scale=1.007)
    for before, after in zip(reference_frames[noise_name], scaled):
        assert after.motor_angle == pytest.approx(1.007 * math.radians(30.0 * after.index), abs=1e-12)
        assert before.motor_angle == pytest.approx(math.radians(30.0 * before.index), abs=1e-12)
        np.testing.assert_array_equal(after.T_world_rig_gt, before.T_world_rig_gt)
        assert _same_images(before, after)
    assert scaled[-1].motor_angle != reference_frames[noise_name][-1].motor_angle


def test_encoder_slip_offsets_the_reading_from_its_frame_on(reference_frames):
    slipped = _frames(seed=4, encoder_slip=(6, -0.8))
    for before, after in zip(reference_frames[None], slipped):
        offset = math.radians(-0.8) if after.index >= 6 else 0.0
        assert after.motor_angle == pytest.approx(before.motor_angle + offset, abs=1e-12)
        np.testing.assert_array_equal(after.T_world_rig_gt, before.T_world_rig_gt)
        assert _same_images(before, after)
    assert [f.motor_angle == b.motor_angle for f, b in zip(slipped, reference_frames[None])] == \
        [True, True, False, False]


def test_base_creep_moves_the_ground_truth_but_not_the_encoder():
    config = dict(width=DRIFT_W, height=DRIFT_H, deg_per_frame=30.0, frames=13, seed=4)
    with RigSimulator(SimConfig(**config)) as plain, \
            RigSimulator(SimConfig(**config, base_creep=(6.0, 0.3))) as creeping:
        axis = creeping.rig.axis_direction
        for index, share in ((0, 0.0), (6, 0.5), (12, 1.0)):
            still, moved = plain.frame(index), creeping.frame(index)
            assert moved.motor_angle == still.motor_angle
            # Ground truth = the calibrated base moved by the creep, then the same turn.
            base = moved.T_world_rig_gt @ invert(creeping.rig.motor_transform(moved.motor_angle))
            creep = invert(creeping.T_world_base) @ base
            assert np.linalg.norm(creep[:3, 3]) == pytest.approx(share * 0.006, abs=1e-12)
            assert rotation_angle_deg(creep[None, :3, :3])[0] == pytest.approx(share * 0.3, abs=1e-9)
            if share:
                assert abs(creep[:3, 3] @ axis) < 1e-12, "the base slides, it does not sink"
                tilt_axis = np.array([creep[2, 1] - creep[1, 2], creep[0, 2] - creep[2, 0], creep[1, 0] - creep[0, 1]])
                assert abs(tilt_axis @ axis) < 1e-9 * np.linalg.norm(tilt_axis), "it leans, it does not spin"
            # The images are renders of the moved pose, and so differ from the still ones once it moved.
            for cam in creeping.rig.cameras:
                truth = creeping.render(cam, moved.T_world_rig_gt @ cam.T_base_cam)
                assert np.array_equal(truth.rgb, moved.images[cam.name].rgb)
            assert _same_images(still, moved) == (share == 0.0)
        # The calibration knows nothing of it.
        assert all(np.array_equal(a.T_base_cam, b.T_base_cam) for a, b in zip(creeping.rig.cameras, plain.rig.cameras))
        np.testing.assert_array_equal(creeping.rig.axis_point, plain.rig.axis_point)
        np.testing.assert_array_equal(creeping.rig.axis_direction, plain.rig.axis_direction)
        np.testing.assert_array_equal(creeping.T_world_base, plain.T_world_base)


def test_creep_direction_depends_on_the_seed_only():
    poses = {}
    for seed in (1, 2):
        with RigSimulator(SimConfig(width=DRIFT_W, height=DRIFT_H, deg_per_frame=30.0, frames=13, seed=seed,
                                    base_creep=(6.0, 0.3))) as sim:
            poses[seed] = sim.base_pose(12)
    assert np.linalg.norm(poses[1][:3, 3] - poses[2][:3, 3]) > 1e-4


def test_n2_is_n1_with_encoder_scale_and_base_creep(reference_frames):
    n2 = _frames(noise="n2", seed=4)
    spelled_out = _frames(noise="n1", seed=4, encoder_scale=1.005, base_creep=(5.0, 0.2))
    without_drift = _frames(noise="n2", seed=4, encoder_scale=1.0, base_creep=(0.0, 0.0))
    for a, b, c, n1 in zip(n2, spelled_out, without_drift, reference_frames["n1"]):
        assert a.motor_angle == b.motor_angle
        np.testing.assert_array_equal(a.T_world_rig_gt, b.T_world_rig_gt)
        assert _same_images(a, b)
        assert c.motor_angle == n1.motor_angle
        np.testing.assert_array_equal(c.T_world_rig_gt, n1.T_world_rig_gt)
        assert _same_images(c, n1)
    assert n2[-1].motor_angle == pytest.approx(1.005 * 2 * math.pi, abs=1e-12)
    assert not np.array_equal(n2[-1].T_world_rig_gt, reference_frames["n1"][-1].T_world_rig_gt)


# --- the Kinect-style disparity model ----------------------------------------------------------
def test_kinect_disparity_changes_depth_only_and_keeps_n1_draws(reference_frames):
    kinect = _frames(noise="n1", seed=4, depth_noise="kinect-disparity")
    for n1, other in zip(reference_frames["n1"], kinect):
        assert other.motor_angle == n1.motor_angle
        np.testing.assert_array_equal(other.T_world_rig_gt, n1.T_world_rig_gt)
        for name in n1.images:
            assert np.array_equal(other.images[name].rgb, n1.images[name].rgb)
            assert not np.array_equal(other.images[name].depth, n1.images[name].depth)
    clean_kinect = _frames(seed=4, depth_noise="kinect-disparity")
    for clean_frame, other in zip(reference_frames[None], clean_kinect):
        for name in clean_frame.images:
            assert np.array_equal(other.images[name].rgb, clean_frame.images[name].rgb)


@pytest.fixture(scope="module")
def kinect_views():
    """Clean and Kinect-disparity depth of the same views, at 320 x 240 (the model scales with size)."""
    config = dict(scene="workshop", width=320, height=240, deg_per_frame=60.0, frames=6, seed=2)
    with RigSimulator(SimConfig(**config)) as clean_sim, \
            RigSimulator(SimConfig(**config, depth_noise="kinect-disparity")) as noisy_sim:
        return [(clean_sim.frame(i).images[n].depth, noisy_sim.frame(i).images[n].depth)
                for i in range(6) for n in ("up", "mid", "down")]


def test_kinect_disparity_is_quantised_in_disparity_and_noisier_far_away(kinect_views):
    near, far, missing = [], [], []
    for truth, depth in kinect_views:
        valid = depth > 0
        missing.append(1.0 - valid.mean())
        steps = disparity.BASELINE_FOCAL_M_PX / (depth[valid].astype(np.float64) * noise.DISPARITY_STEP_PX)
        assert np.abs(steps - np.round(steps)).max() < 1e-3, "depth comes in disparity steps"
        error = np.abs(depth - truth)[valid]
        near.append(error[truth[valid] < 1.8])
        far.append(error[truth[valid] > 3.5])
    near, far = np.concatenate(near), np.concatenate(far)
    assert 0.002 < np.median(near) < 0.02
    assert np.median(far) > 3 * np.median(near)
    assert 0.01 < np.mean(missing) < 0.15


def test_kinect_disparity_loses_depth_where_its_parts_say():
    rng = np.random.default_rng(0)
    # A wall at 3 m with a box at 1.5 m in the middle: shadow left of the box, none right of it.
    depth = np.full((240, 320), 3.0, np.float32)
    depth[80:160, 140:200] = 1.5
    shadow = disparity.projector_shadow(disparity.BASELINE_FOCAL_M_PX / depth * 0.5)
    expected_width = disparity.BASELINE_FOCAL_M_PX * 0.5 * (1 / 1.5 - 1 / 3.0)
    widths = shadow[80:160].sum(axis=1)
    assert np.all(np.abs(widths - expected_width) <= 1.0)
    assert shadow[80:160, 140 - int(expected_width):140].all() and not shadow[:, 200:].any()
    assert not shadow[:80].any() and not shadow[160:].any()
    # A floor 5 cm below a level camera: row v (from the centre) sees it at atan(fy / v) from its
    # normal, so rows near the horizon return nothing and rows far below it do.
    fx = fy = 240.6
    v = np.arange(240, dtype=np.float32)[:, None] - 119.5
    floor = np.broadcast_to(np.where(v > 0, 0.05 * fy / np.maximum(v, 1e-3), 8.0), (240, 320)).astype(np.float32)
    lost = disparity.grazing(floor, fx, fy)[:, 2:-2]
    edge_on = (v[:, 0] > 2) & (v[:, 0] < fy / np.tan(np.deg2rad(80.0)))
    face_on = v[:, 0] > fy / np.tan(np.deg2rad(76.0))
    assert lost[edge_on].all() and not lost[face_on].any()
    assert not disparity.grazing(np.full((240, 320), 2.0, np.float32), fx, fy).any()
    # Blotches and speckle: a plain wall at 4 m loses about one pixel in a hundred, in patches.
    flat = np.full((240, 320), 4.0, np.float32)
    holes = np.mean([(disparity.kinect_disparity_depth(flat, rng, fx, fy) == 0).mean() for _ in range(20)])
    assert 0.005 < holes < 0.04


def test_rounded_normal_has_the_rounded_gaussians_probabilities():
    rng = np.random.default_rng(1)
    samples = disparity.rounded_normal(rng, (400000,), 0.6)
    reference = np.round(0.6 * rng.standard_normal(400000))
    for k in range(-2, 3):
        assert (samples == k).mean() == pytest.approx((reference == k).mean(), abs=0.003)


# --- rig geometry, scenes, names ---------------------------------------------------------------
def test_rig_geometry_options_place_the_cameras():
    config = SimConfig(width=DRIFT_W, height=DRIFT_H, frames=2, rig_spacing=0.15, rig_pitch_deg=42.0, rig_arm=0.12)
    with RigSimulator(config) as sim:
        up, mid, down = (sim.rig.camera(n).T_base_cam for n in ("up", "mid", "down"))
        np.testing.assert_allclose(up[:3, 3], [0.12, 0.0, 0.15])
        np.testing.assert_allclose(mid[:3, 3], [0.12, 0.0, 0.0])
        np.testing.assert_allclose(down[:3, 3], [0.12, 0.0, -0.15])
        # The optical axis (z) of up points 42 degrees above the horizon.
        assert math.degrees(math.asin(up[2, 2])) == pytest.approx(42.0)
        assert math.degrees(math.asin(down[2, 2])) == pytest.approx(-42.0)
        frame = sim.frame(1)
        for cam in sim.rig.cameras:
            rendered = sim.render(cam, frame.T_world_rig_gt @ cam.T_base_cam)
            assert np.array_equal(rendered.rgb, frame.images[cam.name].rgb)
    with RigSimulator(SimConfig(width=DRIFT_W, height=DRIFT_H, frames=1)) as default:
        for a, b in zip(default.rig.cameras, default_rig(DRIFT_W, DRIFT_H).cameras):
            np.testing.assert_array_equal(a.T_base_cam, b.T_base_cam)


def test_the_workshop_is_another_room():
    extents = {name: np.ptp(SCENES[name]().vertices[:, :3], axis=0) for name in SCENES}
    assert extents["workshop"][0] > 6.5 and extents["workshop"][2] > 3.0
    assert all(extents[name][0] < 5.5 for name in ("room", "office"))
    workshop = SCENES["workshop"]()
    assert workshop.ambient < min(SCENES[n]().ambient for n in ("room", "office"))


def test_cli_names_match_the_simulators():
    from gs_core.sim.choices import DEPTH_NOISE_NAMES as SIM_DEPTH_NOISE, NOISE_NAMES as SIM_NOISE, \
        SCENE_NAMES as SIM_SCENES
    from rigsplat.cli import build_parser
    assert SIM_SCENES == tuple(SCENES)
    assert (None,) + SIM_NOISE == NOISE_MODELS
    assert SIM_DEPTH_NOISE == DEPTH_NOISE_MODELS
    args = build_parser().parse_args(["sim", "--out", "x", "--encoder-slip", "40:-0.5", "--base-creep", "5:0.2",
                                      "--encoder-scale", "1.004", "--rig-pitch", "30"])
    assert args.encoder_slip == (40, -0.5) and args.base_creep == (5.0, 0.2)
    assert args.encoder_scale == 1.004 and args.rig_pitch == 30.0 and args.rig_spacing is None


def test_dataset_and_bag_carry_the_encoder_reading_and_the_ground_truth(tmp_path):
    from gs_conversions.bagio import RigBag, write_bag
    from gs_core.dataset import Dataset
    from rigsplat.cli import main
    out = tmp_path / "seq"
    assert main(["sim", "--scene", "workshop", "--deg", "30", "--frames", "6", "--size", f"{DRIFT_W}x{DRIFT_H}",
                 "--noise", "n2", "--encoder-slip", "3:1.5", "--out", str(out)]) == 0
    with RigSimulator(SimConfig(scene="workshop", deg_per_frame=30.0, frames=6, width=DRIFT_W, height=DRIFT_H,
                                noise="n2", encoder_slip=(3, 1.5))) as sim:
        expected = [sim.frame(i) for i in range(6)]
    dataset = Dataset(out)
    np.testing.assert_allclose(dataset.motor_angles, [f.motor_angle for f in expected], atol=1e-9)
    np.testing.assert_allclose(dataset.motor_angles[4], 1.005 * math.radians(120.0) + math.radians(1.5), atol=1e-9)
    np.testing.assert_allclose(dataset.ground_truth, [f.T_world_rig_gt for f in expected], atol=1e-8)
    write_bag(tmp_path / "bag", dataset.rig, iter(dataset))
    with RigBag(tmp_path / "bag") as bag:
        frames = list(bag.frames())
    assert len(frames) == 6
    for frame, truth in zip(frames, expected):
        assert frame.motor_angle == pytest.approx(truth.motor_angle, abs=1e-8)
        np.testing.assert_allclose(frame.T_world_rig_gt, truth.T_world_rig_gt, atol=1e-6)


def _looking_east(x: float, y: float, z: float = 1.3) -> np.ndarray:
    """T_world_cam of a camera at (x, y, z) facing +x, level (image right is -y, down is -z)."""
    return make_transform(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [x, y, z])


def test_the_suite_is_two_rooms_that_see_each_other_through_a_doorway():
    with RigSimulator(SimConfig(scene="suite", width=80, height=60, frames=1)) as sim:
        cam = sim.rig.camera("mid")
        through = sim.render(cam, _looking_east(4.0, 2.2)).depth
        beside = sim.render(cam, _looking_east(4.0, 0.8)).depth
    # Through the opening (y 1.4-3.0) to the office's far wall at x 10.3; beside it, the
    # wall the rooms share at x 5.0.
    assert through[30, 40] == pytest.approx(10.3 - 4.0 - 0.02, abs=0.03)      # a whiteboard hangs there
    assert beside[30, 40] == pytest.approx(1.0, abs=0.01)
    extent = np.ptp(SCENES["suite"]().vertices[:, :3], axis=0)
    assert extent[0] == pytest.approx(10.3) and extent[1] == pytest.approx(4.0)


def _station_odometry(station, route, drift):
    with RigSimulator(SimConfig(scene="suite", width=DRIFT_W, height=DRIFT_H, frames=1, station=station,
                                route=route, odometry_drift=drift)) as sim:
        return sim.T_world_base, sim.T_odom_base


def test_base_odometry_drifts_by_its_share_of_each_leg_and_extends_its_earlier_readings():
    route = ((0.0, 0.0, 0.0), (1.2, -0.45, 60.0))
    here = (2.25, -0.25, 75.0)
    start, at_start = _station_odometry(route[0], (), 0.03)
    np.testing.assert_array_equal(at_start, np.eye(4))            # odom starts where the base first stood
    second, second_reading = _station_odometry(route[1], route[:1], 0.03)
    third, third_reading = _station_odometry(here, route, 0.03)
    _, exact = _station_odometry(here, route, 0.0)
    np.testing.assert_allclose(exact, invert(start) @ third, atol=1e-12)
    axis = default_rig(DRIFT_W, DRIFT_H).axis_direction
    legs = [(invert(start) @ second, second_reading), (invert(second) @ third, invert(second_reading) @ third_reading)]
    for true_leg, measured_leg in legs:
        length = np.linalg.norm(true_leg[:3, 3])
        shift = measured_leg[:3, 3] - true_leg[:3, 3]
        assert np.linalg.norm(shift) == pytest.approx(0.03 * length, rel=1e-9)
        assert abs(shift @ axis) < 1e-12, "the base drives over the floor"
        turn = measured_leg[:3, :3] @ true_leg[:3, :3].T
        assert rotation_angle_deg(turn[None])[0] == pytest.approx(math.degrees(0.03 * length), rel=1e-6)
    _, none = _station_odometry(here, route, None)
    assert none is None
    with pytest.raises(ValueError, match="odometry_drift"):
        SimConfig(odometry_drift=1.5)
    with pytest.raises(ValueError, match="station"):
        SimConfig(route=((0.0, 0.0),))


def test_a_dataset_carries_the_base_odometry(tmp_path):
    from gs_core.config import ExposureConfig
    from gs_core.sources import dataset_source
    from gs_core.vignetting import calibrated_source
    from rigsplat.cli import main
    out = tmp_path / "seq"
    assert main(["sim", "--scene", "suite", "--deg", "30", "--frames", "3", "--size", f"{DRIFT_W}x{DRIFT_H}",
                 "--station", "2.25,-0.25,75", "--route", "0,0,0", "1.2,-0.45,60", "--odometry-drift", "0.03",
                 "--out", str(out)]) == 0
    _, expected = _station_odometry((2.25, -0.25, 75.0), ((0.0, 0.0, 0.0), (1.2, -0.45, 60.0)), 0.03)
    source = dataset_source(out)
    np.testing.assert_allclose(source.T_odom_base, expected, atol=1e-8)
    estimated = calibrated_source(source, ExposureConfig(vignetting="estimate"))
    np.testing.assert_allclose(estimated.T_odom_base, expected, atol=1e-8)
    plain = _plain_sequence(tmp_path)
    assert dataset_source(plain).T_odom_base is None
    # In a bag it is odom -> rig_mount on /tf, and it comes back from one.
    from gs_conversions.bagio import bag_source
    assert main(["bag", "convert", str(out), str(tmp_path / "bag")]) == 0
    np.testing.assert_allclose(bag_source(tmp_path / "bag").T_odom_base, expected, atol=1e-6)
    assert main(["bag", "convert", str(tmp_path / "bag"), "--out", str(tmp_path / "again")]) == 0
    np.testing.assert_allclose(dataset_source(tmp_path / "again").T_odom_base, expected, atol=1e-6)
    assert main(["bag", "convert", str(plain), str(tmp_path / "plain_bag")]) == 0
    assert bag_source(tmp_path / "plain_bag").T_odom_base is None


def test_the_base_odometry_taken_from_a_bag_is_the_one_at_the_turns_start():
    from gs_conversions.bagio import _nearer_the_start
    start = 100
    # the last not after the start, else the first after it
    assert _nearer_the_start(90, 80, start) and not _nearer_the_start(80, 90, start)
    assert _nearer_the_start(95, 120, start) and not _nearer_the_start(120, 95, start)
    assert _nearer_the_start(110, 130, start) and not _nearer_the_start(130, 110, start)
    assert _nearer_the_start(130, 110, None)


def _plain_sequence(tmp_path):
    from rigsplat.cli import main
    out = tmp_path / "plain"
    assert main(["sim", "--deg", "30", "--frames", "2", "--size", f"{DRIFT_W}x{DRIFT_H}", "--out", str(out)]) == 0
    return out
