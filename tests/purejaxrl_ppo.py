"""PureJaxRL's PPO for discrete actions, transcribed to test the README's recipe inside it.

Written here from the published structure of luchris429/purejaxrl (``purejaxrl/ppo.py`` and
``purejaxrl/wrappers.py``): ``make_train(config)`` returns ``train(rng)``, which builds the
``ActorCritic`` network (two tanh MLPs of 64 units, orthogonal initialisation), the optax
chain (global-norm clipping, Adam with eps 1e-5, an optionally annealed learning rate) and
``NUM_ENVS`` gymnax environments under ``FlattenObservationWrapper`` and ``LogWrapper``,
then runs ``NUM_UPDATES`` of ``_update_step`` as one ``lax.scan``: ``_env_step`` scanned
over ``NUM_STEPS``, ``_calculate_gae`` on the time-major batch and the critic's value of the
last observation, and ``UPDATE_EPOCHS`` of ``_update_epoch``, each shuffling the flattened
batch and scanning ``_update_minbatch`` (clipped surrogate, clipped value loss, entropy
bonus, advantages normalised per minibatch) over ``NUM_MINIBATCHES``. The keys are split in
the same places and the same order, so a key gives the same run as PureJaxRL's.

Changes, each needed to test with the versions pgjax installs, none to the arithmetic:

- ``make_train(config, calculate_gae=None, adapt_env=None)``: ``calculate_gae`` replaces
  ``_calculate_gae`` (same arguments and returns, reading ``config`` itself), ``adapt_env``
  wraps gymnax's environment before PureJaxRL's wrappers (the README's gymnax 1.x adapter).
- ``train`` also returns each update's advantages, targets and its ``(total_loss, (value_loss,
  loss_actor, entropy))`` per epoch and minibatch, which PureJaxRL computes and drops.
- Left out: the ``DEBUG`` printing callback, and the wrappers ``ppo.py`` does not use
  (``BraxGymnaxWrapper`` among them, whose ``from brax import envs`` at the top of
  PureJaxRL's wrappers.py needs brax installed).
"""

import json
import pathlib
import re
import sys
import time
from functools import partial
from typing import Any, NamedTuple

import distrax
import flax.linen as nn
import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from flax.linen.initializers import constant, orthogonal
from flax.training.train_state import TrainState
from gymnax.environments import spaces

# ------------------------------------------------------------------------- wrappers.py


