"""Simulated IMPALA: stale actors' log μ, the learner's V-trace inputs against a numpy
V-trace, the step at the current θ, no correction at staleness 0, one-line config errors."""

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import pgjax
from pgjax.algos import a3c, impala, networks, rollout

TINY = dict(num_workers=2, num_envs=2, num_steps=6, hidden=(8,), learning_rate=5e-2)


def _config(**fields):
    return impala.IMPALAConfig(**{"total_timesteps": 2 * 6 * 6, **TINY, **fields})


@functools.cache
def _cartpole(max_steps_in_episode=500):
    return pgjax.envs.make("CartPole-v1", max_steps_in_episode=max_steps_in_episode)


def numpy_vtrace(log_pi, log_mu, r, v, next_v, term, trunc, *, gamma, lam, rho_bar, c_bar, pg_bar):
    """V-trace (Espeholt et al. 2018, eq. 1 and section 4.2) by its definition, one env
    column at a time: ``(targets, pg_advantages)``. The batch's last step is a cut."""
    T, N = r.shape
    w = np.exp(log_pi.astype(np.float64) - log_mu)
    targets, pg = np.zeros((T, N)), np.zeros((T, N))
    for n in range(N):
        correction = 0.0  # v_{s+1} − V(x_{s+1}) within the episode
        for s in reversed(range(T)):
            cut = trunc[s, n] or s == T - 1
            inherited = 0.0 if term[s, n] or cut else correction
            bootstrap = 0.0 if term[s, n] else next_v[s, n]
            delta = r[s, n] + gamma * bootstrap - v[s, n]
            correction = (
                min(rho_bar, w[s, n]) * delta + gamma * lam * min(c_bar, w[s, n]) * inherited
            )
            targets[s, n] = v[s, n] + correction
            if term[s, n]:
                q = r[s, n]
            elif cut:
                q = r[s, n] + gamma * next_v[s, n]
            else:  # v̂ₛ₊₁ = λ vₛ₊₁ + (1 − λ) V(xₛ₊₁)
                q = r[s, n] + gamma * (lam * targets[s + 1, n] + (1 - lam) * v[s + 1, n])
            pg[s, n] = min(pg_bar, w[s, n]) * (q - v[s, n])
    return targets, pg


def numpy_gae(r, v, next_v, term, trunc, *, gamma, lam):
    """GAE(γ, λ) by its definition, truncation-correct, one env column at a time."""
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        running = 0.0
        for s in reversed(range(T)):
            ends = term[s, n] or trunc[s, n] or s == T - 1
            delta = r[s, n] + gamma * (0.0 if term[s, n] else next_v[s, n]) - v[s, n]
            running = delta + gamma * lam * running * (not ends)
            adv[s, n] = running
    return adv


@functools.cache
def _rollout_with_a_cut():
    """A CartPole rollout of 16 steps × 3 envs with a time limit of 6 (every env is cut
    twice), acted by θ_a, with a termination marked inside one episode (an early pole
    rarely falls); the current θ_b is another initialisation, its policy head's weights
    scaled up so that its ratios to θ_a's actions spread well past the clips."""
    env, env_params = _cartpole(6)
    cfg = _config(num_envs=3, num_steps=16, total_timesteps=48)
    model = networks.for_env(env, env_params, cfg)
    obs = jnp.zeros((1, 4))
    theta_a, theta_b = (model.init(jax.random.key(k), obs) for k in (1, 2))
    head = theta_b["params"]["policy"]["head"]
    theta_b["params"]["policy"]["head"] = jax.tree.map(lambda x: 200 * x, head)
    run = rollout.make_rollout(env, env_params, model.apply, cfg.num_steps)
    start = rollout.reset(jax.random.key(3), env, env_params, cfg.num_envs)
    _, tr, _ = jax.jit(run)(theta_a, start, jax.random.key(4))
    assert np.asarray(tr.truncated).sum() == 6 and not np.asarray(tr.terminated).any()
    tr = tr._replace(terminated=tr.terminated.at[8, 1].set(True))
    return model, theta_b, tr


V_TRACE = dict(gamma=0.9, gae_lambda=0.8, rho_bar=1.1, c_bar=0.8, pg_rho_bar=0.9)


