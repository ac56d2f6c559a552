"""The backend protocol (:class:`Backend`, :class:`Factorization`), the registry and the errors."""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import scipy.sparse as sp

from rtdc_analysis.errors import InputError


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


def backend(name, A=None, *, n_dofs: Optional[int] = None, nnz: Optional[int] = None) -> Backend:
    """The backend called ``name`` with its default options (a :class:`Backend` instance passes through).

    ``"auto"`` is resolved for the matrix ``A`` (or a system of ``n_dofs``
    unknowns and ``nnz`` entries). An unknown name raises
    :class:`~rtdc_analysis.errors.InputError` (a ValueError), a backend whose
    modules are missing ImportError.
    """
    if isinstance(name, Backend):
        return name
    if name == "auto":
        if A is not None:
            n_dofs, nnz = A.shape[0], (A.nnz if sp.issparse(A) else None)
        name = _auto_name(n_dofs, nnz)
    cls = _BACKENDS.get(name)
    if cls is None:
        raise InputError(f"unknown linear-solver method {name!r}; choose one of {('auto', *_BACKENDS)}")
    if not cls.available():
        raise ImportError(f"method={name!r} needs {', '.join(cls.requires)}: pip install 'rtdc-analysis[fast]'")
    return cls()

