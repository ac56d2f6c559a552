/* Per-contour kernels behind rtdc_analysis.contour, in C (loaded with ctypes).
 *
 * The same arithmetic, in the same order, as the numba kernels of
 * _contour_kernels.py (float64, no fast-math, no FMA contraction), so both give
 * bit-identical results. Points come as contiguous (M, 2) float64 arrays.
 * Built by rtdc_analysis._kernels; one call handles a range of contours, the
 * caller runs ranges in threads (ctypes releases the GIL).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define PI 3.141592653589793
#define TWO_PI (2.0 * PI)

enum { OK, FEW_POINTS, NON_FINITE, ZERO_AREA, SELF_INTERSECTING, CROSSING };
enum {
    C_AREA, C_PERIM, C_ARC_CV, C_CX, C_CY, C_MU20, C_MU02, C_MU11, C_VOL_ROT,
    C_H_AREA, C_H_PERIM, C_H_ARC_CV, C_H_CX, C_H_CY, C_H_MU20, C_H_MU02,
    C_VOLUME, C_D_EVEN, C_D_ODD, C_XMIN, C_XMAX, C_YMIN, C_YMAX, C_TURNING,
    C_INTEGER, C_NPTS, N_COLS
};

int rtdc_n_cols(void) { return N_COLS; }

/* Python's min/max of two floats: the first argument unless the second is strictly beyond */
static inline double pmin(double a, double b) { return b < a ? b : a; }
static inline double pmax(double a, double b) { return b > a ? b : a; }

typedef struct {
    double *x, *y, *hx, *hy, *theta, *rad, *th, *rr, *rbar, *a, *b;
    int64_t *order, *tmp;
} scratch;

static int scratch_alloc(scratch *s, int64_t max_len, int64_t n_res, int64_t n_modes) {
    int64_t n = max_len + 2;
    memset(s, 0, sizeof(*s));
    s->x = malloc(n * sizeof(double));
    s->y = malloc(n * sizeof(double));
    s->hx = malloc((2 * max_len + 2) * sizeof(double));
    s->hy = malloc((2 * max_len + 2) * sizeof(double));
    s->theta = malloc(n * sizeof(double));
    s->rad = malloc(n * sizeof(double));
    s->th = malloc(n * sizeof(double));
    s->rr = malloc(n * sizeof(double));
    s->rbar = malloc((n_res > 0 ? n_res : 1) * sizeof(double));
    s->a = malloc((n_modes > 0 ? n_modes : 1) * sizeof(double));
    s->b = malloc((n_modes > 0 ? n_modes : 1) * sizeof(double));
    s->order = malloc(n * sizeof(int64_t));
    s->tmp = malloc(n * sizeof(int64_t));
    return s->x && s->y && s->hx && s->hy && s->theta && s->rad && s->th && s->rr && s->rbar
        && s->a && s->b && s->order && s->tmp;
}

static void scratch_free(scratch *s) {
    free(s->x); free(s->y); free(s->hx); free(s->hy); free(s->theta); free(s->rad);
    free(s->th); free(s->rr); free(s->rbar); free(s->a); free(s->b); free(s->order);
    free(s->tmp);
}

/* stable merge sort of idx[0:n] by key, then (with key2) by key2 */
static void merge_sort(int64_t *idx, int64_t *tmp, int64_t n, const double *key,
                       const double *key2) {
    for (int64_t width = 1; width < n; width *= 2) {
        for (int64_t lo = 0; lo < n; lo += 2 * width) {
            int64_t mid = lo + width < n ? lo + width : n;
            int64_t hi = lo + 2 * width < n ? lo + 2 * width : n;
            int64_t i = lo, j = mid, k = lo;
            while (i < mid && j < hi) {
                double ki = key[idx[i]], kj = key[idx[j]];
                int take_j = kj < ki || (key2 && kj == ki && key2[idx[j]] < key2[idx[i]]);
                tmp[k++] = take_j ? idx[j++] : idx[i++];
            }
            while (i < mid) tmp[k++] = idx[i++];
            while (j < hi) tmp[k++] = idx[j++];
        }
        memcpy(idx, tmp, n * sizeof(int64_t));
    }
}

