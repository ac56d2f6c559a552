"""Linear solvers behind one interface, and the Newton driver of the simulator.

Backends
--------
A backend turns a sparse matrix into a :class:`Factorization` — a factorised
matrix, or a preconditioner with a Krylov method — that solves many
right-hand sides (``solve``), is rebuilt for a new matrix of the same size
reusing what it can (``refactor``) and releases its memory (``free``):

``superlu``       scipy's SuperLU (always available).
``pardiso``       MKL PARDISO through pypardiso (the ``fast`` extra); ``refactor``
                  redoes only the numerical factorisation when the sparsity
                  pattern is unchanged; ``memory_estimate_bytes`` is PARDISO's own
                  analysis phase.
``amg-krylov``    pyamg-preconditioned Krylov: smoothed-aggregation AMG on the whole
                  matrix (scalar elliptic problems), or for a Stokes saddle point
                  (:class:`SaddlePoint`) AMG on the velocity and a pressure-mass
                  Schur complement, MINRES (Stokes) or GMRES.
``block-krylov``  GMRES with a block preconditioner for the coupled fluid–cell–mesh
                  Newton system, built from the matrix and its ``fields`` only
                  (:class:`BlockKrylov`).
``auto``          SuperLU below ``AUTO_PARDISO_MIN_DOFS`` unknowns and
                  ``AUTO_PARDISO_MIN_NNZ`` entries (PARDISO's set-up costs more than
                  it saves on small 2D systems), PARDISO above, SuperLU when
                  PARDISO is not installed.

:func:`backend` ``(name, A=None)`` returns a backend (``"auto"`` resolved for
``A``), :func:`available_backends` the names usable here,
:func:`register_backend` adds one. A PETSc backend is one class::

    @register_backend
    class Petsc(Backend):
        name, requires = "petsc", ("petsc4py",)

        def factorize(self, A, *, fields=None):
            return PetscKSP(A, fields)

    class PetscKSP(Factorization):
        method = "petsc"

        def __init__(self, A, fields):
            from petsc4py import PETSc
            self._ksp = PETSc.KSP().create()
            self._ksp.setFromOptions()          # -ksp_type fgmres -pc_type fieldsplit ...
            self.refactor(A)

        def refactor(self, A):
            A = sp.csr_matrix(A)
            self._A = PETSc.Mat().createAIJ(A.shape, csr=(A.indptr, A.indices, A.data))
            self._ksp.setOperators(self._A)     # fields -> PCFieldSplitSetIS
            return self

        def solve(self, b):
            x, rhs = self._A.createVecs()
            rhs.array[:] = b
            self._ksp.solve(rhs, x)
            return x.array.copy()

        def free(self):
            self._ksp.destroy()

``fields``: an optional dict ``{name: index array}`` naming the unknowns of a
coupled system; a vector field may give one index array per component (a
tuple), which AMG uses for its near-nullspace. Direct backends ignore it. The
names of the monolithic fluid–cell system (:mod:`.fsi`): ``fluid_velocity``,
``fluid_pressure``, ``cell_displacement``, ``cell_pressure``,
``mesh_displacement``, ``constraints`` (the scalar unknowns: the cell velocity
U and the translation multiplier).

Module API
----------
:func:`factorize` ``(A, method="auto", *, symmetric_structure=False, fields=None)``,
:func:`solve_linear` ``(A, b, method="auto", *, saddle_point=None, rtol, maxiter,
x0, info, fields)``, :func:`newton` (damped Newton with a residual history),
:class:`ConvergenceError` (a Newton or Krylov solve that did not converge, with
``residual_history``), :func:`available_methods` (= :func:`available_backends`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = [
    "Backend",
    "Factorization",
    "ConvergenceError",
    "LinearSolveError",
    "SaddlePoint",
    "BlockKrylov",
    "NewtonResult",
    "register_backend",
    "backend",
    "available_backends",
    "available_methods",
    "solve_linear",
    "factorize",
    "newton",
]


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


class LinearSolveError(ConvergenceError, np.linalg.LinAlgError):
    """A Krylov solve of a prepared :class:`Factorization` that missed its tolerance.

    Also a ``LinAlgError``, so a Newton loop treats it like a failed factorisation.
    """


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


def _as_csr(A) -> sp.csr_matrix:
    A = sp.csr_matrix(A) if sp.issparse(A) else sp.csr_matrix(np.asarray(A, dtype=float))
    if A.shape[0] != A.shape[1]:
        raise ValueError(f"matrix must be square, got shape {A.shape}")
    return A


def _check_rhs(b, n: int) -> np.ndarray:
    b = np.asarray(b, dtype=float)
    if b.shape[0] != n:
        raise ValueError(f"right-hand side has {b.shape[0]} rows, matrix has {n}")
    if not np.all(np.isfinite(b)):
        raise ValueError("right-hand side contains NaN or inf")
    return b


def _csr_bytes(M) -> int:
    return int(M.data.nbytes + M.indices.nbytes + M.indptr.nbytes)


# -------------------------------------------------------------------------------------
# the protocol and the registry
# -------------------------------------------------------------------------------------
class Factorization:
    """A matrix prepared for repeated solves: a factorisation, or a preconditioner and a Krylov method.

    Made by :meth:`Backend.factorize` (or :func:`factorize`). ``method`` is the
    backend's name, ``shape`` the matrix's, ``memory_bytes`` the best known size
    of what it holds (after factorising; ``None`` if unknown), ``factor_time_s``
    the time of the last factorisation or set-up.
    """

    method: str = ""
    shape: tuple = (0, 0)
    memory_bytes: Optional[float] = None
    factor_time_s: float = 0.0

    def solve(self, b) -> np.ndarray:
        """x with A x = b for the matrix it was built for."""
        raise NotImplementedError

    def refactor(self, A) -> "Factorization":
        """Rebuild for a new matrix of the same size, reusing what can be reused; returns self."""
        raise NotImplementedError

    def free(self) -> None:
        """Release the memory (a freed factorisation cannot solve)."""

    def _check_same_size(self, A) -> sp.csr_matrix:
        A = _as_csr(A)
        if A.shape != self.shape:
            raise ValueError(f"refactor: new matrix {A.shape} differs from the factorised {self.shape}")
        return A

    def __del__(self):  # pragma: no cover - cleanup
        try:
            self.free()
        except Exception:
            pass


class Backend:
    """A linear-solver backend: ``name``, ``requires`` (modules it imports), :meth:`factorize`,
    :meth:`memory_estimate_bytes`. Register new ones with :func:`register_backend`."""

    name: str = ""
    requires: tuple = ()

    @classmethod
    def available(cls) -> bool:
        """Whether the modules it needs import here."""
        return all(_have(m) for m in cls.requires)

    def factorize(self, A, *, fields: Optional[dict] = None) -> Factorization:
        raise NotImplementedError

    def memory_estimate_bytes(self, A, *, fields: Optional[dict] = None) -> Optional[float]:
        """Bytes that :meth:`factorize` of ``A`` will hold, estimated cheaply; ``None`` if unknown."""
        return None


_BACKENDS: dict = {}


def register_backend(cls):
    """Add a :class:`Backend` subclass to the registry under ``cls.name`` (usable as a decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, Backend)):
        raise TypeError(f"register_backend takes a Backend subclass, got {cls!r}")
    if not cls.name or cls.name == "auto":
        raise ValueError(f"a backend needs a name other than 'auto', got {cls.name!r}")
    _BACKENDS[cls.name] = cls
    return cls


