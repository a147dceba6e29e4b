"""Pathwise, score-function and mixed estimators on continuous-action environments.

The registry of :mod:`pgjax.variance` for a Gaussian policy aₜ = μθ(sₜ) + σθ(sₜ) ⊙ εₜ in an
environment whose transition can be differentiated: pgjax's LQG world (with the exact
finite-horizon gradient of :func:`pgjax.exact.lqg_gradient` as the reference), and the
gymnax tasks with transition gradients, Pendulum-v1 and MountainCarContinuous-v0 (with a
large-sample reference, :func:`pgjax.variance.large_sample_reference`). The objective is
the H-step discounted return J_H(θ) = E[Σ_{t<H} γᵗ rₜ] of fresh episodes.

**The samples.** An estimate from n samples is built from n independent trajectories of
H steps (n episodes of the horizon H): per trajectory i a start s₀ⁱ, the action noise
εₜⁱ ~ N(0, I) and the environment's inputs (LQG: process noise wₜⁱ; gymnax: the step's
PRNG keys), all drawn from the estimate's key before the rollout. Every estimator below is
computed from the *same* trajectories (common random numbers), so their differences are
paired. Each is the mean over the n trajectories of a per-trajectory estimate gᵢ
(:func:`per_sample_gradients` returns the gᵢ themselves).

==============================  ========================================================
``pathwise``                    ∇θ Σₜ γᵗ rₜ(θ; ε, w) through policy, rewards and dynamics
                                (:func:`pgjax.pathwise_gradient`; Mohamed et al. 2020, §5)
``pathwise_truncated(k)``       the same with the state held constant every k steps
                                (``truncation=k``; k ≥ H cuts nowhere: ``pathwise``):
                                biased, no gradient path through more than k transitions
``pathwise_no_dynamics``        ``dynamics_gradient=False``: ∂f/∂s and ∂r/∂s cut, ∂f/∂a,
                                ∂r/∂a and the policy's ∂μ/∂s kept (biased)
``score_function``              Σₜ ∇θ log πθ(aₜ|sₜ) Σ_{t'≥t} γ^{t'} r_{t'} (Williams 1992;
                                :func:`pgjax.score_function_objective`)
``score_function_baseline``     the same minus bₜⁱ = (1/(n − 1)) Σ_{j≠i} Σ_{t'≥t} γ^{t'} r_{t'}ʲ,
                                the leave-one-out mean reward-to-go of the other n − 1
                                trajectories: independent of trajectory i, so unbiased
                                (n = 1: no baseline)
``alpha_mixture(a)``            a ĝ_pw + (1 − a) ĝ_sfb, the α-order gradient of Suh et al.
                                (2022, §4) with fixed α = a ∈ [0, 1] (ĝ_sfb: the estimate
                                with the baseline); unbiased
``inverse_variance_mixture``    the same with α = :func:`pgjax.inverse_variance_alpha` of
                                the n paired per-trajectory estimates (``paired=True``):
                                α = (tr Σ_sfb − tr C)/tr(Σ_pw + Σ_sfb − 2C), the weighting
                                of Parmas et al. (2018, PIPPS) applied to whole estimates;
                                n ≥ 2. α depends on the samples, so the mixture is
                                unbiased only up to O(1/n)
==============================  ========================================================

Of these, ``pathwise`` (for dynamics and rewards differentiable almost everywhere along
the trajectories: not MountainCarContinuous-v0's goal, where the episode ends and the
reward jumps), both score functions and ``alpha_mixture(a)`` are unbiased
(:data:`UNBIASED`).

**The policy.** On LQG the linear Gaussian policy u = Kx + σ ⊙ ε with θ =
``{"K": [m, n], "log_std": [m]}`` (σ = exp log σ), so that the exact reference is
∇_K J_H and ∂J_H/∂log σᵢ = σᵢ ∂J_H/∂σᵢ (:func:`exact_gradient`). On gymnax environments
the Gaussian :class:`pgjax.algos.networks.PolicyNet` (an MLP or linear in [s, 1], state-
free log σ), or the policy of a saved run (:func:`from_saved`: any loop's policy on a
continuous action space, ``apg`` and ``ppo`` included; a critic's parameters get 0).

References: Mohamed, Rosca, Figurnov & Mnih (2020), "Monte Carlo Gradient Estimation in
Machine Learning"; Williams (1992); Parmas, Rasmussen, Peters & Doya (2018), "PIPPS";
Suh, Simchowitz, Zhang & Tedrake (2022), "Do Differentiable Simulators Give Better Policy
Gradients?"; Fazel, Ge, Kakade & Mesbahi (2018) for the LQG gradient.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import pgjax
from pgjax._typing import PyTree
from pgjax.algos import apg, networks, rollout
from pgjax.envs import lqg
from pgjax.estimators import pathwise as estimators_pathwise
from pgjax.variance import _statistics
from pgjax.variance._statistics import Family

if TYPE_CHECKING:
    from gymnax.environments import environment

    from pgjax.runs.store import SavedPolicy

__all__ = [
    "DEFAULT",
    "UNBIASED",
    "ContinuousProblem",
    "check_names",
    "combine",
    "component",
    "estimators",
    "exact_gradient",
    "from_saved",
    "gymnax_problem",
    "init_params",
    "lqg_problem",
    "names",
    "per_sample_gradients",
    "problem",
    "reference",
    "study",
    "trajectories",
]

DEFAULT = (
    "pathwise",
    "pathwise_truncated(5)",
    "pathwise_no_dynamics",
    "score_function",
    "score_function_baseline",
    "alpha_mixture(0.5)",
    "inverse_variance_mixture",
)
UNBIASED = ("pathwise", "score_function", "score_function_baseline", "alpha_mixture")
REFERENCE_ESTIMATOR = "score_function_baseline"  # unbiased whatever the dynamics
REFERENCE_REPEATS = 16

_FIXED = (
    "pathwise",
    "pathwise_no_dynamics",
    "score_function",
    "score_function_baseline",
    "inverse_variance_mixture",
)
_TRUNCATED = re.compile(r"pathwise_truncated\((\d+)\)\Z")
_ALPHA = re.compile(r"alpha_mixture\(([^()]*)\)\Z")


class ContinuousProblem(NamedTuple):
    """A Gaussian policy in a differentiable environment, one trajectory at a time.

    `policy` and `step` work on one trajectory as a batch of 1 (leaves ``[1, ...]``); the
    registry vmaps them over the n trajectories of an estimate. `sample` draws the n
    trajectories' randomness at once, with as few PRNG calls as it can (each call is a
    threefry circuit that XLA compiles anew in every program).
    """

    name: str  # the environment's name
    env: Any
    env_params: Any
    policy: Callable  # (θ, state) -> (mean [1, A], std broadcastable to it)
    step: Callable  # (state, action [1, A], env_input) -> (state, reward [1])
    sample: Callable  # (key, n, H) -> (s₀ [n, 1, …], ε [n, H, 1, A], inputs [n, H, 1, …])
    action_dim: int
    gamma: float
    max_horizon: int | None  # the episode's time limit (None: any H)
    module: Any = None  # the flax module of a network policy (None on LQG)
    exact: bool = False  # an exact reference exists (LQG)


# ------------------------------------------------------------------------ problems


def _flat_normal(key: jax.Array, shape: tuple) -> jax.Array:
    """Standard normals of `shape`, drawn flat and reshaped: the same numbers as a draw
    of shape (size,), and XLA:CPU compiles the flat threefry circuit in a fraction of the
    time it takes for a rank-3 one (jax 0.10: 0.6 s against 12 s for 16 × 16 × 10)."""
    return jax.random.normal(key, (math.prod(shape),), jnp.float32).reshape(shape)


def lqg_problem(**overrides: Any) -> ContinuousProblem:
    """The LQG world of ``pgjax.envs.make("LQG", **overrides)`` with u = Kx + σ ⊙ ε."""
    env, env_params = pgjax.envs.make("LQG", **overrides)

    def policy(theta, x):
        return x @ theta["K"].T, jnp.exp(theta["log_std"])

    def step(x, u, w):
        return lqg.dynamics(env_params, x, u, w)

    num_states, num_inputs = env.num_states, env.num_inputs

    def sample(key, n: int, horizon: int):
        """x₀ = F₀ξ₀, εₜ and wₜ = Fξₜ (as ``env.sample_initial_state`` and
        ``env.sample_process_noise`` draw them) from one standard-normal draw."""
        size = num_states + horizon * (num_inputs + num_states)
        xi = _flat_normal(key, (n, size))
        start = xi[:, None, :num_states] @ jnp.asarray(env_params.initial_factor, jnp.float32).T
        rest = xi[:, num_states:].reshape(n, horizon, 1, num_inputs + num_states)
        noise = rest[..., :num_inputs]
        inputs = rest[..., num_inputs:] @ jnp.asarray(env_params.noise_factor, jnp.float32).T
        return start, noise, inputs

    return ContinuousProblem(
        "LQG",
        env,
        env_params,
        policy,
        step,
        sample,
        action_dim=num_inputs,
        gamma=float(env_params.discount),
        max_horizon=None,
        exact=True,
    )


def _check_env(name: str, env: environment.Environment, env_params: environment.EnvParams) -> int:
    """The action size of a differentiable continuous-action env; ValueError otherwise."""
    action_dim, discrete = networks.action_space_of(env, env_params)
    if discrete:
        raise ValueError(
            f"{name} has a discrete action space; the pathwise estimators need "
            "continuous actions (LQG, Pendulum-v1, MountainCarContinuous-v0)"
        )
    if not env.supports_transition_gradients:
        raise ValueError(
            f"{name} does not support transition gradients (gymnax's "
            "with_transition_gradients); choose LQG, Pendulum-v1 or "
            "MountainCarContinuous-v0"
        )
    return action_dim


def _gymnax(
    name: str,
    env: environment.Environment,
    env_params: environment.EnvParams,
    head_fn: Callable,
    gamma: float,
    module: Any,
) -> ContinuousProblem:
    action_dim = _check_env(name, env, env_params)
    env = env.with_transition_gradients()
    step = apg.make_step(env, env_params)

    def sample(key, n: int, horizon: int):
        """n resets (one vmapped call), ε and the steps' keys ``[n, H, 1]``."""
        reset_key, noise_key, step_key = jax.random.split(key, 3)
        s = rollout.reset(reset_key, env, env_params, n)
        start = apg.Unroll(
            s.env_state, s.obs, jnp.ones((n,), jnp.float32), jnp.zeros((n,), jnp.float32)
        )
        start = jax.tree.map(lambda x: x[:, None], start)
        noise = _flat_normal(noise_key, (n, horizon, 1, action_dim))
        return start, noise, jax.random.split(step_key, n * horizon).reshape(n, horizon, 1)

    def policy(theta, state):
        head = head_fn(theta, state.obs)
        return head.mean, jnp.exp(head.log_std)

    return ContinuousProblem(
        name,
        env,
        env_params,
        policy,
        step,
        sample,
        action_dim=action_dim,
        gamma=float(gamma),
        max_horizon=int(env_params.max_steps_in_episode),
        module=module,
    )


