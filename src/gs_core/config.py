"""Every parameter of the SLAM in one place, with the paper's values as defaults.

A YAML file overrides any subset: `rigsplat run SEQ --config cfg.yaml`, or a node's
`config` parameter. Unknown keys are refused (a typo must not silently fall back).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key."""


@dataclass
class TrackingConfig:
    iterations: list[int] = field(default_factory=lambda: [30, 20, 10])   # per pyramid level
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
    # How the motor prior is combined with the past: "last" applies the last correction,
    # "velocity" the last correction extrapolated at constant velocity, "none" the bare prior.
    # A prediction further than `prior_gate` sigmas from the bare prior falls back to it:
    # measured on room3n1, "velocity" amplified correction noise until tracking was lost
    # (frame 38 of the turn).
    prior: str = "last"
    prior_gate: float = 5.0
    use_motor_prior: bool = True          # False: constant velocity of the rig pose (SplaTAM-like)
    # The encoder pose as a Gaussian prior in the loss: weight * |xi / sigma|^2, xi the
    # deviation from T_world_base * Rot(axis, angle). Frame-to-map tracking chains small
    # errors into drift; the encoder does not drift, so it bounds them. 0 disables.
    prior_weight: float = 0.02
    prior_sigma_translation: float = 0.003   # metres: the axis wobble of a real motor
    prior_sigma_rotation: float = 0.005      # radians (0.3 degrees)


@dataclass
class MappingConfig:
    iterations: int = 8
    iterations_keyframe: int = 20         # more work where a keyframe is stored
    lambda_side: float = 0.5              # paper: lambda, weight of the up/down cameras (0.4 real)
    ssim_weight: float = 0.2              # L_m = 0.8 L1(colour) + 0.2 D-SSIM + 2 L1(depth)
    depth_weight: float = 2.0
    lr_means: float = 1e-4
    lr_colors: float = 2.5e-3
    lr_opacity: float = 5e-2
    lr_scales: float = 1e-3
    anti_forgetting: bool = True          # one keyframe and one rand-list frame not overlapping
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
    tau_t: int = 60                       # frames: history vs novel Gaussians by anchor age (tracking
                                          # renders only the novel ones, with or without loop closure)
    tau_r: float = 0.8                    # reprojection ratio N_h / N_n for a candidate
    tau_ssim: float = 25.0                # paper's SSIM threshold (their scale: percent)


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
    def load(cls, path: str | Path) -> "SlamConfig":
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"{path}: cannot read the configuration: {exc}") from exc
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{path}: must be a mapping at the top level")
        return cls.from_dict(data, str(path))


def baseline_splatam_like() -> SlamConfig:
    """The comparison baseline: middle camera only, constant velocity of the pose, no loop."""
    config = SlamConfig()
    config.tracking.cameras = ["mid"]
    config.tracking.use_motor_prior = False
    config.loop.enabled = False
    config.mapping.anti_forgetting = False
    return config


def _build(cls, data: dict, source: str, prefix: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: '{prefix.rstrip('.') or '<top level>'}' must be a mapping")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(prefix + k for k in sorted(unknown))}")
    defaults = cls()
    values = {}
    for name, value in data.items():
        default = getattr(defaults, name)
        key = prefix + name
        if dataclasses.is_dataclass(default):
            values[name] = _build(type(default), value, source, key + ".")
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
