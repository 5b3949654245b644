"""GNSS model: antenna position = p + R·lever_arm, in the local ENU frame at the datum.

Parameter ``lever_arm`` [m] is the antenna position in the base frame (defaults to the
sensor's ``position``). A robust kernel keeps a jumping fix from dragging the solution.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from roamcal import geometry as geo
from roamcal.errors import SolveError
from roamcal.kinds import SensorKind
from roamcal.models.sensor import (
    FactorSink,
    Frame,
    GraphState,
    LagFactors,
    Marginals,
    SensorBase,
    key_index,
)
from roamcal.models.spec import ModelSpec, NoiseSpec, ParamSpec

if TYPE_CHECKING:
    import gtsam

    from roamcal.config import Datum, SensorConfig
    from roamcal.solution import ParamEstimate, SensorResiduals
    from roamcal.stream import SensorData


@dataclass(frozen=True)
class GnssInput:
    """One GNSS sensor's fixes in ENU at the datum, with sigmas (m)."""

    name: str
    t_s: np.ndarray
    enu: np.ndarray
    sigma: np.ndarray
    robust: str
    robust_k: float
    lever_arm: np.ndarray
    estimate: bool


def gnss_enu(data: SensorData, datum: Datum) -> np.ndarray:
    """Return fixes as ENU metres at the datum (lat/lon/alt converted, x/y/z kept)."""
    if data.has("x", "y", "z"):
        return data.values("x", "y", "z")
    lat, lon, alt = (data.values("lat", "lon", "alt")[:, i] for i in range(3))
    return geo.geodetic_to_enu(lat, lon, alt, (datum.lat, datum.lon, datum.alt))


def gnss_sigma(data: SensorData, cfg: SensorConfig) -> np.ndarray:
    """Return per-fix ENU sigmas: the message covariance, or the config's noise."""
    noise = {**SPEC.noise_defaults, **cfg.noise}
    n = len(data)
    sig = np.tile([noise["position"], noise["position"], noise["vertical"]], (n, 1))
    if data.has("var_e", "var_n", "var_u"):
        var = data.values("var_e", "var_n", "var_u")
        ok = np.isfinite(var) & (var > 0)
        sig = np.where(ok, np.sqrt(np.where(ok, var, 1.0)), sig)
    return sig


def prepare_input(d: SensorData, c: SensorConfig, t0: int, t_imu: np.ndarray,
                datum: Datum) -> GnssInput:
    """Return one GNSS sensor's finite fixes within the IMU's span (SolveError if < 5)."""
    noise = {**SPEC.noise_defaults, **c.noise}
    enu = gnss_enu(d, datum)
    ok = np.all(np.isfinite(enu), axis=1)
    ts = ((d.t_ns - t0).astype(np.float64) * 1e-9)[ok]
    inside = (ts >= t_imu[0]) & (ts <= t_imu[-1])
    if np.count_nonzero(inside) < 5:
        raise SolveError(f"GNSS sensor {d.name!r} has {np.count_nonzero(inside)} fixes within "
                         f"the IMU's time span: check that both come from the same run")
    return GnssInput(d.name, ts[inside], enu[ok][inside], gnss_sigma(d, c)[ok][inside],
                     c.robust, float(noise["robust_k"]), np.asarray(c.param("lever_arm"), float),
                     "lever_arm" in c.estimate)


SPEC = ModelSpec(
    kind="gnss",
    params=(ParamSpec("lever_arm", (3,), "m", [0.0, 0.0, 0.0], [0.5] * 3, "antenna position"),),
    noise=(
        NoiseSpec("position", "m", 1.0, "fix sigma when the message has no covariance"),
        NoiseSpec("vertical", "m", 2.0, "vertical sigma when the message has no covariance"),
        NoiseSpec("robust_k", "sigma", 3.0, "robust kernel threshold, in sigmas"),
    ),
    unit_keys=("position",),
)


def noise_model(sigma: np.ndarray, robust: str, k: float) -> gtsam.noiseModel.Base:
    """Return the fix's Gaussian model, wrapped in a Huber or Cauchy kernel when asked."""
    import gtsam

    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float))
    if robust == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    if robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), base)
    return base


def add_factors(graph: gtsam.NonlinearFactorGraph, pose_keys: list[int], enu: np.ndarray,
                sigma: np.ndarray, robust: str, k: float, lever_key: int | None,
                lever_arm: np.ndarray) -> None:
    """Add one GPS factor per fix at its own keyframe: antenna = p + R·lever_arm."""
    import gtsam

    for key, z, s in zip(pose_keys, enu, sigma, strict=True):
        model = noise_model(s, robust, k)
        if lever_key is None:
            graph.add(gtsam.GPSFactorArm(key, z, lever_arm, model))
        else:
            graph.add(gtsam.GPSFactorArmCalib(key, lever_key, z, model))