def gymnax_problem(
    name: str,
    *,
    network: str = "mlp",
    hidden: Sequence[int] = (64, 64),
    activation: str = "tanh",
    gamma: float = 0.99,
    **overrides: Any,
) -> ContinuousProblem:
    """A gymnax environment with transition gradients and a Gaussian ``PolicyNet``;
    ValueError for a discrete or non-differentiable environment."""
    env, env_params = pgjax.envs.make(name, **overrides)
    if isinstance(env, lqg.LQG):
        raise ValueError("use lqg_problem for LQG (its linear policy has the exact reference)")
    _check_env(name, env, env_params)
    module = networks.policy_for_env(env, env_params, network, tuple(hidden), activation)
    return _gymnax(name, env, env_params, module.apply, gamma, module)


def from_saved(saved: SavedPolicy) -> ContinuousProblem:
    """The problem of a saved policy (:func:`pgjax.runs.store.load`) on its environment,
    with its config's γ (0.99 where it has none); the parameters are
    ``saved.params_of_seed(i)`` (a critic's, where the policy has one, get gradient 0)."""
    gamma = float(getattr(saved.spec.config, "gamma", 0.99))
    return _gymnax(
        saved.spec.env, saved.env, saved.env_params, saved.policy.head, gamma, saved.policy.module
    )


