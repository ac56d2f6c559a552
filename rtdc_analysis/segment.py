"""Camera frames → cell events: threshold, clean the masks, trace contours, measure.

The default pipeline is dcnum's ``thresh`` segmenter, step by step:

1. background correction (:mod:`rtdc_analysis.background`):
   ``image_corr = image − image_bg − bg_off``;
2. threshold: a pixel belongs to a cell where ``image_corr < threshold``
   (−6 grey levels: cells are darker than the channel);
3. drop objects touching the image border (cells cut by the ROI edge);
4. fill holes (bright cell interiors);
5. morphology: dcnum's "closing disk 2" is an *opening* of the mask (erosion,
   then dilation, with a disk of radius 2 px) that removes noise pixels and
   thin spurs; Shape-In closes with a 5 × 5 ellipse instead (preset
   ``"shapein"``);
6. objects with more than ``min_size_px`` (10) pixels are events; several
   per frame are normal;
7. the pixel-centre contour of each event (as dclab/dcnum) and its measures
   from :func:`rtdc_analysis.contour.measure`.

The default adds the outline repair (``fill_outlines``): where the opening
cuts a cell into fragments or trims it (a granular cell whose thin dark rim
surrounds an interior as bright as the background), its closed, hole-filled
outline replaces the pieces. ``split_touching`` cuts touching cells apart
along a watershed of the distance map. The presets ``"shapein"`` and
``"dcevent"`` reproduce the masks those tools stored (``"dcevent"`` replaces
step 2 by a Sobel watershed between seeds, see :class:`SegmentParams`).

Speed comes from treating a whole chunk of frames as **one tall image**: the
frames are stacked with a blank separator row, so each OpenCV call (flood
fill, erosion, dilation, connected components, contour tracing) runs once per
chunk, not once per frame or per cell, and gives exactly the per-frame result.

Robustness: unreadable frames (reader flag), dark or saturated frames (flash
failures), frames in which more than half of the pixels pass the threshold
(corrupt content, illumination jumps), repeated frames and empty frames never
stop a run; each kind is counted in :attr:`SegmentResult.report` and skipped.
Debris below ``min_area_um`` (2 µm²) is dropped and counted. Cells cut by the
border are removed and the frames where that happened are counted.

Units: grey levels for thresholds, px for kernel sizes and pixel counts, µm
and µm² for the measures, seconds for ``time``.
"""
from __future__ import annotations

import dataclasses
import json
import time as _time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from rtdc_analysis.errors import InputError

__all__ = [
    "SegmentParams",
    "PRESETS",
    "SegmentResult",
    "segment_frames",
    "segment_stack",
    "disk_kernel",
    "ellipse_kernel",
]


@dataclass(frozen=True)
class SegmentParams:
    """Parameters of the threshold segmentation (recorded in the output metadata).

    threshold
        Grey levels: pixels with ``image − background − bg_off < threshold``
        are cell pixels (dcnum and Shape-In: −6).
    clear_border
        Drop objects touching the image border (cut cells).
    fill_holes
        Fill background regions enclosed by a cell.
    morphology, kernel_radius_px, kernel_shape
        ``"open"`` (erode, then dilate: dcnum's ``closing_disk``), ``"close"``
        (dilate, then erode: Shape-In) or ``"none"``; structuring element of
        radius ``kernel_radius_px`` [px], ``"disk"`` (skimage's disk, dcnum)
        or ``"ellipse"`` (OpenCV's ellipse, Shape-In).
    min_size_px
        Objects need more than this many pixels (dcnum: 10).
    min_area_um
        Events with ``area_um`` [µm²] below this are debris: dropped and
        counted (2 µm²; 0 keeps everything, as dcnum).
    max_foreground_fraction
        A frame in which more than this fraction of pixels passes the
        threshold is not a cell image (corrupt data, illumination jump): it
        is skipped and counted.
    dark_fraction, saturated_fraction, corrupt_level
        Flash failures: a frame whose mean is below ``dark_fraction`` × the
        background mean is dark; one with more than ``saturated_fraction`` of
        its pixels at 255 is saturated. A frame whose median pixel differs
        from the background by more than ``corrupt_level`` grey levels is
        corrupt (garbage decoded from a damaged file). All are skipped and
        counted.
    skip_duplicates
        Skip a frame that repeats the previous one (same camera frame number
        and identical pixels: .rtdc files store one image per event, so two
        cells in one frame give two identical images).
    segmenter, watershed_bg_level
        ``"thresh"``: the pixels below ``threshold`` (dcnum, Shape-In).
        ``"watershed"`` (dcevent, older CytoShot files): a watershed of the
        Sobel gradient of the corrected image between cell seeds (below
        ``threshold``) and background seeds (within ±``watershed_bg_level``
        grey levels of the background); it grows faint rims onto the seeds.
    min_polygon_area_px
        Objects need a pixel-centre polygon area above this [px²] (Shape-In's
        "bin area min"; 0: no gate).
    fill_outlines, outline_radius_px, outline_loss
        Repair cells that the noise-removing opening cuts into fragments or
        trims (granular cells with a thin dark rim and a background-bright
        interior): the thresholded mask is also closed with an elliptic
        kernel of radius ``outline_radius_px`` [px], hole-filled and opened
        like the rest; where such an outline has lost more than
        ``outline_loss`` of its area in the ordinary mask, the outline
        replaces what lies inside it (its fragments become one event), if
        something of it was left or it is a ring (hole filling made more than
        30 % of it).
        Counted as ``outlines_filled`` (``fragments_merged``: those made of
        several objects).
    background_offset, background_exclude_cells
        For backgrounds computed from the frames (not stored ones): follow
        the frame brightness (``bg_off``; ``None``: the model's default) and
        take each pixel's median only over the frames where no cell covers
        it. Shape-In subtracts no brightness offset; its own background has
        no cells in it, unlike a median of a few event images.
    split_touching, split_neck_ratio, split_min_radius_px
        Split touching cells by a watershed of the distance transform where
        the neck between two parts is narrower than ``split_neck_ratio`` times
        the object's largest inscribed radius (0.7: two equal discs whose
        centres are more than ~1.5 radii apart) and the smaller part reaches
        past that too; parts need an inscribed radius above
        ``split_min_radius_px`` [px]. Counted as ``touching_split``.
    """

    threshold: float = -6.0
    clear_border: bool = True
    fill_holes: bool = True
    morphology: str = "open"
    kernel_radius_px: int = 2
    kernel_shape: str = "disk"
    min_size_px: int = 10
    min_area_um: float = 2.0
    max_foreground_fraction: float = 0.5
    dark_fraction: float = 0.3
    saturated_fraction: float = 0.2
    corrupt_level: float = 25.0
    skip_duplicates: bool = True
    segmenter: str = "thresh"
    watershed_bg_level: float = 3.0
    min_polygon_area_px: float = 0.0
    fill_outlines: bool = False
    outline_radius_px: int = 2
    outline_loss: float = 0.1
    background_offset: bool | None = None
    background_exclude_cells: bool = False
    split_touching: bool = False
    split_neck_ratio: float = 0.7
    split_min_radius_px: float = 3.0

    def __post_init__(self):
        if not np.isfinite(self.threshold) or self.threshold >= 0:
            raise InputError(f"threshold must be negative (cells are darker than the "
                             f"background), got {self.threshold}")
        if self.morphology not in ("open", "close", "none"):
            raise InputError(f"morphology must be 'open', 'close' or 'none', got "
                             f"{self.morphology!r}")
        if self.kernel_shape not in ("disk", "ellipse"):
            raise InputError(f"kernel_shape must be 'disk' or 'ellipse', got {self.kernel_shape!r}")
        if self.kernel_radius_px < 0 or self.min_size_px < 0 or self.min_area_um < 0:
            raise InputError("kernel_radius_px, min_size_px and min_area_um must be >= 0")
        if not 0 < self.max_foreground_fraction <= 1:
            raise InputError("max_foreground_fraction must lie in (0, 1]")
        if self.segmenter not in ("thresh", "watershed"):
            raise InputError(f"segmenter must be 'thresh' or 'watershed', got {self.segmenter!r}")
        if self.watershed_bg_level <= 0 or self.watershed_bg_level >= -self.threshold:
            raise InputError("watershed_bg_level must lie in (0, -threshold)")
        if self.outline_radius_px < 1 or not 0 < self.outline_loss < 1:
            raise InputError("outline_radius_px must be >= 1 and outline_loss in (0, 1)")
        if not 0 < self.split_neck_ratio < 1 or self.split_min_radius_px <= 0:
            raise InputError("split_neck_ratio must lie in (0, 1) and split_min_radius_px > 0")
        if self.min_polygon_area_px < 0:
            raise InputError("min_polygon_area_px must be >= 0")

    def describe(self) -> dict:
        return dataclasses.asdict(self)

    def replace(self, **changes) -> "SegmentParams":
        return dataclasses.replace(self, **changes)


