"""Fluid–cell coupling in the frame moving with the cell (seed §3.2.3–3.2.4, (3.14)–(3.17)).

Three sub-problems on one boundary-fitted mesh pair (:mod:`.cellmesh` for the
axisymmetric meridian plane, :mod:`.cellmesh3d` for the 3D quarter of the
square channel); the code is dimension-generic:

* :class:`MeshMotion` — the ALE extension: the cell's interface displacement
  is extended smoothly into the fluid by a Jacobian-stiffened vector Laplace
  problem on the *reference* fluid mesh (small elements near the cell are
  stiffer, so they move almost rigidly and keep their shape). Inlet, outlet
  and wall are fixed; on the axis (axisymmetric) and on the symmetry planes
  y = 0, z = 0 (3D) only the normal component is zero, so nodes slide along
  them.
* :class:`CoMovingFluid` — power-law Navier–Stokes or Stokes
  (:mod:`.fluid`, (3.1)–(3.4)) on the moved fluid mesh, in the frame of the
  cell. The cell is at rest there (a solid does not tank-tread), so u = 0 on
  Γ_c (3.14 with ∂ₜw = 0); the wall moves at −U and in- and outflow carry the
  developed channel profile (pipe or duct) minus U; u·n = 0 on the axis and
  on the symmetry planes (3.16). The cell velocity U is an unknown of the
  Newton system, closed by zero net axial force on the cell: the sum of the
  residuals of the axial momentum equations at the interface nodes — the
  consistent ("reaction") force on Γ_c, exact for the discrete solution —
  must vanish. The same residuals are the nodal forces that the fluid puts
  on the cell (3.15), so no traction recovery is needed.
* :class:`StationaryCell` — the neo-Hookean solid (:mod:`.solid`) on the
  undeformed cell, loaded by those nodal forces; w·n = 0 on the axis and the
  symmetry planes (3.17). The axial translation (the one rigid mode left) is
  removed by ∫ w_x dV = 0 with a Lagrange multiplier (``translation="mean"``,
  the default). Holding one node at the centre instead (``"centre"``, the
  first version) is a point constraint whose discrete stiffness vanishes
  under mesh refinement: with it the coupled problem had a spurious fold
  (the translation mode of the co-moving frame, nearly free, coupled to the
  load) and no stationary state for soft large cells (r = 6 µm below
  E ≈ 1006 Pa at mesh level 1; benchmarks/README.md, "3D square channel").

Two solvers couple them:

:func:`solve_stationary_monolithic` (the default of
:func:`solve_stationary_fsi`) — Newton on all unknowns at once (fluid u, p,
U; cell w, p_c, the translation multiplier; the fluid mesh displacement),
with the exact Jacobian including the *shape derivative* of the fluid
residual with respect to the mesh node positions
(:meth:`rtdc_analysis.sim.fluid.NavierStokesForms.assemble_shape_derivative`).
It converges quadratically and does not depend on how weakly or strongly
the cell and the fluid are coupled, which is what soft cells need: there the
channel's pressure gradient acts like a negative stiffness on the surface
that a partitioned iteration has to overcome.

``coupling="partitioned"`` — the first version: every sub-problem solved by
its own exact Newton method and a partitioned fixed point on the cell
displacement with IQN-ILS (interface quasi-Newton); kept for comparison.

Soft cells are reached by continuation in the stiffness, E/λ with λ → 1,
with step halving when a step fails. Every stop raises :class:`FSIError`
with a reason and the iteration history.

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
    "solve_stationary_monolithic",
    "node_dofs",
    "boundary_nodes",
    "slip_boundaries",
    "interface_contour",
    "COUPLINGS",
]

COUPLINGS = ("monolithic", "partitioned")
OUTER_BOUNDARIES = ("inlet", "outlet", "wall")


class FSIError(RuntimeError):
    """A coupled solve that stopped; ``reason`` is a short key, ``history`` the iteration log.

    Reasons: ``"inverted cell element"``, ``"inverted fluid element"``,
    ``"cell touches wall"``, ``"fluid Newton diverged"``,
    ``"solid Newton diverged"``, ``"coupling did not converge"``,
    ``"Newton diverged"`` (monolithic), ``"continuation step too small"``,
    ``"not enough memory"``.
    """

    def __init__(self, message: str, reason: str, history: Optional[list] = None,
                 residual_history: Optional[list] = None):
        self.reason = reason
        self.history = list(history or [])
        self.residual_history = list(residual_history or [])
        #: a stopped stationary continuation: the last converged state (:class:`FSIState`) and the
        #: Young's modulus [Pa] it belongs to (E/λ); the scene drivers turn it into ``partial``
        self.partial_state = None
        self.partial_emodulus_pa = None
        self.partial = None
        hist = ", ".join(f"{r:.2e}" for r in self.residual_history)
        super().__init__(f"{message} [{reason}]" + (f"; residual history: [{hist}]" if hist else ""))

    def attach_partial(self, build: Callable) -> None:
        """Set ``partial`` = ``build(state, (E reached [Pa], reason, message))`` when the stopped
        continuation has a last converged state (a scene driver's result builder)."""
        if self.partial_state is not None:
            self.partial = build(self.partial_state, (self.partial_emodulus_pa, self.reason, str(self)))


# -------------------------------------------------------------------------------------
# dimension-generic bookkeeping
# -------------------------------------------------------------------------------------
def _dim(mesh) -> int:
    return int(mesh.doflocs.shape[0])


def _p2_p1(mesh):
    """(scalar P2 element, P1 element) classes for a triangle or tetrahedron mesh."""
    from skfem import ElementTetP1, ElementTetP2, ElementTriP1, ElementTriP2

    return (ElementTetP2, ElementTetP1) if _dim(mesh) == 3 else (ElementTriP2, ElementTriP1)


def node_dofs(vector_basis) -> np.ndarray:
    """(d, n_nodes) DOF indices of a vector P2 basis on a MeshTri2/MeshTet2, columns = mesh nodes.

    The P2 nodes of a quadratic scikit-fem mesh are its vertices followed by
    one midside node per edge (the facets of a triangle mesh, the edges of a
    tetrahedral one), the same order scikit-fem numbers the P2 DOFs.
    """
    parts = [vector_basis.nodal_dofs]
    for extra in (vector_basis.edge_dofs, vector_basis.facet_dofs):
        if extra.size:
            parts.append(extra)
    return np.hstack(parts)


def boundary_nodes(mesh, name: str) -> np.ndarray:
    """P2 node indices (vertices and midside nodes) on the named boundary of a quadratic mesh."""
    facets = mesh.boundaries[name]
    if _dim(mesh) == 3:
        mids = mesh.nvertices + mesh.f2e[:, facets]
    else:
        mids = mesh.dofs.facet_dofs[:, facets]
    return np.unique(np.concatenate([mesh.facets[:, facets].ravel(), np.asarray(mids).ravel()])).astype(np.int64)


def slip_boundaries(mesh) -> dict:
    """{boundary name: normal component} of the boundaries with u·n = 0 and w·n = 0 (3.16)–(3.17).

    Axisymmetric meridian plane: the axis r = 0 (component 1). 3D quarter
    duct: the symmetry planes y = 0 (component 1) and z = 0 (component 2).
    """
    candidates = {"symmetry_y": 1, "symmetry_z": 2} if _dim(mesh) == 3 else {"axis": 1}
    return {name: comp for name, comp in candidates.items() if name in mesh.boundaries}


def _moved(mesh, node_displacement):
    return replace(mesh, doflocs=np.ascontiguousarray(mesh.doflocs + node_displacement))


def _jacobians(mesh) -> np.ndarray:
    """det(dx/dξ) at the quadrature points, (nelems, nqp); the sign is the element orientation."""
    from skfem import Basis

    b = Basis(mesh, _p2_p1(mesh)[1](), intorder=4)
    return b.mapping.detDF(b.X)


def _orientation_kept(reference_jacobians: np.ndarray, mesh) -> bool:
    """True when no element of the moved mesh turned inside out (or degenerated)."""
    return bool(np.min(_jacobians(mesh) * np.sign(reference_jacobians[:, :1])) > 0.0)


def _worst_element_location(reference_jacobians: np.ndarray, mesh) -> str:
    """Where the most inverted element of a moved mesh is: its centroid [µm], for error messages."""
    signed = np.min(_jacobians(mesh) * np.sign(reference_jacobians[:, :1]), axis=1)
    worst = int(np.argmin(signed))
    centre = mesh.doflocs[:, mesh.t[:, worst]].mean(axis=1) * 1e6
    return "(centroid at " + ", ".join(f"{c:.2f}" for c in centre) + " µm)"


def _wall_gap_m(mesh, surface_positions: np.ndarray) -> float:
    """Smallest distance [m] of the deformed cell surface (d, n) to the channel wall."""
    if getattr(mesh, "geometry", "axisymmetric") == "square3d":
        return float(min(mesh.channel_half_width_m - surface_positions[1].max(),
                         mesh.channel_half_height_m - surface_positions[2].max()))
    return float(mesh.channel_radius_m - surface_positions[1].max())


# -------------------------------------------------------------------------------------
# ALE mesh motion
# -------------------------------------------------------------------------------------
class MeshMotion:
    """Jacobian-stiffened harmonic extension of the interface displacement (ALE).

    Dirichlet data: the given displacement on Γ_c, zero on inlet, outlet and
    wall; on the axis / symmetry planes only the normal component is zero
    (nodes slide along them). ``K`` is the (scalar, per component) stiffness
    matrix, ``fixed[k]``/``free[k]`` the node sets of component k; the
    factorisations for :meth:`extend` are built on first use.
    """

    #: element stiffness ∝ (largest element / element)^exponent: small elements near Γ_c move rigidly
    stiffening_exponent = 1.5

    def __init__(self, fluid_mesh, interface_nodes: np.ndarray, linear_method: str = "auto"):
        from skfem import Basis, BilinearForm, asm
        from skfem.helpers import dot, grad

        self.mesh = fluid_mesh
        self.interface_nodes = np.asarray(interface_nodes)
        self.linear_method = linear_method
        d = _dim(fluid_mesh)
        self.dim = d
        basis = Basis(fluid_mesh, _p2_p1(fluid_mesh)[0](), intorder=4)
        area = np.sum(basis.dx, axis=1)
        stiffening = np.broadcast_to(((area.max() / area) ** self.stiffening_exponent)[:, None],
                                     basis.dx.shape).copy()

        @BilinearForm
        def laplace(u, v, w):
            return w["k"] * dot(grad(u), grad(v))

        K = asm(laplace, basis, k=stiffening).tocsr()
        n = basis.N
        if n != fluid_mesh.doflocs.shape[1]:
            raise RuntimeError("mesh motion expects a quadratic mesh with P2 nodes = DOFs")
        self.K = K
        outer = np.unique(np.concatenate([boundary_nodes(fluid_mesh, b) for b in OUTER_BOUNDARIES
                                          if b in fluid_mesh.boundaries]))
        base = np.union1d(outer, self.interface_nodes)
        slip = slip_boundaries(fluid_mesh)
        self.fixed, self.free = [], []
        for comp in range(d):
            fixed = base
            for name, c in slip.items():
                if c == comp:
                    fixed = np.union1d(fixed, boundary_nodes(fluid_mesh, name))
            self.fixed.append(fixed)
            self.free.append(np.setdiff1d(np.arange(n), fixed))
        self._parts = None

    def _factorised(self):
        if self._parts is None:
            self._parts = []
            for free, fixed in zip(self.free, self.fixed):
                self._parts.append((free, fixed, factorize(self.K[free][:, free], self.linear_method),
                                    self.K[free][:, fixed]))
        return self._parts

    def extend(self, interface_displacement: np.ndarray) -> np.ndarray:
        """(d, n_nodes) displacement of every fluid node for a (d, n_interface) interface displacement."""
        d = np.asarray(interface_displacement, dtype=float)
        n = self.mesh.doflocs.shape[1]
        out = np.zeros((self.dim, n))
        for comp, (free, fixed, fac, K_fb) in enumerate(self._factorised()):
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
    different units, e.g. velocities and pressures), or when the residual
    has dropped to round-off (10⁻¹³ of the first). A step that increases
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
    if hist[0] == 0.0:
        return y, hist, 0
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
            if hist[-1] <= 1e-13 * hist[0]:
                return y, hist, it - 1  # converged to round-off: no step can reduce the residual
            hist.append(r_norm)
            raise ConvergenceError(f"{name}: the line search could not reduce the residual in iteration {it}", hist)
        rel = max(
            float(alpha * np.linalg.norm(dy[b]) / max(np.linalg.norm(y_try[b]), 1e-300)) for b in blocks if b.size
        )
        y, A, r = y_try, A_try, r_try
        hist.append(r_norm)
        if (rel <= tol and alpha == 1.0) or r_norm <= 1e-13 * hist[0]:
            return y, hist, it
    raise ConvergenceError(f"{name}: not converged after {max_iter} iterations", hist)


