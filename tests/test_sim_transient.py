"""The transient passage (issue #7): time-stepping formulas, ROI meshes, field transfer, short coarse runs.

Every expected number is analytic (BDF2/extrapolation exactness, the funnel's
volume of revolution, Haberman & Sayre's sphere in a tube) or comes from an
independent solver run inside the test (the stationary scene's co-moving
solver for the stationary shape). Production runs (the whole
passage, convergence in Δt and h, the seed's figures) are benchmarks
(benchmarks/bench_transient.py).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from rtdc_analysis.sim.timestepping import (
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
    from rtdc_analysis.sim.coupled import CellSpace
    from rtdc_analysis.sim.passage_geometry import ordered_interface_nodes
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

    mesh = build_cell_channel_mesh(5.0, 10.939, level=0)
    verts, mids = ordered_interface_nodes(mesh.cell)
    cell = CellSpace(mesh.cell, NeoHookeanKelvinVoigt(1500.0, None, 0.1), interface_nodes=np.concatenate([verts, mids]))
    cell.n_vertices_if = verts.size
    return cell


def _fluid_mesh(cell, state):
    from rtdc_analysis.sim.funnel import PassageDomain, mesh_fluid_around_cell, mesh_sizes_um

    domain = PassageDomain()
    pos = cell.interface_positions(state)
    nv = cell.n_vertices_if
    V = pos[:, :nv].copy()
    V[1, [0, -1]] = 0.0
    fm = mesh_fluid_around_cell(domain, V, pos[:, nv:], sizes_um=mesh_sizes_um(0, 5.0, domain.channel_radius_um))
    return domain, fm


def test_roi_mesh_shares_the_cell_surface_and_has_the_funnel_volume(cell_level0):
    from skfem import Basis, ElementTriP1

    cell = cell_level0
    state = cell.translated(-40e-6)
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
        _fluid_mesh(cell, cell.translated(-199e-6))
    with pytest.raises(ValueError, match="crosses the channel wall"):
        big = cell.translated(100e-6)
        big[cell.node_dofs[1]] += 1.3 * cell.mesh.doflocs[1]
        _fluid_mesh(cell, big)


def test_field_transfer_is_exact_for_quadratic_velocity_and_linear_pressure(cell_level0):
    from rtdc_analysis.sim.coupled import FluidSpace
    from rtdc_analysis.sim.fluid import SEED_BUFFER, NavierStokesForms
    from rtdc_analysis.sim.passage_geometry import FieldTransfer

    cell = cell_level0
    state = cell.translated(50e-6)
    _, fm = _fluid_mesh(cell, state)
    space = FluidSpace(fm.mesh, NavierStokesForms(SEED_BUFFER, "axisymmetric", inertia=False), cell,
                       interface_nodes=fm.interface_nodes, frame="lab", inflow=lambda X: 0.0 * X)
    X = fm.mesh.doflocs
    z = np.zeros(space.N)
    ux = lambda x, r: 3e3 * x * x - 2e2 * x * r + 0.1  # noqa: E731
    ur = lambda x, r: -1e2 * r * r + 0.3 * x  # noqa: E731
    z[space.node_dofs[0]] = ux(X[0], X[1])
    z[space.node_dofs[1]] = ur(X[0], X[1])
    nv = fm.mesh.nvertices
    z[space.pressure_vertex_dofs] = 1e7 * X[0, :nv] - 3e6 * X[1, :nv]
    tr = FieldTransfer(space, fm.mesh.doflocs, z)
    rng = np.random.default_rng(3)
    # points in straight elements (away from the curved cell surface) of the channel
    pts = np.vstack([rng.uniform(70e-6, 250e-6, 500), rng.uniform(0.2e-6, 10e-6, 500)])
    u = tr.velocity(pts)
    assert np.allclose(u[0], ux(*pts), rtol=1e-9, atol=1e-12)
    assert np.allclose(u[1], ur(*pts), rtol=1e-9, atol=1e-12)
    assert np.allclose(tr.pressure(pts), 1e7 * pts[0] - 3e6 * pts[1], rtol=1e-9, atol=1e-9)


def test_field_transfer_works_on_a_folded_mesh():
    """A kinked cell surface can fold the old mesh's vertex triangles: the transfer (a Newton start) still
    locates every point, exactly where the triangles do not overlap."""
    from types import SimpleNamespace

    import skfem

    from rtdc_analysis.sim.passage_geometry import FieldTransfer

    mesh = skfem.MeshTri2.from_mesh(skfem.MeshTri.init_sqsymmetric().refined(1))
    X = mesh.doflocs.copy()
    nv = mesh.nvertices
    inner = np.flatnonzero((X[0, :nv] > 0.3) & (X[0, :nv] < 0.7) & (X[1, :nv] > 0.3) & (X[1, :nv] < 0.7))
    X[0, inner[0]] += 0.4          # across its neighbours: the triangles around it overlap
    velocity = np.vstack([X[0] ** 2 - X[1], 2 * X[0] * X[1]])   # P2-exact on every straight triangle
    fluid = SimpleNamespace(mesh=mesh, node_velocity=lambda z: velocity, vertex_pressure=lambda z: X[0, :nv])
    tr = FieldTransfer(fluid, X, None)
    pts = np.vstack([np.linspace(0.02, 0.98, 25), np.full(25, 0.05)])     # a row far from the fold
    u = tr.velocity(pts)
    assert np.allclose(u[0], pts[0] ** 2 - pts[1]) and np.allclose(u[1], 2 * pts[0] * pts[1])
    assert np.allclose(tr.pressure(pts), pts[0])
    near = X[:, inner[:1]] + 0.01
    assert np.all(np.isfinite(tr.velocity(near)))


@pytest.mark.parametrize("exact", [True, False])
def test_lab_frame_jacobian_matches_finite_differences(exact):
    """The passage step's Jacobian (fluid, cell and mesh displacement, with the shape derivative and the
    interface velocity a₀w of (3.14)) against central differences, block by block, at a state after a
    few steps of a coarse passage. ``exact``: the mesh displacement among the unknowns, every block exact;
    by default the mesh follows the cell and the Jacobian leaves out the interior mesh motion: its fluid
    block is exact, its cell columns are off by that part only (measured: the Newton contraction is the same)."""
    from rtdc_analysis.sim.coupled import StepData
    from rtdc_analysis.sim.inputs import scene_from_keywords
    from rtdc_analysis.sim.passage import Passage

    run = Passage(scene_from_keywords("inflow", 5.0, 1500.0, 0.125, mesh_level=0, x_end_um=-90.0, newton_tol=1e-6,
                                      exact_mesh_jacobian=exact))
    for _ in range(4):
        run.step()
    system = run.mesh.system
    s_n, s_p = run.states[-1], run.states[-2]
    dt = 5e-6
    a0, a1, a2 = bdf2_coefficients(dt, s_n.dt)
    system.step = StepData(a0=a0, history=a1 * s_n.solid + a2 * s_p.solid, ramp=1.0, kelvin_voigt={
        "stress_iso_previous": -(a1 * s_n.stress_iso + a2 * s_p.stress_iso) / a0, "dt_s": 1.0 / a0})
    y0, D0, _ = run._start_on(run.mesh, s_n.solid, 1.0)
    Y = system.join(y0, s_n.solid[run.cell.free], [], D0)
    R, A, _ = system.evaluate(Y)
    o = system.offsets
    groups = {"fluid": np.arange(o[0], o[1]), "cell": np.arange(o[1], o[2]), "mesh": np.arange(o[3], o[-1])}
    scale = np.zeros_like(Y)
    for b in system.blocks():
        scale[b] = max(np.abs(Y[b]).max(), 1e-7)
    rng = np.random.default_rng(0)
    groups = {k: v for k, v in groups.items() if v.size}
    for cname, col in groups.items():
        v = np.zeros_like(Y)
        v[col] = rng.standard_normal(col.size) * scale[col] * 1e-7
        fd = 0.5 * (system.evaluate(Y + v, jacobian=False)[0] - system.evaluate(Y - v, jacobian=False)[0])
        jv = A @ v
        for rname, row in groups.items():
            if np.linalg.norm(fd[row]) > 0:
                tol = 3e-3 if exact or cname == "fluid" else 0.5
                assert np.linalg.norm(fd[row] - jv[row]) <= tol * np.linalg.norm(fd[row]), (cname, rname)
    run.free()


# -------------------------------------------------------------------------------------
# short coarse runs
# -------------------------------------------------------------------------------------
def test_stiff_sphere_in_the_reservoir_moves_at_the_haberman_sayre_velocity():
    """A nearly rigid cell in Newtonian Poiseuille flow (the cylindrical inlet reservoir) translates
    force-free at U/U_max = (1 − ⅔λ² − 0.20217λ⁵)/(1 − 0.75857λ⁵) (reference.md); the cell velocity
    comes out of the monolithic force balance, with no co-moving frame."""
    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.funnel import PassageDomain

    mu = 6e-3
    res = simulate("inflow", 5.0, 1e5, 0.0, fluid_consistency_pa_sn=mu, fluid_index=1.0,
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
    """Independent frames: the co-moving stationary solution is a fixed point of the lab-frame
    BDF2 step (shape and velocity)."""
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
                "surface_shear_max_pa", "wall_gap_um", "surface_turn_max_deg"):
        assert col in m, col
    assert len(res.contours) == len(res.surface) == len(m)
    # a round 1.5 kPa cell on the level-0 mesh turns by a few degrees per outline point: resolved
    assert res.parameters["surface_resolved"] and res.parameters["surface_turn_max_deg"] < 5.0
    # the rotational volume of the camera contour (independent of the solid's J) matches the true volume
    assert np.allclose(m["volume_rot"], m["volume_um3"], rtol=2e-3)
    # the contour is in channel coordinates around the stored position (bullet: not symmetric in x)
    c = res.contours[-1]
    assert 0.5 * (c[:, 0].min() + c[:, 0].max()) == pytest.approx(m["x_um"].iloc[-1], abs=0.2 * 5.0)
    path = tmp_path / "outflow.h5"
    res.save(path)
    back = SimulationResult.load(path)
    assert back.complete and len(back.contours) == len(m) and back.parameters["surface_resolved"]
    assert np.allclose(back.measures["deform"], m["deform"])
    passage = Passage.from_simulation(back)
    assert passage.truth["tau_s"] == pytest.approx(0.1 / 1500.0)


def test_failures_stop_with_the_reason_and_keep_partial_results():
    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.errors import PassageError

    # the wall criterion (made strict here) is checked on every accepted and predicted state
    with pytest.raises(PassageError) as info:
        simulate("inflow", 5.0, 1500.0, 0.1, mesh_level=0, x_start_um=-30.0, x_end_um=10.0,
                 min_wall_gap_fraction=0.705)
    exc = info.value
    assert exc.reason == "cell touches wall"
    part = exc.partial
    assert not part.complete and part.parameters["failure_reason"] == "cell touches wall"
    assert len(part.measures) >= 1 and len(part.contours) == len(part.measures)
    # a Newton solve that cannot converge cuts the step until the minimum, then stops
    part = simulate("inflow", 5.0, 1500.0, 0.1, mesh_level=0, x_end_um=-95.0, newton_max_iter=1,
                    dt_min_s=0.3e-6, on_failure="return")
    assert not part.complete and part.parameters["failure_reason"] == "time step too small"
    assert "Newton diverged" in part.parameters["failure_message"]
    assert len(part.measures) == 1  # only the initial state
    assert any(h.get("reason") == "Newton diverged" for h in part.history)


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
    with pytest.raises(ValueError, match="unknown geometry"):
        simulate("outflow", 5.0, 1000.0, 0.1, geometry="3d")
    with pytest.raises(ValueError, match="developed inflow"):
        simulate("inflow", 5.0, 1000.0, 0.1, geometry="square3d", inflow_profile="chip")


def test_cli_simulates_a_short_inflow(tmp_path, capsys):
    from rtdc_analysis.cli import main
    from rtdc_analysis.sim.result import SimulationResult

    out = tmp_path / "inflow.h5"
    assert main(["simulate", "inflow", "--radius-um", "5", "--emodulus-pa", "1500", "--cell-viscosity-pa-s", "0.1",
                 "--mesh-level", "0", "--x-end-um", "-97", "-o", str(out)]) == 0
    res = SimulationResult.load(out)
    assert res.complete and res.scene == "inflow" and res.measures["x_um"].iloc[-1] >= -97.0
    assert "inflow: cell at x" in capsys.readouterr().err
    assert main(["simulate", "inflow", "--radius-um", "5", "--emodulus-pa", "1500", "-o", str(out)]) == 2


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


def test_the_mesh_following_the_cell_converges_to_the_exact_jacobians_solution():
    """Newton with the mesh displacement among the unknowns (exact Jacobian) and with the mesh
    following the cell (the default) solve the same residual: same D(x) to the Newton tolerance."""
    from rtdc_analysis.sim import simulate

    kw = dict(mesh_level=0, x_end_um=-93.0, newton_tol=1e-8)
    exact = simulate("inflow", 5.0, 1500.0, 0.125, exact_mesh_jacobian=True, **kw).measures
    follow = simulate("inflow", 5.0, 1500.0, 0.125, **kw).measures
    assert len(exact) == len(follow)
    np.testing.assert_allclose(follow["deform"], exact["deform"], rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(follow["x_um"], exact["x_um"], rtol=0, atol=1e-4)  # 0.1 nm
