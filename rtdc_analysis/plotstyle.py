"""The one style of every figure: palette, labels with units, notes, legends, and
:func:`audit`, which lists what in a figure breaks the style.

Re-exported by :mod:`rtdc_analysis.plots`; figures use it from there.
"""
from __future__ import annotations

import numpy as np
import pandas as pd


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
    from matplotlib.patches import Polygon, Rectangle

    # bars and step outlines (histograms) are data too
    has_area = has_area or any(
        a.get_visible() and a.get_gid() != REFERENCE_GID
        and ((isinstance(a, Rectangle) and a.get_height() > 0) or isinstance(a, Polygon))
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


def _strain(frame: pd.DataFrame, measure: str) -> np.ndarray:
    if measure == "inert_ratio_sq":
        return frame["inert_ratio_raw"].to_numpy(float) ** 2
    return frame[measure].to_numpy(float)
