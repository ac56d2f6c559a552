"""LUT text format: read dclab's shipped tables, write tables dclab can read."""
from __future__ import annotations

import pathlib
import warnings

import numpy as np
import pytest

from rtdc_analysis.io import lut as lutio

dclab_em = pytest.importorskip("dclab.features.emodulus")

SHIPPED = ["LE-2D-FEM-19", "HE-2D-FEM-22", "HE-3D-FEM-22"]
ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("ident", SHIPPED)
def test_read_shipped_equals_dclab(ident):
    ours = lutio.read_lut(ident)
    data, meta = dclab_em.load_lut(ident)
    np.testing.assert_array_equal(ours.data, data)
    assert dict(ours.meta) == meta
    assert ours.identifier == ident
    assert ours.channel_width_um == meta["channel_width"]
    assert ours.flow_rate_ul_s == meta["flow_rate"]
    assert ours.fluid_viscosity_mpa_s == meta["fluid_viscosity"]
    assert not ours.data.flags.writeable
    # the same file by path gives the same table
    path = lutio.dclab_lut_path(ident)
    np.testing.assert_array_equal(lutio.read_lut(path).data, data)


def test_available_luts_and_unknown_identifier():
    assert set(SHIPPED) <= set(lutio.available_luts())
    with pytest.raises(FileNotFoundError, match="unknown LUT"):
        lutio.read_lut("NO-SUCH-LUT")


def test_no_dclab_table_copied_into_repository():
    """Every table file in the repository is one this project simulated, none is a dclab table."""
    shipped = {ident: dclab_em.load_lut(ident)[0] for ident in SHIPPED}
    found = [p for p in ROOT.rglob("lut_*.txt") if ".git" not in p.parts and "venv" not in p.parts]
    for path in found:
        table = lutio.read_lut(path)
        assert "rtdc-analysis" in str(table.meta.get("software", "")), path
        assert table.identifier not in SHIPPED, path
        for ident, data in shipped.items():
            assert table.data.shape != data.shape or not np.allclose(table.data, data), (path, ident)


def _table(identifier="TEST-LUT"):
    rng = np.random.default_rng(3)
    area = rng.uniform(30, 300, 400)
    deform = rng.uniform(0.001, 0.1, 400)
    emod = 0.5 + 5 * rng.random(400)
    return lutio.LookupTable.from_arrays(
        area, deform, emod, identifier=identifier, channel_width_um=20.0,
        flow_rate_ul_s=0.04, fluid_viscosity_mpa_s=6.0, method="FEM",
        software="rtdc-analysis test")


def test_write_then_dclab_reads_it(tmp_path):
    table = _table()
    path = lutio.write_lut(tmp_path / "lut_TEST-LUT.txt", table,
                           comment="synthetic table\nfor a round trip", float_format="%.17g")
    data, meta = dclab_em.load_mtext(path)
    np.testing.assert_array_equal(data, table.data)
    assert meta["identifier"] == "TEST-LUT"
    assert meta["software"] == "rtdc-analysis test"
    assert meta["column features"] == ["area_um", "deform", "emodulus"]
    back = lutio.read_lut(path)
    np.testing.assert_array_equal(back.data, table.data)
    assert back.meta == meta


@pytest.mark.parametrize("ident", SHIPPED)
def test_rewritten_shipped_table_gives_dclab_same_moduli(tmp_path, ident):
    # dclab's files hold 6 significant digits: our default format reproduces them
    path = lutio.write_lut(tmp_path / "lut_copy.txt", lutio.read_lut(ident))
    np.testing.assert_array_equal(dclab_em.load_mtext(path)[0], dclab_em.load_lut(ident)[0])
    rng = np.random.default_rng(0)
    area, deform = rng.uniform(30, 250, 500), rng.uniform(0.005, 0.1, 500)
    kw = dict(medium=6.0 if "HE" in ident else 15.0, channel_width=20, flow_rate=0.04,
              px_um=0, temperature=None, visc_model=None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = dclab_em.get_emodulus(deform, area, lut_data=ident, **kw)
        b = dclab_em.get_emodulus(deform, area, lut_data=str(path), **kw)
    np.testing.assert_array_equal(a, b)


def test_bad_files_raise_clear_errors(tmp_path):
    good = lutio.write_lut(tmp_path / "good.txt", _table()).read_text()
    cases = {
        "no_meta": ("# BEGIN METADATA", "# BEGIN_META", "no metadata"),
        "bad_unit": ("emodulus [kPa]", "emodulus [Pa]", "unit"),
        "bad_column": ("deform\t", "circ\t", "unknown column"),
        "bad_json": ('"identifier"', "identifier", "JSON"),
    }
    for name, (old, new, message) in cases.items():
        path = tmp_path / f"{name}.txt"
        path.write_text(good.replace(old, new, 1))
        with pytest.raises(ValueError, match=message):
            lutio.read_lut(path)
    with pytest.raises(ValueError, match="fluid_viscosity"):
        lutio.LookupTable(np.ones((5, 3)), {"channel_width": 20, "flow_rate": 0.04})
    with pytest.raises(ValueError, match="channel_width_unit"):
        lutio.LookupTable(np.ones((5, 3)), {"channel_width": 20, "channel_width_unit": "mm",
                                            "flow_rate": 0.04, "fluid_viscosity": 6})
    with pytest.raises(ValueError, match="same length"):
        lutio.LookupTable.from_arrays([1, 2, 3], [1, 2], [1, 2, 3], identifier="x",
                                      channel_width_um=20, flow_rate_ul_s=0.04,
                                      fluid_viscosity_mpa_s=6)


def test_resolve_accepts_dclab_tuple():
    data, meta = dclab_em.load_lut("HE-3D-FEM-22")
    table = lutio.resolve_lut((data, meta))
    np.testing.assert_array_equal(table.data, data)
    with pytest.raises(TypeError):
        lutio.resolve_lut(42)
