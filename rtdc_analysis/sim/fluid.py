"""Power-law Navier–Stokes building blocks (seed §3.2.1, equations (3.1)–(3.4)).

SI units throughout: m, s, Pa, kg/m³.

API
---
:class:`PowerLawFluid`
    ``PowerLawFluid(m_pa_sn=0.4057, n=0.6039, density_kg_m3=1000.0)``: the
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
than with P1 velocities. The channel Reynolds number is ≈ 0.3 (reference.md),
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

__all__ = [
    "SHEAR_RATE_SQ_FLOOR_S2",
    "PowerLawFluid",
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
    m_pa_sn : fluid consistency coefficient m [Pa sⁿ] (seed: 0.4057)
    n : flow behaviour index (seed: 0.6039; n = 1 is Newtonian with η = m)
    density_kg_m3 : ρ_f [kg/m³] (seed: 1000)
    shear_rate_sq_floor_s2 : the bound on γ̇² [s⁻²] (seed: 0.001)
    """

    m_pa_sn: float = 0.4057
    n: float = 0.6039
    density_kg_m3: float = 1000.0
    shear_rate_sq_floor_s2: float = SHEAR_RATE_SQ_FLOOR_S2

    def __post_init__(self):
        if not (math.isfinite(self.m_pa_sn) and self.m_pa_sn > 0):
            raise ValueError(f"consistency m_pa_sn must be a positive number, got {self.m_pa_sn!r}")
        if not (math.isfinite(self.n) and self.n > 0):
            raise ValueError(f"flow behaviour index n must be positive (n = 1 is Newtonian), got {self.n!r}")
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
        return cls(m_pa_sn=viscosity_pa_s, n=1.0, density_kg_m3=density_kg_m3)

    @property
    def is_newtonian(self) -> bool:
        return self.n == 1.0

    def viscosity_pa_s(self, shear_rate_sq_s2):
        """η [Pa s] at the (unbounded) squared shear rate 2 S:S [s⁻²], (3.4)."""
        g = np.maximum(shear_rate_sq_s2, self.shear_rate_sq_floor_s2)
        if self.is_newtonian:
            return self.m_pa_sn + 0.0 * g
        return self.m_pa_sn * g ** (0.5 * (self.n - 1.0))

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
        return np.where(active, 0.5 * (self.n - 1.0) * self.m_pa_sn * gb ** (0.5 * (self.n - 3.0)), 0.0)

    def viscosity_and_derivative(self, shear_rate_sq_s2):
        """(η, dη/d(γ̇²)) in one call."""
        return self.viscosity_pa_s(shear_rate_sq_s2), self.viscosity_derivative(shear_rate_sq_s2)


def _sym(grad_u):
    return 0.5 * (grad_u + np.swapaxes(grad_u, 0, 1))


def shear_rate_squared_s2(grad_u, hoop_rate_s=None):
    """2 S:S [s⁻²] with S = ½(∇u + ∇uᵀ) (3.4), unbounded.

    ``grad_u`` has shape ``(d, d, ...)`` with ``grad_u[i, j] = ∂u_i/∂x_j``;
    ``hoop_rate_s`` is u_r/r for axisymmetric flow (the S_θθ component).
    """
    grad_u = np.asarray(grad_u, dtype=float)
    S = _sym(grad_u)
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


def _split_indices(basis):
    """``basis.split_indices()`` (velocity, pressure DOF indices), computed once per basis."""
    cached = getattr(basis, "_rtdc_split_indices", None)
    if cached is None:
        cached = tuple(basis.split_indices())
        try:
            basis._rtdc_split_indices = cached
        except AttributeError:  # pragma: no cover - slotted basis classes
            pass
    return cached


def _split_bases(basis):
    """(velocity basis for DOF bookkeeping only, pressure basis), built once per basis.

    ``basis.split_bases()`` would evaluate the vector P2 basis at every quadrature
    point again (1.6 GB for a 36 k-tetrahedron mesh); only its DOF numbering is
    needed, so it is built on a one-point rule. The pressure basis is small.
    """
    cached = getattr(basis, "_rtdc_split_bases", None)
    if cached is None:
        velocity_element, pressure_element = basis.elem.elems
        ub = type(basis)(basis.mesh, velocity_element, basis.mapping, intorder=1)
        pb = type(basis)(basis.mesh, pressure_element, basis.mapping, quadrature=basis.quadrature)
        cached = (ub, pb)
        try:
            basis._rtdc_split_bases = cached
        except AttributeError:  # pragma: no cover - slotted basis classes
            pass
    return cached


# -- geometry-dependent kinematics -------------------------------------------------------
# Written as explicit loops over the (2 or 3) components: several times faster than
# einsum on the (nelems, nqp) arrays a form sees once per pair of basis functions.


