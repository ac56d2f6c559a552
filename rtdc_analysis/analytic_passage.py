"""An analytic passage whose true contours follow a Kelvin–Voigt creep in I² exactly.

:func:`kelvin_voigt_passage` builds a :class:`~rtdc_analysis.passages.Passage`
with an exactly known answer (seed §3.5): an area-preserving ellipse with a
bullet-shaped front (the egg term of :func:`rtdc_analysis.synth.cell_contour`)
whose elongation is solved, frame by frame, so that the true contour has
I²(t) = ε1 + ε2·e^(−t/τ) after the inlet. With a LUT its stationary shape can
be placed on the isoelastic line of a chosen E, so η = E·τ is known too.
:func:`run_analytic_passage` is the sweep runner ``"analytic_passage"``: its
measures, a cheap stand-in for a simulated passage (e.g. a test library).

Channel coordinates: x along the flow with the inlet at 0, y across, µm;
times in s, velocities in m/s, moduli in Pa, viscosities in Pa s.
"""
from __future__ import annotations

import functools
import math
import warnings

import numpy as np

from rtdc_analysis.passages import Passage, polar_resample

__all__ = ["kelvin_voigt_passage", "run_analytic_passage"]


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



def run_analytic_passage(radius_um: float, emodulus_pa: float, viscosity_pa_s: float, *,
                         strain_scale: float = 0.03, eps2: float = 0.3, n_states: int = 160,
                         x_start_um: float = -40.0, x_end_um: float = 300.0, **keywords):
    """Runner ``"analytic_passage"``: the measures of :func:`kelvin_voigt_passage` at (r, E, η).

    τ = η/E; the stationary strain ε1 = 1 + ``strain_scale``·(r/5 µm)²·(1.5 kPa/E)
    stands in for the look-up (stiffer or smaller cells deform less), so no table
    is needed. Returns ``{"measures": …}`` with ``time_s``, ``x_um``,
    ``velocity_m_s`` and the contour measures of every state.
    """
    eps1 = 1.0 + strain_scale * (float(radius_um) / 5.0) ** 2 * 1500.0 / float(emodulus_pa)
    p = kelvin_voigt_passage(float(radius_um), float(viscosity_pa_s) / float(emodulus_pa), eps1=eps1,
                             eps2=eps2, n_states=n_states, x_start_um=x_start_um, x_end_um=x_end_um,
                             **keywords)
    return {"measures": p.measures(), "summary": {"eps1": eps1, "tau_s": p.truth["tau_s"]}}
