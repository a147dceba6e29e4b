"""One gymnax environment for every small world, generated from the world's table.

A small world is a finite MDP (Sutton & Barto 2018, §3.1) written down once, as the
arrays of a :class:`WorldTable`: P(s' | s, a), the reward r(s, a, s') (or r(s, a)) plus
zero-mean Gaussian noise σε, the start distribution μ, the terminal mask, the discount
γ and the observation O[s] of every state; the action count is the table's A and the
time limit is ``params.max_steps_in_episode``. A world is a :class:`SmallWorld` with a
``table(params)`` method, and everything else is derived from it:

- ``reset``: s₀ ~ μ, observation O[s₀];
- ``step``: s' ~ P(· | s, a) (looked up where the world declares every row one-hot),
  reward r(s, a, s') + σε with ε ~ N(0, 1), ``terminated`` = terminal[s'], observation
  O[s']; gymnax truncates once ``time ≥ max_steps_in_episode`` and auto-resets;
- ``tabular(params)``: the :class:`pgjax.exact.TabularMDP` with the expected reward
  r(s, a) = Σ_s' P(s' | s, a) r(s, a, s') (Sutton & Barto 2018, eqs. 3.5–3.6), zero on
  terminal rows.

So rollouts and :mod:`pgjax.exact` agree by construction. A world whose table changes
from step to step (an adapting opponent) reads the extra state it carries in
``table(params, state)`` and updates it in :meth:`SmallWorld.make_state`.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment, spaces

from pgjax.exact import TabularMDP


class WorldTable(NamedTuple):
    """A small world with S states and A actions, as arrays.

    Attributes:
      transitions: ``[S, A, S]`` P(s' | s, a); each ``transitions[s, a]`` sums to 1.
      rewards: ``[S, A, S]`` r(s, a, s'), the mean reward of the step s →a→ s', or
        ``[S, A]`` r(s, a) where it does not depend on s'.
      start: ``[S]`` start distribution μ, on non-terminal states.
      terminal: ``[S]`` bool: episodes end on entering these states.
      discount: scalar γ in [0, 1].
      observations: ``[S, *obs_shape]`` float32 O[s], what the agent sees in state s.
      reward_noise_std: scalar σ of the Gaussian noise added to every reward.
    """

    transitions: jax.Array
    rewards: jax.Array
    start: jax.Array
    terminal: jax.Array
    discount: jax.Array | float
    observations: jax.Array
    reward_noise_std: jax.Array | float = 0.0

    def arrays(self) -> WorldTable:
        """The table as jax arrays: float32, and a bool terminal mask."""
        return WorldTable(*(jnp.asarray(x, jnp.float32) for x in self))._replace(
            terminal=jnp.asarray(self.terminal, bool)
        )

    def reward(self, s: jax.Array, a: jax.Array, s_next: jax.Array) -> jax.Array:
        """The mean reward r(s, a, s') of one step (of a table of :meth:`arrays`)."""
        return self.rewards[s, a, s_next] if self.rewards.ndim == 3 else self.rewards[s, a]

    def mdp(self) -> TabularMDP:
        """The exact MDP, with r(s, a) = Σ_s' P(s' | s, a) r(s, a, s')."""
        table = self.arrays()
        rewards = table.rewards
        if rewards.ndim == 3:
            rewards = jnp.sum(table.transitions * rewards, axis=-1)
        return TabularMDP(
            transitions=table.transitions,
            rewards=jnp.where(table.terminal[:, None], 0.0, rewards),
            start=table.start,
            terminal=table.terminal,
            discount=jnp.asarray(table.discount),  # already an array: asarray is for mypy
            observations=table.observations,
        )


def _is_static_zero(value: jax.Array | float) -> bool:
    """Whether `value` is a zero known when tracing: a number, not a traced array.

    Adding σε with σ = 0 adds exactly ±0.0, which changes no reward, so skipping the
    draw gives the same rewards bit for bit."""
    try:
        return float(value) == 0.0
    except (TypeError, jax.errors.ConcretizationTypeError):
        return False


@struct.dataclass
class EnvState(environment.EnvState):
    time: jax.Array  # int32: steps taken in this episode
    index: jax.Array  # int32: the row of the state in the world's table


class SmallWorld(environment.Environment):
    """The gymnax environment of ``table(params)``; see the module docstring.

    Subclasses define ``default_params`` (an ``EnvParams`` with ``max_steps_in_episode``)
    and ``table``; a world keeps its own state class by naming it in ``state_type`` and
    the field that holds the row in ``index_field``. Observations lie in [0, 1].
    """

    state_type: type = EnvState
    index_field: str = "index"
    # Every row P(·|s, a) of the world's table is one-hot: the step looks s' up instead of
    # drawing it, the same s' for every key (jax.random.choice on a one-hot p returns its
    # index), at a fraction of the cost: the draw is most of a step of these worlds.
    deterministic_transitions: bool = False

    def table(
        self, params: environment.EnvParams, state: environment.EnvState | None = None
    ) -> WorldTable:
        """The world under `params` (in `state`, for a world whose table changes)."""
        raise NotImplementedError

    def _arrays(
        self, params: environment.EnvParams, state: environment.EnvState | None = None
    ) -> WorldTable:
        return self.table(params, state).arrays()

    @functools.cached_property
    def _shapes(self) -> WorldTable:
        return jax.eval_shape(self._arrays, self.default_params)

    @property
    def num_actions(self) -> int:
        return self._shapes.transitions.shape[1]

    @property
    def num_states(self) -> int:
        return self._shapes.transitions.shape[0]

    def make_state(
        self,
        index: jax.Array,
        time: jax.Array,
        previous: environment.EnvState | None = None,
        action: jax.Array | None = None,
        params: environment.EnvParams | None = None,
    ) -> environment.EnvState:
        """The state in row `index` after `time` steps, reached from `previous` by
        `action` (both None after a reset)."""
        del previous, action, params
        return self.state_type(time=time, **{self.index_field: index})

    def tabular_index(self, state: environment.EnvState) -> jax.Array:
        """The row of `state` in :meth:`tabular`."""
        return getattr(state, self.index_field)

    def tabular(self, params: environment.EnvParams) -> TabularMDP:
        """The exact MDP of the world, as :class:`pgjax.exact.TabularMDP`."""
        return self.table(params).mdp()

    def reset_env(
        self, key: jax.Array, params: environment.EnvParams
    ) -> tuple[jax.Array, environment.EnvState]:
        """s₀ ~ μ."""
        start = self._arrays(params).start
        index = jax.random.choice(key, self.num_states, p=start).astype(jnp.int32)
        state = self.make_state(index, jnp.asarray(0, jnp.int32), params=params)
        return self.observe(key, state, None, params), state

    def step_env(
        self,
        key: jax.Array,
        state: environment.EnvState,
        action: jax.Array | int,
        params: environment.EnvParams,
    ) -> tuple[jax.Array, environment.EnvState, jax.Array, jax.Array, dict[Any, Any]]:
        """s' ~ P(· | s, a), reward r(s, a, s') + σε, terminated if s' is terminal."""
        written = self.table(params, state)
        table = written.arrays()
        index = self.tabular_index(state)
        action = jnp.asarray(action, jnp.int32)
        next_key, noise_key = jax.random.split(key)  # unused keys: compiled away
        if self.deterministic_transitions:  # P(·|s, a) one-hot: the draw could only give this
            next_index = jnp.argmax(table.transitions[index, action]).astype(jnp.int32)
        else:
            next_index = jax.random.choice(
                next_key, self.num_states, p=table.transitions[index, action]
            ).astype(jnp.int32)
        reward = table.reward(index, action, next_index)
        if not _is_static_zero(written.reward_noise_std):  # no draw where σ is a written 0
            reward = reward + table.reward_noise_std * jax.random.normal(noise_key, (), jnp.float32)
        next_state = self.make_state(next_index, state.time + 1, state, action, params)
        observation = table.observations[next_index]
        return observation, next_state, reward, table.terminal[next_index], {}

    def observe(
        self,
        key: jax.Array,
        state: environment.EnvState,
        action: jax.typing.ArrayLike | None,
        params: environment.EnvParams,
    ) -> jax.Array:
        """O[s], the table's row of the state."""
        del key, action
        return self._arrays(params, state).observations[self.tabular_index(state)]

    def is_terminated(
        self, state: environment.EnvState, params: environment.EnvParams
    ) -> jax.Array:
        """terminal[s]."""
        return self._arrays(params, state).terminal[self.tabular_index(state)]

    def action_space(self, params: environment.EnvParams | None = None) -> spaces.Discrete:
        del params
        return spaces.Discrete(self.num_actions)

    def observation_space(self, params: environment.EnvParams | None) -> spaces.Box:
        del params
        return spaces.Box(0.0, 1.0, self._shapes.observations.shape[1:], jnp.float32)

    def state_space(self, params: environment.EnvParams) -> spaces.Dict:
        return spaces.Dict(
            {
                self.index_field: spaces.Discrete(self.num_states),
                "time": spaces.Discrete(params.max_steps_in_episode + 1),
            }
        )