static int64_t compact(const double *p, int64_t n, double *x, double *y, int *finite,
                       int *integer) {
    int64_t m = 0;
    *finite = 1;
    *integer = 1;
    for (int64_t i = 0; i < n; i++) {
        double xi = p[2 * i], yi = p[2 * i + 1];
        if (!(isfinite(xi) && isfinite(yi))) {
            *finite = 0;
            continue;
        }
        if (m > 0 && xi == x[m - 1] && yi == y[m - 1]) continue;
        x[m] = xi;
        y[m] = yi;
        m++;
    }
    while (m > 1 && x[m - 1] == x[0] && y[m - 1] == y[0]) m--;
    for (int64_t i = 0; i < m; i++) {
        if (x[i] != floor(x[i]) || y[i] != floor(y[i])) {
            *integer = 0;
            break;
        }
    }
    return m;
}

typedef struct { double a, bx, by, mu20, mu02, mu11, per, arc; } moments;

static moments polygon_moments(const double *x, const double *y, int64_t m, int opencv_arc) {
    moments r;
    double a = 0.0, ix = 0.0, iy = 0.0, per = 0.0, arc = 0.0;
    for (int64_t i = 0; i < m; i++) {
        int64_t j = i + 1 < m ? i + 1 : 0;
        double c = x[i] * y[j] - x[j] * y[i];
        a += c;
        ix += c * (x[i] + x[j]);
        iy += c * (y[i] + y[j]);
        double dx = x[j] - x[i], dy = y[j] - y[i];
        per += sqrt(dx * dx + dy * dy);
        if (opencv_arc) {
            float fx = (float)dx, fy = (float)dy;
            float s2 = fx * fx + fy * fy;
            arc += (double)sqrtf(s2);
        }
    }
    a *= 0.5;
    r.a = a;
    r.per = per;
    r.arc = arc;
    if (a == 0.0) {
        r.bx = r.by = r.mu20 = r.mu02 = r.mu11 = NAN;
        return r;
    }
    double bx = ix / (6.0 * a), by = iy / (6.0 * a);
    double ixx = 0.0, iyy = 0.0, ixy = 0.0;
    for (int64_t i = 0; i < m; i++) {
        int64_t j = i + 1 < m ? i + 1 : 0;
        double xi = x[i] - bx, yi = y[i] - by, xj = x[j] - bx, yj = y[j] - by;
        double c = xi * yj - xj * yi;
        ixx += c * (yi * yi + yi * yj + yj * yj);
        iyy += c * (xi * xi + xi * xj + xj * xj);
        ixy += c * (xi * yj + 2.0 * xi * yi + 2.0 * xj * yj + xj * yi);
    }
    double s = a > 0 ? 1.0 : -1.0;
    r.bx = bx;
    r.by = by;
    r.mu20 = s * iyy / 12.0;
    r.mu02 = s * ixx / 12.0;
    r.mu11 = s * ixy / 24.0;
    return r;
}

static inline int winding_step(double px_, double py_, double qx, double qy) {
    if (py_ <= 0.0) {
        if (qy > 0.0 && px_ * qy - qx * py_ > 0.0) return 1;
    } else if (qy <= 0.0 && px_ * qy - qx * py_ < 0.0) {
        return -1;
    }
    return 0;
}

static double turning_number(const double *x, const double *y, int64_t m, double orientation) {
    int64_t w = 0;
    for (int64_t i = 0; i < m; i++) {
        int64_t j = i + 1 < m ? i + 1 : 0;
        int64_t k = j + 1 < m ? j + 1 : 0;
        double ex = x[j] - x[i], ey = y[j] - y[i], fx = x[k] - x[j], fy = y[k] - y[j];
        if (ex * fy - ey * fx == 0.0 && ex * fx + ey * fy < 0.0) {
            double mx = -ey * orientation, my = ex * orientation;
            w += winding_step(ex, ey, mx, my) + winding_step(mx, my, fx, fy);
        } else {
            w += winding_step(ex, ey, fx, fy);
        }
    }
    return (double)w;
}

static int star_shaped(const double *x, const double *y, int64_t m, double bx, double by,
                       double orientation) {
    int64_t w = 0;
    for (int64_t i = 0; i < m; i++) {
        int64_t j = i + 1 < m ? i + 1 : 0;
        double ax = x[i] - bx, ay = y[i] - by, cx_ = x[j] - bx, cy_ = y[j] - by;
        if ((ax * cy_ - ay * cx_) * orientation < 0.0) return 0;
        w += winding_step(ax, ay, cx_, cy_);
    }
    return w == 1 || w == -1;
}

