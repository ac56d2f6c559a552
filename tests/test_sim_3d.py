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
