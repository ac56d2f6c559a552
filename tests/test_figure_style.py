"""The house style of every figure (plots.audit) and the findings of issue 18 on the figures."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from rtdc_analysis import plots, relax


# ----------------------------------------------------------------------------
# the audit itself finds what breaks the style
# ----------------------------------------------------------------------------
def test_audit_finds_each_kind_of_problem():
    fig, axes = plots.new_figure(1, 3, squeeze=False)
    a, b, c = axes[0]
    a.plot([0, 1, 2], [0, 1, 5], color=plots.color(0), label="data")
    a.set_xlabel("x [px]")
    a.set_ylabel("deformation")
    a.set_ylim(0, 2)          # clips the point at y = 5
    a.legend()
    b.set_xlabel("x [µm]")    # nothing drawn: an empty panel
    b.set_ylabel("y [µm]")
    c.plot([0, 1], [0, 1], color="tab:red")  # not in the palette, not named
    c.set_xlabel("E [Pa]")
    c.set_ylabel("Young's modulus E [Pa]")
    problems = "\n".join(plots.audit(fig))
    assert "in pixels" in problems
    assert "'deformation' has no unit" in problems
    assert "1 of 3 data points outside the axes" in problems
    assert "empty panel" in problems
    assert "not in the palette" in problems
    assert "moduli in kPa" in problems


def test_audit_accepts_a_figure_in_the_style():
    fig, ax = plots.new_figure()
    ax.plot([0, 1, 2], [0, 1, 2], "o", color=plots.color(1), label="cells")
    plots.reference_lines(ax, (0.0, 2.0))
    ax.set_xlabel("x [µm]")
    ax.set_ylabel("D [1]")
    plots.legend_outside(ax)
    assert plots.audit(fig) == []
    # a colour that no legend names is found
    ax.plot([0, 1], [1, 1], color=plots.color(2))
    assert any("named in no legend" in p for p in plots.audit(fig))


# ----------------------------------------------------------------------------
# the per-track fit figure of `rtdc-analysis fit`
# ----------------------------------------------------------------------------
def _tracks(n_tracks, rng, inlet=120.0, velocity=0.05, rate=4000.0):
    rows = []
    for tid in range(n_tracks):
        t0 = rng.uniform(0, 1)
        frames = np.arange(-3, int(400e-6 / velocity * rate) + 4)
        time = t0 + frames / rate
        x = (time - t0) * velocity * 1e6
        tau = 1.5e-3 if tid % 2 else 2e-5    # every other τ too short to identify
        i2 = relax.kelvin_voigt(time - t0, 1.05, 0.2, tau) + rng.normal(0, 0.002, time.size)
        i2[frames < 0] = 1.0 + 0.6 * rng.random((frames < 0).sum())   # the inlet peak
        rows.append(pd.DataFrame({"track_id": tid, "time": time, "frame": frames,
                                  "pos_x": x + inlet, "inert_ratio_raw": np.sqrt(i2)}))
    return pd.concat(rows, ignore_index=True)


def test_fit_figure_says_what_it_leaves_out_and_clips_nothing():
    rng = np.random.default_rng(3)
    ev = _tracks(25, rng)
    res = relax.fit_tracks(ev, inlet_x_um=120.0)
    fig = plots.track_fits_grid(ev, res, inlet_x_um=120.0, window_x_um=(50.0, 300.0))
    assert plots.audit(fig) == []
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert len(panels) == 16
    assert "16 of 25 tracks with sightings shown" in fig._supxlabel.get_text()
    # every sighting (the inlet peak included) lies inside its panel's y-limits
    for ax in panels:
        lo, hi = ax.get_ylim()
        for ln in ax.lines:
            y = np.asarray(ln.get_ydata(), float)
            assert ((y >= lo) & (y <= hi)).all()
    # identified fits solid, unidentified dotted: both kinds are here and differ
    styles = {}
    for ax in panels:
        ident = "not identified" not in ax.get_title()
        fits = [ln for ln in ax.lines if len(ln.get_xdata()) == 200]
        for ln in fits:
            styles.setdefault(ident, set()).add(str(ln.get_linestyle()))
    assert styles[True] and styles[False] and not styles[True] & styles[False]
    # the legend names the colours of the points and the fit lines
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any("fit window" in lb for lb in labels)
    assert any("not identified" in lb for lb in labels)


def test_fit_figure_has_no_empty_panels():
    rng = np.random.default_rng(4)
    ev = _tracks(3, rng)
    res = relax.fit_tracks(ev, inlet_x_um=120.0)
    fig = plots.track_fits_grid(ev, res, inlet_x_um=120.0)
    assert len(fig.axes) == 3 and plots.audit(fig) == []
    # a recording whose tracks have no usable sightings: no figure rather than empty panels
    empty = ev.assign(inert_ratio_raw=np.nan)
    assert plots.track_fits_grid(empty, res, inlet_x_um=120.0) is None


def test_fit_command_without_drawable_tracks_writes_no_figure(tmp_path):
    from rtdc_analysis.cli.fit import plot_fits

    rng = np.random.default_rng(5)
    ev = _tracks(2, rng)
    res = relax.fit_tracks(ev, inlet_x_um=120.0)
    path = tmp_path / "f.png"
    assert plot_fits(ev.assign(inert_ratio_raw=np.nan), res, path, inlet_x_um=120.0,
                     measure="inert_ratio_sq", window_x_um=(50.0, 300.0)) is None
    assert not path.exists()
    assert plot_fits(ev, res, path, inlet_x_um=120.0, measure="inert_ratio_sq",
                     window_x_um=(50.0, 300.0)) is not None
    assert path.read_bytes()[:4] == b"\x89PNG"


# ----------------------------------------------------------------------------
# curves, viscosity, Fig. 3.12
# ----------------------------------------------------------------------------
def test_curves_name_each_colour_with_its_cell_and_shade_only_fitted_panels():
    rng = np.random.default_rng(6)
    ev = _tracks(10, rng)
    ev["deform"] = 0.01 + 0.001 * rng.random(len(ev))
    res = relax.fit_tracks(ev, inlet_x_um=120.0)
    res["emodulus_pa"] = 1500.0
    res["eta_a_pa_s"] = res["tau_s"] * 1500.0
    fig = plots.curves_with_fits(ev, inlet_x_um=120.0, fits={"inert_ratio_sq": res},
                                 window_x_um=(50.0, 300.0), max_tracks=8)
    assert plots.audit(fig) == []
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    cells = [lb for lb in labels if lb.startswith("cell ")]
    assert len(cells) == 8
    assert all("E_a 1.50 kPa" in lb for lb in cells)
    assert any("η_a" in lb for lb in cells) and any("τ not identified" in lb for lb in cells)
    assert "8 of 10 cells shown" in fig._supxlabel.get_text()
    d_ax, i2_ax = fig.axes[:2]
    assert not d_ax.patches and i2_ax.patches   # the fit window only where there are fits


def test_viscosity_chart_shows_eta_corr_and_open_markers_for_unidentified():
    rows = pd.DataFrame({"measure": ["inert_ratio_sq"] * 3 + ["deform_odd"] * 3,
                         "eta_true_pa_s": [0.1, 0.3, 1.0] * 2,
                         "eta_a_pa_s": [0.11, 0.28, 0.9, 0.05, 0.1, 0.2],
                         "eta_corr_pa_s": [0.1, 0.31, -0.2, np.nan, np.nan, np.nan],
                         "identified": [True, True, False, True, True, True]})
    fig = plots.viscosity_chart(rows)
    assert plots.audit(fig) == []
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any(lb.startswith("η_corr") for lb in labels)
    assert "η_a from I², τ not identified" in labels
    assert "1 η_corr ≤ 0 not shown" in fig._supxlabel.get_text()


def _fig312_rows(radii=(5.0,), moduli=(1000.0, 1500.0, 3000.0)):
    rows = []
    for r in radii:
        for e in moduli:
            for eta in (0.0625, 0.25, 1.0):
                for m in ("inert_ratio_sq", "deform_even", "deform_odd"):
                    rows.append({"measure": m, "radius_um": r, "emodulus_pa": e,
                                 "eta_true_pa_s": eta, "eta_a_pa_s": 1.2 * eta,
                                 "identified": eta < 1.0})
    return pd.DataFrame(rows)


def test_fig312_leaves_out_a_panel_of_one_radius_and_says_so():
    fig = plots.viscosity_panels(_fig312_rows())
    assert len(fig.axes) == 2
    assert "no panel over r: the runs hold one r (5 µm)" in fig._supxlabel.get_text()
    assert plots.audit(fig) == []
    # unidentified fits are open markers, identified ones filled
    for ax in fig.axes:
        for ln in ax.lines:
            if ln.get_gid() == plots.REFERENCE_GID or ln.get_marker() in ("None", None, ""):
                continue
            ident = np.asarray(ln.get_xdata()).max() < 0.5
            assert (ln.get_markerfacecolor() == "none") != ident
    fig = plots.viscosity_panels(_fig312_rows(radii=(4.0, 5.0, 6.0)))
    assert len(fig.axes) == 3 and plots.audit(fig) == []


def test_relaxation_fits_chart_in_the_style():
    from rtdc_analysis import closedloop

    curves, fits = {}, {}
    for eta in (0.1, 0.3):
        p = closedloop.kelvin_voigt_passage(5.0, eta / 1500.0, eps1=1.3, n_states=120)
        m = p.measures()
        curves[f"η = {eta:g} Pa s"] = m
        fits[f"η = {eta:g} Pa s"] = closedloop.fit_passage_curves(m, window_x_um=(50.0, 280.0))
    fig = plots.relaxation_fits_chart(curves, fits, window_x_um=(50.0, 280.0))
    assert plots.audit(fig) == []
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "η = 0.1 Pa s" in labels and "η = 0.3 Pa s" in labels


@pytest.mark.parametrize("lut_name", [None, "ours"])
def test_area_deform_draws_only_labelled_lines(lut_name):
    rng = np.random.default_rng(7)
    ev = pd.DataFrame({"area_um": rng.uniform(74, 76, 50), "deform": rng.uniform(0.006, 0.026, 50),
                       "emodulus_pa": rng.uniform(1000, 3000, 50)})
    lut = None
    if lut_name:
        from importlib import resources

        from rtdc_analysis.io.lut import read_lut

        lut = read_lut(resources.files("rtdc_analysis") / "data" / "lut_RA-HE-2D-FEM.txt")
    fig = plots.area_deform_scatter(ev, lut, color="emodulus_pa" if lut is not None else None)
    ax = fig.axes[0]
    assert plots.audit(fig) == []
    lines = [c for c in ax.collections if c.get_gid() == plots.REFERENCE_GID]
    kpa_labels = [t for t in ax.texts if t.get_text().endswith(" kPa")]
    assert len(lines) == len(kpa_labels)
    if lut is not None:
        assert len(lines) >= 2


def test_sweep_charts_in_the_style():
    """The charts of `rtdc-analysis charts`: palette colours, kPa moduli, named colours,
    reference lines that are not mistaken for data."""
    from rtdc_analysis.synth import cell_contour

    rng = np.random.default_rng(1)
    tab = pd.DataFrame({"frame_rate_hz": np.repeat([2000, 4000, 10000], 5),
                        "err_a": rng.normal(0.1, 0.05, 15), "err_b": rng.normal(-0.2, 0.1, 15),
                        "seconds": rng.uniform(5, 10, 15)})
    figs = {"error_cost": plots.error_cost_chart(
        tab, "frame_rate_hz", {"err_a": "I²", "err_b": "D_odd"}, cost="seconds", logx=True,
        xlabel="frame rate [Hz]")}
    runs = pd.DataFrame({"radius_um": [3, 3, 5, 5, 7, 7], "emodulus_pa": [1e3, 3e3] * 3,
                         "status": ["done", "done", "failed", "done", "failed", "done"],
                         "reason": ["", "", "ConvergenceError: x", "", "NotImplementedError: y",
                                    ""]})
    runs["category"] = runs.apply(plots.stability_category, axis=1)
    figs["stability"] = plots.stability_map(runs, "radius_um", "emodulus_pa",
                                            xlabel="cell radius r [µm]",
                                            ylabel="Young's modulus E [Pa]")
    assert figs["stability"].axes[0].get_ylabel() == "Young's modulus E [kPa]"
    y = np.concatenate([c.get_offsets()[:, 1] for c in figs["stability"].axes[0].collections])
    assert set(np.round(y, 6)) == {1.0, 3.0}
    x = np.linspace(-50, 350, 30)
    figs["volume"] = plots.volume_error_chart({"r = 5 µm": pd.DataFrame(
        {"x_um": x, "volume_error": 0.1 * np.sin(x / 60), "volume_change": 1e-3})})
    curves = pd.DataFrame({"run_id": np.repeat(["a", "b"], 30), "x_um": np.tile(x, 2),
                           "deform": np.r_[np.full(30, 0.01), np.full(30, 0.02)],
                           "viscosity_pa_s": np.repeat([0.1, 0.5], 30), "radius_um": 5.0})
    figs["measure_curves"] = plots.measure_curves(curves, "deform")
    labels = [t.get_text() for t in figs["measure_curves"].legends[0].get_texts()]
    assert "η = 0.1 Pa s" in labels and "η = 0.5 Pa s" in labels
    conts = [cell_contour(5.0, centre_um=(xi, 0)) for xi in x]
    figs["snapshots"] = plots.contour_snapshots(conts, x, at_x_um=(0, 150, 300))
    assert {k: plots.audit(f) for k, f in figs.items()} == {k: [] for k in figs}
