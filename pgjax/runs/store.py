"""A training run on disk: what it is, its checkpoints, and the policy it leaves behind.

A run folder (``pgjax train … --out DIR``) holds

- ``run.json``: the run's identity — algorithm, environment, config, seeds, pgjax
  version — written before training starts, and its status (``running``,
  ``interrupted``, ``finished``);
- ``policy.msgpack``: the final policy of every seed, written by every run, checkpointed
  or not: the parameters (stacked over seeds) and what is needed to rebuild the network,
  in the checksummed format of :mod:`pgjax.runs.checkpoint` (msgpack, never pickle);
- ``checkpoints/``: with ``--checkpoint-every``, the training state every K updates.

:func:`load` reads a run folder (its final policy), a policy file or one of its
checkpoints into a :class:`SavedPolicy`: the network, the parameters, and an ``act``
function for your own code. ::

    saved = pgjax.runs.store.load("runs/ppo")
    action = saved.act(saved.params_of_seed(0), obs, key)            # one seed's policy
    head = saved.policy.head(saved.params_of_seed(0), obs)           # its distribution
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pgjax import output
from pgjax._typing import PyTree
from pgjax.algos import networks, population
from pgjax.algos.trainer import Policy
from pgjax.runs import checkpoint, registry

if TYPE_CHECKING:
    from gymnax.environments import environment

RUN_FILE = "run.json"
POLICY_FILE = "policy.msgpack"
CHECKPOINTS = "checkpoints"
POLICY_FORMAT = "pgjax-policy/1"


class RunError(ValueError):
    """A run folder or policy file that cannot be used; the message names it."""


class RunSpec(NamedTuple):
    """What identifies a run: rebuilding its trainer from these gives the same program."""

    algo: str
    env: str
    config: Any  # the algorithm's config dataclass
    seeds: tuple[int, ...]

    def as_dict(self) -> dict[str, Any]:
        return {
            "algo": self.algo,
            "env": self.env,
            "config": registry.config_as_dict(self.config),
            "seeds": list(self.seeds),
        }

    def same_run(self, other: RunSpec) -> bool:
        """Equal by content (:func:`pgjax.runs.checkpoint.canonical`: field order and
        number format aside) but for total_timesteps, which a resumed run may extend."""
        mine, theirs = self.as_dict(), other.as_dict()
        mine["config"].pop("total_timesteps")
        theirs["config"].pop("total_timesteps")
        return checkpoint.canonical(mine) == checkpoint.canonical(theirs)


def _version() -> str:
    import pgjax

    return pgjax.__version__


def spec_from_dict(source: str | os.PathLike[str], fields: dict) -> RunSpec:
    try:
        return RunSpec(
            fields["algo"],
            fields["env"],
            registry.config_from_dict(fields["algo"], fields["config"]),
            tuple(int(seed) for seed in fields["seeds"]),
        )
    except (KeyError, TypeError, ValueError) as error:
        raise RunError(f"{source}: not a description of a pgjax run ({error})") from None


def read_spec(directory: str | os.PathLike[str]) -> RunSpec | None:
    """The run described by ``DIR/run.json``, None if there is none."""
    path = pathlib.Path(directory) / RUN_FILE
    if not path.exists():
        return None
    try:
        fields = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise RunError(f"{path}: unreadable ({error})") from None
    if not isinstance(fields, dict):
        raise RunError(f"{path}: not a description of a pgjax run")
    return spec_from_dict(path, fields)


def write_status(
    directory: str | os.PathLike[str], spec: RunSpec, status: str, **details: Any
) -> None:
    """``DIR/run.json``: the run's identity, the pgjax version and its `status`."""
    contents = {**spec.as_dict(), "pgjax_version": _version(), "status": status, **details}
    output.write_bytes(
        pathlib.Path(directory) / RUN_FILE, (json.dumps(contents, indent=1) + "\n").encode()
    )


