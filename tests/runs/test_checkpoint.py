"""Checkpoints: chunked and resumed runs equal uninterrupted ones; mismatches refused."""

import dataclasses
import pathlib
import re
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax.algos import config, ppo
from pgjax.runs import checkpoint
from tests.algos import tiny

ROOT = pathlib.Path(__file__).resolve().parents[2]


class Killed(Exception):
    """Stands in for the process dying."""


def _die_after_saving(monkeypatch, at_step):
    """Makes train_with_checkpoints "crash" right after it writes checkpoint `at_step`."""
    save = checkpoint.save

    def save_then_die(*args, **kwargs):
        path = save(*args, **kwargs)
        if kwargs["step"] == at_step:
            raise Killed
        return path

    monkeypatch.setattr(checkpoint, "save", save_then_die)


def test_one_seed_in_chunks_equals_the_uninterrupted_trainer_bit_for_bit(tmp_path):
    trainer = tiny.trainer()
    key = tiny.keys()[0]
    expected = jax.jit(trainer)(key)
    actual = checkpoint.train_with_checkpoints(trainer, key, tmp_path, every=2)
    tiny.assert_trees_equal(actual, expected)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "checkpoint_000000004.msgpack",
        "checkpoint_000000005.msgpack",
    ]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    directory = tmp_path_factory.mktemp("uninterrupted")
    result = checkpoint.train_with_checkpoints(
        tiny.trainer(), tiny.keys(), directory, every=2, seed_axis="seeds"
    )
    return directory, result


def test_seeds_killed_after_a_checkpoint_and_resumed_equal_an_uninterrupted_run(
    tmp_path, monkeypatch, uninterrupted
):
    _, expected = uninterrupted
    _die_after_saving(monkeypatch, at_step=4)
    with pytest.raises(Killed):
        checkpoint.train_with_checkpoints(
            tiny.trainer(), tiny.keys(), tmp_path, every=2, seed_axis="seeds"
        )
    assert checkpoint.latest(tmp_path).name == "checkpoint_000000004.msgpack"
    monkeypatch.undo()

    resumed = checkpoint.train_with_checkpoints(
        tiny.trainer(), tiny.keys(), tmp_path, every=2, seed_axis="seeds"
    )
    tiny.assert_trees_equal(resumed, expected)  # bit for bit
    _, metrics = resumed
    assert metrics["episode_return"].shape == (tiny.NUM_SEEDS, tiny.trainer().num_updates)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "checkpoint_000000004.msgpack",
        "checkpoint_000000005.msgpack",
    ]


def test_keep_none_keeps_every_checkpoint_and_the_series_holds_each_policy(tmp_path):
    checkpoint.train_with_checkpoints(
        tiny.trainer(), tiny.keys(), tmp_path, every=2, seed_axis="seeds", keep=None
    )
    assert checkpoint.saved_steps(tmp_path) == [2, 4, 5]
    policies = [
        checkpoint.read(checkpoint.checkpoint_path(tmp_path, step))["policy"] for step in (2, 4, 5)
    ]
    assert all(policies) and policies[0].keys() == policies[2].keys()
    name = next(iter(policies[0]))
    assert policies[0][name].shape[0] == tiny.NUM_SEEDS  # every seed's policy
    assert not np.array_equal(policies[0][name], policies[2][name])  # it trained between


def test_chunks_without_a_folder_give_the_checkpointed_result(uninterrupted):
    _, expected = uninterrupted
    plain = checkpoint.train_with_checkpoints(
        tiny.trainer(), tiny.keys(), None, every=5, seed_axis="seeds"
    )
    tiny.assert_trees_equal(plain, expected)


def test_a_stop_asked_for_saves_first_and_the_resumed_run_is_the_same(tmp_path, uninterrupted):
    _, expected = uninterrupted
    with pytest.raises(checkpoint.TrainingInterrupted) as stop:
        checkpoint.train_with_checkpoints(
            tiny.trainer(),
            tiny.keys(),
            tmp_path,
            every=2,
            seed_axis="seeds",
            stop_requested=lambda: True,
        )
    assert stop.value.step == 2 and stop.value.path == checkpoint.checkpoint_path(tmp_path, 2)
    events = []
    resumed = checkpoint.train_resumable(
        tiny.trainer(), tiny.keys(), tmp_path, every=2, seed_axis="seeds", log=events.append
    )
    tiny.assert_trees_equal((resumed.state, resumed.metrics), expected)
    assert resumed.resumed_from == 2 and events[0].startswith("resuming from update 2 of 5")
    assert resumed.wall_time_s > 0


