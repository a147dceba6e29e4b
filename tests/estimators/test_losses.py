"""losses.py and distributions.py against numpy definitions, rlax, per-sample scores and
hand-computed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rlax

from pgjax import InputError
from pgjax.estimators import distributions, losses, scores
from tests.conftest import tolerance
from tests.estimators import assert_input_error

SHAPE = (5, 2, 3)  # [T, *batch] with two batch axes
NUM_ACTIONS, DIM = 4, 3

categorical_log_prob = jax.jit(distributions.categorical_log_prob)
categorical_entropy = jax.jit(distributions.categorical_entropy)
gaussian_log_prob = jax.jit(distributions.gaussian_log_prob)
gaussian_entropy = jax.jit(distributions.gaussian_entropy)
policy_gradient_loss = jax.jit(losses.policy_gradient_loss)
ppo_clip_loss = jax.jit(losses.ppo_clip_loss)
value_loss = jax.jit(losses.value_loss)
approx_kl = jax.jit(losses.approx_kl)
clip_fraction = jax.jit(losses.clip_fraction)


def normal(seed, shape, dtype=np.float32, scale=1.0):
    return (scale * np.random.default_rng(seed).normal(size=shape)).astype(dtype)


def random_mask(seed, shape=SHAPE):
    mask = np.random.default_rng(seed).random(shape) < 0.7
    mask.flat[0] = True
    return mask


# --- float64 numpy references -----------------------------------------------------------


def np_log_softmax(logits):
    logits = np.asarray(logits, np.float64)
    shifted = logits - logits.max(axis=-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(axis=-1, keepdims=True))


def np_gaussian_log_prob(mean, log_std, actions):
    mean, log_std, actions = (np.asarray(x, np.float64) for x in (mean, log_std, actions))
    z = (actions - mean) / np.exp(log_std)
    return np.sum(-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)


def np_masked_mean(x, mask):
    mask = np.asarray(mask, bool)
    return x[mask].sum() / mask.sum() if mask.any() else 0.0


def np_ppo_objective(log_probs, old_log_probs, advantages, epsilon, dual_clip=None, beta=None):
    """Per-step loss −min(rA, clip(r)A), dual clip and β·((r − 1) − log r), one entry at a time."""
    out = np.zeros(np.shape(log_probs))
    for i in np.ndindex(*np.shape(log_probs)):
        log_ratio = float(log_probs[i]) - float(old_log_probs[i])
        r, a = np.exp(log_ratio), float(advantages[i])
        objective = min(r * a, min(max(r, 1 - epsilon), 1 + epsilon) * a)
        if dual_clip is not None and a < 0:
            objective = max(objective, dual_clip * a)
        loss = -objective
        if beta is not None:
            loss += beta * ((r - 1) - log_ratio)
        out[i] = loss
    return out


# --- log-probabilities and entropies -------------------------------------------------------


def test_categorical_log_prob_and_entropy(float_dtype):
    logits = normal(0, SHAPE + (NUM_ACTIONS,), float_dtype, scale=2.0)
    actions = np.random.default_rng(1).integers(0, NUM_ACTIONS, SHAPE)
    reference = np_log_softmax(logits)
    got = categorical_log_prob(logits, actions)
    assert got.shape == SHAPE and got.dtype == float_dtype
    expected = np.take_along_axis(reference, actions[..., None], axis=-1)[..., 0]
    np.testing.assert_allclose(got, expected, **tolerance(float_dtype))
    np.testing.assert_allclose(
        categorical_entropy(logits),
        -np.sum(np.exp(reference) * reference, axis=-1),
        **tolerance(float_dtype),
    )


def test_gaussian_log_prob_and_entropy(float_dtype):
    mean, actions = normal(2, SHAPE + (2,), float_dtype), normal(3, SHAPE + (2,), float_dtype)
    for log_std in (normal(4, SHAPE + (2,), float_dtype, 0.5), normal(5, (2,), float_dtype, 0.5)):
        got = gaussian_log_prob(mean, log_std, actions)
        assert got.shape == SHAPE and got.dtype == float_dtype
        np.testing.assert_allclose(
            got, np_gaussian_log_prob(mean, log_std, actions), **tolerance(float_dtype)
        )
        entropy = np.sum(np.asarray(log_std, np.float64) + 0.5 * np.log(2 * np.pi * np.e), -1)
        np.testing.assert_allclose(gaussian_entropy(log_std), entropy, **tolerance(float_dtype))


def test_categorical_stays_finite_and_exact_for_huge_logits():
    logits = np.array(
        [[1e4, -1e4, 0.0, 1e4], [-1e4, -1e4, -1e4, 1e4], [1e4, 1e4 - 1.0, -1e4, 3.0]],
        np.float32,
    )
    actions = np.array([1, 3, 1])
    reference = np_log_softmax(logits)
    log_prob = categorical_log_prob(logits, actions)
    np.testing.assert_allclose(log_prob, reference[np.arange(3), actions], rtol=1e-6)
    np.testing.assert_allclose(
        categorical_entropy(logits),
        -np.sum(np.exp(reference) * reference, -1),
        rtol=1e-5,
        atol=1e-6,
    )
    grad_log_prob = jax.grad(lambda x: jnp.sum(categorical_log_prob(x, actions)))(logits)
    np.testing.assert_allclose(
        grad_log_prob, np.eye(NUM_ACTIONS)[actions] - np.exp(reference), atol=1e-6
    )
    grad_entropy = jax.grad(lambda x: jnp.sum(categorical_entropy(x)))(logits)
    assert np.all(np.isfinite(grad_entropy))


def test_gaussian_stays_finite_and_exact_for_tiny_sigma():
    log_std = np.full((3, 2), np.log(1e-6), np.float32)
    mean = np.array([[0.3, -1.0], [2.0, 0.0], [0.0, 5.0]], np.float32)
    offsets = np.array([[1e-6, -3e-6], [0.0, 1.0], [-1.0, 1e-3]])
    actions = (mean + offsets).astype(np.float32)
    np.testing.assert_allclose(
        gaussian_log_prob(mean, log_std, actions),
        np_gaussian_log_prob(mean, log_std, actions),
        rtol=1e-5,
    )
    grads = jax.grad(lambda *x: jnp.sum(gaussian_log_prob(*x)), argnums=(0, 1, 2))(
        mean, log_std, actions
    )
    assert all(np.all(np.isfinite(g)) for g in grads)
    sigma = np.exp(np.asarray(log_std, np.float64))
    z = (np.asarray(actions, np.float64) - mean) / sigma
    np.testing.assert_allclose(grads[0], z / sigma, rtol=1e-5)  # ∂/∂μ
    np.testing.assert_allclose(grads[1], z**2 - 1, rtol=1e-5)  # ∂/∂log σ
    assert np.all(np.isfinite(gaussian_entropy(log_std)))


# --- the policy-gradient pseudo-loss ---------------------------------------------------------


def softmax_linear_problem(seed):
    theta = normal(seed, (DIM,))
    features = normal(seed + 1, SHAPE + (NUM_ACTIONS, DIM))
    actions = np.random.default_rng(seed + 2).integers(0, NUM_ACTIONS, SHAPE)
    weights = normal(seed + 3, SHAPE)
    return theta, features, actions, weights


@jax.jit
def softmax_pg_loss(theta, features, actions, weights, mask):
    return policy_gradient_loss(categorical_log_prob(features @ theta, actions), weights, mask=mask)


def expected_gradient_ascent(per_step_scores, weights, mask):
    """(1/Σm) Σₜ mₜ Ψₜ ∇log π(aₜ|sₜ), from per-step scores [*SHAPE, *param]."""
    mask = np.asarray(mask, np.float64)
    terms = per_step_scores * (weights * mask).reshape(SHAPE + (1,) * (per_step_scores.ndim - 3))
    return terms.sum(axis=(0, 1, 2)) / max(mask.sum(), 1.0)


@pytest.mark.parametrize("masked", [False, True], ids=["no_mask", "mask"])
def test_policy_gradient_loss_gradient_is_the_estimator(masked):
    theta, features, actions, weights = softmax_linear_problem(10)
    mask = random_mask(11) if masked else np.ones(SHAPE, bool)
    grad_theta, grad_weights = jax.grad(softmax_pg_loss, argnums=(0, 3))(
        theta, features, actions, weights, mask if masked else None
    )
    per_step_scores = np.asarray(scores.softmax_linear_score(theta, features, actions), np.float64)
    expected = expected_gradient_ascent(per_step_scores, weights, mask)
    np.testing.assert_allclose(-grad_theta, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(grad_weights, np.zeros(SHAPE))


def test_gaussian_policy_gradient_loss_gradient_is_the_estimator():
    theta, log_std = normal(20, (DIM, 2)), normal(21, (2,), scale=0.3)
    features, actions = normal(22, SHAPE + (DIM,)), normal(23, SHAPE + (2,))
    weights, mask = normal(24, SHAPE), random_mask(25)

    def loss(theta, log_std):
        log_probs = gaussian_log_prob(features @ theta, log_std, actions)
        return policy_gradient_loss(log_probs, weights, mask=mask)

    grad_theta, grad_log_std = jax.grad(loss, argnums=(0, 1))(theta, log_std)
    score = scores.gaussian_linear_score(theta, log_std, features, actions)
    for grad, per_step in ((grad_theta, score.theta), (grad_log_std, score.log_std)):
        expected = expected_gradient_ascent(np.asarray(per_step, np.float64), weights, mask)
        np.testing.assert_allclose(-grad, expected, rtol=1e-4, atol=1e-5)


def test_policy_gradient_loss_is_weighted_cross_entropy():
    logits = normal(30, SHAPE + (NUM_ACTIONS,))
    actions = np.random.default_rng(31).integers(0, NUM_ACTIONS, SHAPE)
    weights = normal(32, SHAPE)

    def pseudo_loss(logits):
        return policy_gradient_loss(categorical_log_prob(logits, actions), weights)

    def weighted_cross_entropy(logits):
        one_hot = jax.nn.one_hot(actions, NUM_ACTIONS)
        cross_entropy = jax.scipy.special.logsumexp(logits, -1) - jnp.sum(one_hot * logits, -1)
        return jnp.mean(weights * cross_entropy)

    np.testing.assert_allclose(pseudo_loss(logits), weighted_cross_entropy(logits), rtol=1e-5)
    np.testing.assert_allclose(
        jax.grad(pseudo_loss)(logits), jax.grad(weighted_cross_entropy)(logits), atol=1e-6
    )


def test_gaussian_policy_gradient_loss_is_weighted_squared_error():
    mean, actions, weights = normal(40, SHAPE + (2,)), normal(41, SHAPE + (2,)), normal(42, SHAPE)
    log_std = np.log(np.array([0.5, 2.0], np.float32))

    def pseudo_loss(mean):
        return policy_gradient_loss(gaussian_log_prob(mean, log_std, actions), weights)

    def weighted_squared_error(mean):
        squared = jnp.sum((actions - mean) ** 2 / (2 * np.exp(2 * log_std)), axis=-1)
        return jnp.mean(weights * squared)

    np.testing.assert_allclose(
        jax.grad(pseudo_loss)(mean), jax.grad(weighted_squared_error)(mean), rtol=1e-5, atol=1e-6
    )


def test_per_step_policy_gradient_loss_and_its_reduction():
    log_probs, weights, mask = normal(50, SHAPE), normal(51, SHAPE), random_mask(52)
    per_step = losses.per_step_policy_gradient_loss(log_probs, weights)
    np.testing.assert_allclose(per_step, -log_probs * weights, rtol=1e-6)
    np.testing.assert_allclose(
        losses.masked_mean(per_step, mask=mask),
        policy_gradient_loss(log_probs, weights, mask=mask),
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        policy_gradient_loss(log_probs, weights, mask=mask),
        np_masked_mean(-np.float64(log_probs) * weights, mask),
        rtol=1e-5,
    )


def test_policy_gradient_loss_is_rlax_policy_gradient_loss():
    """The name rlax also uses means rlax's quantity: rlax takes (logits, actions), pgjax
    their log-probabilities; with rlax's weights all 1, value and gradient agree."""
    logits = normal(55, (16, NUM_ACTIONS), scale=2.0)
    actions = np.random.default_rng(56).integers(0, NUM_ACTIONS, 16)
    advantages = normal(57, (16,))

    def ours(logits):
        return policy_gradient_loss(categorical_log_prob(logits, actions), advantages)

    def theirs(logits):
        return rlax.policy_gradient_loss(logits, actions, advantages, jnp.ones(16))

    np.testing.assert_allclose(ours(logits), theirs(logits), rtol=1e-6)
    np.testing.assert_allclose(jax.grad(ours)(logits), jax.grad(theirs)(logits), atol=1e-7)


