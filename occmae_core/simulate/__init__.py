"""LiDAR simulator: an ego vehicle driving at 10 Hz through a procedural street, scanned by a real beam table.

``Simulation(sensor, seed).frame(i)`` gives the i-th sweep in the Velodyne driver layout plus a per-point
``label``; ``true_occupancy(i, ...)`` gives the voxels that the scene geometry really occupies around the sensor
at that sweep, so that completion can be scored against what is there, not only against what the sensor saw.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from occmae_core.pointcloud2 import encode
from occmae_core.simulate.drive import Drive, fleet_drive
from occmae_core.simulate.lidar import SENSORS, LidarModel
from occmae_core.simulate.scene import Label, StreetScene

__all__ = ["Drive", "Label", "LidarModel", "SENSORS", "SIM_DTYPE", "SimulatedFrame", "Simulation", "StreetScene",
           "simulation_of", "street_length_for", "write_simulated_bag", "write_simulated_fleet"]

#: Velodyne ROS 2 driver layout (x, y, z, intensity f4; ring u2 @16; time f4 @18) plus ``label`` u2 @22.
SIM_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time", "label"],
                      "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4", "<u2"],
                      "offsets": [0, 4, 8, 12, 16, 18, 22], "itemsize": 24})
FRAME_PERIOD_NS = 100_000_000
START_NS = 1_700_000_000_000_000_000
BASE_FRAME, FIXED_FRAME = "base_link", "map"
#: metadata.yaml custom_data key that marks a simulated bag and says how to rebuild its scene.
SIMULATION_KEY = "occmae.simulation"


def simulation_of(path: str | Path) -> "Simulation | None":
    """The Simulation that wrote bag folder ``path`` (from its metadata), or None for any other source."""
    meta = Path(path) / "metadata.yaml"
    if not meta.is_file():
        return None
    import yaml

    info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information") or {}
    spec = (info.get("custom_data") or {}).get(SIMULATION_KEY)
    if not spec:
        return None
    spec = json.loads(spec)
    return Simulation(spec["sensor"], int(spec["seed"]), float(spec.get("street_length_m", 600.0)),
                      Drive(**spec["drive"]) if spec.get("drive") else None)


@dataclass
class SimulatedFrame:
    """One sweep: ``points`` (N,) of :data:`SIM_DTYPE` in the sensor frame, the sensor's (4, 4) pose in the
    fixed frame, the base's pose, and the stamp."""

    points: np.ndarray
    sensor_pose: np.ndarray
    base_pose: np.ndarray
    stamp_ns: int
    index: int


