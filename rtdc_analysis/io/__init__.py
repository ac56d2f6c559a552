"""File formats at the edge of the library.

* :mod:`rtdc_analysis.io.rtdc` — ``.rtdc`` (HDF5) read/write
* :mod:`rtdc_analysis.io.contours` — simulated contours from arrays, CSV, HDF5
* :mod:`rtdc_analysis.io.tables` — scalar feature tables from .rtdc, CSV, HDF5
* :mod:`rtdc_analysis.io.lut` — look-up tables in dclab's ``lut_*.txt`` format
* :mod:`rtdc_analysis.io.stacks` — image stacks (.rtdc, TIFF, AVI)

Only the light, always-needed names are imported here.
"""
from rtdc_analysis.io.rtdc import (  # noqa: F401
    EXTRA_GROUP,
    REQUIRED_META,
    RTDCFile,
    RTDCFormatError,
    make_meta,
    read_rtdc,
    write_rtdc,
)
from rtdc_analysis.io.contours import read_contours, write_contours  # noqa: F401
from rtdc_analysis.io.tables import read_table, write_table  # noqa: F401
