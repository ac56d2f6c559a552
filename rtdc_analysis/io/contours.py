"""Contours from outside the camera pipeline: simulations, other tools.

Formats:

* **arrays** — one (N, 2) array, a list of them, or packed ``(points, offsets)``;
* **CSV** — long table, one row per point: ``contour`` (integer id), ``x``,
  ``y``; the unit is taken from the column names ``x_um``/``y_um`` (µm) or
  ``x_px``/``y_px`` (pixels), else must be given. Further columns that are
  constant within a contour (time, position, parameters) become the
  per-contour ``table``;
* **HDF5** — datasets ``points`` (M, 2) and ``offsets`` (n + 1,) in the root
  or in a group ``contours``, attribute ``unit`` ("um" or "px") and optionally
  ``pixel_size_um``; per-contour 1-D datasets in a group ``table``;
* **.npz** — arrays ``points`` and ``offsets`` (and ``unit``).

:func:`read_contours` returns a :class:`ContourSet`; its ``measure()`` passes
the right pixel size to :func:`rtdc_analysis.contour.measure`.
"""
from __future__ import annotations

import pathlib
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from rtdc_analysis.errors import InputError

__all__ = ["ContourSet", "read_contours", "write_contours"]


@dataclass
class ContourSet:
    """Packed contours with their unit.

    ``unit`` is "um" (coordinates in µm) or "px" (pixels of
    ``pixel_size_um``). ``table`` has one row per contour (may be empty).
    """

    points: np.ndarray
    offsets: np.ndarray
    unit: str
    pixel_size_um: float | None = None
    table: pd.DataFrame = field(default_factory=pd.DataFrame)

    def __len__(self):
        return len(self.offsets) - 1

    def scale_um(self) -> float:
        if self.unit == "um":
            return 1.0
        if self.pixel_size_um is None:
            raise InputError("contours are in pixels but no pixel size is known; "
                             "pass pixel_size_um")
        return float(self.pixel_size_um)

    def measure(self, **kwargs) -> pd.DataFrame:
        from rtdc_analysis.contour import measure

        df = measure((self.points, self.offsets), self.scale_um(), **kwargs)
        if len(self.table):
            df = pd.concat([self.table.reset_index(drop=True), df], axis=1)
        return df


def _check_unit(unit):
    if unit not in ("um", "px"):
        raise InputError(f"unit must be 'um' or 'px', got {unit!r}")
    return unit


def _from_arrays(contours, unit, pixel_size_um) -> ContourSet:
    from rtdc_analysis.contour import pack

    if isinstance(contours, tuple) and len(contours) == 2 and np.ndim(contours[1]) == 1:
        points = np.asarray(contours[0], dtype=np.float64)
        offsets = np.asarray(contours[1], dtype=np.int64)
        pack((points, offsets))  # validates the layout
    else:
        if isinstance(contours, np.ndarray) and contours.ndim == 2:
            contours = [contours]
        arrs = [np.asarray(c, dtype=np.float64).reshape(-1, 2) for c in contours]
        lengths = [len(a) for a in arrs]
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        points = np.concatenate(arrs) if arrs else np.zeros((0, 2))
    return ContourSet(points, offsets, _check_unit(unit), pixel_size_um)


def _read_csv(path: pathlib.Path, unit, pixel_size_um) -> ContourSet:
    df = pd.read_csv(path)
    cols = set(df.columns)
    if "contour" not in cols:
        raise InputError(f"{path}: a contour CSV needs a 'contour' id column "
                         f"(found: {', '.join(df.columns)})")
    if {"x_um", "y_um"} <= cols:
        xc, yc, file_unit = "x_um", "y_um", "um"
    elif {"x_px", "y_px"} <= cols:
        xc, yc, file_unit = "x_px", "y_px", "px"
    elif {"x", "y"} <= cols:
        if unit is None:
            raise InputError(f"{path}: columns 'x', 'y' carry no unit; pass unit='um' or 'px' "
                             "(or name them x_um/y_um or x_px/y_px)")
        xc, yc, file_unit = "x", "y", unit
    else:
        raise InputError(f"{path}: no coordinate columns (x_um/y_um, x_px/y_px or x/y)")
    if unit is not None and unit != file_unit:
        raise InputError(f"{path}: columns are in {file_unit}, but unit={unit!r} was given")
    ids = df["contour"].to_numpy()
    if np.any(np.diff(ids) < 0):
        order = np.argsort(ids, kind="stable")
        df = df.iloc[order].reset_index(drop=True)
        ids = ids[order]
    uniq, start = np.unique(ids, return_index=True)
    offsets = np.concatenate([start, [len(ids)]]).astype(np.int64)
    points = df[[xc, yc]].to_numpy(dtype=np.float64)
    other = [c for c in df.columns if c not in ("contour", xc, yc)]
    table = pd.DataFrame({"contour": uniq})
    for c in other:
        first = df[c].to_numpy()[start]
        per = np.repeat(first, np.diff(offsets))
        if np.all(df[c].to_numpy() == per):
            table[c] = first
    return ContourSet(points, offsets, _check_unit(file_unit), pixel_size_um, table)