def _sym_inner(ga, gb):
    """S(a):S(b) from the gradients ga, gb (d, d, ...)."""
    d = ga.shape[0]
    out = ga[0, 0] * gb[0, 0]
    for i in range(1, d):
        out = out + ga[i, i] * gb[i, i]
    for i in range(d):
        for j in range(i + 1, d):
            out = out + 0.5 * (ga[i, j] + ga[j, i]) * (gb[i, j] + gb[j, i])
    return out


def _full_inner(S, gb):
    """S:∇b = S:S(b) for a symmetric S (d, d, ...)."""
    d = S.shape[0]
    out = S[0, 0] * gb[0, 0]
    for i in range(d):
        for j in range(d):
            if i or j:
                out = out + S[i, j] * gb[i, j]
    return out


def _trace(g):
    out = g[0, 0]
    for i in range(1, g.shape[0]):
        out = out + g[i, i]
    return out


def _dot(a, b):
    out = a[0] * b[0]
    for i in range(1, a.shape[0]):
        out = out + a[i] * b[i]
    return out


def _grad_dot(g, c, v):
    """((c·∇)a)·v = Σ_ij v_i ∂_j a_i c_j for the gradient g of a."""
    d = g.shape[0]
    out = 0.0
    for i in range(d):
        gi = g[i, 0] * c[0]
        for j in range(1, d):
            gi = gi + g[i, j] * c[j]
        out = out + gi * v[i]
    return out


