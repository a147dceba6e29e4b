"""pgjax.exact.sequences against plain-numpy enumeration, brute force over groups,
finite differences and Monte Carlo with the group estimators of pgjax.estimators."""

import itertools
import statistics

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import exact
from pgjax.variance import sequences

EASY_HARD = exact.easy_hard_sequence_world()


def numpy_completions(vocab_size, max_length, end_token):
    """Every finished completion as a tuple of tokens, shortest first, by itertools."""
    symbols = [v for v in range(vocab_size) if v != end_token]
    out = []
    for m in range(max_length + 1):
        for body in itertools.product(symbols, repeat=m):
            out.append(body + (end_token,) if m < max_length else body)
    return out


# --------------------------------------------------------------------------- the world


@pytest.mark.parametrize("sizes", [(3, 3, 0), (4, 2, 2), (2, 4, 1)])
def test_completions_are_every_finished_string_in_order(sizes):
    vocab_size, max_length, end_token = sizes
    world = exact.sequence_world(
        np.zeros((1, exact.SequenceWorld(None, None, *sizes).num_completions)),
        vocab_size=vocab_size,
        max_length=max_length,
        end_token=end_token,
    )
    completions = exact.sequence_completions(world)
    expected = numpy_completions(*sizes)
    assert len(expected) == world.num_completions == completions.tokens.shape[0]
    for c, tokens in enumerate(expected):
        assert completions.lengths[c] == len(tokens)
        assert tuple(completions.tokens[c, : len(tokens)]) == tokens
        assert completions.mask[c].sum() == len(tokens)


def test_reward_reads_the_table_and_is_nan_off_it():
    world = EASY_HARD
    completions = exact.sequence_completions(world)
    prompts = jnp.repeat(jnp.arange(2), world.num_completions)
    tokens = jnp.tile(jnp.asarray(completions.tokens), (2, 1))
    lengths = jnp.tile(jnp.asarray(completions.lengths), 2)
    eager = jax.vmap(world.reward)(prompts, tokens, lengths)
    jitted = jax.jit(jax.vmap(world.reward))(prompts, tokens, lengths)
    np.testing.assert_array_equal(eager, np.asarray(world.rewards).reshape(-1))
    np.testing.assert_array_equal(jitted, eager)
    # the hand-designed rewards: hard prompt rewards "a<end>" alone, easy all but "b…"
    assert world.reward(1, jnp.array([1, 0, 2]), 2) == 1.0  # padding is ignored
    assert world.reward(1, jnp.array([1, 1, 0]), 3) == 0.0
    assert world.reward(0, jnp.array([2, 0, 0]), 2) == 0.0
    assert world.reward(0, jnp.array([0, 0, 0]), 1) == 1.0
    reward = jax.jit(world.reward)  # one program for every call below
    for prompt, tokens, length in [
        (0, [1, 1, 0], 2),  # unfinished: no end token and shorter than L
        (0, [0, 1, 0], 3),  # an end token before the last
        (0, [1, 3, 0], 3),  # a token outside the vocabulary
        (0, [1, 0, 0], 0),  # empty
        (0, [1, 0, 0], 4),  # longer than L
        (2, [1, 0, 0], 2),  # no such prompt
    ]:
        assert np.isnan(reward(prompt, jnp.array(tokens), length))


