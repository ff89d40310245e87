"""``occmae info`` and ``occmae simulate`` as users run them: real processes, real files."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

OCCMAE = [str(Path(sys.executable).with_name("occmae"))]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(OCCMAE + list(args), capture_output=True, text=True, timeout=300)


def test_info_json_on_real_bags(realdata):
    res = run("info", "--json", str(realdata / "bags_ros2/kitti_sequence_velodyne_mcap"),
              str(realdata / "bags_ros1_mcap/ouster_os1_64.mcap"), str(realdata / "kitti_object"))
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    velo, ouster, kitti = out["sources"]
    (t,) = velo["topics"]
    assert (t["topic"], t["type"], t["count"], t["point_step"]) == ("/velodyne_points", "sensor_msgs/msg/PointCloud2", 6, 22)
    assert [(f["name"], f["offset"], f["datatype"], f["count"]) for f in t["fields"]] == [
        ("x", 0, "float32", 1), ("y", 4, "float32", 1), ("z", 8, "float32", 1), ("intensity", 12, "float32", 1),
        ("ring", 16, "uint16", 1), ("time", 18, "float32", 1)]
    assert t["rate_hz"] == pytest.approx(10.0)
    assert t["points_min"] <= t["points_median"] <= t["points_max"] and t["points_min"] > 100_000
    assert 0 <= t["intensity_min"] and t["intensity_max"] <= 1.0  # KITTI scale
    cloud = next(x for x in ouster["topics"] if x["topic"] == "/os1_cloud_node/points")
    assert cloud["organized"] is True and cloud["point_step"] == 48 and cloud["count"] == 2
    assert (cloud["height"], cloud["width"]) == (64, 2048)
    assert sum(x["count"] for x in ouster["topics"]) == 273
    assert kitti["topics"][0]["count"] == 6


def test_info_text_and_topic_choice(realdata):
    bag = str(realdata / "bags_ros1/sick_lms1xx_rms1xxx.bag")
    res = run("info", bag, "--topic", "/cloud")
    assert res.returncode == 0, res.stderr
    assert "/cloud" in res.stdout and "points/frame" in res.stdout
    res = run("info", bag, "--topic", "/nope")
    assert res.returncode == 2 and "no topic /nope" in res.stderr



def test_info_lists_every_pointcloud2_topic_of_a_bag_with_several(realdata):
    """info is where a user finds the topic to choose: on a bag with three PointCloud2 topics it reports each
    one's layout and statistics (the counts and point steps of the SICK bag's three cloud topics); a command that
    reads frames still needs --topic there."""
    bag = str(realdata / "bags_ros1/sick_lms1xx_rms1xxx.bag")
    res = run("info", "--json", bag)
    assert res.returncode == 0, res.stderr
    clouds = {t["topic"]: t for t in json.loads(res.stdout)["sources"][0]["topics"]
              if t["type"] == "sensor_msgs/msg/PointCloud2"}
    assert {k: (v["count"], v["point_step"]) for k, v in clouds.items()} == {
        "/cloud": (89, 16), "/cloud_radar_track": (108, 32), "/cloud_radar_rawtarget": (139, 20)}
    assert all(v["points_min"] > 0 and v["fields"] for v in clouds.values())
    res = run("info", bag)
    assert res.returncode == 0 and res.stdout.count("points/frame") == 3, res.stderr
    ckpt = str(Path(__file__).resolve().parents[1] / "occmae_ros" / "checkpoints" / "realtime_sim.pth")
    res = run("eval", "--online", ckpt, bag)
    assert res.returncode == 2 and "3 PointCloud2 topics; choose one with --topic" in res.stderr, res.stderr

def test_damaged_files_exit_nonzero_with_one_line(tmp_path):
    sample = Path(__file__).resolve().parents[1] / "bags/sample_vlp16/sample_vlp16.mcap"
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(sample.read_bytes()[:200_000])
    junk = tmp_path / "junk.db3"
    junk.write_bytes(b"\x00" * 1000)
    for path in (bad, junk, tmp_path / "missing.bag"):
        res = run("info", str(path))
        assert res.returncode != 0
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0], res.stderr


def test_simulate_then_info(tmp_path):
    out = tmp_path / "drive"
    res = run("simulate", "--sensor", "hdl32", "--frames", "3", "--seed", "4", "--out", str(out))
    assert res.returncode == 0, res.stderr
    info = json.loads(run("info", "--json", str(out)).stdout)
    topics = {t["topic"]: t for t in info["sources"][0]["topics"]}
    assert topics["/velodyne_points"]["count"] == 3 and topics["/tf"]["count"] == 3
    assert topics["/tf_static"]["count"] == 1
    assert [f["name"] for f in topics["/velodyne_points"]["fields"]][-1] == "label"
    assert 1 < topics["/velodyne_points"]["intensity_max"] <= 255  # Velodyne scale
    res = run("simulate", "--frames", "1", "--out", str(out))
    assert res.returncode == 2 and "already exists" in res.stderr


def test_sample_bag_matches_its_documented_command(tmp_path):
    """bags/README.md gives the command; running it again gives the same bytes."""
    root = Path(__file__).resolve().parents[1]
    readme = (root / "bags/README.md").read_text()
    assert "occmae simulate --sensor vlp16 --frames 12 --seed 7 --out bags/sample_vlp16" in readme
    out = tmp_path / "sample_vlp16"
    assert run("simulate", "--sensor", "vlp16", "--frames", "12", "--seed", "7", "--out", str(out)).returncode == 0
    assert (out / "sample_vlp16.mcap").read_bytes() == (root / "bags/sample_vlp16/sample_vlp16.mcap").read_bytes()


def test_every_argument_of_every_subcommand_has_help():
    """Each positional and option of each subcommand explains itself (help text of some length)."""
    import argparse

    from occmae_core.cli import build_parser

    parser = build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(subs.choices) >= {"info", "simulate", "pretrain", "eval", "export", "segment"}
    pending = list(subs.choices.items())
    while pending:
        name, sub = pending.pop()
        assert sub.description, name
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help and len(action.help) >= 12, (name, action.dest, action.help)
            if isinstance(action, argparse._SubParsersAction):  # occmae segment train / eval
                pending.extend((f"{name} {k}", v) for k, v in action.choices.items())
    text = subs.choices["eval"].format_help()
    assert "default: the checkpoint's calibrated" in text and "(default: 0)" in text