class CoMovingFluid:
    """Power-law (Navier–)Stokes around the resting cell, with the cell velocity U unknown.

    Parameters
    ----------
    mesh
        The reference fluid mesh (metres): :class:`skfem.MeshTri2` with
        boundaries inlet/outlet/wall/axis/interface (axisymmetric) or
        :class:`skfem.MeshTet2` with inlet/outlet/wall/symmetry_y/symmetry_z/
        interface (3D quarter duct).
    forms
        :class:`rtdc_analysis.sim.fluid.NavierStokesForms` (``"axisymmetric"``
        or ``"cartesian"``).
    profile
        Developed lab-frame axial velocity [m/s] at in- and outflow: a
        callable of r [m] (axisymmetric) or of (y, z) [m] (3D).
    """

    def __init__(self, mesh, forms, profile: Callable, *, interface_nodes: np.ndarray,
                 pressure_reference_point=(0.0, None), linear_method: str = "auto", intorder: int = 4):
        from rtdc_analysis.sim.fluid import taylor_hood_basis

        self.reference_mesh = mesh
        self.forms = forms
        self.linear_method = linear_method
        self.intorder = intorder
        self.dim = _dim(mesh)
        if (self.dim == 2) != (forms.geometry == "axisymmetric"):
            raise ValueError(f"a {self.dim}D fluid mesh needs {'axisymmetric' if self.dim == 2 else 'cartesian'} "
                             f"forms, got {forms.geometry!r}")
        basis = taylor_hood_basis(mesh, intorder=intorder)
        iu, ip = basis.split_indices()
        ub, pb = basis.split_bases()
        self.iu, self.ip = iu, ip
        self.velocity_element, self.pressure_element = basis.elem.elems
        nd = iu[node_dofs(ub)]  # (d, n_nodes) composite indices
        self.node_dofs = nd
        self.N = basis.N
        p_nodes = ip[pb.nodal_dofs[0]]

        inflow = np.union1d(boundary_nodes(mesh, "inlet"), boundary_nodes(mesh, "outlet"))
        wall = boundary_nodes(mesh, "wall")
        interface = np.asarray(interface_nodes)
        outer = np.setdiff1d(np.union1d(inflow, wall), interface)
        slip = [nd[c, boundary_nodes(mesh, name)] for name, c in slip_boundaries(mesh).items()]
        dirichlet = np.unique(np.concatenate([nd[:, outer].ravel(), nd[:, interface].ravel()] + slip))
        # pressure level: zero at the wall above the cell centre (any point would do)
        x_ref = pressure_reference_point[0]
        target = np.zeros(self.dim)
        target[0] = x_ref
        target[1] = float(mesh.doflocs[1].max())
        vert = mesh.doflocs[:, : mesh.nvertices]
        self.pressure_pin = int(p_nodes[np.argmin(np.sum((vert - target[:, None]) ** 2, axis=0))])
        fixed = np.union1d(dirichlet, [self.pressure_pin])
        self.free = np.setdiff1d(np.arange(self.N), fixed)
        # z = E y_free + U psi + g0
        g0 = np.zeros(self.N)
        self.profile = profile
        g0[nd[0, inflow]] = self._profile_at(mesh.doflocs[:, inflow])
        g0[nd[:, interface].ravel()] = 0.0
        self.g0 = g0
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

    def _profile_at(self, X: np.ndarray) -> np.ndarray:
        """Developed lab-frame axial velocity at the points X (d, n) [m]."""
        if self.dim == 2:
            return np.asarray(self.profile(X[1]), dtype=float)
        return np.asarray(self.profile(X[1], X[2]), dtype=float)

    def full_state(self, y: np.ndarray) -> np.ndarray:
        return self.T @ y + self.g0

    def basis_on(self, mesh):
        from rtdc_analysis.sim.fluid import taylor_hood_basis

        return taylor_hood_basis(mesh, intorder=self.intorder)

    def initial_guess(self, u_mean_m_s: float) -> np.ndarray:
        """Developed flow seen from a cell moving at U = 1.2·u_mean (a typical centred-cell speed)."""
        U0 = 1.2 * u_mean_m_s
        z = np.zeros(self.N)
        z[self.node_dofs[0]] = self._profile_at(self.reference_mesh.doflocs) - U0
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
                                      self.forms.geometry, inertia=False)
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
        """Fluid Cauchy stress σ = −pI + 2η(γ̇)S (3.2) at the interface nodes, (d, d, n_interface) [Pa].

        L2 projection onto the quadratic trace space of Γ_c of the stress at
        the facet quadrature points (the velocity gradient is discontinuous
        between elements; the projection is the smooth surface field).
        """
        from skfem import BilinearForm, FacetBasis, LinearForm
        import scipy.sparse.linalg as spla

        from rtdc_analysis.sim.fluid import shear_rate_squared_s2

        d = self.dim
        facets = mesh.boundaries["interface"]
        ub = FacetBasis(mesh, self.velocity_element, facets=facets, intorder=4)
        pb = FacetBasis(mesh, self.pressure_element, facets=facets, intorder=4)
        sb = FacetBasis(mesh, _p2_p1(mesh)[0](), facets=facets, intorder=4)
        u = ub.interpolate(z[self.iu])
        p = np.asarray(pb.interpolate(z[self.ip]))
        X = ub.global_coordinates().value
        hoop = np.asarray(u)[1] / X[1] if d == 2 else None
        g = shear_rate_squared_s2(u.grad, hoop)
        eta = self.forms.fluid.viscosity_pa_s(g)
        S = 0.5 * (u.grad + np.swapaxes(u.grad, 0, 1))
        sigma = 2.0 * eta * S
        for i in range(d):
            sigma[i, i] -= p

        @BilinearForm
        def mass(a, b, w):
            return a * b

        @LinearForm
        def rhs(b, w):
            return np.asarray(w["s"]) * b

        nodes = self.interface_nodes
        M = mass.assemble(sb).tocsr()[nodes][:, nodes].tocsc()
        lu = spla.splu(M)
        out = np.empty((d, d, nodes.size))
        for i in range(d):
            for j in range(d):
                out[i, j] = lu.solve(rhs.assemble(sb, s=sigma[i, j])[nodes])
        return out

    def interface_forces(self, R: np.ndarray) -> np.ndarray:
        """(d, n_interface) nodal forces [N, per 2π·r weight included] of the fluid on the cell."""
        return -R[self.node_dofs[:, self.interface_nodes]]


