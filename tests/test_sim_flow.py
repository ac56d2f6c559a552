"""Power-law Navier–Stokes forms (sim.fluid) and developed duct/pipe flow (sim.flow).

Every expected value is analytic (Poiseuille, power-law slit and pipe profiles,
the series solution for a rectangular duct), a finite-difference derivative,
or a number printed in the seed (0.184 m/s, 6 mPa s).
"""
from __future__ import annotations

import numpy as np
import pytest

skfem = pytest.importorskip("skfem")

from rtdc_analysis.sim.fluid import (  # noqa: E402
    NavierStokesForms,
    PowerLawFluid,
    bounded_shear_rate_s,
    pressure_dofs,
    set_velocity,
    shear_rate_squared_s2,
    solve_steady,
    taylor_hood_basis,
    velocity_dofs,
)

SEED_FLUID = dict(consistency_pa_sn=0.4057, flow_index=0.6039)


# -- viscosity law (3.4) -------------------------------------------------------------------


def test_power_law_viscosity_matches_formula_and_bound():
    fluid = PowerLawFluid()
    gamma = np.array([0.0, 1e-3, 1.0, 4.13e4, 1e6])
    eta = fluid.viscosity_at_shear_rate_pa_s(gamma)
    bounded = np.sqrt(np.maximum(gamma**2, 0.001))
    assert np.allclose(eta, 0.4057 * bounded ** (0.6039 - 1.0), rtol=1e-14)
    # the seed's 6 mPa s at the RT-DC wall shear rate of ~4e4 1/s
    assert 5.5e-3 < fluid.viscosity_at_shear_rate_pa_s(4.13e4) < 6.5e-3


def test_viscosity_derivative_is_the_derivative():
    fluid = PowerLawFluid(consistency_pa_sn=0.3, flow_index=0.55)
    g = np.array([0.01, 1.0, 3.7e2, 1.6e9])
    h = 1e-6 * g
    fd = (fluid.viscosity_pa_s(g + h) - fluid.viscosity_pa_s(g - h)) / (2 * h)
    assert np.allclose(fluid.viscosity_derivative(g), fd, rtol=1e-6)
    # zero where the bound is active (η is constant there)
    assert np.all(fluid.viscosity_derivative(np.array([0.0, 1e-4])) == 0.0)
    assert np.all(PowerLawFluid.newtonian(1e-3).viscosity_derivative(g) == 0.0)


def test_shear_rate_of_simple_shear_and_hoop():
    # simple shear u = (γ y, 0): 2 S:S = γ²
    grad = np.zeros((2, 2, 3))
    grad[0, 1] = [0.0, 2.0, 5.0]
    assert np.allclose(shear_rate_squared_s2(grad), [0.0, 4.0, 25.0])
    assert np.allclose(bounded_shear_rate_s(grad), [np.sqrt(1e-3), 2.0, 5.0])
    # uniaxial extension u = (ε x, −ε r/2) in the meridian plane: 2 S:S = 3 ε²
    eps = 3.0
    g2 = np.zeros((2, 2, 1))
    g2[0, 0], g2[1, 1] = eps, -eps / 2
    assert np.allclose(shear_rate_squared_s2(g2, hoop_rate_s=np.array([-eps / 2])), 3 * eps**2)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(flow_index=0.0), "flow_index"),
        (dict(flow_index=-0.5), "flow_index"),
        (dict(consistency_pa_sn=0.0), "consistency"),
        (dict(consistency_pa_sn=float("nan")), "consistency"),
        (dict(density_kg_m3=-1.0), "density"),
    ],
)
def test_bad_fluid_parameters_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PowerLawFluid(**kwargs)


# -- Newton linearisation ------------------------------------------------------------------


@pytest.mark.parametrize("geometry", ["cartesian", "axisymmetric", "depth-averaged"])
@pytest.mark.parametrize("inertia", [True, False])
@pytest.mark.parametrize("frame", [False, True])
def test_jacobian_is_derivative_of_residual(geometry, inertia, frame):
    mesh = skfem.MeshTri.init_tensor(np.linspace(0, 2, 5), np.linspace(0.1, 1, 4))
    basis = taylor_hood_basis(mesh)
    gap = 0.3 if geometry == "depth-averaged" else None
    ns = NavierStokesForms(PowerLawFluid(0.4, 0.6, 800.0), geometry, inertia, gap_height_m=gap)
    rng = np.random.default_rng(3)
    x, dx = rng.standard_normal(basis.N), rng.standard_normal(basis.N)
    kw = {"frame_velocity": rng.standard_normal(basis.split_bases()[0].N)} if frame else {}
    J, _ = ns.assemble(basis, x, **kw)
    h = 1e-6
    fd = (ns.assemble_residual(basis, x + h * dx, **kw) - ns.assemble_residual(basis, x - h * dx, **kw)) / (2 * h)
    assert np.max(np.abs(fd - J @ dx)) < 1e-7 * np.max(np.abs(J @ dx))


