"""Random PointCloud2 messages, valid and malformed, with what decoding each must give: the fuzzing of the codec
tests (hypothesis) and of ``benchmarks/bench_fuzz.py`` (a seeded stress run).

A valid message comes with the (N, C) float32 points that :func:`occmae_core.pointcloud2.decode` must return,
worked out here from the values the generator wrote byte by byte, not through the codec. A malformed one comes
with the words its error must contain.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occmae_core.pointcloud2 import CloudMessage, PointField

#: PointField datatype -> numpy type
TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
VALID_KINDS = ("valid", "nan_and_inf", "organized_row_padding", "oversized_buffer", "overlapping_fields", "empty")
MALFORMED_KINDS = ("truncated", "sizes_overflow", "point_step_zero", "duplicate_field", "unknown_datatype",
                   "zero_count", "field_past_point_step", "missing_z", "row_step_too_small", "negative_offset")
KINDS = VALID_KINDS + MALFORMED_KINDS


@dataclass
class Case:
    """One generated message: ``expected`` (N, C) float32 points for a valid one, else None and ``error``, a
    phrase its PointCloudLayoutError must contain."""

    kind: str
    msg: CloudMessage
    expected: np.ndarray | None
    error: str = ""


def _layout(rng: np.random.Generator) -> tuple[list[PointField], int]:
    """x, y, z (float32 or float64) and up to 4 more fields of random types and counts, in random order, with
    random gaps; returns the fields and the point_step."""
    fields = [("x", int(rng.choice([7, 8])), 1), ("y", 7, 1), ("z", int(rng.choice([7, 8])), 1)]
    for k in range(int(rng.integers(0, 5))):
        fields.append((f"f{k}", int(rng.integers(1, 9)), int(rng.choice([1, 1, 1, 3]))))
    order = rng.permutation(len(fields))
    out, offset = [], 0
    for i in order:
        name, dt, count = fields[i]
        offset += int(rng.integers(0, 4))  # padding, possibly unaligned (Velodyne's ring at 16, time at 18)
        out.append(PointField(name, offset, dt, count))
        offset += np.dtype(TYPES[dt]).itemsize * count
    return out, offset + int(rng.integers(0, 8))


def _values(rng: np.random.Generator, f: PointField, shape: tuple[int, int]) -> np.ndarray:
    """Random (H, W, count) values representable in the field's type."""
    t = np.dtype(TYPES[f.datatype])
    if t.kind == "f":
        return rng.uniform(-200, 200, shape + (f.count,)).astype(t)
    info = np.iinfo(t)
    return rng.integers(info.min, int(info.max) + 1, shape + (f.count,), dtype=np.int64).astype(t)


def _pack(fields: list[PointField], values: dict[str, np.ndarray], point_step: int, row_step: int,
          bigendian: bool, height: int, width: int, extra: int = 0) -> bytes:
    """The data bytes: each value written at row * row_step + column * point_step + offset + k * size."""
    buf = np.zeros(row_step * height + extra, np.uint8)
    for f in fields:
        t = np.dtype(TYPES[f.datatype]).newbyteorder(">" if bigendian else "<")
        raw = values[f.name].astype(t).view(np.uint8).reshape(height, width, f.count, t.itemsize)
        r, c, k, b = np.meshgrid(np.arange(height), np.arange(width), np.arange(f.count), np.arange(t.itemsize),
                                 indexing="ij")
        buf[r * row_step + c * point_step + f.offset + k * t.itemsize + b] = raw
    return buf.tobytes()


def _expected(fields: list[PointField], values: dict[str, np.ndarray]) -> np.ndarray:
    """(N, C) float32 in field order (counts expanded), rows with a non-finite x, y or z left out."""
    cols = [values[f.name].astype(np.float32).reshape(-1, f.count) for f in fields]
    pts = np.concatenate(cols, axis=1) if cols else np.zeros((0, 0), np.float32)
    names = [f.name for f in fields]
    xyz = [sum(fields[j].count for j in range(names.index(a))) for a in "xyz"]
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(pts[:, xyz[0]] + pts[:, xyz[1]] + pts[:, xyz[2]]) if len(pts) else np.zeros(0, bool)
    return pts[keep]


