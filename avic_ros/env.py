"""Environment for every avic ROS process: loopback-only Fast DDS and a private domain id.

No rclpy import: launchers, benches and tests build the environment of the processes they
start with it, before any ROS library is loaded.

What `ros_environment` sets, and why:
- ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST: rmw_fastrtps drops multicast discovery and uses
  127.0.0.1 as the only initial peer. It is the safety net if the XML profile below fails to
  load (Fast DDS then silently falls back to its defaults).
- FASTRTPS_DEFAULT_PROFILES_FILE (read by Fast DDS 2.x, i.e. Jazzy) and
  FASTDDS_DEFAULT_PROFILES_FILE (read by Fast DDS 3.x; 2.14 ignores it) point at
  `config/fastdds_localhost.xml`: UDPv4 whitelisted to 127.0.0.1 plus shared memory,
  builtin transports off.
- ROS_DOMAIN_ID: one per run (or per test), so parallel runs do not hear each other.
- RMW_IMPLEMENTATION=rmw_fastrtps_cpp: the profile is Fast DDS's.
- ROS_LOCALHOST_ONLY, ROS_STATIC_PEERS, ROS_DISCOVERY_SERVER and ROS_SUPER_CLIENT are
  removed: each would add a peer or a discovery mode that the profile does not bound to
  127.0.0.0/8.

Known limit (rmw_fastrtps 8.4.3, Jazzy): with LOCALHOST the rmw appends its own default
UDPv4 and SHM transports to the profile's. That UDPv4 transport cannot take the RTPS ports
(the whitelisted one binds them on 127.0.0.1 first) and sends only to 127.0.0.1 peers, but it
does open two send-only sockets on ephemeral ports, one bound to 0.0.0.0 and one to each
non-loopback interface address. See test/test_ros_runtime.py.
"""
from __future__ import annotations

import os
import random
import socket
import sys
import time
from collections.abc import Mapping
from pathlib import Path

PROFILE_FILE = "fastdds_localhost.xml"

# RTPS port mapping (DDSI-RTPS 2.5 sec. 9.6.1.1, Fast DDS defaults): PB 7400, DG 250, PG 2,
# d0 0 (metatraffic multicast), d1 10 (metatraffic unicast), d2 1, d3 11 (user unicast).
_PORT_BASE = 7400
_DOMAIN_GAIN = 250
_PARTICIPANT_GAIN = 2
_D1_METATRAFFIC_UNICAST = 10

# Domain ids whose RTPS ports stay below 65536 and outside Linux's default ephemeral range
# (net.ipv4.ip_local_port_range = 32768-60999): 0-101 (port of domain 101, participant 0:
# 32660) and 215-232 (domain 215 starts at 61150; 232 leaves room for 62 participants).
# 102-214 would share ports with ephemeral sockets of unrelated programs.
SAFE_DOMAIN_RANGES = ((0, 101), (215, 232))
MAX_DOMAIN_ID = 232

# ids this process already handed out, so one test session does not reuse one
_issued: set[int] = set()

_REMOVED = ("ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS", "ROS_DISCOVERY_SERVER", "ROS_SUPER_CLIENT")


def profile_path() -> Path:
    """Locate `fastdds_localhost.xml` next to the installed package.

    Order: the repository's `config/` (source tree or `pip install -e`), then
    `<prefix>/share/avic/config/` for an installed package (colcon's
    `install/avic/lib/pythonX.Y/site-packages/avic_ros/` -> `install/avic/share/...`),
    then `sys.prefix/share/avic/config/`. The ament index is not used: it is unset in a venv.
    """
    here = Path(__file__).resolve().parent  # .../avic_ros
    candidates = [here.parent / "config" / PROFILE_FILE]
    parents = here.parents  # site-packages, pythonX.Y, lib, <prefix>, ...
    if len(parents) > 3:
        candidates.append(parents[3] / "share" / "avic" / "config" / PROFILE_FILE)
    candidates.append(Path(sys.prefix) / "share" / "avic" / "config" / PROFILE_FILE)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    searched = ", ".join(str(c) for c in candidates)
    raise FileNotFoundError(f"Fast DDS profile {PROFILE_FILE} not found; searched {searched}")


