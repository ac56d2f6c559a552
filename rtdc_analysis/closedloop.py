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

Also here: the seed's Fig. 3.12 and 3.13 analyses on tables of runs —
:func:`fit_passage_curves` (Kelvin–Voigt fits of simulated curves without
imaging), :func:`refit_correction` (our regression coefficients beside the
paper's) and :func:`volume_error` / :func:`volume_error_summary` (the
rotational-volume error over the channel against the true volume).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import pandas as pd

from rtdc_analysis.passages import Passage, crossing_time, polar_resample  # noqa: F401 - re-exported
from rtdc_analysis.refcurves import select_record  # noqa: F401 - re-exported

__all__ = [
    "Passage",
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

#: the strain measures of seed §3.5 (relax names) and their table columns
FIT_MEASURES = {"inert_ratio_sq": "I²", "deform_even": "D_even", "deform_odd": "D_odd"}

#: fit window for simulated passages [µm after the inlet]: the seed's 50 µm start; the end
#: at 280 µm, not the outlet at 300, because the centroid of a 5 µm cell at x ≥ 270–280 µm
#: already feels the outlet expansion (I² falls by 2 % at 290 µm and by 17 % at 300 µm in
#: our runs), which a fit up to 300 µm mistakes for relaxation (τ at the search bound for
#: fast cells); 250–280 µm changes τ by < 1 %
SIM_FIT_WINDOW_X_UM = (50.0, 280.0)
#: region of the relaxed ("stationary") shape for E_a in simulated passages [µm after the inlet]
SIM_STATIONARY_X_UM = (230.0, 270.0)

@functools.lru_cache(maxsize=32)
def _i2_of_elongation(asymmetry: float, n_points: int):
    """The map elongation → I² of the cell outline (tabulated, monotonic; read-only)."""
    from rtdc_analysis.contour import measure
    from rtdc_analysis.synth import cell_contour

    e = np.linspace(-0.45, 1.6, 600)
    conts = [cell_contour(1.0, elongation=k, asymmetry=asymmetry, n_points=n_points) for k in e]
    i2 = measure(conts, 1.0, columns="seed")["inert_ratio_raw"].to_numpy() ** 2
    if not np.all(np.diff(i2) > 0):
        raise ValueError(f"asymmetry {asymmetry} makes I² non-monotonic in the elongation")
    e.setflags(write=False)
    i2.setflags(write=False)
    return e, i2


def _elongation_for_i2(target_i2, table):
    e, i2 = table
    target_i2 = np.asarray(target_i2, float)
    if np.any(target_i2 < i2[0]) or np.any(target_i2 > i2[-1]):
        raise ValueError(f"I² must lie in [{i2[0]:.3f}, {i2[-1]:.3f}] for this shape, got "
                         f"{target_i2.min():.3f}–{target_i2.max():.3f}")
    return np.interp(target_i2, i2, e)


def default_lut():
    """(LookupTable or None, note): dclab's HE-2D-FEM-22 when dclab is installed,
    else a table bundled with the package (``rtdc_analysis/data/lut_*.txt`` or
    ``rtdc_analysis/configs/lut_*.txt``, made by this project's simulator);
    None (with the reason) if neither."""
    import pathlib

    from rtdc_analysis.io.lut import read_lut

    try:
        return read_lut("HE-2D-FEM-22"), "HE-2D-FEM-22 (dclab)"
    except FileNotFoundError:
        pass
    here = pathlib.Path(__file__).parent
    bundled = sorted(here.glob("data/lut_*.txt")) + sorted(here.glob("configs/lut_*.txt"))
    if bundled:
        lut = read_lut(bundled[0])
        return lut, f"{lut.identifier} (bundled, made by this project's simulator)"
    return None, ("no look-up table: dclab is not installed and no table is bundled, so the "
                  "Young's modulus (and the viscosity) are not computed")


def our_lut():
    """This project's own Young's-modulus table (``rtdc_analysis/data/lut_*.txt``,
    made by ``rtdc-analysis lut`` from the stationary simulator); FileNotFoundError if
    the package ships none."""
    import pathlib

    from rtdc_analysis.io.lut import read_lut

    here = pathlib.Path(__file__).parent
    bundled = sorted(here.glob("data/lut_*.txt")) + sorted(here.glob("configs/lut_*.txt"))
    if not bundled:
        raise FileNotFoundError("this installation bundles no look-up table "
                                "(rtdc_analysis/data/lut_*.txt)")
    return read_lut(bundled[0])


def _resolve_loop_lut(lut):
    """(LookupTable or None, note) for the ``lut`` argument of the loop functions:
    "default" (:func:`default_lut`), "ours" (:func:`our_lut`), None/"none" (no
    modulus), an identifier, a path or a table."""
    if lut is None or (isinstance(lut, str) and lut.lower() in ("none", "")):
        return None, "no look-up table given: E_a and the viscosities are not computed"
    if isinstance(lut, str) and lut == "default":
        return default_lut()
    if isinstance(lut, str) and lut == "ours":
        t = our_lut()
        return t, f"{t.identifier} (bundled, made by this project's simulator)"
    from rtdc_analysis.io.lut import resolve_lut

    t = resolve_lut(lut)
    return t, t.identifier


def kelvin_voigt_passage(radius_um: float = 5.0, tau_s: float = 2e-4, *,
                         emodulus_pa: float | None = None, lut=None,
                         eps1: float | None = None, eps2: float = 0.3,
                         asymmetry: float = 0.04, velocity_m_s: float = 0.17,
                         x_start_um: float = -40.0, x_end_um: float = 340.0,
                         y_um: float = 0.0, inlet_rise_um: float = 10.0,
                         n_points: int = 256, n_states: int = 400) -> Passage:
    """An analytic passage whose true contours follow a Kelvin–Voigt creep in I² exactly.

    The cell moves at ``velocity_m_s`` from ``x_start_um`` to ``x_end_um``
    (inlet at 0) on the line y = ``y_um``. After the inlet (t ≥ 0, t the time
    since the inlet) the squared inertia ratio of its outline is

        I²(t) = ε1 + ε2·exp(−t/τ)       (seed §3.5, (3.19))

    with τ = ``tau_s``; before the inlet it rises from 1 to ε1 + ε2 over
    ``inlet_rise_um`` (the stretch at the entry). The outline is
    :func:`rtdc_analysis.synth.cell_contour` of ``radius_um`` with the bullet
    term ``asymmetry`` and the elongation that gives that I² (area preserved:
    the projected area stays πr²).

    The stationary strain ε1 is ``eps1``, or — with ``emodulus_pa`` and a
    ``lut`` — the one whose stationary shape (area_um, deform) the table maps
    to ``emodulus_pa`` at its own channel width and flow rate; then
    ``truth['viscosity_pa_s']`` = E·τ. Without either, ε1 = 1.02 and E is the
    table's value of the stationary shape when a ``lut`` is given, else NaN.
    ``n_states`` states are stored; :meth:`Passage.at` evaluates exactly at
    any time.
    """
    from rtdc_analysis.synth import cell_contour

    for name, v in (("radius_um", radius_um), ("tau_s", tau_s), ("velocity_m_s", velocity_m_s),
                    ("inlet_rise_um", inlet_rise_um)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive, got {v}")
    if not x_start_um < 0 < x_end_um:
        raise ValueError(f"the passage must cross the inlet: x_start_um < 0 < x_end_um, got "
                         f"{x_start_um}, {x_end_um}")
    if not eps2 >= 0:
        raise ValueError(f"eps2 (the extra strain at the inlet) must be ≥ 0, got {eps2}")
    table = _i2_of_elongation(float(asymmetry), int(n_points))
    lut_obj = None
    if lut is not None:
        from rtdc_analysis.io.lut import resolve_lut

        lut_obj = resolve_lut(lut)
    if emodulus_pa is not None:
        if eps1 is not None:
            raise ValueError("give eps1 or emodulus_pa (with a lut), not both")
        if lut_obj is None:
            raise ValueError("emodulus_pa needs a look-up table (lut=) to place the stationary "
                             "shape on its isoelastic line")
        eps1 = _eps1_for_emodulus(radius_um, emodulus_pa, asymmetry, n_points, lut_obj, table)
    elif eps1 is None:
        eps1 = 1.02
    v_um_s = velocity_m_s * 1e6

    def i2_at(t):
        t = np.asarray(t, float)
        x = t * v_um_s
        after = eps1 + eps2 * np.exp(-np.maximum(t, 0) / tau_s)
        rise = 1.0 + (eps1 + eps2 - 1.0) * np.exp(np.minimum(x, 0) / inlet_rise_um)
        return np.where(t >= 0, after, rise)

    def evaluate(t):
        t = np.atleast_1d(np.asarray(t, float))
        x = t * v_um_s
        elong = _elongation_for_i2(i2_at(t), table)
        conts = [cell_contour(radius_um, elongation=k, asymmetry=asymmetry, n_points=n_points,
                              centre_um=(xi, y_um)) for k, xi in zip(elong, x)]
        # the egg term moves the centroid: put the area centroid on the path
        out = []
        for c, xi in zip(conts, x):
            cen, _ = polar_resample(c, 16)
            out.append(c - [cen[0] - xi, cen[1] - y_um])
        return out, x, np.full(t.shape, velocity_m_s)

    t_states = np.linspace(x_start_um / v_um_s, x_end_um / v_um_s, n_states)
    contours, x_states, v_states = evaluate(t_states)
    truth = {"radius_um": float(radius_um), "tau_s": float(tau_s), "eps1": float(eps1),
             "eps2": float(eps2), "asymmetry": float(asymmetry), "t_inlet_s": 0.0,
             "velocity_m_s": float(velocity_m_s), "volume_um3": 4 / 3 * math.pi * radius_um**3,
             "source": "analytic Kelvin-Voigt passage"}
    e_true = float("nan")
    if emodulus_pa is not None:
        e_true = float(emodulus_pa)
    elif lut_obj is not None:
        e_true = float(_lut_emodulus(lut_obj, *_stationary_shape(radius_um, eps1, asymmetry,
                                                                 n_points, table)))
    truth["emodulus_pa"] = e_true
    truth["viscosity_pa_s"] = e_true * tau_s
    truth["lut"] = lut_obj.identifier if lut_obj is not None else ""
    return Passage(t_states, x_states, v_states, contours, truth, evaluate)


def _stationary_shape(radius_um, eps1, asymmetry, n_points, table):
    from rtdc_analysis.contour import measure
    from rtdc_analysis.synth import cell_contour

    k = _elongation_for_i2(eps1, table)
    m = measure([cell_contour(radius_um, elongation=float(k), asymmetry=asymmetry,
                              n_points=n_points)], 1.0)
    return float(m["area_um"].iloc[0]), float(m["deform"].iloc[0])


def _lut_emodulus(lut, area_um, deform):
    from rtdc_analysis.emodulus import LUTRangeWarning, get_emodulus

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LUTRangeWarning)
        return float(get_emodulus(np.array([area_um]), np.array([deform]), lut=lut,
                                  channel_width_um=lut.channel_width_um,
                                  flow_rate_ul_s=lut.flow_rate_ul_s)[0])


def _eps1_for_emodulus(radius_um, emodulus_pa, asymmetry, n_points, lut, table):
    """ε1 (stationary I²) whose stationary shape the LUT maps to ``emodulus_pa``.

    E falls as the stationary strain grows: a vectorised scan brackets the
    root, bisection refines it to 1e-9 in ε1.
    """
    from rtdc_analysis.contour import measure
    from rtdc_analysis.emodulus import LUTRangeWarning, get_emodulus
    from rtdc_analysis.synth import cell_contour

    def e_of(eps):
        eps = np.atleast_1d(eps)
        k = _elongation_for_i2(eps, table)
        m = measure([cell_contour(radius_um, elongation=float(ki), asymmetry=asymmetry,
                                  n_points=n_points) for ki in k], 1.0, columns="dclab")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LUTRangeWarning)
            return get_emodulus(m["area_um"].to_numpy(), m["deform"].to_numpy(), lut=lut,
                                channel_width_um=lut.channel_width_um,
                                flow_rate_ul_s=lut.flow_rate_ul_s)

    lo, hi = max(table[1][0], 1.0 + 1e-4), min(table[1][-1], 2.5)
    grid = np.linspace(lo, hi, 240)
    vals = e_of(grid)
    ok = np.isfinite(vals)
    cross = ok[:-1] & ok[1:] & ((vals[:-1] - emodulus_pa) * (vals[1:] - emodulus_pa) <= 0)
    idx = np.flatnonzero(cross)
    if idx.size == 0:
        rng = (np.nanmin(vals), np.nanmax(vals)) if ok.any() else (np.nan, np.nan)
        raise ValueError(f"a cell of radius {radius_um} µm with this shape cannot have "
                         f"E = {emodulus_pa:g} Pa in LUT {lut.identifier!r} (reachable: "
                         f"{rng[0]:.0f}–{rng[1]:.0f} Pa)")
    a, b = grid[idx[0]], grid[idx[0] + 1]
    fa, fb = vals[idx[0]] - emodulus_pa, vals[idx[0] + 1] - emodulus_pa
    # Illinois regula falsi: E is piecewise linear in the LUT, a few steps suffice
    for _ in range(40):
        if fb == fa:
            break
        c = b - fb * (b - a) / (fb - fa)
        fc = float(e_of(c)[0]) - emodulus_pa
        if abs(fc) <= 1e-7 * emodulus_pa or abs(b - a) < 1e-12:
            return float(c)
        if fc * fb < 0:
            a, fa = b, fb
        else:
            fa *= 0.5
        b, fb = c, fc
    return float(b)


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


