"""Kelvin–Voigt relaxation fits and the apparent cell viscosity (seed §3.5).

After the channel inlet the shear stress on a cell is roughly constant, and a
Kelvin–Voigt solid under a step stress relaxes as

    ε(t) = ε1 + ε2·exp(−t/τ),            τ = η_c / E           (seed §3.5)

with ε1 + ε2 the strain at t = 0 (the inlet), ε1 the stationary strain and τ
the viscoelastic relaxation time. Fitting a strain measure of a tracked cell
gives the apparent relaxation time τ_a; with the apparent Young's modulus E_a
from the stationary shape (:mod:`rtdc_analysis.emodulus`) the apparent
viscosity is η_a = E_a·τ_a. The seed corrects it by a linear regression on the
cell radius and modulus (:func:`corrected_viscosity`, refit with
:func:`fit_correction`).

Strain measures (seed §3.4.2, §3.5): the squared inertia ratio I² =
``inert_ratio_raw``² (recommended), ``deform_even``, ``deform_odd`` and the
deformation ``deform``, which is *not* monotonic after the inlet (Fig. 3.8) and
triggers a :class:`StrainMeasureWarning`. The default fit window is
x ∈ [50, 300] µm after the inlet (x = 0 at the inlet), excluding the inlet
transient as the seed does.

Two fitters give the same τ:

- :func:`fit_kelvin_voigt` -- the reference: lmfit ``Model`` with bounds and
  data-based starting values, standard errors from the covariance and a
  profile-likelihood (or bootstrap) confidence interval for τ.
- :func:`fit_kelvin_voigt_batch` -- thousands of curves at once by variable
  projection: for fixed τ the model is linear in (ε1, ε2), so the residual sum
  of squares RSS(τ) is a 1-D function minimised for all curves together
  (grid scan, then golden-section search in log τ), with the same covariance
  and profile interval computed in closed form.

τ is identifiable only for about 2·Δt ≲ τ ≲ T/2 (Δt sample interval, T fit
window): shorter, the curve is a step and τ has no support; longer, the curve
is a straight line and τ, ε1 are collinear. ``identified`` is False there, or
when the profile interval of τ is open (the data cannot bound τ at all); the
``reason`` says which.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Sequence

import numpy as np

from rtdc_analysis.errors import InputError

__all__ = [
    "STRAIN_MEASURES",
    "StrainMeasureWarning",
    "NegativeViscosityWarning",
    "KelvinVoigtFit",
    "ViscosityCorrection",
    "PAPER_CORRECTION",
    "kelvin_voigt",
    "strain_measure",
    "time_from_position",
    "fit_kelvin_voigt",
    "fit_kelvin_voigt_batch",
    "tau_profile",
    "apparent_viscosity",
    "corrected_viscosity",
    "fit_correction",
    "fit_relaxation_curve",
    "fit_tracks",
    "analyse_tracks",
]

#: strain measure name -> (columns it needs, description)
STRAIN_MEASURES = {
    "inert_ratio_sq": (("inert_ratio_raw",), "squared inertia ratio I² (seed Eq. 3.19)"),
    "deform_even": (("deform_even",), "deformation of the even-mode Fourier contour"),
    "deform_odd": (("deform_odd",), "deformation of the odd-mode Fourier contour"),
    "deform": (("deform",), "deformation D (Eq. 3.18); not monotonic after the inlet"),
}
_MEASURE_ALIASES = {"I2": "inert_ratio_sq", "i2": "inert_ratio_sq",
                    "inert_ratio_raw_sq": "inert_ratio_sq"}

#: identifiability range of τ in units of the sample interval / the window
TAU_MIN_SAMPLE_INTERVALS = 2.0
TAU_MAX_WINDOW_FRACTION = 0.5
#: search range of τ for the fits, in the same units (wider than identifiable)
_SEARCH_MIN_SAMPLE_INTERVALS = 0.05
_SEARCH_MAX_WINDOWS = 20.0
#: range searched for the profile-interval ends
_CI_MIN_SAMPLE_INTERVALS = 1e-3
_CI_MAX_WINDOWS = 1e3
_GRID_POINTS = 32
_GOLDEN_TOL = 1e-3
_NEWTON_STEPS = 30
_LOG_TAU_TOL = 1e-12
_MIN_POINTS = 5
_PHI = (math.sqrt(5.0) - 1.0) / 2.0


class StrainMeasureWarning(UserWarning):
    """The chosen strain measure is ill-suited for relaxation fits."""


class NegativeViscosityWarning(UserWarning):
    """The regression-corrected viscosity is negative (seed: seen at E = 3 kPa)."""


def kelvin_voigt(t, eps1, eps2, tau):
    """Kelvin–Voigt creep ε(t) = ε1 + ε2·exp(−t/τ) (seed §3.5); t and τ in s."""
    return eps1 + eps2 * np.exp(-np.asarray(t, dtype=float) / tau)


def _kelvin_voigt_shifted(t, eps1, eps2_ref, tau, t_ref):
    # the same curve written about the first sample: well conditioned for any t_ref/τ
    return eps1 + eps2_ref * np.exp(-(t - t_ref) / tau)


def _kelvin_voigt_shifted_jacobian(params, data, weights, t=None, **_):
    """d(residual)/d(ε1, ε2_ref, τ) for lmfit's ``Dfun``; residual = (data − model)·w.

    An analytic Jacobian lets Levenberg–Marquardt converge to the least-squares
    optimum; forward differences leave τ off by up to ~1e-5 relative.
    """
    v = params.valuesdict()
    tt = t - v["t_ref"]
    g = np.exp(-tt / v["tau"])
    jac = -np.column_stack([np.ones_like(g), g, v["eps2_ref"] * g * tt / v["tau"] ** 2])
    if weights is not None:
        jac *= np.asarray(weights, dtype=float)[:, None]
    return jac


def strain_measure(events, measure: str = "inert_ratio_sq") -> np.ndarray:
    """The strain ε of each event for a relaxation fit.

    ``events`` is a DataFrame or a mapping of columns; ``measure`` one of
    :data:`STRAIN_MEASURES` ("inert_ratio_sq" = ``inert_ratio_raw``², alias "I2").
    ``deform`` warns: it has a local minimum after the inlet (seed Fig. 3.8).
    """
    measure = _MEASURE_ALIASES.get(measure, measure)
    if measure not in STRAIN_MEASURES:
        raise InputError(f"unknown strain measure {measure!r}; choose one of "
                         f"{sorted(STRAIN_MEASURES)}")
    column = STRAIN_MEASURES[measure][0][0]
    try:
        values = np.asarray(events[column], dtype=float)
    except KeyError:
        raise InputError(f"strain measure {measure!r} needs the column {column!r}") from None
    if measure == "deform":
        warnings.warn("the deformation D is not monotonic after the channel inlet (seed "
                      "Fig. 3.8): a Kelvin–Voigt fit of D is biased; prefer "
                      "'inert_ratio_sq' (I²)", StrainMeasureWarning, stacklevel=2)
    return values**2 if measure == "inert_ratio_sq" else values


def time_from_position(pos_x_um, velocity_m_s, inlet_x_um: float = 0.0) -> np.ndarray:
    """Time [s] since the inlet of a cell moving at constant speed: (x − x_inlet)/v.

    For simulated curves given over the channel position ``pos_x_um`` [µm];
    ``velocity_m_s`` [m/s] is the cell velocity in the channel.
    """
    velocity_m_s = float(velocity_m_s)
    if not velocity_m_s > 0:
        raise InputError(f"velocity_m_s must be positive, got {velocity_m_s}")
    return (np.asarray(pos_x_um, dtype=float) - inlet_x_um) * 1e-6 / velocity_m_s


# --------------------------------------------------------------------------
# variable projection core (vectorised over curves)

@dataclasses.dataclass
class _Packed:
    """Curves padded to a common length; weight 0 marks padding."""

    tt: np.ndarray      # (m, L) time since the curve's first sample [s]
    y: np.ndarray       # (m, L)
    w: np.ndarray       # (m, L) squared weights (0 = no sample)
    t_ref: np.ndarray   # (m,) time of the first sample [s]
    n: np.ndarray       # (m,) number of samples
    dt: np.ndarray      # (m,) median sample interval [s]
    window: np.ndarray  # (m,) tt of the last sample [s]
    reason: list        # why a curve cannot be fitted ("" if it can)

    def __post_init__(self):
        # τ-independent sums of the variable projection, computed once
        with np.errstate(invalid="ignore", divide="ignore"):
            self.sw = self.w.sum(-1)
            y_mean = (self.w * self.y).sum(-1) / self.sw
            self.yc = np.where(self.w > 0, self.y - y_mean[:, None], 0.0)
        self.wyc = self.w * self.yc
        self.syy = (self.wyc * self.yc).sum(-1)


def _pack(ts: Sequence, ys: Sequence, ws: Sequence | None) -> _Packed:
    m = len(ts)
    if len(ys) != m or (ws is not None and len(ws) != m):
        raise InputError("t_s, strain (and weights) must hold the same number of curves")
    t_list = [np.asarray(t, dtype=float).ravel() for t in ts]
    y_list = [np.asarray(y, dtype=float).ravel() for y in ys]
    sizes = np.array([t.size for t in t_list], dtype=np.int64)
    if ws is None:
        w_list = None
    else:
        w_list = [np.ones(sizes[i]) if w is None else np.asarray(w, dtype=float).ravel()
                  for i, w in enumerate(ws)]
    for i in range(m):
        if y_list[i].size != sizes[i] or (w_list is not None and w_list[i].size != sizes[i]):
            raise InputError(f"curve {i}: t_s, strain and weights differ in length")
    # all curves as one flat array, sorted by (curve, time): no per-curve loop
    curve = np.repeat(np.arange(m), sizes)
    t = np.concatenate(t_list) if m else np.zeros(0)
    y = np.concatenate(y_list) if m else np.zeros(0)
    w = np.concatenate(w_list) if (m and w_list is not None) else np.ones(t.size)
    keep = np.isfinite(t) & np.isfinite(y) & np.isfinite(w) & (w > 0)
    curve, t, y, w = curve[keep], t[keep], y[keep], w[keep]
    order = np.lexsort((t, curve))
    curve, t, y, w = curve[order], t[order], y[order], w[order]
    n = np.bincount(curve, minlength=m).astype(int)
    first = np.concatenate([[0], np.cumsum(n)[:-1]]) if m else np.zeros(0, dtype=int)
    col = np.arange(t.size) - np.repeat(first, n)
    length = max(int(n.max()) if m else 0, 1)
    tt = np.zeros((m, length))
    yy = np.zeros((m, length))
    ww = np.zeros((m, length))
    t_ref = np.full(m, np.nan)
    has = n > 0
    t_ref[has] = t[first[has]]
    tt[curve, col] = t - t_ref[curve]
    yy[curve, col] = y
    ww[curve, col] = w**2
    valid = np.arange(length)[None, :] < n[:, None]
    steps = np.where(valid[:, 1:], np.diff(tt, axis=1), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows of short curves
        dt = np.nanmedian(steps, axis=1) if length > 1 else np.full(m, np.nan)
    window = np.where(has, tt[np.arange(m), np.maximum(n - 1, 0)], np.nan)
    repeated = np.any(steps <= 0, axis=1)
    reason = [""] * m
    for i in np.flatnonzero((n < _MIN_POINTS) | repeated):
        reason[i] = (f"only {n[i]} usable samples (need ≥ {_MIN_POINTS})" if n[i] < _MIN_POINTS
                     else "repeated time stamps")
    bad = (n < _MIN_POINTS) | repeated
    # unusable curves keep zero weight so that they cannot disturb vectorised sums
    ww[bad] = 0.0
    tt[bad] = 0.0
    yy[bad] = 0.0
    for arr in (t_ref, dt, window):
        arr[bad] = np.nan
    return _Packed(tt, yy, ww, t_ref, n, dt, window, reason)


def _linear_part(tt, y, w, tau):
    """Least-squares (ε1, ε2_ref) and RSS for fixed τ; τ broadcasts over leading axes.

    tt, y, w have shape (m, L); tau shape (m,) or (m, K). Centred sums keep the
    2×2 solve well conditioned for τ ≫ T (nearly constant basis).
    """
    extra = tau.ndim - 1
    tt_, y_, w_ = (a.reshape(a.shape[:1] + (1,) * extra + a.shape[1:]) for a in (tt, y, w))
    with np.errstate(over="ignore", under="ignore", divide="ignore", invalid="ignore"):
        g = np.exp(-tt_ / tau[..., None])
        sw = w_.sum(-1)
        g_mean = (w_ * g).sum(-1) / sw
        y_mean = (w_ * y_).sum(-1) / sw
        gc = g - g_mean[..., None]
        yc = y_ - y_mean[..., None]
        sgg = (w_ * gc * gc).sum(-1)
        b = (w_ * gc * yc).sum(-1) / sgg
        a = y_mean - b * g_mean
        r = yc - b[..., None] * gc
        rss = (w_ * r * r).sum(-1)
    return a, b, np.where(np.isfinite(rss), rss, np.inf), g


def _rss(p: _Packed, tau):
    """RSS of the best (ε1, ε2) at fixed τ from running sums (few passes over the data).

    RSS = Σw·yc² − (Σw·gc·yc)²/Σw·gc², with yc, gc centred by their weighted
    means; y is centred once, so only Σw·gc² can lose digits (for τ ≫ T).
    """
    extra = tau.ndim - 1

    def lift(a):
        return a.reshape(a.shape[:1] + (1,) * extra + a.shape[1:])

    tt, w, wyc = lift(p.tt), lift(p.w), lift(p.wyc)
    sw, syy = lift(p.sw), lift(p.syy)
    with np.errstate(over="ignore", under="ignore", divide="ignore", invalid="ignore"):
        g = np.exp(-tt / tau[..., None])
        wg = w * g
        sg = wg.sum(-1)
        sgg = (wg * g).sum(-1) - sg * sg / sw
        sgy = (wyc * g).sum(-1)
        rss = syy - sgy * sgy / sgg
    return np.where(np.isfinite(rss), np.maximum(rss, 0.0), np.inf)


def _gauss_newton_log_tau(p: _Packed, tau):
    """Gauss–Newton step in log τ of the variable-projection problem (Kaufman).

    The Jacobian of the projected residual with respect to τ is ε2·P⊥(∂g/∂τ);
    its gradient is exact, so the fixed point is the least-squares optimum.
    """
    with np.errstate(over="ignore", under="ignore", divide="ignore", invalid="ignore"):
        g = np.exp(-p.tt / tau[:, None])
        h = g * p.tt / tau[:, None] ** 2
        gc = g - ((p.w * g).sum(-1) / p.sw)[:, None]
        hc = h - ((p.w * h).sum(-1) / p.sw)[:, None]
        sgg = (p.w * gc * gc).sum(-1)
        b = (p.wyc * gc).sum(-1) / sgg
        r = p.yc - b[:, None] * gc
        hp = hc - ((p.w * hc * gc).sum(-1) / sgg)[:, None] * gc
        jac = b[:, None] * hp
        step = (p.w * jac * r).sum(-1) / (p.w * jac * jac).sum(-1)
    return np.where(np.isfinite(step), step / tau, 0.0)


def _log_tau_bounds(p: _Packed, lo_intervals, hi_windows):
    return np.log(p.dt * lo_intervals), np.log(p.window * hi_windows)


def _minimise_log_tau(p: _Packed, ok: np.ndarray):
    """Global minimiser of RSS(log τ) per curve.

    A log grid locates the global minimum, a short golden-section search
    narrows it, Gauss–Newton steps (accepted only when RSS does not rise)
    converge to the optimum.
    """
    m = p.n.size
    u = np.full(m, np.nan)
    at_bound = np.zeros(m, dtype=bool)
    if not ok.any():
        return u, at_bound
    sub = _subset(p, ok)
    lo, hi = _log_tau_bounds(sub, _SEARCH_MIN_SAMPLE_INTERVALS, _SEARCH_MAX_WINDOWS)
    frac = np.linspace(0.0, 1.0, _GRID_POINTS)
    grid = lo[:, None] + (hi - lo)[:, None] * frac[None, :]
    rss = _rss(sub, np.exp(grid))
    k = np.argmin(rss, axis=1)
    rows = np.arange(k.size)
    a = grid[rows, np.maximum(k - 1, 0)]
    c = grid[rows, np.minimum(k + 1, _GRID_POINTS - 1)]
    x1 = c - _PHI * (c - a)
    x2 = a + _PHI * (c - a)
    f1 = _rss(sub, np.exp(x1))
    f2 = _rss(sub, np.exp(x2))
    while np.max(c - a) > _GOLDEN_TOL:
        left = f1 < f2  # minimum in [a, x2]
        c = np.where(left, x2, c)
        a = np.where(left, a, x1)
        x_new = np.where(left, c - _PHI * (c - a), a + _PHI * (c - a))
        f_new = _rss(sub, np.exp(x_new))
        x2, f2, x1, f1 = (np.where(left, x1, x_new), np.where(left, f1, f_new),
                          np.where(left, x_new, x2), np.where(left, f_new, f2))
    best = f1 < f2
    u_sub = np.where(best, x1, x2)
    f_sub = np.where(best, f1, f2)
    # RSS differences below this are rounding noise of the running sums
    noise = 1e-13 * sub.syy + 1e-300
    damping = np.ones_like(u_sub)
    for _ in range(_NEWTON_STEPS):
        step = damping * _gauss_newton_log_tau(sub, np.exp(u_sub))
        trial = np.clip(u_sub + step, lo, hi)
        f_trial = _rss(sub, np.exp(trial))
        accept = f_trial <= f_sub + noise
        u_sub = np.where(accept, trial, u_sub)
        f_sub = np.where(accept, np.minimum(f_trial, f_sub), f_sub)
        damping = np.where(accept, 1.0, 0.25 * damping)
        if np.max(np.abs(np.where(accept, step, 0.0))) < _LOG_TAU_TOL:
            break
    u[ok] = u_sub
    at_bound[ok] = (k == 0) | (k == _GRID_POINTS - 1)
    return u, at_bound


def _subset(p: _Packed, mask: np.ndarray) -> _Packed:
    idx = np.flatnonzero(mask)
    return _Packed(p.tt[idx], p.y[idx], p.w[idx], p.t_ref[idx], p.n[idx], p.dt[idx],
                   p.window[idx], [p.reason[i] for i in idx])


def _rss_threshold(rss_min, n, confidence, sigma_known):
    from scipy import stats

    if sigma_known:
        return rss_min + stats.chi2.ppf(confidence, 1)
    dof = np.maximum(n - 3, 1)
    return rss_min * (1.0 + stats.f.ppf(confidence, 1, dof) / dof)


def _profile_interval(p: _Packed, u_hat, rss_min, confidence, sigma_known):
    """Ends of the profile-likelihood interval of τ (0 / inf when open).

    The crossing RSS(τ) = threshold between the optimum and a far limit: a few
    bisection steps, then the Illinois variant of regula falsi.
    """
    thr = _rss_threshold(rss_min, p.n, confidence, sigma_known)
    lo_lim, hi_lim = _log_tau_bounds(p, _CI_MIN_SAMPLE_INTERVALS, _CI_MAX_WINDOWS)
    ends = []
    for limit in (lo_lim, hi_lim):
        f_out = _rss(p, np.exp(limit)) - thr
        closed = f_out > 0
        x_in, f_in = u_hat.copy(), np.minimum(_rss(p, np.exp(u_hat)) - thr, -1e-300)
        x_out = limit.copy()
        for _ in range(8):
            mid = 0.5 * (x_in + x_out)
            f_mid = _rss(p, np.exp(mid)) - thr
            above = f_mid > 0
            x_out, f_out = np.where(above, mid, x_out), np.where(above, f_mid, f_out)
            x_in, f_in = np.where(above, x_in, mid), np.where(above, f_in, f_mid)
        for _ in range(40):
            with np.errstate(invalid="ignore", divide="ignore"):
                x = x_out - f_out * (x_out - x_in) / (f_out - f_in)
            # open intervals have no sign change: keep them inside their bracket
            x = np.clip(np.where(np.isfinite(x), x, 0.5 * (x_in + x_out)),
                        np.minimum(x_in, x_out), np.maximum(x_in, x_out))
            f_x = _rss(p, np.exp(x)) - thr
            above = f_x > 0
            # Illinois: halve the value kept at the end that did not move
            f_in = np.where(above, f_in * 0.5, f_x)
            x_in = np.where(above, x_in, x)
            f_out = np.where(above, f_x, f_out * 0.5)
            x_out = np.where(above, x, x_out)
            if np.max(np.where(closed, np.abs(x_out - x_in), 0.0)) < 1e-8:
                break
        crossing = np.exp(0.5 * (x_in + x_out))
        ends.append(np.where(closed, crossing, 0.0 if limit is lo_lim else np.inf))
    return ends[0], ends[1]


def _covariance(p: _Packed, eps1, eps2_ref, tau, rss, scale_covar):
    """Covariance of (ε1, ε2_ref, τ) from the Jacobian at the optimum (as lmfit)."""
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        g = np.exp(-p.tt / tau[:, None])
        jac = np.stack([np.ones_like(g), g, eps2_ref[:, None] * g * p.tt / tau[:, None]**2],
                       axis=-1)
        jtj = np.einsum("mli,ml,mlj->mij", jac, p.w, jac)
    cov = np.full_like(jtj, np.nan)
    good = np.all(np.isfinite(jtj), axis=(1, 2))
    if good.any():
        det = np.linalg.det(jtj[good])
        inv = np.full_like(jtj[good], np.nan)
        nonsingular = np.abs(det) > 0
        if nonsingular.any():
            inv[nonsingular] = np.linalg.inv(jtj[good][nonsingular])
        cov[good] = inv
    if scale_covar:
        cov *= (rss / np.maximum(p.n - 3, 1))[:, None, None]
    return cov


def _eps2_at_zero(eps2_ref, tau, t_ref, cov):
    """ε2 at t = 0 of the caller's clock and its standard error (delta method)."""
    with np.errstate(over="ignore", invalid="ignore"):
        growth = np.exp(t_ref / tau)
        eps2 = eps2_ref * growth
        grad = np.stack([np.zeros_like(tau), growth, -eps2 * t_ref / tau**2], axis=-1)
        var = np.einsum("mi,mij,mj->m", grad, cov, grad)
    return eps2, np.sqrt(np.where(var >= 0, var, np.nan))


