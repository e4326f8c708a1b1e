"""MoCAD placeholder: the dataset is not public, so there is nothing an adapter could be tested on.

`bench list datasets` shows it as unavailable with `unavailable_reason`; asking to load it is a
user-facing error rather than an adapter that has never seen a real file.
"""

from __future__ import annotations

from benchmark.data.base import DatasetAdapter
from benchmark.errors import BenchError


class MocadAdapter(DatasetAdapter):
    name = "mocad"
    description = "MoCAD, the Macao driving dataset of the BAT paper"
    version = "0"
    available = False
    unavailable_reason = ("not publicly released (its authors planned a challenge around it), so no "
                          "adapter can be written and tested against real files")
    option_names = ()

    def _refuse(self):
        raise BenchError(f"dataset '{self.name}' is unavailable: {self.unavailable_reason}")

    def files(self, data_dir, options):
        self._refuse()

    def load(self, data_dir, options, progress=True):
        self._refuse()
