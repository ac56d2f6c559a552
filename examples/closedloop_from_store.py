"""Closed loop on simulated passages from a reference-curve store (a sweep's store.h5).

Every finished inflow run of the store (radius, E, η from the simulator) is
rendered as 20 passages at 4 kHz, analysed, and its apparent viscosity
compared with the simulated one. This is the seed's Fig. 3.12 through a
camera; once the inflow scene runs, make the store with

    rtdc-analysis sweep seed_grid -o seed-sweep

and run

    python examples/closedloop_from_store.py seed-sweep/store.h5 [OUT.csv]

Without a store it uses the simulated passages bundled with the package.
``--quick``: the first two runs, 4 passages each (seconds; what the test suite runs).
"""
import argparse
import sys

import pandas as pd

from rtdc_analysis import closedloop, refcurves
from rtdc_analysis.store import ReferenceStore

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("store", nargs="?", default=None, help="a sweep store (default: the bundled runs)")
ap.add_argument("output", nargs="?", default="closedloop_from_store.csv")
ap.add_argument("--quick", action="store_true", help="two runs, 4 passages each (seconds)")
args = ap.parse_args()
store = refcurves.reference_store() if args.store is None else ReferenceStore(args.store)
settings = closedloop.ClosedLoopSettings(frame_rate_hz=4000.0, **({"n_cells": 4} if args.quick else {}))
rows = []
for rec in store.records():
    if rec.parameters.get("scene") != "inflow" or rec.contours is None:
        continue
    if args.quick and len(rows) == 2:
        break
    passage = closedloop.Passage.from_record(rec)
    res = closedloop.closed_loop(passage, settings)
    # pooled columns: measured radius_um, E_a (emodulus_pa), eta_a_pa_s, and the truth
    rows.append(res.pooled.assign(run_id=rec.run_id))
    print(rec.run_id, res.summary().splitlines()[1])
if not rows:
    sys.exit("no finished inflow runs with contours in the store")
table = pd.concat(rows, ignore_index=True)
table.to_csv(args.output, index=False)
print(f"wrote {args.output}")
# the seed's regression refitted on what the camera saw: η_true ~ r + E_a + η_a (I²)
try:
    correction, coefficients = closedloop.refit_correction(table)
except ValueError as exc:  # too few runs (e.g. --quick)
    print(f"regression not refitted: {exc}")
else:
    print(coefficients.to_string(index=False))
