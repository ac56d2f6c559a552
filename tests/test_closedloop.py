"""The closed loop: analytic passages with a known truth, render → segment → track → fit.

References: the Kelvin–Voigt formula the analytic passage is built on, dclab's
Young's-modulus look-up (run here on the same shapes), analytic ellipsoid
volumes (seed §3.6) and regression rows generated with known coefficients.
"""
from __future__ import annotations

import math
import types
import warnings

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import closedloop as cl
from rtdc_analysis.contour import measure
from rtdc_analysis.relax import PAPER_CORRECTION
from rtdc_analysis.synth import cell_contour

TAU = 2e-4


@pytest.fixture(scope="module")
def lut():
    from rtdc_analysis.io.lut import read_lut

    pytest.importorskip("dclab")
    return read_lut("HE-2D-FEM-22")


@pytest.fixture(scope="module")
def passage(lut):
    return cl.kelvin_voigt_passage(5.0, TAU, emodulus_pa=1500.0, lut=lut)


def test_analytic_passage_follows_kelvin_voigt_exactly(passage):
    tr = passage.truth
    t = np.linspace(0, 1.8e-3, 50)
    conts, x, v = passage.at(t)
    m = measure(conts, 1.0)
    i2 = m["inert_ratio_raw"].to_numpy() ** 2
    np.testing.assert_allclose(i2, tr["eps1"] + tr["eps2"] * np.exp(-t / TAU), atol=1e-4)
    # area preserved (the projected area of the undeformed cell), centroid on the path
    np.testing.assert_allclose(m["area_um_raw"], math.pi * 25, rtol=2e-3)
    np.testing.assert_allclose(m["pos_x_raw"], 0.17e6 * t, atol=1e-6)
    np.testing.assert_allclose(m["pos_y_raw"], 0.0, atol=1e-6)
    np.testing.assert_allclose(x, 0.17e6 * t)
    assert np.all(v == 0.17)
    assert tr["viscosity_pa_s"] == pytest.approx(1500.0 * TAU)
    with pytest.raises(ValueError, match="outside the passage"):
        passage.at([1.0])


