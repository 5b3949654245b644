"""Byte-mutation fuzzing of the log readers through the CLI: no traceback, no hang, ever.

Simulates a short drive as MCAP, ROS 1 bag and ROS 2 bag, then runs ``roamcal inspect`` and
``roamcal calibrate`` on copies cut short, bit-flipped, zero-filled or with garbage inserted.
Every case must end in exit code 0, 1 or 2 with no traceback, within a timeout, change
nothing outside ``--out`` and leave a previous run's files intact (a failed ``--force`` run
into a folder holding one). Cases run in-process (the real entry point, ``roamcal.cli.main``)
and, every ``--subprocess-every``-th, as ``python -m roamcal`` in a child process, so a hang
or a crash of the interpreter is caught for real.

    python bench/fuzz.py --minutes 10          # prints the counts; exit 1 on any bad case

tests/test_fuzz.py runs a short, seeded version of the same cases.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

LOG_NAMES = {"mcap": "drive.mcap", "ros1": "drive.bag", "ros2": "drive_ros2"}
MUTATIONS = ("truncate", "flip", "zero", "insert")


@dataclass(frozen=True)
class Case:
    """One fuzz case: which log, how it is damaged, which command, in or out of process."""

    fmt: str
    mutation: str
    seed: int
    command: str  # inspect | calibrate | calibrate-force (into a folder holding a run)
    subprocess: bool = False

    @property
    def label(self) -> str:
        """Return a short name for reports."""
        how = "subprocess" if self.subprocess else "in-process"
        return f"{self.fmt}/{self.mutation}/{self.seed}/{self.command}/{how}"


@dataclass(frozen=True)
class Outcome:
    """What a case did: exit code (None: hung), whether it printed a traceback, what broke."""

    case: Case
    code: int | None
    traceback: bool
    problems: tuple[str, ...] = ()
    seconds: float = 0.0
    stderr_tail: str = ""

    @property
    def clean(self) -> bool:
        """True when the case kept every promise."""
        return not self.problems


@dataclass
class Tally:
    """Counts over a fuzz run."""

    cases: int = 0
    exits: Counter[int] = field(default_factory=Counter)
    tracebacks: int = 0
    hangs: int = 0
    other: int = 0  # outside --out changed, previous run damaged, exit code not 0/1/2
    bad: list[Outcome] = field(default_factory=list)

    def add(self, out: Outcome) -> None:
        """Count one outcome."""
        self.cases += 1
        if out.code is None:
            self.hangs += 1
        elif out.traceback:
            self.tracebacks += 1
        elif out.problems:
            self.other += 1
        else:
            self.exits[out.code] += 1
        if out.problems:
            self.bad.append(out)

    def lines(self) -> list[str]:
        """Return the counts as printed lines."""
        exits = ", ".join(f"exit {k}: {v}" for k, v in sorted(self.exits.items())) or "none"
        return [f"cases: {self.cases}", f"clean exits: {sum(self.exits.values())} ({exits})",
                f"tracebacks: {self.tracebacks}", f"hangs: {self.hangs}",
                f"other broken promises: {self.other}"]


# ----------------------------------------------------------------------------- the logs


def make_logs(folder: Path, duration_s: float = 12.0) -> Path:
    """Simulate the drive in every fuzzed format and calibrate it once (the previous run)."""
    from roamcal import pipeline, sim
    from roamcal.config import load_config

    folder.mkdir(parents=True, exist_ok=True)
    sim.simulate_to_dir(folder, sim.SimOptions(duration_s=duration_s, seed=0),
                        formats=("mcap", "ros1", "ros2"))
    with contextlib.redirect_stderr(io.StringIO()):
        pipeline.calibrate([folder / LOG_NAMES["mcap"]], load_config(folder / "config.yaml"),
                           folder / "previous_run")
    return folder


def _target(log: Path, rng: random.Random) -> Path:
    """Pick the file of a log to damage (a ROS 2 bag: its storage file or its metadata.yaml)."""
    if log.is_file():
        return log
    files = sorted(p for p in log.iterdir() if p.is_file())
    storage = [p for p in files if p.suffix != ".yaml"]
    return storage[0] if rng.random() < 0.8 and storage else files[-1]


def mutate(data: bytes, mutation: str, rng: random.Random) -> bytes:
    """Return a damaged copy of a file's bytes."""
    n = len(data)
    if mutation == "truncate":
        return data[:rng.randrange(0, n)]
    buf = bytearray(data)
    if mutation == "flip":
        for _ in range(rng.choice((1, 2, 8, 64))):
            i = rng.randrange(n)
            buf[i] ^= 1 << rng.randrange(8)
    elif mutation == "zero":
        start = rng.randrange(n)
        length = min(n - start, rng.choice((4, 64, 4096, 65536)))
        buf[start:start + length] = bytes(length)
    elif mutation == "insert":
        at = rng.randrange(n)
        buf[at:at] = rng.randbytes(rng.choice((1, 7, 100, 5000)))
    return bytes(buf)