static int has_proper_crossing(const double *x, const double *y, int64_t m) {
    for (int64_t i = 0; i < m; i++) {
        int64_t i2 = i + 1 < m ? i + 1 : 0;
        double ax = x[i], ay = y[i], bx_ = x[i2], by_ = y[i2];
        double xlo = pmin(ax, bx_), xhi = pmax(ax, bx_);
        double ylo = pmin(ay, by_), yhi = pmax(ay, by_);
        for (int64_t j = i + 2; j < m; j++) {
            int64_t j2 = j + 1 < m ? j + 1 : 0;
            if (j2 == i) continue;
            double cx_ = x[j], cy_ = y[j], dx_ = x[j2], dy_ = y[j2];
            if (pmax(cx_, dx_) < xlo || pmin(cx_, dx_) > xhi || pmax(cy_, dy_) < ylo
                || pmin(cy_, dy_) > yhi)
                continue;
            double o1 = (bx_ - ax) * (cy_ - ay) - (by_ - ay) * (cx_ - ax);
            double o2 = (bx_ - ax) * (dy_ - ay) - (by_ - ay) * (dx_ - ax);
            double o3 = (dx_ - cx_) * (ay - cy_) - (dy_ - cy_) * (ax - cx_);
            double o4 = (dx_ - cx_) * (by_ - cy_) - (dy_ - cy_) * (bx_ - cx_);
            if (o1 * o2 < 0.0 && o3 * o4 < 0.0) return 1;
        }
    }
    return 0;
}

/* Andrew's monotone chain on the points sorted by x, then y; returns the count */
static int64_t convex_hull(const double *x, const double *y, int64_t m, double *hx, double *hy,
                           int64_t *order, int64_t *tmp) {
    for (int64_t i = 0; i < m; i++) order[i] = i;
    merge_sort(order, tmp, m, x, y);
    int64_t k = 0;
    for (int64_t t = 0; t < m; t++) {
        int64_t i = order[t];
        while (k >= 2 && ((hx[k - 1] - hx[k - 2]) * (y[i] - hy[k - 2])
                          - (hy[k - 1] - hy[k - 2]) * (x[i] - hx[k - 2])) <= 0.0)
            k--;
        hx[k] = x[i];
        hy[k] = y[i];
        k++;
    }
    int64_t lower = k + 1;
    for (int64_t t = m - 2; t >= 0; t--) {
        int64_t i = order[t];
        while (k >= lower && ((hx[k - 1] - hx[k - 2]) * (y[i] - hy[k - 2])
                              - (hy[k - 1] - hy[k - 2]) * (x[i] - hx[k - 2])) <= 0.0)
            k--;
        hx[k] = x[i];
        hy[k] = y[i];
        k++;
    }
    return k - 1;
}

static double volume_rotation_upper(const double *x, const double *y, int64_t m, double bx,
                                    double by, double orientation) {
    double v = 0.0;
    for (int64_t i = 0; i < m; i++) {
        int64_t j = i + 1 < m ? i + 1 : 0;
        double x0 = x[i] - bx, y0 = y[i] - by, x1 = x[j] - bx, y1 = y[j] - by;
        int up0 = y0 > 0.0, up1 = y1 > 0.0;
        if (up0 && up1) {
            v += 0.5 * (y0 * y0 + y1 * y1) * (x1 - x0);
        } else if (up0 || up1) {
            double xc = x0 + y0 / (y0 - y1) * (x1 - x0);
            if (up0)
                v += 0.5 * y0 * y0 * (xc - x0);
            else
                v += 0.5 * y1 * y1 * (x1 - xc);
        }
    }
    return -PI * v * orientation;
}

static double volume_dclab(const double *x, const double *y, int64_t m, double cx, double cy,
                           double orientation) {
    double vr = 0.0, vl = 0.0;
    (void)cx;
    for (int64_t i = 0; i < m; i++) {
        int64_t j = i + 1 < m ? i + 1 : 0;
        double dz = x[j] - x[i], r0 = y[i] - cy, r1 = y[j] - cy;
        double rp0 = r0 > 0.0 ? r0 : 0.0, rp1 = r1 > 0.0 ? r1 : 0.0;
        double dr = rp1 - rp0;
        vr += dz * fabs(3 * rp0 * rp0 + 3 * rp0 * dr + dr * dr);
        double rn0 = r0 < 0.0 ? -r0 : 0.0, rn1 = r1 < 0.0 ? -r1 : 0.0;
        dr = rn1 - rn0;
        vl += dz * fabs(3 * rn0 * rn0 + 3 * rn0 * dr + dr * dr);
    }
    return PI / 3.0 * 0.5 * (-orientation * vr + orientation * vl);
}

