"""``occmae info``: what ``ros2 bag info`` is for bags, for LiDAR.

Per source, per topic: type and declared count; per PointCloud2 topic: fields, point_step, organized or not,
valid points per frame (min/median/max), rate from header stamps, x/y/z ranges and intensity range; for all
sources together: bags, clouds, hours of clouds and gigabytes on disk. Imports neither torch nor spconv.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from occmae_core.pointcloud2 import DATATYPE_NAMES, PointField, decode
from occmae_core.sources import expand_sources
from occmae_core.sources.bags import Bag, is_bag, stamp_ns
from occmae_core.sources.files import read_point_file
from occmae_core.sources.decoding import POINTCLOUD2_TYPES
from occmae_core.sources.health import check_bag

_CLOUD_TYPES = POINTCLOUD2_TYPES
#: above this many sources, the text report gives one line per source (``--details``: every report whole)
BRIEF_FROM = 20


@dataclass
class TopicReport:
    """One topic of one source; the cloud statistics stay None for topics that are not PointCloud2."""

    topic: str
    type: str
    count: int
    fields: list[dict[str, Any]] | None = None
    point_step: int | None = None
    organized: bool | None = None
    height: int | None = None
    width: int | None = None
    points_min: int | None = None
    points_median: float | None = None
    points_max: int | None = None
    rate_hz: float | None = None
    xyz_min: list[float] | None = None
    xyz_max: list[float] | None = None
    intensity_min: float | None = None
    intensity_max: float | None = None


@dataclass
class SourceReport:
    """One source; for a damaged bag, ``problems`` says what is wrong, ``readable`` how many of its PointCloud2
    messages can still be read, and the topics and statistics are those of the readable part."""

    path: str
    topics: list[TopicReport] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    readable: int | None = None
    declared: int | None = None
    bytes: int = 0
    duration_s: float = 0.0
    kind: str = "bag"

    @property
    def damaged(self) -> bool:
        return bool(self.problems)

    @property
    def clouds(self) -> int:
        return sum(t.count for t in self.topics if t.fields is not None or t.type in _CLOUD_TYPES)


class _CloudStats:
    """Running statistics over the frames of one topic."""

    def __init__(self) -> None:
        self.counts: list[int] = []
        self.stamps: list[int] = []
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)
        self.ilo, self.ihi = np.inf, -np.inf

    def add(self, points: np.ndarray, channels: tuple[str, ...], stamp: int) -> None:
        self.counts.append(len(points))
        self.stamps.append(stamp)
        if len(points):
            xyz = points[:, [channels.index(a) for a in ("x", "y", "z")]]
            self.lo = np.minimum(self.lo, xyz.min(axis=0))
            self.hi = np.maximum(self.hi, xyz.max(axis=0))
            if "intensity" in channels:
                col = points[:, channels.index("intensity")]
                self.ilo, self.ihi = min(self.ilo, float(col.min())), max(self.ihi, float(col.max()))

    def fill(self, rep: TopicReport) -> None:
        if not self.counts:
            return
        rep.points_min, rep.points_max = int(min(self.counts)), int(max(self.counts))
        rep.points_median = float(np.median(self.counts))
        dts = np.diff(np.sort(np.asarray(self.stamps, dtype=np.int64)))
        dts = dts[dts > 0]
        rep.rate_hz = round(1e9 / float(np.median(dts)), 3) if dts.size else None
        if np.isfinite(self.lo).all():
            rep.xyz_min = [round(float(v), 3) for v in self.lo]
            rep.xyz_max = [round(float(v), 3) for v in self.hi]
        if np.isfinite(self.ilo):
            rep.intensity_min, rep.intensity_max = round(self.ilo, 4), round(self.ihi, 4)


def _field_dicts(fields: Iterable[Any]) -> list[dict[str, Any]]:
    return [{"name": str(f.name), "offset": int(f.offset), "datatype": DATATYPE_NAMES.get(int(f.datatype),
             str(int(f.datatype))), "count": int(f.count)} for f in fields]


def bag_report(path: Path, topic: str | None = None) -> SourceReport:
    """Report for one bag; only ``topic`` gets cloud statistics when given, otherwise every PointCloud2 topic."""
    health = check_bag(path, topic, every_cloud_topic=True)
    rep = SourceReport(str(path), problems=health.problems, notes=health.notes)
    if not health.ok:
        rep.readable, rep.declared = health.readable, health.declared
    with Bag(path, salvage=not health.ok) as bag:
        topics = bag.topics()
        if topic is not None:
            bag.pointcloud_topic(topic)  # raises with the list of topics when it is not there
        clouds = [t.topic for t in topics if t.is_pointcloud2 and (topic is None or t.topic == topic)]
        reports = {t.topic: TopicReport(t.topic, t.msgtype, t.count) for t in topics}
        stats = {name: _CloudStats() for name in clouds}
        for name, _, msg in bag.messages(clouds):
            r = reports[name]
            if r.fields is None:
                r.fields = _field_dicts(msg.fields)
                r.point_step, r.height, r.width = int(msg.point_step), int(msg.height), int(msg.width)
                r.organized = int(msg.height) > 1
            cloud = decode(msg)
            stats[name].add(cloud.points, cloud.channels, stamp_ns(msg.header))
        for name, s in stats.items():
            s.fill(reports[name])
        rep.topics = list(reports.values())
        stamps = [t for s in stats.values() for t in s.stamps]
        rep.duration_s = (max(stamps) - min(stamps)) / 1e9 if stamps else 0.0
    rep.bytes = _size(path)
    return rep


def _size(path: Path) -> int:
    """Bytes on disk of a file, or of every file under a folder."""
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def files_report(paths: list[Path]) -> SourceReport:
    """Report for a run of point files, as one pseudo-topic named after the file kind."""
    kinds = sorted({"pcd" if p.suffix == ".pcd" else ("nuscenes_bin" if p.name.endswith(".pcd.bin") else "kitti_bin")
                    for p in paths})
    where = str(paths[0].parent) if len({p.parent for p in paths}) == 1 else str(paths[0])
    r = TopicReport("", "+".join(kinds), len(paths))
    stats = _CloudStats()
    for i, p in enumerate(paths):
        frame = read_point_file(p, i)
        if r.fields is None:
            r.fields = _field_dicts(PointField(c, 4 * k, 7, 1) for k, c in enumerate(frame.channels))
            r.point_step = 4 * len(frame.channels)
            r.organized = frame.organized_shape is not None
        stats.add(frame.points, frame.channels, frame.stamp_ns)
    stats.fill(r)
    stamps = stats.stamps
    return SourceReport(where, [r], bytes=sum(p.stat().st_size for p in paths), kind="files",
                        duration_s=(max(stamps) - min(stamps)) / 1e9 if len(stamps) > 1 else 0.0)


def info(paths: Iterable[str | Path], topic: str | None = None) -> list[SourceReport]:
    """Reports for every bag and every run of point files named by ``paths``."""
    out: list[SourceReport] = []
    run: list[Path] = []
    for p in expand_sources(paths):
        if is_bag(p):
            if run:
                out.append(files_report(run))
                run = []
            out.append(bag_report(p, topic))
        else:
            run.append(p)
    if run:
        out.append(files_report(run))
    return out


def totals(reports: list[SourceReport]) -> dict[str, Any]:
    """``{"sources", "bags", "clouds", "hours", "gigabytes", "damaged"}`` over every report: clouds are the
    PointCloud2 messages (readable ones of damaged bags), hours the sum of each source's first-to-last cloud
    stamp, gigabytes 10^9 bytes on disk."""
    return {"sources": len(reports), "bags": sum(r.kind == "bag" for r in reports),
            "clouds": sum(r.clouds for r in reports),
            "hours": round(sum(r.duration_s for r in reports) / 3600.0, 4),
            "gigabytes": round(sum(r.bytes for r in reports) / 1e9, 4),
            "damaged": sum(r.damaged for r in reports)}


def to_json(reports: list[SourceReport]) -> dict[str, Any]:
    """``{"sources": [{"path", "topics": [{"topic", "type", "count", "fields", "point_step", ...}], "bytes",
    "duration_s"}], "totals": {...}}`` (:func:`totals`); a damaged bag adds ``"problems"``,
    ``"readable_messages"`` and ``"declared_messages"``, a bag with notes ``"notes"``."""
    out = []
    for r in reports:
        src: dict[str, Any] = {"path": r.path, "topics": [{k: v for k, v in asdict(t).items() if v is not None}
                                                          for t in r.topics]}
        if r.damaged:
            src.update(problems=r.problems, readable_messages=r.readable, declared_messages=r.declared)
        if r.notes:
            src["notes"] = r.notes
        src.update(bytes=r.bytes, duration_s=round(r.duration_s, 3))
        out.append(src)
    return {"sources": out, "totals": totals(reports)}


def format_totals(reports: list[SourceReport]) -> str:
    t = totals(reports)
    damaged = f", {t['damaged']} damaged" if t["damaged"] else ""
    return (f"total: {t['sources']} sources ({t['bags']} bags{damaged}), {t['clouds']} clouds, "
            f"{t['hours']:.3f} h of clouds, {t['gigabytes']:.3f} GB")


def format_text(reports: list[SourceReport], details: bool | None = None) -> str:
    """Human-readable report: every source whole, or with more than :data:`BRIEF_FROM` sources (``details``
    None) or ``details=False`` one line each; then the totals."""
    if details is None:
        details = len(reports) <= BRIEF_FROM
    if not details:
        lines = [f"{'source':60s} {'clouds':>8s} {'seconds':>9s} {'MB':>9s}"]
        for r in reports:
            flag = f"  DAMAGED: {'; '.join(r.problems)}" if r.damaged else ""
            lines.append(f"{r.path:60s} {r.clouds:8d} {r.duration_s:9.1f} {r.bytes / 1e6:9.1f}{flag}")
        return "\n".join(lines + [format_totals(reports), "(--details: every topic, layout and range)"])
    lines: list[str] = []
    for src in reports:
        lines.append(f"{src.path}")
        for problem in src.problems:
            lines.append(f"  DAMAGED: {problem}")
        for note in src.notes:
            lines.append(f"  note: {note}")
        if src.damaged:
            of = f" of {src.declared} declared" if src.declared is not None else ""
            lines.append(f"  {src.readable}{of} PointCloud2 messages are readable; the figures below are theirs")
        for t in src.topics:
            lines.append(f"  {t.topic or '(files)':40s} {t.type:36s} {t.count:8d}")
            if t.fields is None:
                continue
            shape = f"organized {t.height} x {t.width}" if t.organized else "unorganized"
            lines.append(f"    point_step {t.point_step}, {shape}")
            lines.append("    fields: " + ", ".join(
                f"{f['name']}@{f['offset']}:{f['datatype']}{'' if f['count'] == 1 else 'x' + str(f['count'])}"
                for f in t.fields))
            if t.points_min is not None:
                lines.append(f"    points/frame min {t.points_min}, median {t.points_median:g}, max {t.points_max}"
                             + (f"; rate {t.rate_hz:g} Hz" if t.rate_hz else ""))
            if t.xyz_min is not None:
                rng = ", ".join(f"{a} [{lo:g}, {hi:g}]" for a, lo, hi in zip("xyz", t.xyz_min, t.xyz_max))
                lines.append(f"    range m: {rng}")
            if t.intensity_min is not None:
                lines.append(f"    intensity [{t.intensity_min:g}, {t.intensity_max:g}]")
    return "\n".join(lines + [format_totals(reports)])
