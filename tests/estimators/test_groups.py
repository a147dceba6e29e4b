"""groups.py against plain numpy loops in float64 (one group, one sequence, one token at a
time), exact enumerations of a categorical policy for the KL estimators, and rlax.

Shapes are tiny and every combination of options is one jitted program, compiled once."""

import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rlax

import pgjax
from pgjax import InputError
from pgjax.estimators import groups
from tests.estimators import assert_input_error

BATCH, G = (2, 3), 5  # grouped rewards [2, 3, 5]: six groups of five
L = 6  # tokens per completion
SIZES = (2, 3, 5, 1, 4)  # the flat layout's groups (one of 1), and an id no one has
NUM_GROUPS = len(SIZES) + 1
STDS = {"population": 0, "sample": 1}


def normal(seed, shape, scale=1.0):
    return (scale * np.random.default_rng(seed).normal(size=shape)).astype(np.float32)


# ------------------------------------------------------------- numpy: group advantages


def np_std(x, ddof):
    """The standard deviation; 0 for equal numbers (numpy's mean of them may round)."""
    return 0.0 if np.ptp(x) == 0 else float(np.std(x, ddof=ddof))


def np_group_advantages(rewards, members, baseline, scale, ddof, epsilon):
    """(rᵢ − bᵢ)/(σ + ε), one completion at a time; `members` lists each group's indices
    into the flat rewards. 0 where σ + ε = 0."""
    r = np.asarray(rewards, np.float64).reshape(-1)
    out = np.zeros_like(r)
    for idx in members:
        group = r[idx]
        for k, i in enumerate(idx):
            others = np.delete(group, k)
            if baseline != "none" and np.ptp(group) == 0:
                deviation = 0.0
            elif baseline == "mean":
                deviation = r[i] - group.mean()
            elif baseline == "leave_one_out":
                deviation = r[i] - others.mean()
            else:
                deviation = r[i]
            if scale == "none":
                out[i] = deviation
                continue
            sigma = np_std(group, ddof) if scale == "group_std" else np_std(r, ddof)
            out[i] = deviation / (sigma + epsilon) if sigma + epsilon > 0 else 0.0
    return out.reshape(np.shape(rewards))


def grouped_rewards(seed):
    rewards = normal(seed, BATCH + (G,))
    rewards[0, 1] = 0.1  # an all-equal group, at a value whose mean rounds in float32
    rewards[1, 2, :2] = rewards[1, 2, 2]  # three equal members, two not
    return rewards


def flat_rewards(seed):
    ids = np.repeat(np.arange(len(SIZES)), SIZES)
    order = np.random.default_rng(seed).permutation(ids.size)  # groups interleaved
    rewards = normal(seed + 1, ids.size)
    rewards[ids == 4] = -0.3  # an all-equal group
    return rewards[order], ids[order].astype(np.int32)


COMBINATIONS = [
    (baseline, scale, std)
    for baseline in groups.GROUP_BASELINES
    for scale in groups.GROUP_SCALES
    for std in (STDS if scale != "none" else ["population"])
]


def _all_combinations(rewards, epsilon, **layout):
    return {
        combination: pgjax.group_advantages(
            rewards,
            baseline=combination[0],
            scale=combination[1],
            std=combination[2],
            epsilon=epsilon,
            **layout,
        )
        for combination in COMBINATIONS
    }


# one program for every combination (and each ε), in each layout: compiled once
grouped_all = jax.jit(_all_combinations)
flat_all = jax.jit(functools.partial(_all_combinations, num_groups=NUM_GROUPS))
EPSILONS = (0.0, 1e-6, 0.5)


@functools.cache
def grouped_results():
    rewards = grouped_rewards(0)
    return rewards, [grouped_all(rewards, np.float32(eps)) for eps in EPSILONS]


@functools.cache
def flat_results():
    rewards, ids = flat_rewards(10)
    return rewards, ids, [flat_all(rewards, np.float32(eps), group_ids=ids) for eps in EPSILONS]


