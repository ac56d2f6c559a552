"""Raw frames → events with features: rtdc-analysis vs dcnum on the same files, one run.

Both pipelines read the same .rtdc file of raw synthetic frames (Zstd, as
dclab writes), compute dcnum's default sparse-median background (kernel 200,
one image per second, brightness offset), threshold at −6, clean the masks,
measure every event and write an .rtdc output file:

* dcnum: ``DCNumJobRunner`` with ``thresh`` segmentation, features
  ``legacy`` without Haralick texture (brightness and volume on, its
  defaults), ``num_procs`` processes;
* ours: :func:`rtdc_analysis.segment.segment_stack` with ``params="dcnum"``
  and all contour measures (dclab set + seed set incl. Fourier D_even/D_odd),
  the events written by :meth:`SegmentResult.to_rtdc` — in one process, on an
  already running dask cluster of ``--workers`` processes (``--scheduler``
  use), with that cluster's start-up included, and with the contours written
  as well (dclab's one-dataset-per-event layout; dcnum writes masks instead).

The machine is shared, so every pipeline runs ``--repeat`` times, alternating,
and the best wall time counts; CPU seconds (this process + its children) are
reported too: frames per CPU-second does not depend on how busy the other
cores are. Peak memory of ours is measured in fresh subprocesses on stacks of
N and 4 N frames.

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_segment.py            # ~10 min
    OMP_NUM_THREADS=1 python benchmarks/bench_segment.py --quick    # ~2 min
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent

CASES = {
    # name: (roi (H, W), frame rate [Hz], cells per frame, velocity [m/s])
    "RT-DC 80x250 px": ((80, 250), 4000.0, 1.0, 0.1),
    "dRT-DC 80x1000 px": ((80, 1000), 10000.0, 2.0, 0.1),
}


def make_recording(path, n_frames, roi, fps, density, velocity, unique=1000, seed=0):
    """A raw .rtdc recording: ``unique`` rendered frames tiled to ``n_frames``."""
    from rtdc_analysis.io import make_meta, write_rtdc
    from rtdc_analysis.synth import flow_scene

    s = flow_scene(min(unique, n_frames), frame_rate_hz=fps, roi_shape_px=roi,
                   cells_per_frame=density, velocity_m_s=velocity, seed=seed)
    reps = int(np.ceil(n_frames / len(s.frames)))
    frames = np.tile(s.frames, (reps, 1, 1))[:n_frames]
    meta = make_meta(pixel_size_um=0.34, frame_rate_hz=fps, channel_width_um=20,
                     flow_rate_ul_s=0.04, medium="CellCarrierB", roi_shape=roi)
    write_rtdc(path, {"frame": np.arange(n_frames), "time": np.arange(n_frames) / fps},
               meta, images=frames, overwrite=True)
    return path


def _cpu():
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def run_dcnum(path, out, num_procs):
    from dcnum.logic import DCNumJobRunner, DCNumPipelineJob

    out.unlink(missing_ok=True)
    job = DCNumPipelineJob(path_in=path, path_out=out, background_code="sparsemed",
                           segmenter_code="thresh", feature_kwargs={"haralick": False},
                           num_procs=num_procs, debug=False)
    with DCNumJobRunner(job=job) as runner:
        runner.run()
    import h5py
    import hdf5plugin  # noqa: F401

    with h5py.File(out) as h5:
        return {"events": int(h5.attrs["experiment:event count"]),
                "deform": h5["events/deform"][:]}


def run_ours(path, out, opts):
    from rtdc_analysis.segment import segment_stack

    out.unlink(missing_ok=True)
    res = segment_stack(path, params="dcnum", workers=opts.get("workers", 1),
                        scheduler=opts.get("scheduler"))
    res.to_rtdc(out, with_masks=False, with_contours=opts.get("contours", False))
    return {"events": len(res.events), "deform": res.events["deform"].to_numpy(),
            "report": res.report}


def _warm_up():
    """Import and load the kernels once in a worker (compiled kernels, OpenCV)."""
    from rtdc_analysis.segment import segment_stack

    segment_stack(np.zeros((4, 20, 20), np.uint8), background="rollmed", pixel_size_um=0.34,
                  background_kwargs={"kernel_size": 2})


def timed(fn, *args):
    c0, t0 = _cpu(), time.perf_counter()
    info = fn(*args)
    return time.perf_counter() - t0, _cpu() - c0, info


def peak_memory_mb(path, n_frames):
    """Peak RSS [MB] of a fresh process that segments ``path`` (first n_frames)."""
    # VmHWM of the new process: ru_maxrss would report the parent's peak at fork time
    code = ("from rtdc_analysis.segment import segment_stack; "
            f"segment_stack({str(path)!r}, params='dcnum', stop={n_frames}); "
            "print([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return int(out.stdout.strip().splitlines()[-1]) / 1024


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20000, help="frames of the RT-DC case")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="5000 frames, one repeat")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.repeat = 5000, 1

    rows = []
    memory = []
    from dask.distributed import Client, LocalCluster

    # a cluster that is already running, as with --scheduler ADDRESS; its workers are
    # single-threaded processes like those segment_stack starts for workers > 1
    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                           dashboard_address=None,
                           env={"OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"})
    address = cluster.scheduler_address
    print(f"dask cluster of {args.workers} workers started in {time.perf_counter() - t0:.1f} s")
    with Client(cluster) as client:  # load the kernels in each worker once
        client.run(_warm_up)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for name, (roi, fps, dens, vel) in CASES.items():
            n = args.frames if roi[1] <= 250 else max(1000, args.frames // 4)
            src = make_recording(tmp / "raw.rtdc", n, roi, fps, dens, vel)
            best = {}
            pipelines = [(f"dcnum ({args.workers} procs)", run_dcnum, args.workers),
                         ("ours (1 process)", run_ours, {}),
                         (f"ours ({args.workers} procs, running dask cluster)", run_ours,
                          {"scheduler": address})]
            if roi[1] <= 250:
                pipelines += [("ours (1 process, + contours)", run_ours, {"contours": True}),
                              (f"ours ({args.workers} procs, incl. cluster start)", run_ours,
                               {"workers": args.workers})]
            for rep in range(args.repeat):
                for label, fn, arg in pipelines:
                    out = tmp / ("dcnum.rtdc" if fn is run_dcnum else "ours.rtdc")
                    wall, cpu, info = timed(fn, src, out, arg)
                    if isinstance(arg, dict) and arg.get("scheduler"):
                        cpu = float("nan")  # the cluster's worker processes are not ours
                    prev = best.get(label)
                    if prev is None or wall < prev[0]:
                        best[label] = (wall, np.fmin(cpu, prev[1]) if prev else cpu, info)
                    elif cpu < prev[1]:
                        best[label] = (prev[0], cpu, prev[2])
                    print(f"  {name} | {label}: {wall:.2f} s wall, {cpu:.2f} s CPU, "
                          f"{info['events']} events", flush=True)
            ref_wall, ref_cpu, ref = best[f"dcnum ({args.workers} procs)"]
            for label, (wall, cpu, info) in best.items():
                agree = (len(info["deform"]) == len(ref["deform"])
                         and np.allclose(np.sort(info["deform"]), np.sort(ref["deform"])))
                rows.append({"case": name, "frames": n, "pipeline": label,
                             "wall_s": wall, "frames_per_s": n / wall, "cpu_s": cpu,
                             "frames_per_cpu_s": n / cpu, "events": info["events"],
                             "speed_vs_dcnum": ref_wall / wall,
                             "cpu_vs_dcnum": ref_cpu / cpu, "same_events_as_dcnum": agree})
            if roi[1] <= 250:
                big = make_recording(tmp / "raw4.rtdc", 4 * n, roi, fps, dens, vel)
                for k in (n, 4 * n):
                    memory.append({"frames": k, "peak_rss_mb": peak_memory_mb(big, k)})
                big.unlink()
            src.unlink()

    cluster.close()
    print()
    hdr = (f"{'case':20s} {'pipeline':40s} {'frames':>7s} {'wall s':>7s} {'frames/s':>9s} "
           f"{'CPU s':>7s} {'fr/CPU-s':>9s} {'× dcnum':>8s} {'× CPU':>6s} {'events':>7s} same")
    print(hdr)
    for r in rows:
        print(f"{r['case']:20s} {r['pipeline']:40s} {r['frames']:7d} {r['wall_s']:7.2f} "
              f"{r['frames_per_s']:9.0f} {r['cpu_s']:7.2f} {r['frames_per_cpu_s']:9.0f} "
              f"{r['speed_vs_dcnum']:8.1f} {r['cpu_vs_dcnum']:6.1f} {r['events']:7d} "
              f"{r['same_events_as_dcnum']}")
    print()
    for m in memory:
        print(f"ours, peak memory for {m['frames']} frames (80x250): {m['peak_rss_mb']:.0f} MB")
    load = os.getloadavg()
    print(f"load average during the run: {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} "
          f"on {os.cpu_count()} cores")
    (HERE / "bench_segment.json").write_text(json.dumps({"rows": rows, "memory": memory,
                                                         "load": load}, indent=1))
    _chart(rows, memory)


def _chart(rows, memory):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(r["case"] for r in rows))
    pipes = list(dict.fromkeys(r["pipeline"] for r in rows))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    width = 0.8 / len(pipes)
    for key, ax, title in (("frames_per_s", axes[0], "frames per second (wall clock)"),
                           ("frames_per_cpu_s", axes[1], "frames per CPU-second")):
        for j, p in enumerate(pipes):
            vals = [next((r[key] for r in rows if r["case"] == c and r["pipeline"] == p), 0)
                    for c in cases]
            ax.bar(np.arange(len(cases)) + j * width, vals, width, label=p)
        ax.set_xticks(np.arange(len(cases)) + width * (len(pipes) - 1) / 2)
        ax.set_xticklabels(cases)
        ax.set_yscale("log")
        ax.set_title(title)
        ax.axhline(4000, color="k", ls=":", lw=1)
    axes[0].legend(fontsize=8)
    if memory:
        axes[2].plot([m["frames"] for m in memory], [m["peak_rss_mb"] for m in memory], "o-")
        axes[2].set_xlabel("frames in the stack")
        axes[2].set_ylabel("peak memory [MB]")
        axes[2].set_ylim(0, None)
        axes[2].set_title("ours: memory vs stack length")
    fig.tight_layout()
    fig.savefig(HERE / "bench_segment.png", dpi=110)


if __name__ == "__main__":
    main()
