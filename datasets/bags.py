"""Recorded drives: ROS 1 bags, ROS 2 bags (sqlite3 or MCAP) and bare MCAP files, without ROS.

Reading goes through ``rosbags`` (pure Python; the ``rpr[bags]`` extra), which opens all
four forms behind one reader and deserialises messages from the definitions stored in the
bag, so no ROS installation or message package is needed. What this module adds:

- :func:`bag_topics` and clear errors: a wrong topic names every topic found, with its type;
- :func:`read_clouds`: PointCloud2 messages of one topic, decoded by :mod:`datasets.pointcloud2`;
- :func:`read_pose_topic`: ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` (and their
  covariance and ``TransformStamped`` cousins) as a :class:`datasets.trajectories.Trajectory`;
- :class:`TfTree`: ``/tf`` and ``/tf_static``, looked up between any two frames at any times
  (each dynamic edge interpolated, edges composed along the tree's path);
- a ROS 1 bag cut short (a recording killed before its index was written, a partial copy)
  is read record by record up to where it breaks; :class:`ReadStats` says how much was lost.
"""

from __future__ import annotations

import bz2
import logging
import mmap
import struct
from collections import defaultdict, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datasets.errors import DatasetError
from datasets.pointcloud2 import Cloud, decode
from datasets.trajectories import Trajectory

log = logging.getLogger(__name__)

