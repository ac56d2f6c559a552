"""A small Young's-modulus look-up table of our own, used by dclab.

Simulates a 3 × 3 grid of cell radii and moduli in two worker processes, writes
``lut_RA-example.txt`` in dclab's format, and looks up the modulus of one
simulated (area, deformation) pair with dclab's ``get_emodulus`` on our table and
on dclab's HE-2D-FEM-22.

    python examples/stationary_lut.py [--mesh-level 1] [-o lut_RA-example.txt] [--quick]

``--quick``: a 2 × 2 grid at mesh level 0 in one process (seconds, for the tests).
"""
from __future__ import annotations

import argparse


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mesh-level", type=int, default=1)
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("-o", "--output", default="lut_RA-example.txt")
    p.add_argument("--quick", action="store_true", help="2 × 2 grid, mesh level 0, one process")
    a = p.parse_args()
    radii, moduli = [4.0, 5.0, 6.0], [1500.0, 3000.0, 6000.0]
    if a.quick:
        radii, moduli, a.mesh_level, a.processes = [5.0, 6.0], [1500.0, 3000.0], 0, 1

    from rtdc_analysis.io.lut import write_lut
    from rtdc_analysis.sim.lutgen import generate_lut, lut_from_points

    points = generate_lut(radii, moduli, processes=a.processes,
                          mesh_level=a.mesh_level)
    print(points[["radius_um", "emodulus_pa", "status", "area_um", "deform", "wall_time_s"]].to_string(index=False))
    lut = lut_from_points(points, identifier="RA-example", sim_kwargs={"mesh_level": a.mesh_level})
    write_lut(a.output, lut, comment="example table from examples/stationary_lut.py")
    print("wrote", a.output)
    try:
        from dclab.features.emodulus import get_emodulus
    except ImportError:
        return
    ok = points[points["status"] == "ok"]
    area, deform = ok["area_um"].mean(), ok["deform"].mean()
    for table in (a.output, "HE-2D-FEM-22"):
        e = get_emodulus(area_um=area, deform=deform, medium=6.0, channel_width=20.0, flow_rate=0.04, px_um=0,
                         temperature=None, lut_data=table)
        print(f"area {area:.1f} µm², deform {deform:.4f}: E = {float(e):.3f} kPa from {table}")


if __name__ == "__main__":
    main()
