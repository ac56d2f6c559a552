"""Background images for RT-DC frames: sparse and rolling medians, stored ``image_bg``.

The channel background (walls, dust, illumination) is removed before
thresholding: ``image_corr = image − image_bg − bg_off``. Three models, as
dcnum offers them, share one interface (:class:`Background`):

* :class:`SparseMedianBackground` — dcnum's default ``sparsemed``: one
  per-pixel median image over ``kernel_size`` (200) frames every
  ``split_time_s`` (1 s) of data, the 20 % of those images most contaminated
  by cells dropped ("cleansing"), every frame using the median image nearest
  in time, plus a per-frame **brightness offset** ``bg_off`` (the mean of the
  top 20 rows of the frame minus that of its background image) to follow
  illumination flicker.
* :class:`RollingMedianBackground` — dcnum's ``rollmed``: the per-pixel median
  of the ``kernel_size`` (100) frames starting at each frame. Computed exactly
  and incrementally from per-pixel grey-value histograms (uint8 frames have
  256 levels), so each frame costs O(pixels), not O(pixels × kernel).
* :class:`StoredBackground` — the ``events/image_bg`` the camera software
  stored (Shape-In, CytoShot), with the stored ``bg_off`` when present.

``get(start, stop, frames)`` returns a :class:`BackgroundChunk`: a few unique
background images, which one each frame uses, and ``bg_off`` per frame [grey
levels]. Keeping unique images (not one copy per frame) keeps memory flat.
Medians use the order statistic at ``kernel_size // 2`` (the upper median for
even kernels), as dcnum does, so background images stay integer grey levels.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rtdc_analysis.errors import InputError

__all__ = [
    "Background",
    "BackgroundChunk",
    "SparseMedianBackground",
    "RollingMedianBackground",
    "StoredBackground",
    "make_background",
    "median_image",
    "median_without_cells",
    "brightness_offset",
    "OFFSET_ROWS",
]

#: rows at the top of the frame (channel wall, no cells) used for ``bg_off``
OFFSET_ROWS = 20
#: frames a background computed from the frames needs (one frame is its own background)
MIN_FRAMES_COMPUTED = 2


@dataclass
class BackgroundChunk:
    """Backgrounds of frames ``start:stop``.

    ``images`` (m, H, W) uint8 unique background images, ``which`` (n,) the
    image each frame uses, ``bg_off`` (n,) brightness offset [grey levels] to
    add to the background of each frame.
    """

    images: np.ndarray
    which: np.ndarray
    bg_off: np.ndarray

    def per_frame(self) -> np.ndarray:
        """One background image per frame, (n, H, W) uint8 (a copy)."""
        return self.images[self.which]


def median_image(frames: np.ndarray) -> np.ndarray:
    """Per-pixel median of (k, H, W) uint8 frames: the order statistic k // 2."""
    frames = np.asarray(frames)
    k = len(frames)
    if k == 0:
        raise InputError("median of an empty set of frames")
    flat = frames.reshape(k, -1)
    kth = k // 2
    return np.partition(flat, kth, axis=0)[kth].reshape(frames.shape[1:]).astype(np.uint8)


def brightness_offset(frames: np.ndarray, images: np.ndarray, which: np.ndarray,
                      rows: int = OFFSET_ROWS) -> np.ndarray:
    """dcnum's ``bg_off``: mean of the top ``rows`` rows, frame minus background [grey levels]."""
    if len(frames) == 0:
        return np.zeros(0)
    rows = min(rows, frames.shape[1])
    val_frames = frames[:, :rows, :].mean(axis=(1, 2), dtype=np.float64)
    val_bg = images[:, :rows, :].mean(axis=(1, 2), dtype=np.float64)
    return val_frames - val_bg[which]


class Background:
    """Interface of a background model."""

    method = "none"

    def get(self, start: int, stop: int, frames: np.ndarray) -> BackgroundChunk:
        raise NotImplementedError

    def describe(self) -> dict:
        """Method and parameters, for output metadata."""
        return {"method": self.method, **getattr(self, "params", {})}


