"""Reading robot trajectories from ROS 1 / ROS 2 bags.

Requires the optional ``rosbags`` package (``pip install 'koopfast[rosbag]'``), imported
lazily so that the rest of koopfast works without it. The path checks run before that import,
so a missing path, a directory without ``metadata.yaml`` or a file that is not a bag give the
same error with or without rosbags.

What :func:`read_rosbag` guarantees: it returns a trajectory only if it read, on the pose and
the command topic, exactly as many messages as the bag's own count lists (per topic), all
decoded, with receive times inside the bag's recorded time range, finite values and unit
quaternions; otherwise it raises. Every error is a :class:`BagError`, hence a
:class:`koopfast.KoopfastError` (and a ``ValueError``): one ``except koopfast.KoopfastError``
catches all of them, whether rosbags is installed or not.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._core import KoopfastError

__all__ = [
    "BagCorruptError",
    "BagError",
    "BagIncompleteError",
    "BagNotFoundError",
    "BagTrajectory",
    "RosbagsNotInstalledError",
    "read_rosbag",
]

POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
CMD_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")

# leading bytes of each storage format
MAGIC = {
    ".bag": (b"#ROSBAG V", "ROS 1 bag"),
    ".db3": (b"SQLite format 3\x00", "ROS 2 sqlite3 storage file"),
    ".mcap": (b"\x89MCAP0\r\n", "MCAP file"),
}
# an orientation further than this from a unit quaternion is rejected (yaw is undefined for
# a zero quaternion, and a damaged payload rarely keeps the norm)
QUATERNION_NORM_TOL = 1e-2
# largest uniform grid read_rosbag builds (about 0.6 GB of output); a larger one comes from a
# far-off timestamp or a dt far below the sensor rates
MAX_GRID_SAMPLES = 10_000_000


class BagError(KoopfastError):
    """A bag cannot be read as a koopfast trajectory (a ``KoopfastError``, so a ``ValueError``)."""


class BagNotFoundError(BagError, FileNotFoundError):
    """The bag path does not exist (also a ``FileNotFoundError``)."""


class BagCorruptError(BagError):
    """The file is not a valid bag of its format, or its records or messages cannot be decoded,
    or messages lie outside the time range the bag records for itself."""


class BagIncompleteError(BagCorruptError):
    """The number of messages read on a topic differs from the bag's own count of them.

    Attributes
    ----------
    path : str
        The bag read.
    counts : dict[str, tuple[int, int]]
        ``topic -> (read, expected)`` for every requested topic whose count differs.
    source : str
        Where the expected counts come from (``metadata.yaml``, the MCAP summary, ...).
    topic, read, expected
        The first entry of ``counts``.
    """

    def __init__(self, path: str, counts: dict[str, tuple[int, int]], source: str) -> None:
        self.path = path
        self.counts = dict(counts)
        self.source = source
        self.topic, (self.read, self.expected) = next(iter(self.counts.items()))
        parts = "; ".join(
            f"{t!r}: read {r} of the {e} messages listed in {source}"
            for t, (r, e) in self.counts.items()
        )
        super().__init__(
            f"bag {path!r} is damaged, {parts}. A partial or inconsistent read is refused: "
            "reindex or repair the bag (e.g. 'rosbag reindex', 'ros2 bag reindex') to read "
            "what is left"
        )

    def __reduce__(self):
        # Rebuilt from the constructor's own arguments (the default would pass the message as
        # ``path`` and fail), so the error crosses process pools.
        return (type(self), (self.path, self.counts, self.source))


class RosbagsNotInstalledError(BagError, ImportError):
    """The optional ``rosbags`` package is missing (also an ``ImportError``)."""


@dataclass(frozen=True, eq=False)
class BagTrajectory:
    """A trajectory read from a bag, ready for ``fit(X, U)``.

    Attributes
    ----------
    t : ndarray, shape (T,)
        Sample times [s] relative to ``t0_ns``.
    X : ndarray, shape (T, 3)
        Poses ``(x, y, yaw)`` at the sample times, yaw unwrapped (continuous).
    U : ndarray, shape (T, 2)
        Commands ``(linear.x, angular.z)``; ``U[k]`` is the command in force from ``t[k]``.
    t0_ns : int
        Absolute time [ns] of ``t = 0`` (first returned sample).
    """

    t: np.ndarray
    X: np.ndarray
    U: np.ndarray
    t0_ns: int = 0

    def __len__(self) -> int:
        return int(self.t.size)


def _import_rosbags() -> tuple[Any, Any, Any]:
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError as err:
        raise RosbagsNotInstalledError(
            "reading bags needs the optional 'rosbags' package: "
            f"pip install 'koopfast[rosbag]' ({err})"
        ) from err
    return AnyReader, AnyReaderError, get_typestore(Stores.ROS2_HUMBLE)


def _check_magic(p: Path) -> None:
    magic, what = MAGIC[p.suffix]
    try:
        with p.open("rb") as f:
            head = f.read(len(magic))
    except OSError as err:
        raise BagError(f"cannot open {str(p)!r}: {err.strerror or err}") from err
    if not head:
        raise BagCorruptError(f"{str(p)!r} is empty: not a valid bag ({what})")
    if head != magic:
        raise BagCorruptError(
            f"{str(p)!r} is not a valid bag: a {what} starts with {magic!r}, this file with "
            f"{head!r}"
        )


def _resolve(path: str | Path) -> tuple[Path, str]:
    """The path to hand to rosbags and its kind ("ros1", "dir", ".db3", ".mcap"), checked
    without rosbags: existence, metadata.yaml of a directory, suffix and magic bytes."""
    p = Path(path)
    if not p.exists():
        raise BagNotFoundError(f"bag not found: {str(p)!r}")
    if p.is_file() and p.name == "metadata.yaml":
        p = p.parent
    elif p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").is_file():
        _check_magic(p)
        p = p.parent  # the enclosing bag directory carries the metadata
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise BagError(f"{str(p)!r} is a directory without metadata.yaml: not a ROS 2 bag")
        for storage in sorted(p.iterdir()):
            if storage.suffix in (".db3", ".mcap") and storage.is_file():
                _check_magic(storage)
        return p, "dir"
    if p.suffix in MAGIC:
        _check_magic(p)
        return p, "ros1" if p.suffix == ".bag" else p.suffix
    raise BagError(
        f"{str(p)!r} is not a bag: expected a ROS 1 '.bag' file or a ROS 2 bag "
        "(directory with metadata.yaml, '.db3' or '.mcap')"
    )


def _count_source(kind: str) -> str:
    return {
        "ros1": "the bag's index (chunk info records)",
        "dir": "metadata.yaml",
        ".mcap": "the MCAP summary",
        ".db3": "the metadata table embedded in the .db3 file",
    }[kind]


def _embedded_db3_counts(p: Path) -> dict[str, int] | None:
    """Per-topic counts from the metadata a rosbag2 writer stores in the database itself
    (``metadata`` table, rosbag2 Iron and later, rosbags); None where there is none or it
    covers several files (a split bag), so that the .db3's own row count is all there is."""
    import sqlite3

    try:
        con = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro&immutable=1", uri=True)
    except sqlite3.Error as err:
        raise BagCorruptError(f"cannot open {str(p)!r}: {err}") from err
    try:
        row = con.execute("SELECT metadata FROM metadata ORDER BY id DESC LIMIT 1").fetchone()
    except sqlite3.Error:
        return None  # no metadata table: an older rosbag2 (Humble) file
    finally:
        con.close()
    if row is None:
        return None
    try:
        from ruamel.yaml import YAML  # a dependency of rosbags
    except ImportError:  # pragma: no cover - rosbags needs it
        return None
    try:
        meta = YAML(typ="safe").load(row[0])
        meta = meta.get("rosbag2_bagfile_information", meta)
        if len(meta.get("relative_file_paths") or []) > 1:
            return None
        counts: dict[str, int] = {}
        for entry in meta["topics_with_message_count"]:
            name = entry["topic_metadata"]["name"]
            counts[name] = counts.get(name, 0) + int(entry["message_count"])
    except Exception as err:  # damaged YAML surfaces as assorted errors
        raise BagCorruptError(
            f"bag {str(p)!r}: the metadata embedded in the file cannot be parsed "
            f"({type(err).__name__}: {err})"
        ) from err
    return counts