def available_backends() -> list:
    """Names of the registered backends whose modules import here."""
    return [name for name, cls in _BACKENDS.items() if cls.available()]


def available_methods() -> list:
    """Linear-solver methods usable in this environment (= :func:`available_backends`)."""
    return available_backends()


def _auto_name(n_dofs: Optional[int], nnz: Optional[int]) -> str:
    small = n_dofs is not None and n_dofs < AUTO_PARDISO_MIN_DOFS
    sparse = nnz is None or nnz < AUTO_PARDISO_MIN_NNZ
    if small and sparse:
        return "superlu"
    return "pardiso" if _BACKENDS["pardiso"].available() else "superlu"


def backend(name, A=None, *, n_dofs: Optional[int] = None) -> Backend:
    """The backend called ``name`` with its default options (a :class:`Backend` instance passes through).

    ``"auto"`` is resolved for the matrix ``A`` (or ``n_dofs`` unknowns). An
    unknown name raises ValueError, a backend whose modules are missing ImportError.
    """
    if isinstance(name, Backend):
        return name
    if name == "auto":
        if A is not None:
            n_dofs, nnz = A.shape[0], (A.nnz if sp.issparse(A) else None)
        else:
            nnz = None
        name = _auto_name(n_dofs, nnz)
    cls = _BACKENDS.get(name)
    if cls is None:
        raise ValueError(f"unknown linear-solver method {name!r}; choose one of {('auto', *_BACKENDS)}")
    if not cls.available():
        raise ImportError(f"method={name!r} needs {', '.join(cls.requires)}: pip install 'rtdc-analysis[fast]'")
    return cls()


