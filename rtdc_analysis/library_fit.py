"""(E, η_c) — and r — of tracked cells by fitting simulated passages to the whole measured curve.

Beside the Kelvin–Voigt route of :mod:`rtdc_analysis.relax` (η_a = E_a·τ_a and
the seed's regression, §3.5), this inverts a track against the simulator
itself: the curves of a :class:`~rtdc_analysis.passage_library.PassageLibrary`
(area, D (3.18), I² (3.19) along the channel, on a grid of r, E, η_c) are
interpolated in (r, ln E, ln η_c) and fitted, by weighted least squares, to
the sightings of a track inside the observed window:

    χ²(r, E, η) = Σ_m Σ_i ((y_m,i − ŷ_m(x_i; r, E, η)) / σ_m)²

with x_i the sighting's position after the inlet. The camera enters through
:class:`CameraModel`: the pixel-centre contour reads the radius short by a
fraction of a pixel (area) and the pixelation raises D (Herold 2017,
:func:`rtdc_analysis.emodulus.pixelation_delta_deform`); σ_m is the noise of
one sighting, first the camera's prior, then the track's own residual.

The minimiser is vectorised over tracks: the best library node as the start,
then Levenberg–Marquardt on all tracks at once (analytic Jacobian of the
spline interpolation). Uncertainty: the covariance (JᵀWJ)⁻¹ at the minimum
(misfit curvature: independent noise), the shift the library's own
interpolation error can cause (:meth:`PassageLibrary.interpolation_error`
propagated through the fit), and the shift of a camera offset common to all
of a track's sightings (:meth:`CameraModel.systematic_sigma`), in quadrature.
Identifiability: ``identified`` is False, with
the ``reason``, when η sits at the library's edge, when the curve is
explained as well (Δχ² < 4) by the library's smallest or largest η at the
same r, E (τ shorter than the window resolves, or a cell that does not relax
in it), when the relative error of η (noise, interpolation and camera)
exceeds ``max_rel_error``, or with too few sightings.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Sequence

import numpy as np

from rtdc_analysis.errors import InputError
from rtdc_analysis.passage_library import LOG_MEASURES, PassageLibrary, interpolation_weights

__all__ = [
    "FIT_MEASURES",
    "DEFAULT_WINDOW_X_UM",
    "CameraModel",
    "camera_view",
    "pack_tracks",
    "fit_library",
    "fit_library_tracks",
]

#: the measures fitted by default (library names; I² = inert_ratio_raw² of the events)
FIT_MEASURES = ("area_um", "deform", "inert_ratio_sq")

#: default window [µm after the inlet]: past the inlet peak, before the outlet is felt
DEFAULT_WINDOW_X_UM = (20.0, 280.0)

#: prior noise of one sighting at 0.34 µm/px, noise ×1 (closed loop, r = 5 µm)
_PRIOR_SIGMA = {"area_um": 0.7, "deform": 0.0017, "inert_ratio_sq": 0.015,
                "deform_even": 0.002, "deform_odd": 0.002, "volume_rot": 5.0}

#: spread of a track's offset common to all its sightings, at 0.34 µm/px (sub-pixel phase and
#: lateral position of the cell; closed loops of the held-out passages, 4 and 10 kHz: the
#: per-track mean residual spreads by ~2× what independent noise explains)
_SYSTEMATIC_SIGMA = {"area_um": 0.3, "deform": 8e-4, "inert_ratio_sq": 0.008}

_DCHI2 = 4.0  # Δχ² of a 2σ profile bound


@dataclass(frozen=True)
class CameraModel:
    """What the camera does to the true curves (units in the names).

    ``pixel_size_um``: contour pixelation; the measured radius is short by
    ``radius_offset_px`` pixels (the pixel-centre contour) and the measured
    D is (1 + ``deform_gain``)·D + δ_pix(A) + ``deform_offset`` with δ_pix
    Herold's pixelation term; the defaults are the closed loop's (rendered
    bundled reference passages, r = 5 µm, E = 1–3 kPa, 0.34 µm/px, noise ×1:
    −0.31 px, −7 % and +3e-4; blur rounds the contour). ``frame_rate_hz``:
    reported in the flags (τ against the frame interval). ``sigma``: prior
    noise per sighting and measure (scaled by ``pixel_size_um``/0.34 for area
    and D); ``systematic``: the spread of a track's offset shared by all its
    sightings, per measure (same scaling). ``pixel_size_um = 0``: true
    contours (no camera terms).
    """

    frame_rate_hz: float = 4000.0
    pixel_size_um: float = 0.34
    radius_offset_px: float = -0.31
    deform_gain: float = -0.07
    deform_offset: float = 3e-4
    sigma: dict = field(default_factory=dict)
    systematic: dict = field(default_factory=dict)

    def prior_sigma(self, measure: str) -> float:
        if measure in self.sigma:
            return float(self.sigma[measure])
        base = _PRIOR_SIGMA.get(measure, 1.0)
        scale = self.pixel_size_um / 0.34 if self.pixel_size_um > 0 else 0.2
        return base * scale if measure in ("area_um", "deform") else base

    def systematic_sigma(self, measure: str) -> float:
        """The spread of a track's own offset in ``measure`` (one value for all its sightings)."""
        if measure in self.systematic:
            return float(self.systematic[measure])
        if self.pixel_size_um <= 0:
            return 0.0
        base = _SYSTEMATIC_SIGMA.get(measure, 0.0)
        return base * self.pixel_size_um / 0.34 if measure in ("area_um", "deform") else base


