"""``sensor_msgs/PointCloud2`` to numpy, for any field layout, without ROS.

A PointCloud2 is rows of ``point_step``-byte records; each named field sits at its own
offset with its own type, so x, y, z may be anywhere in the record, between padding and a
driver's extra fields (Ouster: intensity, t, reflectivity, ring, ambient, range; Livox:
reflectivity, tag, line, timestamp). Decoding views the bytes through one numpy structured
dtype that names only the fields wanted (``itemsize`` = ``point_step`` skips the rest), so a
128 x 2048 cloud decodes in about a millisecond. Organised clouds (``height`` > 1) mark
missing returns with NaN (or zeros, for some drivers); both are dropped.

Messages are duck-typed (anything with ``height``, ``width``, ``fields``, ``is_bigendian``,
``point_step``, ``row_step``, ``data``), so this module works on rosbags' message objects
and on plain namespaces alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datasets.errors import DatasetError

# sensor_msgs/PointField datatypes
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
RING_FIELDS = ("ring", "line", "channel")  # Velodyne/Ouster/Hesai, Livox, some Robosense drivers
INTENSITY_FIELDS = ("intensity", "reflectivity", "i")


@dataclass(frozen=True)
class Cloud:
    """A decoded cloud: finite points, their intensity and beam index where the message has them."""

    xyz: np.ndarray  # (N, 3) float32, the sensor frame of the message
    intensity: np.ndarray | None  # (N,) float32
    ring: np.ndarray | None  # (N,) int32: beam index per point
    organised_rows: int  # the message's height (1 for an unorganised cloud)
    dropped: int  # points dropped as missing returns (NaN, inf or all-zero)


def _field_list(msg) -> list[tuple[str, int, str, int]]:
    fields = []
    for f in msg.fields:
        if int(f.datatype) not in DATATYPES:
            raise DatasetError(f"PointCloud2 field {f.name!r}: datatype {f.datatype}, expected one of 1-8 "
                               "(sensor_msgs/PointField)")
        fields.append((str(f.name), int(f.offset), DATATYPES[int(f.datatype)], max(int(f.count), 1)))
    return fields


def field_names(msg) -> list[str]:
    """The names of a message's fields, in order."""
    return [f[0] for f in _field_list(msg)]


def decode(msg, *, keep_zeros: bool = False) -> Cloud:
    """Decode one PointCloud2 into float32 points in its own frame.

    Args:
        msg: a PointCloud2 (rosbags message or anything with the same attributes).
        keep_zeros: keep points at exactly (0, 0, 0) (Ouster writes them for missing returns).

    Raises:
        DatasetError: no x, y, z fields, fields outside ``point_step``, or data shorter than
            the header says.
    """
    fields = {name: (offset, dt, count) for name, offset, dt, count in _field_list(msg)}
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise DatasetError(f"PointCloud2 without {', '.join(missing)} field(s): expected x, y, z, "
                           f"found fields {', '.join(fields) or 'none'}")
    height, width, step = int(msg.height), int(msg.width), int(msg.point_step)
    row_step = int(msg.row_step) or width * step
    order = ">" if msg.is_bigendian else "<"
    wanted = {"x": "x", "y": "y", "z": "z"}
    ring_name = next((n for n in RING_FIELDS if n in fields), None)
    intensity_name = next((n for n in INTENSITY_FIELDS if n in fields), None)
    if ring_name:
        wanted["ring"] = ring_name
    if intensity_name:
        wanted["intensity"] = intensity_name
    names, formats, offsets = [], [], []
    for key, name in wanted.items():
        offset, dt, _ = fields[name]
        size = np.dtype(dt).itemsize
        if offset + size > step:
            raise DatasetError(f"PointCloud2 field {name!r} at offset {offset} ({size} bytes) lies outside "
                               f"point_step {step}")
        names.append(key)
        formats.append(order + dt)
        offsets.append(offset)
    record = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    data = np.frombuffer(memoryview(msg.data).cast("B"), dtype=np.uint8)
    need = (height - 1) * row_step + width * step if height and width else 0
    if data.size < need:
        raise DatasetError(f"PointCloud2 data holds {data.size} bytes, expected at least {need} "
                           f"({height} x {width} points of {step} bytes, row_step {row_step})")
    if height == 0 or width == 0:
        points = np.zeros(0, record)
    elif row_step == width * step:
        points = data[: height * row_step].view(record)
    else:  # rows padded past width * point_step: view each row, then drop the padding
        rows = np.lib.stride_tricks.as_strided(data, shape=(height, width * step), strides=(row_step, 1))
        points = np.ascontiguousarray(rows).view(record).reshape(-1)
    ox, dx, _ = fields["x"]
    if dx == "f4" and fields["y"][:2] == (ox + 4, "f4") and fields["z"][:2] == (ox + 8, "f4") and len(points):
        # the usual layout: x, y, z adjacent float32, read in place as an (N, 3) strided view
        base = points.view(np.uint8).reshape(len(points), step)[:, ox:ox + 12]
        xyz = np.ascontiguousarray(base.view(order + "f4"), dtype=np.float32)
    else:
        xyz = np.empty((len(points), 3), np.float32)
        xyz[:, 0], xyz[:, 1], xyz[:, 2] = points["x"], points["y"], points["z"]
    # one pass: r2 is NaN or inf where any coordinate is, and 0 only at the origin
    r2 = np.einsum("ij,ij->i", xyz, xyz)
    good = np.isfinite(r2) if keep_zeros else (r2 > 0) & (r2 < np.inf)
    dropped = int(len(xyz) - good.sum())
    everything = dropped == 0
    intensity = (points["intensity"] if everything else points["intensity"][good]).astype(np.float32) \
        if intensity_name else None
    ring = (points["ring"] if everything else points["ring"][good]).astype(np.int32) if ring_name else None
    return Cloud(xyz=xyz if everything else np.compress(good, xyz, axis=0), intensity=intensity, ring=ring,
                 organised_rows=height, dropped=dropped)


