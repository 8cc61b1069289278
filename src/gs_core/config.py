"""Every parameter of the SLAM in one place, with the paper's values as defaults.

A YAML file overrides any subset: `rigsplat run SEQ --config cfg.yaml`, or a node's
`config` parameter. Unknown keys are refused (a typo must not silently fall back).
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key."""


@dataclass
class TrackingConfig:
    # Per pyramid level. Measured on room3n1 (30 frames): [30, 20, 10] and [20, 12, 6] give
    # the same ATE (0.142 / 0.143 cm); Adam rarely meets the convergence test before the cap.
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
    # which no longer matches a splatted target: measured, that drifts (see the issue notes).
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
    # falls back to it. Measured on room3n1 (first 30 frames, 320x240): the axis wobble is
    # new each frame, so carrying a correction over adds last frame's wobble to this one's;
    # "velocity" amplified it until tracking was lost (frame 38).
    prior: str = "none"
    prior_gate: float = 5.0
    use_motor_prior: bool = True          # False: constant velocity of the rig pose (SplaTAM-like)
    # The encoder pose as a Gaussian prior in the loss: weight * |xi / sigma|^2, xi the
    # deviation from T_world_base * Rot(axis, angle). It keeps frame-to-map tracking from
    # wandering where the images say little; too strong and it is all tracking follows.
    # Measured (room3n1, first 30 frames, 320x240, ATE mid, first pose known; the encoder pose
    # alone is 0.190 cm off): weight 0.02 -> 0.175 cm (with prior "last"), 0.001 -> 0.142 cm,
    # 0 -> 0.517 cm.
    prior_weight: float = 0.001
    prior_sigma_translation: float = 0.003   # metres: the axis wobble of a real motor
    prior_sigma_rotation: float = 0.005      # radians (0.3 degrees)


@dataclass
class MappingConfig:
    cameras: list[str] = field(default_factory=list)   # densified and mapped; empty: every camera
    iterations: int = 8
    iterations_keyframe: int = 20         # more work where a keyframe is stored
    lambda_side: float = 0.5              # paper: lambda, weight of the up/down cameras (0.4 real)
    ssim_weight: float = 0.2              # L_m = 0.8 L1(colour) + 0.2 D-SSIM + 2 L1(depth)
    depth_weight: float = 2.0
    # Measured on room3, 320x240, 40 frames, forgetting_render "all", keyframe PSNR / depth L1:
    # (means 1e-4, colours 2.5e-3) 31.9 dB / 0.29 cm; (2e-4, 5e-3) 33.0 / 0.25;
    # (2e-4, 1e-2) 32.6 / 0.26; (5e-4, 5e-3) 32.2 / 0.26; log-scale step 1e-3 instead: 32.0 / 0.31.
    lr_means: float = 2e-4
    lr_colors: float = 5e-3
    lr_opacity: float = 5e-2
    # Log-scale step. Splats start two pixels wide (densify.subsample) and must shrink where
    # the texture is finer; measured on room3, first 30 frames (forgetting_render "novel"),
    # keyframe PSNR: 1e-3 -> 32.0 dB, 1e-2 -> 33.4 dB, 2e-2 (with lr_colors 5e-3) -> 33.4 dB.
    lr_scales: float = 1e-2
    anti_forgetting: bool = True          # one keyframe and one rand-list frame not overlapping
    # Where an anti-forgetting view holds history and novel Gaussians, only the novel ones are
    # used: "novel" renders only them (the paper's wording), "all" renders the whole map and
    # updates only them. Rendered alone, novel Gaussians are trained to stand in for the history
    # ones behind and around them and turn into floaters over old views. Measured on room3,
    # 320x240, 70 frames, no loop: keyframe PSNR 27.9 -> 32.0 dB, depth L1 3.90 -> 0.35 cm
    # (frames 0-25: 17-26 dB -> 29-34 dB), same ATE (0.170 cm).
    forgetting_render: str = "all"
    overlap_threshold: float = 0.2        # fraction of pixels of one view that reproject into another
    prune_every: int = 5
    min_opacity: float = 0.005
    max_scale: float = 0.1                # metres (sigma)


@dataclass
class DensifyConfig:
    silhouette_threshold: float = 0.5     # SplaTAM: add where S < 0.5 ...
    depth_error_factor: float = 50.0      # ... or where the observation is nearer by > 50 x median error
    subsample: int = 2                    # back-project every n-th pixel (radius grows to match)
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
    odometry_sigma_rotation: float = 0.002     # rad, per odometry edge
    odometry_sigma_translation: float = 0.002  # m
    loop_sigma_rotation: float = 0.001         # rad, per loop edge
    loop_sigma_translation: float = 0.001      # m
    huber_scale: float = 3.0              # robust kernel of loop edges, in sigmas
    reject_sigma: float = 5.0             # a loop edge this many sigmas off the odometry is dropped
    gaussian_update: bool = True          # mu* = T_opt T_origin^-1 mu after the pose graph
    refine_iterations: int = 0            # ablation: map refinement after the pose graph (paper: 3000)
    bundle_adjustment: bool = True        # bin-wise pose refinement, then a last pose graph
    bin_size: int = 5                     # N: frames per bin
    bundle_iterations: list[int] = field(default_factory=lambda: [10, 10])   # finest pyramid levels


@dataclass
class SlamConfig:
    device: str = "auto"                  # auto | cpu | cuda
    backend: str = "auto"                 # rasterizer: auto | cpu | reference | gsplat
    threads: int = 0                      # torch threads; 0 = leave torch's default
    max_frames: int = 0                   # 0 = the whole sequence
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)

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
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"{path}: cannot read the configuration: {exc}") from exc
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{path}: must be a mapping at the top level")
        return _build(cls, data or {}, str(path), "", copy.deepcopy(base) if base is not None else None)


def baseline_splatam_like() -> SlamConfig:
    """The comparison baseline: the middle camera only (tracked, densified and mapped),
    constant velocity of the pose, the whole map rendered (no timestamps), no loop."""
    config = SlamConfig()
    config.tracking.cameras = ["mid"]
    config.mapping.cameras = ["mid"]
    config.tracking.use_motor_prior = False
    config.loop.enabled = False
    config.loop.timestamps = False
    config.mapping.anti_forgetting = False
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
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{source}: '{key}' must be a number, got {value!r}")
            values[name] = type(default)(value)
        elif isinstance(default, list):
            if not isinstance(value, list):
                raise ConfigError(f"{source}: '{key}' must be a list, got {value!r}")
            values[name] = value
        else:
            values[name] = str(value)
    return dataclasses.replace(defaults, **values)
