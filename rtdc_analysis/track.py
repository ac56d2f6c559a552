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
   tracks (cells entering), tracks unseen for longer end (cells leaving);
5. **gap closing** — the pieces of track this leaves (a cell merged with a
   neighbour into one blob for some frames, or missed, ends its track and
   starts a new one) are joined: every track end is compared with every
   track start up to ``max_close_gap_frames`` later, predicting the position
   with the constant velocity fitted to both pieces (their velocities must
   agree within ``close_velocity_tolerance``; a fast cell that overtook a slow
   one during the merge is found ahead of it), with the lateral position and
   size as gates; one assignment over all candidates (per connected group)
   picks the joins.

Before linking, :func:`multi_frame_evidence` checks that the recording has
multi-frame sightings at all: when fewer than ``min_multi_frame_fraction`` of
the events have a partner in the next or previous frame that moved forwards
(+x) at the typical velocity, at the same height and size — an ordinary RT-DC
recording with one sighting per cell — nothing is linked (every event is a
track of its own, ``attrs["linked"] = False`` with the reason), instead of
pairing unrelated cells.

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

__all__ = ["TrackParams", "link", "tracks_table", "link_scores", "identity_scores",
           "estimate_velocity_um_s", "multi_frame_evidence", "typical_velocity_m_s"]


@dataclass(frozen=True)
class TrackParams:
    """Gates and costs of :func:`link` (µm, frames, relative tolerances)."""

    max_gap_frames: int = 2
    sigma_x_um: float = 2.0
    sigma_y_um: float = 1.0
    sigma_log_area: float = 0.05
    sigma_deform: float = 0.03
    velocity_tolerance_new: float = 0.3
    velocity_tolerance: float = 0.08
    gate: float = 3.0
    gap_cost: float = 4.0
    velocity_smoothing: float = 0.5
    max_close_gap_frames: int = 40
    close_velocity_tolerance: float = 0.06
    close_gap_cost: float = 0.2
    min_multi_frame_fraction: float = 0.3

    def __post_init__(self):
        if self.max_gap_frames < 0 or self.gate <= 0 or self.max_close_gap_frames < 0:
            raise InputError("max_gap_frames and max_close_gap_frames must be >= 0 and gate > 0")
        if not 0 <= self.min_multi_frame_fraction <= 1:
            raise InputError("min_multi_frame_fraction must lie in [0, 1]")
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


def _consecutive_pairs(frame):
    """Every pair of events (i, j) with frame[j] == frame[i] + 1 (indices into ``frame``)."""
    frame = np.asarray(frame, np.int64)
    order = np.argsort(frame, kind="stable")
    f = frame[order]
    uniq, start, count = np.unique(f, return_index=True, return_counts=True)
    nxt = np.searchsorted(uniq, uniq + 1)
    has_next = (nxt < len(uniq)) & (uniq[np.minimum(nxt, len(uniq) - 1)] == uniq + 1)
    k = np.flatnonzero(has_next)
    if k.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    na, nb = count[k], count[nxt[k]]
    n_pairs = na * nb
    # pair p of frame block b: row p // nb, column p % nb (no loop over events)
    block = np.repeat(np.arange(k.size), n_pairs)
    p = np.arange(n_pairs.sum()) - np.repeat(np.cumsum(n_pairs) - n_pairs, n_pairs)
    i = start[k][block] + p // nb[block]
    j = start[nxt[k]][block] + p % nb[block]
    return order[i], order[j]