def problem(name: str, **options: Any) -> ContinuousProblem:
    """:func:`lqg_problem` for ``"LQG"``, :func:`gymnax_problem` otherwise."""
    return lqg_problem(**options) if name == "LQG" else gymnax_problem(name, **options)


def init_params(problem: ContinuousProblem, key: jax.Array, theta: str = "init") -> PyTree:
    """θ of a named point.

    LQG: ``"0"`` (K = 0, σ = 1; the default ``"init"`` is the same) or ``"random"``
    (K ~ N(0, 0.5²) from `key`, σ = 1). Network policies: ``"init"`` (flax's
    initialisation for `key`) or ``"0"`` (every parameter 0).
    """
    if problem.exact:
        m, n = problem.env.num_inputs, problem.env.num_states
        if theta not in ("0", "init", "random"):
            raise ValueError(f"theta must be 0 or random on LQG, got {theta!r}")
        gain = (
            0.5 * jax.random.normal(key, (m, n))
            if theta == "random"
            else jnp.zeros((m, n), jnp.float32)
        )
        return {"K": gain, "log_std": jnp.zeros((m,), jnp.float32)}
    if theta not in ("0", "init"):
        raise ValueError(f"theta must be init or 0 on a network policy, got {theta!r}")
    obs = jnp.zeros((1, *problem.env.observation_space(problem.env_params).shape), jnp.float32)
    params = jax.jit(problem.module.init)(key, obs)
    return jax.tree.map(jnp.zeros_like, params) if theta == "0" else params


