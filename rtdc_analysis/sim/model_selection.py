"""Model no more than the scene needs: when is the axisymmetric model good enough? (seed §3.2.4, Fig. 3.6b)

The seed finds that the axisymmetric (equivalent-radius pipe) model and the
real square channel agree for small and stiff cells and diverge for large
soft ones. This module turns that into numbers and a decision:

:func:`axisymmetric_error_map`
    For stationary points (r, E) of the axisymmetric model, the error made
    by using it instead of the square channel, in two measures:
    ``deform_error`` = D_axi / D_3d − 1 at the same (r, E), and
    ``emodulus_error`` = E_axi(shape_3d) / E − 1: the modulus the
    axisymmetric model assigns to the square channel's shape (read from
    HE-2D-FEM-22, the same model as ours to 0.5 %, benchmarks/README.md)
    relative to the true E — what a user loses in E by analysing a real
    (square-channel) measurement with the axisymmetric model. The square
    channel's shape comes from our 3D runs where given (``reference =
    "ours-3d"``) and otherwise from dclab's HE-3D-FEM-22 isoelastic at the
    axisymmetric area (``reference = "HE-3D-FEM-22"``; the areas of both
    models differ by < 0.5 %).
:func:`fit_deform_correction`
    The axisymmetric result plus a correction: D_3d ≈ D_axi·(1 + c₀ + c₁·(r/h)² + c₂·D_axi)
    (h = half the channel width) fitted by least squares on the map, with
    its residual stated (max and RMS of the relative D error).
:func:`passage_model_error`
    For a passage simulated in both models: the relative D error of the
    axisymmetric passage against the 3D one along x, the stretches of x where
    it is within 1 % and 3 %, and the error in the relaxation time τ of the
    inertia-ratio fit (§3.5).
:func:`choose_model`
    The cheapest model whose expected error at (r, E) meets a tolerance:
    ``"axisymmetric"`` (seconds), ``"axisymmetric+correction"`` (same cost,
    when the fitted correction's residual meets it), or ``"square3d"``
    (minutes). The expected error is interpolated linearly over (r, log E)
    on the map; outside the map's hull the 3D model is chosen (no
    extrapolation of an error estimate).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import pandas as pd

__all__ = [
    "MODEL_COST_S",
    "axisymmetric_error_map",
    "fit_deform_correction",
    "DeformCorrection",
    "ModelChoice",
    "choose_model",
    "table_deform",
    "default_error_map",
    "passage_model_error",
    "default_passage_map",
]

#: typical wall time [s] of one stationary point on the 2-core machine, 1 thread, at each model's
#: default mesh (benchmarks/README.md, 3D section: axisymmetric level 1 3–16 s, square3d level 0
#: 19–60 s; level 1 65–70 s)
MODEL_COST_S = {"axisymmetric": 10.0, "axisymmetric+correction": 10.0, "square3d": 30.0}

_METRICS = ("emodulus_error", "deform_error")


def table_deform(lut: str, area_um, emodulus_pa) -> np.ndarray:
    """D of a look-up table on its isoelastic E at the convex area ``area_um`` [µm²] (NaN outside).

    Linear interpolation on the Delaunay triangulation of the table in
    (area, E), both axes divided by the table maxima (the normalisation
    dclab uses for the inverse look-up).
    """
    from scipy.interpolate import griddata

    from rtdc_analysis.io.lut import resolve_lut

    table = resolve_lut(lut)
    data = np.asarray(table.data, dtype=float)
    a, d, e_kpa = data[:, 0], data[:, 1], data[:, 2]
    area_um, emodulus_pa = np.broadcast_arrays(np.atleast_1d(np.asarray(area_um, float)),
                                               np.atleast_1d(np.asarray(emodulus_pa, float)))
    q = np.column_stack([area_um / a.max(), emodulus_pa / 1e3 / e_kpa.max()])
    return griddata(np.column_stack([a / a.max(), e_kpa / e_kpa.max()]), d, q, method="linear")


def _lookup_pa(lut, area_um, deform):
    from rtdc_analysis.emodulus import get_emodulus

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return get_emodulus(np.atleast_1d(area_um), np.atleast_1d(deform), lut=lut, channel_width_um=20.0,
                            flow_rate_ul_s=0.04, pixel_size_um=0.0)


def axisymmetric_error_map(axisymmetric: pd.DataFrame, square3d: Optional[pd.DataFrame] = None, *,
                           axisymmetric_lut: str = "HE-2D-FEM-22",
                           square3d_lut: str = "HE-3D-FEM-22",
                           remove_table_floor: bool = True) -> pd.DataFrame:
    """The axisymmetric model's error against the square channel at each of its points.

    Parameters
    ----------
    axisymmetric
        Stationary axisymmetric results with columns ``radius_um``,
        ``emodulus_pa``, ``area_um``, ``deform`` (20 µm channel, 0.04 µl/s,
        the seed's buffer — the tables' conditions).
    square3d
        Optional 3D results (same columns) at some of those (r, E).
    axisymmetric_lut, square3d_lut
        Tables standing in for the two models where we have no run.
    remove_table_floor
        Subtract the stiff-cell floor of ``square3d_lut`` (the D it gives a
        rigid sphere, :func:`rtdc_analysis.emodulus.deformation_floor`) from
        the D read off it; HE-3D-FEM-22's is 1.7e-4, an artefact of its
        contours (benchmarks/README.md, "3D square channel").

    Returns
    -------
    DataFrame with ``radius_um, emodulus_pa, deform_axi, area_axi,
    deform_3d, area_3d, reference, deform_error, emodulus_error`` (NaN with
    ``reference = "outside HE-3D-FEM-22"`` where the table has no such point).
    """
    need = {"radius_um", "emodulus_pa", "area_um", "deform"}
    for name, df in (("axisymmetric", axisymmetric), ("square3d", square3d)):
        if df is not None and not need <= set(df.columns):
            raise ValueError(f"{name} results need the columns {sorted(need)}, got {sorted(df.columns)}")
    ax = axisymmetric[list(need)].astype(float).reset_index(drop=True)
    out = pd.DataFrame({"radius_um": ax["radius_um"], "emodulus_pa": ax["emodulus_pa"],
                        "deform_axi": ax["deform"], "area_axi": ax["area_um"]})
    ours = {}
    if square3d is not None:
        for _, row in square3d.iterrows():
            ours[(float(row["radius_um"]), float(row["emodulus_pa"]))] = (float(row["area_um"]), float(row["deform"]))
    d3, a3, ref = [], [], []
    floor = None
    for _, row in out.iterrows():
        key = (float(row["radius_um"]), float(row["emodulus_pa"]))
        if key in ours:
            a3.append(ours[key][0])
            d3.append(ours[key][1])
            ref.append("ours-3d")
        else:
            d = float(table_deform(square3d_lut, row["area_axi"], row["emodulus_pa"])[0])
            if remove_table_floor:
                if floor is None:
                    from rtdc_analysis.emodulus import deformation_floor

                    floor = deformation_floor(square3d_lut).floor
                d -= floor
            a3.append(float(row["area_axi"]))
            d3.append(d)
            ref.append(square3d_lut if np.isfinite(d) else f"outside {square3d_lut}")
    out["deform_3d"] = d3
    out["area_3d"] = a3
    out["reference"] = ref
    out["deform_error"] = out["deform_axi"] / out["deform_3d"] - 1.0
    e_axi = _lookup_pa(axisymmetric_lut, out["area_3d"].to_numpy(), out["deform_3d"].to_numpy())
    out["emodulus_error"] = e_axi / out["emodulus_pa"].to_numpy() - 1.0
    return out


@dataclass(frozen=True)
class DeformCorrection:
    """D_3d ≈ D_axi·(1 + c₀ + c₁·(r/h)² + c₂·D_axi), fitted on an error map.

    ``max_error`` / ``rms_error``: relative D error of the corrected value on
    the fitting points; ``n_points`` how many.
    """

    coefficients: tuple
    half_width_um: float
    max_error: float
    rms_error: float
    n_points: int

    def __call__(self, deform_axi, radius_um):
        """Corrected (square-channel) deformation for axisymmetric D at cell radius r [µm]."""
        d = np.asarray(deform_axi, dtype=float)
        x = (np.asarray(radius_um, dtype=float) / self.half_width_um) ** 2
        c0, c1, c2 = self.coefficients
        return d * (1.0 + c0 + c1 * x + c2 * d)


def fit_deform_correction(error_map: pd.DataFrame, *, channel_width_um: float = 20.0) -> DeformCorrection:
    """Least-squares fit of :class:`DeformCorrection` to the finite rows of ``error_map``."""
    m = error_map[np.isfinite(error_map["deform_3d"]) & np.isfinite(error_map["deform_axi"])]
    if len(m) < 3:
        raise ValueError(f"the correction has 3 coefficients and needs at least 3 points, got {len(m)}")
    h = 0.5 * channel_width_um
    d = m["deform_axi"].to_numpy()
    x = (m["radius_um"].to_numpy() / h) ** 2
    ratio = m["deform_3d"].to_numpy() / d - 1.0
    A = np.column_stack([np.ones_like(d), x, d])
    coef, *_ = np.linalg.lstsq(A, ratio, rcond=None)
    corr = DeformCorrection(tuple(float(c) for c in coef), h, 0.0, 0.0, len(m))
    rel = corr(d, m["radius_um"].to_numpy()) / m["deform_3d"].to_numpy() - 1.0
    return DeformCorrection(corr.coefficients, h, float(np.max(np.abs(rel))), float(np.sqrt(np.mean(rel**2))), len(m))


@dataclass(frozen=True)
class ModelChoice:
    """The cheapest adequate model, the expected error and why."""

    model: str
    expected_error: float
    reason: str
    cost_s: float = field(default=0.0)


def _interpolated_abs_error(error_map, radius_um, emodulus_pa, metric):
    from scipy.interpolate import griddata

    m = error_map[np.isfinite(error_map[metric])]
    if len(m) < 3:
        return np.nan
    pts = np.column_stack([m["radius_um"].to_numpy(), np.log(m["emodulus_pa"].to_numpy())])
    q = np.array([[float(radius_um), np.log(float(emodulus_pa))]])
    return float(griddata(pts, np.abs(m[metric].to_numpy()), q, method="linear")[0])


def passage_model_error(axisymmetric, square3d, *, tolerances=(0.01, 0.03), deform_floor_fraction: float = 0.2,
                        tau_window_um=(10.0, 150.0)) -> dict:
    """The axisymmetric passage against the 3D one (two :class:`~.result.SimulationResult` of one scene).

    On the common stretch of x (800 points), where the 3D D exceeds
    ``deform_floor_fraction`` of its maximum (the relative error of a near
    sphere means nothing): ``deform_error_max`` = max |D_axi/D_3d − 1|,
    ``deform_error_end`` at the last common x, ``within`` {tolerance: (x_from,
    x_to) [µm] of the first and last x where the error is within it, and the
    fraction of the stretch it covers}; ``tau_error`` = τ_axi/τ_3d − 1 of the
    Kelvin–Voigt fit of the inertia ratio over ``tau_window_um`` (NaN when a
    fit fails).
    """
    from rtdc_analysis.closedloop import fit_passage_curves

    a, b = axisymmetric.measures, square3d.measures
    lo, hi = max(a["x_um"].iloc[0], b["x_um"].iloc[0]), min(a["x_um"].iloc[-1], b["x_um"].iloc[-1])
    if not hi > lo:
        raise ValueError("the two passages have no stretch of x in common")
    xs = np.linspace(lo, hi, 800)
    da, db = np.interp(xs, a["x_um"], a["deform"]), np.interp(xs, b["x_um"], b["deform"])
    big = db > deform_floor_fraction * db.max()
    rel = np.abs(da / db - 1.0)
    within = {}
    for tol in tolerances:
        ok = xs[big & (rel <= tol)]
        within[tol] = (float(ok.min()) if ok.size else np.nan, float(ok.max()) if ok.size else np.nan,
                       float(ok.size / max(int(big.sum()), 1)))

    def tau(m):
        fit = fit_passage_curves(m[["time_s", "x_um", "inert_ratio_raw"]], measures=("inert_ratio_sq",),
                                 window_x_um=tau_window_um)
        return float(fit["tau_s"].iloc[0]) if len(fit) else np.nan

    return {"x_from_um": float(lo), "x_to_um": float(hi), "deform_error_max": float(np.max(rel[big])),
            "deform_error_end": float(da[-1] / db[-1] - 1.0), "within": within,
            "tau_error": tau(a) / tau(b) - 1.0}


def default_passage_map() -> pd.DataFrame:
    """The measured passage comparisons (benchmarks/bench_passage3d.py, "3D passage" in benchmarks/README.md):
    per (scene, r, E, η) the axisymmetric passage's D error over the channel and its τ error."""
    return pd.DataFrame(_OUR_PASSAGES, columns=["scene", "radius_um", "emodulus_pa", "viscosity_pa_s",
                                                "deform_error", "tau_error"])


