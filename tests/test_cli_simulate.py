"""`rtdc-analysis simulate --geometry`: the square channel in 3D through the command line."""
from __future__ import annotations

import pytest

from rtdc_analysis.cli import main


def test_cli_3d_passage_checks_its_input_before_meshing(tmp_path, capsys):
    out = tmp_path / "x.h5"
    rc = main(["simulate", "inflow", "--radius-um", "9.7", "--emodulus-pa", "1500", "--cell-viscosity-pa-s", "0.1",
               "--geometry", "square3d", "-o", str(out)])
    assert rc == 2
    assert "does not fit" in capsys.readouterr().err
    assert not out.exists()


def test_cli_stationary_square3d_agrees_with_dclab_he_3d_fem_22(tmp_path):
    """Level 0 (~30 s): the stored camera-view (area, D) looked up in the seed authors' 3D table
    returns the simulated E within 3 % (issue #8's tolerance)."""
    emodulus = pytest.importorskip("dclab.features.emodulus")
    from rtdc_analysis.sim.result import SimulationResult

    out = tmp_path / "s3d.h5"
    assert main(["simulate", "stationary", "--radius-um", "5", "--emodulus-pa", "1500", "--geometry", "square3d",
                 "--mesh-level", "0", "--quiet", "-o", str(out)]) == 0
    res = SimulationResult.load(out)
    m = res.measures.iloc[0]
    assert res.parameters["geometry"] == "square3d"
    assert abs(m["volume_change"]) < 3e-3
    e_kpa = emodulus.get_emodulus(area_um=m["area_um"], deform=m["deform"], medium=6.0, channel_width=20.0,
                                  flow_rate=0.04, px_um=0, temperature=None, lut_data="HE-3D-FEM-22")
    assert float(e_kpa) * 1e3 == pytest.approx(1500.0, rel=0.03)


def test_cli_saves_the_last_converged_shape_of_a_stopped_run(tmp_path, capsys, monkeypatch):
    from rtdc_analysis.sim.result import SimulationResult
    from tests.test_sim_stationary import _newton_failing_above

    _newton_failing_above(monkeypatch, 0.6)
    out = tmp_path / "stopped.h5"
    rc = main(["simulate", "stationary", "--radius-um", "5", "--emodulus-pa", "1500", "--mesh-level", "0",
               "--quiet", "-o", str(out)])
    assert rc != 0
    err = capsys.readouterr().err
    assert "continuation stopped" in err and "complete = False" in err
    res = SimulationResult.load(out)
    assert res.parameters["complete"] is False or res.parameters["complete"] == 0
    assert 1500.0 / 0.6 <= res.parameters["emodulus_reached_pa"] <= 1500.0 / 0.5