@dataclass
class GnssSensor(SensorBase):
    """A GNSS receiver in the vehicle graph: one GPSFactorArm per fix at its own keyframe.

    ``lever_key`` is the lever arm's node (``l<index>``) when it is estimated, else None.
    """

    GROUP: ClassVar[int] = 1
    LAG_GROUP: ClassVar[int] = 2

    name: str
    kind: SensorKind
    source: GnssInput
    kidx: np.ndarray
    lever_key: int | None

    @classmethod
    def create(cls, source: GnssInput, frame: Frame, *, index: int) -> GnssSensor:
        """Return the sensor; ``index`` numbers the GNSS sensors (its lever arm's key)."""
        import gtsam

        kidx = key_index(frame.t_key, source.t_s)
        lk = gtsam.Symbol("l", index).key() if source.estimate else None
        return cls(source.name, SensorKind.GNSS, source, kidx, lk)

    def add_factors(self, sink: FactorSink, values: gtsam.Values) -> None:
        """Add the lever arm's node and prior (when estimated) and the fixes' factors."""
        import gtsam
        from gtsam.symbol_shorthand import X

        src = self.source
        if self.lever_key is not None:
            values.insert(self.lever_key, src.lever_arm)
            sig = np.asarray(SPEC.param("lever_arm").prior_sigma, float)
            sink.to(self.name, "lever_prior").add(gtsam.PriorFactorPoint3(
                self.lever_key, src.lever_arm, gtsam.noiseModel.Diagonal.Sigmas(sig)))
        add_factors(sink.to(self.name, "fixes"), [X(int(k)) for k in self.kidx], src.enu,
                    src.sigma, src.robust, src.robust_k, self.lever_key, src.lever_arm)

    def lever(self, values: gtsam.Values) -> np.ndarray:
        """Return the lever arm at the values (the configured one when fixed)."""
        if self.lever_key is None:
            return self.source.lever_arm
        return values.atPoint3(self.lever_key)

    def residuals(self, state: GraphState) -> SensorResiduals:
        """Return per-fix residuals (antenna prediction − fix) in ENU, whitened, with outliers."""
        import pandas as pd

        from roamcal.solution import SensorResiduals

        src, kidx = self.source, self.kidx
        pred = state.pos[kidx] + state.rot[kidx] @ self.lever(state.values)
        r = pred - src.enu
        w = r / src.sigma
        d = np.linalg.norm(w, axis=1)
        down = d > src.robust_k if src.robust != "none" else np.zeros(len(d), bool)
        tab = pd.DataFrame({"t_ns": state.frame.stamps(src.t_s),
                            "e": r[:, 0], "n": r[:, 1], "u": r[:, 2],
                            "w_e": w[:, 0], "w_n": w[:, 1], "w_u": w[:, 2], "downweighted": down})
        return SensorResiduals(self.name, "gnss", ("e", "n", "u"), ("m", "m", "m"), tab,
                               int(np.count_nonzero(down)))

    def estimates(self, state: GraphState, marginals: Marginals) -> list[ParamEstimate]:
        """Return the lever arm, with its marginal sigma when estimated."""
        from roamcal.solution import ParamEstimate

        p = SPEC.param("lever_arm")
        cov = marginals.lever.get(self.name)
        sig = np.sqrt(np.diag(cov)) if self.lever_key is not None and cov is not None else None
        return [ParamEstimate(self.name, "lever_arm", np.asarray(self.lever(state.values)), sig,
                              p.unit, self.lever_key is not None,
                              np.asarray(p.prior_sigma, float))]

    def fixed_lag_factors(self, state: GraphState) -> LagFactors:
        """Return keyframe k → GPS factors of the fixes at k (lever arm held at the state's)."""
        import gtsam
        from gtsam.symbol_shorthand import X

        src = self.source
        g = gtsam.NonlinearFactorGraph()
        add_factors(g, [X(int(k)) for k in self.kidx], src.enu, src.sigma, src.robust,
                    src.robust_k, None, np.asarray(self.lever(state.values), float))
        out: LagFactors = {}
        for i, k in enumerate(self.kidx.tolist()):
            out.setdefault(int(k), []).append(g.at(i))
        return out

