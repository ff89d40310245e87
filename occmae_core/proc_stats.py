"""What a process costs, read from Linux's ``/proc``: CPU seconds per thread and resident memory.

Benchmarks use it to see where the time goes inside another process (the node's model threads against its
middleware's receive threads) without instrumenting it.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path


def rss_mib(pid: int) -> float:
    """Resident memory of ``pid`` (MiB, ``VmRSS``); NaN once it has exited."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _task_files(pid: int, name: str) -> dict[int, str]:
    """{thread id: the text of /proc/PID/task/TID/``name``} of every thread of ``pid`` alive now ({} once it
    exited; a thread that ends meanwhile is left out)."""
    out: dict[int, str] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            out[int(tid)] = Path(f"/proc/{pid}/task/{tid}/{name}").read_text()
        except OSError:
            continue
    return out


def thread_names(pid: int) -> dict[int, str]:
    """{thread id: its name (``comm``; the main thread's is the process's)} of every thread of ``pid`` alive now
    ({} once it exited)."""
    return {tid: text.strip() for tid, text in _task_files(pid, "comm").items()}


def thread_times(pid: int) -> dict[int, tuple[str, float]]:
    """{thread id: (its name, user + system CPU seconds)} of every thread of ``pid`` alive now ({} once it exited).
    The main thread is named ``main`` (the others inherit the process's name unless they set their own)."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[int, tuple[str, float]] = {}
    for tid, text in _task_files(pid, "stat").items():
        name = "main" if tid == pid else text[text.index("(") + 1:text.rindex(")")]
        fields = text[text.rindex(")") + 2:].split()  # fields[11], fields[12]: utime, stime (clock ticks)
        out[tid] = (name, (int(fields[11]) + int(fields[12])) / tick)
    return out


class ThreadCPU:
    """CPU seconds of every thread of some processes, by thread name, read once a second and at :meth:`totals`
    (a thread or process that ended keeps its last reading)."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.procs: dict[str, int] = {}
        self._last: dict[tuple[str, int], tuple[str, float]] = {}
        self._start: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, args=(period_s,), daemon=True)
        self._thread.start()

    def watch(self, role: str, pid: int) -> None:
        """Follow process ``pid`` under the name ``role`` (node, map, driver, ...)."""
        with self._lock:
            self.procs[role] = pid

    def mark(self) -> None:
        """Count from now: :meth:`totals` then gives the CPU each thread used since this call."""
        self._read()
        with self._lock:
            self._start = {k: cpu for k, (_, cpu) in self._last.items()}

    def _read(self) -> None:
        with self._lock:
            procs = list(self.procs.items())
        for role, pid in procs:
            for tid, value in thread_times(pid).items():
                with self._lock:
                    self._last[(role, tid)] = value

    def _loop(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            self._read()

    def totals(self) -> dict[str, dict[str, float]]:
        """{role: {thread name: CPU seconds since :meth:`mark` (or since start)}}, threads of one name summed."""
        self._read()
        out: dict[str, dict[str, float]] = {}
        with self._lock:
            for (role, tid), (name, cpu) in sorted(self._last.items()):
                used = cpu - self._start.get((role, tid), 0.0)
                out.setdefault(role, {})
                out[role][name] = round(out[role].get(name, 0.0) + used, 2)
        return out

    def stop(self) -> None:
        self._stop.set()
