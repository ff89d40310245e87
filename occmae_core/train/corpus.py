"""The frames a run trains on: the indexed sources, less near-duplicates, thinned by the run's sampling.

Everything here is decided from the index alone (no cloud is read), once per run, so that every rank, every
data-loader worker and a resumed run agree on it; :meth:`Corpus.fingerprint` lets a resume check that they do.
"""
from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from occmae_core.sources.index import IndexedSource


@dataclass(frozen=True)
class Sampling:
    """How a run thins its corpus, after near-duplicates are skipped: ``every``: every N-th remaining frame of
    each source; ``fraction``: each remaining frame kept with this probability (seeded); ``max_frames``: at most
    this many frames, drawn uniformly from what is left (seeded)."""

    every: int = 1
    fraction: float = 1.0
    max_frames: int | None = None

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"--every {self.every}: must be 1 or more")
        if not 0.0 < self.fraction <= 1.0:
            raise ValueError(f"--keep-fraction {self.fraction}: must be in (0, 1]")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"--max-frames {self.max_frames}: must be 1 or more")


@dataclass
class Corpus:
    """``sources`` in order; ``frames[j]``: the frame indices of source j that are trained (ascending);
    ``offsets[j]``: the global index of source j's frame 0 (frames of all sources before it, duplicates
    included), so that a sample's ``index`` names one frame of the whole corpus."""

    sources: list[IndexedSource]
    frames: list[np.ndarray]
    offsets: list[int]

    @property
    def total(self) -> int:
        return int(sum(len(f) for f in self.frames))

    def fingerprint(self) -> str:
        """sha256 over the sources' paths, topics and trained frame indices."""
        h = hashlib.sha256()
        for s, f in zip(self.sources, self.frames):
            h.update(f"{s.path}\t{s.topic}\t{len(f)}\n".encode())
            h.update(np.asarray(f, dtype="<i8").tobytes())
        return h.hexdigest()

    def report(self) -> dict:
        """What ``RUN/data.json`` records: frames read, kept and skipped, per source and in all."""
        rows = []
        for s, f in zip(self.sources, self.frames):
            rows.append({"path": s.path, "topic": s.topic, "frames": s.frames, "kept": len(f),
                         "skipped_duplicates": s.frames - len(s.kept), "poses": s.poses,
                         **({"problems": s.problems} if s.problems else {})})
        frames = sum(s.frames for s in self.sources)
        dup = sum(s.frames - len(s.kept) for s in self.sources)
        return {"frames": frames, "kept": self.total, "skipped_duplicates": dup,
                "sampled_out": frames - dup - self.total, "sources": rows}


def build_corpus(sources: list[IndexedSource], sampling: Sampling = Sampling(), seed: int = 0) -> Corpus:
    """The corpus of ``sources`` under ``sampling`` (the draws follow from ``seed`` alone)."""
    offsets = np.concatenate([[0], np.cumsum([s.frames for s in sources])])[:-1].astype(int).tolist()
    rng = np.random.default_rng([seed, 0x5A3D])
    frames = []
    for s in sources:
        f = np.asarray(s.kept, dtype=np.int64)[::sampling.every]
        if sampling.fraction < 1.0:
            f = f[rng.random(len(f)) < sampling.fraction]
        frames.append(f)
    total = sum(len(f) for f in frames)
    if sampling.max_frames is not None and total > sampling.max_frames:
        chosen = np.zeros(total, dtype=bool)
        chosen[rng.choice(total, sampling.max_frames, replace=False)] = True
        parts = np.split(chosen, np.cumsum([len(f) for f in frames])[:-1])
        frames = [f[c] for f, c in zip(frames, parts)]
    return Corpus(list(sources), frames, offsets)


def corpus_of(paths: list[str | Path], topic: str | None = None, dedup: bool = False) -> Corpus:
    """A corpus of every frame of ``paths`` (near-duplicates kept unless ``dedup``), read without any index
    file: for tests, benchmarks and short evaluations."""
    from occmae_core.sources import expand_sources
    from occmae_core.sources.dedup import DedupParams
    from occmae_core.sources.index import index_sources

    sources, _ = index_sources(expand_sources(paths), topic, DedupParams(enabled=dedup), workers=0, progress=False)
    return build_corpus(sources)


def sampling_dict(sampling: Sampling) -> dict:
    return asdict(sampling)
