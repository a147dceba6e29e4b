"""An exact sequence world: prompts, completions of tokens, one verifiable reward each.

The setting of group-baseline training of language models (GRPO, Shao et al. 2024; Dr.
GRPO, Liu et al. 2025; RLOO, Kool et al. 2019 and Ahmadian et al. 2024; DAPO, Yu et al.
2025; GSPO, Zheng et al. 2025), small enough that every completion can be enumerated.

**The world** (:class:`SequenceWorld`). P prompts drawn from ρ (``prompt_probs``); a
vocabulary of V tokens, one of them the end token; completions of at most L tokens. A
completion is a string of non-end tokens followed by the end token, or L non-end tokens
(cut at the length limit); its length counts the end token. So the completions are the
strings of 0..L non-end tokens, C = Σ_{m=0}^{L} (V − 1)^m of them, enumerated shortest
first and, within a length, in the base-(V − 1) order of their tokens
(:func:`sequence_completions`). The reward R(p, c) is a table ``rewards[P, C]``
(deterministic, as a verifier's is).

**The policy** is a softmax table per prompt and prefix: θ ``[P, N, V]`` with N =
Σ_{m=0}^{L−1} (V − 1)^m prefixes (the strings that can still be continued, in the
completions' order), π_θ(v | p, prefix) = softmax(θ[p, prefix])_v. Token log-probs
log π(c_t | p, c_<t) of every completion are ``[P, C, L]`` (0 after the completion's end).

**Exact quantities.** J(θ) = Σ_p ρ(p) Σ_c π_θ(c | p) R(p, c) (:func:`sequence_objective`)
and ∇J by autodiff of that finite sum (:func:`sequence_gradient`).

**Group estimators, exactly.** A group estimator is ĝ = −∇_θ loss(ℓ, r, m) on one group:
p ~ ρ, then G completions drawn independently from π_θ(· | p), with any pgjax group loss
(:func:`pgjax.group_advantages` with any baseline and scale, then
:func:`pgjax.sequence_policy_gradient_loss` with any aggregation, or the on-policy
:func:`pgjax.clipped_sequence_loss`). :func:`group_gradient_moments` gives E[ĝ] and
E‖ĝ‖² without enumerating the C^G groups: by exchangeability (proof in
:func:`group_expected_gradient`) E[ĝ | p] = G·E[u₁ | p], where completion 1's weight
depends on the others only through the multiset of their (reward, length) classes, which
is multinomial; E‖ĝ‖² = G E‖u₁‖² + G(G − 1) E[u₁·u₂] likewise over pairs. A completion's
token scores are orthogonal (each token is drawn at its own prefix), so E‖u₁‖² needs no
pair of positions. For G = 16 on :func:`easy_hard_sequence_world` (6 classes) that is
93,024 + 418,608 evaluations of the loss instead of 15¹⁶.

What it shows (tests/test_exact_sequences.py, benchmarks/README.md): the group mean
including oneself gives exactly (1 − 1/G)∇J, the leave-one-out mean (RLOO) and no
baseline exactly ∇J; GRPO (group std, each completion's token mean) is not parallel to
∇J where prompts differ — at θ = 0 of the easy-hard world its expectation is 19.4° off
∇J (cos 0.9433, norm ratio 0.8694 at G = 4; 21.0° at G = 16): the length normalisation
turns each prompt's part, and the std weighs the two prompts unequally (alone, with
sequence sums, it is parallel within each prompt but scales the hard one's part by 2.77
and the easy one's by 2.04 at G = 16).

:func:`sample_groups` and :func:`group_gradient_estimates` draw groups and their
estimates, for Monte Carlo checks of the exact moments.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import weakref
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from pgjax.estimators import InputError, checks

__all__ = [
    "MAX_GROUP_CONFIGURATIONS",
    "Completions",
    "GroupGradientMoments",
    "SequenceGroups",
    "SequenceWorld",
    "easy_hard_sequence_world",
    "group_expected_gradient",
    "group_gradient_estimates",
    "group_gradient_moments",
    "random_sequence_world",
    "sample_groups",
    "sequence_completions",
    "sequence_gradient",
    "sequence_log_probs",
    "sequence_objective",
    "sequence_world",
]

# A world is enumerated whole (completions × prompts, and groups of them): beyond this
# many completions that stops being cheap, and a larger world is a mistake, not a study.
MAX_COMPLETIONS = 1 << 16


def _error(fn: str, arg: str | None, problem: str) -> InputError:
    return InputError(f"pgjax.exact.{fn}", arg, problem)


def _num_strings(base: int, max_length: int) -> int:
    """Σ_{m=0}^{max_length} base^m: the strings of at most `max_length` symbols."""
    return sum(base**m for m in range(max_length + 1))


def _enumerable(vocab_size: int, max_length: int, fn: str, arg: str) -> int:
    """The number of completions of a world, refused (naming `arg`) beyond MAX_COMPLETIONS."""
    count = _num_strings(vocab_size - 1, max_length)
    if count > MAX_COMPLETIONS:
        raise _error(
            fn,
            arg,
            f"gives {count} completions with vocab_size {vocab_size}, more than the "
            f"{MAX_COMPLETIONS} an exact world enumerates; shorten it or use fewer tokens",
        )
    return count


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["rewards", "prompt_probs"],
    meta_fields=["vocab_size", "max_length", "end_token"],
)
@dataclasses.dataclass(frozen=True)
class SequenceWorld:
    """P prompts, V tokens (one the end token), completions of at most L tokens.

    A pytree (its tables are leaves, its sizes static), so ``jit`` and ``vmap`` take it.
    Build one with :func:`sequence_world` (checked), :func:`easy_hard_sequence_world`
    or :func:`random_sequence_world`.

    Attributes:
      rewards: ``[P, C]`` R(p, c), completions in the order of
        :func:`sequence_completions`.
      prompt_probs: ``[P]`` ρ(p), the distribution prompts are drawn from.
      vocab_size: V ≥ 2, token ids 0..V − 1.
      max_length: L ≥ 1, the most tokens a completion has (its end token included).
      end_token: the id in [0, V) that ends a completion.
    """

    rewards: jax.Array
    prompt_probs: jax.Array
    vocab_size: int
    max_length: int
    end_token: int

    @property
    def num_prompts(self) -> int:
        """P."""
        return int(self.rewards.shape[0])

    @property
    def num_completions(self) -> int:
        """C = Σ_{m=0}^{L} (V − 1)^m."""
        return _num_strings(self.vocab_size - 1, self.max_length)

    @property
    def num_prefixes(self) -> int:
        """N = Σ_{m=0}^{L−1} (V − 1)^m, the policy table's second axis."""
        return _num_strings(self.vocab_size - 1, self.max_length - 1)

    def completion_index(self, tokens: jax.Array, length: jax.Array) -> jax.Array:
        """The index c of the completion ``tokens[:length]``, −1 where it is not one.

        Jittable and vmappable. ``tokens`` int ``[L]`` (entries from ``length`` on are
        ignored), ``length`` an int scalar. A completion is finished: its last token is
        the end token, or it has L tokens; no end token comes before its last.
        """
        return _completion_index(self, jnp.asarray(tokens), jnp.asarray(length))

    def reward(self, prompt: jax.Array, tokens: jax.Array, length: jax.Array) -> jax.Array:
        """R(prompt, ``tokens[:length]``), a float scalar; NaN for a prompt out of range
        or tokens that are not a finished completion (see :meth:`completion_index`).

        Jittable and vmappable (vmap it over a batch of prompts, tokens ``[*, L]`` and
        lengths): what a token-generation environment calls when an episode ends.
        """
        return _reward(self, jnp.asarray(prompt), jnp.asarray(tokens), jnp.asarray(length))


