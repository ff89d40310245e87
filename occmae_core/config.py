"""One typed configuration tree (dataclasses) with named presets, YAML in and out.

Every checkpoint stores ``OccMAEConfig.to_dict()``, so a checkpoint fully describes how to run it. Distances are
metres, angles radians, times seconds unless a name says otherwise.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names the field and what would fit."""


@dataclass
class VoxelConfig:
    """Voxel grid in the sensor frame (OpenPCDet semantics).

    point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres.
    voxel_size: (vx, vy, vz) metres.
    """

    point_cloud_range: tuple[float, float, float, float, float, float] = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    voxel_size: tuple[float, float, float] = (0.05, 0.05, 0.1)
    max_points_per_voxel: int = 5
    max_voxels_train: int = 16000
    max_voxels_test: int = 40000

    @property
    def grid_size(self) -> tuple[int, int, int]:
        """(nx, ny, nz) = round((max - min) / voxel), x, y, z order."""
        r, v = self.point_cloud_range, self.voxel_size
        return tuple(int(round((r[i + 3] - r[i]) / v[i])) for i in range(3))  # type: ignore[return-value]

    @property
    def sparse_shape(self) -> tuple[int, int, int]:
        """Encoder input shape (nz + 1, ny, nx), as OpenPCDet's VoxelBackBone8x builds it."""
        nx, ny, nz = self.grid_size
        return nz + 1, ny, nx


@dataclass
class PointFeatureConfig:
    """Per-point input features: x, y, z, then ``extra`` channels of the source (e.g. intensity).

    intensity_scale: a factor, or "auto" (1 if the observed maximum is at most 1, else 1/255).
    """

    extra: tuple[str, ...] = ("intensity",)
    intensity_scale: float | str = "auto"

    @property
    def channels(self) -> tuple[str, ...]:
        return ("x", "y", "z") + tuple(self.extra)

    @property
    def num_features(self) -> int:
        return len(self.channels)


@dataclass
class MaskingConfig:
    """Range-aware masking: band edges in metres of horizontal distance from the sensor, a ratio per band."""

    band_edges: tuple[float, ...] = (30.0, 50.0)
    ratios: tuple[float, ...] = (0.9, 0.7, 0.5)


@dataclass
class DecoderConfig:
    """kind: "dense" (the paper's three transposed 3D convolutions, a logit for every voxel of the grid) or "sparse"
        (:class:`~occmae_core.model.decoders.SparseDecoder`: coarse to fine over the proposed voxels only, for any
        grid; the shortcut is added to its full-resolution proposals);
    prior_probability: initial occupancy probability of every voxel (the last layer's bias, focal-loss style);
    zero_init: the last layer's weights start at zero, so the untrained decoder adds the same logit everywhere
        instead of noise;
    shortcut: add a learned 3 x 3 x 3 filter over the visible voxels at full resolution, one per masking band,
        to the logits (:class:`~occmae_core.model.occmae.VisibleShortcut`; not in the paper);
    shortcut_init: its initial weight, in logits per visible neighbour;
    keep_threshold: (sparse) probability below which a proposal is pruned before the next level at inference;
    max_keep: (sparse) at most this many voxels per sample go on from a level (the most likely)."""

    kind: str = "dense"
    prior_probability: float = 0.01
    zero_init: bool = True
    shortcut: bool = True
    shortcut_init: float = 2.0
    keep_threshold: float = 0.1
    max_keep: int = 200_000


@dataclass
class LossConfig:
    """Binary focal loss on occupancy logits.

    supervise: which voxels enter the loss:
        "all": every voxel of the grid (the paper);
        "masked_and_free": every voxel except the visible (input) ones, the voxels evaluation scores (default:
            the shortcut hands the visible ones to the output, so scoring them teaches nothing);
        "masked": masked voxels and the free voxels within one voxel of them.
    target_frames: occupancy target fused from this frame and the previous ``target_frames - 1`` frames of the
        same bag, moved into this frame with the bag's poses (the paper's nuScenes setting uses 3).
    """

    alpha: float = 0.25
    gamma: float = 2.0
    supervise: str = "masked_and_free"
    target_frames: int = 1