def _digest_tree(root: Path, skip: Path) -> dict[str, str]:
    """Return SHA-256 of every file under root, except under ``skip``."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and skip not in p.parents:
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


# ----------------------------------------------------------------------------- running


class _Hang(Exception):
    """Raised by the alarm in an in-process case that ran past its timeout."""


def _alarm(signum: int, frame: object) -> None:
    raise _Hang


def run_in_process(args: list[str], timeout_s: float) -> tuple[int | None, bool, str]:
    """Run ``roamcal ARGS`` through the real entry point; return (code, traceback?, stderr)."""
    from roamcal.cli import main

    out, err = io.StringIO(), io.StringIO()
    code: int | None = 0
    crashed = False
    argv = sys.argv
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    try:
        sys.argv = ["roamcal", *args]
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except _Hang:
        code = None
    except BaseException as exc:  # a traceback: what the fuzzer hunts
        crashed = True
        code = 1
        err.write(f"Traceback (most recent call last): {type(exc).__name__}: {exc}\n")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        sys.argv = argv
    text = err.getvalue()
    return code, crashed or "Traceback (most recent call last)" in text, text


def run_subprocess(args: list[str], timeout_s: float) -> tuple[int | None, bool, str]:
    """Run ``python -m roamcal ARGS`` in a child process; return (code, traceback?, stderr)."""
    try:
        proc = subprocess.run([sys.executable, "-m", "roamcal", *args], capture_output=True,
                              text=True, timeout=timeout_s, stdin=subprocess.DEVNULL,
                              errors="replace")
    except subprocess.TimeoutExpired:
        return None, False, ""
    return proc.returncode, "Traceback (most recent call last)" in proc.stderr, proc.stderr


def run_case(case: Case, logs: Path, work: Path, timeout_s: float = 60.0) -> Outcome:
    """Damage a copy of one log, run the case's command on it, check every promise."""
    rng = random.Random(f"{case.fmt}-{case.mutation}-{case.seed}")
    root = work / f"case_{case.seed}"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    src = logs / LOG_NAMES[case.fmt]
    log = root / src.name
    if src.is_dir():
        shutil.copytree(src, log)
    else:
        shutil.copy2(src, log)
    victim = _target(log, rng)
    victim.write_bytes(mutate(victim.read_bytes(), case.mutation, rng))
    config = root / "config.yaml"
    shutil.copy2(logs / "config.yaml", config)
    out = root / "out"
    if case.command == "calibrate-force":
        shutil.copytree(logs / "previous_run", out)
    before = _digest_tree(root, out)
    previous = _digest_tree(out, root / "none") if out.exists() else {}
    if case.command == "inspect":
        args = ["inspect", str(log)]
    else:
        args = ["calibrate", str(log), "--config", str(config), "--out", str(out)]
        if case.command == "calibrate-force":
            args.append("--force")
    run = run_subprocess if case.subprocess else run_in_process
    tic = time.perf_counter()
    code, traceback, stderr = run(args, timeout_s)
    seconds = time.perf_counter() - tic
    problems = []
    if code is None:
        problems.append(f"hung (no exit within {timeout_s:g} s)")
    elif traceback:
        problems.append("printed a traceback")
    elif code not in (0, 1, 2):
        problems.append(f"exit code {code}")
    if code is not None and code != 0 and stderr.strip() and \
            len([ln for ln in stderr.splitlines() if "error:" in ln]) > 1:
        problems.append("more than one error line")
    if _digest_tree(root, out) != before:
        problems.append("changed files outside --out")
    if previous and code != 0 and _digest_tree(out, root / "none") != previous:
        problems.append("a failed --force run changed the previous run's files")
    tail = stderr.strip().splitlines()[-1][:300] if stderr.strip() else ""
    shutil.rmtree(root, ignore_errors=True)
    return Outcome(case, code, traceback, tuple(problems), seconds, tail)


def cases(seed: int, *, subprocess_every: int = 10, commands: tuple[str, ...] = (
          "inspect", "calibrate", "calibrate-force")) -> Iterator[Case]:
    """Yield cases forever, cycling formats, mutations and commands, seeded."""
    i = 0
    rng = random.Random(seed)
    while True:
        for fmt in LOG_NAMES:
            for mutation in MUTATIONS:
                yield Case(fmt, mutation, seed * 1_000_000 + i, rng.choice(commands),
                           subprocess=subprocess_every > 0 and i % subprocess_every == 0)
                i += 1


def main() -> int:
    """Run the fuzzer for --minutes and print the counts (exit 1 if any case broke a promise)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds per case")
    ap.add_argument("--subprocess-every", type=int, default=10)
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temp)")
    opts = ap.parse_args()
    import tempfile

    work = opts.work or Path(tempfile.mkdtemp(prefix="roamcal-fuzz-"))
    logs = make_logs(work / "logs")
    tally = Tally()
    by_kind: Counter[str] = Counter()
    end = time.monotonic() + opts.minutes * 60
    for case in cases(opts.seed, subprocess_every=opts.subprocess_every):
        if time.monotonic() >= end:
            break
        out = run_case(case, logs, work / "cases", opts.timeout)
        tally.add(out)
        by_kind[f"{case.fmt} {case.command} exit {out.code}"] += 1
        if out.problems:
            print(f"BAD {case.label}: {'; '.join(out.problems)} ({out.stderr_tail})",
                  flush=True)
    for line in tally.lines():
        print(line)
    for key, n in sorted(by_kind.items()):
        print(f"  {key}: {n}")
    if opts.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if tally.bad else 0


if __name__ == "__main__":
    os.environ.setdefault("COLUMNS", "200")
    sys.exit(main())
