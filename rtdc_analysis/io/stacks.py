"""Streaming readers for camera image stacks: .rtdc ``events/image``, TIFF, AVI.

Every reader gives the same small interface (:class:`ImageStack`) so that the
background and segmentation steps never care where frames come from:

* ``n_frames``, ``frame_shape`` (H, W) [px], ``pixel_size_um`` [µm/px] and
  ``frame_rate_hz`` [Hz] (``None`` when the file does not say),
* ``frame_number`` — the camera frame counter of every frame (the stored
  ``frame`` feature of an .rtdc file, else 0, 1, 2, …) and ``time_s`` [s]
  (stored ``time``, else ``(frame_number − first) / frame_rate_hz``, else NaN),
* ``read(start, stop) -> (frames (n, H, W) uint8, bad (n,) bool)``: a frame
  that cannot be decoded is returned as zeros with ``bad`` set and its reason
  kept in ``bad_reasons`` — one corrupt frame never stops a run,
* ``iter_chunks(chunk_size)``: ``(start, frames, bad)`` chunks, so memory stays
  flat in the length of the stack,
* ``read_background(start, stop)``: a stored ``image_bg`` (.rtdc), else
  ``None``; ``stored_bg_off(start, stop)``: dcnum's stored brightness offset.

Readers are opened lazily and can be pickled by path (for dask workers): each
worker re-opens the file itself, so frames are never shipped between
processes.

Units: pixels for images, µm/px for ``pixel_size_um``, seconds for time.
"""
from __future__ import annotations

import pathlib
import warnings
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from rtdc_analysis.errors import InputError

__all__ = [
    "ImageStack",
    "ArrayStack",
    "RTDCImageStack",
    "TiffStack",
    "VideoStack",
    "open_stack",
    "save_stack",
    "Chunk",
    "FrameScalingWarning",
]


class FrameScalingWarning(UserWarning):
    """Floating-point frames in [0, 1] were scaled by 255 to grey levels."""

RTDC_SUFFIXES = (".rtdc", ".hdf5", ".h5")
TIFF_SUFFIXES = (".tif", ".tiff")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov")


@dataclass
class Chunk:
    """Frames ``start:start + len(frames)`` of a stack and their read status."""

    start: int
    frames: np.ndarray  # (n, H, W) uint8
    bad: np.ndarray  # (n,) bool, True where the frame could not be read

    @property
    def stop(self) -> int:
        return self.start + len(self.frames)


def _float_scale_for(arr: np.ndarray, where: str) -> float:
    """255 for floating-point frames in [0, 1] (normalised images), else 1.

    Readers fix it once per file, from the first frame (or all frames in
    memory), so every chunk is scaled alike; scaling is announced with a
    :class:`FrameScalingWarning`.
    """
    arr = np.asarray(arr)
    if not np.issubdtype(arr.dtype, np.floating) or not arr.size:
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN frames
        lo, hi = np.nanmin(arr), np.nanmax(arr)
    if lo >= 0 and hi <= 1.0:
        warnings.warn(f"{where}: the frames are floating point in [0, 1]; they are scaled by "
                      "255 to grey levels (0–255)", FrameScalingWarning, stacklevel=3)
        return 255.0
    return 1.0