@jax.jit
def _completion_index(world: SequenceWorld, tokens: jax.Array, length: jax.Array) -> jax.Array:
    base = world.vocab_size - 1
    positions = jnp.arange(world.max_length)
    valid_token = (tokens >= 0) & (tokens < world.vocab_size)
    is_end = tokens == world.end_token
    last = jnp.take(is_end, jnp.clip(length - 1, 0, world.max_length - 1))
    ended = (length >= 1) & last
    num_symbols = jnp.where(ended, length - 1, length)
    inside = positions < num_symbols
    digits = jnp.where(tokens > world.end_token, tokens - 1, tokens)
    index = jnp.zeros((), jnp.int32)
    for t in range(world.max_length):  # Horner's rule over the first num_symbols tokens
        index = jnp.where(inside[t], index * base + digits[t], index)
    offsets = np.asarray(
        [_num_strings(base, m - 1) if m else 0 for m in range(world.max_length + 1)], np.int32
    )
    index = index + jnp.asarray(offsets)[jnp.clip(num_symbols, 0, world.max_length)]
    finished = ended | (length == world.max_length)
    well_formed = jnp.all(jnp.where(positions < length, valid_token, True)) & ~jnp.any(
        inside & is_end
    )
    ok = (length >= 1) & (length <= world.max_length) & finished & well_formed
    return jnp.where(ok, index, -1)


@jax.jit
def _reward(
    world: SequenceWorld, prompt: jax.Array, tokens: jax.Array, length: jax.Array
) -> jax.Array:
    index = _completion_index(world, tokens, length)
    ok = (index >= 0) & (prompt >= 0) & (prompt < world.num_prompts)
    value = world.rewards[jnp.clip(prompt, 0, world.num_prompts - 1), jnp.maximum(index, 0)]
    return jnp.where(ok, value, jnp.nan)


class Completions(NamedTuple):
    """Every completion of a world, in its order (numpy arrays, static).

    Attributes:
      tokens: int ``[C, L]``, the end token after a completion's end (padding).
      mask: bool ``[C, L]``, the completion's own tokens.
      lengths: int ``[C]``, tokens per completion (its end token included).
      prefixes: int ``[C, L]``, the prefix index (θ's second axis) each token is drawn
        at; 0 on padding.
    """

    tokens: np.ndarray
    mask: np.ndarray
    lengths: np.ndarray
    prefixes: np.ndarray


