"""Seed Fig. 3.12 on the bundled simulated passages, in a few lines (no simulation needed).

    python examples/seed_grid_fig312.py [--store SWEEP/store.h5] [-o fig312.png] [--quick]

(seconds on the bundled curves; ``--quick`` is accepted like in every example)

For every simulated inflow run (default: the reference curves bundled with the
package): Kelvin–Voigt fits of I², D_even and D_odd over 50–280 µm after the inlet
(rtdc_analysis.closedloop.SIM_FIT_WINDOW_X_UM), E_a from this project's look-up table
on the relaxed shape, η_a = E_a·τ_a against the true η; then the figure.
"""
from __future__ import annotations

import argparse
import warnings

from rtdc_analysis import closedloop, plots, refcurves
from rtdc_analysis.store import ReferenceStore


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default=None, help="a sweep store (default: the bundled curves)")
    ap.add_argument("-o", "--output", default="fig312.png")
    ap.add_argument("--quick", action="store_true", help="the same (seconds)")
    args = ap.parse_args(argv)
    store = refcurves.reference_store() if args.store is None else ReferenceStore(args.store)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = closedloop.viscosity_rows(store.records(), lut="ours")
    rows["eta_a/eta"] = rows["eta_a_lut_pa_s"] / rows["eta_true_pa_s"]
    print(rows[["measure", "radius_um", "emodulus_pa", "eta_true_pa_s", "tau_a_s", "emodulus_a_pa",
                "eta_a_lut_pa_s", "eta_a/eta", "identified"]].to_string(index=False))
    fig = plots.viscosity_panels(rows, eta_a_column="eta_a_lut_pa_s",
                                 title="simulated inflow: η_a = E_a·τ_a against the true η")
    fig.savefig(args.output, dpi=120)
    print(f"figure written to {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