def _identifiability(tau, tau_ci, dt, window, at_bound, stderr, base_reason,
                     eps=(0.0, 0.0), t_ref=0.0):
    reasons = []
    if base_reason:
        return False, base_reason
    if not np.isfinite(tau):
        return False, "fit failed"
    eps1, eps2 = eps
    if not (np.isfinite(eps1) and np.isfinite(eps2)):
        reasons.append(f"ε1 = {eps1:.3g}, ε2 = {eps2:.3g} at t = 0: not finite — the first "
                       f"sample is at t = {t_ref:.3g} s = {t_ref / tau:.3g} τ after the clock's "
                       "origin; give times since the inlet")
    if at_bound:
        reasons.append("τ at the edge of the search range")
    if tau < TAU_MIN_SAMPLE_INTERVALS * dt:
        reasons.append(f"τ = {tau:.3g} s is shorter than {TAU_MIN_SAMPLE_INTERVALS:g} sample "
                       f"intervals ({TAU_MIN_SAMPLE_INTERVALS * dt:.3g} s)")
    if tau > TAU_MAX_WINDOW_FRACTION * window:
        reasons.append(f"τ = {tau:.3g} s is longer than {TAU_MAX_WINDOW_FRACTION:g} of the "
                       f"fit window ({TAU_MAX_WINDOW_FRACTION * window:.3g} s): τ and ε1 "
                       "are degenerate")
    lo, hi = tau_ci
    if not (lo > 0 and np.isfinite(hi)):
        reasons.append("the confidence interval of τ is open (the data do not bound τ)")
    if not np.isfinite(stderr):
        reasons.append("no standard error (singular covariance)")
    return (not reasons), "; ".join(reasons)


