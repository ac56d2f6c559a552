"""The transient passage (issue #7): time-stepping formulas, ROI meshes, field transfer, short coarse runs.

Every expected number is analytic (BDF2/extrapolation exactness, the funnel's
volume of revolution, Haberman & Sayre's sphere in a tube) or comes from an
independent solver run inside the test (the stationary scene's co-moving
IQN-ILS solver for the stationary shape). Production runs (the whole
passage, convergence in Δt and h, the seed's figures) are benchmarks
(benchmarks/bench_transient.py).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from rtdc_analysis.sim.transient import (
    bdf2_coefficients,
    bdf2_error_factor,
    extrapolation_weights,
    inflow_ramp,
)


# -------------------------------------------------------------------------------------
# time-stepping formulas
# -------------------------------------------------------------------------------------
@pytest.mark.parametrize("dt, dt_prev", [(1.0, 1.0), (0.3, 1.0), (2.0, 0.5), (1e-6, 3e-6)])
def test_bdf2_is_exact_for_quadratics(dt, dt_prev):
    a0, a1, a2 = bdf2_coefficients(dt, dt_prev)
    t1, t0, tm = 1.7, 1.7 - dt, 1.7 - dt - dt_prev
    for f, df in ((lambda t: 1.0 + 0 * t, lambda t: 0.0), (lambda t: 3 * t, lambda t: 3.0),
                  (lambda t: t * t - 2 * t, lambda t: 2 * t - 2)):
        approx = a0 * f(t1) + a1 * f(t0) + a2 * f(tm)
        assert approx == pytest.approx(df(t1), rel=1e-9, abs=1e-9 / dt)


def test_bdf2_coefficients_at_constant_step():
    assert np.allclose(bdf2_coefficients(0.5, 0.5), (3.0, -4.0, 1.0))
    with pytest.raises(ValueError):
        bdf2_coefficients(0.0, 1.0)


@pytest.mark.parametrize("steps", [(1.0, 1.0, 1.0), (0.5, 1.0, 2.0), (2.0, 0.7, 0.3)])
def test_extrapolation_is_exact_for_quadratics(steps):
    dt, dtp, dtpp = steps
    w = extrapolation_weights(dt, dtp, dtpp)
    f = lambda t: 2.0 - t + 0.5 * t * t  # noqa: E731
    tn = 3.0
    assert w @ [f(tn), f(tn - dtp), f(tn - dtp - dtpp)] == pytest.approx(f(tn + dt), rel=1e-12)


@pytest.mark.parametrize("steps", [(1.0, 1.0, 1.0), (0.5, 1.0, 1.0), (1.5, 0.8, 1.2)])
def test_error_factor_predicts_the_local_error_of_bdf2(steps):
    """For y' = 3t² (y = t³), one BDF2 step from exact history: the true local error equals the
    factor times |corrector − predictor| (the cubic term is the whole error)."""
    dt, dtp, dtpp = steps
    if steps == (1.0, 1.0, 1.0):
        assert bdf2_error_factor(1.0, 1.0, 1.0) == pytest.approx(2.0 / 11.0)
    tn = 2.0
    y = lambda t: t**3  # noqa: E731
    a0, a1, a2 = bdf2_coefficients(dt, dtp)
    t1 = tn + dt
    y_corr = (3 * t1**2 - a1 * y(tn) - a2 * y(tn - dtp)) / a0
    w = extrapolation_weights(dt, dtp, dtpp)
    y_pred = w @ [y(tn), y(tn - dtp), y(tn - dtp - dtpp)]
    true_error = abs(y_corr - y(t1))
    assert bdf2_error_factor(dt, dtp, dtpp) * abs(y_corr - y_pred) == pytest.approx(true_error, rel=1e-9)


def test_inflow_ramp_is_smooth_and_monotone():
    t = np.linspace(0, 1.2, 241)
    s = inflow_ramp(t, 1.0)
    assert s[0] == 0.0 and s[-1] == 1.0 and np.all(np.diff(s) >= 0)
    assert inflow_ramp(0.5, 1.0) == pytest.approx(0.5)
    # C¹: zero slope at both ends
    assert inflow_ramp(1e-3, 1.0) < 1e-5 and 1 - inflow_ramp(1 - 1e-3, 1.0) < 1e-5
    assert np.all(inflow_ramp(t, 0.0) == 1.0)


# -------------------------------------------------------------------------------------
# the ROI mesh around a cell
# -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cell_level0():
    from rtdc_analysis.sim.cellmesh import build_cell_channel_mesh
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt
    from rtdc_analysis.sim.transient import PassageCell

    mesh = build_cell_channel_mesh(5.0, 10.939, level=0)
    return PassageCell(mesh.cell, NeoHookeanKelvinVoigt(1500.0, None, 0.1))


def _fluid_mesh(cell, state):
    from rtdc_analysis.sim.funnel import PassageDomain, mesh_fluid_around_cell, mesh_sizes_um

    domain = PassageDomain()
    pos = cell.interface_positions(state)
    nv = cell.interface_vertices.size
    V = pos[:, :nv].copy()
    V[1, [0, -1]] = 0.0
    fm = mesh_fluid_around_cell(domain, V, pos[:, nv:], sizes_um=mesh_sizes_um(0, 5.0, domain.channel_radius_um))
    return domain, fm


def test_roi_mesh_shares_the_cell_surface_and_has_the_funnel_volume(cell_level0):
    from skfem import Basis, ElementTriP1

    cell = cell_level0
    state = cell.translation_state(-40e-6)
    # a deformed cell: stretch along x by 5 %, squeeze radially (volume-preserving to first order)
    X = cell.mesh.doflocs
    state[cell.node_dofs[0]] += 0.05 * X[0]
    state[cell.node_dofs[1]] -= 0.025 * X[1]
    domain, fm = _fluid_mesh(cell, state)
    mesh = fm.mesh
    assert set(mesh.boundaries) >= {"inlet", "outlet", "wall", "axis", "interface"}
    # every cell surface node is a fluid node at the same place
    assert np.allclose(mesh.doflocs[:, fm.interface_nodes], cell.interface_positions(state), atol=1e-15)
    # the fluid volume ∫2πr dA equals the funnel's volume of revolution minus the cell's volume
    b = Basis(mesh, ElementTriP1(), intorder=6)
    fluid_volume = float(np.sum(2 * np.pi * np.asarray(b.global_coordinates())[1] * b.dx))
    x = np.linspace(domain.x_in_um, domain.x_out_um, 200001)
    funnel = np.trapezoid(np.pi * domain.radius_um(x) ** 2, x) * 1e-18
    assert fluid_volume == pytest.approx(funnel - cell.volume_m3(state), rel=1e-6)
    # the wall follows the chip's funnel model
    wall = np.unique(mesh.facets[:, mesh.boundaries["wall"]])
    xw, rw = mesh.doflocs[:, wall] * 1e6
    assert np.allclose(rw, domain.radius_um(xw), rtol=1e-9)


def test_roi_mesh_refuses_a_cell_outside_the_roi(cell_level0):
    cell = cell_level0
    with pytest.raises(ValueError, match="not inside the ROI"):
        _fluid_mesh(cell, cell.translation_state(-199e-6))
    with pytest.raises(ValueError, match="crosses the channel wall"):
        big = cell.translation_state(100e-6)
        big[cell.node_dofs[1]] += 1.3 * cell.mesh.doflocs[1]
        _fluid_mesh(cell, big)


def test_field_transfer_is_exact_for_quadratic_velocity_and_linear_pressure(cell_level0):
    from rtdc_analysis.sim.transient import FieldTransfer, FluidSpace

    cell = cell_level0
    state = cell.translation_state(50e-6)
    _, fm = _fluid_mesh(cell, state)
    space = FluidSpace(fm, cell, lambda r: (0 * r, 0 * r))
    X = fm.mesh.doflocs
    z = np.zeros(space.N)
    ux = lambda x, r: 3e3 * x * x - 2e2 * x * r + 0.1  # noqa: E731
    ur = lambda x, r: -1e2 * r * r + 0.3 * x  # noqa: E731
    z[space.node_dofs[0]] = ux(X[0], X[1])
    z[space.node_dofs[1]] = ur(X[0], X[1])
    nv = fm.mesh.nvertices
    z[space.pressure_vertex_dofs] = 1e7 * X[0, :nv] - 3e6 * X[1, :nv]
    tr = FieldTransfer(space, fm.mesh, z)
    rng = np.random.default_rng(3)
    # points in straight elements (away from the curved cell surface) of the channel
    pts = np.vstack([rng.uniform(70e-6, 250e-6, 500), rng.uniform(0.2e-6, 10e-6, 500)])
    u = tr.velocity(pts)
    assert np.allclose(u[0], ux(*pts), rtol=1e-9, atol=1e-12)
    assert np.allclose(u[1], ur(*pts), rtol=1e-9, atol=1e-12)
    assert np.allclose(tr.pressure(pts), 1e7 * pts[0] - 3e6 * pts[1], rtol=1e-9, atol=1e-9)


def test_pressure_load_tangent_matches_finite_differences(cell_level0):
    """The Nanson linearisation of a pressure frozen on the moving surface, against central differences."""
    from skfem import ElementTriP1, FacetBasis, LinearForm

    from rtdc_analysis.sim.transient import _full_gradient

    cell = cell_level0
    rng = np.random.default_rng(0)
    x = cell.translation_state(1e-6)
    x[cell.iu] += rng.standard_normal(cell.iu.size) * 2e-8
    x[cell.fixed] = 0.0
    p_if = 1e4 + 300 * rng.standard_normal(cell.interface_vertices.size)
    K = cell.pressure_load_tangent(x, p_if)
    facets = cell.mesh.boundaries["interface"]
    fb = FacetBasis(cell.mesh, cell.basis.elem, facets=facets, intorder=4)
    fp = FacetBasis(cell.mesh, ElementTriP1(), facets=facets, intorder=4)
    nodal = np.zeros(fp.N)
    nodal[cell.interface_vertices] = p_if
    pq = np.asarray(fp.interpolate(nodal))

    def load(xs):
        w = fb.interpolate(xs)[0]
        X = np.asarray(fb.global_coordinates())
        F = _full_gradient(np.asarray(w), w.grad, X) + np.eye(3)[:, :, None, None]
        Fm = np.moveaxis(F, (0, 1), (-2, -1))
        Fit = np.swapaxes(np.moveaxis(np.linalg.inv(Fm), (-2, -1), (0, 1)), 0, 1)
        N = np.zeros((3,) + X.shape[1:])
        N[:2] = fb.normals
        t = -pq * np.linalg.det(Fm) * np.einsum("ij...,j...->i...", Fit, N)

        @LinearForm
        def L(v, q, wk):
            return (t[0] * np.asarray(v)[0] + t[1] * np.asarray(v)[1]) * 2 * np.pi * wk.x[1]

        return L.assemble(fb)

    d = np.zeros_like(x)
    d[cell.iu] = rng.standard_normal(cell.iu.size) * 1e-8
    d[cell.fixed] = 0.0
    eps = 1e-2
    fd = (load(x + eps * d) - load(x - eps * d)) / (2 * eps)
    assert np.abs(fd - K @ d).max() <= 1e-8 * np.abs(fd).max()


# -------------------------------------------------------------------------------------
# short coarse runs
# -------------------------------------------------------------------------------------
def test_stiff_sphere_in_the_reservoir_moves_at_the_haberman_sayre_velocity():
    """A nearly rigid cell in Newtonian Poiseuille flow (the cylindrical inlet reservoir) translates
    force-free at U/U_max = (1 − ⅔λ² − 0.20217λ⁵)/(1 − 0.75857λ⁵) (reference.md); the cell velocity
    comes out of the monolithic force balance, with no co-moving frame."""
    from rtdc_analysis.sim.funnel import PassageDomain
    from rtdc_analysis.sim.transient import simulate_passage

    mu = 6e-3
    res = simulate_passage("inflow", 5.0, 1e5, viscosity_pa_s=0.0, fluid_consistency_pa_sn=mu, fluid_index=1.0,
                           mesh_level=1, roi_um=(-270.0, 500.0), x_start_um=-200.0, x_end_um=-197.0)
    R = float(PassageDomain(x_in_um=-270.0).radius_um(-200.0)) * 1e-6
    u_max = 2 * 0.04e-9 / (math.pi * R**2)
    lam = 5e-6 / R
    hs = (1 - 2 / 3 * lam**2 - 0.20217 * lam**5) / (1 - 0.75857 * lam**5)
    m = res.measures
    assert res.complete
    assert m["velocity_m_s"].iloc[-1] / u_max == pytest.approx(hs, rel=2e-3)
    assert np.max(np.abs(m["volume_change"])) < 1e-9


@pytest.fixture(scope="module")
def stationary_then_outflow_start(pinned_run):
    """The outflow scene started in the middle of the channel: it must stay stationary."""
    # simulate("stationary", 5.0, 1500.0, mesh_level=0) and
    # simulate("outflow", 5.0, 1500.0, 0.1, mesh_level=0, x_start_um=120.0, x_end_um=135.0), shared with their pins
    stat = pinned_run("stationary_l0")
    res = pinned_run("outflow_channel_l0")
    assert res.parameters["x_start_um"] == 120.0 and res.parameters["viscosity_pa_s"] == 0.1
    return stat, res


def test_a_stationary_cell_stays_stationary_in_the_channel(stationary_then_outflow_start):
    """Independent solvers: the co-moving stationary IQN-ILS solution is a fixed point of the
    transient monolithic BDF2 step (shape and velocity)."""
    stat, res = stationary_then_outflow_start
    m = res.measures
    assert res.complete and res.scene == "outflow"
    assert m["x_um"].iloc[-1] >= 135.0 and np.all(np.diff(m["time_s"]) > 0)
    d_stat = stat.measures["deform"].iloc[0]
    assert np.allclose(m["deform"], d_stat, rtol=5e-3)
    assert np.allclose(m["velocity_m_s"].iloc[1:], stat.measures["velocity_m_s"].iloc[0], rtol=2e-3)
    assert np.max(np.abs(m["volume_change"])) < 1e-9


@pytest.mark.slow
def test_settling_in_the_channel_reaches_the_stationary_scene_shape(stationary_then_outflow_start):
    """The outflow's fallback start (an elastic cell released in the channel and carried by this
    transient solver) against the stationary scene's co-moving solver: same D and velocity."""
    from rtdc_analysis.sim import simulate

    stat, _ = stationary_then_outflow_start
    res = simulate("outflow", 5.0, 1500.0, 0.1, mesh_level=0, x_start_um=120.0, x_end_um=122.0,
                   outflow_start="settle")
    assert res.parameters["outflow_start"].startswith("settled")
    m0 = res.measures.iloc[0]
    assert m0["deform"] == pytest.approx(stat.measures["deform"].iloc[0], rel=3e-3)
    assert m0["velocity_m_s"] == pytest.approx(stat.measures["velocity_m_s"].iloc[0], rel=1e-3)