def _weight(x, axisymmetric, gap=None):
    if axisymmetric:
        return 2.0 * np.pi * x[1]
    return 1.0 if gap is None else gap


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
            n, h = fluid.n, self.gap_height_m
            # mean |∂u/∂z| of the power-law slit profile per unit depth-averaged speed
            self.gap_shear_per_speed = 2.0 * (2.0 * n + 1.0) / ((n + 1.0) * h)
            # wall friction of developed power-law slit flow: G h = K |ū|^(n−1) ū · h
            self.friction_k = fluid.m_pa_sn * ((2.0 * n + 1.0) / n) ** n * (2.0 / h) ** (n + 1.0)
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
        if x.shape != (basis.N,):
            raise ValueError(f"state vector has shape {x.shape}, the basis has {basis.N} DOFs")
        u, p = _interpolate(basis, x)
        # the quadrature points, the sub-bases and the DOF maps are built once per basis
        # (_assembly_data); rebuilding them per assembly was the main cost at fine meshes
        X = _assembly_data(basis)["x"]
        axi = self.axisymmetric
        if axi and np.any(X[1] <= 0):
            raise ValueError("axisymmetric geometry: the mesh must lie in r = x[1] >= 0")
        grad_u = np.asarray(u.grad)
        S_u = _sym(grad_u)
        hoop_u = np.asarray(u)[1] / X[1] if axi else None
        g = 2.0 * _sym_inner(grad_u, grad_u)
        if axi:
            g = g + 2.0 * hoop_u**2
        speed_sq = _dot(np.asarray(u), np.asarray(u))
        fric, dfric = 0.0 * speed_sq, 0.0 * speed_sq
        if self.depth_averaged:
            g = g + self.gap_shear_per_speed**2 * speed_sq
            fric, dfric = self._friction(speed_sq)
        eta, deta = self.fluid.viscosity_and_derivative(g)

        def field(arr, what):
            arr = np.asarray(arr, dtype=float)
            if arr.ndim == 1:
                iu = _split_indices(basis)[0]
                if arr.shape[0] != iu.size:
                    raise ValueError(f"{what}: DOF vector of length {arr.shape[0]}, velocity basis has {iu.size}")
                full = np.zeros(basis.N)
                full[iu] = arr
                return np.asarray(_interpolate(basis, full)[0])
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
        n = self.fluid.n
        floor_sq = self.friction_speed_floor**2
        active = speed_sq > floor_sq
        sb = np.where(active, speed_sq, floor_sq)
        alpha = self.friction_k * sb ** (0.5 * (n - 1.0))
        dalpha = np.where(active, 0.5 * (n - 1.0) * alpha / sb, 0.0) if n != 1.0 else 0.0 * sb
        return alpha, dalpha

    def assemble(self, basis, x, *, method: str = "vectorized", **kwargs):
        """(Jacobian CSR matrix, residual vector) at state ``x``.

        ``method="vectorized"`` (default) evaluates the same weak form as the
        decorated :attr:`jacobian`/:attr:`residual` forms, but for all pairs of
        local basis functions at once (einsum over scalar P2 shape functions,
        chunked over elements): scikit-fem calls a form once per pair, 34² =
        1156 times per P2/P1 tetrahedron, which is what made 3D assembly slow.
        ``method="forms"`` assembles the decorated forms with ``skfem.asm``
        (the reference; both agree to round-off, see the tests).
        """
        import skfem

        w = self.coefficients(basis, x, **kwargs)
        if method == "forms":
            return skfem.asm(self.jacobian, basis, **w), skfem.asm(self.residual, basis, **w)
        if method != "vectorized":
            raise ValueError(f"method must be 'vectorized' or 'forms', got {method!r}")
        return _assemble_vectorized(self, basis, w, jacobian=True)

    def assemble_residual(self, basis, x, *, method: str = "vectorized", **kwargs):
        """The residual vector only (cheap: no Jacobian)."""
        import skfem

        w = self.coefficients(basis, x, **kwargs)
        if method == "forms":
            return skfem.asm(self.residual, basis, **w)
        return _assemble_vectorized(self, basis, w, jacobian=False)[1]

    def assemble_schur(self, basis, x, **kwargs):
        """1/η-weighted pressure mass matrix on the pressure basis (Krylov preconditioner)."""
        import skfem

        w = self.coefficients(basis, x, **kwargs)
        pbasis = _split_bases(basis)[1]
        return skfem.asm(self.pressure_schur_form, pbasis, eta=w["eta"])

    def assemble_shape_derivative(self, basis, x):
        """∂R/∂X: the steady residual's derivative with respect to the mesh node positions.

        CSR matrix of shape (N, d·n_nodes); column ``k·n_nodes + n`` belongs
        to coordinate k of P2 node n of the (quadratic) mesh. This is the
        shape derivative an ALE Newton method needs to couple the mesh motion
        to the flow (:mod:`.fsi`); it is exact (complex-step differentiation
        of the vectorised element residuals). Steady forms only: no time
        derivative, frame velocity, body force or depth averaging.
        """
        if self.depth_averaged:
            raise NotImplementedError("the shape derivative is implemented for cartesian and axisymmetric geometry")
        x = np.asarray(x, dtype=float)
        if x.shape != (basis.N,):
            raise ValueError(f"state vector has shape {x.shape}, the basis has {basis.N} DOFs")
        return _shape_derivative(self, basis, x)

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
            sym_dv = _sym_inner(gdu, gv)
            div_du, div_v = _trace(gdu), _trace(gv)
            if axi:
                sym_dv = sym_dv + du_v[1] * v_v[1] / r**2
                div_du = div_du + du_v[1] / r
                div_v = div_v + v_v[1] / r
            out = 2.0 * eta * sym_dv
            if not newtonian:
                su_du = _full_inner(S_u, gdu)
                su_v = _full_inner(S_u, gv)
                if axi:
                    hoop = np.asarray(w["hoop"])
                    su_du = su_du + hoop * du_v[1] / r
                    su_v = su_v + hoop * v_v[1] / r
                if gap is not None:
                    su_du = su_du + c2half * _dot(np.asarray(w["u"]), du_v)
                out = out + 8.0 * np.asarray(w["deta"]) * su_du * su_v
            if gap is not None:
                u_v = np.asarray(w["u"])
                out = out + np.asarray(w["fric"]) * _dot(du_v, v_v)
                out = out + 2.0 * np.asarray(w["dfric"]) * _dot(u_v, du_v) * _dot(u_v, v_v)
            out = out - dp * div_v - q * div_du
            if inertia:
                adv = _grad_dot(gdu, np.asarray(w["conv"]), v_v)
                if w["newton_conv"]:
                    adv = adv + _grad_dot(w["u"].grad, du_v, v_v)
                out = out + rho * adv
            if w["inv_dt"]:
                out = out + rho * w["inv_dt"] * _dot(du_v, v_v)
            return out * _weight(w.x, axi, gap)

        @LinearForm
        def residual(v, q, w):
            r = w.x[1]
            u = w["u"]
            u_v, v_v, gv = np.asarray(u), np.asarray(v), v.grad
            S_u = np.asarray(w["strain"])
            su_v = _full_inner(S_u, gv)
            div_u, div_v = _trace(u.grad), _trace(gv)
            if axi:
                su_v = su_v + np.asarray(w["hoop"]) * v_v[1] / r
                div_u = div_u + u_v[1] / r
                div_v = div_v + v_v[1] / r
            out = 2.0 * np.asarray(w["eta"]) * su_v - np.asarray(w["p"]) * div_v - q * div_u
            if inertia:
                out = out + rho * _grad_dot(u.grad, np.asarray(w["conv"]), v_v)
            if w["inv_dt"]:
                out = out + rho * w["inv_dt"] * _dot(u_v - np.asarray(w["u_prev"]), v_v)
            out = out - _dot(np.asarray(w["force"]), v_v)
            if gap is not None:
                out = out + np.asarray(w["fric"]) * _dot(u_v, v_v)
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
    bounded viscosity (3.4) is ~10³× too large and Newton's residual-based line
    search stalls. If Newton still fails, n is continued from 1 to its value.
    ``krylov=True`` solves with ``amg-krylov`` and the block preconditioner.
    Returns the :class:`~rtdc_analysis.sim.solvers.NewtonResult` of the last
    solve, with ``stages`` (list of (n, iterations)) attached; raises
    :class:`~rtdc_analysis.sim.solvers.ConvergenceError` with the history of the
    failed stage — never a partial field.
    """
    from rtdc_analysis.sim.solvers import ConvergenceError, SaddlePoint, newton

    fluid = ns.fluid
    free_dofs = np.asarray(free_dofs)
    stages = []

    def run(forms, x_start, stage_name):
        saddle = None
        method = linear_method
        if krylov:
            method = "amg-krylov"
            iu, ip = basis.split_indices()
            comp = np.zeros(basis.N, dtype=int)
            for k in range(basis.mesh.dim()):
                comp[velocity_dofs(basis, None, k)] = k
            B = np.stack([comp[iu] == k for k in range(basis.mesh.dim())], axis=1).astype(float)
            schur = forms.assemble_schur(basis, x_start, **coefficient_kwargs)
            saddle = SaddlePoint(iu, ip, schur, symmetric=not forms.inertia and forms.fluid.is_newtonian,
                                 near_nullspace=B)
        result = newton(
            lambda z: forms.assemble_residual(basis, z, **coefficient_kwargs),
            lambda z: forms.assemble(basis, z, **coefficient_kwargs)[0],
            x_start,
            free_dofs=free_dofs,
            rtol=rtol,
            max_iter=max_iter,
            linear_method=method,
            saddle_point=saddle,
            name=f"{name} ({stage_name})",
            progress=progress,
        )
        stages.append((forms.fluid.n, result.iterations))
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
        result = run(ns, x, f"n = {fluid.n:g}")
    except ConvergenceError:
        # continuation in the flow index from the Newtonian solution
        result = None
        for n_k in np.linspace(1.0, fluid.n, 5)[1:]:
            # keep η at the reference shear rate fixed while n changes
            m_k = eta_ref * gamma ** (1.0 - n_k)
            fk = PowerLawFluid(m_k, float(n_k), fluid.density_kg_m3, fluid.shear_rate_sq_floor_s2)
            if n_k == fluid.n:
                fk = fluid
            result = run(NavierStokesForms(fk, ns.geometry, ns.inertia, gap_height_m=ns.gap_height_m), x,
                         f"continuation n = {n_k:.3g}")
            x = result.x
    result.stages = stages
    return result


# -- vectorised assembly ----------------------------------------------------------------------

_SCALAR_P2 = {
    "MeshTri1": "ElementTriP2", "MeshTri2": "ElementTriP2",
    "MeshQuad1": "ElementQuad2", "MeshQuad2": "ElementQuad2",
    "MeshTet1": "ElementTetP2", "MeshTet2": "ElementTetP2",
    "MeshHex1": "ElementHex2", "MeshHex2": "ElementHex2",
}


#: about this many float64 values per temporary array in the vectorised assembly (~50 MB)
_CHUNK_VALUES = 6_000_000


def _interpolate(basis, x):
    """Velocity (value, gradient) and pressure at the quadrature points; = basis.interpolate(x)."""
    from skfem.element import DiscreteField

    A = _assembly_data(basis)
    d, nsc = A["d"], A["ns"]
    E, Q = A["dx"].shape
    coef = x[A["udofs"]].reshape(nsc, d, E).transpose(2, 1, 0)  # [e, k, a]
    # batched matrix products over the elements (BLAS) instead of einsum
    uval = np.matmul(coef, A["phi"].transpose(1, 0, 2)).transpose(1, 0, 2)  # [k, e, q]
    G = A["grad"].transpose(2, 0, 1, 3).reshape(E, nsc, d * Q)  # [e, a, (j, q)]
    ugrad = np.matmul(coef, G).reshape(E, d, d, Q).transpose(1, 2, 0, 3)  # [k, j, e, q]
    pc = x[A["pdofs"]].T[:, None, :]  # [e, 1, c]
    pval = np.matmul(pc, A["psi"].transpose(1, 0, 2))[:, 0, :]
    return DiscreteField(np.ascontiguousarray(uval), np.ascontiguousarray(ugrad)), DiscreteField(pval)


def _chunk_rows_cols(A, sl):
    """Global (row, col) of the local Jacobian entries of the elements ``sl``, in assembly order."""
    nlu, npr = A["ns"] * A["d"], A["npr"]
    ud = A["udofs"][:, sl].T  # (E_c, nlu)
    pd = A["pdofs"][:, sl].T  # (E_c, npr)
    rows = np.concatenate([np.repeat(ud, nlu, axis=1).ravel(), np.repeat(pd, nlu, axis=1).ravel(),
                           np.repeat(ud, npr, axis=1).ravel()])
    cols = np.concatenate([np.tile(ud, nlu).ravel(), np.tile(ud, npr).ravel(), np.tile(pd, nlu).ravel()])
    return rows, cols


#: patterns by connectivity: a moved mesh (ALE) with the same elements reuses its pattern
_PATTERN_CACHE: "dict" = {}
_PATTERN_CACHE_SIZE = 4


def _sorted_unique(a):
    """np.unique by sorting (numpy ≥ 2.3 picks a hash table for int64 here, 7× slower)."""
    a = np.sort(a)
    keep = np.empty(a.size, dtype=bool)
    keep[:1] = True
    np.not_equal(a[1:], a[:-1], out=keep[1:])
    return a[keep]


def _jacobian_pattern(A):
    """CSR pattern of the Jacobian and, per chunk, where each local entry goes.

    Built once per connectivity (the DOF maps), not per basis: ALE steps and
    Newton iterations on a moved mesh reuse it.
    """
    if A["pattern"] is not None:
        return A["pattern"]
    import hashlib

    key = (A["N"], A["step"], A["udofs"].shape, hashlib.sha1(np.ascontiguousarray(A["udofs"])).hexdigest(),
           hashlib.sha1(np.ascontiguousarray(A["pdofs"])).hexdigest())
    if key in _PATTERN_CACHE:
        A["pattern"] = _PATTERN_CACHE[key]
        return A["pattern"]
    E, step, N = A["dx"].shape[0], A["step"], A["N"]
    chunks = [slice(e0, min(E, e0 + step)) for e0 in range(0, E, step)]

    def chunk_keys(sl):
        r, c = _chunk_rows_cols(A, sl)
        return r.astype(np.int64) * N + c

    # two passes over the chunks instead of one global sort of all local entries
    # (34² per tetrahedron): memory stays at one chunk plus the pattern
    per_chunk = []
    for sl in chunks:
        u_c, inv_c = np.unique(chunk_keys(sl), return_inverse=True)
        per_chunk.append((u_c, inv_c.astype(np.int32 if len(u_c) < 2**31 - 1 else np.int64)))
    unique = _sorted_unique(np.concatenate([u_c for u_c, _ in per_chunk]))
    itype = np.int32 if len(unique) < 2**31 - 1 else np.int64
    # sorted chunk keys: searchsorted walks the global pattern in order (cache friendly)
    inverse = [np.searchsorted(unique, u_c).astype(itype)[inv_c] for u_c, inv_c in per_chunk]
    del per_chunk
    rows = unique // N
    indptr = np.zeros(N + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=N), out=indptr[1:])
    pattern = dict(
        indices=(unique % N).astype(itype),
        indptr=indptr.astype(itype),
        nnz=len(unique),
        inverse=inverse,
    )
    A["pattern"] = pattern
    if len(_PATTERN_CACHE) >= _PATTERN_CACHE_SIZE:
        _PATTERN_CACHE.pop(next(iter(_PATTERN_CACHE)))
    _PATTERN_CACHE[key] = pattern
    return pattern


def _assembly_data(basis):
    """Scalar velocity basis and local-to-global maps of the composite basis (cached)."""
    cached = getattr(basis, "_rtdc_assembly_data", None)
    if cached is not None:
        return cached
    import skfem

    ub, pb = _split_bases(basis)
    iu, ip = _split_indices(basis)
    scalar = skfem.CellBasis(
        basis.mesh, getattr(skfem, _SCALAR_P2[type(basis.mesh).__name__])(), basis.mapping, quadrature=basis.quadrature
    )
    d = basis.mesh.dim()
    ns = scalar.Nbfun
    phi = np.array([scalar.basis[a][0] for a in range(ns)])  # (ns, E, Q)
    grad = np.array([scalar.basis[a][0].grad for a in range(ns)])  # (ns, d, E, Q)
    psi = np.array([pb.basis[c][0] for c in range(pb.Nbfun)])  # (np, E, Q)
    # ElementVector numbers local DOFs as a*d + k (scalar function a, component k)
    udofs = iu[ub.element_dofs]  # (ns*d, E) composite indices
    pdofs = ip[pb.element_dofs]  # (np, E)
    dx = np.asarray(basis.dx)
    nlu = ns * d
    # elements per chunk: the largest temporaries are (E_c, nlu, nlu) and (nlu, d, E_c, Q)
    per_elem = max(nlu * (nlu + pb.Nbfun), nlu * d * dx.shape[1])
    data = dict(d=d, ns=ns, npr=pb.Nbfun, phi=phi, grad=grad, psi=psi, udofs=udofs, pdofs=pdofs,
                dx=dx, x=np.asarray(basis.global_coordinates()), N=basis.N,
                step=max(1, int(_CHUNK_VALUES // per_elem)), pattern=None,
                nodes=np.asarray(scalar.element_dofs), n_nodes=scalar.N)
    try:
        basis._rtdc_assembly_data = data
    except AttributeError:  # pragma: no cover
        pass
    return data


def _assemble_vectorized(ns_forms, basis, w, jacobian=True):
    """Jacobian and residual of :class:`NavierStokesForms` for all local pairs at once."""
    import scipy.sparse as sp

    A = _assembly_data(basis)
    d, nsc, npr = A["d"], A["ns"], A["npr"]
    E = A["dx"].shape[0]
    axi = ns_forms.axisymmetric
    rho = ns_forms.fluid.density_kg_m3
    inertia = ns_forms.inertia
    newtonian = ns_forms.fluid.is_newtonian
    N = A["N"]
    R = np.zeros(N)
    nlu = nsc * d
    Q = A["dx"].shape[1]
    step = A["step"]
    if jacobian:
        pattern = _jacobian_pattern(A)
        data = np.zeros(pattern["nnz"])

    u_val = np.asarray(w["u"])
    u_grad = np.asarray(w["u"].grad)
    for chunk, e0 in enumerate(range(0, E, step)):
        sl = slice(e0, min(E, e0 + step))
        phi, G, psi = A["phi"][:, sl], A["grad"][:, :, sl], A["psi"][:, sl]
        X = A["x"][:, sl]
        dxw = A["dx"][sl] * _weight(X, axi, ns_forms.gap_height_m)
        eta = np.asarray(w["eta"])[sl]
        S_u = np.asarray(w["strain"])[:, :, sl]
        uv, ug = u_val[:, sl], u_grad[:, :, sl]
        p_val = np.asarray(w["p"])[sl]
        inv_r = 1.0 / X[1] if axi else None
        # T[a, k] = S_u : S(φ_a e_k); Dv[a, k] = div(φ_a e_k)
        T = np.empty((nsc, d) + dxw.shape)
        for k in range(d):
            T[:, k] = S_u[k, 0] * G[:, 0]
            for j in range(1, d):
                T[:, k] += S_u[k, j] * G[:, j]
        Dv = G.copy()
        if axi:
            hoop = np.asarray(w["hoop"])[sl]
            T[:, 1] += hoop * phi * inv_r
            Dv[:, 1] += phi * inv_r
        div_u = np.einsum("iieq->eq", ug) + (uv[1] * inv_r if axi else 0.0)
        # residual -------------------------------------------------------------
        ru = np.einsum("akeq,eq->eak", T, 2.0 * eta * dxw) - np.einsum("akeq,eq->eak", Dv, p_val * dxw)
        acc = np.zeros_like(uv)
        if inertia:
            acc = acc + np.einsum("kjeq,jeq->keq", ug, np.asarray(w["conv"])[:, sl])
        if w["inv_dt"]:
            acc = acc + w["inv_dt"] * (uv - np.asarray(w["u_prev"])[:, sl])
        force = rho * acc - np.asarray(w["force"])[:, sl]
        if ns_forms.depth_averaged:
            force = force + np.asarray(w["fric"])[sl] * uv
        ru = ru + np.einsum("aeq,keq,eq->eak", phi, force, dxw)
        rp = -np.einsum("ceq,eq->ec", psi, div_u * dxw)
        R += np.bincount(A["udofs"][:, sl].T.ravel(), weights=ru.reshape(-1), minlength=N)
        R += np.bincount(A["pdofs"][:, sl].T.ravel(), weights=rp.reshape(-1), minlength=N)
        if not jacobian:
            continue
        # Jacobian: batched matrix products over the quadrature points ----------------
        Ec = phi.shape[1]

        def pairs(left, right, weight):
            """Σ_q left[i, e, q] weight[e, q] right[j, e, q] -> (e, i, j)."""
            lt = left.reshape(left.shape[0], Ec, Q).transpose(1, 0, 2)  # (e, i, q)
            rt = (right.reshape(right.shape[0], Ec, Q) * weight).transpose(1, 2, 0)  # (e, q, j)
            return np.matmul(lt, rt)

        ew = eta * dxw
        Gflat = G.reshape(nsc * d, Ec, Q)  # index a*d + l
        M = pairs(Gflat, Gflat, ew).reshape(Ec, nsc, d, nsc, d)  # [e, a, l, b, k]
        Kuu = np.ascontiguousarray(M.transpose(0, 1, 4, 3, 2))  # ∂_l φ_a ∂_k φ_b -> [e, a, k, b, l]
        diag = np.einsum("eaibi->eab", M)  # ∇φ_a·∇φ_b
        if axi:
            Kuu[:, :, 1, :, 1] += pairs(phi, phi, 2.0 * ew * inv_r**2)
        if not newtonian:
            Tflat = T.reshape(nsc * d, Ec, Q)
            T_trial = Tflat
            if ns_forms.depth_averaged:
                # g also depends on |ū|² through the gap shear rate
                c2half = 0.5 * ns_forms.gap_shear_per_speed**2
                T_trial = (T + c2half * uv[None, :, :, :] * phi[:, None]).reshape(nsc * d, Ec, Q)
            Kuu += pairs(Tflat, T_trial, 8.0 * np.asarray(w["deta"])[sl] * dxw).reshape(Ec, nsc, d, nsc, d)
        if ns_forms.depth_averaged:
            diag = diag + pairs(phi, phi, np.asarray(w["fric"])[sl] * dxw)
            dfr = 2.0 * np.asarray(w["dfric"])[sl] * dxw
            for k in range(d):
                for l in range(d):
                    Kuu[:, :, k, :, l] += pairs(phi, phi, dfr * uv[k] * uv[l])
        if inertia:
            c = np.asarray(w["conv"])[:, sl]
            c_grad = np.einsum("jeq,bjeq->beq", c, G)  # c·∇φ_b
            diag = diag + pairs(phi, c_grad, rho * dxw)
            if w["newton_conv"]:
                for k in range(d):
                    for l in range(d):
                        Kuu[:, :, k, :, l] += pairs(phi, phi, rho * dxw * ug[k, l])
        if w["inv_dt"]:
            diag = diag + pairs(phi, phi, rho * w["inv_dt"] * dxw)
        for k in range(d):
            Kuu[:, :, k, :, k] += diag
        Bpu = -pairs(psi, Dv.reshape(nsc * d, Ec, Q), dxw)  # (e, c, a*d + k)
        vals = np.concatenate([Kuu.reshape(-1), Bpu.reshape(-1), np.transpose(Bpu, (0, 2, 1)).reshape(-1)])
        np.add.at(data, pattern["inverse"][chunk], vals)
    J = None
    if jacobian:
        J = sp.csr_matrix((data, pattern["indices"], pattern["indptr"]), shape=(N, N))
        J.has_sorted_indices = True
    return J, R


# -- shape derivative (ALE: the residual's dependence on the mesh node positions) ----------------

def _reference_tables(basis):
    """Scalar P2 / pressure shape functions on the reference element at the basis' quadrature points."""
    cached = getattr(basis, "_rtdc_reference_tables", None)
    if cached is not None:
        return cached
    import skfem

    scalar = getattr(skfem, _SCALAR_P2[type(basis.mesh).__name__])()
    pressure = basis.elem.elems[1]
    Xr, W = basis.X, basis.W
    ns = _assembly_data(basis)["ns"]
    npr = _assembly_data(basis)["npr"]
    phi = np.array([scalar.lbasis(Xr, a)[0] for a in range(ns)])  # (ns, Q)
    dphi = np.array([scalar.lbasis(Xr, a)[1] for a in range(ns)])  # (ns, dim, Q)
    psi = np.array([pressure.lbasis(Xr, c)[0] for c in range(npr)])  # (npr, Q)
    cached = dict(phi=phi, dphi=dphi, psi=psi, W=np.asarray(W))
    try:
        basis._rtdc_reference_tables = cached
    except AttributeError:  # pragma: no cover
        pass
    return cached


