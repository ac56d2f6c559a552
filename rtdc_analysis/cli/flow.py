"""``rtdc-analysis flow``: developed channel flow numbers and the flow in the whole chip."""
from __future__ import annotations

HELP = "flow of the measurement buffer: centre velocity, pressure drop, wall shear, chip flow export"
DESCRIPTION = """\
Compute how the measurement buffer flows through the RT-DC chip.

  rtdc-analysis flow developed   the fully developed flow in the narrow channel
                                 (or a round pipe): centre velocity, pressure
                                 drop per length, mean wall shear rate, apparent
                                 viscosity, and the equivalent pipe radius
  rtdc-analysis flow chip        the flow through the whole chip (sample and
                                 sheath inlets, reservoirs, channel, outlet);
                                 writes the fields for ParaView (.vtu/.xdmf),
                                 the velocity on the region-of-interest planes
                                 (.npz, the inflow for cell simulations) and a
                                 picture of speed, streamlines and pressure

The buffer is a shear-thinning (power-law) fluid: viscosity = m · (shear rate)^(n−1),
by default m = 0.4057 Pa sⁿ and n = 0.6039 (0.49 % methyl cellulose, as in the
paper); use --buffer-flow-index 1 --buffer-consistency-pa-sn 0.001 for water-like (Newtonian, 1 mPa s) buffer.
Sizes are in µm, flow rates in µl/s.

Examples:
  rtdc-analysis flow developed --width-um 20 --height-um 20 --flow-rate-ul-s 0.04
  rtdc-analysis flow developed --shape circle --radius-um 10.94
  rtdc-analysis flow chip --model depth-averaged -o chip_flow
  rtdc-analysis flow chip --model 3d --cells 3 --krylov -o chip_flow_3d
"""


def add_arguments(p):
    sub = p.add_subparsers(dest="flow_command", metavar="<what>")
    d = sub.add_parser("developed", help="fully developed flow in a straight channel or pipe",
                       description="Fully developed flow in a straight rectangular channel or a round pipe.")
    d.add_argument("--shape", choices=["rectangle", "circle"], default="rectangle",
                   help="channel cross-section (default: rectangle)")
    d.add_argument("--width-um", type=float, default=20.0, metavar="UM", help="channel width in µm (default 20)")
    d.add_argument("--height-um", type=float, default=None, metavar="UM",
                   help="channel height in µm (default: the width)")
    d.add_argument("--radius-um", type=float, default=None, metavar="UM", help="pipe radius in µm (--shape circle)")
    _fluid_arguments(d)
    d.add_argument("--flow-rate-ul-s", type=float, default=0.04, metavar="UL_S", help="total flow rate in µl/s (default 0.04)")
    d.add_argument("--cells", type=int, default=16, help="mesh elements per half-width (default 16)")
    d.add_argument("--json", action="store_true", help="print the numbers as JSON")
    from rtdc_analysis.cli import options

    options.add_aliases(d, {k: v for k, v in RENAMED.items() if v in d._option_string_actions})

    c = sub.add_parser("chip", help="flow through the whole chip; field, ROI inflow and picture files",
                       description="Flow through the whole RT-DC chip (sample inlet, two sheath inlets, "
                                   "reservoirs, narrow channel, outlet).")
    c.add_argument("--model", choices=["3d", "depth-averaged", "axisymmetric"], default="depth-averaged",
                   help="3d: quarter of the real chip (accurate, minutes); depth-averaged: 2D model of the "
                        "flat chip (seconds); axisymmetric: round funnel of the older simulations (seconds)")
    c.add_argument("--sample-flow-ul-s", type=float, default=0.01, metavar="UL_S", help="sample flow in µl/s (default 0.01)")
    c.add_argument("--sheath-flow-ul-s", type=float, default=0.015, metavar="UL_S",
                   help="flow of EACH of the two sheath inlets in µl/s (default 0.015)")
    c.add_argument("--channel-width-um", type=float, default=20.0, metavar="UM", help="channel width in µm (default 20)")
    c.add_argument("--channel-length-um", type=float, default=300.0, metavar="UM", help="channel length in µm (default 300)")
    c.add_argument("--height-um", type=float, default=20.0, metavar="UM", help="chip depth in µm (default 20)")
    _fluid_arguments(c)
    c.add_argument("--cells", type=int, default=None, help="mesh elements across the channel half-width")
    c.add_argument("--krylov", action="store_true", help="iterative solver (large 3D meshes, less memory)")
    c.add_argument("-o", "--output", default="chip_flow", metavar="PREFIX",
                   help="output prefix: PREFIX.vtu, PREFIX.xdmf, PREFIX_roi.npz, PREFIX.png (default chip_flow)")
    c.add_argument("--overwrite", action="store_true", help="replace existing output files")
    c.add_argument("--quiet", action="store_true", help="no progress; print only warnings and errors")
    options.add_aliases(c, {k: v for k, v in RENAMED.items() if v in c._option_string_actions})


