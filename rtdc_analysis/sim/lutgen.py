"""Our own Young's-modulus look-up table from the stationary simulator (seed §3.4).

:func:`generate_lut` runs the ``stationary`` scene over a grid of cell radii
r [µm] × Young's moduli E [Pa], in parallel worker processes, and collects
every point — converged or not — in a table; :func:`lut_from_points` turns
the converged points into a :class:`rtdc_analysis.io.lut.LookupTable`
(area_um [µm²], deform, emodulus [kPa]) with full metadata, which
:func:`rtdc_analysis.io.lut.write_lut` writes in dclab's ``lut_*.txt`` format
(readable by our ``get_emodulus`` and by dclab's ``get_emodulus(lut_data=...)``).

Points that stop (inverted elements, the cell at the wall, a diverging
solve) are kept in the point table with ``status="failed"`` and the reason,
so a stability map over (r, E) can be drawn; they never enter the LUT.
"""
from __future__ import annotations

import datetime
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Iterable, Optional

import numpy as np
import pandas as pd

__all__ = ["generate_lut", "lut_from_points", "simulate_point", "DEFAULT_IDENTIFIER"]

DEFAULT_IDENTIFIER = "RA-HE-2D-FEM"

#: the stationary-point columns kept in the point table
POINT_COLUMNS = ("area_um", "deform", "deform_raw", "inert_ratio_raw", "volume_rot", "velocity_m_s",
                 "volume_change")


def simulate_point(radius_um: float, emodulus_pa: float, sim_kwargs: Optional[dict] = None) -> dict:
    """One stationary simulation as a flat dict (never raises for a failed solve)."""
    # one thread per worker: the workers are the parallelism
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from rtdc_analysis.sim.errors import SimulationError
    from rtdc_analysis.sim.scenes import simulate

    kw = dict(sim_kwargs or {})
    t0 = time.perf_counter()
    row = {"radius_um": float(radius_um), "emodulus_pa": float(emodulus_pa)}
    try:
        res = simulate("stationary", radius_um, emodulus_pa, **kw)
    except SimulationError as exc:
        row.update({"status": "failed", "reason": exc.reason, "message": str(exc)[:500]})
        steps = [h["lambda"] for h in exc.history if h.get("converged")]
        row["last_converged_lambda"] = float(max(steps)) if steps else 0.0
    except Exception as exc:  # one bad point must not lose a whole sweep: record why it stopped
        row.update({"status": "failed", "reason": type(exc).__name__, "message": str(exc)[:500]})
    else:
        m = res.measures.iloc[0]
        row.update({c: float(m[c]) for c in POINT_COLUMNS})
        row.update({"status": "ok", "reason": "", "message": "",
                    "newton_iterations": res.parameters["newton_iterations"],
                    "continuation_steps": len(res.parameters["continuation_steps"]),
                    "last_converged_lambda": 1.0})
    row["wall_time_s"] = time.perf_counter() - t0
    return row


def generate_lut(
    radii_um: Iterable[float],
    emoduli_pa: Iterable[float],
    *,
    processes: int = 2,
    progress: bool = True,
    **sim_kwargs,
) -> pd.DataFrame:
    """Run the stationary scene on every (r, E) of the grid; one row per point.

    ``processes`` worker processes (spawned, so gmsh and the solvers start
    clean); ``processes=1`` runs in this process. ``sim_kwargs`` go to
    :func:`rtdc_analysis.sim.simulate` (stationary scene; channel width, flow
    rate, fluid, mesh level, …). Columns: radius_um, emodulus_pa, status
    ("ok"/"failed"), reason, area_um, deform, … and wall_time_s.
    """
    grid = [(float(r), float(e)) for r in radii_um for e in emoduli_pa]
    if not grid:
        raise ValueError("the (radius, emodulus) grid is empty")
    for r, e in grid:
        if not (math.isfinite(r) and r > 0 and math.isfinite(e) and e > 0):
            raise ValueError(f"radius and emodulus must be positive, got r={r} µm, E={e} Pa")
    rows = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(grid), desc="stationary points", unit="pt")
    if processes <= 1:
        for r, e in grid:
            rows.append(simulate_point(r, e, sim_kwargs))
            if bar is not None:
                bar.update()
    else:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=int(processes), mp_context=ctx) as pool:
            futures = [pool.submit(simulate_point, r, e, sim_kwargs) for r, e in grid]
            for (r, e), fut in zip(grid, futures):
                try:
                    rows.append(fut.result())
                except Exception as exc:  # a crashed worker process
                    rows.append({"radius_um": r, "emodulus_pa": e, "status": "failed",
                                 "reason": type(exc).__name__, "message": str(exc)[:500], "wall_time_s": np.nan})
                if bar is not None:
                    bar.update()
    if bar is not None:
        bar.close()
    df = pd.DataFrame(rows).sort_values(["radius_um", "emodulus_pa"]).reset_index(drop=True)
    return df


