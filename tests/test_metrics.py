"""Image metrics (SSIM against scikit-image, PSNR, depth L1, LPIPS availability) and the
per-view rendering evaluation on a map built from a synthetic depth image."""
from __future__ import annotations

import sys
import types

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from gs_core import metrics
from gs_core.frames import CameraImage, RigFrameData
from gs_core.gaussian_map import GaussianMap
from gs_core.geometry import make_transform, rotation_about_axis
from gs_core.metrics import depth_l1, lpips, lpips_available, psnr, ssim, ssim_map
from gs_core.rig import CameraModel, default_rig
from gs_core.raster import RenderOutput
from gs_core.view_eval import evaluate_views, score_view


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _images(shape, noise, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    a = torch.rand(shape, generator=gen, dtype=torch.float64)
    b = (a + noise * torch.randn(shape, generator=gen, dtype=torch.float64)).clamp(0, 1)
    return a.to(dtype), b.to(dtype)


def _skimage_ssim(a: torch.Tensor, b: torch.Tensor, full: bool = False):
    return structural_similarity(a.double().numpy(), b.double().numpy(), gaussian_weights=True, sigma=1.5,
                                 use_sample_covariance=False, data_range=1.0, full=full,
                                 channel_axis=-1 if a.ndim == 3 else None)


# --- SSIM ---------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(24, 30), (24, 30, 3), (2, 24, 30, 3)])
def test_ssim_of_an_image_with_itself_is_one(shape):
    a, _ = _images(shape, 0.0)
    assert torch.allclose(ssim(a, a), torch.ones((), dtype=a.dtype), atol=1e-12)


def test_ssim_decreases_as_noise_grows():
    scores = [float(ssim(*_images((32, 40, 3), noise))) for noise in (0.01, 0.03, 0.1, 0.3)]
    assert all(earlier > later for earlier, later in zip(scores, scores[1:])), scores
    assert scores[0] > 0.99 and scores[-1] < 0.75


@pytest.mark.parametrize("shape, dtype, tolerance", [
    ((40, 52, 3), torch.float64, 1e-9),
    ((33, 47), torch.float64, 1e-9),
    ((40, 52, 3), torch.float32, 1e-3),
])
def test_ssim_agrees_with_scikit_image(shape, dtype, tolerance):
    for seed, noise in ((1, 0.05), (2, 0.2)):
        a, b = _images(shape, noise, seed, dtype)
        assert float(ssim(a, b)) == pytest.approx(_skimage_ssim(a, b), abs=tolerance)


def test_ssim_map_is_scikit_images_map_inside_the_margin():
    a, b = _images((30, 36, 3), 0.1, seed=3)
    _, full_map = _skimage_ssim(a, b, full=True)
    m = metrics.SSIM_MARGIN
    np.testing.assert_allclose(ssim_map(a, b).numpy(), full_map[m:-m, m:-m], atol=1e-10)


def test_batched_ssim_is_the_ssim_of_each_image():
    a, b = _images((3, 24, 28, 3), 0.1, seed=4)
    expected = torch.stack([ssim(a[i], b[i]) for i in range(3)])
    assert torch.allclose(ssim(a, b), expected, atol=1e-12)


def test_ssim_gradient_is_finite_and_matches_finite_differences():
    a, b = _images((13, 14, 2), 0.1, seed=5)
    a.requires_grad_(True)
    loss = 1 - ssim(a, b)
    loss.backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0
    assert torch.autograd.gradcheck(lambda x: ssim(x, b), (a.detach().clone().requires_grad_(),))


@pytest.mark.parametrize("dtype, value_tol, grad_tol", [(torch.float64, 1e-12, 1e-12), (torch.float32, 1e-6, 1e-4)])
def test_fused_ssim_gives_the_reference_value_and_gradient(monkeypatch, dtype, value_tol, grad_tol):
    """The compiled kernel the mapping loss takes (one (H, W, C) CPU pair) computes
    ssim_map's rule: same mean, same gradient as autograd through the reference."""
    calls = []
    module = metrics._fused_ssim_module()
    assert module is not None, "the compiled kernels are built by make setup"

    class Spy:
        def mean_ssim(self, *args):
            calls.append(args[2])
            return module.mean_ssim(*args)

    monkeypatch.setattr(metrics, "_fused_ssim_module", lambda: Spy())
    a, b = _images((37, 53, 3), 0.15, seed=11, dtype=dtype)
    a.requires_grad_(True)
    fused = ssim(a, b)
    (fused_grad,) = torch.autograd.grad(2.0 * fused, a)
    reference = ssim_map(a, b).mean()
    (reference_grad,) = torch.autograd.grad(2.0 * reference, a)
    assert calls == [True]
    assert float(fused) == pytest.approx(float(reference), abs=value_tol)
    scale = float(reference_grad.abs().max())
    assert float((fused_grad - reference_grad).abs().max()) <= grad_tol * scale
    with torch.no_grad():
        assert float(ssim(a, b)) == pytest.approx(float(reference), abs=value_tol)
    assert calls == [True, False]
    ssim(a, b, torch.ones(37, 53, dtype=torch.bool))        # masked: the reference path
    ssim(a[None], b[None])                                  # batched: the reference path
    assert calls == [True, False]


def test_ssim_mask_selects_window_centres():
    a, b = _images((30, 40, 3), 0.2, seed=6)
    b[:, :24] = a[:, :24]                   # identical left part, noisy right part
    mask = torch.zeros(30, 40, dtype=torch.bool)
    mask[:, :24 - metrics.SSIM_MARGIN] = True  # windows centred here see only the identical part
    assert float(ssim(a, b, mask)) == pytest.approx(1.0, abs=1e-12)
    assert float(ssim(a, b)) < 0.95
    centres = mask[5:-5, 5:-5]
    assert torch.allclose(ssim(a, b, mask), ssim_map(a, b)[centres].mean())


def test_ssim_with_an_empty_mask_is_nan_without_nan_gradients():
    a, b = _images((20, 20, 3), 0.1)
    a.requires_grad_(True)
    empty = torch.zeros(20, 20, dtype=torch.bool)
    value = ssim(a, b, empty)
    assert torch.isnan(value)
    (ssim(a, b) + torch.nan_to_num(value)).backward()
    assert torch.isfinite(a.grad).all()


def test_ssim_rejects_images_smaller_than_the_window_and_mismatched_shapes():
    with pytest.raises(ValueError, match="at least 11x11"):
        ssim(torch.rand(10, 30, 3), torch.rand(10, 30, 3))
    with pytest.raises(ValueError, match="differ in shape"):
        ssim(torch.rand(20, 20, 3), torch.rand(20, 21, 3))
    with pytest.raises(TypeError, match="floating point"):
        ssim(torch.zeros(20, 20, 3, dtype=torch.uint8), torch.zeros(20, 20, 3, dtype=torch.uint8))


# --- PSNR and depth -----------------------------------------------------------------------
def test_psnr_known_values():
    zeros = torch.zeros(8, 10, 3, dtype=torch.float64)
    assert float(psnr(zeros, zeros + 0.1)) == pytest.approx(20.0, abs=1e-9)        # MSE 0.01
    assert float(psnr(zeros, zeros + 25.5, max_value=255.0)) == pytest.approx(20.0, abs=1e-9)
    assert float(psnr(zeros, zeros)) == float("inf")


def test_psnr_mask_limits_the_error_to_selected_pixels():
    a = torch.zeros(8, 10, 3, dtype=torch.float64)
    b = a.clone()
    b[:, 5:] = 1.0                                          # error only in the right half
    left = torch.zeros(8, 10, dtype=torch.bool)
    left[:, :5] = True
    assert float(psnr(a, b, left)) == float("inf")
    assert float(psnr(a, b, ~left)) == pytest.approx(0.0, abs=1e-12)   # MSE 1 where selected
    assert float(psnr(a, b)) == pytest.approx(10 * np.log10(2.0), abs=1e-9)
    assert torch.isnan(psnr(a, b, torch.zeros(8, 10, dtype=torch.bool)))


def test_depth_l1_only_counts_valid_observations():
    observed = torch.tensor([[1.0, 2.0, 0.0, float("inf")], [float("nan"), 4.0, -1.0, 3.0]], dtype=torch.float64)
    rendered = torch.tensor([[1.5, 1.0, 9.0, 9.0], [9.0, 4.25, 9.0, 3.0]], dtype=torch.float64, requires_grad=True)
    value = depth_l1(rendered, observed)
    assert value.item() == pytest.approx((0.5 + 1.0 + 0.25 + 0.0) / 4)
    value.backward()
    assert torch.isfinite(rendered.grad).all()
    invalid = ~(torch.isfinite(observed) & (observed > 0))
    assert (rendered.grad[invalid] == 0).all()                      # invalid readings: no gradient
    only_first = torch.zeros(2, 4, dtype=torch.bool)
    only_first[0, 0] = True
    assert depth_l1(rendered, observed, only_first).item() == pytest.approx(0.5)


def test_depth_l1_without_a_valid_reading_is_nan():
    assert torch.isnan(depth_l1(torch.ones(4, 4), torch.zeros(4, 4)))


# --- LPIPS ----------------------------------------------------------------------------------
@pytest.fixture
def fake_lpips(monkeypatch, tmp_path):
    """An importable `lpips` package with its linear weights and an empty torch hub cache:
    stands in for the real one, recording whether a model (and so a download) was made."""
    package = tmp_path / "lpips_pkg"
    (package / "weights" / "v0.1").mkdir(parents=True)
    (package / "weights" / "v0.1" / "alex.pth").write_bytes(b"")
    created = []

    class FakeLPIPS(torch.nn.Module):
        def __init__(self, net, verbose):
            super().__init__()
            created.append(net)

        def forward(self, x, y):
            self.seen = (x, y)
            return (x - y).abs().mean().reshape(1, 1, 1, 1)

    module = types.ModuleType("lpips")
    module.__file__ = str(package / "__init__.py")
    module.LPIPS = FakeLPIPS
    monkeypatch.setitem(sys.modules, "lpips", module)
    hub = tmp_path / "hub"
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(hub))
    metrics._lpips_model.cache_clear()
    yield hub, created
    metrics._lpips_model.cache_clear()