EXTRA = "rpr[bags]"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
POSE_TYPES = {
    "nav_msgs/msg/Odometry": "pose.pose",
    "geometry_msgs/msg/PoseStamped": "pose",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "pose.pose",
    "geometry_msgs/msg/TransformStamped": "transform",
}
TF_TOPICS = ("/tf", "/tf_static")


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` looks like a recording this module reads (by name, not content)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix in (".bag", ".mcap", ".db3") or p.name.endswith(".bag.active")


def bag_kind(path: str | Path) -> str:
    """'ros1', 'ros2-sqlite3', 'ros2-mcap' or 'mcap' (a bare MCAP file)."""
    p = Path(path)
    if p.is_dir():
        meta = p / "metadata.yaml"
        if not meta.is_file():
            raise DatasetError(f"{p}: a ROS 2 bag folder needs metadata.yaml, found none")
        text = meta.read_text(errors="replace")
        return "ros2-mcap" if "storage_identifier: mcap" in text else "ros2-sqlite3"
    if not p.exists():
        raise DatasetError(f"{p}: no such bag; expected a .bag file, a .mcap file or a ROS 2 bag folder")
    if p.suffix == ".mcap":
        return "mcap"
    if p.suffix == ".db3":
        return "ros2-sqlite3"
    return "ros1"


def _rosbags():
    try:
        import rosbags.highlevel  # noqa: F401
        import rosbags.typesys  # noqa: F401
    except ImportError:
        raise DatasetError(f"reading bags and MCAP files needs rosbags: pip install '{EXTRA}'") from None
    import rosbags

    return rosbags


@dataclass
class ReadStats:
    """How a pass over a bag went: messages read, and what could not be read."""

    read: int = 0
    undecodable: int = 0  # messages whose bytes did not deserialise
    truncated: bool = False
    bytes_total: int = 0
    bytes_skipped: int = 0  # bytes past the last readable record
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        parts = [f"{self.read} messages read"]
        if self.undecodable:
            parts.append(f"{self.undecodable} undecodable skipped")
        if self.truncated:
            share = self.bytes_skipped / max(self.bytes_total, 1)
            parts.append(f"the bag is cut short: {self.bytes_skipped} of its {self.bytes_total} bytes "
                         f"({share:.1%}) after the last readable record were skipped")
        return "; ".join(parts + self.notes)


class _Bag:
    """One open recording: its topics (name -> (type, count)) and a message iterator."""

    def __init__(self, path: Path):
        self.path = path
        self.kind = bag_kind(path)
        self.stats = ReadStats()
        self._reader = None
        self._linear: _Ros1Linear | _McapLinear | None = None

    def __enter__(self):
        rb = _rosbags()
        from rosbags.highlevel import AnyReader, AnyReaderError

        paths = [self.path] if self.path.is_dir() or self.path.suffix == ".bag" else [self.path]
        try:
            reader = AnyReader(paths)
            reader.open()
            self._reader = reader
        except (AnyReaderError, rb.rosbag1.ReaderError, rb.rosbag2.ReaderError, struct.error, OSError, ValueError,
                KeyError, AssertionError) as e:
            mcaps = sorted(self.path.glob("*.mcap")) if self.path.is_dir() else [self.path]
            if self.kind == "ros1":
                log.warning("%s: cannot use its index (%s); reading it record by record", self.path, e)
                self._linear = _Ros1Linear(self.path, self.stats)
            elif self.kind in ("mcap", "ros2-mcap") and len(mcaps) == 1 and _McapLinear.starts_right(mcaps[0]):
                log.warning("%s: cannot use its summary (%s); reading it record by record", self.path, e)
                self._linear = _McapLinear(mcaps[0], self.stats)
            else:
                raise DatasetError(f"{self.path}: not a readable {self.kind} recording: {e}") from None
        return self

    def __exit__(self, *exc):
        if self._reader is not None:
            self._reader.close()
        return False

    @property
    def topics(self) -> dict[str, tuple[str, int]]:
        if self._linear is not None:
            return self._linear.topics()
        return {name: (info.msgtype or "?", int(info.msgcount)) for name, info in self._reader.topics.items()}

    def messages(self, topics: list[str]) -> Iterator[tuple[str, int, object]]:
        """(topic, bag time ns, deserialised message) of ``topics`` in bag-time order."""
        if self._linear is not None:
            yield from self._linear.messages(topics)
            return
        conns = [c for c in self._reader.connections if c.topic in topics]
        if not conns:
            return
        it = self._reader.messages(connections=conns)
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except Exception as e:  # a damaged page or chunk: keep what was read before it
                self.stats.truncated = True
                self.stats.notes.append(f"reading stopped at a damaged part: {e}")
                log.warning("%s: reading stopped at a damaged part (%s); keeping the %d messages before it",
                            self.path, e, self.stats.read)
                return
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
            except Exception as e:
                self.stats.undecodable += 1
                log.debug("undecodable message on %s: %s", conn.topic, e)
                continue
            self.stats.read += 1
            yield conn.topic, int(t), msg


def open_bag(path: str | Path) -> _Bag:
    """A context manager over a recording; DatasetError when it cannot be opened."""
    return _Bag(Path(path))


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """Topic name -> (message type, message count) of a recording."""
    with open_bag(path) as bag:
        return bag.topics


def describe_topics(topics: dict[str, tuple[str, int]]) -> str:
    return ", ".join(f"{name} ({typ}, {count})" for name, (typ, count) in sorted(topics.items())) or "none"


def check_topic(path: Path, topics: dict[str, tuple[str, int]], topic: str, types: tuple[str, ...],
                what: str) -> str:
    """The type of ``topic``; DatasetError naming every topic found when it is absent or of another type."""
    if topic not in topics:
        raise DatasetError(f"{path}: no topic {topic!r} ({what}); found {describe_topics(topics)}")
    typ = topics[topic][0]
    if typ not in types:
        raise DatasetError(f"{path}: topic {topic!r} is {typ}, expected {' or '.join(types)} ({what}); "
                           f"found {describe_topics(topics)}")
    return typ


def cloud_topics(topics: dict[str, tuple[str, int]]) -> list[str]:
    return sorted(t for t, (typ, _) in topics.items() if typ == CLOUD_TYPE)


def stamp_ns(msg) -> int | None:
    """The header stamp of a message in nanoseconds (None without a header or with a zero stamp)."""
    header = getattr(msg, "header", None)
    if header is None:
        return None
    st = header.stamp
    t = int(st.sec) * 1_000_000_000 + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))
    return t or None


@dataclass(frozen=True)
class CloudMessage:
    t_ns: int  # header stamp (bag time where the stamp is zero)
    frame_id: str
    cloud: Cloud


def read_clouds(bag: _Bag, topic: str) -> Iterator[CloudMessage]:
    """The decoded PointCloud2 messages of ``topic``, in bag order."""
    for _, t, msg in bag.messages([topic]):
        try:
            cloud = decode(msg)
        except DatasetError as e:
            raise DatasetError(f"{bag.path}: topic {topic!r}: {e}") from None
        yield CloudMessage(stamp_ns(msg) or t, str(msg.header.frame_id).lstrip("/"), cloud)


def _attr(msg, dotted: str):
    for part in dotted.split("."):
        msg = getattr(msg, part)
    return msg


def read_pose_topic(bag: _Bag, topic: str) -> tuple[Trajectory, str, str]:
    """The poses on ``topic`` as a trajectory, with their parent frame and (Odometry) child frame."""
    typ = bag.topics[topic][0]
    path = POSE_TYPES[typ]
    t, xyz, quat = [], [], []
    parent = child = ""
    for _, bag_t, msg in bag.messages([topic]):
        pose = _attr(msg, path)
        pos = pose.translation if path == "transform" else pose.position
        rot = pose.rotation if path == "transform" else pose.orientation
        t.append(stamp_ns(msg) or bag_t)
        xyz.append((pos.x, pos.y, pos.z))
        quat.append((rot.x, rot.y, rot.z, rot.w))
        parent = str(msg.header.frame_id).lstrip("/")
        child = str(getattr(msg, "child_frame_id", "") or "").lstrip("/")
    if not t:
        raise DatasetError(f"{bag.path}: pose topic {topic!r} holds no messages")
    return Trajectory.from_samples(t, xyz, quat), parent, child


class TfTree:
    """The frames of ``/tf`` and ``/tf_static``: transforms between any two of them at given times."""

    def __init__(self):
        self._dynamic: dict[tuple[str, str], list] = defaultdict(list)  # (parent, child) -> [(t, xyz, q)]
        self._static: dict[tuple[str, str], np.ndarray] = {}
        self._edges: dict[tuple[str, str], Trajectory | np.ndarray] = {}

    @classmethod
    def read(cls, bag: _Bag) -> TfTree:
        tree = cls()
        present = [t for t in TF_TOPICS if t in bag.topics]
        for topic, bag_t, msg in bag.messages(present):
            for tr in msg.transforms:
                key = (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))
                p, q = tr.transform.translation, tr.transform.rotation
                if topic == "/tf_static":
                    tree._static[key] = _matrix((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
                else:
                    tree._dynamic[key].append((stamp_ns(tr) or bag_t, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)))
        for key, samples in tree._dynamic.items():
            t, xyz, q = zip(*samples, strict=True)
            tree._edges[key] = Trajectory.from_samples(t, xyz, q)
        tree._edges.update(tree._static)
        return tree

    @property
    def frames(self) -> list[str]:
        return sorted({f for key in self._edges for f in key})

    def __bool__(self) -> bool:
        return bool(self._edges)

    def _path(self, start: str, goal: str) -> list[tuple[str, str, bool]] | None:
        """Edges from ``start`` to ``goal``: (parent, child, forward) each."""
        nbrs = defaultdict(list)
        for a, b in self._edges:
            nbrs[a].append((b, (a, b), True))
            nbrs[b].append((a, (a, b), False))
        prev: dict[str, tuple[str, tuple[str, str], bool] | None] = {start: None}
        todo = deque([start])
        while todo:
            node = todo.popleft()
            if node == goal:
                break
            for nxt, key, fwd in nbrs[node]:
                if nxt not in prev:
                    prev[nxt] = (node, key, fwd)
                    todo.append(nxt)
        if goal not in prev:
            return None
        out = []
        node = goal
        while prev[node] is not None:
            before, key, fwd = prev[node]
            out.append((key[0], key[1], fwd))
            node = before
        return out[::-1]

    def lookup(self, parent: str, child: str, t_ns: np.ndarray,
               max_gap_ns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Poses of ``child`` in ``parent`` at ``t_ns`` (N, 4, 4) and a mask of times every edge covers.

        Raises:
            DatasetError: a frame is not in the tree, or no chain of transforms joins the two.
        """
        t_ns = np.asarray(t_ns, np.int64)
        for frame in (parent, child):
            if frame not in self.frames:
                raise DatasetError(f"frame {frame!r} is not in /tf or /tf_static; frames found: "
                                   f"{', '.join(self.frames) or 'none'}")
        path = self._path(parent, child)
        if path is None:
            raise DatasetError(f"no chain of /tf transforms joins {parent!r} to {child!r}; frames found: "
                               f"{', '.join(self.frames)}")
        out = np.tile(np.eye(4), (len(t_ns), 1, 1))
        ok = np.ones(len(t_ns), bool)
        for a, b, forward in path:
            edge = self._edges[(a, b)]
            if isinstance(edge, Trajectory):
                m, covered = edge.at(t_ns, max_gap_ns)
                ok &= covered
            else:
                m = np.broadcast_to(edge, (len(t_ns), 4, 4))
            out = out @ (m if forward else np.linalg.inv(m))
        return out, ok

    def root(self) -> str | None:
        """The frame that is nobody's child (the map or odom frame), if there is one."""
        children = {b for _, b in self._edges}
        roots = sorted({a for a, _ in self._edges} - children)
        return roots[0] if roots else None


def _matrix(xyz, quat) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(quat).as_matrix()
    m[:3, 3] = xyz
    return m


class _Ros1Linear:
    """A ROS 1 bag read record by record, for bags whose index is missing or cut off.

    The format (ROS wiki, "Bags/Format/2.0"): records of ``<header len><header><data len><data>``;
    a header is ``<len>name=value`` fields with ``op`` naming the record (2 message, 5 chunk,
    7 connection); chunks hold connection and message records, compressed with bz2 or lz4.
    Reading stops at the first record that is cut short or malformed.
    """

    def __init__(self, path: Path, stats: ReadStats):
        self.path = path
        self.stats = stats
        self._topics: dict[str, tuple[str, int]] | None = None
        with open(path, "rb") as f:
            if not f.readline().startswith(b"#ROSBAG V2.0"):
                raise DatasetError(f"{path}: not a ROS 1 bag (expected '#ROSBAG V2.0' at its start)")

    @staticmethod
    def _fields(header: bytes) -> dict[str, bytes]:
        out, i = {}, 0
        while i + 4 <= len(header):
            (n,) = struct.unpack_from("<I", header, i)
            name, _, value = header[i + 4:i + 4 + n].partition(b"=")
            out[name.decode(errors="replace")] = value
            i += 4 + n
        return out

    def _records(self, data: memoryview | bytes, base: int | None):
        """(fields, data) of each whole record; with ``base`` (file offset), counts the cut-off tail."""
        i, end = 0, len(data)
        while i < end:
            try:
                if i + 4 > end:
                    raise ValueError("record length cut off")
                (hlen,) = struct.unpack_from("<I", data, i)
                if i + 8 + hlen > end:
                    raise ValueError("header cut off")
                fields = self._fields(bytes(data[i + 4:i + 4 + hlen]))
                (dlen,) = struct.unpack_from("<I", data, i + 4 + hlen)
                start = i + 8 + hlen
                if start + dlen > end or "op" not in fields:
                    raise ValueError("data cut off")
            except (ValueError, struct.error) as e:
                if base is not None:
                    self.stats.truncated = True
                    self.stats.bytes_skipped = end - i
                    log.warning("%s: %s at byte %d; %d bytes after it skipped", self.path, e, base + i, end - i)
                return
            yield fields, data[start:start + dlen]
            i = start + dlen

    def _scan(self):
        """(connection fields, time ns, raw message) of every readable message, in file order."""
        with open(self.path, "rb") as f:  # mapped, not read: a cut-off recording may be gigabytes
            raw = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
        self.stats.bytes_total = len(raw)
        first = bytes(raw[:16]).index(b"\n") + 1
        conns: dict[int, dict[str, bytes]] = {}
        for fields, data in self._records(raw[first:], first):
            op = fields["op"][:1]
            if op == b"\x05":  # chunk
                comp = fields.get("compression", b"none").decode()
                try:
                    if comp == "bz2":
                        inner = bz2.decompress(bytes(data))
                    elif comp == "lz4":
                        import lz4.frame

                        inner = lz4.frame.decompress(bytes(data))
                    else:
                        inner = data
                except Exception as e:  # a chunk cut inside its compressed stream
                    self.stats.truncated = True
                    self.stats.notes.append(f"a {comp} chunk did not decompress ({e})")
                    return
                for f2, d2 in self._records(inner, None):
                    yield from self._one(f2, d2, conns)
            else:
                yield from self._one(fields, data, conns)

    def _one(self, fields, data, conns):
        op = fields["op"][:1]
        if op == b"\x07":
            (cid,) = struct.unpack("<I", fields["conn"])
            info = self._fields(bytes(data))
            info.setdefault("topic", fields.get("topic", b""))
            conns[cid] = info
        elif op == b"\x02":
            (cid,) = struct.unpack("<I", fields["conn"])
            sec, nsec = struct.unpack("<II", fields["time"])
            if cid in conns:
                yield conns[cid], sec * 1_000_000_000 + nsec, data

    @staticmethod
    def _type(info) -> str:
        pkg, _, name = info["type"].decode().partition("/")
        return f"{pkg}/msg/{name}"

    def topics(self) -> dict[str, tuple[str, int]]:
        if self._topics is None:
            counts: dict[str, list] = {}
            saved = (self.stats.read, self.stats.truncated, self.stats.bytes_skipped, list(self.stats.notes))
            for info, _, _ in self._scan():
                entry = counts.setdefault(info["topic"].decode(), [self._type(info), 0])
                entry[1] += 1
            self.stats.read, self.stats.truncated, self.stats.bytes_skipped, self.stats.notes = saved
            self._topics = {k: (v[0], v[1]) for k, v in counts.items()}
        return self._topics

    def messages(self, topics: list[str]):
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        stores: dict[str, object] = {}
        wanted = {t.encode() for t in topics}
        for info, t, raw in self._scan():
            if info["topic"] not in wanted:
                continue
            typ = self._type(info)
            if typ not in stores:
                store = get_typestore(Stores.EMPTY)
                store.register(get_types_from_msg(info["message_definition"].decode(), typ))
                stores[typ] = store
            try:
                msg = self._deserialize(stores[typ], bytes(raw), typ)
            except Exception:
                self.stats.undecodable += 1
                continue
            self.stats.read += 1
            yield info["topic"].decode(), t, msg

    @staticmethod
    def _deserialize(store, raw: bytes, typ: str):
        return store.deserialize_ros1(raw, typ)


class _McapLinear(_Ros1Linear):
    """An MCAP file read record by record, for files cut off before their summary and footer.

    The format (mcap.dev, "MCAP format specification"): after the magic, records of
    ``<opcode u8><length u64><body>``: schema (0x03), channel (0x04), message (0x05) and chunk
    (0x06, zstd or lz4) hold everything needed; the summary and footer that a cut file lacks
    only index it. ROS 2 profile (CDR messages, ``ros2msg`` schemas) only.
    """

    MAGIC = b"\x89MCAP0\r\n"

    @classmethod
    def starts_right(cls, path: Path) -> bool:
        with open(path, "rb") as f:  # the magic, then the header record (opcode 0x01)
            return f.read(9) == cls.MAGIC + b"\x01"

    def __init__(self, path: Path, stats: ReadStats):
        self.path = path
        self.stats = stats
        self._topics = None

    @staticmethod
    def _str(buf, i: int) -> tuple[str, int]:
        (n,) = struct.unpack_from("<I", buf, i)
        return bytes(buf[i + 4:i + 4 + n]).decode(), i + 4 + n

    def _walk(self, buf, top: bool):
        """(opcode, body) of each whole record; at the top level, counts the cut-off tail."""
        i, end = 0, len(buf)
        while i < end:
            if i + 9 > end or i + 9 + struct.unpack_from("<Q", buf, i + 1)[0] > end:
                if top:
                    self.stats.truncated = True
                    self.stats.bytes_skipped = end - i
                return
            (n,) = struct.unpack_from("<Q", buf, i + 1)
            yield buf[i], buf[i + 9:i + 9 + n]
            i += 9 + n

    def _scan(self):
        with open(self.path, "rb") as f:
            raw = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
        self.stats.bytes_total = len(raw)
        schemas: dict[int, tuple[str, str]] = {}
        channels: dict[int, dict[str, bytes]] = {}

        def records(buf, top):
            for op, body in self._walk(buf, top):
                if op == 0x06:  # chunk: times, sizes, crc, compression, records
                    comp, j = self._str(body, 28)
                    (size,) = struct.unpack_from("<Q", body, j)
                    data = bytes(body[j + 8:j + 8 + size])
                    (plain_size,) = struct.unpack_from("<Q", body, 16)
                    try:
                        if comp == "zstd":
                            try:
                                from compression import zstd  # Python 3.14
                            except ImportError:
                                from backports import zstd
                            data = zstd.decompress(data)
                        elif comp == "lz4":
                            import lz4.frame

                            data = lz4.frame.decompress(data)
                        elif comp:
                            raise ValueError(f"compression {comp!r}")
                    except Exception as e:
                        self.stats.truncated = True
                        self.stats.notes.append(f"a chunk did not decompress ({e})")
                        return
                    if len(data) != plain_size:
                        self.stats.notes.append("a chunk decompressed to another size than it says")
                    yield from records(memoryview(data), False)
                else:
                    yield op, body

        for op, body in records(raw[8:], True):
            if op == 0x03:
                (sid,) = struct.unpack_from("<H", body, 0)
                name, j = self._str(body, 2)
                _, j = self._str(body, j)  # encoding
                (n,) = struct.unpack_from("<I", body, j)
                schemas[sid] = (name, bytes(body[j + 4:j + 4 + n]).decode())
            elif op == 0x04:
                cid, sid = struct.unpack_from("<HH", body, 0)
                topic, j = self._str(body, 4)
                if sid in schemas:
                    name, text = schemas[sid]
                    channels[cid] = {"topic": topic.encode(), "type": name.replace("/msg/", "/").encode(),
                                     "message_definition": text.encode()}
            elif op == 0x05:
                cid, _, log_time = struct.unpack_from("<HIQ", body, 0)
                if cid in channels:
                    yield channels[cid], log_time, body[22:]

    @staticmethod
    def _deserialize(store, raw: bytes, typ: str):
        return store.deserialize_cdr(raw, typ)  # MCAP carries ROS 2 (CDR) messages
