"""``occupancy_node``: PointCloud2 in; predicted occupancy, a bird's-eye grid and backbone features out.

The subscription takes the serialized message (``raw=True``): the executor thread parses its header and layout
in place (no copy of the point data, no Python message built) and stores the newest cloud; a worker loop decodes
and processes it. Clouds that arrive while the worker is busy replace the waiting one and are counted as
dropped. (rclpy's own deserialization of a 5.8 MB cloud copies its data into a Python array on the executor
thread, competing with the model for the two cores: measured in ``benchmarks/bench_pipeline.py``.) The worker runs on the main thread and
the executor on a second one: spconv and torch run this model about 1.8 times slower from a secondary Python
thread on these CPUs (130 ms against 250 ms per 64-beam scan, measured), and the executor only waits. The model's
threads (the main thread and its OpenMP workers) run under Linux's SCHED_IDLE (``compute_policy``), below the executor
and the middleware's receive threads, which then take a core the moment a fragment of a cloud arrives. A cloud that cannot be decoded is
rejected with one warning that names the problem; the node goes on with the next one.
"""
from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from importlib import resources

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import OccupancyGrid
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import (QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy,
                       qos_profile_best_available, qos_profile_sensor_data, qos_profile_system_default)
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float32, Float32MultiArray
from visualization_msgs.msg import MarkerArray

from occmae_core.checkpoint import load_model
from occmae_core.compute_threads import COMPUTE_POLICIES, lower_compute_threads, restore_calling_thread
from occmae_core.online import OnlinePredictor
from occmae_core.pace import PaceKeeper
from occmae_core.pointcloud2 import PointCloudLayoutError, decode, structured_view
from occmae_core.sources import scale_intensity
from occmae_core.sources.wire import SerializedCloud, WireFormatError, parse_cdr_pointcloud2
from occmae_ros import messages
from occmae_ros.dds_profile import apply_or_exit
from occmae_ros.qos import when_published

INPUT_QOS = {
    "best_available": qos_profile_best_available,
    "sensor_data": qos_profile_sensor_data,
    "reliable": QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=2, reliability=QoSReliabilityPolicy.RELIABLE),
    "system_default": qos_profile_system_default,
}
#: Large outputs are published RELIABLE with a small depth: BEST_EFFORT drops multi-MB messages between processes.
OUTPUT_QOS = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=2, reliability=QoSReliabilityPolicy.RELIABLE,
                        durability=QoSDurabilityPolicy.VOLATILE)


#: Every parameter the node declares, in declaration order.
PARAMETER_NAMES = ("checkpoint", "device", "intensity_field", "intensity_scale", "min_range", "max_range", "model_range",
                   "keep_pace", "bev_z_min", "bev_z_max", "keep_input", "publish_occupancy", "publish_grid",
                   "publish_features", "publish_bev_features", "publish_markers", "max_markers", "input_qos",
                   "num_threads", "compute_policy", "compute_nice", "encoder", "threshold", "carve_beyond")


def default_checkpoint() -> str:
    """The bundled checkpoint (realtime preset, trained on simulator bags; docs/results.md)."""
    return str(resources.files("occmae_ros") / "checkpoints" / "realtime_sim.pth")


def _describe(text: str, lo: float | None = None, hi: float | None = None, integer: bool = False
              ) -> ParameterDescriptor:
    d = ParameterDescriptor(description=text)
    if lo is not None:
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return d


