"""Figures: area–deformation scatter with isoelastic lines, curves with fits, charts, maps.

Every function draws into a matplotlib ``Axes`` it is given (or a new
:class:`matplotlib.figure.Figure`, without pyplot, so no display is needed)
and returns the figure. Labels carry units; the seed's figures are named
where a function reproduces one.

* :func:`isoelastic_segments` / :func:`area_deform_scatter` — events in the
  (area_um, deform) plane with the lines of equal Young's modulus of a
  look-up table, scaled to the measurement's channel, flow rate and
  viscosity and shifted by the pixelation correction, as dclab does;
* :func:`curves_with_fits` — D(x) and I²(x) of tracked cells or simulated
  curves with their Kelvin–Voigt fits (seed Fig. 3.7, 3.10, 3.12a);
* :func:`measure_curves` — any measure over the channel for many runs
  (seed Fig. 3.6–3.11), :func:`contour_snapshots` — contours along the channel;
* :func:`viscosity_chart` — apparent against true viscosity (Fig. 3.12b);
* :func:`relaxation_fits_chart` — simulated I², D_even, D_odd over the time
  since the inlet with their Kelvin–Voigt fits (Fig. 3.12a);
* :func:`viscosity_panels` — η_a of the three measures, and η_a(I²) with the
  regression over radius and Young's modulus (Fig. 3.12b, three panels);
* :func:`volume_error_chart` — the rotational-volume error (Fig. 3.13);
* :func:`error_cost_chart` — error against a parameter with the cost beside;
* :func:`stability_map` — where fits are unidentified, η_corr negative,
  simulations fail.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import pandas as pd

__all__ = [
    "new_figure",
    "isoelastic_segments",
    "area_deform_scatter",
    "curves_with_fits",
    "measure_curves",
    "contour_snapshots",
    "viscosity_chart",
    "relaxation_fits_chart",
    "viscosity_panels",
    "volume_error_chart",
    "error_cost_chart",
    "stability_map",
    "MEASURE_LABELS",
]

#: axis labels of the measures, with units
MEASURE_LABELS = {
    "deform": "deformation D",
    "inert_ratio_sq": "squared inertia ratio I²",
    "inert_ratio_raw": "inertia ratio I",
    "deform_even": "D_even",
    "deform_odd": "D_odd",
    "area_um": "area [µm²]",
    "volume_rot": "rotational volume [µm³]",
}


def new_figure(nrows: int = 1, ncols: int = 1, *, width_in: float = 6.4,
               height_in: float = 4.2, **kw):
    """A pyplot-free figure and its axes (``squeeze`` as in matplotlib)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    axes = fig.subplots(nrows, ncols, **kw)
    return fig, axes


def _figure_of(ax, **kw):
    if ax is None:
        fig, ax = new_figure(**kw)
        return fig, ax
    return ax.figure, ax


# ----------------------------------------------------------------------------
# isoelastic lines
# ----------------------------------------------------------------------------
def isoelastic_segments(lut, levels_kpa: Sequence[float], *, channel_width_um: float | None = None,
                        flow_rate_ul_s: float | None = None,
                        viscosity_mpa_s: float | None = None,
                        pixel_size_um: float | None = None) -> dict:
    """Line segments of equal Young's modulus in the (area_um, deform) plane.

    The table's modulus is interpolated linearly on the same Delaunay
    triangulation that :func:`rtdc_analysis.emodulus.get_emodulus` uses, so
    a point on a line has exactly that modulus in the look-up. With a
    channel width, flow rate and medium viscosity other than the table's,
    the table is scaled (A' = A·(W'/W)², E' = E·(Q'/Q)·(η'/η)·(W/W')³,
    Mietke 2015); with a pixel size, the deformation is shifted by the
    pixelation bias ΔD(A) (the look-up subtracts it from measured values).
    Returns {level [kPa]: array (m, 2, 2) of segments ((A, D), (A, D))}.
    """
    from rtdc_analysis.emodulus import _interpolator_for, pixelation_delta_deform
    from rtdc_analysis.io.lut import resolve_lut

    lut = resolve_lut(lut)
    w = lut.channel_width_um if channel_width_um is None else float(channel_width_um)
    q = lut.flow_rate_ul_s if flow_rate_ul_s is None else float(flow_rate_ul_s)
    if (w, q) != (lut.channel_width_um, lut.flow_rate_ul_s) and viscosity_mpa_s is None:
        raise ValueError("scaling the table to another channel or flow rate needs "
                         "viscosity_mpa_s (the medium viscosity of the measurement)")
    eta = lut.fluid_viscosity_mpa_s if viscosity_mpa_s is None else float(viscosity_mpa_s)
    e_scale = (q / lut.flow_rate_ul_s) * (eta / lut.fluid_viscosity_mpa_s) \
        * (lut.channel_width_um / w) ** 3
    tri = _interpolator_for(lut).triangulation.simplices
    area = lut.area_um * (w / lut.channel_width_um) ** 2
    deform = np.array(lut.deform, float)
    emod = lut.emodulus_kpa * e_scale
    out = {}
    for level in levels_kpa:
        segs = _marching_triangles(area, deform, emod, tri, float(level))
        if pixel_size_um and len(segs):
            segs[..., 1] += pixelation_delta_deform(segs[..., 0], pixel_size_um)
        out[float(level)] = segs
    return out


