"""Pathwise (reparameterized), deterministic and mixed policy-gradient estimators.

Where the dynamics and the reward are differentiable — a differentiable simulator, a
learned model, a linear-quadratic system — the gradient of the expected return
J(θ) = E[Σₜ γᵗ rₜ] can be taken *through* the trajectory instead of through the
log-likelihood of its actions. Three families live here, next to the score function
they are compared with.

- **Pathwise (reparameterization) gradient** (Mohamed, Rosca, Figurnov & Mnih 2020,
  "Monte Carlo Gradient Estimation in Machine Learning", §5). A Gaussian policy acts by
  aₜ = μθ(sₜ) + σθ(sₜ) ⊙ εₜ with εₜ ∼ N(0, I) drawn before the rollout, so that the
  whole trajectory sₜ₊₁ = f(sₜ, aₜ, wₜ), rₜ = r(sₜ, aₜ, wₜ) (wₜ exogenous noise or a
  PRNG key) is a deterministic, differentiable function of θ at fixed (ε, w). Then ::

      ∇θ J = E_{ε,w}[∇θ Σₜ γᵗ rₜ(θ; ε, w)],

  and the sample mean of ∇θ Σₜ γᵗ rₜ over a batch is unbiased whenever f and r are
  differentiable almost everywhere along the trajectories (Mohamed et al., §5.3).
  :func:`reparameterized_rollout` runs this rollout as one ``lax.scan`` over the
  horizon H; :func:`pathwise_gradient` differentiates it. Two standard ways of cutting
  the backward pass are options of the rollout (both biased, both lower-variance over
  long or chaotic horizons; Parmas et al. 2018, §2–3, and Suh et al. 2022, §3, analyse
  why the full pathwise gradient can explode): ``truncation=k`` holds the state
  constant every k steps (``stop_gradient`` at t = k, 2k, …), so no gradient path
  crosses more than k transitions; ``dynamics_gradient=False`` cuts the state-to-state
  Jacobian ∂f/∂s (and ∂r/∂s) but keeps ∂f/∂a, ∂r/∂a and the policy's own ∂μ/∂s.

- **Score-function (likelihood-ratio) gradient** on the same rollout (Williams 1992,
  "Simple statistical gradient-following algorithms for connectionist reinforcement
  learning"; Mohamed et al. 2020, §4)::

      ∇θ J = E[Σₜ ∇θ log πθ(aₜ|sₜ) (Σ_{t'≥t} γ^{t'} r_{t'} − bₜ)],

  with the sampled actions and states held fixed, for any baseline bₜ that does not
  depend on aₜ. :func:`score_function_objective` is the surrogate whose θ-gradient is
  this estimate; the rollout records log πθ(sg(aₜ) | sg(sₜ)) for it. Its name,
  :func:`rollout_score_function_gradient`, tells it from the generic black-box
  estimator ∇θ E_{x∼p(x;θ)}[f(x)] of :func:`pgjax.estimators.scores.score_function_gradient`.

- **Deterministic policy gradient** (Silver, Lever, Heess, Degris, Wierstra & Riedmiller
  2014, "Deterministic Policy Gradient Algorithms", theorem 1 and §4.3): for a
  deterministic policy a = μθ(s), ::

      ∇θ J = E_{s∼ρ^μ}[∇θμθ(s) ∇ₐQ^μ(s, a)|_{a=μθ(s)}],

  with ∇θμθ(s) the P × A Jacobian (P parameters, A action dimensions).
  :func:`deterministic_policy_gradient_loss` is the surrogate whose negative gradient
  is the sample mean; ∇ₐQ comes from a critic (e.g. ``jax.grad`` of Q in its action).
  The *compatible* critic Q^w(s, a) = (a − μθ(s))ᵀ ∇θμθ(s)ᵀ w + V(s), linear in the
  features φ(s, a) = ∇θμθ(s)(a − μθ(s)), has ∇ₐQ^w(s, a) = ∇θμθ(s)ᵀ w, so the DPG
  becomes E[∇θμθ(s) ∇θμθ(s)ᵀ] w (Silver et al., theorem 3):
  :func:`compatible_deterministic_features`, :func:`compatible_deterministic_gradient`,
  with the Jacobians from :func:`deterministic_policy_jacobians`.

- **Mixtures of the pathwise and the score-function estimate**: ĝ_α = α ĝ_pw +
  (1 − α) ĝ_sf (:func:`alpha_mixture`) is unbiased for any fixed α when both are.
  For independent estimates its variance α² tr Σ_pw + (1 − α)² tr Σ_sf is smallest at
  the inverse-variance weight α* = tr Σ_sf / (tr Σ_pw + tr Σ_sf)
  (:func:`inverse_variance_alpha`; with ``paired=True`` the cross-covariance of two
  estimates from the same trajectories is included): the weighting of Parmas,
  Rasmussen, Peters & Doya (2018), "PIPPS: Flexible Model-Based Policy Search Robust
  to the Curse of Chaos" (which applies it per time step inside the backward pass;
  here it weighs two whole gradient estimates), and the α-order gradient of Suh,
  Simchowitz, Zhang & Tedrake (2022), "Do Differentiable Simulators Give Better Policy
  Gradients?", §4, whose bias check (``max_bias``) shrinks α towards the unbiased
  score function when the pathwise mean disagrees with it — as it does at
  discontinuities or stiff contacts, where the pathwise gradient is biased (their §3).

Shapes: per-step arrays are time-major ``[H, *batch]`` as everywhere in pgjax; actions
and the standard-normal noise are ``[H, *batch, A]``; the state is any pytree whose
leaves carry the batch axes as the step function expects. Gradients and samples of
gradients are pytrees shaped like the policy parameters (samples with a leading axis).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jax.typing import ArrayLike

from pgjax._typing import PyTree
from pgjax.estimators import checks
from pgjax.estimators._core import mean_over_valid
from pgjax.estimators.distributions import gaussian_log_prob

__all__ = [
    "Rollout",
    "alpha_mixture",
    "compatible_deterministic_features",
    "compatible_deterministic_gradient",
    "deterministic_policy_gradient_loss",
    "deterministic_policy_jacobians",
    "inverse_variance_alpha",
    "pathwise_gradient",
    "pathwise_objective",
    "reparameterized_rollout",
    "rollout_score_function_gradient",
    "score_function_objective",
]
_SCORE_FN = "rollout_score_function_gradient"


class Rollout(NamedTuple):
    """One reparameterized rollout of H steps (:func:`reparameterized_rollout`).

    The per-step fields come in the order of a transition: what the policy did
    (``actions``, ``log_probs``), then what the environment returned (``rewards``).
    """

    actions: jax.Array  # [H, *batch, A] aₜ = μθ(sₜ) + σθ(sₜ) ⊙ εₜ
    log_probs: jax.Array  # [H, *batch] log πθ(sg(aₜ) | sg(sₜ)), the score-function term
    rewards: jax.Array  # [H, *batch] rₜ, differentiable in θ along the pathwise chain
    final_state: PyTree  # s_H, a pytree like the initial state


# ------------------------------------------------------------------------------ helpers


def _is_traced(tree: PyTree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def _inexact(x: ArrayLike) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def _stop_state(state: PyTree) -> PyTree:
    """sg on the state's floating leaves (integers and PRNG keys carry no gradient)."""
    return jax.tree_util.tree_map(lambda x: jax.lax.stop_gradient(x) if _inexact(x) else x, state)