def is_safe_domain_id(domain_id: int) -> bool:
    """True if `domain_id` is in one of SAFE_DOMAIN_RANGES."""
    return any(lo <= domain_id <= hi for lo, hi in SAFE_DOMAIN_RANGES)


def metatraffic_unicast_port(domain_id: int, participant_id: int = 0) -> int:
    """Well-known discovery (metatraffic unicast) UDP port of one participant of a domain."""
    return (_PORT_BASE + _DOMAIN_GAIN * domain_id + _D1_METATRAFFIC_UNICAST
            + _PARTICIPANT_GAIN * participant_id)


def domain_in_use(domain_id: int, participants: int = 4) -> bool:
    """True if a participant of `domain_id` seems to live on this host.

    Binds (never sends) a UDP socket on 127.0.0.1 at the discovery ports of the first
    `participants` participant ids; a port in use means the domain is taken. A participant
    bound to 0.0.0.0 is seen too (Linux refuses the specific bind then).
    """
    for pid in range(participants):
        port = metatraffic_unicast_port(domain_id, pid)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                return True
    return False


def free_domain_id(rng: random.Random | None = None) -> int:
    """Pick a domain id that no one on this host uses and this process has not handed out.

    Draws from SAFE_DOMAIN_RANGES without 0 (every tool's default), seeded from the PID, the
    clock and os.urandom, so concurrent test sessions start from different ids; skips ids
    whose discovery ports are bound (`domain_in_use`). Ids this process already returned come
    last. Raises RuntimeError if every id is in use.
    """
    rng = rng or random.Random(os.getpid() ^ time.monotonic_ns() ^ int.from_bytes(os.urandom(8), "little"))
    ids = [d for lo, hi in SAFE_DOMAIN_RANGES for d in range(lo, hi + 1) if d != 0]
    rng.shuffle(ids)
    ids.sort(key=lambda d: d in _issued)  # stable: fresh ids first, in shuffled order
    for domain_id in ids:
        if not domain_in_use(domain_id):
            _issued.add(domain_id)
            return domain_id
    raise RuntimeError("no free ROS domain id on this host")


def ros_environment(domain_id: int | None = None, base: Mapping[str, str] = os.environ,
                    *, profile: str | os.PathLike | None = None) -> dict[str, str]:
    """Return a copy of `base` set up for one loopback-only ROS process (see module doc).

    domain_id: None keeps base's ROS_DOMAIN_ID if it has one, else draws `free_domain_id()`;
    give the same id to every process of one run. Raises ValueError outside 0..232 (Fast DDS's
    limit on UDP); ids 102..214 are accepted but may collide with ephemeral ports.
    profile: another Fast DDS XML file, default `profile_path()`.
    """
    env = dict(base)
    if domain_id is None:
        inherited = env.get("ROS_DOMAIN_ID", "").strip()
        if inherited and not inherited.isdigit():
            raise ValueError(f"ROS_DOMAIN_ID {inherited!r} is not a domain id (an integer 0..{MAX_DOMAIN_ID})")
        domain_id = int(inherited) if inherited else free_domain_id()
    if isinstance(domain_id, bool) or not isinstance(domain_id, int):
        raise ValueError(f"ROS domain id must be an int, got {domain_id!r}")
    if not 0 <= domain_id <= MAX_DOMAIN_ID:
        raise ValueError(f"ROS domain id {domain_id} outside 0..{MAX_DOMAIN_ID}")
    path = Path(profile) if profile is not None else profile_path()
    if not path.is_file():
        raise FileNotFoundError(f"Fast DDS profile {path} not found")
    for name in _REMOVED:
        env.pop(name, None)
    env.update({
        "ROS_DOMAIN_ID": str(domain_id),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(path.resolve()),
        "FASTDDS_DEFAULT_PROFILES_FILE": str(path.resolve()),
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
    })
    return env