# --------------------------------------------------------------------------
# public fits

@dataclasses.dataclass(frozen=True)
class KelvinVoigtFit:
    """Result of a Kelvin–Voigt fit ε(t) = ε1 + ε2·exp(−t/τ) (seed §3.5).

    ``eps2`` is the amplitude at t = 0 of the given clock (the inlet for
    tracks), so ε1 + ε2 is the strain there. ``tau_ci_s`` is the
    ``confidence`` interval of τ (profile likelihood or bootstrap); an end of
    0 or inf means the data do not bound τ on that side. ``identified`` is
    False when τ cannot be told from the data (see the module docstring);
    ``reason`` says why. ``result`` is the lmfit ``ModelResult`` (None for the
    batch fitter and for curves that could not be fitted).
    """

    tau_s: float
    tau_stderr_s: float
    eps1: float
    eps1_stderr: float
    eps2: float
    eps2_stderr: float
    tau_ci_s: tuple
    identified: bool
    reason: str
    corr_tau_eps1: float
    rss: float
    n_points: int
    sample_interval_s: float
    window_s: float
    t_ref_s: float
    confidence: float = 0.95
    ci_method: str = "profile"
    method: str = "lmfit"
    result: object = dataclasses.field(default=None, repr=False, compare=False)

    def predict(self, t_s) -> np.ndarray:
        """The fitted curve at times ``t_s`` [s] (the clock of the fit)."""
        return _kelvin_voigt_shifted(np.asarray(t_s, dtype=float), self.eps1,
                                     self.eps2 * math.exp(-self.t_ref_s / self.tau_s),
                                     self.tau_s, self.t_ref_s)

    def apparent_viscosity(self, emodulus_pa, emodulus_stderr_pa=0.0):
        """η_a = E_a·τ_a [Pa s] and its standard error (see :func:`apparent_viscosity`)."""
        return apparent_viscosity(emodulus_pa, self.tau_s, emodulus_stderr_pa,
                                  self.tau_stderr_s)

    def as_dict(self) -> dict:
        """Scalar fields as a flat dict (one table row)."""
        row = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ("result", "tau_ci_s")}
        row["tau_ci_low_s"], row["tau_ci_high_s"] = self.tau_ci_s
        return row