@functools.lru_cache(maxsize=32)
def _enumerate(vocab_size: int, max_length: int, end_token: int) -> Completions:
    base = vocab_size - 1
    symbols = [v for v in range(vocab_size) if v != end_token]
    strings: list[tuple[int, ...]] = [()]
    for m in range(1, max_length + 1):
        strings += [tuple(int(d) for d in np.unravel_index(i, (base,) * m)) for i in range(base**m)]
    prefix_index = {s: i for i, s in enumerate(strings) if len(s) < max_length}
    count = len(strings)
    tokens = np.full((count, max_length), end_token, np.int32)
    mask = np.zeros((count, max_length), bool)
    prefixes = np.zeros((count, max_length), np.int32)
    lengths = np.zeros(count, np.int32)
    for c, digits in enumerate(strings):
        length = min(len(digits) + 1, max_length)
        tokens[c, : len(digits)] = [symbols[d] for d in digits]
        mask[c, :length] = True
        lengths[c] = length
        prefixes[c, :length] = [prefix_index[digits[:t]] for t in range(length)]
    for array in (tokens, mask, lengths, prefixes):
        array.flags.writeable = False
    return Completions(tokens, mask, lengths, prefixes)


def sequence_completions(world: SequenceWorld) -> Completions:
    """Every completion of `world`: tokens, mask, lengths and prefix indices (numpy).

    Completion c is the c-th string of non-end tokens (shortest first, then in the
    base-(V − 1) order of its tokens, the non-end ids in increasing order), followed by
    the end token when it is shorter than L.
    """
    world = _checked_world(world, "sequence_completions")
    return _enumerate(world.vocab_size, world.max_length, world.end_token)


# ----------------------------------------------------------------------------- checks


def _static_int(x: Any, fn: str, arg: str, low: int) -> int:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
        raise _error(fn, arg, f"must be a Python int, got {x!r}")
    if x < low:
        raise _error(fn, arg, f"must be at least {low}, got {x}")
    return int(x)


def _checked_world(world: Any, fn: str) -> SequenceWorld:
    """`world` with its sizes and table shapes checked (values where concrete)."""
    if not isinstance(world, SequenceWorld):
        raise _error(fn, "world", f"must be a SequenceWorld, got {type(world).__name__}")
    vocab_size = _static_int(world.vocab_size, fn, "world.vocab_size", 2)
    max_length = _static_int(world.max_length, fn, "world.max_length", 1)
    end_token = _static_int(world.end_token, fn, "world.end_token", 0)
    if end_token >= vocab_size:
        raise _error(fn, "world.end_token", f"must lie in [0, {vocab_size}), got {end_token}")
    count = _enumerable(vocab_size, max_length, fn, "world.max_length")
    rewards = checks.float_array(world.rewards, f"pgjax.exact.{fn}", "world.rewards")
    if rewards.ndim != 2 or rewards.shape[1] != count or rewards.shape[0] < 1:
        raise _error(
            fn,
            "world.rewards",
            f"must be R[p, c] shaped [P, C = {count}] (C the completions), got "
            f"{tuple(rewards.shape)}",
        )
    probs = checks.float_array(world.prompt_probs, f"pgjax.exact.{fn}", "world.prompt_probs")
    if tuple(probs.shape) != (rewards.shape[0],):
        raise _error(
            fn,
            "world.prompt_probs",
            f"must be ρ[p] shaped [P] = ({rewards.shape[0]},), got {tuple(probs.shape)}",
        )
    concrete = checks.concrete_values(probs)
    if concrete is not None and (
        not np.all(np.isfinite(concrete))
        or concrete.min() < 0
        or abs(float(concrete.sum()) - 1.0) > 1e-4
    ):
        raise _error(
            fn, "world.prompt_probs", f"must be a distribution (≥ 0, sum 1), got {concrete}"
        )
    dtype = jnp.result_type(rewards, probs)
    return SequenceWorld(
        rewards.astype(dtype), probs.astype(dtype), vocab_size, max_length, end_token
    )


# ----------------------------------------------------------------------- constructors


def sequence_world(
    rewards: ArrayLike,
    *,
    vocab_size: int,
    max_length: int,
    end_token: int,
    prompt_probs: ArrayLike | None = None,
) -> SequenceWorld:
    """A checked :class:`SequenceWorld`.

    Args:
      rewards: ``[P, C]`` R(p, c), completions in the order of
        :func:`sequence_completions` (C = Σ_{m=0}^{L} (V − 1)^m).
      vocab_size: V ≥ 2.
      max_length: L ≥ 1.
      end_token: the end token's id in [0, V).
      prompt_probs: ``[P]`` ρ; None: uniform.

    Returns:
      The world.

    Raises:
      InputError: a size out of range, a table of the wrong shape, ρ not a distribution.
    """
    table = jnp.asarray(rewards)
    if prompt_probs is None:
        num_prompts = table.shape[0] if table.ndim else 1
        prompt_probs = jnp.full((num_prompts,), 1.0 / num_prompts, jnp.result_type(table, 0.0))
    world = SequenceWorld(table, jnp.asarray(prompt_probs), vocab_size, max_length, end_token)
    return _checked_world(world, "sequence_world")


# Token ids of the hand-designed world.
END, A, B = 0, 1, 2