def exact_gradient(problem: ContinuousProblem, params: PyTree, horizon: int) -> dict:
    """∇θ J_H on LQG at θ = {"K", "log_std"}: ``lqg_gradient`` with the chain rule
    ∂J/∂log σ = σ ∂J/∂σ. A pytree like θ."""
    if not problem.exact:
        raise ValueError(f"{problem.name} has no exact gradient; use reference()")
    std = jnp.exp(params["log_std"])
    gradient = pgjax.exact.lqg_gradient(
        problem.env.problem(problem.env_params), params["K"], std, horizon=int(horizon)
    )
    return {"K": gradient.K, "log_std": std * gradient.std}


# ------------------------------------------------------------------------ the names


def _parse(name: str) -> tuple[str, Any]:
    """(kind, argument) of a registry name; ValueError for anything else."""
    if name in _FIXED:
        return name, None
    match = _TRUNCATED.match(name)
    if match:
        k = int(match.group(1))
        if k < 1:
            raise ValueError(f"{name}: the truncation k must be at least 1")
        return "pathwise_truncated", k
    match = _ALPHA.match(name)
    if match:
        try:
            alpha = float(match.group(1))
        except ValueError:
            alpha = math.nan
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"{name}: the weight a must be a number in [0, 1]")
        return "alpha_mixture", alpha
    raise ValueError(f"unknown {name!r}")


def names() -> list[str]:
    """The registry's names, the parameterised ones with their argument as a letter."""
    return [
        "pathwise",
        "pathwise_truncated(k)",
        "pathwise_no_dynamics",
        "score_function",
        "score_function_baseline",
        "alpha_mixture(a)",
        "inverse_variance_mixture",
    ]


def is_name(name: str) -> bool:
    """Whether `name` is one of this registry's estimators."""
    try:
        _parse(name)
    except ValueError:
        return False
    return True


def check_names(chosen: Iterable[str] | None = None) -> list[str]:
    """`chosen` (default :data:`DEFAULT`) as a list; ValueError naming an unknown, a
    repeated or a malformed one."""
    chosen = list(DEFAULT) if chosen is None else list(chosen)
    if not chosen:
        raise ValueError("no estimator chosen")
    for name in chosen:
        try:
            _parse(name)
        except ValueError as error:
            raise ValueError(f"{error}; choose from {', '.join(names())}") from None
    repeated = sorted({name for name in chosen if chosen.count(name) > 1})
    if repeated:
        raise ValueError(f"{repeated} chosen more than once")
    return chosen


def minimum_samples(chosen: Iterable[str]) -> int:
    """The least n the chosen estimators work with (2 for ``inverse_variance_mixture``)."""
    return 2 if "inverse_variance_mixture" in chosen else 1


# ------------------------------------------------------------------------ estimates


def trajectories(
    problem: ContinuousProblem, key: jax.Array, n: int, horizon: int
) -> tuple[PyTree, jax.Array, PyTree]:
    """The randomness of the n trajectories of an estimate with `key`: s₀ ``[n, 1, …]``,
    ε ``[n, H, 1, A]`` and the env inputs ``[n, H, 1, …]`` (trajectory i: index i)."""
    return problem.sample(key, n, horizon)


