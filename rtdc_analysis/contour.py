"""Shape measures of closed cell contours (seed Appendix 3A, §3.4–3.6).

Two families of measures are computed for every contour:

* **Seed definitions on the polygon itself** (Appendix 3A): perimeter (3A.1),
  area (3A.2), barycentre (3A.3–3A.4), inertia ratio I = √(I_yy/I_xx)
  (3A.5–3A.6, 3.19), deformation D = 1 − 2√(πA)/L (3.18), the Fourier even/odd
  deformations D_even, D_odd (3A.7–3A.10) and the rotational volume of §3.6.
  Column names end in ``_raw`` where Shape-In/dcnum use the same name for the
  hull-based variant.
* **Shape-In / dcnum / dclab definitions** (what real ``.rtdc`` files store),
  so results drop into dclab/Shape-Out workflows: ``area_um`` and ``deform`` on
  the convex hull, ``pos_x``/``pos_y`` at the hull centroid, ``area_msd``,
  ``inert_ratio_cvx``, ``inert_ratio_prnc``, ``tilt``, ``size_x``/``size_y``
  and dclab's frustum ``volume``.

All computations run on *packed* contours — one (M, 2) float64 array of all
points plus an (n + 1,) offset array — with segment sums by ``np.add.reduceat``,
so there is no per-contour Python loop except one thin loop over
``cv2.convexHull`` (a C call per contour).

Units: input coordinates are pixels multiplied by ``pixel_size_um``; simulated
contours given in µm use ``pixel_size_um=1``. Output columns carry their unit
in the name (``_um`` = µm, µm², µm³ by dimension) or are dimensionless; the two
dcnum columns ``area_msd`` and ``area_cvx`` are in px² as in dcnum.

Input rules: either orientation; closed (first point repeated) or not;
consecutive duplicate points are dropped. A contour that cannot be measured
gets NaN in every numeric column and the reason in the ``error`` column
(fewer than three distinct points, non-finite coordinates, zero area,
self-intersection). Integer inputs are converted to float64 before any
product, so wide ROIs cannot overflow (dclab issues #212, #224).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

__all__ = [
    "PackedContours",
    "pack",
    "measure",
    "measure_masks",
    "contours_from_masks",
    "fourier",
    "FourierShape",
    "SEED_COLUMNS",
    "DCLAB_COLUMNS",
]

#: columns computed with the seed's definitions on the polygon itself
SEED_COLUMNS = (
    "area_um_raw", "perimeter_um_raw", "per_um_raw", "deform_raw",
    "pos_x_raw", "pos_y_raw", "inert_ratio_raw", "deform_even", "deform_odd",
    "volume_rot",
)
#: columns with the Shape-In / dcnum / dclab definitions
DCLAB_COLUMNS = (
    "area_um", "deform", "pos_x", "pos_y", "area_msd", "area_cvx", "area_ratio",
    "inert_ratio_cvx", "inert_ratio_prnc", "tilt", "size_x", "size_y", "volume",
    "per_ratio", "eccentr_prnc",
)


# --------------------------------------------------------------------------
# packing and validation
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class PackedContours:
    """Many closed polygons in one array.

    ``points[offsets[i]:offsets[i+1]]`` is contour i, without a repeated
    closing point and without consecutive duplicates. ``error[i]`` is ``""``
    for a measurable contour, else the reason it is not; an invalid contour
    keeps at least its valid points, but is never measured.
    """

    points: np.ndarray  # (M, 2) float64
    offsets: np.ndarray  # (n + 1,) int64
    error: np.ndarray  # (n,) object (str)
    integer_valued: np.ndarray  # (n,) bool: pixel-centre contour from an image

    @property
    def n(self) -> int:
        return len(self.offsets) - 1

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def contour(self, i: int) -> np.ndarray:
        return self.points[self.offsets[i]:self.offsets[i + 1]]

    def ids(self) -> np.ndarray:
        """Contour index of every point."""
        return np.repeat(np.arange(self.n), self.lengths)


def _as_point_array(c, index: int) -> np.ndarray:
    arr = np.asarray(c)
    if arr.ndim == 3 and arr.shape[1] == 1 and arr.shape[2] == 2:
        arr = arr[:, 0, :]  # OpenCV's (N, 1, 2) layout
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(
            f"contour {index}: expected an (N, 2) array of (x, y) points, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"contour {index}: coordinates must be numeric, got dtype {arr.dtype}")
    return arr


def pack(contours, offsets: np.ndarray | None = None) -> PackedContours:
    """Pack contours into a :class:`PackedContours` and validate them.

    ``contours`` is one (N, 2) array, a sequence of them, a packed tuple
    ``(points, offsets)``, or an existing :class:`PackedContours`; with
    ``offsets`` given, ``contours`` is the (M, 2) points array.
    """
    if isinstance(contours, PackedContours):
        return contours
    if offsets is None and isinstance(contours, tuple) and len(contours) == 2:
        pts, offs = contours
        if np.ndim(offs) == 1 and np.ndim(pts) == 2:
            contours, offsets = pts, offs
    if offsets is not None:
        points = _as_point_array(contours, 0)
        offsets = np.asarray(offsets, dtype=np.int64)
        if offsets.ndim != 1 or offsets.size < 1 or offsets[0] != 0 \
                or offsets[-1] != len(points) or np.any(np.diff(offsets) < 0):
            raise ValueError(
                "offsets must be a non-decreasing 1-D array starting at 0 and ending at "
                f"len(points)={len(points)}")
    else:
        if isinstance(contours, np.ndarray) and contours.ndim == 2:
            contours = [contours]
        arrays = [_as_point_array(c, i) for i, c in enumerate(contours)]
        lengths = np.array([len(a) for a in arrays], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        points = (np.concatenate(arrays, axis=0) if arrays else np.zeros((0, 2)))
    integer_input = np.issubdtype(points.dtype, np.integer) or points.dtype == bool
    points = np.asarray(points, dtype=np.float64)
    return _clean(points, offsets, integer_input)


def _clean(points: np.ndarray, offsets: np.ndarray, integer_input: bool) -> PackedContours:
    n = len(offsets) - 1
    lengths = np.diff(offsets)
    ids = np.repeat(np.arange(n), lengths)
    error = np.full(n, "", dtype=object)

    finite = np.isfinite(points).all(axis=1)
    bad = np.zeros(n, dtype=bool)
    np.logical_or.at(bad, ids[~finite], True)
    error[bad] = "non-finite coordinates (NaN or inf)"

    # drop points equal to their predecessor (cyclically: this also drops a
    # repeated closing point)
    prev = np.arange(len(points)) - 1
    if n:
        starts = offsets[:-1][lengths > 0]
        ends = offsets[1:][lengths > 0] - 1
        prev[starts] = ends
    same_as_prev = np.zeros(len(points), dtype=bool)
    if len(points):
        # a contour of one repeated point loses all of them: "fewer than 3"
        same_as_prev = np.all(points == points[prev], axis=1)
    keep = ~same_as_prev
    points = points[keep]
    new_lengths = np.bincount(ids[keep], minlength=n).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(new_lengths)]).astype(np.int64)

    few = (new_lengths < 3) & (error == "")
    error[few] = "fewer than 3 distinct points"

    if len(points):
        ids_new = np.repeat(np.arange(n), new_lengths)
        frac = np.any(points != np.round(points), axis=1) | ~np.isfinite(points).all(axis=1)
        nonint = np.zeros(n, dtype=bool)
        np.logical_or.at(nonint, ids_new[frac], True)
        integer_valued = ~nonint
    else:
        integer_valued = np.full(n, bool(integer_input))
    return PackedContours(points, offsets, error, integer_valued)


# --------------------------------------------------------------------------
# segment-sum helpers
# --------------------------------------------------------------------------
def _segsum(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Sum of ``values`` per contour (empty contours give 0)."""
    n = len(offsets) - 1
    out = np.zeros((n,) + values.shape[1:], dtype=np.float64)
    lengths = np.diff(offsets)
    nonempty = lengths > 0
    if values.shape[0] and nonempty.any():
        out[nonempty] = np.add.reduceat(values, offsets[:-1][nonempty], axis=0)
    return out


