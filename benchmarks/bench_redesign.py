r"""The simulator redesign (issue #13) measured against the code before it, side by side in one run.

Every case runs in a fresh Python process (whole-process numbers: start-up,
imports and meshing included), once with the old code (a git worktree of
``--old``, default 362b94d, the last commit before the redesign) and once
with this checkout, interleaved old/new, ``--repeat`` times. CPU seconds are
the child's user + system time; wall seconds are printed beside them with the
machine load (``os.getloadavg``) at the start of each run.

Cases:

``stationary``  r = 5 µm, E = 1.5 kPa: axisymmetric levels 0–2, square3d level 0
                (D, area, velocity compared to 1e-6 relative)
``passage``     inflow r = 5 µm, E = 1.5 kPa, η_c = 0.125 Pa s, x = −100 → 300 µm at
                levels 0–2 (``--levels``), and the outflow x = 250 → 400 µm at level 0;
                D(x) compared on a common x grid; the errors of each run in D(x),
                peak D and τ (the inertia-ratio fit, x ∈ [50, 250] µm) against a
                reference (new code, level 2, time_tol/8, half the travel cap),
                charted against CPU time: ``bench_redesign_error_vs_time.png``.

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \
        python benchmarks/bench_redesign.py --part stationary --repeat 3
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \
        python benchmarks/bench_redesign.py --part passage --levels 0 1 2
    python benchmarks/bench_redesign.py --part report

Results go to ``bench_redesign.json`` (one entry per run) and the chart;
``--part report`` prints the tables from the json.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
JSON = HERE / "bench_redesign.json"
WORK = HERE / "_work" / "redesign"
OLD_COMMIT = "362b94d"

#: the child: run one case and write its result (JSON) to argv[1]
CHILD = r'''
import json, sys, time
import numpy as np
out, scene, level, extra = sys.argv[1], sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4])
from rtdc_analysis import sim
kw = dict(mesh_level=level, **extra)
geometry = kw.pop("geometry", "axisymmetric")
if scene == "stationary":
    r = sim.simulate("stationary", 5.0, 1500.0, geometry=geometry, **kw)
else:
    r = sim.simulate(scene, 5.0, 1500.0, 0.125, **kw)
m = r.measures
rec = {c: m[c].tolist() for c in ("x_um", "time_s", "deform", "area_um", "inert_ratio_raw", "velocity_m_s",
                                   "volume_change") if c in m}
p = r.parameters
rec["steps"] = p.get("steps")
rec["rejected_steps"] = p.get("rejected_steps")
json.dump(rec, open(out, "w"))
'''


def _old_worktree(commit: str) -> pathlib.Path:
    path = WORK / f"old-{commit}"
    if not (path / "rtdc_analysis").exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), commit], check=True,
                       capture_output=True)
    return path


def _run(root: pathlib.Path, scene: str, level: int, extra: dict) -> dict:
    """One case in a fresh process with ``root`` first on the path; its result and cost."""
    env = dict(os.environ, PYTHONPATH=str(root))
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env.setdefault(v, "1")
    with tempfile.NamedTemporaryFile(suffix=".json", dir=WORK, delete=False) as fh:
        out = pathlib.Path(fh.name)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", CHILD, str(out), scene, str(level), json.dumps(extra)], env=env,
                          cwd=str(root), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        raise RuntimeError(f"{root.name} {scene} level {level} failed:\n{proc.stderr[-3000:]}")
    rec = json.loads(out.read_text())
    out.unlink()
    rec.update({"cpu_s": cpu, "wall_s": wall, "load": load})
    return rec


def _store(key: str, rec: dict):
    data = json.loads(JSON.read_text()) if JSON.exists() else {}
    data.setdefault(key, []).append(rec)
    JSON.write_text(json.dumps(data, indent=1))


def _cases(part: str, levels) -> list:
    if part == "stationary":
        return [("stationary", lv, {}) for lv in levels] + [("stationary", 0, {"geometry": "square3d"})]
    cases = [("inflow", lv, {}) for lv in levels]
    return cases + [("outflow", 0, {})]


def _key(code, scene, level, extra):
    return f"{code}/{scene}/L{level}" + ("/" + "/".join(f"{k}={v}" for k, v in sorted(extra.items())) if extra else "")


def run_part(part: str, levels, repeat: int, old_commit: str):
    WORK.mkdir(parents=True, exist_ok=True)
    old = _old_worktree(old_commit)
    for rep in range(repeat):
        for scene, level, extra in _cases(part, levels):
            for code, root in (("old", old), ("new", ROOT)):
                rec = _run(root, scene, level, extra)
                rec["repeat"] = rep
                _store(_key(code, scene, level, extra), rec)
                print(f"{code:3s} {scene:10s} L{level} {extra or ''}: CPU {rec['cpu_s']:7.1f} s, wall "
                      f"{rec['wall_s']:7.1f} s, load {rec['load']:.1f}", flush=True)


def run_reference():
    """The passage reference: new code, level 2, time_tol/8, half the travel cap."""
    WORK.mkdir(parents=True, exist_ok=True)
    extra = {"time_tol": 2.5e-5, "max_travel_radii": 0.5}
    rec = _run(ROOT, "inflow", 2, extra)
    _store(_key("reference", "inflow", 2, extra), rec)
    print(f"reference: CPU {rec['cpu_s']:.1f} s", flush=True)


def _tau(rec) -> float:
    import numpy as np
    import pandas as pd

    from rtdc_analysis.closedloop import fit_passage_curves

    m = pd.DataFrame({"time_s": rec["time_s"], "x_um": rec["x_um"], "inert_ratio_raw": rec["inert_ratio_raw"]})
    fit = fit_passage_curves(m, measures=("inert_ratio_sq",), window_x_um=(50.0, 250.0))
    return float(fit["tau_s"].iloc[0]) if len(fit) else float(np.nan)


def _median(values):
    import numpy as np

    return float(np.median(values))


def report():
    import numpy as np

    data = json.loads(JSON.read_text())
    keys = sorted({k.split("/", 1)[1] for k in data if k.startswith(("old/", "new/"))})
    print(f"{'case':34s} {'old CPU s':>10s} {'new CPU s':>10s} {'ratio':>6s} {'old wall':>9s} {'new wall':>9s} "
          f"{'n':>2s} {'load':>9s}  agreement")
    ref = data.get("reference/inflow/L2/max_travel_radii=0.5/time_tol=2.5e-05", [None])[0]
    points = []
    for k in keys:
        old, new = data.get(f"old/{k}", []), data.get(f"new/{k}", [])
        if not old or not new:
            continue
        oc, nc = _median([r["cpu_s"] for r in old]), _median([r["cpu_s"] for r in new])
        ow, nw = _median([r["wall_s"] for r in old]), _median([r["wall_s"] for r in new])
        loads = [r["load"] for r in old + new]
        a, b = old[-1], new[-1]
        if len(a["deform"]) == 1:
            agree = "D {:+.1e}, area {:+.1e}".format(b["deform"][0] / a["deform"][0] - 1,
                                                     b["area_um"][0] / a["area_um"][0] - 1)
        else:
            lo, hi = max(a["x_um"][0], b["x_um"][0]), min(a["x_um"][-1], b["x_um"][-1])
            xs = np.linspace(lo, hi, 600)
            da, db = np.interp(xs, a["x_um"], a["deform"]), np.interp(xs, b["x_um"], b["deform"])
            agree = (f"D(x) max |Δ| {np.max(np.abs(db - da)) / np.max(da):.2%} of max D, "
                     f"peak {max(b['deform']) / max(a['deform']) - 1:+.2%}")
        print(f"{k:34s} {oc:10.1f} {nc:10.1f} {oc / nc:6.2f} {ow:9.1f} {nw:9.1f} {len(old):2d} "
              f"{min(loads):4.1f}-{max(loads):4.1f}  {agree}")
        if ref is not None and k.startswith("inflow/"):
            for code, runs in (("old", old), ("new", new)):
                r = runs[-1]
                xs = np.linspace(-95.0, 295.0, 800)
                dr = np.interp(xs, ref["x_um"], ref["deform"])
                err_d = float(np.max(np.abs(np.interp(xs, r["x_um"], r["deform"]) - dr)) / np.max(dr))
                err_tau = abs(_tau(r) / _tau(ref) - 1.0)
                points.append((code, k, _median([q["cpu_s"] for q in runs]), err_d, err_tau))
    if points:
        _chart(points)
        for code, k, cpu, ed, et in points:
            print(f"  {code:3s} {k:12s}: CPU {cpu:7.1f} s, D(x) error {ed:.2%}, τ error {et:.2%} "
                  "(against the reference)")


def _chart(points):
    from rtdc_analysis.plots import new_figure

    fig, axes = new_figure(1, 2, width_in=10, height_in=4)
    for ax, col, label in ((axes[0], 3, "max |D − D_ref| / max D_ref"), (axes[1], 4, "|τ/τ_ref − 1| (I² fit)")):
        for code, marker, colour in (("old", "s", "#888888"), ("new", "o", "#0072B2")):
            sel = [p for p in points if p[0] == code]
            ax.loglog([p[2] for p in sel], [max(p[col], 1e-5) for p in sel], marker=marker, color=colour,
                      label=f"{code} code", linestyle="-")
            for p in sel:
                ax.annotate(p[1].split("/")[1], (p[2], max(p[col], 1e-5)), fontsize=8, xytext=(3, 3),
                            textcoords="offset points")
        from matplotlib.ticker import NullFormatter, ScalarFormatter

        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xticks([20, 50, 100, 200])
        ax.set_xlabel("CPU time per passage [s]")
        ax.set_ylabel(label)
        ax.legend()
    fig.suptitle("Inflow r = 5 µm, E = 1.5 kPa, η_c = 0.125 Pa s: error against CPU time (mesh levels 0–2)")
    fig.savefig(HERE / "bench_redesign_error_vs_time.png", dpi=130)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=["stationary", "passage", "reference", "report"], required=True)
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--old", default=OLD_COMMIT, help="commit of the old code (default: %(default)s)")
    args = ap.parse_args()
    if args.part == "report":
        report()
    elif args.part == "reference":
        run_reference()
    else:
        run_part(args.part, args.levels, args.repeat, args.old)


if __name__ == "__main__":
    main()
