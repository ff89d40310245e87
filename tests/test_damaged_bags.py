"""Damaged bags: cut files, chunks failing their CRC, wrong or missing metadata.yaml, compressed bags without it,
empty files. Each is read as far as it is whole, `occmae info` says what is wrong and what is readable, and the
runs stop before any work or, with --skip-bad, use exactly the readable frames."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from occmae_core.pointcloud2 import encode
from occmae_core.sources import Bag, BagReadError, SourceError, expand_sources, iter_frames
from occmae_core.sources.health import check_bag, usable_sources
from occmae_core.sources.writer import BagWriter

TOPIC = "/points"
FRAMES = 8
DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])


def _clouds(n: int = FRAMES, points: int = 3000, seed: int = 0) -> list[np.ndarray]:
    """Distinct random clouds inside the realtime grid, so that a frame read back can only equal its original."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        a = np.zeros(points, DTYPE)
        a["x"], a["y"] = rng.uniform(-30, 30, points), rng.uniform(-30, 30, points)
        a["z"], a["intensity"] = rng.uniform(-1.5, 2.0, points), rng.uniform(0, 1, points)
        out.append(a)
    return out


def _stamp(i: int) -> int:
    return 1_000_000_000 + i * 100_000_000


def _write(path: Path, storage: str = "mcap", compression: str | None = None, clouds=None) -> Path:
    with BagWriter(path, storage=storage, compression=compression) as w:
        for i, arr in enumerate(clouds or _clouds()):
            w.write_transforms("/tf", _stamp(i), [("map", "lidar", np.array([float(i), 0, 0]),
                                                   np.array([0, 0, 0, 1.0]))])
            w.write_cloud(TOPIC, encode(arr), _stamp(i), "lidar")
    return path


def _rosbag2_style_mcap(src: Path, dst: Path) -> Path:
    """``src`` rewritten as rosbag2's C++ writer does it: chunk CRCs on (rosbags writes none), and here one
    message per chunk, so that damage to one chunk costs exactly one message."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        writer = Writer(out, chunk_size=1, compression=CompressionType.ZSTD, enable_crcs=True)
        writer.start(profile="ros2", library="test")
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], channel.metadata)
            writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        writer.finish()
    return dst


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> dict:
    """A written drive: its rosbags folder, the CRC'd one-message-per-chunk MCAP, its clouds and chunk layout."""
    from mcap.reader import make_reader

    root = tmp_path_factory.mktemp("damaged")
    clouds = _clouds()
    folder = _write(root / "drive", clouds=clouds)
    mcap = _rosbag2_style_mcap(folder / "drive.mcap", root / "drive_crc.mcap")
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
    cloud_channel = next(cid for cid, ch in summary.channels.items() if ch.topic == TOPIC)
    # (end byte of the chunk, whether it holds a cloud) in file order
    chunks = sorted((c.chunk_start_offset, c.chunk_start_offset + c.chunk_length, cloud_channel in c.message_index_offsets)
                    for c in summary.chunk_indexes)
    return {"root": root, "folder": folder, "mcap": mcap, "clouds": clouds, "chunks": chunks}


def _xyz(frames) -> dict[int, np.ndarray]:
    return {f.stamp_ns: f.points[:, :4] for f in frames}


def _originals(clouds) -> dict[int, np.ndarray]:
    return {_stamp(i): np.stack([a[n] for n in DTYPE.names], axis=1) for i, a in enumerate(clouds)}


