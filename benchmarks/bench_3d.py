"""The square channel in 3D against the axisymmetric model and dclab's HE-3D-FEM-22 / HE-2D-FEM-22.

Parts (each appends per-point results to ``bench_3d.json``; a point already
there is not recomputed, so parts can be resumed):

``axi``      the axisymmetric stationary model (monolithic Newton) on
             r ∈ {4, 5, 6, 7} µm × E ∈ {1, 1.5, 3} kPa at ``--level``;
             dclab's HE-2D-FEM-22 returns E for our (area_um, deform).
``square3d`` the 3D quarter-duct model on the same points (``--level``,
             ``--points`` to restrict); dclab's HE-3D-FEM-22 returns E.
``refine``   one point on 3D levels 0, 1, (2): D, DOFs, memory, time.
``report``   tables (printed) and charts: ``bench_3d_cost.png`` (DOFs,
             memory, wall time against the change in D) and
             ``bench_3d_delta_deform.png`` (3D − axisymmetric ΔD, ours
             against HE-3D − HE-2D tables).

Each point runs in a fresh process (``--isolate``, default) so its peak
memory (ru_maxrss) is its own. Single-threaded (shared machine).

    python benchmarks/bench_3d.py --part axi --level 1
    python benchmarks/bench_3d.py --part square3d --level 0
    python benchmarks/bench_3d.py --part refine --radius 5 --emodulus 1500 --levels 0 1
    python benchmarks/bench_3d.py --part report
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
JSON = HERE / "bench_3d.json"
RADII_UM = (4.0, 5.0, 6.0, 7.0)
EMODULI_PA = (1000.0, 1500.0, 3000.0)


def _load():
    return json.loads(JSON.read_text()) if JSON.exists() else {"points": []}


def _append(row):
    data = _load()
    data["points"] = [p for p in data["points"] if _key(p) != _key(row)] + [row]
    JSON.write_text(json.dumps(data, indent=1))


def _key(p):
    return (p["geometry"], p["mesh_level"], p["radius_um"], p["emodulus_pa"])


def _have(geometry, level, r, e):
    return any(_key(p) == (geometry, level, r, e) and p.get("status") == "ok" for p in _load()["points"])


def run_point(geometry: str, level: int, radius_um: float, emodulus_pa: float, progress: bool = False) -> dict:
    """One stationary point; returns a JSON-able row (status 'ok' or the failure reason)."""
    import resource

    from dclab.features.emodulus import get_emodulus

    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.errors import SimulationError as FSIError

    row = {"geometry": geometry, "mesh_level": level, "radius_um": radius_um, "emodulus_pa": emodulus_pa}
    t0 = time.perf_counter()
    try:
        res = simulate("stationary", radius_um, emodulus_pa, geometry=geometry, mesh_level=level, progress=progress)
    except FSIError as exc:
        row.update(status=exc.reason, message=str(exc)[:400], wall_time_s=time.perf_counter() - t0)
        return row
    m = res.measures.iloc[0]
    p = res.parameters
    lut = "HE-3D-FEM-22" if geometry == "square3d" else "HE-2D-FEM-22"
    e_kpa = float(get_emodulus(area_um=float(m["area_um"]), deform=float(m["deform"]), medium=6.0,
                               channel_width=20.0, flow_rate=0.04, px_um=0, temperature=None, lut_data=lut))
    row.update(
        status="ok", deform=float(m["deform"]), area_um=float(m["area_um"]),
        deform_raw=float(m.get("deform_raw", np.nan)), inert_ratio_raw=float(m["inert_ratio_raw"]),
        velocity_m_s=float(m["velocity_m_s"]), volume_change=float(m["volume_change"]),
        lut=lut, lut_emodulus_pa=e_kpa * 1e3, lut_error=e_kpa * 1e3 / emodulus_pa - 1.0,
        wall_time_s=time.perf_counter() - t0, peak_rss_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        n_elements=int(p["n_elements"]), n_fluid_dofs=int(p["n_fluid_dofs"]), n_cell_dofs=int(p["n_cell_dofs"]),
        coupled_unknowns=int(p.get("coupled_unknowns", 0)),
        factorisation_gb=float(p.get("factorisation_bytes_estimate", 0.0)) / 2**30,
        continuation_steps=list(p.get("continuation_steps", [])),
        newton_iterations=int(p.get("newton_iterations", p.get("coupling_iterations", 0)) or 0),
        linear_solve_time_s=float(p.get("linear_solve_time_s", 0.0)),
    )
    return row


def _run_isolated(geometry, level, r, e):
    code = ("import json, sys; sys.path.insert(0, %r); import bench_3d; "
            "print('ROW ' + json.dumps(bench_3d.run_point(%r, %d, %r, %r)))" % (str(HERE), geometry, level, r, e))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    for line in out.stdout.splitlines():
        if line.startswith("ROW "):
            return json.loads(line[4:])
    return {"geometry": geometry, "mesh_level": level, "radius_um": r, "emodulus_pa": e,
            "status": "crashed", "message": out.stderr[-400:]}


def sweep(geometry, level, points, isolate=True):
    from tqdm import tqdm

    for r, e in tqdm(points, desc=f"{geometry} level {level}"):
        if _have(geometry, level, r, e):
            continue
        row = _run_isolated(geometry, level, r, e) if isolate else run_point(geometry, level, r, e)
        _append(row)
        msg = (f"D {row['deform']:.5f} → {row['lut']} {row['lut_emodulus_pa']:.0f} Pa ({100 * row['lut_error']:+.2f} %)"
               if row["status"] == "ok" else row["status"])
        tqdm.write(f"{geometry} L{level} r={r} E={e}: {msg}, {row.get('wall_time_s', 0):.0f} s")


def _table_deform(lut_name, area_um, emodulus_pa):
    """D of a dclab table at (area_um, E) by linear interpolation in (area, E) (NaN outside)."""
    from dclab.features.emodulus.load import load_lut
    from scipy.interpolate import griddata

    data, _ = load_lut(lut_name)
    a, d, e = data[:, 0], data[:, 1], data[:, 2]
    pts = np.column_stack([a / a.max(), e / e.max()])
    q = np.column_stack([np.atleast_1d(area_um) / a.max(), np.atleast_1d(emodulus_pa) / 1e3 / e.max()])
    return griddata(pts, d, q, method="linear")


def report():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [p for p in _load()["points"] if p.get("status") == "ok"]
    fails = [p for p in _load()["points"] if p.get("status") != "ok"]
    from rtdc_analysis.emodulus import deformation_floor
    from rtdc_analysis.emodulus import get_emodulus as our_emodulus

    # HE-3D-FEM-22 gives a rigid sphere D ≈ 1.7e-4 (HE-2D-FEM-22: 5e-6): its contours' artefact.
    # The last error column compares our D with the table less that floor.
    floors = {lut: deformation_floor(lut).floor for lut in ("HE-2D-FEM-22", "HE-3D-FEM-22")}
    print("table floors (D of a rigid sphere):", {k: f"{v:.2e}" for k, v in floors.items()})
    print("| geometry | level | r µm | E Pa | D | area µm² | table | E from table | error | error, table floor removed "
          "| time s | unknowns | peak GB |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for p in sorted(pts, key=lambda p: (p["geometry"], p["mesh_level"], p["radius_um"], p["emodulus_pa"])):
        e_floor = float(our_emodulus(np.array([p["area_um"]]), np.array([p["deform"] + floors[p["lut"]]]),
                                     lut=p["lut"], pixel_size_um=0)[0])
        p["lut_error_floor_removed"] = e_floor / p["emodulus_pa"] - 1.0
        print(f"| {p['geometry']} | {p['mesh_level']} | {p['radius_um']:g} | {p['emodulus_pa']:g} | "
              f"{p['deform']:.5f} | {p['area_um']:.2f} | {p['lut']} | {p['lut_emodulus_pa']:.0f} | "
              f"{100 * p['lut_error']:+.2f} % | {100 * p['lut_error_floor_removed']:+.2f} % | "
              f"{p['wall_time_s']:.0f} | {p.get('coupled_unknowns', 0):,} | {p.get('peak_rss_gb', 0):.2f} |")
    for p in fails:
        print(f"FAILED {p['geometry']} L{p['mesh_level']} r={p['radius_um']} E={p['emodulus_pa']}: {p['status']}")
    # 3D minus axisymmetric against the tables, at our 3D area
    axi = {(p["radius_um"], p["emodulus_pa"]): p for p in pts if p["geometry"] == "axisymmetric"}
    rows = []
    for p in pts:
        if p["geometry"] != "square3d" or (p["radius_um"], p["emodulus_pa"]) not in axi:
            continue
        q = axi[(p["radius_um"], p["emodulus_pa"])]
        d3 = _table_deform("HE-3D-FEM-22", p["area_um"], p["emodulus_pa"])[0]
        d2 = _table_deform("HE-2D-FEM-22", p["area_um"], p["emodulus_pa"])[0]
        floor_gap = floors["HE-3D-FEM-22"] - floors["HE-2D-FEM-22"]
        rows.append((p["radius_um"], p["emodulus_pa"], p["mesh_level"], p["deform"] - q["deform"], d3 - d2,
                     d3 - d2 - floor_gap))
    if rows:
        print("\n| r µm | E Pa | 3D level | ΔD ours (3D − axi) | ΔD tables (HE-3D − HE-2D at our area) "
              "| ΔD tables, floors removed |")
        print("| ---: | ---: | ---: | ---: | ---: | ---: |")
        for r, e, lvl, ours, tab, tab_nf in rows:
            print(f"| {r:g} | {e:g} | {lvl} | {ours:+.5f} | {tab:+.5f} | {tab_nf:+.5f} |")
        fig, ax = plt.subplots(figsize=(5, 4))
        ours = np.array([x[3] for x in rows])
        tab = np.array([x[4] for x in rows])
        tab_nf = np.array([x[5] for x in rows])
        ax.scatter(tab, ours, c=[x[0] for x in rows], cmap="viridis", marker="o", label="tables as shipped")
        sc = ax.scatter(tab_nf, ours, c=[x[0] for x in rows], cmap="viridis", marker="x",
                        label="tables, floors removed")
        fig.colorbar(sc, ax=ax, label="cell radius r [µm]")
        ax.legend(fontsize=8)
        lim = [min(ours.min(), np.nanmin(tab_nf), 0) * 1.1, max(ours.max(), np.nanmax(tab), 0) * 1.1]
        ax.plot(lim, lim, "k--", lw=0.8)
        ax.set_xlabel("ΔD tables: HE-3D-FEM-22 − HE-2D-FEM-22")
        ax.set_ylabel("ΔD ours: 3D − axisymmetric")
        ax.set_title("square channel vs axisymmetric model")
        fig.tight_layout()
        fig.savefig(HERE / "bench_3d_delta_deform.png", dpi=120)
    refine = [p for p in pts if p["geometry"] == "square3d" and p.get("refine")]
    three = sorted([p for p in pts if p["geometry"] == "square3d"], key=lambda p: p["mesh_level"])
    if three:
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
        for ax, key, label in zip(axes, ("coupled_unknowns", "peak_rss_gb", "wall_time_s"),
                                  ("coupled unknowns", "peak memory [GiB]", "wall time [s]")):
            for lvl in sorted({p["mesh_level"] for p in three}):
                sel = [p for p in three if p["mesh_level"] == lvl]
                ax.scatter([abs(p["lut_error_floor_removed"]) * 100 for p in sel], [p[key] for p in sel],
                           label=f"level {lvl}")
            ax.set_xlabel("|E from HE-3D-FEM-22 (floor removed) / E − 1| [%]")
            ax.set_ylabel(label)
            ax.set_yscale("log")
        axes[0].legend()
        fig.suptitle("3D quarter duct: cost against accuracy (2-core machine, 1 thread)")
        fig.tight_layout()
        fig.savefig(HERE / "bench_3d_cost.png", dpi=120)
    return refine


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=("axi", "square3d", "refine", "report"), required=True)
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--radius", type=float, default=5.0)
    ap.add_argument("--emodulus", type=float, default=1500.0)
    ap.add_argument("--points", type=str, default=None, help="r:E pairs, e.g. 4:3000,5:1500")
    ap.add_argument("--no-isolate", action="store_true")
    ap.add_argument("--single", action="store_true", help="one point (--radius, --emodulus, --level) in this "
                    "process with a progress log")
    args = ap.parse_args(argv)
    points = [(r, e) for r in RADII_UM for e in EMODULI_PA]
    if args.points:
        points = [tuple(float(v) for v in s.split(":")) for s in args.points.split(",")]
    if args.single:
        geometry = "square3d" if args.part in ("square3d", "refine") else "axisymmetric"
        row = run_point(geometry, args.level, args.radius, args.emodulus, progress=True)
        row["refine"] = args.part == "refine"
        _append(row)
        print(row)
        return
    if args.part == "axi":
        sweep("axisymmetric", args.level, points, isolate=not args.no_isolate)
    elif args.part == "square3d":
        sweep("square3d", args.level, points, isolate=not args.no_isolate)
    elif args.part == "refine":
        for lvl in args.levels:
            sweep("square3d", lvl, [(args.radius, args.emodulus)], isolate=not args.no_isolate)
    report()


if __name__ == "__main__":
    main()
