"""``rtdc-analysis demo`` end to end: files, numbers against the truth, time, no side effects."""
from __future__ import annotations

import time

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis.cli import main

EXPECTED = {"cells.csv", "events.csv", "area_deform.png", "curves.png", "viscosity.png",
            "frame.png", "summary.txt"}


def test_demo_end_to_end(tmp_path, monkeypatch, capsys):
    pytest.importorskip("dclab")  # the LUT comes from dclab in this environment
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    out = tmp_path / "report"
    t0 = time.perf_counter()
    assert main(["demo", "-o", str(out)]) == 0
    seconds = time.perf_counter() - t0
    assert seconds < 120, f"the demo took {seconds:.0f} s (budget: 2 minutes)"
    assert list(cwd.iterdir()) == []  # writes only into the report folder
    assert {p.name for p in out.iterdir()} == EXPECTED
    printed = capsys.readouterr().out
    assert "rtdc-analysis demo" in printed and "HE-2D-FEM-22" in printed
    assert (out / "summary.txt").read_text().strip() in printed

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
    rep = run_demo(tmp_path / "r", copies=1, log=None)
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