def test_frozen_convective_velocity_is_oseen():
    mesh = skfem.MeshTri.init_tensor(np.linspace(0, 1, 4), np.linspace(0, 1, 4))
    basis = taylor_hood_basis(mesh)
    ns = NavierStokesForms(PowerLawFluid.newtonian(1.0, 1000.0), "cartesian")
    rng = np.random.default_rng(0)
    x, dx = rng.standard_normal(basis.N), rng.standard_normal(basis.N)
    c = rng.standard_normal(basis.split_bases()[0].N)
    J, R = ns.assemble(basis, x, convective=c)
    # with c frozen and η constant the residual is linear in x: R(x+dx) = R(x) + J dx
    assert np.allclose(ns.assemble_residual(basis, x + dx, convective=c), R + J @ dx, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="either"):
        ns.coefficients(basis, x, convective=c, frame_velocity=c)


# -- channel flows with an analytic solution ---------------------------------------------------


def channel_mesh(length, height, nx, ny, r0=0.0):
    return skfem.MeshTri.init_tensor(
        np.linspace(0, length, nx + 1), np.linspace(r0, r0 + height, ny + 1)
    ).with_boundaries(
        {
            "inlet": lambda x: np.isclose(x[0], 0),
            "outlet": lambda x: np.isclose(x[0], length),
            "top": lambda x: np.isclose(x[1], r0 + height),
            "bottom": lambda x: np.isclose(x[1], r0),
        }
    )


def solve_channel(mesh, fluid, geometry, inlet, inertia=True):
    """Inlet profile, no slip on top (and bottom unless axis), outlet: u_y = 0, zero normal traction."""
    basis = taylor_hood_basis(mesh)
    ns = NavierStokesForms(fluid, geometry, inertia=inertia)
    x = basis.zeros()
    D = [set_velocity(basis, x, "inlet", inlet), velocity_dofs(basis, "top"), velocity_dofs(basis, "outlet", 1)]
    D.append(velocity_dofs(basis, "bottom", 1 if geometry == "axisymmetric" else None))
    I = np.setdiff1d(np.arange(basis.N), np.concatenate(D))
    return basis, solve_steady(ns, basis, x, I)


@pytest.mark.parametrize("geometry", ["cartesian", "axisymmetric"])
def test_newtonian_poiseuille_is_reproduced_exactly(geometry):
    """P2/P1 contains the parabola and the linear pressure: errors at round-off, with inertia."""
    L, H, U, mu = 60e-6, 10e-6, 0.15, 6e-3
    fluid = PowerLawFluid.newtonian(mu, 1000.0)
    if geometry == "cartesian":
        profile = lambda X: np.array([4 * U * X[1] * (H - X[1]) / H**2, 0 * X[1]])  # noqa: E731
        G = 8 * mu * U / H**2
    else:
        profile = lambda X: np.array([U * (1 - X[1] ** 2 / H**2), 0 * X[1]])  # noqa: E731
        G = 4 * mu * U / H**2
    basis, out = solve_channel(channel_mesh(L, H, 12, 4), fluid, geometry, profile)
    x = out.x
    ux, uy, ip = velocity_dofs(basis, None, 0), velocity_dofs(basis, None, 1), pressure_dofs(basis)
    assert np.max(np.abs(x[ux] - profile(basis.doflocs[:, ux])[0])) < 1e-10 * U
    assert np.max(np.abs(x[uy])) < 1e-10 * U
    assert np.max(np.abs(x[ip] - G * (L - basis.doflocs[0, ip]))) < 1e-9 * G * L


def power_law_slit(n, m, G, h):
    """Planar power-law flow between walls at y = 0 and 2h (centre y = h)."""
    k = (G / m) ** (1 / n) * n / (n + 1)
    return lambda y: k * (h ** (1 + 1 / n) - np.abs(y - h) ** (1 + 1 / n))


