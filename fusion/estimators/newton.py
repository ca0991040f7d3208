"""The paper's Newton baseline (§3.1, eq. 2-6): least squares over ``x = [p, Phi]``.

The base error is parameterised as in the paper's eq. (2), ``x = [p (m), Phi (rad)]``
with ``Phi = [phi, theta, psi]`` the ZYX Euler angles, ``R(Phi) = Rz(phi) Ry(theta)
Rx(psi)``. Over the N point pairs (encoder FK points, camera back-projections, laser
reflectors: whatever :func:`~fusion.estimators.closed_form.point_pairs` gives) the
residual is the paper's eq. (4), unweighted,

    f_i(x) = p_planned_i - p - R(Phi) p_actual_i                  [m], f in R^3N

and the iteration is eq. (6), ``x(k+1) = x(k) - beta J^+ f`` with the left
pseudo-inverse ``J^+ = (J^T J)^-1 J^T`` of the analytic Jacobian (5). The paper
recommends Levenberg-Marquardt (Motta et al., 2001) for ill-conditioned grids:
``method="lm"`` solves ``(J^T J + lambda diag(J^T J)) dx = J^T f`` instead, with the
usual accept/reject update of lambda, and without beta.

Stopping test: the relative step ``|x(k+1) - x(k)| / max(|x(k+1)|, 1e-3) <= tol`` (the
norm mixes m and rad, as x does). After each step the Euler angles are wrapped into
``[-pi, pi]``: f and J are 2 pi-periodic in them, so the iterates are the same poses, and
|x| stays bounded (a step near gimbal lock would otherwise wind phi and psi up). With
``beta < 1`` the error contracts by about ``1 - beta`` per iteration, so when the test is
met the error left is about ``(1 - beta) / beta * tol * |x|`` (~1e-7 for the defaults):
ask a smaller tol for more.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fusion.errors import DegenerateGrid, UsageError
from fusion.estimators.base import CONDITION_LIMIT, Estimate, residual_statistics, sensors_of
from fusion.estimators.closed_form import horn, point_pairs, sandwich_covariance, stack_pairs
from fusion.geometry import pose_from_rpy_zyx, rpy_zyx_from_rot
from fusion.sensors.base import MeasurementModel

#: Floor [m or rad] of |x| in the relative step, so a near-identity x is not divided by ~0.
STEP_FLOOR = 1e-3
#: LM: lambda is divided by this on an accepted step and multiplied on a rejected one.
LM_FACTOR = 10.0
#: LM: lambda above which the damped step cannot lower the cost any more (stalled).
LM_MAX_LAMBDA = 1e12
METHODS = ("newton", "lm")


@dataclass(frozen=True)
class NewtonRun:
    """The iterates of one run on stacked point pairs.

    ``xs``: ``x = [p (m), Phi (rad)]`` after each iteration, the initial guess first;
    ``relative_steps``: the stopping quantity of each iteration; ``rejected``: LM trials
    that did not lower the cost (the iterate repeats); ``lm_lambda``: lambda at the end;
    ``costs``: ``|f|^2`` [m^2] at each iterate of ``xs``.
    """

    xs: tuple[np.ndarray, ...]
    converged: bool
    relative_steps: tuple[float, ...]
    rejected: int = 0
    lm_lambda: float | None = None
    stalled: bool = False
    costs: tuple[float, ...] = field(default=())

    @property
    def x(self) -> np.ndarray:
        """The final parameters ``[p (m), Phi (rad)]``."""
        return self.xs[-1]

    @property
    def iterations(self) -> int:
        """Iterations (LM: trials, accepted or not) performed."""
        return len(self.xs) - 1


def rotation_and_derivatives(Phi: Sequence[float]) -> np.ndarray:
    """``[R, dR/dphi, dR/dtheta, dR/dpsi]`` (4, 3, 3) at ZYX Euler angles Phi [rad].

    ``R = Rz(phi) Ry(theta) Rx(psi)`` (paper eq. 2) and its analytic derivatives, the
    products ``dRz/dphi Ry Rx``, ``Rz dRy/dtheta Rx`` and ``Rz Ry dRx/dpsi`` written out
    (for eq. 5), with ``dRz/dphi = [[-s, -c, 0], [c, -s, 0], [0, 0, 0]]``,
    ``dRy/dtheta = [[-s, 0, c], [0, 0, 0], [-c, 0, -s]]``,
    ``dRx/dpsi = [[0, 0, 0], [0, -s, -c], [0, c, -s]]``.
    """
    phi, theta, psi = (float(a) for a in Phi)
    cz, sz = math.cos(phi), math.sin(phi)
    cy, sy = math.cos(theta), math.sin(theta)
    cx, sx = math.cos(psi), math.sin(psi)
    # Ry Rx = [[cy, sy sx, sy cx], [0, cx, -sx], [-sy, cy sx, cy cx]].
    a, b = sy * sx, sy * cx
    return np.array(
        [
            # R = Rz Ry Rx
            [cz * cy, cz * a - sz * cx, cz * b + sz * sx],
            [sz * cy, sz * a + cz * cx, sz * b - cz * sx],
            [-sy, cy * sx, cy * cx],
            # dR/dphi = dRz/dphi Ry Rx
            [-sz * cy, -sz * a - cz * cx, -sz * b + cz * sx],
            [cz * cy, cz * a - sz * cx, cz * b + sz * sx],
            [0.0, 0.0, 0.0],
            # dR/dtheta = Rz dRy/dtheta Rx
            [-cz * sy, cz * cy * sx, cz * cy * cx],
            [-sz * sy, sz * cy * sx, sz * cy * cx],
            [-cy, -a, -b],
            # dR/dpsi = Rz Ry dRx/dpsi
            [0.0, cz * b + sz * sx, -cz * a + sz * cx],
            [0.0, sz * b - cz * sx, -sz * a - cz * cx],
            [0.0, cy * cx, -cy * sx],
        ]
    ).reshape(4, 3, 3)


class _Linearisation:
    """``[J | f]`` (3N, 7) of eq. (4)-(5) at any x, from one product per x.

    Row ``3i + r`` holds ``[d f_ir / dx, f_ir]``. With the points in homogeneous form
    ``[p_actual_i, 1]``, every column is linear in them: ``-e_r`` (df/dp, from the 1),
    ``-(dR/dPhi_k p_actual_i)_r`` and ``p_planned_ir - p_r - (R p_actual_i)_r``.
    """

    def __init__(self, p_planned: np.ndarray, p_actual: np.ndarray) -> None:
        n = len(p_actual)
        self.points = np.column_stack([p_actual, np.ones(n)])  # (N, 4)
        offset = np.zeros((n, 3, 7))
        offset[:, :, 6] = p_planned
        self.offset = offset.reshape(n, 21)
        self.coefficients = np.zeros((4, 3, 7))
        self.coefficients[3, :, :3] = -np.eye(3)  # paper: df/dp = -[I ... I]^T

    def at(self, x: np.ndarray) -> np.ndarray:
        """``[J | f]`` (3N, 7) at ``x = [p (m), Phi (rad)]``."""
        M = rotation_and_derivatives(x[3:])
        W = self.coefficients
        W[:3, :, 3:6] = -M[1:].transpose(2, 1, 0)  # paper eq. (5): -dR/dPhi_k p_actual_i
        W[:3, :, 6] = -M[0].T  # paper eq. (4): -R p_actual_i ...
        W[3, :, 6] = -x[:3]  # ... - p
        return (self.points @ W.reshape(4, 21) + self.offset).reshape(-1, 7)


def residual(x: np.ndarray, p_planned: np.ndarray, p_actual: np.ndarray) -> np.ndarray:
    """Paper eq. (4): ``f_i = p_planned_i - p - R(Phi) p_actual_i`` stacked, (3N,) [m]."""
    return _Linearisation(p_planned, p_actual).at(x)[:, 6].copy()


def jacobian(x: np.ndarray, p_actual: np.ndarray) -> np.ndarray:
    """Paper eq. (5): ``J = [df/dp, df/dPhi]`` (3N, 6), ``df/dp = -[I ... I]^T``."""
    return _Linearisation(np.zeros_like(p_actual), p_actual).at(x)[:, :6].copy()


def iterate(
    p_planned: np.ndarray,
    p_actual: np.ndarray,
    x0: np.ndarray,
    *,
    beta: float = 0.75,
    max_iterations: int = 100,
    tol: float = 1e-6,
    method: str = "newton",
    lm_lambda: float = 1e-3,
) -> NewtonRun:
    """Run eq. (6) (or LM) on stacked pairs ``p_planned`` (N, 3) [m, planned frame] and
    ``p_actual`` (N, 3) [m, actual frame] from ``x0 = [p, Phi]``.

    Raises:
        DegenerateGrid: ``J^T J`` is singular (Newton mode).
    """
    x = np.array(x0, dtype=float).reshape(6)
    stack = _Linearisation(p_planned, p_actual)
    if method == "lm":
        return _levenberg_marquardt(stack, x, max_iterations, tol, lm_lambda)
    return _newton(stack, x, beta, max_iterations, tol)


def _normal_equations(K: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``|f|^2`` [m^2], ``J^T J`` (6, 6) and ``J^T f`` (6,) from ``K = [J | f]``."""
    G = K.T @ K
    return float(G[6, 6]), G[:6, :6], G[:6, 6]


