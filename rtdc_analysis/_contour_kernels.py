"""Compiled per-contour kernels behind :mod:`rtdc_analysis.contour`.

One numba-compiled pass per contour computes everything the measures need
(polygon moments, perimeters, turning number, convex hull, volumes, Fourier
descriptors); contours are processed in parallel threads (``prange``), so a
large batch uses every core. The formulas and their equation numbers are
documented in :mod:`rtdc_analysis.contour`; this module is arithmetic only.

All arithmetic is float64 on coordinates shifted to each contour's first
point: exact for integer pixel contours (wide ROIs cannot overflow, dclab
issues #212/#224), well conditioned for float contours far from the origin.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

# error codes (see contour.ERRORS) and output columns: one definition, shared with the C kernels
from rtdc_analysis._kernel_columns import (  # noqa: F401  (re-exported to the callers of this module)
    C_ARC_CV, C_AREA, C_CX, C_CY, C_D_EVEN, C_D_ODD, C_H_ARC_CV, C_H_AREA, C_H_CX, C_H_CY, C_H_MU02, C_H_MU20,
    C_H_PERIM, C_INTEGER, C_MU02, C_MU11, C_MU20, C_NPTS, C_PERIM, C_TURNING, C_VOL_ROT, C_VOLUME, C_XMAX,
    C_XMIN, C_YMAX, C_YMIN, CROSSING, FEW_POINTS, N_COLS, NON_FINITE, OK, SELF_INTERSECTING, ZERO_AREA)

TWO_PI = 2.0 * np.pi


@njit(cache=True, nogil=True)
def _compact(px, py, x, y):
    """Copy a contour without consecutive duplicates or a repeated closing point.

    Returns (m, finite, integer_valued); x, y hold the m points shifted to the
    first one, and the shift is returned through x0y0.
    """
    n = px.shape[0]
    m = 0
    finite = True
    integer = True
    for i in range(n):
        xi = float(px[i])
        yi = float(py[i])
        if not (np.isfinite(xi) and np.isfinite(yi)):
            finite = False
            continue
        if m > 0 and xi == x[m - 1] and yi == y[m - 1]:
            continue
        x[m] = xi
        y[m] = yi
        m += 1
    while m > 1 and x[m - 1] == x[0] and y[m - 1] == y[0]:
        m -= 1
    for i in range(m):
        if x[i] != np.floor(x[i]) or y[i] != np.floor(y[i]):
            integer = False
            break
    return m, finite, integer


@njit(cache=True, nogil=True)
def _polygon_moments(x, y, m, opencv_arc=True):
    """Signed area, barycentre and central second moments of a closed polygon.

    Returns (a, bx, by, mu20, mu02, mu11, perim_exact, perim_opencv); the
    second moments are made orientation-free (positive for any orientation).
    ``perim_opencv`` (single-precision edge lengths) only with ``opencv_arc``.
    """
    a = 0.0
    ix = 0.0
    iy = 0.0
    per = 0.0
    arc = 0.0
    for i in range(m):
        j = i + 1 if i + 1 < m else 0
        c = x[i] * y[j] - x[j] * y[i]
        a += c
        ix += c * (x[i] + x[j])
        iy += c * (y[i] + y[j])
        dx = x[j] - x[i]
        dy = y[j] - y[i]
        per += np.sqrt(dx * dx + dy * dy)
        if opencv_arc:
            fx = np.float32(dx)
            fy = np.float32(dy)
            arc += np.float64(np.sqrt(np.float32(fx * fx + fy * fy)))
    a *= 0.5
    if a == 0.0:
        return a, np.nan, np.nan, np.nan, np.nan, np.nan, per, arc
    bx = ix / (6.0 * a)
    by = iy / (6.0 * a)
    ixx = 0.0
    iyy = 0.0
    ixy = 0.0
    for i in range(m):
        j = i + 1 if i + 1 < m else 0
        xi = x[i] - bx
        yi = y[i] - by
        xj = x[j] - bx
        yj = y[j] - by
        c = xi * yj - xj * yi
        ixx += c * (yi * yi + yi * yj + yj * yj)
        iyy += c * (xi * xi + xi * xj + xj * xj)
        ixy += c * (xi * yj + 2.0 * xi * yi + 2.0 * xj * yj + xj * yi)
    s = 1.0 if a > 0 else -1.0
    return a, bx, by, s * iyy / 12.0, s * ixx / 12.0, s * ixy / 24.0, per, arc


@njit(cache=True, nogil=True)
def _winding_step(px_, py_, qx, qy):
    """Signed crossing of the positive x half-axis by the segment P→Q (Sunday)."""
    if py_ <= 0.0:
        if qy > 0.0 and px_ * qy - qx * py_ > 0.0:
            return 1
    elif qy <= 0.0 and px_ * qy - qx * py_ < 0.0:
        return -1
    return 0


@njit(cache=True, nogil=True)
def _turning_number(x, y, m, orientation):
    """Turning number of a closed polygon: ±1 for a simple polygon.

    It is the winding number, about the origin, of the closed path through the
    edge vectors e_i (the straight step e_i → e_(i+1) sweeps exactly the turning
    angle, which lies in (−π, π)), counted by half-axis crossings without any
    trigonometry. An exact reversal (a one-pixel spur of a mask contour) is
    taken as a turn of π in the polygon's own orientation, stepping through the
    perpendicular e_i rotated by ±90°, so pixel contours that touch themselves
    pass.
    """
    w = 0
    for i in range(m):
        j = i + 1 if i + 1 < m else 0
        k = j + 1 if j + 1 < m else 0
        ex = x[j] - x[i]
        ey = y[j] - y[i]
        fx = x[k] - x[j]
        fy = y[k] - y[j]
        if ex * fy - ey * fx == 0.0 and ex * fx + ey * fy < 0.0:
            mx = -ey * orientation
            my = ex * orientation
            w += _winding_step(ex, ey, mx, my) + _winding_step(mx, my, fx, fy)
        else:
            w += _winding_step(ex, ey, fx, fy)
    return float(w)


@njit(cache=True, nogil=True)
def _star_shaped(x, y, m, bx, by, orientation):
    """True if the polar angle about (bx, by) advances monotonically once
    around: then every ray from the barycentre meets the contour once and the
    polygon is simple. Sign tests and half-axis crossings only, no trigonometry."""
    w = 0
    for i in range(m):
        j = i + 1 if i + 1 < m else 0
        ax = x[i] - bx
        ay = y[i] - by
        cx_ = x[j] - bx
        cy_ = y[j] - by
        if (ax * cy_ - ay * cx_) * orientation < 0.0:
            return False
        w += _winding_step(ax, ay, cx_, cy_)
    return abs(w) == 1


@njit(cache=True, nogil=True)
def _has_proper_crossing(x, y, m):
    """Exact test for two non-adjacent edges crossing each other (touching, as at
    the one-pixel necks of mask contours, is allowed). O(m²) with a bounding-box
    rejection; only run on contours that are not star-shaped."""
    for i in range(m):
        i2 = i + 1 if i + 1 < m else 0
        ax, ay, bx_, by_ = x[i], y[i], x[i2], y[i2]
        xlo, xhi = min(ax, bx_), max(ax, bx_)
        ylo, yhi = min(ay, by_), max(ay, by_)
        for j in range(i + 2, m):
            j2 = j + 1 if j + 1 < m else 0
            if j2 == i:
                continue
            cx_, cy_, dx_, dy_ = x[j], y[j], x[j2], y[j2]
            if max(cx_, dx_) < xlo or min(cx_, dx_) > xhi or max(cy_, dy_) < ylo \
                    or min(cy_, dy_) > yhi:
                continue
            o1 = (bx_ - ax) * (cy_ - ay) - (by_ - ay) * (cx_ - ax)
            o2 = (bx_ - ax) * (dy_ - ay) - (by_ - ay) * (dx_ - ax)
            o3 = (dx_ - cx_) * (ay - cy_) - (dy_ - cy_) * (ax - cx_)
            o4 = (dx_ - cx_) * (by_ - cy_) - (dy_ - cy_) * (bx_ - cx_)
            if o1 * o2 < 0.0 and o3 * o4 < 0.0:
                return True
    return False


@njit(cache=True, nogil=True)
def _lexicographic_order(x, y, m):
    """Indices sorting the points by x, then y."""
    order = np.argsort(x[:m])
    # equal x (common on pixel contours): insertion-sort each run by y
    start = 0
    while start < m:
        stop = start + 1
        while stop < m and x[order[stop]] == x[order[start]]:
            stop += 1
        for i in range(start + 1, stop):
            key = order[i]
            j = i - 1
            while j >= start and y[order[j]] > y[key]:
                order[j + 1] = order[j]
                j -= 1
            order[j + 1] = key
        start = stop
    return order


@njit(cache=True, nogil=True)
def _convex_hull(x, y, m, hx, hy):
    """Andrew's monotone chain; counter-clockwise vertices in hx, hy; returns count."""
    order = _lexicographic_order(x, y, m)
    k = 0
    for t in range(m):
        i = order[t]
        while k >= 2 and ((hx[k - 1] - hx[k - 2]) * (y[i] - hy[k - 2])
                          - (hy[k - 1] - hy[k - 2]) * (x[i] - hx[k - 2])) <= 0.0:
            k -= 1
        hx[k] = x[i]
        hy[k] = y[i]
        k += 1
    lower = k + 1
    for t in range(m - 2, -1, -1):
        i = order[t]
        while k >= lower and ((hx[k - 1] - hx[k - 2]) * (y[i] - hy[k - 2])
                              - (hy[k - 1] - hy[k - 2]) * (x[i] - hx[k - 2])) <= 0.0:
            k -= 1
        hx[k] = x[i]
        hy[k] = y[i]
        k += 1
    return k - 1  # the last point repeats the first


