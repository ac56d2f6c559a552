"""Power-law Navier–Stokes building blocks (seed §3.2.1, equations (3.1)–(3.4)).

SI units throughout: m, s, Pa, kg/m³.

API
---
:class:`PowerLawFluid`
    ``PowerLawFluid(consistency_pa_sn=0.4057, flow_index=0.6039, density_kg_m3=1000.0)``: the
    measurement buffer of (3.4), η = m·γ̇^(n−1) with the bounded shear rate
    γ̇ = √max(2 S:S, 0.001). ``fluid.viscosity_pa_s(shear_rate_sq_s2)`` and
    ``fluid.viscosity_derivative(shear_rate_sq_s2)`` (dη/d(γ̇²), zero where the
    bound is active) work on any numpy array, hence also inside scikit-fem
    forms. ``PowerLawFluid.newtonian(viscosity_pa_s)`` is the n = 1 case.
:func:`shear_rate_squared_s2`, :func:`bounded_shear_rate_s`
    2 S:S (unbounded) and γ̇ of (3.4) from a velocity gradient array of shape
    ``(d, d, ...)`` (plus the hoop rate u_r/r in the axisymmetric case).
:func:`taylor_hood_basis`
    The P2/P1 (Q2/Q1 on quads/hexes) mixed basis on a scikit-fem mesh.
:func:`velocity_dofs`, :func:`pressure_dofs`, :func:`set_velocity`
    DOF selection in the composite basis (by boundary name, facets or a
    predicate) and Dirichlet values from a function of the coordinates.
:class:`NavierStokesForms`
    ``NavierStokesForms(fluid, geometry="cartesian" | "axisymmetric" |
    "depth-averaged", inertia=True, gap_height_m=None)``
    holds the Newton-linearised steady forms: ``.jacobian`` (BilinearForm) and
    ``.residual`` (LinearForm) on the composite basis, and
    ``.coefficients(basis, x, ...)`` which evaluates the state (velocity,
    pressure, η, dη/dγ̇², strain rate) once per assembly, so the per-basis-
    function form calls stay cheap. ``.assemble(basis, x, ...)`` returns
    ``(J, R)``. ``.pressure_schur_form`` is the 1/η-weighted pressure mass
    matrix used to precondition Krylov solves (see :mod:`.solvers`).

:func:`solve_steady`
    ``solve_steady(ns, basis, x0, free_dofs)``: Newton with a Newtonian warm
    start (and continuation in n if needed); raises ConvergenceError with the
    residual history, never returns an unconverged field.

Weak form (residual, tested with (v, q); ``w`` the geometric weight)::

    R = ∫ [ 2η(γ̇) S(u):S(v) + ρ (c·∇)u·v − p ∇·v − q ∇·u
            + ρ (u − u_prev)/Δt · v − f·v ] w dx

with c = u − w_frame the convective velocity. Boundary terms are not included:
a boundary without a Dirichlet condition is traction free (σ·n = 0,
"do-nothing"), which for developed outflow is the seed's p = 0 (3.13).

Geometries
----------
``"cartesian"``: 2D or 3D, w = 1.
``"axisymmetric"``: the meridian plane, coordinate 0 = x (axial), coordinate 1
= r (radial), velocity (u_x, u_r), no swirl. w = 2πr so that integrals are the
physical 3D integrals (forces in N, flow rates in m³/s); the hoop strain rate
u_r/r enters S:S and the divergence (∂_x u_x + ∂_r u_r + u_r/r). The axis
r = 0 needs u_r = 0 as a Dirichlet condition. Quadrature points never lie on
the axis, so u_r/r is evaluated only where r > 0.

``"depth-averaged"``: a 2D model of a chip of uniform depth h
(``gap_height_m``; Hele-Shaw with in-plane viscous terms, "2.5D"): u is the
depth-averaged in-plane velocity ū, w = h, and two terms are added to the
residual: the wall friction of developed power-law slit flow,
h·K|ū|^(n−1)ū·v with K = m((2n+1)/n)ⁿ(2/h)^(n+1) (12μ/h² for n = 1), and the
depth shear rate in the viscosity, γ̇² = 2 S̄:S̄ + (c|ū|)², c = 2(2n+1)/((n+1)h)
(the gap-averaged |∂u/∂z| of the slit profile); the convective term is
ρ(ū·∇)ū without the profile factor ∫u²dz/(hū²) (≈ 1.2; Re ≈ 0.3, so a
sub-percent effect). Exact for wide, slowly
varying regions (reservoirs); approximate where the width is comparable to h
(the narrow channel) — see benchmarks/README.md for what it gets wrong.

Choice of elements
------------------
Taylor–Hood P2/P1 is inf-sup stable without any stabilisation parameter, so
the discrete problem is consistent (no added streamline/crosswind or pressure
diffusion, which the seed needed with its equal-order P1/P1 COMSOL elements)
and the velocity is second-order accurate: wall shear rates and the normal
stress on a cell surface — what the cell feels — converge one order faster
than with P1 velocities. The channel Reynolds number is ≈ 0.3 (ρ u_mean D_h/η_app of :func:`.flow.developed_flow`),
so the Galerkin convection term needs no upwinding. Cost: about 4× the
velocity DOFs of P1 per element, recovered by needing far fewer elements for
the same accuracy.

Convective velocity
-------------------
By default c = u and the Jacobian contains both (c·∇)δu and (δu·∇)u (exact
Newton). Pass ``frame_velocity`` (e.g. the ALE mesh velocity or the velocity
of a co-moving frame) to use c = u − w_frame, still exact Newton. Pass
``convective`` to freeze c (an Oseen/Picard linearisation: the Jacobian then
only has (c·∇)δu). ``inertia=False`` gives power-law Stokes.

Newton linearisation of the viscous term
----------------------------------------
With g = γ̇² = 2 S(u):S(u) and η' = dη/dg = (n − 1)/2 · η/g (zero where the
bound g ≥ 0.001 s⁻² is active)::

    d/du [2η S(u):S(v)][δu] = 2η S(δu):S(v) + 8 η' (S(u):S(δu)) (S(u):S(v))
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from rtdc_analysis.sim import assembly as fast
from rtdc_analysis.sim import tensors as tn
from rtdc_analysis.sim.assembly import _weight

__all__ = [
    "SHEAR_RATE_SQ_FLOOR_S2",
    "PowerLawFluid",
    "SEED_BUFFER",
    "shear_rate_squared_s2",
    "bounded_shear_rate_s",
    "taylor_hood_basis",
    "NavierStokesForms",
    "GEOMETRIES",
    "PRESSURE_DOF_NAME",
    "velocity_dof_names",
    "velocity_dofs",
    "pressure_dofs",
    "set_velocity",
    "reference_shear_rate_s",
    "solve_steady",
]

#: the bound of (3.4): γ̇² ≥ 0.001 s⁻², i.e. γ̇ ≥ 0.0316 s⁻¹
SHEAR_RATE_SQ_FLOOR_S2 = 1e-3

GEOMETRIES = ("cartesian", "axisymmetric", "depth-averaged")


@dataclass(frozen=True)
class PowerLawFluid:
    """Power-law fluid of (3.4): η = m·γ̇^(n−1), γ̇ = √max(2 S:S, floor).

    Parameters
    ----------
    consistency_pa_sn : fluid consistency coefficient m [Pa sⁿ] (seed: 0.4057)
    flow_index : flow behaviour index n (seed: 0.6039; n = 1 is Newtonian with η = m)
    density_kg_m3 : ρ_f [kg/m³] (seed: 1000)
    shear_rate_sq_floor_s2 : the bound on γ̇² [s⁻²] (seed: 0.001)
    """

    consistency_pa_sn: float = 0.4057
    flow_index: float = 0.6039
    density_kg_m3: float = 1000.0
    shear_rate_sq_floor_s2: float = SHEAR_RATE_SQ_FLOOR_S2

    def __post_init__(self):
        if not (math.isfinite(self.consistency_pa_sn) and self.consistency_pa_sn > 0):
            raise ValueError(f"consistency_pa_sn must be a positive number, got {self.consistency_pa_sn!r}")
        if not (math.isfinite(self.flow_index) and self.flow_index > 0):
            raise ValueError("flow_index (the flow behaviour index n) must be positive (1 is Newtonian), "
                             f"got {self.flow_index!r}")
        if not (math.isfinite(self.density_kg_m3) and self.density_kg_m3 >= 0):
            raise ValueError(f"density_kg_m3 must be >= 0, got {self.density_kg_m3!r}")
        if not (math.isfinite(self.shear_rate_sq_floor_s2) and self.shear_rate_sq_floor_s2 > 0):
            raise ValueError(
                f"shear_rate_sq_floor_s2 must be positive (it keeps η finite for n < 1), "
                f"got {self.shear_rate_sq_floor_s2!r}"
            )

    @classmethod
    def newtonian(cls, viscosity_pa_s: float, density_kg_m3: float = 1000.0) -> "PowerLawFluid":
        """A Newtonian fluid of viscosity ``viscosity_pa_s`` [Pa s] (n = 1)."""
        return cls(consistency_pa_sn=viscosity_pa_s, flow_index=1.0, density_kg_m3=density_kg_m3)

    @property
    def is_newtonian(self) -> bool:
        return self.flow_index == 1.0

    def viscosity_pa_s(self, shear_rate_sq_s2):
        """η [Pa s] at the (unbounded) squared shear rate 2 S:S [s⁻²], (3.4)."""
        g = np.maximum(shear_rate_sq_s2, self.shear_rate_sq_floor_s2)
        if self.is_newtonian:
            return self.consistency_pa_sn + 0.0 * g
        return self.consistency_pa_sn * g ** (0.5 * (self.flow_index - 1.0))

    def viscosity_at_shear_rate_pa_s(self, shear_rate_s):
        """η [Pa s] at a given shear rate γ̇ [1/s] (the bound applied to γ̇²)."""
        shear_rate_s = np.asarray(shear_rate_s, dtype=float)
        return self.viscosity_pa_s(shear_rate_s**2)

    def viscosity_derivative(self, shear_rate_sq_s2):
        """dη/d(γ̇²) [Pa s³]; zero where the bound of (3.4) is active."""
        g = np.asarray(shear_rate_sq_s2, dtype=float)
        if self.is_newtonian:
            return 0.0 * g
        active = g > self.shear_rate_sq_floor_s2
        gb = np.where(active, g, self.shear_rate_sq_floor_s2)
        n = self.flow_index
        return np.where(active, 0.5 * (n - 1.0) * self.consistency_pa_sn * gb ** (0.5 * (n - 3.0)), 0.0)

    def viscosity_and_derivative(self, shear_rate_sq_s2):
        """(η, dη/d(γ̇²)) in one call."""
        return self.viscosity_pa_s(shear_rate_sq_s2), self.viscosity_derivative(shear_rate_sq_s2)


#: the seed's measurement buffer (§3.3.1): m = 0.4057 Pa sⁿ, n = 0.6039, ρ = 1000 kg/m³
SEED_BUFFER = PowerLawFluid()


def shear_rate_squared_s2(grad_u, hoop_rate_s=None):
    """2 S:S [s⁻²] with S = ½(∇u + ∇uᵀ) (3.4), unbounded.

    ``grad_u`` has shape ``(d, d, ...)`` with ``grad_u[i, j] = ∂u_i/∂x_j``;
    ``hoop_rate_s`` is u_r/r for axisymmetric flow (the S_θθ component).
    """
    grad_u = np.asarray(grad_u, dtype=float)
    S = tn.sym(grad_u)
    out = 2.0 * np.einsum("ij...,ij...->...", S, S)
    if hoop_rate_s is not None:
        out = out + 2.0 * np.asarray(hoop_rate_s) ** 2
    return out


def bounded_shear_rate_s(grad_u, hoop_rate_s=None, floor_s2=SHEAR_RATE_SQ_FLOOR_S2):
    """γ̇ = √max(2 S:S, 0.001) [1/s] of (3.4)."""
    return np.sqrt(np.maximum(shear_rate_squared_s2(grad_u, hoop_rate_s), floor_s2))


_TAYLOR_HOOD = {
    # mesh class name -> (velocity element, pressure element) names in skfem
    "MeshTri1": ("ElementTriP2", "ElementTriP1"),
    "MeshTri2": ("ElementTriP2", "ElementTriP1"),
    "MeshQuad1": ("ElementQuad2", "ElementQuad1"),
    "MeshQuad2": ("ElementQuad2", "ElementQuad1"),
    "MeshTet1": ("ElementTetP2", "ElementTetP1"),
    "MeshTet2": ("ElementTetP2", "ElementTetP1"),
    "MeshHex1": ("ElementHex2", "ElementHex1"),
    "MeshHex2": ("ElementHex2", "ElementHex1"),
}


def taylor_hood_basis(mesh, intorder: Optional[int] = None):
    """Composite Taylor–Hood basis (vector P2 velocity × P1 pressure) on ``mesh``.

    Returns a scikit-fem ``CellBasis``; ``basis.split_indices()`` gives the
    velocity and pressure DOF indices, ``basis.split_bases()`` the two bases.
    """
    import skfem

    name = type(mesh).__name__
    if name not in _TAYLOR_HOOD:
        raise ValueError(f"no Taylor–Hood pair for mesh type {name}; use triangles, quads, tetrahedra or hexahedra")
    ev, ep = (getattr(skfem, e) for e in _TAYLOR_HOOD[name])
    element = skfem.ElementVector(ev()) * ep()
    kw = {} if intorder is None else {"intorder": intorder}
    return skfem.Basis(mesh, element, **kw)


#: scikit-fem's DOF name of the pressure in the composite basis
PRESSURE_DOF_NAME = "u^2"


def velocity_dof_names(dim: int) -> list[str]:
    """scikit-fem's DOF names of the velocity components 0..dim-1 in the composite basis."""
    return [f"u^{k + 1}^1" for k in range(dim)]


