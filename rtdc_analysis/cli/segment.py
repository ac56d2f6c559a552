"""``rtdc-analysis segment``: find the cells in camera frames and measure them."""
from __future__ import annotations

import pathlib

HELP = "find the cells in camera frames (.rtdc images, TIFF, AVI) and measure their shapes"

DESCRIPTION = """\
Find every cell in a recording of camera frames and measure its shape.

INPUT is an .rtdc file with camera images (events/image), a multi-page TIFF or
an AVI video of the channel. Each frame is compared with a background image of
the empty channel; pixels darker than the background by more than the threshold
(6 grey levels) belong to a cell. Cells cut by the image border are dropped,
holes are filled, noise pixels are removed, and every remaining object becomes
one event with its contour and shape measures (area, deformation, inertia
ratio, Fourier deformations, position, volume ...). Several cells per frame are
fine.

Background: 'auto' uses the background images stored in the file (Shape-In,
CytoShot) or else computes median images over 200 frames every second
('sparsemed', as dcnum does); 'rollmed' takes the median of the next 100 frames
for every frame (slower, for drifting illumination).

Frames that are unreadable, too dark or saturated (flash failures), repeated, or
mostly "cell" (corrupt data) are skipped and counted; debris smaller than
2 µm² is dropped and counted. The counts are printed at the end and stored in
the output file's log.

OUTPUT (-o) is an .rtdc file (one event per cell, with contours; masks with
--save-masks) or a .csv/.h5 table. For TIFF/AVI input give the pixel size, the
frame rate and, for .rtdc output, the channel width, flow rate and medium.

Several INPUT files: -o names a folder; each file is written there as
<name>_events.rtdc (or the suffix of --format).

Next step: 'rtdc-analysis track OUTPUT' links the sightings of each cell.
"""