def _next_index(offsets: np.ndarray, total: int) -> np.ndarray:
    """Index of the following point, wrapping around within each contour."""
    nxt = np.arange(1, total + 1)
    lengths = np.diff(offsets)
    nonempty = lengths > 0
    nxt[offsets[1:][nonempty] - 1] = offsets[:-1][nonempty]
    return nxt


@dataclass
class _Moments:
    """Polygon area moments of many contours (Green's theorem, 3A.2–3A.6)."""

    m00: np.ndarray  # signed area
    cx: np.ndarray  # barycentre x
    cy: np.ndarray
    mu20: np.ndarray  # ∫ (x - cx)² dA  (= I_yy of the seed)
    mu02: np.ndarray  # ∫ (y - cy)² dA  (= I_xx of the seed)
    mu11: np.ndarray  # ∫ (x - cx)(y - cy) dA
    perimeter: np.ndarray


def _moments(points: np.ndarray, offsets: np.ndarray) -> _Moments:
    """Moments of closed polygons, in the polygon's own units.

    Coordinates are shifted per contour to its first point before any product:
    exact for integer contours, and well conditioned for float ones far from
    the origin. The central moments are computed about the barycentre in a
    second pass (3A.5–3A.6), not from raw moments, which would cancel badly.
    """
    n = len(offsets) - 1
    lengths = np.diff(offsets)
    ids = np.repeat(np.arange(n), lengths)
    if len(points) == 0:
        z = np.zeros(n)
        return _Moments(z, z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy())
    ref = np.zeros((n, 2))
    nonempty = lengths > 0
    ref[nonempty] = points[offsets[:-1][nonempty]]
    p = points - ref[ids]
    nxt = _next_index(offsets, len(points))
    x0, y0 = p[:, 0], p[:, 1]
    x1, y1 = x0[nxt], y0[nxt]
    cross = x0 * y1 - x1 * y0
    a = _segsum(cross, offsets) / 2.0  # (3A.2)
    ix = _segsum(cross * (x0 + x1), offsets) / 6.0  # (3A.3)
    iy = _segsum(cross * (y0 + y1), offsets) / 6.0  # (3A.4)
    with np.errstate(invalid="ignore", divide="ignore"):
        bx = ix / a
        by = iy / a
    # centred coordinates (x̄, ȳ) for the second moments (3A.5–3A.6)
    xb = x0 - bx[ids]
    yb = y0 - by[ids]
    xb1, yb1 = xb[nxt], yb[nxt]
    cb = xb * yb1 - xb1 * yb
    ixx = _segsum(cb * (yb * yb + yb * yb1 + yb1 * yb1), offsets) / 12.0
    iyy = _segsum(cb * (xb * xb + xb * xb1 + xb1 * xb1), offsets) / 12.0
    ixy = _segsum(cb * (xb * yb1 + 2 * xb * yb + 2 * xb1 * yb1 + xb1 * yb), offsets) / 24.0
    seg = np.hypot(x1 - x0, y1 - y0)
    perim = _segsum(seg, offsets)  # (3A.1)
    # orientation-free: moments of a clockwise polygon flip sign with the area
    sign = np.sign(a)
    return _Moments(
        m00=a,
        cx=bx + ref[:, 0],
        cy=by + ref[:, 1],
        mu20=iyy * sign,
        mu02=ixx * sign,
        mu11=ixy * sign,
        perimeter=perim,
    )


