"""``rtdc-analysis emodulus``: Young's modulus of every event of an ordinary recording."""
from __future__ import annotations

import pathlib

from rtdc_analysis.cli import options

HELP = "Young's modulus of every event of a recording (one sighting per cell) from a look-up table"

DESCRIPTION = """\
The apparent Young's modulus of every event of an RT-DC recording from its
convex area and deformation at the end of the channel, looked up in a table
of simulated cells (Mietke 2015; Wittwer et al., section 3.4) scaled to the
measurement's channel width, flow rate and buffer viscosity, after the
pixelation correction of the deformation — the same steps, in the same
order, as dclab's 'emodulus' feature.

Channel width, flow rate, medium, temperature (per event 'temp' feature, else
'setup:temperature') and pixel size are taken from the file's metadata; each
flag below overrides one. What was used (table, viscosity model, every
condition and where it came from) is printed and stored with the output.
Events outside the table get no modulus (NaN) and are flagged
(emodulus_outside_lut).

Output (-o, default FILE_emodulus.rtdc in the current folder):
  .rtdc  a copy of FILE (images, masks, contours, every feature, metadata and
         logs) with the features emodulus [kPa, as dclab],
         emodulus_viscosity_mpa_s and emodulus_outside_lut, the settings as
         'user:emodulus …' metadata and the log 'rtdc_analysis-emodulus'
  .csv   one row per event: frame, time, index, area_um, deform, emodulus_pa,
         emodulus_viscosity_mpa_s, emodulus_outside_lut (settings in a
         '.json' file next to it)

Examples:
  rtdc-analysis emodulus cells.rtdc
  rtdc-analysis emodulus cells.rtdc --lut LE-2D-FEM-19 --viscosity-model herold-2017 -o e.csv
  rtdc-analysis emodulus beads.rtdc --buffer-viscosity-mpa-s 1.0 --lut ours
"""


def add_arguments(parser) -> None:
    parser.add_argument("input", metavar="FILE", help=".rtdc recording with area_um and deform "
                        "(or masks or contours to measure them from)")
    parser.add_argument("-o", "--output", metavar="OUT",
                        help="output .rtdc copy or .csv table (default: FILE_emodulus.rtdc)")
    options.add_output(parser, quiet_help="print only warnings and errors, not the settings "
                       "and summary")
    options.add_conditions(parser.add_argument_group("look-up and measurement conditions"))


def run(args) -> int:
    from rtdc_analysis.cli import CLIError, require_numbers
    from rtdc_analysis.io import atomic

    src = pathlib.Path(args.input)
    if not src.exists():
        raise CLIError(f"{src}: no such file")
    if src.suffix.lower() != ".rtdc":
        raise CLIError(f"{src}: emodulus needs an .rtdc recording (for a contour file run "
                       "'rtdc-analysis measure' first)")
    out = pathlib.Path(args.output) if args.output else pathlib.Path(src.stem + "_emodulus.rtdc")
    if out.suffix.lower() not in (".rtdc", ".csv"):
        raise CLIError(f"{out}: the output (-o) must end in .rtdc or .csv")
    require_numbers(args, positive=("channel_width_um", "flow_rate_ul_s",
                                    "buffer_viscosity_mpa_s"),
                    non_negative=("pixel_size_um",))
    settings_file = out.with_suffix(".json") if out.suffix.lower() == ".csv" else None
    with atomic.claim_all([out, settings_file], overwrite=args.overwrite, inputs=[src]):
        return _emodulus(args, src, out, settings_file)


def _emodulus(args, src, out, settings_file) -> int:
    import json
    import warnings

    from rtdc_analysis import io
    from rtdc_analysis.cli import warn_nothing_written
    from rtdc_analysis.io import atomic
    from rtdc_analysis.recording_emodulus import recording_emodulus

    with io.read_rtdc(src) as f:
        if out.suffix.lower() == ".rtdc":
            lacking = [k for k in io.REQUIRED_META
                       if k not in f.meta and k != "experiment:event count"]
            if lacking:
                from rtdc_analysis.cli import CLIError

                raise CLIError(f"{src}: lacks the metadata {', '.join(lacking)} that an .rtdc "
                               "output needs; write a table instead (-o NAME.csv)")
        if len(f) == 0:
            return warn_nothing_written("emodulus", f"{src} holds no events")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = recording_emodulus(f, lut=args.lut, viscosity_model=args.viscosity_model,
                                        extrapolate_temperature=args.extrapolate_temperature,
                                        **options.conditions_kwargs(args))
        for text in dict.fromkeys(str(w.message) for w in caught
                                  if issubclass(w.category, UserWarning)):
            print(f"rtdc-analysis emodulus: warning: {text}")
        settings = result.settings
        log = [f"{key}: {json.dumps(value)}" for key, value in settings.items()]
        if out.suffix.lower() == ".rtdc":
            meta = dict(f.meta)
            meta.update(result.meta())
            logs = {"rtdc_analysis-emodulus": log}
            io.write_rtdc(out, result.rtdc_features(), meta, logs=logs, carry_from=f,
                          overwrite=args.overwrite)
        else:
            from rtdc_analysis.io import columns_csv

            table = result.columns()
            for keep in ("index", "time", "frame"):
                if keep in f.features:
                    table = {keep: f[keep], **table}
            columns_csv.write_csv(out, table, overwrite=args.overwrite)
            atomic.write_text(settings_file, json.dumps(settings, indent=2) + "\n",
                              overwrite=args.overwrite)
    if not args.quiet:
        print(f"Young's modulus of {src.name} -> {out}"
              + (f" (settings: {settings_file})" if settings_file else ""))
        for line in result.summary().splitlines():
            print("  " + line)
    return 0