# ----------------------------------------------------------------------------
# seed Fig. 3.12 and 3.13 on runs
# ----------------------------------------------------------------------------
def fit_passage_curves(curve, *, measures: Sequence[str] = tuple(FIT_MEASURES),
                       window_x_um: tuple = (50.0, 300.0), inlet_x_um: float = 0.0
                       ) -> pd.DataFrame:
    """Kelvin–Voigt fits of simulated strain curves, without imaging (seed Fig. 3.12a).

    ``curve``: a :class:`Passage`, or a measures table with ``time_s``,
    ``x_um`` (inlet at ``inlet_x_um``) and the strain columns
    (``inert_ratio_raw``, ``deform_even``, ``deform_odd``). The clock is the
    time since the cell's centre crossed the inlet; samples with
    x − inlet in ``window_x_um`` are fitted. One row per measure with the
    fit fields of :class:`rtdc_analysis.relax.KelvinVoigtFit`.
    """
    from rtdc_analysis import relax

    m = curve.measures() if isinstance(curve, Passage) else pd.DataFrame(curve)
    for col in ("time_s", "x_um"):
        if col not in m:
            raise ValueError(f"the curve lacks {col!r}")
    t = m["time_s"].to_numpy(float)
    x = m["x_um"].to_numpy(float)
    t_inlet = crossing_time(t, x, inlet_x_um)
    rows = []
    for measure in measures:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", relax.StrainMeasureWarning)
            strain = relax.strain_measure(m, measure)
        if not np.isfinite(t_inlet):
            fit = {"tau_s": np.nan, "identified": False,
                   "reason": f"the cell never reaches the inlet x = {inlet_x_um:g} µm"}
        else:
            fit = relax.fit_relaxation_curve(x, strain, t_s=t - t_inlet, inlet_x_um=inlet_x_um,
                                             window_x_um=window_x_um).as_dict()
        rows.append({"measure": measure, **fit, "t_inlet_s": t_inlet})
    return pd.DataFrame(rows)


