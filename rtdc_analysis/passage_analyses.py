"""The seed's Fig. 3.12 and 3.13 analyses on tables of simulated runs (no camera).

:func:`fit_passage_curves` (Kelvin–Voigt fits of simulated strain curves, seed
§3.5), :func:`stationary_emodulus` (E_a of the relaxed shape, §3.4),
:func:`viscosity_rows` (η_a = E·τ_a beside the true η, Fig. 3.12b),
:func:`refit_correction` (our regression coefficients beside the paper's) and
:func:`volume_error` / :func:`volume_error_summary` (the rotational-volume error
over the channel against the true volume, §3.6, Fig. 3.13).

Positions in µm after the inlet, times in s, moduli in Pa, viscosities in Pa s.
"""
from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np
import pandas as pd

from rtdc_analysis.loop_lut import resolve_loop_lut as _resolve_loop_lut
from rtdc_analysis.passages import Passage, crossing_time

__all__ = [
    "FIT_MEASURES",
    "SIM_FIT_WINDOW_X_UM",
    "SIM_STATIONARY_X_UM",
    "fit_passage_curves",
    "stationary_emodulus",
    "viscosity_rows",
    "refit_correction",
    "volume_error",
    "volume_error_summary",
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
_UNBOUNDED = "the data do not bound τ"


def refit_correction(rows: pd.DataFrame, *, measure: str = "inert_ratio_sq",
                     identified_only: bool = False, drop_at_bound: bool = False, drop_unbounded: bool = False,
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
    η = 1 Pa s). ``drop_unbounded`` also drops those whose confidence
    interval of τ is open (the data bound τ on neither side or one: a fit
    the data cannot check). ``eta_a_column`` / ``emodulus_column`` choose the explanatory η_a and E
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
    if drop_unbounded and "reason" in sel:
        sel = sel[~sel["reason"].fillna("").astype(str).str.contains(_UNBOUNDED, regex=False)]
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