def _stamp_ns(msg: Any) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _pose_of(msg: Any, msgtype: str) -> tuple[float, ...]:
    """``(x, y, qx, qy, qz, qw)`` of a pose message."""
    pose = msg.pose.pose if msgtype != "geometry_msgs/msg/PoseStamped" else msg.pose
    q = pose.orientation
    return (
        float(pose.position.x),
        float(pose.position.y),
        float(q.x),
        float(q.y),
        float(q.z),
        float(q.w),
    )


def _cmd_of(msg: Any, msgtype: str) -> tuple[float, float]:
    tw = msg.twist if msgtype == "geometry_msgs/msg/TwistStamped" else msg
    return float(tw.linear.x), float(tw.angular.z)


def _yaw(q: np.ndarray) -> np.ndarray:
    """ZYX yaw of quaternions ``(qx, qy, qz, qw)`` (n, 4); w^2+x^2-y^2-z^2 is 1-2(y^2+z^2) on
    unit quaternions and keeps the yaw right on slightly unnormalized ones."""
    x, y, z, w = q.T
    return np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def _connections(reader: Any, topic: str, allowed: tuple[str, ...], role: str) -> list[Any]:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        available = ", ".join(
            f"{name} [{info.msgtype}]" for name, info in sorted(reader.topics.items())
        )
        raise BagError(
            f"{role} topic {topic!r} not in the bag; available topics: {available or 'none'}"
        )
    bad = sorted({c.msgtype for c in conns if c.msgtype not in allowed})
    if bad:
        raise BagError(
            f"{role} topic {topic!r} has message type {', '.join(bad)}; "
            f"expected one of {', '.join(allowed)}"
        )
    return conns