def camera_view(library: PassageLibrary, camera: CameraModel | None) -> dict:
    """The library curves as the camera would measure them (area, D transformed)."""
    from rtdc_analysis.emodulus import pixelation_delta_deform

    curves = dict(library.curves)
    if camera is None or camera.pixel_size_um <= 0:
        return curves
    px = camera.pixel_size_um
    if "area_um" in curves:
        a = curves["area_um"].astype(float)
        r_obs = np.sqrt(np.maximum(a, 0) / np.pi) + camera.radius_offset_px * px
        a_obs = np.pi * np.maximum(r_obs, 0) ** 2
        curves["area_um"] = a_obs.astype(np.float32)
        if "deform" in curves:
            with np.errstate(invalid="ignore"):
                delta = np.where(np.isfinite(a_obs), pixelation_delta_deform(np.nan_to_num(a_obs, nan=1.0), px),
                                 np.nan)
            d = curves["deform"].astype(float) * (1.0 + camera.deform_gain) + camera.deform_offset
            curves["deform"] = (d + delta).astype(np.float32)
    return curves


# ----------------------------------------------------------------------------
# packing tracks
# ----------------------------------------------------------------------------
@dataclass
class _Pack:
    track_ids: np.ndarray     # (T,)
    ti: np.ndarray            # (N,) track index of every sample
    x_um: np.ndarray          # (N,) position after the inlet
    y: np.ndarray             # (N, M) observed values (NaN: missing)
    measures: tuple


def pack_tracks(events, *, inlet_x_um: float = 0.0, window_x_um: tuple = DEFAULT_WINDOW_X_UM,
                measures: Sequence[str] = FIT_MEASURES, track_column: str = "track_id") -> _Pack:
    """The sightings of every track inside the window, as flat arrays (one row per sighting).

    ``events``: ``track_id``, ``pos_x`` [µm, image; inlet at ``inlet_x_um``]
    and the measures (``inert_ratio_sq`` from ``inert_ratio_raw``). Rows with a
    negative track id are ignored.
    """
    import pandas as pd

    f = pd.DataFrame(events)
    for col in (track_column, "pos_x"):
        if col not in f:
            raise InputError(f"the events table lacks {col!r}")
    ids = f[track_column].to_numpy()
    if np.issubdtype(ids.dtype, np.number):
        f = f[ids >= 0]
    x = f["pos_x"].to_numpy(float) - float(inlet_x_um)
    keep = (x >= window_x_um[0]) & (x <= window_x_um[1])
    f, x = f[keep], x[keep]
    cols = []
    for m in measures:
        if m == "inert_ratio_sq" and m not in f and "inert_ratio_raw" in f:
            cols.append(f["inert_ratio_raw"].to_numpy(float) ** 2)
        elif m in f:
            cols.append(f[m].to_numpy(float))
        else:
            raise InputError(f"the events table lacks the measure {m!r}")
    uniq, ti = np.unique(f[track_column].to_numpy(), return_inverse=True)
    y = np.column_stack(cols) if cols else np.zeros((len(f), 0))
    order = np.argsort(ti, kind="stable")   # samples grouped by track
    return _Pack(uniq, ti[order].astype(np.int64), x[order], y[order], tuple(measures))


