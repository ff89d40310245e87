"""What keeps the nodes at the sensor's pace when the cores are busy and the driver sends in fragments: the
occupancy node lowers its model's threads only, local_map_node pairs each answer with its cloud whatever the order
they come in, takes the driver's clouds with the driver's reliability and /tf best effort; and the benchmark that
measures it accounts for every cloud (real rclpy processes, real KITTI scans)."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import QoSProfile, QoSReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from occmae_ros import messages  # noqa: E402
from occmae_ros.live_run import stop_process  # noqa: E402
from tests.ros_helpers import wait  # noqa: E402
from tests.test_local_map_node import START_NS, Client, lidar_cloud, occupancy_cloud  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BIN = os.path.dirname(sys.executable)
REALDATA = Path(os.environ.get("OCCMAE_REALDATA", str(ROOT.parent / "shared" / "realdata")))
RELIABLE = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)


@pytest.mark.parametrize("policy", ["idle", "nice"])
def test_only_the_compute_threads_are_lowered(policy):
    """The main thread and torch's OpenMP workers go under SCHED_IDLE (or gain the niceness); every other thread
    keeps its policy and niceness: one named like the middleware's (dds.*), one of the process's own name (as
    rclpy's signal thread is: a name cannot tell it from an OpenMP worker) and the one torch starts at import."""
    script = textwrap.dedent(f"""
        import json, os, threading, torch
        from occmae_core.compute_threads import lower_compute_threads
        from occmae_ros.occupancy_node import name_this_thread
        torch.set_num_threads(2)
        tasks = lambda: {{int(t) for t in os.listdir("/proc/self/task")}}
        before = tasks()
        torch.ones(512, 512) @ torch.ones(512, 512)  # starts the OpenMP workers
        omp = sorted(tasks() - before)
        go = threading.Event()
        def named(name):
            name_this_thread(name)
            go.wait()
        dds = threading.Thread(target=named, args=("dds.rcv.7400",)); dds.start()
        same = threading.Thread(target=go.wait); same.start()
        import time; time.sleep(0.2)
        existing = sorted(tasks())
        changed = lower_compute_threads({policy!r}, 7, 2)
        tids = [int(t) for t in os.listdir("/proc/self/task")]
        names = {{t: open(f"/proc/self/task/{{t}}/comm").read().strip() for t in tids}}
        nice = {{t: os.getpriority(os.PRIO_PROCESS, t) for t in tids}}
        sched = {{t: os.sched_getscheduler(t) for t in tids}}
        print(json.dumps({{"main": os.getpid(), "omp": omp, "dds": dds.native_id, "same": same.native_id,
                          "changed": changed, "existing": existing, "names": names, "nice": nice, "sched": sched,
                          "before": os.getpriority(os.PRIO_PROCESS, same.native_id),
                          "idle": os.SCHED_IDLE, "other": os.SCHED_OTHER}}))
        go.set()
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    nice = {int(k): v for k, v in r["nice"].items()}
    sched = {int(k): v for k, v in r["sched"].items()}
    names = {int(k): v for k, v in r["names"].items()}
    base = r["before"]  # an untouched thread's: what every thread started with
    assert len(r["omp"]) == 1, "torch on 2 threads started no OpenMP worker, or more than one"
    lowered = r["changed"]
    assert lowered[:2] == [r["main"], *r["omp"]], r  # the caller first, then torch's worker
    # spconv's copy of libgomp starts its own worker for the caller, lowered from its start
    assert not set(lowered[2:]) & set(r["existing"]), r
    others = [t for t in nice if t not in lowered]
    assert r["dds"] in others and r["same"] in others and len(others) >= 3  # torch's own thread besides
    assert names[r["same"]] == names[r["main"]]
    for t in others:
        assert nice[t] == base and sched[t] == r["other"], (t, nice, sched)
    if policy == "idle":
        assert all(sched[t] == r["idle"] and nice[t] == base for t in lowered), (nice, sched)
    else:
        assert all(sched[t] == r["other"] and nice[t] == base + 7 for t in lowered), (nice, sched)


def test_an_unknown_compute_policy_is_named():
    from occmae_core.compute_threads import lower_compute_threads

    with pytest.raises(ValueError, match="compute_policy 'fifo'.*idle, nice, normal"):
        lower_compute_threads("fifo", 10, 2)
    assert lower_compute_threads("normal", 10, 2) == []


def test_the_openmp_team_is_the_one_torch_runs_on():
    """The team :func:`openmp_team` reports is where torch's own parallel work runs: the worker's CPU time grows
    by a multiplication on 2 threads, not by one on 1 thread."""
    script = textwrap.dedent("""
        import json, os, torch
        from occmae_core.compute_threads import openmp_team
        torch.set_num_threads(2)
        team = openmp_team(2)
        tick = os.sysconf("SC_CLK_TCK")
        def cpu(t):  # utime + stime of thread t, seconds
            fields = open(f"/proc/self/task/{t}/stat").read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / tick
        a = torch.rand(1500, 1500)
        def spent(threads):
            torch.set_num_threads(threads)
            t0 = cpu(team[1])
            for _ in range(15):
                a @ a
            return cpu(team[1]) - t0
        print(json.dumps({"team": team, "main": os.getpid(), "one": spent(1), "two": spent(2)}))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["team"][0] == r["main"] and len(r["team"]) == 2, r
    assert r["one"] < 0.05 and r["two"] > 0.2, r


@pytest.fixture(scope="module")
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


def odometry(stamp_ns: int) -> Odometry:
    msg = Odometry(header=messages.header_of(stamp_ns, "odom"), child_frame_id="lidar")
    msg.pose.pose.position.x = 2.0
    msg.pose.pose.orientation.w = 1.0
    return msg


def map_node(timeout_s: float) -> subprocess.Popen:
    return subprocess.Popen([os.path.join(BIN, "local_map_node"), "--ros-args", "-r", "odometry:=/odometry",
                             "-p", "pose_source:=odometry", "-p", f"transform_timeout:={timeout_s}",
                             "-p", "publish_rate:=10.0"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_answers_waiting_in_line_keep_their_clouds(ros):
    """The map fuses in order (two map nodes given the same answers build the same map). An answer whose cloud
    never comes (S0) holds the answers behind it until it gives up: their clouds must stay held meanwhile, beyond
    the hold of five, so that all seven are fused then; and an answer waiting for its pose keeps its cloud while
    newer clouds come."""
    proc = map_node(timeout_s=3.0)
    client = Client()
    pub_odom = client.node.create_publisher(Odometry, "/odometry", RELIABLE)
    try:
        assert wait(lambda: client.diag_values() and client.pub_points.get_subscription_count() >= 1
                    and client.pub_occ.get_subscription_count() >= 1, 60), stop_process(proc)[-3000:]
        point = np.array([[6.0, -1.5, 0.2]])
        step = 100_000_000
        pub_odom.publish(odometry(START_NS - 10 * step))
        pub_odom.publish(odometry(START_NS + 20 * step))
        # a first pair, so that the first fusion's one-off costs (the native kernels' first load) lie behind
        client.pub_points.publish(lidar_cloud(START_NS - 5 * step, point))
        client.pub_occ.publish(occupancy_cloud(START_NS - 5 * step, point, np.array([True])))
        assert wait(lambda: client.diag_values().get("fused") == "1", 30), str(client.diag_values())
        # S0: an answer without its cloud; then S1..S7, each cloud and its answer
        client.pub_occ.publish(occupancy_cloud(START_NS, point, np.array([True])))
        assert wait(lambda: client.diag_values().get("waiting") == "1", 2.5), str(client.diag_values())
        for k in range(1, 8):  # at a sensor's pace (the map takes the newest answer only); all before S0 gives up
            client.pub_points.publish(lidar_cloud(START_NS + k * step, point))
            client.pub_occ.publish(occupancy_cloud(START_NS + k * step, point, np.array([True])))
            time.sleep(0.2)
        assert client.diag_values().get("fused") == "1", str(client.diag_values())  # all seven wait behind S0
        assert wait(lambda: client.diag_values().get("dropped_without_returns") == "1", 10), \
            str(client.diag_values())
        assert wait(lambda: client.diag_values().get("fused") == "8", 5), str(client.diag_values())

        # S30: its cloud and answer come before any pose covers it; six newer clouds come meanwhile
        late = START_NS + 30 * step
        client.pub_points.publish(lidar_cloud(late, point))
        client.pub_occ.publish(occupancy_cloud(late, point, np.array([True])))
        for k in range(31, 37):
            client.pub_points.publish(lidar_cloud(START_NS + k * step, point))
            time.sleep(0.05)
        pub_odom.publish(odometry(START_NS + 40 * step))  # now S30 has a pose: its cloud must still be there
        assert wait(lambda: client.diag_values().get("fused") == "9", 10), str(client.diag_values())
        assert client.diag_values()["dropped_without_returns"] == "1"
    finally:
        client.close()
        out = stop_process(proc)
    assert "Traceback" not in out, out[-3000:]


def test_the_map_takes_clouds_with_the_drivers_reliability_and_tf_from_any_broadcaster(ros):
    """A RELIABLE driver's clouds are taken RELIABLE (a best-effort reader loses every multi-MB cloud with one
    lost fragment), a BEST_EFFORT driver's best effort; /tf is taken best effort, so a best-effort broadcaster
    places clouds too."""
    from rclpy.qos import qos_profile_sensor_data
    from tf2_msgs.msg import TFMessage

    from tests.test_tf import transform, yaw_matrix

    node = rclpy.create_node(f"under_load_{os.getpid()}")
    reliable = node.create_publisher(PointCloud2, "/points_reliable", RELIABLE)
    best_effort = node.create_publisher(PointCloud2, "/points_best_effort", qos_profile_sensor_data)
    tf = node.create_publisher(TFMessage, "/tf", qos_profile_sensor_data)
    procs = [subprocess.Popen([os.path.join(BIN, "local_map_node"), "--ros-args", "-r", f"points:={topic}",
                               "-r", f"__node:=map_{k}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for k, topic in enumerate(("/points_reliable", "/points_best_effort"))]
    try:
        def reader(topic: str):
            infos = [i for i in node.get_subscriptions_info_by_topic(topic) if i.node_name.startswith("map_")]
            return infos[0].qos_profile.reliability if infos else None

        assert wait(lambda: reader("/points_reliable") and reader("/points_best_effort"), 60), \
            [stop_process(p)[-2000:] for p in procs]
        assert reader("/points_reliable") == QoSReliabilityPolicy.RELIABLE
        assert reader("/points_best_effort") == QoSReliabilityPolicy.BEST_EFFORT
        tf_readers = [i for i in node.get_subscriptions_info_by_topic("/tf") if i.node_name.startswith("map_")]
        assert tf_readers and all(i.qos_profile.reliability == QoSReliabilityPolicy.BEST_EFFORT for i in tf_readers)
        # the best-effort broadcaster's transform places a cloud: the map node fuses it
        client = Client()
        try:
            assert wait(lambda: tf.get_subscription_count() >= 2 and client.pub_occ.get_subscription_count() >= 2, 30)
            for k in range(3):
                tf.publish(TFMessage(transforms=[transform("odom", "lidar", START_NS + k * 50_000_000,
                                                           yaw_matrix(0.0, [1.0, 0.0, 0.0]))]))
            point = np.array([[5.0, 1.0, 0.0]])
            cloud = lidar_cloud(START_NS + 50_000_000, point)
            assert wait(lambda: reliable.get_subscription_count() >= 1, 30)
            reliable.publish(cloud)
            client.pub_occ.publish(occupancy_cloud(START_NS + 50_000_000, point, np.array([True])))

            def fused(name: str) -> str | None:
                for msg in reversed(client.diag):
                    for st in msg.status:
                        if st.name == "occmae: local_map_node" and st.hardware_id.endswith(name):
                            return {kv.key: kv.value for kv in st.values}.get("fused")
                return None

            assert wait(lambda: fused("map_0") == "1", 15), client.diag_values()
        finally:
            client.close()
    finally:
        node.destroy_node()
        outs = [stop_process(p) for p in procs]
    assert all("Traceback" not in o for o in outs), outs


@pytest.mark.skipif(not (REALDATA / "kitti_sequence").is_dir(),
                    reason=f"real KITTI scans not found under {REALDATA} (set OCCMAE_REALDATA)")
def test_the_long_run_benchmark_accounts_for_every_cloud(tmp_path):
    """bench_pace.py --minutes on its heaviest setup (the map and a consumer beside the node, the driver on Fast
    DDS's defaults): every cloud sent is answered, dropped or lost; the picture is written; the table names the
    processor and the transports."""
    png, out_json = tmp_path / "hour.png", tmp_path / "runs.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_pace.py"), "--minutes", "0.25", "--drivers",
                          "defaults", "--setups", "all", "--png", str(png), "--json", str(out_json)],
                         capture_output=True, text=True, timeout=400, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    r = json.loads(out_json.read_text())[0]
    assert r["sent"] >= 125 and r["unaccounted"] == 0, r
    assert r["answered"] + r["dropped"] + r["lost_in_transport"] + r["rejected"] == r["sent"]
    # how many are answered depends on what else the machine runs (the benchmark's figures, not this test's)
    assert r["answered"] > 0 and r["consumer"]["features"] > 0 and r["consumer"]["bev_features"] > 0, r
    assert r["fused"] > 0
    assert np.isfinite(r["input_age_p50"]) and r["input_age_p50"] < r["p50"]  # part of the end-to-end time
    assert png.stat().st_size > 10_000
    assert "processor:" in run.stdout and "Fast DDS's defaults" in run.stdout and "accounted: sent" in run.stdout


@pytest.mark.skipif(not (REALDATA / "kitti_sequence").is_dir(),
                    reason=f"real KITTI scans not found under {REALDATA} (set OCCMAE_REALDATA)")
def test_a_best_effort_reader_counts_each_cloud_lost_on_the_wire_once(tmp_path):
    """The node BEST_EFFORT (input_qos sensor_data) behind a driver on Fast DDS's defaults, whose 512 KB segment
    loses a fragment of most 6.6 MB clouds: such a cloud is lost, and where a later one arrives both the
    middleware's event and the gap in the sequence numbers see it. No cloud is counted twice (answered + dropped +
    lost + rejected <= sent); only the clouds lost after the last one that arrived go unseen, which no reader can
    see (nothing comes after them to show the gap). Counting both sources summed read 5,409 lost of 3,001 sent."""
    out_json = tmp_path / "runs.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_pace.py"), "--seconds", "8", "--drivers",
                          "defaults", "--setups", "alone", "--node-param", "input_qos:=sensor_data",
                          "--json", str(out_json)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    r = json.loads(out_json.read_text())[0]
    assert r["lost_in_transport"] > 0, f"no cloud lost on the wire, so nothing was tested: {r}"
    assert 0 <= r["unaccounted"] <= 3, r


def test_rss_growth_reads_a_trend_not_the_swing_between_two_samples():
    """The long run's memory figure: a series that swings by 60 MiB between 5 s samples without a trend reads near
    0 % (its last sample happens to sit 14 % above its first after 5 minutes); a slow leak of 30 MiB an hour reads
    as growth and as a trend of +30 MiB an hour."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_pace import rss_growth

    t = np.arange(0, 3605, 5.0)
    swing = 420 + 30 * np.where(np.arange(len(t)) % 3 == 1, -1.0, 1.0)  # 390 or 450 MiB
    swing[t == 300] = 395.0
    series = np.stack([t, swing, np.full_like(t, 400.0)], 1)
    assert series[-1, 1] / series[t == 300, 1][0] - 1 > 0.1  # two samples would read +14 %
    flat = rss_growth(series)
    assert abs(flat["growth"]) < 1 and abs(flat["trend_mib_per_h"]) < 5 and (flat["low"], flat["high"]) == (390, 450)
    assert flat["start_s"] == 300 and flat["window_s"] == 300
    leak = series.copy()
    leak[:, 1] = 420 + 30 * t / 3600
    g = rss_growth(leak)
    assert 5 < g["growth"] < 7 and g["trend_mib_per_h"] == pytest.approx(30, abs=0.5)
    assert rss_growth(leak, column=2)["growth"] == 0  # the map's column
    short = rss_growth(series[t <= 120])  # a 2-minute run: a quarter of it as the start and as each window
    assert short["start_s"] == 30 and short["window_s"] == pytest.approx(22.5)


def test_model_ranges_reads_the_share_of_the_run_at_each_range_from_the_diagnostics():
    """keep_pace's figure: one diagnostics sample a second; only the samples within the run count, and every
    change of range is a step (seconds after the start)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_pace import model_ranges, range_summary

    start = 1_000.0
    samples = [(start - 2 + k, r) for k, r in enumerate(["15", "15"] + ["15"] * 3 + ["30"] * 6 + ["25"] + ["inf"] * 2)]
    samples.append((start + 20, "40"))  # after the run's end
    got = model_ranges(samples, start, start + 12)
    assert got["steps"] == [(0.0, 15.0), (3.0, 30.0), (9.0, 25.0), (10.0, math.inf)]
    assert got["changes"] == 3 and list(got["share"]) == ["inf", "30.0", "25.0", "15.0"]
    assert got["share"]["30.0"] == pytest.approx(6 / 12) and got["share"]["15.0"] == pytest.approx(3 / 12)
    assert range_summary(got) == "full 17 %, 30 m 50 %, 25 m 8 %, 15 m 25 % (3 changes)"
    assert range_summary(model_ranges([(start, "inf")], start, start + 1)) == "-"  # keep_pace off


def test_the_input_floor_reads_each_window_of_ten_seconds_by_the_clouds_stamps():
    """bench_input_floor.py's figures: a cloud stamped at 10.0 s that arrived 600 ms late belongs to the second
    window, not the first; a window is within the goal when its p99 is; the clouds later than 150 ms are
    counted."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_input_floor import summary, windows

    start = 1_700_000_000_000_000_000
    stamps = start + np.arange(250) * 100_000_000  # 25 s at 10 Hz
    ages_ms = np.full(250, 30.0)
    ages_ms[100] = 600.0  # stamped at 10.0 s
    ages_ms[101] = 200.0
    received = [(int(s), int(s + a * 1e6)) for s, a in zip(stamps, ages_ms)]
    w = windows((stamps - start) / 1e9, ages_ms)
    assert [(t, n) for t, n, _ in w] == [(0.0, 100), (10.0, 100), (20.0, 50)]
    assert w[0][2] == pytest.approx(30.0) and w[1][2] > 150 and w[2][2] == pytest.approx(30.0)
    s = summary(received, sent=260)
    assert (s["sent"], s["received"], s["windows"], s["windows_within_goal"], s["late"]) == (260, 250, 3, 2, 2)
    assert s["age_max"] == pytest.approx(600.0, abs=1e-3) and s["age_p50"] == pytest.approx(30.0, abs=1e-3)
    assert windows(np.array([0.0, 21.0]), np.array([10.0, 10.0]))[1][2] == math.inf  # nothing came in 10-20 s


@pytest.mark.skipif(not (REALDATA / "kitti_sequence").is_dir(),
                    reason=f"real KITTI scans not found under {REALDATA} (set OCCMAE_REALDATA)")
def test_the_input_floor_reader_takes_the_drivers_reliability(tmp_path):
    """bench_input_floor.py, the driver on Fast DDS's defaults (most 6.6 MB clouds lose a fragment in its 512 KB
    segment): the reader on the node's default input_qos takes the driver's RELIABLE, so every cloud sent arrives,
    repaired; the table names the processor."""
    out_json = tmp_path / "floor.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_input_floor.py"), "--seconds", "3",
                          "--drivers", "defaults", "--readers", "best_available", "--json", str(out_json)],
                         capture_output=True, text=True, timeout=200, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    r = json.loads(out_json.read_text())[0]
    assert r["sent"] >= 25 and r["received"] == r["sent"], r
    assert 0 < r["age_p50"] <= r["age_p99"] <= r["age_max"]
    assert "processor:" in run.stdout and "received whole / sent" in run.stdout


def test_the_long_run_refuses_versus_instead_of_ignoring_it():
    """--minutes runs one run, so a --versus beside it would go unmeasured: the benchmark says so and exits 2."""
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_pace.py"), "--minutes", "1", "--versus",
                          "keep_pace:=true"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert run.returncode == 2 and "--versus" in run.stderr and "--node-param" in run.stderr, run.stderr
