"""The `measure` command end to end, checked against dcnum on the same masks."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis.cli import main
from rtdc_analysis.examples import example_path
from rtdc_analysis.io import read_rtdc

from conftest import real_file


def test_measure_example_csv(tmp_path, capsys):
    from dcnum.feat.feat_contour.moments import moments_based_features

    out = tmp_path / "m.csv"
    assert main(["measure", "--example", "-o", str(out)]) == 0
    table = pd.read_csv(out, keep_default_na=False)
    with read_rtdc(example_path()) as f:
        masks = f["mask"][:] > 0
        px = f.pixel_size_um
        n = len(f)
    ref = moments_based_features(masks, px)
    assert len(table) == n
    assert (table["error"] == "").all()
    np.testing.assert_allclose(table["deform"].astype(float), ref["deform"], rtol=1e-12)
    np.testing.assert_allclose(table["area_um"].astype(float), ref["area_um"], rtol=1e-12)
    assert "measured" in capsys.readouterr().out


def test_measure_rtdc_output_and_errors(tmp_path, capsys):
    import dclab
    from dclab.rtdc_dataset.check import check_dataset

    out = tmp_path / "w.rtdc"
    assert main(["measure", str(real_file("wide_channel_issue_212.rtdc")), "-o", str(out)]) == 0
    assert check_dataset(out)[0] == []
    with dclab.new_dataset(out) as ds, dclab.new_dataset(
            real_file("wide_channel_issue_212.rtdc")) as orig:
        np.testing.assert_allclose(ds["deform"], orig["deform"], rtol=1e-6)
    with read_rtdc(out) as f:
        assert "deform_even" in f.features
    # refuses to overwrite; missing input named
    assert main(["measure", str(real_file("wide_channel_issue_212.rtdc")), "-o", str(out)]) == 2
    assert main(["measure", str(tmp_path / "none.rtdc")]) == 2
    assert main(["measure"]) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "no such file" in err and "no INPUT" in err


def test_measure_contour_file(tmp_path):
    t = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    df = pd.DataFrame({"contour": 0, "x_um": 6 * np.cos(t), "y_um": 3 * np.sin(t)})
    src = tmp_path / "c.csv"
    df.to_csv(src, index=False)
    out = tmp_path / "o.csv"
    assert main(["measure", str(src), "-o", str(out)]) == 0
    row = pd.read_csv(out).iloc[0]
    assert row.area_um_raw == pytest.approx(np.pi * 18, rel=1e-3)
    assert row.inert_ratio_raw == pytest.approx(2.0, rel=1e-3)