def save_policy(
    path: str | os.PathLike[str], spec: RunSpec, params: PyTree, *, step: int
) -> pathlib.Path:
    """The policy parameters of every seed (leading seed axis) and `spec`, to `path`."""
    contents = {
        "pgjax_version": _version(),
        **spec.as_dict(),
        "config": json.dumps(registry.config_as_dict(spec.config)),
        "step": int(step),
        "params": {name: np.asarray(leaf) for name, leaf in checkpoint.flatten(params).items()},
    }
    return output.write_bytes(path, checkpoint.encode(contents, POLICY_FORMAT))


class SavedPolicy(NamedTuple):
    """A trained policy read back: its network, the parameters of every seed, its run."""

    spec: RunSpec
    env: Any
    env_params: Any
    policy: Policy  # policy.head(params, obs) -> the action distribution
    params: Any  # leading axis: one entry per seed of spec.seeds
    step: int  # updates the parameters had been trained for
    source: pathlib.Path

    def params_of_seed(self, index: int) -> PyTree:
        """The parameters of ``spec.seeds[index]``."""
        return jax.tree.map(lambda leaf: leaf[index], self.params)

    def act(
        self,
        params: PyTree,
        obs: jax.typing.ArrayLike,
        key: jax.Array | None = None,
        *,
        deterministic: bool = False,
    ) -> jax.Array:
        """An action for `obs`: sampled with `key`, or the most likely one."""
        head = self.policy.head(params, obs)
        if deterministic:
            return networks.greedy(head)
        if key is None:
            raise ValueError("act: a key is needed to sample (or pass deterministic=True)")
        return networks.sample(key, head)


def _rebuild(
    spec: RunSpec, source: str | os.PathLike[str]
) -> tuple[environment.Environment, environment.EnvParams, Policy, PyTree]:
    """The env and the trainer of `spec`, with the shape of its policy parameters."""
    import pgjax

    try:
        env, env_params = pgjax.envs.make(spec.env)
        trainer = registry.make_train(spec.algo, spec.config, env, env_params)
    except (ValueError, TypeError) as error:
        raise RunError(
            f"{source}: cannot rebuild its {spec.algo} on {spec.env} ({error})"
        ) from None
    policy = trainer.policy  # a name, so that the lambda's use is known not None
    if policy is None:
        raise RunError(f"{source}: {spec.algo} has no policy to load")
    one = jax.eval_shape(lambda key: policy.params_of(trainer.init(key)), jax.random.key(0))
    like = jax.tree.map(
        lambda leaf: jax.ShapeDtypeStruct((len(spec.seeds), *leaf.shape), leaf.dtype), one
    )
    return env, env_params, policy, like


def _read_params(path: str | os.PathLike[str], entries: dict, like: PyTree) -> PyTree:
    try:
        return checkpoint.unflatten(path, entries, like, what="policy")
    except checkpoint.CheckpointMismatchError as error:
        raise RunError(str(error)) from None


def _form_of_file(path: pathlib.Path) -> str | None:
    try:
        with path.open("rb") as file:
            return checkpoint.form_of(file.read(80))
    except OSError as error:
        raise RunError(f"{path}: cannot read ({error.strerror})") from None