def _to_uint8(frame: np.ndarray, where: str, shift16: int | None = None,
              float_scale: float | None = None, single: bool = False) -> np.ndarray:
    """Camera frames as 8-bit grey: colour averaged, 16-bit shifted down, [0, 1] scaled.

    ``frame`` is a stack (n, H, W) or (n, H, W, 3|4), or with ``single`` one
    frame (H, W) or (H, W, 3|4); a stack of frames 3 or 4 px wide is not
    colour. ``shift16`` is the right shift applied to 16-bit data and
    ``float_scale`` the factor of floating-point data; readers fix them once
    per file (from the first frame) so every chunk is scaled alike.
    """
    arr = np.asarray(frame)
    if arr.ndim == (3 if single else 4) and arr.shape[-1] in (3, 4):
        grey = arr[..., :3].mean(axis=-1)
        arr = grey if arr.dtype.kind == "f" else np.round(grey).astype(arr.dtype)
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.uint16:
        # 10/12/16-bit cameras: keep the top 8 bits of the used range
        if shift16 is None:
            shift16 = _shift_for(arr)
        return np.clip(arr >> shift16, 0, 255).astype(np.uint8)
    if np.issubdtype(arr.dtype, np.floating):
        if float_scale is None:
            float_scale = _float_scale_for(arr, where)
        if float_scale != 1.0:
            arr = arr * float_scale
        if arr.size and (np.nanmin(arr) < 0 or np.nanmax(arr) > 255):
            scaled = (f" after scaling by {float_scale:g} (the first frame lies in [0, 1])"
                      if float_scale != 1.0 else "")
            raise InputError(f"{where}: floating-point frames must lie in [0, 255] grey levels "
                             f"(or all in [0, 1]); got [{np.nanmin(arr):g}, "
                             f"{np.nanmax(arr):g}]{scaled}")
        return np.nan_to_num(np.round(arr), nan=0).astype(np.uint8)
    if np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool:
        if arr.size and (arr.min() < 0 or arr.max() > 255):
            raise InputError(f"{where}: integer frames must lie in [0, 255], "
                             f"got [{arr.min()}, {arr.max()}]")
        return arr.astype(np.uint8)
    raise InputError(f"{where}: unsupported pixel type {arr.dtype}")


def _shift_for(arr: np.ndarray) -> int:
    """Right shift that maps the bit depth used by ``arr`` (≥ 8) onto 8 bits."""
    bits = max(8, int(arr.max()).bit_length()) if arr.size else 8
    return bits - 8


