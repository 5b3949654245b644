"""Benchmark ``roamcal track``: fixed-lag latency, GNSS-outage drift, and the real Husky log.

Usage: python bench/bench_track.py [--minutes 5] [--lag 5] [--smoother incremental] [--no-husky]

Simulated: a drive is calibrated (10 % off start), then a second drive (another seed) is tracked
with that calibration held fixed and a 30 s GNSS outage in the middle; printed: batch ATE vs
truth, the largest position error inside the outage (batch and fixed-lag causal), the fixed-lag
per-update latency (p50/p99/max, 10 Hz keyframes) and the causal/smoothed departure from the
batch track. Real: the Husky bag (../shared/data/real/husky_gps_imu_odom.bag) with 60 s of fixes
cut from the middle: calibrated without them, tracked without them, error against them.
One JSON line per run.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from husky import HUSKY_CONFIG, REAL  # bench/ is on sys.path when a bench script runs


def _truth_error(traj, truth) -> np.ndarray:
    """Return the 3-D position error (N,) of a trajectory against the simulator's truth."""
    tt = truth.t_ns.to_numpy() * 1e-9
    e = np.column_stack([traj[a] - np.interp(traj.t, tt, truth[a]) for a in "xyz"])
    return np.linalg.norm(e, axis=1)


def run_sim(minutes: float, lag_s: float, smoother: str, seed: int = 11) -> dict:
    """Calibrate one simulated drive, track another with a 30 s outage; measure everything."""
    from roamcal.config import parse_config
    from roamcal.report.calibration import calibration_doc
    from roamcal.sim import SimOptions, simulate
    from roamcal.track import TrackMode, TrackOptions, track_stream, tracking_config
    from roamcal.vehicle.calibrate import calibrate

    cal_sim = simulate(SimOptions(duration_s=180.0, seed=seed))
    cal_cfg = parse_config(cal_sim.config)
    cal = calibration_doc(calibrate(cal_sim.stream, cal_cfg), config=cal_cfg)
    dur = minutes * 60.0
    gap = (0.5 * dur - 15.0, 0.5 * dur + 15.0)
    sim = simulate(SimOptions(duration_s=dur, seed=seed + 1))
    cfg, _ = tracking_config(parse_config(sim.config), cal)
    tic = time.perf_counter()
    res = track_stream(sim.stream, cfg, TrackOptions(mode=TrackMode.FIXED_LAG, lag_s=lag_s,
                                                     smoother=smoother, drop_gnss=(gap,)))
    secs = time.perf_counter() - tic
    fl = res.fixed_lag
    out: dict = {"run": "sim", "minutes": minutes, "lag_s": lag_s, "smoother": smoother,
                 "keyframes": len(fl.causal), "seconds": round(secs, 2),
                 "latency_ms": {k: round(v, 3) if isinstance(v, float) else v
                                for k, v in fl.latency_stats().items()},
                 "departure_from_batch_m": {k: round(v, 4) for k, v in fl.departure.items()}}
    t0 = sim.truth.t_ns.iloc[0] * 1e-9
    for name, traj in (("batch", res.batch.trajectory), ("causal", fl.causal),
                       ("smoothed", fl.smoothed)):
        err = _truth_error(traj, sim.truth)
        rel = traj.t.to_numpy() - t0
        inside = (rel >= gap[0]) & (rel <= gap[1])
        out[f"{name}_ate_rmse_m"] = round(float(np.sqrt(np.mean(err ** 2))), 4)
        out[f"{name}_outage_max_error_m"] = round(float(err[inside].max()), 4)
    out["gaps"] = [g.as_dict() for g in res.gaps]
    return out


def run_husky(lag_s: float, smoother: str, holdout_s: float = 60.0) -> dict:
    """Calibrate and track the Husky bag with 60 s of fixes cut mid-run; error against them."""
    from roamcal.config import parse_config
    from roamcal.io import load_stream
    from roamcal.report.calibration import calibration_doc
    from roamcal.track import TrackMode, TrackOptions, drop_gnss, track_stream, tracking_config
    from roamcal.vehicle.calibrate import calibrate

    cfg = parse_config(HUSKY_CONFIG)
    stream = load_stream([REAL], cfg)
    t_rel = (stream["gps"].t_ns - stream.t0_ns) * 1e-9
    mid = 0.5 * (t_rel[0] + t_rel[-1])
    window = (float(mid), float(mid + holdout_s))
    cut, _ = drop_gnss(stream, (window,))
    tic = time.perf_counter()
    cal = calibration_doc(calibrate(cut, cfg), config=cfg)
    cal_s = time.perf_counter() - tic
    tcfg, _ = tracking_config(cfg, cal)
    tic = time.perf_counter()
    res = track_stream(stream, tcfg, TrackOptions(mode=TrackMode.FIXED_LAG, lag_s=lag_s,
                                                  smoother=smoother, drop_gnss=(window,)))
    secs = time.perf_counter() - tic
    fl = res.fixed_lag
    gap = next(g for g in res.gaps if g.cut)
    from roamcal.track import drift_report

    batch_gap = next(g for g in drift_report(res.batch, res.stream, res.held_out, (window,))
                     if g.cut)
    return {"run": "husky", "window_s": [round(w, 1) for w in window],
            "calibrate_s": round(cal_s, 2), "track_s": round(secs, 2),
            "held_out_fixes": gap.held_out, "distance_m": round(gap.distance_m, 1),
            "batch_holdout_rms_m": round(batch_gap.rms_m, 3),
            "batch_holdout_max_m": round(batch_gap.max_m, 3),
            "fixed_lag_smoothed_holdout_rms_m": round(gap.rms_m, 3),
            "fixed_lag_smoothed_holdout_max_m": round(gap.max_m, 3),
            "fixed_lag_causal_end_m": round(gap.causal_end_m, 3)
            if gap.causal_end_m is not None else None,
            "dead_reckoning_at_next_fix_m": round(gap.dead_reckoning_m, 3)
            if gap.dead_reckoning_m is not None else None,
            "gaps": [g.as_dict() for g in res.gaps],
            "latency_ms": {k: round(v, 3) if isinstance(v, float) else v
                           for k, v in fl.latency_stats().items()},
            "departure_from_batch_m": {k: round(v, 4) for k, v in fl.departure.items()},
            "notes": res.solution.notes}


def main() -> None:
    """Run the simulated and real benchmarks; print one JSON line each."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, nargs="*", default=[5.0])
    ap.add_argument("--lag", type=float, default=5.0)
    ap.add_argument("--smoother", default="incremental", choices=["incremental", "batch"])
    ap.add_argument("--no-husky", action="store_true")
    a = ap.parse_args()
    for m in a.minutes:
        print(json.dumps(run_sim(m, a.lag, a.smoother)), flush=True)
    if not a.no_husky and REAL.exists():
        print(json.dumps(run_husky(a.lag, a.smoother)), flush=True)


if __name__ == "__main__":
    main()
