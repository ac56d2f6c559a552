"""Property-based tests (hypothesis) across the library (issue 17).

* contour measures: invariance under translation, rotation, point order,
  start point and orientation; the scaling laws of area, perimeter and
  volume; circle, ellipse and rectangle polygons against their analytic
  values (exact polygon formulas), the tilt against dclab's;
* the Young's-modulus look-up: monotone in D at fixed area inside the table,
  NaN exactly outside its convex hull (checked with scipy's hull);
* Kelvin–Voigt fits: parameters recovered from noise-free curves across the
  identifiable range, by both fitters;
* ``.rtdc`` write → read: every feature, stack, contour and metadata item back
  unchanged.

Example counts are kept small for the default suite; the examples are
random but reproducible (hypothesis' database and ``derandomize`` in CI).
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rtdc_analysis import contour, emodulus, io, relax
from rtdc_analysis.io import rtdc as rtdc_io

FAST = settings(max_examples=25, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=12, deadline=None, derandomize=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
LUT = settings(FEW, max_examples=8)


# ----------------------------------------------------------------------------
# contour measures
# ----------------------------------------------------------------------------
@st.composite
def star_polygons(draw):
    """Simple (star-shaped), elongated float polygons: r(θ) = r0·(1 + Σ small modes)."""
    n = draw(st.integers(24, 160))
    r0 = draw(st.floats(2.0, 20.0))
    # an elongation (mode 2) always: tilt and principal axes are undefined for an
    # isotropic shape (a regular polygon), see contour._isotropic_tilt
    modes = [(2, draw(st.floats(0.02, 0.08)), draw(st.floats(0.0, 2 * math.pi)))]
    modes += draw(st.lists(st.tuples(st.integers(3, 5), st.floats(0.0, 0.05),
                                     st.floats(0.0, 2 * math.pi)), max_size=2))
    theta = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = r0 * (1 + sum(a * np.cos(k * theta + ph) for k, a, ph in modes))
    return np.column_stack([r * np.cos(theta), r * np.sin(theta)]) + 0.123  # never integers


ALL = "all"
EXACT = ["area_um_raw", "perimeter_um_raw", "deform_raw", "area_um", "deform", "area_ratio",
         "per_ratio", "inert_ratio_prnc", "eccentr_prnc"]  # rotation invariant polygon measures


def _measure(poly, px=1.0):
    return contour.measure([poly], px, columns=ALL).iloc[0]


def _rotate(poly, angle):
    c, s = math.cos(angle), math.sin(angle)
    return poly @ np.array([[c, s], [-s, c]])


@FAST
@given(star_polygons(), st.floats(-500, 500), st.floats(-500, 500))
def test_contour_measures_are_translation_invariant(poly, dx, dy):
    a, b = _measure(poly), _measure(poly + [dx, dy])
    for col in EXACT + ["inert_ratio_raw", "inert_ratio_cvx", "tilt", "volume", "volume_rot",
                        "size_x", "size_y", "deform_even", "deform_odd"]:
        assert b[col] == pytest.approx(a[col], rel=1e-8, abs=1e-10), col
    assert b["pos_x_raw"] - a["pos_x_raw"] == pytest.approx(dx, abs=1e-8)
    assert b["pos_y"] - a["pos_y"] == pytest.approx(dy, abs=1e-8)


@FAST
@given(star_polygons(), st.floats(0.0, 2 * math.pi))
def test_contour_measures_are_rotation_invariant(poly, angle):
    a, b = _measure(poly), _measure(_rotate(poly, angle))
    for col in EXACT:
        assert b[col] == pytest.approx(a[col], rel=1e-8, abs=1e-10), col


@FAST
@given(star_polygons(), st.integers(0, 200), st.booleans())
def test_contour_measures_ignore_start_point_and_orientation(poly, shift, reverse):
    other = np.roll(poly, shift % len(poly), axis=0)
    if reverse:
        other = other[::-1]
    a, b = _measure(poly), _measure(other)
    for col in EXACT + ["inert_ratio_raw", "tilt", "volume", "volume_rot", "size_x", "size_y"]:
        assert b[col] == pytest.approx(a[col], rel=1e-8, abs=1e-10), col
    for col in ("deform_even", "deform_odd"):  # resampled on a θ grid about the barycentre
        assert b[col] == pytest.approx(a[col], rel=1e-6, abs=1e-9), col


@FAST
@given(star_polygons(), st.floats(0.05, 20.0))
def test_contour_scaling_laws(poly, s):
    a, b, c = _measure(poly), _measure(poly * s), _measure(poly, px=s)
    for m in (b, c):
        for col, power in (("area_um_raw", 2), ("area_um", 2), ("perimeter_um_raw", 1),
                           ("volume", 3), ("volume_rot", 3), ("size_x", 1)):
            assert m[col] == pytest.approx(a[col] * s**power, rel=1e-8), col
        for col in ("deform", "deform_raw", "inert_ratio_raw", "deform_even", "deform_odd",
                    "tilt"):
            assert m[col] == pytest.approx(a[col], rel=1e-7, abs=1e-10), col


@FAST
@given(st.integers(16, 400), st.floats(0.5, 30.0), st.floats(0.1, 1.0), st.floats(0, 1))
def test_regular_polygons_and_ellipses_have_their_exact_values(n, a, ratio, phase):
    """Vertices at equal parameter steps on x = a cos t, y = b sin t: an affine regular n-gon."""
    b = a * ratio
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False) + phase * 2 * np.pi / n
    m = _measure(np.column_stack([a * np.cos(t), b * np.sin(t)]) + 0.5)
    area = n / 2 * a * b * math.sin(2 * math.pi / n)
    assert m["area_um_raw"] == pytest.approx(area, rel=1e-10)
    assert m["area_um"] == pytest.approx(area, rel=1e-10)  # convex: the hull is itself
    # a regular polygon's second moments are isotropic: the affine map gives a/b exactly
    assert m["inert_ratio_raw"] == pytest.approx(a / b, rel=1e-9)
    if ratio == 1.0:
        perimeter = 2 * n * a * math.sin(math.pi / n)
        assert m["perimeter_um_raw"] == pytest.approx(perimeter, rel=1e-10)
        assert m["deform"] == pytest.approx(1 - 2 * math.sqrt(math.pi * area) / perimeter,
                                            rel=1e-9, abs=1e-13)


@FAST
@given(st.floats(0.5, 40.0), st.floats(0.5, 40.0), st.floats(0.0, math.pi / 2 - 1e-3))
def test_rectangles_have_their_exact_values(w, h, angle):
    rect = np.array([[0, 0], [w, 0], [w, h], [0, h]], float) - [w / 2, h / 2]
    m = _measure(rect + 0.25)
    assert m["area_um_raw"] == pytest.approx(w * h, rel=1e-12)
    assert m["perimeter_um_raw"] == pytest.approx(2 * (w + h), rel=1e-12)
    assert m["inert_ratio_raw"] == pytest.approx(w / h, rel=1e-10)
    assert m["deform"] == pytest.approx(1 - math.sqrt(math.pi * w * h) / (w + h), abs=1e-12)
    assert (m["size_x"], m["size_y"]) == pytest.approx((w, h), rel=1e-12)
    # revolved about the horizontal axis through the barycentre: a cylinder
    assert m["volume_rot"] == pytest.approx(math.pi * (h / 2) ** 2 * w, rel=1e-9)
    assume(abs(w - h) > 1e-3 * (w + h))
    from dclab.features.inert_ratio import get_tilt

    turned = _rotate(rect, angle) + 0.25
    assert _measure(turned)["tilt"] == pytest.approx(get_tilt(turned), abs=1e-9)


# ----------------------------------------------------------------------------
# Young's-modulus look-up
# ----------------------------------------------------------------------------
def _tables():
    from rtdc_analysis.io.lut import available_luts, read_lut
    from rtdc_analysis.examples import example_path

    ours = example_path().parent / "lut_RA-HE-2D-FEM.txt"
    tables = [read_lut(ours)]
    if "HE-2D-FEM-22" in available_luts():
        tables.append(read_lut("HE-2D-FEM-22"))
    return tables


TABLES = _tables()


def _lookup(lut, area, deform):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", emodulus.LUTRangeWarning)
        return emodulus.get_emodulus(np.asarray(area, float), np.asarray(deform, float), lut=lut,
                                     channel_width_um=lut.channel_width_um,
                                     flow_rate_ul_s=lut.flow_rate_ul_s)


def _hull(lut):
    from scipy.spatial import ConvexHull

    pts = lut.data[:, :2] / lut.data[:, :2].max(axis=0)
    return ConvexHull(pts), lut.data[:, :2].max(axis=0)


#: how far the look-up may rise with D at fixed area (relative): the piecewise-linear
#: interpolant on the Delaunay triangulation (dclab's method, kept to agree with dclab)
#: of a table whose isoelastic lines are curved is not exactly monotone; a scan finds
#: rises up to 8e-5 in our table and 3e-3 in HE-2D-FEM-22 (7e-2 in LE-2D-FEM-19,
#: not tested here)
MONOTONE_RTOL = {"RA-HE-2D-FEM": 1e-3, "HE-2D-FEM-22": 5e-3}


@pytest.mark.parametrize("lut", TABLES, ids=lambda t: t.identifier)
@LUT
@given(data=st.data())
def test_lut_modulus_falls_with_deformation_at_fixed_area(lut, data):
    """Inside the table a more deformed cell of the same size is softer: E(D) falls."""
    hull, scale = _hull(lut)
    area = data.draw(st.floats(*np.quantile(lut.area_um, [0.02, 0.98])))
    d = np.linspace(lut.deform.min(), lut.deform.max(), 400)
    pts = np.column_stack([np.full_like(d, area), d]) / scale
    inside = np.all(hull.equations[:, :2] @ pts.T + hull.equations[:, 2:] < -1e-9, axis=0)
    assume(inside.sum() >= 3)
    d = d[inside]
    e = _lookup(lut, np.full(d.size, area), d)
    assert np.all(np.isfinite(e))
    rise = np.diff(e) / e[:-1]
    assert rise.max() <= MONOTONE_RTOL[lut.identifier], (area, d[1:][rise > 0])
    assert e[-1] < e[0]  # over the whole range it falls, by far more than any bump
    assert (e[0] - e[-1]) / e[0] > 20 * MONOTONE_RTOL[lut.identifier] or d[-1] - d[0] < 0.01


@pytest.mark.parametrize("lut", TABLES, ids=lambda t: t.identifier)
@FEW
@given(st.lists(st.tuples(st.floats(-0.2, 1.2), st.floats(-0.2, 1.2)), min_size=20,
                max_size=200))
def test_lut_is_nan_exactly_outside_its_hull(lut, unit_points):
    hull, scale = _hull(lut)
    lo, hi = lut.data[:, :2].min(axis=0), lut.data[:, :2].max(axis=0)
    pts = lo + np.asarray(unit_points) * (hi - lo)
    dist = (hull.equations[:, :2] @ (pts / scale).T + hull.equations[:, 2:]).max(axis=0)
    clear = np.abs(dist) > 1e-9  # not on the boundary itself (rounding decides there)
    e = _lookup(lut, pts[clear, 0], pts[clear, 1])
    np.testing.assert_array_equal(np.isnan(e), dist[clear] > 0)
    assert np.all(e[dist[clear] < 0] > 0)


# ----------------------------------------------------------------------------
# Kelvin–Voigt fits
# ----------------------------------------------------------------------------
@st.composite
def relaxation_curves(draw):
    n = draw(st.integers(15, 60))
    dt = draw(st.floats(5e-5, 5e-4))
    window = dt * (n - 1)
    # the identifiable range (module docstring): 2·Δt ≲ τ ≲ T/2, kept off its edges
    tau = draw(st.floats(3 * dt, 0.35 * window))
    eps1 = draw(st.floats(-0.5, 2.0))
    eps2 = draw(st.floats(0.01, 0.5)) * draw(st.sampled_from([-1, 1]))
    t0 = draw(st.floats(0.0, 2 * window))
    t = t0 + dt * np.arange(n)
    return t, relax.kelvin_voigt(t, eps1, eps2, tau), (eps1, eps2, tau)


@FEW
@given(relaxation_curves())
def test_kelvin_voigt_fits_recover_noise_free_parameters(curve):
    t, y, (eps1, eps2, tau) = curve
    fit = relax.fit_kelvin_voigt(t, y)
    assert fit.identified, fit.reason
    assert fit.tau_s == pytest.approx(tau, rel=1e-6)
    assert fit.eps1 == pytest.approx(eps1, rel=1e-6, abs=1e-8)
    assert fit.eps2 == pytest.approx(eps2, rel=1e-5)
    batch = relax.fit_kelvin_voigt_batch([t], [y]).iloc[0]
    assert batch["identified"], batch["reason"]
    assert batch["tau_s"] == pytest.approx(tau, rel=1e-5)
    assert batch["eps1"] == pytest.approx(eps1, rel=1e-5, abs=1e-7)


# ----------------------------------------------------------------------------
# .rtdc write → read
# ----------------------------------------------------------------------------
TEXT = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
               max_size=30)
META_VALUE = st.one_of(TEXT, st.integers(-2**53, 2**53),
                       st.floats(allow_nan=True, allow_infinity=True), st.booleans())
DCLAB_NAMES = sorted(rtdc_io.DCLAB_SCALAR_FEATURES - {"index", "frame"})


@st.composite
def recordings(draw):
    n = draw(st.integers(0, 12))
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    names = draw(st.lists(st.sampled_from(DCLAB_NAMES), max_size=5, unique=True))
    feats = {name: draw(st.lists(st.floats(allow_nan=True, width=64), min_size=n, max_size=n))
             for name in names}
    feats["frame"] = draw(st.lists(st.integers(0, 2**40), min_size=n, max_size=n))
    feats["my_counter"] = draw(st.lists(st.integers(-2**62, 2**62), min_size=n, max_size=n))
    feats["my_ratio"] = draw(st.lists(st.floats(width=32, allow_nan=False), min_size=n,
                                      max_size=n))
    extra = draw(st.dictionaries(st.from_regex(r"user:[a-z][a-z0-9 _.-]{0,20}", fullmatch=True),
                                 META_VALUE, max_size=6))
    images = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(images)
    contours = [rng.integers(0, 60000, size=(int(rng.integers(0, 9)), 2)) for _ in range(n)]
    return (pd.DataFrame(feats).astype({"my_ratio": np.float32}), extra,
            rng.integers(0, 256, (n, h, w), dtype=np.uint8), rng.random((n, h, w)) > 0.5,
            contours)


@FEW
@given(recordings())
def test_rtdc_write_read_round_trip(tmp_path_factory, rec):
    feats, extra, images, masks, contours = rec
    h, w = images.shape[1:]
    meta = io.make_meta(pixel_size_um=0.34, frame_rate_hz=2000.0, channel_width_um=20.0,
                        flow_rate_ul_s=0.04, medium="CellCarrier", roi_shape=(h, w),
                        extra=extra)
    path = tmp_path_factory.mktemp("rt") / "r.rtdc"
    io.write_rtdc(path, feats, meta, images=images, masks=masks, contours=contours,
                  logs={"notes": ["a line", "é ünïcode"]})
    with io.read_rtdc(path) as f:
        assert len(f) == len(feats)
        for col in feats.columns:
            np.testing.assert_array_equal(f[col], feats[col].to_numpy(), err_msg=col)
            # the format's dtypes: frame counter uint64, dclab features float64, ours as given
            want = (np.uint64 if col == "frame" else np.float64
                    if col in rtdc_io.DCLAB_SCALAR_FEATURES else feats[col].dtype)
            assert f[col].dtype == want, col
        np.testing.assert_array_equal(f["index"], np.arange(1, len(feats) + 1))
        np.testing.assert_array_equal(f["image"][:], images)
        np.testing.assert_array_equal(f["mask"][:] > 0, masks)
        for i, c in enumerate(contours):
            np.testing.assert_array_equal(f.contour(i), c)
        for key, value in meta.items():
            back = f.meta[key]
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(back), key
            else:
                assert back == value and type(back) is type(value), (key, value, back)
        assert f.meta["experiment:event count"] == len(feats)
        assert f.logs["notes"] == ["a line", "é ünïcode"]
