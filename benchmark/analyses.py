"""Analyses that belong to one model or dataset, run as `bench analyze NAME [options]`.

The core knows no model: an analysis registers in the `bench.analyses` entry-point group and
declares its own options, exactly as a third-party package would:

    [project.entry-points."bench.analyses"]
    myanalysis = "mypackage.module:MyAnalysis"      # a benchmark.analyses.Analysis subclass
"""

from __future__ import annotations

import argparse
from abc import ABC, abstractmethod
from pathlib import Path


class Analysis(ABC):
    """One `bench analyze NAME` command: its options and what it does with them."""

    name: str = "?"
    description: str = ""

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add this analysis' options to `parser` (prog `bench analyze NAME`); none by default."""
        return None

    @abstractmethod
    def run(self, args: argparse.Namespace) -> list[Path]:
        """Do the analysis; return the files written (printed one per line by the CLI)."""