class Simulation:
    """A sensor in a street scene.

    Args:
        sensor: a key of :data:`~occmae_core.simulate.lidar.SENSORS` (vlp16, hdl32, hdl64, os1-128).
        seed: the scene, the drive and the noise all follow from it.
        street_length_m: the street's length from x = -150 m (at the scene's own 6-10 m/s, 600 m last about a
            minute; a long or fast drive needs a longer street: :func:`street_length_for`).
        drive: how the ego moves (:class:`~occmae_core.simulate.drive.Drive`; default the scene's own speed,
            no stop).
    """

    def __init__(self, sensor: str, seed: int = 0, street_length_m: float = 600.0, drive: Drive | None = None):
        if sensor not in SENSORS:
            raise ValueError(f"unknown sensor {sensor!r}; choose one of {sorted(SENSORS)}")
        self.sensor = SENSORS[sensor]
        self.seed = seed
        self.street_length_m = street_length_m
        self.scene = StreetScene(seed, street_length_m, drive)
        self._dirs = self.sensor.ray_directions()

    def time_s(self, index: int) -> float:
        return index * FRAME_PERIOD_NS / 1e9

    def base_pose(self, index: int) -> np.ndarray:
        """(4, 4) pose of base_link in the map frame (the ego drives straight along +x)."""
        m = np.eye(4)
        m[:3, 3] = self.scene.ego_position(self.time_s(index))
        return m

    def sensor_pose(self, index: int) -> np.ndarray:
        """(4, 4) pose of the sensor in the map frame."""
        m = self.base_pose(index)
        m[2, 3] += self.sensor.mount_height_m
        return m

    def frame(self, index: int) -> SimulatedFrame:
        """Sweep ``index`` (time index x 100 ms)."""
        s = self.sensor
        rng = np.random.default_rng([self.seed, index])
        pose = self.sensor_pose(index)
        origin = pose[:3, 3]
        r, label, refl, cos = self.scene.cast(origin, self._dirs, self.time_s(index), s.max_range_m)
        r = r + rng.normal(0.0, s.range_noise_m, r.shape)
        frac = np.where(np.isfinite(r), r / s.max_range_m, 1.0)
        p_drop = s.dropout + 0.5 * (1.0 - refl) * frac ** 2
        keep = np.isfinite(r) & (r >= s.min_range_m) & (r <= s.max_range_m) & (rng.random(r.shape) >= p_drop)
        cols, beams = np.nonzero(keep)  # column-major order, as the driver emits a column of beams at a time
        rr = r[cols, beams]
        out = np.empty(len(rr), dtype=SIM_DTYPE)
        xyz = self._dirs[cols, beams] * rr[:, None]
        out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        inten = 255.0 * refl[cols, beams] * (0.35 + 0.65 * cos[cols, beams]) * (1.0 - 0.4 * frac[cols, beams])
        out["intensity"] = np.clip(np.round(inten + rng.normal(0, 1.5, len(rr))), 0, 255)
        out["ring"] = beams
        out["time"] = cols * (FRAME_PERIOD_NS / 1e9 / s.columns)
        out["label"] = label[cols, beams]
        return SimulatedFrame(out, pose, self.base_pose(index), START_NS + index * FRAME_PERIOD_NS, index)

    def true_occupancy(self, index: int, point_cloud_range: tuple[float, ...] | np.ndarray,
                       voxel_size: tuple[float, float, float] | np.ndarray) -> np.ndarray:
        """Voxels the scene's surfaces occupy at sweep ``index``, in the sensor frame.

        Args:
            point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres, sensor frame.
            voxel_size: (vx, vy, vz) metres.

        Returns: (M, 3) int32 unique voxel coordinates (z, y, x), index = floor((p - min) / voxel), the
        voxelizer's convention.
        """
        pcr = np.asarray(point_cloud_range, dtype=np.float64)
        vs = np.asarray(voxel_size, dtype=np.float64)
        origin = self.sensor_pose(index)[:3, 3]
        lo, hi = pcr[:3] + origin, pcr[3:] + origin
        pts = self.scene.surface_points(self.time_s(index), lo, hi, vs / 2)
        grid = np.round((pcr[3:] - pcr[:3]) / vs).astype(np.int64)
        idx = np.floor((pts - lo) / vs).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < grid), axis=1)
        idx = idx[ok]
        flat = np.unique((idx[:, 2] * grid[1] + idx[:, 1]) * grid[0] + idx[:, 0])
        z, rem = np.divmod(flat, grid[1] * grid[0])
        y, x = np.divmod(rem, grid[0])
        return np.stack([z, y, x], axis=1).astype(np.int32)


def street_length_for(sensor: str, frames: int, drive: Drive | None, seed: int = 0) -> float:
    """Metres of street (from x = -150) that ``frames`` sweeps of ``drive`` need: the drive plus the sensor's range
    ahead, at least the default 600 m."""
    scene_speed = StreetScene(seed, 1.0).ego_speed
    far = (drive or Drive()).farthest_m(frames * FRAME_PERIOD_NS / 1e9, scene_speed)
    return max(600.0, 150.0 + far + SENSORS[sensor].max_range_m + 50.0)


