"""``rtdc-analysis simulate``: the shape of a cell in the channel, from the bundled simulator."""
from __future__ import annotations

HELP = "simulate a cell in the channel (stationary shape: area, deformation, velocity, surface stresses)"
DESCRIPTION = """\
Simulate one cell carried by the measurement buffer through the narrow RT-DC channel.

  rtdc-analysis simulate stationary   the steady shape deep inside the channel (what
                                      the camera sees at the end of the channel and
                                      what a Young's-modulus look-up table records)

The cell is an incompressible neo-Hookean (rubber-like) sphere of the given radius
and Young's modulus; the buffer is shear-thinning (power law, m = 0.4057 Pa sⁿ,
n = 0.6039 by default). The square channel is modelled as a round pipe with the
same pressure drop (diameter 1.094 × the channel width). The result file (HDF5)
holds the camera-view contour, its shape measures (area_um, deform, inertia ratio,
Fourier deformations, volume), the cell's velocity and true volume, the pressure
and shear stress along the cell surface, and every parameter.

Examples:
  rtdc-analysis simulate stationary --radius 5 --emodulus 1500 -o run.h5
  rtdc-analysis simulate stationary --radius 6 --emodulus 3000 --flow-rate 0.08 --mesh-level 3 -o fine.h5
"""


def add_arguments(p):
    p.add_argument("scene", choices=["stationary", "inflow", "outflow"],
                   help="stationary: steady shape in the channel (inflow/outflow: not available yet)")
    p.add_argument("--radius", type=float, required=True, metavar="UM", help="radius of the undeformed cell in µm")
    p.add_argument("--emodulus", type=float, required=True, metavar="PA", help="Young's modulus of the cell in Pa")
    p.add_argument("--viscosity", type=float, default=None, metavar="PA_S",
                   help="cell viscosity in Pa s (does not change the stationary shape)")
    p.add_argument("--channel-width", type=float, default=20.0, metavar="UM", help="square channel width in µm (default 20)")
    p.add_argument("--flow-rate", type=float, default=0.04, metavar="UL_S", help="total flow rate in µl/s (default 0.04)")
    p.add_argument("--m", type=float, default=0.4057, metavar="PA_SN", help="buffer consistency m in Pa sⁿ (default 0.4057)")
    p.add_argument("--n", type=float, default=0.6039, help="buffer flow index n (default 0.6039; 1 = Newtonian)")
    p.add_argument("--bulk-modulus", type=float, default=None, metavar="PA",
                   help="cell bulk modulus in Pa (default: exactly incompressible; the paper used 2.15e9)")
    p.add_argument("--navier-stokes", action="store_true",
                   help="include fluid inertia (slower; changes the deformation by about 0.1 %%)")
    p.add_argument("--mesh-level", type=int, default=1,
                   help="mesh refinement, 0 (coarse) to 3 (fine); default 1 (deformation within 0.2 %%)")
    p.add_argument("-o", "--output", required=True, metavar="FILE.h5", help="result file (HDF5)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args) -> int:
    import pathlib

    from rtdc_analysis.cli import CLIError

    if args.scene != "stationary":
        raise CLIError(f"scene {args.scene!r} is not available yet (transient passage: next simulator issue); "
                       "use 'stationary'")
    out = pathlib.Path(args.output)
    if not out.parent.exists():
        raise CLIError(f"output folder {out.parent} does not exist")
    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.fsi import FSIError

    try:
        res = simulate(
            "stationary", args.radius, args.emodulus, args.viscosity,
            channel_width_um=args.channel_width, flow_rate_ul_s=args.flow_rate,
            fluid_consistency_pa_sn=args.m, fluid_index=args.n, bulk_modulus_pa=args.bulk_modulus,
            inertia=args.navier_stokes, mesh_level=args.mesh_level, progress=not args.quiet,
        )
    except FSIError as exc:
        raise CLIError(f"the simulation stopped ({exc.reason}): {exc}") from None
    res.save(out)
    m = res.measures.iloc[0]
    print(f"radius {args.radius:g} µm, E {args.emodulus:g} Pa: area_um {m['area_um']:.3f} µm², "
          f"deform {m['deform']:.5f}, velocity {m['velocity_m_s']:.4f} m/s, "
          f"volume change {m['volume_change']:.2e}; {res.parameters['wall_time_s']:.1f} s -> {out}")
    return 0