def _sorted_unique(t: np.ndarray, *cols: np.ndarray) -> tuple[np.ndarray, ...]:
    order = np.argsort(t, kind="stable")
    t = t[order]
    cols = tuple(c[order] for c in cols)
    # keep the last message of equal timestamps
    keep = np.append(t[1:] != t[:-1], True)
    return (t[keep], *(c[keep] for c in cols))


def _check_values(
    bag: Path, role: str, topic: str, t: list[int], bad: np.ndarray, what: str
) -> None:
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise BagError(
            f"bag {str(bag)!r}: {int(bad.sum())} of {bad.size} messages on {role} topic "
            f"{topic!r} have {what} (first at {t[first]} ns)"
        )


def read_rosbag(
    path: str | Path,
    pose_topic: str = "/odom",
    cmd_topic: str = "/cmd_vel",
    dt: float | None = None,
    *,
    use_header_stamps: bool = False,
) -> BagTrajectory:
    """Read poses and velocity commands from a ROS 1 or ROS 2 bag.

    Parameters
    ----------
    path : str or Path
        ROS 1 ``.bag`` file, or ROS 2 bag directory (with ``metadata.yaml``), or its
        ``metadata.yaml``, or a ``.db3`` / ``.mcap`` storage file (read through its directory
        when that has a ``metadata.yaml``).
    pose_topic : str, default "/odom"
        Topic of ``nav_msgs/msg/Odometry`` (also ``geometry_msgs/msg/PoseStamped`` and
        ``PoseWithCovarianceStamped``); yaw is taken from the quaternion and unwrapped.
    cmd_topic : str, default "/cmd_vel"
        Topic of ``geometry_msgs/msg/Twist`` or ``TwistStamped``; ``(linear.x, angular.z)``.
    dt : float, optional
        If None, sample on the command ticks: the pose is interpolated linearly at each
        command's timestamp, and commands before the first or after the last pose are
        dropped. If given, sample on the uniform grid ``t_start + k dt`` from the first
        instant where both a pose and a command exist up to the last pose, with the
        commands held (zero-order hold: the latest command at or before each grid time).
    use_header_stamps : bool, default False
        Use the messages' header stamps instead of the bag's receive times (messages
        without a header, e.g. ``Twist``, always use the receive time).

    Returns
    -------
    BagTrajectory
        ``t`` (T,) [s], ``X`` (T, 3), ``U`` (T, 2), ``t0_ns``.

    Raises
    ------
    BagError (a ``koopfast.KoopfastError``, so a ``ValueError``), or a subclass:

    BagNotFoundError (also a ``FileNotFoundError``)
        The path does not exist.
    BagCorruptError
        The file does not start like a bag of its format (checked before importing rosbags),
        its records or messages cannot be decoded, or receive times lie outside the time
        range the bag records for itself.
    BagIncompleteError (a ``BagCorruptError``)
        The messages read on the pose or command topic differ in number from the bag's own
        count of them (ROS 1: the chunk info records of the index; ROS 2 directory:
        ``metadata.yaml``; lone ``.mcap``: its summary; lone ``.db3``: the metadata table
        embedded by rosbag2 Iron and later). A short read is an error, not a warning: the
        lost messages are anywhere in the recording, and the gaps would be bridged by pose
        interpolation and held commands into training pairs that look valid.
    RosbagsNotInstalledError (also an ``ImportError``)
        ``rosbags`` is not installed (raised only once the path checks passed).
    BagError
        A directory without ``metadata.yaml``, a file that is not a bag, a topic absent (the
        message lists the available topics), a wrong message type, non-finite poses or
        commands, an orientation that is not a unit quaternion, fewer than 2 samples, a
        ``dt`` that is not positive or a grid of more than ``MAX_GRID_SAMPLES`` samples.

    Notes
    -----
    The formats carry no checksums over message payloads (ROS 1, sqlite3, and MCAP files
    written without chunk CRCs; rosbags checks the CRCs where present), so a damaged byte
    that still decodes to a finite, plausible value cannot be detected here. A lone ``.db3``
    without the embedded metadata (rosbag2 before Iron, or one file of a split bag) and a lone
    ``.mcap`` without a summary section (an unfinished recording) carry no count of their own
    to check against: they are read as they are.
    """
    if dt is not None and (
        isinstance(dt, bool) or not isinstance(dt, (int, float, np.integer, np.floating))
    ):
        raise TypeError(f"dt must be a number of seconds, got {dt!r}")
    if dt is not None and (not np.isfinite(dt) or dt <= 0):
        raise BagError(f"dt must be a positive number, got {dt!r}")
    bag, kind = _resolve(path)
    AnyReader, AnyReaderError, default_store = _import_rosbags()

    pt: list[int] = []
    pv: list[tuple[float, ...]] = []
    ct: list[int] = []
    cv: list[tuple[float, float]] = []
    read = {pose_topic: 0, cmd_topic: 0}
    try:
        with AnyReader([bag], default_typestore=default_store) as reader:
            pconns = _connections(reader, pose_topic, POSE_TYPES, "pose")
            cconns = _connections(reader, cmd_topic, CMD_TYPES, "command")
            topics = reader.topics
            expected = {name: int(topics[name].msgcount) for name in read}
            t_lo, t_hi = int(reader.start_time), int(reader.end_time)
            pids = {id(c) for c in pconns}
            cids = {id(c) for c in cconns}
            for conn, stamp, raw in reader.messages(connections=[*pconns, *cconns]):
                if id(conn) not in pids and id(conn) not in cids:
                    continue  # attributed to another connection: shows up as a shortfall
                if not t_lo <= stamp < t_hi:
                    raise BagCorruptError(
                        f"bag {str(bag)!r}: a message on {conn.topic!r} has receive time "
                        f"{stamp} ns, outside the bag's recorded range [{t_lo}, {t_hi}) ns"
                    )
                read[conn.topic] += 1
                msg = reader.deserialize(raw, conn.msgtype)
                if id(conn) in pids:
                    pt.append(_stamp_ns(msg) if use_header_stamps else int(stamp))
                    pv.append(_pose_of(msg, conn.msgtype))
                else:
                    stamped = conn.msgtype == "geometry_msgs/msg/TwistStamped"
                    ct.append(_stamp_ns(msg) if use_header_stamps and stamped else int(stamp))
                    cv.append(_cmd_of(msg, conn.msgtype))
    except BagError:
        raise
    except AnyReaderError as err:
        raise BagCorruptError(f"cannot read bag {str(bag)!r} (not a valid bag?): {err}") from None
    except Exception as err:  # damaged storage files surface as assorted errors
        raise BagCorruptError(
            f"cannot read bag {str(bag)!r} (not a valid bag?): {type(err).__name__}: {err}"
        ) from err

    if kind == ".db3":
        # rosbags counts a lone .db3 from its own rows: compare with the embedded metadata
        embedded = _embedded_db3_counts(bag)
        expected = {} if embedded is None else {n: embedded.get(n, 0) for n in read}
    mismatch = {n: (read[n], expected[n]) for n in read if n in expected and read[n] != expected[n]}
    if mismatch:
        raise BagIncompleteError(str(bag), mismatch, _count_source(kind))

    if len(pt) < 2:
        raise BagError(f"pose topic {pose_topic!r} has {len(pt)} message(s); need at least 2")
    if not ct:
        raise BagError(f"command topic {cmd_topic!r} has no messages")

    Praw = np.asarray(pv, dtype=float)
    C = np.asarray(cv, dtype=float)
    finite = np.isfinite(Praw).all(axis=1)
    _check_values(bag, "pose", pose_topic, pt, ~finite, "a non-finite position or orientation")
    with np.errstate(over="ignore", invalid="ignore"):  # huge values: norm inf, rejected
        qnorm = np.linalg.norm(Praw[:, 2:], axis=1)
    _check_values(
        bag,
        "pose",
        pose_topic,
        pt,
        np.abs(qnorm - 1.0) > QUATERNION_NORM_TOL,
        f"an orientation that is not a unit quaternion (|norm - 1| > {QUATERNION_NORM_TOL})",
    )
    _check_values(bag, "command", cmd_topic, ct, ~np.isfinite(C).all(axis=1), "non-finite values")

    P = np.column_stack([Praw[:, 0], Praw[:, 1], _yaw(Praw[:, 2:])])
    tp, P = _sorted_unique(np.asarray(pt, dtype=np.int64), P)
    tc, C = _sorted_unique(np.asarray(ct, dtype=np.int64), C)
    if tp.size < 2:
        raise BagError(f"pose topic {pose_topic!r} has fewer than 2 distinct timestamps")
    P[:, 2] = np.unwrap(P[:, 2])

    if dt is None:
        keep = (tc >= tp[0]) & (tc <= tp[-1])
        ts = tc[keep]
        U = C[keep]
    else:
        start = max(int(tp[0]), int(tc[0]))
        span = (int(tp[-1]) - start) * 1e-9
        n = int(np.floor(span / dt + 1e-9)) + 1 if span >= 0 else 0
        if n > MAX_GRID_SAMPLES:
            raise BagError(
                f"dt = {dt!r} s over the {span:.6g} s where both poses and commands exist "
                f"gives {n} samples, more than {MAX_GRID_SAMPLES}; use a larger dt"
            )
        ts = start + np.round(np.arange(n) * dt * 1e9).astype(np.int64)
        idx = np.searchsorted(tc, ts, side="right") - 1
        U = C[idx] if n else np.empty((0, 2))
    if ts.size < 2:
        raise BagError(
            f"only {ts.size} sample(s) where both poses and commands exist; need at least 2"
        )
    t0 = int(ts[0])
    rel = (ts - t0).astype(float) * 1e-9
    tpr = (tp - t0).astype(float) * 1e-9
    X = np.column_stack([np.interp(rel, tpr, P[:, j]) for j in range(3)])
    return BagTrajectory(t=rel, X=X, U=np.ascontiguousarray(U), t0_ns=t0)