@dataclass
class TrainConfig:
    """Reference optimiser settings (Adam one-cycle) and loop defaults; threshold: occupancy probability above
    which a voxel counts as occupied (pretraining replaces it with the masked-F1-optimal one); online_threshold:
    the node's threshold, IoU-optimal on the online task of the training drives (set by the online stage);
    online_carve_beyond: horizontal range (m) beyond which the node drops completed voxels that its own sweep's
    rays crossed (free space it saw), chosen per range band on the training drives by the online stage; None: never;
    on_nan: a non-finite loss "stop"s the run (the last good weights saved, the step and frames named) or
    "skip"s that step (no update; counted and reported); shortcut_lr_scale:
    the decoder shortcut's learning rate relative to ``lr`` (27 weights per band that Adam moves by about the
    learning rate per step: at ``lr`` itself, 0.1 logit in a 30-step run)."""

    lr: float = 0.003
    weight_decay: float = 0.01
    grad_clip: float = 10.0
    epochs: int = 3
    batch_size: int = 4
    threshold: float = 0.5
    shortcut_lr_scale: float = 100.0
    online_threshold: float | None = None
    online_carve_beyond: float | None = None
    on_nan: str = "stop"

    @property
    def node_threshold(self) -> float:
        """What the node publishes as occupied by default: ``online_threshold`` (calibrated on the online task
        against multi-sweep ground truth) where the checkpoint has one, else the masked-voxel ``threshold``."""
        return self.threshold if self.online_threshold is None else self.online_threshold

    @property
    def node_carve_beyond(self) -> float:
        """What the node carves by default: ``online_carve_beyond`` in metres, infinity (nothing) where unset."""
        return math.inf if self.online_carve_beyond is None else float(self.online_carve_beyond)


@dataclass
class MapConfig:
    """The rolling local map (:mod:`occmae_core.local_map`): the node's occupancy fused over clouds in a fixed frame.

    size_m: the window (x, y, z, metres) that follows the sensor, axis-aligned in the fixed frame; z_below_m: how
    far the window reaches below the sensor. Per cloud, every voxel's log-odds is first multiplied by ``decay``,
    then changes by ``hit`` where a return lands (a voxel that read free first forgets that: a return is a surface
    now, whatever was there before), by ``completion`` where the decoder publishes a voxel that holds no return,
    by ``crossed_completion`` where it publishes one that a ray of the same cloud crossed, and by ``miss``
    (negative) where a ray from the sensor to a return crossed and the cloud publishes nothing; the sum is clamped
    to [clamp_min, clamp_max]. threshold: probability at or above which a map voxel is occupied.

    The defaults were chosen on KITTI drives 00, 01 and 03 (drives 02 and 04 held out), judged by what the next
    half second reveals (``occmae eval --map``): with ``completion`` below the threshold's log-odds, a completion
    is published once four clouds in a row agree on it (0.2, 0.32, 0.39, 0.44 against 0.41); ``decay`` 0.6 lets an unconfirmed return fade within about four
    clouds (0.4 s), and ``miss`` at ``clamp_min`` makes a ray through a voxel now win over any history, so a
    moving object's old voxels read free on the first cloud that sees through them. ``crossed_completion`` 0 (the
    decoder and the rays disagree: the voxel only decays) scored above the completion's 0.2, -0.5 and the miss's
    -2.0 on the tuning drives (docs/results.md). OctoMap's own values
    (hit 0.85, miss -0.41, clamping -2.0 .. 3.5, no decay) keep a cell that a parked car saturated occupied for 9 clouds of
    misses; ``decay`` 1.0 gives a map that keeps every return until a ray crosses it (measured in docs/results.md).
    """

    size_m: tuple[float, float, float] = (102.4, 102.4, 8.0)
    z_below_m: float = 5.0
    hit: float = 0.85
    completion: float = 0.2
    crossed_completion: float = 0.0
    miss: float = -2.0
    clamp_min: float = -2.0
    clamp_max: float = 2.0
    decay: float = 0.6
    threshold: float = 0.6


