"""Chip geometry, meshes and chip flow (sim.geometry, sim.chip) on a small, coarse chip.

References: the polygon's own lengths and area (shoelace), mass conservation,
the developed duct flow of sim.flow (itself tested against the series and the
seed), the analytic power-law pipe, and the 3D model for the cheaper ones.
"""
from __future__ import annotations

import numpy as np
import pytest

skfem = pytest.importorskip("skfem")
pytest.importorskip("gmsh")

from rtdc_analysis.plots import plot_chip_flow  # noqa: E402
from rtdc_analysis.sim.chip import RoiBoundary, compare_models, solve_chip_flow  # noqa: E402
from rtdc_analysis.sim.flow import developed_flow, power_law_pipe_profile  # noqa: E402
from rtdc_analysis.sim.geometry import (  # noqa: E402
    ChipGeometry,
    chip_mesh_2d,
    chip_mesh_3d,
    funnel_mesh,
    funnel_radius_um,
)

SMALL = ChipGeometry(
    channel_length_um=80.0, taper_length_um=40.0, reservoir_width_um=100.0, reservoir_length_um=60.0,
    sample_inlet_width_um=20.0, sample_inlet_length_um=30.0, sheath_inlet_width_um=20.0,
    sheath_inlet_length_um=30.0, sheath_inlet_offset_um=20.0, outlet_reservoir_length_um=40.0,
    roi_x_um=(-30.0, 110.0),
)
UM = 1e-6


@pytest.fixture(scope="module")
def flows():
    return {
        "3d": solve_chip_flow(SMALL, "3d", channel_cells=2, far_factor=4),
        "depth-averaged": solve_chip_flow(SMALL, "depth-averaged", channel_cells=3, far_factor=4),
        "axisymmetric": solve_chip_flow(SMALL, "axisymmetric", channel_cells=4, far_factor=4),
    }


@pytest.fixture(scope="module")
def developed():
    return developed_flow()


# -- geometry ---------------------------------------------------------------------------------


def polygon_area(pts):
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_outline_and_widths():
    g = ChipGeometry()
    pts, labels = g.half_outline()
    assert len(pts) == len(labels)
    assert labels.count("sample_inlet") == labels.count("sheath_inlet") == labels.count("outlet") == 1
    assert g.width_at_um(150.0) == 20.0
    assert g.width_at_um(-g.taper_length_um) == pytest.approx(g.reservoir_width_um)
    assert g.width_at_um(-0.5 * g.taper_length_um) == pytest.approx(0.5 * (20.0 + g.reservoir_width_um))
    assert g.x_outlet_um > g.channel_length_um > 0 > g.x_reservoir_start_um > g.x_sample_inlet_um


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(channel_length_um=-1.0), "channel_length_um"),
        (dict(height_um=0.0), "height_um"),
        (dict(reservoir_width_um=10.0), "reservoir_width_um"),
        (dict(roi_x_um=(-500.0, 100.0)), "roi_x_um"),
        (dict(sheath_inlet_offset_um=200.0), "sheath inlet"),
    ],
)
def test_bad_geometry_is_named(changes, match):
    with pytest.raises(ValueError, match=match):
        ChipGeometry().scaled(**changes)


def test_meshes_cover_the_outline():
    pts, labels = SMALL.half_outline()
    lengths = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1) * UM
    m2 = chip_mesh_2d(SMALL, channel_cells=2, far_factor=4)
    for name in set(labels):
        facets = m2.boundaries[name]
        seg = np.linalg.norm(np.diff(m2.p[:, m2.facets[:, facets]], axis=1)[:, 0], axis=0).sum()
        assert seg == pytest.approx(sum(lk for lk, lab in zip(lengths, labels) if lab == name), rel=1e-9)
    area = polygon_area(pts) * UM**2
    assert skfem.Functional(lambda w: 1.0 + 0 * w.x[0]).assemble(
        skfem.Basis(m2, skfem.ElementTriP1())) == pytest.approx(area)
    m3 = chip_mesh_3d(SMALL, channel_cells=2, far_factor=4)
    assert set(m3.boundaries) == {"outlet", "sample_inlet", "sheath_inlet", "symmetry_y", "symmetry_z", "wall"}
    vol = skfem.Functional(lambda w: 1.0 + 0 * w.x[0]).assemble(skfem.Basis(m3, skfem.ElementTetP1()))
    assert vol == pytest.approx(area * 0.5 * SMALL.height_um * UM, rel=1e-9)
    fb = skfem.FacetBasis(m3, skfem.ElementTetP1(), facets=m3.boundaries["symmetry_z"])
    assert skfem.Functional(lambda w: 1.0 + 0 * w.x[0]).assemble(fb) == pytest.approx(area, rel=1e-9)


