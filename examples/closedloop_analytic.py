"""Closed loop on an analytic passage: how well does the imaging chain recover τ, E and η?

A cell of r = 5 µm and E = 1.5 kPa (its stationary shape on the HE-2D-FEM-22
isoline, so dclab must be installed) relaxes after the channel inlet with
τ = 0.3 ms. Twenty passages are rendered at 4 kHz and 0.34 µm/px, segmented,
tracked and fitted; the pooled Kelvin–Voigt fit of I², D_even and D_odd is
compared with the truth, and with the same fit on the true contours.

    python examples/closedloop_analytic.py [OUT_DIR] [--quick]

``--quick``: 4 passages instead of 20 (seconds; what the test suite runs).
"""
import argparse
import pathlib

from rtdc_analysis import closedloop, plots

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("out_dir", nargs="?", default="closedloop-example")
ap.add_argument("--quick", action="store_true", help="4 passages (seconds)")
args = ap.parse_args()
out = pathlib.Path(args.out_dir)
out.mkdir(exist_ok=True)
lut, note = closedloop.default_lut()
passage = closedloop.kelvin_voigt_passage(5.0, 3e-4, emodulus_pa=1500.0 if lut else None,
                                          eps1=None if lut else 1.5, lut=lut)
settings = closedloop.ClosedLoopSettings(frame_rate_hz=4000.0, pixel_size_um=0.34, n_cells=4 if args.quick else 20)
res = closedloop.closed_loop(passage, settings, lut=lut, keep_stack=True)
print(res.summary())
res.pooled.to_csv(out / "pooled.csv", index=False)
res.tracks.to_csv(out / "tracks.csv", index=False)
inlet = res.stack.meta["inlet_x_image_um"]
tr = res.tracks
fits = {m: tr[tr["measure"] == m].set_index("track_id") for m in ("inert_ratio_sq",)}
fig = plots.curves_with_fits(res.events[res.events["track_id"] >= 0], inlet_x_um=inlet,
                             fits=fits, max_tracks=6)
fig.savefig(out / "curves.png", dpi=120)
print(f"written: {out}/pooled.csv, tracks.csv, curves.png")
