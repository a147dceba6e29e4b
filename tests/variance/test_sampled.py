"""pgjax.variance.sampled: each new estimator against an independent computation, the
degenerate-point tests, and the compiled runner reused across parameters.

Fixed keys throughout; float32 tolerances where two paths compute the same number, and
tolerances from standard errors where a statement is about an expectation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax.algos import networks
from pgjax.variance import sampled

GAMMA = 0.99


@pytest.fixture(scope="module")
def cartpole():
    """CartPole-v1 cut at 25 steps (so rollouts hold terminations *and* time-limit
    truncations), 64-64 actor-critic at its initialisation, 16-step rollouts."""
    problem = sampled.sampled_problem("CartPole-v1", rollout_steps=16, max_steps_in_episode=25)
    return problem, sampled.init_params(problem, jax.random.key(0))


@pytest.fixture(scope="module")
def rtg_family(cartpole):
    """reward_to_go, learned_v_baseline and gae(1) on `cartpole`: one family, so that the
    runner tests share one compiled runner."""
    problem, _ = cartpole
    names = ["reward_to_go", "learned_v_baseline", "gae(1)"]
    return sampled.estimators(problem, names)["sampled"]


# one jitted function: a rollout of the same problem, θ and n is compiled once per module
_transitions = jax.jit(sampled.transitions, static_argnums=(0, 3))


def _rollout(problem, theta, key, n):
    return _transitions(problem, theta, key, n)


def _separate_gradient(problem, theta, tr, weights):
    """(1/n) Σₜ wₜ ∇log π(aₜ|sₜ) by plain jax.grad over θ, no estimator code involved."""

    def gradient(params, obs, action, weights):
        def surrogate(p):
            head, _ = problem.model.apply(p, obs)
            return jnp.mean(weights * networks.log_prob(head, action))

        return jax.flatten_util.ravel_pytree(jax.grad(surrogate)(params))[0]

    return jax.jit(gradient)(theta, tr.obs, tr.action, jnp.asarray(weights, jnp.float32))


def _numpy_gae(tr, gamma, lam):
    r, v, nv = (np.asarray(x, np.float64) for x in (tr.reward, tr.value, tr.next_value))
    term, trunc = np.asarray(tr.terminated), np.asarray(tr.truncated)
    steps, envs = r.shape
    adv = np.zeros_like(r)
    for e in range(envs):
        following = 0.0
        for t in reversed(range(steps)):
            delta = r[t, e] + gamma * (0.0 if term[t, e] else nv[t, e]) - v[t, e]
            cut = term[t, e] or trunc[t, e] or t == steps - 1
            following = delta + (0.0 if cut else gamma * lam * following)
            adv[t, e] = following
    return adv


def _numpy_episode_returns(tr, gamma):
    """R(τ) of each step's episode by a forward loop: Σₖ γᵏ r over the episode, plus
    γᴸ V(s_cut) where it is cut (time limit, or the rollout's end) rather than ended."""
    r, nv = np.asarray(tr.reward, np.float64), np.asarray(tr.next_value, np.float64)
    term, trunc = np.asarray(tr.terminated), np.asarray(tr.truncated)
    steps, envs = r.shape
    out = np.zeros_like(r)
    for e in range(envs):
        start = 0
        for t in range(steps):
            if term[t, e] or trunc[t, e] or t == steps - 1:
                ret = sum(gamma ** (k - start) * r[k, e] for k in range(start, t + 1))
                if not term[t, e]:
                    ret += gamma ** (t + 1 - start) * nv[t, e]
                out[start : t + 1, e] = ret
                start = t + 1
    return out


def test_ppo_clip_at_ratio_one_is_the_normalised_gae_gradient_of_a_separate_path(cartpole):
    problem, theta = cartpole
    key, n = jax.random.key(3), 128
    family = sampled.estimators(problem, ["ppo_clip", "normalized_gae"])["sampled"]
    got = jax.jit(family.estimate, static_argnums=2)(key, theta, n)
    tr = _rollout(problem, theta, key, n)
    adv = _numpy_gae(tr, GAMMA, 0.95)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)  # PPO's normalisation over the batch
    expected = _separate_gradient(problem, theta, tr, adv)
    for name in family.names:
        flat = jax.flatten_util.ravel_pytree(got[name])[0]
        assert float(jnp.linalg.norm(expected)) > 1e-3  # a gradient worth comparing
        np.testing.assert_allclose(
            flat, expected, rtol=0, atol=2e-4 * float(jnp.max(jnp.abs(expected))), err_msg=name
        )


