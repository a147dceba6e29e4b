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
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from pgjax.estimators import InputError, checks

__all__ = [
    "Completions",
    "SequenceWorld",
    "easy_hard_sequence_world",
    "random_sequence_world",
    "sequence_completions",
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
        tokens = jnp.asarray(tokens)
        length = jnp.asarray(length)
        base = self.vocab_size - 1
        positions = jnp.arange(self.max_length)
        valid_token = (tokens >= 0) & (tokens < self.vocab_size)
        is_end = tokens == self.end_token
        last = jnp.take(is_end, jnp.clip(length - 1, 0, self.max_length - 1))
        ended = (length >= 1) & last
        num_symbols = jnp.where(ended, length - 1, length)
        inside = positions < num_symbols
        digits = jnp.where(tokens > self.end_token, tokens - 1, tokens)
        index = jnp.zeros((), jnp.int32)
        for t in range(self.max_length):  # Horner's rule over the first num_symbols tokens
            index = jnp.where(inside[t], index * base + digits[t], index)
        offsets = jnp.asarray(
            [_num_strings(base, m - 1) if m else 0 for m in range(self.max_length + 1)], jnp.int32
        )
        index = index + offsets[jnp.clip(num_symbols, 0, self.max_length)]
        finished = ended | (length == self.max_length)
        well_formed = jnp.all(jnp.where(positions < length, valid_token, True)) & ~jnp.any(
            inside & is_end
        )
        ok = (length >= 1) & (length <= self.max_length) & finished & well_formed
        return jnp.where(ok, index, -1)

    def reward(self, prompt: jax.Array, tokens: jax.Array, length: jax.Array) -> jax.Array:
        """R(prompt, ``tokens[:length]``), a float scalar; NaN for a prompt out of range
        or tokens that are not a finished completion (see :meth:`completion_index`).

        Jittable and vmappable (vmap it over a batch of prompts, tokens ``[*, L]`` and
        lengths): what a token-generation environment calls when an episode ends.
        """
        prompt = jnp.asarray(prompt)
        index = self.completion_index(tokens, length)
        ok = (index >= 0) & (prompt >= 0) & (prompt < self.num_prompts)
        value = self.rewards[jnp.clip(prompt, 0, self.num_prompts - 1), jnp.maximum(index, 0)]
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
    count = _num_strings(vocab_size - 1, max_length)
    if count > MAX_COMPLETIONS:
        raise _error(
            fn,
            "world.max_length",
            f"gives {count} completions with vocab_size {vocab_size}, more than the "
            f"{MAX_COMPLETIONS} an exact world enumerates; shorten it or use fewer tokens",
        )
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
    count = _num_strings(vocab_size - 1, max_length)
    if count > MAX_COMPLETIONS:
        raise _error(
            fn,
            "max_length",
            f"gives {count} completions with vocab_size {vocab_size}, more than the "
            f"{MAX_COMPLETIONS} an exact world enumerates",
        )
    rewards = jax.random.bernoulli(key, success_probability, (num_prompts, count))
    return sequence_world(
        rewards.astype(jnp.float32), vocab_size=vocab_size, max_length=max_length, end_token=0
    )
