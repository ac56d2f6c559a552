"""Young's modulus of ordinary recordings (``rtdc-analysis emodulus``, ``recording_emodulus``).

The reference is dclab itself: its ``emodulus`` ancillary feature (the
``calculation`` config section set to the same LUT, medium, temperature and
viscosity model), or for a file that stores an ``emodulus`` (which dclab then
prefers) the function that feature calls, ``dclab.features.emodulus.get_emodulus``.

Tolerance: dclab evaluates the viscosity models in float32 when the ``temp``
feature is float32 (``temperature + 273.15`` keeps the dtype), we in float64;
that alone gives relative differences up to ~1e-6, hence rtol 3e-6.
"""
from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import io
from rtdc_analysis.cli import main
from rtdc_analysis.io.lut import BUNDLED_LUTS
from rtdc_analysis.recording_emodulus import recording_emodulus

from conftest import real_file

RTOL = 3e-6


@pytest.fixture(autouse=True)
def _one_blas_thread():
    """dclab rebuilds the LUT triangulation on every call; its thousands of tiny LAPACK
    solves take seconds each with idle OpenBLAS threads spinning on 2 shared cores."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
DCLAB_LUTS = ("LE-2D-FEM-19", "HE-2D-FEM-22", "HE-3D-FEM-22")
MODELS = ("buyukurganci-2022", "herold-2017")

#: file -> (medium override or None, temperature override or None, viscosity or None)
FILES = {
    "mask_contour_reference.rtdc": dict(temperature_c=23.0),
    "blood_rbc_leukocytes.rtdc": dict(temperature_c=23.0),
    "wide_channel_issue_212.rtdc": {},
    "dcnum_thresh_example.rtdc": {},
    # no event of this file lies inside any table (debris and very deformed cells):
    # only the NaN pattern and the flag are compared
    "cytoshot-test-data.rtdc": dict(temperature_c=24.0),
}
NONE_INSIDE = {"cytoshot-test-data.rtdc"}


def _dclab_feature(path, lut, model, kw):
    """dclab's emodulus [Pa] of every event, computed by dclab with these settings."""
    import dclab
    from dclab.features.emodulus import get_emodulus

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with dclab.new_dataset(path) as ds:
            if "emodulus" in ds.features_innate:
                temp = kw.get("temperature_c", ds["temp"] if "temp" in ds else None)
                return 1e3 * get_emodulus(
                    area_um=ds["area_um"], deform=ds["deform"], medium=ds.config["setup"]["medium"],
                    channel_width=ds.config["setup"]["channel width"],
                    flow_rate=ds.config["setup"]["flow rate"],
                    px_um=ds.config["imaging"]["pixel size"], temperature=temp,
                    lut_data=lut, visc_model=model)
            calc = {"emodulus lut": lut, "emodulus medium": ds.config["setup"]["medium"],
                    "emodulus viscosity model": model}
            if "temperature_c" in kw:
                calc["emodulus temperature"] = kw["temperature_c"]
            ds.config["calculation"].update(calc)
            return 1e3 * np.asarray(ds["emodulus"], dtype=float)


@pytest.mark.parametrize("name", sorted(FILES))
def test_equals_dclab_every_lut_and_model(name):
    path = real_file(name)
    kw = FILES[name]
    compared = 0
    with io.read_rtdc(path) as f:
        for lut in DCLAB_LUTS + (str(BUNDLED_LUTS["RA-HE-2D-FEM"]),):
            for model in MODELS:
                ours = recording_emodulus(f, lut=lut, viscosity_model=model, **kw)
                ref = _dclab_feature(path, lut, model, kw)
                assert ours.emodulus_pa.shape == ref.shape
                np.testing.assert_array_equal(np.isnan(ours.emodulus_pa), np.isnan(ref))
                np.testing.assert_allclose(ours.emodulus_pa, ref, rtol=RTOL)
                # the flag marks exactly the events dclab cannot look up
                finite_in = np.isfinite(ours.area_um) & np.isfinite(ours.deform)
                np.testing.assert_array_equal(ours.outside_lut, finite_in & np.isnan(ref))
                assert ours.settings["viscosity_model"] == model
                compared += int(np.isfinite(ref).sum())
    if name in NONE_INSIDE:
        assert compared == 0
    else:
        assert compared > 0, "no event inside any table: the comparison proved nothing"


