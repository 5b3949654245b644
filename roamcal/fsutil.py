"""Atomic file output, the output folder's lock, and the checks of paths before a run.

Every file is written to a temporary file beside the target, then renamed over it: a run that
fails or is killed mid-write leaves the previous file intact, never a half-written one. A write
that the file system refuses (full disk, read-only mount, a folder in the file's place) is a
:class:`WriteError` naming the file, so the CLI prints one line. :func:`folder_lock` keeps two
runs out of one output folder.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

from roamcal.errors import LogReadError, RoamcalError

#: The lock file a run keeps in its output folder while it runs (it holds the run's pid).
LOCK_FILE = ".roamcal.lock"

#: What to do about a write the file system refused, by errno.
_ADVICE = {errno.ENOSPC: "the disk is full; free space or pass another --out",
           errno.EDQUOT: "the disk quota is used up; free space or pass another --out",
           errno.EROFS: "the file system is read-only; pass another --out",
           errno.EACCES: "permission denied; pass --out a folder you can write to",
           errno.EPERM: "not permitted; pass --out a folder you can write to",
           errno.EISDIR: "a folder is in its place; remove or rename that folder",
           errno.ENOTDIR: "a file is in the place of a folder on its path"}


class WriteError(RoamcalError, OSError):
    """An output cannot be written: full disk, read-only mount, a folder in a file's place.

    Also an OSError, so code that handles a failed write as such keeps doing so.
    """


class FolderInUse(WriteError):
    """Another roamcal run holds the output folder's lock."""


def write_problem(err: OSError) -> str:
    """Return what a refused write means and what to do, in words (from its errno)."""
    why = err.strerror or " ".join(str(err).split()) or type(err).__name__
    advice = _ADVICE.get(err.errno or 0)
    return f"{why}: {advice}" if advice else why


def write_error(target: str | Path, err: OSError) -> WriteError:
    """Return the one-line WriteError of a refused write of ``target``."""
    return WriteError(f"{target}: cannot write it ({write_problem(err)})")


def _umask() -> int:
    """Return the process umask (reading it requires setting it, so set it straight back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs: object) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success fsync and rename it over ``path``.

    A write the file system refuses (the temporary file, the data, the rename) raises
    :class:`WriteError` naming ``path``; an OSError of another file in the body passes as it is.
    """
    target = Path(path)
    if target.is_dir():
        raise WriteError(f"{target}: is a folder where roamcal writes a file; remove or rename "
                         f"it, or pass another output path")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as err:
        raise write_error(target, err) from None
    try:
        with os.fdopen(fd, mode, **kwargs) as fh:  # type: ignore[call-overload]
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, target)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(err, OSError) and not isinstance(err, WriteError) \
                and err.filename in (None, tmp, str(target), target):  # not another file's
            raise write_error(target, err) from None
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
        if part.is_symlink() and not part.exists():
            return f"{part} is a link to {os.readlink(part)}, which does not exist"
        if part.exists():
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


def require_writable_folder(folder: str | Path, option: str = "--out") -> None:
    """Refuse (WriteError) a folder that cannot be made and written into, saying why."""
    problem = writable_folder_problem(folder)
    if problem is not None:
        raise WriteError(f"{option} {folder}: {problem}; pass {option} a folder you can write to")


def check_log_paths(logs: Iterable[str | Path]) -> None:
    """Refuse a log that is neither a regular file nor a folder (a FIFO, a device, a socket).

    Checked with ``stat`` before anything opens it: reading a FIFO waits for a writer forever
    and a device such as /dev/zero never ends. A missing log is left to the readers.
    """
    for log in logs:
        try:
            mode = os.stat(log).st_mode
        except OSError:
            continue
        if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
            raise LogReadError(str(log), f"is a {_file_kind(mode)}, not a log file; give the "
                                         f"path of an MCAP file, a ROS bag or a CSV file")


def _file_kind(mode: int) -> str:
    """Return the name of a non-regular file's type."""
    for test, name in ((stat.S_ISFIFO, "FIFO (named pipe)"), (stat.S_ISCHR, "character device"),
                       (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket")):
        if test(mode):
            return name
    return "special file"


# ----------------------------------------------------------------------------- the folder lock

_HELD: dict[str, int] = {}  # folders this process holds the lock of → nesting depth


def _lock_holder(path: Path) -> str:
    """Return who holds a lock file, as ``pid N`` (or ``another roamcal run``)."""
    try:
        pid = path.read_text(encoding="ascii", errors="replace").split()[0]
    except (OSError, IndexError):
        return "another roamcal run"
    return f"pid {pid}" if pid.isdigit() else "another roamcal run"


def _pid_alive(pid: int) -> bool:
    """Return True if a process with this id runs (a lock without flock: the fallback)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _in_use(folder: Path, holder: str) -> FolderInUse:
    """Return the one-line refusal of a folder another run holds."""
    return FolderInUse(f"{folder} is in use by another roamcal run ({holder}); wait for it to "
                       f"finish, or pass another --out")


def _take_lock(path: Path, folder: Path) -> int:
    """Take the folder's lock file; return its descriptor (FolderInUse if held).

    ``flock`` is released by the kernel when its holder dies, so a stale lock file (a killed
    run's) never blocks. A lock file replaced while we waited (its holder removes it on
    release) is taken again, so two runs never hold two different files. Where the file system
    has no flock, a lock file whose pid runs counts as held.
    """
    import fcntl

    for _ in range(50):
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _in_use(folder, _lock_holder(path)) from None
        except OSError:  # no flock here (some network file systems): trust a live pid
            holder = _lock_holder(path)
            if holder.startswith("pid ") and int(holder[4:]) != os.getpid() \
                    and _pid_alive(int(holder[4:])):
                os.close(fd)
                raise _in_use(folder, holder) from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            return fd
        os.close(fd)
    raise FolderInUse(f"{folder}: cannot take its lock ({LOCK_FILE} keeps changing); pass "
                      f"another --out")


@contextlib.contextmanager
def folder_lock(folder: str | Path) -> Iterator[Path]:
    """Hold ``folder``'s lock (``.roamcal.lock``, holding the pid) while the block runs.

    A second run into the same folder raises :class:`FolderInUse` at once, naming the pid of
    the first. The folder is made if missing (and removed again on release if this run left
    it empty). Re-entrant within a process: a run that holds the lock may take it again (the
    CLI around the run, the writers inside it).
    """
    target = Path(folder)
    key = os.path.realpath(target)
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield target
        finally:
            _HELD[key] -= 1
        return
    made = [p for p in reversed((target, *target.parents)) if not p.exists()]
    lock = target / LOCK_FILE
    try:
        target.mkdir(parents=True, exist_ok=True)
        fd = _take_lock(lock, target)
    except BaseException as err:
        _remove_empty(made)
        if isinstance(err, OSError) and not isinstance(err, RoamcalError):
            raise WriteError(f"{target}: cannot make it or its lock file "
                             f"({write_problem(err)})") from None
        raise
    _HELD[key] = 1
    try:
        yield target
    finally:
        del _HELD[key]
        with contextlib.suppress(OSError):
            lock.unlink()
        os.close(fd)
        _remove_empty(made)


def _remove_empty(made: list[Path]) -> None:
    """Remove the folders a run made (deepest first) where it left them empty."""
    for part in reversed(made):
        with contextlib.suppress(OSError):
            part.rmdir()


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