def _newton(
    stack: _Linearisation, x: np.ndarray, beta: float, max_iterations: int, tol: float
) -> NewtonRun:
    """Paper eq. (6) with the relative-step stopping test."""
    xs, steps, costs = [x], [], []
    for _ in range(max_iterations):
        cost, JTJ, JTf = _normal_equations(stack.at(x))
        costs.append(cost)
        _check_normal_matrix(JTJ)
        # paper eq. (6): x(k+1) = x(k) - beta (J^T J)^-1 J^T f, solved, not inverted.
        step = -beta * np.linalg.solve(JTJ, JTf)
        x = _wrap_angles(x + step)
        xs.append(x)
        steps.append(_relative_step(step, x))
        if steps[-1] <= tol:
            break
    f = stack.at(x)[:, 6]
    costs.append(float(f @ f))
    converged = bool(steps) and steps[-1] <= tol
    return NewtonRun(tuple(xs), converged, tuple(steps), costs=tuple(costs))


def _levenberg_marquardt(
    stack: _Linearisation, x: np.ndarray, max_iterations: int, tol: float, lam: float
) -> NewtonRun:
    """LM (Motta et al. 2001): ``(J^T J + lambda diag(J^T J)) dx = J^T f``, no beta.

    A trial that lowers ``|f|^2`` is accepted (lambda / 10), else rejected (lambda * 10,
    x stays). As in MINPACK, the stopping test is on the proposed step, accepted or not:
    on exact data the cost reaches rounding level before the steps are below a tight tol.
    """
    xs, steps, rejected = [x], [], 0
    cost, JTJ, JTf = _normal_equations(stack.at(x))
    costs = [cost]
    for _ in range(max_iterations):
        step = -np.linalg.solve(JTJ + lam * np.diag(np.diag(JTJ)), JTf)
        x_try = _wrap_angles(x + step)
        K_try = stack.at(x_try)
        f_try = K_try[:, 6]
        steps.append(_relative_step(step, x_try))
        if float(f_try @ f_try) < cost:
            x, lam = x_try, lam / LM_FACTOR
            cost, JTJ, JTf = _normal_equations(K_try)
        else:
            rejected, lam = rejected + 1, lam * LM_FACTOR
        xs.append(x)
        costs.append(cost)
        if steps[-1] <= tol or lam > LM_MAX_LAMBDA:
            break
    converged = steps[-1] <= tol
    stalled = lam > LM_MAX_LAMBDA and not converged
    return NewtonRun(tuple(xs), converged, tuple(steps), rejected, lam, stalled, tuple(costs))