def stationary_emodulus(measures: pd.DataFrame, lut, *,
                        stationary_x_um: tuple = SIM_STATIONARY_X_UM,
                        inlet_x_um: float = 0.0) -> tuple:
    """(E_a [Pa], area [µm²], deform) of the true contours in the stationary region (seed §3.4).

    The mean ``area_um`` and ``deform`` (convex hull, as Shape-In) of the rows
    with x − ``inlet_x_um`` in ``stationary_x_um`` are looked up in ``lut``
    (no pixelation correction: simulated contours are exact). NaN when no row
    lies there or the point is outside the table.
    """
    from rtdc_analysis.emodulus import LUTRangeWarning, get_emodulus
    from rtdc_analysis.io.lut import resolve_lut

    m = pd.DataFrame(measures)
    for col in ("x_um", "area_um", "deform"):
        if col not in m:
            raise ValueError(f"the measures lack {col!r}")
    x = m["x_um"].to_numpy(float) - inlet_x_um
    sel = (x >= stationary_x_um[0]) & (x <= stationary_x_um[1])
    if not sel.any():
        return float("nan"), float("nan"), float("nan")
    area = float(m["area_um"].to_numpy(float)[sel].mean())
    deform = float(m["deform"].to_numpy(float)[sel].mean())
    table = resolve_lut(lut)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LUTRangeWarning)
        e = float(get_emodulus(np.array([area]), np.array([deform]), lut=table,
                               channel_width_um=table.channel_width_um,
                               flow_rate_ul_s=table.flow_rate_ul_s)[0])
    return e, area, deform