# -------------------------------------------------------------------------------------
# direct backends
# -------------------------------------------------------------------------------------
class _DirectFactorization(Factorization):
    """A direct factorisation; :meth:`solve` refines iteratively when the residual is not at round-off."""

    def _raw_solve(self, b):
        raise NotImplementedError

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
        A = self._A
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


class _SuperLUFactorization(_DirectFactorization):
    method = "superlu"

    def __init__(self, A, symmetric_structure: bool):
        self.symmetric_structure = bool(symmetric_structure)
        self.shape = A.shape
        self.symbolic_reuses = 0
        self.refinement_steps = 0
        self.refactor(A)

    def refactor(self, A):
        """A fresh factorisation (SuperLU has no separate symbolic phase)."""
        A = _as_csr(A) if not hasattr(self, "_A") else self._check_same_size(A)
        t0 = time.perf_counter()
        self._A = A
        self._lu = self._splu(A)
        # L and U entries (value + row index) and the two permutations
        self.memory_bytes = float(12 * self._lu.nnz + 16 * A.shape[0])
        self.factor_time_s = time.perf_counter() - t0
        return self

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

    def _raw_solve(self, b):
        return self._lu.solve(b)

    def free(self):
        self._lu = None
        self._A = None


@register_backend
class SuperLU(Backend):
    """scipy's SuperLU; ``symmetric_structure=True``: symmetric ordering and diagonal pivots
    first (SPD-like systems, e.g. a scalar diffusion problem)."""

    name = "superlu"

    def __init__(self, symmetric_structure: bool = False):
        self.symmetric_structure = symmetric_structure

    def factorize(self, A, *, fields=None):
        return _SuperLUFactorization(_as_csr(A), self.symmetric_structure)


#: matrices with more stored entries are remembered by pypardiso as a hash, not a copy
_PARDISO_COPY_LIMIT_NNZ = 10_000_000


def _pardiso_bytes(iparm) -> Optional[float]:
    """PARDISO's memory report [bytes]: iparm(15) the analysis peak, iparm(16) + iparm(17) the
    permanent and factorisation memory [KB]."""
    iparm = np.asarray(iparm)
    kb = max(float(iparm[14]), float(iparm[15]) + float(iparm[16]))
    return kb * 1024.0 if kb > 0 else None


def _sorted_csr(A) -> sp.csr_matrix:
    A = sp.csr_matrix(A, copy=True) if not A.has_sorted_indices else A
    A.sort_indices()
    return A


class _PardisoFactorization(_DirectFactorization):
    method = "pardiso"

    def __init__(self, A):
        from pypardiso import PyPardisoSolver

        t0 = time.perf_counter()
        self.shape = A.shape
        self.symbolic_reuses = 0
        self.refinement_steps = 0
        # pypardiso keeps a copy of A to recognise it in solve(); for big systems a hash of it
        # does (a copy of a 3D Jacobian is ~1 GB)
        self._solver = PyPardisoSolver(size_limit_storage=_PARDISO_COPY_LIMIT_NNZ)
        self._A = _sorted_csr(A)
        self._solver.factorize(self._A)
        self.memory_bytes = _pardiso_bytes(self._solver.iparm)
        self.factor_time_s = time.perf_counter() - t0

    def refactor(self, A):
        """When the sparsity pattern is unchanged (a Newton Jacobian on a fixed mesh), only the
        numerical factorisation is redone (phase 22), skipping reordering and symbolic analysis."""
        A = _sorted_csr(self._check_same_size(A))
        t0 = time.perf_counter()
        solver = self._solver
        same_pattern = (np.array_equal(A.indptr, self._A.indptr) and np.array_equal(A.indices, self._A.indices))
        if same_pattern:
            solver._check_A(A)
            solver.set_phase(22)
            solver._call_pardiso(A, np.zeros((A.shape[0], 1)))
            solver.factorized_A = A.copy() if A.nnz <= solver.size_limit_storage else solver._hash_csr_matrix(A)
            self.symbolic_reuses += 1
        else:
            solver.free_memory(everything=True)
            solver.factorize(A)
        self._A = A
        self.memory_bytes = _pardiso_bytes(solver.iparm)
        self.factor_time_s = time.perf_counter() - t0
        return self

    def _raw_solve(self, b):
        return self._solver.solve(self._A, b)

    def free(self):
        """PARDISO keeps its factors outside Python: release them now."""
        if getattr(self, "_solver", None) is not None:
            self._solver.free_memory(everything=True)
            self._solver = None
        self._A = None