def _reward_to_go(rewards: jax.Array, gamma: float) -> jax.Array:
    """Σ_{t'≥t} γ^{t'} r_{t'} along axis 1 of ``[n, H, 1]`` rewards (plain cumulative sums)."""
    weights = gamma ** np.arange(rewards.shape[1], dtype=np.float64)
    weighted = rewards * jnp.asarray(weights, rewards.dtype)[None, :, None]
    return jnp.flip(jnp.cumsum(jnp.flip(weighted, axis=1), axis=1), axis=1)


def _leave_one_out(to_go: jax.Array) -> jax.Array:
    """bⁱ = mean over j ≠ i of the reward-to-go, ``[n, H, 1]`` (0 for n = 1)."""
    n = to_go.shape[0]
    if n == 1:
        return jnp.zeros_like(to_go)
    return (jnp.sum(to_go, axis=0, keepdims=True) - to_go) / (n - 1.0)


def _truncation(k: int, horizon: int) -> int | None:
    """The rollout's ``truncation`` for ``pathwise_truncated(k)`` at horizon H: k itself
    up to H (k = H cuts nowhere), None (no cut) beyond."""
    return None if k > horizon else k


def component(truncation: int | None, dynamics_gradient: bool = True) -> str:
    """The name of a pathwise variant's per-trajectory estimates: ``"pathwise"``,
    ``"pathwise_truncated(k)"`` or ``"pathwise_no_dynamics"``."""
    if not dynamics_gradient:
        return "pathwise_no_dynamics"
    return "pathwise" if truncation is None else f"pathwise_truncated({truncation})"


def _requirements(
    chosen: Iterable[str], horizon: int
) -> tuple[list[tuple[int | None, bool]], list[bool]]:
    """The pathwise variants {(truncation, dynamics_gradient)} and score functions
    {baseline?} that the chosen estimators are built from."""
    variants: set[tuple[int | None, bool]] = set()
    scores: set[bool] = set()
    for name in chosen:
        kind, argument = _parse(name)
        if kind == "pathwise":
            variants.add((None, True))
        elif kind == "pathwise_truncated":
            variants.add((_truncation(argument, horizon), True))
        elif kind == "pathwise_no_dynamics":
            variants.add((None, False))
        elif kind == "score_function":
            scores.add(False)
        else:  # the baseline's score function, and the mixtures of it with the pathwise
            scores.add(True)
            if kind != "score_function_baseline":
                variants.add((None, True))
    return sorted(variants, key=lambda v: component(*v)), sorted(scores)


