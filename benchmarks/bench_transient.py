"""Transient passage (inflow / outflow): conservation, convergence, speed, the seed's findings, stability.

Parts (pick with --part; every simulation is cached as HDF5 in
``benchmarks/_work/transient/`` so a part can be re-plotted or resumed):

``convergence``  r = 5 µm, E = 1.5 kPa, η_c = 0.125 Pa s inflow (x = −100 → 300 µm)
                 on mesh levels 0–2 and time settings from cheap to "dt halved"
                 (time_tol/8 and half the travel cap: BDF2's error ∝ dt³); volume
                 error, end of the run against the *stationary scene* (an
                 independent solver) on the same mesh, peak D and the fitted
                 relaxation time τ_a (I², x ∈ [50, 250] µm, rtdc_analysis.relax)
                 against the finest settings; ``bench_transient_error_vs_time.png``.
``findings``     the seed's Fig. 3.5–3.9 statements on one figure set
                 (r = 5 µm, E = 1.5 kPa; inflow η_c ∈ {0.03125, 0.125, 0.25, 1},
                 outflow η_c ∈ {0.1, 1, 4} Pa s); each statement checked and printed:
                 ``bench_transient_findings.png``.
``stability``    a coarse (r, E, η_c) map for both scenes on cheap settings over the
                 critical part of each path (inlet: x = −40 → 60 µm, outlet: 270 →
                 360 µm); failure reasons recorded: ``bench_transient_stability.png``.
``replot``       redraw the charts from ``bench_transient.json`` and the cache.

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_transient.py --part convergence
    ... --part findings
    ... --part stability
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
JSON = HERE / "bench_transient.json"
CACHE = HERE / "_work" / "transient"

RADIUS_UM, EMODULUS_PA = 5.0, 1500.0
#: (name, mesh_level, time_tol, max_travel_radii); the production default is L1 / 2e-4 / 1
CONVERGENCE_RUNS = [
    ("L1_tol2e-4", 1, 2e-4, 1.0),
    ("L0_tol2e-4", 0, 2e-4, 1.0),
    ("L1_tol1e-3_travel2", 1, 1e-3, 2.0),
    ("L1_tol2.5e-5_travel0.5", 1, 2.5e-5, 0.5),
    ("L2_tol2e-4", 2, 2e-4, 1.0),
]
TAU_WINDOW_UM = (50.0, 250.0)


def _load():
    return json.loads(JSON.read_text()) if JSON.exists() else {}


def _save(key, value):
    data = _load()
    data[key] = value
    JSON.write_text(json.dumps(data, indent=1, default=float))


def run_cached(name, scene, radius_um, emodulus_pa, viscosity_pa_s, **kwargs):
    """Simulate (on_failure='return') or load the cached result; returns the SimulationResult."""
    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.result import SimulationResult

    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{name}.h5"
    if path.exists():
        return SimulationResult.load(path)
    t0 = time.perf_counter()
    try:
        res = simulate(scene, radius_um, emodulus_pa, viscosity_pa_s, on_failure="return", **kwargs)
    except Exception as exc:  # noqa: BLE001 - a failed start (e.g. the stationary solver) is a map entry
        print(f"{name}: failed before the passage: {type(exc).__name__}: {exc}", flush=True)
        return {"failure_reason": getattr(exc, "reason", type(exc).__name__), "failure_message": str(exc),
                "wall_time_s": time.perf_counter() - t0}
    res.save(path)
    m = res.measures
    print(f"{name}: {'complete' if res.complete else 'STOPPED (' + str(res.parameters.get('failure_reason')) + ')'}"
          f", {len(m)} states to x = {m['x_um'].iloc[-1]:.1f} µm, {res.parameters['wall_time_s']:.0f} s", flush=True)
    return res


def _local_extrema(x, d):
    """Indices of strict local maxima and minima of d (interior samples)."""
    i = np.arange(1, len(d) - 1)
    mx = i[(d[i] > d[i - 1]) & (d[i] >= d[i + 1])]
    mn = i[(d[i] < d[i - 1]) & (d[i] <= d[i + 1])]
    return mx, mn


def summarise(res, stationary_deform=None) -> dict:
    """Scalar measures of one passage: peak D, local minimum after it, D at 250 µm, volume, τ_a."""
    import warnings

    from rtdc_analysis.relax import fit_relaxation_curve

    m = res.measures
    x, d, t = m["x_um"].to_numpy(), m["deform"].to_numpy(), m["time_s"].to_numpy()
    p = res.parameters
    out = {"complete": res.complete, "failure_reason": p.get("failure_reason"), "wall_time_s": p.get("wall_time_s"),
           "steps": len(m) - 1, "rejected_steps": p.get("rejected_steps"), "x_end_um": float(x[-1]),
           "volume_change_max": float(np.max(np.abs(m["volume_change"]))),
           "volume_rot_change_max": float(np.max(np.abs(m["volume_rot"] / m["volume_rot"].iloc[0] - 1.0)))}
    inlet = (x > -30) & (x < 30)
    if inlet.any() and res.scene == "inflow":
        k = np.flatnonzero(inlet)[np.argmax(d[inlet])]
        # the peak between the stored states: vertex of the parabola through the three around it
        c = np.polyfit(x[k - 1:k + 2] - x[k], d[k - 1:k + 2], 2)
        x_v = -c[1] / (2 * c[0]) if c[0] < 0 else 0.0
        out.update(peak_deform=float(np.polyval(c, x_v)), peak_x_um=float(x[k] + x_v),
                   peak_deform_sampled=float(d[k]))
        after = (x > x[k]) & (x < 250)
        if after.any():
            j = np.flatnonzero(after)[np.argmin(d[after])]
            out.update(min_after_peak_deform=float(d[j]), min_after_peak_x_um=float(x[j]))
    if res.scene == "inflow" and x[-1] >= 250:
        out["deform_250"] = float(np.interp(250.0, x, d))
        out["ddeform_dx_250_per_um"] = float(np.interp(250.0, x[1:], np.diff(d) / np.diff(x)))
        if stationary_deform is not None:
            out["stationary_deform"] = float(stationary_deform)
            out["deform_250_vs_stationary"] = out["deform_250"] / stationary_deform - 1.0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = fit_relaxation_curve(x, m["inert_ratio_raw"].to_numpy() ** 2, t_s=t, window_x_um=TAU_WINDOW_UM)
        out.update(tau_a_s=float(fit.tau_s), tau_a_identified=bool(fit.identified), tau_a_reason=fit.reason)
    if res.scene == "outflow":
        out["deform_start"] = float(d[0])
        post = x > 290
        if post.any():
            k = np.flatnonzero(post)[np.argmax(d[post])]
            out.update(outlet_peak_deform=float(d[k]), outlet_peak_x_um=float(x[k]))
    return out


# -------------------------------------------------------------------------------------
def convergence(simulate_missing=True):
    from rtdc_analysis.sim import simulate

    eta = 0.125
    known = {int(k): v for k, v in _load().get("convergence", {}).get("stationary_deform", {}).items()}
    stationary = {}
    for level in sorted({r[1] for r in CONVERGENCE_RUNS}):
        if level in known:
            stationary[level] = known[level]
            continue
        t0 = time.perf_counter()
        stationary[level] = float(simulate("stationary", RADIUS_UM, EMODULUS_PA, mesh_level=level).deform)
        print(f"stationary scene, level {level}: D = {stationary[level]:.6f} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    rows = []
    for name, level, tol, travel in CONVERGENCE_RUNS:
        if not simulate_missing and not (CACHE / f"conv_{name}.h5").exists():
            continue
        res = run_cached(f"conv_{name}", "inflow", RADIUS_UM, EMODULUS_PA, eta, mesh_level=level, time_tol=tol,
                         max_travel_radii=travel)
        row = {"name": name, "mesh_level": level, "time_tol": tol, "max_travel_radii": travel,
               **summarise(res, stationary[level])}
        rows.append(row)
        _save("convergence", {"stationary_deform": stationary, "runs": rows, "viscosity_pa_s": eta})
    _convergence_table(rows)
    plot_convergence()


def _reference(rows):
    """Best estimate per measure: finest mesh + (fine-time − production-time) on level 1 (errors assumed additive)."""
    by = {r["name"]: r for r in rows}
    ref = {}
    for key in ("peak_deform", "deform_250", "tau_a_s", "min_after_peak_deform"):
        base = by.get("L2_tol2e-4", by.get("L1_tol2e-4"))
        fine_t = by.get("L1_tol2.5e-5_travel0.5")
        prod = by.get("L1_tol2e-4")
        if base is None or key not in base:
            continue
        v = base[key]
        if fine_t is not None and prod is not None and key in fine_t and key in prod:
            v = v + (fine_t[key] - prod[key])
        ref[key] = v
    return ref


def _convergence_table(rows):
    ref = _reference(rows)
    print("\nreference (finest mesh + time correction): " + ", ".join(f"{k} {v:.6g}" for k, v in ref.items()))
    hdr = (f"{'run':<24} {'wall s':>7} {'steps':>5} {'|ΔV/V|max':>9} {'D_peak':>8} {'err':>8} {'D(250)':>8} "
           f"{'vs stat.':>9} {'τ_a µs':>7} {'err':>8}")
    print(hdr)
    for r in rows:
        e_pk = abs(r.get("peak_deform", np.nan) / ref.get("peak_deform", np.nan) - 1)
        e_tau = abs(r.get("tau_a_s", np.nan) / ref.get("tau_a_s", np.nan) - 1)
        print(f"{r['name']:<24} {r['wall_time_s']:7.0f} {r['steps']:5d} {r['volume_change_max']:9.1e} "
              f"{r.get('peak_deform', np.nan):8.5f} {e_pk:8.1e} {r.get('deform_250', np.nan):8.5f} "
              f"{r.get('deform_250_vs_stationary', np.nan):+9.1e} {r.get('tau_a_s', np.nan) * 1e6:7.1f} {e_tau:8.1e}")


def plot_convergence():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = _load().get("convergence")
    if not data:
        return
    rows = data["runs"]
    ref = _reference(rows)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    for key, label, ax in (("peak_deform", "peak D at the inlet", axes[0]), ("tau_a_s", "τ_a (I², 50–250 µm)", axes[1]),
                           ("deform_250", "D at x = 250 µm", axes[2])):
        for r in rows:
            if key not in r or key not in ref:
                continue
            err = abs(r[key] / ref[key] - 1.0)
            marker = {0: "s", 1: "o", 2: "^"}[r["mesh_level"]]
            ax.loglog(r["wall_time_s"], max(err, 1e-6), marker, ms=9, label=r["name"])
            ax.annotate(r["name"], (r["wall_time_s"], max(err, 1e-6)), fontsize=7, xytext=(4, 4),
                        textcoords="offset points")
        ax.axvline(300, color="grey", ls="--", lw=0.8)
        ax.set_xlabel("wall time [s] (shared 2-core machine)")
        ax.set_ylabel(f"relative error of {label}")
        ax.set_title(label)
    axes[2].set_title("D at x = 250 µm (stationary-scene match: table)")
    fig.suptitle("Inflow r = 5 µm, E = 1.5 kPa, η_c = 0.125 Pa s: error against wall time "
                 "(mesh level: square 0, circle 1, triangle 2; dashed: 5 min)")
    fig.tight_layout()
    fig.savefig(HERE / "bench_transient_error_vs_time.png", dpi=120)
    plt.close(fig)


# -------------------------------------------------------------------------------------
FINDINGS_INFLOW = (0.03125, 0.125, 0.25, 1.0)
FINDINGS_OUTFLOW = (0.1, 1.0, 4.0)


def _findings_runs():
    runs = {}
    for eta in FINDINGS_INFLOW:
        name = "conv_L1_tol2e-4" if eta == 0.125 else f"find_inflow_eta{eta:g}"
        runs[("inflow", eta)] = run_cached(name, "inflow", RADIUS_UM, EMODULUS_PA, eta)
    for eta in FINDINGS_OUTFLOW:
        runs[("outflow", eta)] = run_cached(f"find_outflow_eta{eta:g}", "outflow", RADIUS_UM, EMODULUS_PA, eta)
    return runs


def findings():
    from rtdc_analysis.sim import simulate

    d_stat = float(simulate("stationary", RADIUS_UM, EMODULUS_PA, mesh_level=1).deform)
    runs = _findings_runs()
    summary = {f"{s}_{eta:g}": summarise(r, d_stat if s == "inflow" else None) for (s, eta), r in runs.items()
               if not isinstance(r, dict)}
    checks = check_findings(runs, d_stat)
    for c in checks:
        print(f"[{'holds' if c['holds'] else 'DOES NOT HOLD'}] {c['statement']}: {c['evidence']}")
    _save("findings", {"stationary_deform": d_stat, "summary": summary, "checks": checks})
    plot_findings(runs, d_stat)


def check_findings(runs, d_stat) -> list:
    checks = []

    def add(statement, holds, evidence):
        checks.append({"statement": statement, "holds": bool(holds), "evidence": evidence})

    inflow = {eta: r for (s, eta), r in runs.items() if s == "inflow" and not isinstance(r, dict)}
    outflow = {eta: r for (s, eta), r in runs.items() if s == "outflow" and not isinstance(r, dict)}
    def inlet_peak(x, d):
        near = np.flatnonzero(np.abs(x) < 30)
        return near[np.argmax(d[near])]

    # 1 peak at the inlet: the largest D within ±30 µm lies within ±15 µm and above D at ±30 µm
    ev, ok = [], True
    for eta, r in inflow.items():
        m = r.measures
        x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
        k = inlet_peak(x, d)
        d_out = float(np.interp(30.0, x, d))
        ev.append(f"η {eta:g}: D {d[k]:.4f} at x = {x[k]:.1f} µm (D(−30) {np.interp(-30.0, x, d):.4f}, "
                  f"D(30) {d_out:.4f})")
        ok &= abs(x[k]) < 15 and d[k] > max(np.interp(-30.0, x, d), d_out)
    add("deformation peak at the inlet (|x| < 15 µm)", ok, "; ".join(ev))
    # 2 local minimum after the peak for low η, none for high η
    ev, lows = [], {}
    for eta, r in inflow.items():
        m = r.measures
        x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
        k = inlet_peak(x, d)
        sel = (x > x[k]) & (x < 250)
        j = np.flatnonzero(sel)[np.argmin(d[sel])]
        rise = float(d[sel][-1] - d[j]) if sel.any() else 0.0
        has_min = x[j] < 240 and rise > 0.02 * d_stat
        lows[eta] = has_min
        ev.append(f"η {eta:g}: min D {d[j]:.5f} at x = {x[j]:.0f} µm ({d[j] / d[k] - 1:+.0%} of the inlet peak, "
                  f"{d[j] / d_stat - 1:+.0%} of the stationary D), then +{rise:.5f} by 250 µm")
    low_eta, high_eta = min(lows), max(lows)
    add("a local minimum after the inlet peak for low η_c that vanishes for high η_c",
        lows[low_eta] and not lows[high_eta], "; ".join(ev))
    # 3 second peak at the outlet: a local maximum of D in 300 < x < 340 µm after a local minimum (η_c ≤ 1)
    ev, peaks = [], {}
    for eta, r in outflow.items():
        m = r.measures
        x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
        mx, mn = _local_extrema(x, d)
        mx = [k for k in mx if 300 < x[k] < 340 and any(j < k and x[j] > 280 for j in mn)]
        peaks[eta] = bool(mx)
        if mx:
            k = mx[0]
            j = max(j for j in mn if j < k)
            ev.append(f"η {eta:g}: min D {d[j]:.5f} at x = {x[j]:.0f} µm, then peak {d[k]:.5f} at x = {x[k]:.0f} µm "
                      f"(stationary start {d[0]:.5f})")
        else:
            ev.append(f"η {eta:g}: no local maximum behind the outlet (start {d[0]:.5f})")
    add("a second deformation peak behind the outlet for η_c ≤ 1 Pa s, none for η_c > 1 Pa s",
        all(v == (eta <= 1.0) for eta, v in peaks.items()), "; ".join(ev))
    # 4 monotonic relaxation at the outflow for η > 1
    ev, ok = [], True
    for eta, r in outflow.items():
        m = r.measures
        x, d = m["x_um"].to_numpy(), m["deform"].to_numpy()
        after = x > 300
        rises = np.diff(d[after]) > 1e-6
        ev.append(f"η {eta:g}: D rises after x = 300 µm in {int(rises.sum())} of {max(int(after.sum()) - 1, 0)} steps")
        if eta > 1.0:
            ok &= not rises.any()
    add("monotonic relaxation after the outlet for η_c > 1 Pa s", ok and any(e > 1 for e in outflow), "; ".join(ev))
    # 5 no stationary state inside 300 µm for η ≥ 1
    ev, ok = [], True
    for eta, r in inflow.items():
        m = r.measures
        d250 = float(np.interp(250.0, m["x_um"], m["deform"]))
        dev = d250 / d_stat - 1.0
        ev.append(f"η {eta:g}: D(250 µm)/D_stationary − 1 = {dev:+.2%}")
        ok &= (abs(dev) > 0.01) if eta >= 1.0 else True
    add("no stationary state inside 300 µm for η_c ≥ 1 Pa s (D at 250 µm > 1 % from the stationary D)", ok,
        "; ".join(ev))
    # 6 surface stresses largest just before the inlet and just behind the outlet (compared with the channel)
    ev, ok = [], True
    for (scene, eta), r in runs.items():
        if isinstance(r, dict) or eta not in (0.125, 0.1):
            continue
        m = r.measures
        x = m["x_um"].to_numpy()
        channel = (x > 150) & (x < 250)
        near = ((x > -20) & (x < 5)) if scene == "inflow" else ((x > 300) & (x < 330))
        where = "before the inlet" if scene == "inflow" else "behind the outlet"
        largest_p = np.maximum(np.abs(m["surface_pressure_min_pa"]), np.abs(m["surface_pressure_max_pa"]))
        for label, v, counts in (("largest |p − p_avg|", largest_p.to_numpy(), True),
                                 ("mean |shear stress|", m["surface_shear_mean_pa"].to_numpy(), True),
                                 ("max |shear stress|", m["surface_shear_max_pa"].to_numpy(), False)):
            k = np.flatnonzero(near)[np.argmax(v[near])]
            plateau = float(np.median(v[channel]))
            ev.append(f"{scene} η {eta:g}, {label}: {v[k]:.0f} Pa at x = {x[k]:.1f} µm {where} vs "
                      f"{plateau:.0f} Pa in the channel")
            if counts:
                ok &= v[k] > 1.02 * plateau
    add("surface stresses (largest |p − p_avg| and mean shear, the seed's Fig. 3.5 lines) largest just before "
        "the inlet and just behind the outlet", ok, "; ".join(ev))
    return checks


def plot_findings(runs, d_stat):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(14, 9))
    cmap = plt.get_cmap("viridis")
    for i, eta in enumerate(FINDINGS_INFLOW):
        r = runs.get(("inflow", eta))
        if r is None or isinstance(r, dict):
            continue
        m = r.measures
        ax[0, 0].plot(m["x_um"], m["deform"], ".-", ms=3, color=cmap(i / len(FINDINGS_INFLOW)),
                      label=f"inflow η_c = {eta:g} Pa s")
    for i, eta in enumerate(FINDINGS_OUTFLOW):
        r = runs.get(("outflow", eta))
        if r is None or isinstance(r, dict):
            continue
        m = r.measures
        ax[0, 1].plot(m["x_um"], m["deform"], ".-", ms=3, color=plt.get_cmap("plasma")(i / len(FINDINGS_OUTFLOW)),
                      label=f"outflow η_c = {eta:g} Pa s" + ("" if r.complete else " (stopped)"))
    for a in ax[0]:
        a.axhline(d_stat, color="k", lw=0.8, ls=":", label="stationary scene D")
        a.axvline(0, color="grey", ls="--")
        a.axvline(300, color="grey", ls="--")
        a.set_xlabel("cell position x [µm] (inlet 0, outlet 300)")
        a.set_ylabel("deformation D")
        a.legend(fontsize=8)
    ax[0, 0].set_title("Fig. 3.7/3.8: inflow + channel (r = 5 µm, E = 1.5 kPa)")
    ax[0, 1].set_title("Fig. 3.9: outflow from the stationary shape")
    for col, (scene, eta) in enumerate((("inflow", 0.125), ("outflow", 0.1))):
        r = runs.get((scene, eta))
        if r is None or isinstance(r, dict):
            continue
        m = r.measures
        x = m["x_um"]
        a = ax[1, col]
        a.fill_between(x, m["surface_pressure_min_pa"], m["surface_pressure_max_pa"], alpha=0.3,
                       label="p − p_avg: min–max over the surface")
        a.set_ylabel("p − p_avg [Pa]")
        a2 = a.twinx()
        a2.plot(x, m["surface_shear_mean_pa"], "r-", label="shear stress: mean |τ|")
        a2.plot(x, m["surface_shear_max_pa"], "r:", label="shear stress: max |τ|")
        a2.set_ylabel("shear stress [Pa]", color="r")
        a.axvline(0, color="grey", ls="--")
        a.axvline(300, color="grey", ls="--")
        a.set_xlabel("cell position x [µm]")
        a.set_title(f"Fig. 3.5: surface stresses, {scene} η_c = {eta:g} Pa s")
        a.legend(loc="upper left", fontsize=8)
        a2.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "bench_transient_findings.png", dpi=120)
    plt.close(fig)


# -------------------------------------------------------------------------------------
STABILITY_GRID = {"radius_um": (3.0, 5.0, 7.0), "emodulus_pa": (1000.0, 3000.0), "viscosity_pa_s": (0.03125, 1.0)}
STABILITY_SETTINGS = {"mesh_level": 0, "time_tol": 1e-3, "max_travel_radii": 2.0}
STABILITY_PATHS = {"inflow": (-40.0, 60.0), "outflow": (270.0, 360.0)}
#: beyond the grid: large soft low-viscosity cells (the seed's failing corner, Fig. 3.7 upper right)
STABILITY_EXTRA = ((8.0, 600.0, 0.03125), (9.0, 1000.0, 0.03125), (9.0, 600.0, 0.03125))


def _stability_points():
    g = STABILITY_GRID
    pts = [(r, E, eta) for r in g["radius_um"] for E in g["emodulus_pa"] for eta in g["viscosity_pa_s"]]
    return pts + list(STABILITY_EXTRA)


def stability():
    rows = []
    for scene, (x0, x1) in STABILITY_PATHS.items():
        for r, E, eta in _stability_points():
            name = f"stab_{scene}_r{r:g}_E{E:g}_eta{eta:g}"
            extra = {}
            if scene == "outflow" and r >= 6 and E <= 1000:
                # the stationary solver fails there after ~500 s (bench_stationary's map): settle at once
                extra["outflow_start"] = "settle"
            res = run_cached(name, scene, r, E, eta, x_start_um=x0, x_end_um=x1, **STABILITY_SETTINGS,
                             **extra)
            if isinstance(res, dict):
                row = {"complete": False, "x_end_um": np.nan, "max_deform": np.nan, **res}
            else:
                m = res.measures
                row = {"complete": res.complete, "failure_reason": res.parameters.get("failure_reason"),
                       "failure_message": res.parameters.get("failure_message"),
                       "x_end_um": float(m["x_um"].iloc[-1]), "max_deform": float(m["deform"].max()),
                       "wall_time_s": res.parameters.get("wall_time_s"),
                       "outflow_start": res.parameters.get("outflow_start")}
            row.update(scene=scene, radius_um=r, emodulus_pa=E, viscosity_pa_s=eta)
            rows.append(row)
            _save("stability", {"settings": STABILITY_SETTINGS, "paths": STABILITY_PATHS, "points": rows})
    for row in rows:
        status = "ok" if row["complete"] else f"STOPPED at x = {row['x_end_um']:.1f} µm: {row['failure_reason']}"
        print(f"{row['scene']:>7} r {row['radius_um']:g} E {row['emodulus_pa']:g} η {row['viscosity_pa_s']:g}: "
              f"{status}, max D {row['max_deform']:.4f}, {row.get('wall_time_s') or 0:.0f} s")
    plot_stability()


def plot_stability():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = _load().get("stability")
    if not data:
        return
    pts = data["points"]
    etas = sorted({p["viscosity_pa_s"] for p in pts})
    fig, axes = plt.subplots(2, len(etas), figsize=(6 * len(etas), 8), squeeze=False)
    for i, scene in enumerate(("inflow", "outflow")):
        for j, eta in enumerate(etas):
            a = axes[i, j]
            for p in (q for q in pts if q["scene"] == scene and q["viscosity_pa_s"] == eta):
                ok = p["complete"]
                a.scatter(p["emodulus_pa"], p["radius_um"], s=400, marker="o" if ok else "X",
                          c="tab:green" if ok else "tab:red")
                if ok:
                    text = f"D_max {p['max_deform']:.3f}"
                elif p["x_end_um"] is None or not np.isfinite(p["x_end_um"]):
                    text = f"start failed:\n{p.get('failure_reason')}"
                else:
                    text = f"{p.get('failure_reason')}\nat x = {p['x_end_um']:.0f} µm"
                a.annotate(text, (p["emodulus_pa"], p["radius_um"]), fontsize=7, xytext=(12, -4),
                           textcoords="offset points")
            a.set_xscale("log")
            a.set_xlabel("Young's modulus E [Pa]")
            a.set_ylabel("radius r [µm]")
            x0, x1 = data["paths"][scene]
            a.set_title(f"{scene}, η_c = {eta:g} Pa s (x = {x0:g} → {x1:g} µm)")
            a.margins(0.4)
    fig.suptitle(f"Transient passage stability (level {data['settings']['mesh_level']}, "
                 f"time_tol {data['settings']['time_tol']:g}): green = complete, red = stopped with the reason")
    fig.tight_layout()
    fig.savefig(HERE / "bench_transient_stability.png", dpi=110)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--part", choices=["convergence", "findings", "stability", "replot"], required=True)
    args = p.parse_args()
    if args.part == "convergence":
        convergence()
    elif args.part == "findings":
        findings()
    elif args.part == "stability":
        stability()
    else:
        data = _load()
        if "convergence" in data:
            convergence(simulate_missing=False)
        if "findings" in data:
            runs = _findings_runs()
            plot_findings(runs, data["findings"]["stationary_deform"])
        plot_stability()


if __name__ == "__main__":
    main()
