"""The damped Newton method of every coupled fluid–cell solve (stationary and each time step).

One method, used by every scene: Deuflhard's natural monotonicity test for
the damping (independent of how the equations are scaled — the blocks of the
coupled system differ by up to 10¹⁵ in SI units), factorisation reuse
(simplified-Newton / chord steps while they contract, also carried from one
time step to the next), a fresh-Jacobian fallback when a reused
factorisation stops contracting, the iteration history and the stop reason.

A *system* is any object with

* ``evaluate(Y, jacobian=True) -> (R, A or None, state)``: residual, sparse
  Jacobian and whatever the caller wants back from the last evaluation; it
  raises :class:`~rtdc_analysis.sim.solid.InvertedElementError` (its message
  naming "cell" or "fluid") for an inverted element;
* ``blocks() -> list of index arrays``: the unknowns whose relative step is
  tested for convergence, each on its own (velocities, pressures,
  displacements); ``block_floors()`` (optional) the 2-norm below which a
  block counts as zero (its typical size);
* ``fields()`` (optional): named index sets for block-preconditioned solvers;
* ``dim``: 2 or 3 (for the memory estimate).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import scipy.sparse as sp

from rtdc_analysis.sim.errors import SimulationError
from rtdc_analysis.sim.solid import InvertedElementError
from rtdc_analysis.sim.solvers import factorize

__all__ = ["Chord", "NewtonOutcome", "NewtonResult", "newton", "solve_residual", "equilibrated", "check_memory",
           "available_memory_bytes"]


def equilibrated(A):
    """Row and column scalings r, c with max |r_i A_ij c_j| = 1 per row and column (one Ruiz pass)."""
    A = sp.csr_matrix(A)
    a = np.abs(A.data)
    row_max = np.zeros(A.shape[0])
    filled = np.diff(A.indptr) > 0
    row_max[filled] = np.maximum.reduceat(a, A.indptr[:-1][filled])
    r = 1.0 / np.maximum(row_max, 1e-300)
    col_max = np.zeros(A.shape[1])
    np.maximum.at(col_max, A.indices, a * np.repeat(r, np.diff(A.indptr)))
    return r, 1.0 / np.maximum(col_max, 1e-300)


def _scaled(A, r, c) -> sp.csr_matrix:
    """diag(r)·A·diag(c) on A's own pattern."""
    A = sp.csr_matrix(A)
    data = A.data * np.repeat(r, np.diff(A.indptr)) * c[A.indices]
    out = sp.csr_matrix((data, A.indices, A.indptr), shape=A.shape)
    out.has_sorted_indices = A.has_sorted_indices
    return out


def available_memory_bytes() -> Optional[int]:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        return None
    return None


def check_memory(A, method: str, memory_limit_bytes: Optional[float], dim: int, history=None,
                 fields: Optional[dict] = None) -> float:
    """Estimated bytes the linear solver needs for ``A``; SimulationError("not enough memory") if it would not fit.

    The estimate is the solver backend's own (PARDISO: its analysis phase;
    block-krylov, which gets ``fields``: its blocks, AMG hierarchies and Krylov basis);
    otherwise the fill measured on our systems (≈ 12 entries of L+U per matrix
    entry in 2D, ≈ 25·(n/10⁵)^⅓ in 3D), 16 bytes per entry. The limit is
    ``memory_limit_bytes`` or 90 % of the memory available now.
    """
    from rtdc_analysis.sim import solvers

    need = solvers.memory_estimate_bytes(A, method, fields=fields)
    resolved = solvers.resolve_method(method, A.shape[0], A.nnz)
    if need is None:
        fill = 12.0 if dim == 2 else 25.0 * max(1.0, (A.shape[0] / 1e5) ** (1.0 / 3.0))
        need = 16.0 * fill * A.nnz
    avail = memory_limit_bytes
    if avail is None:
        m = available_memory_bytes()
        avail = None if m is None else 0.9 * m
    if avail is not None and need > avail:
        raise SimulationError(
            f"the coupled system ({A.shape[0]:,} unknowns, {A.nnz:,} entries) needs about {need / 2**30:.1f} GiB "
            f"for the linear solver ({resolved}), more than the {avail / 2**30:.1f} GiB available; use a "
            "coarser mesh_level or a machine with more memory", "not enough memory", history)
    return float(need)