class ImageStack:
    """Common interface of all frame sources (see the module docstring)."""

    path: pathlib.Path | None = None
    n_frames: int = 0
    frame_shape: tuple[int, int] = (0, 0)
    pixel_size_um: float | None = None
    frame_rate_hz: float | None = None
    meta: dict

    def __init__(self):
        self.meta = {}
        self.bad_reasons: dict[int, str] = {}

    # --- frame index and time ----------------------------------------------
    @property
    def frame_number(self) -> np.ndarray:
        """Camera frame counter of every frame (int64)."""
        return np.arange(self.n_frames, dtype=np.int64)

    @property
    def time_s(self) -> np.ndarray:
        """Time of every frame [s] from its frame number and the frame rate (NaN if unknown)."""
        fn = self.frame_number
        if self.frame_rate_hz:
            return (fn - (fn[0] if len(fn) else 0)) / float(self.frame_rate_hz)
        return np.full(self.n_frames, np.nan)

    @property
    def time_source(self) -> str:
        return "frame rate" if self.frame_rate_hz else "unknown"

    # --- frames -------------------------------------------------------------
    def _read(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def read(self, start: int = 0, stop: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Frames ``start:stop`` as (n, H, W) uint8 and a bad-frame flag per frame."""
        stop = self.n_frames if stop is None else min(int(stop), self.n_frames)
        start = max(0, int(start))
        if stop <= start:
            h, w = self.frame_shape
            return np.zeros((0, h, w), np.uint8), np.zeros(0, bool)
        return self._read(start, stop)

    def iter_chunks(self, chunk_size: int = 1000, start: int = 0,
                    stop: int | None = None) -> Iterator[Chunk]:
        """Consecutive chunks of at most ``chunk_size`` frames."""
        if chunk_size < 1:
            raise InputError(f"chunk_size must be >= 1, got {chunk_size}")
        stop = self.n_frames if stop is None else min(stop, self.n_frames)
        for lo in range(start, stop, chunk_size):
            hi = min(lo + chunk_size, stop)
            frames, bad = self.read(lo, hi)
            yield Chunk(lo, frames, bad)

    # --- stored background ---------------------------------------------------
    @property
    def has_background(self) -> bool:
        return False

    def read_background(self, start: int, stop: int) -> np.ndarray | None:
        return None

    def stored_bg_off(self, start: int, stop: int) -> np.ndarray | None:
        return None

    # --- housekeeping --------------------------------------------------------
    def close(self) -> None:
        pass

    def __getstate__(self):
        return self.__dict__.copy()

    def clone(self) -> "ImageStack":
        """The same stack with its own file handle (for a worker thread or process)."""
        new = object.__new__(type(self))
        new.__dict__.update(self.__getstate__())
        new.bad_reasons = {}
        return new

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __len__(self) -> int:
        return self.n_frames

    def describe(self) -> dict:
        """Source description for output metadata and logs."""
        return {
            "source": str(self.path) if self.path else "array",
            "reader": type(self).__name__,
            "n_frames": int(self.n_frames),
            "frame_shape_px": list(self.frame_shape),
            "pixel_size_um": self.pixel_size_um,
            "frame_rate_hz": self.frame_rate_hz,
            "time_source": self.time_source,
        }

    def _mark_bad(self, index: int, reason: str) -> None:
        self.bad_reasons[int(index)] = reason


class ArrayStack(ImageStack):
    """Frames already in memory (a numpy array or a synthetic stack).

    ``bad`` marks frames to be treated as unreadable (for tests of the
    corrupt-frame path); ``background`` is an optional stored ``image_bg``
    (one (H, W) image or one per frame).
    """

    def __init__(self, frames, *, frame_rate_hz: float | None = None,
                 pixel_size_um: float | None = None, frame_number=None, time_s=None,
                 bad=None, background=None, bg_off=None):
        super().__init__()
        arr = np.asarray(frames)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise InputError(f"frames must be (n, H, W), got shape {arr.shape}")
        self._frames = _to_uint8(arr, "frames")
        self.n_frames = len(arr)
        self.frame_shape = tuple(int(s) for s in arr.shape[1:])
        self.frame_rate_hz = float(frame_rate_hz) if frame_rate_hz else None
        self.pixel_size_um = float(pixel_size_um) if pixel_size_um else None
        self._frame_number = None if frame_number is None else np.asarray(frame_number, np.int64)
        self._time = None if time_s is None else np.asarray(time_s, float)
        self._bad = np.zeros(self.n_frames, bool) if bad is None else np.asarray(bad, bool).copy()
        if len(self._bad) != self.n_frames:
            raise InputError("bad must have one flag per frame")
        for i in np.flatnonzero(self._bad):
            self._mark_bad(i, "marked unreadable")
        self._background = None if background is None else _to_uint8(background, "background")
        self._bg_off = None if bg_off is None else np.asarray(bg_off, float)

    @property
    def frame_number(self):
        return super().frame_number if self._frame_number is None else self._frame_number

    @property
    def time_s(self):
        return super().time_s if self._time is None else self._time

    @property
    def time_source(self):
        return "given" if self._time is not None else super().time_source

    def _read(self, start, stop):
        frames = self._frames[start:stop].copy()
        bad = self._bad[start:stop].copy()
        frames[bad] = 0
        return frames, bad

    @property
    def has_background(self):
        return self._background is not None

    def read_background(self, start, stop):
        if self._background is None:
            return None
        if self._background.ndim == 2:
            return np.broadcast_to(self._background, (stop - start,) + self._background.shape)
        return self._background[start:stop]

    def stored_bg_off(self, start, stop):
        return None if self._bg_off is None else self._bg_off[start:stop]


def _attr(value):
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.bytes_):
        return bytes(value).decode("utf-8", "replace")
    if isinstance(value, np.generic):
        return value.item()
    return value


class RTDCImageStack(ImageStack):
    """``events/image`` of an .rtdc (HDF5) file, read in chunks with h5py.

    Uses the stored ``frame`` and ``time`` features for frame numbers and
    times, ``imaging:pixel size`` and ``imaging:frame rate`` from the
    metadata, and exposes a stored ``events/image_bg`` and ``events/bg_off``
    (dcnum's brightness offset). A dcnum-style internal basin
    (``basin_events/image_bg`` with a ``basinmap`` feature) is resolved too.
    """

    def __init__(self, path, *, frame_rate_hz: float | None = None,
                 pixel_size_um: float | None = None):
        super().__init__()
        self.path = pathlib.Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"no such .rtdc file: {self.path}")
        self._h5 = None
        h5 = self._file()
        if "events" not in h5 or "image" not in h5["events"] or \
                not hasattr(h5["events/image"], "ndim"):
            raise InputError(f"{self.path} has no 'events/image' dataset: it holds no camera "
                             f"frames (features only?)")
        ds = h5["events/image"]
        if ds.ndim != 3:
            raise InputError(f"{self.path}: events/image must be (n, H, W), got shape {ds.shape}")
        self.n_frames = int(ds.shape[0])
        self.frame_shape = (int(ds.shape[1]), int(ds.shape[2]))
        from rtdc_analysis.io.rtdc import read_attrs

        self.meta = {k: _attr(v) for k, v in read_attrs(h5, self.path).items()}
        px = pixel_size_um or self.meta.get("imaging:pixel size")
        fr = frame_rate_hz or self.meta.get("imaging:frame rate")
        self.pixel_size_um = float(px) if px else None
        self.frame_rate_hz = float(fr) if fr else None
        ev = h5["events"]
        self._frame_number = (np.asarray(ev["frame"][:]).astype(np.int64)
                              if "frame" in ev and ev["frame"].shape == (self.n_frames,) else None)
        self._time = (np.asarray(ev["time"][:], dtype=float)
                      if "time" in ev and ev["time"].shape == (self.n_frames,) else None)
        self._bg_map = None
        if "image_bg" not in ev and "basin_events" in h5 and "image_bg" in h5["basin_events"]:
            self._bg_map = self._find_basin_map(h5)
        if "image_bg" in ev and tuple(ev["image_bg"].shape[1:]) != self.frame_shape:
            raise InputError(f"{self.path}: events/image_bg is {ev['image_bg'].shape[1:]} px, "
                             f"the images {self.frame_shape} (height, width)")
        self._float_scale = (_float_scale_for(ds[0], str(self.path))
                             if self.n_frames and ds.dtype.kind == "f" else 1.0)

    # h5py handles cannot be pickled: reopen lazily in every process
    def __getstate__(self):
        state = self.__dict__.copy()
        state["_h5"] = None
        return state

    def _file(self):
        if self._h5 is None:
            import h5py
            import hdf5plugin  # noqa: F401  (Zstd filter used by dclab/dcnum)

            try:
                self._h5 = h5py.File(self.path, "r")
            except OSError as exc:
                raise InputError(f"{self.path}: cannot be opened as HDF5 (.rtdc) — truncated "
                                 f"or not an HDF5 file ({exc})") from exc
        return self._h5

    @staticmethod
    def _find_basin_map(h5):
        import json

        for key in h5.get("basins", {}):
            try:
                raw = h5["basins"][key][:]
                text = "\n".join(_attr(x) for x in raw)
                info = json.loads(text)
            except Exception:  # a foreign basin entry we cannot parse
                continue
            if info.get("type") == "internal" and "image_bg" in info.get("features", ["image_bg"]):
                name = info.get("mapping", "same")
                if name != "same" and name in h5["events"]:
                    return np.asarray(h5["events"][name][:], dtype=np.int64)
                if name == "same":
                    return np.arange(h5["basin_events/image_bg"].shape[0])
        return None

    @property
    def frame_number(self):
        return super().frame_number if self._frame_number is None else self._frame_number

    @property
    def time_s(self):
        if self._time is not None:
            return self._time
        return super().time_s

    @property
    def time_source(self):
        return "stored time" if self._time is not None else super().time_source

    def _read(self, start, stop):
        ds = self._file()["events/image"]
        bad = np.zeros(stop - start, bool)
        try:
            frames = np.asarray(ds[start:stop])
        except Exception:  # noqa: BLE001 - h5py raises OSError/RuntimeError/KeyError
            # a damaged HDF5 chunk: fall back to frame-by-frame reading
            frames = np.zeros((stop - start,) + self.frame_shape, np.uint8)
            for i in range(start, stop):
                try:
                    frames[i - start] = ds[i]
                except Exception as exc_i:  # noqa: BLE001
                    bad[i - start] = True
                    self._mark_bad(i, f"unreadable HDF5 data ({type(exc_i).__name__}: {exc_i})")
        return _to_uint8(frames, str(self.path), float_scale=self._float_scale), bad

    @property
    def has_background(self):
        ev = self._file()["events"]
        return "image_bg" in ev or self._bg_map is not None

    def read_background(self, start, stop):
        try:
            return self._read_background(start, stop)
        except InputError:
            raise
        except Exception as exc:  # noqa: BLE001 - damaged data
            raise InputError(f"{self.path}: cannot read the background images {start}–{stop} "
                             f"({type(exc).__name__}: {exc})") from exc

    def _read_background(self, start, stop):
        h5 = self._file()
        if "image_bg" in h5["events"]:
            return _to_uint8(np.asarray(h5["events/image_bg"][start:stop]), str(self.path))
        if self._bg_map is not None:
            idx = self._bg_map[start:stop]
            uniq, inv = np.unique(idx, return_inverse=True)
            imgs = np.asarray(h5["basin_events/image_bg"][uniq.tolist()])
            return _to_uint8(imgs[inv], str(self.path))
        return None

    def stored_bg_off(self, start, stop):
        ev = self._file()["events"]
        if "bg_off" in ev:
            return np.asarray(ev["bg_off"][start:stop], dtype=float)
        return None

    def close(self):
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None


class TiffStack(ImageStack):
    """A multi-page TIFF (one frame per page) read with tifffile.

    The frame rate comes from the argument, else from ImageJ metadata
    (``finterval`` [s] or ``fps``), else it stays unknown.
    """

    def __init__(self, path, *, frame_rate_hz: float | None = None,
                 pixel_size_um: float | None = None):
        super().__init__()
        self.path = pathlib.Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"no such TIFF file: {self.path}")
        self._tif = None
        tif = self._file()
        pages = tif.pages
        self.n_frames = len(pages)
        if self.n_frames == 0:
            raise InputError(f"{self.path} contains no image pages")
        first = pages[0]
        shape = first.shape
        if len(shape) == 3 and shape[-1] in (3, 4):
            shape = shape[:2]
        elif len(shape) == 3:
            # one page holding a whole (n, H, W) volume is not a frame stack
            raise InputError(f"{self.path}: page 0 has shape {first.shape}; expected one 2-D "
                             f"frame per page")
        self.frame_shape = (int(shape[0]), int(shape[1]))
        self._shift16 = _shift_for(first.asarray()) if first.dtype == np.uint16 else None
        self._float_scale = (_float_scale_for(first.asarray(), str(self.path))
                             if np.dtype(first.dtype).kind == "f" else 1.0)
        ij = tif.imagej_metadata or {}
        self.meta = {"tiff:" + str(k): v for k, v in ij.items() if np.isscalar(v)}
        fr = frame_rate_hz
        if not fr and ij.get("finterval"):
            fr = 1.0 / float(ij["finterval"])
        if not fr and ij.get("fps"):
            fr = float(ij["fps"])
        self.frame_rate_hz = float(fr) if fr else None
        self.pixel_size_um = float(pixel_size_um) if pixel_size_um else None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_tif"] = None
        return state

    def _file(self):
        if self._tif is None:
            import tifffile

            try:
                self._tif = tifffile.TiffFile(self.path)
            except Exception as exc:  # noqa: BLE001 - tifffile raises TiffFileError, OSError …
                raise InputError(f"{self.path}: cannot be read as a TIFF file "
                                 f"({type(exc).__name__}: {exc})") from exc
        return self._tif

    def _read(self, start, stop):
        tif = self._file()
        h, w = self.frame_shape
        out = np.zeros((stop - start, h, w), np.uint8)
        bad = np.zeros(stop - start, bool)
        try:
            arr = tif.asarray(key=range(start, stop))
            if stop - start == 1:
                arr = arr[None]
            out[:] = _to_uint8(arr, str(self.path), self._shift16,
                               self._float_scale).reshape(out.shape)
            return out, bad
        except Exception:  # noqa: BLE001 - fall back to page-wise reading
            pass
        for i in range(start, stop):
            try:
                page = tif.pages[i]
                arr = _to_uint8(page.asarray(), f"{self.path} page {i}", self._shift16,
                                self._float_scale, single=True)
                if arr.shape != (h, w):
                    raise ValueError(f"page shape {arr.shape} differs from {(h, w)}")
                out[i - start] = arr
            except Exception as exc:  # noqa: BLE001
                bad[i - start] = True
                self._mark_bad(i, f"unreadable TIFF page ({type(exc).__name__}: {exc})")
        return out, bad

    def close(self):
        if self._tif is not None:
            self._tif.close()
            self._tif = None


class VideoStack(ImageStack):
    """An AVI (or other video) file read with OpenCV, converted to grey.

    Video containers store a nominal playback rate (often 25 or 30 frames/s)
    that is not the camera frame rate of a high-speed recording, so it is
    never used as one: pass ``frame_rate_hz``, else the rate stays unknown
    (the stored rate is kept in ``meta["video:stored fps"]``). Reading is
    sequential; a frame that fails to decode is reported bad and reading
    resumes after it.
    """

    def __init__(self, path, *, frame_rate_hz: float | None = None,
                 pixel_size_um: float | None = None):
        super().__init__()
        import cv2

        self.path = pathlib.Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"no such video file: {self.path}")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(f"OpenCV cannot open {self.path} as a video")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        ok, frame = cap.read()
        if not ok:
            cap.release()
            raise InputError(f"{self.path}: the first video frame cannot be decoded")
        stored_fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        self.n_frames = max(n, 1)
        self.frame_shape = tuple(int(s) for s in frame.shape[:2])
        self.frame_rate_hz = float(frame_rate_hz) if frame_rate_hz else None
        self.pixel_size_um = float(pixel_size_um) if pixel_size_um else None
        self.meta = {"video:stored fps": float(stored_fps or 0)}
        self._cap = None
        self._pos = 0

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_cap"] = None
        state["_pos"] = 0
        return state

    def _open_at(self, index: int):
        import cv2

        if self._cap is None:
            self._cap = cv2.VideoCapture(str(self.path))
            self._cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
            self._pos = 0
        if index != self._pos:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            self._pos = index

    def _read(self, start, stop):
        import cv2

        h, w = self.frame_shape
        out = np.zeros((stop - start, h, w), np.uint8)
        bad = np.zeros(stop - start, bool)
        self._open_at(start)
        for i in range(start, stop):
            ok, frame = self._cap.read()
            self._pos = i + 1
            if not ok or frame is None:
                bad[i - start] = True
                self._mark_bad(i, "video frame could not be decoded")
                # resynchronise after a failed decode
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, i + 1)
                continue
            if frame.ndim == 3:
                frame = frame[..., 0] if frame.shape[2] == 1 else cv2.cvtColor(
                    frame, cv2.COLOR_BGR2GRAY)
            if frame.shape != (h, w):
                frame = frame.reshape(h, -1)[:, :w] if frame.size >= h * w else None
            if frame is None:
                bad[i - start] = True
                self._mark_bad(i, "video frame has the wrong size")
                continue
            out[i - start] = frame
        return out, bad

    def close(self):
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def open_stack(source, *, frame_rate_hz: float | None = None,
               pixel_size_um: float | None = None) -> ImageStack:
    """Open an image stack from a path (.rtdc/.hdf5, .tif/.tiff, .avi…) or an array.

    ``frame_rate_hz`` [Hz] and ``pixel_size_um`` [µm/px] override what the file
    stores (or supply it for TIFF/AVI, which usually do not record them).
    """
    if isinstance(source, ImageStack):
        if frame_rate_hz:
            source.frame_rate_hz = float(frame_rate_hz)
        if pixel_size_um:
            source.pixel_size_um = float(pixel_size_um)
        return source
    if hasattr(source, "frames") and hasattr(source, "truth"):  # a synth.SyntheticStack
        return source.as_stack()
    if isinstance(source, np.ndarray):
        return ArrayStack(source, frame_rate_hz=frame_rate_hz, pixel_size_um=pixel_size_um)
    path = pathlib.Path(source)
    suffix = path.suffix.lower()
    if suffix in RTDC_SUFFIXES:
        try:
            return RTDCImageStack(path, frame_rate_hz=frame_rate_hz, pixel_size_um=pixel_size_um)
        except (InputError, FileNotFoundError):
            raise
        except Exception as exc:  # noqa: BLE001 - a damaged file: h5py OSError, KeyError …
            raise InputError(f"{path}: damaged .rtdc file, cannot read its frames "
                             f"({type(exc).__name__}: {exc})") from exc
    if suffix in TIFF_SUFFIXES:
        return TiffStack(path, frame_rate_hz=frame_rate_hz, pixel_size_um=pixel_size_um)
    if suffix in VIDEO_SUFFIXES:
        return VideoStack(path, frame_rate_hz=frame_rate_hz, pixel_size_um=pixel_size_um)
    raise InputError(f"cannot read image stacks from '{path.name}': expected one of "
                     f"{RTDC_SUFFIXES + TIFF_SUFFIXES + VIDEO_SUFFIXES}")


def save_stack(path, frames: np.ndarray, *, frame_rate_hz: float | None = None,
               overwrite: bool = False) -> pathlib.Path:
    """Write frames (n, H, W) uint8 as a multi-page TIFF or a lossless AVI (FFV1).

    TIFF stores the frame interval in ImageJ metadata so that
    :func:`open_stack` recovers ``frame_rate_hz``; AVI stores a nominal 25
    frames/s (containers cannot hold camera rates of kHz), so pass the real
    rate again when reading. Written atomically; an existing file is replaced
    only with ``overwrite``.
    """
    from rtdc_analysis.io import atomic

    path = pathlib.Path(path)
    frames = _to_uint8(np.asarray(frames), "frames")
    if frames.ndim != 3:
        raise InputError(f"frames must be (n, H, W), got shape {frames.shape}")
    suffix = path.suffix.lower()
    if suffix in TIFF_SUFFIXES:
        import tifffile

        md = {"axes": "TYX"}
        if frame_rate_hz:
            md["finterval"] = 1.0 / float(frame_rate_hz)
        with atomic.atomic_path(path, overwrite=overwrite) as tmp:
            tifffile.imwrite(tmp, frames, imagej=True, metadata=md)
        return path
    if suffix == ".avi":
        import cv2

        h, w = frames.shape[1:]
        with atomic.atomic_path(path, overwrite=overwrite, keep_suffix=True) as tmp:
            writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"FFV1"), 25, (w, h),
                                     isColor=False)
            if not writer.isOpened():
                raise OSError(f"OpenCV cannot write an FFV1 AVI to {path}")
            for f in frames:
                writer.write(np.ascontiguousarray(f))
            writer.release()
        return path
    raise InputError(f"save_stack writes .tif/.tiff or .avi, not '{path.suffix}'")
