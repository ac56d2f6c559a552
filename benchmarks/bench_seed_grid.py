"""Seed grid: what one simulated passage costs, and seed Fig. 3.12 / 3.13 on our runs.

Part ``convergence`` — cost against accuracy of one inflow passage (r = 5 µm,
E = 1.5 kPa, η_c = 0.25 Pa s, x = −100 → 300 µm) at mesh_level 0 and 1
(time_tol 2e-4) and at level 0 with time_tol 1e-3, against level 1: wall
time, steps, and the difference of I, D, D_even,
D_odd, area along the channel, of the Kelvin–Voigt τ fitted on I², D_even,
D_odd and of E_a from our LUT. The runs are saved in ``--work`` and reused
(``--rerun`` repeats them: ~3 + 10 min on a free core, 3× more when shared).

Part ``fig312`` — the reduced seed grid (``seed_grid_reduced``): Kelvin–Voigt
fits of the simulated inflow curves (no camera) on I², D_even and D_odd,
η_a = E·τ_a per measure against the true η; E_a of the stationary contours
from our LUT and from dclab's HE-2D-FEM-22, side by side (ratio); our
regression η ~ r + E + η_a(I²) beside the paper's (−5.49e-3, −1.82e-5, 1.12,
−0.01; R² = 0.98), with the true E and with E_a from our LUT.

Part ``closedloop`` — the same passages through the camera
(``seed_grid_closedloop``: 20 cells at 4 kHz, 0.34 µm/px, noise ×1, 3 noise
realisations): η_a of each measure against the camera-free fit and the truth.

Part ``volume`` — the rotational-volume error (seed §3.6, Fig. 3.13) of the
inflow and outflow runs against the paper's numbers.

    OMP_NUM_THREADS=1 python benchmarks/bench_seed_grid.py \\
        --store /work/sweeps/seed-reduced/store.h5 \\
        --closedloop-store /work/sweeps/seed-closedloop/store.h5 [--part all]

Charts: ``bench_seed_grid_convergence.png``, ``bench_seed_grid_viscosity.png``.
"""
from __future__ import annotations

import argparse
import pathlib
import time
import warnings

import numpy as np
import pandas as pd

HERE = pathlib.Path(__file__).resolve().parent
WORK = HERE / "_work" / "seed-grid"
PAPER = {"coef_radius_per_um": -5.49e-3, "coef_emodulus_per_pa": -1.82e-5, "coef_eta_a": 1.12,
         "intercept_pa_s": -0.01, "r2": 0.98}
CELL = dict(radius_um=5.0, emodulus_pa=1500.0, viscosity_pa_s=0.25)


#: (mesh_level, time_tol) of the convergence runs; the first is the sweeps' setting
SETTINGS = ((0, 2e-4), (1, 2e-4), (0, 1e-3))


def _passage(level: int, time_tol: float, work: pathlib.Path, rerun: bool):
    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.result import SimulationResult

    tag = "" if time_tol == 2e-4 else f"_tol{time_tol:g}"
    path = work / f"inflow_r5_E1500_eta0.25_level{level}{tag}.h5"
    if path.exists() and not rerun:
        return SimulationResult.load(path)
    t0 = time.perf_counter()
    res = simulate("inflow", CELL["radius_um"], CELL["emodulus_pa"],
                   viscosity_pa_s=CELL["viscosity_pa_s"], mesh_level=level, time_tol=time_tol,
                   on_failure="return")
    print(f"  level {level}, time_tol {time_tol:g}: {time.perf_counter() - t0:.0f} s")
    work.mkdir(parents=True, exist_ok=True)
    res.save(path)
    return res