_VISCOSITY_ROW_COLUMNS = ["run_id", "measure", "radius_um", "emodulus_pa", "eta_true_pa_s",
                          "tau_a_s", "eta_a_pa_s", "identified", "reason", "eps1", "eps2",
                          "emodulus_a_pa", "eta_a_lut_pa_s"]


def viscosity_rows(records, *, measures: Sequence[str] = tuple(FIT_MEASURES),
                   window_x_um: tuple = SIM_FIT_WINDOW_X_UM, inlet_x_um: float = 0.0,
                   scene: str | None = "inflow", lut=None,
                   stationary_x_um: tuple = SIM_STATIONARY_X_UM) -> pd.DataFrame:
    """η_a = E·τ_a of every simulated run and measure beside the true η (seed Fig. 3.12b).

    ``records``: store runs (:class:`~rtdc_analysis.store.RunRecord`, e.g.
    ``ReferenceStore(path).records()``) with parameters ``radius_um``,
    ``emodulus_pa``, ``viscosity_pa_s`` (and ``scene``; only ``scene`` runs
    are used unless None). ``eta_a_pa_s`` uses the simulated modulus E (the
    seed's regression uses r, E and η_a as explanatory variables); with a
    ``lut`` (a table, a path, "ours" or "default") also the apparent modulus
    ``emodulus_a_pa`` of the stationary true contours
    (:func:`stationary_emodulus`) and ``eta_a_lut_pa_s`` = E_a·τ_a, as an
    experiment would compute it. The fit window and the stationary region
    default to :data:`SIM_FIT_WINDOW_X_UM` and :data:`SIM_STATIONARY_X_UM`
    (the seed's window ends at the outlet, 300 µm; see there why ours ends
    earlier). Columns: ``run_id``, ``measure``,
    ``radius_um``, ``emodulus_pa``, ``eta_true_pa_s``, ``tau_a_s``,
    ``eta_a_pa_s``, ``identified``, ``reason``, ``eps1``, ``eps2``,
    ``emodulus_a_pa``, ``eta_a_lut_pa_s``.
    """
    table = None
    if lut is not None:
        table, note = _resolve_loop_lut(lut)
        if table is None:
            raise ValueError(note)
    rows = []
    for rec in records:
        p = rec.parameters
        if rec.status != "done" or (scene is not None and p.get("scene") != scene):
            continue
        fits = fit_passage_curves(rec.measures, measures=measures, window_x_um=window_x_um,
                                  inlet_x_um=inlet_x_um)
        e_a = (stationary_emodulus(rec.measures, table, stationary_x_um=stationary_x_um,
                                   inlet_x_um=inlet_x_um)[0] if table is not None else np.nan)
        for _, f in fits.iterrows():
            e = float(p["emodulus_pa"])
            rows.append({"run_id": rec.run_id, "measure": f["measure"],
                         "radius_um": float(p["radius_um"]), "emodulus_pa": e,
                         "eta_true_pa_s": float(p.get("viscosity_pa_s", np.nan)),
                         "tau_a_s": f["tau_s"], "eta_a_pa_s": e * f["tau_s"],
                         "identified": bool(f["identified"]), "reason": f["reason"],
                         "eps1": f.get("eps1", np.nan), "eps2": f.get("eps2", np.nan),
                         "emodulus_a_pa": e_a, "eta_a_lut_pa_s": e_a * f["tau_s"]})
    return pd.DataFrame(rows, columns=_VISCOSITY_ROW_COLUMNS)


