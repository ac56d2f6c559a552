"""``rtdc-analysis demo`` end to end: files, numbers against the truth, time, no side effects."""
from __future__ import annotations

import shlex
import time

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis.cli import main

EXPECTED = {"cells.csv", "events.csv", "area_deform.png", "curves.png", "viscosity.png",
            "frame.png", "summary.txt"}


def test_demo_end_to_end(tmp_path, monkeypatch, capsys):
    """The idealised cells (--cells analytic): τ = η/E holds exactly for their shapes."""
    pytest.importorskip("dclab")  # the LUT comes from dclab in this environment
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    out = tmp_path / "report"
    # every figure of the demo in the house style (plots.audit)
    from rtdc_analysis import plots
    from rtdc_analysis import report as demo_report

    audits, make = {}, demo_report.demo_figures

    def audited(*a, **kw):
        for name, fig in make(*a, **kw):
            audits[name] = plots.audit(fig)
            yield name, fig

    monkeypatch.setattr(demo_report, "demo_figures", audited)
    t0 = time.process_time()  # CPU: wall time on a shared machine is mostly waiting
    assert main(["demo", "-o", str(out), "--cells", "analytic"]) == 0
    assert set(audits) == {n for n in EXPECTED if n.endswith(".png")}
    assert all(v == [] for v in audits.values()), audits
    seconds = time.process_time() - t0
    assert seconds < 120, f"the demo took {seconds:.0f} CPU s (budget: 2 minutes)"
    assert list(cwd.iterdir()) == []  # writes only into the report folder
    assert {p.name for p in out.iterdir()} == EXPECTED
    printed = capsys.readouterr().out
    assert "rtdc-analysis demo" in printed and "HE-2D-FEM-22" in printed
    summary_txt = (out / "summary.txt").read_text()
    summary, provenance = summary_txt.split("\nmade by: ")
    assert summary.strip() in printed
    assert provenance.startswith(f"rtdc-analysis demo -o {shlex.quote(str(out))} --cells analytic\nwith: python ")
    assert "scikit-fem" in provenance and "numpy" in provenance

    cells = pd.read_csv(out / "cells.csv")
    assert len(cells) == 24  # every cell found and tracked once
    assert (cells["n_events"] >= 15).all()
    # E_a against the modulus the cells were built with (shapes on dclab's isolines):
    # pixel contours read the area a few per cent low, so E_a is a few per cent low
    e_err = (cells["emodulus_pa"] - cells["emodulus_true_pa"]) / cells["emodulus_true_pa"]
    assert -0.12 < e_err.median() < 0.02
    # stiff cells deform little (D ≈ 0.008), where the isoelastic lines crowd: a small
    # error in D is a large one in E
    soft = cells["emodulus_true_pa"] < 2000
    assert e_err[soft].abs().max() < 0.15 and e_err[~soft].abs().max() < 0.3
    # τ = 67 µs has relaxed before the fit window starts (50 µm after the inlet ≈ 5 τ):
    # never identified, always flagged
    short = cells[np.isclose(cells["tau_true_s"], 0.2 / 3000)]
    assert len(short) == 4 and not short["tau_i2_identified"].any()
    assert (short["flags"].str.len() > 0).all()
    ok = cells[cells["tau_i2_identified"]]
    assert len(ok) >= 8
    tau_err = (ok["tau_i2_s"] - ok["tau_true_s"]) / ok["tau_true_s"]
    assert tau_err.abs().median() < 0.5
    # η_a is E_a·τ of the same row
    np.testing.assert_allclose(ok["eta_a_pa_s"], ok["emodulus_pa"] * ok["tau_i2_s"], rtol=1e-9)
    events = pd.read_csv(out / "events.csv")
    assert set(events["track_id"]) == set(cells["track_id"])


def test_demo_without_a_lookup_table(tmp_path, monkeypatch):
    from rtdc_analysis import closedloop
    from rtdc_analysis.report import run_demo

    monkeypatch.setattr(closedloop, "default_lut", lambda: (None, "no look-up table here"))
    rep = run_demo(tmp_path / "r", copies=1, source="analytic", log=None)
    assert len(rep.cells) == 12
    assert rep.cells["emodulus_pa"].isna().all()
    assert rep.cells["tau_i2_s"].notna().all()
    assert "no look-up table here" in rep.summary
    assert (tmp_path / "r" / "area_deform.png").exists()
    assert not (tmp_path / "r" / "viscosity.png").exists()


def test_demo_refuses_a_file_as_folder(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["demo", "-o", str(f)]) == 2


def _kv_fit_scipy(t, y):
    """Independent Kelvin–Voigt fit (scipy curve_fit) of ε1 + ε2·exp(−t/τ)."""
    from scipy.optimize import curve_fit

    def f(t, e1, e2, tau):
        return e1 + e2 * np.exp(-t / tau)

    p, _ = curve_fit(f, t, y, p0=(y[-1], y[0] - y[-1], (t[-1] - t[0]) / 3), maxfev=20000)
    return p[2]


