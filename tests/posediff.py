"""Random keyframe poses and central differences on SE(3), for the Jacobian checks."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from roamcal import geometry as geo


def random_poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return n rotations (n, 3, 3) and positions (n, 3) with small motion between them."""
    rot = geo.so3_exp(rng.normal(0, 0.3, (n, 3)))
    for k in range(1, n):  # small relative motion, like consecutive keyframes
        rot[k] = rot[k - 1] @ geo.so3_exp(rng.normal(0, 0.05, 3))
    pos = np.cumsum(rng.normal(0, 0.5, (n, 3)), axis=0)
    return rot, pos


def perturb(rot: np.ndarray, pos: np.ndarray, k: int, i: int, h: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Return the poses with pose k moved by h along tangent axis i ([rotation, translation])."""
    r, p = rot.copy(), pos.copy()
    d = np.zeros(6)
    d[i] = h
    p[k] = p[k] + r[k] @ d[3:]
    r[k] = r[k] @ geo.so3_exp(d[:3])
    return r, p


def numeric_pose_jac(f: Callable[[np.ndarray, np.ndarray], np.ndarray], rot: np.ndarray,
                     pos: np.ndarray, k: int, h: float = 1e-6) -> np.ndarray:
    """Return d f / d(pose k) by central differences, the 6 tangent axes last."""
    cols = []
    for i in range(6):
        rp, pp = perturb(rot, pos, k, i, h)
        rm, pm = perturb(rot, pos, k, i, -h)
        cols.append((f(rp, pp) - f(rm, pm)) / (2 * h))
    return np.stack(cols, axis=-1)