def power_law_pipe(n, m, G, R):
    """u(r) = u_max (1 − (r/R)^((n+1)/n)), u_max = n/(n+1) (G/(2m))^(1/n) R^((n+1)/n)."""
    umax = n / (n + 1) * (G / (2 * m)) ** (1 / n) * R ** ((n + 1) / n)
    return lambda r: umax * (1 - (np.abs(r) / R) ** ((n + 1) / n)), umax


@pytest.mark.parametrize("geometry", ["cartesian", "axisymmetric"])
def test_power_law_channel_against_analytic_profile(geometry):
    """Developed power-law flow is an exact Navier–Stokes solution; the FE solution converges to it."""
    m, n = SEED_FLUID["consistency_pa_sn"], SEED_FLUID["flow_index"]
    G = 4.8e7  # Pa/m, the RT-DC channel's order of magnitude
    fluid = PowerLawFluid(m, n, 1000.0)
    if geometry == "cartesian":
        h = 10e-6
        u_exact = power_law_slit(n, m, G, h)
        H = 2 * h
    else:
        H = 10e-6
        u_exact, umax = power_law_pipe(n, m, G, H)
        # u_max = u_mean (3n+1)/(n+1) with u_mean = (1/πR²)∫u 2πr dr
        r = np.linspace(0, H, 20001)
        f = u_exact(r) * 2 * np.pi * r
        umean = np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(r)) / (np.pi * H**2)
        assert umax == pytest.approx(umean * (3 * n + 1) / (n + 1), rel=1e-6)
    profile = lambda X: np.array([u_exact(X[1]), 0 * X[1]])  # noqa: E731
    errors = []
    for ny in (4, 8):
        basis, out = solve_channel(channel_mesh(4 * H, H, 4 * ny, ny), fluid, geometry, profile)
        ux = velocity_dofs(basis, None, 0)
        mid = ux[np.isclose(basis.doflocs[0, ux], 2 * H)]
        errors.append(np.max(np.abs(out.x[mid] - u_exact(basis.doflocs[1, mid])))
                      / np.max(u_exact(basis.doflocs[1, mid])))
        ip = pressure_dofs(basis)
        slope = np.polyfit(basis.doflocs[0, ip], out.x[ip], 1)[0]
        assert -slope == pytest.approx(G, rel=0.02)
    assert errors[1] < 5e-3
    assert errors[1] < 0.6 * errors[0]  # mesh convergence


@pytest.mark.parametrize("case", ["tri-cartesian", "tri-axisymmetric", "tri-depth-averaged", "tet",
                                  "curved-tri2-axisymmetric"])
def test_vectorized_assembly_equals_the_forms(case):
    """The fast assembler evaluates exactly the decorated scikit-fem forms (all options)."""
    if case == "tet":
        mesh, geometry = (skfem.MeshTet.init_tensor(np.linspace(0, 1, 4), np.linspace(0.1, 1, 3), np.linspace(0, 1, 3)),
                          "cartesian")
    elif case == "curved-tri2-axisymmetric":
        mesh, geometry = skfem.MeshTri2.init_circle(1).translated((0.0, 2.0)), "axisymmetric"
    else:
        mesh = skfem.MeshTri.init_tensor(np.linspace(0, 2, 6), np.linspace(0.1, 1, 4))
        geometry = case.split("-", 1)[1]
    basis = taylor_hood_basis(mesh)
    rng = np.random.default_rng(5)
    x = rng.standard_normal(basis.N)
    fv = rng.standard_normal(basis.split_bases()[0].N)
    options = ({}, {"frame_velocity": fv}, {"convective": fv},
               {"u_previous": fv, "dt_s": 0.1, "body_force_n_m3": np.arange(mesh.dim()) + 1.0})
    combos = [(f, i, kw) for f in (PowerLawFluid(0.4, 0.6, 800.0), PowerLawFluid.newtonian(0.1, 900.0))
              for i in (True, False) for kw in options]
    if case == "tet":  # the form path costs 34² calls per element: check a spanning subset
        combos = [combos[1], combos[2], combos[7], combos[11]]
    for fluid, inertia, kw in combos:
        ns = NavierStokesForms(fluid, geometry, inertia, gap_height_m=0.2 if geometry == "depth-averaged" else None)
        J_ref, R_ref = ns.assemble(basis, x, method="forms", **kw)
        J, R = ns.assemble(basis, x, **kw)
        assert abs(J - J_ref).max() <= 1e-12 * abs(J_ref).max()
        assert np.max(np.abs(R - R_ref)) <= 1e-12 * np.max(np.abs(R_ref))


