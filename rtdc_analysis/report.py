"""The demo report: a synthetic dRT-DC measurement analysed end to end, against its truth.

:func:`demo_population` makes the demo's cells. By default they are the
simulated passages bundled with the package (:mod:`rtdc_analysis.refcurves`:
r = 5 µm cells of E = 1–3 kPa and η = 0.0625–1 Pa s, simulated by this
project's axisymmetric transient solver from the inlet reservoir to the end of
the channel), five cells of each; where that file is missing (or with
``source="analytic"``) 24 analytic Kelvin–Voigt passages
(:func:`rtdc_analysis.closedloop.kelvin_voigt_passage`) whose I² relaxes
after the inlet with τ = η/E exactly. :func:`run_demo` renders them as a
10 kHz camera recording of the channel from 30 µm before the inlet to 330 µm
after it (0.34 µm/px, blur and noise like the real recordings), then runs the
ordinary analysis — segment, track, Kelvin–Voigt fit of I², D_even and D_odd,
E_a from the LUT, η_a = E_a·τ_a and the paper's corrected η_corr — and writes
a report folder:

    cells.csv          one row per tracked cell: τ, E_a, η_a, η_corr, flags, and the truth
    events.csv         every detected cell image (sighting) with its track
    area_deform.png    stationary sightings in the area–deformation plane, isoelastic lines
    curves.png         D(x) and I²(x) of the cells with the fitted Kelvin–Voigt curves
    viscosity.png      recovered against true viscosity per cell
    frame.png          one camera frame with the detected contours
    summary.txt        the printed summary

Besides the true τ = η/E, every cell carries ``tau_curve_s``: the same
Kelvin–Voigt fit on its true (noise-free, camera-free) I² curve over the same
window. The difference between the two is the error of the one-dimensional
Kelvin–Voigt model itself (seed §3.5: η_a is biased even without a camera);
the difference between ``tau_i2_s`` and ``tau_curve_s`` is the error of the
imaging chain.

The look-up table is dclab's HE-2D-FEM-22 when dclab is installed, else a
table bundled with this package; with neither, E_a, the viscosities and the
isoelastic lines are skipped with a note (the fits still run). Nothing is
downloaded; only the report folder is written.
"""
from __future__ import annotations

import dataclasses
import itertools
import pathlib
import time

import numpy as np
import pandas as pd

__all__ = ["DEMO_RADII_UM", "DEMO_EMODULI_PA", "DEMO_VISCOSITIES_PA_S", "demo_population",
           "DemoReport", "run_demo"]

DEMO_RADII_UM = (5.0, 6.0)
# 1.2 kPa rather than the paper's 1 kPa: our bundled table (and the stationary
# solver behind it) does not reach r = 6 µm at 1 kPa
DEMO_EMODULI_PA = (1200.0, 1500.0, 3000.0)
DEMO_VISCOSITIES_PA_S = (0.2, 0.6)
#: stationary I² of the demo cells when no LUT places them on an isoelastic line
_NO_LUT_EPS1 = {1200.0: 1.7, 1500.0: 1.5, 3000.0: 1.2}


def _analytic_population(lut, copies):
    from rtdc_analysis.closedloop import kelvin_voigt_passage

    passages = []
    for r, e, eta in itertools.product(DEMO_RADII_UM, DEMO_EMODULI_PA, DEMO_VISCOSITIES_PA_S):
        kw = dict(emodulus_pa=e, lut=lut) if lut is not None else dict(eps1=_NO_LUT_EPS1[e])
        p = kelvin_voigt_passage(r, eta / e, velocity_m_s=0.17 - 0.01 * (r - 5.0),
                                 n_states=200, **kw)
        if lut is None:
            p.truth.update(emodulus_pa=e, viscosity_pa_s=eta)  # the intended truth
        passages.append(p)
    return passages * copies


#: cells per kind of the default demo (bundled passages: 5 kinds; analytic: 12 kinds)
DEMO_COPIES = {"bundled": 5, "analytic": 2}


def demo_population(lut=None, *, copies: int | None = None, source: str = "auto"):
    """The demo's cells: one passage per kind, ``copies`` times, each with its truth.

    ``source``: ``"bundled"`` — the simulated passages of
    :mod:`rtdc_analysis.refcurves` (from x = −40 µm on; true r, E, η of the
    simulation); ``"analytic"`` — Kelvin–Voigt passages of the demo grid
    (:data:`DEMO_RADII_UM` × :data:`DEMO_EMODULI_PA` × :data:`DEMO_VISCOSITIES_PA_S`;
    larger cells travel slower, 0.17 m/s at r = 5 µm, 0.16 m/s at 6 µm; with a
    ``lut`` each stationary shape lies on the isoelastic line of its E);
    ``"auto"`` — bundled when the file is installed, else analytic.
    ``copies`` defaults to :data:`DEMO_COPIES`. Every passage's truth gets
    ``tau_curve_s``: the Kelvin–Voigt fit of its true I² curve over the fit
    window (50–300 µm after the inlet; for simulated passages
    :data:`rtdc_analysis.closedloop.SIM_FIT_WINDOW_X_UM`).
    """
    from rtdc_analysis import closedloop, refcurves

    if source not in ("auto", "bundled", "analytic"):
        raise ValueError(f"source must be 'auto', 'bundled' or 'analytic', got {source!r}")
    if source == "auto":
        source = "bundled" if refcurves.BUNDLED_PATH.exists() else "analytic"
    n = DEMO_COPIES[source] if copies is None else int(copies)
    if n < 1:
        raise ValueError(f"copies must be ≥ 1, got {copies}")
    if source == "bundled":
        kinds = refcurves.reference_passages(x_start_um=-40.0)
        kinds.sort(key=lambda p: (p.truth["emodulus_pa"], p.truth["viscosity_pa_s"]))
    else:
        kinds = _analytic_population(lut, 1)
    window = closedloop.SIM_FIT_WINDOW_X_UM if source == "bundled" else (50.0, 300.0)
    for p in kinds:
        fit = closedloop.fit_passage_curves(p, measures=("inert_ratio_sq",), window_x_um=window)
        p.truth["tau_curve_s"] = float(fit["tau_s"].iloc[0])
        p.truth["demo_source"] = source
    return kinds * n


