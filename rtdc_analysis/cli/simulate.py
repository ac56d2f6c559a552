"""``rtdc-analysis simulate``: the shape of a cell in the channel, from the bundled simulator."""
from __future__ import annotations

import argparse

HELP = "simulate a cell in the channel (stationary shape, or its passage through the inlet or outlet)"
DESCRIPTION = """\
Simulate one cell carried by the measurement buffer through the narrow RT-DC channel.

  rtdc-analysis simulate stationary   the steady shape deep inside the channel (what
                                      the camera sees at the end of the channel and
                                      what a Young's-modulus look-up table records)
  rtdc-analysis simulate inflow       the passage from the wide inlet region through the
                                      channel inlet to the end of the channel: a round
                                      cell at rest at x = -100 µm carried to x = 300 µm
                                      (x = 0 is the channel inlet); needs --cell-viscosity-pa-s
  rtdc-analysis simulate outflow      the stationary cell leaving the channel into the
                                      wide outlet region (x = 250 to 400 µm); needs
                                      --cell-viscosity-pa-s

The cell is an incompressible neo-Hookean (rubber-like) sphere of the given radius
and Young's modulus; for the passage it also has a viscosity (a Kelvin-Voigt cell:
it takes about viscosity/modulus seconds to follow a change of stress). The buffer
is shear-thinning (power law, m = 0.4057 Pa sⁿ, n = 0.6039 by default). The square channel is
modelled as a round pipe with the same pressure drop (diameter 1.094 × the channel width). The result file (HDF5)
holds the camera-view contour, its shape measures (area_um, deform, inertia ratio,
Fourier deformations, volume), the cell's velocity and true volume, the pressure
and shear stress along the cell surface, and every parameter; for the passage one
row per time step (time, position). A passage that cannot be completed (for example
a soft large cell that touches the channel wall) stops with the reason; the states
up to that point are still written, flagged as incomplete.

Examples:
  rtdc-analysis simulate stationary --radius-um 5 --emodulus-pa 1500 -o run.h5
  rtdc-analysis simulate stationary --radius-um 6 --emodulus-pa 3000 --flow-rate-ul-s 0.08 --mesh-level 3 -o fine.h5
  rtdc-analysis simulate inflow --radius-um 5 --emodulus-pa 1500 --cell-viscosity-pa-s 0.125 -o passage.h5
  rtdc-analysis simulate outflow --radius-um 5 --emodulus-pa 1000 --cell-viscosity-pa-s 2 --x-end-um 450 -o outflow.h5
"""


def add_arguments(p):
    sub = p.add_subparsers(dest="scene", metavar="<scene>")
    helps = {"stationary": "the steady shape deep inside the channel",
             "inflow": "the passage through the channel inlet over time",
             "outflow": "the stationary cell leaving the channel over time"}
    for scene, text in helps.items():
        q = sub.add_parser(scene, help=text, description=f"rtdc-analysis simulate {scene}: {text}.")
        _cell_and_buffer(q, passage=scene != "stationary")
        if scene != "stationary":
            q.add_argument("--x-start-um", type=float, default=None, metavar="UM",
                           help="start position of the cell centre in µm (default "
                           f"{'-100' if scene == 'inflow' else '250'})")
            q.add_argument("--x-end-um", type=float, default=None, metavar="UM",
                           help="end position of the cell centre in µm (default "
                           f"{'300' if scene == 'inflow' else '400'})")
            q.add_argument("--time-tol", type=float, default=None, metavar="REL",
                           help="allowed error of the cell outline per time step, as a fraction "
                           "of the cell radius (default 2e-4; smaller is slower and more accurate)")
        if scene == "outflow":
            q.add_argument("--outflow-start", choices=["auto", "stationary", "settle"], default="auto",
                           help="how the starting (stationary) shape is found: 'stationary' solves for "
                           "it directly, 'settle' lets a purely elastic cell settle in the channel first "
                           "(works for large soft cells where the direct solver fails), 'auto' tries the "
                           "first, then the second (default)")
        q.add_argument("--geometry", choices=["axisymmetric", "square3d"], default="axisymmetric",
                       help="axisymmetric: the channel as a round pipe of equal pressure drop (fast, "
                       "default); square3d: the real square channel in 3D, quarter domain ("
                       + ("minutes and ~1 GB" if scene == "stationary" else "~15 CPU min and ~3 GB at level 0")
                       + ", see benchmarks/README.md)")
        q.add_argument("-o", "--output", required=True, metavar="FILE.h5", help="result file (HDF5)")
        q.add_argument("--overwrite", action="store_true", help="replace an existing result file")
        q.add_argument("--quiet", action="store_true", help="no progress lines")
        from rtdc_analysis.cli import options

        options.add_aliases(q, {k: v for k, v in RENAMED.items() if v in q._option_string_actions})


