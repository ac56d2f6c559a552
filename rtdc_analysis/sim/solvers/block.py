"""The ``block-krylov`` backend: GMRES with a block preconditioner for the coupled fluid–cell–mesh system."""
from __future__ import annotations

import time

import numpy as np

from rtdc_analysis.sim.solvers.core import (
    Backend,
    Factorization,
    LinearSolveError,
    _as_csr,
    _check_rhs,
    _csr_bytes,
    backend,
    register_backend,
)
from rtdc_analysis.sim.solvers.krylov import _gmres, _hierarchy_bytes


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

