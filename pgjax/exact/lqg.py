"""Exact costs, returns and policy gradients of linear-quadratic-Gaussian control.

The ground truth for estimators run on :class:`pgjax.envs.LQG`. A problem is a
:class:`LinearQuadraticGaussian` of arrays (``LQG.problem(params)`` gives the one an
environment samples from)::

    x_{t+1} = A x_t + B u_t + w_t,   w_t ~ N(0, W),   x₀ ~ N(0, Σ₀),
    reward r_t = −c_t,   c_t = x_tᵀ Q x_t + u_tᵀ R u_t,

with the linear Gaussian policy::

    u_t = K x_t + σ ⊙ ε_t,   ε_t ~ N(0, I_m),   i.e.  π(u | x) = N(K x, diag(σ²)),

K ``[m, n]`` the gain and σ ``[m]`` the standard deviations (``std``). Fazel, Ge, Kakade
& Mesbahi (2018) write the policy as u = −K_F x with γ = 1 and no noise: K = −K_F, and
their formulas below carry that sign change. Only the symmetric parts of Q and R enter
(xᵀQx = xᵀ½(Q + Qᵀ)x); they are symmetrised first.

Notation: L = A + B K the closed loop, Q_K = Q + KᵀRK, Σ_u = diag(σ²) the policy noise,
V = W + B Σ_u Bᵀ the noise entering the state, Σ_t = E[x_t x_tᵀ] (so
Σ_{t+1} = L Σ_t Lᵀ + V), E[c_t] = tr(Q_K Σ_t) + tr(R Σ_u).

**Finite horizon H** (``horizon=H``): the cost C_H = Σ_{t<H} γᵗ E[c_t] and the return
J_H = −C_H = E[Σ_{t<H} γᵗ r_t], what an H-step rollout's discounted reward sum
estimates. With the cost-to-go matrices P_H = 0, P_t = Q_K + γ Lᵀ P_{t+1} L, ::

    ∇_K C_H = 2 Σ_{t<H} γᵗ [(R + γBᵀP_{t+1}B) K + γBᵀP_{t+1}A] Σ_t,
    ∂C_H/∂σ_i = 2σ_i Σ_{t<H} γᵗ [R + γBᵀP_{t+1}B]_ii

(perturbing the gain used at step t alone changes E[c_t + γ V_{t+1}(x_{t+1})] by the
t-th term, V_t(x) = xᵀP_t x + const; summing over t gives the derivative for the gain
shared by all steps). Any γ in [0, 1].

**Infinite horizon** (``horizon=None``): C = Σ_t γᵗ E[c_t], γ in [0, 1). P solves the
discounted Lyapunov equation P = Q_K + γ Lᵀ P L and the discounted state covariance
Σ_K = Σ_t γᵗ Σ_t solves Σ_K = Σ₀ + γ/(1 − γ) V + γ L Σ_K Lᵀ; both are solved exactly
as n² × n² linear systems by vectorisation, (I − γ Lᵀ ⊗ Lᵀ) vec P = vec Q_K (row-major
vec, vec(X Y Z) = (X ⊗ Zᵀ) vec Y). Then::

    C = tr(P Σ₀) + [tr(R Σ_u) + γ tr(P V)] / (1 − γ),
    ∇_K C = 2 [(R + γBᵀPB) K + γBᵀPA] Σ_K            (Fazel et al. 2018, Lemma 1, with
                                                      K = −K_F and a discount),
    ∂C/∂σ_i = 2σ_i [R + γBᵀPB]_ii / (1 − γ).

The series converge iff the spectral radius ρ(√γ L) < 1. That is checked: with concrete
arguments an unstable K is an :class:`pgjax.InputError` that names ρ; with traced ones
(under ``jit`` or ``grad``) the cost is +inf (the return −inf), P and Σ_K are NaN, and
the gradient is NaN, from :func:`lqg_gradient` and from ``jax.grad`` of each of them
alike: never a finite garbage number. The traced test is the discrete Lyapunov theorem:
ρ(√γ L) < 1 iff X = I + γ L X Lᵀ has a positive definite solution.

**One step, single sample** (:func:`lqg_one_step_moments`): for H = 1 the gradient
estimates of one draw (x₀, ε₀) are polynomials in the Gaussian z = (x₀, ε₀) ~
N(0, blockdiag(Σ₀, I)) — the pathwise estimate ∇_θ r(x₀, Kx₀ + σ⊙ε₀) a quadratic form
in z, the score-function estimate (r − b) ∇_θ log π(u₀|x₀) a product of two quadratic
forms — so their means and covariances are exact traces, from the joint cumulants of
Gaussian quadratic forms zᵀA_i z (Isserlis' theorem, e.g. Magnus 1978; Mathai & Provost
1992, ch. 3): κ(A_1, …, A_k) = 2^{k−1} Σ over the (k − 1)! orderings of tr(Ã_1 Ã_{i_2}
⋯ Ã_{i_k}), Ã = AΣ_z, and moments are sums over set partitions of products of
cumulants.

Everything needs jax alone and is jit-, vmap- and grad-safe (differentiable in every
array, K and σ included). A bad argument is one :class:`pgjax.InputError` naming the
function and the argument, e.g. ``pgjax.exact.lqg_cost: `K` must be the gain shaped
[m, n] = (1, 2), got (2,)``; shapes at trace time, values (γ, Q ⪰ 0, R ≻ 0, W ⪰ 0,
Σ₀ ⪰ 0, σ ≥ 0, stability) whenever they are concrete.

References: Fazel, Ge, Kakade & Mesbahi (2018), "Global convergence of policy gradient
methods for the linear quadratic regulator", ICML (Lemma 1, the gradient); Bertsekas
(2017), *Dynamic Programming and Optimal Control*, vol. I, §3.1 (LQ control, the
Riccati and Lyapunov recursions); Magnus (1978), "The moments of products of quadratic
forms in normal variables", Statistica Neerlandica 32; Mathai & Provost (1992),
*Quadratic Forms in Random Variables*.
"""

