"""Apparent Young's modulus from the stationary cell shape (seed §3.4).

At the end of the narrow channel a cell reaches a stationary shape; its convex
area A (``area_um``) and deformation D = 1 − 2√(πA)/L (seed Eq. 3.18, on the
convex hull as Shape-In/dcnum compute it) determine a unique Young's modulus
through a look-up table (LUT) computed by simulation (Mietke 2015, Mokbel 2017,
Wittwer 2022). The steps, in dclab's order:

1. pixelation correction of D (Herold 2017): subtract
   ΔD = 0.0012 + 0.020·e^(−A·k/7.1) + 0.010·e^(−A·k/38.6) + 0.005·e^(−A·k/296),
   k = (0.34 µm / pixel size)², computed on the measured (unscaled) area;
2. linear-elastic scaling of the table to the measured channel width W, flow
   rate Q and medium viscosity η (Mietke 2015): A' = A·(W'/W)²,
   E' = E·(Q'/Q)·(η'/η)·(W/W')³;
3. both axes divided by the table maxima, then piecewise-linear interpolation
   on the Delaunay triangulation of the table; points outside its convex hull
   are NaN (with a count and a :class:`LUTRangeWarning`), never extrapolated
   unless asked.

Unlike dclab, the triangulation (and a point-location order) is cached per
table, so repeated calls cost only the interpolation; the triangulation is the
same one scipy builds in ``griddata`` and the values equal dclab's to rounding.
Results are in Pa (dclab returns kPa).
"""
from __future__ import annotations

import collections
import dataclasses
import threading
import warnings

import numpy as np

from rtdc_analysis import medium as _medium
from rtdc_analysis.errors import InputError
from rtdc_analysis.io.lut import LookupTable, resolve_lut

__all__ = [
    "LUTRangeWarning",
    "ExtrapolationWarning",
    "get_emodulus",
    "pixelation_delta_deform",
    "scale_area_um",
    "scale_emodulus",
    "outside_lut",
    "DeformationFloor",
    "deformation_floor",
]


class LUTRangeWarning(UserWarning):
    """Some events lie outside the look-up table; their modulus is NaN."""


class ExtrapolationWarning(UserWarning):
    """Moduli were extrapolated beyond the look-up table (inaccurate)."""


def pixelation_delta_deform(area_um, pixel_size_um):
    """Pixelation bias ΔD of the deformation of a convex-hull contour (Herold 2017).

    ``deform_corrected = deform − ΔD``. ``area_um`` is the measured convex area
    [µm²], ``pixel_size_um`` the camera pixel size [µm]. The formula was fitted
    on circles of 0.4–20 µm radius imaged at 0.34 µm/px; other pixel sizes
    rescale the area by (0.34/px)².
    """
    pixel_size_um = float(pixel_size_um)
    if not pixel_size_um > 0:
        raise InputError(f"pixel_size_um must be positive, got {pixel_size_um}")
    pxscale = (0.34 / pixel_size_um) ** 2
    area_um = np.asarray(area_um, dtype=float)
    return (0.0012
            + 0.020 * np.exp(-area_um * pxscale / 7.1)
            + 0.010 * np.exp(-area_um * pxscale / 38.6)
            + 0.005 * np.exp(-area_um * pxscale / 296))


def scale_area_um(area_um, channel_width_in_um, channel_width_out_um):
    """Linear-elastic scaling of area [µm²] between channel widths: A' = A·(W'/W)²."""
    return np.asarray(area_um, dtype=float) * (channel_width_out_um / channel_width_in_um) ** 2


def scale_emodulus(emodulus, channel_width_in_um, channel_width_out_um, flow_rate_in_ul_s,
                   flow_rate_out_ul_s, viscosity_in_mpa_s, viscosity_out_mpa_s):
    """Linear-elastic scaling of a modulus (any unit): E' = E·(Q'/Q)·(η'/η)·(W/W')³.

    The stress on a cell scales with η·Q/W³ (Mietke 2015), so the modulus
    that produces the same (scaled) shape scales alike.
    """
    return (np.asarray(emodulus, dtype=float)
            * (flow_rate_out_ul_s / flow_rate_in_ul_s)
            * (np.asarray(viscosity_out_mpa_s, dtype=float) / viscosity_in_mpa_s)
            * (channel_width_in_um / channel_width_out_um) ** 3)


