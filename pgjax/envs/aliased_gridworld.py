"""The aliased gridworld of Silver, UCL RL course (2015), lecture 7 "Policy Gradient".

The same world is the "Alleyways in the Gridworld" example of the UCLA course notes,
Week 5 "Policy Optimization I: Policy Gradient and Actor-Critic".

A corridor of five cells with three cells below it, walls everywhere else::

    ┌───┬───┬───┬───┬───┐
    │ 0 │ 1 │ 2 │ 3 │ 4 │        1 and 3 are the grey cells: walls N and S, like
    ├───┼───┼───┼───┼───┤        each other and unlike any other cell
    │ ☠ │███│ $ │███│ ☠ │
    └───┘   └───┘   └───┘        5 = ☠ (below 0), 6 = $ gold (below 2), 7 = ☠ (below 4)

- Actions: ``NORTH, EAST, SOUTH, WEST = 0, 1, 2, 3``; moving into a wall stays put.
- Observation: the wall features both sources build ψ(s, a) = 1(wall to N, a = move E),
  … from: ``[wall N, wall E, wall S, wall W]`` as float32 0/1 (:data:`WALLS`). Cell 0 →
  [1, 0, 0, 1], grey cells 1 and 3 → [1, 0, 1, 0] (aliased), cell 2 → [1, 0, 0, 0],
  cell 4 → [1, 1, 0, 0], the three bottom cells → [0, 1, 1, 1].
- Rewards (our choice; neither source gives numbers): entering the gold +1
  (``gold_reward``), entering a skull −1 (``skull_reward``), both terminal; every other
  step ``step_reward`` = 0.
- Start: uniform over the five top cells.
- Discount γ = 0.9 (``discount``), so that wandering is costly and every policy, also
  one that never terminates, has a finite value.
- Time limit ``max_steps_in_episode`` (default 100) truncates.

A deterministic policy of the observations moves the same way in both grey cells: going
E, it reaches the gold from cells 0–2 but shuttles 3 ⇄ 4 (or dies) from cells 3 and 4.
Moving E or W with probability ½ in the grey cells reaches the gold from every start
(3.8 steps on average with the best moves elsewhere).

The world is its table, :meth:`AliasedGridworld.table`; the generic
:class:`~pgjax.envs._small_world.SmallWorld` makes the gymnax environment and the exact
MDP from it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment

from pgjax.envs._small_world import SmallWorld, WorldTable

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
# WALLS[cell] = [wall N, wall E, wall S, wall W]: the observation of every cell, public
# (read-only) so that code can name an observation, e.g. WALLS[GREY_CELLS[0]].
WALLS = np.array(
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
WALLS.setflags(write=False)


@struct.dataclass
class EnvState(environment.EnvState):
    time: jax.Array  # int32: steps taken in this episode
    cell: jax.Array  # int32 in 0..7, numbered as in the module docstring


@struct.dataclass
class EnvParams(environment.EnvParams):
    gold_reward: float = 1.0
    skull_reward: float = -1.0
    step_reward: float = 0.0
    discount: float = 0.9  # γ of the task (used by `tabular`; rewards are undiscounted)
    max_steps_in_episode: int = 100


class AliasedGridworld(SmallWorld):
    """Silver's aliased gridworld: two grey cells look the same; see the module docstring."""

    state_type = EnvState
    index_field = "cell"
    deterministic_transitions = True  # the move is fixed by cell and action

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    def table(self, params: EnvParams, state: EnvState | None = None) -> WorldTable:
        """The eight cells (5, 6, 7 terminal); r(s, a, s') is the reward of arriving in s'."""
        del state
        cells = jnp.arange(NUM_CELLS)
        is_skull = (cells == SKULLS[0]) | (cells == SKULLS[1])
        arrival = jnp.where(
            cells == GOLD,
            params.gold_reward,
            jnp.where(is_skull, params.skull_reward, params.step_reward),
        )
        return WorldTable(
            transitions=jax.nn.one_hot(_NEXT_CELL, NUM_CELLS),
            rewards=jnp.broadcast_to(arrival, (NUM_CELLS, 4, NUM_CELLS)),
            start=jnp.where(cells < NUM_TOP_CELLS, 1.0 / NUM_TOP_CELLS, 0.0),
            terminal=cells >= NUM_TOP_CELLS,
            discount=params.discount,
            observations=jnp.asarray(WALLS),
        )