# --- PPO -------------------------------------------------------------------------------------


def ppo_inputs(seed, shape=SHAPE):
    old_log_probs = normal(seed, shape) - 1.0
    log_probs = old_log_probs + normal(seed + 1, shape, scale=0.3)  # ratios ~ e^{±0.3}
    return log_probs, old_log_probs, normal(seed + 2, shape)


@pytest.mark.parametrize(
    "dual_clip, kl_coef",
    [(None, None), (3.0, None), (None, 0.5), (2.0, 0.1)],
    ids=["clip", "dual_clip", "kl_penalty", "dual_clip_and_kl"],
)
def test_ppo_clip_loss_matches_numpy(dual_clip, kl_coef):
    log_probs, old_log_probs, advantages = ppo_inputs(60)
    log_probs[0, 0, 0] = old_log_probs[0, 0, 0] + 2.0  # r ≈ 7.4: dual clip active if A < 0
    advantages[0, 0, 0] = -1.0
    mask = random_mask(63)
    expected = np_ppo_objective(log_probs, old_log_probs, advantages, 0.2, dual_clip, kl_coef)
    got = ppo_clip_loss(
        log_probs,
        old_log_probs,
        advantages,
        mask=mask,
        clip_epsilon=0.2,
        dual_clip=dual_clip,
        kl_coef=kl_coef,
    )
    np.testing.assert_allclose(got, np_masked_mean(expected, mask), rtol=1e-5)
    per_step = losses.per_step_ppo_clip_loss(
        log_probs, old_log_probs, advantages, clip_epsilon=0.2, dual_clip=dual_clip, kl_coef=kl_coef
    )
    np.testing.assert_allclose(per_step, expected, rtol=1e-5, atol=1e-6)


