"""Contour measures against analytic shapes, invariances and bad input."""
from __future__ import annotations


import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from rtdc_analysis import contour as C


def ellipse(a, b, n=4000, cx=0.0, cy=0.0, angle=0.0, start=0.0):
    t = start + np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, y = a * np.cos(t), b * np.sin(t)
    ca, sa = np.cos(angle), np.sin(angle)
    return np.column_stack([cx + ca * x - sa * y, cy + sa * x + ca * y])


def ramanujan_ii(a, b):
    h = ((a - b) / (a + b)) ** 2
    return np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))


def star(radii, angle_offset=0.0, cx=0.0, cy=0.0):
    phi = angle_offset + np.linspace(0, 2 * np.pi, len(radii), endpoint=False)
    return np.column_stack([cx + radii * np.cos(phi), cy + radii * np.sin(phi)])


# ---------------------------------------------------------------- analytic shapes
def test_circle():
    r = 5.0
    row = C.measure([ellipse(r, r, n=20000)]).iloc[0]
    assert row.error == ""
    assert row.area_um_raw == pytest.approx(np.pi * r**2, rel=1e-7)
    assert row.perimeter_um_raw == pytest.approx(2 * np.pi * r, rel=1e-7)
    assert abs(row.deform_raw) < 1e-7 and abs(row.deform) < 1e-7
    assert row.inert_ratio_raw == pytest.approx(1.0, abs=1e-9)
    assert abs(row.deform_even) < 1e-9 and abs(row.deform_odd) < 1e-9
    v = 4 / 3 * np.pi * r**3
    assert row.volume_rot == pytest.approx(v, rel=1e-6)
    assert row.volume == pytest.approx(v, rel=1e-6)
    assert row.pos_x_raw == pytest.approx(0, abs=1e-12)


@pytest.mark.parametrize("a,b", [(5.0, 3.0), (8.0, 2.0), (3.0, 6.0)])
def test_ellipse(a, b):
    row = C.measure([ellipse(a, b, n=20000, cx=12.0, cy=-7.0)]).iloc[0]
    assert row.area_um_raw == pytest.approx(np.pi * a * b, rel=1e-7)
    # exact perimeter 4·a·E(e) (scipy's complete elliptic integral), and
    # Ramanujan's second approximation within its own error (< 1e-6 here)
    from scipy.special import ellipe

    major, minor = max(a, b), min(a, b)
    exact = 4 * major * ellipe(1 - (minor / major) ** 2)
    assert row.perimeter_um_raw == pytest.approx(exact, rel=1e-7)
    assert row.perimeter_um_raw == pytest.approx(ramanujan_ii(a, b), rel=1e-6)
    assert row.inert_ratio_raw == pytest.approx(a / b, rel=1e-7)
    assert row.inert_ratio_prnc == pytest.approx(max(a, b) / min(a, b), rel=1e-7)
    assert row.pos_x_raw == pytest.approx(12.0) and row.pos_y_raw == pytest.approx(-7.0)
    # spheroid by revolution about the x axis (semi-axis a along x)
    v = 4 / 3 * np.pi * a * b**2
    assert row.volume_rot == pytest.approx(v, rel=1e-6)
    assert row.volume == pytest.approx(v, rel=1e-6)
    d = 1 - 2 * np.sqrt(np.pi * np.pi * a * b) / ramanujan_ii(a, b)
    assert row.deform_raw == pytest.approx(d, rel=1e-5)
    # a centrally symmetric shape has no odd modes: D_odd is a circle
    assert abs(row.deform_odd) < 1e-9
    # r(φ) of an ellipse has only even modes: with enough of them D_even → D
    many = C.measure([ellipse(a, b, n=20000)], n_modes=60, n_resample=1024).iloc[0]
    assert many.deform_even == pytest.approx(d, rel=1e-4)
    # the seed's ten modes truncate: the error grows with the aspect ratio
    assert abs(row.deform_even - d) > abs(many.deform_even - d)


def test_band_limited_shape_fourier_exact():
    """r(φ) = R + ε₂cos2φ + ε₃cos3φ: a_k recovered, D_even/D_odd exact."""
    R, e2, e3 = 5.0, 0.4, 0.25
    phi = np.linspace(-np.pi, np.pi, 40000, endpoint=False)
    # the barycentre of this shape is not at the origin: shift the angle origin
    r = R + e2 * np.cos(2 * phi) + e3 * np.cos(3 * phi)
    shape = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    fs = C.fourier(shape, n_modes=10, n_resample=512)
    # about the barycentre the coefficients differ slightly; check structure
    assert np.all(np.abs(fs.b) < 1e-9)  # symmetric about the x axis
    assert fs.a[0] / 2 == pytest.approx(R, rel=1e-2)
    assert fs.a[2] == pytest.approx(e2, rel=5e-2)
    assert fs.a[3] == pytest.approx(e3, rel=5e-2)
    # D_even of the measured contour = D of its even reconstruction polygon
    even = fs.even
    m = C.measure([even], n_modes=10, n_resample=512).iloc[0]
    assert m.deform_raw == pytest.approx(fs.deform_even, abs=2e-5)


