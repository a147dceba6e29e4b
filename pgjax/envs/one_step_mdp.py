"""One-step MDPs (contextual bandits), the first worked policy-gradient example.

Each episode draws a context s ~ d(s), the agent acts once, receives r = R(s, a) + σε
with ε ~ N(0, 1), and the episode terminates (Silver, UCL RL course (2015), lecture 7
"Policy Gradient", "One-Step MDPs", and the UCLA course notes, Week 5 "Policy
Optimization I: Policy Gradient and Actor-Critic", "Policy Gradient for One-Step MDPs":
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

The world is its table, :meth:`OneStepMDP.table`: the S contexts and one terminal state
S, P(S | s, a) = 1, r(s, a) = R(s, a) with noise σ, start distribution d; the generic
:class:`~pgjax.envs._small_world.SmallWorld` makes the gymnax environment and the exact
MDP from it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment

from pgjax.envs._small_world import SmallWorld, WorldTable


def _default_rewards(num_contexts: int, num_actions: int) -> jax.Array:
    """R(s, a) = 1 if a = s mod A else 0."""
    best = jnp.arange(num_contexts) % num_actions
    return jax.nn.one_hot(best, num_actions, dtype=jnp.float32)


@struct.dataclass
class EnvState(environment.EnvState):
    time: jax.Array  # int32: steps taken in this episode (0 or 1)
    context: jax.Array  # int32 in 0..S−1, or S (terminal) after the step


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

    state_type = EnvState
    index_field = "context"
    deterministic_transitions = True  # every action ends the episode

    def __init__(self, num_contexts: int = 2, num_actions: int = 2) -> None:
        super().__init__()
        if num_contexts < 1 or num_actions < 1:
            raise ValueError(
                f"OneStepMDP needs at least one context and one action, got "
                f"num_contexts={num_contexts}, num_actions={num_actions}"
            )
        self.num_contexts = int(num_contexts)
        self._num_actions = int(num_actions)

    @property
    def default_params(self) -> EnvParams:
        return EnvParams(
            context_probs=jnp.full((self.num_contexts,), 1.0 / self.num_contexts, jnp.float32),
            mean_rewards=_default_rewards(self.num_contexts, self._num_actions),
        )

    def check_params(self, params: EnvParams) -> None:
        """The tables have this environment's shapes (raises ValueError naming the field)."""
        expected = {
            "context_probs": (self.num_contexts,),
            "mean_rewards": (self.num_contexts, self._num_actions),
        }
        for field, shape in expected.items():
            actual = jnp.shape(getattr(params, field))
            if actual != shape:
                raise ValueError(
                    f"OneStepMDP({self.num_contexts}, {self._num_actions}): "
                    f"`params.{field}` must have shape {shape}, got {actual}"
                )

    def table(self, params: EnvParams, state: EnvState | None = None) -> WorldTable:
        """The S contexts and the terminal state S; every action leads to S."""
        del state
        self.check_params(params)
        num_states = self.num_contexts + 1
        terminal = jnp.arange(num_states) == self.num_contexts
        return WorldTable(
            transitions=jnp.broadcast_to(terminal, (num_states, self._num_actions, num_states)),
            rewards=jnp.pad(jnp.asarray(params.mean_rewards), ((0, 1), (0, 0))),
            start=jnp.pad(jnp.asarray(params.context_probs), (0, 1)),
            terminal=terminal,
            discount=params.discount,
            observations=jnp.eye(num_states, self.num_contexts),
            reward_noise_std=params.reward_noise_std,
        )