class GymnaxWrapper:
    """The base of PureJaxRL's wrappers: attributes it does not define come from the env."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)


class FlattenObservationWrapper(GymnaxWrapper):
    """Observations as vectors (a Box space of the product of the shape)."""

    def observation_space(self, params) -> spaces.Box:
        space = self._env.observation_space(params)
        assert isinstance(space, spaces.Box), "Only Box spaces are supported for now."
        return spaces.Box(
            low=space.low, high=space.high, shape=(np.prod(space.shape),), dtype=space.dtype
        )

    @partial(jax.jit, static_argnums=(0,))
    def reset(self, key, params=None):
        obs, state = self._env.reset(key, params)
        return jnp.reshape(obs, (-1,)), state

    @partial(jax.jit, static_argnums=(0,))
    def step(self, key, state, action, params=None):
        # PureJaxRL's five values: gymnax < 1.0's step
        obs, state, reward, done, info = self._env.step(key, state, action, params)
        return jnp.reshape(obs, (-1,)), state, reward, done, info


@struct.dataclass
class LogEnvState:
    env_state: Any
    episode_returns: float
    episode_lengths: int
    returned_episode_returns: float
    returned_episode_lengths: int
    timestep: int


class LogWrapper(GymnaxWrapper):
    """Running episode return and length, and those of the last finished episode, in info."""

    @partial(jax.jit, static_argnums=(0,))
    def reset(self, key, params=None):
        obs, env_state = self._env.reset(key, params)
        return obs, LogEnvState(env_state, 0, 0, 0, 0, 0)

    @partial(jax.jit, static_argnums=(0,))
    def step(self, key, state, action, params=None):
        obs, env_state, reward, done, info = self._env.step(key, state.env_state, action, params)
        episode_return = state.episode_returns + reward
        episode_length = state.episode_lengths + 1
        state = LogEnvState(
            env_state=env_state,
            episode_returns=episode_return * (1 - done),
            episode_lengths=episode_length * (1 - done),
            returned_episode_returns=state.returned_episode_returns * (1 - done)
            + episode_return * done,
            returned_episode_lengths=state.returned_episode_lengths * (1 - done)
            + episode_length * done,
            timestep=state.timestep + 1,
        )
        info["returned_episode_returns"] = state.returned_episode_returns
        info["returned_episode_lengths"] = state.returned_episode_lengths
        info["timestep"] = state.timestep
        info["returned_episode"] = done
        return obs, state, reward, done, info


# ------------------------------------------------------------------------------- ppo.py


class ActorCritic(nn.Module):
    action_dim: int
    activation: str = "tanh"

    @nn.compact
    def __call__(self, x):
        act = nn.relu if self.activation == "relu" else nn.tanh

        def dense(features, scale):
            return nn.Dense(features, kernel_init=orthogonal(scale), bias_init=constant(0.0))

        logits = act(dense(64, np.sqrt(2))(x))
        logits = act(dense(64, np.sqrt(2))(logits))
        logits = dense(self.action_dim, 0.01)(logits)
        critic = act(dense(64, np.sqrt(2))(x))
        critic = act(dense(64, np.sqrt(2))(critic))
        critic = dense(1, 1.0)(critic)
        return distrax.Categorical(logits=logits), jnp.squeeze(critic, axis=-1)


class Transition(NamedTuple):
    done: jnp.ndarray
    action: jnp.ndarray
    value: jnp.ndarray
    reward: jnp.ndarray
    log_prob: jnp.ndarray
    obs: jnp.ndarray
    info: Any


def purejaxrl_calculate_gae(config):
    """PureJaxRL's ``_calculate_gae``: a reverse scan carrying (gae, next value)."""

    def _calculate_gae(traj_batch, last_val):
        def _get_advantages(gae_and_next_value, transition):
            gae, next_value = gae_and_next_value
            not_done = 1 - transition.done
            delta = transition.reward + config["GAMMA"] * next_value * not_done - transition.value
            gae = delta + config["GAMMA"] * config["GAE_LAMBDA"] * not_done * gae
            return (gae, transition.value), gae

        _, advantages = jax.lax.scan(
            _get_advantages,
            (jnp.zeros_like(last_val), last_val),
            traj_batch,
            reverse=True,
            unroll=16,
        )
        return advantages, advantages + traj_batch.value

    return _calculate_gae