def test_ppo_clip_loss_matches_rlax_value_and_gradient():
    log_probs, old_log_probs, advantages = ppo_inputs(70, shape=(16,))

    def ours(log_probs):
        return ppo_clip_loss(log_probs, old_log_probs, advantages, clip_epsilon=0.2)

    def theirs(log_probs):
        ratios = jnp.exp(log_probs - old_log_probs)
        return rlax.clipped_surrogate_pg_loss(ratios, advantages, 0.2)

    np.testing.assert_allclose(ours(log_probs), theirs(log_probs), rtol=1e-6)
    np.testing.assert_allclose(jax.grad(ours)(log_probs), jax.grad(theirs)(log_probs), atol=1e-7)


def test_ppo_dual_clip_and_clip_fraction_by_hand():
    ratios = np.array([5.0, 5.0, 1.1, 0.5, 1.3, 0.85], np.float32)
    advantages = np.array([-1.0, 1.0, 2.0, -1.0, 1.0, 1.0], np.float32)
    log_probs, old = np.log(ratios), np.zeros(6, np.float32)
    per_step = losses.per_step_ppo_clip_loss(
        log_probs, old, advantages, clip_epsilon=0.2, dual_clip=3.0
    )
    # r=5, A=−1: min(−5, −1.2) = −5, dual clip max(−5, −3) = −3 → loss 3.
    # r=5, A=1: min(5, 1.2) = 1.2.  r=1.1, A=2: 2.2.  r=0.5, A=−1: min(−0.5, −0.8) = −0.8,
    # above −3 so unchanged.  r=1.3, A=1: 1.2.  r=0.85, A=1: 0.85.
    np.testing.assert_allclose(per_step, [3.0, -1.2, -2.2, 0.8, -1.2, -0.85], rtol=1e-6)
    # |r − 1| > 0.2 for r = 5, 5, 0.5, 1.3: 4 of 6; with the last two masked out, 3 of 4.
    np.testing.assert_allclose(clip_fraction(log_probs, old, clip_epsilon=0.2), 4 / 6, rtol=1e-6)
    mask = np.array([True, True, True, True, False, False])
    np.testing.assert_allclose(
        clip_fraction(log_probs, old, mask=mask, clip_epsilon=0.2), 3 / 4, rtol=1e-6
    )