def load(path: str | os.PathLike[str]) -> SavedPolicy:
    """A run folder's final policy, a ``policy.msgpack`` file, or a checkpoint file's policy.

    Raises :class:`RunError` (naming the file and what is wrong) for anything that is not
    one of these or is corrupt.
    """
    path = pathlib.Path(path)
    if path.is_dir():
        if not (path / POLICY_FILE).exists():
            raise RunError(
                f"{path}: no {POLICY_FILE}; is it the --out folder of a finished pgjax train run?"
            )
        path = path / POLICY_FILE
    if not path.exists():
        raise RunError(f"{path}: no such file or folder")
    if path.parent.name == CHECKPOINTS:
        return load_checkpoint(path.parent.parent, path)
    if _form_of_file(path) == checkpoint.FORMAT:  # its run (algo, env, …) is in run.json
        raise RunError(
            f"{path}: a pgjax checkpoint outside its run folder; load it as "
            f"RUN/{CHECKPOINTS}/{path.name}, beside the run's {RUN_FILE}"
        )
    try:
        contents = checkpoint.decode(path, POLICY_FORMAT)
        fields = {**contents, "config": json.loads(contents["config"])}
    except checkpoint.CheckpointCorruptError as error:
        raise RunError(str(error)) from None
    except (KeyError, TypeError, ValueError) as error:
        raise RunError(f"{path}: not a pgjax policy file ({error})") from None
    except OSError as error:
        raise RunError(f"{path}: cannot read ({error.strerror})") from None
    spec = spec_from_dict(path, fields)
    env, env_params, policy, like = _rebuild(spec, path)
    params = _read_params(path, contents.get("params", {}), like)
    return SavedPolicy(spec, env, env_params, policy, params, int(contents.get("step", 0)), path)


def checkpoints(directory: str | os.PathLike[str]) -> list[tuple[int, pathlib.Path]]:
    """``(updates done, file)`` of every checkpoint of a run folder, oldest first."""
    folder = pathlib.Path(directory) / CHECKPOINTS
    return [
        (step, checkpoint.checkpoint_path(folder, step)) for step in checkpoint.saved_steps(folder)
    ]


def load_checkpoint(directory: str | os.PathLike[str], path: str | os.PathLike[str]) -> SavedPolicy:
    """The policy saved in checkpoint `path` of the run folder `directory`."""
    spec = read_spec(directory)
    if spec is None:
        raise RunError(f"{directory}: no {RUN_FILE} beside its checkpoints")
    try:
        contents = checkpoint.read(path)
    except checkpoint.CheckpointError as error:
        raise RunError(str(error)) from None
    except OSError as error:
        raise RunError(f"{path}: cannot read ({error.strerror})") from None
    env, env_params, policy, like = _rebuild(spec, path)
    params = _read_params(path, contents.get("policy", {}), like)
    return SavedPolicy(
        spec, env, env_params, policy, params, int(contents["step"]), pathlib.Path(path)
    )


class Evaluation(NamedTuple):
    returns: np.ndarray  # [seeds, episodes] undiscounted episode returns
    deterministic: bool

    def summary(self) -> list[dict[str, Any]]:
        """Per seed: mean and sample standard deviation of the return, and the count."""
        episodes = self.returns.shape[1]
        return [
            {
                "mean_return": float(np.mean(row)),
                "std_return": float(np.std(row, ddof=1)) if episodes > 1 else 0.0,
                "episodes": episodes,
            }
            for row in self.returns
        ]


class _Head(NamedTuple):
    """`policy` as the module-like ``apply(params, obs) -> head`` population expects."""

    policy: Policy

    def apply(self, params: PyTree, obs: jax.Array) -> networks.Head:
        return self.policy.head(params, obs)


def evaluate(
    saved: SavedPolicy,
    key: jax.Array,
    *,
    episodes: int = 10,
    deterministic: bool = False,
    max_steps: int | None = None,
) -> Evaluation:
    """Every seed's policy for `episodes` whole episodes (to the env's time limit, or
    `max_steps`), all at once: returns ``[seeds, episodes]``."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"evaluate: episodes must be a positive int, got {episodes!r}")
    flat = jax.vmap(lambda p: jax.flatten_util.ravel_pytree(p)[0])(saved.params)
    _, unravel = jax.flatten_util.ravel_pytree(saved.params_of_seed(0))
    run = population.make_evaluate(
        saved.env,
        saved.env_params,
        _Head(saved.policy),
        unravel,
        max_steps=max_steps,
        deterministic=deterministic,
    )
    seeds = flat.shape[0]
    points = jnp.repeat(flat, episodes, axis=0)
    returns = jax.jit(run)(jax.random.split(key, seeds * episodes), points).mean
    return Evaluation(np.asarray(returns).reshape(seeds, episodes), deterministic)
