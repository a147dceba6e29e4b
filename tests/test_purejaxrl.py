"""The README's PureJaxRL recipe inside PureJaxRL's PPO, with the versions pgjax installs.

tests/purejaxrl_ppo.py transcribes PureJaxRL's ``make_train`` (purejaxrl/ppo.py and
wrappers.py). Here it trains on gymnax ≥ 1.0's CartPole-v1 twice from one key, once with
PureJaxRL's own ``_calculate_gae`` and once with the README's pgjax replacement dropped
in, both through the README's gymnax adapter. One seed and ``jit`` only: flax's
orthogonal initialisation under ``vmap`` can deadlock XLA:CPU.
"""

import pathlib
import pickle
import re
import subprocess
import sys

import jax
import numpy as np
import pytest

from tests import codegen, purejaxrl_ppo

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()

# PureJaxRL's CartPole-v1 settings, small: 4 environments × 32 steps, 2 updates
SMALL = dict(purejaxrl_ppo.CONFIG, NUM_STEPS=32, TOTAL_TIMESTEPS=2 * 4 * 32)


def _prose(text: str) -> str:
    return " ".join(text.replace("``", "`").split())


# Both trainings in one fresh process at the user's code generation (tests/codegen.py):
# their first rollouts are bit for bit the same there, and at the suite's cheaper code
# generation the two programs round the rollout differently.
TRAIN_BOTH = """
import pickle, sys
import jax
from tests import codegen, purejaxrl_ppo
key = jax.random.PRNGKey(30)
outputs = []
for use_pgjax in (False, True):
    config = dict(purejaxrl_ppo.CONFIG, **CHANGES)
    calculate_gae, adapter = purejaxrl_ppo.readme_recipe(config)
    train = purejaxrl_ppo.make_train(config, calculate_gae if use_pgjax else None, adapter)
    out = jax.jit(train)(key)
    # what the tests read (the train state holds optax's functions, which do not pickle)
    read = ("metrics", "advantages", "targets", "losses")
    outputs.append(jax.device_get({name: out[name] for name in read}))
with open(sys.argv[1], "wb") as file:
    pickle.dump(outputs, file)
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """PureJaxRL's training and the recipe's, from the same key: (theirs, ours)."""
    path = tmp_path_factory.mktemp("purejaxrl") / "runs.pickle"
    changes = {name: SMALL[name] for name in SMALL if SMALL[name] != purejaxrl_ppo.CONFIG[name]}
    done = subprocess.run(
        [sys.executable, "-c", f"CHANGES = {changes!r}\n{TRAIN_BOTH}", str(path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=codegen.default_codegen_environment(),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    with path.open("rb") as file:
        return pickle.load(file)


def test_stock_purejaxrl_wrappers_fail_on_gymnax_1_as_the_readme_says():
    config = dict(SMALL)
    train = purejaxrl_ppo.make_train(config)  # no adapter: gymnax's six values
    with pytest.raises(ValueError, match=re.escape("too many values to unpack (expected 5)")):
        jax.eval_shape(train, jax.random.PRNGKey(0))
    assert "`ValueError: too many values to unpack (expected 5)`" in _prose(README)


def test_the_recipe_gives_purejaxrls_first_advantages_to_float32_rounding(runs):
    theirs, ours = runs
    # the same first rollout, bit for bit (same key, same initial parameters)
    for name in ("final_observation", "returned_episode", "returned_episode_returns"):
        np.testing.assert_array_equal(ours["metrics"][name][0], theirs["metrics"][name][0])
    # gymnax's done, as the adapter returns it, is the bool array the recipe passes on
    assert theirs["metrics"]["returned_episode"].dtype == bool
    a, b = theirs["advantages"][0], ours["advantages"][0]
    assert a.dtype == b.dtype == np.float32 and a.shape == (32, 4)
    diff = np.abs(a - b)
    print(
        f"first update: {int((a != b).sum())} of {a.size} advantages differ, "
        f"max |diff| {diff.max():.3g} (max |A| {np.abs(a).max():.3g})"
    )
    # equal to float32 rounding: within 8 ulps of the largest target Aₜ + V(sₜ) (each TD
    # error rounds γV(sₜ₊₁) − V(sₜ), terms of the size of the values and returns)
    scale = np.abs(theirs["targets"][0]).max()
    np.testing.assert_allclose(b, a, rtol=0, atol=8 * np.spacing(scale))


def test_ppo_trains_with_pgjax_gae_and_finite_losses(runs):
    theirs, ours = runs
    for out in runs:
        total, (value_loss, actor_loss, entropy) = out["losses"]
        assert total.shape == (2, 4, 4)  # updates × epochs × minibatches
        for loss in (total, value_loss, actor_loss, entropy):
            assert np.isfinite(loss).all()
        assert np.isfinite(out["advantages"]).all()
    # the PPO step is the same: the first update's losses agree to rounding
    np.testing.assert_allclose(ours["losses"][0][0], theirs["losses"][0][0], rtol=1e-4, atol=1e-6)


def test_what_the_readme_says_gymnax_1_puts_in_info_reaches_traj_batch(runs):
    """The README's fix reads terminated, truncated and final_observation from info."""
    prose = _prose(README)
    assert 'V(`info["final_observation"]`)' in prose
    assert 'terminated=info["terminated"], truncated=info["truncated"]' in prose
    for out in runs:
        info = out["metrics"]
        for name in ("terminated", "truncated", "final_observation"):
            assert name in info and info[name].shape[:3] == (2, 32, 4)
        # done is terminated or truncated, as the adapter says
        np.testing.assert_array_equal(
            info["returned_episode"], info["terminated"] | info["truncated"]
        )
