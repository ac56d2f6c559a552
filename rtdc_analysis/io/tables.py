"""Tables of scalar features (one row per event, track or run).

:func:`read_table` accepts ``.rtdc`` (scalar features of ``events/`` and the
package's extra-feature group), ``.csv`` and plain HDF5 (1-D datasets in the
root or in a group ``table``). :func:`write_table` writes CSV or HDF5.
"""
from __future__ import annotations

import pathlib

import pandas as pd

from rtdc_analysis.errors import InputError

__all__ = ["read_table", "write_table", "require_numeric"]


def read_table(path, features: list[str] | None = None) -> pd.DataFrame:
    """Scalar features from .rtdc, CSV or HDF5 as a DataFrame."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".rtdc":
        from rtdc_analysis.io.rtdc import read_rtdc

        with read_rtdc(path) as f:
            return f.to_dataframe(features)
    if suffix == ".csv":
        try:
            df = pd.read_csv(path)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: not a readable CSV table ({exc})") from None
    elif suffix in (".h5", ".hdf5", ".hdf"):
        import h5py

        try:
            h5 = h5py.File(path, "r")
        except OSError as exc:
            raise InputError(f"{path}: cannot be opened as HDF5 ({exc})") from None
        with h5:
            grp = h5["table"] if "table" in h5 else h5
            cols = {k: v[:] for k, v in grp.items() if hasattr(v, "ndim") and v.ndim == 1}
            if not cols:
                raise InputError(f"{path}: no 1-D datasets (in the root or a group 'table')")
            if len({len(v) for v in cols.values()}) > 1:
                desc = ", ".join(f"{k} ({len(v)})" for k, v in cols.items())
                raise InputError(f"{path}: the columns differ in length: {desc}")
            df = pd.DataFrame(cols)
            for c in df.columns:
                if df[c].dtype == object:
                    df[c] = df[c].map(lambda v: v.decode() if isinstance(v, bytes) else v)
    else:
        raise InputError(f"{path}: unknown table type '{suffix}' (use .rtdc, .csv or .h5)")
    if features is not None:
        missing = [f for f in features if f not in df.columns]
        if missing:
            from rtdc_analysis.io.rtdc import MissingFeatureError

            raise MissingFeatureError(f"{path}: missing columns {', '.join(missing)}")
        df = df[list(features)]
    return df


def require_numeric(table: pd.DataFrame, columns, source) -> pd.DataFrame:
    """``table`` with ``columns`` (those present) as numbers; an error names file, column, row.

    A CSV column with a stray word ("abc") reads as text; it is refused here,
    at the edge, instead of failing deep inside a fit.
    """
    table = table.copy()
    for col in columns:
        if col not in table.columns or pd.api.types.is_numeric_dtype(table[col]):
            continue
        values = pd.to_numeric(table[col], errors="coerce")
        bad = values.isna() & table[col].notna()
        if bad.any():
            row = int(bad.to_numpy().nonzero()[0][0])
            raise InputError(f"{source}: column '{col}' must hold numbers; row {row + 1} holds "
                             f"{table[col].iloc[row]!r} ({int(bad.sum())} such rows)")
        table[col] = values
    return table


def write_table(path, table: pd.DataFrame, *, overwrite: bool = False) -> pathlib.Path:
    """Write a DataFrame as CSV or HDF5 (a group ``table`` of 1-D datasets), atomically.

    An existing file is replaced only with ``overwrite``.
    """
    from rtdc_analysis.io import atomic

    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return atomic.write_csv(path, table, overwrite=overwrite)
    if suffix not in (".h5", ".hdf5", ".hdf"):
        raise InputError(f"{path}: unknown table type '{suffix}' (use .csv or .h5)")
    import h5py
    import numpy as np

    with atomic.atomic_path(path, overwrite=overwrite) as tmp:
        with h5py.File(tmp, "w") as h5:
            g = h5.create_group("table")
            for c in table.columns:
                values = table[c].to_numpy()
                if values.dtype == object:
                    values = np.array([str(v).encode() for v in values], dtype="S")
                g.create_dataset(str(c), data=values)
    return path
