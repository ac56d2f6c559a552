"""rtdc-analysis: open toolkit for real-time deformability cytometry (RT-DC, dRT-DC).

Data flow (one module per concept)::

    camera frames -> segment -> masks -> contour -> measures -> track -> relax -> report
    simulator ---------------------------> contours -> measures

``import rtdc_analysis`` is light: the simulator (:mod:`rtdc_analysis.sim`, which
imports scikit-fem and gmsh) and the sweep engine (dask) are imported only when used.
Units: µm and px at the edges (names carry the unit, e.g. ``area_um``,
``pixel_size_um``), SI inside the solver.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
