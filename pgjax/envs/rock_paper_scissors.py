"""Repeated rock–paper–scissors against an opponent given in the parameters.

The point of the example in Silver, UCL RL course (2015), lecture 7 "Policy Gradient"
(also the UCLA course notes, Week 5 "Policy Optimization I: Policy Gradient and
Actor-Critic"): a deterministic policy is easily exploited, and the uniform random
policy is optimal, the Nash equilibrium. Here as a continuing game, one round a step,
cut only by the time limit ``max_steps_in_episode`` (default 100 rounds).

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

One definition, :meth:`RockPaperScissors.table`, gives both the steps and the exact MDP:
the table of a round against an opponent who plays the mixed strategy q_s in context s
(0 = first round, 1 + o = the opponent last played o) has P(1 + o | s, a) = q_s(o) and
r(s, a, 1 + o) = PAYOFF[a, o], so r(s, a) = Σₒ q_s(o) PAYOFF[a, o]. The fixed opponent
has q_s = ``opponent_strategy`` in every context and every round: a continuing MDP with
four states, the one :meth:`~RockPaperScissors.tabular` returns. The best responder has
q_s = e_{b(s)}, b(s) = argmaxₒ −Σₐ f_s(a) PAYOFF[a, o], from the frequencies f it carries
in the state: each round is a draw from the table of that round, but the table changes
as f adapts (the agent and the opponent together are a Markov chain on a continuum of
f), so there is no stationary tabular MDP for it and ``tabular`` refuses.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from pgjax.envs._small_world import SmallWorld, WorldTable
from pgjax.exact import TabularMDP

ROCK, PAPER, SCISSORS = 0, 1, 2
NUM_MOVES = 3
NUM_CONTEXTS = NUM_MOVES + 1  # "first round" and the opponent's three previous moves

# PAYOFF[a, o]: the agent's reward for playing a against o.
PAYOFF = np.array([[0, -1, 1], [1, 0, -1], [-1, 1, 0]], dtype=np.float32)


@struct.dataclass
class EnvState(environment.EnvState):
    time: jax.Array  # int32: rounds played in this episode
    previous_opponent_move: jax.Array  # int32, −1 before the first round
    agent_frequencies: jax.Array  # [4, 3]: per context, weighted frequency of agent moves


@struct.dataclass
class EnvParams(environment.EnvParams):
    opponent_strategy: jax.Array = struct.field(
        default_factory=lambda: jnp.array([0.5, 0.25, 0.25], jnp.float32)
    )
    best_responds: bool = struct.field(pytree_node=False, default=False)
    adaptation_rate: float = 0.5
    discount: float = 0.99  # γ of the task (used by `tabular`; rewards are undiscounted)
    max_steps_in_episode: int = 100


def _initial_frequencies() -> jax.Array:
    return jnp.full((NUM_CONTEXTS, NUM_MOVES), 1.0 / NUM_MOVES, jnp.float32)


class RockPaperScissors(SmallWorld):
    """Repeated rock–paper–scissors; see the module docstring."""

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    def table(self, params: EnvParams, state: EnvState | None = None) -> WorldTable:
        """The round's table: the opponent plays q_s in context s (module docstring).

        For the best responder q_s is its best response to the frequencies in `state`
        (the uniform ones it starts from when `state` is None).
        """
        if params.best_responds:
            frequencies = _initial_frequencies() if state is None else state.agent_frequencies
            best = jnp.argmax(-(frequencies @ jnp.asarray(PAYOFF)), axis=-1)
            strategies = jax.nn.one_hot(best, NUM_MOVES)
        else:
            strategies = jnp.broadcast_to(params.opponent_strategy, (NUM_CONTEXTS, NUM_MOVES))
        next_context = jnp.pad(strategies, ((0, 0), (1, 0)))  # [s, s'] = q_s(s' − 1)
        payoff = jnp.pad(jnp.asarray(PAYOFF), ((0, 0), (1, 0)))  # [a, s'] = PAYOFF[a, s' − 1]
        return WorldTable(
            transitions=jnp.repeat(next_context[:, None], NUM_MOVES, axis=1),
            rewards=jnp.broadcast_to(payoff, (NUM_CONTEXTS, NUM_MOVES, NUM_CONTEXTS)),
            start=jax.nn.one_hot(0, NUM_CONTEXTS),
            terminal=jnp.zeros(NUM_CONTEXTS, bool),
            discount=params.discount,
            observations=jnp.eye(NUM_CONTEXTS, NUM_MOVES, k=-1),
        )

    def tabular(self, params: EnvParams) -> TabularMDP:
        """The exact continuing MDP against the fixed opponent, as :class:`TabularMDP`.

        Raises:
          ValueError: for the best-responding opponent, which has no such MDP.
        """
        if params.best_responds:
            raise ValueError(
                "RockPaperScissors.tabular: the best-responding opponent keeps its "
                "estimate of the agent's play in the state (a continuum), so there is no "
                "stationary tabular MDP; use best_responds=False (a fixed opponent)"
            )
        return super().tabular(params)

    def tabular_index(self, state: EnvState) -> jax.Array:
        """The row of `state` in :meth:`table`: 1 + the opponent's previous move."""
        return state.previous_opponent_move + 1

    def make_state(
        self,
        index: jax.Array,
        time: jax.Array,
        previous: environment.EnvState | None = None,
        action: jax.Array | None = None,
        params: environment.EnvParams | None = None,
    ) -> EnvState:
        """Context `index`; the opponent's frequencies move toward the agent's `action`,
        f_s ← (1 − α) f_s + α e_a in the context s of `previous` (uniform after a reset)."""
        if previous is None:
            frequencies = _initial_frequencies()
        else:
            context = self.tabular_index(previous)
            old = previous.agent_frequencies[context]
            played = jax.nn.one_hot(action, NUM_MOVES, dtype=old.dtype)
            assert params is not None, "make_state(previous=…) needs the params"
            rate = params.adaptation_rate
            frequencies = previous.agent_frequencies.at[context].set(
                (1.0 - rate) * old + rate * played
            )
        return EnvState(time=time, previous_opponent_move=index - 1, agent_frequencies=frequencies)

    def state_space(self, params: EnvParams) -> spaces.Dict:
        return spaces.Dict(
            {
                "previous_opponent_move": spaces.Box(-1, NUM_MOVES - 1, (), jnp.int32),
                "agent_frequencies": spaces.Box(0.0, 1.0, (NUM_CONTEXTS, NUM_MOVES), jnp.float32),
                "time": spaces.Discrete(params.max_steps_in_episode + 1),
            }
        )
