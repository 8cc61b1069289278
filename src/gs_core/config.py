"""Every parameter of the SLAM in one place, with the paper's values as defaults.

A YAML file overrides any subset: `rigsplat run SEQ --config cfg.yaml`, or a node's
`config` parameter. Unknown keys are refused (a typo must not silently fall back).
"""
from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key."""


@dataclass
class TrackingConfig:
    # Per pyramid level; Adam rarely meets the convergence test before the cap.
    iterations: list[int] = field(default_factory=lambda: [20, 12, 6])
    scales: list[float] = field(default_factory=lambda: [0.25, 0.5, 1.0])  # resolution per level
    lr_translation: float = 1e-3          # Adam step at the coarsest level, metres
    lr_rotation: float = 2e-3             # Adam step at the coarsest level, radians
    lr_decay_per_level: float = 0.4       # each finer level takes steps this much smaller
    # Compare with the observation splatted like the map ("splatted") or as measured ("raw").
    # Isotropic splats on a slanted surface let nearer neighbours occlude a pixel's own
    # Gaussian, which shifts a render by up to a pixel; the raw images lack that shift, so
    # the loss is least a centimetre or more from the true pose. Splatting the observation
    # the way the map was made puts the same shift on both sides.
    target: str = "splatted"
    # Which Gaussians tracking renders: "fresh" copies of the densified Gaussians as they were
    # added, or the "optimised" map. Mapping makes the optimised map reproduce the raw images,
    # which no longer matches a splatted target: tracking against it drifts.
    map: str = "fresh"
    silhouette_threshold: float = 0.99    # paper: pixels with S(p) < 0.99 are ignored
    depth_weight: float = 1.0             # L_track = 1 L1(depth) + 0.5 L1(colour)
    color_weight: float = 0.5
    converged_translation: float = 5e-5   # stop a level once an update moves less than this (m)
    converged_rotation: float = 5e-5      # ... and rotates less than this (rad)
    cameras: list[str] = field(default_factory=list)   # empty: every camera of the rig
    # How the motor prior is combined with the past: "none" takes the bare encoder pose,
    # "last" applies the last correction, "velocity" the last correction extrapolated at
    # constant velocity. A prediction further than `prior_gate` sigmas from the bare prior
    # falls back to it. The axis wobble is new each frame: carrying a correction over adds
    # last frame's wobble to this one's.
    prior: str = "none"
    prior_gate: float = 5.0
    use_motor_prior: bool = True          # False: constant velocity of the rig pose (SplaTAM-like)
    # The encoder pose as a Gaussian prior in the loss: weight * |xi / sigma|^2, xi the
    # deviation from T_world_base * Rot(axis, angle). It keeps frame-to-map tracking from
    # wandering where the images say little; too strong and it is all tracking follows.
    prior_weight: float = 0.001
    prior_sigma_translation: float = 0.003   # metres: the axis wobble of a real motor
    prior_sigma_rotation: float = 0.005      # radians (0.3 degrees)
    # "render": the paper's render-and-compare against the Gaussian map (the keys above);
    # "geometric": point-to-plane Gauss-Newton of the three cameras' depth against earlier
    # frames' depth (gs_core/geometric_tracking.py; the icp_* and encoder_* keys below): on
    # the simulator's turns it is several times more accurate than render, and faster.
    method: str = "geometric"
    # Geometric method. Pyramid factors (1 = full resolution) and Gauss-Newton steps per level.
    icp_factors: list[int] = field(default_factory=lambda: [4, 2, 1])
    icp_iterations: list[int] = field(default_factory=lambda: [6, 4, 3])
    icp_normal_window: int = 5            # pixels: the vertex map is box-smoothed for normals
    icp_edge_jump: float = 0.04           # relative depth jump to a neighbour that marks an edge
    icp_max_distance: float = 0.05        # m: a pair further apart is no correspondence
    icp_max_normal_angle_deg: float = 30.0
    icp_outlier_sigmas: float = 6.0       # gate on |r| / sigma
    icp_huber: float = 2.0                # Huber kernel, in sigmas
    icp_damping: float = 1e-6             # Levenberg-Marquardt damping, relative to trace(H) / 6
    # Where a projected point meets the reference: the "nearest" pixel's point and normal, or
    # their "bilinear" blend at the projection: with "nearest", a half-pixel offset along a
    # slightly wrong normal pulls every point of a wall the same way.
    icp_association: str = "bilinear"
    icp_symmetric: bool = False           # residual along the mean of both normals (no gain found)
    # Who computes the normal equations: "auto" is the compiled kernel (raster/icp_kernel.cpp)
    # where the tensors are on the CPU and it is built, else torch; "torch" always torch (the
    # specification the kernel is tested against).
    icp_normal_equations: str = "auto"
    # Grey-level term on the same pairs (0 switches it off): sigma in [0, 1] grey units, and the
    # least image gradient (per pixel) a pair needs to say anything. Depth alone leaves a slide
    # along a wall loosely held, and on noisy depth that drifts; on clean depth the term
    # costs a little (its own bias is not understood yet).
    icp_photometric_sigma: float = 0.03
    icp_photometric_min_gradient: float = 0.01
    # Axial depth noise sigma(z) = a + b z^2 (m), for the weights: Kinect-like sensors
    # (Nguyen et al. 2012, about 0.0012 + 0.0019 (z - 0.4)^2, plus disparity quantisation).
    icp_sigma_depth: float = 0.001
    icp_sigma_depth_quadratic: float = 0.0025
    # The local reference: frames kept once they are this far (rotation or translation) from
    # every kept one; the tracker aligns to up to `count` of them within `max_deg`, and to the
    # last frame when `last` is set.
    icp_reference_spacing_deg: float = 10.0
    icp_reference_spacing_m: float = 0.1
    icp_reference_max_deg: float = 25.0
    icp_reference_count: int = 3
    icp_reference_last: bool = True
    # Which kept references a frame may align to: "novel", only frames within loop.tau_t
    # frames of it (the paper's timestamp split carried over to the geometric method), or
    # "all": a rig that has turned once then aligns to the first turn's frames, which closes
    # the loop in tracking but snaps only the last frames onto the first; loop closure then
    # spreads the correction over the turn.
    icp_references: str = "novel"
    # The encoder in the geometric method: "absolute" is a prior on T_world_base Rot(axis, s a),
    # "increment" on the last pose times the encoder's turn since the last frame (blind to a
    # creeping base), "none" only starts from it. All start from the increment; with the
    # adaptive sigmas below none of them holds tracking to a drifting encoder.
    encoder_prior: str = "increment"
    # Estimate the encoder's scale s online from the tracked angles (least squares of tracked
    # against reported turn since the first frame, pulled to 1 by `encoder_scale_weight` rad^2).
    encoder_scale_estimate: bool = True
    encoder_scale_weight: float = 0.01
    # The prior's sigmas follow the RMS of the last `window` frames' distance between tracked
    # pose and prior, between these floors and prior_sigma_* (gs_core/encoder_model.py): an
    # exact encoder is then trusted as much as it deserves, a noisy one no more.
    encoder_sigma_adaptive: bool = True
    encoder_sigma_window: int = 20
    encoder_sigma_floor_translation: float = 0.0001   # m
    encoder_sigma_floor_rotation: float = 0.00003     # rad
    # Tracking health (gs_core/tracking_health.py): a frame is degraded or lost when its pairs
    # fall below these fractions of the recent median, its residual variance rises above
    # these multiples of it, or its pose is this far from the encoder's increment; lost
    # frames take the encoder's pose. Set from the simulator's turns (no frame of room3,
    # room3n1 or office3n1 leaves tracking) and a corrupted stream (tests/test_tracking_health.py).
    health_window: int = 20
    health_pixels_degraded: float = 0.4
    health_pixels_lost: float = 0.15
    health_residual_degraded: float = 4.0
    health_residual_lost: float = 25.0
    health_encoder_degraded_m: float = 0.01
    health_encoder_degraded_deg: float = 1.0
    health_encoder_lost_m: float = 0.05
    health_encoder_lost_deg: float = 5.0
    health_recover_frames: int = 2


@dataclass
class MappingConfig:
    cameras: list[str] = field(default_factory=list)   # densified and mapped; empty: every camera
    iterations: int = 8
    iterations_keyframe: int = 20         # more work where a keyframe is stored
    lambda_side: float = 0.5              # paper: lambda, weight of the up/down cameras (0.4 real)
    ssim_weight: float = 0.2              # L_m = 0.8 L1(colour) + 0.2 D-SSIM + 2 L1(depth)
    depth_weight: float = 2.0
    # Adam steps of the mapping (the best pair of a sweep on room3).
    lr_means: float = 2e-4
    lr_colors: float = 5e-3
    lr_opacity: float = 5e-2
    # Log-scale step. Splats start two pixels wide (densify.subsample) and must shrink where
    # the texture is finer.
    lr_scales: float = 1e-2
    anti_forgetting: bool = True          # one keyframe and one rand-list frame not overlapping
    # Where an anti-forgetting view holds history and novel Gaussians, only the novel ones are
    # used: "novel" renders only them (the paper's wording), "all" renders the whole map and
    # updates only them. Rendered alone, novel Gaussians are trained to stand in for the history
    # ones behind and around them and turn into floaters over old views.
    forgetting_render: str = "all"
    overlap_threshold: float = 0.2        # fraction of pixels of one view that reproject into another
    # Which stored views each frame revisits against forgetting (gs_core/refinement.py):
    # "random" (the paper: one non-overlapping keyframe and one rand-list frame, middle
    # camera) or "stalest" (the frames visited longest ago, all their cameras, as many as
    # keep each within `max_unseen_frames` of its last visit, at least `revisits_min`).
    revisit: str = "stalest"
    max_unseen_frames: int = 25
    revisits_min: int = 2
    # What a stalest-first revisit may change: "novel" (the paper's rule for views that hold
    # history and novel Gaussians) or "all".
    revisit_updates: str = "all"
    # How many of a frame's other targets (the overlapping keyframe, the revisits) join each
    # mapping iteration beside the frame itself, taken in turn; 0: all of them, every
    # iteration (the paper's schedule). One costs a few tenths of a dB for half the mapping
    # renders, which densify.detail_gradient more than wins back.
    targets_per_iteration: int = 1
    # Map refinement (stalest first, one stored frame per step): steps after every frame
    # (a fixed count keeps a replay deterministic), and at the end of a scan (`rigsplat run`,
    # `rigsplat launch`, /gs_loop/optimise) within seconds and, if non-zero, steps.
    refine_per_frame: int = 0
    refine_end_seconds: float = 60.0
    refine_end_iterations: int = 800
    # The end-of-scan refinement's step sizes fall geometrically to this fraction of the
    # mapping ones as its budget (steps or seconds, whichever is nearer) is spent; 1 keeps
    # them constant (with constant steps, more refinement lowered PSNR again).
    refine_end_lr_final: float = 0.1
    prune_every: int = 5
    min_opacity: float = 0.005
    max_scale: float = 0.1                # metres (sigma)


@dataclass
class DensifyConfig:
    silhouette_threshold: float = 0.5     # SplaTAM: add where S < 0.5 ...
    depth_error_factor: float = 50.0      # ... or where the observation is nearer by > 50 x median error
    subsample: int = 2                    # back-project every n-th pixel (radius grows to match)
    # Where the colour changes by more than this per pixel (0..1), every pixel, one pixel wide
    # (0: off, the paper's uniform grid; mapping.sample_grids): fine texture gets splats of
    # its own size.
    detail_gradient: float = 0.1
    # Residual densification, once at the start of the end-of-scan refinement: where a
    # stored view's render misses the colour by more than this (mean absolute over the
    # channels, 0..1) on a surface the map already has (silhouette > 0.9, depth within
    # `residual_depth_tolerance` of the observed), one-pixel splats are back-projected there
    # (0: off), at most `residual_max_fraction` of the map's size in all. Off by default: it
    # gains a tenth of a dB for 30 % more Gaussians.
    residual_threshold: float = 0.0
    residual_depth_tolerance: float = 0.05
    residual_max_fraction: float = 0.3
    initial_opacity: float = 0.5
    max_depth: float = 8.0                # metres: beyond this, depth is not trusted


@dataclass
class KeyframeConfig:
    every: int = 5                        # paper: every 5th frame is a keyframe (all cameras)
    rand_list_per_interval: int = 1       # middle-camera frames kept from between two keyframes


@dataclass
class LoopConfig:
    enabled: bool = True
    # Split the map by anchor age (the paper's timestamps): tracking and the anti-forgetting
    # views render only novel Gaussians. False (ablation row 1) renders the whole map.
    timestamps: bool = True
    tau_t: int = 60                       # frames: history vs novel Gaussians by anchor age
    tau_r: float = 0.8                    # reprojection ratio N_h / N_n for a candidate
    tau_ssim: float = 25.0                # SSIM (percent) of history vs novel render a candidate needs
    visibility_tolerance: float = 0.05    # a projected mean counts if within 5 % of the observed depth
                                          # (0: the paper's plain count, see loop/detection.py)
    min_history_hits: int = 500           # too few visible history Gaussians say nothing
    render_downsample: int = 2            # the SSIM renders are made at 1/2 resolution
    window: int = 5                       # close on the best of at most this many consecutive candidates
    min_interval: int = 10                # frames between two loop closures
    # The loop edge: "geometric" aligns the candidate's three cameras (point-to-plane, as
    # geometric tracking) to the stored frame nearest its pose among those at least tau_t
    # frames older; "render" is the paper's: tracking against the history Gaussians.
    edge_method: str = "geometric"
    edge_reference_spacing_deg: float = 10.0   # the loop server keeps a frame every this many degrees
    # A loop edge within this many loop sigmas of the odometry (translation and rotation) has
    # nothing to correct: closing it would only add the edge's and the bundle adjustment's
    # noise. 0 closes every loop.
    min_correction_sigmas: float = 0.5
    odometry_sigma_rotation: float = 0.002     # rad, per odometry edge
    odometry_sigma_translation: float = 0.002  # m
    loop_sigma_rotation: float = 0.001         # rad, per loop edge
    loop_sigma_translation: float = 0.001      # m
    huber_scale: float = 3.0              # robust kernel of loop edges, in sigmas
    reject_sigma: float = 5.0             # a loop edge this many sigmas off the odometry is dropped
    gaussian_update: bool = True          # mu* = T_opt T_origin^-1 mu after the pose graph
    # Map refinement after a closure (the paper: 3000 iterations), over the stored frames
    # the correction moved by more than `refine_moved_m` ("moved") or over all ("all").
    refine_iterations: int = 0
    refine_views: str = "moved"
    refine_moved_m: float = 0.0005
    # Bin-wise pose refinement against the map, then a last pose graph (the paper). Off by
    # default: rendering the middle camera against the map measures a pose less well than the
    # geometric edge and the odometry it would override.
    bundle_adjustment: bool = False
    bin_size: int = 5                     # N: frames per bin, optimised as one batch
    # Coarse to fine: per level the resolution and the most iterations of the bin's Adam (a
    # render costs about 25 ms even at 80x60, so few and small).
    bundle_scales: list[float] = field(default_factory=lambda: [0.25, 0.5])
    bundle_iterations: list[int] = field(default_factory=lambda: [5, 3])
    # The bin's neighbours held to the pose graph's relative poses (odometry sigmas), weighted
    # like tracking.prior_weight; 0 is the paper's bare sum of per-frame losses, which under a
    # fixed map separates per frame (bin_size then only sets the shared stopping).
    bundle_odometry_weight: float = 0.001
    # What BA's poses are pulled to, weighted as tracking's encoder prior: "pose_graph" (the
    # corrected pose BA starts from), "encoder" (the encoder pose, as tracking; the paper's
    # BA names none) or "none". The encoder puts an encoder's scale error back.
    bundle_prior: str = "pose_graph"
    # The last pose graph holds the adjusted poses with these sigmas (the paper fixes them;
    # 1e-6 gave the same F_j error as 2e-4 on the turn above, with bundle_prior none).
    bundle_sigma_rotation: float = 2e-4        # rad
    bundle_sigma_translation: float = 2e-4     # m


@dataclass
class ExposureConfig:
    # Real cameras change their exposure from frame to frame (auto-exposure): each camera
    # image's gain (observed = gain * radiance) is fitted against the map's render where the
    # map covers the image, and the image is brought to the map's brightness before tracking
    # and before mapping (gs_core.exposure; "none": images as recorded, the paper's).
    mode: str = "gain"
    render_downsample: int = 4       # the fit compares 1/n-size renders with box-averaged images
    min_pixels: int = 300            # fewer comparable pixels (a new view): gain 1, bias 0
    max_gain_change: float = 0.5     # a fit outside 1 +- this is not a brightness change: refused
    # The lens's falloff (gs_core.vignetting): "estimate" it from the first frames when the
    # calibration gives none; "calibration": only rig.yaml's.
    vignetting: str = "estimate"
    vignetting_frames: int = 16
    vignetting_min_falloff: float = 0.03     # less darkening at the corners is taken as none


@dataclass
class SlamConfig:
    device: str = "auto"                  # auto | cpu | cuda
    backend: str = "auto"                 # rasterizer: auto | cpu | reference | gsplat
    threads: int = 0                      # torch threads; 0: follow the free cores (gs_core/threads.py)
    max_frames: int = 0                   # 0 = the whole sequence
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    exposure: ExposureConfig = field(default_factory=ExposureConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None, source: str = "<dict>") -> "SlamConfig":
        return _build(cls, data or {}, source, "")

    @classmethod
    def load(cls, path: str | Path, base: "SlamConfig | None" = None) -> "SlamConfig":
        """The YAML file's keys over `base` (default: the paper's defaults)."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read the configuration: {exc}") from exc
        except RecursionError as exc:
            raise ConfigError(f"{path}: nested too deeply to be the configuration") from exc
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{path}: must be a mapping at the top level")
        return _build(cls, data or {}, str(path), "", copy.deepcopy(base) if base is not None else None)


