"""Rig tracking by point-to-plane alignment of depth (Gauss-Newton, the three cameras jointly).

One rig pose is solved; camera c's pose is T_world_rig * T_base_cam[c]. Each valid depth pixel
of the current frame is moved by the candidate rig pose into the same camera of every
reference frame (earlier frames at their estimated poses), associated with the reference pixel
it projects onto (projective association, as KinectFusion), and its residual is the distance
to the reference's tangent plane there:

    r = n_ref . (T_refcam^-1 T_world_rig exp(xi) T_base_cam p - v_ref)

weighted by the depth sensor's axial noise of both ends (sigma grows with depth squared, as
structured light and stereo sensors do), with a Huber kernel, and gated: a pair further apart
than `icp_max_distance`, or whose normals disagree, or whose reference pixel lies on a depth
edge, takes no part. An optional encoder prior adds a Gaussian term on the pose. Levels go
coarse to fine over the views' box pyramid (views.downsample), the last one at full
resolution.

Why not render-and-compare: rendered depth of isotropic splats is biased near edges and on
slanted surfaces by about a pixel, and the bias moves with the pose, so a loss against renders
has its minimum off the true pose by about as much as the motor axis wobbles. Depth against
depth has no such bias, and Gauss-Newton converges in a few iterations where Adam needs tens.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from .config import TrackingConfig
from .geometry import invert
from .raster import se3_exp
from .rig import CameraModel, Rig
from .tracking import TrackingResult, rotation_vector, tracked_cameras
from .views import View, downsample


# A pyramid level with fewer correspondences is skipped: measured, a 20x15 level of an 80x60
# frame left 62 pairs for a reference 15 degrees away, and its steps threw an edge 24 degrees
# off (the full-resolution level alone: 0.03 degrees).
MIN_LEVEL_PAIRS = 200


@dataclass
class CameraGeometry:
    """One camera's depth at one pyramid level as points and normals in the camera frame."""
    camera: CameraModel
    points: torch.Tensor      # (H, W, 3), metres
    normals: torch.Tensor     # (H, W, 3), unit, facing the camera; 0 where unknown
    valid: torch.Tensor       # (H, W) bool: a point with a normal, away from depth edges
    # Smoothed depth, for the noise model: a weight from the noisy depth itself favours points
    # whose noise brought them nearer (sigma grows with depth), which biases the alignment.
    smooth_depth: torch.Tensor
    intensity: torch.Tensor   # (H, W) grey level in [0, 1], and its central differences
    gradient: torch.Tensor    # (H, W, 2): d/du, d/dv

    stack: torch.Tensor       # (H, W, 7): points, normals, validity in one tensor (bilinear association)
    shading: torch.Tensor     # (H, W, 3): intensity and gradient in one tensor (photometric sampling)

    def selected(self) -> "ValidPixels":
        return ValidPixels(self.points[self.valid], self.normals[self.valid], self.smooth_depth[self.valid],
                           self.intensity[self.valid])


@dataclass
class ValidPixels:
    """A current frame's valid pixels of one camera and level, gathered once for all the
    level's iterations (and not kept: the frame becomes a reference, which needs none)."""
    points: torch.Tensor      # (N, 3)
    normals: torch.Tensor     # (N, 3)
    smooth_depth: torch.Tensor
    intensity: torch.Tensor