def _failed_fit(reason, n, dt, window, t_ref, confidence, ci_method, method):
    nan = float("nan")
    return KelvinVoigtFit(nan, nan, nan, nan, nan, nan, (nan, nan), False, reason, nan, nan,
                          int(n), float(dt), float(window), float(t_ref), confidence,
                          ci_method, method, None)


def fit_kelvin_voigt(t_s, strain, weights=None, *, confidence: float = 0.95,
                     ci: str = "profile", n_bootstrap: int = 400, random_state=None,
                     scale_covar: bool | None = None) -> KelvinVoigtFit:
    """Fit ε(t) = ε1 + ε2·exp(−t/τ) to one strain curve with lmfit (seed §3.5).

    Parameters
    ----------
    t_s, strain
        Sample times [s] (any origin; for tracks the time since the inlet) and
        the strain measure (e.g. I², see :func:`strain_measure`) of each
        sample. Non-finite samples are dropped; at least 5 are needed.
    weights
        Optional 1/σ per sample, σ the standard deviation of the strain. With
        weights the uncertainties take σ as known (lmfit ``scale_covar=False``);
        without, they are scaled by the residual scatter.
    confidence, ci
        Level and kind of the interval of τ: "profile" (profile likelihood,
        exact via variable projection, F-test threshold as lmfit's
        ``conf_interval``) or "bootstrap" (residual bootstrap, percentiles).
    scale_covar
        Override the rule above.

    Starting values come from the data: τ from a scan of RSS(τ) on a log grid
    between Δt/20 and 20·T, ε1 and ε2 from the linear least squares at that τ.
    Bounds: Δt/20 ≤ τ ≤ 20·T.
    """
    import lmfit

    if ci not in ("profile", "bootstrap"):
        raise InputError(f"ci must be 'profile' or 'bootstrap', got {ci!r}")
    if not 0 < confidence < 1:
        raise InputError(f"confidence must lie in (0, 1), got {confidence}")
    t_arr = np.asarray(t_s, dtype=float)
    y_arr = np.asarray(strain, dtype=float)
    if t_arr.ndim != 1 or y_arr.shape != t_arr.shape:
        raise InputError(f"t_s and strain must be 1-D of equal length, got {t_arr.shape} "
                         f"and {y_arr.shape}")
    w_arr = None if weights is None else np.asarray(weights, dtype=float)
    if w_arr is not None and w_arr.shape != t_arr.shape:
        raise InputError(f"weights must match t_s, got {w_arr.shape}")
    sigma_known = (w_arr is not None) if scale_covar is None else (not scale_covar)
    p = _pack([t_arr], [y_arr], None if w_arr is None else [w_arr])
    args = (p.n[0], p.dt[0], p.window[0], p.t_ref[0], confidence, ci, "lmfit")
    if p.reason[0]:
        return _failed_fit(p.reason[0], *args)

    u0, _ = _minimise_log_tau_grid_only(p)
    tau0 = float(np.exp(u0[0]))
    a0, b0, _, _ = _linear_part(p.tt, p.y, p.w, np.array([tau0]))
    n = int(p.n[0])
    t_fit, y_fit = p.tt[0, :n] + p.t_ref[0], p.y[0, :n]
    w_fit = np.sqrt(p.w[0, :n]) if w_arr is not None else None

    model = lmfit.Model(_kelvin_voigt_shifted, independent_vars=["t"])
    params = model.make_params()
    tau_lo = float(p.dt[0] * _SEARCH_MIN_SAMPLE_INTERVALS)
    tau_hi = float(p.window[0] * _SEARCH_MAX_WINDOWS)
    params["eps1"].set(value=float(a0[0]))
    params["eps2_ref"].set(value=float(b0[0]))
    params["tau"].set(value=tau0, min=tau_lo, max=tau_hi)
    params["t_ref"].set(value=float(p.t_ref[0]), vary=False)
    result = model.fit(y_fit, params, t=t_fit, weights=w_fit, scale_covar=not sigma_known,
                       max_nfev=2000, fit_kws={"Dfun": _kelvin_voigt_shifted_jacobian,
                                                 "ftol": 1e-12, "xtol": 1e-12})
    par = result.params
    tau = float(par["tau"].value)

    def stderr(name):
        value = par[name].stderr
        return float(value) if value is not None else float("nan")

    corr = par["tau"].correl.get("eps1", float("nan")) if par["tau"].correl else float("nan")
    # ε2 at t = 0 of the caller's clock, by the delta method on lmfit's covariance
    # (an lmfit expression parameter would do the same, at several times the cost)
    eps2_ref = np.array([float(par["eps2_ref"].value)])
    if result.covar is not None and list(result.var_names) == ["eps1", "eps2_ref", "tau"]:
        cov = np.asarray(result.covar, dtype=float)[None]
    else:
        cov = np.full((1, 3, 3), np.nan)
    eps2, eps2_se = _eps2_at_zero(eps2_ref, np.array([tau]), p.t_ref[:1], cov)
    rss_min = float(np.sum((result.residual) ** 2))
    at_bound = not (tau_lo * 1.000001 < tau < tau_hi / 1.000001)
    if ci == "profile":
        lo, hi = _profile_interval(p, np.array([math.log(tau)]), np.array([rss_min]),
                                   confidence, sigma_known)
        tau_ci = (float(lo[0]), float(hi[0]))
    else:
        tau_ci = _bootstrap_interval(t_fit, y_fit, w_fit, result.best_fit, confidence,
                                     n_bootstrap, random_state)
    identified, reason = _identifiability(tau, tau_ci, p.dt[0], p.window[0], at_bound,
                                          stderr("tau"), "",
                                          (float(par["eps1"].value), float(eps2[0])),
                                          float(p.t_ref[0]))
    if not result.success:
        identified, reason = False, "; ".join(filter(None, [reason, "lmfit: " + result.message]))
    return KelvinVoigtFit(
        tau_s=tau, tau_stderr_s=stderr("tau"), eps1=float(par["eps1"].value),
        eps1_stderr=stderr("eps1"), eps2=float(eps2[0]), eps2_stderr=float(eps2_se[0]),
        tau_ci_s=tau_ci, identified=identified, reason=reason, corr_tau_eps1=float(corr),
        rss=rss_min, n_points=n, sample_interval_s=float(p.dt[0]),
        window_s=float(p.window[0]), t_ref_s=float(p.t_ref[0]), confidence=confidence,
        ci_method=ci, method="lmfit", result=result)


