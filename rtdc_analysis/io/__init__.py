"""File formats at the edge of the library.

* :mod:`rtdc_analysis.io.rtdc` — ``.rtdc`` (HDF5) read/write
* :mod:`rtdc_analysis.io.contours` — simulated contours from arrays, CSV, HDF5
* :mod:`rtdc_analysis.io.tables` — scalar feature tables from .rtdc, CSV, HDF5
* :mod:`rtdc_analysis.io.lut` — look-up tables in dclab's ``lut_*.txt`` format
* :mod:`rtdc_analysis.io.stacks` — image stacks (.rtdc, TIFF, AVI)

The names below are imported lazily, so ``import rtdc_analysis.io.lut`` does
not pay for h5py and pandas.
"""
from __future__ import annotations

import importlib

_LAZY = {
    "EXTRA_GROUP": "rtdc", "REQUIRED_META": "rtdc", "RTDCFile": "rtdc",
    "RTDCFormatError": "rtdc", "make_meta": "rtdc", "read_rtdc": "rtdc", "write_rtdc": "rtdc",
    "ContourSet": "contours", "read_contours": "contours", "write_contours": "contours",
    "read_table": "tables", "write_table": "tables", "require_numeric": "tables",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        mod = importlib.import_module(f"rtdc_analysis.io.{_LAZY[name]}")
        return getattr(mod, name)
    raise AttributeError(f"module 'rtdc_analysis.io' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
