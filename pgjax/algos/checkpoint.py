"""Checkpoints for long training runs: save every K updates, resume where a run stopped.

A checkpoint is one msgpack file (``flax.serialization.msgpack_serialize``; never
pickle) holding the training state, the metrics of every update so far, the number of
updates done, and a fingerprint of the run that wrote it. Files are written atomically
(a temporary file in the same folder, then a rename), so a run killed mid-write leaves
the previous checkpoint intact.

:func:`train_with_checkpoints` runs a :class:`~pgjax.algos.trainer.Trainer` in chunks of
``every`` updates with ``trainer.run`` — the scan body of ``trainer(key)`` — saving after
each chunk and resuming from the newest checkpoint in its folder. Chunking and resuming
are bit-exact: an interrupted and resumed run ends with the same parameters and metrics
as an uninterrupted one, bit for bit, and for one seed also as ``jax.jit(trainer)(key)``.
Against ``jax.jit(jax.vmap(trainer))(keys)`` they agree to float rounding only (≈1e-7
relative after a few updates on XLA:CPU): with the initial state computed in a separate
program, XLA fuses the batched first update differently. tests/algos/test_checkpoint.py
checks all three.

    trainer = ppo.make_train(config, env, env_params)
    state, metrics = train_with_checkpoints(trainer, jax.random.split(key, 8), "runs/ppo",
                                            every=50, seed_axis="seeds",
                                            run_info={"config": config})
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from pgjax import _xla
from pgjax.algos import sharding
from pgjax.algos.trainer import Trainer

FORMAT = "pgjax-checkpoint/1"
_PREFIX = "checkpoint_"
_SUFFIX = ".msgpack"


class CheckpointMismatchError(ValueError):
    """A checkpoint that does not belong to the run trying to resume from it."""


class Checkpoint(NamedTuple):
    state: Any
    metrics: dict[str, np.ndarray]  # every update so far along the update axis
    step: int  # updates done
    fingerprint: dict[str, str]


def _is_key(leaf) -> bool:
    return jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _encode_leaf(leaf):
    """A state leaf as msgpack-able numpy; typed PRNG keys as their raw data and impl."""
    if _is_key(leaf):
        return {"prng_impl": str(jax.random.key_impl(leaf)),
                "key_data": np.asarray(jax.random.key_data(leaf))}
    return np.asarray(leaf)


def _decode_leaf(entry):
    if isinstance(entry, dict):
        return jax.random.wrap_key_data(jnp.asarray(entry["key_data"]), impl=entry["prng_impl"])
    return jnp.asarray(entry)


def _flatten(tree) -> dict[str, Any]:
    return {jax.tree_util.keystr(path): leaf
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def save(path, state, metrics: dict, *, step: int, fingerprint: dict[str, str] | None = None):
    """Writes `state`, `metrics` and `step` to `path` atomically; returns the path."""
    path = pathlib.Path(path)
    contents = {
        "format": FORMAT,
        "step": int(step),
        "fingerprint": dict(fingerprint or {}),
        "state": {name: _encode_leaf(leaf) for name, leaf in _flatten(state).items()},
        "metrics": {name: np.asarray(values) for name, values in metrics.items()},
    }
    data = serialization.msgpack_serialize(contents)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with temporary.open("wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return path


def _check_fingerprint(path, saved: dict, expected: dict) -> None:
    differing = [
        f"{name} (checkpoint: {saved.get(name)!r}, this run: {expected.get(name)!r})"
        for name in sorted(set(saved) | set(expected)) if saved.get(name) != expected.get(name)
    ]
    if differing:
        raise CheckpointMismatchError(
            f"checkpoint {path} was written by a different run: {'; '.join(differing)} "
            "differ; resume with the run's original settings or use another directory"
        )


def _unflatten(path, entries: dict, like_state):
    """`like_state`'s tree with its leaves read from `entries`, checked leaf by leaf."""
    like = _flatten(like_state)
    missing, unexpected = sorted(set(like) - set(entries)), sorted(set(entries) - set(like))
    if missing or unexpected:
        raise CheckpointMismatchError(
            f"checkpoint {path} holds a differently structured state: missing leaves "
            f"{missing}, unexpected leaves {unexpected}"
        )
    leaves = []
    for name, like_leaf in like.items():
        leaf = _decode_leaf(entries[name])
        if leaf.shape != like_leaf.shape or leaf.dtype != like_leaf.dtype:
            raise CheckpointMismatchError(
                f"checkpoint {path}: state leaf {name} is {leaf.dtype}{list(leaf.shape)}, "
                f"expected {like_leaf.dtype}{list(like_leaf.shape)}"
            )
        leaves.append(leaf)
    return jax.tree.unflatten(jax.tree.structure(like_state), leaves)


def restore(path, like_state, *, fingerprint: dict[str, str] | None = None) -> Checkpoint:
    """Reads a checkpoint into the structure of `like_state` (arrays or ``jax.eval_shape``).

    Raises :class:`CheckpointMismatchError` when `fingerprint` is given and differs from
    the saved one (naming the fields that differ), or when the saved state's leaves,
    shapes or dtypes differ from `like_state`'s.
    """
    path = pathlib.Path(path)
    contents = serialization.msgpack_restore(path.read_bytes())
    if not isinstance(contents, dict) or contents.get("format") != FORMAT:
        raise CheckpointMismatchError(f"{path} is not a {FORMAT} file")
    if fingerprint is not None:
        _check_fingerprint(path, contents["fingerprint"], fingerprint)
    state = _unflatten(path, contents["state"], like_state)
    return Checkpoint(state, dict(contents["metrics"]), int(contents["step"]),
                      dict(contents["fingerprint"]))


