"""The estimator layer: pure functions of arrays, built on jax (and numpy) only.

Every function is jit-, vmap- and grad-safe and takes time-major ``[T, *batch]`` arrays;
see :mod:`pgjax.estimators.returns` for the conventions. One topic per module:

- ``returns``: reward-to-go, R(τ), γᵗ weights, TD errors, n-step and λ-returns;
- ``advantages``: GAE, n-step advantages, baselines, normalisation;
- ``distributions``: categorical and diagonal-Gaussian log-probs and entropies;
- ``scores``: closed-form and autodiff score functions, the score-function estimator;
- ``groups``: group advantages (GRPO, RLOO, Dr. GRPO), sequence losses (GRPO, DAPO,
  GSPO) and KL penalties, token-last ``[*batch, L]``;
- ``losses``: surrogate losses (policy gradient, PPO, value, entropy) and diagnostics;
- ``offpolicy``: importance ratios and the off-policy policy gradient;
- ``traces``: off-policy multi-step corrections (V-trace, Retrace, Tree-backup, Q^π(λ),
  importance-corrected TD(λ));
- ``critics``: linear critics, compatible features, natural gradient, TRPO step;
- ``derivative_free``: evolution strategies, the cross-entropy method, finite differences;
- ``pathwise``: reparameterized rollouts, pathwise and rollout score-function gradients,
  the deterministic policy gradient and its compatible critic, α-mixtures of the two.

A bad argument is one :class:`InputError` (a ValueError and a TypeError), raised at
trace time, whose one-line message names the function and the argument:
``pgjax.gae: `values` must have the shape of `rewards` [T, *batch] = (128, 4), got (128,)``.
Importing this layer changes no environment variable and no JAX setting.
"""

# `__all__` names what the star imports bring (tests/test_types.py checks it)
# ruff: noqa: F405

from pgjax.estimators import (  # noqa: F401 (the submodules, as attributes)
    advantages,
    critics,
    derivative_free,
    distributions,
    groups,
    losses,
    offpolicy,
    pathwise,
    returns,
    scores,
    traces,
)
from pgjax.estimators.advantages import *  # noqa: F403
from pgjax.estimators.checks import InputError as InputError
from pgjax.estimators.critics import *  # noqa: F403
from pgjax.estimators.derivative_free import *  # noqa: F403
from pgjax.estimators.distributions import *  # noqa: F403
from pgjax.estimators.groups import *  # noqa: F403
from pgjax.estimators.losses import *  # noqa: F403
from pgjax.estimators.offpolicy import *  # noqa: F403
from pgjax.estimators.pathwise import *  # noqa: F403
from pgjax.estimators.returns import *  # noqa: F403
from pgjax.estimators.scores import *  # noqa: F403
from pgjax.estimators.traces import *  # noqa: F403

# Written out, not computed from the modules' lists: type checkers read only a literal
# `__all__` (mypy sees no export of a computed one). tests/test_types.py checks that it
# is the sorted union of the modules' `__all__`.
__all__ = [  # noqa: RUF022 (the order of sorted(), which tests/test_types.py checks)
    "CEMState",
    "CGResult",
    "ESPopulation",
    "GROUP_BASELINES",
    "GROUP_SCALES",
    "GaussianLinearScore",
    "InputError",
    "KL_ESTIMATORS",
    "Rollout",
    "SEQUENCE_AGGREGATIONS",
    "ScoreFunctionEstimate",
    "TRPOInfo",
    "TruncatedRatios",
    "VTraceAdvantages",
    "aggregate_tokens",
    "alpha_mixture",
    "approx_kl",
    "categorical_entropy",
    "categorical_kl",
    "categorical_log_prob",
    "cem_population",
    "cem_refit",
    "cem_update",
    "centered_ranks",
    "clip_fraction",
    "clipped_sequence_loss",
    "compatible_deterministic_features",
    "compatible_deterministic_gradient",
    "compatible_features",
    "conjugate_gradient",
    "deterministic_policy_gradient_loss",
    "deterministic_policy_jacobians",
    "discount_weights",
    "discounted_returns",
    "entropy_bonus_loss",
    "episode_returns",
    "es_evaluation_keys",
    "es_gradient",
    "es_gradient_from_fitness",
    "es_population",
    "finite_difference_gradient",
    "fisher_matrix",
    "fisher_vector_product",
    "fit_compatible_critic",
    "gae",
    "gaussian_entropy",
    "gaussian_linear_score",
    "gaussian_log_prob",
    "group_advantages",
    "hessian_vector_product",
    "importance_corrected_td_errors",
    "importance_ratios",
    "inverse_variance_alpha",
    "kl_estimate",
    "lambda_returns",
    "leave_one_out_mean_baseline",
    "leave_one_out_optimal_baseline",
    "leave_one_out_reward_to_go_optimal_baseline",
    "linear_critic_update",
    "linear_mc_update",
    "linear_n_step_update",
    "linear_td0_update",
    "masked_mean",
    "mean_baseline",
    "n_step_advantages",
    "n_step_returns",
    "natural_gradient",
    "normalize_advantages",
    "off_policy_pg_loss",
    "optimal_baseline",
    "pathwise_gradient",
    "pathwise_objective",
    "per_decision_ratios",
    "per_decision_returns",
    "per_sample_scores",
    "per_step_policy_gradient_loss",
    "per_step_ppo_clip_loss",
    "policy_gradient_loss",
    "ppo_clip_loss",
    "q_lambda",
    "reparameterized_rollout",
    "retrace",
    "retrace_continuous",
    "reward_to_go_optimal_baseline",
    "rollout_score_function_gradient",
    "score_function_gradient",
    "score_function_objective",
    "self_normalized_weights",
    "sequence_policy_gradient_loss",
    "softmax_linear_score",
    "spsa_gradient",
    "td_errors",
    "trajectory_ratios",
    "tree_backup",
    "trpo_step",
    "truncated_ratios",
    "value_loss",
    "vtrace",
    "vtrace_advantages",
    "weighted_importance_sampling",
]
