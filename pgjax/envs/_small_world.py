"""The surface the small worlds share: a discrete action set, a [0, 1] feature vector
as observation, and their class name as the gymnax name."""

from __future__ import annotations

import jax.numpy as jnp
from gymnax.environments import environment, spaces


class SmallWorld(environment.Environment):
    """A gymnax environment with ``num_actions`` actions and ``observation_size`` features."""

    num_actions: int
    observation_size: int

    @property
    def name(self) -> str:
        return type(self).__name__

    def action_space(self, params=None) -> spaces.Discrete:
        del params
        return spaces.Discrete(self.num_actions)

    def observation_space(self, params) -> spaces.Box:
        del params
        return spaces.Box(0.0, 1.0, (self.observation_size,), jnp.float32)