def make_train(config, calculate_gae=None, adapt_env=None):
    config["NUM_UPDATES"] = config["TOTAL_TIMESTEPS"] // config["NUM_STEPS"] // config["NUM_ENVS"]
    config["MINIBATCH_SIZE"] = config["NUM_ENVS"] * config["NUM_STEPS"] // config["NUM_MINIBATCHES"]
    env, env_params = gymnax.make(config["ENV_NAME"])
    if adapt_env is not None:
        env = adapt_env(env)
    env = LogWrapper(FlattenObservationWrapper(env))

    def linear_schedule(count):
        updates_done = count // (config["NUM_MINIBATCHES"] * config["UPDATE_EPOCHS"])
        return config["LR"] * (1.0 - updates_done / config["NUM_UPDATES"])

    gae_fn = purejaxrl_calculate_gae(config) if calculate_gae is None else calculate_gae

    def train(rng):
        network = ActorCritic(env.action_space(env_params).n, activation=config["ACTIVATION"])
        rng, _rng = jax.random.split(rng)
        network_params = network.init(_rng, jnp.zeros(env.observation_space(env_params).shape))
        learning_rate = linear_schedule if config["ANNEAL_LR"] else config["LR"]
        tx = optax.chain(
            optax.clip_by_global_norm(config["MAX_GRAD_NORM"]),
            optax.adam(learning_rate=learning_rate, eps=1e-5),
        )
        train_state = TrainState.create(apply_fn=network.apply, params=network_params, tx=tx)

        rng, _rng = jax.random.split(rng)
        reset_rng = jax.random.split(_rng, config["NUM_ENVS"])
        obsv, env_state = jax.vmap(env.reset, in_axes=(0, None))(reset_rng, env_params)

        def _update_step(runner_state, unused):
            def _env_step(runner_state, unused):
                train_state, env_state, last_obs, rng = runner_state
                rng, _rng = jax.random.split(rng)
                pi, value = network.apply(train_state.params, last_obs)
                action = pi.sample(seed=_rng)
                log_prob = pi.log_prob(action)
                rng, _rng = jax.random.split(rng)
                rng_step = jax.random.split(_rng, config["NUM_ENVS"])
                obsv, env_state, reward, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                    rng_step, env_state, action, env_params
                )
                transition = Transition(done, action, value, reward, log_prob, last_obs, info)
                return (train_state, env_state, obsv, rng), transition

            runner_state, traj_batch = jax.lax.scan(
                _env_step, runner_state, None, config["NUM_STEPS"]
            )
            train_state, env_state, last_obs, rng = runner_state
            _, last_val = network.apply(train_state.params, last_obs)
            advantages, targets = gae_fn(traj_batch, last_val)

            def _update_epoch(update_state, unused):
                def _update_minbatch(train_state, batch_info):
                    traj_batch, advantages, targets = batch_info

                    def _loss_fn(params, traj_batch, gae, targets):
                        pi, value = network.apply(params, traj_batch.obs)
                        log_prob = pi.log_prob(traj_batch.action)
                        clip = config["CLIP_EPS"]
                        value_clipped = traj_batch.value + (value - traj_batch.value).clip(
                            -clip, clip
                        )
                        value_loss = (
                            0.5
                            * jnp.maximum(
                                jnp.square(value - targets), jnp.square(value_clipped - targets)
                            ).mean()
                        )
                        ratio = jnp.exp(log_prob - traj_batch.log_prob)
                        gae = (gae - gae.mean()) / (gae.std() + 1e-8)
                        loss_actor = -jnp.minimum(
                            ratio * gae, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * gae
                        ).mean()
                        entropy = pi.entropy().mean()
                        total_loss = (
                            loss_actor
                            + config["VF_COEF"] * value_loss
                            - config["ENT_COEF"] * entropy
                        )
                        return total_loss, (value_loss, loss_actor, entropy)

                    grad_fn = jax.value_and_grad(_loss_fn, has_aux=True)
                    total_loss, grads = grad_fn(train_state.params, traj_batch, advantages, targets)
                    return train_state.apply_gradients(grads=grads), total_loss

                train_state, traj_batch, advantages, targets, rng = update_state
                rng, _rng = jax.random.split(rng)
                batch_size = config["MINIBATCH_SIZE"] * config["NUM_MINIBATCHES"]
                assert batch_size == config["NUM_STEPS"] * config["NUM_ENVS"], (
                    "batch size must be equal to number of steps * number of envs"
                )
                permutation = jax.random.permutation(_rng, batch_size)
                batch = jax.tree_util.tree_map(
                    lambda x: x.reshape((batch_size,) + x.shape[2:]),
                    (traj_batch, advantages, targets),
                )
                shuffled = jax.tree_util.tree_map(lambda x: jnp.take(x, permutation, axis=0), batch)
                minibatches = jax.tree_util.tree_map(
                    lambda x: jnp.reshape(x, [config["NUM_MINIBATCHES"], -1] + list(x.shape[1:])),
                    shuffled,
                )
                train_state, total_loss = jax.lax.scan(_update_minbatch, train_state, minibatches)
                return (train_state, traj_batch, advantages, targets, rng), total_loss

            update_state = (train_state, traj_batch, advantages, targets, rng)
            update_state, loss_info = jax.lax.scan(
                _update_epoch, update_state, None, config["UPDATE_EPOCHS"]
            )
            train_state, rng = update_state[0], update_state[-1]
            runner_state = (train_state, env_state, last_obs, rng)
            return runner_state, (traj_batch.info, advantages, targets, loss_info)

        rng, _rng = jax.random.split(rng)
        runner_state = (train_state, env_state, obsv, _rng)
        runner_state, (metric, advantages, targets, losses) = jax.lax.scan(
            _update_step, runner_state, None, config["NUM_UPDATES"]
        )
        return {
            "runner_state": runner_state,
            "metrics": metric,
            "advantages": advantages,
            "targets": targets,
            "losses": losses,
        }

    return train