def _keys(A) -> np.ndarray:
    """Row-major keys row·n + col of the stored entries of a CSR matrix with sorted indices."""
    rows = np.repeat(np.arange(A.shape[0], dtype=np.int64), np.diff(A.indptr))
    return rows * A.shape[1] + A.indices.astype(np.int64)


def in_fixed_pattern(A, owner) -> sp.csr_matrix:
    """``A`` stored on the union of the sparsity patterns seen so far by ``owner`` (one system topology).

    Sparse sums drop entries that happen to be zero (a power-law derivative
    where the shear-rate bound is active), so successive Jacobians of one
    mesh differ in their stored pattern; on a fixed pattern a direct solver
    can refactorise without a new analysis (PARDISO: 10× cheaper in 2D).
    """
    A = sp.csr_matrix(A)
    A.sort_indices()
    seen = getattr(owner, "_jacobian_seen", None)
    if (seen is not None and np.array_equal(seen[0], A.indptr) and np.array_equal(seen[1], A.indices)
            and seen[3] is getattr(owner, "_jacobian_keys", None)):
        # the same stored pattern as last time (the usual case): its place in the fixed pattern is known
        pos, known = seen[2], seen[3]
        return _on_pattern(A, pos, known, owner)
    keys = _keys(A)
    known = getattr(owner, "_jacobian_keys", None)
    if known is None and hasattr(owner, "structural_pattern"):
        known = owner._jacobian_keys = owner.structural_pattern()
    pos = None
    if known is not None:
        pos = np.searchsorted(known, keys)
        inside = pos < known.size
        if not (inside.all() and np.array_equal(known[pos], keys)):
            pos = None
    if pos is None:
        known = keys if known is None else np.union1d(known, keys)
        try:
            owner._jacobian_keys = known
        except AttributeError:  # pragma: no cover - an owner without attributes: no reuse
            return A
        pos = np.searchsorted(known, keys)
    try:
        owner._jacobian_seen = (A.indptr.copy(), A.indices.copy(), pos, known)
    except AttributeError:  # pragma: no cover
        pass
    return _on_pattern(A, pos, known, owner)


