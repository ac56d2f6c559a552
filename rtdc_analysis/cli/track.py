"""``rtdc-analysis track``: link the sightings of each cell across frames."""
from __future__ import annotations

import pathlib

HELP = "link the sightings of each cell across frames into tracks (dynamic RT-DC)"

DESCRIPTION = """\
In a long imaged region (dynamic RT-DC) every cell is photographed several
times on its way along the channel. This step finds which events belong to the
same cell and numbers them: every event gets a track_id, its sighting number
(track_index) and its velocity along the channel (velocity_um_s).

How: the typical cell velocity is estimated from the data (or given with
--velocity-m-s); each cell's next position is predicted from its own velocity;
a sighting continues a track only if it is close to the prediction, at the
same height in the channel, and of similar size and shape; the best overall
matching per frame is chosen. A cell may be missed in up to --max-gap-frames
frames without losing its track.

EVENTS is the output of 'rtdc-analysis segment' (.rtdc, .csv or .h5) with
frame, time [s], pos_x, pos_y [µm], area_um and deform.

Writes the events with the track columns (-o, default EVENTS_tracked.<suffix>)
and one row per track (--tracks, default EVENTS_tracks.csv): number of
sightings, first/last frame, velocity [m/s] from a straight-line fit, mean
area and deformation. The tracked events feed 'rtdc-analysis fit'.
"""


def add_arguments(parser) -> None:
    parser.add_argument("events", metavar="EVENTS", help="events table (.rtdc, .csv, .h5)")
    parser.add_argument("-o", "--output", metavar="TRACKED",
                        help="tracked events to write (default: EVENTS_tracked.<suffix>)")
    parser.add_argument("--tracks", metavar="TABLE",
                        help="per-track table (.csv or .h5; default: EVENTS_tracks.csv)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    g = parser.add_argument_group("linking")
    g.add_argument("--velocity-m-s", type=float,
                   help="expected cell velocity along the channel [m/s] (default: estimated)")
    g.add_argument("--frame-rate-hz", type=float,
                   help="frame rate [Hz] if the table has no 'time' column")
    g.add_argument("--max-gap-frames", type=int, default=2,
                   help="frames a cell may be missed without ending its track (default 2)")
    g.add_argument("--sigma-y-um", type=float, default=1.0,
                   help="how far a cell may drift across the channel per frame [µm] "
                   "(1 sigma, default 1)")
    g.add_argument("--sigma-x-um", type=float, default=2.0,
                   help="position uncertainty along the channel [µm] (1 sigma, default 2)")
    g.add_argument("--max-close-gap-frames", type=int, default=40,
                   help="frames over which pieces of one cell's track are joined after it "
                   "was merged with a neighbour or missed (default 40; 0: off)")
    g.add_argument("--quiet", action="store_true",
                   help="no progress bar; print only warnings and errors")


def run(args) -> int:
    from rtdc_analysis.cli import CLIError
    from rtdc_analysis.io import atomic

    src = pathlib.Path(args.events)
    if not src.exists():
        raise CLIError(f"{src}: no such file")
    out = pathlib.Path(args.output) if args.output else src.with_name(
        f"{src.stem}_tracked{src.suffix}")
    tracks_path = pathlib.Path(args.tracks) if args.tracks else src.with_name(
        f"{src.stem}_tracks.csv")
    if out.suffix.lower() == ".rtdc" and src.suffix.lower() != ".rtdc":
        raise CLIError(f"{out}: .rtdc output needs .rtdc input (the metadata); write .csv")
    if atomic._key(out) == atomic._key(tracks_path):
        raise CLIError(f"{out}: given both as the tracked events (-o) and the track table "
                       "(--tracks)")
    with atomic.claim_all([out, tracks_path], overwrite=args.overwrite, inputs=[src]):
        return _track(args, src, out, tracks_path)


def _track(args, src, out, tracks_path) -> int:
    from rtdc_analysis.cli import CLIError, warn_nothing_written
    from rtdc_analysis.errors import InputError
    from rtdc_analysis.io import read_table, write_table
    from rtdc_analysis.track import TrackParams, link, tracks_table, typical_velocity_m_s

    suffix = src.suffix.lower()
    events = read_table(src)
    meta = {}
    if suffix == ".rtdc":
        from rtdc_analysis.io import read_rtdc

        with read_rtdc(src) as f:
            meta = dict(f.meta)
    if len(events) == 0:
        return warn_nothing_written("track", f"{src} holds no events")
    frame_rate = args.frame_rate_hz or meta.get("imaging:frame rate")
    params = TrackParams(max_gap_frames=args.max_gap_frames, sigma_y_um=args.sigma_y_um,
                         sigma_x_um=args.sigma_x_um,
                         max_close_gap_frames=args.max_close_gap_frames)
    try:
        tracked = link(events, params=params, frame_rate_hz=frame_rate,
                       velocity_um_s=None if args.velocity_m_s is None
                       else args.velocity_m_s * 1e6, progress=not args.quiet)
    except InputError as exc:
        raise CLIError(f"{src}: {exc}") from None
    if not tracked.attrs.get("linked", True):
        return warn_nothing_written("track", f"{src}: {tracked.attrs['not_linked_reason']}")
    table = tracks_table(tracked)
    v0 = tracked.attrs.get("velocity_prior_um_s", float("nan"))
    n_multi = int((table["n_events"] >= 2).sum()) if len(table) else 0
    flagged = table.loc[table["flags"] != "", "flags"] if "flags" in table else []
    if not args.quiet:
        print(f"{src.name}: {len(tracked)} events in {len(table)} tracks "
              f"({n_multi} with two or more sightings, {tracked.attrs.get('gaps_closed', 0)} "
              f"gaps closed); typical velocity {typical_velocity_m_s(table):.4f} m/s (median "
              "of the unflagged tracks with three or more sightings)")
    if len(flagged):
        counts = flagged.str.split(";").explode().value_counts()
        print(f"rtdc-analysis track: warning: {len(flagged)} track(s) flagged (column "
              "'flags'): " + ", ".join(f"{k} ({v})" for k, v in counts.items()))
    if out.suffix.lower() == ".rtdc":
        from rtdc_analysis.io import write_rtdc

        meta["user:track velocity prior m/s"] = float(v0 * 1e-6)
        for k, v in params.describe().items():
            meta[f"user:track {k}"] = v
        # images, masks, contours and every feature of the input come along
        write_rtdc(out, tracked, meta, overwrite=args.overwrite, carry_from=src)
    else:
        write_table(out, tracked, overwrite=args.overwrite)
    write_table(tracks_path, table, overwrite=args.overwrite)
    if not args.quiet:
        print(f"wrote {out} and {tracks_path}")
    return 0
