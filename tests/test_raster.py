"""The rasterizers: compiled CPU kernel against the pure-PyTorch reference, finite
differences of the Gaussian and pose gradients, the rig-level render() API and backend choice."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gs_core.geometry import invert, make_transform, rotation_about_axis
from gs_core.raster import (Gaussians, RasterizerNotBuilt, render, scaled_cameras, se3_exp,
                            select_backend)
from gs_core.raster import cpu_backend, cuda_backend
from gs_core.raster.camera import Intrinsics, rig_view_matrices
from gs_core.raster.cpu_backend import rasterize_cpu
from gs_core.raster.reference import rasterize_reference
from gs_core.rig import default_rig

# 48 x 36 pixels: the last tile row partial with the kernel's tiles of 16 (AVX-512) and of
# 8 (elsewhere), the last tile column partial with tiles of 16.
INTR = Intrinsics(40.0, 42.0, 23.5, 17.5, 48, 36)


def _view(seed: int, dtype) -> torch.Tensor:
    """A world-to-camera [R | t] with a generic rotation, so rotation gradients are exercised."""
    gen = torch.Generator().manual_seed(seed)
    axis = torch.randn(3, generator=gen, dtype=torch.float64)
    R = rotation_about_axis(axis.numpy(), 0.4)
    t = torch.randn(3, generator=gen, dtype=torch.float64) * 0.3
    return torch.cat([torch.as_tensor(R), t[:, None]], dim=1).to(dtype)


def _world(view: torch.Tensor, p_cam: torch.Tensor) -> torch.Tensor:
    """World points that the camera `view` sees at camera coordinates p_cam."""
    R, t = view[:, :3].to(p_cam.dtype), view[:, 3].to(p_cam.dtype)
    return (p_cam - t) @ R


def _in_view(gen, n, z_lo, z_hi, margin=0.2):
    """Camera-frame points spread over the image (plus a margin) at depths in [z_lo, z_hi]."""
    z = z_lo + (z_hi - z_lo) * torch.rand(n, generator=gen, dtype=torch.float64)
    u = -margin * INTR.width + (1 + 2 * margin) * INTR.width * torch.rand(n, generator=gen, dtype=torch.float64)
    v = -margin * INTR.height + (1 + 2 * margin) * INTR.height * torch.rand(n, generator=gen, dtype=torch.float64)
    return torch.stack([(u - INTR.cx) / INTR.fx * z, (v - INTR.cy) / INTR.fy * z, z], dim=1)


def make_scene(name: str, dtype=torch.float64, seed: int = 0):
    """(means, scales, colors, opacities, viewmat) of a named test scene."""
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.rand(*shape, generator=gen, dtype=torch.float64)  # noqa: E731
    view = _view(seed, torch.float64)
    if name == "random":
        p = _in_view(gen, 300, 1.0, 5.0)
        scales = 0.01 + 0.15 * rand(300)
    elif name == "behind_and_near_plane":
        # Centres behind the camera, just behind / on / just in front of the near plane
        # (0.01), with scales that make the ones in front cover most of the image.
        z = torch.tensor([-2.0, -0.3, -0.01, 0.0, 0.005, 0.01, 0.0102, 0.011, 0.02, 0.04, 0.3, 1.0, 2.0])
        p = _in_view(gen, len(z), 1.0, 1.0, margin=0.0) * z[:, None].to(torch.float64)
        p = torch.cat([p, _in_view(gen, 40, 0.5, 3.0)])
        scales = torch.cat([0.002 + 0.05 * rand(len(z)), 0.02 + 0.1 * rand(40)])
    elif name == "image_border":
        # Centres on, just inside and up to a few sigma outside the image edges.
        u = torch.cat([torch.tensor([-6.0, -2.5, -0.5, 0.0, 0.4]),
                       INTR.width - 1 + torch.tensor([-0.4, 0.0, 0.5, 2.5, 6.0])])
        v = INTR.height * rand(10)
        uv = torch.cat([torch.stack([u, v], 1),
                        torch.stack([v * INTR.width / INTR.height, u * INTR.height / INTR.width], 1)])
        z = 2.0 + rand(20)
        p = torch.stack([(uv[:, 0] - INTR.cx) / INTR.fx * z, (uv[:, 1] - INTR.cy) / INTR.fy * z, z], 1)
        scales = 0.02 + 0.06 * rand(20)
    elif name == "huge_and_tiny":
        p = _in_view(gen, 40, 1.0, 4.0)
        scales = 10 ** (-6 + 6.5 * rand(40))  # 1e-6 m (dilation only) to 3 m (whole image)
    elif name == "equal_depths":
        p = _in_view(gen, 80, 2.0, 2.0)
        scales = 0.03 + 0.1 * rand(80)
        view = torch.cat([torch.eye(3, dtype=torch.float64), torch.zeros(3, 1, dtype=torch.float64)], 1)
    elif name == "opaque_layers":
        # Stacked nearly opaque wide splats: alpha clamps at 0.99 and pixels stop early.
        p = _in_view(gen, 30, 1.0, 3.0, margin=0.0)
        scales = 0.5 + rand(30)
    elif name == "one":
        p = torch.tensor([[0.05, -0.02, 2.0]], dtype=torch.float64)
        scales = torch.tensor([0.1], dtype=torch.float64)
    elif name == "empty":
        p = torch.zeros(0, 3, dtype=torch.float64)
        scales = torch.zeros(0, dtype=torch.float64)
    else:
        raise KeyError(name)
    n = len(p)
    opacities = 0.97 + 0.03 * rand(n) if name == "opaque_layers" else 0.05 + 0.95 * rand(n)
    colors = rand(n, 3)
    return tuple(t.to(dtype) for t in (_world(view, p), scales, colors, opacities, view))


SCENES = ["random", "behind_and_near_plane", "image_border", "huge_and_tiny", "equal_depths",
          "opaque_layers", "one", "empty"]


def _weights(dtype, seed=1):
    gen = torch.Generator().manual_seed(seed)
    H, W = INTR.height, INTR.width
    return [torch.rand(shape, generator=gen, dtype=torch.float64).to(dtype)
            for shape in ((H, W, 3), (H, W), (H, W))]


def outputs_and_grads(rasterize, scene, dtype, mask=None):
    """Renders and d(sum of weighted outputs)/d(means, scales, colors, opacities, viewmat)."""
    leaves = [t.detach().to(dtype).clone().requires_grad_(True) for t in scene]
    outputs = rasterize(*leaves[:4], leaves[4], INTR, mask)
    loss = sum((o * w).sum() for o, w in zip(outputs, _weights(dtype)))
    if loss.requires_grad:
        grads = torch.autograd.grad(loss, leaves, allow_unused=True)
    else:
        grads = [None] * len(leaves)
    grads = [torch.zeros_like(t) if g is None else g for t, g in zip(leaves, grads)]
    return [o.detach() for o in outputs], grads


def assert_close_relative(actual, expected, rtol, what):
    scale = max(expected.abs().max().item(), 1e-12) if expected.numel() else 1.0
    err = (actual.to(expected.dtype) - expected).abs().max().item() if expected.numel() else 0.0
    assert err <= rtol * scale, f"{what}: max error {err:.3g} > {rtol:g} x {scale:.3g}"


@pytest.mark.parametrize("name", SCENES)
def test_kernel_matches_reference_in_float64(name):
    scene = make_scene(name)
    ref_out, ref_grads = outputs_and_grads(rasterize_reference, scene, torch.float64)
    out, grads = outputs_and_grads(rasterize_cpu, scene, torch.float64)
    for a, b, what in zip(out, ref_out, ("color", "depth", "silhouette")):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10, msg=f"{name}: {what}")
    for a, b, what in zip(grads, ref_grads, ("means", "scales", "colors", "opacities", "viewmat")):
        assert_close_relative(a, b, 1e-8, f"{name}: d/d{what}")


@pytest.mark.parametrize("name", ["random", "image_border"])
def test_kernel_matches_reference_where_the_image_ends_inside_a_tile_column(name, monkeypatch):
    # 52 = 3 x 16 + 4 = 6 x 8 + 4: a partial last tile column with either tile width.
    monkeypatch.setitem(globals(), "INTR", Intrinsics(40.0, 42.0, 25.5, 17.5, 52, 36))
    scene = make_scene(name)
    ref_out, ref_grads = outputs_and_grads(rasterize_reference, scene, torch.float64)
    out, grads = outputs_and_grads(rasterize_cpu, scene, torch.float64)
    assert out[0].shape == (36, 52, 3) and float(out[2][:, 48:].sum()) > 0     # the partial column is drawn
    for a, b, what in zip(out, ref_out, ("color", "depth", "silhouette")):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10, msg=f"{name}: {what}")
    for a, b, what in zip(grads, ref_grads, ("means", "scales", "colors", "opacities", "viewmat")):
        assert_close_relative(a, b, 1e-8, f"{name}: d/d{what}")


@pytest.mark.parametrize("name", ["random", "behind_and_near_plane", "huge_and_tiny", "opaque_layers"])
def test_float32_kernel_matches_float64_reference(name):
    scene = make_scene(name)
    ref_out, ref_grads = outputs_and_grads(rasterize_reference, scene, torch.float64)
    out, grads = outputs_and_grads(rasterize_cpu, scene, torch.float32)
    assert all(o.dtype == torch.float32 for o in out)
    for a, b, what in zip(out, ref_out, ("color", "depth", "silhouette")):
        torch.testing.assert_close(a.double(), b, rtol=0, atol=1e-4, msg=f"{name}: {what}")
    for a, b, what in zip(grads, ref_grads, ("means", "scales", "colors", "opacities", "viewmat")):
        assert_close_relative(a, b, 1e-3, f"{name}: d/d{what}")


def test_scenes_exercise_the_rules():
    """Guards the scenes above: each edge case really happens in them."""
    color, depth, silhouette = rasterize_cpu(*make_scene("opaque_layers")[:4], make_scene("opaque_layers")[4], INTR)
    # Without early termination the silhouette would reach 1 - 1e-40.
    assert 0.999 < silhouette.max() <= 1 - 1e-4 + 1e-12
    one = rasterize_cpu(*make_scene("one")[:4], make_scene("one")[4], INTR)[2]
    assert 0 < (one > 0).sum() < one.numel()  # a footprint, cut at the 3-sigma ellipse
    near = rasterize_cpu(*make_scene("behind_and_near_plane")[:4], make_scene("behind_and_near_plane")[4], INTR)[2]
    assert (near > 0.2).float().mean() > 0.9  # the splats just past the near plane cover the image
    assert rasterize_cpu(*make_scene("empty")[:4], make_scene("empty")[4], INTR)[2].abs().max() == 0


def test_equal_depths_composite_in_index_order():
    """Two coincident Gaussians at equal depth: the lower index is in front."""
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0]], dtype=torch.float64)
    scales = torch.tensor([0.2, 0.2], dtype=torch.float64)
    opacities = torch.tensor([0.9, 0.9], dtype=torch.float64)
    view = torch.eye(4, dtype=torch.float64)[:3]
    red_first = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]], dtype=torch.float64)
    color = rasterize_cpu(means, scales, red_first, opacities, view, INTR)[0]
    centre = color[int(INTR.cy), int(INTR.cx)]
    assert centre[0] > 5 * centre[1] > 0
    torch.testing.assert_close(color, rasterize_reference(means, scales, red_first, opacities, view, INTR)[0])


def test_a_large_map_mostly_out_of_view_renders_alike_on_any_thread_count():
    """Only the visible Gaussians are kept after the projection, chunk by chunk in parallel:
    the result must not depend on how the map was split, and equal depths still composite
    in index order across chunks."""
    gen = torch.Generator().manual_seed(7)
    n = 40_000
    view = _view(2, torch.float64)
    p = _in_view(gen, n, 1.0, 5.0, margin=3.0)          # most of them beside the image
    p[n // 2:, 2] *= -1                                   # half behind the camera
    stack = [123, 20_001 - 1, 35_000 - n // 2]            # coincident, equal depth, far apart
    p[stack] = torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)
    scene = [_world(view, p), 0.01 + 0.05 * torch.rand(n, generator=gen, dtype=torch.float64),
             torch.rand(n, 3, generator=gen, dtype=torch.float64),
             0.2 + 0.7 * torch.rand(n, generator=gen, dtype=torch.float64), view]
    scene[1][stack], scene[3][stack] = 0.2, 0.95
    scene[2][stack] = torch.eye(3, dtype=torch.float64)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = outputs_and_grads(rasterize_cpu, scene, torch.float64)
        torch.set_num_threads(2)
        two = outputs_and_grads(rasterize_cpu, scene, torch.float64)
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(one[0] + one[1][:4], two[0] + two[1][:4]):
        assert torch.equal(a, b)
    visible = (one[1][2].abs().sum(dim=1) > 0).sum().item()
    assert 0 < visible < n // 4                           # the case the compaction is for
    centre = one[0][0][int(INTR.cy), int(INTR.cx)]
    assert centre[0] > 5 * max(centre[1].item(), centre[2].item())   # index 123 (red) in front
    ref = outputs_and_grads(rasterize_reference, scene, torch.float64)
    for a, b in zip(one[0], ref[0]):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)
    for g, g_ref in zip(one[1][:4], ref[1][:4]):
        assert_close_relative(g, g_ref, 1e-8, "gradient")


def test_mask_renders_the_subset_and_leaves_the_rest_without_gradient():
    scene = make_scene("random")
    mask = torch.rand(len(scene[0]), generator=torch.Generator().manual_seed(3)) < 0.4
    out, grads = outputs_and_grads(rasterize_cpu, scene, torch.float64, mask=mask)
    ref_out, ref_grads = outputs_and_grads(rasterize_reference, scene, torch.float64, mask=mask)
    subset = [t[mask] for t in scene[:4]] + [scene[4]]
    sub_out, sub_grads = outputs_and_grads(rasterize_cpu, subset, torch.float64)
    for a, b, c in zip(out, ref_out, sub_out):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)
        torch.testing.assert_close(a, c, rtol=0, atol=1e-12)
    for g, g_ref, g_sub in zip(grads[:4], ref_grads[:4], sub_grads[:4]):
        assert g[~mask].abs().max() == 0
        torch.testing.assert_close(g[mask], g_sub, rtol=1e-10, atol=1e-10)
        assert_close_relative(g, g_ref, 1e-8, "masked gradient")


def test_degenerate_inputs_give_finite_outputs_and_gradients():
    nan, inf = float("nan"), float("inf")
    means = torch.tensor([[nan, 0, 2], [0, inf, 2], [0, 0, 0], [0, 0, 0.01], [1e30, 0, 1e30],
                          [0, 0, 2], [0.1, 0, 2], [0, 0.1, 2], [0.2, 0.1, 2], [-0.1, 0, 2],
                          [0.1, 0.1, 2], [0, 0, 3]], dtype=torch.float64)
    scales = torch.tensor([0.1, 0.1, 0.1, 0.1, 0.1, 0.0, inf, nan, 0.1, 0.1, -0.1, 1e-30], dtype=torch.float64)
    opacities = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, -1.0, 2.0, nan, 1.0], dtype=torch.float64)
    colors = torch.rand(len(means), 3, dtype=torch.float64)
    colors[4] = nan
    colors[5, 1] = inf
    scene = (means, scales, colors, opacities, torch.eye(4, dtype=torch.float64)[:3])
    for dtype in (torch.float32, torch.float64):
        out, grads = outputs_and_grads(rasterize_cpu, scene, dtype)
        ref_out, _ = outputs_and_grads(rasterize_reference, scene, dtype)
        for tensor in out + grads:
            assert torch.isfinite(tensor).all()
        assert out[2].max() > 0.5  # the sane Gaussians still render
        for a, b in zip(out, ref_out):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


def test_rendering_without_grad_matches_the_differentiable_path():
    scene = make_scene("random", torch.float32)
    with torch.no_grad():
        fast = rasterize_cpu(*scene[:4], scene[4], INTR)
    tracked = rasterize_cpu(*[t.clone().requires_grad_(True) for t in scene[:4]], scene[4], INTR)
    for a, b in zip(fast, tracked):
        assert not a.requires_grad and b.requires_grad
        torch.testing.assert_close(a, b.detach(), rtol=0, atol=0)


def test_reference_blocks_do_not_change_the_result():
    scene = make_scene("huge_and_tiny")
    blocked = rasterize_reference(*scene[:4], scene[4], INTR, block=8)
    dense = rasterize_reference(*scene[:4], scene[4], INTR, block=1000)
    for a, b in zip(blocked, dense):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


# --- finite differences ---------------------------------------------------------------------
def _fd_check(loss_of, tensors, eps=1e-7, rtol=1e-5):
    """Central differences of the scalar loss_of(*tensors) against autograd, every element."""
    leaves = [t.detach().clone().requires_grad_(True) for t in tensors]
    analytic = torch.autograd.grad(loss_of(*leaves), leaves)
    for index, (leaf, grad) in enumerate(zip(leaves, analytic)):
        flat = leaf.detach().clone().reshape(-1)
        numeric = torch.zeros_like(flat)
        for i in range(flat.numel()):
            values = []
            for sign in (1.0, -1.0):
                probe = flat.clone()
                probe[i] += sign * eps
                args = [t.detach() for t in leaves]
                args[index] = probe.reshape(leaf.shape)
                with torch.no_grad():
                    values.append(float(loss_of(*args)))
            numeric[i] = (values[0] - values[1]) / (2 * eps)
        assert_close_relative(grad.reshape(-1), numeric, rtol, f"input {index}")


@pytest.mark.parametrize("rasterize", [rasterize_cpu, rasterize_reference], ids=["cpu", "reference"])
def test_gaussian_gradients_match_finite_differences(rasterize):
    gen = torch.Generator().manual_seed(5)
    p = _in_view(gen, 6, 1.5, 3.0, margin=0.0)
    view = _view(2, torch.float64)
    means, view = _world(view, p), view
    scales = 0.05 + 0.1 * torch.rand(6, generator=gen, dtype=torch.float64)
    colors = torch.rand(6, 3, generator=gen, dtype=torch.float64)
    opacities = 0.3 + 0.6 * torch.rand(6, generator=gen, dtype=torch.float64)
    weights = _weights(torch.float64, seed=4)

    def loss_of(means, scales, colors, opacities, view):
        outputs = rasterize(means, scales, colors, opacities, view, INTR)
        return sum((o * w).sum() for o, w in zip(outputs, weights))

    _fd_check(loss_of, (means, scales, colors, opacities, view))


def _rig_scene(rig, T_world_rig, count_per_camera=30, seed=0):
    """Gaussians in front of every camera of the rig."""
    gen = torch.Generator().manual_seed(seed)
    means = []
    for cam in rig.cameras:
        z = 1.0 + 2.0 * torch.rand(count_per_camera, generator=gen, dtype=torch.float64)
        u = cam.width * torch.rand(count_per_camera, generator=gen, dtype=torch.float64)
        v = cam.height * torch.rand(count_per_camera, generator=gen, dtype=torch.float64)
        p = torch.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z, torch.ones_like(z)], 1)
        T = torch.as_tensor(T_world_rig @ cam.T_base_cam)
        means.append((p @ T.T)[:, :3])
    n = count_per_camera * len(rig.cameras)
    return Gaussians(torch.cat(means), 0.05 + 0.1 * torch.rand(n, generator=gen, dtype=torch.float64),
                     torch.rand(n, 3, generator=gen, dtype=torch.float64),
                     0.2 + 0.7 * torch.rand(n, generator=gen, dtype=torch.float64))


T_WORLD_RIG = make_transform(rotation_about_axis(np.array([0.2, 0.1, 1.0]), 0.7), np.array([0.5, -1.0, 0.3]))


@pytest.mark.parametrize("backend", ["cpu", "reference"])
@pytest.mark.parametrize("at", ["zero", "moved"])
def test_pose_gradient_matches_finite_differences(backend, at):
    rig = default_rig(40, 30)
    gaussians = _rig_scene(rig, T_WORLD_RIG)
    gen = torch.Generator().manual_seed(9)
    weights = [[torch.rand(shape, generator=gen, dtype=torch.float64) for shape in ((30, 40, 3), (30, 40), (30, 40))]
               for _ in rig.cameras]
    start = torch.zeros(6, dtype=torch.float64) if at == "zero" else \
        torch.tensor([0.02, -0.03, 0.01, 0.03, -0.02, 0.04], dtype=torch.float64)

    def loss_of(xi):
        outputs = render(gaussians, rig.cameras, T_WORLD_RIG, xi, backend=backend)
        return sum((o.color * w[0]).sum() + (o.depth * w[1]).sum() + (o.silhouette * w[2]).sum()
                   for o, w in zip(outputs, weights))

    _fd_check(loss_of, (start,), eps=1e-7, rtol=1e-5)


# --- the rig-level API ------------------------------------------------------------------------
def test_render_composes_rig_pose_and_extrinsics():
    rig = default_rig(40, 30)
    gaussians = _rig_scene(rig, T_WORLD_RIG)
    outputs = render(gaussians, rig.cameras, T_WORLD_RIG, backend="cpu")
    assert len(outputs) == 3
    for cam, out in zip(rig.cameras, outputs):
        assert out.color.shape == (30, 40, 3) and out.depth.shape == (30, 40) and out.silhouette.shape == (30, 40)
        view = torch.as_tensor(invert(T_WORLD_RIG @ cam.T_base_cam)[:3])
        expected = rasterize_reference(*gaussians, view, Intrinsics.of(cam))
        torch.testing.assert_close(out.color, expected[0], rtol=0, atol=1e-10)
        torch.testing.assert_close(out.depth, expected[1], rtol=0, atol=1e-10)
        assert out.silhouette.mean() > 0.2  # each camera sees its Gaussians


def test_pose_delta_is_a_right_perturbation_translation_first():
    rig = default_rig(40, 30)
    gaussians = _rig_scene(rig, T_WORLD_RIG)
    angle, axis = 0.05, np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    cases = [(np.r_[0.0, 0.0, 0.0, angle * axis], make_transform(rotation_about_axis(axis, angle), np.zeros(3))),
             (np.r_[0.04, -0.02, 0.03, 0.0, 0.0, 0.0], make_transform(np.eye(3), np.array([0.04, -0.02, 0.03])))]
    for xi, step in cases:
        perturbed = render(gaussians, rig.cameras, T_WORLD_RIG, torch.tensor(xi), backend="cpu")
        moved = render(gaussians, rig.cameras, T_WORLD_RIG @ step, backend="cpu")
        for a, b in zip(perturbed, moved):
            torch.testing.assert_close(a.color, b.color, rtol=0, atol=1e-9)


def test_se3_exp_matches_closed_form():
    phi = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    T = se3_exp(torch.cat([torch.zeros(3, dtype=torch.float64), phi]))
    expected = rotation_about_axis(phi.numpy(), float(phi.norm()))
    np.testing.assert_allclose(T[:3, :3].numpy(), expected, atol=1e-12)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    se3_exp(xi).sum().backward()
    assert torch.isfinite(xi.grad).all()


def test_lower_resolution_rendering():
    rig = default_rig(80, 60)
    gaussians = _rig_scene(rig, T_WORLD_RIG)
    half = scaled_cameras(rig.cameras, 0.5)
    assert [(c.width, c.height) for c in half] == [(40, 30)] * 3
    assert half[0].fx == pytest.approx(rig.cameras[0].fx / 2)
    outputs = render(gaussians, half, T_WORLD_RIG, backend="cpu")
    assert outputs[1].color.shape == (30, 40, 3)
    full = render(gaussians, rig.cameras, T_WORLD_RIG, backend="cpu")
    # Same scene at half the resolution: about the same coverage.
    assert abs(outputs[1].silhouette.mean() - full[1].silhouette.mean()) < 0.1


def test_render_gradients_reach_gaussians_and_pose():
    rig = default_rig(40, 30)
    gaussians = Gaussians(*(t.float().requires_grad_(True) for t in _rig_scene(rig, T_WORLD_RIG)))
    xi = torch.zeros(6, requires_grad=True)
    loss = sum(o.color.sum() + o.depth.sum() for o in render(gaussians, rig.cameras, T_WORLD_RIG, xi))
    loss.backward()
    for tensor in (*gaussians, xi):
        assert tensor.grad is not None and tensor.grad.abs().max() > 0


def test_view_matrices_are_the_inverse_camera_poses():
    rig = default_rig(40, 30)
    views = rig_view_matrices(T_WORLD_RIG, rig.cameras, None, torch.float64, torch.device("cpu"))
    for cam, view in zip(rig.cameras, views):
        np.testing.assert_allclose(view.numpy(), invert(T_WORLD_RIG @ cam.T_base_cam)[:3], atol=1e-12)


# --- backends ---------------------------------------------------------------------------------
def test_backend_selection_on_cpu():
    cpu = torch.device("cpu")
    assert select_backend("auto", cpu) == "cpu"
    assert select_backend("reference", cpu) == "reference"
    with pytest.warns(RuntimeWarning, match="no CPU path"):
        assert select_backend("gsplat", cpu) == "cpu"
    with pytest.raises(ValueError, match="unknown rasterizer backend"):
        select_backend("opengl", cpu)


def test_missing_build_raises_a_clear_error(monkeypatch, tmp_path):
    from gs_core.raster import build

    monkeypatch.setattr(build, "module_path", lambda: tmp_path / "missing.so")
    cpu_backend.load_extension.cache_clear()
    try:
        with pytest.raises(RasterizerNotBuilt, match="make setup"):
            render(_rig_scene(default_rig(40, 30), T_WORLD_RIG), default_rig(40, 30).cameras,
                   T_WORLD_RIG, backend="cpu")
    finally:
        monkeypatch.undo()
        cpu_backend.load_extension.cache_clear()


def test_gsplat_failure_falls_back_with_a_message(monkeypatch):
    monkeypatch.setattr(cuda_backend, "gsplat_status", lambda: (None, "gsplat cannot be imported (test)"))
    with pytest.warns(RuntimeWarning, match="gsplat cannot be imported"):
        assert select_backend("auto", torch.device("cuda")) == "reference"


def _gsplat_skip_reason() -> str | None:
    if not torch.cuda.is_available():
        return "needs CUDA (torch.cuda.is_available() is False) and gsplat"
    module, reason = cuda_backend.gsplat_status()
    return None if module is not None else f"needs gsplat on CUDA: {reason}"


def _agreeable_scene(rig, T_world_rig, count_per_camera=20, seed=3):
    """Gaussians where gsplat's rules and ours coincide: centres well inside every image
    (no footprint cut at a border), opacities at most 0.3 (so alpha >= 1/255 already lies
    within the 3-sigma ellipse and neither alpha clamp, 0.99 nor 0.999, is reached) and few
    enough overlaps that no pixel's transmittance reaches 1e-4."""
    gen = torch.Generator().manual_seed(seed)
    rand = lambda n: torch.rand(n, generator=gen, dtype=torch.float64)  # noqa: E731
    means = []
    for cam in rig.cameras:
        z = 1.0 + 2.0 * rand(count_per_camera)
        u, v = cam.width * (0.2 + 0.6 * rand(count_per_camera)), cam.height * (0.2 + 0.6 * rand(count_per_camera))
        p = torch.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z, torch.ones_like(z)], 1)
        means.append((p @ torch.as_tensor(T_world_rig @ cam.T_base_cam).T)[:, :3])
    n = count_per_camera * len(rig.cameras)
    return Gaussians(torch.cat(means), 0.03 + 0.05 * rand(n), rand(n * 3).reshape(n, 3), 0.05 + 0.25 * rand(n))