def easy_hard_sequence_world() -> SequenceWorld:
    """Two prompts that differ: an easy one and a hard one; V = 3, L = 3.

    Tokens: 0 the end token, 1 ("a") and 2 ("b"). Prompt 0 (easy) rewards every
    completion that does not start with "b" (2/3 of the mass under the uniform policy
    θ = 0); prompt 1 (hard) rewards only the short right answer "a<end>" (1/9 at θ = 0),
    so its long completions ("aab", "bbb", … cut at L) are wrong, rewarded 0. ρ uniform.
    """
    completions = _enumerate(3, 3, END)
    first = completions.tokens[:, 0]
    easy = (first != B).astype(np.float32)
    hard = ((first == A) & (completions.lengths == 2)).astype(np.float32)
    return sequence_world(np.stack([easy, hard]), vocab_size=3, max_length=3, end_token=END)


def random_sequence_world(
    key: jax.Array,
    *,
    num_prompts: int,
    vocab_size: int,
    max_length: int,
    success_probability: float = 0.3,
) -> SequenceWorld:
    """Rewards R(p, c) ~ Bernoulli(`success_probability`) independently; end token 0, ρ
    uniform.

    Args:
      key: a PRNG key.
      num_prompts: P ≥ 1.
      vocab_size: V ≥ 2.
      max_length: L ≥ 1.
      success_probability: the chance each (prompt, completion) is rewarded 1.

    Returns:
      The world.
    """
    fn = "random_sequence_world"
    num_prompts = _static_int(num_prompts, fn, "num_prompts", 1)
    vocab_size = _static_int(vocab_size, fn, "vocab_size", 2)
    max_length = _static_int(max_length, fn, "max_length", 1)
    if not 0.0 <= float(success_probability) <= 1.0:
        raise _error(fn, "success_probability", f"must lie in [0, 1], got {success_probability}")
    count = _enumerable(vocab_size, max_length, fn, "max_length")
    rewards = jax.random.bernoulli(key, success_probability, (num_prompts, count))
    return sequence_world(
        rewards.astype(jnp.float32), vocab_size=vocab_size, max_length=max_length, end_token=0
    )


# ---------------------------------------------------------------- policy and objective


def _checked_theta(world: SequenceWorld, theta: Any, fn: str) -> jax.Array:
    theta = checks.float_array(theta, f"pgjax.exact.{fn}", "theta")
    shape = (world.num_prompts, world.num_prefixes, world.vocab_size)
    if tuple(theta.shape) != shape:
        raise _error(
            fn, "theta", f"must be θ[p, prefix, v] shaped [P, N, V] = {shape}, got {theta.shape}"
        )
    return theta


def _static_completions(world: SequenceWorld) -> Completions:
    return _enumerate(world.vocab_size, world.max_length, world.end_token)


@jax.jit
def _log_probs(world: SequenceWorld, theta: jax.Array) -> jax.Array:
    completions = _static_completions(world)
    log_policy = jax.nn.log_softmax(theta, axis=-1)  # [P, N, V]
    per_token = log_policy[:, completions.prefixes, completions.tokens]  # [P, C, L]
    return jnp.where(completions.mask, per_token, 0.0)


@jax.jit
def _objective(world: SequenceWorld, theta: jax.Array) -> jax.Array:
    completion_probs = jnp.exp(jnp.sum(_log_probs(world, theta), axis=-1))  # [P, C]
    return world.prompt_probs @ jnp.sum(completion_probs * world.rewards.astype(theta.dtype), -1)


def sequence_log_probs(world: SequenceWorld, theta: ArrayLike) -> jax.Array:
    """Token log-probs log π_θ(c_t | p, c_<t) of every completion of every prompt.

    Args:
      world: the world.
      theta: ``[P, N, V]`` logits per prompt and prefix.

    Returns:
      ``[P, C, L]``, 0 after each completion's end; log π_θ(c | p) is the sum over L.
    """
    world = _checked_world(world, "sequence_log_probs")
    return _log_probs(world, _checked_theta(world, theta, "sequence_log_probs"))


def sequence_objective(world: SequenceWorld, theta: ArrayLike) -> jax.Array:
    """J(θ) = Σ_p ρ(p) Σ_c π_θ(c | p) R(p, c), the expected reward of one completion."""
    world = _checked_world(world, "sequence_objective")
    return _objective(world, _checked_theta(world, theta, "sequence_objective"))


def sequence_gradient(world: SequenceWorld, theta: ArrayLike) -> jax.Array:
    """∇J(θ) ``[P, N, V]``, by autodiff of the finite sum :func:`sequence_objective`."""
    world = _checked_world(world, "sequence_gradient")
    return _gradient(world, _checked_theta(world, theta, "sequence_gradient"))


_gradient = jax.jit(jax.grad(_objective, argnums=1))


# --------------------------------------------------------- group estimators, exactly
#
# The numbers of (reward, length) classes and of multisets set the shapes, so they are
# found in numpy from the concrete reward table; θ may be traced.

# Groups evaluated per compiled call of the user's loss (bounds the memory it takes).
_CHUNK = 8192
# The most group configurations (classes × multisets) an exact moment enumerates.
MAX_GROUP_CONFIGURATIONS = 1 << 21


