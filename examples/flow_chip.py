"""Flow through the RT-DC chip (seed Fig. 3.1/3.3) and the ROI inflow for cell simulations.

    python examples/flow_chip.py            # depth-averaged model, seconds
    python examples/flow_chip.py 3d         # quarter 3D model, minutes
    python examples/flow_chip.py --quick    # depth-averaged on a coarse mesh (what the tests run)

Writes chip_flow.vtu (ParaView), chip_flow_roi.npz (velocity on the ROI planes
Γ_f, the boundary condition of the FSI sub-model) and chip_flow.png (speed,
streamlines, pressure; like Fig. 3.3).
"""
import argparse

from rtdc_analysis.plots import plot_chip_flow
from rtdc_analysis.sim.chip import RoiBoundary, solve_chip_flow
from rtdc_analysis.sim.geometry import ChipGeometry

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("model", nargs="?", default="depth-averaged", choices=["depth-averaged", "3d", "axisymmetric"])
ap.add_argument("--quick", action="store_true", help="a coarse mesh (seconds)")
args = ap.parse_args()
model = args.model
coarse = {"channel_cells": 3, "far_factor": 4} if args.quick else {}
geometry = ChipGeometry()  # 20 × 20 × 300 µm channel, reservoirs, sample + two sheath inlets
flow = solve_chip_flow(geometry, model, sample_flow_ul_s=0.01, sheath_flow_ul_s=0.015, progress=not args.quick,
                       **coarse)
print(f"{flow.n_dofs} unknowns in {flow.solve_time_s:.1f} s; in {flow.inlet_flow_ul_s:.4f}, "
      f"out {flow.outlet_flow_ul_s:.4f} µl/s")
print(f"centre velocity mid-channel: {flow.centreline_velocity_m_s(150.0)[0]:.4f} m/s")
print(f"pressure drop over the channel: {flow.pressure_drop_pa(0.0, 300.0) / 1e3:.2f} kPa")

flow.save("chip_flow.vtu")
roi = flow.roi_boundary(ny=61, nz=21)
roi.save("chip_flow_roi.npz")
inflow = RoiBoundary.load("chip_flow_roi.npz").interpolator(plane=0)  # (y_m, z_m) -> (3, N) velocity
print("ROI inflow velocity on the axis:", inflow(0.0, 0.0)[:, 0], "m/s")
plot_chip_flow(flow, "chip_flow.png")
print("wrote chip_flow.vtu, chip_flow_roi.npz, chip_flow.png")
