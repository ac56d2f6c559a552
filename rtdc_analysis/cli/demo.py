"""``rtdc-analysis demo``: a synthetic measurement analysed end to end, checked against its truth."""
from __future__ import annotations

HELP = "analyse a synthetic recording end to end and write a report (no data needed)"

DESCRIPTION = """\
Make a synthetic dynamic RT-DC recording - 25 cells of known size, stiffness
(Young's modulus) and viscosity flowing into the narrow channel, filmed at
10 kHz with 0.34 µm pixels, blur and camera noise like real recordings - and
analyse it the way you would analyse your own data. The cells' shapes come
from simulations bundled with the package (this project's simulator: a cell
carried from the inlet reservoir through the narrow channel; 5 kinds of
cell, 5 of each); --cells analytic uses 24 idealised cells instead, whose
shape relaxes exactly as the Kelvin-Voigt model says.

  segment   find the cells in every camera frame (threshold against the
            median background)
  track     link each cell's images across frames
  fit       fit how the cell's shape relaxes after the channel inlet
            (Kelvin-Voigt: strain = eps1 + eps2*exp(-t/tau)) on I², D_even, D_odd
  E_a       Young's modulus from the stationary shape (look-up table)
  eta       apparent viscosity eta_a = E_a * tau and the corrected eta_corr

Because the true values are known, the report shows how well each comes back,
and how much of the error is the camera and how much the Kelvin-Voigt model.
Writes REPORT_DIR/cells.csv (one row per cell), events.csv, area_deform.png
(with lines of equal Young's modulus), curves.png (D and I² along the channel
with the fits), viscosity.png, frame.png and summary.txt, and prints the
summary. Takes about a minute; nothing is downloaded and nothing is written
outside REPORT_DIR. The Young's modulus needs a look-up table: dclab's
HE-2D-FEM-22 if dclab is installed; without one it is skipped with a note.
"""


def add_arguments(parser) -> None:
    parser.add_argument("-o", "--output", default="rtdc-demo-report", metavar="REPORT_DIR",
                        help="folder for the report (default: ./rtdc-demo-report)")
    parser.add_argument("--seed", type=int, default=0,
                        help="random seed of the recording (camera phase, noise)")
    parser.add_argument("--frame-rate-hz", type=float, default=10_000.0, metavar="HZ",
                        help="camera frame rate of the synthetic recording (default: 10000)")
    parser.add_argument("--cells", choices=("bundled", "analytic"), default=None,
                        help="where the cells' shapes come from: the bundled simulations "
                        "(default, when installed) or idealised Kelvin-Voigt cells")
    parser.add_argument("--quiet", action="store_true", help="print only the summary")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a previous report in REPORT_DIR")


def run(args) -> int:
    import pathlib

    from rtdc_analysis import provenance
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.report import run_demo

    out = pathlib.Path(args.output)
    if out.exists() and not out.is_dir():
        raise CLIError(f"{out} exists and is not a folder")
    if not args.frame_rate_hz > 0:
        raise CLIError("--frame-rate-hz must be positive")
    source = args.cells or "auto"
    if source == "bundled":
        from rtdc_analysis.refcurves import BUNDLED_PATH

        if not BUNDLED_PATH.exists():
            raise CLIError(f"the bundled simulations ({BUNDLED_PATH.name}) are missing from "
                           "this installation; use --cells analytic")
    rep = run_demo(out, seed=args.seed, frame_rate_hz=args.frame_rate_hz, source=source,
                   log=None if args.quiet else print, overwrite=args.overwrite,
                   command=provenance.command_line(getattr(args, "_argv", None)))
    print(rep.summary)
    print(f"report written to {out}/: " + ", ".join(p.name for p in rep.files))
    return 0