class GroupGradientMoments(NamedTuple):
    """The exact first two moments of a group estimator ĝ (one group, prompt p ~ ρ).

    Attributes:
      mean: ``[P, N, V]`` E[ĝ].
      second_moment: E‖ĝ‖², a scalar.
      covariance_trace: tr Cov[ĝ] = E‖ĝ − E ĝ‖² = E‖ĝ‖² − ‖E ĝ‖², a scalar.
    """

    mean: jax.Array
    second_moment: jax.Array
    covariance_trace: jax.Array


class _Classes(NamedTuple):
    """The (reward, length) classes of a world's completions (numpy)."""

    rewards: np.ndarray  # [K]
    lengths: np.ndarray  # [K]
    of: np.ndarray  # [P, C] the class of each prompt's completion


def _classes(world: SequenceWorld, fn: str) -> _Classes:
    table = checks.concrete_values(world.rewards)
    if table is None:
        raise _error(
            fn,
            "world.rewards",
            "must be concrete (its distinct rewards set the computation's shapes); pass "
            "the world from outside jit, or close over it",
        )
    lengths = _static_completions(world).lengths
    pairs = np.stack(np.broadcast_arrays(table, lengths[None, :]), axis=-1).reshape(-1, 2)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return _Classes(unique[:, 0], unique[:, 1].astype(np.int32), inverse.reshape(table.shape))


def _multisets(num_classes: int, size: int) -> np.ndarray:
    """Every multiset of `size` class ids as sorted rows ``[M, size]`` (M = 1 if size = 0)."""
    rows = list(itertools.combinations_with_replacement(range(num_classes), size))
    return np.asarray(rows, np.int32).reshape(len(rows), size)


def _counts(rows: np.ndarray, num_classes: int) -> np.ndarray:
    """``[M, K]`` how often each class is in each multiset row."""
    return (rows[:, :, None] == np.arange(num_classes)).sum(axis=1).astype(np.int32)


# The compiled coefficients of each live loss function: a loss used again (the same
# function object, other worlds or group sizes of the same shapes) is not compiled again;
# an entry goes with its loss (weak keys, and the program holds the loss weakly).
_PROGRAMS: weakref.WeakKeyDictionary[Callable, Callable] = weakref.WeakKeyDictionary()


def _coefficient_program(loss: Callable) -> Callable:
    """``program(level, rewards [R, G], masks [R, G, L]) -> [R, min(G, 2), L]``:
    −∂loss/∂log π of each group's first two sequences at log π = level, vmapped, jitted."""
    held: Callable[[], Callable | None]
    try:
        program = _PROGRAMS.get(loss)
        held = weakref.ref(loss)
    except TypeError:  # a callable that cannot be referenced weakly: compiled per call
        program, held = None, lambda: loss
    if program is not None:
        return program

    def coefficients(level: jax.Array, rewards_row: jax.Array, mask_row: jax.Array) -> jax.Array:
        log_probs = jnp.full(mask_row.shape, level, level.dtype)
        call = held()
        assert call is not None  # traced only while the caller holds the loss
        grad = jax.grad(lambda lp: call(lp, rewards_row, mask_row))(log_probs)
        return -grad[: min(mask_row.shape[0], 2)]

    program = jax.jit(jax.vmap(coefficients, in_axes=(None, 0, 0)))
    if isinstance(held, weakref.ref):
        _PROGRAMS[loss] = program
    return program


def _loss_coefficients(
    loss: Callable, classes: _Classes, groups: np.ndarray, max_length: int, dtype: Any, fn: str
) -> jax.Array:
    """−∂loss/∂log π for the first two sequences of each group of class ids ``[R, G]``.

    Returns ``[R, 2, L]`` (one row when G = 1). The loss is evaluated at log π = 0 and
    checked on the first chunk at log π = −1: an on-policy group loss's gradient in the
    log-probs does not depend on their values (a ratio π/π_old is 1 either way).
    """
    num_rows = groups.shape[0]
    rewards = jnp.asarray(classes.rewards[groups], dtype)
    masks = jnp.asarray(np.arange(max_length) < classes.lengths[groups][..., None])
    batched = _coefficient_program(loss)
    chunk = min(_CHUNK, num_rows)
    pieces = []
    for start in range(0, num_rows, chunk):
        stop = min(start + chunk, num_rows)
        pad = chunk - (stop - start)
        take = np.concatenate([np.arange(start, stop), np.zeros(pad, np.int64)])
        piece = batched(jnp.zeros((), dtype), rewards[take], masks[take])
        if start == 0:
            shifted = batched(-jnp.ones((), dtype), rewards[take], masks[take])
            scale = float(jnp.max(jnp.abs(piece))) + 1.0
            if not np.allclose(piece, shifted, rtol=1e-4, atol=1e-5 * scale):
                raise _error(
                    fn,
                    "loss",
                    "has a gradient in `log_probs` that depends on their values (a KL term, "
                    "or a ratio to fixed old log-probs?); the exact moments need an "
                    "on-policy group loss, old_log_probs = stop_gradient(log_probs)",
                )
        pieces.append(piece[: stop - start])
    return jnp.concatenate(pieces)


