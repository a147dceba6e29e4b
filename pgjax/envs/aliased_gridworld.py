"""The aliased gridworld of Silver's RL course, lecture 7 (policy gradient).

A corridor of five cells with three cells below it, walls everywhere else::

    ┌───┬───┬───┬───┬───┐
    │ 0 │ 1 │ 2 │ 3 │ 4 │        1 and 3 are the grey cells: walls N and S, like
    ├───┼───┼───┼───┼───┤        each other and unlike any other cell
    │ ☠ │███│ $ │███│ ☠ │
    └───┘   └───┘   └───┘        5 = ☠ (below 0), 6 = $ gold (below 2), 7 = ☠ (below 4)

- Actions: ``NORTH, EAST, SOUTH, WEST = 0, 1, 2, 3``; moving into a wall stays put.
- Observation: the wall features of the lecture, ``[wall N, wall E, wall S, wall W]``
  as float32 0/1. Cell 0 → [1, 0, 0, 1], grey cells 1 and 3 → [1, 0, 1, 0] (aliased),
  cell 2 → [1, 0, 0, 0], cell 4 → [1, 1, 0, 0], the three bottom cells → [0, 1, 1, 1].
- Rewards (our choice; the lecture gives none): entering the gold +1 (``gold_reward``),
  entering a skull −1 (``skull_reward``), both terminal; every other step
  ``step_reward`` = 0.
- Start: uniform over the five top cells.
- Discount γ = 0.9 (``discount``), so that wandering is costly and every policy, also
  one that never terminates, has a finite value.
- Time limit ``max_steps_in_episode`` (default 100) truncates.

A deterministic policy of the observations moves the same way in both grey cells: going
E, it reaches the gold from cells 0–2 but shuttles 3 ⇄ 4 (or dies) from cells 3 and 4.
Moving E or W with probability ½ in the grey cells reaches the gold from every start
(3.8 steps on average with the best moves elsewhere).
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

NORTH, EAST, SOUTH, WEST = 0, 1, 2, 3
GREY_CELLS = (1, 3)
GOLD = 6
SKULLS = (5, 7)
NUM_CELLS = 8
NUM_TOP_CELLS = 5

# _NEXT_CELL[cell, action] for actions N, E, S, W (bottom cells absorb).
_NEXT_CELL = np.array(
    [
        [0, 1, 5, 0],
        [1, 2, 1, 0],
        [2, 3, 6, 1],
        [3, 4, 3, 2],
        [4, 4, 7, 3],
        [5, 5, 5, 5],
        [6, 6, 6, 6],
        [7, 7, 7, 7],
    ],
    dtype=np.int32,
)
# _WALLS[cell] = [wall N, wall E, wall S, wall W].
_WALLS = np.array(
    [
        [1, 0, 0, 1],
        [1, 0, 1, 0],
        [1, 0, 0, 0],
        [1, 0, 1, 0],
        [1, 1, 0, 0],
        [0, 1, 1, 1],
        [0, 1, 1, 1],
        [0, 1, 1, 1],
    ],
    dtype=np.float32,
)


@struct.dataclass
class EnvState(environment.EnvState):
    cell: jax.Array  # int32 in 0..7, numbered as in the module docstring
    time: int


@struct.dataclass
class EnvParams(environment.EnvParams):
    gold_reward: float = 1.0
    skull_reward: float = -1.0
    step_reward: float = 0.0
    discount: float = 0.9  # γ of the task (used by `tabular`; rewards are undiscounted)
    max_steps_in_episode: int = 100


def _arrival_reward(cell: jax.Array, params: EnvParams) -> jax.Array:
    """The reward of a step that lands in `cell`."""
    is_skull = (cell == SKULLS[0]) | (cell == SKULLS[1])
    reward = jnp.where(
        cell == GOLD,
        params.gold_reward,
        jnp.where(is_skull, params.skull_reward, params.step_reward),
    )
    return jnp.asarray(reward, jnp.float32)


class AliasedGridworld(SmallWorld):
    """Silver's aliased gridworld: two grey cells look the same; see the module docstring."""

    num_actions = 4
    observation_size = 4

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
        """Moves one cell unless a wall is in the way; gold and skulls end the episode."""
        action = jnp.asarray(action, jnp.int32)
        cell = jnp.asarray(_NEXT_CELL)[state.cell, action]
        next_state = EnvState(cell=cell, time=state.time + 1)
        terminated = self.is_terminated(next_state, params)
        reward = _arrival_reward(cell, params)
        return self.observe(key, next_state, action, params), next_state, reward, terminated, {}

    def reset_env(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """Starts in a top cell drawn uniformly."""
        cell = jax.random.randint(key, (), 0, NUM_TOP_CELLS, dtype=jnp.int32)
        state = EnvState(cell=cell, time=jnp.asarray(0, jnp.int32))
        return self.observe(key, state, None, params), state

    def observe(
        self,
        key: jax.Array,
        state: EnvState,
        action: jax.Array | int | None,
        params: EnvParams,
    ) -> jax.Array:
        """The walls around the cell, ``[N, E, S, W]``."""
        del key, action, params
        return jnp.asarray(_WALLS)[state.cell]

    def is_terminated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """The bottom cells (gold and skulls) are terminal."""
        del params
        return state.cell >= NUM_TOP_CELLS

    def tabular(self, params: EnvParams) -> TabularMDP:
        """The exact MDP over the eight cells (5, 6, 7 terminal), as :class:`TabularMDP`."""
        terminal = jnp.arange(NUM_CELLS) >= NUM_TOP_CELLS
        arrival = _arrival_reward(jnp.asarray(_NEXT_CELL), params)
        return TabularMDP(
            transitions=jax.nn.one_hot(_NEXT_CELL, NUM_CELLS, dtype=jnp.float32),
            rewards=jnp.where(terminal[:, None], 0.0, arrival),
            start=jnp.where(terminal, 0.0, 1.0 / NUM_TOP_CELLS).astype(jnp.float32),
            terminal=terminal,
            discount=jnp.asarray(params.discount, jnp.float32),
            observations=jnp.asarray(_WALLS),
        )

    def tabular_index(self, state: EnvState) -> jax.Array:
        """The row of `state` in :meth:`tabular`: its cell."""
        return state.cell


    def state_space(self, params: EnvParams) -> spaces.Dict:
        return spaces.Dict(
            {
                "cell": spaces.Discrete(NUM_CELLS),
                "time": spaces.Discrete(params.max_steps_in_episode + 1),
            }
        )