def _relative_step(step: np.ndarray, x_next: np.ndarray) -> float:
    """``|x(k+1) - x(k)| / max(|x(k+1)|, STEP_FLOOR)``, x(k+1) with its angles wrapped."""
    return math.sqrt(step @ step) / max(math.sqrt(x_next @ x_next), STEP_FLOOR)


def _wrap_angles(x: np.ndarray) -> np.ndarray:
    """x with each Euler angle taken into [-pi, pi], in place; returns x.

    R(Phi) is 2 pi-periodic in each angle, and so are f and J: the iteration is unchanged.
    Without it, a step near theta = +-90 deg (where J^T J is nearly singular) can wind phi
    and psi up by hundreds of radians, and |x| in the relative step with them.
    """
    for i in (3, 4, 5):
        x[i] = math.remainder(x[i], 2.0 * math.pi)
    return x


def _check_normal_matrix(JTJ: np.ndarray) -> None:
    eigenvalues = np.linalg.eigvalsh(JTJ)
    if eigenvalues[-1] <= 0 or eigenvalues[0] <= CONDITION_LIMIT * eigenvalues[-1]:
        raise DegenerateGrid(
            "J^T J of the Newton step is singular: the points leave a pose direction "
            "undetermined, or the iterate reached theta = +-90 deg (ZYX gimbal lock)",
            value=np.array2string(eigenvalues, precision=3),
            expected="a non-singular J^T J (or method='lm')",
        )


