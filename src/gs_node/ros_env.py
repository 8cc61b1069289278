"""The environment every rigsplat ROS process runs with.

Set before a process starts, never inside it: the Fast DDS profile, the discovery range
and the domain id are read when the middleware initialises.
"""
from __future__ import annotations

import errno
import fcntl
import os
import socket
import stat
import tempfile
from pathlib import Path

CONFIG = Path(__file__).resolve().parents[2] / "config"
FASTDDS_PROFILE = CONFIG / "fastdds_profile.xml"             # this host only (loopback)
FASTDDS_LIVE_PROFILE = CONFIG / "fastdds_profile_live.xml"   # every interface, for a live rig
FASTDDS_UDP_PROFILE = CONFIG / "fastdds_profile_udp.xml"     # loopback, UDPv4 only (no shared memory)
TRANSPORTS = ("shm", "udp")     # shared memory + UDPv4 (the default profile), or UDPv4 alone
_PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def _is_ours(profile: str | None) -> bool:
    if not profile:
        return True
    try:
        return Path(profile).resolve() in (FASTDDS_PROFILE, FASTDDS_LIVE_PROFILE, FASTDDS_UDP_PROFILE)
    except OSError:
        return False


# glibc malloc thresholds for every process the launcher starts (see rosutil.keep_message_buffers
# for the measurement): image-sized blocks stay on the heap instead of being mapped afresh.
MALLOC_MMAP_THRESHOLD = 16 << 20
MALLOC_TRIM_THRESHOLD = 64 << 20


def ros_environment(domain_id: int | None = None, localhost_only: bool = False,
                    ros_home: str | os.PathLike | None = None,
                    base: dict[str, str] | None = None, transport: str = "shm") -> dict[str, str]:
    """A copy of `base` (default: os.environ) with rigsplat's DDS settings applied.

    localhost_only: the loopback profile, else the live one (every interface); a profile
    of the user's own (not one of ours) is kept either way, with rmw's LOCALHOST range
    for localhost_only. transport "udp": the loopback profile without shared memory (UDPv4
    alone, as between two hosts); localhost only, ValueError otherwise."""
    if transport not in TRANSPORTS:
        raise ValueError(f"transport {transport!r}: one of {', '.join(TRANSPORTS)}")
    env = dict(os.environ if base is None else base)
    chosen = next((env[name] for name in _PROFILE_VARIABLES if env.get(name)), None)
    ours = _is_ours(chosen)
    if ours and transport == "udp" and not localhost_only:
        raise ValueError("transport udp is the loopback profile (config/fastdds_profile_udp.xml); for other hosts, "
                         "copy it with this host's address and name it in FASTDDS_DEFAULT_PROFILES_FILE")
    local = FASTDDS_UDP_PROFILE if transport == "udp" else FASTDDS_PROFILE
    profile = str(local if localhost_only else FASTDDS_LIVE_PROFILE) if ours else chosen
    for name in _PROFILE_VARIABLES:
        env[name] = profile
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if not (env.get("MALLOC_MMAP_THRESHOLD_") or env.get("MALLOC_TRIM_THRESHOLD_")):
        env["MALLOC_MMAP_THRESHOLD_"] = str(MALLOC_MMAP_THRESHOLD)
        env["MALLOC_TRIM_THRESHOLD_"] = str(MALLOC_TRIM_THRESHOLD)
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    if localhost_only:
        # Our profile confines discovery and data to 127.0.0.1 itself. rmw's LOCALHOST range
        # would add a 0.0.0.0 discovery locator on top, for which Fast DDS opens sockets on
        # every interface; SYSTEM_DEFAULT leaves the profile as it is.
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT" if ours else "LOCALHOST"
    elif ours:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    if ros_home is not None:
        env["ROS_HOME"] = str(ros_home)
        env.setdefault("ROS_LOG_DIR", str(Path(ros_home) / "log"))
    return env


def write_peer_profile(path: str | os.PathLike, addresses: list[str]) -> Path:
    """A UDPv4-only Fast DDS profile (no shared memory) on `addresses`, written to `path`: the
    transport may use each of them (interfaceWhiteList) and discovery asks each of them
    (initialPeersList, unicast). One file for processes on both ends of a link: a process uses
    the whitelisted addresses it has and finds the others as peers (a mapper in another
    network namespace, or on another host)."""
    whitelist = "".join(f"<address>{a}</address>" for a in addresses)
    peers = "".join(f"<locator><udpv4><address>{a}</address></udpv4></locator>" for a in addresses)
    path = Path(path)
    path.write_text(
        '<?xml version="1.0" encoding="UTF-8" ?>\n'
        '<!-- written by rigsplat launch: UDPv4 only, between ' + ", ".join(addresses) + ' -->\n'
        '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"><transport_descriptors>'
        '<transport_descriptor><transport_id>rigsplat_udp_peers</transport_id><type>UDPv4</type>'
        f'<maxInitialPeersRange>32</maxInitialPeersRange><interfaceWhiteList>{whitelist}</interfaceWhiteList>'
        '</transport_descriptor></transport_descriptors>'
        '<participant profile_name="rigsplat_participant" is_default_profile="true"><rtps>'
        '<userTransports><transport_id>rigsplat_udp_peers</transport_id></userTransports>'
        f'<useBuiltinTransports>false</useBuiltinTransports><builtin><initialPeersList>{peers}</initialPeersList>'
        '</builtin></rtps></participant></profiles>\n')
    return path