def _minimise_log_tau_grid_only(p: _Packed):
    """Best grid point of RSS(log τ): the data-based starting value for lmfit."""
    lo, hi = _log_tau_bounds(p, _SEARCH_MIN_SAMPLE_INTERVALS, _SEARCH_MAX_WINDOWS)
    grid = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, _GRID_POINTS)[None, :]
    k = np.argmin(_rss(p, np.exp(grid)), axis=1)
    return grid[np.arange(k.size), k], (k == 0) | (k == _GRID_POINTS - 1)


def _bootstrap_interval(t, y, w, best_fit, confidence, n_bootstrap, random_state):
    """Percentile interval of τ from a residual bootstrap refitted with the batch path."""
    rng = np.random.default_rng(random_state)
    scale = np.ones_like(y) if w is None else w
    std_resid = (y - best_fit) * scale
    picks = rng.integers(0, y.size, size=(n_bootstrap, y.size))
    ys = best_fit[None, :] + std_resid[picks] / scale[None, :]
    taus = fit_kelvin_voigt_batch([t] * n_bootstrap, list(ys),
                                  None if w is None else [w] * n_bootstrap,
                                  ci=False)["tau_s"].to_numpy()
    taus = taus[np.isfinite(taus)]
    if taus.size < 0.9 * n_bootstrap:
        return (0.0, float("inf"))
    alpha = (1.0 - confidence) / 2.0
    return (float(np.quantile(taus, alpha)), float(np.quantile(taus, 1.0 - alpha)))


def fit_kelvin_voigt_batch(t_s, strain, weights=None, *, confidence: float = 0.95,
                           ci: bool = True, scale_covar: bool | None = None,
                           chunk_size: int = 2000):
    """Fit many strain curves at once by variable projection (the fast path).

    ``t_s``, ``strain`` (and optional ``weights`` = 1/σ) are sequences of 1-D
    arrays, one per curve (lengths may differ). Returns a pandas DataFrame,
    one row per curve, with the fields of :class:`KelvinVoigtFit` (without the
    lmfit result): ``tau_s``, ``tau_stderr_s``, ``eps1``, ``eps1_stderr``,
    ``eps2``, ``eps2_stderr``, ``tau_ci_low_s``, ``tau_ci_high_s``,
    ``identified``, ``reason``, ``corr_tau_eps1``, ``rss``, ``n_points``,
    ``sample_interval_s``, ``window_s``, ``t_ref_s``. τ equals the lmfit fit
    (:func:`fit_kelvin_voigt`) to its convergence tolerance; ``ci=False`` skips
    the profile interval (and its part of ``identified``).
    """
    import pandas as pd

    if isinstance(t_s, np.ndarray) and t_s.ndim == 2:
        t_s = list(t_s)
    if isinstance(strain, np.ndarray) and strain.ndim == 2:
        strain = list(strain)
    if isinstance(weights, np.ndarray) and weights.ndim == 2:
        weights = list(weights)
    m = len(t_s)
    sigma_known = (weights is not None) if scale_covar is None else (not scale_covar)
    frames = []
    for start in range(0, max(m, 1), chunk_size):
        stop = min(start + chunk_size, m)
        sl = slice(start, stop)
        p = _pack(t_s[sl], strain[sl], None if weights is None else weights[sl])
        frames.append(_batch_chunk(p, confidence, ci, sigma_known))
    columns = ["tau_s", "tau_stderr_s", "eps1", "eps1_stderr", "eps2", "eps2_stderr",
               "tau_ci_low_s", "tau_ci_high_s", "identified", "reason", "corr_tau_eps1",
               "rss", "n_points", "sample_interval_s", "window_s", "t_ref_s"]
    if m == 0:
        return pd.DataFrame(columns=columns)
    return pd.DataFrame(
        {c: np.concatenate([f[c] for f in frames]) for c in columns})[columns]


