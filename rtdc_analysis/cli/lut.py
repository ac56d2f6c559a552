"""``rtdc-analysis lut``: our own Young's-modulus look-up table from the simulator."""
from __future__ import annotations

HELP = "simulate a grid of cell radii × Young's moduli and write a look-up table (dclab format)"
DESCRIPTION = """\
Build a Young's-modulus look-up table from our own simulations.

Every (radius, Young's modulus) pair of the grid is simulated with the stationary
scene (see 'rtdc-analysis simulate'); the converged points (area_um, deform,
emodulus) are written in dclab's lut_*.txt format with full metadata, so both
'rtdc-analysis fit' and dclab can use it. A CSV next to it lists every point,
including those that did not converge and why (soft, large cells deform so much
that the solver stops). Runs in parallel worker processes.

Examples:
  rtdc-analysis lut --radius-um 4 5 6 7 --emodulus-pa 1000 1500 3000 -o lut_RA-HE-2D-FEM.txt
  rtdc-analysis lut --radius-range-um 3 8 11 --emodulus-range-pa 800 6000 12 --workers 2 -o lut_mine.txt
"""


def add_arguments(p):
    g = p.add_mutually_exclusive_group()
    g.add_argument("--radius-um", type=float, nargs="+", metavar="UM", help="cell radii in µm")
    g.add_argument("--radius-range-um", type=float, nargs=3, metavar=("MIN", "MAX", "N"),
                   help="N radii evenly from MIN to MAX µm")
    h = p.add_mutually_exclusive_group()
    h.add_argument("--emodulus-pa", type=float, nargs="+", metavar="PA", help="Young's moduli in Pa")
    h.add_argument("--emodulus-range-pa", type=float, nargs=3, metavar=("MIN", "MAX", "N"),
                   help="N moduli spaced logarithmically from MIN to MAX Pa")
    p.add_argument("--channel-width-um", type=float, default=20.0, metavar="UM", help="square channel width in µm (default 20)")
    p.add_argument("--flow-rate-ul-s", type=float, default=0.04, metavar="UL_S", help="total flow rate in µl/s (default 0.04)")
    p.add_argument("--buffer-viscosity-mpa-s", type=float, default=6.0, metavar="MPA_S",
                   help="apparent buffer viscosity recorded in the table for rescaling (default 6.0 mPa s)")
    p.add_argument("--mesh-level", type=int, default=1, help="mesh refinement (default 1; 2 is ~4× slower, 0.02 %% in D)")
    p.add_argument("--identifier", default="RA-HE-2D-FEM", help="table identifier (default RA-HE-2D-FEM)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("-o", "--output", required=True, metavar="lut_ID.txt", help="look-up table file to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing table (and its points CSV)")
    p.add_argument("--quiet", action="store_true", help="print only warnings and errors")
    from rtdc_analysis.cli import options

    options.add_aliases(p, RENAMED)


#: old spellings of the flags (deprecated, hidden): units are in the names now
RENAMED = {"--radius": "--radius-um", "--radius-range": "--radius-range-um",
           "--emodulus": "--emodulus-pa", "--emodulus-range": "--emodulus-range-pa",
           "--channel-width": "--channel-width-um", "--flow-rate": "--flow-rate-ul-s",
           "--viscosity": "--buffer-viscosity-mpa-s", "--processes": "--workers"}


def run(args) -> int:
    import pathlib

    import numpy as np

    from rtdc_analysis.cli import CLIError, require_numbers

    for a, b, what in (("radius_um", "radius_range_um", "the cell radii [µm]"),
                       ("emodulus_pa", "emodulus_range_pa", "the Young's moduli [Pa]")):
        given = [getattr(args, a) is not None, getattr(args, b) is not None]
        flags = f"--{a.replace('_', '-')} or --{b.replace('_', '-')}"
        if given.count(True) != 1:
            raise CLIError(f"give {what} with one of {flags}")
    require_numbers(args, positive=["radius_um", "radius_range_um", "emodulus_pa",
                                    "emodulus_range_pa", "channel_width_um", "flow_rate_ul_s",
                                    "buffer_viscosity_mpa_s"],
                    non_negative=["mesh_level"])

    radii = args.radius_um if args.radius_um else list(np.linspace(args.radius_range_um[0], args.radius_range_um[1],
                                                             int(args.radius_range_um[2])))
    moduli = args.emodulus_pa if args.emodulus_pa else list(np.geomspace(args.emodulus_range_pa[0], args.emodulus_range_pa[1],
                                                                   int(args.emodulus_range_pa[2])))
    out = pathlib.Path(args.output)
    if args.workers < 1:
        raise CLIError("--workers must be at least 1")
    from rtdc_analysis.io import atomic
    from rtdc_analysis.io.lut import write_lut
    from rtdc_analysis.sim.lutgen import generate_lut, lut_from_points

    csv = out.with_suffix(".points.csv")
    with atomic.claim_all([out, csv], overwrite=args.overwrite):  # before the simulations
        kw = dict(channel_width_um=args.channel_width_um, flow_rate_ul_s=args.flow_rate_ul_s, mesh_level=args.mesh_level)
        points = generate_lut(radii, moduli, processes=args.workers, **kw)
        atomic.write_csv(csv, points, overwrite=args.overwrite)
        n_ok = int((points["status"] == "ok").sum())
        if n_ok == 0:
            raise CLIError(f"no point converged; see {csv}")
        lut = lut_from_points(points, identifier=args.identifier, fluid_viscosity_mpa_s=args.buffer_viscosity_mpa_s, sim_kwargs=kw)
        write_lut(out, lut, overwrite=args.overwrite,
                  comment="Young's-modulus look-up table simulated with rtdc-analysis "
                          "(stationary axisymmetric scene).")
    if not args.quiet:
        print(f"{n_ok} of {len(points)} points converged -> {out} (all points: {csv})")
    return 0