def newton(
    models: Sequence[MeasurementModel],
    *,
    beta: float = 0.75,
    x0: Sequence[float] | np.ndarray | gtsam.Pose3 | None = None,
    max_iterations: int = 100,
    tol: float = 1e-6,
    method: str = "newton",
    lm_lambda: float = 1e-3,
) -> Estimate:
    """The paper's Newton estimate (§3.1, eq. 4-6) of ``T_planned_actual`` from point pairs.

    Args:
        models: the readings; those that are point pairs are used.
        beta: the step gain of eq. (6), > 0 (not used by LM).
        x0: initial ``[p (m), Phi (rad)]`` or a pose; identity when None.
        max_iterations: iterations (LM: trials) at most; ``converged`` is False if reached.
        tol: the relative-step tolerance (module docstring).
        method: ``"newton"`` (eq. 6) or ``"lm"`` (Levenberg-Marquardt).
        lm_lambda: LM's initial damping.

    The covariance, over ``[omega (rad), v (m)]`` (right perturbation), is the sandwich
    ``A^-1 B A^-1`` of the unweighted fit (unit weights).

    Raises:
        DegenerateGrid: fewer than 3 points, collinear points, or a singular ``J^T J``.
    """
    start = time.perf_counter()
    _check_options(beta, max_iterations, tol, method, lm_lambda)
    used, pairs = point_pairs(models)
    p_planned, p_actual, covariances = stack_pairs(pairs)
    weights = np.ones(len(p_actual))  # the paper's f is unweighted
    # The closed form's checks (>= 3 points, not collinear) raise DegenerateGrid; its pose
    # is not used.
    horn(p_planned, p_actual, weights, used)
    run = iterate(
        p_planned,
        p_actual,
        _initial_x(x0),
        beta=beta,
        max_iterations=max_iterations,
        tol=tol,
        method=method,
        lm_lambda=lm_lambda,
    )
    history = tuple(pose_from_rpy_zyx(x[:3], x[3:]) for x in run.xs)
    T = history[-1]
    return Estimate(
        estimator="newton",
        T_planned_actual=T,
        covariance=sandwich_covariance(T, p_actual, covariances, weights, used),
        converged=run.converged,
        iterations=run.iterations,
        history=history,
        residuals=residual_statistics(used, T),
        elapsed_s=time.perf_counter() - start,
        sensors=sensors_of(used),
        diagnostics=_diagnostics(run, method, beta),
    )


def _initial_x(x0) -> np.ndarray:
    if x0 is None:
        return np.zeros(6)
    if isinstance(x0, gtsam.Pose3):
        return np.concatenate([x0.translation(), rpy_zyx_from_rot(x0.rotation())])
    return np.asarray(x0, dtype=float).reshape(6)


def _diagnostics(run: NewtonRun, method: str, beta: float) -> dict:
    diagnostics = {
        "method": method,
        "x": run.x.tolist(),
        "relative_steps": list(run.relative_steps),
        "costs": list(run.costs),
    }
    if method == "lm":
        diagnostics.update(rejected=run.rejected, lm_lambda=run.lm_lambda, stalled=run.stalled)
    else:
        diagnostics["beta"] = beta
    return diagnostics


def _check_options(beta, max_iterations, tol, method, lm_lambda) -> None:
    problems = [
        ("method", method, f"one of {list(METHODS)}", method in METHODS),
        ("beta", beta, "beta > 0", beta > 0),
        ("max_iterations", max_iterations, ">= 1", max_iterations >= 1),
        ("tol", tol, "tol > 0", tol > 0),
        ("lm_lambda", lm_lambda, "lm_lambda > 0", lm_lambda > 0),
    ]
    for name, value, expected, ok in problems:
        if not ok:
            raise UsageError(f"bad Newton option {name}", path=name, value=value, expected=expected)
