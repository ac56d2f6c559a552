"""Figures: area–deformation scatter with isoelastic lines, curves with fits, charts, maps.

The one style of every figure (palette, labels, notes, legends, :func:`audit`)
is :mod:`rtdc_analysis.plotstyle`; the sweep charts are
:mod:`rtdc_analysis.plotcharts`; both are re-exported here, so figures are
used as ``plots.<name>``.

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

from typing import Sequence

import numpy as np
import pandas as pd

from rtdc_analysis.plotstyle import (  # noqa: F401  (re-exported: the style)
    CLIP_NOTE_GID,
    FIT_LINE,
    FIT_MARKER,
    MEASURE_LABELS,
    NOTE_STYLE,
    PALETTE,
    PARAMETER_LABELS,
    REFERENCE,
    REFERENCE_GID,
    SEQUENTIAL,
    _allowed_colour,
    _audit_axes,
    _cmap,
    _figure_of,
    _hex,
    _is_colorbar,
    _label_problems,
    _legend_colours,
    _named_colour,
    _outside,
    _pct,
    _rgb,
    _strain,
    _style_axes,
    _value_ticks,
    add_note,
    audit,
    color,
    key_handles,
    kpa,
    legend_outside,
    line_of_agreement,
    new_figure,
    parameter_text,
    reference_lines,
    shown_note,
)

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


#: isoelastic levels tried by default [kPa]; only those that cross the plot are drawn
ISOELASTIC_LEVELS_KPA = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)


def area_deform_scatter(events: pd.DataFrame, lut=None, *, ax=None,
                        levels_kpa: Sequence[float] | None = None,
                        channel_width_um: float | None = None,
                        flow_rate_ul_s: float | None = None,
                        viscosity_mpa_s: float | None = None,
                        pixel_size_um: float | None = None, color=None, label=None,
                        lut_note: str = "", title: str = ""):
    """Events in the (area_um [µm²], deform) plane with isoelastic lines from ``lut``.

    The axes frame the events (not the table). ``color``: a column to colour
    the points by (``emodulus_pa`` is shown in kPa on the same colour map as
    the isoelastic lines, so a point has the colour of the line it sits on)
    or a matplotlib colour. Only the isoelastic lines that cross the plot are
    drawn, each labelled in kPa at its right end. Without a LUT the lines are
    omitted and ``lut_note`` (why) is written under the figure.
    """
    import matplotlib.colors as mcolors

    fig, ax = _figure_of(ax)
    a = events["area_um"].to_numpy(float)
    d = events["deform"].to_numpy(float)
    ok = np.isfinite(a) & np.isfinite(d)
    xlim, ylim = _data_window(a[ok], d[ok])
    cmap = _cmap(SEQUENTIAL)
    values = None
    if isinstance(color, str) and color in events:
        values = events[color].to_numpy(float)[ok]
        if color.endswith("_pa"):
            values = values / 1e3
    segs = {}
    if lut is not None:
        from rtdc_analysis.io.lut import resolve_lut

        lut = resolve_lut(lut)
        segs = isoelastic_segments(lut, levels_kpa or ISOELASTIC_LEVELS_KPA,
                                   channel_width_um=channel_width_um,
                                   flow_rate_ul_s=flow_rate_ul_s,
                                   viscosity_mpa_s=viscosity_mpa_s, pixel_size_um=pixel_size_um)
        segs = _labelled_isoelastics(segs, xlim, ylim)
        lut_note = lut_note or (f"lines of equal Young's modulus from the look-up table "
                                f"{lut.identifier}, labelled in kPa")
    finite_values = values[np.isfinite(values)] if values is not None else np.array([])
    span = list(segs) + list(finite_values)
    norm = mcolors.Normalize(min(span), max(span)) if span else mcolors.Normalize(0, 1)
    if values is not None:
        sc = ax.scatter(a[ok], d[ok], c=values, cmap=cmap, norm=norm, s=14, label=label,
                        zorder=3, edgecolors="k", linewidths=0.3)
        unit = " [kPa]" if color.endswith("_pa") else ""
        cbar = fig.colorbar(sc, ax=ax, label=MEASURE_LABELS.get(color, color + unit))
        for level in segs:
            cbar.ax.axhline(level, color="k", lw=0.6)
    else:
        ax.scatter(a[ok], d[ok], s=14, color=color or PALETTE[0], alpha=0.8,
                   label=label or "events", zorder=3)
    _draw_isoelastics(ax, segs, cmap, norm, xlim, ylim)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel(MEASURE_LABELS["area_um"])
    ax.set_ylabel(MEASURE_LABELS["deform"])
    if values is None:
        legend_outside(ax)
    add_note(fig, lut_note)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def _data_window(a, d):
    """Axes limits that frame the events with a margin (D from 0)."""
    if not len(a):
        return (0.0, 300.0), (0.0, 0.05)
    pad_a = 0.1 * max(np.ptp(a), 2.0)
    top = float(d.max())
    return (float(a.min() - pad_a), float(a.max() + pad_a)), (0.0, 1.15 * top if top > 0 else 0.05)


def _label_point(segs, xlim, ylim):
    """Where a line leaves the plot on the right (else its rightmost visible point), or None."""
    xr = xlim[1] - 1e-6 * (xlim[1] - xlim[0])
    (x1, y1), (x2, y2) = segs[:, 0].T, segs[:, 1].T
    span = (np.minimum(x1, x2) <= xr) & (np.maximum(x1, x2) >= xr) & (x1 != x2)
    with np.errstate(invalid="ignore", divide="ignore"):
        y = y1 + (xr - x1) * (y2 - y1) / (x2 - x1)
    y = y[span & (y >= ylim[0]) & (y <= ylim[1])]
    if len(y):
        return xr, float(y[0])
    pts = segs.reshape(-1, 2)
    vis = pts[(pts[:, 0] >= xlim[0]) & (pts[:, 0] <= xlim[1]) & (pts[:, 1] >= ylim[0])
              & (pts[:, 1] <= ylim[1])]
    return tuple(vis[np.argmax(vis[:, 0])]) if len(vis) else None


def _crosses(segs, xlim, ylim) -> bool:
    """Whether any segment (m, 2, 2) passes through the rectangle (sampled along each)."""
    if not len(segs):
        return False
    s = np.linspace(0, 1, 17)[None, :, None]
    pts = segs[:, :1, :] + s * (segs[:, 1:, :] - segs[:, :1, :])
    inside = ((pts[..., 0] >= xlim[0]) & (pts[..., 0] <= xlim[1]) & (pts[..., 1] >= ylim[0])
              & (pts[..., 1] <= ylim[1]))
    return bool(inside.any())


def _labelled_isoelastics(segs, xlim, ylim, min_gap: float = 0.04) -> dict:
    """{level: (segments, label point)} of the lines that cross the plot and whose label does
    not crowd the label of a lower level (closer than ``min_gap`` of the axes height): a line
    is drawn only with its label, so none covers another unnamed."""
    out, placed = {}, []
    for level in sorted(segs):
        s = segs[level]
        if not _crosses(s, xlim, ylim):
            continue
        at = _label_point(s, xlim, ylim)
        if at is None:
            continue
        frac = (at[1] - ylim[0]) / (ylim[1] - ylim[0])
        if any(abs(frac - p) < min_gap for p in placed):
            continue
        placed.append(frac)
        out[level] = (s, at)
    return out


def _draw_isoelastics(ax, segs, cmap, norm, xlim, ylim) -> None:
    """Isoelastic lines ({level: (segments, label point)}) in the colour of their modulus,
    labelled in kPa at the right edge."""
    import matplotlib.collections as mcoll

    for level, (s, (x, y)) in segs.items():
        col = cmap(norm(level))
        ax.add_collection(mcoll.LineCollection(s, colors=[col], linewidths=1.2, zorder=2,
                                               gid=REFERENCE_GID))
        ax.annotate(f"{level:g} kPa", (x, y), xytext=(-2, 2), textcoords="offset points",
                    ha="right", va="bottom", fontsize=7, color=col, zorder=4,
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none",
                          "alpha": 0.7})


# ----------------------------------------------------------------------------
# curves
# ----------------------------------------------------------------------------
def curves_with_fits(events: pd.DataFrame, *, inlet_x_um: float = 0.0,
                     fits: dict | None = None, measures: Sequence[str] = ("deform",
                                                                          "inert_ratio_sq"),
                     window_x_um: tuple = (50.0, 300.0), max_tracks: int = 8, axes=None,
                     title: str = "", what: str = "cells"):
    """D(x) and I²(x) of tracked cells (or simulated curves) with Kelvin–Voigt fits.

    ``events``: rows with ``pos_x`` [µm] (or ``x_um``), ``track_id`` (or
    ``run_id``) and the measure columns. ``fits``: {measure: table indexed
    by track id with ``tau_s``, ``eps1``, ``eps2``, ``velocity_m_s``,
    ``identified`` and optionally ``emodulus_pa``, ``eta_a_pa_s``} (the
    output of :func:`rtdc_analysis.relax.fit_tracks` / ``analyse_tracks``);
    a fit is drawn over the window as ε1 + ε2·exp(−(x − x_inlet)/(v·τ)) —
    the fit clock is time since the inlet at constant speed — solid when
    identified, dotted when not. One colour per track, named in the legend
    with its E_a and η_a; the fit window is shaded only on panels with fits.
    The first ``max_tracks`` tracks are drawn (≤ 8, one palette colour
    each) and a note says how many were left out.
    """
    fits = fits or {}
    if axes is None:
        fig, axes = new_figure(1, len(measures), width_in=4.3 * len(measures) + 3.4,
                               height_in=4.6, squeeze=False)
        axes = axes[0]
    else:
        fig = axes[0].figure
    xcol = "pos_x" if "pos_x" in events else "x_um"
    idcol = "track_id" if "track_id" in events else "run_id"
    ev = events[events[idcol].astype(str) != "-1"] if idcol in events else events
    all_ids = list(pd.unique(ev[idcol]))
    ids = all_ids[:min(max_tracks, len(PALETTE))]
    fitted = [m for m in measures if fits.get(m) is not None]
    handles, labels = [], []
    for k, tid in enumerate(ids):
        sub = ev[ev[idcol] == tid].sort_values(xcol)
        x = sub[xcol].to_numpy(float) - inlet_x_um
        for ax, measure in zip(axes, measures):
            h, = ax.plot(x, _strain(sub, measure), "o--", ms=3, lw=0.7, color=color(k),
                         alpha=0.85)
            _draw_track_fit(ax, fits.get(measure), tid, window_x_um, color(k))
        handles.append(h)
        labels.append(_track_label(tid, fits, fitted, what))
    for ax, measure in zip(axes, measures):
        reference_lines(ax)
        if measure in fitted:
            ax.axvspan(*window_x_um, color="0.92", zorder=0)
        ax.set_xlabel("distance after the channel inlet x [µm]")
        ax.set_ylabel(MEASURE_LABELS.get(measure, measure))
        ax.set_title(MEASURE_LABELS.get(measure, measure).split(" [")[0]
                     + (" with Kelvin–Voigt fits" if measure in fitted else " (not fitted)"),
                     fontsize=9)
    key = [("measured (symbols)", {"marker": "o", "ls": "--", "lw": 0.7, "ms": 3,
                                   "color": "0.3"}),
           ("channel inlet and outlet", REFERENCE)]
    if fitted:
        key += [("Kelvin–Voigt fit, τ identified", {**FIT_LINE[True], "color": "0.3"}),
                ("fit, τ not identified", {**FIT_LINE[False], "color": "0.3"}),
                (f"fit window {window_x_um[0]:g}–{window_x_um[1]:g} µm", "patch:0.92")]
    kh, kl = key_handles(key)
    legend_outside(fig, handles + kh, labels + kl)
    add_note(fig, shown_note(len(ids), len(all_ids), what, f"the first {len(ids)} by id"))
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def _draw_track_fit(ax, fit_table, tid, window_x_um, col) -> None:
    if fit_table is None or tid not in fit_table.index:
        return
    f = fit_table.loc[tid]
    if not (np.isfinite(f["tau_s"]) and np.isfinite(f["velocity_m_s"])):
        return
    xs = np.linspace(window_x_um[0], window_x_um[1], 100)
    t = xs * 1e-6 / f["velocity_m_s"]
    ax.plot(xs, f["eps1"] + f["eps2"] * np.exp(-t / f["tau_s"]), color=col,
            **FIT_LINE[bool(f.get("identified", True))])


def _track_label(tid, fits, fitted, what) -> str:
    """'cell 3: E_a 1.47 kPa, η_a 0.30 Pa s' (or 'τ not identified') from the first fit table."""
    name = {"cells": "cell", "tracks": "track", "runs": "run"}.get(what, what)
    label = f"{name} {tid}"
    table = fits.get(fitted[0]) if fitted else None
    if table is None or tid not in table.index:
        return label
    f = table.loc[tid]
    parts = []
    if "emodulus_pa" in f and np.isfinite(f["emodulus_pa"]):
        parts.append(f"E_a {kpa(f['emodulus_pa']):.2f} kPa")
    if not bool(f.get("identified", True)):
        parts.append("τ not identified")
    elif "eta_a_pa_s" in f and np.isfinite(f["eta_a_pa_s"]):
        parts.append(f"η_a {f['eta_a_pa_s']:.2f} Pa s")
    elif np.isfinite(f.get("tau_s", np.nan)):
        parts.append(f"τ {1e3 * f['tau_s']:.2f} ms")
    return label + (": " + ", ".join(parts) if parts else "")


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
                label = parameter_text(color_by, cv)
            ax.plot(run[x], _strain(run, measure), ls, lw=1.1,
                    color=cmap(k / max(1, len(cvals) - 1)), label=label)
        reference_lines(ax, inlet_outlet_um, label=None)
        ax.set_xlabel("channel position x [µm]")
        ax.set_ylabel(MEASURE_LABELS.get(measure, measure))
        if fv is not None:
            ax.set_title(parameter_text(facet_by, fv), fontsize=9)
    handles, labels = axes[0].get_legend_handles_labels()
    kh, kl = key_handles([("channel inlet and outlet", REFERENCE)] + [
        (parameter_text(style_by, sv), {"ls": styles[i % 4], "color": "0.3"})
        for i, sv in enumerate(svals) if sv is not None])
    legend_outside(fig, handles + kh, labels + kl)
    if title:
        fig.suptitle(title, fontsize=10)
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
        ax.plot(cc[:, 0], cc[:, 1], color=color or PALETTE[0], lw=1.0,
                label=(label or "cell contour") if k == 0 else None)
    reference_lines(ax)
    ax.set_aspect("equal")
    ax.set_xlabel("channel position x [µm]")
    ax.set_ylabel("y [µm]")
    legend_outside(ax)
    return fig


# ----------------------------------------------------------------------------
# per-track fits (the figure of ``rtdc-analysis fit``)
# ----------------------------------------------------------------------------
_STRAIN_SYMBOL = {"inert_ratio_sq": "I²", "deform_even": "D_even", "deform_odd": "D_odd",
                  "deform": "D"}


def track_fits_grid(events: pd.DataFrame, results: pd.DataFrame, *, inlet_x_um: float,
                    measure: str = "inert_ratio_sq", window_x_um: tuple = (50.0, 300.0),
                    max_tracks: int = 16, ncols: int = 4):
    """Strain against time since the inlet with the fitted curve, one panel per track.

    Only tracks with sightings get a panel (the first ``max_tracks`` by
    track id; a note says how many were left out); None when no track has
    any. Every sighting is inside its panel's axes; the fitted ones are
    coloured, the others grey; the fit is solid when τ is identified and
    dotted when not.
    """
    import warnings

    from rtdc_analysis import relax

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", relax.StrainMeasureWarning)
        strain = np.asarray(relax.strain_measure(events, measure), float)
    track = events["track_id"].to_numpy()
    has_data = [tid for tid in results.index
                if np.isfinite(strain[track == tid]).any()]
    ids = has_data[:max_tracks]
    if not ids:
        return None
    ncol = min(ncols, len(ids))
    nrow = int(np.ceil(len(ids) / ncol))
    fig, axes = new_figure(nrow, ncol, width_in=3.1 * ncol + 2.2, height_in=2.5 * nrow + 0.6,
                           squeeze=False)
    symbol = _STRAIN_SYMBOL.get(measure, measure)
    x_rel = events["pos_x"].to_numpy(float) - inlet_x_um
    time = events["time"].to_numpy(float)
    for ax, tid in zip(axes.flat, ids):
        _track_fit_panel(ax, results.loc[tid], tid, time[track == tid], x_rel[track == tid],
                         strain[track == tid], window_x_um, symbol)
    for ax in list(axes.flat)[len(ids):]:
        fig.delaxes(ax)
    handles, labels = key_handles([
        (f"in the fit window ({window_x_um[0]:g}–{window_x_um[1]:g} µm after the inlet)",
         {"marker": "o", "ls": "none", "ms": 3, "color": PALETTE[0]}),
        ("outside the fit window (not fitted)", {"marker": "o", "ls": "none", "ms": 3,
                                                 "color": "0.6"}),
        ("Kelvin–Voigt fit, τ identified", {**FIT_LINE[True], "color": PALETTE[3]}),
        ("fit, τ not identified", {**FIT_LINE[False], "color": PALETTE[3]})])
    legend_outside(fig, handles, labels)
    fig.suptitle(f"Kelvin–Voigt fits of {symbol} per track", fontsize=10)
    add_note(fig, shown_note(len(ids), len(has_data), "tracks with sightings",
                             f"the first {len(ids)} by track id"),
             shown_note(len(has_data), len(results), "tracks have sightings", ""))
    return fig


def _track_fit_panel(ax, row, tid, time, x_rel, strain, window_x_um, symbol) -> None:
    from rtdc_analysis import relax

    t_ms = (time - row["t_inlet_s"]) * 1e3 if np.isfinite(row.get("t_inlet_s", np.nan)) \
        else (time - np.nanmin(time)) * 1e3
    inside = (x_rel >= window_x_um[0]) & (x_rel <= window_x_um[1])
    ax.plot(t_ms[~inside], strain[~inside], "o", ms=3, color="0.6")
    ax.plot(t_ms[inside], strain[inside], "o", ms=3, color=PALETTE[0])
    identified = bool(row.get("identified", False))
    if np.isfinite(row.get("tau_s", np.nan)) and inside.any():
        tt = np.linspace(t_ms[inside].min(), t_ms[inside].max(), 200)
        fit = relax.kelvin_voigt(tt * 1e-3, row["eps1"], row["eps2"], row["tau_s"])
        ax.plot(tt, fit, color=PALETTE[3], **FIT_LINE[identified])
    tau = row.get("tau_s", np.nan)
    status = "" if identified else " (not identified)"
    tau_text = f"τ = {tau * 1e3:.3g} ms" if np.isfinite(tau) else "no fit"
    ax.set_title(f"track {tid}: {tau_text}{status}", fontsize=8)
    ax.set_xlabel("time since the inlet t [ms]", fontsize=8)
    ax.set_ylabel(f"{symbol} [1]", fontsize=8)


from rtdc_analysis.plotcharts import (  # noqa: F401,E402  (re-exported)
    MEASURE_MARKERS,
    STABILITY_STYLE,
    _dodge,
    _error_bars,
    _finite,
    _kpa_column,
    _viscosity_series,
    error_cost_chart,
    plot_chip_flow,
    relaxation_fits_chart,
    stability_category,
    stability_map,
    viscosity_chart,
    viscosity_panels,
    volume_error_chart,
)
