"""Linear-solver backends on the coupled fluid–cell–mesh Newton system (rtdc_analysis.sim.solvers).

Builds one stationary 3D Newton system (quarter square duct, r = 5 µm,
E = 1.5 kPa) exactly as :mod:`rtdc_analysis.sim.stationary` does, scales it
as :func:`rtdc_analysis.sim.newton.newton` does (what the backend receives)
and solves it with each backend, each repetition in a fresh process (its peak
RSS is its own).

    python benchmarks/bench_solvers.py build --level 1 --steps 1  # systems -> /tmp/bench_solvers/
    python benchmarks/bench_solvers.py solve --level 1 --backend block-krylov --repeat 3
    python benchmarks/bench_solvers.py estimate --level 2                # memory estimates, no factorisation
    python benchmarks/bench_solvers.py point --level 2 --backend block-krylov
    python benchmarks/bench_solvers.py report
"""
from __future__ import annotations

import os

if __name__ == "__main__":  # single-threaded on the shared machine (tests import this module too)
    for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(_v, "1")

import argparse
import json
import pathlib
import resource
import subprocess
import sys
import time

import numpy as np
import scipy.sparse as sp

HERE = pathlib.Path(__file__).resolve().parent
CACHE = pathlib.Path(os.environ.get("BENCH_SOLVERS_CACHE", "/tmp/bench_solvers"))


def build_fsi_system(geometry: str, level: int, radius_um: float = 5.0, emodulus_pa: float = 1500.0):
    """The coupled system of the stationary scene and its start state Y (the power-law flow around the
    undeformed cell), set up as :func:`rtdc_analysis.sim.stationary.solve_stationary` does (20 µm channel,
    0.04 µl/s, the seed buffer); ``system.fields()`` names its unknowns."""
    from rtdc_analysis.sim.coupled import CellSpace, CoupledSystem, FluidSpace
    from rtdc_analysis.sim.fluid import NavierStokesForms
    from rtdc_analysis.sim.inputs import scene_from_keywords
    from rtdc_analysis.sim.meshtools import MeshMotion
    from rtdc_analysis.sim.solid import NeoHookeanKelvinVoigt
    from rtdc_analysis.sim.stationary import CHANNEL_MODELS, _fluid_start

    scene = scene_from_keywords("stationary", radius_um, emodulus_pa, geometry=geometry, mesh_level=level)
    model = CHANNEL_MODELS[geometry]
    flow, mesh = model.flow(scene), model.build_mesh(scene)
    forms = NavierStokesForms(scene.buffer, model.forms_geometry, inertia=scene.numerics.inertia)
    material = NeoHookeanKelvinVoigt(emodulus_pa, scene.cell.bulk_modulus_pa, scene.cell.viscosity_pa_s,
                                     "axisymmetric" if mesh.dim == 2 else "cartesian")
    cell = CellSpace(mesh.cell, material, interface_nodes=mesh.cell_interface_nodes, translation=True)
    fluid = FluidSpace(mesh.fluid, forms, cell, interface_nodes=mesh.fluid_interface_nodes, frame="co-moving",
                       profile=flow.profile)
    system = CoupledSystem(fluid, cell, MeshMotion(mesh.fluid, mesh.fluid_interface_nodes))
    Y = np.zeros(system.size)
    Y[: system.n_y] = _fluid_start(fluid, flow, forms)
    return system, Y


def scaled_newton_system(system, Y):
    """(As, b, rr, cc): the equilibrated Jacobian and right-hand side −rr·R that the Newton factorises at Y."""
    from rtdc_analysis.sim.newton import equilibrated, in_fixed_pattern

    R, A, _ = system.evaluate(Y)
    rr, cc = equilibrated(A)
    As = in_fixed_pattern(sp.diags(rr) @ A @ sp.diags(cc), system)
    return As, -rr * R, rr, cc


# -------------------------------------------------------------------------------------
# build: the scaled Newton systems of one level, to /tmp (not the repository)
# -------------------------------------------------------------------------------------
def build(level: int, steps: int) -> None:
    """Save the equilibrated Newton system at the start state and after ``steps`` full Newton steps
    (taken with block-krylov), the fields and — below level 2 — PARDISO's solution as the reference."""
    import pickle

    from rtdc_analysis.sim import solvers

    CACHE.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    system, Y = build_fsi_system("square3d", level)
    fields = system.fields()
    (CACHE / f"fields_l{level}.pkl").write_bytes(pickle.dumps(fields))
    print(f"level {level}: {system.size:,} unknowns, built in {time.perf_counter() - t0:.0f} s", flush=True)
    for step in range(steps + 1):
        As, b, _, cc = scaled_newton_system(system, Y)
        sp.save_npz(CACHE / f"A_l{level}_s{step}.npz", As)
        ref = None
        if level < 2:  # no PARDISO factorisation of the level-2 system (~12 GB) on the shared machine
            fac = solvers.factorize(As, "pardiso")
            ref = fac.solve(b)
            fac.free()
        np.savez(CACHE / f"b_l{level}_s{step}.npz", b=b, **({"ref": ref} if ref is not None else {}))
        print(f"  step {step}: {As.nnz:,} entries saved", flush=True)
        if step < steps:
            fac = solvers.factorize(As, "block-krylov", fields=fields)
            Y = Y + cc * fac.solve(b)
            fac.free()


