"""The passage library: its cost, the refitted regression, and the library inversion against Kelvin–Voigt.

Parts (results cached in ``benchmarks/_work/library/``):

- ``library``: collect the finished runs of the library sweep
  (``rtdc_analysis/configs/passage_library.toml``) into a store, build the
  library (the largest complete tensor grid; off-grid runs are the held-out
  points), print its grid, size and cost per passage; ``--bundle`` copies it to
  ``rtdc_analysis/data/passage_library.npz``.
- ``curves``: without a camera — the true simulated curves of the held-out points
  fitted by the library, and by Kelvin–Voigt (η_a = E·τ_a from I², E_a from our
  LUT, η_corr with the paper's and with our regression, refitted on the library's
  own runs: every r).
- ``render``: through the camera — every held-out passage rendered as 20 cells
  at random phases (0.34 µm/px, noise ×1) at 2, 4 and 10 kHz, 4 noise seeds,
  segmented, tracked, Kelvin–Voigt fits (cached per loop; needs no library).
- ``loop``: per track and pooled, Kelvin–Voigt η_a, η_corr (paper's and ours)
  and the library fit (r, E, η) against the truth; run time per track of each.
- ``speed``: the batch inversion on one core, tracks/s (tracks of the 4 kHz
  loops, replicated).
- ``report``: tables, ``bench_library_comparison.png`` and the committed copies
  ``bench_library_{curves,loop}.csv``, ``bench_library_speed.json``.

    OMP_NUM_THREADS=1 python benchmarks/bench_library.py --part all [--sweep DIR] [--bundle]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time
import warnings

import numpy as np
import pandas as pd

HERE = pathlib.Path(__file__).resolve().parent
WORK = HERE / "_work" / "library"
SWEEP = HERE / "_work" / "library-sweep"
FRAME_RATES_HZ = (2000.0, 4000.0, 10000.0)
SEEDS = (0, 1, 2, 3)
#: the held-out passages (off the library grid; rtdc_analysis/configs/passage_library.toml)
HELD_OUT = {(4.5, 1200.0, 0.18), (5.5, 2200.0, 0.09), (3.6, 1250.0, 0.4), (6.4, 2500.0, 0.7)}
#: the seed's inflow grid (§3.5; rtdc_analysis/configs/seed_grid.toml)
SEED_RADII_UM = (3.0, 5.0, 7.0)
SEED_MODULI_PA = (1000.0, 1500.0, 3000.0)
SEED_VISCOSITIES_PA_S = (0.03125, 0.0625, 0.125, 0.25, 0.5, 1.0)
KV_WINDOW_X_UM = (50.0, 280.0)        # closedloop.SIM_FIT_WINDOW_X_UM
KV_STATIONARY_X_UM = (230.0, 270.0)   # closedloop.SIM_STATIONARY_X_UM


def _store(sweep: pathlib.Path) -> pathlib.Path:
    from rtdc_analysis import store

    WORK.mkdir(parents=True, exist_ok=True)
    files = sorted((sweep / "runs").glob("*.h5"))
    return store.collect(files, WORK / "store.h5")


def _library():
    from rtdc_analysis.passage_library import PassageLibrary

    return PassageLibrary.load(WORK / "passage_library.npz")


def _held_out(lib):
    from rtdc_analysis.store import ReferenceStore

    want = {tuple(k) for k in lib.meta.get("off_grid_runs", [])}
    out = []
    for rec in ReferenceStore(WORK / "store.h5").records():
        p = rec.parameters
        key = (float(p["radius_um"]), float(p["emodulus_pa"]), float(p["viscosity_pa_s"]))
        if key in want and lib.contains(*key):
            out.append(rec)
    return out


def part_library(sweep: pathlib.Path, bundle: bool) -> None:
    import shutil

    from rtdc_analysis.passage_library import BUNDLED_LIBRARY_PATH, library_from_store
    from rtdc_analysis.store import ReferenceStore

    path = _store(sweep)
    runs = ReferenceStore(path).runs()
    lib = library_from_store(path)
    out = lib.save(WORK / "passage_library.npz", overwrite=True)
    done = runs[runs["status"] == "done"]
    print(f"\n## Library ({path}: {len(done)} of {len(runs)} runs done, "
          f"{int((runs['status'] == 'failed').sum())} failed)")
    for _, r in runs[runs["status"] == "failed"].iterrows():
        print(f"  failed: r = {r['radius_um']:g} µm, E = {r['emodulus_pa']:g} Pa, η = {r['viscosity_pa_s']:g} "
              f"Pa s: {str(r.get('reason', ''))[:120]}")
    print(f"grid r = {lib.radius_um.tolist()} µm, E = {lib.emodulus_pa.tolist()} Pa, "
          f"η = {lib.viscosity_pa_s.tolist()} Pa s: {lib.shape}, {int(lib.valid_nodes().sum())} complete")
    wall = done["wall_time_s"].to_numpy(float)
    print(f"cost per passage (wall, one niced worker, shared machine): median {np.median(wall):.0f} s, "
          f"range {wall.min():.0f}-{wall.max():.0f} s, total {wall.sum() / 60:.0f} min")
    levels = done["mesh_level"].value_counts().sort_index() if "mesh_level" in done else {}
    print("runs per mesh level: " + ", ".join(f"level {int(k)}: {v}" for k, v in dict(levels).items()))
    for node in lib.meta["failed_nodes"]:
        r, e, eta, reason, x_last = node
        kept = f"its curve kept to x = {x_last:.0f} µm" if x_last is not None else "no curve kept"
        print(f"  filled node r = {r:g} µm, E = {e:g} Pa, η = {eta:g} Pa s ({kept}): {reason[:90]}")
    for r, e, eta, level, turn in lib.meta.get("unresolved_nodes", []):
        print(f"  under-resolved surface: r = {r:g} µm, E = {e:g} Pa, η = {eta:g} Pa s, level {level}: {turn:.0f}°")
    print(f"held-out (off-grid) runs: {lib.meta['off_grid_runs']}")
    print(f"code versions: {lib.meta['code_versions']}")
    print(f"{out}: {out.stat().st_size / 1e6:.2f} MB")
    (WORK / "library.json").write_text(json.dumps({
        "grid": {"radius_um": lib.radius_um.tolist(), "emodulus_pa": lib.emodulus_pa.tolist(),
                 "viscosity_pa_s": lib.viscosity_pa_s.tolist()},
        "wall_s_median": float(np.median(wall)), "wall_s_total": float(wall.sum()),
        "n_done": int(len(done)), "n_runs": int(len(runs)), "size_mb": out.stat().st_size / 1e6,
        "failed_nodes": lib.meta["failed_nodes"], "unresolved_nodes": lib.meta.get("unresolved_nodes", [])},
        indent=1))
    if bundle:
        if out.stat().st_size > 20e6:
            print("not bundled: larger than 20 MB")
        else:
            shutil.copyfile(out, BUNDLED_LIBRARY_PATH)
            print(f"bundled -> {BUNDLED_LIBRARY_PATH}")


def _correction_ours():
    path = WORK / "correction.json"
    if not path.exists():
        return None
    from rtdc_analysis.relax import ViscosityCorrection

    return ViscosityCorrection(**json.loads(path.read_text()))


def part_curves() -> None:
    """No camera: held-out true curves, library fit against Kelvin–Voigt (+ regression)."""
    from rtdc_analysis import library_fit as lf
    from rtdc_analysis import passage_analyses as pa
    from rtdc_analysis.relax import PAPER_CORRECTION
    from rtdc_analysis.store import ReferenceStore

    lib = _library()
    # the regression refitted on the library's own runs (true E, every r), as the seed did: one run per
    # node, the one the library took (the finest mesh), and the held-out runs
    chosen = set(lib.meta["parameters"]) | {r.run_id for r in _held_out(lib)}
    recs = [r for r in ReferenceStore(WORK / "store.h5").records() if r.run_id in chosen]
    rows = pa.viscosity_rows(recs, measures=("inert_ratio_sq",), lut="ours")
    held = {r.run_id for r in _held_out(lib)}
    fit_rows = rows[~rows["run_id"].isin(held)]
    ours, table = pa.refit_correction(fit_rows, drop_at_bound=True, drop_unbounded=True)
    ours_lut, table_lut = pa.refit_correction(fit_rows, drop_at_bound=True, drop_unbounded=True,
                                              eta_a_column="eta_a_lut_pa_s",
                                              emodulus_column="emodulus_a_pa")
    print(f"\n## Regression refitted on the library's runs ({table.attrs['n_samples']} rows, τ bounded by the "
          "data and not at the search bound; true E / E_a from our LUT)")
    print(pd.concat([table.set_index("term"), table_lut.set_index("term")["ours"].rename("ours, E_a LUT")],
                    axis=1).to_string(float_format=lambda v: f"{v:.4g}"))
    seed = fit_rows[fit_rows["radius_um"].isin(SEED_RADII_UM) & fit_rows["emodulus_pa"].isin(SEED_MODULI_PA)
                    & np.isclose(fit_rows["eta_true_pa_s"].to_numpy(float)[:, None], SEED_VISCOSITIES_PA_S).any(1)]
    if len(seed):
        _, t_seed = pa.refit_correction(seed, drop_at_bound=True, drop_unbounded=True)
        _, t_seed_lut = pa.refit_correction(seed, drop_at_bound=True, drop_unbounded=True,
                                            eta_a_column="eta_a_lut_pa_s", emodulus_column="emodulus_a_pa")
        print(f"\n## The same on the seed's inflow grid only ({len(seed)} runs, {t_seed.attrs['n_samples']} rows used)")
        print(pd.concat([t_seed.set_index("term"), t_seed_lut.set_index("term")["ours"].rename("ours, E_a LUT")],
                        axis=1).to_string(float_format=lambda v: f"{v:.4g}"))
    (WORK / "correction.json").write_text(json.dumps({
        "coef_radius_per_um": ours_lut.coef_radius_per_um, "coef_emodulus_per_pa": ours_lut.coef_emodulus_per_pa,
        "coef_eta_a": ours_lut.coef_eta_a, "intercept_pa_s": ours_lut.intercept_pa_s, "r2": ours_lut.r2,
        "n_samples": ours_lut.n_samples}))
    out = []
    for rec in _held_out(lib):
        p = rec.parameters
        m = rec.measures
        sel = (m["x_um"] >= lf.DEFAULT_WINDOW_X_UM[0]) & (m["x_um"] <= lf.DEFAULT_WINDOW_X_UM[1])
        ev = pd.DataFrame({"track_id": 0, "pos_x": m["x_um"][sel], "area_um": m["area_um"][sel],
                           "deform": m["deform"][sel], "inert_ratio_sq": m["inert_ratio_raw"][sel] ** 2})
        f = lf.fit_library_tracks(ev, lib, camera=lf.CameraModel(pixel_size_um=0.0)).iloc[0]
        kv = rows[rows["run_id"] == rec.run_id].iloc[0]
        eta = float(p["viscosity_pa_s"])
        e_a, eta_a = kv["emodulus_a_pa"], kv["eta_a_lut_pa_s"]
        out.append({"radius_um": p["radius_um"], "emodulus_pa": p["emodulus_pa"], "eta_pa_s": eta,
                    "library_eta_err": f["viscosity_pa_s"] / eta - 1,
                    "library_E_err": f["emodulus_pa"] / p["emodulus_pa"] - 1,
                    "library_r_err": f["radius_um"] / p["radius_um"] - 1, "library_identified": f["identified"],
                    "kv_eta_a_err": eta_a / eta - 1, "kv_E_a_err": e_a / p["emodulus_pa"] - 1,
                    "kv_eta_corr_paper_err": float(PAPER_CORRECTION(eta_a, p["radius_um"], e_a)) / eta - 1,
                    "kv_eta_corr_ours_err": float(ours_lut(eta_a, p["radius_um"], e_a)) / eta - 1})
    df = pd.DataFrame(out)
    df.to_csv(WORK / "curves.csv", index=False)
    print("\n## Held-out simulated curves without a camera (relative errors)")
    print(df.to_string(index=False, float_format=lambda v: f"{v:+.3f}"))


def _render_one(rec, rate, seed) -> dict:
    """The camera part of one loop (frames, events, tracks) and the Kelvin–Voigt fits; cached."""
    from rtdc_analysis import closedloop, relax
    from rtdc_analysis.loop_lut import our_lut
    from rtdc_analysis.passages import Passage

    p = rec.parameters
    key = f"r{p['radius_um']:g}_E{p['emodulus_pa']:g}_eta{p['viscosity_pa_s']:g}_{rate:g}Hz_s{seed}"
    path = WORK / "loops" / f"{key}.pkl"
    if path.exists():
        return pd.read_pickle(path)
    passage = Passage.from_record(rec)
    keep = np.flatnonzero(passage.x_um >= -40.0)
    first = max(int(keep[0]) - 1, 0)
    passage = Passage(passage.time_s[first:], passage.x_um[first:], passage.velocity_m_s[first:],
                      passage.contours_um[first:], passage.truth)
    s = closedloop.ClosedLoopSettings(frame_rate_hz=rate, pixel_size_um=0.34, n_cells=20, seed=seed,
                                      window_x_um=KV_WINDOW_X_UM, stationary_x_um=KV_STATIONARY_X_UM,
                                      measures=("inert_ratio_sq",))
    t0 = time.perf_counter()
    res = closedloop.closed_loop(passage, s, lut="ours")
    t_loop = time.perf_counter() - t0
    inlet = -s.view_x_um[0]   # the image x of the channel inlet (closedloop.render_passages)
    table = our_lut()
    t0 = time.perf_counter()
    with warnings.catch_warnings():   # Kelvin–Voigt per track, timed alone (I², lmfit, E_a from our LUT)
        warnings.simplefilter("ignore")
        kv = relax.analyse_tracks(res.events, inlet_x_um=inlet, window_x_um=KV_WINDOW_X_UM,
                                  stationary_x_um=KV_STATIONARY_X_UM, lut=table,
                                  channel_width_um=table.channel_width_um, flow_rate_ul_s=table.flow_rate_ul_s,
                                  pixel_size_um=0.34)
    t_kv = time.perf_counter() - t0
    out = {"parameters": dict(p), "rate": rate, "seed": seed, "inlet": inlet, "events": res.events,
           "kv": kv, "kv_pool": res.pooled[res.pooled["measure"] == "inert_ratio_sq"].iloc[0].to_dict(),
           "t_loop": t_loop, "t_kv": t_kv}
    path.parent.mkdir(parents=True, exist_ok=True)
    pd.to_pickle(out, path)
    return out


def _evaluate(saved, lib, correction_ours) -> dict:
    """Per-track and pooled errors of Kelvin–Voigt (+ regressions) and the library fit for one loop."""
    from rtdc_analysis import library_fit as lf

    p, rate, seed, ev, kv, kv_pool = (saved[k] for k in ("parameters", "rate", "seed", "events", "kv", "kv_pool"))
    inlet = saved["inlet"]
    cam = lf.CameraModel(frame_rate_hz=rate, pixel_size_um=0.34)
    lib_tr = lf.fit_library_tracks(ev, lib, inlet_x_um=inlet, camera=cam)
    lib_pool = lf.fit_library_tracks(ev, lib, inlet_x_um=inlet, camera=cam, pooled=True).iloc[0]
    e_true, eta_true = float(p["emodulus_pa"]), float(p["viscosity_pa_s"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kv_corr_ours = correction_ours(kv["eta_a_pa_s"], kv["radius_um"], kv["emodulus_pa"]) \
            if correction_ours else np.full(len(kv), np.nan)
        pool_corr_ours = float(correction_ours(kv_pool["eta_a_pa_s"], kv_pool["radius_um"],
                                               kv_pool["emodulus_pa"])) if correction_ours else np.nan
    kv_ok = kv["identified"].to_numpy(bool) & np.isfinite(kv["emodulus_pa"].to_numpy(float))
    lib_ok = lib_tr["identified"].to_numpy(bool)

    def med_abs(v, ok):
        v = np.asarray(v, float)[ok]
        v = v[np.isfinite(v)]
        return float(np.median(np.abs(v))) if v.size else np.nan

    def med(v, ok):
        v = np.asarray(v, float)[ok]
        v = v[np.isfinite(v)]
        return float(np.median(v)) if v.size else np.nan

    eta_err_kv = kv["eta_a_pa_s"].to_numpy(float) / eta_true - 1
    eta_err_corr = kv["eta_corr_pa_s"].to_numpy(float) / eta_true - 1
    eta_err_ours = np.asarray(kv_corr_ours, float) / eta_true - 1
    eta_err_lib = lib_tr["viscosity_pa_s"].to_numpy(float) / eta_true - 1
    e_err_lib = lib_tr["emodulus_pa"].to_numpy(float) / e_true - 1
    e_err_kv = kv["emodulus_pa"].to_numpy(float) / e_true - 1
    n_tr = len(kv)
    return {
        "radius_um": p["radius_um"], "emodulus_pa": e_true, "eta_pa_s": eta_true, "tau_s": eta_true / e_true,
        "frame_rate_hz": rate, "seed": seed, "n_events": len(ev), "n_tracks": n_tr,
        "samples_per_track": float(lib_tr["n_samples"].median()) if len(lib_tr) else np.nan,
        "kv_identified": float(kv_ok.mean()) if n_tr else np.nan,
        "lib_identified": float(lib_ok.mean()) if len(lib_tr) else np.nan,
        "kv_eta_a_abs": med_abs(eta_err_kv, kv_ok), "kv_eta_a_bias": med(eta_err_kv, kv_ok),
        "kv_corr_paper_abs": med_abs(eta_err_corr, kv_ok), "kv_corr_ours_abs": med_abs(eta_err_ours, kv_ok),
        "kv_E_abs": med_abs(e_err_kv, np.isfinite(e_err_kv)),
        "lib_eta_abs": med_abs(eta_err_lib, lib_ok), "lib_eta_bias": med(eta_err_lib, lib_ok),
        "lib_eta_abs_flagged": med_abs(eta_err_lib, ~lib_ok),
        "lib_eta_abs_all": med_abs(eta_err_lib, np.ones(len(lib_tr), bool)),
        "lib_eta_rel_se": med(lib_tr["viscosity_stderr_pa_s"] / lib_tr["viscosity_pa_s"], lib_ok),
        "lib_eta_rel_interp": med(lib_tr["viscosity_interp_error_pa_s"] / lib_tr["viscosity_pa_s"], lib_ok),
        "lib_eta_rel_camera": med(lib_tr["viscosity_camera_error_pa_s"] / lib_tr["viscosity_pa_s"], lib_ok),
        # share of identified tracks whose η error lies within 2× the stated uncertainty
        # (noise ⊕ interpolation ⊕ camera offsets)
        "lib_eta_covered": float(np.mean((np.abs(eta_err_lib) <= 2 * np.sqrt(
            lib_tr["viscosity_stderr_pa_s"]**2 + lib_tr["viscosity_interp_error_pa_s"]**2
            + lib_tr["viscosity_camera_error_pa_s"]**2) / lib_tr["viscosity_pa_s"])
            [lib_ok])) if lib_ok.any() else np.nan,
        "lib_E_abs": med_abs(e_err_lib, lib_ok), "lib_E_bias": med(e_err_lib, lib_ok),
        "lib_r_bias": med(lib_tr["radius_um"].to_numpy(float) / float(p["radius_um"]) - 1, lib_ok),
        "pool_kv_eta_a": kv_pool["eta_a_pa_s"] / eta_true - 1,
        "pool_kv_corr_paper": kv_pool["eta_corr_pa_s"] / eta_true - 1,
        "pool_kv_corr_ours": pool_corr_ours / eta_true - 1,
        "pool_lib_eta": lib_pool["viscosity_pa_s"] / eta_true - 1,
        "pool_lib_E": lib_pool["emodulus_pa"] / e_true - 1,
        "pool_lib_identified": bool(lib_pool["identified"]), "pool_lib_reason": lib_pool["reason"],
        "s_per_track_kv": saved["t_kv"] / max(n_tr, 1),
        "s_per_track_lib": lib_tr.attrs["seconds"] / max(len(lib_tr), 1),
        "s_loop": saved["t_loop"],
    }


def _held_out_records():
    from rtdc_analysis.store import ReferenceStore

    out = []
    for rec in ReferenceStore(WORK / "store.h5").records():
        p = rec.parameters
        key = (float(p["radius_um"]), float(p["emodulus_pa"]), float(p["viscosity_pa_s"]))
        if key in HELD_OUT:
            out.append(rec)
    return out


def part_render(sweep: pathlib.Path, seeds=SEEDS) -> None:
    """The camera part of the loops of every finished held-out passage (no library needed)."""
    _store(sweep)
    for rec in _held_out_records():
        for seed in seeds:
            for rate in FRAME_RATES_HZ:
                t0 = time.perf_counter()
                saved = _render_one(rec, rate, seed)
                print(f"{saved['parameters']['radius_um']:g} µm, {saved['parameters']['emodulus_pa']:g} Pa, "
                      f"{saved['parameters']['viscosity_pa_s']:g} Pa s, {rate / 1e3:g} kHz, seed {seed}: "
                      f"{len(saved['kv'])} tracks ({time.perf_counter() - t0:.0f} s)", flush=True)


def part_loop() -> None:
    lib = _library()
    corr = _correction_ours()
    rows = []
    for f in sorted((WORK / "loops").glob("*.pkl")):
        saved = pd.read_pickle(f)
        p = saved["parameters"]
        if not lib.contains(p["radius_um"], p["emodulus_pa"], p["viscosity_pa_s"]):
            print(f"{f.name}: outside the library, skipped")
            continue
        row = _evaluate(saved, lib, corr)
        rows.append(row)
        print(f"r {row['radius_um']:g} E {row['emodulus_pa']:g} η {row['eta_pa_s']:g} "
              f"{row['frame_rate_hz'] / 1e3:g} kHz seed {row['seed']}: {row['n_tracks']} tracks, η |err| KV "
              f"{row['kv_eta_a_abs']:.3f}, +paper {row['kv_corr_paper_abs']:.3f}, +ours "
              f"{row['kv_corr_ours_abs']:.3f}, library {row['lib_eta_abs']:.3f} "
              f"(identified {row['lib_identified']:.2f}); E library {row['lib_E_abs']:.3f}", flush=True)
    pd.DataFrame(rows).to_csv(WORK / "loop.csv", index=False)


def part_speed() -> None:
    from rtdc_analysis import closedloop, relax
    from rtdc_analysis import library_fit as lf
    from rtdc_analysis.passages import Passage

    from rtdc_analysis.store import ReferenceStore

    lib = _library()
    rec = (_held_out(lib) or list(ReferenceStore(WORK / "store.h5").records()))[0]
    passage = Passage.from_record(rec)
    res = closedloop.closed_loop(passage, closedloop.ClosedLoopSettings(n_cells=20, seed=5,
                                                                        measures=("inert_ratio_sq",)), lut=None)
    ev = res.events[res.events["track_id"] >= 0]
    n_copies = int(np.ceil(5000 / ev["track_id"].nunique()))
    big = pd.concat([ev.assign(track_id=ev["track_id"] + 100000 * k) for k in range(n_copies)], ignore_index=True)
    cam = lf.CameraModel()
    times = []
    for _ in range(3):
        t0 = time.process_time()
        tab = lf.fit_library_tracks(big, lib, inlet_x_um=30.0, camera=cam)
        times.append(time.process_time() - t0)
    out = {"library": float(np.median(times)), "library_best": float(np.min(times))}
    n = len(tab)
    sub = big[big["track_id"] < 100000 * 4]
    t0 = time.perf_counter()
    kv = relax.fit_tracks(sub, inlet_x_um=30.0, window_x_um=KV_WINDOW_X_UM)
    t_kv = time.perf_counter() - t0
    t0 = time.perf_counter()
    kvb = relax.fit_tracks(big, inlet_x_um=30.0, window_x_um=KV_WINDOW_X_UM, method="batch")
    t_kvb = time.perf_counter() - t0
    # the same tracks against a library of the size (5 r x 5 E x 6 η) of closed-form curves:
    # the cost grows with the node count
    from rtdc_analysis.passage_library import library_from_model

    def kv_curves(r, e, eta, x):
        t = np.maximum(x, 0.0) / ((0.12 + 0.01 * r) * 1e6)
        d = 0.009 * (r / 5) ** 2 * 1500 / e * (1 + 2 * np.exp(-t * e / eta))
        return {"deform": d, "inert_ratio_sq": 1 + 8 * d, "area_um": np.pi * r**2 * (1 + 0.5 * d)}

    big_lib = library_from_model(kv_curves, np.linspace(2.5, 8, 5), np.geomspace(600, 6000, 5),
                                 np.geomspace(0.02, 4, 6))
    t0 = time.process_time()
    tab_big = lf.fit_library_tracks(big, big_lib, inlet_x_um=30.0, camera=cam)
    t_big = time.process_time() - t0
    result = {"n_tracks": n, "samples_per_track": float(tab["n_samples"].mean()),
              "library_nodes": int(np.prod(lib.shape)), "library_tracks_per_s": n / out["library"],
              "library_cpu_s_median": out["library"], "library_cpu_s_best": out["library_best"], "repetitions": 3,
              "library_150_nodes_tracks_per_s": len(tab_big) / t_big,
              "kv_lmfit_tracks_per_s": len(kv) / t_kv, "kv_batch_tracks_per_s": len(kvb) / t_kvb}
    (WORK / "speed.json").write_text(json.dumps(result, indent=1))
    print(f"\n## Batch speed (one core): {n} tracks, {result['samples_per_track']:.1f} sightings per track "
          f"in the window: library ({result['library_nodes']} nodes) {result['library_tracks_per_s']:.0f} tracks/s "
          f"(median of 3: {out['library']:.2f} CPU s, best {out['library_best']:.2f}), "
          f"150 nodes {result['library_150_nodes_tracks_per_s']:.0f} tracks/s; "
          f"Kelvin–Voigt lmfit {result['kv_lmfit_tracks_per_s']:.0f}, batch {result['kv_batch_tracks_per_s']:.0f} "
          "tracks/s")


def part_report() -> None:
    import shutil

    path = WORK / "loop.csv"
    if not path.exists():
        print("no loop results")
        return
    for name, keep in (("curves.csv", "bench_library_curves.csv"), ("loop.csv", "bench_library_loop.csv"),
                       ("speed.json", "bench_library_speed.json")):   # the committed copies
        if (WORK / name).exists():
            shutil.copyfile(WORK / name, HERE / keep)
    df = pd.read_csv(path)
    cols = ["kv_eta_a_abs", "kv_corr_paper_abs", "kv_corr_ours_abs", "lib_eta_abs", "lib_eta_abs_flagged",
            "lib_identified", "kv_identified", "lib_E_abs", "kv_E_abs", "lib_eta_rel_se", "lib_eta_rel_interp",
            "lib_eta_rel_camera", "lib_eta_covered", "s_per_track_kv", "s_per_track_lib"]
    cols = [c for c in cols if c in df]
    print("\n## Through the camera: median over tracks (identified ones), then over seeds")
    g = df.groupby(["frame_rate_hz", "radius_um", "emodulus_pa", "eta_pa_s"])[cols].median()
    print(g.to_string(float_format=lambda v: f"{v:.3g}"))
    print("\n## Per frame rate: median over held-out points and seeds")
    h = df.groupby("frame_rate_hz")[cols].median()
    h["ratio_kv_ours_over_library"] = h["kv_corr_ours_abs"] / h["lib_eta_abs"]
    h["ratio_kv_paper_over_library"] = h["kv_corr_paper_abs"] / h["lib_eta_abs"]
    print(h.to_string(float_format=lambda v: f"{v:.3g}"))
    pool = df.groupby("frame_rate_hz")[["pool_kv_eta_a", "pool_kv_corr_paper", "pool_kv_corr_ours",
                                        "pool_lib_eta", "pool_lib_E"]].agg(lambda v: np.median(np.abs(v)))
    print("\n## Pooled tracks (all 20 cells as one curve): median |error|")
    print(pool.to_string(float_format=lambda v: f"{v:.3g}"))
    _chart(df)


def _chart(df) -> None:
    import matplotlib
    import matplotlib.ticker

    from rtdc_analysis import plots

    fig, axes = plots.new_figure(2, len(FRAME_RATES_HZ), width_in=12.0, height_in=6.5, squeeze=False)
    methods = [("kv_eta_a_abs", "Kelvin–Voigt η_a = E_a·τ_a", "o"),
               ("kv_corr_paper_abs", "η_a + paper's regression", "s"),
               ("kv_corr_ours_abs", "η_a + our regression", "D"),
               ("lib_eta_abs", "library inversion", "*")]
    for j, rate in enumerate(FRAME_RATES_HZ):
        d = df[df["frame_rate_hz"] == rate]
        ax = axes[0][j]
        shown = False
        for k, (col, label, mk) in enumerate(methods):
            g = d.groupby("eta_pa_s")[col].median()
            ax.plot(g.index * (1 + 0.04 * (k - 1.5)), 100 * g.to_numpy(), mk, color=plots.color(k), label=label)
            shown |= bool(np.any(np.isfinite(g.to_numpy()) & (g.to_numpy() > 0)))
        ax.set_xscale("log")
        etas = sorted(d["eta_pa_s"].unique())
        ax.set_xticks(etas, [f"{v:g}" for v in etas])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        if shown:
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
            ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        else:
            ax.text(0.5, 0.5, "no track identified", transform=ax.transAxes, ha="center", fontsize=8)
        ax.set_xlabel("true cell viscosity η [Pa s]")
        ax.set_ylabel("median |η error| [%]")
        ax.set_title(f"{rate / 1e3:g} kHz, 0.34 µm/px, noise ×1", fontsize=9)
        ax = axes[1][j]
        for k, (col, label, mk) in enumerate([("kv_E_abs", "E_a from our LUT", "o"),
                                               ("lib_E_abs", "E from the library", "*")]):
            g = d.groupby("emodulus_pa")[col].median()
            ax.plot(g.index / 1e3, 100 * g.to_numpy(), mk, color=plots.color(2 * k), label=label)
        if not np.isfinite(d[["kv_E_abs", "lib_E_abs"]].to_numpy(float)).any():
            ax.text(0.5, 0.5, "no track identified", transform=ax.transAxes, ha="center", fontsize=8)
        ax.set_xlabel("true Young's modulus E [kPa]")
        ax.set_ylabel("median |E error| [%]")
    plots.legend_outside(axes[0][-1])
    plots.legend_outside(axes[1][-1])
    fig.suptitle("held-out simulated passages (off the library grid) through the camera: per-track "
                 "errors, identified tracks, median over 4 seeds", fontsize=9)
    fig.savefig(HERE / "bench_library_comparison.png", dpi=120, bbox_inches="tight")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", default="all",
                    choices=("all", "library", "curves", "render", "loop", "speed", "report"))
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS), help="noise seeds of the loops")
    ap.add_argument("--sweep", default=str(SWEEP), help="the library sweep's output folder")
    ap.add_argument("--bundle", action="store_true", help="copy the library into rtdc_analysis/data")
    args = ap.parse_args(argv)
    parts = ["library", "curves", "render", "loop", "speed", "report"] if args.part == "all" else [args.part]
    for part in parts:
        if part == "library":
            part_library(pathlib.Path(args.sweep), args.bundle)
        elif part == "curves":
            part_curves()
        elif part == "render":
            part_render(pathlib.Path(args.sweep), tuple(args.seeds))
        elif part == "loop":
            part_loop()
        elif part == "speed":
            part_speed()
        else:
            part_report()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
