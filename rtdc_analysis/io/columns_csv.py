"""CSV text of a table held as a dict of 1-D arrays, without pandas.

The text is byte for byte what ``pandas.DataFrame(columns).to_csv(index=False)``
writes: float64 as ``repr`` (shortest round-trip), NaN as an empty field, other
floats as numpy prints them, fields quoted only where they hold a comma, a quote
or a line break.
"""
from __future__ import annotations

import os

import numpy as np


def _quote(text: str) -> str:
    if any(c in text for c in ',"\n\r'):
        return '"' + text.replace('"', '""') + '"'
    return text


def _strings(values) -> list[str]:
    v = np.asarray(values)
    if v.dtype == np.float64:
        out = list(map(float.__repr__, v.tolist()))
    elif v.dtype.kind == "f":
        out = v.astype(str).tolist()
    elif v.dtype.kind in "iu":
        return list(map(str, v.tolist()))
    elif v.dtype.kind == "b":
        return ["True" if x else "False" for x in v.tolist()]
    else:
        return ["" if x is None or (isinstance(x, float) and x != x) else _quote(str(x))
                for x in v.tolist()]
    for i in np.flatnonzero(np.isnan(v)).tolist():
        out[i] = ""
    return out


def format_csv(columns: dict) -> str:
    """The CSV text (header and one line per row) of ``{name: 1-D array}``."""
    return format_csv_bytes(columns).decode("utf-8")


def format_csv_bytes(columns: dict) -> bytes:
    """:func:`format_csv` encoded as UTF-8 (rows formatted in C where it is available)."""
    lengths = {len(v) for v in columns.values()}
    if len(lengths) > 1:
        raise ValueError(f"columns of different lengths: {sorted(lengths)}")
    n = lengths.pop() if lengths else 0
    sep = os.linesep
    header = (",".join(_quote(str(name)) for name in columns) + sep).encode("utf-8")
    if not n:
        return header
    if sep == "\n":
        from rtdc_analysis import _kernels

        fn = _kernels.csv_rows()
        if fn is not None:
            return header + _rows_c(fn, columns, n)
    lines = map(",".join, zip(*(_strings(v) for v in columns.values())))
    return header + (sep.join(lines) + sep).encode("utf-8")


def _rows_c(fn, columns: dict, n: int) -> bytes:
    import ctypes

    kinds, data, stride, aux, keep = [], [], [], [], []
    cap = n + 64
    for values in columns.values():
        v = np.asarray(values)
        if v.dtype == np.float64 or v.dtype.kind in "iu" and v.dtype.itemsize <= 8:
            if v.dtype.kind == "i":
                v = v.astype(np.int64, copy=False)
            elif v.dtype.kind == "u":
                v = v.astype(np.uint64, copy=False)
            kind = {"f": 0, "i": 1, "u": 2}[v.dtype.kind]
            kinds.append(kind)
            data.append(v.ctypes.data)
            stride.append(v.strides[0] // v.itemsize if v.strides[0] % v.itemsize == 0 else None)
            if stride[-1] is None:  # not a whole number of elements apart
                v = np.ascontiguousarray(v)
                data[-1], stride[-1] = v.ctypes.data, 1
            aux.append(None)
            keep.append(v)
            cap += 25 * n
        else:
            text = [s.encode("utf-8") for s in _strings(v)]
            offs = np.zeros(n + 1, dtype=np.int64)
            np.cumsum([len(t) for t in text], out=offs[1:])
            blob = np.frombuffer(b"".join(text) or b"\0", dtype=np.uint8)
            kinds.append(3)
            data.append(blob.ctypes.data)
            stride.append(0)
            aux.append(offs.ctypes.data)
            keep += [blob, offs]
            cap += int(offs[-1]) + n
        cap += n
    out = np.empty(cap + 64, dtype=np.uint8)
    nc = len(kinds)
    arrays = ((ctypes.c_int32 * nc)(*kinds), (ctypes.c_void_p * nc)(*data),
              (ctypes.c_int64 * nc)(*stride), (ctypes.c_void_p * nc)(*aux))
    size = fn(n, nc, *(ctypes.addressof(a) for a in arrays), out.ctypes.data, len(out))
    del keep
    if size < 0:
        raise RuntimeError(f"CSV formatting failed ({size})")
    return out[:size].tobytes()


def write_csv(path, columns: dict, *, overwrite: bool = False):
    """Write ``columns`` as CSV atomically (:mod:`rtdc_analysis.io.atomic`); returns the path."""
    import pathlib

    from rtdc_analysis.io import atomic

    data = format_csv_bytes(columns)
    with atomic.atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return pathlib.Path(path)
