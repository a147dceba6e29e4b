"""pgjax.variance.sequences: its figures from the exact moments, its registry's calls of
pgjax's group functions, and its errors (the study itself runs in tests/cli)."""

import jax.numpy as jnp
import numpy as np
import pytest

from pgjax import exact
from pgjax.variance import sequences


def test_figures_are_the_moments_arithmetic():
    gradient = np.array([3.0, 4.0])
    moments = exact.GroupGradientMoments(
        mean=jnp.array([1.5, 2.0]), second_moment=jnp.array(6.25 + 0.5), covariance_trace=0.5
    )
    figures = sequences._figures(moments, gradient, 5.0, g=4, budget=16)
    # E ĝ = ∇J / 2: parallel, half as long; 16 completions are 4 groups: tr Cov / 4
    assert figures["cosine"] == pytest.approx(1.0)
    assert figures["norm_ratio"] == pytest.approx(0.5)
    assert figures["relative_bias"] == pytest.approx(0.5)
    assert figures["mse"] == pytest.approx(6.25 + 0.5 / 4)
    assert figures["snr"] == pytest.approx(2.5 / np.sqrt(0.5 / 4))


def test_every_estimator_is_its_rows_choices():
    """The registry's losses are pgjax's functions with the module table's options: on one
    group, their values against a plain numpy transcription of each row."""
    log_probs = np.array([[-0.5, -1.0, -2.0], [-0.2, -0.3, 0.0], [-1.5, 0.0, 0.0]])
    mask = np.array([[True, True, True], [True, True, False], [True, False, False]])
    rewards = np.array([1.0, 0.0, 0.5])
    lengths = mask.sum(1)
    group = len(rewards)
    for name, row in sequences.ESTIMATORS.items():
        b = {
            "mean": rewards.mean(),
            "leave_one_out": (rewards.sum() - rewards) / (group - 1),
            "none": 0.0,
        }[row.baseline]
        advantages = rewards - b
        if row.scale == "group_std":
            advantages = advantages / (rewards.std(ddof=1 if row.std == "sample" else 0) + 1e-6)
        sums = (log_probs * mask).sum(1) * advantages
        expected = -{
            "sequence_mean": np.mean(sums / lengths),
            "constant": sums.sum() / (group * 3),
            "token_mean": sums.sum() / lengths.sum(),
            "sequence_sum": np.mean(sums),
        }[row.aggregation]
        if row.ratio is not None:  # on-policy the clipped objective's value is r·A = A
            expected = {
                "token": -np.sum(mask * advantages[:, None]) / lengths.sum(),
                "sequence": -np.mean(advantages),
            }[row.ratio]
        loss = sequences.group_loss(name, 3)(jnp.asarray(log_probs), jnp.asarray(rewards), mask)
        np.testing.assert_allclose(loss, expected, rtol=1e-5, atol=1e-6, err_msg=name)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: sequences.check_estimators(["grpo", "rlo"]), "unknown estimator 'rlo' (did you"),
        (lambda: sequences.check_estimators([]), "no estimator chosen"),
        (lambda: sequences.check_estimators(["grpo", "grpo"]), "named twice"),
        (lambda: sequences.check_group_sizes([1, 2], 64), "at least 2"),
        (
            lambda: sequences.check_group_sizes([2, 3], 64),
            "multiple of every group size, not of [3]",
        ),
    ],
)
def test_bad_choices_are_one_line(call, message):
    with pytest.raises(ValueError, match=None) as info:
        call()
    assert message in str(info.value) and "\n" not in str(info.value)
