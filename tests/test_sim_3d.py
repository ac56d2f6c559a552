"""The square channel in 3D (quarter domain): mesh, shape derivative, camera projection, coupled solve.

Tiny meshes here (the whole file well under a minute of solver time); the
production-size comparison with HE-3D-FEM-22 is marked slow and lives in
benchmarks/bench_3d.py as well. Expected values are analytic (spheres,
ellipsoids, finite differences) or come from dclab's tables evaluated inside
the test.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("skfem")
pytest.importorskip("gmsh")


@pytest.fixture(scope="module")
def duct_mesh():
    from rtdc_analysis.sim.cellmesh3d import build_cell_duct_mesh

    return build_cell_duct_mesh(5.0, 20.0, level=0)


# -- mesh ---------------------------------------------------------------------------------
def test_quarter_mesh_shares_the_interface_and_keeps_the_cell_round(duct_mesh):
    from skfem import Basis, ElementTetP1

    m = duct_mesh
    a = 5e-6
    f, c = m.fluid.doflocs[:, m.fluid_interface_nodes], m.cell.doflocs[:, m.cell_interface_nodes]
    np.testing.assert_allclose(f, c, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c, axis=0), a, rtol=1e-9)  # every interface P2 node on the sphere
    for name in ("inlet", "outlet", "wall", "symmetry_y", "symmetry_z", "interface"):
        assert m.fluid.boundaries[name].size > 0, name
    # the quadratic quarter ball has the volume of a quarter ball (curved geometry, not facets)
    vol = float(np.sum(Basis(m.cell, ElementTetP1(), intorder=4).dx))
    assert vol == pytest.approx(np.pi * a**3 / 3.0, rel=2e-3)
    assert m.cell.doflocs[:, m.cell_centre_node] == pytest.approx(np.zeros(3), abs=1e-15)


def _fluid_volume_m3(mesh):
    from skfem import Basis, ElementTetP2, Functional

    return Functional(lambda w: 1.0 + 0.0 * w.x[0]).assemble(Basis(mesh, ElementTetP2(), intorder=4))


def test_refilled_fluid_keeps_the_moved_boundary_and_shares_the_deformed_interface(duct_mesh):
    """Remeshing in 3D: a prolate stretch of the cell (x-only, so every plane of the duct stays in
    place), then the fluid is meshed afresh around the deformed cell surface."""
    from dataclasses import replace

    from rtdc_analysis.sim.cellmesh3d import remesh_duct_fluid_around

    m = duct_mesh
    X = m.fluid.doflocs
    s = 6e-6
    disp = np.zeros_like(X)
    disp[0] = 0.3 * X[0] * np.exp(-np.sum(X**2, axis=0) / s**2)
    moved = replace(m.fluid, doflocs=X + disp)
    new = remesh_duct_fluid_around(m, moved)
    # the cell's deformed interface nodes are the new fluid's interface nodes, in the same order
    np.testing.assert_allclose(new.fluid.doflocs[:, new.fluid_interface_nodes],
                               moved.doflocs[:, m.fluid_interface_nodes], atol=1e-18)
    assert new.cell is m.cell and new.fluid_interface_nodes.size == m.fluid_interface_nodes.size
    # Γ_c keeps its triangles; the flat faces are triangulated afresh
    assert new.fluid.boundaries["interface"].size == m.fluid.boundaries["interface"].size
    assert all(new.fluid.boundaries[name].size > 0 for name in m.fluid.boundaries)
    for name, k in (("symmetry_y", 1), ("symmetry_z", 2)):
        nodes = np.unique(new.fluid.facets[:, new.fluid.boundaries[name]])
        assert np.all(new.fluid.doflocs[k, nodes] == 0.0), name
    # same boundary, same volume (isoparametric P2; the flat faces stay in their planes)
    assert _fluid_volume_m3(new.fluid) == pytest.approx(_fluid_volume_m3(moved), rel=1e-9)
    # the refill is well shaped: every tetrahedron positively oriented
    from rtdc_analysis.sim.meshtools import element_jacobians

    assert np.min(element_jacobians(new.fluid)) > 0


# -- the shape derivative of the fluid residual (the monolithic Newton's ALE coupling) -----------
@pytest.mark.parametrize("geometry", ["cartesian", "axisymmetric"])
def test_shape_derivative_matches_finite_differences(geometry):
    from dataclasses import replace

    from skfem import MeshTet, MeshTet2, MeshTri, MeshTri2

    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid, taylor_hood_basis

    rng = np.random.default_rng(3)
    if geometry == "cartesian":
        mesh = MeshTet2.from_mesh(MeshTet.init_tensor(*(np.linspace(0, 1e-5, 3),) * 3))
    else:
        mesh = MeshTri2.from_mesh(MeshTri.init_tensor(np.linspace(0, 1e-5, 4), np.linspace(1e-6, 1e-5, 4)))
    forms = NavierStokesForms(PowerLawFluid(), geometry, inertia=True)
    basis = taylor_hood_basis(mesh, intorder=4)
    x = rng.standard_normal(basis.N) * 0.05
    Jx = forms.assemble_shape_derivative(basis, x)
    d, n = mesh.doflocs.shape
    v = rng.standard_normal((d, n)) * 1e-9
    h = 1e-3

    def residual(shift):
        moved = replace(mesh, doflocs=mesh.doflocs + shift)
        return forms.assemble_residual(taylor_hood_basis(moved, intorder=4), x)

    fd = (residual(h * v) - residual(-h * v)) / (2 * h)
    np.testing.assert_allclose(Jx @ v.ravel(), fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())


# -- camera projection ----------------------------------------------------------------------
def test_silhouette_of_the_undeformed_cell_is_its_great_circle(duct_mesh):
    from rtdc_analysis.contour import measure
    from rtdc_analysis.sim.projection import silhouette_um

    c = silhouette_um(duct_mesh.cell, np.zeros_like(duct_mesh.cell.doflocs), centre_x_m=0.0)
    assert np.all(np.hypot(c[:, 0], c[:, 1]) <= 5.0 + 1e-9)
    r = measure(c, pixel_size_um=1.0).iloc[0]
    assert r["area_um"] == pytest.approx(np.pi * 25.0, rel=5e-4)
    assert r["deform"] < 5e-5


def test_silhouette_of_a_stretched_cell_is_the_analytic_ellipse(duct_mesh):
    from rtdc_analysis.contour import measure
    from rtdc_analysis.sim.projection import silhouette_um

    X = duct_mesh.cell.doflocs
    s = 1.2  # volume-preserving stretch along the flow
    disp = np.stack([(s - 1) * X[0], (s**-0.5 - 1) * X[1], (s**-0.5 - 1) * X[2]])
    c = silhouette_um(duct_mesh.cell, disp, centre_x_m=0.0)
    r = measure(c, pixel_size_um=1.0).iloc[0]
    a, b = 5.0 * s, 5.0 * s**-0.5
    assert r["area_um"] == pytest.approx(np.pi * a * b, rel=1e-3)
    assert r["inert_ratio_raw"] == pytest.approx(a / b, rel=1e-3)
    # Ramanujan's perimeter of the ellipse (error ~1e-10 at this aspect ratio)
    hh = ((a - b) / (a + b)) ** 2
    perimeter = np.pi * (a + b) * (1 + 3 * hh / (10 + np.sqrt(4 - 3 * hh)))
    assert r["deform"] == pytest.approx(1 - 2 * np.sqrt(np.pi * np.pi * a * b) / perimeter, abs=1e-4)


def test_silhouette_is_the_shadow_not_the_mid_plane(duct_mesh):
    """A rear dimple around the axis: the mid-plane section z = 0 is concave there, the
    shadow along z is not — its rear end is the rim of the dimple, the farthest point of
    the deformed surface, not the dimple's bottom."""
    from rtdc_analysis.sim.projection import interface_surface_points, silhouette_half_um

    X = duct_mesh.cell.doflocs * 1e6
    depth_um, width_um = 1.5, 2.0
    bump = depth_um * np.exp(-(X[1] ** 2 + X[2] ** 2) / width_um**2) * np.clip(-X[0] / 5.0, 0, None) ** 2
    disp = np.stack([bump, 0 * bump, 0 * bump]) * 1e-6
    half = silhouette_half_um(duct_mesh.cell, disp, centre_x_m=0.0)
    rear_x = half[:, 0].min()
    pts, _ = interface_surface_points(duct_mesh.cell, disp)
    assert rear_x == pytest.approx(pts[0].min() * 1e6, abs=2e-3)
    assert rear_x < -5.0 + depth_um - 0.3  # the dimple's bottom (−3.5 µm) is hidden behind its rim


