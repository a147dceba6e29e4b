"""pgjax.variance.along_training on a tiny run: its figures are those of
pgjax.variance.compare at each checkpoint's own parameters, and the benchmark's --quick
run writes the study."""

import json
import pathlib

import jax
import numpy as np
import pytest

from pgjax import variance
from pgjax.runs import store
from pgjax.variance import sampled
from tests.cli import tiny

BENCHMARKS = pathlib.Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    tiny.train_checkpointed_cartpole_run(folder)
    return folder


def test_each_checkpoint_is_studied_at_its_own_parameters(tiny_run):
    """The compiled programs are reused across checkpoints with θ an argument: the last
    checkpoint's figures match pgjax.variance.compare run afresh at that θ."""
    names, n, repeats = ["ppo_clip", "reward_to_go"], 32, 3
    study = variance.along_training(
        tiny_run,
        estimators=names,
        sizes=[n],
        repeats=repeats,
        reference_samples=64,
        reference_repeats=4,
        rollout_steps=16,
        seed=5,
    )
    saved_list = store.checkpoints(tiny_run)
    assert [record["step"] for record in study["checkpoints"]] == [s for s, _ in saved_list]
    saved = store.load_checkpoint(tiny_run, saved_list[-1][1])
    problem = sampled.from_saved(saved, rollout_steps=16)
    family = sampled.estimators(problem, names)
    theta = saved.params_of_seed(0)
    estimate_key, reference_key = jax.random.split(jax.random.key(5))
    ref = sampled.reference(family["sampled"], theta, num_samples=16, repeats=4, key=reference_key)
    expected = variance.compare(
        family,
        theta,
        num_samples=n,
        repeats=repeats,
        key=estimate_key,
        reference=ref.mean["ppo_clip"],
    )
    got = study["checkpoints"][-1]["stats"]
    for name in names:
        for stat in ("cosine", "snr", "trace", "cosine_between"):
            np.testing.assert_allclose(
                got[name][stat][0],
                expected[name][stat][0],
                rtol=1e-4,
                atol=1e-7,
                err_msg=f"{name} {stat}",
            )
    # the reference estimator's own large-sample mean is the common reference
    references = study["checkpoints"][-1]["references"]
    assert references["ppo_clip"]["cosine_to_reference"] == pytest.approx(1.0)
    assert all(0.0 <= references[name]["ceiling"] <= 1.0 for name in names)
    timing = study["timing"]
    parts = sum(
        timing[k] for k in ("compile_s", "reference_s", "estimates_s", "statistics_s", "load_s")
    )
    assert 0 < parts <= timing["total_s"]


def test_the_benchmark_quick_run_writes_its_study_and_figures(tmp_path, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its helpers
    import variance_along_training as bench

    bench.main(["--quick", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "cos(ĝ, g*) at n = 32" in out and "study of 3 checkpoints" in out
    result = json.loads((tmp_path / "variance_along_training.json").read_text())
    study = result["studies"]["ppo_cartpole"]
    assert study["estimators"] == list(sampled.STUDY)
    assert len(study["checkpoints"]) == 3
    for name in ("variance_along_training.png", "variance_along_training_ppo_cartpole.png"):
        assert (tmp_path / name).read_bytes().startswith(b"\x89PNG")


def test_the_debiased_snr_removes_the_noise_floor_of_the_plain_one():
    """Repeats g = μ + z, z ∼ N(0, I₅₀₀), SNR ‖μ‖/√tr C = 0.2, R = 32: the plain SNR sits
    near √(0.2² + 1/32) ≈ 0.27; the debiased one at 0.2, within its jackknife errors."""
    from pgjax.variance.training import _debiased_snr

    rng = np.random.default_rng(0)
    dim, repeats, snr = 500, 32, 0.2
    values, errors, plain = [], [], []
    for _ in range(20):
        g = rng.normal(size=(repeats, dim)) + snr  # ‖μ‖ = 0.2·√500, tr C = 500
        value, se = _debiased_snr(g.astype(np.float32))
        values.append(float(value))
        errors.append(float(se))
        plain.append(np.linalg.norm(g.mean(axis=0)) / np.sqrt(np.var(g, axis=0, ddof=1).sum()))
    assert abs(np.mean(values) - snr) < 3 * np.mean(errors) / np.sqrt(len(values))
    assert np.mean(plain) > snr + 5 * np.std(plain)  # the plain SNR's floor shows
    assert np.std(values) == pytest.approx(np.mean(errors), rel=0.5)  # errors are honest