def _inverse_and_det(Jm):
    """Inverse and determinant of (d, d, ...) matrices, d = 2 or 3, written out (complex-safe)."""
    d = Jm.shape[0]
    if d == 2:
        det = Jm[0, 0] * Jm[1, 1] - Jm[0, 1] * Jm[1, 0]
        inv = np.empty_like(Jm)
        inv[0, 0], inv[1, 1] = Jm[1, 1] / det, Jm[0, 0] / det
        inv[0, 1], inv[1, 0] = -Jm[0, 1] / det, -Jm[1, 0] / det
        return inv, det
    a, b, c = Jm[0, 0], Jm[0, 1], Jm[0, 2]
    dd, e, f = Jm[1, 0], Jm[1, 1], Jm[1, 2]
    g, h, i = Jm[2, 0], Jm[2, 1], Jm[2, 2]
    A, B, C = e * i - f * h, -(dd * i - f * g), dd * h - e * g
    det = a * A + b * B + c * C
    inv = np.empty_like(Jm)
    inv[0, 0], inv[1, 0], inv[2, 0] = A / det, B / det, C / det
    inv[0, 1], inv[1, 1], inv[2, 1] = -(b * i - c * h) / det, (a * i - c * g) / det, -(a * h - b * g) / det
    inv[0, 2], inv[1, 2], inv[2, 2] = (b * f - c * e) / det, -(a * f - c * dd) / det, (a * e - b * dd) / det
    return inv, det