def add_arguments(parser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help=".rtdc with images, .tif/.tiff stack or .avi video")
    parser.add_argument("-o", "--output", required=True, metavar="OUTPUT",
                        help="events file (.rtdc, .csv, .h5), or a folder for several inputs")
    parser.add_argument("--format", choices=("rtdc", "csv", "h5"), default="rtdc",
                        help="file type written into an output folder (default: rtdc)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    img = parser.add_argument_group("camera")
    img.add_argument("--pixel-size-um", type=float, help="pixel size [µm/px] (read from .rtdc)")
    img.add_argument("--frame-rate-hz", type=float,
                     help="camera frame rate [Hz] (read from .rtdc; TIFF/AVI rarely store it)")
    bg = parser.add_argument_group("background")
    bg.add_argument("--background", choices=("auto", "sparsemed", "rollmed", "stored"),
                    default="auto", help="background model (default: auto)")
    bg.add_argument("--kernel-size", type=int,
                    help="frames per median image (default: 200 sparsemed, 100 rollmed)")
    bg.add_argument("--split-time-s", type=float, default=1.0,
                    help="sparsemed: one background image every this many seconds (default 1)")
    bg.add_argument("--no-offset-correction", action="store_true",
                    help="do not follow frame-to-frame brightness changes (bg_off)")
    seg = parser.add_argument_group("segmentation")
    seg.add_argument("--preset", choices=("default", "dcnum", "shapein", "dcevent"),
                     default="default",
                     help="default: dcnum's threshold segmenter plus the 2 µm² debris gate and "
                     "the repair of fragmented cells; dcnum: exactly dcnum; shapein: Shape-In's "
                     "online segmentation; dcevent: dcevent's watershed segmenter (CytoShot "
                     "files of 2023)")
    seg.add_argument("--threshold", type=float,
                     help="grey levels below the background that count as cell (default -6)")
    seg.add_argument("--kernel-radius-px", type=int,
                     help="radius of the noise-removing morphology kernel [px] (default 2)")
    seg.add_argument("--min-size-px", type=int, help="objects need more pixels (default 10)")
    seg.add_argument("--min-area-um", type=float,
                     help="smaller events are debris [µm²] (default 2; 0 keeps all)")
    seg.add_argument("--keep-border", action="store_true",
                     help="keep objects that touch the image border (cut cells)")
    seg.add_argument("--split-touching", action="store_true",
                     help="split touching cells where a narrow neck joins them (watershed of "
                     "the distance transform)")
    seg.add_argument("--no-fill-outlines", action="store_true",
                     help="do not replace fragments of one cell by its closed outline")
    out = parser.add_argument_group("output")
    out.add_argument("--save-masks", action="store_true",
                     help="store one mask image per event (large files)")
    out.add_argument("--brightness", action="store_true",
                     help="add brightness features (bright_avg, bright_sd, bright_bc_*)")
    out.add_argument("--channel-width-um", type=float, help="channel width [µm] for .rtdc output")
    out.add_argument("--flow-rate-ul-s", type=float, help="total flow rate [µl/s]")
    out.add_argument("--medium", help="medium, e.g. CellCarrierB")
    run_ = parser.add_argument_group("running")
    run_.add_argument("--workers", type=int, default=1,
                      help="chunks processed in parallel (dask; default 1)")
    run_.add_argument("--scheduler", metavar="ADDRESS",
                      help="'processes' for local processes, or a dask scheduler address "
                      "(tcp://host:8786) to run on a cluster that sees the same files")
    run_.add_argument("--chunk-size", type=int,
                      help="frames per chunk (default: about 2e7 pixels)")
    run_.add_argument("--quiet", action="store_true", help="no progress bars")


def _params(args):
    from rtdc_analysis.segment import PRESETS

    p = PRESETS[args.preset]
    changes = {}
    if args.threshold is not None:
        changes["threshold"] = args.threshold
    if args.kernel_radius_px is not None:
        changes["kernel_radius_px"] = args.kernel_radius_px
    if args.min_size_px is not None:
        changes["min_size_px"] = args.min_size_px
    if args.min_area_um is not None:
        changes["min_area_um"] = args.min_area_um
    if args.keep_border:
        changes["clear_border"] = False
    if args.split_touching:
        changes["split_touching"] = True
    if args.no_fill_outlines:
        changes["fill_outlines"] = False
    return p.replace(**changes) if changes else p


def _background_kwargs(args) -> dict:
    kw = {}
    method = args.background
    if args.kernel_size is not None and method in ("auto", "sparsemed", "rollmed"):
        kw["kernel_size"] = args.kernel_size
    if method in ("auto", "sparsemed"):
        kw["split_time_s"] = args.split_time_s
    if args.no_offset_correction:
        kw["offset_correction"] = False
    return kw


def _outputs(args) -> list[pathlib.Path]:
    inputs = [pathlib.Path(p) for p in args.inputs]
    out = pathlib.Path(args.output)
    if len(inputs) == 1 and out.suffix:
        return [out]
    if out.suffix:
        from rtdc_analysis.cli import CLIError

        raise CLIError(f"{len(inputs)} inputs need an output folder, not the file '{out}'")
    out.mkdir(parents=True, exist_ok=True)
    return [out / f"{p.stem}_events.{args.format}" for p in inputs]


def run(args) -> int:
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.io import atomic

    params = _params(args)
    outputs = _outputs(args)
    if len(set(outputs)) != len(outputs):
        raise CLIError("two inputs have the same name and would write the same output; "
                       "segment them one at a time with -o FILE")
    for src in args.inputs:
        if not pathlib.Path(src).exists():
            raise CLIError(f"{src}: no such file")
    # before any work: a busy or existing output stops us now
    with atomic.claim_all(outputs, overwrite=args.overwrite, inputs=args.inputs):
        # every input and its metadata are checked before the first frame is segmented
        checked = [_check_one(args, pathlib.Path(src), dst)
                   for src, dst in zip(args.inputs, outputs)]
        rc = 0
        for (src, dst), (stack, method, bg_kw) in zip(zip(args.inputs, outputs), checked):
            rc = max(rc, _segment_one(args, params, pathlib.Path(src), dst, stack, method, bg_kw))
    return rc


def _check_one(args, src: pathlib.Path, dst: pathlib.Path):
    """Open an input and check what its segmentation and output need: (stack, method, kwargs)."""
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.io.stacks import open_stack

    stack = open_stack(src, frame_rate_hz=args.frame_rate_hz, pixel_size_um=args.pixel_size_um)
    if not stack.pixel_size_um:
        raise CLIError(f"{src}: the pixel size is unknown (metadata 'imaging:pixel size'); "
                       "give --pixel-size-um")
    method = args.background
    if method == "auto":
        method = "stored" if stack.has_background else "sparsemed"
    bg_kw = _background_kwargs(args) if method != "stored" else {}
    if method == "rollmed":
        bg_kw.pop("split_time_s", None)
    if method == "sparsemed" and not stack.frame_rate_hz \
            and not (stack.time_source == "stored time"):
        raise CLIError(f"{src}: the frame rate is unknown (metadata 'imaging:frame rate'); "
                       "give --frame-rate-hz (needed to place one background image per second)")
    suffix = dst.suffix.lower()
    if suffix == ".rtdc":
        # the set-up must be known before the work, not after it
        meta = dict(stack.meta)
        given = {"setup:channel width": (args.channel_width_um, "--channel-width-um"),
                 "setup:flow rate": (args.flow_rate_ul_s, "--flow-rate-ul-s"),
                 "setup:medium": (args.medium, "--medium")}
        lacking = [(k, flag) for k, (v, flag) in given.items() if v is None and k not in meta]
        if lacking:
            raise CLIError(f"{src}: does not record " + ", ".join(f"'{k}'" for k, _ in lacking)
                           + ", which the .rtdc output needs: give "
                           + ", ".join(flag for _, flag in lacking) + " (or write a .csv)")
    return stack, method, bg_kw


def _segment_one(args, params, src: pathlib.Path, dst: pathlib.Path, stack, method,
                 bg_kw) -> int:
    from rtdc_analysis.cli import warn_nothing_written
    from rtdc_analysis.io import write_table
    from rtdc_analysis.segment import segment_stack

    suffix = dst.suffix.lower()
    result = segment_stack(stack, background=method, params=params,
                           chunk_size=args.chunk_size, workers=args.workers,
                           scheduler=args.scheduler, keep_masks=args.save_masks,
                           brightness=args.brightness, background_kwargs=bg_kw,
                           progress=not args.quiet)
    if not args.quiet:
        print(f"{src.name}: " + result.summary().replace("\n", f"\n{src.name}: "))
    if len(result.events) == 0:
        return warn_nothing_written(
            "segment", f"{src}: no cells found in {result.report['frames']} frames (check the "
            "threshold --threshold, the background --background and the frames themselves: "
            "are the cells darker than the channel?)")
    if suffix == ".rtdc":
        result.to_rtdc(dst, with_masks=args.save_masks, overwrite=args.overwrite,
                       channel_width_um=args.channel_width_um,
                       flow_rate_ul_s=args.flow_rate_ul_s, medium=args.medium,
                       sample=src.stem,
                       carry_from=src if src.suffix.lower() == ".rtdc" else None)
    else:
        write_table(dst, result.events, overwrite=args.overwrite)
    if not args.quiet:
        print(f"wrote {len(result.events)} events to {dst}")
    return 0
