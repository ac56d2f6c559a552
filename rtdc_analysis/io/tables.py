"""Tables of scalar features (one row per event, track or run).

:func:`read_table` accepts ``.rtdc`` (scalar features of ``events/`` and the
package's extra-feature group), ``.csv`` and plain HDF5 (1-D datasets in the
root or in a group ``table``). :func:`write_table` writes CSV or HDF5.
"""
from __future__ import annotations

import pathlib

import pandas as pd

from rtdc_analysis.errors import InputError

__all__ = ["read_table", "write_table"]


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
        df = pd.read_csv(path)
    elif suffix in (".h5", ".hdf5", ".hdf"):
        import h5py

        with h5py.File(path, "r") as h5:
            grp = h5["table"] if "table" in h5 else h5
            cols = {k: v[:] for k, v in grp.items() if hasattr(v, "ndim") and v.ndim == 1}
            if not cols:
                raise ValueError(f"{path}: no 1-D datasets (in the root or a group 'table')")
            df = pd.DataFrame(cols)
            for c in df.columns:
                if df[c].dtype == object:
                    df[c] = df[c].map(lambda v: v.decode() if isinstance(v, bytes) else v)
    else:
        raise ValueError(f"{path}: unknown table type '{suffix}' (use .rtdc, .csv or .h5)")
    if features is not None:
        missing = [f for f in features if f not in df.columns]
        if missing:
            raise KeyError(f"{path}: missing columns {', '.join(missing)}")
        df = df[list(features)]
    return df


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