def random_case(rng: np.random.Generator, kind: str | None = None) -> Case:
    """One message of ``kind`` (random when None)."""
    kind = kind or str(rng.choice(KINDS))
    fields, point_step = _layout(rng)
    bigendian = bool(rng.random() < 0.3)
    height = int(rng.choice([1, 1, int(rng.integers(2, 5))]))
    width = 0 if kind == "empty" else int(10 ** rng.uniform(0, 4.3))  # 1 to 20,000 points a row
    row_pad = int(rng.integers(1, 9)) if kind == "organized_row_padding" else 0
    if kind == "organized_row_padding":
        height = int(rng.integers(2, 6))
    row_step = width * point_step + row_pad
    values = {f.name: _values(rng, f, (height, width)) for f in fields}
    if kind == "nan_and_inf":
        for a in "xyz":
            v = values[a].reshape(-1)
            pick = rng.random(v.size) < 0.2
            v[pick] = rng.choice([np.nan, np.inf, -np.inf], int(pick.sum()))
    data = _pack(fields, values, point_step, row_step, bigendian, height, width,
                 int(rng.integers(1, 64)) if kind == "oversized_buffer" else 0)
    if kind == "overlapping_fields":  # an alias over x's bytes, as some drivers publish (rgb and rgba, say)
        x = next(f for f in fields if f.name == "x")
        fields = fields + [PointField("x_alias", x.offset, x.datatype, 1)]
        values = {**values, "x_alias": values["x"]}
    msg = CloudMessage(height, width, fields, bigendian, point_step, row_step, np.frombuffer(data, np.uint8), True)
    if kind in VALID_KINDS:
        return Case(kind, msg, _expected(fields, values))
    error = ""
    if kind == "truncated":
        cut = int(rng.integers(0, len(data)))
        msg.data = msg.data[:cut]
        error = "need at least"
    elif kind == "sizes_overflow":  # products that overflow 32 and 64 bits, with a tiny buffer
        msg.width, msg.height = int(rng.choice([2 ** 31 - 1, 2 ** 32 - 1])), int(rng.choice([1, 2 ** 31, 2 ** 32 - 1]))
        msg.point_step = int(rng.choice([point_step, 2 ** 32 - 1]))
        msg.row_step = (msg.width * msg.point_step) % 2 ** 32
        error = "exceeds"  # the largest point, or the most points a message may hold
    elif kind == "point_step_zero":
        msg.point_step, error = 0, "point_step is 0"
    elif kind == "duplicate_field":
        f = fields[int(rng.integers(len(fields)))]
        msg.fields = fields + [PointField(f.name, f.offset, f.datatype, f.count)]
        error = "appears twice"
    elif kind == "unknown_datatype":
        f = int(rng.integers(len(fields)))
        msg.fields = [PointField(g.name, g.offset, int(rng.choice([0, 9, 42, 255])) if i == f else g.datatype, g.count)
                      for i, g in enumerate(fields)]
        error = "valid PointField datatypes are 1..8"
    elif kind == "zero_count":
        f = int(rng.integers(len(fields)))
        msg.fields = [PointField(g.name, g.offset, g.datatype, 0 if i == f else g.count) for i, g in enumerate(fields)]
        error = "it must be at least 1"
    elif kind == "field_past_point_step":
        msg.fields = fields + [PointField("tail", point_step - 1, 7, 1)]
        error = "runs past point_step"
    elif kind == "negative_offset":
        msg.fields = fields + [PointField("neg", -4, 7, 1)]
        error = "runs past point_step"
    elif kind == "missing_z":
        msg.fields = [f for f in fields if f.name != "z"]
        error = "no field 'z'"
    elif kind == "row_step_too_small":
        msg.row_step = max(0, width * point_step - int(rng.integers(1, point_step + 1)))
        error = "is less than width"
    return Case(kind, msg, None, error)


def decode_case(case: Case):
    """Decode as a reader of the cloud would: every field in message order, or x, y, z when one is missing."""
    from occmae_core.pointcloud2 import decode

    names = [f.name for f in case.msg.fields]
    return decode(case.msg, names if all(a in names for a in "xyz") else ["x", "y", "z"])


def outcome(case: Case) -> str:
    """"decoded" (and equal to the expected points), "rejected: <kind>" (the named error, with its phrase), or
    "WRONG: ..." / "CRASH: ..." for a codec defect."""
    from occmae_core.pointcloud2 import PointCloudLayoutError

    try:
        cloud = decode_case(case)
    except PointCloudLayoutError as exc:
        if case.expected is not None:
            return f"WRONG: valid {case.kind} rejected ({exc})"
        if case.error not in str(exc):
            return f"WRONG: {case.kind} rejected as {exc!s}, not '{case.error}'"
        return f"rejected: {case.kind}"
    except Exception as exc:  # anything else is a crash of the codec
        return f"CRASH: {case.kind}: {type(exc).__name__}: {exc}"
    if case.expected is None:
        return f"WRONG: malformed {case.kind} decoded"
    if cloud.points.shape != case.expected.shape or not np.array_equal(cloud.points, case.expected, equal_nan=True):
        return f"WRONG: {case.kind} decoded to other points"
    return "decoded"
