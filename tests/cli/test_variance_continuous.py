"""pgjax variance on continuous-action envs: the pathwise estimators over horizons.

The LQG run is made once (module fixture) and checked against the Python API
(pgjax.variance.pathwise.study with the same key: the same numbers) and against the exact
gradient it reports; bad command lines are one line naming the option, and the
choice between the two families leaves the discrete and the default gymnax command lines
as they were.
"""

import argparse
import contextlib
import io
import json

import jax
import numpy as np
import pytest

import pgjax
from pgjax import cli
from pgjax.cli import _options
from pgjax.cli import variance as variance_cli
from pgjax.variance import pathwise
from tests.cli.tiny import refused

CHOSEN = ["pathwise", "score_function_baseline", "inverse_variance_mixture"]
HORIZONS, EPISODES, REPEATS, SEED = [2, 3], [4], 4, 3


@pytest.fixture(scope="module")
def lqg_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lqg")
    argv = [
        "variance",
        "LQG",
        "--horizon",
        ",".join(map(str, HORIZONS)),
        "--episodes",
        ",".join(map(str, EPISODES)),
        "--repeats",
        str(REPEATS),
        "--estimators",
        ";".join(CHOSEN),
        "--seed",
        str(SEED),
        "--out",
        str(out),
    ]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert cli.main(argv) == 0
    return out, printed.getvalue()


def test_the_lqg_run_writes_json_and_figure_with_the_numbers_of_the_python_api(lqg_run):
    lqg_run, _ = lqg_run
    contents = json.loads((lqg_run / "variance.json").read_text())
    assert contents["env"] == "LQG" and contents["theta"] == "θ = 0"
    assert contents["horizons"] == HORIZONS and contents["num_samples"] == EPISODES
    assert (lqg_run / "variance.png").read_bytes().startswith(b"\x89PNG")
    # the Python API with the CLI's key and point gives the same figures
    problem = pathwise.problem("LQG")
    key = jax.random.key(SEED)
    theta = pathwise.init_params(problem, key, "0")
    study = pathwise.study(
        problem,
        theta,
        horizons=HORIZONS,
        num_samples=EPISODES,
        repeats=REPEATS,
        key=key,
        chosen=CHOSEN,
    )
    for block, horizon in zip(contents["by_horizon"], HORIZONS, strict=True):
        assert block["horizon"] == horizon and block["reference"]["se"] is None
        assert "exact" in block["reference"]["kind"]
        # the reference is pgjax.exact.lqg_gradient at K = 0, σ = 1 (∂/∂log σ = σ ∂/∂σ)
        exact = jax.jit(
            lambda h=horizon: pgjax.exact.lqg_gradient(  # one program
                problem.env.problem(problem.env_params), np.zeros((1, 2)), np.ones(1), horizon=h
            )
        )()
        np.testing.assert_allclose(
            block["reference"]["gradient"],
            np.concatenate([np.ravel(exact.K), np.asarray(exact.std)]),
            rtol=1e-5,
            atol=1e-7,
        )
        assert set(block["estimators"]) == set(CHOSEN)
        for name in CHOSEN:
            mine, api = block["estimators"][name], study["results"][horizon][name]
            for stat in ("mean", "bias_norm", "trace", "trace_se", "cosine", "cosine_se", "snr"):
                np.testing.assert_allclose(
                    mine[stat], api[stat], rtol=1e-6, err_msg=f"{horizon} {name} {stat}"
                )
            assert mine["num_samples"] == EPISODES


def test_the_table_has_a_block_per_horizon(lqg_run):
    _, printed = lqg_run
    assert printed.startswith(
        f"LQG, θ = 0, γ = 0.99: pathwise estimators from n trajectories "
        f"of H steps; {REPEATS} repeats"
    )
    for horizon in HORIZONS:
        assert f"H = {horizon} steps; reference: exact" in printed
    assert printed.count("n = 4 trajectories per estimate") == len(HORIZONS)
    for name in CHOSEN:
        assert printed.count(f"\n{name} ") == len(HORIZONS), name
    assert "wrote" in printed and "DEGENERATE" not in printed


@pytest.mark.parametrize(
    "argv,names",
    [
        (["CartPole-v1", "--horizon", "5"], "--horizon"),
        (["ShortCorridor", "--horizon", "5"], "--horizon"),
        (["CartPole-v1", "--estimators", "pathwise"], "--estimators pathwise"),
        (["LQG", "--estimators", "pathwise;reward_to_go"], "--estimators"),
        (["LQG", "--estimators", "pathwise;nope", "--horizon", "3"], "--estimators"),
        (["LQG", "--estimators", "inverse_variance_mixture", "--episodes", "1,4"], "--episodes"),
        (["LQG", "--samples", "128"], "--samples"),
        (["LQG", "--theta", "init"], "--theta init"),
        (["LQG", "--reference-estimator", "pathwise"], "--reference-estimator"),
        (["Pendulum-v1", "--horizon", "500"], "--horizon must be at most"),
        (
            ["Pendulum-v1", "--horizon", "5", "--reference-estimator", "alpha_mixture(0.5)"],
            "--reference-estimator",
        ),
        (["Pendulum-v1", "--reference-estimator", "pathwise"], "--reference-estimator"),
        (["LQG", "--horizon", "0"], "--horizon"),
    ],
)
def test_bad_command_lines_are_one_line_naming_the_option(capsys, tmp_path, argv, names):
    err = refused(capsys, ["variance", *argv, "--out", str(tmp_path / "never")])
    assert names in err, err
    assert not (tmp_path / "never").exists()  # refused before anything is written


def _mode(argv) -> bool:
    """Whether `pgjax variance ARGV` would compare the pathwise estimators."""
    commands = argparse.ArgumentParser().add_subparsers(parser_class=_options.Parser)
    parser = variance_cli.add_parser(commands)
    args = parser.parse_args(argv)
    env, env_params = pgjax.envs.make(args.env)
    return variance_cli._continuous_mode(parser, args, env, env_params)


def test_the_other_families_keep_their_command_lines():
    assert not _mode(["CartPole-v1"])  # discrete: the score-function family, as before
    assert not _mode(["ShortCorridor"])  # tabular worlds: the tabular registry
    assert not _mode(["Pendulum-v1"])  # continuous without --horizon: as before
    assert not _mode(["Pendulum-v1", "--estimators", "reward_to_go;gae(0.95)"])
    assert not _mode(["LQG", "--estimators", "reward_to_go"])
    assert _mode(["LQG"])  # LQG's default: the pathwise estimators, exact reference
    assert _mode(["Pendulum-v1", "--horizon", "10"])
    assert _mode(["MountainCarContinuous-v0", "--estimators", "pathwise;score_function"])
