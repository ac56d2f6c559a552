"""The 3D passage (geometry="square3d"): the quarter chip mesh around a cell, and a few steps on a tiny mesh.

The full passages (level 0 and 1, the seed's figures) are benchmarks
(benchmarks/bench_passage3d.py) and ``slow`` tests.
"""
import numpy as np
import pytest

pytest.importorskip("skfem")
pytest.importorskip("gmsh")

#: a coarse cell (4 µm on Γ_c) and fluid: a 3D step in a few seconds
TINY_SIZES_UM = {"interface": 2.6, "cell": 4.0, "wall": 3.5, "far": 6.0}


def _volume_m3(mesh):
    from skfem import Basis, ElementTetP2, Functional

    return Functional(lambda w: 1.0 + 0.0 * w.x[0]).assemble(Basis(mesh, ElementTetP2(), intorder=4))


@pytest.fixture(scope="module")
def cell_mesh():
    from rtdc_analysis.sim.cellmesh3d import build_cell_duct_mesh

    return build_cell_duct_mesh(5.0, 20.0, level=0, sizes_um=TINY_SIZES_UM).cell


@pytest.mark.parametrize("x_cell_um", [-37.3, -3.1, 151.7])
def test_fluid_around_the_cell_fills_the_tapered_quarter_chip(cell_mesh, x_cell_um):
    """Fluid + cell = the quarter ROI, whose volume is ∫ W(x)/2 · H/2 dx (the taper is linear): a deformed
    cell (stretched along x, squeezed in y, off-grid position) in the taper, at the inlet corner and in the
    channel; the fluid shares every interface node and its flat faces stay on their planes."""
    from scipy.integrate import quad

    from rtdc_analysis.sim.duct_domain import DuctPassageDomain, mesh_duct_fluid_around_cell
    from rtdc_analysis.sim.geometry import ChipGeometry
    from rtdc_analysis.sim.meshtools import boundary_nodes, element_jacobians

    chip = ChipGeometry()
    domain = DuctPassageDomain(chip, -95.0, 230.0)
    X0 = cell_mesh.doflocs
    X = X0.copy()
    X[0] = 1.12 * X0[0] + x_cell_um * 1e-6
    X[1] = X0[1] / 1.12**0.5
    X[2] = X0[2] / 1.12**0.5
    c_if = boundary_nodes(cell_mesh, "interface")
    fluid, f_if = mesh_duct_fluid_around_cell(domain, cell_mesh, X, c_if, sizes_um=TINY_SIZES_UM, radius_um=5.0)
    np.testing.assert_allclose(fluid.doflocs[:, f_if], X[:, c_if], atol=1e-18)
    assert np.min(element_jacobians(fluid)) > 0
    for name, k in (("symmetry_y", 1), ("symmetry_z", 2)):
        # (the cell mesh's own symmetry-plane nodes sit within 1e-21 m of the plane)
        assert np.max(np.abs(fluid.doflocs[k, boundary_nodes(fluid, name)])) < 1e-15, name
    top = boundary_nodes(fluid, "wall")
    side = top[fluid.doflocs[2, top] < 10e-6 * (1 - 1e-9)]
    np.testing.assert_allclose(fluid.doflocs[1, side] * 1e6, domain.half_width_um(fluid.doflocs[0, side] * 1e6),
                               rtol=1e-9)
    from dataclasses import replace

    exact_um3 = quad(lambda x: float(domain.half_width_um(x)), -95.0, 230.0, points=[0.0])[0] * 10.0
    cell_um3 = _volume_m3(replace(cell_mesh, doflocs=X)) * 1e18
    assert (_volume_m3(fluid) * 1e18 + cell_um3) == pytest.approx(exact_um3, rel=1e-9)


def _tiny_scene(**numerics):
    from rtdc_analysis.sim.inputs import scene_from_keywords

    return scene_from_keywords("inflow", 5.0, 1500.0, 0.0, geometry="square3d", x_start_um=40.0, x_end_um=48.0,
                               mesh_level=0, sizes_um=TINY_SIZES_UM, **numerics)


@pytest.fixture(scope="module")
def tiny_passage():
    """An elastic cell released at rest in the channel: a few steps carry it into its stationary shape."""
    from rtdc_analysis.sim.passage import Passage

    run = Passage(_tiny_scene())
    for _ in range(7):
        if not run.step():
            break
    res = run.result()
    res.interface_um = run.cell.interface_positions(run.states[-1].solid) * 1e6
    run.free()
    return res