def _passage_error(passage_map, scene, radius_um, emodulus_pa, metric):
    """The measured error of the nearest compared passage within 0.5 µm and a factor 1.25 in E (else NaN)."""
    m = passage_map[passage_map["scene"] == scene]
    near = m[(np.abs(m["radius_um"] - radius_um) <= 0.5) & (np.abs(np.log(m["emodulus_pa"] / emodulus_pa))
                                                              <= np.log(1.25))]
    column = {"deform_error": "deform_error", "emodulus_error": "deform_error", "tau_error": "tau_error"}[metric]
    values = np.abs(near[column].to_numpy(dtype=float))
    return float(values.max()) if values.size and np.all(np.isfinite(values)) else np.nan


def choose_model(radius_um: float, emodulus_pa: float, tolerance: float, error_map: pd.DataFrame, *,
                 metric: str = "emodulus_error", correction: Optional[DeformCorrection] = None,
                 scene: str = "stationary", passage_map: Optional[pd.DataFrame] = None) -> ModelChoice:
    """The cheapest model whose expected error at (r, E) is within ``tolerance``.

    ``tolerance`` is relative (0.02 = 2 %) in ``metric`` (``"emodulus_error"``,
    the default, or ``"deform_error"``; passages also ``"tau_error"``). With a
    ``correction``, the corrected axisymmetric model is offered when its
    stated residual (``max_error``, a D error; in E it is about half of that
    as D ∝ E⁻², so the D residual is used as a conservative bound for both
    metrics) is within the tolerance. ``scene`` "inflow"/"outflow": the
    passage's error along the channel from ``passage_map`` (default
    :func:`default_passage_map`), which must have a compared passage within
    0.5 µm and a factor 1.25 in E, and be no smaller than the stationary
    error of ``error_map`` (the passage ends in the stationary state); with
    none, the 3D passage.
    """
    if scene != "stationary":
        return _choose_passage_model(radius_um, emodulus_pa, tolerance, error_map, metric, scene,
                                     default_passage_map() if passage_map is None else passage_map)
    if metric not in _METRICS:
        raise ValueError(f"metric must be one of {_METRICS}, got {metric!r}")
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a positive fraction (0.02 = 2 %), got {tolerance!r}")
    if not (radius_um > 0 and emodulus_pa > 0):
        raise ValueError(f"radius_um and emodulus_pa must be positive, got {radius_um!r}, {emodulus_pa!r}")
    err = _interpolated_abs_error(error_map, radius_um, emodulus_pa, metric)
    if not np.isfinite(err):
        return ModelChoice("square3d", np.nan, f"(r, E) = ({radius_um:g} µm, {emodulus_pa:g} Pa) lies outside the "
                           "error map: no error estimate, so the 3D model", MODEL_COST_S["square3d"])
    if err <= tolerance:
        return ModelChoice("axisymmetric", err, f"axisymmetric error {100 * err:.3g} % ≤ {100 * tolerance:.3g} %",
                           MODEL_COST_S["axisymmetric"])
    if correction is not None and correction.max_error <= tolerance:
        return ModelChoice("axisymmetric+correction", correction.max_error,
                           f"axisymmetric error {100 * err:.3g} % > {100 * tolerance:.3g} %, the fitted correction's "
                           f"residual {100 * correction.max_error:.3g} % meets it",
                           MODEL_COST_S["axisymmetric+correction"])
    return ModelChoice("square3d", 0.0, f"axisymmetric error {100 * err:.3g} % > {100 * tolerance:.3g} %"
                       + ("" if correction is None else
                          f" and the correction's residual {100 * correction.max_error:.3g} % too"),
                       MODEL_COST_S["square3d"])


