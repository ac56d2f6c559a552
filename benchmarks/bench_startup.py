"""Start-up and whole-process times of the command line, against the code before the
fast-start work and against dcnum, each run as a fresh process, interleaved.

Usage (from the repository root)::

    python benchmarks/bench_startup.py [--reps 5] [--events 20000] [--base-rev REV]

Part 1 times commands on the small real recordings of ``../shared/data``
(``--help``, ``measure``, ``emodulus``, ``segment``, ``track``) with this
checkout and with ``--base-rev`` (default ``4f8cbc9``: numba kernels, exported
with ``git archive`` into a temporary folder; its numba cache is warmed first),
plus dcnum's feature extraction on the same file. Part 2 writes a recording of
``--events`` events (the 31 real events of the three 250 × 80 px files, repeated;
Zstd like dcnum's files; in a temporary folder, never committed) and times
``rtdc-analysis measure`` (all columns and ``--columns dclab``) against dcnum's
``moments_based_features`` + ``volume_from_contours`` reading the same masks and
writing the same kind of table, as whole processes. Wall and CPU seconds
(user + system of the child) are recorded per run; the table gives the median and
the best of the repetitions and the ratios. Prints ``uptime`` before and after,
writes ``bench_startup.json`` and ``bench_startup.png`` next to itself.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
DATA = ROOT.parent / "shared" / "data"
SMALL_250 = ["blood_rbc_leukocytes.rtdc", "mask_contour_reference.rtdc", "2020-10_image_bg.rtdc"]


def dcnum_measure(src: str, out: str) -> None:
    """dcnum's whole job of ``measure --columns dclab``: masks in, feature table out."""
    import h5py
    import hdf5plugin  # noqa: F401
    import pandas as pd
    from dcnum.feat.feat_contour.moments import moments_based_features
    from dcnum.feat.feat_contour.volume import volume_from_contours

    parts = []
    with h5py.File(src, "r") as h5:
        px = float(h5.attrs["imaging:pixel size"])
        masks = h5["events/mask"]
        buf = np.empty((min(5000, masks.shape[0]), *masks.shape[1:]), masks.dtype)
        for start in range(0, masks.shape[0], 5000):  # read like ours: one reused buffer
            stop = min(start + 5000, masks.shape[0])
            chunk = buf[:stop - start]
            masks.read_direct(chunk, np.s_[start:stop], np.s_[0:stop - start])
            feats = moments_based_features(chunk, px, ret_contour=True)
            contours = feats.pop("contour")
            feats["volume"] = volume_from_contours(contours, feats["pos_x"], feats["pos_y"],
                                                   px)["volume"]
            parts.append(pd.DataFrame(feats))
    pd.concat(parts, ignore_index=True).to_csv(out, index=False)


