"""The closed loop: accuracy against cost, and our imaging chain against dcnum's on the same frames.

Part 1 — error against cost. Reads the store of the closed-loop accuracy sweep
(``rtdc_analysis/configs/closedloop_grid.toml``: analytic Kelvin–Voigt passages,
r = 5 µm, E = 1.5 kPa on the HE-2D-FEM-22 isoline, η = 0.15 and 0.45 Pa s,
20 cells per run, 5 seeds; frame rate, pixel size and noise swept one at a
time) and prints the median |error| and the median (bias) of τ from I², D_even,
D_odd and of E_a, with the wall time per loop; saves the charts
``bench_closedloop_<param>.png``. Run the sweep first (about 30 min on 2 cores)::

    rtdc-analysis sweep closedloop_grid -o benchmarks/_work/closedloop-sweep

Part 2 — ours against dcnum, side by side in this run. One recording (20
passages, 4 kHz, 0.34 µm/px, τ = 0.3 ms) is written as an .rtdc file; both
pipelines segment it (sparse-median background, threshold −6) and measure the
events — dcnum's ``DCNumJobRunner`` (thresh, legacy features, no texture) and
ours (:func:`rtdc_analysis.segment.segment_stack`); the same tracking, pooled
Kelvin–Voigt fit of I² and look-up follow. Printed: wall time of the imaging
stage and its ratio, events found, τ and E_a errors against the truth for
both. Chart ``bench_closedloop_vs_dcnum.png``.

    OMP_NUM_THREADS=1 python benchmarks/bench_closedloop.py [--store PATH] [--skip-dcnum]
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time
import warnings

import numpy as np
import pandas as pd

HERE = pathlib.Path(__file__).resolve().parent
DEFAULT_STORE = HERE / "_work" / "closedloop-sweep" / "store.h5"


def part1(store_path: pathlib.Path) -> None:
    from rtdc_analysis import plots
    from rtdc_analysis.report import _CAMERA_AXES, _LOOP_ERRORS
    from rtdc_analysis.store import ReferenceStore

    s = ReferenceStore(store_path)
    runs = s.runs()
    done = runs[runs["status"] == "done"]
    print(f"\n## Part 1: closed-loop error against cost ({len(done)} of {len(runs)} runs done, "
          f"{store_path})")
    print(f"code: {s.code_version}")
    for param in ("frame_rate_hz", "pixel_size_um", "noise_scale"):
        others = [p for p in _CAMERA_AXES if p in done and p != param]
        sel = np.ones(len(done), bool)
        for o in others:
            sel &= (done[o] == done[o].mode().iloc[0]).to_numpy()
        sub = done[sel]
        if sub[param].nunique() < 2:
            continue
        print(f"\n{_CAMERA_AXES[param][0]} (others at "
              + ", ".join(f"{o} = {done[o].mode().iloc[0]:g}" for o in others) + ")")
        head = f"{param:>14s} {'τ [ms]':>6s} {'runs':>4s}"
        for col, lab in _LOOP_ERRORS.items():
            head += f" | {lab + ' |err|':>15s} {'bias':>7s}"
        head += f" | {'ident. I²':>9s} {'s/loop':>7s}"
        print(head)
        for (v, tau), g in sub.groupby([param, "truth_tau_s"]):
            line = f"{v:14g} {1e3 * tau:6.2f} {len(g):4d}"
            for col in _LOOP_ERRORS:
                e = g[col].to_numpy(float)
                e = e[np.isfinite(e)]
                line += (f" | {100 * np.median(np.abs(e)):14.1f}% {100 * np.median(e):+6.1f}%"
                         if e.size else f" | {'—':>15s} {'—':>7s}")
            ident = g["inert_ratio_sq_identified"].astype(bool).mean()
            line += f" | {100 * ident:8.0f}% {g['wall_time_s'].median():7.1f}"
            print(line)
        label, logx = _CAMERA_AXES[param]
        fig, axes = plots.new_figure(1, 2, width_in=12.5, height_in=4.4)
        for ax, (tau, g) in zip(axes, sub.groupby("truth_tau_s")):
            plots.error_cost_chart(g, param, _LOOP_ERRORS, cost="wall_time_s",
                                   cost_label="time per closed loop [s]", logx=logx,
                                   xlabel=label, ax=ax,
                                   title=f"τ = {1e3 * tau:g} ms ({len(g)} runs; band: 16–84 % "
                                   "over 5 seeds)")
        fig.suptitle(f"closed loop: error against {label}, 20 cells pooled, r = 5 µm, "
                     "E = 1.5 kPa", fontsize=10)
        out = HERE / f"bench_closedloop_{param}.png"
        fig.savefig(out, dpi=120)
        print(f"chart: {out.name}")


def _analyse(events, truth_passage, inlet, settings, lut):
    """Our tracking, pooled I² fit and E_a on an events table (any segmenter's)."""
    from rtdc_analysis import relax, track

    ev = track.link(events)
    tab = relax.analyse_tracks(ev, inlet_x_um=inlet, lut=lut,
                               channel_width_um=lut.channel_width_um,
                               flow_rate_ul_s=lut.flow_rate_ul_s,
                               pixel_size_um=settings.pixel_size_um)
    linked = ev[ev["track_id"] >= 0]
    x_rel = linked["pos_x"].to_numpy(float) - inlet
    win = (x_rel >= 50) & (x_rel <= 300)
    t_in = tab["t_inlet_s"].reindex(linked["track_id"].to_numpy()[win]).to_numpy()
    t = linked["time"].to_numpy(float)[win] - t_in
    y = linked["inert_ratio_raw"].to_numpy(float)[win] ** 2
    order = np.argsort(t)
    fit = relax.fit_kelvin_voigt(t[order], y[order])
    e_a = float(np.nanmedian(tab["emodulus_pa"]))
    tr = truth_passage.truth
    return {"events": len(events), "tracks": int(ev["track_id"].max() + 1),
            "tau_error": fit.tau_s / tr["tau_s"] - 1, "identified": fit.identified,
            "emodulus_error": e_a / tr["emodulus_pa"] - 1}


def part2(n_cells: int = 20, repeat: int = 2) -> pd.DataFrame:
    import h5py
    import hdf5plugin  # noqa: F401  (dcnum writes Zstd)

    from rtdc_analysis import closedloop
    from rtdc_analysis.io.lut import read_lut
    from rtdc_analysis.segment import segment_stack

    lut = read_lut("HE-2D-FEM-22")
    passage = closedloop.kelvin_voigt_passage(5.0, 3e-4, emodulus_pa=1500.0, lut=lut)
    settings = closedloop.ClosedLoopSettings(frame_rate_hz=4000.0, n_cells=n_cells, seed=0)
    stack = closedloop.render_passages([passage], settings)
    inlet = stack.meta["inlet_x_image_um"]
    print(f"\n## Part 2: imaging chain, ours against dcnum ({len(stack.frames)} frames of "
          f"{stack.frames.shape[1]}×{stack.frames.shape[2]} px, {n_cells} cells, 4 kHz, "
          "τ = 0.3 ms, E = 1.5 kPa)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        raw = pathlib.Path(tmp) / "raw.rtdc"
        stack.to_rtdc(raw)
        for rep in range(repeat):
            t0 = time.perf_counter()
            seg = segment_stack(raw, params="dcnum")
            t_ours = time.perf_counter() - t0
            ours = _analyse(seg.events, passage, inlet, settings, lut)
            from dcnum.logic import DCNumJobRunner, DCNumPipelineJob

            out = pathlib.Path(tmp) / f"dcnum{rep}.rtdc"
            t0 = time.perf_counter()
            job = DCNumPipelineJob(path_in=raw, path_out=out, background_code="sparsemed",
                                   segmenter_code="thresh", feature_kwargs={"haralick": False},
                                   num_procs=1, debug=False)
            with DCNumJobRunner(job=job) as runner:
                runner.run()
            t_dcnum = time.perf_counter() - t0
            with h5py.File(out, "r") as h5:
                ev = pd.DataFrame({k: h5["events"][k][()] for k in
                                   ("frame", "pos_x", "pos_y", "area_um", "deform",
                                    "inert_ratio_raw")})
            ev["time"] = ev["frame"].to_numpy(float) / settings.frame_rate_hz
            ref = _analyse(ev, passage, inlet, settings, lut)
            rows.append({"repeat": rep, "ours_s": t_ours, "dcnum_s": t_dcnum, **{
                f"ours_{k}": v for k, v in ours.items()}, **{f"dcnum_{k}": v for k, v in
                                                             ref.items()}})
    tab = pd.DataFrame(rows)
    best = tab.loc[tab["ours_s"].idxmin()]
    print(f"{'pipeline':10s} {'imaging [s]':>11s} {'events':>7s} {'tracks':>6s} "
          f"{'τ error (I², pooled)':>21s} {'E_a error':>10s}")
    for name in ("ours", "dcnum"):
        print(f"{name:10s} {tab[f'{name}_s'].min():11.2f} {int(best[f'{name}_events']):7d} "
              f"{int(best[f'{name}_tracks']):6d} {100 * best[f'{name}_tau_error']:+20.1f}% "
              f"{100 * best[f'{name}_emodulus_error']:+9.1f}%")
    print(f"speed of the imaging stage, ours / dcnum: "
          f"{tab['dcnum_s'].min() / tab['ours_s'].min():.1f}× (best of {repeat}; dcnum 1 "
          "process, ours 1 process; dcnum's time includes its start-up and file writing)")
    from rtdc_analysis import plots

    fig, axes = plots.new_figure(1, 2, width_in=9, height_in=3.6)
    axes[0].bar(["ours", "dcnum"], [tab["ours_s"].min(), tab["dcnum_s"].min()],
                color=["C0", "0.6"])
    axes[0].set_ylabel("segment + measure, wall time [s]")
    x = np.arange(2)
    axes[1].bar(x - 0.2, [100 * best["ours_tau_error"], 100 * best["ours_emodulus_error"]],
                0.4, label="ours", color="C0")
    axes[1].bar(x + 0.2, [100 * best["dcnum_tau_error"], 100 * best["dcnum_emodulus_error"]],
                0.4, label="dcnum features", color="0.6")
    axes[1].set_xticks(x, ["τ from I² (pooled)", "E_a"])
    axes[1].axhline(0, color="k", lw=0.6)
    axes[1].set_ylabel("error against the truth [%]")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"same {len(stack.frames)} frames: our imaging chain against dcnum's "
                 "(tracking, fits and look-up shared)", fontsize=10)
    fig.savefig(HERE / "bench_closedloop_vs_dcnum.png", dpi=120)
    print("chart: bench_closedloop_vs_dcnum.png")
    return tab


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=pathlib.Path, default=DEFAULT_STORE)
    ap.add_argument("--skip-dcnum", action="store_true")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    if args.store.exists():
        part1(args.store)
    else:
        print(f"{args.store} not found: run the closed-loop sweep first (see the docstring)")
    if not args.skip_dcnum:
        part2(repeat=args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
