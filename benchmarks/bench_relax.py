"""Kelvin–Voigt fits: plain lmfit vs our lmfit reference vs the batch path.

Run from the repository root:

    OMP_NUM_THREADS=1 python benchmarks/bench_relax.py

1. Speed and agreement. The same noisy synthetic curves (40 samples over the
   fit window, ε(t) = 1.1 + 0.1·exp(−t/τ), τ/T uniform in [0.1, 0.45], noise
   σ = 0.003) are fitted by
   - plain lmfit: ``lmfit.Model`` with the usual data-based start (ε1 = last
     value, ε2 = first − last, τ = T/3), bounds, default settings, no interval;
   - ``relax.fit_kelvin_voigt``: lmfit with an analytic Jacobian, plus the
     profile-likelihood interval of τ;
   - ``relax.fit_kelvin_voigt_batch``: variable projection, all curves at once
     (with and without the profile interval).
   lmfit is timed on at most 300 curves; rates are fits per second.
2. Identifiability: bias and spread of τ over 300 noise realisations on a grid
   of τ/T and noise level (noise relative to the amplitude at the window
   start), next to the fraction the ``identified`` flag accepts.

Prints markdown tables and saves ``benchmarks/bench_relax.png``.
"""
from __future__ import annotations

import pathlib
import time
import warnings

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
N_SAMPLES = 40
T_S = np.linspace(0.0, 1.36e-3, N_SAMPLES)  # 250 µm at 0.184 m/s
WINDOW_S = T_S[-1]
SIZES = (100, 1000, 10000)
LMFIT_MAX = 300


def _curves(m, rng, ratio=None, noise=0.003, amplitude=0.1):
    taus = (rng.uniform(0.1, 0.45, m) if ratio is None else np.full(m, ratio)) * WINDOW_S
    ys = [1.1 + amplitude * np.exp(-T_S / tau) + rng.normal(0, noise, N_SAMPLES)
          for tau in taus]
    return taus, ys


def _plain_lmfit(y):
    import lmfit

    model = lmfit.Model(lambda t, eps1, eps2, tau: eps1 + eps2 * np.exp(-t / tau))
    dt = T_S[1] - T_S[0]
    params = model.make_params(eps1=y[-1], eps2=y[0] - y[-1],
                               tau=dict(value=WINDOW_S / 3, min=dt / 20, max=20 * WINDOW_S))
    return model.fit(y, params, t=T_S)


def _rate(fn, items):
    t0 = time.perf_counter()
    out = fn(items)
    return len(items) / (time.perf_counter() - t0), out


