"""The group estimators of sequence training compared exactly on a sequence world.

On a :class:`pgjax.exact.SequenceWorld` every estimator's mean E[ĝ] and covariance trace
tr Cov[ĝ] for a group of G completions are exact (:func:`pgjax.exact.group_gradient_moments`),
so nothing here is sampled: bias and variance are numbers, not estimates. Each estimator
is ĝ = −∇θ of its pgjax loss on one group (a prompt p ~ ρ, G completions from π_θ(· | p)),
on-policy:

===================  ===========  ==========  ==============  =====================================
name                 baseline     scale       aggregation     source
===================  ===========  ==========  ==============  =====================================
``grpo``             mean         group std   sequence_mean   Shao et al. 2024 (GRPO)
``grpo_sample_std``  mean         group std   sequence_mean   GRPO with the sample std (ddof 1),
                                  (sample)                    as torch's ``.std()`` gives (TRL)
``drgrpo``           mean         none        constant (G·L)  Liu et al. 2025 (Dr. GRPO)
``dapo``             mean         group std   token_mean      Yu et al. 2025 (DAPO; clip-higher
                                                              0.2/0.28, ratio 1 on-policy)
``gspo``             mean         group std   sequence_mean   Zheng et al. 2025 (GSPO: the clipped
                                                              sequence ratio, 1 on-policy)
``rloo``             leave-one-   none        sequence_sum    Kool et al. 2019; Ahmadian et al.
                     out                                      2024 (RLOO): unbiased
``mean_baseline``    mean         none        sequence_sum    the group mean including oneself:
                                                              exactly (1 − 1/G)∇J
``no_baseline``      none         none        sequence_sum    REINFORCE on whole sequences: ∇J
===================  ===========  ==========  ==============  =====================================

A batch here is one group, so a batch-std scale is the group std (TRL's
``scale_rewards="batch"`` differs only when a batch holds several prompts' groups, which
couples them and has no per-group formula); it is not listed.

For each estimator and G (default 2, 4, 8, 16) :func:`compare` reports the bias as the
cosine and the norm ratio of E[ĝ] to ∇J and ‖E ĝ − ∇J‖/‖∇J‖; the covariance trace of
one group's estimate; and, for a budget of N completions (N/G groups averaged), the
MSE ‖E ĝ − ∇J‖² + tr Cov · G/N and the SNR ‖E ĝ‖ / √(tr Cov · G/N). A scaled estimator
(GRPO's std) is not wrong for its norm ratio alone — a learning rate absorbs a constant
— but its direction is what the cosine measures, and the MSE is against ∇J itself.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import pgjax
from pgjax import exact

GROUP_SIZES = (2, 4, 8, 16)
BUDGET = 64  # completions per estimate for the MSE and SNR: a multiple of every G
DAPO_CLIP = (0.2, 0.28)  # ε_low, ε_high (Yu et al. 2025)


class GroupEstimator(NamedTuple):
    """One group estimator's choices (see the module table)."""

    baseline: str
    scale: str
    std: str
    aggregation: str
    ratio: str | None  # None: the policy-gradient loss; else clipped_sequence_loss's ratio
    description: str


ESTIMATORS = {
    "grpo": GroupEstimator(
        "mean", "group_std", "population", "sequence_mean", None, "GRPO (Shao et al. 2024)"
    ),
    "grpo_sample_std": GroupEstimator(
        "mean", "group_std", "sample", "sequence_mean", None, "GRPO, sample std (ddof 1)"
    ),
    "drgrpo": GroupEstimator(
        "mean", "none", "population", "constant", None, "Dr. GRPO (Liu et al. 2025)"
    ),
    "dapo": GroupEstimator(
        "mean", "group_std", "population", "token_mean", "token", "DAPO (Yu et al. 2025)"
    ),
    "gspo": GroupEstimator(
        "mean", "group_std", "population", "sequence_mean", "sequence", "GSPO (Zheng et al. 2025)"
    ),
    "rloo": GroupEstimator(
        "leave_one_out", "none", "population", "sequence_sum", None, "RLOO (Kool et al. 2019)"
    ),
    "mean_baseline": GroupEstimator(
        "mean", "none", "population", "sequence_sum", None, "group mean including oneself"
    ),
    "no_baseline": GroupEstimator(
        "none", "none", "population", "sequence_sum", None, "REINFORCE, no baseline"
    ),
}
DEFAULT = tuple(ESTIMATORS)


def names() -> list[str]:
    """Every estimator's name, in the module table's order."""
    return list(ESTIMATORS)