@njit(cache=True, nogil=True)
def _volume_rotation_upper(x, y, m, bx, by, orientation):
    """π∫ȳ²dx̄ over the part with ȳ > 0, edges cut at the axis (seed §3.6)."""
    v = 0.0
    for i in range(m):
        j = i + 1 if i + 1 < m else 0
        x0 = x[i] - bx
        y0 = y[i] - by
        x1 = x[j] - bx
        y1 = y[j] - by
        up0 = y0 > 0.0
        up1 = y1 > 0.0
        if up0 and up1:
            v += 0.5 * (y0 * y0 + y1 * y1) * (x1 - x0)
        elif up0 or up1:
            xc = x0 + y0 / (y0 - y1) * (x1 - x0)
            if up0:
                v += 0.5 * y0 * y0 * (xc - x0)
            else:
                v += 0.5 * y1 * y1 * (x1 - xc)
    # the upper half of a counter-clockwise contour runs towards −x
    return -np.pi * v * orientation


@njit(cache=True, nogil=True)
def _volume_dclab(x, y, m, cx, cy, orientation):
    """dclab's frustum revolution about (cx, cy): mean of both halves.

    Cones π/3·dz·|3r² + 3r·dr + dr²| with r clipped to one side of the axis;
    dclab expects clockwise contours (in (column, row)), and reversing a
    closed traversal negates every cone, hence the orientation factors.
    """
    vr = 0.0
    vl = 0.0
    for i in range(m):
        j = i + 1 if i + 1 < m else 0
        dz = x[j] - x[i]
        r0 = y[i] - cy
        r1 = y[j] - cy
        rp0 = r0 if r0 > 0.0 else 0.0
        rp1 = r1 if r1 > 0.0 else 0.0
        dr = rp1 - rp0
        vr += dz * abs(3 * rp0 * rp0 + 3 * rp0 * dr + dr * dr)
        rn0 = -r0 if r0 < 0.0 else 0.0
        rn1 = -r1 if r1 < 0.0 else 0.0
        dr = rn1 - rn0
        vl += dz * abs(3 * rn0 * rn0 + 3 * rn0 * dr + dr * dr)
    return np.pi / 3.0 * 0.5 * (-orientation * vr + orientation * vl)


