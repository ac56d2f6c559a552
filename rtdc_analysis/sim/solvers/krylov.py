"""Krylov methods: restarted GMRES and the pyamg-preconditioned ``amg-krylov`` backend."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from rtdc_analysis.sim.solvers.core import (
    Backend,
    Factorization,
    LinearSolveError,
    _as_csr,
    _check_rhs,
    _csr_bytes,
    register_backend,
)


@dataclass
class SaddlePoint:
    """Block structure of a Stokes-type system for ``method="amg-krylov"``.

    velocity_dofs, pressure_dofs : index arrays into the (condensed) matrix
    schur : approximation of the pressure Schur complement, e.g. the 1/η-
        weighted pressure mass matrix (``NavierStokesForms.assemble_schur``),
        square with ``len(pressure_dofs)`` rows; only its diagonal is used if
        ``lumped`` is True.
    symmetric : the system is symmetric (Stokes without inertia): MINRES
    near_nullspace : optional (n_velocity, k) array for AMG (e.g. one constant
        vector per velocity component)
    """

    velocity_dofs: np.ndarray
    pressure_dofs: np.ndarray
    schur: sp.spmatrix
    symmetric: bool = False
    near_nullspace: Optional[np.ndarray] = None
    lumped: bool = False

    def restricted(self, free_dofs: np.ndarray) -> "SaddlePoint":
        """The same blocks expressed in the numbering of ``A[free][:, free]``."""
        n = int(max(self.velocity_dofs.max(initial=-1), self.pressure_dofs.max(initial=-1), free_dofs.max())) + 1
        new_index = -np.ones(n, dtype=np.int64)
        new_index[free_dofs] = np.arange(len(free_dofs))
        keep_p = new_index[self.pressure_dofs] >= 0
        keep_u = new_index[self.velocity_dofs] >= 0
        schur = sp.csr_matrix(self.schur)[keep_p][:, keep_p]
        nns = None if self.near_nullspace is None else np.asarray(self.near_nullspace)[keep_u]
        return SaddlePoint(
            new_index[self.velocity_dofs[keep_u]],
            new_index[self.pressure_dofs[keep_p]],
            schur,
            self.symmetric,
            nns,
            self.lumped,
        )


# -------------------------------------------------------------------------------------
# Krylov backends
# -------------------------------------------------------------------------------------
def _gmres(A, b, precondition: Callable, *, rtol: float, restart: int, maxiter: int, x0=None):
    """Right-preconditioned restarted GMRES (classical Gram–Schmidt, twice): (x, history, iterations).

    ``history[i]``: the relative residual ‖b − Ax‖/‖b‖ after i iterations (the
    Arnoldi value; the true one at each restart). Right preconditioning makes
    it the residual of A itself, so the stopping test is on the true residual.
    """
    n = b.shape[0]
    nb = float(np.linalg.norm(b))
    x = np.zeros(n) if x0 is None else np.array(x0, dtype=float)
    if nb == 0.0:
        return np.zeros(n), [0.0], 0
    V = np.empty((restart + 1, n))
    history: list = []
    its = 0
    while True:
        r = b - A @ x
        beta = float(np.linalg.norm(r))
        if history:
            history[-1] = beta / nb
        else:
            history.append(beta / nb)
        if beta <= rtol * nb or its >= maxiter or not math.isfinite(beta):
            break
        V[0] = r / beta
        H = np.zeros((restart + 1, restart))
        g = np.zeros(restart + 1)
        g[0] = beta
        cs, sn = np.zeros(restart), np.zeros(restart)
        k = 0
        for j in range(min(restart, maxiter - its)):
            w = A @ precondition(V[j])
            h = V[: j + 1] @ w
            w -= V[: j + 1].T @ h
            h2 = V[: j + 1] @ w  # second pass: orthogonality to round-off
            w -= V[: j + 1].T @ h2
            H[: j + 1, j] = h + h2
            H[j + 1, j] = float(np.linalg.norm(w))
            for i in range(j):
                H[i, j], H[i + 1, j] = cs[i] * H[i, j] + sn[i] * H[i + 1, j], -sn[i] * H[i, j] + cs[i] * H[i + 1, j]
            d = math.hypot(H[j, j], H[j + 1, j])
            cs[j], sn[j] = (H[j, j] / d, H[j + 1, j] / d) if d > 0 else (1.0, 0.0)
            breakdown = H[j + 1, j] <= 1e-14 * d
            if not breakdown:
                V[j + 1] = w / H[j + 1, j]
            H[j, j], H[j + 1, j] = d, 0.0
            g[j], g[j + 1] = cs[j] * g[j], -sn[j] * g[j]
            its += 1
            k = j + 1
            history.append(abs(g[j + 1]) / nb)
            if abs(g[j + 1]) <= rtol * nb or breakdown:
                break
        y = np.linalg.solve(np.triu(H[:k, :k]), g[:k]) if k else np.zeros(0)
        x_new = x + precondition(V[:k].T @ y)
        if not np.all(np.isfinite(x_new)):
            history[-1] = float("nan")
            break
        x = x_new
        if k == 0 or (its >= maxiter and history[-1] > rtol):
            r = b - A @ x
            history[-1] = float(np.linalg.norm(r)) / nb
            break
    return x, history, its


def _hierarchy_bytes(ml) -> float:
    """Bytes of a pyamg hierarchy: every level's A, P, R and the dense coarsest solve."""
    total = 0
    for level in ml.levels:
        for name in ("A", "P", "R"):
            M = getattr(level, name, None)
            if M is not None and sp.issparse(M):
                total += M.data.nbytes + M.indices.nbytes + M.indptr.nbytes
    n_coarse = ml.levels[-1].A.shape[0]
    return float(total + 8 * n_coarse * n_coarse)


