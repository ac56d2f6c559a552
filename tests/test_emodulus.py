"""Young's modulus look-up against dclab (run on the same inputs) and a real file."""
from __future__ import annotations

import importlib.resources
import warnings

import numpy as np
import pytest

from rtdc_analysis import emodulus
from rtdc_analysis.io.lut import read_lut
from tests.conftest import real_file

dclab_em = pytest.importorskip("dclab.features.emodulus")

SHIPPED = ["LE-2D-FEM-19", "HE-2D-FEM-22", "HE-3D-FEM-22"]


def _events(n=4000, seed=0):
    """Random (area, deform) covering each table and beyond (outside points included)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(15, 650, n), rng.uniform(-0.002, 0.16, n)


def _dclab(area, deform, lut, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return dclab_em.get_emodulus(deform=deform, area_um=area, lut_data=lut, **kw) * 1e3


def _assert_same(ours, ref, rtol=1e-6):
    np.testing.assert_array_equal(np.isnan(ours), np.isnan(ref))
    ok = ~np.isnan(ref)
    assert ok.sum() > 100  # the comparison covers many points inside the table
    np.testing.assert_allclose(ours[ok], ref[ok], rtol=rtol, atol=0)


@pytest.mark.parametrize("lut", SHIPPED)
def test_unscaled_no_pixel_correction_equals_dclab(lut):
    area, deform = _events()
    eta = read_lut(lut).fluid_viscosity_mpa_s
    ref = _dclab(area, deform, lut, medium=eta, channel_width=20.0, flow_rate=0.04, px_um=0,
                 temperature=None, visc_model=None)
    with pytest.warns(emodulus.LUTRangeWarning):
        ours = emodulus.get_emodulus(area, deform, lut=lut)
    _assert_same(ours, ref)


CONDITIONS = [
    # width, flow, pixel size, medium, temperature, model
    (20.0, 0.04, 0.34, "CellCarrier", 23.0, "buyukurganci-2022"),
    (30.0, 0.16, 0.339, "CellCarrierB", 25.1, "herold-2017"),
    (40.0, 0.32, 0.2645, "0.83% MC-PBS", 30.0, "buyukurganci-2022"),
    (15.0, 0.02, 0.68, "water", 21.0, "buyukurganci-2022"),
    (30.0, 0.12, 0.34, "CellCarrier", "per-event", "herold-2017"),
]


@pytest.mark.parametrize("lut", SHIPPED)
@pytest.mark.parametrize("cond", CONDITIONS, ids=lambda c: f"W{c[0]:g}-{c[3]}-{c[5]}")
def test_scaled_with_pixel_correction_equals_dclab(lut, cond):
    width, flow, px, medium, temp, model = cond
    area, deform = _events(seed=int(width))
    if temp == "per-event":
        temp = np.random.default_rng(5).uniform(22.0, 26.0, area.size)
    ref = _dclab(area, deform, lut, medium=medium, channel_width=width, flow_rate=flow,
                 px_um=px, temperature=temp, visc_model=model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", emodulus.LUTRangeWarning)
        ours = emodulus.get_emodulus(area, deform, lut=lut, channel_width_um=width,
                                     flow_rate_ul_s=flow, medium=medium, temperature_c=temp,
                                     pixel_size_um=px, viscosity_model=model)
    _assert_same(ours, ref)


@pytest.mark.parametrize("lut", SHIPPED)
def test_given_viscosity_equals_dclab(lut):
    area, deform = _events(seed=11)
    ref = _dclab(area, deform, lut, medium=4.2, channel_width=25.0, flow_rate=0.08, px_um=0.34,
                 temperature=None, visc_model=None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", emodulus.LUTRangeWarning)
        ours = emodulus.get_emodulus(area, deform, lut=lut, channel_width_um=25.0,
                                     flow_rate_ul_s=0.08, viscosity_mpa_s=4.2,
                                     pixel_size_um=0.34)
    _assert_same(ours, ref)


def test_reproduces_stored_emodulus_of_real_file():
    import h5py
    import hdf5plugin  # noqa: F401  (Zstd filter)

    with h5py.File(real_file("wide_channel_issue_212.rtdc"), "r") as h5:
        ev = {k: h5["events"][k][:] for k in ("area_um", "deform", "temp", "emodulus")}
        attrs = dict(h5.attrs)
    ours = emodulus.get_emodulus(
        ev["area_um"], ev["deform"], lut="LE-2D-FEM-19",
        channel_width_um=attrs["setup:channel width"], flow_rate_ul_s=attrs["setup:flow rate"],
        medium=attrs["setup:medium"], temperature_c=ev["temp"],
        pixel_size_um=attrs["imaging:pixel size"], viscosity_model="herold-2017")
    # The file stores kPa. dclab evaluated the viscosity with the float32 'temp'
    # array in float32 arithmetic; we compute in float64, hence ~1e-7, not 0.
    np.testing.assert_allclose(ours / 1e3, ev["emodulus"], rtol=1e-6, atol=0)


def test_result_is_pa_not_kpa():
    lut = read_lut("HE-2D-FEM-22")
    # a table node is reproduced exactly (interpolation at a vertex)
    i = len(lut) // 2
    value = emodulus.get_emodulus(lut.area_um[i:i + 1], lut.deform[i:i + 1], lut=lut)
    assert value[0] == pytest.approx(lut.emodulus_kpa[i] * 1e3, rel=1e-9)


def test_isoelastic_points_of_the_he_2d_table():
    """(area, D) on the HE-2D-FEM-22 isolines at A = πr² (shared/notes/reference.md)."""
    radius = np.repeat([5.0, 7.0], 4)
    deform = [0.0198, 0.0083, 0.0047, 0.0020, 0.0498, 0.0212, 0.0120, 0.0051]
    expected_kpa = np.tile([1.0, 1.5, 2.0, 3.0], 2)
    e = emodulus.get_emodulus(np.pi * radius**2, deform, lut="HE-2D-FEM-22")
    # the isoline moduli are rounded ("E ≈ ..."), the deformations to 2-3 digits
    np.testing.assert_allclose(e, expected_kpa * 1e3, rtol=0.03)


def test_outside_points_are_nan_with_count_and_warning():
    area = np.array([100.0, 100.0, 5000.0, np.nan, 80.0])
    deform = np.array([0.02, 0.5, 0.02, 0.02, np.nan])
    with pytest.warns(emodulus.LUTRangeWarning, match=r"2 of 3 events"):
        e = emodulus.get_emodulus(area, deform)
    assert np.isfinite(e[0]) and np.isnan(e[1:]).all()
    np.testing.assert_array_equal(emodulus.outside_lut(area, deform),
                                  [False, True, True, False, False])


def test_extrapolation_only_when_asked_and_like_dclab():
    area20 = np.array([60.0, 300.0, 320.0])  # µm² in the table's 20 µm channel
    deform = np.array([0.02, 0.12, 0.14])
    with pytest.warns(emodulus.LUTRangeWarning):
        plain = emodulus.get_emodulus(area20, deform, lut="LE-2D-FEM-19", viscosity_mpa_s=15.0)
    assert np.isfinite(plain[0]) and np.isnan(plain[1:]).all()
    for visc, width in [(15.0, 20.0), (5.0, 30.0)]:
        area = area20 * (width / 20.0) ** 2  # the same points after scaling
        with pytest.warns(emodulus.ExtrapolationWarning):
            ours = emodulus.get_emodulus(area, deform, lut="LE-2D-FEM-19",
                                         channel_width_um=width, viscosity_mpa_s=visc,
                                         extrapolate=True)
        ref = _dclab(area, deform, "LE-2D-FEM-19", medium=visc, channel_width=width,
                     flow_rate=0.04, px_um=0, temperature=None, visc_model=None,
                     extrapolate=True)
        assert np.isfinite(ours).all()
        np.testing.assert_allclose(ours, ref, rtol=1e-9)


def test_inputs_are_checked():
    with pytest.raises(ValueError, match="needs the medium viscosity"):
        emodulus.get_emodulus([100.0], [0.02], channel_width_um=30.0)
    with pytest.raises(ValueError, match="either viscosity_mpa_s or medium"):
        emodulus.get_emodulus([100.0], [0.02], viscosity_mpa_s=6.0, medium="CellCarrier")
    with pytest.raises(ValueError, match="temperature"):
        emodulus.get_emodulus([100.0], [0.02], medium="CellCarrier")
    with pytest.raises(ValueError, match="same shape"):
        emodulus.get_emodulus([100.0, 90.0], [0.02])
    with pytest.raises(ValueError, match="per-event"):
        emodulus.get_emodulus([100.0, 90.0], [0.02, 0.03], medium="CellCarrier",
                              temperature_c=[23.0, 23.0, 23.0])


def test_pixelation_delta_equals_dclab():
    from dclab.features.emodulus.pxcorr import corr_deform_with_area_um

    area = np.linspace(1, 1500, 300)
    for px in (0.34, 0.2645, 0.68):
        np.testing.assert_allclose(emodulus.pixelation_delta_deform(area, px),
                                   corr_deform_with_area_um(area, px_um=px), rtol=1e-14)


def test_table_object_path_and_identifier_agree(tmp_path):
    from rtdc_analysis.io.lut import dclab_lut_path

    area, deform = _events(n=500, seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", emodulus.LUTRangeWarning)
        by_id = emodulus.get_emodulus(area, deform, lut="HE-3D-FEM-22")
        by_path = emodulus.get_emodulus(area, deform, lut=dclab_lut_path("HE-3D-FEM-22"))
        by_obj = emodulus.get_emodulus(area, deform, lut=read_lut("HE-3D-FEM-22"))
        by_tuple = emodulus.get_emodulus(area, deform, lut=dclab_em.load_lut("HE-3D-FEM-22"))
        again = emodulus.get_emodulus(area, deform, lut="HE-3D-FEM-22")
    for other in (by_path, by_obj, by_tuple, again):
        np.testing.assert_array_equal(other, by_id)


# --- the stiff-cell floor of a table (emodulus.deformation_floor) -----------

def _ellipse_table(n_vertices, floor=0.0):
    """A table of ellipses of equal area A = πab with strain ε = 0.3/E (E in kPa),
    measured as N-gons by contour.measure; ``floor`` is added to D."""
    from rtdc_analysis import contour
    radius = np.linspace(3.0, 6.5, 8)
    emod = np.linspace(2.0, 12.0, 11)
    rr, ee = (v.ravel() for v in np.meshgrid(radius, emod))
    eps = 0.3 / ee
    phi = 2 * np.pi * np.arange(n_vertices) / n_vertices
    shapes = [np.c_[r * (1 + e) * np.cos(phi), r / (1 + e) * np.sin(phi)]
              for r, e in zip(rr, eps)]
    m = contour.measure(shapes, 1.0, columns="seed")
    from rtdc_analysis.io.lut import LookupTable
    return LookupTable.from_arrays(m["area_um_raw"], m["deform_raw"] + floor, ee,
                                   identifier="test-ellipses", channel_width_um=20.0,
                                   flow_rate_ul_s=0.04, fluid_viscosity_mpa_s=6.0)


def test_deformation_floor_of_smooth_ellipses_is_zero_and_an_added_floor_is_recovered():
    fine = emodulus.deformation_floor(_ellipse_table(4096), min_emodulus_kpa=2.0)
    assert abs(fine.floor) < 5e-6  # the truncated 1/E^4 terms of the exact ellipse
    shifted = emodulus.deformation_floor(_ellipse_table(4096, floor=1.7e-4), min_emodulus_kpa=2.0)
    assert shifted.floor - fine.floor == pytest.approx(1.7e-4, rel=1e-9)


def test_deformation_floor_of_polygon_contours_is_the_polygon_deformation():
    """Contours of N vertices give every cell the N-gon's own D: the floor."""
    n = 96
    ngon = 1 - np.sqrt(np.pi * n * np.sin(2 * np.pi / n) / 2) / (n * np.sin(np.pi / n))
    fit = emodulus.deformation_floor(_ellipse_table(n), min_emodulus_kpa=2.0)
    assert fit.floor == pytest.approx(ngon, rel=0.02)
    assert 1.6e-4 < ngon < 1.9e-4  # HE-3D-FEM-22's floor is a ~100-gon's


