"""The dataset adapter interface: raw files in, one canonical track table out."""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from pathlib import Path

from benchmark.errors import BadInput, BenchError
from benchmark.tracks import TrackData  # the adapters' output type, defined in the core

__all__ = ["DatasetAdapter", "TrackData", "require_dir"]


class DatasetAdapter(ABC):
    """One dataset format. Subclasses convert units here and nowhere else.

    Every attribute and method the core reads from an adapter is declared here with its default;
    a subclass overrides only what differs (`benchmark.testing.check_adapter` checks the result).
    """

    name: str = "?"
    """The registered name (the `bench.datasets` entry point's name)."""
    description: str = ""
    """One line for `bench list`."""
    version: str = "1"
    """Goes into the cache key: bump it whenever the table (or index) the adapter produces changes."""
    available: bool = True
    """False when the format cannot be read here (e.g. a missing optional dependency)."""
    unavailable_reason: str = ""
    """Why it is not available, in one line (shown by the CLI when `available` is False)."""
    needs_data_dir: bool = True
    """False when the adapter makes its data without a --data-dir (a simulator with a default
    directory); `bench data compare` then accepts a side without one."""
    option_names: tuple[str, ...] = ()
    """The dataset options this adapter reads (`--set KEY=VALUE` with no model prefix): they go into
    `options` of `files`, `load` and `index`; any other bare key must be a protocol field."""
    allow_unusable_recordings: bool = False
    """True when recordings that yield no sample are expected (short scenes by design): the runner
    then warns about them instead of refusing the data (unless no recording yields a sample)."""
    prewindowed: bool = False
    reported_as: tuple[str, str] | None = None
    """(dataset name in the BAT paper's tables, leaderboards/reported/bat2024_*.csv; label of those
    rows) when this dataset's leaderboards show the paper's reported numbers beside the measured
    ones, e.g. ("NGSIM", "reported on NGSIM") for data that stands in for NGSIM; None shows none."""
    """True when the files hold windowed samples, not tracks (the CS-LSTM .mat layouts): the core
    then reads them only through `index`, since `load` cannot give a track table."""
    has_lanes: bool = True
    """False when the canonical table has no lane ids (a roundabout): a transfer run refuses a
    protocol that reads lanes before loading anything (benchmark.transfer)."""
    rate_hz: float | None = None
    """Frame rate (Hz) of the canonical table, when the format fixes it; None: see frame_rate_hz."""

    def frame_rate_hz(self, data_dir, options: dict) -> float | None:
        """The frame rate of the canonical table `load` gives for these files, None if unknown
        before loading. Default: the class's `rate_hz`."""
        return self.rate_hz

    @abstractmethod
    def files(self, data_dir: Path, options: dict) -> list[Path]:
        """The raw files `load` will read, in a fixed order; raise BadInput if there are none."""

    @abstractmethod
    def load(self, data_dir: Path, options: dict, progress: bool = True) -> TrackData:
        """Read every file into one validated TrackData."""

    def index(self, data_dir: Path, options: dict, protocol, progress: bool = True):
        """(TrackArrays, SampleIndex, recordings) of the windowed samples under `protocol` (cached
        by benchmark.cache). The default windows `load`'s table with benchmark.windowing; formats
        that bring their own windows (`prewindowed`) override it."""
        from benchmark.windowing import build_index

        data = self.load(data_dir, options, progress=progress)
        tracks, index = build_index(data, protocol, progress=progress)
        return tracks, index, data.recordings

    def check_protocol(self, protocol) -> None:
        """BenchError if this dataset cannot be windowed under `protocol` (checked before loading)."""
        return None

    def check_options(self, options: dict) -> None:
        """BenchError naming a bad dataset option value (checked before loading); the keys are
        `option_names` (checked by the runner)."""
        return None

    def data_ready(self, data_dir, options: dict) -> bool:
        """True when `files` would only read files that exist, not make them first (a simulator
        overrides it); `bench sweep --dry-run` fingerprints only data that is ready."""
        return True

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


def require_dir(data_dir, flag: str = "--data-dir") -> Path:
    """The directory as a Path, or BadInput if it is missing (`flag`: the option that gives it)."""
    if data_dir is None:
        raise BadInput(flag, f"this dataset needs {flag} DIR (a directory of raw files)")
    path = Path(data_dir)
    if not path.is_dir():
        raise BadInput(path, "no such directory")
    return path


def available_adapter(dataset: str):
    """The registered adapter of `dataset`, or BenchError if it is unknown or not available here."""
    from benchmark import registry

    adapter = registry.dataset(dataset)
    if not adapter.available:
        raise BenchError(f"dataset '{dataset}' is not available: {adapter.unavailable_reason}")
    return adapter


def checked_adapter(dataset: str, data_dir, options: dict, flag: str = "--set", dir_flag: str = "--data-dir"):
    """The registered adapter of `dataset` after the checks that need no data: a known name, an
    available adapter, known options (`flag` names where they were given), an existing directory
    when one is needed (`dir_flag` names where it is given). BenchError otherwise, before anything
    is read."""
    adapter = available_adapter(dataset)
    valid = tuple(adapter.option_names)
    for key in options:
        if key not in valid:
            raise BenchError(f"{flag} {key}: not a {dataset} option; valid options: {', '.join(valid) or 'none'}")
    if data_dir is not None or adapter.needs_data_dir:
        require_dir(data_dir, dir_flag)
    return adapter
