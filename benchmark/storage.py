"""Files on disk: checksums of stored arrays, temporary names that a later run can clean up,
free-space checks and write errors as one line.

Checksums are size + CRC-32 of the whole file (zlib.crc32, streamed in 4 MiB blocks). The size is
compared first (free); the CRC reads every byte, so a block of zeros anywhere in an array is found,
which a hash of sampled blocks would miss. CRC-32 detects every burst error up to 32 bits and
misses a random corruption with probability 2^-32: it guards against disks, copies and
interrupted writes, not against someone forging a file.

Temporary names (and the removal of those a killed run left) are benchmark.files'.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import zlib
from pathlib import Path

from benchmark.errors import BenchError

BLOCK = 1 << 22


def crc32_file(path) -> str:
    """CRC-32 of the file's bytes, as 8 hex digits."""
    crc = 0
    buf = bytearray(BLOCK)
    view = memoryview(buf)
    with open(path, "rb", buffering=0) as fh:
        while True:
            n = fh.readinto(buf)
            if not n:
                break
            crc = zlib.crc32(view[:n], crc)
    return f"{crc & 0xFFFFFFFF:08x}"


def file_record(path) -> dict:
    """{"size": bytes, "crc32": hex} of one file."""
    return {"size": os.path.getsize(path), "crc32": crc32_file(path)}


def record_files(directory, names) -> dict:
    """{name: file_record} of the named files in `directory`."""
    return {name: file_record(Path(directory) / name) for name in sorted(names)}


def check_files(directory, records: dict) -> tuple[str, str] | None:
    """None when every recorded file has its size and CRC; else (file name, what is wrong) of the
    first one that differs (missing, size or checksum). An empty record is ("", ...)."""
    directory = Path(directory)
    if not isinstance(records, dict) or not records:
        return "", "no checksums stored with it"
    for name, record in sorted(records.items()):
        path = directory / name
        try:
            size = os.path.getsize(path)
        except OSError:
            return name, "is missing"
        written = record.get("size") if isinstance(record, dict) else None
        if size != written:
            return name, f"has {size} bytes, {written} were written"
        try:
            crc = crc32_file(path)
        except OSError as exc:
            return name, f"cannot be read ({exc.strerror or exc})"
        if crc != record.get("crc32"):
            return name, "does not match the checksum stored when it was written"
    return None


def describe(problem: tuple[str, str]) -> str:
    name, what = problem
    return f"{name} {what}" if name else what


# ---------------------------------------------------------------------------------------------
# Space and write errors

def write_error(path, exc: OSError, what: str = "cannot write") -> BenchError:
    """A one-line BenchError for an OSError raised while writing `path`."""
    reason = exc.strerror or str(exc)
    return BenchError(f"{path}: {what} ({reason})")


def check_free_space(directory, need_bytes: int, what: str) -> None:
    """BenchError unless `directory`'s file system has `need_bytes` free (plus 64 KiB of slack)."""
    try:
        free = shutil.disk_usage(directory).free
    except OSError as exc:
        raise write_error(directory, exc, "cannot check free space") from None
    if free < need_bytes + (1 << 16):
        raise BenchError(f"{directory}: not enough free space for {what}: {_mb(need_bytes)} needed, "
                         f"{_mb(free)} free")


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB" if n >= 1e5 else f"{n} bytes"


def check_writable_dir(path, flag: str = "--out") -> None:
    """BenchError unless `path` is (or can be created as) a directory this process can write to.

    Tried by creating and deleting a file in it: permission bits do not tell for root or for a
    read-only mount.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise BenchError(f"{flag} {path}: exists and is not a directory")
    probe = path / f".write-test.{os.getpid()}"
    created = [d for d in (path, *path.parents) if not d.exists()]   # removed again: a refused run leaves nothing
    try:
        path.mkdir(parents=True, exist_ok=True)
        os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        os.unlink(probe)
    except OSError as exc:
        raise BenchError(f"{flag} {path}: not writable ({exc.strerror or exc})") from None
    finally:
        for directory in created:
            with contextlib.suppress(OSError):
                directory.rmdir()