def part_convergence(work: pathlib.Path, rerun: bool) -> None:
    from rtdc_analysis import closedloop as cl
    from rtdc_analysis import plots

    print("\n== one inflow passage: mesh_level 0 against 1 (r = 5 µm, E = 1.5 kPa, η = 0.25 Pa s)")
    runs = {(lvl, tol): _passage(lvl, tol, work, rerun) for lvl, tol in SETTINGS}
    lut = cl.our_lut()
    rows = []
    for (lvl, tol), r in runs.items():
        p = r.parameters
        fits = cl.fit_passage_curves(r.measures,
                                     window_x_um=cl.SIM_FIT_WINDOW_X_UM).set_index("measure")
        e_a = cl.stationary_emodulus(r.measures, lut)[0]
        rows.append({"setting": f"level {lvl}, tol {tol:g}", "cell_dofs": p.get("n_cell_dofs"),
                     "steps": p.get("steps"), "rejected": p.get("rejected_steps"),
                     "wall_s": p.get("wall_time_s"),
                     "tau_I2_ms": 1e3 * fits.loc["inert_ratio_sq", "tau_s"],
                     "tau_Deven_ms": 1e3 * fits.loc["deform_even", "tau_s"],
                     "tau_Dodd_ms": 1e3 * fits.loc["deform_odd", "tau_s"],
                     "E_a_pa": e_a})
    tab = pd.DataFrame(rows).set_index("setting")
    ref_name = "level 1, tol 0.0002"
    for name in list(tab.index):
        if name != ref_name:
            tab.loc[f"ratio ({name}) / ({ref_name})"] = tab.loc[name] / tab.loc[ref_name]
    print(tab.to_string(float_format=lambda v: f"{v:.4g}"))
    fine = runs[(1, 2e-4)].measures
    xs = np.linspace(-80, 295, 400)
    diffs = {}
    for (lvl, tol), r in runs.items():
        if (lvl, tol) == (1, 2e-4):
            continue
        m0 = r.measures
        print(f"\n  largest |(level {lvl}, tol {tol:g}) − ({ref_name})| along x = −80 … 295 µm "
              "(relative to the reference's range):")
        for col in ("inert_ratio_raw", "deform", "deform_even", "deform_odd", "area_um",
                    "velocity_m_s"):
            a = np.interp(xs, m0["x_um"], m0[col])
            b = np.interp(xs, fine["x_um"], fine[col])
            if (lvl, tol) == SETTINGS[0]:
                diffs[col] = (a, b)
            span = np.ptp(b) if np.ptp(b) > 0 else 1.0
            print(f"    {col:16s} {np.max(np.abs(a - b)):.3g}  ({100 * np.max(np.abs(a - b)) / span:.2f} "
                  f"% of its range {np.min(b):.4g} … {np.max(b):.4g})")
    fig, axes = plots.new_figure(1, 3, width_in=13, height_in=3.8, squeeze=False)
    for ax, col in zip(axes[0], ("inert_ratio_raw", "deform", "deform_odd")):
        a, b = diffs[col]
        ax.plot(xs, b, "-", label="mesh_level 1")
        ax.plot(xs, a, "--", label="mesh_level 0")
        ax.set_xlabel("channel position x [µm]")
        ax.set_ylabel(plots.MEASURE_LABELS.get(col, col))
        ax.legend(fontsize=7)
    fig.suptitle(f"one inflow passage, r = 5 µm, E = 1.5 kPa, η = 0.25 Pa s: level 0 "
                 f"({tab.loc['level 0, tol 0.0002', 'wall_s']:.0f} s) against level 1 "
                 f"({tab.loc[ref_name, 'wall_s']:.0f} s), time_tol 2e-4", fontsize=10)
    fig.savefig(HERE / "bench_seed_grid_convergence.png", dpi=120)


def _records(store_path):
    from rtdc_analysis.store import ReferenceStore

    st = ReferenceStore(store_path)
    runs = st.runs()
    print(f"  {store_path}: {len(runs)} runs, {int((runs['status'] == 'done').sum())} done")
    return st, list(st.records())