def test_ppo_gradient_at_the_old_policy_is_the_policy_gradient():
    log_probs, _, advantages = ppo_inputs(80)
    mask = random_mask(81)
    ppo_grad = jax.grad(lambda lp: ppo_clip_loss(lp, lp, advantages, mask=mask))(log_probs)
    pg_grad = jax.grad(lambda lp: policy_gradient_loss(lp, advantages, mask=mask))(log_probs)
    np.testing.assert_allclose(ppo_grad, pg_grad, rtol=1e-6, atol=1e-7)


def test_ppo_weights_get_no_gradient():
    log_probs, old_log_probs, advantages = ppo_inputs(85)
    grads = jax.grad(lambda *x: ppo_clip_loss(*x, dual_clip=3.0, kl_coef=0.5), argnums=(1, 2))(
        log_probs, old_log_probs, advantages
    )
    for grad in grads:
        np.testing.assert_array_equal(grad, np.zeros(SHAPE))


def test_approx_kl_is_k3_and_estimates_the_kl():
    log_probs, old_log_probs, _ = ppo_inputs(90)
    log_ratio = np.float64(log_probs) - old_log_probs
    k3 = np.expm1(log_ratio) - log_ratio
    np.testing.assert_allclose(approx_kl(log_probs, old_log_probs), k3.mean(), rtol=1e-5)
    # Over actions drawn from π_old, mean k3 estimates KL(π_old ‖ π) within its standard error.
    old_logits, new_logits = np.array([0.5, -0.2, 0.1]), np.array([0.1, 0.3, -0.4])
    p_old, p_new = np.exp(np_log_softmax(old_logits)), np.exp(np_log_softmax(new_logits))
    exact_kl = np.sum(p_old * np.log(p_old / p_new))
    actions = np.random.default_rng(91).choice(3, size=4000, p=p_old)
    new_lp, old_lp = np.log(p_new[actions]), np.log(p_old[actions])
    per_sample = np.expm1(new_lp - old_lp) - (new_lp - old_lp)
    got = approx_kl(new_lp.astype(np.float32), old_lp.astype(np.float32))
    np.testing.assert_allclose(got, per_sample.mean(), rtol=1e-5)
    assert abs(float(got) - exact_kl) < 4 * per_sample.std(ddof=1) / np.sqrt(actions.size)


