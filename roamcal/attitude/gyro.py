"""Gyro between keyframes: preintegrated rotation with bias and per-axis scale, and its factors.

Model: true rate = scale ∘ (reading − bias). The rotation R_kᵀ·R_{k+1} is compared with the
preintegrated ΔR corrected to first order in bias and scale (right-perturbation Jacobians);
a chunk of consecutive intervals shares one CustomFactor.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, R

from roamcal import geometry as geo
from roamcal.attitude.base import readonly


@dataclass(frozen=True)
class GyroPreint:
    """Preintegrated gyro of every keyframe interval at a nominal bias and scale.

    Model: true rate = scale ∘ (reading − bias). ``d_r[k]`` is the rotation from keyframe k
    to k+1; ``j_b``, ``j_s`` its right-perturbation Jacobians in bias and scale.
    """

    d_r: np.ndarray  # (K-1, 3, 3)
    j_b: np.ndarray  # (K-1, 3, 3)
    j_s: np.ndarray  # (K-1, 3, 3)
    dt: np.ndarray  # (K-1,)
    bias: np.ndarray  # (K-1, 3) nominal bias of each interval
    scale: np.ndarray  # (3,) nominal scale


def preintegrate(t: np.ndarray, gyro: np.ndarray, t_kf: np.ndarray, bias_kf: np.ndarray,
                 scale: np.ndarray) -> GyroPreint:
    """Preintegrate zero-order-held gyro samples over every keyframe interval, vectorised."""
    inner = t[(t > t_kf[0]) & (t < t_kf[-1])]
    cuts = np.union1d(t_kf, inner)
    piece_dt = np.diff(cuts)
    sample = np.clip(np.searchsorted(t, cuts[:-1], side="right") - 1, 0, len(t) - 1)
    interval = np.clip(np.searchsorted(t_kf, cuts[:-1], side="right") - 1, 0, len(t_kf) - 2)
    n_int = len(t_kf) - 1
    first = np.searchsorted(interval, np.arange(n_int))
    pos = np.arange(len(interval)) - first[interval]
    width = int(pos.max()) + 1
    z = np.zeros((n_int, width, 3))
    dts = np.zeros((n_int, width))
    z[interval, pos] = gyro[sample]
    dts[interval, pos] = piece_dt
    d_r = np.broadcast_to(np.eye(3), (n_int, 3, 3)).copy()
    j_b = np.zeros((n_int, 3, 3))
    j_s = np.zeros((n_int, 3, 3))
    for j in range(width):
        raw = z[:, j] - bias_kf
        omega = scale * raw
        theta = omega * dts[:, j, None]
        step = geo.so3_exp(theta)
        jr = geo.so3_jr(theta) * dts[:, j, None, None]
        step_t = np.transpose(step, (0, 2, 1))
        j_b = step_t @ j_b - jr * scale[None, None, :]
        j_s = step_t @ j_s + jr * raw[:, None, :]
        d_r = d_r @ step
    return GyroPreint(d_r=readonly(d_r), j_b=readonly(j_b), j_s=readonly(j_s),
                      dt=readonly(dts.sum(axis=1)), bias=readonly(bias_kf),
                      scale=readonly(np.asarray(scale, float)))


def _gyro_chunk_error(pre: GyroPreint, lo: int, hi: int, seg: np.ndarray, bias_keys: list[int],
                      scale_key: int | None, sigma: np.ndarray, this: gtsam.CustomFactor,
                      values: gtsam.Values, jacobians: list[np.ndarray] | None) -> np.ndarray:
    """Whitened rotation errors of intervals lo..hi-1 (keys R(lo)..R(hi), biases, scale)."""
    rots = np.array([values.atRot3(R(k)).matrix() for k in range(lo, hi + 1)])
    b = np.array([values.atVector(k) for k in bias_keys])[seg]
    s = values.atVector(scale_key) if scale_key is not None else pre.scale
    n = hi - lo
    phi = (np.einsum("nab,nb->na", pre.j_b[lo:hi], b - pre.bias[lo:hi])
           + np.einsum("nab,b->na", pre.j_s[lo:hi], s - pre.scale))
    x = np.einsum("nba,nbc->nac", rots[:-1], rots[1:])  # R_kᵀ R_{k+1}
    e0 = np.einsum("nba,nbc->nac", pre.d_r[lo:hi], x)
    err = geo.so3_log(geo.so3_exp(-phi) @ e0)
    if jacobians is not None:
        jri = geo.so3_jr_inv(err) / sigma[:, None, None]
        d_next = jri
        d_prev = -jri @ np.transpose(x, (0, 2, 1))
        d_phi = -jri @ np.transpose(e0, (0, 2, 1)) @ geo.so3_jr(-phi)
        for i in range(n + 1):
            jac = np.zeros((n, 3, 3))
            if i < n:
                jac[i] = d_prev[i]
            if i > 0:
                jac[i - 1] = d_next[i - 1]
            jacobians[i] = jac.reshape(3 * n, 3)
        col = n + 1
        for j in range(len(bias_keys)):
            jac = np.zeros((n, 3, 3))
            sel = seg == j
            jac[sel] = d_phi[sel] @ pre.j_b[lo:hi][sel]
            jacobians[col] = jac.reshape(3 * n, 3)
            col += 1
        if scale_key is not None:
            jacobians[col] = (d_phi @ pre.j_s[lo:hi]).reshape(3 * n, 3)
    return (err / sigma[:, None]).reshape(-1)


def add_gyro_factors(graph: gtsam.NonlinearFactorGraph, pre: GyroPreint, kf_seg: np.ndarray,
                     sigma_density: float, scale_key: int | None, chunk: int = 50) -> None:
    """Add chunked rotation factors between consecutive keyframes R(k), R(k+1)."""
    n_int = len(pre.dt)
    sigma = sigma_density * np.sqrt(np.maximum(pre.dt, 1e-9))
    for lo in range(0, n_int, chunk):
        hi = min(lo + chunk, n_int)
        segs, local = np.unique(kf_seg[lo:hi], return_inverse=True)
        bias_keys = [B(int(j)) for j in segs]
        keys = [R(k) for k in range(lo, hi + 1)] + bias_keys
        if scale_key is not None:
            keys.append(scale_key)
        graph.add(gtsam.CustomFactor(
            gtsam.noiseModel.Unit.Create(3 * (hi - lo)), gtsam.KeyVector(keys),
            partial(_gyro_chunk_error, pre, lo, hi, local, bias_keys, scale_key, sigma[lo:hi])))
