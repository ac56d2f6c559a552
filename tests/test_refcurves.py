"""Bundled reference curves: the bundler, the reader, and the bundled file against physics.

References: analytic ellipses and the polar resampling they survive; the seed's
incompressible cell (volume conserved); dclab's HE-2D-FEM-22 look-up table (COMSOL,
the seed's authors) run here on the bundled stationary shapes; the camera-free
Kelvin–Voigt fit of the same curves for the closed loop.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import closedloop as cl
from rtdc_analysis import refcurves, store
from rtdc_analysis.contour import measure
from rtdc_analysis.synth import cell_contour


def test_resampled_contour_keeps_the_shape():
    c = cell_contour(5.0, elongation=0.2, asymmetry=0.05, n_points=400, centre_um=(30.0, 1.0))
    r = refcurves.resample_contour(c, 96)
    assert r.shape == (96, 2)
    a, b = measure([c], 1.0).iloc[0], measure([r], 1.0).iloc[0]
    assert b["area_um_raw"] == pytest.approx(a["area_um_raw"], rel=2e-3)
    assert b["inert_ratio_raw"] == pytest.approx(a["inert_ratio_raw"], abs=1e-3)
    assert b["pos_x_raw"] == pytest.approx(a["pos_x_raw"], abs=1e-3)
    with pytest.raises(ValueError, match="n_points"):
        refcurves.resample_contour(c, 4)


def _fake_sweep_store(tmp_path):
    """A sweep store of analytic passages standing in for simulated runs."""
    recs = []
    for k, (e, eta) in enumerate([(1500.0, 0.25), (1500.0, 1.0), (3000.0, 0.25)]):
        p = cl.kelvin_voigt_passage(5.0, eta / e, eps1=1.2, n_states=60)
        recs.append(store.RunRecord(
            run_id=f"sim{k}", runner="simulate", measures=p.measures(),
            contours=p.contours_um, tables={"surface": pd.DataFrame({"s": [1.0, 2.0]})},
            summary={"steps": 60}, parameters={"scene": "inflow", "radius_um": 5.0,
                                               "emodulus_pa": e, "viscosity_pa_s": eta}))
    return store.write_store(tmp_path / "sweep" / "store.h5", recs)


def test_bundle_round_trip(tmp_path):
    src = _fake_sweep_store(tmp_path)
    out = tmp_path / "bundle.h5"
    sel = [("inflow", 5.0, 1500.0, 1.0), ("inflow", 5.0, 3000.0, 0.25)]
    refcurves.bundle_reference_curves([src], out, selection=sel, contour_points=64)
    st = store.ReferenceStore(out)
    assert sorted(st.run_ids) == ["sim1", "sim2"]
    rec = st.record("sim1", check=True)
    orig = store.ReferenceStore(src).record("sim1")
    pd.testing.assert_frame_equal(rec.measures, orig.measures)  # measures kept as simulated
    assert all(c.shape == (64, 2) for c in rec.contours)
    assert rec.tables == {} and rec.summary["bundled_contour_points"] == 64
    assert rec.parameters == orig.parameters
    with pytest.raises(ValueError, match="not found"):
        refcurves.bundle_reference_curves([src], out, selection=sel + [("inflow", 7.0, 1.0, 1.0)])
    refcurves.bundle_reference_curves([src], out, selection=sel + [("inflow", 7.0, 1.0, 1.0)],
                                      allow_missing=True)
    assert len(store.ReferenceStore(out)) == 2


def test_reader_uses_the_bundled_path(tmp_path, monkeypatch):
    src = _fake_sweep_store(tmp_path)
    out = refcurves.bundle_reference_curves([src], tmp_path / "b.h5", selection=[
        ("inflow", 5.0, 1500.0, 0.25), ("inflow", 5.0, 1500.0, 1.0)])
    monkeypatch.setattr(refcurves, "BUNDLED_PATH", out)
    assert len(refcurves.reference_runs()) == 2
    m = refcurves.reference_curve(5.0, 1500.0, 1.0)
    assert m["x_um"].iloc[0] < 0 < m["x_um"].iloc[-1]
    with pytest.raises(ValueError, match="0 finished inflow runs"):
        refcurves.reference_curve(5.0, 3000.0, 0.25)
    ps = refcurves.reference_passages(x_start_um=50.0)
    assert len(ps) == 2 and all(p.x_um[1] >= 50.0 > p.x_um[0] for p in ps)
    assert {p.truth["viscosity_pa_s"] for p in ps} == {0.25, 1.0}
    monkeypatch.setattr(refcurves, "BUNDLED_PATH", tmp_path / "missing.h5")
    with pytest.raises(FileNotFoundError, match="regenerate"):
        refcurves.reference_store()


# ----------------------------------------------------------------------------
# the bundled file itself
# ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bundled():
    return list(refcurves.reference_store().records())


def test_bundled_file_is_small_and_complete(bundled):
    assert refcurves.BUNDLED_PATH.stat().st_size < 2.5e6
    got = {(r.parameters["scene"], r.parameters["radius_um"], r.parameters["emodulus_pa"],
            r.parameters["viscosity_pa_s"]) for r in bundled}
    assert got == set(refcurves.REFERENCE_SET)
    for rec in bundled:
        m = rec.measures
        assert m["x_um"].iloc[0] == pytest.approx(-100.0) and m["x_um"].iloc[-1] >= 300.0
        assert np.all(np.diff(m["time_s"]) > 0)
        assert rec.summary.get("complete", True)


def test_bundled_cells_conserve_their_volume(bundled):
    for rec in bundled:
        m = rec.measures
        v0 = 4 / 3 * math.pi * rec.parameters["radius_um"] ** 3
        # the incompressible cell: mesh volume, and the volume of revolution of the
        # axisymmetric camera contour (seed §3.6: exact for an axisymmetric cell)
        np.testing.assert_allclose(m["volume_um3"], v0, rtol=2e-3)
        assert m["volume_change"].abs().max() < 1e-6
        np.testing.assert_allclose(m["volume_rot"], m["volume_um3"], rtol=1e-3)


def test_bundled_stationary_shapes_lie_near_dclab_isoelastics(bundled):
    """E_a of the relaxed cell (x = 250–300 µm) from dclab's COMSOL table vs the simulated E.

    Slow cells (τ = η/E comparable to the 1.7 ms transit) have not relaxed
    fully by x = 250 µm; the fast ones must sit on their isoelastic line.
    """
    dclab_emod = pytest.importorskip("dclab.features.emodulus")
    for rec in bundled:
        p = rec.parameters
        _, area, deform = cl.stationary_emodulus(rec.measures, cl.our_lut())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            e = 1e3 * float(dclab_emod.get_emodulus(
                area_um=np.array([area]), deform=np.array([deform]), medium=6.0,
                channel_width=20.0, flow_rate=0.04, px_um=0, temperature=None,
                lut_data="HE-2D-FEM-22")[0])
        tau_over_transit = p["viscosity_pa_s"] / p["emodulus_pa"] / 1.7e-3
        if tau_over_transit < 0.15:
            assert e == pytest.approx(p["emodulus_pa"], rel=0.05), rec.parameters
        else:  # not yet fully deformed: it looks stiffer than it is, never softer
            assert p["emodulus_pa"] <= e < 1.25 * p["emodulus_pa"], rec.parameters


def test_closed_loop_on_a_bundled_simulated_passage():
    """The simulated closed loop in the default suite: a bundled passage through the camera.

    The camera's pooled τ of I² against the Kelvin–Voigt fit of the same
    simulated curve without a camera, and E_a against dclab's look-up of the
    true stationary contours.
    """
    out = cl.run_closed_loop(source="store", store="bundled", radius_um=5.0, emodulus_pa=1500.0,
                             viscosity_pa_s=0.25, n_cells=12, frame_rate_hz=4000.0, lut="ours",
                             seed=1)
    rec = cl.select_record("bundled", radius_um=5.0, emodulus_pa=1500.0, viscosity_pa_s=0.25)
    curve = cl.fit_passage_curves(rec.measures).set_index("measure")
    pooled = out["measures"].set_index("measure")
    assert out["summary"]["link_n_tracks"] == 12
    assert out["summary"]["link_precision"] == 1.0
    tau_cam = pooled.loc["inert_ratio_sq", "tau_s"]
    assert tau_cam == pytest.approx(curve.loc["inert_ratio_sq", "tau_s"], rel=0.3)
    # the same fit on the true contours at the camera's times: the curve's τ again
    tau_tc = pooled.loc["inert_ratio_sq", "tau_truth_contours_s"]
    assert tau_tc == pytest.approx(curve.loc["inert_ratio_sq", "tau_s"], rel=0.1)
    e_cam = pooled.loc["inert_ratio_sq", "emodulus_pa"]
    _, area, deform = cl.stationary_emodulus(rec.measures, cl.our_lut())
    dclab_emod = pytest.importorskip("dclab.features.emodulus")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        e_ref = 1e3 * float(dclab_emod.get_emodulus(
            area_um=np.array([area]), deform=np.array([deform]), medium=6.0, channel_width=20.0,
            flow_rate=0.04, px_um=0, temperature=None, lut_data="HE-2D-FEM-22")[0])
    assert e_cam == pytest.approx(e_ref, rel=0.08)
