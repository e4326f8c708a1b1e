"""Every registered dataset adapter through `benchmark.testing.check_adapter` on its test fixture
(schema, units, determinism, bad input), and the kit's check itself on broken adapters."""

from __future__ import annotations

import pytest

from benchmark import registry
from benchmark.data.ngsim import NgsimAdapter
from benchmark.protocol import get_protocol
from benchmark.testing import check_adapter
from tests import bad_input_corpus as corpus

# registered adapter -> (fixture kind in tests/bad_input_corpus.py, protocol its fixture is windowed under)
FIXTURE_OF = {"ngsim": "ngsim-txt", "ngsim-mat": "ngsim-mat-v5", "highd": "highd", "round": "round",
              "commonroad": "commonroad"}
PROTOCOL_OF = {name: corpus.PROTOCOL_OF.get(name, "deo2018") for name in FIXTURE_OF}
ELSEWHERE = {"sim-us101": "tests/test_sumo_sim.py (its fixture is a simulation)",
             "mocad": "below (unavailable: nothing to read)"}


def test_every_registered_adapter_is_checked():
    assert set(registry.names("dataset")) == set(FIXTURE_OF) | set(ELSEWHERE)


@pytest.mark.parametrize("name", sorted(FIXTURE_OF))
def test_adapter_contract(name, tmp_path):
    directory = corpus.make_fixture(FIXTURE_OF[name], tmp_path / "data")
    check_adapter(registry.load("dataset", name), directory, protocol=get_protocol(PROTOCOL_OF[name]))


def test_ngsim_csv_export_contract(tmp_path):
    check_adapter(NgsimAdapter, corpus.make_fixture("ngsim-csv", tmp_path / "data"))


def test_unavailable_adapter_refuses_in_one_line(tmp_path):
    check_adapter(registry.load("dataset", "mocad"), tmp_path)


class InFeet(NgsimAdapter):
    """Forgets to convert the positions from feet."""

    name = "kit-in-feet"

    def load(self, data_dir, options, progress=True):
        data = super().load(data_dir, options, progress)
        data.tracks = data.tracks.assign(x=data.tracks["x"] / 0.3048, y=data.tracks["y"] / 0.3048)
        return data


class Unsorted(NgsimAdapter):
    name = "kit-unsorted"

    def load(self, data_dir, options, progress=True):
        data = super().load(data_dir, options, progress)
        data.tracks = data.tracks.iloc[::-1].reset_index(drop=True)
        return data


class Crashes(NgsimAdapter):
    """Lets a parser exception escape on a garbage file."""

    name = "kit-crashes"

    def load(self, data_dir, options, progress=True):
        if any(b"\x00" in p.read_bytes() for p in self.files(data_dir, options)):
            raise IndexError("list index out of range")
        return super().load(data_dir, options, progress)


@pytest.mark.parametrize("cls, message", [
    (InFeet, "displacement per second / speed has median 3.28"),
    (Unsorted, "frames not increasing|not sorted"),
    (Crashes, "garbage: raised IndexError"),
])
def test_each_broken_rule_is_named(cls, message, ngsim_dir):
    with pytest.raises(AssertionError, match=message):
        check_adapter(cls, ngsim_dir)
