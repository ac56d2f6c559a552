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
  and dclab's frustum ``volume``. On pixel contours these equal dcnum's
  ``moments_based_features`` (perimeters are summed like OpenCV's
  ``arcLength``, with single-precision edge lengths, so ``deform`` is
  bit-identical); the seed's ``perimeter_um_raw`` is the exact length.

Contours are *packed* — one (M, 2) array of all points plus an (n + 1,)
offset array — and measured by compiled kernels (:mod:`rtdc_analysis._kernels`:
C, numba without a C compiler), one pass per contour, contours in parallel
threads. No per-contour Python loop.

Units: input coordinates are pixels multiplied by ``pixel_size_um``; simulated
contours given in µm use ``pixel_size_um=1``. Output columns carry their unit
in the name (``_um`` = µm, µm², µm³ by dimension) or are dimensionless; the two
dcnum columns ``area_msd`` and ``area_cvx`` are in px² as in dcnum.

Input rules: either orientation; closed (first point repeated) or not;
consecutive duplicate points are dropped; integer or float coordinates
(all arithmetic is float64 on coordinates relative to the contour's first
point, so wide ROIs cannot overflow — dclab issues #212, #224). A contour that
cannot be measured gets NaN in every numeric column and the reason in the
``error`` column: fewer than three distinct points, non-finite coordinates,
zero area, or a self-intersecting polygon (detected by its turning number,
which is ±1 for a simple polygon; a pixel contour that touches itself at a
one-pixel neck or spur is accepted, as dclab accepts it).

Fourier descriptors (3A.7–3A.10): r(φ) is interpolated linearly in the
ordinary polar angle about the barycentre and resampled on the periodic grid
φ̄_j = −π + 2πj/N̄ (the seed's grid includes both ±π and so counts that
direction twice; the periodic grid makes (3A.7)/(3A.8) exact discrete Fourier
sums). D_even and D_odd are the deformation (3.18) of the smooth
reconstructed curves (3A.9)/(3A.10), sine terms on b_k, with k < n_modes;
area by Parseval, length by the periodic trapezoid rule (exponentially
accurate) — the limit of the seed's polygon through the reconstruction.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rtdc_analysis.errors import InputError

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "PackedContours",
    "pack",
    "measure",
    "measure_masks",
    "measure_columns",
    "mask_columns",
    "contours_from_masks",
    "fourier",
    "FourierShape",
    "SEED_COLUMNS",
    "DCLAB_COLUMNS",
    "ERRORS",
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
    "per_ratio", "inert_ratio_cvx", "inert_ratio_prnc", "eccentr_prnc", "tilt",
    "size_x", "size_y", "volume",
)
#: text of the ``error`` column by kernel error code
ERRORS = {
    0: "",
    1: "fewer than 3 distinct points",
    2: "non-finite coordinates (NaN or inf)",
    3: "zero area (degenerate polygon)",
    4: "self-intersecting polygon (turning number {turning:.0f})",
    5: "self-intersecting polygon (edges cross)",
}


@dataclass(frozen=True)
class PackedContours:
    """Many closed polygons in one array: contour i is
    ``points[offsets[i]:offsets[i+1]]`` (integer or float (x, y))."""

    points: np.ndarray  # (M, 2)
    offsets: np.ndarray  # (n + 1,) int64

    @property
    def n(self) -> int:
        return len(self.offsets) - 1

    def contour(self, i: int) -> np.ndarray:
        return self.points[self.offsets[i]:self.offsets[i + 1]]

    def __len__(self) -> int:
        return self.n