def test_ppo_clip_differentiates_the_clipped_loss_itself(cartpole):
    """Away from ratio 1 the clipped surrogate's gradient differs (clipped samples drop
    out): so ppo_clip is pgjax.ppo_clip_loss differentiated, not the weights reused."""
    problem, theta = cartpole
    # the rollout of the test above (same key and n: its compiled program)
    tr = _rollout(problem, theta, jax.random.key(3), 128)
    adv = jnp.asarray(np.random.default_rng(0).normal(size=tr.reward.shape), jnp.float32)
    old = tr.log_prob - 0.5  # ratio e^0.5 ≈ 1.65: outside 1 ± 0.2 everywhere

    @jax.jit  # one program, not op-by-op dispatch
    def gradients(log_prob, old, adv):
        grad = jax.grad(lambda lp: -pgjax.ppo_clip_loss(lp, old, adv))(log_prob)
        return grad, sampled._cotangent("ppo_clip", adv, log_prob, 0.2)

    grad, at_one = gradients(tr.log_prob, old, adv)
    np.testing.assert_allclose(at_one, adv / adv.size, rtol=1e-6)
    clipped = np.asarray(adv) > 0  # r > 1 + ε with Â > 0: the min takes the clipped term
    assert clipped.any() and np.all(np.asarray(grad)[clipped] == 0)


def test_episode_return_matches_a_numpy_loop_over_a_recorded_rollout(cartpole):
    problem, theta = cartpole
    problem = problem._replace(rollout_steps=64)  # longer than the 25-step time limit
    key, n = jax.random.key(5), 64 * 4
    tr = _rollout(problem, theta, key, n)
    term, trunc = np.asarray(tr.terminated), np.asarray(tr.truncated)
    # the rollout holds every kind of episode end the weights must handle
    assert term.any() and trunc.any() and not (term[-1] | trunc[-1]).all()
    expected = _numpy_episode_returns(tr, GAMMA)
    np.testing.assert_allclose(sampled.episode_returns(tr, GAMMA), expected, rtol=1e-5)
    family = sampled.estimators(problem, ["episode_return"])["sampled"]
    got = jax.flatten_util.ravel_pytree(
        jax.jit(family.estimate, static_argnums=2)(key, theta, n)["episode_return"]
    )[0]
    reference = _separate_gradient(problem, theta, tr, expected)
    np.testing.assert_allclose(
        got, reference, rtol=0, atol=2e-4 * float(jnp.max(jnp.abs(reference)))
    )


def test_learned_v_baseline_is_gae_one_and_the_baseline_adds_no_bias(cartpole, rtg_family):
    _, theta = cartpole
    family = rtg_family
    repeats = 64
    est = sampled.runner(family, 64, repeats)(theta, jax.random.key(7))
    est = {name: np.asarray(value, np.float64) for name, value in est.items()}
    scale = np.abs(est["learned_v_baseline"]).max()
    np.testing.assert_allclose(est["learned_v_baseline"], est["gae(1)"], atol=1e-5 * scale)
    # E[V(s)∇log π(a|s)] = 0: the paired difference of the two estimates has mean 0 in
    # every component. t-statistics over R = 64 repeats, |t| < 5.5 for all of the ~4600
    # varying components (Bonferroni: a false alarm has probability below 0.004).
    d = est["reward_to_go"] - est["learned_v_baseline"]
    se = np.std(d, axis=0, ddof=1) / np.sqrt(repeats)
    varying = se > 0
    assert varying.sum() > 4000
    assert np.max(np.abs(d.mean(axis=0)[varying] / se[varying])) < 5.5


def test_policy_parameters_are_those_the_head_depends_on():
    problem = sampled.sampled_problem("CartPole-v1")
    mask = sampled.policy_parameters(problem, sampled.init_params(problem, jax.random.key(0)))
    # actor 4·64+64 + 64·64+64 + 64·2+2 of 9155; the critic's 4545 excluded
    assert mask.size == 9155 and mask.sum() == 4610
    linear = sampled.sampled_problem("CartPole-v1", network="linear")
    mask = sampled.policy_parameters(linear, sampled.init_params(linear, jax.random.key(0)))
    assert mask.size == 15 and mask.sum() == 10  # θ is [5, 2], κ the other 5


