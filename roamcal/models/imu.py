"""IMU model: preintegrated gyro and accelerometer between keyframes, with drifting biases.

Parameters: ``gyro_bias`` [rad/s], ``accel_bias`` [m/s^2] (time-varying: random walk; both in
the sensor frame), ``rotation_rpy`` [rad] (mounting rotation of the IMU in the base frame; when
estimated, a Rot3 node ``m0`` of the graph: :func:`mounted_imu_factor`).

An IMU at r ≠ 0 in the base frame feels the base origin's acceleration plus the rigid-body
lever-arm term α×r + ω×(ω×r). GTSAM's ``body_P_sensor`` translation removes only the centripetal
part ω×(ω×r), so the keyframe state (the base frame) is kept and each reading is compensated
exactly before preintegration (:func:`base_origin_force`): α comes from differentiating the
gyro (:func:`angular_acceleration`), and GTSAM gets the mounting rotation only.

GTSAM's preintegration takes the mounting as a constant, so an estimated mounting M enters
through the keyframe poses instead: preintegrated with ``body_P_sensor`` = R0 (the rotation the
graph was built at), the deltas are those of a frame m turned by R_δ = M·R0ᵀ from the base, and
the CombinedImuFactor is applied, unchanged, to the poses X(k)·(R_δ, 0). This is exact for the
preintegration (ΔR → R_δ·ΔR·R_δᵀ, Δv → R_δ·Δv, Δp → R_δ·Δp, bias Jacobians alike); only the
lever-arm compensation was made at R0, which :mod:`roamcal.vehicle.mounting` renews at the
solved M.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import partial
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from roamcal import geometry as geo
from roamcal.geometry import matrix_to_rpy, so3_exp
from roamcal.kinds import SensorKind
from roamcal.models.sensor import FactorSink, Frame, GraphState, LagFactors, Marginals, SensorBase
from roamcal.models.spec import ANGLES, Bound, ModelSpec, NoiseSpec, ParamSpec, Physical
from roamcal.units import G0

if TYPE_CHECKING:
    import gtsam
    import pandas as pd

    from roamcal.config import SensorConfig
    from roamcal.solution import ParamEstimate, SensorResiduals
    from roamcal.stream import SensorData


@dataclass(frozen=True)
class ImuInput:
    """The IMU's samples and placement; ``gyro`` and ``gyro_bias`` are scaled by gyro_scale.

    ``gyro_rate`` is d(gyro)/dt (sensor frame, rad/s^2), for the lever-arm compensation of an
    IMU away from the base origin (None at the origin, where nothing needs it). ``r_bs`` is the
    rotation the preintegration is made at; ``r_prior`` the centre of an estimated mounting's
    prior (the pre-solve alignment; None: ``r_bs``), kept when the graph is rebuilt elsewhere;
    ``r_prior_sigma`` its sigmas about the base axes x, y, z (None: the spec's, on every axis).
    """

    name: str
    t_s: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    r_bs: np.ndarray
    t_bs: np.ndarray
    noise: dict[str, float]
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    estimate: tuple[str, ...]
    gyro_scale: np.ndarray
    gyro_rate: np.ndarray | None = None
    r_prior: np.ndarray | None = None
    r_prior_sigma: tuple[float, float, float] | None = None


def prepare_input(d: SensorData, c: SensorConfig, t_imu: np.ndarray) -> tuple[ImuInput, list[str]]:
    """Return the IMU's finite samples, placement and prior, and a note on gyro_scale."""
    notes = []
    gyro = d.values("gyro_x", "gyro_y", "gyro_z")
    accel = d.values("accel_x", "accel_y", "accel_z")
    okr = np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1)
    # The graph works on scaled rates (scale ∘ reading), so its bias is scale ∘ gyro_bias.
    scale = np.asarray(c.param("gyro_scale"), float)
    if "gyro_scale" in c.estimate:
        notes.append(f"IMU {c.name}: gyro_scale is estimated only by the attitude-only graph "
                     f"(logs without a position source); held at {scale.tolist()} here")
    t_s, rates, t_bs = t_imu[okr], gyro[okr] * scale, np.asarray(c.position, float)
    imu = ImuInput(c.name, t_s, rates, accel[okr],
                   geo.rpy_to_matrix(np.asarray(c.param("rotation_rpy"), float)), t_bs,
                   {**SPEC.noise_defaults, **c.noise},
                   scale * np.asarray(c.param("gyro_bias"), float),
                   np.asarray(c.param("accel_bias"), float),
                   tuple(e for e in c.estimate if e != "gyro_scale"), scale,
                   angular_acceleration(t_s, rates) if np.any(t_bs) else None)
    return imu, notes