static inline double wrap_step(double d) {
    if (d > PI)
        d -= TWO_PI;
    else if (d <= -PI)
        d += TWO_PI;
    return d;
}

static void resample_radius(const double *x, const double *y, int64_t m, double bx, double by,
                            double orientation, int64_t n_res, scratch *s) {
    double *theta = s->theta, *rad = s->rad, *rbar = s->rbar;
    int monotone = 1;
    double prev = 0.0;
    for (int64_t t = 0; t < m; t++) {
        int64_t i = orientation > 0 ? t : m - 1 - t;
        double xb = x[i] - bx, yb = y[i] - by;
        double phi = atan2(yb, xb);
        rad[t] = sqrt(xb * xb + yb * yb);
        if (t == 0) {
            theta[0] = phi;
        } else {
            double d = wrap_step(phi - prev);
            if (d < -1e-12) monotone = 0;
            theta[t] = theta[t - 1] + d;
        }
        prev = phi;
    }
    double d = wrap_step(theta[0] - prev);
    if (d < -1e-12 || fabs(theta[m - 1] + d - theta[0] - TWO_PI) > 1e-9) monotone = 0;
    if (!monotone) {
        for (int64_t t = 0; t < m; t++) theta[t] = atan2(sin(theta[t]), cos(theta[t]));
        int64_t *order = s->order;
        for (int64_t t = 0; t < m; t++) order[t] = t;
        merge_sort(order, s->tmp, m, theta, NULL);
        for (int64_t t = 0; t < m; t++) {
            s->th[t] = theta[order[t]];
            s->rr[t] = rad[order[t]];
        }
        for (int64_t t = 0; t < m; t++) {
            theta[t] = s->th[t];
            rad[t] = s->rr[t];
        }
    }
    double theta0 = theta[0];
    theta[m] = theta0 + TWO_PI;
    rad[m] = rad[0];
    double dphi = TWO_PI / n_res;
    int64_t j0 = (int64_t)ceil((theta0 + PI) / dphi - 1e-9);
    double first = pmax(theta0, -PI + j0 * dphi);
    int64_t p = 0;
    for (int64_t q = 0; q < n_res; q++) {
        int64_t j = (j0 + q) % n_res;
        if (j < 0) j += n_res;
        double target = pmin(first + q * dphi, theta0 + TWO_PI);
        while (p < m - 1 && theta[p + 1] <= target) p++;
        double t0 = theta[p], t1 = theta[p + 1];
        if (t1 > t0) {
            double w = (target - t0) / (t1 - t0);
            rbar[j] = rad[p] + w * (rad[p + 1] - rad[p]);
        } else {
            rbar[j] = rad[p + 1];
        }
    }
}

static double reconstruction_deform(const double *a, const double *b, int parity,
                                    const double *qc, const double *qs, int64_t nq,
                                    int64_t n_modes) {
    double h = a[0] / 2;
    double area = h * h;
    for (int64_t k = 1; k < n_modes; k++)
        if (k % 2 == parity) area += 0.5 * (a[k] * a[k] + b[k] * b[k]);
    area *= PI;
    double length = 0.0;
    for (int64_t q = 0; q < nq; q++) {
        double r = a[0] / 2, dr = 0.0;
        for (int64_t k = 1; k < n_modes; k++) {
            if (k % 2 == parity) {
                r += a[k] * qc[q * n_modes + k] + b[k] * qs[q * n_modes + k];
                dr += k * (b[k] * qc[q * n_modes + k] - a[k] * qs[q * n_modes + k]);
            }
        }
        length += sqrt(r * r + dr * dr);
    }
    length *= TWO_PI / nq;
    return 1.0 - 2.0 * sqrt(PI * area) / length;
}

typedef struct {
    int code, integer;
    int64_t m;
    double x0, y0, turning, s;
    moments mo;
} validated;

