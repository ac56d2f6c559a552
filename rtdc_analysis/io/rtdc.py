"""Read and write ``.rtdc`` files (HDF5, the format of Shape-In, dclab and dcnum).

Layout (dclab's format):

* root attributes ``"section:key"`` hold the metadata (``imaging:pixel size``
  [µm], ``imaging:frame rate`` [Hz], ``setup:channel width`` [µm],
  ``setup:flow rate`` [µl/s], ``setup:medium``, …);
* ``events/<feature>``: one value per event (1-D), ``events/image``,
  ``events/image_bg``, ``events/mask`` as (N, H, W) uint8 stacks and
  ``events/contour/<i>`` as one (J, 2) dataset per event;
* ``logs/<name>`` byte-string lines, ``tables/<name>`` structured arrays.

Features that dclab does not define (``deform_even``, ``volume_rot``,
``track_id`` …) would make ``dclab.rtdc_dataset.check.check_dataset`` report
"unknown feature" violations if written to ``events/``; they are stored under
``rtdc_analysis/events/<feature>`` instead, where dclab ignores them and
:func:`read_rtdc` finds them. Nothing is dropped.

Reading is lazy (h5py): scalar features are loaded on first access, image
stacks are streamed in chunks, so files with millions of events need not fit
in memory. Compressed datasets (dclab writes Zstd, filter 32015) need
``hdf5plugin``, imported here.
"""
from __future__ import annotations

import datetime as _dt
import pathlib
from typing import TYPE_CHECKING, Iterator, Mapping

import h5py
import hdf5plugin  # noqa: F401  (registers the Zstd and other HDF5 filters)
import numpy as np

from rtdc_analysis.errors import InputError

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "RTDCFile",
    "RTDCFormatError",
    "MissingFeatureError",
    "read_rtdc",
    "write_rtdc",
    "make_meta",
    "DCLAB_SCALAR_FEATURES",
    "REQUIRED_META",
    "EXTRA_GROUP",
    "read_attrs",
]

#: dclab's scalar feature names that this package writes or reads; other
#: names go to :data:`EXTRA_GROUP` so that dclab's checker accepts the file
DCLAB_SCALAR_FEATURES = frozenset(
    """area_cvx area_msd area_ratio area_um area_um_raw aspect bg_med bg_off
    bright_avg bright_bc_avg bright_bc_sd bright_perc_10 bright_perc_90 bright_sd
    circ deform deform_raw eccentr_prnc emodulus flow_rate frame index
    index_online inert_ratio_cvx inert_ratio_prnc inert_ratio_raw ml_class
    nevents per_ratio per_um_raw pos_x pos_y pressure size_x size_y temp
    temp_amb tilt time volume userdef0 userdef1 userdef2 userdef3 userdef4
    userdef5 userdef6 userdef7 userdef8 userdef9""".split())
IMAGE_FEATURES = ("image", "image_bg", "mask")
EXTRA_GROUP = "rtdc_analysis/events"

#: metadata keys dclab's checker requires (a missing one is a violation)
REQUIRED_META = (
    "experiment:date", "experiment:event count", "experiment:run index",
    "experiment:sample", "experiment:time",
    "imaging:flash device", "imaging:flash duration", "imaging:frame rate",
    "imaging:pixel size", "imaging:roi position x", "imaging:roi position y",
    "imaging:roi size x", "imaging:roi size y",
    "setup:channel width", "setup:chip region", "setup:flow rate", "setup:medium",
)


class RTDCFormatError(InputError):
    """A file is not a readable .rtdc file; the message names file and cause."""


class MissingFeatureError(InputError, KeyError):
    """A feature asked for is not in the file (a KeyError too, for ``in``-style callers)."""

    def __str__(self):
        return str(self.args[0]) if self.args else ""


def _decode(v):
    if isinstance(v, bytes):
        return v.decode("utf-8", errors="replace")
    if isinstance(v, np.generic):
        return v.item()
    return v


