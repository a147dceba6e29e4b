"""The contract every training loop meets: ``Trainer(init, update)`` and its ``Policy``.

An algorithm supplies ``init(key) -> state`` and ``update(state) -> (state, metrics)``;
:class:`Trainer` turns them into ``train(key) -> (state, metrics)`` whose whole loop is
one ``lax.scan`` over updates, so ``jax.jit(jax.vmap(trainer))(keys)`` trains many
seeds at once. ``trainer.run(state, n)`` continues a state for n more updates — the
same scan body, which is what makes checkpoint-and-resume exact (:mod:`pgjax.runs`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax

from pgjax._typing import PyTree

if TYPE_CHECKING:
    from pgjax.algos.networks import Head


class Policy(NamedTuple):
    """How a training state acts: the policy's network and where its parameters are.

    ``module.apply(params_of(state), obs)`` gives the action distribution's head
    (:mod:`pgjax.algos.networks`) — with ``has_critic``, the pair ``(head, V(s))``.
    """

    module: Any  # a flax module: obs -> head, or obs -> (head, value) with has_critic
    params_of: Callable[[Any], Any]  # training state -> the module's parameters
    has_critic: bool

    def head(self, params: PyTree, obs: jax.typing.ArrayLike) -> Head:
        """π(· | s) for `obs` (any leading batch shape)."""
        out = self.module.apply(params, obs)
        return out[0] if self.has_critic else out


@dataclasses.dataclass(frozen=True)
class Trainer:
    """``trainer(key) -> (state, metrics)``; metrics have a leading update axis.

    ``steps_per_update`` counts the environment steps each update simulates (for
    whole-episode samplers, those after an episode ended included); ``policy`` says
    how a state acts, for saving and evaluating what was trained.
    """

    init: Callable[[jax.Array], Any]
    update: Callable[[Any], tuple[Any, dict]]
    num_updates: int
    steps_per_update: int
    policy: Policy | None = None  # None: a trainer that cannot be saved as a policy

    def run(self, state: PyTree, num_updates: int) -> tuple[PyTree, dict[str, jax.Array]]:
        """`num_updates` more updates from `state`: ``(state, metrics)``."""
        return jax.lax.scan(lambda s, _: self.update(s), state, None, length=num_updates)

    def __call__(self, key: jax.Array) -> tuple[PyTree, dict[str, jax.Array]]:
        return self.run(self.init(key), self.num_updates)