# --- value and entropy losses ------------------------------------------------------------------


@pytest.mark.parametrize("clipped", [False, True], ids=["plain", "clipped"])
def test_value_loss_matches_numpy(clipped):
    values, targets, old_values = normal(100, SHAPE), normal(101, SHAPE), normal(102, SHAPE)
    mask = random_mask(103)
    v, g, v_old = (np.float64(x) for x in (values, targets, old_values))
    squared = (v - g) ** 2
    if clipped:
        squared = np.maximum(squared, (v_old + np.clip(v - v_old, -0.2, 0.2) - g) ** 2)
        kwargs = dict(old_values=old_values, clip_epsilon=0.2)
    else:
        kwargs = {}
    got = value_loss(values, targets, mask=mask, **kwargs)
    np.testing.assert_allclose(got, np_masked_mean(0.5 * squared, mask), rtol=1e-5)
    grads = jax.grad(lambda *x: value_loss(*x, mask=mask, **kwargs), argnums=(0, 1))(
        values, targets
    )
    np.testing.assert_array_equal(grads[1], np.zeros(SHAPE))
    if not clipped:
        expected = np.where(mask, v - g, 0.0) / mask.sum()
        np.testing.assert_allclose(grads[0], expected, rtol=1e-5, atol=1e-7)


def test_entropy_bonus_loss_is_minus_the_mean_entropy():
    entropies, mask = np.abs(normal(110, SHAPE)), random_mask(111)
    np.testing.assert_allclose(
        losses.entropy_bonus_loss(entropies, mask=mask),
        -np_masked_mean(np.float64(entropies), mask),
        rtol=1e-6,
    )


def test_entropy_bonus_loss_of_the_entropies_is_rlax_entropy_loss_of_the_logits():
    """rlax.entropy_loss takes logits and pgjax.entropy_bonus_loss entropies (hence the
    other name): fed H(softmax(l)) it is rlax's loss of l, value and gradient."""
    logits = normal(112, (16, NUM_ACTIONS), scale=2.0)

    def ours(logits):
        return losses.entropy_bonus_loss(categorical_entropy(logits))

    def theirs(logits):
        return rlax.entropy_loss(logits, jnp.ones(16))

    np.testing.assert_allclose(ours(logits), theirs(logits), rtol=1e-6)
    np.testing.assert_allclose(jax.grad(ours)(logits), jax.grad(theirs)(logits), atol=1e-7)
    assert not hasattr(losses, "entropy_loss")  # renamed in 0.2.0, no alias