# -- the coupled 3D solve on a very coarse quarter duct ------------------------------------------
@pytest.fixture(scope="module")
def coarse_3d_cell(pinned_run):
    # ~8k coupled unknowns: ~25 s on a quiet 2-core machine (the coarsest mesh that still resolves the gap):
    # simulate("stationary", 5.0, 1500.0, geometry="square3d", mesh_level=0, upstream_um=25.0,
    #          downstream_um=25.0, sizes_um={"interface": 2.6, "cell": 3.5, "wall": 3.5, "far": 7.0}),
    # run once per session and shared with its pin (tests/test_sim_pins.py, case stationary_square3d_coarse)
    res = pinned_run("stationary_square3d_coarse")
    assert res.parameters["mesh_level"] == 0 and res.parameters["geometry"] == "square3d"
    return res


def test_3d_stationary_cell_against_he_3d_fem_22(coarse_3d_cell):
    from dclab.features.emodulus import get_emodulus

    m = coarse_3d_cell.measures.iloc[0]
    p = coarse_3d_cell.parameters
    assert p["geometry"] == "square3d" and coarse_3d_cell.scene == "stationary"
    e_kpa = float(get_emodulus(area_um=m["area_um"], deform=m["deform"], medium=6.0, channel_width=20.0,
                               flow_rate=0.04, px_um=0, temperature=None, lut_data="HE-3D-FEM-22"))
    # coarse mesh: 5 % here (the production level-0 mesh: +1.5 %, benchmarks/README.md)
    assert e_kpa == pytest.approx(1.5, rel=0.05)
    # the mixed u–p cell keeps its volume exactly (∫(J − 1) = 0 is one of the P1 pressure equations)
    assert abs(m["volume_change"]) < 1e-10
    assert m["volume_um3"] == pytest.approx(4 / 3 * np.pi * 125, rel=2e-3)
    # faster than the mean flow, slower than the duct's centre line
    assert p["mean_velocity_m_s"] < m["velocity_m_s"] < p["centre_velocity_m_s"]
    # the camera contour is the closed, mirror-symmetric silhouette (y → −y)
    c = coarse_3d_cell.contours[0]
    assert np.allclose(np.sort(c[:, 1]), np.sort(-c[:, 1]), atol=1e-9)


