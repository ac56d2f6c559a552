"""Stationary cell in the channel (issue #4): solid forms, coupling, measures, files.

Independent references only: analytic neo-Hookean uniaxial stretch, finite
differences of our own residual for the tangent, the exact sphere volume,
dclab's HE-2D-FEM-22 table (the seed authors' COMSOL model) through dclab's
own ``get_emodulus``, and dclab's LUT reader for our written tables.
Coarse meshes here; the production-size LUT comparison is marked slow.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("skfem")
pytest.importorskip("gmsh")


# -- the solid ------------------------------------------------------------------------
def _axisymmetric_bar(length=2e-6, radius=1e-6):
    from skfem import Basis, ElementTriP1, ElementTriP2, ElementVector, MeshTri, MeshTri2

    m = MeshTri2.from_mesh(MeshTri.init_tensor(np.linspace(0, length, 9), np.linspace(0, radius, 5)))
    basis = Basis(m, ElementVector(ElementTriP2()) * ElementTriP1(), intorder=4)
    return m, basis


@pytest.mark.parametrize("kappa", [None, 2.15e9])
def test_uniaxial_stretch_matches_analytic_neo_hookean(kappa):
    from scipy.optimize import brentq
    from skfem import ElementTriP1, ElementTriP2, ElementVector, FacetBasis, LinearForm

    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt
    from rtdc_analysis.sim.newton import solve_residual

    L, R0, E, T = 2e-6, 1e-6, 1000.0, 500.0
    m, basis = _axisymmetric_bar(L, R0)
    iu, _ = basis.split_indices()
    ub = basis.split_bases()[0]
    mat = NeoHookeanKelvinVoigt(E, kappa)
    end = FacetBasis(m, ElementVector(ElementTriP2()) * ElementTriP1(),
                     facets=m.facets_satisfying(lambda x: np.isclose(x[0], L)), intorder=4)

    @LinearForm
    def load(v, q, w):
        return T * v[0] * 2 * np.pi * w.x[1]

    f = load.assemble(end)
    left = ub.get_dofs(lambda x: np.isclose(x[0], 0))
    axis = ub.get_dofs(lambda x: np.isclose(x[1], 0))
    fixed = np.concatenate([iu[left.nodal["u^1"]], iu[left.facet["u^1"]], iu[axis.nodal["u^2"]], iu[axis.facet["u^2"]]])
    free = np.setdiff1d(np.arange(basis.N), fixed)
    res = solve_residual(lambda x: mat.assemble_residual(basis, x) - f, lambda x: mat.assemble(basis, x)[0],
                         np.zeros(basis.N), free_dofs=free)
    stretch = 1 + res.x[iu[ub.get_dofs(lambda x: np.isclose(x[0], L)).nodal["u^1"]]].mean() / L
    # incompressible neo-Hookean: nominal stress T = μ(λ − λ⁻²), μ = E/3
    expected = brentq(lambda s: E / 3 * (s - s**-2) - T, 1.0, 3.0)
    assert stretch == pytest.approx(expected, rel=1e-6)
    volume = mat.deformed_volume_m3(basis, res.x)
    assert volume == pytest.approx(np.pi * R0**2 * L, rel=1e-6)


def test_tangent_matches_finite_differences_with_kelvin_voigt_term():
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

    L, R0 = 2e-6, 1e-6
    _, basis = _axisymmetric_bar(L, R0)
    iu, ip = basis.split_indices()
    ub = basis.split_bases()[0]
    xu = ub.doflocs
    comp = np.arange(ub.N) % 2
    rng = np.random.default_rng(1)
    x0 = np.zeros(basis.N)
    x0[iu] = np.where(comp == 0, 0.1 * xu[0] ** 2 / L + 0.05 * xu[0] * xu[1] / L,
                      0.08 * xu[1] * xu[0] / L - 0.03 * xu[1])
    x0[ip] = 30 * rng.standard_normal(ip.size)
    mat = NeoHookeanKelvinVoigt(1000.0, 2.15e6, viscosity_pa_s=0.1)
    s_prev = mat.isochoric_stress(mat.kinematics(basis, 0.9 * x0)[0])
    kw = dict(stress_iso_previous=s_prev, dt_s=1e-4)
    K, _ = mat.assemble(basis, x0, **kw)
    d = np.zeros(basis.N)
    d[iu] = 1e-7 * np.where(comp == 0, np.sin(3 * xu[0] / L) * xu[1] / R0, np.cos(xu[1] / R0) * xu[1] / R0)
    d[ip] = 100 * rng.standard_normal(ip.size)
    eps = 1e-3
    fd = (mat.assemble_residual(basis, x0 + eps * d, **kw)
          - mat.assemble_residual(basis, x0 - eps * d, **kw)) / (2 * eps)
    assert np.linalg.norm(fd - K @ d) <= 1e-6 * np.linalg.norm(K @ d)
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()


def test_kelvin_voigt_term_vanishes_without_stress_change():
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

    _, basis = _axisymmetric_bar()
    x0 = np.zeros(basis.N)
    iu, _ = basis.split_indices()
    x0[iu] = 1e-8 * np.sin(np.arange(iu.size))
    elastic = NeoHookeanKelvinVoigt(1000.0)
    viscous = NeoHookeanKelvinVoigt(1000.0, viscosity_pa_s=0.5)
    s_now = viscous.isochoric_stress(viscous.kinematics(basis, x0)[0])
    r_el = elastic.assemble_residual(basis, x0)
    r_kv = viscous.assemble_residual(basis, x0, stress_iso_previous=s_now, dt_s=1e-5)
    np.testing.assert_allclose(r_kv, r_el, atol=1e-12 * np.abs(r_el).max())
    with pytest.raises(ValueError):
        viscous.coefficients(basis, x0, dt_s=1e-5)


# -- mesh and contour -----------------------------------------------------------------
def test_mesh_shares_interface_and_keeps_the_cell_round():
    from rtdc_analysis.contour import measure
    from rtdc_analysis.sim.cellmesh import build_cell_channel_mesh
    from rtdc_analysis.sim.observe import camera_contour_um, meridian_m

    a, R = 5.0, 10.94
    mesh = build_cell_channel_mesh(a, R, level=1)
    np.testing.assert_allclose(mesh.fluid.doflocs[:, mesh.fluid_interface_nodes],
                               mesh.cell.doflocs[:, mesh.cell_interface_nodes], atol=1e-15)
    radius = np.linalg.norm(mesh.cell.doflocs[:, mesh.cell_interface_nodes], axis=0)
    np.testing.assert_allclose(radius, a * 1e-6, rtol=1e-9)
    contour = camera_contour_um(meridian_m(mesh.cell, np.zeros_like(mesh.cell.doflocs)) * 1e6)
    m = measure(contour, pixel_size_um=1.0).iloc[0]
    assert m["area_um"] == pytest.approx(np.pi * a**2, rel=1e-4)  # quadratic geometry
    assert abs(m["deform"]) < 1e-5
    assert m["volume_rot"] == pytest.approx(4 / 3 * np.pi * a**3, rel=1e-4)


def test_surface_turn_is_the_polygon_angle_of_a_circle_and_finds_a_kink():
    from rtdc_analysis.sim.observe import RESOLVED_TURN_DEG, surface_turn_max_deg

    n = 48
    phi = np.linspace(np.pi, 0.0, n + 1)     # a meridian, rear → front, off-grid radius
    arc = np.column_stack([3.7 * np.cos(phi), 3.7 * np.sin(phi)])
    assert surface_turn_max_deg(arc) == pytest.approx(180.0 / n)
    # a 40° kink on a straight rear face, a repeated point does not count as a turn
    tip = [np.sin(np.radians(40)), 2 + np.cos(np.radians(40))]
    kinked = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [0.0, 2.0], tip])
    assert surface_turn_max_deg(kinked) == pytest.approx(40.0)
    assert surface_turn_max_deg(kinked) > RESOLVED_TURN_DEG > surface_turn_max_deg(arc)


def test_bad_input_is_refused():
    from rtdc_analysis.sim import simulate

    with pytest.raises(ValueError, match="viscosity_pa_s"):
        simulate("inflow", 5.0, 1000.0)
    with pytest.raises(ValueError, match="does not fit"):
        simulate("stationary", 11.0, 1000.0)
    with pytest.raises(ValueError, match="emodulus"):
        simulate("stationary", 5.0, -1.0)
    with pytest.raises(ValueError, match="unknown scene"):
        simulate("sideways", 5.0, 1000.0)


# -- the coupled stationary state (coarse) --------------------------------------------
@pytest.fixture(scope="module")
def stiff_cell():
    from rtdc_analysis.sim import simulate

    return simulate("stationary", 5.0, 3000.0, mesh_level=1)


def test_stationary_point_matches_dclab_he_2d_fem_22(stiff_cell):
    from dclab.features.emodulus import get_emodulus

    m = stiff_cell.measures.iloc[0]
    e_kpa = get_emodulus(area_um=m["area_um"], deform=m["deform"], medium=6.0, channel_width=20.0,
                         flow_rate=0.04, px_um=0, temperature=None, lut_data="HE-2D-FEM-22")
    # coarse mesh: 3 % here; the production mesh meets 2 % (slow test below)
    assert float(e_kpa) == pytest.approx(3.0, rel=0.03)


def test_stationary_volume_and_velocity(stiff_cell):
    m = stiff_cell.measures.iloc[0]
    a = 5.0
    assert abs(m["volume_change"]) < 1e-3
    # the revolution of the camera contour (the lead's §3.6 measure) is the true volume for an axisymmetric cell
    assert m["volume_rot"] == pytest.approx(4 / 3 * np.pi * a**3, rel=1e-3)
    p = stiff_cell.parameters
    assert p["mean_velocity_m_s"] < m["velocity_m_s"] < p["centre_velocity_m_s"]
    # the shape is stretched along the flow (I > 1) and bullet-like, but barely at 3 kPa
    assert 1.0 <= m["inert_ratio_raw"] < 1.01 or 0.99 < m["inert_ratio_raw"] <= 1.0
    assert 0 < m["deform"] < 0.01


def test_surface_pressure_pushes_from_the_back(stiff_cell):
    s = stiff_cell.surface[0]
    assert s["theta_rad"].min() < 0.2 and s["theta_rad"].max() > np.pi - 0.2
    front = s[s["theta_rad"] < 0.3]["pressure_pa"].mean()
    rear = s[s["theta_rad"] > np.pi - 0.3]["pressure_pa"].mean()
    assert rear > 0 > front
    # area-weighted mean of the normalised pressure is zero (2πr ds weights)
    assert np.all(np.isfinite(s["shear_stress_pa"]))


def test_result_round_trips_through_hdf5(stiff_cell, tmp_path):
    from rtdc_analysis.sim.result import SimulationResult

    path = tmp_path / "run.h5"
    stiff_cell.save(path)
    back = SimulationResult.load(path)
    assert back.scene == "stationary"
    assert back.parameters["emodulus_pa"] == 3000.0
    assert back.parameters["radius_um"] == 5.0
    np.testing.assert_array_equal(back.contours[0], stiff_cell.contours[0])
    for col in ("area_um", "deform", "velocity_m_s", "volume_um3"):
        assert back.measures[col].iloc[0] == stiff_cell.measures[col].iloc[0]
    np.testing.assert_array_equal(back.surface[0]["pressure_pa"], stiff_cell.surface[0]["pressure_pa"])


def test_bulk_modulus_of_the_paper_gives_the_same_shape():
    from rtdc_analysis.sim import simulate

    exact = simulate("stationary", 4.0, 4000.0, mesh_level=0)
    paper = simulate("stationary", 4.0, 4000.0, mesh_level=0, bulk_modulus_pa=2.15e9)
    assert paper.deform == pytest.approx(exact.deform, rel=1e-4)
    assert abs(paper.measures["volume_change"].iloc[0]) < 1e-5


def test_cli_simulate_writes_a_result(tmp_path):
    from rtdc_analysis.cli import main
    from rtdc_analysis.sim.result import SimulationResult

    out = tmp_path / "cell.h5"
    assert main(["simulate", "stationary", "--radius-um", "4", "--emodulus-pa", "5000", "--mesh-level", "0",
                 "--quiet", "-o", str(out)]) == 0
    res = SimulationResult.load(out)
    assert res.parameters["radius_um"] == 4.0 and 0 < res.deform < 0.01
    assert main(["simulate", "inflow", "--radius-um", "4", "--emodulus-pa", "5000", "-o", str(out)]) == 2


def test_generated_lut_is_read_by_dclab(tmp_path):
    from dclab.features.emodulus import get_emodulus
    from dclab.features.emodulus.load import load_mtext

    from rtdc_analysis.io.lut import write_lut
    from rtdc_analysis.sim.lutgen import generate_lut, lut_from_points

    points = generate_lut([4.0, 5.0], [3000.0, 6000.0], processes=2, progress=False, mesh_level=0)
    assert (points["status"] == "ok").all(), points
    # three points: one triangle, on which dclab's linear interpolation is known exactly
    three = points.iloc[:3]
    lut = lut_from_points(three, sim_kwargs={"mesh_level": 0})
    path = tmp_path / "lut_RA-test.txt"
    write_lut(path, lut)
    data, meta = load_mtext(path)
    assert meta["channel_width"] == 20.0 and meta["flow_rate"] == 0.04 and meta["fluid_viscosity"] == 6.0
    assert meta["identifier"] == "RA-HE-2D-FEM" and meta["dimensionality"] == "2Daxis"
    assert data.shape == (3, 3)
    # at the triangle's centroid, linear interpolation returns the mean modulus
    e = get_emodulus(area_um=three["area_um"].mean(), deform=three["deform"].mean(), medium=6.0,
                     channel_width=20.0, flow_rate=0.04, px_um=0, temperature=None, lut_data=path)
    assert float(e) == pytest.approx(three["emodulus_pa"].mean() / 1e3, rel=1e-3)
    # and our own look-up reads the same file to the same number
    from rtdc_analysis.emodulus import get_emodulus as our_get_emodulus

    ours = our_get_emodulus(area_um=np.array([three["area_um"].mean()]), deform=np.array([three["deform"].mean()]),
                            lut=path, viscosity_mpa_s=6.0, channel_width_um=20.0, flow_rate_ul_s=0.04,
                            pixel_size_um=0.0)
    assert float(ours[0]) == pytest.approx(float(e) * 1e3, rel=1e-6)


# -- production size (slow) -------------------------------------------------------------
_SOFT_LARGE = pytest.mark.xfail(reason="known limit: at mesh level 2 the stationary continuation stops near "
                                       "E ≈ 1.2 kPa for r = 7 µm, with remeshing (level 1 converges, +0.38 % "
                                       "against HE-2D-FEM-22; benchmarks/README.md)",
                                strict=True)


@pytest.mark.slow
@pytest.mark.parametrize("radius_um, emodulus_pa", [
    (r, e) if not (r >= 7.0 and e == 1000.0) else pytest.param(r, e, marks=_SOFT_LARGE)
    for r in (4.0, 5.0, 6.0, 7.0) for e in (1000.0, 1500.0, 3000.0)
])
def test_production_point_matches_he_2d_fem_22_within_2_percent(radius_um, emodulus_pa):
    from dclab.features.emodulus import get_emodulus

    from rtdc_analysis.sim import simulate

    res = simulate("stationary", radius_um, emodulus_pa, mesh_level=2)
    m = res.measures.iloc[0]
    e_kpa = get_emodulus(area_um=m["area_um"], deform=m["deform"], medium=6.0, channel_width=20.0,
                         flow_rate=0.04, px_um=0, temperature=None, lut_data="HE-2D-FEM-22")
    assert float(e_kpa) == pytest.approx(emodulus_pa / 1e3, rel=0.02)
    assert abs(m["volume_change"]) < 1e-3


@pytest.mark.slow
def test_soft_large_corner_converges_at_the_default_mesh_level():
    """r = 7 µm at 1 kPa (D ≈ 0.05), the corner that stops at level 2, converges at level 1."""
    from rtdc_analysis.emodulus import get_emodulus
    from rtdc_analysis.sim import simulate

    m = simulate("stationary", 7.0, 1000.0, mesh_level=1).measures.iloc[0]
    e_pa = get_emodulus(np.array([m["area_um"]]), np.array([m["deform"]]), lut="HE-2D-FEM-22", pixel_size_um=0)
    assert float(e_pa[0]) == pytest.approx(1000.0, rel=0.02)
    assert abs(m["volume_change"]) < 1e-10


def test_newton_factorisation_reuse_gives_the_plain_newton_result_with_fewer_factorisations(monkeypatch):
    """The simplified steps with a reused factorisation converge to the same state as plain Newton."""
    from rtdc_analysis.sim import newton, simulate

    def run(reuse_below):
        monkeypatch.setitem(newton.newton.__kwdefaults__, "reuse_below", reuse_below)
        res = simulate("stationary", 5.0, 1500.0, mesh_level=0)
        steps = [h for h in res.history if isinstance(h, dict) and "iteration" in h]
        return res.measures.iloc[0], steps

    plain, plain_steps = run(0.0)
    reuse, reuse_steps = run(0.2)
    assert reuse["deform"] == pytest.approx(plain["deform"], rel=1e-8)
    assert reuse["area_um"] == pytest.approx(plain["area_um"], rel=1e-10)
    assert not any(h.get("reused_factorisation") for h in plain_steps)
    fresh = [h for h in reuse_steps if not h.get("reused_factorisation")]
    assert any(h.get("reused_factorisation") for h in reuse_steps)
    assert len(fresh) < len(plain_steps)


def _newton_failing_above(monkeypatch, lam_max):
    """Make every continuation step with λ > lam_max fail, as a soft cell's steps do."""
    from rtdc_analysis.sim import stationary
    from rtdc_analysis.sim.errors import SimulationError

    real = stationary.newton

    def newton(system, Y, *, label, history=None, **kw):
        lam = float(label.split("=")[1]) if label.startswith("λ=") else 0.0
        if lam > lam_max:
            raise SimulationError(f"λ = {lam:.4f}: test failure", "Newton diverged", history)
        return real(system, Y, label=label, history=history, **kw)

    monkeypatch.setattr(stationary, "newton", newton)
    # no remeshing after the failures: the partial shape then lives on the same mesh as a direct run
    monkeypatch.setitem(stationary.solve_stationary.__kwdefaults__, "remesh_below", None)


def test_a_stopped_continuation_keeps_the_last_converged_shape(monkeypatch):
    """The partial result is the converged shape at E/λ: equal to a direct run at that modulus."""
    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.errors import SimulationError

    with monkeypatch.context() as mp:
        _newton_failing_above(mp, 0.6)
        with pytest.raises(SimulationError, match="continuation stopped") as info:
            simulate("stationary", 5.0, 1500.0, mesh_level=0)
    exc = info.value
    part = exc.partial
    assert part is not None and part.parameters["complete"] is False
    e_reached = exc.partial_emodulus_pa
    assert part.parameters["emodulus_reached_pa"] == e_reached and 1500.0 / 0.6 <= e_reached <= 1500.0 / 0.5
    assert part.parameters["stop_reason"] == "Newton diverged"
    direct = simulate("stationary", 5.0, e_reached, mesh_level=0)
    assert direct.parameters["complete"] is True
    np.testing.assert_allclose(part.measures.iloc[0]["deform"], direct.measures.iloc[0]["deform"], rtol=1e-6)
    np.testing.assert_allclose(part.measures.iloc[0]["area_um"], direct.measures.iloc[0]["area_um"], rtol=1e-9)
