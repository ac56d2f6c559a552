"""``rtdc-analysis measure``: shape features of every contour in a file."""
from __future__ import annotations

HELP = "shape features (area, deformation, inertia ratio, Fourier shapes, volume) of cell contours"
DESCRIPTION = """\
Measure the shape of every cell in a recording or a set of simulated contours.

INPUT is one of
  an .rtdc file   contours are traced from its cell masks (or taken from its
                  stored contours when it has no masks); the pixel size comes
                  from the file
  a contour file  .csv (columns contour, x_um, y_um — or x_px, y_px with
                  --pixel-size-um), .h5 or .npz with points/offsets
Use --example instead of INPUT for a small bundled example recording.

Output (-o): a table with one row per cell — .csv, or .rtdc (the input's
metadata, its images and masks, and the new features; readable by dclab and
Shape-Out). Columns: area_um [µm²], deform (1 − circularity, on the convex
hull, as Shape-In), inert_ratio_raw (inertia ratio), deform_even / deform_odd
(Fourier shapes), volume and volume_rot [µm³], positions [µm], and more; the
'error' column says why a contour could not be measured.

Example:
  rtdc-analysis measure --example -o example_measures.csv
  rtdc-analysis measure cells.rtdc -o cells_measures.rtdc
"""


def add_arguments(p):
    p.add_argument("input", nargs="?", help=".rtdc recording or contour file (.csv/.h5/.npz)")
    p.add_argument("--example", action="store_true", help="use the bundled example recording")
    p.add_argument("-o", "--output", help="output table (.csv or .rtdc); default: INPUT_measures.csv")
    p.add_argument("--pixel-size-um", type=float, metavar="UM",
                   help="pixel size in µm (for contour files in pixels, or to override the file's)")
    p.add_argument("--columns", choices=["all", "seed", "dclab"], default="all",
                   help="all features (default), the paper's polygon set only, or the "
                        "Shape-In/dcnum set only")
    p.add_argument("--modes", type=int, default=10,
                   help="Fourier modes for deform_even/deform_odd (default 10, as the paper)")
    p.add_argument("--chunk-size", type=int, default=5000, metavar="N",
                   help="events read and measured at a time (memory use; default 5000)")
    from rtdc_analysis.cli import options

    options.add_output(p, quiet_help="print only warnings and errors (no summary, no progress)")
    options.add_aliases(p, {"--pixel-size": "--pixel-size-um"})


def run(args) -> int:
    import pathlib

    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.io import atomic

    if args.example:
        if args.input:
            raise CLIError("give either INPUT or --example, not both")
        from rtdc_analysis.examples import example_path

        src = example_path()
    elif args.input:
        src = pathlib.Path(args.input)
    else:
        raise CLIError("no INPUT given (or use --example)")
    if not src.exists():
        raise CLIError(f"{src}: no such file")
    out = pathlib.Path(args.output) if args.output else \
        pathlib.Path(src.stem + "_measures.csv")
    if out.suffix.lower() not in (".csv", ".rtdc"):
        raise CLIError(f"{out}: output must end in .csv or .rtdc")
    if args.chunk_size < 1:
        raise CLIError("--chunk-size must be at least 1")
    if args.pixel_size_um is not None and not args.pixel_size_um > 0:
        raise CLIError(f"--pixel-size-um must be a positive number of µm, got {args.pixel_size_um:g}")
    if src.suffix.lower() != ".rtdc" and out.suffix.lower() == ".rtdc":
        raise CLIError("contour files are measured into .csv; .rtdc output needs a recording")
    with atomic.claim(out, overwrite=args.overwrite, inputs=[src]):
        return _measure(args, src, out)


def _measure(args, src, out) -> int:
    import numpy as np

    from rtdc_analysis import contour, io
    from rtdc_analysis.cli import CLIError, warn_nothing_written
    from rtdc_analysis.io import columns_csv

    kw = dict(columns=args.columns, n_modes=args.modes, n_resample=max(128, 4 * args.modes))
    if src.suffix.lower() == ".rtdc":
        with io.read_rtdc(src) as f:
            px = args.pixel_size_um
            if px is None:
                if not f._meta_number("imaging:pixel size", "pixel size", required=False):
                    raise CLIError(f"{src}: metadata 'imaging:pixel size' is missing: give "
                                   "--pixel-size-um (µm per pixel)")
                px = f.pixel_size_um
            parts = []
            n = len(f)
            has_masks = f.has_stack("mask")
            if not has_masks and not f.has_contours:
                raise CLIError(f"{src}: has neither masks nor contours to measure")
            if out.suffix.lower() == ".rtdc":
                lacking = [k for k in io.REQUIRED_META
                           if k not in f.meta and k != "experiment:event count"]
                if lacking:
                    raise CLIError(f"{src}: lacks the metadata {', '.join(lacking)} that an "
                                   ".rtdc output needs; measure into a table instead "
                                   "(-o NAME.csv)")
            if n == 0:
                return warn_nothing_written("measure", f"{src} holds no events")
            with _progress(n, args.quiet) as bar:
                if has_masks:
                    for start, chunk in f.iter_chunks("mask", args.chunk_size, reuse=True):
                        parts.append(contour.mask_columns(chunk, px, **kw))
                        bar.update(len(chunk))
                else:
                    for start in range(0, n, args.chunk_size):
                        stop = min(n, start + args.chunk_size)
                        parts.append(contour.measure_columns(f.contours(start, stop), px, **kw))
                        bar.update(stop - start)
            table = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            rows = len(table["error"])
            if rows != n:  # never a table that does not line up with the events
                raise RuntimeError(f"{src}: measured {rows} rows for {n} events")
            if out.suffix.lower() == ".rtdc":
                import pandas as pd

                # the input's own data (images, masks, contours, features we do not
                # compute such as aspect or bright_avg, traces, logs) are carried over
                io.write_rtdc(out, pd.DataFrame(table), dict(f.meta), carry_from=f,
                              overwrite=args.overwrite)
            else:
                for keep in ("frame", "time", "index"):
                    if keep in f.features:
                        table = {keep: f[keep], **table}
                columns_csv.write_csv(out, table, overwrite=args.overwrite)
    else:
        cs = io.read_contours(src, pixel_size_um=args.pixel_size_um)
        if len(cs) == 0:
            return warn_nothing_written("measure", f"{src} holds no contours")
        frame = cs.measure(**kw)
        table = {name: frame[name].to_numpy() for name in frame.columns}
        columns_csv.write_csv(out, table, overwrite=args.overwrite)

    if args.quiet:
        return 0
    error = table["error"]
    good = error == ""
    print(f"measured {len(error)} contours from {src.name} -> {out}")
    if good.any():
        cols = [c for c in ("area_um", "deform", "inert_ratio_raw", "volume") if c in table]
        summary = ", ".join(f"{c} median {np.median(table[c][good]):.4g}" for c in cols)
        print(f"  {summary}")
    if not good.all():
        import collections

        reasons = collections.Counter(error[~good].tolist()).most_common()
        print(f"  {int((~good).sum())} contour(s) not measurable: " +
              "; ".join(f"{k} ({v})" for k, v in reasons))
    return 0


class _NoProgress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n):
        pass


def _progress(n: int, quiet: bool):
    """A tqdm bar for large files (imported only then), else a no-op."""
    if n < 2000 or quiet:
        return _NoProgress()
    from tqdm import tqdm

    return tqdm(total=n, unit="cells", desc="measuring")