def _shapes(tree: PyTree) -> list[jax.ShapeDtypeStruct]:
    return [
        jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x))
        for x in jax.tree_util.tree_leaves(tree)
    ]


def _bool(x: object, fn: str, arg: str) -> bool:
    if not isinstance(x, (bool, np.bool_)):
        raise checks.error(fn, arg, f"must be a Python bool (static), got {x!r}")
    return bool(x)


def _policy_output(out: object, fn: str) -> tuple[jax.Array, jax.Array]:
    """(mean, std) of `policy` (abstract or concrete), or an InputError naming `policy`."""
    if not (isinstance(out, (tuple, list)) and len(out) == 2):
        raise checks.error(
            fn, "policy", f"(params, state) must return (mean, std), got {type(out).__name__}"
        )
    mean, std = out
    for name, x in (("mean", mean), ("std", std)):
        if not (hasattr(x, "shape") and hasattr(x, "dtype")) or not jnp.issubdtype(
            x.dtype, jnp.floating
        ):
            raise checks.error(
                fn, "policy", f"(params, state) must return a floating {name} array, got {x}"
            )
    return mean, std


class _Spec(NamedTuple):
    horizon: int
    batch: tuple[int, ...]
    truncation: int | None
    dynamics_gradient: bool


def _validate(
    fn: str,
    policy: Callable[[PyTree, PyTree], tuple[jax.Array, jax.Array]],
    step: Callable[[PyTree, jax.Array, PyTree], tuple[PyTree, jax.Array]],
    params: PyTree,
    state: PyTree,
    action_noise: ArrayLike,
    env_inputs: PyTree,
    truncation: int | None,
    dynamics_gradient: bool,
) -> tuple[_Spec, jax.Array]:
    """Every trace-time check of a rollout: shapes and dtypes, and std > 0 if concrete."""
    checks.callable_taking(policy, 2, fn, "policy", "policy(params, state)")
    checks.callable_taking(step, 3, fn, "step", "step(state, action, env_input)")
    action_noise = checks.float_array(
        action_noise, fn, "action_noise", min_rank=2, layout="[H, *batch, A]"
    )
    horizon = action_noise.shape[0]
    if truncation is not None:
        truncation = checks.positive_int(truncation, fn, "truncation")
        if truncation > horizon:
            raise checks.error(
                fn,
                "truncation",
                f"must be at most the horizon H = {horizon} "
                f"(`action_noise`'s first axis), got {truncation}",
            )
    dynamics_gradient = _bool(dynamics_gradient, fn, "dynamics_gradient")
    for leaf in jax.tree_util.tree_leaves(params):
        if not _inexact(leaf):
            raise checks.error(
                fn, "params", f"must hold floating arrays, got dtype {jnp.result_type(leaf)}"
            )

    mean, std = _policy_output(jax.eval_shape(policy, params, state), fn)
    if mean.shape != action_noise.shape[1:]:
        raise checks.error(
            fn,
            "action_noise",
            f"must be [H, *batch, A] with [*batch, A] the shape of the "
            f"policy's mean {mean.shape}, got {action_noise.shape}",
        )
    try:
        broadcast = np.broadcast_shapes(std.shape, mean.shape)
    except ValueError:
        broadcast = None
    if broadcast != mean.shape:
        raise checks.error(
            fn,
            "policy",
            f"must return a std broadcastable to the mean's shape {mean.shape}, "
            f"got std of shape {std.shape}",
        )
    for leaf in jax.tree_util.tree_leaves(env_inputs):
        if jnp.ndim(leaf) < 1 or jnp.shape(leaf)[0] != horizon:
            raise checks.error(
                fn,
                "env_inputs",
                f"must be a pytree whose every leaf has the leading axis "
                f"H = {horizon} of `action_noise`, got a leaf of shape {jnp.shape(leaf)}",
            )
    batch = mean.shape[:-1]
    action = jax.ShapeDtypeStruct(mean.shape, mean.dtype)
    first_input = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(jnp.shape(x)[1:], jnp.result_type(x)), env_inputs
    )
    out = jax.eval_shape(step, state, action, first_input)
    if not (isinstance(out, (tuple, list)) and len(out) == 2):
        raise checks.error(
            fn,
            "step",
            f"(state, action, env_input) must return (next_state, reward), got "
            f"{type(out).__name__}",
        )
    next_state, reward = out
    next_tree = jax.tree_util.tree_structure(next_state)
    state_tree = jax.tree_util.tree_structure(state)
    # mypy cannot compare PyTreeDefs (a compiled class without type stubs)
    if next_tree != state_tree:  # type: ignore[operator]
        raise checks.error(
            fn,
            "step",
            f"must return a next state with the tree structure of `state` "
            f"{state_tree}, got {next_tree}",
        )
    for new, old in zip(_shapes(next_state), _shapes(state), strict=True):
        if (new.shape, new.dtype) != (old.shape, old.dtype):
            raise checks.error(
                fn,
                "step",
                f"must return a next state whose leaves keep the shapes and "
                f"dtypes of `state`, got {new.dtype}{list(new.shape)} for "
                f"{old.dtype}{list(old.shape)}",
            )
    if not (
        hasattr(reward, "shape")
        and jnp.issubdtype(reward.dtype, jnp.floating)
        and reward.shape == batch
    ):
        raise checks.error(
            fn,
            "step",
            f"must return a floating reward of the batch shape {batch} "
            f"(the policy's mean without its action axis), got {reward}",
        )

    if not _is_traced((params, state)):  # an eager call: the std's values can be looked at
        std_values = checks.concrete_values(policy(params, state)[1])
        if std_values is not None and std_values.size and not np.all(std_values > 0):
            raise checks.error(
                fn,
                "policy",
                f"must return std > 0, got a minimum of {np.min(std_values):g} "
                f"at the initial state",
            )
    spec = _Spec(horizon, tuple(batch), truncation, dynamics_gradient)
    return spec, action_noise


