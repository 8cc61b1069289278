"""The node suite with `ros2 launch rigsplat rigsplat.launch.py` in a sourced ROS 2 Jazzy: the
same four nodes with the parameters `rigsplat launch` gives them.

    ros2 launch rigsplat rigsplat.launch.py source:=bag path:=/data/turn1 out_dir:=/tmp/turn1
    ros2 launch rigsplat rigsplat.launch.py source:=live calibration:=rig.yaml out_dir:=/tmp/live

Arguments: source (live, bag, dataset, sim), path (bag or dataset), calibration (rig.yaml;
live without it: the extrinsics from /tf_static), config (the SLAM settings YAML), out_dir
(where the mapper writes the trajectory, the map and its state; the tracker its live poses),
lockstep (a replay waits for each frame to be mapped), namespace.

What `rigsplat launch` adds and this file does not: the readiness checks before the driver
starts, restarting a node that dies, the end-of-scan global optimisation and refinement
(call /gs_loop/optimise and /gs_mapper/refine yourself), and the evaluation. Without
RIGSPLAT_AUTH_KEY in the environment the suite's messages are not signed.
"""

NODES = ("rig_driver", "gs_tracker", "gs_mapper", "gs_loop")
ARGUMENTS = {"source": "bag", "path": "", "calibration": "", "config": "", "out_dir": "", "lockstep": "false",
             "namespace": ""}


def node_parameters(source: str, path: str = "", calibration: str = "", config: str = "", out_dir: str = "",
                    lockstep: bool = False, namespace: str = "") -> dict[str, dict]:
    """Each node's parameters for these arguments, as `rigsplat launch` sets them."""
    replay = source != "live"
    common = {**({"config": config} if config else {}), **({"use_sim_time": True} if replay else {}),
              **({"frame_prefix": namespace.strip("/") + "/"} if namespace else {})}
    driver = {"source": source, "lockstep": lockstep, "output_reliability": "reliable", "output_depth": 100,
              **({"path": path} if path else {}), **({"calibration": calibration} if calibration else {}),
              **({"use_sim_time": True} if replay else {}),
              **({"frame_prefix": common["frame_prefix"]} if namespace else {})}
    outputs = {"out_dir": out_dir} if out_dir else {}
    return {
        "rig_driver": driver,
        "gs_tracker": {**common, **outputs, "lockstep": lockstep, "input_reliability": "reliable",
                       "input_depth": 100},
        "gs_mapper": {**common, **outputs, **({"idle_refine_s": 0.0} if lockstep else {})},
        "gs_loop": dict(common),
    }


def generate_launch_description():
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    def nodes(context):
        value = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
        parameters = node_parameters(value["source"], value["path"], value["calibration"], value["config"],
                                     value["out_dir"], value["lockstep"].lower() == "true", value["namespace"])
        return [Node(package="rigsplat", executable=name, name=name, namespace=value["namespace"] or None,
                     parameters=[parameters[name]], output="screen") for name in NODES]

    return LaunchDescription([DeclareLaunchArgument(name, default_value=default)
                              for name, default in ARGUMENTS.items()] + [OpaqueFunction(function=nodes)])