def _check_loss(loss: Any, world: SequenceWorld, group_size: int, dtype: Any, fn: str) -> None:
    checks.callable_taking(
        loss, 3, f"pgjax.exact.{fn}", "loss", "loss(log_probs [G, L], rewards [G], mask [G, L])"
    )
    shape = jax.eval_shape(
        loss,
        jax.ShapeDtypeStruct((group_size, world.max_length), dtype),
        jax.ShapeDtypeStruct((group_size,), dtype),
        jax.ShapeDtypeStruct((group_size, world.max_length), jnp.bool_),
    ).shape
    if shape != ():
        raise _error(fn, "loss", f"must return a scalar to minimise, got shape {shape}")


@functools.partial(jax.jit, static_argnames=("group_size", "second"))
def _moments(
    world: SequenceWorld,
    theta: jax.Array,
    class_of: jax.Array,
    single_counts: jax.Array,
    single_coefficients: jax.Array,
    pair_counts: jax.Array,
    pair_coefficients: jax.Array,
    *,
    group_size: int,
    second: bool,
) -> GroupGradientMoments:
    completions = _static_completions(world)
    num_prompts, num_prefixes, vocab = theta.shape
    num_classes = single_coefficients.shape[0]
    length = world.max_length
    log_probs = _log_probs(world, theta)
    probs = jnp.exp(jnp.sum(log_probs, axis=-1))  # π(c | p) [P, C]
    policy = jax.nn.softmax(theta, axis=-1)
    scores = (
        jax.nn.one_hot(completions.tokens, vocab, dtype=theta.dtype)
        - policy[:, completions.prefixes]
    )  # ∇_θ[p, prefix] log π(c_t | p, c_<t) = e_{c_t} − π(· | p, prefix), [P, C, L, V]
    scores = jnp.where(completions.mask[..., None], scores, 0.0)
    # v[p, k, t] = Σ_{c of class k} π(c | p) ∇ log π(c_t | p, c_<t), in θ[p]'s [N, V]
    segments = (class_of[:, :, None] * length + np.arange(length)) * num_prefixes
    segments = segments + completions.prefixes
    weighted = (probs[:, :, None, None] * scores).reshape(num_prompts, -1, vocab)
    class_scores = jax.vmap(
        lambda data, ids: jax.ops.segment_sum(data, ids, num_classes * length * num_prefixes)
    )(weighted, segments.reshape(num_prompts, -1))
    class_scores = class_scores.reshape(num_prompts, num_classes, length, num_prefixes, vocab)
    # q[p, k] = Pr(a completion of p is of class k)
    class_probs = jnp.einsum("pc,pck->pk", probs, jax.nn.one_hot(class_of, num_classes))

    def multinomial(counts: jax.Array) -> jax.Array:
        """[P, M] Pr(the others' classes are the multiset) = n!/Π m_k! Π q_k^{m_k}."""
        size = jnp.sum(counts[0])
        log_coefficient = jax.scipy.special.gammaln(size + 1.0) - jnp.sum(
            jax.scipy.special.gammaln(counts + 1.0), axis=-1
        )
        log_p = jnp.sum(jax.scipy.special.xlogy(counts[None], class_probs[:, None]), axis=-1)
        return jnp.exp(log_coefficient[None] + log_p)

    single_probs = multinomial(single_counts.astype(theta.dtype))  # [P, M]
    first = single_coefficients[:, :, 0]  # [K, M, L]
    expected_first = jnp.einsum("pm,kmt->pkt", single_probs, first)
    mean = group_size * jnp.einsum("pkt,pktnv->pnv", expected_first, class_scores)
    mean = world.prompt_probs[:, None, None].astype(theta.dtype) * mean
    if not second:
        nan = jnp.full((), jnp.nan, theta.dtype)
        return GroupGradientMoments(mean, nan, nan)
    # E‖u₁‖²: a completion's tokens are drawn at distinct prefixes, so their scores are
    # orthogonal and ‖Σ_t w_t ∇ℓ_t‖² = Σ_t w_t² ‖∇ℓ_t‖²
    expected_square = jnp.einsum("pm,kmt->pkt", single_probs, first**2)
    square_norms = jnp.sum(scores**2, axis=-1)  # [P, C, L]
    own = jnp.einsum(
        "pc,pct,pct->p",
        probs,
        square_norms,
        expected_square[jnp.arange(num_prompts)[:, None], class_of],
    )
    total = group_size * own
    if group_size > 1:
        pair_probs = multinomial(pair_counts.astype(theta.dtype))  # [P, M'']
        products = jnp.einsum(
            "abmt,abms->abmts", pair_coefficients[..., 0, :], pair_coefficients[..., 1, :]
        )
        expected_products = jnp.einsum("pm,abmts->pabts", pair_probs, products)
        gram = jnp.einsum("patnv,pbsnv->pabts", class_scores, class_scores)
        cross = jnp.einsum("pabts,pabts->p", expected_products, gram)
        total = total + group_size * (group_size - 1) * cross
    second_moment = world.prompt_probs.astype(theta.dtype) @ total
    return GroupGradientMoments(mean, second_moment, second_moment - jnp.sum(mean**2))