def _cell_and_buffer(p, passage: bool):
    p.add_argument("--radius-um", type=float, metavar="UM", help="radius of the undeformed cell in µm")
    p.add_argument("--emodulus-pa", type=float, metavar="PA", help="Young's modulus of the cell in Pa")
    # the stationary shape does not depend on the cell viscosity: accepted there, not shown
    p.add_argument("--cell-viscosity-pa-s", type=float, default=None, metavar="PA_S",
                   help="cell viscosity in Pa s (required; 0 for a purely elastic cell)"
                   if passage else argparse.SUPPRESS)
    p.add_argument("--channel-width-um", type=float, default=20.0, metavar="UM",
                   help="square channel width in µm (default 20)")
    p.add_argument("--flow-rate-ul-s", type=float, default=0.04, metavar="UL_S",
                   help="total flow rate in µl/s (default 0.04)")
    p.add_argument("--buffer-consistency-pa-sn", type=float, default=0.4057, metavar="PA_SN",
                   help="buffer consistency m in Pa sⁿ (default 0.4057)")
    p.add_argument("--buffer-flow-index", type=float, default=0.6039, metavar="N",
                   help="buffer flow index n (default 0.6039; 1 = Newtonian)")
    p.add_argument("--bulk-modulus-pa", type=float, default=None, metavar="PA",
                   help="cell bulk modulus in Pa (default: exactly incompressible; the paper used 2.15e9)")
    p.add_argument("--navier-stokes", action="store_true",
                   help="include fluid inertia (slower; changes the deformation by about 0.1 %%)")
    p.add_argument("--mesh-level", type=int, default=1,
                   help="mesh refinement, 0 (coarse) to 3 (fine); default 1 (deformation within 0.2 %%)")


#: old spellings of the flags (deprecated, hidden): units are in the names now
RENAMED = {"--radius": "--radius-um", "--emodulus": "--emodulus-pa",
           "--viscosity": "--cell-viscosity-pa-s", "--channel-width": "--channel-width-um",
           "--flow-rate": "--flow-rate-ul-s", "--bulk-modulus": "--bulk-modulus-pa",
           "--x-start": "--x-start-um", "--x-end": "--x-end-um",
           "--m": "--buffer-consistency-pa-sn", "--n": "--buffer-flow-index"}


def run(args) -> int:
    import pathlib

    from rtdc_analysis.cli import require_numbers
    from rtdc_analysis.io import atomic

    from rtdc_analysis.cli import CLIError

    if args.scene is None:
        raise CLIError("say which scene: 'rtdc-analysis simulate stationary|inflow|outflow' "
                       "(see --help)")
    for name, default in (("cell_viscosity_pa_s", None), ("geometry", "axisymmetric"),
                          ("x_start_um", None), ("x_end_um", None), ("time_tol", None),
                          ("outflow_start", "auto")):
        if not hasattr(args, name):  # options of the other scenes
            setattr(args, name, default)
    # required, checked here so that the deprecated spellings also count
    missing = [flag for flag, value in (("--radius-um", args.radius_um),
                                        ("--emodulus-pa", args.emodulus_pa)) if value is None]
    if missing:
        raise CLIError(f"give {' and '.join(missing)} (the cell's radius [µm] and Young's "
                       "modulus [Pa])")
    require_numbers(args, positive=["radius_um", "emodulus_pa", "channel_width_um", "flow_rate_ul_s",
                                    "buffer_consistency_pa_sn", "buffer_flow_index",
                                    "bulk_modulus_pa", "time_tol"],
                    non_negative=["cell_viscosity_pa_s", "mesh_level"])

    out = pathlib.Path(args.output)
    # claimed before the simulation: an existing or busy output stops us now, not after it
    with atomic.claim(out, overwrite=args.overwrite):
        return _run(args, out)


def _save(res, out, overwrite) -> None:
    """Write a result atomically (a unique temporary file, renamed when complete)."""
    from rtdc_analysis.io import atomic

    with atomic.atomic_path(out, overwrite=overwrite) as tmp:
        res.save(tmp)