def _element_residuals(ns_forms, ref, Xe, Ue, Pe):
    """Local residuals (E, ns·d) and (E, npr) of the steady forms on elements with node positions ``Xe``.

    ``Xe`` (d, E, ns) node coordinates (may be complex: complex-step
    derivatives), ``Ue`` (d, E, ns) velocity coefficients, ``Pe`` (E, npr).
    The isoparametric map, the physical gradients, the weight (2πr) and the
    hoop terms are all recomputed from ``Xe`` here, so the result is the
    residual of :meth:`NavierStokesForms.assemble_residual` as a function of
    the mesh node positions.
    """
    phi, dphi, psi, W = ref["phi"], ref["dphi"], ref["psi"], ref["W"]
    d = Xe.shape[0]
    Jm = np.einsum("iea,ajq->ijeq", Xe, dphi)  # dx_i/dξ_j
    inv, det = _inverse_and_det(Jm)
    sign = np.sign(det.real)
    G = np.einsum("ajq,jieq->aieq", dphi, inv)  # ∂φ_a/∂x_i (ns, d, E, Q)
    xq = np.einsum("iea,aq->ieq", Xe, phi)
    dxw = det * sign * W[None, :] * _weight(xq, ns_forms.axisymmetric, None)
    u = np.einsum("kea,aq->keq", Ue, phi)
    gu = np.einsum("kea,ajeq->kjeq", Ue, G)
    p = np.einsum("ec,cq->eq", Pe, psi)
    S = _sym(gu)
    g = 2.0 * _sym_inner(gu, gu)
    axi = ns_forms.axisymmetric
    if axi:
        inv_r = 1.0 / xq[1]
        hoop = u[1] * inv_r
        g = g + 2.0 * hoop**2
    fluid = ns_forms.fluid
    floor = fluid.shear_rate_sq_floor_s2
    if fluid.is_newtonian:
        eta = fluid.m_pa_sn + 0.0 * g
    else:
        gb = np.where(g.real > floor, g, floor)
        eta = fluid.m_pa_sn * gb ** (0.5 * (fluid.n - 1.0))
    ns_, E = phi.shape[0], Xe.shape[1]
    T = np.empty((ns_, d) + g.shape, dtype=G.dtype)
    for k in range(d):
        T[:, k] = S[k, 0] * G[:, 0]
        for j in range(1, d):
            T[:, k] += S[k, j] * G[:, j]
    Dv = G.copy()
    if axi:
        T[:, 1] += hoop * phi[:, None, :] * inv_r
        Dv[:, 1] += phi[:, None, :] * inv_r
    div_u = np.einsum("iieq->eq", gu) + (u[1] * inv_r if axi else 0.0)
    ru = np.einsum("akeq,eq->eak", T, 2.0 * eta * dxw) - np.einsum("akeq,eq->eak", Dv, p * dxw)
    if ns_forms.inertia:
        acc = np.einsum("kjeq,jeq->keq", gu, u)
        ru = ru + ns_forms.fluid.density_kg_m3 * np.einsum("aq,keq,eq->eak", phi, acc, dxw)
    rp = -np.einsum("cq,eq->ec", psi, div_u * dxw)
    return ru.reshape(E, ns_ * d), rp


