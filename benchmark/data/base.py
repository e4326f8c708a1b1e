"""The dataset adapter interface: raw files in, one canonical track table out."""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from benchmark.errors import BadInput


@dataclass
class TrackData:
    """A validated canonical track table plus what is known about each recording.

    tracks: see benchmark.data.schema (metres, seconds, lane 1 = leftmost).
    recordings: {recording number: {"location": "us-101" | "i-80" | ..., "source": file name, ...}}
    meta: free-form dataset facts (e.g. a simulator's seed and ground-truth driver styles).
    """

    tracks: pd.DataFrame
    recordings: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def location_of(self, recording: int) -> str:
        return self.recordings.get(int(recording), {}).get("location", "")


class DatasetAdapter(ABC):
    """One dataset format. Subclasses convert units here and nowhere else.

    `version` goes into the cache key: bump it whenever the table an adapter produces changes.
    """

    name: str = "?"
    description: str = ""
    version: str = "1"
    available: bool = True
    unavailable_reason: str = ""
    needs_data_dir: bool = True
    # What a protocol may need of the canonical table, known without reading it (a cross-dataset
    # run refuses unbridgeable pairs before loading): lane ids (False: none, e.g. a roundabout) and
    # the frame rate in Hz (None: not fixed by the format; see frame_rate_hz).
    has_lanes: bool = True
    rate_hz: float | None = None

    def frame_rate_hz(self, data_dir, options: dict) -> float | None:
        """The frame rate of the canonical table `load` gives for these files, None if unknown
        before loading. Default: the class's `rate_hz`."""
        return self.rate_hz

    @abstractmethod
    def files(self, data_dir: Path, options: dict) -> list[Path]:
        """The raw files `load` will read, sorted; raise BadInput if there are none."""

    @abstractmethod
    def load(self, data_dir: Path, options: dict, progress: bool = True) -> TrackData:
        """Read every file into one validated TrackData."""

    def fingerprint(self, data_dir: Path, options: dict) -> str:
        """Hash of the adapter version, options and the raw files' names, sizes and contents."""
        h = hashlib.sha256(f"{self.name}:{self.version}:{sorted(options.items())}".encode())
        for path in self.files(data_dir, options):
            try:
                h.update(f"{path.name}:{path.stat().st_size}".encode())
                with open(path, "rb") as fh:
                    for chunk in iter(lambda: fh.read(1 << 22), b""):
                        h.update(chunk)
            except OSError as exc:                 # permissions, a vanished file, an I/O error
                raise BadInput(path, f"cannot be read ({exc.strerror or exc})") from None
        return h.hexdigest()[:20]


def require_dir(data_dir) -> Path:
    """The directory as a Path, or BadInput if it is missing."""
    if data_dir is None:
        raise BadInput("--data-dir", "this dataset needs --data-dir DIR (a directory of raw files)")
    path = Path(data_dir)
    if not path.is_dir():
        raise BadInput(path, "no such directory")
    return path