class _TableInterpolator:
    """Delaunay triangulation of a normalised LUT with fast, cache-friendly look-up."""

    #: largest number of cells per axis of the grid that orders query points
    ORDER_GRID_MAX = 256

    def __init__(self, lut: LookupTable):
        self.x_norm = float(lut.data[:, 0].max())
        self.deform_norm = float(lut.data[:, 1].max())
        points = np.column_stack([lut.data[:, 0] / self.x_norm, lut.data[:, 1] / self.deform_norm])
        # the same triangulation scipy.interpolate.griddata(method="linear") builds,
        # kept in the cache folder after the first use
        from rtdc_analysis.triangulation import Triangulation

        self.triangulation = Triangulation.of(points, f"lut-{lut.digest[:24]}")
        self._points = points
        self._emodulus_kpa = lut.data[:, 2]
        self._spline = None
        self._lock = threading.Lock()

    def _linear(self, xs: np.ndarray, ds: np.ndarray) -> np.ndarray:
        return self.triangulation.linear(xs, ds, self._emodulus_kpa)

    def __call__(self, x_norm: np.ndarray, deform_norm: np.ndarray) -> np.ndarray:
        """Interpolated E [LUT unit, kPa] at normalised points (NaN outside the hull)."""
        out = np.full(x_norm.shape, np.nan)
        ok = np.isfinite(x_norm) & np.isfinite(deform_norm)
        xs, ds = x_norm[ok], deform_norm[ok]
        if xs.size == 0:
            return out
        if xs.size > 64:
            # scipy walks from the previous point's triangle: visiting points in
            # spatial order makes each walk a few steps instead of ~sqrt(N)
            # about one query point per cell is fastest (measured)
            g = int(np.clip(np.sqrt(xs.size), 16, self.ORDER_GRID_MAX))
            row = np.clip((ds * g).astype(np.int64), 0, g - 1)
            col = np.clip((xs * g).astype(np.int64), 0, g - 1)
            col = np.where(row & 1, g - 1 - col, col)
            # keys < 2**16: numpy sorts uint16 by radix sort, in linear time
            order = np.argsort((row * g + col).astype(np.uint16), kind="stable")
            values = np.empty(xs.size)
            values[order] = self._linear(xs[order], ds[order])
        else:
            values = self._linear(xs, ds)
        out[ok] = values
        return out

    def extrapolate(self, x_norm, deform_norm, deform_thresh_norm, emodulus_scale=1.0):
        """Smoothing-spline values fitted on the LUT part with D above a threshold.

        As in dclab's ``extrapolate_emodulus``, the spline is fitted on the table
        moduli times ``emodulus_scale`` (the smoothing is not scale-invariant);
        the returned values are divided by it again.
        """
        from scipy.interpolate import SmoothBivariateSpline

        key = (deform_thresh_norm, emodulus_scale)
        with self._lock:
            if self._spline is None or self._spline[0] != key:
                crop = self._points[:, 1] > deform_thresh_norm
                spline = SmoothBivariateSpline(x=self._points[crop, 0], y=self._points[crop, 1],
                                               z=self._emodulus_kpa[crop] * emodulus_scale)
                self._spline = (key, spline)
            spline = self._spline[1]
        return spline.ev(x_norm, deform_norm) / emodulus_scale


_CACHE: "collections.OrderedDict[str, _TableInterpolator]" = collections.OrderedDict()
_CACHE_SIZE = 8
_CACHE_LOCK = threading.Lock()


def _interpolator_for(lut: LookupTable) -> _TableInterpolator:
    key = lut.digest
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    interp = _TableInterpolator(lut)
    with _CACHE_LOCK:
        _CACHE[key] = interp
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return interp


def _medium_viscosity(lut: LookupTable, channel_width_um, flow_rate_ul_s, viscosity_mpa_s,
                      medium, temperature_c, viscosity_model, extrapolate_temperature=False):
    """Viscosity [mPa s] of the measurement, scalar or per event, or the table's own."""
    if viscosity_mpa_s is not None and medium is not None:
        raise InputError("give either viscosity_mpa_s or medium (with temperature_c), not both")
    if viscosity_mpa_s is not None:
        if temperature_c is not None:
            raise InputError("temperature_c is only used with a named medium; with "
                             "viscosity_mpa_s give the viscosity at the measurement temperature")
        eta = np.asarray(viscosity_mpa_s, dtype=float)
        if not np.all(eta > 0):
            raise InputError(f"viscosity_mpa_s must be positive, got {viscosity_mpa_s}")
        return float(eta) if eta.ndim == 0 else eta
    if medium is not None:
        return _medium.viscosity_mpa_s(medium, channel_width_um, flow_rate_ul_s,
                                       temperature_c=temperature_c, model=viscosity_model,
                                       extrapolate_temperature=extrapolate_temperature)
    if temperature_c is not None:
        raise InputError("temperature_c needs a medium name (e.g. medium='CellCarrier')")
    if (channel_width_um != lut.channel_width_um or flow_rate_ul_s != lut.flow_rate_ul_s):
        raise InputError(
            f"the LUT {lut.identifier!r} was computed for W = {lut.channel_width_um:g} µm, "
            f"Q = {lut.flow_rate_ul_s:g} µl/s; scaling it to W = {channel_width_um:g} µm, "
            f"Q = {flow_rate_ul_s:g} µl/s needs the medium viscosity: give medium= and "
            "temperature_c=, or viscosity_mpa_s=")
    return lut.fluid_viscosity_mpa_s


