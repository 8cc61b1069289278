"""config/rigsplat.rviz: RViz 2's layout, fixed frame map, and each display on a topic the suite
publishes, with a QoS that the publisher serves (a reliable display on a best-effort topic
receives nothing)."""
from pathlib import Path

import yaml

from gs_conversions import names

RVIZ = Path(__file__).resolve().parents[1] / "config" / "rigsplat.rviz"
# What the suite's publishers offer (gs_mapper, gs_tracker): (reliable, transient local).
OFFERED = {"/" + names.MAP_GRID_TOPIC: (True, True), "/" + names.MAP_CLOUD_TOPIC: (True, True),
           "/" + names.ODOMETRY_TOPIC: (True, False), "/" + names.PATH_TOPIC: (True, False),
           "/" + names.MAP_RENDER_TOPIC: (True, False)}


def test_the_rviz_config_shows_every_output_from_the_map_frame():
    config = yaml.safe_load(RVIZ.read_text())
    manager = config["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == names.WORLD_FRAME
    displays = manager["Displays"]
    assert all(d["Class"].startswith("rviz_default_plugins/") for d in displays)
    topics = {d["Topic"]["Value"]: d["Topic"] for d in displays if "Topic" in d}
    assert set(OFFERED) <= set(topics), set(OFFERED) - set(topics)
    for topic, (reliable, latched) in OFFERED.items():
        qos = topics[topic]
        # A subscriber asking for more than the publisher offers gets nothing.
        assert reliable or qos["Reliability Policy"] == "Best Effort", topic
        assert latched or qos["Durability Policy"] == "Volatile", topic
    assert {"rviz_default_plugins/TF", "rviz_default_plugins/RobotModel"} <= {d["Class"] for d in displays}