def test_stationary_shape_lies_on_the_isoelastic_line_of_dclab(passage):
    dclab_emod = pytest.importorskip("dclab.features.emodulus")
    conts, _, _ = passage.at([passage.time_s[-1]])
    m = measure(conts, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        e_kpa = dclab_emod.get_emodulus(area_um=m["area_um"].to_numpy(),
                                        deform=m["deform"].to_numpy(), medium=6.0,
                                        channel_width=20.0, flow_rate=0.04, px_um=0,
                                        temperature=None, lut_data="HE-2D-FEM-22")
    assert e_kpa[0] * 1e3 == pytest.approx(1500.0, rel=1e-3)
    # reference notes: D ≈ 0.0083 at r = 5 µm, E = 1.5 kPa on HE-2D-FEM-22
    assert m["deform"].iloc[0] == pytest.approx(0.0083, abs=2e-4)


def test_unreachable_modulus_is_an_error(lut):
    with pytest.raises(ValueError, match="cannot have"):
        cl.kelvin_voigt_passage(5.0, TAU, emodulus_pa=1e7, lut=lut)
    with pytest.raises(ValueError, match="needs a look-up table"):
        cl.kelvin_voigt_passage(5.0, TAU, emodulus_pa=1500.0)
    with pytest.raises(ValueError, match="cross the inlet"):
        cl.kelvin_voigt_passage(5.0, TAU, x_start_um=10.0)
    with pytest.raises(ValueError, match="tau_s"):
        cl.kelvin_voigt_passage(5.0, -1.0)


def test_stored_passages_interpolate_between_states(passage):
    stored = cl.Passage(passage.time_s[::4], passage.x_um[::4], passage.velocity_m_s[::4],
                        passage.contours_um[::4], passage.truth)
    t = np.linspace(2e-5, 1.7e-3, 23)
    exact = measure(passage.at(t)[0], 1.0)
    interp = measure(stored.at(t)[0], 1.0)
    np.testing.assert_allclose(interp["inert_ratio_raw"], exact["inert_ratio_raw"], atol=2e-3)
    np.testing.assert_allclose(interp["pos_x_raw"], exact["pos_x_raw"], atol=1e-3)
    np.testing.assert_allclose(interp["area_um_raw"], exact["area_um_raw"], rtol=2e-3)


def test_passage_from_a_simulation_result():
    t = np.linspace(0, 2e-3, 30)
    x = -50 + 0.15e6 * t  # the simulator's inlet at x = −50 µm here
    conts = [cell_contour(4.0, elongation=0.05, centre_um=(xi, 0.0)) for xi in x]
    m = measure(conts, 1.0).reset_index(drop=True)
    m.insert(0, "time_s", t)
    m.insert(1, "x_um", x)
    m.insert(2, "velocity_m_s", 0.15)
    m.insert(3, "volume_um3", 4 / 3 * math.pi * 64)
    fake = types.SimpleNamespace(measures=m, contours=conts, parameters={
        "scene": "inflow", "radius_um": 4.0, "emodulus_pa": 2000.0, "viscosity_pa_s": 0.5})
    p = cl.Passage.from_simulation(fake, inlet_x_um=-50.0)
    assert p.truth["tau_s"] == pytest.approx(0.5 / 2000.0)
    assert p.truth["t_inlet_s"] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(p.x_um, x + 50)
    np.testing.assert_allclose(p.contours_um[3][:, 0], conts[3][:, 0] + 50)
    with pytest.raises(ValueError, match="time_s"):
        cl.Passage.from_simulation(types.SimpleNamespace(
            measures=m.drop(columns="time_s"), contours=conts, parameters={}))


@pytest.fixture(scope="module")
def loop(passage, lut):
    settings = cl.ClosedLoopSettings(frame_rate_hz=10_000.0, n_cells=20, seed=0)
    return cl.closed_loop(passage, settings, lut=lut, keep_stack=True)


def test_closed_loop_recovers_tau_and_modulus(loop):
    s = loop.settings
    assert loop.link_scores["precision"] == 1.0 and loop.link_scores["recall"] == 1.0
    assert loop.link_scores["n_tracks"] == s.n_cells
    pooled = loop.pooled.set_index("measure")
    i2 = pooled.loc["inert_ratio_sq"]
    # without imaging the fit is exact (I² follows the model): the clock bookkeeping
    assert i2["tau_truth_contours_rel_error"] == pytest.approx(0, abs=0.01)
    # through the camera (10 kHz, 0.34 µm/px, real-recording noise, 20 cells): the error
    # spread over seeds is about 9 % (1σ, benchmarks/README.md); allow 3σ
    assert abs(i2["tau_rel_error"]) < 0.3
    assert i2["identified"]
    # E_a: the pixel contour lies half a pixel inside the edge (area ~4 % low), so the
    # look-up is a few per cent low; the pixelation correction handles deform
    assert -0.12 < i2["emodulus_rel_error"] < 0.03
    assert abs(i2["eta_a_rel_error"]) < 0.35
    # η_corr is the paper's regression applied to our r, E_a and η_a
    expected = PAPER_CORRECTION(i2["eta_a_pa_s"], i2["radius_um"], i2["emodulus_pa"])
    assert i2["eta_corr_pa_s"] == pytest.approx(expected)
    # the per-track table carries the truth for every track and measure
    tr = loop.tracks
    assert set(tr["measure"]) == set(cl.FIT_MEASURES)
    assert (tr["tau_true_s"] == TAU).all() and (tr["purity"] == 1).all()
    assert "I²" in loop.summary()


def test_camera_sampling_matches_the_settings(loop):
    st = loop.stack
    tr = st.truth
    # one truth row per frame and cell while in view, sampled at the frame rate
    dt = np.diff(tr.groupby("track_id")["time"].apply(np.array).iloc[3])
    np.testing.assert_allclose(dt, 1e-4, rtol=1e-9)
    assert st.frames.shape[1:] == (80, int(np.ceil(360 / 0.34)) + 1)
    # every event is one of the rendered cells, at its true position (within a pixel)
    hit = st.match(loop.events)
    assert (hit >= 0).all()
    dx = loop.events["pos_x"].to_numpy() - tr["pos_x"].to_numpy()[hit]
    assert np.abs(dx).max() < 0.34


def test_without_a_lut_the_loop_still_fits(passage):
    res = cl.closed_loop(passage, cl.ClosedLoopSettings(frame_rate_hz=4000.0, n_cells=4),
                         lut=None)
    assert res.pooled["emodulus_pa"].isna().all()
    assert np.isfinite(res.pooled["tau_s"]).all()
    assert any("no look-up table" in n for n in res.notes)


def test_default_lut_falls_back_with_a_note(monkeypatch):
    import pathlib

    from rtdc_analysis.io import lut as lut_mod

    real = lut_mod.read_lut

    def without_dclab(name):
        if not pathlib.Path(name).is_file():
            raise FileNotFoundError(f"{name}: dclab is not installed")
        return real(name)

    monkeypatch.setattr(lut_mod, "read_lut", without_dclab)
    table, note = cl.default_lut()
    here = pathlib.Path(cl.__file__).parent
    bundled = sorted(here.glob("data/lut_*.txt")) + sorted(here.glob("configs/lut_*.txt"))
    if bundled:
        assert table is not None and "bundled" in note
    else:
        assert table is None and "dclab is not installed" in note


def test_runner_returns_store_parts(lut):
    out = cl.run_closed_loop(radius_um=5.0, tau_s=TAU, eps1=1.3, n_cells=3,
                             frame_rate_hz=4000.0, lut=None)
    assert set(out) == {"measures", "tables", "summary"}
    assert len(out["measures"]) == 3 and "tracks" in out["tables"]
    assert out["summary"]["truth_tau_s"] == TAU
    with pytest.raises(ValueError, match="unknown closed-loop parameter"):
        cl.run_closed_loop(tau_s=TAU, frame_rate=4000)
    with pytest.raises(ValueError, match="give tau_s"):
        cl.run_closed_loop(emodulus_pa=1500.0, lut=None)


# ----------------------------------------------------------------------------
# Fig. 3.12 / 3.13 analyses on tables of runs
# ----------------------------------------------------------------------------
def test_fit_passage_curves_recovers_tau_of_exact_curves(passage):
    fits = cl.fit_passage_curves(passage).set_index("measure")
    assert fits.loc["inert_ratio_sq", "tau_s"] == pytest.approx(TAU, rel=1e-3)
    assert fits.loc["inert_ratio_sq", "t_inlet_s"] == pytest.approx(0, abs=1e-9)


def test_viscosity_rows_and_refit_on_known_coefficients():
    rng = np.random.default_rng(3)
    n = 54
    r = rng.choice([3.0, 5.0, 7.0], n)
    e = rng.choice([1000.0, 1500.0, 3000.0], n)
    eta_a = rng.uniform(0.02, 1.0, n)
    known = (-6e-3, -2e-5, 1.1, 0.02)
    eta = known[0] * r + known[1] * e + known[2] * eta_a + known[3] + rng.normal(0, 1e-4, n)
    rows = pd.DataFrame({"measure": "inert_ratio_sq", "radius_um": r, "emodulus_pa": e,
                         "eta_a_pa_s": eta_a, "eta_true_pa_s": eta})
    # rows of another measure must not enter the fit
    other = rows.assign(measure="deform_odd", eta_a_pa_s=rng.uniform(0, 9, n))
    corr, table = cl.refit_correction(pd.concat([rows, other]))
    assert corr.n_samples == n
    np.testing.assert_allclose([corr.coef_radius_per_um, corr.coef_emodulus_per_pa,
                                corr.coef_eta_a, corr.intercept_pa_s], known, rtol=0.02,
                               atol=2e-4)
    assert corr.r2 > 0.999
    assert table.set_index("term").loc["R²", "paper"] == 0.98
    assert table.set_index("term").loc["η_a [Pa s]", "paper"] == 1.12
    with pytest.raises(ValueError, match="two different true"):
        cl.refit_correction(rows.assign(eta_true_pa_s=0.45))


def test_viscosity_rows_from_store_records(passage):
    m = passage.measures()
    rec = types.SimpleNamespace(run_id="a", status="done", measures=m, parameters={
        "scene": "inflow", "radius_um": 5.0, "emodulus_pa": 1500.0,
        "viscosity_pa_s": 1500.0 * TAU})
    skipped = types.SimpleNamespace(run_id="b", status="done", measures=m,
                                    parameters={"scene": "outflow"})
    rows = cl.viscosity_rows([rec, skipped])
    assert list(rows["run_id"].unique()) == ["a"]
    i2 = rows.set_index("measure").loc["inert_ratio_sq"]
    assert i2["eta_a_pa_s"] == pytest.approx(i2["eta_true_pa_s"], rel=1e-3)


def test_volume_error_of_ellipsoids_is_analytic():
    # a 3D ellipsoid (a along x, b in the camera plane, c along the view): the camera
    # contour is the a × b ellipse, its volume of revolution 4/3 π a b², the true 4/3 π a b c
    a, b = 6.0, 4.5
    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    rows = []
    for c in (4.5, 3.6, 5.4):
        cont = np.column_stack([a * np.cos(t), b * np.sin(t)])
        m = measure([cont], 1.0)
        m["volume_um3"] = 4 / 3 * math.pi * a * b * c
        m["x_um"] = 0.0
        rows.append((c, cl.volume_error(m)["volume_error"].iloc[0]))
    for c, err in rows:
        assert err == pytest.approx(b / c - 1, abs=2e-4)
    with pytest.raises(ValueError, match="true volume"):
        cl.volume_error(measure([cell_contour(5.0)], 1.0))


def test_volume_error_summary_regions():
    x = np.array([-40, 0, 40, 150, 250, 280, 320, 360.0])
    err = np.array([0.0, -0.2, -0.05, 0.001, -0.004, 0.003, 0.15, 0.26])
    v0 = 100.0
    m = pd.DataFrame({"x_um": x, "volume_rot": v0 * (1 + err), "volume_um3": v0,
                      "volume_change": 1e-4})
    rec = types.SimpleNamespace(run_id="r", status="done", measures=m,
                                parameters={"scene": "inflow", "radius_um": 5.0})
    s = cl.volume_error_summary([rec]).iloc[0]
    assert s["inflow_min"] == pytest.approx(-0.2)
    assert s["outflow_max"] == pytest.approx(0.26)
    assert s["stationary_max_abs"] == pytest.approx(0.004)
    assert s["volume_change_max_abs"] == pytest.approx(1e-4)


def test_closed_loop_on_a_stored_run(tmp_path, passage):
    """The path simulated runs take: a store record → Passage (interpolated) → the loop."""
    from rtdc_analysis import store

    m = passage.measures()
    rec = store.RunRecord(run_id="sim1", runner="simulate", measures=m,
                          contours=passage.contours_um,
                          parameters={"scene": "inflow", "radius_um": 5.0,
                                      "emodulus_pa": 1500.0, "viscosity_pa_s": 1500.0 * TAU})
    path = store.write_run_file(tmp_path / "sim1.h5", rec)
    out = cl.run_closed_loop(source="store", store=str(path), run_id="sim1", n_cells=6,
                             frame_rate_hz=10_000.0, lut=None)
    assert out["summary"]["truth_tau_s"] == pytest.approx(TAU)
    assert out["summary"]["link_n_tracks"] == 6
    i2 = out["measures"].set_index("measure").loc["inert_ratio_sq"]
    # interpolating the 400 stored states keeps the imaging-free fit exact
    assert i2["tau_truth_contours_rel_error"] == pytest.approx(0, abs=0.01)
    with pytest.raises(ValueError, match="needs store"):
        cl.run_closed_loop(source="store")


# ----------------------------------------------------------------------------
# simulated passages in a store: selection, E_a of the stationary contours
# ----------------------------------------------------------------------------
def _dclab_emodulus_pa(area_um, deform):
    dclab_emod = pytest.importorskip("dclab.features.emodulus")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return 1e3 * float(dclab_emod.get_emodulus(
            area_um=np.array([area_um]), deform=np.array([deform]), medium=6.0,
            channel_width=20.0, flow_rate=0.04, px_um=0, temperature=None,
            lut_data="HE-2D-FEM-22")[0])


def test_stationary_emodulus_agrees_with_dclab(passage, lut):
    m = passage.measures()
    e, area, deform = cl.stationary_emodulus(m, lut)
    x = m["x_um"].to_numpy()
    lo, hi = cl.SIM_STATIONARY_X_UM
    sel = (x >= lo) & (x <= hi)
    assert area == pytest.approx(m["area_um"][sel].mean())
    assert deform == pytest.approx(m["deform"][sel].mean())
    assert e == pytest.approx(_dclab_emodulus_pa(area, deform), rel=2e-3)
    # our own table (made by the simulator) agrees with the COMSOL one within a few per cent
    ours = cl.stationary_emodulus(m, cl.our_lut())[0]
    assert ours == pytest.approx(e, rel=0.03)
    assert np.isnan(cl.stationary_emodulus(m, lut, stationary_x_um=(900.0, 950.0))[0])
    with pytest.raises(ValueError, match="deform"):
        cl.stationary_emodulus(m.drop(columns="deform"), lut)


def _store_of(tmp_path, passage, params_list):
    from rtdc_analysis import store

    m = passage.measures()
    recs = [store.RunRecord(run_id=f"run{i}", runner="simulate", measures=m,
                            contours=passage.contours_um, parameters=p)
            for i, p in enumerate(params_list)]
    return store.write_store(tmp_path / "store.h5", recs)


def test_select_record_by_parameters(tmp_path, passage):
    base = {"scene": "inflow", "radius_um": 5.0, "emodulus_pa": 1500.0}
    path = _store_of(tmp_path, passage, [{**base, "viscosity_pa_s": 0.3},
                                         {**base, "viscosity_pa_s": 0.6},
                                         {**base, "scene": "outflow", "viscosity_pa_s": 0.3}])
    assert cl.select_record(path, viscosity_pa_s=0.3).run_id == "run0"
    assert cl.select_record(path, scene="outflow", viscosity_pa_s=0.3).run_id == "run2"
    assert cl.select_record(path, run_id="run1").parameters["viscosity_pa_s"] == 0.6
    with pytest.raises(ValueError, match="2 finished inflow runs"):
        cl.select_record(path, radius_um=5.0)
    with pytest.raises(ValueError, match="0 finished inflow runs.*0.45"):
        cl.select_record(path, viscosity_pa_s=0.45)
    # the runner finds the run by its physical parameters and keeps its truth
    out = cl.run_closed_loop(source="store", store=str(path), viscosity_pa_s=0.6, n_cells=3,
                             frame_rate_hz=4000.0, lut=None)
    assert out["summary"]["truth_viscosity_pa_s"] == 0.6
    assert out["summary"]["truth_source_run_id"] == "run1"


def test_viscosity_rows_with_a_lut_and_the_refit_on_looked_up_moduli(passage, lut):
    m = passage.measures()
    recs = [types.SimpleNamespace(run_id=f"r{k}", status="done", measures=m, parameters={
        "scene": "inflow", "radius_um": 5.0, "emodulus_pa": 1500.0, "viscosity_pa_s": eta})
        for k, eta in enumerate([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])]
    rows = cl.viscosity_rows(recs, lut=lut)
    e_ref = _dclab_emodulus_pa(*cl.stationary_emodulus(m, lut)[1:])
    np.testing.assert_allclose(rows["emodulus_a_pa"], e_ref, rtol=2e-3)
    np.testing.assert_allclose(rows["eta_a_lut_pa_s"], rows["emodulus_a_pa"] * rows["tau_a_s"])
    # the same curve for every η: η_a carries no information, the fit says so (R² = 0)
    corr, _ = cl.refit_correction(rows, eta_a_column="eta_a_lut_pa_s",
                                  emodulus_column="emodulus_a_pa")
    assert corr.r2 == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="lack 'nope'"):
        cl.refit_correction(rows, eta_a_column="nope")
    with pytest.raises(ValueError, match="no look-up table"):
        cl.viscosity_rows(recs, lut="none")