# -------------------------------------------------------------------------------------
# solve: one backend on a saved system, in this process (its peak RSS and time)
# -------------------------------------------------------------------------------------
class _PeakRSS:
    """Peak resident memory of this process between start() and stop(), sampled every 5 ms."""

    def __init__(self):
        import threading

        import psutil

        self._proc = psutil.Process()
        self._stop = threading.Event()
        self.baseline = self._proc.memory_info().rss
        self.peak = self.baseline
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._proc.memory_info().rss)
            self._stop.wait(0.005)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._proc.memory_info().rss)
        return float(self.peak - self.baseline)


def hierarchy_sizes(fac) -> list:
    """(block, unknowns per AMG level, bytes) of a block-krylov factorisation's hierarchies."""
    out = []
    for _, solve, _, _ in getattr(fac, "_blocks", []):
        amg = getattr(solve, "velocity", solve)
        h = getattr(amg, "hierarchy", None)
        if h is not None:
            out.append({"unknowns": [int(lv.A.shape[0]) for lv in h.levels], "bytes": amg.memory_bytes,
                        "operator_complexity": float(h.operator_complexity())})
    return out


def solve_one(level: int, step: int, method: str) -> dict:
    import pickle

    from rtdc_analysis.sim import solvers

    A = sp.load_npz(CACHE / f"A_l{level}_s{step}.npz").tocsr()
    data = np.load(CACHE / f"b_l{level}_s{step}.npz")
    b = data["b"]
    fields = pickle.loads((CACHE / f"fields_l{level}.pkl").read_bytes())
    row = {"level": level, "step": step, "backend": method, "unknowns": int(A.shape[0]), "entries": int(A.nnz)}
    t0 = time.perf_counter()
    estimate = solvers.backend(method, A).memory_estimate_bytes(A, fields=fields)
    row["estimate_bytes"], row["estimate_time_s"] = estimate, time.perf_counter() - t0
    meter = _PeakRSS()
    t0 = time.perf_counter()
    fac = solvers.factorize(A, method, fields=fields)
    t1 = time.perf_counter()
    x = fac.solve(b)
    t2 = time.perf_counter()
    row.update(setup_s=t1 - t0, solve_s=t2 - t1, time_s=t2 - t0, rss_delta_bytes=meter.stop(),
               held_bytes=fac.memory_bytes, iterations=getattr(fac, "iterations", None),
               residual=float(np.linalg.norm(A @ x - b) / np.linalg.norm(b)), hierarchies=hierarchy_sizes(fac),
               history=[float(h) for h in getattr(fac, "residual_history", [])])
    if "ref" in data:
        ref = data["ref"]
        row["error_vs_pardiso"] = float(np.linalg.norm(x - ref) / np.linalg.norm(ref))
    return row


def estimate(level: int, step: int) -> None:
    """Each backend's memory estimate for a saved system (PARDISO: its analysis phase only)."""
    import pickle

    from rtdc_analysis.sim import solvers

    A = sp.load_npz(CACHE / f"A_l{level}_s{step}.npz").tocsr()
    fields = pickle.loads((CACHE / f"fields_l{level}.pkl").read_bytes())
    for method in ("pardiso", "block-krylov"):
        meter = _PeakRSS()
        t0 = time.perf_counter()
        need = solvers.backend(method, A).memory_estimate_bytes(A, fields=fields)
        row = {"part": "estimate", "level": level, "step": step, "backend": method, "unknowns": int(A.shape[0]),
               "estimate_bytes": need, "time_s": time.perf_counter() - t0, "rss_delta_bytes": meter.stop(),
               "load": os.getloadavg()[0]}
        _save_row(JSON, row)
        print(f"L{level} s{step} {method}: estimate {need / 2**30:.2f} GiB in {row['time_s']:.0f} s "
              f"(RSS +{row['rss_delta_bytes'] / 2**20:.0f} MiB)", flush=True)


def _isolated(args: list) -> dict:
    """Run this script with ``args`` in a fresh process (its own peak RSS); its log passes through."""
    proc = subprocess.Popen([sys.executable, __file__, *args, "--single"], stdout=subprocess.PIPE, text=True)
    row = None
    for line in proc.stdout:
        if line.startswith("ROW "):
            row = json.loads(line[4:])
        else:
            print(line, end="", flush=True)
    if proc.wait() != 0 or row is None:
        raise RuntimeError(f"{args}: the run failed (exit code {proc.returncode})")
    return row


def _load_rows(path):
    return json.loads(path.read_text()) if path.exists() else []


def _save_row(path, row):
    rows = _load_rows(path) + [row]
    path.write_text(json.dumps(rows, indent=1))


JSON = HERE / "bench_solvers.json"


