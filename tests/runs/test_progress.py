"""Progress reports: when the host callback fires, what it reports, and off by default."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax.algos.trainer import Trainer
from pgjax.runs import progress
from tests.algos import tiny

EVERY = 2
REPORTED_UPDATES = [2, 4, 5]  # every 2nd of 5 updates, and the last


def _train(reports, **wrap_kwargs):
    return progress.with_progress(tiny.trainer(), EVERY, reports.append, **wrap_kwargs)


def _expected_mean_returns(returns, episodes):
    """Episode-weighted mean return over each reporting window, all seeds together."""
    means, start = [], 0
    for end in REPORTED_UPDATES:
        counts = episodes[..., start:end]
        total = np.sum(np.where(counts > 0, returns[..., start:end] * counts, 0.0))
        means.append(total / counts.sum() if counts.sum() else math.nan)
        start = end
    return means


def test_one_seed_reports_every_n_updates_and_at_the_last():
    reports = []
    _, metrics = jax.jit(_train(reports))(tiny.keys()[0])
    jax.effects_barrier()
    steps = tiny.trainer().steps_per_update
    assert [r.update for r in reports] == REPORTED_UPDATES
    assert [r.env_steps for r in reports] == [u * steps for u in REPORTED_UPDATES]
    assert {(r.num_updates, r.num_seeds) for r in reports} == {(5, 1)}
    np.testing.assert_allclose(
        [r.mean_return for r in reports],
        _expected_mean_returns(
            np.asarray(metrics["episode_return"]), np.asarray(metrics["episodes"])
        ),
        rtol=1e-5,
    )


def test_under_plain_vmap_jax_reports_once_per_seed():
    reports = []
    jax.jit(jax.vmap(_train(reports)))(tiny.keys())
    jax.effects_barrier()
    assert sorted(r.update for r in reports) == sorted(REPORTED_UPDATES * tiny.NUM_SEEDS)


def test_with_a_seed_axis_it_reports_once_over_all_seeds_and_changes_nothing():
    reports = []
    state, metrics = jax.jit(jax.vmap(_train(reports, seed_axis="seeds"), axis_name="seeds"))(
        tiny.keys()
    )
    jax.effects_barrier()
    assert [r.update for r in reports] == REPORTED_UPDATES
    assert {r.num_seeds for r in reports} == {tiny.NUM_SEEDS}
    episodes = np.asarray(metrics["episodes"])
    windows = np.split(episodes, REPORTED_UPDATES[:-1], axis=1)
    assert [r.episodes for r in reports] == [int(w.sum()) for w in windows]
    np.testing.assert_allclose(
        [r.mean_return for r in reports],
        _expected_mean_returns(np.asarray(metrics["episode_return"]), episodes),
        rtol=1e-5,
    )
    assert isinstance(state, progress.ProgressState)
    tiny.assert_trees_equal((state.inner, metrics), tiny.vmapped_run())


def test_off_by_default_the_compiled_loop_has_no_callback():
    key = tiny.keys()[0]
    assert "debug_callback" not in str(jax.make_jaxpr(tiny.trainer())(key))
    assert "debug_callback" in str(jax.make_jaxpr(_train([]))(key))


def test_print_progress_writes_one_line_to_stderr(capsys):
    progress.print_progress(
        progress.Progress(
            update=4, num_updates=10, env_steps=2048, mean_return=21.5, episodes=12, num_seeds=8
        )
    )
    assert capsys.readouterr().err == (
        "update 4/10  env steps 2,048  mean return 21.50 (12 episodes, 8 seeds)\n"
    )


def test_needs_episode_metrics_and_a_positive_every():
    def update(state):
        return state, {"loss": state}

    no_episodes = Trainer(lambda key: jnp.zeros(()), update, num_updates=3, steps_per_update=1)
    with pytest.raises(ValueError, match="episode_return"):
        jax.eval_shape(progress.with_progress(no_episodes, 1), jax.random.key(0))
    with pytest.raises(ValueError, match="every"):
        progress.with_progress(tiny.trainer(), 0)


@pytest.mark.parametrize("chunk", [1, 2, 3])
def test_chunk_reports_between_compiled_chunks_are_the_callbacks_reports(chunk):
    from pgjax.runs import checkpoint

    trainer = tiny.trainer()
    reports = []
    result = checkpoint.train_resumable(
        trainer,
        tiny.keys(),
        None,
        chunk,
        seed_axis="seeds",
        on_chunk=progress.chunk_reporter(
            EVERY, trainer.num_updates, trainer.steps_per_update, reports.append
        ),
    )
    episodes = np.asarray(result.metrics["episodes"])
    expected_at = sorted(
        {min(-(-end // chunk) * chunk, trainer.num_updates) for end in REPORTED_UPDATES}
    )  # the first chunk end at or past
    assert [r.update for r in reports] == expected_at
    assert {r.num_seeds for r in reports} == {tiny.NUM_SEEDS}
    assert sum(r.episodes for r in reports) == int(episodes.sum())
    if chunk == 1:  # the windows are the callback's
        np.testing.assert_allclose(
            [r.mean_return for r in reports],
            _expected_mean_returns(np.asarray(result.metrics["episode_return"]), episodes),
            rtol=1e-5,
        )


# (num_updates, chunk): the divisor nearest a tenth, between a twentieth and a quarter
# (976 = 8 × 122: PPOConfig()'s run), else a tenth rounded up and a shorter last chunk
CHUNKS = [(976, 122), (1000, 100), (40, 4), (10, 1), (7, 1), (1, 1), (97, 10), (4883, 257)]


@pytest.mark.parametrize(("num_updates", "expected"), CHUNKS)
def test_chunk_length_divides_the_run_where_it_can_so_chunks_compile_once(num_updates, expected):
    assert progress.chunk_length(num_updates) == expected


def _chunk_length_by_search(num_updates, reports=10):
    """The rule of chunk_length written as a plain search of the whole range (O(n))."""
    divisors = [
        d for d in range(max(1, num_updates // 20), num_updates // 4 + 1) if num_updates % d == 0
    ]
    if divisors:
        return min(divisors, key=lambda d: (abs(d - num_updates / reports), d))
    return max(1, math.ceil(num_updates / reports))


def test_chunk_length_is_the_rule_for_every_run_up_to_three_thousand_updates():
    assert [progress.chunk_length(n) for n in range(1, 3001)] == [
        _chunk_length_by_search(n) for n in range(1, 3001)
    ]


def test_chunk_length_is_exact_and_instant_for_any_int():
    # 10¹⁰⁰ hung at 100 % CPU in a range of 2·10⁹⁹ candidates; 10⁴⁰⁰ is beyond any float
    assert progress.chunk_length(10**100) == 10**99
    assert progress.chunk_length(2 * 10**12) == 2 * 10**11
    prime = 2**127 - 1  # no divisor in range: ⌈n / 10⌉ exactly, not through a float
    assert progress.chunk_length(prime) == prime // 10 + 1
    assert progress.chunk_length(10**400 + 1) == 10**399 + 1


def test_with_progress_refuses_more_updates_than_its_int32_count_holds():
    huge = dataclasses.replace(tiny.trainer(), num_updates=2**31)
    with pytest.raises(ValueError, match="at most 2,147,483,647, got 2,147,483,648"):
        progress.with_progress(huge, EVERY)
    # a period beyond the run (and beyond int32) reports at the last update only
    reports = []
    jax.jit(progress.with_progress(tiny.trainer(), 2**40, reports.append))(tiny.keys()[0])
    jax.effects_barrier()
    assert [r.update for r in reports] == [tiny.trainer().num_updates]
