"""pgjax variance: tabular and gymnax tables, files, degenerate points, the policy of every
kind of saved run, and the study along training.

Runs are trained as a user would (progress on, no --quiet); sizes are tiny.
"""

import json

import numpy as np
import pytest

from pgjax import cli
from pgjax.runs import store
from pgjax.variance import sampled
from tests.cli import tiny
from tests.cli.tiny import refused

TINY_VARIANCE = [
    "--samples",
    "32",
    "--repeats",
    "3",
    "--reference-samples",
    "64",
    "--rollout-steps",
    "16",
]
# The PPO run's policy is studied with the same estimators at a point and along training:
# 64 reference samples are 4 repeats of 16 in both, so the reference's program (θ an
# argument) is compiled once for the final policy, the checkpoint and every checkpoint
# along training.
ALONG = ["ppo_clip", "reward_to_go", "episode_return"]


# The CartPole points at the network's initialisation and at θ = 0 are studied with the same
# estimators and sizes: the reference's programs take θ as an argument, so the θ = 0 study
# reads them from the compilation cache (only its estimates' program compiles again). The
# 4,096 reference samples are what the initialisation needs to tell its gradient from the
# reference's noise; θ = 0 is degenerate at any size (its hidden layers get no gradient).
AT_A_POINT = [
    "--samples",
    "128",
    "--repeats",
    "4",
    "--reference-samples",
    "4096",
    "--rollout-steps",
    "32",
    "--estimators",
    "reward_to_go;gae(0.95)",
]


@pytest.fixture(scope="module")
def checkpointed_ppo_run(tmp_path_factory):
    """A PPO run with every checkpoint kept, trained as a user would (progress on, as by
    default): the final policy, a checkpoint and the study along training all read it."""
    run = tmp_path_factory.mktemp("ppo_run")
    tiny.train_checkpointed_cartpole_run(run)
    return run


# The two tabular studies share their estimators, n = 5 and three repeats, so that the
# second one's programs are those the first compiled.
TABULAR = ["reward_to_go", "true_v_baseline", "gae(0.9)"]


def test_variance_on_a_tabular_world_prints_the_table_and_writes_json_and_png(tmp_path, capsys):
    json_path, png_path = tmp_path / "v.json", tmp_path / "v.png"
    names = TABULAR
    assert (
        cli.main(
            [
                "variance",
                "ShortCorridor",
                "--episodes",
                "5,20",
                "--repeats",
                "3",
                "--estimators",
                ";".join(names),
                "--json",
                str(json_path),
                "--plot",
                str(png_path),
            ]
        )
        == 0
    )
    out, err = capsys.readouterr()
    assert "exact ∇J₁" in out and "n = 20 per estimate" in out
    # progress on stderr, one line per estimator (or family) and size
    assert "at n = 20: done" in err
    for name in names:
        assert name in out
    contents = json.loads(json_path.read_text())
    assert contents["env"] == "ShortCorridor" and len(contents["reference_gradient"]) == 2
    for name in names:
        row = contents["estimators"][name]
        assert row["num_samples"] == [5, 20]
        for stat in ("bias_norm", "trace", "snr", "cosine", "cosine_between"):
            assert len(row[stat]) == 2 and len(row[f"{stat}_se"]) == 2, stat
    assert png_path.read_bytes().startswith(b"\x89PNG")


