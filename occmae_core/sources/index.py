"""The source index: what one look at each source learns (its cloud topic, frame count, layout, poses, damage,
the frames that are not near-duplicates), kept as plain JSON keyed by each file's identity.

A run looks up every source in its own ``RUN/index.json`` and in a shared cache (default
``~/.cache/occmae/sources.json``, ``$OCCMAE_CACHE``); only sources missing from both, or whose files changed
(path, size, modification time of every file), are read, once each, in parallel processes. The cache is
untrusted input: a truncated, foreign or hand-edited file, or an entry of the wrong shape, is rebuilt with a
warning, never trusted. The index never writes into, moves or copies any part of the corpus.
"""
from __future__ import annotations

import json
import logging
import os
import stat
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from occmae_core.sources.bags import ODOMETRY_TYPES, TF_TYPES, Bag, BagReadError, is_bag, stamp_ns
from occmae_core.sources.dedup import DedupParams, OccupancyDeduplicator, keep_by_pose
from occmae_core.sources.kitti import KittiSequence, is_kitti_sequence

log = logging.getLogger(__name__)

FORMAT = "occmae-source-index"
VERSION = 1
#: below this many sources to read, the first look runs in this process (starting workers costs more)
PARALLEL_FROM = 16


def default_cache() -> Path:
    """``$OCCMAE_CACHE/sources.json``, default ``~/.cache/occmae/sources.json``."""
    root = os.environ.get("OCCMAE_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "occmae")
    return Path(root) / "sources.json"


@dataclass
class IndexedSource:
    """One source as the index knows it.

    ``frames``: readable cloud frames (the declared count of a whole bag); ``kept``: indices (0-based, ascending)
    of the frames that are not near-duplicates; ``salvage``: damaged, to be read through the salvaging readers;
    ``problems``: what is damaged; ``poses``: "tf", "odometry", "kitti" or None; ``duration_s``: first to last
    cloud stamp; ``bytes``: size on disk; ``layout``: the first cloud's fields, point_step, height and width.
    """

    path: str
    kind: str
    topic: str | None
    frames: int
    kept: list[int]
    identity: list[list]
    dedup: dict
    salvage: bool = False
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    declared: int | None = None
    poses: str | None = None
    duration_s: float = 0.0
    bytes: int = 0
    layout: dict | None = None

    def to_dict(self) -> dict:
        """The entry as plain data (shallow: its lists are shared, not copied)."""
        return {k: getattr(self, k) for k in _FIELD_TYPES}


_FIELD_TYPES: dict[str, Any] = {
    "path": str, "kind": str, "topic": (str, type(None)), "frames": int, "kept": list, "identity": list,
    "dedup": dict, "salvage": bool, "problems": list, "notes": list, "declared": (int, type(None)),
    "poses": (str, type(None)), "duration_s": (int, float), "bytes": int, "layout": (dict, type(None))}


def identity(path: Path, kind: str | None = None) -> list[list]:
    """[[name, size, mtime_ns], ...] of every file the source consists of (a bag folder: each file in it; a KITTI
    sequence: poses.txt, calib.txt and the velodyne folder with its scan count). ``kind`` ("bag", "kitti",
    "file"), when known, spares finding it out."""
    path = Path(path)
    if kind == "kitti" or (kind is None and is_kitti_sequence(path)):
        scans = path / "velodyne"
        st = scans.stat()
        out = [["velodyne/", sum(1 for _ in os.scandir(scans)), st.st_mtime_ns]]
        names = ["poses.txt", "calib.txt"] + (["times.txt"] if (path / "times.txt").exists() else [])
        return out + [[n, (path / n).stat().st_size, (path / n).stat().st_mtime_ns] for n in names]
    if path.is_dir():
        return [[e.name, e.stat().st_size, e.stat().st_mtime_ns] for e in sorted(os.scandir(path), key=lambda e: e.name)
                if e.is_file()]
    st = path.stat()
    return [[path.name, st.st_size, st.st_mtime_ns]]


def unchanged(path: Path, ident: list[list]) -> bool:
    """True when every file that ``ident`` (from :func:`identity`) names is still there with the same size and
    modification time: one stat per file, no listing (a bag that gains a split file rewrites its metadata.yaml)."""
    try:
        st = os.stat(path)
        if not stat.S_ISDIR(st.st_mode):
            return len(ident) == 1 and [st.st_size, st.st_mtime_ns] == ident[0][1:]
        for name, size, mtime in ident:
            if name.endswith("/"):  # a KITTI scan folder: its count and modification time
                f = os.path.join(path, name)
                if os.stat(f).st_mtime_ns != mtime or sum(1 for _ in os.scandir(f)) != size:
                    return False
            else:
                fs = os.stat(os.path.join(path, name))
                if fs.st_size != size or fs.st_mtime_ns != mtime:
                    return False
    except OSError:
        return False
    return True


def _valid(entry: Any) -> bool:
    """True for an entry of exactly the index's shape; anything else is rebuilt."""
    if not isinstance(entry, dict) or set(entry) != set(_FIELD_TYPES):
        return False
    for k, t in _FIELD_TYPES.items():
        v = entry[k]
        if not isinstance(v, t) or (t is int and isinstance(v, bool)):
            return False
    kept, frames = entry["kept"], entry["frames"]
    if frames < 0 or entry["kind"] not in ("bag", "kitti", "file") or len(kept) > frames:
        return False
    if not all(isinstance(i, int) and not isinstance(i, bool) for i in kept):
        return False
    if any(b <= a for a, b in zip(kept, kept[1:])) or (kept and (kept[0] < 0 or kept[-1] >= frames)):
        return False
    return all(isinstance(r, list) and len(r) == 3 and isinstance(r[0], str) and all(isinstance(x, int) for x in r[1:])
               for r in entry["identity"])


def index_key(path: str | Path, topic: str | None) -> str:
    """An entry's key: the source's absolute path and the topic asked for (none: its only cloud topic)."""
    return f"{os.path.abspath(path)}\t{topic or ''}"


def read_index(path: Path) -> dict[str, dict]:
    """Valid entries of an index file ({} when it is absent); a damaged or foreign file is named and ignored."""
    path = Path(path)
    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        log.warning("%s: not a readable source index (%s); rebuilding what it held", path, exc)
        return {}
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("version") != VERSION \
            or not isinstance(doc.get("entries"), dict):
        log.warning("%s: not an occmae source index of version %d; rebuilding what it held", path, VERSION)
        return {}
    entries = {k: e for k, e in doc["entries"].items() if isinstance(k, str) and _valid(e)}
    if len(entries) != len(doc["entries"]):
        log.warning("%s: %d of %d entries are malformed; those sources are read again", path,
                    len(doc["entries"]) - len(entries), len(doc["entries"]))
    return entries


def write_index(path: Path, entries: dict[str, dict], base: dict[str, dict] | None = None) -> None:
    """Write ``entries`` over ``base`` (entries the file held, already read and validated) atomically: a
    temporary file renamed over ``path``, so that a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc_entries = {**(base or {}), **entries}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:  # dumps, not dump: dump encodes in Python, 5x slower
            f.write(json.dumps({"format": FORMAT, "version": VERSION, "entries": doc_entries}, separators=(",", ":")))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ------------------------------------------------------------------ the first look at one source
def _scan_bag(bag: Bag, topic: str | None, dedup: DedupParams) -> dict:
    """One pass over a bag's cloud topic (headers parsed in place; x, y, z decoded only for the occupancy rule)
    and its transforms."""
    from occmae_core.pointcloud2 import decode
    from occmae_core.sources.poses import PoseLookupError, read_poses

    info = bag.pointcloud_topic(topic)
    pose_topics = [t for t in bag.topics() if t.msgtype in TF_TYPES + ODOMETRY_TYPES]
    buffer = read_poses(bag) if pose_topics and dedup.enabled else None
    have_poses = buffer is not None and len(buffer.frames) > 0
    occupancy = OccupancyDeduplicator(dedup) if dedup.enabled and not have_poses else None
    stamps: list[int] = []
    poses: list[np.ndarray | None] = []
    kept: list[int] = []
    layout = None
    for index, (_, _, msg) in enumerate(bag.messages([info.topic])):
        if layout is None:
            layout = {"fields": [[str(f.name), int(f.offset), int(f.datatype), int(f.count)] for f in msg.fields],
                      "point_step": int(msg.point_step), "height": int(msg.height), "width": int(msg.width)}
        stamp = stamp_ns(msg.header)
        stamps.append(stamp)
        if have_poses:
            try:
                poses.append(buffer.lookup(str(msg.header.frame_id), stamp))
            except PoseLookupError:
                poses.append(None)
        elif occupancy is not None and occupancy.keep(decode(msg, ["x", "y", "z"]).points):
            kept.append(index)
    n = len(stamps)
    if have_poses:
        kept = keep_by_pose(poses, dedup)
    elif occupancy is None:
        kept = list(range(n))
    kind = None
    if have_poses:
        kind = "tf" if any(t.msgtype in TF_TYPES for t in pose_topics) else "odometry"
    return {"topic": info.topic, "frames": n, "kept": kept, "layout": layout, "poses": kind,
            "duration_s": (max(stamps) - min(stamps)) / 1e9 if stamps else 0.0}


def probe(path: str | Path, topic: str | None = None, dedup: DedupParams = DedupParams()) -> dict:
    """The index entry of one source, from one look at it. Damaged bags are named in ``problems`` and their
    readable frames counted through the salvaging readers; a question the bag cannot answer (no such topic,
    several PointCloud2 topics) raises :class:`~occmae_core.sources.bags.BagReadError`."""
    path = Path(path)
    ident = identity(path)
    size = sum(r[1] for r in ident if not r[0].endswith("/"))
    base = {"path": str(path), "identity": ident, "dedup": dedup.to_dict(), "salvage": False, "problems": [],
            "notes": [], "declared": None, "poses": None, "duration_s": 0.0, "bytes": size, "layout": None}
    if is_kitti_sequence(path):
        seq = KittiSequence(path)
        kept = keep_by_pose(list(seq.poses[:len(seq)]), dedup) if dedup.enabled else list(range(len(seq)))
        stamps = seq.stamps_ns[:len(seq)]
        size = sum(f.stat().st_size for f in seq.scans)
        return {**base, "kind": "kitti", "topic": None, "frames": len(seq), "kept": kept, "poses": "kitti",
                "bytes": size, "duration_s": float(stamps[-1] - stamps[0]) / 1e9}
    if not is_bag(path):
        return {**base, "kind": "file", "topic": None, "frames": 1, "kept": [0]}
    try:
        with Bag(path) as bag:
            declared = bag.pointcloud_topic(topic).count
            scan = _scan_bag(bag, topic, dedup)
        return {**base, "kind": "bag", **scan, "declared": declared}
    except BagReadError as first:
        from occmae_core.sources.health import check_bag

        health = check_bag(path, topic)  # re-raises what is a question, not damage
        problems = health.problems or [str(first).removeprefix(f"{path}: ")]
        entry = {**base, "kind": "bag", "topic": health.topic or topic, "frames": 0, "kept": [], "salvage": True,
                 "problems": problems, "notes": health.notes, "declared": health.declared}
        if health.readable:
            with Bag(path, salvage=True) as bag:
                entry.update(_scan_bag(bag, topic, dedup))
        return entry


def _probe_args(args: tuple) -> dict:
    return probe(*args)


# ------------------------------------------------------------------ a run's sources
@dataclass
class IndexReport:
    """How a run's index was made: sources found in an index, read anew, and the seconds it took."""

    from_index: int = 0
    probed: int = 0
    seconds: float = 0.0
    rebuilt: list[str] = field(default_factory=list)


def index_sources(paths: Iterable[Path], topic: str | None = None, dedup: DedupParams = DedupParams(),
                  run_index: Path | None = None, cache: Path | None = None, workers: int | None = None,
                  progress: bool = True) -> tuple[list[IndexedSource], IndexReport]:
    """The index entry of every source in ``paths``, in order: from ``cache`` or ``run_index`` where an entry
    for the same topic and thresholds matches the files' identity, else from :func:`probe` (``workers``
    processes: default the cores, 0 or 1 here); then ``cache`` is updated (the run writes ``run_index``)."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    paths = list(paths)
    cached = read_index(cache) if cache is not None else {}
    own: dict[str, dict] | None = None  # the run's own index, read only for what the cache lacks
    report = IndexReport()
    wanted = dedup.to_dict()
    entries: list[dict | None] = []
    todo: list[int] = []
    for i, p in enumerate(paths):
        key = index_key(p, topic)
        e = cached.get(key)
        if (e is None or e["dedup"] != wanted) and run_index is not None:
            own = read_index(run_index) if own is None else own
            e = own.get(key, e)
        if e is not None and e["dedup"] == wanted and unchanged(p, e["identity"]):
            entries.append({**e, "path": str(p)})
        else:
            if e is not None:
                report.rebuilt.append(str(p))
            entries.append(None)
            todo.append(i)
    report.from_index, report.probed = len(paths) - len(todo), len(todo)
    if todo:
        jobs = [(paths[i], topic, dedup) for i in todo]
        n = (os.cpu_count() or 1) if workers is None else workers
        bar = tqdm(total=len(jobs), desc="first look at the sources", unit="source", disable=not progress)
        if n > 1 and len(jobs) >= PARALLEL_FROM:
            import multiprocessing as mp

            with ProcessPoolExecutor(min(n, len(jobs)), mp_context=mp.get_context("forkserver")) as pool:
                for i, e in zip(todo, pool.map(_probe_args, jobs, chunksize=max(1, min(64, len(jobs) // (8 * n))))):
                    entries[i] = e
                    bar.update(1)
        else:
            for i, job in zip(todo, jobs):
                entries[i] = probe(*job)
                bar.update(1)
        bar.close()
    if cache is not None and todo:
        try:
            write_index(cache, {index_key(p, topic): e for p, e in zip(paths, entries)}, base=cached)
        except OSError as exc:  # a read-only cache costs the next run its first look, nothing more
            log.warning("%s: cannot write the source index (%s)", cache, exc)
    report.seconds = time.perf_counter() - t0
    return [IndexedSource(**{k: e[k] for k in _FIELD_TYPES}) for e in entries], report


def entries_to_json(sources: list[IndexedSource]) -> str:
    """The index of a run as one JSON string (what rank 0 sends the other ranks)."""
    return json.dumps([s.to_dict() for s in sources], separators=(",", ":"))


def entries_from_json(text: str) -> list[IndexedSource]:
    """The inverse of :func:`entries_to_json`, every entry validated."""
    raw = json.loads(text)
    if not isinstance(raw, list) or not all(_valid(e) for e in raw):
        raise ValueError("the source index sent by rank 0 is malformed")
    return [IndexedSource(**e) for e in raw]