def speed_table(rng):
    from rtdc_analysis import relax

    rows = []
    print("| curves | plain lmfit [fits/s] | fit_kelvin_voigt (lmfit + profile CI) [fits/s] | "
          "batch + CI [fits/s] | batch, no CI [fits/s] | batch+CI / plain lmfit | "
          "max |Δτ|/τ vs ours-lmfit | max |Δτ|/τ vs plain lmfit | plain lmfit RSS above batch |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    relax.fit_kelvin_voigt(T_S, _curves(1, rng)[1][0])  # warm-up (imports)
    for m in SIZES:
        _, ys = _curves(m, rng)
        sub = ys[:LMFIT_MAX]
        r_plain, plain = _rate(lambda c: [_plain_lmfit(y) for y in c], sub)
        r_ours, ours = _rate(lambda c: [relax.fit_kelvin_voigt(T_S, y) for y in c], sub)
        r_batch, batch = _rate(lambda c: relax.fit_kelvin_voigt_batch([T_S] * len(c), c), ys)
        r_noci, _ = _rate(lambda c: relax.fit_kelvin_voigt_batch([T_S] * len(c), c, ci=False),
                          ys)
        k = len(sub)
        ident = batch["identified"].to_numpy()[:k] & np.array([f.identified for f in ours])
        tau_b = batch["tau_s"].to_numpy()[:k]
        d_ours = np.max(np.abs(tau_b / np.array([f.tau_s for f in ours]) - 1)[ident])
        tau_p = np.array([p.params["tau"].value for p in plain])
        d_plain = np.max(np.abs(tau_b / tau_p - 1)[ident])
        rss_p = np.array([np.sum(p.residual ** 2) for p in plain])
        worse = np.mean(rss_p > batch["rss"].to_numpy()[:k] * (1 + 1e-12))
        rows.append((m, r_plain, r_ours, r_batch, r_noci))
        print(f"| {m:,} | {r_plain:,.0f} | {r_ours:,.0f} | {r_batch:,.0f} | {r_noci:,.0f} | "
              f"{r_batch / r_plain:,.0f}× | {d_ours:.1e} | {d_plain:.1e} | {100 * worse:.0f} % |")
    return rows


RATIOS = (0.01, 0.03, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 2.0)
NOISES = (0.01, 0.03, 0.1)


def identifiability_table(rng, m=300):
    from rtdc_analysis import relax

    dt = T_S[1] - T_S[0]
    grid = {}
    print("\n| τ/T | τ/Δt | noise/amplitude | median bias | relative spread | "
          "identified | spread among identified |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for noise in NOISES:
        for ratio in RATIOS:
            tau = ratio * WINDOW_S
            _, ys = _curves(m, rng, ratio=ratio, noise=noise * 0.1)
            res = relax.fit_kelvin_voigt_batch([T_S] * m, ys)
            est = res["tau_s"].to_numpy() / tau
            q25, q50, q75 = np.nanpercentile(est, [25, 50, 75])
            spread = (q75 - q25) / 1.349 / q50
            ident = res["identified"].to_numpy()
            if ident.sum() >= 10:
                i25, i50, i75 = np.percentile(est[ident], [25, 50, 75])
                spread_i = f"{(i75 - i25) / 1.349 / i50:.3f}"
            else:
                spread_i = "–"
            grid[(noise, ratio)] = (q50 - 1, spread, ident.mean())
            print(f"| {ratio:g} | {tau / dt:.2g} | {noise:g} | {q50 - 1:+.3f} | {spread:.3f} | "
                  f"{100 * ident.mean():.0f} % | {spread_i} |")
    return grid


def chart(speed_rows, grid):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    labels = ["plain lmfit", "fit_kelvin_voigt\n(lmfit + CI)", "batch + CI", "batch, no CI"]
    for j, (m, *rates) in enumerate(speed_rows):
        ax1.bar(np.arange(4) + 0.27 * (j - 1), rates, width=0.27, label=f"{m:,} curves")
    ax1.set_xticks(np.arange(4), labels, fontsize=8)
    ax1.set_yscale("log")
    ax1.axhline(1000, color="0.4", lw=0.8, ls="--")
    ax1.set_ylabel("fits / s")
    ax1.legend(fontsize=8)
    ax1.set_title("Kelvin–Voigt fits of 40-sample curves (one core)", fontsize=9)
    dt_ratio = (T_S[1] - T_S[0]) / WINDOW_S
    ax2.axvspan(2 * dt_ratio, 0.5, color="C2", alpha=0.12, label="identified range")
    for k, noise in enumerate(NOISES):
        spread = [grid[(noise, r)][1] for r in RATIOS]
        ident = np.array([grid[(noise, r)][2] for r in RATIOS])
        ax2.loglog(RATIOS, spread, "-", color=f"C{k}", label=f"noise {noise:g} × amplitude")
        ax2.loglog(np.array(RATIOS)[ident > 0.5], np.array(spread)[ident > 0.5], "o",
                   color=f"C{k}")
        ax2.loglog(np.array(RATIOS)[ident <= 0.5], np.array(spread)[ident <= 0.5], "x",
                   color=f"C{k}")
    ax2.set_xlabel("τ / fit window T")
    ax2.set_ylabel("relative spread of τ (IQR / 1.349)")
    ax2.set_title("spread of τ; o: flag 'identified' for most curves, x: not", fontsize=9)
    ax2.legend(fontsize=8)
    out = HERE / "bench_relax.png"
    fig.savefig(out, dpi=120)
    print(f"\nchart: {out}")


def main():
    warnings.simplefilter("ignore")
    rng = np.random.default_rng(0)
    speed_rows = speed_table(rng)
    grid = identifiability_table(rng)
    chart(speed_rows, grid)


if __name__ == "__main__":
    main()