def test_transient_result_keeps_the_passage_contract(stationary_then_outflow_start, tmp_path):
    """What Passage.from_simulation and the sweep store need: per row time, position, velocity,
    true volume, contour measures incl. volume_rot, one camera contour and surface table per row."""
    from rtdc_analysis.closedloop import Passage
    from rtdc_analysis.sim.result import SimulationResult

    _, res = stationary_then_outflow_start
    m = res.measures
    for col in ("time_s", "x_um", "velocity_m_s", "volume_um3", "volume_change", "deform", "inert_ratio_raw",
                "deform_even", "deform_odd", "volume_rot", "area_um", "surface_pressure_max_pa",
                "surface_shear_max_pa", "wall_gap_um"):
        assert col in m, col
    assert len(res.contours) == len(res.surface) == len(m)
    # the rotational volume of the camera contour (independent of the solid's J) matches the true volume
    assert np.allclose(m["volume_rot"], m["volume_um3"], rtol=2e-3)
    # the contour is in channel coordinates around the stored position (bullet: not symmetric in x)
    c = res.contours[-1]
    assert 0.5 * (c[:, 0].min() + c[:, 0].max()) == pytest.approx(m["x_um"].iloc[-1], abs=0.2 * 5.0)
    path = tmp_path / "outflow.h5"
    res.save(path)
    back = SimulationResult.load(path)
    assert back.complete and len(back.contours) == len(m)
    assert np.allclose(back.measures["deform"], m["deform"])
    passage = Passage.from_simulation(back)
    assert passage.truth["tau_s"] == pytest.approx(0.1 / 1500.0)


