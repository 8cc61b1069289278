"""Every setting of the SLAM in one place, with the paper's values as defaults.

Each setting is declared once, as a dataclass field made by `setting(default, description,
range)`: its type (a `Literal` lists the choices of a mode), its default, what it does and,
for numbers, the values it takes. Loading (`SlamConfig.from_dict` / `load`) and `check()` read
those declarations, the documentation's table is generated from them (`settings_table`,
scripts/parameter_tables.py), and the consumers take a checked config as it is.

A YAML file overrides any subset: `rigsplat run SEQ --config cfg.yaml`, or a node's
`config` parameter. Unknown keys are refused (a typo must not silently fall back).
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from .yaml_file import read_yaml


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key."""


# Any number without a range of its own must be finite and within +-GENERIC_LIMIT, so no key
# takes an absurd value silently; a list has at most MAX_LIST entries.
GENERIC_LIMIT = 1e6
MAX_LIST = 64
ITERATIONS = (0, 100_000)
POSITIVE_RATE = (1e-12, 1.0)
FRACTION = (0.0, 1.0)
SIGMA = (1e-9, 10.0)


def setting(default, description: str, value_range: tuple[float, float] | None = None):
    """A dataclass field declaring one setting: its default, what it does, and (numbers, and
    the entries of a list of numbers) the inclusive range of its values. A `Literal[...]`
    annotation on the field gives the choices of a string."""
    metadata = {"description": description, "range": value_range}
    if isinstance(default, list):
        return field(default_factory=functools.partial(list, default), metadata=metadata)
    return field(default=default, metadata=metadata)