def _choose_passage_model(radius_um, emodulus_pa, tolerance, error_map, metric, scene, passage_map):
    if scene not in ("inflow", "outflow"):
        raise ValueError(f"scene must be 'stationary', 'inflow' or 'outflow', got {scene!r}")
    if metric not in _METRICS + ("tau_error",):
        raise ValueError(f"metric must be one of {_METRICS + ('tau_error',)}, got {metric!r}")
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a positive fraction (0.02 = 2 %), got {tolerance!r}")
    cost = 3600.0
    err = _passage_error(passage_map, scene, radius_um, emodulus_pa, metric)
    if not np.isfinite(err):
        return ModelChoice("square3d", np.nan, f"no {scene} passage compared with 3D near (r, E) = ({radius_um:g} µm, "
                           f"{emodulus_pa:g} Pa): no error estimate, so the 3D passage", cost)
    if metric != "tau_error":
        stationary = _interpolated_abs_error(error_map, radius_um, emodulus_pa, "deform_error")
        if np.isfinite(stationary):
            err = max(err, stationary)
    if err <= tolerance:
        return ModelChoice("axisymmetric", err, f"axisymmetric {scene} error {100 * err:.3g} % ≤ "
                           f"{100 * tolerance:.3g} % (measured against the 3D passage)", 60.0)
    return ModelChoice("square3d", 0.0, f"axisymmetric {scene} error {100 * err:.3g} % > {100 * tolerance:.3g} % "
                       "(measured against the 3D passage)", cost)


