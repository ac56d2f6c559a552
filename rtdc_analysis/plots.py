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

#: axis labels of the measures, with units ("[1]": a ratio of two lengths or areas)
MEASURE_LABELS = {
    "deform": "deformation D [1]",
    "inert_ratio_sq": "squared inertia ratio I² [1]",
    "inert_ratio_raw": "inertia ratio I [1]",
    "deform_even": "D_even [1]",
    "deform_odd": "D_odd [1]",
    "area_um": "area [µm²]",
    "volume_rot": "rotational volume [µm³]",
    "emodulus_pa": "Young's modulus E_a [kPa]",
}

#: the parameters a sweep varies: (symbol, unit of the label, factor from the column's unit)
PARAMETER_LABELS = {
    "viscosity_pa_s": ("η", "Pa s", 1.0),
    "emodulus_pa": ("E", "kPa", 1e-3),
    "radius_um": ("r", "µm", 1.0),
    "mesh_level": ("mesh level", "", 1.0),
    "frame_rate_hz": ("frame rate", "Hz", 1.0),
}


def parameter_text(name: str, value) -> str:
    """'η = 0.25 Pa s', 'E = 1.5 kPa' for a column name and value (else 'name = value')."""
    sym, unit, scale = PARAMETER_LABELS.get(name, (name, "", 1.0))
    try:
        text = f"{scale * float(value):g}"
    except (TypeError, ValueError):
        text = str(value)
    return f"{sym} = {text}" + (f" {unit}" if unit else "")


# ----------------------------------------------------------------------------
# the one style of every figure
# ----------------------------------------------------------------------------
#: categorical colours, safe for colour-blind readers (Okabe & Ito 2008); one per series
PALETTE = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#000000",
           "#F0E442")
#: sequential colour map for a quantity (perceptually uniform, colour-blind safe)
SEQUENTIAL = "viridis"
#: reference lines (channel inlet and outlet, lines of agreement): grey, clearly dashed
REFERENCE = {"color": "0.45", "ls": (0, (6, 4)), "lw": 1.0}
#: fitted curves: identified fits solid, unidentified ones dotted and thinner
FIT_LINE = {True: {"ls": "-", "lw": 1.8}, False: {"ls": (0, (1.5, 1.5)), "lw": 1.3}}
#: markers of identified (filled) and unidentified (open) fitted values
FIT_MARKER = {True: {}, False: {"mfc": "none"}}
#: the note under a figure (what is left out, what the lines are)
NOTE_STYLE = {"fontsize": 7.5, "color": "0.25"}
#: ``gid`` of artists that only mark a reference (not data): the style audit skips them
REFERENCE_GID = "reference"
#: ``gid`` of a text in an axes saying that the axes leaves data out on purpose
CLIP_NOTE_GID = "clip-note"


def color(k: int) -> str:
    """The k-th categorical colour of :data:`PALETTE` (cycling)."""
    return PALETTE[k % len(PALETTE)]


