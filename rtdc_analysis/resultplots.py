"""Figures of one result: a simulation run, or an analysed recording (``rtdc-analysis plot``).

* :func:`simulation_figure` — one :class:`~rtdc_analysis.sim.result.SimulationResult`:
  for a passage D(x), area, inertia ratio, the contour at chosen positions,
  the surface pressure and shear along x; for a stationary cell its contour
  and the surface stresses along the arc angle;
* :func:`recording_figures` — an analysed recording (the sightings of
  ``rtdc-analysis track`` and the per-track table of ``rtdc-analysis fit``):
  the area–deformation plot with isoelastic lines, the per-track curves with
  their fits, and the distributions of E_a and η.

All in the house style of :mod:`rtdc_analysis.plots`.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from rtdc_analysis import plots

__all__ = ["simulation_figure", "recording_figures", "distributions_figure"]


def _closed(c):
    c = np.asarray(c, float)
    return np.r_[c[:, 0], c[0, 0]], np.r_[c[:, 1], c[0, 1]]


def _title(p: dict) -> str:
    parts = [plots.parameter_text(k, p[k]) for k in ("radius_um", "emodulus_pa",
                                                      "viscosity_pa_s") if p.get(k)]
    return ", ".join(parts)


def simulation_figure(result, *, at_x_um=None):
    """The figure of one simulation result (see the module docstring).

    ``at_x_um``: cell positions [µm] whose contours are drawn (default: the
    start, the channel inlet, mid-channel and the end, those the run reached).
    """
    m = result.measures
    p = result.parameters
    if len(m) < 2:
        return _stationary_figure(result)
    x = m["x_um"].to_numpy(float)
    fig, axes = plots.new_figure(2, 3, width_in=13.0, height_in=7.2, squeeze=False)
    (a_d, a_a, a_i), (a_c, a_p, a_s) = axes
    for ax, col in ((a_d, "deform"), (a_a, "area_um"), (a_i, "inert_ratio_raw")):
        ax.plot(x, m[col].to_numpy(float), ".-", ms=3, lw=1.0, color=plots.color(0))
        ax.set_ylabel(plots.MEASURE_LABELS[col])
    if {"surface_pressure_min_pa", "surface_pressure_max_pa"} <= set(m):
        a_p.fill_between(x, m["surface_pressure_min_pa"], m["surface_pressure_max_pa"],
                         color=plots.color(0), alpha=0.35, lw=0)
        a_p.set_ylabel("surface pressure p − p_avg [Pa]")
    if "surface_shear_max_pa" in m:
        a_s.plot(x, m["surface_shear_max_pa"].to_numpy(float), "-", color=plots.color(3))
        a_s.set_ylabel("largest surface shear stress [Pa]")
    for ax in (a_d, a_a, a_i, a_p, a_s):
        plots.reference_lines(ax, label=None)
        ax.set_xlabel("cell position x [µm] (channel inlet at 0)")
    # contours at chosen positions
    if at_x_um is None:
        at_x_um = [x[0], 0.0, 150.0, x[-1]]
    picks = []
    for xv in at_x_um:
        if x.min() - 1e-9 <= xv <= x.max() + 1e-9:
            k = int(np.argmin(np.abs(x - xv)))
            if k not in picks:
                picks.append(k)
    picks = picks[:len(plots.PALETTE)]
    for j, k in enumerate(picks):
        cx, cy = _closed(result.contours[k])
        a_c.plot(cx - np.mean(cx), cy, color=plots.color(j), lw=1.4,
                 label=f"x = {x[k]:.0f} µm, D = {m['deform'].iloc[k]:.4f}")
    a_c.set_aspect("equal", adjustable="datalim")
    a_c.set_xlabel("x − x_cell [µm] (flow →)")
    a_c.set_ylabel("y [µm]")
    a_c.set_title("camera contour at chosen positions", fontsize=9)
    a_c.legend(fontsize=7)
    handles, labels = plots.key_handles([
        ("channel inlet and outlet (x = 0, 300 µm)", plots.REFERENCE),
        ("surface pressure, min to max over the cell", f"patch:{plots.color(0)}"),
        ("measure of the camera contour", {"marker": ".", "color": plots.color(0)}),
        ("largest shear stress", {"color": plots.color(3)})])
    plots.legend_outside(fig, handles, labels)
    fig.suptitle(f"{result.scene} passage: {_title(p)}", fontsize=10)
    notes = [] if result.complete else [
        f"the run stopped at x = {x[-1]:.1f} µm: {p.get('failure_message', '')}"]
    missing = [f"{xv:g}" for xv in at_x_um if not x.min() - 1e-9 <= xv <= x.max() + 1e-9]
    if missing:
        notes.append(f"no contour at x = {', '.join(missing)} µm: the run covers "
                     f"{x.min():.0f} to {x.max():.0f} µm")
    plots.add_note(fig, *notes)
    return fig


def _stationary_figure(result):
    p = result.parameters
    m = result.measures.iloc[0]
    fig, axes = plots.new_figure(1, 3, width_in=12.0, height_in=3.9, squeeze=False)
    a_c, a_p, a_s = axes[0]
    r = float(p.get("radius_um", np.nan))
    t = np.linspace(0, 2 * np.pi, 200)
    cx, cy = _closed(result.contours[0])
    if np.isfinite(r):
        a_c.plot(r * np.cos(t), r * np.sin(t), ls=":", color="0.5", label="undeformed")
    a_c.plot(cx - np.mean(cx), cy - np.mean(cy), color=plots.color(0),
             label=f"stationary, D = {m['deform']:.4f}")
    a_c.set_aspect("equal", adjustable="datalim")
    a_c.set_xlabel("x − x_cell [µm] (flow →)")
    a_c.set_ylabel("y [µm]")
    a_c.legend(fontsize=7)
    if result.surface:
        s = result.surface[0]
        a_p.plot(s["theta_rad"], s["pressure_pa"], color=plots.color(0))
        a_s.plot(s["theta_rad"], s["shear_stress_pa"], color=plots.color(3))
    a_p.set_ylabel("surface pressure p − p_avg [Pa]")
    a_s.set_ylabel("surface shear stress [Pa]")
    for ax in (a_p, a_s):
        ax.set_xlabel("arc angle θ [rad] (0 = front)")
    handles, labels = plots.key_handles([("pressure", {"color": plots.color(0)}),
                                         ("shear stress", {"color": plots.color(3)})])
    plots.legend_outside(fig, handles, labels)
    fig.suptitle(f"stationary cell: {_title(p)}; U = {m['velocity_m_s']:.4f} m/s",
                 fontsize=10)
    return fig


def distributions_figure(results: pd.DataFrame):
    """Histograms of E_a [kPa] (every track with a modulus) and of η_a, η_corr [Pa s]
    (identified tracks only; η_corr ≤ 0 counted in a note)."""
    ident = results["identified"].astype(bool) if "identified" in results else \
        pd.Series(True, index=results.index)
    fig, (a_e, a_v) = plots.new_figure(1, 2, width_in=10.0, height_in=3.8)
    e = results["emodulus_pa"].to_numpy(float) / 1e3 if "emodulus_pa" in results else \
        np.array([])
    e_ok = e[np.isfinite(e)]
    notes = []
    if len(e_ok):
        a_e.hist(e_ok, bins=min(20, max(5, len(e_ok) // 2)), color=plots.color(0),
                 alpha=0.8, label=f"E_a, {len(e_ok)} tracks")
    else:
        a_e.text(0.5, 0.5, "no Young's modulus (no look-up)", transform=a_e.transAxes,
                 ha="center")
        notes.append("no track has a Young's modulus")
    a_e.set_xlabel(plots.MEASURE_LABELS["emodulus_pa"])
    a_e.set_ylabel("tracks [1]")
    a_e.legend(fontsize=7)
    series = []
    for k, (col, name) in enumerate((("eta_a_pa_s", "η_a"), ("eta_corr_pa_s", "η_corr"))):
        if col not in results:
            continue
        v = results.loc[ident, col].to_numpy(float)
        v = v[np.isfinite(v)]
        if (v <= 0).any():
            notes.append(f"{int((v <= 0).sum())} {name} ≤ 0 not shown (log axis)")
        v = v[v > 0]
        if len(v):
            series.append((v, f"{name}, {len(v)} identified tracks", plots.color(k + 1)))
    if series:
        allv = np.concatenate([s[0] for s in series])
        lo, hi = allv.min(), allv.max()
        wide = hi > 10 * lo   # a log axis only when the values span a decade
        if hi <= lo:
            lo, hi = lo / 1.5, hi * 1.5
        bins = np.geomspace(lo / 1.1, hi * 1.1, 16) if wide else np.linspace(
            lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo), 16)
        for v, label, c in series:   # outlines, so that neither hides the other
            a_v.hist(v, bins=bins, color=c, histtype="step", lw=2.0, label=label)
        if wide:
            a_v.set_xscale("log")
        a_v.legend(fontsize=7)
    else:
        a_v.text(0.5, 0.5, "no identified relaxation time", transform=a_v.transAxes,
                 ha="center")
    n_un = int((~ident).sum())
    if n_un:
        notes.append(f"{n_un} of {len(results)} tracks without an identified τ are not in "
                     "the viscosity histogram")
    a_v.set_xlabel("cell viscosity [Pa s]")
    a_v.set_ylabel("tracks [1]")
    from matplotlib.ticker import MaxNLocator

    for ax in (a_e, a_v):
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle("Young's modulus and viscosity per track", fontsize=10)
    plots.add_note(fig, *notes)
    return fig


def recording_figures(events: pd.DataFrame, results: pd.DataFrame, *, inlet_x_um: float,
                      lut=None, window_x_um=(50.0, 300.0), stationary_x_um=(250.0, 300.0),
                      measure: str = "inert_ratio_sq", pixel_size_um=None,
                      channel_width_um=None, flow_rate_ul_s=None, viscosity_mpa_s=None):
    """(file name, figure) of an analysed recording: area_deform.png, curves.png,
    distributions.png. ``results``: the table of ``rtdc-analysis fit`` (indexed or with
    a ``track_id`` column)."""
    res = results.set_index("track_id") if "track_id" in results.columns else results
    ev = events[events["track_id"] >= 0] if "track_id" in events else events
    x_rel = ev["pos_x"].to_numpy(float) - inlet_x_um
    stat = ev[(x_rel >= stationary_x_um[0]) & (x_rel <= stationary_x_um[1])]
    if "emodulus_pa" in res:
        stat = stat.merge(res[["emodulus_pa"]], left_on="track_id", right_index=True,
                          how="left")
    scaled = {} if channel_width_um is None else {
        "channel_width_um": channel_width_um, "flow_rate_ul_s": flow_rate_ul_s,
        "viscosity_mpa_s": viscosity_mpa_s}
    colour = "emodulus_pa" if lut is not None and "emodulus_pa" in stat else None
    yield "area_deform.png", plots.area_deform_scatter(
        stat, lut, pixel_size_um=pixel_size_um, color=colour, **scaled,
        lut_note="" if lut is not None else "no look-up table: isoelastic lines skipped",
        title=f"sightings {stationary_x_um[0]:g}–{stationary_x_um[1]:g} µm after the inlet")
    yield "curves.png", plots.curves_with_fits(
        ev, inlet_x_um=inlet_x_um, fits={measure: res}, measures=("deform", measure),
        window_x_um=window_x_um, what="tracks",
        title="measured shape along the channel and the Kelvin–Voigt fits")
    yield "distributions.png", distributions_figure(res)
