"""Which sources of a run are damaged, and whether the run may go on: each bag read once through the salvaging
readers (:mod:`occmae_core.sources.salvage`) and compared with what it declares (:func:`check_bag`);
:func:`usable_sources` does so for every bag of a run and decides, with ``skip_bad``, what the run reads."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from occmae_core.sources.bags import Bag, BagReadError, is_bag

log = logging.getLogger(__name__)


@dataclass
class BagHealth:
    """What one bag declares against what can be read of it.

    ``declared``: cloud messages the bag says it holds (None where it cannot say: no summary, no readable
    metadata); ``readable``: cloud messages that can be read; ``problems``: empty when the bag is whole.
    """

    path: str
    topic: str | None
    declared: int | None
    readable: int
    problems: list[str]
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def describe(self) -> str:
        of = f" of {self.declared} declared" if self.declared is not None else ""
        return (f"{self.path}: {'; '.join(self.problems + self.notes)}; {self.readable}{of} "
                f"{self.topic or 'PointCloud2'} messages are readable")


def _cloud_topics(bag, topic: str | None, every_cloud_topic: bool) -> list:
    """The topics to check: ``topic`` (or the bag's only PointCloud2 topic), or with ``every_cloud_topic`` and no
    ``topic``, every PointCloud2 topic of the bag (``bag.pointcloud_topic`` raises where none is there)."""
    if every_cloud_topic and topic is None:
        clouds = [t for t in bag.topics() if t.is_pointcloud2]
        if clouds:
            return clouds
    return [bag.pointcloud_topic(topic)]


def check_bag(path: str | Path, topic: str | None = None, every_cloud_topic: bool = False) -> BagHealth:
    """Read all of a bag once, through the salvaging readers, and compare with what it declares.

    ``every_cloud_topic`` (with no ``topic``): the counts of all its PointCloud2 topics together, for ``occmae
    info``, which reports every one; without, a bag with several PointCloud2 topics needs ``topic``. Raises
    :class:`~occmae_core.sources.bags.BagReadError` for a question the bag cannot answer that is not damage (a
    topic it lacks, several PointCloud2 topics and no choice).
    """
    path = Path(path)
    problems: list[str] = []
    declared = None
    names = topic
    try:
        with Bag(path) as bag:
            infos = _cloud_topics(bag, topic, every_cloud_topic)
            declared, names = sum(i.count for i in infos), ", ".join(i.topic for i in infos)
            topic = infos[0].topic if len(infos) == 1 else topic
    except BagReadError as exc:
        if "choose one with --topic" in str(exc) or "no topic " in str(exc) or ", not sensor_msgs" in str(exc):
            raise
        problems.append(str(exc).removeprefix(f"{path}: "))
    with Bag(path, salvage=True) as bag:
        if bag.problems:  # the salvaging readers say it better than the error of the ordinary one
            problems = list(bag.problems)
        notes = list(bag.notes)
        try:
            infos = _cloud_topics(bag, topic, every_cloud_topic)
        except BagReadError:
            return BagHealth(str(path), topic, declared, 0, problems or ["no readable PointCloud2 message"], notes)
        readable = sum(i.count for i in infos)
        names = ", ".join(i.topic for i in infos)
        topic = infos[0].topic if len(infos) == 1 else topic
    if declared is not None and readable != declared and not problems:
        problems.append(f"it declares {declared} {names} messages and holds {readable}")
    return BagHealth(str(path), topic, declared, readable, problems, notes)


@dataclass(frozen=True)
class UsableSources:
    """The sources a run reads: ``paths`` in order, the damaged ones among them to read through the salvaging
    readers (``salvage``), and the reports of every damaged bag (``damaged``, including ``skipped`` ones that have
    nothing readable)."""

    paths: list[Path]
    salvage: frozenset[str]
    damaged: list[BagHealth]
    skipped: list[str]

    def report(self) -> list[str]:
        """One line per damaged bag: what is wrong and what the run does with it."""
        return [f"--skip-bad: {h.describe()}; "
                + ("skipped: nothing readable" if h.path in self.skipped else f"using its {h.readable} readable frames")
                for h in self.damaged]

    def announce(self) -> None:
        """Print and log :meth:`report`."""
        for line in self.report():
            log.warning(line)
            print(line)


def usable_sources(paths: Iterable[Path], topic: str | None, skip_bad: bool, announce: bool = False
                   ) -> UsableSources:
    """Check every bag among ``paths`` before a run reads any of it; ``announce``: print and log the report.

    Whole bags pass. Without ``skip_bad`` a damaged bag stops the run here with a
    :class:`~occmae_core.sources.SourceError` that names each damaged file, what is wrong and how many frames are
    still readable. With ``skip_bad`` the readable frames of damaged bags are used, bags with none are skipped,
    and the report is logged.
    """
    from occmae_core.sources import SourceError

    paths = list(paths)
    damaged = [h for h in (check_bag(p, topic) for p in paths if is_bag(p)) if not h.ok]
    if damaged and not skip_bad:
        raise SourceError(f"{len(damaged)} damaged source(s), nothing was trained or scored: "
                          + " | ".join(h.describe() for h in damaged)
                          + ". Give --skip-bad to use the readable frames and skip what is left")
    skipped = [h.path for h in damaged if h.readable == 0]
    kept = [p for p in paths if str(p) not in skipped]
    if not kept:
        raise SourceError("--skip-bad: no source has a readable frame: "
                          + " | ".join(h.describe() for h in damaged))
    usable = UsableSources(kept, frozenset(h.path for h in damaged if h.readable > 0), damaged, skipped)
    if announce:
        usable.announce()
    return usable
