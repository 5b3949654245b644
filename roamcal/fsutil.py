"""Atomic file output: write to a temporary file beside the target, then rename over it.

A run that fails or is killed mid-write leaves the previous file intact, never a half-written one.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO


def _umask() -> int:
    """Return the process umask (reading it requires setting it, so set it straight back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs: object) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success fsync and rename it over ``path``."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, mode, **kwargs) as fh:  # type: ignore[call-overload]
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write text to ``path`` atomically, as UTF-8.

    A file name that is not valid UTF-8 reaches the text as surrogate escapes (Python's
    ``os.fsdecode``); those are written back as the original bytes, so a log called
    ``drive\xff.mcap`` never costs the report or the batch summary.
    """
    with atomic_open(path, "w", encoding="utf-8", errors="surrogateescape") as fh:
        fh.write(text)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write bytes to ``path`` atomically."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def writable_folder_problem(folder: str | Path) -> str | None:
    """Say why ``folder`` cannot be made and written into, or return None if it can.

    Checks the way a run would fail, without leaving anything behind: a file where a folder
    must be (the folder itself or one of its parents), then making the folders and a probe file
    in them, which are removed again.
    """
    target = Path(folder)
    for part in (target, *target.parents):
        if part.exists() or part.is_symlink():
            if not part.is_dir():
                return (f"{part} is a file, not a folder" if part == target
                        else f"{part} is a file, so no folder can be made under it")
            break
    made: list[Path] = []
    try:
        for part in reversed((target, *target.parents)):
            if not part.exists():
                part.mkdir()
                made.append(part)
        fd, probe = tempfile.mkstemp(prefix=".roamcal-probe-", dir=target)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        return f"cannot make or write into it ({err.strerror or err})"
    finally:
        for part in reversed(made):
            with contextlib.suppress(OSError):
                part.rmdir()
    return None


def content_digest(path: str | Path) -> tuple[int, str]:
    """Return (bytes, SHA-256 hex) of a file, or of a folder's files (a ROS 2 bag) by name."""
    import hashlib

    p = Path(path)
    digest = hashlib.sha256()
    size = 0
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
    for f in files:
        if p.is_dir():
            digest.update(f.relative_to(p).as_posix().encode() + b"\0")
        with f.open("rb") as fh:
            while chunk := fh.read(1 << 20):
                digest.update(chunk)
                size += len(chunk)
    return size, digest.hexdigest()


def content_size(path: str | Path) -> int:
    """Return the bytes of a file, or of all files in a folder."""
    p = Path(path)
    if p.is_dir():
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return p.stat().st_size