@njit(cache=True, nogil=True)
def _resample_radius(x, y, m, bx, by, orientation, n_res, rbar, theta, rad):
    """r̄(φ̄_j) on φ̄_j = −π + 2πj/N̄ by linear interpolation in φ (3A.7).

    The contour is walked counter-clockwise; for a star-shaped contour the
    polar angle then increases and is unwrapped in one pass; otherwise the
    points are sorted by angle (r(φ) is multi-valued there).
    """
    monotone = True
    prev = 0.0
    for t in range(m):
        i = t if orientation > 0 else m - 1 - t
        xb = x[i] - bx
        yb = y[i] - by
        phi = np.arctan2(yb, xb)
        rad[t] = np.sqrt(xb * xb + yb * yb)
        if t == 0:
            theta[0] = phi
        else:
            d = phi - prev
            if d > np.pi:
                d -= TWO_PI
            elif d <= -np.pi:
                d += TWO_PI
            if d < -1e-12:
                monotone = False
            theta[t] = theta[t - 1] + d
        prev = phi
    # the closing step counts too, and one monotone turn adds up to 2π
    d = theta[0] - prev
    if d > np.pi:
        d -= TWO_PI
    elif d <= -np.pi:
        d += TWO_PI
    if d < -1e-12 or abs(theta[m - 1] + d - theta[0] - TWO_PI) > 1e-9:
        monotone = False
    if not monotone:
        for t in range(m):
            theta[t] = np.arctan2(np.sin(theta[t]), np.cos(theta[t]))
        order = np.argsort(theta[:m], kind="mergesort")
        th = theta[:m][order].copy()
        rr = rad[:m][order].copy()
        for t in range(m):
            theta[t] = th[t]
            rad[t] = rr[t]
    theta0 = theta[0]
    theta[m] = theta0 + TWO_PI  # close the contour
    rad[m] = rad[0]
    dphi = TWO_PI / n_res
    # walk the grid from its first angle at or after θ0, once around
    j0 = int(np.ceil((theta0 + np.pi) / dphi - 1e-9))
    first = max(theta0, -np.pi + j0 * dphi)  # rounding may put it a hair below θ0
    p = 0
    for q in range(n_res):
        j = (j0 + q) % n_res
        target = min(first + q * dphi, theta0 + TWO_PI)
        while p < m - 1 and theta[p + 1] <= target:
            p += 1
        t0 = theta[p]
        t1 = theta[p + 1]
        if t1 > t0:
            w = (target - t0) / (t1 - t0)
            rbar[j] = rad[p] + w * (rad[p + 1] - rad[p])
        else:
            rbar[j] = rad[p + 1]