def baseline_splatam_like() -> SlamConfig:
    """The comparison baseline: the middle camera only (tracked, densified and mapped),
    render-and-compare tracking at constant velocity of the pose, the whole map rendered (no
    timestamps), no loop, SplaTAM's uniform densification grid."""
    from .rig import MIDDLE_CAMERA
    config = SlamConfig()
    config.tracking.method = "render"
    config.tracking.cameras = [MIDDLE_CAMERA]
    config.mapping.cameras = [MIDDLE_CAMERA]
    config.tracking.use_motor_prior = False
    config.loop.enabled = False
    config.loop.timestamps = False
    config.mapping.anti_forgetting = False
    config.densify.detail_gradient = 0.0
    return config


def _build(cls, data: dict, source: str, prefix: str, defaults=None):
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: '{prefix.rstrip('.') or '<top level>'}' must be a mapping")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(prefix + k for k in sorted(unknown))}")
    defaults = cls() if defaults is None else defaults
    values = {}
    for name, value in data.items():
        default = getattr(defaults, name)
        key = prefix + name
        if dataclasses.is_dataclass(default):
            values[name] = _build(type(default), value, source, key + ".", default)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{source}: '{key}' must be true or false, got {value!r}")
            values[name] = value
        elif isinstance(default, (int, float)):
            values[name] = _number(value, type(default), key, source)
        elif isinstance(default, list):
            if not isinstance(value, list):
                raise ConfigError(f"{source}: '{key}' must be a list, got {value!r}")
            if len(value) > MAX_LIST:
                raise ConfigError(f"{source}: '{key}' has {len(value)} entries (at most {MAX_LIST})")
            values[name] = [_list_item(v, default, f"{key}[{k}]", source, key) for k, v in enumerate(value)]
        else:
            if not isinstance(value, str):
                raise ConfigError(f"{source}: '{key}' must be a string, got {value!r}")
            if key in CHOICES and value not in CHOICES[key]:
                raise ConfigError(f"{source}: '{key}' must be one of {', '.join(CHOICES[key])}, got {value!r}")
            values[name] = value
    return dataclasses.replace(defaults, **values)