def test_a_trainer_of_no_updates_gives_its_empty_metrics_not_none():
    # found by mypy: with nothing to run, the metrics were None, not trainer(key)'s
    trainer = dataclasses.replace(tiny.trainer(), num_updates=0)
    key = tiny.keys()[0]
    expected = jax.jit(trainer)(key)
    actual = checkpoint.train_with_checkpoints(trainer, key, None, every=2)
    tiny.assert_trees_equal(actual, expected)
    assert all(np.shape(m) == (0,) for m in actual[1].values())
    seeds = checkpoint.train_with_checkpoints(trainer, tiny.keys(), None, every=2, seed_axis="s")
    assert all(np.shape(m) == (len(tiny.keys()), 0) for m in seeds[1].values())


def test_seeds_in_chunks_agree_with_jit_vmap_trainer_to_float_rounding(uninterrupted):
    _, (state, metrics) = uninterrupted
    expected_state, expected_metrics = tiny.vmapped_run()
    # Not bit for bit: XLA:CPU fuses the batched first update differently when the
    # initial state comes from a separate program (see pgjax/runs/checkpoint.py).
    for actual, expected in zip(
        tiny.leaves((state, metrics)), tiny.leaves((expected_state, expected_metrics)), strict=True
    ):
        np.testing.assert_allclose(actual, expected, rtol=1e-5, atol=1e-6)


def test_a_finished_run_returns_its_saved_result(uninterrupted):
    directory, expected = uninterrupted
    again = checkpoint.train_with_checkpoints(
        tiny.trainer(), tiny.keys(), directory, every=2, seed_axis="seeds"
    )
    tiny.assert_trees_equal(again, expected)


def test_resuming_a_finished_run_reports_no_less_training_time(tmp_path, monkeypatch):
    # a slow disk: the final save's own seconds are in neither total
    save = checkpoint.save

    def slow_save(*args, **kwargs):
        path = save(*args, **kwargs)
        time.sleep(0.5)
        return path

    monkeypatch.setattr(checkpoint, "save", slow_save)
    first = checkpoint.train_resumable(
        tiny.trainer(), tiny.keys(), tmp_path, every=2, seed_axis="seeds"
    )
    again = checkpoint.train_resumable(
        tiny.trainer(), tiny.keys(), tmp_path, every=2, seed_axis="seeds"
    )
    assert again.resumed_from == first.resumed_from + 5  # nothing left to train
    assert first.wall_time_s <= again.wall_time_s


@pytest.mark.parametrize(
    "change, field",
    [
        ("keys", "its seeds (their keys) differ;"),
        ("run_info", "its config differ"),
        ("num_updates", "its number of updates (5 there, 6 here) differ"),
    ],
)
def test_refuses_a_checkpoint_of_a_different_run(uninterrupted, change, field):
    directory, _ = uninterrupted
    trainer, keys, run_info = tiny.trainer(), tiny.keys(), None
    if change == "keys":
        keys = jax.random.split(jax.random.key(8), tiny.NUM_SEEDS)
    elif change == "run_info":
        run_info = {"config": tiny.CONFIG}
    else:
        env, env_params = pgjax.envs.make("ShortCorridor")
        trainer = ppo.make_train(
            ppo.PPOConfig(**{**vars(tiny.CONFIG), "total_timesteps": 96}), env, env_params
        )
    with pytest.raises(checkpoint.CheckpointMismatchError, match=re.escape(field)) as error:
        checkpoint.train_with_checkpoints(
            trainer, keys, directory, every=2, seed_axis="seeds", run_info=run_info
        )
    assert "\n" not in str(error.value) and len(str(error.value)) < 250


def _small_state():
    return {
        "weights": jnp.arange(6.0).reshape(2, 3),
        "count": jnp.int32(3),
        "done": jnp.array([True, False]),
        "key": jax.random.key(1),
        "raw_key": jax.random.PRNGKey(2),
    }