def _on_pattern(A, pos, known, owner=None) -> sp.csr_matrix:
    """A's entries placed at ``pos`` of the sorted key pattern ``known`` (row·n + col); the
    pattern's CSR index arrays are kept on ``owner`` until the pattern changes."""
    n = A.shape[1]
    cached = getattr(owner, "_pattern_csr", None)
    if cached is None or cached[0] is not known:
        indptr = np.zeros(A.shape[0] + 1, dtype=np.int64)
        np.cumsum(np.bincount(known // n, minlength=A.shape[0]), out=indptr[1:])
        cached = (known, indptr, (known % n).astype(np.int32 if n < 2**31 else np.int64))
        try:
            owner._pattern_csr = cached
        except AttributeError:  # pragma: no cover - no owner: recomputed each time
            pass
    data = np.zeros(known.size)
    data[pos] = A.data
    # copies: a caller may sort or prune its matrix in place
    out = sp.csr_matrix((data, cached[2].copy(), cached[1].copy()), shape=A.shape)
    out.has_sorted_indices = True
    return out


@dataclass
class Chord:
    """A factorisation of a scaled Jacobian diag(r)·A·diag(c), kept for simplified-Newton steps."""

    factorisation: object
    row_scale: np.ndarray
    col_scale: np.ndarray

    def correction(self, R: np.ndarray) -> np.ndarray:
        """The scaled correction −(rAc)⁻¹ r·R."""
        return self.factorisation.solve(-self.row_scale * R)

    def free(self):
        self.factorisation.free()


@dataclass
class NewtonOutcome:
    Y: np.ndarray
    state: dict
    iterations: int
    jacobians: int
    contraction: list = field(default_factory=list)
    chord: Optional[Chord] = None


def _reason(exc: Exception) -> str:
    return "inverted cell element" if "cell" in str(exc) else "inverted fluid element"


def newton(system, Y: np.ndarray, *, tol: float, max_iter: int, solver: str = "auto",
           memory_limit_bytes: Optional[float] = None, history: Optional[list] = None,
           linear_log: Optional[list] = None, log: Optional[Callable[[str], None]] = None,
           reuse_below: float = 0.2, chord: Optional[Chord] = None, keep_chord: bool = False,
           memory_check: bool = True, reused_contraction: float = 0.75, full_step_contraction: float = 0.75,
           equilibrate: bool = True, label: str = "") -> NewtonOutcome:
    """Solve ``system`` from Y by damped Newton; returns a :class:`NewtonOutcome`.

    Damping: a step α·ΔY is accepted when the simplified Newton correction at
    the trial point, Δ̄ = −J⁻¹R(Y + αΔY) with the same factorisation, is
    smaller than (1 − α/4)‖ΔY‖ (norms in the column-scaled unknowns);
    otherwise α is halved (at most 10 times), and a trial that inverts an
    element counts as failed. Trial points need only the residual.

    Reuse: once a full step contracts by θ < ``reuse_below``, the next
    correction is that Δ̄ (the factorisation in hand) instead of a new
    Jacobian; a reused step that fails the test falls back to a fresh
    Jacobian at the same point. ``chord`` starts with a factorisation from
    an earlier solve (the previous time step); ``keep_chord`` returns the
    last one instead of freeing it. ``reuse_below=0`` gives plain Newton.
    ``memory_check``: estimate the factorisation's memory before the first one
    (:func:`check_memory`; a solve that repeats on systems of one size needs
    it once). ``equilibrate``: factorise diag(r)·J·diag(c) with the scalings of
    :func:`equilibrated` (off: J itself, for a backend whose preconditioner is
    built for the unscaled blocks).

    Converged when every block's relative step ‖ΔY_b‖/max(‖Y_b‖, floor_b) is
    at most ``tol``. ``max_iter`` bounds the steps with a fresh Jacobian;
    reused steps are bounded by 3·``max_iter`` in all. Raises
    :class:`~rtdc_analysis.sim.errors.SimulationError` with the reason
    ("Newton diverged", "inverted cell element", "inverted fluid element",
    "not enough memory") and the history.
    """
    history = [] if history is None else history
    linear_log = [] if linear_log is None else linear_log
    log = log or (lambda msg: None)
    blocks = system.blocks()
    floors = system.block_floors() if hasattr(system, "block_floors") else [0.0] * len(blocks)
    fields = system.fields() if hasattr(system, "fields") else None
    prefix = f"{label}: " if label else ""

    def relative_step(dY, Y_new):
        return max(float(np.linalg.norm(dY[b]) / max(np.linalg.norm(Y_new[b]), f, 1e-300))
                   for b, f in zip(blocks, floors))

    A = None
    state = None
    try:
        R, A, state = system.evaluate(Y, jacobian=chord is None)
    except InvertedElementError as exc:
        if chord is not None:
            chord.free()
        raise SimulationError(f"{prefix}{exc} at the start", _reason(exc), history) from exc
    theta_hist: list = []
    memory_need = None
    fac = chord
    spare = None  # a factorisation whose storage and analysis a fresh Jacobian can reuse
    dZ_next = fac.correction(R) if fac is not None else None
    it = 0
    n_jacobians = 0
    try:
        while n_jacobians < max_iter and it < 3 * max_iter:
            it += 1
            reused = fac is not None
            if not reused:
                n_jacobians += 1
                if A is None:
                    R, A, state = system.evaluate(Y)
                A = in_fixed_pattern(A, system)
                if equilibrate:
                    rr, cc = equilibrated(A)
                    As = _scaled(A, rr, cc)
                else:
                    rr = cc = np.ones(A.shape[0])
                    As = A
                A = None  # only the scaled copy is factorised: do not hold both while the solver works
                if memory_need is None and memory_check:
                    memory_need = check_memory(As, solver, memory_limit_bytes, system.dim, history, fields)
                t_lin = time.perf_counter()
                try:
                    if spare is not None and spare.shape == As.shape:
                        # same size (one mesh): refactorise, reusing the solver's analysis of the pattern
                        fac = Chord(spare.refactor(As), rr, cc)
                    else:
                        if spare is not None:
                            spare.free()
                        fac = Chord(factorize(As, solver, **({"fields": fields} if fields else {})), rr, cc)
                    spare = None
                    dZ = fac.correction(R)
                except np.linalg.LinAlgError as exc:
                    raise SimulationError(f"{prefix}linear solve failed in Newton iteration {it}: {exc}",
                                          "Newton diverged", history, theta_hist) from exc
                linear_log.append({"unknowns": int(As.shape[0]), "entries": int(As.nnz),
                                   "estimated_bytes": memory_need, "time_s": time.perf_counter() - t_lin})
                del As
            else:
                dZ = dZ_next
            cc = fac.col_scale
            dY = cc * dZ
            norm_dZ = float(np.linalg.norm(dZ))
            full_rel = relative_step(dY, Y + dY)
            if full_rel <= tol:
                # below the tolerance: take it undamped and stop (a monotonicity test at
                # round-off level would reject any step)
                Y = Y + dY
                try:
                    R, _, state = system.evaluate(Y, jacobian=False)
                except InvertedElementError as exc:
                    raise SimulationError(f"{prefix}{exc} in the final correction", _reason(exc), history) from exc
                history.append({"label": label, "iteration": it, "theta": 0.0, "step": 1.0,
                                "relative_change": full_rel, "reused_factorisation": reused,
                                "residual_norm": float(np.linalg.norm(R))})
                log(f"  {prefix}Newton {it}: final correction, max relative change {full_rel:.2e}")
                return _done(Y, state, it, n_jacobians, theta_hist, fac, keep_chord)
            alpha = 1.0
            reason = None
            last_inverted = ""
            theta = np.inf
            for _ in range(1 if reused else 10):
                Y_try = Y + alpha * dY
                try:
                    R_try, _, state_try = system.evaluate(Y_try, jacobian=False)
                    dZ_bar = fac.correction(R_try)
                    theta = float(np.linalg.norm(dZ_bar)) / max(norm_dZ, 1e-300)
                except InvertedElementError as exc:
                    reason = _reason(exc)
                    last_inverted = f" (smallest trial step: {exc})"
                    theta = np.inf
                except (ArithmeticError, ValueError, np.linalg.LinAlgError):
                    theta = np.inf
                limit = (reused_contraction if reused
                         else (full_step_contraction if alpha == 1.0 else 1.0 - 0.25 * alpha))
                if np.isfinite(theta) and theta <= limit:
                    break
                alpha *= 0.5
            else:
                if reused:
                    # the old factorisation no longer contracts: a fresh Jacobian at the same point
                    spare, fac, A = fac.factorisation, None, None
                    continue
                raise SimulationError(f"{prefix}no damped Newton step passed the monotonicity test in "
                                      f"iteration {it}{last_inverted}", reason or "Newton diverged", history,
                                      theta_hist)
            rel = relative_step(alpha * dY, Y_try)
            Y, R, state = Y_try, R_try, state_try
            A = None
            theta_hist.append(theta)
            history.append({"label": label, "iteration": it, "theta": theta, "step": alpha,
                            "relative_change": rel, "reused_factorisation": reused,
                            "residual_norm": float(np.linalg.norm(R))})
            log(f"  {prefix}Newton {it}: step {alpha:g}, contraction θ = {theta:.2e}, max relative change "
                f"{rel:.2e}, {Y.size:,} unknowns" + (" (reused factorisation)" if reused else ""))
            if rel <= tol and alpha == 1.0:
                return _done(Y, state, it, n_jacobians, theta_hist, fac, keep_chord)
            if alpha == 1.0 and theta < reuse_below:
                dZ_next = dZ_bar
            else:
                spare, fac = fac.factorisation, None
        raise SimulationError(f"{prefix}Newton did not converge in {it} iterations ({n_jacobians} Jacobians)",
                              "Newton diverged", history, theta_hist)
    except BaseException:
        if fac is not None:
            fac.free()
        if spare is not None:
            spare.free()
        raise


def _done(Y, state, it, n_jacobians, theta_hist, fac, keep_chord) -> NewtonOutcome:
    if not keep_chord and fac is not None:
        fac.free()
        fac = None
    return NewtonOutcome(Y, state, it, n_jacobians, theta_hist, fac)


# -- R(x) = 0 given as functions: the flow solves ------------------------------------------
@dataclass
class NewtonResult:
    """A converged :func:`solve_residual`: ``x`` and the residual norms (first: at the start)."""

    x: np.ndarray
    residual_history: list = field(default_factory=list)
    step_history: list = field(default_factory=list)
    iterations: int = 0
    linear_method: str = ""
    time_s: float = 0.0


class _FreeDofSystem:
    """R(x) = 0 on the free DOFs of x, from functions of the full vector (Dirichlet values kept)."""

    def __init__(self, residual, jacobian, x0, free, blocks, floors, dim):
        self.residual, self.jacobian, self.x0, self.free = residual, jacobian, x0, free
        self._blocks, self._floors = blocks, floors
        self.dim = dim
        self.first_norm = None
        self._last = None  # (Y, R) of the last residual evaluated

    def full(self, Y):
        x = self.x0.copy()
        x[self.free] = Y
        return x

    def blocks(self):
        return self._blocks

    def block_floors(self):
        return self._floors

    def evaluate(self, Y, jacobian=True):
        x = self.full(Y)
        if self._last is not None and np.array_equal(self._last[0], Y):
            R = self._last[1]  # the accepted trial point again, now for its Jacobian
        else:
            R = np.asarray(self.residual(x), dtype=float)[self.free]
            self._last = (np.array(Y, copy=True), R)
        norm = float(np.linalg.norm(R))
        if self.first_norm is None:
            self.first_norm = norm
        if not np.isfinite(norm):
            raise ArithmeticError("the residual is not finite")
        A = sp.csr_matrix(self.jacobian(x))[self.free][:, self.free] if jacobian else None
        return R, A, x


def solve_residual(residual: Callable, jacobian: Callable, x0, *, free_dofs=None, blocks=None, floors=None,
                   tol: float = 1e-10, max_iter: int = 30, solver="auto", equilibrate: bool = True,
                   reuse_below: float = 0.2, name: str = "Newton", progress: bool = False,
                   dim: int = 2) -> NewtonResult:
    """Solve R(x) = 0 on ``free_dofs`` with :func:`newton` (the flows: duct sections, chip flow).

    ``residual(x)`` and ``jacobian(x)`` take the full vector; ``x0`` holds the
    Dirichlet values on the other DOFs (kept) and the start elsewhere.
    ``blocks``: index arrays into the free DOFs whose relative step is tested
    on its own (e.g. velocity and pressure; default all free DOFs together);
    converged when each is at most ``tol``; ``floors``: per block, the norm
    below which a block counts as zero (its typical size; needed when the
    solution of a block may vanish). ``solver``: a backend name or a
    :class:`~rtdc_analysis.sim.solvers.Backend` (e.g. ``AmgKrylov`` with the
    saddle point, then ``equilibrate=False``); ``reuse_below``: see :func:`newton`
    (0: a fresh Jacobian every step, quadratic convergence). Raises
    :class:`~rtdc_analysis.sim.solvers.ConvergenceError` with the residual
    history (the reason in the message) — never an unconverged field.
    """
    from rtdc_analysis.sim.solvers import ConvergenceError, resolve_method

    x0 = np.array(x0, dtype=float, copy=True)
    free = np.arange(x0.size) if free_dofs is None else np.asarray(free_dofs, dtype=np.int64)
    if free.size == 0:
        raise ValueError(f"{name}: no free DOFs")
    blocks = [np.arange(free.size)] if blocks is None else [np.asarray(b, dtype=np.int64) for b in blocks]
    floors = [0.0] * len(blocks) if floors is None else [float(f) for f in floors]
    if len(floors) != len(blocks):
        raise ValueError(f"{name}: {len(floors)} floors for {len(blocks)} blocks")
    system = _FreeDofSystem(residual, jacobian, x0, free, blocks, floors, dim)
    history: list = []
    t0 = time.perf_counter()
    log = (lambda msg: print(msg, flush=True)) if progress else None

    def norms():
        return [system.first_norm] + [h["residual_norm"] for h in history]

    try:
        out = newton(system, x0[free], tol=tol, max_iter=max_iter, solver=solver, history=history, log=log,
                     memory_check=False, equilibrate=equilibrate, reuse_below=reuse_below, label=name)
    except SimulationError as exc:
        raise ConvergenceError(str(exc), norms(), [h["relative_change"] for h in history]) from exc
    except ArithmeticError as exc:
        raise ConvergenceError(f"{name}: {exc} at the start", [system.first_norm]) from exc
    method = solver.name if hasattr(solver, "name") else resolve_method(solver, free.size)
    return NewtonResult(system.full(out.Y), norms(), [h["relative_change"] for h in history], out.iterations,
                        method, time.perf_counter() - t0)