def _read_hdf5(path: pathlib.Path, unit, pixel_size_um) -> ContourSet:
    import h5py

    with h5py.File(path, "r") as h5:
        grp = h5["contours"] if "contours" in h5 else h5
        if "points" not in grp or "offsets" not in grp:
            raise InputError(f"{path}: needs datasets 'points' and 'offsets' "
                             "(in the root or a group 'contours')")
        points = grp["points"][:].astype(np.float64)
        offsets = grp["offsets"][:].astype(np.int64)
        file_unit = grp.attrs.get("unit", None)
        if isinstance(file_unit, bytes):
            file_unit = file_unit.decode()
        px = grp.attrs.get("pixel_size_um", None)
        table = pd.DataFrame()
        if "table" in h5:
            table = pd.DataFrame({k: v[:] for k, v in h5["table"].items()})
    if file_unit is None:
        if unit is None:
            raise InputError(f"{path}: no 'unit' attribute; pass unit='um' or 'px'")
        file_unit = unit
    elif unit is not None and unit != file_unit:
        raise InputError(f"{path}: contours are in {file_unit}, but unit={unit!r} was given")
    pixel_size_um = pixel_size_um if pixel_size_um is not None else \
        (float(px) if px is not None else None)
    cs = _from_arrays((points, offsets), file_unit, pixel_size_um)
    cs.table = table
    return cs


def read_contours(source, unit: str | None = None, pixel_size_um: float | None = None) -> ContourSet:
    """Contours from arrays or a CSV/HDF5/.npz file; see the module docstring."""
    if not isinstance(source, (str, pathlib.Path)):
        return _from_arrays(source, unit or "um", pixel_size_um)
    path = pathlib.Path(source)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".h5", ".hdf5", ".hdf", ".npz"):
        raise InputError(f"{path}: unknown contour file type '{suffix}' (use .csv, .h5 or .npz)")
    try:
        if suffix == ".csv":
            return _read_csv(path, unit, pixel_size_um)
        if suffix == ".npz":
            with np.load(path) as z:
                file_unit = str(z["unit"]) if "unit" in z else unit
                if file_unit is None:
                    raise InputError(f"{path}: no 'unit' array; pass unit='um' or 'px'")
                return _from_arrays((z["points"], z["offsets"]), file_unit, pixel_size_um)
        return _read_hdf5(path, unit, pixel_size_um)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign file (pandas, h5py, numpy)
        raise InputError(f"{path}: cannot be read as a contour file "
                         f"({type(exc).__name__}: {exc})") from exc


def write_contours(path, contours, unit: str = "um", table: pd.DataFrame | None = None,
                   pixel_size_um: float | None = None, *, overwrite: bool = False) -> pathlib.Path:
    """Write contours as CSV (long table) or HDF5 (points + offsets), atomically.

    An existing file is replaced only with ``overwrite``.
    """
    from rtdc_analysis.io import atomic

    cs = _from_arrays(contours, unit, pixel_size_um)
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    n = len(cs)
    if table is not None and len(table) != n:
        raise InputError(f"table has {len(table)} rows for {n} contours")
    reserved = {"contour", "x", "y", "x_um", "y_um", "x_px", "y_px"}
    if table is not None and reserved & set(table.columns):
        raise InputError(f"table columns {sorted(reserved & set(table.columns))} would clash "
                         "with the coordinate columns; rename them")
    if suffix == ".csv":
        ids = np.repeat(np.arange(n), np.diff(cs.offsets))
        df = pd.DataFrame({"contour": ids, f"x_{unit}": cs.points[:, 0],
                           f"y_{unit}": cs.points[:, 1]})
        if table is not None:
            for c in table.columns:
                df[c] = np.repeat(table[c].to_numpy(), np.diff(cs.offsets))
        atomic.write_csv(path, df, overwrite=overwrite)
    elif suffix in (".h5", ".hdf5", ".hdf"):
        import h5py

        with atomic.atomic_path(path, overwrite=overwrite) as tmp, h5py.File(tmp, "w") as h5:
            g = h5.create_group("contours")
            g.create_dataset("points", data=cs.points)
            g.create_dataset("offsets", data=cs.offsets)
            g.attrs["unit"] = unit
            if pixel_size_um is not None:
                g.attrs["pixel_size_um"] = float(pixel_size_um)
            if table is not None:
                t = h5.create_group("table")
                for c in table.columns:
                    t.create_dataset(c, data=table[c].to_numpy())
    else:
        raise InputError(f"{path}: unknown contour file type '{suffix}' (use .csv or .h5)")
    return path
