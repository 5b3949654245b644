"""The motion model of a log without IMU: wheel odometry links the keyframes, the ground is level.

ROAMFREE lets any sensor be the "master" between poses; its IFAC 2016 set-up uses the Ackermann
odometry. Here the odometry's own rows (:class:`~roamcal.models.twist.TwistSensor`: the
keyframes' relative motion against the preintegrated twist, in x, y, z and yaw) already are
that factor. What nothing observes without an IMU is each keyframe's roll and pitch (the twist
rows hold the relative yaw and the body-frame displacement, not the tilt) and, with a planar
pose source, z. This object takes the IMU's place in the graph and adds, per keyframe, a soft
prior that the base is level (roll, pitch ≈ 0, :data:`TILT_SIGMA_RAD`), and one prior on the
first keyframe's z (:data:`Z_SIGMA_M`, the gauge of z: the odometry's vertical row carries it
along). Planar, not slope-aware: the robots that log odometry and a 2-D localisation drive on
floors, and on a slope nothing but a 3-D position source would show the pitch, which then
outweighs these priors (a GNSS fix's height every 0.2 s against 0.01 rad at 10 Hz keyframes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from roamcal import geometry as geo
from roamcal.kinds import SensorKind
from roamcal.models.factors import IntervalRows
from roamcal.models.sensor import Frame, GraphState, LagFactors, SensorBase, slice_rows

if TYPE_CHECKING:
    from collections.abc import Callable

    import pandas as pd

#: Sigma of each keyframe's roll and pitch about level (rad): a floor within half a degree.
TILT_SIGMA_RAD = 0.01
#: Sigma of the first keyframe's z about its start (m): only the gauge of z.
Z_SIGMA_M = 1.0
#: Across an interval no odometry covers (a gap in its readings), a loose link keeps the graph
#: regular: the relative x, y, z (m) and yaw (rad) are zero with these sigmas per second.
GAP_SIGMA_MPS = 2.0
GAP_SIGMA_RADPS = 1.0
#: Rows per keyframe interval: roll_k, pitch_k, z_0 (interval 0 only), roll/pitch of the last
#: keyframe (last interval only), the gap link x, y, z, yaw (uncovered intervals only); unused
#: rows are zero.
ROWS = 9


def tilt_rows(rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return [roll, pitch] ≈ [g_y, −g_x] of g = Rᵀ·e_z (n, 2) and their Jacobians (n, 2, 3).

    Right perturbation R ← R·Exp(θ): g ← g + [g]×·θ.
    """
    g = rot[:, 2, :]  # Rᵀ e_z: the third row of R
    hg = geo.hat(g)
    e = np.stack([g[:, 1], -g[:, 0]], axis=1)
    j = np.stack([hg[:, 1], -hg[:, 0]], axis=1)
    return e, j


