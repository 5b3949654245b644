"""Do the sigmas hold? Calibration error over reported sigma, over seeds and two vehicle geometries.

Usage: python bench/bench_consistency.py [--seeds 10] [--duration 600] [--geometry A B]
                                         [--mounting] [--jobs 2]

Issue 12, item 5. Each (geometry, seed) drive is simulated and calibrated in its own process
(``--jobs`` at a time). Drives are the simulator's defaults: hills and short bumps, GNSS 5 Hz
σ 0.3 m (1.5x vertical), GNSS stamps 0.1 s late, wheel stamps 0.03 s late, sensors starting and
stopping apart; the config starts 10 % off the truth (the simulator's ``init_error``) and
estimates gyro/accel bias, lever arm, k_speed, k_steer, steer_offset, hard/soft iron and both
time offsets; ``--mounting`` also estimates the IMU's rotation_rpy (the config then starts it
1-2° off the truth; the pipeline pre-aligns it).

Geometries (base frame FLU at the rear-axle midpoint):

* A, ATV (the simulator's default vehicle, the seed's Quadrivio): wheelbase 1.25 m, IMU
  (0.96, -0.03, 0.90) m rpy (180°, 0, 90°), antenna (0.70, -0.46, 0.88).
* B, car: wheelbase 2.70 m, IMU (1.50, 0.30, 0.50) m rpy (0, 0, 30°), antenna (0.50, 0.00, 1.50),
  axle height 0.35 m.

The magnetometer shares the IMU's position and mounting in both (the simulator models it at the
IMU's position). Not settable in SimOptions, so the same in both geometries: the speed profile
(2-8 m/s), the path shape, the terrain shape, steering gains and ranges.

Prints one JSON line per run (every estimated scalar: error, sigma, error/sigma; the ATE), then
one Markdown table per geometry: per scalar the median |error| beside the issue's target,
max |err/σ|, RMS of err/σ (near 1 when the sigmas are right) and the runs beyond 3σ.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

D = math.pi / 180.0
GEOMETRIES = {
    "A": {"label": "ATV-sized: wheelbase 1.25 m, IMU (0.96, -0.03, 0.90) m rpy (180, 0, 90) deg, "
                   "antenna (0.70, -0.46, 0.88) m",
          "wheelbase": 1.25, "imu_position": (0.96, -0.03, 0.90),
          "imu_rotation_rpy": (math.pi, 0.0, math.pi / 2), "lever_arm": (0.70, -0.46, 0.88)},
    "B": {"label": "car-sized: wheelbase 2.70 m, IMU (1.50, 0.30, 0.50) m rpy (0, 0, 30) deg, "
                   "antenna (0.50, 0.00, 1.50) m, axle height 0.35 m",
          "wheelbase": 2.70, "imu_position": (1.50, 0.30, 0.50),
          "imu_rotation_rpy": (0.0, 0.0, 30 * D), "lever_arm": (0.50, 0.00, 1.50),
          "axle_height_m": 0.35},
}
GNSS_LAG_S = 0.1
WHEEL_LAG_S = 0.03
MOUNT_START_OFF = (1.0 * D, -1.5 * D, 2.0 * D)  # config's rotation_rpy start with --mounting

#: per parameter: display unit, scale from SI to it, target in the display unit (None: none).
#: hard iron is scaled per run by 100/|field| (percent of the field).
TARGETS = {
    "imu.gyro_bias": ("rad/s", 1.0, 5e-5),
    "imu.accel_bias": ("m/s²", 1.0, 0.01),
    "imu.rotation_rpy": ("deg", 1 / D, 0.1),
    "gnss.lever_arm": ("cm", 100.0, (1.0, 1.0, 3.0)),
    "gnss.time_offset": ("ms", 1e3, 5.0),
    "wheels.k_speed": ("% of value", None, 0.02),
    "wheels.k_steer": ("% of value", None, 0.05),
    "wheels.steer_offset": ("deg", 1 / D, 0.01),
    "wheels.time_offset": ("ms", 1e3, 5.0),
    "mag.hard_iron": ("% of field", None, 0.3),
    "mag.soft_iron": ("1", 1.0, 0.005),
}


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into (-pi, pi]."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def run_one(geometry: str, seed: int, duration_s: float, mounting: bool) -> dict:
    """Simulate and calibrate one drive; return every estimated scalar's error and sigma."""
    from roamcal.config import parse_config
    from roamcal.sim import SimOptions, simulate
    from roamcal.vehicle.calibrate import calibrate

    g = {k: v for k, v in GEOMETRIES[geometry].items() if k != "label"}
    opts = SimOptions(duration_s=duration_s, seed=seed, gnss_rate_hz=5.0, gnss_sigma_m=0.3,
                      gnss_lag_s=GNSS_LAG_S, wheel_lag_s=WHEEL_LAG_S, **g)
    sim = simulate(opts)
    cfg = sim.config
    if mounting:
        imu = cfg["sensors"]["imu"]
        imu["rotation_rpy"] = [a + d for a, d in zip(imu["rotation_rpy"], MOUNT_START_OFF,
                                                         strict=True)]
        imu["estimate"] = [*imu["estimate"], "rotation_rpy"]
    t0 = time.perf_counter()
    sol = calibrate(sim.stream, parse_config(cfg, "<bench_consistency>"))
    out: dict = {"geometry": geometry, "seed": seed, "duration_s": duration_s,
                 "mounting": mounting, "solve_s": round(time.perf_counter() - t0, 2),
                 "iterations": sol.solver.iterations, "converged": sol.solver.converged,
                 "field_t": float(np.linalg.norm(opts.mag_field_t)), "params": {}}
    cal = sim.calibration["sensors"]
    for p in sol.params:
        if not (p.estimated and p.name in cal.get(p.sensor, {})):
            continue
        truth = np.ravel(np.asarray(cal[p.sensor][p.name]["value"], float))
        err = np.ravel(np.asarray(p.value, float)) - truth
        if p.name == "rotation_rpy":
            err = _wrap(err)
        sig = None if p.sigma is None else np.ravel(np.asarray(p.sigma, float))
        out["params"][p.key] = {
            "truth": truth.tolist(), "err": err.tolist(),
            "sigma": None if sig is None else sig.tolist(),
            "z": None if sig is None else (err / sig).tolist()}
    tr, t = sim.truth, sol.trajectory
    tt = tr.t_ns.to_numpy() * 1e-9
    e = np.column_stack([t[a] - np.interp(t.t, tt, tr[a]) for a in "xyz"])
    out["ate_m"] = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
    out["ate_h_m"] = float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))
    out["ate_v_m"] = float(np.sqrt(np.mean(e[:, 2] ** 2)))
    out["lever_bound_m"] = lever_bound(sim, opts).tolist()
    out["notes"] = list(sol.notes)
    return out


