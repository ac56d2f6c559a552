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


def choose_model(radius_um: float, emodulus_pa: float, tolerance: float, error_map: pd.DataFrame, *,
                 metric: str = "emodulus_error", correction: Optional[DeformCorrection] = None) -> ModelChoice:
    """The cheapest stationary model whose expected error at (r, E) is within ``tolerance``.

    ``tolerance`` is relative (0.02 = 2 %) in ``metric`` (``"emodulus_error"``,
    the default, or ``"deform_error"``). With a ``correction``, the corrected
    axisymmetric model is offered when its stated residual (``max_error``, a
    D error; in E it is about half of that as D ∝ E⁻², so the D residual is
    used as a conservative bound for both metrics) is within the tolerance.
    """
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
