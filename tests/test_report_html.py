"""``rtdc-analysis plot`` and ``rtdc-analysis report``: figures of one result, and the
self-contained HTML page opened in headless Chromium (skipped locally without one; a
failure in CI)."""
from __future__ import annotations

import json
import re
from importlib import resources

import numpy as np
import pandas as pd
import pytest
from conftest import check_in_browser

from rtdc_analysis import plots, relax
from rtdc_analysis.cli import main

LUT = str(resources.files("rtdc_analysis") / "data" / "lut_RA-HE-2D-FEM.txt")


def _assert_self_contained(text: str, n_images: int) -> None:
    assert text.count('src="data:image/png;base64,') >= n_images
    # nothing from the network: no http(s) URL in any src or href, no <link>, no script
    assert not re.search(r'(src|href)\s*=\s*"(https?:)?//', text)
    assert "<link" not in text and "<script" not in text and "@import" not in text


def _tracked(tmp_path, n_tracks=6, inlet=120.0, velocity=0.05, rate=4000.0):
    rng = np.random.default_rng(0)
    rows = []
    for tid in range(n_tracks):
        t0 = rng.uniform(0, 1)
        frames = np.arange(-3, int(400e-6 / velocity * rate) + 4)
        time = t0 + frames / rate
        x = (time - t0) * velocity * 1e6
        tau = 1.5e-3 if tid % 3 else 2e-5
        i2 = relax.kelvin_voigt(time - t0, 1.05, 0.2, tau) + rng.normal(0, 0.002, time.size)
        rows.append(pd.DataFrame({"track_id": tid, "time": time, "frame": frames,
                                  "pos_x": x + inlet, "inert_ratio_raw": np.sqrt(i2),
                                  "area_um": rng.normal(78.0, 0.5, time.size),
                                  "deform": rng.normal(0.013, 0.0005, time.size)}))
    path = tmp_path / "tracks.csv"
    pd.concat(rows, ignore_index=True).to_csv(path, index=False)
    return path


def test_plot_and_report_of_an_analysed_recording(tmp_path):
    tracks = _tracked(tmp_path)
    results = tmp_path / "results.csv"
    assert main(["fit", str(tracks), "-o", str(results), "--inlet-x-um", "120",
                 "--channel-width-um", "20", "--flow-rate-ul-s", "0.04",
                 "--viscosity-mpa-s", "6.0", "--pixel-size-um", "0.34", "--lut", LUT,
                 "--no-figure"]) == 0
    settings = json.loads((tmp_path / "results_settings.json").read_text())
    assert settings["lut"] == LUT and settings["inlet_x_um"] == 120.0
    assert settings["command"].startswith("rtdc-analysis fit ")
    assert "numpy" in settings["versions"]

    assert main(["plot", str(results)]) == 0
    for name in ("area_deform", "curves", "distributions"):
        assert (tmp_path / f"results_{name}.png").read_bytes()[:4] == b"\x89PNG"
    # the figures in the house style
    from rtdc_analysis.cli.plot import load_recording, recording_figures

    ev, res, st = load_recording(results)
    for name, fig in recording_figures(ev, res, st):
        assert plots.audit(fig) == [], name

    html = tmp_path / "report.html"
    assert main(["report", str(results), "-o", str(html)]) == 0
    text = html.read_text(encoding="utf-8")
    _assert_self_contained(text, 3)
    for must in ("lut_RA-HE-2D-FEM.txt", "viscosity model", "rtdc-analysis fit ",
                 "rtdc-analysis report ", "numpy", "tracks.csv", "Per track"):
        assert must in text, must
    check_in_browser(html, tmp_path, min_images=3)
    # no second report over the first without --overwrite
    assert main(["report", str(results), "-o", str(html)]) == 2


def test_plot_without_settings_names_what_it_needs(tmp_path, capsys):
    tracks = _tracked(tmp_path, n_tracks=2)
    ev = pd.read_csv(tracks)
    res = relax.fit_tracks(ev, inlet_x_um=120.0).reset_index()
    res.to_csv(tmp_path / "r.csv", index=False)
    assert main(["plot", str(tmp_path / "r.csv")]) == 2
    assert "--events" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "r.csv"), "--events", str(tracks),
                 "--inlet-x-um", "120"]) == 0
    assert (tmp_path / "r_curves.png").exists()


def _simulation(tmp_path, transient=True):
    from rtdc_analysis import closedloop
    from rtdc_analysis.sim.result import SimulationResult

    p = closedloop.kelvin_voigt_passage(5.0, 3e-4, eps1=1.3, n_states=60)
    m = p.measures()
    contours = list(p.contours_um)
    theta = np.linspace(0, np.pi, 40)
    surface = [pd.DataFrame({"theta_rad": theta, "pressure_pa": 50 * np.cos(theta),
                             "shear_stress_pa": 20 * np.sin(theta)})]
    if transient:
        m["surface_pressure_min_pa"] = -50.0 - m["x_um"].clip(0, 300) / 10
        m["surface_pressure_max_pa"] = 50.0 + m["x_um"].clip(0, 300) / 10
        m["surface_shear_max_pa"] = 20.0 + m["x_um"].clip(0, 300) / 20
        surface = surface * len(m)
    else:
        m, contours = m.iloc[[-1]].reset_index(drop=True), contours[-1:]
    params = {"radius_um": 5.0, "emodulus_pa": 1500.0, "viscosity_pa_s": 0.45,
              "complete": True}
    res = SimulationResult("inflow" if transient else "stationary", params, m, contours,
                           surface=surface)
    path = tmp_path / ("run.h5" if transient else "stat.h5")
    res.save(path)
    return path, res


@pytest.mark.parametrize("transient", [True, False])
def test_plot_and_report_of_a_simulation(tmp_path, transient):
    from rtdc_analysis import resultplots

    path, res = _simulation(tmp_path, transient)
    fig = resultplots.simulation_figure(res, at_x_um=[-40.0, 0.0, 150.0, 900.0])
    assert plots.audit(fig) == []
    if transient:
        labels = [t.get_text() for t in fig.axes[3].get_legend().get_texts()]
        # the stored states nearest to the positions asked for
        xs = [float(lb.split()[2]) for lb in labels]
        assert len(xs) == 3 and abs(xs[0] + 40) <= 7 and abs(xs[1]) <= 7 and abs(xs[2] - 150) <= 7
        assert "no contour at x = 900 µm" in fig._supxlabel.get_text()
    assert main(["plot", str(path), "--at-x-um", "0", "150"]) == 0
    assert path.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    html = tmp_path / "sim.html"
    assert main(["report", str(path), "-o", str(html)]) == 0
    text = html.read_text(encoding="utf-8")
    _assert_self_contained(text, 1)
    assert "viscosity_pa_s" in text and "power law" in text
    if transient:
        check_in_browser(html, tmp_path, min_images=1)
