"""Young's modulus look-up: rtdc_analysis.emodulus vs dclab, side by side.

Run from the repository root:

    OMP_NUM_THREADS=1 python benchmarks/bench_emodulus.py

For each event count, the same (area_um, deform) events go through
``dclab.features.emodulus.get_emodulus`` (which triangulates the table on every
call) and through ``rtdc_analysis.emodulus.get_emodulus`` (first call: builds
and caches the triangulation; repeated calls: look-up only). Prints a table
with the ratio and the largest relative difference, and saves
``benchmarks/bench_emodulus.png``.
"""
from __future__ import annotations

import pathlib
import time
import warnings

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
SIZES = (2_000, 20_000, 200_000, 1_000_000)
CONDITIONS = {
    "table's own (W 20, Q 0.04, no px corr.)": dict(channel_width_um=20.0, flow_rate_ul_s=0.04,
                                                    pixel_size_um=0.0),
    "scaled (W 30, Q 0.16, CellCarrier 23 °C, px 0.34)": dict(
        channel_width_um=30.0, flow_rate_ul_s=0.16, medium="CellCarrier", temperature_c=23.0,
        pixel_size_um=0.34),
}


def _events(n, rng):
    # cells in the usual RT-DC range; some fall outside each table on purpose
    return rng.uniform(30.0, 250.0, n), rng.uniform(0.003, 0.09, n)


def _dclab_call(area, deform, lut, cond, lut_viscosity):
    from dclab.features.emodulus import get_emodulus

    if "medium" in cond:
        kw = dict(medium=cond["medium"], temperature=cond["temperature_c"],
                  visc_model="buyukurganci-2022")
    else:
        kw = dict(medium=lut_viscosity, temperature=None, visc_model=None)
    return get_emodulus(deform=deform, area_um=area, lut_data=lut,
                        channel_width=cond["channel_width_um"], flow_rate=cond["flow_rate_ul_s"],
                        px_um=cond["pixel_size_um"], **kw) * 1e3


def _timeit(fn, min_time=0.5, max_reps=200):
    reps, start = 0, time.perf_counter()
    while True:
        fn()
        reps += 1
        elapsed = time.perf_counter() - start
        if elapsed > min_time or reps >= max_reps:
            return elapsed / reps


def main():
    from rtdc_analysis import emodulus
    from rtdc_analysis.io.lut import read_lut

    warnings.simplefilter("ignore")
    rng = np.random.default_rng(0)
    rows = []
    # warm-up: imports and first-use costs of both libraries are not measured
    _dclab_call(*_events(100, rng), "HE-2D-FEM-22", CONDITIONS[next(iter(CONDITIONS))], 6.0)
    emodulus.get_emodulus(*_events(100, rng), lut="HE-3D-FEM-22")
    print("| LUT | condition | events | dclab [events/s] | ours, 1st call [events/s] | "
          "ours, repeated [events/s] | repeated / dclab | max rel. diff | NaN equal |")
    print("|---|---|---:|---:|---:|---:|---:|---:|:-:|")
    for lut in ("LE-2D-FEM-19", "HE-2D-FEM-22", "HE-3D-FEM-22"):
        eta_lut = read_lut(lut).fluid_viscosity_mpa_s
        for cname, cond in CONDITIONS.items():
            for n in SIZES:
                area, deform = _events(n, rng)
                emodulus._CACHE.clear()  # the first call pays for the triangulation
                t0 = time.perf_counter()
                ours = emodulus.get_emodulus(area, deform, lut=lut, **cond,
                                             viscosity_model="buyukurganci-2022")
                first = time.perf_counter() - t0
                t0 = time.perf_counter()
                ref = _dclab_call(area, deform, lut, cond, eta_lut)
                t_dclab = time.perf_counter() - t0
                t_ours = _timeit(lambda: emodulus.get_emodulus(
                    area, deform, lut=lut, **cond, viscosity_model="buyukurganci-2022"))
                ok = ~np.isnan(ref)
                rel = float(np.max(np.abs(ours[ok] - ref[ok]) / ref[ok])) if ok.any() else 0.0
                same_nan = bool(np.array_equal(np.isnan(ours), np.isnan(ref)))
                rows.append((lut, cname, n, n / t_dclab, n / first, n / t_ours, rel, same_nan))
                print(f"| {lut} | {cname} | {n:,} | {n / t_dclab:,.0f} | {n / first:,.0f} | "
                      f"{n / t_ours:,.0f} | {t_dclab / t_ours:,.0f}× | {rel:.1e} | "
                      f"{'yes' if same_nan else 'NO'} |")
    _chart(rows)


def _chart(rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CONDITIONS), figsize=(11, 4), sharey=True,
                             constrained_layout=True)
    for ax, cname in zip(np.atleast_1d(axes), CONDITIONS):
        for k, lut in enumerate(("LE-2D-FEM-19", "HE-2D-FEM-22", "HE-3D-FEM-22")):
            sel = [r for r in rows if r[0] == lut and r[1] == cname]
            n = [r[2] for r in sel]
            ax.loglog(n, [r[3] for r in sel], "s--", color=f"C{k}", label=f"dclab {lut}")
            ax.loglog(n, [r[5] for r in sel], "o-", color=f"C{k}",
                      label=f"ours, repeated {lut}")
            ax.loglog(n, [r[4] for r in sel], ":", color=f"C{k}", alpha=0.6)
        ax.axhline(1e6, color="0.5", lw=0.8)
        ax.set_title(cname, fontsize=9)
        ax.set_xlabel("events per call")
    np.atleast_1d(axes)[0].set_ylabel("events / s")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.suptitle("Young's modulus look-up: dclab (dashed) vs rtdc_analysis (solid: repeated "
                 "calls, dotted: first call)", fontsize=9)
    out = HERE / "bench_emodulus.png"
    fig.savefig(out, dpi=120)
    print(f"\nchart: {out}")


if __name__ == "__main__":
    main()