def new_figure(nrows: int = 1, ncols: int = 1, *, width_in: float = 6.4,
               height_in: float = 4.2, **kw):
    """A pyplot-free figure and its axes (``squeeze`` as in matplotlib), in the house style.

    The axes cycle through :data:`PALETTE`; constrained layout keeps titles,
    legends outside the axes and notes (:func:`add_note`) from overlapping.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    axes = fig.subplots(nrows, ncols, **kw)
    for ax in np.atleast_1d(axes).ravel():
        _style_axes(ax)
    return fig, axes


def _style_axes(ax) -> None:
    ax.set_prop_cycle(color=list(PALETTE))
    ax.tick_params(labelsize=8)


def _figure_of(ax, **kw):
    if ax is None:
        fig, ax = new_figure(**kw)
        return fig, ax
    return ax.figure, ax


def add_note(fig, *lines: str) -> None:
    """Notes under the figure (what is left out, what a symbol means); never over the data.

    Repeated calls add lines; empty ones are dropped.
    """
    lines = [ln for ln in lines if ln]
    if not lines:
        return
    fig._rtdc_notes = getattr(fig, "_rtdc_notes", []) + lines
    fig.supxlabel("\n".join(fig._rtdc_notes), x=0.01, ha="left", **NOTE_STYLE)


def shown_note(n_shown: int, n_total: int, what: str, how: str = "") -> str:
    """'8 of 25 cells shown (the first by track id)', or '' when nothing is left out."""
    if n_shown >= n_total:
        return ""
    return f"{n_shown} of {n_total} {what} shown" + (f" ({how})" if how else "")


def reference_lines(ax, xs=(0.0, 300.0), *, label: str | None = "channel inlet and outlet",
                    vertical: bool = True) -> None:
    """Dashed grey reference lines (by default the channel inlet and outlet)."""
    draw = ax.axvline if vertical else ax.axhline
    for k, xv in enumerate(xs):
        draw(xv, gid=REFERENCE_GID, label=label if k == 0 else None, **REFERENCE)


def line_of_agreement(ax, lo: float, hi: float, label: str = "agreement (y = x)") -> None:
    """The dashed grey line y = x from lo to hi."""
    ax.plot([lo, hi], [lo, hi], gid=REFERENCE_GID, label=label, **REFERENCE)


def kpa(value_pa) -> float:
    """Pa → kPa (moduli are shown in kPa everywhere)."""
    return float(value_pa) / 1e3


def legend_outside(target, handles=None, labels=None, *, ncol: int = 1, **kw):
    """A legend beside the data: right of one axes, or right of a whole figure."""
    from matplotlib.figure import Figure

    args = () if handles is None else (handles, labels)
    if isinstance(target, Figure):
        return target.legend(*args, loc="outside right upper", ncol=ncol, fontsize=7.5,
                             frameon=False, **kw)
    return target.legend(*args, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7.5,
                         frameon=False, ncol=ncol, borderaxespad=0.0, **kw)


def key_handles(entries) -> tuple[list, list]:
    """Legend handles of a key: ``entries`` = [(label, Line2D keywords or "patch:<colour>")]."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles, labels = [], []
    for label, style in entries:
        if isinstance(style, str) and style.startswith("patch:"):
            handles.append(Patch(color=style[6:]))
        else:
            handles.append(Line2D([], [], **{"color": "k", **style}))
        labels.append(label)
    return handles, labels


def audit(fig) -> list[str]:
    """What in ``fig`` breaks the house style; [] when nothing does.

    Checked on every axes that shows data (colour bars aside): an x and a y
    label each with a unit in brackets (``[1]`` for ratios), no pixel units,
    moduli in kPa; no empty panel; no data point outside the axes limits (or
    ≤ 0 on a log axis) unless a text of the axes with gid
    :data:`CLIP_NOTE_GID` says so; every colour of the data named in a
    legend of the figure or mapped by a colour bar; colours only from
    :data:`PALETTE`, grey, or the :data:`SEQUENTIAL` map.
    """
    problems = []
    named = _legend_colours(fig)
    has_colorbar = any(_is_colorbar(ax) for ax in fig.axes)
    for i, ax in enumerate(fig.axes):
        if not ax.get_visible() or _is_colorbar(ax):
            continue
        where = f"axes {i}" + (f" ({ax.get_title()!r})" if ax.get_title() else "")
        problems += [f"{where}: {p}" for p in _audit_axes(ax, named, has_colorbar)]
    for cax in (ax for ax in fig.axes if _is_colorbar(ax)):
        label = cax.get_ylabel() or cax.get_xlabel()
        problems += [f"colour bar: {p}" for p in _label_problems(label)]
    return problems


def _label_problems(label: str) -> list[str]:
    if not label:
        return ["no label"]
    if "[" not in label or "]" not in label:
        return [f"label {label!r} has no unit in brackets"]
    if "[px]" in label:
        return [f"label {label!r} in pixels (µm on the camera side)"]
    if "modulus" in label and "[kPa]" not in label:
        return [f"label {label!r}: moduli in kPa"]
    return []


