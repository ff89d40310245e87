"""The Fast DDS profile for multi-MB clouds: whole messages through shared memory instead of 64 KB fragments.

Fast DDS cuts every message larger than its 512 KB shared-memory segment into fragments. Between two processes
of this machine a 2.7 MB cloud then takes 28 ms p50 (39 ms p99) there and back, against 8 ms (11 ms) with the
bundled ``config/fastdds_large_data.xml``, whose segment holds whole messages (``benchmarks/bench_transport.py``).
The profile acts on what a process sends, so the node's outputs gain from it by themselves; its input gains
only when the driver runs with it too::

    export FASTRTPS_DEFAULT_PROFILES_FILE=$(python -m occmae_ros.dds_profile)

occmae's own processes (the node, the bag player) apply it at start unless ``OCCMAE_DDS_PROFILE`` says otherwise
(``default``: Fast DDS's own transports; a path: that profile), the user already chose a Fast DDS profile or
transport, another RMW runs, or ``/dev/shm`` lacks the room for the segment.
"""
from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping
from importlib import resources
from pathlib import Path

#: the variable occmae sets; Fast DDS 2.x reads it, as does 3.x beside FASTDDS_DEFAULT_PROFILES_FILE
PROFILE_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"
#: variables with which a user has already configured Fast DDS: occmae leaves such a process alone
USER_CHOICES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE", "FASTDDS_BUILTIN_TRANSPORTS")
FAST_DDS_RMWS = ("", "rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")
#: the bundled profile's shared-memory segment (bytes); /dev/shm must hold several (the driver's, the node's)
SEGMENT_BYTES = 16 * 1024 * 1024


def bundled_profile() -> Path:
    """The bundled profile, ``occmae_ros/config/fastdds_large_data.xml``."""
    return Path(str(resources.files("occmae_ros") / "config" / "fastdds_large_data.xml"))


def apply_large_data_profile(env: MutableMapping[str, str] | None = None, shm: str = "/dev/shm") -> str:
    """Point this process's Fast DDS at the large-data profile (before ``rclpy.init``); say what was done.

    ``env``: the environment to change (default ``os.environ``). Returns one line for the log: the profile
    applied, or why none was. Raises FileNotFoundError naming ``OCCMAE_DDS_PROFILE`` when it names no file."""
    env = os.environ if env is None else env
    choice = env.get("OCCMAE_DDS_PROFILE", "")
    if choice == "default":
        return "Fast DDS default transports (OCCMAE_DDS_PROFILE=default)"
    rmw = env.get("RMW_IMPLEMENTATION", "")
    if rmw not in FAST_DDS_RMWS:
        return f"no Fast DDS profile: RMW_IMPLEMENTATION is {rmw}"
    chosen = [name for name in USER_CHOICES if env.get(name)]
    if chosen:
        return f"Fast DDS configured by the user ({chosen[0]}={env[chosen[0]]})"
    if choice:
        path = Path(choice)
        if not path.is_file():
            raise FileNotFoundError(f"OCCMAE_DDS_PROFILE={choice}: no such file (a Fast DDS XML profile, or "
                                    "'default' for Fast DDS's own transports)")
    else:
        path = bundled_profile()
        if not path.is_file():  # an install that left out the package data
            return f"Fast DDS default transports: the bundled profile {path} is missing"
        try:
            fs = os.statvfs(shm)
            free = fs.f_bavail * fs.f_frsize
        except OSError:
            free = 0
        if free < 4 * SEGMENT_BYTES:
            return (f"Fast DDS default transports: {shm} has {free // 2**20} MB free, the large-data profile "
                    f"wants {4 * SEGMENT_BYTES // 2**20} MB (docker: --shm-size)")
    env[PROFILE_VARIABLE] = str(path)
    return f"Fast DDS profile {path}"


def apply_or_exit(program: str) -> str:
    """For a program's ``main``: :func:`apply_large_data_profile`'s line for the log; a bad ``OCCMAE_DDS_PROFILE``
    ends ``program`` with one line on stderr and exit status 2."""
    try:
        return f"transport: {apply_large_data_profile()}"
    except FileNotFoundError as exc:
        sys.stderr.write(f"{program}: error: {exc}\n")
        raise SystemExit(2) from None


if __name__ == "__main__":
    # the path, for a driver's environment: export FASTRTPS_DEFAULT_PROFILES_FILE=$(python -m occmae_ros.dds_profile)
    sys.stdout.write(f"{bundled_profile()}\n")