@register_backend
class Pardiso(Backend):
    """MKL PARDISO (pypardiso), multithreaded supernodal LU."""

    name = "pardiso"
    requires = ("pypardiso",)

    def factorize(self, A, *, fields=None):
        return _PardisoFactorization(_as_csr(A))

    def memory_estimate_bytes(self, A, *, fields=None):
        """PARDISO's own estimate of its peak memory, from the analysis phase only (reordering and
        symbolic factorisation, a fraction of the cost of the factorisation)."""
        from pypardiso import PyPardisoSolver

        solver = PyPardisoSolver()
        A = _sorted_csr(_as_csr(A))
        try:
            solver._check_A(A)
            solver.set_phase(11)
            solver._call_pardiso(A, np.zeros((A.shape[0], 1)))
            return _pardiso_bytes(solver.iparm)
        except Exception:  # pragma: no cover - an analysis failure is reported by the factorisation
            return None
        finally:
            solver.free_memory(everything=True)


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


def _field_parts(value):
    """(sorted unknowns of a field, list of its components' unknowns or None)."""
    if isinstance(value, (tuple, list)):
        parts = [np.asarray(v, dtype=np.int64).ravel() for v in value]
        return np.sort(np.concatenate(parts)), parts
    return np.sort(np.asarray(value, dtype=np.int64).ravel()), None


def _constant_per_component(idx, components):
    """Near-nullspace for AMG on the unknowns ``idx``: one constant vector per component."""
    if components is None:
        return np.ones((len(idx), 1))
    B = np.zeros((len(idx), len(components)))
    for k, part in enumerate(components):
        B[np.searchsorted(idx, part), k] = 1.0
    return B


class _AmgBlock:
    """One V-cycle of smoothed-aggregation AMG on a field's diagonal block."""

    def __init__(self, A_block, near_nullspace):
        import pyamg

        # the equilibrated block is a diagonal similarity of a symmetric one, not symmetric
        # itself: its symmetric part is a different operator (measured: AMG on it diverges)
        self.hierarchy = pyamg.smoothed_aggregation_solver(A_block, B=near_nullspace, symmetry="nonsymmetric",
                                                           max_coarse=500)
        self._cycle = self.hierarchy.aspreconditioner(cycle="V")
        self.memory_bytes = _hierarchy_bytes(self.hierarchy)

    def __call__(self, r):
        return self._cycle @ r


class _SaddleBlock:
    """Block lower-triangular preconditioner of [[A_uu, B_up], [B_pu, 0]]: AMG on A_uu and the
    diagonal of B_pu diag(A_uu)⁻¹ B_up for the Schur complement (spectrally like the lumped
    pressure mass matrix over the viscosity)."""

    def __init__(self, A, iu, ip, components):
        A_uu = A[iu][:, iu].tocsr()
        self.n_u = len(iu)
        self.velocity = _AmgBlock(A_uu, _constant_per_component(iu, components))
        self.B_pu = A[ip][:, iu].tocsr()
        B_up_t = A[iu][:, ip].T.tocsr()
        inv_diag = 1.0 / np.where(A_uu.diagonal() != 0, A_uu.diagonal(), 1.0)
        schur_diag = np.asarray(self.B_pu.multiply(B_up_t).multiply(inv_diag[None, :]).sum(axis=1)).ravel()
        self.inv_schur = -1.0 / np.where(schur_diag != 0, schur_diag, 1.0)
        self.memory_bytes = self.velocity.memory_bytes + _csr_bytes(self.B_pu) + 8 * len(ip)

    def __call__(self, r):
        zu = self.velocity(r[: self.n_u])
        zp = self.inv_schur * (r[self.n_u:] - self.B_pu @ zu)
        return np.concatenate([zu, zp])