def velocity_dofs(basis, where=None, components=None) -> np.ndarray:
    """Indices of velocity DOFs of ``components`` (default all) on ``where``.

    ``where``: None (every DOF of the mesh), a boundary name of the mesh, an
    array of boundary facet indices, or a callable of the coordinates ``x``
    (shape (d, n)) that selects facets (as ``basis.get_dofs``).
    """
    dim = basis.mesh.dim()
    comps = range(dim) if components is None else np.atleast_1d(components)
    names = velocity_dof_names(dim)
    view = _dofs_view(basis, where)
    return np.unique(np.concatenate([view.all(names[int(k)]) for k in comps]).astype(np.int64))


def pressure_dofs(basis, where=None) -> np.ndarray:
    """Indices of the pressure DOFs (P1: nodal) on ``where`` (see :func:`velocity_dofs`)."""
    view = _dofs_view(basis, where)
    return np.unique(view.all(PRESSURE_DOF_NAME).astype(np.int64))


def _dofs_view(basis, where):
    # basis.get_dofs() without arguments means *boundary* DOFs in scikit-fem
    return basis.get_dofs(elements=True) if where is None else basis.get_dofs(where)


def set_velocity(basis, x, where, velocity_m_s) -> np.ndarray:
    """Write the velocity ``velocity_m_s(X) -> (d, n)`` into the DOFs on ``where`` of ``x``.

    Nodal interpolation at the DOF locations (exact for P2 of quadratic
    profiles). Returns the indices written (for the Dirichlet set).
    """
    dim = basis.mesh.dim()
    written = []
    for k in range(dim):
        d = velocity_dofs(basis, where, k)
        if len(d):
            x[d] = np.asarray(velocity_m_s(basis.doflocs[:, d]), dtype=float)[k]
        written.append(d)
    return np.unique(np.concatenate(written))


