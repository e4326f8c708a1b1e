"""The canonical track table as the core receives it from a dataset adapter.

It lives in the core (not in benchmark.data) so that the core's windowing needs nothing from the
data package: adapters import the core, never the reverse.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd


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