def _normalised_query(lut, interp, area_um, deform, channel_width_um, pixel_size_um):
    if lut.columns[:2] != ("area_um", "deform"):
        raise InputError(f"LUT {lut.identifier!r} has columns {lut.columns}; get_emodulus "
                         "needs an (area_um, deform, emodulus) table")
    area_um = np.asarray(area_um, dtype=float)
    deform = np.asarray(deform, dtype=float)
    if area_um.shape != deform.shape:
        raise InputError(f"area_um and deform must have the same shape, got {area_um.shape} "
                         f"and {deform.shape}")
    if pixel_size_um:
        deform = deform - pixelation_delta_deform(area_um, pixel_size_um)
    x = scale_area_um(area_um, channel_width_um, lut.channel_width_um) / interp.x_norm
    return x, deform / interp.deform_norm


def outside_lut(area_um, deform, lut="HE-2D-FEM-22", channel_width_um=20.0,
                pixel_size_um=None) -> np.ndarray:
    """Boolean mask of events (finite inputs) outside the table's convex hull."""
    lut = resolve_lut(lut)
    interp = _interpolator_for(lut)
    x, d = _normalised_query(lut, interp, area_um, deform, channel_width_um, pixel_size_um)
    finite = np.isfinite(x) & np.isfinite(d)
    simplex = np.full(x.shape, -1)
    if finite.any():
        simplex[finite] = interp.triangulation.find_simplex(np.column_stack([x[finite],
                                                                           d[finite]]))
    return finite & (simplex < 0)


def get_emodulus(area_um, deform, lut="HE-2D-FEM-22", channel_width_um=20.0,
                 flow_rate_ul_s=0.04, viscosity_mpa_s=None, medium=None, temperature_c=None,
                 pixel_size_um=None, *, viscosity_model="buyukurganci-2022",
                 extrapolate=False, extrapolate_temperature=False) -> np.ndarray:
    """Apparent Young's modulus [Pa] of each event from a look-up table (seed §3.4).

    Parameters
    ----------
    area_um, deform
        Convex area [µm²] and deformation (Eq. 3.18 on the convex hull, as stored
        in .rtdc files) of the events, equal shapes.
    lut
        A dclab identifier ("LE-2D-FEM-19", "HE-2D-FEM-22", "HE-3D-FEM-22"),
        the path of a ``lut_<ID>.txt`` file, a :class:`~rtdc_analysis.io.lut.LookupTable`
        or dclab's ``(array, meta)`` tuple.
    channel_width_um, flow_rate_ul_s
        Channel width [µm] and total flow rate [µl/s] of the measurement.
    viscosity_mpa_s
        Medium viscosity [mPa s], a scalar or one value per event; or give
    medium, temperature_c
        the medium name (as in the 'setup:medium' metadata, e.g. "CellCarrier")
        and its temperature [°C] (scalar or per event) to compute it with
        ``viscosity_model`` ("buyukurganci-2022", the default, or
        "herold-2017" to reproduce older files). With neither, the table's own
        medium is assumed, which is only allowed at the table's W and Q.
    pixel_size_um
        Camera pixel size [µm] for the pixelation correction of ``deform``;
        None or 0 disables it (simulated contours need none).
    extrapolate
        Fill points outside the table with a smoothing spline fitted on the
        part of the table with D > 0.05 (dclab's experimental extrapolation).
        Discouraged: such values are not backed by simulations.
    extrapolate_temperature
        Allow a temperature outside the viscosity model's range (warns);
        by default it is an error (see :mod:`rtdc_analysis.medium`).

    Returns
    -------
    numpy.ndarray of float, the shape of ``area_um``
        Young's modulus in Pa; NaN where an input is NaN or the point is
        outside the table (a :class:`LUTRangeWarning` gives the count).
    """
    lut = resolve_lut(lut)
    channel_width_um = float(channel_width_um)
    flow_rate_ul_s = float(flow_rate_ul_s)
    if not channel_width_um > 0 or not flow_rate_ul_s > 0:
        raise InputError(f"channel_width_um and flow_rate_ul_s must be positive, got "
                         f"{channel_width_um}, {flow_rate_ul_s}")
    visc = _medium_viscosity(lut, channel_width_um, flow_rate_ul_s, viscosity_mpa_s, medium,
                             temperature_c, viscosity_model, extrapolate_temperature)
    interp = _interpolator_for(lut)
    x, d = _normalised_query(lut, interp, area_um, deform, channel_width_um, pixel_size_um)
    if np.ndim(visc) and np.shape(visc) != x.shape:
        raise InputError(f"per-event viscosity or temperature has shape {np.shape(visc)}, "
                         f"but there are {x.shape} events")
    emod_kpa = interp(x.ravel(), d.ravel()).reshape(x.shape)

    finite_in = np.isfinite(x) & np.isfinite(d)
    outside = finite_in & np.isnan(emod_kpa)
    n_out = int(outside.sum())
    if n_out and extrapolate:
        thresh = 0.05 / interp.deform_norm
        fill = outside & (d > thresh)
        if fill.any():
            warnings.warn(f"extrapolating the Young's modulus of {int(fill.sum())} events "
                          f"beyond LUT {lut.identifier!r}: not backed by simulations",
                          ExtrapolationWarning, stacklevel=2)
            # dclab fits its spline on the rescaled table when η is one number
            e_scale = 1.0 if np.ndim(visc) else float(scale_emodulus(
                1.0, lut.channel_width_um, channel_width_um, lut.flow_rate_ul_s,
                flow_rate_ul_s, lut.fluid_viscosity_mpa_s, visc))
            emod_kpa[fill] = interp.extrapolate(x[fill], d[fill], thresh, e_scale)
        n_out = int((outside & ~fill).sum())
    if n_out:
        n = int(finite_in.sum())
        warnings.warn(f"{n_out} of {n} events ({100 * n_out / n:.1f} %) lie outside the "
                      f"look-up table {lut.identifier!r} (after pixelation correction and "
                      "scaling); their Young's modulus is NaN", LUTRangeWarning, stacklevel=2)

    emod_kpa = scale_emodulus(emod_kpa, lut.channel_width_um, channel_width_um,
                              lut.flow_rate_ul_s, flow_rate_ul_s, lut.fluid_viscosity_mpa_s, visc)
    return emod_kpa * 1e3