def test_save_and_restore_round_trip_with_typed_and_raw_keys(tmp_path):
    state = _small_state()
    metrics = {"loss": np.array([1.0, np.nan], np.float32)}
    path = checkpoint.save(
        tmp_path / "one.msgpack", state, metrics, step=2, fingerprint={"run": "a"}
    )
    restored = checkpoint.restore(path, jax.eval_shape(lambda: state))
    tiny.assert_trees_equal(restored.state, state)
    assert restored.state["key"].dtype == state["key"].dtype  # a typed key again
    np.testing.assert_array_equal(restored.metrics["loss"], metrics["loss"])
    assert (restored.step, restored.fingerprint) == (2, {"run": "a"})
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_restore_names_the_leaf_that_does_not_fit(tmp_path):
    path = checkpoint.save(tmp_path / "one.msgpack", _small_state(), {}, step=1)
    wider = {**_small_state(), "weights": jnp.zeros((2, 4))}
    with pytest.raises(checkpoint.CheckpointMismatchError, match=re.escape("['weights']")):
        checkpoint.restore(path, wider)
    fewer = {name: value for name, value in _small_state().items() if name != "count"}
    with pytest.raises(checkpoint.CheckpointMismatchError, match="unexpected leaves"):
        checkpoint.restore(path, fewer)
    with pytest.raises(checkpoint.CheckpointMismatchError, match="its run .null there, b here"):
        checkpoint.restore(path, _small_state(), fingerprint={"run": "b"})


@pytest.mark.parametrize(
    "contents, reason",
    [
        (b"", "empty file"),
        (b"\x93\x01\x02", "not a pgjax-checkpoint/2 file (garbage)"),
        (b"pgjax-checkpoint/1\n", "(a pgjax-checkpoint/1 file, another version of the format)"),
        (
            b"pgjax-policy/1 " + b"0" * 64 + b"\n",
            "not a pgjax-checkpoint/2 file (a pgjax-policy/1 file)",
        ),
    ],
)
def test_restore_names_the_file_and_the_fault(tmp_path, contents, reason):
    path = tmp_path / "broken.msgpack"
    path.write_bytes(contents)
    with pytest.raises(checkpoint.CheckpointCorruptError, match=re.escape(f"{path}: ")) as err:
        checkpoint.restore(path, _small_state())
    assert reason in str(err.value)


def test_any_changed_byte_of_a_checkpoint_is_detected(tmp_path):
    path = checkpoint.save(tmp_path / "one.msgpack", _small_state(), {}, step=1)
    data = path.read_bytes()
    for offset in range(len(data) - 1, 100, -37):  # through the header, keys and arrays
        path.write_bytes(data[:offset] + bytes([data[offset] ^ 1]) + data[offset + 1 :])
        with pytest.raises(checkpoint.CheckpointCorruptError):
            checkpoint.restore(path, _small_state())
    path.write_bytes(data[:-1])
    with pytest.raises(checkpoint.CheckpointCorruptError, match="checksum mismatch"):
        checkpoint.restore(path, _small_state())


def test_latest_is_the_most_updates_and_ignores_temporary_files(tmp_path):
    assert checkpoint.latest(tmp_path / "missing") is None
    for name in (
        "checkpoint_000000002.msgpack",
        "checkpoint_000000010.msgpack",
        ".checkpoint_000000012.msgpack.123.tmp",
        "checkpoint_notes.msgpack",
    ):
        (tmp_path / name).write_bytes(b"")
    assert checkpoint.latest(tmp_path).name == "checkpoint_000000010.msgpack"


def test_every_must_be_a_positive_int(tmp_path):
    with pytest.raises(ValueError, match="every"):
        checkpoint.train_with_checkpoints(tiny.trainer(), tiny.keys()[0], tmp_path, every=0)


def test_no_pickle_anywhere_in_the_package():
    pattern = re.compile(
        r"^\s*(import|from)\s+(c?pickle|dill|cloudpickle|joblib)\b|"
        r"allow_pickle\s*=\s*True",
        re.M,
    )
    offenders = [
        str(path) for path in (ROOT / "pgjax").rglob("*.py") if pattern.search(path.read_text())
    ]
    assert offenders == []


# Run identity from content: canonical forms, 0.2.0's repr fingerprints read by content.
@config.define()
class _ByOptimizerFirst(config.Optimizer, config.Discount):
    """Two parts in one order..."""


@config.define()
class _ByDiscountFirst(config.Discount, config.Optimizer):
    """...and in the other: the same fields, another field order."""


def _same_name(cls, name="Composed"):
    return type(name, (cls,), {})  # a subclass, only renamed: the name is part of identity


def test_canonical_text_sorts_names_and_writes_each_number_one_way():
    assert checkpoint.canonical({"b": 1.0, "a": (1, np.int32(2))}) == '{"a":[1,2],"b":1}'
    assert checkpoint.canonical(2.5e-4) == checkpoint.canonical(np.float64(0.00025)) == "0.00025"
    assert checkpoint.canonical([True, None, "x", float("nan")]) == '[true,null,"x","nan"]'
    assert checkpoint.canonical(tiny.CONFIG) == checkpoint.canonical(
        {"__class__": "PPOConfig", **dataclasses.asdict(tiny.CONFIG)}
    )