static validated validate(const double *p, int64_t n, int check_simple, double *x, double *y) {
    validated v;
    int finite;
    v.m = compact(p, n, x, y, &finite, &v.integer);
    v.x0 = v.y0 = v.turning = NAN;
    v.s = 1.0;
    if (!finite) {
        v.code = NON_FINITE;
        return v;
    }
    if (v.m < 3) {
        v.code = FEW_POINTS;
        return v;
    }
    v.x0 = x[0];
    v.y0 = y[0];
    for (int64_t i = 0; i < v.m; i++) {
        x[i] -= v.x0;
        y[i] -= v.y0;
    }
    v.mo = polygon_moments(x, y, v.m, v.integer);
    v.s = v.mo.a >= 0 ? 1.0 : -1.0;
    v.turning = turning_number(x, y, v.m, v.s);
    v.code = OK;
    if (fabs(rint(v.turning)) != 1.0)
        v.code = SELF_INTERSECTING;
    else if (v.mo.a == 0.0)
        v.code = ZERO_AREA;
    else if (check_simple && !star_shaped(x, y, v.m, v.mo.bx, v.mo.by, v.s)
             && has_proper_crossing(x, y, v.m))
        v.code = CROSSING;
    return v;
}

static void dft(const double *rbar, int64_t n_res, const double *gc, const double *gs,
                int64_t n_modes, double *a, double *b) {
    double scale = TWO_PI / n_res / PI;
    for (int64_t k = 0; k < n_modes; k++) {
        double ak = 0.0, bk = 0.0;
        for (int64_t j = 0; j < n_res; j++) {
            ak += rbar[j] * gc[j * n_modes + k];
            bk += rbar[j] * gs[j * n_modes + k];
        }
        a[k] = ak * scale;
        b[k] = bk * scale;
    }
}

static int8_t measure_one(const double *p, int64_t n, int want_seed, int want_hull,
                          int check_simple, int64_t n_res, const double *gc, const double *gs,
                          const double *qc, const double *qs, int64_t nq, int64_t n_modes,
                          double *out, scratch *s) {
    double *x = s->x, *y = s->y;
    validated v = validate(p, n, check_simple, x, y);
    int64_t m = v.m;
    out[C_NPTS] = (double)m;
    out[C_TURNING] = v.turning;
    if (v.code != OK) return (int8_t)v.code;
    moments mo = v.mo;
    out[C_AREA] = fabs(mo.a);
    out[C_PERIM] = mo.per;
    out[C_ARC_CV] = v.integer ? mo.arc : mo.per;
    out[C_CX] = mo.bx + v.x0;
    out[C_CY] = mo.by + v.y0;
    out[C_MU20] = mo.mu20;
    out[C_MU02] = mo.mu02;
    out[C_MU11] = mo.mu11;
    out[C_INTEGER] = v.integer ? 1.0 : 0.0;
    double xmin = x[0], xmax = x[0], ymin = y[0], ymax = y[0];
    for (int64_t i = 1; i < m; i++) {
        xmin = pmin(xmin, x[i]);
        xmax = pmax(xmax, x[i]);
        ymin = pmin(ymin, y[i]);
        ymax = pmax(ymax, y[i]);
    }
    out[C_XMIN] = xmin + v.x0;
    out[C_XMAX] = xmax + v.x0;
    out[C_YMIN] = ymin + v.y0;
    out[C_YMAX] = ymax + v.y0;
    if (want_seed) {
        out[C_VOL_ROT] = volume_rotation_upper(x, y, m, mo.bx, mo.by, v.s);
        resample_radius(x, y, m, mo.bx, mo.by, v.s, n_res, s);
        dft(s->rbar, n_res, gc, gs, n_modes, s->a, s->b);
        out[C_D_EVEN] = reconstruction_deform(s->a, s->b, 0, qc, qs, nq, n_modes);
        out[C_D_ODD] = reconstruction_deform(s->a, s->b, 1, qc, qs, nq, n_modes);
    }
    if (want_hull) {
        int64_t k = convex_hull(x, y, m, s->hx, s->hy, s->order, s->tmp);
        moments h = polygon_moments(s->hx, s->hy, k, v.integer);
        out[C_H_AREA] = fabs(h.a);
        out[C_H_PERIM] = h.per;
        out[C_H_ARC_CV] = v.integer ? h.arc : h.per;
        out[C_H_CX] = h.bx + v.x0;
        out[C_H_CY] = h.by + v.y0;
        out[C_H_MU20] = h.mu20;
        out[C_H_MU02] = h.mu02;
        out[C_VOLUME] = m >= 4 ? volume_dclab(x, y, m, h.bx, h.by, v.s) : NAN;
    }
    return OK;
}

/* Contours i0 .. i1 - 1 of the packed points: out rows (pre-filled with NaN) and error codes.
 * Returns 0, or -1 when out of memory. */