#: the fit's reason when τ ran to the end of its search range (no measurement of τ at all)
_AT_BOUND = "edge of the search range"


def refit_correction(rows: pd.DataFrame, *, measure: str = "inert_ratio_sq",
                     identified_only: bool = False, drop_at_bound: bool = False,
                     eta_a_column: str = "eta_a_pa_s", emodulus_column: str = "emodulus_pa"):
    """Our regression η_true ~ r + E + η_a (seed §3.5) beside the paper's.

    ``rows``: :func:`viscosity_rows` (or any table with ``measure``,
    ``radius_um``, ``emodulus_pa``, ``eta_a_pa_s``, ``eta_true_pa_s``).
    Returns ``(correction, table)``: the
    :class:`~rtdc_analysis.relax.ViscosityCorrection` fitted on the
    ``measure`` rows (the seed uses I²) and a table of the coefficients
    (r [1/µm·Pa s], E [s], η_a [1], intercept [Pa s]) and R², ours and the
    paper's (−5.49e-3, −1.82e-5, 1.12, −0.01; R² = 0.98).
    ``identified_only`` keeps the rows whose fit identifies τ (``identified``);
    ``drop_at_bound`` drops only those whose τ ran to the edge of the search
    range (``reason``; e.g. a cell relaxed before the window starts), keeping
    τ's that are merely poorly bounded (longer than half the window, as for
    η = 1 Pa s). ``eta_a_column`` / ``emodulus_column`` choose the explanatory η_a and E
    (e.g. ``"eta_a_lut_pa_s"`` and ``"emodulus_a_pa"``: the look-up values of
    :func:`viscosity_rows` instead of the simulated E).
    """
    from rtdc_analysis.relax import PAPER_CORRECTION, fit_correction

    sel = rows[rows["measure"] == measure] if "measure" in rows else rows
    for col in (eta_a_column, emodulus_column):
        if col not in sel:
            raise ValueError(f"the rows lack {col!r}")
    sel = sel.assign(eta_a_pa_s=sel[eta_a_column], emodulus_pa=sel[emodulus_column])
    if identified_only and "identified" in sel:
        sel = sel[sel["identified"].astype(bool)]
    if drop_at_bound and "reason" in sel:
        sel = sel[~sel["reason"].fillna("").astype(str).str.contains(_AT_BOUND, regex=False)]
    if "eta_true_pa_s" in sel and sel["eta_true_pa_s"].nunique() < 2:
        raise ValueError("the regression needs runs with at least two different true "
                         "viscosities (η is its response)")
    ours = fit_correction(sel)
    names = ("coef_radius_per_um", "coef_emodulus_per_pa", "coef_eta_a", "intercept_pa_s", "r2")
    table = pd.DataFrame({"term": ["r [µm]", "E [Pa]", "η_a [Pa s]", "intercept", "R²"],
                          "ours": [getattr(ours, n) for n in names],
                          "paper": [getattr(PAPER_CORRECTION, n) for n in names]})
    table.attrs["n_samples"] = ours.n_samples
    return ours, table