def test_world_is_a_pytree_with_static_sizes():
    leaves, treedef = jax.tree_util.tree_flatten(EASY_HARD)
    assert len(leaves) == 2
    rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
    assert (rebuilt.vocab_size, rebuilt.max_length, rebuilt.end_token) == (3, 3, 0)
    assert EASY_HARD.num_prompts == 2 and EASY_HARD.num_prefixes == 7


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (
            lambda: exact.sequence_world(
                np.zeros((2, 14)), vocab_size=3, max_length=3, end_token=0
            ),
            "pgjax.exact.sequence_world: `world.rewards` must be R[p, c] shaped [P, C = 15] "
            "(C the completions), got (2, 14)",
        ),
        (
            lambda: exact.sequence_world(
                np.zeros((2, 15)), vocab_size=3, max_length=3, end_token=3
            ),
            "pgjax.exact.sequence_world: `world.end_token` must lie in [0, 3), got 3",
        ),
        (
            lambda: exact.sequence_world(np.zeros((1, 2)), vocab_size=1, max_length=1, end_token=0),
            "pgjax.exact.sequence_world: `world.vocab_size` must be at least 2, got 1",
        ),
        (
            lambda: exact.sequence_world(
                np.zeros((2, 15)), vocab_size=3, max_length=3, end_token=0, prompt_probs=[0.5, 0.6]
            ),
            "pgjax.exact.sequence_world: `world.prompt_probs` must be a distribution (≥ 0, sum "
            "1), got [0.5 0.6]",
        ),
        (
            lambda: exact.random_sequence_world(
                jax.random.key(0), num_prompts=1, vocab_size=9, max_length=9
            ),
            "pgjax.exact.random_sequence_world: `max_length` gives 153391689 completions with "
            "vocab_size 9, more than the 65536 an exact world enumerates; shorten it or use "
            "fewer tokens",
        ),
        (
            lambda: exact.sequence_completions("world"),
            "pgjax.exact.sequence_completions: `world` must be a SequenceWorld, got str",
        ),
    ],
)
def test_bad_worlds_are_one_line_naming_the_argument(call, message):
    with pytest.raises(pgjax.InputError) as info:
        call()
    assert str(info.value) == message


# ------------------------------------------------------------------ J and ∇J, exactly


def small_world(seed=0, rewards=(0.0, 0.5, 1.0)):
    """P = 2, V = 3 (end token 1), L = 2: 7 completions; rewards drawn from `rewards`, so
    that several (reward, length) classes occur; ρ not uniform."""
    rng = np.random.default_rng(seed)
    table = rng.choice(rewards, size=(2, 7))
    return exact.sequence_world(
        table, vocab_size=3, max_length=2, end_token=1, prompt_probs=[0.3, 0.7]
    )


def numpy_objective(world, theta):
    """Σ_p ρ(p) Σ_c Π_t softmax(θ[p, prefix])[c_t] R(p, c), by itertools and a dict of
    prefixes (shortest first, then in itertools' order)."""
    theta = np.asarray(theta, np.float64)
    sizes = (world.vocab_size, world.max_length, world.end_token)
    strings = numpy_completions(*sizes)
    symbols = [v for v in range(world.vocab_size) if v != world.end_token]
    prefixes = {
        body: i
        for i, body in enumerate(
            b for m in range(world.max_length) for b in itertools.product(symbols, repeat=m)
        )
    }
    total = 0.0
    for p in range(world.num_prompts):
        for c, tokens in enumerate(strings):
            prob = 1.0
            for t, token in enumerate(tokens):
                logits = theta[p, prefixes[tokens[:t]]]
                prob *= np.exp(logits[token]) / np.exp(logits).sum()
            total += float(world.prompt_probs[p]) * prob * float(world.rewards[p, c])
    return total


def test_objective_and_gradient_match_numpy_and_finite_differences():
    with jax.enable_x64(True):
        world = small_world()
        world = exact.sequence_world(
            np.asarray(world.rewards, np.float64),
            vocab_size=3,
            max_length=2,
            end_token=1,
            prompt_probs=np.array([0.3, 0.7]),
        )
        theta = np.random.default_rng(1).normal(size=(2, world.num_prefixes, 3))
        np.testing.assert_allclose(
            exact.sequence_objective(world, theta), numpy_objective(world, theta), rtol=1e-12
        )
        gradient = np.asarray(exact.sequence_gradient(world, theta))
        step = 1e-6
        for index in np.ndindex(theta.shape):
            bump = np.zeros_like(theta)
            bump[index] = step
            difference = (
                numpy_objective(world, theta + bump) - numpy_objective(world, theta - bump)
            ) / (2 * step)
            np.testing.assert_allclose(gradient[index], difference, atol=1e-8)
        log_probs = exact.sequence_log_probs(world, theta)
        np.testing.assert_allclose(np.exp(log_probs.sum(-1)).sum(-1), 1.0, rtol=1e-12)


