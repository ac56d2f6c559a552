"""Link error rates over cell density × frame rate × velocity, and linking speed.

Ground truth from :func:`rtdc_analysis.synth.flow_scene` (an 80 × 1000 px
region at 0.34 µm/px, 340 µm of channel): cells arrive at random, flow with
their own velocity (±10 %, so fast cells overtake slow ones: crossings), 5 %
of the sightings are missed; positions get 0.1 µm, areas 2 % and deformations
0.003 of measurement noise. Error rates are 1 − precision and 1 − recall of
the links (consecutive sightings of one cell), see
:func:`rtdc_analysis.track.link_scores`.

Compared side by side on the same events:

* ours — :func:`rtdc_analysis.track.link` (velocity prior estimated from the
  data, prediction, gates on y/size/shape, Hungarian assignment, gaps);
* nearest neighbour — what a generic particle tracker does without a motion
  model: each sighting continues the nearest track of the previous frame(s)
  within a search radius (the largest step in the data, so that true links
  are reachable), same Hungarian assignment and y gate, no velocity
  prediction.

A rendered subset runs the whole chain (render → segment → link).

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_track.py           # ~5 min
    OMP_NUM_THREADS=1 python benchmarks/bench_track.py --quick   # ~1 min
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np
import pandas as pd

HERE = pathlib.Path(__file__).resolve().parent


def noisy_events(scene, seed=0):
    tr = scene.truth[scene.truth["visible"] & ~scene.truth["cut_by_border"]].reset_index(
        drop=True)
    rng = np.random.default_rng(seed)
    ev = tr[["frame", "time", "pos_x", "pos_y", "area_um", "deform"]].copy()
    ev["pos_x"] += rng.normal(0, 0.1, len(ev))
    ev["pos_y"] += rng.normal(0, 0.1, len(ev))
    ev["area_um"] *= 1 + rng.normal(0, 0.02, len(ev))
    ev["deform"] += rng.normal(0, 0.003, len(ev))
    return ev, tr


def nearest_neighbour_link(ev, search_um, max_gap=2, gate_y_um=4.0):
    """Baseline: link to the nearest recent sighting (no motion model)."""
    from scipy.optimize import linear_sum_assignment

    frame = ev["frame"].to_numpy()
    x = ev["pos_x"].to_numpy()
    y = ev["pos_y"].to_numpy()
    order = np.argsort(frame, kind="stable")
    track = np.full(len(ev), -1)
    n_tr = 0
    uniq, starts = np.unique(frame[order], return_index=True)
    stops = np.r_[starts[1:], len(order)]
    lf, lx, ly = np.zeros(0, int), np.zeros(0), np.zeros(0)
    ids = np.zeros(0, int)
    for f, a, b in zip(uniq, starts, stops):
        det = order[a:b]
        keep = f - lf <= max_gap + 1
        lf, lx, ly, ids = lf[keep], lx[keep], ly[keep], ids[keep]
        assigned = np.full(len(det), -1)
        if len(ids):
            dx = x[det][None, :] - lx[:, None]
            dy = y[det][None, :] - ly[:, None]
            d = np.hypot(dx, dy)
            ok = (d < search_um) & (np.abs(dy) < gate_y_um)
            if ok.any():
                r, c = linear_sum_assignment(np.where(ok, d, 1e9))
                good = ok[r, c]
                assigned[c[good]] = r[good]
        for j, k in enumerate(det):
            if assigned[j] >= 0:
                i = assigned[j]
                track[k] = ids[i]
                lf[i], lx[i], ly[i] = f, x[k], y[k]
            else:
                track[k] = n_tr
                lf = np.r_[lf, f]
                lx = np.r_[lx, x[k]]
                ly = np.r_[ly, y[k]]
                ids = np.r_[ids, n_tr]
                n_tr += 1
    return track


def grid(n_frames, seeds):
    from rtdc_analysis.synth import flow_scene
    from rtdc_analysis.track import link, link_scores

    rows = []
    for fps in (5_000, 10_000, 20_000):
        for v in (0.05, 0.1, 0.2):
            for dens in (1, 2, 3):
                for seed in seeds:
                    scene = flow_scene(n_frames, frame_rate_hz=fps, roi_shape_px=(80, 1000),
                                       cells_per_frame=dens, velocity_m_s=v,
                                       velocity_spread=0.1, missed_fraction=0.05,
                                       avoid_overlap=False, render=False, seed=seed)
                    ev, tr = noisy_events(scene, seed)
                    t0 = time.perf_counter()
                    ours = link(ev)["track_id"].to_numpy()
                    t_ours = time.perf_counter() - t0
                    # the baseline needs a radius that reaches the next sighting of a
                    # cell, even after a missed frame
                    step = v * 1e6 / fps
                    t0 = time.perf_counter()
                    nn = nearest_neighbour_link(ev, search_um=3.2 * step + 3)
                    t_nn = time.perf_counter() - t0
                    truth = tr["track_id"].to_numpy()
                    fr = tr["frame"].to_numpy()
                    for name, ids, t in (("ours", ours, t_ours), ("nearest neighbour", nn, t_nn)):
                        s = link_scores(ids, truth, fr)
                        rows.append({"frame_rate_hz": fps, "velocity_m_s": v,
                                     "cells_per_frame": dens, "seed": seed, "linker": name,
                                     "events": len(ev), "links_true": s["links_true"],
                                     "precision": s["precision"], "recall": s["recall"],
                                     "seconds": t, "step_um": step})
                print(f"  {fps / 1000:.0f} kHz, {v} m/s, {dens} cells/frame: ours "
                      f"{rows[-2]['precision']:.4f}/{rows[-2]['recall']:.4f}, "
                      f"NN {rows[-1]['precision']:.4f}/{rows[-1]['recall']:.4f}", flush=True)
    return pd.DataFrame(rows)


def rendered(n_frames):
    from rtdc_analysis.segment import segment_stack
    from rtdc_analysis.synth import flow_scene
    from rtdc_analysis.track import link, link_scores

    rows = []
    for fps, v, dens in ((5_000, 0.2, 3), (10_000, 0.1, 2), (20_000, 0.05, 1)):
        scene = flow_scene(n_frames, frame_rate_hz=fps, roi_shape_px=(80, 1000),
                           cells_per_frame=dens, velocity_m_s=v, velocity_spread=0.05,
                           missed_fraction=0.03, seed=2)
        res = segment_stack(scene, background="sparsemed")
        ev = res.events
        m = scene.match(ev)
        true_id = np.where(m >= 0, scene.truth["track_id"].to_numpy()[np.maximum(m, 0)], -1)
        s = link_scores(link(ev)["track_id"].to_numpy(), true_id, ev["frame"].to_numpy())
        rows.append({"frame_rate_hz": fps, "velocity_m_s": v, "cells_per_frame": dens,
                     "events": len(ev), "unmatched_events": int((m < 0).sum()),
                     "precision": s["precision"], "recall": s["recall"]})
        print(f"  rendered {fps / 1000:.0f} kHz {v} m/s {dens}/frame: {rows[-1]}", flush=True)
    return pd.DataFrame(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.seeds = 1000, 1
    tab = grid(args.frames, range(1, args.seeds + 1))
    ren = rendered(400 if args.quick else 1000)

    agg = tab.groupby(["linker", "frame_rate_hz", "cells_per_frame"]).agg(
        err_precision=("precision", lambda p: 100 * (1 - p.min())),
        err_recall=("recall", lambda r: 100 * (1 - r.min())),
        links=("links_true", "sum")).reset_index()
    print("\nLink errors [%] (worst over velocities 0.05/0.1/0.2 m/s and seeds), "
          "1 − precision / 1 − recall:")
    for linker in ("ours", "nearest neighbour"):
        sub = agg[agg["linker"] == linker]
        print(f"\n{linker}")
        print(f"{'cells/frame':>12s}" + "".join(f"{f / 1000:>14.0f} kHz" for f in (5e3, 1e4, 2e4)))
        for d in (1, 2, 3):
            cells = []
            for f in (5_000, 10_000, 20_000):
                r = sub[(sub["cells_per_frame"] == d) & (sub["frame_rate_hz"] == f)].iloc[0]
                cells.append(f"{r['err_precision']:7.2f} /{r['err_recall']:5.2f}")
            print(f"{d:>12d}" + "".join(f"{c:>18s}" for c in cells))
    sp = tab.groupby("linker").apply(lambda g: g["events"].sum() / g["seconds"].sum(),
                                     include_groups=False)
    print(f"\nlinking speed: ours {sp['ours']:.0f} events/s, nearest neighbour "
          f"{sp['nearest neighbour']:.0f} events/s (ratio {sp['ours'] / sp['nearest neighbour']:.2f})")
    worst = tab[tab["linker"] == "ours"][["precision", "recall"]].min()
    print(f"ours, worst case over the grid: precision {worst['precision']:.4f}, "
          f"recall {worst['recall']:.4f}; total true links {tab[tab.linker == 'ours'].links_true.sum()}")
    print("\nrendered → segmented → linked:")
    print(ren.to_string(index=False))
    (HERE / "bench_track.json").write_text(json.dumps(
        {"grid": tab.to_dict("records"), "rendered": ren.to_dict("records")}, indent=1))
    _chart(agg)


def _chart(agg):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, linker in zip(axes, ("ours", "nearest neighbour")):
        sub = agg[agg["linker"] == linker]
        err = np.array([[max(sub[(sub.cells_per_frame == d) & (sub.frame_rate_hz == f)][
            ["err_precision", "err_recall"]].iloc[0]) for f in (5_000, 10_000, 20_000)]
            for d in (1, 2, 3)])
        im = ax.imshow(err, cmap="viridis_r", vmin=0, vmax=max(1.0, err.max()), origin="lower")
        for i in range(3):
            for j in range(3):
                ax.text(j, i, f"{err[i, j]:.2f}", ha="center", va="center", color="w")
        ax.set_xticks(range(3), ["5 kHz", "10 kHz", "20 kHz"])
        ax.set_yticks(range(3), ["1", "2", "3"])
        ax.set_ylabel("cells per frame")
        ax.set_title(f"{linker}: worst link error [%]")
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(HERE / "bench_track.png", dpi=110)


if __name__ == "__main__":
    main()