#: named parameter sets: ``"default"`` = dcnum's thresh segmenter + the debris gate +
#: outline repair of fragmented cells, ``"dcnum"`` = exactly dcnum (no debris gate),
#: ``"shapein"`` = Shape-In's online segmentation (closing with a 5 × 5 ellipse, polygon
#: area > 10 px²), ``"dcevent"`` = dcevent's watershed segmenter (Sobel watershed
#: between seeds, closing with a disk of radius 5), as in CytoShot files of 2023
PRESETS = {
    "default": SegmentParams(fill_outlines=True),
    "dcnum": SegmentParams(min_area_um=0.0),
    "shapein": SegmentParams(morphology="close", kernel_shape="ellipse", min_area_um=0.0,
                             min_polygon_area_px=10.0, background_offset=False,
                             background_exclude_cells=True),
    "dcevent": SegmentParams(segmenter="watershed", morphology="close", kernel_radius_px=5,
                             min_area_um=0.0),
}


def disk_kernel(radius_px: int) -> np.ndarray:
    """Structuring element of the pixels with x² + y² ≤ r² (skimage's ``disk``)."""
    r = int(radius_px)
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    return (x * x + y * y <= r * r).astype(np.uint8)


def ellipse_kernel(radius_px: int) -> np.ndarray:
    """OpenCV's elliptic structuring element of size (2r + 1) × (2r + 1)."""
    import cv2

    size = 2 * int(radius_px) + 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


# ----------------------------------------------------------------------------
# one chunk of frames
# ----------------------------------------------------------------------------
COUNTERS = (
    "frames", "frames_unreadable", "frames_dark", "frames_saturated",
    "frames_corrupt", "frames_too_much_foreground", "frames_duplicate", "frames_segmented",
    "frames_empty",
    "frames_with_border_cut", "objects_too_small", "debris_dropped", "contour_errors",
    "suspect_merged", "outlines_filled", "fragments_merged", "touching_split", "events",
)


@dataclass
class ChunkResult:
    """Events of one chunk, before concatenation."""

    events: pd.DataFrame
    points: np.ndarray  # (M, 2) int32 contour points, frame coordinates (x=col, y=row)
    offsets: np.ndarray  # (n + 1,) int64
    masks: np.ndarray | None
    counts: dict
    frame_flags: dict  # reason -> frame indices (absolute)


class _TallImage:
    """A chunk of frames stacked into one image with separator rows and side columns.

    Layout: ``sep`` blank rows, frame 0, ``sep`` rows, frame 1, …, ``sep`` rows;
    one blank column on each side. The separators and side columns (the
    "ladder") form one connected frame around every image, so one flood fill
    from the corner reaches every frame border at once.
    """

    def __init__(self, n: int, h: int, w: int, sep: int):
        self.n, self.h, self.w, self.sep = n, h, w, sep
        self.stride = h + sep
        self.buf = np.zeros((n * self.stride + sep, w + 2), np.uint8)
        self.frames = self.buf[sep:].reshape(n, self.stride, w + 2)[:, :h, 1:w + 1]
        # the ladder as row/column slices keeps resets cheap
        self._sep_rows = self.buf[sep:].reshape(n, self.stride, w + 2)[:, h:, :]

    def set_ladder(self, value: int) -> None:
        self.buf[:self.sep, :] = value
        self._sep_rows[...] = value
        self.buf[:, 0] = value
        self.buf[:, -1] = value

    def counts(self, buf: np.ndarray | None = None) -> np.ndarray:
        """Set pixels per frame of ``buf`` (default: this image; the ladder must be 0)."""
        import cv2

        buf = self.buf if buf is None else buf
        blocks = buf[self.sep:].reshape(self.n, self.stride, self.w + 2)
        # OpenCV's popcount beats a numpy reduction over uint8 by ~4×
        return np.fromiter((cv2.countNonZero(b) for b in blocks), np.int64, self.n)

    def frames_of(self, buf: np.ndarray) -> np.ndarray:
        """The (n, H, W) frame view of another buffer of this layout."""
        return buf[self.sep:].reshape(self.n, self.stride, self.w + 2)[:, :self.h, 1:self.w + 1]

    def frame_and_row(self, y: np.ndarray):
        yy = y - self.sep
        return yy // self.stride, yy % self.stride


def _threshold(frames: np.ndarray, bgc, threshold: float, out: np.ndarray) -> None:
    """``out = frames − bg − bg_off < threshold`` without a float image.

    For integer grey values, a − off < t ⇔ a < ⌈t + off⌉, so each frame is
    compared with its background plus one integer per frame.
    """
    shift = np.ceil(threshold + bgc.bg_off).astype(np.int16)
    images16 = bgc.images.astype(np.int16)
    n = len(frames)
    which = bgc.which
    if len(images16) == n and np.array_equal(which, np.arange(n)):
        np.less(frames, images16 + shift[:, None, None], out=out)
        return
    # few background images (sparse median): runs of frames share one image
    change = np.flatnonzero(np.diff(which)) + 1
    bounds = np.concatenate([[0], change, [n]])
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        np.less(frames[lo:hi], images16[which[lo]][None] + shift[lo:hi, None, None],
                out=out[lo:hi])


