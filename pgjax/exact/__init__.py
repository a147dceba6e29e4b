"""Exact ground truth for sampled estimators, one topic per module.

- :mod:`pgjax.exact.tabular`: values, visitations, objectives and policy gradients of
  tabular MDPs (:class:`TabularMDP`), by linear solves.
- :mod:`pgjax.exact.lqg`: costs, returns and policy gradients of linear-quadratic-
  Gaussian control (:class:`LinearQuadraticGaussian`) under the linear Gaussian policy
  u = Kx + σ⊙ε, finite and infinite horizon (Fazel et al. 2018's closed form), and the
  exact mean and covariance of one-step pathwise and score-function estimates.
- :mod:`pgjax.exact.traces`: the expected V-trace and Retrace targets of a tabular MDP
  under a behaviour policy, for any critic and any trace length (a time-limit cut
  bootstrapped or taken for a termination), their fixed points, and V-trace's expected
  policy-gradient advantages and gradient.
- :mod:`pgjax.exact.sequences`: a sequence world (prompts, token completions of bounded
  length, a verifiable reward each) with a softmax policy per prompt and prefix: every
  completion enumerated, J and ∇J, and the exact mean and variance of group estimators
  (GRPO, Dr. GRPO, RLOO, DAPO, …) for a group size G.

Everything needs jax alone and is jit-, vmap- and grad-safe; the public functions are
re-exported here flat (``pgjax.exact.state_values``, ``pgjax.exact.theorem_gradient``,
``pgjax.exact.lqg_gradient``, …).
"""

# `__all__` names what the star imports bring (tests/test_types.py checks it)
# ruff: noqa: F405

from pgjax.exact import lqg, sequences, tabular, traces  # noqa: F401 (the submodules, as attributes)
from pgjax.exact.lqg import *  # noqa: F403
from pgjax.exact.sequences import *  # noqa: F403
from pgjax.exact.tabular import *  # noqa: F403
from pgjax.exact.traces import *  # noqa: F403

# Written out for type checkers, which read only a literal `__all__`; tests/test_types.py
# checks that it is the sorted union of the modules' `__all__`.
__all__ = [  # noqa: RUF022 (the order of sorted(), as before)
    "Completions",
    "EstimatorMoments",
    "GroupGradientMoments",
    "LQGGradient",
    "LinearQuadraticGaussian",
    "MAX_GROUP_CONFIGURATIONS",
    "OBJECTIVES",
    "ONE_STEP_ESTIMATORS",
    "SequenceGroups",
    "SequenceWorld",
    "TabularMDP",
    "action_values",
    "advantages",
    "autodiff_gradient",
    "average_reward",
    "average_value",
    "differential_action_values",
    "discounted_visitation",
    "easy_hard_sequence_world",
    "group_expected_gradient",
    "group_gradient_estimates",
    "group_gradient_moments",
    "lqg_cost",
    "lqg_gradient",
    "lqg_is_stable",
    "lqg_one_step_moments",
    "lqg_return",
    "lqg_state_covariance",
    "lqg_value_matrix",
    "objective",
    "observation_action_features",
    "random_sequence_world",
    "retrace_expected_targets",
    "sample_groups",
    "sequence_completions",
    "sequence_gradient",
    "sequence_log_probs",
    "sequence_objective",
    "sequence_world",
    "softmax_policy",
    "start_value",
    "state_values",
    "stationary_distribution",
    "theorem_gradient",
    "vtrace_expected_gradient",
    "vtrace_expected_pg_advantages",
    "vtrace_expected_targets",
    "vtrace_fixed_point",
    "vtrace_policy",
]