SPEC = ModelSpec(
    kind="imu",
    params=(
        ParamSpec("gyro_bias", (3,), "rad/s", [0.0, 0.0, 0.0], [0.01] * 3, "gyro bias (mean)",
                  Bound(-10.0, 10.0, "a gyro bias in rad/s"),
                  # 0.1 rad/s = 5.7 deg/s: twice a poor consumer MEMS gyro's turn-on bias
                  Physical("beyond any MEMS gyro's bias", -0.1, 0.1)),
        ParamSpec("accel_bias", (3,), "m/s^2", [0.0, 0.0, 0.0], [0.1] * 3, "accel bias (mean)",
                  Bound(-50.0, 50.0, "an accelerometer bias in m/s^2"),
                  # 1.5 m/s^2 = 150 mg: several times a consumer accelerometer's offset
                  Physical("beyond any MEMS accelerometer's bias", -1.5, 1.5)),
        ParamSpec("rotation_rpy", (3,), "rad", [0.0, 0.0, 0.0], [0.1] * 3, "mounting rotation",
                  ANGLES),
        ParamSpec("gyro_scale", (3,), "1", [1.0, 1.0, 1.0], [0.05] * 3,
                  "per-axis gyro scale: rate = gyro_scale ∘ (reading − gyro_bias)",
                  Bound(0.1, 10.0, "a gyro scale factor"),
                  # MEMS scale errors are a few percent; 20 % off is a unit or axis mix-up
                  Physical("a gyro scale error beyond any MEMS part's", 0.8, 1.25)),
    ),
    noise=(
        NoiseSpec("gyro", "rad/s/sqrt(Hz)", 1.0e-3, "gyro white noise density"),
        NoiseSpec("accel", "m/s^2/sqrt(Hz)", 1.0e-2, "accelerometer white noise density"),
        NoiseSpec("gyro_bias_walk", "rad/s^2/sqrt(Hz)", 1.0e-5, "gyro bias random walk"),
        NoiseSpec("accel_bias_walk", "m/s^3/sqrt(Hz)", 1.0e-4, "accel bias random walk"),
    ),
    unit_keys=("gyro", "accel"),
)


def preintegration_params(noise: dict[str, float],
                          r_bs: np.ndarray) -> gtsam.PreintegrationCombinedParams:
    """Return GTSAM's combined-IMU parameters: Z-up gravity G0, noise densities, IMU rotation.

    ``body_P_sensor`` is the rotation alone: the readings reach GTSAM already compensated for
    the lever arm (:func:`base_origin_force`), so GTSAM must not subtract ω×(ω×r) again.
    GTSAM subtracts the bias before rotating, so the bias it estimates stays in the sensor frame.
    """
    import gtsam

    p = gtsam.PreintegrationCombinedParams.MakeSharedU(G0)
    eye = np.eye(3)
    p.setGyroscopeCovariance(eye * noise["gyro"] ** 2)
    p.setAccelerometerCovariance(eye * noise["accel"] ** 2)
    p.setIntegrationCovariance(eye * 1e-8)
    p.setBiasOmegaCovariance(eye * noise["gyro_bias_walk"] ** 2)
    p.setBiasAccCovariance(eye * noise["accel_bias_walk"] ** 2)
    p.setBodyPSensor(gtsam.Pose3(gtsam.Rot3(r_bs), np.zeros(3)))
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


#: Key of the mounting node: gtsam.Symbol("m", 0), spelt without importing gtsam.
MOUNT_KEY = ord("m") << 56


