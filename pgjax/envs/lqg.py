"""A linear-quadratic-Gaussian world: continuous control with an exact answer.

The state x ∈ ℝⁿ moves linearly under the action u ∈ ℝᵐ and Gaussian process noise,
and every step costs a quadratic (Bertsekas 2017, vol. I, §3.1; Fazel, Ge, Kakade &
Mesbahi 2018)::

    x' = A x + B u + w,   w ~ N(0, W),   W = F Fᵀ (``noise_factor`` F),
    reward r = −(xᵀ Q x + uᵀ R u)        (of the state the action is taken in),
    x₀ ~ N(0, Σ₀),   Σ₀ = F₀ F₀ᵀ (``initial_factor`` F₀).

- Parameters (:class:`EnvParams`): the tables A ``[n, n]``, B ``[n, m]``, Q ``[n, n]``
  ⪰ 0, R ``[m, m]`` ≻ 0, the noise factors F and F₀ ``[n, n]`` (factors, so that a
  singular covariance needs no Cholesky), the task's discount γ (``discount``: it does
  not change the dynamics; :meth:`LQG.problem` hands it to :mod:`pgjax.exact`), the
  nominal action bound and ``max_steps_in_episode``.
- Default, for ``LQG(num_states=2, num_inputs=1)``: the double integrator (position,
  velocity; the input a force) discretised exactly (zero-order hold) with time step
  dt = 0.1: A = [[1, dt], [0, 1]], B = [dt²/2, dt]ᵀ; Q = I, R = 0.1 I, F = 0.05 I
  (W = 0.0025 I), F₀ = I, γ = 0.99, 200 steps. It is marginally stable open-loop
  (ρ(A) = 1), so the zero gain K = 0 that the linear policies of :mod:`pgjax.algos`
  start from has a finite discounted cost (ρ(√γ A) = √γ < 1), large next to the
  optimum's. For other shapes the default is the chain of n integrators, input k
  driving derivative level (n − 1 − k) mod n, discretised the same way.
- Observation: x itself, ``[n]`` float32 (fully observed).
- Never terminates; truncated after ``max_steps_in_episode`` steps (gymnax's time
  limit, auto-reset, ``info["final_observation"]`` = the last x of the episode).
- Actions: ``Box(−u_max, u_max, (m,))`` with u_max = ``action_bound`` (default 100).
  The bound is nominal: actions are **never clipped**, since a clip would make the
  dynamics non-linear and the exact answers of :mod:`pgjax.exact.lqg` wrong. The loops
  read only the Box's shape (``pgjax.algos.networks.action_space_of``) and act with
  unbounded Gaussian samples, so any bound works for them; it is finite (and wide) only
  so that ``action_space(params).sample(key)`` draws a finite uniform action.

:func:`dynamics` is the pure, differentiable transition ``(params, x, u, w) -> (x',
r)`` that :meth:`LQG.step_env` uses, batched over leading axes, so that the pathwise
estimator can roll the world with exogenous noise w_t:
``pgjax.pathwise_gradient(policy, functools.partial(dynamics, params), theta, x0, eps,
w, gamma=γ)`` with w = ``env.sample_process_noise(key, params, (H, *batch))``. The
environment also supports gymnax's ``with_transition_gradients()``.

:meth:`LQG.problem` gives the :class:`pgjax.exact.LinearQuadraticGaussian` the world
samples from, so ``pgjax.exact.lqg_return(env.problem(params), K, σ, horizon=H)`` is
the expected discounted H-step return of the policy u = Kx + σ⊙ε in it.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from pgjax.exact import LinearQuadraticGaussian

TIME_STEP = 0.1  # dt of the default integrator chain


def integrator_chain(
    num_states: int, num_inputs: int, dt: float = TIME_STEP
) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of n integrators in a chain, input k driving level (n − 1 − k) mod n,
    discretised exactly with zero-order hold over `dt` (float64 numpy).

    With the nilpotent shift A_c (A_c[i, i+1] = 1): A = Σ_j A_cʲ dtʲ/j!,
    B = Σ_j A_cʲ dt^{j+1}/(j+1)! B_c. For n = 2, m = 1 the double integrator
    A = [[1, dt], [0, 1]], B = [dt²/2, dt]ᵀ.
    """
    shift = np.eye(num_states, k=1)
    powers = [np.linalg.matrix_power(shift, j) for j in range(num_states)]
    A = sum(p * dt**j / math.factorial(j) for j, p in enumerate(powers))
    held = sum(p * dt ** (j + 1) / math.factorial(j + 1) for j, p in enumerate(powers))
    inputs = np.zeros((num_states, num_inputs))
    for k in range(num_inputs):
        inputs[(num_states - 1 - k) % num_states, k] = 1.0
    return np.asarray(A), held @ inputs  # asarray: for mypy, sum's start 0 (never returned)


@struct.dataclass
class EnvState(environment.EnvState):
    time: jax.Array  # int32: steps taken in this episode
    x: jax.Array  # [n] float32: the state vector


def _float32(x: jax.typing.ArrayLike) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


