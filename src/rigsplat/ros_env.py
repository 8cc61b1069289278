"""The environment every rigsplat ROS process runs with.

Set before a process starts, never inside it: the Fast DDS profile, the discovery range
and the domain id are read when the middleware initialises.
"""
from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

FASTDDS_PROFILE = Path(__file__).resolve().parents[2] / "config" / "fastdds_profile.xml"


def ros_environment(domain_id: int | None = None, localhost_only: bool = False,
                    ros_home: str | os.PathLike | None = None,
                    base: dict[str, str] | None = None) -> dict[str, str]:
    """A copy of `base` (default: os.environ) with rigsplat's DDS settings applied."""
    env = dict(os.environ if base is None else base)
    env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILE))
    env.setdefault("FASTDDS_DEFAULT_PROFILES_FILE", env["FASTRTPS_DEFAULT_PROFILES_FILE"])
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    if localhost_only:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if ros_home is not None:
        env["ROS_HOME"] = str(ros_home)
        env.setdefault("ROS_LOG_DIR", str(Path(ros_home) / "log"))
    return env


_DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / "rigsplat-domain-locks"
_held_domain_locks: list = []


def claim_domain_id() -> int:
    """A ROS_DOMAIN_ID no other rigsplat run on this machine holds: locked for this
    process's lifetime, and freed by the OS if the process dies."""
    _DOMAIN_LOCK_DIR.mkdir(exist_ok=True)
    start = os.getpid() % 100
    for offset in range(100):
        domain = 1 + (start + offset) % 100          # 1..100: valid on Linux; 0 is left to users
        handle = open(_DOMAIN_LOCK_DIR / f"{domain}.lock", "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        _held_domain_locks.append(handle)
        return domain
    raise RuntimeError("no free ROS_DOMAIN_ID: 100 rigsplat runs hold one each")