@dataclasses.dataclass
class DemoReport:
    """What :func:`run_demo` wrote and measured."""

    out_dir: pathlib.Path
    cells: pd.DataFrame
    files: list
    summary: str
    seconds: float


def _cell_table(res) -> pd.DataFrame:
    """One row per track: the I² fit, E_a, η's, the other measures' τ and the truth."""
    tr = res.tracks
    i2 = tr[tr["measure"] == "inert_ratio_sq"].set_index("track_id")
    cols = ["cell", "n_events", "n_points", "radius_um", "velocity_m_s", "tau_s",
            "tau_stderr_s", "tau_ci_low_s", "tau_ci_high_s", "identified", "emodulus_pa",
            "emodulus_stderr_pa", "eta_a_pa_s", "eta_a_stderr_pa_s", "eta_corr_pa_s",
            "flags", "radius_true_um", "emodulus_true_pa", "tau_true_s", "eta_true_pa_s"]
    out = pd.DataFrame(index=i2.index)
    counts = res.events[res.events["track_id"] >= 0].groupby("track_id").size()
    for c in cols:
        if c == "n_events":
            out[c] = counts.reindex(i2.index).fillna(0).astype(int)
        elif c in i2:
            out[c] = i2[c]
    for m in ("deform_even", "deform_odd"):
        sub = tr[tr["measure"] == m].set_index("track_id")
        out[f"tau_{m}_s"] = sub["tau_s"].reindex(out.index)
    out = out.rename(columns={"tau_s": "tau_i2_s", "tau_stderr_s": "tau_i2_stderr_s",
                              "tau_ci_low_s": "tau_i2_ci_low_s",
                              "tau_ci_high_s": "tau_i2_ci_high_s",
                              "identified": "tau_i2_identified"})
    out["eta_a_rel_error"] = (out["eta_a_pa_s"] - out["eta_true_pa_s"]) / out["eta_true_pa_s"]
    if "passage" in i2:
        curve = np.array([t.get("tau_curve_s", np.nan) for t in res.truth], float)
        idx = i2["passage"].to_numpy(float)
        ok = np.isfinite(idx) & (idx >= 0)
        out["tau_curve_s"] = np.where(ok, curve[np.where(ok, idx, 0).astype(int)], np.nan)
    return out.reset_index()


_SOURCE_NOTE = {"bundled": "simulated passages bundled with the package",
                "analytic": "analytic Kelvin–Voigt passages"}


