"""The SLAM settings as ROS parameters of a SLAM node: `slam.<key>` shows the configuration in
effect (the config file, then -p overrides checked by each setting's declaration), the few read
afresh may be set while the node runs, and any other set is refused with the reason."""
import pytest
from rclpy.parameter import Parameter

from gs_core.rig import default_rig


@pytest.fixture
def mapper(ros, tmp_path):
    made = []

    def make(*args):
        from gs_mapper.node import GsMapper
        config = tmp_path / "slam.yaml"
        config.write_text("mapping:\n  iterations: 3\nloop:\n  tau_t: 40\n")
        ros(["-p", f"config:={config}", *args])
        made.append(GsMapper())
        made[-1].on_rig(default_rig(64, 48))
        return made[-1]
    yield make
    for node in made:
        node.destroy_node()


def test_the_parameters_show_the_file_and_the_overrides_in_effect(mapper):
    node = mapper("-p", "slam.tracking.method:=render", "-p", "slam.loop.tau_r:=1", "-p",
                  "slam.tracking.iterations:=[4, 2]", "-p", "slam.tracking.scales:=[0.5, 1.0]")
    config = node.config
    assert (config.mapping.iterations, config.loop.tau_t) == (3, 40)                # from the file
    assert config.tracking.method == "render" and config.loop.tau_r == 1.0           # overrides, checked
    assert node.builder.config.tracking.iterations == [4, 2]                         # what the map uses
    assert node.get_parameter("slam.loop.tau_t").value == 40
    assert node.get_parameter("slam.loop.tau_r").value == 1.0                        # a float, as declared
    assert list(node.get_parameter("slam.tracking.iterations").value) == [4, 2]
    described = node.describe_parameter("slam.tracking.method")
    assert described.read_only and "geometric" in described.additional_constraints
    assert node.describe_parameter("slam.loop.tau_t").integer_range[0].to_value == 10_000_000


def test_runtime_settings_change_the_config_in_use_and_the_rest_are_refused(mapper):
    node = mapper()
    (done,) = node.set_parameters([Parameter("slam.mapping.refine_end_seconds", value=7.5)])
    assert done.successful and node.config.mapping.refine_end_seconds == 7.5
    (refused,) = node.set_parameters([Parameter("slam.mapping.refine_end_seconds", value=-1.0)])
    assert not refused.successful and node.config.mapping.refine_end_seconds == 7.5
    (read_only,) = node.set_parameters([Parameter("slam.tracking.method", value="render")])
    assert not read_only.successful and node.config.tracking.method == "geometric"
    # All or nothing: one refused setting leaves the other of the same request unapplied.
    result = node.set_parameters_atomically([Parameter("slam.mapping.refine_end_iterations", value=5),
                                             Parameter("slam.loop.tau_t", value=10)])
    assert not result.successful and node.config.mapping.refine_end_iterations == 800, result.reason


def test_a_setting_override_that_does_not_exist_or_does_not_fit_is_one_line_and_exit_code_2(capsys):
    from gs_mapper import node as mapper_node
    for override, words in (("slam.tracking.methd:=render", ["unknown SLAM setting", "slam.tracking.methd"]),
                            ("slam.tracking.method:=icp", ["tracking.method", "geometric, render"]),
                            ("slam.loop.tau_t:=0", ["loop.tau_t", "[1, 1e+07]"])):
        assert mapper_node.main(["gs_mapper", "--ros-args", "-p", override]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and all(w in err for w in words), err
