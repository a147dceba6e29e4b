"""The algorithm layer: compiled training loops built from the estimator layer.

Each algorithm module has a frozen ``Config`` dataclass and
``make_train(config, env, env_params) -> Trainer``, where ``trainer(key)`` runs the
whole training loop as one ``lax.scan``::

    import jax, pgjax
    env, params = pgjax.envs.make("CartPole-v1")
    trainer = pgjax.algos.ppo.make_train(pgjax.algos.ppo.PPOConfig(), env, params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(0), 8))

:mod:`pgjax.runs` trains the seeds of any trainer over many devices and hosts
(``pgjax.runs.sharding.train``), and checkpoints, resumes, reports and saves its runs.
"""

from pgjax.algos import (
    a2c,
    a3c,
    actor_critic,
    apg,
    cem,
    config,
    dpg,
    es,
    group,
    impala,
    layout,
    learner,
    networks,
    offpolicy_ac,
    population,
    ppo,
    reinforce,
    replay,
    rollout,
    trainer,
    trpo,
)
from pgjax.algos.trainer import Trainer

__all__ = [
    "Trainer",
    "a2c",
    "a3c",
    "actor_critic",
    "apg",
    "cem",
    "config",
    "dpg",
    "es",
    "group",
    "impala",
    "layout",
    "learner",
    "networks",
    "offpolicy_ac",
    "population",
    "ppo",
    "reinforce",
    "replay",
    "rollout",
    "trainer",
    "trpo",
]