class NavierStokesForms:
    """Newton-linearised steady power-law Navier–Stokes (3.1)–(3.4) on Taylor–Hood P2/P1.

    Parameters
    ----------
    fluid : :class:`PowerLawFluid`
    geometry : ``"cartesian"`` (2D/3D) or ``"axisymmetric"`` (meridian plane
        x–r, weight 2πr, hoop terms u_r/r)
    inertia : include ρ(c·∇)u (Navier–Stokes); ``False`` gives power-law Stokes

    Use::

        ns = NavierStokesForms(fluid, "axisymmetric")
        J, R = ns.assemble(basis, x)            # basis = taylor_hood_basis(mesh)
        # or, equivalently, with skfem.asm:
        w = ns.coefficients(basis, x)
        J = skfem.asm(ns.jacobian, basis, **w); R = skfem.asm(ns.residual, basis, **w)

    ``x`` is the full composite DOF vector (velocity then pressure, in the
    basis' ordering). Optional keywords of :meth:`coefficients`/:meth:`assemble`:
    ``frame_velocity`` (DOF vector of the velocity basis, or an array of
    shape (d, nelems, nqp): c = u − w_frame), ``convective`` (frozen c, same
    formats), ``body_force_n_m3`` (f, shape (d,) or (d, nelems, nqp)),
    ``u_previous`` and ``dt_s`` (backward-Euler time derivative ρ(u − u_prev)/Δt).
    """

    def __init__(self, fluid: PowerLawFluid, geometry: str = "cartesian", inertia: bool = True,
                 gap_height_m: Optional[float] = None):
        if geometry not in GEOMETRIES:
            raise ValueError(f"geometry must be one of {GEOMETRIES}, got {geometry!r}")
        if (geometry == "depth-averaged") != (gap_height_m is not None):
            raise ValueError("geometry='depth-averaged' needs gap_height_m (and only it takes one)")
        if gap_height_m is not None and not (math.isfinite(gap_height_m) and gap_height_m > 0):
            raise ValueError(f"gap_height_m must be positive, got {gap_height_m!r}")
        self.gap_height_m = None if gap_height_m is None else float(gap_height_m)
        if not isinstance(fluid, PowerLawFluid):
            raise TypeError("fluid must be a PowerLawFluid")
        self.fluid = fluid
        self.geometry = geometry
        self.inertia = bool(inertia) and fluid.density_kg_m3 > 0
        self.axisymmetric = geometry == "axisymmetric"
        self.depth_averaged = geometry == "depth-averaged"
        if self.depth_averaged:
            n, h = fluid.flow_index, self.gap_height_m
            # mean |∂u/∂z| of the power-law slit profile per unit depth-averaged speed
            self.gap_shear_per_speed = 2.0 * (2.0 * n + 1.0) / ((n + 1.0) * h)
            # wall friction of developed power-law slit flow: G h = K |ū|^(n−1) ū · h
            self.friction_k = fluid.consistency_pa_sn * ((2.0 * n + 1.0) / n) ** n * (2.0 / h) ** (n + 1.0)
            # the speed at which the wall shear rate reaches the bound of (3.4)
            self.friction_speed_floor = math.sqrt(fluid.shear_rate_sq_floor_s2) * n * h / (2.0 * (2.0 * n + 1.0))
        self.jacobian, self.residual, self.pressure_schur_form = self._build_forms()

    # -- state evaluation, once per assembly ---------------------------------------
    def coefficients(
        self,
        basis,
        x,
        *,
        frame_velocity=None,
        convective=None,
        body_force_n_m3=None,
        u_previous=None,
        dt_s=None,
    ) -> dict:
        """Keyword arguments for ``skfem.asm(ns.jacobian | ns.residual, basis, **kw)``."""
        if frame_velocity is not None and convective is not None:
            raise ValueError("give either frame_velocity (c = u − w) or a frozen convective velocity, not both")
        x = np.asarray(x, dtype=float)
        A = fast.assembly_data(basis)
        if x.shape != (A["N"],):
            raise ValueError(f"state vector has shape {x.shape}, the basis has {A['N']} DOFs")
        u, p = fast.interpolate(A, x)
        X = A["x"]
        axi = self.axisymmetric
        if axi and np.any(X[1] <= 0):
            raise ValueError("axisymmetric geometry: the mesh must lie in r = x[1] >= 0")
        grad_u = np.asarray(u.grad)
        S_u = tn.sym(grad_u)
        hoop_u = np.asarray(u)[1] / X[1] if axi else None
        g = 2.0 * tn.sym_inner(grad_u, grad_u)
        if axi:
            g = g + 2.0 * hoop_u**2
        speed_sq = tn.dot(np.asarray(u), np.asarray(u))
        fric, dfric = 0.0 * speed_sq, 0.0 * speed_sq
        if self.depth_averaged:
            g = g + self.gap_shear_per_speed**2 * speed_sq
            fric, dfric = self._friction(speed_sq)
        eta, deta = self.fluid.viscosity_and_derivative(g)

        def field(arr, what):
            arr = np.asarray(arr, dtype=float)
            if arr.ndim == 1:
                iu = A["iu"]
                if arr.shape[0] != iu.size:
                    raise ValueError(f"{what}: DOF vector of length {arr.shape[0]}, velocity basis has {iu.size}")
                full = np.zeros(A["N"])
                full[iu] = arr
                return np.asarray(fast.interpolate(A, full)[0])
            return np.broadcast_to(arr, u.shape) if arr.shape != u.shape else arr

        flags = np.zeros(3)  # [convective depends on u, frozen convective given, transient]
        c = np.asarray(u)
        if convective is not None:
            c = field(convective, "convective")
            flags[1] = 1.0
        elif frame_velocity is not None:
            c = np.asarray(u) - field(frame_velocity, "frame_velocity")
            flags[0] = 1.0
        else:
            flags[0] = 1.0
        inv_dt = 0.0
        u_prev = np.zeros_like(np.asarray(u))
        if (u_previous is None) != (dt_s is None):
            raise ValueError("a time step needs both u_previous and dt_s")
        if dt_s is not None:
            if not dt_s > 0:
                raise ValueError(f"dt_s must be positive, got {dt_s!r}")
            inv_dt = 1.0 / dt_s
            u_prev = field(u_previous, "u_previous")
        f = np.zeros_like(np.asarray(u))
        if body_force_n_m3 is not None:
            bf = np.asarray(body_force_n_m3, dtype=float)
            if bf.ndim == 1:
                bf = bf[:, None, None]
            f = np.broadcast_to(bf, u.shape).copy()
        return {
            "u": u,
            "p": p,
            "eta": eta,
            "deta": deta,
            "strain": S_u,
            "hoop": hoop_u if axi else np.zeros_like(eta),
            "conv": c,
            "u_prev": u_prev,
            "force": f,
            "inv_dt": inv_dt,
            "newton_conv": float(flags[0]),
            "fric": fric,
            "dfric": dfric,
        }

    def _friction(self, speed_sq):
        """(α, dα/d|ū|²) of the depth-averaged wall friction α(|ū|) ū (power-law slit law)."""
        n = self.fluid.flow_index
        floor_sq = self.friction_speed_floor**2
        active = speed_sq > floor_sq
        sb = np.where(active, speed_sq, floor_sq)
        alpha = self.friction_k * sb ** (0.5 * (n - 1.0))
        dalpha = np.where(active, 0.5 * (n - 1.0) * alpha / sb, 0.0) if n != 1.0 else 0.0 * sb
        return alpha, dalpha

    def assemble(self, basis, x, *, method: str = "vectorized", **kwargs):
        """(Jacobian CSR matrix, residual vector) at state ``x``.

        ``basis``: a scikit-fem Taylor–Hood basis or geometry data of
        :mod:`.assembly`. ``method="vectorized"`` (default) evaluates the
        decorated :attr:`jacobian`/:attr:`residual` forms for all pairs of local
        basis functions at once (:func:`rtdc_analysis.sim.assembly.navier_stokes`);
        ``method="forms"`` assembles them with ``skfem.asm`` (the reference).
        """
        import skfem

        w = self.coefficients(basis, x, **kwargs)
        if method == "forms":
            return skfem.asm(self.jacobian, basis, **w), skfem.asm(self.residual, basis, **w)
        if method != "vectorized":
            raise ValueError(f"method must be 'vectorized' or 'forms', got {method!r}")
        return fast.navier_stokes(self, fast.assembly_data(basis), w, jacobian=True)

    def assemble_residual(self, basis, x, *, method: str = "vectorized", **kwargs):
        """The residual vector only (cheap: no Jacobian)."""
        import skfem

        w = self.coefficients(basis, x, **kwargs)
        if method == "forms":
            return skfem.asm(self.residual, basis, **w)
        return fast.navier_stokes(self, fast.assembly_data(basis), w, jacobian=False)[1]

    def assemble_schur(self, basis, x, **kwargs):
        """1/η-weighted pressure mass matrix on the pressure basis (Krylov preconditioner)."""
        import skfem

        w = self.coefficients(basis, x, **kwargs)
        pbasis = fast.split_bases(basis)[1]
        return skfem.asm(self.pressure_schur_form, pbasis, eta=w["eta"])

    def assemble_shape_derivative(self, basis, x, **kwargs):
        """∂R/∂X: the residual's derivative with respect to the mesh node positions (CSR, N × d·n_nodes).

        Column ``k·n_nodes + n`` belongs to coordinate k of P2 node n of the
        quadratic mesh; :func:`rtdc_analysis.sim.assembly.shape_derivative`.
        """
        w = self.coefficients(basis, x, **{k: v for k, v in kwargs.items() if k != "frame_rate_s"})
        return fast.shape_derivative(self, fast.assembly_data(basis), w, frame_rate_s=kwargs.get("frame_rate_s", 0.0))

    def assemble_coupled(self, basis, x, *, frame_rate_s: float = 0.0, shape_elements=None, **kwargs):
        """(Jacobian, residual, shape derivative) at ``x`` from one evaluation of the coefficients.

        ``shape_elements``: the elements whose contributions to the shape derivative are wanted (all by default).
        """
        A = fast.assembly_data(basis)
        w = self.coefficients(A, x, **kwargs)
        J, R = fast.navier_stokes(self, A, w, jacobian=True)
        return J, R, fast.shape_derivative(self, A, w, frame_rate_s=frame_rate_s, elements=shape_elements)

    # -- the forms -----------------------------------------------------------------
    def _build_forms(self):
        from skfem import BilinearForm, LinearForm

        axi = self.axisymmetric
        rho = self.fluid.density_kg_m3
        inertia = self.inertia
        newtonian = self.fluid.is_newtonian
        gap = self.gap_height_m
        c2half = 0.5 * self.gap_shear_per_speed**2 if self.depth_averaged else 0.0

        @BilinearForm
        def jacobian(du, dp, v, q, w):
            r = w.x[1]
            gdu, gv = du.grad, v.grad
            du_v, v_v = np.asarray(du), np.asarray(v)
            eta = np.asarray(w["eta"])
            S_u = np.asarray(w["strain"])
            sym_dv = tn.sym_inner(gdu, gv)
            div_du, div_v = tn.trace(gdu), tn.trace(gv)
            if axi:
                sym_dv = sym_dv + du_v[1] * v_v[1] / r**2
                div_du = div_du + du_v[1] / r
                div_v = div_v + v_v[1] / r
            out = 2.0 * eta * sym_dv
            if not newtonian:
                su_du = tn.full_inner(S_u, gdu)
                su_v = tn.full_inner(S_u, gv)
                if axi:
                    hoop = np.asarray(w["hoop"])
                    su_du = su_du + hoop * du_v[1] / r
                    su_v = su_v + hoop * v_v[1] / r
                if gap is not None:
                    su_du = su_du + c2half * tn.dot(np.asarray(w["u"]), du_v)
                out = out + 8.0 * np.asarray(w["deta"]) * su_du * su_v
            if gap is not None:
                u_v = np.asarray(w["u"])
                out = out + np.asarray(w["fric"]) * tn.dot(du_v, v_v)
                out = out + 2.0 * np.asarray(w["dfric"]) * tn.dot(u_v, du_v) * tn.dot(u_v, v_v)
            out = out - dp * div_v - q * div_du
            if inertia:
                adv = tn.grad_dot(gdu, np.asarray(w["conv"]), v_v)
                if w["newton_conv"]:
                    adv = adv + tn.grad_dot(w["u"].grad, du_v, v_v)
                out = out + rho * adv
            if w["inv_dt"]:
                out = out + rho * w["inv_dt"] * tn.dot(du_v, v_v)
            return out * _weight(w.x, axi, gap)

        @LinearForm
        def residual(v, q, w):
            r = w.x[1]
            u = w["u"]
            u_v, v_v, gv = np.asarray(u), np.asarray(v), v.grad
            S_u = np.asarray(w["strain"])
            su_v = tn.full_inner(S_u, gv)
            div_u, div_v = tn.trace(u.grad), tn.trace(gv)
            if axi:
                su_v = su_v + np.asarray(w["hoop"]) * v_v[1] / r
                div_u = div_u + u_v[1] / r
                div_v = div_v + v_v[1] / r
            out = 2.0 * np.asarray(w["eta"]) * su_v - np.asarray(w["p"]) * div_v - q * div_u
            if inertia:
                out = out + rho * tn.grad_dot(u.grad, np.asarray(w["conv"]), v_v)
            if w["inv_dt"]:
                out = out + rho * w["inv_dt"] * tn.dot(u_v - np.asarray(w["u_prev"]), v_v)
            out = out - tn.dot(np.asarray(w["force"]), v_v)
            if gap is not None:
                out = out + np.asarray(w["fric"]) * tn.dot(u_v, v_v)
            return out * _weight(w.x, axi, gap)

        @BilinearForm
        def pressure_schur(p, q, w):
            return p * q / np.asarray(w["eta"]) * _weight(w.x, axi, gap)

        return jacobian, residual, pressure_schur


