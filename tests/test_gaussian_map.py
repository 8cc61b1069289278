"""The anchored Gaussian map: back-projection, pruning, anchor selection and corrections,
optimiser bookkeeping, PLY round trip, and rendering what it holds."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gs_core.gaussian_map import GaussianMap
from gs_core.geometry import invert, make_transform, rotation_about_axis
from gs_core.raster import render
from gs_core.rig import default_rig

RIG = default_rig(40, 30)
CAM = RIG.camera("mid")
T_WORLD_CAM = make_transform(rotation_about_axis(np.array([0.1, 1.0, 0.2]), 0.5), np.array([1.0, 2.0, 0.5]))


def _wall(depth_m=2.0):
    """A fronto-parallel wall at depth_m with a colour ramp, one missing pixel, one NaN."""
    depth = np.full((CAM.height, CAM.width), depth_m, dtype=np.float32)
    depth[3, 4] = 0.0
    depth[5, 6] = np.nan
    rgb = np.zeros((CAM.height, CAM.width, 3), dtype=np.uint8)
    rgb[..., 0] = np.linspace(0, 255, CAM.width, dtype=np.uint8)[None, :]
    rgb[..., 1] = 128
    return depth, rgb


def _filled_map(frames=(0,), per_frame=10, seed=0) -> GaussianMap:
    gen = torch.Generator().manual_seed(seed)
    gmap = GaussianMap()
    for frame in frames:
        gmap.append(torch.randn(per_frame, 3, generator=gen), torch.full((per_frame,), -3.0),
                    torch.rand(per_frame, 3, generator=gen), torch.zeros(per_frame), frame, 100.0 + frame / 30)
    return gmap


def test_add_from_depth_back_projects_valid_pixels():
    depth, rgb = _wall()
    gmap = GaussianMap()
    added = gmap.add_from_depth(depth, rgb, CAM, T_WORLD_CAM, frame_index=7, timestamp=12.5,
                                radius_factor=1.5, opacity=0.3)
    assert added == len(gmap) == CAM.width * CAM.height - 2
    # Every centre reprojects onto its pixel at the measured depth.
    homogeneous = torch.cat([gmap.means.detach(), torch.ones(len(gmap), 1)], 1)
    p = (torch.as_tensor(invert(T_WORLD_CAM)).float() @ homogeneous.T).T
    u = CAM.fx * p[:, 0] / p[:, 2] + CAM.cx
    v = CAM.fy * p[:, 1] / p[:, 2] + CAM.cy
    torch.testing.assert_close(p[:, 2], torch.full_like(p[:, 2], 2.0))
    assert torch.allclose(u, u.round(), atol=1e-3) and torch.allclose(v, v.round(), atol=1e-3)
    column = u.round().long()
    torch.testing.assert_close(gmap.colors.detach()[:, 0], torch.as_tensor(rgb[0, :, 0])[column].float() / 255)
    torch.testing.assert_close(torch.exp(gmap.log_scales.detach()),
                               torch.full((added,), 1.5 * 2.0 / (0.5 * (CAM.fx + CAM.fy))))
    torch.testing.assert_close(torch.sigmoid(gmap.opacity_logits.detach()), torch.full((added,), 0.3))
    assert (gmap.anchor_frame == 7).all() and gmap.anchor_frame.dtype == torch.int64
    assert (gmap.anchor_time == 12.5).all() and gmap.anchor_time.dtype == torch.float64


def test_add_from_depth_respects_the_mask_and_checks_sizes():
    depth, rgb = _wall()
    mask = np.zeros_like(depth, dtype=bool)
    mask[10:12, 20:25] = True
    gmap = GaussianMap()
    assert gmap.add_from_depth(depth, rgb, CAM, T_WORLD_CAM, 0, 0.0, mask=mask) == 10
    with pytest.raises(ValueError, match="do not match camera"):
        gmap.add_from_depth(depth[:-1], rgb[:-1], CAM, T_WORLD_CAM, 0, 0.0)


def test_back_projected_surface_renders_back_its_image():
    depth, rgb = _wall()
    gmap = GaussianMap()
    gmap.add_from_depth(depth, rgb, CAM, T_WORLD_CAM, 0, 0.0)
    out = render(gmap, [CAM], T_WORLD_CAM @ invert(CAM.T_base_cam), backend="cpu")[0]
    inner = (slice(4, -4), slice(4, -4))
    sil = out.silhouette[inner]
    assert sil.min() > 0.9
    # Normalised depth and colour reproduce the wall and its ramp.
    torch.testing.assert_close(out.depth[inner] / sil, torch.full_like(sil, 2.0), atol=1e-3, rtol=0)
    red = (out.color[..., 0][inner] / sil).mean(0)
    expected = torch.as_tensor(rgb[0, 4:-4, 0]).float() / 255
    assert (red - expected).abs().max() < 0.05


def test_prune_removes_transparent_oversized_and_broken_gaussians():
    gmap = _filled_map(per_frame=8)
    with torch.no_grad():
        gmap.opacity_logits[0] = -8.0          # opacity 3e-4
        gmap.log_scales[1] = np.log(2.0)       # 2 m
        gmap.means[2, 0] = float("nan")
    removed = gmap.prune(min_opacity=0.005, max_scale=0.5)
    assert removed == 3 and len(gmap) == 5
    assert len(gmap.anchor_frame) == len(gmap.anchor_time) == 5
    assert gmap.prune() == 0


def test_history_and_novel_sets_split_by_anchor_age():
    gmap = _filled_map(frames=range(0, 200, 10), per_frame=2)
    history = gmap.history_mask(current_frame=150, tau=60)
    novel = gmap.novel_mask(current_frame=150, tau=60)
    frames = gmap.anchor_frame
    assert torch.equal(history, (frames <= 90) | (frames >= 210))
    assert torch.equal(novel, ~history) and novel.any() and history.any()
    assert history.dtype == torch.bool and history.shape == (len(gmap),)


def test_novel_set_renders_without_copying_the_map():
    depth, rgb = _wall()
    gmap = GaussianMap()
    gmap.add_from_depth(depth, rgb, CAM, T_WORLD_CAM, 0, 0.0, mask=np.arange(depth.size).reshape(depth.shape) % 2 == 0)
    odd = np.arange(depth.size).reshape(depth.shape) % 2 == 1
    gmap.add_from_depth(depth, rgb, CAM, T_WORLD_CAM, 100, 3.3, mask=odd)
    T_world_rig = T_WORLD_CAM @ invert(CAM.T_base_cam)
    novel = gmap.novel_mask(current_frame=110)
    masked = render(gmap, [CAM], T_world_rig, mask=novel, backend="cpu")[0]
    only = GaussianMap()
    only.append(gmap.means[novel].detach(), gmap.log_scales[novel].detach(), gmap.colors[novel].detach(),
                gmap.opacity_logits[novel].detach(), 100, 3.3)
    expected = render(only, [CAM], T_world_rig, backend="cpu")[0]
    torch.testing.assert_close(masked.color, expected.color, rtol=0, atol=1e-6)
    loss = render(gmap, [CAM], T_world_rig, mask=novel, backend="cpu")[0].color.sum()
    loss.backward()
    assert gmap.colors.grad[~novel].abs().max() == 0 and gmap.colors.grad[novel].abs().max() > 0


def test_anchor_corrections_move_each_frames_gaussians_rigidly():
    gmap = _filled_map(frames=(3, 4, 5), per_frame=6)
    before = gmap.means.detach().clone().double()
    scales = gmap.log_scales.detach().clone()
    param = gmap.means
    T_old = {3: make_transform(rotation_about_axis(np.array([0, 0, 1.0]), 0.3), np.array([1.0, 0, 0])),
             5: np.eye(4)}
    T_new = {3: make_transform(rotation_about_axis(np.array([0, 1.0, 0]), -0.2), np.array([0.5, 2.0, 0])),
             5: make_transform(np.eye(3), np.array([0.0, 0.0, 1.0]))}
    assert gmap.correct_anchor_frames(T_old, T_new) == 12          # frames 3 and 5 moved, 4 did not
    assert gmap.correct_anchor_frames(T_new, T_new) == 0
    after = gmap.means.detach().double()
    for frame in (3, 5):
        rows = gmap.anchor_frame == frame
        M = torch.as_tensor(T_new[frame] @ np.linalg.inv(T_old[frame]))
        torch.testing.assert_close(after[rows], before[rows] @ M[:3, :3].T + M[:3, 3], atol=1e-5, rtol=0)
    torch.testing.assert_close(after[gmap.anchor_frame == 4], before[gmap.anchor_frame == 4])
    assert gmap.means is param  # moved in place: optimisers keep their reference
    torch.testing.assert_close(gmap.log_scales.detach(), scales)
    with pytest.raises(ValueError, match="same anchor frames"):
        gmap.correct_anchor_frames({3: np.eye(4)}, {})


def test_optimizer_state_follows_adding_and_removing():
    gmap = _filled_map(per_frame=5)
    opt = gmap.make_optimizer({"means": 1e-2, "colors": 1e-2, "opacity_logits": 1e-2})
    activated = gmap.activated()
    (activated.means.square().sum() + activated.colors.sum() + activated.opacities.sum()).backward()
    opt.step()
    old_avg = opt.state[gmap.means]["exp_avg"].clone()

    gmap.append(torch.zeros(3, 3), torch.zeros(3), torch.zeros(3, 3), torch.zeros(3), 1, 1.0, optimizer=opt)
    state = opt.state[gmap.means]
    assert state["exp_avg"].shape == (8, 3)
    torch.testing.assert_close(state["exp_avg"][:5], old_avg)
    assert state["exp_avg"][5:].abs().max() == 0
    assert opt.param_groups[0]["params"][0] is gmap.means and len(opt.state) == 3

    keep = torch.tensor([True, False, True, True, False, True, True, True])
    gmap.keep(keep, optimizer=opt)
    torch.testing.assert_close(opt.state[gmap.means]["exp_avg"][:3], old_avg[[0, 2, 3]])
    assert opt.state[gmap.opacity_logits]["exp_avg_sq"].shape == (6,)
    assert gmap.anchor_frame.tolist() == [0, 0, 0, 1, 1, 1]

    opt.zero_grad()
    gmap.activated().means.sum().backward()
    opt.step()
    assert torch.isfinite(gmap.means).all()
    with pytest.raises(ValueError, match="unknown parameters"):
        gmap.make_optimizer({"rotations": 1e-3})


def test_optimizer_over_old_tensors_is_refused():
    gmap = _filled_map(per_frame=4)
    opt = gmap.make_optimizer({"means": 1e-2})
    gmap.append(torch.zeros(1, 3), torch.zeros(1), torch.zeros(1, 3), torch.zeros(1), 1, 1.0)
    with pytest.raises(ValueError, match="does not hold this map's tensor"):
        gmap.keep(torch.ones(len(gmap), dtype=torch.bool), optimizer=opt)


def test_ply_round_trip(tmp_path):
    depth, rgb = _wall()
    gmap = GaussianMap()
    gmap.add_from_depth(depth, rgb, CAM, T_WORLD_CAM, frame_index=42, timestamp=1.7e9 + 0.123456789)
    path = tmp_path / "map.ply"
    gmap.save_ply(path)
    loaded = GaussianMap.load_ply(path)
    for name, values in gmap.parameters().items():
        torch.testing.assert_close(getattr(loaded, name).detach(), values.detach(), rtol=1e-6, atol=1e-6)
    assert torch.equal(loaded.anchor_frame, gmap.anchor_frame)
    assert torch.equal(loaded.anchor_time, gmap.anchor_time)