# --- reductions, dtypes, transformations --------------------------------------------------------

LOSSES_OF_LOG_PROBS = {
    "policy_gradient_loss": lambda lp, w, m: policy_gradient_loss(lp, w, mask=m),
    "ppo_clip_loss": lambda lp, w, m: ppo_clip_loss(
        lp, lp - 0.1, w, mask=m, dual_clip=2.0, kl_coef=0.1
    ),
    "value_loss": lambda lp, w, m: value_loss(lp, w, mask=m, old_values=w, clip_epsilon=0.2),
    "entropy_bonus_loss": lambda lp, w, m: losses.entropy_bonus_loss(lp, mask=m),
    "approx_kl": lambda lp, w, m: approx_kl(lp, w, mask=m),
    "masked_mean": lambda lp, w, m: losses.masked_mean(lp, mask=m),
}


@pytest.mark.parametrize("name", sorted(LOSSES_OF_LOG_PROBS))
def test_an_empty_mask_gives_zero_and_a_finite_gradient(name):
    loss = LOSSES_OF_LOG_PROBS[name]
    log_probs, weights = normal(120, SHAPE), normal(121, SHAPE)
    mask = np.zeros(SHAPE, bool)
    value, grad = jax.value_and_grad(loss)(log_probs, weights, mask)
    assert value == 0.0
    np.testing.assert_array_equal(grad, np.zeros(SHAPE))


def test_losses_in_float64():
    with jax.enable_x64(True):
        log_probs, old_log_probs, advantages = (x.astype(np.float64) for x in ppo_inputs(130))
        mask = random_mask(131)
        got = ppo_clip_loss(log_probs, old_log_probs, advantages, mask=mask, dual_clip=3.0)
        assert got.dtype == np.float64
        expected = np_ppo_objective(log_probs, old_log_probs, advantages, 0.2, 3.0)
        np.testing.assert_allclose(got, np_masked_mean(expected, mask), rtol=1e-12)
        pg = policy_gradient_loss(log_probs, advantages, mask=mask)
        assert pg.dtype == np.float64
        np.testing.assert_allclose(pg, np_masked_mean(-log_probs * advantages, mask), rtol=1e-12)


def test_per_step_losses_under_vmap_over_a_batch_axis():
    log_probs, old_log_probs, advantages = ppo_inputs(140)
    per_step = jax.jit(losses.per_step_ppo_clip_loss)
    direct = per_step(log_probs, old_log_probs, advantages)
    mapped = jax.vmap(per_step, in_axes=1, out_axes=1)(log_probs, old_log_probs, advantages)
    np.testing.assert_allclose(mapped, direct, rtol=1e-6)
    # One trajectory a call: per-trajectory means, whose mean is the unmasked loss.
    per_trajectory = jax.vmap(ppo_clip_loss, in_axes=1)(log_probs, old_log_probs, advantages)
    assert per_trajectory.shape == SHAPE[1:2]
    np.testing.assert_allclose(
        per_trajectory.mean(), ppo_clip_loss(log_probs, old_log_probs, advantages), rtol=1e-5
    )


# --- the calling convention: masks and options keyword-only --------------------------------

MASKED = {
    "policy_gradient_loss": lambda *a, **k: losses.policy_gradient_loss(a[0], a[0], *a[1:], **k),
    "ppo_clip_loss": lambda *a, **k: losses.ppo_clip_loss(a[0], a[0], a[0], *a[1:], **k),
    "value_loss": lambda *a, **k: losses.value_loss(a[0], a[0], *a[1:], **k),
    "entropy_bonus_loss": lambda *a, **k: losses.entropy_bonus_loss(*a, **k),
    "approx_kl": lambda *a, **k: losses.approx_kl(a[0], a[0], *a[1:], **k),
    "clip_fraction": lambda *a, **k: losses.clip_fraction(a[0], a[0], *a[1:], **k),
    "masked_mean": lambda *a, **k: losses.masked_mean(*a, **k),
}