@dataclass
class TrackingConfig:
    # Per pyramid level; Adam rarely meets the convergence test before the cap.
    iterations: list[int] = setting([20, 12, 6], "Adam steps of render tracking per pyramid level", ITERATIONS)
    scales: list[float] = setting([0.25, 0.5, 1.0],
        "render tracking: image resolution per pyramid level (fraction of full)", (0.001, 1))
    lr_translation: float = setting(1e-3, "render tracking: Adam step at the coarsest level (m)", POSITIVE_RATE)
    lr_rotation: float = setting(2e-3, "render tracking: Adam step at the coarsest level (rad)", POSITIVE_RATE)
    lr_decay_per_level: float = setting(0.4,
        "render tracking: each finer level's step is this fraction of the coarser one's", (1e-06, 1))
    # Compare with the observation splatted like the map ("splatted") or as measured ("raw").
    # Isotropic splats on a slanted surface let nearer neighbours occlude a pixel's own
    # Gaussian, which shifts a render by up to a pixel; the raw images lack that shift, so
    # the loss is least a centimetre or more from the true pose. Splatting the observation
    # the way the map was made puts the same shift on both sides.
    target: Literal["splatted", "raw"] = setting("splatted",
        "render tracking compares with the observation splatted like the map, or raw as measured")
    # Which Gaussians tracking renders: "fresh" copies of the densified Gaussians as they were
    # added, or the "optimised" map. Mapping makes the optimised map reproduce the raw images,
    # which no longer matches a splatted target: tracking against it drifts.
    map: Literal["fresh", "optimised"] = setting("fresh",
        "render tracking renders fresh copies of the densified Gaussians or the optimised map")
    silhouette_threshold: float = setting(0.99,
        "render tracking ignores pixels whose silhouette is below this (paper: 0.99)", FRACTION)
    depth_weight: float = setting(1.0, "render tracking loss: weight of L1 depth (paper: 1)", (0, 1000))
    color_weight: float = setting(0.5, "render tracking loss: weight of L1 colour (paper: 0.5)", (0, 1000))
    converged_translation: float = setting(5e-5,
        "render tracking: a level stops once an update moves less than this (m)", FRACTION)
    converged_rotation: float = setting(5e-5,
        "render tracking: a level stops once an update turns less than this (rad)", FRACTION)
    cameras: list[str] = setting([], "the cameras tracking uses (empty: every camera of the rig)")
    # How the motor prior is combined with the past: "none" takes the bare encoder pose,
    # "last" applies the last correction, "velocity" the last correction extrapolated at
    # constant velocity. A prediction further than `prior_gate` sigmas from the bare prior
    # falls back to it. The axis wobble is new each frame: carrying a correction over adds
    # last frame's wobble to this one's.
    prior: Literal["none", "last", "velocity"] = setting("none",
        "how the motor prior carries the last correction over: none, last, or velocity (extrapolated)")
    prior_gate: float = setting(5.0,
        "a carried-over prediction further than this many sigmas "
        "from the bare encoder prior falls back to it", (0, 1e6))
    use_motor_prior: bool = setting(True,
        "start each frame from the encoder pose (false: constant velocity of the rig pose, SplaTAM-like)")
    # The encoder pose as a Gaussian prior in the loss: weight * |xi / sigma|^2, xi the
    # deviation from T_world_base * Rot(axis, angle). It keeps frame-to-map tracking from
    # wandering where the images say little; too strong and it is all tracking follows.
    prior_weight: float = setting(0.001,
        "render tracking: weight of the encoder pose as a Gaussian prior in the loss", (0, 1e6))
    prior_sigma_translation: float = setting(0.003,
        "sigma of the encoder pose prior, translation (m; the adaptive sigmas' ceiling)", SIGMA)
    prior_sigma_rotation: float = setting(0.005,
        "sigma of the encoder pose prior, rotation (rad; the adaptive sigmas' ceiling)", SIGMA)
    # "render": the paper's render-and-compare against the Gaussian map (the keys above);
    # "geometric": point-to-plane Gauss-Newton of the three cameras' depth against earlier
    # frames' depth (gs_core/geometric_tracking.py; the icp_* and encoder_* keys below): on
    # the simulator's turns it is several times more accurate than render, and faster.
    method: Literal["geometric", "render"] = setting("geometric",
        "geometric (point-to-plane depth alignment against earlier frames) or render (the paper's render-and-compare)")
    # Geometric method. Pyramid factors (1 = full resolution) and Gauss-Newton steps per level.
    icp_factors: list[int] = setting([4, 2, 1],
        "geometric tracking: pyramid downsampling factor per level (1: full resolution)", (1, 64))
    icp_iterations: list[int] = setting([6, 4, 3],
        "geometric tracking: Gauss-Newton steps per pyramid level", ITERATIONS)
    icp_normal_window: int = setting(5, "geometric tracking: box window for the normals (pixels)", (1, 63))
    icp_edge_jump: float = setting(0.04,
        "geometric tracking: relative depth jump to a neighbour that marks an edge (no normal there)", (0, 10))
    icp_max_distance: float = setting(0.05,
        "geometric tracking: a pair further apart than this is no correspondence (m)", (1e-06, 10))
    icp_max_normal_angle_deg: float = setting(30.0,
        "geometric tracking: a pair whose normals differ by more is no correspondence (degrees)", (0, 180))
    icp_outlier_sigmas: float = setting(6.0,
        "geometric tracking: pairs with a residual beyond this many sigmas are dropped", (0.001, 1e6))
    icp_huber: float = setting(2.0, "geometric tracking: Huber kernel width (sigmas)", (1e-06, 1e6))
    icp_damping: float = setting(1e-6,
        "geometric tracking: Levenberg-Marquardt damping, relative to trace(H) / 6", (0, 1e6))
    # Where a projected point meets the reference: the "nearest" pixel's point and normal, or
    # their "bilinear" blend at the projection: with "nearest", a half-pixel offset along a
    # slightly wrong normal pulls every point of a wall the same way.
    icp_association: Literal["bilinear", "nearest"] = setting("bilinear",
        "geometric tracking: a projected point meets the reference's bilinear blend or nearest pixel")
    icp_symmetric: bool = setting(False, "geometric tracking: residual along the mean of both normals")
    # Who computes the normal equations: "auto" is the compiled kernel (raster/icp_kernel.cpp)
    # where the tensors are on the CPU and it is built, else torch; "torch" always torch (the
    # specification the kernel is tested against).
    icp_normal_equations: Literal["auto", "torch"] = setting("auto",
        "geometric tracking: normal equations by the compiled kernel where built (auto) or by torch")
    # Grey-level term on the same pairs (0 switches it off): sigma in [0, 1] grey units, and the
    # least image gradient (per pixel) a pair needs to say anything. Depth alone leaves a slide
    # along a wall loosely held, and on noisy depth that drifts; on clean depth the term
    # costs a little (its own bias is not understood yet).
    icp_photometric_sigma: float = setting(0.03,
        "geometric tracking: sigma of the grey-level term on the same pairs (grey units 0..1; 0: off)", (0, 10))
    icp_photometric_min_gradient: float = setting(0.01,
        "geometric tracking: least image gradient per pixel for a pair's grey-level term", (0, 10))
    # Axial depth noise sigma(z) = a + b z^2 (m), for the weights: Kinect-like sensors
    # (Nguyen et al. 2012, about 0.0012 + 0.0019 (z - 0.4)^2, plus disparity quantisation).
    icp_sigma_depth: float = setting(0.001, "depth noise model sigma(z) = a + b z^2: a (m)", SIGMA)
    icp_sigma_depth_quadratic: float = setting(0.0025, "depth noise model sigma(z) = a + b z^2: b (1/m)", (0, 10))
    # The local reference: frames kept once they are this far (rotation or translation) from
    # every kept one; the tracker aligns to up to `count` of them within `max_deg`, and to the
    # last frame when `last` is set.
    icp_reference_spacing_deg: float = setting(10.0,
        "geometric tracking: a frame is kept as a reference "
        "once this far in rotation from every kept one (degrees)", (0, 360))
    icp_reference_spacing_m: float = setting(0.1, "geometric tracking: ... or this far in translation (m)", (0, 100))
    icp_reference_max_deg: float = setting(25.0,
        "geometric tracking: a frame aligns to kept references within this rotation of it (degrees)", (0, 360))
    icp_reference_count: int = setting(3,
        "geometric tracking: a frame aligns to at most this many kept references", (1, 1000))
    icp_reference_last: bool = setting(True, "geometric tracking: a frame aligns to the last frame too")
    # Which kept references a frame may align to: "novel", only frames within loop.tau_t
    # frames of it (the paper's timestamp split carried over to the geometric method), or
    # "all": a rig that has turned once then aligns to the first turn's frames, which closes
    # the loop in tracking but snaps only the last frames onto the first; loop closure then
    # spreads the correction over the turn.
    icp_references: Literal["all", "novel"] = setting("novel",
        "geometric tracking aligns to novel references (within loop.tau_t frames) or to all")
    # The encoder in the geometric method: "absolute" is a prior on T_world_base Rot(axis, s a),
    # "increment" on the last pose times the encoder's turn since the last frame (blind to a
    # creeping base), "none" only starts from it. All start from the increment; with the
    # adaptive sigmas below none of them holds tracking to a drifting encoder.
    encoder_prior: Literal["increment", "absolute", "none"] = setting("increment",
        "geometric tracking's encoder prior: on the increment since the last frame, the absolute encoder pose, or none")
    # Estimate the encoder's scale s online from the tracked angles (least squares of tracked
    # against reported turn since the first frame, pulled to 1 by `encoder_scale_weight` rad^2).
    encoder_scale_estimate: bool = setting(True, "estimate the encoder's scale online from the tracked angles")
    encoder_scale_weight: float = setting(0.01, "pull of the encoder scale estimate to 1 (rad^2)", (0, 1e6))
    # The prior's sigmas follow the RMS of the last `window` frames' distance between tracked
    # pose and prior, between these floors and prior_sigma_* (gs_core/encoder_model.py): an
    # exact encoder is then trusted as much as it deserves, a noisy one no more.
    encoder_sigma_adaptive: bool = setting(True,
        "the encoder prior's sigmas follow the recent RMS of tracked pose against prior")
    encoder_sigma_window: int = setting(20, "frames in that RMS", (1, 100_000))
    encoder_sigma_floor_translation: float = setting(0.0001, "least adaptive encoder sigma, translation (m)", SIGMA)
    encoder_sigma_floor_rotation: float = setting(0.00003, "least adaptive encoder sigma, rotation (rad)", SIGMA)
    # Tracking health (gs_core/tracking_health.py): a frame is degraded or lost when its pairs
    # fall below these fractions of the recent median, its residual variance rises above
    # these multiples of it, or its pose is this far from the encoder's increment; lost
    # frames take the encoder's pose. Set from the simulator's turns (no frame of room3,
    # room3n1 or office3n1 leaves tracking) and a corrupted stream (tests/test_tracking_health.py).
    health_window: int = setting(20, "tracking health: frames in the recent medians", (1, 100_000))
    health_pixels_degraded: float = setting(0.4,
        "tracking health: degraded below this fraction of the recent median of pairs", FRACTION)
    health_pixels_lost: float = setting(0.15,
        "tracking health: lost below this fraction of the recent median of pairs", FRACTION)
    health_residual_degraded: float = setting(4.0,
        "tracking health: degraded above this multiple of the recent residual variance", (1, 1e6))
    health_residual_lost: float = setting(25.0,
        "tracking health: lost above this multiple of the recent residual variance", (1, 1e6))
    health_encoder_degraded_m: float = setting(0.01,
        "tracking health: degraded this far from the encoder's increment (m)", (0, 100))
    health_encoder_degraded_deg: float = setting(1.0,
        "tracking health: degraded this far from the encoder's increment (degrees)", (0, 180))
    health_encoder_lost_m: float = setting(0.05,
        "tracking health: lost this far from the encoder's increment (m)", (0, 100))
    health_encoder_lost_deg: float = setting(5.0,
        "tracking health: lost this far from the encoder's increment (degrees)", (0, 180))
    health_recover_frames: int = setting(2,
        "tracking health: good frames in a row before a lost tracker counts as tracking again", (1, 1000))


