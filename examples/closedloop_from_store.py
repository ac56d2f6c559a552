"""Closed loop on simulated passages from a reference-curve store (a sweep's store.h5).

Every finished inflow run of the store (radius, E, η from the simulator) is
rendered as 20 passages at 4 kHz, analysed, and its apparent viscosity
compared with the simulated one. This is the seed's Fig. 3.12 through a
camera; once the inflow scene runs, make the store with

    rtdc-analysis sweep seed_grid -o seed-sweep

and run

    python examples/closedloop_from_store.py seed-sweep/store.h5 [OUT.csv]
"""
import sys

import pandas as pd

from rtdc_analysis import closedloop
from rtdc_analysis.store import ReferenceStore

store = ReferenceStore(sys.argv[1])
rows = []
for rec in store.records():
    if rec.parameters.get("scene") != "inflow" or rec.contours is None:
        continue
    passage = closedloop.Passage.from_record(rec)
    res = closedloop.closed_loop(passage, closedloop.ClosedLoopSettings(frame_rate_hz=4000.0))
    # pooled columns: measured radius_um, E_a (emodulus_pa), eta_a_pa_s, and the truth
    rows.append(res.pooled.assign(run_id=rec.run_id))
    print(rec.run_id, res.summary().splitlines()[1])
if not rows:
    sys.exit("no finished inflow runs with contours in the store")
table = pd.concat(rows, ignore_index=True)
table.to_csv(sys.argv[2] if len(sys.argv) > 2 else "closedloop_from_store.csv", index=False)
# the seed's regression refitted on what the camera saw: η_true ~ r + E_a + η_a (I²)
correction, coefficients = closedloop.refit_correction(table)
print(coefficients.to_string(index=False))
