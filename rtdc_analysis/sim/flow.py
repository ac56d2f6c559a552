"""Fully developed power-law flow in the narrow channel; equivalent channel radius.

Seed §3.2.1 and §3.3.1: the measurement buffer is a power-law fluid (3.4),
η = m·γ̇^(n−1), γ̇ = √max(2 S:S, 0.001). Far from the channel ends the flow is
unidirectional, u = (u(y, z), 0, 0), so (3.1)–(3.3) reduce to the scalar
cross-section problem

    −∇·(η(|∇u|) ∇u) = G      in the cross-section,   u = 0 on the walls (3.10),

with G = −dp/dx > 0 the pressure drop per length and 2 S:S = |∇u|². The flow
rate Q = ∫u dA is prescribed and G is an unknown of the same Newton solve
(a Lagrange multiplier for ∫u dA = Q), so the bounded law (3.4) is solved as
written; no scaling trick that would only hold for the unbounded law.

API
---
:func:`developed_flow` ``(width_um=20, height_um=20, flow_rate_ul_s=0.04,
consistency_pa_sn=0.4057, flow_index=0.6039, shape="rectangle" | "circle", radius_um=None, ...)``
    -> :class:`DevelopedFlow` with ``u_max_m_s``, ``u_mean_m_s``,
    ``dp_dx_pa_m`` (the pressure drop per length, > 0), ``wall_shear_rate_s``
    (mean over the wall), ``apparent_viscosity_pa_s`` (η at that rate),
    ``equivalent_newtonian_viscosity_pa_s`` (the Newtonian viscosity with the
    same pressure drop), the P2 field and ``velocity_at_um(y_um, z_um)`` /
    ``velocity_at_m`` / ``radial_profile`` to evaluate it (FSI inflow profiles).
:func:`equivalent_radius_um` ``(width_um, height_um=None, *, model="newtonian"
| "power-law", ...)`` -> float: the pipe radius with the duct's pressure drop
    at the same flow rate (Mietke et al. 2015). Newtonian: R = (8μQ/(πG))^¼
    with G from the computed duct flow, giving 2R/W = 1.094 for a square.
    Power law: R from the analytic power-law pipe law with the computed duct G.
:func:`equivalent_channel` the same with both pressure gradients and the
    diameter factor, as a :class:`EquivalentChannel`.
:func:`power_law_pipe_profile` the analytic pipe solution (reference and
    default for axisymmetric users).

Discretisation: P2 Lagrange on a quarter of the rectangle (symmetry planes
y = 0 and z = 0 carry the natural condition ∂u/∂n = 0), the mesh graded
towards the walls where the power-law profile is steep; the pipe is solved in
1D in r with the weight 2πr (the axis condition is natural). Newton starts
from the Newtonian solution at a typical shear rate and uses
:func:`rtdc_analysis.sim.newton.solve_residual` (ConvergenceError with the residual
history if it fails).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

__all__ = [
    "DevelopedFlow",
    "EquivalentChannel",
    "developed_flow",
    "equivalent_radius_um",
    "equivalent_channel",
    "power_law_pipe_profile",
    "power_law_pipe_dp_dx_pa_m",
]

UL_S_TO_M3_S = 1e-9
UM_TO_M = 1e-6


def _positive(name, value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return v


def power_law_pipe_dp_dx_pa_m(flow_rate_m3_s: float, radius_m: float, consistency_pa_sn: float,
                              flow_index: float) -> float:
    """Pressure drop per length G of developed power-law pipe flow (unbounded law).

    G = 2m/R · ((3n+1)/n · u_mean/R)^n with u_mean = Q/(πR²), m the consistency, n the flow index.
    """
    m_pa_sn, n = consistency_pa_sn, flow_index
    u_mean = flow_rate_m3_s / (math.pi * radius_m**2)
    return 2.0 * m_pa_sn / radius_m * ((3.0 * n + 1.0) / n * u_mean / radius_m) ** n


def power_law_pipe_profile(flow_rate_m3_s: float, radius_m: float, n: float):
    """Analytic developed pipe flow u(r) = u_max(1 − (r/R)^((n+1)/n)) [m/s], r in m.

    u_max = u_mean (3n+1)/(n+1). Returns (profile, u_mean, u_max).
    """
    u_mean = flow_rate_m3_s / (math.pi * radius_m**2)
    u_max = u_mean * (3.0 * n + 1.0) / (n + 1.0)
    k = (n + 1.0) / n

    def profile(r_m):
        rr = np.clip(np.abs(np.asarray(r_m, dtype=float)) / radius_m, 0.0, 1.0)
        return u_max * (1.0 - rr**k)

    return profile, u_mean, u_max


@dataclass
class DevelopedFlow:
    """Developed flow in a straight channel (SI inside; µm/µl/s inputs kept for reference).

    Coordinates of the cross-section: y across the width, z across the height,
    origin on the channel axis; the flow is along +x.
    """

    shape: str
    width_um: float
    height_um: float
    radius_um: Optional[float]
    flow_rate_ul_s: float
    consistency_pa_sn: float
    flow_index: float
    density_kg_m3: float
    u_max_m_s: float
    u_mean_m_s: float
    dp_dx_pa_m: float
    wall_shear_rate_s: float
    max_wall_shear_rate_s: float
    apparent_viscosity_pa_s: float
    equivalent_newtonian_viscosity_pa_s: float
    reynolds_number: float
    n_dofs: int
    newton_iterations: int
    residual_history: list = field(repr=False, default_factory=list)
    basis: object = field(repr=False, default=None)
    u_dofs_m_s: np.ndarray = field(repr=False, default=None)

    @property
    def flow_rate_m3_s(self) -> float:
        return self.flow_rate_ul_s * UL_S_TO_M3_S

    @property
    def wall_shear_stress_pa(self) -> float:
        """Mean wall shear stress from the force balance: G·A/P [Pa]."""
        if self.shape == "circle":
            return self.dp_dx_pa_m * self.radius_um * UM_TO_M / 2.0
        w, h = self.width_um * UM_TO_M, self.height_um * UM_TO_M
        return self.dp_dx_pa_m * w * h / (2.0 * (w + h))

    def velocity_at_m(self, y_m, z_m=0.0):
        """Axial velocity [m/s] at cross-section points (y, z) [m] from the axis.

        Raises ValueError for points outside the channel (beyond 10⁻⁶ relative:
        nodes on the wall are accepted and give 0).
        """
        y = np.abs(np.asarray(y_m, dtype=float))
        z = np.abs(np.asarray(z_m, dtype=float))
        y, z = np.broadcast_arrays(y, z)
        if self.shape == "circle":
            return self.radial_profile(np.hypot(y, z))
        a, b = 0.5 * self.width_um * UM_TO_M, 0.5 * self.height_um * UM_TO_M
        tol = 1e-6
        if np.any(y > a * (1 + tol)) or np.any(z > b * (1 + tol)):
            raise ValueError(
                f"points outside the {self.width_um} × {self.height_um} µm channel "
                f"(|y| ≤ {a / UM_TO_M:g} µm, |z| ≤ {b / UM_TO_M:g} µm; coordinates are in metres from the axis)"
            )
        pts = np.vstack([np.minimum(y, a).ravel(), np.minimum(z, b).ravel()])
        vals = self.basis.probes(pts) @ self.u_dofs_m_s
        return vals.reshape(y.shape)

    def velocity_at_um(self, y_um, z_um=0.0):
        """Axial velocity [m/s] at cross-section points given in µm from the axis."""
        return self.velocity_at_m(np.asarray(y_um, dtype=float) * UM_TO_M, np.asarray(z_um, dtype=float) * UM_TO_M)

    def radial_profile(self, r_m):
        """Pipe flow u(r) [m/s] at radii r [m] (shape="circle" only)."""
        if self.shape != "circle":
            raise ValueError("radial_profile is defined for shape='circle'; use velocity_at_m for a rectangle")
        r = np.abs(np.asarray(r_m, dtype=float))
        R = self.radius_um * UM_TO_M
        if np.any(r > R * (1 + 1e-6)):
            raise ValueError(f"radii beyond the pipe radius {self.radius_um:g} µm (r is in metres)")
        vals = self.basis.probes(np.minimum(r, R).ravel()[None, :]) @ self.u_dofs_m_s
        return vals.reshape(r.shape)

    def summary(self) -> dict:
        """The scalar results as a dict (units in the keys)."""
        keys = [
            "shape", "width_um", "height_um", "radius_um", "flow_rate_ul_s", "consistency_pa_sn", "flow_index",
            "u_max_m_s", "u_mean_m_s", "dp_dx_pa_m", "wall_shear_rate_s", "max_wall_shear_rate_s",
            "apparent_viscosity_pa_s", "equivalent_newtonian_viscosity_pa_s", "reynolds_number",
            "n_dofs", "newton_iterations",
        ]
        out = {}
        for k in keys:
            v = getattr(self, k)
            out[k] = v.item() if isinstance(v, np.generic) else v  # plain Python numbers (JSON)
        return out


def _on(coordinate, value):
    """Coordinate equals a wall position, to 10⁻⁹ of it (np.isclose's absolute 10⁻⁸ would be 10 nm here)."""
    return np.abs(coordinate - value) <= 1e-9 * abs(value)


def _graded(length, n_cells, grading):
    """Nodes on [0, length], refined towards ``length`` (the wall) by ``grading`` ≥ 1."""
    s = np.linspace(0.0, 1.0, n_cells + 1)
    if grading == 1.0:
        return length * s
    # geometric-like refinement: spacing shrinks towards the wall end
    return length * (1.0 - (1.0 - s) ** grading)


def _scalar_forms(m_pa_sn, n, floor):
    """Newton forms of −∇·(η(|∇u|²)∇u) = G with weight w (1 or 2πr).

    ``coefficients(basis, u)`` evaluates ∇u, η and dη/d(γ̇²) once per assembly.
    """
    from skfem import BilinearForm, LinearForm

    from rtdc_analysis.sim.fluid import PowerLawFluid

    fluid = PowerLawFluid(m_pa_sn, n, 0.0, floor)

    def coefficients(basis, u, weight):
        gu = basis.interpolate(u).grad
        g = np.einsum("i...,i...->...", gu, gu)  # 2 S:S = |∇u|² for u = u(y, z) e_x
        eta, deta = fluid.viscosity_and_derivative(g)
        return {"gu": gu, "eta": eta * weight, "deta2": 2.0 * deta * weight}

    @BilinearForm
    def jacobian(du, v, w):
        gu = np.asarray(w["gu"])
        out = np.asarray(w["eta"]) * np.einsum("i...,i...->...", du.grad, v.grad)
        if n != 1.0:
            out = out + np.asarray(w["deta2"]) * np.einsum("i...,i...->...", gu, du.grad) * np.einsum(
                "i...,i...->...", gu, v.grad
            )
        return out

    @LinearForm
    def viscous(v, w):
        return np.asarray(w["eta"]) * np.einsum("i...,i...->...", np.asarray(w["gu"]), v.grad)

    @LinearForm
    def load(v, w):
        return v * w["weight"]

    return coefficients, jacobian, viscous, load


def _solve_section(basis, weight, multiplicity, Q, m, n, floor, gamma_ref, wall_dofs, *, rtol, max_iter, name):
    """Newton on (u, G) with the flux constraint multiplicity·∫u w dA = Q."""
    import scipy.sparse as sp
    import skfem

    from rtdc_analysis.sim.newton import NewtonResult, solve_residual
    from rtdc_analysis.sim.solvers import solve_linear

    coefficients, jac_form, visc_form, load_form = _scalar_forms(m, n, floor)
    wq = weight(basis)
    f = skfem.asm(load_form, basis, weight=wq)  # ∫ v w
    N = basis.N
    # unknowns z = [u (N), G/G_ref]: G_ref makes the last unknown O(u) so that step norms
    # are not dominated by G in Pa/m; the flux row is scaled to weigh like a momentum row
    eta_ref = m * gamma_ref ** (n - 1.0)
    area = max(float(np.sum(f)) * multiplicity, 1e-300)
    G_ref = eta_ref * gamma_ref / math.sqrt(area)
    scale = eta_ref / area * N
    flux_row = sp.csr_matrix(scale * multiplicity * f[None, :])
    load_col = sp.csr_matrix(-G_ref * f[:, None])

    def residual(z):
        u, G = z[:N], z[N] * G_ref
        r = skfem.asm(visc_form, basis, **coefficients(basis, u, wq)) - G * f
        return np.concatenate([r, [scale * (multiplicity * f @ u - Q)]])

    def jacobian(z):
        K = skfem.asm(jac_form, basis, **coefficients(basis, z[:N], wq))
        return sp.bmat([[K, load_col], [flux_row, None]], format="csr")

    free = np.setdiff1d(np.arange(N + 1), wall_dofs)
    # start: the Newtonian solution at η_ref (one linear solve of the same system with n = 1)
    coef_n, jac_n, _, _ = _scalar_forms(eta_ref, 1.0, floor)
    K0 = skfem.asm(jac_n, basis, **coef_n(basis, np.zeros(N), wq))
    A0 = sp.bmat([[K0, load_col], [flux_row, None]], format="csr")
    b0 = np.zeros(N + 1)
    b0[N] = scale * Q
    z0 = np.zeros(N + 1)
    z0[free] = solve_linear(A0[free][:, free], b0[free])
    if n == 1.0:
        # Newtonian: the start is the solution (the problem is linear); report its residual
        result = NewtonResult(z0, [float(np.linalg.norm(residual(z0)[free]))], [], 0, "linear")
    else:
        # the velocity and the pressure gradient converge each to rtol (relative Newton step)
        result = solve_residual(residual, jacobian, z0, free_dofs=free, tol=rtol, max_iter=max_iter, name=name,
                                blocks=[np.flatnonzero(free < N), np.flatnonzero(free == N)],
                                reuse_below=0.0)  # a scalar section: its Jacobian costs a residual
    result.x = result.x.copy()
    result.x[N] *= G_ref  # back to Pa/m
    return result


def developed_flow(
    width_um: float = 20.0,
    height_um: Optional[float] = 20.0,
    flow_rate_ul_s: float = 0.04,
    consistency_pa_sn: float = 0.4057,
    flow_index: float = 0.6039,
    shape: str = "rectangle",
    radius_um: Optional[float] = None,
    *,
    density_kg_m3: float = 1000.0,
    cells: int = 16,
    grading: float = 1.5,
    mesh_size_um: Optional[float] = None,
    shear_rate_sq_floor_s2: float = 1e-3,
    rtol: float = 1e-10,
    max_iter: int = 40,
) -> DevelopedFlow:
    """Developed power-law flow in a rectangular duct or a pipe (seed §3.2.1, (3.4), (3.10)).

    Parameters
    ----------
    width_um, height_um : rectangle [µm] (height defaults to the width)
    flow_rate_ul_s : total flow rate Q [µl/s] (seed: 0.04)
    consistency_pa_sn, flow_index : power-law consistency m [Pa sⁿ] and index n (seed: 0.4057, 0.6039)
    shape : ``"rectangle"`` (quarter-symmetric P2 solve) or ``"circle"`` (pipe of
        ``radius_um``; 1D radial P2 solve)
    density_kg_m3 : only for the Reynolds number ρ u_mean D_h / η_app
    cells : elements per half-width (rectangle: cells × cells·(b/a) quarter
        mesh; circle: cells along the radius)
    grading : ≥ 1, refinement towards the walls (1 = uniform)
    mesh_size_um : alternatively, the largest element size [µm]
    shear_rate_sq_floor_s2 : the bound of (3.4) on γ̇² [s⁻²]

    Raises ValueError for non-positive sizes, flow rate, m or n, and for a
    channel narrower than ``mesh_size_um``;
    :class:`~rtdc_analysis.sim.solvers.ConvergenceError` if Newton fails.
    """
    import skfem

    from rtdc_analysis.sim.fluid import PowerLawFluid

    if shape not in ("rectangle", "circle"):
        raise ValueError(f"shape must be 'rectangle' or 'circle', got {shape!r}")
    Q_ul = _positive("flow_rate_ul_s", flow_rate_ul_s)
    m_pa_sn, n = consistency_pa_sn, flow_index
    fluid = PowerLawFluid(m_pa_sn, n, density_kg_m3, shear_rate_sq_floor_s2)  # validates m, n, ρ
    if not (isinstance(cells, (int, np.integer)) and cells >= 1):
        raise ValueError(f"cells must be a positive integer, got {cells!r}")
    grading = _positive("grading", grading)
    if grading < 1.0:
        raise ValueError(f"grading must be ≥ 1 (1 = uniform mesh), got {grading!r}")
    Q = Q_ul * UL_S_TO_M3_S

    if shape == "circle":
        if radius_um is None:
            raise ValueError("shape='circle' needs radius_um")
        R_um = _positive("radius_um", radius_um)
        R = R_um * UM_TO_M
        nr = cells
        if mesh_size_um is not None:
            h = _positive("mesh_size_um", mesh_size_um)
            if h > R_um:
                raise ValueError(f"the pipe (radius {R_um:g} µm) is narrower than the mesh size {h:g} µm")
            nr = max(nr, int(math.ceil(R_um / h)))
        mesh = skfem.MeshLine(_graded(R, nr, grading))
        basis = skfem.Basis(mesh, skfem.ElementLineP2())
        wall = basis.get_dofs(lambda x: _on(x[0], R)).all()
        u_mean = Q / (math.pi * R**2)
        gamma_ref = 4.0 * u_mean / R
        res = _solve_section(
            basis, lambda b: 2.0 * np.pi * b.global_coordinates()[0], 1.0, Q, fluid.consistency_pa_sn, fluid.flow_index,
            fluid.shear_rate_sq_floor_s2, gamma_ref, wall, rtol=rtol, max_iter=max_iter,
            name="developed pipe flow",
        )
        u, G = res.x[: basis.N], float(res.x[basis.N])
        u_max = float((basis.probes(np.array([[0.0]])) @ u)[0])
        # wall shear rate: derivative at r = R from the last element
        fb = skfem.FacetBasis(mesh, skfem.ElementLineP2(), facets=mesh.facets_satisfying(lambda x: _on(x[0], R)))
        gw = float(np.abs(fb.interpolate(u).grad[0]).mean())
        wall_mean = wall_max = gw
        width, height = 2 * R_um, 2 * R_um
        d_h = 2 * R
        area = math.pi * R**2
        # Newtonian pipe with the same G: Q = πR⁴G/(8μ)
        eta_equiv = math.pi * R**4 * G / (8.0 * Q)
    else:
        W_um = _positive("width_um", width_um)
        H_um = W_um if height_um is None else _positive("height_um", height_um)
        if radius_um is not None:
            raise ValueError("radius_um is only for shape='circle'")
        a, b = 0.5 * W_um * UM_TO_M, 0.5 * H_um * UM_TO_M
        ny = cells
        nz = max(1, int(round(cells * b / a)))
        if mesh_size_um is not None:
            h = _positive("mesh_size_um", mesh_size_um)
            narrow = min(W_um, H_um)
            if h > narrow:
                raise ValueError(f"the channel ({W_um:g} × {H_um:g} µm) is narrower than the mesh size {h:g} µm")
            ny = max(ny, int(math.ceil(0.5 * W_um / h)))
            nz = max(nz, int(math.ceil(0.5 * H_um / h)))
        mesh = skfem.MeshTri.init_tensor(_graded(a, ny, grading), _graded(b, nz, grading)).with_boundaries(
            {"wall": lambda x: _on(x[0], a) | _on(x[1], b)}
        )
        basis = skfem.Basis(mesh, skfem.ElementTriP2())
        wall = basis.get_dofs("wall").all()
        u_mean = Q / (4 * a * b)
        gamma_ref = 6.0 * u_mean / (2 * min(a, b))
        res = _solve_section(
            basis, lambda b_: 1.0, 4.0, Q, fluid.consistency_pa_sn, fluid.flow_index, fluid.shear_rate_sq_floor_s2,
            gamma_ref,
            wall, rtol=rtol, max_iter=max_iter, name="developed duct flow",
        )
        u, G = res.x[: basis.N], float(res.x[basis.N])
        u_max = float((basis.probes(np.array([[0.0], [0.0]])) @ u)[0])
        fb = skfem.FacetBasis(mesh, skfem.ElementTriP2(), facets=mesh.boundaries["wall"])
        ufb = fb.interpolate(u)
        dudn = np.abs(np.einsum("i...,i...->...", ufb.grad, fb.normals))
        wall_mean = float(np.sum(dudn * fb.dx) / np.sum(fb.dx))
        wall_max = float(dudn.max())
        width, height = W_um, H_um
        area = 4 * a * b
        d_h = 4 * area / (4 * (a + b))
        eta_equiv = _newtonian_duct_resistance(W_um, H_um) * G / Q
        R_um = None
    eta_app = float(fluid.viscosity_at_shear_rate_pa_s(wall_mean))
    return DevelopedFlow(
        shape=shape,
        width_um=float(width),
        height_um=float(height),
        radius_um=R_um,
        flow_rate_ul_s=Q_ul,
        consistency_pa_sn=fluid.consistency_pa_sn,
        flow_index=fluid.flow_index,
        density_kg_m3=fluid.density_kg_m3,
        u_max_m_s=u_max,
        u_mean_m_s=Q / area,
        dp_dx_pa_m=G,
        wall_shear_rate_s=wall_mean,
        max_wall_shear_rate_s=wall_max,
        apparent_viscosity_pa_s=eta_app,
        equivalent_newtonian_viscosity_pa_s=float(eta_equiv),
        reynolds_number=fluid.density_kg_m3 * (Q / area) * d_h / eta_app,
        n_dofs=basis.N + 1,
        newton_iterations=res.iterations,
        residual_history=res.residual_history,
        basis=basis,
        u_dofs_m_s=u,
    )


@functools.lru_cache(maxsize=64)
def _newtonian_duct_resistance(width_um: float, height_um: float) -> float:
    """Q/(G/μ) [m⁴] of the Newtonian duct, computed by FE (n = 1 of :func:`developed_flow`)."""
    flow = _developed_newtonian(width_um, height_um)
    # developed_flow with μ = 1: G = Q/k  ->  k = Q/G
    return flow[0] / flow[1]


@functools.lru_cache(maxsize=64)
def _developed_newtonian(width_um: float, height_um: float):
    import skfem

    a, b = 0.5 * width_um * UM_TO_M, 0.5 * height_um * UM_TO_M
    ny = 24
    nz = max(1, int(round(ny * b / a)))
    mesh = skfem.MeshTri.init_tensor(_graded(a, ny, 1.5), _graded(b, nz, 1.5)).with_boundaries(
        {"wall": lambda x: _on(x[0], a) | _on(x[1], b)}
    )
    basis = skfem.Basis(mesh, skfem.ElementTriP2())
    from skfem.models.poisson import laplace, unit_load

    from rtdc_analysis.sim.solvers import solve_linear

    K = skfem.asm(laplace, basis)
    f = skfem.asm(unit_load, basis)
    I = basis.complement_dofs(basis.get_dofs("wall"))
    u = np.zeros(basis.N)
    u[I] = solve_linear(K[I][:, I], f[I])  # μ = 1, G = 1
    Q = 4.0 * float(f @ u)
    return Q, 1.0


@dataclass(frozen=True)
class EquivalentChannel:
    """The pipe with the pressure drop of a rectangular duct at the same flow rate."""

    width_um: float
    height_um: float
    radius_um: float
    model: str
    diameter_factor: float  # 2R / width
    duct_dp_dx_pa_m: float
    pipe_dp_dx_pa_m: float


def equivalent_channel(
    width_um: float,
    height_um: Optional[float] = None,
    *,
    model: str = "newtonian",
    flow_rate_ul_s: float = 0.04,
    consistency_pa_sn: float = 0.4057,
    flow_index: float = 0.6039,
    cells: int = 16,
) -> EquivalentChannel:
    """Equivalent channel radius (Mietke et al. 2015; seed §3.2.4), computed.

    ``model="newtonian"``: the pipe with the same Newtonian flow resistance,
    R = (8 Q/(π G))^¼ for μ = 1, with the duct's G from an FE solve (no
    tabulated factor). For a square duct 2R/W comes out as 1.094.
    ``model="power-law"``: the pipe in which the power-law fluid (m, n) has
    the duct's pressure drop at ``flow_rate_ul_s``; the duct G from
    :func:`developed_flow`, the pipe from the analytic power-law pipe law.
    """
    W = _positive("width_um", width_um)
    H = W if height_um is None else _positive("height_um", height_um)
    m_pa_sn, n = consistency_pa_sn, flow_index
    if model == "newtonian":
        k_m4 = _newtonian_duct_resistance(W, H)  # Q = k G / μ
        R_m = (8.0 * k_m4 / math.pi) ** 0.25
        Q = _positive("flow_rate_ul_s", flow_rate_ul_s) * UL_S_TO_M3_S
        G_duct = Q / k_m4  # for μ = 1 Pa s
        G_pipe = 8.0 * Q / (math.pi * R_m**4)
    elif model == "power-law":
        flow = developed_flow(W, H, flow_rate_ul_s, m_pa_sn, n, cells=cells)
        Q = flow.flow_rate_m3_s
        G_duct = flow.dp_dx_pa_m
        # G = 2m((3n+1)Q/(nπ))^n R^-(3n+1)  ->  R
        R_m = (2.0 * m_pa_sn * ((3.0 * n + 1.0) * Q / (n * math.pi)) ** n / G_duct) ** (1.0 / (3.0 * n + 1.0))
        G_pipe = power_law_pipe_dp_dx_pa_m(Q, R_m, m_pa_sn, n)
    else:
        raise ValueError(f"model must be 'newtonian' or 'power-law', got {model!r}")
    R_um = R_m / UM_TO_M
    return EquivalentChannel(W, H, R_um, model, 2.0 * R_um / W, G_duct, G_pipe)


def equivalent_radius_um(width_um: float, height_um: Optional[float] = None, **kwargs) -> float:
    """Radius [µm] of the pipe with the duct's pressure drop; see :func:`equivalent_channel`.

    Defaults to the Newtonian equal-resistance radius (the seed's and the
    shipped LUTs' convention, 2R/W = 1.094 for a square channel).
    """
    return equivalent_channel(width_um, height_um, **kwargs).radius_um