def test_lpips_without_the_package_is_none_with_a_reason(monkeypatch):
    monkeypatch.setitem(sys.modules, "lpips", None)           # import lpips raises ImportError
    available, reason = lpips_available()
    assert not available and "'lpips' package" in reason
    value, why = lpips(torch.rand(16, 16, 3), torch.rand(16, 16, 3))
    assert value is None and why == reason


def test_lpips_without_backbone_weights_on_disk_never_builds_the_model(fake_lpips):
    hub, created = fake_lpips
    value, reason = lpips(torch.rand(16, 16, 3), torch.rand(16, 16, 3))
    assert value is None
    assert str(hub / "checkpoints" / "alexnet-owt-7be5be79.pth") in reason
    assert created == []


def test_lpips_with_weights_on_disk_runs_the_network_on_minus_one_to_one_inputs(fake_lpips):
    hub, created = fake_lpips
    (hub / "checkpoints").mkdir(parents=True)
    (hub / "checkpoints" / "alexnet-owt-7be5be79.pth").write_bytes(b"")
    a, b = torch.zeros(16, 12, 3), torch.ones(16, 12, 3)
    value, reason = lpips(a, b)
    assert lpips_available() == (True, reason)
    assert created == ["alex"]
    model = metrics._lpips_model("alex", "cpu")
    assert model.seen[0].shape == (1, 3, 16, 12)
    assert float(model.seen[0].min()) == -1.0 and float(model.seen[1].max()) == 1.0
    assert value == pytest.approx(2.0)