@dataclasses.dataclass(frozen=True)
class DeformationFloor:
    """The deformation a table assigns to an infinitely stiff cell.

    Attributes
    ----------
    floor : float
        Fitted constant c in D = a(A)/E² + b(A)/E³ + c (dimensionless).
    rms : float
        RMS residual of the fit (dimensionless D).
    n_points : int
        Table points in the fit window.
    """

    floor: float
    rms: float
    n_points: int


def deformation_floor(lut="HE-2D-FEM-22", min_emodulus_kpa: float = 3.0,
                      max_area_um: float = 120.0) -> DeformationFloor:
    """Fit the deformation of a table's stiff-cell limit (E → ∞).

    For small strains the cell's outline departs from a circle by a strain
    ε ∝ 1/E, and D = 1 − 2√(πA)/L (Eq. 3.18) is second order in that departure,
    so along a line of constant area D = a(A)/E² + b(A)/E³ + c, with a and b
    quadratic in A. A rigid sphere has D = 0, so the physical floor is c = 0;
    a nonzero c is an artefact of how the table's contours were measured
    (a polygon of N points on a circle has D ≈ 1.64/N²). The fit uses the
    table points with E ≥ ``min_emodulus_kpa`` [kPa] and ``area_um`` ≤
    ``max_area_um`` [µm²], where the small-strain form holds.

    Returns
    -------
    DeformationFloor
        The fitted c, the fit's RMS residual and the number of points used.
    """
    lut = resolve_lut(lut)
    area, deform, emod = lut.area_um, lut.deform, lut.emodulus_kpa
    sel = (emod >= min_emodulus_kpa) & (area <= max_area_um)
    if sel.sum() < 20:
        raise InputError(f"only {int(sel.sum())} points of {lut.identifier!r} have "
                         f"E >= {min_emodulus_kpa} kPa and area_um <= {max_area_um}; "
                         "widen the window")
    a = area[sel] / 100.0
    e = emod[sel]
    columns = [a ** k / e ** m for k in range(3) for m in (2, 3)]
    design = np.column_stack(columns + [np.ones_like(a)])
    coef, *_ = np.linalg.lstsq(design, deform[sel], rcond=None)
    residual = deform[sel] - design @ coef
    return DeformationFloor(floor=float(coef[-1]), rms=float(np.sqrt(np.mean(residual ** 2))),
                            n_points=int(sel.sum()))