def _arc_length_opencv(points: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Perimeter as OpenCV's ``arcLength`` computes it (what dcnum stores).

    OpenCV takes every edge length as a single-precision square root and sums
    them in double precision; on integer pixel contours this reproduces its
    result to the last bit, where the exact length differs by ~1e-8.
    """
    nxt = _next_index(offsets, len(points))
    d = (points[nxt] - points).astype(np.float32)
    seg = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).astype(np.float64)
    return _segsum(seg, offsets)


def _turning_number(points: np.ndarray, offsets: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """Total turning of the edge direction divided by 2π, per contour.

    A simple polygon turns exactly once (±1). An exact reversal of direction
    (a one-pixel spur of a mask contour) is counted as a turn of π in the
    polygon's own orientation, so pixel contours that touch themselves pass.
    """
    n = len(offsets) - 1
    if len(points) == 0:
        return np.zeros(n)
    nxt = _next_index(offsets, len(points))
    e = points[nxt] - points  # edge i: point i -> i+1
    e_next = e[nxt]
    cross = e[:, 0] * e_next[:, 1] - e[:, 1] * e_next[:, 0]
    dot = np.einsum("ij,ij->i", e, e_next)
    ang = np.arctan2(cross, dot)
    ids = np.repeat(np.arange(n), np.diff(offsets))
    reversal = (cross == 0) & (dot < 0)
    ang[reversal] = np.pi * orientation[ids[reversal]]
    return _segsum(ang, offsets) / (2 * np.pi)


# --------------------------------------------------------------------------
# convex hull
# --------------------------------------------------------------------------
def _convex_hulls(points: np.ndarray, offsets: np.ndarray, valid: np.ndarray):
    """Convex hull vertices of each valid contour, packed, counter-clockwise.

    OpenCV's convexHull is called once per contour on coordinates shifted to
    the contour's first point (float32 is exact for pixel contours; for smooth
    float contours only which near-collinear points count as vertices can
    change, which moves area and perimeter by far less than 1e-6). The returned
    vertices are the original float64 points.
    """
    import cv2

    n = len(offsets) - 1
    hulls = []
    lengths = np.zeros(n, dtype=np.int64)
    for i in np.flatnonzero(valid):
        c = points[offsets[i]:offsets[i + 1]]
        rel = (c - c[0]).astype(np.float32)
        idx = cv2.convexHull(rel, clockwise=False, returnPoints=False)
        h = c[idx.ravel()]
        hulls.append(h)
        lengths[i] = len(h)
    hull_points = np.concatenate(hulls) if hulls else np.zeros((0, 2))
    hull_offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return hull_points, hull_offsets


# --------------------------------------------------------------------------
# orientation
# --------------------------------------------------------------------------
def _reverse_where(points: np.ndarray, offsets: np.ndarray, flip: np.ndarray) -> np.ndarray:
    """Reverse the point order of the contours where ``flip`` is set."""
    if not flip.any():
        return points
    ids = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    order = np.arange(len(points))
    rev = offsets[:-1][ids] + offsets[1:][ids] - 1 - order
    return points[np.where(flip[ids], rev, order)]


# --------------------------------------------------------------------------
# volumes (contours counter-clockwise in (x, y))
# --------------------------------------------------------------------------
def _volume_rotation_upper(points, offsets, cx, cy):
    """V_rot = π ∫ ȳ² dx̄ over the part of the contour with ȳ > 0 (§3.6).

    The contour is centred on its barycentre; edges crossing the symmetry axis
    are cut at the crossing, so the trapezoid rule of §3.6 is applied exactly
    to the upper half of a piecewise-linear contour, whatever its start point.
    """
    n = len(offsets) - 1
    ids = np.repeat(np.arange(n), np.diff(offsets))
    nxt = _next_index(offsets, len(points))
    x0 = points[:, 0] - cx[ids]
    y0 = points[:, 1] - cy[ids]
    x1, y1 = x0[nxt], y0[nxt]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(y0 != y1, y0 / (y0 - y1), 0.0)
    xc = x0 + t * (x1 - x0)
    up0, up1 = y0 > 0, y1 > 0
    # both up: full trapezoid; one up: the piece up to the axis crossing
    contrib = np.where(
        up0 & up1, 0.5 * (y0**2 + y1**2) * (x1 - x0),
        np.where(up0 & ~up1, 0.5 * y0**2 * (xc - x0),
                 np.where(~up0 & up1, 0.5 * y1**2 * (x1 - xc), 0.0)))
    # the upper half of a counter-clockwise contour runs towards −x
    return -np.pi * _segsum(contrib, offsets)


def _volume_dclab(points, offsets, cx, cy):
    """dclab/dcnum ``volume``: upper and lower halves revolved about the x axis.

    Each edge of the contour centred on (cx, cy) is a truncated cone,
    V = π/3·dz·|3r² + 3r·dr + dr²| (dclab ``vol_revolve``), with r the signed
    distance from the axis clipped to one side; the result is the mean of both
    halves. dclab expects the orientation of OpenCV's pixel contours
    (clockwise in (x, y) = (column, row)); reversing the traversal of a closed
    polygon negates every cone, so the counter-clockwise input here simply
    flips the signs. Contours with fewer than 4 points get NaN, as in dclab.
    """
    n = len(offsets) - 1
    lengths = np.diff(offsets)
    ids = np.repeat(np.arange(n), lengths)
    z = points[:, 0] - cx[ids]
    r = points[:, 1] - cy[ids]
    nxt = _next_index(offsets, len(points))
    dz = z[nxt] - z

    def cones(rr):
        dr = rr[nxt] - rr
        return _segsum(np.pi / 3 * dz * np.abs(3 * rr**2 + 3 * rr * dr + dr**2), offsets)

    v_right = -cones(np.maximum(r, 0.0))
    v_left = cones(np.maximum(-r, 0.0))
    v = (v_right + v_left) / 2
    v[lengths < 4] = np.nan
    return v


# --------------------------------------------------------------------------
# Fourier shape descriptors (3A.7–3A.10)
# --------------------------------------------------------------------------
@dataclass
class FourierShape:
    """Fourier descriptors of one contour and its even/odd reconstructions.

    ``a[k]``, ``b[k]`` for k = 0 … n_modes − 1 (3A.7–3A.8; b[0] = 0).
    ``angles`` are the N̄ resampling angles φ̄ [rad], ``r`` the resampled
    radius r̄(φ̄); ``even`` and ``odd`` are the reconstructed contours
    (3A.9–3A.10, sine terms on b_k) on those angles, as (N̄, 2) arrays in the
    input's coordinates (centred back on ``centre``, the barycentre).
    """

    a: np.ndarray
    b: np.ndarray
    centre: np.ndarray
    angles: np.ndarray
    r: np.ndarray
    even: np.ndarray
    odd: np.ndarray
    deform_even: float
    deform_odd: float


def _resample_radius(points, offsets, cx, cy, ok, n_resample):
    """r̄(φ̄) on the periodic grid φ̄_j = −π + 2πj/N̄ for every ``ok`` contour.

    Contours must be counter-clockwise. r(φ) is linear between contour points
    in the ordinary polar angle φ = atan2(ȳ, x̄) about the barycentre (3A.7).
    For a star-shaped contour φ increases along the contour, so the angles are
    unwrapped by a cumulative sum and no sort is needed; contours that are not
    star-shaped about their barycentre (r(φ) multi-valued) are sorted by φ.
    Returns (grid, rbar (n_ok, N̄)).
    """
    n = len(offsets) - 1
    lengths = np.diff(offsets)
    ids = np.repeat(np.arange(n), lengths)
    xb = points[:, 0] - cx[ids]
    yb = points[:, 1] - cy[ids]
    r = np.hypot(xb, yb)
    phi = np.arctan2(yb, xb)
    nxt = _next_index(offsets, len(points))
    dphi = np.mod(phi[nxt] - phi + np.pi, 2 * np.pi) - np.pi
    backwards = np.zeros(n, dtype=bool)
    np.logical_or.at(backwards, ids[dphi < -1e-12], True)
    sort_these = ok & backwards
    if sort_these.any():
        # φ-sorted order inside the non-star-shaped contours only
        pos = np.arange(len(points))
        sel = sort_these[ids]
        sub = pos[sel]
        sub_sorted = sub[np.lexsort((phi[sel], ids[sel]))]
        pos[sel] = sub_sorted
        phi, r = phi[pos], r[pos]
        dphi = np.mod(phi[nxt] - phi + np.pi, 2 * np.pi) - np.pi
        dphi[sort_these[ids]] = np.maximum(dphi[sort_these[ids]], 0.0)
    ok_ids = np.flatnonzero(ok)
    sel = ok[ids]
    # unwrapped, increasing angle per contour, starting at its first point
    cum = np.cumsum(dphi)
    start_cum = np.zeros(n)
    nonempty = lengths > 0
    start_cum[nonempty] = cum[offsets[:-1][nonempty]] - dphi[offsets[:-1][nonempty]]
    theta0 = np.zeros(n)
    theta0[nonempty] = phi[offsets[:-1][nonempty]]
    theta = theta0[ids] + cum - dphi - start_cum[ids]
    # close every contour: its first point again one turn later
    first = offsets[:-1][ok_ids]
    spacing = 8 * np.pi  # keys of neighbouring contours never overlap
    key = np.concatenate([(ids * spacing + theta)[sel], ok_ids * spacing + theta0[ok_ids] + 2 * np.pi])
    val = np.concatenate([r[sel], r[first]])
    order = np.argsort(key, kind="stable")
    key, val = key[order], val[order]
    grid = -np.pi + 2 * np.pi * np.arange(n_resample) / n_resample
    t0 = theta0[ok_ids][:, None]
    q = ok_ids[:, None] * spacing + t0 + np.mod(grid[None, :] - t0, 2 * np.pi)
    rbar = np.interp(q.ravel(), key, val).reshape(len(ok_ids), n_resample)
    return grid, rbar


def _fourier_coefficients(rbar, grid, n_modes):
    """a_k, b_k (3A.7–3A.8) as discrete Fourier sums on the periodic grid."""
    k = np.arange(n_modes)
    dphi = 2 * np.pi / rbar.shape[1]
    a = dphi / np.pi * rbar @ np.cos(np.outer(grid, k))
    b = dphi / np.pi * rbar @ np.sin(np.outer(grid, k))
    return a, b


def _mode_sets(n_modes):
    k = np.arange(n_modes)
    return (k % 2 == 0) & (k > 0), k % 2 == 1


def _reconstruct(a, b, modes, angles):
    """r̃(φ) and dr̃/dφ of (3A.9)/(3A.10) for the modes in ``modes``."""
    k = np.arange(a.shape[1])[modes]
    kphi = np.outer(k, angles)
    c, s = np.cos(kphi), np.sin(kphi)
    am, bm = a[:, modes], b[:, modes]
    rr = a[:, :1] / 2 + am @ c + bm @ s
    drr = (bm * k) @ c - (am * k) @ s
    return rr, drr


def _deform_of_reconstruction(a, b, modes, n_quad):
    """D (3.18) of the smooth curve r̃(φ) of (3A.9)/(3A.10).

    The area follows exactly from Parseval, A = π[(a₀/2)² + ½Σ(a_k² + b_k²)];
    the perimeter L = ∫√(r̃² + r̃'²) dφ by the periodic trapezoid rule, which
    converges exponentially for this band-limited curve. (The seed evaluates
    the reconstruction at the contour's own angles and measures that
    polygon; this is the limit of dense angles, free of polygon bias.)
    """
    grid = 2 * np.pi * np.arange(n_quad) / n_quad
    rr, drr = _reconstruct(a, b, modes, grid)
    length = np.sqrt(rr**2 + drr**2).mean(axis=1) * 2 * np.pi
    area = np.pi * ((a[:, 0] / 2) ** 2 + 0.5 * (a[:, modes] ** 2 + b[:, modes] ** 2).sum(axis=1))
    return 1 - 2 * np.sqrt(np.pi * area) / length


def _fourier_deform(points, offsets, cx, cy, ok, n_modes, n_resample):
    n = len(offsets) - 1
    d_even = np.full(n, np.nan)
    d_odd = np.full(n, np.nan)
    if not ok.any():
        return d_even, d_odd
    grid, rbar = _resample_radius(points, offsets, cx, cy, ok, n_resample)
    a, b = _fourier_coefficients(rbar, grid, n_modes)
    even, odd = _mode_sets(n_modes)
    n_quad = max(64, 4 * n_modes)
    d_even[ok] = _deform_of_reconstruction(a, b, even, n_quad)
    d_odd[ok] = _deform_of_reconstruction(a, b, odd, n_quad)
    return d_even, d_odd


def fourier(contour, n_modes: int = 10, n_resample: int = 128) -> FourierShape:
    """Fourier descriptors a_k, b_k (3A.7–3A.8) and even/odd contours (3A.9–3A.10).

    ``contour``: one (N, 2) polygon of (x, y), any units. The angle is the
    ordinary polar angle of the barycentre-centred points, so a contour
    symmetric about the x axis has all b_k = 0. ``n_modes`` descriptors
    k = 0 … n_modes − 1 are used (the seed's "first ten"); ``n_resample`` is
    the number N̄ of equidistant angles.
    """
    _check_modes(n_modes, n_resample)
    pc = pack([contour])
    pts = pc.points
    err = pc.error[0]
    m = _moments(pts, pc.offsets)
    if not err and m.m00[0] == 0:
        err = "zero area"
    if err:
        raise ValueError(f"cannot compute Fourier descriptors: {err}")
    pts = _reverse_where(pts, pc.offsets, m.m00 < 0)
    ok = np.array([True])
    grid, rbar = _resample_radius(pts, pc.offsets, m.cx, m.cy, ok, n_resample)
    a, b = _fourier_coefficients(rbar, grid, n_modes)
    even, odd = _mode_sets(n_modes)
    centre = np.array([m.cx[0], m.cy[0]])
    shapes = []
    for modes in (even, odd):
        rr, _ = _reconstruct(a, b, modes, grid)
        shapes.append(np.column_stack([rr[0] * np.cos(grid), rr[0] * np.sin(grid)]) + centre)
    n_quad = max(64, 4 * n_modes)
    return FourierShape(
        a=a[0], b=b[0], centre=centre, angles=grid, r=rbar[0], even=shapes[0], odd=shapes[1],
        deform_even=float(_deform_of_reconstruction(a, b, even, n_quad)[0]),
        deform_odd=float(_deform_of_reconstruction(a, b, odd, n_quad)[0]),
    )


def _check_modes(n_modes, n_resample):
    if int(n_modes) != n_modes or n_modes < 2:
        raise ValueError(f"n_modes must be an integer >= 2 (a_0 and one shape mode), got {n_modes!r}")
    if int(n_resample) != n_resample or n_resample < 2 * n_modes:
        raise ValueError(f"n_resample={n_resample!r} is too small for n_modes={n_modes} "
                         "(need an integer >= 2*n_modes)")


# --------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------
#: points per chunk in :func:`measure`; bounds the temporary memory
_CHUNK_POINTS = 2_000_000


def measure(
    contours,
    pixel_size_um: float = 1.0,
    *,
    n_modes: int = 10,
    n_resample: int = 128,
    offsets: np.ndarray | None = None,
    columns: str = "all",
) -> pd.DataFrame:
    """Shape measures of closed contours, one row per contour.

    Parameters
    ----------
    contours
        One (N, 2) array of (x, y), a list of them, a packed tuple
        ``(points, offsets)`` or a :class:`PackedContours`. Pixel coordinates
        (image column, image row) for image contours — times
        ``pixel_size_um`` — or µm for simulated contours with
        ``pixel_size_um=1``.
    pixel_size_um
        Pixel size [µm/px].
    n_modes, n_resample
        Fourier descriptors used for D_even/D_odd (k < n_modes; the seed uses
        the first ten) and the number N̄ of equidistant resampling angles
        (3A.7–3A.10).
    columns
        ``"all"``; ``"seed"`` for the seed's polygon measures only (no convex
        hull, the fastest); ``"dclab"`` for the Shape-In/dcnum set without the
        Fourier deformations.

    Returns
    -------
    pandas.DataFrame with the columns of :data:`SEED_COLUMNS` and/or
    :data:`DCLAB_COLUMNS`, plus ``n_points`` and ``error``:

    ``area_um_raw`` [µm²] (3A.2), ``perimeter_um_raw`` and its dclab name
    ``per_um_raw`` [µm] (3A.1), ``deform_raw`` (3.18 on the polygon),
    ``pos_x_raw``, ``pos_y_raw`` [µm] barycentre (3A.3–3A.4),
    ``inert_ratio_raw`` = √(I_yy/I_xx) (3A.5–3A.6, 3.19), ``deform_even``,
    ``deform_odd`` (3A.7–3A.10), ``volume_rot`` [µm³] (§3.6, upper half
    ȳ > 0 about the barycentre, trapezoid rule);
    ``area_um`` [µm²] and ``deform`` on the convex hull, ``pos_x``, ``pos_y``
    [µm] hull centroid, ``area_msd`` and ``area_cvx`` [px²], ``area_ratio`` =
    area_cvx/area_msd, ``per_ratio`` = raw/hull perimeter, ``inert_ratio_cvx``,
    ``inert_ratio_prnc`` (principal axes), ``eccentr_prnc``, ``tilt`` [rad, in
    [0, π/2]], ``size_x``, ``size_y`` [µm] bounding box (pixel-centre
    contours, i.e. integer-valued ones, span one pixel more than their
    vertices, as OpenCV's boundingRect counts them), ``volume`` [µm³] (dclab's
    frustum revolution about the hull centroid, mean of both halves).
    A contour that cannot be measured has NaN and its reason in ``error``.
    """
    if not np.isfinite(pixel_size_um) or pixel_size_um <= 0:
        raise ValueError(f"pixel_size_um must be a positive number, got {pixel_size_um!r}")
    if columns not in ("all", "seed", "dclab"):
        raise ValueError(f"columns must be 'all', 'seed' or 'dclab', got {columns!r}")
    _check_modes(n_modes, n_resample)
    pc = pack(contours, offsets)
    if len(pc.points) <= _CHUNK_POINTS:
        return _measure_packed(pc, float(pixel_size_um), n_modes, n_resample, columns)
    parts = []
    bounds = np.searchsorted(pc.offsets, np.arange(0, len(pc.points), _CHUNK_POINTS), "right") - 1
    bounds = np.unique(np.concatenate([bounds, [pc.n]]))
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        o = pc.offsets[lo:hi + 1]
        sub = PackedContours(pc.points[o[0]:o[-1]], o - o[0], pc.error[lo:hi],
                             pc.integer_valued[lo:hi])
        parts.append(_measure_packed(sub, float(pixel_size_um), n_modes, n_resample, columns))
    return pd.concat(parts, ignore_index=True)


def _measure_packed(pc: PackedContours, px: float, n_modes: int, n_resample: int,
                    columns: str) -> pd.DataFrame:
    n = pc.n
    offsets = pc.offsets
    error = pc.error.copy()
    m = _moments(pc.points, offsets)
    zero = (m.m00 == 0) & (error == "")
    error[zero] = "zero area (degenerate polygon)"
    ok = error == ""
    if ok.any():
        tn = _turning_number(pc.points, offsets, np.sign(m.m00))
        crossed = ok & (np.abs(np.round(tn)) != 1)
        for i in np.flatnonzero(crossed):
            error[i] = f"self-intersecting polygon (turning number {tn[i]:.0f})"
        ok = error == ""
    # every later step may assume counter-clockwise contours
    points = _reverse_where(pc.points, offsets, m.m00 < 0)
    area = np.abs(m.m00)
    lengths = np.diff(offsets)
    # dclab-named perimeters follow OpenCV on pixel contours (bit-identical to
    # dcnum); the seed's perimeter (3A.1) and float contours use exact lengths
    arc = m.perimeter.copy()
    pixel = pc.integer_valued & ok
    if pixel.any():
        arc[pixel] = _arc_length_opencv(points, offsets)[pixel]
    data = {}
    with np.errstate(invalid="ignore", divide="ignore"):
        if columns in ("all", "seed"):
            d_even, d_odd = _fourier_deform(points, offsets, m.cx, m.cy, ok, n_modes, n_resample)
            data.update({
                "area_um_raw": area * px**2,
                "perimeter_um_raw": m.perimeter * px,
                "per_um_raw": arc * px,
                "deform_raw": 1 - 2 * np.sqrt(np.pi * area) / arc,
                "pos_x_raw": m.cx * px,
                "pos_y_raw": m.cy * px,
                "inert_ratio_raw": np.sqrt(m.mu20 / m.mu02),
                "deform_even": d_even,
                "deform_odd": d_odd,
                "volume_rot": _volume_rotation_upper(points, offsets, m.cx, m.cy) * px**3,
            })
        if columns in ("all", "dclab"):
            hp, ho = _convex_hulls(points, offsets, ok)
            mh = _moments(hp, ho)
            area_cvx = np.abs(mh.m00)
            arc_cvx = mh.perimeter.copy()
            if pixel.any():
                arc_cvx[pixel] = _arc_length_opencv(hp, ho)[pixel]
            ixx, iyy, ixy = m.mu02, m.mu20, m.mu11
            root = np.sqrt((ixx - iyy) ** 2 + 4 * ixy**2)
            i1 = 0.5 * (ixx + iyy + root)
            i2 = 0.5 * (ixx + iyy - root)
            xmin = np.full(n, np.nan)
            xmax, ymin, ymax = xmin.copy(), xmin.copy(), xmin.copy()
            nonempty = lengths > 0
            if nonempty.any():
                starts = offsets[:-1][nonempty]
                xmin[nonempty] = np.minimum.reduceat(points[:, 0], starts)
                xmax[nonempty] = np.maximum.reduceat(points[:, 0], starts)
                ymin[nonempty] = np.minimum.reduceat(points[:, 1], starts)
                ymax[nonempty] = np.maximum.reduceat(points[:, 1], starts)
            pad = pc.integer_valued.astype(float)
            if columns == "dclab":
                data.update({
                    "area_um_raw": area * px**2,
                    "per_um_raw": arc * px,
                    "deform_raw": 1 - 2 * np.sqrt(np.pi * area) / arc,
                    "inert_ratio_raw": np.sqrt(m.mu20 / m.mu02),
                })
            data.update({
                "area_um": area_cvx * px**2,
                "deform": 1 - 2 * np.sqrt(np.pi * area_cvx) / arc_cvx,
                "pos_x": mh.cx * px,
                "pos_y": mh.cy * px,
                "area_msd": area,
                "area_cvx": area_cvx,
                "area_ratio": area_cvx / area,
                "per_ratio": arc / arc_cvx,
                "inert_ratio_cvx": np.sqrt(mh.mu20 / mh.mu02),
                "inert_ratio_prnc": np.sqrt(i1 / i2),
                "eccentr_prnc": np.sqrt((i1 - i2) / i1),
                "tilt": np.abs(0.5 * np.arctan2(-2 * ixy, iyy - ixx)),
                "size_x": (xmax - xmin + pad) * px,
                "size_y": (ymax - ymin + pad) * px,
                "volume": _volume_dclab(points, offsets, mh.cx, mh.cy) * px**3,
            })
    df = pd.DataFrame(data)
    if (~ok).any():
        df.loc[~ok, list(data)] = np.nan
    df["n_points"] = lengths
    df["error"] = pd.Series(error, dtype=object).astype(str)
    return df


# --------------------------------------------------------------------------
# masks
# --------------------------------------------------------------------------
def contours_from_masks(masks, return_counts: bool = False):
    """Pixel-centre contours of a stack of binary masks, packed.

    The contour of each mask's largest object (by polygon area) is the one
    that dclab and dcnum store: OpenCV's ``findContours`` with
    ``RETR_EXTERNAL`` and ``CHAIN_APPROX_NONE``, (x, y) = (column, row). All
    masks are traced in **one** OpenCV call on a tall image in which the masks
    are stacked with a blank row between them (tracing is local, so each trace
    is the same as on its own image, shifted).

    Returns ``(points, offsets)`` (int64 points; an empty mask gives an empty
    contour) and, with ``return_counts``, the number of objects per mask.
    """
    import cv2

    masks = np.asarray(masks)
    if masks.ndim == 2:
        masks = masks[None]
    if masks.ndim != 3:
        raise ValueError(f"masks must be (n, H, W) or (H, W), got shape {masks.shape}")
    n, h, w = masks.shape
    if n == 0:
        out = (np.zeros((0, 2), dtype=np.int64), np.zeros(1, dtype=np.int64))
        return (*out, np.zeros(0, dtype=np.int64)) if return_counts else out
    stride = h + 1
    tall = np.zeros((n, stride, w), dtype=np.uint8)
    tall[:, :h, :] = masks != 0
    tall = tall.reshape(n * stride, w)
    conts, _ = cv2.findContours(tall, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if len(conts) == 0:
        out = (np.zeros((0, 2), dtype=np.int64), np.zeros(n + 1, dtype=np.int64))
        return (*out, np.zeros(n, dtype=np.int64)) if return_counts else out
    lens = np.fromiter((len(c) for c in conts), dtype=np.int64, count=len(conts))
    allpts = np.concatenate(conts).reshape(-1, 2).astype(np.int64)
    c_off = np.concatenate([[0], np.cumsum(lens)])
    owner = allpts[c_off[:-1], 1] // stride  # every object lies within one mask
    area = np.abs(_moments(allpts.astype(np.float64), c_off).m00)
    # single-pixel objects have zero polygon area; rank by area, then length
    rank = np.lexsort((-lens, -area, owner))
    first_of_owner = np.ones(len(rank), dtype=bool)
    first_of_owner[1:] = owner[rank][1:] != owner[rank][:-1]
    chosen = rank[first_of_owner]
    counts = np.bincount(owner, minlength=n)
    sel_len = np.zeros(n, dtype=np.int64)
    sel_len[owner[chosen]] = lens[chosen]
    offsets = np.concatenate([[0], np.cumsum(sel_len)]).astype(np.int64)
    # gather the chosen contours in mask order
    chosen_by_mask = np.full(n, -1)
    chosen_by_mask[owner[chosen]] = chosen
    take = chosen_by_mask[chosen_by_mask >= 0]
    idx = np.concatenate([np.arange(c_off[c], c_off[c + 1]) for c in take]) if len(take) \
        else np.zeros(0, dtype=np.int64)
    points = allpts[idx]
    mask_of_point = np.repeat(np.arange(n), sel_len)
    points[:, 1] -= mask_of_point * stride
    if return_counts:
        return points, offsets, counts
    return points, offsets


def measure_masks(masks, pixel_size_um: float, *, columns: str = "dclab",
                  n_modes: int = 10, n_resample: int = 128) -> pd.DataFrame:
    """Measures of each mask's largest object, via its pixel-centre contour.

    Equal to dcnum's ``moments_based_features`` on the same masks (and to what
    Shape-In stores). An empty mask gives a row of NaN with the reason.
    ``columns="dclab"`` by default (the Shape-In/dcnum set); ``"all"`` adds
    the seed's polygon measures including D_even/D_odd.
    """
    points, offsets, counts = contours_from_masks(masks, return_counts=True)
    df = measure((points, offsets), pixel_size_um, n_modes=n_modes, n_resample=n_resample,
                 columns=columns)
    empty = counts == 0
    df.loc[empty, "error"] = "empty mask (no object)"
    df["n_objects"] = counts
    return df
