"""groups.py against plain numpy loops (float64), one group or one sequence at a time."""

import numpy as np

import pgjax


def test_smoke_grpo_advantages_and_losses():
    rewards = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 5.0, 5.0, 5.0]], np.float32)
    advantages = pgjax.group_advantages(rewards, baseline="mean", scale="group_std", epsilon=0.0)
    expected = (rewards[0] - rewards[0].mean()) / rewards[0].std()
    np.testing.assert_allclose(advantages[0], expected, rtol=1e-6)
    np.testing.assert_array_equal(advantages[1], 0.0)
    log_probs = np.log(np.full((2, 3), 0.5, np.float32))
    loss = pgjax.sequence_policy_gradient_loss(
        log_probs, np.array([1.0, -2.0], np.float32), mask=None, aggregation="token_mean"
    )
    np.testing.assert_allclose(loss, -np.log(0.5) * (1.0 - 2.0) / 2, rtol=1e-6)
