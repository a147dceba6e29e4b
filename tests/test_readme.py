"""The README's examples run and say what pgjax does; CI finds its two set-up commands.

The "Coming from PureJaxRL, rlax, Brax or CleanRL" translations are checked against the
computations they replace: rlax itself, and PureJaxRL's, Brax's and CleanRL's GAE written
out in numpy from their published code (purejaxrl/ppo.py; brax/training/agents/ppo/
losses.py; cleanrl/ppo_atari_envpool_xla_jax_scan.py), and every difference the README
states between those and pgjax's bootstrap on the data it states it for.
tests/test_purejaxrl.py runs the PureJaxRL recipe inside PureJaxRL's PPO.
"""

import pathlib
import re
import subprocess
from typing import NamedTuple

import jax
import numpy as np
import pytest
import rlax

import pgjax
from pgjax import _xla

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def _block(marker: str) -> str:
    (block,) = [b for b in BLOCKS if marker in b]
    return block


def _run(code: str, namespace: dict | None = None) -> dict:
    namespace = {} if namespace is None else namespace
    exec(compile(code, "README.md", "exec"), namespace)
    return namespace


def _translation(block: str) -> str:
    """The block's last paragraph: the lines that replace the other library's call."""
    return block.strip().rsplit("\n\n", 1)[1]


def test_readme_example_runs():
    assert BLOCKS, "README.md has no python example"
    for block in BLOCKS:
        _run(block)


# ------------------------------------------------------------------------------ PureJaxRL


def purejaxrl_gae(reward, value, done, last_val, gamma, gae_lambda):
    """PureJaxRL's ``_calculate_gae`` (purejaxrl/ppo.py): its reverse scan as a loop."""
    gae, next_value = np.zeros_like(last_val), last_val
    advantages = np.zeros_like(reward)
    for t in reversed(range(reward.shape[0])):
        not_done = 1 - done[t]
        delta = reward[t] + gamma * next_value * not_done - value[t]
        gae = delta + gamma * gae_lambda * not_done * gae
        advantages[t], next_value = gae, value[t]
    return advantages


class Batch(NamedTuple):  # the fields of PureJaxRL's Transition that its GAE reads
    reward: np.ndarray
    value: np.ndarray
    done: np.ndarray


