"""Checkpoints for long training runs: save every K updates, resume where a run stopped.

A checkpoint file is a one-line header, ``pgjax-checkpoint/2 <sha256 of the payload>``,
then the payload: one msgpack document (``flax.serialization``; never pickle) holding
the training state, the policy's parameters (``trainer.policy``), the metrics of every
update so far, the number of updates done, the wall time spent so far and a fingerprint
of the run that wrote it (:func:`canonical` forms of what identifies the run, see
:func:`train_resumable`). Loading checks the header and the checksum before it parses
anything, so a truncated, overwritten, empty or foreign file is reported as such
(:class:`CheckpointError`, naming the file) and never reaches the msgpack parser.

Files are written atomically — a temporary file in the same folder, flushed and synced,
then renamed over the final name — so a process killed at any moment leaves every
complete checkpoint intact. The newest ``keep`` checkpoints are kept (default 2): when
the newest is unreadable, :func:`train_resumable` says so in one line and resumes from
the newest intact one. A readable checkpoint of another run stops it instead, in one
line naming the settings that differ: resuming past it would train settings nobody
asked for, and the run's next saves would overwrite or prune the other run's files.

:func:`train_resumable` runs a :class:`~pgjax.algos.trainer.Trainer` in chunks of
``every`` updates with ``trainer.run`` — the scan body of ``trainer(key)`` — saving after
each chunk. Chunking and resuming are bit-exact: an interrupted and resumed run ends
with the same parameters and metrics as an uninterrupted one however it was cut, and
for one seed also as ``jax.jit(trainer)(key)``. Against ``jax.jit(jax.vmap(trainer))``
they agree to float rounding only (≈1e-7 relative after a few updates on XLA:CPU): with
the initial state computed in a separate program, XLA fuses the batched first update
differently. ``pgjax train`` therefore always trains through this module, checkpointing
or not, so that a run gives the same numbers with and without ``--checkpoint-every``. ::

    trainer = ppo.make_train(config, env, env_params)
    state, metrics = train_with_checkpoints(trainer, jax.random.split(key, 8), "runs/ppo",
                                            every=50, seed_axis="seeds",
                                            run_info={"config": config})
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import json
import math
import numbers
import os
import pathlib
import time
import warnings
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from pgjax import output
from pgjax._typing import PyTree
from pgjax.algos.trainer import Trainer
from pgjax.runs import sharding

if TYPE_CHECKING:
    from jax.sharding import Mesh

FORMAT = "pgjax-checkpoint/2"
_MAGIC = FORMAT.encode() + b" "
_DIGEST_CHARS = 64
_PREFIX = "checkpoint_"
_SUFFIX = ".msgpack"
DEFAULT_KEEP = 2
# The fingerprint's form, saved in it: entries of run_info as canonical(value). Without it
# (pgjax 0.2.0) they are repr(value), translated by _from_repr when compared.
FINGERPRINT_FORM = "canonical/1"
_FORM_ENTRY = "fingerprint_form"
_TRAINER_ENTRIES = {  # the fingerprint's own entries, and what they stand for
    "steps_per_update": "steps per update",
    "keys": "seeds (their keys)",
    "state_structure": "state's structure (network, sizes)",
    "num_updates": "number of updates",
}


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the fault."""


class CheckpointCorruptError(CheckpointError):
    """Empty, truncated, overwritten or not a pgjax checkpoint at all."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint that does not belong to the run trying to resume from it."""


class TrainingInterrupted(Exception):
    """A stop asked for between chunks: the run was saved at update `step`."""

    def __init__(self, step: int, num_updates: int, path: pathlib.Path | None) -> None:
        super().__init__(f"stopped at update {step} of {num_updates}")
        self.step, self.num_updates, self.path = step, num_updates, path


class Checkpoint(NamedTuple):
    state: Any
    metrics: dict[str, np.ndarray]  # every update so far along the update axis
    step: int  # updates done
    fingerprint: dict[str, str]
    wall_time_s: float  # spent training so far, over every invocation
    policy: dict[str, np.ndarray]  # the policy's parameter leaves by key path


def _is_key(leaf: jax.Array | np.ndarray) -> bool:
    return jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _encode_leaf(leaf):
    """A state leaf as msgpack-able numpy; typed PRNG keys as their raw data and impl."""
    if _is_key(leaf):
        return {
            "prng_impl": str(jax.random.key_impl(leaf)),
            "key_data": np.asarray(jax.random.key_data(leaf)),
        }
    return np.asarray(leaf)