@dataclass
class SparseMedianBackground(Background):
    """Median images every ``split_time_s`` seconds (dcnum ``sparsemed``).

    Build with :meth:`compute`; ``images`` (m, H, W) uint8, ``frame_to_image``
    (n,) int32 and ``image_mean_top`` (m,) hold the result for the whole stack
    (a few images and one index per frame — small even for long recordings).
    """

    images: np.ndarray
    frame_to_image: np.ndarray
    offset_correction: bool = True
    params: dict = field(default_factory=dict)
    method = "sparsemed"

    @classmethod
    def compute(cls, stack, *, kernel_size: int = 200, split_time_s: float = 1.0,
                thresh_cleansing: float = 0.0, frac_cleansing: float = 0.8,
                offset_correction: bool = True, exclude_cells: bool = False,
                progress=None) -> "SparseMedianBackground":
        """Median backgrounds of an :class:`~rtdc_analysis.io.stacks.ImageStack`.

        ``kernel_size`` frames per median image, one image every
        ``split_time_s`` [s] of recording (time from the stored time stamps or
        the frame rate). Cleansing drops the median images whose channel
        profile stands out (cells in most of the window): with
        ``thresh_cleansing = 0`` a fixed fraction ``1 − frac_cleansing`` is
        dropped; ``frac_cleansing = 1`` disables it. ``exclude_cells``: the
        median of each pixel over the frames where no cell covers it (see
        :func:`median_without_cells`; for stacks of a few event images, where
        cells cover the channel centre in many of them).
        """
        n = stack.n_frames
        if n == 0:
            raise InputError("cannot compute a background of an empty stack")
        if kernel_size < 1 or split_time_s <= 0:
            raise InputError(f"kernel_size must be >= 1 and split_time_s > 0, got "
                             f"{kernel_size}, {split_time_s}")
        if not 0 < frac_cleansing <= 1 or thresh_cleansing < 0:
            raise InputError("frac_cleansing must lie in (0, 1] and thresh_cleansing be >= 0")
        kernel = min(int(kernel_size), n)
        time = np.asarray(stack.time_s, dtype=float)
        if not np.all(np.isfinite(time)):
            raise InputError(
                "the stack has neither time stamps nor a frame rate: pass frame_rate_hz so that "
                "the sparse median background can place one image per split_time_s")
        time = time - time[0]
        duration = time[-1]
        step_times = np.arange(0, duration, split_time_s) if duration > 0 else np.zeros(1)
        if step_times.size == 0:
            step_times = np.zeros(1)
        images = np.zeros((len(step_times),) + tuple(stack.frame_shape), np.uint8)
        it = range(len(step_times))
        if progress is not None:
            it = progress(it, desc="background", unit="image")
        for i in it:
            lo = int(np.argmin(np.abs(time - step_times[i])))
            hi = lo + kernel
            if hi > n:
                hi, lo = n, max(0, n - kernel)
            frames, bad = stack.read(lo, hi)
            if bad.any() and (~bad).sum() >= 1:
                frames = frames[~bad]
            images[i] = median_image(frames)
            if exclude_cells:
                images[i] = median_without_cells(frames, images[i])

        used = _cleanse(images, thresh_cleansing, frac_cleansing)
        kept_times = step_times[used]
        images = images[used]
        # each frame takes the image whose time span [t_i − s/2, t_i + s/2) holds it
        frame_to_image = np.zeros(n, dtype=np.int32)
        idx0 = 0
        for i in range(len(kept_times)):
            idx1 = int(np.argmin(np.abs(time - kept_times[i] - split_time_s / 2)))
            frame_to_image[idx0:idx1] = i
            idx0 = idx1
        frame_to_image[idx0:] = len(kept_times) - 1
        params = {"kernel_size": kernel, "split_time_s": float(split_time_s),
                  "thresh_cleansing": float(thresh_cleansing),
                  "frac_cleansing": float(frac_cleansing),
                  "offset_correction": bool(offset_correction),
                  "exclude_cells": bool(exclude_cells),
                  "n_images": int(len(images)), "n_images_cleansed": int((~used).sum())}
        return cls(images=images, frame_to_image=frame_to_image,
                   offset_correction=offset_correction, params=params)

    def get(self, start, stop, frames):
        which_abs = self.frame_to_image[start:stop]
        uniq, which = np.unique(which_abs, return_inverse=True)
        images = self.images[uniq]
        if self.offset_correction:
            bg_off = brightness_offset(frames, images, which)
        else:
            bg_off = np.zeros(len(which))
        return BackgroundChunk(images, which.astype(np.int64), bg_off)