def test_deformation_floor_of_shipped_and_our_tables():
    """HE-3D-FEM-22 assigns a rigid sphere D ≈ 1.7e-4; HE-2D-FEM-22 and ours do not."""
    he3d = emodulus.deformation_floor("HE-3D-FEM-22")
    assert 1.5e-4 < he3d.floor < 1.9e-4 and he3d.rms < 2e-5
    ours = importlib.resources.files("rtdc_analysis") / "data" / "lut_RA-HE-2D-FEM.txt"
    for lut in ("HE-2D-FEM-22", str(ours)):
        fit = emodulus.deformation_floor(lut)
        assert abs(fit.floor) < 2e-5, (lut, fit)
    # the floor does not depend on the fit window
    wide = emodulus.deformation_floor("HE-3D-FEM-22", min_emodulus_kpa=2.0, max_area_um=80.0)
    assert wide.floor == pytest.approx(he3d.floor, rel=0.05)


def test_deformation_floor_refuses_an_empty_window():
    with pytest.raises(ValueError, match="widen the window"):
        emodulus.deformation_floor("HE-3D-FEM-22", min_emodulus_kpa=100.0)


@pytest.mark.parametrize("radius_um, emodulus_pa", [(2.7, 2200.0), (3.3, 1300.0)])
def test_our_table_reaches_small_cells(radius_um, emodulus_pa):
    """A stationary simulation of a small cell off the table's grid (r = 2.5 µm is its smallest radius)
    is inside our table, and the table gives back its E (what the camera contours of 3 µm cells need)."""
    pytest.importorskip("skfem")
    from rtdc_analysis.sim import simulate

    res = simulate("stationary", radius_um, emodulus_pa, mesh_level=1)
    ours = str(importlib.resources.files("rtdc_analysis") / "data" / "lut_RA-HE-2D-FEM.txt")
    value = emodulus.get_emodulus(np.array([res.area_um]), np.array([res.deform]), lut=ours,
                                  channel_width_um=20.0, flow_rate_ul_s=0.04, viscosity_mpa_s=6.0)
    # the table is linear in (area, D) between nodes of a factor 1.25 in E: a few per cent
    assert value[0] == pytest.approx(emodulus_pa, rel=0.03)
    assert read_lut(ours).area_um.min() < np.pi * 2.5**2 * 1.01
