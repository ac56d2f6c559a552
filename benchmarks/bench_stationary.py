"""Stationary cell in the channel: accuracy against cost, our LUT against HE-2D-FEM-22, stability map.

Parts (run all, or pick with --part):

``convergence``  D of one cell on mesh levels 0–3 with Stokes and Navier–Stokes;
                 error against the finest level (and Richardson) vs wall time:
                 ``bench_stationary_error_vs_time.png``.
``lut``          r ∈ {4, 5, 6, 7} µm × E ∈ {1, 1.5, 3} kPa on the production mesh;
                 dclab's get_emodulus on HE-2D-FEM-22 (the seed authors' COMSOL
                 table) returns E for our (area_um, deform); our isoelastics over
                 theirs: ``bench_stationary_isoelastics.png``.
``stability``    a coarse (r, E) grid with soft and large cells: which points
                 converge and why the others stop: ``bench_stationary_stability.png``.

Results go to ``bench_stationary.json`` next to this script.

    python benchmarks/bench_stationary.py --part convergence
    python benchmarks/bench_stationary.py --part lut --processes 2
    python benchmarks/bench_stationary.py --part stability --processes 2
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
JSON = HERE / "bench_stationary.json"


def _load():
    return json.loads(JSON.read_text()) if JSON.exists() else {}


def _save(key, value):
    data = _load()
    data[key] = value
    JSON.write_text(json.dumps(data, indent=1))


def convergence(radius_um=5.0, emodulus_pa=1500.0, levels=(0, 1, 2, 3)):
    from rtdc_analysis.sim import simulate

    rows = []
    for inertia in (False, True):
        for level in levels:
            t0 = time.perf_counter()
            res = simulate("stationary", radius_um, emodulus_pa, mesh_level=level, inertia=inertia)
            dt = time.perf_counter() - t0
            m = res.measures.iloc[0]
            rows.append({"level": level, "inertia": inertia, "deform": float(m["deform"]),
                         "area_um": float(m["area_um"]), "velocity_m_s": float(m["velocity_m_s"]),
                         "volume_change": float(m["volume_change"]), "wall_time_s": dt,
                         "n_elements": res.parameters["n_elements"],
                         "newton_iterations": res.parameters["newton_iterations"]})
            print(f"level {level} {'NS    ' if inertia else 'Stokes'}: D = {m['deform']:.6f}, "
                  f"A = {m['area_um']:.4f} µm², U = {m['velocity_m_s']:.5f} m/s, {dt:6.1f} s, "
                  f"{res.parameters['n_elements']} elements")
    finest = max(levels)
    ref = {ins: next(r for r in rows if r["level"] == finest and r["inertia"] == ins) for ins in (False, True)}
    # Richardson from the three finest Stokes levels (observed order)
    d = [next(r["deform"] for r in rows if r["level"] == lv and not r["inertia"]) for lv in levels[-3:]]
    order = np.log2(abs(d[0] - d[1]) / max(abs(d[1] - d[2]), 1e-300))
    d_extra = d[2] + (d[2] - d[1]) / (2**order - 1)
    print(f"\nobserved order of D in h: {order:.2f}; Richardson D = {d_extra:.6f}")
    print(f"\n{'level':>5} {'model':>7} {'D':>10} {'err vs L' + str(finest):>12} {'err vs Rich.':>13} "
          f"{'time s':>8} {'time ratio':>11}")
    t_ref = ref[False]["wall_time_s"]
    for r in rows:
        r["error_vs_finest"] = abs(r["deform"] - ref[r["inertia"]]["deform"]) / ref[r["inertia"]]["deform"]
        r["error_vs_richardson"] = abs(r["deform"] - d_extra) / d_extra
        print(f"{r['level']:>5} {'NS' if r['inertia'] else 'Stokes':>7} {r['deform']:10.6f} "
              f"{r['error_vs_finest']:12.2e} {r['error_vs_richardson']:13.2e} {r['wall_time_s']:8.1f} "
              f"{r['wall_time_s'] / t_ref:11.3f}")
    ns_change = [(r["level"], (r["deform"] - s["deform"]) / s["deform"]) for r in rows if r["inertia"]
                 for s in rows if not s["inertia"] and s["level"] == r["level"]]
    print("Navier–Stokes vs Stokes, relative change of D per level:",
          ", ".join(f"L{lv}: {c:+.2e}" for lv, c in ns_change))
    _save("convergence", {"radius_um": radius_um, "emodulus_pa": emodulus_pa, "rows": rows,
                          "observed_order": float(order), "richardson_deform": float(d_extra),
                          "navier_stokes_change": ns_change})

    _plot_convergence(_load()["convergence"])


def _plot_convergence(data):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = data["rows"]
    fig, ax = plt.subplots(figsize=(6.2, 4.4))
    for ins, style in ((False, "o-"), (True, "s--")):
        sel = [r for r in rows if r["inertia"] == ins]
        err = [max(r["error_vs_richardson"], 1e-6) for r in sel]
        ax.loglog([r["wall_time_s"] for r in sel], err, style,
                  label="Navier–Stokes (floor: inertia changes D by +0.08 %)" if ins else "Stokes")
        for r, e in zip(sel, err):
            ax.annotate(f"L{r['level']}", (r["wall_time_s"], e), textcoords="offset points", xytext=(4, 4),
                        fontsize=8)
    ax.axhline(0.01, color="grey", lw=0.8, ls=":")
    ax.axvline(30, color="grey", lw=0.8, ls=":")
    ax.text(31, 0.011, "goal: 1 % in ≤ 30 s", fontsize=7, color="grey")
    ax.set_xlabel("wall time per stationary point [s] (shared 2-core machine, 1 thread)")
    ax.set_ylabel("|D − D_Richardson(Stokes)| / D")
    ax.set_title(f"stationary cell r = {data['radius_um']:g} µm, E = {data['emodulus_pa'] / 1e3:g} kPa, "
                 "mesh levels L0–L3")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "bench_stationary_error_vs_time.png", dpi=120)
    print("chart:", HERE / "bench_stationary_error_vs_time.png")


def _he_2d_fem_22():
    from rtdc_analysis.io.lut import read_lut

    return read_lut("HE-2D-FEM-22")


def lut(processes=2, level=2, radii=(4.0, 5.0, 6.0, 7.0), moduli=(1000.0, 1500.0, 3000.0)):
    from dclab.features.emodulus import get_emodulus

    from rtdc_analysis.sim.lutgen import generate_lut

    t0 = time.perf_counter()
    pts = generate_lut(radii, moduli, processes=processes, mesh_level=level)
    wall = time.perf_counter() - t0
    ok = pts["status"] == "ok"
    e_dclab = np.full(len(pts), np.nan)
    if ok.any():
        e_dclab[ok.to_numpy()] = get_emodulus(
            area_um=pts.loc[ok, "area_um"].to_numpy(), deform=pts.loc[ok, "deform"].to_numpy(), medium=6.0,
            channel_width=20.0, flow_rate=0.04, px_um=0, temperature=None, lut_data="HE-2D-FEM-22") * 1e3
    pts["emodulus_dclab_pa"] = e_dclab
    pts["emodulus_error"] = e_dclab / pts["emodulus_pa"] - 1.0
    print(f"\n{'r µm':>5} {'E Pa':>7} {'status':>7} {'area_um':>9} {'deform':>9} {'E dclab':>9} {'error':>8} "
          f"{'vol.chg':>9} {'time s':>7}  reason")
    for _, r in pts.iterrows():
        print(f"{r['radius_um']:5.1f} {r['emodulus_pa']:7.0f} {r['status']:>7} {r.get('area_um', np.nan):9.3f} "
              f"{r.get('deform', np.nan):9.5f} {r['emodulus_dclab_pa']:9.1f} {r['emodulus_error']:+8.2%} "
              f"{r.get('volume_change', np.nan):9.1e} {r['wall_time_s']:7.1f}  {r['reason']}")
    good = pts[ok]
    print(f"max |E error| over converged points: {np.nanmax(np.abs(good['emodulus_error'])):.2%} "
          f"({int(ok.sum())}/{len(pts)} converged); total {wall:.0f} s on {processes} processes")
    _save("lut", {"level": level, "wall_time_s": wall, "points": json.loads(pts.to_json(orient="records"))})
    _plot_isoelastics(pts)


def _plot_isoelastics(pts):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.tri as mtri

    he = _he_2d_fem_22()
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    tri = mtri.Triangulation(he.area_um / he.area_um.max(), he.deform / he.deform.max())
    levels = sorted(set(pts["emodulus_pa"] / 1e3))
    colours = plt.cm.viridis(np.linspace(0, 0.85, len(levels)))
    # their isoelastics: contour lines of E on the table's own triangulation
    grid_a = np.linspace(he.area_um.min(), 180, 300)
    grid_d = np.linspace(0, 0.06, 300)
    A, D = np.meshgrid(grid_a, grid_d)
    interp = mtri.LinearTriInterpolator(tri, he.emodulus_kpa)
    E = interp(A / he.area_um.max(), D / he.deform.max())
    _ = ax.contour(A, D, E, levels=levels, colors=colours, linewidths=1.0, linestyles="--")
    for lv, col in zip(levels, colours):
        sel = pts[(pts["emodulus_pa"] / 1e3 == lv) & (pts["status"] == "ok")].sort_values("radius_um")
        ax.plot(sel["area_um"], sel["deform"], "o-", color=col, label=f"ours, E = {lv:g} kPa")
    ax.plot([], [], "k--", lw=1.0, label="HE-2D-FEM-22 (dclab)")
    ax.set_xlabel("area_um [µm²]")
    ax.set_ylabel("deform")
    ax.set_xlim(30, 180)
    ax.set_ylim(0, 0.06)
    ax.legend(fontsize=8)
    ax.set_title("isoelastics: our stationary simulator over HE-2D-FEM-22")
    fig.tight_layout()
    fig.savefig(HERE / "bench_stationary_isoelastics.png", dpi=120)
    print("chart:", HERE / "bench_stationary_isoelastics.png")


def stability(processes=2, level=1, radii=(4.0, 5.0, 6.0, 7.0, 8.0), moduli=(600.0, 1000.0, 1500.0, 3000.0)):
    from rtdc_analysis.sim.lutgen import generate_lut

    t0 = time.perf_counter()
    pts = generate_lut(radii, moduli, processes=processes, mesh_level=level)
    wall = time.perf_counter() - t0
    print(f"\n{'r µm':>5} {'E Pa':>7} {'status':>7} {'deform':>9} {'λ reached':>10} {'time s':>7}  reason")
    for _, r in pts.iterrows():
        print(f"{r['radius_um']:5.1f} {r['emodulus_pa']:7.0f} {r['status']:>7} {r.get('deform', np.nan):9.5f} "
              f"{r.get('last_converged_lambda', np.nan):10.3f} {r['wall_time_s']:7.1f}  {r['reason']}")
    print(f"total {wall:.0f} s on {processes} processes")
    _save("stability", {"level": level, "wall_time_s": wall, "points": json.loads(pts.to_json(orient="records"))})
    _plot_stability(pts, level)


def _plot_stability(pts, level):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 5.0))
    marks = {"ok": ("o", "tab:green"), "cell touches wall": ("^", "tab:red"),
             "inverted fluid element": ("s", "tab:orange"), "inverted cell element": ("D", "tab:purple"),
             "coupling did not converge": ("x", "tab:brown"), "solid Newton diverged": ("v", "tab:pink"),
             "fluid Newton diverged": ("<", "tab:blue")}
    for key, (mk, col) in marks.items():
        sel = pts[(pts["status"] == "ok")] if key == "ok" else pts[(pts["status"] != "ok") & (pts["reason"] == key)]
        if len(sel):
            ax.scatter(sel["radius_um"], sel["emodulus_pa"] / 1e3, marker=mk, color=col, s=70,
                       label="converged" if key == "ok" else key)
    other = pts[(pts["status"] != "ok") & ~pts["reason"].isin(list(marks))]
    if len(other):
        ax.scatter(other["radius_um"], other["emodulus_pa"] / 1e3, marker="*", color="k", s=70, label="other")
    for _, r in pts[pts["status"] == "ok"].iterrows():
        ax.annotate(f"{r['deform']:.3f}", (r["radius_um"], r["emodulus_pa"] / 1e3), textcoords="offset points",
                    xytext=(5, 4), fontsize=7)
    ax.set_yscale("log")
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    ax.set_yticks(sorted(set(pts["emodulus_pa"] / 1e3)))
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xlim(pts["radius_um"].min() - 0.5, pts["radius_um"].max() + 0.8)
    ax.set_xlabel("cell radius [µm]")
    ax.set_ylabel("Young's modulus [kPa]")
    ax.set_title(f"stationary solver: converged points (D annotated), mesh level {level}")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3)
    fig.tight_layout()
    fig.savefig(HERE / "bench_stationary_stability.png", dpi=120)
    print("chart:", HERE / "bench_stationary_stability.png")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--part", choices=["convergence", "lut", "stability", "all", "replot"], default="all",
                   help="replot: redraw the charts from bench_stationary.json")
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--level", type=int, default=None, help="mesh level for lut/stability")
    a = p.parse_args()
    if a.part == "replot":
        import pandas as pd

        data = _load()
        _plot_convergence(data["convergence"])
        _plot_isoelastics(pd.DataFrame(data["lut"]["points"]))
        if "stability" in data:
            _plot_stability(pd.DataFrame(data["stability"]["points"]), data["stability"]["level"])
        return
    if a.part in ("convergence", "all"):
        convergence()
    if a.part in ("lut", "all"):
        lut(a.processes, level=2 if a.level is None else a.level)
    if a.part in ("stability", "all"):
        stability(a.processes, level=1 if a.level is None else a.level)


if __name__ == "__main__":
    main()