def median_without_cells(frames: np.ndarray, median: np.ndarray, level: float = 4.0,
                         grow_px: int = 3) -> np.ndarray:
    """Per-pixel median over the frames where the pixel is not part of a cell.

    Cell pixels: darker than ``median`` by more than ``level`` grey levels,
    grown by ``grow_px`` [px] in every frame. Pixels covered in every frame
    keep ``median``.
    """
    from scipy import ndimage

    cell = frames.astype(np.int16) < median.astype(np.int16) - level
    size = (1, 2 * grow_px + 1, 2 * grow_px + 1)
    cell = ndimage.maximum_filter(cell.view(np.uint8), size=size).astype(bool)
    values = np.where(cell, np.float32(np.nan), frames.astype(np.float32))
    covered = cell.all(axis=0)
    values[:, covered] = 0  # no all-NaN slices
    out = np.rint(np.nanmedian(values, axis=0))
    return np.where(covered, median, out).astype(np.uint8)


def _cleanse(images: np.ndarray, thresh_cleansing: float, frac_cleansing: float) -> np.ndarray:
    """Which median images to keep: drop those whose central channel profile is an outlier.

    A median image that still shows cells has a larger peak-to-peak contrast
    along the channel in the channel centre than its neighbours in time; the
    score is that excess over a running median of 10 images.
    """
    m = len(images)
    if frac_cleansing == 1 or m < 2:
        return np.ones(m, bool)
    profile = np.ptp(images, axis=2).astype(float)  # (m, H): contrast along the channel
    profile -= np.median(profile, axis=0, keepdims=True)
    height = profile.shape[1]
    spread = max(20, height // 4)
    centre = slice(max(0, height // 2 - spread), height // 2 + spread)
    score = profile[:, centre].mean(axis=1)
    score = score - _median_filter_1d(score, 10)
    dev = np.abs(score - np.median(score))
    if thresh_cleansing:
        used = dev <= np.var(dev) * 150 / thresh_cleansing
        if used.mean() >= frac_cleansing:
            return used
    return dev <= np.quantile(dev, frac_cleansing)


def _median_filter_1d(x: np.ndarray, size: int) -> np.ndarray:
    """``scipy.ndimage.median_filter(x, size)`` of a 1-D array (mode "reflect"): the
    element of rank size // 2 of the window x[i − size//2 : i + (size − 1)//2 + 1]."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    lo, hi = size // 2, (size - 1) // 2
    # "reflect" (d c b a | a b c d | d c b a), repeated for windows longer than x
    idx = np.arange(-lo, n + hi)
    period = 2 * n
    idx = np.mod(idx, period)
    idx = np.where(idx >= n, period - 1 - idx, idx)
    windows = np.lib.stride_tricks.sliding_window_view(x[idx], size)
    return np.partition(windows, size // 2, axis=1)[:, size // 2]


class RollingMedianBackground(Background):
    """Per-pixel median of the ``kernel_size`` frames starting at each frame.

    Frame i uses frames ``[s, s + kernel_size)`` with ``s = min(i, n −
    kernel_size)`` (the last frames share the final window). The running
    median is kept exactly from per-pixel histograms of the 256 grey levels:
    sliding the window by one frame moves each pixel's median by a few levels
    at most, so the update is a handful of vectorised steps per frame.
    Set ``offset_correction`` to add dcnum's ``bg_off`` as well.
    """

    method = "rollmed"

    def __init__(self, stack, kernel_size: int = 100, offset_correction: bool = False):
        if kernel_size < 1:
            raise InputError(f"kernel_size must be >= 1, got {kernel_size}")
        self.stack = stack
        self.kernel = min(int(kernel_size), stack.n_frames)
        self.offset_correction = offset_correction
        self.params = {"kernel_size": self.kernel, "offset_correction": bool(offset_correction)}

    def get(self, start, stop, frames):
        n = self.stack.n_frames
        k = self.kernel
        first = min(start, n - k)
        last_window = min(stop - 1, n - k)
        # frames first .. last_window + k − 1 cover every window of the chunk
        lo, hi = first, last_window + k
        if lo >= start and hi <= stop:
            window_frames = frames[lo - start:hi - start]
        else:
            window_frames, _ = self.stack.read(lo, hi)
        images = _rolling_median(window_frames, k, last_window - first + 1)
        which = np.minimum(np.arange(start, stop), n - k) - first
        if self.offset_correction:
            bg_off = brightness_offset(frames, images, which)
        else:
            bg_off = np.zeros(len(which))
        return BackgroundChunk(images, which.astype(np.int64), bg_off)


def _rolling_median(frames: np.ndarray, k: int, n_out: int) -> np.ndarray:
    """Medians (order statistic k // 2) of windows frames[j:j+k], j < n_out."""
    n, h, w = frames.shape
    npix = h * w
    flat = frames.reshape(n, npix)
    kth = k // 2
    out = np.empty((n_out, npix), np.uint8)
    # counts laid out grey level-major: neighbouring pixels share levels, so
    # gathers hist[level, pixel] stay in cache
    hist = np.zeros((256, npix), np.int32)
    hflat = hist.reshape(-1)
    pix = np.arange(npix, dtype=np.int64)
    for j in range(k):
        hflat[flat[j].astype(np.int64) * npix + pix] += 1  # one entry per pixel: no repeats
    cum = np.cumsum(hist, axis=0)
    med = np.argmax(cum > kth, axis=0).astype(np.int64)
    below = np.where(med > 0, cum[np.maximum(med - 1, 0), pix], 0).astype(np.int64)
    del cum
    out[0] = med
    for j in range(1, n_out):
        old = flat[j - 1].astype(np.int64)
        new = flat[j + k - 1].astype(np.int64)
        hflat[old * npix + pix] -= 1
        hflat[new * npix + pix] += 1
        below -= old < med
        below += new < med
        # move each median until below <= kth < below + hist[med]
        down = np.flatnonzero(below > kth)
        while down.size:
            med[down] -= 1
            below[down] -= hflat[med[down] * npix + down]
            down = down[below[down] > kth]
        cnt = hflat[med * npix + pix]
        up = np.flatnonzero(below + cnt <= kth)
        while up.size:
            below[up] += cnt[up]
            med[up] += 1
            cnt_up = hflat[med[up] * npix + up]
            keep = below[up] + cnt_up <= kth
            up = up[keep]
            cnt[up] = cnt_up[keep]
        out[j] = med
    return out.reshape(n_out, h, w)


class StoredBackground(Background):
    """The background images stored beside the frames (``events/image_bg``).

    ``offset_correction``: ``"stored"`` uses a stored ``bg_off`` when the file
    has one (dcnum output), ``True`` recomputes it from the frames, ``False``
    uses none.
    """

    method = "stored"

    def __init__(self, stack, offset_correction="stored"):
        if not stack.has_background:
            raise InputError(f"{stack.path or 'the stack'} stores no background images "
                             f"(events/image_bg); use 'sparsemed' or 'rollmed'")
        self.stack = stack
        self.offset_correction = offset_correction
        self.params = {"offset_correction": str(offset_correction)}

    def get(self, start, stop, frames):
        images = np.asarray(self.stack.read_background(start, stop))
        which = np.arange(stop - start)
        bg_off = None
        if self.offset_correction == "stored":
            bg_off = self.stack.stored_bg_off(start, stop)
        elif self.offset_correction:
            bg_off = brightness_offset(frames, images, which)
        if bg_off is None:
            bg_off = np.zeros(stop - start)
        return BackgroundChunk(images, which, np.asarray(bg_off, float))


def make_background(stack, method: str = "auto", progress=None, **kwargs) -> Background:
    """A background model for ``stack``.

    ``method``: ``"auto"`` (stored ``image_bg`` if the file has it, else
    ``"sparsemed"``), ``"sparsemed"``, ``"rollmed"`` or ``"stored"``; extra
    keyword arguments go to the model (``kernel_size``, ``split_time_s``,
    ``offset_correction`` …).
    """
    if isinstance(method, Background):
        return method
    if method == "auto":
        method = "stored" if stack.has_background else "sparsemed"
    if method in ("sparsemed", "rollmed") and stack.n_frames < MIN_FRAMES_COMPUTED:
        raise InputError(
            f"{stack.path or 'the stack'}: has {stack.n_frames} frame(s); a background computed "
            f"from the frames ('{method}') needs at least {MIN_FRAMES_COMPUTED} (with fewer, "
            "the cells are part of their own background and none is found) — give more frames "
            "or a recording with stored background images (--background stored)")
    if method == "sparsemed":
        return SparseMedianBackground.compute(stack, progress=progress, **kwargs)
    if method == "rollmed":
        return RollingMedianBackground(stack, **kwargs)
    if method == "stored":
        return StoredBackground(stack, **kwargs)
    raise InputError(f"unknown background method {method!r}: use 'auto', 'sparsemed', "
                     f"'rollmed' or 'stored'")