def _group_moments(
    world: SequenceWorld, theta: Any, loss: Any, group_size: Any, second: bool, fn: str
) -> GroupGradientMoments:
    world = _checked_world(world, fn)
    theta = _checked_theta(world, theta, fn)
    group_size = checks.positive_int(group_size, f"pgjax.exact.{fn}", "group_size")
    _check_loss(loss, world, group_size, theta.dtype, fn)
    classes = _classes(world, fn)
    num_classes = len(classes.rewards)
    # counted before any is enumerated: C(n + K − 1, K − 1) multisets of n among K
    num_singles = math.comb(group_size - 1 + num_classes - 1, num_classes - 1)
    num_pairs = math.comb(max(group_size - 2, 0) + num_classes - 1, num_classes - 1)
    configurations = num_classes * num_singles + (
        num_classes**2 * num_pairs if second and group_size > 1 else 0
    )
    if configurations > MAX_GROUP_CONFIGURATIONS:
        raise _error(
            fn,
            "group_size",
            f"{group_size} needs {configurations} group configurations over the world's "
            f"{num_classes} (reward, length) classes, more than {MAX_GROUP_CONFIGURATIONS}",
        )
    singles = _multisets(num_classes, group_size - 1)
    pairs = _multisets(num_classes, max(group_size - 2, 0))
    ids = np.arange(num_classes)
    groups = [
        np.concatenate(
            [np.repeat(ids, len(singles))[:, None], np.tile(singles, (num_classes, 1))], axis=1
        )
    ]
    with_pairs = second and group_size > 1
    if with_pairs:
        heads = np.stack(np.meshgrid(ids, ids, indexing="ij"), axis=-1).reshape(-1, 2)
        groups.append(
            np.concatenate(
                [np.repeat(heads, len(pairs), axis=0), np.tile(pairs, (len(heads), 1))], axis=1
            )
        )
    # one evaluation of the loss for both kinds of configuration: one program to compile.
    # The coefficients do not depend on θ: computed now even under an outer jit or vmap.
    with jax.ensure_compile_time_eval():
        coefficients = _loss_coefficients(
            loss, classes, np.concatenate(groups), world.max_length, theta.dtype, fn
        )
    single = coefficients[: num_classes * num_singles].reshape(
        num_classes, len(singles), -1, world.max_length
    )
    if with_pairs:
        pair = coefficients[num_classes * num_singles :].reshape(
            num_classes, num_classes, len(pairs), 2, world.max_length
        )
    else:
        pair = jnp.zeros((num_classes, num_classes, 1, 2, world.max_length), theta.dtype)
    return _moments(
        world,
        theta,
        jnp.asarray(classes.of),
        jnp.asarray(_counts(singles, num_classes)),
        single,
        jnp.asarray(_counts(pairs, num_classes)),
        pair,
        group_size=group_size,
        second=second,
    )


def group_gradient_moments(
    world: SequenceWorld, theta: ArrayLike, loss: Callable, *, group_size: int
) -> GroupGradientMoments:
    """The exact mean and second moment of the group estimator of `loss` with G = `group_size`.

    See :func:`group_expected_gradient` for the estimator and the proof of the mean's
    formula; the second moment follows the same way (module docstring). The trace is a
    difference of moments, E‖ĝ‖² − ‖E ĝ‖²: compute it in float64 (``jax.enable_x64``, as
    :func:`pgjax.variance.sequences.compare` does) where the variance is small against
    the mean.

    Args:
      world: the world (its reward table concrete).
      theta: ``[P, N, V]``.
      loss: ``loss(log_probs [G, L], rewards [G], mask [G, L]) -> scalar`` to minimise.
      group_size: G ≥ 1, static.

    Returns:
      A :class:`GroupGradientMoments`.

    Raises:
      InputError: a bad world, θ or G; a `loss` that is not such a callable, or whose
        gradient in the log-probs depends on their values; too many configurations.
    """
    return _group_moments(world, theta, loss, group_size, True, "group_gradient_moments")