def test_variance_on_a_gymnax_env_at_the_default_init_point_is_not_degenerate(tmp_path, capsys):
    assert (
        cli.main(
            [
                "variance",
                "CartPole-v1",
                *AT_A_POINT,
                "--out",
                str(tmp_path / "run"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "θ = init" in out  # the default point: the network's initialisation for --seed
    assert "mean of 4,096 samples of reward_to_go (16 repeats)" in out and "gae(0.95)" in out
    assert "DEGENERATE" not in out
    contents = json.loads((tmp_path / "run" / "variance.json").read_text())
    assert set(contents["estimators"]) == {"reward_to_go", "gae(0.95)"}
    assert contents["degenerate"] is None and contents["suggestion"] is None
    assert (tmp_path / "run" / "variance.png").read_bytes().startswith(b"\x89PNG")


def test_theta_zero_on_cartpole_is_reported_as_a_degenerate_point(tmp_path, capsys):
    path = tmp_path / "v.json"
    assert (
        cli.main(
            [
                "variance",
                "CartPole-v1",
                "--theta",
                "0",
                *AT_A_POINT,
                "--json",
                str(path),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    header = out[out.index("DEGENERATE POINT") :].splitlines()[0]
    assert "4,608 of the policy's 4,610 parameters" in header  # only the output biases
    assert "θ = 0 is a degenerate point" in out and "--theta init" in out
    contents = json.loads(path.read_text())
    assert "4,608 of the policy's 4,610 parameters" in contents["degenerate"]
    assert "--checkpoint" in contents["suggestion"]


def test_variance_at_the_final_policy_and_a_checkpoint_of_a_run(checkpointed_ppo_run, capsys):
    run = checkpointed_ppo_run
    newest = store.checkpoints(run)[-1][1]
    for source in (run, newest):
        assert (
            cli.main(
                [
                    "variance",
                    "CartPole-v1",
                    "--checkpoint",
                    str(source),
                    *TINY_VARIANCE,
                    "--estimators",
                    ";".join(ALONG),
                ]
            )
            == 0
        )
        assert f"checkpoint {source}" in capsys.readouterr().out
    # a run on another environment is refused
    assert "trained on CartPole-v1" in refused(
        capsys, ["variance", "Acrobot-v1", "--checkpoint", str(run)]
    )


def test_a_run_without_checkpoints_has_its_final_policy_but_nothing_along_training(
    tmp_path, capsys
):
    assert (
        cli.main(
            [
                "train",
                "a2c",
                "CartPole-v1",
                "--out",
                str(tmp_path),
                "--steps",
                "32",
                "--set",
                "num_envs=2",
                "--set",
                "num_steps=4",
                "--set",
                "network=linear",
            ]
        )
        == 0
    )
    assert (
        cli.main(
            [
                "variance",
                "CartPole-v1",
                "--checkpoint",
                str(tmp_path),
                *TINY_VARIANCE,
                "--estimators",
                "learned_v_baseline",
            ]
        )
        == 0
    )
    assert "learned_v_baseline" in capsys.readouterr().out
    err = refused(
        capsys, ["variance", "CartPole-v1", "--checkpoint", str(tmp_path), "--along-training"]
    )
    assert "--checkpoint" in err and "no checkpoints" in err


def test_a_policy_without_a_critic_gets_the_estimators_that_need_no_v(tmp_path, capsys):
    assert (
        cli.main(
            [
                "train",
                "es",
                "CartPole-v1",
                "--out",
                str(tmp_path),
                "--steps",
                "96",
                "--set",
                "population_size=4",
                "--set",
                "max_episode_steps=8",
            ]
        )
        == 0
    )
    capsys.readouterr()
    err = refused(
        capsys,
        [
            "variance",
            "CartPole-v1",
            "--checkpoint",
            str(tmp_path),
            "--estimators",
            "reward_to_go;gae(0.95)",
        ],
    )
    assert "--estimators" in err and "no critic" in err and "gae(0.95)" in err
    assert (
        cli.main(["variance", "CartPole-v1", "--checkpoint", str(tmp_path), *TINY_VARIANCE]) == 0
    )  # by default: reward_to_go and episode_return
    out = capsys.readouterr().out
    assert "episode_return" in out and "reward_to_go" in out and "gae" not in out
    # pgjax eval plays the episodes as long as the run trained them (max_episode_steps=8,
    # not CartPole's 500), says so, and --max-steps changes it; a CartPole return is the
    # episode's length, so the returns show the cap
    for argv, cap in (([], 8), (["--max-steps", "30"], 30)):
        assert cli.main(["eval", str(tmp_path), "--episodes", "4", *argv]) == 0
        out = capsys.readouterr().out
        evaluation = json.loads((tmp_path / "evaluation.json").read_text())
        returns = np.asarray(evaluation["returns"])
        assert evaluation["max_steps"] == cap and returns.max() <= cap
        if cap == 8:
            assert "of at most 8 steps (as the run trained: its max_episode_steps" in out
            assert (returns == 8).all()  # no CartPole episode falls within 8 steps
        else:
            assert "of at most 30 steps (--max-steps)" in out and returns.max() > 8


def test_along_training_studies_every_checkpoint_and_writes_json_and_png(
    checkpointed_ppo_run, tmp_path, capsys
):
    run = checkpointed_ppo_run
    steps = [step for step, _ in store.checkpoints(run)]
    assert len(steps) >= 2
    names = ALONG
    assert (
        cli.main(
            [
                "variance",
                "CartPole-v1",
                "--checkpoint",
                str(run),
                "--along-training",
                "--samples",
                "32,64",
                "--repeats",
                "3",
                "--reference-samples",
                "64",
                "--rollout-steps",
                "16",
                "--estimators",
                ";".join(names),
                "--out",
                str(tmp_path / "study"),
            ]
        )
        == 0
    )
    out, err = capsys.readouterr()
    assert f"checkpoint {len(steps)}/{len(steps)}" in err  # progress per checkpoint
    assert "cos(ĝ, g*) at n = 64" in out and "samples of ppo_clip" in out
    study = json.loads((tmp_path / "study" / "variance_along_training.json").read_text())
    assert [record["step"] for record in study["checkpoints"]] == steps
    assert study["reference_estimator"] == "ppo_clip" and study["sizes"] == [32, 64]
    for record in study["checkpoints"]:
        assert "degenerate" in record and record["reference_snr"] > 0
        for name in names:
            for stat in ("cosine", "cosine_own", "snr", "trace"):
                assert len(record["stats"][name][stat]) == 2
                assert len(record["stats"][name][f"{stat}_se"]) == 2
    assert set(study["timing"]) >= {"compile_s", "reference_s", "estimates_s", "total_s"}
    png = tmp_path / "study" / "variance_along_training.png"
    assert png.read_bytes().startswith(b"\x89PNG")
    # bad input: one line naming the option
    assert "--samples" in refused(
        capsys,
        [
            "variance",
            "CartPole-v1",
            "--checkpoint",
            str(run),
            "--along-training",
            "--samples",
            "40",
            "--rollout-steps",
            "16",
        ],
    )
    assert "--theta" in refused(
        capsys,
        [
            "variance",
            "CartPole-v1",
            "--checkpoint",
            str(run),
            "--along-training",
            "--theta",
            "init",
        ],
    )
    assert "--along-training needs --checkpoint" in refused(
        capsys, ["variance", "CartPole-v1", "--along-training"]
    )


def test_repeats_three_give_errors_and_a_plot_without_suffix_is_named_as_written(tmp_path, capsys):
    argv = ["variance", "ShortCorridor", "--estimators", ";".join(TABULAR), "--episodes", "5"]
    paths = ["--json", str(tmp_path / "v.json"), "--plot", str(tmp_path / "myplot")]
    assert cli.main([*argv, "--repeats", "3", "--quiet", *paths]) == 0
    out = capsys.readouterr().out
    assert f"wrote {tmp_path / 'myplot.png'}\n" in out  # it printed "wrote …/myplot"
    assert (tmp_path / "myplot.png").read_bytes().startswith(b"\x89PNG")
    rows = json.loads((tmp_path / "v.json").read_text())["estimators"]
    for name in TABULAR:  # two repeats gave 0: now refused
        for stat in ("trace", "snr", "cosine_between", "bias_norm"):
            assert rows[name][f"{stat}_se"][0] > 0, (name, stat)


# ------------------------------------------------------------------- off-policy data

OFF_POLICY_TABULAR = ["is_per_decision", "vtrace(1,1)"]


@pytest.mark.parametrize(
    ("form", "point", "gap_zero"),
    [("mixture:0.3", "θ = random,", False), ("lag:0", "θ = random + 0 exact-gradient", True)],
)
def test_a_behaviour_on_a_tabular_world_reports_its_policy_gap(
    tmp_path, capsys, form, point, gap_zero
):
    json_path = tmp_path / "v.json"
    argv = ["variance", "ShortCorridor", "--behaviour", form, "--theta", "random"]
    argv += ["--episodes", "5", "--repeats", "3", "--quiet", "--json", str(json_path)]
    assert cli.main([*argv, "--estimators", ";".join(OFF_POLICY_TABULAR)]) == 0
    out = capsys.readouterr().out
    assert point in out and f"behaviour {form}: μ = " in out and "mean TV" in out
    contents = json.loads(json_path.read_text())
    assert contents["behaviour"] == form and set(contents["estimators"]) == set(OFF_POLICY_TABULAR)
    assert (contents["policy_gap"]["mean_tv"] == 0.0) == gap_zero
    assert (contents["policy_gap"]["max_ratio"] == 1.0) == gap_zero


def test_off_policy_estimators_between_two_checkpoints_of_a_run(
    checkpointed_ppo_run, tmp_path, capsys
):
    first, newest = (path for _, path in store.checkpoints(checkpointed_ppo_run)[::2][:2])
    json_path = tmp_path / "v.json"
    argv = ["variance", "CartPole-v1", "--checkpoint", str(newest)]
    argv += ["--behaviour-checkpoint", str(first), *TINY_VARIANCE, "--quiet"]
    assert cli.main([*argv, "--json", str(json_path)]) == 0
    out = capsys.readouterr().out
    assert f"behaviour: the policy of checkpoint {first}" in out
    assert "samples of learned_v_baseline" in out  # the target's on-policy reference
    contents = json.loads(json_path.read_text())
    assert contents["behaviour"] == f"checkpoint {first}"
    assert list(contents["estimators"]) == list(sampled.OFF_POLICY)


def test_a_behaviour_checkpoint_is_checked_before_any_work(checkpointed_ppo_run, tmp_path, capsys):
    newest = store.checkpoints(checkpointed_ppo_run)[-1][1]
    argv = ["variance", "CartPole-v1", "--checkpoint", str(newest), *TINY_VARIANCE]
    err = refused(capsys, [*argv, "--behaviour-checkpoint", str(tmp_path / "missing")])
    assert "--behaviour-checkpoint" in err and "no such file" in err
    argv = ["variance", "Acrobot-v1", "--checkpoint", str(newest), *TINY_VARIANCE]
    err = refused(capsys, [*argv, "--behaviour-checkpoint", str(newest)])
    assert "--checkpoint" in err and "CartPole-v1, not Acrobot-v1" in err
    argv = ["variance", "CartPole-v1", "--checkpoint", str(newest), *TINY_VARIANCE]
    err = refused(capsys, [*argv, "--behaviour-checkpoint", str(newest), "--estimators", "gae(0)"])
    assert "--estimators" in err and "is_per_decision" in err


def test_variance_on_the_sequence_world_prints_the_exact_table_and_writes_json_and_png(
    tmp_path, capsys
):
    """The group mean's exact expectation is (1 − 1/G)∇J, and its MSE ‖bias‖² + tr Cov ·
    G/budget (one estimator: each compiles its own programs)."""
    argv = ["variance", "SequenceWorld", "--group-sizes", "2,4", "--budget", "8"]
    argv += ["--estimators", "mean_baseline", "--out", str(tmp_path), "--quiet"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "SequenceWorld easy_hard (2 prompts, V = 3, L = 3), θ = 0" in out
    assert "cos(E ĝ, ∇J)" in out and "8 completions per estimate" in out
    study = json.loads((tmp_path / "variance.json").read_text())
    assert (tmp_path / "variance.png").stat().st_size > 0
    assert study["env"] == "SequenceWorld" and study["group_sizes"] == [2, 4]
    gradient_norm = np.linalg.norm(study["gradient"])
    for g in ("2", "4"):
        shrunk = study["estimators"]["mean_baseline"]["by_group_size"][g]
        np.testing.assert_allclose(shrunk["cosine"], 1.0, rtol=1e-12)
        np.testing.assert_allclose(shrunk["norm_ratio"], 1 - 1 / int(g), rtol=1e-12)
        bias = (shrunk["relative_bias"] * gradient_norm) ** 2
        np.testing.assert_allclose(
            shrunk["mse"], bias + shrunk["covariance_trace"] * int(g) / 8, rtol=1e-12
        )