def test_objective_is_the_same_eagerly_under_jit_and_vmap():
    world = EASY_HARD
    thetas = jax.random.normal(jax.random.key(0), (3, 2, 7, 3))
    eager = np.array([exact.sequence_objective(world, theta) for theta in thetas])
    np.testing.assert_allclose(jax.jit(exact.sequence_objective)(world, thetas[0]), eager[0])
    batched = jax.vmap(exact.sequence_objective, in_axes=(None, 0))(world, thetas)
    np.testing.assert_allclose(batched, eager, rtol=1e-6)
    # uniform policy: easy 2/3, hard 1/9
    np.testing.assert_allclose(
        exact.sequence_objective(world, jnp.zeros((2, 7, 3))), (2 / 3 + 1 / 9) / 2, rtol=1e-6
    )


# ------------------------------------------------- group estimators' exact moments

# Plain transcriptions of the group losses (written here from their papers, to check the
# exact moments' formula against brute force independently of pgjax.estimators).


def reference_loss(baseline, scale, aggregation, max_length):
    def loss(log_probs, rewards, mask):
        size = rewards.shape[0]
        if baseline == "mean":
            advantages = rewards - jnp.mean(rewards)
        elif baseline == "leave_one_out":
            advantages = rewards - (jnp.sum(rewards) - rewards) / (size - 1)
        else:
            advantages = rewards
        if scale == "group_std":
            advantages = advantages / (jnp.std(rewards) + 1e-6)
        terms = log_probs * jax.lax.stop_gradient(advantages)[:, None] * mask
        if aggregation == "sequence_mean":
            return -jnp.mean(terms.sum(1) / mask.sum(1))
        if aggregation == "token_mean":
            return -terms.sum() / mask.sum()
        if aggregation == "constant":
            return -terms.sum() / (size * max_length)
        return -jnp.mean(terms.sum(1))  # sequence_sum

    return loss


REFERENCE_LOSSES = {
    "grpo": ("mean", "group_std", "sequence_mean"),
    "rloo_dapo": ("leave_one_out", "group_std", "token_mean"),
}
# one function object per loss: the exact moments compile a loss once and reuse it
LOSSES = {name: reference_loss(*options, 2) for name, options in REFERENCE_LOSSES.items()}


def float64_small_world():
    world = small_world()
    return exact.sequence_world(
        np.asarray(world.rewards, np.float64),
        vocab_size=3,
        max_length=2,
        end_token=1,
        prompt_probs=np.array([0.3, 0.7]),
    )


def brute_force_moments(world, theta, loss, group_size):
    """E[ĝ] and E‖ĝ‖² by enumerating every prompt and every G-tuple of completions."""
    tuples = jnp.asarray(list(itertools.product(range(world.num_completions), repeat=group_size)))
    log_probs = exact.sequence_log_probs(world, theta).sum(-1)
    mean, second = 0.0, 0.0
    for p in range(world.num_prompts):
        groups = exact.SequenceGroups(jnp.full(len(tuples), p), tuples)
        estimates = exact.group_gradient_estimates(world, theta, loss, groups)
        weights = world.prompt_probs[p] * jnp.exp(log_probs[p][tuples].sum(1))
        mean = mean + jnp.einsum("r,rpnv->pnv", weights, estimates)
        second = second + weights @ jnp.sum(estimates**2, axis=(1, 2, 3))
    return mean, second