@pytest.mark.parametrize("name", sorted(MASKED))
def test_the_mask_is_keyword_only(name):
    call = MASKED[name]
    x, mask = normal(150, SHAPE), random_mask(151)
    with pytest.raises(TypeError, match="positional argument"):
        call(x, mask)
    assert np.isfinite(call(x, mask=mask))


@pytest.mark.parametrize("name", sorted(MASKED))
@pytest.mark.parametrize("mode", ["eager", "jit"])
def test_a_number_mask_is_refused_in_every_mode(name, mode):
    call = MASKED[name]
    x, numbers = normal(152, SHAPE), random_mask(153).astype(np.float32)
    run = (lambda m: call(x, mask=m)) if mode == "eager" else jax.jit(lambda m: call(x, mask=m))
    assert_input_error(lambda: run(numbers), InputError, "`mask` must be a boolean array", name)


# --- bad input fails at trace time, naming the argument ---------------------------------------

X = np.zeros(SHAPE, np.float32)  # numpy: importing a test module starts no JAX backend


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda: policy_gradient_loss(X, jnp.zeros(SHAPE, int)), TypeError, "`weights`"),
        (lambda: policy_gradient_loss(X, X[:, 0]), InputError, "`weights`"),
        (lambda: policy_gradient_loss(jnp.zeros(()), jnp.zeros(())), ValueError, "`log_probs`"),
        (lambda: policy_gradient_loss(X, X, mask=X[0].astype(bool)), InputError, "`mask`"),
        (lambda: losses.per_step_policy_gradient_loss(X, X[:1]), InputError, "`weights`"),
        (lambda: ppo_clip_loss(X, X, X[..., :1]), InputError, "`advantages`"),
        (lambda: ppo_clip_loss(X, X.astype(int), X), TypeError, "`old_log_probs`"),
        (lambda: losses.ppo_clip_loss(X, X, X, clip_epsilon=0.0), ValueError, "`clip_epsilon`"),
        (
            lambda: losses.ppo_clip_loss(X, X, X, clip_epsilon=jnp.ones(2)),
            ValueError,
            "`clip_epsilon`",
        ),
        (lambda: losses.ppo_clip_loss(X, X, X, dual_clip=1.0), ValueError, "`dual_clip`"),
        (lambda: losses.ppo_clip_loss(X, X, X, kl_coef=-0.1), ValueError, "`kl_coef`"),
        (
            lambda: jax.jit(lambda x: losses.ppo_clip_loss(x, x, x, clip_epsilon=-0.2))(X),
            ValueError,
            "ppo_clip_loss: `clip_epsilon`",
        ),
        (lambda: losses.clip_fraction(X, X, clip_epsilon=0.0), ValueError, "`clip_epsilon`"),
        (lambda: value_loss(X, X, old_values=X), TypeError, "`clip_epsilon`"),
        (lambda: value_loss(X, X[1:]), InputError, "`targets`"),
        (
            lambda: losses.value_loss(X, X, old_values=X, clip_epsilon=0.0),
            ValueError,
            "`clip_epsilon`",
        ),
        (lambda: losses.masked_mean(jnp.zeros(3, int)), TypeError, "`x`"),
        (lambda: categorical_log_prob(X, jnp.zeros(SHAPE[:-1])), TypeError, "`actions`"),
        (lambda: categorical_log_prob(X, jnp.zeros(SHAPE, int)), InputError, "`actions`"),
        (
            lambda: distributions.categorical_log_prob(X, jnp.full(SHAPE[:-1], -1)),
            ValueError,
            "`actions` must lie in",
        ),
        (lambda: categorical_entropy(jnp.zeros(())), ValueError, "`logits`"),
        (lambda: gaussian_log_prob(X, X[0], X), ValueError, "`log_std`"),
        (lambda: gaussian_log_prob(X, X, X[..., :1]), InputError, "`actions`"),
        (lambda: gaussian_log_prob(X, X, X.astype(int)), TypeError, "`actions`"),
        (lambda: gaussian_entropy(jnp.zeros((), int)), TypeError, "`log_std`"),
    ],
)
def test_bad_input_names_the_argument(call, error, match):
    assert_input_error(call, error, match)