#: old spellings of the flags (deprecated, hidden): units are in the names now
RENAMED = {"--width": "--width-um", "--height": "--height-um", "--radius": "--radius-um",
           "--flow-rate": "--flow-rate-ul-s", "--sample-flow": "--sample-flow-ul-s",
           "--sheath-flow": "--sheath-flow-ul-s", "--channel-width": "--channel-width-um",
           "--channel-length": "--channel-length-um", "--m": "--buffer-consistency-pa-sn",
           "--n": "--buffer-flow-index"}


def _fluid_arguments(p):
    p.add_argument("--buffer-consistency-pa-sn", type=float, default=0.4057, metavar="PA_SN",
                   help="buffer consistency m in Pa·sⁿ (default 0.4057)")
    p.add_argument("--buffer-flow-index", type=float, default=0.6039, metavar="N", help="flow behaviour index n (default 0.6039; 1 = Newtonian)")


def run(args) -> int:
    from rtdc_analysis.cli import CLIError, require_numbers

    require_numbers(args, positive=["width_um", "height_um", "radius_um", "flow_rate_ul_s",
                                    "buffer_consistency_pa_sn", "buffer_flow_index", "cells",
                                    "sample_flow_ul_s", "channel_width_um", "channel_length_um"],
                    non_negative=["sheath_flow_ul_s"])

    if args.flow_command == "developed":
        return _run_developed(args)
    if args.flow_command == "chip":
        return _run_chip(args)
    raise CLIError("say what to compute: 'rtdc-analysis flow developed' or 'rtdc-analysis flow chip' (see --help)")


def _run_developed(args) -> int:
    import json

    from rtdc_analysis.sim.flow import developed_flow, equivalent_channel

    flow = developed_flow(width_um=args.width_um, height_um=args.height_um, flow_rate_ul_s=args.flow_rate_ul_s,
                          consistency_pa_sn=args.buffer_consistency_pa_sn, flow_index=args.buffer_flow_index, shape=args.shape, radius_um=args.radius_um, cells=args.cells)
    out = flow.summary()
    if args.shape == "rectangle":
        eq_n = equivalent_channel(flow.width_um, flow.height_um)
        eq_p = equivalent_channel(flow.width_um, flow.height_um, model="power-law", flow_rate_ul_s=args.flow_rate_ul_s,
                                  consistency_pa_sn=args.buffer_consistency_pa_sn, flow_index=args.buffer_flow_index)
        out["equivalent_radius_newtonian_um"] = eq_n.radius_um
        out["equivalent_radius_power_law_um"] = eq_p.radius_um
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"developed flow, {args.shape} {flow.width_um:g} × {flow.height_um:g} µm, Q = {flow.flow_rate_ul_s:g} µl/s, "
          f"m = {flow.consistency_pa_sn:g} Pa sⁿ, n = {flow.flow_index:g}")
    print(f"  centre velocity            {flow.u_max_m_s:.4f} m/s")
    print(f"  mean velocity              {flow.u_mean_m_s:.4f} m/s")
    print(f"  pressure drop per length   {flow.dp_dx_pa_m:.4e} Pa/m ({flow.dp_dx_pa_m * 1e-7:.2f} kPa per 100 µm)")
    print(f"  mean wall shear rate       {flow.wall_shear_rate_s:.4e} 1/s")
    print(f"  apparent viscosity         {flow.apparent_viscosity_pa_s * 1e3:.2f} mPa s (at the mean wall shear rate)")
    print(f"  Newtonian-equivalent       {flow.equivalent_newtonian_viscosity_pa_s * 1e3:.2f} mPa s (same pressure drop)")
    print(f"  Reynolds number            {flow.reynolds_number:.3f}")
    if "equivalent_radius_newtonian_um" in out:
        print(f"  equivalent pipe radius     {out['equivalent_radius_newtonian_um']:.3f} µm (Newtonian, "
              f"diameter factor {2 * out['equivalent_radius_newtonian_um'] / flow.width_um:.4f}); "
              f"{out['equivalent_radius_power_law_um']:.3f} µm (this fluid)")
    return 0


