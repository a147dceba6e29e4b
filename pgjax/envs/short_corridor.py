"""The short corridor with switched actions (Sutton & Barto 2018, Example 13.1).

Three non-terminal states in a row and the goal G to the right of the third::

    [0] ⇄ [1] ⇄ [2] → [G = 3]
          (actions reversed in state 1)

- Actions: ``LEFT = 0``, ``RIGHT = 1``. In state 0, LEFT bumps into the wall and stays;
  in state 1 the actions are reversed (RIGHT moves to 0, LEFT to 2); RIGHT in state 2
  reaches the goal, which terminates the episode.
- Reward −1 on every step, so the return is minus the episode length; discount γ = 1.
- Start: state 0.
- Observation: the constant ``[1.0]`` in every state (the goal included): the agent
  cannot tell the states apart. With φ(s, a) = e_a (the book's x(s, right) = [0, 1]ᵀ,
  x(s, left) = [1, 0]ᵀ in our action order) a policy is one number p = π(RIGHT).
- Time limit ``max_steps_in_episode`` (default 1000) truncates.

Exactly J(p) = V(0) = −2(2 − p) / (p(1 − p)), maximal at p = 2 − √2 ≈ 0.586 with
J ≈ −11.66; both deterministic policies (p = 0 and p = 1) never reach the goal.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from pgjax.envs._small_world import SmallWorld
from pgjax.exact import TabularMDP

LEFT, RIGHT = 0, 1
GOAL = 3
NUM_STATES = 4

# _NEXT_POSITION[s, a]: where action a leads from state s (the goal absorbs).
_NEXT_POSITION = np.array([[0, 1], [2, 0], [1, 3], [3, 3]], dtype=np.int32)


@struct.dataclass
class EnvState(environment.EnvState):
    position: jax.Array  # int32 in {0, 1, 2, 3}; 3 is the goal
    time: int


@struct.dataclass
class EnvParams(environment.EnvParams):
    discount: float = 1.0  # γ of the task (used by `tabular`; rewards are undiscounted)
    max_steps_in_episode: int = 1000


class ShortCorridor(SmallWorld):
    """Sutton & Barto's short corridor with switched actions; see the module docstring."""

    num_actions = 2
    observation_size = 1

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    def step_env(
        self,
        key: jax.Array,
        state: EnvState,
        action: jax.Array | int,
        params: EnvParams,
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, dict[Any, Any]]:
        """Moves one cell (or bumps into the wall); reward −1."""
        action = jnp.asarray(action, jnp.int32)
        position = jnp.asarray(_NEXT_POSITION)[state.position, action]
        next_state = EnvState(position=position, time=state.time + 1)
        reward = jnp.asarray(-1.0, jnp.float32)
        terminated = self.is_terminated(next_state, params)
        return self.observe(key, next_state, action, params), next_state, reward, terminated, {}

    def reset_env(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """Starts in state 0."""
        state = EnvState(position=jnp.asarray(0, jnp.int32), time=jnp.asarray(0, jnp.int32))
        return self.observe(key, state, None, params), state

    def observe(
        self,
        key: jax.Array,
        state: EnvState,
        action: jax.Array | int | None,
        params: EnvParams,
    ) -> jax.Array:
        """The constant ``[1.0]``: every state looks the same."""
        del key, state, action, params
        return jnp.ones((1,), jnp.float32)

    def is_terminated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """The goal is terminal."""
        del params
        return state.position == GOAL

    def tabular(self, params: EnvParams) -> TabularMDP:
        """The exact MDP: states 0, 1, 2 and the goal 3 (terminal), as :class:`TabularMDP`."""
        terminal = jnp.arange(NUM_STATES) == GOAL
        return TabularMDP(
            transitions=jax.nn.one_hot(_NEXT_POSITION, NUM_STATES, dtype=jnp.float32),
            rewards=jnp.where(terminal[:, None], 0.0, -jnp.ones((NUM_STATES, 2), jnp.float32)),
            start=jax.nn.one_hot(0, NUM_STATES, dtype=jnp.float32),
            terminal=terminal,
            discount=jnp.asarray(params.discount, jnp.float32),
            observations=jnp.ones((NUM_STATES, 1), jnp.float32),
        )

    def tabular_index(self, state: EnvState) -> jax.Array:
        """The row of `state` in :meth:`tabular`: its position."""
        return state.position


    def state_space(self, params: EnvParams) -> spaces.Dict:
        return spaces.Dict(
            {
                "position": spaces.Discrete(NUM_STATES),
                "time": spaces.Discrete(params.max_steps_in_episode + 1),
            }
        )
