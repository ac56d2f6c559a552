r"""The 3D passage (geometry="square3d") against the axisymmetric one: cost, D(x), τ, ΔV, surface stresses.

Each point runs in a fresh process (whole-process CPU seconds, peak memory,
the machine load at the start); its result is saved under
benchmarks/_work/passage3d/ and its record in bench_passage3d.json.

    python benchmarks/bench_passage3d.py --run inflow 5 1500 0.125 --geometry square3d --level 0 \
        --x-start -80 --x-end 150
    python benchmarks/bench_passage3d.py --run inflow 5 1500 0.125 --geometry axisymmetric --level 1 \
        --x-start -80 --x-end 150
    python benchmarks/bench_passage3d.py --import-result FILE.h5 --cpu-s 1234 --wall-s 2345 --peak-gb 2.1 --load 5.2
    python benchmarks/bench_passage3d.py --report   # tables; bench_passage3d_*.png

Results and the commands that made them: benchmarks/README.md, "3D passage".
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
WORK = ROOT / "benchmarks" / "_work" / "passage3d"
JSON = ROOT / "benchmarks" / "bench_passage3d.json"

CHILD = r'''
import json, resource, sys, time
from rtdc_analysis.sim.errors import PassageError
from rtdc_analysis.sim.inputs import scene_from_keywords
from rtdc_analysis.sim.passage import Passage
out, kind, r, E, eta, geometry, level, extra = sys.argv[1:9]
extra = json.loads(extra)
scene = scene_from_keywords(kind, float(r), float(E), float(eta), geometry=geometry, mesh_level=int(level), **extra)
# the passage stepped here, not by simulate(): the states so far are saved every few minutes (flagged
# incomplete), so a run stopped from outside keeps them
run = Passage(scene, progress=True)
saved = time.perf_counter()
try:
    while run.step():
        if time.perf_counter() - saved > 300:
            run.result(complete=False, failure=("running", "saved while running")).save(out)
            saved = time.perf_counter()
    res = run.result()
    run.free()
except PassageError as exc:
    res = exc.partial
res.save(out)
print(json.dumps({"peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}))
'''


def _name(kind, r, E, eta, geometry, level, extra):
    tag = "_".join(f"{k}{v}" for k, v in sorted(extra.items()))
    return f"{kind}_r{r:g}_E{E:g}_eta{eta:g}_{geometry}_L{level}" + (f"_{tag}" if tag else "")


def _store(rec: dict):
    data = json.loads(JSON.read_text()) if JSON.exists() else {}
    data[rec["name"]] = rec
    JSON.write_text(json.dumps(data, indent=1))


def run_point(kind, r, E, eta, geometry, level, extra):
    WORK.mkdir(parents=True, exist_ok=True)
    name = _name(kind, r, E, eta, geometry, level, extra)
    out = WORK / f"{name}.h5"
    env = dict(os.environ)
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    log = WORK / f"{name}.log"  # the progress lines, one per step
    lock = WORK / f"{name}.lock"  # a second run of the same point would overwrite this one's saves
    try:
        lock.open("x").close()
    except FileExistsError:
        raise SystemExit(f"{name} is running already (remove {lock} if it is not)") from None
    try:
        with open(log, "w") as fh:
            proc = subprocess.run([sys.executable, "-c", CHILD, str(out), kind, str(r), str(E), str(eta), geometry,
                                   str(level), json.dumps(extra)], env=env, cwd=str(ROOT), stdout=fh,
                                  stderr=subprocess.STDOUT, text=True)
    finally:
        lock.unlink()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    lines = log.read_text().strip().splitlines()
    if proc.returncode != 0:
        raise RuntimeError(f"{name} failed:\n" + "\n".join(lines[-30:]))
    peak = json.loads(lines[-1])["peak_gb"]
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    rec = {"name": name, "file": str(out.relative_to(ROOT)), "kind": kind, "radius_um": r, "emodulus_pa": E,
           "viscosity_pa_s": eta, "geometry": geometry, "level": level, "extra": extra, "cpu_s": cpu,
           "wall_s": wall, "peak_gb": peak, "load_start": load, "load_end": os.getloadavg()[0]}
    _store(rec)
    print(f"{name}: CPU {cpu:.0f} s, wall {wall:.0f} s, peak {peak:.2f} GB, load {load:.1f}", flush=True)


def import_result(path, cpu_s, wall_s, peak_gb, load):
    """Record a result made outside this script (same simulate call, timed by the caller)."""
    from rtdc_analysis.sim.result import SimulationResult

    res = SimulationResult.load(path)
    p = res.parameters
    extra = {k: p[k] for k in ("x_start_um", "x_end_um") if k in p}
    name = _name(res.scene, p["radius_um"], p["emodulus_pa"], p["viscosity_pa_s"], p["geometry"], p["mesh_level"],
                 {"x_start_um": extra["x_start_um"], "x_end_um": extra["x_end_um"]})
    WORK.mkdir(parents=True, exist_ok=True)
    target = WORK / f"{name}.h5"
    if pathlib.Path(path).resolve() != target.resolve():
        res.save(target)
    _store({"name": name, "file": str(target.relative_to(ROOT)), "kind": res.scene, "radius_um": p["radius_um"],
            "emodulus_pa": p["emodulus_pa"], "viscosity_pa_s": p["viscosity_pa_s"], "geometry": p["geometry"],
            "level": p["mesh_level"], "extra": extra, "cpu_s": cpu_s, "wall_s": wall_s, "peak_gb": peak_gb,
            "load_start": load, "load_end": load})


def _tau_s(m):
    """τ of the Kelvin–Voigt fit of the inertia ratio after the inlet (window 10–150 µm)."""
    import numpy as np

    from rtdc_analysis.closedloop import fit_passage_curves

    fit = fit_passage_curves(m[["time_s", "x_um", "inert_ratio_raw"]], measures=("inert_ratio_sq",),
                             window_x_um=(10.0, 150.0))
    return float(fit["tau_s"].iloc[0]) if len(fit) else float(np.nan)


def report():
    import numpy as np

    from rtdc_analysis.sim.result import SimulationResult

    data = json.loads(JSON.read_text())
    runs = {}
    print(f"{'point':58s} {'done':>5s} {'x end':>7s} {'steps':>5s} {'remesh':>6s} {'CPU s':>7s} {'wall s':>7s} "
          f"{'GB':>5s} {'load':>5s} {'max|dV|':>8s} {'D end':>8s}")
    for name, rec in sorted(data.items()):
        res = SimulationResult.load(ROOT / rec["file"])
        runs[name] = (rec, res)
        m = res.measures
        p = res.parameters
        print(f"{name:58s} {str(res.complete):>5s} {m['x_um'].iloc[-1]:7.1f} {p.get('steps', 0):5d} "
              f"{p.get('remeshes', 0):6d} {rec['cpu_s']:7.0f} {rec['wall_s']:7.0f} {rec['peak_gb']:5.2f} "
              f"{rec['load_start']:5.1f} {np.max(np.abs(m['volume_change'])):8.1e} {m['deform'].iloc[-1]:8.5f}")
    # 3D against axisymmetric at the same (kind, r, E, η)
    print("\n3D against axisymmetric (D(x) on the common stretch; τ of the inertia-ratio fit)")
    for name, (rec, res) in sorted(runs.items()):
        if rec["geometry"] != "square3d":
            continue
        for other, (rec2, res2) in sorted(runs.items()):
            if rec2["geometry"] != "axisymmetric" or any(rec2[k] != rec[k] for k in
                                                         ("kind", "radius_um", "emodulus_pa", "viscosity_pa_s")):
                continue
            a, b = res2.measures, res.measures
            lo, hi = max(a["x_um"].iloc[0], b["x_um"].iloc[0]), min(a["x_um"].iloc[-1], b["x_um"].iloc[-1])
            xs = np.linspace(lo, hi, 800)
            da, db = np.interp(xs, a["x_um"], a["deform"]), np.interp(xs, b["x_um"], b["deform"])
            rel = np.abs(da / db - 1.0)
            big = db > 0.2 * db.max()
            within1 = xs[big & (rel <= 0.01)]
            within3 = xs[big & (rel <= 0.03)]
            tau3, tau2 = _tau_s(b), _tau_s(a)
            print(f"  {name} vs L{rec2['level']}: max |ΔD| {np.max(np.abs(da - db)) / db.max():.1%} of max D_3d; "
                  f"D end axi/3D − 1 {da[-1] / db[-1] - 1:+.1%}; D within 1 % on {within1.size / max(big.sum(), 1):.0%}"
                  f" of the stretch with D > 0.2 max D, within 3 % on {within3.size / max(big.sum(), 1):.0%}; "
                  f"τ 3D {tau3 * 1e3:.4f} ms, axi {tau2 * 1e3:.4f} ms ({tau2 / tau3 - 1:+.1%})")
    _passage_map_rows(runs)
    _levels(runs)
    _figures(runs)


def _passage_map_rows(runs):
    """The rows of sim.model_selection._OUR_PASSAGES: the axisymmetric passage against the finest 3D one."""
    from rtdc_analysis.sim.model_selection import passage_model_error

    print("\nmodel_selection._OUR_PASSAGES (axisymmetric level 1 against the finest complete 3D run):")
    for name, (rec, res) in sorted(runs.items()):
        if rec["geometry"] != "axisymmetric" or rec["level"] != 1 or not res.complete:
            continue
        same = [(r2, s2) for r2, s2 in runs.values() if r2["geometry"] == "square3d" and s2.complete
                and all(r2[k] == rec[k] for k in ("kind", "radius_um", "emodulus_pa", "viscosity_pa_s"))]
        if not same:
            continue
        ref = max(same, key=lambda g: g[0]["level"])[1]
        err = passage_model_error(res, ref)
        print(f"    ({rec['kind']!r}, {rec['radius_um']:g}, {rec['emodulus_pa']:g}, {rec['viscosity_pa_s']:g}, "
              f"{err['deform_error_max']:.3f}, {err['tau_error']:.3f}),")


def _curve_error(ref, other):
    """max |D_other − D_ref| over max D_ref on the common stretch of x."""
    import numpy as np

    a, b = ref.measures, other.measures
    lo, hi = max(a["x_um"].iloc[0], b["x_um"].iloc[0]), min(a["x_um"].iloc[-1], b["x_um"].iloc[-1])
    xs = np.linspace(lo, hi, 800)
    da, db = np.interp(xs, a["x_um"], a["deform"]), np.interp(xs, b["x_um"], b["deform"])
    return float(np.max(np.abs(db - da)) / np.max(da))


def _levels(runs):
    """Error against time: every run of one cell against the finest complete 3D run of that cell."""
    from rtdc_analysis.plots import new_figure

    cells = {}
    for name, (rec, res) in runs.items():
        if res.complete:
            cells.setdefault((rec["kind"], rec["radius_um"], rec["emodulus_pa"], rec["viscosity_pa_s"]), []).append(
                (rec, res))
    def tag(rec):
        return f"{'3D' if rec['geometry'] == 'square3d' else 'axisym.'} L{rec['level']}"

    rows = []
    for key, group in sorted(cells.items()):
        # the model error (against the finest 3D run) and the discretisation error (against the finest
        # run of the same geometry)
        for geometry in ("square3d", "axisymmetric"):
            refs = [g for g in group if g[0]["geometry"] == geometry]
            if not refs:
                continue
            ref_rec, ref = max(refs, key=lambda g: g[0]["level"])
            tau_ref = _tau_s(ref.measures)
            for rec, res in sorted(group, key=lambda g: (g[0]["geometry"], g[0]["level"])):
                if rec is ref_rec or (geometry == "axisymmetric" and rec["geometry"] != geometry):
                    continue
                rows.append({"cell": key, "model": tag(rec), "reference": tag(ref_rec), "cpu_s": rec["cpu_s"],
                             "d_error": _curve_error(ref, res), "tau_error": _tau_s(res.measures) / tau_ref - 1.0,
                             "ref_cpu_s": ref_rec["cpu_s"], "same_geometry": rec["geometry"] == geometry})
    if not rows:
        return
    print("\nError against the finest 3D run of the cell (model error) and against the finest run of the same "
          "geometry (discretisation error): max |ΔD| / max D; τ of the I² fit")
    for r in rows:
        kind, rad, e, eta = r["cell"]
        print(f"  {kind} r = {rad:g} µm, E = {e:g} Pa, η = {eta:g} Pa s: {r['model']:11s} vs {r['reference']}: "
              f"D {r['d_error']:6.1%}, τ {r['tau_error']:+6.1%}, CPU {r['cpu_s']:6.0f} s "
              f"(reference {r['ref_cpu_s']:.0f} s)")
    fig, axes = new_figure(1, 2, width_in=11, height_in=4.2)
    for i, key in enumerate(sorted({r["cell"] for r in rows})):
        sel = [r for r in rows if r["cell"] == key]
        for ax, col in zip(axes, ("d_error", "tau_error")):
            for r in sel:
                ax.plot(r["cpu_s"], max(abs(r[col]), 1e-4), "o", color=f"C{i}",
                        markerfacecolor=f"C{i}" if r["reference"].startswith("3D") else "none")
                ax.annotate(f"{r['model']} vs {r['reference']}", (r["cpu_s"], max(abs(r[col]), 1e-4)), fontsize=6,
                            xytext=(3, 3), textcoords="offset points")
            ax.plot([], [], "o", color=f"C{i}", label=f"{key[0]} r = {key[1]:g} µm, E = {key[2] / 1e3:g} kPa")
    axes[0].set(xscale="log", yscale="log", xlabel="CPU s per passage", ylabel="max |ΔD| / max D",
                title="D(x): filled vs the finest 3D run, open vs the same geometry")
    axes[1].set(xscale="log", yscale="log", xlabel="CPU s per passage", ylabel="|τ / τ_ref − 1|",
                title="τ (I² fit, 10–150 µm)")
    for ax in axes:
        ax.legend(fontsize=6)
    fig.savefig(ROOT / "benchmarks" / "bench_passage3d_levels.png", dpi=130)
    print("wrote benchmarks/bench_passage3d_levels.png")


def _figures(runs):
    """D(x), ΔV(x) and the surface stresses of every cell: the finest 3D run (solid) and the
    axisymmetric level 1 (dashed); one colour per cell, one legend."""
    import numpy as np
    from matplotlib.lines import Line2D

    from rtdc_analysis.plots import new_figure

    fig, axes = new_figure(1, 3, width_in=16, height_in=4.6)
    finest = {}
    for name, (rec, res) in runs.items():
        key = (rec["kind"], rec["radius_um"], rec["emodulus_pa"], rec["geometry"])
        if rec["geometry"] == "axisymmetric" and rec["level"] != 1:
            continue
        if key not in finest or rec["level"] > finest[key][0]["level"]:
            finest[key] = (rec, res)
    cells = sorted({k[:3] for k in finest})
    colours = {k: f"C{i % 10}" for i, k in enumerate(cells)}
    for (kind, r, e, geometry), (rec, res) in sorted(finest.items()):
        m = res.measures
        style = "-" if geometry == "square3d" else "--"
        colour = colours[(kind, r, e)]
        axes[0].plot(m["x_um"], m["deform"], style, color=colour, lw=1.1)
        axes[1].plot(m["x_um"], 100 * (m["volume_rot"] / (4.0 / 3.0 * np.pi * r**3) - 1.0), style, color=colour,
                     lw=1.1)
        axes[2].plot(m["x_um"], m["surface_pressure_max_pa"], style, color=colour, lw=1.1)
        axes[2].plot(m["x_um"], m["surface_shear_max_pa"], style, color=colour, lw=0.8, alpha=0.4)
    axes[0].set(xlabel="x [µm] (channel inlet at 0)", ylabel="D", title="deformation along the channel (Fig. 3.6b)")
    axes[1].set(xlabel="x [µm]", ylabel="ΔV = (V_rot − V₀)/V₀ [%]", title="rotational volume error (Fig. 3.13)")
    axes[2].set(xlabel="x [µm]", ylabel="stress [Pa]",
                title="max p − p_mean (dark), max shear (light) (Fig. 3.5)")
    handles = [Line2D([], [], color=colours[c], label=f"{c[0]} r = {c[1]:g} µm, E = {c[2] / 1e3:g} kPa")
               for c in cells]
    handles += [Line2D([], [], color="k", ls="-", label="3D (finest level)"),
                Line2D([], [], color="k", ls="--", label="axisymmetric L1")]
    axes[2].legend(handles=handles, fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.savefig(ROOT / "benchmarks" / "bench_passage3d.png", dpi=130, bbox_inches="tight")
    print("wrote benchmarks/bench_passage3d.png")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", nargs=4, metavar=("KIND", "R_UM", "E_PA", "ETA_PA_S"))
    ap.add_argument("--geometry", default="square3d", choices=["square3d", "axisymmetric"])
    ap.add_argument("--level", type=int, default=0)
    ap.add_argument("--x-start", type=float, default=None)
    ap.add_argument("--x-end", type=float, default=None)
    ap.add_argument("--import-result", metavar="FILE.h5")
    ap.add_argument("--cpu-s", type=float)
    ap.add_argument("--wall-s", type=float)
    ap.add_argument("--peak-gb", type=float)
    ap.add_argument("--load", type=float)
    ap.add_argument("--report", action="store_true")
    args = ap.parse_args()
    if args.run:
        kind, r, E, eta = args.run
        extra = {k: v for k, v in (("x_start_um", args.x_start), ("x_end_um", args.x_end)) if v is not None}
        run_point(kind, float(r), float(E), float(eta), args.geometry, args.level, extra)
    if args.import_result:
        import_result(args.import_result, args.cpu_s, args.wall_s, args.peak_gb, args.load)
    if args.report:
        report()


if __name__ == "__main__":
    main()
