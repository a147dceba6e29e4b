"""CI: pgjax installed without extras (`pip install .`, as `pip install pgjax` would) is
the estimator layer and pgjax.exact on jax and numpy alone, and its command line says
what to install.

Run with the interpreter of that environment, from outside the checkout, so that
``import pgjax`` finds the installed copy.
"""

import importlib
import importlib.metadata
import pathlib
import subprocess
import sys

import numpy as np

# the train extra, and chex (nothing in pgjax/ imports it)
for name in ("flax", "gymnax", "optax", "matplotlib", "chex"):
    try:
        importlib.import_module(name)
    except ModuleNotFoundError:
        continue
    sys.exit(f"{name} came with a pgjax installed without extras: it must not")

import pgjax  # noqa: E402
import pgjax.exact  # noqa: E402

installed = pathlib.Path(pgjax.__file__).parent
assert "site-packages" in installed.parts, f"pgjax imported from {installed}, not the install"
assert (installed / "py.typed").is_file(), "py.typed is not installed"
assert importlib.metadata.version("pgjax") == pgjax.__version__, importlib.metadata.version("pgjax")

# log π(1) with logits (0, log 3) is log 3/4
log_prob = pgjax.categorical_log_prob(np.array([[0.0, np.log(3.0)]]), np.array([1]))
assert np.isclose(float(log_prob[0]), np.log(0.75), rtol=1e-6), log_prob

# scalar LQG: P = (q + r k²)/(1 − γL²), C = P s₀ + (r σ² + γ P (w + b² σ²))/(1 − γ)
a, b, q, r, w, s0, gamma, k, std = 1.2, 0.5, 1.0, 0.1, 0.2, 1.0, 0.9, -1.0, 0.3
problem = pgjax.exact.LinearQuadraticGaussian(
    *(np.array([[x]]) for x in (a, b, q, r, w, s0)), np.array(gamma)
)
cost = float(pgjax.exact.lqg_cost(problem, np.array([[k]]), np.array([std])))
value = (q + r * k**2) / (1 - gamma * (a + b * k) ** 2)
truth = value * s0 + (r * std**2 + gamma * value * (w + b**2 * std**2)) / (1 - gamma)
assert np.isclose(cost, truth, rtol=1e-5), (cost, truth)

# the command is installed, and without the train extra says so in one line, status 2
command = pathlib.Path(sys.executable).with_name("pgjax")
out = subprocess.run([command, "envs"], capture_output=True, text=True, timeout=120)
assert out.returncode == 2 and out.stdout == "", (out.returncode, out.stdout, out.stderr)
assert out.stderr.endswith('pip install "pgjax[train]"\n'), out.stderr
assert len(out.stderr.splitlines()) == 1, out.stderr

print(f"pgjax {pgjax.__version__} without extras: estimators, exact and the CLI's hint work")
