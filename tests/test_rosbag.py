"""Tests of koopfast.robot.rosbag.read_rosbag with ROS 1 and ROS 2 bags written by rosbags."""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

kio = importlib.import_module("koopfast.robot.rosbag")

T0_NS = 1_700_000_000 * 10**9  # absolute bag times, like a real recording
W = 0.5  # rad/s, circle of radius 1 travelled at 0.5 m/s
POSE_T = 1.0 + np.arange(1001) * 0.02  # 50 Hz odometry on [1, 21] s
CMD_T = 0.505 + np.arange(211) * 0.1  # 10 Hz commands on [0.505, 21.505] s
HEADER_LAG = 0.005  # odometry header stamps lag the receive time


def _circle(t):
    t = np.asarray(t, float)
    return np.column_stack([np.sin(W * t), 1 - np.cos(W * t), W * t])


def _cmd_value(k):
    return 0.5 + 1e-3 * k, W


def _ns(t_rel: float) -> int:
    return T0_NS + round(t_rel * 1e9)


def _time(ts, ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _header(ts, ns: int, ros1: bool):
    H = ts.types["std_msgs/msg/Header"]
    if ros1:
        return H(seq=0, stamp=_time(ts, ns), frame_id="odom")
    return H(stamp=_time(ts, ns), frame_id="odom")


def _odom(ts, t_rel: float, ros1: bool):
    x, y, th = _circle([t_rel])[0]
    T = ts.types
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=Q(x=0.0, y=0.0, z=np.sin(th / 2), w=np.cos(th / 2)),
    )
    twist = T["geometry_msgs/msg/Twist"](
        linear=V3(x=0.5, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=W)
    )
    return T["nav_msgs/msg/Odometry"](
        header=_header(ts, _ns(t_rel - HEADER_LAG), ros1),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )


def _twist(ts, k: int, stamped: bool, ros1: bool, t_rel: float):
    T = ts.types
    V3 = T["geometry_msgs/msg/Vector3"]
    v, w = _cmd_value(k)
    tw = T["geometry_msgs/msg/Twist"](linear=V3(x=v, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=w))
    if not stamped:
        return tw
    return T["geometry_msgs/msg/TwistStamped"](header=_header(ts, _ns(t_rel), ros1), twist=tw)