def _rel_error(found, true) -> np.ndarray:
    found, true = np.asarray(found, float), np.asarray(true, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (found - true) / true


def _signed(err, high: str = "high", low: str = "low") -> str:
    """'+41 % (reads high)', '−7.4 % (reads low)' — the wording follows the sign."""
    if not np.isfinite(err):
        return "—"
    digits = 1 if abs(err) < 0.1 else 0
    word = high if err > 0 else low if err < 0 else ""
    return f"{100 * err:+.{digits}f} %" + (f" ({word})" if word else "")


def _per_kind_errors(cells: pd.DataFrame, found: str, true: str, only_identified: bool):
    """Median relative error per kind of cell (NaN-free), keyed by (r, E, η)."""
    sub = cells[cells["tau_i2_identified"].astype(bool)] if only_identified else cells
    err = pd.Series(_rel_error(sub[found], sub[true]), index=sub.index)
    keys = ["radius_true_um", "emodulus_true_pa", "eta_true_pa_s"]
    return err.groupby([sub[k] for k in keys]).median().dropna()


def _error_line(name: str, overall, per_kind: pd.Series, high: str, low: str) -> str:
    line = f"{name}: median error over all cells {_signed(overall, high, low)}"
    if len(per_kind) > 1:
        lo, hi = per_kind.min(), per_kind.max()
        line += (f"; per kind of cell from {100 * lo:+.1f} % to {100 * hi:+.1f} % "
                 "(see the table)")
    return line


def _summary_text(res, cells: pd.DataFrame, lut_note: str, seconds: float) -> str:
    s = res.settings
    ok = cells[cells["tau_i2_identified"].astype(bool)]
    lines = [
        "rtdc-analysis demo: synthetic dRT-DC recording, analysed end to end",
        f"  recording: {len(res.stack.frames) if res.stack is not None else '?'} frames of "
        f"{res.stack.frames.shape[1]}×{res.stack.frames.shape[2]} px at "
        f"{s.frame_rate_hz:g} Hz, {s.pixel_size_um:g} µm/px, channel from "
        f"{s.view_x_um[0]:g} to {s.view_x_um[1]:g} µm around the inlet",
        f"  cells: {s.n_cells} passed ({_SOURCE_NOTE.get(res.truth[0].get('demo_source'), '')}), "
        f"{len(res.events)} sightings, "
        f"{res.link_scores['n_tracks']} tracks (link precision "
        f"{res.link_scores['precision']:.3f}, recall {res.link_scores['recall']:.3f})",
        f"  look-up table: {lut_note}",
        f"  relaxation (I², fit {s.window_x_um[0]:g}–{s.window_x_um[1]:g} µm after the inlet): "
        f"{len(ok)} of {len(cells)} cells identified; the others are flagged (τ too short "
        "for the frame rate, or too long for the window)",
    ]
    if len(ok):
        tau_err = _rel_error(ok["tau_i2_s"], ok["tau_true_s"])
        lines.append("    τ of identified cells against τ = η/E: " + _error_line(
            "τ", np.median(tau_err), _per_kind_errors(cells, "tau_i2_s", "tau_true_s", True),
            "too long", "too short").split(": ", 1)[1]
            + f"; middle half {100 * np.percentile(tau_err, 25):+.0f} … "
            f"{100 * np.percentile(tau_err, 75):+.0f} %")
        if "tau_curve_s" in ok and ok["tau_curve_s"].notna().any():
            model = _rel_error(ok["tau_curve_s"], ok["tau_true_s"])
            cam = _rel_error(ok["tau_i2_s"], ok["tau_curve_s"])
            lines.append(f"      of which the Kelvin–Voigt model itself (fit of the true I² curve, no "
                         f"camera): median {_signed(np.nanmedian(model), 'too long', 'too short')}; "
                         "the camera (segment, track, pooled sightings): median "
                         f"{_signed(np.nanmedian(cam), 'too long', 'too short')}")
    if cells["emodulus_pa"].notna().any():
        e_err = _rel_error(cells["emodulus_pa"], cells["emodulus_true_pa"])
        lines.append("  " + _error_line(
            "Young's modulus E_a", np.nanmedian(e_err),
            _per_kind_errors(cells, "emodulus_pa", "emodulus_true_pa", False),
            "reads high", "reads low"))
        if len(ok):
            lines.append("  " + _error_line(
                "viscosity η_a = E_a·τ of identified cells", np.nanmedian(ok["eta_a_rel_error"]),
                _per_kind_errors(cells, "eta_a_pa_s", "eta_true_pa_s", True),
                "reads high", "reads low"))
            corr_err = _rel_error(ok["eta_corr_pa_s"], ok["eta_true_pa_s"])
            lines.append("  " + _error_line(
                "η_corr (η_a corrected by the paper's regression)", np.nanmedian(corr_err),
                _per_kind_errors(cells, "eta_corr_pa_s", "eta_true_pa_s", True),
                "reads high", "reads low"))
    lines += _per_kind_table(cells)
    for n in res.notes:
        lines.append(f"  note: {n}")
    lines.append(f"  time: {seconds:.1f} s (render {res.seconds.get('render', 0):.1f}, segment "
                 f"{res.seconds.get('segment', 0):.1f}, track {res.seconds.get('track', 0):.1f}, "
                 f"fit {res.seconds.get('fit', 0):.1f})")
    return "\n".join(lines)


def _per_kind_table(cells: pd.DataFrame) -> list:
    """The per-kind table: medians of the found values and their errors against the truth."""
    lines = ["  per kind of cell (τ, η of identified cells; E_a of all; errors: median of "
             "(found − true)/true):",
             "     r [µm]  E [kPa]  η [Pa s]  τ true [ms]  τ curve [ms]  τ found [ms]  "
             "E_a [kPa]  E_a err  η_a [Pa s]   η_a err  η_corr [Pa s]  η_corr err"]
    grp = cells.groupby(["radius_true_um", "emodulus_true_pa", "eta_true_pa_s"])
    for (r, e, eta), g in grp:
        gi = g[g["tau_i2_identified"].astype(bool)]

        def med(col, scale=1.0, sub=gi):
            v = sub[col].to_numpy(float)
            v = v[np.isfinite(v)]
            return f"{scale * np.median(v):.3f}" if v.size else "—"

        def err(col, true, sub=gi):
            v = _rel_error(sub[col], sub[true])
            v = v[np.isfinite(v)]
            return f"{100 * np.median(v):+.1f} %" if v.size else "—"

        lines.append(f"     {r:6.1f}  {e / 1e3:7.1f}  {eta:8.4g}  {1e3 * eta / e:11.3f}  "
                     f"{med('tau_curve_s', 1e3, g) if 'tau_curve_s' in g else '—':>12s}  "
                     f"{med('tau_i2_s', 1e3):>12s}  {med('emodulus_pa', 1e-3, g):>9s}  "
                     f"{err('emodulus_pa', 'emodulus_true_pa', g):>7s}  "
                     f"{med('eta_a_pa_s'):>10s}  {err('eta_a_pa_s', 'eta_true_pa_s'):>8s}  "
                     f"{med('eta_corr_pa_s'):>13s}  {err('eta_corr_pa_s', 'eta_true_pa_s'):>10s}")
    return lines


#: the files of a demo report (viscosity.png only when a viscosity is identified)
DEMO_FILES = ("cells.csv", "events.csv", "area_deform.png", "curves.png", "viscosity.png",
              "frame.png", "summary.txt")


def _refuse_existing(out: pathlib.Path, names, overwrite: bool) -> None:
    """Before any work: a folder holding a previous report is replaced only with overwrite."""
    from rtdc_analysis.io.atomic import OutputExistsError

    existing = [n for n in names if (out / n).exists()]
    if existing and not overwrite:
        raise OutputExistsError(f"{out}: holds a previous report ({', '.join(existing)}); use "
                                "--overwrite to replace it, or choose another folder (-o)")


def run_demo(out_dir, *, seed: int = 0, frame_rate_hz: float = 10_000.0,
             copies: int | None = None, source: str = "auto", progress: bool = False,
             log=print, overwrite: bool = False, command: str = "") -> DemoReport:
    """Render, analyse and report the demo recording into ``out_dir`` (created).

    ``source``, ``copies``: the cells (:func:`demo_population`; default the
    bundled simulated passages, 5 cells of each of the 5 kinds). A previous
    report in ``out_dir`` is replaced only with ``overwrite``. ``summary.txt``
    ends with what made it: ``command`` (the command line) and the package
    versions.
    """
    from rtdc_analysis import closedloop

    t0 = time.perf_counter()
    out = pathlib.Path(out_dir)
    _refuse_existing(out, DEMO_FILES, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    lut, lut_note = closedloop.default_lut()
    if log:
        log(f"look-up table: {lut_note}")
    passages = demo_population(lut, copies=copies, source=source)
    kind = passages[0].truth.get("demo_source", source)
    if log:
        what = ("simulated passages bundled with the package" if kind == "bundled"
                else "analytic Kelvin–Voigt passages")
        log(f"{len(passages)} cells of known size, stiffness and viscosity ({what}) …")
    windows = {}
    if kind == "bundled":  # simulated passages feel the outlet from ~270 µm on
        windows = dict(window_x_um=closedloop.SIM_FIT_WINDOW_X_UM,
                       stationary_x_um=closedloop.SIM_STATIONARY_X_UM)
    settings = closedloop.ClosedLoopSettings(frame_rate_hz=frame_rate_hz, n_cells=len(passages),
                                             seed=seed, **windows)
    if log:
        log(f"rendering {len(passages)} passages at {frame_rate_hz:g} Hz and analysing them "
            "(segment → track → fit → E_a, η_a, η_corr) …")
    res = closedloop.closed_loop(passages, settings, lut=lut if lut is not None else None,
                                 keep_stack=True, progress=progress)
    if lut is None:
        res.notes[:] = [lut_note]
    cells = _cell_table(res)
    files = []

    save = _Writer(out, overwrite, files, dpi=130)
    save.csv(cells, "cells.csv")
    ev_cols = [c for c in ("frame", "time", "track_id", "pos_x", "pos_y", "area_um", "deform",
                           "inert_ratio_raw", "deform_even", "deform_odd", "volume",
                           "velocity_um_s") if c in res.events]
    save.csv(res.events[ev_cols], "events.csv")

    for name, fig in demo_figures(res, cells, lut, settings):
        save(fig, name)

    seconds = time.perf_counter() - t0
    summary = _summary_text(res, cells, lut_note, seconds)
    save.text("summary.txt", summary + "\n\n" + _provenance_text(command) + "\n")
    return DemoReport(out, cells, files, summary, seconds)


def _provenance_text(command: str) -> str:
    from rtdc_analysis import provenance

    versions = ", ".join(f"{k} {v}" for k, v in provenance.package_versions().items())
    return (f"made by: {command}\n" if command else "") + f"with: {versions}"


def demo_figures(res, cells: pd.DataFrame, lut, settings):
    """The demo's figures: (file name, figure) of area_deform, curves, viscosity (when a
    viscosity is identified) and frame."""
    from rtdc_analysis import plots

    inlet = res.stack.meta["inlet_x_image_um"]
    s = settings
    ev = res.events[res.events["track_id"] >= 0]
    x_rel = ev["pos_x"].to_numpy(float) - inlet
    stat = ev[(x_rel >= s.stationary_x_um[0]) & (x_rel <= s.stationary_x_um[1])]
    stat = stat.merge(cells[["track_id", "emodulus_pa"]], on="track_id", how="left")
    yield "area_deform.png", plots.area_deform_scatter(
        stat, lut, pixel_size_um=s.pixel_size_um, color="emodulus_pa" if lut is not None
        else None, lut_note="" if lut is not None else "no look-up table: isoelastic lines "
        "skipped (install dclab for HE-2D-FEM-22)",
        title=f"stationary cells ({s.stationary_x_um[0]:g}–{s.stationary_x_um[1]:g} µm after "
        "the inlet), coloured by their E_a")

    tr = res.tracks
    fits = {m: tr[tr["measure"] == m].set_index("track_id") for m in ("inert_ratio_sq",)}
    yield "curves.png", plots.curves_with_fits(
        ev, inlet_x_um=inlet, fits=fits, window_x_um=s.window_x_um, max_tracks=8,
        title="measured shape along the channel and the Kelvin–Voigt fit of I²")

    cols = [c for c in ("measure", "eta_true_pa_s", "eta_a_pa_s", "eta_corr_pa_s",
                        "identified") if c in tr]
    rows = tr[cols][tr["identified"].astype(bool)].dropna(subset=["eta_a_pa_s"])
    if len(rows):
        fig = plots.viscosity_chart(rows, title="identified cells: apparent against true "
                                    "viscosity")
        n_cells = int(tr["track_id"].nunique())
        missing = [plots_label for m, plots_label in (("inert_ratio_sq", "I²"),
                                                       ("deform_even", "D_even"),
                                                       ("deform_odd", "D_odd"))
                   if m not in set(rows["measure"])]
        per = ", ".join(f"{label} {int((rows['measure'] == m).sum())}" for m, label in (
            ("inert_ratio_sq", "I²"), ("deform_even", "D_even"), ("deform_odd", "D_odd")))
        plots.add_note(fig, f"cells whose τ is identified, of {n_cells}: {per}; the others "
                       "are not shown" + (f" (none from {', '.join(missing)})" if missing
                                          else ""))
        yield "viscosity.png", fig
    yield "frame.png", _frame_figure(res)


def _frame_figure(res):
    """The camera frame with a cell in mid-channel: whole frame and a close-up, in µm from the
    inlet, true outlines (dashed, on top) over the detected contours."""
    from matplotlib.patches import Rectangle

    from rtdc_analysis import plots

    st = res.stack
    ev = res.events
    inlet = st.meta["inlet_x_image_um"]
    # a frame with a cell in the middle of the channel shows the relaxed, bullet-like shape
    mid = (ev["pos_x"] - inlet - 150.0).abs()
    frame = int(ev.loc[mid.idxmin(), "frame"]) if len(ev) else 0
    img = st.frames[frame]
    h, w = img.shape
    px = st.pixel_size_um
    extent = (-0.5 * px - inlet, (w - 0.5) * px - inlet, (h - 0.5) * px, -0.5 * px)
    fig, (ax, zoom) = plots.new_figure(2, 1, width_in=9.0, height_in=6.2,
                                       gridspec_kw={"height_ratios": [1, 2.2]})
    true = [np.asarray(st.contours[i], float) for i in st.truth.index[st.truth["frame"] == frame]]
    seg = res.segmentation
    found = [] if seg is None else [
        np.asarray(seg.contour(int(i)), float) * px
        for i in np.flatnonzero(ev["frame"].to_numpy() == frame)]
    for a in (ax, zoom):
        a.imshow(img, cmap="gray", vmin=0, vmax=255, extent=extent)
        for c in found:
            a.plot(np.r_[c[:, 0], c[0, 0]] - inlet, np.r_[c[:, 1], c[0, 1]], "-",
                   color=plots.color(1), lw=1.6, zorder=3)
        for c in true:
            a.plot(np.r_[c[:, 0], c[0, 0]] - inlet, np.r_[c[:, 1], c[0, 1]], color=plots.color(0),
                   lw=1.3, ls=(0, (3, 2)), zorder=4)
        a.axvline(0.0, color=plots.color(7), ls=(0, (6, 4)), lw=1.4, zorder=2,
                  gid=plots.REFERENCE_GID)
        a.set_xlabel("distance after the channel inlet x [µm]")
        a.set_ylabel("y [µm]")
    centres = [c.mean(axis=0) for c in (true or found)]
    if centres:
        cx, cy = centres[0]
        zoom.set_xlim(cx - inlet - 15.0, cx - inlet + 15.0)
        zoom.set_ylim(min(extent[2], cy + 9.0), max(extent[3], cy - 9.0))
        ax.add_patch(Rectangle((cx - inlet - 15.0, cy - 9.0), 30.0, 18.0, fill=False,
                               ec="k", lw=0.8, gid=plots.REFERENCE_GID))
        zoom.text(0.01, 0.98, "close-up: other cells lie outside", transform=zoom.transAxes,
                  ha="left", va="top", fontsize=7, color="w", gid=plots.CLIP_NOTE_GID)
    ax.set_title(f"camera frame {frame} (the whole field of view) and a close-up of the cell",
                 fontsize=9)
    handles, labels = plots.key_handles([
        ("detected contour (segmentation)", {"color": plots.color(1), "lw": 1.6}),
        ("true outline (rendered cell)", {"color": plots.color(0), "lw": 1.3, "ls": (0, (3, 2))}),
        ("channel inlet (x = 0)", {"color": plots.color(7), "ls": (0, (6, 4)), "lw": 1.4}),
        ("close-up region", {"color": "k", "lw": 0.8})])
    fig.legend(handles, labels, loc="outside lower center", ncol=4, fontsize=7.5, frameon=False)
    return fig


# ----------------------------------------------------------------------------
# charts from reference-curve stores
# ----------------------------------------------------------------------------
#: closed-loop parameters that the accuracy charts put on the x axis
_CAMERA_AXES = {"frame_rate_hz": ("camera frame rate [Hz]", True),
                "pixel_size_um": ("pixel size [µm]", False),
                "noise_scale": ("image noise [× real recordings]", False),
                "n_cells": ("cells pooled per fit", True)}
_LOOP_ERRORS = {"inert_ratio_sq_tau_rel_error": "τ from I²",
                "deform_even_tau_rel_error": "τ from D_even",
                "deform_odd_tau_rel_error": "τ from D_odd",
                "inert_ratio_sq_emodulus_rel_error": "E_a"}


def _closed_loop_charts(runs: pd.DataFrame, out: pathlib.Path, tag: str, save) -> list:
    from rtdc_analysis import plots

    done = runs[runs["status"] == "done"].copy()
    notes = []
    if done.empty:
        return notes
    if "source" in done and (done["source"] == "store").any():
        notes += _closed_loop_simulated_charts(done[done["source"] == "store"], out, tag, save)
        done = done[done["source"] != "store"]
        if done.empty:
            return notes
    axes = [p for p in _CAMERA_AXES if p in done and done[p].nunique() > 1]
    taus = sorted(done["truth_tau_s"].dropna().unique()) if "truth_tau_s" in done else [None]
    for param in axes:
        others = [p for p in _CAMERA_AXES if p in done and p != param]
        sel = np.ones(len(done), bool)
        for o in others:
            sel &= (done[o] == done[o].mode().iloc[0]).to_numpy()
        sub = done[sel]
        if sub[param].nunique() < 2:
            continue
        label, logx = _CAMERA_AXES[param]
        for tau in taus:
            part = sub if tau is None else sub[np.isclose(sub["truth_tau_s"], tau)]
            if part[param].nunique() < 2:
                continue
            tname = "" if tau is None else f"_tau{1e3 * tau:g}ms"
            ttitle = "" if tau is None else f"τ = {1e3 * tau:g} ms, "
            fig = plots.error_cost_chart(
                part, param, _LOOP_ERRORS, cost="wall_time_s",
                cost_label="time per closed loop [s]", logx=logx, xlabel=label,
                title=f"closed loop: error against {label}\n({ttitle}{len(part)} runs; "
                "band: 16–84 % over seeds)")
            save(fig, f"{tag}closedloop_error_vs_{param}{tname}.png",
                 f"closed-loop error of τ (I², D_even, D_odd) and E_a against {label}"
                 f"{', ' + ttitle.rstrip(', ') if ttitle else ''}")
        keys = [param] + (["truth_tau_s"] if tau is not None else [])
        table = sub.groupby(keys)[[c for c in _LOOP_ERRORS if c in sub]].agg(
            lambda s: plots._pct(np.abs(s.to_numpy(float)), 50))
        save.csv(table, f"{tag}closedloop_error_vs_{param}.csv", index=True)
    # viscosity: η_a against the truth at the most common camera settings
    cam = [p for p in _CAMERA_AXES if p in done]
    sel = np.ones(len(done), bool)
    for o in cam:
        sel &= (done[o] == done[o].mode().iloc[0]).to_numpy()
    base = done[sel]
    rows = []
    for m in ("inert_ratio_sq", "deform_even", "deform_odd"):
        col = f"{m}_eta_a_rel_error"
        if col not in base:
            continue
        eta_a = (1 + base[col]) * base["truth_viscosity_pa_s"]
        g = pd.DataFrame({"eta_true_pa_s": base["truth_viscosity_pa_s"], "eta": eta_a}).groupby(
            "eta_true_pa_s")["eta"]
        rows.append(pd.DataFrame({"measure": m, "eta_true_pa_s": g.median().index,
                                  "eta_a_pa_s": g.median().to_numpy(),
                                  "eta_a_err_low": g.quantile(0.16).to_numpy(),
                                  "eta_a_err_high": g.quantile(0.84).to_numpy()}))
    if rows and base["truth_viscosity_pa_s"].notna().any():
        rows = pd.concat(rows, ignore_index=True)
        desc = ", ".join(f"{_CAMERA_AXES[p][0].split(' [')[0]} {base[p].iloc[0]:g}"
                         for p in cam)
        fig = plots.viscosity_chart(rows, title=f"closed loop: η_a (pooled fit) against the "
                                    f"true η; bars: 16–84 % over seeds\n{desc}")
        save(fig, f"{tag}closedloop_viscosity.png",
             "closed-loop apparent viscosity against the true viscosity per strain measure")
        save.csv(rows, f"{tag}closedloop_viscosity.csv")
    # where the fits are unidentified or η_corr is negative
    if "frame_rate_hz" in done and "truth_tau_s" in done:
        # the frame-rate axis at the most common other settings (one point per seed)
        tab = runs.copy()
        for o in (p for p in _CAMERA_AXES if p in tab and p != "frame_rate_hz"):
            tab = tab[tab[o] == done[o].mode().iloc[0]]
        if "inert_ratio_sq_eta_corr_rel_error" in tab:
            tab["eta_corr"] = (1 + tab["inert_ratio_sq_eta_corr_rel_error"]) * \
                tab["truth_viscosity_pa_s"]
        tab["category"] = tab.apply(plots.stability_category, axis=1,
                                    identified_col="inert_ratio_sq_identified",
                                    eta_corr_col="eta_corr")
        tab["tau_ms"] = 1e3 * tab["truth_tau_s"]
        fig = plots.stability_map(tab, "frame_rate_hz", "tau_ms", logx=True,
                                  xlabel="camera frame rate [Hz]",
                                  ylabel="true relaxation time τ [ms]",
                                  title="closed loop (I²): where τ is not identified or "
                                  "η_corr < 0\n(markers side by side: seeds)")
        save(fig, f"{tag}closedloop_stability.png",
             "closed loop: runs whose I² fit is unidentified or whose η_corr is negative")
    return notes


def closed_loop_viscosity_rows(runs: pd.DataFrame) -> pd.DataFrame:
    """Per simulated passage and strain measure: the closed-loop η_a, E_a and τ over seeds.

    ``runs``: the runs table of a closed-loop store whose passages came from a
    simulation store (``source = "store"``). Median and 16–84 % over the noise
    realisations (``seed``) of the pooled fit: ``eta_a_pa_s`` (E_a·τ_a),
    ``emodulus_a_pa`` (E_a from the LUT), ``tau_a_s``, and the same fit on
    the true contours at the camera times (``tau_truth_contours_s``); with
    the truth ``radius_um``, ``emodulus_pa``, ``eta_true_pa_s``.
    """
    rows = []
    for _, r in runs.iterrows():
        for m in ("inert_ratio_sq", "deform_even", "deform_odd"):
            if f"{m}_eta_a_rel_error" not in r:
                continue
            eta = float(r["truth_viscosity_pa_s"])
            e = float(r["truth_emodulus_pa"])
            tau_true = float(r["truth_tau_s"])
            rows.append({"radius_um": float(r["truth_radius_um"]), "emodulus_pa": e,
                         "eta_true_pa_s": eta, "measure": m, "seed": r.get("seed", 0),
                         "eta_a": (1 + float(r[f"{m}_eta_a_rel_error"])) * eta,
                         "e_a": (1 + float(r[f"{m}_emodulus_rel_error"])) * e,
                         "tau_a": float(r[f"{m}_tau_s"]),
                         "tau_tc": (1 + float(r[f"{m}_tau_truth_contours_rel_error"])) * tau_true,
                         "identified": bool(r[f"{m}_identified"]),
                         "at_bound": bool(r.get(f"{m}_at_bound", False))})
    tab = pd.DataFrame(rows)
    if tab.empty:
        return tab
    keys = ["radius_um", "emodulus_pa", "eta_true_pa_s", "measure"]
    g = tab.groupby(keys, sort=False)
    out = g.agg(eta_a_pa_s=("eta_a", "median"), emodulus_a_pa=("e_a", "median"),
                tau_a_s=("tau_a", "median"), tau_truth_contours_s=("tau_tc", "median"),
                n_seeds=("seed", "size"), n_identified=("identified", "sum"),
                n_at_bound=("at_bound", "sum")).reset_index()
    out["eta_a_err_low"] = g["eta_a"].quantile(0.16).to_numpy()
    out["eta_a_err_high"] = g["eta_a"].quantile(0.84).to_numpy()
    out["eta_a_truth_contours_pa_s"] = out["emodulus_a_pa"] * out["tau_truth_contours_s"]
    return out


def _closed_loop_simulated_charts(runs: pd.DataFrame, out: pathlib.Path, tag: str, save) -> list:
    from rtdc_analysis import closedloop, plots

    notes = []
    rows = closed_loop_viscosity_rows(runs)
    if rows.empty:
        return notes
    save.csv(rows, f"{tag}closedloop_simulated_viscosity.csv")
    corrected, note = None, ""
    try:
        # τ of the median seed ran to the search bound: no measurement of η
        rows["identified"] = rows["n_at_bound"] * 2 < rows["n_seeds"]
        corr, table = closedloop.refit_correction(rows, emodulus_column="emodulus_a_pa",
                                                  identified_only=True)
        save.csv(table, f"{tag}closedloop_simulated_correction.csv")
        i2 = rows[rows["measure"] == "inert_ratio_sq"]
        corrected = corr(i2["eta_a_pa_s"], i2["radius_um"], i2["emodulus_a_pa"])
        note = (f"regression on the closed-loop I² rows (τ not at the bound): {corr.coef_radius_per_um:.3g}·r "
                f"{corr.coef_emodulus_per_pa:+.3g}·E_a {corr.coef_eta_a:+.3g}·η_a "
                f"{corr.intercept_pa_s:+.3g}, R² = {corr.r2:.3f} ({corr.n_samples} passages)")
    except ValueError as exc:
        notes.append(f"closed-loop regression not refitted: {exc}")
    fig = plots.viscosity_panels(rows, corrected=corrected, title="closed loop on the "
                                 "simulated passages (4 kHz, 0.34 µm/px, noise ×1, 20 cells "
                                 "pooled; bars: 16–84 % over noise realisations), E_a from "
                                 f"our LUT\n{note}")
    save(fig, f"{tag}closedloop_simulated_viscosity.png", "closed loop on simulated passages: "
         "η_a = E_a·τ_a of I², D_even, D_odd, and I² over r and E, against the true η "
         "(Fig. 3.12b through a camera)")
    return notes


def _simulation_charts(store, runs: pd.DataFrame, out: pathlib.Path, tag: str, save) -> list:
    from rtdc_analysis import closedloop, plots

    notes = []
    tab = runs.copy()
    tab["category"] = tab.apply(plots.stability_category, axis=1)
    if {"radius_um", "emodulus_pa"} <= set(tab):
        facet = "scene" if "scene" in tab and tab["scene"].nunique() > 1 else None
        fig = plots.stability_map(tab, "radius_um", "emodulus_pa", facet_by=facet,
                                  xlabel="cell radius r [µm]",
                                  ylabel="Young's modulus E [Pa]",
                                  title="simulations: done and failed runs "
                                  "(markers spread over η)")
        save(fig, f"{tag}simulation_stability.png",
             "simulator stability map: which (r, E, η) runs failed and why")
    done = tab[tab["status"] == "done"]
    if done.empty:
        notes.append(f"{store.path}: no finished simulation runs")
        return notes
    curves = store.curves(parameters=[c for c in ("scene", "geometry", "radius_um",
                                                  "emodulus_pa", "viscosity_pa_s",
                                                  "mesh_level") if c in runs])
    scenes = curves["scene"].unique() if "scene" in curves else [None]
    for scene in scenes:
        cs = curves if scene is None else curves[curves["scene"] == scene]
        e_values = sorted(cs["emodulus_pa"].unique()) if "emodulus_pa" in cs else [None]
        for e in e_values:
            ce = cs if e is None else cs[cs["emodulus_pa"] == e]
            for m in ("deform", "inert_ratio_sq", "deform_even", "deform_odd"):
                col = "inert_ratio_raw" if m == "inert_ratio_sq" else m
                if col not in ce or "x_um" not in ce:
                    continue
                name = f"{tag}curves_{m}_{scene or 'all'}" + (f"_E{e:g}" if e else "") + ".png"
                title = f"{plots.MEASURE_LABELS.get(m, m)}, {scene or ''}" + (
                    f", E = {e / 1e3:g} kPa" if e else "")
                fig = plots.measure_curves(ce, m, title=title)
                save(fig, name, f"{title} over the channel (seed Fig. 3.6–3.11)")
    records = list(store.records())
    notes += _fig312_charts(records, out, tag, save)
    vol = closedloop.volume_error_summary(records)
    if len(vol):
        save.csv(vol, f"{tag}volume_error.csv")
        errors = {}
        for rec in records:
            if "volume_rot" not in rec.measures or "x_um" not in rec.measures:
                continue
            p = rec.parameters
            v0 = None if "volume_um3" in rec.measures else 4 / 3 * np.pi * float(
                p["radius_um"]) ** 3
            e_kpa = float(p.get("emodulus_pa", np.nan)) / 1e3
            label = (f"{p.get('scene', '')} r = {p.get('radius_um')} µm, E = {e_kpa:g} kPa, "
                     f"η = {p.get('viscosity_pa_s')}")
            errors[label] = closedloop.volume_error(rec.measures, true_volume_um3=v0)
            if len(errors) >= 10:
                break
        fig = plots.volume_error_chart(errors)
        save(fig, f"{tag}volume_error.png", "rotational-volume error over the channel "
             "(Fig. 3.13)")
    return notes


def _fig312_charts(records, out: pathlib.Path, tag: str, save) -> list:
    """Seed Fig. 3.12: fits of the simulated inflow curves, η_a against η, our regression."""
    from rtdc_analysis import closedloop, plots

    notes = []
    inflow = [r for r in records if r.parameters.get("scene") == "inflow"]
    if not inflow:
        return notes
    try:
        lut, _ = closedloop._resolve_loop_lut("ours")
    except FileNotFoundError as exc:
        lut = None
        notes.append(f"E_a not looked up: {exc}")
    rows = closedloop.viscosity_rows(inflow, lut=lut)
    save.csv(rows, f"{tag}viscosity_simulated.csv")
    # Fig. 3.12a: the r = 5 µm, E = 1.5 kPa runs (else the most common cell)
    cells = rows.groupby(["radius_um", "emodulus_pa"]).size()
    ref = (5.0, 1500.0) if (5.0, 1500.0) in cells.index else cells.idxmax()
    chosen = sorted((r for r in inflow if np.isclose(r.parameters["radius_um"], ref[0])
                     and np.isclose(r.parameters["emodulus_pa"], ref[1])),
                    key=lambda r: float(r.parameters["viscosity_pa_s"]))
    curves, fits = {}, {}
    win = closedloop.SIM_FIT_WINDOW_X_UM
    for r in chosen:
        label = f"η = {float(r.parameters['viscosity_pa_s']):g} Pa s"
        curves[label] = r.measures
        fits[label] = closedloop.fit_passage_curves(r.measures, window_x_um=win)
    fig = plots.relaxation_fits_chart(
        curves, fits, window_x_um=win, title=f"simulated inflow, r = {ref[0]:g} µm, E = "
        f"{ref[1] / 1e3:g} kPa: strain measures and Kelvin–Voigt fits over {win[0]:g}–{win[1]:g} "
        "µm after the inlet (Fig. 3.12a)")
    save(fig, f"{tag}fig312a_fits.png", "simulated I², D_even, D_odd over the time since "
         "the inlet with their Kelvin–Voigt fits (Fig. 3.12a)")
    corrected, corr_note = None, ""
    # every row, and without the fits whose τ ran to the search bound (e.g. a cell relaxed
    # before the window starts: no measurement of η, and it dominates the least squares)
    for eta_col, e_col, name in (("eta_a_pa_s", "emodulus_pa", ""),
                                 ("eta_a_lut_pa_s", "emodulus_a_pa", "_lut")):
        for only, suffix in ((False, "_all"), (True, "")):
            if rows[eta_col].notna().sum() < 5:
                continue
            try:
                corr, table = closedloop.refit_correction(
                    rows, eta_a_column=eta_col, emodulus_column=e_col, drop_at_bound=only)
            except ValueError as exc:
                notes.append(f"regression{name}{suffix} not refitted: {exc}")
                continue
            save.csv(table, f"{tag}viscosity_correction{name}{suffix}.csv")
            if not name and only:
                i2 = rows[rows["measure"] == "inert_ratio_sq"]
                corrected = corr(i2["eta_a_pa_s"], i2["radius_um"], i2["emodulus_pa"])
                corr_note = (f"our regression (τ not at the search bound): {corr.coef_radius_per_um:.3g}·r "
                             f"{corr.coef_emodulus_per_pa:+.3g}·E {corr.coef_eta_a:+.3g}·η_a "
                             f"{corr.intercept_pa_s:+.3g}, R² = {corr.r2:.3f} ({corr.n_samples} "
                             "runs; paper: −5.49e-3, −1.82e-5, 1.12, −0.01, R² = 0.98)")
    fig = plots.viscosity_panels(rows, corrected=corrected, reference={
        "radius_um": ref[0], "emodulus_pa": ref[1]}, title="simulated inflow: η_a = E·τ_a "
        f"against the true η (Fig. 3.12b)\n{corr_note}")
    save(fig, f"{tag}fig312b_viscosity.png", "apparent viscosity of the simulated curves "
         "against the true one: three measures, then I² over r and E with our regression "
         "(Fig. 3.12b)")
    fig = plots.viscosity_chart(rows, corrected=corrected,
                                title="simulated curves: η_a = E·τ_a against η, all runs")
    save(fig, f"{tag}viscosity_simulated.png",
         "apparent viscosity of every simulated inflow run and measure against the true one")
    return notes


def _flow_charts(store, runs, out, tag, save) -> list:
    from rtdc_analysis import plots

    done = runs[runs["status"] == "done"]
    if done.empty:
        return []
    fig, ax = plots.new_figure()
    for _, r in done.iterrows():
        m = store.measures(r["run_id"])
        ax.plot(m["y_um"], m["u_m_s"], label=r.get("label", r["run_id"]) if "label" in r
                else f"Q = {r.get('flow_rate_ul_s', '?')} µl/s")
    ax.set_xlabel("distance from the channel axis y [µm]")
    ax.set_ylabel("flow velocity u [m/s]")
    ax.legend(fontsize=7)
    save(fig, f"{tag}flow_profiles.png", "developed flow profiles across the channel")
    return []


class _Writer:
    """Writes the report's files into one folder, atomically, and lists them.

    ``writer(fig, name, what)`` saves a figure (``what`` goes to the index);
    ``writer.csv(table, name)`` and ``writer.text(name, text)`` the rest. An
    existing file is replaced only with ``overwrite``.
    """

    def __init__(self, out: pathlib.Path, overwrite: bool, files: list, index: list | None = None,
                 log=None, dpi: int = 120):
        self.out, self.overwrite, self.files, self.index = out, overwrite, files, index
        self.log, self.dpi = log, dpi

    def __call__(self, fig, name, what=None):
        import matplotlib.pyplot as plt

        from rtdc_analysis.io import atomic

        try:
            self.files.append(atomic.save_figure(fig, self.out / name, overwrite=self.overwrite,
                                                 dpi=self.dpi))
        finally:
            plt.close(fig)
        if self.index is not None:
            self.index.append((name, what))
        if self.log:
            self.log(f"  {name}")

    def csv(self, table, name, **kwargs):
        from rtdc_analysis.io import atomic

        self.files.append(atomic.write_csv(self.out / name, table, overwrite=self.overwrite,
                                           **kwargs))

    def text(self, name, text):
        from rtdc_analysis.io import atomic

        self.files.append(atomic.write_text(self.out / name, text, overwrite=self.overwrite))


def make_charts(store_paths, out_dir, *, log=print, overwrite: bool = False) -> list:
    """Every figure the stores support, into ``out_dir``; returns the written paths.

    Closed-loop stores (runner "closedloop") give error-against-cost charts
    (frame rate, pixel size, noise, cells pooled), the closed-loop viscosity
    chart and a stability map; simulation stores (runner "simulate") give
    measure curves over the channel (Fig. 3.6–3.11), the viscosity chart with
    our regression beside the paper's (Fig. 3.12b, CSV), the volume error
    (Fig. 3.13, CSV) and the stability map of failed runs. ``index.md`` lists
    every figure with what it shows and the command that made it.
    """
    from rtdc_analysis.store import ReferenceStore

    out = pathlib.Path(out_dir)
    _refuse_existing(out, ("index.md",), overwrite)
    out.mkdir(parents=True, exist_ok=True)
    index, files, notes = [], [], []

    save = _Writer(out, overwrite, files, index, log)

    for sp in store_paths:
        store = ReferenceStore(sp)
        runs = store.runs()
        if runs.empty:
            notes.append(f"{sp}: empty store")
            continue
        tag = "" if len(store_paths) == 1 else f"{pathlib.Path(sp).parent.name}_"
        if log:
            log(f"{sp}: {len(runs)} runs")
        for runner, part in runs.groupby("runner"):
            if runner == "closedloop" or runner.endswith(":run_closed_loop"):
                notes += _closed_loop_charts(part, out, tag, save)
            elif runner == "simulate" or runner.endswith(":run_simulation"):
                notes += _simulation_charts(store, part, out, tag, save)
            elif runner == "developed_flow" or runner.endswith(":run_developed_flow"):
                notes += _flow_charts(store, part, out, tag, save)
            else:
                notes.append(f"{sp}: no charts for runner {runner!r}")
    lines = ["# Charts", "", "Made with:", "", "    rtdc-analysis charts "
             + " ".join(str(p) for p in store_paths) + f" -o {out}", "",
             "| figure | shows |", "|---|---|"]
    lines += [f"| `{n}` | {w} |" for n, w in index]
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    save.text("index.md", "\n".join(lines) + "\n")
    return files
