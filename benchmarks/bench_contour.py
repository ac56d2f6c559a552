"""Contour measures: ours against dcnum and dclab (masks) and against a literal
per-contour implementation of the seed's formulas (contours), side by side.

Usage (from the repository root)::

    python benchmarks/bench_contour.py [--n-masks 2000] [--n-contours 20000]

Prints a table (events/s and the ratio to the reference, measured in one run
on the same inputs, plus the largest difference of the values) and saves
``benchmarks/bench_contour.png``.
"""
from __future__ import annotations

import argparse
import pathlib
import time
import warnings

import numpy as np

HERE = pathlib.Path(__file__).parent


def cell_masks(n, h=80, w=250, px=0.34, seed=0):
    """Bullet-shaped cells of radius 4–8 µm, the RT-DC channel view."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    masks = np.zeros((n, h, w), bool)
    for i in range(n):
        r = rng.uniform(4, 8) / px
        cx, cy = rng.uniform(40, 210), rng.uniform(34, 46)
        phi = np.arctan2(yy - cy, xx - cx)
        e = rng.uniform(0, 0.1)
        rr = r * (1 + e * np.cos(2 * phi) - 0.3 * e * np.cos(3 * phi))
        masks[i] = np.hypot(xx - cx, yy - cy) < rr
    return masks


def smooth_contours(n, n_points=100, seed=1):
    """Simulator-like float contours (µm): bullet shapes with a few modes."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, n_points, endpoint=False)
    r = rng.uniform(4, 8, n)[:, None]
    e = rng.uniform(0, 0.15, n)[:, None]
    rr = r * (1 + e * np.cos(2 * t) - 0.3 * e * np.cos(3 * t) + 0.02 * e * np.cos(4 * t))
    pts = np.stack([rr * np.cos(t), rr * np.sin(t)], axis=-1).reshape(-1, 2)
    offs = np.arange(n + 1) * n_points
    return pts, offs


