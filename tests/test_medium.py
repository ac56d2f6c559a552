"""Medium viscosity models against dclab's own implementation (same inputs)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from rtdc_analysis import medium

dclab_visc = pytest.importorskip("dclab.features.emodulus.viscosity")

MC_PBS = ["0.49% MC-PBS", "0.59% MC-PBS", "0.83% MC-PBS"]


def _dclab(**kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return dclab_visc.get_viscosity(**kw)


@pytest.mark.parametrize("name", MC_PBS)
@pytest.mark.parametrize("width_um", [15.0, 20.0, 30.0, 40.0])
@pytest.mark.parametrize("flow_ul_s", [0.02, 0.04, 0.16, 0.32])
def test_buyukurganci_matches_dclab(name, width_um, flow_ul_s):
    temps = np.linspace(22.0, 37.0, 7)
    ours = medium.viscosity_mpa_s(name, width_um, flow_ul_s, temps, model="buyukurganci-2022")
    ref = _dclab(medium=name, channel_width=width_um, flow_rate=flow_ul_s,
                 temperature=temps, model="buyukurganci-2022")
    np.testing.assert_allclose(ours, ref, rtol=1e-13, atol=0)


@pytest.mark.parametrize("name", MC_PBS[:2])
@pytest.mark.parametrize("width_um", [15.0, 20.0, 30.0])
@pytest.mark.parametrize("flow_ul_s", [0.04, 0.16])
def test_herold_matches_dclab(name, width_um, flow_ul_s):
    temps = np.linspace(18.0, 26.0, 5)
    ours = medium.viscosity_mpa_s(name, width_um, flow_ul_s, temps, model="herold-2017")
    ref = _dclab(medium=name, channel_width=width_um, flow_rate=flow_ul_s,
                 temperature=temps, model="herold-2017")
    np.testing.assert_allclose(ours, ref, rtol=1e-13, atol=0)


def test_water_matches_dclab_and_ignores_model():
    temps = np.linspace(0.0, 40.0, 9)
    ref = _dclab(medium="water", temperature=temps)
    for model in medium.VISCOSITY_MODELS:
        np.testing.assert_allclose(medium.viscosity_mpa_s("water", 20, 0.04, temps, model=model),
                                   ref, rtol=1e-13)
    # the textbook value at 20 °C is the model's anchor, 1.002 mPa s
    assert medium.viscosity_mpa_s("water", temperature_c=20.0) == pytest.approx(1.002, rel=1e-12)


@pytest.mark.parametrize("alias", ["CellCarrier", "cellcarrier", "0.5% MC-PBS",
                                   "CellCarrierB", "CellCarrier B", "0.6% MC-PBS"])
def test_aliases_like_dclab(alias):
    ours = medium.viscosity_mpa_s(alias, 20.0, 0.16, 24.0)
    ref = _dclab(medium=alias, channel_width=20.0, flow_rate=0.16, temperature=24.0,
                 model="buyukurganci-2022")
    assert isinstance(ours, float)
    assert ours == pytest.approx(ref, rel=1e-13)


def test_shear_thinning_direction():
    # higher flow rate -> higher shear rate -> lower viscosity; warmer -> thinner
    lo = medium.viscosity_mpa_s("CellCarrier", 20, 0.04, 23.0)
    hi = medium.viscosity_mpa_s("CellCarrier", 20, 0.16, 23.0)
    warm = medium.viscosity_mpa_s("CellCarrier", 20, 0.04, 30.0)
    assert hi < lo and warm < lo


def test_errors_and_warnings():
    with pytest.raises(ValueError, match="unknown medium"):
        medium.viscosity_mpa_s("ketchup", 20, 0.04, 23.0)
    with pytest.raises(ValueError, match="temperature"):
        medium.viscosity_mpa_s("CellCarrier", 20, 0.04, None)
    with pytest.raises(ValueError, match="no parameters"):
        medium.viscosity_mpa_s("0.83% MC-PBS", 20, 0.04, 23.0, model="herold-2017")
    with pytest.raises(ValueError, match="unknown viscosity model"):
        medium.viscosity_mpa_s("CellCarrier", 20, 0.04, 23.0, model="guess")
    with pytest.raises(ValueError, match="flow_rate"):
        medium.viscosity_mpa_s("CellCarrier", 20, 0.0, 23.0)
    # outside the model's range: refused unless the extrapolation is asked for (issue 17)
    with pytest.raises(ValueError, match="22–37"):
        medium.viscosity_mpa_s("CellCarrier", 20, 0.04, 15.0)
    with pytest.warns(medium.TemperatureRangeWarning, match="22–37"):
        medium.viscosity_mpa_s("CellCarrier", 20, 0.04, 15.0, extrapolate_temperature=True)