def reference_shear_rate_s(basis, x) -> float:
    """A typical shear rate of the Dirichlet data: max |u| / (smallest extent of the mesh)."""
    X = basis.mesh.p
    extent = np.min(np.ptp(X, axis=1))
    ux = np.concatenate([x[velocity_dofs(basis, None, k)] for k in range(basis.mesh.dim())])
    umax = float(np.max(np.abs(ux))) if len(ux) else 0.0
    return max(umax / extent, 1.0) if extent > 0 else 1.0


def solve_steady(
    ns: "NavierStokesForms",
    basis,
    x0,
    free_dofs,
    *,
    shear_rate_s: Optional[float] = None,
    linear_method: str = "auto",
    rtol: float = 1e-9,
    max_iter: int = 40,
    krylov: bool = False,
    name: str = "power-law Navier–Stokes",
    progress: bool = False,
    **coefficient_kwargs,
):
    """Steady power-law (Navier–)Stokes by Newton with a Newtonian warm start.

    ``x0`` holds the Dirichlet values (and an initial guess elsewhere, e.g.
    zeros); ``free_dofs`` are the unknowns. For n ≠ 1 the velocity field of a
    Newtonian fluid with η = m·γ̇_ref^(n−1) (γ̇_ref = ``shear_rate_s`` or
    :func:`reference_shear_rate_s`) is solved first: started from rest, the
    bounded viscosity (3.4) is ~10³× too large and the damped Newton creeps.
    If Newton still fails, n is continued from 1 to its value. The Newton is
    :func:`rtdc_analysis.sim.newton.solve_residual`: converged when the
    relative steps of the velocity and the pressure are at most ``rtol``.
    ``krylov=True`` solves with ``amg-krylov`` and the block preconditioner.
    Returns the :class:`~rtdc_analysis.sim.newton.NewtonResult` of the last
    solve, with ``stages`` (list of (n, iterations)) attached; raises
    :class:`~rtdc_analysis.sim.solvers.ConvergenceError` with the history of the
    failed stage — never a partial field.
    """
    from rtdc_analysis.sim.newton import solve_residual
    from rtdc_analysis.sim.solvers import AmgKrylov, ConvergenceError, SaddlePoint

    fluid = ns.fluid
    free_dofs = np.asarray(free_dofs)
    stages = []
    iu_all, ip_all = basis.split_indices()
    is_velocity = np.zeros(basis.N, dtype=bool)
    is_velocity[iu_all] = True
    blocks = [np.flatnonzero(is_velocity[free_dofs]), np.flatnonzero(~is_velocity[free_dofs])]
    blocks = [b for b in blocks if b.size]

    def run(forms, x_start, stage_name):
        solver = linear_method
        if krylov:
            comp = np.zeros(basis.N, dtype=int)
            for k in range(basis.mesh.dim()):
                comp[velocity_dofs(basis, None, k)] = k
            B = np.stack([comp[iu_all] == k for k in range(basis.mesh.dim())], axis=1).astype(float)
            schur = forms.assemble_schur(basis, x_start, **coefficient_kwargs)
            saddle = SaddlePoint(iu_all, ip_all, schur, symmetric=not forms.inertia and forms.fluid.is_newtonian,
                                 near_nullspace=B)
            # inexact Newton: the damping test and the step need far less than a converged linear solve
            solver = AmgKrylov(saddle.restricted(free_dofs), rtol=1e-6)
        result = solve_residual(
            lambda z: forms.assemble_residual(basis, z, **coefficient_kwargs),
            lambda z: forms.assemble(basis, z, **coefficient_kwargs)[0],
            x_start,
            free_dofs=free_dofs,
            blocks=blocks,
            tol=rtol,
            max_iter=max_iter,
            solver=solver,
            equilibrate=not krylov,  # the saddle-point preconditioner is built for the unscaled blocks
            name=f"{name} ({stage_name})",
            progress=progress,
            dim=basis.mesh.dim(),
        )
        stages.append((forms.fluid.flow_index, result.iterations))
        return result

    x = np.array(x0, dtype=float, copy=True)
    if fluid.is_newtonian:
        result = run(ns, x, "Newtonian")
        result.stages = stages
        return result
    gamma = shear_rate_s if shear_rate_s is not None else reference_shear_rate_s(basis, x)
    eta_ref = float(fluid.viscosity_at_shear_rate_pa_s(gamma))
    newtonian = NavierStokesForms(PowerLawFluid.newtonian(eta_ref, fluid.density_kg_m3), ns.geometry, ns.inertia,
                                  gap_height_m=ns.gap_height_m)
    x = run(newtonian, x, f"Newtonian warm start, η = {eta_ref:.3g} Pa s").x
    try:
        result = run(ns, x, f"n = {fluid.flow_index:g}")
    except ConvergenceError:
        # continuation in the flow index from the Newtonian solution
        result = None
        for n_k in np.linspace(1.0, fluid.flow_index, 5)[1:]:
            # keep η at the reference shear rate fixed while n changes
            m_k = eta_ref * gamma ** (1.0 - n_k)
            fk = PowerLawFluid(m_k, float(n_k), fluid.density_kg_m3, fluid.shear_rate_sq_floor_s2)
            if n_k == fluid.flow_index:
                fk = fluid
            result = run(NavierStokesForms(fk, ns.geometry, ns.inertia, gap_height_m=ns.gap_height_m), x,
                         f"continuation n = {n_k:.3g}")
            x = result.x
    result.stages = stages
    return result