#: HDF5 type classes of metadata attributes (integer, float, string, bitfield,
#: enum: dclab's bools); anything else in an .rtdc file's metadata is damage, and
#: reading it can crash the HDF5 library (a string turned into a variable-length
#: sequence by one flipped bit segfaults in H5Aread)
_ATTR_CLASSES = (h5py.h5t.INTEGER, h5py.h5t.FLOAT, h5py.h5t.STRING, h5py.h5t.BITFIELD,
                 h5py.h5t.ENUM)
_ATTR_MAX_ELEMENTS = 1_000_000


def read_attrs(obj, where) -> dict:
    """The attributes of an HDF5 object, raw, after checking each one's type and size.

    Raises :class:`RTDCFormatError` naming ``where`` (the file) and the
    attribute for a type no .rtdc writer uses (a damaged file) instead of
    handing it to HDF5's conversion.
    """
    out = {}
    names = []
    try:
        h5py.h5a.iterate(obj.id, lambda name, *_: names.append(name))
    except Exception as exc:  # noqa: BLE001 - a damaged attribute table
        raise RTDCFormatError(f"{where}: damaged metadata ({type(exc).__name__}: {exc})") from exc
    for raw_name in names:
        name = raw_name.decode("utf-8", "replace")
        try:
            aid = h5py.h5a.open(obj.id, raw_name)
            tid, space = aid.get_type(), aid.get_space()
            cls = tid.get_class()
            count = space.get_simple_extent_npoints() if space.get_simple_extent_type() \
                == h5py.h5s.SIMPLE else 1
        except Exception as exc:  # noqa: BLE001
            raise RTDCFormatError(f"{where}: damaged metadata '{name}' "
                                  f"({type(exc).__name__}: {exc})") from exc
        if cls not in _ATTR_CLASSES or not 0 <= count <= _ATTR_MAX_ELEMENTS or \
                tid.get_size() > 1 << 20:
            raise RTDCFormatError(f"{where}: metadata '{name}' has an HDF5 type (class {cls}, "
                                  f"{count} values of {tid.get_size()} bytes) that no .rtdc "
                                  "writer uses — damaged file")
        try:
            out[name] = obj.attrs[raw_name]
        except Exception as exc:  # noqa: BLE001
            raise RTDCFormatError(f"{where}: cannot read metadata '{name}' "
                                  f"({type(exc).__name__}: {exc})") from exc
    return out


def _unavailable_filters(ds: h5py.Dataset) -> list[int]:
    try:
        plist = ds.id.get_create_plist()
        ids = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
    except Exception:  # pragma: no cover - exotic dataset types
        return []
    return [f for f in ids if not h5py.h5z.filter_avail(f)]


