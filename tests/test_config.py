"""The SLAM configuration refuses values that would hurt, naming the key."""
import pytest

from gs_core.config import ConfigError, SlamConfig


@pytest.mark.parametrize("data,key", [
    ({"threads": -7}, "threads"),
    ({"mapping": {"iterations": 1e12}}, "mapping.iterations"),
    ({"mapping": {"iterations": 2.5}}, "mapping.iterations"),
    ({"tracking": {"iterations": [20, 1e12, 6]}}, r"tracking.iterations\[1\]"),
    ({"tracking": {"lr_translation": float("nan")}}, "tracking.lr_translation"),
    ({"tracking": {"silhouette_threshold": 1.5}}, "tracking.silhouette_threshold"),
    ({"densify": {"subsample": 0}}, "densify.subsample"),
    ({"keyframes": {"every": 0}}, "keyframes.every"),
    ({"loop": {"odometry_sigma_rotation": 0.0}}, "loop.odometry_sigma_rotation"),
    ({"tracking": {"prior": "sometimes"}}, "tracking.prior"),
    ({"backend": 3}, "backend"),
    ({"tracking": {"scales": list(range(1, 100))}}, "tracking.scales"),
])
def test_out_of_range_values_are_refused_naming_the_key(data, key):
    with pytest.raises(ConfigError, match=key):
        SlamConfig.from_dict(data, "cfg.yaml")


def test_values_in_range_still_load():
    config = SlamConfig.from_dict({"threads": 2, "mapping": {"iterations": 30},
                                   "tracking": {"iterations": [5, 5, 5]}, "loop": {"tau_r": 0.5}})
    assert (config.threads, config.mapping.iterations, config.tracking.iterations) == (2, 30, [5, 5, 5])
    assert SlamConfig.from_dict(SlamConfig().to_dict()) == SlamConfig()     # every default is within range


def test_a_config_changed_in_code_is_checked_as_one_from_a_file():
    import torch
    from gs_core.config import check
    from gs_core.pipeline import MapBuilder
    from gs_core.rig import default_rig
    config = SlamConfig()
    assert check(config) is config
    config.mapping.revisit = "sometimes"
    with pytest.raises(ConfigError, match="'mapping.revisit' must be one of random, stalest"):
        MapBuilder(default_rig(64, 48), config, torch.device("cpu"))
    config = SlamConfig()
    config.loop.tau_r = -1.0
    with pytest.raises(ConfigError, match="loop.tau_r"):
        check(config)


def test_lists_given_per_pyramid_level_must_pair_up():
    with pytest.raises(ConfigError, match="'tracking.iterations' and 'tracking.scales'.*got 2 and 3"):
        SlamConfig.from_dict({"tracking": {"iterations": [5, 5]}}, "cfg.yaml")
    with pytest.raises(ConfigError, match="loop.bundle_iterations"):
        SlamConfig.from_dict({"loop": {"bundle_iterations": [], "bundle_scales": []}}, "cfg.yaml")
    paired = SlamConfig.from_dict({"tracking": {"iterations": [5, 5], "scales": [0.5, 1.0]}})
    assert paired.tracking.scales == [0.5, 1.0]


def test_every_setting_is_declared_once_with_a_description_and_its_default_allowed():
    import dataclasses

    from gs_core.config import declarations, setting
    found = declarations()
    assert len({d.key for d in found}) == len(found) > 100
    for d in found:
        assert len(d.description) > 10, d.key
        if d.choices:
            assert d.default in d.choices, d.key
    assert {d.key: d.choices for d in found}["tracking.method"] == ("geometric", "render")

    @dataclasses.dataclass
    class Section:
        declared: int = setting(1, "a setting as it should be declared")
        bare: int = 2
    with pytest.raises(TypeError, match="Section.bare: declare it with setting"):
        declarations(Section)