def check_estimators(chosen: Iterable[str] | None) -> list[str]:
    """The chosen names (all by default), each known; a ValueError naming the unknown
    one with the close matches and the full list otherwise."""
    chosen = list(DEFAULT if chosen is None else chosen)
    if not chosen:
        raise ValueError("no estimator chosen; choose from " + ", ".join(ESTIMATORS))
    for name in chosen:
        if name not in ESTIMATORS:
            close = difflib.get_close_matches(name, ESTIMATORS, n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ValueError(
                f"unknown estimator {name!r}{hint}; choose from " + ", ".join(ESTIMATORS)
            )
    if len(set(chosen)) != len(chosen):
        raise ValueError(f"an estimator is named twice in {chosen}")
    return chosen


def check_group_sizes(group_sizes: Sequence[int], budget: int) -> None:
    """Every G ≥ 2 (a group baseline needs two), and the budget a multiple of each."""
    small = [g for g in group_sizes if g < 2]
    if small:
        raise ValueError(
            f"group sizes must be at least 2 (a group baseline needs two), got {small}"
        )
    uneven = [g for g in group_sizes if budget % g]
    if uneven:
        raise ValueError(
            f"the budget of {budget} completions must be a multiple of every group size, "
            f"not of {uneven}"
        )


def group_loss(name: str, max_length: int) -> Callable[[jax.Array, jax.Array, jax.Array], Any]:
    """``loss(log_probs [G, L], rewards [G], mask [G, L])`` of estimator `name`, the
    pgjax functions called as its row of the module table says (on-policy: a clipped
    loss's old log-probs are the log-probs under stop_gradient)."""
    estimator = ESTIMATORS[check_estimators([name])[0]]
    constant = max_length if estimator.aggregation == "constant" else None

    def loss(log_probs: jax.Array, rewards: jax.Array, mask: jax.Array) -> jax.Array:
        advantages = pgjax.group_advantages(
            rewards, baseline=estimator.baseline, scale=estimator.scale, std=estimator.std
        )
        if estimator.ratio is None:
            return pgjax.sequence_policy_gradient_loss(
                log_probs,
                advantages,
                mask=mask,
                aggregation=estimator.aggregation,
                max_length=constant,
            )
        low, high = DAPO_CLIP
        return pgjax.clipped_sequence_loss(
            log_probs,
            jax.lax.stop_gradient(log_probs),
            advantages,
            mask=mask,
            aggregation=estimator.aggregation,
            epsilon_low=low,
            epsilon_high=high,
            ratio=estimator.ratio,
            max_length=constant,
        )

    return loss


def compare(
    world: exact.SequenceWorld,
    theta: jax.typing.ArrayLike,
    *,
    estimators: Sequence[str] | None = None,
    group_sizes: Sequence[int] = GROUP_SIZES,
    budget: int = BUDGET,
    on_progress: Callable[[str, int], None] | None = None,
) -> dict:
    """Exact bias, variance and MSE of each estimator at each group size, in float64.

    Args:
      world: the sequence world (its reward table concrete).
      theta: ``[P, N, V]`` the policy's logits.
      estimators: names (default: all of :data:`ESTIMATORS`).
      group_sizes: the G to compare, each ≥ 2.
      budget: completions per estimate for ``mse`` and ``snr``, a multiple of every G.
      on_progress: called as ``on_progress(name, G)`` after each.

    Returns:
      ``{"objective": J, "gradient": ∇J [P·N·V], "group_sizes", "budget", "estimators":
      {name: {"description", "by_group_size": {G: {"cosine", "norm_ratio",
      "relative_bias", "covariance_trace", "mse", "snr", "mean"}}}}}``, floats and lists.

    Raises:
      ValueError: an unknown estimator, a G below 2, a budget no multiple of some G.
    """
    chosen = check_estimators(estimators)
    group_sizes = [int(g) for g in group_sizes]
    check_group_sizes(group_sizes, budget)
    with jax.enable_x64(True):
        world = exact.SequenceWorld(
            jnp.asarray(np.asarray(world.rewards, np.float64)),
            jnp.asarray(np.asarray(world.prompt_probs, np.float64)),
            world.vocab_size,
            world.max_length,
            world.end_token,
        )
        theta = jnp.asarray(np.asarray(theta, np.float64))
        gradient = np.asarray(exact.sequence_gradient(world, theta)).reshape(-1)
        objective = float(exact.sequence_objective(world, theta))
        norm = float(np.linalg.norm(gradient))
        rows: dict[str, dict] = {}
        for name in chosen:
            by_size = {}
            loss = group_loss(name, world.max_length)
            for g in group_sizes:
                moments = exact.group_gradient_moments(world, theta, loss, group_size=g)
                by_size[g] = _figures(moments, gradient, norm, g, budget)
                if on_progress is not None:
                    on_progress(name, g)
            rows[name] = {"description": ESTIMATORS[name].description, "by_group_size": by_size}
    return {
        "objective": objective,
        "gradient": gradient.tolist(),
        "group_sizes": group_sizes,
        "budget": budget,
        "estimators": rows,
    }


def _figures(
    moments: exact.GroupGradientMoments, gradient: np.ndarray, norm: float, g: int, budget: int
) -> dict:
    mean = np.asarray(moments.mean).reshape(-1)
    mean_norm = float(np.linalg.norm(mean))
    # rounding can leave a tiny negative trace where the estimator is (nearly) constant
    trace = max(float(moments.covariance_trace), 0.0)
    averaged = trace * g / budget  # tr Cov of the mean of budget/G groups
    bias = float(np.sum((mean - gradient) ** 2))
    return {
        "cosine": float(mean @ gradient) / max(mean_norm * norm, 1e-300),
        "norm_ratio": mean_norm / norm,
        "relative_bias": bias**0.5 / norm,
        "covariance_trace": trace,
        "mse": bias + averaged,
        "snr": mean_norm / averaged**0.5 if averaged > 0 else float("inf"),
        "mean": mean.tolist(),
    }
