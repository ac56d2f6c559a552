"""Stationary shape of one cell in the RT-DC channel, and what it felt.

Simulates a cell of radius 5 µm and Young's modulus 1.5 kPa carried by the
seed's buffer (0.04 µl/s through a 20 µm channel), prints the shape measures a
camera would record, compares the Young's modulus that dclab's HE-2D-FEM-22 table
returns for that (area, deformation) with the simulated one, saves the result
and draws the contour and the surface stresses along the arc angle (seed Fig. 3.5).

    python examples/stationary_cell.py [--radius 5] [--emodulus 1500] [-o stationary_cell]
"""
from __future__ import annotations

import argparse
import pathlib


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--radius", type=float, default=5.0, help="cell radius in µm")
    p.add_argument("--emodulus", type=float, default=1500.0, help="Young's modulus in Pa")
    p.add_argument("--mesh-level", type=int, default=1)
    p.add_argument("-o", "--output", default="stationary_cell", help="output prefix (.h5, .png)")
    p.add_argument("--quick", action="store_true", help="mesh level 0 (seconds)")
    a = p.parse_args()
    if a.quick:
        a.mesh_level = 0

    from rtdc_analysis.resultplots import simulation_figure
    from rtdc_analysis.sim import simulate

    res = simulate("stationary", a.radius, a.emodulus, mesh_level=a.mesh_level, progress=not a.quick)
    m = res.measures.iloc[0]
    cols = ["velocity_m_s", "volume_um3", "volume_change", "area_um", "deform", "inert_ratio_raw",
            "deform_even", "deform_odd", "volume_rot"]
    print(res.measures[cols].T.to_string(header=False))
    try:
        from dclab.features.emodulus import get_emodulus

        e = get_emodulus(area_um=m["area_um"], deform=m["deform"], medium=6.0, channel_width=20.0, flow_rate=0.04,
                         px_um=0, temperature=None, lut_data="HE-2D-FEM-22")
        print(f"dclab HE-2D-FEM-22 says E = {float(e) * 1e3:.0f} Pa for this shape (simulated: {a.emodulus:.0f} Pa)")
    except ImportError:
        print("(install dclab to compare with its HE-2D-FEM-22 table)")

    out = pathlib.Path(a.output)
    res.save(out.with_suffix(".h5"))
    # contour and surface stresses along the arc angle in the package's style
    fig = simulation_figure(res)
    fig.savefig(out.with_suffix(".png"), dpi=110)
    print("wrote", out.with_suffix(".h5"), out.with_suffix(".png"))


if __name__ == "__main__":
    main()