from __future__ import annotations

import functools
import itertools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from pgjax.estimators import InputError, checks

__all__ = [
    "ONE_STEP_ESTIMATORS",
    "EstimatorMoments",
    "LQGGradient",
    "LinearQuadraticGaussian",
    "lqg_cost",
    "lqg_gradient",
    "lqg_is_stable",
    "lqg_one_step_moments",
    "lqg_return",
    "lqg_state_covariance",
    "lqg_value_matrix",
]

ONE_STEP_ESTIMATORS = ("pathwise", "score_function")


class LinearQuadraticGaussian(NamedTuple):
    """An LQG problem with n states and m inputs, as arrays (a pytree: jit and vmap take it).

    Attributes:
      A: ``[n, n]`` dynamics.
      B: ``[n, m]`` input matrix.
      Q: ``[n, n]`` state cost, ⪰ 0.
      R: ``[m, m]`` input cost, ≻ 0.
      W: ``[n, n]`` process-noise covariance, ⪰ 0.
      initial_cov: ``[n, n]`` Σ₀, the covariance of x₀ ~ N(0, Σ₀), ⪰ 0.
      discount: scalar γ (in [0, 1) for the infinite horizon, [0, 1] for a finite one).
    """

    A: jax.Array
    B: jax.Array
    Q: jax.Array
    R: jax.Array
    W: jax.Array
    initial_cov: jax.Array
    discount: jax.Array


class LQGGradient(NamedTuple):
    """A gradient with respect to the policy's gain and standard deviations.

    Attributes:
      K: ``[m, n]`` ∂/∂K.
      std: ``[m]`` ∂/∂σ (for log σ multiply by σ: ∂/∂log σ_i = σ_i ∂/∂σ_i).
    """

    K: jax.Array
    std: jax.Array

    def flat(self) -> jax.Array:
        """θ = [K row-major (K₀₀, K₀₁, …), σ], ``[m n + m]``: the order of
        :class:`EstimatorMoments`."""
        return jnp.concatenate([jnp.ravel(self.K), jnp.ravel(self.std)])


class EstimatorMoments(NamedTuple):
    """Mean and covariance of a single-sample gradient estimate, over θ = [vec K, σ].

    Attributes:
      mean: ``[P]``, P = m n + m, in the order of :meth:`LQGGradient.flat`.
      covariance: ``[P, P]``; the covariance of a mean of N independent estimates is
        ``covariance / N``.
    """

    mean: jax.Array
    covariance: jax.Array


# ----------------------------------------------------------------------------- checks

# How negative an eigenvalue of a concrete Q, W or Σ₀ (relative to its largest) may be
# and still count as ⪰ 0: rounding, not a wrong sign.
_PSD_TOLERANCE = 1e-6


def _error(fn: str, arg: str | None, problem: str) -> InputError:
    """The :class:`pgjax.InputError` for `arg` of ``pgjax.exact.<fn>``."""
    return InputError(f"pgjax.exact.{fn}", arg, problem)


def _float_array(x: Any, fn: str, arg: str) -> jax.Array:
    return checks.float_array(x, f"pgjax.exact.{fn}", arg)


def _shape(x: jax.Array, shape: tuple[int, ...], fn: str, arg: str, meaning: str) -> None:
    if tuple(jnp.shape(x)) != tuple(shape):
        raise _error(fn, arg, f"must be {meaning} {tuple(shape)}, got {tuple(jnp.shape(x))}")


def _check_definite(x: Any, fn: str, arg: str, name: str, *, strict: bool = False) -> None:
    """Where `x` is concrete, its symmetric part is ⪰ 0 (≻ 0 with `strict`)."""
    values = checks.concrete_values(x)
    if values is None or values.size == 0:
        return
    values = values.astype(np.float64)
    if not np.all(np.isfinite(values)):
        raise _error(fn, arg, f"must be finite, got {name} with non-finite entries")
    eigenvalues = np.linalg.eigvalsh(0.5 * (values + values.T))
    scale = max(1.0, float(np.max(np.abs(eigenvalues))))
    smallest = float(eigenvalues.min())
    if strict and smallest <= 0.0:
        raise _error(
            fn,
            arg,
            f"must be positive definite ({name} ≻ 0), got a smallest eigenvalue of {smallest:.6g}",
        )
    if smallest < -_PSD_TOLERANCE * scale:
        raise _error(
            fn,
            arg,
            f"must be positive semi-definite ({name} ⪰ 0), got a smallest "
            f"eigenvalue of {smallest:.6g}",
        )


