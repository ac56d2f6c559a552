"""Charts of sweeps and of the closed loop: viscosity against the truth (Fig. 3.12),
relaxation fits, volume error (Fig. 3.13), error and cost, stability maps, chip flow.

Re-exported by :mod:`rtdc_analysis.plots`.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import pandas as pd

from rtdc_analysis.plotstyle import (
    CLIP_NOTE_GID,
    FIT_LINE,
    FIT_MARKER,
    MEASURE_LABELS,
    PALETTE,
    REFERENCE,
    REFERENCE_GID,
    _figure_of,
    _pct,
    _value_ticks,
    add_note,
    color,
    key_handles,
    legend_outside,
    line_of_agreement,
    new_figure,
    reference_lines,
    shown_note,
)


# ----------------------------------------------------------------------------
# charts
# ----------------------------------------------------------------------------
#: marker of each strain measure in the viscosity charts
MEASURE_MARKERS = {"inert_ratio_sq": "o", "deform_even": "s", "deform_odd": "^"}


def viscosity_chart(rows: pd.DataFrame, *, corrected: pd.Series | None = None, ax=None,
                    title: str = "apparent against true cell viscosity"):
    """η_a against the true η per strain measure, with η_corr and the line of agreement
    (Fig. 3.12b).

    ``rows``: columns ``measure``, ``eta_true_pa_s``, ``eta_a_pa_s`` (and
    optionally ``eta_a_err_low``/``eta_a_err_high`` for error bars, e.g. the
    spread over noise realisations; ``identified``: unidentified fits are
    drawn as open markers; ``eta_corr_pa_s``: η_corr of the I² rows);
    ``corrected``: η_corr of the I² rows, in their order (instead of the
    column). The series are set slightly apart along x so that none hides
    another; η_corr ≤ 0 cannot be drawn on the log axis and is counted in a
    note.
    """
    from rtdc_analysis.closedloop import FIT_MEASURES

    fig, ax = _figure_of(ax, width_in=7.4, height_in=4.4)
    groups = list(rows.groupby("measure", sort=False))
    i2 = rows[rows["measure"] == "inert_ratio_sq"]
    if corrected is None and "eta_corr_pa_s" in rows and i2["eta_corr_pa_s"].notna().any():
        corrected = i2["eta_corr_pa_s"]
    n_series = len(groups) + (corrected is not None)
    for k, (measure, sub) in enumerate(groups):
        ident = (sub["identified"].astype(bool).to_numpy() if "identified" in sub
                 else np.ones(len(sub), bool))
        for flag in (True, False):
            part = sub[ident == flag]
            if not len(part):
                continue
            ax.errorbar(_dodge(part["eta_true_pa_s"], k, n_series), part["eta_a_pa_s"],
                        yerr=_error_bars(part, "eta_a_pa_s"), fmt=MEASURE_MARKERS.get(measure, "o"),
                        ms=5, capsize=2, lw=0.8, color=color(k), alpha=0.85,
                        label=f"η_a from {FIT_MEASURES.get(measure, measure)}"
                        + ("" if flag else ", τ not identified"), **FIT_MARKER[flag])
    notes = []
    if corrected is not None:
        corrected = np.asarray(corrected, float)
        pos = corrected > 0
        if (~pos & np.isfinite(corrected)).any():
            notes.append(f"{int((~pos & np.isfinite(corrected)).sum())} η_corr ≤ 0 not shown "
                         "(log axis)")
        ax.plot(_dodge(i2["eta_true_pa_s"], len(groups), n_series)[pos], corrected[pos], "x",
                ms=6, color=color(len(groups)), label="η_corr (η_a of I², corrected by the "
                "regression)")
    lo = np.nanmin(rows["eta_true_pa_s"]) / 2
    hi = np.nanmax(rows["eta_true_pa_s"]) * 2
    line_of_agreement(ax, lo, hi, "η_a = η")
    ax.set_xscale("log")
    ax.set_yscale("log")  # η_a = E_a·τ_a > 0; negative η_corr are left out (see the maps)
    ax.set_xlabel("true cell viscosity η [Pa s]")
    ax.set_ylabel("apparent viscosity η_a [Pa s]")
    handles, labels = ax.get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: (not labels[i].startswith("η_a from"),
                                                      not labels[i].startswith("η_corr"), i))
    legend_outside(ax, [handles[i] for i in order], [labels[i] for i in order])
    add_note(fig, *notes)
    ax.set_title(title, fontsize=10)
    return fig


def _dodge(x, k: int, n: int) -> np.ndarray:
    """Series k of n set apart by a few per cent along a log x axis."""
    return np.asarray(x, float) * np.exp(0.06 * (k - (n - 1) / 2))


def _error_bars(part: pd.DataFrame, col: str):
    if "eta_a_err_low" not in part or "eta_a_err_high" not in part:
        return None
    return np.clip(np.vstack([part[col] - part["eta_a_err_low"],
                              part["eta_a_err_high"] - part[col]]), 0, None)


def relaxation_fits_chart(curves: dict, fits: dict, *,
                          measures: Sequence[str] = ("inert_ratio_sq", "deform_even",
                                                     "deform_odd"),
                          window_x_um: tuple = (50.0, 300.0), inlet_x_um: float = 0.0,
                          title: str = ""):
    """Simulated strain curves over the time since the inlet with their fits (seed Fig. 3.12a).

    ``curves``: {label: measures table with ``time_s``, ``x_um`` and the strain
    columns}; ``fits``: {label: table of
    :func:`rtdc_analysis.closedloop.fit_passage_curves` (one row per
    measure)}. One palette colour per run, named in the figure's legend;
    thin dashed: the simulated curve; circles: the fitted samples; thick: the
    fit ε1 + ε2·exp(−t/τ) over the fit window, solid when τ is identified and
    dotted when not; grey dashed: the channel inlet and outlet. τ_a of each
    fit is in the panel's own legend.
    """
    from rtdc_analysis.closedloop import FIT_MEASURES
    from rtdc_analysis.passages import crossing_time
    from rtdc_analysis.relax import strain_measure

    labels = list(curves)[:len(PALETTE)]
    fig, axes = new_figure(1, len(measures), width_in=4.0 * len(measures) + 2.4,
                           height_in=4.0, squeeze=False)
    axes = axes[0]
    t_out = []
    for k, label in enumerate(labels):
        m = curves[label]
        t = m["time_s"].to_numpy(float)
        x = m["x_um"].to_numpy(float) - inlet_x_um
        t0 = crossing_time(t, x, 0.0)
        t_out.append(1e3 * (crossing_time(t, x, 300.0) - t0))
        tt = 1e3 * (t - t0)
        win = (x >= window_x_um[0]) & (x <= window_x_um[1])
        f = fits.get(label)
        for ax, measure in zip(axes, measures):
            y = strain_measure(m, measure)
            ax.plot(tt, y, "--", color=color(k), lw=0.9)
            ax.plot(tt[win], y[win], "o", ms=2.5, mfc="none", color=color(k), alpha=0.6)
            row = f[f["measure"] == measure] if f is not None else []
            if len(row) and np.isfinite(row["tau_s"].iloc[0]) and win.any():
                r = row.iloc[0]
                ident = bool(r.get("identified", True))
                ts = np.linspace(t[win].min() - t0, t[win].max() - t0, 120)
                ax.plot(1e3 * ts, r["eps1"] + r["eps2"] * np.exp(-ts / r["tau_s"]),
                        color=color(k), label=f"τ_a = {1e3 * r['tau_s']:.3g} ms"
                        + ("" if ident else " (not identified)"), **FIT_LINE[ident])
    t_out = [v for v in t_out if np.isfinite(v)]
    for ax, measure in zip(axes, measures):
        reference_lines(ax, (0.0, float(np.median(t_out))) if t_out else (0.0,), label=None)
        ax.set_xlabel("time since the channel inlet t [ms]")
        ax.set_ylabel(MEASURE_LABELS.get(measure, FIT_MEASURES.get(measure, measure)))
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6.5, loc="upper right", title="fits", title_fontsize=6.5)
    handles, names = key_handles([(lb, {"color": color(k), "lw": 1.6})
                                  for k, lb in enumerate(labels)] + [
        ("simulated curve", {"ls": "--", "lw": 0.9, "color": "0.3"}),
        ("fitted samples", {"marker": "o", "ls": "none", "mfc": "none", "ms": 3,
                            "color": "0.3"}),
        ("Kelvin–Voigt fit, τ identified", {**FIT_LINE[True], "color": "0.3"}),
        ("fit, τ not identified", {**FIT_LINE[False], "color": "0.3"}),
        ("channel inlet and outlet", REFERENCE)])
    legend_outside(fig, handles, names)
    add_note(fig, shown_note(len(labels), len(curves), "runs", "one colour each"))
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def _viscosity_series(ax, sub, eta_col, k, label, marker="o", n_series: int = 1) -> None:
    """η_a of rows ``sub`` against the true η: filled when τ is identified, open when not;
    series k of ``n_series`` set a few per cent apart along x so that none hides another."""
    ident = (sub["identified"].astype(bool).to_numpy() if "identified" in sub
             else np.ones(len(sub), bool))
    for flag in (True, False):
        part = sub[ident == flag]
        if not len(part):
            continue
        yerr = None
        if "eta_a_err_low" in part and "eta_a_err_high" in part:
            yerr = np.clip(np.vstack([part[eta_col] - part["eta_a_err_low"],
                                      part["eta_a_err_high"] - part[eta_col]]), 0, None)
        ax.errorbar(_dodge(part["eta_true_pa_s"], k, n_series), part[eta_col], yerr=yerr,
                    capsize=2, fmt=marker,
                    ms=5, color=color(k), lw=0.8, label=label + ("" if flag else
                                                                 ", τ not identified"),
                    **FIT_MARKER[flag])


def viscosity_panels(rows: pd.DataFrame, *, corrected=None, reference: dict | None = None,
                     eta_a_column: str = "eta_a_pa_s", title: str = ""):
    """Fig. 3.12b: η_a of I², D_even, D_odd at the reference cell, then η_a(I²) over the
    true η coloured by the radius and by Young's modulus.

    ``rows``: :func:`rtdc_analysis.closedloop.viscosity_rows` (``measure``,
    ``radius_um``, ``emodulus_pa``, ``eta_true_pa_s``, ``eta_a_column``;
    optional ``identified`` — unidentified fits are drawn as open markers —
    and ``eta_a_err_low``/``eta_a_err_high``); ``corrected``: η_corr of the
    I² rows (same order); ``reference``: the cell of the left panel, default
    r = 5 µm, E = 1500 Pa. The radius and modulus panels are drawn only when
    the rows hold more than one radius (modulus) at the reference modulus
    (radius); a note says which panel was left out and why.
    """
    from rtdc_analysis.closedloop import FIT_MEASURES

    ref = {"radius_um": 5.0, "emodulus_pa": 1500.0, **(reference or {})}
    i2 = rows[rows["measure"] == "inert_ratio_sq"].reset_index(drop=True)
    corr = None if corrected is None else np.asarray(corrected, float)
    sweeps, notes = [], []
    for by, fixed, unit, scale, sym in (("radius_um", "emodulus_pa", "µm", 1.0, "r"),
                                        ("emodulus_pa", "radius_um", "kPa", 1e-3, "E")):
        sel = np.isclose(i2[fixed].to_numpy(float), ref[fixed])
        values = sorted(i2.loc[sel, by].unique())
        if len(values) > 1:
            sweeps.append((by, fixed, unit, scale, sym, sel, values[:len(PALETTE)]))
        else:
            notes.append(f"no panel over {sym}: the runs hold one {sym} "
                         f"({', '.join(f'{scale * v:g}' for v in values) or 'none'} {unit})")
    n = 1 + len(sweeps)
    fig, axes = new_figure(1, n, width_in=4.3 * n + 0.6, height_in=4.4, squeeze=False)
    axes = axes[0]
    at_ref = np.isclose(rows["radius_um"].to_numpy(float), ref["radius_um"]) & np.isclose(
        rows["emodulus_pa"].to_numpy(float), ref["emodulus_pa"])
    groups = list(rows[at_ref].groupby("measure", sort=False))
    for k, (measure, sub) in enumerate(groups):
        _viscosity_series(axes[0], sub, eta_a_column, k,
                          f"η_a from {FIT_MEASURES.get(measure, measure)}",
                          MEASURE_MARKERS.get(measure, "o"), len(groups))
    axes[0].set_title(f"r = {ref['radius_um']:g} µm, E = {ref['emodulus_pa'] / 1e3:g} kPa",
                      fontsize=9)
    n_neg = 0
    for ax, (by, fixed, unit, scale, sym, sel, values) in zip(axes[1:], sweeps):
        for k, v in enumerate(values):
            part = sel & np.isclose(i2[by].to_numpy(float), v)
            _viscosity_series(ax, i2[part], eta_a_column, k, f"{sym} = {scale * v:g} {unit}",
                              n_series=len(values))
            if corr is not None:
                c = corr[part]
                ok = c > 0
                n_neg += int((np.isfinite(c) & ~ok).sum())
                ax.plot(_dodge(i2.loc[part, "eta_true_pa_s"], k, len(values))[ok], c[ok],
                        "x--", lw=0.8, color=color(k))
        fixed_label = (f"E = {ref[fixed] / 1e3:g} kPa" if fixed == "emodulus_pa"
                       else f"r = {ref[fixed]:g} µm")
        ax.set_title(f"η_a from I², {fixed_label}", fontsize=9)
        if corr is not None:
            h, lb = ax.get_legend_handles_labels()
            kh, kl = key_handles([("η_corr (regression), same colour", {
                "marker": "x", "ls": "--", "lw": 0.8, "color": "0.3"})])
            ax.legend(h + kh, lb + kl, fontsize=7)
    if n_neg:
        notes.append(f"{n_neg} η_corr ≤ 0 not shown (log axis)")
    notes.append("series set a few per cent apart along η so that none hides another; "
                 "open markers: τ not identified")
    lo = np.nanmin(rows["eta_true_pa_s"]) / 2
    hi = np.nanmax(rows["eta_true_pa_s"]) * 2
    for ax in axes:
        line_of_agreement(ax, lo, hi, "η_a = η")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("true cell viscosity η [Pa s]")
        ax.set_ylabel("apparent viscosity η_a = E·τ_a [Pa s]")
        if ax.get_legend() is None:
            ax.legend(fontsize=7)
    add_note(fig, *notes)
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
        ax.plot(e["x_um"], 100 * e["volume_error"], color=color(k), lw=1.1, label=label)
        if "volume_change" in e:
            ax.plot(e["x_um"], 100 * e["volume_change"], ":", color=color(k), lw=1)
    reference_lines(ax, inlet_outlet_um)
    ax.axhline(0, color="0.3", lw=0.6, gid=REFERENCE_GID)
    ax.set_xlabel("channel position x [µm]")
    ax.set_ylabel("volume error (V_rot − V₀)/V₀ [%]")
    handles, labels = ax.get_legend_handles_labels()
    kh, kl = key_handles([("the simulator's own volume change (dotted)",
                           {"ls": ":", "color": "0.3"})])
    legend_outside(ax, handles + kh, labels + kl)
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
        ax.plot(xs, scale * med_abs, "o-", color=color(k), label=f"{label} |error|")
        ax.fill_between(xs, scale * lo, scale * hi, color=color(k), alpha=0.15)
        ax.plot(xs, scale * bias, "x:", color=color(k), label=f"{label} bias (median)")
    ax.axhline(0, color="0.4", lw=0.6, gid=REFERENCE_GID)
    if percent and ylim_percent is not None:
        lo_y, hi_y = ax.get_ylim()
        if lo_y < ylim_percent[0] or hi_y > ylim_percent[1]:
            ax.set_ylim(max(lo_y, ylim_percent[0]), min(hi_y, ylim_percent[1]))
            ax.text(0.01, 0.01, f"axis clipped at {ylim_percent[0]:g}…{ylim_percent[1]:g} %",
                    transform=ax.transAxes, fontsize=6, color="0.4", gid=CLIP_NOTE_GID)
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
    handles, labels = ax.get_legend_handles_labels()
    for other in fig.axes:
        if other is not ax and other.get_shared_x_axes().joined(ax, other):
            h2, l2 = other.get_legend_handles_labels()
            handles, labels = handles + h2, labels + l2
    ax.legend(handles, labels, fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.16),
              ncol=2, frameon=False)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


#: colours and markers of the stability-map categories
STABILITY_STYLE = {
    "ok": (PALETTE[2], "o"),
    "not identified": (PALETTE[1], "s"),
    "negative η_corr": (PALETTE[4], "v"),
    "failed": (PALETTE[3], "X"),
    "not implemented": ("0.6", "P"),
}


def _kpa_column(col: str, label: str | None):
    """(scale, label) of an axis: moduli (columns ending in ``emodulus_pa``) in kPa."""
    if str(col).endswith("emodulus_pa"):
        return 1e-3, (label or "Young's modulus E [Pa]").replace("[Pa]", "[kPa]")
    return 1.0, label or col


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
    xs_scale, xlabel = _kpa_column(x, xlabel)
    ys_scale, ylabel = _kpa_column(y, ylabel)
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
            xv = xs_scale * (xv * (1 + 0.025 * k) if logx else xv + 0.012 * span * k)
            ax.scatter(xv, ys_scale * part[y].to_numpy(float), color=col, marker=mk, s=40,
                       label=cat, edgecolors="k", linewidths=0.3)
        if logx:
            ax.set_xscale("log")
        if logy:
            ax.set_yscale("log")
        _value_ticks(ax, xs_scale * np.sort(table[x].dropna().unique()))
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if fv is not None:
            ax.set_title(f"{facet_by} = {fv:g}" if isinstance(fv, (int, float)) else str(fv),
                         fontsize=9)
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    legend_outside(fig, handles, labels)
    if note and note in table:
        reasons = table.loc[table[category] != "ok", note].astype(str)
        reasons = reasons[reasons != ""].str.slice(0, 90).value_counts().head(3)
        if len(reasons):
            add_note(fig, *(f"{n}×  {r}" for r, n in reasons.items()))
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
    """Fig. 3.3-like figure of a :class:`~rtdc_analysis.sim.chip.ChipFlow`: top, the chip mid-plane speed
    with streamlines; bottom, the ROI close-up with speed and streamlines above y = 0 and the pressure
    with isobars below.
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