def test_refit_can_drop_fits_whose_tau_ran_to_the_search_bound():
    rng = np.random.default_rng(5)
    n = 30
    r = rng.choice([3.0, 5.0, 7.0], n)
    e = rng.choice([1000.0, 1500.0, 3000.0], n)
    eta_a = rng.uniform(0.05, 1.0, n)
    eta = -5e-3 * r - 2e-5 * e + 1.1 * eta_a + 0.01
    rows = pd.DataFrame({"measure": "inert_ratio_sq", "radius_um": r, "emodulus_pa": e,
                         "eta_a_pa_s": eta_a, "eta_true_pa_s": eta, "identified": True,
                         "reason": ""})
    # a fast cell relaxed before the window: τ at the search bound, η_a meaningless
    runaway = pd.DataFrame({"measure": ["inert_ratio_sq"], "radius_um": [5.0],
                            "emodulus_pa": [3000.0], "eta_a_pa_s": [80.0],
                            "eta_true_pa_s": [0.0625], "identified": [False],
                            "reason": ["τ at the edge of the search range; …"]})
    both = pd.concat([rows, runaway], ignore_index=True)
    assert cl.refit_correction(both)[0].r2 < 0.5
    corr = cl.refit_correction(both, drop_at_bound=True)[0]
    assert corr.n_samples == n and corr.r2 > 0.999
    assert corr.coef_eta_a == pytest.approx(1.1, rel=1e-6)
    # a fit the data do not bound (seen at r = 7 µm, 3 kPa, 0.0625 Pa s: η_a 4.3 Pa s), not at the bound
    open_ci = runaway.assign(eta_a_pa_s=4.3, reason="τ = 0.00143 s is longer than 0.5 of the fit window; the "
                             "confidence interval of τ is open (the data do not bound τ)")
    three = pd.concat([rows, runaway, open_ci], ignore_index=True)
    assert cl.refit_correction(three, drop_at_bound=True)[0].n_samples == n + 1
    corr = cl.refit_correction(three, drop_at_bound=True, drop_unbounded=True)[0]
    assert corr.n_samples == n and corr.coef_eta_a == pytest.approx(1.1, rel=1e-6)