def lever_bound(sim, opts) -> np.ndarray:
    """The lever arm's and GNSS time offset's Cramér-Rao bound (m, m, m, s), best case.

    Fixes at the GNSS rate with the simulator's noise (σ, 1.5σ vertical) see the antenna
    p(t − dt) + R·l; the path p is taken as known up to a constant offset (what dead reckoning
    leaves), the true attitude R and velocity as known. Only tilt moves R·l against that
    offset, and the time offset trades with l_x through the speed, so the bound says what any
    estimator can reach on this drive. A second way of computing these sigmas, sharing nothing
    with the graph.
    """
    from roamcal import geometry as geo

    step = max(1, round(opts.truth_rate_hz / opts.gnss_rate_hz))
    q = sim.truth[["qw", "qx", "qy", "qz"]].to_numpy()[::step]
    rot = geo.quat_to_matrix(q)
    sig = opts.gnss_sigma_m * np.array([1.0, 1.0, 1.5])
    vel = sim.truth[["vx", "vy", "vz"]].to_numpy()[::step]
    jac = np.concatenate([rot, np.broadcast_to(np.eye(3), rot.shape), -vel[:, :, None]],
                         axis=2) / sig[:, None]
    info = np.einsum("nij,nik->jk", jac, jac)
    cov = np.linalg.inv(info)
    return np.sqrt(np.diag(cov)[[0, 1, 2, 6]])


def _components(key: str, n: int) -> list[str]:
    """Names of a parameter's scalars."""
    if key == "mag.soft_iron":
        return [f"[{i}{j}]" for i in range(3) for j in range(3)]
    if key == "imu.rotation_rpy":
        return ["roll", "pitch", "yaw"][:n]
    if n == 3:
        return ["x", "y", "z"]
    return [""] * n if n == 1 else [f"[{i}]" for i in range(n)]


def _scale(key: str, run: dict) -> np.ndarray:
    """Per-scalar factor from SI error to the table's unit for one run."""
    p = run["params"][key]
    _unit, s, _ = TARGETS.get(key, ("SI", 1.0, None))
    if key == "mag.hard_iron":
        return np.full(len(p["err"]), 100.0 / run["field_t"])
    if s is None:  # percent of the true value
        return 100.0 / np.abs(np.asarray(p["truth"]))
    return np.full(len(p["err"]), s)