def test_buffer_viscosity_given_equals_dclab_case_b():
    """A buffer without a model ('other'): the viscosity is given, as dclab's case B."""
    import dclab

    path = real_file("2020-10_image_bg.rtdc")
    with io.read_rtdc(path) as f:
        ours = recording_emodulus(f, lut="HE-2D-FEM-22", viscosity_mpa_s=5.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with dclab.new_dataset(path) as ds:
            ds.config["calculation"].update({"emodulus lut": "HE-2D-FEM-22",
                                             "emodulus medium": "other",
                                             "emodulus viscosity": 5.0})
            ref = 1e3 * np.asarray(ds["emodulus"])
    assert np.isfinite(ref).all()
    np.testing.assert_allclose(ours.emodulus_pa, ref, rtol=1e-12)
    assert ours.settings["viscosity_model"] is None
    assert (ours.viscosity_mpa_s == 5.0).all()


def test_stored_emodulus_reproduced_with_its_settings():
    """The file's own emodulus (written by dclab: LE-2D-FEM-19, herold-2017) is reproduced."""
    with io.read_rtdc(real_file("wide_channel_issue_212.rtdc")) as f:
        stored = f["emodulus"] * 1e3
        same = recording_emodulus(f, lut="LE-2D-FEM-19", viscosity_model="herold-2017")
        other = recording_emodulus(f, lut="LE-2D-FEM-19")
    np.testing.assert_allclose(same.emodulus_pa, stored, rtol=RTOL)
    assert same.settings["stored_emodulus_ratio"] == pytest.approx(1, abs=1e-5)
    # the default buyukurganci-2022 gives another buffer viscosity, hence other moduli,
    # and the summary says so
    assert abs(other.settings["stored_emodulus_ratio"] - 1) > 0.05
    assert "other settings" in other.summary()


def test_overrides_change_the_look_up_as_dclab_does():
    from dclab.features.emodulus import get_emodulus

    path = real_file("wide_channel_issue_212.rtdc")
    with io.read_rtdc(path) as f:
        ours = recording_emodulus(f, lut="HE-2D-FEM-22", channel_width_um=32.0,
                                  flow_rate_ul_s=0.12, temperature_c=25.0, pixel_size_um=0,
                                  medium="0.83% MC-PBS")
        area, deform = f["area_um"], f["deform"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = 1e3 * get_emodulus(area_um=area, deform=deform, medium="0.83% MC-PBS",
                                 channel_width=32.0, flow_rate=0.12, px_um=0, temperature=25.0,
                                 lut_data="HE-2D-FEM-22", visc_model="buyukurganci-2022")
    assert np.isfinite(ref).sum() >= 3
    np.testing.assert_allclose(ours.emodulus_pa, ref, rtol=1e-10)
    src = ours.settings["sources"]
    assert src["channel_width_um"] == src["flow_rate_ul_s"] == src["medium"] == "given"
    assert src["temperature_c"] == "given"


def test_cli_rtdc_copy_read_by_dclab(tmp_path, capsys):
    import dclab
    from dclab.rtdc_dataset.check import check_dataset

    src = real_file("wide_channel_issue_212.rtdc")
    out = tmp_path / "e.rtdc"
    assert main(["emodulus", str(src), "-o", str(out), "--lut", "HE-2D-FEM-22",
                 "--viscosity-model", "herold-2017"]) == 0
    printed = capsys.readouterr().out
    assert "HE-2D-FEM-22" in printed and "herold-2017" in printed
    assert "1 outside the LUT" in printed
    ref = _dclab_feature(src, "HE-2D-FEM-22", "herold-2017", {})
    violations = check_dataset(out)[0]
    assert violations == []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with dclab.new_dataset(out) as ds, dclab.new_dataset(src) as orig:
            np.testing.assert_allclose(1e3 * ds["emodulus"], ref, rtol=RTOL)
            assert ds.config["user"]["emodulus lut"] == "HE-2D-FEM-22"
            assert ds.config["user"]["emodulus viscosity model"] == "herold-2017"
            # the copy keeps the input's data
            np.testing.assert_array_equal(ds["image"][3], orig["image"][3])
            np.testing.assert_array_equal(ds["fl1_max"], orig["fl1_max"])
    with io.read_rtdc(out) as f:
        np.testing.assert_array_equal(f["emodulus_outside_lut"] > 0, np.isnan(ref))
        assert np.isfinite(f["emodulus_viscosity_mpa_s"]).all()
        assert any("herold-2017" in line for line in f.logs["rtdc_analysis-emodulus"])
    # a second run does not replace it without --overwrite
    assert main(["emodulus", str(src), "-o", str(out)]) == 2
    assert main(["emodulus", str(src), "-o", str(out), "--overwrite", "--quiet"]) == 0
    assert capsys.readouterr().out == ""


def test_cli_table_and_settings(tmp_path):
    src = real_file("blood_rbc_leukocytes.rtdc")
    out = tmp_path / "e.csv"
    assert main(["emodulus", str(src), "-o", str(out), "--temperature-c", "23",
                 "--lut", "LE-2D-FEM-19", "--quiet"]) == 0
    table = pd.read_csv(out)
    ref = _dclab_feature(src, "LE-2D-FEM-19", "buyukurganci-2022", {"temperature_c": 23.0})
    np.testing.assert_allclose(table["emodulus_pa"], ref, rtol=RTOL)
    settings = json.loads(out.with_suffix(".json").read_text())
    assert settings["lut"] == "LE-2D-FEM-19"
    assert settings["viscosity_model"] == "buyukurganci-2022"
    assert settings["sources"]["temperature_c"] == "given"
    assert settings["sources"]["flow_rate_ul_s"] == "metadata 'setup:flow rate'"


@pytest.mark.parametrize("name, args, flag", [
    ("blood_rbc_leukocytes.rtdc", [], "--temperature-c"),
    ("2020-10_image_bg.rtdc", [], "--buffer-viscosity-mpa-s"),
    ("blood_rbc_leukocytes.rtdc", ["--temperature-c", "23", "--lut", "NO-SUCH"], "NO-SUCH"),
    ("blood_rbc_leukocytes.rtdc", ["--temperature-c", "45"], "--extrapolate-temperature"),
    ("blood_rbc_leukocytes.rtdc", ["--flow-rate-ul-s", "-1"], "--flow-rate-ul-s"),
    ("cytoshot-test-data.rtdc", ["--temperature-c", "23"], "-o NAME.csv"),
])
def test_cli_refuses_before_work_naming_the_flag(tmp_path, capsys, name, args, flag):
    out = tmp_path / "e.rtdc"
    assert main(["emodulus", str(real_file(name)), "-o", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert flag in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_deprecated_viscosity_spelling(tmp_path, capsys):
    out = tmp_path / "e.csv"
    assert main(["emodulus", str(real_file("2020-10_image_bg.rtdc")), "-o", str(out),
                 "--viscosity-mpa-s", "5", "--quiet"]) == 0
    assert "deprecated" in capsys.readouterr().err
    with io.read_rtdc(real_file("2020-10_image_bg.rtdc")) as f:
        ref = recording_emodulus(f, lut="auto", viscosity_mpa_s=5.0).emodulus_pa
    np.testing.assert_allclose(pd.read_csv(out)["emodulus_pa"], ref, rtol=1e-12)


def test_features_measured_from_masks_when_not_stored(tmp_path):
    """A recording with masks but no area_um/deform: measured by us; the reference measures
    the same masks with dcnum and looks them up with dclab."""
    from dclab.features.emodulus import get_emodulus
    from dcnum.feat.feat_contour.moments import moments_based_features

    src = real_file("blood_rbc_leukocytes.rtdc")
    bare = tmp_path / "masks_only.rtdc"
    with io.read_rtdc(src) as f:
        meta = dict(f.meta)
        masks = f["mask"][:] > 0
        io.write_rtdc(bare, {"frame": f["frame"], "time": f["time"]}, meta, masks=masks,
                      images=f["image"][:])
    with io.read_rtdc(bare) as f:
        assert "deform" not in f.features
        ours = recording_emodulus(f, lut="LE-2D-FEM-19", temperature_c=23.0)
    assert ours.settings["sources"]["area_um, deform"] == "measured from the masks"
    px = float(meta["imaging:pixel size"])
    feat = moments_based_features(masks, px)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = 1e3 * get_emodulus(area_um=feat["area_um"], deform=feat["deform"],
                                 medium="CellCarrier", channel_width=20.0,
                                 flow_rate=float(meta["setup:flow rate"]), px_um=px,
                                 temperature=23.0, lut_data="LE-2D-FEM-19",
                                 visc_model="buyukurganci-2022")
    assert np.isfinite(ref).sum() >= 10
    np.testing.assert_allclose(ours.emodulus_pa, ref, rtol=1e-9)
