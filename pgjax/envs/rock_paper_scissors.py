"""Repeated rock–paper–scissors against an opponent given in the parameters.

The lecture's point (Silver, RL lecture 7; "a deterministic policy is easily exploited,
the uniform random policy is the Nash equilibrium") as a continuing game, one round a
step, cut only by the time limit ``max_steps_in_episode`` (default 100 rounds).

- Actions: ``ROCK, PAPER, SCISSORS = 0, 1, 2`` (paper beats rock, scissors beat paper,
  rock beats scissors).
- Reward: +1 for a win, −1 for a loss, 0 for a draw.
- Observation: the opponent's move in the previous round, one-hot ``[3]`` float32;
  all zeros in the first round.
- Opponent:

  * ``best_responds=False`` (default): every round it draws its move from the fixed
    mixed strategy ``opponent_strategy`` (default [½, ¼, ¼], rock-heavy, so that PAPER
    earns ¼ a round).
  * ``best_responds=True``: it keeps, for each of the four things the agent can observe
    (the opponent's previous move, or "first round"), an exponentially weighted
    frequency of the agent's moves, f ← (1 − α) f + α e_a with α = ``adaptation_rate``
    (starting uniform), and plays the best response to the frequency of the current
    context (ties go to the lowest index). So it learns any deterministic reaction of the
    agent to what it sees: every deterministic policy loses, and uniform play breaks even
    in expectation whatever the opponent does.

- Discount γ = 0.99 (``discount``) for discounted values; the natural objective of the
  game is the average reward J_avR.

Exact view (:meth:`RockPaperScissors.tabular`): against the fixed opponent the game is a
continuing MDP with four states, "first round" and "the opponent last played o". The
best-responding opponent carries its frequency estimates in the state, a continuum, so
there is no stationary tabular MDP for it and ``tabular`` refuses.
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

ROCK, PAPER, SCISSORS = 0, 1, 2
NUM_MOVES = 3
NUM_CONTEXTS = NUM_MOVES + 1  # "first round" and the opponent's three previous moves

# PAYOFF[a, o]: the agent's reward for playing a against o.
PAYOFF = np.array([[0, -1, 1], [1, 0, -1], [-1, 1, 0]], dtype=np.float32)


@struct.dataclass
class EnvState(environment.EnvState):
    previous_opponent_move: jax.Array  # int32, −1 before the first round
    agent_frequencies: jax.Array  # [4, 3]: per context, weighted frequency of agent moves
    time: int


@struct.dataclass
class EnvParams(environment.EnvParams):
    opponent_strategy: jax.Array = struct.field(
        default_factory=lambda: jnp.array([0.5, 0.25, 0.25], jnp.float32)
    )
    best_responds: bool = struct.field(pytree_node=False, default=False)
    adaptation_rate: float = 0.5
    discount: float = 0.99  # γ of the task (used by `tabular`; rewards are undiscounted)
    max_steps_in_episode: int = 100


class RockPaperScissors(SmallWorld):
    """Repeated rock–paper–scissors; see the module docstring."""

    num_actions = NUM_MOVES
    observation_size = NUM_MOVES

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
        """One round: the opponent moves, the agent is paid, the opponent updates its model."""
        action = jnp.asarray(action, jnp.int32)
        payoff = jnp.asarray(PAYOFF)
        context = state.previous_opponent_move + 1
        predicted = state.agent_frequencies[context]
        if params.best_responds:
            opponent = jnp.argmax(-(predicted @ payoff)).astype(jnp.int32)
        else:
            opponent = jax.random.choice(key, NUM_MOVES, p=params.opponent_strategy)
            opponent = opponent.astype(jnp.int32)
        rate = params.adaptation_rate
        played = jax.nn.one_hot(action, NUM_MOVES, dtype=predicted.dtype)
        next_state = EnvState(
            previous_opponent_move=opponent,
            agent_frequencies=state.agent_frequencies.at[context].set(
                (1.0 - rate) * predicted + rate * played
            ),
            time=state.time + 1,
        )
        reward = payoff[action, opponent]
        terminated = self.is_terminated(next_state, params)
        return self.observe(key, next_state, action, params), next_state, reward, terminated, {}

    def reset_env(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """Before the first round; the opponent's model of the agent starts uniform."""
        state = EnvState(
            previous_opponent_move=jnp.asarray(-1, jnp.int32),
            agent_frequencies=jnp.full((NUM_CONTEXTS, NUM_MOVES), 1.0 / NUM_MOVES, jnp.float32),
            time=jnp.asarray(0, jnp.int32),
        )
        return self.observe(key, state, None, params), state

    def observe(
        self,
        key: jax.Array,
        state: EnvState,
        action: jax.Array | int | None,
        params: EnvParams,
    ) -> jax.Array:
        """The opponent's previous move, one-hot (zeros before the first round)."""
        del key, action, params
        return (jnp.arange(NUM_MOVES) == state.previous_opponent_move).astype(jnp.float32)

    def is_terminated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """Never: the game is continuing; only the time limit ends an episode."""
        del state, params
        return jnp.asarray(False)

    def tabular(self, params: EnvParams) -> TabularMDP:
        """The exact continuing MDP against the fixed opponent, as :class:`TabularMDP`.

        States: 0 = first round, 1 + o = the opponent last played o (the observation
        tells them apart). P(1 + o | s, a) = q(o) and r(s, a) = Σₒ q(o) PAYOFF[a, o] for
        the opponent strategy q.

        Raises:
          ValueError: for the best-responding opponent, which has no such MDP.
        """
        if params.best_responds:
            raise ValueError(
                "RockPaperScissors.tabular: the best-responding opponent keeps its "
                "estimate of the agent's play in the state (a continuum), so there is no "
                "stationary tabular MDP; use best_responds=False (a fixed opponent)"
            )
        strategy = jnp.asarray(params.opponent_strategy, jnp.float32)
        next_state = jnp.concatenate([jnp.zeros(1, jnp.float32), strategy])
        expected_payoff = jnp.asarray(PAYOFF) @ strategy
        observations = jnp.concatenate(
            [jnp.zeros((1, NUM_MOVES), jnp.float32), jnp.eye(NUM_MOVES, dtype=jnp.float32)]
        )
        return TabularMDP(
            transitions=jnp.broadcast_to(next_state, (NUM_CONTEXTS, NUM_MOVES, NUM_CONTEXTS)),
            rewards=jnp.broadcast_to(expected_payoff, (NUM_CONTEXTS, NUM_MOVES)),
            start=jax.nn.one_hot(0, NUM_CONTEXTS, dtype=jnp.float32),
            terminal=jnp.zeros(NUM_CONTEXTS, bool),
            discount=jnp.asarray(params.discount, jnp.float32),
            observations=observations,
        )

    def tabular_index(self, state: EnvState) -> jax.Array:
        """The row of `state` in :meth:`tabular`: 1 + the opponent's previous move."""
        return state.previous_opponent_move + 1


    def state_space(self, params: EnvParams) -> spaces.Dict:
        return spaces.Dict(
            {
                "previous_opponent_move": spaces.Box(-1, NUM_MOVES - 1, (), jnp.int32),
                "agent_frequencies": spaces.Box(0.0, 1.0, (NUM_CONTEXTS, NUM_MOVES), jnp.float32),
                "time": spaces.Discrete(params.max_steps_in_episode + 1),
            }
        )