#: the fields :class:`BlockKrylov` knows, by block, in the order of its Gauss–Seidel sweep
_BLOCK_FIELDS = (("fluid", ("fluid_velocity", "fluid_pressure")),
                 ("cell", ("cell_displacement", "cell_pressure")),
                 ("mesh", ("mesh_displacement",)))
_CONSTRAINTS = "constraints"


class _BlockKrylovFactorization(Factorization):
    """GMRES with the block preconditioner of :class:`BlockKrylov`."""

    method = "block-krylov"

    def __init__(self, A, fields: dict, options: "BlockKrylov"):
        self.shape = A.shape
        self.options = options
        self.iterations = 0
        self.residual_history: list = []
        self.solves = 0
        self.total_iterations = 0
        self._cell_factorization = None
        self._plan = _block_plan(A, fields)
        self._setup(A)

    def _setup(self, A):
        t0 = time.perf_counter()
        plan = self._plan
        self._A = A
        self._blocks = []  # (indices, solve, lower coupling, columns of the coupling)
        held = 0.0
        done = []
        for name, idx, parts in plan["blocks"]:
            if name == "fluid":
                (iu, comps), (ip, _) = parts
                solve = _SaddleBlock(A, iu, ip, comps) if len(ip) else _AmgBlock(
                    A[iu][:, iu].tocsr(), _constant_per_component(iu, comps))
                held += solve.memory_bytes
            elif name == "cell":
                A_cc = A[idx][:, idx].tocsr()
                fac = self._cell_factorization
                if fac is not None and fac.shape == A_cc.shape:
                    fac.refactor(A_cc)
                else:
                    fac = self._cell_factorization = backend(self.options.fallback, A_cc).factorize(A_cc)
                solve = fac.solve
                held += _csr_bytes(A_cc) + (fac.memory_bytes or 0.0)
            else:
                (im, comps), = parts
                solve = _AmgBlock(A[im][:, im].tocsr(), _constant_per_component(im, comps))
                held += solve.memory_bytes
            prev = np.concatenate(done) if done else np.zeros(0, dtype=np.int64)
            lower = A[idx][:, prev].tocsr() if len(prev) else None
            if lower is not None and lower.nnz == 0:
                lower = None
            held += _csr_bytes(lower) if lower is not None else 0
            self._blocks.append((idx, solve, lower, prev))
            done.append(idx)
        # exact bordering of the constraints coupled to several blocks: W = M0 B, S = D − C W
        c = plan["bordered"]
        if len(c):
            cols = A[:, c].toarray()
            rows = A[c].toarray()
            cols[c] = 0.0
            self._W = np.column_stack([self._sweep(cols[:, j]) for j in range(len(c))])
            D = rows[:, c]
            rows[:, c] = 0.0
            self._C = rows
            self._S_border = D - rows @ self._W
            held += 16.0 * len(c) * A.shape[0]
        self.memory_bytes = held + 8.0 * (self.options.restart + 1) * A.shape[0]
        self.factor_time_s = time.perf_counter() - t0

    def _sweep(self, r):
        """One block Gauss–Seidel sweep over the blocks (the bordered constraints excluded)."""
        x = np.zeros_like(r)
        for idx, solve, lower, prev in self._blocks:
            rhs = r[idx] if lower is None else r[idx] - lower @ x[prev]
            x[idx] = solve(rhs)
        return x

    def _precondition(self, r):
        c = self._plan["bordered"]
        if not len(c):
            return self._sweep(r)
        y = self._sweep(r)
        xc = np.linalg.solve(self._S_border, r[c] - self._C @ y)
        x = y - self._W @ xc
        x[c] = xc
        return x

    def solve(self, b, x0=None):
        b = _check_rhs(b, self.shape[0])
        o = self.options
        x, history, its = _gmres(self._A, b, self._precondition, rtol=o.rtol, restart=o.restart,
                                 maxiter=o.maxiter, x0=x0)
        self.iterations, self.residual_history = its, history
        self.solves += 1
        self.total_iterations += its
        if not history[-1] <= o.rtol:
            raise LinearSolveError(
                f"block-krylov: GMRES did not reach rtol={o.rtol:g} in {its} iterations (relative residual "
                f"{history[-1]:.3e})", history)
        return x

    def refactor(self, A):
        """A new preconditioner for the new matrix; the cell block's direct factorisation is
        refactorised (PARDISO: numerical phase only, for an unchanged pattern)."""
        self._setup(self._check_same_size(A))
        return self

    def free(self):
        if self._cell_factorization is not None:
            self._cell_factorization.free()
            self._cell_factorization = None
        self._A = None
        self._blocks = []