def _checkpoint_path(directory: pathlib.Path, step: int) -> pathlib.Path:
    return directory / f"{_PREFIX}{step:09d}{_SUFFIX}"


def _saved_steps(directory: pathlib.Path) -> list[int]:
    steps = []
    for path in directory.glob(f"{_PREFIX}*{_SUFFIX}"):
        digits = path.name[len(_PREFIX):-len(_SUFFIX)]
        if digits.isdigit():
            steps.append(int(digits))
    return sorted(steps)


def latest(directory) -> pathlib.Path | None:
    """The newest checkpoint file in `directory` (most updates done), or None."""
    directory = pathlib.Path(directory)
    steps = _saved_steps(directory) if directory.is_dir() else []
    return _checkpoint_path(directory, steps[-1]) if steps else None


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def _run_fingerprint(trainer: Trainer, key, like_state, run_info: dict) -> dict[str, str]:
    """What must match for a checkpoint to continue this run."""
    key_data = jax.random.key_data(key) if _is_key(key) else key
    structure = "\n".join(f"{name} {leaf.dtype} {leaf.shape}"
                          for name, leaf in _flatten(like_state).items())
    return {
        **{name: repr(value) for name, value in run_info.items()},
        "num_updates": str(trainer.num_updates),
        "steps_per_update": str(trainer.steps_per_update),
        "keys": _digest(np.asarray(key_data).tobytes()),
        "state_structure": _digest(structure.encode()),
    }


@functools.lru_cache(maxsize=8)
def _compiled(trainer: Trainer, seed_axis: str | None):
    """``(init, jit(init), jit(run))`` of `trainer`, shared by calls that train it again."""
    init = trainer.init if seed_axis is None else sharding.vmap_seeds(trainer.init)

    def run(state, length):
        if seed_axis is None:
            return trainer.run(state, length)
        return sharding.vmap_seeds(lambda s: trainer.run(s, length), seed_axis)(state)

    return init, jax.jit(init), jax.jit(run, static_argnums=1)


def train_with_checkpoints(trainer: Trainer, key, directory, every: int, *,
                           seed_axis: str | None = None,
                           run_info: dict[str, Any] | None = None, mesh=None):
    """``trainer(key)`` in chunks of `every` updates, checkpointed into `directory`.

    Resumes from the newest checkpoint in `directory` when there is one (a finished run
    returns at once), then runs the remaining updates ``every`` at a time — one compiled
    ``trainer.run`` reused for every full chunk, a second one for a shorter last chunk —
    saving state, metrics so far and update count after each chunk and keeping only the
    newest file.

    Args:
      trainer: any :class:`~pgjax.algos.trainer.Trainer`.
      key: a PRNG key, or with `seed_axis` a ``[seeds]`` array of them.
      directory: the run's checkpoint folder (created if missing).
      every: updates per chunk (a positive int).
      seed_axis: None for one seed; otherwise the seeds are vmapped with this
        ``axis_name`` (state and metrics get a leading seed axis, as under
        ``jax.vmap(trainer)``), which collectives such as
        ``progress.with_progress(..., seed_axis=...)`` reduce over.
      run_info: what identifies the run beyond the trainer and keys, e.g.
        ``{"config": config, "env": "CartPole-v1"}``; the repr of each entry is a
        fingerprint field of its own, named in the error when it differs.
      mesh: with `seed_axis`, train sharded over this :func:`pgjax.algos.sharding.make_mesh`
        mesh, as ``sharding.train`` does (one host only: a checkpoint is one file).

    Returns:
      ``(state, metrics)`` as from ``trainer(key)`` (or ``jax.vmap(trainer)(key)``), the
      metrics as numpy arrays.

    Raises:
      CheckpointMismatchError: the newest checkpoint's `run_info`, number of updates,
        steps per update, keys or state structure differ from this run's.
    """
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive int, got {every!r}")
    _xla.warn_if_unsafe()
    if mesh is not None:
        if seed_axis is None:
            raise ValueError("train_with_checkpoints: a mesh shards seeds, so it needs seed_axis")
        if jax.process_count() > 1:
            raise ValueError("train_with_checkpoints: checkpoints of runs over many hosts "
                             "are not supported (a checkpoint is one file of one host)")
        with sharding.on_mesh(key, mesh) as placed_keys:
            return _train_in_chunks(trainer, placed_keys, directory, every, seed_axis,
                                    run_info)
    return _train_in_chunks(trainer, key, directory, every, seed_axis, run_info)


def _train_in_chunks(trainer, key, directory, every, seed_axis, run_info):
    init, compiled_init, run_chunk = _compiled(trainer, seed_axis)
    like_state = jax.eval_shape(init, key)
    fingerprint = _run_fingerprint(trainer, key, like_state, run_info or {})
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)

    newest = latest(directory)
    if newest is None:
        state, metrics, done = compiled_init(key), None, 0
    else:
        state, metrics, done, _ = restore(newest, like_state, fingerprint=fingerprint)

    update_axis = 0 if seed_axis is None else 1
    while done < trainer.num_updates:
        length = min(every, trainer.num_updates - done)
        state, chunk = run_chunk(state, length)
        chunk = jax.device_get(chunk)
        metrics = chunk if metrics is None else {
            name: np.concatenate([metrics[name], chunk[name]], axis=update_axis)
            for name in chunk
        }
        done += length
        save(_checkpoint_path(directory, done), state, metrics, step=done,
             fingerprint=fingerprint)
        for step in _saved_steps(directory):
            if step < done:
                _checkpoint_path(directory, step).unlink(missing_ok=True)
    return state, metrics
