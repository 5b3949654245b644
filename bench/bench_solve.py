"""Benchmark the batch calibration: solve time, peak memory and accuracy for growing logs.

Usage: python bench/bench_solve.py [--minutes 1 10 60] [--mcap] [--husky]
Each length runs in its own process (peak RSS per run). Simulated logs start 10 % off the true
calibration; errors are printed against the truth with the reported sigmas.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from husky import HUSKY_CONFIG, REAL  # bench/ is on sys.path when a bench script runs

LOGS = Path(__file__).resolve().parent / "logs"


def run_one(minutes: float, seed: int) -> dict:
    """Simulate, calibrate, and measure one log (in this process)."""
    from roamcal.config import parse_config
    from roamcal.sim import SimOptions, simulate
    from roamcal.vehicle.calibrate import calibrate

    t0 = time.perf_counter()
    sim = simulate(SimOptions(duration_s=minutes * 60.0, seed=seed))
    t_sim = time.perf_counter() - t0
    cfg = parse_config(sim.config)
    t1 = time.perf_counter()
    sol = calibrate(sim.stream, cfg)
    t_solve = time.perf_counter() - t1
    out = {"minutes": minutes, "sim_s": round(t_sim, 2), "solve_s": round(t_solve, 2),
           "iterations": sol.solver.iterations, "keyframes": sol.solver.n_keyframes,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    cal = sim.calibration["sensors"]
    for p in sol.params:
        if p.estimated and p.name in cal.get(p.sensor, {}):
            err = np.asarray(p.value) - np.asarray(cal[p.sensor][p.name]["value"], float)
            out[p.key] = {"err": np.round(np.ravel(err), 6).tolist(),
                          "err_over_sigma": np.round(np.ravel(err / p.sigma), 2).tolist()
                          if p.sigma is not None else None}
    tr = sim.truth
    tt = tr.t_ns.to_numpy() * 1e-9
    t = sol.trajectory
    e = np.column_stack([t[a] - np.interp(t.t, tt, tr[a]) for a in "xyz"])
    out["ate_rmse_m"] = round(float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))), 4)
    return out


def run_log(minutes: float) -> dict:
    """Import a log written by bench/make_logs.py and calibrate it: the end-to-end time."""
    from roamcal.config import load_config
    from roamcal.io import load_stream
    from roamcal.vehicle.calibrate import calibrate

    folder = LOGS / f"drive_{minutes:g}min"
    cfg = load_config(folder / "config.yaml")
    t0 = time.perf_counter()
    stream = load_stream([folder / "drive.mcap"], cfg)
    t1 = time.perf_counter()
    sol = calibrate(stream, cfg)
    t2 = time.perf_counter()
    return {"minutes": minutes, "log": str(folder / "drive.mcap"), "import_s": round(t1 - t0, 2),
            "solve_s": round(t2 - t1, 2), "end_to_end_s": round(t2 - t0, 2),
            "iterations": sol.solver.iterations,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}


def run_husky(holdout_s: float = 60.0) -> dict:
    """Calibrate the real Husky log with 60 s of GNSS held out; report the error over them."""
    from roamcal.config import parse_config
    from roamcal.io import load_stream
    from roamcal.models.gnss import gnss_enu
    from roamcal.stream import SensorData
    from roamcal.vehicle.calibrate import calibrate

    cfg = parse_config(HUSKY_CONFIG)
    t0 = time.perf_counter()
    stream = load_stream([REAL], cfg)
    gps = stream["gps"]
    t = gps.t_s
    mid = t[0] + 0.5 * (t[-1] - t[0])
    hold = (t >= mid) & (t < mid + holdout_s)
    held = gps.table[hold].reset_index(drop=True)
    stream.sensors["gps"] = SensorData("gps", gps.kind, gps.table[~hold].reset_index(drop=True),
                                       gps.source, units=gps.units)
    sol = calibrate(stream, cfg)
    secs = time.perf_counter() - t0
    traj = sol.trajectory
    held_d = SensorData("gps", gps.kind, held, gps.source)
    enu = gnss_enu(held_d, sol.datum)
    lever = sol.param("gps", "lever_arm").value
    th = held_d.t_s
    q = np.column_stack([np.interp(th, traj.t, traj[a]) for a in ("qw", "qx", "qy", "qz")])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    r0 = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1)
    r1 = np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1)
    r2 = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    rot = np.stack([r0, r1, r2], axis=1)
    pos = np.column_stack([np.interp(th, traj.t, traj[a]) for a in "xyz"])
    err = pos + rot @ lever - enu
    horiz = np.hypot(err[:, 0], err[:, 1])
    return {"seconds": round(secs, 2), "held_out_fixes": int(hold.sum()),
            "holdout_horizontal_rmse_m": round(float(np.sqrt(np.mean(horiz ** 2))), 3),
            "holdout_horizontal_max_m": round(float(horiz.max()), 3),
            "params": {p.key: np.round(np.ravel(p.value), 4).tolist() for p in sol.params
                       if p.estimated},
            "iterations": sol.solver.iterations, "converged": sol.solver.converged,
            "notes": sol.notes}


def main() -> None:
    """Run each requested length in a child process and print one JSON line per run."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, nargs="*", default=[1, 10, 60])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--husky", action="store_true", help="also run the real Husky log")
    ap.add_argument("--mcap", action="store_true",
                    help="import bench/logs/drive_<N>min/drive.mcap (bench/make_logs.py) instead "
                         "of simulating in memory: end-to-end time")
    ap.add_argument("--child", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-husky", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child is not None:
        print(json.dumps(run_log(a.child) if a.mcap else run_one(a.child, a.seed)))
        return
    if a.child_husky:
        print(json.dumps(run_husky()))
        return
    for m in a.minutes:
        subprocess.run([sys.executable, __file__, "--child", str(m), "--seed", str(a.seed),
                        *(["--mcap"] if a.mcap else [])], check=False)
    if a.husky and REAL.exists():
        subprocess.run([sys.executable, __file__, "--child-husky"], check=False)


if __name__ == "__main__":
    main()
