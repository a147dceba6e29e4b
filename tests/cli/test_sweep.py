"""pgjax train --sweep: a grid × seeds from the command line, its table and its files."""

import csv
import json

import pytest

from pgjax import cli
from pgjax.runs import registry, store
from tests.cli.tiny import NUM_UPDATES, TINY

SWEEP = ["--sweep", "learning_rate=3e-2,1e-3", "--sweep", "update_epochs=1,2"]
assert TINY[-2:] == ["--set", "update_epochs=1"]
TINY_BUT_EPOCHS = TINY[:-2]  # a swept field given by --set too is refused


def test_sweep_prints_a_ranked_table_and_writes_json_csv_and_curves(tmp_path, capsys):
    assert (
        cli.main(
            [
                "train",
                "ppo",
                "ShortCorridor",
                *TINY_BUT_EPOCHS,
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
    # every config's final policy, the best one named, each loadable by pgjax eval
    best = contents["summary"][0]["point"]
    best_file = tmp_path / contents["points"][best]["policy"]
    assert f"pgjax eval {best_file}" in printed
    assert sorted(p.name for p in (tmp_path / "policies").iterdir()) == [
        f"point-{k}.msgpack" for k in range(4)
    ]
    for point in contents["points"]:
        saved = store.load(tmp_path / point["policy"])
        assert saved.spec.seeds == (0, 1) and saved.step == NUM_UPDATES
        assert registry.config_as_dict(saved.spec.config) == point["config"]
    capsys.readouterr()
    assert cli.main(["eval", str(best_file), "--episodes", "2"]) == 0
    assert "mean return" in capsys.readouterr().out.lower()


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