def test_the_purejaxrl_translation_is_its_gae():
    config = {"GAMMA": 0.99, "GAE_LAMBDA": 0.95}
    calculate_gae = _run(_block("def _calculate_gae"), {"config": config})["_calculate_gae"]
    rng = np.random.default_rng(0)
    for shape in ((128, 4), (1, 3), (7, 2, 3)):
        reward, value = rng.normal(size=shape), rng.normal(size=shape)
        done, last_val = rng.random(shape) < 0.1, rng.normal(size=shape[1:])
        f32 = [x.astype(np.float32) for x in (reward, value, last_val)]
        advantages, targets = calculate_gae(Batch(f32[0], f32[1], done), f32[2])
        expected = purejaxrl_gae(reward, value, done, last_val, 0.99, 0.95)
        np.testing.assert_allclose(advantages, expected, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(targets, expected + value, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("flag", ["terminated", "truncated"])
def test_a_float_flag_is_refused_as_the_readme_says(flag):
    assert "a float 0/1 `done`, `termination` or `truncation` is refused" in _prose(README)
    rewards = np.ones((4, 2), np.float32)
    flags = {"terminated": None, "truncated": None, flag: np.zeros((4, 2), np.float32)}
    with pytest.raises(pgjax.InputError, match=f"`{flag}` must be a boolean array"):
        pgjax.gae(rewards, rewards, rewards, **flags, gamma=0.99, lambda_=0.95)
    # and the fix the README gives is accepted
    flags[flag] = flags[flag].astype(bool)
    pgjax.gae(rewards, rewards, rewards, **flags, gamma=0.99, lambda_=0.95)


def test_the_readme_gives_the_measured_purejaxrl_figures():
    """The figures come from ``python tests/purejaxrl_ppo.py``; the README says them so."""
    prose = _prose(README)
    assert "exactly" not in prose[prose.index("**PureJaxRL**") : prose.index("**rlax**")]
    assert "to float32 rounding, not bit for bit" in prose
    assert "`python tests/purejaxrl_ppo.py`" in prose


# ----------------------------------------------------------------------------------- rlax


def test_the_rlax_translation_is_rlax_gae():
    block = _block("values [T + 1]")
    ns = _run(block)
    expected = rlax.truncated_generalized_advantage_estimation(
        ns["r_t"], ns["discount_t"], 0.95, ns["values"]
    )
    np.testing.assert_allclose(ns["advantages"], expected, rtol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(3):
        r_t = rng.normal(size=50).astype(np.float32)
        discount_t = np.where(rng.random(50) < 0.1, 0.0, 0.99).astype(np.float32)
        values = rng.normal(size=51).astype(np.float32)
        got = _run(
            _translation(block), {**ns, "r_t": r_t, "discount_t": discount_t, "values": values}
        )
        expected = rlax.truncated_generalized_advantage_estimation(r_t, discount_t, 0.95, values)
        np.testing.assert_allclose(got["advantages"], expected, rtol=1e-5, atol=1e-5)
        # the README's other spelling: a per-step γ and no termination flags
        per_step = pgjax.gae(
            r_t,
            values[:-1],
            values[1:],
            terminated=None,
            truncated=None,
            gamma=discount_t,
            lambda_=0.95,
        )
        np.testing.assert_allclose(per_step, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", ["eager", "jit"])
def test_an_rlax_discount_passed_as_a_flag_fails_as_the_readme_says(mode):
    ns = _run(_block("values [T + 1]"))

    def call(discount_t):
        return pgjax.gae(
            ns["r_t"],
            ns["values"][:-1],
            ns["values"][1:],
            terminated=discount_t,
            truncated=None,
            gamma=0.99,
            lambda_=0.95,
        )

    with pytest.raises(pgjax.InputError) as info:
        (jax.jit(call) if mode == "jit" else call)(ns["discount_t"])
    quoted = re.search(r"\(`(pgjax\.gae: .*?); …`", _prose(README)).group(1)
    assert str(info.value).startswith(quoted)
    assert "terminated=(discount == 0) and gamma=the non-zero discount" in str(info.value)


def test_the_rlax_vtrace_translation_is_rlax_vtrace_td_error_and_advantage():
    block = _block("vtrace_advantages")
    ns = _run(block)
    rng = np.random.default_rng(2)
    cases = [{k: ns[k] for k in ("v_tm1", "v_t", "r_t", "discount_t", "log_pi", "log_mu")}]
    for _ in range(2):
        cases.append(
            dict(
                v_tm1=rng.normal(size=30).astype(np.float32),
                v_t=rng.normal(size=30).astype(np.float32),
                r_t=rng.normal(size=30).astype(np.float32),
                discount_t=np.where(rng.random(30) < 0.1, 0.0, 0.99).astype(np.float32),
                log_pi=np.log(rng.uniform(0.05, 1, 30)).astype(np.float32),
                log_mu=np.log(rng.uniform(0.05, 1, 30)).astype(np.float32),
            )
        )
    for case in cases:
        got = _run(_translation(block), {**ns, **case})
        expected = rlax.vtrace_td_error_and_advantage(
            case["v_tm1"],
            case["v_t"],
            case["r_t"],
            case["discount_t"],
            np.exp(case["log_pi"] - case["log_mu"]),
        )
        np.testing.assert_allclose(got["errors"], expected.errors, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got["pg_advantage"], expected.pg_advantage, rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------------- Brax


def brax_compute_gae(truncation, termination, rewards, values, bootstrap_value, lambda_, discount):
    """Brax PPO's ``compute_gae`` (brax/training/agents/ppo/losses.py) as a loop: (vs, advantages).

    Its TD errors use ``values[t + 1]`` (then ``bootstrap_value``) as next values and are
    multiplied by 1 − truncation; the trace is cut at a termination or a truncation;
    vs = trace + values; advantages = (r + γ(1 − termination)·vs[t + 1] − V)·(1 − truncation).
    """
    keep = 1 - truncation
    next_values = np.concatenate([values[1:], bootstrap_value[None]])
    deltas = (rewards + discount * (1 - termination) * next_values - values) * keep
    trace, vs_minus_v = np.zeros_like(bootstrap_value), np.zeros_like(rewards)
    for t in reversed(range(rewards.shape[0])):
        trace = deltas[t] + discount * (1 - termination[t]) * keep[t] * lambda_ * trace
        vs_minus_v[t] = trace
    vs = vs_minus_v + values
    next_vs = np.concatenate([vs[1:], bootstrap_value[None]])
    advantages = (rewards + discount * (1 - termination) * next_vs - values) * keep
    return vs, advantages


def _paragraph(block: str, marker: str) -> str:
    (paragraph,) = [p for p in block.strip().split("\n\n") if marker in p]
    return paragraph


def _brax_inputs(rng, shape, p_truncation):
    """Brax's data: float 0/1 flags, never both (termination = (1 − discount)(1 − truncation))."""
    u = rng.random(shape)
    truncation = (u < p_truncation).astype(np.float32)
    termination = ((u >= p_truncation) & (u < p_truncation + 0.06)).astype(np.float32)
    return dict(
        truncation=truncation,
        termination=termination,
        rewards=rng.normal(size=shape).astype(np.float32),
        values=rng.normal(size=shape).astype(np.float32),
        bootstrap_value=rng.normal(size=shape[1:]).astype(np.float32),
    )


def _as64(inputs):
    return {k: np.asarray(v, np.float64) for k, v in inputs.items()}


def test_the_brax_translation_is_brax_gae_where_nothing_is_truncated():
    block = _block("bootstrap_value")
    same = _paragraph(block, "pgjax.td_errors")
    rng = np.random.default_rng(2)
    for shape in ((64, 8), (1, 3), (9, 2, 3)):
        inputs = _brax_inputs(rng, shape, p_truncation=0.0)
        ns = _run(_paragraph(block, "import"))
        ns = _run(same, {**ns, **inputs})
        vs, advantages = brax_compute_gae(**_as64(inputs), lambda_=0.95, discount=0.99)
        np.testing.assert_allclose(ns["vs"], vs, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ns["advantages"], advantages, rtol=1e-5, atol=1e-5)


def test_brax_advantages_are_gae_only_at_lambda_one():
    rng = np.random.default_rng(3)
    inputs = _brax_inputs(rng, (64, 8), p_truncation=0.0)
    term = inputs["termination"].astype(bool)
    next_values = np.concatenate([inputs["values"][1:], inputs["bootstrap_value"][None]])

    def gae(lam):
        return np.asarray(
            pgjax.gae(
                inputs["rewards"],
                inputs["values"],
                next_values,
                terminated=term,
                truncated=None,
                gamma=0.99,
                lambda_=lam,
            ),
            np.float64,
        )

    _, at_one = brax_compute_gae(**_as64(inputs), lambda_=1.0, discount=0.99)
    np.testing.assert_allclose(gae(1.0), at_one, rtol=1e-5, atol=1e-5)
    # at λ < 1, the README's formula: GAE(λ)ₜ + γ(1 − λ)(1 − terminationₜ)·GAE(λ)ₜ₊₁
    vs, brax = brax_compute_gae(**_as64(inputs), lambda_=0.95, discount=0.99)
    a = gae(0.95)
    np.testing.assert_allclose(vs - inputs["values"], a, rtol=1e-5, atol=1e-5)  # vs − V is GAE
    a_next = np.concatenate([a[1:], np.zeros_like(a[:1])])
    formula = a + 0.99 * (1 - 0.95) * (1 - inputs["termination"]) * a_next
    np.testing.assert_allclose(brax, formula, rtol=1e-5, atol=1e-5)
    assert np.abs(brax - a).max() > 0.01  # and not GAE(λ)
    prose = _prose(README)
    assert "GAE(λ)ₜ + γ(1 − λ)(1 − terminationₜ)·GAE(λ)ₜ₊₁" in prose
    assert "equal to GAE(λ) only at λ = 1" in prose


def test_pgjax_and_brax_differ_at_and_before_a_cut_as_the_readme_says():
    block = _block("bootstrap_value")
    instead = _paragraph(block, "truncated=truncation.astype(bool)")
    rng = np.random.default_rng(4)
    gamma, lam = 0.99, 0.95
    inputs = _brax_inputs(rng, (64, 8), p_truncation=0.08)
    trunc, term = inputs["truncation"].astype(bool), inputs["termination"].astype(bool)
    assert trunc.sum() > 20 and (trunc[1:] & ~trunc[:-1] & ~term[:-1]).any()
    # V of the true final state at a cut; elsewhere the next step's value, as Brax has it
    final_values = rng.normal(size=trunc.shape).astype(np.float32)
    brax_next = np.concatenate([inputs["values"][1:], inputs["bootstrap_value"][None]])
    next_values = np.where(trunc, final_values, brax_next)
    ns = _run(_paragraph(block, "import"))
    ns = _run(instead, {**ns, **inputs, "next_values": next_values})
    advantages, targets = (np.asarray(ns[k], np.float64) for k in ("advantages", "targets"))
    vs, brax = brax_compute_gae(**_as64(inputs), lambda_=lam, discount=gamma)
    r, v = np.asarray(inputs["rewards"], np.float64), np.asarray(inputs["values"], np.float64)
    at_cut = r + gamma * final_values - v  # r_c + γV(s_final) − V(s_c)

    # at a cut: Brax's advantage 0 and target V(s_c); pgjax's advantage r_c + γV(s_final) − V(s_c)
    np.testing.assert_array_equal(brax[trunc], 0.0)
    np.testing.assert_array_equal(vs[trunc], v[trunc])
    np.testing.assert_allclose(advantages[trunc], at_cut[trunc], rtol=1e-5, atol=1e-5)
    # the step before a cut (itself unflagged): Brax's advantage is its own TD error only
    before = np.zeros_like(trunc)
    before[:-1] = trunc[1:] & ~trunc[:-1] & ~term[:-1]
    delta = r[:-1] + gamma * v[1:] - v[:-1]
    np.testing.assert_allclose(brax[:-1][before[:-1]], delta[before[:-1]], rtol=1e-5, atol=1e-5)
    # k steps before a cut c in the same episode, pgjax's target exceeds Brax's vs by
    # (γλ)ᵏ·(r_c + γV(s_final) − V(s_c)); where the episode ends otherwise they agree
    expected = np.zeros_like(v)
    for b in range(v.shape[1]):
        for t in range(v.shape[0]):
            c = next((c for c in range(t, v.shape[0]) if trunc[c, b] or term[c, b]), None)
            if c is not None and trunc[c, b]:
                expected[t, b] = (gamma * lam) ** (c - t) * at_cut[c, b]
    np.testing.assert_allclose(targets - vs, expected, rtol=1e-5, atol=1e-5)
    assert (expected != 0).mean() > 0.3 and (expected == 0).mean() > 0.1
    prose = _prose(README)
    assert "a truncated step gets advantage 0 (before Brax normalizes the advantages)" in prose
    assert "and target vs = V(sₜ), its current value" in prose
    assert "the step before it gets only its own TD error" in prose
    assert "its target exceeds Brax's vs by (γλ)ᵏ·(r_c + γV(s_final) − V(s_c))" in prose


# -------------------------------------------------------------------------------- CleanRL


def cleanrl_gae(rewards, values, dones, next_value, next_done, gamma, gae_lambda):
    """CleanRL's ``compute_gae`` (ppo_atari_envpool_xla_jax_scan.py) as a loop.

    ``dones[t]`` came with ``obs[t]``; step t's own end is ``dones[t + 1]`` (then
    ``next_done``), its next value ``values[t + 1]`` (then ``next_value``), and
    ``nextnonterminal = 1 − nextdone`` scales both the bootstrap and the trace.
    """
    all_dones = np.concatenate([dones, next_done[None]]).astype(np.float64)
    all_values = np.concatenate([values, next_value[None]])
    gae, advantages = np.zeros_like(next_value), np.zeros_like(rewards)
    for t in reversed(range(rewards.shape[0])):
        nextnonterminal = 1.0 - all_dones[t + 1]
        delta = rewards[t] + gamma * all_values[t + 1] * nextnonterminal - values[t]
        gae = delta + gamma * gae_lambda * nextnonterminal * gae
        advantages[t] = gae
    return advantages, advantages + values


def _cleanrl_inputs(rng, shape):
    return dict(
        rewards=rng.normal(size=shape).astype(np.float32),
        values=rng.normal(size=shape).astype(np.float32),
        dones=rng.random(shape) < 0.1,
        next_value=rng.normal(size=shape[1:]).astype(np.float32),
        next_done=rng.random(shape[1:]) < 0.3,
    )


def test_the_cleanrl_translation_is_its_gae():
    block = _block("next_done")
    ns = _run(block)
    toy = [np.asarray(ns[k]) for k in ("rewards", "values", "dones", "next_value", "next_done")]
    expected, _ = cleanrl_gae(*toy, 0.99, 0.95)
    np.testing.assert_allclose(ns["advantages"], expected, rtol=1e-6)
    rng = np.random.default_rng(5)
    for shape in ((128, 8), (1, 3), (7, 2, 3)):
        inputs = _cleanrl_inputs(rng, shape)
        got = _run(_translation(block), {**ns, **inputs})
        f64 = {k: np.asarray(x, np.float64) if x.dtype != bool else x for k, x in inputs.items()}
        advantages, returns = cleanrl_gae(**f64, gamma=0.99, gae_lambda=0.95)
        np.testing.assert_allclose(got["advantages"], advantages, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got["returns"], returns, rtol=1e-5, atol=1e-5)


def test_splitting_cleanrls_done_bootstraps_a_time_limit_as_the_readme_says():
    split = "terminated=ended & ~truncated, truncated=truncated"
    assert split in _prose(README)
    block = _block("next_done")
    rng = np.random.default_rng(6)
    inputs = _cleanrl_inputs(rng, (128, 8))
    ns = _run(_translation(block), {**_run(block), **inputs})
    ended = np.asarray(ns["ended"])
    truncated = ended & (rng.random(ended.shape) < 0.5)  # envpool's TimeLimit.truncated
    assert truncated.sum() > 10 and (ended & ~truncated).sum() > 10
    flags = eval(f"dict({split})", {"ended": ended, "truncated": truncated})
    advantages = np.asarray(
        pgjax.gae(
            inputs["rewards"],
            inputs["values"],
            ns["next_values"],
            **flags,
            gamma=0.99,
            lambda_=0.95,
        )
    )
    r, v, next_v = inputs["rewards"], inputs["values"], np.asarray(ns["next_values"])
    cleanrl, _ = cleanrl_gae(**inputs, gamma=0.99, gae_lambda=0.95)
    # CleanRL's ended step bootstraps nothing, a time-limit cut included
    np.testing.assert_allclose(cleanrl[ended], (r - v)[ended], rtol=1e-5, atol=1e-5)
    # split, a cut bootstraps from values[t + 1] (envpool's final observation); a termination not
    np.testing.assert_allclose(
        advantages[truncated], (r + 0.99 * next_v - v)[truncated], rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(
        advantages[ended & ~truncated], (r - v)[ended & ~truncated], rtol=1e-5
    )


# ------------------------------------------------------------------------ what it says


def _prose(text: str) -> str:
    return " ".join(text.replace("``", "`").split())


def test_the_quoted_error_message_is_the_real_one():
    ns = _run(_block("One rollout of 4 steps"))
    with pytest.raises(pgjax.InputError) as info:
        pgjax.gae(
            ns["rewards"],
            ns["values"][:, 0],
            ns["next_values"],
            terminated=ns["terminated"],
            truncated=ns["truncated"],
            gamma=0.99,
            lambda_=0.95,
        )
    assert f"`pgjax.InputError: {info.value}`" in _prose(README)


def test_the_readme_says_pgjax_sets_nothing_and_what_remains_of_the_trap():
    prose = _prose(README)
    assert "changes no environment variable and no JAX setting" in prose
    assert "`jax_num_cpu_devices`" in prose and _xla.DEVICE_COUNT_FLAG in prose
    # the remaining trap, and both ways around it, named as the code spells them
    assert "`pgjax.algos.networks.orthogonal(scale)`" in prose
    assert callable(pgjax.algos.networks.orthogonal(1.0))
    assert "`XLA_FLAGS=--xla_cpu_enable_concurrency_optimized_scheduler=false`" in prose
    assert "PGJAX_NO_XLA_FLAGS" not in prose


# ------------------------------------------------------------------------------------ CI


def test_ci_runs_exactly_the_readme_commands():
    script = (ROOT / ".ci" / "run").read_text()
    for marker in ("install-command", "test-command"):
        extract = f"sed -n '/<!-- {marker} -->/,/```$/{{/^python/p}}' README.md | head -n 1"
        assert extract in script
        command = subprocess.run(
            ["bash", "-c", extract], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        assert command.startswith("python "), marker
    assert 'eval "$test_cmd"' in script