@njit(cache=True, nogil=True)
def _reconstruction_deform(a, b, parity, quad_cos, quad_sin, n_modes):
    """D (3.18) of r̃(φ) = a₀/2 + Σ (a_k cos kφ + b_k sin kφ) over k of ``parity``.

    Area by Parseval; length ∫√(r̃² + r̃'²)dφ by the periodic trapezoid rule.
    """
    area = (a[0] / 2) ** 2
    for k in range(1, n_modes):
        if k % 2 == parity:
            area += 0.5 * (a[k] * a[k] + b[k] * b[k])
    area *= np.pi
    nq = quad_cos.shape[0]
    length = 0.0
    for q in range(nq):
        r = a[0] / 2
        dr = 0.0
        for k in range(1, n_modes):
            if k % 2 == parity:
                r += a[k] * quad_cos[q, k] + b[k] * quad_sin[q, k]
                dr += k * (b[k] * quad_cos[q, k] - a[k] * quad_sin[q, k])
        length += np.sqrt(r * r + dr * dr)
    length *= TWO_PI / nq
    return 1.0 - 2.0 * np.sqrt(np.pi * area) / length


@njit(cache=True, nogil=True)
def _validated(px, py, check_simple, x, y):
    """Compact, shift to the first point, take the moments and run the checks.

    Returns (code, m, integer, x0, y0, area, bx, by, mu20, mu02, mu11, per, arc,
    turning, orientation); x, y then hold the m shifted points.
    """
    m, finite, integer = _compact(px, py, x, y)
    nan = np.nan
    if not finite:
        return NON_FINITE, m, integer, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, 1.0
    if m < 3:
        return FEW_POINTS, m, integer, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, 1.0
    x0 = x[0]
    y0 = y[0]
    for i in range(m):
        x[i] -= x0
        y[i] -= y0
    area, bx, by, mu20, mu02, mu11, per, arc = _polygon_moments(x, y, m, integer)
    s = 1.0 if area >= 0 else -1.0
    # before the area test: a symmetric figure-eight has zero area too
    turning = _turning_number(x, y, m, s)
    code = OK
    if abs(np.round(turning)) != 1.0:
        code = SELF_INTERSECTING
    elif area == 0.0:
        code = ZERO_AREA
    elif check_simple and not _star_shaped(x, y, m, bx, by, s) and \
            _has_proper_crossing(x, y, m):
        code = CROSSING
    return code, m, integer, x0, y0, area, bx, by, mu20, mu02, mu11, per, arc, turning, s