def table(runs: list[dict]) -> str:
    """The Markdown table of one geometry over its runs."""
    keys = [k for k in runs[0]["params"] if all(k in r["params"] for r in runs)]
    lines = ["| parameter | unit | median abs err | target | pass | max abs err/σ | RMS err/σ "
             "| runs > 3σ |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for key in keys:
        errs = np.array([np.asarray(r["params"][key]["err"]) * _scale(key, r) for r in runs])
        zs = [r["params"][key]["z"] for r in runs]
        zarr = None if any(z is None for z in zs) else np.abs(np.array(zs))
        unit, _, target = TARGETS.get(key, ("SI", 1.0, None))
        names = _components(key, errs.shape[1])
        for i, comp in enumerate(names):
            med = float(np.median(np.abs(errs[:, i])))
            tgt = target[i] if isinstance(target, tuple) else target
            ok = "-" if tgt is None else ("yes" if med < tgt else "**no**")
            if zarr is None:
                zmax = zrms = n3 = "-"
            else:
                zmax = f"{zarr[:, i].max():.1f}"
                zrms = f"{np.sqrt(np.mean(zarr[:, i] ** 2)):.2f}"
                n3 = f"{int(np.sum(zarr[:, i] > 3))}/{len(runs)}"
            lines.append(f"| {key}{(' ' + comp) if comp else ''} | {unit} | {med:.3g} | "
                         f"{'-' if tgt is None else f'< {tgt:g}'} | {ok} | {zmax} | {zrms} "
                         f"| {n3} |")
    ate = np.array([r["ate_m"] for r in runs])
    lines.append(f"| ATE (RMSE, no alignment) | m | {np.median(ate):.3g} | < 0.05 | "
                 f"{'yes' if np.median(ate) < 0.05 else '**no**'} | - | - | - |")
    for key, label in (("ate_h_m", "horizontal"), ("ate_v_m", "vertical")):
        if all(key in r for r in runs):
            lines.append(f"| ATE {label} | m | {np.median([r[key] for r in runs]):.3g} | - | - "
                         f"| - | - | - |")
    if all("lever_bound_m" in r for r in runs):
        bound = np.median([r["lever_bound_m"] for r in runs], axis=0)
        lines.append("")
        lines.append(f"Cramér-Rao bound of the GNSS placement (true attitude, velocity and path "
                     f"known but for a constant; sigmas, a median |error| is 0.67 sigma), median "
                     f"over seeds: lever arm x {100 * bound[0]:.2f} cm, y {100 * bound[1]:.2f} "
                     f"cm, z {100 * bound[2]:.2f} cm, time offset {1e3 * bound[3]:.2f} ms")
    return "\n".join(lines)


def main() -> None:
    """Run every (geometry, seed) in a child process; print JSON lines and the tables."""
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (default 10)")
    ap.add_argument("--duration", type=float, default=600.0, help="drive length, s")
    ap.add_argument("--geometry", nargs="*", choices=sorted(GEOMETRIES), default=["A", "B"])
    ap.add_argument("--mounting", action="store_true", help="also estimate the IMU rotation_rpy")
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time (default 2)")
    ap.add_argument("--child", nargs=2, metavar=("GEOMETRY", "SEED"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(run_one(a.child[0], int(a.child[1]), a.duration, a.mounting)))
        return

    def child(job: tuple[str, int]) -> dict | None:
        cmd = [sys.executable, __file__, "--child", job[0], str(job[1]), "--duration",
               str(a.duration), *(["--mounting"] if a.mounting else [])]
        p = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if p.returncode != 0:
            print(f"# run {job} failed (exit {p.returncode}): "
                  f"{p.stderr.strip().splitlines()[-1:] or ''}", file=sys.stderr)
            return None
        return json.loads(p.stdout.strip().splitlines()[-1])

    jobs = [(g, s) for g in a.geometry for s in range(a.seeds)]
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        results = list(ex.map(child, jobs))
    for r in results:
        if r is not None:
            print(json.dumps(r), flush=True)
    for g in a.geometry:
        runs = [r for r in results if r is not None and r["geometry"] == g]
        if not runs:
            print(f"\nGeometry {g}: no run finished")
            continue
        print(f"\n### Geometry {g} — {GEOMETRIES[g]['label']}\n")
        print(f"{len(runs)} seeds, {a.duration:g} s sloped drives, GNSS 5 Hz σ 0.3 m, GNSS lag "
              f"{GNSS_LAG_S:g} s, wheel lag {WHEEL_LAG_S:g} s, config 10 % off; rotation_rpy "
              f"{'estimated' if a.mounting else 'held at the truth'}; solve "
              f"{np.median([r['solve_s'] for r in runs]):.1f} s median, "
              f"{sum(not r['converged'] for r in runs)} not converged\n")
        print(table(runs))


if __name__ == "__main__":
    main()
