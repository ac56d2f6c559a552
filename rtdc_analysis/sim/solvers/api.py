"""The module-level calls with a backend by name: :func:`factorize`, :func:`solve_linear`,
:func:`memory_estimate_bytes`, :func:`resolve_method`."""
from __future__ import annotations

import time
from typing import Optional

from rtdc_analysis.sim.solvers.block import BlockKrylov
from rtdc_analysis.sim.solvers.core import Factorization, _as_csr, _check_rhs, backend
from rtdc_analysis.sim.solvers.direct import SuperLU
from rtdc_analysis.sim.solvers.krylov import AmgKrylov, SaddlePoint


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
    ``saddle_point`` and ``x0`` (initial guess) to ``amg-krylov``. A Krylov solve that misses ``rtol``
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
    iterative = hasattr(fac, "iterations")  # the Krylov factorisations count their iterations
    try:
        x = fac.solve(b, x0=x0) if iterative and x0 is not None else fac.solve(b)
    finally:
        fac.free()
    if info is not None:
        info["method"] = fac.method
        info["time_s"] = time.perf_counter() - t0
        if iterative:
            info["iterations"] = fac.iterations
    return x



def resolve_method(method, n_dofs: Optional[int] = None, nnz: Optional[int] = None) -> str:
    """The name of the backend ``method`` stands for ("auto" resolved for a system of that size)."""
    return backend(method, n_dofs=n_dofs, nnz=nnz).name


def memory_estimate_bytes(A, method="auto", *, fields: Optional[dict] = None) -> Optional[float]:
    """The backend's estimate of the memory it needs for ``A`` [bytes], or None (SuperLU: unknown).

    PARDISO: its own analysis phase (reordering and symbolic factorisation, a
    fraction of the factorisation's cost); block-krylov: its blocks, AMG
    hierarchies, the cell's factorisation and the Krylov basis.
    """
    A = _as_csr(A)
    return backend(method, A).memory_estimate_bytes(A, fields=fields)
