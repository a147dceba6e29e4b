"""Gradient estimators on any gymnax environment, for a large-sample reference.

Where no exact MDP exists (CartPole-v1, …) the reference gradient is the mean of very
many samples (Ilyas et al. 2020, "A Closer Look at Deep Policy Gradients": the cosine
similarity of n-sample estimates to a gradient from millions of samples, as n grows).
A :class:`SampledProblem` is an environment with an actor-critic network at given
parameters θ (one of :func:`pgjax.algos.networks.for_env`, or the policy of a saved run,
:func:`from_saved`).

**The samples.** An estimate from n state-action samples is one rollout of vmapped,
freshly reset environments (gymnax auto-resets inside it; truncation-correct bootstraps
from the critic at time limits and at the rollout's end): with ``rollout_steps`` T set,
n/T environments for T steps each — every n then samples the same state distribution
(the first T steps after a reset), so estimates at every n share one expectation and
their distance to a large-sample reference is variance, not a change of distribution;
without it (the default of :func:`sampled_problem`, kept for old callers) ``num_envs``
environments for n/num_envs steps.

**The estimators.** Each is the gradient of a surrogate S(θ) of the rollout's log-
probabilities ℓₜ = log πθ(aₜ|sₜ), taken with respect to θ (all parameters; those of the
critic get 0). For all but ``ppo_clip`` it is::

    S(θ) = (1/n) Σₜ sg(wₜ) ℓₜ   (−pgjax.policy_gradient_loss),  ∇S = (1/n) Σₜ wₜ ∇ℓₜ

for the weights wₜ below; Gₜ = Σₖ γᵏ rₜ₊ₖ is the reward-to-go over the rest of step t's
episode, bootstrapped from the critic where the episode is cut (a time limit, or the
rollout's end: Gₜ₊ₖ → V(sₜ₊ₖ)), and V is the network's own value head:

========================  ================================================================
``reward_to_go``          Gₜ
``learned_v_baseline``    Gₜ − V(sₜ) (= ``gae(1)``, computed by another path)
``episode_return``        R(τ) = G_{t₀} of the episode step t belongs to, t₀ its first
                          step: the discounted return of the whole episode, every step
                          weighted alike (no causality); an episode cut by the rollout's
                          end or a time limit is bootstrapped there as Gₜ is. Its
                          expectation is Σₜ γ^{t−t₀} E[Gₜ ∇ℓₜ] (past rewards cancel in
                          expectation), the γᵗ-weighted gradient of the discounted start-
                          state objective, not the undiscounted-weight one of the others
``gae(λ)``                GAE(γ, λ) with V (λ = 0: the TD(0) δ; Schulman et al. 2016)
``n_step(k)``             k-step advantages with V
``normalized_gae``        GAE(γ, 0.95) standardised over the n samples (as PPO uses it)
``ppo_clip``              ∇ of PPO's clipped surrogate at the rollout policy, below
========================  ================================================================

``ppo_clip`` is S(θ) = −``pgjax.ppo_clip_loss``(ℓ(θ), sg(ℓ(θ)), Â) with Â the GAE(γ,
0.95) advantages normalised over the n samples, as PPO's minibatch loss uses them
(Schulman et al. 2017, eq. 7): at the point itself the ratio rₜ = exp(ℓₜ − sg(ℓₜ)) is 1,
inside the clip range, so ∇S = (1/n) Σₜ Âₜ ∇ℓₜ — the ``normalized_gae`` estimate, here
obtained by differentiating PPO's own loss: the gradient of the first minibatch step of
a PPO update, before any ratio moves — the agent's own gradient estimate, whose quality
Ilyas et al. (2020) measure.

Every estimator's gradient is one vector-Jacobian product: the cotangent ∂S/∂ℓ of each
surrogate (``jax.grad`` of the surrogate as a function of ℓ) pulled back through one
forward pass of the network, all estimators' cotangents in one batched backward pass.

A policy without a critic (ES, CEM, off-policy AC) can be studied with the estimators
that need no V only, ``reward_to_go`` and ``episode_return`` (:data:`WITHOUT_CRITIC`),
and then with V ≡ 0: nothing is bootstrapped, a cut episode's return is the rewards it
collected before the cut (biased near the cut, the same bias at every n with
``rollout_steps`` set).

**Off-policy, between two policies.** :func:`off_policy_estimators` estimates the
gradient of a target θ from rollouts of another policy of the same network (an earlier
checkpoint of the run): per-decision importance sampling (unbiased for the on-policy
``reward_to_go``, whose expectation :data:`OFF_POLICY_REFERENCE` shares with less
noise), the same truncated at c̄ = 1, and V-trace's policy gradient with the target's
critic (biased: the behaviour's states).

**Degenerate points.** At some θ the gradient is (nearly) zero or carried by a few
parameters — all MLP weights zero, say: every hidden activation is 0, so only the output
biases get gradient, and on a left-right symmetric task such as CartPole even those
average to 0. Comparing estimators there compares noise. :func:`degeneracy` detects it
from a large-sample reference (:func:`reference`) by two tests that name no particular
point: the reference's norm is within its own standard error of zero, or the scores
vanish for most of the policy's parameters.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import pgjax
from pgjax._typing import PyTree
from pgjax.algos import networks, rollout
from pgjax.variance._statistics import Family

if TYPE_CHECKING:
    from pgjax.runs.store import SavedPolicy

WITHOUT_CRITIC = ("reward_to_go", "episode_return")
STUDY = ("ppo_clip", "gae(0)", "gae(0.95)", "learned_v_baseline", "reward_to_go", "episode_return")
PPO_LAMBDA = 0.95  # PPO's GAE λ (PureJaxRL and pgjax defaults)
ZERO_FRACTION = 0.5  # more of the policy's parameters with all-zero gradient: degenerate
REPEAT_BATCH_SAMPLES = 8192  # samples per vmapped batch of repeats (see _runner)


class SampledProblem(NamedTuple):
    env: Any
    env_params: Any
    model: Any  # .apply(params, obs) -> (head, value), e.g. a flax actor-critic
    gamma: float
    num_envs: int  # envs per estimate when rollout_steps is None
    rollout_steps: int | None = None  # T: an n-sample estimate is n/T envs × T steps
    has_critic: bool = True  # False: value ≡ 0, only WITHOUT_CRITIC estimators
    clip_eps: float = 0.2  # ε of ppo_clip (its gradient at ratio 1 does not depend on it)


class _WithoutCritic(NamedTuple):
    """A policy-only module as ``apply(params, obs) -> (head, 0)``."""

    module: Any

    def apply(self, params: PyTree, obs: jax.Array) -> tuple[networks.Head, jax.Array]:
        head = self.module.apply(params, obs)
        return head, jnp.zeros(jax.tree.leaves(head)[0].shape[:-1], jnp.float32)


def sampled_problem(
    name: str,
    *,
    network: str = "mlp",
    hidden: Sequence[int] = (64, 64),
    gamma: float = 0.99,
    num_envs: int = 16,
    rollout_steps: int | None = None,
    **overrides: Any,
) -> SampledProblem:
    env, env_params = pgjax.envs.make(name, **overrides)
    action_dim, discrete = networks.action_space_of(env, env_params)
    model = networks.ActorCritic(action_dim, discrete, network, tuple(hidden))
    return SampledProblem(env, env_params, model, gamma, num_envs, rollout_steps)


def from_saved(saved: SavedPolicy, *, rollout_steps: int | None = 128) -> SampledProblem:
    """The problem of a saved policy (:func:`pgjax.runs.store.load`): its network, its
    environment and its config's γ (0.99 where the config has none, as ES's), and the
    PPO clip ε where it has one. A policy without a critic gets V ≡ 0 (see the module
    docstring). Its parameters: ``saved.params_of_seed(i)``."""
    config = saved.spec.config
    model = saved.policy.module if saved.policy.has_critic else _WithoutCritic(saved.policy.module)
    return SampledProblem(
        saved.env,
        saved.env_params,
        model,
        float(getattr(config, "gamma", 0.99)),
        16,
        rollout_steps,
        bool(saved.policy.has_critic),
        float(getattr(config, "clip_eps", 0.2)),
    )


def init_params(problem: SampledProblem, key: jax.Array) -> PyTree:
    """Network parameters as flax initialises them (a random, untrained policy)."""
    obs = jnp.zeros(problem.env.observation_space(problem.env_params).shape)
    return jax.jit(problem.model.init)(key, obs)  # one program, not op-by-op dispatch


def episode_starts(terminated: jax.Array, truncated: jax.Array) -> jax.Array:
    """``[T, N]`` int: the index t₀ of the first step of the episode each step is in
    (0 for the episode already running when the rollout began)."""
    done = terminated | truncated
    steps = jnp.arange(done.shape[0])[:, None]
    starts = jnp.concatenate([jnp.ones_like(done[:1]), done[:-1]], axis=0)
    return jax.lax.cummax(jnp.where(starts, steps, 0), axis=0)


def episode_returns(tr: rollout.Transition, gamma: float | jax.Array) -> jax.Array:
    """``[T, N]`` R(τ) per step: G_{t₀} of its episode, bootstrapped at cuts as Gₜ is."""
    returns = pgjax.discounted_returns(tr.reward, tr.next_value, **_flags(tr, gamma))
    return jnp.take_along_axis(returns, episode_starts(tr.terminated, tr.truncated), axis=0)


def _flags(tr: rollout.Transition, gamma: float | jax.Array) -> dict:
    """The keyword arguments ``terminated``, ``truncated`` and ``gamma`` of a rollout."""
    return dict(terminated=tr.terminated, truncated=tr.truncated, gamma=gamma)


def _weights(n_steps: Sequence[int], lambdas: Sequence[float]) -> dict:
    """name -> ``weight(tr, γ) -> [T, N]`` wₜ of the policy-gradient surrogates."""

    def gae(lam):
        return lambda tr, g: pgjax.gae(
            tr.reward, tr.value, tr.next_value, **_flags(tr, g), lambda_=lam
        )

    def n_step(k):
        return lambda tr, g: pgjax.n_step_advantages(
            tr.reward, tr.value, tr.next_value, **_flags(tr, g), n=k
        )

    def to_go(tr, g):
        return pgjax.discounted_returns(tr.reward, tr.next_value, **_flags(tr, g))

    return {
        "reward_to_go": to_go,
        "learned_v_baseline": lambda tr, g: to_go(tr, g) - tr.value,
        "episode_return": episode_returns,
        **{f"gae({lam:g})": gae(lam) for lam in lambdas},
        **{f"n_step({k})": n_step(k) for k in n_steps},
        "normalized_gae": lambda tr, g: pgjax.normalize_advantages(gae(PPO_LAMBDA)(tr, g)),
        "ppo_clip": lambda tr, g: pgjax.normalize_advantages(gae(PPO_LAMBDA)(tr, g)),
    }


def _cotangent(name: str, weights: jax.Array, log_probs: jax.Array, clip_eps: float) -> jax.Array:
    """∂S/∂ℓ of estimator `name`'s surrogate S at the rollout's log-probabilities ℓ."""
    if name == "ppo_clip":

        def surrogate(lp):
            return -pgjax.ppo_clip_loss(
                lp, jax.lax.stop_gradient(lp), weights, clip_epsilon=clip_eps
            )
    else:

        def surrogate(lp):
            return -pgjax.policy_gradient_loss(lp, weights)

    return jax.grad(surrogate)(log_probs)


def names(
    n_steps: Sequence[int] = (1, 8), lambdas: Sequence[float] = (0.0, 0.95, 1.0)
) -> list[str]:
    return list(_weights(n_steps, lambdas))


def rollout_shape(problem: SampledProblem, n: int) -> tuple[int, int]:
    """``(environments, steps)`` of an n-sample estimate; ValueError if n does not fit."""
    if problem.rollout_steps is None:
        if n % problem.num_envs:
            raise ValueError(
                f"the number of samples must be a multiple of num_envs = "
                f"{problem.num_envs}, got {n}"
            )
        return problem.num_envs, n // problem.num_envs
    if n % problem.rollout_steps:
        raise ValueError(
            f"the number of samples must be a multiple of the rollout length "
            f"{problem.rollout_steps}, got {n}"
        )
    return n // problem.rollout_steps, problem.rollout_steps


def transitions(
    problem: SampledProblem, params: PyTree, key: jax.Array, n: int
) -> rollout.Transition:
    """The ``[T, N]`` rollout an n-sample estimate with `key` is computed from."""
    num_envs, num_steps = rollout_shape(problem, n)
    reset_key, rollout_key = jax.random.split(key)
    start = rollout.reset(reset_key, problem.env, problem.env_params, num_envs)
    run = rollout.make_rollout(problem.env, problem.env_params, problem.model.apply, num_steps)
    return run(params, start, rollout_key)[1]


def check_estimators(
    problem: SampledProblem,
    chosen: Iterable[str] | None,
    *,
    n_steps: Sequence[int] = (1, 8),
    lambdas: Sequence[float] = (0.0, 0.95, 1.0),
) -> list[str]:
    """`chosen` (default: every estimator, or :data:`WITHOUT_CRITIC` for a policy without
    a critic) as a list; ValueError naming the unknown or unusable ones."""
    rules = _weights(n_steps, lambdas)
    allowed = list(rules) if problem.has_critic else list(WITHOUT_CRITIC)
    chosen = allowed if chosen is None else list(chosen)
    unknown = [name for name in chosen if name not in rules]
    if unknown:
        raise ValueError(f"unknown {unknown}; choose from {list(rules)}")
    unusable = [name for name in chosen if name not in allowed]
    if unusable:
        raise ValueError(
            f"{unusable} need a critic, which this policy has not; choose from {allowed}"
        )
    if not chosen:
        raise ValueError("no estimator chosen")
    return chosen


def estimators(
    problem: SampledProblem,
    chosen: Iterable[str] | None = None,
    *,
    n_steps: Sequence[int] = (1, 8),
    lambdas: Sequence[float] = (0.0, 0.95, 1.0),
) -> dict[str, Family]:
    """``{"sampled": Family}`` of the `chosen` estimators (default all of :func:`names`;
    :data:`WITHOUT_CRITIC` for a policy without a critic).

    ``estimate(key, θ, n) -> {name: gradient pytree like θ}`` from the rollout
    :func:`transitions` gives for `key` (n a multiple of the rollout's envs or steps,
    :func:`rollout_shape`); ValueError for unknown estimators.
    """
    chosen = check_estimators(problem, chosen, n_steps=n_steps, lambdas=lambdas)
    rules = _weights(n_steps, lambdas)

    def estimate(key, params, n):
        tr = transitions(problem, params, key, n)

        def log_probs(p):
            head, _ = problem.model.apply(p, tr.obs)
            return networks.log_prob(head, tr.action)

        current, pull_back = jax.vjp(log_probs, params)
        cotangents = jnp.stack(
            [
                _cotangent(name, rules[name](tr, problem.gamma), current, problem.clip_eps)
                for name in chosen
            ]
        )
        (grads,) = jax.vmap(pull_back)(cotangents)
        return {
            name: jax.tree.map(lambda leaf, i=i: leaf[i], grads) for i, name in enumerate(chosen)
        }

    return {"sampled": Family(estimate, tuple(chosen))}


def policy_parameters(
    problem: SampledProblem, params: PyTree, key: jax.Array | None = None
) -> np.ndarray:
    """``[D]`` bool over the flattened θ: the parameters π(· | s) depends on at all.

    Structural, not a property of θ: the gradient of a random linear functional of the
    head at a random point (normal parameters, normal observations) is nonzero, almost
    surely, exactly for the parameters that reach the head; a critic's get an exact 0.
    """
    key = jax.random.key(0) if key is None else key
    flat, unravel = ravel_pytree(params)
    point_key, obs_key, weight_key = jax.random.split(key, 3)
    point = jax.random.normal(point_key, flat.shape, flat.dtype)
    shape = problem.env.observation_space(problem.env_params).shape
    obs = jax.random.normal(obs_key, (64, *shape))

    def functional(vector):
        head, _ = problem.model.apply(unravel(vector), obs)
        leaves = jax.tree.leaves(head)
        keys = jax.random.split(weight_key, len(leaves))
        return sum(
            jnp.sum(jax.random.normal(k, leaf.shape) * leaf)
            for k, leaf in zip(keys, leaves, strict=True)
        )

    return np.asarray(jax.jit(jax.grad(functional))(point) != 0)


class Reference(NamedTuple):
    """Large-sample means of every estimator of a family, from `repeats` independent
    estimates of `num_samples` samples each, flat ``[D]`` over θ (critic parameters
    included, where they are 0)."""

    mean: dict  # name -> [D] ḡ = (1/R) Σᵣ gᵣ
    se: dict  # name -> [D] per-component standard error std(gᵣ)/√R
    all_zero: dict  # name -> [D] bool: the component was exactly 0 in every repeat
    num_samples: int  # per repeat
    repeats: int

    @property
    def total_samples(self) -> int:
        return self.num_samples * self.repeats


def _runner(family: Family, n: int, repeats: int) -> jax.stages.Wrapped:
    """``run(params, key) -> {name: [repeats, D]}``, jitted with θ an argument: one
    compilation serves every θ of the same shapes (every checkpoint of a run). Repeats
    are vmapped in batches of about REPEAT_BATCH_SAMPLES samples."""
    batch = max(1, min(repeats, REPEAT_BATCH_SAMPLES // n))

    def run(params, key):
        def one(k):
            out = family.estimate(k, params, n)
            return {name: ravel_pytree(out[name])[0] for name in family.names}

        return jax.lax.map(one, jax.random.split(key, repeats), batch_size=batch)

    return jax.jit(run)


@functools.lru_cache(maxsize=32)
def runner(family: Family, n: int, repeats: int) -> jax.stages.Wrapped:
    """:func:`_runner`, one per (family, n, repeats) for the life of the process."""
    return _runner(family, n, repeats)


def reference_from_estimates(estimates: dict, num_samples: int) -> Reference:
    """A :class:`Reference` from ``{name: [R, D]}`` independent estimates."""
    mean, se, zero = {}, {}, {}
    for name, values in estimates.items():
        values = np.asarray(values, np.float64)
        repeats = values.shape[0]
        if repeats < 2:
            raise ValueError(
                f"a reference needs at least 2 repeats (for its standard error), got {repeats}"
            )
        mean[name] = values.mean(axis=0)
        se[name] = values.std(axis=0, ddof=1) / math.sqrt(repeats)
        zero[name] = np.all(values == 0, axis=0)
    return Reference(mean, se, zero, num_samples, repeats)


def reference_shape(problem: SampledProblem, total: int, *, repeats: int = 16) -> tuple[int, int]:
    """``(samples per repeat, repeats)`` for a reference of about `total` samples: up to
    `repeats` repeats (their spread gives the standard error; at least 2), each a whole
    number of rollouts (of the rollout's envs or steps, :func:`rollout_shape`)."""
    unit = problem.rollout_steps or problem.num_envs
    per_repeat = unit * max(1, (total // unit) // repeats)
    return per_repeat, max(2, total // per_repeat)


def reference(
    family: Family, params: PyTree, *, num_samples: int, repeats: int, key: jax.Array
) -> Reference:
    """Every member's large-sample mean and its standard error, from `repeats` estimates
    of `num_samples` samples each (Ilyas et al. 2020's "true gradient" is such a mean of
    about 10⁶ state-action pairs)."""
    return reference_from_estimates(runner(family, num_samples, repeats)(params, key), num_samples)


def degeneracy(
    ref: Reference,
    name: str,
    policy_mask: np.ndarray | None = None,
    zero_fraction: float = ZERO_FRACTION,
) -> str | None:
    """Why θ is a degenerate point for comparing estimators, or None if it is not.

    With ḡ the reference mean of estimator `name` over R repeats and tr Ĉ/R = Σₖ seₖ²
    the variance of ḡ (E‖ḡ‖² = ‖g‖² + tr C/R), ‖ḡ‖² − tr Ĉ/R estimates ‖g‖² without the
    noise's bias; the point is degenerate when that is below the noise itself, tr Ĉ/R —
    i.e. ‖ḡ‖² < 2 tr Ĉ/R, the debiased norm within one standard error √(tr Ĉ/R) of 0 —
    or when more than `zero_fraction` of the policy's parameters (`policy_mask`,
    :func:`policy_parameters`; default all) had an exactly zero gradient in every repeat.
    """
    mean, se, zero = ref.mean[name], ref.se[name], ref.all_zero[name]
    mask = np.ones(mean.shape, bool) if policy_mask is None else np.asarray(policy_mask)
    reasons = []
    fraction = float(np.mean(zero[mask])) if mask.any() else 1.0
    if fraction > zero_fraction:
        reasons.append(
            f"{int(zero[mask].sum()):,} of the policy's {int(mask.sum()):,} "
            f"parameters ({fraction:.2%}) get no gradient in any of "
            f"{ref.total_samples:,} samples"
        )
    noise = float(np.sum(se[mask] ** 2))
    square = float(np.sum(mean[mask] ** 2))
    if square <= 2.0 * noise:
        reasons.append(
            f"the reference gradient is within its standard error of zero "
            f"(‖ḡ‖ = {math.sqrt(square):.3g}, debiased "
            f"{math.sqrt(max(square - noise, 0.0)):.3g} vs SE {math.sqrt(noise):.3g})"
        )
    return "; ".join(reasons) or None


def reference_snr(ref: Reference, name: str, policy_mask: np.ndarray | None = None) -> float:
    """‖ḡ‖ / √(tr Ĉ/R): the reference's length in units of its own noise (√2 and below
    is :func:`degeneracy`'s first test)."""
    mask = slice(None) if policy_mask is None else np.asarray(policy_mask)
    noise = float(np.sum(ref.se[name][mask] ** 2))
    return float(np.linalg.norm(ref.mean[name][mask]) / math.sqrt(max(noise, 1e-300)))


def bad_sizes(problem: SampledProblem, sizes: Sequence[int]) -> list[int]:
    """The sizes that are not whole rollouts of `problem` (see :func:`rollout_shape`)."""
    bad = []
    for n in sizes:
        try:
            rollout_shape(problem, n)
        except ValueError:
            bad.append(n)
    return bad


# ------------------------------------------------------- off-policy, between checkpoints

OFF_POLICY = ("is_per_decision", "truncated_is(1)", "vtrace(1,1)", "vtrace(inf,inf)")
OFF_POLICY_REFERENCE = "learned_v_baseline"  # the target's on-policy estimator of E_π


def _off_policy_weights(tr: rollout.Transition, log_pi, log_mu, values, next_values, gamma):
    """name -> wₜ ``[T, N]`` of the off-policy surrogates (module docstring's last table)."""
    flags = _flags(tr, gamma)

    def per_decision(c_bar):
        # the ratios min(c̄, π/μ) are those of the table min(c̄μ, π), passed as log-probs
        if c_bar == math.inf:
            return pgjax.per_decision_returns(log_pi, log_mu, tr.reward, next_values, **flags)
        clipped = log_mu + jnp.minimum(log_pi - log_mu, math.log(c_bar))
        return pgjax.per_decision_returns(clipped, log_mu, tr.reward, next_values, **flags)

    def vtrace(rho_bar, c_bar):
        return pgjax.vtrace_advantages(
            log_pi, log_mu, tr.reward, values, next_values,
            **flags, rho_bar=rho_bar, c_bar=c_bar, pg_rho_bar=rho_bar,
        ).pg_advantages  # fmt: skip

    return {
        "is_per_decision": lambda: per_decision(math.inf),
        "truncated_is(1)": lambda: per_decision(1.0),
        "vtrace(1,1)": lambda: vtrace(1.0, 1.0),
        "vtrace(inf,inf)": lambda: vtrace(math.inf, math.inf),
    }


def off_policy_estimators(
    problem: SampledProblem, behaviour_params: PyTree, chosen: Iterable[str] | None = None
) -> dict[str, Family]:
    """``{"off_policy": Family}``: estimators of the target θ's gradient from rollouts of
    the behaviour policy `behaviour_params` (the same network; e.g. an earlier checkpoint
    of the run), with the target's critic V (its value head).

    ``estimate(key, θ, n)`` rolls out μ = π_{behaviour_params} exactly as
    :func:`transitions` does, recomputes log π_θ(aₜ|sₜ), V(sₜ) and V(sₜ₊₁) (the true
    successor) with θ, and weights ∇log π_θ(aₜ|sₜ) by, with ρ = π_θ/μ:

    ======================  ==============================================================
    ``is_per_decision``     Ĝₜ = Σₖ γ^{k−t} ρ_{t₀:k} rₖ (+ ρ_{t₀:k}γV(sₖ₊₁) at a cut), t₀
                            the episode's first step: unbiased for the on-policy
                            ``reward_to_go`` (the expectation of ``learned_v_baseline``)
    ``truncated_is(1)``     the same with every ratio min(1, ρ): biased
    ``vtrace(1,1)``         V-trace's policy-gradient advantage at ρ̄ = c̄ = ρ̄_pg = 1
                            (:func:`pgjax.vtrace_advantages`): μ's states, so biased
    ``vtrace(inf,inf)``     the same untruncated: biased by μ's states alone
    ======================  ==============================================================

    Raises:
      ValueError: unknown names, or a policy without a critic (V-trace and the cuts'
        bootstraps need the target's V).
    """
    chosen = list(OFF_POLICY if chosen is None else chosen)
    unknown = [name for name in chosen if name not in OFF_POLICY]
    if unknown or not chosen:
        raise ValueError(f"unknown {unknown}; choose from {list(OFF_POLICY)}")
    if not problem.has_critic:
        raise ValueError("the off-policy estimators need the target's critic, which it has not")

    def estimate(key, params, n):
        tr = transitions(problem, behaviour_params, key, n)

        def log_probs(p):
            head, _ = problem.model.apply(p, tr.obs)
            return networks.log_prob(head, tr.action)

        _, values = problem.model.apply(params, tr.obs)
        _, next_values = problem.model.apply(params, tr.next_obs)
        current, pull_back = jax.vjp(log_probs, params)
        log_mu = tr.log_prob
        rules = _off_policy_weights(
            tr, jax.lax.stop_gradient(current), log_mu, values, next_values, problem.gamma
        )
        cotangents = jnp.stack(
            [_cotangent(name, rules[name](), current, problem.clip_eps) for name in chosen]
        )
        (grads,) = jax.vmap(pull_back)(cotangents)
        return {
            name: jax.tree.map(lambda leaf, i=i: leaf[i], grads) for i, name in enumerate(chosen)
        }

    return {"off_policy": Family(estimate, tuple(chosen))}
