"""Absolute pose (PoseStamped and the like) with its covariance."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from roamcal import geometry as geo
from roamcal.kinds import SensorKind
from roamcal.models.sensor import (
    FactorSink,
    Frame,
    GraphState,
    LagFactors,
    SensorBase,
    key_index,
    reading_sigmas,
)
from roamcal.models.spec import ModelSpec, NoiseSpec

if TYPE_CHECKING:
    import gtsam

    from roamcal.config import SensorConfig
    from roamcal.stream import SensorData


@dataclass(frozen=True)
class PoseInput:
    """One absolute-pose sensor's readings: x y z qw qx qy qz and [roll pitch yaw x y z] sigmas."""

    name: str
    t_s: np.ndarray
    values: np.ndarray
    sigma: np.ndarray
    config: SensorConfig


def prepare_input(d: SensorData, c: SensorConfig, t0: int, t_imu: np.ndarray) -> PoseInput:
    """Return one pose sensor's finite readings within the IMU's span, with sigmas."""
    noise = {**SPEC.noise_defaults, **c.noise}
    vals = d.values("x", "y", "z", "qw", "qx", "qy", "qz")
    sig = reading_sigmas(d, ("var_roll", "var_pitch", "var_yaw", "var_x", "var_y", "var_z"),
                         [noise["rotation"]] * 3 + [noise["position"]] * 3)
    ts = (d.t_ns - t0).astype(np.float64) * 1e-9
    inside = (ts >= t_imu[0]) & (ts <= t_imu[-1]) & np.all(np.isfinite(vals), axis=1)
    return PoseInput(c.name, ts[inside], vals[inside], sig[inside], c)


SPEC = ModelSpec(
    kind="pose",
    params=(),
    noise=(
        NoiseSpec("position", "m", 0.1, "position sigma when the message has none"),
        NoiseSpec("rotation", "rad", 0.05, "rotation sigma when the message has none"),
    ),
)


def add_factors(graph: gtsam.NonlinearFactorGraph, pose_keys: list[int], poses: np.ndarray,
                sigma: np.ndarray, t_bs: gtsam.Pose3) -> None:
    """Add a pose prior per reading; ``poses`` (n, 7) = x y z qw qx qy qz of the sensor frame.

    ``sigma`` (n, 6) is [roll, pitch, yaw, x, y, z] (GTSAM's Pose3 tangent order).
    """
    import gtsam

    inv = t_bs.inverse()
    for key, row, s in zip(pose_keys, poses, sigma, strict=True):
        meas = gtsam.Pose3(gtsam.Rot3.Quaternion(*row[3:7]), row[:3]).compose(inv)
        graph.add(gtsam.PriorFactorPose3(key, meas, gtsam.noiseModel.Diagonal.Sigmas(s)))


@dataclass
class PoseSensor(SensorBase):
    """An absolute-pose source in the vehicle graph: a pose prior at each reading's keyframe.

    Readings more than 2 ms from a keyframe (a source faster than the keyframes) are skipped.
    """

    GROUP: ClassVar[int] = 2
    LAG_GROUP: ClassVar[int] = 2

    name: str
    kind: SensorKind
    source: PoseInput
    kidx: np.ndarray
    near: np.ndarray

    @classmethod
    def create(cls, source: PoseInput, frame: Frame) -> PoseSensor:
        """Return the sensor with each reading's keyframe."""
        kidx = key_index(frame.t_key, source.t_s)
        near = np.abs(frame.t_key[kidx] - source.t_s) < 2e-3
        return cls(source.name, SensorKind.POSE, source, kidx, near)

    def _into(self, graph: object) -> list[int]:
        """Add the pose priors to anything with ``add``; return their keyframes."""
        import gtsam
        from gtsam.symbol_shorthand import X

        c = self.source.config
        t_bs = gtsam.Pose3(gtsam.Rot3(geo.rpy_to_matrix(np.asarray(c.rotation_rpy))),
                           np.asarray(c.position, float))
        keys = [int(k) for k in self.kidx[self.near]]
        add_factors(graph, [X(k) for k in keys], self.source.values[self.near],
                    self.source.sigma[self.near], t_bs)
        return keys

    def add_factors(self, sink: FactorSink, values: gtsam.Values) -> None:
        """Add one pose prior per reading at a keyframe."""
        self._into(sink.to(self.name, "poses"))

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return keyframe k → the pose priors at k."""
        import gtsam

        g = gtsam.NonlinearFactorGraph()
        out: LagFactors = {}
        for i, k in enumerate(self._into(g)):
            out.setdefault(k, []).append(g.at(i))
        return out