def test_3d_surface_pressure_pushes_from_the_back(coarse_3d_cell):
    s = coarse_3d_cell.surface[0]
    front = s[s["theta_rad"] < 0.5]["pressure_pa"].mean()
    rear = s[s["theta_rad"] > np.pi - 0.5]["pressure_pa"].mean()
    assert rear > 0 > front


def test_3d_needs_a_fitting_cell_and_known_geometry():
    from rtdc_analysis.sim import simulate

    with pytest.raises(ValueError, match="does not fit"):
        simulate("stationary", 9.8, 1000.0, geometry="square3d")
    with pytest.raises(ValueError, match="unknown geometry"):
        simulate("stationary", 5.0, 1000.0, geometry="hexagonal")
    with pytest.raises(ValueError, match="memory_limit_gb"):
        simulate("stationary", 5.0, 1000.0, geometry="square3d", memory_limit_gb=-1)


def test_3d_solve_that_would_not_fit_in_memory_stops_with_a_clear_error():
    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.errors import SimulationError

    with pytest.raises(SimulationError, match="GiB") as info:
        simulate("stationary", 5.0, 1500.0, geometry="square3d", mesh_level=0, upstream_um=25.0,
                 downstream_um=25.0, sizes_um={"interface": 2.6, "cell": 3.5, "wall": 3.5, "far": 7.0},
                 memory_limit_gb=0.01)
    assert info.value.reason == "not enough memory"


# -- production mesh (level 0) against HE-3D-FEM-22: slow -----------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("radius_um, emodulus_pa", [(4.0, 3000.0), (5.0, 3000.0), (5.0, 1500.0), (7.0, 1500.0)])
def test_3d_production_point_against_he_3d_fem_22_without_its_floor(radius_um, emodulus_pa):
    """Our 3D shape read through HE-3D-FEM-22, less the table's stiff-cell floor, returns E within 3 %.

    The table gives a rigid sphere D ≈ 1.7e-4 (HE-2D-FEM-22 5e-6, a 96-gon 1.8e-4): fitted from the
    table itself by ``deformation_floor``, not from our runs. Without it the stiff points are 5–8 % off.
    """
    from rtdc_analysis.emodulus import deformation_floor, get_emodulus
    from rtdc_analysis.sim import simulate

    res = simulate("stationary", radius_um, emodulus_pa, geometry="square3d", mesh_level=0)
    m = res.measures.iloc[0]
    floor = deformation_floor("HE-3D-FEM-22").floor
    e_pa = float(get_emodulus(np.array([m["area_um"]]), np.array([m["deform"] + floor]), lut="HE-3D-FEM-22",
                              pixel_size_um=0)[0])
    assert e_pa == pytest.approx(emodulus_pa, rel=0.03)
    assert abs(m["volume_change"]) < 1e-10