def _audit_axes(ax, named, has_colorbar) -> list[str]:
    from matplotlib.collections import LineCollection, PathCollection, PolyCollection
    from matplotlib.image import AxesImage
    from matplotlib.lines import Line2D

    problems, points, has_area = [], [], False
    data = [a for a in ax.get_children() if a.get_visible() and a.get_gid() != REFERENCE_GID
            and isinstance(a, (Line2D, PathCollection, LineCollection, PolyCollection,
                               AxesImage))]
    for a in data:
        colours = []
        if isinstance(a, Line2D):
            points.append(np.column_stack([np.asarray(a.get_xdata(), float),
                                           np.asarray(a.get_ydata(), float)]))
            colours = [a.get_color()]
        elif isinstance(a, PathCollection):
            points.append(np.asarray(a.get_offsets(), float).reshape(-1, 2))
            if a.get_array() is None:
                colours = list(a.get_facecolors()) or list(a.get_edgecolors())
            elif not has_colorbar:
                problems.append("colour-mapped points without a colour bar")
        elif isinstance(a, LineCollection):
            segs = a.get_segments()
            if segs:
                points.append(np.concatenate(segs))
            if a.get_array() is None:
                colours = list(a.get_colors())
        else:  # images, fill_between, bars: areas
            has_area = True
        for c in colours:
            if not _allowed_colour(c):
                problems.append(f"colour {_hex(c)} is not in the palette")
            elif not _named_colour(c, named):
                problems.append(f"colour {_hex(c)} is named in no legend")
    from matplotlib.patches import Rectangle

    # bars (histograms) are data too
    has_area = has_area or any(isinstance(a, Rectangle) and a.get_visible()
                               and a.get_gid() != REFERENCE_GID and a.get_height() > 0
                               for a in ax.patches)
    pts = np.concatenate(points) if points else np.empty((0, 2))
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts) and not has_area:
        return problems + ["empty panel"]
    for axis, label in (("x", ax.get_xlabel()), ("y", ax.get_ylabel())):
        if not getattr(ax, f"{axis}axis").get_visible():
            continue  # a twin axes: the label is on the axes it shares
        problems += [f"{axis}: {p}" for p in _label_problems(label)]
    if len(pts) and not any(t.get_gid() == CLIP_NOTE_GID for t in ax.texts):
        n_out = int(_outside(ax, pts).sum())
        if n_out:
            problems.append(f"{n_out} of {len(pts)} data points outside the axes")
    return problems


def _outside(ax, pts) -> np.ndarray:
    (x0, x1), (y0, y1) = sorted(ax.get_xlim()), sorted(ax.get_ylim())
    tx, ty = 1e-9 * (x1 - x0), 1e-9 * (y1 - y0)
    out = ((pts[:, 0] < x0 - tx) | (pts[:, 0] > x1 + tx) | (pts[:, 1] < y0 - ty)
           | (pts[:, 1] > y1 + ty))
    if ax.get_xscale() == "log":
        out |= pts[:, 0] <= 0
    if ax.get_yscale() == "log":
        out |= pts[:, 1] <= 0
    return out


def _hex(c) -> str:
    import matplotlib.colors as mcolors

    return mcolors.to_hex(c)


def _rgb(c) -> np.ndarray:
    import matplotlib.colors as mcolors

    return np.asarray(mcolors.to_rgba(c)[:3], float)


def _allowed_colour(c) -> bool:
    rgb = _rgb(c)
    if np.ptp(rgb) < 1e-6:  # grey
        return True
    pal = np.array([_rgb(p) for p in PALETTE])
    seq = _cmap(SEQUENTIAL)(np.linspace(0, 1, 256))[:, :3]
    return bool(np.abs(pal - rgb).max(axis=1).min() < 2e-3
                or np.abs(seq - rgb).max(axis=1).min() < 1e-2)


def _named_colour(c, named) -> bool:
    rgb = _rgb(c)
    return bool(np.ptp(rgb) < 1e-6 or any(np.abs(rgb - n).max() < 2e-3 for n in named))


def _is_colorbar(ax) -> bool:
    return getattr(ax, "_colorbar", None) is not None


def _legend_colours(fig) -> list:
    """RGB of every legend handle of the figure and its axes."""
    import matplotlib.colors as mcolors

    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    out = []
    for leg in legends:
        for h in leg.legend_handles:
            for getter in ("get_color", "get_facecolor", "get_edgecolor",
                           "get_markerfacecolor", "get_markeredgecolor"):
                try:
                    arr = mcolors.to_rgba_array(getattr(h, getter)())
                except (AttributeError, ValueError, TypeError):
                    continue
                out += [row[:3] for row in np.atleast_2d(arr)]
    return out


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