def exposure_notice(env: dict[str, str]) -> str:
    """What a process started with `env` exposes on the network, in one paragraph."""
    domain = int(env.get("ROS_DOMAIN_ID", "0"))
    profile = next((env[name] for name in _PROFILE_VARIABLES if env.get(name)), "")
    if _is_ours(profile) and Path(profile).resolve() in (FASTDDS_PROFILE, FASTDDS_UDP_PROFILE):
        where = "127.0.0.1 only (loopback profile): nothing outside this host can reach the nodes"
    elif _is_ours(profile):
        interfaces = ", ".join(name for _, name in socket.if_nameindex())
        where = (f"UDPv4 on every interface ({interfaces}): discovery by multicast 239.255.0.1:{7400 + 250 * domain} "
                 f"and unicast, data on ports from {7410 + 250 * domain}, discovery range "
                 f"{env.get('ROS_AUTOMATIC_DISCOVERY_RANGE', 'SUBNET')}")
    else:
        where = f"whatever your Fast DDS profile {profile} configures (it is not one of rigsplat's)"
    return (f"DDS exposure: ROS_DOMAIN_ID {domain}, profile {profile or '(Fast DDS defaults)'}; {where}. "
            f"Anyone who reaches it on domain {domain} can publish on every topic the nodes subscribe to "
            f"and call their services and actions: DDS here has no authentication (SROS2 needs a Fast DDS "
            f"built with security, which the wheels' is not; see docs/setup.md).")


# --- private domain ids ------------------------------------------------------------------------
class DomainLockError(RuntimeError):
    """The per-user directory of domain locks is not safe to use."""


LAUNCHER_PID_ENV = "RIGSPLAT_LAUNCHER_PID"   # set in the nodes a launcher starts (rosutil.die_with_launcher)
_held_domain_locks: dict[Path, int] = {}     # lock file -> its open descriptor (the flock)


def domain_lock_dir() -> Path:
    """The per-user directory that holds the domain locks: $XDG_RUNTIME_DIR (private to the
    user by design) or, without it, rigsplat-domain-locks-<uid> in the temp directory."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isabs(runtime):
        try:
            info = os.lstat(runtime)
        except OSError:
            info = None
        # Not one inherited from another user (sudo): theirs is not ours to write in.
        if info is not None and stat.S_ISDIR(info.st_mode) and info.st_uid == os.getuid():
            return Path(runtime) / "rigsplat-domain-locks"
    return Path(tempfile.gettempdir()) / f"rigsplat-domain-locks-{os.getuid()}"


def _private_dir(path: Path) -> None:
    """Create `path` 0700, or check that what is there is a real directory of this user;
    one of this user's with a wider mode is narrowed to 0700."""
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    info = os.lstat(path)
    if stat.S_ISLNK(info.st_mode) or not stat.S_ISDIR(info.st_mode):
        raise DomainLockError(f"{path}: not a directory (a symlink or a file): refusing it for domain locks")
    if info.st_uid != os.getuid():
        raise DomainLockError(f"{path}: owned by uid {info.st_uid}, not by you (uid {os.getuid()}): "
                              f"refusing it for domain locks; remove it or set XDG_RUNTIME_DIR")
    if stat.S_IMODE(info.st_mode) != 0o700:
        os.chmod(path, 0o700, follow_symlinks=False)


def _open_lock(path: Path) -> int | None:
    """The lock file's descriptor; None where what is there is not this user's regular file
    (a planted symlink is not followed: O_NOFOLLOW)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.EACCES, errno.EPERM, errno.EISDIR, errno.ENXIO):
            return None
        raise
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode) or info.st_uid != os.getuid():
        os.close(fd)
        return None
    return fd


def claim_domain_id(lock_dir: Path | None = None) -> int:
    """A ROS_DOMAIN_ID no other rigsplat run of this user on this machine holds: locked for
    this process's lifetime, and freed by the OS if the process dies."""
    lock_dir = domain_lock_dir() if lock_dir is None else Path(lock_dir)
    _private_dir(lock_dir)
    start = os.getpid() % 100
    for offset in range(100):
        domain = 1 + (start + offset) % 100          # 1..100: valid on Linux; 0 is left to users
        fd = _open_lock(lock_dir / f"{domain}.lock")
        if fd is None:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        _held_domain_locks[lock_dir / f"{domain}.lock"] = fd
        return domain
    raise DomainLockError(f"no free ROS_DOMAIN_ID: the 100 locks in {lock_dir} are held or unusable")


def held_domain_lock_fds() -> tuple[int, ...]:
    """The descriptors of the domain locks this process holds: a child that inherits them
    (subprocess pass_fds) holds the lock with it, so the domain stays taken while any node of
    the run lives, even after the launcher is gone."""
    return tuple(_held_domain_locks.values())


def release_domain_id(domain: int, lock_dir: Path | None = None) -> None:
    lock_dir = domain_lock_dir() if lock_dir is None else Path(lock_dir)
    fd = _held_domain_locks.pop(lock_dir / f"{domain}.lock", None)
    if fd is not None:
        os.close(fd)