def part_fig312(store_path) -> pd.DataFrame:
    from rtdc_analysis import closedloop as cl

    print("\n== Fig. 3.12 on the simulated curves (no camera)")
    st, records = _records(store_path)
    rows = cl.viscosity_rows(records, lut="ours")
    try:
        he = cl.viscosity_rows(records, measures=("inert_ratio_sq",), lut="HE-2D-FEM-22")
        e_he = he.set_index("run_id")["emodulus_a_pa"]
    except (FileNotFoundError, ImportError, ValueError) as exc:
        print(f"  (dclab's HE-2D-FEM-22 not available: {exc})")
        e_he = pd.Series(dtype=float)
    i2 = rows[rows["measure"] == "inert_ratio_sq"].copy()
    i2["E_a_dclab_pa"] = e_he.reindex(i2["run_id"]).to_numpy()
    wall = st.runs().set_index("run_id")["wall_time_s"]
    i2["wall_s"] = wall.reindex(i2["run_id"]).to_numpy()
    piv = rows.pivot_table(index="run_id", columns="measure", values="eta_a_pa_s")
    tab = i2.set_index("run_id")[["radius_um", "emodulus_pa", "eta_true_pa_s", "emodulus_a_pa",
                                  "E_a_dclab_pa", "wall_s"]].copy()
    for m, name in (("inert_ratio_sq", "I2"), ("deform_even", "Deven"), ("deform_odd", "Dodd")):
        tab[f"eta_a/eta {name}"] = piv[m].reindex(tab.index) / tab["eta_true_pa_s"]
    tab["E_a ours/true"] = tab["emodulus_a_pa"] / tab["emodulus_pa"]
    tab["E_a ours/dclab"] = tab["emodulus_a_pa"] / tab["E_a_dclab_pa"]
    tab = tab.sort_values(["radius_um", "emodulus_pa", "eta_true_pa_s"])
    print(tab.drop(columns=["emodulus_a_pa", "E_a_dclab_pa"]).to_string(
        index=False, float_format=lambda v: f"{v:.3g}"))
    ident = rows.groupby("measure")["identified"].agg(["sum", "size"])
    print("  fits identified (of runs):", ", ".join(f"{m} {int(r['sum'])}/{int(r['size'])}"
                                                   for m, r in ident.iterrows()))
    print("\n  regression η = c_r·r + c_E·E + c_η·η_a(I²) + c_0, ours beside the paper's:")
    out = []
    for label, eta_col, e_col, kw in (
            ("true E, all runs", "eta_a_pa_s", "emodulus_pa", {}),
            ("true E, τ not at bound", "eta_a_pa_s", "emodulus_pa", {"drop_at_bound": True}),
            ("true E, identified τ", "eta_a_pa_s", "emodulus_pa", {"identified_only": True}),
            ("E_a (our LUT), all runs", "eta_a_lut_pa_s", "emodulus_a_pa", {}),
            ("E_a (our LUT), τ not at bound", "eta_a_lut_pa_s", "emodulus_a_pa",
             {"drop_at_bound": True})):
        try:
            corr, _ = cl.refit_correction(rows, eta_a_column=eta_col, emodulus_column=e_col,
                                          **kw)
        except ValueError as exc:
            print(f"    {label}: not fitted ({exc})")
            continue
        out.append({"fit": label, **{k: getattr(corr, k) for k in PAPER}, "n": corr.n_samples})
    out.append({"fit": "paper", **PAPER, "n": np.nan})
    reg = pd.DataFrame(out).set_index("fit")
    print(reg.to_string(float_format=lambda v: f"{v:.4g}"))
    return rows