def _decode_leaf(entry):
    if isinstance(entry, dict):
        return jax.random.wrap_key_data(jnp.asarray(entry["key_data"]), impl=entry["prng_impl"])
    return jnp.asarray(entry)


def flatten(tree: PyTree) -> dict[str, Any]:
    """`tree`'s leaves by key path (``"['params']['actor']..."``)."""
    return {
        jax.tree_util.keystr(path): leaf
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]
    }


def encode(contents: dict, form: str = FORMAT) -> bytes:
    """`contents` as a checksummed file: header ``<form> <sha256>\\n``, then msgpack."""
    payload = serialization.msgpack_serialize(contents)
    return f"{form} {hashlib.sha256(payload).hexdigest()}\n".encode() + payload


def form_of(data: bytes) -> str | None:
    """The format a pgjax file's header names (``"pgjax-checkpoint/2"``), else None."""
    if not data.startswith(b"pgjax-"):
        return None
    return data[:80].split(b"\n", 1)[0].split(b" ", 1)[0].decode("ascii", "replace")


def decode(path: str | os.PathLike[str], form: str = FORMAT) -> dict:
    """The contents of a file written by :func:`encode`, after checking its checksum.

    Raises :class:`CheckpointCorruptError`, naming `path`, for an empty, truncated,
    overwritten or foreign file, and OSError when it cannot be read.
    """
    path = pathlib.Path(path)
    data = path.read_bytes()
    magic = form.encode() + b" "
    if not data:
        raise CheckpointCorruptError(f"{path}: empty file")
    header_end = data.find(b"\n", 0, len(magic) + _DIGEST_CHARS + 1)
    if not data.startswith(magic) or header_end != len(magic) + _DIGEST_CHARS:
        found = form_of(data)
        what = "garbage" if found is None else f"a {found} file"
        if found is not None and found.split("/")[0] == form.split("/")[0]:
            what += ", another version of the format"
        raise CheckpointCorruptError(f"{path}: not a {form} file ({what})")
    expected = data[len(magic) : header_end].decode("ascii", "replace")
    payload = data[header_end + 1 :]
    if hashlib.sha256(payload).hexdigest() != expected:
        raise CheckpointCorruptError(
            f"{path}: checksum mismatch, the file is truncated or overwritten "
            f"({len(payload):,} payload bytes)"
        )
    try:
        contents = serialization.msgpack_restore(payload)
    except Exception as error:  # a checksummed payload that still does not parse
        raise CheckpointCorruptError(f"{path}: unreadable payload ({error})") from None
    if not isinstance(contents, dict):
        raise CheckpointCorruptError(f"{path}: unexpected contents")
    return contents


def save(
    path: str | os.PathLike[str],
    state: PyTree,
    metrics: dict,
    *,
    step: int,
    fingerprint: dict[str, str] | None = None,
    wall_time_s: float = 0.0,
    policy: PyTree = None,
) -> pathlib.Path:
    """Writes `state`, `metrics`, `step` (and the `policy` parameters) to `path`
    atomically; returns the path."""
    contents = {
        "step": int(step),
        "wall_time_s": float(wall_time_s),
        "fingerprint": dict(fingerprint or {}),
        "state": {name: _encode_leaf(leaf) for name, leaf in flatten(state).items()},
        "policy": {name: np.asarray(leaf) for name, leaf in flatten(policy or {}).items()},
        "metrics": {name: np.asarray(values) for name, values in metrics.items()},
    }
    return output.write_bytes(path, encode(contents))