def test_a_config_composed_in_another_order_has_the_same_canonical_form():
    first = _same_name(_ByOptimizerFirst)(learning_rate=1e-3, gamma=0.9)
    second = _same_name(_ByDiscountFirst)(gamma=0.9, learning_rate=0.001)
    assert [f.name for f in dataclasses.fields(first)] != [
        f.name for f in dataclasses.fields(second)
    ]
    assert repr(first) != repr(second)  # what 0.2.0's fingerprint compared
    assert checkpoint.canonical(first) == checkpoint.canonical(second)
    assert checkpoint.canonical(first) != checkpoint.canonical(
        dataclasses.replace(second, gamma=0.95)
    )


def _finished_run(directory, run_info):
    return checkpoint.train_resumable(
        tiny.trainer(), tiny.keys(), directory, 5, seed_axis="seeds", run_info=run_info
    )


def test_a_run_resumes_with_its_config_composed_in_another_order(tmp_path):
    first = _same_name(_ByOptimizerFirst)(learning_rate=1e-3)
    assert _finished_run(tmp_path, {"config": first, "env": "ShortCorridor"}).resumed_from == 0
    second = _same_name(_ByDiscountFirst)(learning_rate=1e-3)
    again = _finished_run(tmp_path, {"env": "ShortCorridor", "config": second})
    assert again.resumed_from == 5  # the same run: returned from its checkpoint
    with pytest.raises(checkpoint.CheckpointMismatchError) as error:
        _finished_run(
            tmp_path, {"env": "ShortCorridor", "config": dataclasses.replace(second, gamma=0.5)}
        )
    message = str(error.value)
    assert "its config.gamma (0.99 there, 0.5 here) differ; resume with" in message
    assert "\n" not in message and len(message) < 250, message


def test_a_checkpoint_with_a_0_2_0_repr_fingerprint_is_the_same_run(tmp_path, monkeypatch):
    """0.2.0 saved repr(value) of each run_info entry, in the config's field order."""
    current = checkpoint._run_fingerprint

    def as_0_2_0(trainer, key, like_state, run_info, extendable):
        fingerprint = current(trainer, key, like_state, run_info, extendable)
        del fingerprint["fingerprint_form"]
        return {**fingerprint, **{name: repr(value) for name, value in run_info.items()}}

    monkeypatch.setattr(checkpoint, "_run_fingerprint", as_0_2_0)
    fields = {"learning_rate": 1e-3, "gamma": 1.0, "hidden": (8, 8)}
    config = _same_name(_ByOptimizerFirst)(learning_rate=1e-3)
    _finished_run(tmp_path, {"config": config, "fields": fields, "env": "ShortCorridor"})
    saved = checkpoint.read(checkpoint.latest(tmp_path))["fingerprint"]
    assert saved["config"].startswith("Composed(") and "fingerprint_form" not in saved
    monkeypatch.undo()
    reordered = {"hidden": [8, 8], "gamma": 1, "learning_rate": 0.001}
    other_order = _same_name(_ByDiscountFirst)(learning_rate=1e-3)
    again = _finished_run(
        tmp_path, {"config": other_order, "fields": reordered, "env": "ShortCorridor"}
    )
    assert again.resumed_from == 5
    with pytest.raises(
        checkpoint.CheckpointMismatchError, match=re.escape("its fields.gamma (1 there, 0.9 here)")
    ):
        _finished_run(
            tmp_path,
            {"config": other_order, "fields": {**reordered, "gamma": 0.9}, "env": "ShortCorridor"},
        )


def test_a_checkpoint_copied_out_of_its_run_folder_says_where_it_loads(tmp_path, capsys):
    from pgjax import cli
    from pgjax.runs import store

    saved = ROOT / "tests/runs/saved_0_2_0/a2c_cartpole/checkpoints/checkpoint_000000016.msgpack"
    copied = tmp_path / saved.name
    copied.write_bytes(saved.read_bytes())
    words = f"{copied}: a pgjax checkpoint outside its run folder; load it as RUN/checkpoints/"
    with pytest.raises(store.RunError, match=re.escape(words)):
        store.load(copied)
    with pytest.raises(SystemExit):
        cli.main(["eval", str(copied)])
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and words in error and "an older pgjax" not in error, error
