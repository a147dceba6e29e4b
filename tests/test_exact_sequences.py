"""pgjax.exact.sequences against plain-numpy enumeration, brute force over groups,
finite differences and Monte Carlo with the group estimators of pgjax.estimators."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import exact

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
    for prompt, tokens, length in [
        (0, [1, 1, 0], 2),  # unfinished: no end token and shorter than L
        (0, [0, 1, 0], 3),  # an end token before the last
        (0, [1, 3, 0], 3),  # a token outside the vocabulary
        (0, [1, 0, 0], 0),  # empty
        (0, [1, 0, 0], 4),  # longer than L
        (2, [1, 0, 0], 2),  # no such prompt
    ]:
        assert np.isnan(jax.jit(world.reward)(prompt, jnp.array(tokens), length))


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
            "vocab_size 9, more than the 65536 an exact world enumerates",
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