@struct.dataclass
class EnvParams(environment.EnvParams):
    A: jax.Array = struct.field(default_factory=lambda: _float32(integrator_chain(2, 1)[0]))
    B: jax.Array = struct.field(default_factory=lambda: _float32(integrator_chain(2, 1)[1]))
    Q: jax.Array = struct.field(default_factory=lambda: jnp.eye(2, dtype=jnp.float32))
    R: jax.Array = struct.field(default_factory=lambda: 0.1 * jnp.eye(1, dtype=jnp.float32))
    noise_factor: jax.Array = struct.field(  # F, W = F Fᵀ
        default_factory=lambda: 0.05 * jnp.eye(2, dtype=jnp.float32)
    )
    initial_factor: jax.Array = struct.field(  # F₀, Σ₀ = F₀ F₀ᵀ
        default_factory=lambda: jnp.eye(2, dtype=jnp.float32)
    )
    discount: float = 0.99  # γ of the task (used by `problem`; rewards are undiscounted)
    action_bound: float = 100.0  # nominal: the action space's bound, never clipped to
    max_steps_in_episode: int = 200


def dynamics(
    params: EnvParams, x: jax.Array, u: jax.Array, w: jax.Array | None
) -> tuple[jax.Array, jax.Array]:
    """One transition: x' = A x + B u + w and r = −(xᵀQx + uᵀRu).

    Pure and differentiable in every argument; batched over leading axes, so it is the
    ``step(state, action, env_input)`` of the pathwise estimator once `params` is bound.

    Args:
      params: an :class:`EnvParams` (anything with ``A``, ``B``, ``Q``, ``R``).
      x: ``[*batch, n]`` the state.
      u: ``[*batch, m]`` the action.
      w: ``[*batch, n]`` the process noise, ~ N(0, F Fᵀ) in the environment, or None
        for none (the pathwise estimator's ``env_inputs=None``).

    Returns:
      ``(x', r)``: ``[*batch, n]`` and ``[*batch]``, in the promoted dtype of the inputs.
    """
    next_x = x @ jnp.swapaxes(params.A, -1, -2) + u @ jnp.swapaxes(params.B, -1, -2)
    if w is not None:
        next_x = next_x + w
    cost = jnp.einsum("...i,ij,...j->...", x, params.Q, x) + jnp.einsum(
        "...i,ij,...j->...", u, params.R, u
    )
    return next_x, -cost


_FIELD_LAYOUTS = {  # field ↦ (the letters of its shape), for the shape checks
    "A": ("n", "n"),
    "B": ("n", "m"),
    "Q": ("n", "n"),
    "R": ("m", "m"),
    "noise_factor": ("n", "n"),
    "initial_factor": ("n", "n"),
}


