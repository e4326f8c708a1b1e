"""Cross-validation folds (protocol split_folds / split_fold) and their pooling (`bench analyze folds`)."""

import json

import numpy as np
import pytest

from benchmark.cli import main
from benchmark.errors import BenchError
from benchmark.folds import pool_folds, pooled_name
from benchmark.protocol import Protocol, with_overrides
from benchmark.results import read_vehicle_sums
from benchmark.windowing import fold_split, split_by_vehicle_id


@pytest.mark.parametrize("top", [7, 100, 103, 2000])
def test_the_folds_test_parts_tile_the_vehicle_ids(top):
    ids = np.arange(top + 1)                                         # id 0 falls in the first bin
    splits = np.stack([fold_split(ids, top, 5, k) for k in range(5)])
    assert ((splits == 2).sum(0) == 1).all()                         # every id tested exactly once
    assert ((splits == 1).sum(0) <= 1).all()                         # and validated at most once


@pytest.mark.parametrize("top", [7, 15, 100, 103, 2000])
def test_fold_0_of_5_is_the_reference_split(top):
    ids = np.arange(1, top + 1)
    reference = split_by_vehicle_id(np.zeros(top, int), ids, Protocol())
    folded = split_by_vehicle_id(np.zeros(top, int), ids, Protocol(split_folds=5))
    assert np.array_equal(folded, reference)


def test_the_folds_of_100_ids_are_the_tenths_they_name():
    ids = np.arange(1, 101)
    fold_2 = split_by_vehicle_id(np.zeros(100, int), ids, Protocol(split_folds=5, split_fold=2))
    assert ids[fold_2 == 2].tolist() == list(range(41, 61)) and ids[fold_2 == 1].tolist() == list(range(31, 41))
    fold_4 = split_by_vehicle_id(np.zeros(100, int), ids, Protocol(split_folds=5, split_fold=4))
    assert ids[fold_4 == 2].tolist() == list(range(1, 21)) and ids[fold_4 == 1].tolist() == list(range(91, 101))


def test_the_fold_fields_leave_the_reference_protocol_and_its_keys_unchanged():
    assert "split_folds" not in Protocol().to_dict() and "split_fold" not in Protocol().to_dict()
    folded = with_overrides(Protocol(), {"split_folds": "5", "split_fold": "3"})
    assert folded.to_dict()["split_folds"] == 5 and folded.to_dict()["split_fold"] == 3
    assert Protocol.from_dict(folded.to_dict()) == folded
    assert pooled_name(folded.to_dict()) == "deo2018+split_folds=5"
    for bad, message in (({"split_fold": "1"}, "expected a fold in 0..0"),
                         ({"split_folds": "5", "split_fold": "5"}, "expected a fold in 0..4"),
                         ({"split_folds": "0"}, "expected an integer >= 1")):
        with pytest.raises(BenchError, match=message):
            with_overrides(Protocol(), bad)
    with pytest.raises(BenchError, match="do not read split_fractions"):
        with_overrides(Protocol(), {"split_folds": "5", "split_fractions": "0.6,0.8"})
    with pytest.raises(BenchError, match="folds rotate the vehicle-id-fraction rule"):
        Protocol(split_rule="from-file", split_folds=5).validate()


def run_folds(ngsim_dir, out, folds=5, only=None):
    for k in range(folds) if only is None else only:
        assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out", str(out),
                     "--no-progress", "--bootstrap", "5", "--set", f"split_folds={folds}",
                     "--set", f"split_fold={k}"]) == 0
    return [json.loads(p.read_text()) for p in sorted(out.glob("*.json"))]


def test_pooled_folds_score_every_vehicle_once_with_the_summed_errors(ngsim_dir, tmp_path):
    results = run_folds(ngsim_dir, tmp_path / "runs")
    assert len(results) == 5
    [pooled] = pool_folds(results)
    fold_vehicles = [set(read_vehicle_sums(r["per_vehicle"])[0]) for r in results]
    assert sum(map(len, fold_vehicles)) == len(set().union(*fold_vehicles)) == pooled["splits"]["overall"]["n_vehicles"]
    for key in ("sq_err", "count"):
        expected = np.sum([r["splits"]["overall"]["sums"][key] for r in results], 0)
        np.testing.assert_allclose(pooled["splits"]["overall"]["sums"][key], expected)
    _, sq, count = read_vehicle_sums(pooled["per_vehicle"])
    np.testing.assert_allclose(pooled["splits"]["overall"]["rmse_m"], np.sqrt(sq.sum(0) / count.sum(0)), rtol=1e-6)
    assert pooled["protocol"]["name"] == "deo2018+split_folds=5 (pooled over 5 folds)"


def test_a_missing_fold_is_named_and_the_cli_says_so_in_one_line(ngsim_dir, tmp_path, capsys):
    results = run_folds(ngsim_dir, tmp_path / "runs", only=[0, 1, 3])
    with pytest.raises(BenchError, match=r"folds \[0, 1, 3\] stored, expected each of 0..4 once \(missing: 2, 4\)"):
        pool_folds(results)
    capsys.readouterr()
    assert main(["analyze", "folds", "--runs", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing: 2, 4" in err[0]


def test_a_missing_runs_directory_gets_one_line(tmp_path, capsys):
    assert main(["analyze", "folds", "--runs", str(tmp_path / "absent")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "absent: no such directory" in err[0]


def test_a_vehicle_in_two_folds_test_parts_is_refused(ngsim_dir, tmp_path):
    results = run_folds(ngsim_dir, tmp_path / "runs")
    rows = results[1]["per_vehicle"]["rows"] + results[0]["per_vehicle"]["rows"][:1]
    twice = dict(results[1], per_vehicle=dict(results[1]["per_vehicle"], rows=rows))
    with pytest.raises(BenchError, match="a vehicle is in the test part of two folds"):
        pool_folds([results[0], twice] + results[2:])
