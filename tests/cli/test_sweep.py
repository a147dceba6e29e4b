"""pgjax train --sweep: a grid × seeds from the command line, its table and its files."""

import csv
import json

import pytest

from pgjax import cli
from tests.cli.tiny import NUM_UPDATES, TINY

SWEEP = ["--sweep", "learning_rate=3e-2,1e-3", "--sweep", "update_epochs=1,2"]


def test_sweep_prints_a_ranked_table_and_writes_json_csv_and_curves(tmp_path, capsys):
    assert (
        cli.main(
            [
                "train",
                "ppo",
                "ShortCorridor",
                *TINY,
                "--seeds",
                "2",
                "--quiet",
                *SWEEP,
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    table = [line for line in printed.splitlines() if line[:4].strip().isdigit()]
    assert len(table) == 4 and "learning_rate=" in table[0] and "update_epochs=" in table[0]
    contents = json.loads((tmp_path / "sweep.json").read_text())
    assert contents["traced"] == ["learning_rate"]
    assert len(contents["points"]) == 4 and len(contents["summary"]) == 4
    means = [row["final_return_mean"] for row in contents["summary"]]
    assert means == sorted(means, reverse=True)
    returns = contents["points"][0]["metrics"]["episode_return"]
    assert len(returns) == 2 and len(returns[0]) == NUM_UPDATES
    with (tmp_path / "sweep.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == 4 * 2 * NUM_UPDATES
    assert {(row["point"], row["learning_rate"], row["update_epochs"]) for row in rows} == {
        ("0", "0.03", "1"),
        ("1", "0.03", "2"),
        ("2", "0.001", "1"),
        ("3", "0.001", "2"),
    }
    assert (tmp_path / "learning_curves.png").stat().st_size > 0


@pytest.mark.parametrize(
    "sweep, words",
    [
        ("learning_rat=1e-3", "has no field 'learning_rat'"),
        ("learning_rate", "expected FIELD=v1,v2"),
        ("learning_rate=fast", "must be of type float"),
        ("learning_rate=1e-3,-1", "PPOConfig.learning_rate must be > 0"),
    ],
)
def test_a_bad_sweep_is_one_line_naming_it(sweep, words, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["train", "ppo", "ShortCorridor", *TINY, "--sweep", sweep])
    assert exit_.value.code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and words in error, error
