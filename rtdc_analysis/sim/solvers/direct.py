"""Direct backends: SuperLU (scipy) and MKL PARDISO (pypardiso)."""
from __future__ import annotations

import time
from typing import Optional

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from rtdc_analysis.sim.solvers.core import (
    Backend,
    Factorization,
    _as_csr,
    register_backend,
)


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
        self._factor(A)

    def refactor(self, A):
        """A fresh factorisation (SuperLU has no separate symbolic phase)."""
        return self._factor(self._check_same_size(A))

    def _factor(self, A):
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
            raise np.linalg.LinAlgError(f"SuperLU: {exc} (is the matrix singular, e.g. a floating pressure?)") from exc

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
        # no iterative refinement inside PARDISO (two extra solves each time): solve() refines
        # itself, only when the residual asks for it
        self._solver.set_iparm(8, 0)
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

