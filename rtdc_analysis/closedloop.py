"""The closed validation loop: simulated passage → camera frames → events → tracks → mechanics.

For a cell passage with a known truth — anything that gives the cell's
contour [µm] at known times, its position x(t) and velocity — the loop

1. renders camera frames with :mod:`rtdc_analysis.synth` (0.34 µm/px,
   2–4 kHz, motion blur, point-spread blur, shot and read noise, as in real
   recordings), several passages of the same cell one after the other, each
   at a random phase of the camera clock;
2. segments them (:func:`rtdc_analysis.segment.segment_stack`, dcnum's
   threshold pipeline with a median background);
3. links the sightings into tracks (:func:`rtdc_analysis.track.link`);
4. fits the Kelvin–Voigt creep ε(t) = ε1 + ε2·e^(−t/τ) (seed §3.5) on I²
   (the squared inertia ratio, seed (3.19)), D_even and D_odd (App. 3A,
   (3A.9)/(3A.10)) for every track, and on all tracks pooled (sightings of
   many cells at random phases fill the curve between frames);
5. takes the apparent Young's modulus E_a from a look-up table
   (:mod:`rtdc_analysis.emodulus`, seed §3.4), computes η_a = E_a·τ_a and the
   regression-corrected η_corr (seed §3.5),

and compares each with the truth. The same fits on the *true* contours at the
same camera times (no imaging) separate the error of the imaging chain from
the error of the Kelvin–Voigt model.

Passages (:class:`Passage`):

* :func:`kelvin_voigt_passage` — an analytic passage with an exactly known
  answer, until the transient simulator lands: an area-preserving ellipse
  with a bullet-shaped front (the egg term of
  :func:`rtdc_analysis.synth.cell_contour`) whose elongation is solved,
  frame by frame, so that the true contour has I²(t) = ε1 + ε2·e^(−t/τ) after
  the inlet. With a LUT its stationary shape can be placed on the isoelastic
  line of a chosen E, so η = E·τ is known too.
* :meth:`Passage.from_simulation` — a :class:`~rtdc_analysis.sim.result.SimulationResult`
  (or a run of the reference-curve store, :meth:`Passage.from_record`): its
  contours are interpolated in time between the stored states.

Channel coordinates: x along the flow with the channel inlet at x = 0, y
across with the channel axis at y = 0, both in µm; the camera sees
``view_x_um`` of it. Times in s, velocities in m/s, moduli in Pa,
viscosities in Pa s.

Module layout: the passage record is :mod:`rtdc_analysis.passages`, the
analytic passage :mod:`rtdc_analysis.analytic_passage`, the choice of look-up
table :mod:`rtdc_analysis.loop_lut`, the seed's Fig. 3.12/3.13 analyses on
tables of runs :mod:`rtdc_analysis.passage_analyses`; this module is the loop
(camera, segmentation, tracking, fits) and re-exports their public names.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import pandas as pd

from rtdc_analysis.analytic_passage import kelvin_voigt_passage
from rtdc_analysis.loop_lut import _resolve_loop_lut, default_lut, our_lut
from rtdc_analysis.passage_analyses import (_AT_BOUND, FIT_MEASURES, SIM_FIT_WINDOW_X_UM,
                                            SIM_STATIONARY_X_UM, fit_passage_curves,
                                            refit_correction, stationary_emodulus,
                                            viscosity_rows, volume_error, volume_error_summary)
from rtdc_analysis.passages import Passage, crossing_time, polar_resample
from rtdc_analysis.refcurves import select_record

__all__ = [
    "Passage",
    "crossing_time",
    "polar_resample",
    "kelvin_voigt_passage",
    "ClosedLoopSettings",
    "ClosedLoopResult",
    "render_passages",
    "run_closed_loop",
    "select_record",
    "closed_loop",
    "default_lut",
    "our_lut",
    "fit_passage_curves",
    "stationary_emodulus",
    "viscosity_rows",
    "refit_correction",
    "volume_error",
    "volume_error_summary",
    "FIT_MEASURES",
    "SIM_FIT_WINDOW_X_UM",
    "SIM_STATIONARY_X_UM",
]


# ----------------------------------------------------------------------------
# camera
# ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ClosedLoopSettings:
    """Camera, scene and analysis settings of the loop (units in the names).

    frame_rate_hz, pixel_size_um
        Camera (seed set-up: 2–4 kHz, 0.34 µm/px).
    view_x_um
        The stretch of channel the camera sees (channel coordinates, inlet at
        0): the fit window and the stationary region must lie inside.
    roi_height_px, channel_width_um
        Image height and the drawn channel.
    noise_scale
        Multiplies the shot and read noise of :class:`rtdc_analysis.synth.Optics`
        (1 = like the real recordings, about 2.3 grey levels; 0 = none).
    optics
        Further :class:`~rtdc_analysis.synth.Optics` fields (e.g.
        ``{"psf_sigma_px": 1.0, "flash_duration_us": 3}``).
    n_cells, gap_frames
        Passages rendered one after the other (cycling through the given
        passages), with empty frames between them; each starts at a random
        phase of the camera clock.
    y_jitter_um
        Each passage is shifted across the channel by a uniform random
        offset in ± this [µm] (cells do not all flow on the axis; without it
        every cell sits at the same sub-pixel position and the pixelation
        error of the shape measures turns into a systematic bias).
    window_x_um, stationary_x_um
        Kelvin–Voigt fit window and the region for E_a (distance after the
        inlet, µm; seed: 50–300 and the end of the channel).
    measures
        Strain measures to fit (relax names).
    seed
        Random seed of phases and noise.
    """

    frame_rate_hz: float = 4000.0
    pixel_size_um: float = 0.34
    view_x_um: tuple = (-30.0, 330.0)
    roi_height_px: int = 80
    channel_width_um: float = 20.0
    noise_scale: float = 1.0
    optics: dict = field(default_factory=dict)
    n_cells: int = 20
    gap_frames: int = 4
    y_jitter_um: float = 1.0
    window_x_um: tuple = (50.0, 300.0)
    stationary_x_um: tuple = (250.0, 300.0)
    measures: tuple = tuple(FIT_MEASURES)
    seed: int = 0

    def __post_init__(self):
        if not (self.frame_rate_hz > 0 and self.pixel_size_um > 0):
            raise ValueError("frame_rate_hz and pixel_size_um must be positive")
        if not self.view_x_um[0] < self.view_x_um[1]:
            raise ValueError(f"view_x_um must be (start, end) with start < end, got "
                             f"{self.view_x_um}")
        if self.noise_scale < 0 or self.n_cells < 1 or self.gap_frames < 0 or \
                self.y_jitter_um < 0:
            raise ValueError("noise_scale and y_jitter_um must be ≥ 0, n_cells ≥ 1, "
                             "gap_frames ≥ 0")
        for m in self.measures:
            if m not in FIT_MEASURES and m != "deform":
                raise ValueError(f"unknown strain measure {m!r}; choose from "
                                 f"{sorted(FIT_MEASURES)}")

    def make_optics(self):
        from rtdc_analysis.synth import Optics

        base = Optics(pixel_size_um=self.pixel_size_um, **dict(self.optics))
        if self.noise_scale == 1.0:
            return base
        s = float(self.noise_scale)
        # shot-noise variance ∝ 1/electrons_per_level: σ scales with s
        epl = base.electrons_per_level / s**2 if s > 0 else 1e12
        return dataclasses.replace(base, electrons_per_level=epl, read_noise=base.read_noise * s)

    def describe(self) -> dict:
        return dataclasses.asdict(self)


def render_passages(passages: Sequence[Passage], settings: ClosedLoopSettings | None = None):
    """Camera frames of ``settings.n_cells`` passages, one after the other.

    Returns a :class:`~rtdc_analysis.synth.SyntheticStack` whose truth table
    has one row per (frame, cell) in view: ``frame``, ``time`` [s],
    ``track_id`` (the cell), ``passage`` (index into ``passages``),
    ``t_since_inlet_s``, ``x_channel_um``, ``visible``, ``cut_by_border``,
    ``velocity_m_s`` and the measures of the true contour (image
    coordinates, µm). ``meta`` records the settings and ``inlet_x_image_um``,
    the image x of the channel inlet.
    """
    from rtdc_analysis.contour import measure
    from rtdc_analysis.synth import Channel, SyntheticStack, render_frames

    s = settings or ClosedLoopSettings()
    if not passages:
        raise ValueError("no passages to render")
    rng = np.random.default_rng(s.seed)
    px = s.pixel_size_um
    width_px = int(math.ceil((s.view_x_um[1] - s.view_x_um[0]) / px)) + 1
    channel = Channel(roi_shape_px=(int(s.roi_height_px), width_px),
                      channel_width_um=s.channel_width_um)
    optics = s.make_optics()
    yc = channel.centre_y(px)
    x0 = s.view_x_um[0]
    dt = 1.0 / s.frame_rate_hz

    # schedule: cell k starts (its passage's first state) at global time start[k]
    starts, which, shifts = [], [], []
    t = rng.uniform(0, dt)
    for k in range(s.n_cells):
        p = k % len(passages)
        starts.append(t)
        which.append(p)
        shifts.append(rng.uniform(-s.y_jitter_um, s.y_jitter_um) if s.y_jitter_um else 0.0)
        t += passages[p].duration_s + s.gap_frames * dt + rng.uniform(0, dt)
    n_frames = int(math.ceil(t / dt)) + 1
    frame_t = np.arange(n_frames) * dt

    per_frame = [[] for _ in range(n_frames)]
    per_v = [[] for _ in range(n_frames)]
    per_id = [[] for _ in range(n_frames)]
    rows, true_contours = [], []
    margin = 2 * px
    for k, (t_start, p_idx, dy) in enumerate(zip(starts, which, shifts)):
        p = passages[p_idx]
        local = frame_t - t_start + p.time_s[0]
        sel = np.flatnonzero((local >= p.time_s[0]) & (local <= p.time_s[-1]))
        if sel.size == 0:
            continue
        conts, x_ch, v = p.at(local[sel])
        for f, c, xc, vel, tl in zip(sel, conts, x_ch, v, local[sel]):
            img = np.column_stack([c[:, 0] - x0, c[:, 1] + yc + dy])
            if img[:, 0].max() < -margin or img[:, 0].min() > (width_px - 1) * px + margin:
                continue  # outside the view
            cut = bool(img[:, 0].min() < -0.5 * px or img[:, 0].max() > (width_px - 0.5) * px
                       or img[:, 1].min() < -0.5 * px
                       or img[:, 1].max() > (s.roi_height_px - 0.5) * px)
            per_frame[f].append(img)
            per_v[f].append(float(vel))
            per_id[f].append(int(1000 * s.seed + k))
            rows.append((int(f), float(frame_t[f]), k, p_idx, float(tl - p.truth["t_inlet_s"]),
                         float(xc), True, cut, float(vel)))
            true_contours.append(img)
    frames, bg = render_frames(per_frame, optics=optics, channel=channel, velocities_m_s=per_v,
                               texture_ids=per_id, seed=int(rng.integers(1 << 31)))
    truth = pd.DataFrame(rows, columns=["frame", "time", "track_id", "passage",
                                        "t_since_inlet_s", "x_channel_um", "visible",
                                        "cut_by_border", "velocity_m_s"])
    if len(true_contours):
        m = measure(true_contours, 1.0).reset_index(drop=True)
        keep = ["pos_x", "pos_y", "area_um", "deform", "area_um_raw", "deform_raw",
                "inert_ratio_raw", "deform_even", "deform_odd", "volume", "volume_rot"]
        truth = pd.concat([truth, m[[c for c in keep if c in m]]], axis=1)
    meta = {"channel_width_um": s.channel_width_um, "inlet_x_image_um": -x0,
            "settings": s.describe(), "n_cells": s.n_cells}
    return SyntheticStack(frames, bg, truth, true_contours, px, s.frame_rate_hz, meta)


# ----------------------------------------------------------------------------
# the loop
# ----------------------------------------------------------------------------
@dataclass
class ClosedLoopResult:
    """Everything the loop produced and how it compares with the truth.

    ``tracks``: one row per (track, measure) — the fit fields of
    :func:`rtdc_analysis.relax.analyse_tracks` (``tau_s``, ``emodulus_pa``,
    ``eta_a_pa_s``, ``eta_corr_pa_s``, ``identified``, ``flags`` …), the
    matched ``cell`` and its truth (``tau_true_s``, ``emodulus_true_pa``,
    ``eta_true_pa_s``) and relative errors. ``pooled``: one row per measure
    (and passage) — τ from all tracks pooled, the same fit on the true
    contours at the true times (``tau_truth_contours_s``: the error of the
    Kelvin–Voigt model alone), the median E_a, η_a = E_a·τ, η_corr and
    relative errors against the truth. ``events``: the linked events;
    ``stack``: the rendered frames (when kept); ``link_scores``: tracking
    precision and recall; ``notes``: what could not be done (no LUT …).
    """

    tracks: pd.DataFrame
    pooled: pd.DataFrame
    events: pd.DataFrame
    link_scores: dict
    settings: ClosedLoopSettings
    truth: list
    lut: str = ""
    notes: list = field(default_factory=list)
    stack: object = None
    segmentation: object = None
    seconds: dict = field(default_factory=dict)

    def summary(self) -> str:
        lines = [f"{self.settings.n_cells} passages at {self.settings.frame_rate_hz:g} Hz, "
                 f"{self.settings.pixel_size_um:g} µm/px, noise ×{self.settings.noise_scale:g}: "
                 f"{len(self.events)} events, {self.link_scores.get('n_tracks', 0)} tracks "
                 f"(link precision {self.link_scores.get('precision', float('nan')):.3f}, "
                 f"recall {self.link_scores.get('recall', float('nan')):.3f})"]
        for _, r in self.pooled.iterrows():
            lines.append(
                f"  {FIT_MEASURES.get(r['measure'], r['measure']):7s} τ = {1e3 * r['tau_s']:.4f} ms "
                f"(true {1e3 * r['tau_true_s']:.4f} ms, {100 * r['tau_rel_error']:+.1f} %; "
                f"true contours {100 * r['tau_truth_contours_rel_error']:+.1f} %), "
                f"E_a = {r['emodulus_pa']:.0f} Pa ({100 * r['emodulus_rel_error']:+.1f} %), "
                f"η_a = {r['eta_a_pa_s']:.4f} Pa s (true {r['eta_true_pa_s']:.4f})")
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)


def _match_tracks(stack, events):
    """Truth cell of every track (majority of its matched sightings) and its purity."""
    hit = stack.match(events, max_distance_um=3.0)
    cell = np.where(hit >= 0, stack.truth["track_id"].to_numpy()[np.maximum(hit, 0)], -1)
    passage = np.where(hit >= 0, stack.truth["passage"].to_numpy()[np.maximum(hit, 0)], -1)
    df = pd.DataFrame({"track_id": events["track_id"].to_numpy(), "cell": cell,
                       "passage": passage})
    df = df[(df["track_id"] >= 0) & (df["cell"] >= 0)]
    if df.empty:
        return pd.DataFrame(columns=["cell", "passage", "purity"]), cell
    grp = df.groupby("track_id")
    major = grp["cell"].agg(lambda s: s.value_counts().idxmax())
    purity = grp["cell"].agg(lambda s: s.value_counts().iloc[0] / len(s))
    pas = grp["passage"].agg(lambda s: s.value_counts().idxmax())
    return pd.DataFrame({"cell": major, "passage": pas, "purity": purity}), cell


def _rel(a, b):
    with np.errstate(invalid="ignore", divide="ignore"):
        return (np.asarray(a, float) - np.asarray(b, float)) / np.asarray(b, float)


def _pooled_fit(t_list, y_list):
    from rtdc_analysis.relax import fit_kelvin_voigt

    t = np.concatenate(t_list) if t_list else np.zeros(0)
    y = np.concatenate(y_list) if y_list else np.zeros(0)
    ok = np.isfinite(t) & np.isfinite(y)
    t, y = t[ok], y[ok]
    order = np.argsort(t)
    t, y = t[order], y[order]
    # equal times from two cells are fine for least squares; a strict clock is not needed
    return fit_kelvin_voigt(t, y)


def closed_loop(passages, settings: ClosedLoopSettings | None = None, *, lut="default",
                correction=None, keep_stack: bool = False,
                progress: bool = False) -> ClosedLoopResult:
    """Render → segment → track → fit → E_a, η_a, η_corr for ``passages``, against the truth.

    ``passages``: one :class:`Passage` or a list (cycled through
    ``settings.n_cells`` times). ``lut``: "default" (:func:`default_lut`),
    "ours" (:func:`our_lut`), None (no Young's modulus), a dclab identifier, a path or a
    :class:`~rtdc_analysis.io.lut.LookupTable`. ``correction``: the
    viscosity regression (default: the seed's, ``relax.PAPER_CORRECTION``).
    """
    import time

    from rtdc_analysis import relax, segment, track

    if isinstance(passages, Passage):
        passages = [passages]
    s = settings or ClosedLoopSettings()
    notes = []
    lut_obj, note = _resolve_loop_lut(lut)
    if lut_obj is None:
        notes.append(note)
    correction = correction or relax.PAPER_CORRECTION
    seconds = {}
    t0 = time.perf_counter()
    stack = render_passages(passages, s)
    seconds["render"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    seg = segment.segment_stack(stack, progress=progress)
    seconds["segment"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    events = track.link(seg.events)
    seconds["track"] = time.perf_counter() - t0
    matched, event_cell = _match_tracks(stack, events)
    scores = track.link_scores(events["track_id"].to_numpy(), event_cell,
                               events["frame"].to_numpy())
    inlet = stack.meta["inlet_x_image_um"]
    t0 = time.perf_counter()
    per_measure = []
    for measure in s.measures:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", relax.StrainMeasureWarning)
            if lut_obj is not None:
                tab = relax.analyse_tracks(
                    events, inlet_x_um=inlet, measure=measure, window_x_um=s.window_x_um,
                    stationary_x_um=s.stationary_x_um, lut=lut_obj,
                    channel_width_um=lut_obj.channel_width_um,
                    flow_rate_ul_s=lut_obj.flow_rate_ul_s, pixel_size_um=s.pixel_size_um,
                    correction=correction)
            else:
                tab = relax.fit_tracks(events, measure=measure, inlet_x_um=inlet,
                                       window_x_um=s.window_x_um)
                for col in ("emodulus_pa", "emodulus_stderr_pa", "eta_a_pa_s",
                            "eta_a_stderr_pa_s", "eta_corr_pa_s", "radius_um"):
                    tab[col] = np.nan
                tab["flags"] = "no look-up table"
        tab = tab.reset_index()
        tab["measure"] = measure
        per_measure.append(tab)
    seconds["fit"] = time.perf_counter() - t0
    tracks = pd.concat(per_measure, ignore_index=True)
    tracks = tracks.merge(matched, left_on="track_id", right_index=True, how="left")
    truth_cols = {"tau_true_s": "tau_s", "emodulus_true_pa": "emodulus_pa",
                  "eta_true_pa_s": "viscosity_pa_s", "radius_true_um": "radius_um"}
    for col, key in truth_cols.items():
        vals = np.array([p.truth.get(key, np.nan) for p in passages], float)
        pidx = tracks["passage"].to_numpy()
        ok = np.isfinite(pidx) & (pidx >= 0)
        tracks[col] = np.where(ok, vals[np.where(ok, pidx, 0).astype(int)], np.nan)
    tracks["tau_rel_error"] = _rel(tracks["tau_s"], tracks["tau_true_s"])
    tracks["emodulus_rel_error"] = _rel(tracks["emodulus_pa"], tracks["emodulus_true_pa"])
    tracks["eta_a_rel_error"] = _rel(tracks["eta_a_pa_s"], tracks["eta_true_pa_s"])

    pooled = _pool(events, tracks, stack, passages, s, inlet, correction)
    return ClosedLoopResult(tracks=tracks, pooled=pooled, events=events, link_scores=scores,
                            settings=s, truth=[dict(p.truth) for p in passages],
                            lut=lut_obj.identifier if lut_obj is not None else "",
                            notes=notes, stack=stack if keep_stack else None,
                            segmentation=seg if keep_stack else None, seconds=seconds)


def _nanmedian(values) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float("nan")


def _pool(events, tracks, stack, passages, s, inlet, correction):
    from rtdc_analysis import relax

    rows = []
    ev = events[events["track_id"] >= 0]
    x_rel_ev = ev["pos_x"].to_numpy(float) - inlet
    in_win = (x_rel_ev >= s.window_x_um[0]) & (x_rel_ev <= s.window_x_um[1])
    tr = stack.truth[~stack.truth["cut_by_border"]]
    x_rel_tr = tr["pos_x"].to_numpy(float) - inlet
    tr_win = (x_rel_tr >= s.window_x_um[0]) & (x_rel_tr <= s.window_x_um[1])
    for measure in s.measures:
        tm = tracks[(tracks["measure"] == measure)].set_index("track_id")
        for p_idx, p in enumerate(passages):
            ids = tm.index[(tm["passage"] == p_idx)]
            sel = in_win & np.isin(ev["track_id"].to_numpy(), ids)
            t_inlet = tm["t_inlet_s"].reindex(ev["track_id"].to_numpy()[sel]).to_numpy()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", relax.StrainMeasureWarning)
                strain = relax.strain_measure(ev[sel], measure)
                fit = _pooled_fit([ev["time"].to_numpy(float)[sel] - t_inlet], [strain])
                tsel = tr_win & (tr["passage"].to_numpy() == p_idx)
                true_fit = _pooled_fit([tr["t_since_inlet_s"].to_numpy(float)[tsel]],
                                       [relax.strain_measure(tr[tsel], measure)])
            sub = tm.loc[ids]
            e_a = _nanmedian(sub["emodulus_pa"])
            radius = _nanmedian(sub["radius_um"])
            eta_a = e_a * fit.tau_s
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", relax.NegativeViscosityWarning)
                eta_corr = float(correction(eta_a, radius, e_a))
            truth = p.truth
            rows.append({
                "measure": measure, "passage": p_idx, "n_tracks": int(len(sub)),
                "n_identified": int(sub["identified"].sum()) if len(sub) else 0,
                "n_points": fit.n_points, "tau_s": fit.tau_s, "tau_stderr_s": fit.tau_stderr_s,
                "tau_ci_low_s": fit.tau_ci_s[0], "tau_ci_high_s": fit.tau_ci_s[1],
                "identified": fit.identified, "reason": fit.reason,
                "tau_track_median_s": _nanmedian(sub["tau_s"]),
                "tau_truth_contours_s": true_fit.tau_s,
                "emodulus_pa": e_a, "radius_um": radius, "eta_a_pa_s": eta_a,
                "eta_corr_pa_s": eta_corr,
                "tau_true_s": truth.get("tau_s", np.nan),
                "emodulus_true_pa": truth.get("emodulus_pa", np.nan),
                "eta_true_pa_s": truth.get("viscosity_pa_s", np.nan),
                "radius_true_um": truth.get("radius_um", np.nan),
            })
    out = pd.DataFrame(rows)
    if len(out):
        out["tau_rel_error"] = _rel(out["tau_s"], out["tau_true_s"])
        out["tau_truth_contours_rel_error"] = _rel(out["tau_truth_contours_s"], out["tau_true_s"])
        out["tau_track_median_rel_error"] = _rel(out["tau_track_median_s"], out["tau_true_s"])
        out["emodulus_rel_error"] = _rel(out["emodulus_pa"], out["emodulus_true_pa"])
        out["eta_a_rel_error"] = _rel(out["eta_a_pa_s"], out["eta_true_pa_s"])
        out["eta_corr_rel_error"] = _rel(out["eta_corr_pa_s"], out["eta_true_pa_s"])
    return out


# ----------------------------------------------------------------------------
# sweep runner
# ----------------------------------------------------------------------------
_SETTINGS_FIELDS = {f.name for f in dataclasses.fields(ClosedLoopSettings)}


def run_closed_loop(*, source: str = "analytic", store: str | None = None,
                    run_id: str | None = None, scene: str = "inflow", inlet_x_um: float = 0.0,
                    radius_um: float | None = None, tau_s: float | None = None,
                    emodulus_pa: float | None = None, viscosity_pa_s: float | None = None,
                    eps1: float | None = None, eps2: float = 0.3, asymmetry: float = 0.04,
                    velocity_m_s: float = 0.17, lut: str | None = "default",
                    **settings) -> dict:
    """Sweep runner ``"closedloop"``: one closed loop, as a dict for the store.

    ``source="analytic"``: a :func:`kelvin_voigt_passage` of ``radius_um``
    (default 5 µm) with ``tau_s`` (or τ = ``viscosity_pa_s``/``emodulus_pa``; with
    ``emodulus_pa`` the stationary shape is put on that isoelastic line of
    ``lut``), ``eps1``/``eps2``, ``asymmetry``, ``velocity_m_s``.
    ``source="store"``: a simulated passage of the store file ``store`` (a
    path, relative to the working folder, or ``"bundled"`` for the package's
    reference curves, :mod:`rtdc_analysis.refcurves`), its inlet at
    ``inlet_x_um``: the run ``run_id``, or the finished run of ``scene``
    whose ``radius_um``, ``emodulus_pa`` and ``viscosity_pa_s`` (those given)
    match. ``lut``: "default", "ours" (this project's table), None, an
    identifier or a path. Other keywords are :class:`ClosedLoopSettings`
    fields (``frame_rate_hz``, ``pixel_size_um``, ``noise_scale``,
    ``n_cells``, ``seed`` …).

    Returns ``measures`` (the pooled table, one row per strain measure),
    ``tables['tracks']`` (per track) and a ``summary`` of scalars.
    """
    unknown = set(settings) - _SETTINGS_FIELDS
    if unknown:
        raise ValueError(f"unknown closed-loop parameter(s) {sorted(unknown)}")
    for key in ("view_x_um", "window_x_um", "stationary_x_um", "measures"):
        if key in settings:
            settings[key] = tuple(settings[key])
    s = ClosedLoopSettings(**settings)
    lut_obj, _ = _resolve_loop_lut(lut)
    if source == "analytic":
        radius_um = 5.0 if radius_um is None else radius_um
        if tau_s is None:
            if viscosity_pa_s is None or emodulus_pa is None:
                raise ValueError("give tau_s, or viscosity_pa_s and emodulus_pa")
            tau_s = float(viscosity_pa_s) / float(emodulus_pa)
        passage = kelvin_voigt_passage(radius_um, tau_s, emodulus_pa=emodulus_pa, lut=lut_obj,
                                       eps1=eps1, eps2=eps2, asymmetry=asymmetry,
                                       velocity_m_s=velocity_m_s)
    elif source == "store":
        if not store:
            raise ValueError("source='store' needs store (a store file, or 'bundled')")
        record = select_record(store, run_id=run_id, scene=scene, radius_um=radius_um,
                               emodulus_pa=emodulus_pa, viscosity_pa_s=viscosity_pa_s)
        passage = Passage.from_record(record, inlet_x_um=inlet_x_um)
        passage.truth["source_run_id"] = record.run_id
    else:
        raise ValueError(f"source must be 'analytic' or 'store', got {source!r}")
    res = closed_loop(passage, s, lut=lut_obj)
    summary = {"n_events": int(len(res.events)), "lut": res.lut, "notes": "; ".join(res.notes),
               **{f"link_{k}": v for k, v in res.link_scores.items()},
               **{f"seconds_{k}": v for k, v in res.seconds.items()},
               **{f"truth_{k}": v for k, v in passage.truth.items()
                  if isinstance(v, (int, float, str))}}
    for _, row in res.pooled.iterrows():
        for col in ("tau_s", "tau_rel_error", "tau_truth_contours_rel_error", "identified",
                    "emodulus_rel_error", "eta_a_rel_error", "eta_corr_rel_error"):
            v = row[col]
            summary[f"{row['measure']}_{col}"] = bool(v) if isinstance(v, (bool, np.bool_)) \
                else float(v)
        summary[f"{row['measure']}_at_bound"] = _AT_BOUND in str(row.get("reason", ""))
    tracks = res.tracks.copy()
    for col in tracks.columns:
        if tracks[col].dtype == object:
            tracks[col] = tracks[col].astype(str)
    return {"measures": res.pooled, "tables": {"tracks": tracks}, "summary": summary}