@dataclass
class MappingConfig:
    cameras: list[str] = setting([], "the cameras densified and mapped (empty: every camera of the rig)")
    iterations: int = setting(8, "Adam steps of mapping per frame", ITERATIONS)
    iterations_keyframe: int = setting(20, "Adam steps of mapping per keyframe", ITERATIONS)
    lambda_side: float = setting(0.5, "mapping loss: weight of the up and down cameras (paper: lambda)", (0, 100))
    ssim_weight: float = setting(0.2,
        "mapping loss: weight of D-SSIM (paper: 0.2; L1 colour gets 1 minus it)", (0, 100))
    depth_weight: float = setting(2.0, "mapping loss: weight of L1 depth (paper: 2)", (0, 1000))
    # Adam steps of the mapping (the best pair of a sweep on room3).
    lr_means: float = setting(2e-4, "mapping: Adam step of the Gaussians' means", POSITIVE_RATE)
    lr_colors: float = setting(5e-3, "mapping: Adam step of the colours", POSITIVE_RATE)
    lr_opacity: float = setting(5e-2, "mapping: Adam step of the opacity logits", POSITIVE_RATE)
    # Log-scale step. Splats start two pixels wide (densify.subsample) and must shrink where
    # the texture is finer.
    lr_scales: float = setting(1e-2, "mapping: Adam step of the log-scales", POSITIVE_RATE)
    anti_forgetting: bool = setting(True,
        "map one non-overlapping keyframe and one rand-list frame beside each frame (paper)")
    # Where an anti-forgetting view holds history and novel Gaussians, only the novel ones are
    # used: "novel" renders only them (the paper's wording), "all" renders the whole map and
    # updates only them. Rendered alone, novel Gaussians are trained to stand in for the history
    # ones behind and around them and turn into floaters over old views.
    forgetting_render: Literal["novel", "all"] = setting("all",
        "an anti-forgetting view renders only the novel Gaussians (novel) "
        "or the whole map (all), updating the novel ones")
    overlap_threshold: float = setting(0.2,
        "fraction of a view's pixels reprojecting into another for the two to overlap", FRACTION)
    # Which stored views each frame revisits against forgetting (gs_core/refinement.py):
    # "random" (the paper: one non-overlapping keyframe and one rand-list frame, middle
    # camera) or "stalest" (the frames visited longest ago, all their cameras, as many as
    # keep each within `max_unseen_frames` of its last visit, at least `revisits_min`).
    revisit: Literal["random", "stalest"] = setting("stalest",
        "the stored views each frame revisits: random (the paper's) or stalest first")
    max_unseen_frames: int = setting(25,
        "stalest revisits: keep every stored frame within this many frames of its last visit", (1, 100_000))
    revisits_min: int = setting(2, "stalest revisits: at least this many per frame", (0, 1000))
    # What a stalest-first revisit may change: "novel" (the paper's rule for views that hold
    # history and novel Gaussians) or "all".
    revisit_updates: Literal["novel", "all"] = setting("all",
        "what a stalest revisit may change: the novel Gaussians or all")
    # How many of a frame's other targets (the overlapping keyframe, the revisits) join each
    # mapping iteration beside the frame itself, taken in turn; 0: all of them, every
    # iteration (the paper's schedule). One costs a few tenths of a dB for half the mapping
    # renders, which densify.detail_gradient more than wins back.
    targets_per_iteration: int = setting(1,
        "other targets (overlapping keyframe, revisits) joining each "
        "mapping step, in turn (0: all, every step)", (0, 1000))
    # Map refinement (stalest first, one stored frame per step): steps after every frame
    # (a fixed count keeps a replay deterministic), and at the end of a scan (`rigsplat run`,
    # `rigsplat launch`, /gs_loop/optimise) within seconds and, if non-zero, steps.
    refine_per_frame: int = setting(0, "map refinement steps after every frame", ITERATIONS)
    refine_end_seconds: float = setting(60.0, "end-of-scan map refinement: at most this long (s; 0: none)", (0, 9e4))
    refine_end_iterations: int = setting(800,
        "end-of-scan map refinement: at most this many steps (0: no limit)", (0, 10_000_000))
    # The end-of-scan refinement's step sizes fall geometrically to this fraction of the
    # mapping ones as its budget (steps or seconds, whichever is nearer) is spent; 1 keeps
    # them constant (with constant steps, more refinement lowered PSNR again).
    refine_end_lr_final: float = setting(0.1,
        "end-of-scan refinement: the step sizes fall geometrically to this fraction of mapping's", (1e-06, 1))
    prune_every: int = setting(5, "prune transparent and oversized Gaussians every this many frames", (1, 100_000))
    min_opacity: float = setting(0.005, "pruning: Gaussians less opaque than this go", FRACTION)
    max_scale: float = setting(0.1, "pruning: Gaussians larger than this go (m, sigma)", (1e-06, 100))