def test_funnel_uses_computed_equivalent_radius():
    from rtdc_analysis.sim.flow import equivalent_radius_um

    assert funnel_radius_um(SMALL, 40.0) == pytest.approx(equivalent_radius_um(20.0, 20.0), rel=1e-6)
    assert funnel_radius_um(SMALL, 40.0) == pytest.approx(10.94, abs=0.01)
    mesh = funnel_mesh(SMALL, channel_cells=3)
    assert {"inlet", "outlet", "wall", "axis"} <= set(mesh.boundaries)
    assert mesh.p[1].max() * 1e6 == pytest.approx(float(funnel_radius_um(SMALL, SMALL.x_reservoir_start_um)), rel=1e-6)


def test_mesh_finer_than_the_chip_depth_is_required():
    with pytest.raises(ValueError, match="thinner than the mesh size"):
        chip_mesh_2d(SMALL.scaled(height_um=1.0), channel_cells=1)


# -- flows -----------------------------------------------------------------------------------


@pytest.mark.parametrize("model", ["3d", "depth-averaged", "axisymmetric"])
def test_mass_is_conserved(flows, model):
    f = flows[model]
    assert f.inlet_flow_ul_s == pytest.approx(0.04)
    assert f.outlet_flow_ul_s == pytest.approx(0.04, rel=0.01)
    rb = f.roi_boundary(ny=41, nz=21)
    for plane in (0, 1):
        assert rb.flow_rate_m3_s(plane) == pytest.approx(0.04e-9, rel=0.015)


def test_3d_channel_flow_is_the_developed_duct_flow(flows, developed):
    f = flows["3d"]
    x = 0.5 * SMALL.channel_length_um
    assert f.centreline_velocity_m_s(x)[0] == pytest.approx(developed.u_max_m_s, rel=0.02)
    G = f.pressure_drop_pa(x - 10, x + 10) / 20e-6
    assert G == pytest.approx(developed.dp_dx_pa_m, rel=0.02)
    # the cross-section profile too (a coarse 3D mesh: 2 P2 elements per half-width)
    y = np.linspace(-9, 9, 7)
    pts = np.vstack([np.full_like(y, x), y, np.full_like(y, 3.0)]) * UM
    assert np.allclose(f.velocity_at_m(pts)[0], developed.velocity_at_um(y, 3.0), rtol=0,
                       atol=0.03 * developed.u_max_m_s)


def test_axisymmetric_channel_is_the_power_law_pipe(flows):
    f = flows["axisymmetric"]
    R = float(funnel_radius_um(SMALL, 40.0)) * UM
    _, _, u_max = power_law_pipe_profile(0.04e-9, R, 0.6039)
    assert f.centreline_velocity_m_s(40.0)[0] == pytest.approx(u_max, rel=0.01)


