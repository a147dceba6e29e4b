"""The token-generation environment: episodes end at the end token or the length limit
(terminated, never truncated), the reward is the task's at the last step only, and the
reversal task scores hand-enumerated completions as its definition says."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax.envs import ReversalTask, TokenGeneration

TASK = ReversalTask(num_symbols=2, prompt_length=3, max_length=6)
ENV = TokenGeneration(TASK)
PARAMS = ENV.default_params
END = TASK.end_token


@jax.jit
def _play(prompt, tokens):
    """Step the completion `tokens` from a reset to `prompt`: every step's (reward,
    terminated, truncated, final observation)."""
    _, state = ENV.reset_to(prompt, PARAMS)

    def step(state, token):
        _, next_state, reward, terminated, truncated, info = ENV.step(
            jax.random.key(0), state, token, PARAMS
        )
        return next_state, (reward, terminated, truncated, info["final_observation"])

    return jax.lax.scan(step, state, tokens)[1]


@functools.partial(jax.jit, static_argnums=0)
def _task_reward(task, prompt, tokens, length):
    return task.reward(prompt, tokens, length)


def _reward_of(prompt, completion, task=TASK):
    """The task's reward of `completion` (a list of tokens, the end token included if
    emitted), as the environment passes it: padded with the end token."""
    padded = completion + [task.end_token] * (task.max_length - len(completion))
    return float(_task_reward(task, prompt, jnp.asarray(padded, jnp.int32), len(completion)))


def test_the_episode_ends_at_the_end_token_with_the_reward_there_only():
    prompt = 0b110  # the symbols 1 1 0; the answer is 0 1 1, then the end token
    rewards, terminated, truncated, _ = _play(prompt, jnp.array([0, 1, 1, END, 1, 1]))
    np.testing.assert_array_equal(terminated[:4], [False, False, False, True])
    np.testing.assert_array_equal(rewards[:4], [0, 0, 0, 1])
    assert not np.any(truncated)


def test_at_the_length_limit_the_episode_terminates_not_truncates():
    assert PARAMS.max_steps_in_episode == TASK.max_length  # the gymnax time limit
    rewards, terminated, truncated, final = _play(0, jnp.zeros(TASK.max_length, jnp.int32))
    np.testing.assert_array_equal(terminated, [False] * 5 + [True])
    assert not np.any(truncated) and np.all(rewards == 0)
    # the final observation shows the whole completion and no position
    prompt_size = TASK.prompt_length * TASK.num_symbols
    tokens = np.asarray(final[-1][prompt_size:]).reshape(-1)
    np.testing.assert_array_equal(tokens[: TASK.max_length * 3].reshape(-1, 3)[:, 0], 1)
    np.testing.assert_array_equal(tokens[TASK.max_length * 3 :], 0)


@pytest.mark.parametrize(
    "prompt, completion, exact, partial",
    [
        (0b110, [0, 1, 1, END], 1.0, 1.0),
        (0b110, [0, 1, 1], 0.0, 3 / 4),  # cut before the end token: full, never answered
        (0b110, [0, 1, 1, 0, END], 0.0, 3 / 4),  # one symbol too many
        (0b110, [0, 1, END], 0.0, 2 / 4),  # one too few: the end token at position 2
        (0b110, [1, 1, 0, END], 0.0, 2 / 4),  # the prompt itself, not reversed
        (0b001, [1, 0, 0, END], 1.0, 1.0),
        (0b001, [END], 0.0, 0.0),
        (0b000, [0, 0, 0, 0, 0, 0], 0.0, 3 / 4),
    ],
)
def test_reversal_rewards_hand_enumerated(prompt, completion, exact, partial):
    assert _reward_of(prompt, completion) == exact
    task = dataclasses.replace(TASK, partial_credit=True)
    assert _reward_of(prompt, completion, task) == partial


def test_reversal_prompts_are_the_base_k_digits():
    task = ReversalTask(num_symbols=3, prompt_length=2, max_length=4)
    assert (task.num_prompts, task.vocab_size, task.end_token) == (9, 4, 3)
    np.testing.assert_array_equal(task.prompt_tokens(7), [2, 1])
    np.testing.assert_array_equal(task.answer(7), [1, 2, 3])
    np.testing.assert_array_equal(task.prompt_features(7), [0, 0, 1, 0, 1, 0])


@dataclasses.dataclass(frozen=True)
class _LengthTask:
    """A SequenceWorld-like task: prompt p asks for exactly p + 1 tokens, then the end."""

    num_prompts: int = 3
    vocab_size: int = 2
    max_length: int = 4
    end_token: int = 1

    def reward(self, prompt, tokens, length):
        return (length == prompt + 2).astype(jnp.float32)


def test_any_task_with_the_sequence_world_interface_is_an_environment():
    env = TokenGeneration(_LengthTask())
    params = env.default_params
    obs, state = env.reset_to(2, params)
    assert obs.shape == env.observation_space(params).shape == (3 + 4 * 2 + 4,)
    np.testing.assert_array_equal(obs[:3], [0, 0, 1])  # the prompt one-hot
    rewards = []
    for token in (0, 0, 0, 1):
        obs, state, reward, terminated, truncated, _ = env.step(
            jax.random.key(0), state, token, params
        )
        rewards.append(float(reward))
    assert rewards == [0, 0, 0, 1] and bool(terminated) and not bool(truncated)


@jax.jit
def _reset_and_step_many(keys, params):
    """Every env of a batch reset (from its key), then stepped once with token 0."""
    env = pgjax.envs.make("TokenReversal")[0]
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    stepped = jax.vmap(env.step, in_axes=(0, 0, None, None))(keys, state, 0, params)
    return obs, state, stepped


def test_vmapped_under_jit_reset_draws_prompts_from_d_and_steps():
    env, params = pgjax.envs.make("TokenReversal")
    keys = jax.random.split(jax.random.key(1), 4000)
    obs, state, (next_obs, next_state, reward, terminated, truncated, _) = _reset_and_step_many(
        keys, params
    )
    counts = np.bincount(np.asarray(state.prompt), minlength=env.task.num_prompts)
    # each prompt's count is Binomial(4000, 1/8): within 4 standard errors
    assert np.all(np.abs(counts - 500) <= 4 * np.sqrt(4000 * (1 / 8) * (7 / 8)))
    space = env.observation_space(params)
    assert obs.shape == next_obs.shape == (4000,) + space.shape
    assert bool(jnp.all(jax.vmap(space.contains)(obs)))
    # one token emitted (0, never the end token): nothing ended, each prompt kept
    np.testing.assert_array_equal(next_state.time, 1)
    np.testing.assert_array_equal(next_state.prompt, state.prompt)
    assert not np.any(terminated | truncated) and not np.any(reward)


@pytest.mark.parametrize(
    "task, message",
    [
        (
            dataclasses.replace(_LengthTask(), end_token=2),
            r"TokenGeneration: `task.end_token` must be in \[0, vocab_size = 2\), got 2",
        ),
        (
            dataclasses.replace(_LengthTask(), max_length=0),
            "TokenGeneration: `task.max_length` must be a positive int, got 0",
        ),
    ],
)
def test_a_task_without_the_interface_is_refused_in_one_line(task, message):
    with pytest.raises(ValueError, match=message):
        TokenGeneration(task)


def test_a_reversal_without_room_for_the_answer_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"`max_length` must be an int ≥ prompt_length \+ 1 = 4"):
        ReversalTask(prompt_length=3, max_length=3)


@jax.jit
def _uniform_episode_rewards(keys):
    """The reward of a whole episode of TokenSequenceWorld per key, tokens uniform."""
    env, params = pgjax.envs.make("TokenSequenceWorld")

    def episode(key):
        reset_key, key = jax.random.split(key)
        _, state = env.reset(reset_key, params)

        def step(carry, key):
            state, total, running = carry
            token_key, step_key = jax.random.split(key)
            token = jax.random.randint(token_key, (), 0, env.task.vocab_size)
            _, state, reward, terminated, _, _ = env.step(step_key, state, token, params)
            return (state, total + jnp.where(running, reward, 0.0), running & ~terminated), None

        carry = (state, jnp.float32(0), jnp.bool_(True))
        return jax.lax.scan(step, carry, jax.random.split(key, env.task.max_length))[0][1]

    return jax.vmap(episode)(keys)


def test_the_exact_sequence_world_as_an_environment_returns_its_exact_objective():
    env, _ = pgjax.envs.make("TokenSequenceWorld")
    world = env.task
    rewards = np.asarray(_uniform_episode_rewards(jax.random.split(jax.random.key(4), 20_000)))
    # uniform tokens are the softmax policy θ = 0: E[R] = J(0), exactly by enumeration
    exact_j = float(pgjax.exact.sequence_objective(world, jnp.zeros((2, world.num_prefixes, 3))))
    standard_error = rewards.std() / np.sqrt(rewards.size)
    assert abs(rewards.mean() - exact_j) <= 4 * standard_error


def test_a_time_limit_below_max_length_truncates():
    _, state = ENV.reset_to(0, PARAMS)
    params = PARAMS.replace(max_steps_in_episode=2)
    flags = []
    for _ in range(2):
        _, state, _, terminated, truncated, _ = ENV.step(jax.random.key(0), state, 0, params)
        flags.append((bool(terminated), bool(truncated)))
    assert flags == [(False, False), (False, True)]