def _checked_problem(problem: object, fn: str, *, infinite: bool) -> LinearQuadraticGaussian:
    if not isinstance(problem, LinearQuadraticGaussian):
        raise _error(
            fn, "problem", f"must be a LinearQuadraticGaussian, got {type(problem).__name__}"
        )
    A = _float_array(problem.A, fn, "problem.A")
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise _error(fn, "problem.A", f"must be the dynamics shaped [n, n], got {A.shape}")
    n = A.shape[0]
    B = _float_array(problem.B, fn, "problem.B")
    if B.ndim != 2 or B.shape[0] != n:
        raise _error(
            fn, "problem.B", f"must be the input matrix shaped [n, m] with n = {n}, got {B.shape}"
        )
    m = B.shape[1]
    Q = _float_array(problem.Q, fn, "problem.Q")
    _shape(Q, (n, n), fn, "problem.Q", "the state cost shaped [n, n] =")
    R = _float_array(problem.R, fn, "problem.R")
    _shape(R, (m, m), fn, "problem.R", "the input cost shaped [m, m] =")
    W = _float_array(problem.W, fn, "problem.W")
    _shape(W, (n, n), fn, "problem.W", "the noise covariance shaped [n, n] =")
    initial = _float_array(problem.initial_cov, fn, "problem.initial_cov")
    _shape(initial, (n, n), fn, "problem.initial_cov", "Σ₀ shaped [n, n] =")
    discount = _float_array(problem.discount, fn, "problem.discount")
    _shape(discount, (), fn, "problem.discount", "a scalar, shape")
    _check_definite(problem.Q, fn, "problem.Q", "Q")
    _check_definite(problem.R, fn, "problem.R", "R", strict=True)
    _check_definite(problem.W, fn, "problem.W", "W")
    _check_definite(problem.initial_cov, fn, "problem.initial_cov", "Σ₀")
    concrete_discount = checks.concrete_values(problem.discount)
    if concrete_discount is not None:
        gamma = float(concrete_discount)
        if infinite and not 0.0 <= gamma < 1.0:
            raise _error(
                fn,
                "problem.discount",
                f"must lie in [0, 1) for the infinite horizon (pass horizon=H for "
                f"γ = 1), got {gamma:g}",
            )
        if not 0.0 <= gamma <= 1.0:
            raise _error(fn, "problem.discount", f"must lie in [0, 1], got {gamma:g}")
    dtype = jnp.result_type(A, B, Q, R, W, initial, discount)
    return LinearQuadraticGaussian(
        A=A.astype(dtype),
        B=B.astype(dtype),
        Q=_symmetric(Q).astype(dtype),
        R=_symmetric(R).astype(dtype),
        W=W.astype(dtype),
        initial_cov=initial.astype(dtype),
        discount=discount.astype(dtype),
    )


def _checked_policy(
    problem: LinearQuadraticGaussian,
    K: ArrayLike,
    std: ArrayLike,
    fn: str,
    *,
    positive_std: bool = False,
) -> tuple[jax.Array, jax.Array]:
    n, m = problem.B.shape
    K = _float_array(K, fn, "K")
    _shape(K, (m, n), fn, "K", "the gain shaped [m, n] =")
    std = _float_array(std, fn, "std")
    if std.shape not in ((), (m,)):
        raise _error(fn, "std", f"must be σ shaped [m] = ({m},) or a scalar, got {std.shape}")
    values = checks.concrete_values(std)
    if values is not None and values.size:
        if not np.all(np.isfinite(values)) or (
            values.min() <= 0 if positive_std else values.min() < 0
        ):
            relation = "> 0" if positive_std else "≥ 0"
            raise _error(
                fn,
                "std",
                f"must be finite and {relation}, got values in "
                f"[{values.min():g}, {values.max():g}]",
            )
    dtype = jnp.result_type(problem.A, K, std)
    return K.astype(dtype), jnp.broadcast_to(std, (m,)).astype(dtype)


def _horizon(horizon: object, fn: str) -> int | None:
    return None if horizon is None else checks.positive_int(horizon, f"pgjax.exact.{fn}", "horizon")


def _checked(
    fn: str,
    problem: object,
    K: ArrayLike,
    std: ArrayLike,
    horizon: object,
    *,
    positive_std: bool = False,
) -> tuple[LinearQuadraticGaussian, jax.Array, jax.Array, int | None]:
    horizon = _horizon(horizon, fn)
    problem = _checked_problem(problem, fn, infinite=horizon is None)
    K, std = _checked_policy(problem, K, std, fn, positive_std=positive_std)
    dtype = K.dtype
    problem = LinearQuadraticGaussian(*(x.astype(dtype) for x in problem))
    if horizon is None:
        _raise_if_unstable(problem, K, fn)
    return problem, K, std, horizon