def test_failures_stop_with_the_reason_and_keep_partial_results():
    from rtdc_analysis.sim.transient import PassageError, simulate_passage

    # the wall criterion (made strict here) is checked on every accepted and predicted state
    with pytest.raises(PassageError) as info:
        simulate_passage("inflow", 5.0, 1500.0, viscosity_pa_s=0.1, mesh_level=0, x_start_um=-30.0,
                         x_end_um=10.0, min_wall_gap_fraction=0.705)
    exc = info.value
    assert exc.reason == "cell touches wall"
    part = exc.partial
    assert not part.complete and part.parameters["failure_reason"] == "cell touches wall"
    assert len(part.measures) >= 1 and len(part.contours) == len(part.measures)
    # a Newton solve that cannot converge cuts the step until the minimum, then stops
    part = simulate_passage("inflow", 5.0, 1500.0, viscosity_pa_s=0.1, mesh_level=0, x_end_um=-95.0,
                            newton_max_iter=1, dt_min_s=0.3e-6, on_failure="return")
    assert not part.complete and part.parameters["failure_reason"] == "time step too small"
    assert "newton diverged" in part.parameters["failure_message"]
    assert len(part.measures) == 1  # only the initial state
    assert any(h.get("reason") == "newton diverged" for h in part.history)