def _frame_checks(frames, bgc, params: SegmentParams):
    """Dark, saturated and corrupt frames, from a 4× subsampled view.

    Dark and saturated: flash failures. Corrupt: the median pixel departs from
    the background by more than ``corrupt_level`` grey levels — cells cover
    far less than half of a real frame, so its median deviation is the noise
    (~2 grey levels); garbage from a damaged file is not.
    """
    n = len(frames)
    sub = np.ascontiguousarray(frames[:, ::4, ::4]).reshape(n, -1)
    bg_sub = np.ascontiguousarray(bgc.images[:, ::4, ::4]).reshape(len(bgc.images), -1)
    mean = sub.mean(axis=1, dtype=np.float64)
    bg_mean = bg_sub.mean(axis=1, dtype=np.float64)[bgc.which]
    dark = mean < params.dark_fraction * bg_mean
    saturated = (np.count_nonzero(sub == 255, axis=1) > params.saturated_fraction
                 * sub.shape[1]) & ~dark
    # the median of |frame − background| over every other sub-sampled pixel
    dev = np.abs(sub[:, ::2].astype(np.int16) - bg_sub[bgc.which][:, ::2]
                 - np.round(bgc.bg_off).astype(np.int16)[:, None])
    kth = dev.shape[1] // 2
    corrupt = (np.partition(dev, kth, axis=1)[:, kth] > params.corrupt_level) & ~dark & ~saturated
    return dark, saturated, corrupt