def test_fourier_symmetric_b_vanish_and_rotation():
    shape = star(5 + 0.6 * np.cos(2 * np.linspace(0, 2 * np.pi, 300, endpoint=False))
                 + 0.3 * np.cos(3 * np.linspace(0, 2 * np.pi, 300, endpoint=False)))
    fs = C.fourier(shape)
    assert np.max(np.abs(fs.b)) < 1e-10
    rot = C.fourier(ellipse(1, 1, 3)[:0].reshape(0, 2) if False else shape @ np.array(
        [[np.cos(0.7), np.sin(0.7)], [-np.sin(0.7), np.cos(0.7)]]))
    # magnitudes of the modes are rotation invariant
    mag = np.hypot(fs.a, fs.b)
    mag_rot = np.hypot(rot.a, rot.b)
    np.testing.assert_allclose(mag_rot[:6], mag[:6], rtol=2e-3, atol=1e-5)


def test_translation_rotation_invariants():
    base = ellipse(6, 3.5, n=3000)
    moved = ellipse(6, 3.5, n=3000, cx=400.0, cy=-250.0, angle=0.9, start=1.3)
    df = C.measure([base, moved])
    for col in ["area_um_raw", "perimeter_um_raw", "deform_raw", "deform", "inert_ratio_prnc",
                "deform_even", "deform_odd", "area_um"]:
        assert df[col][1] == pytest.approx(df[col][0], rel=1e-6, abs=1e-9), col


def test_orientation_and_closure_do_not_matter():
    e = ellipse(7, 4, n=500, cx=3, cy=2)
    closed = np.vstack([e, e[:1]])
    df = C.measure([e, e[::-1], closed, np.roll(e, 123, axis=0)])
    num = df.drop(columns=["error", "n_points"])
    for i in (1, 2, 3):
        np.testing.assert_allclose(num.iloc[i].to_numpy(), num.iloc[0].to_numpy(), rtol=1e-9,
                                   atol=1e-9)
    assert (df.n_points == 500).all()


def test_pixel_size_scaling():
    e = ellipse(20, 12, n=800)
    a = C.measure([e], pixel_size_um=1.0).iloc[0]
    b = C.measure([e], pixel_size_um=0.34).iloc[0]
    assert b.area_um == pytest.approx(a.area_um * 0.34**2)
    assert b.volume == pytest.approx(a.volume * 0.34**3)
    assert b.deform == pytest.approx(a.deform)
    assert b.area_msd == pytest.approx(a.area_msd)  # px², unchanged


def test_packed_and_list_inputs_agree():
    shapes = [ellipse(5, 3, 100), ellipse(4, 4, 77, cx=3), ellipse(9, 2, 300)]
    pts = np.concatenate(shapes)
    offs = np.concatenate([[0], np.cumsum([len(s) for s in shapes])])
    a = C.measure(shapes)
    b = C.measure((pts, offs))
    c = C.measure(pts, offsets=offs)
    d = C.measure(C.pack(shapes))
    for other in (b, c, d):
        np.testing.assert_array_equal(a.drop(columns="error").to_numpy(),
                                      other.drop(columns="error").to_numpy())


def test_opencv_layout_accepted():
    e = np.round(ellipse(20, 10, 200, cx=50, cy=40)).astype(np.int32)[:, None, :]
    row = C.measure([e]).iloc[0]
    assert row.error == "" and row.area_msd > 0