def encode(xyz: np.ndarray, *, extra: dict[str, np.ndarray] | None = None, layout: list | None = None,
           point_step: int | None = None, big_endian: bool = False, height: int = 1,
           row_padding: int = 0) -> dict:
    """The fields of a PointCloud2 holding ``xyz`` (and ``extra`` named arrays), as a dict.

    ``layout`` is a list of (name, offset, datatype) (datatype as in ``DATATYPES``); default:
    x, y, z float32 at 0, 4, 8 then each extra field packed after. Used to write test bags
    and to check the decoder against layouts that real drivers publish.
    """
    xyz = np.asarray(xyz)
    extra = extra or {}
    n = len(xyz)
    if layout is None:
        layout, offset = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 12
        for name, values in extra.items():
            dt = {np.dtype("f4"): 7, np.dtype("f8"): 8, np.dtype("u2"): 4, np.dtype("u1"): 2,
                  np.dtype("u4"): 6, np.dtype("i4"): 5, np.dtype("i2"): 3, np.dtype("i1"): 1}[np.asarray(values).dtype]
            layout.append((name, offset, dt))
            offset += np.dtype(DATATYPES[dt]).itemsize
    step = point_step or max(off + np.dtype(DATATYPES[dt]).itemsize for _, off, dt in layout)
    order = ">" if big_endian else "<"
    record = np.dtype({"names": [f[0] for f in layout], "formats": [order + DATATYPES[f[2]] for f in layout],
                       "offsets": [f[1] for f in layout], "itemsize": step})
    points = np.zeros(n, record)
    columns = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], **extra}
    for name, _, _ in layout:
        if name in columns:
            points[name] = columns[name]
    if n % height:
        raise ValueError(f"{n} points do not fill {height} rows")
    width = n // height
    rows = points.view(np.uint8).reshape(height, width * step)
    if row_padding:
        rows = np.concatenate([rows, np.zeros((height, row_padding), np.uint8)], axis=1)
    return {"height": height, "width": width, "fields": layout, "is_bigendian": big_endian,
            "point_step": step, "row_step": width * step + row_padding,
            "data": np.ascontiguousarray(rows).reshape(-1), "is_dense": False}


def sensor_profile(clouds: list[Cloud], max_points: int = 200_000) -> dict:
    """Beams, vertical field of view and range of a sensor, from a few of its clouds.

    Beams come from the ring field where the driver writes one, else from the rows of an
    organised cloud, else from the distinct elevation angles (a spinning LiDAR's beams sit at
    fixed elevations, so its histogram has one narrow peak per beam).
    """
    xyz = np.concatenate([c.xyz for c in clouds]) if clouds else np.zeros((0, 3), np.float32)
    if len(xyz) == 0:
        return {"beams": None, "vertical_fov_deg": None, "range_m": None, "beams_from": None}
    if len(xyz) > max_points:
        xyz = xyz[np.random.default_rng(0).choice(len(xyz), max_points, replace=False)]
    r_xy = np.hypot(xyz[:, 0], xyz[:, 1]).astype(np.float64)
    rng = np.sqrt(r_xy**2 + xyz[:, 2].astype(np.float64) ** 2)
    elev = np.degrees(np.arctan2(xyz[:, 2], r_xy))
    lo, hi = np.percentile(elev, [0.1, 99.9])
    rings = [c.ring for c in clouds if c.ring is not None and len(c.ring)]
    if rings:
        beams, source = int(len(np.unique(np.concatenate(rings)))), "ring field"
    elif max(c.organised_rows for c in clouds) > 1:
        beams, source = int(max(c.organised_rows for c in clouds)), "organised rows"
    else:
        far = elev[rng > 5.0]  # near returns carry the beam origin's offset from the sensor centre
        hist, _ = np.histogram(far, bins=np.arange(lo - 0.5, hi + 0.5, 0.05))
        floor = max(3, 0.05 * hist.max()) if hist.size else 3
        peaks = (hist[1:-1] >= floor) & (hist[1:-1] >= hist[:-2]) & (hist[1:-1] > hist[2:])
        beams, source = int(peaks.sum()), "elevation histogram"
    return {"beams": beams, "beams_from": source, "vertical_fov_deg": [round(float(lo), 1), round(float(hi), 1)],
            "range_m": round(float(np.percentile(rng, 99.9)), 1),
            "points_per_scan": int(np.median([len(c.xyz) for c in clouds]))}
