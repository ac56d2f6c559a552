"""Figures: the isoelastic lines are checked against dclab's look-up; charts draw what they get."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import plots


@pytest.fixture(scope="module")
def lut():
    from rtdc_analysis.io.lut import read_lut

    pytest.importorskip("dclab")
    return read_lut("HE-2D-FEM-22")


def _dclab_kpa(area, deform, **kw):
    from dclab.features.emodulus import get_emodulus

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return get_emodulus(area_um=area, deform=deform, lut_data="HE-2D-FEM-22",
                            temperature=None, **kw)


@pytest.mark.parametrize("conditions", [
    dict(),
    dict(channel_width_um=30.0, flow_rate_ul_s=0.16, viscosity_mpa_s=4.5, pixel_size_um=0.34),
])
def test_isoelastic_lines_have_their_modulus_in_dclab(lut, conditions):
    levels = (1.0, 1.5, 3.0)
    segs = plots.isoelastic_segments(lut, levels, **conditions)
    w = conditions.get("channel_width_um", 20.0)
    kw = dict(medium=conditions.get("viscosity_mpa_s", 6.0), channel_width=w,
              flow_rate=conditions.get("flow_rate_ul_s", 0.04),
              px_um=conditions.get("pixel_size_um", 0))
    for level in levels:
        pts = segs[level].reshape(-1, 2)
        assert len(pts) > 20
        # points on the table's hull edge may fall outside dclab's hull by rounding
        inner = pts[::7]
        e = _dclab_kpa(inner[:, 0], inner[:, 1], **kw)
        ok = np.isfinite(e)
        assert ok.mean() > 0.9
        np.testing.assert_allclose(e[ok], level, rtol=1e-6)


def test_isolines_match_the_reference_deformations(lut):
    # reference notes: HE-2D-FEM-22 at the undeformed area πr², E = 1.0 / 1.5 / 3.0 kPa
    ref = {5.0: (0.0198, 0.0083, 0.0020), 7.0: (0.0498, 0.0212, 0.0051)}
    segs = plots.isoelastic_segments(lut, (1.0, 1.5, 3.0))
    for r, ds in ref.items():
        a0 = math.pi * r * r
        for level, d_ref in zip((1.0, 1.5, 3.0), ds):
            s = segs[level]
            # the segment that spans A = πr²: interpolate D there
            lo, hi = s[:, :, 0].min(axis=1), s[:, :, 0].max(axis=1)
            k = np.flatnonzero((lo <= a0) & (hi >= a0))[0]
            (a1, d1), (a2, d2) = s[k]
            d = d1 + (a0 - a1) * (d2 - d1) / (a2 - a1)
            # the notes give the moduli as "E ≈": a few per cent
            assert d == pytest.approx(d_ref, rel=0.03, abs=2e-4)


def test_scaling_needs_a_viscosity(lut):
    with pytest.raises(ValueError, match="viscosity_mpa_s"):
        plots.isoelastic_segments(lut, (1.0,), channel_width_um=30.0)


def test_area_deform_scatter(lut):
    rng = np.random.default_rng(0)
    ev = pd.DataFrame({"area_um": rng.uniform(60, 120, 40), "deform": rng.uniform(0.005, 0.03, 40),
                       "emodulus_pa": rng.uniform(1000, 3000, 40)})
    fig = plots.area_deform_scatter(ev, lut, color="emodulus_pa")
    ax = fig.axes[0]
    assert ax.get_xlabel() == "area [µm²]" and "deformation" in ax.get_ylabel()
    assert plots.audit(fig) == []
    # each isoelastic line is labelled in kPa where it leaves the plot
    labels = {t.get_text() for t in ax.texts}
    assert {"1.5 kPa", "3 kPa"} <= labels
    assert ax.collections[0].get_offsets().shape == (40, 2)
    # the y axis frames the data: no empty upper half
    top = ax.get_ylim()[1]
    assert ev["deform"].max() <= top <= 1.3 * ev["deform"].max()
    # the colour bar is in kPa, like the labels of the lines
    cbar = [a for a in fig.axes if a is not ax][0]
    assert "[kPa]" in cbar.get_ylabel()
    lo, hi = cbar.get_ylim()
    assert lo <= 1.0 and hi >= 3.0
    # only lines that cross the plot are drawn and labelled (no 0.5 kPa off the chart)
    for text in labels:
        level = float(text.split()[0])
        segs = plots.isoelastic_segments(lut, (level,))[level].reshape(-1, 2)
        inside = ((segs[:, 0] >= ax.get_xlim()[0]) & (segs[:, 0] <= ax.get_xlim()[1])
                  & (segs[:, 1] >= 0) & (segs[:, 1] <= top))
        assert inside.any(), text
    fig = plots.area_deform_scatter(ev, None, lut_note="no table")
    assert "no table" in fig._supxlabel.get_text()
    assert plots.audit(fig) == []


def test_curves_with_fits_draws_the_fitted_curve_through_the_data():
    from rtdc_analysis import relax

    v, tau, eps1, eps2 = 0.17, 2e-4, 1.4, 0.3
    x = np.arange(-20, 330, 17.0)
    t = x * 1e-6 / v
    i2 = np.where(x >= 0, eps1 + eps2 * np.exp(-np.maximum(t, 0) / tau), 1.0)
    ev = pd.DataFrame({"track_id": 0, "time": t + 0.01, "pos_x": x + 30.0,
                       "inert_ratio_raw": np.sqrt(i2), "deform": 0.01})
    fits = relax.fit_tracks(ev, inlet_x_um=30.0)
    fig = plots.curves_with_fits(ev, inlet_x_um=30.0, fits={"inert_ratio_sq": fits})
    ax = fig.axes[1]
    line = [ln for ln in ax.lines if ln.get_linestyle() == "-" and len(ln.get_xdata()) == 100][0]
    xs, ys = line.get_xdata(), line.get_ydata()
    np.testing.assert_allclose(ys, eps1 + eps2 * np.exp(-xs * 1e-6 / v / tau), rtol=1e-6)
    assert "[µm]" in ax.get_xlabel()


def test_charts_draw_every_row():
    rng = np.random.default_rng(1)
    tab = pd.DataFrame({"frame_rate_hz": np.repeat([2000, 4000, 10000], 5),
                        "err_a": rng.normal(0.1, 0.05, 15), "err_b": rng.normal(-0.2, 0.1, 15),
                        "seconds": rng.uniform(5, 10, 15)})
    fig = plots.error_cost_chart(tab, "frame_rate_hz", {"err_a": "I²", "err_b": "D_odd"},
                                 cost="seconds", logx=True, xlabel="frame rate [Hz]")
    ax = fig.axes[0]
    med = ax.lines[0].get_ydata()
    expected = tab.groupby("frame_rate_hz")["err_a"].apply(lambda s: np.median(np.abs(s)))
    np.testing.assert_allclose(med, 100 * expected.to_numpy())
    assert ax.get_ylabel() == "relative error [%]"

    runs = pd.DataFrame({"radius_um": [3, 3, 5, 5, 7, 7], "emodulus_pa": [1e3, 3e3] * 3,
                         "status": ["done", "done", "failed", "done", "failed", "done"],
                         "reason": ["", "", "ConvergenceError: x", "", "NotImplementedError: y",
                                    ""]})
    runs["category"] = runs.apply(plots.stability_category, axis=1)
    assert runs["category"].tolist() == ["ok", "ok", "failed", "ok", "not implemented", "ok"]
    fig = plots.stability_map(runs, "radius_um", "emodulus_pa", xlabel="cell radius r [µm]",
                              ylabel="Young's modulus E [Pa]")
    n = sum(len(c.get_offsets()) for c in fig.axes[0].collections)
    assert n == len(runs)

    rows = pd.DataFrame({"measure": ["inert_ratio_sq"] * 3 + ["deform_odd"] * 3,
                         "eta_true_pa_s": [0.1, 0.3, 1.0] * 2,
                         "eta_a_pa_s": [0.11, 0.28, 0.9, 0.05, 0.1, 0.2]})
    fig = plots.viscosity_chart(rows)
    assert "[Pa s]" in fig.axes[0].get_xlabel()

    x = np.linspace(-50, 350, 30)
    ve = {"r = 5 µm": pd.DataFrame({"x_um": x, "volume_error": 0.1 * np.sin(x / 60),
                                    "volume_change": 1e-3})}
    fig = plots.volume_error_chart(ve)
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), 10 * np.sin(x / 60))

    curves = pd.DataFrame({"run_id": np.repeat(["a", "b"], 30), "x_um": np.tile(x, 2),
                           "deform": np.r_[np.full(30, 0.01), np.full(30, 0.02)],
                           "viscosity_pa_s": np.repeat([0.1, 0.5], 30), "radius_um": 5.0})
    fig = plots.measure_curves(curves, "deform")
    assert len([ln for ln in fig.axes[0].lines if len(ln.get_xdata()) == 30]) == 2

    from rtdc_analysis.synth import cell_contour

    conts = [cell_contour(5.0, centre_um=(xi, 0)) for xi in x]
    fig = plots.contour_snapshots(conts, x, at_x_um=(0, 150, 300))
    assert len([ln for ln in fig.axes[0].lines if len(ln.get_xdata()) > 100]) == 3


def _fake_simulation_store(tmp_path):
    """Runs of the 'simulate' runner made from analytic passages (exact Kelvin–Voigt in I²)."""
    from rtdc_analysis import closedloop, store

    files = []
    for r in (5.0, 6.0):
        for e, eps1 in ((1000.0, 1.8), (1500.0, 1.5), (3000.0, 1.2)):
            # the regression needs several true viscosities, not collinear with r, E
            eta = {5.0: 0.2, 6.0: 0.45}[r] * (1 + e / 3000)
            p = closedloop.kelvin_voigt_passage(r, eta / e, eps1=eps1, n_states=120)
            m = p.measures()
            m["volume_um3"] = 4 / 3 * math.pi * r**3
            params = {"scene": "inflow", "radius_um": r, "emodulus_pa": e,
                      "viscosity_pa_s": eta, "geometry": "axisymmetric"}
            rec = store.RunRecord(run_id=f"r{r:g}E{e:g}", parameters=params, runner="simulate",
                                  measures=m, contours=p.contours_um)
            files.append(store.write_run_file(tmp_path / f"{rec.run_id}.h5", rec))
    bad = store.RunRecord(run_id="bad", parameters={"scene": "outflow", "radius_um": 7.0,
                                                    "emodulus_pa": 1000.0,
                                                    "viscosity_pa_s": 0.3},
                          runner="simulate", status="failed",
                          reason="NotImplementedError: scene 'outflow' is not implemented yet")
    files.append(store.write_run_file(tmp_path / "bad.h5", bad))
    return store.collect(files, tmp_path / "sim" / "store.h5")


def test_charts_command_makes_every_figure(tmp_path):
    from rtdc_analysis import sweep
    from rtdc_analysis.cli import main

    sim = _fake_simulation_store(tmp_path)
    cfg = sweep.parse_config({"sweep": {"runner": "closedloop", "name": "cl"},
                              "defaults": {"tau_s": 3e-4, "eps1": 1.4, "n_cells": 3,
                                           "lut": "none"},
                              "grid": [{"frame_rate_hz": [2000.0, 4000.0]}]})
    rep = sweep.run_sweep(cfg, tmp_path / "cl", scheduler="sync", progress=False)
    assert rep.n_done == 2
    out = tmp_path / "charts"
    assert main(["charts", str(sim), str(tmp_path / "cl"), "-o", str(out)]) == 0
    index = (out / "index.md").read_text()
    names = {p.name for p in out.glob("*.png")}
    for must in ("sim_simulation_stability.png", "sim_viscosity_simulated.png",
                 "sim_volume_error.png", "sim_curves_deform_inflow_E1500.png",
                 "sim_fig312a_fits.png", "sim_fig312b_viscosity.png",
                 "cl_closedloop_error_vs_frame_rate_hz_tau0.3ms.png",
                 "cl_closedloop_stability.png"):
        assert must in names and f"`{must}`" in index
    # Fig. 3.12 on exact Kelvin–Voigt curves: η_a = E·τ_a equals the true η
    rows = pd.read_csv(out / "sim_viscosity_simulated.csv")
    i2 = rows[rows["measure"] == "inert_ratio_sq"]
    np.testing.assert_allclose(i2["eta_a_pa_s"], i2["eta_true_pa_s"], rtol=2e-3)
    corr = pd.read_csv(out / "sim_viscosity_correction.csv").set_index("term")
    assert corr.loc["η_a [Pa s]", "paper"] == 1.12
    vol = pd.read_csv(out / "sim_volume_error.csv")
    assert len(vol) == 6 and vol["stationary_max_abs"].notna().all()
    assert main(["charts", str(tmp_path / "nothing"), "-o", str(out)]) == 2
    # a sweep as one self-contained HTML page, opened in a real browser
    from conftest import check_in_browser

    html = tmp_path / "sweep.html"
    assert main(["report", str(tmp_path / "cl"), "-o", str(html)]) == 0
    text = html.read_text(encoding="utf-8")
    assert text.count('src="data:image/png;base64,') >= 2 and "<script" not in text
    check_in_browser(html, tmp_path, min_images=2)


def test_charts_of_the_closed_loop_on_simulated_passages(tmp_path):
    """Closed-loop runs whose passages come from a simulation store: Fig. 3.12b via the camera."""
    from rtdc_analysis import sweep
    from rtdc_analysis.cli import main
    from rtdc_analysis.store import ReferenceStore

    sim = _fake_simulation_store(tmp_path)
    cfg = sweep.parse_config({"sweep": {"runner": "closedloop", "name": "clsim"},
                              "defaults": {"source": "store", "store": str(sim), "n_cells": 4,
                                           "lut": "ours", "frame_rate_hz": 10000.0},
                              "grid": [{"radius_um": 5.0, "emodulus_pa": [1000.0, 1500.0],
                                        "seed": [0, 1]}]})
    rep = sweep.run_sweep(cfg, tmp_path / "clsim", scheduler="sync", progress=False)
    assert rep.n_done == 4
    out = tmp_path / "charts"
    assert main(["charts", str(tmp_path / "clsim"), "-o", str(out)]) == 0
    assert (out / "closedloop_simulated_viscosity.png").exists()
    rows = pd.read_csv(out / "closedloop_simulated_viscosity.csv")
    assert len(rows) == 2 * 3 and (rows["n_seeds"] == 2).all()
    # the medians are those of the runs' own summaries, η_a = (1 + error)·η per seed
    runs = ReferenceStore(tmp_path / "clsim" / "store.h5").runs()
    for (e, m), g in rows.groupby(["emodulus_pa", "measure"]):
        sub = runs[runs["truth_emodulus_pa"] == e]
        per_seed = (1 + sub[f"{m}_eta_a_rel_error"]) * sub["truth_viscosity_pa_s"]
        assert g["eta_a_pa_s"].iloc[0] == pytest.approx(per_seed.median())
        assert g["eta_a_err_low"].iloc[0] <= g["eta_a_pa_s"].iloc[0] <= g["eta_a_err_high"].iloc[0]