def test_3d_passage_conserves_volume_and_keeps_the_cell_on_the_axis(tiny_passage):
    m = tiny_passage.measures
    assert len(m) >= 7
    assert np.max(np.abs(m["volume_change"])) < 1e-8
    # the volume is the whole cell's (4 quarters): 4/3 π a³ at rest
    assert m["volume_um3"].iloc[0] == pytest.approx(4.0 / 3.0 * np.pi * 125.0, rel=2e-3)
    assert np.all(np.diff(m["x_um"]) > 0) and np.all(m["velocity_m_s"].iloc[1:] > 0)
    assert {"deform", "area_um", "inert_ratio_raw", "volume_um3", "surface_pressure_max_pa",
            "surface_shear_max_pa"} <= set(m.columns)


def test_3d_passage_shape_has_the_square_channel_symmetry(tiny_passage):
    """In the square channel the cell is squeezed alike across y and across z (y ↔ z is a symmetry of the
    channel, not of the quarter mesh: they agree to the tiny mesh's error, 15 % of a squeeze of ~1 nm
    after 7 µs), and the camera's silhouette (the projection along z) is as wide as the mid-plane outline."""
    X = tiny_passage.interface_um
    squeeze_y, squeeze_z = 5.0 - X[1].max(), 5.0 - X[2].max()
    assert squeeze_y > 2e-4 and squeeze_z > 2e-4
    assert squeeze_z == pytest.approx(squeeze_y, rel=0.3)
    assert tiny_passage.measures["deform"].iloc[-1] > 1e-4
    assert float(np.max(tiny_passage.contours[-1][:, 1])) == pytest.approx(X[1].max(), abs=2e-3)


def test_3d_passage_stop_returns_the_states_so_far():
    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.errors import PassageError

    scene = _tiny_scene(max_steps=2)
    with pytest.raises(PassageError) as info:
        simulate(scene)
    partial = info.value.partial
    assert info.value.reason == "too many steps"
    assert partial is not None and not partial.complete and len(partial.measures) == 3
    assert partial.parameters["failure_reason"] == "too many steps"
    assert np.max(np.abs(partial.measures["volume_change"])) < 1e-8


def test_interface_sampler_equals_scikit_fem_facet_basis_in_3d(cell_mesh):
    """The tabulated sampler of the surface stresses against scikit-fem's FacetBasis on a moved mesh."""
    from rtdc_analysis.sim.coupled import CellSpace, FluidSpace
    from rtdc_analysis.sim.duct_domain import DuctPassageDomain, mesh_duct_fluid_around_cell
    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid
    from rtdc_analysis.sim.meshtools import boundary_nodes, moved
    from rtdc_analysis.sim.observe import InterfaceSampler, interface_stresses, surface_stresses
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt

    c_if = boundary_nodes(cell_mesh, "interface")
    fluid_mesh, f_if = mesh_duct_fluid_around_cell(DuctPassageDomain(x_in_um=-40.0, x_out_um=60.0), cell_mesh,
                                                   cell_mesh.doflocs, c_if, sizes_um=TINY_SIZES_UM, radius_um=5.0)
    cell = CellSpace(cell_mesh, NeoHookeanKelvinVoigt(1500.0, 1e5, 0.0, "cartesian"), interface_nodes=c_if)
    forms = NavierStokesForms(PowerLawFluid(), "cartesian")
    fluid = FluidSpace(fluid_mesh, forms, cell, interface_nodes=f_if, frame="lab",
                       inflow=lambda X: np.vstack([np.ones(X.shape[1]) * 0.01, np.zeros((2, X.shape[1]))]))
    rng = np.random.default_rng(7)
    z = rng.standard_normal(fluid.N) * 0.01
    X = fluid_mesh.doflocs
    positions = X + 0.2e-6 * np.sin(X / 3e-6 + 0.4)  # a smooth, non-affine motion of the nodes
    ours = interface_stresses(InterfaceSampler(fluid), positions, z, 0.1e-6)
    ref = surface_stresses(fluid, moved(fluid_mesh, positions - X), z, 0.1e-6)
    assert len(ours) == len(ref)
    for col in ("x_um", "y_um", "z_um", "pressure_pa", "shear_stress_pa", "normal_stress_pa"):
        np.testing.assert_allclose(np.sort(ours[col]), np.sort(ref[col]), rtol=1e-9,
                                   atol=1e-9 * np.abs(ref[col]).max(), err_msg=col)