def group_expected_gradient(
    world: SequenceWorld, theta: ArrayLike, loss: Callable, *, group_size: int
) -> jax.Array:
    """E[ĝ] ``[P, N, V]``, the exact expectation of a group estimator for G = `group_size`.

    The estimator: draw p ~ ρ and c_1..c_G ~ π_θ(· | p) independently; ĝ = −∇_θ loss(ℓ,
    r, m) with ℓ ``[G, L]`` the completions' token log-probs, r their rewards, m their
    masks. ``loss`` is a pgjax group loss, e.g. GRPO's ::

        lambda lp, r, m: pgjax.sequence_policy_gradient_loss(
            lp, pgjax.group_advantages(r, baseline="mean", scale="group_std"),
            mask=m, aggregation="sequence_mean")

    (on-policy clipped losses too, with old_log_probs = stop_gradient(lp)).

    The formula. Write wᵢₜ = −∂loss/∂ℓᵢₜ, so ĝ = Σᵢ uᵢ with uᵢ = Σₜ wᵢₜ ∇ℓᵢₜ. Assume
    (a) wᵢ does not depend on the log-probs' values (on-policy: a ratio π/π_old is 1
    whatever π; checked), and (b) the loss treats the group's sequences alike: permuting
    them permutes the wᵢ (true of every group advantage and aggregation). By (a) and
    (b), wᵢ is a function of cᵢ's (reward, length) class and of the *multiset* of the
    others' classes, the same function for every i: wᵢ = w(kᵢ; M₋ᵢ). Given p the cᵢ are
    i.i.d., so the pairs (cᵢ, M₋ᵢ) are identically distributed and

        E[ĝ | p] = Σᵢ E[uᵢ | p] = G·E[u₁ | p]
                 = G Σ_c π(c|p) Σ_M Mult(M; G − 1, q_p) Σₜ w(k(c); M)ₜ ∇ℓ_{c,t},

    where M ranges over the multisets of G − 1 classes and q_p(k) = Σ_{c of class k}
    π(c|p) (c₁ is independent of the others, whose classes are i.i.d. draws from q_p).
    Then E[ĝ] = Σ_p ρ(p) E[ĝ | p]. This costs K·C(G + K − 2, K − 1) evaluations of the
    loss (K classes) instead of C^G; the second moment E‖ĝ‖² = G E‖u₁‖² + G(G − 1)
    E[u₁·u₂] likewise, over (c₁, c₂) and the multiset of the G − 2 others.

    tests/test_exact_sequences.py checks both against enumerating every G-tuple.

    Args:
      world: the world (its reward table concrete).
      theta: ``[P, N, V]``.
      loss: ``loss(log_probs [G, L], rewards [G], mask [G, L]) -> scalar`` to minimise.
      group_size: G ≥ 1, static.

    Returns:
      ``[P, N, V]`` E[ĝ].

    Raises:
      InputError: as :func:`group_gradient_moments`.
    """
    return _group_moments(world, theta, loss, group_size, False, "group_expected_gradient").mean


# ------------------------------------------------------------ sampled groups, to check


class SequenceGroups(NamedTuple):
    """B groups of G completions: ``prompts`` int ``[B]``, ``completions`` int ``[B, G]``
    (indices into :func:`sequence_completions`)."""

    prompts: jax.Array
    completions: jax.Array


@functools.partial(jax.jit, static_argnames=("num_groups", "group_size"))
def _sample_groups(
    key: jax.Array, world: SequenceWorld, theta: jax.Array, num_groups: int, group_size: int
) -> SequenceGroups:
    prompt_key, completion_key = jax.random.split(key)
    prompts = jax.random.categorical(
        prompt_key, jnp.log(world.prompt_probs.astype(theta.dtype)), shape=(num_groups,)
    )
    completion_logits = jnp.sum(_log_probs(world, theta), axis=-1)[prompts]  # [B, C]
    completions = jax.random.categorical(
        completion_key, completion_logits[:, None, :], shape=(num_groups, group_size)
    )
    return SequenceGroups(prompts, completions)


def sample_groups(
    key: jax.Array, world: SequenceWorld, theta: ArrayLike, *, num_groups: int, group_size: int
) -> SequenceGroups:
    """B = `num_groups` groups: p ~ ρ, then G = `group_size` completions c ~ π_θ(· | p).

    Drawn whole from the exact π_θ(c | p) = Π_t π_θ(c_t | p, c_<t), which is drawing them
    token by token.
    """
    fn = "sample_groups"
    world = _checked_world(world, fn)
    theta = _checked_theta(world, theta, fn)
    num_groups = checks.positive_int(num_groups, f"pgjax.exact.{fn}", "num_groups")
    group_size = checks.positive_int(group_size, f"pgjax.exact.{fn}", "group_size")
    return _sample_groups(key, world, theta, num_groups, group_size)


def group_gradient_estimates(
    world: SequenceWorld, theta: ArrayLike, loss: Callable, groups: SequenceGroups
) -> jax.Array:
    """ĝ = −∇_θ loss(ℓ, r, m) of each group, ``[B, P, N, V]``: the estimates whose exact
    moments :func:`group_gradient_moments` gives.

    ℓ ``[G, L]`` are the group's token log-probs under θ (gradients flow through them), r
    ``[G]`` its rewards and m ``[G, L]`` its masks. Each call compiles its own program
    (`loss` is the caller's), vmapped over the groups; under an outer ``jit`` it is
    inlined.
    """
    fn = "group_gradient_estimates"
    world = _checked_world(world, fn)
    theta = _checked_theta(world, theta, fn)
    if not isinstance(groups, SequenceGroups):
        raise _error(fn, "groups", f"must be a SequenceGroups, got {type(groups).__name__}")
    group_size = int(jnp.shape(groups.completions)[-1])
    _check_loss(loss, world, group_size, theta.dtype, fn)
    mask = jnp.asarray(_static_completions(world).mask)
    rewards = world.rewards.astype(theta.dtype)

    def estimate(prompt: jax.Array, completions: jax.Array) -> jax.Array:
        def group_loss(parameters: jax.Array) -> jax.Array:
            log_probs = _log_probs(world, parameters)[prompt, completions]
            return loss(log_probs, rewards[prompt, completions], mask[completions])

        return -jax.grad(group_loss)(theta)

    # one program per call (the loss is the caller's), not one per operation
    return jax.jit(jax.vmap(estimate))(groups.prompts, groups.completions)
