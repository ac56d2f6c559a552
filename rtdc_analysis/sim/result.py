"""SimulationResult: what a simulated cell looks like to the camera, and what it felt.

One row of :attr:`SimulationResult.measures` per stored state (one for the
``stationary`` scene): time [s], the cell's axial position ``x_um`` (volume
centroid; 0 = centre of the undeformed cell), its velocity ``velocity_m_s``,
the true volume of the deformed cell ``volume_um3`` and its relative change
``volume_change`` (incompressibility check), followed by the contour measures
of the camera-view contour from :func:`rtdc_analysis.contour.measure`
(``area_um``, ``deform``, ``inert_ratio_raw``, ``deform_even``,
``deform_odd``, ``volume_rot``, …; seed (3.18), (3.19), App. 3A, §3.6).

The camera-view contour is the cell's meridian mirrored into the x–y plane
(closed polygon in µm, x along the flow); :attr:`SimulationResult.contours`
holds one per row. :attr:`SimulationResult.surface` holds, per row, the
surface pressure minus its area average p_avg (seed §3.3.2, Fig. 3.5) and the
shear stress along the arc angle θ (θ = 0 at the front of the cell, π at the
rear, measured about the cell's centroid).

Saved to HDF5 with every parameter (JSON attribute ``parameters``), so a
result file alone tells how it was made.

Transient scenes (``inflow``, ``outflow``; :mod:`rtdc_analysis.sim.passage`)
store one row per accepted time step, the first at t = 0; a run that stopped
early keeps the rows up to the failure and is flagged: :attr:`SimulationResult.complete`
is False and ``parameters["failure_reason"]`` / ``["failure_message"]`` say why
(HDF5 attribute ``complete``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

__all__ = ["SimulationResult", "completion_flags"]

FORMAT_VERSION = 1


@dataclass
class SimulationResult:
    """Measures, contours and surface stresses of a simulated cell (µm, Pa, s at this edge)."""

    scene: str
    parameters: dict
    measures: pd.DataFrame
    contours: list
    meridians: list = field(default_factory=list)
    surface: list = field(default_factory=list)
    history: list = field(default_factory=list)

    # -- convenience -----------------------------------------------------------------
    @property
    def deform(self) -> float:
        """Deformation (3.18, convex hull as Shape-In) of the first (stationary) state."""
        return float(self.measures["deform"].iloc[0])

    @property
    def area_um(self) -> float:
        return float(self.measures["area_um"].iloc[0])

    @property
    def complete(self) -> bool:
        """False for a transient run that stopped before its end (the rows up to the failure)."""
        return bool(self.parameters.get("complete", True))

    def __repr__(self) -> str:
        p = self.parameters
        return (f"SimulationResult(scene={self.scene!r}, radius_um={p.get('radius_um')}, "
                f"emodulus_pa={p.get('emodulus_pa')}, rows={len(self.measures)})")

    # -- HDF5 ---------------------------------------------------------------------------
    def save(self, path) -> None:
        """Write to HDF5: measures, contours, meridians, surface stresses, parameters, history."""
        import h5py

        with h5py.File(path, "w") as h5:
            h5.attrs["format"] = "rtdc-analysis simulation"
            h5.attrs["format_version"] = FORMAT_VERSION
            h5.attrs["scene"] = self.scene
            h5.attrs["complete"] = self.complete
            h5.attrs["parameters"] = json.dumps(_jsonable(self.parameters))
            h5.attrs["history"] = json.dumps(_jsonable(self.history))
            g = h5.create_group("measures")
            for col in self.measures.columns:
                values = self.measures[col].to_numpy()
                if values.dtype == object:
                    g.create_dataset(col, data=np.array([str(v) for v in values], dtype=h5py.string_dtype()))
                else:
                    g.create_dataset(col, data=values)
            g.attrs["columns"] = json.dumps(list(self.measures.columns))
            for name, arrays in (("contours", self.contours), ("meridians", self.meridians)):
                grp = h5.create_group(name)
                for i, c in enumerate(arrays):
                    grp.create_dataset(str(i), data=np.asarray(c, dtype=float))
            sg = h5.create_group("surface")
            for i, df in enumerate(self.surface):
                gi = sg.create_group(str(i))
                for col in df.columns:
                    gi.create_dataset(col, data=df[col].to_numpy())
                gi.attrs["columns"] = json.dumps(list(df.columns))

    @classmethod
    def load(cls, path) -> "SimulationResult":
        import h5py

        with h5py.File(path, "r") as h5:
            if h5.attrs.get("format") != "rtdc-analysis simulation":
                raise ValueError(f"{path} is not an rtdc-analysis simulation result")
            scene = str(h5.attrs["scene"])
            parameters = json.loads(h5.attrs["parameters"])
            history = json.loads(h5.attrs["history"])
            g = h5["measures"]
            cols = json.loads(g.attrs["columns"])
            data = {}
            for c in cols:
                v = g[c][()]
                if v.dtype.kind in "OS":
                    v = np.array([x.decode() if isinstance(x, bytes) else str(x) for x in v], dtype=object)
                data[c] = v
            measures = pd.DataFrame(data, columns=cols)

            def arrays(name):
                grp = h5[name]
                return [grp[str(i)][()] for i in range(len(grp))]

            contours, meridians = arrays("contours"), arrays("meridians")
            surface = []
            sg = h5["surface"]
            for i in range(len(sg)):
                gi = sg[str(i)]
                scols = json.loads(gi.attrs["columns"])
                surface.append(pd.DataFrame({c: gi[c][()] for c in scols}, columns=scols))
        return cls(scene, parameters, measures, contours, meridians, surface, history)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    return str(obj)


def completion_flags(stopped=None) -> dict:
    """Parameters that say whether a stationary run reached its target.

    ``stopped`` is None for a finished run, else (Young's modulus reached [Pa],
    reason, message) of a continuation that stopped; its last converged shape
    is then the result (``complete = False``).
    """
    if stopped is None:
        return {"complete": True}
    emodulus_pa, reason, message = stopped
    return {"complete": False, "emodulus_reached_pa": float(emodulus_pa), "stop_reason": reason,
            "stop_message": str(message)[:2000]}
