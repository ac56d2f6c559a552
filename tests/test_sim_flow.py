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

SEED_FLUID = dict(m_pa_sn=0.4057, n=0.6039)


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
    fluid = PowerLawFluid(m_pa_sn=0.3, n=0.55)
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
        (dict(n=0.0), "flow behaviour index"),
        (dict(n=-0.5), "flow behaviour index"),
        (dict(m_pa_sn=0.0), "consistency"),
        (dict(m_pa_sn=float("nan")), "consistency"),
        (dict(density_kg_m3=-1.0), "density"),
    ],
)
def test_bad_fluid_parameters_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PowerLawFluid(**kwargs)


# -- Newton linearisation ------------------------------------------------------------------


@pytest.mark.parametrize("geometry", ["cartesian", "axisymmetric"])
@pytest.mark.parametrize("inertia", [True, False])
@pytest.mark.parametrize("frame", [False, True])
def test_jacobian_is_derivative_of_residual(geometry, inertia, frame):
    mesh = skfem.MeshTri.init_tensor(np.linspace(0, 2, 5), np.linspace(0.1, 1, 4))
    basis = taylor_hood_basis(mesh)
    ns = NavierStokesForms(PowerLawFluid(0.4, 0.6, 800.0), geometry, inertia)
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
    return skfem.MeshTri.init_tensor(np.linspace(0, length, nx + 1), np.linspace(r0, r0 + height, ny + 1)).with_boundaries(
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
    m, n = SEED_FLUID["m_pa_sn"], SEED_FLUID["n"]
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
        errors.append(np.max(np.abs(out.x[mid] - u_exact(basis.doflocs[1, mid]))) / np.max(u_exact(basis.doflocs[1, mid])))
        ip = pressure_dofs(basis)
        slope = np.polyfit(basis.doflocs[0, ip], out.x[ip], 1)[0]
        assert -slope == pytest.approx(G, rel=0.02)
    assert errors[1] < 5e-3
    assert errors[1] < 0.6 * errors[0]  # mesh convergence


@pytest.mark.parametrize("case", ["tri-cartesian", "tri-axisymmetric", "tet", "curved-tri2-axisymmetric"])
def test_vectorized_assembly_equals_the_forms(case):
    """The fast assembler evaluates exactly the decorated scikit-fem forms (all options)."""
    if case == "tet":
        mesh, geometry = skfem.MeshTet.init_tensor(np.linspace(0, 1, 4), np.linspace(0.1, 1, 3), np.linspace(0, 1, 3)), "cartesian"
    elif case == "curved-tri2-axisymmetric":
        mesh, geometry = skfem.MeshTri2.init_circle(1).translated((0.0, 2.0)), "axisymmetric"
    else:
        mesh = skfem.MeshTri.init_tensor(np.linspace(0, 2, 6), np.linspace(0.1, 1, 4))
        geometry = case.split("-")[1]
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
        ns = NavierStokesForms(fluid, geometry, inertia)
        J_ref, R_ref = ns.assemble(basis, x, method="forms", **kw)
        J, R = ns.assemble(basis, x, **kw)
        assert abs(J - J_ref).max() <= 1e-12 * abs(J_ref).max()
        assert np.max(np.abs(R - R_ref)) <= 1e-12 * np.max(np.abs(R_ref))