def _block_plan(A, fields: dict) -> dict:
    """The blocks of :class:`BlockKrylov` for ``fields``: per block (name, unknowns, [(unknowns,
    components) per field]) and the bordered constraints."""
    known = {f for _, names in _BLOCK_FIELDS for f in names} | {_CONSTRAINTS}
    unknown = set(fields) - known
    if unknown:
        raise ValueError(f"block-krylov does not know the fields {sorted(unknown)}; it knows {sorted(known)}")
    n = A.shape[0]
    parts = {name: _field_parts(v) for name, v in fields.items()}
    everything = np.concatenate([p[0] for p in parts.values()]) if parts else np.zeros(0, dtype=np.int64)
    if len(everything) != n or np.any(np.bincount(everything, minlength=n) != 1):
        raise ValueError(f"fields must name each of the {n} unknowns exactly once (they name "
                         f"{len(everything)}, {len(np.unique(everything))} distinct)")
    if "fluid_pressure" in fields and "fluid_velocity" not in fields:
        raise ValueError("block-krylov: fluid_pressure needs fluid_velocity")
    blocks = []
    label = np.full(n, -1)
    for name, names in _BLOCK_FIELDS:
        present = [parts[f] if f in parts else (np.zeros(0, dtype=np.int64), None) for f in names]
        idx = np.concatenate([p[0] for p in present])
        if len(idx):
            label[idx] = len(blocks)
            blocks.append([name, idx, present])
    constraints = parts.get(_CONSTRAINTS, (np.zeros(0, dtype=np.int64), None))[0]
    bordered = []
    cell = next((i for i, b in enumerate(blocks) if b[0] == "cell"), None)
    A_cols = A[:, constraints].tocsc() if len(constraints) else None
    for j, k in enumerate(constraints):
        touched = set(label[A.indices[A.indptr[k]:A.indptr[k + 1]]]) | set(
            label[A_cols.indices[A_cols.indptr[j]:A_cols.indptr[j + 1]]])
        touched.discard(-1)
        if cell is not None and touched == {cell}:
            # the translation multiplier: only the cell's block, which it keeps from being singular
            blocks[cell][1] = np.append(blocks[cell][1], k)
            blocks[cell][2] = blocks[cell][2] + [(np.array([k]), None)]
        else:
            bordered.append(k)
    return {"blocks": [tuple(b) for b in blocks], "bordered": np.array(bordered, dtype=np.int64)}


