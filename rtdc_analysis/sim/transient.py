"""The transient passage of a Kelvin–Voigt cell through the RT-DC channel (seed §3.2.3, §3.3.2, §3.4).

Scenes (driven by :func:`simulate_passage`, reached through
``rtdc_analysis.sim.simulate("inflow" | "outflow", ...)``):

``"inflow"``
    the undeformed sphere at rest at x = −100 µm in the wide inlet region of
    the axisymmetric funnel (:mod:`.funnel`), carried through the inlet taper
    into the equivalent-radius channel and on to x = 300 µm (x = 0 at the
    channel inlet). The inflow velocity is ramped up from zero over the first
    steps (seed §3.2.3).
``"outflow"``
    the stationary shape of the stationary scene (:mod:`.scenes`, the same
    cell mesh) placed at x = 250 µm in the channel, with its Kelvin–Voigt
    state at rest (Ṡ_iso = 0), carried through the outlet taper into the wide
    outlet region (seed §3.4.1, η_c up to 4 Pa s). Where the stationary
    solver does not converge (large soft cells, e.g. r ≥ 6 µm at 1 kPa) the
    start is the shape an elastic cell settles into in the channel under this
    solver (``outflow_start``; the stationary shape does not depend on η_c).

What is modelled, and why no more (measured in ``benchmarks/README.md``,
"Transient passage"):

* The fluid is quasi-static power-law Stokes (3.2)–(3.4) by default: at
  Re ≈ 0.3 the fluid's own time scale ρh²/η ≈ 0.2 µs is 50–500× below the
  time steps, and Navier–Stokes changed the stationary D by 0.08 %.
  ``inertia=True`` adds ρ(∂u/∂t + (u − w_m)·∇u) (ALE, backward Euler on the
  step's mesh, u_prev transferred from the previous mesh); see the benchmark
  for what it changes.
* The cell has no inertia (ρ_c a²/(η_c) ≪ any step); its only memory is the
  Kelvin–Voigt rate term τṠ_iso of (3.7). The cell keeps its Lagrangian mesh
  over the whole passage (total-Lagrangian displacement including the
  translation), so its volume is conserved by the mixed u–p formulation
  (∫(J − 1) q = 0 for q = 1 in the P1 pressure space), never by a transfer.
* A quasi-static fluid carries no history, so the fluid mesh is regenerated
  by gmsh around the *predicted* cell shape at every time step
  (:func:`rtdc_analysis.sim.funnel.mesh_fluid_around_cell`); within the step
  the mesh follows the Newton iterate by the Jacobian-stiffened harmonic
  extension (:class:`rtdc_analysis.sim.fsi.MeshMotion`) of the small
  correction. No fluid field is transferred for Stokes (the transferred field
  is only the Newton start); with ``inertia=True`` u_prev is transferred.

Time discretisation (variable-step BDF2, second order, L-stable-like damping
of the stiff shape-relaxation modes): the cell-surface velocity of (3.14) and
Ṡ_iso of (3.7) use the same formula

    ẏⁿ⁺¹ ≈ a₀ yⁿ⁺¹ + a₁ yⁿ + a₂ yⁿ⁻¹,  ω = Δtₙ₊₁/Δtₙ,
    a₀ = (1 + 2ω)/(Δt(1 + ω)), a₁ = −(1 + ω)/Δt, a₂ = ω²/(Δt(1 + ω)),

so τṠ_iso = τa₀(S_iso − S*) with S* = −(a₁Sⁿ + a₂Sⁿ⁻¹)/a₀ is passed to
:meth:`rtdc_analysis.sim.solid.NeoHookeanKelvinVoigt.coefficients` as its
backward-Euler term with an effective step 1/a₀. The history before t = 0 is
the state at rest (inflow) or the steady translation at the stationary
velocity (outflow), so BDF2 is used from the first step.

Each step is one monolithic Newton solve of fluid (u, p on the fluid mesh)
and cell (w, p_c on the cell mesh): the fluid velocity on Γ_c is
a₀w_Γ + (history) (3.14), and the residuals of the shared interface nodes are
summed (3.15, the consistent nodal forces). The cell is free to translate —
its axial velocity comes out of the force balance, no co-moving frame, no
unknown U. The Jacobian is exact in (u, p, w, p_c) except for the shape
derivative of the fluid with respect to the mesh position, so Newton
converges linearly at a small rate (the geometric coupling per step is weak
against the viscous coupling a₀η).

Adaptive step: the local error of BDF2 is estimated from the difference
between the corrector and the quadratic extrapolation of the last three
states (Milne's device, exact constants for variable steps), on the cell's
surface displacement, split into shape (tolerance ``time_tol``·a) and
translation (10× looser); the step grows by ≤ 2× and is capped so that the
cell travels at most ``max_travel_radii``·a per step.

Failure handling: a Newton divergence, an inverted cell element or an
inverted fluid element cuts the step (halving, at most down to
``dt_min_s``); the cell coming within ``min_wall_gap_fraction`` of the local
radius of the wall, or the cell reaching the end of the ROI, stops the run at
once. A run that stops raises :class:`PassageError` (an
:class:`rtdc_analysis.sim.fsi.FSIError`: ``reason``, ``history``) carrying
the states up to the failure in ``partial`` (a :class:`SimulationResult`
flagged ``complete=False``); ``on_failure="return"`` returns that partial
result instead.

Recommended production settings (the defaults; ``benchmarks/bench_transient.py
--part convergence``, r = 5 µm, E = 1.5 kPa, η_c = 0.125 Pa s, x = −100 → 300 µm,
measured on the shared 2-core machine at load 4–6, one core):

========================  ======  ========  =========  ==========  =========
setting                   wall s  peak D    D(250 µm)  τ_a (I²)    |ΔV/V|
                                  error     vs stat.   error       max
========================  ======  ========  =========  ==========  =========
level 0, tol 2e-4          125    0.04 %    −0.03 %    1.0 %       4e-10
**level 1, tol 2e-4**      193    0.4 %     +0.03 %    0.7 %       6e-11
level 1, tol 1e-3, 2a      166    2.3 %     +0.04 %    7.3 %       6e-10
level 1, tol 2.5e-5, a/2   334    0.1 %     +0.03 %    0.02 %      5e-12
level 2, tol 2e-4          520    0.5 %     −0.02 %    0.7 %       3e-11
========================  ======  ========  =========  ==========  =========

Errors against the finest mesh plus the time-step correction (level 2 +
(dt-halved − default) on level 1); "vs stat." is D at x = 250 µm against the
stationary scene (the independent co-moving solver) on the same mesh; level
0's small peak error is a cancellation of its mesh and time errors. The
stationary D itself converges as in the stationary benchmark (level 0 1.1 %,
level 1 0.17 % from the mesh limit). So for sweeps: ``mesh_level=1,
time_tol=2e-4, max_travel_radii=1`` (~3 min, peak D and τ_a within ~1 %, the
stationary end within 0.2 %); ``mesh_level=0`` for maps (2 min, D ~1 % high).
Pass ``on_failure="return"`` to store a stopped run as a flagged partial result.

SI units inside; µm, µl/s, Pa at the entry point.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from types import SimpleNamespace
from typing import Callable, Optional

import numpy as np
import pandas as pd
import scipy.sparse as sp

from rtdc_analysis.sim.fsi import FSIError

__all__ = [
    "PassageError",
    "simulate_passage",
    "bdf2_coefficients",
    "bdf2_error_factor",
    "extrapolation_weights",
    "inflow_ramp",
    "PASSAGE_SCENES",
    "DEFAULT_POSITIONS_UM",
]

PASSAGE_SCENES = ("inflow", "outflow")
#: (start, end) of the cell's centroid x [µm] per scene (x = 0 at the channel inlet)
DEFAULT_POSITIONS_UM = {"inflow": (-100.0, 300.0), "outflow": (250.0, 400.0)}


class PassageError(FSIError):
    """A transient passage that stopped; ``partial`` holds the states up to the failure.

    Reasons (``reason``): ``"cell touches wall"``, ``"cell leaves the ROI"``,
    ``"time step too small"`` (after repeated ``"newton diverged"``,
    ``"inverted cell element"``, ``"inverted fluid element"``),
    ``"too many steps"``, ``"distorted surface element"`` (the surface
    stresses of an accepted state could not be evaluated: a curved fluid
    element on a strongly deformed cell).
    """

    def __init__(self, message: str, reason: str, history=None, residual_history=None, partial=None):
        super().__init__(message, reason, history, residual_history)
        self.partial = partial


# -------------------------------------------------------------------------------------
# time-stepping formulas (pure functions)
# -------------------------------------------------------------------------------------
def bdf2_coefficients(dt_s: float, dt_previous_s: float) -> tuple:
    """(a₀, a₁, a₂) of variable-step BDF2: ẏⁿ⁺¹ ≈ a₀yⁿ⁺¹ + a₁yⁿ + a₂yⁿ⁻¹ [1/s]."""
    if not (dt_s > 0 and dt_previous_s > 0):
        raise ValueError(f"time steps must be positive, got {dt_s!r}, {dt_previous_s!r}")
    w = dt_s / dt_previous_s
    return ((1.0 + 2.0 * w) / (dt_s * (1.0 + w)), -(1.0 + w) / dt_s, w * w / (dt_s * (1.0 + w)))


def extrapolation_weights(dt_s: float, dt_previous_s: float, dt_before_s: float) -> np.ndarray:
    """Weights (c₀, c₁, c₂) of the quadratic through tₙ, tₙ₋₁, tₙ₋₂ evaluated at tₙ₊₁ = tₙ + Δt."""
    t = np.array([0.0, -dt_previous_s, -dt_previous_s - dt_before_s])
    T = dt_s
    w = np.empty(3)
    for i in range(3):
        others = [t[j] for j in range(3) if j != i]
        w[i] = np.prod([(T - o) / (t[i] - o) for o in others])
    return w


def bdf2_error_factor(dt_s: float, dt_previous_s: float, dt_before_s: float) -> float:
    """LTE(BDF2) / |y_corrector − y_predictor| for the quadratic predictor (2/11 at constant steps).

    With Taylor expansion about tₙ₊₁: the corrector's local error is
    −τ/a₀ · y''' with τ = −(a₁Δt³ + a₂(Δt + Δtₙ)³)/6, the predictor's is
    −Δt(Δt + Δtₙ)(Δt + Δtₙ + Δtₙ₋₁)/6 · y'''.
    """
    a0, a1, a2 = bdf2_coefficients(dt_s, dt_previous_s)
    h, hp, hpp = dt_s, dt_previous_s, dt_before_s
    tau = -(a1 * h**3 + a2 * (h + hp) ** 3) / 6.0
    e_corr = -tau / a0
    e_pred = h * (h + hp) * (h + hp + hpp) / 6.0
    return abs(e_corr) / abs(e_corr + e_pred)


def inflow_ramp(t_s, ramp_time_s: float):
    """Smooth (C¹) ramp 0 → 1 of the inflow over ``ramp_time_s``: sin²(πt/(2T)) (seed §3.2.3)."""
    t = np.asarray(t_s, dtype=float)
    if ramp_time_s <= 0:
        return np.ones_like(t)
    s = np.clip(t / ramp_time_s, 0.0, 1.0)
    return np.sin(0.5 * np.pi * s) ** 2


# -------------------------------------------------------------------------------------
# the cell (Lagrangian mesh over the whole passage)
# -------------------------------------------------------------------------------------
def _boundary_nodes(mesh, name):
    facets = mesh.boundaries[name]
    return np.unique(np.concatenate([mesh.facets[:, facets].ravel(), mesh.dofs.facet_dofs[:, facets].ravel()]))


def _vector_node_dofs(mesh, offset_indices):
    """(2, n_nodes) DOF indices of the vector P2 part of a composite basis (columns = mesh nodes)."""
    from skfem import Basis, ElementTriP2, ElementVector

    from rtdc_analysis.sim.fsi import node_dofs

    vb = Basis(mesh, ElementVector(ElementTriP2()), intorder=1)
    return offset_indices[node_dofs(vb)]


class PassageCell:
    """The cell's undeformed mesh (centred at the origin), material and interface bookkeeping.

    The state vector is the composite (w, p_c) of
    :class:`~rtdc_analysis.sim.solid.NeoHookeanKelvinVoigt` with the *total*
    displacement w (translation included: the cell's position is x₀ + w).
    Only w_r on the axis is fixed.
    """

    def __init__(self, mesh, material, *, intorder: int = 4):
        from skfem import Basis, ElementTriP1, ElementTriP2, ElementVector

        self.mesh = mesh
        self.material = material
        self.basis = Basis(mesh, ElementVector(ElementTriP2()) * ElementTriP1(), intorder=intorder)
        self.iu, self.ip = self.basis.split_indices()
        self.node_dofs = _vector_node_dofs(mesh, self.iu)
        axis = _boundary_nodes(mesh, "axis")
        self.fixed = np.unique(self.node_dofs[1, axis])
        self.free = np.setdiff1d(np.arange(self.basis.N), self.fixed)
        # interface vertices rear → front (polar angle about the undeformed centre), then midsides
        X = mesh.doflocs
        facets = mesh.boundaries["interface"]
        ends = mesh.facets[:, facets]
        ang = np.arctan2(X[1], X[0])
        verts = np.unique(ends)
        verts = verts[np.argsort(-ang[verts])]
        facet_of = {tuple(sorted(map(int, e))): f for e, f in zip(ends.T, facets)}
        mids = np.array([mesh.dofs.facet_dofs[0, facet_of[tuple(sorted((int(verts[k]), int(verts[k + 1]))))]]
                         for k in range(verts.size - 1)], dtype=np.int64)
        self.interface_vertices = verts
        self.interface_midsides = mids
        self.interface_nodes = np.concatenate([verts, mids])
        self.radius_m = float(np.max(np.hypot(X[0, verts], X[1, verts])))
        free_u = np.isin(self.free, self.iu)
        self.blocks = (np.flatnonzero(free_u), np.flatnonzero(~free_u))

    def with_material(self, material):
        self.material = material
        return self

    def translation_state(self, x_m: float) -> np.ndarray:
        """The undeformed cell translated to centre x [m]."""
        x = np.zeros(self.basis.N)
        x[self.node_dofs[0]] = x_m
        return x

    def interface_positions(self, state: np.ndarray) -> np.ndarray:
        """(2, n_if) deformed positions [m] of the interface nodes (vertices, then midsides)."""
        nodes = self.interface_nodes
        return self.mesh.doflocs[:, nodes] + state[self.node_dofs[:, nodes]]

    def interface_displacement(self, state: np.ndarray) -> np.ndarray:
        return state[self.node_dofs[:, self.interface_nodes]]

    def isochoric_stress(self, state: np.ndarray) -> np.ndarray:
        F, _, _ = self.material.kinematics(self.basis, state)
        return self.material.isochoric_stress(F)

    def volume_m3(self, state: np.ndarray) -> float:
        """∫ J dV₀ [m³] (2πR weight)."""
        return self.material.deformed_volume_m3(self.basis, state)

    def centroid_x_m(self, state: np.ndarray) -> float:
        """Axial volume centroid of the deformed cell [m]."""
        from rtdc_analysis.sim.tensors import det3 as _det3

        F, _, X = self.material.kinematics(self.basis, state)
        J = _det3(F)
        w = self.basis.interpolate(state)[0]
        xq = X[0] + np.asarray(w)[0]
        wt = 2 * np.pi * X[1] * J * self.basis.dx
        return float(np.sum(xq * wt) / np.sum(wt))

    def pressure_load_tangent(self, state: np.ndarray, pressure_vertices_pa: np.ndarray):
        """Tangent d/dw of the load −∫ p J F⁻ᵀN·v dA₀ of a pressure frozen on the material surface (CSR).

        ``pressure_vertices_pa``: the fluid pressure at the interface vertices
        (P1 along Γ_c, the fluid's pressure space). The fluid's nodal forces on
        the cell contain the absolute pressure level (~10⁴ Pa upstream of the
        channel, 10–40 μ) acting on the moving surface; without this
        geometric term of Nanson's formula the monolithic Jacobian misses
        ~20 % of the solid block and Newton converges only linearly. The
        residual is not changed, so neither is the solution.
        """
        fa = self._facet_arrays()
        # the facet's opposite vertex has a P1 function that vanishes on the facet: pad with 0
        p_pad = np.append(np.asarray(pressure_vertices_pa, float), 0.0)
        p = np.einsum("keq,ke->eq", fa["psi"], p_pad[fa["p_local"]])
        w = np.einsum("ikeq,ie->keq", fa["phi"], state[fa["dofs"]])
        gw = np.einsum("ikleq,ie->kleq", fa["grad"], state[fa["dofs"]])
        F = _full_gradient(w, gw, fa["x"])
        for i in range(3):
            F[i, i] += 1.0
        Fm = np.moveaxis(F, (0, 1), (-2, -1))
        Finv = np.moveaxis(np.linalg.inv(Fm), (-2, -1), (0, 1))
        J = np.linalg.det(Fm)
        a = np.einsum("ji...,j...->i...", Finv, fa["N"])  # F⁻ᵀN
        # per local function j: term_j = J (tr(F⁻¹ δF_j) a − F⁻ᵀ δF_jᵀ a), δF_j its 3×3 gradient
        dF = fa["dF"]  # (nl, 3, 3, e, q)
        tr = np.einsum("ji...,nij...->n...", Finv, dF)
        dFt_a = np.einsum("nji...,j...->ni...", dF, a)
        term = J * (tr[:, None] * a[None] - np.einsum("ji...,nj...->ni...", Finv, dFt_a))
        local = -np.einsum("ikeq,jkeq,eq->eij", fa["phi"], term[:, :2], p * fa["weight"])
        dofs = fa["dofs"]
        rows = np.broadcast_to(dofs.T[:, :, None], local.shape)
        cols = np.broadcast_to(dofs.T[:, None, :], local.shape)
        N = self.basis.N
        return sp.csr_matrix((local.ravel(), (rows.ravel(), cols.ravel())), shape=(N, N))

    def _facet_arrays(self) -> dict:
        """Reference-configuration arrays of the interface facets (the Lagrangian mesh never changes)."""
        if getattr(self, "_fa", None) is None:
            from skfem import ElementTriP1, ElementTriP2, ElementVector, FacetBasis

            facets = self.mesh.boundaries["interface"]
            fv = FacetBasis(self.mesh, ElementVector(ElementTriP2()), facets=facets, intorder=4)
            fp = FacetBasis(self.mesh, ElementTriP1(), facets=facets, intorder=4)
            nl = fv.Nbfun
            phi = np.array([np.asarray(fv.basis[i][0]) for i in range(nl)])
            grad = np.array([np.asarray(fv.basis[i][0].grad) for i in range(nl)])
            x = np.asarray(fv.global_coordinates())
            dF = np.zeros((nl, 3, 3) + x.shape[1:])
            dF[:, :2, :2] = grad
            dF[:, 2, 2] = phi[:, 1] / x[1]
            N = np.zeros((3,) + x.shape[1:])
            N[:2] = fv.normals
            self._fa = {
                "phi": phi, "grad": grad, "dF": dF, "x": x, "N": N,
                "weight": 2.0 * np.pi * x[1] * fv.dx,
                "dofs": self.iu[fv.element_dofs],
                "psi": np.array([np.asarray(fp.basis[k][0]) for k in range(fp.Nbfun)]),
                # P1 DOFs = mesh vertices; positions of the facet's vertices in interface_vertices
                "p_local": _positions(self.interface_vertices, fp.element_dofs),
            }
        return self._fa

    def meridian_m(self, state: np.ndarray) -> np.ndarray:
        """(n, 2) meridian of the deformed cell [m], rear → front (the quadratic edges sampled)."""
        from rtdc_analysis.sim.fsi import interface_contour

        return interface_contour(SimpleNamespace(cell=self.mesh), state[self.node_dofs])


def _positions(order: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Index of each entry of ``values`` in ``order``; ``order.size`` (a padding slot) where absent."""
    lookup = np.full(int(max(order.max(), values.max())) + 1, order.size, dtype=np.int64)
    lookup[order] = np.arange(order.size)
    return lookup[values]


def _full_gradient(value, grad, x):
    """3×3 axisymmetric gradient (x, r, θ) of a meridian vector field: hoop entry u_r/r."""
    grad = np.asarray(grad)
    out = np.zeros((3, 3) + grad.shape[2:])
    out[:2, :2] = grad
    out[2, 2] = np.asarray(value)[1] / np.asarray(x)[1]
    return out


# -------------------------------------------------------------------------------------
# the fluid on one mesh
# -------------------------------------------------------------------------------------
class FluidSpace:
    """Taylor–Hood P2/P1 on one fluid mesh of the ROI with the DOF bookkeeping of the coupled step.

    Dirichlet: inflow profile on ``inlet`` (scaled by the ramp), no slip on
    ``wall``, u_r = 0 on ``axis`` and ``outlet`` (do-nothing in x there:
    p = 0 for developed outflow, (3.13)); the interface velocities are the
    *coupled* DOFs (= a₀w_Γ + history), neither free nor given.
    """

    def __init__(self, fluid_mesh, cell: PassageCell, inflow: Callable, *, intorder: int = 4):
        from skfem import Basis, ElementTriP1

        from rtdc_analysis.sim.fluid import taylor_hood_basis

        self.fluid_mesh = fluid_mesh
        mesh = fluid_mesh.mesh
        self.mesh0 = mesh
        self.intorder = intorder
        basis = taylor_hood_basis(mesh, intorder=intorder)
        self.basis0 = basis
        self.N = basis.N
        self.iu, self.ip = basis.split_indices()
        self.velocity_element, self.pressure_element = basis.elem.elems
        nd = _vector_node_dofs(mesh, self.iu)
        self.node_dofs = nd
        pb = Basis(mesh, ElementTriP1(), intorder=1)
        self.pressure_vertex_dofs = self.ip[pb.nodal_dofs[0]]
        nv_if = cell.interface_vertices.size
        self.interface_pressure_dofs = self.pressure_vertex_dofs[np.asarray(fluid_mesh.interface_nodes)[:nv_if]]
        nodes = {name: _boundary_nodes(mesh, name) for name in ("inlet", "outlet", "wall", "axis")}
        f_if = np.asarray(fluid_mesh.interface_nodes)
        self.interface_nodes = f_if
        # coupled: both components on Γ_c except u_r on the axis (zero on both sides)
        axis_r = set(nd[1, nodes["axis"]].tolist())
        pairs = [(nd[c, f_if[k]], cell.node_dofs[c, cell.interface_nodes[k]])
                 for c in (0, 1) for k in range(f_if.size) if not (c == 1 and nd[c, f_if[k]] in axis_r)]
        coupled_f = np.array([p[0] for p in pairs], dtype=np.int64)
        coupled_s = np.array([p[1] for p in pairs], dtype=np.int64)
        inlet = np.setdiff1d(nodes["inlet"], nodes["wall"])
        dirichlet = np.unique(np.concatenate([
            nd[:, nodes["wall"]].ravel(), nd[:, inlet].ravel(), nd[1, nodes["axis"]], nd[1, nodes["outlet"]],
        ]))
        dirichlet = np.setdiff1d(dirichlet, coupled_f)
        self.free = np.setdiff1d(np.arange(self.N), np.union1d(dirichlet, coupled_f))
        g = np.zeros(self.N)
        r_in = mesh.doflocs[1, inlet]
        ux, ur = inflow(r_in)
        g[nd[0, inlet]] = ux
        g[nd[1, inlet]] = ur
        g[nd[:, nodes["wall"]].ravel()] = 0.0
        self.g_unit = g
        self.coupled_f, self.coupled_s = coupled_f, coupled_s
        nf, ns = self.free.size, cell.free.size
        self.E = sp.csr_matrix((np.ones(nf), (self.free, np.arange(nf))), shape=(self.N, nf))
        # Q: solid free DOF -> coupled fluid DOF (identity on the matched pairs)
        s_pos = -np.ones(cell.basis.N, dtype=np.int64)
        s_pos[cell.free] = np.arange(ns)
        cols = s_pos[coupled_s]
        keep = cols >= 0
        self.QE = sp.csr_matrix((np.ones(int(keep.sum())), (coupled_f[keep], cols[keep])), shape=(self.N, ns))
        self.Q_full = sp.csr_matrix((np.ones(coupled_f.size), (coupled_f, coupled_s)), shape=(self.N, cell.basis.N))
        self.rows = sp.vstack([self.E.T, self.QE.T]).tocsr()
        free_u = np.isin(self.free, self.iu)
        self.blocks = (np.flatnonzero(free_u), np.flatnonzero(~free_u))
        self._motion = None
        # scikit-fem sorts the vertices of each element: orientations differ, keep the reference signs
        self.orientation = np.sign(_jacobians(mesh)[:, :1])

    @property
    def motion(self):
        """The ALE extension of interface corrections on this mesh (factorised once, on demand)."""
        if self._motion is None:
            from rtdc_analysis.sim.fsi import MeshMotion

            self._motion = MeshMotion(self.mesh0, self.interface_nodes)
        return self._motion

    def basis_on(self, mesh):
        from rtdc_analysis.sim.fluid import taylor_hood_basis

        return taylor_hood_basis(mesh, intorder=self.intorder)

    def full_state(self, y_fluid, interface_velocity_dofs, ramp):
        """Composite fluid DOF vector from free values, the coupled velocities (per coupled DOF) and the ramp."""
        z = self.g_unit * ramp
        z[self.free] = y_fluid
        z[self.coupled_f] = interface_velocity_dofs
        return z

    def node_velocity(self, z):
        """(2, n_nodes) velocity at the P2 nodes."""
        return z[self.node_dofs]

    def vertex_pressure(self, z):
        return z[self.pressure_vertex_dofs]


def _jacobians(mesh) -> np.ndarray:
    """det(dx/dξ) at the quadrature points (nelems, nqp); its sign is the element's orientation."""
    from skfem import Basis, ElementTriP1

    b = Basis(mesh, ElementTriP1(), intorder=4)
    return b.mapping.detDF(b.X)


def _moved(mesh, displacement):
    return replace(mesh, doflocs=np.ascontiguousarray(mesh.doflocs + displacement))


# -------------------------------------------------------------------------------------
# field transfer between fluid meshes (Newton start; u_prev with inertia)
# -------------------------------------------------------------------------------------
class FieldTransfer:
    """Interpolation of a fluid state of one mesh at arbitrary points (exact P2 on straight elements).

    The points are located in the straight-sided vertex triangulation
    (matplotlib's TriFinder); the P2 velocity is evaluated with the
    quadratic shape functions of the barycentric coordinates of the parent
    triangle (exact on the straight interior elements; the few curved
    elements on Γ_c are treated as straight), the P1 pressure linearly.
    Points outside the old mesh (the region the cell has left) take the value
    of the nearest old node.
    """

    def __init__(self, space: FluidSpace, mesh, z):
        import matplotlib.tri as mtri

        nv = mesh.nvertices
        X = mesh.doflocs
        self._t = mesh.t
        self._nodes6 = np.vstack([mesh.t, mesh.dofs.facet_dofs[0][mesh.t2f]])  # v0 v1 v2 m01 m12 m02
        self._tri = mtri.Triangulation(X[0, :nv], X[1, :nv], mesh.t.T)
        self._finder = self._tri.get_trifinder()
        self._X = X
        self._nv = nv
        self._velocity = space.node_velocity(z)
        self._pressure = space.vertex_pressure(z)

    def _locate(self, points):
        e = self._finder(points[0], points[1])
        inside = e >= 0
        ei = np.where(inside, e, 0)
        t = self._t[:, ei]
        x0, x1, x2 = self._X[:, t[0]], self._X[:, t[1]], self._X[:, t[2]]
        d1, d2, dp = x1 - x0, x2 - x0, points - x0
        det = d1[0] * d2[1] - d1[1] * d2[0]
        l1 = (dp[0] * d2[1] - dp[1] * d2[0]) / det
        l2 = (d1[0] * dp[1] - d1[1] * dp[0]) / det
        lam = np.vstack([1.0 - l1 - l2, l1, l2])
        return ei, inside, lam

    def _nearest(self, points, candidates):
        from scipy.spatial import cKDTree

        tree = cKDTree(self._X[:, candidates].T)
        _, idx = tree.query(points.T)
        return candidates[idx]

    def velocity(self, points):
        """(2, n) velocity [m/s] at points (2, n) [m]."""
        points = np.asarray(points, float)
        e, inside, lam = self._locate(points)
        l0, l1, l2 = lam
        shape = np.vstack([l0 * (2 * l0 - 1), l1 * (2 * l1 - 1), l2 * (2 * l2 - 1), 4 * l0 * l1, 4 * l1 * l2,
                           4 * l0 * l2])
        nodes = self._nodes6[:, e]
        out = np.einsum("an,kan->kn", shape, self._velocity[:, nodes])
        if not inside.all():
            near = self._nearest(points[:, ~inside], np.arange(self._X.shape[1]))
            out[:, ~inside] = self._velocity[:, near]
        return out

    def pressure(self, points):
        """Pressure [Pa] at points (2, n) [m]."""
        points = np.asarray(points, float)
        e, inside, lam = self._locate(points)
        out = np.einsum("an,an->n", lam, self._pressure[self._t[:, e]])
        if not inside.all():
            near = self._nearest(points[:, ~inside], np.arange(self._nv))
            out[~inside] = self._pressure[near]
        return out


# -------------------------------------------------------------------------------------
# one time step: monolithic Newton of fluid and cell
# -------------------------------------------------------------------------------------
_DEBUG = False
#: a chord (stale-Jacobian) iteration is kept only while it reduces the residual by this factor
_CHORD_CONTRACTION = 0.25
_DEBUG_HOOK = None


class StepFailed(RuntimeError):
    """A time step that did not converge (the driver cuts the step); ``reason`` as PassageError."""

    def __init__(self, message, reason, residual_history=()):
        super().__init__(message)
        self.reason = reason
        self.residual_history = list(residual_history)


@dataclass
class StepSolution:
    solid: np.ndarray
    fluid: np.ndarray
    fluid_mesh: object
    fluid_basis: object
    newton_iterations: int
    residual_history: list
    mesh_correction_m: float
    factorisations: int = 0


def _solve_step(cell: PassageCell, space: FluidSpace, forms, *, a0: float, solid_history_m: np.ndarray,
                solid_guess: np.ndarray, fluid_guess: np.ndarray, ramp: float, kv_star, interface_reference_m,
                newton_tol_m: float, max_iter: int, linear_method: str, inertia_terms=None) -> StepSolution:
    """Solve fluid + cell at tⁿ⁺¹ with the interface velocity a₀w + ``solid_history_m`` (a₁wⁿ + a₂wⁿ⁻¹).

    ``interface_reference_m`` (2, n_if): the interface positions the fluid
    mesh was generated for; the mesh is moved by the harmonic extension of
    the difference to the current iterate. ``kv_star``: S* of the module
    docstring (None for an elastic cell). Raises :class:`StepFailed`.
    """
    from rtdc_analysis.sim.solid import InvertedElementError
    from rtdc_analysis.sim.solvers import factorize

    nf = space.free.size
    hist_coupled = solid_history_m[space.coupled_s]
    T = sp.hstack([space.E, a0 * space.QE]).tocsr()
    rows = space.rows
    fixed_solid = solid_guess.copy()
    kv = {} if kv_star is None else {"stress_iso_previous": kv_star, "dt_s": 1.0 / a0}
    cache = {}

    def unpack(y):
        xs = fixed_solid.copy()
        xs[cell.free] = y[nf:]
        return xs

    geometry = {"d": np.zeros_like(interface_reference_m), "mesh": space.mesh0, "basis": space.basis0}

    def assemble(y, jacobian=True):
        xs = unpack(y)
        d_if = cell.interface_positions(xs) - interface_reference_m
        corr = float(np.max(np.abs(d_if)))
        # follow the iterate with the mesh only when it moved by more than the Newton tolerance:
        # a new mesh position means a new basis and new assembly data
        if float(np.max(np.abs(d_if - geometry["d"]))) > newton_tol_m:
            mesh = _moved(space.mesh0, space.motion.extend(d_if))
            if np.min(_jacobians(mesh) * space.orientation) <= 0.0:
                raise StepFailed(f"the fluid mesh inverts under a correction of {corr * 1e6:.3f} µm",
                                 "inverted fluid element")
            geometry.update(d=d_if, mesh=mesh, basis=space.basis_on(mesh))
        mesh, basis = geometry["mesh"], geometry["basis"]
        z = space.full_state(y[:nf], a0 * xs[space.coupled_s] + hist_coupled, ramp)
        extra = {}
        if inertia_terms is not None:
            extra = inertia_terms(mesh)
        try:
            if jacobian:
                Jf, Rf = forms.assemble(basis, z, **extra)
            else:
                Jf, Rf = None, forms.assemble_residual(basis, z, **extra)
        except (ValueError, FloatingPointError) as exc:
            raise StepFailed(f"fluid assembly failed: {exc}", "inverted fluid element")
        try:
            # the line search needs residuals only: the solid tangent is most of the assembly cost
            if jacobian:
                Ks, Rs = cell.material.assemble(cell.basis, xs, **kv)
            else:
                Ks, Rs = None, cell.material.assemble_residual(cell.basis, xs, **kv)
        except InvertedElementError as exc:
            raise StepFailed(str(exc), "inverted cell element")
        r = rows @ Rf
        r[nf:] += Rs[cell.free]
        cache.update(mesh=mesh, basis=basis, z=z, xs=xs, corr=corr)
        if not jacobian:
            return None, r
        A = (rows @ Jf @ T).tocsr()
        # the fluid pressure moving with the surface (the geometric part of dR_f/dw that matters)
        Kp = cell.pressure_load_tangent(xs, z[space.interface_pressure_dofs])
        Kff = (Ks - Kp)[cell.free][:, cell.free]
        A = A + sp.block_diag([sp.csr_matrix((nf, nf)), Kff]).tocsr()
        return A, r

    y = np.concatenate([fluid_guess[space.free], solid_guess[cell.free]])
    if _DEBUG_HOOK is not None:
        _DEBUG_HOOK(assemble, y, nf)
    hist = []
    A, r = assemble(y)
    hist.append(float(np.linalg.norm(r)))
    if not np.isfinite(hist[0]):
        raise StepFailed("the initial residual is not finite", "newton diverged", hist)
    fac = None
    fresh = False  # the factorisation is of the Jacobian at the current iterate
    u_blk, p_blk = space.blocks
    su_blk = cell.blocks[0] + nf
    sp_blk = cell.blocks[1] + nf
    last_step = None
    factorisations = 0
    try:
        it = 0
        while it < max_iter:
            it += 1
            if A is not None:
                try:
                    fac = factorize(A, linear_method) if fac is None else fac.refactor(A)
                except (np.linalg.LinAlgError, ValueError) as exc:
                    raise StepFailed(f"linear solve failed in Newton iteration {it}: {exc}", "newton diverged",
                                     hist)
                fresh = True
                factorisations += 1
            try:
                dy = fac.solve(-r)
            except (np.linalg.LinAlgError, ValueError) as exc:
                raise StepFailed(f"linear solve failed in Newton iteration {it}: {exc}", "newton diverged", hist)
            alpha = 1.0
            for _ in range(6):
                y_try = y + alpha * dy
                try:
                    _, r_try = assemble(y_try, jacobian=False)
                    rn = float(np.linalg.norm(r_try))
                except StepFailed as exc:
                    if _DEBUG:
                        print("debug: line search", alpha, exc, flush=True)
                    rn = np.inf
                if np.isfinite(rn) and (rn < hist[-1] or (alpha == 1.0 and rn < 4.0 * hist[-1])):
                    break
                alpha *= 0.5
            else:
                if not fresh:
                    # a stale Jacobian: refactorise at the current iterate and try again
                    A, r = assemble(y)
                    continue
                raise StepFailed(f"the line search could not reduce the residual in Newton iteration {it}",
                                 "newton diverged", hist + [rn])
            y, r = y_try, r_try
            hist.append(rn)
            step_norm = alpha * float(np.max(np.abs(dy)))
            du = alpha * np.max(np.abs(dy[u_blk])) / max(np.max(np.abs(y[u_blk])), 1e-30)
            dp = alpha * np.max(np.abs(dy[p_blk])) / max(np.max(np.abs(y[p_blk])), 1e-30)
            dw = alpha * np.max(np.abs(dy[su_blk]))
            dps = alpha * np.max(np.abs(dy[sp_blk])) / max(np.max(np.abs(y[sp_blk])), 1e-30) if sp_blk.size else 0.0
            if _DEBUG:
                print(f"debug: it {it} alpha {alpha} fresh {fresh} |r| {rn:.2e} du {du:.1e} dp {dp:.1e} dw {dw:.1e} "
                      f"dps {dps:.1e}", flush=True)
            if alpha == 1.0 and dw <= newton_tol_m and du <= 1e-5 and dp <= 1e-4 and dps <= 1e-4:
                return StepSolution(cache["xs"], cache["z"], cache["mesh"], cache["basis"], it, hist, cache["corr"],
                                    factorisations)
            # chord iterations while the residual contracts fast; a fresh Jacobian otherwise (the power-law
            # viscosity makes the tangent of the Newton start a poor one: stale chords stagnate)
            slow = alpha < 1.0 or rn > _CHORD_CONTRACTION * hist[-2]
            last_step = step_norm
            fresh = False
            A = None
            if slow:
                A, r = assemble(y)
        raise StepFailed(f"Newton did not converge in {max_iter} iterations (last |δw| = {dw:.2e} m)",
                         "newton diverged", hist)
    finally:
        if fac is not None:
            fac.free()


def _solve_fluid_only(space: FluidSpace, forms, z0: np.ndarray, *, linear_method: str, max_iter: int = 40,
                      start_viscosity_pa_s: Optional[float] = None):
    """Power-law fluid with every coupled velocity prescribed (a start field); Newtonian first if asked."""
    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid
    from rtdc_analysis.sim.solvers import ConvergenceError, newton

    basis = space.basis0
    z = z0.copy()
    stages = []
    if start_viscosity_pa_s is not None and not forms.fluid.is_newtonian:
        stages.append(NavierStokesForms(PowerLawFluid.newtonian(start_viscosity_pa_s, forms.fluid.density_kg_m3),
                                        "axisymmetric", inertia=False))
    stages.append(forms)
    r_ref = None
    for f in stages:
        r0 = float(np.linalg.norm(f.assemble_residual(basis, z)[space.free]))
        r_ref = r0 if r_ref is None else r_ref
        res = newton(lambda x: f.assemble_residual(basis, x), lambda x: f.assemble(basis, x)[0], z,
                     free_dofs=space.free, rtol=1e-10, atol=1e-10 * r_ref, max_iter=max_iter,
                     linear_method=linear_method, name="fluid start")
        z = res.x
    return z


# -------------------------------------------------------------------------------------
# the driver
# -------------------------------------------------------------------------------------
@dataclass
class _State:
    t: float
    solid: np.ndarray
    stress_iso: Optional[np.ndarray]
    dt: float  # the step that led to this state


def _inflow_profile(domain, flow_rate_m3_s, fluid, source: str):
    """Inflow velocity r ↦ (u_x, u_r) [m/s] on the ROI inflow plane x_in."""
    from rtdc_analysis.sim.flow import power_law_pipe_profile

    R_in = float(domain.radius_um(domain.x_in_um)) * 1e-6
    if source == "developed":
        prof, _, _ = power_law_pipe_profile(flow_rate_m3_s, R_in, fluid.n)
        return lambda r: (prof(np.asarray(r)), np.zeros_like(np.asarray(r, float)))
    if source == "chip":
        flow = _chip_flow(domain.chip, flow_rate_m3_s, fluid)
        r_s = np.linspace(0.0, R_in, 201)
        P = np.vstack([np.full(r_s.size, domain.x_in_um * 1e-6), r_s * (1 - 1e-9), np.zeros(r_s.size)])
        V = flow.velocity_at_m(P)
        ux = V[0]
        ur = V[1]
        ux[-1] = ur[-1] = 0.0
        return lambda r: (np.interp(np.asarray(r, float), r_s, ux), np.interp(np.asarray(r, float), r_s, ur))
    raise ValueError(f"inflow_profile must be 'chip' or 'developed', got {source!r}")


_CHIP_CACHE: dict = {}


def _chip_flow(chip, flow_rate_m3_s, fluid):
    """The chip's axisymmetric funnel flow (issue #3's solver), cached per process."""
    key = (chip, round(flow_rate_m3_s * 1e18), fluid.m_pa_sn, fluid.n, fluid.density_kg_m3)
    if key not in _CHIP_CACHE:
        from rtdc_analysis.sim.chip import solve_chip_flow

        q_ul_s = flow_rate_m3_s * 1e9
        # the funnel model merges the three inlets; their split does not matter in it
        _CHIP_CACHE[key] = solve_chip_flow(chip, "axisymmetric", sample_flow_ul_s=q_ul_s / 4,
                                           sheath_flow_ul_s=3 * q_ul_s / 8, m_pa_sn=fluid.m_pa_sn, n=fluid.n,
                                           density_kg_m3=fluid.density_kg_m3, inertia=fluid.density_kg_m3 > 0)
    return _CHIP_CACHE[key]


def simulate_passage(
    scene: str,
    radius_um: float,
    emodulus_pa: float,
    *,
    viscosity_pa_s: Optional[float] = None,
    channel_width_um: float = 20.0,
    flow_rate_ul_s: float = 0.04,
    fluid_consistency_pa_sn: float = 0.4057,
    fluid_index: float = 0.6039,
    fluid_density_kg_m3: float = 1000.0,
    bulk_modulus_pa: Optional[float] = None,
    inertia: bool = False,
    mesh_level: int = 1,
    x_start_um: Optional[float] = None,
    x_end_um: Optional[float] = None,
    time_tol: float = 2e-4,
    dt_initial_s: float = 1e-6,
    dt_max_s: float = 1e-4,
    dt_min_s: float = 1e-9,
    max_travel_radii: float = 1.0,
    ramp_steps: float = 5.0,
    inflow_profile: str = "developed",
    chip=None,
    roi_um: tuple = (-200.0, 500.0),
    min_wall_gap_fraction: float = 0.02,
    max_steps: int = 5000,
    newton_max_iter: int = 25,
    coupling_tol: float = 1e-2,
    linear_method: str = "auto",
    on_failure: str = "raise",
    progress=None,
    geometry: str = "axisymmetric",
    outflow_start: str = "auto",
    _final_state: Optional[dict] = None,
):
    """Simulate the transient passage of a Kelvin–Voigt cell (``scene`` = ``"inflow"`` | ``"outflow"``).

    Parameters
    ----------
    radius_um, emodulus_pa
        Undeformed cell radius [µm] and Young's modulus E [Pa] (μ = E/3).
    viscosity_pa_s
        Cell viscosity η_c [Pa s] (τ = η_c/E, (3.7)); required (0 = elastic).
    channel_width_um, flow_rate_ul_s, fluid_consistency_pa_sn, fluid_index, fluid_density_kg_m3
        Square channel width [µm] (the equivalent radius is used), total flow
        rate [µl/s] and the power-law buffer (3.4).
    bulk_modulus_pa
        κ [Pa] (seed 2.15e9) or ``None`` (exactly incompressible).
    inertia
        ``True``: Navier–Stokes (3.1) on the moving mesh; default Stokes.
    mesh_level
        12·2^level elements on the cell's half circumference (as the
        stationary scene); the fluid mesh is graded from there.
    x_start_um, x_end_um
        Start and end of the cell centroid [µm]; defaults
        :data:`DEFAULT_POSITIONS_UM`.
    time_tol
        Local error tolerance per step of the surface shape, relative to
        the cell radius (translation: 10×).
    dt_initial_s, dt_max_s, dt_min_s
        First, largest and smallest time step [s].
    max_travel_radii
        Largest travel of the cell per step, in cell radii.
    ramp_steps
        The inflow is ramped up over ``ramp_steps``·``dt_initial_s`` (inflow scene).
    inflow_profile
        ``"developed"`` (power-law pipe profile of the local funnel radius at
        the ROI inflow plane, which lies in the cylindrical inlet reservoir)
        or ``"chip"`` (the axisymmetric chip-flow solution of
        :func:`rtdc_analysis.sim.chip.solve_chip_flow` probed there).
    chip, roi_um
        :class:`~rtdc_analysis.sim.geometry.ChipGeometry` (default: the
        seed chip with ``channel_width_um``) and the ROI's (x_in, x_out) [µm].
    min_wall_gap_fraction
        Stop when the cell surface comes closer to the wall than this
        fraction of the local radius.
    coupling_tol
        Newton tolerance on the cell displacement per step, relative to
        ``time_tol``·a (default: 1 % of the error tolerance).
    on_failure
        ``"raise"`` (:class:`PassageError` with ``.partial``) or ``"return"``
        (the partial result, ``parameters["complete"] = False``).
    outflow_start
        How the outflow's stationary start shape is found: ``"stationary"``
        (the stationary scene's co-moving solver on the same cell mesh),
        ``"settle"`` (this transient solver: an elastic cell released in the
        channel at 0.3 L and carried 60 µm, by when it is stationary: the
        shape does not depend on η_c, §3.4) or ``"auto"`` (stationary, and
        settle where the stationary solver fails, e.g. r ≥ 6 µm at 1 kPa).
    progress
        ``None``, ``True`` (one line per stored state) or a callable
        ``progress(info)`` with keys ``x_um``, ``x_start_um``, ``x_end_um``,
        ``t_s``, ``dt_s``, ``steps``.
    """
    from rtdc_analysis.contour import measure
    from rtdc_analysis.sim.cellmesh import build_cell_channel_mesh
    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid
    from rtdc_analysis.sim.funnel import PassageDomain, mesh_fluid_around_cell, mesh_sizes_um, wall_gap_um
    from rtdc_analysis.sim.geometry import ChipGeometry
    from rtdc_analysis.sim.result import SimulationResult, camera_contour_um
    from rtdc_analysis.sim.scenes import _check_positive, surface_stresses
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

    t_wall0 = time.perf_counter()
    locals_for_settle = dict(
        channel_width_um=channel_width_um, flow_rate_ul_s=flow_rate_ul_s,
        fluid_consistency_pa_sn=fluid_consistency_pa_sn, fluid_index=fluid_index,
        fluid_density_kg_m3=fluid_density_kg_m3, bulk_modulus_pa=bulk_modulus_pa, inertia=inertia,
        mesh_level=mesh_level, time_tol=time_tol, dt_initial_s=dt_initial_s, dt_max_s=dt_max_s, dt_min_s=dt_min_s,
        max_travel_radii=max_travel_radii, ramp_steps=ramp_steps, inflow_profile=inflow_profile, chip=chip,
        roi_um=roi_um, min_wall_gap_fraction=min_wall_gap_fraction, max_steps=max_steps,
        newton_max_iter=newton_max_iter, coupling_tol=coupling_tol, linear_method=linear_method,
        radius_um=radius_um, emodulus_pa=emodulus_pa)
    if scene not in PASSAGE_SCENES:
        raise ValueError(f"scene must be one of {PASSAGE_SCENES}, got {scene!r}")
    if geometry != "axisymmetric":
        raise NotImplementedError(f"the transient passage is axisymmetric; geometry {geometry!r} is not available")
    if on_failure not in ("raise", "return"):
        raise ValueError(f"on_failure must be 'raise' or 'return', got {on_failure!r}")
    radius_um = _check_positive("radius_um", radius_um)
    emodulus_pa = _check_positive("emodulus_pa", emodulus_pa)
    flow_rate_ul_s = _check_positive("flow_rate_ul_s", flow_rate_ul_s)
    channel_width_um = _check_positive("channel_width_um", channel_width_um)
    if viscosity_pa_s is None:
        raise ValueError("the transient scenes need the cell viscosity viscosity_pa_s [Pa s] (the Kelvin–Voigt "
                         "relaxation time τ = η_c/E of (3.7) is what they resolve); pass 0 for an elastic cell")
    eta_c = float(viscosity_pa_s)
    if not (math.isfinite(eta_c) and eta_c >= 0):
        raise ValueError(f"viscosity_pa_s (the cell viscosity) must be ≥ 0, got {viscosity_pa_s!r}")
    for name, v in (("time_tol", time_tol), ("dt_initial_s", dt_initial_s), ("dt_max_s", dt_max_s),
                    ("dt_min_s", dt_min_s), ("max_travel_radii", max_travel_radii)):
        _check_positive(name, v)
    chip = ChipGeometry(channel_width_um=channel_width_um) if chip is None else chip
    domain = PassageDomain(chip, float(roi_um[0]), float(roi_um[1]))
    R_c_um = domain.channel_radius_um
    if radius_um >= 0.95 * R_c_um:
        raise ValueError(f"a cell of radius {radius_um} µm does not fit into the channel of equivalent radius "
                         f"{R_c_um:.3f} µm")
    x0_um, x1_um = DEFAULT_POSITIONS_UM[scene]
    x0_um = x0_um if x_start_um is None else float(x_start_um)
    x1_um = x1_um if x_end_um is None else float(x_end_um)
    margin = 2.0 * radius_um
    if not (domain.x_in_um + margin < x0_um < x1_um < domain.x_out_um - margin):
        raise ValueError(f"start {x0_um} µm and end {x1_um} µm must be increasing and at least {margin:g} µm "
                         f"inside the ROI [{domain.x_in_um:g}, {domain.x_out_um:g}] µm")

    fluid = PowerLawFluid(fluid_consistency_pa_sn, fluid_index, fluid_density_kg_m3)
    forms = NavierStokesForms(fluid, "axisymmetric", inertia=inertia)
    Q = flow_rate_ul_s * 1e-9
    inflow = _inflow_profile(domain, Q, fluid, inflow_profile)
    material = NeoHookeanKelvinVoigt(emodulus_pa, bulk_modulus_pa, eta_c, "axisymmetric")
    cell_mesh = build_cell_channel_mesh(radius_um, R_c_um, level=mesh_level)
    cell = PassageCell(cell_mesh.cell, material)
    a = cell.radius_m
    sizes = mesh_sizes_um(mesh_level, radius_um, R_c_um)
    u_mean_channel = Q / (math.pi * (R_c_um * 1e-6) ** 2)
    apparent_viscosity = float(fluid.viscosity_at_shear_rate_pa_s(4.0 * u_mean_channel / (R_c_um * 1e-6)))
    kv_on = eta_c > 0.0
    log = (lambda s: print(s, flush=True)) if progress is True else None
    callback = progress if callable(progress) else None

    parameters = {
        "scene": scene, "geometry": "axisymmetric", "radius_um": radius_um, "emodulus_pa": emodulus_pa,
        "viscosity_pa_s": eta_c, "relaxation_time_s": material.relaxation_time_s,
        "channel_width_um": channel_width_um, "channel_radius_um": R_c_um, "channel_length_um": chip.channel_length_um,
        "flow_rate_ul_s": flow_rate_ul_s, "fluid_consistency_pa_sn": fluid_consistency_pa_sn,
        "fluid_index": fluid_index, "fluid_density_kg_m3": fluid_density_kg_m3, "bulk_modulus_pa": bulk_modulus_pa,
        "inertia": bool(inertia), "mesh_level": int(mesh_level), "element_sizes_um": sizes,
        "roi_um": [domain.x_in_um, domain.x_out_um], "inlet_x_um": 0.0, "outlet_x_um": chip.channel_length_um,
        "x_start_um": x0_um, "x_end_um": x1_um, "time_tol": time_tol, "dt_initial_s": dt_initial_s,
        "dt_max_s": dt_max_s, "max_travel_radii": max_travel_radii, "inflow_profile": inflow_profile,
        "n_cell_dofs": int(cell.basis.N), "time_scheme": "BDF2 (variable step), monolithic Newton per step",
        "elements": "Taylor-Hood P2/P1 fluid remeshed per step, mixed P2/P1 neo-Hookean cell (Lagrangian)",
    }

    # ---- initial state ------------------------------------------------------------------
    solid0 = cell.translation_state(x0_um * 1e-6)
    velocity0 = 0.0
    if scene == "outflow":
        if outflow_start not in ("auto", "stationary", "settle"):
            raise ValueError(f"outflow_start must be 'auto', 'stationary' or 'settle', got {outflow_start!r}")
        start_error = None
        if outflow_start in ("auto", "stationary"):
            try:
                solid0, velocity0, stat_info = _stationary_start(cell, cell_mesh, material, fluid, Q, R_c_um, a,
                                                                 x0_um, apparent_viscosity, linear_method,
                                                                 inertia=inertia)
                stat_info["outflow_start"] = "stationary scene"
            except FSIError as exc:
                if outflow_start == "stationary":
                    raise
                start_error = exc
        if outflow_start == "settle" or start_error is not None:
            settle_kwargs = {k: v for k, v in locals_for_settle.items()}
            solid0, velocity0, stat_info = _settled_start(cell, x0_um, settle_kwargs, chip)
            stat_info["outflow_start"] = "settled in the channel" + (
                f" (the stationary solver failed: {start_error.reason})" if start_error is not None else "")
        parameters.update(stat_info)
        ramp_time = 0.0
    else:
        ramp_time = ramp_steps * dt_initial_s
    parameters["ramp_time_s"] = ramp_time
    S0 = cell.isochoric_stress(solid0) if kv_on else None
    ref_volume = cell.volume_m3(cell.translation_state(0.0))
    # virtual history: at rest (inflow) or steady translation at the stationary velocity (outflow)
    drift = np.zeros(cell.basis.N)
    drift[cell.node_dofs[0]] = velocity0
    states = [_State(-2 * dt_initial_s, solid0 - 2 * dt_initial_s * drift, S0, dt_initial_s),
              _State(-dt_initial_s, solid0 - dt_initial_s * drift, S0, dt_initial_s),
              _State(0.0, solid0, S0, dt_initial_s)]

    rows, contours, meridians, surfaces, history = [], [], [], [], []
    transfer = None
    newton_tol_m = coupling_tol * time_tol * a

    def record(state: _State, sol: StepSolution, space: FluidSpace, velocity_m_s: float, info: dict):
        meridian = cell.meridian_m(state.solid) * 1e6
        contour = camera_contour_um(meridian)
        cx = cell.centroid_x_m(state.solid)
        surf = surface_stresses(SimpleNamespace(intorder=space.intorder),
                                SimpleNamespace(fluid_mesh=sol.fluid_mesh, fluid_basis=sol.fluid_basis,
                                                fluid_state=sol.fluid),
                                cx, fluid)
        vol = cell.volume_m3(state.solid)
        x_if = cell.interface_positions(state.solid) * 1e6
        gap = wall_gap_um(domain, x_if)
        row = {"time_s": state.t, "x_um": cx * 1e6, "velocity_m_s": velocity_m_s,
               "volume_um3": vol * 1e18, "volume_change": vol / ref_volume - 1.0,
               "wall_gap_um": gap, "local_radius_um": float(domain.radius_um(cx * 1e6)),
               **_surface_summary(surf), **info}
        rows.append(row)
        contours.append(contour)
        meridians.append(meridian)
        surfaces.append(surf)

    def partial_result(reason: str, message: str):
        return _result(scene, parameters, rows, contours, meridians, surfaces, history, measure,
                       complete=False, failure=(reason, message), wall_time=time.perf_counter() - t_wall0)

    def fail(reason: str, message: str, residual_history=()):
        part = partial_result(reason, message)
        if log:
            log(f"[{scene}] stopped: {message} [{reason}]")
        if on_failure == "return":
            return part
        raise PassageError(message, reason, history, residual_history, partial=part)

    # the state at t = 0 as the first row (fluid solved with the cell held in its initial motion)
    space = _new_space(cell, domain, inflow, sizes, states[-1].solid, mesh_fluid_around_cell)
    z0 = space.full_state(np.zeros(space.free.size), np.full(space.coupled_f.size, 0.0), inflow_ramp(0.0, ramp_time))
    z0[space.coupled_f[np.isin(space.coupled_f, space.node_dofs[0])]] = velocity0
    if scene == "inflow":
        # the flow at t = 0 is zero (ramp); the Newton start of the first step is the fluid at full flow
        fluid_start = _solve_fluid_only(space, forms, space.full_state(np.zeros(space.free.size), z0[space.coupled_f], 1.0),
                                        linear_method=linear_method, start_viscosity_pa_s=apparent_viscosity)
        z_record = space.full_state(np.zeros(space.free.size), z0[space.coupled_f], 0.0)
    else:
        fluid_start = _solve_fluid_only(space, forms, z0, linear_method=linear_method,
                                        start_viscosity_pa_s=apparent_viscosity)
        z_record = fluid_start
    sol0 = StepSolution(states[-1].solid, z_record, space.mesh0, space.basis0, 0, [], 0.0)
    record(states[-1], sol0, space, velocity0, {"dt_s": 0.0, "newton_iterations": 0, "error_estimate": 0.0,
                                                 "mesh_elements": space.fluid_mesh.n_elements})
    transfer = FieldTransfer(space, space.mesh0, fluid_start)
    transfer_ramp = 1.0  # the inflow ramp of the transferred field (the start field is at full flow)
    prev_space_positions = cell.interface_positions(states[-1].solid)
    if callback:
        callback({"x_um": x0_um, "x_start_um": x0_um, "x_end_um": x1_um, "t_s": 0.0, "dt_s": 0.0, "steps": 0})

    dt = dt_initial_s
    steps = 0
    rejected = 0
    t_assembly = 0.0
    while True:
        if steps >= max_steps:
            return fail("too many steps", f"{max_steps} steps did not bring the cell to x = {x1_um} µm")
        s_n, s_p, s_pp = states[-1], states[-2], states[-3]
        # cap by travel (from the current velocity estimate)
        v_est = abs(rows[-1]["velocity_m_s"]) if rows else 0.0
        if v_est > 0:
            dt = min(dt, max_travel_radii * a / v_est)
        dt = min(dt, dt_max_s)
        a0, a1, a2 = bdf2_coefficients(dt, s_n.dt)
        cw = extrapolation_weights(dt, s_n.dt, s_p.dt)
        solid_pred = cw[0] * s_n.solid + cw[1] * s_p.solid + cw[2] * s_pp.solid
        history_solid = a1 * s_n.solid + a2 * s_p.solid
        t_new = s_n.t + dt
        kv_star = None
        if kv_on:
            kv_star = -(a1 * s_n.stress_iso + a2 * s_p.stress_iso) / a0
        step_info = {"t_s": t_new, "dt_s": dt}
        t_step0 = time.perf_counter()
        try:
            if_pred = cell.interface_positions(solid_pred)
            gap = wall_gap_um(domain, if_pred * 1e6)
            if gap < min_wall_gap_fraction * float(domain.radius_um(if_pred[0].mean() * 1e6)):
                raise StepFailed(f"the predicted cell surface comes within {gap:.3f} µm of the wall", "near wall")
            try:
                space = _new_space(cell, domain, inflow, sizes, solid_pred, mesh_fluid_around_cell)
            except ValueError as exc:
                raise StepFailed(f"remeshing failed: {exc}", "inverted fluid element")
            # Newton start for the fluid: the old field shifted with the cell (ALE extension of the
            # predicted interface increment), which is also u_prev at the node positions of tⁿ
            back = space.motion.extend(if_pred - prev_space_positions)
            X = space.mesh0.doflocs
            pts_prev = X - back
            ramp_new = float(inflow_ramp(t_new, ramp_time))
            scale = ramp_new / transfer_ramp if transfer_ramp > 0 else 1.0
            vel_prev = transfer.velocity(pts_prev)
            guess = np.zeros(space.N)
            guess[space.node_dofs] = scale * vel_prev
            guess[space.pressure_vertex_dofs] = scale**fluid.n * transfer.pressure(
                space.mesh0.doflocs[:, : space.mesh0.nvertices] - back[:, : space.mesh0.nvertices])
            inertia_terms = None
            if inertia:
                u_prev_dofs = np.zeros(space.iu.size)
                pos = np.empty(space.N, dtype=np.int64)
                pos[space.iu] = np.arange(space.iu.size)
                u_prev_dofs[pos[space.node_dofs]] = vel_prev

                def inertia_terms(mesh, _u=u_prev_dofs, _back=back, _dt=dt, _pos=pos):
                    corr = mesh.doflocs - space.mesh0.doflocs
                    wm = np.zeros(space.iu.size)
                    wm[_pos[space.node_dofs]] = (_back + corr) / _dt
                    return {"u_previous": _u, "dt_s": _dt, "frame_velocity": wm}

            sol = _solve_step(cell, space, forms, a0=a0, solid_history_m=history_solid, solid_guess=solid_pred,
                              fluid_guess=guess, ramp=ramp_new, kv_star=kv_star,
                              interface_reference_m=if_pred, newton_tol_m=newton_tol_m,
                              max_iter=newton_max_iter, linear_method=linear_method, inertia_terms=inertia_terms)
        except StepFailed as exc:
            steps_failed = {"accepted": False, "reason": exc.reason, "message": str(exc), **step_info,
                            "residual_history": exc.residual_history}
            history.append(steps_failed)
            if exc.reason == "near wall":
                return fail("cell touches wall", str(exc), exc.residual_history)
            dt *= 0.5
            rejected += 1
            if dt < dt_min_s:
                return fail("time step too small",
                            f"the step fell below {dt_min_s:g} s at t = {s_n.t:.4g} s, x = {rows[-1]['x_um']:.2f} µm "
                            f"after: {exc} [{exc.reason}]", exc.residual_history)
            continue
        t_step = time.perf_counter() - t_step0
        # local error estimate (shape and translation of the surface)
        w_c = cell.interface_displacement(sol.solid)
        w_p = cell.interface_displacement(solid_pred)
        diff = bdf2_error_factor(dt, s_n.dt, s_p.dt) * (w_c - w_p)
        trans = float(np.mean(diff[0]))
        shape = diff.copy()
        shape[0] -= trans
        err = max(float(np.max(np.abs(shape))) / (time_tol * a), abs(trans) / (10.0 * time_tol * a))
        entry = {"accepted": err <= 1.0, "error_estimate": err, "newton_iterations": sol.newton_iterations,
                 "factorisations": sol.factorisations,
                 "residual_history": sol.residual_history, "mesh_correction_um": sol.mesh_correction_m * 1e6,
                 "mesh_elements": space.fluid_mesh.n_elements, "step_wall_s": t_step, **step_info}
        history.append(entry)
        factor = min(2.0, max(0.2, 0.9 * (1.0 / max(err, 1e-12)) ** (1.0 / 3.0)))
        if err > 1.0:
            rejected += 1
            dt *= min(factor, 0.7)
            if dt < dt_min_s:
                return fail("time step too small", f"the error estimate needs a step below {dt_min_s:g} s")
            continue
        # accept
        steps += 1
        S_new = cell.isochoric_stress(sol.solid) if kv_on else None
        new = _State(t_new, sol.solid, S_new, dt)
        x_new = cell.centroid_x_m(new.solid)
        x_old = rows[-1]["x_um"] * 1e-6
        xc_pp = cell.centroid_x_m(s_p.solid)
        velocity = a0 * x_new + a1 * x_old + a2 * xc_pp
        states = [s_p, s_n, new]
        try:
            record(new, sol, space, velocity, {"dt_s": dt, "newton_iterations": sol.newton_iterations,
                                               "error_estimate": err, "mesh_elements": space.fluid_mesh.n_elements})
        except Exception as exc:  # noqa: BLE001 - skfem raises a bare Exception when it cannot invert a curved element
            x_fail = cell.centroid_x_m(new.solid) * 1e6
            return fail("distorted surface element",
                        f"the surface stresses could not be evaluated at x = {x_fail:.2f} µm "
                        f"(a curved fluid element on the cell surface is too distorted): {exc}")
        transfer = FieldTransfer(space, sol.fluid_mesh, sol.fluid)
        transfer_ramp = ramp_new
        prev_space_positions = cell.interface_positions(new.solid)
        x_um_now = x_new * 1e6
        if log:
            d_now = float(measure([contours[-1]], pixel_size_um=1.0)["deform"].iloc[0])
            log(f"[{scene}] t = {t_new * 1e3:.4f} ms, x = {x_um_now:8.2f} µm, dt = {dt * 1e6:.2f} µs, "
                f"D = {d_now:.5f}, Newton {sol.newton_iterations}, err {err:.2f}, {t_step:.2f} s")
        if callback:
            callback({"x_um": x_um_now, "x_start_um": x0_um, "x_end_um": x1_um, "t_s": t_new, "dt_s": dt,
                      "steps": steps})
        gap = rows[-1]["wall_gap_um"]
        if gap < min_wall_gap_fraction * rows[-1]["local_radius_um"]:
            return fail("cell touches wall", f"the cell surface comes within {gap:.3f} µm of the wall at "
                                             f"x = {x_um_now:.2f} µm")
        if x_um_now >= x1_um:
            break
        dt *= factor
    parameters.update({"steps": steps, "rejected_steps": rejected, "wall_time_s": time.perf_counter() - t_wall0,
                       "reference_volume_um3": ref_volume * 1e18})
    if _final_state is not None:
        _final_state.update(solid=states[-1].solid.copy(), velocity_m_s=float(rows[-1]["velocity_m_s"]),
                            x_um=float(rows[-1]["x_um"]), deform=np.asarray(
                                measure(contours[-6:], pixel_size_um=1.0)["deform"]), x_tail_um=np.array(
                                [r["x_um"] for r in rows[-6:]]))
    return _result(scene, parameters, rows, contours, meridians, surfaces, history, measure, complete=True)


def _new_space(cell, domain, inflow, sizes, solid_state, mesher):
    if_pos = cell.interface_positions(solid_state)
    nv = cell.interface_vertices.size
    V, M = if_pos[:, :nv].copy(), if_pos[:, nv:]
    V[1, 0] = V[1, -1] = 0.0
    fm = mesher(domain, V, M, sizes_um=sizes)
    return FluidSpace(fm, cell, inflow)


def _surface_summary(surf: pd.DataFrame) -> dict:
    """Per-state summary of the surface stresses (seed Fig. 3.5): range of p − p_avg and of the shear stress."""
    p = surf["pressure_pa"].to_numpy()
    s = surf["shear_stress_pa"].to_numpy()
    return {"surface_pressure_min_pa": float(p.min()), "surface_pressure_max_pa": float(p.max()),
            "surface_shear_mean_pa": float(np.mean(np.abs(s))), "surface_shear_max_pa": float(np.max(np.abs(s)))}


def _result(scene, parameters, rows, contours, meridians, surfaces, history, measure, *, complete: bool,
            failure=None, wall_time=None):
    from rtdc_analysis.sim.result import SimulationResult

    params = dict(parameters)
    params["complete"] = bool(complete)
    params["stored_states"] = len(rows)
    if failure is not None:
        params["failure_reason"], params["failure_message"] = failure
    if wall_time is not None:
        params["wall_time_s"] = wall_time
    table = pd.DataFrame(rows)
    if contours:
        shape = measure(contours, pixel_size_um=1.0).reset_index(drop=True)
        table = pd.concat([table.reset_index(drop=True), shape], axis=1)
    return SimulationResult(scene, params, table, list(contours), list(meridians), list(surfaces), list(history))


#: travel [µm] of the elastic cell released in the channel for the outflow's settled start: it
#: follows the flow within η_f/μ ≈ 20 µs (≈ 4 µm); D is checked to be stationary at the end
_SETTLE_DISTANCE_UM = 60.0
#: largest relative spread of D over the last five settling steps: large soft cells (r = 7 µm, E = 1 kPa,
#: D ≈ 0.052) still creep by ~0.4 % per 30 µm after 60 µm, so their outflow starts from a shape within 1 %
_SETTLE_TOLERANCE = 1e-2


def _settled_start(cell: PassageCell, x0_um: float, kwargs: dict, chip):
    """The stationary shape from this solver: an elastic cell released at rest at 0.3 L and carried 60 µm.

    An elastic cell (η_c = 0) follows the channel flow within the fluid's own
    relaxation time η_f/μ ≈ 20 µs (≈ 4 µm of travel); the last states are
    checked to be stationary (D changing by < 1 % over the last five
    steps, ``_SETTLE_TOLERANCE``), else FSIError("settling did not become
    stationary"); the spread is recorded as ``settling_deform_change``. Returns
    (solid state translated to x₀, velocity, parameters to record).
    """
    t0 = time.perf_counter()
    kw = dict(kwargs)
    radius_um, emodulus_pa = kw.pop("radius_um"), kw.pop("emodulus_pa")
    x_s = 0.3 * chip.channel_length_um
    out: dict = {}
    simulate_passage("inflow", radius_um, emodulus_pa, viscosity_pa_s=0.0, x_start_um=x_s,
                     x_end_um=x_s + _SETTLE_DISTANCE_UM, on_failure="raise", progress=None, _final_state=out, **kw)
    D = out["deform"]
    change = float(np.ptp(D) / max(np.mean(D), 1e-12))
    if change > _SETTLE_TOLERANCE:
        raise FSIError(f"the elastic cell released in the channel was not stationary after "
                       f"{_SETTLE_DISTANCE_UM:g} µm (D varies by {change:.2%} over the last steps)",
                       "settling did not become stationary")
    solid = out["solid"].copy()
    solid[cell.node_dofs[0]] += (x0_um - out["x_um"]) * 1e-6
    return solid, out["velocity_m_s"], {"stationary_velocity_m_s": out["velocity_m_s"],
                                        "settling_wall_time_s": time.perf_counter() - t0,
                                        "settling_deform_change": change}


def _stationary_start(cell, cell_mesh, material, fluid, Q, R_c_um, a, x0_um, apparent_viscosity, linear_method,
                      inertia=False):
    """The stationary scene's state on the same cell mesh, translated to x₀ (the outflow's start).

    Returns (solid state, cell velocity [m/s], parameters to record).
    """
    from rtdc_analysis.sim.fluid import NavierStokesForms
    from rtdc_analysis.sim.fsi import CoMovingFluid, MeshMotion, StationaryCell, solve_stationary_fsi
    from rtdc_analysis.sim.scenes import pipe_profile

    profile, u_mean, u_max = pipe_profile(Q, R_c_um * 1e-6, fluid.n)
    forms = NavierStokesForms(fluid, "axisymmetric", inertia=inertia)
    co_fluid = CoMovingFluid(cell_mesh.fluid, forms, profile, interface_nodes=cell_mesh.fluid_interface_nodes,
                             linear_method=linear_method)
    st_cell = StationaryCell(cell_mesh.cell, replace(material, viscosity_pa_s=0.0),
                             interface_nodes=cell_mesh.cell_interface_nodes, centre_node=cell_mesh.cell_centre_node,
                             linear_method=linear_method)
    motion = MeshMotion(cell_mesh.fluid, cell_mesh.fluid_interface_nodes, linear_method=linear_method)
    t0 = time.perf_counter()
    state = solve_stationary_fsi(cell_mesh, co_fluid, st_cell, motion, emodulus_pa=material.emodulus_pa,
                                 u_mean_m_s=u_mean, apparent_viscosity_pa_s=apparent_viscosity)
    # the stationary cell's DOF vector lives on the same mesh and the same composite element
    solid = np.asarray(state.solid_state, float).copy()
    if solid.shape != (cell.basis.N,):
        raise RuntimeError("the stationary cell's state does not match the passage cell's mesh")
    solid[cell.node_dofs[0]] += x0_um * 1e-6
    return solid, float(state.velocity_m_s), {
        "stationary_velocity_m_s": float(state.velocity_m_s),
        "stationary_coupling_iterations": int(state.coupling_iterations),
        "stationary_wall_time_s": time.perf_counter() - t0,
    }