class OccupancyNode(Node):
    def __init__(self) -> None:
        super().__init__("occupancy_node")
        p = self.declare_parameter
        p("checkpoint", default_checkpoint(), _describe("occmae checkpoint (.pth); default: the bundled one"))
        p("device", "auto", _describe("auto, cpu or cuda"))
        p("intensity_field", "intensity", _describe("input field used as the intensity feature"))
        p("intensity_scale", 0.0, _describe("factor to 0..1 intensity; 0 = auto (1 or 1/255)", 0.0, 1.0))
        p("min_range", 0.0, _describe("points nearer than this (horizontal, m) are ignored", 0.0, 1000.0))
        p("max_range", 200.0, _describe("points farther than this (horizontal, m) are ignored", 0.0, 1000.0))
        p("model_range", math.inf, _describe("voxels farther than this (horizontal, m, the voxel's centre) skip the "
                                             "model: published as observed, not completed; inf: none skip it"))
        p("keep_pace", False, _describe("choose the model range (15 m up to model_range) at which the second "
                                        "slowest of ten clouds takes at most 80 % of the input period"))
        p("bev_z_min", -1.5, _describe("bottom of the height band of ~/occupancy_grid (sensor frame, m)", -20.0, 20.0))
        p("bev_z_max", 1.0, _describe("top of the height band of ~/occupancy_grid (sensor frame, m)", -20.0, 20.0))
        p("keep_input", True, _describe("publish the input's own voxels as occupied (probability 1)"))
        p("publish_occupancy", True, _describe("publish ~/occupancy"))
        p("publish_grid", True, _describe("publish ~/occupancy_grid"))
        p("publish_features", True, _describe("publish ~/features"))
        p("publish_bev_features", False, _describe("publish ~/bev_features"))
        p("publish_markers", False, _describe("publish ~/occupancy_markers"))
        p("max_markers", 20000, _describe("voxels in ~/occupancy_markers at most", 1, 1_000_000, integer=True))
        p("input_qos", "best_available", _describe("best_available, sensor_data, reliable or system_default"))
        p("num_threads", 2, _describe("torch CPU threads", 1, 256, integer=True))
        p("compute_policy", "idle", _describe("how the model's threads (not the middleware's) yield the cores: "
                                              "idle (Linux SCHED_IDLE: any other thread that wakes preempts "
                                              "them at once), nice (add compute_nice to their niceness) or "
                                              "normal"))
        p("compute_nice", 10, _describe("with compute_policy nice: added to the niceness of the model's threads",
                                        0, 19, integer=True))
        p("encoder", "auto", _describe("encoder implementation: auto, spconv, float32 or bfloat16 (auto: the "
                                       "fast CPU path, native kernels where they build, bfloat16 where the CPU "
                                       "has it; spconv on CUDA)"))

        torch.set_num_threads(int(self.get_parameter("num_threads").value))
        self.device = self._device(str(self.get_parameter("device").value))
        self.checkpoint = str(self.get_parameter("checkpoint").value)
        model, _ = load_model(self.checkpoint, self.device)
        # default: the threshold the checkpoint was calibrated with at the end of its pretraining
        p("threshold", float(model.config.train.node_threshold),
          _describe("occupancy probability published as occupied (default: the checkpoint's)", 0.0, 1.0))
        p("carve_beyond", float(model.config.train.node_carve_beyond),
          _describe("horizontal range (m) beyond which voxels the cloud's own rays crossed are never published; "
                    "inf: none (default: the checkpoint's)"))
        self.channels = model.config.features.channels
        self.intensity_auto = True
        self.predictor = OnlinePredictor(model, encoder=str(self.get_parameter("encoder").value))
        self._apply_params()
        self.add_on_set_parameters_callback(self._on_params)

        self.pub_occupancy = self.create_publisher(PointCloud2, "~/occupancy", OUTPUT_QOS)
        self.pub_grid = self.create_publisher(OccupancyGrid, "~/occupancy_grid", OUTPUT_QOS)
        self.pub_features = self.create_publisher(PointCloud2, "~/features", OUTPUT_QOS)
        self.pub_bev = self.create_publisher(Float32MultiArray, "~/bev_features", OUTPUT_QOS)
        self.pub_markers = self.create_publisher(MarkerArray, "~/occupancy_markers", OUTPUT_QOS)
        self.pub_time = self.create_publisher(Float32, "~/processing_time_ms", 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

        qos_name = str(self.get_parameter("input_qos").value)
        if qos_name not in INPUT_QOS:
            self.get_logger().warning(f"input_qos {qos_name!r} is not one of {sorted(INPUT_QOS)}; using best_available")
            qos_name = "best_available"
        self.qos_name = qos_name
        self.sub = None
        # before subscribing: the first clouds would otherwise pay for first-call allocations (2x slower)
        self.get_logger().info(f"warmed up in {self.predictor.warm_up():.0f} ms")
        self._subscribe()

        self._lock = threading.Lock()
        self._pending: SerializedCloud | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.received = self.processed = self.dropped = self.rejected = 0
        self._lost_reported = self._lost_in_gaps = 0  # the middleware's message_lost events; sequence gaps
        self._last_sequence: int | None = None
        self._times: deque[float] = deque(maxlen=100)
        self._ages: deque[float] = deque(maxlen=100)  # ms from a cloud's stamp to its callback here
        self._waits: deque[float] = deque(maxlen=100)  # ms a cloud waited for the worker
        self._pending_since = 0.0
        self._output_ms: deque[float] = deque(maxlen=100)  # ms to build and publish a cloud's outputs
        self._in_stamps: deque[float] = deque(maxlen=50)
        self._out_stamps: deque[float] = deque(maxlen=50)
        self._last_rejection = ""
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(f"occupancy_node ready: checkpoint {self.checkpoint} ({model.config.name} preset, "
                               f"features {', '.join(self.channels)}, {model.config.decoder.kind} decoder), device "
                               f"{self.device}, encoder {self.predictor.encoder_description()}, input QoS {qos_name}")

    # ------------------------------------------------------------------ parameters
    def _device(self, name: str) -> torch.device:
        if name == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if name == "cuda" and not torch.cuda.is_available():
            self.get_logger().warning("device cuda requested but CUDA is not available; using cpu")
            return torch.device("cpu")
        return torch.device(name)

    def _apply_params(self, overrides: dict | None = None) -> None:
        get = lambda n: (overrides or {}).get(n, self.get_parameter(n).value)
        m = self.predictor.model
        old = self.predictor
        self.predictor = OnlinePredictor(m, float(get("threshold")), float(get("min_range")), float(get("max_range")),
                                         float(get("bev_z_min")), float(get("bev_z_max")), bool(get("keep_input")),
                                         old.encoder_kind, old.fast_encoder, old.fast_decoder,
                                         float(get("carve_beyond")), float(get("model_range")))
        self.pace = PaceKeeper(float(get("model_range"))) if bool(get("keep_pace")) else None
        if self.pace is not None:
            self.predictor.model_range = self.pace.model_range
        self.intensity_field = str(get("intensity_field"))
        scale = float(get("intensity_scale"))
        self.intensity_scale = None if scale == 0.0 else scale
        self.publish = {k: bool(get(f"publish_{k}")) for k in ("occupancy", "grid", "features", "bev_features",
                                                               "markers")}
        self.max_markers = int(get("max_markers"))

    def _on_params(self, params) -> SetParametersResult:
        fixed = {"checkpoint", "device", "input_qos", "num_threads", "compute_policy", "compute_nice", "encoder"}
        changed = {q.name: q.value for q in params}
        if fixed & set(changed):
            return SetParametersResult(successful=False,
                                       reason=f"{', '.join(sorted(fixed & set(changed)))} apply at start-up only")
        with self._lock:
            self._apply_params(changed)
        return SetParametersResult(successful=True)

    def _on_incompatible_qos(self, event) -> None:
        self.get_logger().warning(
            f"incompatible QoS with a publisher of {self.resolve_topic_name('points')} (policy "
            f"{event.last_policy_kind}); the "
            "input subscription is not receiving. Fix: set input_qos to match the driver (reliable for RELIABLE "
            "publishers such as Livox, sensor_data for BEST_EFFORT), or keep best_available")

    def _on_message_lost(self, event) -> None:
        with self._lock:
            self._lost_reported += int(event.total_count_change)

    @property
    def lost_in_transport(self) -> int:
        """Clouds lost before this node's callback, so that received + lost accounts for every cloud sent. Two
        sources see them: the middleware's message_lost events (clouds lost on the wire, a BEST_EFFORT reader's
        cloud with a lost fragment) and the gaps in the publisher's sequence numbers (those and the clouds the
        subscription's history overwrote). A cloud lost on the wire shows in both, so the larger count is taken,
        not the sum (which counted such a cloud twice); the gaps miss the clouds lost after the last one received."""
        return max(self._lost_reported, self._lost_in_gaps)

    # ------------------------------------------------------------------ input
    def _subscribe(self) -> None:
        """Subscribe to ``points``; with best_available once a publisher exists (:func:`qos.when_published`)."""
        def subscribe() -> None:
            events = SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible_qos,
                                                message_lost=self._on_message_lost)
            self.sub = self.create_subscription(PointCloud2, "points", self._on_cloud, INPUT_QOS[self.qos_name],
                                                event_callbacks=events, raw=True)

        if self.qos_name == "best_available":
            when_published(self, "points", subscribe)
        else:
            subscribe()

    def _count_transport_losses(self, info: dict) -> None:
        """Count the clouds the middleware lost before this callback (its subscription queue overflowing while the
        node is busy): gaps in the publisher's sequence numbers. Only with one publisher on the topic, whose
        numbers are then one sequence (the message info names no publisher); a restart starts it again."""
        seq = info.get("publication_sequence_number") if isinstance(info, dict) else None
        if seq is None or self.count_publishers(self.sub.topic_name) != 1:
            self._last_sequence = None
            return
        last, self._last_sequence = self._last_sequence, seq
        if last is not None and seq > last + 1:
            with self._lock:
                self._lost_in_gaps += seq - last - 1

    def _on_cloud(self, raw: bytes, info: dict) -> None:
        self._count_transport_losses(info)
        # the layout is checked here, without decoding (every size, the fields the model needs): a malformed
        # cloud must never displace a valid one that waits for the worker
        msg = None
        try:
            msg = parse_cdr_pointcloud2(raw)
            self._check_layout(msg)
        except (PointCloudLayoutError, WireFormatError, ValueError, OverflowError) as exc:
            with self._lock:
                self.received += 1
                self.rejected += 1
                self._last_rejection = str(exc)
            self.get_logger().warning(f"rejected cloud ({_describe_cloud(msg)}): {exc}", throttle_duration_sec=1.0)
            return
        now = time.monotonic()
        age_ms = (time.time_ns() - msg.header.stamp) / 1e6  # the stamp's age: the driver's latency plus transport
        with self._lock:
            self.received += 1
            self._in_stamps.append(now)
            self._ages.append(age_ms)
            if self._pending is not None:
                self.dropped += 1
            self._pending, self._pending_since = msg, now
        self._wake.set()

    def _check_layout(self, msg: SerializedCloud) -> None:
        """Raise PointCloudLayoutError unless ``msg``'s sizes are consistent and it has the model's fields."""
        structured_view(msg)
        self._model_fields(msg)

    def _model_fields(self, msg: SerializedCloud) -> list[str]:
        """The cloud's field names for the model's channels (intensity renamed); PointCloudLayoutError naming a
        missing one."""
        names = [f.name for f in msg.fields]
        want = [self.intensity_field if c == "intensity" else c for c in self.channels]
        missing = [w for w in want if w not in names]
        if missing:
            raise PointCloudLayoutError(f"cloud has no field {missing[0]!r} (fields: {', '.join(names)}); the model "
                                        f"needs {', '.join(self.channels)} (set intensity_field to rename intensity)")
        return want

    def run_worker(self) -> None:
        """Process clouds until :meth:`stop_worker` or ROS shutdown (call from the main thread)."""
        while not self._stop.is_set() and rclpy.ok():
            if not self._wake.wait(timeout=0.2):
                continue
            with self._lock:
                msg, self._pending = self._pending, None
                self._wake.clear()
                if msg is not None:
                    self._waits.append((time.monotonic() - self._pending_since) * 1e3)
            if msg is None:
                continue
            try:
                self._process(msg)
            except Exception as exc:  # the node must not die on one message
                if _shut_down_by_signal(exc):
                    return  # a signal shut ROS down under this cloud: its outputs have no one to go to
                self.rejected += 1
                if isinstance(exc, (PointCloudLayoutError, ValueError, KeyError)):
                    self._last_rejection = str(exc)
                    self.get_logger().warning(f"rejected cloud ({_describe_cloud(msg)}): {exc}")
                else:
                    self._last_rejection = f"{type(exc).__name__}: {exc}"
                    self.get_logger().error(f"failed on a cloud: {type(exc).__name__}: {exc}")

    def _features(self, msg: SerializedCloud) -> np.ndarray:
        pts = decode(msg, self._model_fields(msg)).points
        if "intensity" in self.channels:
            scale_intensity(pts[:, self.channels.index("intensity")],
                            "auto" if self.intensity_scale is None else self.intensity_scale)
        return pts

    # ------------------------------------------------------------------ processing and output
    def _process(self, msg: SerializedCloud) -> None:
        t0 = time.perf_counter()
        pts = self._features(msg)
        with self._lock:
            predictor, publish = self.predictor, dict(self.publish)
        active = {k: on and self._subscribed(k) for k, on in publish.items()}
        res = predictor.process(pts, want_bev_features=active["bev_features"],
                                want_occupancy=active["occupancy"] or active["grid"] or active["markers"])
        t1 = time.perf_counter()
        header = messages.header_of(msg.header.stamp, msg.header.frame_id)
        if active["occupancy"]:
            self.pub_occupancy.publish(messages.xyz_cloud(res.occupied_xyz, header, probability=res.probabilities,
                                                         observed=res.observed))
        if active["grid"]:
            self.pub_grid.publish(messages.occupancy_grid(res.grid, predictor.grid_resolution, predictor.grid_origin,
                                                          header))
        if active["features"]:
            self.pub_features.publish(messages.feature_cloud(res.feature_xyz, res.features, header))
        if active["bev_features"] and res.bev_features is not None:
            self.pub_bev.publish(messages.float32_multiarray(res.bev_features, ("C", "H", "W")))
        if active["markers"]:
            self.pub_markers.publish(messages.cube_markers(res.occupied_xyz, predictor.voxel_size, header,
                                                           self.max_markers))
        t2 = time.perf_counter()
        ms = (t2 - t0) * 1e3
        self._output_ms.append((t2 - t1) * 1e3)
        self.pub_time.publish(Float32(data=float(ms)))
        self._times.append(ms)
        self.processed += 1
        self._out_stamps.append(time.monotonic())
        self._keep_pace(predictor, ms)

    def _keep_pace(self, predictor: OnlinePredictor, ms: float) -> None:
        """With ``keep_pace``, the model range for the next cloud from this one's processing time."""
        with self._lock:
            pace, rate = self.pace, self._rate(self._in_stamps)
            if pace is None or self.predictor is not predictor:  # off, or the parameters changed meanwhile
                return
            predictor.model_range = pace.update(ms, 1e3 / rate if rate > 0 else 0.0)
            news = pace.news()
        if news:
            self.get_logger().info(f"keeping pace with the {rate:.1f} Hz input: {news}")

    def _subscribed(self, output: str) -> bool:
        pub = {"occupancy": self.pub_occupancy, "grid": self.pub_grid, "features": self.pub_features,
               "bev_features": self.pub_bev, "markers": self.pub_markers}[output]
        return pub.get_subscription_count() > 0

    @staticmethod
    def _rate(stamps: deque) -> float:
        if len(stamps) < 2 or stamps[-1] - stamps[0] <= 0:
            return 0.0
        return (len(stamps) - 1) / (stamps[-1] - stamps[0])

    def _publish_diagnostics(self) -> None:
        times = sorted(self._times)
        p50 = times[len(times) // 2] if times else 0.0
        with self._lock:
            ages, waits, output = list(self._ages), list(self._waits), list(self._output_ms)
        q = messages.quantile_text
        level = DiagnosticStatus.OK
        message = "ok"
        if self.rejected:
            level, message = DiagnosticStatus.WARN, f"last rejection: {self._last_rejection}"
        values = {"processing_time_ms_p50": f"{p50:.1f}", "input_age_ms_p50": q(ages, 0.5),
                  "input_age_ms_p99": q(ages, 0.99), "wait_ms_p50": q(waits, 0.5), "wait_ms_p99": q(waits, 0.99),
                  "output_ms_p50": q(output, 0.5), "output_ms_p99": q(output, 0.99),
                  "input_rate_hz": f"{self._rate(self._in_stamps):.2f}",
                  "output_rate_hz": f"{self._rate(self._out_stamps):.2f}", "received": self.received,
                  "processed": self.processed, "dropped": self.dropped, "rejected": self.rejected,
                  "lost_in_transport": self.lost_in_transport,
                  "model_range_m": f"{self.predictor.model_range:g}",
                  "device": str(self.device), "checkpoint": self.checkpoint, **self.predictor.compute_path()}
        self.pub_diag.publish(messages.diagnostics("occmae: occupancy_node", self.get_fully_qualified_name(), level,
                                                   message, values, self.get_clock().now().to_msg()))

    def stop_worker(self) -> None:
        self._stop.set()
        self._wake.set()


def _describe_cloud(msg: SerializedCloud | None) -> str:
    if msg is None:
        return "not a PointCloud2 message"
    stamp = msg.header.stamp
    return f"stamp {stamp // 1_000_000_000}.{stamp % 1_000_000_000:09d}, frame {msg.header.frame_id!r}"


def _shut_down_by_signal(exc: BaseException) -> bool:
    """Whether ``exc`` is how a step ends when a signal (SIGINT, or SIGTERM from docker stop / systemd) shuts ROS
    down under it: the shutdown itself, or any error of an rclpy call on the context the signal invalidated (a
    timer's ``count_publishers`` while the node waits for its first publisher, the constructor's subscription
    while the checkpoint loads)."""
    if isinstance(exc, (rclpy.executors.ExternalShutdownException, KeyboardInterrupt)):
        return True
    return isinstance(exc, Exception) and not rclpy.ok()


def name_this_thread(name: str) -> None:
    """Give the calling thread a name the OS shows (``top -H``, ``/proc/PID/task/TID/comm``; 15 bytes at most)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(15, name.encode()[:15], 0, 0, 0)  # 15: PR_SET_NAME
    except (OSError, AttributeError):
        pass


def _spin(executor) -> None:
    """The executor's loop; a shutdown by signal ends it quietly, whatever callback it was running."""
    name_this_thread("occmae-exec")
    try:
        executor.spin()
    except BaseException as exc:
        if not _shut_down_by_signal(exc):
            raise


def main(args=None) -> None:
    transport = apply_or_exit("occupancy_node")  # before rclpy.init: Fast DDS reads it then
    rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.ALL)
    node = None
    spinner = None
    changed: list[int] = []
    executor = rclpy.executors.SingleThreadedExecutor()
    try:
        node = OccupancyNode()
        node.get_logger().info(transport)
        executor.add_node(node)
        spinner = threading.Thread(target=_spin, args=(executor,), name="occmae-executor", daemon=True)
        spinner.start()
        policy = str(node.get_parameter("compute_policy").value)
        if policy not in COMPUTE_POLICIES:
            node.get_logger().warning(f"compute_policy {policy!r} is not one of {list(COMPUTE_POLICIES)}; using idle")
            policy = "idle"
        nice = int(node.get_parameter("compute_nice").value)
        niceness = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        try:
            changed = lower_compute_threads(policy, nice, torch.get_num_threads())
        except PermissionError as exc:  # a sandbox that forbids it: the node still runs, at normal priority
            node.get_logger().warning(f"compute_policy {policy}: the model's threads stay as they were ({exc})")
            changed = []
        if changed:
            how = "under SCHED_IDLE" if policy == "idle" else f"at niceness +{nice}"
            node.get_logger().info(f"compute threads {how} (the main thread and its {len(changed) - 1} OpenMP "
                                   "workers; rclpy's, the executor's and the middleware's stay as they were)")
        node.run_worker()
    except BaseException as exc:
        if not _shut_down_by_signal(exc):
            raise
        if isinstance(exc, KeyboardInterrupt):
            # SIGINT: rclpy's signal thread shuts the context down while this thread gets KeyboardInterrupt;
            # the node is destroyed after that shutdown, not during it
            end = time.monotonic() + 2.0
            while rclpy.ok() and time.monotonic() < end:
                time.sleep(0.01)
    finally:
        if changed:
            restore_calling_thread(niceness)  # where allowed: the shutdown need not wait for an idle core
        # the executor thread must have left spin() before the node is destroyed under it (else a segfault)
        if node is not None:
            node.stop_worker()
        executor.shutdown(timeout_sec=2.0)
        if spinner is not None:
            spinner.join(timeout=5.0)
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