def volume_error(measures: pd.DataFrame, *, true_volume_um3: float | None = None,
                 volume_column: str = "volume_rot") -> pd.DataFrame:
    """Relative error of the rotational volume over the channel (seed §3.6, Fig. 3.13).

    ΔV = (V_rot − V0)/V0 with V_rot the volume of revolution of the camera
    contour about the x axis (``volume_rot``, seed §3.6; or ``volume``,
    dclab's variant) and V0 the true volume: the simulator's ``volume_um3``
    of each row, else ``true_volume_um3``. Also returns the true relative
    volume change of the cell (``volume_change``: the incompressibility
    check, Fig. 3.13's dotted lines) when the table has it.
    """
    m = pd.DataFrame(measures)
    if volume_column not in m:
        raise ValueError(f"the measures lack {volume_column!r} (the rotational volume)")
    if "volume_um3" in m:
        v0 = m["volume_um3"].to_numpy(float)
    elif true_volume_um3 is not None:
        v0 = np.full(len(m), float(true_volume_um3))
    else:
        raise ValueError("no true volume: the measures lack 'volume_um3'; pass true_volume_um3")
    out = pd.DataFrame({c: m[c] for c in ("time_s", "x_um") if c in m})
    out["volume_error"] = (m[volume_column].to_numpy(float) - v0) / v0
    if "volume_change" in m:
        out["volume_change"] = m["volume_change"].to_numpy(float)
    return out


