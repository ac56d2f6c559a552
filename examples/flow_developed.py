"""Developed flow of the RT-DC buffer in the 20 × 20 µm channel (seed §3.3.1).

    python examples/flow_developed.py [--quick]

(it takes a second either way; ``--quick`` is accepted like in every example)

Prints the centre velocity (seed: 0.184 m/s), the pressure drop, the mean wall
shear rate and the apparent viscosity (seed: 6 mPa s), the equivalent pipe
radius (seed/Mietke: 1.094 × the width as diameter), and plots the velocity
across the channel against the pipe of equal resistance.
"""
import argparse

import numpy as np

from rtdc_analysis.sim.flow import developed_flow, equivalent_channel

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--quick", action="store_true", help="the same (it takes a second)")
ap.parse_args()

duct = developed_flow(width_um=20, height_um=20, flow_rate_ul_s=0.04, consistency_pa_sn=0.4057, flow_index=0.6039,
                      shape="rectangle")
eq = equivalent_channel(20.0)
pipe = developed_flow(flow_rate_ul_s=0.04, shape="circle", radius_um=eq.radius_um)

print(f"centre velocity      {duct.u_max_m_s:.4f} m/s   (seed: 0.184)")
print(f"pressure drop        {duct.dp_dx_pa_m:.4e} Pa/m")
print(f"mean wall shear rate {duct.wall_shear_rate_s:.4e} 1/s")
print(f"apparent viscosity   {duct.apparent_viscosity_pa_s * 1e3:.2f} mPa s (seed: 6)")
print(f"equivalent radius    {eq.radius_um:.3f} µm, diameter factor {eq.diameter_factor:.4f} (seed: 1.094)")
print(f"pipe of that radius: centre velocity {pipe.u_max_m_s:.4f} m/s, dp/dx {pipe.dp_dx_pa_m:.4e} Pa/m")

try:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y = np.linspace(-10, 10, 201)
    plt.plot(y, duct.velocity_at_um(y, 0.0), label="square channel, z = 0")
    plt.plot(y, duct.velocity_at_um(0.0, y), "--", label="square channel, y = 0")
    r = np.linspace(-eq.radius_um, eq.radius_um, 201)
    plt.plot(r, pipe.radial_profile(np.abs(r) * 1e-6), ":", label=f"pipe, R = {eq.radius_um:.2f} µm")
    plt.xlabel("position across the channel [µm]")
    plt.ylabel("velocity [m/s]")
    plt.legend()
    plt.savefig("flow_developed.png", dpi=120)
    print("wrote flow_developed.png")
except ImportError:
    pass