int rtdc_measure_range(const double *points, const int64_t *offsets, int64_t i0, int64_t i1,
                       int want_seed, int want_hull, int check_simple, int64_t n_res,
                       const double *gc, const double *gs, const double *qc, const double *qs,
                       int64_t nq, int64_t n_modes, double *out, int8_t *err) {
    int64_t max_len = 0;
    for (int64_t i = i0; i < i1; i++)
        if (offsets[i + 1] - offsets[i] > max_len) max_len = offsets[i + 1] - offsets[i];
    scratch s;
    int ok = scratch_alloc(&s, max_len, n_res, n_modes);
    if (ok) {
        for (int64_t i = i0; i < i1; i++) {
            int64_t lo = offsets[i], hi = offsets[i + 1];
            err[i] = measure_one(points + 2 * lo, hi - lo, want_seed, want_hull, check_simple,
                                 n_res, gc, gs, qc, qs, nq, n_modes, out + i * N_COLS, &s);
        }
    }
    scratch_free(&s);
    return ok ? 0 : -1;
}

/* Fourier descriptors of one contour: a, b (n_modes), rbar (n_res) pre-filled with NaN;
 * centre (2). Returns the error code, or -1 when out of memory. */
int rtdc_fourier_single(const double *points, int64_t n, int64_t n_res, const double *gc,
                        const double *gs, int64_t n_modes, double *a, double *b, double *rbar,
                        double *centre) {
    scratch s;
    int code;
    if (!scratch_alloc(&s, n, n_res, n_modes)) {
        scratch_free(&s);
        return -1;
    }
    validated v = validate(points, n, 1, s.x, s.y);
    code = v.code;
    centre[0] = centre[1] = NAN;
    if (code == OK) {
        resample_radius(s.x, s.y, v.m, v.mo.bx, v.mo.by, v.s, n_res, &s);
        memcpy(rbar, s.rbar, n_res * sizeof(double));
        dft(rbar, n_res, gc, gs, n_modes, a, b);
        centre[0] = v.mo.bx + v.x0;
        centre[1] = v.mo.by + v.y0;
    }
    scratch_free(&s);
    return code;
}

/* |shoelace area| of packed contours i0 .. i1 - 1 (int64 points) */
void rtdc_areas_range(const int64_t *points, const int64_t *offsets, int64_t i0, int64_t i1,
                      double *out) {
    for (int64_t i = i0; i < i1; i++) {
        int64_t lo = offsets[i], hi = offsets[i + 1];
        double a = 0.0;
        if (hi - lo >= 3) {
            double x0 = (double)points[2 * lo], y0 = (double)points[2 * lo + 1];
            for (int64_t p = lo; p < hi; p++) {
                int64_t q = p + 1 < hi ? p + 1 : lo;
                a += ((double)points[2 * p] - x0) * ((double)points[2 * q + 1] - y0)
                     - ((double)points[2 * q] - x0) * ((double)points[2 * p + 1] - y0);
            }
        }
        out[i] = fabs(a) / 2;
    }
}

/* Bounding boxes (row0, row1, col0, col1; half-open; -1 when empty) of masks i0 .. i1 - 1 */
int rtdc_mask_bboxes_range(const uint8_t *masks, int64_t h, int64_t w, int64_t i0, int64_t i1,
                           int64_t *box) {
    uint8_t *cols = malloc(w > 0 ? w : 1);
    if (!cols) return -1;
    for (int64_t i = i0; i < i1; i++) {
        const uint8_t *mk = masks + i * h * w;
        int64_t r0 = -1, r1 = -1;
        memset(cols, 0, w);
        for (int64_t r = 0; r < h; r++) {
            const uint8_t *row = mk + r * w;
            uint8_t acc = 0;
            for (int64_t c = 0; c < w; c++) acc |= row[c];
            if (acc) {
                if (r0 < 0) r0 = r;
                r1 = r + 1;
                for (int64_t c = 0; c < w; c++) cols[c] |= row[c];
            }
        }
        int64_t *b = box + 4 * i;
        b[0] = b[1] = b[2] = b[3] = -1;
        if (r0 >= 0) {
            int64_t c0 = 0, c1 = w;
            while (cols[c0] == 0) c0++;
            while (cols[c1 - 1] == 0) c1--;
            b[0] = r0;
            b[1] = r1;
            b[2] = c0;
            b[3] = c1;
        }
    }
    free(cols);
    return 0;
}