def test_the_learners_vtrace_inputs_are_a_numpy_vtrace_of_the_current_critic():
    model, theta, tr = _rollout_with_a_cut()
    cfg = _config(**V_TRACE)
    inputs = jax.jit(lambda p, t: impala.learner_inputs(model, cfg, p, t))(theta, tr)
    head, values = model.apply(theta, tr.obs)
    _, next_values = model.apply(theta, tr.next_obs)
    np.testing.assert_allclose(inputs.values, values, rtol=1e-6)
    np.testing.assert_allclose(inputs.next_values, next_values, rtol=1e-6)
    log_pi = np.asarray(networks.log_prob(head, tr.action))
    np.testing.assert_allclose(inputs.log_probs, log_pi, rtol=1e-6, atol=1e-7)
    w = np.exp(log_pi - np.asarray(tr.log_prob))
    # every clip binds somewhere and passes somewhere: ρ̄ = 1.1 > ρ̄_pg = 0.9 > c̄ = 0.8
    for bar in ("rho_bar", "pg_rho_bar", "c_bar"):
        assert (w > V_TRACE[bar]).any() and (w < V_TRACE[bar]).any(), bar
    targets, pg = numpy_vtrace(
        log_pi,
        np.asarray(tr.log_prob),
        *(np.asarray(x) for x in (tr.reward, values, next_values, tr.terminated, tr.truncated)),
        gamma=V_TRACE["gamma"],
        lam=V_TRACE["gae_lambda"],
        rho_bar=V_TRACE["rho_bar"],
        c_bar=V_TRACE["c_bar"],
        pg_bar=V_TRACE["pg_rho_bar"],
    )
    np.testing.assert_allclose(inputs.value_targets, targets, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(inputs.advantages, pg, rtol=1e-5, atol=1e-5)


def test_without_correction_the_learner_takes_gae_of_the_current_critic_and_no_ratio():
    model, theta, tr = _rollout_with_a_cut()
    cfg = _config(**V_TRACE, correction="none")
    inputs = impala.learner_inputs(model, cfg, theta, tr)
    _, values = model.apply(theta, tr.obs)
    _, next_values = model.apply(theta, tr.next_obs)
    adv = numpy_gae(
        *(np.asarray(x) for x in (tr.reward, values, next_values, tr.terminated, tr.truncated)),
        gamma=V_TRACE["gamma"],
        lam=V_TRACE["gae_lambda"],
    )
    np.testing.assert_allclose(inputs.advantages, adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(inputs.value_targets, adv + values, rtol=1e-5, atol=1e-5)
    other_behaviour = tr._replace(log_prob=tr.log_prob - 1.0)
    unchanged = impala.learner_inputs(model, cfg, theta, other_behaviour)
    np.testing.assert_array_equal(unchanged.advantages, inputs.advantages)


def test_learner_inputs_are_the_same_eagerly_under_jit_and_under_vmap():
    model, theta, tr = _rollout_with_a_cut()
    cfg = _config(**V_TRACE)
    eager = impala.learner_inputs(model, cfg, theta, tr)
    jitted = jax.jit(lambda p, t: impala.learner_inputs(model, cfg, p, t))(theta, tr)
    shifted = tr._replace(log_prob=tr.log_prob - 0.3)  # a second behaviour policy
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), tr, shifted)
    mapped = jax.vmap(lambda t: impala.learner_inputs(model, cfg, theta, t))(both)
    alone = impala.learner_inputs(model, cfg, theta, shifted)
    for name, value in eager._asdict().items():
        np.testing.assert_allclose(getattr(jitted, name), value, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(getattr(mapped, name)[0], value, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(
            getattr(mapped, name)[1], getattr(alone, name), rtol=1e-6, atol=1e-6
        )


@functools.cache
def _updates(staleness):
    """Each update's state before it, and its metrics, for one seed under jit."""
    env, env_params = _cartpole()
    trainer = impala.make_train(_config(staleness=staleness), env, env_params)
    update = jax.jit(trainer.update)
    state = jax.jit(trainer.init)(jax.random.key(5))
    states, metrics = [], []
    for _ in range(trainer.num_updates):
        states.append(state)
        state, m = update(state)
        metrics.append(m)
    states.append(state)
    return states, metrics


@functools.cache
def _collector(staleness):
    """The model and the jitted ``collect`` of the actors that `_updates` runs."""
    cfg = _config(staleness=staleness)
    env, env_params = _cartpole()
    model = networks.for_env(env, env_params, cfg)
    return model, jax.jit(a3c.workers(cfg, env, env_params, model).collect)


def test_actors_act_with_the_parameters_of_k_updates_ago_and_the_learner_steps_at_the_current():
    staleness = 2
    cfg = _config(staleness=staleness)
    tx = cfg.optimizer(cfg.num_updates)
    states, metrics = _updates(staleness)
    model, collect = _collector(staleness)

    @jax.jit
    def expected_step(params, opt_state, tr):
        """The learner's step: ∇L at θ_u (not at θ_{u−k}), the inputs built at θ_u."""
        inputs = impala.learner_inputs(model, cfg, params, tr)

        def loss(p):
            h, v = model.apply(p, tr.obs)
            policy = -jnp.mean(inputs.advantages * networks.log_prob(h, tr.action))
            value = jnp.mean(0.5 * (v - inputs.value_targets) ** 2)
            return policy + cfg.vf_coef * value - cfg.ent_coef * jnp.mean(networks.entropy(h))

        updates, opt_state = tx.update(jax.grad(loss)(params), opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    opt_state = tx.init(states[0].params)
    for u, state in enumerate(states[:-1]):
        _, collect_key = jax.random.split(state.key, 2)  # as learner.on_policy splits
        _, batch, _ = collect(state, collect_key)
        tr = batch.transitions
        acting = states[max(u - staleness, 0)].params
        head, _ = model.apply(acting, tr.obs)
        np.testing.assert_allclose(
            tr.log_prob, networks.log_prob(head, tr.action), rtol=1e-6, atol=1e-6
        )
        assert int(metrics[u]["staleness"]) == min(u, staleness)
        if u > staleness:  # θ_{u−k} ≠ θ_u: the ratios tell them apart
            current, _ = model.apply(state.params, tr.obs)
            gap = networks.log_prob(current, tr.action) - tr.log_prob
            assert float(jnp.max(jnp.abs(gap))) > 1e-4
            w = np.exp(np.asarray(gap, np.float64))
            np.testing.assert_allclose(metrics[u]["importance_ratio"], w.mean(), rtol=1e-5)
            kl = np.mean(w - 1 - np.log(w))  # KL(μ‖π) ≥ 0, k3
            np.testing.assert_allclose(metrics[u]["behaviour_kl"], kl, rtol=1e-3, atol=1e-9)
            assert kl > 0
        want, opt_state = expected_step(state.params, opt_state, tr)
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
            states[u + 1].params,
            want,
        )


def test_at_lag_zero_every_ratio_is_one_and_vtrace_is_the_uncorrected_gae():
    """Update 0 acts with θ₀ itself (k = min(0, staleness) = 0): w ≡ 1, and V-trace with
    ρ = c = 1 is GAE(γ, λ), the uncorrected loop's advantages, so both take one step."""
    states, metrics = _updates(2)
    assert int(metrics[0]["staleness"]) == 0
    assert float(metrics[0]["importance_ratio"]) == 1.0
    assert float(metrics[0]["rho_clipped"]) == 0.0 and float(metrics[0]["behaviour_kl"]) == 0.0
    model, collect = _collector(2)
    tr = collect(states[0], jax.random.split(states[0].key, 2)[1])[1].transitions
    cfg = _config(staleness=2, gamma=0.9, gae_lambda=0.8)
    vtrace = impala.learner_inputs(model, cfg, states[0].params, tr)
    plain = impala.learner_inputs(
        model, dataclasses.replace(cfg, correction="none"), states[0].params, tr
    )
    np.testing.assert_array_equal(vtrace.log_probs, tr.log_prob)
    _, values = model.apply(states[0].params, tr.obs)
    _, next_values = model.apply(states[0].params, tr.next_obs)
    adv = numpy_gae(
        *(np.asarray(x) for x in (tr.reward, values, next_values, tr.terminated, tr.truncated)),
        gamma=0.9,
        lam=0.8,
    )
    for inputs in (vtrace, plain):
        np.testing.assert_allclose(inputs.advantages, adv, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(inputs.value_targets, adv + values, rtol=1e-5, atol=1e-5)


def test_two_seeds_under_jit_vmap_give_each_seeds_own_run():
    env, env_params = _cartpole()
    trainer = impala.make_train(_config(staleness=2), env, env_params)
    keys = jnp.stack([jax.random.key(5), jax.random.key(6)])
    state, metrics = jax.jit(jax.vmap(trainer))(keys)
    states, alone = _updates(2)
    for key, values in metrics.items():
        assert np.isfinite(values).all() or key in ("episode_return", "episode_length"), key
        np.testing.assert_allclose(values[0], [m[key] for m in alone], rtol=1e-5, atol=1e-6)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a[0], b, rtol=1e-5, atol=1e-6),
        state.params,
        states[-1].params,
    )


@pytest.mark.parametrize(
    "fields,message",
    [
        (dict(correction="retrace"), "IMPALAConfig.correction must be one of ('vtrace', 'none')"),
        (dict(rho_bar=0.0), "IMPALAConfig.rho_bar must be > 0, got 0.0"),
        (dict(c_bar=-1.0), "IMPALAConfig.c_bar must be > 0, got -1.0"),
        (dict(pg_rho_bar=0), "IMPALAConfig.pg_rho_bar must be > 0, got 0"),
        (dict(staleness=-1), "IMPALAConfig.staleness must be an int ≥ 0"),
        (
            dict(advantage="n_step"),
            "IMPALAConfig.advantage must be 'gae' under correction='vtrace'",
        ),
    ],
)
def test_bad_config_values_raise_one_line_naming_the_field(fields, message):
    with pytest.raises(ValueError, match=re.escape(message)) as error:
        impala.IMPALAConfig(**fields)
    assert "\n" not in str(error.value)


def test_n_step_advantages_are_the_uncorrected_loops_option():
    assert impala.IMPALAConfig(advantage="n_step", correction="none").advantage == "n_step"
