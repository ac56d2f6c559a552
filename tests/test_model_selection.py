"""Choosing the cheapest adequate stationary model (sim.model_selection).

References inside the tests: dclab's own look-up (get_emodulus on
HE-2D-FEM-22 / HE-3D-FEM-22) and synthetic maps with known errors.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis.sim.model_selection import (
    axisymmetric_error_map, choose_model, fit_deform_correction, table_deform,
)


def _dclab_e_pa(lut, area, deform):
    from dclab.features.emodulus import get_emodulus

    return 1e3 * np.atleast_1d(get_emodulus(area_um=np.asarray(area), deform=np.asarray(deform), medium=6.0,
                                         channel_width=20.0, flow_rate=0.04, px_um=0, temperature=None,
                                         lut_data=lut))


def test_table_deform_lies_on_the_isoelastic_dclab_reads_back():
    area = np.array([50.0, 78.0, 112.0, 150.0])
    for lut in ("HE-2D-FEM-22", "HE-3D-FEM-22"):
        e_pa = np.array([3000.0, 1500.0, 1500.0, 3000.0])
        d = table_deform(lut, area, e_pa)
        assert np.all(np.isfinite(d))
        np.testing.assert_allclose(_dclab_e_pa(lut, area, d), e_pa, rtol=0.01)


def test_error_map_uses_our_3d_runs_where_given_and_the_3d_table_elsewhere():
    axi = pd.DataFrame({"radius_um": [5.0, 7.0], "emodulus_pa": [1500.0, 1500.0],
                        "area_um": [78.25, 154.5], "deform": [0.00823, 0.02131]})
    ours = pd.DataFrame({"radius_um": [5.0], "emodulus_pa": [1500.0], "area_um": [78.3], "deform": [0.00905]})
    m = axisymmetric_error_map(axi, ours)
    assert list(m["reference"]) == ["ours-3d", "HE-3D-FEM-22"]
    assert m["deform_error"].iloc[0] == pytest.approx(0.00823 / 0.00905 - 1)
    # the axisymmetric model's reading of our 3D shape, via dclab's HE-2D-FEM-22
    assert m["emodulus_error"].iloc[0] == pytest.approx(_dclab_e_pa("HE-2D-FEM-22", 78.3, 0.00905)[0] / 1500 - 1,
                                                        rel=1e-3)
    d3 = m["deform_3d"].iloc[1]
    # HE-3D-FEM-22 stands in less its stiff-cell floor (the D it gives a rigid sphere)
    from rtdc_analysis.emodulus import deformation_floor

    floor = deformation_floor("HE-3D-FEM-22").floor
    raw = axisymmetric_error_map(axi, ours, remove_table_floor=False)["deform_3d"].iloc[1]
    assert raw - d3 == pytest.approx(floor, rel=1e-12)
    assert _dclab_e_pa("HE-3D-FEM-22", 154.5, raw)[0] == pytest.approx(1500.0, rel=0.01)
    # the square channel deforms a large cell more than the axisymmetric model (seed Fig. 3.6b)
    assert m["deform_error"].iloc[1] < 0 and m["emodulus_error"].iloc[1] < 0


def _synthetic_map(ratio):
    r = np.repeat([4.0, 5.0, 6.0, 7.0], 3)
    e = np.tile([1000.0, 1500.0, 3000.0], 4)
    d_axi = 0.005 * (r / 5) ** 4 * (1500 / e) ** 2
    d_3d = d_axi * ratio(r, d_axi)
    return pd.DataFrame({"radius_um": r, "emodulus_pa": e, "deform_axi": d_axi, "deform_3d": d_3d,
                         "deform_error": d_axi / d_3d - 1, "emodulus_error": 0.5 * (d_axi / d_3d - 1)})


def test_correction_recovers_a_known_law_exactly():
    m = _synthetic_map(lambda r, d: 1.0 + 0.01 + 0.2 * (r / 10) ** 2 + 3.0 * d)
    c = fit_deform_correction(m)
    np.testing.assert_allclose(c.coefficients, (0.01, 0.2, 3.0), atol=1e-9)
    assert c.max_error < 1e-12 and c.n_points == 12
    np.testing.assert_allclose(c(m["deform_axi"], m["radius_um"]), m["deform_3d"], rtol=1e-12)


def test_choose_model_picks_the_cheapest_that_meets_the_tolerance():
    # error grows with r: 1 % at 4 µm ... 7 % at 7 µm (in E: half of that)
    m = _synthetic_map(lambda r, d: 1.0 + 0.02 * (r - 3.5))
    small = choose_model(4.0, 3000.0, 0.02, m)
    assert small.model == "axisymmetric" and small.expected_error == pytest.approx(0.5 * 0.01 / 1.01, rel=1e-6)
    large = choose_model(7.0, 1000.0, 0.02, m)
    assert large.model == "square3d"
    corr = fit_deform_correction(m)
    assert choose_model(7.0, 1000.0, 0.02, m, correction=corr).model == "axisymmetric+correction"
    assert choose_model(9.0, 1000.0, 0.5, m).model == "square3d"  # outside the map: no extrapolation
    assert "outside" in choose_model(9.0, 1000.0, 0.5, m).reason
    with pytest.raises(ValueError, match="tolerance"):
        choose_model(5.0, 1500.0, -1.0, m)
    with pytest.raises(ValueError, match="metric"):
        choose_model(5.0, 1500.0, 0.01, m, metric="volume")


def test_default_map_reproduces_the_seed_finding_and_its_axisymmetric_points_match_he_2d():
    from rtdc_analysis.sim.model_selection import default_error_map

    m = default_error_map()
    assert (m["reference"] == "ours-3d").sum() >= 8
    # our axisymmetric points are the seed authors' axisymmetric model (HE-2D-FEM-22) to 1 %
    np.testing.assert_allclose(_dclab_e_pa("HE-2D-FEM-22", m["area_axi"], m["deform_axi"]), m["emodulus_pa"],
                               rtol=0.01)
    # the square channel deforms more (ΔD > 0 everywhere), and the axisymmetric error grows with the
    # cell radius at fixed stiffness (seed Fig. 3.6b: agreement for small cells, divergence for large ones)
    assert (m["deform_error"] < 0).all()
    for e in (1500.0, 3000.0):
        sel = m[(m["emodulus_pa"] == e) & (m["reference"] == "ours-3d")].sort_values("radius_um")
        assert abs(sel["deform_error"].iloc[-1]) > abs(sel["deform_error"].iloc[0])


def _passage(x_um, deform, tau_s, velocity_m_s=0.16):
    from rtdc_analysis.sim.result import SimulationResult

    t = (x_um * 1e-6) / velocity_m_s
    i2 = 1.0 + 0.1 * (1.0 - np.exp(-np.clip(t, 0.0, None) / tau_s))
    m = pd.DataFrame({"x_um": x_um, "time_s": t, "deform": deform, "inert_ratio_raw": np.sqrt(i2)})
    return SimulationResult("inflow", {}, m, [])


def test_passage_model_error_finds_where_the_models_agree_and_the_tau_error():
    """Analytic curves: the axisymmetric D is 5 % low before x = 60 µm and 0.5 % low after; its τ 10 % long."""
    from rtdc_analysis.sim.model_selection import passage_model_error

    def d3(x):
        return 0.01 * (1.0 + np.tanh(x / 15.0)) / 2.0 + 1e-4

    x, x_axi = np.linspace(-80.0, 200.0, 561), np.linspace(-80.0, 200.0, 1403)  # off each other's grid
    axi = _passage(x_axi, d3(x_axi) * np.where(x_axi < 60.0, 0.95, 0.995), 1.1e-4)
    sq = _passage(x, d3(x), 1.0e-4)
    err = passage_model_error(axi, sq)
    assert err["deform_error_max"] == pytest.approx(0.05, abs=2e-3)
    assert err["deform_error_end"] == pytest.approx(-0.005, abs=1e-3)
    lo, hi, frac = err["within"][0.01]
    assert lo == pytest.approx(60.0, abs=1.0) and hi == pytest.approx(err["x_to_um"], abs=0.5)
    assert err["within"][0.03][0] == pytest.approx(60.0, abs=1.0)  # 5 % fails 3 % too
    assert err["tau_error"] == pytest.approx(0.1, abs=0.02)


def test_choose_model_for_passages_uses_the_measured_comparisons():
    from rtdc_analysis.sim.model_selection import choose_model, default_error_map

    stationary = default_error_map()
    passages = pd.DataFrame({"scene": ["inflow"], "radius_um": [5.0], "emodulus_pa": [1500.0],
                             "viscosity_pa_s": [0.125], "deform_error": [0.08], "tau_error": [-0.02]})
    assert choose_model(5.0, 1500.0, 0.05, stationary, scene="inflow", passage_map=passages).model == "square3d"
    ok = choose_model(5.0, 1500.0, 0.1, stationary, scene="inflow", passage_map=passages)
    assert ok.model == "axisymmetric" and ok.expected_error == pytest.approx(0.08)
    assert choose_model(5.2, 1400.0, 0.03, stationary, scene="inflow", passage_map=passages,
                        metric="tau_error").model == "axisymmetric"
    far = choose_model(7.0, 1000.0, 0.5, stationary, scene="inflow", passage_map=passages)
    assert far.model == "square3d" and "no inflow passage compared" in far.reason
    assert choose_model(5.0, 1500.0, 0.5, stationary, scene="outflow", passage_map=passages).model == "square3d"
    with pytest.raises(ValueError, match="scene"):
        choose_model(5.0, 1500.0, 0.5, stationary, scene="sideways", passage_map=passages)


def test_the_measured_passage_comparison_sends_a_tight_inflow_to_3d():
    from rtdc_analysis.sim.model_selection import choose_model, default_error_map, default_passage_map

    assert len(default_passage_map()) >= 1
    assert choose_model(5.0, 1500.0, 0.03, default_error_map(), scene="inflow").model == "square3d"
    assert choose_model(5.0, 1500.0, 0.1, default_error_map(), scene="inflow", metric="tau_error").model == \
        "axisymmetric"
