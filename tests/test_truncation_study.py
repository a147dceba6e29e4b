"""benchmarks/truncation.py's pieces: the treatments of a cut, the mechanism's bookkeeping
and the paired comparison with Holm's correction (the study itself is a benchmark)."""

import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import pgjax
from pgjax.algos import a2c, networks

BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def truncation():
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(BENCHMARKS))
        import truncation

        yield truncation


def _episode(env, env_params, action, steps):
    """`steps` steps of a constant action from a fixed reset: each step's outputs."""
    obs, state = env.reset(jax.random.key(0), env_params)
    out = []
    for t in range(steps):
        obs, state, _, terminated, truncated, info = env.step(
            jax.random.key(t + 1), state, action, env_params
        )
        out.append((obs, bool(terminated), bool(truncated), info["final_observation"]))
    return out


def test_a_cut_is_passed_on_as_each_treatment_says_and_nothing_else_changes(truncation):
    env, env_params = pgjax.envs.make("CartPole-v1", max_steps_in_episode=3)
    plain = _episode(env, env_params, 1, 3)
    treated = {
        name: _episode(truncation.TimeLimitTreatment(env, name), env_params, 1, 3)
        for name in truncation.TREATMENTS
    }
    for name, steps in treated.items():
        for t in range(2):  # before the cut every step is the env's own
            assert steps[t][1:3] == plain[t][1:3] == (False, False), name
            np.testing.assert_array_equal(steps[t][3], plain[t][3])
    reset_obs, reached = plain[2][0], plain[2][3]
    assert plain[2][1:3] == (False, True)
    assert not np.array_equal(reset_obs, reached)
    assert treated["correct"][2][1:3] == (False, True)
    np.testing.assert_array_equal(treated["correct"][2][3], reached)
    assert treated["naive"][2][1:3] == (True, False)
    np.testing.assert_array_equal(treated["naive"][2][3], reached)
    assert treated["through_reset"][2][1:3] == (False, True)
    np.testing.assert_array_equal(treated["through_reset"][2][3], reset_obs)


def test_a_termination_is_the_same_under_every_treatment(truncation):
    env, env_params = pgjax.envs.make("CartPole-v1")
    plain = _episode(env, env_params, 1, 12)  # pushing right: the pole falls within 12 steps
    ends = [t for t, step in enumerate(plain) if step[1]]
    assert ends, "the pole did not fall"
    for name in truncation.TREATMENTS:
        treated = _episode(truncation.TimeLimitTreatment(env, name), env_params, 1, ends[0] + 1)
        assert treated[-1][1:3] == (True, False), name
        np.testing.assert_array_equal(treated[-1][3], plain[ends[0]][3])


def test_an_unknown_treatment_is_refused(truncation):
    env, _ = pgjax.envs.make("CartPole-v1")
    with pytest.raises(ValueError, match="treatment must be one of"):
        truncation.TimeLimitTreatment(env, "bootstrap")


def test_the_advantage_bias_before_the_cut_is_the_bootstrap_gap_discounted_by_gamma_lambda(
    truncation,
):
    """The three GAE of cut_states differ only through the bootstrap at the cut:
    Â_b(t) − Â_correct(t) = (γλ)^(L−1−t) γ (b − V(s_cut)) on every episode that reaches it."""
    limit, gamma, lambda_ = 12, 0.9, 0.8
    env, env_params = pgjax.envs.make("CartPole-v1")
    module = networks.for_env(env, env_params, a2c.A2CConfig(hidden=(8,)))
    params = module.init(jax.random.key(3), jnp.zeros((1, 4)))
    reached, continuation, cut_values, reset_values, advantages = jax.device_get(
        truncation.cut_states(
            module,
            params,
            jax.random.key(4),
            gamma,
            lambda_,
            env_name="CartPole-v1",
            limit=limit,
            horizon=30,
        )
    )
    assert reached.any() and not reached.all()
    k = np.arange(limit)[::-1, None]  # steps before the cut
    decay = (gamma * lambda_) ** k * gamma
    for name, bootstrap in (("naive", 0.0), ("through_reset", reset_values)):
        gap = advantages[name] - advantages["correct"]
        expected = decay * (bootstrap - cut_values)[None, :]
        np.testing.assert_allclose(gap[:, reached], expected[:, reached], rtol=1e-5, atol=1e-5)
    assert np.all(continuation[reached] >= 1.0)  # CartPole pays 1 per step while it stands


def test_paired_differences_match_a_hand_computed_t_interval_and_test(truncation):
    rng = np.random.default_rng(0)
    a = rng.normal(size=16)
    b = a + 0.5 + rng.normal(scale=0.3, size=16)
    b[3] = np.nan  # a seed with no completed episode drops out of both
    got = truncation._paired(a, b)
    d = np.delete(b - a, 3)
    se = d.std(ddof=1) / math.sqrt(d.size)
    t = d.mean() / se
    assert got["n"] == 15 and got["mean"] == pytest.approx(d.mean())
    assert got["p"] == pytest.approx(2 * stats.t.sf(abs(t), d.size - 1))
    half = stats.t.ppf(0.975, d.size - 1) * se
    assert (got["low"], got["high"]) == pytest.approx((d.mean() - half, d.mean() + half))


def test_holm_adjusts_the_sorted_p_values_step_down(truncation, monkeypatch, tmp_path):
    """Holm's step-down on four p-values, worked by hand: sorted 0.005, 0.01, 0.03, 0.04
    become max-accumulated 4·0.005, 3·0.01, 2·0.03, max(1·0.04, 0.06)."""
    p = iter([0.01, 0.04, 0.03, 0.005])
    monkeypatch.setattr(
        truncation, "_paired", lambda a, b: {"n": 2, "mean": 0.0, "low": 0, "high": 0, "p": next(p)}
    )
    cells = [
        {"algo": "a2c", "env": "E", "limit": 10, "gamma": 0.9, "treatment": t,
         "final_return": [0.0, 0.0], "auc": [0.0, 0.0]}
        for t in truncation.TREATMENTS
    ]  # fmt: skip
    rows = truncation.compare(cells)
    adjusted = [row[m]["p_holm"] for row in rows for m in ("final_return", "auc")]
    assert adjusted == pytest.approx([0.03, 0.06, 0.06, 0.02])
    significant = [row[m]["significant"] for row in rows for m in ("final_return", "auc")]
    assert significant == [True, False, False, True]
    truncation.plot(rows, tmp_path / "truncation.png")  # the figure draws these rows
    assert (tmp_path / "truncation.png").stat().st_size > 0