def multi_frame_evidence(frame, t, x, y, area, velocity_um_s, *, sigma_y_um=1.0,
                         velocity_tolerance=0.3, max_log_area=0.3) -> float:
    """Fraction of events seen again in the next or previous frame as one moving cell.

    A partner is an event in frame ± 1 within 3·``sigma_y_um`` in y, of
    similar area (|log ratio| < ``max_log_area``), whose displacement along x
    matches ``velocity_um_s`` [µm/s, > 0: forwards] within
    ``velocity_tolerance`` (relative). dRT-DC recordings give values near 1
    (cells entering or leaving lack one neighbour); ordinary recordings with
    one sighting per cell, or triggered frames, near 0. NaN/≤ 0 velocity: 0.
    """
    n = len(frame)
    if n == 0 or not np.isfinite(velocity_um_s) or velocity_um_s <= 0:
        return 0.0
    i, j = _consecutive_pairs(frame)
    if i.size == 0:
        return 0.0
    t, x, y, area = (np.asarray(a, float) for a in (t, x, y, area))
    dt = t[j] - t[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        v = (x[j] - x[i]) / dt
        ok = ((dt > 0) & (np.abs(y[j] - y[i]) < 3 * sigma_y_um)
              & (np.abs(np.log(area[j] / area[i])) < max_log_area)
              & (np.abs(v / velocity_um_s - 1) < velocity_tolerance))
    partner = np.zeros(n, bool)
    partner[i[ok]] = True
    partner[j[ok]] = True
    return float(partner.mean())


def estimate_velocity_um_s(frame, t, x, y, area, *, sigma_y_um=1.0, max_log_area=0.3):
    """Most frequent velocity along x [µm/s] between sightings in consecutive frames.

    Every pair (sighting in frame f, sighting in frame f + 1) within 3σ_y in
    y and similar in area votes for dx/dt; the mode of the votes (2 %-wide
    bins in log |v|) is refined by the median of the votes near it. Wrong
    pairs spread over all velocities, right ones pile up at the flow
    velocity. Returns NaN when no two consecutive frames have sightings.
    """
    i_idx, j_idx = _consecutive_pairs(frame)
    if i_idx.size == 0:
        return float("nan")
    tt, xx, yy, aa = t, x, y, area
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


def _events_of(events, frame_rate_hz):
    """The events table of a SegmentResult (and its frame rate) or the table itself."""
    if isinstance(events, pd.DataFrame):
        return events, frame_rate_hz
    table = getattr(events, "events", None)
    if isinstance(table, pd.DataFrame):  # a segment.SegmentResult
        if frame_rate_hz is None:
            frame_rate_hz = (getattr(events, "meta", None) or {}).get("imaging:frame rate")
        return table, frame_rate_hz
    raise InputError(f"link needs an events table (pandas DataFrame) or a SegmentResult, got "
                     f"{type(events).__name__}")


def link(events, *, params: TrackParams | None = None,
         velocity_um_s: float | None = None, frame_rate_hz: float | None = None,
         progress: bool = False) -> pd.DataFrame:
    """Link sightings into tracks; returns a copy of the events with track columns.

    ``events`` is an events table or the :class:`~rtdc_analysis.segment.SegmentResult`
    of :func:`~rtdc_analysis.segment.segment_stack` (its ``events``; its
    frame rate unless ``frame_rate_hz`` is given). The table needs ``frame``,
    ``pos_x``, ``pos_y`` [µm] and ``time`` [s] (or ``frame_rate_hz``);
    ``area_um`` and ``deform`` are used for gating when present. Added columns: ``track_id`` (0, 1, …; −1 for events that
    cannot be linked because a position is NaN), ``track_index`` (sighting
    number within the track) and ``velocity_um_s`` (along x, from the
    neighbouring sightings of the track; NaN for single sightings).
    ``velocity_um_s`` (argument) sets the expected velocity of new tracks;
    by default it is estimated from the data (:func:`estimate_velocity_um_s`).
    The row order of ``events`` is kept. ``attrs``: ``velocity_prior_um_s``,
    ``multi_frame_fraction`` (:func:`multi_frame_evidence`), ``linked``
    (False: no multi-frame sightings, nothing linked; ``not_linked_reason``
    says why), ``gaps_closed`` and ``track_params``.
    """
    from scipy.optimize import linear_sum_assignment

    events, frame_rate_hz = _events_of(events, frame_rate_hz)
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
    fraction = multi_frame_evidence(frame[usable], t[usable], x[usable], y[usable],
                                    np.nan_to_num(area[usable], nan=1.0), v0,
                                    sigma_y_um=p.sigma_y_um)
    out.attrs["velocity_prior_um_s"] = float(v0)
    out.attrs["multi_frame_fraction"] = fraction
    out.attrs["track_params"] = p.describe()
    if fraction < p.min_multi_frame_fraction:
        why = ("no two events in consecutive frames" if not np.isfinite(v0) else
               f"the most frequent displacement between consecutive frames is backwards "
               f"({v0 * 1e-6:.4g} m/s)" if v0 <= 0 else
               f"only {100 * fraction:.0f} % of the events are seen again in the next or "
               f"previous frame moving at the typical {v0 * 1e-6:.4g} m/s (dRT-DC: most)")
        out.attrs["linked"] = False
        out.attrs["not_linked_reason"] = (f"no multi-frame sightings ({why}): an ordinary "
                                          "recording with one sighting per cell; nothing linked")
        ids = np.full(n, -1, np.int64)
        ids[usable] = np.arange(int(usable.sum()))
        out["track_id"] = ids
        out["track_index"] = np.where(usable, 0, -1)
        out.attrs["gaps_closed"] = 0
        return out
    out.attrs["linked"] = True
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
    closed = 0
    if p.max_close_gap_frames > 0:
        track_of, closed = _close_gaps(track_of, frame, t, x, y, area, v0, p)
    track_of, index_in = _renumber(track_of, frame)

    out["track_id"] = track_of
    out["track_index"] = index_in
    out["velocity_um_s"] = _track_velocity(track_of, t, x, frame)
    out.attrs["gaps_closed"] = closed
    return out


def _renumber(track, frame):
    """Track ids 0, 1, … in order of first sighting, and the sighting number in each."""
    track = np.asarray(track, np.int64)
    out_id = np.full(track.shape, -1, np.int64)
    out_index = np.full(track.shape, -1, np.int64)
    sel = np.flatnonzero(track >= 0)
    if sel.size == 0:
        return out_id, out_index
    o = sel[np.lexsort((sel, frame[sel]))]  # by frame, then row
    _, first = np.unique(track[o], return_index=True)
    rank = np.empty(first.size, np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)
    _, inverse = np.unique(track[sel], return_inverse=True)  # the same sorted ids
    out_id[sel] = rank[inverse]
    o = sel[np.lexsort((frame[sel], out_id[sel]))]
    tk = out_id[o]
    starts = np.r_[0, np.flatnonzero(tk[1:] != tk[:-1]) + 1]
    counts = np.diff(np.r_[starts, tk.size])
    out_index[o] = np.arange(tk.size) - np.repeat(starts, counts)
    return out_id, out_index


def _pieces(track, frame, t, x, y, area):
    """Per track piece: first/last event, sightings, fitted velocity [µm/s], mean y, log area."""
    sel = np.flatnonzero(track >= 0)
    o = sel[np.lexsort((frame[sel], track[sel]))]
    tk = track[o]
    ids, start, n = np.unique(tk, return_index=True, return_counts=True)
    first, last = o[start], o[start + n - 1]
    tt, xx = t[o], x[o]
    tm = np.add.reduceat(tt, start) / n
    xm = np.add.reduceat(xx, start) / n
    dt = tt - np.repeat(tm, n)
    sxx = np.add.reduceat(dt * dt, start)
    sxy = np.add.reduceat(dt * (xx - np.repeat(xm, n)), start)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where((n >= 2) & (sxx > 0), sxy / sxx, np.nan)
        la = np.log(area[o])
        good = np.isfinite(la)
        log_area = (np.add.reduceat(np.where(good, la, 0.0), start)
                    / np.add.reduceat(good.astype(float), start))
    y_mean = np.add.reduceat(y[o], start) / n
    return ids, first, last, n, v, y_mean, log_area


def _close_gaps(track, frame, t, x, y, area, v0, p):
    """Join track pieces across merged or missed frames (see the module docstring, step 5)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not np.any(track >= 0):
        return track, 0
    ids, first, last, n, v, y_mean, log_area = _pieces(track, frame, t, x, y, area)
    m = ids.size
    f_first, f_last = frame[first], frame[last]
    # candidate (end i, start j): j starts 1 … max_close_gap_frames + 1 frames after i ends
    order = np.argsort(f_first, kind="stable")
    ff = f_first[order]
    lo = np.searchsorted(ff, f_last + 1, "left")
    hi = np.searchsorted(ff, f_last + p.max_close_gap_frames + 1, "right")
    count = hi - lo
    if count.sum() == 0:
        return track, 0
    ci = np.repeat(np.arange(m), count)
    cj = order[np.repeat(lo, count) + np.arange(count.sum())
               - np.repeat(np.cumsum(count) - count, count)]
    gap = (f_first[cj] - f_last[ci] - 1).astype(float)
    dt = t[first[cj]] - t[last[ci]]
    vi, vj = v[ci], v[cj]
    known_i, known_j = np.isfinite(vi), np.isfinite(vj)
    both = known_i & known_j
    vbar = np.where(both, 0.5 * (vi + vj), np.where(known_i, vi, np.where(known_j, vj, v0)))
    tol = np.where(known_i | known_j, p.close_velocity_tolerance, p.velocity_tolerance_new)
    with np.errstate(divide="ignore", invalid="ignore"):
        step = vbar * dt
        zx = (x[first[cj]] - x[last[ci]] - step) / (
            p.sigma_x_um * np.sqrt(1 + gap) + tol * np.abs(step))
        zv = np.where(both, (vj - vi) / (p.close_velocity_tolerance * np.abs(vbar)), 0.0)
    zy = (y_mean[cj] - y_mean[ci]) / (1.5 * p.sigma_y_um)
    za = np.nan_to_num((log_area[cj] - log_area[ci]) / p.sigma_log_area, nan=0.0)
    worst = np.max(np.abs(np.vstack([zx, zy, za, zv])), axis=0)
    ok = (worst < p.gate) & (dt > 0) & (vbar > 0)
    if not ok.any():
        return track, 0
    ci, cj = ci[ok], cj[ok]
    cost = (zx * zx + zy * zy + za * za + zv * zv)[ok] + p.close_gap_cost * gap[ok]
    # one assignment per connected group of candidates (ends 0..m-1, starts m..2m-1)
    graph = coo_matrix((np.ones(ci.size), (ci, cj + m)), shape=(2 * m, 2 * m))
    _, label = connected_components(graph, directed=False)
    group = label[ci]
    nxt = np.full(m, -1, np.int64)
    single = np.bincount(group, minlength=label.max() + 1)[group] == 1
    nxt[ci[single]] = cj[single]
    for g in np.unique(group[~single]):
        sel = np.flatnonzero(group == g)
        rows, r_inv = np.unique(ci[sel], return_inverse=True)
        cols, c_inv = np.unique(cj[sel], return_inverse=True)
        big = 1e6 + cost[sel].max()
        matrix = np.full((rows.size, cols.size), big)
        matrix[r_inv, c_inv] = cost[sel]
        r, c = linear_sum_assignment(matrix)
        good = matrix[r, c] < big
        nxt[rows[r[good]]] = cols[c[good]]
    # follow the chains: every piece takes the id of the first piece of its chain
    parent = np.arange(m)
    joined = nxt >= 0
    parent[nxt[joined]] = np.flatnonzero(joined)
    while True:
        up = parent[parent]
        if np.array_equal(up, parent):
            break
        parent = up
    new_ids = ids[parent]
    pos = np.searchsorted(ids, track)
    valid = track >= 0
    out = track.copy()
    out[valid] = new_ids[pos[valid]]
    return out, int(joined.sum())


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


def tracks_table(events: pd.DataFrame, *, backward_step_um: float = 2.0,
                 implausible_velocity: float = 0.5) -> pd.DataFrame:
    """One row per track of a linked events table (see :func:`link`).

    Columns: ``track_id``, ``n_events``, ``first_frame``, ``last_frame``,
    ``n_missed`` (frames skipped inside the track), ``first_time``,
    ``last_time``, ``duration_s``, ``x_first_um``, ``x_last_um``,
    ``pos_y_mean_um``, ``velocity_m_s`` (slope of a straight-line fit of
    pos_x against time; NaN for one sighting), ``velocity_m_s_sd``
    (standard error of that slope), and ``<measure>_mean`` for ``area_um``,
    ``deform``, ``inert_ratio_raw``, ``deform_even``, ``deform_odd`` when
    present, and ``flags``: ``backward`` (the track moves towards −x; cells
    flow towards +x), ``backward step`` (one step goes back by more than
    ``backward_step_um``), ``implausible velocity`` (more than
    ``implausible_velocity``, relative, from the median of the tracks with
    three or more sightings) — flagged, never averaged into
    :func:`typical_velocity_m_s`.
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
    tab["flags"] = _velocity_flags(ev, tab, backward_step_um, implausible_velocity)
    tab = tab.reset_index()
    return tab


def _velocity_flags(ev, tab, backward_step_um, implausible_velocity) -> pd.Series:
    """'backward', 'backward step', 'implausible velocity' per track ('' when none)."""
    flags = pd.Series("", index=tab.index, dtype=object)
    if "velocity_m_s" not in tab:
        return flags
    o = ev.sort_values(["track_id", "frame"])
    step = o["pos_x"].diff().where(o["track_id"].eq(o["track_id"].shift()))
    worst_step = step.groupby(o["track_id"]).min().reindex(tab.index)
    v = tab["velocity_m_s"]
    typical = v[(tab["n_events"] >= 3) & (v > 0)].median()
    parts = [(v < 0, "backward"), (worst_step < -backward_step_um, "backward step")]
    if np.isfinite(typical):
        parts.append(((v > 0) & ((v / typical - 1).abs() > implausible_velocity),
                      "implausible velocity"))
    for mask, name in parts:
        mask = mask.fillna(False).to_numpy(bool)
        flags[mask] = [f"{f};{name}" if f else name for f in flags[mask]]
    return flags


def typical_velocity_m_s(table: pd.DataFrame) -> float:
    """Median velocity [m/s] of the unflagged tracks with three or more sightings (NaN: none)."""
    if "velocity_m_s" not in table or len(table) == 0:
        return float("nan")
    ok = (table["n_events"] >= 3) & (table.get("flags", "") == "")
    return float(table.loc[ok, "velocity_m_s"].median()) if ok.any() else float("nan")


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


def identity_scores(track_id, true_id) -> dict:
    """Split and merge rates of a tracking against known identities.

    ``track_id``: the tracking's id per event (−1: not linked); ``true_id``:
    the true cell of each event (−1: no true cell, e.g. a merged blob of two
    cells or debris — such events count for neither rate). A true cell seen in
    two or more events is *split* when its events carry more than one track id
    (an unlinked event, −1, counts as a track of its own); a track with two or
    more true-cell events is *merged* when they belong to more than one cell
    (an identity switch, or two cells in one track). Returns the rates and
    their counts: ``split_rate`` = split cells / cells, ``merge_rate`` =
    merged tracks / tracks, ``tracks_per_cell`` (mean).
    """
    track_id = np.asarray(track_id, np.int64)
    true_id = np.asarray(true_id, np.int64)
    sel = true_id >= 0
    tid, cid = track_id[sel], true_id[sel]
    # an unlinked event is a track of its own
    lone = tid < 0
    tid = tid.copy()
    tid[lone] = -1 - np.flatnonzero(lone)
    pairs = pd.DataFrame({"cell": cid, "track": tid})
    per_cell = pairs.groupby("cell")
    n_seen = per_cell.size()
    n_tracks_cell = per_cell["track"].nunique()
    multi = n_seen >= 2
    per_track = pairs.groupby("track")
    n_cells_track = per_track["cell"].nunique()
    multi_t = per_track.size() >= 2
    n_cells = int(multi.sum())
    n_tr = int(multi_t.sum())
    split = int((n_tracks_cell[multi] > 1).sum())
    merged = int((n_cells_track[multi_t] > 1).sum())
    return {"cells": n_cells, "split_cells": split,
            "split_rate": split / n_cells if n_cells else float("nan"),
            "tracks": n_tr, "merged_tracks": merged,
            "merge_rate": merged / n_tr if n_tr else float("nan"),
            "tracks_per_cell": float(n_tracks_cell[multi].mean()) if n_cells else float("nan")}