def test_demo_from_the_bundled_simulations(tmp_path, monkeypatch, capsys):
    """The default demo: cells rendered from the simulated passages bundled with the package.

    References computed here, independently of the code under test: a scipy
    Kelvin–Voigt fit of each bundled (camera-free) I² curve, and dclab's
    look-up of each bundled stationary shape.
    """
    dclab_emod = pytest.importorskip("dclab.features.emodulus")
    from rtdc_analysis import refcurves

    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    out = tmp_path / "report"
    t0 = time.process_time()  # CPU: wall time on a shared machine is mostly waiting
    assert main(["demo", "-o", str(out)]) == 0
    seconds = time.process_time() - t0
    assert seconds < 120, f"the demo took {seconds:.0f} CPU s (budget: 2 minutes)"
    assert list(cwd.iterdir()) == []
    assert {p.name for p in out.iterdir()} == EXPECTED
    printed = capsys.readouterr().out
    assert "simulated passages bundled with the package" in printed
    cells = pd.read_csv(out / "cells.csv")
    kinds = len(refcurves.REFERENCE_SET)
    assert len(cells) == 5 * kinds and (cells["n_events"] >= 15).all()

    ref = {}
    for rec in refcurves.reference_store().records():
        p, m = rec.parameters, rec.measures
        x = m["x_um"].to_numpy()
        t = m["time_s"].to_numpy()
        t_in = np.interp(0.0, x, t)
        win = (x >= 50) & (x <= 280)  # closedloop.SIM_FIT_WINDOW_X_UM (outlet felt beyond)
        tau = _kv_fit_scipy(t[win] - t_in, m["inert_ratio_raw"].to_numpy()[win] ** 2)
        stat = (x >= 230) & (x <= 270)
        with np.errstate(all="ignore"):
            e = 1e3 * float(dclab_emod.get_emodulus(
                area_um=np.array([m["area_um"][stat].mean()]),
                deform=np.array([m["deform"][stat].mean()]), medium=6.0, channel_width=20.0,
                flow_rate=0.04, px_um=0, temperature=None, lut_data="HE-2D-FEM-22")[0])
        ref[(p["emodulus_pa"], p["viscosity_pa_s"])] = (tau, e)
    key = list(zip(cells["emodulus_true_pa"], cells["eta_true_pa_s"]))
    tau_ref = np.array([ref[k][0] for k in key])
    e_ref = np.array([ref[k][1] for k in key])
    # the demo's camera-free τ is the same fit as scipy's on the same curve
    np.testing.assert_allclose(cells["tau_curve_s"], tau_ref, rtol=0.02)
    # through the camera: identified cells recover the curve's τ, median within 25 %
    ok = cells["tau_i2_identified"].astype(bool).to_numpy()
    assert ok.sum() >= 10
    cam_err = cells["tau_i2_s"].to_numpy()[ok] / tau_ref[ok] - 1
    assert abs(np.median(cam_err)) < 0.25
    # E_a through the camera against dclab on the true stationary shape: pixel contours
    # read the area low, so a few per cent low
    e_err = cells["emodulus_pa"].to_numpy() / e_ref - 1
    assert -0.15 < np.nanmedian(e_err) < 0.05
    np.testing.assert_allclose(cells["eta_a_pa_s"][ok], (cells["emodulus_pa"] * cells["tau_i2_s"])[ok],
                               rtol=1e-9)
    _check_summary_errors((out / "summary.txt").read_text(), cells)
    # the demo as one self-contained HTML page, opened in a real browser
    from conftest import check_in_browser

    html = tmp_path / "demo.html"
    assert main(["report", str(out), "-o", str(html)]) == 0
    text = html.read_text(encoding="utf-8")
    assert text.count('src="data:image/png;base64,') == 4 and "<script" not in text
    assert "HE-2D-FEM-22" in text and "per kind of cell" in text
    check_in_browser(html, tmp_path, min_images=4)


def _check_summary_errors(summary: str, cells: pd.DataFrame) -> None:
    """The summary states each error overall and per kind of cell, in words that follow the
    sign (issue 18: '+0.7 %' beside 'areas read low')."""
    import re

    signed = re.findall(r"([+-]\d+(?:\.\d+)?) % \((reads high|reads low|too long|too short)\)",
                        summary)
    assert len(signed) >= 4
    for value, word in signed:
        assert (float(value) > 0) == (word in ("reads high", "too long")), (value, word)
    assert "read low" not in summary.replace("reads low", "")
    # E_a: the per-kind range in the summary is that of the per-kind medians of cells.csv
    err = cells["emodulus_pa"] / cells["emodulus_true_pa"] - 1
    per_kind = err.groupby([cells["radius_true_um"], cells["emodulus_true_pa"],
                            cells["eta_true_pa_s"]]).median()
    line = [ln for ln in summary.splitlines() if "Young's modulus E_a" in ln][0]
    assert (f"per kind of cell from {100 * per_kind.min():+.1f} % to "
            f"{100 * per_kind.max():+.1f} %") in line
    overall = float(re.search(r"all cells ([+-][\d.]+) %", line)[1])
    assert overall == pytest.approx(100 * err.median(), abs=0.051)
    # the table has an error column per kind for E_a, η_a and η_corr
    header = [ln for ln in summary.splitlines() if "E_a err" in ln][0]
    assert "η_a err" in header and "η_corr err" in header


def test_bundled_demo_without_a_lookup_table(tmp_path, monkeypatch):
    from rtdc_analysis import closedloop
    from rtdc_analysis.report import run_demo

    monkeypatch.setattr(closedloop, "default_lut", lambda: (None, "no look-up table here"))
    rep = run_demo(tmp_path / "r", copies=1, source="bundled", log=None)
    assert len(rep.cells) == 5
    assert rep.cells["emodulus_pa"].isna().all() and rep.cells["tau_curve_s"].notna().all()
    assert "no look-up table here" in rep.summary