def mounted_imu_error(inner: gtsam.CombinedImuFactor, r0: gtsam.Rot3, keys: list[int],
                      this: gtsam.CustomFactor, values: gtsam.Values,
                      jacobians: list[np.ndarray] | None) -> np.ndarray:
    """Return ``inner``'s error at the poses X(k)·(R_δ, 0), R_δ = M·R0ᵀ (a CustomFactor callback).

    Keys: X(k), V(k), X(k+1), V(k+1), B(k), B(k+1), M. With Y = X·(R_δ, 0), ∂Y/∂X =
    Ad((R_δ, 0)⁻¹) = diag(R_δᵀ, R_δᵀ), and M·Exp(ξ)·R0ᵀ = R_δ·Exp(R0·ξ), so
    ∂e/∂ξ = (∂e/∂Y(k) + ∂e/∂Y(k+1))[:, :3]·R0.
    """
    import gtsam

    rd = values.atRot3(keys[6]).compose(r0.inverse())
    td = gtsam.Pose3(rd, np.zeros(3))
    args = (values.atPose3(keys[0]).compose(td), values.atVector(keys[1]),
            values.atPose3(keys[2]).compose(td), values.atVector(keys[3]),
            values.atConstantBias(keys[4]), values.atConstantBias(keys[5]))
    if jacobians is None:
        return inner.evaluateError(*args)
    h = [np.zeros((15, d), order="F") for d in (6, 3, 6, 3, 6, 6)]
    e = inner.evaluateError(*args, *h)
    rdt = rd.matrix().T  # Ad((R_δ, 0)⁻¹) = diag(R_δᵀ, R_δᵀ), applied block by block
    jacobians[0] = np.hstack([h[0][:, :3] @ rdt, h[0][:, 3:] @ rdt])
    jacobians[1] = h[1]
    jacobians[2] = np.hstack([h[2][:, :3] @ rdt, h[2][:, 3:] @ rdt])
    jacobians[3] = h[3]
    jacobians[4] = h[4]
    jacobians[5] = h[5]
    jacobians[6] = (h[0][:, :3] + h[2][:, :3]) @ r0.matrix()
    return e


def mounted_imu_factor(pim: gtsam.PreintegratedCombinedMeasurements, k: int,
                       r0: np.ndarray) -> gtsam.CustomFactor:
    """Return the factor of interval k → k+1 with the mounting node M (see the module docstring).

    ``pim`` was preintegrated with ``body_P_sensor`` = R0; at M = R0 the factor equals GTSAM's
    CombinedImuFactor on X(k), X(k+1), noise model included.
    """
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    inner = gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim)
    keys = [X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), MOUNT_KEY]
    return gtsam.CustomFactor(inner.noiseModel(), keys,
                              partial(mounted_imu_error, inner, gtsam.Rot3(r0), keys))


#: Span of the local fit that differentiates the gyro, s: 11 samples at 100 Hz. It passes body
#: motion up to about 10 Hz (suspension pitch and roll are 1–3 Hz); its bias is at most
#: (span/2)²/6·|α''|. Per sample, α's noise is σ·sqrt(12/(W(W²−1)))/Δt, but the integrated α×r
#: telescopes to (ω̃(t₁) − ω̃(t₀))×r over a keyframe interval (ω̃ the fitted rates): a
#: velocity jitter of about σ·|r|/sqrt(W) at each keyframe that does not accumulate, so it is
#: not added to the accelerometer's white-noise density (that would understate every longer
#: horizon's information).
ALPHA_WINDOW_S = 0.1