def _gaussian_action(
    policy: Callable[[PyTree, PyTree], tuple[jax.Array, jax.Array]],
    params: PyTree,
    state: PyTree,
    noise: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(a, μ, σ broadcast to μ): a = μθ(s) + σθ(s) ⊙ ε."""
    mean, std = policy(params, state)
    std = jnp.broadcast_to(std, mean.shape).astype(mean.dtype)
    noise = noise.astype(mean.dtype)
    return mean + std * noise, mean, std


def _fixed_log_prob(mean: jax.Array, std: jax.Array, noise: jax.Array) -> jax.Array:
    """log πθ(sg(a) | ·) for a = μ + σ ⊙ ε, with a − μ formed as σ ⊙ ε.

    The value of log N(a; μ, σ) depends on a − μ only, which is σ ⊙ ε exactly; writing
    a = sg(σ ⊙ ε + μ) as the constant c = sg(σ ⊙ ε) + sg(μ), the log-density is
    log N(c; μ, σ) = gaussian_log_prob(μ − sg(μ), log σ, sg(σ ⊙ ε)): the same function of
    θ (every derivative), without the cancellation of forming (μ + σε) − μ in floating
    point, which loses z = ε entirely for σ ≪ |μ|·eps.
    """
    noise = noise.astype(mean.dtype)
    offset = jax.lax.stop_gradient(std * noise)
    return gaussian_log_prob(mean - jax.lax.stop_gradient(mean), jnp.log(std), offset)


def _scan_rollout(
    policy: Callable[[PyTree, PyTree], tuple[jax.Array, jax.Array]],
    step: Callable[[PyTree, jax.Array, PyTree], tuple[PyTree, jax.Array]],
    params: PyTree,
    state: PyTree,
    action_noise: jax.Array,
    env_inputs: PyTree,
    spec: _Spec,
    *,
    pathwise: bool,
) -> Rollout:
    k = spec.truncation

    def body(s, xs):
        t, noise, env_input = xs
        if k is not None:
            cut = (t > 0) & (t % k == 0)
            s = jax.tree_util.tree_map(
                lambda x: jnp.where(cut, jax.lax.stop_gradient(x), x) if _inexact(x) else x, s
            )
        fixed = _stop_state(s)
        if pathwise:
            action, _, _ = _gaussian_action(policy, params, s, noise)
            _, mean, std = _gaussian_action(policy, params, fixed, noise)
        else:  # the score function only: one policy evaluation at the held state
            action, mean, std = _gaussian_action(policy, params, fixed, noise)
            action = jax.lax.stop_gradient(action)
        log_prob = _fixed_log_prob(mean, std, noise)
        dynamics_state = s if spec.dynamics_gradient else fixed
        next_state, reward = step(dynamics_state, action, env_input)
        return next_state, (reward, action, log_prob)

    steps = jnp.arange(spec.horizon)
    final_state, (rewards, actions, log_probs) = jax.lax.scan(
        body, state, (steps, action_noise, env_inputs)
    )
    return Rollout(actions=actions, log_probs=log_probs, rewards=rewards, final_state=final_state)


def _discount_weights(fn: str, rewards: jax.Array, gamma: ArrayLike) -> jax.Array:
    """wₜ = Π_{i<t} γᵢ (γᵗ for a scalar γ), ``[H, *batch]``, built by products (no γ⁰
    power whose γ-derivative would be NaN at γ = 0)."""
    gamma = checks.unit_interval(gamma, rewards, fn, "gamma")
    gamma = jnp.broadcast_to(gamma, rewards.shape)
    shifted = jnp.concatenate([jnp.ones_like(gamma[:1]), gamma[:-1]], axis=0)
    return jnp.cumprod(shifted, axis=0)


def _rewards(fn: str, rewards: ArrayLike) -> jax.Array:
    return checks.float_array(rewards, fn, "rewards", min_rank=1)


def _pathwise_objective(fn: str, rewards: ArrayLike, gamma: ArrayLike) -> jax.Array:
    rewards = _rewards(fn, rewards)
    return jnp.sum(_discount_weights(fn, rewards, gamma) * rewards, axis=0)


def _score_objective(
    fn: str, log_probs: ArrayLike, rewards: ArrayLike, gamma: ArrayLike, baseline: ArrayLike | None
) -> jax.Array:
    rewards = _rewards(fn, rewards)
    log_probs = checks.float_array(log_probs, fn, "log_probs")
    checks.same_shape(log_probs, rewards, fn, "log_probs", "rewards", layout="[H, *batch]")
    dtype = jnp.result_type(rewards, log_probs)
    rewards, log_probs = rewards.astype(dtype), log_probs.astype(dtype)
    weighted = _discount_weights(fn, rewards, gamma) * rewards
    to_go = jax.lax.cumsum(weighted, axis=0, reverse=True)  # Σ_{t'≥t} γ^{t'} r_{t'}
    if baseline is not None:
        baseline = checks.float_array(baseline, fn, "baseline")
        if baseline.ndim != 0:
            checks.same_shape(baseline, rewards, fn, "baseline", "rewards", layout="[H, *batch]")
        to_go = to_go - baseline.astype(dtype)
    return jnp.sum(log_probs * jax.lax.stop_gradient(to_go), axis=0)


def _batch_mean(x: jax.Array) -> jax.Array:
    return jnp.mean(x) if x.ndim else x


# ----------------------------------------------------------------------- the rollout


def reparameterized_rollout(
    policy: Callable[[PyTree, PyTree], tuple[jax.Array, jax.Array]],
    step: Callable[[PyTree, jax.Array, PyTree], tuple[PyTree, jax.Array]],
    params: PyTree,
    state: PyTree,
    action_noise: ArrayLike,
    env_inputs: PyTree | None = None,
    *,
    truncation: int | None = None,
    dynamics_gradient: bool = True,
    pathwise: bool = True,
) -> Rollout:
    """H steps of a Gaussian policy in a differentiable environment, as one ``lax.scan``.

    For t = 0, …, H − 1 (module docstring)::

        aₜ = μθ(sₜ) + σθ(sₜ) ⊙ εₜ,   (sₜ₊₁, rₜ) = step(sₜ, aₜ, env_inputsₜ),

    so rₜ, aₜ and s_H are differentiable functions of θ at fixed noise, and the
    rollout records log πθ(sg(aₜ) | sg(sₜ)) for the score function. Any batch shape
    lives inside the state and the noise; the rollout is jit-, vmap- and grad-safe.

    Args:
      policy: ``policy(params, state) -> (mean [*batch, A], std)``, std broadcastable
        to the mean and > 0 (checked at the initial state on an eager call).
      step: ``step(state, action, env_input) -> (next_state, reward [*batch])``; the
        next state keeps the state's tree structure, shapes and dtypes. `env_input` is
        the t-th slice of `env_inputs`, or None.
      params: θ, a pytree of float arrays.
      state: s₀, any pytree.
      action_noise: ``[H, *batch, A]`` standard-normal εₜ (cast to the mean's dtype).
      env_inputs: None, or a pytree whose leaves all have the leading axis H: PRNG keys
        of a stochastic step, or exogenous noise such as process noise wₜ.
      truncation: None (full backpropagation) or a static int k in [1, H]: the state is
        held constant (``stop_gradient``) at t = k, 2k, …, so no gradient path runs
        through more than k transitions.
      dynamics_gradient: False computes sₜ₊₁, rₜ = step(sg(sₜ), aₜ, ·): the step's
        state Jacobian is cut, while aₜ still carries θ into sₜ₊₁ and rₜ, and the
        policy's own dependence on sₜ is kept.
      pathwise: False holds the actions too (aₜ under ``stop_gradient``): only the
        log-probabilities depend on θ, the step is never differentiated (a
        non-differentiable simulator may be used), and the policy is evaluated once
        per step instead of twice.

    Returns:
      :class:`Rollout` with actions ``[H, *batch, A]``, log_probs ``[H, *batch]``,
      rewards ``[H, *batch]`` and the final state s_H.
    """
    fn = "reparameterized_rollout"
    pathwise = _bool(pathwise, fn, "pathwise")
    spec, action_noise = _validate(
        fn, policy, step, params, state, action_noise, env_inputs, truncation, dynamics_gradient
    )
    return _scan_rollout(
        policy, step, params, state, action_noise, env_inputs, spec, pathwise=pathwise
    )


def pathwise_objective(rewards: ArrayLike, *, gamma: ArrayLike) -> jax.Array:
    """The discounted return Σₜ wₜ rₜ of each trajectory, differentiable in the rewards.

    wₜ = γᵗ for a scalar γ (Πᵢ₍ᵢ₎₌₀ᵗ⁻¹ γᵢ for per-step discounts). Its θ-gradient along a
    :func:`reparameterized_rollout` is the pathwise estimate; no bootstrap, no episode
    boundaries (a pathwise rollout is one fixed-horizon episode per batch entry).

    Args:
      rewards: ``[H, *batch]`` floats.
      gamma: γ, a scalar or ``[H, *batch]``, in [0, 1] (keyword-only, required).

    Returns:
      ``[*batch]``.
    """
    return _pathwise_objective("pathwise_objective", rewards, gamma)


def score_function_objective(
    log_probs: ArrayLike, rewards: ArrayLike, *, gamma: ArrayLike, baseline: ArrayLike | None = None
) -> jax.Array:
    """The score-function surrogate Σₜ log πθ(aₜ|sₜ) · sg(Σ_{t'≥t} γ^{t'} r_{t'} − bₜ).

    Its θ-gradient is the REINFORCE estimate of ∇θ E[Σₜ γᵗ rₜ] with reward-to-go
    (Williams 1992; Sutton & Barto 2018, 13.3 for the γᵗ factor), unbiased for any bₜ
    that does not depend on aₜ; its value is not the return. The rewards carry no
    gradient here.

    Args:
      log_probs: ``[H, *batch]`` log πθ(aₜ|sₜ) with the actions and states held fixed
        (:attr:`Rollout.log_probs`).
      rewards: ``[H, *batch]`` floats.
      gamma: γ, a scalar or ``[H, *batch]``, in [0, 1] (keyword-only, required).
      baseline: None, a scalar, or ``[H, *batch]`` bₜ, subtracted from the discounted
        reward-to-go (b is on the scale of γᵗGₜ; used as a constant).

    Returns:
      ``[*batch]``.
    """
    return _score_objective("score_function_objective", log_probs, rewards, gamma, baseline)


def pathwise_gradient(
    policy: Callable[[PyTree, PyTree], tuple[jax.Array, jax.Array]],
    step: Callable[[PyTree, jax.Array, PyTree], tuple[PyTree, jax.Array]],
    params: PyTree,
    state: PyTree,
    action_noise: ArrayLike,
    env_inputs: PyTree | None = None,
    *,
    gamma: ArrayLike,
    truncation: int | None = None,
    dynamics_gradient: bool = True,
) -> tuple[PyTree, Rollout]:
    """The pathwise estimate ∇θ mean_b Σₜ γᵗ rₜ(θ; ε, w) of ∇θ E[Σₜ γᵗ rₜ].

    ``jax.grad`` of the batch mean of :func:`pathwise_objective` along
    :func:`reparameterized_rollout`. The gradient of the objective: ascend it (negate
    it for an optimizer that minimizes).

    Args:
      policy, step, params, state, action_noise, env_inputs, truncation, dynamics_gradient: as
        :func:`reparameterized_rollout`.
      gamma: γ, a scalar or ``[H, *batch]``, in [0, 1] (keyword-only, required).

    Returns:
      ``(grads, rollout)``: a pytree shaped like `params`, and the :class:`Rollout`.
    """
    fn = "pathwise_gradient"
    spec, action_noise = _validate(
        fn, policy, step, params, state, action_noise, env_inputs, truncation, dynamics_gradient
    )
    _pathwise_objective(fn, jnp.zeros((spec.horizon, *spec.batch)), gamma)  # γ's checks

    def objective(p):
        rollout = _scan_rollout(
            policy, step, p, state, action_noise, env_inputs, spec, pathwise=True
        )
        return _batch_mean(_pathwise_objective(fn, rollout.rewards, gamma)), rollout

    return jax.grad(objective, has_aux=True)(params)


def rollout_score_function_gradient(
    policy: Callable[[PyTree, PyTree], tuple[jax.Array, jax.Array]],
    step: Callable[[PyTree, jax.Array, PyTree], tuple[PyTree, jax.Array]],
    params: PyTree,
    state: PyTree,
    action_noise: ArrayLike,
    env_inputs: PyTree | None = None,
    *,
    gamma: ArrayLike,
    baseline: ArrayLike | None = None,
) -> tuple[PyTree, Rollout]:
    """The score-function estimate of ∇θ E[Σₜ γᵗ rₜ] on a rollout with fixed noise.

    ``jax.grad`` of the batch mean of :func:`score_function_objective` on a
    ``reparameterized_rollout(..., pathwise=False)``: the actions are sampled as
    aₜ = μθ(sₜ) + σθ(sₜ) ⊙ εₜ but held fixed, so the step is never differentiated.

    Args:
      policy, step, params, state, action_noise, env_inputs: as
        :func:`reparameterized_rollout`.
      gamma: γ, a scalar or ``[H, *batch]``, in [0, 1] (keyword-only, required).
      baseline: None, a scalar or ``[H, *batch]`` (:func:`score_function_objective`).

    Returns:
      ``(grads, rollout)``: a pytree shaped like `params`, and the :class:`Rollout`.
    """
    fn = _SCORE_FN
    spec, action_noise = _validate(
        fn, policy, step, params, state, action_noise, env_inputs, None, True
    )
    like = jnp.zeros((spec.horizon, *spec.batch))
    _score_objective(fn, like, like, gamma, baseline)  # γ's and the baseline's checks

    def objective(p):
        rollout = _scan_rollout(
            policy, step, p, state, action_noise, env_inputs, spec, pathwise=False
        )
        surrogate = _score_objective(fn, rollout.log_probs, rollout.rewards, gamma, baseline)
        return _batch_mean(surrogate), rollout

    return jax.grad(objective, has_aux=True)(params)


# --------------------------------------------------------- deterministic policy gradient


def _action_batch(fn: str, actions: ArrayLike, arg: str = "actions") -> jax.Array:
    return checks.float_array(actions, fn, arg, min_rank=1, layout="[*batch, A]")


def deterministic_policy_gradient_loss(
    actions: ArrayLike, action_value_grads: ArrayLike, *, mask: ArrayLike | None = None
) -> jax.Array:
    """The DPG surrogate L = −mean_b Σₐ sg(∇ₐQ(s, a)|_{a=μθ(s)}) · μθ(s)ₐ.

    −∇θL = mean_b ∇θμθ(s) ∇ₐQ(s, a)|_{a=μθ(s)}, the sample deterministic policy
    gradient of Silver et al. (2014), theorem 1 (off-policy with a critic: their
    eq. 15). Minimize it.

    Args:
      actions: ``[*batch, A]`` μθ(s), differentiable in θ.
      action_value_grads: ``[*batch, A]`` ∇ₐQ(s, a) at a = μθ(s), used as constants.
      mask: None (every state counts) or a ``[*batch]`` boolean array of the states
        that count; the mean is over the valid ones (0 when none is).

    Returns:
      The scalar loss.
    """
    fn = "deterministic_policy_gradient_loss"
    actions = _action_batch(fn, actions)
    grads = checks.float_array(action_value_grads, fn, "action_value_grads")
    checks.same_shape(grads, actions, fn, "action_value_grads", "actions", layout="[*batch, A]")
    mask = checks.optional_mask(mask, jax.ShapeDtypeStruct(actions.shape[:-1], bool), fn)
    dtype = jnp.result_type(actions, grads)
    per_state = jnp.sum(jax.lax.stop_gradient(grads.astype(dtype)) * actions.astype(dtype), axis=-1)
    return -mean_over_valid(per_state, mask)


def _jacobians(fn: str, policy_jacobians: ArrayLike) -> jax.Array:
    return checks.float_array(
        policy_jacobians, fn, "policy_jacobians", min_rank=2, layout="[*batch, P, A]"
    )


def compatible_deterministic_features(
    policy_jacobians: ArrayLike, actions: ArrayLike, mean_actions: ArrayLike
) -> jax.Array:
    """φ(s, a) = ∇θμθ(s) (a − μθ(s)): the features of the compatible DPG critic.

    Q^w(s, a) = φ(s, a)ᵀ w + V(s) has ∇ₐQ^w(s, a) = ∇θμθ(s)ᵀ w, the condition of the
    compatible function approximation theorem for deterministic policies (Silver et
    al. 2014, §4.3, theorem 3); fit w to Q by (gradient) TD on these features, e.g.
    :func:`pgjax.estimators.critics.linear_td0_update`.

    Args:
      policy_jacobians: ``[*batch, P, A]`` ∇θμθ(s), entry [p, a] = ∂μₐ/∂θₚ over the P
        flattened parameters (:func:`deterministic_policy_jacobians`).
      actions: ``[*batch, A]`` the actions taken (exploratory, off-policy).
      mean_actions: ``[*batch, A]`` μθ(s).

    Returns:
      φ, ``[*batch, P]``.
    """
    fn = "compatible_deterministic_features"
    jac = _jacobians(fn, policy_jacobians)
    actions = _action_batch(fn, actions)
    mean_actions = checks.float_array(mean_actions, fn, "mean_actions")
    checks.same_shape(mean_actions, actions, fn, "mean_actions", "actions", layout="[*batch, A]")
    if jac.shape[:-2] + jac.shape[-1:] != actions.shape:
        raise checks.error(
            fn,
            "policy_jacobians",
            f"must be [*batch, P, A] with [*batch, A] the shape of "
            f"`actions` {actions.shape}, got {jac.shape}",
        )
    dtype = jnp.result_type(jac, actions, mean_actions)
    return jnp.einsum(
        "...pa,...a->...p", jac.astype(dtype), actions.astype(dtype) - mean_actions.astype(dtype)
    )


def compatible_deterministic_gradient(
    policy_jacobians: ArrayLike, weights: ArrayLike, *, mask: ArrayLike | None = None
) -> jax.Array:
    """The DPG with a compatible critic: mean_b ∇θμθ(s) ∇θμθ(s)ᵀ w (Silver et al. 2014, §4.3).

    With Q^w of :func:`compatible_deterministic_features`, ∇ₐQ^w = ∇θμθ(s)ᵀ w, and the
    deterministic policy gradient E[∇θμθ(s) ∇ₐQ^w] is this; it equals −∇θ of
    :func:`deterministic_policy_gradient_loss` with ``action_value_grads = Jᵀw``.

    Args:
      policy_jacobians: ``[*batch, P, A]`` ∇θμθ(s).
      weights: w, ``[P]``.
      mask: None (every state counts) or a ``[*batch]`` boolean array of the states
        that count (the mean is over the valid ones).

    Returns:
      ``[P]``, in the flattened parameter order of the Jacobians (an ascent direction).
    """
    fn = "compatible_deterministic_gradient"
    jac = _jacobians(fn, policy_jacobians)
    weights = checks.float_array(weights, fn, "weights", min_rank=1, layout="[P]")
    if weights.shape != jac.shape[-2:-1]:
        raise checks.error(
            fn,
            "weights",
            f"must be [P] with P = {jac.shape[-2]} (`policy_jacobians` "
            f"[*batch, P, A] = {jac.shape}), got {weights.shape}",
        )
    batch = jac.shape[:-2]
    mask = checks.optional_mask(mask, jax.ShapeDtypeStruct(batch, bool), fn)
    dtype = jnp.result_type(jac, weights)
    jac, weights = jac.astype(dtype), weights.astype(dtype)
    action_grads = jnp.einsum("...pa,p->...a", jac, weights)  # ∇ₐQ^w = Jᵀw
    per_state = jnp.einsum("...pa,...a->...p", jac, action_grads)
    per_state = jnp.where(mask[..., None], per_state, jnp.zeros((), dtype))
    count = jnp.maximum(jnp.sum(mask), 1).astype(dtype)
    return jnp.sum(per_state.reshape(-1, per_state.shape[-1]), axis=0) / count


def deterministic_policy_jacobians(
    mean_fn: Callable[[PyTree, PyTree], jax.Array],
    params: PyTree,
    states: PyTree,
    *,
    batch_ndim: int = 1,
) -> jax.Array:
    """∇θμθ(s) for every state of a batch: ``[*batch, P, A]``, entry [p, a] = ∂μₐ/∂θₚ.

    P counts the parameters in ``jax.flatten_util.ravel_pytree(params)`` order; the
    Jacobian of one state is ``jax.jacrev`` (A backward passes), vmapped over the batch.

    Args:
      mean_fn: ``mean_fn(params, state) -> [A]`` μθ(s) of one state.
      params: θ, a pytree of float arrays.
      states: a pytree whose leaves start with the `batch_ndim` batch axes.
      batch_ndim: the number of leading batch axes (static int ≥ 0).

    Returns:
      ``[*batch, P, A]``.
    """
    fn = "deterministic_policy_jacobians"
    checks.callable_taking(mean_fn, 2, fn, "mean_fn", "mean_fn(params, state)")
    if (
        isinstance(batch_ndim, (bool, np.bool_))
        or not isinstance(batch_ndim, (int, np.integer))
        or batch_ndim < 0
    ):
        raise checks.error(fn, "batch_ndim", f"must be a Python int ≥ 0, got {batch_ndim!r}")
    flat, unravel = ravel_pytree(params)
    if flat.size == 0 or not _inexact(flat):
        raise checks.error(
            fn, "params", f"must hold floating parameters, got {flat.dtype}[{flat.size}]"
        )
    leaves = jax.tree_util.tree_leaves(states)
    batch = {jnp.shape(x)[:batch_ndim] for x in leaves}
    if not leaves or len(batch) != 1 or any(jnp.ndim(x) < batch_ndim for x in leaves):
        raise checks.error(
            fn,
            "states",
            f"every leaf must start with the same {batch_ndim} batch axes "
            f"(`batch_ndim`), got leaf shapes {[jnp.shape(x) for x in leaves]}",
        )
    one_state = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(jnp.shape(x)[batch_ndim:], jnp.result_type(x)), states
    )
    out = jax.eval_shape(mean_fn, params, one_state)
    if not (hasattr(out, "shape") and out.ndim == 1 and jnp.issubdtype(out.dtype, jnp.floating)):
        raise checks.error(
            fn,
            "mean_fn",
            f"(params, state) must return a floating action vector [A] for one state, got {out}",
        )

    def one(state):
        return jax.jacrev(lambda f: mean_fn(unravel(f), state))(flat).T

    for _ in range(batch_ndim):
        one = jax.vmap(one)
    return one(states)


# ------------------------------------------------------------------------------ mixtures


def _alike(
    fn: str, first: PyTree, second: PyTree, first_arg: str, second_arg: str
) -> tuple[list[jax.Array], list[jax.Array], jax.tree_util.PyTreeDef]:
    """The leaves of two pytrees of one structure and matching float leaves."""
    first_leaves, first_tree = jax.tree_util.tree_flatten(first)
    second_leaves, second_tree = jax.tree_util.tree_flatten(second)
    # mypy cannot compare PyTreeDefs (a compiled class without type stubs)
    if first_tree != second_tree:  # type: ignore[operator]
        raise checks.error(
            fn,
            second_arg,
            f"must have the tree structure of `{first_arg}` {first_tree}, got {second_tree}",
        )
    if not first_leaves:
        raise checks.error(fn, first_arg, "holds no arrays")
    first_leaves = [checks.float_array(x, fn, first_arg) for x in first_leaves]
    second_leaves = [checks.float_array(x, fn, second_arg) for x in second_leaves]
    return first_leaves, second_leaves, first_tree


def alpha_mixture(pathwise: PyTree, score: PyTree, *, alpha: ArrayLike) -> PyTree:
    """The α-order gradient ĝ_α = α ĝ_pw + (1 − α) ĝ_sf (Suh et al. 2022, §4).

    α = 1 is the pathwise (first-order) estimate, α = 0 the score-function
    (zeroth-order) one; for a fixed α the mixture is unbiased when both are.

    Args:
      pathwise: ĝ_pw, a pytree of float arrays.
      score: ĝ_sf, a pytree of the same structure and leaf shapes.
      alpha: a scalar in [0, 1] (keyword-only; checked when concrete, and a traced α
        outside [0, 1] makes the mixture NaN; e.g. from :func:`inverse_variance_alpha`).

    Returns:
      A pytree like `pathwise`.
    """
    fn = "alpha_mixture"
    first, second, tree = _alike(fn, pathwise, score, "pathwise", "score")
    for a, b in zip(first, second, strict=True):
        checks.same_shape(b, a, fn, "score", "pathwise")
    alpha_array = checks.as_array(alpha, fn, "alpha")
    if alpha_array.ndim != 0 or not (
        jnp.issubdtype(alpha_array.dtype, jnp.floating)
        or jnp.issubdtype(alpha_array.dtype, jnp.integer)
    ):
        raise checks.error(
            fn, "alpha", f"must be a real scalar, got {alpha_array.dtype}{list(alpha_array.shape)}"
        )
    concrete = checks.concrete_values(alpha)
    if concrete is not None and not 0 <= concrete <= 1:
        raise checks.error(fn, "alpha", f"must lie in [0, 1], got {concrete:g}")
    mixed = []
    for a, b in zip(first, second, strict=True):
        dtype = jnp.result_type(a, b)
        weight = alpha_array.astype(dtype)
        if concrete is None:  # traced: outside [0, 1] it is NaN, as γ and λ are
            weight = checks.poison_if_outside(weight, (weight >= 0) & (weight <= 1))
        mixed.append(weight * a.astype(dtype) + (1 - weight) * b.astype(dtype))
    return jax.tree_util.tree_unflatten(tree, mixed)


def _flat_samples(fn: str, leaves: list[jax.Array], arg: str) -> jax.Array:
    """The samples as one ``[n, D]`` matrix (leaves ``[n, ...]`` with one n ≥ 2)."""
    counts = {x.shape[0] if x.ndim else None for x in leaves}
    if len(counts) != 1 or None in counts:
        raise checks.error(
            fn,
            arg,
            f"every leaf must be [n, ...] with one sample count n, got leaf shapes "
            f"{[x.shape for x in leaves]}",
        )
    n = counts.pop()
    assert n is not None  # refused above
    if n < 2:
        raise checks.error(fn, arg, f"needs at least 2 samples (axis 0) for a variance, got {n}")
    return jnp.concatenate([x.reshape(n, -1) for x in leaves], axis=1)


def _trace_of_mean_covariance(x: jax.Array, y: jax.Array) -> jax.Array:
    """tr Ĉov(x̄, ȳ) = Σ_d Σᵢ (xᵢd − x̄d)(yᵢd − ȳd) / ((n − 1) n) for paired ``[n, D]``."""
    n = x.shape[0]
    centered_x, centered_y = x - jnp.mean(x, axis=0), y - jnp.mean(y, axis=0)
    # two divisions: (n − 1) n as one Python int overflows int32 from n = 46 342
    return jnp.sum(centered_x * centered_y) / (n - 1) / n


def inverse_variance_alpha(
    pathwise_samples: PyTree,
    score_samples: PyTree,
    *,
    max_bias: ArrayLike | None = None,
    confidence: ArrayLike = 2.0,
    paired: bool = False,
) -> jax.Array:
    """α = tr Σ_sf / (tr Σ_pw + tr Σ_sf): the weight of the least-variance mixture.

    Σ_pw and Σ_sf are the sample covariances of the two estimators' means (Σ̂/n with the
    unbiased Σ̂ of the n samples of each). For independent estimates, the variance of
    α ḡ_pw + (1 − α) ḡ_sf, α² tr Σ_pw + (1 − α)² tr Σ_sf, is smallest at this α: the
    inverse-variance weighting of Parmas et al. (2018, PIPPS) and the α of Suh et al.
    (2022, §4). When both traces are 0, α = ½.

    Estimates computed from the *same* trajectories are correlated, and the weight
    above can then give a mixture noisier than either estimate. With ``paired=True``
    (sample i of both estimators from one trajectory, so n = m) the cross-covariance C
    of the means is included: α = (tr Σ_sf − tr C) / tr(Σ_pw + Σ_sf − 2C), the
    minimizer over [0, 1] (clipped) of the mixture's variance
    α² tr Σ_pw + (1 − α)² tr Σ_sf + 2α(1 − α) tr C; ½ when the two never differ.

    With `max_bias` = γ, α is shrunk as in Suh et al.'s bias-constrained α-order
    estimator: the score function is unbiased, so the mixture's bias is estimated as
    α B with B = ‖ḡ_pw − ḡ_sf‖, and the error bound ε + α B must not exceed γ, where
    ε = `confidence` · sqrt(tr Σ_sf) is the half-width of the zeroth-order mean's
    confidence region (a normal approximation where Suh et al. use Bernstein's
    inequality). Thus α stays α* while ε + α* B ≤ γ, becomes (γ − ε)/B when the means
    differ by more than that allows, and 0 when the noise alone exceeds γ (ε > γ).

    Args:
      pathwise_samples: per-sample pathwise gradients, a pytree with leaves ``[n, ...]``.
      score_samples: per-sample score-function gradients, a pytree of the same
        structure and per-sample shapes, leaves ``[m, ...]`` (m may differ from n
        unless `paired`); n, m ≥ 2.
      max_bias: None (no bias check) or γ ≥ 0 in the units of the gradient's norm.
      confidence: the number of standard errors in ε (≥ 0), used with `max_bias`.
      paired: the samples are paired by index (static bool); include their covariance.

    Returns:
      α, a scalar in [0, 1] in the samples' dtype, under ``stop_gradient``.
    """
    fn = "inverse_variance_alpha"
    paired = _bool(paired, fn, "paired")
    first, second, _ = _alike(
        fn, pathwise_samples, score_samples, "pathwise_samples", "score_samples"
    )
    for a, b in zip(first, second, strict=True):
        if a.shape[1:] != b.shape[1:]:
            raise checks.error(
                fn,
                "score_samples",
                f"must have the per-sample leaf shapes of "
                f"`pathwise_samples`, got {b.shape[1:]} for {a.shape[1:]}",
            )
    dtype = jnp.result_type(*first, *second)
    pw = _flat_samples(
        fn, [jax.lax.stop_gradient(x.astype(dtype)) for x in first], "pathwise_samples"
    )
    sf = _flat_samples(
        fn, [jax.lax.stop_gradient(x.astype(dtype)) for x in second], "score_samples"
    )
    if paired and pw.shape[0] != sf.shape[0]:
        raise checks.error(
            fn,
            "score_samples",
            f"must have the sample count of `pathwise_samples` "
            f"({pw.shape[0]}) when `paired`, got {sf.shape[0]}",
        )
    trace_pw = _trace_of_mean_covariance(pw, pw)
    trace_sf = _trace_of_mean_covariance(sf, sf)
    cross = _trace_of_mean_covariance(pw, sf) if paired else jnp.zeros((), dtype)
    numerator, denominator = trace_sf - cross, trace_pw + trace_sf - 2 * cross
    positive = denominator > 0
    alpha = jnp.where(positive, numerator / jnp.where(positive, denominator, 1), 0.5)
    alpha = jnp.clip(alpha, 0, 1).astype(dtype)
    if max_bias is None:
        return alpha
    max_bias = checks.scalar_above(max_bias, 0.0, fn, "max_bias", dtype, inclusive=True)
    confidence = checks.scalar_above(confidence, 0.0, fn, "confidence", dtype, inclusive=True)
    epsilon = confidence * jnp.sqrt(trace_sf)
    gap = jnp.sqrt(jnp.sum(jnp.square(jnp.mean(pw, axis=0) - jnp.mean(sf, axis=0))))
    room = max_bias - epsilon
    within = alpha * gap <= room
    at_constraint = room / jnp.where(gap > 0, gap, 1)
    shrunk = jnp.where(within, alpha, jnp.clip(at_constraint, 0, 1))
    return jnp.where(room < 0, jnp.zeros((), dtype), shrunk).astype(dtype)
