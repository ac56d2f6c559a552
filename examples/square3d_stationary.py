"""A cell in the real square channel (3D) next to the axisymmetric model, and which model to use.

Simulates the stationary shape of a cell of r = 5 µm, E = 1.5 kPa in the
20 × 20 µm channel at 0.04 µl/s in 3D (quarter domain, ~2 min on one core)
and in the axisymmetric pipe of the equivalent radius (~10 s), reads the
Young's modulus back from dclab's HE-3D-FEM-22 / HE-2D-FEM-22 tables
(requires dclab), plots both camera contours and asks
:func:`rtdc_analysis.sim.model_selection.choose_model` which model a 2 %
tolerance needs for a few cells (the error map of our own runs).

    python examples/square3d_stationary.py [OUT_DIR] [--quick]

``--quick``: a coarse 3D mesh and a short channel section (seconds, for the tests;
its numbers are a few per cent off).
"""
import argparse
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pandas as pd

from rtdc_analysis.emodulus import get_emodulus
from rtdc_analysis.sim import simulate
from rtdc_analysis.sim.model_selection import choose_model, default_error_map

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("out_dir", nargs="?", default="square3d-example")
ap.add_argument("--quick", action="store_true", help="coarse meshes (seconds)")
args = ap.parse_args()
out = pathlib.Path(args.out_dir)
out.mkdir(exist_ok=True)
r_um, e_pa = 5.0, 1500.0
coarse = dict(upstream_um=25.0, downstream_um=25.0,
              sizes_um={"interface": 2.6, "cell": 3.5, "wall": 3.5, "far": 7.0}) if args.quick else {}
square = simulate("stationary", r_um, e_pa, geometry="square3d", mesh_level=0, progress=not args.quick,
                  **coarse)
axi = simulate("stationary", r_um, e_pa, geometry="axisymmetric", mesh_level=0 if args.quick else 1)
rows = []
for name, res, lut in (("square3d", square, "HE-3D-FEM-22"), ("axisymmetric", axi, "HE-2D-FEM-22")):
    m = res.measures.iloc[0]
    e_back = float(get_emodulus([m["area_um"]], [m["deform"]], lut=lut, pixel_size_um=0.0)[0])
    rows.append({"model": name, "deform": m["deform"], "area_um": m["area_um"], "velocity_m_s": m["velocity_m_s"],
                 "lut": lut, "emodulus_from_lut_pa": e_back, "wall_time_s": res.parameters["wall_time_s"]})
table = pd.DataFrame(rows)
print(table.to_string(index=False))
table.to_csv(out / "square3d_vs_axisymmetric.csv", index=False)
square.save(out / "square3d.h5")

fig, ax = plt.subplots(figsize=(5, 4))
for name, res in (("square channel (3D, projected along z)", square), ("axisymmetric pipe", axi)):
    c = res.contours[0]
    ax.plot(list(c[:, 0]) + [c[0, 0]], list(c[:, 1]) + [c[0, 1]], label=name)
ax.set_aspect("equal")
ax.set_xlabel("x [µm] (flow →)")
ax.set_ylabel("y [µm]")
ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig(out / "square3d_contours.png", dpi=120)

# which model for which cell? our runs' error map (HE-3D-FEM-22 where we have no 3D run)
error_map = default_error_map()
print(error_map[["radius_um", "emodulus_pa", "reference", "deform_error", "emodulus_error"]].to_string(index=False))
for r, e in ((4.0, 3000.0), (5.0, 1500.0), (7.0, 1000.0)):
    choice = choose_model(r, e, 0.02, error_map)
    print(f"r = {r:g} µm, E = {e:g} Pa, 2 % in E: {choice.model} ({choice.reason})")