def per_sample_gradients(
    problem: ContinuousProblem, horizon: int, chosen: Iterable[str] | None = None
) -> Callable:
    """``gradients(key, θ, n) -> {component: pytree like θ with leading axis [n]}``.

    The per-trajectory estimates gᵢ of the n trajectories of `key`, those that the
    `chosen` estimators need: ``"pathwise"``, ``"pathwise_truncated(k)"`` (k ≤ H; a larger
    k is ``"pathwise"``), ``"pathwise_no_dynamics"`` (:func:`component`),
    ``"score_function"`` and ``"score_function_baseline"``. An estimator's estimate is
    the mean over axis 0 (for the mixtures, the mixture of the means of ``"pathwise"``
    and ``"score_function_baseline"``).
    """
    chosen = check_names(chosen)
    horizon = int(horizon)
    if horizon < 1:
        raise ValueError(f"the horizon must be at least 1, got {horizon}")
    if problem.max_horizon is not None and horizon > problem.max_horizon:
        raise ValueError(
            f"the horizon must be at most {problem.name}'s episode length "
            f"{problem.max_horizon}, got {horizon}"
        )
    variants, scores = _requirements(chosen, horizon)
    gamma = problem.gamma

    def pathwise_one(params, truncation, dynamics_gradient, start, noise, inputs):
        return estimators_pathwise.pathwise_gradient(
            problem.policy,
            problem.step,
            params,
            start,
            noise,
            inputs,
            gamma=gamma,
            truncation=truncation,
            dynamics_gradient=dynamics_gradient,
        )

    def score_log_probs(params, start, noise, inputs):
        out = estimators_pathwise.reparameterized_rollout(
            problem.policy, problem.step, params, start, noise, inputs, pathwise=False
        )
        return out.log_probs, out.rewards

    def score_one(params, baselines, start, noise, inputs):
        """One rollout, one pull-back per baseline (its cotangent ∂S/∂ℓ)."""
        log_probs, pull_back, rewards = jax.vjp(
            lambda p: score_log_probs(p, start, noise, inputs), params, has_aux=True
        )

        def cotangent(baseline):
            return jax.grad(
                lambda lp: jnp.mean(
                    estimators_pathwise.score_function_objective(
                        lp, rewards, gamma=gamma, baseline=baseline
                    )
                )
            )(log_probs)

        return [pull_back(cotangent(b))[0] for b in baselines]

    def gradients(key, params, n: int) -> dict:
        if n < minimum_samples(chosen):
            raise ValueError(
                f"inverse_variance_mixture needs at least 2 trajectories per estimate, got n = {n}"
            )
        start, noise, inputs = trajectories(problem, key, n, horizon)
        out, rewards = {}, None
        for truncation, dynamics_gradient in variants:
            grads, unroll = jax.vmap(
                functools.partial(pathwise_one, params, truncation, dynamics_gradient)
            )(start, noise, inputs)
            out[component(truncation, dynamics_gradient)] = grads
            rewards = unroll.rewards
        if scores:
            if rewards is None:  # a forward pass only, for the baseline's rewards
                rewards = jax.vmap(lambda s, e, i: score_log_probs(params, s, e, i)[1])(
                    start, noise, inputs
                )
            rewards = jax.lax.stop_gradient(rewards)  # [n, H, 1]
            baselines = {
                False: jnp.zeros_like(rewards),
                True: _leave_one_out(_reward_to_go(rewards, gamma)),
            }
            chosen_baselines = jnp.stack([baselines[b] for b in scores], axis=1)
            grads = jax.vmap(lambda b, s, e, i: score_one(params, list(b), s, e, i))(
                chosen_baselines, start, noise, inputs
            )
            for with_baseline, g in zip(scores, grads, strict=True):
                out["score_function_baseline" if with_baseline else "score_function"] = g
        return out

    return gradients


def _mean(samples: PyTree) -> PyTree:
    return jax.tree.map(lambda x: jnp.mean(x, axis=0), samples)


def combine(horizon: int, chosen: Iterable[str] | None = None) -> Callable:
    """``combine(samples) -> {name: gradient like θ}``: the `chosen` estimators' estimates
    from the per-trajectory estimates of :func:`per_sample_gradients` at horizon H."""
    chosen = check_names(chosen)
    full = component(None)

    def estimates(samples: dict) -> dict:
        result = {}
        for name in chosen:
            kind, argument = _parse(name)
            if kind == "pathwise_truncated":
                result[name] = _mean(samples[component(_truncation(argument, horizon))])
            elif kind in (
                "pathwise",
                "pathwise_no_dynamics",
                "score_function",
                "score_function_baseline",
            ):
                result[name] = _mean(samples[name])
            else:
                pw, sf = samples[full], samples["score_function_baseline"]
                alpha = (
                    argument
                    if kind == "alpha_mixture"
                    else estimators_pathwise.inverse_variance_alpha(pw, sf, paired=True)
                )
                result[name] = estimators_pathwise.alpha_mixture(_mean(pw), _mean(sf), alpha=alpha)
        return result

    return estimates


def estimators(
    problem: ContinuousProblem, horizon: int, chosen: Iterable[str] | None = None
) -> dict[str, Family]:
    """``{"pathwise": Family}`` of the `chosen` estimators (default :data:`DEFAULT`) at
    horizon H, for :func:`pgjax.variance.compare`: ``estimate(key, θ, n) -> {name:
    gradient like θ}``, every name from the same n trajectories
    (``combine(per_sample_gradients(key, θ, n))``). ValueError for an unknown name or a
    horizon beyond the episode."""
    chosen = check_names(chosen)
    gradients = per_sample_gradients(problem, horizon, chosen)
    estimates = combine(horizon, chosen)

    def estimate(key, params, n):
        return estimates(gradients(key, params, n))

    return {"pathwise": Family(estimate, tuple(chosen))}


# ------------------------------------------------------------------------ references


class Reference(NamedTuple):
    gradient: jax.Array  # [D] flat g*
    se: jax.Array | None  # [D] its standard error (None: exact)
    kind: str  # in words
    degenerate: str | None = None  # why θ is a degenerate point, or None


