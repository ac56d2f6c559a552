"""``rtdc-analysis charts``: every figure a sweep's reference-curve store supports."""
from __future__ import annotations

HELP = "draw every chart of one or more sweep result stores into a folder"

DESCRIPTION = """\
Regenerate the figures of sweeps (the OUT/store.h5 of 'rtdc-analysis sweep'):

  closed-loop sweeps   error of the relaxation time (from I², D_even, D_odd) and
                       of the Young's modulus against camera frame rate, pixel
                       size, image noise and the number of cells pooled, with the
                       time per run beside it; recovered against true viscosity;
                       a map of where the fits fail
  simulation sweeps    shape measures over the channel (like the paper's
                       Fig. 3.6-3.11), apparent against true viscosity with our
                       refitted regression beside the paper's (Fig. 3.12), the
                       error of the rotational volume (Fig. 3.13) and a map of
                       the runs that failed and why

Writes PNG figures, the tables behind them (CSV) and index.md (what each figure
shows and the command that made it) into the output folder.
"""


def add_arguments(parser) -> None:
    parser.add_argument("stores", nargs="+", metavar="STORE",
                        help="reference-curve store(s): OUT/store.h5 of a sweep, or the OUT "
                        "folder itself")
    parser.add_argument("-o", "--output", required=True, metavar="FOLDER",
                        help="folder for the figures (created)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the charts of a previous run in FOLDER")
    parser.add_argument("--quiet", action="store_true", help="print only warnings and errors")


def run(args) -> int:
    import pathlib

    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.report import make_charts

    paths = []
    for s in args.stores:
        p = pathlib.Path(s)
        if p.is_dir():
            p = p / "store.h5"
        if not p.exists():
            raise CLIError(f"{p}: no such store (run 'rtdc-analysis sweep' first)")
        paths.append(p)
    files = make_charts(paths, args.output, overwrite=args.overwrite)
    if not args.quiet:
        print(f"{len(files)} files written to {args.output}/ (see index.md)")
    return 0
