"""``rtdc-analysis fit``: relaxation time, Young's modulus and viscosity of tracked cells."""
from __future__ import annotations

import argparse
import pathlib
import sys

HELP = "relaxation time, Young's modulus and viscosity of every tracked cell"

DESCRIPTION = """\
Fit how each tracked cell relaxes after entering the narrow channel and turn it
into mechanics (Wittwer et al., sections 3.4-3.5):

  tau     relaxation time: a Kelvin-Voigt fit  strain(t) = eps1 + eps2*exp(-t/tau)
          of the cell's shape between 50 and 300 µm after the channel inlet
  E_a     apparent Young's modulus from its stationary shape (area and
          deformation) near the end of the channel, from a look-up table
  eta_a   apparent viscosity E_a * tau, with its uncertainty
  eta_corr  eta_a corrected by the paper's linear regression on radius and E

TRACKS is an events table (.csv, or .rtdc) with one row per sighting of a cell:
track_id, time [s], pos_x [µm], the shape measure to fit (inert_ratio_raw for
the default I², or deform_even / deform_odd / deform), area_um and deform, and
optionally volume [µm³] and temp [°C]. Cells must move towards larger x.

Channel width, flow rate, medium, temperature and pixel size are read from an
.rtdc file's metadata; give them as options for a .csv table (or to override).

Writes one row per track to the -o table (CSV or .h5) and a figure of the
fitted curves next to it (or to --figure). Rows whose relaxation time cannot be
told from the data have identified = False and a reason in 'flags'.

--method library instead fits the whole measured curve (area, deformation, I²
between 20 and 280 µm after the inlet by default) against a library of
simulated passages (--library; default the one bundled with the package) and
gives E, the cell viscosity eta and the radius r directly, with standard errors,
identified and a reason (no look-up table, no regression; the camera's pixel
size and frame rate enter its camera model). No figure is drawn for it.
"""

