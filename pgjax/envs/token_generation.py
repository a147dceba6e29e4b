"""Token generation as a gymnax environment: a prompt, one token per step, a verifiable
reward at the end.

An episode is the completion of one prompt. Reset draws a prompt p ~ d(p) (or takes
it: :meth:`TokenGeneration.reset_to`); each step emits one token of a vocabulary of V;
the episode ends when the end token is emitted or when the completion reaches
``max_length`` tokens, and only that last step is rewarded, with
``task.reward(prompt, tokens, length)``: the outcome-reward setting of language-model
training with GRPO (Shao et al. 2024), Dr. GRPO (Liu et al. 2025) and RLOO (Ahmadian et
al. 2024), at a size where a policy network learns it in seconds.

The task is any object with the interface of :class:`pgjax.exact.SequenceWorld`
(:class:`SequenceTask`): ``num_prompts``, ``vocab_size``, ``max_length``,
``end_token`` and a jittable ``reward(prompt, tokens, length)`` (int prompt, int
tokens ``[max_length]`` whose positions from ``length`` on hold the end token, int
length → float). So the exact sequence world becomes an environment whose expected
return is its exact J, and :class:`ReversalTask` is a small task a model must learn.

Observation (float32 in [0, 1], fixed size ``[F + L·V + L]``): the prompt's features
(``task.prompt_features(prompt)`` where the task has them, else the prompt one-hot,
``[F]``), the tokens so far one-hot by position (zeros where none was emitted yet,
``[L, V]`` flattened), and the position, one-hot (``[L]``; all zeros once the completion
holds L tokens).

At the length limit the completion is complete: the episode *terminates* there, with
its reward, rather than being truncated. A completion of ``max_length`` tokens is an
answer the task scores like any other (a long wrong answer is wrong); nothing of it
is still to come, so there is no later value to bootstrap from, which is what a
truncation would claim (design.md, "Termination and truncation are different"). The
gymnax time limit ``max_steps_in_episode`` defaults to ``max_length`` (the rollout length
of the whole-episode samplers) and truncates only where it is set below ``max_length``:
the step that reaches ``max_length`` terminates, with ``truncated`` False.

Groups (G completions of one prompt) share a prompt by sharing the reset key: reset is
a function of the key alone (:func:`pgjax.algos.rollout.reset` with ``group_size``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment, spaces


class SequenceTask(Protocol):
    """What :class:`TokenGeneration` reads of its task (:class:`pgjax.exact.SequenceWorld`'s
    interface)."""

    @property
    def num_prompts(self) -> int: ...
    @property
    def vocab_size(self) -> int: ...
    @property
    def max_length(self) -> int: ...
    @property
    def end_token(self) -> int: ...

    def reward(self, prompt: jax.Array, tokens: jax.Array, length: jax.Array) -> jax.Array: ...


@struct.dataclass
class EnvState(environment.EnvState):
    time: jax.Array  # int32: the tokens emitted so far, the completion's length
    prompt: jax.Array  # int32 in [0, num_prompts)
    tokens: jax.Array  # int32 [max_length]: the completion, the end token from `time` on


@struct.dataclass
class EnvParams(environment.EnvParams):
    # [num_prompts] d(p), the prompt distribution; TokenGeneration.default_params sets
    # it and max_steps_in_episode (max_length)
    prompt_probs: jax.Array = struct.field(default_factory=lambda: jnp.ones((1,), jnp.float32))


class TokenGeneration(environment.Environment):
    """The token-generation environment of `task` (see the module docstring).

    Args:
      task: a :class:`SequenceTask` (a :class:`pgjax.exact.SequenceWorld`, a
        :class:`ReversalTask`, …). With a ``prompt_features(prompt) -> [F]`` method the
        prompt is observed through it, else as its one-hot.
    """

    def __init__(self, task: SequenceTask) -> None:
        super().__init__()
        for field in ("num_prompts", "vocab_size", "max_length"):
            value = getattr(task, field)
            if not isinstance(value, int) or value < 1:
                raise ValueError(
                    f"TokenGeneration: `task.{field}` must be a positive int, got {value!r}"
                )
        if not 0 <= task.end_token < task.vocab_size:
            raise ValueError(
                f"TokenGeneration: `task.end_token` must be in [0, vocab_size = "
                f"{task.vocab_size}), got {task.end_token!r}"
            )
        self.task = task

    @property
    def name(self) -> str:
        return f"TokenGeneration({type(self.task).__name__})"

    @property
    def default_params(self) -> EnvParams:
        """d(p): the task's ``prompt_probs`` where it has them, else uniform."""
        prompts = self.task.num_prompts
        probs = getattr(self.task, "prompt_probs", None)
        return EnvParams(
            prompt_probs=jnp.full((prompts,), 1.0 / prompts, jnp.float32)
            if probs is None
            else jnp.asarray(probs, jnp.float32),
            max_steps_in_episode=self.task.max_length,
        )

    @property
    def num_actions(self) -> int:
        return self.task.vocab_size

    def prompt_features(self, prompt: jax.Array) -> jax.Array:
        """What the agent sees of `prompt`: the task's features, or its one-hot."""
        features = getattr(self.task, "prompt_features", None)
        if features is not None:
            return jnp.asarray(features(prompt), jnp.float32)
        return jax.nn.one_hot(prompt, self.task.num_prompts, dtype=jnp.float32)

    def observe(
        self,
        key: jax.Array,
        state: environment.EnvState,
        action: jax.typing.ArrayLike | None,
        params: environment.EnvParams,
    ) -> jax.Array:
        """[prompt features, tokens so far one-hot ``[L, V]``, position one-hot ``[L]``]."""
        del key, action, params
        length, vocab = self.task.max_length, self.task.vocab_size
        emitted = jnp.arange(length) < state.time
        tokens = jax.nn.one_hot(state.tokens, vocab, dtype=jnp.float32) * emitted[:, None]
        position = jax.nn.one_hot(state.time, length, dtype=jnp.float32)
        return jnp.concatenate([self.prompt_features(state.prompt), tokens.ravel(), position])

    def reset_to(
        self, prompt: jax.typing.ArrayLike, params: EnvParams
    ) -> tuple[jax.Array, EnvState]:
        """The start of a completion of `prompt`: no token emitted yet."""
        state = EnvState(
            time=jnp.asarray(0, jnp.int32),
            prompt=jnp.asarray(prompt, jnp.int32),
            tokens=jnp.full((self.task.max_length,), self.task.end_token, jnp.int32),
        )
        return self.observe(jax.random.key(0), state, None, params), state

    def reset_env(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """p ~ d(p), no token emitted yet."""
        prompt = jax.random.choice(key, self.task.num_prompts, p=params.prompt_probs)
        return self.reset_to(prompt, params)

    def step_env(
        self,
        key: jax.Array,
        state: environment.EnvState,
        action: jax.Array | int,
        params: environment.EnvParams,
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, dict[Any, Any]]:
        """Emit `action`; terminate at the end token or at ``max_length`` tokens, with
        ``task.reward(prompt, tokens, length)``, else reward 0."""
        token = jnp.asarray(action, jnp.int32)
        length = state.time + 1
        tokens = state.tokens.at[state.time].set(token)
        next_state = EnvState(time=length, prompt=state.prompt, tokens=tokens)
        done = (token == self.task.end_token) | (length >= self.task.max_length)
        reward = jnp.where(
            done, jnp.asarray(self.task.reward(state.prompt, tokens, length), jnp.float32), 0.0
        )
        return self.observe(key, next_state, action, params), next_state, reward, done, {}

    def is_terminated(
        self, state: environment.EnvState, params: environment.EnvParams
    ) -> jax.Array:
        """The last token emitted is the end token, or the completion is full."""
        del params
        last = state.tokens[jnp.maximum(state.time - 1, 0)]
        return (state.time >= self.task.max_length) | (
            (state.time > 0) & (last == self.task.end_token)
        )

    def is_truncated(self, state: environment.EnvState, params: environment.EnvParams) -> jax.Array:
        """A time limit below ``max_length`` reached; at ``max_length`` the completion
        terminates instead (the module docstring)."""
        return (state.time >= params.max_steps_in_episode) & (state.time < self.task.max_length)

    def action_space(self, params: environment.EnvParams | None = None) -> spaces.Discrete:
        del params
        return spaces.Discrete(self.task.vocab_size)

    def observation_space(self, params: environment.EnvParams | None) -> spaces.Box:
        del params
        size = jax.eval_shape(self.prompt_features, jnp.int32(0)).shape[0]
        length = self.task.max_length
        return spaces.Box(0.0, 1.0, (size + length * self.task.vocab_size + length,), jnp.float32)

    def state_space(self, params: environment.EnvParams) -> spaces.Dict:
        length = self.task.max_length
        return spaces.Dict(
            {
                "time": spaces.Discrete(length + 1),
                "prompt": spaces.Discrete(self.task.num_prompts),
                "tokens": spaces.Box(0, self.task.vocab_size - 1, (length,), jnp.int32),
            }
        )


@dataclasses.dataclass(frozen=True)
class ReversalTask:
    """Reverse a prompt of ``prompt_length`` symbols out of ``num_symbols``, then stop.

    Tokens ``0 … num_symbols − 1`` are the symbols and ``num_symbols`` is the end token
    (V = num_symbols + 1). Prompt p is the string of the base-``num_symbols`` digits of p,
    most significant first (``num_symbols ** prompt_length`` prompts). The answer to
    x₁ … xₙ is xₙ … x₁ followed by the end token, n + 1 tokens; ``max_length`` may allow
    longer completions (wrong ones). Reward: 1 for exactly the answer, else 0; with
    ``partial_credit``, (number of the n + 1 answer positions the completion holds the
    answer's token in) / (n + 1), so 1 still only for the exact answer.

    The prompt is observed through its symbols (:meth:`prompt_features`), so a network
    can learn the rule rather than a table of prompts.
    """

    num_symbols: int = 2
    prompt_length: int = 3
    max_length: int = 8
    partial_credit: bool = False

    def __post_init__(self) -> None:
        for field in ("num_symbols", "prompt_length"):
            value = getattr(self, field)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ReversalTask: `{field}` must be a positive int, got {value!r}")
        if not isinstance(self.max_length, int) or self.max_length < self.prompt_length + 1:
            raise ValueError(
                f"ReversalTask: `max_length` must be an int ≥ prompt_length + 1 = "
                f"{self.prompt_length + 1} (the answer and the end token), got {self.max_length!r}"
            )

    @property
    def vocab_size(self) -> int:
        return self.num_symbols + 1

    @property
    def end_token(self) -> int:
        return self.num_symbols

    @property
    def num_prompts(self) -> int:
        return self.num_symbols**self.prompt_length

    def prompt_tokens(self, prompt: jax.typing.ArrayLike) -> jax.Array:
        """x₁ … xₙ of prompt p, ``[prompt_length]`` int32."""
        powers = self.num_symbols ** jnp.arange(self.prompt_length - 1, -1, -1)
        return (jnp.asarray(prompt, jnp.int32) // powers % self.num_symbols).astype(jnp.int32)

    def prompt_features(self, prompt: jax.typing.ArrayLike) -> jax.Array:
        """x₁ … xₙ one-hot, ``[prompt_length · num_symbols]``."""
        return jax.nn.one_hot(self.prompt_tokens(prompt), self.num_symbols).ravel()

    def answer(self, prompt: jax.typing.ArrayLike) -> jax.Array:
        """xₙ … x₁ and the end token, ``[prompt_length + 1]`` int32."""
        return jnp.append(self.prompt_tokens(prompt)[::-1], jnp.int32(self.end_token))

    def reward(
        self, prompt: jax.typing.ArrayLike, tokens: jax.Array, length: jax.typing.ArrayLike
    ) -> jax.Array:
        """1 for exactly :meth:`answer` (its n + 1 tokens, then nothing), else 0, or the
        fraction of the answer's positions held with ``partial_credit``."""
        answer_length = self.prompt_length + 1
        positions = jnp.arange(answer_length)
        held = (tokens[:answer_length] == self.answer(prompt)) & (positions < length)
        if self.partial_credit:
            return jnp.mean(held.astype(jnp.float32))
        return (jnp.all(held) & (jnp.asarray(length) == answer_length)).astype(jnp.float32)