def _raise_if_unstable(problem: LinearQuadraticGaussian, K: jax.Array, fn: str) -> None:
    """Where A, B, K and γ are concrete: ρ(√γ(A + BK)) < 1, or an InputError naming it."""
    values = [checks.concrete_values(x) for x in (problem.A, problem.B, K, problem.discount)]
    if any(v is None for v in values):
        return
    A, B, gain, gamma = (np.asarray(v, np.float64) for v in values)
    radius = float(np.max(np.abs(np.linalg.eigvals(np.sqrt(gamma) * (A + B @ gain)))))
    if not radius < 1.0:
        raise _error(
            fn,
            "K",
            f"must stabilise the discounted closed loop, ρ(√γ (A + B K)) < 1, got "
            f"ρ = {radius:.6g}: the infinite-horizon cost diverges (pass horizon=H for a "
            f"finite one)",
        )


# --------------------------------------------------------------------- linear algebra


def _symmetric(x: jax.Array) -> jax.Array:
    return 0.5 * (x + x.T)


def _closed_loop(
    problem: LinearQuadraticGaussian, K: jax.Array, std: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """L = A + BK, Q_K = Q + KᵀRK, Σ_u = diag(σ²), V = W + B Σ_u Bᵀ."""
    L = problem.A + problem.B @ K
    state_cost = problem.Q + K.T @ problem.R @ K
    policy_cov = jnp.diag(std**2)
    noise = problem.W + problem.B @ policy_cov @ problem.B.T
    return L, state_cost, policy_cov, noise


def _stein_solve(L: jax.Array, gamma: jax.Array, rhs: jax.Array) -> jax.Array:
    """X with X = rhs[k] + γ L X[k] Lᵀ for each ``rhs[k]`` (``[k, n, n]``), by
    (I − γ L ⊗ L) vec X = vec rhs; ``Lᵀ`` for the value equation P = Q_K + γ Lᵀ P L."""
    n = L.shape[0]
    system = jnp.eye(n * n, dtype=L.dtype) - gamma * jnp.kron(L, L)
    solution = jnp.linalg.solve(system, rhs.reshape(rhs.shape[0], n * n).T).T
    return jax.vmap(_symmetric)(solution.reshape(rhs.shape))


def _positive_definite(solution: jax.Array) -> jax.Array:
    """Whether the symmetric `solution` is finite and ≻ 0 (no gradient flows)."""
    solution = jax.lax.stop_gradient(solution)
    finite = jnp.all(jnp.isfinite(solution))
    identity = jnp.eye(solution.shape[0], dtype=solution.dtype)
    return finite & (jnp.linalg.eigvalsh(jnp.where(finite, solution, identity))[0] > 0)


def _stable(L: jax.Array, gamma: jax.Array) -> jax.Array:
    """ρ(√γ L) < 1, as: X = I + γ L X Lᵀ has a finite positive definite solution."""
    identity = jnp.eye(L.shape[0], dtype=L.dtype)
    return _positive_definite(_stein_solve(L, gamma, identity[None])[0])


def _where_stable(stable: jax.Array, x: jax.Array, unstable_value: float) -> jax.Array:
    """`x` where the closed loop is stable, else `unstable_value` (inf or NaN) with a NaN
    gradient: ``jnp.where`` alone would give the unselected branch a zero gradient.

    The factor is 1 where stable (x · 1 and its cotangent · 1 are exact: the value and
    the gradient there are those of `x`, bit for bit) and NaN where not, so the zero
    cotangent that ``jnp.where`` sends to `x` becomes 0 · NaN = NaN.
    """
    factor = jax.lax.stop_gradient(jnp.where(stable, 1.0, jnp.nan).astype(x.dtype))
    return jnp.where(stable, x * factor, unstable_value)


class _Infinite(NamedTuple):
    value: jax.Array  # P
    covariance: jax.Array  # Σ_K
    cost: jax.Array
    stable: jax.Array


@jax.jit  # eager calls (and eager gradients) reuse its compiled solves
def _infinite(problem: LinearQuadraticGaussian, K: jax.Array, std: jax.Array) -> _Infinite:
    gamma = problem.discount
    L, state_cost, policy_cov, noise = _closed_loop(problem, K, std)
    value = _stein_solve(L.T, gamma, state_cost[None])[0]
    # one solve for Σ_K and for the stability test's X = I + γ L X Lᵀ
    covariance, test = _stein_solve(
        L,
        gamma,
        jnp.stack(
            [
                problem.initial_cov + gamma / (1.0 - gamma) * noise,
                jnp.eye(L.shape[0], dtype=L.dtype),
            ]
        ),
    )
    cost = jnp.trace(value @ problem.initial_cov) + (
        jnp.trace(problem.R @ policy_cov) + gamma * jnp.trace(value @ noise)
    ) / (1.0 - gamma)
    return _Infinite(value, covariance, cost, _positive_definite(test))


class _Finite(NamedTuple):
    values: jax.Array  # [H + 1, n, n]: P_0, …, P_H (= 0)
    covariances: jax.Array  # [H, n, n]: Σ_0, …, Σ_{H−1}
    weights: jax.Array  # [H]: γᵗ
    cost: jax.Array


@functools.partial(jax.jit, static_argnames="horizon")  # eager calls reuse its compiled scans
def _finite(
    problem: LinearQuadraticGaussian, K: jax.Array, std: jax.Array, horizon: int
) -> _Finite:
    gamma = problem.discount
    L, state_cost, policy_cov, noise = _closed_loop(problem, K, std)

    def backward(value_next, _):
        return state_cost + gamma * L.T @ value_next @ L, value_next

    value_0, value_next = jax.lax.scan(
        backward, jnp.zeros_like(state_cost), None, length=horizon, reverse=True
    )

    def forward(covariance, _):
        return L @ covariance @ L.T + noise, covariance

    _, covariances = jax.lax.scan(forward, problem.initial_cov, None, length=horizon)
    weights = gamma ** jnp.arange(horizon, dtype=gamma.dtype)
    per_step = jnp.einsum("ij,tji->t", state_cost, covariances) + jnp.trace(problem.R @ policy_cov)
    return _Finite(
        jnp.concatenate([value_0[None], value_next], axis=0),
        covariances,
        weights,
        weights @ per_step,
    )


def _cost(
    problem: LinearQuadraticGaussian, K: jax.Array, std: jax.Array, horizon: int | None
) -> jax.Array:
    if horizon is None:
        result = _infinite(problem, K, std)
        return _where_stable(result.stable, result.cost, jnp.inf)
    return _finite(problem, K, std, horizon).cost


def _cost_gradient(
    problem: LinearQuadraticGaussian, K: jax.Array, std: jax.Array, horizon: int | None
) -> LQGGradient:
    """∇C (of the cost; the return's gradient is its negative)."""
    A, B, R, gamma = problem.A, problem.B, problem.R, problem.discount
    if horizon is None:
        result = _infinite(problem, K, std)
        curvature = R + gamma * B.T @ result.value @ B  # R + γBᵀPB
        grad_K = 2.0 * (curvature @ K + gamma * B.T @ result.value @ A) @ result.covariance
        grad_std = 2.0 * std * jnp.diag(curvature) / (1.0 - gamma)
        return LQGGradient(
            jnp.where(result.stable, grad_K, jnp.nan), jnp.where(result.stable, grad_std, jnp.nan)
        )
    finite = _finite(problem, K, std, horizon)
    following = finite.values[1:]  # P_{t+1}, t = 0 … H − 1
    curvature = R + gamma * jnp.einsum("ia,tij,jb->tab", B, following, B)
    coupling = gamma * jnp.einsum("ia,tij,jb->tab", B, following, A)  # γBᵀP_{t+1}A
    grad_K = 2.0 * jnp.einsum(
        "t,tab,tbc->ac", finite.weights, curvature @ K + coupling, finite.covariances
    )
    grad_std = 2.0 * std * jnp.einsum("t,taa->a", finite.weights, curvature)
    return LQGGradient(grad_K, grad_std)


# ------------------------------------------------------------------------ public API


def lqg_cost(
    problem: LinearQuadraticGaussian, K: ArrayLike, std: ArrayLike, *, horizon: int | None = None
) -> jax.Array:
    """The expected discounted cost C = E[Σₜ γᵗ (x_tᵀQx_t + u_tᵀRu_t)] of u = Kx + σ⊙ε.

    C_H = Σ_{t<H} γᵗ [tr(Q_K Σ_t) + tr(R Σ_u)] for ``horizon=H``; the infinite horizon
    C = tr(PΣ₀) + [tr(RΣ_u) + γ tr(PV)]/(1 − γ) (see the module docstring), +inf for an
    unstable traced K (and ``jax.grad`` of it NaN there).

    Args:
      problem: a :class:`LinearQuadraticGaussian`.
      K: ``[m, n]`` the gain.
      std: ``[m]`` (or a scalar) σ ≥ 0, the policy's standard deviations.
      horizon: H ≥ 1 (static), or None for the infinite horizon.

    Returns:
      C, a scalar ≥ 0.
    """
    problem, K, std, horizon = _checked("lqg_cost", problem, K, std, horizon)
    return _cost(problem, K, std, horizon)


def lqg_return(
    problem: LinearQuadraticGaussian, K: ArrayLike, std: ArrayLike, *, horizon: int | None = None
) -> jax.Array:
    """The expected discounted return J = E[Σₜ γᵗ r_t] = −:func:`lqg_cost`.

    What the discounted reward sum of a rollout of ``pgjax.envs.LQG`` estimates (H steps
    for ``horizon=H``); −inf for an unstable traced K on the infinite horizon, where
    ``jax.grad`` of it is NaN.

    Args:
      problem: a :class:`LinearQuadraticGaussian`.
      K: ``[m, n]`` the gain.
      std: ``[m]`` (or a scalar) σ ≥ 0.
      horizon: H ≥ 1 (static), or None for the infinite horizon.

    Returns:
      J, a scalar ≤ 0.
    """
    problem, K, std, horizon = _checked("lqg_return", problem, K, std, horizon)
    return -_cost(problem, K, std, horizon)


def lqg_gradient(
    problem: LinearQuadraticGaussian, K: ArrayLike, std: ArrayLike, *, horizon: int | None = None
) -> LQGGradient:
    """∇J of the return, by the closed form of Fazel et al. (2018), Lemma 1.

    ∇_K J = −2 [(R + γBᵀPB) K + γBᵀPA] Σ_K and ∂J/∂σ_i = −2σ_i [R + γBᵀPB]_ii/(1 − γ)
    for the infinite horizon (Fazel et al.'s ∇C with K = −K_F, negated for the return),
    and the sums over t < H of the module docstring for ``horizon=H``. Policy-gradient
    estimators estimate this (the cost's gradient is its negative). NaN for an unstable
    traced K on the infinite horizon.

    Args:
      problem: a :class:`LinearQuadraticGaussian`.
      K: ``[m, n]`` the gain.
      std: ``[m]`` (or a scalar) σ ≥ 0.
      horizon: H ≥ 1 (static), or None for the infinite horizon.

    Returns:
      :class:`LQGGradient` (``K`` ``[m, n]``, ``std`` ``[m]``).
    """
    problem, K, std, horizon = _checked("lqg_gradient", problem, K, std, horizon)
    gradient = _cost_gradient(problem, K, std, horizon)
    return LQGGradient(-gradient.K, -gradient.std)


def lqg_value_matrix(
    problem: LinearQuadraticGaussian, K: ArrayLike, *, horizon: int | None = None
) -> jax.Array:
    """P: the cost-to-go from x is xᵀPx plus a constant (the noise's cost).

    Infinite horizon: P = Q_K + γLᵀPL (the discounted Lyapunov equation, solved exactly);
    ``horizon=H``: P_0 of P_H = 0, P_t = Q_K + γLᵀP_{t+1}L. It does not depend on σ.

    Args:
      problem: a :class:`LinearQuadraticGaussian`.
      K: ``[m, n]`` the gain.
      horizon: H ≥ 1 (static), or None for the infinite horizon.

    Returns:
      P, ``[n, n]``, symmetric ⪰ 0 (NaN for an unstable traced K, infinite horizon).
    """
    fn = "lqg_value_matrix"
    problem, K, _, horizon = _checked(fn, problem, K, 0.0, horizon)  # σ does not enter
    std = jnp.zeros(problem.B.shape[1], K.dtype)
    if horizon is None:
        result = _infinite(problem, K, std)
        return _where_stable(result.stable, result.value, jnp.nan)
    return _finite(problem, K, std, horizon).values[0]


def lqg_state_covariance(
    problem: LinearQuadraticGaussian, K: ArrayLike, std: ArrayLike, *, horizon: int | None = None
) -> jax.Array:
    """Σ_K = Σₜ γᵗ E[x_t x_tᵀ], the discounted state covariance of ∇_K C = 2(…)Σ_K.

    Infinite horizon: Σ_K = Σ₀ + γ/(1 − γ)V + γLΣ_KLᵀ; ``horizon=H``: Σ_{t<H} γᵗ Σ_t.

    Args:
      problem: a :class:`LinearQuadraticGaussian`.
      K: ``[m, n]`` the gain.
      std: ``[m]`` (or a scalar) σ ≥ 0.
      horizon: H ≥ 1 (static), or None for the infinite horizon.

    Returns:
      Σ_K, ``[n, n]`` (NaN for an unstable traced K, infinite horizon).
    """
    problem, K, std, horizon = _checked("lqg_state_covariance", problem, K, std, horizon)
    if horizon is None:
        result = _infinite(problem, K, std)
        return _where_stable(result.stable, result.covariance, jnp.nan)
    finite = _finite(problem, K, std, horizon)
    return jnp.einsum("t,tij->ij", finite.weights, finite.covariances)


def lqg_is_stable(problem: LinearQuadraticGaussian, K: ArrayLike) -> jax.Array:
    """Whether ρ(√γ (A + BK)) < 1, i.e. the infinite-horizon cost of K is finite.

    Computed without eigenvalues of a non-symmetric matrix (so it runs on every
    backend, traced too): the discrete Lyapunov theorem says ρ(√γL) < 1 iff
    X = I + γLXLᵀ has a positive definite solution.

    Args:
      problem: a :class:`LinearQuadraticGaussian` (γ in [0, 1]).
      K: ``[m, n]`` the gain.

    Returns:
      A bool scalar.
    """
    fn = "lqg_is_stable"
    problem = _checked_problem(problem, fn, infinite=False)
    K, _ = _checked_policy(problem, K, 0.0, fn)
    L = problem.A.astype(K.dtype) + problem.B.astype(K.dtype) @ K
    return _stable(L, problem.discount.astype(K.dtype))


# ------------------------------------------------------- one step: estimator moments


# The set partitions of the four factors Y, Y, X_p, X_q of E[Y² X_p X_q] (labels 0, 1
# for the two Y's, 2 and 3 for X_p and X_q), built once in pure Python.
def _set_partitions(items: tuple[int, ...]) -> list[list[tuple[int, ...]]]:
    if not items:
        return [[]]
    first, rest = items[0], items[1:]
    partitions = []
    for partition in _set_partitions(rest):
        partitions.append([(first,), *partition])
        for i, block in enumerate(partition):
            partitions.append([*partition[:i], (first, *block), *partition[i + 1 :]])
    return partitions


_FOUR_PARTITIONS = _set_partitions((0, 1, 2, 3))  # 15 of them


def _joint_cumulant(
    matrices: list[jax.Array], means: list[jax.Array], block: tuple[int, ...]
) -> jax.Array | float:
    """κ of the quadratic forms zᵀA_i z + c_i (i in `block`) of z ~ N(0, Σ).

    `matrices[i]` is Ã_i = A_iΣ (``[..., d, d]``, batched alike), `means[i]` the mean
    tr(Ã_i) + c_i. κ₁ is the mean; for k ≥ 2, κ = 2^{k−1} Σ over the orderings of the
    block after its first element of tr(Ã_{i_1} ⋯ Ã_{i_k}) (constants do not enter).
    """
    if len(block) == 1:
        return means[block[0]]
    total: jax.Array | float = 0.0  # an array after the first of ≥ 1 orderings
    for order in itertools.permutations(block[1:]):
        product = matrices[block[0]]
        for i in order:
            product = product @ matrices[i]
        total = total + jnp.trace(product, axis1=-2, axis2=-1)
    return 2.0 ** (len(block) - 1) * total


def _one_step_forms(
    problem: LinearQuadraticGaussian, K: jax.Array, std: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """z = (x₀, ε₀) ~ N(0, Σ_z): Σ_z, the reward's matrix −M (r = −zᵀMz), and the
    d-dimensional vectors that pick x_j, ε_i and (Ru)_i out of z."""
    n, m = problem.B.shape
    dtype = K.dtype
    gain = jnp.concatenate([K, jnp.diag(std)], axis=1)  # u = G z, [m, d]
    sigma_z = jax.scipy.linalg.block_diag(problem.initial_cov, jnp.eye(m, dtype=dtype))
    cost = jax.scipy.linalg.block_diag(problem.Q, jnp.zeros((m, m), dtype)) + (
        gain.T @ problem.R @ gain
    )
    picks_x = jnp.eye(n + m, dtype=dtype)[:n]  # [n, d]: x_j = picks_x[j] · z
    picks_eps = jnp.eye(n + m, dtype=dtype)[n:]  # [m, d]: ε_i = picks_eps[i] · z
    weighted_input = (gain.T @ problem.R).T  # [m, d]: (Ru)_i = weighted_input[i] · z
    return sigma_z, -cost, picks_x, picks_eps, weighted_input


def _outer_sym(a: jax.Array, b: jax.Array) -> jax.Array:
    """½(a bᵀ + b aᵀ) for batches of vectors: zᵀ(·)z = (aᵀz)(bᵀz)."""
    outer = a[..., :, None] * b[..., None, :]
    return 0.5 * (outer + jnp.swapaxes(outer, -1, -2))


def _pathwise_moments(
    problem: LinearQuadraticGaussian, K: jax.Array, std: jax.Array
) -> EstimatorMoments:
    """∇_θ r(x₀, Kx₀ + σ⊙ε₀): ∂/∂K_ij = −2(Ru)_i x_j, ∂/∂σ_i = −2(Ru)_i ε_i, each a
    quadratic form zᵀA_p z; mean tr(A_pΣ), covariance 2 tr(A_pΣA_qΣ)."""
    sigma_z, _, picks_x, picks_eps, weighted_input = _one_step_forms(problem, K, std)
    n, m = picks_x.shape[0], picks_eps.shape[0]
    forms_K = -2.0 * _outer_sym(weighted_input[:, None, :], picks_x[None, :, :])  # [m, n, d, d]
    forms_std = -2.0 * _outer_sym(weighted_input, picks_eps)  # [m, d, d]
    forms = jnp.concatenate([forms_K.reshape((m * n,) + forms_std.shape[1:]), forms_std])
    tilde = forms @ sigma_z
    mean = jnp.trace(tilde, axis1=-2, axis2=-1)
    covariance = 2.0 * jnp.einsum("pij,qji->pq", tilde, tilde)
    return EstimatorMoments(mean, _symmetric(covariance))


def _score_function_moments(
    problem: LinearQuadraticGaussian, K: jax.Array, std: jax.Array, baseline: jax.Array
) -> EstimatorMoments:
    """(r − b) ∇_θ log π(u₀|x₀) with ∇_{K_ij} log π = ε_i x_j / σ_i and
    ∇_{σ_i} log π = (ε_i² − 1)/σ_i: each component Y·X_p with Y = −zᵀMz − b and
    X_p = zᵀN_p z + c_p, so E[Y X_p] and E[Y² X_p X_q] are sums over set partitions of
    joint cumulants."""
    sigma_z, reward_form, picks_x, picks_eps, _ = _one_step_forms(problem, K, std)
    n, m = picks_x.shape[0], picks_eps.shape[0]
    forms_K = _outer_sym(picks_eps[:, None, :], picks_x[None, :, :]) / std[:, None, None, None]
    forms_std = _outer_sym(picks_eps, picks_eps) / std[:, None, None]
    forms = jnp.concatenate([forms_K.reshape((m * n,) + forms_std.shape[1:]), forms_std])
    shifts = jnp.concatenate([jnp.zeros(m * n, K.dtype), -1.0 / std])
    tilde_y = reward_form @ sigma_z  # [d, d]
    tilde_x = forms @ sigma_z  # [P, d, d]
    mean_y = jnp.trace(tilde_y) - baseline
    mean_x = jnp.trace(tilde_x, axis1=-2, axis2=-1) + shifts
    mean = mean_y * mean_x + 2.0 * jnp.einsum("ij,pji->p", tilde_y, tilde_x)
    num = tilde_x.shape[0]
    # the four factors, broadcast over the (p, q) grid: Y, Y, X_p, X_q
    matrices = [tilde_y, tilde_y, tilde_x[:, None], tilde_x[None, :]]
    means = [mean_y, mean_y, mean_x[:, None], mean_x[None, :]]
    second = jnp.zeros((num, num), K.dtype)
    for partition in _FOUR_PARTITIONS:
        term: jax.Array | float = 1.0
        for block in partition:
            term = term * _joint_cumulant(matrices, means, block)
        second = second + term
    covariance = second - mean[:, None] * mean[None, :]
    return EstimatorMoments(mean, _symmetric(covariance))


def lqg_one_step_moments(
    problem: LinearQuadraticGaussian,
    K: ArrayLike,
    std: ArrayLike,
    estimator: str,
    *,
    baseline: ArrayLike | None = None,
) -> EstimatorMoments:
    """Exact mean and covariance of one single-sample gradient estimate of J₁, H = 1.

    One draw x₀ ~ N(0, Σ₀), ε₀ ~ N(0, I), u₀ = Kx₀ + σ⊙ε₀, r₀ = −(x₀ᵀQx₀ + u₀ᵀRu₀)
    (the dynamics do not enter: the first reward is paid before the first step). The
    estimate of ∇_θ J₁, θ = (K, σ):

    - ``"pathwise"``: ∇_θ r₀ through u₀ with ε₀ fixed: ∂/∂K_ij = −2(Ru₀)_i x₀_j,
      ∂/∂σ_i = −2(Ru₀)_i ε₀_i (what ``pgjax.pathwise_gradient`` computes for one rollout
      of length 1);
    - ``"score_function"``: (r₀ − b) ∇_θ log π(u₀|x₀), with ∇_{K_ij} log π = ε₀_i x₀_j/σ_i
      and ∇_{σ_i} log π = (ε₀_i² − 1)/σ_i (``pgjax.rollout_score_function_gradient``,
      with a constant baseline b).

    Both are unbiased: ``mean`` equals ``lqg_gradient(problem, K, std, horizon=1).flat()``.
    The moments are exact traces (see the module docstring): the pathwise covariance
    needs the fourth moments of z, the score function's the eighth.

    Args:
      problem: a :class:`LinearQuadraticGaussian` (A, W and γ do not enter).
      K: ``[m, n]`` the gain.
      std: ``[m]`` (or a scalar) σ > 0.
      estimator: one of :data:`ONE_STEP_ESTIMATORS`.
      baseline: a scalar b subtracted from r₀ (``"score_function"`` only); None means 0.

    Returns:
      :class:`EstimatorMoments`: ``mean`` ``[m n + m]`` and ``covariance``
      ``[m n + m, m n + m]`` over θ = [K row-major, σ].
    """
    fn = "lqg_one_step_moments"
    if not isinstance(estimator, str) or estimator not in ONE_STEP_ESTIMATORS:
        raise _error(fn, "estimator", f"must be one of {ONE_STEP_ESTIMATORS}, got {estimator!r}")
    problem, K, std, _ = _checked(fn, problem, K, std, 1, positive_std=True)
    if estimator == "pathwise":
        if baseline is not None:
            raise _error(
                fn,
                "baseline",
                "must be None for the pathwise estimator (a baseline "
                "only changes the score function's)",
            )
        return _pathwise_moments(problem, K, std)
    if baseline is None:
        baseline = jnp.zeros((), K.dtype)
    baseline = _float_array(
        jnp.asarray(baseline, K.dtype) if isinstance(baseline, (int, float)) else baseline,
        fn,
        "baseline",
    )
    if baseline.ndim != 0:
        raise _error(fn, "baseline", f"must be a scalar, got shape {baseline.shape}")
    return _score_function_moments(problem, K, std, baseline.astype(K.dtype))