# -------------------------------------------------------------------------------------
# point: a full stationary 3D point with a backend (the fields reach it through fields())
# -------------------------------------------------------------------------------------
def run_point(level: int, method: str, radius_um: float = 5.0, emodulus_pa: float = 1500.0) -> dict:
    from rtdc_analysis.sim import newton, simulate

    coupled = []  # the factorisations of the coupled system (the fluid start's have no fields)
    real_factorize = newton.factorize

    def recording_factorize(A, method_, **kw):
        t0 = time.perf_counter()
        fac = real_factorize(A, method_, **kw)
        if kw.get("fields") is not None:
            coupled.append((fac, time.perf_counter() - t0))
        return fac

    newton.factorize = recording_factorize
    t0 = time.perf_counter()
    res = simulate("stationary", radius_um, emodulus_pa, geometry="square3d", mesh_level=level,
                   linear_method=method, progress=True)
    m, p = res.measures.iloc[0], res.parameters
    linear = [{"setup_s": t, "held_bytes": fac.memory_bytes, "solves": getattr(fac, "solves", None),
               "iterations": getattr(fac, "total_iterations", None)} for fac, t in coupled]
    return {"level": level, "backend": method, "radius_um": radius_um, "emodulus_pa": emodulus_pa,
            "deform": float(m["deform"]), "area_um": float(m["area_um"]), "wall_time_s": time.perf_counter() - t0,
            "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0,
            "coupled_unknowns": int(p["coupled_unknowns"]), "estimate_bytes": p["factorisation_bytes_estimate"],
            "newton_iterations": int(p["newton_iterations"]), "linear_solve_time_s": p["linear_solve_time_s"],
            "factorisations": linear}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("part", choices=["build", "solve", "estimate", "point", "report"])
    ap.add_argument("--level", type=int, default=1)
    ap.add_argument("--steps", type=int, default=2, help="build: Newton steps after the start state")
    ap.add_argument("--step", type=int, default=1, help="solve: which saved system")
    ap.add_argument("--backend", default="block-krylov")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--single", action="store_true", help="run once here and print the row (internal)")
    a = ap.parse_args()
    if a.part == "build":
        build(a.level, a.steps)
    elif a.part == "solve":
        if a.single:
            print("ROW " + json.dumps(solve_one(a.level, a.step, a.backend)))
            return
        load = os.getloadavg()[0]
        for rep in range(a.repeat):
            row = _isolated(["solve", "--level", str(a.level), "--step", str(a.step), "--backend", a.backend])
            row.update(repetition=rep, load_before=load, load_after=os.getloadavg()[0])
            load = row["load_after"]
            _save_row(JSON, row)
            print(f"L{a.level} s{a.step} {a.backend}: {row['time_s']:.1f} s (setup {row['setup_s']:.1f}), "
                  f"RSS +{row['rss_delta_bytes'] / 2**20:.0f} MiB, held {(row['held_bytes'] or 0) / 2**20:.0f} MiB, "
                  f"its {row['iterations']}, error {row.get('error_vs_pardiso', float('nan')):.1e}, "
                  f"load {row['load_before']:.1f}", flush=True)
    elif a.part == "estimate":
        estimate(a.level, a.step)
    elif a.part == "point":
        if a.single:
            print("ROW " + json.dumps(run_point(a.level, a.backend)))
            return
        load = os.getloadavg()[0]
        row = _isolated(["point", "--level", str(a.level), "--backend", a.backend])
        row.update(part="point", load_before=load, load_after=os.getloadavg()[0])
        _save_row(JSON, row)
        print(json.dumps(row, indent=1))
    else:
        report()


def report():
    """The table of benchmarks/README.md: medians over the repetitions of each (level, step, backend)."""
    groups = {}
    for r in _load_rows(JSON):
        if r.get("part") not in ("point", "estimate"):
            groups.setdefault((r["level"], r["step"], r["backend"]), []).append(r)
    print("| level | step | unknowns | backend | repetitions | time (median) | set-up | solve | peak RSS − RSS before "
          "| held by the backend | estimate before | GMRES iterations | error vs PARDISO | load |")
    print("| ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for (level, step, method), rs in sorted(groups.items()):
        med = {k: float(np.median([r[k] for r in rs])) for k in ("time_s", "setup_s", "solve_s", "rss_delta_bytes")}
        errors = [r["error_vs_pardiso"] for r in rs if r.get("error_vs_pardiso") is not None]
        loads = [r["load_before"] for r in rs]
        first = rs[0]
        print(f"| {level} | {step} | {first['unknowns']:,} | {method} | {len(rs)} | {med['time_s']:.1f} s "
              f"| {med['setup_s']:.1f} s | {med['solve_s']:.1f} s | {med['rss_delta_bytes'] / 2**20:,.0f} MiB "
              f"| {(first['held_bytes'] or 0) / 2**20:,.0f} MiB | {(first['estimate_bytes'] or 0) / 2**20:,.0f} MiB "
              f"| {first['iterations'] if first['iterations'] is not None else '—'} "
              f"| {f'{max(errors):.1e}' if errors else '—'} | {min(loads):.1f}–{max(loads):.1f} |")


if __name__ == "__main__":
    main()