def _marching_triangles(x, y, z, tri, level):
    """Segments where the piecewise-linear z crosses ``level`` (vectorised over triangles)."""
    zt = z[tri] - level  # (n, 3)
    pts = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a, b = zt[:, i], zt[:, j]
        cross = (a * b < 0) | ((a == 0) & (b != 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(cross, a / (a - b), np.nan)
        xi = x[tri[:, i]] + s * (x[tri[:, j]] - x[tri[:, i]])
        yi = y[tri[:, i]] + s * (y[tri[:, j]] - y[tri[:, i]])
        pts.append(np.column_stack([xi, yi]))
    pts = np.stack(pts, axis=1)  # (n, 3 edges, 2)
    ok = np.isfinite(pts[..., 0])
    two = ok.sum(axis=1) == 2
    sel = pts[two][ok[two]].reshape(-1, 2, 2)
    return sel


def area_deform_scatter(events: pd.DataFrame, lut=None, *, ax=None,
                        levels_kpa: Sequence[float] | None = None,
                        channel_width_um: float | None = None,
                        flow_rate_ul_s: float | None = None,
                        viscosity_mpa_s: float | None = None,
                        pixel_size_um: float | None = None, color=None, label=None,
                        lut_note: str = "", title: str = ""):
    """Events in the (area_um [µm²], deform) plane with isoelastic lines from ``lut``.

    ``color``: a column to colour the points by (e.g. ``emodulus_pa``) or a
    matplotlib colour. Without a LUT the lines are omitted and ``lut_note``
    (why) is written in the plot.
    """
    import matplotlib.collections as mcoll

    fig, ax = _figure_of(ax)
    a = events["area_um"].to_numpy(float)
    d = events["deform"].to_numpy(float)
    ok = np.isfinite(a) & np.isfinite(d)
    if isinstance(color, str) and color in events:
        c = events[color].to_numpy(float)[ok]
        sc = ax.scatter(a[ok], d[ok], c=c, s=12, cmap="viridis", label=label, zorder=3)
        fig.colorbar(sc, ax=ax, label=MEASURE_LABELS.get(color, color.replace("_pa", " [Pa]")))
    else:
        ax.scatter(a[ok], d[ok], s=12, color=color or "k", alpha=0.7, label=label, zorder=3)
    pad_a = 0.15 * max(np.ptp(a[ok]) if ok.any() else 1.0, 10.0)
    xlim = ((a[ok].min() - pad_a, a[ok].max() + pad_a) if ok.any() else (0, 300))
    ylim = (0.0, max(0.05, (d[ok].max() * 1.3) if ok.any() else 0.05))
    if lut is not None:
        from rtdc_analysis.io.lut import resolve_lut

        lut = resolve_lut(lut)
        if levels_kpa is None:
            levels_kpa = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0)
        segs = isoelastic_segments(lut, levels_kpa, channel_width_um=channel_width_um,
                                   flow_rate_ul_s=flow_rate_ul_s,
                                   viscosity_mpa_s=viscosity_mpa_s, pixel_size_um=pixel_size_um)
        cmap = _cmap("plasma")
        for k, (level, s) in enumerate(segs.items()):
            if not len(s):
                continue
            col = cmap(0.1 + 0.8 * k / max(1, len(segs) - 1))
            ax.add_collection(mcoll.LineCollection(s, colors=[col], linewidths=1.0,
                                                   label=f"E = {level:g} kPa", zorder=2))
        lut_note = lut_note or f"isoelastics: {lut.identifier}"
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel("area [µm²]")
    ax.set_ylabel("deformation D")
    if lut_note:
        ax.text(0.01, 0.99, lut_note, transform=ax.transAxes, va="top", ha="left",
                fontsize=8, color="0.3")
    if title:
        ax.set_title(title)
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(fontsize=7, loc="upper right")
    return fig


def _pct(values, q) -> float:
    """Percentile of the finite values (NaN when there are none)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if v.size else float("nan")


def _value_ticks(ax, values, max_ticks: int = 8) -> None:
    """Ticks at the swept values, labelled plainly (no 2×10³ on log axes)."""
    import matplotlib.ticker as mticker

    values = np.asarray(values, float)
    if 1 < values.size <= max_ticks:
        ax.xaxis.set_major_locator(mticker.FixedLocator(values))
        ax.xaxis.set_major_formatter(mticker.FixedFormatter([f"{v:g}" for v in values]))
        ax.xaxis.set_minor_locator(mticker.NullLocator())


def _cmap(name):
    import matplotlib

    return matplotlib.colormaps[name]


# ----------------------------------------------------------------------------
# curves
# ----------------------------------------------------------------------------
def _strain(frame: pd.DataFrame, measure: str) -> np.ndarray:
    if measure == "inert_ratio_sq":
        return frame["inert_ratio_raw"].to_numpy(float) ** 2
    return frame[measure].to_numpy(float)


def curves_with_fits(events: pd.DataFrame, *, inlet_x_um: float = 0.0,
                     fits: dict | None = None, measures: Sequence[str] = ("deform",
                                                                          "inert_ratio_sq"),
                     window_x_um: tuple = (50.0, 300.0), max_tracks: int = 12, axes=None,
                     title: str = ""):
    """D(x) and I²(x) of tracked cells (or simulated curves) with Kelvin–Voigt fits.

    ``events``: rows with ``pos_x`` [µm] (or ``x_um``), ``track_id`` (or
    ``run_id``) and the measure columns. ``fits``: {measure: table indexed
    by track id with ``tau_s``, ``eps1``, ``eps2``, ``velocity_m_s``,
    ``t_inlet_s``} (the output of :func:`rtdc_analysis.relax.fit_tracks` /
    ``analyse_tracks``); a fit is drawn over the window as
    ε1 + ε2·exp(−(x − x_inlet)/(v·τ)) — the fit clock is time since the
    inlet at constant speed. The x axis is the distance after the inlet.
    """
    fits = fits or {}
    if axes is None:
        fig, axes = new_figure(1, len(measures), width_in=4.2 * len(measures), squeeze=False)
        axes = axes[0]
    else:
        fig = axes[0].figure
    xcol = "pos_x" if "pos_x" in events else "x_um"
    idcol = "track_id" if "track_id" in events else "run_id"
    ev = events[events[idcol].astype(str) != "-1"] if idcol in events else events
    ids = list(pd.unique(ev[idcol]))[:max_tracks]
    cmap = _cmap("tab10")
    for ax, measure in zip(axes, measures):
        fit_table = fits.get(measure)
        for k, tid in enumerate(ids):
            sub = ev[ev[idcol] == tid].sort_values(xcol)
            x = sub[xcol].to_numpy(float) - inlet_x_um
            col = cmap(k % 10)
            ax.plot(x, _strain(sub, measure), "o--", ms=3, lw=0.7, color=col, alpha=0.8)
            if fit_table is not None and tid in fit_table.index:
                f = fit_table.loc[tid]
                if np.isfinite(f["tau_s"]) and np.isfinite(f["velocity_m_s"]):
                    xs = np.linspace(window_x_um[0], window_x_um[1], 100)
                    t = xs * 1e-6 / f["velocity_m_s"]
                    ax.plot(xs, f["eps1"] + f["eps2"] * np.exp(-t / f["tau_s"]), "-",
                            lw=1.6, color=col)
        for xv in (0.0, 300.0):
            ax.axvline(xv, color="0.6", ls="--", lw=0.8)
        ax.axvspan(*window_x_um, color="0.92", zorder=0)
        ax.set_xlabel("distance after the channel inlet x [µm]")
        ax.set_ylabel(MEASURE_LABELS.get(measure, measure))
    if fits:
        axes[-1].text(0.99, 0.99, "symbols: measured; lines: Kelvin–Voigt fit\n"
                      f"shaded: fit window {window_x_um[0]:g}–{window_x_um[1]:g} µm",
                      transform=axes[-1].transAxes, ha="right", va="top", fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


def measure_curves(curves: pd.DataFrame, measure: str = "deform", *, x: str = "x_um",
                   color_by: str = "viscosity_pa_s", facet_by: str | None = "radius_um",
                   style_by: str | None = None, inlet_outlet_um=(0.0, 300.0), title: str = ""):
    """A measure over the channel for many runs (seed Fig. 3.6–3.11 layout).

    ``curves``: the long table of :meth:`rtdc_analysis.store.ReferenceStore.curves`.
    One panel per value of ``facet_by``; line colour by ``color_by``
    (log-spaced colours), line style by ``style_by``. Vertical lines mark
    the channel inlet and outlet.
    """
    facets = [None] if facet_by is None or facet_by not in curves else \
        sorted(curves[facet_by].unique())
    fig, axes = new_figure(1, len(facets), width_in=4.0 * len(facets) + 1, squeeze=False,
                           sharey=True)
    axes = axes[0]
    cvals = sorted(curves[color_by].unique()) if color_by in curves else [None]
    cmap = _cmap("viridis")
    styles = ["-", "--", ":", "-."]
    svals = sorted(curves[style_by].unique()) if style_by and style_by in curves else [None]
    for ax, fv in zip(axes, facets):
        sub = curves if fv is None else curves[curves[facet_by] == fv]
        for rid, run in sub.groupby("run_id", sort=False):
            run = run.sort_values(x)
            cv = run[color_by].iloc[0] if color_by in run else None
            k = cvals.index(cv) if cv in cvals else 0
            sv = run[style_by].iloc[0] if style_by and style_by in run else None
            ls = styles[svals.index(sv) % 4] if sv in svals else "-"
            label = None
            if fv == facets[0] and (sv is None or sv == svals[0]):
                label = f"{color_by} = {cv:g}" if isinstance(cv, (int, float)) else str(cv)
            ax.plot(run[x], _strain(run, measure), ls, lw=1.1,
                    color=cmap(k / max(1, len(cvals) - 1)), label=label)
        for xv in inlet_outlet_um:
            ax.axvline(xv, color="0.6", ls="--", lw=0.8)
        ax.set_xlabel("channel position x [µm]")
        if fv is not None:
            ax.set_title(f"{facet_by} = {fv:g}" if isinstance(fv, (int, float)) else str(fv))
    axes[0].set_ylabel(MEASURE_LABELS.get(measure, measure))
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


def contour_snapshots(contours: Sequence[np.ndarray], x_um: np.ndarray, *,
                      at_x_um: Sequence[float] = (-20, 0, 50, 150, 300, 340), ax=None,
                      label: str = "", color=None):
    """Cell contours [µm] at chosen channel positions, like seed Fig. 3.6a/3.8a."""
    fig, ax = _figure_of(ax, width_in=8.0, height_in=2.6)
    x_um = np.asarray(x_um, float)
    for k, xv in enumerate(at_x_um):
        i = int(np.argmin(np.abs(x_um - xv)))
        c = np.asarray(contours[i], float)
        cc = np.vstack([c, c[:1]])
        ax.plot(cc[:, 0], cc[:, 1], color=color or "C0", lw=1.0,
                label=label if k == 0 else None)
    for xv in (0.0, 300.0):
        ax.axvline(xv, color="0.6", ls="--", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("channel position x [µm]")
    ax.set_ylabel("y [µm]")
    if label:
        ax.legend(fontsize=7)
    return fig


# ----------------------------------------------------------------------------
# charts
# ----------------------------------------------------------------------------
def viscosity_chart(rows: pd.DataFrame, *, corrected: pd.Series | None = None, ax=None,
                    title: str = "apparent against true cell viscosity"):
    """η_a against the true η per strain measure, with the line of agreement (Fig. 3.12b).

    ``rows``: columns ``measure``, ``eta_true_pa_s``, ``eta_a_pa_s`` (and
    optionally ``eta_a_err_low``/``eta_a_err_high`` for error bars, e.g. the
    spread over noise realisations); ``corrected``: η_corr of the I² rows.
    """
    from rtdc_analysis.closedloop import FIT_MEASURES

    fig, ax = _figure_of(ax)
    markers = {"inert_ratio_sq": "o", "deform_even": "s", "deform_odd": "^"}
    for k, (measure, sub) in enumerate(rows.groupby("measure", sort=False)):
        yerr = None
        if "eta_a_err_low" in sub and "eta_a_err_high" in sub:
            yerr = np.vstack([sub["eta_a_pa_s"] - sub["eta_a_err_low"],
                              sub["eta_a_err_high"] - sub["eta_a_pa_s"]])
            yerr = np.clip(yerr, 0, None)
        ax.errorbar(sub["eta_true_pa_s"], sub["eta_a_pa_s"], yerr=yerr, fmt=markers.get(
            measure, "o"), ms=5, capsize=2, lw=0.8, color=f"C{k}",
            label=f"η_a from {FIT_MEASURES.get(measure, measure)}")
    if corrected is not None:
        i2 = rows[rows["measure"] == "inert_ratio_sq"]
        corrected = np.asarray(corrected, float)
        pos = corrected > 0
        hidden = "" if pos.all() else f"; {(~pos).sum()} ≤ 0 not shown"
        ax.plot(i2["eta_true_pa_s"].to_numpy()[pos], corrected[pos], "x", color="k",
                label=f"η_corr (regression){hidden}")
    lo = np.nanmin(rows["eta_true_pa_s"]) / 2
    hi = np.nanmax(rows["eta_true_pa_s"]) * 2
    ax.plot([lo, hi], [lo, hi], "--", color="0.5", lw=1, label="η_a = η")
    ax.set_xscale("log")
    ax.set_yscale("log")  # η_a = E_a·τ_a > 0; negative η_corr are left out (see the maps)
    ax.set_xlabel("true cell viscosity η [Pa s]")
    ax.set_ylabel("apparent viscosity η_a [Pa s]")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=10)
    return fig


def relaxation_fits_chart(curves: dict, fits: dict, *,
                          measures: Sequence[str] = ("inert_ratio_sq", "deform_even",
                                                     "deform_odd"),
                          window_x_um: tuple = (50.0, 300.0), inlet_x_um: float = 0.0,
                          title: str = ""):
    """Simulated strain curves over the time since the inlet with their fits (seed Fig. 3.12a).

    ``curves``: {label: measures table with ``time_s``, ``x_um`` and the strain
    columns}; ``fits``: {label: table of
    :func:`rtdc_analysis.closedloop.fit_passage_curves` (one row per
    measure)}. Dashed: the simulated curve; solid: ε1 + ε2·exp(−t/τ) over the
    fit window; circles: the fitted samples; grey dashed lines: the channel
    inlet and outlet.
    """
    from rtdc_analysis.closedloop import FIT_MEASURES
    from rtdc_analysis.passages import crossing_time
    from rtdc_analysis.relax import strain_measure

    fig, axes = new_figure(1, len(measures), width_in=4.3 * len(measures), height_in=3.8,
                           squeeze=False)
    axes = axes[0]
    cmap = _cmap("viridis")
    n = max(1, len(curves) - 1)
    for k, (label, m) in enumerate(curves.items()):
        t = m["time_s"].to_numpy(float)
        x = m["x_um"].to_numpy(float) - inlet_x_um
        t0 = crossing_time(t, x, 0.0)
        t1 = crossing_time(t, x, 300.0)
        tt = 1e3 * (t - t0)
        win = (x >= window_x_um[0]) & (x <= window_x_um[1])
        col = cmap(k / n)
        f = fits.get(label)
        for ax, measure in zip(axes, measures):
            y = strain_measure(m, measure)
            ax.plot(tt, y, "--", color=col, lw=0.9)
            ax.plot(tt[win], y[win], "o", ms=2.5, mfc="none", color=col, alpha=0.6)
            if f is not None:
                row = f[f["measure"] == measure]
                if len(row) and np.isfinite(row["tau_s"].iloc[0]):
                    r = row.iloc[0]
                    ts = np.linspace(t[win].min() - t0, t[win].max() - t0, 120)
                    ax.plot(1e3 * ts, r["eps1"] + r["eps2"] * np.exp(-ts / r["tau_s"]), "-",
                            color=col, lw=1.6,
                            label=f"{label}: τ_a = {1e3 * r['tau_s']:.3f} ms")
            if k == 0 and np.isfinite(t1):
                for tv in (0.0, 1e3 * (t1 - t0)):
                    ax.axvline(tv, color="0.6", ls="--", lw=0.8)
    for ax, measure in zip(axes, measures):
        ax.set_xlabel("time since the channel inlet t [ms]")
        ax.set_ylabel(MEASURE_LABELS.get(measure, FIT_MEASURES.get(measure, measure)))
        ax.legend(fontsize=6)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def viscosity_panels(rows: pd.DataFrame, *, corrected=None, reference: dict | None = None,
                     eta_a_column: str = "eta_a_pa_s", title: str = ""):
    """Fig. 3.12b in three panels: η_a of I², D_even, D_odd at the reference cell, then
    η_a(I²) over the true η coloured by the radius and by Young's modulus.

    ``rows``: :func:`rtdc_analysis.closedloop.viscosity_rows` (``measure``,
    ``radius_um``, ``emodulus_pa``, ``eta_true_pa_s``, ``eta_a_column``;
    optional ``eta_a_err_low``/``eta_a_err_high``); ``corrected``: η_corr of
    the I² rows (same order); ``reference``: the cell of the left panel,
    default r = 5 µm, E = 1500 Pa.
    """
    from rtdc_analysis.closedloop import FIT_MEASURES

    ref = {"radius_um": 5.0, "emodulus_pa": 1500.0, **(reference or {})}
    fig, axes = new_figure(1, 3, width_in=13.5, height_in=4.2, squeeze=False)
    axes = axes[0]
    markers = {"inert_ratio_sq": "o", "deform_even": "s", "deform_odd": "^"}
    at_ref = np.isclose(rows["radius_um"].to_numpy(float), ref["radius_um"]) & np.isclose(
        rows["emodulus_pa"].to_numpy(float), ref["emodulus_pa"])
    for k, (measure, sub) in enumerate(rows[at_ref].groupby("measure", sort=False)):
        yerr = None
        if "eta_a_err_low" in sub and "eta_a_err_high" in sub:
            yerr = np.clip(np.vstack([sub[eta_a_column] - sub["eta_a_err_low"],
                                      sub["eta_a_err_high"] - sub[eta_a_column]]), 0, None)
        axes[0].errorbar(sub["eta_true_pa_s"], sub[eta_a_column], yerr=yerr, capsize=2,
                         fmt=markers.get(measure, "o"), ms=5, color=f"C{k}", lw=0.8,
                         label=f"η_a from {FIT_MEASURES.get(measure, measure)}")
    axes[0].set_title(f"r = {ref['radius_um']:g} µm, E = {ref['emodulus_pa'] / 1e3:g} kPa",
                      fontsize=9)
    i2 = rows[rows["measure"] == "inert_ratio_sq"].reset_index(drop=True)
    corr = None if corrected is None else np.asarray(corrected, float)
    for ax, by, fixed, unit, scale, sym in ((axes[1], "radius_um", "emodulus_pa", "µm", 1.0, "r"),
                                            (axes[2], "emodulus_pa", "radius_um", "kPa", 1e-3,
                                             "E")):
        fixed_val = ref[fixed]
        sel = np.isclose(i2[fixed].to_numpy(float), fixed_val)
        values = sorted(i2.loc[sel, by].unique())
        for k, v in enumerate(values):
            part = sel & np.isclose(i2[by].to_numpy(float), v)
            ax.plot(i2.loc[part, "eta_true_pa_s"], i2.loc[part, eta_a_column], "o", ms=5,
                    color=f"C{k}", label=f"{sym} = {scale * v:g} {unit}")
            if corr is not None:
                c = corr[part]
                ok = c > 0
                ax.plot(i2.loc[part, "eta_true_pa_s"].to_numpy()[ok], c[ok], "x--", lw=0.8,
                        color=f"C{k}", label="η_corr" if k == 0 else None)
        fixed_label = (f"E = {fixed_val / 1e3:g} kPa" if fixed == "emodulus_pa"
                       else f"r = {fixed_val:g} µm")
        ax.set_title(f"η_a from I², {fixed_label}", fontsize=9)
    for ax in axes:
        lo = np.nanmin(rows["eta_true_pa_s"]) / 2
        hi = np.nanmax(rows["eta_true_pa_s"]) * 2
        ax.plot([lo, hi], [lo, hi], "--", color="0.5", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("true cell viscosity η [Pa s]")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("apparent viscosity η_a = E·τ_a [Pa s]")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def volume_error_chart(errors: dict, *, ax=None, inlet_outlet_um=(0.0, 300.0),
                       title: str = "rotational-volume error over the channel"):
    """ΔV = (V_rot − V0)/V0 [%] over x per run (seed Fig. 3.13).

    ``errors``: {label: table of :func:`rtdc_analysis.closedloop.volume_error`};
    dotted lines: the simulator's own volume change, where present.
    """
    fig, ax = _figure_of(ax)
    for k, (label, e) in enumerate(errors.items()):
        e = e.sort_values("x_um")
        ax.plot(e["x_um"], 100 * e["volume_error"], color=f"C{k % 10}", lw=1.1, label=label)
        if "volume_change" in e:
            ax.plot(e["x_um"], 100 * e["volume_change"], ":", color=f"C{k % 10}", lw=1)
    for xv in inlet_outlet_um:
        ax.axvline(xv, color="0.6", ls="--", lw=0.8)
    ax.axhline(0, color="0.3", lw=0.6)
    ax.set_xlabel("channel position x [µm]")
    ax.set_ylabel("volume error (V_rot − V₀)/V₀ [%]")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=10)
    return fig


def error_cost_chart(table: pd.DataFrame, param: str, errors: dict, *, cost: str | None = None,
                     cost_label: str = "cost [s per run]", ax=None, logx: bool = False,
                     xlabel: str | None = None, title: str = "", percent: bool = True,
                     ylim_percent: tuple | None = (-100.0, 150.0)):
    """Error against a parameter (median |error| with the 16–84 % band), cost beside.

    ``table``: one row per run (e.g. :meth:`ReferenceStore.runs`);
    ``errors``: {column of relative errors: legend label}; the signed median
    is drawn too (bias). ``cost``: a column drawn as grey bars on a second
    axis (e.g. seconds per run). ``ylim_percent`` clips the error axis (a
    fit that runs away to its search bound would flatten every other line).
    """
    fig, ax = _figure_of(ax)
    scale = 100.0 if percent else 1.0
    xs = np.sort(table[param].dropna().unique())
    for k, (col, label) in enumerate(errors.items()):
        if col not in table:
            continue
        g = table.groupby(param)[col]
        med_abs = g.apply(lambda s: _pct(np.abs(s), 50)).reindex(xs)
        lo = g.apply(lambda s: _pct(np.abs(s), 16)).reindex(xs)
        hi = g.apply(lambda s: _pct(np.abs(s), 84)).reindex(xs)
        bias = g.apply(lambda s: _pct(s, 50)).reindex(xs)
        ax.plot(xs, scale * med_abs, "o-", color=f"C{k}", label=f"{label} |error|")
        ax.fill_between(xs, scale * lo, scale * hi, color=f"C{k}", alpha=0.15)
        ax.plot(xs, scale * bias, "x:", color=f"C{k}", label=f"{label} bias (median)")
    ax.axhline(0, color="0.4", lw=0.6)
    if percent and ylim_percent is not None:
        lo_y, hi_y = ax.get_ylim()
        if lo_y < ylim_percent[0] or hi_y > ylim_percent[1]:
            ax.set_ylim(max(lo_y, ylim_percent[0]), min(hi_y, ylim_percent[1]))
            ax.text(0.01, 0.01, f"axis clipped at {ylim_percent[0]:g}…{ylim_percent[1]:g} %",
                    transform=ax.transAxes, fontsize=6, color="0.4")
    if logx:
        ax.set_xscale("log")
    _value_ticks(ax, xs)
    ax.set_xlabel(xlabel or param)
    ax.set_ylabel("relative error [%]" if percent else "error")
    if cost and cost in table:
        ax2 = ax.twinx()
        c = table.groupby(param)[cost].median().reindex(xs)
        width = (np.diff(xs).min() * 0.3) if len(xs) > 1 and not logx else None
        if logx or width is None:
            ax2.plot(xs, c, "s--", color="0.55", ms=4, label=cost_label)
        else:
            ax2.bar(xs, c, width=width, color="0.85", zorder=0, label=cost_label)
        ax2.set_ylabel(cost_label, color="0.4")
        ax2.tick_params(axis="y", colors="0.4")
        ax.set_zorder(ax2.get_zorder() + 1)
        ax.patch.set_visible(False)
    # below the axes: error lines cross the whole plot and a legend inside hides them
    ax.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2,
              frameon=False)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


#: colours and markers of the stability-map categories
STABILITY_STYLE = {
    "ok": ("tab:green", "o"),
    "not identified": ("tab:orange", "s"),
    "negative η_corr": ("tab:purple", "v"),
    "failed": ("tab:red", "X"),
    "not implemented": ("0.6", "P"),
}


def stability_map(table: pd.DataFrame, x: str, y: str, *, category: str = "category",
                  facet_by: str | None = None, note: str | None = "reason", logx=False,
                  logy=False, xlabel=None, ylabel=None, title: str = ""):
    """Where methods fail: one marker per run in the (x, y) plane, coloured by category.

    ``table[category]`` holds labels such as "ok", "not identified",
    "negative η_corr", "failed", "not implemented" (:data:`STABILITY_STYLE`);
    runs sharing a position are spread slightly so that all show. Panels by
    ``facet_by``. The most frequent failure reasons are listed below.
    """
    facets = [None] if facet_by is None or facet_by not in table else \
        sorted(table[facet_by].dropna().unique())
    fig, axes = new_figure(1, len(facets), width_in=3.4 * len(facets) + 1.2, height_in=3.8,
                           squeeze=False)
    axes = axes[0]
    for ax, fv in zip(axes, facets):
        sub = table if fv is None else table[table[facet_by] == fv]
        # runs sharing a position (seeds, viscosities) are spread along x so that all show
        key = pd.Series(list(zip(sub[x].astype(float), sub[y].astype(float))), index=sub.index)
        rank = key.groupby(key).cumcount()
        span = float(np.ptp(table[x].astype(float))) or 1.0
        for cat, part in sub.groupby(category):
            col, mk = STABILITY_STYLE.get(cat, ("k", "*"))
            k = rank.loc[part.index].to_numpy()
            xv = part[x].to_numpy(float)
            xv = xv * (1 + 0.025 * k) if logx else xv + 0.012 * span * k
            ax.scatter(xv, part[y].to_numpy(float), c=col, marker=mk, s=40, label=cat,
                       edgecolors="k", linewidths=0.3)
        if logx:
            ax.set_xscale("log")
        if logy:
            ax.set_yscale("log")
        _value_ticks(ax, np.sort(table[x].dropna().unique()))
        ax.set_xlabel(xlabel or x)
        if fv is not None:
            ax.set_title(f"{facet_by} = {fv:g}" if isinstance(fv, (int, float)) else str(fv),
                         fontsize=9)
    axes[0].set_ylabel(ylabel or y)
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    axes[-1].legend(handles, labels, fontsize=7, loc="best")
    if note and note in table:
        reasons = table.loc[table[category] != "ok", note].astype(str)
        reasons = reasons[reasons != ""].str.slice(0, 90).value_counts().head(3)
        if len(reasons):
            fig.text(0.01, 0.005, "\n".join(f"{n}×  {r}" for r, n in reasons.items()),
                     fontsize=6, va="bottom", ha="left", color="0.3")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def stability_category(row, *, eta_corr_col: str | None = None,
                       identified_col: str | None = None) -> str:
    """The stability-map category of one run (status, identifiability, sign of η_corr)."""
    status = str(row.get("status", "done"))
    reason = str(row.get("reason", ""))
    if status == "failed":
        return "not implemented" if "NotImplementedError" in reason else "failed"
    if identified_col and identified_col in row and not bool(row[identified_col]):
        return "not identified"
    if eta_corr_col and eta_corr_col in row and np.isfinite(row[eta_corr_col]) and \
            row[eta_corr_col] < 0:
        return "negative η_corr"
    return "ok"


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def plot_chip_flow(flow, path=None, *, roi_x_um: tuple | None = None, grid: int = 400):
    """Fig. 3.3-like figure of a :class:`~rtdc_analysis.sim.chip.ChipFlow`: top, the chip mid-plane speed with streamlines; bottom, the ROI
    close-up with speed and streamlines above y = 0 and the pressure with isobars below.
    Returns the matplotlib figure (saved to ``path`` if given)."""
    import matplotlib.tri as mtri

    T, U, P = flow.midplane_triangulation()
    speed = np.hypot(U[0], U[1])
    g = flow.geometry
    fig, axes = new_figure(2, 1, width_in=10, height_in=8, gridspec_kw={"height_ratios": [1.2, 1]})
    # mirror the y ≥ 0 half
    Tm = mtri.Triangulation(np.concatenate([T.x, T.x]), np.concatenate([T.y, -T.y]),
                            np.vstack([T.triangles, T.triangles + T.x.size]))
    sp_m = np.concatenate([speed, speed])

    interp_x = mtri.LinearTriInterpolator(T, U[0])
    interp_y = mtri.LinearTriInterpolator(T, U[1])

    def stream(ax, x0, x1, y0, y1, mask_lower=False):
        gx, gy = np.linspace(x0, x1, grid), np.linspace(y0, y1, max(20, int(grid * (y1 - y0) / (x1 - x0))))
        GX, GY = np.meshgrid(gx, gy)
        # interpolate on the computed half y ≥ 0 (a mirrored copy would duplicate the y = 0 nodes)
        fx = interp_x(GX, np.abs(GY))
        fy = interp_y(GX, np.abs(GY)) * np.sign(GY)
        if mask_lower:
            fx = np.ma.masked_where(GY < 0, fx)
            fy = np.ma.masked_where(GY < 0, fy)
        ax.streamplot(gx, gy, fx.filled(np.nan), fy.filled(np.nan), color="w", density=1.2, linewidth=0.5,
                      arrowsize=0.5)

    ax = axes[0]
    tpc = ax.tripcolor(Tm, sp_m, shading="gouraud", cmap="viridis")
    stream(ax, g.x_sample_inlet_um, g.x_outlet_um, -g.y_sheath_inlet_um, g.y_sheath_inlet_um)
    fig.colorbar(tpc, ax=ax, label="|u| at z = 0 [m/s]")
    ax.set_aspect("equal")
    ax.set_title(f"RT-DC chip, {flow.model} model: velocity magnitude and streamlines (mid-plane)")
    ax.set_xlabel("x [µm]")
    ax.set_ylabel("y [µm]")

    ax = axes[1]
    x0, x1 = (g.roi_x_um if roi_x_um is None else roi_x_um)
    ylim = 0.5 * float(g.width_at_um(x0))
    tpc = ax.tripcolor(Tm, np.where(np.arange(Tm.x.size) < T.x.size, sp_m, np.nan), shading="gouraud", cmap="viridis")
    p_m = np.concatenate([P, P]) / 1e3
    Tlow = mtri.Triangulation(Tm.x, Tm.y, Tm.triangles[T.triangles.shape[0]:])
    pc = ax.tripcolor(Tlow, p_m, shading="gouraud", cmap="magma")
    ax.tricontour(Tlow, p_m, levels=15, colors="k", linewidths=0.4)
    stream(ax, x0, x1, 0.0, ylim, mask_lower=True)
    fig.colorbar(tpc, ax=ax, label="|u| [m/s] (y > 0)")
    fig.colorbar(pc, ax=ax, label="p [kPa] (y < 0)")
    ax.set_xlim(x0, x1)
    ax.set_ylim(-ylim, ylim)
    ax.set_aspect("equal")
    ax.set_title("ROI: speed and streamlines (top), pressure and isobars (bottom)")
    ax.set_xlabel("x [µm]")
    ax.set_ylabel("y [µm]")
    if path is not None:
        fig.savefig(path, dpi=150)
    return fig