@dataclass
class OccMAEConfig:
    """The whole configuration. ``name`` is the preset it came from."""

    name: str = "kitti"
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    features: PointFeatureConfig = field(default_factory=PointFeatureConfig)
    masking: MaskingConfig = field(default_factory=MaskingConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    map: MapConfig = field(default_factory=MapConfig)

    # ------------------------------------------------------------ validation
    def validate(self) -> "OccMAEConfig":
        """Raise :class:`ConfigError` for values that cannot work; return self."""
        r, v = self.voxel.point_cloud_range, self.voxel.voxel_size
        if len(r) != 6 or len(v) != 3:
            raise ConfigError(f"voxel.point_cloud_range needs 6 numbers and voxel.voxel_size 3; got {r} and {v}")
        for i, axis in enumerate("xyz"):
            if not r[i + 3] > r[i]:
                raise ConfigError(f"voxel.point_cloud_range: {axis}_max {r[i + 3]} must exceed {axis}_min {r[i]}")
            if v[i] <= 0:
                raise ConfigError(f"voxel.voxel_size {axis} is {v[i]}; it must be positive")
        m = self.masking
        if len(m.ratios) != len(m.band_edges) + 1:
            raise ConfigError(f"masking.ratios has {len(m.ratios)} values for {len(m.band_edges) + 1} bands "
                              f"(edges {list(m.band_edges)})")
        if any(b <= a for a, b in zip(m.band_edges, m.band_edges[1:])):
            raise ConfigError(f"masking.band_edges {list(m.band_edges)} must increase")
        if any(not 0.0 <= x < 1.0 for x in m.ratios):
            raise ConfigError(f"masking.ratios {list(m.ratios)} must lie in [0, 1)")
        if not 0.0 <= self.loss.alpha <= 1.0:
            raise ConfigError(f"loss.alpha {self.loss.alpha} must lie in [0, 1] (the paper's printed alpha = 2 "
                              "is alpha and gamma swapped: use alpha 0.25, gamma 2)")
        if self.loss.supervise not in ("all", "masked_and_free", "masked"):
            raise ConfigError(f"loss.supervise {self.loss.supervise!r}; choose all, masked_and_free or masked")
        if not 0.0 < self.decoder.prior_probability < 1.0:
            raise ConfigError(f"decoder.prior_probability {self.decoder.prior_probability} must lie in (0, 1)")
        if self.loss.target_frames < 1:
            raise ConfigError(f"loss.target_frames {self.loss.target_frames} must be at least 1")
        if self.train.on_nan not in ("stop", "skip"):
            raise ConfigError(f"train.on_nan {self.train.on_nan!r}; choose stop or skip")
        if self.train.shortcut_lr_scale <= 0:
            raise ConfigError(f"train.shortcut_lr_scale {self.train.shortcut_lr_scale} must be positive")
        self._check_map()
        d = self.decoder
        if d.kind not in ("dense", "sparse"):
            raise ConfigError(f"decoder.kind {d.kind!r}; choose dense or sparse")
        if d.kind == "dense":
            self._check_dense_decoder()
            return self
        if self.loss.supervise == "masked":
            raise ConfigError("loss.supervise 'masked' needs the dense decoder's full grid; with decoder.kind sparse "
                              "choose all or masked_and_free")
        if not 0.0 < d.keep_threshold < 1.0:
            raise ConfigError(f"decoder.keep_threshold {d.keep_threshold} must lie in (0, 1)")
        if d.max_keep < 1:
            raise ConfigError(f"decoder.max_keep {d.max_keep} must be at least 1")
        return self

    def _check_map(self) -> None:
        mp = self.map
        if len(mp.size_m) != 3 or min(mp.size_m) <= 0:
            raise ConfigError(f"map.size_m {list(mp.size_m)} needs 3 positive lengths (x, y, z metres)")
        if not 0.0 <= mp.z_below_m <= mp.size_m[2]:
            raise ConfigError(f"map.z_below_m {mp.z_below_m} must lie in [0, map.size_m z = {mp.size_m[2]}]")
        if mp.hit <= 0 or mp.completion < 0 or mp.miss >= 0:
            raise ConfigError(f"map.hit {mp.hit} must be positive, map.completion {mp.completion} not negative and "
                              f"map.miss {mp.miss} negative (log-odds)")
        if not mp.clamp_min < 0.0 < mp.clamp_max:
            raise ConfigError(f"map.clamp_min {mp.clamp_min} must be negative and map.clamp_max {mp.clamp_max} "
                              "positive (log-odds)")
        if not 0.0 < mp.threshold < 1.0:
            raise ConfigError(f"map.threshold {mp.threshold} must lie in (0, 1)")
        if not mp.miss <= mp.crossed_completion <= mp.completion:
            raise ConfigError(f"map.crossed_completion {mp.crossed_completion} must lie between map.miss {mp.miss} "
                              f"and map.completion {mp.completion}")
        if not 0.0 < mp.decay <= 1.0:
            raise ConfigError(f"map.decay {mp.decay} must lie in (0, 1] (1: no decay)")

    def with_decoder(self, kind: str) -> "OccMAEConfig":
        """A copy with decoder ``kind``."""
        return self.merged({"decoder": {"kind": kind}})

    def _check_dense_decoder(self) -> None:
        nx, ny, nz = self.voxel.grid_size
        vz = self.voxel.voxel_size[2]
        zr = self.voxel.point_cloud_range[5] - self.voxel.point_cloud_range[2]
        if nz != 40:
            raise ConfigError(f"the dense decoder needs a grid 40 voxels high (41 with the encoder's extra layer); "
                              f"z range {zr:g} m / voxel z {vz:g} m gives {nz}: use voxel z {zr / 40:g} m or a z "
                              f"range of {40 * vz:g} m")
        for axis, n, i in (("x", nx, 0), ("y", ny, 1)):
            if n % 8:
                lo, hi = 8 * (n // 8), 8 * (n // 8 + 1)
                vs = self.voxel.voxel_size[i]
                raise ConfigError(f"the dense decoder needs the {axis} grid divisible by 8; {n} voxels is not: "
                                  f"use a {axis} range of {lo * vs:g} m or {hi * vs:g} m at {vs:g} m voxels")

    # ------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain dict of lists, numbers and strings (YAML- and torch.load(weights_only)-safe)."""
        def plain(x: Any) -> Any:
            if isinstance(x, tuple):
                return [plain(v) for v in x]
            if isinstance(x, dict):
                return {k: plain(v) for k, v in x.items()}
            return x
        return plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "OccMAEConfig":
        """Inverse of :meth:`to_dict`; unknown keys are errors that name them."""
        return _build(cls, data, "").validate()

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "OccMAEConfig":
        """Read a YAML file written by :meth:`to_yaml` (or a partial one: missing keys take defaults)."""
        return cls.from_dict(cls.read_overrides(path))

    @staticmethod
    def read_overrides(path: str | Path) -> dict[str, Any]:
        """The nested mapping of a YAML file, read with the safe loader (no tags that build Python objects)."""
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a configuration is a mapping of sections; got {type(data).__name__}")
        return data

    def merged(self, overrides: dict[str, Any]) -> "OccMAEConfig":
        """A copy with ``overrides`` (a nested dict, as in a --config YAML) applied on top."""
        base = self.to_dict()
        _deep_update(base, overrides, "")
        return OccMAEConfig.from_dict(base)


def _deep_update(base: dict, new: dict, where: str) -> None:
    for k, v in new.items():
        if k not in base:
            raise ConfigError(f"unknown configuration key {where + k!r}; known: {sorted(base)}")
        if isinstance(v, dict) and isinstance(base[k], dict):
            _deep_update(base[k], v, f"{where}{k}.")
        else:
            base[k] = v


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"unknown configuration key {where + sorted(unknown)[0]!r}; known: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        f = fields[name]
        sub = f.default_factory if f.default_factory is not dataclasses.MISSING else None  # type: ignore[misc]
        if dataclasses.is_dataclass(sub):
            kwargs[name] = _build(sub, value or {}, f"{where}{name}.")
        else:
            _check_type(f"{where}{name}", str(f.type), value)
            kwargs[name] = tuple(value) if isinstance(value, list) else value
    return cls(**kwargs)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_type(key: str, annotation: str, value: Any) -> None:
    """ConfigError naming ``key`` unless ``value`` fits the field's annotation (the dataclass's own text)."""
    options = [a.strip() for a in annotation.split("|")]
    for a in options:
        if a == "None" and value is None:
            return
        if a.startswith("tuple") and isinstance(value, (list, tuple)):
            inner = a[a.index("[") + 1:-1]
            elem = _is_number if "float" in inner or "int" in inner else (lambda v: isinstance(v, str))
            fixed = [x.strip() for x in inner.split(",")]
            if all(elem(v) for v in value) and ("..." in inner or len(value) == len(fixed)):
                return
        integer = isinstance(value, int) and not isinstance(value, bool)
        if (a == "float" and _is_number(value)) or (a == "int" and integer) or (a == "bool" and isinstance(value, bool)) \
                or (a == "str" and isinstance(value, str)):
            return
    raise ConfigError(f"configuration key {key!r} must be {annotation}; got {value!r} ({type(value).__name__})")


# ---------------------------------------------------------------------- presets
def _preset(name: str, pcr, vs, mppv, max_train, max_test, extra) -> OccMAEConfig:
    return OccMAEConfig(name=name, voxel=VoxelConfig(tuple(pcr), tuple(vs), mppv, max_train, max_test),
                        features=PointFeatureConfig(tuple(extra)))


PRESETS: dict[str, OccMAEConfig] = {
    # the reference configs of OpenPCDet / Occupancy-MAE
    "kitti": _preset("kitti", (0, -40, -3, 70.4, 40, 1), (0.05, 0.05, 0.1), 5, 16000, 40000, ["intensity"]),
    "waymo": _preset("waymo", (-75.2, -75.2, -2, 75.2, 75.2, 4), (0.1, 0.1, 0.15), 5, 150000, 150000,
                     ["intensity", "elongation"]),
    "nuscenes": _preset("nuscenes", (-51.2, -51.2, -5, 51.2, 51.2, 3), (0.1, 0.1, 0.2), 10, 60000, 60000,
                        ["intensity", "time_lag"]),
    "once": _preset("once", (-75.2, -75.2, -5, 75.2, 75.2, 3), (0.1, 0.1, 0.2), 5, 60000, 60000, ["intensity"]),
    # 360 degrees for online use: 0.4 m cells over +-51.2 m, 0.2 m high (docs/results.md has the measured trade-off)
    "realtime": _preset("realtime", (-51.2, -51.2, -5, 51.2, 51.2, 3), (0.4, 0.4, 0.2), 5, 30000, 30000,
                        ["intensity"]),
    # the same volume at 0.2 m cells: 8x the grid, for the sparse decoder (its cost grows with occupied voxels)
    "realtime_fine": _preset("realtime_fine", (-51.2, -51.2, -5, 51.2, 51.2, 3), (0.2, 0.2, 0.2), 5, 60000, 60000,
                             ["intensity"]),
}


def preset(name: str) -> OccMAEConfig:
    """A fresh copy of preset ``name``."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; presets are {sorted(PRESETS)}")
    return OccMAEConfig.from_dict(PRESETS[name].to_dict())