def test_depth_averaged_wide_channel_has_the_slit_pressure_gradient():
    """Far from the side walls of a wide chip region the depth-averaged model is Hele-Shaw flow:
    G = K ū^n with the power-law slit law K = m((2n+1)/n)^n (2/h)^(n+1)."""
    m, n, h = SEED_FLUID["consistency_pa_sn"], SEED_FLUID["flow_index"], 20e-6
    W, L, ubar = 400e-6, 400e-6, 0.01
    fluid = PowerLawFluid(m, n, 1000.0)
    mesh = channel_mesh(L, W, 16, 16)
    basis = taylor_hood_basis(mesh)
    ns = NavierStokesForms(fluid, "depth-averaged", gap_height_m=h)
    # inflow: plug with thin wall layers of the depth scale
    prof = lambda X: np.array([ubar * (1 - np.exp(-X[1] / h)) * (1 - np.exp(-(W - X[1]) / h)), 0 * X[1]])  # noqa: E731
    x = basis.zeros()
    D = [set_velocity(basis, x, "inlet", prof), velocity_dofs(basis, "top"), velocity_dofs(basis, "bottom"),
         velocity_dofs(basis, "outlet", 1)]
    out = solve_steady(ns, basis, x, np.setdiff1d(np.arange(basis.N), np.concatenate(D)))
    ip = pressure_dofs(basis)
    X = basis.doflocs[:, ip]
    centre = (np.abs(X[1] - W / 2) < W / 4) & (X[0] > L / 4) & (X[0] < 3 * L / 4)
    slope = np.polyfit(X[0, centre], out.x[ip][centre], 1)[0]
    # the local depth-averaged speed on the centre line (the wall layers set it, not the inlet)
    ux = velocity_dofs(basis, None, 0)
    mid = ux[np.isclose(basis.doflocs[1, ux], W / 2) & np.isclose(basis.doflocs[0, ux], L / 2)]
    u_centre = float(out.x[mid][0])
    assert 0.85 * ubar < u_centre < 1.05 * ubar
    K = m * ((2 * n + 1) / n) ** n * (2 / h) ** (n + 1)
    assert -slope == pytest.approx(K * u_centre**n, rel=0.005)


# -- developed duct and pipe flow (sim.flow) -------------------------------------------------

from rtdc_analysis.sim.flow import (  # noqa: E402
    developed_flow,
    equivalent_channel,
    equivalent_radius_um,
    power_law_pipe_profile,
)
from rtdc_analysis.sim.solvers import ConvergenceError  # noqa: E402

Q_SEED_M3_S = 0.04e-9


def rectangular_duct_series(width, height, mu, G, terms=200):
    """Newtonian duct flow, half-widths a (y) and b (z): (u_centre, Q) from the classical series.

    u(y, z) = 16a²G/(μπ³) Σ_{i odd} (−1)^((i−1)/2) [1 − cosh(iπz/2a)/cosh(iπb/2a)] cos(iπy/2a)/i³,
    Q = 4ba³G/(3μ) [1 − 192a/(π⁵b) Σ_{i odd} tanh(iπb/2a)/i⁵]   (e.g. White, Viscous Fluid Flow).
    """
    a, b = width / 2, height / 2
    i = np.arange(1, 2 * terms, 2, dtype=float)
    x = i * np.pi * b / (2 * a)
    sech = 2 * np.exp(-x) / (1 + np.exp(-2 * x))
    u0 = 16 * a**2 * G / (mu * np.pi**3) * np.sum((-1) ** ((i - 1) / 2) * (1 - sech) / i**3)
    Q = 4 * b * a**3 * G / (3 * mu) * (1 - 192 * a / (np.pi**5 * b) * np.sum(np.tanh(i * np.pi * b / (2 * a)) / i**5))
    return u0, Q


def herold_wall_shear_rate(flow_rate_m3_s, width_m, n):
    """Mean wall shear rate of a power-law fluid in a square duct, Herold (2017) / Son (2007).

    The shear-rate part of dclab's 'herold-2017' viscosity model (reference.md), with the
    flow index of our fluid instead of the one of 0.49 % MC-PBS.
    """
    term1 = 1.1856 * 6 * flow_rate_m3_s / width_m**3 * 2 / 3
    term2 = 0.6771 / 0.5928 + 0.2121 / (0.5928 * n)
    return term1 * term2