@dataclass
class DensifyConfig:
    silhouette_threshold: float = setting(0.5,
        "densify where the silhouette is below this (SplaTAM: 0.5) ...", FRACTION)
    depth_error_factor: float = setting(50.0,
        "... or where the observation is nearer than the render by more than this many median depth errors", (0, 1e6))
    subsample: int = setting(2, "back-project every n-th pixel (the splat radius grows to match)", (1, 64))
    # Where the colour changes by more than this per pixel (0..1), every pixel, one pixel wide
    # (0: off, the paper's uniform grid; mapping.sample_grids): fine texture gets splats of
    # its own size.
    detail_gradient: float = setting(0.1,
        "densify every pixel where the colour changes by more "
        "than this per pixel (0..1; 0: the paper's uniform grid)", FRACTION)
    # Residual densification, once at the start of the end-of-scan refinement: where a
    # stored view's render misses the colour by more than this (mean absolute over the
    # channels, 0..1) on a surface the map already has (silhouette > 0.9, depth within
    # `residual_depth_tolerance` of the observed), one-pixel splats are back-projected there
    # (0: off), at most `residual_max_fraction` of the map's size in all. Off by default: it
    # gains a tenth of a dB for 30 % more Gaussians.
    residual_threshold: float = setting(0.0,
        "end-of-scan residual densification where a stored view's colour "
        "is missed by more than this (0..1; 0: off)", FRACTION)
    residual_depth_tolerance: float = setting(0.05,
        "residual densification: only where the render's depth is within this of the observed (m)", FRACTION)
    residual_max_fraction: float = setting(0.3,
        "residual densification: at most this fraction of the map's size added", (0, 10))
    initial_opacity: float = setting(0.5, "opacity of a new Gaussian", (1e-06, 0.999999))
    max_depth: float = setting(8.0, "depth beyond this is not trusted (m)", (0.001, 1000))