def make_recording(path: pathlib.Path, n: int) -> None:
    """``n`` events: the real 250 × 80 px events repeated, masks Zstd-compressed."""
    import h5py
    import hdf5plugin

    masks, attrs = [], None
    for name in SMALL_250:
        with h5py.File(DATA / name, "r") as h5:
            masks.append(h5["events/mask"][:])
            if attrs is None:
                attrs = dict(h5.attrs)
    masks = np.concatenate(masks)
    reps = -(-n // len(masks))
    tiled = np.tile(masks, (reps, 1, 1))[:n]
    attrs["experiment:event count"] = n
    tmp = path.with_suffix(".tmp")
    with h5py.File(tmp, "w") as h5:
        h5.attrs.update(attrs)
        ev = h5.require_group("events")
        ev.create_dataset("mask", data=tiled, chunks=(100, *tiled.shape[1:]),
                          **hdf5plugin.Zstd(clevel=5))
        ev.create_dataset("frame", data=np.arange(1, n + 1, dtype=np.uint64))
        ev.create_dataset("time", data=np.arange(n) / float(attrs.get("imaging:frame rate", 2000)))
    tmp.rename(path)


def timed(cmd: list[str], env: dict, cwd: str) -> tuple[float, float]:
    """(wall, CPU) seconds of one child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, cwd=cwd, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode not in (0, 1):
        raise RuntimeError(f"{' '.join(cmd)} failed: {res.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--events", type=int, default=20000)
    ap.add_argument("--base-rev", default="4f8cbc9")
    ap.add_argument("--skip-base", action="store_true", help="no before/after rows")
    ap.add_argument("--chart-only", action="store_true",
                    help="redraw bench_startup.png from bench_startup.json")
    ap.add_argument("--dcnum-child", nargs=2, metavar=("SRC", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.dcnum_child:
        dcnum_measure(*args.dcnum_child)
        return 0
    if args.chart_only:
        runs = json.loads((HERE / "bench_startup.json").read_text())["runs"]
        summary = {}
        for key, r in runs.items():
            w, c = np.array(r["wall"]), np.array(r["cpu"])
            summary[tuple(key.split(" | "))] = (np.median(w), w.min(), np.median(c), c.min())
        _chart(summary, HERE / "bench_startup.png")
        return 0

    work = pathlib.Path(tempfile.mkdtemp(prefix="bench_startup_"))
    py = sys.executable
    # byte-code caches written and used, as in an installed package
    base_env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env_now = dict(base_env, PYTHONPATH=str(ROOT))
    versions = {"now": env_now}
    if not args.skip_base:
        # kept between runs: its numba cache takes ~30 s to fill
        base = pathlib.Path(tempfile.gettempdir()) / f"rtdc-bench-base-{args.base_rev}"
        if not base.exists():
            archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.base_rev,
                                      "rtdc_analysis"], capture_output=True, check=True).stdout
            base.mkdir()
            subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
        versions["before"] = dict(base_env, PYTHONPATH=str(base))
    small = str(DATA / "blood_rbc_leukocytes.rtdc")
    wide = str(DATA / "wide_channel_issue_212.rtdc")
    cases = {
        "--help": ["--help"],
        "measure (18 events)": ["measure", small, "-o", "m.csv", "--overwrite", "--quiet"],
        "emodulus (10 events)": ["emodulus", wide, "-o", "e.csv", "--overwrite", "--quiet"],
        "segment (18 frames)": ["segment", small, "-o", "s.rtdc", "--overwrite", "--quiet"],
        "track (18 events)": ["track", "s.rtdc", "-o", "t.rtdc", "--overwrite", "--quiet"],
    }
    load_before = uptime()
    print("load before:", load_before)
    for name, env in versions.items():  # warm caches (kernel library, numba cache, LUT)
        cwd = work / name
        cwd.mkdir(exist_ok=True)
        for argv_ in cases.values():
            timed([py, "-m", "rtdc_analysis", *argv_], env, str(cwd))
    timed([py, __file__, "--dcnum-child", small, str(work / "d.csv")], env_now, str(work))

    rows: dict[str, list] = {}
    for _ in range(args.reps):  # interleaved: every case once per round
        for case, argv_ in cases.items():
            for name, env in versions.items():
                rows.setdefault((case, name), []).append(
                    timed([py, "-m", "rtdc_analysis", *argv_], env, str(work / name)))
        rows.setdefault(("measure (18 events)", "dcnum"), []).append(
            timed([py, __file__, "--dcnum-child", small, str(work / "d.csv")], env_now,
                  str(work)))

    big = work / f"big_{args.events}.rtdc"
    make_recording(big, args.events)
    big_cases = {
        ("measure 20k", "ours, all columns"): [py, "-m", "rtdc_analysis", "measure", str(big),
                                               "-o", "big.csv", "--overwrite", "--quiet"],
        ("measure 20k", "ours, --columns dclab"): [py, "-m", "rtdc_analysis", "measure",
                                                   str(big), "-o", "big_d.csv", "--columns",
                                                   "dclab", "--overwrite", "--quiet"],
        ("measure 20k", "dcnum"): [py, __file__, "--dcnum-child", str(big), str(work / "bd.csv")],
    }
    if not args.skip_base:
        big_cases[("measure 20k", "before, all columns")] = [
            py, "-m", "rtdc_analysis", "measure", str(big), "-o", "big_b.csv", "--overwrite",
            "--quiet"]
    for key, cmd in big_cases.items():  # warm the page cache
        env = versions["before"] if key[1].startswith("before") else env_now
        timed(cmd, env, str(work / "now"))
    for _ in range(args.reps):
        for key, cmd in big_cases.items():
            env = versions["before"] if key[1].startswith("before") else env_now
            rows.setdefault(key, []).append(timed(cmd, env, str(work / "now")))
    load_after = uptime()
    print("load after: ", load_after)

    table = {f"{c} | {v}": {"wall": [r[0] for r in runs], "cpu": [r[1] for r in runs]}
             for (c, v), runs in rows.items()}
    summary = {}
    print(f"\n{'case':24s} {'version':24s} {'wall med':>9s} {'wall best':>9s} {'CPU med':>8s} "
          f"{'CPU best':>8s}")
    for (case, ver), runs in rows.items():
        w = np.array([r[0] for r in runs])
        c = np.array([r[1] for r in runs])
        summary[(case, ver)] = (np.median(w), w.min(), np.median(c), c.min())
        print(f"{case:24s} {ver:24s} {np.median(w):9.3f} {w.min():9.3f} {np.median(c):8.3f} "
              f"{c.min():8.3f}")
    ratios = {}
    ref = summary[("measure 20k", "dcnum")]
    for ver in ("ours, all columns", "ours, --columns dclab", "before, all columns"):
        if ("measure 20k", ver) in summary:
            s = summary[("measure 20k", ver)]
            ratios[ver] = [ref[i] / s[i] for i in range(4)]
            print(f"dcnum / {ver}: wall median {ratios[ver][0]:.2f}x, best {ratios[ver][1]:.2f}x;"
                  f" CPU median {ratios[ver][2]:.2f}x, best {ratios[ver][3]:.2f}x")
    (HERE / "bench_startup.json").write_text(json.dumps(
        {"reps": args.reps, "events": args.events, "base_rev": args.base_rev,
         "python": sys.version.split()[0], "runs": table,
         "ratios_dcnum_over": ratios, "load_before": load_before, "load_after": load_after},
        indent=1))
    _chart(summary, HERE / "bench_startup.png")
    shutil.rmtree(work, ignore_errors=True)
    return 0


def _chart(summary: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(c for c, _ in summary))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [3, 1.4]})
    colours = {"now": "C0", "before": "C7", "dcnum": "C3", "ours, all columns": "C0",
               "ours, --columns dclab": "C9", "before, all columns": "C7"}
    for ax, sel in ((axes[0], [c for c in cases if c != "measure 20k"]), (axes[1], ["measure 20k"])):
        versions = list(dict.fromkeys(v for c, v in summary if c in sel))
        width = 0.8 / len(versions)
        for k, ver in enumerate(versions):
            xs = [i + k * width for i, c in enumerate(sel) if (c, ver) in summary]
            med = [summary[(c, ver)][2] for c in sel if (c, ver) in summary]
            wall = [summary[(c, ver)][0] for c in sel if (c, ver) in summary]
            ax.bar(xs, med, width, color=colours.get(ver, "C1"), label=f"{ver} (CPU s)")
            ax.plot(xs, wall, "k_", ms=12)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(sel))])
        ax.set_xticklabels(sel, rotation=15, fontsize=8)
        ax.set_ylabel("s per process (bar: CPU, dash: wall; medians)")
        ax.legend(fontsize=7)
    axes[0].axhline(1.0, color="k", lw=0.6, ls=":")
    axes[0].set_title("start-up on small files")
    axes[1].set_title("measure, 20 000 events")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