class RTDCFile:
    """A lazily read ``.rtdc`` file. Use as a context manager or call ``close``.

    Attributes
    ----------
    path : pathlib.Path
    meta : dict
        ``"section:key"`` → value (bytes decoded).
    features : list of str
        Scalar (1-D) features, including those under :data:`EXTRA_GROUP`.
    """

    def __init__(self, path):
        self.path = pathlib.Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no such file")
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise RTDCFormatError(
                f"{self.path}: cannot be opened as HDF5 (.rtdc) — truncated or not an "
                f"HDF5 file ({exc})") from exc
        try:
            if "events" not in self._h5 or not isinstance(self._h5["events"], h5py.Group):
                raise RTDCFormatError(f"{self.path}: has no 'events' group; not an .rtdc file")
            self.meta = {k: _decode(v) for k, v in read_attrs(self._h5, self.path).items()}
            self._events = self._h5["events"]
            self._extra = self._h5[EXTRA_GROUP] if EXTRA_GROUP in self._h5 else None
            if self._extra is not None and not isinstance(self._extra, h5py.Group):
                self._extra = None
            # one pass over the groups: h5py object look-ups dominate opening small files
            self._objects = {}
            for group in (self._extra, self._events):  # events/ wins over the extra group
                if group is not None:
                    self._objects.update(group.items())
            self.features = self._scalar_features()
            self._check_filters()
            self._n = self._count_events()
            self._stack_problem = self._check_stacks()
        except RTDCFormatError:
            self._h5.close()
            raise
        except Exception as exc:  # noqa: BLE001 - a damaged structure (h5py OSError, KeyError …)
            self._h5.close()
            raise RTDCFormatError(f"{self.path}: damaged .rtdc file, its structure cannot be "
                                  f"read ({type(exc).__name__}: {exc})") from exc

    # -- structure -----------------------------------------------------
    def _scalar_features(self) -> list[str]:
        return sorted(key for key, obj in self._objects.items()
                      if isinstance(obj, h5py.Dataset) and obj.ndim == 1)

    def _check_filters(self):
        missing = {}
        for key, obj in self._objects.items():
            if isinstance(obj, h5py.Dataset):
                bad = _unavailable_filters(obj)
                if bad:
                    missing[key] = bad
        if missing:
            desc = ", ".join(f"{k} (filter id {', '.join(map(str, v))})" for k, v in missing.items())
            raise RTDCFormatError(
                f"{self.path}: datasets use HDF5 compression filters that are not "
                f"available: {desc}. Install hdf5plugin or a plugin for those filters.")

    def _count_events(self) -> int:
        lengths = {}
        for name in self.features:
            lengths[name] = self._objects[name].shape[0]
        for name in IMAGE_FEATURES:
            obj = self._objects.get(name)
            if isinstance(obj, h5py.Dataset) and name != "image_bg":
                lengths[name] = obj.shape[0] if obj.ndim else 0
        if isinstance(self._objects.get("contour"), h5py.Group):
            lengths["contour"] = len(self._objects["contour"])
        if isinstance(self._objects.get("trace"), h5py.Group):
            for key, obj in self._objects["trace"].items():
                if isinstance(obj, h5py.Dataset) and obj.ndim:
                    lengths[f"trace/{key}"] = obj.shape[0]
        declared = self.meta.get("experiment:event count")
        if not lengths:
            return int(declared or 0)
        n = max(lengths.values())
        short = {k: v for k, v in lengths.items() if v < n}
        if short:
            desc = ", ".join(f"{k} ({v} of {n})" for k, v in sorted(short.items()))
            raise RTDCFormatError(
                f"{self.path}: features have inconsistent event counts — truncated file? {desc}")
        if isinstance(declared, (int, float, np.integer, np.floating)) and declared > 0 \
                and declared != n:
            raise RTDCFormatError(
                f"{self.path}: metadata 'experiment:event count' says {declared:g} events, "
                f"the data hold {n}")
        return n

    def _check_stacks(self) -> str:
        """Why the image stacks cannot be used ("" if they can): shapes vs each other and the ROI."""
        shapes = {name: self._objects[name].shape for name in IMAGE_FEATURES
                  if self.has_stack(name)}
        for name, shape in shapes.items():
            if len(shape) != 3:
                return (f"events/{name} has shape {shape}; an image stack must be "
                        "(events, height, width)")
        frames = {shape[1:] for shape in shapes.values()}
        if len(frames) > 1:
            desc = ", ".join(f"{k} {v[1]}×{v[2]}" for k, v in shapes.items())
            return f"the image stacks differ in size (height × width px): {desc}"
        roi = (self.meta.get("imaging:roi size y"), self.meta.get("imaging:roi size x"))
        if frames and all(isinstance(v, (int, float, np.integer, np.floating)) and v > 0
                          for v in roi):
            (hw,) = frames
            if tuple(int(v) for v in roi) != tuple(hw):
                name = "mask" if "mask" in shapes else next(iter(shapes))
                return (f"events/{name} images are {hw[0]}×{hw[1]} px (height × width) but "
                        f"the metadata 'imaging:roi size y/x' say {int(roi[0])}×{int(roi[1])}")
        return ""

    def has_stack(self, name: str) -> bool:
        """Whether the file has the image stack ``name`` (image, image_bg, mask)."""
        return name in self._events and isinstance(self._objects.get(name), h5py.Dataset)

    def stack(self, name: str) -> h5py.Dataset:
        """The image stack ``name`` as a lazy h5py dataset, after its shape checks."""
        if not self.has_stack(name):
            raise RTDCFormatError(f"{self.path}: no '{name}' stack in this file")
        if self._stack_problem:
            raise RTDCFormatError(f"{self.path}: {self._stack_problem}")
        return self._objects[name]

    def _dataset(self, name: str) -> h5py.Dataset:
        obj = self._objects.get(name)
        if isinstance(obj, h5py.Dataset):
            return obj
        raise MissingFeatureError(f"{self.path}: no feature '{name}' (available: "
                                  f"{', '.join(self.features)})")

    # -- metadata --------------------------------------------------------
    def _meta_number(self, key: str, what: str, required: bool) -> float | None:
        value = self.meta.get(key)
        if value is None or (isinstance(value, float) and not np.isfinite(value)) or value == 0:
            if required:
                raise RTDCFormatError(f"{self.path}: metadata '{key}' ({what}) is missing")
            return None
        return float(value)

    @property
    def pixel_size_um(self) -> float:
        """Pixel size [µm/px] (``imaging:pixel size``); an error if missing."""
        return self._meta_number("imaging:pixel size", "pixel size in µm", required=True)

    @property
    def frame_rate_hz(self) -> float | None:
        """Frame rate [Hz] (``imaging:frame rate``), or None if not recorded."""
        return self._meta_number("imaging:frame rate", "frame rate in Hz", required=False)

    @property
    def channel_width_um(self) -> float | None:
        return self._meta_number("setup:channel width", "channel width in µm", required=False)

    @property
    def flow_rate_ul_s(self) -> float | None:
        return self._meta_number("setup:flow rate", "flow rate in µl/s", required=False)

    # -- data --------------------------------------------------------------
    def __len__(self) -> int:
        return self._n

    def __contains__(self, name: str) -> bool:
        return name in self.features or name in self._events

    def __getitem__(self, name: str):
        """A scalar feature as a numpy array; an image stack as a lazy h5py dataset."""
        if name in IMAGE_FEATURES:
            return self.stack(name)
        ds = self._dataset(name)
        try:
            return ds[:]
        except Exception as exc:  # noqa: BLE001 - damaged data: h5py OSError, ValueError …
            raise RTDCFormatError(f"{self.path}: cannot read feature '{name}' ({exc})") from exc

    def iter_chunks(self, name: str, chunk_size: int = 1000, *,
                    reuse: bool = False) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(start_index, array)`` chunks of a feature or image stack.

        With ``reuse`` every chunk is read into the same buffer (valid until the
        next one is read): much faster for large stacks, which then need no
        fresh memory per chunk.
        """
        if chunk_size < 1:
            raise InputError("chunk_size must be >= 1")
        ds = self.stack(name) if name in IMAGE_FEATURES else self._dataset(name)
        buf = None
        for start in range(0, ds.shape[0], chunk_size):
            try:
                if reuse and ds.dtype.kind in "biuf":
                    stop = min(start + chunk_size, ds.shape[0])
                    if buf is None:
                        buf = np.empty((min(chunk_size, ds.shape[0]), *ds.shape[1:]), ds.dtype)
                    chunk = buf[:stop - start]
                    if stop > start:
                        ds.read_direct(chunk, np.s_[start:stop], np.s_[0:stop - start])
                else:
                    chunk = ds[start:start + chunk_size]
            except Exception as exc:  # noqa: BLE001 - damaged data
                raise RTDCFormatError(
                    f"{self.path}: cannot read '{name}' events {start}–{start + chunk_size} "
                    f"({exc})") from exc
            yield start, chunk

    @property
    def has_contours(self) -> bool:
        return ("contour" in self._events and isinstance(self._events["contour"], h5py.Group)
                and len(self._events["contour"]) > 0)

    def contour(self, index: int) -> np.ndarray:
        """Stored contour of event ``index`` (0-based) as an (J, 2) int64 array."""
        if not self.has_contours:
            raise RTDCFormatError(f"{self.path}: no stored contours")
        grp = self._events["contour"]
        key = str(index)
        if key not in grp or not isinstance(grp[key], h5py.Dataset):
            raise RTDCFormatError(f"{self.path}: no stored contour for event {index}")
        try:
            arr = np.asarray(grp[key][:], dtype=np.int64)
        except Exception as exc:  # noqa: BLE001 - damaged data
            raise RTDCFormatError(f"{self.path}: cannot read the contour of event {index} "
                                  f"({exc})") from exc
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise RTDCFormatError(f"{self.path}: the contour of event {index} has shape "
                                  f"{arr.shape}, not (points, 2)")
        return arr

    def contours(self, start: int = 0, stop: int | None = None):
        """Stored contours of events [start, stop) packed as (points, offsets).

        Points must lie inside the ROI (``imaging:roi size x/y``) when the
        metadata give it: a contour outside the image belongs to another file.
        """
        stop = len(self) if stop is None else min(stop, len(self))
        arrs = [self.contour(i) for i in range(start, stop)]
        roi = (self.meta.get("imaging:roi size x"), self.meta.get("imaging:roi size y"))
        if all(isinstance(v, (int, float, np.integer, np.floating)) and v > 0 for v in roi):
            for i, a in enumerate(arrs, start):
                if len(a) and (a.min() < 0 or a[:, 0].max() >= roi[0] or a[:, 1].max() >= roi[1]):
                    raise RTDCFormatError(
                        f"{self.path}: the contour of event {i} reaches ({a[:, 0].max()}, "
                        f"{a[:, 1].max()}) px, outside the {int(roi[0])}×{int(roi[1])} px ROI "
                        "('imaging:roi size x/y')")
        lengths = np.array([len(a) for a in arrs], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        points = np.concatenate(arrs) if arrs else np.zeros((0, 2), dtype=np.int64)
        return points, offsets

    def _group_data(self, group: str, convert) -> dict:
        out = {}
        if group not in self._h5:
            return out
        try:
            for key, ds in self._h5[group].items():
                if isinstance(ds, h5py.Dataset):
                    out[key] = convert(ds[:])
        except Exception as exc:  # noqa: BLE001 - damaged data
            raise RTDCFormatError(f"{self.path}: cannot read the {group} ({exc})") from exc
        return out

    @property
    def logs(self) -> dict[str, list[str]]:
        return self._group_data("logs", lambda a: [_decode(line) for line in np.atleast_1d(a)])

    @property
    def tables(self) -> dict[str, np.ndarray]:
        return self._group_data("tables", lambda a: a)

    def to_dataframe(self, features: list[str] | None = None) -> pd.DataFrame:
        """Scalar features as a DataFrame (all by default)."""
        import pandas as pd

        names = self.features if features is None else list(features)
        return pd.DataFrame({name: self[name] for name in names})

    # -- context -----------------------------------------------------------
    def close(self):
        self._h5.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return f"RTDCFile({str(self.path)!r}, events={self._n}, features={len(self.features)})"


def read_rtdc(path) -> RTDCFile:
    """Open an ``.rtdc`` file lazily; see :class:`RTDCFile`."""
    return RTDCFile(path)


def make_meta(
    *,
    pixel_size_um: float,
    frame_rate_hz: float,
    channel_width_um: float,
    flow_rate_ul_s: float,
    medium: str,
    roi_shape: tuple[int, int],
    sample: str = "rtdc-analysis",
    chip_region: str = "channel",
    flash_device: str = "LED",
    flash_duration_us: float = 2.0,
    run_index: int = 1,
    temperature_c: float | None = None,
    timestamp: _dt.datetime | None = None,
    extra: Mapping[str, object] | None = None,
) -> dict:
    """Metadata with every key dclab requires, from the physical set-up.

    ``roi_shape`` is the image (height, width) in px. The event count is set
    by :func:`write_rtdc`.
    """
    ts = timestamp or _dt.datetime.now()
    meta = {
        "experiment:date": ts.strftime("%Y-%m-%d"),
        "experiment:time": ts.strftime("%H:%M:%S"),
        "experiment:run index": int(run_index),
        "experiment:sample": str(sample),
        "imaging:pixel size": float(pixel_size_um),
        "imaging:frame rate": float(frame_rate_hz),
        "imaging:flash device": str(flash_device),
        "imaging:flash duration": float(flash_duration_us),
        "imaging:roi position x": 0,
        "imaging:roi position y": 0,
        "imaging:roi size x": int(roi_shape[1]),
        "imaging:roi size y": int(roi_shape[0]),
        "setup:channel width": float(channel_width_um),
        "setup:chip region": str(chip_region),
        "setup:flow rate": float(flow_rate_ul_s),
        "setup:medium": str(medium),
    }
    if temperature_c is not None:
        meta["setup:temperature"] = float(temperature_c)
    from rtdc_analysis import __version__

    meta["setup:software version"] = f"rtdc-analysis {__version__}"
    if extra:
        meta.update(extra)
    return meta


def _write_image_stack(group: h5py.Group, name: str, data, compression):
    arr = np.asarray(data)
    if name == "mask":
        arr = np.where(arr != 0, 255, 0).astype(np.uint8)
    else:
        if arr.dtype != np.uint8:
            if arr.min(initial=0) < 0 or arr.max(initial=0) > 255:
                raise InputError(f"'{name}' values must lie in 0–255 to be stored as uint8")
            arr = arr.astype(np.uint8)
    if arr.ndim != 3:
        raise InputError(f"'{name}' must be an (N, H, W) stack, got shape {arr.shape}")
    ds = group.create_dataset(name, data=arr, chunks=(min(len(arr), 100) or 1,) + arr.shape[1:],
                              maxshape=(None,) + arr.shape[1:], **compression)
    ds.attrs.create("CLASS", np.bytes_("IMAGE"))
    ds.attrs.create("IMAGE_VERSION", np.bytes_("1.2"))
    ds.attrs.create("IMAGE_SUBCLASS", np.bytes_("IMAGE_GRAYSCALE"))
    return arr.shape


def _attr_value(key: str, value):
    """A metadata value as HDF5 stores it (str as UTF-8 bytes, as dclab writes)."""
    if isinstance(value, str):
        try:
            value = value.encode("utf-8")
        except UnicodeEncodeError as exc:
            raise InputError(f"metadata '{key}': not valid text ({exc.reason})") from None
        if b"\x00" in value:
            raise InputError(f"metadata '{key}': text must not contain NUL characters")
    return value


def _carry(h5: h5py.File, src: h5py.File, n: int, carry_events: bool, src_name) -> list[str]:
    """Copy what ``src`` holds and ``h5`` does not yet: metadata, logs, tables, events.

    Events only when ``carry_events`` (the output's events are the source's,
    one to one). Returns the names of the copied per-event data.
    """
    for key, value in read_attrs(src, src_name).items():
        if key not in h5.attrs:
            h5.attrs[key] = value
    for group in ("logs", "tables"):
        if group in src:
            dest = h5.require_group(group)
            for key in src[group]:
                if key not in dest:
                    src.copy(src[group][key], dest, name=key)
    copied = []
    if not carry_events:
        return copied
    n_src = src.attrs.get("experiment:event count")
    if "events" in src:
        ev_src, ev = src["events"], h5["events"]
        lengths = {len(obj) for obj in ev_src.values() if isinstance(obj, h5py.Dataset)}
        if lengths and lengths != {n}:
            raise InputError(f"{src_name}: has {sorted(lengths)} events, the output {n}; its "
                             "features cannot be carried over one to one")
        extra = h5[EXTRA_GROUP] if EXTRA_GROUP in h5 else None
        for key, obj in ev_src.items():
            if key in ev or (extra is not None and key in extra):
                continue
            src.copy(obj, ev, name=key)
            copied.append(key)
    elif n_src not in (None, n):
        raise InputError(f"{src_name}: has {n_src} events, the output {n}")
    if EXTRA_GROUP in src:
        extra = h5.require_group(EXTRA_GROUP)
        for key, obj in src[EXTRA_GROUP].items():
            if key not in extra and key not in h5["events"]:
                src.copy(obj, extra, name=key)
                copied.append(key)
    for key in src:  # basins, basin_events, …: the events they map are the same
        if key not in h5 and key not in ("events", "logs", "tables") and \
                not EXTRA_GROUP.startswith(key + "/"):
            src.copy(src[key], h5, name=key)
    return copied


def write_rtdc(
    path,
    features,
    meta: Mapping[str, object],
    *,
    images=None,
    image_bg=None,
    masks=None,
    contours=None,
    logs: Mapping[str, list[str]] | None = None,
    tables: Mapping[str, np.ndarray] | None = None,
    compression: str = "zstd",
    overwrite: bool = False,
    carry_from=None,
    carry_events: bool = True,
) -> pathlib.Path:
    """Write an ``.rtdc`` file that dclab opens and its checker accepts.

    Parameters
    ----------
    features
        dict or DataFrame of 1-D arrays, one value per event. Names dclab
        defines go to ``events/``; others to :data:`EXTRA_GROUP`. Non-numeric
        columns (such as ``error``) are stored as a log instead of a feature.
    meta
        ``"section:key"`` metadata; every key of :data:`REQUIRED_META` must be
        present (see :func:`make_meta`). ``experiment:event count`` is set here.
    images, image_bg, masks
        (N, H, W) stacks (uint8; masks boolean or 0/255).
    contours
        A list of (J, 2) arrays or packed ``(points, offsets)``.
    compression
        ``"zstd"`` (as dclab writes), ``"gzip"`` or ``"none"``.
    carry_from
        An input ``.rtdc`` file (path or :class:`RTDCFile`): everything it
        holds that this call does not write is copied unchanged — metadata,
        logs, tables and, with ``carry_events``, every per-event feature, image
        stack, contour and trace (its events must be the output's, one to
        one). Nothing of the input is lost. The output may not be the input.

    The file is written atomically (:mod:`rtdc_analysis.io.atomic`): a unique
    temporary file, renamed when complete; a concurrent writer of the same
    file gets an :class:`~rtdc_analysis.io.atomic.OutputBusyError`.
    """
    import pandas as pd

    from rtdc_analysis.io import atomic

    path = pathlib.Path(path)
    src_path = None
    if carry_from is not None:
        src_path = carry_from.path if isinstance(carry_from, RTDCFile) else pathlib.Path(carry_from)
    table = pd.DataFrame(features) if not isinstance(features, pd.DataFrame) else features
    n = len(table)
    missing = [k for k in REQUIRED_META if k not in meta and k != "experiment:event count"]
    if missing:
        raise InputError(f"{path}: metadata keys required by the .rtdc format are missing: "
                         f"{', '.join(missing)} (rtdc_analysis.io.make_meta fills them)")
    comp = {"zstd": dict(**hdf5plugin.Zstd(clevel=5)),
            "gzip": {"compression": "gzip", "compression_opts": 5},
            "none": {}}.get(compression)
    if comp is None:
        raise InputError(f"compression must be 'zstd', 'gzip' or 'none', got {compression!r}")
    attrs = {key: _attr_value(key, value) for key, value in meta.items()}
    logs = {k: list(v) for k, v in (logs or {}).items()}
    numeric, text = {}, {}
    for col in table.columns:
        values = table[col].to_numpy()
        if values.dtype == object or values.dtype.kind in "USO":
            text[col] = values
        else:
            numeric[col] = values
    for col, values in text.items():
        logs.setdefault(f"rtdc_analysis-{col}", [f"{i}\t{v}" for i, v in enumerate(values) if v])
    if "index" not in numeric:
        numeric["index"] = np.arange(1, n + 1)

    with atomic.atomic_path(path, overwrite=overwrite,
                            inputs=[src_path] if src_path else []) as tmp:
        with h5py.File(tmp, "w") as h5:
            for key, value in attrs.items():
                try:
                    h5.attrs[key] = value
                except (TypeError, ValueError) as exc:
                    raise InputError(f"metadata '{key}': {value!r} cannot be stored in an "
                                     f".rtdc file ({exc})") from None
            h5.attrs["experiment:event count"] = n
            ev = h5.create_group("events")
            for name, values in numeric.items():
                arr = np.asarray(values)
                if arr.ndim != 1 or len(arr) != n:
                    raise InputError(f"feature '{name}' must have one value per event ({n})")
                if name == "frame":
                    arr = arr.astype(np.uint64)
                elif name in DCLAB_SCALAR_FEATURES:
                    arr = arr.astype(np.float64)
                target = ev if name in DCLAB_SCALAR_FEATURES else h5.require_group(EXTRA_GROUP)
                target.create_dataset(name, data=arr, **comp)
            for name, stack in (("image", images), ("image_bg", image_bg), ("mask", masks)):
                if stack is None:
                    continue
                shape = _write_image_stack(ev, name, stack, comp)
                if name != "image_bg" and shape[0] != n:
                    raise InputError(f"'{name}' has {shape[0]} images for {n} events")
                if (meta.get("imaging:roi size x"), meta.get("imaging:roi size y")) != \
                        (shape[2], shape[1]):
                    raise InputError(
                        f"'{name}' images are {shape[1]}×{shape[2]} px but the metadata says "
                        f"roi size y × x = {meta.get('imaging:roi size y')}×"
                        f"{meta.get('imaging:roi size x')}")
            if contours is not None:
                if isinstance(contours, tuple) and len(contours) == 2:
                    pts, offs = contours
                    contours = [pts[offs[i]:offs[i + 1]] for i in range(len(offs) - 1)]
                if len(contours) != n:
                    raise InputError(f"{len(contours)} contours for {n} events")
                cg = ev.create_group("contour")
                small = all(len(c) == 0 or (np.min(c) >= 0 and np.max(c) < 65536)
                            for c in contours)
                dtype = np.uint16 if small else np.int64
                # one small dataset per event (the format): compressing each
                # costs more time than it saves space
                for i, c in enumerate(contours):
                    cg.create_dataset(str(i), data=np.asarray(c, dtype=dtype))
            if logs:
                lg = h5.create_group("logs")
                for name, lines in logs.items():
                    data = np.array([line.encode("utf-8") for line in lines] or [b""], dtype="S")
                    lg.create_dataset(name, data=data)
            if tables:
                tg = h5.create_group("tables")
                for name, arr in tables.items():
                    tg.create_dataset(name, data=arr)
            if carry_from is not None:
                if isinstance(carry_from, RTDCFile):
                    _carry(h5, carry_from._h5, n, carry_events, src_path)
                else:
                    with h5py.File(src_path, "r") as src:
                        _carry(h5, src, n, carry_events, src_path)
    return path