# PureJaxRL's CartPole-v1 settings (ppo.py's __main__), DEBUG off
CONFIG = {
    "LR": 2.5e-4,
    "NUM_ENVS": 4,
    "NUM_STEPS": 128,
    "TOTAL_TIMESTEPS": 5e5,
    "UPDATE_EPOCHS": 4,
    "NUM_MINIBATCHES": 4,
    "GAMMA": 0.99,
    "GAE_LAMBDA": 0.95,
    "CLIP_EPS": 0.2,
    "ENT_COEF": 0.01,
    "VF_COEF": 0.5,
    "MAX_GRAD_NORM": 0.5,
    "ACTIVATION": "tanh",
    "ENV_NAME": "CartPole-v1",
    "ANNEAL_LR": True,
}


# ------------------------------------------------------------------------ the README's


def readme_recipe(config):
    """The README's PureJaxRL blocks, run: its ``_calculate_gae`` (reading ``config``) and
    its gymnax ≥ 1.0 adapter ``GymnaxFiveValues``."""
    readme = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    namespace = {"config": config}
    for marker in ("def _calculate_gae", "class GymnaxFiveValues"):
        (block,) = [b for b in blocks if marker in b]
        exec(compile(block, "README.md", "exec"), namespace)
    return namespace["_calculate_gae"], namespace["GymnaxFiveValues"]


def measure(seeds=range(5), same_batches_key=30):
    """The README's figures: PureJaxRL's CartPole-v1 settings, its GAE against the recipe's.

    1. One training from ``same_batches_key`` with PureJaxRL's GAE, the recipe's computed
       beside it on every batch: how many advantages differ, and by how much.
    2. Two trainings from each key of ``seeds``, one with each GAE: the first update whose
       rollout differs (the curves part there), and the mean episode return over the last
       50 updates.
    """
    config = dict(CONFIG, TOTAL_TIMESTEPS=int(CONFIG["TOTAL_TIMESTEPS"]))
    pgjax_gae, adapter = readme_recipe(config)
    theirs = purejaxrl_calculate_gae(config)
    pairs = []

    def both(traj_batch, last_val):
        advantages, targets = theirs(traj_batch, last_val)
        mine, _ = pgjax_gae(traj_batch, last_val)
        jax.debug.callback(lambda a, b: pairs.append((a, b)), advantages, mine, ordered=True)
        return advantages, targets

    start = time.time()
    jax.block_until_ready(
        jax.jit(make_train(config, both, adapter))(jax.random.PRNGKey(same_batches_key))
    )
    a, b = (np.stack([np.asarray(p[i]) for p in pairs]) for i in (0, 1))
    report = {
        "config": {k: config[k] for k in ("NUM_ENVS", "NUM_STEPS", "NUM_UPDATES")},
        "same_batches": {
            "key": same_batches_key,
            "entries": int(a.size),
            "differ": int((a != b).sum()),
            "max_abs_diff": float(np.abs(a - b).max()),
        },
        "same_key": [],
    }
    trains = [jax.jit(make_train(config, gae, adapter)) for gae in (None, pgjax_gae)]
    for seed in seeds:
        ref, mine = (train(jax.random.PRNGKey(seed)) for train in trains)
        obs = [np.asarray(out["metrics"]["final_observation"]) for out in (ref, mine)]
        same = (obs[0] == obs[1]).reshape(obs[0].shape[0], -1).all(axis=1)
        returns = [
            float(np.asarray(out["metrics"]["returned_episode_returns"])[-50:].mean())
            for out in (ref, mine)
        ]
        report["same_key"].append(
            {
                "key": seed,
                "parts_after_updates": None if same.all() else int(np.argmin(same)),
                "last_50_updates_return": {"purejaxrl": returns[0], "pgjax": returns[1]},
            }
        )
    report["seconds"] = round(time.time() - start)
    report["jax"] = jax.__version__
    return report


if __name__ == "__main__":
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # this checkout's pgjax
    json.dump(measure(), sys.stdout, indent=1)
    print()