def reference(
    problem: ContinuousProblem,
    params: PyTree,
    horizon: int,
    *,
    num_samples: int = 0,
    repeats: int = REFERENCE_REPEATS,
    key: jax.Array | None = None,
    estimator: str = REFERENCE_ESTIMATOR,
) -> Reference:
    """g* at horizon H: exact on LQG; elsewhere the mean of `repeats` × `num_samples`
    trajectories of the unbiased `estimator` (:func:`pgjax.variance.large_sample_reference`),
    with its standard error and the degeneracy test of :func:`pgjax.variance.sampled.degeneracy`."""
    if problem.exact:  # one program, not op-by-op dispatch of the Riccati recursion
        flat = jax.jit(lambda p: ravel_pytree(exact_gradient(problem, p, horizon))[0])(params)
        return Reference(flat, None, f"exact ∇J_H (pgjax.exact.lqg_gradient, H = {horizon})")
    from pgjax.variance import sampled

    check_names([estimator])
    if num_samples < minimum_samples([estimator]) or repeats < 2:
        raise ValueError(
            f"a large-sample reference needs at least "
            f"{minimum_samples([estimator])} trajectories in each of at least "
            f"2 repeats, got {num_samples} × {repeats}"
        )
    key = jax.random.key(0) if key is None else key
    family = estimators(problem, horizon, [estimator])["pathwise"]
    mean, se = _statistics.large_sample_reference(
        lambda k, p, n: family.estimate(k, p, n)[estimator],
        params,
        num_samples=num_samples,
        repeats=repeats,
        key=key,
    )
    summary = sampled.Reference(
        {estimator: np.asarray(mean)},
        {estimator: np.asarray(se)},
        {estimator: np.asarray((mean == 0) & (se == 0))},
        num_samples,
        repeats,
    )
    return Reference(
        mean,
        se,
        f"mean of {num_samples * repeats:,} trajectories of "
        f"{estimator} ({repeats} repeats, H = {horizon})",
        sampled.degeneracy(summary, estimator),
    )


def reference_shape(
    horizon: int, total_steps: int, repeats: int = REFERENCE_REPEATS
) -> tuple[int, int]:
    """(trajectories per repeat, repeats) of a reference of about `total_steps` env
    steps at horizon H: `repeats` repeats of at least 2 trajectories each."""
    return max(2, total_steps // (int(horizon) * repeats)), repeats


def study(
    problem: ContinuousProblem,
    params: PyTree,
    *,
    horizons: Sequence[int],
    num_samples: Sequence[int],
    repeats: int,
    key: jax.Array,
    chosen: Iterable[str] | None = None,
    reference_steps: int = 1 << 20,
    reference_estimator: str = REFERENCE_ESTIMATOR,
    bootstrap: int = 200,
    on_progress: Callable | None = None,
) -> dict:
    """Every chosen estimator at every horizon H and number of trajectories n.

    For each H: the reference (:func:`reference`: exact on LQG, else about
    `reference_steps` env steps of `reference_estimator` with key ``fold_in(key, 1)``)
    and :func:`pgjax.variance.compare` of :func:`estimators` with key ``fold_in(key, 2)``
    (the same repeat keys at every H and n). ``on_progress(H, name, n)`` after each.

    Returns:
      ``{"horizons": [H…], "num_samples": [n…], "results": {H: compare's dict},
      "references": {H: Reference}}``.
    """
    chosen = check_names(chosen)
    horizons = [int(h) for h in horizons]
    sizes = [int(n) for n in num_samples]
    results, references = {}, {}
    for horizon in horizons:
        family = estimators(problem, horizon, chosen)  # checks H first
        per_repeat, ref_repeats = reference_shape(horizon, reference_steps)
        references[horizon] = reference(
            problem,
            params,
            horizon,
            num_samples=per_repeat,
            repeats=ref_repeats,
            key=jax.random.fold_in(key, 1),
            estimator=reference_estimator,
        )
        progress = None if on_progress is None else functools.partial(on_progress, horizon)
        results[horizon] = _statistics.compare(
            family,
            params,
            num_samples=sizes,
            repeats=repeats,
            key=jax.random.fold_in(key, 2),
            reference=references[horizon].gradient,
            bootstrap=bootstrap,
            on_progress=progress,
        )
    return {
        "horizons": horizons,
        "num_samples": sizes,
        "results": results,
        "references": references,
    }