def angular_acceleration(t_s: np.ndarray, gyro: np.ndarray, window_s: float = ALPHA_WINDOW_S,
                         chunk: int = 50_000) -> np.ndarray:
    """Return the rates' time derivative at every stamp (rows, the rates' frame and unit / s).

    A local quadratic least-squares fit (Savitzky–Golay in form) over an odd number of samples
    spanning about ``window_s`` (at least 5), fitted on the actual stamps, so jittered stamps and
    dropped samples are taken as they are; the window is shifted inward at the log's ends.
    """
    t = np.asarray(t_s, float)
    n = len(t)
    out = np.zeros((n, gyro.shape[1]))
    if n < 3:
        return out
    rate = (n - 1) / max(float(t[-1] - t[0]), 1e-12)
    width = min(max(5, round(window_s * rate) | 1), n if n % 2 else n - 1)
    half = width // 2
    scale = max(half / rate, 1e-12)  # fit in u = Δt/scale (well-conditioned normal equations)
    for lo in range(0, n, chunk):
        i = np.arange(lo, min(n, lo + chunk))
        start = np.clip(i - half, 0, n - width)
        idx = start[:, None] + np.arange(width)[None, :]
        u = (t[idx] - t[i][:, None]) / scale
        a = np.stack([np.ones_like(u), u, u * u], axis=-1)  # (m, width, 3)
        normal, rhs = np.einsum("mwi,mwj->mij", a, a), np.einsum("mwi,mwk->mik", a, gyro[idx])
        try:
            coef = np.linalg.solve(normal, rhs)
        except np.linalg.LinAlgError:  # repeated stamps in a window (a damaged log): least squares
            coef = np.linalg.pinv(normal) @ rhs
        out[i] = coef[:, 1, :] / scale
    return out


def box_mean(t: np.ndarray, x: np.ndarray, centres: np.ndarray, half: float) -> np.ndarray:
    """Return the mean of samples x within ±half seconds of each centre."""
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    lo = np.searchsorted(t, centres - half)
    hi = np.searchsorted(t, centres + half)
    cnt = np.maximum(hi - lo, 1)[:, None]
    return (c[hi] - c[lo]) / cnt