def _reference(mean, se, zero=None):
    mean, se = np.asarray(mean, float), np.asarray(se, float)
    zero = np.zeros(mean.shape, bool) if zero is None else np.asarray(zero)
    return sampled.Reference({"g": mean}, {"g": se}, {"g": zero}, 100, 10)


def test_degeneracy_compares_the_debiased_norm_with_its_standard_error():
    se = np.full(100, 0.1)  # tr Ĉ/R = 1
    assert sampled.degeneracy(_reference(np.full(100, 0.141), se), "g") is not None  # ‖ḡ‖² 1.99
    assert sampled.degeneracy(_reference(np.full(100, 0.142), se), "g") is None  # 2.02
    # noise estimated from pure-noise repeats is flagged: ‖ḡ‖² ≈ tr Ĉ/R
    noise = np.random.default_rng(1).normal(size=(10, 100))
    ref = sampled.reference_from_estimates({"g": noise}, 100)
    assert "standard error" in sampled.degeneracy(ref, "g")
    strong = sampled.reference_from_estimates({"g": noise + 5.0}, 100)
    assert sampled.degeneracy(strong, "g") is None
    assert sampled.reference_snr(strong, "g") > 10


def test_degeneracy_counts_vanishing_scores_among_the_policy_parameters_only():
    mean, se = np.ones(10), np.full(10, 0.01)
    zero = np.zeros(10, bool)
    zero[:6] = True
    mean[:6], se[:6] = 0.0, 0.0
    assert "6 of the policy's 10 parameters" in sampled.degeneracy(_reference(mean, se, zero), "g")
    # the same vector with the zeros outside the policy (a critic's) is fine
    mask = ~zero
    assert sampled.degeneracy(_reference(mean, se, zero), "g", mask) is None
    zero[5] = False  # 5 of 10: not more than half
    mean[5], se[5] = 1.0, 0.01
    assert sampled.degeneracy(_reference(mean, se, zero), "g") is None


def test_theta_zero_on_cartpole_is_degenerate_and_the_initialisation_is_not():
    problem = sampled.sampled_problem("CartPole-v1", rollout_steps=32)
    init = sampled.init_params(problem, jax.random.key(0))
    zero = jax.tree.map(jnp.zeros_like, init)
    family = sampled.estimators(problem, ["reward_to_go"])["sampled"]
    mask = sampled.policy_parameters(problem, init)
    found = {}
    for name, theta in (("zero", zero), ("init", init)):
        ref = sampled.reference(family, theta, num_samples=256, repeats=16, key=jax.random.key(1))
        found[name] = sampled.degeneracy(ref, "reward_to_go", mask)
    assert found["init"] is None
    # all MLP weights zero: only the 2 output biases get gradient. (By CartPole's left-
    # right symmetry even their expectation is 0, but the two are ± one number, so the
    # norm test sees one dimension: it flags a zero mean only with probability
    # P(χ²₁ < 2) ≈ 0.84 — the count of vanishing scores is the test that cannot miss.)
    assert "4,608 of the policy's 4,610 parameters" in found["zero"]


def test_the_runner_compiles_once_for_every_parameter_value(cartpole, rtg_family):
    # the runner of the test above (its family, n and repeats), run at two more points
    _, theta = cartpole
    run = sampled.runner(rtg_family, 64, 64)
    first = run(theta, jax.random.key(0))["reward_to_go"]
    moved = jax.jit(lambda tree: jax.tree.map(lambda x: x + 0.1, tree))(theta)
    second = run(moved, jax.random.key(0))["reward_to_go"]
    assert run._cache_size() == 1  # θ is an argument, not a constant baked into the program
    assert not np.allclose(first, second)
    assert sampled.runner(rtg_family, 64, 64) is run


def test_policies_without_a_critic_allow_only_the_estimators_without_v():
    problem = sampled.sampled_problem("CartPole-v1")._replace(has_critic=False)
    assert sampled.check_estimators(problem, None) == list(sampled.WITHOUT_CRITIC)
    with pytest.raises(ValueError, match=r"\['gae\(0.95\)'\] need a critic"):
        sampled.check_estimators(problem, ["reward_to_go", "gae(0.95)"])
    with pytest.raises(ValueError, match="unknown"):
        sampled.check_estimators(problem, ["nope"])
    with pytest.raises(ValueError, match="rollout length 16"):
        sampled.rollout_shape(problem._replace(rollout_steps=16), 40)