@njit(cache=True, nogil=True)
def _dft(rbar, grid_cos, grid_sin, a, b):
    """a_k, b_k (3A.7–3A.8) as discrete Fourier sums on the periodic grid."""
    n_res = rbar.shape[0]
    scale = TWO_PI / n_res / np.pi
    for k in range(grid_cos.shape[1]):
        ak = 0.0
        bk = 0.0
        for j in range(n_res):
            ak += rbar[j] * grid_cos[j, k]
            bk += rbar[j] * grid_sin[j, k]
        a[k] = ak * scale
        b[k] = bk * scale


@njit(cache=True, nogil=True)
def _one(px, py, want_seed, want_hull, check_simple, n_res, grid_cos, grid_sin, quad_cos,
         quad_sin, out, x, y, hx, hy, theta, rad, rbar, a, b):
    n_modes = grid_cos.shape[1]
    (code, m, integer, x0, y0, area, bx, by, mu20, mu02, mu11, per, arc, turning,
     s) = _validated(px, py, check_simple, x, y)
    out[C_NPTS] = m
    out[C_TURNING] = turning
    if code != OK:
        return code
    out[C_AREA] = abs(area)
    out[C_PERIM] = per
    out[C_ARC_CV] = arc if integer else per
    out[C_CX] = bx + x0
    out[C_CY] = by + y0
    out[C_MU20] = mu20
    out[C_MU02] = mu02
    out[C_MU11] = mu11
    out[C_INTEGER] = 1.0 if integer else 0.0
    xmin = x[0]
    xmax = x[0]
    ymin = y[0]
    ymax = y[0]
    for i in range(1, m):
        xmin = min(xmin, x[i])
        xmax = max(xmax, x[i])
        ymin = min(ymin, y[i])
        ymax = max(ymax, y[i])
    out[C_XMIN] = xmin + x0
    out[C_XMAX] = xmax + x0
    out[C_YMIN] = ymin + y0
    out[C_YMAX] = ymax + y0
    if want_seed:
        out[C_VOL_ROT] = _volume_rotation_upper(x, y, m, bx, by, s)
        _resample_radius(x, y, m, bx, by, s, n_res, rbar, theta, rad)
        _dft(rbar, grid_cos, grid_sin, a, b)
        out[C_D_EVEN] = _reconstruction_deform(a, b, 0, quad_cos, quad_sin, n_modes)
        out[C_D_ODD] = _reconstruction_deform(a, b, 1, quad_cos, quad_sin, n_modes)
    if want_hull:
        k = _convex_hull(x, y, m, hx, hy)
        ha, hbx, hby, hmu20, hmu02, _, hper, harc = _polygon_moments(hx, hy, k, integer)
        out[C_H_AREA] = abs(ha)
        out[C_H_PERIM] = hper
        out[C_H_ARC_CV] = harc if integer else hper
        out[C_H_CX] = hbx + x0
        out[C_H_CY] = hby + y0
        out[C_H_MU20] = hmu20
        out[C_H_MU02] = hmu02
        out[C_VOLUME] = _volume_dclab(x, y, m, hbx, hby, s) if m >= 4 else np.nan
    return OK