# G = 2 (no other sequence besides a pair) and G = 3 with DAPO's batch token mean, whose
# weights depend on the other completions' lengths too
@pytest.mark.parametrize(("name", "group_size"), [("grpo", 2), ("rloo_dapo", 3)])
def test_exact_moments_are_those_of_every_group_enumerated(name, group_size):
    with jax.enable_x64(True):
        world = float64_small_world()
        theta = jnp.asarray(np.random.default_rng(2).normal(size=(2, 3, 3)))
        loss = LOSSES[name]
        moments = exact.group_gradient_moments(world, theta, loss, group_size=group_size)
        mean, second = brute_force_moments(world, theta, loss, group_size)
        np.testing.assert_allclose(moments.mean, mean, atol=1e-13)
        np.testing.assert_allclose(moments.second_moment, second, rtol=1e-11)
        np.testing.assert_allclose(moments.covariance_trace, second - jnp.sum(mean**2), rtol=1e-10)
        np.testing.assert_allclose(
            exact.group_expected_gradient(world, theta, loss, group_size=group_size),
            moments.mean,
            rtol=1e-13,
        )


# ------------------------------------- the estimators of pgjax.estimators, exactly

GROUP_SIZE = 4
NUM_GROUPS = 4096
# Bonferroni over every estimator and component of the Monte Carlo comparison: a
# two-sided z bound whose family-wise false-alarm rate is 1e-3
FAMILY_ALPHA = 1e-3


def float64_world(world):
    return exact.sequence_world(
        np.asarray(world.rewards, np.float64),
        vocab_size=world.vocab_size,
        max_length=world.max_length,
        end_token=world.end_token,
        prompt_probs=np.asarray(world.prompt_probs, np.float64),
    )


@pytest.fixture(scope="module")
def at_random_theta():
    """Every estimator's exact moments at G = 4, on the easy-hard world at a random θ."""
    with jax.enable_x64(True):
        world = float64_world(EASY_HARD)
        theta = 0.5 * jax.random.normal(jax.random.key(3), (2, 7, 3), jnp.float64)
        losses = {name: sequences.group_loss(name, world.max_length) for name in sequences.names()}
        moments = {
            name: exact.group_gradient_moments(world, theta, loss, group_size=GROUP_SIZE)
            for name, loss in losses.items()
        }
        yield world, theta, losses, moments, exact.sequence_gradient(world, theta)


def test_the_mean_baseline_shrinks_by_one_over_g_and_rloo_is_unbiased(at_random_theta):
    world, theta, losses, moments, gradient = at_random_theta
    with jax.enable_x64(True):
        np.testing.assert_allclose(
            moments["mean_baseline"].mean, (1 - 1 / GROUP_SIZE) * gradient, atol=1e-15
        )
        np.testing.assert_allclose(moments["rloo"].mean, gradient, atol=1e-15)
        np.testing.assert_allclose(moments["no_baseline"].mean, gradient, atol=1e-15)
        sixteen = exact.group_expected_gradient(
            world, theta, losses["mean_baseline"], group_size=16
        )
        np.testing.assert_allclose(sixteen, (1 - 1 / 16) * gradient, atol=1e-15)


def test_every_estimators_monte_carlo_mean_is_its_exact_mean(at_random_theta):
    world, theta, losses, moments, _ = at_random_theta
    names = sorted(losses)
    with jax.enable_x64(True):
        groups = exact.sample_groups(
            jax.random.key(4), world, theta, num_groups=NUM_GROUPS, group_size=GROUP_SIZE
        )
        # all estimators' estimates in one program (the groups an argument: as constants
        # XLA would fold the gradients' scatters while compiling)
        estimates = jax.jit(
            lambda th, sampled: jnp.stack(
                [exact.group_gradient_estimates(world, th, losses[n], sampled) for n in names]
            )
        )(theta, groups).reshape(len(names), NUM_GROUPS, -1)
    means = np.asarray(estimates.mean(axis=1))
    errors = np.asarray(estimates.std(axis=1, ddof=1)) / np.sqrt(NUM_GROUPS)
    exact_means = np.stack([np.asarray(moments[n].mean).reshape(-1) for n in names])
    bound = statistics.NormalDist().inv_cdf(1 - FAMILY_ALPHA / (2 * exact_means.size))
    z = np.abs(means - exact_means) / np.maximum(errors, 1e-12)
    assert z.max() < bound, (names[int(np.argmax(z.max(axis=1)))], z.max(), bound)
    # the exact tr Cov against the sample's: the mean over groups of ‖ĝ − ḡ‖², whose
    # standard error is their spread / √B (Bonferroni over the estimators)
    squares = np.asarray(jnp.sum((estimates - estimates.mean(1, keepdims=True)) ** 2, -1))
    traces = squares.sum(axis=1) / (NUM_GROUPS - 1)
    trace_errors = squares.std(axis=1, ddof=1) / np.sqrt(NUM_GROUPS)
    exact_traces = np.array([float(moments[n].covariance_trace) for n in names])
    trace_bound = statistics.NormalDist().inv_cdf(1 - FAMILY_ALPHA / (2 * len(names)))
    assert np.all(np.abs(traces - exact_traces) < trace_bound * trace_errors), (
        traces,
        exact_traces,
    )