@dataclass
class KeyframeConfig:
    every: int = setting(5, "every n-th frame is a keyframe, all cameras (paper: 5)", (1, 100_000))
    rand_list_per_interval: int = setting(1,
        "middle-camera frames kept in the rand-list between two keyframes", (0, 1000))


@dataclass
class LoopConfig:
    enabled: bool = setting(True, "detect and close loops")
    # Split the map by anchor age (the paper's timestamps): tracking and the anti-forgetting
    # views render only novel Gaussians. False (ablation row 1) renders the whole map.
    timestamps: bool = setting(True,
        "split the map into history and novel Gaussians by anchor age (false: ablation, the whole map)")
    tau_t: int = setting(60, "history vs novel Gaussians by anchor age (frames; paper: 60)", (1, 10_000_000))
    tau_r: float = setting(0.8,
        "reprojection ratio of history to novel Gaussians a loop candidate needs (paper: 0.8)", (0, 1e6))
    tau_ssim: float = setting(25.0, "SSIM of the history vs the novel render a candidate needs (percent)", (0, 100))
    visibility_tolerance: float = setting(0.05,
        "a projected mean counts as visible within this fraction "
        "of the observed depth (0: the paper's plain count)", (0, 10))
    min_history_hits: int = setting(500,
        "a candidate needs at least this many visible history Gaussians", (0, 100_000_000))
    render_downsample: int = setting(2, "the SSIM renders are made at 1/n resolution", (1, 64))
    window: int = setting(5, "close on the best of at most this many consecutive candidates", (1, 100_000))
    min_interval: int = setting(10, "frames between two loop closures", (0, 10_000_000))
    # The loop edge: "geometric" aligns the candidate's three cameras (point-to-plane, as
    # geometric tracking) to the stored frame nearest its pose among those at least tau_t
    # frames older; "render" is the paper's: tracking against the history Gaussians.
    edge_method: Literal["geometric", "render"] = setting("geometric",
        "the loop edge by geometric alignment to a stored "
        "frame, or render (the paper's: tracking against the history Gaussians)")
    edge_reference_spacing_deg: float = setting(10.0, "the loop server keeps a frame every this many degrees", (0, 360))
    # A loop edge within this many loop sigmas of the odometry (translation and rotation) has
    # nothing to correct: closing it would only add the edge's and the bundle adjustment's
    # noise. 0 closes every loop.
    min_correction_sigmas: float = setting(0.5,
        "a loop edge within this many sigmas of the odometry is not closed (0: close every loop)", (0, 1000))
    odometry_sigma_rotation: float = setting(0.002, "pose graph: sigma of an odometry edge, rotation (rad)", SIGMA)
    odometry_sigma_translation: float = setting(0.002, "pose graph: sigma of an odometry edge, translation (m)", SIGMA)
    loop_sigma_rotation: float = setting(0.001, "pose graph: sigma of a loop edge, rotation (rad)", SIGMA)
    loop_sigma_translation: float = setting(0.001, "pose graph: sigma of a loop edge, translation (m)", SIGMA)
    huber_scale: float = setting(3.0, "pose graph: robust kernel of loop edges (sigmas)", (1e-06, 1e6))
    reject_sigma: float = setting(5.0, "a loop edge this many sigmas off the odometry is dropped", (1e-06, 1e6))
    gaussian_update: bool = setting(True,
        "move each Gaussian by T_opt T_origin^-1 of its anchor frame after the pose graph (paper)")
    # Map refinement after a closure (the paper: 3000 iterations), over the stored frames
    # the correction moved by more than `refine_moved_m` ("moved") or over all ("all").
    refine_iterations: int = setting(0, "map refinement steps after a closure (paper: 3000)", ITERATIONS)
    refine_views: Literal["moved", "all"] = setting("moved",
        "that refinement over the frames the correction moved, or all")
    refine_moved_m: float = setting(0.0005, "a frame counts as moved beyond this (m)", (0, 100))
    # Bin-wise pose refinement against the map, then a last pose graph (the paper). Off by
    # default: rendering the middle camera against the map measures a pose less well than the
    # geometric edge and the odometry it would override.
    bundle_adjustment: bool = setting(False, "bin-wise pose refinement against the map, then a last pose graph (paper)")
    bin_size: int = setting(5, "bundle adjustment: frames per bin", (1, 100_000))
    # Coarse to fine: per level the resolution and the most iterations of the bin's Adam (a
    # render costs about 25 ms even at 80x60, so few and small).
    bundle_scales: list[float] = setting([0.25, 0.5], "bundle adjustment: resolution per pyramid level", (0.001, 1))
    bundle_iterations: list[int] = setting([5, 3], "bundle adjustment: most Adam steps per pyramid level", ITERATIONS)
    # The bin's neighbours held to the pose graph's relative poses (odometry sigmas), weighted
    # like tracking.prior_weight; 0 is the paper's bare sum of per-frame losses, which under a
    # fixed map separates per frame (bin_size then only sets the shared stopping).
    bundle_odometry_weight: float = setting(0.001,
        "bundle adjustment: weight of the bin's relative poses from the pose graph (0: the paper's bare sum)", (0, 1e6))
    # What BA's poses are pulled to, weighted as tracking's encoder prior: "pose_graph" (the
    # corrected pose BA starts from), "encoder" (the encoder pose, as tracking; the paper's
    # BA names none) or "none". The encoder puts an encoder's scale error back.
    bundle_prior: Literal["pose_graph", "encoder", "none"] = setting("pose_graph",
        "what bundle adjustment pulls the poses to: the pose graph's, the encoder's, or none")
    # The last pose graph holds the adjusted poses with these sigmas (the paper fixes them;
    # 1e-6 gave the same F_j error as 2e-4 on the turn above, with bundle_prior none).
    bundle_sigma_rotation: float = setting(2e-4,
        "the last pose graph holds adjusted poses with this sigma, rotation (rad)", SIGMA)
    bundle_sigma_translation: float = setting(2e-4,
        "the last pose graph holds adjusted poses with this sigma, translation (m)", SIGMA)


