"""Newton's method in the control space (paper §5.1, eq. 24-30): the generic solver.

A numerical method, not a planner: the §5.1 joint-space path planner
(:mod:`fusion.replan.control_space`) and the §5.2 velocity-space calibration
(:mod:`fusion.estimators.velocity_space`) are two problems it solves, so it stands below
both layers, beside :mod:`fusion.geometry`.

A system ``x_dot = f(x, u)`` is driven over ``[0, T]`` by a control held constant on
each of ``M`` intervals of length ``h = T / M``: ``u_bar = (u_0, ..., u_{M-1})``. The
final-state error (paper eq. 25, 36)

    eps(u_bar) = F(x(T)) - x_d

is driven to zero by the iteration (paper eq. 30)

    u_bar(k+1) = u_bar(k) - gamma_k [D_M]^+ eps(k),

where ``D_M = d x(T) / d u_bar`` (paper eq. 29) is assembled from the discrete
linearisation ``delta x(k+1) = Psi(k) delta x(k) + Gamma(k) delta u(k)`` (paper eq. 28),
chained through the task Jacobian ``dF/dx`` at ``x(T)``. ``[.]^+`` is the Moore-Penrose
pseudo-inverse (minimum-norm step), and ``gamma_k`` comes from a backtracking line
search that only accepts a step when ``||eps||`` decreases: the paper's property that
``||eps||`` decreases monotonically holds by construction.

Linearisation (``ControlSpaceProblem.linearization``):

- ``"exact"`` (default): ``Psi(k) = d x(k+1) / d x(k)`` and ``Gamma(k) = d x(k+1) / d u(k)``
  of the discrete step actually taken. With a problem-supplied ``discretize`` (an exact
  per-interval flow, as in the velocity space) those are its own derivatives; otherwise
  each interval is integrated with RK4 (``substeps`` steps) together with the
  variational equations ``Phi_dot = A Phi``, ``Gamma_dot = A Gamma + B``, which gives the
  derivative of the RK4 map itself. D_M then equals finite differences of the rollout.
- ``"frozen"``: eq. (28) literally, ``A`` and ``B`` frozen at the start of the interval:
  ``Psi = exp(A h)``, ``Gamma = int_0^h exp(A s) ds B`` (one Van Loan matrix exponential).
  Exact when ``A`` and ``B`` are constant on the interval (e.g. ``x_dot = u``).

Units are whatever the problem's are (time in seconds).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

Vector = np.ndarray
Dynamics = Callable[[Vector, Vector], np.ndarray]
#: ``discretize(x_k, u_k, h) -> (x_{k+1}, Psi(k), Gamma(k))``: an exact interval step.
Discretization = Callable[[Vector, Vector, float], tuple[Vector, np.ndarray, np.ndarray]]
LINEARIZATIONS = ("exact", "frozen")
#: A step removing less than this fraction of eps lowers ||eps|| by under its round-off
#: (by ~ removable^2 / (2 ||eps||)): the least-squares optimum is reached.
_LINE_SEARCH_FLOOR = 1e-6
_STATIONARY = np.sqrt(np.finfo(float).eps)
#: Gram pivots below this fraction of the largest diagonal are round-off (~64 machine eps).
_GRAM_FLOOR = 64 * np.finfo(float).eps


@dataclass(frozen=True, eq=False)
class ControlSpaceProblem:
    """A steering problem: reach a task value at ``T`` with piecewise-constant control.

    Attributes:
        f: ``x_dot = f(x, u)`` (paper eq. 24, 35).
        dfdx: ``A(x, u) = df/dx``, shape (n, n).
        dfdu: ``B(x, u) = df/du``, shape (n, m) (the paper's ``J_k``, ``J_bar``).
        x0: the initial state, shape (n,).
        control_dim: ``m``, the size of ``u``.
        horizon: ``T`` [s].
        M: the number of control intervals.
        x_desired: ``x_d`` of eq. (25); eps = task(x(T)) - x_desired. Zero when None and a
            task is given (the task is then an error itself).
        task: ``F(x)``, the task coordinates of the final state; the state itself when None.
        task_jacobian: ``dF/dx``; required with ``task``.
        discretize: an exact interval step with its derivatives (overrides RK4).
        flow: the same step without derivatives (cheaper rollouts); from ``discretize``
            when None.
        substeps: RK4 steps per interval when no ``discretize`` is given.
        linearization: ``"exact"`` or ``"frozen"`` (paper eq. 28 literally); see the module.
    """

    f: Dynamics
    dfdx: Dynamics
    dfdu: Dynamics
    x0: Vector
    control_dim: int
    horizon: float
    M: int
    x_desired: Vector | None = None
    task: Callable[[Vector], Vector] | None = None
    task_jacobian: Callable[[Vector], np.ndarray] | None = None
    discretize: Discretization | None = None
    flow: Callable[[Vector, Vector, float], Vector] | None = None
    substeps: int = 4
    linearization: str = "exact"

    def __post_init__(self) -> None:
        object.__setattr__(self, "x0", np.asarray(self.x0, dtype=float).copy())
        if self.x0.ndim != 1:
            raise ValueError(f"x0 must be a vector, got shape {self.x0.shape}")
        if self.M < 1 or self.horizon <= 0 or self.control_dim < 1 or self.substeps < 1:
            raise ValueError("need M >= 1, horizon > 0, control_dim >= 1 and substeps >= 1")
        if self.linearization not in LINEARIZATIONS:
            raise ValueError(f"linearization must be one of {LINEARIZATIONS}")
        if (self.task is None) != (self.task_jacobian is None):
            raise ValueError("give task and task_jacobian together")
        if self.task is None and self.x_desired is None:
            raise ValueError("give x_desired, or a task (and its Jacobian)")

    @property
    def h(self) -> float:
        """The interval length ``T / M`` [s]."""
        return self.horizon / self.M

    @property
    def times(self) -> np.ndarray:
        """The interval boundaries ``t_k = k h``, shape (M + 1,) [s]."""
        return np.linspace(0.0, self.horizon, self.M + 1)

    # -- the error at T (paper eq. 25) -------------------------------------------------

    def error(self, x_T: Vector) -> Vector:
        """``eps = F(x(T)) - x_d`` (paper eq. 25, 36)."""
        value = self.task(x_T) if self.task is not None else x_T
        return value - self.x_desired if self.x_desired is not None else np.asarray(value)

    def error_jacobian(self, x_T: Vector) -> np.ndarray:
        """``d eps / d x(T)``: the task Jacobian (identity without a task)."""
        if self.task_jacobian is None:
            return np.eye(len(x_T))
        return np.asarray(self.task_jacobian(x_T), dtype=float)

    # -- integration ---------------------------------------------------------------------

    def step(self, x: Vector, u: Vector) -> Vector:
        """The state one interval on, under constant ``u``."""
        if self.flow is not None:
            return self.flow(x, u, self.h)
        if self.discretize is not None:
            return self.discretize(x, u, self.h)[0]
        dt = self.h / self.substeps
        for _ in range(self.substeps):
            x = _rk4(lambda y: self.f(y, u), x, dt)
        return x

    def linear_step(self, x: Vector, u: Vector) -> tuple[Vector, np.ndarray, np.ndarray]:
        """``(x(k+1), Psi(k), Gamma(k))`` of one interval (paper eq. 28)."""
        if self.linearization == "frozen":
            return self.step(x, u), *_frozen_linearization(self, x, u)
        if self.discretize is not None:
            return self.discretize(x, u, self.h)
        return _rk4_variational(self, x, u)

    def rollout(self, u_bar: np.ndarray) -> np.ndarray:
        """The states at the interval boundaries, shape (M + 1, n), for controls (M, m)."""
        u_bar = self._controls(u_bar)
        xs = np.empty((self.M + 1, len(self.x0)))
        xs[0] = self.x0
        for k in range(self.M):
            xs[k + 1] = self.step(xs[k], u_bar[k])
        return xs

    def linearize(self, u_bar: np.ndarray) -> tuple[np.ndarray, list, list]:
        """States (M + 1, n) and, per interval, ``Psi(k)`` (n, n) and ``Gamma(k)`` (n, m).

        ``Psi(k)`` is a dense array, or whatever the problem's ``discretize`` returns that
        supports ``S @ Psi`` (a structured operator); ``Gamma(k)`` is a dense array.
        """
        u_bar = self._controls(u_bar)
        xs = np.empty((self.M + 1, len(self.x0)))
        xs[0] = self.x0
        Psi, Gamma = [], []
        for k in range(self.M):
            xs[k + 1], Psi_k, Gamma_k = self.linear_step(xs[k], u_bar[k])
            Psi.append(Psi_k)
            Gamma.append(np.asarray(Gamma_k, dtype=float))
        return xs, Psi, Gamma

    def _controls(self, u_bar: np.ndarray) -> np.ndarray:
        u_bar = np.asarray(u_bar, dtype=float)
        if u_bar.shape != (self.M, self.control_dim):
            raise ValueError(
                f"controls must have shape ({self.M}, {self.control_dim}), got {u_bar.shape}"
            )
        return u_bar


def d_matrix(Psi: Sequence, Gamma: Sequence[np.ndarray], S: np.ndarray | None = None) -> np.ndarray:
    """``S D_M`` with ``D_M = [Psi(M-1)..Psi(1) Gamma(0), ..., Psi(M-1) Gamma(M-2), Gamma(M-1)]``.

    Paper eq. (29): ``delta x(M) = D_M delta u_bar``, shape (n, M m) for ``S = I``;
    ``S`` (r, n), e.g. the task Jacobian, is applied first (the cheaper backward pass:
    ``S <- S Psi(k)``). Columns are ordered interval by interval (``u_bar.ravel()`` of an
    (M, m) array). ``Psi`` items may be arrays or operators supporting ``S @ Psi``.
    """
    M, (n, m) = len(Gamma), Gamma[0].shape
    S = np.eye(n) if S is None else np.asarray(S, dtype=float)
    D = np.empty((S.shape[0], M * m))
    for k in range(M - 1, -1, -1):
        D[:, k * m : (k + 1) * m] = S @ Gamma[k]
        S = S @ Psi[k]
    return D


@dataclass(frozen=True, eq=False)
class ControlSpaceSolution:
    """The controls found and how they were reached.

    Attributes:
        u: the controls, shape (M, m), constant on ``[t_k, t_{k+1})``.
        x: the states at the interval boundaries, shape (M + 1, n).
        times: the interval boundaries, shape (M + 1,) [s].
        eps_history: ``||eps||`` after each iteration, the initial guess first; never
            increasing.
        steps: the accepted line-search step ``gamma_k`` of each iteration.
        final_states: ``x(T)`` after each iteration, the initial guess first.
        converged: ``||eps|| <= tol``, or a least-squares stationary point for targets no
            control reaches exactly: the part of eps the linearisation can remove,
            ``||D_M [D_M]^+ eps||``, is below ``tol`` or below ``sqrt(machine eps) ||eps||``
            (where no step can lower ``||eps||`` by more than its round-off).
        iterations: Newton iterations performed.
    """

    u: np.ndarray
    x: np.ndarray
    times: np.ndarray
    eps_history: np.ndarray
    steps: np.ndarray
    final_states: np.ndarray
    converged: bool
    iterations: int

    @property
    def eps_norm(self) -> float:
        """The final ``||eps||``."""
        return float(self.eps_history[-1])


def solve(
    problem: ControlSpaceProblem,
    u0: np.ndarray | None = None,
    *,
    tol: float = 1e-10,
    max_iterations: int = 50,
    step: float = 1.0,
    backtracking: float = 0.5,
    min_step: float = 1e-8,
    rcond: float = 1e-7,
) -> ControlSpaceSolution:
    """Newton's method in the control space (paper eq. 30), from ``u0`` (zero when None).

    Args:
        problem: the system, horizon and target.
        u0: initial controls (M, m); the paper's ``u(0) = 0`` when None.
        tol: stop when ``||eps|| <= tol`` (or the removable part of eps is).
        max_iterations: Newton iterations at most.
        step: the first ``gamma_k`` tried (1 = Newton; the paper's §6 uses beta = 0.75).
        backtracking: factor by which gamma shrinks while ``||eps||`` does not decrease.
        min_step: smallest gamma tried before the iteration stops.
        rcond: relative cut-off of the pseudo-inverse's singular values (D_M may be rank
            deficient: in the velocity space its rank is 6); resolved down to ~1e-7.
    """
    u = np.zeros((problem.M, problem.control_dim)) if u0 is None else problem._controls(u0)
    xs = problem.rollout(u)
    eps = problem.error(xs[-1])
    norms, steps, finals = [float(np.linalg.norm(eps))], [], [xs[-1]]
    converged = norms[0] <= tol
    while not converged and len(steps) < max_iterations:
        xs, Psi, Gamma = problem.linearize(u)
        D = d_matrix(Psi, Gamma, problem.error_jacobian(xs[-1]))  # paper eq. (29)
        du, removable = minimum_norm_step(D, eps, rcond)
        if removable <= max(tol, _STATIONARY * norms[-1]):
            converged = True  # least-squares stationary: no step can lower ||eps|| measurably
            break
        accepted = _line_search(problem, u, du, norms[-1], step, backtracking, min_step)
        if accepted is None:
            # No step lowers ||eps|| in floating point. If what a step could still remove is
            # this small, ||eps|| can drop by at most removable^2 / (2 ||eps||) <= 5e-13 of
            # itself: the least-squares optimum is reached (noisy data), not a failure.
            converged = removable <= _LINE_SEARCH_FLOOR * norms[-1]
            break
        u, xs, eps, gamma = accepted
        norms.append(float(np.linalg.norm(eps)))
        steps.append(gamma)
        finals.append(xs[-1])
        converged = norms[-1] <= tol
    return ControlSpaceSolution(
        u=u,
        x=xs,
        times=problem.times,
        eps_history=np.array(norms),
        steps=np.array(steps),
        final_states=np.array(finals),
        converged=bool(converged),
        iterations=len(steps),
    )


def minimum_norm_step(D: np.ndarray, eps: Vector, rcond: float = 1e-7) -> tuple[np.ndarray, float]:
    """``[D]^+ eps`` (Moore-Penrose, minimum norm) and ``||D [D]^+ eps||``, what it removes.

    From a pivoted Cholesky factor ``L`` (r x rank) of the smaller Gram matrix (``D D^T``
    for a wide D, the usual case; ``D^T D`` for a tall one) and a QR of ``L``: the SVD's
    step for singular values above ``rcond`` times the largest (resolved down to ~1e-7),
    through a handful of small operations instead of an SVD's many large ones (which a
    busy machine's threaded BLAS makes slow).
    """
    wide = D.shape[0] <= D.shape[1]
    G = D @ D.T if wide else D.T @ D
    L = _pivoted_cholesky(G, max(rcond**2, _GRAM_FLOOR))
    if L.shape[1] == 0:
        return np.zeros(D.shape[1]), 0.0
    Q, R = np.linalg.qr(L)  # G = Q R R^T Q^T, so G^+ = Q R^-T R^-1 Q^T
    rhs = eps if wide else D.T @ eps
    coefficients = Q.T @ rhs
    z = Q @ np.linalg.solve(R.T, np.linalg.solve(R, coefficients))
    if wide:
        return D.T @ z, float(np.linalg.norm(coefficients))
    return z, float(np.linalg.norm(D @ z))


def _pivoted_cholesky(G: np.ndarray, tol: float) -> np.ndarray:
    """``L`` (n x k) with ``G ~ L L^T``, stopping when no pivot exceeds ``tol max diag G``."""
    n = len(G)
    residual = np.diag(G).astype(float).copy()
    limit = tol * max(float(residual.max(initial=0.0)), 0.0)
    L = np.zeros((n, n))
    for j in range(n):
        p = int(np.argmax(residual))
        if residual[p] <= limit or residual[p] <= 0.0:
            return L[:, :j]
        column = (G[:, p] - L[:, :j] @ L[p, :j]) / np.sqrt(residual[p])
        L[:, j] = column
        residual -= column**2
        residual[p] = 0.0
    return L


def _line_search(problem, u, du, eps_norm, gamma, backtracking, min_step):
    """The first ``gamma`` (halving) whose step lowers ``||eps||``; None if none does."""
    du = du.reshape(u.shape)
    while gamma >= min_step:
        u_try = u - gamma * du  # paper eq. (30)
        xs = problem.rollout(u_try)
        eps = problem.error(xs[-1])
        if np.linalg.norm(eps) < eps_norm:  # False for NaN too
            return u_try, xs, eps, gamma
        gamma *= backtracking
    return None


# -- interval integration ------------------------------------------------------------------


def _rk4(g: Callable[[Vector], Vector], y: Vector, dt: float) -> Vector:
    k1 = g(y)
    k2 = g(y + 0.5 * dt * k1)
    k3 = g(y + 0.5 * dt * k2)
    k4 = g(y + dt * k3)
    return y + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _rk4_variational(problem: ControlSpaceProblem, x: Vector, u: Vector):
    """RK4 on ``(x, Phi, Gamma)``: the step and its exact derivatives w.r.t. x and u."""
    n, m = len(x), problem.control_dim

    def g(z: Vector) -> Vector:
        y = z[:n]
        sensitivities = z[n:].reshape(n, n + m)
        A, B = problem.dfdx(y, u), problem.dfdu(y, u)
        d_sens = A @ sensitivities
        d_sens[:, n:] += B
        return np.concatenate([problem.f(y, u), d_sens.ravel()])

    z = np.concatenate([x, np.hstack([np.eye(n), np.zeros((n, m))]).ravel()])
    dt = problem.h / problem.substeps
    for _ in range(problem.substeps):
        z = _rk4(g, z, dt)
    sensitivities = z[n:].reshape(n, n + m)
    return z[:n], sensitivities[:, :n], sensitivities[:, n:]


def _frozen_linearization(problem: ControlSpaceProblem, x: Vector, u: Vector):
    """Paper eq. (28): ``exp(A h)`` and ``int_0^h exp(A s) ds B`` with A, B at the start."""
    n, m = len(x), problem.control_dim
    block = np.zeros((n + m, n + m))
    block[:n, :n] = problem.dfdx(x, u)
    block[:n, n:] = problem.dfdu(x, u)
    E = scipy.linalg.expm(block * problem.h)  # Van Loan: [[e^{Ah}, int e^{As} ds B], [0, I]]
    return E[:n, :n], E[:n, n:]