def _plain(value: Any) -> Any:
    """`value` as JSON-able data in one form: dataclasses as their fields (and
    ``"__class__"``), tuples as lists, integral numbers as ints, other reals as floats,
    non-finite ones and unknown objects as text (an unknown object as its repr read back,
    as a 0.2.0 fingerprint holds it)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        return {"__class__": type(value).__name__, **fields}
    if isinstance(value, Mapping):
        return {str(key): _plain(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(item) for item in value]
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        number = float(value)
        if not math.isfinite(number):
            return repr(number)
        return int(number) if number.is_integer() else number
    read_back = _from_repr(repr(value))
    return read_back if isinstance(read_back, str) else _plain(read_back)


def canonical(value: Any) -> str:
    """The canonical text of `value`: JSON of :func:`_plain` with sorted keys, no spaces,
    each number in one format (``1`` and ``1.0`` alike, floats as their shortest
    round-trip repr). Independent of field order, of how a config class is composed, and
    of whether a config is given as its dataclass or its fields' dict but for the class
    name the dataclass adds."""
    return json.dumps(_plain(value), sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def _from_repr(text: str) -> Any:
    """A 0.2.0 fingerprint entry, the repr of a value, read back as the value: literals,
    and a dataclass repr ``Name(field=literal, …)`` as its fields' dict with
    ``"__class__"``; text that is neither stays text."""
    try:
        node = ast.parse(text, mode="eval").body
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and not node.args:
            fields = {item.arg: ast.literal_eval(item.value) for item in node.keywords}
            return {"__class__": node.func.id, **fields}
        return ast.literal_eval(node)
    except (SyntaxError, ValueError, TypeError, RecursionError):  # not Python literals
        return text


def _in_current_form(fingerprint: dict) -> dict:
    """`fingerprint` with its run entries in :data:`FINGERPRINT_FORM` (0.2.0's translated)."""
    if fingerprint.get(_FORM_ENTRY) == FINGERPRINT_FORM:
        return fingerprint
    return {
        **{
            name: text if name in _TRAINER_ENTRIES else canonical(_from_repr(str(text)))
            for name, text in fingerprint.items()
        },
        _FORM_ENTRY: FINGERPRINT_FORM,
    }


_SHORT = 24  # characters: values longer than this are named, not shown
_DIGESTS = ("keys", "state_structure")


def _difference(name: str, there: Any, here: Any) -> str:
    """`name`, and its two values when they are short."""
    shown = [
        value if name in _TRAINER_ENTRIES or isinstance(value, str) else json.dumps(value)
        for value in (there, here)
    ]
    words = _TRAINER_ENTRIES.get(name, name)
    if name in _DIGESTS or any(len(str(text)) > _SHORT for text in shown):
        return words
    return f"{words} ({shown[0]} there, {shown[1]} here)"


def _differences(saved: dict, expected: dict) -> list[str]:
    """The entries (for dicts such as a config: the fields) that differ, as words."""
    differing = []
    for name in sorted(set(saved) | set(expected)):
        there, here = saved.get(name), expected.get(name)
        if there == here:
            continue
        if name in _TRAINER_ENTRIES:
            differing.append(_difference(name, there, here))
            continue
        there, here = (None if text is None else json.loads(text) for text in (there, here))
        if not (isinstance(there, dict) and isinstance(here, dict)):
            differing.append(_difference(name, there, here))
            continue
        differing += [
            _difference(f"{name}.{key}", there.get(key), here.get(key))
            for key in sorted(set(there) | set(here))
            if there.get(key) != here.get(key)
        ]
    return differing


_NAMED = 4  # differences named in the message, the rest counted


def _check_fingerprint(path, saved: dict, expected: dict) -> None:
    differing = _differences(_in_current_form(saved), _in_current_form(expected))
    if differing:
        more = len(differing) - _NAMED
        named = ", ".join(differing[:_NAMED]) + (f" and {more} more" if more > 0 else "")
        raise CheckpointMismatchError(
            f"checkpoint {path} was written by a different run: its {named} differ; "
            "resume with that run's settings or use another folder"
        )


def unflatten(
    path: str | os.PathLike[str], entries: dict, like: PyTree, what: str = "state"
) -> PyTree:
    """`like`'s tree with its leaves read from `entries`, checked leaf by leaf."""
    like_leaves = flatten(like)
    missing = sorted(set(like_leaves) - set(entries))
    unexpected = sorted(set(entries) - set(like_leaves))
    if missing or unexpected:
        raise CheckpointMismatchError(
            f"checkpoint {path} holds a differently structured {what}: missing leaves "
            f"{missing}, unexpected leaves {unexpected}"
        )
    leaves = []
    for name, like_leaf in like_leaves.items():
        leaf = _decode_leaf(entries[name])
        if leaf.shape != like_leaf.shape or leaf.dtype != like_leaf.dtype:
            raise CheckpointMismatchError(
                f"checkpoint {path}: {what} leaf {name} is {leaf.dtype}{list(leaf.shape)}, "
                f"expected {like_leaf.dtype}{list(like_leaf.shape)}"
            )
        leaves.append(leaf)
    return jax.tree.unflatten(jax.tree.structure(like), leaves)


def read(path: str | os.PathLike[str]) -> dict:
    """A checkpoint's raw contents (checked as :func:`decode` does), state not rebuilt."""
    contents = decode(path)
    missing = sorted({"step", "fingerprint", "state", "metrics"} - set(contents))
    if missing:
        raise CheckpointCorruptError(f"{path}: not a pgjax checkpoint (no {missing})")
    return contents


def restore(
    path: str | os.PathLike[str], like_state: PyTree, *, fingerprint: dict[str, str] | None = None
) -> Checkpoint:
    """Reads a checkpoint into the structure of `like_state` (arrays or ``jax.eval_shape``).

    Raises:
      CheckpointCorruptError: the file is empty, truncated, overwritten or foreign.
      CheckpointMismatchError: `fingerprint` is given and differs from the saved one by
        content (one line naming the fields that differ; a 0.2.0 fingerprint is read in
        the current form first), or the saved state's leaves, shapes or dtypes
        differ from `like_state`'s.
    """
    contents = read(path)
    if fingerprint is not None:
        _check_fingerprint(path, contents["fingerprint"], fingerprint)
    state = unflatten(path, contents["state"], like_state)
    return Checkpoint(
        state,
        dict(contents["metrics"]),
        int(contents["step"]),
        dict(contents["fingerprint"]),
        float(contents.get("wall_time_s", 0.0)),
        dict(contents.get("policy", {})),
    )


def checkpoint_path(directory: str | os.PathLike[str], step: int) -> pathlib.Path:
    """The file of the checkpoint after `step` updates in `directory`."""
    return pathlib.Path(directory) / f"{_PREFIX}{step:09d}{_SUFFIX}"


def saved_steps(directory: str | os.PathLike[str]) -> list[int]:
    """The update counts of the checkpoint files in `directory`, oldest first."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    steps = []
    for path in directory.glob(f"{_PREFIX}*{_SUFFIX}"):
        digits = path.name[len(_PREFIX) : -len(_SUFFIX)]
        if digits.isdigit():
            steps.append(int(digits))
    return sorted(steps)


def latest(directory: str | os.PathLike[str]) -> pathlib.Path | None:
    """The newest checkpoint file in `directory` (most updates done), or None."""
    steps = saved_steps(directory)
    return checkpoint_path(directory, steps[-1]) if steps else None


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def _run_fingerprint(
    trainer: Trainer, key, like_state, run_info: dict, extendable: bool
) -> dict[str, str]:
    """What must match for a checkpoint to continue this run."""
    key_data = jax.random.key_data(key) if _is_key(key) else key
    structure = "\n".join(
        f"{name} {leaf.dtype} {leaf.shape}" for name, leaf in flatten(like_state).items()
    )
    fingerprint = {
        _FORM_ENTRY: FINGERPRINT_FORM,
        **{name: canonical(value) for name, value in run_info.items()},
        "steps_per_update": str(trainer.steps_per_update),
        "keys": _digest(np.asarray(sharding.gather(key_data)).tobytes()),  # global on many hosts
        "state_structure": _digest(structure.encode()),
    }
    if not extendable:
        fingerprint["num_updates"] = str(trainer.num_updates)
    return fingerprint


@functools.lru_cache(maxsize=8)
def _compiled(trainer: Trainer, seed_axis: str | None):
    """``(init, jit(init), jit(run), jit(policy params))`` of `trainer`, shared by calls
    that train it again."""

    def one_or_all(function):
        return function if seed_axis is None else sharding.vmap_seeds(function)

    init = one_or_all(trainer.init)

    def run(state, length):
        return one_or_all(lambda s: trainer.run(s, length))(state)

    policy = trainer.policy and jax.jit(one_or_all(trainer.policy.params_of))
    return init, jax.jit(init), jax.jit(run, static_argnums=1), policy


class TrainResult(NamedTuple):
    state: Any
    metrics: dict[str, np.ndarray]
    resumed_from: int  # the update the newest intact checkpoint had reached (0: fresh)
    wall_time_s: float  # this run's training time over every invocation
    path: pathlib.Path | None  # the newest checkpoint written


def train_resumable(
    trainer: Trainer,
    key: jax.Array,
    directory: str | os.PathLike[str] | None,
    every: int,
    *,
    seed_axis: str | None = None,
    run_info: dict[str, Any] | None = None,
    mesh: Mesh | None = None,
    keep: int | None = DEFAULT_KEEP,
    extendable: bool = False,
    stop_requested: Callable[[], bool] = lambda: False,
    log: Callable[[str], None] | None = None,
    on_chunk: Callable[[int, dict], None] | None = None,
) -> TrainResult:
    """``trainer(key)`` in chunks of `every` updates, checkpointed into `directory`.

    Resumes from the newest intact checkpoint in `directory` when there is one (a
    finished run returns at once); an unreadable newer one is reported through `log`
    and skipped. Then runs the remaining updates ``every`` at a time — one compiled
    ``trainer.run`` reused for every full chunk, a second one for a shorter last chunk
    — saving state, policy, metrics so far, update count and wall time after each chunk,
    and keeping the newest `keep` files.

    Args:
      trainer: any :class:`~pgjax.algos.trainer.Trainer`.
      key: a PRNG key, or with `seed_axis` a ``[seeds]`` array of them.
      directory: the run's checkpoint folder (created if missing); None trains in
        chunks without saving anything (the same arithmetic, bit for bit).
      every: updates per chunk (a positive int).
      seed_axis: None for one seed; otherwise the seeds are vmapped with this
        ``axis_name`` (state and metrics get a leading seed axis, as under
        ``jax.vmap(trainer)``), which collectives such as
        ``progress.with_progress(..., seed_axis=...)`` reduce over.
      run_info: what identifies the run beyond the trainer and keys, e.g.
        ``{"config": config, "env": "CartPole-v1"}``; the :func:`canonical` form of
        each entry is a fingerprint field of its own, compared by content (the order of
        a config's fields does not matter), and named in the error when it differs —
        for a config or dict, the fields that differ. Checkpoints of pgjax 0.2.0, whose
        fingerprints hold each entry's repr, are compared by content too.
      mesh: with `seed_axis`, train sharded over this :func:`pgjax.runs.sharding.make_mesh`
        mesh, as ``sharding.train`` does (one host only: a checkpoint is one file).
      keep: how many checkpoints to keep, newest first (None: all of them).
      extendable: the trainer's arithmetic does not depend on its number of updates
        (no schedule over the total), so a finished run may continue to a larger
        ``num_updates``; otherwise a different total is refused.
      stop_requested: called after each chunk is saved; True stops the run there with
        :class:`TrainingInterrupted`.
      log: receives one line per event worth telling: a resume, a skipped corrupt
        checkpoint (without `log`, a skipped checkpoint is a RuntimeWarning).
      on_chunk: called after each chunk with the updates done and the chunk's metrics
        as host arrays (``progress.chunk_reporter`` prints progress from them).

    Raises:
      CheckpointMismatchError: the newest intact checkpoint belongs to another run (it
        stops the run rather than being skipped, so that no save overwrites it), or is
        further along than this run's ``num_updates``.
      CheckpointCorruptError: checkpoints exist but none of them is readable.
      TrainingInterrupted: `stop_requested` said so; the run was saved.
    """
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive int, got {every!r}")
    if keep is not None and (isinstance(keep, bool) or not isinstance(keep, int) or keep < 1):
        raise ValueError(f"keep must be a positive int or None, got {keep!r}")
    chunks = functools.partial(
        _train_in_chunks,
        trainer,
        every=every,
        seed_axis=seed_axis,
        run_info=run_info or {},
        keep=keep,
        extendable=extendable,
        stop_requested=stop_requested,
        log=log,
        on_chunk=on_chunk,
        placement=None if mesh is None else sharding.seed_sharding(mesh),
        directory=None if directory is None else pathlib.Path(directory),
    )
    if mesh is None:
        return chunks(key)
    if seed_axis is None:
        raise ValueError("train_resumable: a mesh shards seeds, so it needs seed_axis")
    if jax.process_count() > 1 and directory is not None:
        raise ValueError(
            "train_resumable: checkpoints of runs over many hosts are not "
            "supported (a checkpoint is one file of one host)"
        )
    with sharding.on_mesh(key, mesh) as placed_keys:
        return chunks(placed_keys)


def train_with_checkpoints(
    trainer: Trainer,
    key: jax.Array,
    directory: str | os.PathLike[str] | None,
    every: int,
    **options: Any,
) -> tuple[PyTree, dict[str, np.ndarray]]:
    """:func:`train_resumable`'s ``(state, metrics)``, as from ``trainer(key)`` (or
    ``jax.vmap(trainer)(key)``), the metrics as numpy arrays."""
    result = train_resumable(trainer, key, directory, every, **options)
    return result.state, result.metrics


def _newest_intact(directory, like_state, fingerprint, log) -> Checkpoint | None:
    """The newest checkpoint in `directory` that reads back; corrupt newer ones logged."""
    corrupt = []
    for step in reversed(saved_steps(directory)):
        path = checkpoint_path(directory, step)
        try:
            found = restore(path, like_state, fingerprint=fingerprint)
        except CheckpointCorruptError as error:
            corrupt.append(str(error))
            continue
        for message in corrupt:
            if log is None:
                warnings.warn(f"skipping checkpoint {message}", RuntimeWarning, stacklevel=5)
            else:
                log(f"skipping checkpoint {message}")
        return found
    if corrupt:
        raise CheckpointCorruptError(
            f"no readable checkpoint in {directory}: {'; '.join(corrupt)}; delete the "
            "folder to start the run afresh"
        )
    return None


def _train_in_chunks(
    trainer,
    key,
    *,
    directory,
    every,
    seed_axis,
    run_info,
    keep,
    extendable,
    stop_requested,
    log,
    on_chunk,
    placement,
) -> TrainResult:
    init, compiled_init, run_chunk, policy_params = _compiled(trainer, seed_axis)
    like_state = jax.eval_shape(init, key)
    fingerprint = _run_fingerprint(trainer, key, like_state, run_info, extendable)
    started = time.perf_counter()
    found = None
    if directory is not None:
        directory.mkdir(parents=True, exist_ok=True)
        for leftover in directory.glob(f".{_PREFIX}*.tmp"):  # of a process killed mid-write
            leftover.unlink(missing_ok=True)
        found = _newest_intact(directory, like_state, fingerprint, log)
    if found is None:
        state, metrics, done, spent = compiled_init(key), None, 0, 0.0
    else:
        state, metrics, done, _, spent, _ = found
        if done > trainer.num_updates:
            raise CheckpointMismatchError(
                f"checkpoint {checkpoint_path(directory, done)} is at update {done}, beyond "
                f"this run's {trainer.num_updates} updates"
            )
    resumed_from, path = done, None if found is None else checkpoint_path(directory, done)
    if found is not None and log is not None:
        log(f"resuming from update {done} of {trainer.num_updates} ({path})")

    update_axis = 0 if seed_axis is None else 1
    while done < trainer.num_updates:
        length = min(every, trainer.num_updates - done)
        if placement is not None:
            # Every leaf split over the seeds axis, as the chunks return it: the initial
            # state's constants come out of init replicated, and a restored state as host
            # arrays, either of which would compile the chunk a second time.
            state = jax.device_put(state, placement)
        state, chunk = run_chunk(state, length)
        chunk = sharding.gather(chunk)  # on many hosts, every seed's metrics on each
        metrics = (
            chunk
            if metrics is None
            else {
                name: np.concatenate([metrics[name], chunk[name]], axis=update_axis)
                for name in chunk
            }
        )
        done += length
        if on_chunk is not None:
            on_chunk(done, chunk)
        if directory is not None:
            saved_wall_time = spent + time.perf_counter() - started
            path = save(
                checkpoint_path(directory, done),
                state,
                metrics,
                step=done,
                fingerprint=fingerprint,
                wall_time_s=saved_wall_time,
                policy=policy_params and policy_params(state),
            )
            _prune(directory, keep)
        if done < trainer.num_updates and stop_requested():
            raise TrainingInterrupted(done, trainer.num_updates, path)
    if metrics is None:  # no update to run (num_updates = 0): trainer(key)'s empty metrics
        state, metrics = run_chunk(state, 0)
        metrics = sharding.gather(metrics)
    # a run that ends on a checkpoint reports the time that checkpoint holds, so that
    # resuming it reports no less (its own save is not in it, nor in a resume's total)
    wall_time = (
        saved_wall_time
        if directory is not None and done > resumed_from
        else spent + time.perf_counter() - started
    )
    return TrainResult(state, metrics, resumed_from, wall_time, path)


def _prune(directory, keep: int | None) -> None:
    if keep is None:
        return
    for step in saved_steps(directory)[:-keep]:
        checkpoint_path(directory, step).unlink(missing_ok=True)