def lut_from_points(points: pd.DataFrame, *, identifier: str = DEFAULT_IDENTIFIER,
                    fluid_viscosity_mpa_s: float = 6.0, sim_kwargs: Optional[dict] = None):
    """LookupTable (area_um, deform, emodulus [kPa]) of the converged points, with full metadata.

    ``fluid_viscosity_mpa_s`` is the apparent viscosity recorded for dclab's
    linear-elastic scaling to other media (6.0 mPa s for the seed's buffer at
    20 µm and 0.04 µl/s, as in HE-2D-FEM-22).
    """
    from rtdc_analysis import __version__
    from rtdc_analysis.io.lut import LookupTable

    ok = points[points["status"] == "ok"]
    if ok.empty:
        raise ValueError("no converged point: the look-up table would be empty")
    kw = dict(sim_kwargs or {})
    width = float(kw.get("channel_width_um", 20.0))
    flow = float(kw.get("flow_rate_ul_s", 0.04))
    meta = {
        "method": "FEM",
        "dimensionality": "2Daxis",
        "model": "hyper-elastic solid / non-Newtonian fluid",
        "summary": "2D-axisymmetric stationary FEM (scikit-fem, Taylor-Hood P2/P1 fluid, mixed neo-Hookean cell, "
                   "co-moving frame, force-free cell) in a pipe of the equivalent radius (factor 1.094)",
        "software": f"rtdc-analysis {__version__} (scikit-fem)",
        "date": datetime.date.today().isoformat(),
        "fluid_consistency_coefficient": float(kw.get("fluid_consistency_pa_sn", 0.4057)),
        "fluid_consistency_coefficient_unit": "Pa s^n",
        "fluid_flow_behaviour_index": float(kw.get("fluid_index", 0.6039)),
        "fluid_flow_behaviour_index_unit": "",
        "fluid_density": float(kw.get("fluid_density_kg_m3", 1000.0)),
        "fluid_density_unit": "kg m^-3",
        "solid_density": 1000.0,
        "solid_density_unit": "kg m^-3",
        "bulk_modulus": kw.get("bulk_modulus_pa"),
        "bulk_modulus_unit": "Pa (null: exactly incompressible)",
        "inertia": bool(kw.get("inertia", False)),
        "mesh_level": int(kw.get("mesh_level", 1)),
        "grid_radii_um": sorted(set(float(r) for r in points["radius_um"])),
        "grid_emoduli_pa": sorted(set(float(e) for e in points["emodulus_pa"])),
        "points_converged": int(len(ok)),
        "points_failed": int(len(points) - len(ok)),
    }
    meta = {k: v for k, v in meta.items() if v is not None}
    return LookupTable.from_arrays(
        ok["area_um"].to_numpy(), ok["deform"].to_numpy(), ok["emodulus_pa"].to_numpy() / 1e3,
        identifier=identifier, channel_width_um=width, flow_rate_ul_s=flow,
        fluid_viscosity_mpa_s=fluid_viscosity_mpa_s, **meta,
    )