#: (scene, r µm, E Pa, η Pa s, max |D_axi/D_3d − 1| where D_3d > 0.2 max D_3d, τ_axi/τ_3d − 1) of
#: `python benchmarks/bench_passage3d.py --report` (axisymmetric level 1 against the finest complete 3D
#: run: level 1 at r = 5 µm, 1.5 kPa, else level 0; the outflow's τ is not fitted)
_OUR_PASSAGES: tuple = (
    ("inflow", 3.0, 1000.0, 0.125, 0.608, 0.087),
    ("inflow", 3.0, 1500.0, 0.125, 0.594, 0.064),
    ("inflow", 3.0, 3000.0, 0.125, 0.584, 0.057),
    ("inflow", 5.0, 1000.0, 0.125, 0.570, 0.103),
    ("inflow", 5.0, 1500.0, 0.125, 0.560, 0.068),
    ("inflow", 5.0, 3000.0, 0.125, 0.558, 0.028),
    ("inflow", 7.0, 1000.0, 0.125, 0.498, 0.100),
    ("inflow", 7.0, 1500.0, 0.125, 0.498, 0.059),
    ("inflow", 7.0, 3000.0, 0.125, 0.496, 0.002),
    ("outflow", 5.0, 1500.0, 0.125, 0.435, float("nan")),
)


