"""Linear-solver layer and Newton driver for the simulator.

API
---
:func:`solve_linear` ``(A, b, method="auto", *, saddle_point=None, ...) -> x``
    ``"auto"``: pypardiso (MKL PARDISO) when importable, else SuperLU; systems
    under ``AUTO_PARDISO_MIN_DOFS`` (20 000) unknowns and ``AUTO_PARDISO_MIN_NNZ``
    (200 000) entries use SuperLU, which is faster there.
    ``"superlu"``: scipy's SuperLU (always available).
    ``"pardiso"``: pypardiso; an ImportError names the ``fast`` extra if missing.
    ``"amg-krylov"``: pyamg-preconditioned Krylov. For a Stokes/Navier–Stokes
    saddle point pass ``saddle_point=SaddlePoint(velocity_dofs, pressure_dofs,
    schur)``: block preconditioner with smoothed-aggregation AMG on the
    velocity block and the 1/η-weighted pressure mass matrix for the Schur
    complement, MINRES for symmetric systems (Stokes), GMRES otherwise. Without
    ``saddle_point`` AMG preconditions the whole matrix (scalar elliptic
    problems, e.g. the duct cross-section).
:func:`factorize` ``(A, method="auto") -> Factorization``
    reusable factorisation: ``fac.solve(b)`` many times (modified Newton,
    time steps with a frozen matrix, several right-hand sides).
:func:`newton` ``(residual, jacobian, x0, *, free_dofs, ...) -> NewtonResult``
    damped Newton with a residual history; raises :class:`ConvergenceError`
    (carrying the history, never the unconverged field) when it fails.
:class:`ConvergenceError`
    a non-converged Newton or Krylov solve, with ``residual_history``.
:func:`available_methods` the methods importable here.

Why three solvers: SuperLU is dependable but slow and memory-hungry on 3D
Taylor–Hood systems; PARDISO (multithreaded, supernodal) was 5–16× faster on
our systems (reference.md) and reuses a factorisation of an identical matrix;
direct solvers run out of memory beyond ~0.5 M 3D DOFs on 24 GB, where AMG
Krylov keeps memory linear in the DOFs.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = [
    "METHODS",
    "ConvergenceError",
    "SaddlePoint",
    "Factorization",
    "NewtonResult",
    "available_methods",
    "solve_linear",
    "factorize",
    "newton",
]

METHODS = ("auto", "superlu", "pardiso", "amg-krylov")


class ConvergenceError(RuntimeError):
    """A non-linear or iterative solve that did not converge.

    Attributes
    ----------
    residual_history : list of residual norms, one per iteration (first = initial)
    step_history : list of relative step norms ‖δx‖/‖x‖ (Newton only)
    """

    def __init__(self, message: str, residual_history: Sequence[float] = (), step_history: Sequence[float] = ()):
        self.residual_history = [float(r) for r in residual_history]
        self.step_history = [float(s) for s in step_history]
        hist = ", ".join(f"{r:.3e}" for r in self.residual_history)
        super().__init__(f"{message}; residual history: [{hist}]")


#: "auto" uses SuperLU below this many unknowns *and* matrix entries: PARDISO's set-up
#: costs more than it saves on small 2D systems, while 3D systems fill in quickly
AUTO_PARDISO_MIN_DOFS = 20_000
AUTO_PARDISO_MIN_NNZ = 200_000


def _point_pypardiso_at_mkl():
    """Tell pypardiso where MKL is before it searches for it.

    Without ``PYPARDISO_MKL_RT``, every ``PyPardisoSolver()`` globs the whole
    environment for ``mkl_rt`` (0.6 s here, at import and per instance). The
    MKL wheel puts the library in ``<prefix>/lib``; a non-recursive look there
    is instant. An existing setting is left alone.
    """
    import glob
    import os
    import sys

    if os.environ.get("PYPARDISO_MKL_RT"):
        return
    hits = sorted(glob.glob(os.path.join(sys.prefix, "lib", "libmkl_rt.so*")), key=len)
    hits += sorted(glob.glob(os.path.join(sys.prefix, "Library", "bin", "mkl_rt*.dll")), key=len)
    if hits:
        os.environ["PYPARDISO_MKL_RT"] = hits[0]


_AVAILABLE: dict = {}


def _have(module: str) -> bool:
    if module not in _AVAILABLE:
        if module == "pypardiso":
            _point_pypardiso_at_mkl()
        try:
            __import__(module)
            _AVAILABLE[module] = True
        except Exception:  # pragma: no cover - depends on the environment
            _AVAILABLE[module] = False
    return _AVAILABLE[module]


def available_methods() -> list[str]:
    """Linear-solver methods usable in this environment."""
    out = ["superlu"]
    if _have("pypardiso"):
        out.append("pardiso")
    if _have("pyamg"):
        out.append("amg-krylov")
    return out


def _resolve(method: str, n_dofs: Optional[int] = None, nnz: Optional[int] = None) -> str:
    if method not in METHODS:
        raise ValueError(f"unknown linear-solver method {method!r}; choose one of {METHODS}")
    if method == "auto":
        small = n_dofs is not None and n_dofs < AUTO_PARDISO_MIN_DOFS
        sparse = nnz is None or nnz < AUTO_PARDISO_MIN_NNZ
        if small and sparse:
            return "superlu"
        return "pardiso" if _have("pypardiso") else "superlu"
    if method == "pardiso" and not _have("pypardiso"):
        raise ImportError("method='pardiso' needs pypardiso: pip install 'rtdc-analysis[fast]'")
    if method == "amg-krylov" and not _have("pyamg"):
        raise ImportError("method='amg-krylov' needs pyamg: pip install 'rtdc-analysis[fast]'")
    return method


def _check_system(A, b):
    if not sp.issparse(A):
        A = sp.csr_matrix(np.asarray(A))
    if A.shape[0] != A.shape[1]:
        raise ValueError(f"matrix must be square, got shape {A.shape}")
    b = np.asarray(b, dtype=float)
    if b.shape[0] != A.shape[0]:
        raise ValueError(f"right-hand side has {b.shape[0]} rows, matrix has {A.shape[0]}")
    if not np.all(np.isfinite(b)):
        raise ValueError("right-hand side contains NaN or inf")
    return A, b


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


#: matrices with more stored entries are remembered by pypardiso as a hash, not a copy
_PARDISO_COPY_LIMIT_NNZ = 10_000_000


class Factorization:
    """A factorised matrix; ``solve(b)`` reuses it. Create with :func:`factorize`."""

    def __init__(self, A, method: str = "auto", *, symmetric_structure: bool = False):
        A, _ = _check_system(A, np.zeros(A.shape[0]))
        self.method = _resolve(method, A.shape[0], A.nnz)
        if self.method == "amg-krylov":
            raise ValueError("amg-krylov builds a preconditioner, not a factorisation; use solve_linear")
        self.shape = A.shape
        self.symmetric_structure = bool(symmetric_structure)
        t0 = time.perf_counter()
        self._matrix = sp.csr_matrix(A)
        self.refinement_steps = 0
        if self.method == "superlu":
            self._lu = self._splu(A)
            self._A = None
        else:
            from pypardiso import PyPardisoSolver

            # pypardiso keeps a copy of A to recognise it in solve(); for big systems a hash of it
            # does (a copy of a 3D Jacobian is ~1 GB)
            self._solver = PyPardisoSolver(size_limit_storage=_PARDISO_COPY_LIMIT_NNZ)
            # no iterative refinement inside PARDISO (two extra solves each time): solve() refines
            # itself, only when the residual asks for it
            self._solver.set_iparm(8, 0)
            self._A = sp.csr_matrix(A)
            self._A.sort_indices()
            self._solver.factorize(self._A)
        self.factor_time_s = time.perf_counter() - t0
        self.symbolic_reuses = 0

    def _splu(self, A):
        A = sp.csc_matrix(A)
        try:
            if self.symmetric_structure:
                # symmetric ordering and diagonal pivots: several times less fill on
                # SPD-like systems with large coefficient contrasts (power-law η)
                try:
                    return spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                     options=dict(SymmetricMode=True))
                except RuntimeError:
                    pass  # a zero pivot: fall back to partial pivoting
            return spla.splu(A)
        except RuntimeError as exc:
            raise np.linalg.LinAlgError(f"SuperLU: {exc} (is the matrix singular, e.g. a floating pressure?)")

    def refactor(self, A) -> "Factorization":
        """Factorise a new matrix of the same size, reusing what can be reused.

        PARDISO: when the sparsity pattern is unchanged (a Newton Jacobian on a
        fixed mesh), only the numerical factorisation is redone (phase 22),
        skipping the reordering/symbolic analysis. SuperLU: a fresh factorisation.
        """
        A, _ = _check_system(A, np.zeros(A.shape[0]))
        if A.shape != self.shape:
            raise ValueError(f"refactor: new matrix {A.shape} differs from the factorised {self.shape}")
        t0 = time.perf_counter()
        self._matrix = sp.csr_matrix(A)
        if self.method == "superlu":
            self._lu = self._splu(A)
        else:
            A = sp.csr_matrix(A)
            A.sort_indices()
            same_pattern = (
                self._A is not None
                and np.array_equal(A.indptr, self._A.indptr)
                and np.array_equal(A.indices, self._A.indices)
            )
            if same_pattern:
                self._solver._check_A(A)
                self._solver.set_phase(22)
                self._solver._call_pardiso(A, np.zeros((A.shape[0], 1)))
                self._solver.factorized_A = A.copy() if A.nnz <= self._solver.size_limit_storage else self._solver._hash_csr_matrix(A)
                self.symbolic_reuses += 1
            else:
                self._solver.free_memory(everything=True)
                self._solver.factorize(A)
            self._A = A
        self.factor_time_s = time.perf_counter() - t0
        return self

    def _raw_solve(self, b):
        if self.method == "superlu":
            return self._lu.solve(b)
        return self._solver.solve(self._A, b)

    def solve(self, b):
        """Solve with the factorisation; up to 3 steps of iterative refinement when the
        relative residual exceeds 10⁻¹¹ (PARDISO perturbs tiny pivots of bordered or
        saddle-point systems, which can cost digits)."""
        b = np.asarray(b, dtype=float)
        if b.shape[0] != self.shape[0]:
            raise ValueError(f"right-hand side has {b.shape[0]} rows, factorised matrix has {self.shape[0]}")
        x = self._raw_solve(b)
        if not np.all(np.isfinite(x)):
            raise np.linalg.LinAlgError(f"{self.method}: solution contains NaN/inf (singular matrix?)")
        self.refinement_steps = 0
        A = self._matrix
        nb = float(np.linalg.norm(b))
        if A is not None and nb > 0:
            r = b - A @ x
            rn = float(np.linalg.norm(r))
            for _ in range(3):
                if rn <= 1e-11 * nb:
                    break
                x_new = x + self._raw_solve(r)
                r_new = b - A @ x_new
                rn_new = float(np.linalg.norm(r_new))
                if not rn_new < rn:
                    break
                x, r, rn = x_new, r_new, rn_new
                self.refinement_steps += 1
        return x

    def free(self):
        """Release the factorisation memory (PARDISO keeps it outside Python)."""
        if self.method == "pardiso" and getattr(self, "_solver", None) is not None:
            self._solver.free_memory(everything=True)
            self._solver = None
        self._lu = None
        self._matrix = None

    def __del__(self):  # pragma: no cover - cleanup
        try:
            self.free()
        except Exception:
            pass


def factorize(A, method: str = "auto", *, symmetric_structure: bool = False, fields=None) -> Factorization:
    """Factorise ``A`` once for repeated solves (``method``: auto, superlu, pardiso).

    ``symmetric_structure=True`` tells SuperLU the matrix is SPD-like (a scalar
    diffusion problem): symmetric ordering, diagonal pivoting first.
    """
    return Factorization(A, method, symmetric_structure=symmetric_structure)


def solve_linear(
    A,
    b,
    method: str = "auto",
    *,
    saddle_point: Optional[SaddlePoint] = None,
    rtol: float = 1e-10,
    maxiter: int = 2000,
    x0=None,
    info: Optional[dict] = None,
):
    """Solve ``A x = b``; see the module docstring for the methods.

    ``rtol`` and ``maxiter`` apply to ``amg-krylov`` (relative residual
    ‖b − Ax‖/‖b‖, of the diagonally scaled system for saddle points); a Krylov solve that misses ``rtol`` raises
    :class:`ConvergenceError` with its residual history. ``info``, if given,
    is filled with ``method``, ``time_s`` and (Krylov) ``iterations``.
    """
    A, b = _check_system(A, b)
    method = _resolve(method, A.shape[0], A.nnz)
    t0 = time.perf_counter()
    if method == "amg-krylov":
        x, it = _amg_krylov(A, b, saddle_point, rtol=rtol, maxiter=maxiter, x0=x0)
        if info is not None:
            info["iterations"] = it
    else:
        fac = Factorization(A, method)
        try:
            x = fac.solve(b)
        finally:
            fac.free()
    if info is not None:
        info["method"] = method
        info["time_s"] = time.perf_counter() - t0
    return x


def _amg_krylov(A, b, saddle: Optional[SaddlePoint], *, rtol, maxiter, x0):
    import pyamg

    A = sp.csr_matrix(A)
    n = A.shape[0]
    bnorm = float(np.linalg.norm(b))
    if bnorm == 0.0:
        return np.zeros(n), 0
    history: list[float] = []

    dscale = None
    if saddle is None:
        ml = pyamg.smoothed_aggregation_solver(A, max_coarse=500)
        M = ml.aspreconditioner(cycle="V")
        symmetric = abs(A - A.T).max() <= 1e-12 * abs(A).max()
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
        b = dscale * b
        bnorm = float(np.linalg.norm(b))
        if x0 is not None:
            x0 = np.asarray(x0, dtype=float) / dscale
        saddle = SaddlePoint(
            iu, ip, (sp.diags(dscale[ip]) @ S_raw @ sp.diags(dscale[ip])).tocsr(),
            saddle.symmetric, saddle.near_nullspace, saddle.lumped,
        )
        Auu = A[iu][:, iu].tocsr()
        kw = {}
        if saddle.near_nullspace is not None:
            kw["B"] = np.asarray(saddle.near_nullspace, dtype=float)
        # the velocity block of a Newton-linearised Navier–Stokes system is non-symmetric;
        # its symmetric part is what AMG approximates well
        Auu_sym = 0.5 * (Auu + Auu.T) if not saddle.symmetric else Auu
        ml = pyamg.smoothed_aggregation_solver(Auu_sym.tocsr(), max_coarse=500, **kw)
        Mu = ml.aspreconditioner(cycle="V")
        S = sp.csr_matrix(saddle.schur)
        if saddle.lumped:
            dinv = 1.0 / np.asarray(S.sum(axis=1)).ravel()

            def Sinv(r):
                return dinv * r
        else:
            Sfac = spla.splu(sp.csc_matrix(S))
            Sinv = Sfac.solve
        symmetric = saddle.symmetric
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
    if not np.isfinite(res) or res > rtol:
        raise ConvergenceError(
            f"amg-krylov ({'MINRES' if symmetric else 'GMRES'}) did not reach rtol={rtol:g} in "
            f"{len(history)} iterations (flag {flag}, true relative residual {res:.3e}; the history "
            "lists the true residual after each restart)",
            true_history,
        )
    if dscale is not None:
        x = dscale * x
    return x, len(history)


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
    round-off; mind that ‖x‖ mixes units — scale unknowns to similar sizes). ``symmetric_structure`` is passed to :func:`factorize`;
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
    method = _resolve(linear_method, len(I))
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
                method = _resolve("auto", len(I), JI.nnz)
            try:
                if method == "amg-krylov":
                    # inexact Newton: a loose linear tolerance far from the solution, tight
                    # enough near it that the linear error stays below the Newton target
                    kr = krylov_rtol or min(1e-3, max(0.1 * target / max(rnorm(R), 1e-300), 1e-12))
                    dI = solve_linear(JI, -R[I], method, saddle_point=saddle_I, rtol=kr, info=lin_info)
                else:
                    fac = (Factorization(JI, method, symmetric_structure=symmetric_structure)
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


def resolve_method(method: str, n_dofs: Optional[int] = None, nnz: Optional[int] = None) -> str:
    """The backend ``method`` names here ("auto" resolved for a system of that size)."""
    return _resolve(method, n_dofs, nnz)


def memory_estimate_bytes(A, method: str = "auto") -> Optional[float]:
    """The backend's estimate of the memory a factorisation of ``A`` needs [bytes], or None.

    PARDISO: its own analysis phase (reordering and symbolic factorisation,
    a fraction of the factorisation's cost) reports the peak memory.
    """
    if resolve_method(method, A.shape[0], A.nnz) != "pardiso":
        return None
    from pypardiso import PyPardisoSolver

    solver = PyPardisoSolver()
    A = sp.csr_matrix(A)
    A.sort_indices()
    try:
        solver._check_A(A)
        solver.set_phase(11)
        solver._call_pardiso(A, np.zeros((A.shape[0], 1)))
        iparm = np.asarray(solver.iparm)
        # iparm(15): peak of the analysis; iparm(16) + iparm(17): permanent + factorisation [KB]
        kb = max(float(iparm[14]), float(iparm[15]) + float(iparm[16]))
        return kb * 1024.0 if kb > 0 else None
    except Exception:  # pragma: no cover - an analysis failure is reported by the factorisation
        return None
    finally:
        solver.free_memory(everything=True)