def test_nodal_transfer_is_exact_for_quadratic_fields():
    """The 3D field transfer (the Newton start on a fresh mesh) reproduces a quadratic velocity and a linear
    pressure exactly on a distorted straight-sided P2 mesh, and gives the nearest node's value outside."""
    from types import SimpleNamespace

    from skfem import MeshTet, MeshTet2

    from rtdc_analysis.sim.passage_geometry import NodalTransfer

    rng = np.random.default_rng(11)
    m1 = MeshTet.init_tensor(*(np.linspace(0.0, 1e-5, 6),) * 3)
    inner = np.all((m1.p > 1e-9) & (m1.p < 1e-5 - 1e-9), axis=0)
    p = m1.p.copy()
    p[:, inner] += rng.uniform(-0.6e-6, 0.6e-6, (3, int(inner.sum())))
    mesh = MeshTet2.from_mesh(MeshTet(p, m1.t))

    def u_exact(X):
        x, y, z = X * 1e5
        return np.vstack([1 + x * y - z**2, 2 * x**2 + y * z, 0.5 - x + 3 * y**2])

    def p_exact(X):
        return 10.0 + 3e5 * X[0] - 2e5 * X[1] + X[2] * 1e5

    X = mesh.doflocs
    fluid = SimpleNamespace(mesh=mesh, node_velocity=lambda z: u_exact(X),
                            vertex_pressure=lambda z: p_exact(X[:, :mesh.nvertices]))
    transfer = NodalTransfer(fluid, X, None)
    P = rng.uniform(0.0, 1e-5, (3, 500))
    np.testing.assert_allclose(transfer.velocity(P), u_exact(P), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(transfer.pressure(P), p_exact(P), rtol=1e-12)
    outside = np.array([[1.3e-5], [0.2e-5], [0.7e-5]])
    nearest = np.argmin(np.linalg.norm(X - outside, axis=0))
    np.testing.assert_allclose(transfer.velocity(outside)[:, 0], u_exact(X[:, [nearest]])[:, 0])


@pytest.mark.slow
def test_3d_inflow_passage_ends_in_the_3d_stationary_shape():
    """Level 0, r = 5 µm, E = 1.5 kPa, η = 0.125 Pa s from x = −80 µm (the seed's start) to 150 µm (~1 h
    CPU): the volume is conserved, the end state is the stationary 3D scene's shape, it is as wide across
    z as across y, and it is more deformed than the axisymmetric model's (seed Fig. 3.6b: the square
    channel squeezes a 5 µm cell more than the round pipe of equal pressure drop)."""
    from rtdc_analysis.sim import simulate

    res = simulate("inflow", 5.0, 1500.0, 0.125, geometry="square3d", mesh_level=0, x_start_um=-80.0,
                   x_end_um=150.0)
    m = res.measures
    assert res.complete
    assert np.max(np.abs(m["volume_change"])) < 1e-3
    stationary = simulate("stationary", 5.0, 1500.0, geometry="square3d", mesh_level=0)
    # at x = 150 µm the Kelvin–Voigt creep is not over (+0.3 % per 5 µm): its exponential end value
    from scipy.optimize import curve_fit

    tail = m[m["x_um"] > 60.0]
    t0 = tail["time_s"].iloc[0]
    (d_end, _, _), _ = curve_fit(lambda t, d, a, tau: d - a * np.exp(-(t - t0) / tau), tail["time_s"], tail["deform"],
                                 p0=[tail["deform"].iloc[-1], 0.002, 1e-4])
    assert d_end == pytest.approx(stationary.deform, rel=0.01)
    end = m.iloc[-1]
    # y ↔ z to the resolution of the level-0 surface nodes (measured at E = 1 and 3 kPa: 0.020, 0.003 µm)
    assert abs(end["extent_z_um"] - end["extent_y_um"]) < 0.03
    axi = simulate("stationary", 5.0, 1500.0, mesh_level=1)
    assert 1.02 < m["deform"].iloc[-1] / axi.deform < 1.15


@pytest.mark.slow
def test_3d_outflow_passage_relaxes_from_the_stationary_shape():
    from rtdc_analysis.sim import simulate

    res = simulate("outflow", 5.0, 1500.0, 0.125, geometry="square3d", mesh_level=0, x_start_um=250.0,
                   x_end_um=340.0)
    m = res.measures
    assert res.complete and res.parameters["outflow_start"] == "stationary scene"
    assert np.max(np.abs(m["volume_change"])) < 1e-3
    inside = m[m["x_um"] < 290.0]
    assert np.ptp(inside["deform"]) < 0.05 * inside["deform"].mean()  # stationary until the outlet
    # elongated across the flow in the widening outlet (seed §3.4.1; measured I = 0.80 at x = 340 µm, 0.99
    # in the channel), where the camera's rotational volume overestimates (seed Fig. 3.13: +26.6 % at
    # 1 kPa; measured +19 % at 1.5 kPa)
    assert np.all(inside["inert_ratio_raw"] > 0.97) and m["inert_ratio_raw"].iloc[-1] < 0.9
    assert np.max(m["volume_rot"]) / (4.0 / 3.0 * np.pi * 125.0) - 1.0 > 0.1