def test_an_mcap_cut_anywhere_gives_every_cloud_whose_chunk_is_whole(drive):
    data = drive["mcap"].read_bytes()
    originals = _originals(drive["clouds"])
    for cut in (len(data) // 5, len(data) // 2, len(data) * 4 // 5, len(data) - 10):
        path = drive["root"] / f"cut_{cut}.mcap"
        path.write_bytes(data[:cut])
        expected = sum(holds for _, end, holds in drive["chunks"] if end <= cut)
        health = check_bag(path)
        assert not health.ok and health.readable == expected, health.describe()
        assert f"cut short at byte {cut}" in health.describe()
        with Bag(path, salvage=True) as bag:
            got = _xyz(bag.frames())
        assert sorted(got) == sorted(originals)[:expected]  # the first clouds, in order, none invented
        for stamp, pts in got.items():
            np.testing.assert_array_equal(pts, originals[stamp])
        with pytest.raises(BagReadError, match=str(path)):  # the ordinary reader refuses it and says where
            list(iter_frames([path]))


def test_a_chunk_that_fails_its_crc_costs_only_its_own_message(drive):
    data = bytearray(drive["mcap"].read_bytes())
    cloud_chunks = [(start, end) for start, end, holds in drive["chunks"] if holds]
    start, end = cloud_chunks[3]
    data[(start + end) // 2] ^= 0xFF
    path = drive["root"] / "bad_crc.mcap"
    path.write_bytes(bytes(data))
    health = check_bag(path)
    assert health.declared == FRAMES and health.readable == FRAMES - 1
    assert f"chunk record at byte {start} is damaged" in health.describe() and "CRC" in health.describe()
    originals = _originals(drive["clouds"])
    with Bag(path, salvage=True) as bag:
        got = _xyz(bag.frames())
    assert sorted(got) == [s for k, s in enumerate(sorted(originals)) if k != 3]  # later chunks are still read
    for stamp, pts in got.items():
        np.testing.assert_array_equal(pts, originals[stamp])


def _sqlite_oracle(whole: Path, cut: Path) -> list[int]:
    """Stamps of the cloud rows SQLite can still read from ``cut``: each row of the whole file, asked for by id in
    a zero-padded copy of the cut one (ids and topics from the whole file)."""
    import sqlite3

    con = sqlite3.connect(whole)
    tid = con.execute("SELECT id FROM topics WHERE name = ?", (TOPIC,)).fetchone()[0]
    rows = con.execute("SELECT id, timestamp FROM messages WHERE topic_id = ? ORDER BY timestamp", (tid,)).fetchall()
    con.close()
    padded = cut.with_suffix(".padded")
    padded.write_bytes(cut.read_bytes().ljust(whole.stat().st_size, b"\0"))
    con = sqlite3.connect(f"file:{padded}?mode=ro", uri=True)
    ok = []
    for i, stamp in rows:
        try:
            if con.execute("SELECT data FROM messages WHERE id = ?", (i,)).fetchone() is not None:
                ok.append(stamp)
        except sqlite3.DatabaseError:
            pass
    con.close()
    return ok


def test_a_cut_sqlite_bag_gives_the_rows_on_whole_pages(drive, tmp_path):
    folder = _write(tmp_path / "db", "sqlite3", clouds=drive["clouds"])
    db = folder / "db.db3"
    data = db.read_bytes()
    originals = _originals(drive["clouds"])
    counts = []
    for frac in (0.6, 0.9):
        path = tmp_path / f"cut_{frac}.db3"
        path.write_bytes(data[:int(len(data) * frac)])
        health = check_bag(path)
        assert not health.ok and f"cut short at byte {int(len(data) * frac)} of {len(data)}" in health.describe()
        with Bag(path, salvage=True) as bag:
            got = _xyz(bag.frames())
        assert sorted(got) == _sqlite_oracle(db, path) and len(got) == health.readable
        for stamp, pts in got.items():
            np.testing.assert_array_equal(pts, originals[stamp])
        counts.append(len(got))
    assert 0 < counts[0] <= counts[1] < FRAMES, counts
    # a bad sector: one table leaf page in the middle zeroed; the rows after it are read too
    page = int.from_bytes(data[16:18], "big")
    leaves = [k for k in range(1, len(data) // page) if data[k * page] == 0x0D]
    k = leaves[len(leaves) // 2]
    path = tmp_path / "bad_sector.db3"
    path.write_bytes(data[:k * page] + bytes(page) + data[(k + 1) * page:])
    with Bag(path, salvage=True) as bag:
        got = _xyz(bag.frames())
    expected = _sqlite_oracle(db, path)
    assert sorted(got) == expected and 0 < len(expected) < FRAMES and expected[-1] == _stamp(FRAMES - 1), expected
    health = check_bag(path)
    assert health.readable == len(expected) and "messages table is damaged" in health.describe()
    assert not list(Path(__import__("tempfile").gettempdir()).glob("occmae-salvage-*"))  # the padded copies are gone


def test_wrong_garbled_or_missing_metadata(drive, tmp_path):
    import shutil

    originals = _originals(drive["clouds"])
    # missing: the folder is no bag any more, its storage file is
    gone = tmp_path / "no_metadata"
    shutil.copytree(drive["folder"], gone)
    (gone / "metadata.yaml").unlink()
    assert expand_sources([gone]) == [gone / "drive.mcap"]
    assert _xyz(iter_frames([gone])).keys() == originals.keys()
    # garbled: every message is still in the storage file, so it is a note, not damage
    garbled = tmp_path / "garbled"
    shutil.copytree(drive["folder"], garbled)
    (garbled / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    health = check_bag(garbled)
    assert health.ok and health.readable == FRAMES and "not valid YAML" in health.describe()
    # wrong: it declares more than the storage holds; the ordinary reader stops at the end, salvage does not
    wrong = tmp_path / "wrong"
    shutil.copytree(drive["folder"], wrong)
    meta = yaml.safe_load((wrong / "metadata.yaml").read_text())
    for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if t["topic_metadata"]["name"] == TOPIC:
            t["message_count"] = FRAMES + 3
    (wrong / "metadata.yaml").write_text(yaml.safe_dump(meta))
    health = check_bag(wrong)
    assert not health.ok and health.declared == FRAMES + 3 and health.readable == FRAMES
    assert f"declares {FRAMES + 3} {TOPIC} messages and holds {FRAMES}" in health.describe()
    with pytest.raises(BagReadError, match="ended early"):
        list(iter_frames([wrong]))
    assert _xyz(iter_frames([wrong], salvage={str(wrong)})).keys() == originals.keys()
    # a split bag that lost a file
    split = tmp_path / "split"
    shutil.copytree(drive["folder"], split)
    meta = yaml.safe_load((split / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"]["relative_file_paths"].append("drive_1.mcap")
    (split / "metadata.yaml").write_text(yaml.safe_dump(meta))
    assert "metadata.yaml lists drive_1.mcap, which is missing" in check_bag(split).describe()


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("compression", ["file", "message"])
def test_a_compressed_bag_reads_without_its_metadata(drive, tmp_path, storage, compression):
    folder = _write(tmp_path / "z", storage, compression, clouds=drive["clouds"])
    originals = _originals(drive["clouds"])
    assert _xyz(iter_frames([folder])).keys() == originals.keys()  # with metadata.yaml: rosbags decompresses
    (folder / "metadata.yaml").unlink()
    got = _xyz(iter_frames([folder]))
    assert got.keys() == originals.keys()
    for stamp, pts in got.items():
        np.testing.assert_array_equal(pts, originals[stamp])
    [storage_file] = expand_sources([folder])
    assert storage_file.name.endswith(".zstd") == (compression == "file")


def _occmae(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "occmae_core.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=600)


def test_info_names_each_damaged_file_and_what_is_readable(drive, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = drive["mcap"].read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    readable = check_bag(cut).readable
    empty_mcap, empty_db = tmp_path / "empty.mcap", tmp_path / "empty.db3"
    empty_mcap.write_bytes(b"")
    empty_db.write_bytes(b"")
    res = _occmae("info", str(cut), str(empty_mcap), str(empty_db), "--json")
    assert res.returncode == 1
    sources = {s["path"]: s for s in json.loads(res.stdout)["sources"]}
    assert sources[str(cut)]["readable_messages"] == readable > 0
    assert any("cut short" in p for p in sources[str(cut)]["problems"])
    cloud = next(t for t in sources[str(cut)]["topics"] if t["topic"] == TOPIC)
    assert cloud["count"] == readable
    for empty in (empty_mcap, empty_db):
        assert sources[str(empty)]["problems"] == ["empty file (0 bytes)"] and sources[str(empty)]["readable_messages"] == 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 3 and all(str(p) in line for p, line in zip((cut, empty_mcap, empty_db), lines))
    assert f"{readable} PointCloud2 messages readable" in lines[0]


@pytest.mark.long
def test_runs_stop_before_any_work_on_damage_and_skip_bad_uses_what_is_readable(drive, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = drive["mcap"].read_bytes()
    cut.write_bytes(data[:len(data) * 2 // 3])
    readable = check_bag(cut).readable
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    sources = [str(drive["folder"]), str(cut), str(empty)]
    out = tmp_path / "run"
    res = _occmae("pretrain", *sources, "--out", str(out), "--epochs", "1", "--batch-size", "4", "--preset", "realtime")
    assert res.returncode == 2
    assert str(cut) in res.stderr and str(empty) in res.stderr and "--skip-bad" in res.stderr
    assert f"{readable} {TOPIC} messages are readable" in res.stderr
    assert not out.exists()  # nothing was trained or written
    res = _occmae("pretrain", *sources, "--out", str(out), "--epochs", "1", "--batch-size", "4", "--preset", "realtime",
                  "--skip-bad")
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"{empty}: empty file (0 bytes)" in res.stdout and "skipped: nothing readable" in res.stdout
    assert f"using its {readable} readable frames" in res.stdout
    import torch

    ckpt = torch.load(out / "final.pth", weights_only=True)
    assert ckpt["sources"] == [str(drive["folder"]), str(cut)]
    assert torch.load(out / "last.pth", weights_only=True)["frames_per_epoch"] == FRAMES + readable

    checkpoint = str(out / "final.pth")
    res = _occmae("eval", checkpoint, str(cut))
    assert res.returncode == 2 and str(cut) in res.stderr
    report = tmp_path / "eval.json"
    res = _occmae("eval", checkpoint, str(cut), str(empty), "--skip-bad", "--json", str(report))
    assert res.returncode == 0, res.stderr[-2000:]
    result = json.loads(report.read_text())
    assert result["frames"] == readable and len(result["damaged"]) == 2


def test_usable_sources_keeps_whole_bags_and_order(drive, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = drive["mcap"].read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    paths = [drive["folder"], cut, drive["mcap"]]
    with pytest.raises(SourceError, match="1 damaged source"):
        usable_sources(paths, None, skip_bad=False)
    usable = usable_sources(paths, None, skip_bad=True)
    assert usable.paths == paths and usable.salvage == frozenset({str(cut)}) and not usable.skipped