def volume_error_summary(records, *, inflow_x_um: float = 50.0, outflow_x_um: float = 250.0,
                         stationary_x_um: tuple = (200.0, 300.0)) -> pd.DataFrame:
    """Per run: the rotational-volume error at inflow, in the channel and at the outflow.

    Columns ``inflow_min`` (most negative ΔV with x ≤ ``inflow_x_um``; paper
    −27.2 % at E = 1 kPa), ``stationary_max_abs`` (largest |ΔV| in
    ``stationary_x_um``; paper < 0.5 %, −1.6 % for r = 7 µm, E = 1 kPa),
    ``outflow_max`` (largest ΔV with x ≥ ``outflow_x_um``; paper +26.6 %),
    ``volume_change_max_abs`` (the simulator's own volume conservation;
    paper < 0.32 %) beside ``run_id``, scene, r, E, η.
    """
    rows = []
    for rec in records:
        if rec.status != "done" or "volume_rot" not in rec.measures:
            continue
        p = rec.parameters
        v0 = None if "volume_um3" in rec.measures else 4 / 3 * math.pi * float(
            p["radius_um"]) ** 3
        ve = volume_error(rec.measures, true_volume_um3=v0)
        x = ve["x_um"].to_numpy(float) if "x_um" in ve else np.zeros(len(ve))
        err = ve["volume_error"].to_numpy(float)

        def pick(mask, fn):
            return float(fn(err[mask])) if mask.any() else float("nan")

        stat = (x >= stationary_x_um[0]) & (x <= stationary_x_um[1])
        rows.append({
            "run_id": rec.run_id, "scene": p.get("scene", ""),
            "radius_um": p.get("radius_um"), "emodulus_pa": p.get("emodulus_pa"),
            "viscosity_pa_s": p.get("viscosity_pa_s"),
            "inflow_min": pick(x <= inflow_x_um, np.min),
            "stationary_max_abs": float(np.max(np.abs(err[stat]))) if stat.any() else np.nan,
            "outflow_max": pick(x >= outflow_x_um, np.max),
            "volume_change_max_abs": float(np.max(np.abs(ve["volume_change"])))
            if "volume_change" in ve else np.nan,
        })
    return pd.DataFrame(rows)
