"""One-step MDPs (contextual bandits), the first policy-gradient example of the lectures.

Each episode draws a context s ~ d(s), the agent acts once, receives r = R(s, a) + σε
with ε ~ N(0, 1), and the episode terminates (Silver, RL lecture 7, "One-step MDPs":
J(θ) = Σ_s d(s) Σₐ π_θ(a|s) R(s, a)).

- Tables in the parameters: ``context_probs`` d, ``[S]``; ``mean_rewards`` R, ``[S, A]``;
  ``reward_noise_std`` σ (default 0, deterministic rewards).
- Shapes are fixed by the environment: ``OneStepMDP(num_contexts, num_actions)``
  (default 2 × 2); its default tables are d uniform and R(s, a) = 1 if a = s mod A
  else 0 (every context has its own best action).
- Observation: the context one-hot, ``[S]`` float32; the terminal state after the step
  shows all zeros (that is ``info["final_observation"]``).
- Every episode terminates at its first step. The time limit ``max_steps_in_episode``
  is there for the gymnax API; its default 2 is never reached, so ``truncated`` stays
  False (a limit of 1 would flag the only step as truncated as well as terminated).
- Discount γ = 1 (``discount``); it never matters after one step.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment, spaces

from pgjax.envs._small_world import SmallWorld
from pgjax.exact import TabularMDP


def _default_rewards(num_contexts: int, num_actions: int) -> jax.Array:
    """R(s, a) = 1 if a = s mod A else 0."""
    best = jnp.arange(num_contexts) % num_actions
    return jax.nn.one_hot(best, num_actions, dtype=jnp.float32)


@struct.dataclass
class EnvState(environment.EnvState):
    context: jax.Array  # int32 in 0..S−1, or S (terminal) after the step
    time: int


@struct.dataclass
class EnvParams(environment.EnvParams):
    context_probs: jax.Array = struct.field(
        default_factory=lambda: jnp.full((2,), 0.5, jnp.float32)
    )
    mean_rewards: jax.Array = struct.field(default_factory=lambda: _default_rewards(2, 2))
    reward_noise_std: float = 0.0
    discount: float = 1.0  # γ of the task (used by `tabular`; rewards are undiscounted)
    max_steps_in_episode: int = 2


class OneStepMDP(SmallWorld):
    """A contextual bandit: s ~ d(s), one action, reward R(s, a) (+ Gaussian noise)."""

    def __init__(self, num_contexts: int = 2, num_actions: int = 2):
        super().__init__()
        if num_contexts < 1 or num_actions < 1:
            raise ValueError(
                f"OneStepMDP needs at least one context and one action, got "
                f"num_contexts={num_contexts}, num_actions={num_actions}"
            )
        self.num_contexts = int(num_contexts)
        self._num_actions = int(num_actions)

    @property
    def num_actions(self) -> int:
        return self._num_actions

    @property
    def observation_size(self) -> int:
        return self.num_contexts

    @property
    def default_params(self) -> EnvParams:
        return EnvParams(
            context_probs=jnp.full((self.num_contexts,), 1.0 / self.num_contexts, jnp.float32),
            mean_rewards=_default_rewards(self.num_contexts, self.num_actions),
        )

    def check_params(self, params: EnvParams) -> None:
        """The tables have this environment's shapes (raises ValueError naming the field)."""
        expected = {
            "context_probs": (self.num_contexts,),
            "mean_rewards": (self.num_contexts, self.num_actions),
        }
        for field, shape in expected.items():
            actual = jnp.shape(getattr(params, field))
            if actual != shape:
                raise ValueError(
                    f"OneStepMDP({self.num_contexts}, {self.num_actions}): "
                    f"`params.{field}` must have shape {shape}, got {actual}"
                )

    def step_env(
        self,
        key: jax.Array,
        state: EnvState,
        action: jax.Array | int,
        params: EnvParams,
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, dict[Any, Any]]:
        """Pays R(s, a) + σε and ends the episode."""
        self.check_params(params)
        action = jnp.asarray(action, jnp.int32)
        noise = jax.random.normal(key, (), jnp.float32)
        reward = params.mean_rewards[state.context, action] + params.reward_noise_std * noise
        next_state = EnvState(
            context=jnp.asarray(self.num_contexts, jnp.int32), time=state.time + 1
        )
        terminated = self.is_terminated(next_state, params)
        observation = self.observe(key, next_state, action, params)
        return observation, next_state, reward.astype(jnp.float32), terminated, {}

    def reset_env(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """Draws the context s ~ d."""
        self.check_params(params)
        context = jax.random.choice(key, self.num_contexts, p=params.context_probs)
        state = EnvState(context=context.astype(jnp.int32), time=jnp.asarray(0, jnp.int32))
        return self.observe(key, state, None, params), state

    def observe(
        self,
        key: jax.Array,
        state: EnvState,
        action: jax.Array | int | None,
        params: EnvParams,
    ) -> jax.Array:
        """The context one-hot; zeros once the step is taken."""
        del key, action, params
        return (jnp.arange(self.num_contexts) == state.context).astype(jnp.float32)

    def is_terminated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """Terminal once the one action is taken."""
        del params
        return state.context == self.num_contexts

    def tabular(self, params: EnvParams) -> TabularMDP:
        """The exact MDP: the S contexts and one terminal state S, as :class:`TabularMDP`."""
        self.check_params(params)
        num_states = self.num_contexts + 1
        terminal = jnp.arange(num_states) == self.num_contexts
        observations = jnp.concatenate(
            [
                jnp.eye(self.num_contexts, dtype=jnp.float32),
                jnp.zeros((1, self.num_contexts), jnp.float32),
            ]
        )
        rewards = jnp.concatenate(
            [
                jnp.asarray(params.mean_rewards, jnp.float32),
                jnp.zeros((1, self.num_actions), jnp.float32),
            ]
        )
        transitions = jax.nn.one_hot(
            jnp.full((num_states, self.num_actions), self.num_contexts),
            num_states,
            dtype=jnp.float32,
        )
        return TabularMDP(
            transitions=transitions,
            rewards=rewards,
            start=jnp.concatenate(
                [jnp.asarray(params.context_probs, jnp.float32), jnp.zeros(1, jnp.float32)]
            ),
            terminal=terminal,
            discount=jnp.asarray(params.discount, jnp.float32),
            observations=observations,
        )

    def tabular_index(self, state: EnvState) -> jax.Array:
        """The row of `state` in :meth:`tabular`: its context (S once terminal)."""
        return state.context


    def state_space(self, params: EnvParams) -> spaces.Dict:
        return spaces.Dict(
            {
                "context": spaces.Discrete(self.num_contexts + 1),
                "time": spaces.Discrete(params.max_steps_in_episode + 1),
            }
        )