def _shape_derivative(ns_forms, basis, x, *, complex_step: float = 1e-20):
    """∂R/∂(node positions) of the steady residual as a CSR matrix (N, d·n_nodes), complex step.

    Column ``k·n_nodes + n`` is the derivative with respect to coordinate k
    of mesh node n (the P2 nodes of the quadratic mesh = the scalar P2 DOFs).
    Each element's residual depends only on its own nodes, so perturbing the
    same local node of every element at once gives one column block of all
    element matrices per (local node, coordinate): ns·d complex evaluations
    of the vectorised element residual, exact to round-off (no subtractive
    cancellation, unlike finite differences).
    """
    import scipy.sparse as sp

    A = _assembly_data(basis)
    ref = _reference_tables(basis)
    d, nsc, npr, N = A["d"], A["ns"], A["npr"], A["N"]
    nodes = A["nodes"]  # (ns, E) mesh node of each local scalar function
    n_nodes = A["n_nodes"]
    E = nodes.shape[1]
    doflocs = basis.mesh.doflocs
    h = complex_step * float(np.max(np.ptp(doflocs, axis=1)))
    nloc = nsc * d + npr
    # ~30 complex temporaries of (ns, d, E_c, Q): keep each chunk near _CHUNK_VALUES / 4
    Q = ref["W"].size
    step = max(1, int(_CHUNK_VALUES // (4 * nsc * d * Q)))
    rows_all, cols_all, vals_all = [], [], []
    for e0 in range(0, E, step):
        sl = slice(e0, min(E, e0 + step))
        nd_c = nodes[:, sl]
        Xe = np.ascontiguousarray(doflocs[:, nd_c].transpose(0, 2, 1)).astype(complex)  # (d, Ec, ns)
        Ec = Xe.shape[1]
        Ue = x[A["udofs"][:, sl]].reshape(nsc, d, Ec).transpose(1, 2, 0)
        Pe = x[A["pdofs"][:, sl]].T
        local = np.empty((Ec, nloc, nsc * d))
        for a0 in range(nsc):
            for m in range(d):
                Xe[m, :, a0] += 1j * h
                ru, rp = _element_residuals(ns_forms, ref, Xe, Ue, Pe)
                Xe[m, :, a0] -= 1j * h
                local[:, : nsc * d, a0 * d + m] = ru.imag / h
                local[:, nsc * d:, a0 * d + m] = rp.imag / h
        gl_rows = np.vstack([A["udofs"][:, sl], A["pdofs"][:, sl]]).T  # (Ec, nloc)
        # column of (local node a0, coordinate m) = m·n_nodes + node
        gl_cols = (np.arange(d)[None, None, :] * n_nodes + nd_c.T[:, :, None]).reshape(Ec, nsc * d)
        rows_all.append(np.repeat(gl_rows, nsc * d, axis=1).ravel())
        cols_all.append(np.tile(gl_cols, (1, nloc)).ravel())
        vals_all.append(local.ravel())
    M = sp.coo_matrix((np.concatenate(vals_all), (np.concatenate(rows_all), np.concatenate(cols_all))),
                      shape=(N, d * n_nodes)).tocsr()
    return M