# -------------------------------------------------------------------------------------
# the cell
# -------------------------------------------------------------------------------------
TRANSLATIONS = ("mean", "centre")


class StationaryCell:
    """The cell under nodal loads on Γ_c, with w·n = 0 on the axis / symmetry planes.

    ``translation``: how the axial rigid translation is removed —
    ``"mean"`` (default): ∫ w_x dV = 0 with a Lagrange multiplier (a load
    with a net axial force is then balanced by a uniform body force, which
    stays bounded under mesh refinement); ``"centre"``: the axial
    displacement of ``centre_node`` is held (the first version; see the
    module docstring for why it fails for soft cells).
    """

    def __init__(self, mesh, material: NeoHookeanKelvinVoigt, *, interface_nodes, centre_node,
                 linear_method: str = "auto", intorder: int = 4, translation: str = "mean"):
        from skfem import Basis, ElementVector, LinearForm, asm

        if translation not in TRANSLATIONS:
            raise ValueError(f"translation must be one of {TRANSLATIONS}, got {translation!r}")
        P2, P1 = _p2_p1(mesh)
        self.mesh = mesh
        self.dim = _dim(mesh)
        self.material = material
        self.linear_method = linear_method
        self.translation = translation
        self.basis = Basis(mesh, ElementVector(P2()) * P1(), intorder=intorder)
        iu, ip = self.basis.split_indices()
        ub = self.basis.split_bases()[0]
        self.iu, self.ip = iu, ip
        nd = iu[node_dofs(ub)]
        self.node_dofs = nd
        fixed = np.unique(np.concatenate([nd[c, boundary_nodes(mesh, name)]
                                          for name, c in slip_boundaries(mesh).items()]))
        if translation == "centre":
            fixed = np.union1d(fixed, [nd[0, centre_node]])
        self.fixed = fixed
        self.free = np.setdiff1d(np.arange(self.basis.N), fixed)
        self.interface_nodes = np.asarray(interface_nodes)
        free_u = np.isin(self.free, iu)
        self.blocks = [np.flatnonzero(free_u), np.flatnonzero(~free_u)]
        weight_axi = material.geometry == "axisymmetric"

        @LinearForm
        def axial(v, q, w):
            return v[0] * (2.0 * np.pi * w.x[1] if weight_axi else 1.0)

        # ∫ φ_x dV: the constraint row and the direction of the balancing body force
        self.translation_vector = asm(axial, self.basis) if translation == "mean" else None
        self.x = np.zeros(self.basis.N)
        self.newton_iterations = []

    def with_material(self, material: NeoHookeanKelvinVoigt) -> "StationaryCell":
        self.material = material
        return self

    def _scaled_translation(self, K):
        """The constraint vector on the free DOFs, scaled to the size of the stiffness entries."""
        c = self.translation_vector[self.free]
        k = float(np.abs(K.diagonal()[self.iu]).mean())
        return c * (k / float(np.abs(c).max()))

    def _follower_traction(self, stress_nodes: np.ndarray):
        """Forms of the load ∫ σ_f J F⁻ᵀN·v dA₀ (Nanson) of a fluid stress frozen on the material surface.

        ``stress_nodes`` (d, d, n_interface): the fluid Cauchy stress at the
        interface nodes (axisymmetric: the in-plane part; σ_xθ = σ_rθ = 0 and
        the surface normal has no θ component, so the hoop stress never acts).
        """
        from skfem import BilinearForm, ElementVector, FacetBasis, LinearForm

        from rtdc_analysis.sim.tensors import ddot as _ddot, det3 as _det3, eye3 as _eye, inv3 as _inv3, matmul as _mm, transpose as _t, full_gradient

        d = self.dim
        if not hasattr(self, "_facet_basis"):
            P2 = _p2_p1(self.mesh)[0]
            facets = self.mesh.boundaries["interface"]
            self._facet_basis = FacetBasis(self.mesh, self.basis.elem, facets=facets, intorder=4)
            self._facet_vector = FacetBasis(self.mesh, ElementVector(P2()), facets=facets, intorder=4)
            self._facet_scalar = FacetBasis(self.mesh, P2(), facets=facets, intorder=4)
        fb, fbv, fbs = self._facet_basis, self._facet_vector, self._facet_scalar
        geometry = self.material.geometry
        axi = geometry == "axisymmetric"
        comps = self.material.components()
        sig_q = np.zeros((3, 3, fbs.nelems, fbs.X.shape[-1]))
        for i in range(d):
            for j in range(d):
                nodal = np.zeros(fbs.N)
                nodal[self.interface_nodes] = stress_nodes[i, j]  # scalar P2 DOFs = mesh nodes
                sig_q[i, j] = np.asarray(fbs.interpolate(nodal))

        def state(x):
            w = fbv.interpolate(np.asarray(x)[self.iu])
            X = fbv.global_coordinates().value
            F = full_gradient(np.asarray(w), w.grad, X, geometry) + _eye(X.shape[1:])
            Fit = _t(_inv3(F))
            J = _det3(F)
            N = np.zeros((3,) + X.shape[1:])
            N[:d] = fbv.normals
            JFN = J * np.einsum("ij...,j...->i...", Fit, N)
            L = np.empty((d, len(comps)) + X.shape[1:])
            for b, (k, l) in enumerate(comps):
                G = np.zeros_like(F)
                G[k, l] = 1.0
                dJFit = J * (_ddot(Fit, G) * Fit - _mm(_mm(Fit, _t(G)), Fit))
                L[:, b] = np.einsum("ij...,j...->i...", sig_q, np.einsum("ij...,j...->i...", dJFit, N))[:d]
            return {"load": np.einsum("ij...,j...->i...", sig_q, JFN)[:d], "L": L}

        gc = self.material._gradient_components

        def weight(x):
            return 2 * np.pi * x[1] if axi else 1.0

        @LinearForm
        def load(v, q, w):
            return np.einsum("i...,i...->...", np.asarray(w["load"]), np.asarray(v)) * weight(w.x)

        @BilinearForm
        def load_tangent(du, dp, v, q, w):
            return np.einsum("i...,ib...,b...->...", np.asarray(v), np.asarray(w["L"]), gc(du, w.x)) * weight(w.x)

        def assemble(x):
            st = state(x)
            return load_tangent.assemble(fb, **st), load.assemble(fb, **st)

        return assemble

    def solve(self, interface_forces: np.ndarray, x0: Optional[np.ndarray] = None, *, tol: float = 1e-10,
              max_iter: int = 30, follower_stress_pa: Optional[np.ndarray] = None):
        """Equilibrium under the nodal forces (d, n_interface); returns the DOF vector.

        With ``follower_stress_pa`` (the fluid stress at the interface nodes,
        (d, d, n_interface)), the traction σ_f·n is applied as a follower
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
        mean = self.translation == "mean"
        cs = None
        if mean:
            cs = self._scaled_translation(self.material.assemble(self.basis, x_full)[0])

        def assemble(y):
            x_full[self.free] = y[:-1] if mean else y
            K, r = self.material.assemble(self.basis, x_full)
            r = r - f
            if follower is not None:
                Kl, fl = follower(x_full)
                K = K - Kl
                r = r - fl
            Kf = K[self.free][:, self.free].tocsr()
            if not mean:
                return Kf, r[self.free]
            A = sp.bmat([[Kf, sp.csr_matrix(cs[:, None])], [sp.csr_matrix(cs[None, :]), None]]).tocsr()
            return A, np.concatenate([r[self.free] + cs * y[-1], [cs @ y[:-1]]])

        y0 = x_full[self.free].copy()
        if mean:
            y0 = np.concatenate([y0, [0.0]])
        y, hist, its = _newton_driver(assemble, y0, self.blocks, name="solid Newton",
                                      tol=tol, max_iter=max_iter, linear_method=self.linear_method)
        x_full[self.free] = y[:-1] if mean else y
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
# the coupled stationary state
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
    linear_solves: list = field(default_factory=list)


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
    coupling: str = "monolithic",
    **monolithic_kwargs,
) -> FSIState:
    """Stationary fluid–cell state with stiffness continuation (monolithic Newton or partitioned IQN-ILS).

    ``mesh`` is the :class:`~rtdc_analysis.sim.cellmesh.CellChannelMesh`.
    Continuation: λ ∈ (0, 1], cell modulus E/λ; first try λ = 1; a failed
    step (inverted element, diverging Newton, coupling not converging) is
    retried from the last converged state with half the step, a converged one
    grows the step by 1.5; the solve stops with :class:`FSIError` when the
    step falls below ``min_continuation_step``.

    ``coupling="monolithic"`` (default): :func:`solve_stationary_monolithic`
    (``max_coupling_iter`` bounds its Newton iterations per step; further
    keywords go to it). ``coupling="partitioned"``: the fixed point of the
    first version; convergence: max |Δw_Γ| ≤ ``coupling_tol`` · max |w_Γ|
    (or ≤ 1e-12 m for a nearly rigid cell).
    """
    if coupling not in COUPLINGS:
        raise ValueError(f"coupling must be one of {COUPLINGS}, got {coupling!r}")
    if coupling == "monolithic":
        return solve_stationary_monolithic(
            mesh, fluid, cell, motion, emodulus_pa=emodulus_pa, u_mean_m_s=u_mean_m_s,
            apparent_viscosity_pa_s=apparent_viscosity_pa_s, max_newton_iter=max_coupling_iter,
            min_wall_gap_fraction=min_wall_gap_fraction, min_continuation_step=min_continuation_step,
            progress=progress, **monolithic_kwargs)
    if monolithic_kwargs:
        raise TypeError(f"unexpected keywords for the partitioned coupling: {sorted(monolithic_kwargs)}")
    t0 = time.perf_counter()
    history: list = []
    base_material = cell.material
    a = mesh.radius_m
    R_channel = mesh.channel_radius_m
    n_if = mesh.fluid_interface_nodes.size
    ref_volume = cell.volume_m3(np.zeros(cell.basis.N))

    y = fluid.newtonian_start(u_mean_m_s, apparent_viscosity_pa_s)
    w_if = np.zeros((fluid.dim, n_if))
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
        gap = _wall_gap_m(mesh, mesh.fluid.doflocs[:, mesh.fluid_interface_nodes] + w_new)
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


# -------------------------------------------------------------------------------------
# monolithic Newton with the shape derivative
# -------------------------------------------------------------------------------------
class _MonolithicSystem:
    """Index maps and assembly of the coupled residual and its exact Jacobian.

    Unknowns, in this order: the fluid's reduced vector y (free velocity and
    pressure DOFs, then U), the cell's free DOFs, the translation multiplier
    (``translation="mean"``), and per component k the free fluid-mesh
    displacements D_k (the interface values of D are the cell's displacement,
    the outer boundary's are zero). Equations: the fluid's free rows and the
    force balance; the cell's free rows with the fluid's interface residuals
    added (3.15, consistent nodal forces); ∫ w_x dV = 0; the mesh motion's
    free rows.
    """

    def __init__(self, mesh, fluid: CoMovingFluid, cell: StationaryCell, motion: MeshMotion):
        self.mesh, self.fluid, self.cell, self.motion = mesh, fluid, cell, motion
        d = fluid.dim
        self.dim = d
        self.n_nodes = n = mesh.fluid.doflocs.shape[1]
        self.n_y = fluid.T.shape[1]
        self.n_s = cell.free.size
        self.n_lam = 1 if cell.translation == "mean" else 0
        self.n_D = [f.size for f in motion.free]
        self.offsets = np.cumsum([0, self.n_y, self.n_s, self.n_lam] + self.n_D)
        self.size = int(self.offsets[-1])
        s_pos = -np.ones(cell.basis.N, dtype=np.int64)
        s_pos[cell.free] = np.arange(self.n_s)
        self.solid_position = s_pos
        f_if, c_if = mesh.fluid_interface_nodes, mesh.cell_interface_nodes
        # solid free index of each interface (component, node), -1 where fixed (axis / symmetry)
        sol_if = s_pos[cell.node_dofs[:, c_if]]  # (d, n_if)
        self.solid_if = sol_if
        keep = sol_if >= 0
        comp_idx = np.broadcast_to(np.arange(d)[:, None], sol_if.shape)
        # C_Γ: cell free DOFs -> mesh node coordinates (k·n + node)
        self.C_gamma = sp.csr_matrix((np.ones(keep.sum()), ((comp_idx * n + f_if[None, :])[keep], sol_if[keep])),
                                     shape=(d * n, self.n_s))
        rows, cols = [], []
        for k in range(d):
            rows.append(k * n + motion.free[k])
        self.C_mesh = sp.csr_matrix((np.ones(sum(self.n_D)), (np.concatenate(rows), np.arange(sum(self.n_D)))),
                                    shape=(d * n, sum(self.n_D)))
        # P: fluid residual rows at the interface -> cell free rows
        f_rows = fluid.node_dofs[:, f_if]
        self.P = sp.csr_matrix((np.ones(keep.sum()), (sol_if[keep], f_rows[keep])), shape=(self.n_s, fluid.N))
        self.K_rows = [motion.K[motion.free[k]] for k in range(d)]
        self.K_free = sp.block_diag([motion.K[motion.free[k]][:, motion.free[k]] for k in range(d)]).tocsr()
        self.K_gamma = sp.vstack([self.K_rows[k] @ self.C_gamma[k * n:(k + 1) * n] for k in range(d)]).tocsr()
        self.ref_jacobians = _jacobians(mesh.fluid)
        self.translation = None
        self.n_cell_nodes = cell.mesh.doflocs.shape[1]
        # cell DOFs at which the fluid mesh is undisplaced (non-zero after a remeshing)
        self.solid_reference = np.zeros(self.n_s)

    def split(self, Y):
        o = self.offsets
        y = Y[o[0]:o[1]]
        xs = Y[o[1]:o[2]]
        lam = Y[o[2]:o[3]]
        D = [Y[o[3 + k]:o[4 + k]] for k in range(self.dim)]
        return y, xs, lam, D

    def solid_state(self, xs):
        x = np.zeros(self.cell.basis.N)
        x[self.cell.free] = xs
        return x

    def mesh_displacement(self, xs, D):
        """(d, n_nodes) fluid-node displacement: free entries D, interface = the cell's, zero elsewhere."""
        flat = self.C_gamma @ (xs - self.solid_reference) + self.C_mesh @ np.concatenate(D)
        return flat.reshape(self.dim, self.n_nodes)

    def evaluate(self, Y, *, jacobian: bool = True):
        """Residual (and Jacobian) at Y; raises InvertedElementError for an inverted fluid or cell element."""
        fluid, cell = self.fluid, self.cell
        y, xs, lam, D = self.split(Y)
        disp = self.mesh_displacement(xs, D)
        fmesh = _moved(self.mesh.fluid, disp)
        if not _orientation_kept(self.ref_jacobians, fmesh):
            raise InvertedElementError(f"inverted fluid element {_worst_element_location(self.ref_jacobians, fmesh)}")
        basis = fluid.basis_on(fmesh)
        z = fluid.full_state(y)
        x = self.solid_state(xs)
        if jacobian:
            Jf, Rf = fluid.forms.assemble(basis, z)
            Jx = fluid.forms.assemble_shape_derivative(basis, z)
            Ks, Rs = cell.material.assemble(cell.basis, x)
        else:
            Rf = fluid.forms.assemble_residual(basis, z)
            Rs = cell.material.assemble_residual(cell.basis, x)
        D_all = np.concatenate(D)
        F = [fluid.rows @ Rf, Rs[cell.free] + self.P @ Rf]
        if self.n_lam:
            if self.translation is None:
                K0 = Ks if jacobian else cell.material.assemble(cell.basis, x)[0]
                self.translation = cell._scaled_translation(K0)
            cs = self.translation
            F[1] = F[1] + cs * lam[0]
            F.append(np.array([cs @ xs]))
        F.append(self.K_free @ D_all + self.K_gamma @ (xs - self.solid_reference))
        R = np.concatenate(F)
        state = {"z": z, "x": x, "fluid_mesh": fmesh, "fluid_basis": basis, "disp": disp, "Rf": Rf}
        if not jacobian:
            return R, None, state
        JfT = (Jf @ fluid.T).tocsr()
        JxG = (Jx @ self.C_gamma).tocsr()
        JxM = (Jx @ self.C_mesh).tocsr()
        Kss = Ks[cell.free][:, cell.free]
        lam_col = sp.csr_matrix(self.translation[:, None]) if self.n_lam else None
        blocks = [
            [fluid.rows @ JfT, fluid.rows @ JxG] + ([None] if self.n_lam else []) + [fluid.rows @ JxM],
            [self.P @ JfT, Kss + self.P @ JxG] + ([lam_col] if self.n_lam else []) + [self.P @ JxM],
        ]
        if self.n_lam:
            blocks.append([None, sp.csr_matrix(self.translation[None, :]), None, None])
        blocks.append([None, self.K_gamma] + ([None] if self.n_lam else []) + [self.K_free])
        A = sp.bmat(blocks, format="csr")
        return R, A, state

    def blocks(self):
        """Index groups for the relative-step test: fluid velocity, pressure, U, cell w, cell p, mesh."""
        o = self.offsets
        fl = self.fluid.blocks
        cb = self.cell.blocks
        out = [fl[0], fl[1], fl[2], o[1] + cb[0], o[1] + cb[1]]
        out.append(np.arange(o[3], o[-1]))
        return [b for b in out if b.size]


def _equilibrated(A):
    """Row and column scalings r, c with max |r_i A_ij c_j| = 1 per row and column (one Ruiz pass)."""
    A = sp.csr_matrix(A)
    row_max = np.maximum(abs(A).max(axis=1).toarray().ravel(), 1e-300)
    r = 1.0 / row_max
    col_max = np.maximum(abs(sp.diags(r) @ A).max(axis=0).toarray().ravel(), 1e-300)
    return r, 1.0 / col_max


def _available_memory_bytes() -> Optional[int]:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        return None
    return None


def _check_memory(A, method: str, memory_limit_bytes: Optional[float], history, dim: int):
    """Estimated bytes of a direct factorisation of ``A``; FSIError if that would not fit.

    PARDISO: its own analysis phase (reordering and symbolic factorisation,
    a fraction of the cost of the factorisation) reports the memory the
    numerical factorisation will take. SuperLU: the fill measured on our
    systems (≈ 12 entries of L+U per matrix entry in 2D, ≈ 25·(n/10⁵)^⅓ in
    3D), 16 bytes per entry. The limit is ``memory_limit_bytes`` or 90 % of
    the memory available now (/proc/meminfo).
    """
    from rtdc_analysis.sim.solvers import _resolve

    resolved = _resolve(method, A.shape[0], A.nnz)
    need = None
    if resolved == "pardiso":
        need = _pardiso_memory_bytes(A)
    if need is None:
        fill = 12.0 if dim == 2 else 25.0 * max(1.0, (A.shape[0] / 1e5) ** (1.0 / 3.0))
        need = 16.0 * fill * A.nnz
    avail = memory_limit_bytes
    if avail is None:
        m = _available_memory_bytes()
        avail = None if m is None else 0.9 * m
    if avail is not None and need > avail:
        raise FSIError(
            f"the coupled system ({A.shape[0]:,} unknowns, {A.nnz:,} entries) needs about {need / 2**30:.1f} GiB "
            f"for a direct factorisation ({resolved}), more than the {avail / 2**30:.1f} GiB available; use a "
            "coarser mesh_level or a machine with more memory", "not enough memory", history)
    return float(need)


def _pardiso_memory_bytes(A) -> Optional[float]:
    """PARDISO's estimate of its peak memory [bytes] for factorising ``A`` (analysis phase only)."""
    try:
        from pypardiso import PyPardisoSolver
    except ImportError:  # pragma: no cover
        return None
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


def _monolithic_newton(system: "_MonolithicSystem", Y: np.ndarray, *, lam: float, tol: float, max_iter: int,
                       method: str, memory_limit_bytes: Optional[float], history: list, linear_log: list,
                       log: Callable[[str], None], reuse_below: float = 0.2):
    """Damped Newton on the coupled system from Y; returns (Y, state, iterations, history of θ).

    Damping by Deuflhard's natural monotonicity test, which — unlike a
    residual norm — does not depend on how the equations are scaled (the
    blocks differ by many orders of magnitude in SI units): a step α·ΔY is
    accepted when the simplified Newton correction at the trial point,
    Δ̄ = −J⁻¹R(Y + αΔY) with the same factorisation, is smaller than
    (1 − α/4)‖ΔY‖ (norms in the column-scaled unknowns); otherwise α is
    halved, and a trial that inverts an element counts as failed. Trial
    points need only the residual.

    Factorisation reuse: once a full step contracts by θ < ``reuse_below``
    (Newton is in its quadratic range), the next correction is that Δ̄ —
    a simplified Newton step with the factorisation in hand — instead of a
    new Jacobian and factorisation (in 3D these are ~90 % of an iteration).
    A reused step that fails the monotonicity test falls back to a fresh
    Jacobian at the same point. ``reuse_below=0`` gives plain Newton.
    """
    blocks = system.blocks()
    try:
        R, A, state = system.evaluate(Y)
    except InvertedElementError as exc:
        raise FSIError(f"λ = {lam:.4f}: {exc} at the start", "inverted fluid element", history) from exc
    theta_hist = []
    memory_need = None
    fac = None
    dZ_next = None
    it = 0
    n_jacobians = 0
    try:
        # max_iter bounds the Newton steps with a fresh Jacobian; steps with a reused
        # factorisation cost a residual and a solve, and are bounded by 3·max_iter in all
        while n_jacobians < max_iter and it < 3 * max_iter:
            it += 1
            reused = fac is not None
            if not reused:
                n_jacobians += 1
                if A is None:
                    R, A, state = system.evaluate(Y)
                rr, cc = _equilibrated(A)
                As = (sp.diags(rr) @ A @ sp.diags(cc)).tocsr()
                A = None  # only the scaled copy is factorised: do not hold both while PARDISO works
                if memory_need is None:
                    memory_need = _check_memory(As, method, memory_limit_bytes, history, system.dim)
                t_lin = time.perf_counter()
                try:
                    fac = factorize(As, method)
                    dZ = fac.solve(-rr * R)
                except np.linalg.LinAlgError as exc:
                    raise FSIError(f"λ = {lam:.4f}: linear solve failed in Newton iteration {it}: {exc}",
                                   "Newton diverged", history, theta_hist) from exc
                linear_log.append({"unknowns": int(As.shape[0]), "entries": int(As.nnz),
                                   "estimated_bytes": memory_need, "time_s": time.perf_counter() - t_lin})
                del As
            else:
                dZ = dZ_next
            dY = cc * dZ
            norm_dZ = float(np.linalg.norm(dZ))
            full_rel = max(float(np.linalg.norm(dY[b]) / max(np.linalg.norm((Y + dY)[b]), 1e-300)) for b in blocks)
            if full_rel <= tol:
                # the correction is below the tolerance: take it undamped and stop (a monotonicity
                # test at round-off level would reject any step)
                Y = Y + dY
                R, _, state = system.evaluate(Y, jacobian=False)
                history.append({"lambda": lam, "iteration": it, "theta": 0.0, "step": 1.0,
                                "relative_change": full_rel, "velocity_m_s": float(Y[system.n_y - 1]),
                                "reused_factorisation": reused})
                log(f"  λ={lam:.3f} Newton {it}: final correction, max relative change {full_rel:.2e}")
                return Y, state, it, theta_hist
            alpha = 1.0
            reason = None
            last_inverted = ""
            for _ in range(1 if reused else 10):
                Y_try = Y + alpha * dY
                try:
                    R_try, _, state_try = system.evaluate(Y_try, jacobian=False)
                    dZ_bar = fac.solve(-rr * R_try)
                    theta = float(np.linalg.norm(dZ_bar)) / max(norm_dZ, 1e-300)
                except InvertedElementError as exc:
                    reason = "inverted cell element" if "cell" in str(exc) else "inverted fluid element"
                    last_inverted = f" (smallest trial step: {exc})"
                    theta = np.inf
                except (ArithmeticError, ValueError, np.linalg.LinAlgError):
                    theta = np.inf
                if np.isfinite(theta) and theta <= 1.0 - 0.25 * alpha:
                    break
                alpha *= 0.5
            else:
                if reused:
                    # the old factorisation no longer contracts: a fresh Jacobian at the same point
                    fac.free()
                    fac, A = None, None
                    continue
                raise FSIError(f"λ = {lam:.4f}: no damped Newton step passed the monotonicity test in "
                               f"iteration {it}{last_inverted}", reason or "Newton diverged", history, theta_hist)
            rel = max(float(alpha * np.linalg.norm(dY[b]) / max(np.linalg.norm(Y_try[b]), 1e-300)) for b in blocks)
            Y, R, state = Y_try, R_try, state_try
            A = None
            theta_hist.append(theta)
            history.append({"lambda": lam, "iteration": it, "theta": theta, "step": alpha,
                            "relative_change": rel, "velocity_m_s": float(Y[system.n_y - 1]),
                            "reused_factorisation": reused})
            log(f"  λ={lam:.3f} Newton {it}: step {alpha:g}, contraction θ = {theta:.2e}, "
                f"max relative change {rel:.2e}, {Y.size:,} unknowns" + (" (reused factorisation)" if reused else ""))
            if rel <= tol and alpha == 1.0:
                return Y, state, it, theta_hist
            if alpha == 1.0 and theta < reuse_below:
                dZ_next = dZ_bar
            else:
                fac.free()
                fac = None
    finally:
        if fac is not None:
            fac.free()
    raise FSIError(f"λ = {lam:.4f}: Newton did not converge in {it} iterations ({n_jacobians} Jacobians)",
                   "Newton diverged", history, theta_hist)


def _mesh_quality(system, fluid_mesh) -> float:
    """Smallest ratio det(moved) / det(reference) of the fluid element Jacobians (1 = undistorted)."""
    return float(np.min(_jacobians(fluid_mesh) / system.ref_jacobians))


def _remeshed(mesh, fluid, cell, system, Y, u_mean_m_s, apparent_viscosity_pa_s, history, log):
    """(mesh, fluid, motion, system, Y) on a fresh fluid mesh around the cell shape of Y; None when the
    fresh mesh is not valid (an element inside out somewhere)."""
    t0 = time.perf_counter()
    y, xs, _, D = system.split(Y)
    if mesh.dim == 2:
        from rtdc_analysis.sim.cellmesh import remesh_fluid_around

        x = system.solid_state(xs)
        c_if = mesh.cell_interface_nodes
        positions = mesh.cell.doflocs[:, c_if] + cell.node_displacement(x)[:, c_if]
        new_mesh = remesh_fluid_around(mesh, positions)
    else:
        from rtdc_analysis.sim.cellmesh3d import remesh_duct_fluid_around

        new_mesh = remesh_duct_fluid_around(mesh, _moved(mesh.fluid, system.mesh_displacement(xs, D)))
    if not _orientation_kept(_jacobians(new_mesh.fluid), new_mesh.fluid):  # an element with both signs
        history.append({"remeshed": False, "reason": "the new fluid mesh has an inverted element"})
        log("  remeshing gave an inverted element; going on with the moved mesh")
        return None
    new_fluid = CoMovingFluid(new_mesh.fluid, fluid.forms, fluid.profile, interface_nodes=new_mesh.fluid_interface_nodes,
                              linear_method=fluid.linear_method, intorder=fluid.intorder)
    new_motion = MeshMotion(new_mesh.fluid, new_mesh.fluid_interface_nodes, linear_method=fluid.linear_method)
    new_system = _MonolithicSystem(new_mesh, new_fluid, cell, new_motion)
    new_system.solid_reference = xs.copy()
    try:
        y0 = new_fluid.newtonian_start(u_mean_m_s, apparent_viscosity_pa_s)
        y_new, *_ = new_fluid.solve(new_mesh.fluid, y0, record=False)
    except ConvergenceError as exc:
        raise FSIError(f"the flow on the remeshed fluid did not converge: {exc}", "fluid Newton diverged",
                       history, exc.residual_history) from exc
    Y_new = np.zeros(new_system.size)
    Y_new[: new_system.n_y] = y_new
    o = new_system.offsets
    Y_new[o[1]:o[2]] = xs
    history.append({"remeshed": True, "fluid_elements": int(new_mesh.fluid.t.shape[1]),
                    "time_s": time.perf_counter() - t0})
    log(f"  remeshed the fluid around the current shape: {new_mesh.fluid.t.shape[1]} elements "
        f"({time.perf_counter() - t0:.1f} s)")
    return new_mesh, new_fluid, new_motion, new_system, Y_new


def solve_stationary_monolithic(
    mesh,
    fluid: CoMovingFluid,
    cell: StationaryCell,
    motion: MeshMotion,
    *,
    emodulus_pa: float,
    u_mean_m_s: float,
    apparent_viscosity_pa_s: float,
    tol: float = 1e-8,
    max_newton_iter: int = 40,
    min_wall_gap_fraction: float = 0.02,
    min_continuation_step: float = 1.0 / 32,
    memory_limit_bytes: Optional[float] = None,
    linear_method: Optional[str] = None,
    progress: Optional[Callable[[str], None]] = None,
    remesh_below: Optional[float] = 0.6,
    remesh_3d: bool = False,
) -> FSIState:
    """Stationary fluid–cell state by Newton on the coupled system, with stiffness continuation.

    Remeshing: the stationary fluid has no history, so when
    the ALE-moved fluid mesh degrades — its smallest Jacobian ratio (moved /
    reference, :func:`_mesh_quality`) falls below ``remesh_below`` after a
    converged continuation step, or a step fails on a moved mesh — a fresh
    gmsh mesh is built around the current cell shape
    (:func:`rtdc_analysis.sim.cellmesh.remesh_fluid_around`; in 3D the
    boundary triangulation is kept and the volume refilled,
    :func:`rtdc_analysis.sim.cellmesh3d.remesh_duct_fluid_around`), the flow is
    re-solved on it and the continuation goes on from there
    (``remesh_below=None`` switches this off). In 3D it is off unless
    ``remesh_3d``: measured at r = 6 µm, 1 kPa, level 0, it does not move the
    limit (the continuation stops at 1208–1455 Pa with it, 1455 Pa without):
    the element that inverts is the fluid element touching the top of the
    cell, and a fresh mesh has the same one.

    Each Newton iteration assembles the fluid (on the moved mesh), its shape
    derivative, the cell and the mesh motion into one sparse system, scales
    rows and columns to unit size (the blocks differ by up to 10¹⁵ in SI
    units) and solves it directly (PARDISO when installed); the step is
    damped by :func:`_monolithic_newton`'s monotonicity test. Converged when
    every block's relative step (fluid velocity, pressure, U, cell
    displacement and pressure, mesh) is below ``tol``. The memory a
    factorisation needs is estimated first; a system that would not fit
    stops with ``FSIError(reason="not enough memory")`` instead of an
    out-of-memory kill.
    """
    t0 = time.perf_counter()
    history: list = []
    base_material = cell.material
    ref_volume = cell.volume_m3(np.zeros(cell.basis.N))
    method = linear_method or fluid.linear_method
    system = _MonolithicSystem(mesh, fluid, cell, motion)
    y0 = fluid.newtonian_start(u_mean_m_s, apparent_viscosity_pa_s)
    # Start from the power-law flow in equilibrium around the undeformed cell. From the
    # Newtonian field (not in equilibrium for the power law) the first coupled Newton step
    # carries node-to-node oscillations of the surface of the size of the fine elements
    # (measured: r = 7 µm, E = 1.5 kPa, mesh level 2: trial steps inverted fluid elements at
    # the front and Newton crept with steps of 1/16); from the equilibrium it converges with
    # full steps.
    try:
        y0, *_ = fluid.solve(mesh.fluid, y0, record=False)
    except ConvergenceError as exc:
        raise FSIError(f"the flow around the undeformed cell did not converge: {exc}", "fluid Newton diverged",
                       history, exc.residual_history) from exc
    Y = np.zeros(system.size)
    Y[: system.n_y] = y0
    min_gap = min_wall_gap_fraction * mesh.channel_radius_m
    linear_log: list = []

    def log(msg):
        if progress is not None:
            progress(msg)

    converged_lam = 0.0
    step = 1.0
    steps_done = []
    total = 0
    state = None
    remeshes = 0
    fresh_mesh = False
    last_converged = None
    while converged_lam < 1.0:
        lam = min(1.0, converged_lam + step)
        cell.with_material(replace(base_material, emodulus_pa=emodulus_pa / lam))
        system.translation = None
        try:
            Y_new, state_new, its, _ = _monolithic_newton(
                system, Y.copy(), lam=lam, tol=tol, max_iter=max_newton_iter, method=method,
                memory_limit_bytes=memory_limit_bytes, history=history, linear_log=linear_log, log=log)
            x_new = state_new["x"]
            surface = (mesh.cell.doflocs[:, mesh.cell_interface_nodes]
                       + cell.node_displacement(x_new)[:, mesh.cell_interface_nodes])
            gap = _wall_gap_m(mesh, surface)
            if gap < min_gap:
                raise FSIError(f"λ = {lam:.4f}: the cell comes within {gap * 1e6:.3f} µm of the channel wall",
                               "cell touches wall", history)
        except FSIError as exc:
            history.append({"lambda": lam, "failed": exc.reason, "message": str(exc)})
            log(f"λ={lam:.3f} failed: {exc.reason}")
            if exc.reason == "not enough memory":
                cell.with_material(base_material)
                raise
            if (remesh_below is not None and (mesh.dim == 2 or remesh_3d) and state is not None and not fresh_mesh
                    and _mesh_quality(system, state["fluid_mesh"]) < 0.95):
                # the ALE-moved mesh may be what stops Newton: retry the step on a fresh fluid mesh
                # around the last converged shape
                cell.with_material(replace(base_material, emodulus_pa=emodulus_pa / converged_lam))
                fresh = _remeshed(mesh, fluid, cell, system, Y, u_mean_m_s, apparent_viscosity_pa_s, history, log)
                if fresh is not None:
                    mesh, fluid, motion, system, Y = fresh
                    remeshes += 1
                    fresh_mesh = True
                    state = None
                    continue
            fresh_mesh = False
            step *= 0.5
            if step < min_continuation_step:
                cell.with_material(base_material)
                err = FSIError(
                    f"continuation stopped at λ = {converged_lam:.4f} (E/λ = "
                    f"{emodulus_pa / max(converged_lam, 1e-300):.4g} Pa) after the step fell below "
                    f"{min_continuation_step:g}; last failure: {exc}", exc.reason, history, exc.residual_history,
                )
                if last_converged is not None:
                    Y_c, state_c, system_c, mesh_c, lam_c = last_converged
                    err.partial_state = _fsi_state(system_c, mesh_c, cell, Y_c, state_c, ref_volume, history,
                                                   total, steps_done, t0, linear_log)
                    err.partial_emodulus_pa = emodulus_pa / lam_c
                raise err from exc
            continue
        Y, state = Y_new, state_new
        fresh_mesh = False
        total += its
        converged_lam = lam
        steps_done.append(lam)
        last_converged = (Y.copy(), state, system, mesh, lam)
        quality = _mesh_quality(system, state["fluid_mesh"])
        history.append({"lambda": lam, "converged": True, "iterations": its, "fluid_mesh_quality": quality})
        log(f"λ={lam:.3f} converged in {its} Newton iterations, U={Y[system.n_y - 1]:.5f} m/s, "
            f"fluid mesh quality {quality:.2f}")
        step = min(1.0, 1.5 * step)
        if converged_lam < 1.0 and remesh_below is not None and quality < remesh_below and (mesh.dim == 2 or remesh_3d):
            fresh = _remeshed(mesh, fluid, cell, system, Y, u_mean_m_s, apparent_viscosity_pa_s, history, log)
            if fresh is not None:
                mesh, fluid, motion, system, Y = fresh
                remeshes += 1
                state = None

    cell.with_material(base_material)
    y, xs, _, _ = system.split(Y)
    fluid.y = y
    fluid.last_residual = state["Rf"]
    fluid.newton_iterations.append(total)
    cell.x = state["x"]
    cell.newton_iterations.append(total)
    return _fsi_state(system, mesh, cell, Y, state, ref_volume, history, total, steps_done, t0, linear_log)


def _fsi_state(system, mesh, cell, Y, state, ref_volume, history, total, steps_done, t0, linear_log) -> FSIState:
    """The :class:`FSIState` of a converged monolithic state Y (``state`` from its evaluation)."""
    y, _, _, _ = system.split(Y)
    solid_x = state["x"]
    cell_def = _moved(mesh.cell, cell.node_displacement(solid_x))
    return FSIState(
        velocity_m_s=float(y[-1]),
        fluid_state=state["z"],
        fluid_mesh=state["fluid_mesh"],
        fluid_basis=state["fluid_basis"],
        solid_state=solid_x,
        cell_mesh_deformed=cell_def,
        fluid_node_displacement=state["disp"],
        volume_m3=cell.volume_m3(solid_x),
        reference_volume_m3=ref_volume,
        history=list(history),
        coupling_iterations=total,
        continuation_steps=list(steps_done),
        wall_time_s=time.perf_counter() - t0,
        linear_solves=list(linear_log),
    )


def interface_contour(mesh, node_displacement: np.ndarray, *, points_per_edge: int = 16) -> np.ndarray:
    """Meridian of the deformed cell, (n, 2) in metres from the rear (r = 0) to the front (axisymmetric).

    Each interface edge of the quadratic cell mesh is the quadratic curve
    through its deformed end and midside nodes (exactly the isoparametric
    element boundary), sampled at ``points_per_edge`` points. The 3D camera
    view is :func:`rtdc_analysis.sim.projection.silhouette_um`.
    """
    cell = mesh.cell
    if _dim(cell) != 2:
        raise ValueError("interface_contour is the meridian of an axisymmetric cell; for a 3D cell use "
                         "rtdc_analysis.sim.projection.silhouette_um")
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