@dataclass
class ExposureConfig:
    # Real cameras change their exposure from frame to frame (auto-exposure): each camera
    # image's gain (observed = gain * radiance) is fitted against the map's render where the
    # map covers the image, and the image is brought to the map's brightness before tracking
    # and before mapping (gs_core.exposure; "none": images as recorded, the paper's).
    mode: Literal["gain", "none"] = setting("gain",
        "fit each camera image's gain against the map's render "
        "and correct it before tracking and mapping (gain), or none")
    render_downsample: int = setting(4, "the gain fit compares 1/n-size renders with box-averaged images", (1, 64))
    min_pixels: int = setting(300, "fewer comparable pixels than this (a new view): gain 1", (1, 100_000_000))
    max_gain_change: float = setting(0.5, "a gain outside 1 +- this is refused (not a brightness change)", (0, 0.99))
    # The lens's falloff (gs_core.vignetting): "estimate" it from the first frames when the
    # calibration gives none; "calibration": only rig.yaml's.
    vignetting: Literal["estimate", "calibration"] = setting("estimate",
        "the lens falloff: estimated from the first frames when the calibration has none, or the calibration's only")
    vignetting_frames: int = setting(16, "frames the falloff is estimated from", (3, 10_000))
    vignetting_min_falloff: float = setting(0.03, "less darkening than this at the corners is taken as none", FRACTION)