def test_seed_channel_numbers():
    """20 × 20 µm, 0.04 µl/s, m = 0.4057 Pa sⁿ, n = 0.6039: seed §3.3.1."""
    flow = developed_flow(width_um=20, height_um=20, flow_rate_ul_s=0.04, consistency_pa_sn=0.4057, flow_index=0.6039,
                          shape="rectangle")
    # "a maximum velocity magnitude of 0.184 m/s in the centre of the channel"
    assert round(flow.u_max_m_s, 3) == 0.184
    assert round(flow.u_max_m_s, 4) == 0.1841
    # "the apparent viscosity ... 6 mPa s" (Herold 2017: η at the mean wall shear rate)
    assert round(flow.apparent_viscosity_pa_s * 1e3) == 6
    # independent estimate of the mean wall shear rate (Son's approximation, ~1 %)
    assert flow.wall_shear_rate_s == pytest.approx(herold_wall_shear_rate(Q_SEED_M3_S, 20e-6, 0.6039), rel=0.015)
    # force balance: mean wall shear stress G·A/P is what the wall feels on average
    assert flow.wall_shear_stress_pa == pytest.approx(flow.dp_dx_pa_m * 400e-12 / 80e-6)
    assert flow.u_mean_m_s == pytest.approx(Q_SEED_M3_S / 400e-12)
    assert 0.1 < flow.reynolds_number < 1.0  # "Re ≈ 0.3"
    # the field integrates back to the flow rate (P2 nodal values on a fine probe grid)
    y = np.linspace(-10e-6, 10e-6, 201)
    Y, Z = np.meshgrid(y, y)
    U = flow.velocity_at_m(Y, Z)
    Q_probe = np.trapezoid(np.trapezoid(U, y, axis=1), y)
    assert Q_probe == pytest.approx(Q_SEED_M3_S, rel=2e-3)
    assert flow.velocity_at_um(0.0, 0.0) == pytest.approx(flow.u_max_m_s)
    assert flow.velocity_at_um(10.0, 3.0) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("width_um, height_um", [(20.0, 20.0), (30.0, 15.0), (10.0, 25.0)])
def test_newtonian_duct_against_series(width_um, height_um):
    mu = 6e-3
    flow = developed_flow(width_um, height_um, flow_rate_ul_s=0.04, consistency_pa_sn=mu, flow_index=1.0)
    u0_unit, Q_unit = rectangular_duct_series(width_um * 1e-6, height_um * 1e-6, mu, 1.0)
    G = Q_SEED_M3_S / Q_unit
    assert flow.dp_dx_pa_m == pytest.approx(G, rel=1e-5)
    assert flow.u_max_m_s == pytest.approx(u0_unit * G, rel=1e-5)
    assert flow.equivalent_newtonian_viscosity_pa_s == pytest.approx(mu, rel=1e-5)


@pytest.mark.parametrize("n", [0.6039, 1.0, 0.35])
def test_power_law_pipe_against_analytic_profile(n):
    R_um, m = 10.9386, 0.4057
    flow = developed_flow(flow_rate_ul_s=0.04, consistency_pa_sn=m, flow_index=n, shape="circle", radius_um=R_um)
    R = R_um * 1e-6
    profile, u_mean, u_max = power_law_pipe_profile(Q_SEED_M3_S, R, n)
    assert u_max == pytest.approx(u_mean * (3 * n + 1) / (n + 1))
    assert flow.u_max_m_s == pytest.approx(u_max, rel=2e-4)
    assert flow.u_mean_m_s == pytest.approx(u_mean)
    G = 2 * m / R * ((3 * n + 1) / n * u_mean / R) ** n
    assert flow.dp_dx_pa_m == pytest.approx(G, rel=2e-4)
    assert flow.wall_shear_rate_s == pytest.approx((3 * n + 1) / n * u_mean / R, rel=2e-3)
    r = np.linspace(0, R, 23)
    assert np.allclose(flow.radial_profile(r), profile(r), rtol=0, atol=2e-3 * u_max)
    assert flow.velocity_at_m(3e-6, 4e-6) == pytest.approx(float(profile(5e-6)), rel=2e-3)