class LQG(environment.Environment[EnvState, EnvParams]):
    """x' = Ax + Bu + w with reward −(xᵀQx + uᵀRu); see the module docstring.

    ``LQG(num_states, num_inputs)`` fixes n and m (default 2 and 1: the double
    integrator); the tables live in :class:`EnvParams`. ``pgjax.envs.make("LQG", A=…)``
    takes the shapes from the tables it is given.
    """

    _supports_transition_gradients = True
    dynamics = staticmethod(dynamics)

    def __init__(self, num_states: int = 2, num_inputs: int = 1) -> None:
        super().__init__()
        if int(num_states) < 1 or int(num_inputs) < 1:
            raise ValueError(
                f"LQG needs at least one state and one input, got "
                f"num_states={num_states}, num_inputs={num_inputs}"
            )
        self.num_states = int(num_states)
        self.num_inputs = int(num_inputs)
        self.obs_shape = (self.num_states,)

    @classmethod
    def for_overrides(cls, overrides: dict) -> LQG:
        """The LQG shaped like the tables among `overrides` (``pgjax.envs.make``'s
        hook); ValueError naming the field when their shapes disagree."""
        sizes: dict[str, tuple[int, str]] = {}
        for field, layout in _FIELD_LAYOUTS.items():
            if field not in overrides:
                continue
            shape = np.shape(overrides[field])
            if len(shape) != 2:
                raise ValueError(
                    f"make('LQG'): `{field}` must be shaped "
                    f"[{', '.join(layout)}], got shape {shape}"
                )
            for letter, size in zip(layout, shape, strict=True):
                if letter in sizes and sizes[letter][0] != size:
                    known, source = sizes[letter]
                    raise ValueError(
                        f"make('LQG'): `{field}` must be shaped [{', '.join(layout)}] with "
                        f"{letter} = {known} (from `{source}`), got shape {shape}"
                    )
                sizes.setdefault(letter, (size, field))
        return cls(sizes.get("n", (2, ""))[0], sizes.get("m", (1, ""))[0])

    @property
    def default_params(self) -> EnvParams:
        n, m = self.num_states, self.num_inputs
        A, B = integrator_chain(n, m)
        return EnvParams(
            A=_float32(A),
            B=_float32(B),
            Q=jnp.eye(n, dtype=jnp.float32),
            R=0.1 * jnp.eye(m, dtype=jnp.float32),
            noise_factor=0.05 * jnp.eye(n, dtype=jnp.float32),
            initial_factor=jnp.eye(n, dtype=jnp.float32),
        )

    def check_params(self, params: EnvParams) -> None:
        """The tables have this environment's shapes (ValueError naming the field).

        Shapes are static, so this runs at trace time in every step and reset.
        """
        sizes = {"n": self.num_states, "m": self.num_inputs}
        for field, layout in _FIELD_LAYOUTS.items():
            expected = tuple(sizes[letter] for letter in layout)
            actual = tuple(jnp.shape(getattr(params, field)))
            if actual != expected:
                raise ValueError(
                    f"LQG({self.num_states}, {self.num_inputs}): `params.{field}` must be "
                    f"shaped [{', '.join(layout)}] = {expected}, got {actual}"
                )

    def problem(self, params: EnvParams) -> LinearQuadraticGaussian:
        """The exact problem the world samples from: W = F Fᵀ, Σ₀ = F₀ F₀ᵀ, γ."""
        self.check_params(params)
        noise, initial = jnp.asarray(params.noise_factor), jnp.asarray(params.initial_factor)
        return LinearQuadraticGaussian(
            A=jnp.asarray(params.A),
            B=jnp.asarray(params.B),
            Q=jnp.asarray(params.Q),
            R=jnp.asarray(params.R),
            W=noise @ noise.T,
            initial_cov=initial @ initial.T,
            discount=jnp.asarray(params.discount, jnp.result_type(params.A)),
        )

    def sample_initial_state(
        self, key: jax.Array, params: EnvParams, shape: tuple = ()
    ) -> jax.Array:
        """x₀ = F₀ ξ, ξ ~ N(0, I): ``[*shape, n]`` float32."""
        self.check_params(params)
        xi = jax.random.normal(key, (*shape, self.num_states), jnp.float32)
        return xi @ _float32(params.initial_factor).T

    def sample_process_noise(
        self, key: jax.Array, params: EnvParams, shape: tuple = ()
    ) -> jax.Array:
        """w = F ξ, ξ ~ N(0, I): ``[*shape, n]`` float32 (e.g. shape ``(H, *batch)`` for
        the pathwise estimator's ``env_inputs``)."""
        self.check_params(params)
        xi = jax.random.normal(key, (*shape, self.num_states), jnp.float32)
        return xi @ _float32(params.noise_factor).T

    def reset_env(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """x₀ ~ N(0, F₀F₀ᵀ)."""
        state = EnvState(time=jnp.asarray(0, jnp.int32), x=self.sample_initial_state(key, params))
        return self.observe(key, state, None, params), state

    def step_env(
        self, key: jax.Array, state: EnvState, action: jax.Array | float, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, dict[Any, Any]]:
        """x' = Ax + Bu + w, w ~ N(0, FFᵀ); reward −(xᵀQx + uᵀRu); never terminates."""
        u = _float32(action)
        if u.shape != (self.num_inputs,) and not (u.shape == () and self.num_inputs == 1):
            raise ValueError(
                f"LQG({self.num_states}, {self.num_inputs}).step: the action "
                f"must be shaped [m] = ({self.num_inputs},), got {u.shape}"
            )
        u = jnp.reshape(u, (self.num_inputs,))
        w = self.sample_process_noise(key, params)
        next_x, reward = dynamics(params, _float32(state.x), u, w)
        next_state = EnvState(time=state.time + 1, x=_float32(next_x))
        observation, next_state = self._apply_transition_gradient_policy(
            self.observe(key, next_state, action, params), next_state
        )
        return observation, next_state, _float32(reward), jnp.asarray(False), {}

    def observe(
        self,
        key: jax.Array,
        state: EnvState,
        action: jax.typing.ArrayLike | None,
        params: EnvParams,
    ) -> jax.Array:
        """x itself."""
        del key, action, params
        return _float32(state.x)

    def is_terminated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """Never."""
        del state, params
        return jnp.asarray(False)

    @property
    def name(self) -> str:
        return "LQG"

    @property
    def num_actions(self) -> int:
        """m, the action's size."""
        return self.num_inputs

    def action_space(self, params: EnvParams | None = None) -> spaces.Box:
        """``Box(−action_bound, action_bound, (m,))``; nominal, never clipped."""
        bound = (params if params is not None else self.default_params).action_bound
        return spaces.Box(-bound, bound, (self.num_inputs,), jnp.float32)

    def observation_space(self, params: EnvParams) -> spaces.Box:
        del params
        high = float(np.finfo(np.float32).max)
        return spaces.Box(-high, high, (self.num_states,), jnp.float32)

    def state_space(self, params: EnvParams) -> spaces.Dict:
        high = float(np.finfo(np.float32).max)
        return spaces.Dict(
            {
                "x": spaces.Box(-high, high, (self.num_states,), jnp.float32),
                "time": spaces.Discrete(params.max_steps_in_episode + 1),
            }
        )