@register_backend
class BlockKrylov(Backend):
    """GMRES with a block preconditioner for the coupled fluid–cell–mesh Newton system.

    Built from the matrix and its ``fields`` only (in the monolithic Newton the
    matrix is the row- and column-equilibrated Jacobian). One block
    Gauss–Seidel sweep fluid → cell → mesh — the fluid's dependence on the
    cell shape (the shape derivative) is left to GMRES:

    * fluid: block lower-triangular saddle point, smoothed-aggregation AMG (one
      V-cycle, one constant per velocity component as near-nullspace) on the
      velocity, the diagonal of B diag(A_uu)⁻¹ Bᵀ for the pressure Schur complement;
    * cell: displacement, pressure and the constraints coupled only to the cell
      (the translation multiplier) factorised directly with ``fallback`` — the
      cell is a small share of the unknowns, and its displacement block alone
      is singular in the axial translation;
    * mesh: AMG, one V-cycle;
    * the constraints coupled to several blocks (the cell velocity U): exact
      bordering, the sweep applied once to each of their columns.

    ``rtol``: relative residual ‖b − Ax‖/‖b‖ of every solve (GMRES restarted
    after ``restart`` iterations, at most ``maxiter``); a miss raises
    :class:`LinearSolveError`. Without ``fields`` it factorises with ``fallback``.
    Any subset of the fields works (e.g. the fluid alone).
    """

    name = "block-krylov"
    requires = ("pyamg",)

    def __init__(self, rtol: float = 1e-12, maxiter: int = 1000, restart: int = 200, fallback: str = "auto"):
        self.rtol, self.maxiter, self.restart, self.fallback = rtol, maxiter, restart, fallback

    def factorize(self, A, *, fields=None):
        A = _as_csr(A)
        if not fields:
            return backend(self.fallback, A).factorize(A)
        return _BlockKrylovFactorization(A, fields, self)

    def memory_estimate_bytes(self, A, *, fields=None):
        """Copies of the blocks it extracts, twice that for the AMG hierarchies, the cell's
        factorisation (``fallback``'s estimate) and the Krylov basis."""
        A = _as_csr(A)
        if not fields:
            return backend(self.fallback, A).memory_estimate_bytes(A)
        plan = _block_plan(A, fields)
        n = A.shape[0]
        total = 8.0 * (self.restart + 2 + len(plan["bordered"])) * n
        done = np.zeros(0, dtype=np.int64)
        for name, idx, _ in plan["blocks"]:
            rows = A[idx]
            own = _count_in(rows, idx, n)
            total += 12.0 * (_count_in(rows, done, n) if len(done) else 0)
            if name == "cell":
                A_cc = rows[:, idx]
                estimate = backend(self.fallback, A_cc).memory_estimate_bytes(A_cc)
                total += 12.0 * own + (estimate if estimate is not None else 12.0 * 30 * own)
            else:
                total += 3 * 12.0 * own
            done = np.concatenate([done, idx])
        return total


def _count_in(rows, cols, n: int) -> int:
    """Stored entries of ``rows`` in the columns ``cols``."""
    mask = np.zeros(n, dtype=bool)
    mask[cols] = True
    return int(np.count_nonzero(mask[rows.indices]))


# -------------------------------------------------------------------------------------
# module API
# -------------------------------------------------------------------------------------
def factorize(A, method="auto", *, symmetric_structure: bool = False, fields: Optional[dict] = None) -> Factorization:
    """``A`` prepared for repeated solves by the backend ``method`` (a name or a :class:`Backend`).

    ``symmetric_structure=True`` tells SuperLU the matrix is SPD-like (a scalar
    diffusion problem): symmetric ordering, diagonal pivoting first; other
    backends ignore it. ``fields``: see the module docstring.
    """
    A = _as_csr(A)
    chosen = backend(method, A)
    if symmetric_structure and isinstance(chosen, SuperLU):
        chosen = SuperLU(symmetric_structure=True)
    return chosen.factorize(A, fields=fields)


def solve_linear(
    A,
    b,
    method="auto",
    *,
    saddle_point: Optional["SaddlePoint"] = None,
    rtol: float = 1e-10,
    maxiter: int = 2000,
    x0=None,
    info: Optional[dict] = None,
    fields: Optional[dict] = None,
):
    """Solve ``A x = b`` with the backend ``method`` (module docstring).

    ``rtol`` and ``maxiter`` apply to the Krylov backends (relative residual;
    for ``amg-krylov`` saddle points of the diagonally scaled system), and
    ``saddle_point`` to ``amg-krylov``. A Krylov solve that misses ``rtol``
    raises :class:`ConvergenceError` with its residual history. ``info``, if
    given, is filled with ``method``, ``time_s`` and (Krylov) ``iterations``.
    """
    A = _as_csr(A)
    b = _check_rhs(b, A.shape[0])
    chosen = backend(method, A)
    if isinstance(chosen, AmgKrylov):
        chosen = AmgKrylov(saddle_point if saddle_point is not None else chosen.saddle_point, rtol, maxiter)
    elif isinstance(chosen, BlockKrylov):
        chosen = BlockKrylov(rtol, maxiter, chosen.restart, chosen.fallback)
    t0 = time.perf_counter()
    fac = chosen.factorize(A, fields=fields)
    try:
        x = fac.solve(b) if x0 is None or not hasattr(fac, "iterations") else fac.solve(b, x0=x0)
    finally:
        fac.free()
    if info is not None:
        info["method"] = fac.method
        info["time_s"] = time.perf_counter() - t0
        if hasattr(fac, "iterations"):
            info["iterations"] = fac.iterations
    return x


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