def test_mesh_convergence_of_duct_flow():
    ref = developed_flow(cells=32)
    errors = []
    for cells in (4, 8, 16):
        f = developed_flow(cells=cells)
        errors.append((abs(f.u_max_m_s / ref.u_max_m_s - 1), abs(f.dp_dx_pa_m / ref.dp_dx_pa_m - 1),
                       abs(f.wall_shear_rate_s / ref.wall_shear_rate_s - 1)))
    errors = np.array(errors)
    assert np.all(np.diff(errors, axis=0) < 0)  # every measure improves with the mesh
    assert errors[1, 0] < 5e-5  # 8 cells per half-width: 4 digits of the centre velocity


def test_equivalent_radius_newtonian_factor_is_computed():
    eq = equivalent_channel(20.0)
    # Mietke et al. 2015 / the seed: 1.094 on the diameter
    assert round(eq.diameter_factor, 3) == 1.094
    # against the series solution: R = (8 k / π)^¼ with k = Q/(G/μ)
    _, k = rectangular_duct_series(20e-6, 20e-6, 1.0, 1.0)
    assert eq.radius_um == pytest.approx((8 * k / np.pi) ** 0.25 * 1e6, rel=1e-5)
    assert equivalent_radius_um(20.0) == pytest.approx(eq.radius_um)
    # scales with the size: a 30 µm channel
    assert equivalent_radius_um(30.0) == pytest.approx(1.5 * eq.radius_um, rel=1e-5)


def test_equivalent_radius_power_law():
    eq = equivalent_channel(20.0, model="power-law", flow_rate_ul_s=0.04, consistency_pa_sn=0.4057, flow_index=0.6039)
    # the pipe of that radius, solved by FE, has the duct's pressure gradient
    pipe = developed_flow(flow_rate_ul_s=0.04, shape="circle", radius_um=eq.radius_um)
    assert pipe.dp_dx_pa_m == pytest.approx(eq.duct_dp_dx_pa_m, rel=2e-4)
    newt = equivalent_channel(20.0)
    # shear thinning moves the equal-resistance radius only slightly (reference.md: 0.24 % in G)
    assert abs(eq.radius_um / newt.radius_um - 1) < 3e-3
    assert eq.radius_um != newt.radius_um


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(flow_index=0.0), "flow_index"),
        (dict(flow_index=-1.0), "flow_index"),
        (dict(flow_rate_ul_s=-0.04), "flow_rate_ul_s"),
        (dict(flow_rate_ul_s=0.0), "flow_rate_ul_s"),
        (dict(width_um=0.0), "width_um"),
        (dict(height_um=-2.0), "height_um"),
        (dict(consistency_pa_sn=-0.4), "consistency"),
        (dict(mesh_size_um=25.0), "narrower than the mesh size"),
        (dict(shape="circle"), "radius_um"),
        (dict(shape="circle", radius_um=5.0, mesh_size_um=6.0), "narrower than the mesh size"),
        (dict(shape="ellipse"), "shape"),
        (dict(grading=0.5), "grading"),
    ],
)
def test_bad_parameters_get_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        developed_flow(**kwargs)


def test_points_outside_the_channel_are_an_error():
    flow = developed_flow(cells=4)
    with pytest.raises(ValueError, match="outside"):
        flow.velocity_at_um(12.0, 0.0)
    with pytest.raises(ValueError, match="outside"):
        flow.velocity_at_m(5.0, 0.0)  # µm passed as m


def test_newton_failure_is_reported_with_history():
    with pytest.raises(ConvergenceError) as info:
        developed_flow(max_iter=1)
    assert len(info.value.residual_history) == 2
    assert "developed duct flow" in str(info.value)