# --- view evaluation -------------------------------------------------------------------------
def textured_plane(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8, depth metres) of a slanted plane about 2 m away with a smooth texture:
    a few missing depth readings, as a sensor gives."""
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    depth = (2.0 + 0.01 * u + 0.005 * v).astype(np.float32)
    depth[0, :3] = 0.0
    rgb = np.stack([0.5 + 0.4 * np.sin(u / 4.0), 0.5 + 0.4 * np.cos(v / 3.0),
                    0.5 + 0.3 * np.sin((u + v) / 5.0)], axis=-1)
    return np.round(rgb * 255).astype(np.uint8), depth


def test_score_view_reports_depth_in_cm_and_clips_rendered_colour():
    observed_rgb = torch.full((16, 16, 3), 0.5, dtype=torch.float64)
    observed_depth = torch.full((16, 16), 2.0, dtype=torch.float64)
    rendered = RenderOutput(color=torch.full((16, 16, 3), 1.7, dtype=torch.float64),  # clipped to 1
                            depth=observed_depth + 0.05, silhouette=torch.ones(16, 16, dtype=torch.float64))
    psnr_db, ssim_value, depth_cm, lpips_value = score_view(rendered, observed_rgb, observed_depth)
    assert psnr_db == pytest.approx(10 * np.log10(1 / 0.25))
    assert depth_cm == pytest.approx(5.0)
    assert ssim_value < 0.9 and (lpips_value is None) == (not lpips_available()[0])


def _plane_map_and_frames():
    rig = default_rig(32, 24)
    camera = rig.camera("mid")
    rgb, depth = textured_plane(camera)
    T_world_rig = make_transform(rotation_about_axis([0.0, 0.0, 1.0], 0.3), [0.5, -0.2, 0.1])
    gmap = GaussianMap()
    gmap.add_from_depth(depth, rgb, camera, rig.camera_pose(T_world_rig, "mid"), 0, 0.0)
    frames = [RigFrameData(i, float(i), 0.0, {"mid": CameraImage(rgb, depth)}) for i in range(2)]
    shifted = T_world_rig @ make_transform(np.eye(3), [0.0, 0.06, 0.0])
    return rig, gmap, frames, np.stack([T_world_rig, shifted])


def test_evaluate_views_scores_the_build_pose_high_and_a_shifted_pose_lower():
    rig, gmap, frames, poses = _plane_map_and_frames()
    result = evaluate_views(gmap, rig, frames, poses, camera_names=["mid"], backend="reference",
                            is_keyframe=lambda index: index == 0)
    built, shifted = result.views
    assert (built.camera, built.keyframe, shifted.keyframe) == ("mid", True, False)
    # A wrong pose convention, camera or colour scale renders black or garbage: < 10 dB.
    assert built.psnr_db > 20.0 and built.ssim > 0.85
    assert shifted.psnr_db < built.psnr_db - 1.5 and shifted.ssim < built.ssim - 0.03
    assert 0.0 < built.depth_l1_cm < 6.0                  # cm, not metres
    assert shifted.depth_l1_cm > built.depth_l1_cm
    summary = result.summary()
    assert summary["keyframe"]["views"] == 1 and summary["keyframe"]["psnr_db"] == built.psnr_db
    assert summary["non_keyframe"]["psnr_db"] == shifted.psnr_db
    assert summary["all"]["ssim"] == pytest.approx((built.ssim + shifted.ssim) / 2)


def test_evaluate_views_without_keyframes_or_depth_reports_none():
    rig, gmap, frames, poses = _plane_map_and_frames()
    for frame in frames:
        frame.images["mid"].depth[:] = 0.0
    result = evaluate_views(gmap, rig, frames, poses, camera_names=["mid"], backend="reference")
    summary = result.summary()
    assert summary["all"]["views"] == 2 and summary["all"]["depth_l1_cm"] is None
    assert summary["keyframe"] == {"views": 0, "psnr_db": None, "ssim": None, "depth_l1_cm": None,
                                   "lpips": None, "psnr_aligned_db": None}
    assert all(view.keyframe is None and np.isnan(view.depth_l1_cm) for view in result.views)
    assert result.lpips_note == lpips_available()[1]


def test_evaluate_views_names_a_missing_camera_image_and_a_pose_count_mismatch():
    rig, gmap, frames, poses = _plane_map_and_frames()
    with pytest.raises(KeyError, match="'up'"):
        evaluate_views(gmap, rig, frames, poses, backend="reference")
    with pytest.raises(ValueError):
        evaluate_views(gmap, rig, frames, poses[:1], camera_names=["mid"], backend="reference")