def lever_arm_acceleration(omega: np.ndarray, alpha: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Return α×r + ω×(ω×r): how much more a body point at r accelerates than the origin."""
    return np.cross(alpha, r) + np.cross(omega, np.cross(omega, r))


def base_origin_force(im: ImuInput, gyro_bias: np.ndarray) -> np.ndarray:
    """Return the accelerometer readings an IMU of the same mounting at the base origin gives.

    f' = f − R_bsᵀ·(α×r + ω×(ω×r)) with ω = R_bs·(gyro − b_g) and α = R_bs·d(gyro)/dt (a bias
    constant over the fit drops out of α); rows stay in the sensor frame, bias included, so the
    graph's accel bias keeps its sensor-frame meaning and GTSAM's accel-bias Jacobians stay
    exact. ``gyro_bias`` is the preintegration's linearisation point: GTSAM's gyro-bias
    correction does not see the centripetal term's dependence on it (at most 2|ω||r| m/s² per
    rad/s of bias change, odd in ω, so it averages out over turns both ways).
    """
    r = np.asarray(im.t_bs, float)
    if not np.any(r):
        return im.accel
    rate = im.gyro_rate if im.gyro_rate is not None else angular_acceleration(im.t_s, im.gyro)
    omega = (im.gyro - gyro_bias) @ im.r_bs.T
    alpha = rate @ im.r_bs.T
    return im.accel - lever_arm_acceleration(omega, alpha, r) @ im.r_bs


def mean_specific_force(t_imu: np.ndarray, accel: np.ndarray, gyro: np.ndarray,
                        window_s: float = 2.0) -> np.ndarray:
    """Return the mean specific force of the first ``window_s`` (still samples if there are any).

    At rest it is +g along the sensor's up axis: the gravity check of the mounting rotation.
    """
    first = t_imu <= t_imu[0] + window_s
    still = first & (np.linalg.norm(gyro, axis=1) < 0.05)
    use = still if np.count_nonzero(still) >= 10 else first
    return accel[use].mean(axis=0)


@dataclass
class ImuSensor(SensorBase):
    """The IMU in the vehicle graph: CombinedImuFactors between keyframes, a prior on B(0).

    It owns the bias nodes ``B(k)``; the biases stay time-varying (a random walk per keyframe).
    When ``rotation_rpy`` is estimated it also owns the mounting node M (:data:`MOUNT_KEY`, a
    Rot3 starting at the preintegration's R0, its prior centred on the pre-solve alignment) and
    its factors are :func:`mounted_imu_factor`; otherwise they are GTSAM's CombinedImuFactor.
    """

    GROUP: ClassVar[int] = 0
    LAG_GROUP: ClassVar[int] = 0

    name: str
    kind: SensorKind
    source: ImuInput
    frame: Frame
    gyro_bias: np.ndarray  # initial values of every B(k)
    accel_bias: np.ndarray
    pim: list = field(default_factory=list)

    @classmethod
    def create(cls, source: ImuInput, frame: Frame, *, gyro_bias: np.ndarray,
               accel_bias: np.ndarray) -> ImuSensor:
        """Return the sensor; every keyframe's bias starts at the given (initial guess) values."""
        return cls(source.name, SensorKind.IMU, source, frame, gyro_bias, accel_bias)

    @property
    def mounting_key(self) -> int | None:
        """Return the mounting node's key, or None when the rotation is held fixed."""
        return MOUNT_KEY if "rotation_rpy" in self.source.estimate else None

    def preintegrated(self, r_bs: np.ndarray) -> list[gtsam.PreintegratedCombinedMeasurements]:
        """Return the intervals' preintegration at that mounting rotation (initial biases)."""
        import gtsam

        im = replace(self.source, r_bs=r_bs)
        bias0 = gtsam.imuBias.ConstantBias(self.accel_bias, self.gyro_bias)
        return preintegrate(im.t_s, im.gyro, base_origin_force(im, self.gyro_bias),
                            self.frame.t_key, preintegration_params(im.noise, r_bs), bias0)

    def add_factors(self, sink: FactorSink, values: gtsam.Values) -> None:
        """Add B(k), the preintegrated factors, the prior on B(0) and the mounting node if any."""
        import gtsam
        from gtsam.symbol_shorthand import B, V, X

        im = self.source
        bias0 = gtsam.imuBias.ConstantBias(self.accel_bias, self.gyro_bias)
        for k in range(len(self.frame.t_key)):
            values.insert(B(k), bias0)
        self.pim = self.preintegrated(im.r_bs)
        pre = sink.to(self.name, "preintegration")
        if self.mounting_key is None:
            for k, pim in enumerate(self.pim):
                pre.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1),
                                                pim))
        else:
            for k, pim in enumerate(self.pim):
                pre.add(mounted_imu_factor(pim, k, im.r_bs))
            values.insert(MOUNT_KEY, gtsam.Rot3(im.r_bs))
            sink.to(self.name, "mounting_prior").add(self.mounting_prior())
        sink.to(self.name, "bias_prior").add(self.bias_prior())

    def mounting_prior(self) -> gtsam.NonlinearFactor:
        """Return the prior on M about the pre-solve alignment (the spec's sigma on every axis).

        Sigmas about base axes (``r_prior_sigma``) act on M's own tangent through Rᵀ·Σ·R.
        """
        import gtsam

        im = self.source
        centre = im.r_bs if im.r_prior is None else im.r_prior
        if im.r_prior_sigma is None:
            sigma = float(np.max(SPEC.param("rotation_rpy").prior_sigma))
            noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
        else:
            cov = centre.T @ np.diag(np.square(im.r_prior_sigma)) @ centre
            noise = gtsam.noiseModel.Gaussian.Covariance(cov)
        return gtsam.PriorFactorRot3(MOUNT_KEY, gtsam.Rot3(centre), noise)

    def mounting(self, values: gtsam.Values) -> np.ndarray:
        """Return the mounting rotation R_bs at the values (the fixed one when not a node)."""
        if self.mounting_key is None:
            return self.source.r_bs
        return values.atRot3(MOUNT_KEY).matrix()

    def bias_prior(self) -> gtsam.NonlinearFactor:
        """Return the prior on B(0): the spec's sigmas, tightened 1e4x on what is fixed."""
        import gtsam
        from gtsam.symbol_shorthand import B

        im = self.source
        sig_a = np.asarray(SPEC.param("accel_bias").prior_sigma, float)
        sig_g = np.asarray(SPEC.param("gyro_bias").prior_sigma, float)
        if "accel_bias" not in im.estimate:
            sig_a = sig_a * 1e-4
        if "gyro_bias" not in im.estimate:
            sig_g = sig_g * 1e-4
        prior0 = gtsam.imuBias.ConstantBias(im.accel_bias, im.gyro_bias)
        return gtsam.PriorFactorConstantBias(B(0), prior0, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[sig_a, sig_g]))

    def bias_table(self, values: gtsam.Values) -> pd.DataFrame:
        """Return the bias states per keyframe (sensor frame, gyro in reading units)."""
        import pandas as pd
        from gtsam.symbol_shorthand import B

        n = len(self.frame.t_key)
        arr = np.empty((n, 6))
        for k in range(n):
            b = values.atConstantBias(B(k))
            arr[k, :3] = b.gyroscope()
            arr[k, 3:] = b.accelerometer()
        arr[:, :3] /= self.source.gyro_scale  # back to reading units (graph rates are scaled)
        cols = [f"gyro_bias_{a}" for a in "xyz"] + [f"accel_bias_{a}" for a in "xyz"]
        df = pd.DataFrame(arr, columns=cols)
        df.insert(0, "t", self.frame.t0_ns * 1e-9 + self.frame.t_key)
        return df

    def residuals(self, state: GraphState) -> SensorResiduals:
        """Return each preintegrated factor's whitened error per dimension (per interval).

        sqrt(chi^2 / dim): about 1 when the IMU noise settings fit, so it reads like the
        whitened RMS of the other sensors' components.
        """
        import pandas as pd

        from roamcal.solution import SensorResiduals

        facs = state.factors(self.name, "preintegration")
        w = np.array([math.sqrt(2.0 * f.error(state.values) / f.dim()) for f in facs])
        n = len(w)
        tab = pd.DataFrame({"t_ns": state.frame.stamps(state.frame.t_key[1:]),
                            "preintegration": w, "w_preintegration": w,
                            "downweighted": np.zeros(n, bool)})
        return SensorResiduals(self.name, "imu", ("preintegration",), ("1",), tab, 0)

    def estimates(self, state: GraphState, marginals: Marginals) -> list[ParamEstimate]:
        """Return the mean biases (sigma at mid-log), the rotation and the gyro scale."""
        from roamcal.solution import ParamEstimate

        im = self.source
        bias = self.bias_table(state.values)
        out: list[ParamEstimate] = []
        bcov = marginals.bias  # [accel, gyro] order, as GTSAM's ConstantBias
        for name, cols, sl in (("gyro_bias", [f"gyro_bias_{a}" for a in "xyz"], slice(3, 6)),
                               ("accel_bias", [f"accel_bias_{a}" for a in "xyz"], slice(0, 3))):
            est = name in im.estimate
            val = bias[cols].to_numpy().mean(axis=0)
            sig = np.sqrt(np.diag(bcov)[sl]) if (est and bcov is not None) else None
            if sig is not None and name == "gyro_bias":
                sig = sig / im.gyro_scale
            p = SPEC.param(name)
            out.append(ParamEstimate(im.name, name, val, sig, p.unit, est,
                                     np.asarray(p.prior_sigma, float)))
        p = SPEC.param("rotation_rpy")
        rest = self.mounting_key is not None
        sig = (np.sqrt(np.diag(marginals.mounting)) if rest and marginals.mounting is not None
               else None)
        out.append(ParamEstimate(im.name, "rotation_rpy",
                                 matrix_to_rpy(self.mounting(state.values)), sig, p.unit, rest,
                                 np.asarray(p.prior_sigma, float)))
        p = SPEC.param("gyro_scale")
        out.append(ParamEstimate(im.name, "gyro_scale", im.gyro_scale.copy(), None, p.unit,
                                 False, np.asarray(p.prior_sigma, float)))
        return out

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return update 0 → the prior on B(0); update k → the factor of interval k−1 → k.

        GTSAM's own factors only: an estimated mounting is held at the state's value, by
        preintegrating again at it when it is not the rotation the graph was built at.
        """
        import gtsam
        from gtsam.symbol_shorthand import B, V, X

        out: LagFactors = {0: state.factors(self.name, "bias_prior")}
        r_bs = self.mounting(state.values)
        pims = self.pim if np.allclose(r_bs, self.source.r_bs, atol=1e-12) else (
            self.preintegrated(r_bs))
        for k, pim in enumerate(pims):
            out[k + 1] = [gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k),
                                                  B(k + 1), pim)]
        return out