def _write(
    path: Path,
    ros1: bool,
    *,
    stamped=False,
    mcap=False,
    pose_t=POSE_T,
    cmd_t=CMD_T,
    extra_topic=True,
):
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    cmd_type = "geometry_msgs/msg/TwistStamped" if stamped else "geometry_msgs/msg/Twist"
    if ros1:
        writer = Writer1(path)
        ser = ts.serialize_ros1
    else:
        kwargs = {}
        params = inspect.signature(Writer2).parameters
        if "version" in params:
            kwargs["version"] = 9
        if mcap:
            kwargs["storage_plugin"] = StoragePlugin.MCAP
        writer = Writer2(path, **kwargs)
        ser = ts.serialize_cdr
    events = [(_ns(t), "odom", i) for i, t in enumerate(pose_t)]
    events += [(_ns(t), "cmd", k) for k, t in enumerate(cmd_t)]
    events.sort()
    with writer:
        c_odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        c_cmd = writer.add_connection("/cmd_vel", cmd_type, typestore=ts)
        if extra_topic:
            c_str = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
            writer.write(
                c_str, T0_NS, ser(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String")
            )
        for ns, kind, i in events:
            if kind == "odom":
                msg = _odom(ts, pose_t[i], ros1)
                writer.write(c_odom, ns, ser(msg, "nav_msgs/msg/Odometry"))
            else:
                msg = _twist(ts, i, stamped, ros1, cmd_t[i])
                writer.write(c_cmd, ns, ser(msg, cmd_type))
    return path


def _check_command_ticks(traj):
    kept = np.flatnonzero((CMD_T >= POSE_T[0]) & (CMD_T <= POSE_T[-1]))
    assert len(traj) == kept.size == 200  # 0.505 ... 0.905 and 21.005 ... dropped
    assert traj.X.shape == (200, 3) and traj.U.shape == (200, 2) and traj.t.shape == (200,)
    assert traj.t0_ns == _ns(CMD_T[kept[0]])
    np.testing.assert_allclose(traj.t, CMD_T[kept] - CMD_T[kept[0]], atol=1e-9)
    expected = _circle(CMD_T[kept])
    # linear interpolation of a unit circle sampled at 50 Hz: chord error <= (W dt)^2 / 8
    np.testing.assert_allclose(traj.X[:, :2], expected[:, :2], atol=2e-5)
    np.testing.assert_allclose(traj.X[:, 2], expected[:, 2], atol=1e-9)  # unwrapped yaw
    assert traj.X[-1, 2] > 3 * np.pi
    np.testing.assert_allclose(traj.U[:, 0], [_cmd_value(k)[0] for k in kept])
    np.testing.assert_allclose(traj.U[:, 1], W)


def test_ros2_sqlite_round_trip(tmp_path):
    bag = _write(tmp_path / "bag2", ros1=False)
    traj = kio.read_rosbag(bag, "/odom", "/cmd_vel")
    _check_command_ticks(traj)
    # the metadata file and the storage file are accepted as well
    t2 = kio.read_rosbag(bag / "metadata.yaml", "/odom", "/cmd_vel")
    np.testing.assert_array_equal(t2.X, traj.X)
    db3 = next(bag.glob("*.db3"))
    t3 = kio.read_rosbag(str(db3), "/odom", "/cmd_vel")
    np.testing.assert_array_equal(t3.U, traj.U)


def test_ros2_mcap_round_trip(tmp_path):
    bag = _write(tmp_path / "bagm", ros1=False, mcap=True)
    assert list(bag.glob("*.mcap"))
    _check_command_ticks(kio.read_rosbag(bag, "/odom", "/cmd_vel"))


def test_ros1_round_trip(tmp_path):
    bag = _write(tmp_path / "run.bag", ros1=True)
    _check_command_ticks(kio.read_rosbag(bag, "/odom", "/cmd_vel"))


def test_twist_stamped_and_header_stamps(tmp_path):
    bag = _write(tmp_path / "stamped", ros1=False, stamped=True)
    traj = kio.read_rosbag(bag, "/odom", "/cmd_vel")
    _check_command_ticks(traj)
    # with header stamps the odometry is 5 ms earlier, so the interpolated pose is 5 ms later
    th = kio.read_rosbag(bag, "/odom", "/cmd_vel", use_header_stamps=True)
    kept = (CMD_T >= POSE_T[0] - HEADER_LAG) & (CMD_T <= POSE_T[-1] - HEADER_LAG)
    exp = _circle(CMD_T[kept] + HEADER_LAG)
    np.testing.assert_allclose(th.X, exp, atol=2e-5)
    assert np.abs(th.X[:, 2] - _circle(CMD_T[kept])[:, 2]).min() > 0.5 * W * HEADER_LAG


def test_uniform_grid_zero_order_hold(tmp_path):
    bag = _write(tmp_path / "grid.bag", ros1=True)
    traj = kio.read_rosbag(bag, "/odom", "/cmd_vel", dt=0.25)
    grid = 1.0 + np.arange(81) * 0.25  # from max(first pose, first cmd) to the last pose
    assert len(traj) == 81
    np.testing.assert_allclose(traj.t, grid - 1.0, atol=1e-9)
    assert traj.t0_ns == _ns(1.0)
    np.testing.assert_allclose(traj.X, _circle(grid), atol=2e-5)
    np.testing.assert_allclose(traj.X[::2], _circle(grid[::2]), atol=1e-9)  # on pose samples
    k = np.floor((grid - 0.505) / 0.1 + 1e-9).astype(int)  # latest command at or before
    np.testing.assert_allclose(traj.U[:, 0], 0.5 + 1e-3 * k)


def test_missing_and_malformed_paths(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        kio.read_rosbag(tmp_path / "nope.bag", "/odom", "/cmd_vel")
    with pytest.raises(FileNotFoundError):
        kio.read_rosbag(tmp_path / "nope", "/odom", "/cmd_vel")
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"this is not a rosbag at all" * 10)
    with pytest.raises(ValueError, match="not a valid bag"):
        kio.read_rosbag(garbage, "/odom", "/cmd_vel")
    bad_db = tmp_path / "garbage.db3"
    bad_db.write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match="not a valid bag"):
        kio.read_rosbag(bad_db, "/odom", "/cmd_vel")
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(ValueError, match="metadata.yaml"):
        kio.read_rosbag(tmp_path / "emptydir", "/odom", "/cmd_vel")
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    with pytest.raises(ValueError, match="not a bag"):
        kio.read_rosbag(txt, "/odom", "/cmd_vel")
    with pytest.raises(ValueError, match="dt"):
        kio.read_rosbag(txt, "/odom", "/cmd_vel", dt=-1.0)


def test_topic_missing_and_wrong_type(tmp_path):
    bag = _write(tmp_path / "b2", ros1=False)
    with pytest.raises(ValueError, match="not in the bag") as info:
        kio.read_rosbag(bag, "/pose", "/cmd_vel")
    msg = str(info.value)
    assert "/odom [nav_msgs/msg/Odometry]" in msg and "/chatter" in msg and "/cmd_vel" in msg
    with pytest.raises(ValueError, match="not in the bag"):
        kio.read_rosbag(bag, "/odom", "/cmd")
    with pytest.raises(ValueError, match="message type std_msgs/msg/String"):
        kio.read_rosbag(bag, "/odom", "/chatter")
    with pytest.raises(ValueError, match="expected one of nav_msgs/msg/Odometry"):
        kio.read_rosbag(bag, "/cmd_vel", "/cmd_vel")


def test_too_few_samples(tmp_path):
    one = _write(tmp_path / "one.bag", ros1=True, pose_t=POSE_T[:1], cmd_t=CMD_T[:5])
    with pytest.raises(ValueError, match="at least 2"):
        kio.read_rosbag(one, "/odom", "/cmd_vel")
    # commands only before the first pose: nothing left
    early = _write(tmp_path / "early.bag", ros1=True, pose_t=POSE_T[:50], cmd_t=CMD_T[:4])
    with pytest.raises(ValueError, match="at least 2"):
        kio.read_rosbag(early, "/odom", "/cmd_vel")
    # ... but a uniform grid with held commands still works from the first pose on
    traj = kio.read_rosbag(early, "/odom", "/cmd_vel", dt=0.1)
    assert len(traj) == 10
    np.testing.assert_allclose(traj.U[:, 0], 0.5 + 3e-3)


def test_helpful_import_error_without_rosbags(monkeypatch, tmp_path):
    for mod in ("rosbags.highlevel", "rosbags.typesys"):
        monkeypatch.setitem(sys.modules, mod, None)
    with pytest.raises(ImportError, match=r"pip install koopfast\[rosbag\]"):
        kio.read_rosbag(tmp_path / "x.bag", "/odom", "/cmd_vel")
