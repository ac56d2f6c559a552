"""Contour measures on the real recordings of ../shared/data.

Three independent references on the same masks: the features Shape-In/dcnum
stored in the files, dcnum's ``moments_based_features`` and dclab's feature
functions, both run inside the test.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from rtdc_analysis import contour as C
from rtdc_analysis.io import read_rtdc

from conftest import REAL_FILES, real_file

WITH_MASKS = [f for f in REAL_FILES]
# features stored by Shape-In/dcnum that our dclab-compatible set reproduces
STORED = ["area_um", "deform", "deform_raw", "area_msd", "area_cvx", "area_ratio",
          "inert_ratio_cvx", "inert_ratio_raw", "inert_ratio_prnc", "tilt", "pos_x", "pos_y",
          "size_x", "size_y", "per_um_raw", "per_ratio", "area_um_raw", "eccentr_prnc"]


def load(name):
    with read_rtdc(real_file(name)) as f:
        masks = f["mask"][:] > 0
        stored = {k: f[k] for k in f.features}
        px = f.pixel_size_um
        contours = [f.contour(i) for i in range(len(f))] if f.has_contours else None
    return masks, stored, px, contours


def debris(area_um):
    # the CytoShot/dcnum files contain debris events (data README)
    return area_um < 2.0


def orientation_defined(df):
    # tilt/eccentricity of a shape with equal principal moments is rounding noise
    return np.abs(df["inert_ratio_prnc"].to_numpy() - 1) > 1e-6


@pytest.mark.parametrize("name", WITH_MASKS)
def test_matches_stored_features(name):
    masks, stored, px, _ = load(name)
    df = C.measure_masks(masks, px)
    assert (df.error == "").all()
    keep = ~debris(df.area_um.to_numpy())
    checked = 0
    for feat in STORED:
        if feat not in stored:
            continue
        ref = np.asarray(stored[feat], dtype=np.float64)
        sel = keep & np.isfinite(ref)
        if feat in ("tilt", "eccentr_prnc"):
            sel &= orientation_defined(df)
        rtol = 1e-6
        if name == "cytoshot-test-data.rtdc" and feat == "inert_ratio_prnc":
            # written by dclab 0.50.4 (2023); today's dcnum run on the same masks
            # differs from the stored values by the same 1.7e-5 (see
            # test_matches_dcnum_on_same_masks, where we agree to 1e-9)
            rtol = 3e-5
        ours = df[feat].to_numpy()[sel]
        np.testing.assert_allclose(ours, ref[sel], rtol=rtol, atol=1e-12, err_msg=feat)
        checked += 1
    assert checked >= 5


@pytest.mark.parametrize("name", WITH_MASKS)
def test_matches_dcnum_on_same_masks(name):
    from dcnum.feat.feat_contour.moments import moments_based_features
    from dcnum.feat.feat_contour.volume import volume_from_contours

    masks, _, px, _ = load(name)
    df = C.measure_masks(masks, px)
    ref = moments_based_features(masks, px, ret_contour=True)
    sel = ref["valid"]
    for feat in ["area_um", "deform", "deform_raw", "area_msd", "area_ratio", "per_um_raw",
                 "per_ratio", "size_x", "size_y", "area_um_raw"]:
        np.testing.assert_array_equal(df[feat].to_numpy()[sel], ref[feat][sel], err_msg=feat)
    for feat in ["inert_ratio_cvx", "inert_ratio_raw", "inert_ratio_prnc", "pos_x", "pos_y"]:
        np.testing.assert_allclose(df[feat].to_numpy()[sel], ref[feat][sel], rtol=1e-9,
                                   err_msg=feat)
    od = sel & orientation_defined(df)
    for feat in ["tilt", "eccentr_prnc"]:
        np.testing.assert_allclose(df[feat].to_numpy()[od], ref[feat][od], rtol=1e-8,
                                   atol=1e-12, err_msg=feat)
    vol = volume_from_contours(ref["contour"], ref["pos_x"], ref["pos_y"], px)["volume"]
    np.testing.assert_allclose(df["volume"].to_numpy()[sel], vol[sel], rtol=1e-12)
    # the contours themselves are the same point sequences
    pts, offs = C.contours_from_masks(masks)
    for i in np.flatnonzero(sel):
        np.testing.assert_array_equal(pts[offs[i]:offs[i + 1]], ref["contour"][i])


@pytest.mark.parametrize("name", ["mask_contour_reference.rtdc", "wide_channel_issue_212.rtdc"])
def test_stored_contours_and_dclab(name):
    import dclab.features.contour as dcont
    import dclab.features.inert_ratio as dinert
    import dclab.features.volume as dvol

    masks, stored, px, contours = load(name)
    pts, offs = C.contours_from_masks(masks)
    for i, c in enumerate(contours):
        ours = pts[offs[i]:offs[i + 1]]
        # the same point set as the stored (Shape-In) contour and dclab's, up to a shift
        assert {tuple(p) for p in ours} == {tuple(p) for p in c}
        assert {tuple(p) for p in ours} == {tuple(p) for p in dcont.get_contour(masks[i])}
    # measures of the stored contours equal those of our mask contours
    a = C.measure(contours, px).drop(columns=["error"])
    b = C.measure((pts, offs), px).drop(columns=["error"])
    np.testing.assert_allclose(a.to_numpy(), b.to_numpy(), rtol=1e-9, atol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ir_raw = dinert.get_inert_ratio_raw(contours)
        ir_cvx = dinert.get_inert_ratio_cvx(contours)
        vol = dvol.get_volume(contours, stored["pos_x"], stored["pos_y"], px)
    np.testing.assert_allclose(a.inert_ratio_raw, ir_raw, rtol=1e-9)
    np.testing.assert_allclose(a.inert_ratio_cvx, ir_cvx, rtol=1e-9)
    # dclab's volume about the stored (float32) centroid agrees to float32 precision
    np.testing.assert_allclose(a.volume, vol, rtol=1e-5)


def test_dcnum_volume_stored():
    """dcnum stores a valid volume: ours from the masks reproduces it."""
    masks, stored, px, _ = load("dcnum_thresh_example.rtdc")
    df = C.measure_masks(masks, px)
    np.testing.assert_allclose(df.volume, stored["volume"], rtol=1e-12)


def test_seed_measures_on_real_contours_are_consistent():
    """Relations that must hold between seed and hull measures on real cells."""
    masks, _, px, _ = load("blood_rbc_leukocytes.rtdc")
    df = C.measure_masks(masks, px, columns="all")
    assert (df.error == "").all()
    # the hull encloses more area with a shorter boundary: D_hull ≤ D_raw
    assert (df.deform_raw >= df.deform - 1e-12).all()
    assert (df.area_um >= df.area_um_raw).all()
    assert (df.perimeter_um_raw >= df.per_um_raw * (1 - 1e-7)).all()
    assert df.deform_even.notna().all() and df.deform_odd.notna().all()
    assert (df.deform_even >= 0).all() and (df.deform_odd >= 0).all()