def test_symmetry_is_unfolded(flows):
    pts = np.array([[-20.0, -20.0, -20.0], [15.0, -15.0, 15.0], [4.0, 4.0, -4.0]]) * UM  # columns: points
    for name in ("3d", "depth-averaged", "axisymmetric"):
        f = flows[name]
        p = np.array([[-20.0], [15.0], [4.0]]) * UM
        base = f.velocity_at_m(p)[:, 0]
        v = f.velocity_at_m(pts)
        assert v[0] == pytest.approx(np.full(3, base[0]), rel=1e-9)
        # y mirrored: u_y flips; z mirrored: u_z flips
        assert v[1, 1] == pytest.approx(-base[1], rel=1e-9, abs=1e-15)
        assert v[2, 2] == pytest.approx(-base[2], rel=1e-9, abs=1e-15)
    with pytest.raises(ValueError, match="outside"):
        flows["3d"].velocity_at_m(np.array([[40.0], [15.0], [0.0]]) * UM)  # beyond the 10 µm half-width


def test_cheaper_models_against_3d(flows):
    cmp = compare_models(flows)
    ref = cmp["models"]["3d"]
    assert ref["err_axis"] == 0.0 and ref["err_dp_roi"] == 0.0
    da = cmp["models"]["depth-averaged"]
    # in the wide taper the depth-averaged model is close; in the channel it is not exact
    assert da["err_roi_y"] < 0.1
    assert abs(da["err_dp_roi"]) < 0.1
    for m in cmp["models"].values():
        assert np.all(np.isfinite(m["u_axis_m_s"]))
        assert m["cost"]["n_dofs"] > 0


def test_exports(flows, tmp_path):
    import meshio

    f = flows["3d"]
    for suffix in (".vtu", ".xdmf"):
        path = f.save(tmp_path / f"chip{suffix}")
        back = meshio.read(path)
        assert back.points.shape == (f.mesh.nvertices, 3)
        assert back.point_data["velocity_m_s"].shape == (f.mesh.nvertices, 3)
        assert np.nanmax(back.point_data["speed_m_s"]) > 0.15
    with pytest.raises(ValueError, match=".vtu or .xdmf"):
        f.save(tmp_path / "chip.csv")
    rb = f.roi_boundary(ny=11, nz=7)
    rb.save(tmp_path / "roi.npz")
    rb2 = RoiBoundary.load(tmp_path / "roi.npz")
    assert np.array_equal(rb.velocity_m_s, rb2.velocity_m_s) and rb2.x_um == rb.x_um
    interp = rb2.interpolator(0)
    sel = (rb.plane == 0)
    assert np.allclose(interp(rb.points_m[1, sel], rb.points_m[2, sel]), rb.velocity_m_s[:, sel])
    fig = plot_chip_flow(flows["depth-averaged"], tmp_path / "chip.png", grid=80)
    assert (tmp_path / "chip.png").stat().st_size > 10_000
    import matplotlib.pyplot as plt

    plt.close(fig)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(model="2d"), "model"),
        (dict(sample_flow_ul_s=-0.01), "sample_flow_ul_s"),
        (dict(sheath_flow_ul_s=0.0), "sheath_flow_ul_s"),
        (dict(flow_index=0.0), "flow_index"),
    ],
)
def test_bad_chip_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        solve_chip_flow(SMALL, **kwargs)


@pytest.mark.slow
def test_production_chip_3d_against_developed_flow(developed):
    """Seed chip (300 µm channel): the flow in the channel middle is the developed 0.184 m/s."""
    f = solve_chip_flow(ChipGeometry(), "3d", channel_cells=3, krylov=False)
    assert f.centreline_velocity_m_s(150.0)[0] == pytest.approx(developed.u_max_m_s, rel=0.01)
    assert f.outlet_flow_ul_s == pytest.approx(0.04, rel=0.005)


def test_cli_flow_chip_writes_the_files(tmp_path, capsys):
    from rtdc_analysis.cli import main

    prefix = tmp_path / "chip"
    args = ["flow", "chip", "--model", "axisymmetric", "--channel-length-um", "60", "--cells", "3", "-o", str(prefix)]
    assert main(args) == 0
    for name in ("chip.vtu", "chip.xdmf", "chip_roi.npz", "chip.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert "centre velocity" in capsys.readouterr().out
    assert main(args) == 2  # exists, no --overwrite
    assert "--overwrite" in capsys.readouterr().err