def renders_and_gradients(backend: str, gaussians: Gaussians, rig, T_world_rig, cotangents, dtype):
    """Every camera's colour, depth and silhouette, and the gradients of sum(output x
    cotangent) with respect to the means, scales, colours, opacities and the rig pose delta."""
    leaves = [t.detach().to(dtype).clone().requires_grad_(True) for t in gaussians]
    xi = torch.zeros(6, dtype=leaves[0].dtype, device=leaves[0].device, requires_grad=True)
    outputs = render(Gaussians(*leaves), rig.cameras, T_world_rig, xi, backend=backend)
    rendered = [t for o in outputs for t in (o.color, o.depth, o.silhouette)]
    loss = sum((t * w.to(dtype)).sum() for t, w in zip(rendered, cotangents))
    grads = torch.autograd.grad(loss, [*leaves, xi], allow_unused=True)
    return [t.detach() for t in rendered], [torch.zeros_like(t) if g is None else g
                                            for t, g in zip([*leaves, xi], grads)]


def compare_with_reference(backend: str, device: torch.device, dtype=torch.float32, seed: int = 0):
    """`backend` (in `dtype`) against the reference in float64 on an agreeable scene: values pixel by
    pixel, and gradients through both backends' backward passes under the same random
    cotangents (as gsplat's own tests check its kernels against its PyTorch reference)."""
    rig = default_rig(64, 48)
    gaussians = Gaussians(*(t.to(device) for t in _agreeable_scene(rig, T_WORLD_RIG)))
    gen = torch.Generator().manual_seed(seed)
    cotangents = [torch.randn(shape, generator=gen, dtype=torch.float64).to(device)
                  for _ in rig.cameras for shape in ((48, 64, 3), (48, 64), (48, 64))]
    ref_out, ref_grads = renders_and_gradients("reference", gaussians, rig, T_WORLD_RIG, cotangents, torch.float64)
    out, grads = renders_and_gradients(backend, gaussians, rig, T_WORLD_RIG, cotangents, dtype)
    names = [f"{cam.name} {what}" for cam in rig.cameras for what in ("color", "depth", "silhouette")]
    assert all(o.abs().max() > 0.1 for o in ref_out), "every camera sees the scene"
    for a, b, what in zip(out, ref_out, names):
        # float32 against float64: a pixel whose alpha lies at 1/255 within rounding may be
        # covered by one and not the other, which moves that pixel by at most 1/255 of a value.
        err = (a.to(b.dtype) - b).abs()
        scale = b.abs().max().item()
        assert err.max() <= 5e-3 * scale and err.mean() <= 1e-5 * scale, \
            f"{backend} {what}: max error {err.max():.3g}, mean {err.mean():.3g} (values up to {scale:.3g})"
    for a, b, what in zip(grads, ref_grads, ("means", "scales", "colors", "opacities", "pose delta")):
        err = (a.to(b.dtype) - b).norm().item()
        assert b.norm() > 0 and err <= 1e-3 * b.norm().item(), \
            f"{backend} d/d{what}: |error| {err:.3g} against |gradient| {b.norm():.3g}"


@pytest.mark.skipif(_gsplat_skip_reason() is not None, reason=_gsplat_skip_reason() or "")
@pytest.mark.parametrize("seed", [0, 1])
def test_gsplat_matches_reference_in_values_and_gradients_on_cuda(seed):
    compare_with_reference("gsplat", torch.device("cuda"), seed=seed)


def test_the_gsplat_comparison_passes_the_cpu_kernel():
    """The comparison above, run where CI can run it: the CPU kernel in float32 (gsplat's
    precision) against the float64 reference. test_kernel_matches_reference_in_float64 is the
    exact kernel-level check; this one keeps the gsplat test's own code and bounds honest."""
    compare_with_reference("cpu", torch.device("cpu"))