def segment_frames(frames: np.ndarray, bgc, params: SegmentParams, pixel_size_um: float, *,
                   bad: np.ndarray | None = None, duplicate: np.ndarray | None = None,
                   start: int = 0, keep_masks: bool = False, columns: str = "all",
                   brightness: bool = False) -> ChunkResult:
    """Segment one chunk of frames (n, H, W) uint8 with its :class:`BackgroundChunk`.

    ``bad`` and ``duplicate`` flag frames to skip (from the reader and the
    frame numbers); ``start`` is the index of the first frame in the stack.
    Returns the events (one row per cell: ``frame_index`` in the stack, the
    object index within its frame, pixel count, ``bg_off`` and the contour
    measures), their packed contours, optional masks and the counters.
    """
    import cv2

    from rtdc_analysis import contour as contour_mod

    frames = np.asarray(frames)
    n, h, w = frames.shape
    radius = int(params.kernel_radius_px) if params.morphology != "none" else 0
    sep = max(1, radius, params.outline_radius_px if params.fill_outlines else 0)
    per_part = (_MAX_TALL_ROWS - sep) // (h + sep)
    if per_part < 1:
        raise InputError(f"frames of {h} rows are too tall for the segmentation buffer")
    if n > per_part:
        # OpenCV's flood fill stops at row 65536: segment taller chunks in parts
        parts = []
        for lo in range(0, n, per_part):
            hi = min(lo + per_part, n)
            sub = _BackgroundSlice(bgc, lo, hi)
            parts.append(segment_frames(
                frames[lo:hi], sub, params, pixel_size_um,
                bad=None if bad is None else bad[lo:hi],
                duplicate=None if duplicate is None else duplicate[lo:hi], start=start + lo,
                keep_masks=keep_masks, columns=columns, brightness=brightness))
        return _merge_chunks(parts)
    counts = dict.fromkeys(COUNTERS, 0)
    counts["frames"] = n
    flags = {}
    skip = np.zeros(n, bool)
    if bad is not None:
        skip |= bad
        counts["frames_unreadable"] = int(bad.sum())
        flags["unreadable"] = start + np.flatnonzero(bad)
    if duplicate is not None:
        dup = duplicate & ~skip
        skip |= dup
        counts["frames_duplicate"] = int(dup.sum())
    dark, saturated, corrupt = _frame_checks(frames, bgc, params)
    dark &= ~skip
    saturated &= ~skip
    corrupt &= ~skip
    skip |= dark | saturated | corrupt
    counts["frames_dark"] = int(dark.sum())
    counts["frames_saturated"] = int(saturated.sum())
    counts["frames_corrupt"] = int(corrupt.sum())
    flags["dark"] = start + np.flatnonzero(dark)
    flags["saturated"] = start + np.flatnonzero(saturated)
    flags["corrupt"] = start + np.flatnonzero(corrupt)

    tall = _TallImage(n, h, w, sep=sep)
    mask = tall.frames
    _threshold(frames, bgc, params.threshold, mask.view(bool))
    fg_fraction = tall.counts() / float(h * w)
    too_much = (fg_fraction > params.max_foreground_fraction) & ~skip
    counts["frames_too_much_foreground"] = int(too_much.sum())
    flags["too_much_foreground"] = start + np.flatnonzero(too_much)
    skip |= too_much
    mask[skip] = 0
    buf = tall.buf
    if params.segmenter == "watershed":
        _watershed_from_seeds(frames, bgc, params, mask, skip)

    if params.clear_border:
        before = tall.counts()
        tall.set_ladder(1)
        # the ladder touches every frame border: one 8-connected fill removes cut objects
        cv2.floodFill(buf, None, (0, 0), 0, 0, 0, 8)
        removed = before - tall.counts()
        counts["frames_with_border_cut"] = int((removed > params.min_size_px).sum())
    tall.set_ladder(0)
    raw = buf.copy() if params.fill_outlines else None
    _clean(tall, params, params.morphology, radius, params.kernel_shape)
    if params.fill_outlines:
        _repair_outlines(tall, raw, params, radius, counts)
    if params.split_touching:
        _split_touching(tall, params, counts)

    conts, _ = cv2.findContours(buf, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if conts:
        lens = np.fromiter((len(c) for c in conts), np.int64, len(conts))
        pts = np.concatenate(conts).reshape(-1, 2)
    else:
        lens = np.zeros(0, np.int64)
        pts = np.zeros((0, 2), np.int32)
    c_off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    # OpenCV starts each outer contour at the object's first pixel in raster order, so
    # sorting by it gives dcnum's label order (frame by frame, top to bottom)
    first = pts[c_off[:-1]].astype(np.int64)
    order = np.argsort(first[:, 1] * (w + 2) + first[:, 0], kind="stable")
    pixels = _object_pixels(buf, pts, c_off, params.min_size_px)
    big = pixels > params.min_size_px
    if params.min_polygon_area_px > 0:
        big &= _polygon_area(pts, c_off) > params.min_polygon_area_px
    counts["objects_too_small"] = int((~big).sum())
    order = order[big[order]]

    sel_len = lens[order]
    offsets = np.concatenate([[0], np.cumsum(sel_len)]).astype(np.int64)
    if len(order):
        idx = np.concatenate([np.arange(c_off[c], c_off[c + 1]) for c in order])
    else:
        idx = np.zeros(0, np.int64)
    points = pts[idx].astype(np.int32)
    ev_first = first[order]
    ev_frame, _ = tall.frame_and_row(ev_first[:, 1])
    owner = np.repeat(ev_frame, sel_len)
    points[:, 0] -= 1
    points[:, 1] -= (tall.sep + owner * tall.stride).astype(np.int32)

    df = contour_mod.measure((points, offsets), pixel_size_um, columns=columns)
    df.insert(0, "frame_index", (start + ev_frame).astype(np.int64))
    obj = np.zeros(len(ev_frame), np.int64)
    if len(ev_frame):
        # index of each object within its frame, in raster order (as dcnum)
        new_frame = np.r_[True, ev_frame[1:] != ev_frame[:-1]]
        group_start = np.maximum.accumulate(np.where(new_frame, np.arange(len(ev_frame)), 0))
        obj = np.arange(len(ev_frame)) - group_start
    df.insert(1, "object_index", obj)
    df["bg_off"] = bgc.bg_off[ev_frame] if len(ev_frame) else np.zeros(0)

    masks = None
    if keep_masks or brightness:
        _, labels = cv2.connectedComponents(buf, connectivity=8, ltype=cv2.CV_32S)
        ev_lab = labels[ev_first[:, 1], ev_first[:, 0]]
        lab_frames = labels[tall.sep:].reshape(n, tall.stride, w + 2)[:, :h, 1:w + 1]
        if brightness:
            _brightness(df, frames, bgc, lab_frames, ev_frame, ev_lab)
        if keep_masks:
            masks = lab_frames[ev_frame] == ev_lab[:, None, None]

    valid = df["error"].to_numpy() == ""
    counts["contour_errors"] = int((~valid).sum())
    debris = valid & (df["area_um"].to_numpy() < params.min_area_um) if "area_um" in df else \
        valid & (df["area_um_raw"].to_numpy() < params.min_area_um)
    counts["debris_dropped"] = int(debris.sum())
    keep_ev = ~debris
    if "area_ratio" in df:
        counts["suspect_merged"] = int((df["area_ratio"].to_numpy()[keep_ev] > 1.1).sum())
    if not keep_ev.all():
        df, points, offsets, masks = _select(df, points, offsets, masks, keep_ev)
    counts["events"] = len(df)
    segmented = ~skip
    with_events = np.zeros(n, bool)
    with_events[df["frame_index"].to_numpy() - start] = True
    counts["frames_segmented"] = int(segmented.sum())
    counts["frames_empty"] = int((segmented & ~with_events).sum())
    return ChunkResult(df, points, offsets, masks, counts, flags)


#: rows of one tall image; cv2.floodFill does not reach beyond row 65536
_MAX_TALL_ROWS = 65_000


class _BackgroundSlice:
    """Frames lo:hi of a :class:`~rtdc_analysis.background.BackgroundChunk`."""

    def __init__(self, bgc, lo, hi):
        self.images = bgc.images
        self.which = bgc.which[lo:hi]
        self.bg_off = bgc.bg_off[lo:hi]


def _merge_chunks(parts: list) -> ChunkResult:
    counts = dict.fromkeys(COUNTERS, 0)
    flags: dict[str, list] = {}
    for r in parts:
        for k, v in r.counts.items():
            counts[k] += v
        for k, v in r.frame_flags.items():
            flags.setdefault(k, []).extend(np.asarray(v).tolist())
    base = np.cumsum([0] + [len(r.points) for r in parts])
    offsets = np.concatenate([[0]] + [r.offsets[1:] + b for r, b in zip(parts, base)])
    masks = None
    if parts and parts[0].masks is not None:
        masks = np.concatenate([r.masks for r in parts])
    return ChunkResult(pd.concat([r.events for r in parts], ignore_index=True),
                       np.concatenate([r.points for r in parts]), offsets.astype(np.int64),
                       masks, counts, {k: np.asarray(v) for k, v in flags.items()})


def _polygon_area(pts: np.ndarray, c_off: np.ndarray) -> np.ndarray:
    """Shoelace area of each packed contour [px²]."""
    n = len(c_off) - 1
    if n == 0:
        return np.zeros(0)
    x = pts[:, 0].astype(np.float64)
    y = pts[:, 1].astype(np.float64)
    nxt = np.arange(1, len(pts) + 1)
    nxt[c_off[1:] - 1] = c_off[:-1]
    cross = x * y[nxt] - x[nxt] * y
    return 0.5 * np.abs(np.add.reduceat(cross, c_off[:-1]))


#: above this many small-object candidates per chunk, label the whole chunk at once
_MAX_FLOOD_COUNTS = 256


def _object_pixels(buf: np.ndarray, pts, c_off, min_size_px: int) -> np.ndarray:
    """Pixel count of each object where the size gate needs it, else a lower bound.

    A pixel-centre polygon lies inside its pixels, so an object whose polygon
    area exceeds ``min_size_px`` has more pixels than that; only the few
    smaller ones are counted exactly (flood fill of the object, or one
    connected-component labelling when there are many).
    """
    import cv2

    area = _polygon_area(pts, c_off)
    count = area.copy()
    small = np.flatnonzero(area <= min_size_px)
    if small.size == 0:
        return count
    first = pts[c_off[:-1]]
    if small.size > _MAX_FLOOD_COUNTS:
        _, labels = cv2.connectedComponents(buf, connectivity=8, ltype=cv2.CV_32S)
        sizes = np.bincount(labels.ravel())
        count[small] = sizes[labels[first[small, 1], first[small, 0]]]
        return count
    for c in small:
        seg = pts[c_off[c]:c_off[c + 1]]
        x0, y0 = seg.min(axis=0) - 1
        x1, y1 = seg.max(axis=0) + 2
        crop = buf[max(y0, 0):y1, max(x0, 0):x1].copy()
        seed = (int(first[c, 0] - max(x0, 0)), int(first[c, 1] - max(y0, 0)))
        count[c] = cv2.floodFill(crop, None, seed, 2, 0, 0, 8)[0]
    return count


def _fill_holes(tall: _TallImage) -> None:
    """Fill enclosed background: flood the outside from the ladder, invert."""
    import cv2

    buf = tall.buf
    tall.set_ladder(0)
    cv2.floodFill(buf, None, (0, 0), 2, 0, 0, 4)
    # 2 = reachable background; everything else is a cell or a hole in one
    np.not_equal(buf, 2, out=buf.view(bool))


def _morph(tall: _TallImage, kernel: np.ndarray, operation: str) -> None:
    """Opening or closing of every frame of a tall image, with per-frame OpenCV semantics.

    Outside the frame counts as set for erosion and as unset for dilation.
    """
    import cv2

    buf = tall.buf
    if operation == "open":
        tall.set_ladder(1)
        buf[...] = cv2.erode(buf, kernel)
        tall.set_ladder(0)
        buf[...] = cv2.dilate(buf, kernel)
    else:
        tall.set_ladder(0)
        buf[...] = cv2.dilate(buf, kernel)
        tall.set_ladder(1)
        buf[...] = cv2.erode(buf, kernel)
    tall.set_ladder(0)


def _clean(tall: _TallImage, params: SegmentParams, morphology: str, radius: int,
           shape: str) -> None:
    """Fill holes, open or close, and fill the holes a closing made."""
    if params.fill_holes:
        _fill_holes(tall)
    if radius and morphology != "none":
        kernel = disk_kernel(radius) if shape == "disk" else ellipse_kernel(radius)
        _morph(tall, kernel, morphology)
        if morphology == "close" and params.fill_holes:
            _fill_holes(tall)


def _sobel_magnitude(img: np.ndarray) -> np.ndarray:
    """Sobel gradient magnitude of every frame of (n, H, W) (skimage's ``sobel`` per frame)."""
    from scipy import ndimage

    smooth = np.array([1.0, 2.0, 1.0]) / 4.0
    edge = np.array([1.0, 0.0, -1.0])
    gy = ndimage.correlate1d(ndimage.correlate1d(img, edge, axis=1, mode="reflect"),
                             smooth, axis=2, mode="reflect")
    gx = ndimage.correlate1d(ndimage.correlate1d(img, smooth, axis=1, mode="reflect"),
                             edge, axis=2, mode="reflect")
    return np.sqrt((gx * gx + gy * gy) / 2.0)


def _watershed_from_seeds(frames, bgc, params: SegmentParams, mask: np.ndarray,
                          skip: np.ndarray) -> None:
    """dcevent's watershed: flood the Sobel gradient from cell and background seeds.

    Cell seeds: ``image − background − bg_off < threshold``; background seeds:
    within ±``watershed_bg_level`` of the background. Writes the cell basins
    into ``mask`` (frames flagged in ``skip`` stay empty).
    """
    from skimage.segmentation import watershed

    todo = np.flatnonzero(~skip & mask.reshape(len(mask), -1).any(axis=1))
    if todo.size == 0:
        return
    corr = (frames[todo].astype(np.float64) - bgc.images[bgc.which[todo]]
            - bgc.bg_off[todo, None, None])
    seeds = np.zeros(corr.shape, np.int32)
    seeds[np.abs(corr) < params.watershed_bg_level] = 1
    seeds[corr < params.threshold] = 2
    # 4-connected within each frame, never across frames
    conn = np.zeros((3, 3, 3), bool)
    conn[1, 1, :] = conn[1, :, 1] = True
    basins = watershed(_sobel_magnitude(corr), seeds, connectivity=conn)
    mask[todo] = basins == 2


#: an outline whose hole filling added more than this fraction is a ring (a cell)
_RING_INTERIOR = 0.3


def _repair_outlines(tall: _TallImage, raw: np.ndarray, params: SegmentParams, radius: int,
                     counts: dict) -> None:
    """Replace fragments and trimmed cells by their closed, hole-filled outline.

    ``raw``: the thresholded buffer before cleaning. See :class:`SegmentParams`
    (``fill_outlines``).
    """
    import cv2

    outline = _TallImage(tall.n, tall.h, tall.w, tall.sep)
    obuf = outline.buf
    obuf[...] = raw
    _morph(outline, ellipse_kernel(params.outline_radius_px), "close")
    closed = obuf.copy()
    _fill_holes(outline)
    if radius and params.morphology != "none":
        kernel = (disk_kernel(radius) if params.kernel_shape == "disk"
                  else ellipse_kernel(radius))
        _morph(outline, kernel, params.morphology)
        if params.morphology == "close":
            _fill_holes(outline)
    diff = cv2.subtract(obuf, tall.buf)
    # only frames where the outline holds more than a smallest object beyond the mask
    sel = np.flatnonzero(tall.counts(diff) > params.min_size_px)
    if sel.size == 0:
        return
    sub = _TallImage(len(sel), tall.h, tall.w, tall.sep)
    sub.frames[...] = outline.frames[sel]
    obuf = sub.buf
    kept_buf = np.zeros_like(obuf)
    sub.frames_of(kept_buf)[...] = tall.frames[sel]
    closed_buf = np.zeros_like(obuf)
    sub.frames_of(closed_buf)[...] = outline.frames_of(closed)[sel]
    lost = _nonzero_yx(cv2.subtract(obuf, kept_buf))
    if lost is None:
        return
    n_out, lab = cv2.connectedComponents(obuf, connectivity=8, ltype=cv2.CV_32S)
    loss = np.bincount(lab[lost], minlength=n_out)
    kept = _nonzero_yx(kept_buf)
    area_out = loss + (np.bincount(lab[kept], minlength=n_out) if kept is not None else 0)
    filled = _nonzero_yx(cv2.subtract(obuf, closed_buf))
    interior = (np.bincount(lab[filled], minlength=n_out) if filled is not None
                else np.zeros(n_out, np.int64))
    # a ring: a closed rim around an interior as bright as the background
    ring = interior > _RING_INTERIOR * area_out
    replace = ((loss < area_out) | ring) & (loss > params.outline_loss * area_out)
    replace[0] = False
    if not replace.any():
        return
    counts["outlines_filled"] += int(replace.sum())
    if kept is not None:
        n_obj, obj = cv2.connectedComponents(kept_buf, connectivity=8, ltype=cv2.CV_32S)
        pairs = np.unique(lab[kept].astype(np.int64) * n_obj + obj[kept])
        pieces = np.bincount(pairs // n_obj, minlength=n_out)
        counts["fragments_merged"] += int((replace & (pieces > 1)).sum())
    kept_buf[replace[lab]] = 1
    tall.frames[sel] = sub.frames_of(kept_buf)


def _nonzero_yx(img: np.ndarray):
    """(rows, columns) of the set pixels of a uint8 image, or None (OpenCV: fast when sparse)."""
    import cv2

    pts = cv2.findNonZero(img)
    if pts is None:
        return None
    pts = pts.reshape(-1, 2)
    return pts[:, 1], pts[:, 0]


def _split_touching(tall: _TallImage, params: SegmentParams, counts: dict) -> None:
    """Cut objects made of several cores along the watershed lines of their distance map.

    A core: the pixels farther from the background than ``split_neck_ratio``
    times the object's largest inscribed radius (and than
    ``split_min_radius_px``). Two parts joined by a neck narrower than that
    have one core each; a single cell, however elongated, has one.
    """
    import cv2
    from skimage.segmentation import watershed

    buf = tall.buf
    on = _nonzero_yx(buf)
    if on is None:
        return
    dist = cv2.distanceTransform(buf, cv2.DIST_L2, cv2.DIST_MASK_5)
    n_obj, obj = cv2.connectedComponents(buf, connectivity=8, ltype=cv2.CV_32S)
    peak = np.zeros(n_obj, np.float32)
    np.maximum.at(peak, obj[on], dist[on])
    core = np.zeros(buf.shape, np.uint8)
    core[on] = (dist[on] > params.split_neck_ratio * peak[obj[on]]) \
        & (dist[on] > params.split_min_radius_px)
    n_core, cores = cv2.connectedComponents(core, connectivity=8, ltype=cv2.CV_32S)
    yx = _nonzero_yx(core)
    if yx is None:
        return
    pairs = np.unique(obj[yx].astype(np.int64) * n_core + cores[yx])
    multi = np.bincount(pairs // n_core, minlength=n_obj) > 1
    multi[0] = False
    if not multi.any():
        return
    region = multi[obj]
    basins = watershed(-dist, np.where(region, cores, 0), mask=region)
    # cut the lower label wherever a higher one is an 8-neighbour: the parts separate
    higher = cv2.dilate(basins.astype(np.float32), np.ones((3, 3), np.uint8))
    buf[region & (higher > basins)] = 0
    counts["touching_split"] += int(multi.sum())

def _brightness(df, frames, bgc, lab_frames, ev_frame, ev_lab):
    """Mean and SD of the raw and background-corrected grey values inside each mask."""
    if len(ev_lab) == 0:
        for k in ("bright_avg", "bright_sd", "bright_bc_avg", "bright_bc_sd"):
            df[k] = np.zeros(0)
        return
    lab = lab_frames
    img = frames.astype(np.float64)
    corr = img - bgc.images[bgc.which].astype(np.float64) - bgc.bg_off[:, None, None]
    df["bright_avg"], df["bright_sd"] = _label_mean_sd(img, lab, ev_lab)
    df["bright_bc_avg"], df["bright_bc_sd"] = _label_mean_sd(corr, lab, ev_lab)


def _label_mean_sd(values, labels, index):
    """``scipy.ndimage.mean`` and ``standard_deviation`` by label, with the same sums
    (np.bincount, in the same order), without importing scipy."""
    labels = np.asarray(labels)
    index = np.asarray(index)
    kind = labels.dtype.kind
    castable = (kind == "i" and labels.dtype.itemsize <= 8) or \
        (kind == "u" and labels.dtype.itemsize < 8)
    if not castable or labels.size == 0 or labels.min() < 0 or labels.max() > labels.size \
            or values.shape != labels.shape or index.ndim != 1:
        from scipy import ndimage

        return (ndimage.mean(values, labels, index),
                ndimage.standard_deviation(values, labels, index))
    flat = labels.ravel()
    counts = np.bincount(flat)
    sums = np.bincount(flat, weights=values.ravel())
    with np.errstate(invalid="ignore", divide="ignore"):
        centred = values - (sums / counts)[labels]
    sums_c = np.bincount(flat, weights=(centred * centred).ravel())
    idxs = index.astype(np.int_, copy=True)
    found = (idxs >= 0) & (idxs < counts.size)
    idxs[~found] = 0
    n = counts[idxs]
    n[~found] = 0
    total, total_c = sums[idxs], sums_c[idxs]
    total[~found] = 0
    total_c[~found] = 0
    n = n.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / n, np.sqrt(total_c / n)


def _select(df, points, offsets, masks, keep):
    lens = np.diff(offsets)
    point_keep = np.repeat(keep, lens)
    new_off = np.concatenate([[0], np.cumsum(lens[keep])]).astype(np.int64)
    return (df[keep].reset_index(drop=True), points[point_keep], new_off,
            None if masks is None else masks[keep])


# ----------------------------------------------------------------------------
# whole stacks
# ----------------------------------------------------------------------------
#: pixels per chunk by default: large enough to amortise each OpenCV call,
#: small enough to stay in a few hundred MB including the label image
CHUNK_PIXELS = 20_000_000

@dataclass
class SegmentResult:
    """Events of a whole stack and what happened on the way.

    ``events``: one row per cell — ``frame`` (camera frame number),
    ``frame_index`` (position in the stack), ``time`` [s], ``object_index``,
    ``pos_x``, ``pos_y`` [µm], every contour measure (``area_um``,
    ``deform``, ``inert_ratio_raw``, ``deform_even``, ``deform_odd`` …),
    and ``bg_off`` [grey levels]. ``contours``: packed
    pixel-centre contours ``(points (M, 2) int32 (x=col, y=row), offsets)``,
    event i = ``points[offsets[i]:offsets[i+1]]``. ``masks``: (n, H, W) bool
    when requested. ``report``: counters (frames skipped by reason, debris,
    cut cells, events). ``meta``: ``section:key`` metadata for an .rtdc
    file, with the segmentation parameters under ``user:``.
    """

    events: pd.DataFrame
    contours: tuple
    masks: np.ndarray | None
    report: dict
    meta: dict
    params: SegmentParams
    background: dict
    source: dict
    frame_flags: dict = field(default_factory=dict)
    image_shape: tuple = (0, 0)

    def contour(self, i: int) -> np.ndarray:
        points, offsets = self.contours
        return points[offsets[i]:offsets[i + 1]]

    def summary(self) -> str:
        """The report as short text lines for a log or the terminal."""
        r = self.report
        lines = [
            f"{r['frames']} frames, {r['events']} events "
            f"({r['frames_segmented']} frames segmented, {r['frames_empty']} without a cell)",
        ]
        skipped = {k: r[k] for k in ("frames_unreadable", "frames_dark", "frames_saturated",
                                      "frames_corrupt", "frames_too_much_foreground",
                                      "frames_duplicate") if r[k]}
        if skipped:
            lines.append("skipped frames: " + ", ".join(f"{k[7:].replace('_', ' ')} {v}"
                                                        for k, v in skipped.items()))
        lines.append(f"dropped: {r['debris_dropped']} debris (< {self.params.min_area_um} µm²), "
                     f"{r['objects_too_small']} objects <= {self.params.min_size_px} px, "
                     f"cells cut by the border in {r['frames_with_border_cut']} frames")
        if r["suspect_merged"]:
            lines.append(f"{r['suspect_merged']} events look like touching cells "
                         f"(convex-hull/raw area > 1.1)"
                         + ("" if self.params.split_touching else "; --split-touching splits "
                            "those joined by a narrow neck"))
        if r["outlines_filled"]:
            lines.append(f"{r['outlines_filled']} cells filled from their closed outline "
                         f"({r['fragments_merged']} of them were fragments)")
        if r["touching_split"]:
            lines.append(f"{r['touching_split']} objects split into touching cells")
        if r["contour_errors"]:
            lines.append(f"{r['contour_errors']} contours could not be measured (NaN, reason in "
                         f"'error')")
        if "frames_per_s" in r:
            lines.append(f"{r['frames_per_s']:.0f} frames/s ({r['seconds']:.2f} s)")
        return "\n".join(lines)

    def rtdc_meta(self, *, channel_width_um: float | None = None,
                  flow_rate_ul_s: float | None = None, medium: str | None = None,
                  sample: str | None = None) -> dict:
        """Complete .rtdc metadata: the source's, completed with the set-up given here.

        Channel width [µm], flow rate [µl/s] and medium must come from the
        source file or these arguments (a ValueError names what is missing);
        other required keys the source lacks (date, flash device …) get
        neutral defaults, listed under ``user:metadata filled``.
        """
        from rtdc_analysis.io import REQUIRED_META, make_meta

        meta = dict(self.meta)
        given = {"setup:channel width": channel_width_um, "setup:flow rate": flow_rate_ul_s,
                 "setup:medium": medium}
        for k, v in given.items():
            if v is not None:
                meta[k] = v
        flags = {"setup:channel width": "--channel-width-um", "setup:flow rate": "--flow-rate-ul-s",
                 "setup:medium": "--medium"}
        missing = [k for k in given if k not in meta]
        if missing:
            src = self.source.get("source", "the input")
            raise InputError(f"{src}: does not record " + ", ".join(f"'{k}'" for k in missing)
                             + ", which the output .rtdc file needs: give "
                             + ", ".join(flags[k] for k in missing)
                             + " (channel_width_um, flow_rate_ul_s, medium in Python)")
        h, w = self.image_shape
        defaults = make_meta(pixel_size_um=meta["imaging:pixel size"],
                             frame_rate_hz=meta.get("imaging:frame rate", float("nan")),
                             channel_width_um=meta["setup:channel width"],
                             flow_rate_ul_s=meta["setup:flow rate"],
                             medium=str(meta["setup:medium"]), roi_shape=(h, w),
                             sample=sample or "rtdc-analysis segment")
        filled = [k for k in REQUIRED_META if k not in meta and k != "experiment:event count"]
        for k in filled:
            meta[k] = defaults[k]
        if filled:
            meta["user:metadata filled"] = ", ".join(filled)
        meta.setdefault("setup:software version", defaults["setup:software version"])
        return meta

    def to_rtdc(self, path, *, with_masks: bool = True, with_contours: bool = True,
                overwrite: bool = False, carry_from=None, **setup):
        """Write the events as an .rtdc file with :func:`rtdc_analysis.io.write_rtdc`.

        ``setup``: ``channel_width_um``, ``flow_rate_ul_s``, ``medium``,
        ``sample`` for inputs that do not record them (see :meth:`rtdc_meta`).
        The parameters and the report go to the log ``rtdc-analysis-segment``.
        ``carry_from``: the input .rtdc file, whose metadata, logs and tables
        this output keeps (its events are frames, not these events).
        """
        from rtdc_analysis.io import write_rtdc

        logs = {"rtdc-analysis-segment": json.dumps(
            {"params": self.params.describe(), "background": self.background,
             "source": self.source, "report": _jsonable(self.report),
             "frame_flags": {k: list(map(str, v)) for k, v in self.frame_flags.items()}},
            indent=2).splitlines()}
        return write_rtdc(path, self.events, self.rtdc_meta(**setup),
                          masks=self.masks if with_masks else None,
                          contours=self.contours if with_contours else None, logs=logs,
                          overwrite=overwrite, carry_from=carry_from, carry_events=False)


def _jsonable(d):
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in d.items()}


def _duplicates(frame_number: np.ndarray, frames: np.ndarray, prev_frame, prev_number):
    """Frames repeating the previous one: same camera frame number and identical pixels."""
    n = len(frames)
    dup = np.zeros(n, bool)
    if n == 0:
        return dup
    same = np.zeros(n, bool)
    same[1:] = frame_number[1:] == frame_number[:-1]
    if prev_number is not None:
        same[0] = frame_number[0] == prev_number
    for i in np.flatnonzero(same):
        other = frames[i - 1] if i > 0 else prev_frame
        dup[i] = other is not None and np.array_equal(frames[i], other)
    return dup


def _single_threaded():
    """One thread per worker process: parallelism comes from the processes.

    Returns the previous (OpenCV, contour-kernel) thread counts for
    :func:`_restore_threads`. Measured on 2 cores: chunks run ~10 % faster
    single-threaded than with OpenCV's and the kernels' threads, whose small
    parallel regions cost more than they gain at this grain.
    """
    import cv2

    from rtdc_analysis import _kernels

    before = (cv2.getNumThreads(), _kernels.get_num_threads())
    cv2.setNumThreads(1)
    _kernels.set_num_threads(1)
    return before


def _restore_threads(before):
    import cv2

    from rtdc_analysis import _kernels

    cv2.setNumThreads(before[0])
    _kernels.set_num_threads(before[1])


def _segment_range(stack, background, params, px, start, stop, keep_masks, columns,
                   brightness, single_threaded=False):
    """Worker: read, correct and segment frames start:stop of a stack."""
    if single_threaded:
        _single_threaded()
    stack = stack.clone()  # own file handle: threads never share one
    frames, bad = stack.read(start, stop)
    fn = stack.frame_number
    prev_frame = prev_number = None
    if params.skip_duplicates and start > 0:
        prev_number = fn[start - 1]
        if prev_number == fn[start]:
            prev_frame = stack.read(start - 1, start)[0][0]
    dup = _duplicates(fn[start:stop], frames, prev_frame, prev_number) \
        if params.skip_duplicates else None
    bgc = background.get(start, stop, frames)
    res = segment_frames(frames, bgc, params, px, bad=bad, duplicate=dup, start=start,
                         keep_masks=keep_masks, columns=columns, brightness=brightness)
    res.frame_flags["unreadable_reasons"] = [f"{k}: {v}" for k, v in
                                             sorted(stack.bad_reasons.items())]
    stack.close()
    return res


def segment_stack(source, *, background="auto", params: SegmentParams | str | None = None,
                  pixel_size_um: float | None = None, frame_rate_hz: float | None = None,
                  chunk_size: int | None = None, workers: int = 1,
                  scheduler: str | None = None,
                  keep_masks: bool = False, columns: str = "all", brightness: bool = False,
                  background_kwargs: dict | None = None, progress: bool = False,
                  start: int = 0, stop: int | None = None) -> SegmentResult:
    """Segment every frame of an image stack into cell events.

    Parameters
    ----------
    source
        A path (.rtdc with ``events/image``, multi-page .tif, .avi), a numpy
        array (n, H, W), an :class:`~rtdc_analysis.io.stacks.ImageStack` or a
        :class:`~rtdc_analysis.synth.SyntheticStack`.
    background
        ``"auto"`` (stored ``image_bg`` if present, else sparse median),
        ``"sparsemed"``, ``"rollmed"``, ``"stored"`` or a
        :class:`~rtdc_analysis.background.Background`;
        ``background_kwargs`` go to it (``kernel_size``, ``split_time_s``…).
    params
        :class:`SegmentParams` or a preset name (``"default"``, ``"dcnum"``,
        ``"shapein"``, ``"dcevent"``; see :data:`PRESETS`).
    pixel_size_um, frame_rate_hz
        [µm/px], [Hz]: override or supply what the file stores; the pixel
        size is required.
    chunk_size, workers, scheduler
        Frames per chunk (memory ∝ chunk; default: about 2·10⁷ pixels, i.e.
        1000 frames of 80 × 250 px); ``workers`` > 1 runs the chunks on a
        local dask.distributed cluster of that many processes (start-up takes
        a few seconds: worth it from some 10⁴ frames on);
        ``scheduler="threads"`` uses threads instead, or give a dask
        scheduler address (``"tcp://host:8786"``) for a cluster whose workers
        see the same file path.
    keep_masks, columns, brightness
        Keep one (H, W) mask per event; contour measure set
        (``"all"``/``"dclab"``/``"seed"``); add ``bright_*`` features.
    """
    from rtdc_analysis.background import make_background
    from rtdc_analysis.io.stacks import open_stack

    t0 = _time.perf_counter()
    if params is None:
        params = PRESETS["default"]
    elif isinstance(params, str):
        if params not in PRESETS:
            raise InputError(f"unknown segmentation preset {params!r}; choose from "
                             f"{sorted(PRESETS)}")
        params = PRESETS[params]
    stack = open_stack(source, frame_rate_hz=frame_rate_hz, pixel_size_um=pixel_size_um)
    px = stack.pixel_size_um
    if not px:
        raise InputError("the pixel size is unknown: pass pixel_size_um (µm per pixel, e.g. 0.34)")
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm
    bg = make_background(stack, background, progress=bar,
                         **_background_defaults(stack, background, params, background_kwargs))
    stop = stack.n_frames if stop is None else min(stop, stack.n_frames)
    if chunk_size is None:
        h, w = stack.frame_shape
        # also keep one chunk within one tall image (see _MAX_TALL_ROWS)
        rows = (_MAX_TALL_ROWS - 8) // (h + 8)
        chunk_size = int(max(1, min(1000, rows, CHUNK_PIXELS // max(1, h * w))))
    ranges = [(lo, min(lo + chunk_size, stop)) for lo in range(start, stop, chunk_size)]
    args = (params, px)
    kw = dict(keep_masks=keep_masks, columns=columns, brightness=brightness)

    results = []
    pbar = None
    if progress:
        pbar = bar(total=stop - start, desc="segment", unit="frame")
    if workers <= 1 and scheduler is None:
        threads = _single_threaded()
        try:
            for lo, hi in ranges:
                results.append(_segment_range(stack, bg, *args, lo, hi, **kw))
                if pbar is not None:
                    pbar.update(hi - lo)
        finally:
            _restore_threads(threads)
    else:
        results = _run_dask(stack, bg, args, kw, ranges, workers, scheduler, pbar)
    if pbar is not None:
        pbar.close()
    stack.close()
    return _combine(results, stack, bg, params, px, t0, keep_masks)


def _background_defaults(stack, background, params: SegmentParams, kwargs) -> dict:
    """Background keyword arguments: the caller's, completed from the parameters."""
    kw = dict(kwargs or {})
    if not isinstance(background, str):
        return kw
    method = background
    if method == "auto":
        method = "stored" if stack.has_background else "sparsemed"
    if method in ("sparsemed", "rollmed") and params.background_offset is not None:
        kw.setdefault("offset_correction", params.background_offset)
    if method == "sparsemed" and params.background_exclude_cells:
        kw.setdefault("exclude_cells", True)
    return kw


def _run_dask(stack, bg, args, kw, ranges, workers, scheduler, pbar):
    """Run the chunks on dask.

    ``scheduler``: ``None``/``"processes"`` — a local dask.distributed cluster of
    ``workers`` single-threaded processes (the default for ``workers`` > 1);
    ``"threads"`` — dask's thread pool in this process (no start-up cost, but
    little gain: much of the work holds the GIL); an address
    (``"tcp://host:8786"``) — an existing cluster whose workers see the same
    files. At most two chunks per worker are in flight, so memory stays flat.
    """
    if scheduler in ("threads", "sync", "synchronous"):
        import dask

        tasks = [dask.delayed(_segment_range)(stack, bg, *args, lo, hi, **kw)
                 for lo, hi in ranges]
        results = []
        batch = max(1, 2 * max(1, workers))
        for i in range(0, len(tasks), batch):
            results.extend(dask.compute(*tasks[i:i + batch], scheduler=scheduler,
                                        num_workers=workers))
            if pbar is not None:
                pbar.update(sum(hi - lo for lo, hi in ranges[i:i + batch]))
        return results
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler in (None, "processes"):
        cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1,
                               processes=True, dashboard_address=None, host="127.0.0.1",
                               env={"OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "RTDC_ANALYSIS_NUM_THREADS": "1",
                                    "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"})
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        stack_f, bg_f = client.scatter([stack, bg], broadcast=True)
        n_slots = 2 * max(1, len(client.scheduler_info().get("workers", {})) or workers)
        results = [None] * len(ranges)
        pending = {}
        todo = iter(enumerate(ranges))
        queue = as_completed()

        def submit_next():
            try:
                i, (lo, hi) = next(todo)
            except StopIteration:
                return False
            fut = client.submit(_segment_range, stack_f, bg_f, *args, lo, hi, pure=False,
                                single_threaded=True, **kw)
            pending[fut.key] = i
            queue.add(fut)
            return True

        for _ in range(n_slots):
            if not submit_next():
                break
        for fut in queue:
            i = pending.pop(fut.key)
            results[i] = fut.result()
            if pbar is not None:
                lo, hi = ranges[i]
                pbar.update(hi - lo)
            submit_next()
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _combine(results, stack, bg, params, px, t0, keep_masks) -> SegmentResult:
    counts = dict.fromkeys(COUNTERS, 0)
    flags: dict[str, list] = {}
    frames_list, pts, offs, masks = [], [], [0], []
    base = 0
    for r in results:
        for k, v in r.counts.items():
            counts[k] += v
        for k, v in r.frame_flags.items():
            flags.setdefault(k, []).extend(np.asarray(v).tolist())
        frames_list.append(r.events)
        pts.append(r.points)
        offs.append(r.offsets[1:] + base)
        base += len(r.points)
        if keep_masks and r.masks is not None:
            masks.append(r.masks)
    events = pd.concat(frames_list, ignore_index=True) if frames_list else pd.DataFrame()
    fi = events["frame_index"].to_numpy() if len(events) else np.zeros(0, np.int64)
    events.insert(0, "frame", np.asarray(stack.frame_number)[fi].astype(np.int64))
    events.insert(2, "time", np.asarray(stack.time_s, float)[fi])
    points = np.concatenate(pts) if pts else np.zeros((0, 2), np.int32)
    offsets = np.concatenate([np.asarray(o, np.int64).ravel() for o in offs])
    mask_arr = None
    if keep_masks:
        h, w = stack.frame_shape
        mask_arr = np.concatenate(masks) if masks else np.zeros((0, h, w), bool)
    seconds = _time.perf_counter() - t0
    counts["seconds"] = seconds
    counts["frames_per_s"] = counts["frames"] / seconds if seconds > 0 else float("nan")
    src = stack.describe()
    meta = _metadata(stack, params, bg, px, counts)
    return SegmentResult(events=events, contours=(points, offsets), masks=mask_arr,
                         report=counts, meta=meta, params=params, background=bg.describe(),
                         source=src, frame_flags=flags, image_shape=tuple(stack.frame_shape))


def _metadata(stack, params, bg, px, counts) -> dict:
    """``section:key`` metadata for the output file; our parameters under ``user:``."""
    meta = {k: v for k, v in stack.meta.items()
            if k.split(":")[0] in ("experiment", "imaging", "setup", "fluorescence")}
    h, w = stack.frame_shape
    meta["imaging:pixel size"] = float(px)
    if stack.frame_rate_hz:
        meta["imaging:frame rate"] = float(stack.frame_rate_hz)
    meta["imaging:roi size x"] = int(w)
    meta["imaging:roi size y"] = int(h)
    meta["experiment:event count"] = int(counts["events"])
    p = params.describe()
    for k, v in p.items():
        meta[f"user:segment {k}"] = str(v) if v is None or isinstance(v, bool) else v
    for k, v in bg.describe().items():
        meta[f"user:background {k}"] = v if not isinstance(v, bool) else str(v)
    meta["user:segment source"] = str(stack.path) if stack.path else "array"
    return meta
