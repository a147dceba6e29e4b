"""pgjax: pure-function policy-gradient estimators in JAX.

The public API is flat: ``pgjax.gae``, ``pgjax.ppo_clip_loss``, … re-export
``pgjax.estimators`` (jax + numpy only); ``pgjax.exact`` holds exact tabular values and
gradients; ``pgjax.envs`` the small worlds of the policy-gradient literature (Sutton &
Barto's short corridor, Silver's aliased gridworld, …) as gymnax environments,
``pgjax.algos`` the training loops and ``pgjax.variance`` the estimator comparison (these
three imported on first use, since they pull in gymnax and flax). Layers import
downward only: estimators and exact ← envs ← algorithms ← variance ← CLI, benchmarks,
notebooks.

``import pgjax`` and ``from pgjax import *`` (and ``pgjax.estimators``, ``pgjax.exact``)
import none of the training stack and start no JAX backend: the star import takes the
estimators, ``exact`` and the two ``use_…`` functions, not the subpackages reached by
attribute. No pgjax module changes an environment variable or a JAX setting as it is
imported, in any order. ``pgjax.use_cpu_cores()``, called first, gives a script one
XLA:CPU device per core, so that many seeds train on every core (``pgjax train`` does
it by default).
"""

# `__all__` names what the star imports bring (tests/test_types.py checks it)
# ruff: noqa: F405

import importlib
import types

from pgjax import exact
from pgjax._xla import use_compile_cache, use_cpu_cores
from pgjax.estimators import *  # noqa: F403

# the one place the version is written: pyproject.toml reads it (tool.setuptools.dynamic)
# and saved runs record it (pgjax.runs.store)
__version__ = "0.3.0.dev0"

# imported on first attribute access, never by ``from pgjax import *``: they need the
# training extras (pip install "pgjax[train]")
_LAZY_SUBPACKAGES = ("envs", "algos", "runs", "variance")

# pgjax.estimators' names, then these three, written out for type checkers (which read
# only a literal `__all__`); tests/test_types.py checks it against pgjax.estimators'.
__all__ = [  # noqa: RUF022 (the order of sorted(), as before)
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
    "exact",
    "use_compile_cache",
    "use_cpu_cores",
]


def __getattr__(name: str) -> types.ModuleType:
    if name in _LAZY_SUBPACKAGES:
        return importlib.import_module(f"pgjax.{name}")
    raise AttributeError(f"module 'pgjax' has no attribute {name!r}")
