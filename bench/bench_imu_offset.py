"""Benchmark an IMU mounted away from the base origin: calibration errors in their own sigmas.

Usage: python bench/bench_imu_offset.py [--duration 600] [--seed 1] [--json]

Simulates the same sloped drive (the simulator's terrain, slopes up to about 10°) twice: with the
IMU at about (1.0, 0.0, 0.9) m and a turned mounting (roll 180°, yaw 90°), and, as the reference,
with the same mounting at the base origin. The GNSS antenna stays at the simulator's lever arm.
Each drive is calibrated in its own process (the config starts 10 % off the truth) and one table
row is printed per parameter: the error and the error over the reported sigma.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time

import numpy as np

OFFSET = (1.0, 0.0, 0.9)
ROTATION = (math.pi, 0.0, math.pi / 2)  # roll 180°, yaw 90°
SCENARIOS = {"offset": OFFSET, "origin": (0.0, 0.0, 0.0)}


def _row(err: np.ndarray, sigma: np.ndarray | None) -> dict:
    """Return an error and its ratio to the sigma, both flattened."""
    ratio = None if sigma is None else np.ravel(err / sigma)
    return {"err": np.ravel(err).tolist(), "z": None if ratio is None else ratio.tolist()}


def run_one(scenario: str, duration_s: float, seed: int) -> dict:
    """Simulate and calibrate one drive; return every estimated parameter's error and the ATE."""
    from roamcal.config import parse_config
    from roamcal.sim import SimOptions, simulate
    from roamcal.vehicle.calibrate import calibrate

    sim = simulate(SimOptions(duration_s=duration_s, seed=seed,
                              imu_position=SCENARIOS[scenario], imu_rotation_rpy=ROTATION))
    t0 = time.perf_counter()
    sol = calibrate(sim.stream, parse_config(sim.config))
    out: dict = {"scenario": scenario, "solve_s": round(time.perf_counter() - t0, 2),
                 "iterations": sol.solver.iterations, "params": {}}
    cal = sim.calibration["sensors"]
    for p in sol.params:
        if p.estimated and p.name in cal.get(p.sensor, {}):
            truth = np.asarray(cal[p.sensor][p.name]["value"], float)
            out["params"][p.key] = {**_row(np.asarray(p.value) - truth, p.sigma),
                                    "truth": np.ravel(truth).tolist()}
    tr, t = sim.truth, sol.trajectory
    tt = tr.t_ns.to_numpy() * 1e-9
    e = np.column_stack([t[a] - np.interp(t.t, tt, tr[a]) for a in "xyz"])
    out["ate_m"] = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
    out["field_t"] = float(np.linalg.norm(sim.options.mag_field_t))
    return out


def _cells(res: dict) -> dict[str, tuple[str, str]]:
    """Return the table cells (error, max |error/sigma|) of one run, by row name."""
    ps = res["params"]

    def vec(key: str, fmt: str, scale: float = 1.0) -> tuple[str, str]:
        e = np.asarray(ps[key]["err"]) * scale
        z = ps[key]["z"]
        return (f"{np.linalg.norm(e):{fmt}}", "-" if z is None else f"{np.max(np.abs(z)):.1f}")

    def rel(key: str) -> tuple[str, str]:
        e = ps[key]["err"][0] / abs(ps[key]["truth"][0]) * 100
        return f"{e:+.3f} %", f"{ps[key]['z'][0]:+.1f}"

    rows = {"gyro bias |err| rad/s": vec("imu.gyro_bias", ".1e"),
            "accel bias |err| m/s^2": vec("imu.accel_bias", ".4f")}
    for i, ax in enumerate("xyz"):
        e, z = ps["gnss.lever_arm"]["err"][i], ps["gnss.lever_arm"]["z"][i]
        rows[f"lever arm {ax} cm"] = (f"{e * 100:+.2f}", f"{z:+.1f}")
    rows["k_speed"] = rel("wheels.k_speed")
    rows["k_steer"] = rel("wheels.k_steer")
    e, z = ps["wheels.steer_offset"]["err"][0], ps["wheels.steer_offset"]["z"][0]
    rows["steer_offset deg"] = (f"{math.degrees(e):+.4f}", f"{z:+.1f}")
    e = np.linalg.norm(ps["mag.hard_iron"]["err"]) / res["field_t"] * 100
    rows["hard iron % of field"] = (f"{e:.3f}", f"{np.max(np.abs(ps['mag.hard_iron']['z'])):.1f}")
    rows["soft iron max |err|"] = (f"{np.max(np.abs(ps['mag.soft_iron']['err'])):.4f}",
                                   f"{np.max(np.abs(ps['mag.soft_iron']['z'])):.1f}")
    rows["ATE m"] = (f"{res['ate_m']:.3f}", "")
    return rows


def main() -> None:
    """Run both scenarios in child processes and print the table (or the JSON lines)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print one JSON line per scenario")
    ap.add_argument("--child", choices=sorted(SCENARIOS), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(run_one(a.child, a.duration, a.seed)))
        return
    procs = {s: subprocess.Popen([sys.executable, __file__, "--child", s, "--duration",
                                  str(a.duration), "--seed", str(a.seed)],
                                 stdout=subprocess.PIPE, text=True) for s in SCENARIOS}
    res = {s: json.loads(p.communicate()[0].strip().splitlines()[-1]) for s, p in procs.items()}
    if a.json:
        for r in res.values():
            print(json.dumps(r))
        return
    cells = {s: _cells(r) for s, r in res.items()}
    print(f"{a.duration:g} s drive, seed {a.seed}; IMU at {OFFSET} m vs origin, mounting rpy "
          f"{np.degrees(ROTATION).round(0).tolist()} deg; error, max |error/sigma|")
    head = f"{'parameter':24s}" + "".join(f"{s + ' err':>14s}{'|e/s|':>7s}" for s in SCENARIOS)
    print(head)
    for name in cells["offset"]:
        print(f"{name:24s}" + "".join(f"{cells[s][name][0]:>14s}{cells[s][name][1]:>7s}"
                                      for s in SCENARIOS))
    print("solve s: " + ", ".join(f"{s} {r['solve_s']} ({r['iterations']} it)"
                                  for s, r in res.items()))


if __name__ == "__main__":
    main()
