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

>>> import jax.numpy as jnp
>>> import pgjax
>>> env, params = pgjax.envs.make("ShortCorridor")
>>> p = 2 - 2**0.5
>>> policy = jnp.tile(jnp.array([1 - p, p]), (env.num_states, 1))  # π(RIGHT) = p
>>> round(float(pgjax.exact.start_value(env.tabular(params), policy)), 2)
-11.66

The world is its table, :meth:`ShortCorridor.table`; the generic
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

LEFT, RIGHT = 0, 1
GOAL = 3
NUM_STATES = 4

# _NEXT_POSITION[s, a]: where action a leads from state s (the goal absorbs).
_NEXT_POSITION = np.array([[0, 1], [2, 0], [1, 3], [3, 3]], dtype=np.int32)


@struct.dataclass
class EnvState(environment.EnvState):
    time: jax.Array  # int32: steps taken in this episode
    position: jax.Array  # int32 in {0, 1, 2, 3}; 3 is the goal


@struct.dataclass
class EnvParams(environment.EnvParams):
    discount: float = 1.0  # γ of the task (used by `tabular`; rewards are undiscounted)
    max_steps_in_episode: int = 1000


class ShortCorridor(SmallWorld):
    """Sutton & Barto's short corridor with switched actions; see the module docstring."""

    state_type = EnvState
    index_field = "position"
    deterministic_transitions = True  # the move is fixed by state and action

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    def table(self, params: EnvParams, state: EnvState | None = None) -> WorldTable:
        """States 0, 1, 2 and the goal 3 (terminal); reward −1 a step; start in 0."""
        del state
        return WorldTable(
            transitions=jax.nn.one_hot(_NEXT_POSITION, NUM_STATES),
            rewards=-jnp.ones((NUM_STATES, 2)),
            start=jax.nn.one_hot(0, NUM_STATES),
            terminal=jnp.arange(NUM_STATES) == GOAL,
            discount=params.discount,
            observations=jnp.ones((NUM_STATES, 1)),
        )