# ------------------------------------------------------ off-policy, between two policies


def _numpy_per_decision(tr, log_pi, log_mu, next_values, gamma):
    """Ĝₜ = ρ_{t₀:t} rₜ + γ Ĝₜ₊₁ inside an episode, + γ ρ_{t₀:t} V(sₜ₊₁) at a cut (a time
    limit or the rollout's end), 0 after a termination: a float64 loop per column."""
    ratio = np.exp(np.asarray(log_pi, np.float64) - np.asarray(log_mu, np.float64))
    r, nv = np.asarray(tr.reward, np.float64), np.asarray(next_values, np.float64)
    term, trunc = np.asarray(tr.terminated), np.asarray(tr.truncated)
    steps, columns = r.shape
    out = np.zeros((steps, columns))
    for n in range(columns):
        cumulative, prefix = 1.0, np.zeros(steps)
        for t in range(steps):
            cumulative *= ratio[t, n]
            prefix[t] = cumulative
            if term[t, n] or trunc[t, n]:
                cumulative = 1.0
        following = 0.0
        for t in reversed(range(steps)):
            cut = trunc[t, n] or t == steps - 1
            if term[t, n]:
                following = 0.0
            elif cut:
                following = prefix[t] * nv[t, n]
            out[t, n] = prefix[t] * r[t, n] + gamma * following
            following = out[t, n]
    return out


@pytest.fixture(scope="module")
def behaviour_params(cartpole):
    problem, _ = cartpole
    return sampled.init_params(problem, jax.random.key(1))


def test_off_policy_per_decision_is_the_numpy_loop(cartpole, behaviour_params):
    problem, theta = cartpole
    family = sampled.off_policy_estimators(problem, behaviour_params, ["is_per_decision"])
    key, n = jax.random.key(7), 64
    got = jax.jit(family["off_policy"].estimate, static_argnums=2)(key, theta, n)
    tr = _rollout(problem, behaviour_params, key, n)
    head, _ = problem.model.apply(theta, tr.obs)
    _, next_values = problem.model.apply(theta, tr.next_obs)
    log_pi = networks.log_prob(head, tr.action)
    assert float(jnp.max(jnp.abs(log_pi - tr.log_prob))) > 1e-3  # two policies indeed
    weights = _numpy_per_decision(tr, log_pi, tr.log_prob, next_values, GAMMA)
    np.testing.assert_allclose(
        jax.flatten_util.ravel_pytree(got["is_per_decision"])[0],
        _separate_gradient(problem, theta, tr, weights),
        rtol=2e-4,
        atol=1e-6,
    )


def test_off_policy_estimators_on_the_target_own_rollouts_are_the_on_policy_ones(cartpole):
    problem, theta = cartpole
    off = sampled.off_policy_estimators(problem, theta)["off_policy"]
    on = sampled.estimators(problem, ["reward_to_go", "learned_v_baseline"])["sampled"]
    key, n = jax.random.key(8), 64
    got = jax.jit(off.estimate, static_argnums=2)(key, theta, n)
    want = jax.jit(on.estimate, static_argnums=2)(key, theta, n)
    flat = {name: jax.flatten_util.ravel_pytree(g)[0] for name, g in {**got, **want}.items()}
    for name, same in [
        ("is_per_decision", "reward_to_go"),
        ("truncated_is(1)", "reward_to_go"),
        ("vtrace(1,1)", "learned_v_baseline"),  # λ = 1: the advantage Gₜ − V(sₜ)
        ("vtrace(inf,inf)", "learned_v_baseline"),
    ]:
        np.testing.assert_allclose(flat[name], flat[same], rtol=1e-4, atol=1e-6, err_msg=name)


def test_off_policy_estimators_refuse_unknown_names_in_one_line(cartpole):
    problem, theta = cartpole
    with pytest.raises(ValueError, match=r"^unknown \['gae\(0\)'\]; choose from \['is_per"):
        sampled.off_policy_estimators(problem, theta, ["gae(0)"])