def test_a_state_whose_surface_stresses_fail_stops_the_run_with_the_reason(monkeypatch):
    """skfem raises a bare Exception when it cannot invert a strongly curved surface element (seen for
    r = 9 µm, E = 600 Pa): the run must stop with a reason and the states before, never crash."""
    import rtdc_analysis.sim.scenes as scenes
    from rtdc_analysis.sim.transient import simulate_passage

    real = scenes.surface_stresses
    calls = {"n": 0}

    def failing_after_the_first(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 1:
            raise Exception("Newton iteration didn't converge up to TOL=1e-12")
        return real(*args, **kwargs)

    monkeypatch.setattr(scenes, "surface_stresses", failing_after_the_first)
    part = simulate_passage("inflow", 5.0, 1500.0, viscosity_pa_s=0.1, mesh_level=0, x_end_um=-95.0,
                            on_failure="return")
    assert not part.complete and part.parameters["failure_reason"] == "distorted surface element"
    assert "too distorted" in part.parameters["failure_message"]
    assert len(part.measures) == 1 and len(part.surface) == 1


def test_bad_input_is_refused():
    from rtdc_analysis.sim import simulate

    with pytest.raises(ValueError, match="viscosity"):
        simulate("inflow", 5.0, 1000.0)
    with pytest.raises(ValueError, match="does not fit"):
        simulate("inflow", 10.6, 1000.0, 0.1)
    with pytest.raises(ValueError, match="inside the ROI"):
        simulate("inflow", 5.0, 1000.0, 0.1, x_start_um=-199.0)
    with pytest.raises(ValueError, match="inflow_profile"):
        simulate("inflow", 5.0, 1000.0, 0.1, inflow_profile="uniform")
    with pytest.raises(NotImplementedError, match="axisymmetric"):
        simulate("outflow", 5.0, 1000.0, 0.1, geometry="3d")


def test_cli_simulates_a_short_inflow(tmp_path, capsys):
    from rtdc_analysis.cli import main
    from rtdc_analysis.sim.result import SimulationResult

    out = tmp_path / "inflow.h5"
    assert main(["simulate", "inflow", "--radius", "5", "--emodulus", "1500", "--viscosity", "0.1",
                 "--mesh-level", "0", "--x-end", "-97", "-o", str(out)]) == 0
    res = SimulationResult.load(out)
    assert res.complete and res.scene == "inflow" and res.measures["x_um"].iloc[-1] >= -97.0
    assert "inflow: cell at x" in capsys.readouterr().err
    assert main(["simulate", "inflow", "--radius", "5", "--emodulus", "1500", "-o", str(out)]) == 2


# -------------------------------------------------------------------------------------
# full passages (slow: minutes each)
# -------------------------------------------------------------------------------------
@pytest.mark.slow
def test_inflow_passage_ends_in_the_stationary_scene_shape_and_keeps_its_volume():
    """The whole inflow (x = −100 → 260 µm) on the coarse mesh against the stationary scene's
    co-moving solver (an independent solver) on the same mesh level: D within 1 % once the cell is
    stationary (τ = η_c/E = 83 µs ≪ the 1.5 ms in the channel); volume within 0.1 % (seed: 0.32 %);
    the deformation peaks at the inlet, well above the stationary value (seed Fig. 3.6)."""
    from rtdc_analysis.sim import simulate

    stat = simulate("stationary", 5.0, 1500.0, mesh_level=0)
    res = simulate("inflow", 5.0, 1500.0, 0.125, mesh_level=0, x_end_um=260.0)
    m = res.measures
    assert res.complete
    x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
    assert np.interp(250.0, x, d) == pytest.approx(stat.deform, rel=0.01)
    assert np.max(np.abs(m["volume_change"])) < 1e-3
    assert np.max(np.abs(m["volume_rot"] / m["volume_rot"].iloc[0] - 1.0)) < 1e-3
    k = int(np.argmax(d))
    assert -15.0 < x[k] < 15.0 and d[k] > 1.5 * stat.deform


@pytest.mark.slow
def test_outflow_shows_the_second_deformation_peak_behind_the_outlet():
    """Seed §3.4 / Fig. 3.7: leaving the channel, a low-viscosity cell is compressed by the slowing
    fluid and its deformation rises again above the stationary value before it relaxes."""
    from rtdc_analysis.sim import simulate

    res = simulate("outflow", 5.0, 1500.0, 0.1, mesh_level=0, x_end_um=340.0, time_tol=5e-4)
    m = res.measures
    assert res.complete
    x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
    behind = (x > 295.0) & (x < 340.0)
    assert d[behind].max() > 1.2 * d[0]
    assert np.max(np.abs(m["volume_change"])) < 1e-3