# ---------------------------------------------------------------- bad input
def test_bad_contours_get_reasons():
    good = ellipse(5, 3, 50)
    bowtie = np.array([[0, 0], [2, 2], [2, 0], [0, 3]], float)
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    eight = np.column_stack([np.sin(t), np.sin(t) * np.cos(t)])  # lemniscate: turning 0
    # a loop inside: turning number ±1 and yet the edges cross
    loop = np.concatenate([star(np.full(60, 3.0)), star(np.full(30, 0.5), cx=3.0)[::-1]])
    nan = good.copy()
    nan[3, 0] = np.nan
    inf = good.copy()
    inf[7, 1] = np.inf
    collinear = np.array([[0, 0], [1, 1], [2, 2], [3, 3]], float)
    symmetric_bowtie = np.array([[0, 0], [2, 2], [2, 0], [0, 2]], float)
    df = C.measure([good, np.zeros((2, 2)), np.array([[1, 1]] * 5, float), nan, inf,
                    collinear, bowtie, eight, good, symmetric_bowtie, loop])
    assert df.error[0] == "" and df.error[8] == ""
    assert "fewer than 3" in df.error[1]
    assert "fewer than 3" in df.error[2]  # one distinct point
    assert "non-finite" in df.error[3] and "non-finite" in df.error[4]
    assert "zero area" in df.error[5]
    assert "self-intersecting" in df.error[6]
    assert "self-intersecting" in df.error[7]
    assert "self-intersecting" in df.error[9]
    assert df.error[10] == "self-intersecting polygon (edges cross)"
    bad = df.error != ""
    assert df.loc[bad, "area_um"].isna().all() and df.loc[bad, "deform_even"].isna().all()
    # a bad contour does not disturb its neighbours
    assert df.loc[0, "area_um"] == pytest.approx(df.loc[8, "area_um"])


def test_empty_batch_and_shape_errors():
    assert len(C.measure([])) == 0
    with pytest.raises(ValueError, match="expected an"):
        C.measure([np.zeros((5, 3))])
    with pytest.raises(ValueError, match="pixel_size_um"):
        C.measure([ellipse(1, 1, 10)], pixel_size_um=0)
    with pytest.raises(ValueError, match="offsets"):
        C.measure(np.zeros((10, 2)), offsets=np.array([0, 4, 3, 10]))
    with pytest.raises(ValueError, match="n_resample"):
        C.measure([ellipse(1, 1, 10)], n_modes=10, n_resample=8)


def test_wide_roi_no_int32_overflow():
    """dclab issues #212/#224: moments of int32 contours far from the origin."""
    e = np.round(ellipse(40, 15, 600)).astype(np.int32)
    far = e + np.array([2_000_000, 30_000], dtype=np.int32)
    df = C.measure([e, far])
    for col in ["area_msd", "inert_ratio_raw", "inert_ratio_cvx", "deform", "volume",
                "deform_even", "volume_rot", "tilt"]:
        assert df[col][1] == pytest.approx(df[col][0], rel=1e-9), col
    assert df.pos_x[1] - df.pos_x[0] == pytest.approx(2_000_000)


def test_pixel_contour_touching_itself_is_measured():
    # two blobs joined by a one-pixel-wide neck: the contour runs the neck twice
    import cv2

    m = np.zeros((30, 60), np.uint8)
    m[5:25, 5:25] = 1
    m[5:25, 35:55] = 1
    m[15, 25:35] = 1
    conts, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    row = C.measure([conts[0]]).iloc[0]
    assert row.error == ""
    assert row.area_msd == pytest.approx(cv2.contourArea(conts[0]))


# ---------------------------------------------------------------- properties
radii = st.lists(st.floats(0.5, 3.0), min_size=5, max_size=60)


@settings(max_examples=60, deadline=None)
@given(radii, st.floats(-50, 50), st.floats(-50, 50), st.integers(0, 59), st.booleans(),
       st.floats(0.1, 10))
def test_property_invariances(rs, dx, dy, shift, reverse, scale):
    shape = star(np.array(rs))
    moved = np.roll(shape, shift % len(shape), axis=0) + [dx, dy]
    if reverse:
        moved = moved[::-1]
    df = C.measure([shape, moved, shape * scale])
    a, b, s = df.iloc[0], df.iloc[1], df.iloc[2]
    assert a.error == b.error == s.error == ""
    for col in ["area_um_raw", "perimeter_um_raw", "deform_raw", "deform", "inert_ratio_raw",
                "inert_ratio_cvx", "deform_even", "deform_odd", "volume_rot", "volume",
                "area_um"]:
        assert b[col] == pytest.approx(a[col], rel=1e-7, abs=1e-9), col
    assert b.pos_x_raw == pytest.approx(a.pos_x_raw + dx, abs=1e-7)
    # isoperimetric inequality: D ≥ 0 for every closed curve
    assert a.deform_raw >= -1e-12 and a.deform >= -1e-12
    assert a.deform_even >= -1e-9 and a.deform_odd >= -1e-9
    # scaling laws
    assert s.area_um_raw == pytest.approx(a.area_um_raw * scale**2, rel=1e-9)
    assert s.volume == pytest.approx(a.volume * scale**3, rel=1e-9)
    assert s.deform == pytest.approx(a.deform, rel=1e-9, abs=1e-12)
    assert s.deform_even == pytest.approx(a.deform_even, rel=1e-7, abs=1e-10)
