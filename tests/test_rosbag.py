"""Tests of koopfast.robot.rosbag.read_rosbag with ROS 1 and ROS 2 bags written by rosbags,
intact and damaged, and of its path errors with rosbags hidden."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import shutil
import sqlite3
import struct
import sys
import warnings
from pathlib import Path

import koopfast as kf
import numpy as np
import pytest

kio = importlib.import_module("koopfast.robot.rosbag")
needs_rosbags = pytest.mark.skipif(
    importlib.util.find_spec("rosbags") is None, reason="rosbags is not installed"
)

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


def _odom(ts, t_rel: float, ros1: bool, bad: dict | None = None):
    """Odometry on the circle at t_rel; ``bad`` overrides "position" (x, y), "q" (x, y, z, w)
    or "stamp_s" (the header stamp)."""
    bad = bad or {}
    x, y, th = _circle([t_rel])[0]
    x, y = bad.get("position", (x, y))
    qx, qy, qz, qw = bad.get("q", (0.0, 0.0, np.sin(th / 2), np.cos(th / 2)))
    T = ts.types
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=Q(x=qx, y=qy, z=qz, w=qw),
    )
    twist = T["geometry_msgs/msg/Twist"](
        linear=V3(x=0.5, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=W)
    )
    return T["nav_msgs/msg/Odometry"](
        header=_header(ts, _ns(bad.get("stamp_s", t_rel - HEADER_LAG)), ros1),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )


def _twist(ts, k: int, stamped: bool, ros1: bool, t_rel: float, bad_v=None):
    T = ts.types
    V3 = T["geometry_msgs/msg/Vector3"]
    v, w = _cmd_value(k)
    v = v if bad_v is None else bad_v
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
    bad_odom: dict[int, dict] | None = None,
    bad_cmd: dict[int, float] | None = None,
):
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    bad_odom, bad_cmd = bad_odom or {}, bad_cmd or {}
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
                msg = _odom(ts, pose_t[i], ros1, bad_odom.get(i))
                writer.write(c_odom, ns, ser(msg, "nav_msgs/msg/Odometry"))
            else:
                msg = _twist(ts, i, stamped, ros1, cmd_t[i], bad_cmd.get(i))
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


@needs_rosbags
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


@needs_rosbags
def test_ros2_mcap_round_trip(tmp_path):
    bag = _write(tmp_path / "bagm", ros1=False, mcap=True)
    assert list(bag.glob("*.mcap"))
    _check_command_ticks(kio.read_rosbag(bag, "/odom", "/cmd_vel"))


@needs_rosbags
def test_ros1_round_trip(tmp_path):
    bag = _write(tmp_path / "run.bag", ros1=True)
    _check_command_ticks(kio.read_rosbag(bag, "/odom", "/cmd_vel"))


@needs_rosbags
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


@needs_rosbags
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


@needs_rosbags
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


@needs_rosbags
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


# --- the error family -----------------------------------------------------------------------


def test_every_bag_error_is_a_koopfast_error():
    for cls in (
        kio.BagError,
        kio.BagNotFoundError,
        kio.BagCorruptError,
        kio.BagIncompleteError,
        kio.RosbagsNotInstalledError,
    ):
        assert issubclass(cls, kio.BagError) and issubclass(cls, kf.KoopfastError)
        assert issubclass(cls, ValueError)
    assert issubclass(kio.BagNotFoundError, FileNotFoundError)
    assert issubclass(kio.RosbagsNotInstalledError, ImportError)
    assert issubclass(kio.BagIncompleteError, kio.BagCorruptError)


# --- without rosbags: the path checks come first --------------------------------------------


@pytest.fixture
def no_rosbags(monkeypatch):
    """Make every ``import rosbags...`` fail, as in an environment without the package."""
    for name in [m for m in sys.modules if m == "rosbags" or m.startswith("rosbags.")]:
        monkeypatch.delitem(sys.modules, name)
    for name in ("rosbags", "rosbags.highlevel", "rosbags.typesys"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError):
        importlib.import_module("rosbags.highlevel")


def _path_error_cases(tmp_path: Path) -> list[tuple[Path, type, str]]:
    (tmp_path / "emptydir").mkdir()
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "garbage.bag").write_bytes(b"this is not a rosbag at all" * 10)
    (tmp_path / "zeros.db3").write_bytes(b"\x00" * 100)
    (tmp_path / "empty.mcap").write_bytes(b"")
    badm = tmp_path / "badm"
    badm.mkdir()
    (badm / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (badm / "badm.mcap").write_bytes(b"\x89MCAP1\r\n" + b"\x00" * 64)
    return [
        (tmp_path / "nope.bag", kio.BagNotFoundError, "not found"),
        (tmp_path / "nope", kio.BagNotFoundError, "not found"),
        (tmp_path / "emptydir", kio.BagError, "without metadata.yaml"),
        (tmp_path / "notes.txt", kio.BagError, "not a bag"),
        (tmp_path / "garbage.bag", kio.BagCorruptError, "not a valid bag"),
        (tmp_path / "zeros.db3", kio.BagCorruptError, "not a valid bag"),
        (tmp_path / "empty.mcap", kio.BagCorruptError, "is empty"),
        (badm, kio.BagCorruptError, "badm.mcap' is not a valid bag"),
    ]


def test_path_errors_without_rosbags(tmp_path, no_rosbags):
    for path, cls, match in _path_error_cases(tmp_path):
        with pytest.raises(cls, match=match) as info:
            kio.read_rosbag(path)
        assert type(info.value) is cls, path
        assert not isinstance(info.value, ImportError)
        assert str(path) in str(info.value)


@needs_rosbags
def test_path_errors_are_the_same_with_rosbags(tmp_path):
    for path, cls, match in _path_error_cases(tmp_path):
        with pytest.raises(cls, match=match) as info:
            kio.read_rosbag(path)
        assert type(info.value) is cls, path


def test_missing_rosbags_after_the_path_checks(tmp_path, no_rosbags):
    bag1 = tmp_path / "ok.bag"
    bag1.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)  # passes the checks made without rosbags
    bag2 = tmp_path / "ok2"
    bag2.mkdir()
    (bag2 / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    for path in (bag1, bag2, bag2 / "metadata.yaml"):
        with pytest.raises(kio.RosbagsNotInstalledError, match=r"pip install 'koopfast\[rosbag\]'"):
            kio.read_rosbag(path)
    with pytest.raises(kf.KoopfastError):
        kio.read_rosbag(bag1)
    with pytest.raises(ImportError):
        kio.read_rosbag(bag1)


# --- damaged bags -----------------------------------------------------------------------------

FORMATS = ("ros1", "sqlite3", "mcap", "db3_alone", "mcap_alone")


def _storage(bag: Path) -> Path:
    return bag if bag.is_file() else next(x for x in bag.iterdir() if x.suffix in (".db3", ".mcap"))


@pytest.fixture(scope="module")
def intact(tmp_path_factory):
    """format -> (bag path, its trajectory read intact); "*_alone" are the storage files of
    the ROS 2 bags copied without their metadata.yaml."""
    if importlib.util.find_spec("rosbags") is None:
        pytest.skip("rosbags is not installed")
    root = tmp_path_factory.mktemp("intact")
    bags = {
        "ros1": _write(root / "r1.bag", ros1=True),
        "sqlite3": _write(root / "sq", ros1=False),
        "mcap": _write(root / "mc", ros1=False, mcap=True),
    }
    for fmt, src in (("db3_alone", "sqlite3"), ("mcap_alone", "mcap")):
        (root / fmt).mkdir()
        bags[fmt] = Path(shutil.copy(_storage(bags[src]), root / fmt))
    return {fmt: (bag, kio.read_rosbag(bag)) for fmt, bag in bags.items()}


def _copy(bag: Path, dst: Path) -> Path:
    """A copy of the bag in the empty directory dst (the storage file alone stays alone)."""
    dst.mkdir()
    if bag.is_dir():
        return Path(shutil.copytree(bag, dst / bag.name))
    return Path(shutil.copy(bag, dst / bag.name))


def _damage(path: Path, fraction: float, nbytes: int, seed: int) -> None:
    data = bytearray(path.read_bytes())
    start = min(int(fraction * len(data)), len(data) - nbytes)
    data[start : start + nbytes] = np.random.default_rng(seed).bytes(nbytes)
    path.write_bytes(bytes(data))


POSITIONS = {"header": 0.0, "quarter": 0.25, "middle": 0.5, "three_quarters": 0.75, "end": 1.0}
DOCUMENTED = (kio.BagError, kio.BagCorruptError, kio.BagIncompleteError)


@needs_rosbags
@pytest.mark.parametrize("nbytes", [16, 2000])
@pytest.mark.parametrize("where", list(POSITIONS))
@pytest.mark.parametrize("fmt", FORMATS)
def test_damaged_bag_errors_or_reads_in_full(intact, tmp_path, fmt, where, nbytes):
    bag, full = intact[fmt]
    copy = _copy(bag, tmp_path / "c")
    seed = 1000 * FORMATS.index(fmt) + 10 * list(POSITIONS).index(where) + nbytes
    _damage(_storage(copy), POSITIONS[where], nbytes, seed)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning would be a silent fallback here
        try:
            traj = kio.read_rosbag(copy)
        except kf.KoopfastError as err:
            assert type(err) in DOCUMENTED, repr(err)
            assert str(copy) in str(err)
            if where == "header":  # magic bytes, checked before rosbags reads anything
                assert type(err) is kio.BagCorruptError and "not a valid bag" in str(err)
            return
    # the damage missed everything read: never a short trajectory
    assert len(traj) == len(full)
    np.testing.assert_array_equal(traj.t, full.t)
    assert np.isfinite(traj.X).all() and np.isfinite(traj.U).all()


@needs_rosbags
def test_reproducer_mcap_with_2000_damaged_bytes(intact, tmp_path):
    """Issue 9: 2,000 damaged bytes in the middle of an MCAP bag gave 104 of 199 samples.
    Random bytes there either break a record (a decode error) or make rosbags skip records
    silently (a shortfall): over 8 draws, every read fails, and the shortfalls are reported."""
    bag, _ = intact["mcap"]
    incomplete = 0
    for seed in range(8):
        copy = _copy(bag, tmp_path / f"c{seed}")
        _damage(_storage(copy), 0.5, 2000, seed)
        with pytest.raises(kio.BagCorruptError) as info:
            kio.read_rosbag(copy)
        err = info.value
        assert str(copy) in str(err)
        if isinstance(err, kio.BagIncompleteError):
            incomplete += 1
            assert err.path == str(copy) and err.source == "metadata.yaml"
            assert err.counts and set(err.counts) <= {"/odom", "/cmd_vel"}
            assert err.counts[err.topic] == (err.read, err.expected)
            for topic, (read, expected) in err.counts.items():
                assert read < expected == {"/odom": 1001, "/cmd_vel": 211}[topic]
                assert f"{topic!r}: read {read} of the {expected} messages listed in" in str(err)
    assert incomplete > 0


def _skip_mcap_message(path: Path, channel: int, ns: int) -> None:
    """Change the opcode of one message record inside a chunk: rosbags skips the record."""
    data = bytearray(path.read_bytes())
    at = data.find(struct.pack("<HIQQ", channel, 0, ns, ns))
    assert at > 9 and data[at - 9] == 0x05
    data[at - 9] = 0x0A
    path.write_bytes(bytes(data))


@needs_rosbags
@pytest.mark.parametrize(
    ("fmt", "source"), [("mcap", "metadata.yaml"), ("mcap_alone", "the MCAP summary")]
)
def test_one_message_lost_in_mcap(intact, tmp_path, fmt, source):
    bag, _ = intact[fmt]
    copy = _copy(bag, tmp_path / "c")
    _skip_mcap_message(_storage(copy), 1, _ns(POSE_T[500]))  # /odom is channel 1
    with pytest.raises(kio.BagIncompleteError) as info:
        kio.read_rosbag(copy)
    assert info.value.counts == {"/odom": (1000, 1001)} and info.value.source == source
    assert f"{str(copy)!r} is damaged, '/odom': read 1000 of the 1001 messages" in str(info.value)


@needs_rosbags
def test_one_message_lost_in_ros1(intact, tmp_path):
    from rosbags.rosbag1 import Reader

    bag, _ = intact["ros1"]
    copy = _copy(bag, tmp_path / "c")
    with Reader(bag) as reader:
        ids = {c.topic: c.id for c in reader.connections}
    # re-attribute one /odom record to /chatter: its index entry still counts it as /odom
    ns = _ns(POSE_T[500])
    time = b"\x0d\x00\x00\x00time=" + struct.pack("<II", ns // 10**9, ns % 10**9)
    field = b"conn=" + struct.pack("<I", ids["/odom"]) + time
    data = copy.read_bytes()
    assert data.count(field) == 1
    copy.write_bytes(data.replace(field, b"conn=" + struct.pack("<I", ids["/chatter"]) + time))
    with pytest.raises(kio.BagIncompleteError) as info:
        kio.read_rosbag(copy)
    assert info.value.counts == {"/odom": (1000, 1001)}
    assert info.value.source == "the bag's index (chunk info records)"


def _delete_odom_row(db3: Path, k: int) -> None:
    con = sqlite3.connect(db3)
    con.execute(
        "DELETE FROM messages WHERE id = (SELECT id FROM messages WHERE topic_id = "
        "(SELECT id FROM topics WHERE name = '/odom') ORDER BY timestamp LIMIT 1 OFFSET ?)",
        (k,),
    )
    con.commit()
    con.close()


@needs_rosbags
@pytest.mark.parametrize(
    ("fmt", "source"),
    [("sqlite3", "metadata.yaml"), ("db3_alone", "the metadata table embedded in the .db3 file")],
)
def test_one_message_lost_in_sqlite3(intact, tmp_path, fmt, source):
    bag, _ = intact[fmt]
    copy = _copy(bag, tmp_path / "c")
    _delete_odom_row(_storage(copy), 500)
    with pytest.raises(kio.BagIncompleteError) as info:
        kio.read_rosbag(copy)
    assert info.value.counts == {"/odom": (1000, 1001)} and info.value.source == source


@needs_rosbags
def test_db3_without_embedded_metadata_has_no_count_to_check(intact, tmp_path):
    """Documented limit: a lone .db3 from rosbag2 before Iron carries no count of its own."""
    bag, full = intact["db3_alone"]
    copy = _copy(bag, tmp_path / "c")
    con = sqlite3.connect(copy)
    con.execute("DROP TABLE metadata")
    con.commit()
    con.close()
    traj = kio.read_rosbag(copy)
    np.testing.assert_array_equal(traj.X, full.X)


@needs_rosbags
def test_metadata_counting_more_or_fewer_messages(intact, tmp_path):
    bag, _ = intact["sqlite3"]
    for listed in (1000, 1002):
        copy = _copy(bag, tmp_path / f"c{listed}")
        meta = copy / "metadata.yaml"
        text = meta.read_text()
        assert text.count("- message_count: 1001\n") == 1
        meta.write_text(text.replace("- message_count: 1001\n", f"- message_count: {listed}\n"))
        with pytest.raises(kio.BagIncompleteError) as info:
            kio.read_rosbag(copy)
        assert info.value.counts == {"/odom": (1001, listed)}


@needs_rosbags
def test_receive_times_outside_the_recorded_range(intact, tmp_path):
    bag, _ = intact["mcap"]
    copy = _copy(bag, tmp_path / "c")
    meta = copy / "metadata.yaml"
    meta.write_text(
        meta.read_text().replace(
            f"nanoseconds_since_epoch: {T0_NS}", f"nanoseconds_since_epoch: {T0_NS + 10**9}"
        )
    )
    with pytest.raises(kio.BagCorruptError, match="outside the bag's recorded range"):
        kio.read_rosbag(copy)


# --- damaged values that still decode --------------------------------------------------------


@needs_rosbags
@pytest.mark.parametrize(
    ("bad", "match"),
    [
        ({"position": (np.nan, 0.0)}, "non-finite position"),
        ({"position": (np.inf, 0.0)}, "non-finite position"),
        ({"q": (0.0, 0.0, 0.0, 0.0)}, "not a unit quaternion"),
        ({"q": (0.0, 0.0, 0.3, 0.5)}, "not a unit quaternion"),
    ],
)
def test_bad_pose_values(tmp_path, bad, match):
    bag = _write(tmp_path / "b.bag", ros1=True, bad_odom={500: bad})
    with pytest.raises(kio.BagError, match=match) as info:
        kio.read_rosbag(bag)
    msg = str(info.value)
    assert "1 of 1001 messages on pose topic '/odom'" in msg and str(bag) in msg
    assert f"first at {_ns(POSE_T[500])} ns" in msg


@needs_rosbags
def test_bad_command_values(tmp_path):
    bag = _write(tmp_path / "b", ros1=False, bad_cmd={7: np.nan})
    with pytest.raises(kio.BagError, match="1 of 211 messages on command topic '/cmd_vel'"):
        kio.read_rosbag(bag)


@needs_rosbags
def test_slightly_unnormalized_quaternion_keeps_the_yaw(tmp_path):
    th = W * POSE_T[500]
    q = 1.005 * np.array([0.0, 0.0, np.sin(th / 2), np.cos(th / 2)])
    bag = _write(tmp_path / "b.bag", ros1=True, bad_odom={500: {"q": tuple(q)}})
    _check_command_ticks(kio.read_rosbag(bag))


@needs_rosbags
def test_far_off_header_stamp_does_not_build_a_huge_grid(tmp_path):
    bag = _write(tmp_path / "b.bag", ros1=True, bad_odom={1000: {"stamp_s": 1e6}})
    with pytest.raises(kio.BagError, match="use a larger dt"):
        kio.read_rosbag(bag, dt=0.01, use_header_stamps=True)


@needs_rosbags
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    ("value", "match"), [(b"\xff" * 8, "non-finite position or orientation"), (0.3, "unit quat")]
)
def test_damaged_orientation_bytes(intact, tmp_path, fmt, value, match):
    """Bytes of one stored orientation overwritten: the message still decodes, the value is
    caught (a finite but wrong position could not be)."""
    bag, _ = intact[fmt]
    copy = _copy(bag, tmp_path / "c")
    qw = struct.pack("<d", np.cos(W * POSE_T[500] / 2))
    path = _storage(copy)
    data = path.read_bytes()
    assert data.count(qw) == 1
    new = value if isinstance(value, bytes) else struct.pack("<d", value)
    path.write_bytes(data.replace(qw, new))
    with pytest.raises(kio.BagError, match=match) as info:
        kio.read_rosbag(copy)
    assert "1 of 1001 messages on pose topic '/odom'" in str(info.value)