@dataclass
class PlanarMotion(SensorBase):
    """The level-ground model of a graph whose keyframes the odometry links (no IMU).

    Stands where the IMU sensor stands in :class:`~roamcal.vehicle.graph.VehicleGraph` (first
    in graph order, ``vg.imu``): no mounting node, no biases, no preintegration.
    """

    GROUP: ClassVar[int] = 0
    LAG_GROUP: ClassVar[int] = 0

    name: str
    kind: SensorKind
    frame: Frame
    z0: float
    odometry: tuple[str, ...]
    uncovered: np.ndarray  # (N−1,) bool: intervals no odometry covers
    tilt_sigma: float = TILT_SIGMA_RAD
    z_sigma: float = Z_SIGMA_M
    mounting_key: int | None = None
    pim: None = None

    @classmethod
    def create(cls, frame: Frame, z0: float, odometry: tuple[str, ...],
               covered: np.ndarray) -> PlanarMotion:
        """Return the model over the frame's keyframes, z held near ``z0`` at the first.

        ``covered`` (N−1,) tells the intervals some odometry covers; the others get the gap link.
        """
        return cls("planar", SensorKind.ODOMETRY, frame, float(z0), odometry,
                   ~np.asarray(covered, bool))

    def rows(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray) -> IntervalRows:
        """Return the level and z-gauge rows (see :data:`ROWS`), whitened."""
        n = len(rot)
        m = n - 1
        e_t, j_t = tilt_rows(rot)
        w = 1.0 / self.tilt_sigma
        e = np.zeros((m, ROWS))
        jx0 = np.zeros((m, ROWS, 6))
        jx1 = np.zeros((m, ROWS, 6))
        e[:, :2] = e_t[:-1] * w
        jx0[:, :2, :3] = j_t[:-1] * w
        e[0, 2] = (pos[0, 2] - self.z0) / self.z_sigma
        jx0[0, 2, 3:] = rot[0, 2, :] / self.z_sigma
        e[-1, 3:5] = e_t[-1] * w
        jx1[-1, 3:5, :3] = j_t[-1] * w
        gap = np.flatnonzero(self.uncovered[:m])
        if len(gap):
            from roamcal.models.factors import relative_sensor_motion

            t, phi, jt0, jt1, jp0, jp1 = relative_sensor_motion(rot, pos, np.eye(3), np.zeros(3))
            dt = np.diff(self.frame.t_key)[gap]
            sig = np.array([GAP_SIGMA_MPS] * 3 + [GAP_SIGMA_RADPS])
            wg = 1.0 / (sig[None, :] * np.maximum(dt, 1e-3)[:, None])
            e[gap, 5:9] = np.column_stack([t[gap], phi[gap, 2]]) * wg
            jx0[gap, 5:9] = np.concatenate([jt0[gap], jp0[gap, 2:3]], axis=1) * wg[:, :, None]
            jx1[gap, 5:9] = np.concatenate([jt1[gap], jp1[gap, 2:3]], axis=1) * wg[:, :, None]
        return IntervalRows(np.arange(m), e, jx0, jx1, np.zeros((m, ROWS, len(c))))

    def row_source(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray
                   ) -> Callable[[int, int], IntervalRows]:
        """Return a slicer of its rows."""
        whole = self.rows(rot, pos, c)
        return lambda lo, hi: slice_rows(whole, lo, hi)

    def row_error(self, rot: np.ndarray, pos: np.ndarray, c: np.ndarray) -> float:
        """Return ½·Σ e² of its rows."""
        e = self.rows(rot, pos, c).e
        return 0.5 * float(np.sum(e * e))

    def bias_table(self, values: object) -> pd.DataFrame | None:
        """Return None: no IMU, no biases."""
        return None

    def notes(self) -> list[str]:
        """Say what links the keyframes and what the level-ground model holds."""
        odo = ", ".join(self.odometry)
        return [f"no IMU: the keyframes are linked by the wheel odometry ({odo}); roll and "
                f"pitch are held near level (sigma {self.tilt_sigma:g} rad per keyframe), and "
                f"z follows the odometry's no-vertical-motion constraint"]

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return keyframe k → a prior holding it level (roll, pitch), the rest loose, and the
        loose gap link of an interval k−1 → k that no odometry covers (as the batch rows)."""
        import gtsam
        from gtsam.symbol_shorthand import X

        out: LagFactors = {}
        loose = 1e3
        for k in range(len(state.rot)):
            yaw = float(geo.matrix_to_rpy(state.rot[k])[2])
            level = gtsam.Pose3(gtsam.Rot3.Yaw(yaw), state.pos[k])
            z_sig = self.z_sigma if k == 0 else loose
            sig = np.array([self.tilt_sigma, self.tilt_sigma, loose, loose, loose, z_sig])
            out[k] = [gtsam.PriorFactorPose3(X(k), level,
                                             gtsam.noiseModel.Diagonal.Sigmas(sig))]
        dt = np.diff(self.frame.t_key)
        for k in np.flatnonzero(self.uncovered[:len(dt)]).tolist():
            d = max(float(dt[k]), 1e-3)
            sig = np.array([loose, loose, GAP_SIGMA_RADPS * d, *([GAP_SIGMA_MPS * d] * 3)])
            out[k + 1].append(gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(),
                                                       gtsam.noiseModel.Diagonal.Sigmas(sig)))
        return out


def finite_velocity(t_key: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Return world velocities at the keyframes from their positions (central differences)."""
    if len(t_key) < 2:
        return np.zeros_like(pos)
    return np.gradient(pos, t_key, axis=0)