@njit(cache=True, nogil=True, parallel=True)
def measure_packed(points, offsets, want_seed, want_hull, check_simple, n_res, grid_cos,
                   grid_sin, quad_cos, quad_sin, n_chunks):
    """Per-contour raw results (n, N_COLS) and error codes (n,) int8."""
    n = offsets.shape[0] - 1
    out = np.full((n, N_COLS), np.nan)
    err = np.zeros(n, dtype=np.int8)
    n_modes = grid_cos.shape[1]
    max_len = 0
    for i in range(n):
        max_len = max(max_len, offsets[i + 1] - offsets[i])
    n_chunks = max(1, min(n, n_chunks))
    for c in prange(n_chunks):
        # scratch buffers shared by the contours of one chunk
        x = np.empty(max_len + 2)
        y = np.empty(max_len + 2)
        hx = np.empty(2 * max_len + 2)
        hy = np.empty(2 * max_len + 2)
        theta = np.empty(max_len + 2)
        rad = np.empty(max_len + 2)
        rbar = np.empty(n_res)
        a = np.empty(n_modes)
        b = np.empty(n_modes)
        for i in range(c * n // n_chunks, (c + 1) * n // n_chunks):
            lo = offsets[i]
            hi = offsets[i + 1]
            err[i] = _one(points[lo:hi, 0], points[lo:hi, 1], want_seed, want_hull,
                          check_simple, n_res, grid_cos, grid_sin, quad_cos, quad_sin, out[i],
                          x, y, hx, hy, theta, rad, rbar, a, b)
    return out, err


@njit(cache=True, nogil=True)
def fourier_single(px, py, n_res, grid_cos, grid_sin):
    """a_k, b_k (3A.7–3A.8), r̄(φ̄) and the barycentre of one contour.

    Returns (err, a, b, rbar, cx, cy).
    """
    n = px.shape[0]
    x = np.empty(n + 2)
    y = np.empty(n + 2)
    a = np.full(grid_cos.shape[1], np.nan)
    b = np.full(grid_cos.shape[1], np.nan)
    rbar = np.full(n_res, np.nan)
    (code, m, _, x0, y0, _, bx, by, _, _, _, _, _, _, s) = _validated(px, py, True, x, y)
    if code != OK:
        return code, a, b, rbar, np.nan, np.nan
    theta = np.empty(n + 2)
    rad = np.empty(n + 2)
    _resample_radius(x, y, m, bx, by, s, n_res, rbar, theta, rad)
    _dft(rbar, grid_cos, grid_sin, a, b)
    return OK, a, b, rbar, bx + x0, by + y0


@njit(cache=True, nogil=True, parallel=True)
def areas_packed(points, offsets):
    """|shoelace area| of every packed contour (3A.2)."""
    n = offsets.shape[0] - 1
    out = np.zeros(n)
    for i in prange(n):
        lo = offsets[i]
        hi = offsets[i + 1]
        a = 0.0
        if hi - lo >= 3:
            x0 = float(points[lo, 0])
            y0 = float(points[lo, 1])
            for p in range(lo, hi):
                q = p + 1 if p + 1 < hi else lo
                a += (points[p, 0] - x0) * (points[q, 1] - y0) - (points[q, 0] - x0) * (points[p, 1] - y0)
        out[i] = abs(a) / 2
    return out


@njit(cache=True, nogil=True, parallel=True)
def mask_bboxes(masks):
    """Bounding box (row0, row1, col0, col1; half-open) of the nonzero pixels
    of each (H, W) uint8 mask; all −1 for an empty mask. Branch-free OR
    reductions so the compiler vectorises the scan of every byte."""
    n, h, w = masks.shape
    box = np.full((n, 4), -1, dtype=np.int64)
    for i in prange(n):
        cols = np.zeros(w, dtype=np.uint8)
        r0 = -1
        r1 = -1
        for r in range(h):
            acc = np.uint8(0)
            for c in range(w):
                acc |= masks[i, r, c]
            if acc:
                if r0 < 0:
                    r0 = r
                r1 = r + 1
                for c in range(w):
                    cols[c] |= masks[i, r, c]
        if r0 >= 0:
            c0 = 0
            while cols[c0] == 0:
                c0 += 1
            c1 = w
            while cols[c1 - 1] == 0:
                c1 -= 1
            box[i, 0] = r0
            box[i, 1] = r1
            box[i, 2] = c0
            box[i, 3] = c1
    return box


@njit(cache=True, nogil=True, parallel=True)
def pack_crops(masks, box, row_start, canvas):
    """Copy each mask's bounding box into ``canvas`` at (row_start[i] + 1, 1),
    leaving a one-pixel zero margin around it (0/1 values)."""
    for i in prange(masks.shape[0]):
        r0, r1, c0, c1 = box[i, 0], box[i, 1], box[i, 2], box[i, 3]
        if r0 < 0:
            continue
        base = row_start[i] + 1
        for r in range(r0, r1):
            for c in range(c0, c1):
                canvas[base + r - r0, 1 + c - c0] = 1 if masks[i, r, c] else 0
