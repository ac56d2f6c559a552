"""Reference curves bundled with the package: a few simulated passages, ready to compare against.

The file ``rtdc_analysis/data/reference_curves.h5`` is a reference-curve store
(:mod:`rtdc_analysis.store`) with a handful of inflow passages simulated by this
project's axisymmetric transient solver (:mod:`rtdc_analysis.sim.passage`,
seed §3.2.3/§3.3.2): the cell starts at rest at x = −100 µm, enters the
channel at x = 0 and is followed to x = 300 µm. Each run holds the measures
of every stored state (``time_s``, ``x_um``, ``velocity_m_s``, ``area_um``,
``deform``, ``inert_ratio_raw`` — I of (3.19) —, ``deform_even``,
``deform_odd`` of App. 3A, ``volume_rot`` of §3.6, the true ``volume_um3`` …,
computed on the full-resolution simulated contours) and the camera contour
[µm] of every state, resampled to :data:`CONTOUR_POINTS` points at equal polar
angles about the centroid to keep the file small.

Users without time to simulate compare their curves with these
(:func:`reference_curve`), or render them as a synthetic recording
(:func:`reference_passages` → :func:`rtdc_analysis.closedloop.render_passages`;
``rtdc-analysis demo`` does this).

Regenerate (about 20 min on one core; the runs are those of the reduced seed
grid, so a finished ``seed_grid_reduced`` sweep can be bundled directly)::

    rtdc-analysis sweep reference_curves -o refcurves-sweep --workers 1
    python examples/seed_grid_bundle.py refcurves-sweep/store.h5

Units: µm, s, m/s, Pa, Pa s, as in the column and parameter names.
"""
from __future__ import annotations

import math
import pathlib
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

__all__ = [
    "select_record",
    "BUNDLED_PATH",
    "REFERENCE_SET",
    "CONTOUR_POINTS",
    "reference_store",
    "reference_runs",
    "reference_curve",
    "reference_passages",
    "bundle_reference_curves",
    "resample_contour",
]

#: the bundled store file
BUNDLED_PATH = pathlib.Path(__file__).parent / "data" / "reference_curves.h5"

#: (scene, radius [µm], Young's modulus [Pa], cell viscosity [Pa s]) of the bundled runs
REFERENCE_SET = (
    ("inflow", 5.0, 1500.0, 0.0625),
    ("inflow", 5.0, 1500.0, 0.25),
    ("inflow", 5.0, 1500.0, 1.0),
    ("inflow", 5.0, 1000.0, 0.25),
    ("inflow", 5.0, 3000.0, 0.25),
)

#: points per bundled contour (polar resampling; 0.33 µm apart on a 5 µm cell)
CONTOUR_POINTS = 96

_REGENERATE = ("rtdc-analysis sweep reference_curves -o refcurves-sweep --workers 1 && "
               "python examples/seed_grid_bundle.py refcurves-sweep/store.h5")


def reference_store():
    """The bundled :class:`~rtdc_analysis.store.ReferenceStore` (FileNotFoundError if absent)."""
    from rtdc_analysis.store import ReferenceStore

    if not BUNDLED_PATH.exists():
        raise FileNotFoundError(f"{BUNDLED_PATH} is missing from this installation; "
                                f"regenerate it with: {_REGENERATE}")
    return ReferenceStore(BUNDLED_PATH)


def reference_runs() -> pd.DataFrame:
    """One row per bundled run: ``run_id``, ``scene``, ``radius_um``, ``emodulus_pa``,
    ``viscosity_pa_s``, ``mesh_level``, the solver's ``wall_time_s`` …"""
    return reference_store().runs()


def _record(radius_um, emodulus_pa, viscosity_pa_s, scene):

    return select_record(reference_store(), scene=scene, radius_um=radius_um,
                         emodulus_pa=emodulus_pa, viscosity_pa_s=viscosity_pa_s)


def reference_curve(radius_um: float = 5.0, emodulus_pa: float = 1500.0,
                    viscosity_pa_s: float = 0.25, *, scene: str = "inflow") -> pd.DataFrame:
    """The measures over time and channel position of one bundled run (x = 0 at the inlet).

    ValueError, listing the bundled runs, if no run has these parameters.
    """
    return _record(radius_um, emodulus_pa, viscosity_pa_s, scene).measures.copy()


def reference_passages(selection: Iterable[tuple] | None = None, *,
                       x_start_um: float | None = None):
    """:class:`~rtdc_analysis.passages.Passage` objects of bundled runs, with their truth.

    ``selection``: (scene, r [µm], E [Pa], η [Pa s]) tuples; default every
    bundled run. ``x_start_um`` drops the states before the cell reaches that
    position (the slow start in the inlet reservoir, e.g. −40 µm for a camera
    that sees the channel from −30 µm).
    """
    from rtdc_analysis.passages import Passage

    store = reference_store()
    if selection is None:
        records = list(store.records())
    else:
        records = [_record(r, e, eta, scene) for scene, r, e, eta in selection]
    out = []
    for rec in records:
        p = Passage.from_record(rec)
        if x_start_um is not None:
            keep = np.flatnonzero(p.x_um >= x_start_um)
            if keep.size < 2:
                raise ValueError(f"run {rec.run_id} has fewer than 2 states beyond "
                                 f"x = {x_start_um:g} µm")
            first = max(int(keep[0]) - 1, 0)  # one state before, so x_start is covered
            p = Passage(p.time_s[first:], p.x_um[first:], p.velocity_m_s[first:],
                        p.contours_um[first:], {**p.truth, "run_id": rec.run_id})
        else:
            p.truth["run_id"] = rec.run_id
        out.append(p)
    return out