def _run_chip(args) -> int:
    import pathlib

    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.plots import plot_chip_flow
    from rtdc_analysis.sim.chip import solve_chip_flow
    from rtdc_analysis.sim.geometry import ChipGeometry

    from rtdc_analysis.io import atomic

    prefix = pathlib.Path(args.output)
    outputs = [prefix.with_suffix(".vtu"), prefix.with_suffix(".xdmf"), prefix.with_suffix(".h5"),
               prefix.parent / (prefix.name + "_roi.npz"), prefix.with_suffix(".png")]
    existing = [str(p) for p in outputs if p.exists()]
    if existing and not args.overwrite:
        raise CLIError(f"output files exist: {', '.join(existing)} (use --overwrite)")
    if not prefix.parent.exists():
        raise CLIError(f"output folder {prefix.parent} does not exist")
    try:
        geometry = ChipGeometry(channel_width_um=args.channel_width_um, channel_length_um=args.channel_length_um,
                                height_um=args.height_um, roi_x_um=(-100.0, args.channel_length_um + 100.0))
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    with atomic.claim_all(outputs, overwrite=True):  # a second run writing them stops now
        flow = solve_chip_flow(geometry, args.model, sample_flow_ul_s=args.sample_flow_ul_s,
                               sheath_flow_ul_s=args.sheath_flow_ul_s, consistency_pa_sn=args.buffer_consistency_pa_sn,
                               flow_index=args.buffer_flow_index,
                               channel_cells=args.cells, krylov=args.krylov,
                               progress=not args.quiet)

        def atomically(path, write):
            # the writers choose the format by the suffix: the temporary name keeps it
            with atomic.atomic_path(path, overwrite=True, keep_suffix=True) as tmp:
                write(tmp)

        atomically(outputs[0], flow.save)
        flow.save(outputs[1])  # XDMF + its .h5 data file, which names it: not renamed
        roi = flow.roi_boundary()
        atomically(outputs[3], roi.save)
        atomically(outputs[4], lambda tmp: plot_chip_flow(flow, tmp))
    if args.quiet:
        return 0
    L = geometry.channel_length_um
    print(f"chip flow ({args.model}): {flow.n_dofs} unknowns, {flow.solve_time_s:.1f} s, peak memory "
          f"{flow.peak_rss_mb:.0f} MB")
    print(f"  flow in {flow.inlet_flow_ul_s:.4f} µl/s, out {flow.outlet_flow_ul_s:.4f} µl/s")
    print(f"  centre velocity in the channel middle {flow.centreline_velocity_m_s(0.5 * L)[0]:.4f} m/s")
    print(f"  pressure drop over the channel {flow.pressure_drop_pa(0.0, L) / 1e3:.2f} kPa")
    print("  wrote " + ", ".join(str(p) for p in outputs if p.exists()))
    return 0
