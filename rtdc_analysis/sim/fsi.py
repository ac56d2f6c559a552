"""Fluid–cell coupling in the frame moving with the cell (seed §3.2.3–3.2.4).

Three sub-problems on one boundary-fitted mesh pair (:mod:`.cellmesh`):

* :class:`MeshMotion` — the ALE extension: the cell's interface displacement
  is extended smoothly into the fluid by a Jacobian-stiffened vector Laplace
  problem on the *reference* fluid mesh (small elements near the cell are
  stiffer, so they move almost rigidly and keep their shape). The matrix never
  changes, so it is factorised once and each update is a pair of
  back-substitutions.
* :class:`CoMovingFluid` — power-law Navier–Stokes or Stokes
  (:mod:`.fluid`, (3.1)–(3.4)) on the moved fluid mesh, in the frame of the
  cell. The cell is at rest there (a solid does not tank-tread), so u = 0 on
  Γ_c (3.14 with ∂ₜw = 0); the wall moves at −U and in- and outflow carry the
  developed pipe profile minus U. The cell velocity U is an unknown of the
  Newton system, closed by zero net axial force on the cell: the sum of the
  residuals of the axial momentum equations at the interface nodes — the
  consistent ("reaction") force on Γ_c, exact for the discrete solution —
  must vanish. The same residuals are the nodal forces that the fluid puts
  on the cell (3.15), so no traction recovery is needed.
* :class:`StationaryCell` — the neo-Hookean solid (:mod:`.solid`) on the
  undeformed cell, loaded by those nodal forces; the node at the cell centre
  is held axially (the translation mode; the load has zero net axial force),
  the axis has w_r = 0.

:func:`solve_stationary_fsi` couples them by a partitioned fixed point on the
interface displacement with Aitken relaxation: every sub-problem is solved by
its own exact Newton method (no shape derivatives of the fluid are needed) and
the fixed point converges in a few iterations because the stationary coupling
is weak (no added mass). Soft cells are reached by continuation in the
stiffness, E/λ with λ → 1, with step halving when a step fails.

SI units throughout (m, s, Pa, N).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable, Optional

import numpy as np
import scipy.sparse as sp

from rtdc_analysis.sim.solid import InvertedElementError, NeoHookeanKelvinVoigt
from rtdc_analysis.sim.solvers import ConvergenceError, factorize

__all__ = [
    "MeshMotion",
    "CoMovingFluid",
    "StationaryCell",
    "FSIState",
    "FSIError",
    "solve_stationary_fsi",
    "node_dofs",
    "interface_contour",
]


class FSIError(RuntimeError):
    """A coupled solve that stopped; ``reason`` is a short key, ``history`` the iteration log.

    Reasons: ``"inverted cell element"``, ``"inverted fluid element"``,
    ``"cell touches wall"``, ``"fluid Newton diverged"``,
    ``"solid Newton diverged"``, ``"coupling did not converge"``,
    ``"continuation step too small"``.
    """

    def __init__(self, message: str, reason: str, history: Optional[list] = None,
                 residual_history: Optional[list] = None):
        self.reason = reason
        self.history = list(history or [])
        self.residual_history = list(residual_history or [])
        hist = ", ".join(f"{r:.2e}" for r in self.residual_history)
        super().__init__(f"{message} [{reason}]" + (f"; residual history: [{hist}]" if hist else ""))


def node_dofs(vector_basis) -> np.ndarray:
    """(2, n_nodes) DOF indices of a vector P2 basis on a MeshTri2, columns = mesh nodes.

    The P2 nodes of a :class:`skfem.MeshTri2` are its vertices followed by one
    midside node per facet, the same order scikit-fem numbers the P2 DOFs.
    """
    return np.hstack([vector_basis.nodal_dofs, vector_basis.facet_dofs])


def _moved(mesh, node_displacement):
    return replace(mesh, doflocs=np.ascontiguousarray(mesh.doflocs + node_displacement))


def _jacobians(mesh) -> np.ndarray:
    """det(dx/dξ) at the quadrature points, (nelems, nqp); the sign is the element orientation."""
    from skfem import Basis, ElementTriP1

    b = Basis(mesh, ElementTriP1(), intorder=4)
    return b.mapping.detDF(b.X)


def _orientation_kept(reference_jacobians: np.ndarray, mesh) -> bool:
    """True when no element of the moved mesh turned inside out (or degenerated)."""
    return bool(np.min(_jacobians(mesh) * np.sign(reference_jacobians[:, :1])) > 0.0)


# -------------------------------------------------------------------------------------
# ALE mesh motion
# -------------------------------------------------------------------------------------
class MeshMotion:
    """Jacobian-stiffened harmonic extension of the interface displacement (ALE).

    Dirichlet data: the given displacement on Γ_c, zero on inlet, outlet and
    wall; on the axis only the radial component is zero (nodes slide along it).
    """

    def __init__(self, fluid_mesh, interface_nodes: np.ndarray, linear_method: str = "auto"):
        from skfem import Basis, BilinearForm, ElementTriP2, asm
        from skfem.helpers import dot, grad

        self.mesh = fluid_mesh
        self.interface_nodes = np.asarray(interface_nodes)
        basis = Basis(fluid_mesh, ElementTriP2(), intorder=4)
        area = np.sum(basis.dx, axis=1)
        stiffening = np.broadcast_to(((area.max() / area) ** 1.5)[:, None], basis.dx.shape).copy()

        @BilinearForm
        def laplace(u, v, w):
            return w["k"] * dot(grad(u), grad(v))

        K = asm(laplace, basis, k=stiffening).tocsr()
        n = basis.N
        if n != fluid_mesh.doflocs.shape[1]:
            raise RuntimeError("mesh motion expects a quadratic mesh with P2 nodes = DOFs")

        def nodes_on(name):
            facets = fluid_mesh.boundaries[name]
            return np.unique(np.concatenate([fluid_mesh.facets[:, facets].ravel(),
                                             fluid_mesh.dofs.facet_dofs[:, facets].ravel()]))

        outer = np.unique(np.concatenate([nodes_on(b) for b in ("inlet", "outlet", "wall")]))
        axis = nodes_on("axis")
        fixed_x = np.union1d(outer, self.interface_nodes)
        fixed_r = np.union1d(fixed_x, axis)
        self._parts = []
        for fixed in (fixed_x, fixed_r):
            free = np.setdiff1d(np.arange(n), fixed)
            self._parts.append((free, fixed, factorize(K[free][:, free], linear_method), K[free][:, fixed]))

    def extend(self, interface_displacement: np.ndarray) -> np.ndarray:
        """(2, n_nodes) displacement of every fluid node for a (2, n_interface) interface displacement."""
        d = np.asarray(interface_displacement, dtype=float)
        n = self.mesh.doflocs.shape[1]
        out = np.zeros((2, n))
        for comp, (free, fixed, fac, K_fb) in enumerate(self._parts):
            g = np.zeros(n)
            g[self.interface_nodes] = d[comp]
            out[comp, fixed] = g[fixed]
            out[comp, free] = fac.solve(-(K_fb @ g[fixed]))
        return out


# -------------------------------------------------------------------------------------
# the fluid in the frame of the cell
# -------------------------------------------------------------------------------------
def _newton_driver(assemble: Callable, y0: np.ndarray, blocks: list, *, name: str, tol: float,
                   max_iter: int, linear_method: str, max_halvings: int = 8):
    """Damped exact Newton on a reduced system; ``assemble(y) -> (A, r)``.

    Converged when every block's relative step ‖δy_b‖/‖y_b‖ ≤ tol (blocks have
    different units, e.g. velocities and pressures). A step that increases
    ‖r‖ is halved (backtracking, at most ``max_halvings`` times). Raises
    :class:`ConvergenceError` with the residual history when the iteration
    stalls, diverges or produces NaN.
    """
    y = y0.copy()
    hist = []
    A, r = assemble(y)
    hist.append(float(np.linalg.norm(r)))
    if not np.isfinite(hist[0]):
        raise ConvergenceError(f"{name}: initial residual is not finite", hist)
    for it in range(1, max_iter + 1):
        try:
            dy = factorize(A, linear_method).solve(-r)
        except np.linalg.LinAlgError as exc:
            raise ConvergenceError(f"{name}: linear solve failed in iteration {it}: {exc}", hist)
        alpha = 1.0
        for _ in range(max_halvings + 1):
            y_try = y + alpha * dy
            try:
                A_try, r_try = assemble(y_try)
                r_norm = float(np.linalg.norm(r_try))
            except ArithmeticError:
                r_norm = np.inf
            if np.isfinite(r_norm) and (r_norm < hist[-1] or alpha == 1.0 and r_norm < 2.0 * hist[-1]
                                        or r_norm <= 1e-14 * hist[0]):
                break
            alpha *= 0.5
        else:
            hist.append(r_norm)
            raise ConvergenceError(f"{name}: the line search could not reduce the residual in iteration {it}", hist)
        rel = max(
            float(alpha * np.linalg.norm(dy[b]) / max(np.linalg.norm(y_try[b]), 1e-300)) for b in blocks if b.size
        )
        y, A, r = y_try, A_try, r_try
        hist.append(r_norm)
        if rel <= tol and alpha == 1.0:
            return y, hist, it
    raise ConvergenceError(f"{name}: not converged after {max_iter} iterations", hist)


class CoMovingFluid:
    """Power-law (Navier–)Stokes around the resting cell, with the cell velocity U unknown.

    Parameters
    ----------
    mesh
        The reference fluid :class:`skfem.MeshTri2` (metres, boundaries
        inlet/outlet/wall/axis/interface).
    forms
        :class:`rtdc_analysis.sim.fluid.NavierStokesForms` (axisymmetric).
    profile
        Developed lab-frame axial velocity u(r) [m/s] at in- and outflow,
        a callable of r [m].
    """

    def __init__(self, mesh, forms, profile: Callable, *, interface_nodes: np.ndarray,
                 pressure_reference_point=(0.0, None), linear_method: str = "auto", intorder: int = 4):
        from rtdc_analysis.sim.fluid import taylor_hood_basis

        self.reference_mesh = mesh
        self.forms = forms
        self.linear_method = linear_method
        self.intorder = intorder
        basis = taylor_hood_basis(mesh, intorder=intorder)
        iu, ip = basis.split_indices()
        ub, pb = basis.split_bases()
        self.iu, self.ip = iu, ip
        self.velocity_element, self.pressure_element = basis.elem.elems
        nd = iu[node_dofs(ub)]  # (2, n_nodes) composite indices
        self.node_dofs = nd
        self.N = basis.N
        p_nodes = ip[pb.nodal_dofs[0]]

        def nodes_on(name):
            facets = mesh.boundaries[name]
            return np.unique(np.concatenate([mesh.facets[:, facets].ravel(), mesh.dofs.facet_dofs[:, facets].ravel()]))

        inflow = np.union1d(nodes_on("inlet"), nodes_on("outlet"))
        wall = nodes_on("wall")
        interface = np.asarray(interface_nodes)
        axis = nodes_on("axis")
        outer = np.setdiff1d(np.union1d(inflow, wall), interface)
        dirichlet = np.unique(np.concatenate([nd[:, outer].ravel(), nd[:, interface].ravel(), nd[1, axis]]))
        # pressure level: zero at the wall above the cell centre (any point would do)
        x_ref = pressure_reference_point[0]
        R = float(mesh.doflocs[1].max())
        vert = mesh.doflocs[:, : mesh.nvertices]
        self.pressure_pin = int(p_nodes[np.argmin((vert[0] - x_ref) ** 2 + (vert[1] - R) ** 2)])
        fixed = np.union1d(dirichlet, [self.pressure_pin])
        self.free = np.setdiff1d(np.arange(self.N), fixed)
        # z = E y_free + U psi + g0
        g0 = np.zeros(self.N)
        r_in = mesh.doflocs[1, inflow]
        g0[nd[0, inflow]] = profile(r_in)
        g0[nd[:, interface].ravel()] = 0.0
        self.g0 = g0
        self.profile = profile
        psi = np.zeros(self.N)
        psi[nd[0, outer]] = -1.0
        self.psi = psi
        nf = self.free.size
        E = sp.csr_matrix((np.ones(nf), (self.free, np.arange(nf))), shape=(self.N, nf))
        self.T = sp.hstack([E, sp.csr_matrix(psi[:, None])]).tocsr()
        c = np.zeros(self.N)
        c[nd[0, interface]] = 1.0
        self.force_selector = c
        self.rows = sp.vstack([E.T, sp.csr_matrix(c[None, :])]).tocsr()
        free_u = np.isin(self.free, iu)
        self.blocks = [np.flatnonzero(free_u), np.flatnonzero(~free_u), np.array([nf])]
        self.interface_nodes = interface
        self.y = None
        self.last_residual = None
        self.newton_iterations = []

    def full_state(self, y: np.ndarray) -> np.ndarray:
        return self.T @ y + self.g0

    def basis_on(self, mesh):
        from rtdc_analysis.sim.fluid import taylor_hood_basis

        return taylor_hood_basis(mesh, intorder=self.intorder)

    def initial_guess(self, u_mean_m_s: float) -> np.ndarray:
        """Developed flow seen from a cell moving at U = 1.2·u_mean (a typical centred-cell speed)."""
        U0 = 1.2 * u_mean_m_s
        z = np.zeros(self.N)
        r = self.reference_mesh.doflocs[1]
        z[self.node_dofs[0]] = self.profile(r) - U0
        y = np.empty(self.free.size + 1)
        y[:-1] = z[self.free]
        y[-1] = U0
        return y

    def newtonian_start(self, u_mean_m_s: float, viscosity_pa_s: float) -> np.ndarray:
        """Initial state: the Newtonian Stokes solution (one linear solve) around the undeformed cell.

        Power-law Newton from a crude guess overshoots where the guessed shear
        rates are extreme; from the Newtonian field (same flow rate, the
        apparent viscosity) it converges in a handful of steps.
        """
        from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid

        newtonian = NavierStokesForms(PowerLawFluid.newtonian(viscosity_pa_s, self.forms.fluid.density_kg_m3),
                                      "axisymmetric", inertia=False)
        forms, self.forms = self.forms, newtonian
        try:
            y, *_ = self.solve(self.reference_mesh, self.initial_guess(u_mean_m_s), max_iter=3, record=False)
        finally:
            self.forms = forms
        return y

    def solve(self, mesh, y0: np.ndarray, *, tol: float = 1e-9, max_iter: int = 30, record: bool = True):
        """Newton on the moved ``mesh``; returns (y, full state z, residual R(z), basis)."""
        basis = self.basis_on(mesh)
        cache = {}

        def assemble(y):
            z = self.full_state(y)
            J, R = self.forms.assemble(basis, z)
            cache["R"] = R
            A = (self.rows @ J @ self.T).tocsr()
            return A, self.rows @ R

        y, hist, its = _newton_driver(assemble, y0, self.blocks, name="fluid Newton", tol=tol,
                                      max_iter=max_iter, linear_method=self.linear_method)
        if record:
            self.newton_iterations.append(its)
        self.y = y
        z = self.full_state(y)
        self.last_residual = cache["R"]
        return y, z, cache["R"], basis, hist

    def interface_stress(self, z: np.ndarray, mesh) -> np.ndarray:
        """Fluid Cauchy stress σ = −pI + 2η(γ̇)S (3.2) at the interface nodes, (2, 2, n_interface) [Pa].

        L2 projection onto the quadratic trace space of Γ_c of the stress at
        the facet quadrature points (the velocity gradient is discontinuous
        between elements; the projection is the smooth surface field).
        """
        from skfem import BilinearForm, ElementTriP2, FacetBasis, LinearForm
        import scipy.sparse.linalg as spla

        from rtdc_analysis.sim.fluid import shear_rate_squared_s2

        facets = mesh.boundaries["interface"]
        ub = FacetBasis(mesh, self.velocity_element, facets=facets, intorder=4)
        pb = FacetBasis(mesh, self.pressure_element, facets=facets, intorder=4)
        sb = FacetBasis(mesh, ElementTriP2(), facets=facets, intorder=4)
        u = ub.interpolate(z[self.iu])
        p = np.asarray(pb.interpolate(z[self.ip]))
        X = ub.global_coordinates().value
        g = shear_rate_squared_s2(u.grad, np.asarray(u)[1] / X[1])
        eta = self.forms.fluid.viscosity_pa_s(g)
        S = 0.5 * (u.grad + np.swapaxes(u.grad, 0, 1))
        sigma = 2.0 * eta * S
        sigma[0, 0] -= p
        sigma[1, 1] -= p

        @BilinearForm
        def mass(a, b, w):
            return a * b

        @LinearForm
        def rhs(b, w):
            return np.asarray(w["s"]) * b

        nodes = self.interface_nodes
        M = mass.assemble(sb).tocsr()[nodes][:, nodes].tocsc()
        lu = spla.splu(M)
        out = np.empty((2, 2, nodes.size))
        for i in range(2):
            for j in range(2):
                out[i, j] = lu.solve(rhs.assemble(sb, s=sigma[i, j])[nodes])
        return out

    def interface_forces(self, R: np.ndarray) -> np.ndarray:
        """(2, n_interface) nodal forces [N, per 2π·r weight included] of the fluid on the cell."""
        return -R[self.node_dofs[:, self.interface_nodes]]


# -------------------------------------------------------------------------------------
# the cell
# -------------------------------------------------------------------------------------
class StationaryCell:
    """The cell under dead nodal loads on Γ_c, held axially at its centre."""

    def __init__(self, mesh, material: NeoHookeanKelvinVoigt, *, interface_nodes, centre_node,
                 linear_method: str = "auto", intorder: int = 4):
        from skfem import Basis, ElementTriP1, ElementTriP2, ElementVector

        self.mesh = mesh
        self.material = material
        self.linear_method = linear_method
        self.basis = Basis(mesh, ElementVector(ElementTriP2()) * ElementTriP1(), intorder=intorder)
        iu, ip = self.basis.split_indices()
        ub = self.basis.split_bases()[0]
        self.iu, self.ip = iu, ip
        nd = iu[node_dofs(ub)]
        self.node_dofs = nd
        facets = mesh.boundaries["axis"]
        axis = np.unique(np.concatenate([mesh.facets[:, facets].ravel(), mesh.dofs.facet_dofs[:, facets].ravel()]))
        fixed = np.union1d(nd[1, axis], [nd[0, centre_node]])
        self.free = np.setdiff1d(np.arange(self.basis.N), fixed)
        self.interface_nodes = np.asarray(interface_nodes)
        free_u = np.isin(self.free, iu)
        self.blocks = [np.flatnonzero(free_u), np.flatnonzero(~free_u)]
        self.x = np.zeros(self.basis.N)
        self.newton_iterations = []

    def with_material(self, material: NeoHookeanKelvinVoigt) -> "StationaryCell":
        self.material = material
        return self

    def _follower_traction(self, stress_nodes: np.ndarray):
        """Forms of the load ∫ σ_f J F⁻ᵀN·v dA₀ (Nanson) of a fluid stress frozen on the material surface.

        ``stress_nodes`` (2, 2, n_interface): the in-plane fluid Cauchy stress
        at the interface nodes (σ_xθ = σ_rθ = 0 in axisymmetric flow, and the
        surface normal has no θ component, so the hoop stress never acts).
        """
        from skfem import BilinearForm, FacetBasis, LinearForm

        from rtdc_analysis.sim.solid import _ddot, _eye, _inv3, _det3, _mm, _t, full_gradient

        if not hasattr(self, "_facet_basis"):
            from skfem import ElementTriP2, ElementVector

            facets = self.mesh.boundaries["interface"]
            self._facet_basis = FacetBasis(self.mesh, self.basis.elem, facets=facets, intorder=4)
            self._facet_vector = FacetBasis(self.mesh, ElementVector(ElementTriP2()), facets=facets, intorder=4)
            self._facet_scalar = FacetBasis(self.mesh, ElementTriP2(), facets=facets, intorder=4)
        fb, fbv, fbs = self._facet_basis, self._facet_vector, self._facet_scalar
        geometry = self.material.geometry
        comps = self.material.components()
        sigma = np.zeros((3, 3) + fbs.X.shape[-1:])
        sig_q = np.zeros((3, 3, fbs.nelems, fbs.X.shape[-1]))
        for i in range(2):
            for j in range(2):
                nodal = np.zeros(fbs.N)
                nodal[self.interface_nodes] = stress_nodes[i, j]  # scalar P2 DOFs = mesh nodes
                sig_q[i, j] = np.asarray(fbs.interpolate(nodal))
        del sigma

        def state(x):
            w = fbv.interpolate(np.asarray(x)[self.iu])
            X = fbv.global_coordinates().value
            F = full_gradient(np.asarray(w), w.grad, X, geometry) + _eye(X.shape[1:])
            Fit = _t(_inv3(F))
            J = _det3(F)
            N = np.zeros((3,) + X.shape[1:])
            N[:2] = fbv.normals
            JFN = J * np.einsum("ij...,j...->i...", Fit, N)
            L = np.empty((2, len(comps)) + X.shape[1:])
            for b, (k, l) in enumerate(comps):
                G = np.zeros_like(F)
                G[k, l] = 1.0
                dJFit = J * (_ddot(Fit, G) * Fit - _mm(_mm(Fit, _t(G)), Fit))
                L[:, b] = np.einsum("ij...,j...->i...", sig_q, np.einsum("ij...,j...->i...", dJFit, N))[:2]
            return {"load": np.einsum("ij...,j...->i...", sig_q, JFN)[:2], "L": L}

        gc = self.material._gradient_components

        @LinearForm
        def load(v, q, w):
            return np.einsum("i...,i...->...", np.asarray(w["load"]), np.asarray(v)) * 2 * np.pi * w.x[1]

        @BilinearForm
        def load_tangent(du, dp, v, q, w):
            return np.einsum("i...,ib...,b...->...", np.asarray(v), np.asarray(w["L"]), gc(du, w.x)) * 2 * np.pi * w.x[1]

        def assemble(x):
            st = state(x)
            return load_tangent.assemble(fb, **st), load.assemble(fb, **st)

        return assemble

    def solve(self, interface_forces: np.ndarray, x0: Optional[np.ndarray] = None, *, tol: float = 1e-10,
              max_iter: int = 30, follower_stress_pa: Optional[np.ndarray] = None):
        """Equilibrium under the nodal forces (2, n_interface); returns the DOF vector.

        With ``follower_stress_pa`` (the fluid stress at the interface nodes,
        (2, 2, n_interface)), the traction σ_f·n is applied as a follower
        load on the current surface (Nanson's formula) plus the remaining dead
        part ``forces − follower(x0)``: identical loads at the configuration
        the fluid was solved on (x0), but the tangent then carries the load
        stiffness. Without it, fluid loads of the order of μ act as dead loads
        on a rotating surface and admit spurious (Rivlin-type) instabilities
        of the incompressible cell.
        """
        f = np.zeros(self.basis.N)
        f[self.node_dofs[:, self.interface_nodes]] = interface_forces
        x_full = (self.x if x0 is None else x0).copy()
        follower = None
        if follower_stress_pa is not None:
            follower = self._follower_traction(follower_stress_pa)
            f = f - follower(x_full)[1]

        def assemble(y):
            x_full[self.free] = y
            K, r = self.material.assemble(self.basis, x_full)
            r = r - f
            if follower is not None:
                Kl, fl = follower(x_full)
                K = K - Kl
                r = r - fl
            return K[self.free][:, self.free].tocsr(), r[self.free]

        y, hist, its = _newton_driver(assemble, x_full[self.free].copy(), self.blocks, name="solid Newton",
                                      tol=tol, max_iter=max_iter, linear_method=self.linear_method)
        x_full[self.free] = y
        self.newton_iterations.append(its)
        self.x = x_full
        return x_full, hist

    def node_displacement(self, x: Optional[np.ndarray] = None) -> np.ndarray:
        x = self.x if x is None else x
        return x[self.node_dofs]

    def interface_displacement(self, x: Optional[np.ndarray] = None) -> np.ndarray:
        return self.node_displacement(x)[:, self.interface_nodes]

    def volume_m3(self, x: Optional[np.ndarray] = None) -> float:
        return self.material.deformed_volume_m3(self.basis, self.x if x is None else x)


# -------------------------------------------------------------------------------------
# the coupled fixed point
# -------------------------------------------------------------------------------------
@dataclass
class FSIState:
    """A converged stationary state (SI units)."""

    velocity_m_s: float
    fluid_state: np.ndarray
    fluid_mesh: object
    fluid_basis: object
    solid_state: np.ndarray
    cell_mesh_deformed: object
    fluid_node_displacement: np.ndarray
    volume_m3: float
    reference_volume_m3: float
    history: list = field(default_factory=list)
    coupling_iterations: int = 0
    continuation_steps: list = field(default_factory=list)
    wall_time_s: float = 0.0


def solve_stationary_fsi(
    mesh,
    fluid: CoMovingFluid,
    cell: StationaryCell,
    motion: MeshMotion,
    *,
    emodulus_pa: float,
    u_mean_m_s: float,
    apparent_viscosity_pa_s: float,
    coupling_tol: float = 1e-4,
    max_coupling_iter: int = 40,
    min_wall_gap_fraction: float = 0.02,
    min_continuation_step: float = 1.0 / 32,
    progress: Optional[Callable[[str], None]] = None,
) -> FSIState:
    """Partitioned stationary fluid–cell solve with Aitken relaxation and stiffness continuation.

    ``mesh`` is the :class:`~rtdc_analysis.sim.cellmesh.CellChannelMesh`.
    Continuation: λ ∈ (0, 1], cell modulus E/λ; first try λ = 1; a failed
    step (inverted element, diverging Newton, coupling not converging) is
    retried from the last converged state with half the step, a converged one
    grows the step by 1.5; the solve stops with :class:`FSIError` when the
    step falls below ``min_continuation_step``.
    Coupling convergence: max |Δw_Γ| ≤ ``coupling_tol`` · max |w_Γ| (or
    ≤ 1e-12 m for a nearly rigid cell).
    """
    t0 = time.perf_counter()
    history: list = []
    base_material = cell.material
    a = mesh.radius_m
    R_channel = mesh.channel_radius_m
    n_if = mesh.fluid_interface_nodes.size
    ref_volume = cell.volume_m3(np.zeros(cell.basis.N))

    y = fluid.newtonian_start(u_mean_m_s, apparent_viscosity_pa_s)
    w_if = np.zeros((2, n_if))
    solid_x = np.zeros(cell.basis.N)
    converged_lam = 0.0
    step = 1.0
    steps_done = []
    last_result = None
    total_coupling = 0
    secant = None

    def log(msg):
        if progress is not None:
            progress(msg)

    while converged_lam < 1.0:
        lam = min(1.0, converged_lam + step)
        material = replace(base_material, emodulus_pa=emodulus_pa / lam)
        cell.with_material(material)
        try:
            result = _coupled_fixed_point(
                mesh, fluid, cell, motion, y, w_if.copy(), solid_x.copy(),
                tol=coupling_tol, max_iter=max_coupling_iter, history=history, lam=lam,
                min_gap=min_wall_gap_fraction * R_channel, a=a, secant=secant,
            )
        except FSIError as exc:
            history.append({"lambda": lam, "failed": exc.reason, "message": str(exc)})
            log(f"λ={lam:.3f} failed: {exc.reason}")
            if exc.reason == "cell touches wall" and lam == 1.0 and step == 1.0:
                pass
            step *= 0.5
            secant = None
            if step < min_continuation_step:
                cell.with_material(base_material)
                raise FSIError(
                    f"continuation stopped at λ = {converged_lam:.4f} (E/λ = {emodulus_pa / max(converged_lam, 1e-300):.4g} Pa) "
                    f"after the step fell below {min_continuation_step:g}; last failure: {exc}",
                    exc.reason, history, exc.residual_history,
                ) from exc
            continue
        y, w_if, solid_x = result["y"], result["w_if"], result["solid_x"]
        secant = result["secant"]
        total_coupling += result["iterations"]
        converged_lam = lam
        steps_done.append(lam)
        history.append({"lambda": lam, "converged": True, "iterations": result["iterations"]})
        last_result = result
        log(f"λ={lam:.3f} converged in {result['iterations']} coupling iterations, U={y[-1]:.5f} m/s")
        step = min(1.0, 1.5 * step)

    cell.with_material(base_material)
    r = last_result
    cell_def = _moved(mesh.cell, cell.node_displacement(solid_x))
    return FSIState(
        velocity_m_s=float(y[-1]),
        fluid_state=r["z"],
        fluid_mesh=r["fluid_mesh"],
        fluid_basis=r["fluid_basis"],
        solid_state=solid_x,
        cell_mesh_deformed=cell_def,
        fluid_node_displacement=r["fluid_disp"],
        volume_m3=cell.volume_m3(solid_x),
        reference_volume_m3=ref_volume,
        history=history,
        coupling_iterations=total_coupling,
        continuation_steps=steps_done,
        wall_time_s=time.perf_counter() - t0,
    )


def _coupled_fixed_point(mesh, fluid, cell, motion, y, w_if, solid_x, *, tol, max_iter, history, lam,
                         min_gap, a, secant=None):
    """One continuation step: IQN-ILS on the displacement of every cell node.

    The secant model (interface quasi-Newton with an inverse least-squares
    Jacobian, Degroote et al. 2009) works on the whole cell displacement, so
    the solid's start state always has the interface the fluid was solved
    on — the follower-pressure split in :meth:`StationaryCell.solve` is then
    consistent. It removes the slow mode of the plain fixed point: the
    channel's pressure gradient acts like a negative stiffness on the surface
    (a front that bulges forward meets lower pressure), comparable to the
    elastic stiffness μ/a for E ≈ 1 kPa.
    """
    relaxation0 = 0.5
    r_prev = w_tilde_prev = None
    # secant pairs kept from the previous continuation step (IQN-ILS with reuse): the
    # Jacobian of the fixed-point map changes slowly with the stiffness
    V, W = secant if secant is not None else ([], [])
    V_old = len(V)
    res_hist = []
    ref_jac = _jacobians(mesh.fluid)
    nd = cell.node_dofs
    w_all = solid_x[nd].copy()
    if_nodes = cell.interface_nodes
    for it in range(1, max_iter + 1):
        for _ in range(5):
            w_if = w_all[:, if_nodes]
            disp = motion.extend(w_if)
            fmesh = _moved(mesh.fluid, disp)
            if _orientation_kept(ref_jac, fmesh):
                break
            if w_tilde_prev is None:
                raise FSIError("the moved fluid mesh has an inverted element (the cell deforms too much "
                               "for the ALE mesh; refine or remesh)", "inverted fluid element", history, res_hist)
            # the secant step overshot: back off towards the last solid shape
            w_all = 0.5 * (w_all + w_tilde_prev.reshape(w_all.shape))
        else:
            raise FSIError("the moved fluid mesh has an inverted element (the cell deforms too much "
                           "for the ALE mesh; refine or remesh)", "inverted fluid element", history, res_hist)
        try:
            y, z, R, fbasis, fhist = fluid.solve(fmesh, y)
        except ConvergenceError as exc:
            raise FSIError(f"fluid Newton did not converge at λ = {lam:.4f}: {exc}", "fluid Newton diverged",
                           history, exc.residual_history) from exc
        forces = fluid.interface_forces(R)
        try:
            stress = fluid.interface_stress(z, fmesh)
        except Exception as exc:  # scikit-fem's isoparametric inverse map fails on distorted elements
            raise FSIError(f"λ = {lam:.4f}: the moved fluid mesh is too distorted at the cell surface ({exc})",
                           "inverted fluid element", history, res_hist) from exc
        x_start = solid_x.copy()
        x_start[nd] = w_all
        try:
            solid_x, shist = cell.solve(forces, x_start, follower_stress_pa=stress)
        except InvertedElementError as exc:
            raise FSIError(f"λ = {lam:.4f}: {exc}", "inverted cell element", history, res_hist) from exc
        except ConvergenceError as exc:
            raise FSIError(f"solid Newton did not converge at λ = {lam:.4f}: {exc}", "solid Newton diverged",
                           history, exc.residual_history) from exc
        w_new_all = solid_x[nd]
        w_new = w_new_all[:, if_nodes]
        r_surface = mesh.fluid.doflocs[1, mesh.fluid_interface_nodes] + w_new[1]
        gap = mesh.channel_radius_m - float(r_surface.max())
        if gap < min_gap:
            raise FSIError(f"λ = {lam:.4f}: the cell comes within {gap * 1e6:.3f} µm of the channel wall",
                           "cell touches wall", history, res_hist)
        r_if = w_new - w_if
        scale = max(float(np.abs(w_new).max()), 1e-300)
        rel = float(np.abs(r_if).max()) / scale
        res_hist.append(rel)
        history.append({
            "lambda": lam, "iteration": it, "coupling_residual": rel,
            "velocity_m_s": float(y[-1]), "fluid_newton": len(fhist) - 1, "solid_newton": len(shist) - 1,
        })
        if rel <= tol or float(np.abs(r_if).max()) <= 1e-13:
            disp = motion.extend(w_new)
            fmesh = _moved(mesh.fluid, disp)
            y, z, R, fbasis, _ = fluid.solve(fmesh, y)
            return {"y": y, "w_if": w_new, "solid_x": solid_x, "iterations": it, "z": z,
                    "fluid_mesh": fmesh, "fluid_basis": fbasis, "fluid_disp": disp, "secant": (V, W)}
        w_tilde = w_new_all.ravel()
        r_vec = (w_new_all - w_all).ravel()
        if r_prev is not None:
            V.insert(0, r_vec - r_prev)
            W.insert(0, w_tilde - w_tilde_prev)
            del V[30:], W[30:]
        if not V:
            w_next = w_all.ravel() + relaxation0 * r_vec
        else:
            c, *_ = np.linalg.lstsq(np.array(V).T, -r_vec, rcond=1e-8)
            w_next = w_tilde + np.array(W).T @ c
        if it >= 8 and rel > 10 * min(res_hist):
            break
        r_prev, w_tilde_prev = r_vec, w_tilde
        w_all = w_next.reshape(w_all.shape)
    raise FSIError(f"the fluid–cell coupling did not converge at λ = {lam:.4f} in {it} iterations",
                   "coupling did not converge", history, res_hist)


def interface_contour(mesh, node_displacement: np.ndarray, *, points_per_edge: int = 16) -> np.ndarray:
    """Meridian of the deformed cell, (n, 2) in metres from the rear (r = 0) to the front.

    Each interface edge of the quadratic cell mesh is the quadratic curve
    through its deformed end and midside nodes (exactly the isoparametric
    element boundary), sampled at ``points_per_edge`` points.
    """
    cell = mesh.cell
    facets = cell.boundaries["interface"]
    ends = cell.facets[:, facets]
    mids = cell.dofs.facet_dofs[0, facets]
    X = cell.doflocs
    x = X + node_displacement
    ang = np.arctan2(X[1], X[0])
    # orient each edge from larger to smaller polar angle (rear → front)
    swap = ang[ends[0]] < ang[ends[1]]
    start = np.where(swap, ends[1], ends[0])
    stop = np.where(swap, ends[0], ends[1])
    order = np.argsort(-ang[mids])
    start, stop, mids = start[order], stop[order], mids[order]
    s = np.linspace(0.0, 1.0, points_per_edge, endpoint=False)
    n0 = (1 - s) * (1 - 2 * s)
    n1 = s * (2 * s - 1)
    nm = 4 * s * (1 - s)
    pts = (x[:, start][:, :, None] * n0 + x[:, stop][:, :, None] * n1 + x[:, mids][:, :, None] * nm)
    pts = pts.transpose(1, 2, 0).reshape(-1, 2)
    last = x[:, stop[-1]][None, :]
    out = np.vstack([pts, last])
    out[0, 1] = 0.0
    out[-1, 1] = 0.0
    return out