def resample_contour(contour_um: np.ndarray, n_points: int = CONTOUR_POINTS) -> np.ndarray:
    """A star-shaped contour (m, 2) [µm] resampled to ``n_points`` at equal polar angles
    about its area centroid (counter-clockwise from the rear, −x)."""
    from rtdc_analysis.passages import polar_resample

    if n_points < 8:
        raise ValueError(f"n_points must be ≥ 8, got {n_points}")
    centre, radius = polar_resample(contour_um, n_points)
    angle = np.linspace(-math.pi, math.pi, n_points, endpoint=False)
    return np.column_stack([centre[0] + radius * np.cos(angle),
                            centre[1] + radius * np.sin(angle)])


def bundle_reference_curves(stores: Sequence, out_path=BUNDLED_PATH, *,
                            selection: Iterable[tuple] = REFERENCE_SET,
                            contour_points: int = CONTOUR_POINTS,
                            allow_missing: bool = False) -> pathlib.Path:
    """Copy the ``selection`` runs from sweep stores into a small store file (atomically).

    ``stores``: store paths (``OUT/store.h5`` of sweeps) searched in order.
    Contours are resampled to ``contour_points`` (:func:`resample_contour`);
    measures, parameters, summary and provenance are kept, further tables
    (surface stresses) dropped. A missing run is an error unless
    ``allow_missing`` (then it is skipped).
    """
    from rtdc_analysis.store import ReferenceStore, RunRecord, write_store

    if isinstance(stores, (str, pathlib.Path)):
        stores = [stores]
    opened = [ReferenceStore(s) for s in stores]
    records, missing = [], []
    for scene, r, e, eta in selection:
        rec = None
        for st in opened:
            try:
                rec = select_record(st, scene=scene, radius_um=r, emodulus_pa=e,
                                    viscosity_pa_s=eta)
                break
            except ValueError:
                continue
        if rec is None:
            missing.append((scene, r, e, eta))
            continue
        if rec.contours is None:
            raise ValueError(f"run {rec.run_id} stores no contours")
        contours = [resample_contour(c, contour_points) for c in rec.contours]
        summary = {**rec.summary, "bundled_contour_points": int(contour_points),
                   "bundled_from": str(pathlib.Path(st.path).resolve())}
        records.append(RunRecord(run_id=rec.run_id, parameters=rec.parameters,
                                 runner=rec.runner, status="done", measures=rec.measures,
                                 contours=contours, summary=summary, started=rec.started,
                                 finished=rec.finished, wall_time_s=rec.wall_time_s,
                                 host=rec.host, code_version=rec.code_version))
    if missing and not allow_missing:
        raise ValueError(f"runs not found in {[str(s) for s in stores]}: {missing}")
    if not records:
        raise ValueError("no run of the selection was found")
    return write_store(out_path, records)


def select_record(store, *, run_id: str | None = None, scene: str | None = "inflow",
                  radius_um: float | None = None, emodulus_pa: float | None = None,
                  viscosity_pa_s: float | None = None):
    """The finished run of a reference-curve store by id, or by its parameters.

    ``store``: a path, a :class:`~rtdc_analysis.store.ReferenceStore` or
    ``"bundled"`` (the package's reference curves). Without ``run_id`` the
    run of ``scene`` whose radius [µm], modulus [Pa] and viscosity [Pa s]
    match those given (relative tolerance 1e-9) is returned; none or several
    matching is an error that lists what the store holds.
    """
    from rtdc_analysis.store import ReferenceStore

    if isinstance(store, str) and store == "bundled":
        st = reference_store()
    elif isinstance(store, ReferenceStore):
        st = store
    else:
        st = ReferenceStore(store)
    if run_id:
        return st.record(run_id)
    want = {k: v for k, v in (("radius_um", radius_um), ("emodulus_pa", emodulus_pa),
                              ("viscosity_pa_s", viscosity_pa_s)) if v is not None}
    hits = []
    for rec in st.records():
        p = rec.parameters
        if scene is not None and p.get("scene") != scene:
            continue
        if all(k in p and math.isclose(float(p[k]), float(v), rel_tol=1e-9)
               for k, v in want.items()):
            hits.append(rec)
    if len(hits) != 1:
        runs = st.runs()
        cols = [c for c in ("scene", "radius_um", "emodulus_pa", "viscosity_pa_s", "status")
                if c in runs]
        held = runs[cols].to_string(index=False) if len(runs) else "(no runs)"
        what = ", ".join(f"{k} = {v:g}" for k, v in want.items())
        raise ValueError(f"{len(hits)} finished {scene or ''} runs with {what or 'any parameters'} "
                         f"in {st.path}; it holds:\n{held}")
    return hits[0]
