"""``sensor_msgs/PointCloud2`` decode and encode on plain attributes.

Works on any object that has the message's fields (``height``, ``width``, ``fields``, ``is_bigendian``,
``point_step``, ``row_step``, ``data``, ``is_dense``): rclpy messages, rosbags messages, and the
:class:`CloudMessage` that :func:`encode` returns. Nothing here imports rclpy.

The rules followed are those of real drivers (see the project notes): explicit offsets, unaligned and padded
fields, ``count > 1``, both byte orders (converted by copying, never by swapping the message buffer),
``row_step`` padding, organized clouds as (height, width), non-finite points dropped whatever ``is_dense`` says.
"""
from __future__ import annotations

import array
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

#: PointField datatype constant -> numpy scalar type (sensor_msgs/PointField).
DATATYPES: dict[int, np.dtype] = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}
DATATYPE_NAMES = {1: "int8", 2: "uint8", 3: "int16", 4: "uint16", 5: "int32", 6: "uint32", 7: "float32", 8: "float64"}
_DATATYPE_OF_KIND = {(np.dtype(t).kind, np.dtype(t).itemsize): code for code, t in DATATYPES.items()}

#: Points per tile of the decode loop (8192 x a 24-byte point stays in a 2nd-level cache).
TILE_POINTS = 8192

#: Upper bound on points in one message; beyond it a cloud is treated as corrupt, not as data.
MAX_POINTS = 50_000_000

#: Largest point_step numpy can describe (a structured dtype's itemsize is a C int).
MAX_POINT_STEP = 2 ** 31 - 1


class PointCloudLayoutError(ValueError):
    """A PointCloud2 whose fields, sizes or buffer do not describe a valid cloud."""


@dataclass(frozen=True)
class PointField:
    """One ``sensor_msgs/PointField``: ``offset`` in bytes from the start of a point."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass
class CloudMessage:
    """A PointCloud2 body without header, with the message's attribute names (what :func:`encode` returns)."""

    height: int
    width: int
    fields: list[PointField]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: array.array | np.ndarray
    is_dense: bool


@dataclass
class DecodedCloud:
    """Decoded points.

    ``points`` is a fresh C-contiguous float32 array, (N, C) for unorganized output or (H, W, C) when decoded
    with ``organized=True`` (then no point is dropped and no-return points stay as they were written).
    ``channels`` names the C columns; a field with ``count > 1`` gives ``name[0]``, ``name[1]``, ...
    """

    points: np.ndarray
    channels: tuple[str, ...]
    height: int
    width: int

    def channel(self, name: str) -> np.ndarray:
        """The column called ``name`` (a view)."""
        try:
            return self.points[..., self.channels.index(name)]
        except ValueError:
            raise KeyError(f"no channel {name!r}; channels are {list(self.channels)}") from None


