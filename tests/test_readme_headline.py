"""The README's headline tables say what the committed converge leaderboard says: every RMSE cell
(mean and interval) and the 5 s NLL of each measured row, no measured model left out, and every
cell of its paired-difference tables against BAT and against CS-LSTM.

The leaderboard itself is re-rendered from the committed results by test_committed_leaderboards,
so a number typed into the README by hand cannot drift from what the code produces."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LEADERBOARD = ROOT / "leaderboards" / "sim-us101__deo2018__converge.md"
HEADLINE_START = "**The headline, `converge` on sim-us101"


def cells(line: str) -> list[str]:
    return [c.strip().replace("**", "") for c in line.strip().strip("|").split("|")]


def leaderboard_rows(section: str) -> dict[str, list[str]]:
    """model -> its horizon cells in the first table under `### <section>` of the leaderboard."""
    text = LEADERBOARD.read_text()
    table = text[text.index(f"### {section}"):].split("\n\n")[2]
    rows = {}
    for line in table.splitlines()[2:]:
        name, _seeds, *values = cells(line)
        if name.startswith("N (") or "reported" in name:
            continue
        rows[name] = values
    return rows


def readme_rows(which: int = 0) -> dict[str, list[str]]:
    """model -> its cells in the README's headline table number `which` (0: RMSE and NLL 5 s, 1 and
    2: the paired differences against BAT and against CS-LSTM), measured rows only."""
    text = (ROOT / "README.md").read_text()
    block = text[text.index(HEADLINE_START):]
    table = [part for part in block.split("\n\n") if part.startswith("| model | runs |")][which]
    rows = {}
    for line in table.splitlines()[2:]:
        name, _runs, *values = cells(line)
        if all(values):
            rows[name.strip("`")] = values
    return rows


def test_readme_headline_rows_are_the_leaderboards_numbers():
    rmse, nll = leaderboard_rows("RMSE per horizon (overall)"), leaderboard_rows("NLL per horizon (overall)")
    readme = readme_rows()
    assert set(readme) == set(rmse), "the README's headline rows and the leaderboard's models differ"
    for model, values in readme.items():
        assert values[:5] == rmse[model], model
        assert values[5] == nll[model][4], model


@pytest.mark.parametrize("which, reference", [(1, "bat"), (2, "cslstm")])
def test_readme_paired_table_is_the_leaderboards_paired_block(which, reference):
    paired = leaderboard_rows(f"RMSE difference to {reference} per horizon (overall)")
    readme = readme_rows(which)
    assert set(readme) == set(paired) - {f"{reference} (reference)"}
    for model, values in readme.items():
        assert values == paired[model], model


def test_readme_headline_interval_cells_are_parsed_as_numbers():
    # the comparison above is of text; make sure it compares numbers with intervals, not empty cells
    pattern = re.compile(r"^-?\d+\.\d\d \[-?\d+\.\d\d, -?\d+\.\d\d\]$")
    rows = readme_rows()
    assert len(rows) >= 6
    assert all(pattern.match(v) for values in rows.values() for v in values[:5])


def readme_summary() -> str:
    """The README's first section ("What it finds so far"), whitespace collapsed."""
    text = (ROOT / "README.md").read_text()
    return " ".join(text[text.index("## What it finds so far"):text.index("## Quick start")].split())


def test_readme_summary_quotes_the_leaderboard():
    """The figures of the README's first section ("What it finds so far") that come from the
    headline leaderboard are its cells: point estimates at 5 s and the paired BAT - CS-LSTM cells."""
    summary = readme_summary()
    at_5s = {m: v[4].split()[0] for m, v in leaderboard_rows("RMSE per horizon (overall)").items()}
    paired = leaderboard_rows("RMSE difference to cslstm per horizon (overall)")["bat"]
    quoted = [f"{at_5s['bat']} against {at_5s['cslstm']} m RMSE at 5 s",
              f"{paired[4].removesuffix(' *')} m paired", f"{paired[0].removesuffix(' *')} m at 1 s",
              f"CS-LSTM(M) ({at_5s['cslstm-m']} m)", f"S-LSTM ({at_5s['slstm']} m)",
              f"`idm` {at_5s['idm']}, `newell` {at_5s['newell']}, `immkf` {at_5s['immkf']}, `cv` {at_5s['cv']} m"]
    for fragment in quoted:
        assert fragment in summary, fragment


def test_readme_summary_real_scene_figures_are_the_transfer_leaderboards():
    """The summary's real-scene figures: the number of networks scored, the range of the BAT
    configurations and `cv` at 5 s, and the best physics row's paired cell, from the committed
    converge leaderboard of the CommonRoad scenes."""
    summary = readme_summary()
    board = LEADERBOARD.with_name("commonroad__deo2018__converge.md").read_text()
    table = board[board.index("### RMSE per horizon (overall)"):].split("\n\n")[2]
    networks, bat_5s, cv_5s, idm_5s = 0, [], None, None
    for line in table.splitlines()[2:]:
        name, seeds, *values = cells(line)
        if "trained on sim-us101" not in name:
            continue
        if name.startswith(("bat", "cslstm", "slstm")):
            networks += 1 if seeds == "1 seed" else int(seeds.split()[0])
        if name.startswith("bat"):
            bat_5s.append(values[4].split()[0])
        if name.startswith("cv "):
            cv_5s = values[4].split()[0]
        if name.startswith("idm [desired_gap=current"):
            idm_5s = values[4].split()[0]
    numbers = dict(zip(range(12, 29), ("twelve thirteen fourteen fifteen sixteen seventeen eighteen nineteen twenty "
                                       "twenty-one twenty-two twenty-three twenty-four twenty-five twenty-six "
                                       "twenty-seven twenty-eight").split()))
    paired = board[board.index("### RMSE difference to cv [trained on sim-us101] per horizon (overall)"):]
    idm = next(cells(line) for line in paired.splitlines() if line.startswith("| idm [desired_gap=current"))
    assert f"the {numbers.get(networks, networks)} scored so far" in summary
    assert f"{min(bat_5s, key=float)}-{max(bat_5s, key=float)} m against {cv_5s} m at 5 s" in summary
    assert f"`idm` with the current gap {idm_5s} m, {idm[6].removesuffix(' *')} m" in summary