@dataclass
class StationConfig:
    # A survey's next station: its first frames placed in the map by a global search over
    # turn angle and translation, refined by geometric alignment to the map's render, and
    # accepted only where the map explains enough of it, unambiguously (gs_core.stations).
    voxel_m: float = setting(0.1, "the global search's voxel (and tolerance), metres", (0.01, 10))
    yaw_step_deg: float = setting(4.0, "the global search's turn-angle step, degrees", (0.1, 90))
    search_points: int = setting(4000, "depth points of the first frame the search places", (200, 10_000_000))
    peaks_per_angle: int = setting(2, "best translations kept per turn angle", (1, 1000))
    register_span_deg: float = setting(120.0,
        "a station is registered by its frames over this much of its first turn, degrees (0: the first alone)",
        (0, 360))
    register_frames: int = setting(3, "... of which this many, evenly spread, are aligned together", (1, 100))
    refined_candidates: int = setting(8, "distinct poses refined and verified", (1, 1000))
    refine_rounds: int = setting(3, "render-and-align rounds per refined pose", (1, 100))
    frame_references: int = setting(2,
        "the best pose is aligned last to this many earlier camera images per view (0: to renders alone)",
        (0, 100))
    frame_rounds: int = setting(2, "... in this many rounds, the images chosen again each round", (1, 100))
    agreement_tolerance: float = setting(0.03,
        "a depth pixel agrees with the map's render within this fraction of its depth", (0, 1))
    min_overlap: float = setting(0.3,
        "a station is registered only where the map agrees with this share of its first frame's depth", FRACTION)
    max_ambiguity: float = setting(0.9,
        "refused when a distinct pose explains this fraction of the best one's overlap or more", FRACTION)
    distinct_m: float = setting(0.3, "poses further apart than this are distinct (metres)", (0, 1000))
    distinct_deg: float = setting(10.0, "... or turned more than this (degrees)", (0, 360))
    height_window_m: float = setting(0.2,
        "the search keeps the rig within this height of the first station's (one floor; large: any)", (0, 1000))
    prior_radius_m: float = setting(1.0, "with a prior (base odometry): search this far around it", (0, 1000))
    prior_yaw_window_deg: float = setting(30.0, "with a prior: search this many degrees either side of it", (0, 180))
    # The pose graph's edge into a station's first frame: loose, so that the loops the station
    # closes with the earlier ones (measured like the registration's last step) place it.
    # Registration alone was 0.01-0.3 cm off on bench-stations' surveys (docs/method.md).
    sigma_translation_m: float = setting(0.05, "pose graph: sigma of a registration, translation (m)", (1e-9, 100))
    sigma_rotation_deg: float = setting(1.0, "pose graph: sigma of a registration, rotation (degrees)", (1e-9, 180))
    panorama_height: int = setting(512,
        "each station's equirectangular panorama is this many pixels high, twice as wide (0: none)", (0, 16384))


@dataclass
class SlamConfig:
    device: Literal["auto", "cpu", "cuda"] = setting("auto",
        "where the SLAM computes: auto (CUDA when present), cpu or cuda")
    backend: Literal["auto", "cpu", "reference", "gsplat"] = setting("auto",
        "rasterizer: auto, cpu (the compiled kernel), reference (torch) or gsplat (CUDA)")
    threads: int = setting(0, "torch threads (0: follow the free cores)", (0, 256))
    max_frames: int = setting(0, "stop after this many frames (0: the whole sequence)", (0, 10_000_000))
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    exposure: ExposureConfig = field(default_factory=ExposureConfig)
    stations: StationConfig = field(default_factory=StationConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None, source: str = "<dict>") -> "SlamConfig":
        return _build(cls, data or {}, source, "")

    @classmethod
    def load(cls, path: str | Path, base: "SlamConfig | None" = None) -> "SlamConfig":
        """The YAML file's keys over `base` (default: the paper's defaults)."""
        path = Path(path)
        data = read_yaml(path, "the configuration", ConfigError)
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


@dataclass(frozen=True)
class Declaration:
    """One setting as declared: its dotted key, kind, default, description, range and choices."""
    key: str
    kind: type                  # bool, int, float, str or list
    item_kind: type | None      # a list's entries: int, float or str
    default: Any
    description: str
    value_range: tuple[float, float] | None
    choices: tuple[str, ...] | None