def test_cli_flow_developed(capsys):
    import json

    from rtdc_analysis.cli import main

    assert main(["flow", "developed", "--json", "--cells", "8"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert round(out["u_max_m_s"], 4) == 0.1841
    assert round(out["apparent_viscosity_pa_s"] * 1e3) == 6
    assert round(2 * out["equivalent_radius_newtonian_um"] / 20.0, 3) == 1.094
    assert main(["flow", "developed", "--flow-rate-ul-s", "-1"]) == 2
    assert "--flow-rate-ul-s" in capsys.readouterr().err  # the flag is the parameter's name
    assert main(["flow"]) == 2


def test_moved_mesh_reuses_the_pattern_and_assembles_correctly():
    """ALE: same connectivity, new coordinates -> cached pattern, values of the new geometry."""
    mesh = skfem.MeshTri.init_tensor(np.linspace(0, 2, 6), np.linspace(0.1, 1, 4))
    moved = mesh.translated(0.05 * np.sin(mesh.p[::-1]))
    ns = NavierStokesForms(PowerLawFluid(0.4, 0.6, 800.0), "axisymmetric")
    b1, b2 = taylor_hood_basis(mesh), taylor_hood_basis(moved)
    x = np.random.default_rng(1).standard_normal(b1.N)
    ns.assemble(b1, x)
    J2, R2 = ns.assemble(b2, x)
    from rtdc_analysis.sim import assembly

    assert b2._rtdc_assembly_data["pattern"] is b1._rtdc_assembly_data["pattern"]
    J_ref, R_ref = ns.assemble(b2, x, method="forms")
    assert abs(J2 - J_ref).max() <= 1e-12 * abs(J_ref).max()
    assert np.max(np.abs(R2 - R_ref)) <= 1e-12 * np.max(np.abs(R_ref))
    assert len(assembly._PATTERN_CACHE) <= assembly._PATTERN_CACHE_SIZE


def test_moved_geometry_equals_scikit_fem_isoparametric_basis():
    """The fast geometry of a moved quadratic mesh = scikit-fem's isoparametric basis on it."""
    from rtdc_analysis.sim import assembly

    mesh = skfem.MeshTri2.from_mesh(skfem.MeshTri.init_tensor(np.linspace(0, 2, 5), np.linspace(0.1, 1, 4)))
    rng = np.random.default_rng(3)
    moved_nodes = mesh.doflocs + 0.02 * rng.standard_normal(mesh.doflocs.shape)
    from dataclasses import replace

    moved = replace(mesh, doflocs=moved_nodes)
    space = assembly.MixedSpace(taylor_hood_basis(mesh, intorder=4))
    fast = assembly.moved_geometry(space, moved_nodes)
    ref = assembly.assembly_data(taylor_hood_basis(moved, intorder=4))
    for key in ("grad", "dx", "x"):
        assert np.allclose(fast[key], ref[key], rtol=1e-12, atol=1e-14 * np.abs(ref[key]).max())
    ns = NavierStokesForms(PowerLawFluid(0.4, 0.6, 800.0), "axisymmetric")
    x = rng.standard_normal(space.N)
    J1, R1 = ns.assemble(fast, x)
    J2, R2 = ns.assemble(taylor_hood_basis(moved, intorder=4), x, method="forms")
    assert abs(J1 - J2).max() <= 1e-11 * abs(J2).max()
    assert np.max(np.abs(R1 - R2)) <= 1e-11 * np.max(np.abs(R2))


@pytest.mark.parametrize("geometry", ["axisymmetric", "cartesian"])
@pytest.mark.parametrize("inertia", [False, True])
def test_analytic_shape_derivative_equals_complex_step(geometry, inertia):
    """∂R/∂X written out (δ∇f = −G(f)G(V), δ(w dx) = tr G(V) w dx) = complex-step differentiation."""
    from rtdc_analysis.sim import assembly

    rng = np.random.default_rng(7)
    if geometry == "axisymmetric":
        base = skfem.MeshTri.init_tensor(np.linspace(0, 2, 6), np.linspace(0.1, 1, 4))
        mesh = skfem.MeshTri2.from_mesh(base)
    else:
        base = skfem.MeshTet.init_tensor(np.linspace(0, 1, 3), np.linspace(0, 1, 3), np.linspace(0, 1, 3))
        mesh = skfem.MeshTet2.from_mesh(base)
    from dataclasses import replace

    nodes = mesh.doflocs + 0.01 * rng.standard_normal(mesh.doflocs.shape)
    nodes[1] = np.abs(nodes[1]) + 0.05
    mesh = replace(mesh, doflocs=nodes)
    basis = taylor_hood_basis(mesh, intorder=4)
    ns = NavierStokesForms(PowerLawFluid(0.4, 0.6, 1000.0), geometry, inertia=inertia)
    x = rng.standard_normal(basis.N)
    A = assembly.assembly_data(basis)
    analytic = ns.assemble_shape_derivative(A, x)
    reference = assembly.shape_derivative_complex_step(ns, A, x)
    assert abs(analytic - reference).max() <= 1e-12 * abs(reference).max()
