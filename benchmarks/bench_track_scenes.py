"""Tracking in wide, crowded scenes with overtaking and merged cells: split / merge / recall.

Scenes from :func:`rtdc_analysis.synth.flow_scene`, rendered and segmented
(the whole chain: render → ``segment_stack`` → ``track.link``): an 80 × 1000 px
region at 0.34 µm/px (340 µm of channel), 5 or 10 kHz, 1–4 cells in view on
average, every cell with its own constant velocity drawn uniformly from
0.1–0.2 m/s (speeds differ by up to 2×), lateral positions within ±3 µm, so
fast cells overtake slow ones and, where their outlines touch, the camera sees
one merged blob. 2 % of the sightings are missed.

Truth (:meth:`SyntheticStack.identities`): an event is a sighting of a cell when
its centre lies within 3 µm of the cell's and the cell touches no other cell in
that frame; a merged blob is a sighting of neither. Rates
(:func:`rtdc_analysis.track.identity_scores`): split = cells seen ≥ 2 times
whose sightings carry more than one track id; merge = tracks with ≥ 2 true
sightings of more than one cell. Recall = isolated, uncut, rendered true
sightings that have an event.

Linkers compared on the same events:

* ``main`` — the linker before issue 16 (``sigma_x_um=2``, ``sigma_log_area=0.1``, ``gate=4``,
  no gap closing, no multi-frame check): the same frame loop with its old defaults;
* ``no gap closing`` — the new defaults with ``max_close_gap_frames=0``;
* ``new`` — the defaults (frame-by-frame step + gap closing).

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_track_scenes.py          # ~5 min
    OMP_NUM_THREADS=1 python benchmarks/bench_track_scenes.py --quick  # ~1 min
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent

#: (frame rate [Hz], cells in view on average)
SCENES = [(10_000, 1.0), (10_000, 2.5), (10_000, 4.0), (5_000, 1.0), (5_000, 2.5), (5_000, 4.0)]


def make_scene(frame_rate_hz, cells_per_frame, n_frames, seed):
    from rtdc_analysis import synth

    return synth.flow_scene(n_frames, frame_rate_hz=frame_rate_hz, roi_shape_px=(80, 1000),
                            pixel_size_um=0.34, cells_per_frame=cells_per_frame,
                            velocity_m_s=0.15, velocity_range_m_s=(0.1, 0.2), y_spread_um=3.0,
                            avoid_overlap=False, missed_fraction=0.02, seed=seed)


def score_scene(scene) -> dict:
    from rtdc_analysis import segment, track

    res = segment.segment_stack(scene)
    ev = res.events
    true_id = scene.identities(ev)
    touching = scene.touching()
    tr = scene.truth
    isolated = (tr["visible"] & ~tr["cut_by_border"]).to_numpy() & ~touching
    row = scene.match(ev)
    found = np.zeros(len(tr), bool)
    found[row[row >= 0]] = True
    out = {"events": len(ev), "cells": int(tr["track_id"].nunique()),
           "touching_fraction": float(touching[tr["visible"].to_numpy()].mean()),
           "recall": float(found[isolated].mean()), "linkers": {}}
    linkers = {
        "main": track.TrackParams(sigma_x_um=2.0, sigma_log_area=0.1, gate=4.0,
                                  max_close_gap_frames=0,
                                  min_multi_frame_fraction=0.0),
        "no gap closing": track.TrackParams(max_close_gap_frames=0),
        "new": track.TrackParams(),
    }
    for name, params in linkers.items():
        t0 = time.perf_counter()
        linked = track.link(res, params=params)
        dt = time.perf_counter() - t0
        s = track.identity_scores(linked["track_id"], true_id)
        s["link_s"] = dt
        out["linkers"][name] = s
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer frames, one seed")
    args = ap.parse_args()
    n_cells_target = 60 if args.quick else 200
    seeds = (1,) if args.quick else (1, 2)
    results = []
    for rate, cpf in SCENES:
        for seed in seeds:
            # frames for about n_cells_target cells: a cell stays ~340 µm / 0.15 m/s
            transit_frames = 340e-6 / 0.15 * rate
            n_frames = int(np.ceil(n_cells_target / cpf * transit_frames))
            t0 = time.perf_counter()
            scene = make_scene(rate, cpf, n_frames, seed)
            r = score_scene(scene)
            r.update(frame_rate_hz=rate, cells_per_frame=cpf, seed=seed, frames=n_frames,
                     wall_s=time.perf_counter() - t0)
            results.append(r)
            new = r["linkers"]["new"]
            print(f"{rate / 1e3:g} kHz, {cpf:g} cells/frame, seed {seed}: {n_frames} frames, "
                  f"{r['cells']} cells, recall {r['recall']:.4f}, split/merge [%] "
                  + ", ".join(f"{k} {100 * v['split_rate']:.1f}/{100 * v['merge_rate']:.1f}"
                              for k, v in r["linkers"].items())
                  + f" ({new['link_s']:.2f} s to link)", flush=True)
    (HERE / "bench_track_scenes.json").write_text(json.dumps(results, indent=1))
    print("\n| scene | frames | cells | touching sightings | recall (isolated) | "
          "split / merge [%]: main | no gap closing | new |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for rate, cpf in SCENES:
        rs = [r for r in results if r["frame_rate_hz"] == rate and r["cells_per_frame"] == cpf]
        cells = sum(r["linkers"]["new"]["cells"] for r in rs)

        def pooled(name, rs=rs):
            s = [r["linkers"][name] for r in rs]
            split = sum(x["split_cells"] for x in s) / max(1, sum(x["cells"] for x in s))
            merge = sum(x["merged_tracks"] for x in s) / max(1, sum(x["tracks"] for x in s))
            return f"{100 * split:.1f} / {100 * merge:.1f}"

        print(f"| {rate / 1e3:g} kHz, {cpf:g} cells in view | {sum(r['frames'] for r in rs)} "
              f"| {cells} | {100 * np.mean([r['touching_fraction'] for r in rs]):.0f} % "
              f"| {np.mean([r['recall'] for r in rs]):.4f} | {pooled('main')} "
              f"| {pooled('no gap closing')} | {pooled('new')} |")


if __name__ == "__main__":
    main()