def _fields_of(msg: Any) -> list[PointField]:
    return [PointField(str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields]


def cloud_dtype(fields: Sequence[PointField], point_step: int, is_bigendian: bool) -> np.dtype:
    """Structured dtype of one point: explicit offsets, ``itemsize == point_step``.

    Raises :class:`PointCloudLayoutError` naming the field for an unknown datatype, a duplicate name, a
    non-positive count, or a field that runs past ``point_step``.
    """
    if point_step <= 0:
        raise PointCloudLayoutError(f"point_step is {point_step}; it must be positive")
    if point_step > MAX_POINT_STEP:
        raise PointCloudLayoutError(f"point_step {point_step} exceeds the largest point of {MAX_POINT_STEP} bytes")
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        if f.datatype not in DATATYPES:
            raise PointCloudLayoutError(
                f"field {f.name!r} has datatype {f.datatype}; valid PointField datatypes are 1..8")
        if f.name in names:
            raise PointCloudLayoutError(f"field {f.name!r} appears twice")
        if f.count < 1:
            raise PointCloudLayoutError(f"field {f.name!r} has count {f.count}; it must be at least 1")
        base = DATATYPES[f.datatype]
        end = f.offset + base.itemsize * f.count
        if f.offset < 0 or end > point_step:
            raise PointCloudLayoutError(
                f"field {f.name!r} (offset {f.offset}, {DATATYPE_NAMES[f.datatype]}"
                f"{'' if f.count == 1 else f' x {f.count}'}) runs past point_step {point_step}")
        names.append(f.name)
        formats.append((base.newbyteorder(order), (f.count,)) if f.count > 1 else base.newbyteorder(order))
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def structured_view(msg: Any) -> np.ndarray:
    """A zero-copy (height, width) structured view of ``msg.data`` (read-only if the buffer is).

    ``row_step`` padding is honoured by striding rows by ``row_step``. Raises :class:`PointCloudLayoutError`
    when the sizes are inconsistent, saying how many bytes were expected.
    """
    return _views(msg)[0]


def _views(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(structured (height, width) view, the flat uint8 buffer under it), after checking every size."""
    height, width, point_step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    dtype = cloud_dtype(_fields_of(msg), point_step, bool(msg.is_bigendian))
    if height < 0 or width < 0:
        raise PointCloudLayoutError(f"height {height} and width {width} must not be negative")
    if height * width > MAX_POINTS:
        raise PointCloudLayoutError(f"height {height} x width {width} = {height * width} points exceeds {MAX_POINTS}")
    if row_step < width * point_step:
        raise PointCloudLayoutError(
            f"row_step {row_step} is less than width {width} x point_step {point_step} = {width * point_step}")
    buf = np.frombuffer(msg.data, dtype=np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data.view(np.uint8)
    if height == 0 or width == 0:
        return np.zeros((height, width), dtype=dtype), buf
    needed = row_step * (height - 1) + width * point_step
    if buf.size < needed:
        raise PointCloudLayoutError(
            f"data holds {buf.size} bytes; height {height}, width {width}, point_step {point_step} and "
            f"row_step {row_step} need at least {needed}")
    view = np.ndarray((height, width), dtype=dtype, buffer=buf, offset=0, strides=(row_step, point_step))
    return view, buf


def xyz_rows(msg: Any) -> np.ndarray | None:
    """A zero-copy (N, point_step / 4) float32 view of ``msg.data`` whose first three columns are x, y and z, where
    the layout allows one (x, y, z little-endian float32 at offsets 0, 4, 8, point_step a multiple of 4, rows
    unpadded): a reader that takes every row's first three columns and skips the non-finite (and zero) points
    needs no copy of a multi-MB cloud. None for any other layout (use :func:`decode`)."""
    fields = {f.name: f for f in _fields_of(msg)}
    xyz = [fields.get(n) for n in ("x", "y", "z")]
    if any(f is None or f.datatype != 7 or f.count != 1 or f.offset != 4 * k for k, f in enumerate(xyz)):
        return None
    point_step = int(msg.point_step)
    if bool(msg.is_bigendian) or point_step % 4 or int(msg.row_step) != int(msg.width) * point_step:
        return None
    _, buf = _views(msg)  # every size checked
    n = int(msg.height) * int(msg.width)
    return buf[:n * point_step].view(np.float32).reshape(n, point_step // 4)


def _columns(dtype: np.dtype, wanted: Sequence[str] | None) -> list[tuple[str, str, int | None]]:
    """(channel name, field name, element index or None) for every output column."""
    names = list(dtype.names or ())
    if wanted is not None:
        missing = [w for w in wanted if w not in names]
        if missing:
            raise PointCloudLayoutError(f"cloud has no field {missing[0]!r}; fields are {names}")
        names = list(wanted)
    cols: list[tuple[str, str, int | None]] = []
    for name in names:
        shape = dtype.fields[name][0].shape
        if shape:
            cols.extend((f"{name}[{i}]", name, i) for i in range(shape[0]))
        else:
            cols.append((name, name, None))
    return cols


def decode(msg: Any, fields: Sequence[str] | None = None, *, organized: bool = False,
           drop_zeros: bool = False) -> DecodedCloud:
    """Decode a PointCloud2 into float32 columns.

    Args:
        msg: any object with PointCloud2's attributes.
        fields: field names to return, in that order (default: every field in message order).
        organized: keep the (H, W) grid, (H, W, C), and drop nothing.
        drop_zeros: also drop exact (0, 0, 0) points, which older Ouster recordings write for no return.

    Returns: :class:`DecodedCloud`; for unorganized output, points whose x, y or z is not finite are dropped.
    """
    view, buf = _views(msg)
    cols = _columns(view.dtype, fields)
    channels = tuple(c for c, _, _ in cols)
    height, width = view.shape
    out = np.empty((height, width, len(cols)), dtype=np.float32)
    blocks = list(_column_blocks(view, buf, cols)) if out.size else []
    xyz = [channels.index(a) for a in ("x", "y", "z")] if all(a in channels for a in "xyz") else None
    keep = np.empty((height, width), dtype=bool) if xyz and not organized else None
    # Work through cache-sized tiles of points, every block and the validity test per tile: each block reads
    # the whole record, so one pass per block over a multi-MB buffer would fetch it from memory each time.
    tile_w = min(width, TILE_POINTS) or 1
    tile_h = max(1, TILE_POINTS // tile_w)
    with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf (and its point is dropped)
        for h0 in range(0, height, tile_h):
            for w0 in range(0, width, tile_w):
                tile = (slice(h0, h0 + tile_h), slice(w0, w0 + tile_w))
                for start, stop, block in blocks:
                    out[tile + (slice(start, stop),)] = block[tile]  # converts type and byte order while copying
                if keep is not None:
                    keep[tile] = _valid_xyz(out[tile], xyz, drop_zeros)
    if organized:
        return DecodedCloud(out, channels, height, width)
    out = out.reshape(height * width, len(cols))
    if keep is not None and not keep.all():
        out = np.compress(keep.reshape(-1), out, axis=0)  # several times faster than boolean indexing here
    return DecodedCloud(out, channels, height, width)


def _valid_xyz(points: np.ndarray, xyz: list[int], drop_zeros: bool) -> np.ndarray:
    """Boolean mask over (..., C) float32 ``points``: x, y, z finite (and, optionally, not all zero)."""
    x, y, z = (points[..., i] for i in xyz)
    with np.errstate(invalid="ignore"):  # inf - inf
        keep = np.isfinite(x + y + z)  # non-finite iff any of x, y, z is (inf - inf is nan)
    if drop_zeros:
        keep &= (x != 0) | (y != 0) | (z != 0)
    return keep


def _column_blocks(view: np.ndarray, buf: np.ndarray, cols: list[tuple[str, str, int | None]]):
    """Yield (first column, end column, (H, W, k) strided view) for runs of adjacent same-typed elements.

    Copying a run of k adjacent float32 fields (x, y, z, intensity) as one 2D block is about twice as fast as
    k separate strided column copies, which is most of the decode time for a packed 22-byte Velodyne point.
    """
    fields = view.dtype.fields
    elems = []  # (base dtype, byte offset) of each output column
    for _, name, idx in cols:
        sub, offset = fields[name][:2]
        base = sub.base if sub.shape else sub
        elems.append((base, offset + (idx or 0) * base.itemsize))
    j = 0
    while j < len(elems):
        base, offset = elems[j]
        k = 1
        while j + k < len(elems) and elems[j + k] == (base, offset + k * base.itemsize):
            k += 1
        block = np.ndarray((view.shape[0], view.shape[1], k), dtype=base, buffer=buf, offset=offset,
                           strides=(view.strides[0], view.strides[1], base.itemsize))
        yield j, j + k, block
        j += k


def fields_from_dtype(dtype: np.dtype) -> list[PointField]:
    """PointFields that describe a structured dtype (offsets as in the dtype)."""
    out = []
    for name in dtype.names or ():
        sub, offset = dtype.fields[name][:2]
        base, count = (sub.base, int(np.prod(sub.shape))) if sub.shape else (sub, 1)
        code = _DATATYPE_OF_KIND.get((base.kind, base.itemsize))
        if code is None:
            raise PointCloudLayoutError(f"field {name!r} has dtype {base}, which PointCloud2 cannot carry")
        out.append(PointField(name, int(offset), code, count))
    return out


def encode(points: np.ndarray | Mapping[str, np.ndarray], *, organized_shape: tuple[int, int] | None = None,
           is_bigendian: bool = False, row_padding: int = 0) -> CloudMessage:
    """Encode points as a PointCloud2 body.

    Args:
        points: a structured array (its dtype gives names, types and offsets; its itemsize is point_step),
            of shape (N,) or (H, W); or a mapping name -> (N,) or (N, k) array, packed as float32 unless the
            array's dtype says otherwise.
        organized_shape: (height, width) for an organized cloud from a flat input.
        is_bigendian: write big-endian data.
        row_padding: extra bytes at the end of every row (``row_step = width * point_step + row_padding``).

    ``is_dense`` is True only if every x, y and z is finite.
    """
    arr = _structured(points)
    if organized_shape is not None:
        arr = arr.reshape(organized_shape)
    elif arr.ndim == 1:
        arr = arr.reshape(1, -1)
    height, width = arr.shape
    fields = fields_from_dtype(arr.dtype)
    point_step = arr.dtype.itemsize
    wire = arr.dtype.newbyteorder(">" if is_bigendian else "<")
    arr = np.ascontiguousarray(arr, dtype=wire)
    if row_padding:
        rows = np.zeros((height, width * point_step + row_padding), dtype=np.uint8)
        rows[:, : width * point_step] = arr.view(np.uint8).reshape(height, width * point_step)
        raw = rows
    else:
        raw = arr
    data = array.array("B")
    data.frombytes(memoryview(raw.reshape(-1).view(np.uint8)))
    names = arr.dtype.names or ()
    dense = True
    if all(a in names for a in ("x", "y", "z")):
        dense = bool(np.isfinite(arr["x"]).all() and np.isfinite(arr["y"]).all() and np.isfinite(arr["z"]).all())
    return CloudMessage(height=height, width=width, fields=fields, is_bigendian=is_bigendian,
                        point_step=point_step, row_step=width * point_step + row_padding, data=data,
                        is_dense=dense)


def _structured(points: np.ndarray | Mapping[str, np.ndarray]) -> np.ndarray:
    if isinstance(points, np.ndarray) and points.dtype.names:
        return points
    if isinstance(points, np.ndarray):
        raise TypeError("encode() takes a structured array or a mapping of name -> array; "
                        f"got a plain array of dtype {points.dtype}")
    cols = {k: np.asarray(v) for k, v in points.items()}
    n = {len(v) for v in cols.values()}
    if len(n) != 1:
        raise ValueError(f"columns differ in length: { {k: len(v) for k, v in cols.items()} }")
    formats = []
    for k, v in cols.items():
        base = v.dtype if (v.dtype.kind in "iuf" and (v.dtype.kind, v.dtype.itemsize) in _DATATYPE_OF_KIND) \
            else np.dtype(np.float32)
        formats.append((k, base, v.shape[1:]) if v.ndim > 1 else (k, base))
    arr = np.empty(n.pop(), dtype=np.dtype(formats))
    for k, v in cols.items():
        arr[k] = v
    return arr


#: Velodyne ROS 2 driver layout (point_step 22, packed), as numpy structured dtype.
VELODYNE_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                           "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                           "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
