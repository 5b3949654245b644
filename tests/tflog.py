"""A synthetic tf log for tests: map -> odom at 4 Hz, odom -> base_link at 50 Hz, /tf_static.

The truth is built first (odom -> base_link between its samples by scipy's Slerp and linear
translation, the rule :mod:`roamcal.io.tf_poses` documents), then published with the project's
writers (:func:`roamcal.io.writer.tf_message`, :func:`logfactory.write`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import logfactory as lf
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation, Slerp

from roamcal import geometry as geo
from roamcal.io.tf_poses import TF_MESSAGE
from roamcal.io.writer import StaticTransform, tf_message, typestore

TURTLEBOT = Path("/work/shared/data/real/turtlebot_odom_ros2.mcap")
T0 = lf.T0
SEC = 1_000_000_000
STATIC = (StaticTransform("base_link", "base_footprint", (0.10, 0.02, -0.05), (0.0, 0.0, 0.3)),
          StaticTransform("base_link", "imu_link", (0.0, 0.0, 0.2), (np.pi, 0.0, 0.0)),
          StaticTransform("world", "landmark", (5.0, 0.0, 0.0)))  # a tree of its own


def _odom_samples() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """odom -> base_link at 50 Hz for 6 s: stamps, translations, rpy (a wandering 3-D path)."""
    rng = np.random.default_rng(3)
    n = 300
    t = T0 + SEC + np.arange(n, dtype=np.int64) * 20_000_000
    p = np.cumsum(rng.normal([0.02, 0.005, 0.0], 0.01, (n, 3)), axis=0)
    rpy = np.column_stack([0.05 * np.sin(np.arange(n) / 17), 0.03 * np.cos(np.arange(n) / 23),
                           np.cumsum(rng.normal(0.01, 0.02, n))])
    return t, p, rpy


def _map_samples() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """map -> odom at 4 Hz from 0.6 s before the odometry to 0.6 s after it; sample 10 repeats 9."""
    k = np.arange(29)
    t = T0 + 400_000_000 + k * 250_000_000 + 7_000_000
    p = np.column_stack([1.0 + 0.01 * k, -2.0 + 0.02 * k, 0.3 + 0.001 * k])
    rpy = np.column_stack([0.01 * np.sin(k), 0.02 + 0.001 * k, 0.5 + 0.01 * k])
    p[10], rpy[10] = p[9], rpy[9]
    return t, p, rpy


def _inverse(p: np.ndarray, rpy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse transforms (translation, rpy) of the rows."""
    r = np.stack([geo.rpy_to_matrix(x).T for x in rpy])
    return -np.einsum("nij,nj->ni", r, p), np.stack([geo.matrix_to_rpy(x) for x in r])


def truth(invert: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """map -> base_footprint at the map -> odom stamps tf should keep: t, p (n, 3), R (n, 3, 3).

    odom -> base_link between its samples: scipy's Slerp and linear translation of the link as
    published (base_link -> odom when ``invert``, then inverted, as tf2 does).
    """
    to, po, ro = _odom_samples()
    if invert:
        po, ro = _inverse(po, ro)
    tm, pm, rm = _map_samples()
    keep = (tm >= to[0]) & (tm <= to[-1])
    keep[10] = False  # a republished map -> odom: no new estimate
    t = tm[keep]
    ts, tos = (t - T0).astype(float), (to - T0).astype(float)  # epoch ns lose 256 ns in float
    slerp = Slerp(tos, Rotation.from_euler("xyz", ro))
    r_o = slerp(ts).as_matrix()
    p_o = np.column_stack([np.interp(ts, tos, po[:, i]) for i in range(3)])
    if invert:
        r_o = np.swapaxes(r_o, 1, 2)
        p_o = -np.einsum("nij,nj->ni", r_o, p_o)
    r_m = np.stack([geo.rpy_to_matrix(x) for x in rm[keep]])
    s = STATIC[0]
    r_s, p_s = geo.rpy_to_matrix(s.rotation_rpy), np.asarray(s.translation)
    rot = r_m @ r_o @ r_s
    pos = pm[keep] + np.einsum("nij,nj->ni", r_m, p_o + r_o @ p_s)
    return t, pos, rot


def _tf_specs(invert: bool) -> tuple[lf.Spec, ...]:
    """The /tf and /tf_static topics of the synthetic log (log time = stamp + 1 ms)."""
    to, po, ro = _odom_samples()
    if invert:
        po, ro = _inverse(po, ro)
    tm, pm, rm = _map_samples()
    odom = ("base_link", "odom") if invert else ("odom", "base_link")
    items = sorted([(int(t), [StaticTransform("map", "odom", tuple(p), tuple(r))])
                    for t, p, r in zip(tm, pm, rm, strict=True)]
                   + [(int(t), [StaticTransform(*odom, tuple(p), tuple(r)),
                                StaticTransform("base_link", "wheel", (0.0, 0.2, 0.0),
                                                (0.0, 0.01 * i, 0.0))])
                      for i, (t, p, r) in enumerate(zip(to, po, ro, strict=True))],
                   key=lambda x: x[0])

    def dynamic(ts: Any, i: int, ros1: bool) -> tuple[int, Any]:
        t, transforms = items[i]
        return t + lf.LOG_DELAY_NS, tf_message(1 if ros1 else 2, transforms, t)

    def static(ts: Any, i: int, ros1: bool) -> tuple[int, Any]:
        return T0, tf_message(1 if ros1 else 2, list(STATIC), T0)

    return (lf.Spec("/tf", TF_MESSAGE, len(items), dynamic),
            lf.Spec("/tf_static", TF_MESSAGE, 1, static))


def write_tf_log(path: Path, fmt: str, monkeypatch: pytest.MonkeyPatch,
                 invert: bool = False, extra: tuple[lf.Spec, ...] = ()) -> Path:
    """Write the synthetic tf log, with ``extra`` topics (the writer's typestore knows
    TFMessage for ROS 1 too)."""
    monkeypatch.setattr(lf, "store", lambda ros1: typestore(1 if ros1 else 2))
    return lf.write(path, fmt, (*_tf_specs(invert), *extra))


def tf_config(**frames: str) -> dict[str, Any]:
    """A config reading map -> base_footprint (or the given frames) from /tf."""
    sensor = {"kind": "pose", "topic": "/tf", "parent_frame": "map",
              "child_frame": "base_footprint", **frames}
    return {"sensors": {"tf_pose": sensor}}


def write_split_bag(folder: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Write the tf log as a ROS 2 bag of two MCAP files, /tf_static in the first only."""
    bag = write_tf_log(folder, "ros2-mcap", monkeypatch)
    dyn, static = _tf_specs(False)
    half = dyn.count // 2

    def later(ts: Any, i: int, ros1: bool) -> tuple[int, Any]:
        return dyn.build(ts, i + half, ros1)

    (bag / "bag.mcap").unlink()
    lf.write(bag / "a.mcap", "mcap", (lf.Spec(dyn.topic, dyn.msgtype, half, dyn.build), static))
    lf.write(bag / "b.mcap", "mcap", (lf.Spec(dyn.topic, dyn.msgtype, dyn.count - half, later),))
    meta_path = bag / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    info = meta["rosbag2_bagfile_information"]
    info["relative_file_paths"] = ["a.mcap", "b.mcap"]
    info["files"] = [{**info["files"][0], "path": "a.mcap", "message_count": half + 1},
                     {**info["files"][0], "path": "b.mcap", "message_count": dyn.count - half}]
    meta_path.write_text(yaml.safe_dump(meta))
    return bag
