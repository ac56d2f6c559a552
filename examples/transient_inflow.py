"""A cell's passage through the channel inlet: its deformation over time, and its relaxation time.

Simulates a Kelvin–Voigt cell (radius 5 µm, Young's modulus 1.5 kPa, viscosity
0.125 Pa s by default) released at rest at x = −100 µm in the wide inlet region
and carried through the channel inlet (x = 0) to the end of the 300 µm channel
(seed §3.3.2, Fig. 3.6–3.8). Prints the deformation peak at the inlet, the
stationary deformation it reaches, the volume conservation and the apparent
relaxation time τ_a fitted to the squared inertia ratio I² (seed §3.5), saves
the result and draws D(x), I²(x) with the fit, and the surface stresses
(Fig. 3.5).

    python examples/transient_inflow.py [--radius 5] [--emodulus 1500] [--viscosity 0.125]
                                        [--mesh-level 1] [-o transient_inflow]

Level 1 (default) takes about 5 min on one core; ``--mesh-level 0`` about 3 min
(deformation ~1 % high, see benchmarks/README.md, "Transient passage"). ``--quick``:
mesh level 0 and only the first 20 µm of the approach (seconds, for the tests; no fit).
"""
from __future__ import annotations

import argparse
import pathlib


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--radius", type=float, default=5.0, help="cell radius in µm")
    p.add_argument("--emodulus", type=float, default=1500.0, help="Young's modulus in Pa")
    p.add_argument("--viscosity", type=float, default=0.125, help="cell viscosity in Pa s")
    p.add_argument("--mesh-level", type=int, default=1)
    p.add_argument("--x-end", type=float, default=300.0, help="end position of the cell centre in µm")
    p.add_argument("-o", "--output", default="transient_inflow", help="output prefix (.h5, .png)")
    p.add_argument("--quick", action="store_true", help="mesh level 0, x from −100 to −80 µm")
    a = p.parse_args()
    if a.quick:
        a.mesh_level, a.x_end = 0, -80.0

    import numpy as np

    from rtdc_analysis.relax import fit_relaxation_curve
    from rtdc_analysis.resultplots import simulation_figure
    from rtdc_analysis.sim import simulate

    res = simulate("inflow", a.radius, a.emodulus, a.viscosity, mesh_level=a.mesh_level, x_end_um=a.x_end,
                   progress=not a.quick, on_failure="return")
    out = pathlib.Path(a.output)
    res.save(out.with_suffix(".h5"))
    m = res.measures
    x, d, t = m["x_um"].to_numpy(), m["deform"].to_numpy(), m["time_s"].to_numpy()
    if not res.complete:
        print(f"the passage stopped at x = {x[-1]:.1f} µm: {res.parameters['failure_message']}")
    k = int(np.argmax(d))
    d_250 = f"{np.interp(250, x, d):.5f}" if x[-1] >= 250 else "not reached"
    print(f"peak deformation {d[k]:.5f} at x = {x[k]:.1f} µm; D at x = 250 µm: {d_250}; "
          f"largest volume change {np.abs(m['volume_change']).max():.1e}; {res.parameters['wall_time_s']:.0f} s")
    i2 = m["inert_ratio_raw"].to_numpy() ** 2
    fit = fit_relaxation_curve(x, i2, t_s=t, window_x_um=(50.0, 250.0))
    tau = a.viscosity / a.emodulus
    print(f"Kelvin–Voigt fit of I² over x = 50–250 µm: τ_a = {fit.tau_s * 1e6:.1f} µs "
          f"(the material's η_c/E = {tau * 1e6:.1f} µs; identified: {fit.identified} {fit.reason})")

    # D(x), area, I, contours, surface stresses in the package's style (as `rtdc-analysis plot`)
    fig = simulation_figure(res)
    fig.savefig(out.with_suffix(".png"), dpi=120)
    print(f"-> {out.with_suffix('.h5')}, {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
