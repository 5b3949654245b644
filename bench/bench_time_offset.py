"""Sensor time offsets: a drive with late GNSS and wheel stamps, offsets estimated or not.

Prints one row per run: the GNSS and wheel time offsets (error and sigma, ms), the lever arm's
error and sigma (cm, x/y/z), k_speed's error and sigma (%) and the solve time. Run as
``python bench/bench_time_offset.py [--duration 600] [--gnss-lag 0.15] [--wheel-lag 0.05]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from roamcal import sim
from roamcal.config import parse_config
from roamcal.vehicle.calibrate import calibrate


def run(opts: sim.SimOptions, estimate: bool) -> dict[str, object]:
    """Calibrate the simulated drive; return the figures of one table row."""
    r = sim.simulate(opts)
    cfg = r.config
    for s in cfg["sensors"].values():
        s["estimate"] = [p for p in s["estimate"] if p != "time_offset"]
        if estimate and s["kind"] in ("gnss", "ackermann"):
            s["estimate"].append("time_offset")
    tic = time.perf_counter()
    sol = calibrate(r.stream, parse_config(cfg, "<bench>"))
    took = time.perf_counter() - tic
    truth = r.calibration["sensors"]
    p = {q.key: q for q in sol.params}

    def err(key: str, sensor: str, name: str) -> tuple[np.ndarray, np.ndarray | None]:
        q = p[key]
        return (np.asarray(q.value, float) - np.asarray(truth[sensor][name]["value"], float),
                None if q.sigma is None else np.asarray(q.sigma, float))

    return {"to_g": err("gnss.time_offset", "gnss", "time_offset"),
            "to_w": err("wheels.time_offset", "wheels", "time_offset"),
            "lever": err("gnss.lever_arm", "gnss", "lever_arm"),
            "k": err("wheels.k_speed", "wheels", "k_speed"),
            "k_true": truth["wheels"]["k_speed"]["value"], "time": took,
            "lag_note": any("stamp lag" in n for n in sol.notes)}


def _ms(e: tuple[np.ndarray, np.ndarray | None]) -> str:
    v, s = e
    return f"{1e3 * float(v):+7.1f} ± {1e3 * float(s):5.1f}" if s is not None else \
        f"{1e3 * float(v):+7.1f} (fixed)"


def main() -> None:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--gnss-lag", type=float, default=0.15)
    ap.add_argument("--wheel-lag", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    opts = sim.SimOptions(duration_s=a.duration, seed=a.seed, gnss_lag_s=a.gnss_lag,
                          wheel_lag_s=a.wheel_lag)
    print(f"{a.duration:g} s drive, seed {a.seed}, GNSS lag {a.gnss_lag:g} s, wheel lag "
          f"{a.wheel_lag:g} s (errors are estimate − truth; fixed offsets stay at 0)")
    print("| time_offset | GNSS offset err ± σ (ms) | wheel offset err ± σ (ms) | lever arm "
          "err x/y/z (cm) | lever σ x/y/z (cm) | k_speed err ± σ (%) | lag note | solve (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for estimate in (True, False):
        f = run(opts, estimate)
        lv, ls = f["lever"]
        kv, ks = f["k"]
        kt = float(f["k_true"])
        print(f"| {'estimated' if estimate else 'not estimated'} | {_ms(f['to_g'])} | "
              f"{_ms(f['to_w'])} | {' / '.join(f'{100 * x:+.1f}' for x in lv)} | "
              f"{' / '.join(f'{100 * x:.1f}' for x in ls)} | "
              f"{100 * float(kv) / kt:+.3f} ± {100 * float(ks) / kt:.3f} | "
              f"{'yes' if f['lag_note'] else 'no'} | {f['time']:.1f} |")


if __name__ == "__main__":
    main()