class _RemovedFast(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        print("rtdc-analysis fit: warning: --fast is removed (it was slower than the default); "
              "ignored", file=sys.stderr)


MEASURES = ("inert_ratio_sq", "deform_even", "deform_odd", "deform")


def add_arguments(parser) -> None:
    parser.add_argument("tracks", metavar="TRACKS", help="events table with track_id "
                        "(.csv or .rtdc)")
    parser.add_argument("-o", "--output", required=True, metavar="RESULTS",
                        help="per-track results table to write (.csv or .h5)")
    parser.add_argument("--figure", metavar="PNG", help="figure of the fitted curves "
                        "(default: RESULTS with the suffix _fits.png)")
    parser.add_argument("--no-figure", action="store_true", help="do not draw the figure")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace existing results (table and figure)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bar; print only warnings and errors")
    where = parser.add_argument_group("where the channel is")
    inlet = where.add_mutually_exclusive_group(required=True)
    inlet.add_argument("--inlet-x-um", type=float, metavar="X",
                       help="x position of the channel inlet in the image, in µm (the "
                       "coordinates of pos_x)")
    inlet.add_argument("--inlet-x-px", type=float, metavar="X",
                       help="the same in pixels (needs the pixel size)")
    where.add_argument("--frame-rate-hz", type=float, metavar="HZ",
                       help="camera frame rate, to compute 'time' from 'frame' when the "
                       "table has no time column (default: the file's imaging:frame rate)")
    where.add_argument("--window-um", type=float, nargs=2, default=None,
                       metavar=("START", "END"), help="fit the relaxation between these "
                       "distances after the inlet [µm] (default: 50 300; --method library: "
                       "20 280)")
    where.add_argument("--stationary-um", type=float, nargs=2, default=(250.0, 300.0),
                       metavar=("START", "END"), help="frames used for the Young's modulus, "
                       "distance after the inlet [µm] (default: 250 300)")
    fitting = parser.add_argument_group("fit")
    fitting.add_argument("--method", choices=("kelvin-voigt", "library"), default="kelvin-voigt",
                         help="kelvin-voigt: relaxation time, E from the look-up table, "
                         "eta_a = E*tau (default); library: E, eta and r from the whole curve "
                         "against simulated passages")
    fitting.add_argument("--library", metavar="NPZ", help="passage library for --method library "
                         "(default: the bundled one)")
    fitting.add_argument("--measure", choices=MEASURES, default="inert_ratio_sq",
                         help="shape measure used as strain: inert_ratio_sq = squared "
                         "inertia ratio I² (recommended), deform_even, deform_odd, or deform "
                         "(not recommended: not monotonic after the inlet)")
    # --fast (the variable-projection batch fit) was slower than the default on real
    # track counts (58 s against 14 s): removed; the old flag is accepted and ignored
    fitting.add_argument("--fast", action=_RemovedFast, nargs=0, help=argparse.SUPPRESS)
    fitting.add_argument("--confidence", type=float, default=0.95,
                         help="level of the confidence interval of τ (default: 0.95)")
    mech = parser.add_argument_group("Young's modulus look-up")
    mech.add_argument("--lut", default="HE-2D-FEM-22",
                      help="look-up table: LE-2D-FEM-19, HE-2D-FEM-22 (default), "
                      "HE-3D-FEM-22 or the path of a lut_<ID>.txt file")
    mech.add_argument("--channel-width-um", type=float, help="channel width [µm]")
    mech.add_argument("--flow-rate-ul-s", type=float, help="total flow rate [µl/s]")
    mech.add_argument("--medium", help="medium name, e.g. CellCarrier, CellCarrierB, "
                      "'0.83%% MC-PBS', water")
    mech.add_argument("--temperature-c", type=float,
                      help="medium temperature [°C] (default: the per-event 'temp' column "
                      "or the file's setup:temperature)")
    mech.add_argument("--buffer-viscosity-mpa-s", type=float,
                      help="medium viscosity [mPa s], instead of --medium")
    mech.add_argument("--extrapolate-temperature", action="store_true",
                      help="use the viscosity model outside its temperature range (by default "
                      "such a temperature is an error)")
    mech.add_argument("--viscosity-model", default="buyukurganci-2022",
                      choices=("buyukurganci-2022", "herold-2017"),
                      help="medium viscosity model (default: buyukurganci-2022)")
    mech.add_argument("--pixel-size-um", type=float,
                      help="camera pixel size [µm] for the pixelation correction; 0 "
                      "disables it (simulated data)")
    from rtdc_analysis.cli import options

    options.add_aliases(parser, {"--viscosity-mpa-s": "--buffer-viscosity-mpa-s"})


from rtdc_analysis.cli import CLIError, warn_nothing_written  # noqa: E402  (argparse only)


def _metadata(path: pathlib.Path) -> dict:
    if path.suffix.lower() != ".rtdc":
        return {}
    from rtdc_analysis.io import read_rtdc

    with read_rtdc(path) as f:
        return dict(f.meta)


def run(args) -> int:
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.io import atomic

    path = pathlib.Path(args.tracks)
    if not path.exists():
        raise CLIError(f"{path}: no such file")
    out = pathlib.Path(args.output)
    if out.suffix.lower() not in (".csv", ".h5", ".hdf5", ".hdf"):
        raise CLIError(f"{out}: the results table must end in .csv or .h5")
    figure = None
    if args.window_um is None:
        from rtdc_analysis.library_fit import DEFAULT_WINDOW_X_UM

        args.window_um = DEFAULT_WINDOW_X_UM if args.method == "library" else (50.0, 300.0)
    if not args.no_figure and args.method != "library":
        figure = pathlib.Path(args.figure) if args.figure else out.with_name(
            out.stem + "_fits.png")
    from rtdc_analysis.provenance import settings_path

    with atomic.claim_all([out, figure, settings_path(out)], overwrite=args.overwrite,
                          inputs=[path]):
        return _fit(args, path, out, figure)


def _number(meta: dict, key: str, path, flag: str) -> float | None:
    """A metadata value as a number, or None; a non-number names file, key and flag."""
    if key not in meta:
        return None
    try:
        value = float(meta[key])
    except (TypeError, ValueError):
        raise CLIError(f"{path}: metadata '{key}' = {meta[key]!r} is not a number; give "
                       f"{flag}") from None
    return value


def _fit(args, path, out, figure) -> int:
    import warnings

    import numpy as np

    from rtdc_analysis import relax
    from rtdc_analysis.io import read_table, require_numeric, write_table

    events = read_table(path)
    meta = _metadata(path)
    if len(events) == 0:
        return warn_nothing_written("fit", f"{path} holds no events")
    events = require_numeric(events, ("track_id", "time", "frame", "pos_x", "area_um", "deform",
                                      "volume", "temp", "inert_ratio_raw", "deform_even",
                                      "deform_odd"), path)
    if "time" not in events.columns and "frame" in events.columns:
        rate = args.frame_rate_hz or _number(meta, "imaging:frame rate", path,
                                             "--frame-rate-hz")
        if not rate:
            raise CLIError(f"{path} has no 'time' column and no frame rate (metadata "
                           "'imaging:frame rate'): give --frame-rate-hz to compute it from "
                           "'frame'")
        events["time"] = events["frame"].to_numpy(dtype=float) / float(rate)
    missing = [c for c in ("track_id", "time", "pos_x", "area_um", "deform")
               if c not in events.columns]
    if missing:
        raise CLIError(f"{path} lacks the column(s) {', '.join(missing)}; run the tracking "
                       "step first (the table needs one row per sighting with a track_id)")

    def setting(option, key, what):
        flag = f"--{option.replace('_', '-')}"
        value = getattr(args, option)
        if value is None:
            value = _number(meta, key, path, flag)
        if value is None:
            raise CLIError(f"the {what} is unknown ({path} has no metadata '{key}'): "
                           f"give {flag}")
        return value

    pixel_size_um = args.pixel_size_um
    if pixel_size_um is None:
        pixel_size_um = _number(meta, "imaging:pixel size", path, "--pixel-size-um")
    if args.inlet_x_px is not None:
        if not pixel_size_um:
            raise CLIError("--inlet-x-px needs the pixel size: give --pixel-size-um or use "
                           "--inlet-x-um")
        inlet_x_um = args.inlet_x_px * pixel_size_um
    else:
        inlet_x_um = args.inlet_x_um
    if pixel_size_um is None:
        raise CLIError(f"the pixel size is unknown ({path} has no metadata 'imaging:pixel "
                       "size'): give --pixel-size-um (0 for simulated contours, which need no "
                       "pixelation correction)")
    if args.method == "library":
        return _fit_library(args, events, meta, path, out, inlet_x_um=inlet_x_um,
                            pixel_size_um=pixel_size_um)
    width = setting("channel_width_um", "setup:channel width", "channel width")
    flow = setting("flow_rate_ul_s", "setup:flow rate", "flow rate")

    medium = args.medium
    viscosity = args.buffer_viscosity_mpa_s
    temperature = args.temperature_c
    if viscosity is None and medium is None:
        medium = meta.get("setup:medium")
        if medium is None:
            raise CLIError(f"the medium is unknown ({path} has no metadata 'setup:medium'): "
                           "give --medium (e.g. CellCarrier) or --buffer-viscosity-mpa-s")
    if medium is not None and temperature is None:
        if "temp" in events.columns:
            temperature = events["temp"].to_numpy(dtype=float)
        elif "setup:temperature" in meta:
            temperature = _number(meta, "setup:temperature", path, "--temperature-c")
        else:
            raise CLIError(f"the medium temperature is unknown ({path} has no 'temp' feature "
                           "and no metadata 'setup:temperature'): give --temperature-c")

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        results = relax.analyse_tracks(
            events, inlet_x_um=inlet_x_um, measure=args.measure,
            window_x_um=tuple(args.window_um), stationary_x_um=tuple(args.stationary_um),
            method="lmfit", confidence=args.confidence,
            lut=args.lut, channel_width_um=width, flow_rate_ul_s=flow,
            viscosity_mpa_s=viscosity, medium=medium, temperature_c=temperature,
            viscosity_model=args.viscosity_model, pixel_size_um=pixel_size_um,
            progress=not args.quiet, extrapolate_temperature=args.extrapolate_temperature)
    seen = set()
    for w in caught:
        text = str(w.message)
        if issubclass(w.category, UserWarning) and text not in seen:
            seen.add(text)
            print(f"warning: {text}")

    table = results.reset_index()
    if len(table) == 0:
        return warn_nothing_written("fit", f"{path}: no track could be fitted (no linked "
                                    "sightings inside the fit window)")
    write_table(out, table, overwrite=args.overwrite)
    _write_settings(out, args, path, inlet_x_um=inlet_x_um, pixel_size_um=pixel_size_um,
                    width=width, flow=flow, medium=medium, viscosity=viscosity,
                    temperature=temperature)
    ok = table["identified"].to_numpy(dtype=bool)
    median_tau_ms = np.nanmedian(table["tau_s"][ok]) * 1e3 if ok.any() else float("nan")
    median_eta = np.nanmedian(table["eta_a_pa_s"][ok]) if ok.any() else float("nan")
    if args.quiet:
        if figure is not None:
            plot_fits(events, results, figure, inlet_x_um=inlet_x_um, measure=args.measure,
                      window_x_um=tuple(args.window_um), overwrite=args.overwrite)
        return 0
    print(f"{len(table)} tracks, τ identified in {int(ok.sum())}; median τ = "
          f"{median_tau_ms:.3g} ms, median η_a = {median_eta:.3g} Pa s -> {out}")
    if figure is not None:
        written = plot_fits(events, results, figure, inlet_x_um=inlet_x_um,
                            measure=args.measure, window_x_um=tuple(args.window_um),
                            overwrite=args.overwrite)
        print(f"figure of the fitted curves -> {figure}" if written else
              "no figure: no track has sightings to draw")
    return 0


def _fit_library(args, events, meta, path, out, *, inlet_x_um, pixel_size_um) -> int:
    """``--method library``: (r, E, η) of every track from the passage library."""
    import warnings

    import numpy as np

    from rtdc_analysis import library_fit
    from rtdc_analysis.io import write_table
    from rtdc_analysis.passage_library import PassageLibrary, bundled_library

    try:
        library = PassageLibrary.load(args.library) if args.library else bundled_library()
    except FileNotFoundError as exc:
        raise CLIError(str(exc)) from None
    rate = args.frame_rate_hz or _number(meta, "imaging:frame rate", path, "--frame-rate-hz") or 4000.0
    camera = library_fit.CameraModel(frame_rate_hz=float(rate), pixel_size_um=float(pixel_size_um))
    for option, key, lib_key in (("channel_width_um", "setup:channel width", "channel_width_um"),
                                 ("flow_rate_ul_s", "setup:flow rate", "flow_rate_ul_s")):
        given = getattr(args, option)
        if given is None:
            given = _number(meta, key, path, f"--{option.replace('_', '-')}")
        made = {float(p[lib_key]) for p in library.meta.get("parameters", {}).values() if lib_key in p}
        if given is not None and made and not any(abs(given - m) <= 1e-6 * m for m in made):
            print(f"warning: {option} = {given:g} but the library was simulated at "
                  f"{', '.join(f'{m:g}' for m in sorted(made))}; its curves do not apply")
    if "inert_ratio_sq" not in events.columns and "inert_ratio_raw" in events.columns:
        events["inert_ratio_sq"] = events["inert_ratio_raw"].to_numpy(dtype=float) ** 2
    missing = [c for c in library_fit.FIT_MEASURES if c not in events.columns]
    if missing:
        raise CLIError(f"{path} lacks {', '.join(missing)} (needed by --method library; "
                       "inert_ratio_sq may be given as inert_ratio_raw)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        table = library_fit.fit_library_tracks(events, library, inlet_x_um=inlet_x_um,
                                               window_x_um=tuple(args.window_um), camera=camera)
    if len(table) == 0:
        return warn_nothing_written("fit", f"{path}: no track has sightings inside the window "
                                    f"{args.window_um[0]:g}-{args.window_um[1]:g} µm")
    table = table.rename(columns={"reason": "flags"})
    table["method"] = "library"
    write_table(out, table, overwrite=args.overwrite)
    ok = table["identified"].to_numpy(dtype=bool)
    if not args.quiet:
        med_e = np.nanmedian(table["emodulus_pa"][ok]) if ok.any() else float("nan")
        med_eta = np.nanmedian(table["viscosity_pa_s"][ok]) if ok.any() else float("nan")
        print(f"{len(table)} tracks, identified {int(ok.sum())}; median E = {med_e:.4g} Pa, "
              f"median eta = {med_eta:.3g} Pa s ({table.attrs.get('seconds', float('nan')):.2f} s, "
              f"library {library.meta.get('path', 'bundled')}) -> {out}")
    return 0


def plot_fits(events, results, path, *, inlet_x_um, measure, window_x_um, max_tracks=16,
              overwrite: bool = False):
    """The figure of the fits (:func:`rtdc_analysis.plots.track_fits_grid`) written to ``path``;
    None (nothing written) when no track has sightings to draw."""
    from rtdc_analysis import plots
    from rtdc_analysis.io import atomic

    fig = plots.track_fits_grid(events, results, inlet_x_um=inlet_x_um, measure=measure,
                                window_x_um=window_x_um, max_tracks=max_tracks)
    if fig is None:
        return None
    return atomic.save_figure(fig, path, overwrite=overwrite, dpi=120)


def _write_settings(out, args, tracks, *, inlet_x_um, pixel_size_um, width, flow, medium,
                    viscosity, temperature) -> None:
    """``<results>_settings.json``: how the table was made (read by ``plot`` and ``report``)."""
    import numpy as np

    from rtdc_analysis import provenance
    from rtdc_analysis.io import atomic

    if temperature is not None and np.ndim(temperature):
        temp = f"per event (feature 'temp', {np.nanmin(temperature):.1f}–" \
               f"{np.nanmax(temperature):.1f} °C)"
    else:
        temp = temperature
    settings = {
        "command": provenance.command_line(getattr(args, "_argv", None)),
        "tracks": str(pathlib.Path(tracks).resolve()),
        "inlet_x_um": inlet_x_um, "measure": args.measure,
        "window_um": list(args.window_um), "stationary_um": list(args.stationary_um),
        "lut": args.lut, "channel_width_um": width, "flow_rate_ul_s": flow,
        "pixel_size_um": pixel_size_um, "medium": medium,
        "viscosity_mpa_s": viscosity, "temperature_c": temp,
        "viscosity_model": args.viscosity_model if viscosity is None else
        "none (medium viscosity given)",
        "versions": provenance.package_versions(),
    }
    atomic.write_text(provenance.settings_path(out), provenance.settings_json(settings),
                      overwrite=args.overwrite)