def seed_literal(c, n_modes=10, n_res=128, grid_kind="periodic"):
    """The seed's App. 3A written out per contour, as a lab script would.

    (3A.1)–(3A.6) on the polygon; (3A.7)–(3A.10) with reconstruction at the
    contour's own angles and D of that polygon (3.18). ``grid_kind="seed"``
    resamples on the seed's φ̄ ∈ [−π, π] with Δφ̄ = 2π/(N̄ − 1), which counts
    the direction ±π twice; "periodic" uses N̄ angles over one turn.
    Returns (A, L, D, I, D_even, D_odd).
    """
    x, y = c[:, 0], c[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cr = x * y1 - x1 * y
    a = cr.sum() / 2
    L = np.hypot(x1 - x, y1 - y).sum()
    xb = (cr * (x + x1)).sum() / (6 * a)
    yb = (cr * (y + y1)).sum() / (6 * a)
    X, Y = x - xb, y - yb
    X1, Y1 = np.roll(X, -1), np.roll(Y, -1)
    cb = X * Y1 - X1 * Y
    ixx = (cb * (Y**2 + Y * Y1 + Y1**2)).sum() / 12
    iyy = (cb * (X**2 + X * X1 + X1**2)).sum() / 12
    D = 1 - 2 * np.sqrt(np.pi * abs(a)) / L
    r = np.hypot(X, Y)
    phi = np.arctan2(Y, X)
    order = np.argsort(phi)
    if grid_kind == "seed":
        grid = np.linspace(-np.pi, np.pi, n_res)
        dphi = 2 * np.pi / (n_res - 1)
    else:
        grid = -np.pi + 2 * np.pi * np.arange(n_res) / n_res
        dphi = 2 * np.pi / n_res
    rbar = np.interp(grid, phi[order], r[order], period=2 * np.pi)
    k = np.arange(n_modes)
    ak = dphi / np.pi * (rbar[:, None] * np.cos(np.outer(grid, k))).sum(0)
    bk = dphi / np.pi * (rbar[:, None] * np.sin(np.outer(grid, k))).sum(0)
    ph = np.sort(phi)
    out = []
    for par in (0, 1):
        sel = (k % 2 == par) & (k > 0)
        rr = ak[0] / 2 + (ak[sel] * np.cos(np.outer(ph, k[sel]))
                          + bk[sel] * np.sin(np.outer(ph, k[sel]))).sum(1)
        px_, py_ = rr * np.cos(ph), rr * np.sin(ph)
        ar = 0.5 * abs((px_ * np.roll(py_, -1) - np.roll(px_, -1) * py_).sum())
        le = np.hypot(np.roll(px_, -1) - px_, np.roll(py_, -1) - py_).sum()
        out.append(1 - 2 * np.sqrt(np.pi * ar) / le)
    return abs(a), L, D, np.sqrt(iyy / ixx), out[0], out[1]


def best_of(fn, repeat=3):
    best = np.inf
    res = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = fn()
        best = min(best, time.perf_counter() - t0)
    return best, res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-masks", type=int, default=2000)
    ap.add_argument("--n-contours", type=int, default=20000)
    args = ap.parse_args(argv)

    from rtdc_analysis import _kernels as kernels

    n_threads = kernels.get_num_threads()

    from rtdc_analysis import contour as C

    px = 0.34
    masks = cell_masks(args.n_masks)
    n = len(masks)
    C.measure_masks(masks[:20], px, columns="all")  # compile / load the kernels
    rows = []

    # ---- masks: dclab-compatible set ------------------------------------
    from dcnum.feat.feat_contour.moments import moments_based_features
    from dcnum.feat.feat_contour.volume import volume_from_contours

    def dcnum_run():
        ref = moments_based_features(masks, px, ret_contour=True)
        ref["volume"] = volume_from_contours(ref["contour"], ref["pos_x"], ref["pos_y"],
                                             px)["volume"]
        return ref

    t_dcnum, ref = best_of(dcnum_run)

    def dclab_run():
        import dclab.features.contour as dcont
        import dclab.features.inert_ratio as dinert
        import dclab.features.volume as dvol

        conts = dcont.get_contour(masks)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ir = dinert.get_inert_ratio_cvx(conts)
            vol = dvol.get_volume(conts, ref["pos_x"], ref["pos_y"], px)
        return ir, vol

    t_dclab, (ir_dclab, vol_dclab) = best_of(dclab_run, repeat=1)
    kernels.set_num_threads(1)
    t_ours1, ours = best_of(lambda: C.measure_masks(masks, px))
    kernels.set_num_threads(n_threads)
    t_ours2, _ = best_of(lambda: C.measure_masks(masks, px))
    diffs = {}
    for feat in ["deform", "area_um", "pos_x", "inert_ratio_cvx", "inert_ratio_raw", "volume"]:
        r = ref[feat]
        diffs[feat] = np.nanmax(np.abs(ours[feat].to_numpy() - r) / np.abs(r))
    worst = max(diffs.values())
    rows.append(("masks → dclab set", "dcnum moments+volume (1 proc)", n / t_dcnum, None, 0.0))
    rows.append(("masks → dclab set", "dclab contour+inert_cvx+volume", n / t_dclab, None,
                 np.nanmax(np.abs(ours["inert_ratio_cvx"].to_numpy() - ir_dclab) / ir_dclab)))
    rows.append(("masks → dclab set", "ours, 1 thread", n / t_ours1, t_dcnum / t_ours1, worst))
    rows.append(("masks → dclab set", f"ours, {n_threads} threads",
                 n / t_ours2, t_dcnum / t_ours2, worst))

    # ---- contours: seed set including Fourier ---------------------------
    pts, offs = smooth_contours(args.n_contours)
    N = len(offs) - 1
    kernels.set_num_threads(1)
    t_seed1, seed_tab = best_of(lambda: C.measure((pts, offs), columns="seed"))
    kernels.set_num_threads(n_threads)
    t_seed2, _ = best_of(lambda: C.measure((pts, offs), columns="seed"))
    n_lit = min(N, 2000)
    t0 = time.perf_counter()
    lit = np.array([seed_literal(pts[offs[i]:offs[i + 1]]) for i in range(n_lit)])
    t_lit = (time.perf_counter() - t0) * N / n_lit
    st = seed_tab.iloc[:n_lit]
    err_basic = max(np.max(np.abs(st[c].to_numpy() - lit[:, j]) / np.abs(lit[:, j]))
                    for j, c in enumerate(["area_um_raw", "perimeter_um_raw", "deform_raw",
                                           "inert_ratio_raw"]))
    err_fourier = max(np.max(np.abs(st[c].to_numpy() - lit[:, j]))
                      for j, c in ((4, "deform_even"), (5, "deform_odd")))
    lit_seed = np.array([seed_literal(pts[offs[i]:offs[i + 1]], grid_kind="seed")
                         for i in range(n_lit)])
    err_seed_grid = max(np.max(np.abs(lit_seed[:, j] - lit[:, j])) for j in (4, 5))
    d_scale = np.median(st["deform_raw"])
    rows.append(("contours → seed set", "literal App. 3A per contour (numpy)", N / t_lit, None,
                 0.0))
    rows.append(("contours → seed set", "ours, 1 thread", N / t_seed1, t_lit / t_seed1,
                 err_basic))
    rows.append(("contours → seed set", f"ours, {n_threads} threads",
                 N / t_seed2, t_lit / t_seed2, err_basic))
    kernels.set_num_threads(1)
    t_all1, _ = best_of(lambda: C.measure((pts, offs), columns="all"))
    rows.append(("contours → all columns", "ours, 1 thread", N / t_all1, None, None))

    print(f"\n{'task':24s} {'implementation':38s} {'events/s':>10s} {'ratio':>7s} "
          f"{'max rel. diff':>13s}")
    for task, impl, rate, ratio, diff in rows:
        rs = f"{ratio:7.1f}" if ratio else "      –"
        ds = f"{diff:13.1e}" if diff is not None else "            –"
        print(f"{task:24s} {impl:38s} {rate:10.0f} {rs} {ds}")
    print(f"\nmasks: {n} cells of 80×250 px (radius 4–8 µm at {px} µm/px), "
          f"mean {np.diff(C.contours_from_masks(masks[:200])[1]).mean():.0f} contour points; "
          f"per-feature max rel. diff to dcnum: "
          + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()))
    print(f"contours: {N} smooth 100-point contours (median D {d_scale:.3f}); our D_even/D_odd "
          f"(smooth reconstructed curve) differ from the literal per-contour version "
          f"(polygon at the contour's own angles) by ≤ {err_fourier:.1e} absolute; the seed's "
          f"grid that counts ±π twice would move them by up to {err_seed_grid:.1e} at N̄ = 128")

    # ---- accuracy against cost: D_even vs number of resampling angles ----
    from rtdc_analysis.contour import measure

    # pixel contours carry staircase harmonics that alias into the low modes
    # unless r(φ) is sampled densely enough
    cp, co = C.contours_from_masks(masks[:50])
    truth = measure((cp, co), n_modes=10, n_resample=8192)
    sub_pts, sub_offs = smooth_contours(20000)
    res_list = [20, 32, 64, 128, 256, 512]
    errs, costs = [], []
    kernels.set_num_threads(1)
    for nr in res_list:
        m = measure((cp, co), n_modes=10, n_resample=nr)
        errs.append(max(np.max(np.abs(m.deform_even - truth.deform_even)),
                        np.max(np.abs(m.deform_odd - truth.deform_odd))))
        tt, _ = best_of(lambda: measure((sub_pts, sub_offs), columns="seed", n_resample=nr),
                        repeat=5)
        costs.append(tt / 20000 * 1e6)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.2))
    labels = [f"{t}\n{i}" for t, i, *_ in rows]
    rates = [r[2] for r in rows]
    colors = ["#888" if r[3] is None and "ours" not in r[1] else "#1f77b4" for r in rows]
    ax[0].barh(range(len(rows)), rates, color=colors)
    ax[0].set_yticks(range(len(rows)), labels, fontsize=7)
    ax[0].set_xscale("log")
    ax[0].set_xlabel("events per second (log)")
    ax[0].set_title("throughput, one run on this machine (grey: reference)")
    ax[0].invert_yaxis()
    ax[1].loglog(costs, np.maximum(errs, 1e-16), "o-")
    for nr, c, e in zip(res_list, costs, errs):
        ax[1].annotate(f"N̄={nr}", (c, max(e, 1e-16)), fontsize=7)
    ax[1].set_xlabel("cost per contour, seed set, 1 thread [µs]")
    ax[1].set_ylabel("max |error| of D_even, D_odd\n(50 pixel contours, vs N̄ = 8192)")
    ax[1].set_title("accuracy against cost: resampling angles")
    fig.tight_layout()
    out = HERE / "bench_contour.png"
    fig.savefig(out, dpi=120)
    print("\nD_even/D_odd error vs N̄: " + ", ".join(
        f"{nr}: {e:.1e} ({c:.1f} µs)" for nr, e, c in zip(res_list, errs, costs)))
    print(f"chart: {out}")


if __name__ == "__main__":
    main()
