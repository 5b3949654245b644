"""Benchmark: Imu messages per second imported from an uncompressed MCAP, against plain loops.

Writes (once, cached) an MCAP with N sensor_msgs/Imu messages (ROS 2 CDR, no compression) and
times, each as the median of several runs in this process:

- reading the file's bytes (the floor),
- mcap's own ``iter_messages`` without decoding,
- a plain rosbags loop deserializing every message (``AnyReader`` + ``deserialize``),
- ``roamcal.io.load_stream`` (the importer: columns, stamps, drops, sorting).

With ``--sim SECONDS`` it also times a simulated drive (IMU, GNSS, magnetometer, wheels
interleaved) written by ``roamcal.sim``; with ``--minutes 1 10 60`` it times the simulated
drives of bench/logs (made by ``python bench/make_logs.py``), so throughput can be compared
across log lengths. Run: ``python bench/bench_import.py [--messages N] [--minutes 1 10 60]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


def write_imu_mcap(path: Path, n: int, seed: int = 0) -> Path:
    """Write n Imu messages at 100 Hz into an uncompressed MCAP (skipped if already there)."""
    if path.exists() and path.with_suffix(".count").exists() and \
            path.with_suffix(".count").read_text() == str(n):
        return path
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    t = ts.types
    msgdef = ts.generate_msgdef("sensor_msgs/msg/Imu", ros_version=2)[0]
    rng = np.random.default_rng(seed)
    gyro = rng.normal(0, 0.1, (n, 3))
    accel = rng.normal(0, 0.5, (n, 3)) + np.array([0.0, 0.0, 9.81])
    cov = np.diag([1e-4, 1e-4, 1e-4]).ravel()
    ocov = np.zeros(9)
    ocov[0] = -1
    t0 = 1_700_000_000_000_000_000
    tmp = path.with_suffix(".tmp")
    with tmp.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE)
        w.start("ros2", "roamcal-bench")
        sid = w.register_schema("sensor_msgs/msg/Imu", "ros2msg", msgdef.encode())
        cid = w.register_channel("/imu/data", "cdr", sid)
        for i in range(n):
            stamp = t0 + i * 10_000_000
            msg = t["sensor_msgs/msg/Imu"](
                t["std_msgs/msg/Header"](t["builtin_interfaces/msg/Time"](
                    stamp // 10**9, stamp % 10**9), "imu_link"),
                t["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0), ocov,
                t["geometry_msgs/msg/Vector3"](*gyro[i]), cov,
                t["geometry_msgs/msg/Vector3"](*accel[i]), cov)
            w.add_message(cid, log_time=stamp, publish_time=stamp,
                          data=bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/Imu")))
        w.finish()
    tmp.replace(path)
    path.with_suffix(".count").write_text(str(n))
    return path


def median_time(fn: Callable[[], object], runs: int) -> tuple[float, object]:
    """Median wall time of fn over runs, and its last result."""
    times, result = [], None
    for _ in range(runs):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def read_bytes(path: Path) -> int:
    """Read the whole file (the floor of any importer)."""
    with path.open("rb") as fh:
        return len(fh.read())


def mcap_iterate(path: Path) -> int:
    """Iterate mcap's raw messages without decoding."""
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        return sum(1 for _ in make_reader(fh).iter_messages(log_time_order=False))


def rosbags_loop(path: Path) -> list[object]:
    """Deserialize every message with rosbags, keeping the angular velocities."""
    from rosbags.highlevel import AnyReader

    out = []
    with AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            out.append(getattr(msg, "angular_velocity", None))
    return out


def roamcal_import(path: Path) -> object:
    """Import the log into a MeasurementStream."""
    from roamcal.io import load_stream

    return load_stream([path])


def bench_file(path: Path, runs: int, baseline_runs: int, n_imu: int | None = None) -> None:
    """Time all readers on one file and print the comparison."""
    t_cold, _ = median_time(lambda: roamcal_import(path), 1)  # first call: imports, page cache
    t_read, _ = median_time(lambda: read_bytes(path), runs)
    t_mcap, n_msgs = median_time(lambda: mcap_iterate(path), baseline_runs)
    t_ros, ros = median_time(lambda: rosbags_loop(path), baseline_runs)
    t_ours, stream = median_time(lambda: roamcal_import(path), runs)
    n_total = int(n_msgs)  # type: ignore[arg-type]
    size = path.stat().st_size / 1e6
    print(f"\n{path.name}: {n_total} messages, {size:.1f} MB, median of {runs} runs "
          f"({baseline_runs} for the per-message loops)")
    rows = [("read file bytes", t_read), ("mcap iter_messages (no decode)", t_mcap),
            ("rosbags deserialize loop", t_ros), ("roamcal load_stream", t_ours)]
    for label, t in rows:
        print(f"  {label:32s} {t:8.3f} s  {n_total / t / 1e3:9.0f} k msgs/s")
    print(f"  (roamcal's first call in a fresh process, imports included: {t_cold:.3f} s)")
    print(f"  roamcal vs rosbags loop: {t_ros / t_ours:.1f}x faster; "
          f"vs reading the bytes: {t_ours / t_read:.1f}x the time")
    if n_imu is not None:
        imu = stream["imu_data"]  # type: ignore[index]
        first = ros[0]  # type: ignore[index]
        assert len(imu) == n_imu, (len(imu), n_imu)
        assert imu.values("gyro_x", "gyro_y", "gyro_z")[0].tolist() == [first.x, first.y,
                                                                        first.z]
        print(f"  Imu messages/s (roamcal): {n_imu / t_ours / 1e3:.0f} k  "
              f"(goal >= 500 k); values match rosbags")


def main() -> None:
    """Parse arguments and run the benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=300_000, help="Imu messages (>= 300k)")
    ap.add_argument("--runs", type=int, default=5, help="runs of the fast readers")
    ap.add_argument("--baseline-runs", type=int, default=3, help="runs of the slow loops")
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "roamcal-bench")
    ap.add_argument("--sim", type=float, default=0.0, metavar="SECONDS",
                    help="also time a simulated drive of this length (IMU 100 Hz + others)")
    ap.add_argument("--minutes", type=float, nargs="*", default=[],
                    help="also time bench/logs/drive_<N>min/drive.mcap (bench/make_logs.py)")
    args = ap.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    for minutes in args.minutes:
        log = Path(__file__).resolve().parent / "logs" / f"drive_{minutes:g}min" / "drive.mcap"
        if not log.exists():
            raise SystemExit(f"{log} is missing: run python bench/make_logs.py "
                             f"--minutes {minutes:g}")
        bench_file(log, args.runs, args.baseline_runs)
    if args.minutes:
        return
    path = write_imu_mcap(args.dir / f"imu_{args.messages}.mcap", args.messages)
    bench_file(path, args.runs, args.baseline_runs, n_imu=args.messages)
    if args.sim > 0:
        from roamcal import sim

        out = args.dir / f"sim_{int(args.sim)}"
        if not (out / "drive.mcap").exists():
            sim.simulate_to_dir(out, sim.SimOptions(duration_s=args.sim), formats=("mcap",))
        bench_file(out / "drive.mcap", args.runs, args.baseline_runs)


if __name__ == "__main__":
    main()