def part_closedloop(cl_store, sim_rows: pd.DataFrame | None) -> pd.DataFrame:
    from rtdc_analysis.report import closed_loop_viscosity_rows
    from rtdc_analysis.store import ReferenceStore

    print("\n== Fig. 3.12 through the camera (closed loop on the simulated passages)")
    runs = ReferenceStore(cl_store).runs()
    done = runs[runs["status"] == "done"]
    print(f"  {cl_store}: {len(runs)} runs, {len(done)} done; median wall time per loop "
          f"{done['wall_time_s'].median():.1f} s")
    rows = closed_loop_viscosity_rows(done)
    if sim_rows is not None and len(sim_rows):
        ref = sim_rows.set_index(["radius_um", "emodulus_pa", "eta_true_pa_s", "measure"])
        key = pd.MultiIndex.from_frame(rows[["radius_um", "emodulus_pa", "eta_true_pa_s",
                                             "measure"]])
        rows["eta_a_curve_pa_s"] = ref["eta_a_lut_pa_s"].reindex(key).to_numpy()
    rows["camera/curve"] = rows["eta_a_pa_s"] / rows.get("eta_a_curve_pa_s", np.nan)
    rows["camera/true"] = rows["eta_a_pa_s"] / rows["eta_true_pa_s"]
    rows["spread16-84 %"] = 100 * (rows["eta_a_err_high"] - rows["eta_a_err_low"]) / rows[
        "eta_a_pa_s"]
    cols = ["radius_um", "emodulus_pa", "eta_true_pa_s", "measure", "n_seeds", "n_identified",
            "eta_a_pa_s", "camera/curve", "camera/true", "spread16-84 %"]
    print(rows[cols].sort_values(["measure", "radius_um", "emodulus_pa", "eta_true_pa_s"])
          .to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    from rtdc_analysis import closedloop as cl

    rows["identified"] = rows["n_at_bound"] * 2 < rows["n_seeds"]  # "identified": not at bound
    for only in (False, True):
        try:
            corr, _ = cl.refit_correction(rows, emodulus_column="emodulus_a_pa",
                                          identified_only=only)
            print(f"  regression on the camera's I² rows ({'τ not at bound' if only else 'all'}): "
                  f"{corr.coef_radius_per_um:.4g}·r {corr.coef_emodulus_per_pa:+.4g}·E_a "
                  f"{corr.coef_eta_a:+.4g}·η_a {corr.intercept_pa_s:+.4g}, R² = {corr.r2:.3f}, "
                  f"n = {corr.n_samples}")
        except ValueError as exc:
            print(f"  camera regression not fitted: {exc}")
    print("  E_a camera / true: median "
          f"{np.nanmedian(rows['emodulus_a_pa'] / rows['emodulus_pa']):.3f}")
    return rows


def part_volume(store_path) -> None:
    from rtdc_analysis import closedloop as cl

    print("\n== Fig. 3.13: rotational-volume error (V_rot − V0)/V0")
    _, records = _records(store_path)
    vol = cl.volume_error_summary(records)
    if vol.empty:
        print("  no runs with volumes")
        return
    cols = ["scene", "radius_um", "emodulus_pa", "viscosity_pa_s", "inflow_min",
            "stationary_max_abs", "outflow_max", "volume_change_max_abs"]
    show = vol[cols].copy()
    for c in cols[4:]:
        show[c] = 100 * show[c]
    print("  [%]; paper: inflow down to −27.2 %, stationary < 0.5 %, outflow up to +26.6 % "
          "(E = 1 kPa), volume change < 0.32 %")
    print(show.sort_values(["scene", "emodulus_pa", "viscosity_pa_s"]).to_string(
        index=False, float_format=lambda v: f"{v:.3g}"))


def chart(sim_rows, cl_rows) -> None:
    from rtdc_analysis import plots

    if sim_rows is None or not len(sim_rows):
        return
    fig, axes = plots.new_figure(1, 3, width_in=13.5, height_in=4.0, squeeze=False)
    for ax, m in zip(axes[0], ("inert_ratio_sq", "deform_even", "deform_odd")):
        s = sim_rows[sim_rows["measure"] == m]
        for k, (e, g) in enumerate(s.groupby("emodulus_pa")):
            g5 = g[np.isclose(g["radius_um"], 5.0)].sort_values("eta_true_pa_s")
            ax.plot(g5["eta_true_pa_s"], g5["eta_a_lut_pa_s"] / g5["eta_true_pa_s"], "o-",
                    color=f"C{k}", label=f"curve, E = {e / 1e3:g} kPa")
            if cl_rows is not None and len(cl_rows):
                c = cl_rows[(cl_rows["measure"] == m) & np.isclose(cl_rows["emodulus_pa"], e)
                            & np.isclose(cl_rows["radius_um"], 5.0)].sort_values("eta_true_pa_s")
                if len(c):
                    ax.errorbar(c["eta_true_pa_s"] * 1.06, c["eta_a_pa_s"] / c["eta_true_pa_s"],
                                yerr=np.clip(np.vstack([c["eta_a_pa_s"] - c["eta_a_err_low"],
                                                        c["eta_a_err_high"] - c["eta_a_pa_s"]])
                                             / c["eta_true_pa_s"].to_numpy(), 0, None),
                                fmt="s", mfc="none", capsize=2, color=f"C{k}",
                                label=f"camera, E = {e / 1e3:g} kPa")
        ax.axhline(1, color="0.5", ls="--", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("true cell viscosity η [Pa s]")
        ax.set_ylabel(f"η_a / η from {plots.MEASURE_LABELS.get(m, m)}")
        ax.legend(fontsize=6)
    fig.suptitle("simulated inflow, r = 5 µm: η_a = E_a·τ_a over η, from the simulated curve "
                 "(circles) and through the camera (squares, 16–84 % over 3 noise "
                 "realisations); E_a from our LUT", fontsize=9)
    fig.savefig(HERE / "bench_seed_grid_viscosity.png", dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="/work/sweeps/seed-reduced/store.h5")
    ap.add_argument("--closedloop-store", default="/work/sweeps/seed-closedloop/store.h5")
    ap.add_argument("--work", default=str(WORK))
    ap.add_argument("--part", default="all",
                    choices=("all", "convergence", "fig312", "closedloop", "volume"))
    ap.add_argument("--rerun", action="store_true", help="repeat the convergence runs")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    sim_rows = cl_rows = None
    if args.part in ("all", "convergence"):
        part_convergence(pathlib.Path(args.work), args.rerun)
    if args.part in ("all", "fig312", "closedloop") and pathlib.Path(args.store).exists():
        sim_rows = part_fig312(args.store)
    if args.part in ("all", "closedloop") and pathlib.Path(args.closedloop_store).exists():
        cl_rows = part_closedloop(args.closedloop_store, sim_rows)
    if args.part in ("all", "volume") and pathlib.Path(args.store).exists():
        part_volume(args.store)
    if args.part == "all":
        chart(sim_rows, cl_rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
