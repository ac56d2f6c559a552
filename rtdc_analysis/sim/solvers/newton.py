"""Damped Newton with a residual history on a sparse system."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import scipy.sparse as sp

from rtdc_analysis.sim.solvers.api import factorize, solve_linear
from rtdc_analysis.sim.solvers.core import ConvergenceError, Factorization, backend
from rtdc_analysis.sim.solvers.krylov import SaddlePoint


@dataclass
class NewtonResult:
    """A converged Newton solve: ``x`` and the residual/step histories."""

    x: np.ndarray
    residual_history: list = field(default_factory=list)
    step_history: list = field(default_factory=list)
    iterations: int = 0
    linear_method: str = ""
    time_s: float = 0.0

    @property
    def converged(self) -> bool:  # a NewtonResult only exists for converged solves
        return True


def newton(
    residual: Callable[[np.ndarray], np.ndarray],
    jacobian: Callable[[np.ndarray], "sp.spmatrix"],
    x0,
    *,
    free_dofs=None,
    rtol: float = 1e-9,
    atol: float = 0.0,
    step_rtol: float = 1e-11,
    max_iter: int = 30,
    linear_method: str = "auto",
    saddle_point: Optional[SaddlePoint] = None,
    line_search: bool = True,
    max_halvings: int = 10,
    krylov_rtol: Optional[float] = None,
    name: str = "Newton",
    callback: Optional[Callable[[int, np.ndarray, float], None]] = None,
    symmetric_structure: bool = False,
    progress: bool = False,
) -> NewtonResult:
    """Damped Newton for R(x) = 0 on the free DOFs.

    ``residual(x)`` returns the full residual vector, ``jacobian(x)`` the
    full sparse Jacobian; both are restricted to ``free_dofs`` here. ``x0``
    must already hold the Dirichlet values on the DOFs not in ``free_dofs``
    (default: all free); the increments are zero there.

    Convergence: ‖R_free‖ ≤ max(atol, rtol·‖R_free(x0)‖), or the relative step
    ‖δx‖/‖x‖ ≤ step_rtol once the residual has dropped by 10⁶ (a solution to
    round-off; mind that ‖x‖ mixes units — scale unknowns to similar sizes).
    ``symmetric_structure`` is passed to :func:`factorize`;
    ``progress`` prints one line per iteration (residual, step, linear solve time).
    Backtracking halves the step until ‖R‖ decreases (at most
    ``max_halvings`` times). With a direct solver the factorisation object is
    kept across iterations, so PARDISO re-does only the numerical phase when
    the Jacobian's sparsity pattern is unchanged.

    Raises :class:`ConvergenceError` with the residual history after
    ``max_iter`` iterations, on a stalled line search, a failed linear solve,
    or a NaN residual — the unconverged field is never returned.
    """
    x = np.array(x0, dtype=float, copy=True)
    n = x.shape[0]
    I = np.arange(n) if free_dofs is None else np.asarray(free_dofs, dtype=np.int64)
    if len(I) == 0:
        raise ValueError(f"{name}: no free DOFs")
    requested_method = linear_method
    method = backend(linear_method, n_dofs=len(I)).name
    saddle_I = None
    if saddle_point is not None:
        saddle_I = saddle_point.restricted(I) if len(I) != n else saddle_point
    t0 = time.perf_counter()

    def rnorm(r):
        return float(np.linalg.norm(r[I]))

    R = np.asarray(residual(x), dtype=float)
    r0 = rnorm(R)
    res_hist = [r0]
    step_hist: list[float] = []
    if not math.isfinite(r0):
        raise ConvergenceError(f"{name}: initial residual is not finite", res_hist)
    target = max(atol, rtol * r0)
    if r0 <= atol or r0 == 0.0:
        return NewtonResult(x, res_hist, step_hist, 0, method, time.perf_counter() - t0)

    fac: Optional[Factorization] = None
    try:
        for it in range(1, max_iter + 1):
            t_it = time.perf_counter()
            JI = sp.csr_matrix(jacobian(x))[I][:, I]
            t_asm = time.perf_counter() - t_it
            lin_info: dict = {}
            if it == 1 and requested_method == "auto":
                method = backend("auto", JI).name
            try:
                if method == "amg-krylov":
                    # inexact Newton: a loose linear tolerance far from the solution, tight
                    # enough near it that the linear error stays below the Newton target
                    kr = krylov_rtol or min(1e-3, max(0.1 * target / max(rnorm(R), 1e-300), 1e-12))
                    dI = solve_linear(JI, -R[I], method, saddle_point=saddle_I, rtol=kr, info=lin_info)
                else:
                    fac = (factorize(JI, method, symmetric_structure=symmetric_structure)
                           if fac is None else fac.refactor(JI))
                    dI = fac.solve(-R[I])
            except (np.linalg.LinAlgError, ConvergenceError) as exc:
                raise ConvergenceError(
                    f"{name}: linear solve failed in iteration {it}: {exc}", res_hist, step_hist
                ) from exc
            dx = np.zeros(n)
            dx[I] = dI
            alpha = 1.0
            r_old = res_hist[-1]
            for _ in range(max_halvings + 1):
                x_try = x + alpha * dx
                R_try = np.asarray(residual(x_try), dtype=float)
                r_try = rnorm(R_try)
                if not line_search or (math.isfinite(r_try) and r_try < (1.0 - 1e-4 * alpha) * r_old):
                    break
                alpha *= 0.5
            else:
                rel_step = float(np.linalg.norm(dx)) / max(float(np.linalg.norm(x)), 1e-300)
                if rel_step <= 1e-8 and r_old <= 1e-6 * r0:
                    # converged to round-off: the residual cannot decrease any further
                    return NewtonResult(x, res_hist, step_hist, it - 1, method, time.perf_counter() - t0)
                res_hist.append(r_try)
                raise ConvergenceError(
                    f"{name}: line search could not reduce the residual in iteration {it}", res_hist, step_hist
                )
            x, R = x_try, R_try
            res_hist.append(r_try)
            xnorm = float(np.linalg.norm(x))
            step_hist.append(float(alpha * np.linalg.norm(dx)) / (xnorm if xnorm > 0 else 1.0))
            if callback is not None:
                callback(it, x, r_try)
            if progress:
                extra = f", {lin_info['iterations']} Krylov its" if "iterations" in lin_info else ""
                print(f"  {name}: iteration {it}: |R| = {r_try:.3e} (target {target:.1e}), step {alpha:g}, "
                      f"assembly {t_asm:.1f} s, total {time.perf_counter() - t_it:.1f} s{extra}", flush=True)
            if not math.isfinite(r_try):
                raise ConvergenceError(f"{name}: residual became NaN/inf in iteration {it}", res_hist, step_hist)
            if r_try <= target or (step_hist[-1] <= step_rtol and r_try < 1e-6 * r0):
                return NewtonResult(x, res_hist, step_hist, it, method, time.perf_counter() - t0)
        raise ConvergenceError(
            f"{name}: not converged after {max_iter} iterations (target residual {target:.3e})", res_hist, step_hist
        )
    finally:
        if fac is not None:
            fac.free()
