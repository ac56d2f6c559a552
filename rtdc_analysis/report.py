"""The demo report: a synthetic dRT-DC measurement analysed end to end, against its truth.

:func:`demo_population` makes 24 cells of known radius, Young's modulus and
viscosity (12 kinds, two of each) as analytic Kelvin–Voigt passages
(:func:`rtdc_analysis.closedloop.kelvin_voigt_passage`): each relaxes after
the channel inlet with τ = η/E and reaches the stationary shape that the
look-up table assigns to its modulus. :func:`run_demo` renders them as a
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
DEMO_EMODULI_PA = (1000.0, 1500.0, 3000.0)
DEMO_VISCOSITIES_PA_S = (0.2, 0.6)
#: stationary I² of the demo cells when no LUT places them on an isoelastic line
_NO_LUT_EPS1 = {1000.0: 1.9, 1500.0: 1.5, 3000.0: 1.2}


def demo_population(lut=None, *, copies: int = 2):
    """The demo's cells: one passage per (r, E, η) of the demo grid, ``copies`` times.

    Larger cells travel slower (0.17 m/s at r = 5 µm, 0.16 m/s at 6 µm). With
    a ``lut`` each stationary shape lies on the isoelastic line of its E.
    """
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
    return out.reset_index()


def _summary_text(res, cells: pd.DataFrame, lut_note: str, seconds: float) -> str:
    s = res.settings
    ok = cells[cells["tau_i2_identified"].astype(bool)]
    lines = [
        "rtdc-analysis demo: synthetic dRT-DC recording, analysed end to end",
        f"  recording: {len(res.stack.frames) if res.stack is not None else '?'} frames of "
        f"{res.stack.frames.shape[1]}×{res.stack.frames.shape[2]} px at "
        f"{s.frame_rate_hz:g} Hz, {s.pixel_size_um:g} µm/px, channel from "
        f"{s.view_x_um[0]:g} to {s.view_x_um[1]:g} µm around the inlet",
        f"  cells: {s.n_cells} passed, {len(res.events)} sightings, "
        f"{res.link_scores['n_tracks']} tracks (link precision "
        f"{res.link_scores['precision']:.3f}, recall {res.link_scores['recall']:.3f})",
        f"  look-up table: {lut_note}",
        f"  relaxation (I², fit {s.window_x_um[0]:g}–{s.window_x_um[1]:g} µm after the inlet): "
        f"{len(ok)} of {len(cells)} cells identified; the others are flagged (τ too short "
        "for the frame rate, or too long for the window)",
    ]
    if len(ok):
        tau_err = (ok["tau_i2_s"] - ok["tau_true_s"]) / ok["tau_true_s"]
        lines.append(f"    τ error of identified cells: median {100 * np.median(tau_err):+.0f} %, "
                     f"middle half {100 * np.percentile(tau_err, 25):+.0f} … "
                     f"{100 * np.percentile(tau_err, 75):+.0f} %")
    if cells["emodulus_pa"].notna().any():
        e_err = (cells["emodulus_pa"] - cells["emodulus_true_pa"]) / cells["emodulus_true_pa"]
        lines.append(f"  Young's modulus E_a: median error {100 * np.nanmedian(e_err):+.1f} % "
                     f"(pixel contours sit half a pixel inside the edge: areas read low)")
        if len(ok):
            eta_err = ok["eta_a_rel_error"]
            lines.append(f"  viscosity η_a = E_a·τ of identified cells: median error "
                         f"{100 * np.nanmedian(eta_err):+.0f} %; η_corr (the paper's "
                         f"regression) median {np.nanmedian(ok['eta_corr_pa_s']):.3f} Pa s")
    lines.append("  per kind of cell (identified cells only):")
    lines.append("     r [µm]  E [kPa]  η [Pa s]  τ true [ms]  τ found [ms]  E_a [kPa]  "
                 "η_a [Pa s]  η_corr [Pa s]")
    grp = cells.groupby(["radius_true_um", "emodulus_true_pa", "eta_true_pa_s"])
    for (r, e, eta), g in grp:
        gi = g[g["tau_i2_identified"].astype(bool)]

        def med(col, scale=1.0, sub=gi):
            v = sub[col].to_numpy(float)
            v = v[np.isfinite(v)]
            return f"{scale * np.median(v):.3f}" if v.size else "—"

        lines.append(f"     {r:6.1f}  {e / 1e3:7.1f}  {eta:8.2f}  {1e3 * eta / e:11.3f}  "
                     f"{med('tau_i2_s', 1e3):>12s}  {med('emodulus_pa', 1e-3, g):>9s}  "
                     f"{med('eta_a_pa_s'):>10s}  {med('eta_corr_pa_s'):>13s}")
    for n in res.notes:
        lines.append(f"  note: {n}")
    lines.append(f"  time: {seconds:.1f} s (render {res.seconds.get('render', 0):.1f}, segment "
                 f"{res.seconds.get('segment', 0):.1f}, track {res.seconds.get('track', 0):.1f}, "
                 f"fit {res.seconds.get('fit', 0):.1f})")
    return "\n".join(lines)


def run_demo(out_dir, *, seed: int = 0, frame_rate_hz: float = 10_000.0, copies: int = 2,
             progress: bool = False, log=print) -> DemoReport:
    """Render, analyse and report the demo recording into ``out_dir`` (created).

    ``copies``: cells of each of the 12 kinds (2: 24 cells).
    """
    from rtdc_analysis import closedloop, plots

    t0 = time.perf_counter()
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lut, lut_note = closedloop.default_lut()
    if log:
        log(f"look-up table: {lut_note}")
        log(f"making {12 * copies} cells of known size, stiffness and viscosity …")
    passages = demo_population(lut, copies=copies)
    settings = closedloop.ClosedLoopSettings(frame_rate_hz=frame_rate_hz, n_cells=len(passages),
                                             seed=seed)
    if log:
        log(f"rendering {len(passages)} passages at {frame_rate_hz:g} Hz and analysing them "
            "(segment → track → fit → E_a, η_a, η_corr) …")
    res = closedloop.closed_loop(passages, settings, lut=lut if lut is not None else None,
                                 keep_stack=True, progress=progress)
    if lut is None:
        res.notes[:] = [lut_note]
    cells = _cell_table(res)
    files = []

    def save(fig, name):
        path = out / name
        fig.savefig(path, dpi=130)
        files.append(path)

    cells_path = out / "cells.csv"
    cells.to_csv(cells_path, index=False)
    files.append(cells_path)
    ev_path = out / "events.csv"
    ev_cols = [c for c in ("frame", "time", "track_id", "pos_x", "pos_y", "area_um", "deform",
                           "inert_ratio_raw", "deform_even", "deform_odd", "volume",
                           "velocity_um_s") if c in res.events]
    res.events[ev_cols].to_csv(ev_path, index=False)
    files.append(ev_path)

    inlet = res.stack.meta["inlet_x_image_um"]
    s = settings
    ev = res.events[res.events["track_id"] >= 0]
    x_rel = ev["pos_x"].to_numpy(float) - inlet
    stat = ev[(x_rel >= s.stationary_x_um[0]) & (x_rel <= s.stationary_x_um[1])]
    stat = stat.merge(cells[["track_id", "emodulus_pa"]], on="track_id", how="left")
    fig = plots.area_deform_scatter(
        stat, lut, pixel_size_um=s.pixel_size_um, color="emodulus_pa" if lut is not None
        else None, lut_note="" if lut is not None else "no look-up table: isoelastic lines "
        "skipped (install dclab for HE-2D-FEM-22)",
        title="stationary cells (250–300 µm after the inlet)")
    save(fig, "area_deform.png")

    tr = res.tracks
    fits = {m: tr[tr["measure"] == m].set_index("track_id") for m in ("inert_ratio_sq",)}
    fig = plots.curves_with_fits(ev, inlet_x_um=inlet, fits=fits, window_x_um=s.window_x_um,
                                 max_tracks=8, title="first 8 cells: measured shape along "
                                 "the channel and the Kelvin–Voigt fit of I²")
    save(fig, "curves.png")

    rows = tr[["measure", "eta_true_pa_s", "eta_a_pa_s", "identified"]].copy()
    rows = rows[rows["identified"].astype(bool)]
    if rows["eta_a_pa_s"].notna().any():
        fig = plots.viscosity_chart(rows.dropna(subset=["eta_a_pa_s"]),
                                    title="identified cells: apparent against true viscosity")
        save(fig, "viscosity.png")

    fig = _frame_figure(res)
    save(fig, "frame.png")

    seconds = time.perf_counter() - t0
    summary = _summary_text(res, cells, lut_note, seconds)
    (out / "summary.txt").write_text(summary + "\n")
    files.append(out / "summary.txt")
    return DemoReport(out, cells, files, summary, seconds)


def _frame_figure(res):
    """The busiest camera frame with the detected contours drawn over it."""
    from rtdc_analysis import plots

    st = res.stack
    ev = res.events
    inlet = st.meta["inlet_x_image_um"]
    # a frame with a cell in the middle of the channel shows the relaxed, bullet-like shape
    mid = (ev["pos_x"] - inlet - 150.0).abs()
    frame = int(ev.loc[mid.idxmin(), "frame"]) if len(ev) else 0
    img = st.frames[frame]
    h, w = img.shape
    fig, ax = plots.new_figure(width_in=9.0, height_in=9.0 * h / w + 0.9)
    ax.imshow(img, cmap="gray", vmin=0, vmax=255, extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    px = st.pixel_size_um
    sel = st.truth[(st.truth["frame"] == frame)]
    for i in sel.index:
        c = np.asarray(st.contours[i]) / px
        ax.plot(np.r_[c[:, 0], c[0, 0]], np.r_[c[:, 1], c[0, 1]], "-", color="tab:cyan",
                lw=0.6)
    seg = res.segmentation
    if seg is not None:
        for i in np.flatnonzero(ev["frame"].to_numpy() == frame):
            c = seg.contour(int(i))
            ax.plot(np.r_[c[:, 0], c[0, 0]], np.r_[c[:, 1], c[0, 1]], "-",
                    color="tab:orange", lw=0.8)
    inlet_px = inlet / px
    ax.axvline(inlet_px, color="tab:cyan", ls="--", lw=0.8)
    ax.set_title(f"camera frame {frame}: detected contours (orange), true outlines (cyan), "
                 "channel inlet (dashed)",
                 fontsize=9)
    ax.set_xlabel("x [px]")
    ax.set_ylabel("y [px]")
    return fig