# Ranges (inclusive) of the keys a wrong value would hurt: a negative thread count, a
# trillion iterations, a threshold outside [0, 1]. Any other number must be finite and within
# +-GENERIC_LIMIT, so no key takes an absurd value silently.
GENERIC_LIMIT = 1e6
MAX_LIST = 64
_ITERATIONS = (0, 100_000)
_POSITIVE_RATE = (1e-12, 1.0)
_FRACTION = (0.0, 1.0)
_SIGMA = (1e-9, 10.0)
RANGES: dict[str, tuple[float, float]] = {
    "threads": (0, 256), "max_frames": (0, 10_000_000),
    "tracking.iterations": _ITERATIONS, "tracking.scales": (1e-3, 1.0),
    "tracking.lr_translation": _POSITIVE_RATE, "tracking.lr_rotation": _POSITIVE_RATE,
    "tracking.lr_decay_per_level": (1e-6, 1.0), "tracking.silhouette_threshold": _FRACTION,
    "tracking.depth_weight": (0.0, 1e3), "tracking.color_weight": (0.0, 1e3),
    "tracking.converged_translation": (0.0, 1.0), "tracking.converged_rotation": (0.0, 1.0),
    "tracking.prior_gate": (0.0, 1e6), "tracking.prior_weight": (0.0, 1e6),
    "tracking.prior_sigma_translation": _SIGMA, "tracking.prior_sigma_rotation": _SIGMA,
    "mapping.iterations": _ITERATIONS, "mapping.iterations_keyframe": _ITERATIONS,
    "mapping.lambda_side": (0.0, 100.0), "mapping.ssim_weight": (0.0, 100.0), "mapping.depth_weight": (0.0, 1e3),
    "mapping.lr_means": _POSITIVE_RATE, "mapping.lr_colors": _POSITIVE_RATE, "mapping.lr_opacity": _POSITIVE_RATE,
    "mapping.lr_scales": _POSITIVE_RATE, "mapping.overlap_threshold": _FRACTION, "mapping.prune_every": (1, 100_000),
    "mapping.min_opacity": _FRACTION, "mapping.max_scale": (1e-6, 100.0),
    "mapping.max_unseen_frames": (1, 100_000), "mapping.revisits_min": (0, 1000),
    "mapping.targets_per_iteration": (0, 1000),
    "mapping.refine_per_frame": _ITERATIONS, "mapping.refine_end_seconds": (0.0, 86_400.0),
    "mapping.refine_end_iterations": (0, 10_000_000), "mapping.refine_end_lr_final": (1e-6, 1.0),
    "loop.refine_moved_m": (0.0, 100.0),
    "densify.silhouette_threshold": _FRACTION, "densify.depth_error_factor": (0.0, 1e6),
    "densify.detail_gradient": (0.0, 1.0), "densify.residual_threshold": (0.0, 1.0),
    "densify.residual_depth_tolerance": (0.0, 1.0), "densify.residual_max_fraction": (0.0, 10.0),
    "densify.subsample": (1, 64), "densify.initial_opacity": (1e-6, 1.0 - 1e-6), "densify.max_depth": (1e-3, 1000.0),
    "keyframes.every": (1, 100_000), "keyframes.rand_list_per_interval": (0, 1000),
    "loop.tau_t": (1, 10_000_000), "loop.tau_r": (0.0, 1e6), "loop.tau_ssim": (0.0, 100.0),
    "loop.visibility_tolerance": (0.0, 10.0), "loop.min_history_hits": (0, 100_000_000),
    "loop.render_downsample": (1, 64), "loop.window": (1, 100_000), "loop.min_interval": (0, 10_000_000),
    "loop.odometry_sigma_rotation": _SIGMA, "loop.odometry_sigma_translation": _SIGMA,
    "loop.loop_sigma_rotation": _SIGMA, "loop.loop_sigma_translation": _SIGMA,
    "loop.huber_scale": (1e-6, 1e6), "loop.reject_sigma": (1e-6, 1e6),
    "loop.refine_iterations": _ITERATIONS, "loop.bin_size": (1, 100_000), "loop.bundle_iterations": _ITERATIONS,
    "tracking.icp_factors": (1, 64), "tracking.icp_iterations": _ITERATIONS, "tracking.icp_normal_window": (1, 63),
    "tracking.icp_edge_jump": (0.0, 10.0), "tracking.icp_max_distance": (1e-6, 10.0),
    "tracking.icp_max_normal_angle_deg": (0.0, 180.0), "tracking.icp_outlier_sigmas": (1e-3, 1e6),
    "tracking.icp_huber": (1e-6, 1e6), "tracking.icp_damping": (0.0, 1e6),
    "tracking.icp_photometric_sigma": (0.0, 10.0), "tracking.icp_photometric_min_gradient": (0.0, 10.0),
    "tracking.icp_sigma_depth": _SIGMA, "tracking.icp_sigma_depth_quadratic": (0.0, 10.0),
    "tracking.icp_reference_spacing_deg": (0.0, 360.0), "tracking.icp_reference_spacing_m": (0.0, 100.0),
    "tracking.icp_reference_max_deg": (0.0, 360.0), "tracking.icp_reference_count": (1, 1000),
    "tracking.encoder_scale_weight": (0.0, 1e6), "tracking.encoder_sigma_window": (1, 100_000),
    "tracking.encoder_sigma_floor_translation": _SIGMA, "tracking.encoder_sigma_floor_rotation": _SIGMA,
    "tracking.health_window": (1, 100_000), "tracking.health_pixels_degraded": (0.0, 1.0),
    "tracking.health_pixels_lost": (0.0, 1.0), "tracking.health_residual_degraded": (1.0, 1e6),
    "tracking.health_residual_lost": (1.0, 1e6), "tracking.health_encoder_degraded_m": (0.0, 100.0),
    "tracking.health_encoder_degraded_deg": (0.0, 180.0), "tracking.health_encoder_lost_m": (0.0, 100.0),
    "tracking.health_encoder_lost_deg": (0.0, 180.0), "tracking.health_recover_frames": (1, 1000),
    "loop.bundle_scales": (1e-3, 1.0), "loop.bundle_odometry_weight": (0.0, 1e6),
    "loop.bundle_sigma_rotation": _SIGMA, "loop.bundle_sigma_translation": _SIGMA,
    "loop.edge_reference_spacing_deg": (0.0, 360.0), "loop.min_correction_sigmas": (0.0, 1e3),
    "exposure.render_downsample": (1, 64), "exposure.min_pixels": (1, 100_000_000),
    "exposure.max_gain_change": (0.0, 0.99), "exposure.vignetting_frames": (3, 10_000),
    "exposure.vignetting_min_falloff": (0.0, 1.0),
}
CHOICES: dict[str, tuple[str, ...]] = {
    "device": ("auto", "cpu", "cuda"), "backend": ("auto", "cpu", "reference", "gsplat"),
    "tracking.target": ("splatted", "raw"), "tracking.map": ("fresh", "optimised"),
    "tracking.prior": ("none", "last", "velocity"), "mapping.forgetting_render": ("novel", "all"),
    "loop.bundle_prior": ("pose_graph", "encoder", "none"),
    "tracking.method": ("geometric", "render"), "tracking.encoder_prior": ("increment", "absolute", "none"),
    "tracking.icp_association": ("bilinear", "nearest"), "tracking.icp_normal_equations": ("auto", "torch"),
    "tracking.icp_references": ("all", "novel"),
    "loop.edge_method": ("geometric", "render"), "mapping.revisit": ("random", "stalest"),
    "mapping.revisit_updates": ("novel", "all"), "loop.refine_views": ("moved", "all"),
    "exposure.mode": ("gain", "none"), "exposure.vignetting": ("estimate", "calibration"),
}


def _list_item(value, default: list, key: str, source: str, range_key: str):
    """An entry of a list key: a string where the list holds strings (camera names), else a number."""
    if isinstance(value, str) and not (default and not isinstance(default[0], str)):
        return value
    return _number(value, type(default[0]) if default else float, key, source, range_key)


def _number(value, kind: type, key: str, source: str, range_key: str | None = None):
    """`value` as an int or float within the key's range, or a ConfigError naming the key."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{source}: '{key}' must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{source}: '{key}' must be finite, got {value!r}")
    if kind is int:
        if value != int(value):
            raise ConfigError(f"{source}: '{key}' must be a whole number, got {value!r}")
        value = int(value)
    else:
        value = float(value)
    low, high = RANGES.get(range_key or key, (-GENERIC_LIMIT, GENERIC_LIMIT))
    if not low <= value <= high:
        raise ConfigError(f"{source}: '{key}' must be within [{low:g}, {high:g}], got {value!r}")
    return value
