"""The README runs: every ```python block of README.md is executed, in order, in one namespace,
so that the README cannot drift from the API. New blocks are picked up automatically. The user
guide (docs/guide.md) is run the same way, in a namespace of its own.

The blocks make their own data (a short simulated run); the only thing provided here is what a
user has on disk: the ``run.bag`` the rosbag example reads, written into the temporary folder the
blocks run in.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
GUIDE = ROOT / "docs" / "guide.md"
# A fenced block opened by ```python (any indentation of the fence, as Markdown allows up to 3).
BLOCK = re.compile(r"^ {0,3}```python[ \t]*\n(.*?)^ {0,3}```[ \t]*$", re.M | re.S)


def python_blocks(text: str) -> list[tuple[int, str]]:
    """(first line number, source) of every ```python block of a Markdown text, in order."""
    return [(text.count("\n", 0, m.start(1)) + 1, m.group(1)) for m in BLOCK.finditer(text)]


def test_blocks_are_found():
    blocks = python_blocks(
        "a\n```python\nx = 1\n```\n\n```bash\nls\n```\n  ```python\ny = 2\n  ```\n"
    )
    assert blocks == [(3, "x = 1\n"), (10, "y = 2\n")]


def _write_run_bag(path: Path) -> None:
    """A ROS 1 bag of one simulated ROSbot run under chattering commands: odometry on /odom and
    commands on /cmd_vel, both at 10 Hz (varied enough commands for a full-rank fit)."""
    import numpy as np
    from koopfast.systems import collect_rosbot
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    from test_rosbag import _ns, _odom  # the rosbag tests' message builders (tests/ is on sys.path)

    (X,), (U,) = collect_rosbot(1, 300, rng=5)
    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    with Writer(path) as w:
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        cmd = w.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=ts)
        for k, ((x, y, th), (v, om)) in enumerate(zip(X, U, strict=True)):
            t = 0.1 * k
            q = (0.0, 0.0, np.sin(th / 2), np.cos(th / 2))
            msg = _odom(ts, t, True, {"position": (x, y), "q": q, "stamp_s": t})
            w.write(odom, _ns(t), ts.serialize_ros1(msg, "nav_msgs/msg/Odometry"))
            V3 = T["geometry_msgs/msg/Vector3"]
            tw = T["geometry_msgs/msg/Twist"](
                linear=V3(x=v, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=om)
            )
            w.write(cmd, _ns(t) + 1000, ts.serialize_ros1(tw, "geometry_msgs/msg/Twist"))


@pytest.fixture
def bag_folder(tmp_path, monkeypatch):
    """A temporary working folder holding the ``run.bag`` the README's rosbag example reads."""
    pytest.importorskip("rosbags")
    _write_run_bag(tmp_path / "run.bag")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def run_blocks(path: Path, min_blocks: int) -> None:
    """Executes the ```python blocks of ``path`` in order, in one namespace; warnings fail."""
    blocks = python_blocks(path.read_text())
    assert len(blocks) >= min_blocks, f"{path.name} lost its ```python blocks"
    namespace: dict = {"__name__": f"__{path.stem}__"}
    for line, source in blocks:
        # Padded to the block's place in the file, so that tracebacks show the file's lines.
        code = compile("\n" * (line - 1) + source, str(path), "exec")
        with warnings.catch_warnings():
            # A warning in the documentation's own example would be news to a user: fail on it.
            warnings.simplefilter("error")
            exec(code, namespace)


def test_readme_runs(bag_folder):
    run_blocks(README, 3)


def test_guide_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_blocks(GUIDE, 6)