def camera_geometry(view: View, config: TrackingConfig) -> CameraGeometry:
    cam, depth = view.camera, view.depth
    H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, device=depth.device, dtype=depth.dtype),
                          torch.arange(W, device=depth.device, dtype=depth.dtype), indexing="ij")
    points = torch.stack([(u - cam.cx) / cam.fx * depth, (v - cam.cy) / cam.fy * depth, depth], dim=-1)
    has_depth = depth > 0
    # Normals from a smoothed vertex map: at Kinect noise (3 mm at 1 m over 4 mm pixels) a normal
    # from neighbouring raw points is tens of degrees off.
    k = config.icp_normal_window
    weight = F.avg_pool2d(has_depth[None, None].to(depth.dtype), k, 1, k // 2, count_include_pad=False)[0, 0]
    summed = F.avg_pool2d((points * has_depth[..., None]).permute(2, 0, 1)[None], k, 1, k // 2,
                          count_include_pad=False)[0].permute(1, 2, 0)
    smooth = summed / weight.clamp(min=1e-6)[..., None]
    normals = torch.zeros_like(points)
    du = smooth[1:-1, 2:] - smooth[1:-1, :-2]
    dv = smooth[2:, 1:-1] - smooth[:-2, 1:-1]
    n = torch.linalg.cross(du, dv, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    n = torch.where((n * points[1:-1, 1:-1]).sum(-1, keepdim=True) > 0, -n, n)
    normals[1:-1, 1:-1] = n
    valid = has_depth & (weight > 0.999) & _away_from_edges(depth, config.icp_edge_jump, k // 2 + 1)
    valid[0, :] = valid[-1, :] = False
    valid[:, 0] = valid[:, -1] = False
    grey = view.color.mean(dim=-1).to(depth.dtype)
    shading = torch.zeros((H, W, 3), dtype=depth.dtype, device=depth.device)
    shading[..., 0] = grey
    shading[:, 1:-1, 1] = 0.5 * (grey[:, 2:] - grey[:, :-2])
    shading[1:-1, :, 2] = 0.5 * (grey[2:] - grey[:-2])
    normals = torch.where(valid[..., None], normals, torch.zeros_like(normals))
    # points and normals are views of the stack (intensity and gradient of shading): a kept
    # reference frame holds them once.
    stack = torch.cat([points, normals, valid[..., None].to(points.dtype)], dim=-1)
    # The smoothed depth is kept contiguous: the compiled normal equations read it by pixel.
    return CameraGeometry(cam, stack[..., :3], stack[..., 3:6], valid, smooth[..., 2].contiguous(),
                          shading[..., 0], shading[..., 1:], stack, shading)


def _away_from_edges(depth: torch.Tensor, jump: float, radius: int) -> torch.Tensor:
    """False within `radius` pixels of a jump to a 4-neighbour of more than `jump` of the depth
    (or of a hole): there a point mixes two surfaces, and its normal spans them."""
    edge = torch.zeros_like(depth, dtype=torch.bool)
    near = torch.minimum(depth[1:], depth[:-1])
    jump_v = ((depth[1:] - depth[:-1]).abs() > jump * near) | (near <= 0)
    near = torch.minimum(depth[:, 1:], depth[:, :-1])
    jump_u = ((depth[:, 1:] - depth[:, :-1]).abs() > jump * near) | (near <= 0)
    edge[1:] |= jump_v
    edge[:-1] |= jump_v
    edge[:, 1:] |= jump_u
    edge[:, :-1] |= jump_u
    grown = F.max_pool2d(edge[None, None].float(), 2 * radius - 1, 1, radius - 1)[0, 0] > 0
    return ~grown


class RigDepthFrame:
    """A tracked frame kept as a reference: its views, its rig pose, geometry per pyramid factor."""

    def __init__(self, index: int, T_world_rig: np.ndarray, views: dict[str, View], config: TrackingConfig):
        self.index = index
        self.T_world_rig = np.asarray(T_world_rig, dtype=np.float64).copy()
        self.views = views
        self.config = config
        self._levels: dict[int, dict[str, CameraGeometry]] = {}

    def geometry(self, factor: int) -> dict[str, CameraGeometry]:
        if factor not in self._levels:
            self._levels[factor] = {name: camera_geometry(downsample(view, factor), self.config)
                                    for name, view in self.views.items()}
        return self._levels[factor]


class ReferenceSet:
    """The local reference the tracker aligns to: reference frames spaced by rotation, kept
    while the rig turns (a turning rig comes back to them, so the set stops growing after a
    turn), and optionally the last tracked frame."""

    def __init__(self, config: TrackingConfig, max_age: int = 0, spacing_deg: float | None = None):
        """max_age > 0: only frames at most that many frames older are selected."""
        self.config = config
        self.max_age = max_age
        self.spacing = np.deg2rad(config.icp_reference_spacing_deg if spacing_deg is None else spacing_deg)
        self.keyframes: list[RigDepthFrame] = []
        self.last: RigDepthFrame | None = None

    def add(self, frame: RigDepthFrame, as_last: bool = True) -> None:
        """Keep the frame unless a kept one is near it both in rotation and in translation;
        as_last: it is also the last tracked frame (not a frame tracked afterwards, between
        older ones). (Near in rotation to one and in translation to another is not near: a
        later station's frames all turn as some earlier station's did, and were once dropped
        for it, all but its first. Loop edges across stations then had only the earlier
        stations' images to align to: 17 cm off, through a doorway, in the suite.)"""
        c = self.config
        near = any(_angle(k.T_world_rig, frame.T_world_rig) < self.spacing
                   and np.linalg.norm(k.T_world_rig[:3, 3] - frame.T_world_rig[:3, 3]) < c.icp_reference_spacing_m
                   for k in self.keyframes)
        if not near:
            self.keyframes.append(frame)
        if as_last:
            self.last = frame

    def select(self, T_world_rig: np.ndarray, index: int | None = None) -> list[RigDepthFrame]:
        """The references for a frame at this pose (and index, which max_age needs)."""
        c = self.config
        reach = np.deg2rad(c.icp_reference_max_deg)
        young = [k for k in self.keyframes if not self.max_age or index is None or index - k.index <= self.max_age]
        ranked = sorted(((_angle(k.T_world_rig, T_world_rig), k) for k in young), key=lambda p: p[0])
        chosen = [k for angle, k in ranked if angle <= reach][: c.icp_reference_count]
        if c.icp_reference_last and self.last is not None and self.last not in chosen:
            chosen.append(self.last)
        if not chosen and self.last is not None:
            chosen = [self.last]
        return chosen

    def move(self, correction: np.ndarray) -> None:
        """A loop closure moved the trajectory: move the references with it (world frame)."""
        for frame in set(self.keyframes) | ({self.last} if self.last is not None else set()):
            frame.T_world_rig = correction @ frame.T_world_rig

    def nearest_older(self, poses: dict[int, np.ndarray], index: int, min_age: int) -> RigDepthFrame | None:
        """The kept frame nearest frame `index` in rotation among those at least min_age older
        and within tracking's reach (icp_reference_max_deg), posed as `poses` has them now (a
        loop closure may have moved them since)."""
        reach = np.deg2rad(self.config.icp_reference_max_deg)
        old = [k for k in self.keyframes if index - k.index >= min_age and k.index in poses
               and _angle(poses[k.index], poses[index]) <= reach]
        best = min(old, key=lambda k: _angle(poses[k.index], poses[index]), default=None)
        if best is not None:
            best.T_world_rig = np.asarray(poses[best.index], dtype=np.float64).copy()
        return best


def _angle(A: np.ndarray, B: np.ndarray) -> float:
    R = A[:3, :3].T @ B[:3, :3]
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


@dataclass
class _Normal:
    H: np.ndarray
    g: np.ndarray
    cost: float
    pixels: int
    chi2: float = 0.0          # sum of the weighted squared depth residuals (for the residual variance)


@dataclass
class Prior:
    """A Gaussian prior on the rig pose: T_world_rig ~ T with the sigmas given (m, rad)."""
    T: np.ndarray
    sigma_translation: float
    sigma_rotation: float
    weights: np.ndarray = field(init=False)

    def __post_init__(self):
        self.weights = np.array([self.sigma_translation ** -2] * 3 + [self.sigma_rotation ** -2] * 3)

    def residual(self, T: np.ndarray) -> np.ndarray:
        relative = invert(self.T) @ T
        return np.concatenate([relative[:3, 3], rotation_vector(relative[:3, :3])])


class GeometricTracker:
    def __init__(self, rig: Rig, config: TrackingConfig):
        self.rig = rig
        self.config = config
        self.camera_names = tracked_cameras(rig, config)
        if len(config.icp_iterations) != len(config.icp_factors):
            raise ValueError("tracking.icp_iterations and tracking.icp_factors need one entry per pyramid level")

    def track(self, current: RigDepthFrame, references: list[RigDepthFrame], T_init: np.ndarray,
              prior: Prior | None = None) -> TrackingResult:
        c = self.config
        T = np.asarray(T_init, dtype=np.float64).copy()
        result = TrackingResult(T)
        for factor, iterations in zip(c.icp_factors, c.icp_iterations):
            now = current.geometry(factor)
            selected = {name: now[name].selected() for name in self.camera_names}
            refs = [ref.geometry(factor) for ref in references]
            converged = False
            for _ in range(iterations):
                normal = self._normal_equations(now, selected, refs, references, T)
                if normal.pixels < MIN_LEVEL_PAIRS:
                    break
                H, g = normal.H, normal.g
                if prior is not None:
                    H = H + np.diag(prior.weights)
                    g = g + prior.weights * prior.residual(T)
                if np.isnan(result.loss_start):
                    result.loss_start = normal.cost
                result.loss_end, result.pixels = normal.cost, normal.pixels
                result.information = H          # with the prior, before the damping
                result.residual_variance = normal.chi2 / max(normal.pixels - 6, 1)
                damping = c.icp_damping * np.trace(H) / 6.0
                step = -np.linalg.solve(H + damping * np.eye(6), g)
                T = T @ se3_exp(torch.as_tensor(step, dtype=torch.float64)).numpy()
                result.iterations += 1
                if np.linalg.norm(step[:3]) < c.converged_translation and \
                        np.linalg.norm(step[3:]) < c.converged_rotation:
                    converged = True
                    break
            result.converged_levels.append(converged)
        result.T_world_rig = T
        return result

    def cross_camera_normal_equations(self, frame: RigDepthFrame, camera: str, reference_camera: str,
                                      factor: int) -> _Normal:
        """One camera's depth against another camera's of the same frame, at the frame's pose
        (pyramid `factor`; the depth term alone, since the two sensors' exposures differ): where
        their views overlap, what holds them apart. The step is the camera's own motion."""
        now = frame.geometry(factor)
        return self._normal_equations({camera: now[camera]}, {camera: now[camera].selected()},
                                      [{camera: now[reference_camera]}], [frame], frame.T_world_rig, (camera,))

    def _normal_equations(self, now: dict[str, CameraGeometry], selected: dict[str, ValidPixels],
                          refs: list[dict[str, CameraGeometry]], references: list[RigDepthFrame],
                          T_world_rig: np.ndarray, cameras: tuple[str, ...] | None = None) -> _Normal:
        cameras = self.camera_names if cameras is None else cameras
        module = _icp_module() if self.config.icp_normal_equations == "auto" else None
        first = next(iter(selected.values()), None)
        if module is not None and first is not None and first.points.device.type == "cpu" \
                and first.points.dtype == torch.float32:
            return self._kernel_normal_equations(module, now, selected, refs, references, T_world_rig, cameras)
        return self._torch_normal_equations(now, selected, refs, references, T_world_rig, cameras)

    def _kernel_normal_equations(self, module, now: dict[str, CameraGeometry], selected: dict[str, ValidPixels],
                                 refs: list[dict[str, CameraGeometry]], references: list[RigDepthFrame],
                                 T_world_rig: np.ndarray, cameras: tuple[str, ...]) -> _Normal:
        c = self.config
        settings = [float(np.cos(np.deg2rad(c.icp_max_normal_angle_deg))), c.icp_max_distance,
                    c.icp_outlier_sigmas, c.icp_huber, c.icp_sigma_depth, c.icp_sigma_depth_quadratic,
                    float(c.icp_symmetric), c.icp_photometric_sigma, c.icp_photometric_min_gradient,
                    float(c.icp_association == "bilinear")]
        total = np.zeros(46)
        for name in cameras:
            current = selected[name]
            if current.points.shape[0] == 0:
                continue
            T_base_cam = now[name].camera.T_base_cam
            for ref_geometry, ref in zip(refs, references):
                target = ref_geometry[name]
                cam = target.camera
                T_ref_cam = invert(ref.T_world_rig @ cam.T_base_cam) @ T_world_rig @ T_base_cam
                R_world_ref = ref.T_world_rig[:3, :3] @ cam.T_base_cam[:3, :3]
                total += module.icp_normal_equations(
                    current.points, current.normals, current.smooth_depth, current.intensity,
                    target.stack, target.smooth_depth, target.shading,
                    _flat(T_base_cam), _flat(T_ref_cam), _flat(T_world_rig[:3, :3].T @ R_world_ref),
                    _flat(R_world_ref.T @ T_world_rig[:3, :3]), [cam.fx, cam.fy, cam.cx, cam.cy],
                    settings).numpy()
        pixels = int(total[45])
        return _Normal(total[:36].reshape(6, 6), total[36:42], float(total[43] + total[44]) / max(pixels, 1),
                       pixels, float(total[42]))

    def _torch_normal_equations(self, now: dict[str, CameraGeometry], selected: dict[str, ValidPixels],
                                refs: list[dict[str, CameraGeometry]], references: list[RigDepthFrame],
                                T_world_rig: np.ndarray, cameras: tuple[str, ...]) -> _Normal:
        c = self.config
        H = np.zeros((6, 6))
        g = np.zeros(6)
        cost, pixels, chi2 = 0.0, 0, 0.0
        for name in cameras:
            geometry = now[name]
            T_base_cam = geometry.camera.T_base_cam
            current = selected[name]
            p_cam, n_cam = current.points, current.normals
            sigma_now = self._sigma(current.smooth_depth)
            if p_cam.shape[0] == 0:
                continue
            dtype, device = p_cam.dtype, p_cam.device
            q = p_cam @ _t(T_base_cam[:3, :3], dtype, device).T + _t(T_base_cam[:3, 3], dtype, device)
            for ref_geometry, ref in zip(refs, references):
                target = ref_geometry[name]
                T_ref_cam = invert(ref.T_world_rig @ target.camera.T_base_cam) @ T_world_rig @ T_base_cam
                R, t = _t(T_ref_cam[:3, :3], dtype, device), _t(T_ref_cam[:3, 3], dtype, device)
                p = p_cam @ R.T + t
                cam = target.camera
                z = p[:, 2]
                uf = p[:, 0] / z.clamp(min=1e-6) * cam.fx + cam.cx
                vf = p[:, 1] / z.clamp(min=1e-6) * cam.fy + cam.cy
                u, v = torch.round(uf), torch.round(vf)
                inside = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
                iu = u.clamp(0, cam.width - 1).long()
                iv = v.clamp(0, cam.height - 1).long()
                if c.icp_association == "bilinear":
                    sampled = _bilinear(target.stack, uf, vf)
                    ok = inside & (sampled[:, 6] > 0.999)
                    v_ref, n_ref = sampled[:, :3], sampled[:, 3:6]
                    n_ref = n_ref / n_ref.norm(dim=-1, keepdim=True).clamp(min=1e-12)
                else:
                    ok = inside & target.valid[iv, iu]
                    v_ref, n_ref = target.points[iv, iu], target.normals[iv, iu]
                n_now = n_cam @ R.T
                ok &= (n_now * n_ref).sum(-1) > np.cos(np.deg2rad(c.icp_max_normal_angle_deg))
                if c.icp_symmetric:
                    n_ref = n_ref + n_now
                    n_ref = n_ref / n_ref.norm(dim=-1, keepdim=True).clamp(min=1e-12)
                offset = p - v_ref
                r = (n_ref * offset).sum(-1)
                ok &= offset.norm(dim=-1) < c.icp_max_distance
                sigma = torch.sqrt(sigma_now ** 2 + self._sigma(target.smooth_depth[iv, iu]) ** 2)
                scaled = r / sigma
                ok &= scaled.abs() < c.icp_outlier_sigmas
                if not ok.any():
                    continue
                r, sigma, scaled = r[ok].double(), sigma[ok].double(), scaled[ok].double()
                # The Jacobian in the rig frame: dr/d(rho, phi) = (n_rig, q x n_rig).
                R_world_ref = ref.T_world_rig[:3, :3] @ target.camera.T_base_cam[:3, :3]
                n_rig = n_ref[ok].double() @ torch.as_tensor(T_world_rig[:3, :3].T @ R_world_ref,
                                                             device=device).T
                J = torch.cat([n_rig, torch.linalg.cross(q[ok].double(), n_rig, dim=-1)], dim=-1)
                huber = torch.clamp(c.icp_huber / scaled.abs().clamp(min=1e-12), max=1.0)
                w = huber / sigma ** 2
                H += (J.T @ (J * w[:, None])).cpu().numpy()
                g += (J.T @ (w * r)).cpu().numpy()
                chi2 += float((w * r * r).sum())
                cost += _huber_cost(scaled, c.icp_huber)
                pixels += int(ok.sum())
                if c.icp_photometric_sigma > 0:
                    R_cam_rig = torch.as_tensor(R_world_ref.T @ T_world_rig[:3, :3], device=device)
                    Hp, gp, costp = self._photometric(current, target, ok, p, q, R_cam_rig)
                    H += Hp
                    g += gp
                    cost += costp
        return _Normal(H, g, cost / max(pixels, 1), pixels, chi2)

    def _photometric(self, current: ValidPixels, target: CameraGeometry, ok: torch.Tensor, p: torch.Tensor,
                     q: torch.Tensor, R_cam_rig: torch.Tensor) -> tuple[np.ndarray, np.ndarray, float]:
        """Grey-level residuals of the pairs the depth term associated: the current pixel's grey
        against the reference image at the point's (continuous) projection. On a wall, depth
        leaves the slide along it free; the wall's texture does not."""
        c = self.config
        cam = target.camera
        p = p[ok]
        z = p[:, 2]
        u = p[:, 0] / z * cam.fx + cam.cx
        v = p[:, 1] / z * cam.fy + cam.cy
        sampled = _bilinear(target.shading, u, v)
        grey_now = current.intensity[ok]
        r = (sampled[:, 0] - grey_now).double()
        gu, gv = sampled[:, 1].double(), sampled[:, 2].double()
        keep = (gu * gu + gv * gv) > c.icp_photometric_min_gradient ** 2
        if not keep.any():
            return np.zeros((6, 6)), np.zeros(6), 0.0
        x, y, z = p[keep, 0].double(), p[keep, 1].double(), z[keep].double()
        gu, gv, r = gu[keep], gv[keep], r[keep]
        # d r / d p (reference camera frame) = grad I . d pi / d p
        dp = torch.stack([gu * cam.fx / z, gv * cam.fy / z, -(gu * cam.fx * x + gv * cam.fy * y) / (z * z)], dim=-1)
        a = dp @ R_cam_rig                          # into the rig frame
        J = torch.cat([a, torch.linalg.cross(q[ok][keep].double(), a, dim=-1)], dim=-1)
        scaled = r / c.icp_photometric_sigma
        w = torch.clamp(c.icp_huber / scaled.abs().clamp(min=1e-12), max=1.0) / c.icp_photometric_sigma ** 2
        H = (J.T @ (J * w[:, None])).cpu().numpy()
        g = (J.T @ (w * r)).cpu().numpy()
        return H, g, _huber_cost(scaled, c.icp_huber)

    def _sigma(self, z: torch.Tensor) -> torch.Tensor:
        return self.config.icp_sigma_depth + self.config.icp_sigma_depth_quadratic * z * z


def _huber_cost(scaled: torch.Tensor, k: float) -> float:
    a = scaled.abs()
    return float(torch.where(a <= k, 0.5 * a ** 2, k * (a - 0.5 * k)).sum())


def _bilinear(image: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(N, C) samples of an (H, W, C) image at continuous pixel coordinates (clamped)."""
    H, W = image.shape[:2]
    u = u.clamp(0, W - 1.001)
    v = v.clamp(0, H - 1.001)
    u0, v0 = u.floor(), v.floor()
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    # Rows of the flattened image by one index each: a third of the time of image[v, u]
    # (the tracker's largest single cost, called per camera, reference and iteration).
    flat = image.reshape(H * W, -1)
    i = (v0 * W + u0).long()
    top = torch.lerp(flat.index_select(0, i), flat.index_select(0, i + 1), fu)
    bottom = torch.lerp(flat.index_select(0, i + W), flat.index_select(0, i + W + 1), fu)
    return torch.lerp(top, bottom, fv)


def _flat(matrix: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(matrix, dtype=np.float64).ravel()]


@functools.cache
def _icp_module():
    """The compiled CPU kernels, or None where they are not built (torch computes then)."""
    from .raster.cpu_backend import RasterizerNotBuilt, load_extension
    try:
        module = load_extension()
    except RasterizerNotBuilt:
        return None
    return module if hasattr(module, "icp_normal_equations") else None


def _t(array: np.ndarray, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(array), dtype=dtype, device=device)