@pytest.mark.parametrize("baseline, scale, std", COMBINATIONS)
def test_group_advantages_match_numpy_in_the_grouped_layout(baseline, scale, std):
    rewards, results = grouped_results()
    members = [np.arange(G) + G * k for k in range(rewards.size // G)]
    for epsilon, result in zip(EPSILONS, results, strict=True):
        got = np.asarray(result[baseline, scale, std])
        expected = np_group_advantages(rewards, members, baseline, scale, STDS[std], epsilon)
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
        if baseline != "none":  # the all-equal group: exactly zero, even with ε = 0
            np.testing.assert_array_equal(got[0, 1], 0.0)


@pytest.mark.parametrize("baseline, scale, std", COMBINATIONS)
def test_group_advantages_match_numpy_with_group_ids_of_unequal_sizes(baseline, scale, std):
    rewards, ids, results = flat_results()
    members = [np.flatnonzero(ids == g) for g in range(len(SIZES))]
    single = ids == SIZES.index(1)
    needs_two = groups._needs_two(baseline, scale, std) is not None
    if needs_two:  # the group of one is left out of the truth
        members = [m for m in members if m.size > 1]
    for epsilon, result in zip(EPSILONS, results, strict=True):
        got = np.asarray(result[baseline, scale, std])
        if needs_two:
            # traced ids: the group of one has no others (or no sample std): NaN, only there
            assert np.isnan(got[single]).all()
        expected = np_group_advantages(rewards, members, baseline, scale, STDS[std], epsilon)
        keep = ~single if needs_two else np.ones_like(single)
        np.testing.assert_allclose(got[keep], expected[keep], rtol=1e-5, atol=1e-5)
        if baseline != "none":
            np.testing.assert_array_equal(got[ids == 4], 0.0)


def test_the_eager_call_is_the_jitted_one():
    rewards, results = grouped_results()
    for baseline, scale, std in [
        ("leave_one_out", "group_std", "sample"),
        ("none", "none", "population"),
    ]:
        eager = pgjax.group_advantages(
            rewards, baseline=baseline, scale=scale, std=std, epsilon=0.5
        )
        np.testing.assert_allclose(eager, results[2][baseline, scale, std], rtol=1e-6, atol=1e-7)


def test_group_advantages_stay_finite_for_rewards_near_the_float_range():
    rewards = 1e30 * grouped_rewards(0)  # float32: squares of these overflow
    members = [np.arange(G) + G * k for k in range(rewards.size // G)]
    results = grouped_all(rewards, np.float32(1e-6))
    for (baseline, scale, std), got in results.items():
        expected = np_group_advantages(rewards, members, baseline, scale, STDS[std], 1e-6)
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())
    rewards, ids = flat_rewards(10)
    rewards = 1e30 * rewards
    members = [np.flatnonzero(ids == g) for g in range(len(SIZES)) if SIZES[g] > 1]
    for (baseline, scale, std), got in flat_all(rewards, np.float32(1e-6), group_ids=ids).items():
        expected = np_group_advantages(rewards, members, baseline, scale, STDS[std], 1e-6)
        keep = ids != SIZES.index(1)
        np.testing.assert_allclose(
            got[keep], expected[keep], rtol=1e-5, atol=1e-5 * np.abs(expected).max()
        )


def test_group_advantages_in_float64():
    with jax.enable_x64(True):
        rewards = grouped_rewards(40).astype(np.float64)
        got = pgjax.group_advantages(
            rewards, baseline="leave_one_out", scale="group_std", std="sample", epsilon=1e-6
        )
        assert got.dtype == np.float64
        members = [np.arange(G) + G * k for k in range(rewards.size // G)]
        expected = np_group_advantages(rewards, members, "leave_one_out", "group_std", 1, 1e-6)
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_leave_one_out_is_the_mean_baseline_scaled_by_g_over_g_minus_1():
    # rᵢ − r̄ = (1 − 1/G)(rᵢ − b₋ᵢ): why the mean baseline shrinks the expected gradient
    rewards = grouped_rewards(50)
    mean = pgjax.group_advantages(rewards, baseline="mean", scale="none")
    loo = pgjax.group_advantages(rewards, baseline="leave_one_out", scale="none")
    np.testing.assert_allclose(mean, (1 - 1 / G) * np.asarray(loo), rtol=1e-5, atol=1e-6)


def test_group_advantages_carry_no_gradient():
    rewards = grouped_rewards(60)

    def advantages(r):
        return pgjax.group_advantages(r, baseline="mean", scale="group_std")

    grad = jax.grad(lambda r: jnp.sum(advantages(r) * r))(rewards)
    np.testing.assert_array_equal(grad, advantages(rewards))  # through the factor r alone


def test_flat_layout_in_every_mode():
    rewards, ids = flat_rewards(70)
    call = jax.jit(
        lambda r, ids, eps: pgjax.group_advantages(
            r,
            baseline="mean",
            scale="group_std",
            std="sample",
            epsilon=eps,
            group_ids=ids,
            num_groups=NUM_GROUPS,
        )
    )
    ids_ok = np.where(ids == SIZES.index(1), 0, ids).astype(np.int32)  # no group of one
    eager = pgjax.group_advantages(
        rewards, baseline="mean", scale="group_std", std="sample", epsilon=1e-6,
        group_ids=ids_ok, num_groups=NUM_GROUPS,
    )  # fmt: skip
    np.testing.assert_allclose(call(rewards, ids_ok, np.float32(1e-6)), eager, rtol=1e-6, atol=1e-7)
    other = normal(71, rewards.shape)
    both = jax.vmap(call, in_axes=(0, None, None))(
        np.stack([rewards, other]), ids_ok, np.float32(1e-6)
    )
    np.testing.assert_allclose(both[0], eager, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(both[1], call(other, ids_ok, np.float32(1e-6)), rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------- numpy: sequence losses


def np_clip_term(ratio, advantage, low, high, dual_clip):
    """−min(rA, clip(r)A) (and the dual clip), and its derivative in log r."""
    clipped = min(max(ratio, 1 - low), 1 + high)
    objective, slope = ratio * advantage, ratio * advantage
    if clipped * advantage < objective:  # the clipped term is the smaller one
        objective, slope = clipped * advantage, (ratio * advantage if clipped == ratio else 0.0)
    if dual_clip is not None and advantage < 0 and objective < dual_clip * advantage:
        objective, slope = dual_clip * advantage, 0.0
    return -objective, -slope


def np_token_weights(mask, aggregation, max_length):
    """wᵢₜ with loss = Σᵢₜ wᵢₜℓᵢₜ, one sequence at a time."""
    mask = np.asarray(mask, np.float64)
    n_sequences, total = mask.shape[0], mask.sum()
    weights = np.zeros_like(mask)
    for i in range(n_sequences):
        n = mask[i].sum()
        if aggregation == "sequence_mean":
            weights[i] = mask[i] / (n_sequences * max(n, 1))
        elif aggregation == "sequence_sum":
            weights[i] = mask[i] / n_sequences
        elif aggregation == "token_mean":
            weights[i] = mask[i] / max(total, 1)
        else:
            weights[i] = mask[i] / (n_sequences * max_length)
    return weights


def np_sequence_loss(kind, log_probs, old, advantages, mask, aggregation, max_length, clip):
    """The loss and its gradient in log_probs; kind is "pg", "token" or "sequence"."""
    shape = log_probs.shape
    lp = np.asarray(log_probs, np.float64).reshape(-1, shape[-1])
    old = np.asarray(old, np.float64).reshape(lp.shape)
    mask = np.asarray(mask).reshape(lp.shape)
    adv = np.asarray(advantages, np.float64)
    adv = (
        adv.reshape(lp.shape) if adv.shape == shape else np.repeat(adv.reshape(-1, 1), shape[-1], 1)
    )
    weights = np_token_weights(mask, aggregation, max_length)
    loss, grad = 0.0, np.zeros_like(lp)
    for i in range(lp.shape[0]):
        n = mask[i].sum()
        if kind == "sequence":
            s = np.exp(np.sum(mask[i] * (lp[i] - old[i])) / max(n, 1))
            term, slope = np_clip_term(s, adv[i, 0], *clip)
            loss += weights[i].sum() * term
            grad[i] = weights[i].sum() * slope * mask[i] / max(n, 1)
            continue
        for t in range(lp.shape[1]):
            if kind == "pg":
                term, slope = -lp[i, t] * adv[i, t], -adv[i, t]
            else:
                term, slope = np_clip_term(np.exp(lp[i, t] - old[i, t]), adv[i, t], *clip)
            loss += weights[i, t] * term
            grad[i, t] = weights[i, t] * slope
    return loss, grad.reshape(shape)


def sequence_inputs(seed, shape=BATCH + (L,)):
    old = normal(seed, shape) - 1.0
    log_probs = old + normal(seed + 1, shape, scale=0.4)  # ratios beyond 1 ± 0.28 and > 1.5
    mask = np.random.default_rng(seed + 2).random(shape) < 0.7
    mask[0, 0] = False  # a completion with no valid token
    mask[1, 2] = True
    return log_probs, old, normal(seed + 3, shape[:-1]), mask


KINDS = {  # kind → (ratio, clip (ε_low, ε_high, dual clip))
    "pg": (None, None),
    "token": ("token", (0.2, 0.2, None)),
    "token_asymmetric_dual": ("token", (0.2, 0.28, 1.5)),
    "sequence": ("sequence", (0.1, 0.1, None)),
    "sequence_asymmetric_dual": ("sequence", (0.05, 0.15, 1.2)),
}


def loss_of(kind, aggregation, max_length=None):
    ratio, clip = KINDS[kind]
    if ratio is None:
        return lambda lp, old, adv, mask: pgjax.sequence_policy_gradient_loss(
            lp, adv, mask=mask, aggregation=aggregation, max_length=max_length
        )
    low, high, dual = clip
    return lambda lp, old, adv, mask: pgjax.clipped_sequence_loss(
        lp, old, adv, mask=mask, aggregation=aggregation, epsilon_low=low,
        epsilon_high=high, dual_clip=dual, ratio=ratio, max_length=max_length,
    )  # fmt: skip


# every aggregation with the plain loss and with each ratio (asymmetric, dual-clipped);
# the symmetric clips without a dual clip with one aggregation each
LOSS_CASES = [
    (kind, aggregation)
    for kind in ("pg", "token_asymmetric_dual", "sequence_asymmetric_dual")
    for aggregation in groups.SEQUENCE_AGGREGATIONS
] + [("token", "token_mean"), ("sequence", "constant")]
MAX_LENGTH = 9  # aggregation="constant"'s, above L


@jax.jit  # every (kind, aggregation)'s value and gradient in one program, compiled once
def all_losses(log_probs, old, advantages, mask):
    return {
        (kind, aggregation): jax.value_and_grad(
            loss_of(kind, aggregation, MAX_LENGTH if aggregation == "constant" else None),
            argnums=(0, 1, 2),
        )(log_probs, old, advantages, mask)
        for kind, aggregation in LOSS_CASES
    }


@functools.cache
def loss_results():
    inputs = sequence_inputs(100)
    return inputs, all_losses(*inputs)


@pytest.mark.parametrize("kind, aggregation", LOSS_CASES)
def test_sequence_losses_and_gradients_match_numpy(kind, aggregation):
    (log_probs, old, advantages, mask), results = loss_results()
    value, (grad, old_grad, advantages_grad) = results[kind, aggregation]
    # the old log-probs and the advantages are under stop_gradient
    np.testing.assert_array_equal(old_grad, 0.0)
    np.testing.assert_array_equal(advantages_grad, 0.0)
    ratio, clip = KINDS[kind]
    max_length = MAX_LENGTH if aggregation == "constant" else L
    expected_value, expected_grad = np_sequence_loss(
        ratio or kind, log_probs, old, advantages, mask, aggregation, max_length, clip
    )
    np.testing.assert_allclose(value, expected_value, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(grad, expected_grad, rtol=1e-5, atol=1e-7)


def test_the_inputs_exercise_every_branch_of_the_clip():
    # so the comparisons above see clipped, unclipped and dual-clipped terms
    (log_probs, old, advantages, mask), _ = loss_results()
    r = np.exp(log_probs - old)[mask]
    a = np.broadcast_to(advantages[..., None], mask.shape)[mask]
    assert ((r > 1.28) & (a > 0)).any() and ((r < 0.8) & (a < 0)).any()
    assert ((r > 1.5) & (a < 0)).any() and (np.abs(r - 1) < 0.2).any()
    counts = np.maximum(mask.sum(-1), 1)
    s = np.exp(np.sum(np.where(mask, log_probs - old, 0), axis=-1) / counts)
    assert (s > 1.15).any() and (s < 0.95).any() and (np.abs(s - 1) < 0.05).any()
    assert (np.where(advantages < 0, s, 0) > 1.2).any()  # GSPO's dual clip too


def test_per_token_advantages_match_numpy():
    log_probs, old, _, mask = sequence_inputs(110)
    advantages = normal(113, log_probs.shape)
    cases = ("pg", "token_asymmetric_dual")
    results = jax.jit(
        lambda *x: [jax.value_and_grad(loss_of(kind, "token_mean"))(*x) for kind in cases]
    )(log_probs, old, advantages, mask)
    for kind, (value, grad) in zip(cases, results, strict=True):
        ratio, clip = KINDS[kind]
        expected = np_sequence_loss(
            ratio or kind, log_probs, old, advantages, mask, "token_mean", L, clip
        )
        np.testing.assert_allclose(value, expected[0], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(grad, expected[1], rtol=1e-5, atol=1e-7)


def test_gspo_with_sequence_mean_is_the_mean_of_the_sequence_terms():
    # GSPO (Zheng et al. 2025, eq. 5): (1/N) Σᵢ −min(sᵢAᵢ, clip(sᵢ)Aᵢ), by hand
    log_probs = np.log(np.array([[0.5, 0.5, 0.1], [0.2, 0.4, 0.9]], np.float32))
    old = np.log(np.array([[0.25, 0.5, 0.1], [0.4, 0.4, 0.9]], np.float32))
    mask = np.array([[True, True, False], [True, True, True]])
    s = np.array([np.sqrt(2.0), 0.5 ** (1 / 3)])  # geometric means of the valid ratios
    advantages = np.array([1.0, -1.0], np.float32)
    got = pgjax.clipped_sequence_loss(
        log_probs, old, advantages, mask=mask, aggregation="sequence_mean", epsilon_low=0.2,
        ratio="sequence",
    )  # fmt: skip
    expected = -(min(s[0], 1.2) * 1.0 + min(-s[1], -0.8)) / 2
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_the_clipped_loss_at_the_old_policy_is_the_policy_gradient_loss():
    log_probs, _, advantages, mask = sequence_inputs(120)
    results = all_losses(log_probs, log_probs, advantages, mask)
    for aggregation in groups.SEQUENCE_AGGREGATIONS:
        pg = results["pg", aggregation][1][0]
        for kind in ("token_asymmetric_dual", "sequence_asymmetric_dual"):
            np.testing.assert_allclose(results[kind, aggregation][1][0], pg, rtol=1e-5, atol=1e-8)


def test_losses_stay_finite_for_extreme_log_probs():
    log_probs, old, advantages, mask = sequence_inputs(130)
    log_probs = np.full_like(log_probs, -1e4)
    old = np.where(mask, -1e4 + 30.0, -1e4).astype(np.float32)  # ratios of e^-30
    for case, (value, (grad, *_)) in all_losses(log_probs, old, advantages, mask).items():
        assert np.isfinite(value) and np.isfinite(grad).all(), case


def test_an_all_masked_batch_gives_zero_and_a_zero_gradient():
    log_probs, old, advantages, mask = sequence_inputs(140)
    empty = np.zeros_like(mask)
    for case, (value, (grad, *_)) in all_losses(log_probs, old, advantages, empty).items():
        assert value == 0.0, case
        np.testing.assert_array_equal(grad, 0.0)


def test_no_mask_means_every_token_and_max_length_defaults_to_l():
    log_probs, _, advantages, _ = sequence_inputs(150)
    full = np.ones(log_probs.shape, bool)
    aggregations = groups.SEQUENCE_AGGREGATIONS

    def both(lp, adv):
        without = [loss_of("pg", agg)(lp, lp, adv, None) for agg in aggregations]
        lengths = [L if agg == "constant" else None for agg in aggregations]
        explicit = [
            loss_of("pg", agg, n)(lp, lp, adv, full)
            for agg, n in zip(aggregations, lengths, strict=True)
        ]
        return without, explicit

    without, explicit = jax.jit(both)(log_probs, advantages)
    np.testing.assert_allclose(without, explicit, rtol=1e-6)


def test_aggregate_tokens_is_the_losses_reduction():
    terms, _, _, mask = sequence_inputs(155)
    got = jax.jit(
        lambda x, m: [
            pgjax.aggregate_tokens(x, mask=m, aggregation=agg, max_length=MAX_LENGTH)
            if agg == "constant"
            else pgjax.aggregate_tokens(x, mask=m, aggregation=agg)
            for agg in groups.SEQUENCE_AGGREGATIONS
        ]
    )(terms, mask)
    for agg, value in zip(groups.SEQUENCE_AGGREGATIONS, got, strict=True):
        weights = np_token_weights(mask.reshape(-1, L), agg, MAX_LENGTH).reshape(mask.shape)
        np.testing.assert_allclose(value, np.sum(weights * terms), rtol=1e-5, atol=1e-7)


def test_sequence_ratio_in_every_mode():
    log_probs, old, advantages, mask = sequence_inputs(170)
    call = functools.partial(
        pgjax.clipped_sequence_loss, aggregation="sequence_mean", epsilon_low=0.1, ratio="sequence"
    )
    eager = call(log_probs, old, advantages, mask=mask)
    np.testing.assert_allclose(
        jax.jit(lambda *x: call(*x[:3], mask=x[3]))(log_probs, old, advantages, mask),
        eager,
        rtol=1e-6,
    )
    rows = [(log_probs, old, advantages, mask), sequence_inputs(180)]
    stacked = [np.stack(pair) for pair in zip(*rows, strict=True)]
    both = jax.vmap(lambda *x: call(*x[:3], mask=x[3]))(*stacked)
    for k, row in enumerate(rows):
        np.testing.assert_allclose(both[k], call(*row[:3], mask=row[3]), rtol=1e-5)


def test_traced_epsilon_low_outside_the_unit_interval_gives_nan():
    log_probs, old, advantages, mask = sequence_inputs(190)

    def call(epsilon):
        return pgjax.clipped_sequence_loss(
            log_probs, old, advantages, mask=mask, aggregation="token_mean", epsilon_low=epsilon
        )

    assert_input_error(lambda: call(1.5), InputError, r"`epsilon_low` must lie in \(0, 1\)")
    assert np.isnan(jax.jit(call)(np.float32(1.5)))
    both = jax.vmap(call)(np.array([0.2, 0.0], np.float32))
    np.testing.assert_allclose(both[0], call(0.2), rtol=1e-6)
    assert np.isnan(both[1])


# ----------------------------------------------------------------------- KL estimators

V = 5  # an exact categorical over a vocabulary of five tokens


def kl_problem(seed):
    theta = normal(seed, (V,), scale=1.5).astype(np.float64)
    ref_logits = normal(seed + 1, (V,), scale=1.5).astype(np.float64)
    pi = np.exp(theta - theta.max()) / np.exp(theta - theta.max()).sum()
    ref = np.exp(ref_logits - ref_logits.max()) / np.exp(ref_logits - ref_logits.max()).sum()
    return theta, ref_logits, pi, ref


def np_softmax_kl_gradient(pi, ref):
    """∇θ KL(π‖π_ref) for π = softmax(θ): πⱼ(dⱼ − Σ π d), d = log π − log π_ref."""
    d = np.log(pi) - np.log(ref)
    return pi * (d - np.sum(pi * d))


@pytest.mark.parametrize("estimator", groups.KL_ESTIMATORS)
def test_expected_kl_gradients_by_enumerating_the_vocabulary(estimator):
    # E_{y~π}[∇θ k(y)] = Σ_y π(y)∇θ k(y), each y's gradient through log π(y) alone
    with jax.enable_x64(True):
        theta, _, pi, ref = kl_problem(200)
        ref_log_probs = np.log(ref)

        def estimates(theta):  # k(y) for every token y of the vocabulary
            return pgjax.kl_estimate(
                jax.nn.log_softmax(theta), jnp.asarray(ref_log_probs), estimator=estimator
            )

        values, jacobian = jax.jit(lambda t: (estimates(t), jax.jacobian(estimates)(t)))(theta)
        expected_gradient = pi @ np.asarray(jacobian)
        kl = np.sum(pi * (np.log(pi) - np.log(ref)))
        truth = {
            "k1": np.zeros(V),  # E[∇log π] = 0
            "k2": np_softmax_kl_gradient(pi, ref),  # ∇KL(π‖π_ref)
            "k3": pi - ref,  # ∇KL(π_ref‖π) = −Σ π_ref ∇log π
        }[estimator]
        np.testing.assert_allclose(expected_gradient, truth, rtol=1e-12, atol=1e-14)
        if estimator in ("k1", "k3"):  # unbiased values
            np.testing.assert_allclose(pi @ values, kl, rtol=1e-12)
        else:  # k2 is biased: not the KL
            assert abs(pi @ values - kl) > 1e-3
        # and by definition, token by token
        log_ratio = np.log(pi) - ref_log_probs
        definition = {
            "k1": log_ratio,
            "k2": 0.5 * log_ratio**2,
            "k3": (np.exp(-log_ratio) - 1) + log_ratio,
        }[estimator]
        np.testing.assert_allclose(values, definition, rtol=1e-12, atol=1e-15)


def test_k3_is_accurate_near_equal_policies_and_finite_far_apart():
    log_probs = np.array([-1.0, -1e4, -3.0], np.float32)
    ref = np.array([-1.0 + 1e-4, -1e4 + 20.0, -3.0], np.float32)
    got = np.asarray(pgjax.kl_estimate(log_probs, ref, estimator="k3"))
    log_ratio = np.float64(log_probs) - np.float64(ref)
    np.testing.assert_allclose(got, np.expm1(-log_ratio) + log_ratio, rtol=1e-3)
    assert got[0] > 0 and got[2] == 0.0


def test_categorical_kl_matches_numpy_rlax_and_its_gradient():
    logits = normal(210, (3, 4, V), scale=2.0)
    ref_logits = normal(211, (3, 4, V), scale=2.0)
    logits[0, 0] = [1e4, -1e4, 0.0, 5.0, -5.0]  # extreme logits stay finite
    got = np.asarray(pgjax.categorical_kl(logits, ref_logits))
    log_pi = logits - logits.max(-1, keepdims=True)
    log_pi = np.float64(log_pi) - np.log(np.exp(np.float64(log_pi)).sum(-1, keepdims=True))
    log_ref = np.float64(ref_logits) - ref_logits.max(-1, keepdims=True)
    log_ref = log_ref - np.log(np.exp(log_ref).sum(-1, keepdims=True))
    np.testing.assert_allclose(got, np.sum(np.exp(log_pi) * (log_pi - log_ref), -1), rtol=1e-5)
    np.testing.assert_allclose(
        got, jax.jit(rlax.categorical_kl_divergence)(logits, ref_logits), rtol=1e-5
    )
    with jax.enable_x64(True):
        theta, ref_logits, pi, ref = kl_problem(220)
        grad = jax.grad(lambda t: pgjax.categorical_kl(t, ref_logits))(theta)
        np.testing.assert_allclose(grad, np_softmax_kl_gradient(pi, ref), rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(
            jax.grad(lambda r: pgjax.categorical_kl(theta, r))(ref_logits), 0.0
        )


# ------------------------------------------------------------------------- the contract


@pytest.mark.parametrize(
    "name, keywords",
    [
        ("group_advantages", ("baseline", "scale")),
        ("sequence_policy_gradient_loss", ("mask", "aggregation")),
        ("clipped_sequence_loss", ("mask", "aggregation", "epsilon_low")),
        ("kl_estimate", ("estimator",)),
    ],
)
def test_every_choice_that_changes_the_gradient_is_a_keyword_without_default(name, keywords):
    parameters = inspect.signature(getattr(pgjax, name)).parameters
    for keyword in keywords:
        assert parameters[keyword].kind is inspect.Parameter.KEYWORD_ONLY, keyword
        assert parameters[keyword].default is inspect.Parameter.empty, keyword


R = np.zeros((2, 4), np.float32)
LP = np.zeros((2, 3), np.float32)
A = np.zeros(2, np.float32)
IDS = np.array([0, 0, 1, 1], np.int32)


def _advantages(**kw):
    return pgjax.group_advantages(**{"baseline": "mean", "scale": "none", **kw})


def _pg(**kw):
    return pgjax.sequence_policy_gradient_loss(
        **{"log_probs": LP, "advantages": A, "mask": None, "aggregation": "token_mean", **kw}
    )


def _clipped(**kw):
    return pgjax.clipped_sequence_loss(
        **{
            "log_probs": LP,
            "old_log_probs": LP,
            "advantages": A,
            "mask": None,
            "aggregation": "token_mean",
            "epsilon_low": 0.2,
            **kw,
        }
    )


GA, PG, CLIP = "group_advantages", "sequence_policy_gradient_loss", "clipped_sequence_loss"
BAD_INPUT = [
    (lambda: _advantages(rewards=R, baseline="median"), GA,
     r"`baseline` must be one of \('mean', 'leave_one_out', 'none'\), got 'median'"),
    (lambda: _advantages(rewards=R, scale="std"), GA, "`scale` must be one of"),
    (lambda: _advantages(rewards=R, scale="group_std", std="unbiased"), GA, "`std` must be one of"),
    (lambda: _advantages(rewards=R[0], group_ids=IDS), GA, "`group_ids` needs `num_groups` too"),
    (lambda: _advantages(rewards=R, num_groups=2), GA, "`num_groups` needs `group_ids` too"),
    (lambda: _advantages(rewards=R[:, :1], baseline="leave_one_out"), GA,
     "`rewards` needs groups of at least 2 for baseline='leave_one_out', got G = 1"),
    (lambda: _advantages(rewards=R[:, :1], scale="group_std", std="sample"), GA,
     "needs groups of at least 2 for scale='group_std' with std='sample'"),
    (lambda: _advantages(rewards=R[:1, :1], scale="batch_std", std="sample"), GA,
     "`rewards` needs at least 2 rewards for a sample batch std, got 1"),
    (lambda: _advantages(rewards=R[0], baseline="leave_one_out", num_groups=2,
                         group_ids=np.array([0, 0, 0, 1], np.int32)), GA,
     "`group_ids` needs groups of at least 2 for baseline='leave_one_out', got group 1 of 1"),
    (lambda: _advantages(rewards=R[0], group_ids=IDS, num_groups=1), GA,
     r"`group_ids` must lie in \[0, 1\)"),
    (lambda: _advantages(rewards=R[0], group_ids=IDS.astype(np.float32), num_groups=2), GA,
     "`group_ids` must have an integer dtype"),
    (lambda: _advantages(rewards=R[0], group_ids=IDS[:3], num_groups=2), GA,
     "`group_ids` must have the shape of `rewards`"),
    (lambda: _advantages(rewards=R, group_ids=IDS, num_groups=2), GA,
     r"`rewards` must be flat \[B\] with `group_ids`, got shape \(2, 4\)"),
    (lambda: _advantages(rewards=R[0], group_ids=IDS, num_groups=2.0), GA,
     "`num_groups` must be a Python int"),
    (lambda: _advantages(rewards=R, epsilon=-1.0), GA, "`epsilon` must be at least 0"),
    (lambda: _advantages(rewards=R.astype(np.int32)), GA, "`rewards` must have a floating dtype"),
    (lambda: _pg(aggregation="mean"), PG, "`aggregation` must be one of"),
    (lambda: _pg(mask=np.ones((2, 2), bool)), PG,
     r"`mask` must have the shape of `log_probs` \(2, 3\), got \(2, 2\)"),
    (lambda: _pg(advantages=np.zeros(3, np.float32)), PG,
     r"`advantages` must be one per sequence \[\*batch\] = \(2,\) or per token "
     r"\[\*batch, L\] = \(2, 3\), got \(3,\)"),
    (lambda: _pg(max_length=8), PG, "`max_length` is read only with aggregation='constant'"),
    (lambda: _pg(aggregation="constant", max_length=0), PG, "`max_length` must be at least 1"),
    (lambda: _pg(log_probs=np.float32(0.0)), PG, r"`log_probs` must be shaped \[\*batch, L\]"),
    (lambda: _clipped(ratio="sequence", advantages=LP), CLIP,
     r"`advantages` must be one per sequence \[\*batch\] = \(2,\), got \(2, 3\)"),
    (lambda: _clipped(ratio="geometric"), CLIP, "`ratio` must be one of"),
    (lambda: _clipped(old_log_probs=LP[:, :2]), CLIP,
     "`old_log_probs` must have the shape of `log_probs`"),
    (lambda: _clipped(epsilon_low=0.0), CLIP, r"`epsilon_low` must lie in \(0, 1\), got 0.0"),
    (lambda: _clipped(epsilon_low=1.0), CLIP, r"`epsilon_low` must lie in \(0, 1\)"),
    (lambda: _clipped(epsilon_high=0.0), CLIP, "`epsilon_high` must be greater than 0"),
    (lambda: _clipped(dual_clip=1.0), CLIP, "`dual_clip` must be greater than 1"),
    (lambda: pgjax.aggregate_tokens(LP, mask=None, aggregation="sum"), "aggregate_tokens",
     "`aggregation` must be one of"),
    (lambda: pgjax.aggregate_tokens(LP, mask=LP > 0, aggregation="token_mean", max_length=3),
     "aggregate_tokens", "`max_length` is read only with aggregation='constant'"),
    (lambda: pgjax.kl_estimate(LP, LP, estimator="k4"), "kl_estimate",
     "`estimator` must be one of"),
    (lambda: pgjax.kl_estimate(LP, LP[:1], estimator="k1"), "kl_estimate",
     "`ref_log_probs` must have the shape of `log_probs`"),
    (lambda: pgjax.categorical_kl(LP, LP[:, :2]), "categorical_kl",
     r"`ref_logits` must have the shape of `logits` \[\*batch, V\]"),
    (lambda: pgjax.categorical_kl(np.float32(0), np.float32(0)), "categorical_kl",
     r"`logits` must be shaped \[\*batch, V\]"),
]  # fmt: skip


@pytest.mark.parametrize("call, function, match", BAD_INPUT)
def test_bad_input_is_one_line_naming_function_and_argument(call, function, match):
    assert_input_error(call, InputError, match, function=function)