/* Copy the boxes of masks i0 .. i1 - 1 into the canvas at (row_start[i] + 1, 1) as 0/1 */
void rtdc_pack_crops_range(const uint8_t *masks, int64_t h, int64_t w, const int64_t *box,
                           const int64_t *row_start, uint8_t *canvas, int64_t cw, int64_t i0,
                           int64_t i1) {
    for (int64_t i = i0; i < i1; i++) {
        int64_t r0 = box[4 * i], r1 = box[4 * i + 1], c0 = box[4 * i + 2], c1 = box[4 * i + 3];
        if (r0 < 0) continue;
        int64_t base = row_start[i] + 1;
        for (int64_t r = r0; r < r1; r++) {
            const uint8_t *src = masks + i * h * w + r * w;
            uint8_t *dst = canvas + (base + r - r0) * cw + 1;
            for (int64_t c = c0; c < c1; c++) dst[c - c0] = src[c] ? 1 : 0;
        }
    }
}

/* Contours of masks i0 .. i1 - 1 out of the traced canvas: mask i's chosen contour starts at
 * point start[i] of allpts and goes to points[offsets[i]:offsets[i + 1]], shifted back from
 * the canvas (row_start[i] + 1, 1) to the mask's box (box[i, 0], box[i, 2]). */
void rtdc_gather_range(const int64_t *allpts, const int64_t *start, const int64_t *offsets,
                       const int64_t *box, const int64_t *row_start, int64_t i0, int64_t i1,
                       int64_t *points) {
    for (int64_t i = i0; i < i1; i++) {
        int64_t lo = offsets[i], n = offsets[i + 1] - lo;
        if (n <= 0) continue;
        int64_t dx = box[4 * i + 2] - 1, dy = box[4 * i] - row_start[i] - 1;
        const int64_t *src = allpts + 2 * start[i];
        int64_t *dst = points + 2 * lo;
        for (int64_t k = 0; k < n; k++) {
            dst[2 * k] = src[2 * k] + dx;
            dst[2 * k + 1] = src[2 * k + 1] + dy;
        }
    }
}

/* ---- linear interpolation on a 2-D Delaunay triangulation ---------------------------
 * The point location of scipy.spatial.Delaunay.find_simplex (walk on the lifted
 * paraboloid, then a directed walk, brute force as the last resort) and the barycentric
 * sums of scipy.interpolate.LinearNDInterpolator, in the same order of operations, so the
 * same simplex and bit-identical values; `start` carries over from point to point. */
typedef struct {
    int64_t nsimplex;
    const double *transform;  /* (nsimplex, 3, 2) */
    const int32_t *neighbors; /* (nsimplex, 3) */
    const double *equations;  /* (nsimplex, 4) */
    double pscale, pshift, min0, min1, max0, max1;
} tri2;

static inline void bary_single(const double *t, const double *x, double *c, int i) {
    if (i == 2) {
        c[2] = 1.0;
        c[2] -= c[0];
        c[2] -= c[1];
    } else {
        c[i] = 0;
        c[i] += t[2 * i] * (x[0] - t[4]);
        c[i] += t[2 * i + 1] * (x[1] - t[5]);
    }
}

static int bary_inside(const double *t, const double *x, double *c, double eps) {
    c[2] = 1.0;
    for (int i = 0; i < 2; i++) {
        c[i] = 0;
        c[i] += t[2 * i] * (x[0] - t[4]);
        c[i] += t[2 * i + 1] * (x[1] - t[5]);
        c[2] -= c[i];
        if (!(-eps <= c[i] && c[i] <= 1 + eps)) return 0;
    }
    return -eps <= c[2] && c[2] <= 1 + eps;
}

static int outside_box(const tri2 *d, const double *x, double eps) {
    return x[0] < d->min0 - eps || x[0] > d->max0 + eps || x[1] < d->min1 - eps
        || x[1] > d->max1 + eps;
}