def _as_point_array(c, index: int) -> np.ndarray:
    arr = np.asarray(c)
    if arr.ndim == 3 and arr.shape[1] == 1 and arr.shape[2] == 2:
        arr = arr[:, 0, :]  # OpenCV's (N, 1, 2) layout
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(
            f"contour {index}: expected an (N, 2) array of (x, y) points, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise InputError(f"contour {index}: coordinates must be real numbers, got dtype {arr.dtype}")
    return arr


def _kernel_dtype(points: np.ndarray) -> np.ndarray:
    # the kernels are compiled for these; others are converted once
    if points.dtype in (np.float64, np.int64, np.int32):
        return np.ascontiguousarray(points)
    if np.issubdtype(points.dtype, np.integer):
        return np.ascontiguousarray(points, dtype=np.int64)
    return np.ascontiguousarray(points, dtype=np.float64)


def pack(contours, offsets: np.ndarray | None = None) -> PackedContours:
    """Pack contours into a :class:`PackedContours`.

    ``contours`` is one (N, 2) array, a sequence of them, a packed tuple
    ``(points, offsets)``, or a :class:`PackedContours`; with ``offsets``
    given, ``contours`` is the (M, 2) points array.
    """
    if isinstance(contours, PackedContours):
        return contours
    if offsets is None and isinstance(contours, tuple) and len(contours) == 2 \
            and np.ndim(contours[1]) == 1 and np.ndim(contours[0]) == 2:
        contours, offsets = contours
    if offsets is not None:
        points = _as_point_array(contours, 0)
        offsets = np.asarray(offsets, dtype=np.int64)
        if offsets.ndim != 1 or offsets.size < 1 or offsets[0] != 0 \
                or offsets[-1] != len(points) or np.any(np.diff(offsets) < 0):
            raise InputError(
                "offsets must be a non-decreasing 1-D array starting at 0 and ending at "
                f"len(points)={len(points)}")
    else:
        if isinstance(contours, np.ndarray) and contours.ndim == 2:
            contours = [contours]
        arrays = [_as_point_array(c, i) for i, c in enumerate(contours)]
        lengths = np.array([len(a) for a in arrays], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        points = np.concatenate(arrays, axis=0) if arrays else np.zeros((0, 2))
    return PackedContours(_kernel_dtype(points), offsets)


# --------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------
def _check_modes(n_modes, n_resample):
    if int(n_modes) != n_modes or n_modes < 2:
        raise InputError(f"n_modes must be an integer >= 2 (a_0 and one shape mode), got {n_modes!r}")
    if int(n_resample) != n_resample or n_resample < 2 * n_modes:
        raise InputError(f"n_resample={n_resample!r} is too small for n_modes={n_modes} "
                         "(need an integer >= 2*n_modes)")


def _trig_tables(n_modes: int, n_resample: int):
    k = np.arange(n_modes)
    grid = -np.pi + 2 * np.pi * np.arange(n_resample) / n_resample
    n_quad = max(64, 4 * n_modes)
    quad = 2 * np.pi * np.arange(n_quad) / n_quad
    return (grid, np.ascontiguousarray(np.cos(np.outer(grid, k))),
            np.ascontiguousarray(np.sin(np.outer(grid, k))),
            np.ascontiguousarray(np.cos(np.outer(quad, k))),
            np.ascontiguousarray(np.sin(np.outer(quad, k))))


def _run_kernel(pc: PackedContours, want_seed: bool, want_hull: bool, n_modes: int,
                n_resample: int, check_simple: bool = True):
    from rtdc_analysis import _kernels as K

    _, gc, gs, qc, qs = _trig_tables(n_modes, n_resample)
    pts = pc.points if len(pc.points) else np.zeros((0, 2))
    return K.measure_packed(pts, pc.offsets, want_seed, want_hull, check_simple,
                            int(n_resample), gc, gs, qc, qs)


# --------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------
@dataclass
class FourierShape:
    """Fourier descriptors of one contour and its even/odd reconstructions.

    ``a[k]``, ``b[k]`` for k = 0 … n_modes − 1 (3A.7–3A.8; b[0] = 0).
    ``angles`` are the N̄ resampling angles φ̄ [rad], ``r`` the resampled
    radius r̄(φ̄); ``even`` and ``odd`` are the reconstructed contours
    (3A.9–3A.10, sine terms on b_k) on those angles, as (N̄, 2) arrays in the
    input's coordinates (around ``centre``, the barycentre); ``deform_even``
    and ``deform_odd`` as in :func:`measure`.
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


def fourier(contour, n_modes: int = 10, n_resample: int = 128) -> FourierShape:
    """Fourier descriptors a_k, b_k (3A.7–3A.8) and even/odd contours (3A.9–3A.10).

    ``contour``: one (N, 2) polygon of (x, y), any units. The angle is the
    ordinary polar angle of the barycentre-centred points, so a contour
    symmetric about the x axis has all b_k = 0. ``n_modes`` descriptors
    k = 0 … n_modes − 1 are used (the seed's "first ten"); ``n_resample`` is
    the number N̄ of equidistant angles.
    """
    from rtdc_analysis import _kernels as K

    _check_modes(n_modes, n_resample)
    c = pack([contour]).points
    grid, gc, gs, _, _ = _trig_tables(n_modes, n_resample)
    err, a, b, rbar, cx, cy = K.fourier_single(c[:, 0], c[:, 1], int(n_resample), gc, gs)
    if err:
        raise InputError(f"cannot compute Fourier descriptors: "
                         f"{ERRORS[int(err)].format(turning=float('nan'))}")
    k = np.arange(n_modes)
    centre = np.array([cx, cy])
    row = measure([contour], n_modes=n_modes, n_resample=n_resample, columns="seed").iloc[0]
    shapes = []
    for parity in (0, 1):
        sel = (k % 2 == parity) & (k > 0)
        rr = a[0] / 2 + (a[sel, None] * np.cos(np.outer(k[sel], grid))
                         + b[sel, None] * np.sin(np.outer(k[sel], grid))).sum(axis=0)
        shapes.append(np.column_stack([rr * np.cos(grid), rr * np.sin(grid)]) + centre)
    return FourierShape(a=a, b=b, centre=centre, angles=grid, r=rbar, even=shapes[0],
                        odd=shapes[1], deform_even=float(row["deform_even"]),
                        deform_odd=float(row["deform_odd"]))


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
        hull); ``"dclab"`` for the Shape-In/dcnum set (with the raw-contour
        ``area_um_raw``, ``per_um_raw``, ``deform_raw``, ``inert_ratio_raw``)
        and no Fourier deformations.

    Returns
    -------
    pandas.DataFrame with the columns of :data:`SEED_COLUMNS` and/or
    :data:`DCLAB_COLUMNS`, plus ``n_points`` (distinct points used) and
    ``error``:

    ``area_um_raw`` [µm²] (3A.2), ``perimeter_um_raw`` [µm] (3A.1, exact) and
    ``per_um_raw`` [µm] (dclab's name; OpenCV's arcLength on pixel contours),
    ``deform_raw`` (3.18 on the polygon), ``pos_x_raw``, ``pos_y_raw`` [µm]
    barycentre (3A.3–3A.4), ``inert_ratio_raw`` = √(I_yy/I_xx)
    (3A.5–3A.6, 3.19), ``deform_even``, ``deform_odd`` (3A.7–3A.10),
    ``volume_rot`` [µm³] (§3.6: π∫ȳ²dx̄ over the half ȳ > 0 about the
    barycentre, trapezoid rule, edges cut at the axis);
    ``area_um`` [µm²] and ``deform`` on the convex hull, ``pos_x``, ``pos_y``
    [µm] hull centroid, ``area_msd`` and ``area_cvx`` [px²], ``area_ratio`` =
    area_cvx/area_msd, ``per_ratio`` = raw/hull perimeter, ``inert_ratio_cvx``,
    ``inert_ratio_prnc`` (principal axes), ``eccentr_prnc``, ``tilt`` [rad, in
    [0, π/2]], ``size_x``, ``size_y`` [µm] bounding box (pixel-centre
    contours, i.e. integer-valued ones, span one pixel more than their
    vertices, as OpenCV's boundingRect counts them), ``volume`` [µm³] (dclab's
    frustum revolution about the hull centroid, mean of both halves).
    """
    import pandas as pd

    return pd.DataFrame(measure_columns(contours, pixel_size_um, n_modes=n_modes,
                                        n_resample=n_resample, offsets=offsets,
                                        columns=columns))


def measure_columns(contours, pixel_size_um: float = 1.0, *, n_modes: int = 10,
                    n_resample: int = 128, offsets: np.ndarray | None = None,
                    columns: str = "all") -> dict:
    """:func:`measure` as a dict of 1-D arrays, column name → values (no pandas)."""
    if not np.isfinite(pixel_size_um) or pixel_size_um <= 0:
        raise InputError(f"pixel_size_um must be a positive number, got {pixel_size_um!r}")
    if columns not in ("all", "seed", "dclab"):
        raise InputError(f"columns must be 'all', 'seed' or 'dclab', got {columns!r}")
    _check_modes(n_modes, n_resample)
    pc = pack(contours, offsets)
    return _columns(pc, float(pixel_size_um), n_modes, n_resample, columns)


def _columns(pc: PackedContours, px: float, n_modes: int, n_resample: int,
             columns: str, check_simple: bool = True) -> dict:
    """The columns of :func:`measure` as a dict of arrays (no pandas)."""
    from rtdc_analysis import _kernels as K

    want_seed = columns in ("all", "seed")
    want_hull = columns in ("all", "dclab")
    raw, err = _run_kernel(pc, want_seed, want_hull, n_modes, n_resample, check_simple)
    col = {name: raw[:, getattr(K, "C_" + name)] for name in (
        "AREA", "PERIM", "ARC_CV", "CX", "CY", "MU20", "MU02", "MU11", "VOL_ROT", "H_AREA",
        "H_PERIM", "H_ARC_CV", "H_CX", "H_CY", "H_MU20", "H_MU02", "VOLUME", "D_EVEN",
        "D_ODD", "XMIN", "XMAX", "YMIN", "YMAX", "INTEGER")}
    area, arc = col["AREA"], col["ARC_CV"]
    data = {}
    with np.errstate(invalid="ignore", divide="ignore"):
        deform_raw = 1 - 2 * np.sqrt(np.pi * area) / arc
        inert_raw = np.sqrt(col["MU20"] / col["MU02"])
        if want_seed:
            data.update({
                "area_um_raw": area * px**2,
                "perimeter_um_raw": col["PERIM"] * px,
                "per_um_raw": arc * px,
                "deform_raw": deform_raw,
                "pos_x_raw": col["CX"] * px,
                "pos_y_raw": col["CY"] * px,
                "inert_ratio_raw": inert_raw,
                "deform_even": col["D_EVEN"],
                "deform_odd": col["D_ODD"],
                "volume_rot": col["VOL_ROT"] * px**3,
            })
        if want_hull:
            if not want_seed:
                data.update({"area_um_raw": area * px**2, "per_um_raw": arc * px,
                             "deform_raw": deform_raw, "inert_ratio_raw": inert_raw})
            ixx, iyy, ixy = col["MU02"], col["MU20"], col["MU11"]
            root = np.sqrt((ixx - iyy) ** 2 + 4 * ixy**2)
            i1 = 0.5 * (ixx + iyy + root)
            i2 = 0.5 * (ixx + iyy - root)
            h_area, h_arc = col["H_AREA"], col["H_ARC_CV"]
            pad = col["INTEGER"]  # pixel-centre contours span one more pixel
            data.update({
                "area_um": h_area * px**2,
                "deform": 1 - 2 * np.sqrt(np.pi * h_area) / h_arc,
                "pos_x": col["H_CX"] * px,
                "pos_y": col["H_CY"] * px,
                "area_msd": area,
                "area_cvx": h_area,
                "area_ratio": h_area / area,
                "per_ratio": arc / h_arc,
                "inert_ratio_cvx": np.sqrt(col["H_MU20"] / col["H_MU02"]),
                "inert_ratio_prnc": np.sqrt(i1 / i2),
                "eccentr_prnc": np.sqrt((i1 - i2) / i1),
                "tilt": np.abs(0.5 * np.arctan2(-2 * ixy, iyy - ixx)),
                "size_x": (col["XMAX"] - col["XMIN"] + pad) * px,
                "size_y": (col["YMAX"] - col["YMIN"] + pad) * px,
                "volume": col["VOLUME"] * px**3,
            })
    bad = err != 0
    if want_hull:
        _isotropic_tilt(data, pc, col, bad)
    if bad.any():
        for values in data.values():
            values[bad] = np.nan
    data["n_points"] = raw[:, K.C_NPTS].astype(np.int64)
    messages = np.full(len(err), "", dtype=object)
    for code in np.unique(err[bad]):
        sel = err == code
        if code == K.SELF_INTERSECTING:
            messages[sel] = [ERRORS[4].format(turning=t) for t in raw[sel, K.C_TURNING]]
        else:
            messages[sel] = ERRORS[int(code)]
    data["error"] = messages
    return data


#: relative size of the anisotropy of the inertia tensor below which the tilt is
#: undefined (a square, a circle): dcnum's value then comes from OpenCV's rounding
_ISOTROPIC_RTOL = 1e-9


def _isotropic_tilt(data: dict, pc: PackedContours, col: dict, bad: np.ndarray) -> None:
    """Tilt of pixel contours with an isotropic inertia tensor, as dcnum and dclab store it.

    For such a shape (I_xx = I_yy, I_xy = 0, e.g. a 13-pixel debris diamond)
    the tilt ½·atan2(−2 I_xy, I_yy − I_xx) has no meaning, and the value dcnum
    stores (0 or π/2) is decided by the rounding of OpenCV's raw-moment
    formulas; our exact moments give atan2(0, 0) = 0. Recomputing these few
    contours with ``cv2.moments`` gives dcnum's value exactly.
    """
    ixx, iyy, ixy = col["MU02"], col["MU20"], col["MU11"]
    with np.errstate(invalid="ignore"):
        scale = np.abs(ixx) + np.abs(iyy)
        iso = (~bad & (col["INTEGER"] == 1) & (scale > 0)
               & (np.abs(iyy - ixx) <= _ISOTROPIC_RTOL * scale)
               & (np.abs(ixy) <= _ISOTROPIC_RTOL * scale))
    rows = np.flatnonzero(iso)
    if not rows.size:
        return
    import cv2

    tilt = data["tilt"]
    for i in rows:
        pts = np.ascontiguousarray(pc.contour(i), dtype=np.int32).reshape(-1, 1, 2)
        mu = cv2.moments(pts)
        tilt[i] = abs(0.5 * np.arctan2(-2 * mu["mu11"], mu["mu20"] - mu["mu02"]))


# --------------------------------------------------------------------------
# masks
# --------------------------------------------------------------------------
def contours_from_masks(masks, return_counts: bool = False):
    """Pixel-centre contours of a stack of binary masks, packed.

    The contour of each mask's largest object (by polygon area) is the one
    that dclab and dcnum store: OpenCV's ``findContours`` with
    ``RETR_EXTERNAL`` and ``CHAIN_APPROX_NONE``, (x, y) = (column, row). To
    trace all masks in **one** OpenCV call over few pixels, each mask's
    bounding box is cut out with a one-pixel blank margin and the crops are
    stacked into one tall image: border following only sees an object and its
    blank surroundings, and the raster scan meets the objects of a crop in the
    same order as in the full frame, so every trace equals the full-frame one,
    shifted back here.

    Returns ``(points, offsets)`` (int64 points; an empty mask gives an empty
    contour) and, with ``return_counts``, the number of objects per mask.
    """
    import cv2

    from rtdc_analysis import _kernels as K

    masks = np.asarray(masks)
    if masks.ndim == 2:
        masks = masks[None]
    if masks.ndim != 3:
        raise InputError(f"masks must be (n, H, W) or (H, W), got shape {masks.shape}")
    if masks.dtype == bool:
        masks = masks.view(np.uint8)
    elif masks.dtype != np.uint8:
        masks = (masks != 0).view(np.uint8)
    masks = np.ascontiguousarray(masks)
    n = masks.shape[0]
    empty = (np.zeros((0, 2), dtype=np.int64), np.zeros(n + 1, dtype=np.int64))
    if n == 0:
        return (*empty, np.zeros(0, dtype=np.int64)) if return_counts else empty
    box = K.mask_bboxes(masks)
    hgt = np.where(box[:, 0] >= 0, box[:, 1] - box[:, 0], 0)
    wid = np.where(box[:, 0] >= 0, box[:, 3] - box[:, 2], 0)
    row_start = np.concatenate([[0], np.cumsum(hgt + 2)]).astype(np.int64)
    canvas = np.zeros((int(row_start[-1]) + 1, int(wid.max()) + 2), dtype=np.uint8)
    K.pack_crops(masks, box, row_start, canvas)
    conts, _ = cv2.findContours(canvas, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if len(conts) == 0:
        return (*empty, np.zeros(n, dtype=np.int64)) if return_counts else empty
    lens = np.fromiter((len(c) for c in conts), dtype=np.int64, count=len(conts))
    allpts = np.concatenate(conts).reshape(-1, 2).astype(np.int64)
    c_off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    owner = np.searchsorted(row_start, allpts[c_off[:-1], 1], side="right") - 1
    area = K.areas_packed(allpts, c_off)
    # single-pixel objects have zero polygon area; rank by area, then length
    rank = np.lexsort((-lens, -area, owner))
    first_of_owner = np.ones(len(rank), dtype=bool)
    first_of_owner[1:] = owner[rank][1:] != owner[rank][:-1]
    chosen = rank[first_of_owner]  # sorted by owner
    counts = np.bincount(owner, minlength=n)
    sel_len = np.zeros(n, dtype=np.int64)
    sel_len[owner[chosen]] = lens[chosen]
    offsets = np.concatenate([[0], np.cumsum(sel_len)]).astype(np.int64)
    # gather the chosen contours in mask order without a Python loop
    start = np.zeros(n, dtype=np.int64)
    start[owner[chosen]] = c_off[chosen]
    points = K.gather_contours(allpts, start, offsets, box, row_start)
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
    import pandas as pd

    return pd.DataFrame(mask_columns(masks, pixel_size_um, columns=columns, n_modes=n_modes,
                                     n_resample=n_resample))


def mask_columns(masks, pixel_size_um: float, *, columns: str = "dclab", n_modes: int = 10,
                 n_resample: int = 128) -> dict:
    """:func:`measure_masks` as a dict of 1-D arrays, column name → values (no pandas)."""
    if not np.isfinite(pixel_size_um) or pixel_size_um <= 0:
        raise InputError(f"pixel_size_um must be a positive number, got {pixel_size_um!r}")
    if columns not in ("all", "seed", "dclab"):
        raise InputError(f"columns must be 'all', 'seed' or 'dclab', got {columns!r}")
    _check_modes(n_modes, n_resample)
    points, offsets, counts = contours_from_masks(masks, return_counts=True)
    # OpenCV's border following never produces crossing edges: skip that test
    data = _columns(PackedContours(points, offsets), float(pixel_size_um), n_modes, n_resample,
                    columns, check_simple=False)
    data["error"][counts == 0] = "empty mask (no object)"
    data["n_objects"] = counts
    return data
