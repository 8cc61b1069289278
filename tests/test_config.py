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
