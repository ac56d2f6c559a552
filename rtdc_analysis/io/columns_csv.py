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
    lengths = {len(v) for v in columns.values()}
    if len(lengths) > 1:
        raise ValueError(f"columns of different lengths: {sorted(lengths)}")
    sep = os.linesep
    lines = [",".join(_quote(str(name)) for name in columns)]
    if columns and lengths.pop():
        lines += map(",".join, zip(*(_strings(v) for v in columns.values())))
    return sep.join(lines) + sep


def write_csv(path, columns: dict, *, overwrite: bool = False):
    """Write ``columns`` as CSV atomically (:mod:`rtdc_analysis.io.atomic`); returns the path."""
    import pathlib

    from rtdc_analysis.io import atomic

    text = format_csv(columns)
    with atomic.atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
    return pathlib.Path(path)
