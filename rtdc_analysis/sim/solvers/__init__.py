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
            return PetscKSP(sp.csr_matrix(A), fields)

    class PetscKSP(Factorization):
        method = "petsc"

        def __init__(self, A, fields):
            from petsc4py import PETSc

            self._PETSc, self.shape = PETSc, A.shape
            self._ksp = PETSc.KSP().create()
            self._ksp.setType("fgmres")
            if fields:  # one PCFIELDSPLIT split per field
                pc = self._ksp.getPC()
                pc.setType("fieldsplit")
                for name, idx in fields.items():
                    idx = np.sort(np.concatenate(idx) if isinstance(idx, tuple) else idx)
                    pc.setFieldSplitIS((name, PETSc.IS().createGeneral(idx.astype(PETSc.IntType))))
            self._ksp.setFromOptions()  # e.g. -fieldsplit_fluid_velocity_pc_type gamg
            self.refactor(A)

        def refactor(self, A):
            A = sp.csr_matrix(A)
            self._A = self._PETSc.Mat().createAIJ(size=A.shape, csr=(A.indptr, A.indices, A.data))
            self._ksp.setOperators(self._A)
            return self

        def solve(self, b):
            x, rhs = self._A.createVecs()
            rhs.setArray(b)
            self._ksp.solve(rhs, x)
            if self._ksp.getConvergedReason() < 0:
                raise LinearSolveError("PETSc KSP diverged", self._ksp.getConvergenceHistory())
            return x.getArray().copy()

        def free(self):
            self._ksp.destroy()
            self._A.destroy()

``fields``: an optional dict ``{name: index array}`` naming the unknowns of a
coupled system; a vector field may give one index array per component (a
tuple), which AMG uses for its near-nullspace. Direct backends ignore it. The
names of the coupled fluid–cell system (:mod:`rtdc_analysis.sim.coupled`): ``fluid_velocity``,
``fluid_pressure``, ``cell_displacement``, ``cell_pressure``,
``mesh_displacement``, ``constraints`` (the scalar unknowns: the cell velocity
U and the translation multiplier).

Module API
----------
:func:`factorize` ``(A, method="auto", *, symmetric_structure=False, fields=None)``,
:func:`solve_linear` ``(A, b, method="auto", *, saddle_point=None, rtol, maxiter,
x0, info, fields)``, :func:`memory_estimate_bytes` ``(A, method="auto", *, fields=None)``,
:func:`resolve_method` ``(method, n_dofs=None, nnz=None)`` (the name "auto" stands
for) — the Newton that uses them is :mod:`rtdc_analysis.sim.newton`,
:class:`ConvergenceError` (a Newton or Krylov solve that did not converge, with
``residual_history``), :func:`available_methods` (= :func:`available_backends`).
"""
from __future__ import annotations

from rtdc_analysis.sim.solvers.api import factorize, memory_estimate_bytes, resolve_method, solve_linear
from rtdc_analysis.sim.solvers.block import BlockKrylov
from rtdc_analysis.sim.solvers.core import (
    AUTO_PARDISO_MIN_DOFS,
    AUTO_PARDISO_MIN_NNZ,
    Backend,
    ConvergenceError,
    Factorization,
    LinearSolveError,
    available_backends,
    available_methods,
    backend,
    register_backend,
)
from rtdc_analysis.sim.solvers.direct import Pardiso, SuperLU
from rtdc_analysis.sim.solvers.krylov import AmgKrylov, SaddlePoint

__all__ = [
    "AUTO_PARDISO_MIN_DOFS",
    "AUTO_PARDISO_MIN_NNZ",
    "Backend",
    "Factorization",
    "ConvergenceError",
    "LinearSolveError",
    "SaddlePoint",
    "SuperLU",
    "Pardiso",
    "AmgKrylov",
    "BlockKrylov",
    "register_backend",
    "backend",
    "available_backends",
    "available_methods",
    "solve_linear",
    "factorize",
    "memory_estimate_bytes",
    "resolve_method",
]
