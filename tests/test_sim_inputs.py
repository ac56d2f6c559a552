"""The simulator's typed inputs: the flat keywords map onto the parts, bad values are refused at once."""
from __future__ import annotations

import time

import pytest

from rtdc_analysis.errors import InputError
from rtdc_analysis.sim import simulate
from rtdc_analysis.sim.fluid import SEED_BUFFER, PowerLawFluid
from rtdc_analysis.sim.inputs import Cell, Channel, Numerics, Scene, scene_from_keywords


def test_flat_keywords_map_onto_the_parts():
    s = scene_from_keywords("inflow", 5.0, 1500.0, 0.125, channel_width_um=30.0, flow_rate_ul_s=0.08,
                            fluid_consistency_pa_sn=0.3, fluid_index=0.7, bulk_modulus_pa=2.15e9,
                            mesh_level=0, time_tol=1e-4, linear_method="superlu", x_end_um=100.0)
    assert s.cell == Cell(5.0, 1500.0, 0.125, 2.15e9)
    assert s.buffer == PowerLawFluid(0.3, 0.7, 1000.0)
    assert (s.channel.width_um, s.channel.flow_rate_ul_s) == (30.0, 0.08)
    assert (s.numerics.mesh_level, s.numerics.time_tol, s.numerics.linear_solver) == (0, 1e-4, "superlu")
    assert (s.x_start_um, s.x_end_um) == (-100.0, 100.0)
    p = s.parameters()
    assert (p["fluid_consistency_pa_sn"], p["fluid_index"], p["viscosity_pa_s"]) == (0.3, 0.7, 0.125)
    assert p["relaxation_time_s"] == pytest.approx(0.125 / 1500.0)


def test_defaults_are_the_seed_set_up():
    s = scene_from_keywords("stationary", 5.0, 1500.0)
    assert s.buffer == SEED_BUFFER and (SEED_BUFFER.consistency_pa_sn, SEED_BUFFER.flow_index) == (0.4057, 0.6039)
    assert (s.channel.width_um, s.channel.flow_rate_ul_s) == (20.0, 0.04)
    assert s.numerics.mesh_level == 1
    assert scene_from_keywords("stationary", 5.0, 1500.0, geometry="square3d").numerics.mesh_level == 0


@pytest.mark.parametrize("args, keywords, match", [
    ((0.01, 1500.0), {}, "radius_um"),               # spun in the mesher before
    ((5.0, 1e15), {}, "emodulus_pa"),                 # took minutes to fail before
    ((5.0, 10.0), {}, "emodulus_pa"),
    ((5.0, 1500.0, -0.1), {}, "viscosity_pa_s"),
    ((5.0, 1500.0, 1e4), {}, "viscosity_pa_s"),
    ((5.0, float("nan")), {}, "emodulus_pa"),
    ((11.0, 1500.0), {}, "does not fit"),
    ((5.0, 1500.0), {"flow_rate_ul_s": 0.0}, "flow_rate_ul_s"),
    ((5.0, 1500.0), {"channel_width_um": 1.0}, "channel_width_um"),
    ((5.0, 1500.0), {"fluid_index": 0.0}, "flow_index"),
    ((5.0, 1500.0), {"mesh_level": 9}, "mesh_level"),
    ((5.0, 1500.0), {"geometry": "hexagonal"}, "unknown geometry"),
    ((5.0, 1500.0), {"bulk_modulus_pa": 1.0}, "bulk_modulus_pa"),
])
def test_bad_values_are_refused_at_once_naming_the_parameter(args, keywords, match):
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=match):
        simulate("stationary", *args, **keywords)
    # no mesh, no solve: a check, not a failed simulation (the bound only guards against hangs)
    assert time.perf_counter() - t0 < 5.0


def test_passages_check_their_own_inputs():
    with pytest.raises(InputError, match="viscosity"):
        simulate("inflow", 5.0, 1500.0)
    with pytest.raises(InputError, match="inside the ROI"):
        simulate("inflow", 5.0, 1500.0, 0.1, x_start_um=-199.0)
    with pytest.raises(InputError, match="outflow_start"):
        simulate("outflow", 5.0, 1500.0, 0.1, outflow_start="guess")
    with pytest.raises(TypeError, match="unexpected keyword"):
        simulate("inflow", 5.0, 1500.0, 0.1, time_tolerance=1e-3)


def test_a_scene_object_runs_as_the_flat_keywords_do():
    flat = simulate("stationary", 5.0, 1500.0, mesh_level=0)
    typed = simulate(Scene("stationary", Cell(5.0, 1500.0), channel=Channel(), numerics=Numerics(mesh_level=0)))
    assert typed.deform == flat.deform and typed.parameters["radius_um"] == 5.0
    with pytest.raises(TypeError, match="either a Scene"):
        simulate(Scene("stationary", Cell(5.0, 1500.0)), 5.0, 1500.0)