# ----------------------------------------------------------------------------
# the model and its Jacobian, all tracks at once
# ----------------------------------------------------------------------------
class _Model:
    """Library node values at every sample; the interpolated model ŷ(p) and ∂ŷ/∂p.

    Samples must be grouped by track (``ti`` non-decreasing): per-track sums
    are ``np.add.reduceat`` over the groups.
    """

    def __init__(self, library: PassageLibrary, curves: dict, pack: _Pack, *, log_measures=LOG_MEASURES):
        self.coords = library.axis_coordinates()
        self.shape = library.shape
        xg = library.x_um
        x = np.clip(pack.x_um, xg[0], xg[-1])
        j = np.clip(np.searchsorted(xg, x, side="right") - 1, 0, xg.size - 2)
        f = ((x - xg[j]) / (xg[j + 1] - xg[j]))[:, None, None, None]
        nodes = []
        self.log = np.array([m in log_measures for m in pack.measures])
        for m in pack.measures:
            c = curves[m]
            if m in log_measures:
                with np.errstate(invalid="ignore", divide="ignore"):
                    c = np.log(c.astype(float))
            # (nr, nE, nη, nx) → (N, nr, nE, nη) by linear interpolation in x
            a = np.moveaxis(c[..., j], -1, 0).astype(float)
            b = np.moveaxis(c[..., j + 1], -1, 0).astype(float)
            nodes.append(a * (1 - f) + b * f)
        nodes = np.stack(nodes, axis=1)   # (N, M, nr, nE, nη)
        outside = (pack.x_um < xg[0]) | (pack.x_um > xg[-1])
        nodes[outside] = np.nan
        self.nodes32 = np.ascontiguousarray(nodes, dtype=np.float32)
        self.ti = pack.ti
        if np.any(np.diff(self.ti) < 0):
            raise ValueError("samples must be grouped by track")
        self.starts = np.flatnonzero(np.diff(self.ti, prepend=-1) != 0)
        self.n_tracks = int(self.ti[-1]) + 1 if self.ti.size else 0

    def subset(self, keep_tracks: np.ndarray) -> "_Model":
        """The model of the tracks ``keep_tracks`` (bool over tracks) only."""
        out = object.__new__(_Model)
        keep = keep_tracks[self.ti]
        out.coords, out.shape, out.log = self.coords, self.shape, self.log
        out.nodes32 = self.nodes32[keep]
        new_index = np.cumsum(keep_tracks) - 1
        out.ti = new_index[self.ti[keep]]
        out.starts = np.flatnonzero(np.diff(out.ti, prepend=-1) != 0)
        out.n_tracks = int(keep_tracks.sum())
        return out

    def track_sum(self, values):
        """Σ over the samples of each track (values (N, …) → (T, …))."""
        return np.add.reduceat(values, self.starts, axis=0)

    def __call__(self, p: np.ndarray, jacobian: bool = False):
        """ŷ (N, M) at the tracks' parameters ``p`` (T, 3) and, with ``jacobian``, ∂ŷ/∂p (N, M, 3).

        One pass over the node values: batched float32 products with the spline
        weights and their derivatives along η, then E, then r.
        """
        ti = self.ti
        n, m, nr, ne, nh = self.nodes32.shape
        x = self.nodes32.reshape(n, m * nr * ne, nh)
        ws = [interpolation_weights(c, p[:, k], derivative=True) for k, c in enumerate(self.coords)]
        (wr, dwr), (we, dwe), (wh, dwh) = ws
        if not jacobian:
            a = np.matmul(x, wh.astype(np.float32)[ti][:, :, None]).reshape(n, m * nr, ne)
            b = np.matmul(a, we.astype(np.float32)[ti][:, :, None]).reshape(n, m, nr)
            return self._out(np.einsum("nma,na->nm", b.astype(float), wr[ti]), None)
        wh2 = np.stack([wh, dwh], axis=-1).astype(np.float32)[ti]          # (N, nη, 2)
        we2 = np.stack([we, dwe], axis=-1).astype(np.float32)[ti]          # (N, nE, 2)
        a = np.matmul(x, wh2).reshape(n, m * nr, ne, 2)                     # [.., E, h]
        a = np.ascontiguousarray(a.transpose(0, 1, 3, 2)).reshape(n, m * nr * 2, ne)
        b = np.matmul(a, we2).reshape(n, m, nr, 2, 2).astype(float)         # [.., r, h, e]
        wr_, dwr_ = wr[ti], dwr[ti]
        y = np.einsum("nma,na->nm", b[..., 0, 0], wr_)
        jac = np.stack([np.einsum("nma,na->nm", b[..., 0, 0], dwr_), np.einsum("nma,na->nm", b[..., 0, 1], wr_),
                        np.einsum("nma,na->nm", b[..., 1, 0], wr_)], axis=-1)   # (N, M, 3)
        return self._out(y, jac)

    def _out(self, y, jac):
        """Back from the log of the positive measures: ŷ = exp(·), ∂ŷ = ŷ·∂(·)."""
        if not self.log.any():
            return y, jac
        y = y.copy()
        y[:, self.log] = np.exp(y[:, self.log])
        if jac is not None:
            jac[:, self.log] *= y[:, self.log, None]
        return y, jac

    def node_chi2(self, y_obs, inv_sigma):
        """χ² of every library node for every track: (T, nr, nE, nη); inf where a node has no curve."""
        n, m = y_obs.shape
        nodes = self.nodes32.reshape(n, m, -1).copy()
        if self.log.any():
            nodes[:, self.log] = np.exp(nodes[:, self.log])
        nodes -= y_obs[:, :, None].astype(np.float32)
        nodes *= inv_sigma[:, :, None].astype(np.float32)
        out = self.track_sum(np.einsum("nmk,nmk->nk", nodes, nodes).astype(float))
        out[~np.isfinite(out)] = np.inf
        return out.reshape((-1,) + self.shape)