def default_error_map() -> pd.DataFrame:
    """The error map of our own stationary runs (benchmarks/bench_3d.json, "3D square channel" in
    benchmarks/README.md): the axisymmetric model at mesh level 1 and, where it converged, the 3D
    model at level 0; elsewhere HE-3D-FEM-22 stands in (column ``reference``)."""
    axi = pd.DataFrame(_OUR_AXISYMMETRIC, columns=["radius_um", "emodulus_pa", "area_um", "deform"])
    sq = pd.DataFrame(_OUR_SQUARE3D, columns=["radius_um", "emodulus_pa", "area_um", "deform"])
    return axisymmetric_error_map(axi, sq)


#: (r µm, E Pa, area_um, deform) of `python benchmarks/bench_3d.py --part axi --level 1`
_OUR_AXISYMMETRIC = (
    (4.0, 1000.0, 49.9123, 0.0114314),
    (4.0, 1500.0, 50.115, 0.0048907),
    (4.0, 3000.0, 50.2283, 0.0011989),
    (5.0, 1000.0, 77.8408, 0.0196438),
    (5.0, 1500.0, 78.2512, 0.0082299),
    (5.0, 3000.0, 78.4697, 0.0019984),
    (6.0, 1000.0, 112.3701, 0.0324751),
    (6.0, 1500.0, 112.8063, 0.0132966),
    (6.0, 3000.0, 113.0277, 0.003213),
    (7.0, 1000.0, 155.2551, 0.0507901),
    (7.0, 1500.0, 154.5205, 0.0213082),
    (7.0, 3000.0, 154.0804, 0.0051991),
)
#: the same of `python benchmarks/bench_3d.py --part square3d --level 0`
_OUR_SQUARE3D = (
    (4.0, 1000.0, 49.8795, 0.0120045),
    (4.0, 1500.0, 50.0909, 0.0051162),
    (4.0, 3000.0, 50.2127, 0.0012613),
    (5.0, 1000.0, 77.875, 0.0224242),
    (5.0, 1500.0, 78.2397, 0.0088448),
    (5.0, 3000.0, 78.4598, 0.002128),
    (6.0, 1500.0, 112.8247, 0.0145284),
    (6.0, 3000.0, 113.0286, 0.0034813),
    (7.0, 1500.0, 154.2643, 0.024597),
    (7.0, 3000.0, 154.0051, 0.0058016),
)
