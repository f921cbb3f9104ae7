"""Reading robot trajectories from ROS 1 / ROS 2 bags.

Requires the optional ``rosbags`` package (``pip install koopfast[rosbag]``), imported
lazily so that the rest of koopfast works without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["BagError", "BagTrajectory", "read_rosbag"]

POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
CMD_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")


class BagError(ValueError):
    """A bag cannot be read as a koopfast trajectory."""


class BagNotFoundError(BagError, FileNotFoundError):
    """The bag path does not exist (both a ``ValueError`` and a ``FileNotFoundError``)."""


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
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading bags needs the optional 'rosbags' package: pip install koopfast[rosbag]"
        ) from err
    return AnyReader, AnyReaderError, get_typestore(Stores.ROS2_HUMBLE)


def _resolve(path: str | Path) -> Path:
    p = Path(path)
    if not p.exists():
        raise BagNotFoundError(f"bag not found: {str(p)!r}")
    if p.is_file() and p.name == "metadata.yaml":
        return p.parent
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise BagError(f"{str(p)!r} is a directory without metadata.yaml: not a ROS 2 bag")
        return p
    if p.suffix in (".db3", ".mcap"):
        # prefer the enclosing bag directory (it carries the metadata)
        if (p.parent / "metadata.yaml").is_file():
            return p.parent
        return p
    if p.suffix == ".bag":
        return p
    raise BagError(
        f"{str(p)!r} is not a bag: expected a ROS 1 '.bag' file or a ROS 2 bag "
        "(directory with metadata.yaml, '.db3' or '.mcap')"
    )


def _yaw(q: Any) -> float:
    return float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))


def _stamp_ns(msg: Any) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _pose_of(msg: Any, msgtype: str) -> tuple[float, float, float]:
    pose = msg.pose.pose if msgtype != "geometry_msgs/msg/PoseStamped" else msg.pose
    return float(pose.position.x), float(pose.position.y), _yaw(pose.orientation)


def _cmd_of(msg: Any, msgtype: str) -> tuple[float, float]:
    tw = msg.twist if msgtype == "geometry_msgs/msg/TwistStamped" else msg
    return float(tw.linear.x), float(tw.angular.z)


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
        ``metadata.yaml``, or a ``.db3`` / ``.mcap`` storage file.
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
    ImportError
        ``rosbags`` is not installed.
    BagError (a ValueError)
        Missing path (:class:`BagNotFoundError`, also a ``FileNotFoundError``), not a
        bag or unreadable, topic absent (the message lists the available topics), wrong
        message type, or fewer than 2 samples.
    """
    if dt is not None and (not np.isfinite(dt) or dt <= 0):
        raise BagError(f"dt must be a positive number, got {dt!r}")
    AnyReader, AnyReaderError, default_store = _import_rosbags()
    bag = _resolve(path)

    pt: list[int] = []
    pv: list[tuple[float, float, float]] = []
    ct: list[int] = []
    cv: list[tuple[float, float]] = []
    try:
        with AnyReader([bag], default_typestore=default_store) as reader:
            pconns = _connections(reader, pose_topic, POSE_TYPES, "pose")
            cconns = _connections(reader, cmd_topic, CMD_TYPES, "command")
            pids = {id(c) for c in pconns}
            for conn, stamp, raw in reader.messages(connections=[*pconns, *cconns]):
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
        raise BagError(f"cannot read bag {str(bag)!r} (not a valid bag?): {err}") from None
    except Exception as err:  # corrupt storage files surface as assorted errors
        raise BagError(
            f"cannot read bag {str(bag)!r} (not a valid bag?): {type(err).__name__}: {err}"
        ) from err

    if len(pt) < 2:
        raise BagError(f"pose topic {pose_topic!r} has {len(pt)} message(s); need at least 2")
    if not ct:
        raise BagError(f"command topic {cmd_topic!r} has no messages")

    tp, P = _sorted_unique(np.asarray(pt, dtype=np.int64), np.asarray(pv, dtype=float))
    tc, C = _sorted_unique(np.asarray(ct, dtype=np.int64), np.asarray(cv, dtype=float))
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
