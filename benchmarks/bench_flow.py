"""Developed flow and chip flow: error against cost (issue #3).

Run from the repository root:

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_flow.py

Four parts, each ours vs a reference measured side by side in this run:

1. developed duct flow (20 × 20 µm, 0.04 µl/s, seed fluid): mesh size against
   time and error; the reference is the same solver on a much finer mesh
   (cells = 64) and, for n = 1, the classical series solution.
2. assembly of the 3D Navier–Stokes Jacobian: vectorised (ours) against
   scikit-fem's per-pair forms (same weak form).
3. linear solvers on one 3D Taylor–Hood Navier–Stokes Newton system of the
   seed chip: SuperLU vs PARDISO vs AMG-preconditioned GMRES, each in a fresh
   process that only loads the saved system and solves it (so the peak memory
   is the solver's).
4. chip flow: the depth-averaged and axisymmetric models and coarse 3D runs
   against the finest 3D run: ROI inflow profile, centreline velocity and
   pressure drops against time and memory (each run in its own process).

Writes benchmarks/bench_flow_duct.png and benchmarks/bench_flow_chip.png and
prints the tables; ``--quick`` uses smaller meshes (a smoke test).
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

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent


def rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def best_time(fn, repeat=3):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


# -- 1. developed duct flow -------------------------------------------------------------------

def series_duct(width, height, mu, G, terms=400):
    a, b = width / 2, height / 2
    i = np.arange(1, 2 * terms, 2, dtype=float)
    x = i * np.pi * b / (2 * a)
    sech = 2 * np.exp(-x) / (1 + np.exp(-2 * x))
    u0 = 16 * a**2 * G / (mu * np.pi**3) * np.sum((-1) ** ((i - 1) / 2) * (1 - sech) / i**3)
    Q = 4 * b * a**3 * G / (3 * mu) * (1 - 192 * a / (np.pi**5 * b) * np.sum(np.tanh(x) / i**5))
    return u0, Q


def bench_duct(quick):
    from rtdc_analysis.sim.flow import developed_flow

    developed_flow(cells=4)  # imports and caches outside the timings
    cells_list = [3, 4, 6, 8, 12, 16] + ([] if quick else [24, 32])
    ref_cells = 32 if quick else 64
    t_ref, ref = best_time(lambda: developed_flow(cells=ref_cells), repeat=1)
    rows = []
    for c in cells_list:
        t, f = best_time(lambda: developed_flow(cells=c))
        rows.append(dict(cells=c, dofs=f.n_dofs, time_s=t, newton=f.newton_iterations,
                         err_umax=abs(f.u_max_m_s / ref.u_max_m_s - 1), err_G=abs(f.dp_dx_pa_m / ref.dp_dx_pa_m - 1),
                         err_wall=abs(f.wall_shear_rate_s / ref.wall_shear_rate_s - 1), u_max=f.u_max_m_s))
    # Newtonian against the series (independent reference)
    t_ser, (u0, Qs) = best_time(lambda: series_duct(20e-6, 20e-6, 1e-3, 1.0))
    newt = []
    for c in (4, 8, 16):
        t, f = best_time(lambda: developed_flow(n=1.0, consistency_pa_sn=1e-3, cells=c))
        G = 0.04e-9 / Qs
        newt.append(dict(cells=c, time_s=t, err_umax=abs(f.u_max_m_s / (u0 * G) - 1), err_G=abs(f.dp_dx_pa_m / G - 1)))
    print("\n## 1. Developed duct flow, 20 × 20 µm, 0.04 µl/s, m = 0.4057 Pa s^n, n = 0.6039")
    print(f"reference: cells = {ref_cells}, {ref.n_dofs} DOFs, {t_ref:.2f} s: u_max = {ref.u_max_m_s:.6f} m/s, "
          f"dp/dx = {ref.dp_dx_pa_m:.5e} Pa/m, mean wall shear rate = {ref.wall_shear_rate_s:.5e} 1/s, "
          f"η_app = {ref.apparent_viscosity_pa_s * 1e3:.3f} mPa s")
    print("| cells/half-width | DOFs | time [s] | time / reference | Newton its | u_max [m/s] | err u_max | "
          "err dp/dx | err wall shear |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['cells']} | {r['dofs']} | {r['time_s']:.3f} | {r['time_s'] / t_ref:.3f} | {r['newton']} | "
              f"{r['u_max']:.5f} | {r['err_umax']:.1e} | {r['err_G']:.1e} | {r['err_wall']:.1e} |")
    ok = [r for r in rows if r["err_umax"] < 5e-5]
    if ok:
        print(f"4-digit centre velocity (error < 5e-5): cells = {ok[0]['cells']}, {ok[0]['time_s']:.3f} s "
              f"(goal ≤ 0.2 s): u_max = {ok[0]['u_max']:.4f} m/s")
    print(f"\nNewtonian (n = 1) against the series solution (series: {t_ser * 1e3:.2f} ms):")
    print("| cells | time [s] | err u_max | err dp/dx |")
    print("|---|---|---|---|")
    for r in newt:
        print(f"| {r['cells']} | {r['time_s']:.3f} | {r['err_umax']:.1e} | {r['err_G']:.1e} |")
    return dict(rows=rows, newtonian=newt, t_ref=t_ref, ref_cells=ref_cells)


# -- 2. assembly ------------------------------------------------------------------------------

def bench_assembly(quick):
    import skfem

    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid, taylor_hood_basis

    n = 5 if quick else 8
    mesh = skfem.MeshTet.init_tensor(*(np.linspace(0, 20e-6, n + 1),) * 3)
    basis = taylor_hood_basis(mesh)
    ns = NavierStokesForms(PowerLawFluid(), "cartesian")
    x = np.random.default_rng(0).standard_normal(basis.N) * 0.1
    ns.assemble(basis, x)  # pattern and shape-function caches
    t_vec, (Jv, Rv) = best_time(lambda: ns.assemble(basis, x))
    t_frm, (Jf, Rf) = best_time(lambda: ns.assemble(basis, x, method="forms"), repeat=1)
    diff = abs(Jv - Jf).max() / abs(Jf).max()
    print(f"\n## 2. Assembly of the 3D Newton system ({mesh.nelements} P2/P1 tetrahedra, {basis.N} DOFs)")
    print("| assembler | time [s] | ratio |")
    print("|---|---|---|")
    print(f"| vectorised (ours) | {t_vec:.3f} | 1 |")
    print(f"| scikit-fem per-pair forms (reference) | {t_frm:.3f} | {t_frm / t_vec:.1f} |")
    print(f"max |J_vec − J_forms| / max |J| = {diff:.1e}")
    return dict(t_vec=t_vec, t_forms=t_frm, elements=mesh.nelements, dofs=basis.N, diff=diff)


# -- 3. linear solvers (workers) ------------------------------------------------------------------

def _chip_newton_system(cells, geometry_name):
    """A power-law Newton system of the 3D chip (condensed), as solve_chip_flow builds it."""
    from rtdc_analysis.sim.chip import solve_chip_flow
    from rtdc_analysis.sim.fluid import NavierStokesForms, PowerLawFluid, velocity_dofs
    from rtdc_analysis.sim.geometry import ChipGeometry

    g = small_geometry() if geometry_name == "small" else ChipGeometry()
    f = solve_chip_flow(g, "3d", channel_cells=cells, far_factor=4 if geometry_name == "small" else 8)
    ns = NavierStokesForms(PowerLawFluid(), "cartesian")
    basis = f.basis
    state = f.x * 0.9  # a state near the solution: a typical late Newton step
    J, R = ns.assemble(basis, state)
    fixed = np.concatenate([velocity_dofs(basis, name) for name in ("wall", "sample_inlet", "sheath_inlet")]
                           + [velocity_dofs(basis, "outlet", [1, 2]), velocity_dofs(basis, "symmetry_y", 1),
                              velocity_dofs(basis, "symmetry_z", 2)])
    I = np.setdiff1d(np.arange(basis.N), fixed)
    iu, ip = basis.split_indices()
    comp = np.zeros(basis.N, dtype=int)
    for k in range(3):
        comp[velocity_dofs(basis, None, k)] = k
    B = np.stack([comp[iu] == k for k in range(3)], axis=1).astype(float)
    return J[I][:, I].tocsr(), -R[I], iu, ip, ns.assemble_schur(basis, state).tocsr(), B, I


def worker_system(cells, geometry_name, path):
    import scipy.sparse as sp

    A, b, iu, ip, schur, B, I = _chip_newton_system(int(cells), geometry_name)
    sp.save_npz(path + "_A.npz", A)
    sp.save_npz(path + "_S.npz", schur)
    np.savez(path + "_rest.npz", b=b, iu=iu, ip=ip, B=B, I=I)
    print(json.dumps(dict(n=A.shape[0], nnz=A.nnz)))


def worker_solver(method, path):
    """Load the saved system and solve it: this process's peak memory is the solver's."""
    import scipy.sparse as sp

    from rtdc_analysis.sim.solvers import SaddlePoint, solve_linear

    A = sp.load_npz(path + "_A.npz").tocsr()
    rest = np.load(path + "_rest.npz")
    b = rest["b"]
    saddle = SaddlePoint(rest["iu"], rest["ip"], sp.load_npz(path + "_S.npz"), near_nullspace=rest["B"])
    saddle = saddle.restricted(rest["I"])
    base = rss_mb()
    info = {}
    t = time.perf_counter()
    x = solve_linear(A, b, method, saddle_point=saddle if method == "amg-krylov" else None, rtol=1e-8, info=info)
    dt = time.perf_counter() - t
    res = float(np.linalg.norm(A @ x - b) / np.linalg.norm(b))
    np.save(path + f"_x_{method}.npy", x)
    print(json.dumps(dict(method=method, n=A.shape[0], nnz=A.nnz, time_s=dt, residual=res,
                          peak_rss_mb=rss_mb(), rss_before_mb=base, iterations=info.get("iterations"))))


def run_worker(args, env_extra=None):
    env = dict(os.environ)
    env.update(env_extra or {})
    out = subprocess.run([sys.executable, __file__, "--worker", *map(str, args)], capture_output=True, text=True,
                         env=env)
    if out.returncode != 0:
        raise RuntimeError(f"worker {args} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_solvers(quick, tmp, cells=None):
    geometry_name = "small" if quick else "seed"
    cells = (1 if quick else 2) if cells is None else cells
    path = str(tmp / "system")
    sysinfo = run_worker(["system", cells, geometry_name, path])
    rows, sols = [], {}
    for method in ("superlu", "pardiso", "amg-krylov"):
        r = run_worker(["solver", method, path])
        rows.append(r)
        sols[method] = np.load(path + f"_x_{method}.npy")
    ref = sols["superlu"]
    print(f"\n## 3. Linear solvers, one 3D Navier–Stokes Newton system of the {geometry_name} chip, "
          f"{cells} P2 cells per channel half-width ({sysinfo['n']} unknowns, {sysinfo['nnz']} entries)")
    print("| solver | time [s] | time / SuperLU | memory of the solve [MB] | rel. residual | "
          "max |x − x_SuperLU| / max |x| | Krylov its |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        d = np.max(np.abs(sols[r["method"]] - ref)) / np.max(np.abs(ref))
        r["diff"] = float(d)
        print(f"| {r['method']} | {r['time_s']:.2f} | {r['time_s'] / rows[0]['time_s']:.2f} | "
              f"{r['peak_rss_mb'] - r['rss_before_mb']:.0f} | {r['residual']:.1e} | {d:.1e} | "
              f"{r['iterations'] or ''} |")
    return rows


# -- 4. chip models (workers) -----------------------------------------------------------------------

def small_geometry():
    from rtdc_analysis.sim.geometry import ChipGeometry

    return ChipGeometry(channel_length_um=80.0, taper_length_um=40.0, reservoir_width_um=100.0,
                        reservoir_length_um=60.0, sample_inlet_width_um=20.0, sample_inlet_length_um=30.0,
                        sheath_inlet_width_um=20.0, sheath_inlet_length_um=30.0, sheath_inlet_offset_um=20.0,
                        outlet_reservoir_length_um=40.0, roi_x_um=(-30.0, 110.0))


def worker_chip(model, cells, krylov, geometry_name):
    from rtdc_analysis.sim.chip import comparison_samples, solve_chip_flow
    from rtdc_analysis.sim.geometry import ChipGeometry

    g = small_geometry() if geometry_name == "small" else ChipGeometry()
    t = time.perf_counter()
    f = solve_chip_flow(g, model, channel_cells=int(cells), krylov=krylov == "krylov")
    total = time.perf_counter() - t
    s = comparison_samples(f)
    s["cells"] = int(cells)
    s["krylov"] = krylov == "krylov"
    s["total_time_s"] = total
    s["cost"]["peak_rss_mb"] = rss_mb()
    print(json.dumps(s))


def bench_chip(quick, runs_3d):
    geometry_name = "small" if quick else "seed"
    runs = [("axisymmetric", 4, "direct"), ("axisymmetric", 8, "direct"), ("depth-averaged", 3, "direct"),
            ("depth-averaged", 6, "direct")]
    runs += [("3d", c, k) for c, k in runs_3d]
    samples = {}
    for model, cells, kr in runs:
        name = f"{model} c{cells}" + (" krylov" if kr == "krylov" else "")
        print(f"  running {name} ...", flush=True)
        samples[name] = run_worker(["chip", model, cells, kr, geometry_name])
    ref_name = [n for n in samples if n.startswith("3d")][-1]
    from rtdc_analysis.sim.chip import compare_samples

    cmp = compare_samples(samples, ref_name)
    print(f"\n## 4. Chip flow ({'small test chip' if quick else 'seed chip, 300 µm channel'}), reference: {ref_name}")
    print("| model | DOFs | time [s] | peak RSS [MB] | err ROI profile (y) | err ROI profile (z) | err centreline u | "
          "err Δp ROI | err Δp channel | u_max channel [m/s] | outlet Q [µl/s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, m in cmp.items():
        c = m["cost"]
        print(f"| {name} | {c['n_dofs']} | {m['total_time_s']:.1f} | {c['peak_rss_mb']:.0f} | {m['err_roi_y']:.3f} | "
              f"{m['err_roi_z']:.3f} | {m['err_axis']:.3f} | {m['err_dp_roi']:+.3f} | {m['err_dp_channel']:+.3f} | "
              f"{m['u_max_channel_m_s']:.4f} | {m['outlet_flow_ul_s']:.4f} |")
    return cmp, ref_name


# -- charts --------------------------------------------------------------------------------------------

def chart_duct(duct, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = duct["rows"]
    t = [r["time_s"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for key, label in (("err_umax", "centre velocity"), ("err_G", "dp/dx"), ("err_wall", "mean wall shear rate")):
        ax.loglog(t, [max(r[key], 1e-12) for r in rows], "o-", label=label)
        for r in rows:
            if key == "err_umax":
                ax.annotate(str(r["cells"]), (r["time_s"], max(r[key], 1e-12)), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
    ax.axhline(5e-5, color="grey", ls=":", lw=1)
    ax.axvline(0.2, color="grey", ls="--", lw=1)
    ax.text(0.21, 1e-2, "0.2 s goal", fontsize=8, color="grey")
    ax.text(t[0], 6e-5, "4 digits", fontsize=8, color="grey")
    ax.set_xlabel("wall time per solve [s]")
    ax.set_ylabel(f"relative error vs cells = {duct['ref_cells']}")
    ax.set_title("Developed power-law duct flow, 20×20 µm, 0.04 µl/s\n(labels: P2 cells per half-width)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def chart_chip(cmp, ref_name, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    ax = axes[0, 0]
    markers = {"axisymmetric": "s", "depth-averaged": "^", "3d": "o"}
    for name, m in cmp.items():
        if name == ref_name:
            continue
        model = m["model"]
        ax.loglog(m["total_time_s"], max(m["err_roi_y"], 1e-4), markers[model], ms=8, label=f"{name}: ROI profile")
        ax.loglog(m["total_time_s"], max(abs(m["err_dp_roi"]), 1e-4), markers[model], ms=8, mfc="none",
                  label=f"{name}: Δp ROI")
    ax.set_xlabel("wall time [s]")
    ax.set_ylabel(f"error vs {ref_name}")
    ax.set_title("what each model costs and gets wrong")
    ax.legend(fontsize=6, ncol=2)
    ax = axes[0, 1]
    for name, m in cmp.items():
        ax.plot(m["x_axis_um"], m["u_axis_m_s"], label=name, lw=2 if name == ref_name else 1)
    ax.set_xlabel("x [µm]")
    ax.set_ylabel("centreline u_x [m/s]")
    ax.set_title("centreline velocity through the chip")
    ax.legend(fontsize=7)
    ax = axes[1, 0]
    for name, m in cmp.items():
        ax.plot(m["y_profile_um"], m["u_roi_y_m_s"], label=name, lw=2 if name == ref_name else 1)
    ax.set_xlabel("y [µm] (z = 0)")
    ax.set_ylabel("u_x on the ROI inflow plane [m/s]")
    ax.set_title("ROI inflow profile across the width")
    ax = axes[1, 1]
    for name, m in cmp.items():
        ax.plot(m["z_profile_um"], m["u_roi_z_m_s"], label=name, lw=2 if name == ref_name else 1)
    ax.set_xlabel("z [µm] (y = 0)")
    ax.set_ylabel("u_x on the ROI inflow plane [m/s]")
    ax.set_title("ROI inflow profile across the depth")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small meshes (smoke test)")
    p.add_argument("--skip", nargs="*", default=[], choices=["duct", "assembly", "solvers", "chip"])
    p.add_argument("--chip-3d", nargs="*", default=None, metavar="CELLS[:krylov]",
                   help="3D chip runs, last = reference (default: 1 2 3; quick: 1 2)")
    p.add_argument("--solver-cells", type=int, default=None,
                   help="P2 cells per channel half-width of the 3D system of part 3 (default 2; quick: 1)")
    p.add_argument("--worker", nargs="*", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        kind, *rest = args.worker
        if kind == "system":
            return worker_system(*rest)
        if kind == "solver":
            return worker_solver(*rest)
        if kind == "chip":
            return worker_chip(*rest)
        raise SystemExit(f"unknown worker {kind}")
    import tempfile

    print(f"bench_flow.py — {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} CPUs, "
          f"OMP/MKL threads = {os.environ.get('OMP_NUM_THREADS', 'unset')}/"
          f"{os.environ.get('MKL_NUM_THREADS', 'unset')}")
    if "duct" not in args.skip:
        duct = bench_duct(args.quick)
        chart_duct(duct, HERE / "bench_flow_duct.png")
    if "assembly" not in args.skip:
        bench_assembly(args.quick)
    with tempfile.TemporaryDirectory() as tmp:
        if "solvers" not in args.skip:
            bench_solvers(args.quick, pathlib.Path(tmp), args.solver_cells)
    if "chip" not in args.skip:
        spec = args.chip_3d if args.chip_3d is not None else (["1", "2"] if args.quick else ["1", "2", "3"])
        runs_3d = [(int(s.split(":")[0]), "krylov" if s.endswith(":krylov") else "direct") for s in spec]
        cmp, ref = bench_chip(args.quick, runs_3d)
        chart_chip(cmp, ref, HERE / "bench_flow_chip.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
