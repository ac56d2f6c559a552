"""Record today's simulator results as pins for the redesign (issue #13, "Same physics").

A pin is the output of the *current* code, not an independent reference: the
tests that read these files (``tests/test_sim_pins.py``,
``tests/test_sim_transient_physics.py``) say so and name the commit. The
independent checks of the physics (Kelvin–Voigt τ = η_c/E, BDF2 order, the
stationary solver as the end state of the passage, the seed's inlet and outlet
peaks) live in ``tests/test_sim_transient_physics.py``.

Usage (repository root; single-threaded, one heavy job at a time)::

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python tests/pins/make_pins.py --tier default
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python tests/pins/make_pins.py --tier slow
    python tests/pins/make_pins.py --case inflow_l0_short      # one case (merged into the file)

Cases already in the file are replaced, others kept. Each case stores the
commit of the code that made it (``code_commit``: the last commit touching
``rtdc_analysis/``, and whether that tree was clean), the exact command, the
arguments of :func:`rtdc_analysis.sim.simulate` and the results. The tests
re-run a case with exactly the stored arguments.

Files: ``stationary_pins.json`` (stationary scenes: D, area, velocity,
inertia ratio; plus the same case re-converged with ``coupling_tol=1e-9`` to
show the old Newton's own error) and ``transient_pins.json`` (passages: the
stored states x, t, D, area, I; the Kelvin–Voigt τ of I² after the inlet; the
change of the D(x) curve when the per-step Newton tolerance is tightened 10×,
the measured basis of the tests' tolerance).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import shlex
import subprocess
import sys
import time

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's rtdc_analysis, not an installed one

import numpy as np  # noqa: E402

STATIONARY_FILE = HERE / "stationary_pins.json"
TRANSIENT_FILE = HERE / "transient_pins.json"

#: the coarse quarter duct of tests/test_sim_3d.py (~8k unknowns, ~15 s)
COARSE_3D = dict(upstream_um=25.0, downstream_um=25.0,
                 sizes_um={"interface": 2.6, "cell": 3.5, "wall": 3.5, "far": 7.0})
#: cheap settings for the short viscous passages (τ scaling): loose step control, 2 radii per step
LOOSE = dict(time_tol=1e-3, max_travel_radii=2.0)
#: the Kelvin–Voigt fit window after the inlet [µm] per passage case (I², simulation time as the clock)
TAU_WINDOWS = {"inflow_viscous": (20.0, 120.0), "inflow": (50.0, 250.0)}

# name: (tier, scene, radius_um, emodulus_pa, viscosity_pa_s, geometry, keywords)
CASES = {
    # -- stationary (the reference cases: r = 5 µm, E = 1.5 kPa) --------------------------------
    "stationary_l0": ("default", "stationary", 5.0, 1500.0, None, "axisymmetric", dict(mesh_level=0)),
    "stationary_l1": ("default", "stationary", 5.0, 1500.0, None, "axisymmetric", dict(mesh_level=1)),
    "stationary_l2": ("slow", "stationary", 5.0, 1500.0, None, "axisymmetric", dict(mesh_level=2)),
    "stationary_square3d_coarse": ("default", "stationary", 5.0, 1500.0, None, "square3d",
                                   dict(mesh_level=0, **COARSE_3D)),
    "stationary_square3d_l0": ("slow", "stationary", 5.0, 1500.0, None, "square3d", dict(mesh_level=0)),
    # the end state of the stiff viscous passage below (independent co-moving solver, same mesh level)
    "stationary_e6000_l0": ("default", "stationary", 5.0, 6000.0, None, "axisymmetric", dict(mesh_level=0)),
    # -- passages -------------------------------------------------------------------------------------
    # reference case, shortened for the default suite: the inlet peak and the start of the relaxation (loose
    # steps); the outlet minimum and the second peak (default steps: with loose ones a 10× tighter Newton
    # flips one step's acceptance, which moves the curve by the time error). The full runs are slow cases.
    "inflow_l0_short": ("default", "inflow", 5.0, 1500.0, 0.125, "axisymmetric",
                        dict(mesh_level=0, x_start_um=-25.0, x_end_um=30.0, **LOOSE)),
    "outflow_l0_short": ("default", "outflow", 5.0, 1500.0, 0.125, "axisymmetric",
                         dict(mesh_level=0, x_start_um=288.0, x_end_um=324.0)),
    # viscous cells (the Kelvin–Voigt branch dominates τ_a): η_c and 2η_c; stiff enough (τ_a ≈ 90, 180 µs)
    # that the relaxation fits into the short channel section; the first is stationary by ~100 µm
    "inflow_viscous_l0": ("default", "inflow", 5.0, 6000.0, 0.5, "axisymmetric",
                          dict(mesh_level=0, x_start_um=-15.0, x_end_um=120.0, **LOOSE)),
    "inflow_viscous2_l0": ("default", "inflow", 5.0, 6000.0, 1.0, "axisymmetric",
                           dict(mesh_level=0, x_start_um=-15.0, x_end_um=120.0, **LOOSE)),
    "inflow_viscous_l1": ("reference", "inflow", 5.0, 6000.0, 0.5, "axisymmetric",
                          dict(mesh_level=1, x_start_um=-15.0, x_end_um=120.0, **LOOSE)),
    "inflow_viscous2_l1": ("reference", "inflow", 5.0, 6000.0, 1.0, "axisymmetric",
                           dict(mesh_level=1, x_start_um=-15.0, x_end_um=120.0, **LOOSE)),
    # Navier–Stokes (inertia=True) against Stokes in the channel: the outflow scene started mid-channel from the
    # stationary shape (Stokes: the run of tests/test_sim_transient.py), at 10× the buffer's density (Re ≈ 3)
    # so that the inertia effect (~1 % in D) stands far above the Newton tolerance
    "outflow_channel_l0": ("default", "outflow", 5.0, 1500.0, 0.1, "axisymmetric",
                           dict(mesh_level=0, x_start_um=120.0, x_end_um=135.0)),
    "stationary_ns_dense_l0": ("default", "stationary", 5.0, 1500.0, None, "axisymmetric",
                               dict(mesh_level=0, inertia=True, fluid_density_kg_m3=1e4)),
    "outflow_channel_ns_dense_l0": ("default", "outflow", 5.0, 1500.0, 0.1, "axisymmetric",
                                    dict(mesh_level=0, x_start_um=120.0, x_end_um=135.0, inertia=True,
                                         fluid_density_kg_m3=1e4)),
    # the full reference passages (slow tests)
    "inflow_l0": ("slow", "inflow", 5.0, 1500.0, 0.125, "axisymmetric", dict(mesh_level=0)),
    "outflow_l0": ("slow", "outflow", 5.0, 1500.0, 0.125, "axisymmetric", dict(mesh_level=0)),
    "inflow_l1": ("slow", "inflow", 5.0, 1500.0, 0.125, "axisymmetric", dict(mesh_level=1)),
    "outflow_l1": ("slow", "outflow", 5.0, 1500.0, 0.125, "axisymmetric", dict(mesh_level=1)),
}

#: passage cases whose Newton sensitivity (coupling_tol 1e-2 → 1e-3) is measured (the short default ones)
SENSITIVITY_CASES = ("inflow_l0_short", "outflow_l0_short", "inflow_viscous_l0", "outflow_channel_ns_dense_l0")


def _git(*args) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def code_commit() -> dict:
    return {
        "code_commit": _git("log", "-1", "--format=%H", "--", "rtdc_analysis"),
        "head_commit": _git("rev-parse", "HEAD"),
        "code_clean": _git("status", "--porcelain", "--", "rtdc_analysis") == "",
    }


def run(name: str, **override):
    from rtdc_analysis.sim import simulate

    _, scene, r, e, eta, geometry, kw = CASES[name]
    t0, c0 = time.perf_counter(), time.process_time()
    res = simulate(scene, r, e, eta, geometry=geometry, **{**kw, **override})
    return res, time.perf_counter() - t0, time.process_time() - c0


def tau_fit(name: str, measures) -> dict:
    from rtdc_analysis.relax import fit_relaxation_curve

    window = TAU_WINDOWS["inflow_viscous" if name.startswith("inflow_viscous") else "inflow"]
    x = measures["x_um"].to_numpy()
    if x.max() < window[1]:
        return {}
    fit = fit_relaxation_curve(x, measures["inert_ratio_raw"].to_numpy() ** 2, t_s=measures["time_s"].to_numpy(),
                               window_x_um=window)
    return {"tau_window_x_um": list(window), "tau_s": fit.tau_s, "tau_eps1": fit.eps1, "tau_eps2": fit.eps2,
            "tau_points": fit.n_points}


def curve_difference(a, b, column: str = "deform", scale: float = 1.0) -> float:
    """max |y_a − y_b|/scale on the common x range (cubic splines through the stored states of each)."""
    from scipy.interpolate import CubicSpline

    xa, xb = a["x_um"].to_numpy(), b["x_um"].to_numpy()
    lo, hi = max(xa[0], xb[0]), min(xa[-1], xb[-1])
    grid = np.linspace(lo, hi, 400)
    ya = CubicSpline(xa, a[column].to_numpy())(grid)
    yb = CubicSpline(xb, b[column].to_numpy())(grid)
    return float(np.max(np.abs(ya - yb)) / scale)


def record(name: str) -> dict:
    tier, scene, r, e, eta, geometry, kw = CASES[name]
    res, wall, cpu = run(name)
    m = res.measures
    entry = {
        "tier": tier, "scene": scene, "radius_um": r, "emodulus_pa": e, "viscosity_pa_s": eta,
        "geometry": geometry, "keywords": kw, **code_commit(),
        "created": datetime.datetime.now().isoformat(timespec="seconds"),
        "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
    }
    cols = ["x_um", "time_s", "velocity_m_s", "deform", "area_um", "inert_ratio_raw", "volume_change"]
    if scene == "stationary":
        row = m.iloc[0]
        entry.update({c: float(row[c]) for c in cols if c in m})
        p = res.parameters  # the 3D scene calls them newton_iterations, the axisymmetric one coupling_iterations
        entry["newton_iterations"] = int(p.get("newton_iterations", p.get("coupling_iterations")))
        # the 3D scene calls its tolerance newton_tol (default 1e-8), the axisymmetric one coupling_tol (1e-4)
        tight_kw = {"newton_tol": 1e-11} if geometry == "square3d" else {"coupling_tol": 1e-9}
        tight, _, _ = run(name, **tight_kw)
        t_row = tight.measures.iloc[0]
        entry["converged"] = {**tight_kw, "deform": float(t_row["deform"]), "area_um": float(t_row["area_um"])}
        entry["newton_error"] = {"deform_rel": float(row["deform"] / t_row["deform"] - 1.0),
                                 "area_rel": float(row["area_um"] / t_row["area_um"] - 1.0)}
    else:
        entry.update({c: m[c].astype(float).tolist() for c in cols})
        entry["steps"] = int(res.parameters["steps"])
        entry["rejected_steps"] = int(res.parameters["rejected_steps"])
        # Newton iterations of all attempted steps (accepted and rejected)
        entry["newton_iterations_total"] = int(sum(h.get("newton_iterations", 0) for h in res.history
                                                   if isinstance(h, dict)))
        entry["complete"] = bool(res.complete)
        entry.update(tau_fit(name, m))
        k = int(np.argmax(m["deform"].to_numpy()))
        entry["max_deform"], entry["x_max_deform_um"] = float(m["deform"].iloc[k]), float(m["x_um"].iloc[k])
        if name in SENSITIVITY_CASES:
            ct = kw.get("coupling_tol", 1e-2)
            tight, _, _ = run(name, coupling_tol=ct / 10)
            entry["newton_sensitivity"] = {
                "coupling_tol": ct / 10, "steps": int(tight.parameters["steps"]),
                "max_abs_deform_difference": curve_difference(m, tight.measures),
                "max_rel_area_difference": curve_difference(m, tight.measures, "area_um", m["area_um"].iloc[0]),
                "max_abs_inert_ratio_difference": curve_difference(m, tight.measures, "inert_ratio_raw"),
                "max_rel_time_difference": curve_difference(m, tight.measures, "time_s", m["time_s"].iloc[-1])}
    return entry


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tier", choices=["default", "reference", "slow", "all"], action="append")
    ap.add_argument("--case", action="append", choices=sorted(CASES))
    args = ap.parse_args(argv)
    tiers = set(args.tier or [])
    names = [n for n in CASES if "all" in tiers or CASES[n][0] in tiers] + list(args.case or [])
    if not names:
        ap.error("give --tier or --case")
    command = "OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python tests/pins/make_pins.py " + \
        " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    for name in names:
        path = STATIONARY_FILE if CASES[name][1] == "stationary" else TRANSIENT_FILE
        data = json.loads(path.read_text()) if path.exists() else {}
        data.setdefault("about", "pins of the current code (not independent references); see tests/pins/make_pins.py")
        print(f"{name} ...", flush=True)
        entry = record(name)
        entry["command"] = command
        entry["host"] = {"python": platform.python_version(), "machine": platform.machine(),
                         "threads": os.environ.get("OMP_NUM_THREADS")}
        data.setdefault("cases", {})[name] = entry
        path.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
        print(f"{name}: {entry['wall_s']} s wall, {entry['cpu_s']} s cpu", flush=True)


if __name__ == "__main__":
    main()
