"""Link cell sightings across frames into tracks (dynamic RT-DC).

In a long imaged region (dRT-DC) each cell is seen in several consecutive
frames. :func:`link` gives every event a ``track_id``:

1. **velocity prior** — from all pairs of sightings in consecutive frames
   that agree in lateral position and size, the most frequent velocity
   along the channel (the mode of dx/dt); this is the expected motion of a
   cell seen only once so far (or pass ``velocity_um_s``);
2. **prediction** — a track seen at (x, t) with velocity v (its own, once it
   has two sightings; the prior before) is expected at x + v·(t' − t);
3. **gating** — a sighting may continue a track only if its x lies within
   ``gate`` standard deviations of the prediction (σ grows with the time
   step: ``sigma_x_um`` + velocity tolerance × |v|·Δt), its y within
   ``gate``·``sigma_y_um`` of the track's last y (cells keep their lateral
   position), and its area and deformation changed little (a merged blob of
   two touching cells fails the area gate);
4. **assignment** — the sum of squared normalised residuals is the cost;
   :func:`scipy.optimize.linear_sum_assignment` picks the cheapest set of
   links per frame; a track may skip up to ``max_gap_frames`` frames (missed
   detections) at a cost per skipped frame; unmatched sightings start new
   tracks (cells entering), tracks unseen for longer end (cells leaving).

The loop runs over frames (linking is sequential by nature); all work inside
a frame is vectorised. :func:`tracks_table` summarises each track (sightings,
first/last frame, ``velocity_m_s`` from a straight-line fit of x(t), mean
measures); :func:`link_scores` compares a linking with known truth (used for
the synthetic tests and the error-rate benchmark).

Units: positions in µm, time in s, velocities in µm/s (``velocity_um_s``) or
m/s (``velocity_m_s``) as their names say.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pandas as pd

from rtdc_analysis.errors import InputError

__all__ = ["TrackParams", "link", "tracks_table", "link_scores", "estimate_velocity_um_s"]


@dataclass(frozen=True)
class TrackParams:
    """Gates and costs of :func:`link` (µm, frames, relative tolerances)."""

    max_gap_frames: int = 2
    sigma_x_um: float = 2.0
    sigma_y_um: float = 1.0
    sigma_log_area: float = 0.1
    sigma_deform: float = 0.03
    velocity_tolerance_new: float = 0.3
    velocity_tolerance: float = 0.08
    gate: float = 4.0
    gap_cost: float = 4.0
    velocity_smoothing: float = 0.5

    def __post_init__(self):
        if self.max_gap_frames < 0 or self.gate <= 0:
            raise InputError("max_gap_frames must be >= 0 and gate > 0")
        for name in ("sigma_x_um", "sigma_y_um", "sigma_log_area", "sigma_deform"):
            if getattr(self, name) <= 0:
                raise InputError(f"{name} must be > 0")
        if not 0 < self.velocity_smoothing <= 1:
            raise InputError("velocity_smoothing must lie in (0, 1]")

    def describe(self) -> dict:
        return dataclasses.asdict(self)


REQUIRED = ("frame", "pos_x", "pos_y")


def _frame_times(events: pd.DataFrame, frame_rate_hz):
    frame = events["frame"].to_numpy().astype(np.int64)
    t = events["time"].to_numpy(float) if "time" in events else np.full(len(events), np.nan)
    if not np.all(np.isfinite(t)):
        if not frame_rate_hz:
            raise InputError("events need a finite 'time' column [s] or pass frame_rate_hz")
        t = frame / float(frame_rate_hz)
    return frame, t


def estimate_velocity_um_s(frame, t, x, y, area, *, sigma_y_um=1.0, max_log_area=0.3):
    """Most frequent velocity along x [µm/s] between sightings in consecutive frames.

    Every pair (sighting in frame f, sighting in frame f + 1) within 3σ_y in
    y and similar in area votes for dx/dt; the mode of the votes (2 %-wide
    bins in log |v|) is refined by the median of the votes near it. Wrong
    pairs spread over all velocities, right ones pile up at the flow
    velocity. Returns NaN when no two consecutive frames have sightings.
    """
    order = np.argsort(frame, kind="stable")
    f, tt, xx, yy, aa = frame[order], t[order], x[order], y[order], area[order]
    uniq, start = np.unique(f, return_index=True)
    stop = np.r_[start[1:], len(f)]
    nxt = np.searchsorted(uniq, uniq + 1)
    has_next = (nxt < len(uniq)) & (uniq[np.minimum(nxt, len(uniq) - 1)] == uniq + 1)
    # all pairs between frame f and f+1, built without a loop over events
    i_idx, j_idx = [], []
    for k in np.flatnonzero(has_next):
        a = np.arange(start[k], stop[k])
        b = np.arange(start[nxt[k]], stop[nxt[k]])
        i_idx.append(np.repeat(a, len(b)))
        j_idx.append(np.tile(b, len(a)))
    if not i_idx:
        return float("nan")
    i_idx = np.concatenate(i_idx)
    j_idx = np.concatenate(j_idx)
    dt = tt[j_idx] - tt[i_idx]
    ok = (np.abs(yy[j_idx] - yy[i_idx]) < 3 * sigma_y_um) & (dt > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok &= np.abs(np.log(aa[j_idx] / aa[i_idx])) < max_log_area
    v = (xx[j_idx] - xx[i_idx])[ok] / dt[ok]
    v = v[np.isfinite(v) & (v != 0)]
    if v.size == 0:
        return float("nan")
    best = float("nan")
    best_count = -1
    for sign in (1.0, -1.0):
        s = np.log(v[v * sign > 0] * sign)
        if s.size == 0:
            continue
        n_bins = int(np.ceil((s.max() - s.min()) / 0.02)) + 2
        lo = s.min() - 0.02
        counts, edges = np.histogram(s, n_bins, range=(lo, lo + 0.02 * n_bins))
        smooth = 2 * counts + np.r_[0, counts[:-1]] + np.r_[counts[1:], 0]
        k = int(np.argmax(smooth))
        centre = 0.5 * (edges[k] + edges[k + 1])
        near = np.abs(s - centre) < 0.1
        if smooth[k] > best_count:
            best_count = smooth[k]
            best = sign * float(np.exp(np.median(s[near])))
    return best


def link(events: pd.DataFrame, *, params: TrackParams | None = None,
         velocity_um_s: float | None = None, frame_rate_hz: float | None = None,
         progress: bool = False) -> pd.DataFrame:
    """Link sightings into tracks; returns a copy of ``events`` with track columns.

    ``events`` needs ``frame``, ``pos_x``, ``pos_y`` [µm] and ``time`` [s]
    (or ``frame_rate_hz``); ``area_um`` and ``deform`` are used for gating
    when present. Added columns: ``track_id`` (0, 1, …; −1 for events that
    cannot be linked because a position is NaN), ``track_index`` (sighting
    number within the track) and ``velocity_um_s`` (along x, from the
    neighbouring sightings of the track; NaN for single sightings).
    ``velocity_um_s`` (argument) sets the expected velocity of new tracks;
    by default it is estimated from the data (:func:`estimate_velocity_um_s`).
    The row order of ``events`` is kept.
    """
    from scipy.optimize import linear_sum_assignment

    p = params or TrackParams()
    missing = [c for c in REQUIRED if c not in events]
    if missing:
        raise InputError(f"events table lacks the column(s) {', '.join(missing)} needed for "
                         f"tracking")
    out = events.copy()
    n = len(out)
    out["track_id"] = np.full(n, -1, np.int64)
    out["track_index"] = np.full(n, -1, np.int64)
    out["velocity_um_s"] = np.full(n, np.nan)
    if n == 0:
        out.attrs["velocity_prior_um_s"] = float("nan")
        return out
    frame, t = _frame_times(out, frame_rate_hz)
    x = out["pos_x"].to_numpy(float)
    y = out["pos_y"].to_numpy(float)
    area = out["area_um"].to_numpy(float) if "area_um" in out else np.ones(n)
    deform = out["deform"].to_numpy(float) if "deform" in out else np.zeros(n)
    usable = np.isfinite(x) & np.isfinite(y) & np.isfinite(t)
    area = np.where(np.isfinite(area) & (area > 0), area, np.nan)
    deform = np.where(np.isfinite(deform), deform, np.nan)

    v0 = velocity_um_s
    if v0 is None:
        v0 = estimate_velocity_um_s(frame[usable], t[usable], x[usable], y[usable],
                                    np.nan_to_num(area[usable], nan=1.0),
                                    sigma_y_um=p.sigma_y_um)
    if not np.isfinite(v0):
        v0 = 0.0  # no motion evidence: link by position alone
    v0 = float(v0)

    idx = np.flatnonzero(usable)
    idx = idx[np.argsort(frame[idx], kind="stable")]
    fr = frame[idx]
    uniq, starts = np.unique(fr, return_index=True)
    stops = np.r_[starts[1:], len(fr)]

    # state of the active tracks (parallel arrays, grown on demand)
    cap = 64
    tr_frame = np.zeros(cap, np.int64)
    tr_t = np.zeros(cap)
    tr_x = np.zeros(cap)
    tr_y = np.zeros(cap)
    tr_a = np.zeros(cap)
    tr_d = np.zeros(cap)
    tr_v = np.zeros(cap)
    tr_n = np.zeros(cap, np.int64)
    active = np.zeros(0, np.int64)
    n_tracks = 0
    track_of = np.full(n, -1, np.int64)
    index_in = np.full(n, -1, np.int64)

    # per-sighting values in frame order, so that each frame is a slice (no gathers)
    ts, xs, ys, ars, dfs = t[idx], x[idx], y[idx], area[idx], deform[idx]
    tr_of_sorted = np.full(len(idx), -1, np.int64)
    index_sorted = np.full(len(idx), -1, np.int64)
    gate = p.gate
    a_s = p.velocity_smoothing
    it = range(len(uniq))
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="link", unit="frame")
    old_err = np.seterr(divide="ignore", invalid="ignore")
    try:
        for k in it:
            f = uniq[k]
            lo, hi = starts[k], stops[k]
            td, xd, yd, ad, dd = ts[lo:hi], xs[lo:hi], ys[lo:hi], ars[lo:hi], dfs[lo:hi]
            # end tracks unseen for longer than the allowed gap
            if active.size:
                active = active[f - tr_frame[active] <= p.max_gap_frames + 1]
            assigned = np.full(hi - lo, -1, np.int64)
            if active.size:
                known = tr_n[active] >= 2
                v = np.where(known, tr_v[active], v0)[:, None]
                tol = np.where(known, p.velocity_tolerance, p.velocity_tolerance_new)[:, None]
                gap = (f - tr_frame[active] - 1)[:, None]
                dt = td[None, :] - tr_t[active][:, None]
                step = v * dt
                widen = np.sqrt(1 + gap)
                zx = (xd[None, :] - tr_x[active][:, None] - step) / (
                    p.sigma_x_um * widen + tol * np.abs(step))
                zy = (yd[None, :] - tr_y[active][:, None]) / (p.sigma_y_um * widen)
                za = np.log(ad[None, :] / tr_a[active][:, None]) / p.sigma_log_area
                zd = (dd[None, :] - tr_d[active][:, None]) / p.sigma_deform
                # a sighting without a valid size or shape is not penalised for it
                za[za != za] = 0.0
                zd[zd != zd] = 0.0
                worst = np.maximum(np.maximum(np.abs(zx), np.abs(zy)),
                                   np.maximum(np.abs(za), np.abs(zd)))
                ok = (worst < gate) & (dt > 0)
                if ok.any():
                    cost = zx * zx + zy * zy + za * za + zd * zd + p.gap_cost * gap
                    rows, cols = linear_sum_assignment(np.where(ok, cost, 1e6 + cost[ok].max()))
                    good = ok[rows, cols]
                    assigned[cols[good]] = active[rows[good]]
            new = np.flatnonzero(assigned < 0)
            if new.size:
                need = n_tracks + new.size
                if need > cap:
                    cap = max(2 * cap, need)
                    tr_frame, tr_t, tr_x, tr_y, tr_a, tr_d, tr_v, tr_n = (
                        np.resize(a, cap) for a in (tr_frame, tr_t, tr_x, tr_y, tr_a, tr_d,
                                                    tr_v, tr_n))
                ids = np.arange(n_tracks, n_tracks + new.size)
                n_tracks += new.size
                assigned[new] = ids
                tr_n[ids] = 0
                tr_v[ids] = v0
                tr_a[ids] = np.nan
                tr_d[ids] = np.nan
                active = np.concatenate([active, ids])
            seen = tr_n[assigned] > 0
            if seen.any():
                cont = assigned[seen]
                v_new = (xd[seen] - tr_x[cont]) / (td[seen] - tr_t[cont])
                tr_v[cont] = np.where(tr_n[cont] == 1, v_new,
                                      a_s * v_new + (1 - a_s) * tr_v[cont])
            tr_frame[assigned] = f
            tr_t[assigned] = td
            tr_x[assigned] = xd
            tr_y[assigned] = yd
            # keep the last valid size/shape when a sighting has none
            tr_a[assigned] = np.where(ad == ad, ad, tr_a[assigned])
            tr_d[assigned] = np.where(dd == dd, dd, tr_d[assigned])
            index_sorted[lo:hi] = tr_n[assigned]
            tr_n[assigned] += 1
            tr_of_sorted[lo:hi] = assigned
    finally:
        np.seterr(**old_err)
    track_of[idx] = tr_of_sorted
    index_in[idx] = index_sorted

    out["track_id"] = track_of
    out["track_index"] = index_in
    out["velocity_um_s"] = _track_velocity(track_of, t, x, frame)
    out.attrs["velocity_prior_um_s"] = v0
    out.attrs["track_params"] = p.describe()
    return out


def _track_velocity(track, t, x, frame):
    """Velocity along x per sighting [µm/s]: central differences within each track."""
    n = len(track)
    v = np.full(n, np.nan)
    ok = track >= 0
    idx = np.flatnonzero(ok)
    if idx.size < 2:
        return v
    idx = idx[np.lexsort((frame[idx], track[idx]))]
    tk = track[idx]
    same_prev = np.r_[False, tk[1:] == tk[:-1]]
    same_next = np.r_[tk[1:] == tk[:-1], False]
    prev = np.r_[idx[:1], idx[:-1]]
    nxt = np.r_[idx[1:], idx[-1:]]
    lo = np.where(same_prev, prev, idx)
    hi = np.where(same_next, nxt, idx)
    with np.errstate(divide="ignore", invalid="ignore"):
        vel = (x[hi] - x[lo]) / (t[hi] - t[lo])
    vel[~(same_prev | same_next)] = np.nan
    v[idx] = vel
    return v


def tracks_table(events: pd.DataFrame) -> pd.DataFrame:
    """One row per track of a linked events table (see :func:`link`).

    Columns: ``track_id``, ``n_events``, ``first_frame``, ``last_frame``,
    ``n_missed`` (frames skipped inside the track), ``first_time``,
    ``last_time``, ``duration_s``, ``x_first_um``, ``x_last_um``,
    ``pos_y_mean_um``, ``velocity_m_s`` (slope of a straight-line fit of
    pos_x against time; NaN for one sighting), ``velocity_m_s_sd``
    (standard error of that slope), and ``<measure>_mean`` for ``area_um``,
    ``deform``, ``inert_ratio_raw``, ``deform_even``, ``deform_odd`` when
    present.
    """
    if "track_id" not in events:
        raise InputError("events have no 'track_id' column: run rtdc_analysis.track.link first")
    ev = events[events["track_id"] >= 0]
    if len(ev) == 0:
        return pd.DataFrame(columns=["track_id", "n_events", "first_frame", "last_frame"])
    g = ev.groupby("track_id", sort=True)
    tab = pd.DataFrame({
        "n_events": g.size(),
        "first_frame": g["frame"].min(),
        "last_frame": g["frame"].max(),
    })
    tab["n_missed"] = tab["last_frame"] - tab["first_frame"] + 1 - tab["n_events"]
    if "time" in ev:
        tab["first_time"] = g["time"].min()
        tab["last_time"] = g["time"].max()
        tab["duration_s"] = tab["last_time"] - tab["first_time"]
        # least-squares slope of x(t) per track from grouped sums
        tt = ev["time"].to_numpy(float)
        xx = ev["pos_x"].to_numpy(float)
        key = ev["track_id"].to_numpy()
        tm = pd.Series(tt).groupby(key).transform("mean").to_numpy()
        xm = pd.Series(xx).groupby(key).transform("mean").to_numpy()
        sxx = pd.Series((tt - tm) ** 2).groupby(key).sum()
        sxy = pd.Series((tt - tm) * (xx - xm)).groupby(key).sum()
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = sxy / sxx
            resid = xx - (xm + slope.reindex(key).to_numpy() * (tt - tm))
            ssr = pd.Series(resid**2).groupby(key).sum()
            dof = tab["n_events"] - 2
            se = np.sqrt(ssr / dof / sxx)
        slope[tab["n_events"] < 2] = np.nan
        se[tab["n_events"] < 3] = np.nan
        tab["velocity_m_s"] = slope.to_numpy() * 1e-6
        tab["velocity_m_s_sd"] = se.to_numpy() * 1e-6
    tab["x_first_um"] = g["pos_x"].first()
    tab["x_last_um"] = g["pos_x"].last()
    tab["pos_y_mean_um"] = g["pos_y"].mean()
    for m in ("area_um", "deform", "inert_ratio_raw", "deform_even", "deform_odd"):
        if m in ev:
            tab[f"{m}_mean"] = g[m].mean()
    tab = tab.reset_index()
    return tab


def link_scores(track_id, true_id, frame) -> dict:
    """Link precision and recall of a tracking against known identities.

    A *link* joins two consecutive sightings of one track. It is correct
    when the true identities agree and no sighting of that cell lies between
    them. ``precision`` = correct links / links made, ``recall`` = correct
    links / true links (consecutive detected sightings of each true cell);
    also the counts, the number of tracks and of true cells.
    """
    track_id = np.asarray(track_id)
    true_id = np.asarray(true_id)
    frame = np.asarray(frame)

    def pairs(ids):
        sel = np.flatnonzero(ids >= 0)
        o = sel[np.lexsort((frame[sel], ids[sel]))]
        same = ids[o][1:] == ids[o][:-1]
        return set(zip(o[:-1][same].tolist(), o[1:][same].tolist()))

    made = pairs(track_id)
    true = pairs(true_id)
    correct = len(made & true)
    return {
        "links_made": len(made),
        "links_true": len(true),
        "links_correct": correct,
        "precision": correct / len(made) if made else float("nan"),
        "recall": correct / len(true) if true else float("nan"),
        "n_tracks": int(len(np.unique(track_id[track_id >= 0]))),
        "n_true_tracks": int(len(np.unique(true_id[true_id >= 0]))),
    }