def _batch_chunk(p: _Packed, confidence, ci, sigma_known) -> dict:
    m = p.n.size
    ok = np.array([not r for r in p.reason])
    u, at_bound = _minimise_log_tau(p, ok)
    tau = np.exp(u)
    out = {k: np.full(m, np.nan) for k in (
        "tau_s", "tau_stderr_s", "eps1", "eps1_stderr", "eps2", "eps2_stderr",
        "tau_ci_low_s", "tau_ci_high_s", "corr_tau_eps1", "rss")}
    identified = np.zeros(m, dtype=bool)
    reason = list(p.reason)
    if ok.any():
        sub = _subset(p, ok)
        tau_ok = tau[ok]
        a, b, rss, _ = _linear_part(sub.tt, sub.y, sub.w, tau_ok)
        cov = _covariance(sub, a, b, tau_ok, rss, not sigma_known)
        eps2, eps2_se = _eps2_at_zero(b, tau_ok, sub.t_ref, cov)
        with np.errstate(invalid="ignore"):
            se = np.sqrt(np.where(np.diagonal(cov, axis1=1, axis2=2) >= 0,
                                  np.diagonal(cov, axis1=1, axis2=2), np.nan))
            corr = cov[:, 2, 0] / (se[:, 2] * se[:, 0])
        if ci:
            lo, hi = _profile_interval(sub, u[ok], rss, confidence, sigma_known)
        else:
            lo = np.full(tau_ok.size, np.nan)
            hi = np.full(tau_ok.size, np.nan)
        for key, val in (("tau_s", tau_ok), ("tau_stderr_s", se[:, 2]), ("eps1", a),
                         ("eps1_stderr", se[:, 0]), ("eps2", eps2), ("eps2_stderr", eps2_se),
                         ("tau_ci_low_s", lo), ("tau_ci_high_s", hi),
                         ("corr_tau_eps1", corr), ("rss", rss)):
            out[key][ok] = val
        for j, i in enumerate(np.flatnonzero(ok)):
            ci_pair = (lo[j], hi[j]) if ci else (1.0, 1.0)  # no interval: do not judge it
            identified[i], reason[i] = _identifiability(
                tau_ok[j], ci_pair, p.dt[i], p.window[i], at_bound[i], se[j, 2], "",
                (a[j], eps2[j]), p.t_ref[i])
    out["identified"] = identified
    out["reason"] = np.array(reason, dtype=object)
    out["n_points"] = p.n
    out["sample_interval_s"] = p.dt
    out["window_s"] = p.window
    out["t_ref_s"] = p.t_ref
    return out


def tau_profile(t_s, strain, tau_s, weights=None) -> np.ndarray:
    """Residual sum of squares of the best (ε1, ε2) for each fixed τ in ``tau_s``.

    The profile of τ by variable projection; its minimum is the fit.
    """
    p = _pack([t_s], [strain], None if weights is None else [weights])
    if p.reason[0]:
        raise InputError(p.reason[0])
    taus = np.asarray(tau_s, dtype=float)
    return _rss(p, taus.reshape(1, -1))[0].reshape(taus.shape)


# --------------------------------------------------------------------------
# viscosity

def apparent_viscosity(emodulus_pa, tau_s, emodulus_stderr_pa=0.0, tau_stderr_s=0.0):
    """Apparent viscosity η_a = E_a·τ_a [Pa s] and its standard error (seed §3.5).

    E_a (from the stationary shape) and τ_a (from the relaxation) come from
    independent data, so σ_η² = (τ·σ_E)² + (E·σ_τ)² to first order. Arrays
    broadcast; returns ``(eta_pa_s, eta_stderr_pa_s)``.
    """
    e = np.asarray(emodulus_pa, dtype=float)
    tau = np.asarray(tau_s, dtype=float)
    eta = e * tau
    stderr = np.hypot(tau * np.asarray(emodulus_stderr_pa, dtype=float),
                      e * np.asarray(tau_stderr_s, dtype=float))
    if eta.ndim == 0:
        return float(eta), float(stderr)
    return eta, stderr


@dataclasses.dataclass(frozen=True)
class ViscosityCorrection:
    """Linear correction η_corr = c_r·r + c_E·E + c_η·η_a + c_0 (seed §3.5).

    r in µm, E in Pa, η in Pa s. ``r2`` is the coefficient of determination of
    the regression that produced it, ``n_samples`` its number of rows.
    """

    coef_radius_per_um: float
    coef_emodulus_per_pa: float
    coef_eta_a: float
    intercept_pa_s: float
    r2: float = float("nan")
    n_samples: int = 0

    def __call__(self, eta_a_pa_s, radius_um, emodulus_pa):
        return (self.coef_radius_per_um * np.asarray(radius_um, dtype=float)
                + self.coef_emodulus_per_pa * np.asarray(emodulus_pa, dtype=float)
                + self.coef_eta_a * np.asarray(eta_a_pa_s, dtype=float)
                + self.intercept_pa_s)


#: the seed's regression, fitted on its simulated (r, E, η_a from I², η) rows, R² = 0.98
PAPER_CORRECTION = ViscosityCorrection(-5.49e-3, -1.82e-5, 1.12, -0.01, r2=0.98)


def corrected_viscosity(eta_a_pa_s, radius_um, emodulus_pa, *,
                        correction: ViscosityCorrection = PAPER_CORRECTION):
    """Regression-corrected apparent viscosity [Pa s] (seed §3.5).

    η_corr = −5.49e-3·r − 1.82e-5·E + 1.12·η_a − 0.01 with r in µm, E in Pa and
    η_a in Pa s (η_a from the I² fit), or another ``correction`` from
    :func:`fit_correction`. Warns (:class:`NegativeViscosityWarning`) when a
    result is negative: the linear model fails there (the seed sees it at
    E = 3 kPa); the negative values are returned, not clipped.
    """
    eta = correction(eta_a_pa_s, radius_um, emodulus_pa)
    n_neg = int(np.sum(eta < 0))
    if n_neg:
        warnings.warn(f"{n_neg} corrected viscosities are negative: the linear correction "
                      "is outside its range of validity there (seed §3.5)",
                      NegativeViscosityWarning, stacklevel=2)
    return float(eta) if np.ndim(eta) == 0 else eta


