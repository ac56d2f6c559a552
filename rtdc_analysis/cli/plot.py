"""``rtdc-analysis plot``: the figures of one simulation result or one analysed recording."""
from __future__ import annotations

import pathlib

HELP = "figures of one simulation result (.h5) or one analysed recording (fit results)"

DESCRIPTION = """\
Look at one result without writing code.

  simulation result    RESULT.h5 of 'rtdc-analysis simulate': for a passage
                       D(x), area, inertia ratio, the camera contour at chosen
                       positions (--at-x-um) and the surface pressure and shear
                       along x; for a stationary cell its contour and the
                       surface stresses along the arc angle. Writes one PNG.
  analysed recording   RESULTS.csv of 'rtdc-analysis fit' (its sightings and
                       settings are found through RESULTS_settings.json, which
                       'fit' writes; or give --events and --inlet-x-um): the
                       area-deformation plot with isoelastic lines, the
                       per-track curves with their fits, the distributions of
                       E_a and eta. Writes PREFIX_area_deform.png,
                       PREFIX_curves.png, PREFIX_distributions.png.
"""


def add_arguments(parser) -> None:
    parser.add_argument("result", metavar="RESULT",
                        help="a simulation result (.h5) or the results table of 'fit'")
    parser.add_argument("-o", "--output", default=None, metavar="PATH",
                        help="the PNG (simulation; default RESULT.png) or the prefix of the "
                        "PNGs (recording; default RESULT)")
    parser.add_argument("--at-x-um", type=float, nargs="+", default=None, metavar="X",
                        help="cell positions [µm] whose contours are drawn (simulation)")
    parser.add_argument("--events", default=None, metavar="TRACKS",
                        help="the tracked sightings the results were fitted on (default: "
                        "from RESULTS_settings.json)")
    parser.add_argument("--inlet-x-um", type=float, default=None,
                        help="channel inlet in the image [µm] (default: from the settings)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing figures")
    parser.add_argument("--quiet", action="store_true", help="print nothing but warnings")


def is_simulation(path) -> bool:
    """Whether ``path`` is an HDF5 simulation result of this package."""
    p = pathlib.Path(path)
    if p.suffix.lower() not in (".h5", ".hdf5", ".hdf"):
        return False
    import h5py

    try:
        with h5py.File(p, "r") as h5:
            return h5.attrs.get("format") == "rtdc-analysis simulation"
    except OSError:
        return False


def load_recording(path, *, events=None, inlet_x_um=None):
    """(events, results, settings) of a fit results table, its sidecar and its sightings."""
    from rtdc_analysis import provenance
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.io import read_table

    settings = provenance.read_settings(path)
    events = events or settings.get("tracks")
    inlet = inlet_x_um if inlet_x_um is not None else settings.get("inlet_x_um")
    if events is None or inlet is None:
        raise CLIError(f"{path}: no {provenance.settings_path(path).name} beside it (made by "
                       "'rtdc-analysis fit'): give --events TRACKS and --inlet-x-um")
    if not pathlib.Path(events).exists():
        raise CLIError(f"{events}: the sightings of {path} are not there; give --events")
    results = read_table(path)
    if "tau_s" not in results or "track_id" not in results:
        raise CLIError(f"{path} is not a results table of 'rtdc-analysis fit' (no tau_s, "
                       "track_id)")
    return read_table(events), results, {**settings, "inlet_x_um": float(inlet),
                                         "tracks": str(events)}


def recording_figures(events, results, settings):
    """The (name, figure) pairs of :func:`rtdc_analysis.resultplots.recording_figures` with
    the settings of the fit (the LUT only where it can be read)."""
    import warnings

    from rtdc_analysis import resultplots
    from rtdc_analysis.io.lut import resolve_lut

    lut = None
    if settings.get("lut"):
        try:
            lut = resolve_lut(settings["lut"])
        except (FileNotFoundError, ValueError, KeyError):
            lut = None
    width, flow = settings.get("channel_width_um"), settings.get("flow_rate_ul_s")
    visc = settings.get("viscosity_mpa_s")
    scaled = {}
    if lut is not None and width and flow and visc and (
            (width, flow) != (lut.channel_width_um, lut.flow_rate_ul_s)):
        scaled = {"channel_width_um": width, "flow_rate_ul_s": flow, "viscosity_mpa_s": visc}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield from resultplots.recording_figures(
            events, results, inlet_x_um=settings["inlet_x_um"], lut=lut,
            window_x_um=tuple(settings.get("window_um", (50.0, 300.0))),
            stationary_x_um=tuple(settings.get("stationary_um", (250.0, 300.0))),
            measure=settings.get("measure", "inert_ratio_sq"),
            pixel_size_um=settings.get("pixel_size_um") or None, **scaled)


def run(args) -> int:
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.io import atomic

    path = pathlib.Path(args.result)
    if not path.exists():
        raise CLIError(f"{path}: no such file")
    if is_simulation(path):
        from rtdc_analysis import resultplots
        from rtdc_analysis.sim.result import SimulationResult

        out = pathlib.Path(args.output) if args.output else path.with_suffix(".png")
        with atomic.claim(out, overwrite=args.overwrite, inputs=[path]):
            fig = resultplots.simulation_figure(SimulationResult.load(path),
                                                at_x_um=args.at_x_um)
            atomic.save_figure(fig, out, overwrite=args.overwrite, dpi=120)
        if not args.quiet:
            print(f"figure of {path} -> {out}")
        return 0
    events, results, settings = load_recording(path, events=args.events,
                                               inlet_x_um=args.inlet_x_um)
    prefix = pathlib.Path(args.output) if args.output else path.with_suffix("")
    names = ("area_deform.png", "curves.png", "distributions.png")
    outs = [prefix.with_name(f"{prefix.name}_{n}") for n in names]
    with atomic.claim_all(outs, overwrite=args.overwrite, inputs=[path]):
        for (name, fig), out in zip(recording_figures(events, results, settings), outs):
            atomic.save_figure(fig, out, overwrite=args.overwrite, dpi=120)
    if not args.quiet:
        print(f"figures of {path} -> {', '.join(str(o) for o in outs)}")
    return 0
