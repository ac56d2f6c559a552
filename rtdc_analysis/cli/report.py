"""``rtdc-analysis report``: one self-contained HTML page of a result."""
from __future__ import annotations

import pathlib

HELP = "a self-contained HTML report of an analysed recording, a demo run, a sweep or a simulation"

DESCRIPTION = """\
Write one HTML file that shows a result completely without network: the
figures (embedded), the tables, the metadata, the look-up table and viscosity
model used, the package versions and the commands that made it.

INPUT is one of
  RESULTS.csv      the results table of 'rtdc-analysis fit' (with the
                   RESULTS_settings.json that 'fit' writes beside it, or give
                   --events and --inlet-x-um)
  REPORT_DIR       the folder of 'rtdc-analysis demo'
  SWEEP_DIR        the folder (or its store.h5) of 'rtdc-analysis sweep'
  RESULT.h5        a result of 'rtdc-analysis simulate'
"""


def add_arguments(parser) -> None:
    parser.add_argument("input", metavar="INPUT")
    parser.add_argument("-o", "--output", required=True, metavar="REPORT.html")
    parser.add_argument("--events", default=None, metavar="TRACKS",
                        help="sightings of a fit results table (default: from its settings)")
    parser.add_argument("--inlet-x-um", type=float, default=None,
                        help="channel inlet [µm] for a results table (default: its settings)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing report")
    parser.add_argument("--quiet", action="store_true", help="print nothing but warnings")


def run(args) -> int:
    from rtdc_analysis import provenance
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.htmlreport import render, report_of
    from rtdc_analysis.io import atomic

    src = pathlib.Path(args.input)
    if not src.exists():
        raise CLIError(f"{src}: no such file or folder")
    out = pathlib.Path(args.output)
    if out.suffix.lower() not in (".html", ".htm"):
        raise CLIError(f"{out}: the report must end in .html")
    with atomic.claim(out, overwrite=args.overwrite, inputs=[src]):
        title, sections = report_of(src, events=args.events, inlet_x_um=args.inlet_x_um,
                                    command=provenance.command_line(args._argv))
        atomic.write_text(out, render(title, sections), overwrite=args.overwrite)
    if not args.quiet:
        print(f"report of {src} -> {out}")
    return 0