class _AmgKrylovFactorization(Factorization):
    """pyamg preconditioner and MINRES/GMRES (see :class:`AmgKrylov`)."""

    method = "amg-krylov"

    def __init__(self, A, saddle: Optional["SaddlePoint"], rtol: float, maxiter: int):
        self.shape = A.shape
        self.rtol, self.maxiter = rtol, maxiter
        self.iterations = 0
        self._saddle = saddle
        self._setup(A)

    def _setup(self, A):
        import pyamg

        t0 = time.perf_counter()
        A = sp.csr_matrix(A)
        n = A.shape[0]
        saddle = self._saddle
        self._dscale = None
        if saddle is None:
            ml = pyamg.smoothed_aggregation_solver(A, max_coarse=500)
            M = ml.aspreconditioner(cycle="V")
            self._symmetric = abs(A - A.T).max() <= 1e-12 * abs(A).max()
        else:
            iu = np.asarray(saddle.velocity_dofs)
            ip = np.asarray(saddle.pressure_dofs)
            if len(iu) + len(ip) != n:
                raise ValueError(
                    f"saddle_point blocks cover {len(iu) + len(ip)} DOFs, the matrix has {n} "
                    "(restrict them to the free DOFs with SaddlePoint.restricted)"
                )
            # symmetric diagonal scaling: in SI units the momentum and continuity rows
            # differ by many orders of magnitude, which stalls MINRES/GMRES in round-off
            S_raw = sp.csr_matrix(saddle.schur)
            dscale = np.ones(n)
            du = np.abs(A.diagonal()[iu])
            dscale[iu] = 1.0 / np.sqrt(np.where(du > 0, du, 1.0))
            dp = np.abs(S_raw.diagonal())
            dscale[ip] = 1.0 / np.sqrt(np.where(dp > 0, dp, 1.0))
            Dm = sp.diags(dscale)
            A = (Dm @ A @ Dm).tocsr()
            self._dscale = dscale
            S = (sp.diags(dscale[ip]) @ S_raw @ sp.diags(dscale[ip])).tocsr()
            Auu = A[iu][:, iu].tocsr()
            kw = {}
            if saddle.near_nullspace is not None:
                kw["B"] = np.asarray(saddle.near_nullspace, dtype=float)
            # the velocity block of a Newton-linearised Navier–Stokes system is non-symmetric;
            # its symmetric part is what AMG approximates well
            Auu_sym = 0.5 * (Auu + Auu.T) if not saddle.symmetric else Auu
            ml = pyamg.smoothed_aggregation_solver(Auu_sym.tocsr(), max_coarse=500, **kw)
            Mu = ml.aspreconditioner(cycle="V")
            if saddle.lumped:
                dinv = 1.0 / np.asarray(S.sum(axis=1)).ravel()

                def Sinv(r):
                    return dinv * r
            else:
                Sinv = spla.splu(sp.csc_matrix(S)).solve
            symmetric = self._symmetric = saddle.symmetric
            Bpu = A[ip][:, iu].tocsr()

            def apply(r):
                out = np.empty_like(r)
                zu = Mu @ r[iu]
                out[iu] = zu
                if symmetric:
                    # block-diagonal (SPD) preconditioner for MINRES
                    out[ip] = Sinv(r[ip])
                else:
                    # block lower-triangular: better for GMRES on the Oseen/Newton system
                    out[ip] = -Sinv(r[ip] - Bpu @ zu)
                return out

            M = spla.LinearOperator((n, n), matvec=apply, dtype=float)
        self._A, self._M = A, M
        self.memory_bytes = _hierarchy_bytes(ml) + (_csr_bytes(A) if self._dscale is not None else 0)
        self.factor_time_s = time.perf_counter() - t0

    def refactor(self, A):
        """A new AMG hierarchy for the new matrix (its set-up is cheap next to a factorisation)."""
        self._setup(self._check_same_size(A))
        return self

    def solve(self, b, x0=None):
        b = _check_rhs(b, self.shape[0])
        A, M, dscale = self._A, self._M, self._dscale
        if dscale is not None:
            b = dscale * b
            if x0 is not None:
                x0 = np.asarray(x0, dtype=float) / dscale
        n = A.shape[0]
        bnorm = float(np.linalg.norm(b))
        if bnorm == 0.0:
            self.iterations = 0
            return np.zeros(n)
        history: list = []
        symmetric, rtol, maxiter = self._symmetric, self.rtol, self.maxiter

        def cb(xk_or_res):
            if np.ndim(xk_or_res) == 0:
                history.append(float(xk_or_res))
            else:
                history.append(float("nan"))  # MINRES gives iterates, not residuals; counted only

        # scipy's MINRES stops on its preconditioned-residual estimate and GMRES on the
        # preconditioned residual; restart from the iterate until the true residual is met
        x = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float)
        res = float(np.linalg.norm(b - A @ x)) / bnorm
        true_history = [res]
        inner_rtol = rtol
        flag = 0
        while len(history) < maxiter and res > rtol:
            budget = maxiter - len(history)
            if symmetric:
                x, flag = spla.minres(A, b, M=M, rtol=inner_rtol, maxiter=budget, x0=x, callback=cb)
            else:
                x, flag = spla.gmres(
                    A, b, M=M, rtol=inner_rtol, restart=min(200, budget), maxiter=max(1, budget // 200), x0=x,
                    callback=cb, callback_type="pr_norm",
                )
            new_res = float(np.linalg.norm(b - A @ x)) / bnorm
            true_history.append(new_res)
            if not np.isfinite(new_res) or (flag != 0 and new_res >= res):
                res = new_res
                break
            res = new_res
            inner_rtol = max(inner_rtol * 0.1, 1e-15)
        self.iterations = len(history)
        if not np.isfinite(res) or res > rtol:
            raise LinearSolveError(
                f"amg-krylov ({'MINRES' if symmetric else 'GMRES'}) did not reach rtol={rtol:g} in "
                f"{len(history)} iterations (flag {flag}, true relative residual {res:.3e}; the history "
                "lists the true residual after each restart)",
                true_history,
            )
        return x if dscale is None else dscale * x

    def free(self):
        self._A = self._M = None


@register_backend
class AmgKrylov(Backend):
    """pyamg-preconditioned Krylov (``rtol``: relative residual, of the diagonally scaled system
    for saddle points). Without ``saddle_point``, AMG preconditions the whole matrix (scalar
    elliptic problems, e.g. the duct cross-section); with it, the velocity block, and the Schur
    complement is ``saddle_point.schur`` (MINRES for symmetric systems, GMRES otherwise)."""

    name = "amg-krylov"
    requires = ("pyamg",)

    def __init__(self, saddle_point: Optional["SaddlePoint"] = None, rtol: float = 1e-10, maxiter: int = 2000):
        self.saddle_point, self.rtol, self.maxiter = saddle_point, rtol, maxiter

    def factorize(self, A, *, fields=None):
        return _AmgKrylovFactorization(_as_csr(A), self.saddle_point, self.rtol, self.maxiter)