static int64_t simplex_bruteforce(const tri2 *d, double *c, const double *x, double eps,
                                  double eps_broad) {
    if (outside_box(d, x, eps)) return -1;
    for (int64_t s = 0; s < d->nsimplex; s++) {
        const double *t = d->transform + 6 * s;
        if (t[0] == t[0]) {
            if (bary_inside(t, x, c, eps)) return s;
        } else {
            for (int k = 0; k < 3; k++) {
                int64_t nb = d->neighbors[3 * s + k];
                if (nb == -1) continue;
                const double *tn = d->transform + 6 * nb;
                if (tn[0] != tn[0]) continue;
                c[2] = 1.0;
                for (int i = 0; i < 2; i++) {
                    c[i] = 0;
                    c[i] += tn[2 * i] * (x[0] - tn[4]);
                    c[i] += tn[2 * i + 1] * (x[1] - tn[5]);
                    c[2] -= c[i];
                }
                int inside = 1;
                for (int m = 0; m < 3; m++) {
                    double lo = d->neighbors[3 * nb + m] == s ? -eps_broad : -eps;
                    if (!(lo <= c[m] && c[m] <= 1 + eps)) {
                        inside = 0;
                        break;
                    }
                }
                if (inside) return nb;
            }
        }
    }
    return -1;
}

static int64_t simplex_directed(const tri2 *d, double *c, const double *x, int64_t *start,
                                double eps, double eps_broad) {
    int64_t s = *start;
    if (s < 0 || s >= d->nsimplex) s = 0;
    int64_t cycles = 1 + d->nsimplex / 4, k;
    for (k = 0; k < cycles; k++) {
        if (s == -1) break;
        const double *t = d->transform + 6 * s;
        int inside = 1;
        for (int j = 0; j < 3; j++) {
            bary_single(t, x, c, j);
            if (c[j] < -eps) {
                int64_t m = d->neighbors[3 * s + j];
                if (m == -1) {
                    *start = s;
                    return -1;
                }
                s = m;
                inside = -1;
                break;
            } else if (c[j] <= 1 + eps) {
                /* inside along this coordinate */
            } else {
                inside = 0;
            }
        }
        if (inside == -1) continue;
        if (inside == 0) s = simplex_bruteforce(d, c, x, eps, eps_broad);
        break;
    }
    if (k == cycles) s = simplex_bruteforce(d, c, x, eps, eps_broad);
    *start = s;
    return s;
}

static inline double distplane(const tri2 *d, int64_t s, const double *z) {
    const double *e = d->equations + 4 * s;
    double dist = e[3];
    for (int k = 0; k < 3; k++) dist += e[k] * z[k];
    return dist;
}

static int64_t find_simplex(const tri2 *d, double *c, const double *x, int64_t *start,
                            double eps, double eps_broad) {
    if (outside_box(d, x, eps) || d->nsimplex <= 0) return -1;
    int64_t s = *start;
    if (s < 0 || s >= d->nsimplex) s = 0;
    double z[3];
    z[2] = 0;
    for (int i = 0; i < 2; i++) {
        z[i] = x[i];
        z[2] += pow(x[i], 2.0);
    }
    z[2] *= d->pscale;
    z[2] += d->pshift;
    double best = distplane(d, s, z);
    int changed = 1;
    while (changed) {
        if (best > 0) break;
        changed = 0;
        for (int k = 0; k < 3; k++) {
            int64_t nb = d->neighbors[3 * s + k];
            if (nb == -1) continue;
            double dist = distplane(d, nb, z);
            if (dist > best + eps * (1 + fabs(best))) {
                s = nb;
                best = dist;
                changed = 1;
            }
        }
    }
    *start = s;
    return simplex_directed(d, c, x, start, eps, eps_broad);
}

/* For n query points (xy, (n, 2)): the simplex (or -1) and, with values given, the linear
 * interpolation (NaN outside). bounds: min0, min1, max0, max1; paraboloid: scale, shift. */
void rtdc_tri_locate(int64_t n, const double *xy, int64_t nsimplex, const double *transform,
                     const int32_t *neighbors, const double *equations,
                     const int32_t *simplices, const double *paraboloid, const double *bounds,
                     const double *values, int64_t *simplex, double *out) {
    tri2 d = {nsimplex, transform, neighbors, equations, paraboloid[0], paraboloid[1],
              bounds[0], bounds[1], bounds[2], bounds[3]};
    const double eps = 100 * 2.220446049250313e-16, eps_broad = sqrt(2.220446049250313e-16);
    int64_t start = 0;
    double c[3];
    for (int64_t i = 0; i < n; i++) {
        int64_t s = find_simplex(&d, c, xy + 2 * i, &start, eps, eps_broad);
        simplex[i] = s;
        if (!values) continue;
        if (s < 0) {
            out[i] = NAN;
            continue;
        }
        double v = 0;
        for (int j = 0; j < 3; j++) v = v + c[j] * values[simplices[3 * s + j]];
        out[i] = v;
    }
}