def _run(args, out) -> int:
    from rtdc_analysis.cli import CLIError

    if args.scene != "stationary":
        return _run_passage(args, out)
    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.errors import SimulationError

    try:
        res = simulate(
            "stationary", args.radius_um, args.emodulus_pa, args.cell_viscosity_pa_s,
            channel_width_um=args.channel_width_um, flow_rate_ul_s=args.flow_rate_ul_s,
            fluid_consistency_pa_sn=args.buffer_consistency_pa_sn, fluid_index=args.buffer_flow_index,
            bulk_modulus_pa=args.bulk_modulus_pa,
            inertia=args.navier_stokes, mesh_level=args.mesh_level, progress=not args.quiet,
            geometry=args.geometry,
        )
    except SimulationError as exc:
        if exc.partial is None:
            raise CLIError(f"the simulation stopped ({exc.reason}): {exc}") from None
        _save(exc.partial, out, args.overwrite)
        raise CLIError(f"the simulation stopped ({exc.reason}): {exc}\nthe shape at the last converged "
                       f"stiffness, E = {exc.partial_emodulus_pa:.4g} Pa, is saved in {out} "
                       "(parameters: complete = False)") from None
    _save(res, out, args.overwrite)
    m = res.measures.iloc[0]
    print(f"radius {args.radius_um:g} µm, E {args.emodulus_pa:g} Pa: area_um {m['area_um']:.3f} µm², "
          f"deform {m['deform']:.5f}, velocity {m['velocity_m_s']:.4f} m/s, "
          f"volume change {m['volume_change']:.2e}; {res.parameters['wall_time_s']:.1f} s -> {out}")
    return 0


def _run_passage(args, out) -> int:
    """inflow / outflow with a progress bar of the cell's position; a stopped run is saved, flagged."""
    from rtdc_analysis.cli import CLIError

    if args.cell_viscosity_pa_s is None:
        raise CLIError(f"the {args.scene} passage needs the cell viscosity: add --cell-viscosity-pa-s PA_S "
                       "(e.g. 0.125; 0 for a purely elastic cell)")
    from tqdm import tqdm

    from rtdc_analysis.sim import simulate
    from rtdc_analysis.sim.inputs import DEFAULT_POSITIONS_UM

    x0, x1 = DEFAULT_POSITIONS_UM[args.scene]
    x0 = x0 if args.x_start_um is None else args.x_start_um
    x1 = x1 if args.x_end_um is None else args.x_end_um
    bar = None if args.quiet else tqdm(total=round(x1 - x0, 1), unit="µm",
                                       bar_format="{desc} |{bar}| {n:.0f}/{total:.0f} µm [{elapsed}<{remaining}]")

    def progress(info):
        if bar is None:
            return
        bar.n = min(max(info["x_um"] - info["x_start_um"], 0.0), bar.total)
        bar.set_description_str(f"{args.scene}: cell at x = {info['x_um']:6.1f} µm, t = {info['t_s'] * 1e3:.3f} ms, "
                                f"step {info['steps']}", refresh=False)
        bar.refresh()

    kwargs = dict(channel_width_um=args.channel_width_um, flow_rate_ul_s=args.flow_rate_ul_s,
                  fluid_consistency_pa_sn=args.buffer_consistency_pa_sn, fluid_index=args.buffer_flow_index,
                  bulk_modulus_pa=args.bulk_modulus_pa,
                  inertia=args.navier_stokes, mesh_level=args.mesh_level, x_start_um=x0, x_end_um=x1,
                  geometry=args.geometry, progress=progress, on_failure="return")
    if args.time_tol is not None:
        kwargs["time_tol"] = args.time_tol
    if args.scene == "outflow":
        kwargs["outflow_start"] = args.outflow_start
    from rtdc_analysis.sim.errors import SimulationError

    try:
        res = simulate(args.scene, args.radius_um, args.emodulus_pa, args.cell_viscosity_pa_s, **kwargs)
    except SimulationError as exc:
        # the outflow's starting shape could not be found (the passage itself returns partial results)
        raise CLIError(f"the {args.scene} start failed ({exc.reason}): {exc}") from None
    finally:
        if bar is not None:
            bar.close()
    _save(res, out, args.overwrite)
    m = res.measures
    if not res.complete:
        raise CLIError(f"the {args.scene} passage stopped at x = {m['x_um'].iloc[-1]:.1f} µm "
                       f"({res.parameters.get('failure_reason')}): {res.parameters.get('failure_message')}; "
                       f"the {len(m)} states up to there are in {out}, flagged incomplete")
    p = res.parameters
    print(f"{args.scene}: radius {args.radius_um:g} µm, E {args.emodulus_pa:g} Pa, "
          f"viscosity {args.cell_viscosity_pa_s:g} Pa s: "
          f"{len(m)} states from x = {m['x_um'].iloc[0]:.1f} to {m['x_um'].iloc[-1]:.1f} µm in "
          f"{m['time_s'].iloc[-1] * 1e3:.3f} ms; deform max {m['deform'].max():.5f}, end {m['deform'].iloc[-1]:.5f}; "
          f"volume change max {m['volume_change'].abs().max():.1e}; {p['wall_time_s']:.0f} s -> {out}")
    return 0