def test_grpo_is_not_parallel_to_the_gradient_where_prompts_differ(at_random_theta):
    """At θ = 0 of the easy-hard world GRPO's expectation turns from ∇J by 19.4° (cos
    0.9433, norm ratio 0.8694 at G = 4). Two causes: the length normalisation turns each
    prompt's part (19.3° alone, at any G), and the std weighs the prompts unequally: with
    binary rewards the std alone (sequence sums) is parallel to ∇J within each prompt,
    yet at G = 16 it scales the hard prompt's part by 2.773 and the easy one's by 2.040,
    and the whole turns by 7.4°."""
    world, _, losses, _, _ = at_random_theta
    with jax.enable_x64(True):
        theta = jnp.zeros((2, 7, 3), jnp.float64)
        gradient = np.asarray(exact.sequence_gradient(world, theta)).reshape(-1)
        grpo = exact.group_expected_gradient(world, theta, losses["grpo"], group_size=GROUP_SIZE)
        grpo = np.asarray(grpo).reshape(-1)
        cosine = grpo @ gradient / np.linalg.norm(grpo) / np.linalg.norm(gradient)
        ratio = np.linalg.norm(grpo) / np.linalg.norm(gradient)
        np.testing.assert_allclose([cosine, ratio], [0.9433, 0.8694], atol=1e-4)
        assert np.degrees(np.arccos(cosine)) > 19.0

        def std_only(log_probs, rewards, mask):
            advantages = pgjax.group_advantages(rewards, baseline="mean", scale="group_std")
            return pgjax.sequence_policy_gradient_loss(
                log_probs, advantages, mask=mask, aggregation="sequence_sum"
            )

        scaled = exact.group_expected_gradient(world, theta, std_only, group_size=16)
        gradient = gradient.reshape(scaled.shape)
        for p in range(2):  # parallel within each prompt
            np.testing.assert_allclose(
                scaled[p] / np.linalg.norm(scaled[p]),
                gradient[p] / np.linalg.norm(gradient[p]),
                atol=1e-12,
            )
        ratios = [np.linalg.norm(scaled[p]) / np.linalg.norm(gradient[p]) for p in range(2)]
        np.testing.assert_allclose(ratios, [2.0405, 2.7734], atol=1e-4)
        whole = np.sum(scaled * gradient) / np.linalg.norm(scaled) / np.linalg.norm(gradient)
        assert 7.0 < np.degrees(np.arccos(whole)) < 8.0


def test_expected_gradient_is_the_same_eagerly_under_jit_and_vmap():
    with jax.enable_x64(True):
        world = float64_small_world()
        thetas = jax.random.normal(jax.random.key(5), (2, 2, 3, 3), jnp.float64)

        def expected(theta):
            return exact.group_expected_gradient(world, theta, LOSSES["rloo_dapo"], group_size=3)

        eager = np.stack([expected(theta) for theta in thetas])
        np.testing.assert_allclose(jax.jit(expected)(thetas[0]), eager[0], rtol=1e-12)
        np.testing.assert_allclose(jax.vmap(expected)(thetas), eager, rtol=1e-12)