@functools.cache
def declarations(cls: type = None, prefix: str = "") -> tuple[Declaration, ...]:
    """Every setting of `cls` (default SlamConfig) and of the sections it holds, in order."""
    cls = cls or SlamConfig
    hints = typing.get_type_hints(cls)
    found = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            found += declarations(hint, prefix + f.name + ".")
            continue
        if "description" not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name}: declare it with setting(default, description, range)")
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        origin = typing.get_origin(hint)
        choices = typing.get_args(hint) if origin is Literal else None
        kind = list if origin is list else (str if choices else hint)
        item_kind = typing.get_args(hint)[0] if origin is list else None
        found.append(Declaration(prefix + f.name, kind, item_kind, default, f.metadata["description"],
                                 f.metadata["range"], choices))
    return tuple(found)


def declaration(key: str) -> Declaration:
    for d in declarations():
        if d.key == key:
            return d
    raise KeyError(key)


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
        if dataclasses.is_dataclass(default):
            values[name] = _build(type(default), value, source, prefix + name + ".", default)
        else:
            values[name] = checked_value(declaration(prefix + name), value, source)
    built = dataclasses.replace(defaults, **values)
    if not prefix:
        _check_levels(built, source)
    return built


def checked_value(d: Declaration, value, source: str):
    """`value` for the setting `d`, or a ConfigError naming its key."""
    key = d.key
    if d.kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' must be true or false, got {value!r}")
        return value
    if d.kind in (int, float):
        return _number(value, d.kind, key, source, d.value_range)
    if d.kind is list:
        if not isinstance(value, list):
            raise ConfigError(f"{source}: '{key}' must be a list, got {value!r}")
        if len(value) > MAX_LIST:
            raise ConfigError(f"{source}: '{key}' has {len(value)} entries (at most {MAX_LIST})")
        if d.item_kind is str:
            bad = [v for v in value if not isinstance(v, str)]
            if bad:
                raise ConfigError(f"{source}: '{key}' must be a list of names, got {bad[0]!r}")
            return list(value)
        return [_number(v, d.item_kind, f"{key}[{k}]", source, d.value_range) for k, v in enumerate(value)]
    if not isinstance(value, str):
        raise ConfigError(f"{source}: '{key}' must be a string, got {value!r}")
    if d.choices is not None and value not in d.choices:
        raise ConfigError(f"{source}: '{key}' must be one of {', '.join(d.choices)}, got {value!r}")
    return value


# Lists that give one entry per pyramid level, in pairs.
LEVEL_PAIRS = (("tracking.iterations", "tracking.scales"), ("tracking.icp_factors", "tracking.icp_iterations"),
               ("loop.bundle_iterations", "loop.bundle_scales"))


def setting_value(config, key: str):
    """The value of the dotted `key` in `config`."""
    for part in key.split("."):
        config = getattr(config, part)
    return config


def set_setting(config, key: str, value) -> None:
    """Set the dotted `key` of `config` (unchecked: check() the config after)."""
    *sections, name = key.split(".")
    setattr(setting_value(config, ".".join(sections)) if sections else config, name, value)


def _check_levels(config: "SlamConfig", source: str) -> None:
    for first, second in LEVEL_PAIRS:
        a, b = setting_value(config, first), setting_value(config, second)
        if len(a) != len(b) or not a:
            raise ConfigError(f"{source}: '{first}' and '{second}' need one entry per pyramid level (and at least "
                              f"one), got {len(a)} and {len(b)}")


def check(config: "SlamConfig", source: str = "the configuration") -> "SlamConfig":
    """`config` if every setting is what its declaration allows (a config changed in code is
    checked as one loaded from a file), else a ConfigError naming the key."""
    for d in declarations():
        checked_value(d, setting_value(config, d.key), source)
    _check_levels(config, source)
    return config


def settings_table() -> str:
    """The settings as a Markdown table (key, type, default, values, description), for the docs."""
    rows = ["| key | type | default | values | description |", "|---|---|---|---|---|"]
    for d in declarations():
        kind = f"list of {d.item_kind.__name__}" if d.kind is list else d.kind.__name__
        default = yaml.safe_dump(d.default, default_flow_style=True).strip().removesuffix("...").strip()
        values = (", ".join(d.choices) if d.choices else
                  f"{d.value_range[0]:g} .. {d.value_range[1]:g}" if d.value_range else
                  "true, false" if d.kind is bool else "")
        rows.append(f"| `{d.key}` | {kind} | `{default}` | {values} | {d.description} |")
    return "\n".join(rows) + "\n"


def _number(value, kind: type, key: str, source: str, value_range: tuple[float, float] | None):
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
    low, high = value_range or (-GENERIC_LIMIT, GENERIC_LIMIT)
    if not low <= value <= high:
        raise ConfigError(f"{source}: '{key}' must be within [{low:g}, {high:g}], got {value!r}")
    return value