def _chi2(model, p, y_obs, inv_sigma, n):
    y, _ = model(p)
    r = (y_obs - y) * inv_sigma
    bad = np.isfinite(y_obs) & ~np.isfinite(y)
    r = np.where(np.isfinite(r), r, 0.0)
    chi = model.track_sum((r * r).sum(axis=1))
    chi[model.track_sum(bad.any(axis=1).astype(np.int32)) > 0] = np.inf
    return chi, r


def _residual(model, p, yo, isg):
    """χ² per track, weighted residuals and weighted Jacobian at ``p`` (inf χ² off the library)."""
    y, jac = model(p, jacobian=True)
    r = (yo - y) * isg
    ok = np.isfinite(r)
    bad = np.isfinite(yo) & ~np.isfinite(y)
    r = np.where(ok, r, 0.0)
    jw = np.where(ok[..., None], jac * isg[..., None], 0.0)
    chi = model.track_sum((r * r).sum(axis=1))
    chi[model.track_sum(bad.any(axis=1).astype(np.int32)) > 0] = np.inf
    return chi, r, jw


def _levenberg_marquardt(model, p, lo, hi, y_obs, inv_sigma, n, max_iter=25, tol=1e-4):
    """Levenberg–Marquardt on every track at once; converged tracks drop out of the work.

    One model evaluation (values and Jacobian) per iteration, at the trial point.
    """
    p = p.copy()
    lam = np.full(n, 1e-2)
    chi, r, jw = _residual(model, p, y_obs, inv_sigma)
    active = np.isfinite(chi)
    iters = np.zeros(n, int)
    tracks = np.arange(n)          # global index of the current model's tracks
    yo, isg = y_obs, inv_sigma
    for _ in range(max_iter):
        if not active.any():
            break
        act = active[tracks]
        if act.mean() < 0.6:       # compact the work to the tracks still moving
            keep_samples = act[model.ti]
            model = model.subset(act)
            tracks, yo, isg = tracks[act], yo[keep_samples], isg[keep_samples]
            r, jw = r[keep_samples], jw[keep_samples]
            act = np.ones(tracks.size, bool)
        pt = p[tracks]
        h = model.track_sum(np.einsum("nmi,nmj->nij", jw, jw))        # (T, 3, 3)
        g = model.track_sum(np.einsum("nmi,nm->ni", jw, r))           # (T, 3)
        diag = np.einsum("tii->ti", h)
        lt = lam[tracks]
        a = h + (lt[:, None] * np.maximum(diag, 1e-12))[:, :, None] * np.eye(3)
        try:
            step = np.linalg.solve(a, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = np.einsum("tij,tj->ti", np.linalg.pinv(a), g)
        trial = np.clip(pt + step, lo, hi)
        chi_new, r_new, jw_new = _residual(model, trial, yo, isg)
        chi_old = chi[tracks]
        better = act & (chi_new <= chi_old)
        moved = np.max(np.abs(trial - pt), axis=1)
        rel = np.where(np.isfinite(chi_old) & (chi_old > 0),
                       (chi_old - chi_new) / np.maximum(chi_old, 1e-300), 0.0)
        p[tracks] = np.where(better[:, None], trial, pt)
        chi[tracks] = np.where(better, chi_new, chi_old)
        bs = better[model.ti]
        r = np.where(bs[:, None], r_new, r)
        jw = np.where(bs[:, None, None], jw_new, jw)
        lam[tracks] = np.where(better, lt / 3.0, lt * 4.0)
        iters[tracks] += act
        # converged: the step is tiny, or χ² (in units of the noise) changes by a statistically
        # irrelevant amount
        done = (moved < tol) | (better & ((rel < 1e-6) | (chi_old - chi_new < 1e-2))) | (lam[tracks] > 1e4)
        active[tracks] &= ~done
    return p, chi, iters, active


def _covariance(model, p, y_obs, inv_sigma, n):
    """(JᵀWJ)⁻¹ per track at ``p``, with the model ŷ and the weighted Jacobian √W·J it was made of."""
    y, jac = model(p, jacobian=True)
    ok = np.isfinite(y_obs - y)
    jw = np.where(ok[..., None], jac * inv_sigma[..., None], 0.0)
    h = model.track_sum(np.einsum("nmi,nmj->nij", jw, jw))
    with np.errstate(all="ignore"):
        try:
            return np.linalg.inv(h), y, jw
        except np.linalg.LinAlgError:
            return np.linalg.pinv(h), y, jw


# ----------------------------------------------------------------------------
# the fit
# ----------------------------------------------------------------------------
def fit_library(pack: _Pack, library: PassageLibrary, *, camera: CameraModel | None = None,
                sigma_from_residuals: bool = True, max_rel_error: float = 0.25,
                min_samples: int = 6, chunk_samples: int = 40000):
    """Fit every packed track (:func:`pack_tracks`) to the library; one row per track.

    Columns: ``track_id``, ``n_samples``, ``radius_um``, ``emodulus_pa``,
    ``viscosity_pa_s``, ``tau_s`` (= η/E), their ``*_stderr_*`` (misfit
    curvature: the noise), ``*_interp_error_*`` (the shift the library's
    estimated interpolation error can cause) and ``*_camera_error_*`` (the
    shift of the camera's per-track offsets), ``chi2``, ``misfit`` (reduced χ² with the camera's prior σ),
    ``rms_<measure>``, ``identified`` (η and E), ``emodulus_identified``,
    ``reason``, ``iterations``. Tracks are fitted in chunks of about
    ``chunk_samples`` sightings.
    """
    import pandas as pd

    camera = camera or CameraModel()
    curves = camera_view(library, camera)
    missing = [m for m in pack.measures if m not in curves]
    if missing:
        raise InputError(f"the library has no curves {missing}; it has {library.measures}")
    errors = library.interpolation_error({m: curves[m] for m in pack.measures}, per_axis=True)
    rows = []
    n_tr = pack.track_ids.size
    if n_tr == 0:
        return pd.DataFrame(columns=_COLUMNS)
    counts = np.bincount(pack.ti, minlength=n_tr)
    order = np.argsort(pack.ti, kind="stable")
    ends = np.cumsum(counts)
    start_t = 0
    while start_t < n_tr:
        stop_t = int(np.searchsorted(ends, ends[start_t - 1] + chunk_samples if start_t else chunk_samples,
                                     side="right"))
        stop_t = max(stop_t, start_t + 1)
        s0 = ends[start_t - 1] if start_t else 0
        sel = order[s0:ends[stop_t - 1]]
        sub = _Pack(pack.track_ids[start_t:stop_t], pack.ti[sel] - start_t, pack.x_um[sel], pack.y[sel],
                    pack.measures)
        rows.append(_fit_chunk(sub, library, curves, errors, camera, sigma_from_residuals, max_rel_error,
                               min_samples))
        start_t = stop_t
    return pd.concat(rows, ignore_index=True)


_COLUMNS = ["track_id", "n_samples", "radius_um", "radius_stderr_um", "emodulus_pa", "emodulus_stderr_pa",
            "viscosity_pa_s", "viscosity_stderr_pa_s", "radius_interp_error_um", "emodulus_interp_error_pa",
            "viscosity_interp_error_pa_s", "radius_camera_error_um", "emodulus_camera_error_pa",
            "viscosity_camera_error_pa_s", "tau_s", "chi2", "misfit", "identified",
            "emodulus_identified", "reason", "iterations"]


def _interpolation_shift(library, errors, pack, model, p, y_hat, gain, inv_sigma):
    """Per track the shift of (ln r, ln E, ln η) the library's interpolation error would cause.

    δy: the signed error estimates along each axis of
    :meth:`PassageLibrary.interpolation_error` (``per_axis``) at the estimate
    (back from log for the log measures); their shape along x decides
    whether they move η (a change of the relaxation) or only E and r (a
    change of level). A weighted least-squares fit moves by
    δp = (JᵀWJ)⁻¹JᵀW·δy; the shifts of the measures and axes, independent,
    add in quadrature.
    """
    keys = [(m, axis) for m in pack.measures for axis in range(3)]
    view = SimpleNamespace(x_um=pack.x_um, ti=pack.ti, measures=[f"{m}/{axis}" for m, axis in keys])
    err_model = _Model(library, {f"{m}/{axis}": errors[m][axis] for m, axis in keys}, view, log_measures=())
    dy, _ = err_model(p)
    dy = np.where(np.isfinite(dy), dy, 0.0).reshape(dy.shape[0], len(pack.measures), 3)
    dy = np.where(model.log[None, :, None], dy * y_hat[:, :, None], dy)
    per_part = model.track_sum(gain[:, :, None, :] * (dy * inv_sigma[:, :, None])[..., None])  # (T, M, 3, 3)
    return np.sqrt(np.sum(per_part**2, axis=(1, 2)))


def _offset_shift(model, gain, inv_sigma, offsets):
    """Per track the spread of (ln r, ln E, ln η) from an offset of each measure common to all of a
    track's sightings (spread ``offsets`` (M,)): δp = (JᵀWJ)⁻¹JᵀW·δy, measures in quadrature."""
    per_measure = model.track_sum(gain * (offsets[None, :] * inv_sigma)[..., None])   # (T, M, 3)
    return np.sqrt(np.sum(per_measure**2, axis=1))


def _fit_chunk(pack, library, curves, errors, camera, sigma_from_residuals, max_rel_error, min_samples):
    import pandas as pd

    n = pack.track_ids.size
    model = _Model(library, curves, pack)
    prior = np.array([camera.prior_sigma(m) for m in pack.measures])
    obs = np.isfinite(pack.y)          # a missing measure weighs nothing
    y = np.where(obs, pack.y, 0.0)
    inv_sigma = np.where(obs, 1.0 / prior, 0.0)
    coords = model.coords
    lo = np.array([c[0] for c in coords])
    hi = np.array([c[-1] for c in coords])

    # start: the best library node of every track
    node_chi = model.node_chi2(y, inv_sigma)
    flat = node_chi.reshape(n, -1)
    best = np.argmin(np.where(np.isfinite(flat), flat, np.inf), axis=1)
    idx = np.unravel_index(best, node_chi.shape[1:])
    p0 = np.column_stack([coords[k][idx[k]] for k in range(3)])
    p, chi, iters, unconverged = _levenberg_marquardt(model, p0, lo, hi, y, inv_sigma, n)
    y_hat, _ = model(p)
    res = np.where(obs, y - y_hat, 0.0)
    nsamp = np.bincount(pack.ti, minlength=n)
    misfit = chi / np.maximum(model.track_sum(obs.sum(axis=1)) - 3, 1)
    rms = np.sqrt(model.track_sum(np.where(np.isfinite(res), res**2, 0.0))
                  / np.maximum(model.track_sum(obs.astype(float)), 1))
    if sigma_from_residuals:
        sig = np.maximum(rms, 0.3 * prior)   # the track's own noise (model error included)
        inv_sigma = np.where(obs, 1.0 / sig[pack.ti], 0.0)
        p, chi2_own, it2, unconverged = _levenberg_marquardt(model, p, lo, hi, y, inv_sigma, n, max_iter=8)
        iters = iters + it2
    else:
        chi2_own = chi
    cov, y_hat, jw = _covariance(model, p, y, inv_sigma, n)
    se = np.sqrt(np.abs(np.einsum("tii->ti", cov)))
    gain = np.einsum("nkj,nmj->nmk", cov[model.ti], np.nan_to_num(jw))   # ∂p/∂y_i · σ_i of every sighting
    shift = _interpolation_shift(library, errors, pack, model, p, y_hat, gain, inv_sigma)
    cam = _offset_shift(model, gain, inv_sigma, np.array([camera.systematic_sigma(m) for m in pack.measures]))
    se_all = np.sqrt(se**2 + shift**2 + cam**2)

    # profile ends in η: does the library's smallest/largest η fit as well at the same r, E?
    p_lo = p.copy()
    p_lo[:, 2] = lo[2]
    p_hi = p.copy()
    p_hi[:, 2] = hi[2]
    chi_lo, _ = _chi2(model, p_lo, y, inv_sigma, n)
    chi_hi, _ = _chi2(model, p_hi, y, inv_sigma, n)

    r_, e_, h_ = np.exp(p[:, 0]), np.exp(p[:, 1]), np.exp(p[:, 2])
    near_filled = _near_filled(library, p)
    tau = h_ / e_
    frame_dt = 1.0 / camera.frame_rate_hz if camera.frame_rate_hz > 0 else np.nan
    reasons, ident, e_ident = [], [], []
    edge = 1e-6
    for t in range(n):
        why, why_e = [], []
        if nsamp[t] < min_samples:
            why.append(f"{nsamp[t]} sightings in the window (< {min_samples})")
        if not np.isfinite(chi2_own[t]):
            why.append("the track lies outside the library (no finite model)")
        for k, name in ((0, "r"), (1, "E")):
            if p[t, k] <= lo[k] + edge or p[t, k] >= hi[k] - edge:
                why_e.append(f"{name} at the edge of the library")
        if se_all[t, 1] > 0.1:
            why_e.append(f"E uncertain (±{100 * se_all[t, 1]:.0f} %, the library's interpolation "
                         f"±{100 * shift[t, 1]:.0f} %, the camera's ±{100 * cam[t, 1]:.0f} %)")
        if p[t, 2] <= lo[2] + edge:
            why.append(f"η at the library's smallest value ({math.exp(lo[2]):.3g} Pa s)")
        elif p[t, 2] >= hi[2] - edge:
            why.append(f"η at the library's largest value ({math.exp(hi[2]):.3g} Pa s)")
        else:
            if chi_lo[t] - chi2_own[t] < _DCHI2:
                why.append(f"the curve fits as well with η = {math.exp(lo[2]):.3g} Pa s: τ = "
                           f"{1e6 * tau[t]:.0f} µs is not resolved (frame interval {1e6 * frame_dt:.0f} µs)")
            if chi_hi[t] - chi2_own[t] < _DCHI2:
                why.append(f"the curve fits as well with η = {math.exp(hi[2]):.3g} Pa s: the cell does "
                           "not relax inside the window")
            if se_all[t, 2] > max_rel_error:
                why.append(f"η uncertain (±{100 * se_all[t, 2]:.0f} %, the library's interpolation "
                           f"±{100 * shift[t, 2]:.0f} %, the camera's ±{100 * cam[t, 2]:.0f} %)")
        if unconverged[t]:
            why.append("the minimiser did not converge")
        if near_filled[t]:
            why.append("next to a library node whose simulation failed (its curves extrapolated)")
        reasons.append("; ".join(why_e + why))
        e_ident.append(not why_e and np.isfinite(chi2_own[t]) and nsamp[t] >= min_samples)
        ident.append(not why and not why_e)
    out = pd.DataFrame({
        "track_id": pack.track_ids, "n_samples": nsamp, "radius_um": r_, "radius_stderr_um": r_ * se[:, 0],
        "emodulus_pa": e_, "emodulus_stderr_pa": e_ * se[:, 1], "viscosity_pa_s": h_,
        "viscosity_stderr_pa_s": h_ * se[:, 2], "radius_interp_error_um": r_ * shift[:, 0],
        "emodulus_interp_error_pa": e_ * shift[:, 1], "viscosity_interp_error_pa_s": h_ * shift[:, 2],
        "radius_camera_error_um": r_ * cam[:, 0], "emodulus_camera_error_pa": e_ * cam[:, 1],
        "viscosity_camera_error_pa_s": h_ * cam[:, 2],
        "tau_s": tau, "chi2": chi2_own, "misfit": misfit,
        "identified": ident, "emodulus_identified": e_ident, "reason": reasons, "iterations": iters})
    for k, m in enumerate(pack.measures):
        out[f"rms_{m}"] = rms[:, k]
    return out


def _near_filled(library: PassageLibrary, p: np.ndarray) -> np.ndarray:
    """Whether a corner of the grid cell holding each estimate is a filled (failed) node."""
    if not library.filled.any():
        return np.zeros(len(p), bool)
    cells = []
    for k, c in enumerate(library.axis_coordinates()):
        j = np.clip(np.searchsorted(c, p[:, k], side="right") - 1, 0, max(c.size - 2, 0))
        cells.append((j, np.minimum(j + 1, c.size - 1)))
    out = np.zeros(len(p), bool)
    for a in cells[0]:
        for b in cells[1]:
            for c in cells[2]:
                out |= library.filled[a, b, c]
    return out


def fit_library_tracks(events, library: PassageLibrary | str | None = None, *, inlet_x_um: float = 0.0,
                       window_x_um: tuple = DEFAULT_WINDOW_X_UM, measures: Sequence[str] = FIT_MEASURES,
                       camera: CameraModel | None = None, pooled: bool = False, **fit_kw):
    """(r, E, η_c) of every track of an events table by the library fit (one row per track).

    ``library``: a :class:`PassageLibrary`, the path of one, or None (the
    bundled library). ``pooled``: all tracks as one curve (sightings of many
    cells at random camera phases fill it in), one row. Other keywords go to
    :func:`fit_library`. The table's ``attrs["seconds"]`` is the fit's run time.
    """
    from rtdc_analysis.passage_library import bundled_library

    if library is None:
        library = bundled_library()
    elif not isinstance(library, PassageLibrary):
        library = PassageLibrary.load(library)
    t0 = time.perf_counter()
    pack = pack_tracks(events, inlet_x_um=inlet_x_um, window_x_um=window_x_um, measures=measures)
    if pooled and pack.track_ids.size:
        pack = _Pack(np.array(["pooled"], dtype=object), np.zeros_like(pack.ti), pack.x_um, pack.y,
                     pack.measures)
    out = fit_library(pack, library, camera=camera, **fit_kw)
    out.attrs["seconds"] = time.perf_counter() - t0
    return out
