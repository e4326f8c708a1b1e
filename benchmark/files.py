"""Writing files and directories atomically: a reader, or a run killed half-way, sees the old
version or the new one, never a half-written one.

Everything is written under a temporary name in the target's own directory (the same file
system, so the final rename is atomic) and renamed into place only when complete; on an error the
temporary is removed and the target is left as it was. A temporary name carries the writer's
process id (`.<name>.<pid>-<random>`): the next writer of the same target removes those whose
process is gone (a run killed mid-write), and keeps those of a concurrent run.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from benchmark.errors import BenchError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()          # what open() would give a new file (mkstemp gives 0600)


@contextmanager
def atomic_write(path, mode: str = "wb") -> Iterator:
    """An open file (`mode` "wb" or "w") whose contents replace `path` when the block ends without
    an error. The parent directory is created if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_temp_prefix(path), suffix=".tmp")
    try:
        os.chmod(tmp, _FILE_MODE)
        with os.fdopen(fd, mode) as fh:
            yield fh
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text_atomic(path, text: str) -> None:
    """`Path.write_text`, atomically: a reader (or a run stopped half-way) sees the old text or `text`."""
    with atomic_write(path, "w") as fh:
        fh.write(text)


def temporary_sibling_dir(path) -> Path:
    """A new empty directory next to `path` (the parent is created if needed), for `replace_dir`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    return Path(tempfile.mkdtemp(dir=path.parent, prefix=_temp_prefix(path)))


def _temp_prefix(path: Path) -> str:
    return f".{path.name}.{os.getpid()}-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):     # gone, or not a process id at all
        return False
    except PermissionError:                         # someone else's running process
        return True
    return True


def remove_stale(path) -> list[Path]:
    """Delete the temporaries `.<name>.<pid>-*` next to `path` whose process no longer runs."""
    path = Path(path)
    prefix = f".{path.name}."
    removed = []
    try:
        entries = [e for e in path.parent.iterdir() if e.name.startswith(prefix)]
    except OSError:
        return removed
    for entry in entries:
        pid = entry.name[len(prefix):].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid() or _pid_alive(int(pid)):
            continue
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
        except OSError:
            pass
    return removed


def replace_dir(tmp: Path, path) -> None:
    """Move the complete directory `tmp` to `path`, replacing what is there."""
    path = Path(path)
    if path.exists():
        shutil.rmtree(path)
    Path(tmp).rename(path)


@contextmanager
def atomic_dir(path) -> Iterator[Path]:
    """A temporary directory to fill; it replaces `path` when the block ends without an error."""
    tmp = temporary_sibling_dir(path)
    try:
        yield tmp
        replace_dir(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


LOCK_ATTEMPTS, LOCK_RETRY_S = 5, 0.1


class InUse(BenchError):
    """Another running process holds the lock of the work asked for (exit code 1: not bad input)."""

    exit_code = 1


def _fcntl():
    """The fcntl module, or None on a platform without it (not POSIX: nothing to lock with)."""
    try:
        import fcntl
    except ImportError:
        return None
    return fcntl


def _try_lock(fcntl, fh) -> bool:
    """Take the exclusive lock of open file `fh` if it is free; False if another holds it."""
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def lock_holder(lock_path) -> str | None:
    """Who holds the `exclusive` lock at `lock_path` ("pid N, since ..."), None if nobody does (or
    the platform has no fcntl). Takes the lock for an instant when it is free."""
    fcntl, path = _fcntl(), Path(lock_path)
    if fcntl is None or not path.is_file():
        return None
    with open(path) as fh:
        if not _try_lock(fcntl, fh):
            return fh.read().strip() or "pid unknown"
        fcntl.flock(fh, fcntl.LOCK_UN)
    return None


@contextmanager
def exclusive(lock_path, what: str) -> Iterator[None]:
    """Hold an exclusive lock on `lock_path` (created) for the block, or raise InUse naming the
    process that holds it, so that two runs never train or score the same configuration at once.

    The lock is the operating system's (fcntl.flock): it goes with its holder's process, so a killed
    run leaves none behind and the file's presence means nothing. The file records the holder's
    pid and start time for the message. On a platform without fcntl the block runs unlocked.
    """
    fcntl = _fcntl()
    if fcntl is None:
        yield
        return
    path = Path(lock_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        for attempt in range(LOCK_ATTEMPTS):
            if _try_lock(fcntl, fh):
                break
            if attempt + 1 < LOCK_ATTEMPTS:         # `lock_holder` holds a free lock for an instant
                time.sleep(LOCK_RETRY_S)
                continue
            fh.seek(0)
            holder = fh.read().strip() or "pid unknown"
            raise InUse(f"{what} is being run by another bench process ({holder}; lock {path}): "
                        "wait for it or stop it, then rerun")
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}, since {time.strftime('%Y-%m-%d %H:%M:%S %Z')}\n")
        fh.flush()
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