_CORRECTION_COLUMNS = {
    "radius_um": ("radius_um", "r", "radius"),
    "emodulus_pa": ("emodulus_pa", "E", "emodulus"),
    "eta_a_pa_s": ("eta_a_pa_s", "eta_a"),
    "eta_true_pa_s": ("eta_true_pa_s", "eta_true", "eta", "eta_c_pa_s"),
}


def fit_correction(table) -> ViscosityCorrection:
    """Refit the seed's linear viscosity correction with scikit-learn.

    ``table``: a DataFrame (or mapping of columns) of simulated cells with the
    radius ``radius_um`` [µm], Young's modulus ``emodulus_pa`` [Pa], apparent
    viscosity ``eta_a_pa_s`` and true viscosity ``eta_true_pa_s`` [Pa s]
    (short names r, E, eta_a, eta_true are accepted). Ordinary least squares of
    η_true on (r, E, η_a) with an intercept; returns the coefficients and R².
    """
    import pandas as pd
    from sklearn.linear_model import LinearRegression

    frame = pd.DataFrame(table)
    cols = {}
    for key, names in _CORRECTION_COLUMNS.items():
        found = [n for n in names if n in frame.columns]
        if not found:
            raise InputError(f"fit_correction needs a column {key!r} (or one of {names[1:]})")
        cols[key] = frame[found[0]].to_numpy(dtype=float)
    x = np.column_stack([cols["radius_um"], cols["emodulus_pa"], cols["eta_a_pa_s"]])
    y = cols["eta_true_pa_s"]
    good = np.all(np.isfinite(x), axis=1) & np.isfinite(y)
    if good.sum() < 5:
        raise InputError(f"fit_correction needs at least 5 complete rows, got {good.sum()}")
    reg = LinearRegression().fit(x[good], y[good])
    return ViscosityCorrection(float(reg.coef_[0]), float(reg.coef_[1]), float(reg.coef_[2]),
                               float(reg.intercept_), r2=float(reg.score(x[good], y[good])),
                               n_samples=int(good.sum()))


# --------------------------------------------------------------------------
# curves over the channel and tracks