def _kl_loss(log_probs, rewards, mask):
    return jnp.sum(jnp.where(mask, 0.5 * log_probs**2, 0.0)) - jnp.sum(log_probs * rewards[:, None])


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (
            lambda: exact.group_expected_gradient(
                EASY_HARD, jnp.zeros((2, 7, 3)), _kl_loss, group_size=2
            ),
            "pgjax.exact.group_expected_gradient: `loss` has a gradient in `log_probs` that "
            "depends on their values (a KL term, or a ratio to fixed old log-probs?); the exact "
            "moments need an on-policy group loss, old_log_probs = stop_gradient(log_probs)",
        ),
        (
            lambda: exact.group_gradient_moments(
                EASY_HARD, jnp.zeros((2, 7, 3)), lambda lp, r, m: lp, group_size=2
            ),
            "pgjax.exact.group_gradient_moments: `loss` must return a scalar to minimise, got "
            "shape (2, 3)",
        ),
        (
            lambda: exact.group_gradient_moments(
                EASY_HARD, jnp.zeros((2, 7, 3)), lambda lp: lp, group_size=2
            ),
            "pgjax.exact.group_gradient_moments: `loss` must be callable as loss(log_probs [G, "
            "L], rewards [G], mask [G, L]), got a callable of signature (lp)",
        ),
        (
            lambda: exact.group_gradient_moments(
                EASY_HARD, jnp.zeros((2, 7, 3)), _kl_loss, group_size=0
            ),
            "pgjax.exact.group_gradient_moments: `group_size` must be at least 1, got 0",
        ),
        (
            lambda: exact.group_gradient_moments(
                exact.sequence_world(
                    np.arange(30.0).reshape(2, 15), vocab_size=3, max_length=3, end_token=0
                ),
                jnp.zeros((2, 7, 3)),
                _kl_loss,
                group_size=16,
            ),
            # 30 classes (every reward distinct); 30·C(44, 15) + 30²·C(43, 14) = 77438412835680
            "pgjax.exact.group_gradient_moments: `group_size` 16 needs 77438412835680 group "
            "configurations over the world's 30 (reward, length) classes, more than 2097152",
        ),
        (
            lambda: exact.sequence_objective(EASY_HARD, jnp.zeros((2, 6, 3))),
            "pgjax.exact.sequence_objective: `theta` must be θ[p, prefix, v] shaped [P, N, V] "
            "= (2, 7, 3), got (2, 6, 3)",
        ),
        (
            lambda: jax.jit(
                lambda rewards: exact.group_expected_gradient(
                    exact.SequenceWorld(rewards, EASY_HARD.prompt_probs, 3, 3, 0),
                    jnp.zeros((2, 7, 3)),
                    _kl_loss,
                    group_size=2,
                )
            )(EASY_HARD.rewards),
            "pgjax.exact.group_expected_gradient: `world.rewards` must be concrete (its distinct "
            "rewards set the computation's shapes); pass the world from outside jit, or close "
            "over it",
        ),
        (
            lambda: exact.sample_groups(
                jax.random.key(0), EASY_HARD, jnp.zeros((2, 7, 3)), num_groups=0, group_size=2
            ),
            "pgjax.exact.sample_groups: `num_groups` must be at least 1, got 0",
        ),
        (
            lambda: exact.group_gradient_estimates(
                EASY_HARD, jnp.zeros((2, 7, 3)), _kl_loss, (np.zeros(1), np.zeros((1, 2)))
            ),
            "pgjax.exact.group_gradient_estimates: `groups` must be a SequenceGroups, got tuple",
        ),
    ],
)
def test_bad_calls_are_one_line_naming_the_argument(call, message):
    with pytest.raises(pgjax.InputError) as info:
        call()
    assert str(info.value) == message
