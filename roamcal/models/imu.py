"""IMU model: preintegrated gyro and accelerometer between keyframes, with drifting biases.

Parameters: ``gyro_bias`` [rad/s], ``accel_bias`` [m/s^2] (time-varying: random walk),
``rotation_rpy`` [rad] (mounting rotation of the IMU in the base frame).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from roamcal.geometry import so3_exp
from roamcal.models.spec import ModelSpec, NoiseSpec, ParamSpec
from roamcal.units import G0

if TYPE_CHECKING:
    import gtsam

SPEC = ModelSpec(
    kind="imu",
    params=(
        ParamSpec("gyro_bias", (3,), "rad/s", [0.0, 0.0, 0.0], [0.01] * 3, "gyro bias (mean)"),
        ParamSpec("accel_bias", (3,), "m/s^2", [0.0, 0.0, 0.0], [0.1] * 3, "accel bias (mean)"),
        ParamSpec("rotation_rpy", (3,), "rad", [0.0, 0.0, 0.0], [0.1] * 3, "mounting rotation"),
        ParamSpec("gyro_scale", (3,), "1", [1.0, 1.0, 1.0], [0.05] * 3,
                  "per-axis gyro scale: rate = gyro_scale ∘ (reading − gyro_bias)"),
    ),
    noise=(
        NoiseSpec("gyro", "rad/s/sqrt(Hz)", 1.0e-3, "gyro white noise density"),
        NoiseSpec("accel", "m/s^2/sqrt(Hz)", 1.0e-2, "accelerometer white noise density"),
        NoiseSpec("gyro_bias_walk", "rad/s^2/sqrt(Hz)", 1.0e-5, "gyro bias random walk"),
        NoiseSpec("accel_bias_walk", "m/s^3/sqrt(Hz)", 1.0e-4, "accel bias random walk"),
    ),
    unit_keys=("gyro", "accel"),
)


def preintegration_params(noise: dict[str, float], r_bs: np.ndarray,
                          t_bs: np.ndarray) -> gtsam.PreintegrationCombinedParams:
    """Return GTSAM's combined-IMU parameters: Z-up gravity G0, noise densities, IMU placement."""
    import gtsam

    p = gtsam.PreintegrationCombinedParams.MakeSharedU(G0)
    eye = np.eye(3)
    p.setGyroscopeCovariance(eye * noise["gyro"] ** 2)
    p.setAccelerometerCovariance(eye * noise["accel"] ** 2)
    p.setIntegrationCovariance(eye * 1e-8)
    p.setBiasOmegaCovariance(eye * noise["gyro_bias_walk"] ** 2)
    p.setBiasAccCovariance(eye * noise["accel_bias_walk"] ** 2)
    p.setBodyPSensor(gtsam.Pose3(gtsam.Rot3(r_bs), np.asarray(t_bs, dtype=float)))
    return p


def preintegrate(t_imu: np.ndarray, gyro: np.ndarray, accel: np.ndarray, t_key: np.ndarray,
                 params: gtsam.PreintegrationCombinedParams,
                 bias: gtsam.imuBias.ConstantBias) -> list[gtsam.PreintegratedCombinedMeasurements]:
    """Preintegrate every sample between consecutive keyframes (times in float seconds).

    Each sample holds from halfway after the previous stamp to halfway before the next one
    (a sample is the instantaneous rate at its stamp, so a forward hold would lag by half a
    period); pieces are cut exactly at keyframe times, so no sample is dropped or snapped.
    """
    import gtsam

    mids = 0.5 * (t_imu[1:] + t_imu[:-1])
    edges = np.unique(np.concatenate([mids, t_key]))
    edges = edges[(edges >= t_key[0]) & (edges <= t_key[-1])]
    mid = 0.5 * (edges[:-1] + edges[1:])
    tau = np.diff(edges)
    r = np.searchsorted(mids, mid)
    k = np.searchsorted(t_key, mid, side="right") - 1
    ok = tau > 1e-9
    r, k, tau = r[ok], k[ok], tau[ok]
    # GTSAM adds ΔR_start·a·dt to Δv: over a piece the frame turns by ω·dt, so a lateral force
    # v·ω leaks v·ω²·dt/2 into the forward axis (a 2e-3 m/s² bias at 100 Hz in tight turns).
    # Rotating each piece's specific force by half its own turn makes the step a midpoint rule.
    w = gyro[r] - bias.gyroscope()
    acc = np.einsum("nij,nj->ni", so3_exp(w * (0.5 * tau)[:, None]), accel[r])
    acc_rows, gyr_rows, taus = list(acc), list(gyro[r]), tau.tolist()
    out = []
    bounds = np.searchsorted(k, np.arange(len(t_key)))
    for i in range(len(t_key) - 1):
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        for j in range(bounds[i], bounds[i + 1]):
            pim.integrateMeasurement(acc_rows[j], gyr_rows[j], taus[j])
        out.append(pim)
    return out


def mean_specific_force(t_imu: np.ndarray, accel: np.ndarray, gyro: np.ndarray,
                        window_s: float = 2.0) -> np.ndarray:
    """Return the mean specific force of the first ``window_s`` (still samples if there are any).

    At rest it is +g along the sensor's up axis: the gravity check of the mounting rotation.
    """
    first = t_imu <= t_imu[0] + window_s
    still = first & (np.linalg.norm(gyro, axis=1) < 0.05)
    use = still if np.count_nonzero(still) >= 10 else first
    return accel[use].mean(axis=0)