def fit_relaxation_curve(pos_x_um, strain, *, velocity_m_s=None, t_s=None,
                         inlet_x_um: float = 0.0, window_x_um: tuple = (50.0, 300.0),
                         weights=None, **fit_kw) -> KelvinVoigtFit:
    """Kelvin–Voigt fit of a strain curve given over the channel position.

    For a simulated (or averaged) curve: samples at ``pos_x_um`` [µm] with
    x − ``inlet_x_um`` inside ``window_x_um`` (default [50, 300] µm, seed §3.5)
    are fitted. The clock is ``t_s`` [s] when given (e.g. the simulation time),
    else (x − x_inlet)/``velocity_m_s``. Other keywords go to
    :func:`fit_kelvin_voigt`.
    """
    x = np.asarray(pos_x_um, dtype=float)
    y = np.asarray(strain, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise InputError(f"pos_x_um and strain must be 1-D of equal length, got {x.shape} "
                         f"and {y.shape}")
    if (t_s is None) == (velocity_m_s is None):
        raise InputError("give exactly one of t_s (time of each sample) or velocity_m_s")
    t = time_from_position(x, velocity_m_s, inlet_x_um) if t_s is None else np.asarray(
        t_s, dtype=float)
    if t.shape != x.shape:
        raise InputError(f"t_s must match pos_x_um, got {t.shape}")
    x_rel = x - inlet_x_um
    keep = (x_rel >= window_x_um[0]) & (x_rel <= window_x_um[1])
    w = None if weights is None else np.asarray(weights, dtype=float)[keep]
    return fit_kelvin_voigt(t[keep], y[keep], w, **fit_kw)


def _linked_only(frame):
    """Events that belong to a track (the tracker marks unlinked sightings with −1)."""
    ids = frame["track_id"]
    if np.issubdtype(ids.dtype, np.number):
        return frame[ids.to_numpy() >= 0]
    return frame


def fit_tracks(events, *, measure: str = "inert_ratio_sq", inlet_x_um: float = 0.0,
               window_x_um: tuple = (50.0, 300.0), method: str = "lmfit",
               confidence: float = 0.95, progress: bool = False):
    """Kelvin–Voigt fit of every track of an events table.

    ``events`` has one row per sighting with ``track_id``, ``time`` [s],
    ``pos_x`` [µm, image coordinates; cells move towards +x] and the strain
    column(s) of ``measure``. Samples with x − ``inlet_x_um`` inside
    ``window_x_um`` are fitted; the clock is the time since the cell passed the
    inlet, from a straight-line fit of x(t) in the window (constant speed in
    the channel), so ε1 + ε2 is the strain at the inlet. Rows with a negative
    ``track_id`` (unlinked sightings) are ignored. ``method``: "lmfit"
    (the reference, one fit per track) or "batch" (variable projection, all
    tracks at once). Returns a DataFrame indexed by ``track_id`` with the fit
    fields plus ``velocity_m_s`` and ``t_inlet_s``.
    """
    import pandas as pd

    if method not in ("lmfit", "batch"):
        raise InputError(f"method must be 'lmfit' or 'batch', got {method!r}")
    frame = pd.DataFrame(events)
    missing = [c for c in ("track_id", "time", "pos_x") if c not in frame.columns]
    if missing:
        raise InputError(f"the events table lacks the column(s) {missing}")
    frame = _linked_only(frame)
    strain = strain_measure(frame, measure)
    x_rel = frame["pos_x"].to_numpy(dtype=float) - inlet_x_um
    inside = (x_rel >= window_x_um[0]) & (x_rel <= window_x_um[1])
    ids, ts, ys, extra = [], [], [], []
    for track_id, idx in frame.groupby("track_id", sort=True).indices.items():
        sel = idx[inside[idx]]
        t = frame["time"].to_numpy(dtype=float)[sel]
        x = x_rel[sel]
        velocity, t_inlet = np.nan, np.nan
        if sel.size >= 2 and np.ptp(t) > 0:
            slope, offset = np.polyfit(t, x, 1)  # x = v·t + x0, µm/s
            if slope > 0:
                velocity = slope * 1e-6
                t_inlet = -offset / slope
        ids.append(track_id)
        ts.append(t - t_inlet if np.isfinite(t_inlet) else np.full(t.shape, np.nan))
        ys.append(strain[sel])
        extra.append((velocity, t_inlet, sel.size))
    if method == "batch":
        table = fit_kelvin_voigt_batch(ts, ys, confidence=confidence)
    else:
        rows = []
        iterator = zip(ts, ys)
        if progress:
            from tqdm.auto import tqdm

            iterator = tqdm(iterator, total=len(ts), desc="Kelvin–Voigt fits", unit="track")
        for t, y in iterator:
            rows.append(fit_kelvin_voigt(t, y, confidence=confidence).as_dict())
        table = pd.DataFrame(rows)
        if table.empty:
            table = fit_kelvin_voigt_batch([], [])
    table.insert(0, "track_id", ids)
    table["velocity_m_s"] = [e[0] for e in extra]
    table["t_inlet_s"] = [e[1] for e in extra]
    for i, (velocity, _, n_in) in enumerate(extra):
        if not np.isfinite(velocity):
            table.at[i, "reason"] = f"no forward motion in the fit window ({n_in} samples)"
            table.at[i, "identified"] = False
    table["measure"] = _MEASURE_ALIASES.get(measure, measure)
    return table.set_index("track_id")


def analyse_tracks(events, *, inlet_x_um: float, measure: str = "inert_ratio_sq",
                   window_x_um: tuple = (50.0, 300.0), stationary_x_um: tuple = (250.0, 300.0),
                   method: str = "lmfit", confidence: float = 0.95, lut="HE-2D-FEM-22",
                   channel_width_um: float = 20.0, flow_rate_ul_s: float = 0.04,
                   viscosity_mpa_s=None, medium=None, temperature_c=None,
                   viscosity_model: str = "buyukurganci-2022", pixel_size_um=None,
                   correction: ViscosityCorrection = PAPER_CORRECTION,
                   progress: bool = False, extrapolate_temperature: bool = False):
    """Mechanics of every track: τ_a, E_a, η_a = E_a·τ_a and η_corr (seed §3.4, §3.5).

    ``events``: one row per sighting with ``track_id``, ``time`` [s], ``pos_x``
    [µm], the strain column(s) of ``measure``, ``area_um`` and ``deform`` (for
    E_a), and optionally ``volume`` [µm³] (for the radius) and ``temp`` [°C].
    The relaxation is fitted in ``window_x_um`` after the inlet
    (:func:`fit_tracks`); E_a is the mean of the per-frame moduli from the LUT
    (:func:`rtdc_analysis.emodulus.get_emodulus`, keywords as there) over the
    frames in ``stationary_x_um``, with its standard error of the mean. The
    radius for the correction is the volume-equivalent radius (median over the
    track), or √(A/π) of the stationary frames without a volume column.
    ``temperature_c`` may be a scalar or one value per event row.

    Returns a DataFrame, one row per track: the fit fields, ``emodulus_pa``,
    ``emodulus_stderr_pa``, ``n_stationary``, ``radius_um``, ``eta_a_pa_s``,
    ``eta_a_stderr_pa_s``, ``eta_corr_pa_s`` and ``flags`` (reasons to distrust
    the row, separated by "; "; empty when all is well).
    """
    import pandas as pd

    from rtdc_analysis import emodulus as _emodulus

    frame = pd.DataFrame(events).reset_index(drop=True)
    if temperature_c is not None and np.ndim(temperature_c):
        if np.shape(temperature_c) != (len(frame),):
            raise InputError(f"temperature_c has {np.shape(temperature_c)} values for "
                             f"{len(frame)} events")
        frame = frame.assign(_temperature_c=np.asarray(temperature_c, dtype=float))
    if "track_id" in frame.columns:
        frame = _linked_only(frame).reset_index(drop=True)
    for col in ("area_um", "deform"):
        if col not in frame.columns:
            raise InputError(f"the events table lacks {col!r}, needed for the Young's modulus")
    fits = fit_tracks(frame, measure=measure, inlet_x_um=inlet_x_um, window_x_um=window_x_um,
                      method=method, confidence=confidence, progress=progress)

    x_rel = frame["pos_x"].to_numpy(dtype=float) - inlet_x_um
    stationary = (x_rel >= stationary_x_um[0]) & (x_rel <= stationary_x_um[1])
    temps = temperature_c
    if temps is not None and np.ndim(temps):
        temps = frame["_temperature_c"].to_numpy()[stationary]
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always", _emodulus.LUTRangeWarning)
        emod = _emodulus.get_emodulus(
            frame["area_um"].to_numpy(dtype=float)[stationary],
            frame["deform"].to_numpy(dtype=float)[stationary], lut=lut,
            channel_width_um=channel_width_um, flow_rate_ul_s=flow_rate_ul_s,
            viscosity_mpa_s=viscosity_mpa_s, medium=medium, temperature_c=temps,
            pixel_size_um=pixel_size_um, viscosity_model=viscosity_model,
            extrapolate_temperature=extrapolate_temperature)
    stat = pd.DataFrame({"track_id": frame["track_id"].to_numpy()[stationary], "e": emod,
                         "area": frame["area_um"].to_numpy(dtype=float)[stationary]})
    grouped = stat.groupby("track_id")
    e_mean = grouped["e"].mean()
    e_count = grouped["e"].count()
    e_sem = grouped["e"].std(ddof=1) / np.sqrt(e_count)
    n_stat = grouped.size()
    if "volume" in frame.columns:
        radius = frame.groupby("track_id")["volume"].median().pipe(
            lambda v: np.cbrt(3.0 * v / (4.0 * np.pi)))
        radius_note = ""
    else:
        radius = grouped["area"].median().pipe(lambda a: np.sqrt(a / np.pi))
        radius_note = "radius from the projected area (no volume column)"

    out = fits.copy()
    ids = out.index
    out["n_stationary"] = n_stat.reindex(ids).fillna(0).astype(int).to_numpy()
    out["emodulus_pa"] = e_mean.reindex(ids).to_numpy()
    out["emodulus_stderr_pa"] = e_sem.reindex(ids).to_numpy()
    out["radius_um"] = radius.reindex(ids).to_numpy()
    eta, eta_se = apparent_viscosity(out["emodulus_pa"].to_numpy(), out["tau_s"].to_numpy(),
                                     out["emodulus_stderr_pa"].to_numpy(),
                                     out["tau_stderr_s"].to_numpy())
    out["eta_a_pa_s"] = eta
    out["eta_a_stderr_pa_s"] = eta_se
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NegativeViscosityWarning)
        eta_corr = correction(eta, out["radius_um"].to_numpy(), out["emodulus_pa"].to_numpy())
    out["eta_corr_pa_s"] = eta_corr

    # time from the window start to the stationary region, to judge stationarity
    speed_um_s = out["velocity_m_s"].to_numpy() * 1e6
    lag_s = (stationary_x_um[0] - window_x_um[0]) / speed_um_s
    remaining = np.exp(-lag_s / out["tau_s"].to_numpy())
    flags = []
    for j, track_id in enumerate(ids):
        notes = [] if out["identified"].iloc[j] else [
            str(out["reason"].iloc[j]) or "τ not identified"]
        n_s, n_ok = out["n_stationary"].iloc[j], int(e_count.get(track_id, 0))
        if n_s == 0:
            notes.append(f"no frames in the stationary region x = {stationary_x_um[0]:g}–"
                         f"{stationary_x_um[1]:g} µm")
        elif n_ok < n_s:
            notes.append(f"E: {n_s - n_ok} of {n_s} stationary frames outside the LUT")
        if np.isfinite(remaining[j]) and remaining[j] > 0.05:
            notes.append(f"not stationary: {100 * remaining[j]:.0f} % of the relaxation "
                         f"remains at x = {stationary_x_um[0]:g} µm")
        if radius_note:
            notes.append(radius_note)
        if eta_corr[j] < 0:
            notes.append("negative corrected viscosity (outside the correction's validity)")
        flags.append("; ".join(notes))
    out["flags"] = flags
    return out
