"""The threads that run this process's model, and how they yield the cores to the rest of the process.

A model step on the CPU runs on the thread that calls it and on the OpenMP workers of that thread's team: torch's
operations and the native kernels (built against torch's own libgomp) reuse the same workers for every parallel
region; spconv's operations, the workers of the libgomp it bundles. Those threads, and only those, are the
process's compute threads. Every other thread a ROS process has carries the process's name too (rclpy's signal
thread, the middleware's graph listener, a thread of torch's own), so a thread's name cannot tell them apart;
the team is asked instead (:func:`openmp_team`).

Linux, per thread: SCHED_IDLE (``idle``) lets any thread of normal policy that wakes take the core at once;
niceness (``nice``) lets it wait up to a time slice. Leaving SCHED_IDLE, or taking niceness back, needs
CAP_SYS_NICE or an RLIMIT_NICE above the default: an unprivileged process lowers its threads for good.
"""
from __future__ import annotations

import ctypes
import os
import threading
from pathlib import Path

#: the values of the occupancy node's ``compute_policy`` parameter
COMPUTE_POLICIES = ("idle", "nice", "normal")

_TEAM_BODY = ctypes.CFUNCTYPE(None, ctypes.c_void_p)


def _loaded_libgomps() -> list[str]:
    """Paths of the libgomp libraries this process has loaded: torch's, and spconv's own copy once it is imported."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return []
    return sorted({line.split()[-1] for line in maps.splitlines()
                   if "libgomp" in line and line.split()[-1].startswith("/")})


def openmp_team(threads: int) -> list[int]:
    """Native thread ids of the calling thread and of the OpenMP workers its parallel regions of ``threads`` threads
    run on (the caller first): one empty region in each libgomp loaded, in which each member reports its id (each
    copy of libgomp keeps its own workers; a copy's first region starts them). Only the caller where no libgomp
    is loaded (then torch's operations run on the caller alone)."""
    caller = threading.get_native_id()
    members: set[int] = set()
    lock = threading.Lock()

    def report(_: int | None) -> None:
        with lock:
            members.add(threading.get_native_id())

    body = _TEAM_BODY(report)
    for path in _loaded_libgomps() if threads > 1 else []:
        gomp = ctypes.CDLL(path)  # already loaded: the same state its users see
        gomp.GOMP_parallel.argtypes = [_TEAM_BODY, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint]
        gomp.GOMP_parallel.restype = None
        gomp.GOMP_parallel(body, None, threads, 0)
    return [caller, *sorted(members - {caller})]


def lower_compute_threads(policy: str, nice: int, threads: int) -> list[int]:
    """Lower the calling thread and its OpenMP team of ``threads`` threads (:func:`openmp_team`) and no other thread;
    returns the thread ids changed. Workers the team starts later inherit the caller's policy and niceness.

    ``policy`` ``idle``: SCHED_IDLE; ``nice``: ``nice`` added to their niceness (at most 19); ``normal``:
    nothing. Raises ValueError naming an unknown ``policy``; PermissionError where the system forbids it."""
    if policy not in COMPUTE_POLICIES:
        raise ValueError(f"compute_policy {policy!r}: expected one of {', '.join(COMPUTE_POLICIES)}")
    if policy == "normal":
        return []
    changed = []
    for tid in openmp_team(threads):
        try:
            if policy == "idle":
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            else:
                os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
            changed.append(tid)
        except ProcessLookupError:  # the thread ended meanwhile
            pass
    return changed


def restore_calling_thread(niceness: int) -> bool:
    """Put the calling thread back under SCHED_OTHER at ``niceness``, so that work after the model's (a shutdown)
    does not wait for an idle core; False where the system forbids it (see the module's note)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
    except PermissionError:
        return False
    return True