def write_simulated_bag(path: str | Path, sensor: str, frames: int, seed: int = 0, topic: str | None = None,
                        progress: bool = True, drive: Drive | None = None) -> Path:
    """Write ``frames`` sweeps as a rosbag2 MCAP: PointCloud2 on ``topic`` (default: the sensor driver's), the ego
    pose on ``/tf`` (map -> base_link) and the sensor mount on ``/tf_static`` (base_link -> sensor frame).
    ``drive``: the ego's motion (default: the scene's own speed, no stop). The bag's metadata names the sensor,
    seed, street and drive (:func:`simulation_of` rebuilds the scene from it)."""
    from occmae_core.sources.writer import BagWriter

    length = street_length_for(sensor, frames, drive, seed)
    sim = Simulation(sensor, seed, length, drive)
    topic = topic or sim.sensor.topic
    ident = np.array([0.0, 0.0, 0.0, 1.0])
    spec = {"sensor": sensor, "seed": seed, "frames": frames}  # a default drive's bag as it always was
    if length != 600.0:
        spec["street_length_m"] = length
    if drive is not None:
        spec["drive"] = drive.to_dict()
    with BagWriter(path) as writer:
        writer.set_custom_data(SIMULATION_KEY, json.dumps(spec))
        writer.write_transforms("/tf_static", START_NS, [
            (BASE_FRAME, sim.sensor.frame_id, np.array([0.0, 0.0, sim.sensor.mount_height_m]), ident)])
        for i in tqdm(range(frames), desc=f"simulate {sensor}", unit="frame", disable=not progress):
            f = sim.frame(i)
            writer.write_transforms("/tf", f.stamp_ns, [(FIXED_FRAME, BASE_FRAME, f.base_pose[:3, 3], ident)])
            writer.write_cloud(topic, encode(f.points), f.stamp_ns, sim.sensor.frame_id)
    return Path(path)


def write_simulated_fleet(folder: str | Path, drives: int, frames: int, seed: int = 0, progress: bool = True,
                          workers: int = 1) -> list[Path]:
    """``drives`` simulated drives of ``frames`` sweeps each under ``folder`` (one bag per drive,
    ``drive_NNNNN_<sensor>_<kind>``), a fleet's spread drawn from ``seed``: the four sensors in turn, a new street
    per drive, speeds from parked to motorway and a share of stops (:data:`~occmae_core.simulate.drive.FLEET_MIX`).
    Resumable: a drive whose bag is complete (its metadata.yaml written) is kept, an unfinished one rewritten; the
    same ``seed`` gives the same drives, however many ``workers`` processes write them. Returns the bag folders in
    order; ``folder/fleet.json`` lists them with their sensor, seed and drive."""

    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 0x51F1EE7])
    sensors = sorted(SENSORS)
    plan = []
    for k in range(drives):
        kind, drive = fleet_drive(rng, frames * FRAME_PERIOD_NS / 1e9)
        sensor = sensors[k % len(sensors)]
        plan.append({"bag": f"drive_{k:05d}_{sensor}_{kind}", "sensor": sensor, "seed": seed * 100_003 + k,
                     "kind": kind, "drive": drive.to_dict()})
    todo = [(str(root / item["bag"]), item, frames) for item in plan
            if not (root / item["bag"] / "metadata.yaml").is_file()]  # rosbags writes metadata.yaml last
    bar = tqdm(total=len(plan), initial=len(plan) - len(todo), desc="simulate fleet", unit="drive",
               disable=not progress)
    if workers <= 1 or len(todo) <= 1:
        for job in todo:
            _write_fleet_drive(job)
            bar.update(1)
    else:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(min(workers, len(todo))) as pool:
            for _ in pool.imap_unordered(_write_fleet_drive, todo):
                bar.update(1)
    bar.close()
    (root / "fleet.json").write_text(json.dumps({"seed": seed, "frames": frames, "drives": plan}, indent=1))
    return [root / item["bag"] for item in plan]


def _write_fleet_drive(job: tuple) -> None:
    import shutil

    path, item, frames = job
    shutil.rmtree(path, ignore_errors=True)  # a bag cut short last time
    write_simulated_bag(path, item["sensor"], frames, item["seed"], progress=False, drive=Drive(**item["drive"]))
