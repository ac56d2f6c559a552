"""Our features and LUT loaded into dclab itself (plug-in feature, LUT registration)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from rtdc_analysis import contour, dclab_plugin, io
from rtdc_analysis.recording_emodulus import recording_emodulus

from conftest import real_file


@pytest.fixture(scope="module")
def dclab_with_plugin():
    import dclab
    from dclab.rtdc_dataset.feat_anc_plugin.plugin_feature import remove_plugin_feature

    features = dclab.load_plugin_feature(dclab_plugin.plugin_path())
    yield dclab
    for feature in features:
        remove_plugin_feature(feature)


@pytest.mark.parametrize("name", ["blood_rbc_leukocytes.rtdc", "dcnum_thresh_example.rtdc"])
def test_plugin_features_in_dclab(dclab_with_plugin, name):
    dclab = dclab_with_plugin
    path = real_file(name)
    with io.read_rtdc(path) as f:
        ours = contour.measure_masks(f["mask"][:] > 0, f.pixel_size_um, columns="all")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with dclab.new_dataset(path) as ds:
            for feature in dclab_plugin.FEATURES:
                assert feature in ds.features
                np.testing.assert_array_equal(ds[feature], ours[feature].to_numpy(float))
            # the plug-in's raw centroid is the same point dclab's own features describe:
            # the mask centroid, within a pixel of the convex-hull centroid pos_x
            ok = np.isfinite(ds["pos_x_raw"])
            assert np.all(np.abs(ds["pos_x_raw"][ok] - ds["pos_x"][ok]) < 1.0)
    assert np.isfinite(ours["deform_even"]).sum() >= 10


def test_our_lut_registered_in_dclab_gives_our_moduli():
    import dclab

    assert dclab_plugin.register_luts() == ["RA-HE-2D-FEM"]
    assert dclab_plugin.register_luts() == ["RA-HE-2D-FEM"]  # twice is fine
    path = real_file("wide_channel_issue_212.rtdc")
    with io.read_rtdc(path) as f:
        ours = recording_emodulus(f, lut="ours", viscosity_model="herold-2017")
    assert np.isfinite(ours.emodulus_pa).sum() >= 5
    from dclab.features.emodulus import get_emodulus

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with dclab.new_dataset(path) as ds:
            ref = 1e3 * get_emodulus(area_um=ds["area_um"], deform=ds["deform"],
                                     medium="CellCarrierB", channel_width=30.0,
                                     flow_rate=ds.config["setup"]["flow rate"],
                                     px_um=ds.config["imaging"]["pixel size"],
                                     temperature=ds["temp"], lut_data="RA-HE-2D-FEM",
                                     visc_model="herold-2017")
    np.testing.assert_allclose(ours.emodulus_pa, ref, rtol=1e-6)
    # dclab reads the table's metadata from our file
    from dclab.features.emodulus.load import load_lut

    _, meta = load_lut("RA-HE-2D-FEM")
    assert meta["identifier"] == "RA-HE-2D-FEM" and meta["channel_width"] == 20.0
