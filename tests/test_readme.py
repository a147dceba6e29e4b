"""The README's examples run and say what pgjax does; CI finds its two set-up commands.

The "Coming from PureJaxRL or rlax" translations are checked against the computations
they replace: rlax itself, and PureJaxRL's GAE loop written out in numpy.
"""

import pathlib
import re
import subprocess

import jax
import numpy as np
import pytest
import rlax

import pgjax
from pgjax import _xla

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def _block(marker: str) -> str:
    (block,) = [b for b in BLOCKS if marker in b]
    return block


def _run(code: str, namespace: dict | None = None) -> dict:
    namespace = {} if namespace is None else namespace
    exec(compile(code, "README.md", "exec"), namespace)
    return namespace


def _translation(block: str) -> str:
    """The block's last paragraph: the lines that replace the other library's call."""
    return block.strip().rsplit("\n\n", 1)[1]


def test_readme_example_runs():
    assert BLOCKS, "README.md has no python example"
    for block in BLOCKS:
        _run(block)


# ------------------------------------------------------------------------------ PureJaxRL


def purejaxrl_gae(reward, value, done, last_val, gamma, gae_lambda):
    """PureJaxRL's ``_calculate_gae`` (purejaxrl/ppo.py), its reverse scan as a loop."""
    gae, next_value = np.zeros_like(last_val), last_val
    advantages = np.zeros_like(reward)
    for t in reversed(range(reward.shape[0])):
        delta = reward[t] + gamma * next_value * (1 - done[t]) - value[t]
        gae = delta + gamma * gae_lambda * (1 - done[t]) * gae
        advantages[t], next_value = gae, value[t]
    return advantages


def test_the_purejaxrl_translation_is_its_gae():
    block = _block("last_val")
    ns = _run(block)
    expected = purejaxrl_gae(
        *(np.asarray(ns[k], np.float64) for k in ("reward", "value", "done", "last_val")),
        0.99,
        0.95,
    )
    np.testing.assert_allclose(ns["advantages"], expected, rtol=1e-6)
    rng = np.random.default_rng(0)
    for shape in ((128, 4), (7, 2, 3)):
        inputs = dict(
            reward=rng.normal(size=shape),
            value=rng.normal(size=shape),
            done=(rng.random(shape) < 0.1).astype(np.float64),
            last_val=rng.normal(size=shape[1:]),
        )
        got = _run(
            _translation(block), {**ns, **{k: v.astype(np.float32) for k, v in inputs.items()}}
        )
        np.testing.assert_allclose(
            got["advantages"],
            purejaxrl_gae(**inputs, gamma=0.99, gae_lambda=0.95),
            rtol=1e-4,
            atol=1e-4,
        )


# ----------------------------------------------------------------------------------- rlax


def test_the_rlax_translation_is_rlax_gae():
    block = _block("discount_t")
    ns = _run(block)
    expected = rlax.truncated_generalized_advantage_estimation(
        ns["r_t"], ns["discount_t"], 0.95, ns["values"]
    )
    np.testing.assert_allclose(ns["advantages"], expected, rtol=1e-6)
    rng = np.random.default_rng(1)
    for _ in range(3):
        r_t = rng.normal(size=50).astype(np.float32)
        discount_t = np.where(rng.random(50) < 0.1, 0.0, 0.99).astype(np.float32)
        values = rng.normal(size=51).astype(np.float32)
        got = _run(
            _translation(block), {**ns, "r_t": r_t, "discount_t": discount_t, "values": values}
        )
        expected = rlax.truncated_generalized_advantage_estimation(r_t, discount_t, 0.95, values)
        np.testing.assert_allclose(got["advantages"], expected, rtol=1e-5, atol=1e-5)
        # the README's other spelling: a per-step γ and no termination flags
        per_step = pgjax.gae(
            r_t,
            values[:-1],
            values[1:],
            terminated=None,
            truncated=None,
            gamma=discount_t,
            lambda_=0.95,
        )
        np.testing.assert_allclose(per_step, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", ["eager", "jit"])
def test_an_rlax_discount_passed_as_a_flag_fails_as_the_readme_says(mode):
    ns = _run(_block("discount_t"))

    def call(discount_t):
        return pgjax.gae(
            ns["r_t"],
            ns["values"][:-1],
            ns["values"][1:],
            terminated=discount_t,
            truncated=None,
            gamma=0.99,
            lambda_=0.95,
        )

    with pytest.raises(pgjax.InputError) as info:
        (jax.jit(call) if mode == "jit" else call)(ns["discount_t"])
    quoted = re.search(r"\(`(pgjax\.gae: .*?); …`", _prose(README)).group(1)
    assert str(info.value).startswith(quoted)
    assert "terminated=(discount == 0) and gamma=the non-zero discount" in str(info.value)


# ------------------------------------------------------------------------ what it says


def _prose(text: str) -> str:
    return " ".join(text.replace("``", "`").split())


def test_the_quoted_error_message_is_the_real_one():
    ns = _run(_block("One rollout of 4 steps"))
    with pytest.raises(pgjax.InputError) as info:
        pgjax.gae(
            ns["rewards"],
            ns["values"][:, 0],
            ns["next_values"],
            terminated=ns["terminated"],
            truncated=ns["truncated"],
            gamma=0.99,
            lambda_=0.95,
        )
    assert f"`pgjax.InputError: {info.value}`" in _prose(README)


def test_the_readme_names_what_pgjax_sets_and_the_opt_out():
    prose = _prose(README)
    assert f"appends `{_xla.SCHEDULER_FLAG}=false`" in prose
    assert "`NPROC`" in prose and _xla.DEVICE_COUNT_FLAG in prose
    assert f"`{_xla.OPT_OUT}=1`" in prose
    # the fix the training loops' warning names is the one the README gives
    assert f"`XLA_FLAGS={_xla.SCHEDULER_FLAG}=false`" in prose
    assert f"XLA_FLAGS={_xla.SCHEDULER_FLAG}=false" in _xla.WARNING
    assert "import pgjax.algos before gymnax" in _xla.WARNING


# ------------------------------------------------------------------------------------ CI


def test_ci_runs_exactly_the_readme_commands():
    script = (ROOT / ".ci" / "run").read_text()
    for marker in ("install-command", "test-command"):
        extract = f"sed -n '/<!-- {marker} -->/,/```$/{{/^python/p}}' README.md | head -n 1"
        assert extract in script
        command = subprocess.run(
            ["bash", "-c", extract], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        assert command.startswith("python "), marker
    assert 'eval "$test_cmd"' in script
